"""Benchmarks against the speed targets: solver, real-time iteration, full runs, scaling, transport, start-up.

Sections (each can be skipped with ``--skip``):

- ``solver``: OCP instances recorded from an in-memory closed-loop run of the scenario (DMPC, so every agent
  solves every step) with the configured solver, then replayed, interleaved instance by instance, through the
  configured solver, the IPOPT reference (``nlpsol``, ``expand``, MUMPS, primal-dual warm start: the fastest
  honest IPOPT) and the real-time-iteration option, each agent's instances in order so warm starts chain as
  in the loop. Wall time of each solve (ms); ``first_ms`` is the first, cold solve; ``speedup`` is the
  reference median over the solver median;
- ``accuracy`` (not with ``--quick``): formation metrics of in-memory runs (EDMPC and DMPC) with the
  configured solver against the same runs with IPOPT;
- ``run``: a full lockstep run each of EDMPC and DMPC through the real processes (``orchestrator.processes.run``), and
  ``recording``: what writing the EDMPC run's ``run.mcap`` costs against it, and its size;
  ``rtf`` is simulated seconds per wall second of the stepping phase; ``overhead_ms_per_step`` the stepping
  wall time not spent on the slowest solve of each step, per step (the bus, the network, the plant, the
  recorder: ``transport_ms_per_step`` of ``metrics.json``);
- ``controller``: what the testbed costs a controller per step, outside its own ``step``: lockstep runs of
  ``edmpc`` and ``consensus`` in the in-memory harness, where one thread runs everything, so the stepping wall
  time not spent inside the controllers' ``step`` calls (timed by the agent node) is the node, the wire's
  encoding and validation, the network emulator, the plant and the recorder (``testbed_ms_per_step``, the sum
  over the formation's agents); and the same ``consensus`` run through the processes, whose step is its whole
  account (``solve_ms``), so its ``transport_ms_per_step`` is what Zenoh and the processes add per step on the
  critical path;
- ``scaling``: EDMPC runs of generated formations (``gen:SHAPE:N``) through the processes, each size with
  every delay profile of ``--scaling-profiles`` (τ = 1 and the scenario's): wall time per simulated second,
  peak RSS of the agent processes (VmHWM from ``/proc``), the memory of all the run's processes
  (``memory_mb_total``: the largest sum of their PSS seen; the orchestrator is the bench's own process and not
  counted), the distance error, and per profile the exponent of a power law fitted to wall time against N;
- ``transport``: msgpack encode + decode of a plan message, and Zenoh publish → receive (half the measured
  round trip through a router on loopback);
- ``startup_s``: time from ``up`` to the first step of the EDMPC run, with warm caches (the solver section,
  or a build before the runs, fills the compiled-solver cache first);
- ``secure`` (not with ``--quick``): what ``up --secure`` costs: EDMPC lockstep runs of the same scenario,
  plain and secure, interleaved (``--secure-repeats`` of each; the medians are compared: start-up, wall time
  per step, transport per step), that every secure run computed the plain run's metrics, what making the
  run's certificates takes, and the publish → receive of a plan over mutual TLS with access control against
  plain TCP;
- ``routers``: what a second Zenoh router costs: EDMPC lockstep runs of the same scenario with one router and
  with two (router 1 linked with router 0, the agents split between them: ``up --routers 2``), interleaved
  (``--routers-repeats`` of each); ``wall_ratio`` is the two-router median wall time of the stepping phase over
  the one-router median, ``metrics_equal`` whether every run computed the same metrics (``timing`` aside).

Targets (the project's speed targets, docs/speed.md has them) are reported, never asserted: the exit code is 0
when every section ran, 3 when a run failed, 2 on a bad option.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import math
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.config import SolverConfig
from agents.ocp import LocalOcp, OcpInstance, recording_instances
from common.config import ConfigError, check
from network import wire
from network.bus import ZenohOptions, transport_latency
from network.profiles import parse_profile
from network.runtime import EXIT_FAILED, EXIT_OK
from orchestrator.scenarios import DeploymentSection, Scenario, load_scenario, resolve, router_of, scenario_help

log = logging.getLogger(__name__)

SECTIONS = ("solver", "accuracy", "run", "controller", "scaling", "transport", "secure", "routers")
CONTROLLER_BENCH = ("edmpc", "consensus")  # the controller section's presets: an MPC and a law with no solve


@dataclass(frozen=True)
class BenchConfig:
    """What to measure.

    Attributes:
        scenario: scenario name or path (``--scenario``); ``overrides``: ``--set`` assignments.
        instance_duration_s: simulated seconds of the DMPC run whose solves are replayed.
        run_duration_s: simulated seconds of each full run (None: the scenario's).
        scaling: formation sizes N of the scaling runs.
        scaling_profiles: the delay profiles every size runs with (empty: ``none``, τ = 1, and the scenario's
            own, τ ∈ [1, 4] in ``paper``).
        scaling_shape: ``v`` or ``grid``.
        scaling_duration_s: simulated seconds of each scaling run.
        transport_messages: messages of each transport measurement.
        secure_repeats: plain and secure runs of the secure section (each).
        routers_repeats: one-router and two-router runs of the routers section (each).
        skip: sections left out.
        out: where run folders go (None: a temporary folder, removed at the end).
        quick: the reduced settings (reported in the output).
    """

    scenario: str = "paper"
    overrides: tuple[str, ...] = ()
    instance_duration_s: float = 60.0
    run_duration_s: float | None = None
    scaling: tuple[int, ...] = (5, 10, 20, 40, 100)
    scaling_profiles: tuple[str, ...] = ()
    scaling_shape: str = "v"
    scaling_duration_s: float = 60.0
    transport_messages: int = 1000
    secure_repeats: int = 5
    routers_repeats: int = 3
    skip: tuple[str, ...] = ()
    out: Path | None = None
    quick: bool = False

    def __post_init__(self) -> None:
        check(self.instance_duration_s > 0, "--instance-duration", "must be positive")
        check(all(n >= 1 for n in self.scaling), "--scaling", f"sizes must be >= 1, got {self.scaling}")
        check(self.scaling_duration_s > 0, "--scaling-duration", "must be positive")
        for profile in self.scaling_profiles:
            parse_profile(profile, "--scaling-profiles")
        check(self.transport_messages >= 10, "--transport-messages", "must be >= 10")
        check(self.secure_repeats >= 1, "--secure-repeats", "must be >= 1")
        check(self.routers_repeats >= 1, "--routers-repeats", "must be >= 1")
        for s in self.skip:
            check(s in SECTIONS, "--skip", f"{s!r} is not one of {', '.join(SECTIONS)}")


QUICK = {"instance_duration_s": 3.0, "run_duration_s": 10.0, "scaling": (5, 10), "scaling_duration_s": 6.0,
         "scaling_profiles": ("none",), "transport_messages": 200, "routers_repeats": 1,
         "skip_extra": ("accuracy", "secure")}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``bench`` options."""
    parser.add_argument("--scenario", default="paper", metavar="NAME|gen:SHAPE:N|FILE.toml", help=scenario_help())
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="dotted.key=VALUE",
                        help="override a scenario field, e.g. ocp.solver.name=fatrop (repeatable)")
    parser.add_argument("--quick", action="store_true",
                        help="a reduced bench for CI: 3 s of instances, 10 s runs, N = 5 and 10 for 6 s "
                             "with τ = 1, no accuracy runs")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.add_argument("--instance-duration", type=float, help="simulated s of replayed DMPC solves (60)")
    parser.add_argument("--duration", type=float, help="simulated s of each full run (the scenario's)")
    parser.add_argument("--scaling", help="comma-separated formation sizes (5,10,20,40,100)")
    parser.add_argument("--scaling-profiles", metavar="LAW[;LAW...]",
                        help="semicolon-separated delay profiles of the scaling runs (none and the scenario's)")
    parser.add_argument("--shape", choices=("v", "grid"), default="v", help="formation of the scaling runs")
    parser.add_argument("--scaling-duration", type=float, help="simulated s of each scaling run (60)")
    parser.add_argument("--transport-messages", type=int, help="messages per transport measurement (1000)")
    parser.add_argument("--secure-repeats", type=int, help="plain and secure runs each of the secure section (5)")
    parser.add_argument("--routers-repeats", type=int,
                        help="one-router and two-router runs each of the routers section (3; 1 with --quick)")
    parser.add_argument("--skip", default="", help=f"sections to leave out: {','.join(SECTIONS)}")
    parser.add_argument("--out", type=Path, help="keep the run folders here (default: a temporary folder)")


