"""Shared fixtures: the orchestrator as a real process in its own process group, stopped through it."""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from common.stacks import DUMP_SIGNAL

# The CLI tests send SIGINT as a terminal's Ctrl-C does. A shell without job control starts a background command
# with SIGINT ignored, and every child inherits that (a sweep started so rightly keeps ignoring it, and such a test
# would see a sweep that runs to its end): give this process a handler, so that its children start with SIGINT's
# default, as under a terminal
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

# The realtime factor of the five-vehicle flights on PX4's own SIH physics (realtime.factor, PX4_SIM_SPEED_FACTOR);
# the hil plant flies in lockstep and needs none. Five PX4 SIH
# instances take about 21 % of a core each on the 2-core test machines (two thirds of it kernel time, their timers:
# `python -m orchestrator up --plant px4 ...` under psutil; 7 % when the build was made), and the run's own processes
# about one core more at 1x: the flight cannot keep real time there. Measured at 1x on 2 cores: 420-727 of 750
# deadlines missed and the formation diverged in 6 of 6 runs, on main and on the commit whose CI flew it the day
# before. At half speed every step has twice its wall time (16 of 750 missed, within [-0.44, +0.77] m on a quiet
# machine), but CI once saw the formation lose its shape at half speed (keeping-phase error up to +1.77 m, rms
# 0.67 m): SIH flies on the wall clock, so a busy machine costs it tracking, not only deadlines. A quarter speed gives
# every step four times its wall time. With 4 cores or more, the flights are made at 1x.
# (the cores this process may use; macOS has no sched_getaffinity, so there all of them)
_CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
PX4_FIVE_REALTIME_FACTOR = 1.0 if _CORES >= 4 else 0.25

def assert_hil_paper_flight(m: dict, max_error_m: float = 3.0, rms_m: float = 0.6) -> None:
    """The bounds a five-vehicle lockstep flight of the paper scenario with PX4 inside (the hil plant, 60 s,
    seed 0, typical sensors) is held to, natively or in containers. Lockstep: no deadline can be missed on any
    machine. Two runs of one seed are not the same run: PX4's own threads order their work within a sensor period
    as the machine lets them, and a follower's excursion of 0.3-1 m comes or not (docs/px4.md, Determinism: one CI
    run's extremes lay 0.70 m apart, its container run at +1.07 m, its native run at +0.37 m). So the bounds hold
    what the runs reached with margin for that, not one run's numbers; a wrong frame, sign or setpoint time sends
    the followers metres away, past them, and an estimate adrift by metres fails its own bound. ``max_error_m``
    and ``rms_m``: the keeping-phase distance error's largest value and rms (edmpc-safe's test sets its own, from
    its flights)."""
    assert m["steps"] == 300 and not m["diverged"], m
    assert m["totals"]["solver_failures"] == 0 and m["totals"]["deadline_misses"] == 0, m["totals"]
    f = m["formation"]
    assert -1.0 <= f["distance_error_min_m"] and f["distance_error_max_m"] <= max_error_m, f
    assert f["distance_error_rms_m"] <= rms_m, f
    est = m["estimation"]  # PX4's EKF against the plant's truth, recorded and scored apart
    assert est["position_error_rms_m"] < 0.15 and est["position_error_max_m"] < 0.5, est  # 0.05 and 0.19 m seen


# How far a run's figures may lie from the same run's on another machine: their last bits follow the CPU's kernels
# (numpy's AVX-512 loops, the OpenBLAS kernel OPENBLAS_CORETYPE names or the CPU gets). On an AVX-512 machine with
# OPENBLAS_CORETYPE=Haswell (2026-12-24) the golden runs moved by 1.0e-11 m at most, every count unchanged.
FLOAT_ROUNDING = 1e-9


def figures(tree: object, path: str = "") -> dict[str, object]:
    """A metrics tree flattened to {".formation.distance_error_max_m": value, ...}."""
    if isinstance(tree, dict):
        return {k: v for key, sub in tree.items() for k, v in figures(sub, f"{path}.{key}").items()}
    if isinstance(tree, list):
        return {k: v for i, sub in enumerate(tree) for k, v in figures(sub, f"{path}[{i}]").items()}
    return {path: tree}


def assert_same_run(got: dict[str, Any], expected: dict[str, Any], float_tol: float = FLOAT_ROUNDING) -> None:
    """Two metrics trees of one run: the same keys, every count, flag and name equal, every float within
    ``float_tol`` (a float that is not finite, or is where the other is not, must be equal)."""
    got_f, exp_f = figures(json.loads(json.dumps(got))), figures(json.loads(json.dumps(expected)))
    assert got_f.keys() == exp_f.keys(), sorted(got_f.keys() ^ exp_f.keys())
    floats = [k for k, v in exp_f.items() if isinstance(v, float) and isinstance(got_f[k], float)
              and math.isfinite(v) and math.isfinite(got_f[k])]
    def exact(tree: dict[str, object]) -> dict[str, object]:  # NaN as a word, so that NaN equals NaN
        return {k: repr(v) if isinstance(v, float) else v for k, v in tree.items() if k not in floats}
    assert exact(got_f) == exact(exp_f)
    worst = max(((abs(got_f[k] - exp_f[k]), k) for k in floats), default=(0.0, ""))
    assert worst[0] <= float_tol, worst


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid exists (and is not a zombie)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


def poll(condition: Callable[[], Any], timeout_s: float, every_s: float = 0.05) -> Any:
    """Poll ``condition`` until it is truthy or ``timeout_s`` has passed; its last value."""
    deadline = time.monotonic() + timeout_s
    while not (value := condition()) and time.monotonic() <= deadline:
        time.sleep(every_s)  # a bounded poll of a condition, not a synchronising sleep
    return value


