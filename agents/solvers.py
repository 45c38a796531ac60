"""The solver backends of the OCP K_i(t_k) (``SolverConfig.name``): casadi's ``nlpsol`` (IPOPT, fatrop,
``sqpmethod`` with a QP plugin) called through a buffer, the testbed's compiled SQP (:mod:`agents.sqp`), the
wall-clock budget of a solve, the IPOPT fallback, and the parts they share: the Gauss–Newton Hessian and the
compiled Jacobian. :mod:`agents.ocp` builds the problem they solve (:class:`agents.ocp.StagedProblem`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from agents.build import COMPILER_FLAGS, CompileError, build_lock, cache_dir, compile_library
from agents.config import SolverConfig
from agents.sqp import NativeSqp, NativeSqpUnavailable

if TYPE_CHECKING:
    from agents.ocp import StagedProblem

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SolveResult:
    """What a solver backend returns.

    Attributes:
        w: the variables at the end of the solve.
        lam_x, lam_g: the multipliers (for the next warm start).
        success: converged (or, for one real-time iteration, the QP step was taken).
        iterations: (SQP or interior-point) iterations.
        status: the solver's return status.
        over_budget: stopped at the deadline by :class:`SolveBudget`.
        fallback: this is the fallback's result (the configured solver failed first).
    """

    w: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    success: bool
    iterations: int
    status: str
    over_budget: bool = False
    fallback: bool = False


STOPPED_AT_BUDGET = "User_Requested_Stop"  # what sqpmethod and IPOPT report when the iteration callback stops them


class SolveBudget(ca.Callback):
    """``nlpsol``'s iteration callback: asks the solver to stop once the solve's wall-clock deadline has passed.

    Called after every iteration (an iteration itself is not interrupted), it reads ``deadline``
    (``time.perf_counter()`` seconds; infinite: no budget), which :meth:`NlpSolver.solve` sets per solve.
    """

    def __init__(self, pb: StagedProblem) -> None:
        ca.Callback.__init__(self)
        self.deadline = float("inf")
        self._sizes = {"x": len(pb.lbw), "lam_x": len(pb.lbw), "g": len(pb.lbg), "lam_g": len(pb.lbg),
                       "p": int(pb.nlp["p"].numel()), "lam_p": int(pb.nlp["p"].numel()), "f": 1}
        self.construct("solve_budget", {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "stop"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self._sizes[ca.nlpsol_out(i)])

    def eval(self, arg: list) -> list:
        return [1 if time.perf_counter() >= self.deadline else 0]


class BufferedCall:
    """A casadi Function called through its ``FunctionBuffer``: it reads its inputs from, and writes its outputs
    into, numpy arrays it holds, so a call converts nothing to or from ``DM``.

    Converting the vectors of one solve (x0, p, the multipliers in; x, g and the multipliers out) cost about
    0.45 ms of a 2.5 ms solve, each 466-vector 0.05-0.1 ms (docs/speed.md); the solutions are the same to the bit.
    The outputs are overwritten by the next call: copy what is kept.
    """

    def __init__(self, fn: ca.Function, fixed: dict[str, np.ndarray]) -> None:
        """``fixed``: inputs that never change (the bounds), written once."""
        self.fn = fn
        self.buffer, self._eval = fn.buffer()
        self.inputs = {name: np.zeros(fn.nnz_in(i)) for i, name in enumerate(fn.name_in())}
        self.outputs = {name: np.zeros(fn.nnz_out(i)) for i, name in enumerate(fn.name_out())}
        for i, name in enumerate(fn.name_in()):
            self.buffer.set_arg(i, memoryview(self.inputs[name]))
        for i, name in enumerate(fn.name_out()):
            self.buffer.set_res(i, memoryview(self.outputs[name]))
        for name, value in fixed.items():
            self.inputs[name][:] = value
        self._varying = [name for name in self.inputs if name not in fixed]

    def __call__(self, **args: np.ndarray) -> dict[str, np.ndarray]:
        """Evaluate with ``args`` (an input not given and not fixed is zero, as in a ``Function`` call).

        Raises:
            RuntimeError: the evaluation failed (casadi's own error, or a nonzero return code).
            KeyboardInterrupt: a signal handler raised it during the evaluation (SIGINT, or a sweep's SIGTERM).
                casadi checks for signals while it evaluates and turns the handler's KeyboardInterrupt into a
                RuntimeError, which would make a stopped run one more failed solve.
        """
        for name in self._varying:
            value = args.get(name)
            if value is None:
                self.inputs[name].fill(0.0)
            else:
                self.inputs[name][:] = value
        try:
            self._eval()
        except RuntimeError as exc:
            if str(exc).splitlines()[-1:] == ["KeyboardInterrupt"]:
                raise KeyboardInterrupt(f"{self.fn.name()}: interrupted") from None
            raise
        if self.buffer.ret() != 0:
            raise RuntimeError(f"{self.fn.name()}: evaluation failed (return code {self.buffer.ret()})")
        return self.outputs

    def stats(self) -> dict:
        """The last call's statistics (``Function.stats`` of the buffer's own memory)."""
        return self.buffer.stats()


class NlpSolver:
    """The ``nlpsol`` of the stage-wise problem that :class:`SolverConfig` names.

    With ``rti`` it holds two: one SQP step per solve when warm, and the full SQP for a cold start (one step
    from a held state would be a poor first plan). With ``fallback = "ipopt"`` a failed solve is retried by
    IPOPT (the Gauss–Newton SQP converges linearly, slowly in the far-from-reference fly-ins of large
    generated formations, where IPOPT needs up to 90 iterations too).
    """

    def __init__(self, sc: SolverConfig, pb: StagedProblem) -> None:
        self.sc, self.pb = sc, pb
        self.compiled = False
        self._fallback: NlpSolver | None = None
        self._native: NativeSqp | None = None
        if sc.name == "sqp-native":
            try:
                self._native = NativeSqp(pb, sc.tol, sc.tol_du, sc.hpipm, sc.qp_warm_start)
                self.compiled = True
                self.budget = None
                return
            except NativeSqpUnavailable as exc:  # e.g. no compiler on the machine: casadi's sqpmethod instead
                log.warning("sqp-native unavailable (%s); solving with sqp-hpipm", exc)
                self.sc = sc = dataclasses.replace(sc, name="sqp-hpipm")
        jac_fg = None
        if sc.jit and sc.name.startswith("sqp-"):
            jac_fg = compiled_jacobian(pb)
            self.compiled = jac_fg is not None
        # only a budgeted solver pays for the callback (a Python call per iteration)
        self.budget = SolveBudget(pb) if sc.budget_s is not None else None
        name = "K_i_" + sc.name.replace("-", "_")
        plugin, opts = solver_options(sc, pb, jac_fg, self.budget)
        bounds = {"lbx": pb.lbw, "ubx": pb.ubw, "lbg": pb.lbg, "ubg": pb.ubg}  # they never change
        self._warm = BufferedCall(ca.nlpsol(name, plugin, pb.nlp, opts), bounds)
        self._cold = self._warm
        if sc.rti:
            full = dataclasses.replace(sc, rti=False)
            plugin, opts = solver_options(full, pb, jac_fg, self.budget)
            self._cold = BufferedCall(ca.nlpsol(name + "_cold", plugin, pb.nlp, opts), bounds)

    def solve(self, w0: np.ndarray, p: np.ndarray, lam: tuple[np.ndarray, np.ndarray] | None,
              cold: bool = False, deadline: float | None = None) -> SolveResult:
        """One solve from ``w0`` with parameters ``p`` and, if given, the previous solve's multipliers.

        When it fails and ``fallback`` is ``ipopt``, IPOPT solves the same instance from the same start (built
        on the first failure); the status then reads ``<own status> -> ipopt: <IPOPT's status>``. With
        ``budget_s`` the solve stops at the first iteration that ends past its deadline (``time.perf_counter()``
        seconds; by default ``budget_s`` from now), and the fallback runs only if time is left, to the same one.
        A ``cold`` solve (no plan to shift: the agent's first) has no budget: stopped, it would leave the agent
        with no plan to run and the next step's solve as far from done (a cold start takes the same iterations
        from its own stopped iterate, measured), so the formation would never start.
        """
        if self.sc.budget_s is not None and (self.budget is not None or self._native is not None):
            if cold:
                deadline = float("inf")
            elif deadline is None:
                deadline = time.perf_counter() + self.sc.budget_s
            if self.budget is not None:
                self.budget.deadline = deadline
        res = self._solve_native(w0, p, lam, cold, deadline) if self._native is not None else \
            self._solve(w0, p, lam, cold)
        if res.success or res.over_budget or self.sc.fallback == "none" or self.sc.name == "ipopt":
            return res
        if deadline is not None and time.perf_counter() >= deadline:
            return dataclasses.replace(res, over_budget=True, status=f"{res.status} -> no time left for ipopt")
        if self._fallback is None:
            log.info("%s failed (%s): building the IPOPT fallback", self.sc.name, res.status)
            self._fallback = NlpSolver(SolverConfig(name="ipopt", max_iter=max(self.sc.max_iter, 200),
                                                    tol=self.sc.tol, warm_start=self.sc.warm_start,
                                                    budget_s=self.sc.budget_s), self.pb)
        alt = self._fallback.solve(w0, p, lam, deadline=deadline)
        return dataclasses.replace(alt, iterations=res.iterations + alt.iterations, fallback=True,
                                   status=f"{res.status} -> ipopt: {alt.status}")

    def _infeasibility(self, w: np.ndarray, g: np.ndarray) -> float:
        pb = self.pb
        return max(_violation(w, pb.lbw, pb.ubw), _violation(g, pb.lbg, pb.ubg))

    def _solve_native(self, w0: np.ndarray, p: np.ndarray, lam: tuple[np.ndarray, np.ndarray] | None,
                      cold: bool, deadline: float | None) -> SolveResult:
        sc = self.sc
        rti = sc.rti and not cold
        trials = 0 if rti or not sc.line_search else sc.line_search_trials
        out = self._native.solve(w0, p, lam, 1 if rti else sc.max_iter, trials,  # type: ignore[union-attr]
                                 float("inf") if deadline is None else deadline)
        return self._result(out.w, out.lam_x, out.lam_g, out.g, out.status, out.iterations, cold)

    def _result(self, w: np.ndarray, lam_x: np.ndarray, lam_g: np.ndarray, g: np.ndarray, status: str,
                iterations: int, cold: bool, success: bool = False) -> SolveResult:
        """A solve's result from sqpmethod's (or sqp-native's) status, read the same way for both."""
        success = success or status == "Solve_Succeeded"
        if status == "Search_Direction_Becomes_Too_Small":
            # sqpmethod: a zero QP step at a feasible point is a KKT point of the NLP (the step's optimality
            # conditions do not involve the Hessian); it stops there when the dual estimate lags, e.g. a cold
            # start that already sits at the optimum (hover on the reference)
            success = self._infeasibility(w, g) <= 10 * self.sc.tol
        if self.sc.rti and not cold:
            success = status in ("Maximum_Iterations_Exceeded", "Solve_Succeeded")
        over_budget = status == STOPPED_AT_BUDGET
        return SolveResult(w=w, lam_x=lam_x, lam_g=lam_g, success=success and not over_budget,
                           iterations=iterations, status=status, over_budget=over_budget)

    def _solve(self, w0: np.ndarray, p: np.ndarray, lam: tuple[np.ndarray, np.ndarray] | None,
               cold: bool) -> SolveResult:
        pb = self.pb
        call = self._cold if cold else self._warm
        args = {"x0": w0, "p": p}
        if lam is not None:
            args["lam_x0"], args["lam_g0"] = lam
        try:
            out = call(**args)
            stats = call.stats()
        except RuntimeError as exc:  # e.g. a QP that fails inside sqpmethod: a failed solve, not an error
            log.debug("%s raised: %s", self.sc.name, exc)
            nan = np.full(len(w0), np.nan)
            return SolveResult(nan, nan, np.full(len(pb.lbg), np.nan), False, 0, _first_line(exc))
        status = str(stats.get("return_status", ""))
        success = bool(stats.get("success", False)) or status == "Solved_To_Acceptable_Level"
        return self._result(out["x"].copy(), out["lam_x"].copy(), out["lam_g"].copy(), out["g"], status,
                            int(stats.get("iter_count", 0)), cold, success)


def _violation(value: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    return float(max(np.max(lo - value, initial=0.0), np.max(value - hi, initial=0.0)))


def _first_line(exc: Exception) -> str:
    lines = [line for line in str(exc).splitlines() if line.strip()]
    return "error: " + (lines[-1] if lines else type(exc).__name__)


def compiled_jacobian(pb: StagedProblem) -> ca.Function | None:
    """``(x, p) -> (f, ∇f, g, ∂g/∂x)`` compiled to C with gcc, from the cache when it is there.

    The key hashes the NLP itself (its serialised expression graph), the casadi version and the compiler
    flags, so a change of the OCP, of a parameter or of casadi compiles anew. Concurrent processes (the agents
    of one run) wait on a lock while the first one compiles (:mod:`agents.build`). Returns None (and logs why)
    when no compiler works.
    """
    w, p, f, g = pb.nlp["x"], pb.nlp["p"], pb.nlp["f"], pb.nlp["g"]
    nlp = ca.Function("nlp", [w, p], [f, g])
    digest = hashlib.sha256("|".join([nlp.serialize(), ca.__version__, *COMPILER_FLAGS]).encode())
    lib = cache_dir() / f"jac_fg-{digest.hexdigest()[:20]}.so"
    name = "jac_fg"
    try:
        if not lib.exists():
            with build_lock(lib):
                if not lib.exists():
                    jac = ca.Function(name, [w, p], [f, ca.gradient(f, w), g, ca.jacobian(g, w)], ["x", "p"],
                                      ["f", "grad_f_x", "g", "jac_g_x"])
                    compile_library(lib, [jac])
        return ca.external(name, str(lib))
    except CompileError as exc:
        log.warning("could not compile the OCP's Jacobian (%s); using the uncompiled one", exc)
        return None
    except (OSError, RuntimeError) as exc:  # an unwritable cache, a library that does not load
        log.warning("compiled Jacobian unavailable (%s); using the uncompiled one", exc)
        return None


def gauss_newton_hessian(pb: StagedProblem) -> ca.Function:
    """A convex Hessian of the Lagrangian: the cost's and the inequality constraints', not the dynamics'.

    The cost and the inequality rows (consistency, decaying bound, Ω_ε) are convex quadratics, so their
    curvature with multipliers clipped at 0 is positive semidefinite and exact; the RK4 dynamics' curvature is
    dropped (Gauss–Newton). The exact Hessian of the whole Lagrangian is indefinite and stalls ``sqpmethod``;
    the cost's alone ignores the soft constraints' curvature, which has weight ~100 while followers fly in.
    """
    w, par = pb.nlp["x"], pb.nlp["p"]
    lam_f = ca.SX.sym("lam_f")
    lam_g = ca.SX.sym("lam_g", pb.nlp["g"].numel())
    ineq = [i for i, eq in enumerate(pb.equality) if not eq]
    lagrangian = lam_f * pb.nlp["f"] + ca.dot(ca.fmax(lam_g[ineq], 0), pb.nlp["g"][ineq])
    hess = ca.hessian(lagrangian, w)[0]
    return ca.Function("hess_gn", [w, par, lam_f, lam_g], [hess], ["x", "p", "lam_f", "lam_g"],
                       ["hess_gamma_x_x"])


def solver_options(sc: SolverConfig, pb: StagedProblem, jac_fg: ca.Function | None = None,
                   budget: SolveBudget | None = None) -> tuple[str, dict]:
    """The ``nlpsol`` plugin and options for a solver configuration (``jac_fg``: a compiled Jacobian;
    ``budget``: the iteration callback that stops a solve at its deadline)."""
    structure = {"N": pb.n, "nx": pb.nx, "nu": pb.nu, "ng": pb.ng}
    common = {"expand": True, "print_time": False, "calc_lam_p": False}  # ∂/∂p of the solution: unused
    if budget is not None:
        common["iteration_callback"] = budget
    if sc.name == "ipopt":
        ipopt = {"print_level": 0, "sb": "yes", "max_iter": sc.max_iter, "tol": sc.tol,
                 "acceptable_tol": 1e-4, "acceptable_iter": 5}
        if sc.warm_start:
            ipopt.update({"warm_start_init_point": "yes", "mu_init": 1e-3})
        return "ipopt", {**common, "ipopt": ipopt}
    if sc.name == "fatrop":
        fatrop = {"print_level": 0, "max_iter": sc.max_iter, "tol": sc.tol}
        if sc.warm_start:
            fatrop.update({"mu_init": 1e-3})
        return "fatrop", {**common, "structure_detection": "manual", **structure, "fatrop": fatrop}
    qp = sc.name.removeprefix("sqp-")
    qp_opts: dict = {"error_on_fail": False}
    if qp == "hpipm":
        qp_opts.update({"N": pb.n, "nx": pb.nx, "nu": pb.nu, "ng": pb.ng,
                        # speed mode with residuals of 1e-5: the default 1e-8 makes a few QPs of the transient
                        # take 10x longer for no change of the SQP iterate (measured, orchestrator bench)
                        "hpipm": {"mode": "speed", "iter_max": 50, "res_g_max": 1e-5, "res_b_max": 1e-6,
                                  "res_d_max": 1e-5, "res_m_max": 1e-5}})
    elif qp == "osqp":
        qp_opts.update({"osqp": {"verbose": False, "eps_abs": 1e-8, "eps_rel": 1e-8, "max_iter": 10000,
                                 "polish": True}, "warm_start_primal": True})
    elif qp == "qrqp":
        qp_opts.update({"print_iter": False, "print_header": False, "print_info": False})
    opts = {
        **common,
        "qpsol": qp,
        "qpsol_options": qp_opts,
        "hess_lag": gauss_newton_hessian(pb),
        "max_iter": 1 if sc.rti else sc.max_iter,
        "tol_pr": sc.tol,
        "tol_du": sc.tol_du,
        "print_header": False,
        "print_iteration": False,
        "print_status": False,
    }
    opts["max_iter_ls"] = 0 if sc.rti or not sc.line_search else sc.line_search_trials
    if jac_fg is not None:
        opts["jac_fg"] = jac_fg
    return "sqpmethod", opts


def make_solver(sc: SolverConfig, pb: StagedProblem) -> NlpSolver:
    """The solver backend for ``sc``."""
    return NlpSolver(sc, pb)