def config_from_args(ns: argparse.Namespace) -> BenchConfig:
    """The bench configuration from the command line (``--quick`` first, explicit options over it)."""
    base: dict[str, Any] = {}
    skip = [s.strip() for s in ns.skip.split(",") if s.strip()]
    if ns.quick:
        base = {k: v for k, v in QUICK.items() if k != "skip_extra"}
        skip += [s for s in QUICK["skip_extra"] if s not in skip]
    explicit = {"instance_duration_s": ns.instance_duration, "run_duration_s": ns.duration,
                "scaling_duration_s": ns.scaling_duration, "transport_messages": ns.transport_messages,
                "secure_repeats": ns.secure_repeats, "routers_repeats": ns.routers_repeats}
    base.update({k: v for k, v in explicit.items() if v is not None})
    if ns.scaling_profiles:
        base["scaling_profiles"] = tuple(x.strip() for x in ns.scaling_profiles.split(";") if x.strip())
    if ns.scaling:
        try:
            base["scaling"] = tuple(int(x) for x in ns.scaling.split(",") if x.strip())
        except ValueError:
            raise ConfigError("--scaling", f"{ns.scaling!r} is not a comma-separated list of sizes") from None
    return BenchConfig(scenario=ns.scenario, overrides=tuple(ns.overrides), scaling_shape=ns.shape,
                       skip=tuple(skip), out=ns.out, quick=ns.quick, **base)


# ---------------------------------------------------------------------------------------------------- solver


def _stats(name: str, ms: Sequence[float], iterations: Sequence[int], failures: int,
           fallbacks: int) -> dict[str, Any]:
    a = np.asarray(ms, dtype=float)
    return {"name": name, "solves": len(a), "first_ms": float(a[0]), "median_ms": float(np.median(a)),
            "p95_ms": float(np.percentile(a, 95)), "max_ms": float(a.max()),
            "iterations_median": float(np.median(iterations)), "failures": failures, "fallbacks": fallbacks}


def solver_label(sc: SolverConfig) -> str:
    """``sqp-hpipm+rti+jit``-style name of a solver configuration."""
    return sc.name + ("+rti" if sc.rti else "") + ("+jit" if sc.jit and sc.name.startswith("sqp-") else "")


def reference_solver(sc: SolverConfig) -> SolverConfig:
    """The IPOPT reference: nlpsol, expand, MUMPS, primal-dual warm start, the configured limits."""
    return SolverConfig(name="ipopt", max_iter=max(sc.max_iter, 200), tol=1e-6, warm_start=True, jit=False,
                        fallback="none")


def rti_solver(sc: SolverConfig) -> SolverConfig:
    """The real-time-iteration variant of the configured solver (``sqp-hpipm`` when it is not an SQP)."""
    if sc.name.startswith("sqp-"):
        return dataclasses.replace(sc, rti=True)
    return SolverConfig(name="sqp-hpipm", rti=True, jit=sc.jit, tol=sc.tol, tol_du=sc.tol_du)


def record_instances(sc: Scenario, duration_s: float) -> list[OcpInstance]:
    """The OCP instances of an in-memory DMPC run of ``sc`` (every agent solves every step)."""
    from orchestrator.processes.harness import run_in_memory

    dmpc = dataclasses.replace(sc, controller="dmpc", duration_s=duration_s, clock="lockstep", plant="sim")
    with recording_instances() as instances:
        run_in_memory(resolve(dmpc), run_id="bench")
    return instances


