"""Launch and supervise a run's processes: router, network, plant, one agent per quadrotor.

The orchestrator starts a Zenoh router child on a loopback port (or joins ``--connect``), serves each process
its config slice over a Zenoh queryable, spawns the processes in one process group it owns, waits until each
has declared itself ready (no sleeps), says ``start``, records everything, and stops the group at the end,
on Ctrl-C, or as soon as one process dies. Every child also watches the orchestrator's liveliness token and
ends by itself if it disappears.

With ``secure`` (``up --secure``), the run gets its own CA and certificates in ``<run>/secrets/`` first, the
router listens on ``tls/`` with mutual TLS and the run's access control (``orchestrator.secure``), every child
gets ``--tls-dir`` (a path, never key material), and the private keys are deleted when the run is over.
"""

from __future__ import annotations

import logging
import os
import selectors
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from network import wire
from network.bus import KeySpace, TlsFiles, ZenohBus, ZenohOptions, free_tcp_port, open_session, tls_files
from network.config import ConfigError, to_mapping
from orchestrator import px4_sitl, secure
from orchestrator.harness import attach_recorder, record_timing
from orchestrator.record import Recording
from orchestrator.scenario import Resolved

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LaunchOptions:
    """How to run the processes of one run.

    Attributes:
        run_dir: the run folder (logs go to ``logs/``).
        run_id: the run's id (key prefix ``edmpc/<run_id>``).
        listen: endpoint of the router the orchestrator starts (None: a free loopback port).
        connect: join this existing router instead of starting one.
        external: processes started by hand that the orchestrator waits for instead of spawning
            (``("agent", 3)``, ...).
        ready_timeout_s: how long every process may take to become ready (s).
        stop_timeout_s: how long processes may take to exit after the stop message before they are killed (s).
        stall_timeout_s: lockstep: how long the run may make no progress before it is declared failed (s).
        quiet: no live progress.
        px4_sitl: a PX4 SITL build folder: start one autopilot per vehicle from it (None: they run already).
        secure: secure mode: a CA and certificates for the run, mutual TLS and access control at the router.
    """

    run_dir: Path
    run_id: str
    listen: str | None = None
    connect: str | None = None
    external: tuple[tuple[str, int], ...] = ()
    ready_timeout_s: float = 120.0
    stop_timeout_s: float = 10.0
    stall_timeout_s: float = 60.0
    quiet: bool = False
    px4_sitl: Path | None = None
    secure: bool = False

    def __post_init__(self) -> None:
        if self.secure and self.connect is not None:
            raise ConfigError("--connect", "secure mode starts the run's own router: it cannot join another one")
        if self.secure and self.listen is not None and not self.listen.startswith("tls/"):
            raise ConfigError("--listen", f"{self.listen!r}: secure mode listens on tls/HOST:PORT")

    @property
    def tls_dir(self) -> Path | None:
        """The run's private folder of certificates and keys in secure mode (None otherwise)."""
        return self.run_dir / secure.SECRETS_DIR if self.secure else None


@dataclass
class ProcessInfo:
    """A process of the run, as the manifest lists it."""

    role: str
    id: int
    pid: int | None
    command: list[str]
    exit_code: int | None = None
    external: bool = False
    signalled: bool = False  # ended by SIGTERM once the others are done (router, autopilots), not by the stop message
    popen: subprocess.Popen[bytes] | None = field(default=None, repr=False)

    def to_dict(self) -> dict[str, Any]:
        """The manifest entry."""
        return {"role": self.role, "id": self.id, "pid": self.pid, "command": self.command,
                "exit_code": self.exit_code, "external": self.external}


@dataclass
class LaunchResult:
    """How a run through processes ended.

    Attributes:
        status: ``completed``, ``failed`` or ``interrupted``.
        recording: everything recorded (complete or up to the stop).
        processes: the processes with their exit codes.
        endpoint: the router endpoint.
        failure: what failed, for the manifest and the user.
    """

    status: str
    recording: Recording
    processes: list[ProcessInfo]
    endpoint: str
    failure: str = ""


def config_slices(resolved: Resolved) -> dict[tuple[str, int], dict[str, Any]]:
    """What each process fetches over Zenoh: its resolved slice of the scenario as a plain mapping."""
    clock = resolved.plant.clock
    slices: dict[tuple[str, int], dict[str, Any]] = {
        ("network", 0): {"clock": clock, "network": to_mapping(resolved.network)},
        ("plant", 0): {"clock": clock, "plant": to_mapping(resolved.plant)},
    }
    for cfg in resolved.agents:
        slices[("agent", cfg.id)] = {"clock": clock, "agent": to_mapping(cfg)}
    return slices


