"""The run sections: full runs through the processes, the controller's cost, the recording, the scaling of
generated formations, and the memory of a run's processes."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from orchestrator.experiments.bench.config import CONTROLLER_BENCH, BenchConfig
from orchestrator.experiments.bench.report import FINISHED
from orchestrator.scenarios import Scenario, resolve

log = logging.getLogger(__name__)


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
             keep_metrics: bool = False, trace: bool = False) -> dict[str, Any]:
    from orchestrator.processes.run import RunRequest, execute

    t0 = time.perf_counter()
    with RssSampler(run_id) if sample_rss else contextlib.nullcontext() as rss:
        outcome = execute(RunRequest(scenario=sc, out=folder, run_id=run_id, quiet=True, plots=False,
                                     timeouts={"ready_timeout_s": 300.0}, secure=secure, trace=trace))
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


def bench_trace(sc: Scenario, duration_s: float | None, root: Path) -> dict[str, Any]:
    """One EDMPC lockstep run through the processes with every process traced (``up --trace``): the per-hop
    table of a step (:func:`network.trace.hops`), and the run's real-time factor (against the run section's,
    untraced, where it ran: what tracing costs)."""
    from network import trace

    run = dataclasses.replace(sc, controller="edmpc", clock="lockstep", plant="sim",
                              duration_s=duration_s or sc.duration_s)
    folder = root / "run-trace"
    out = _execute(run, folder, f"bench-trace-{os.getpid()}", trace=True)
    out["hops"] = [h.to_dict() for h in trace.hops(trace.load(folder / "logs"))] if out["status"] in FINISHED else []
    return out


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
            totals = (r.get("metrics") or {}).get("totals") or {}
            rows.append({"n": n, "profile": profile, "scenario": run.name, "wall_s": r["wall_s"],
                         "wall_per_sim_s": r["wall_s"] / run.duration_s if r["wall_s"] else None, "rtf": r["rtf"],
                         "startup_s": r["startup_s"], "peak_rss_mb_per_agent": r.get("peak_rss_mb_per_agent"),
                         "mean_peak_rss_mb": r.get("mean_peak_rss_mb"), "memory_mb_total": r.get("memory_mb_total"),
                         "status": r["status"], "transport_ms_per_step": r["transport_ms_per_step"],
                         "overhead_ms_per_step": r["transport_ms_per_step"],
                         "distance_error_m": [formation.get("distance_error_min_m"),
                                              formation.get("distance_error_max_m")],
                         "solves": totals.get("solves"), "solver_fallbacks": totals.get("solver_fallbacks")})
    exponents = {p: fit_exponent([r["n"] for r in rows if r["profile"] == p],
                                 [r["wall_per_sim_s"] for r in rows if r["profile"] == p]) for p in profiles}
    totals = [r["memory_mb_total"] for r in rows if r["memory_mb_total"] is not None]
    return {"scaling": rows, "scaling_exponent": exponents[profiles[0]], "scaling_exponents": exponents,
            "memory_mb_total": max(totals) if totals else None,
            "scaling_settings": {"shape": cfg.scaling_shape, "duration_s": cfg.scaling_duration_s,
                                 "profiles": list(profiles)}}



def _median(values: Sequence[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return float(np.median(known)) if known else None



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