def bench_solver(sc: Scenario, duration_s: float) -> dict[str, Any]:
    """Replay recorded instances through the configured solver, the IPOPT reference and the RTI option."""
    agent = resolve(sc).agents[0]
    configured = sc.ocp.solver
    solvers = {"solver": configured, "reference": reference_solver(configured), "rti": rti_solver(configured)}
    build_s, ocps = {}, {}
    for key, solver in solvers.items():
        t0 = time.perf_counter()
        ocps[key] = LocalOcp(dataclasses.replace(sc.ocp, solver=solver), agent.airframe, agent.dt_s,
                             agent.rk4_substeps)
        build_s[key] = time.perf_counter() - t0
    instances = record_instances(sc, duration_s)
    owners: dict[int, list[OcpInstance]] = {}
    for inst in instances:
        owners.setdefault(inst.owner, []).append(inst)
    ms: dict[str, list[float]] = {k: [] for k in solvers}
    its: dict[str, list[int]] = {k: [] for k in solvers}
    fails = dict.fromkeys(solvers, 0)
    fallbacks = dict.fromkeys(solvers, 0)
    for sequence in owners.values():
        for ocp in ocps.values():
            ocp.reset_warm_start()
        for inst in sequence:
            for key, ocp in ocps.items():  # interleaved: every solver sees the same machine load
                sol = ocp.replay(inst)
                ms[key].append(sol.solve_ms)
                its[key].append(sol.iterations)
                fails[key] += not sol.success
                fallbacks[key] += " -> ipopt" in sol.status
    out: dict[str, Any] = {}
    for key, solver in solvers.items():
        out[key] = _stats(solver_label(solver), ms[key], its[key], fails[key], fallbacks[key])
        out[key]["build_s"] = build_s[key]
        out[key]["compiled"] = ocps[key].compiled
    out["speedup"] = out["reference"]["median_ms"] / out["solver"]["median_ms"]
    out["instances"] = {"count": len(instances), "agents": len(owners),
                        "source": f"{sc.name} dmpc {duration_s:g} s"}
    return out  # solver, reference, rti, speedup, instances


def bench_accuracy(sc: Scenario) -> dict[str, Any]:
    """Formation metrics of in-memory EDMPC and DMPC runs: configured solver against IPOPT."""
    from orchestrator.processes.harness import run_in_memory
    from orchestrator.results.metrics import compute_metrics

    keys = ("distance_error_min_m", "distance_error_max_m", "shape_error_max_m")
    reference_ocp = dataclasses.replace(sc.ocp, solver=reference_solver(sc.ocp.solver))
    out: dict[str, Any] = {}
    for controller in ("edmpc", "dmpc"):
        row: dict[str, Any] = {}
        for label, ocp in (("solver", sc.ocp), ("reference", reference_ocp)):
            run = dataclasses.replace(sc, controller=controller, ocp=ocp, clock="lockstep", plant="sim")
            row[label] = {k: compute_metrics(run_in_memory(resolve(run), run_id="bench"))["formation"][k]
                          for k in keys}
        row["max_abs_difference_m"] = max(abs(row["solver"][k] - row["reference"][k]) for k in keys)
        out[controller] = row
    out["max_abs_difference_m"] = max(out[c]["max_abs_difference_m"] for c in ("edmpc", "dmpc"))
    return out


# ------------------------------------------------------------------------------------------- runs, scaling


class RssSampler:
    """Memory of one run's processes, read from ``/proc`` while the run goes: the peak RSS (VmHWM) of each, and
    the largest sum over all of them of the proportional set size (PSS: a shared page counts once, split
    between the processes that map it), which is what the run takes of the machine."""

    def __init__(self, run_id: str, period_s: float = 0.25) -> None:
        self.needle = f"--run\0{run_id}\0".encode()
        self.period_s = period_s
        self.peak_kb: dict[int, int] = {}  # agent processes
        self.peak_total_pss_kb = 0
        self.processes_seen: set[int] = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def _loop(self) -> None:
        while not self._stop.wait(self.period_s):
            self.sample()

    def sample(self) -> None:
        """Read VmHWM of every agent process of the run, and the PSS of every process of the run."""
        total = 0
        for entry in os.scandir("/proc"):
            if not entry.name.isdigit():
                continue
            try:
                cmdline = Path(entry.path, "cmdline").read_bytes()
                if self.needle not in cmdline:
                    continue
                total += _proc_kb(Path(entry.path, "smaps_rollup"), "Pss:")
                self.processes_seen.add(int(entry.name))
                if b"-m\0agents\0" in cmdline:
                    kb = _proc_kb(Path(entry.path, "status"), "VmHWM:")
                    self.peak_kb[int(entry.name)] = max(kb, self.peak_kb.get(int(entry.name), 0))
            except (OSError, ValueError):
                continue  # the process ended between the listing and the read
        self.peak_total_pss_kb = max(self.peak_total_pss_kb, total)

    def summary(self) -> dict[str, Any]:
        """Peak RSS per agent: the largest and the mean (MB), how many agent processes were seen, and the run's
        total (MB, the largest sum of PSS; the orchestrator, this process, not counted)."""
        peaks = [kb / 1024 for kb in self.peak_kb.values()]
        return {"peak_rss_mb_per_agent": max(peaks) if peaks else None,
                "mean_peak_rss_mb": float(np.mean(peaks)) if peaks else None, "agents_sampled": len(peaks),
                "memory_mb_total": self.peak_total_pss_kb / 1024 if self.processes_seen else None,
                "processes_sampled": len(self.processes_seen)}


def _proc_kb(path: Path, field: str) -> int:
    """A ``kB`` field of a ``/proc`` file (``VmHWM:`` of status, ``Pss:`` of smaps_rollup); 0 if absent."""
    for line in path.read_text().splitlines():
        if line.startswith(field):
            return int(line.split()[1])
    return 0


def _execute(sc: Scenario, folder: Path, run_id: str, sample_rss: bool = False, secure: bool = False,
             keep_metrics: bool = False) -> dict[str, Any]:
    from orchestrator.processes.run import RunRequest, execute

    t0 = time.perf_counter()
    with RssSampler(run_id) if sample_rss else contextlib.nullcontext() as rss:
        outcome = execute(RunRequest(scenario=sc, out=folder, run_id=run_id, quiet=True, plots=False,
                                     timeouts={"ready_timeout_s": 300.0}, secure=secure))
    timing = outcome.metrics.get("timing", {}) if outcome.metrics else {}
    wall = timing.get("wall_s")
    out = {"status": outcome.status, "exit_code": outcome.exit_code, "elapsed_s": time.perf_counter() - t0,
           "duration_s": sc.duration_s, "wall_s": wall, "startup_s": timing.get("startup_s"),
           "rtf": sc.duration_s / wall if wall else None,
           "transport_ms_per_step": timing.get("transport_ms_per_step"),
           "solves": (outcome.metrics.get("totals") or {}).get("solves") if outcome.metrics else None}
    if outcome.failure:
        out["failure"] = outcome.failure
    if rss is not None:
        out.update(rss.summary())
    if keep_metrics:
        out["metrics"] = {k: v for k, v in (outcome.metrics or {}).items() if k != "timing"}
    return out