def _command(role: str, pid: int, run_id: str, endpoint: str, tls_dir: Path | None = None) -> list[str]:
    module = {"router": "orchestrator.router", "network": "network", "plant": "plant", "agent": "agents"}[role]
    cmd = [sys.executable, "-m", module, "--run", run_id]
    if tls_dir is not None:  # a path: the key material stays in the files
        cmd += ["--tls-dir", str(tls_dir)]
    if role == "router":
        if tls_dir is not None:
            cmd += ["--access-control", str(tls_dir / secure.POLICY_FILE)]
        return [*cmd, "--listen", endpoint]
    if role == "agent":
        cmd += ["--id", str(pid)]
    return [*cmd, "--connect", endpoint]


def _endpoint_host(endpoint: str) -> str:
    """``HOST`` of ``PROTO/HOST:PORT`` (IPv6 brackets removed)."""
    host = endpoint.split("/", 1)[-1].rsplit(":", 1)[0]
    return host[1:-1] if host.startswith("[") and host.endswith("]") else host


def prepare_secure(resolved: Resolved, opts: LaunchOptions, endpoint: str) -> Path:
    """Secure mode: the run's CA, one certificate per identity and the router's policy in ``opts.tls_dir``.

    The router's certificate names ``localhost``, 127.0.0.1, ::1 and the host of ``endpoint`` (unless it is a
    wildcard address), the names a client may connect by.
    """
    assert opts.tls_dir is not None
    rights = secure.run_rights(KeySpace(opts.run_id), resolved)
    host = _endpoint_host(endpoint)
    hosts = secure.ROUTER_HOSTS + (() if host in (*secure.ROUTER_HOSTS, "0.0.0.0", "::") else (host,))
    secure.make_pki(opts.tls_dir, [secure.ROUTER, *rights], opts.run_id, hosts=hosts)
    secure.write_policy(opts.tls_dir, secure.access_control(rights))
    return opts.tls_dir


def _session_options(endpoint: str, tls: TlsFiles | None) -> ZenohOptions:
    """The orchestrator's own session: a client of the run's router."""
    return ZenohOptions(mode="client", connect=(endpoint.replace("0.0.0.0", "127.0.0.1"),), tls=tls)


