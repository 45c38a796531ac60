"""One run end to end: the run folder, the manifest (written at start, completed at the end), the processes,
the metrics, the time series, the message log, the plans, the figures, the report and run.mcap (the run folder
of docs/processes.md);
and the rebuild of a folder whose orchestrator was killed, from its journal."""

from __future__ import annotations

import datetime as dt
import json
import logging
import re
import signal
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

from common.config import ConfigError
from network.runtime import EXIT_CONFIG, EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK
from orchestrator.processes.launch import LaunchOptions, LaunchResult, ProcessInfo, check_deployment, run_processes
from orchestrator.processes.supervision import RestartPolicy
from orchestrator.results import stamped_folder
from orchestrator.results.journal import JOURNAL, JournalContent, journal_in_use, read_journal, replay
from orchestrator.results.metrics import compute_metrics
from orchestrator.results.record import Recording, save_run
from orchestrator.results.report import write_report, write_trace
from orchestrator.results.scene import LiveView, write_mcap
from orchestrator.scenarios import Scenario, resolve, scenario_mapping

log = logging.getLogger(__name__)

EXIT_DIVERGED = 1


@dataclass(frozen=True)
class RunRequest:
    """A run to make.

    Attributes:
        scenario: the validated scenario (its ``controller``, ``seed``, ``clock``, ``plant`` are the run's).
        out: the run folder (None: ``runs/<UTC time>-<scenario>-<controller>``).
        run_id: the run id (None: the run folder's name).
        listen: endpoint of the router to start (None: a free loopback port).
        connect: join an existing router instead.
        external: processes started by hand (role, id).
        quiet: no live progress.
        plots: write the figures, the report and ``run.mcap``.
        live_port: serve the live view (Foxglove WebSocket) on this localhost port while the run goes.
        restart: what to do when a process dies before the end (``--on-exit``).
        secure: secure mode (``up --secure``): mutual TLS and access control (``orchestrator.processes.secure``).
        trace: every process writes its per-hop trace (``up --trace``), and the folder gets ``trace.md``.
    """

    scenario: Scenario
    out: Path | None = None
    run_id: str | None = None
    listen: str | None = None
    connect: str | None = None
    external: tuple[tuple[str, int], ...] = ()
    quiet: bool = False
    plots: bool = True
    live_port: int | None = None
    restart: RestartPolicy = field(default_factory=RestartPolicy)
    timeouts: dict[str, float] = field(default_factory=dict)
    secure: bool = False
    trace: bool = False


@dataclass(frozen=True)
class RunOutcome:
    """What a run left behind.

    Attributes:
        exit_code: the ``up`` exit code (docs/processes.md: 0 completed, 1 diverged, 2 bad input, 3 failed, 130).
        run_dir: the run folder.
        status: the manifest status.
        metrics: metrics.json's content (empty when nothing was recorded).
        recording: the recording.
        failure: what failed, if anything.
        run_s: wall time of the processes' part: start-up, stepping and stopping them (s).
        written_s: wall time of writing the run folder after them: metrics, data, figures, report, run.mcap (s).
    """

    exit_code: int
    run_dir: Path
    status: str
    metrics: dict[str, Any]
    recording: Recording | None
    failure: str = ""
    run_s: float = 0.0
    written_s: float = 0.0


def default_run_dir(scenario: Scenario, root: Path = Path("runs")) -> Path:
    """``runs/<UTC time>-<scenario>-<controller>``, made unique."""
    base = stamped_folder(f"{scenario.name}-{scenario.controller}", root)
    path, n = base, 1
    while path.exists():
        n += 1
        path = base.with_name(f"{base.name}-{n}")
    return path


def _run_id(run_dir: Path) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", run_dir.name) or "run"


def _versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for name in ("casadi", "eclipse-zenoh", "numpy", "msgpack", "mavsdk"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def _now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="milliseconds")


def _iso(wall_s: float) -> str:
    return dt.datetime.fromtimestamp(wall_s, dt.UTC).isoformat(timespec="milliseconds")