def bench_runs(sc: Scenario, duration_s: float | None, root: Path) -> dict[str, Any]:
    """One lockstep run each of EDMPC and DMPC through the real processes."""
    t0 = time.perf_counter()
    runs = {}
    for controller in ("edmpc", "dmpc"):
        run = dataclasses.replace(sc, controller=controller, clock="lockstep", plant="sim",
                                  duration_s=duration_s or sc.duration_s)
        runs[controller] = _execute(run, root / f"run-{controller}", f"bench-{controller}-{os.getpid()}")
    e, d = runs["edmpc"], runs["dmpc"]
    return {"duration_s": e["duration_s"], "wall_s": time.perf_counter() - t0, "rtf_edmpc": e["rtf"],
            "rtf_dmpc": d["rtf"], "transport_ms_per_step": e["transport_ms_per_step"],
            "transport_ms_per_step_dmpc": d["transport_ms_per_step"],
            # the same figure under the name docs/speed.md's targets give it: the stepping wall time not spent on the
            # slowest solve of each step, per step (orchestrator.processes.harness.record_timing)
            "overhead_ms_per_step": e["transport_ms_per_step"],
            "overhead_ms_per_step_dmpc": d["transport_ms_per_step"], "startup_s": e["startup_s"],
            "edmpc": e, "dmpc": d}


def bench_controller(sc: Scenario, duration_s: float | None, root: Path) -> dict[str, Any]:
    """The testbed's cost per step outside the controllers' ``step``, in process and through the processes."""
    from orchestrator.processes.harness import run_in_memory

    out: dict[str, Any] = {"duration_s": duration_s or sc.duration_s}
    for controller in CONTROLLER_BENCH:
        run_sc = dataclasses.replace(sc, controller=controller, clock="lockstep", plant="sim",
                                     duration_s=duration_s or sc.duration_s)
        timing = run_in_memory(resolve(run_sc), f"bench-ctrl-{controller}-{os.getpid()}").timing
        out[controller] = {k: float(timing[k]) for k in ("wall_s", "controller_ms_per_step", "testbed_ms_per_step")}
    run_sc = dataclasses.replace(sc, controller="consensus", clock="lockstep", plant="sim",
                                 duration_s=duration_s or sc.duration_s)
    out["consensus_processes"] = _execute(run_sc, root / "run-consensus", f"bench-consensus-{os.getpid()}")
    out["testbed_ms_per_step"] = out["consensus"]["testbed_ms_per_step"]
    out["processes_ms_per_step"] = out["consensus_processes"]["transport_ms_per_step"]
    return out


def fit_exponent(n: Sequence[float], y: Sequence[float]) -> float | None:
    """b of y = a n^b, least squares in log-log (None with fewer than two usable points)."""
    pts = [(math.log(a), math.log(b)) for a, b in zip(n, y, strict=True) if a and b and a > 0 and b > 0]
    if len(pts) < 2 or len({p[0] for p in pts}) < 2:
        return None
    x, z = np.array(pts).T
    return float(np.polyfit(x, z, 1)[0])


def bench_scaling(sc: Scenario, cfg: BenchConfig, root: Path) -> dict[str, Any]:
    """EDMPC runs of generated formations of each size and delay profile through the processes (``scaling``
    rows; the exponent of wall time in N per profile, ``scaling_exponent`` the first profile's)."""
    from orchestrator.scenarios.generate import FormationSpec, generate

    profiles = cfg.scaling_profiles or ("none", sc.network.profile)
    rows = []
    for profile in profiles:
        for n in cfg.scaling:
            spec = FormationSpec(cfg.scaling_shape, n, base=cfg.scenario if "/" not in cfg.scenario else "paper")
            run = generate(spec, cfg.overrides, controller="edmpc", duration_s=cfg.scaling_duration_s,
                           clock="lockstep", plant="sim", delay_profile=profile)
            tag = f"{n}-{len(rows)}"
            r = _execute(run, root / f"scaling-{tag}", f"bench-n{tag}-{os.getpid()}", sample_rss=True,
                         keep_metrics=True)
            formation = (r.get("metrics") or {}).get("formation") or {}
            rows.append({"n": n, "profile": profile, "scenario": run.name, "wall_s": r["wall_s"],
                         "wall_per_sim_s": r["wall_s"] / run.duration_s if r["wall_s"] else None, "rtf": r["rtf"],
                         "startup_s": r["startup_s"], "peak_rss_mb_per_agent": r.get("peak_rss_mb_per_agent"),
                         "mean_peak_rss_mb": r.get("mean_peak_rss_mb"), "memory_mb_total": r.get("memory_mb_total"),
                         "status": r["status"], "transport_ms_per_step": r["transport_ms_per_step"],
                         "overhead_ms_per_step": r["transport_ms_per_step"],
                         "distance_error_m": [formation.get("distance_error_min_m"),
                                              formation.get("distance_error_max_m")]})
    exponents = {p: fit_exponent([r["n"] for r in rows if r["profile"] == p],
                                 [r["wall_per_sim_s"] for r in rows if r["profile"] == p]) for p in profiles}
    totals = [r["memory_mb_total"] for r in rows if r["memory_mb_total"] is not None]
    return {"scaling": rows, "scaling_exponent": exponents[profiles[0]], "scaling_exponents": exponents,
            "memory_mb_total": max(totals) if totals else None,
            "scaling_settings": {"shape": cfg.scaling_shape, "duration_s": cfg.scaling_duration_s,
                                 "profiles": list(profiles)}}


# ---------------------------------------------------------------------------------------------- transport