class _Group:
    """The children of the run in one process group that the orchestrator owns."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.pgid: int | None = None
        self.children: list[ProcessInfo] = []

    def spawn(self, role: str, pid_: int, command: list[str], stdout: int | None = None, cwd: Path | None = None,
              env: dict[str, str] | None = None, signalled: bool = False) -> ProcessInfo:
        log_path = self.logs / f"{role}-{pid_}.log"
        with open(log_path, "ab") as log_file:
            popen = subprocess.Popen(
                command, stdin=subprocess.DEVNULL, stdout=stdout if stdout is not None else log_file,
                stderr=log_file, process_group=self.pgid or 0, cwd=cwd,
                env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
            )
        if self.pgid is None:
            self.pgid = popen.pid
        info = ProcessInfo(role, pid_, popen.pid, command, popen=popen, signalled=signalled)
        self.children.append(info)
        return info

    def dead(self) -> ProcessInfo | None:
        """The first child that has exited, if any."""
        for child in self.children:
            if child.popen is not None and child.exit_code is None and child.popen.poll() is not None:
                child.exit_code = child.popen.returncode
                return child
        return None

    def stop(self, timeout_s: float) -> None:
        """Wait for the children told to stop to exit, then end the signalled ones (the autopilots, and the
        router that carried the others' final words) with SIGTERM, then kill what is left of the group."""
        deadline = time.monotonic() + timeout_s
        for child in self.children:
            if not child.signalled:
                self._wait(child, deadline)
        signalled = [c for c in self.children if c.signalled]
        for child in signalled:
            if child.popen is not None and child.popen.poll() is None:
                child.popen.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for child in signalled:
            self._wait(child, deadline)
        if self.pgid is not None:
            try:
                os.killpg(self.pgid, signal.SIGKILL)  # anything left, grandchildren included
            except ProcessLookupError:
                pass

    @staticmethod
    def _wait(child: ProcessInfo, deadline: float) -> None:
        if child.popen is None:
            return
        try:
            child.exit_code = child.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            child.popen.kill()
            child.exit_code = child.popen.wait()


def wait_line(popen: subprocess.Popen[bytes], want: bytes, timeout_s: float) -> bool:
    """Wait (bounded) until the child prints a line starting with ``want`` on its stdout."""
    assert popen.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(popen.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        if not sel.select(left):
            break
        line = popen.stdout.readline()
        if not line:
            return False
        if line.startswith(want):
            return True
    return False


class _Progress:
    def __init__(self, rec: Recording, quiet: bool) -> None:
        self.rec, self.quiet = rec, quiet
        self.last = 0.0

    def show(self, final: bool = False) -> None:
        now = time.monotonic()
        if self.quiet or (not final and now - self.last < 1.0):
            return
        self.last = now
        rec = self.rec
        k = rec.steps_recorded
        info = rec.info
        solves = int(rec.triggered[:k].sum()) if k else 0
        err = float("nan")
        if k:
            p = rec.states[k][:, [0, 2, 4]]
            lead = p[rec.index(info.leader_id)]
            errs = [abs(float(np.linalg.norm(p[rec.index(i)] - lead) - np.linalg.norm(info.offsets_m[i])))
                    for i in info.followers]
            err = max(errs, default=0.0)
        sent_bytes = rec.telemetry["broadcast_bytes"][:k] > 0
        sent = int(sent_bytes.sum())
        out_degree = {src: sum(1 for s, _ in info.links if s == src) for src, _ in info.links}
        sent_links = sum(int(sent_bytes[:, rec.index(src)].sum()) * n for src, n in out_degree.items())
        print(f"t = {k * info.dt_s:6.1f} s  step {k:4d}/{info.steps}  solves {solves:5d}  broadcasts {sent:4d}  "
              f"formation |error| {err:6.3f} m  in flight {max(sent_links - len(rec.links), 0):3d}", flush=True)


def run_processes(resolved: Resolved, opts: LaunchOptions, started: Callable[[list[ProcessInfo], str], None]
                  | None = None, on_step: Callable[[Recording], object] | None = None) -> LaunchResult:
    """Run ``resolved`` as real processes; returns how it ended (never raises for a failed child).

    Args:
        resolved: the scenario resolved for its controller.
        opts: launch options.
        started: called once every process is spawned (the manifest is written there).
        on_step: called with the recording as the run goes, whenever the bus has been pumped (the live view).
    """
    logs = opts.run_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    keys = KeySpace(opts.run_id)
    rec = Recording(resolved.info)
    group = _Group(logs)
    stop_reason: list[str] = []
    previous = {sig: signal.signal(sig, lambda s, _f: stop_reason.append(signal.Signals(s).name))
                for sig in (signal.SIGINT, signal.SIGTERM)}
    t_up = time.monotonic()
    endpoint = opts.connect or opts.listen or f"{'tls' if opts.secure else 'tcp'}/127.0.0.1:{free_tcp_port()}"
    tls: TlsFiles | None = None
    external = set(opts.external)
    autopilots = []
    if opts.px4_sitl is not None:
        autopilots = px4_sitl.autopilots(opts.px4_sitl, opts.run_dir, resolved.plant)
    expected = [("network", 0), ("plant", 0)] + [("agent", a.id) for a in resolved.agents]
    status, failure = "failed", ""
    first_step: float | None = None
    t_end: float | None = None
    try:
        if opts.tls_dir is not None:
            tls = tls_files(prepare_secure(resolved, opts, endpoint), secure.ORCHESTRATOR.name)
        if opts.connect is None:
            router = group.spawn("router", 0, _command("router", 0, opts.run_id, endpoint, opts.tls_dir),
                                 stdout=subprocess.PIPE, signalled=True)
            if not wait_line(router.popen, b"ready", opts.ready_timeout_s):  # type: ignore[arg-type]
                raise _RunFailed(f"the Zenoh router did not come up on {endpoint} (see logs/router-0.log)")
        with ZenohBus(open_session(_session_options(endpoint, tls)), inbox=True, owns_session=True) as bus:
            slices = config_slices(resolved)
            for (role, pid_), data in slices.items():
                payload = wire.encode_config(data)
                bus.serve(keys.config(role, pid_), lambda payload=payload: payload)
            bus.declare_token(keys.alive("orchestrator", 0))
            attach_recorder(bus, keys, rec)

            def reported(*states: str) -> set[tuple[str, int]]:
                # from the recording itself: a second subscription could run later than the recorder's
                return {key for key, msg in rec.status.items() if msg.state in states}

            for ap in autopilots:  # first: they take seconds to boot, the plant waits on their health
                group.spawn("px4", ap.vehicle, list(ap.command), cwd=ap.cwd, env=ap.env, signalled=True)
            for role, pid_ in expected:
                if (role, pid_) not in external:
                    group.spawn(role, pid_, _command(role, pid_, opts.run_id, endpoint, opts.tls_dir))
            for role, pid_ in sorted(external):
                group.children.append(ProcessInfo(role, pid_, None, ["(started by hand)"], external=True))
            if started is not None:
                started(group.children, endpoint)
            if external and not opts.quiet:
                print(f"waiting for {', '.join(f'{r}:{i}' for r, i in sorted(external))} on {endpoint} "
                      f"(run id {opts.run_id}"
                      + (f"; start them with --tls-dir {opts.tls_dir}" if opts.tls_dir else "") + ")", flush=True)

            def check() -> None:
                if stop_reason:
                    raise _Interrupted(stop_reason[0])
                if (child := group.dead()) is not None:
                    said = rec.status.get((child.role, child.id))
                    why = f": {said.detail}" if said is not None and said.state == "error" and said.detail else ""
                    raise _RunFailed(f"{child.role} {child.id} (pid {child.pid}) exited with code "
                                     f"{child.exit_code}{why}")

            deadline = time.monotonic() + opts.ready_timeout_s
            while not set(expected) <= reported("ready", "done"):
                check()
                if time.monotonic() > deadline:
                    missing = sorted(set(expected) - reported("ready", "done"))
                    raise _RunFailed(f"not ready within {opts.ready_timeout_s:.0f} s: {missing}")
                bus.pump(0.05)
            bus.publish(keys.status("orchestrator", 0),
                        wire.encode(wire.StatusMessage(id=0, seq=0, k=0, role="orchestrator", state="start")))
            progress = _Progress(rec, opts.quiet)
            last_progress, last_k = time.monotonic(), -1
            steps = resolved.info.steps
            while not (("plant", 0) in reported("done") and rec.steps_recorded >= steps):
                check()
                bus.pump(0.05)
                k = rec.steps_recorded
                if on_step is not None:
                    on_step(rec)
                if first_step is None and bool(rec.state_seen.any()):
                    first_step = time.monotonic()
                if k != last_k:
                    last_k, last_progress = k, time.monotonic()
                elif time.monotonic() - last_progress > opts.stall_timeout_s:
                    raise _RunFailed(f"no progress for {opts.stall_timeout_s:.0f} s at step {k}")
                progress.show()
            progress.show(final=True)
            t_end = time.monotonic()
            status = "completed"
            _stop_all(bus, keys, "completed")
            if not bus.pump_until(lambda: set(expected) <= reported("done", "error"), opts.stop_timeout_s):
                log.warning("no final status from %s: their counters are missing",
                            sorted(set(expected) - reported("done", "error")))
    except _Interrupted as exc:
        status, failure = "interrupted", f"interrupted by {exc}"
    except _RunFailed as exc:
        status, failure = "failed", str(exc)
    finally:
        t_end = t_end or time.monotonic()
        record_timing(rec, t_end - (first_step or t_end), (first_step or t_end) - t_up)
        if status != "completed":
            _broadcast_stop(keys, _session_options(endpoint, tls), status)
        group.stop(opts.stop_timeout_s)
        if opts.tls_dir is not None:
            secure.remove_keys(opts.tls_dir)  # worthless once the router is gone (the CA's key was never kept)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if failure:
        log.error("run %s: %s", opts.run_id, failure)
    return LaunchResult(status, rec, group.children, endpoint, failure)


class _RunFailed(Exception):
    pass


class _Interrupted(Exception):
    pass


def _stop_all(bus: ZenohBus, keys: KeySpace, reason: str) -> None:
    bus.publish(keys.stop(), wire.encode(wire.StopMessage(id=0, seq=0, k=0, reason=reason)))


def _broadcast_stop(keys: KeySpace, session: ZenohOptions, reason: str) -> None:
    """Tell every process of the run to stop, on a fresh session (the run's may be gone)."""
    try:
        with ZenohBus(open_session(session), owns_session=True) as bus:
            _stop_all(bus, keys, reason)
    except Exception as exc:  # the router may be gone: the children then stop on the lost liveliness token
        log.debug("stop broadcast failed: %s", exc)


__all__ = ["LaunchOptions", "LaunchResult", "ProcessInfo", "config_slices", "prepare_secure", "run_processes"]
