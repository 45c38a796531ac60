"""The solver sections: recorded OCP instances replayed through the configured solver, IPOPT and the
real-time iteration; the closed-loop accuracy against IPOPT."""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from agents.config import SolverConfig
from agents.hpipm import select
from agents.ocp import LocalOcp, OcpInstance, recording_instances
from orchestrator.scenarios import Scenario, resolve

log = logging.getLogger(__name__)


def _stats(name: str, ms: Sequence[float], iterations: Sequence[int], failures: int,
           fallbacks: int) -> dict[str, Any]:
    a = np.asarray(ms, dtype=float)
    return {"name": name, "solves": len(a), "first_ms": float(a[0]), "median_ms": float(np.median(a)),
            "p95_ms": float(np.percentile(a, 95)), "max_ms": float(a.max()),
            "iterations_median": float(np.median(iterations)), "failures": failures, "fallbacks": fallbacks}


def solver_label(sc: SolverConfig) -> str:
    """``sqp-hpipm+rti+jit``-style name of a solver configuration (``sqp-native`` is always compiled, and says
    ``+haswell`` when it links the installed Haswell hpipm, :mod:`agents.hpipm`)."""
    jit = sc.jit and sc.name.startswith("sqp-") and sc.name != "sqp-native"
    haswell = sc.name == "sqp-native" and select(sc.hpipm)[0].name == "haswell"
    return sc.name + ("+rti" if sc.rti else "") + ("+jit" if jit else "") + ("+haswell" if haswell else "")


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
    """Replay recorded instances through the configured solver, the IPOPT reference and the RTI option; for
    ``sqp-native`` also through ``sqp-hpipm`` (casadi's sqpmethod: the same SQP), so that what the compiled loop
    buys is measured in the same run; and when it links the Haswell hpipm, through casadi's wheel's hpipm too
    (``wheel``: what that build buys)."""
    agent = resolve(sc).agents[0]
    configured = sc.ocp.solver
    solvers = {"solver": configured, "reference": reference_solver(configured), "rti": rti_solver(configured)}
    if configured.name == "sqp-native":
        solvers["sqpmethod"] = dataclasses.replace(configured, name="sqp-hpipm")
        if select(configured.hpipm)[0].name != "wheel":
            solvers["wheel"] = dataclasses.replace(configured, hpipm="wheel")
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
    if "sqpmethod" in out:
        out["speedup_sqpmethod"] = out["sqpmethod"]["median_ms"] / out["solver"]["median_ms"]
    if "wheel" in out:
        out["speedup_wheel"] = out["wheel"]["median_ms"] / out["solver"]["median_ms"]
    out["instances"] = {"count": len(instances), "agents": len(owners),
                        "source": f"{sc.name} dmpc {duration_s:g} s"}
    return out  # solver, reference, rti, speedup, instances (and sqpmethod, speedup_sqpmethod, wheel, speedup_wheel)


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