def plan_message(sc: Scenario) -> wire.PlanMessage:
    """A plan message of the size the agents broadcast (N+1 genuine samples plus the padding)."""
    agent = resolve(sc).agents[0]
    samples = sc.ocp.horizon_steps + 1 + agent.broadcast.pad_steps
    rng = np.random.default_rng(0)
    return wire.PlanMessage(id=1, seq=1, k=0, states=rng.normal(size=(samples, 12)),
                            frames=np.repeat(np.eye(3)[None], samples, axis=0),
                            genuine=sc.ocp.horizon_steps + 1)


def bench_transport(sc: Scenario, messages: int) -> dict[str, Any]:
    """msgpack encode + decode and Zenoh publish → receive of a plan message."""
    msg = plan_message(sc)
    payload = wire.encode(msg)
    codec = []
    for _ in range(messages):
        t0 = time.perf_counter()
        wire.decode(wire.encode(msg), wire.PlanMessage, sender=1)
        codec.append((time.perf_counter() - t0) * 1e3)
    rtt = np.asarray(transport_latency(messages, payload, ZenohOptions()))
    one_way = rtt / 2
    return {"bytes": len(payload),
            "msgpack": {"median_ms": float(np.median(codec)), "p99_ms": float(np.percentile(codec, 99))},
            "zenoh": {"median_ms": float(np.median(one_way)), "p99_ms": float(np.percentile(one_way, 99)),
                      "round_trip_median_ms": float(np.median(rtt)), "messages": messages}}


# ------------------------------------------------------------------------------------------------- secure


def _overhead_pct(plain: float | None, secure: float | None) -> float | None:
    return None if not plain or secure is None else 100.0 * (secure / plain - 1.0)


def _open_ms(opts: ZenohOptions, times: int) -> float:
    """Median time to open (and then close) a client session, ms."""
    from network.bus import open_session

    ms = []
    for _ in range(times):
        t0 = time.perf_counter()
        session = open_session(opts)
        ms.append(1e3 * (time.perf_counter() - t0))
        session.close()
    return float(np.median(ms))


def secure_transport(sc: Scenario, messages: int, folder: Path) -> dict[str, Any]:
    """What a secure link costs against plain TCP, through a router on loopback: opening a client session, and
    half the round trip of a plan message (mutual TLS, and an access control that checks every message: one
    subject allowed the bench's keys)."""
    from network.bus import free_tcp_port, start_router, tls_files
    from orchestrator.processes import secure

    payload = wire.encode(plan_message(sc))
    me = secure.Identity("bench", 0)
    pki = secure.make_pki(folder / "bench-secrets", [secure.ROUTER, me], "bench")
    everything = secure.Rights(puts=("edmpc/**",), subscribes=("edmpc/**",))
    tcp_ep, tls_ep = f"tcp/127.0.0.1:{free_tcp_port()}", f"tls/127.0.0.1:{free_tcp_port()}"
    plain, tls_opts = ZenohOptions(connect=(tcp_ep,)), ZenohOptions(connect=(tls_ep,), tls=tls_files(pki, me.name))
    with start_router(tcp_ep), start_router(tls_ep, tls=tls_files(pki, secure.ROUTER.name),
                                            access_control=secure.access_control({me: everything})):
        opens = {"tcp_open_ms": _open_ms(plain, 20), "tls_open_ms": _open_ms(tls_opts, 20)}
        tcp = np.asarray(transport_latency(messages, payload, plain)) / 2
        tls = np.asarray(transport_latency(messages, payload, tls_opts)) / 2
    return {"bytes": len(payload), "messages": messages, "tcp_median_ms": float(np.median(tcp)),
            "tls_acl_median_ms": float(np.median(tls)), "tcp_p99_ms": float(np.percentile(tcp, 99)),
            "tls_acl_p99_ms": float(np.percentile(tls, 99)), **opens}


def bench_secure(sc: Scenario, cfg: BenchConfig, root: Path) -> dict[str, Any]:
    """Plain and secure EDMPC lockstep runs, interleaved (the order alternates), and their medians."""
    from orchestrator.processes.launch import LaunchOptions, prepare_secure

    run_sc = dataclasses.replace(sc, controller="edmpc", clock="lockstep", plant="sim",
                                 duration_s=cfg.run_duration_s or sc.duration_s)
    steps = resolve(run_sc).info.steps
    runs: dict[str, list[dict[str, Any]]] = {"plain": [], "secure": []}
    for i in range(cfg.secure_repeats):
        for mode in ("plain", "secure") if i % 2 == 0 else ("secure", "plain"):
            r = _execute(run_sc, root / f"secure-{mode}-{i}", f"bench-{mode}-{i}-{os.getpid()}",
                         secure=mode == "secure", keep_metrics=True)
            r["ms_per_step"] = 1e3 * r["wall_s"] / steps if r["wall_s"] else None
            runs[mode].append(r)
    t0 = time.perf_counter()  # the certificates and the policy of one run of this scenario, alone
    prepare_secure(resolve(run_sc), LaunchOptions(run_dir=root / "pki", run_id="pki", secure=True), "tls/127.0.0.1:0")
    pki_ms = 1e3 * (time.perf_counter() - t0)

    def median(mode: str, key: str) -> float | None:
        return _median([r[key] for r in runs[mode]])

    out: dict[str, Any] = {"duration_s": run_sc.duration_s, "repeats": cfg.secure_repeats, "pki_ms": pki_ms}
    for key in ("startup_s", "ms_per_step", "transport_ms_per_step", "elapsed_s"):
        plain, secure_ = median("plain", key), median("secure", key)
        out[key] = {"plain": plain, "secure": secure_, "overhead_pct": _overhead_pct(plain, secure_)}
    reference = runs["plain"][0]["metrics"]
    out["same_metrics"] = all(r["metrics"] == reference for rs in runs.values() for r in rs)
    out["status"] = sorted({r["status"] for rs in runs.values() for r in rs})
    out["transport"] = t = secure_transport(sc, cfg.transport_messages, root)
    # what secure mode adds to start-up for certain, free of the noise of process start-up: the certificates,
    # and every process opening its session over TLS (an upper bound: they open at once, not one by one)
    processes = len(resolve(run_sc).agents) + 3  # the agents, the network, the plant, the orchestrator
    added = pki_ms + processes * max(t["tls_open_ms"] - t["tcp_open_ms"], 0.0)
    out["startup_added_ms"] = added
    plain_startup = out["startup_s"]["plain"]
    out["startup_added_pct"] = 100 * added / (1e3 * plain_startup) if plain_startup else None
    return out


