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
- ``trace``: an EDMPC lockstep run through the processes with every process traced (``up --trace``,
  :mod:`network.trace`): ``hops``, the per-hop table of its steps (each message kind's transit from its
  publisher to each receiving process, the wait in each role's inbox, the agents' step, the plant's turn-around,
  the step's wall time, each role's CPU time per step), and its ``rtf`` against the untraced run's;
- ``controller``: what the testbed costs a controller per step, outside its own ``step``: lockstep runs of
  ``edmpc`` and ``consensus`` in the in-memory harness, where one thread runs everything, so the stepping wall
  time not spent inside the controllers' ``step`` calls (timed by the agent node) is the node, the wire's
  encoding and validation, the network emulator, the plant and the recorder (``testbed_ms_per_step``, the sum
  over the formation's agents); and the same ``consensus`` run through the processes, whose step is its whole
  account (``solve_ms``), so its ``transport_ms_per_step`` is what Zenoh and the processes add per step on the
  critical path;
- ``scaling`` (only with ``--scaling N,N,...``: the long one): EDMPC runs of generated formations (``gen:SHAPE:N``)
  through the processes, each size with every delay profile of ``--scaling-profiles`` (τ = 1 and the scenario's):
  wall time per simulated second, peak RSS of the agent processes (VmHWM from ``/proc``), the memory of all the
  run's processes (``memory_mb_total``: the largest sum of their PSS seen; the orchestrator is the bench's own
  process and not counted), the distance error, and per profile the exponent of a power law fitted to wall time
  against N;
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
when every section ran, 3 when a run failed, 2 on a bad option. A progress line goes to stderr as each section
starts and ends; ``section_s`` holds their wall times.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from agents.ocp import LocalOcp
from network.runtime import EXIT_FAILED, EXIT_OK
from orchestrator.experiments.bench.config import SECTIONS, BenchConfig, add_arguments, config_from_args
from orchestrator.experiments.bench.deployment import bench_routers, bench_secure, bench_transport, plan_message
from orchestrator.experiments.bench.report import format_table, targets
from orchestrator.experiments.bench.runs import (
    RssSampler,
    bench_controller,
    bench_recording,
    bench_runs,
    bench_scaling,
    bench_trace,
    fit_exponent,
)
from orchestrator.experiments.bench.solver import bench_accuracy, bench_solver, solver_label
from orchestrator.results.progress import Display
from orchestrator.scenarios import load_scenario, resolve

__all__ = ["SECTIONS", "BenchConfig", "RssSampler", "add_arguments", "bench", "config_from_args", "fit_exponent",
           "format_table", "plan_message", "run", "sections_to_run", "targets"]

log = logging.getLogger(__name__)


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


class _Progress:
    """One line on stderr as each section starts and as it ends, with its wall time (kept in ``section_s``)."""

    def __init__(self, sections: list[str]) -> None:
        self.sections, self.seconds = sections, {}
        self.display = Display(sys.stderr)  # stdout is the table's, or --json's object

    @contextlib.contextmanager
    def section(self, name: str, what: str) -> Iterator[None]:
        tag = f"bench [{self.sections.index(name) + 1}/{len(self.sections)}] {name}"
        self.display.line(f"{tag}: {what} ...")
        t0 = time.perf_counter()
        yield
        self.seconds[name] = time.perf_counter() - t0
        self.display.line(f"{tag}: done in {self.seconds[name]:.0f} s")


def sections_to_run(cfg: BenchConfig) -> list[str]:
    """The sections ``cfg`` runs, in order: all but the skipped ones, and scaling only with sizes to fly."""
    return [s for s in SECTIONS if s not in cfg.skip and (s != "scaling" or cfg.scaling)]


def bench(cfg: BenchConfig) -> dict[str, Any]:
    """Run the sections of ``cfg``; returns the JSON-able result."""
    sc = load_scenario(cfg.scenario, cfg.overrides)
    todo = sections_to_run(cfg)
    result: dict[str, Any] = {"scenario": sc.name, "solver_config": solver_label(sc.ocp.solver),
                              "quick": cfg.quick, "skipped": [s for s in SECTIONS if s not in todo]}
    progress = _Progress(todo)
    t0 = time.perf_counter()
    if "solver" in todo:
        with progress.section("solver", f"{cfg.instance_duration_s:g} s of DMPC solves, replayed by 3-4 solvers"):
            result.update(bench_solver(sc, cfg.instance_duration_s))
    else:  # warm the compiled-solver cache so the runs' start-up is measured warm
        agent = resolve(sc).agents[0]
        LocalOcp(sc.ocp, agent.airframe, agent.dt_s, agent.rk4_substeps)
    if "accuracy" in todo:
        with progress.section("accuracy", "in-memory EDMPC and DMPC runs, the solver against IPOPT"):
            result["accuracy"] = bench_accuracy(sc)
    with _folder(cfg.out) as root:
        if "run" in todo:
            with progress.section("run", "EDMPC and DMPC lockstep runs through the processes, run.mcap"):
                result["run"] = bench_runs(sc, cfg.run_duration_s, root)
                result["startup_s"] = result["run"]["startup_s"]
                result["overhead_ms_per_step"] = result["run"]["overhead_ms_per_step"]
                if result["run"]["edmpc"]["status"] == "completed":
                    result["recording"] = bench_recording(result["run"]["edmpc"], root / "run-edmpc")
        if "trace" in todo:
            with progress.section("trace", "an EDMPC lockstep run with every process traced: the per-hop table"):
                result["trace"] = bench_trace(sc, cfg.run_duration_s, root)
        if "controller" in todo:
            with progress.section("controller", "the testbed's cost outside a controller's step"):
                result["controller"] = bench_controller(sc, cfg.run_duration_s, root)
        if "scaling" in todo:
            sizes = ",".join(str(n) for n in cfg.scaling)
            with progress.section("scaling", f"generated formations of N = {sizes} through the processes"):
                result.update(bench_scaling(sc, cfg, root))
        if "secure" in todo:
            with progress.section("secure", f"{cfg.secure_repeats} plain and secure runs each"):
                result["secure"] = bench_secure(sc, cfg, root)
        if "routers" in todo:
            with progress.section("routers", f"{cfg.routers_repeats} one- and two-router runs each"):
                result["routers"] = bench_routers(sc, cfg, root)
    if "transport" in todo:
        with progress.section("transport", f"{cfg.transport_messages} plan messages, msgpack and Zenoh"):
            result["transport"] = bench_transport(sc, cfg.transport_messages)
    result["bench_s"] = time.perf_counter() - t0
    result["section_s"] = progress.seconds
    result["targets"] = targets(result)
    return result


def _failed_runs(result: dict[str, Any]) -> list[str]:
    runs = result.get("run") or {}
    bad = [f"run {c}" for c in ("edmpc", "dmpc") if runs and runs[c]["status"] == "failed"]
    ctrl = (result.get("controller") or {}).get("consensus_processes")
    bad += ["controller section's consensus run"] if ctrl and ctrl["status"] == "failed" else []
    bad += ["trace section's run"] if (result.get("trace") or {}).get("status") == "failed" else []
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
