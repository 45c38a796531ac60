"""The solver options of the OCP: each one agrees with IPOPT on fixed instances; failures are reported."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import agents.sqp as sqp_module
from agents import hpipm
from agents.config import OcpConfig, SolverConfig
from agents.ocp import LocalOcp, OcpSolution, StagedProblem, recording_instances
from agents.solvers import BufferedCall, compiled_jacobian
from agents.sqp import NativeSqp
from common.config import ConfigError
from orchestrator.scenarios import load_scenario
from plant.model import POS, load_airframe

pytestmark = pytest.mark.unit
AF = load_airframe("paper")
N = 25


def _ocp(solver: SolverConfig, horizon: int = N) -> LocalOcp:
    return LocalOcp(dataclasses.replace(OcpConfig(), horizon_steps=horizon, solver=solver), AF, 0.2, 2)


def _instance(shift: int = 0, horizon: int = N) -> tuple[np.ndarray, ...]:
    """A follower 1 m below and behind a reference that flies along x at 1 m/s; (10) on, not binding."""
    t = np.arange(shift, shift + horizon + 1) * 0.2
    ref = np.zeros((horizon + 1, 12))
    ref[:, 0], ref[:, 1], ref[:, 4] = t, 1.0, 5.0
    x0 = np.zeros(12)
    x0[0], x0[4] = t[0] - 1.0, 4.0
    prev = ref[:, list(POS)].copy()
    mask = np.ones(horizon + 1)
    mask[0] = 0.0
    return x0, ref, prev, mask


def _shifted(sol: OcpSolution) -> tuple[np.ndarray, np.ndarray]:
    return np.vstack([sol.states[1:], sol.states[-1:]]), np.vstack([sol.thrusts[1:], sol.thrusts[-1:]])


@pytest.fixture(scope="module")
def reference() -> OcpSolution:
    sol = _ocp(SolverConfig(name="ipopt")).solve(*_instance(), None)
    assert sol.success
    return sol


@pytest.mark.parametrize("solver", [
    SolverConfig(name="fatrop"),
    SolverConfig(name="sqp-native"),
    SolverConfig(name="sqp-hpipm"),
    SolverConfig(name="sqp-hpipm", tol_du=1e-3),
    SolverConfig(name="sqp-osqp"),
    SolverConfig(name="sqp-qrqp"),
], ids=lambda s: f"{s.name}-tol_du{s.tol_du:g}")
def test_each_solver_agrees_with_ipopt(solver: SolverConfig, reference: OcpSolution) -> None:
    sol = _ocp(solver).solve(*_instance(), None)
    assert sol.success, sol.status
    np.testing.assert_allclose(sol.states, reference.states, atol=1e-4)
    np.testing.assert_allclose(sol.thrusts, reference.thrusts, atol=1e-3)
    assert sol.consistency_slack == reference.consistency_slack == 0.0
    assert sol.terminal_violation == reference.terminal_violation
    assert sol.iterations >= 1


@pytest.mark.parametrize("solver", [SolverConfig(name="ipopt"), SolverConfig(name="fatrop"),
                                    SolverConfig(name="sqp-hpipm"), SolverConfig(name="sqp-hpipm", rti=True),
                                    SolverConfig(name="sqp-native"), SolverConfig(name="sqp-native", rti=True)],
                         ids=lambda s: solver_id(s))
def test_a_cold_start_at_the_optimum_is_a_success(solver: SolverConfig) -> None:
    # hovering on the reference: the guess is the solution; sqpmethod stops on a zero step, not its tolerances
    ref = np.zeros((N + 1, 12))
    ref[:, 4] = 5.0
    sol = _ocp(solver).solve(ref[0], ref, np.zeros((N + 1, 3)), np.zeros(N + 1), None)
    assert sol.success, sol.status
    np.testing.assert_allclose(sol.thrusts, AF.hover_thrust_n, atol=1e-4)
    np.testing.assert_allclose(sol.states, ref, atol=1e-4)


def solver_id(s: SolverConfig) -> str:
    return s.name + ("-rti" if s.rti else "")


@pytest.mark.parametrize("name", ["sqp-hpipm", "sqp-native"])
def test_real_time_iteration_is_one_step_close_to_the_converged_solve(name: str) -> None:
    ocp = _ocp(SolverConfig(name=name, rti=True))
    cold = ocp.solve(*_instance(), None)  # a cold start runs the full SQP
    assert cold.success and cold.iterations > 1
    shifted = _shifted(cold)
    x0, ref, prev, mask = _instance(shift=1)
    x0 = cold.states[1]
    step = ocp.solve(x0, ref, prev, mask, shifted)
    converged = _ocp(SolverConfig(name="ipopt")).solve(x0, ref, prev, mask, shifted)
    assert step.success and step.iterations == 1
    assert np.abs(step.states[:, list(POS)] - converged.states[:, list(POS)]).max() < 0.05


@pytest.mark.parametrize("name", ["sqp-hpipm", "sqp-native"])
def test_warm_start_cuts_iterations(name: str) -> None:
    ocp = _ocp(SolverConfig(name=name, tol_du=1e-3))
    first = ocp.solve(*_instance(), None)
    shifted = _shifted(first)
    x0, ref, prev, mask = _instance(shift=1)
    again = ocp.solve(first.states[1], ref, prev, mask, shifted)
    assert again.success and again.iterations < first.iterations


@pytest.mark.parametrize("name", ["ipopt", "fatrop", "sqp-hpipm", "sqp-native"])
def test_an_iteration_limit_is_a_reported_failure(name: str) -> None:
    sol = _ocp(SolverConfig(name=name, max_iter=1, fallback="none")).solve(*_instance(), None)
    assert not sol.success
    assert sol.status
    assert np.all(np.isfinite(sol.states)) and np.all(np.isfinite(sol.thrusts))


@pytest.mark.parametrize("name", ["sqp-hpipm", "sqp-native"])
def test_a_failed_solve_falls_back_to_ipopt(name: str, reference: OcpSolution) -> None:
    ocp = _ocp(SolverConfig(name=name, max_iter=1))  # fallback = "ipopt" by default
    sol = ocp.solve(*_instance(), None)
    assert sol.success
    assert sol.status == "Maximum_Iterations_Exceeded -> ipopt: Solve_Succeeded"
    assert sol.fallback  # counted by the node as solver_fallbacks
    np.testing.assert_allclose(sol.states, reference.states, atol=1e-6)
    assert not _ocp(SolverConfig(name=name)).solve(*_instance(), None).fallback


def _recorded(name: str) -> tuple[np.ndarray, ...]:
    """A recorded instance of tests/data: x0, reference, previous positions, consistency mask."""
    data = np.load(Path(__file__).parent / "data" / name)
    return data["x0"], data["reference"], data["previous_positions"], data["consistency_mask"]


def test_a_far_cold_start_needs_more_line_search_trials_than_casadis_three() -> None:
    # a cold start of gen:v:100's fly-in (recorded): 2.2 m from a reference that sweeps round with the V's
    # frame. With sqpmethod's default of 3 backtracking trials the SQP wanders to its iteration limit; with
    # the scenarios' 30 it converges to IPOPT's solution (docs/speed.md)
    inst = _recorded("gen-v100-cold-start.npz")
    paper = load_scenario("paper").ocp

    def solve(**solver: object) -> OcpSolution:
        cfg = dataclasses.replace(paper, solver=dataclasses.replace(paper.solver, fallback="none", **solver))
        return LocalOcp(cfg, AF, 0.2, 2).solve(*inst, None)

    assert paper.solver.line_search_trials == 30
    three, thirty, ipopt = solve(line_search_trials=3), solve(), solve(name="ipopt")
    assert not three.success and three.iterations == paper.solver.max_iter
    assert thirty.success and ipopt.success, (thirty.status, ipopt.status)
    np.testing.assert_allclose(thirty.states, ipopt.states, atol=1e-4)
    with pytest.raises(ConfigError, match="line_search_trials"):
        SolverConfig(name="sqp-hpipm", line_search_trials=0)


@pytest.mark.parametrize("solver", [SolverConfig(name="sqp-hpipm"), SolverConfig(name="sqp-hpipm", rti=True),
                                    SolverConfig(name="sqp-hpipm", fallback="none"),
                                    SolverConfig(name="sqp-native", fallback="none"),
                                    SolverConfig(name="sqp-native", rti=True, fallback="none")],
                         ids=["sqp", "rti", "no-fallback", "native", "native-rti"])
def test_a_solver_error_is_a_reported_failure_not_an_exception(solver: SolverConfig) -> None:
    x0, ref, prev, mask = _instance()
    ref[3, 0] = np.nan  # casadi refuses NaN inputs: the solve fails, the agent runs its shifted plan
    guess = (np.repeat(x0[None], N + 1, axis=0), np.full((N, 4), AF.hover_thrust_n))
    sol = _ocp(solver).solve(x0, ref, prev, mask, guess)
    assert not sol.success
    assert sol.status
    assert np.all(np.isfinite(sol.states)) and np.all(np.isfinite(sol.thrusts))


@pytest.mark.parametrize("name", ["sqp-hpipm", "sqp-native", "ipopt"])
def test_a_solve_stops_at_its_budget_and_says_so(name: str) -> None:
    # a budget shorter than one iteration: the solve stops after its first one, and no IPOPT fallback runs
    ocp = _ocp(SolverConfig(name=name, budget_s=1e-9))
    x0, ref, prev, mask = _instance()
    guess = (np.repeat(x0[None], N + 1, axis=0), np.full((N, 4), AF.hover_thrust_n))
    sol = ocp.solve(x0, ref, prev, mask, guess)
    assert sol.over_budget and not sol.success
    assert sol.status == "User_Requested_Stop" and sol.iterations <= 1


@pytest.mark.parametrize("name", ["sqp-hpipm", "sqp-native", "ipopt"])
def test_a_cold_solve_runs_past_its_budget_to_the_first_plan(name: str, reference: OcpSolution) -> None:
    # no plan to shift yet: stopped, the agent would have nothing to fly and the formation would never start
    sol = _ocp(SolverConfig(name=name, budget_s=1e-9)).solve(*_instance(), None)
    assert sol.success and not sol.over_budget and not sol.fallback, sol.status
    np.testing.assert_allclose(sol.states, reference.states, atol=1e-4)


@pytest.mark.parametrize("name", ["sqp-hpipm", "sqp-native"])
def test_a_failed_solve_falls_back_to_ipopt_only_within_its_budget(name: str, reference: OcpSolution) -> None:
    # a generous budget: the failure falls back as without one, and IPOPT's solve is the reference's
    sol = _ocp(SolverConfig(name=name, max_iter=1, budget_s=60.0)).solve(*_instance(), None)
    assert sol.success and not sol.over_budget
    assert sol.status == "Maximum_Iterations_Exceeded -> ipopt: Solve_Succeeded"
    np.testing.assert_allclose(sol.states, reference.states, atol=1e-6)


def test_a_budget_that_is_not_positive_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="budget_s"):
        SolverConfig(name="sqp-hpipm", budget_s=0.0)


def test_rti_needs_an_sqp_solver() -> None:
    with pytest.raises(ConfigError):
        SolverConfig(name="ipopt", rti=True)


def test_compiled_jacobian_matches_and_is_cached(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("EDMPC_CACHE", str(tmp_path))
    short = 4  # a short horizon compiles in about a second
    plain = _ocp(SolverConfig(name="sqp-hpipm"), horizon=short)
    jac = compiled_jacobian(plain.problem)
    if jac is None:
        pytest.fail("no working C compiler (gcc) for the compiled Jacobian")
    libs = list(tmp_path.glob("jac_fg-*.so"))
    assert len(libs) == 1
    stamp = libs[0].stat().st_mtime_ns
    jit = _ocp(SolverConfig(name="sqp-hpipm", jit=True), horizon=short)
    assert jit.compiled
    assert libs[0].stat().st_mtime_ns == stamp  # the second build loaded the cached library
    inst = _instance(horizon=short)
    a, b = plain.solve(*inst, None), jit.solve(*inst, None)
    assert a.success and b.success
    np.testing.assert_allclose(a.states, b.states, atol=1e-8)
    other = dataclasses.replace(OcpConfig(), horizon_steps=short, consistency_bound_m=2.0,
                                solver=SolverConfig(name="sqp-hpipm", jit=True))
    assert LocalOcp(other, AF, 0.2, 2).compiled
    assert len(list(tmp_path.glob("jac_fg-*.so"))) == 2  # another OCP, another key


def test_recording_instances_replays_the_same_solve() -> None:
    ocp = _ocp(SolverConfig(name="sqp-hpipm"))
    with recording_instances() as log:
        sol = ocp.solve(*_instance(), None)
    assert len(log) == 1 and log[0].owner == id(ocp) and log[0].guess is None
    ocp.reset_warm_start()
    again = ocp.replay(log[0])
    np.testing.assert_allclose(again.states, sol.states, atol=1e-10)
    ocp.solve(*_instance(), None)
    assert len(log) == 1  # outside the block nothing is recorded


def test_a_buffered_call_is_the_function_call_without_conversions() -> None:
    x, y, z = ca.SX.sym("x", 3), ca.SX.sym("y", 3), ca.SX.sym("z")
    f = ca.Function("f", [x, y, z], [2 * x + y * z, ca.sum1(x)], ["x", "y", "z"], ["a", "b"])
    call = BufferedCall(f, {"z": np.array([3.0])})  # z fixed once, as the bounds are
    out = call(x=np.array([1.0, 2.0, 3.0]), y=np.array([1.0, 0.0, -1.0]))
    np.testing.assert_array_equal(out["a"], [5.0, 4.0, 3.0])
    np.testing.assert_array_equal(out["b"], [6.0])
    assert call(x=np.ones(3))["a"].tolist() == [2.0, 2.0, 2.0]  # y not given: zero, as in a Function call


def test_a_buffered_call_that_fails_raises_runtime_error() -> None:
    class Failing(ca.Callback):
        def __init__(self) -> None:
            ca.Callback.__init__(self)
            self.construct("failing", {})

        def eval(self, arg: list) -> list:
            raise ValueError("no value here")

    failing = Failing()
    x = ca.MX.sym("x")
    call = BufferedCall(ca.Function("g", [x], [failing(x)], ["x"], ["y"]), {})
    with pytest.raises(RuntimeError, match="no value here"):
        call(x=np.array([1.0]))


def test_a_buffered_call_interrupted_by_a_signal_raises_keyboard_interrupt() -> None:
    # casadi turns a handler's KeyboardInterrupt during an evaluation into a RuntimeError: a Ctrl-C (or a sweep's
    # SIGTERM) in the middle of a solve would otherwise be one more failed solve, and the run would go on
    class Interrupted(ca.Callback):
        def __init__(self) -> None:
            ca.Callback.__init__(self)
            self.construct("interrupted", {})

        def eval(self, arg: list) -> list:
            os.kill(os.getpid(), signal.SIGINT)  # Python's default handler raises KeyboardInterrupt
            return [arg[0]]

    interrupted = Interrupted()
    x = ca.MX.sym("x")
    call = BufferedCall(ca.Function("h", [x], [interrupted(x)], ["x"], ["y"]), {})
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt, match="h: interrupted"):
            call(x=np.array([1.0]))
    finally:
        signal.signal(signal.SIGINT, previous)


def test_sqp_native_is_sqp_hpipm_compiled() -> None:
    # the same iteration: from the same starts, the same iterates and iteration counts, a cold solve and the
    # warm solves that follow it (the multipliers carried over); with hpipm's IPM started cold in every QP, as
    # sqpmethod starts it
    hpipm = _ocp(SolverConfig(name="sqp-hpipm"))
    native = _ocp(SolverConfig(name="sqp-native", qp_warm_start=False))
    assert native.compiled and native._solver.sc.name == "sqp-native"
    guess = None
    x0, ref, prev, mask = _instance()
    for shift in range(4):
        a, b = hpipm.solve(x0, ref, prev, mask, guess), native.solve(x0, ref, prev, mask, guess)
        assert a.success and b.success, (a.status, b.status)
        assert a.iterations == b.iterations and a.status == b.status
        np.testing.assert_allclose(b.states, a.states, atol=1e-8)
        np.testing.assert_allclose(b.thrusts, a.thrusts, atol=1e-7)
        guess = _shifted(b)
        x0, ref, prev, mask = _instance(shift=shift + 1)
        x0 = b.states[1]


def test_the_ipm_warm_start_keeps_the_sqp_iterations_and_saves_ipm_iterations() -> None:
    # qp_warm_start: a QP of a solve near convergence starts from the previous QP's multipliers and slacks. The
    # SQP takes the same iterations to the same solution (within the QP tolerances); the IPM takes fewer. Far
    # from convergence it starts cold, and a warm-started QP that does not converge is solved again cold, so that
    # the SQP is not misled: two recorded cold starts, the far one of gen:v:100 (48 SQP iterations) and a
    # follower's first solve in the paper's DMPC run (17). With neither guard both fail (the paper one ran to the
    # iteration limit)
    paper = load_scenario("paper").ocp
    assert paper.solver.qp_warm_start

    def ocp(warm: bool) -> LocalOcp:
        solver = dataclasses.replace(paper.solver, fallback="none", qp_warm_start=warm)
        return LocalOcp(dataclasses.replace(paper, solver=solver), AF, 0.2, 2)

    cold, warm = ocp(False), ocp(True)
    ipm = {False: 0, True: 0}
    starts = [_recorded("gen-v100-cold-start.npz"), _recorded("paper-dmpc-cold-start.npz")]
    for inst in starts + [_instance(shift=k) for k in range(3)]:
        a, b = cold.solve(*inst, None), warm.solve(*inst, None)
        assert a.success and b.success and a.iterations == b.iterations and a.status == b.status
        np.testing.assert_allclose(b.states, a.states, atol=1e-5)
        info = {False: cold._solver._native._info, True: warm._solver._native._info}
        assert info[False][3] == 0  # off: no QP started warm
        for key in ipm:
            ipm[key] += int(info[key][1])
    assert info[True][3] > 0 and info[True][4] <= info[True][3]
    assert ipm[True] < ipm[False], ipm


def _haswell_or_skip() -> None:
    build, why = hpipm.select("auto")  # why: not installed (with the command that installs it), or the CPU's lack
    if build.name != "haswell":
        pytest.skip(f"no Haswell hpipm: {why}")


def _mapped(name: str) -> set[str]:
    return {line.split()[-1] for line in Path("/proc/self/maps").read_text().splitlines() if name in line}


def test_the_haswell_hpipm_gives_the_wheel_s_iterations_beside_casadi_s_own() -> None:
    # the installed build, a private namespace: its libhpipm.so has the soname of casadi's, and both are loaded
    _haswell_or_skip()
    short = 4
    haswell = _ocp(SolverConfig(name="sqp-native"), horizon=short)
    wheel = _ocp(SolverConfig(name="sqp-native", hpipm="wheel"), horizon=short)
    sqpmethod = _ocp(SolverConfig(name="sqp-hpipm"), horizon=short)  # casadi's hpipm plugin, loaded after
    assert haswell._solver._native.build.name == "haswell" and wheel._solver._native.build.name == "wheel"
    guess = None
    x0, ref, prev, mask = _instance(horizon=short)
    for shift in range(4):
        a, b, c = (o.solve(x0, ref, prev, mask, guess) for o in (wheel, haswell, sqpmethod))
        assert a.success and b.success and c.success, (a.status, b.status, c.status)
        assert a.iterations == b.iterations == c.iterations
        np.testing.assert_allclose(b.states, a.states, atol=1e-6)  # float rounding of another BLASFEO
        np.testing.assert_allclose(c.states, a.states, atol=1e-6)
        guess = _shifted(b)
        x0, ref, prev, mask = _instance(shift=shift + 1, horizon=short)
        x0 = b.states[1]
    libraries = _mapped("libhpipm")
    assert str(hpipm.haswell_build().lib_dir / "libhpipm.so") in libraries
    assert str(hpipm.wheel_build().lib_dir / "libhpipm.so") in libraries


def test_auto_takes_the_wheel_s_hpipm_and_says_why_where_no_haswell_build_can_run(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("EDMPC_CACHE", str(tmp_path))
    build, why = hpipm.select("auto")
    assert build.name == "wheel" and "python -m orchestrator hpipm --install" in why
    assert hpipm.select("wheel")[0] == hpipm.wheel_build()
    folder = hpipm.haswell_build()  # an unpacked build, as install leaves it
    for d in folder.include:
        d.mkdir(parents=True)
    folder.lib_dir.mkdir(parents=True)
    for lib in hpipm.LIBRARIES:
        (folder.lib_dir / lib).touch()
    assert hpipm.installed()
    monkeypatch.setattr(hpipm, "cpu_unsupported", lambda: "the CPU lacks avx2")
    build, why = hpipm.select("auto")
    assert build.name == "wheel" and "the CPU lacks avx2" in why
    monkeypatch.setattr(hpipm, "cpu_unsupported", lambda: None)
    assert hpipm.select("auto")[0] == folder and folder.isolated
    assert hpipm.select("wheel")[0].name == "wheel"


def test_the_hpipm_command_says_which_build_a_run_gets(tmp_path) -> None:
    env = {**os.environ, "EDMPC_CACHE": str(tmp_path)}
    done = subprocess.run([sys.executable, "-m", "orchestrator", "hpipm"], capture_output=True, text=True, env=env,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert "sqp-native links the wheel hpipm and BLASFEO (no Haswell build installed (python -m orchestrator " \
           "hpipm --install))" in done.stdout


def test_a_bad_hpipm_choice_names_its_field() -> None:
    with pytest.raises(ConfigError) as exc:
        load_scenario("paper", ('ocp.solver.hpipm="fast"',))
    assert exc.value.field == "ocp.solver.hpipm", str(exc.value)


def test_sqp_native_without_a_compiler_runs_as_sqp_hpipm(tmp_path, monkeypatch, caplog) -> None:
    monkeypatch.setenv("EDMPC_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", "false")  # a compiler that always fails
    with caplog.at_level("WARNING", logger="agents.ocp"):
        ocp = _ocp(SolverConfig(name="sqp-native"), horizon=4)
    assert ocp._solver.sc.name == "sqp-hpipm" and not ocp.compiled
    assert "sqp-native unavailable" in caplog.text and "could not compile" in caplog.text
    assert ocp.solve(*_instance(horizon=4), None).success
    assert not list(tmp_path.glob("sqp-*.so"))


def test_sqp_native_that_cannot_load_the_haswell_build_links_the_wheel_s(tmp_path, monkeypatch, caplog) -> None:
    # e.g. a libc without dlmopen: the same compiled SQP on casadi's hpipm (not sqp-hpipm), with a warning
    monkeypatch.setenv("EDMPC_CACHE", str(tmp_path))
    monkeypatch.setattr(hpipm, "select", lambda choice: (hpipm.haswell_build(), "chosen by the test"))
    real = sqp_module.Library

    def no_dlmopen(path: Path, isolated: bool) -> hpipm.Library:
        if isolated:
            raise OSError("dlmopen: not in this libc")
        return real(path, isolated)

    monkeypatch.setattr(sqp_module, "Library", no_dlmopen)
    with caplog.at_level("WARNING", logger="agents.sqp"):
        ocp = _ocp(SolverConfig(name="sqp-native"), horizon=4)
    assert ocp._solver.sc.name == "sqp-native" and ocp.compiled
    assert ocp._solver._native.build == hpipm.wheel_build()
    assert "cannot link the haswell hpipm" in caplog.text and "linking casadi's wheel's" in caplog.text
    assert ocp.solve(*_instance(horizon=4), None).success


def test_sqp_native_is_cached_per_problem(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("EDMPC_CACHE", str(tmp_path))
    short = 4
    first = _ocp(SolverConfig(name="sqp-native"), horizon=short)
    libs = list(tmp_path.glob("sqp-*.so"))
    assert first.compiled and len(libs) == 1
    stamp = libs[0].stat().st_mtime_ns
    again = _ocp(SolverConfig(name="sqp-native", max_iter=10), horizon=short)  # solver options: the same library
    assert again.compiled and libs[0].stat().st_mtime_ns == stamp
    assert len(list(tmp_path.glob("sqp-*.npz"))) == 1  # with its stage layout, read back, not rebuilt
    reread = _ocp(SolverConfig(name="sqp-native"), horizon=short)
    a, b = first.solve(*_instance(horizon=short), None), reread.solve(*_instance(horizon=short), None)
    assert a.success and b.success and a.iterations == b.iterations
    np.testing.assert_array_equal(a.thrusts, b.thrusts)
    other = dataclasses.replace(OcpConfig(), horizon_steps=short, consistency_bound_m=2.0,
                                solver=SolverConfig(name="sqp-native"))
    assert LocalOcp(other, AF, 0.2, 2).compiled
    assert len(list(tmp_path.glob("sqp-*.so"))) == 2  # another OCP, another key


def _tiny_problem(coupled: bool) -> StagedProblem:
    """N = 1: x0, u0, x1 with x1 = x0 + u0, x0 fixed by its stage row; stage 1's row on x1 (or, coupled, on x0)."""
    w = ca.SX.sym("w", 3)
    x0, u0, x1 = w[0], w[1], w[2]
    p = ca.SX.sym("p")
    g = ca.vertcat(x1 - (x0 + u0), x0 - p, (x0 if coupled else x1) - 1.0)
    return StagedProblem(nlp={"x": w, "p": p, "f": u0**2 + (x1 - 2.0) ** 2, "g": g},
                         lbw=np.array([-np.inf, -1.0, -np.inf]), ubw=np.array([np.inf, 1.0, np.inf]),
                         lbg=np.array([0.0, 0.0, -np.inf]), ubg=np.array([0.0, 0.0, 0.0]),
                         equality=[True, True, False], nx=[1, 1], nu=[1, 0], ng=[1, 1], n=1,
                         index={"states": np.array([[0], [2]]), "thrusts": np.array([[1]])})


def test_sqp_native_solves_a_stage_wise_problem_and_refuses_one_that_is_not(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("EDMPC_CACHE", str(tmp_path))
    # min u² + (x1 − 2)² with x1 = x0 + u, x0 = 0.5, x1 ≤ 1, |u| ≤ 1: x1 = 1 on its bound, u = 0.5
    native = NativeSqp(_tiny_problem(coupled=False), tol_pr=1e-9, tol_du=1e-9)
    out = native.solve(np.zeros(3), np.array([0.5]), None, max_iter=20, line_search_trials=30)
    assert out.status == "Solve_Succeeded", out.status
    np.testing.assert_allclose(out.w, [0.5, 0.5, 1.0], atol=1e-6)
    assert out.lam_g[2] > 0  # the bound x1 ≤ 1 is active: an upper bound's multiplier is positive (casadi's sign)
    with pytest.raises(ValueError, match="touches variable 0 of stage 0"):
        NativeSqp(_tiny_problem(coupled=True), tol_pr=1e-9, tol_du=1e-9)
    assert len(list(tmp_path.glob("sqp-*.so"))) == 1  # the refused one was not compiled