def wait_for(condition: Callable[[], Any], timeout_s: float, what: str, every_s: float = 0.05) -> Any:
    """Poll ``condition`` until it is truthy (bounded); fail the test naming ``what`` otherwise."""
    if not (value := poll(condition, timeout_s, every_s)):
        pytest.fail(f"timed out after {timeout_s:.0f} s waiting for {what}")
    return value


# How long an interrupted run may take to end: a hil run lands its vehicles first (px4.land_wall_timeout_s)
INTERRUPT_TIMEOUT_S = 60.0
# How long a killed orchestrator's processes may take to end by themselves: 2 s of grace after its token went,
# then their own stop (a hil plant lands its vehicles first)
ORPHAN_END_S = 40.0
STACK_HEADER = "(most recent call first)"  # faulthandler's line above each thread's stack


@dataclass
class Cli:
    """A ``python -m orchestrator ...`` (or any module) process in its own process group."""

    proc: subprocess.Popen[str]
    out_dir: Path | None

    def wait(self, timeout_s: float) -> int:
        """Wait for the exit code; if it does not come, stop the run as a terminal's Ctrl-C does (so that it stops
        its own processes and writes its run folder) and fail the test with what it printed and its logs' ends."""
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.dump_stacks()
            tails = self.log_tails()  # before the interrupt: their ends are the stacks, not the stop
            self.interrupt()
            pytest.fail(f"{self.proc.args} did not finish within {timeout_s:.0f} s; interrupted, it printed:\n"
                        f"{self.output()[-6000:]}\n{tails}")

    def interrupt(self, timeout_s: float = INTERRUPT_TIMEOUT_S) -> None:
        """SIGINT to its process group, as Ctrl-C; SIGKILL to the group if it has not ended within ``timeout_s``
        (bounded: a hil run lands its vehicles first)."""
        if self.proc.poll() is not None:
            return
        os.killpg(self.proc.pid, signal.SIGINT)
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()

    def dump_stacks(self, timeout_s: float = 10.0) -> list[Path]:
        """SIGUSR1 to it and to each Python process of its run (common.stacks): each writes its threads' stacks to
        its stderr and goes on. Returns the logs that show them (waited for, bounded)."""
        python = [(p["role"], p["id"], p["pid"]) for p in (self.manifest() or {}).get("processes", [])
                  if p.get("pid") and p.get("command", [""])[0] == sys.executable]
        for pid in [self.proc.pid, *(pid for _, _, pid in python)]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, DUMP_SIGNAL)
        logs = [self.out_dir / "logs" / f"{role}-{id_}.log" for role, id_, _ in python] if self.out_dir else []

        def dumped() -> list[Path]:
            return [log for log in logs if log.exists() and STACK_HEADER in log.read_text(errors="replace")]
        poll(lambda: len(dumped()) == len(logs), timeout_s)
        return dumped()

    def log_tails(self, lines: int = 30) -> str:
        """The last lines of every log in the run folder, for a failure's message."""
        logs = sorted((self.out_dir / "logs").glob("*.log")) if self.out_dir else []
        return "\n".join(f"--- {log.name}:\n" + "\n".join(log.read_text(errors="replace").splitlines()[-lines:])
                         for log in logs)

    def output(self) -> str:
        """Everything it printed."""
        out, _ = self.proc.communicate()
        return out

    def manifest(self) -> dict[str, Any] | None:
        """The run folder's manifest, once written."""
        path = self.out_dir / "manifest.json" if self.out_dir else None
        if path is None or not path.exists():
            return None
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError:
            return None

    def child_pids(self) -> list[int]:
        """The pids of the run's processes, from the manifest."""
        m = self.manifest() or {}
        return [p["pid"] for p in m.get("processes", []) if p.get("pid")]


@pytest.fixture
def cli(tmp_path: Path) -> Iterator[Callable[..., Cli]]:
    """Start CLI processes; at the end kill their groups and check that no process of theirs is left."""
    started: list[Cli] = []

    def start(*args: str, out: Path | None = None, module: str = "orchestrator") -> Cli:
        cmd = [sys.executable, "-m", module, *args]
        if out is not None:
            cmd += ["--out", str(out)]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                start_new_session=True, cwd=tmp_path)
        c = Cli(proc, out)
        started.append(c)
        return c

    yield start
    leftovers = []
    for c in started:
        pids = c.child_pids()
        c.interrupt()  # as a user stops it: the processes it started must end with it
        # killed (its interrupt not served), its children end by themselves once its liveliness token is gone
        poll(lambda pids=pids: not any(pid_alive(pid) for pid in pids), ORPHAN_END_S)
        for pid in pids:
            if pid_alive(pid):
                leftovers.append(pid)
                os.kill(pid, signal.SIGKILL)
    assert not leftovers, f"processes left behind: {leftovers}"


@functools.cache
def harness_run(scenario: str, controller: str, *overrides: str, **fields: Any) -> tuple[dict[str, Any], Any]:
    """Metrics and recording of an in-memory run, cached for the session (several modules compare with it)."""
    from orchestrator.processes.harness import run_in_memory
    from orchestrator.results.metrics import compute_metrics
    from orchestrator.scenarios import load_scenario, resolve

    rec = run_in_memory(resolve(load_scenario(scenario, overrides, controller=controller, **fields)))
    return compute_metrics(rec), rec


def without_timing(metrics: dict[str, Any]) -> dict[str, Any]:
    """metrics.json but its wall-clock object."""
    return {k: v for k, v in metrics.items() if k != "timing"}