# ------------------------------------------------------------------------------------------------ routers


def bench_routers(sc: Scenario, cfg: BenchConfig, root: Path) -> dict[str, Any]:
    """EDMPC lockstep runs with one router and with two, interleaved (the order alternates), and their medians."""
    run_sc = dataclasses.replace(sc, controller="edmpc", clock="lockstep", plant="sim",
                                 duration_s=cfg.run_duration_s or sc.duration_s)
    counts = {"one": 1, "two": 2}
    runs: dict[str, list[dict[str, Any]]] = {key: [] for key in counts}
    for i in range(cfg.routers_repeats):
        for key in ("one", "two") if i % 2 == 0 else ("two", "one"):
            deployed = dataclasses.replace(run_sc, deployment=DeploymentSection(routers=counts[key]))
            runs[key].append(_execute(deployed, root / f"routers-{key}-{i}", f"bench-routers-{key}-{i}-{os.getpid()}",
                                      keep_metrics=True))
    behind = router_of(dataclasses.replace(run_sc, deployment=DeploymentSection(routers=2)))
    out: dict[str, Any] = {"duration_s": run_sc.duration_s, "repeats": cfg.routers_repeats,
                           "placement": [sorted(i for i, r in behind.items() if r == n) for n in (0, 1)]}
    for key, rs in runs.items():
        out[key] = {name: _median([r[name] for r in rs]) for name in ("wall_s", "startup_s", "elapsed_s")}
    one, two = out["one"]["wall_s"], out["two"]["wall_s"]
    out["wall_ratio"] = two / one if one and two is not None else None
    reference = runs["one"][0]["metrics"]
    out["metrics_equal"] = all(r["metrics"] == reference for rs in runs.values() for r in rs)
    out["status"] = sorted({r["status"] for rs in runs.values() for r in rs})
    return out