def _write_json(path: Path, data: dict[str, Any]) -> None:
    """Write atomically: a reader (or a kill) never sees half a file."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    tmp.replace(path)


class Manifest:
    """``manifest.json``: written at the start, rewritten as the run goes, completed at the end."""

    def __init__(self, path: Path, scenario: Scenario, run_id: str, secure: bool = False) -> None:
        self.path = path
        try:
            version = metadata.version("edmpc-sil")
        except metadata.PackageNotFoundError:
            version = None
        self.data: dict[str, Any] = {
            "run_id": run_id,
            "scenario": scenario_mapping(scenario),
            "seed": scenario.seed,
            "controller": scenario.controller,
            "plant": scenario.plant,
            "clock": scenario.clock,
            # secure: the run's certificates are in secrets/ (never their keys here, only where they are)
            "transport": "zenoh",  # or "in-memory": execute_in_memory
            "zenoh": {"endpoint": None, "routers": [], "prefix": f"edmpc/{run_id}", "secure": secure,
                      **({"tls_dir": "secrets"} if secure else {})},
            "processes": [],
            "started_at": _now(),
            "ended_at": None,
            "status": "running",
            "package_version": version,
            "git_commit": _git_commit(),
            "versions": _versions(),
        }
        self.write()

    def write(self) -> None:
        """Write the manifest atomically."""
        _write_json(self.path, self.data)

    def processes(self, processes: list[ProcessInfo], endpoints: tuple[str, ...]) -> None:
        """Record the processes and the routers' endpoints (the orchestrator's router first)."""
        self.data["processes"] = [p.to_dict() for p in processes]
        self.data["zenoh"]["endpoint"] = endpoints[0]
        self.data["zenoh"]["routers"] = list(endpoints)
        self.write()

    def finish(self, status: str, failure: str = "") -> None:
        """Complete the manifest."""
        self.data.update({"status": status, "ended_at": _now()})
        if failure:
            self.data["failure"] = failure
        self.write()


def write_metrics(run_dir: Path, rec: Recording, recovered: dict[str, Any] | None = None) -> dict[str, Any]:
    """metrics.json and the recorded data (timeseries.csv, messages.csv, recording.json); returns the metrics.

    ``recovered``: the note of a folder rebuilt from a killed run's journal, kept in metrics.json under that key.
    """
    metrics = compute_metrics(rec)
    if recovered is not None:
        metrics["recovered"] = recovered
    (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    save_run(rec, run_dir)
    return metrics


def _recovery_note(rec: Recording, content: JournalContent) -> dict[str, Any]:
    """What a rebuilt folder holds: the complete steps, how much journal was whole, whose final counters are
    missing (a process reports them only when the run stops)."""
    n, info = rec.steps_recorded, rec.info
    expected = [("network", 0), ("plant", 0), *(("agent", v) for v in info.vehicle_ids)]
    final = {key for key, msg in rec.status.items() if msg.state in ("done", "error")}
    return {
        "from": JOURNAL,
        "steps_complete": n,  # every state of steps 0..n and every telemetry of 0..n-1
        "steps": info.steps,
        "t_complete_s": n * info.dt_s,
        "journal_ends_at": _iso(content.ended_at),
        "journal_bytes": content.whole_bytes,
        "torn_bytes": content.torn_bytes,
        "skipped_records": content.skipped,
        "missing_final_status": [f"{role}:{i}" for role, i in expected if (role, i) not in final],
        "rebuilt_at": _now(),
    }


def recover_run(run_dir: Path) -> tuple[Recording, dict[str, Any], dict[str, Any]]:
    """Rebuild a folder whose orchestrator ended without completing it (manifest still ``running``) from its
    journal: metrics.json (with a ``recovered`` note), the recorded data, and the manifest marked ``killed`` with
    the same note. Returns the recording, the metrics and the manifest.

    Raises:
        ConfigError: the orchestrator still holds the journal (the run goes on), the journal has no header, or
            it holds no complete step (the manifest is marked all the same).
    """
    if journal_in_use(run_dir / JOURNAL):
        raise ConfigError("RUN_DIR", f"{run_dir} is still being recorded: its orchestrator holds {JOURNAL}")
    content = read_journal(run_dir / JOURNAL)
    rec = replay(content)
    note = _recovery_note(rec, content)
    n = rec.steps_recorded
    metrics = write_metrics(run_dir, rec, recovered=note) if n > 0 else {}
    manifest = json.loads((run_dir / "manifest.json").read_text())
    manifest.update({"status": "killed", "ended_at": note["journal_ends_at"], "recovered": note,
                     "failure": f"the orchestrator ended without completing the run; rebuilt from {JOURNAL}: "
                                f"steps 0..{n} of {rec.info.steps} complete"})
    _write_json(run_dir / "manifest.json", manifest)  # last, like execute: a kill before it leaves "running"
    if n == 0:
        raise ConfigError("RUN_DIR", f"{JOURNAL} holds no complete step: nothing to report")
    return rec, metrics, manifest


def make_run_dir(run_dir: Path) -> None:
    """Create the run folder; raises ConfigError naming ``--out`` when it cannot be written (a read-only or
    foreign-owned volume, say), before any process starts."""
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        probe = run_dir / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError("--out", f"cannot write the run folder {run_dir}: {exc.strerror or exc}") from None


@contextmanager
def _sigterm_deferred() -> Iterator[None]:
    """SIGTERM waits until the run folder is written (``docker compose up --exit-code-from`` stops every
    container as soon as the first of the run's processes has ended, while the orchestrator still writes)."""
    received: list[int] = []
    previous = signal.signal(signal.SIGTERM, lambda signum, _frame: received.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
        if received:
            log.info("SIGTERM while the run folder was written: ending now")
            signal.raise_signal(signal.SIGTERM)


def execute(req: RunRequest) -> RunOutcome:
    """Make one run through the processes and write its folder."""
    sc = req.scenario
    run_dir = req.out or default_run_dir(sc)
    run_id = req.run_id or _run_id(run_dir)
    resolved = resolve(sc)
    opts = LaunchOptions(run_dir=run_dir, run_id=run_id, listen=req.listen, connect=req.connect,
                         external=req.external, quiet=req.quiet,
                         px4_sitl=Path(sc.px4.sitl_dir) if sc.px4.sitl_dir else None, secure=req.secure,
                         restart=req.restart, trace=req.trace, **req.timeouts)
    check_deployment(sc, opts)  # a rejected input leaves nothing behind, not even the folder
    make_run_dir(run_dir)
    t0 = time.monotonic()
    manifest = Manifest(run_dir / "manifest.json", sc, run_id, secure=req.secure)
    live = None if req.live_port is None else LiveView(resolved.info, port=req.live_port, name=f"edmpc-sil {run_id}")
    if live is not None:
        manifest.data["live"] = {"url": live.url}
        manifest.write()
        print(f"live view: {live.url} (Foxglove: Open connection, Foxglove WebSocket)", flush=True)
    try:
        result: LaunchResult = run_processes(resolved, opts, started=manifest.processes,
                                             on_step=live.update if live is not None else None)
    finally:
        if live is not None:
            live.close()
    t_ran = time.monotonic()
    with _sigterm_deferred():
        manifest.processes(result.processes, result.endpoints)
        status, metrics = _write_folder(run_dir, result.recording, manifest, result.status, result.failure,
                                        req.plots)
        if req.trace:
            write_trace(run_dir)
        # all it holds is in the folder now: it is there for a killed orchestrator, and the folder stays as before
        (run_dir / JOURNAL).unlink(missing_ok=True)
    return RunOutcome(_EXIT_CODES.get(status, EXIT_FAILED), run_dir, status, metrics, result.recording,
                      result.failure, run_s=t_ran - t0, written_s=time.monotonic() - t_ran)


_EXIT_CODES = {"completed": EXIT_OK, "diverged": EXIT_DIVERGED, "interrupted": EXIT_INTERRUPTED}  # else failed


def _write_folder(run_dir: Path, rec: Recording | None, manifest: Manifest, status: str, failure: str,
                  plots: bool) -> tuple[str, dict[str, Any]]:
    """What a run recorded into its folder (metrics and data; with ``plots`` the report and run.mcap) and the
    manifest completed; a completed run whose formation was lost is ``diverged``. Returns the status and the
    metrics (empty when nothing was recorded)."""
    recorded = rec is not None and rec.steps_recorded > 0
    metrics = write_metrics(run_dir, rec) if recorded else {}
    if status == "completed" and metrics.get("diverged"):
        status = "diverged"
    manifest.finish(status, failure)
    if recorded and plots:
        write_report(run_dir, rec, metrics, manifest.data)  # draws the figures too
        write_mcap(run_dir, rec, manifest.data)
    return status, metrics


def in_memory_capable(sc: Scenario) -> bool:
    """Whether a run of ``sc`` can go on the in-memory harness: the sim plant in lockstep, where a run through
    the processes gives the same metrics (docs/processes.md)."""
    return sc.clock == "lockstep" and sc.plant == "sim"


def execute_in_memory(req: RunRequest) -> RunOutcome:
    """Make one run on the in-memory harness (the processes' nodes on an in-memory bus, in this process) and
    write its folder as :func:`execute` does, but for what only processes leave: ``logs/``, the journal.

    The manifest says ``"transport": "in-memory"`` and lists no processes. SIGINT or SIGTERM while it runs
    (raised as KeyboardInterrupt by the caller's handlers) makes an ``interrupted`` run.
    """
    from orchestrator.processes.harness import run_in_memory

    sc = req.scenario
    if not in_memory_capable(sc):
        raise ConfigError("--processes", f"a {sc.clock} run of the {sc.plant} plant needs the processes")
    run_dir = req.out or default_run_dir(sc)
    run_id = req.run_id or _run_id(run_dir)
    resolved = resolve(sc)
    make_run_dir(run_dir)
    t0 = time.monotonic()
    manifest = Manifest(run_dir / "manifest.json", sc, run_id)
    manifest.data["transport"] = "in-memory"  # no router, no processes: zenoh's endpoint stays null
    manifest.write()
    rec: Recording | None = None
    status, failure = "completed", ""
    try:
        rec = run_in_memory(resolved, run_id)
    except KeyboardInterrupt:
        status, failure = "interrupted", "stopped before the end"
    except Exception as exc:  # a controller that raises, a run that stalls: a failed run, named
        status, failure = "failed", f"{type(exc).__name__}: {exc}"
    t_ran = time.monotonic()
    status, metrics = _write_folder(run_dir, rec, manifest, status, failure, req.plots)
    return RunOutcome(_EXIT_CODES.get(status, EXIT_FAILED), run_dir, status, metrics, rec, failure,
                      run_s=t_ran - t0, written_s=time.monotonic() - t_ran)


MISSED_DEADLINES_HINT = 0.05  # realtime: beyond this share of missed deadlines the summary names the way out


def summary(outcome: RunOutcome) -> str:
    """A few lines for the terminal."""
    m = outcome.metrics
    lines = [f"run {outcome.run_dir}: {outcome.status}" + (f" ({outcome.failure})" if outcome.failure else "")]
    if m:
        keep = m["formation"]
        lines.append(
            f"  formation distance error (keeping phase, t >= {outcome.recording.info.keeping_from_s:g} s): "
            f"[{_fmt(keep['distance_error_min_m'])}, "
            f"{_fmt(keep['distance_error_max_m'])}] m, rms {_fmt(keep['distance_error_rms_m'])} m; "
            f"shape error max {_fmt(keep['shape_error_max_m'])} m"
        )
        t = m["totals"]
        lines.append(f"  solves {t['solves']}, broadcasts {t['broadcasts']}, bytes {t['bytes_sent']}, "
                     f"solver failures {t['solver_failures']}, min separation {_fmt(m['min_separation_m'])} m")
        timing = m["timing"]
        startup, stepping = timing.get("startup_s") or 0.0, timing.get("wall_s") or 0.0
        stopping = max(outcome.run_s - startup - stepping, 0.0)
        lines.append(f"  wall clock: start-up {startup:.1f} s, stepping {stepping:.1f} s, stopping {stopping:.1f} s, "
                     f"writing the run folder (figures, report, run.mcap) {outcome.written_s:.1f} s")
        lines.append(f"  report: {outcome.run_dir / 'report.md'}")
        deadlines = m.get("steps", 0) * len(outcome.recording.info.vehicle_ids)
        if outcome.recording.info.clock == "realtime" and t["deadline_misses"] > MISSED_DEADLINES_HINT * deadlines:
            # the usual cause on a small machine (five PX4 SIH instances take a core of two): say the way out
            lines.append(f"  {t['deadline_misses']} of {deadlines} deadlines missed: this machine did not keep real "
                         "time; a lower realtime.factor (--set realtime.factor=0.5) gives every step more wall time")
    return "\n".join(lines)


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:+.3f}"


__all__ = ["EXIT_CONFIG", "RunOutcome", "RunRequest", "execute", "execute_in_memory", "in_memory_capable",
           "recover_run", "summary", "write_metrics"]