def _median(values: Sequence[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return float(np.median(known)) if known else None


# ------------------------------------------------------------------------------------------------- report


def bench_recording(run: dict[str, Any], folder: Path, repeats: int = 3) -> dict[str, Any]:
    """What ``run.mcap`` costs: writing it from a lockstep run's folder (best of ``repeats``), against the
    run's stepping wall time and the whole ``up``; and its size."""
    from orchestrator.results.record import load_run
    from orchestrator.results.scene import write_mcap

    rec = load_run(folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        path = write_mcap(folder, rec, manifest)
        times.append(time.perf_counter() - t0)
    write_s = min(times)
    return {"write_s": write_s, "bytes": path.stat().st_size, "steps": rec.steps_recorded,
            "share_of_run_wall": write_s / run["wall_s"] if run.get("wall_s") else None,
            "share_of_up": write_s / run["elapsed_s"] if run.get("elapsed_s") else None}


def _target(name: str, value: float | None, op: str, bound: float, unit: str) -> dict[str, Any]:
    met = None if value is None else (value <= bound if op == "<=" else value >= bound)
    return {"name": name, "value": value, "target": f"{op} {bound:g}{unit}", "met": met}


FINISHED = ("completed", "diverged")  # run statuses of a run that stepped to its end


def targets(result: dict[str, Any]) -> list[dict[str, Any]]:
    """The speed targets (docs/speed.md) against the measured values (those measured in this bench)."""
    out = []
    if "solver" in result:
        out += [_target("solver median", result["solver"]["median_ms"], "<=", 2, " ms"),
                _target("solver p95", result["solver"]["p95_ms"], "<=", 6, " ms"),
                _target("speedup over IPOPT", result["speedup"], ">=", 4, "x"),
                _target("RTI median", result["rti"]["median_ms"], "<=", 3, " ms")]
    a = result.get("accuracy")
    if a:
        out.append(_target("closed-loop metrics vs IPOPT", a["max_abs_difference_m"], "<=", 0.01, " m"))
    r = result.get("run")
    if r:
        out += [_target(f"RTF EDMPC ({r['duration_s']:g} s run)", r["rtf_edmpc"], ">=", 50, ""),
                _target(f"RTF DMPC ({r['duration_s']:g} s run)", r["rtf_dmpc"], ">=", 20, ""),
                _target("work outside the solver (EDMPC)", r["overhead_ms_per_step"], "<=", 2, " ms/step"),
                _target("start-up (warm caches)", result.get("startup_s"), "<=", 5, " s")]
    c = result.get("controller")
    if c:
        out += [_target("testbed per step outside the controller (in process)", c["testbed_ms_per_step"], "<=", 2,
                        " ms/step"),
                _target("the same through the processes (consensus)", c["processes_ms_per_step"], "<=", 2,
                        " ms/step")]
    rows = result.get("scaling")
    if rows:
        first = result["scaling_settings"]["profiles"][0]
        at_40 = [row for row in rows if row["n"] == 40 and row["profile"] == first]
        big = max(rows, key=lambda row: row["n"])
        peaks = [row["peak_rss_mb_per_agent"] for row in rows if row["peak_rss_mb_per_agent"] is not None]
        out += [_target(f"RTF at N = 40 ({first})", at_40[0]["rtf"] if at_40 else None, ">=", 2, ""),
                _target(f"wall-time exponent in N ({first})", result.get("scaling_exponent"), "<=", 1.2, ""),
                # the target "finish a 60 s run": a run that lost its formation (diverged) has finished too
                _target(f"N = {big['n']} runs finished", float(all(row["status"] in FINISHED for row in rows
                                                                    if row["n"] == big["n"])), ">=", 1, ""),
                _target("peak RSS per agent", max(peaks) if peaks else None, "<=", 250, " MB"),
                _target("memory of the largest run (PSS)", result.get("memory_mb_total"), "<=", 24 * 1024, " MB")]
    t = result.get("transport")
    if t:
        out.append(_target("plan publish->receive median", t["zenoh"]["median_ms"], "<=", 1, " ms"))
    sec = result.get("secure")
    if sec:
        out += [_target("secure start-up overhead", sec["startup_s"]["overhead_pct"], "<=", 10, " %"),
                _target("secure start-up, added for certain", sec["startup_added_pct"], "<=", 10, " %"),
                _target("secure per-step overhead", sec["ms_per_step"]["overhead_pct"], "<=", 10, " %")]
    rt = result.get("routers")
    if rt:
        out.append(_target("two-router wall ratio", rt["wall_ratio"], "<=", 1.10, ""))
    rec = result.get("recording")
    if rec:
        share = rec["share_of_run_wall"]
        out += [_target("run.mcap writing / lockstep run wall", None if share is None else 100 * share, "<=", 5, " %"),
                _target(f"run.mcap size ({rec['steps']} steps)", rec["bytes"] / 1e6, "<=", 20, " MB")]
    return out


def _f(v: Any, spec: str = ".2f") -> str:
    return "n/a" if v is None else format(v, spec) if isinstance(v, (int, float)) else str(v)


def format_table(result: dict[str, Any]) -> str:
    """The readable report."""
    lines = [f"bench: scenario {result['scenario']}, solver {result['solver_config']}"
             + (" (--quick)" if result["quick"] else ""), ""]
    if "solver" in result:
        s = result
        lines += [f"OCP solves ({s['instances']['count']} instances of {s['instances']['agents']} agents: "
                  f"{s['instances']['source']}), wall ms per solve",
                  f"  {'':10s} {'name':22s} {'first':>8s} {'median':>8s} {'p95':>8s} {'max':>8s} "
                  f"{'iter':>5s} {'fail':>5s} {'fallb':>5s} {'build s':>8s}"]
        for key in ("solver", "reference", "rti"):
            r = s[key]
            lines.append(f"  {key:10s} {r['name']:22s} {_f(r['first_ms'], '8.2f')} "
                         f"{_f(r['median_ms'], '8.2f')} {_f(r['p95_ms'], '8.2f')} {_f(r['max_ms'], '8.2f')} "
                         f"{_f(r['iterations_median'], '5.1f')} {r['failures']:5d} {r['fallbacks']:5d} "
                         f"{_f(r['build_s'], '8.2f')}")
        lines += [f"  speedup (reference median / solver median): {s['speedup']:.1f}x", ""]
    a = result.get("accuracy")
    if a:
        lines.append("closed-loop formation metrics, solver vs IPOPT (m): "
                     "min / max distance error, max shape error")
        for c in ("edmpc", "dmpc"):
            row = a[c]
            fmt = " / ".join(f"{row['solver'][k]:+.4f} vs {row['reference'][k]:+.4f}" for k in row["solver"])
            lines.append(f"  {c:6s} {fmt}  (max |diff| {row['max_abs_difference_m'] * 100:.2f} cm)")
        lines.append("")
    r = result.get("run")
    if r:
        lines.append(f"full lockstep runs through the processes ({r['duration_s']:g} s)")
        for c in ("edmpc", "dmpc"):
            x = r[c]
            lines.append(f"  {c:6s} {x['status']:9s} wall {_f(x['wall_s'])} s  RTF {_f(x['rtf'], '.1f')}  "
                         f"start-up {_f(x['startup_s'])} s  "
                         f"transport {_f(x['transport_ms_per_step'])} ms/step  solves {_f(x['solves'], 'd')}")
        lines.append("")
    c = result.get("controller")
    if c:
        lines.append(f"the testbed's cost outside the controllers' step, per step of the formation "
                     f"({c['duration_s']:g} s lockstep runs)")
        for name in CONTROLLER_BENCH:
            x = c[name]
            lines.append(f"  {name:9s} in process: wall {x['wall_s']:.2f} s, inside step "
                         f"{x['controller_ms_per_step']:.3f} ms/step, outside {x['testbed_ms_per_step']:.3f} ms/step")
        p = c["consensus_processes"]
        lines += [f"  consensus through the processes: {p['status']}, outside step (critical path) "
                  f"{_f(p['transport_ms_per_step'], '.3f')} ms/step, wall {_f(p['wall_s'])} s", ""]
    rec = result.get("recording")
    if rec:
        lines += [f"run.mcap of the EDMPC run: written in {rec['write_s']:.3f} s "
                  f"({_f(100 * rec['share_of_run_wall'] if rec['share_of_run_wall'] else None, '.1f')} % of its "
                  f"stepping wall time, {_f(100 * rec['share_of_up'] if rec['share_of_up'] else None, '.1f')} % of "
                  f"the whole up), {rec['bytes'] / 1e6:.2f} MB", ""]
    if result.get("scaling"):
        settings = result["scaling_settings"]
        lines.append(f"scaling: EDMPC, {settings['shape']} formations, {settings['duration_s']:g} s runs")
        lines.append(f"  {'N':>4s} {'profile':22s} {'status':9s} {'wall/sim s':>10s} {'RTF':>6s} {'start-up s':>10s} "
                     f"{'overhead ms':>11s} {'RSS MB/agent':>12s} {'PSS MB all':>10s} {'distance error m':>17s}")
        for row in result["scaling"]:
            lo, hi = row["distance_error_m"]
            lines.append(f"  {row['n']:4d} {row['profile']:22s} {row['status']:9s} "
                         f"{_f(row['wall_per_sim_s'], '10.3f')} {_f(row['rtf'], '6.2f')} "
                         f"{_f(row['startup_s'], '10.2f')} {_f(row['overhead_ms_per_step'], '11.2f')} "
                         f"{_f(row['peak_rss_mb_per_agent'], '12.0f')} {_f(row['memory_mb_total'], '10.0f')} "
                         f"  [{_f(lo, '+.2f')}, {_f(hi, '+.2f')}]")
        lines += ["  fitted exponent of wall time in N: " + ", ".join(
            f"{p} {_f(x)}" for p, x in result["scaling_exponents"].items()), ""]
    t = result.get("transport")
    if t:
        lines += [f"transport of a plan message ({t['bytes']} bytes)",
                  f"  msgpack encode+decode  median {t['msgpack']['median_ms']:.3f} ms  p99 "
                  f"{t['msgpack']['p99_ms']:.3f} ms",
                  f"  zenoh publish->receive median {t['zenoh']['median_ms']:.3f} ms  "
                  f"p99 {t['zenoh']['p99_ms']:.3f} ms  "
                  f"(half of the round trip, {t['zenoh']['messages']} messages)",
                  ""]
    sec = result.get("secure")
    if sec:
        lines += [f"secure mode: {sec['repeats']} plain and {sec['repeats']} secure EDMPC runs "
                  f"({sec['duration_s']:g} s, interleaved), medians; the same metrics in every run: "
                  f"{sec['same_metrics']}",
                  f"  {'':24s} {'plain':>9s} {'secure':>9s} {'overhead':>9s}"]
        for key, label in (("startup_s", "start-up s"), ("ms_per_step", "wall ms/step"),
                           ("transport_ms_per_step", "transport ms/step"), ("elapsed_s", "whole up s")):
            row = sec[key]
            lines.append(f"  {label:24s} {_f(row['plain'], '9.3f')} {_f(row['secure'], '9.3f')} "
                         f"{_f(row['overhead_pct'], '8.1f')}%")
        t = sec["transport"]
        lines += [f"  certificates and policy of a run: {sec['pki_ms']:.1f} ms; a session opens in "
                  f"{t['tcp_open_ms']:.2f} ms (tcp), {t['tls_open_ms']:.2f} ms (tls): start-up gains at most "
                  f"{sec['startup_added_ms']:.0f} ms ({_f(sec['startup_added_pct'], '.1f')} % of the plain median)",
                  f"  plan publish->receive ({t['bytes']} bytes): tcp median {t['tcp_median_ms']:.3f} ms, "
                  f"tls + access control median {t['tls_acl_median_ms']:.3f} ms", ""]
    rt = result.get("routers")
    if rt:
        lines += [f"two Zenoh routers, linked (agents {rt['placement'][0]} behind router 0, {rt['placement'][1]} "
                  f"behind router 1): {rt['repeats']} one-router and {rt['repeats']} two-router EDMPC runs "
                  f"({rt['duration_s']:g} s, interleaved), medians; the same metrics in every run: "
                  f"{rt['metrics_equal']}",
                  f"  {'':12s} {'wall s':>9s} {'start-up s':>11s} {'whole up s':>11s}"]
        for key in ("one", "two"):
            row = rt[key]
            lines.append(f"  {key + (' routers' if key == 'two' else ' router'):12s} {_f(row['wall_s'], '9.3f')} "
                         f"{_f(row['startup_s'], '11.3f')} {_f(row['elapsed_s'], '11.3f')}")
        lines += [f"  wall ratio (two / one): {_f(rt['wall_ratio'], '.3f')}", ""]
    if result.get("startup_s") is not None:
        lines += [f"start-up (up -> first step, warm caches): {result['startup_s']:.2f} s", ""]
    lines.append("targets (reported, not asserted)")
    for tg in result["targets"]:
        mark = {True: "met", False: "MISSED", None: "n/a"}[tg["met"]]
        lines.append(f"  {tg['name']:36s} {_f(tg['value'], '.3g'):>10s}  {tg['target']:>10s}  {mark}")
    return "\n".join(lines)


@contextlib.contextmanager
def _folder(out: Path | None) -> Iterator[Path]:
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        yield out
        return
    tmp = Path(tempfile.mkdtemp(prefix="edmpc-bench-"))
    try:
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def bench(cfg: BenchConfig) -> dict[str, Any]:
    """Run the sections of ``cfg``; returns the JSON-able result."""
    sc = load_scenario(cfg.scenario, cfg.overrides)
    result: dict[str, Any] = {"scenario": sc.name, "solver_config": solver_label(sc.ocp.solver),
                              "quick": cfg.quick, "skipped": list(cfg.skip)}
    t0 = time.perf_counter()
    if "solver" not in cfg.skip:
        result.update(bench_solver(sc, cfg.instance_duration_s))
    else:  # warm the compiled-solver cache so the runs' start-up is measured warm
        agent = resolve(sc).agents[0]
        LocalOcp(sc.ocp, agent.airframe, agent.dt_s, agent.rk4_substeps)
    if "accuracy" not in cfg.skip:
        result["accuracy"] = bench_accuracy(sc)
    with _folder(cfg.out) as root:
        if "run" not in cfg.skip:
            result["run"] = bench_runs(sc, cfg.run_duration_s, root)
            result["startup_s"] = result["run"]["startup_s"]
            result["overhead_ms_per_step"] = result["run"]["overhead_ms_per_step"]
            if result["run"]["edmpc"]["status"] == "completed":
                result["recording"] = bench_recording(result["run"]["edmpc"], root / "run-edmpc")
        if "controller" not in cfg.skip:
            result["controller"] = bench_controller(sc, cfg.run_duration_s, root)
        if "scaling" not in cfg.skip:
            result.update(bench_scaling(sc, cfg, root))
        if "secure" not in cfg.skip:
            result["secure"] = bench_secure(sc, cfg, root)
        if "routers" not in cfg.skip:
            result["routers"] = bench_routers(sc, cfg, root)
    if "transport" not in cfg.skip:
        result["transport"] = bench_transport(sc, cfg.transport_messages)
    result["bench_s"] = time.perf_counter() - t0
    result["targets"] = targets(result)
    return result


def _failed_runs(result: dict[str, Any]) -> list[str]:
    runs = result.get("run") or {}
    bad = [f"run {c}" for c in ("edmpc", "dmpc") if runs and runs[c]["status"] == "failed"]
    ctrl = (result.get("controller") or {}).get("consensus_processes")
    bad += ["controller section's consensus run"] if ctrl and ctrl["status"] == "failed" else []
    bad += [f"scaling N = {row['n']} ({row['profile']})" for row in result.get("scaling") or []
            if row["status"] == "failed"]
    bad += ["secure runs"] if "failed" in (result.get("secure") or {}).get("status", []) else []
    bad += ["routers runs"] if "failed" in (result.get("routers") or {}).get("status", []) else []
    return bad


def run(ns: argparse.Namespace) -> int:
    """Run the benchmarks and print the table (or, with ``--json``, one JSON object)."""
    cfg = config_from_args(ns)
    result = bench(cfg)
    if ns.json:
        print(json.dumps(result, default=float))
    else:
        print(format_table(result))
    failed = _failed_runs(result)
    if failed:
        log.error("bench: %s failed (see the run folders%s)", ", ".join(failed),
                  f" in {cfg.out}" if cfg.out else "; rerun with --out DIR to keep them")
        return EXIT_FAILED
    return EXIT_OK
