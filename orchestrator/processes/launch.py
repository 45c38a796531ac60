"""Launch and supervise a run's processes: router, network, plant, one agent per quadrotor.

The orchestrator starts a Zenoh router child on a loopback port (or joins ``--connect``), serves each process
its config slice over a Zenoh queryable, spawns the processes in one process group it owns, waits until each
has declared itself ready (no sleeps), says ``start``, records everything (appending it to the run's journal as
it comes: ``orchestrator/results/journal.py``), and stops the group at the end, on Ctrl-C, or as soon as one process
dies (or starts it again: ``orchestrator/processes/supervision.py``). Every child also watches the orchestrator's
liveliness token and ends by itself if it disappears.

With ``deployment.routers = N`` (``up --routers N``) it starts N routers, each on its own loopback port, router
r > 0 linked with router 0 the way a router on a second host would be; the network, the plant and the
orchestrator sit behind router 0, each agent behind the router its placement names
(``orchestrator.scenarios.router_of``), and the manifest says which router each process used.

With ``secure`` (``up --secure``), the run gets its own CA and certificates in ``<run>/secrets/`` first, the
router listens on ``tls/`` with mutual TLS and the run's access control (``orchestrator.processes.secure``), every child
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

from common.config import ConfigError, to_mapping
from network import wire
from network.bus import KeySpace, TlsFiles, ZenohBus, ZenohOptions, free_tcp_port, open_session, tls_files
from orchestrator import px4_sitl
from orchestrator.processes import secure
from orchestrator.processes.harness import attach_recorder, record_timing
from orchestrator.processes.supervision import RestartPolicy, Supervisor
from orchestrator.results.journal import JOURNAL, Journal
from orchestrator.results.progress import Display, RunStatus, format_run, format_run_short
from orchestrator.results.record import Recording
from orchestrator.scenarios import Resolved, Scenario, router_of
from plant.model import POS

log = logging.getLogger(__name__)

KILL_WAIT_S = 5.0  # how long a killed child may take to be gone (s)
# how long a child ended after the role it outlives (PX4 after the plant) may take to exit after SIGTERM (s): PX4 in
# lockstep prints "Exiting NOW." and then waits on a clock that only its simulator could move, for ever
OUTLIVED_GRACE_S = 2.0

ORCHESTRATOR_LEASE_MS = 3000  # Zenoh's default is 10 s; keep-alives go every quarter of it
# The recorder reads the run's messages in batches at this interval (ZenohBus poll_s): it takes the CPU of a
# 2-core machine from the processes that step only 50 times a second, not at every message.
RECORDER_POLL_S = 0.02


@dataclass(frozen=True)
class LaunchOptions:
    """How to run the processes of one run.

    Attributes:
        run_dir: the run folder (logs go to ``logs/``).
        run_id: the run's id (key prefix ``edmpc/<run_id>``).
        listen: endpoint of the router the orchestrator starts, router 0 (None: a free loopback port).
        connect: join this existing router instead of starting one.
        external: processes started by hand that the orchestrator waits for instead of spawning
            (``("agent", 3)``, ...).
        ready_timeout_s: how long every process may take to become ready (s).
        stop_timeout_s: how long processes may take to exit after the stop message before they are killed (s);
            the plant gets its ``PlantConfig.stop_allowance_s`` more (the hil plant lands the vehicles first).
        stall_timeout_s: lockstep: how long the run may make no progress before it is declared failed (s).
        quiet: no live progress.
        px4_sitl: a PX4 SITL build folder: start one autopilot per vehicle from it (None: they run already).
        restart: what to do when a process dies before the end (``--on-exit``; default: stop the run).
        secure: secure mode: a CA and certificates for the run, mutual TLS and access control at the router.
        trace: every child of the run (network, plant, agents) writes its per-hop trace to ``logs/``
            (:mod:`network.trace`).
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
    restart: RestartPolicy = field(default_factory=RestartPolicy)
    secure: bool = False
    trace: bool = False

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
    restarts: int = 0
    router: int | None = None  # the router it sits behind (a router: its own number); None: not known
    signalled: bool = False  # ended by SIGTERM once the others are done (router, autopilots), not by the stop message
    end_after: str = ""  # signalled: ended as soon as the children of this role have exited ("": all the others)
    stop_allowance_s: float = 0.0  # how much longer than the stop timeout it may take to end (the hil plant lands)
    popen: subprocess.Popen[bytes] | None = field(default=None, repr=False)

    def to_dict(self) -> dict[str, Any]:
        """The manifest entry."""
        return {"role": self.role, "id": self.id, "pid": self.pid, "command": self.command,
                "exit_code": self.exit_code, "external": self.external, "restarts": self.restarts,
                "router": self.router}


@dataclass
class LaunchResult:
    """How a run through processes ended.

    Attributes:
        status: ``completed``, ``failed`` or ``interrupted``.
        recording: everything recorded (complete or up to the stop).
        processes: the processes with their exit codes.
        endpoints: router r's endpoint at index r (index 0: the one the orchestrator uses).
        failure: what failed, for the manifest and the user.
    """

    status: str
    recording: Recording
    processes: list[ProcessInfo]
    endpoints: tuple[str, ...]
    failure: str = ""


def config_slices(resolved: Resolved) -> dict[tuple[str, int], dict[str, Any]]:
    """What each process fetches over Zenoh: its resolved slice of the scenario as a plain mapping."""
    clock = resolved.plant.clock
    slices: dict[tuple[str, int], dict[str, Any]] = {
        ("network", 0): {"clock": clock, "network": to_mapping(resolved.network)},
        ("plant", 0): {"clock": clock, "plant": to_mapping(resolved.plant)},
    }
    period_s = resolved.plant.dt_s / resolved.plant.realtime_factor  # the plant's wall-clock step (realtime)
    for cfg in resolved.agents:
        slices[("agent", cfg.id)] = {"clock": clock, "agent": to_mapping(cfg), "period_s": period_s}
    return slices


def _command(role: str, pid: int, run_id: str, endpoint: str, tls_dir: Path | None = None,
             link: str | None = None, trace_dir: Path | None = None) -> list[str]:
    """A child's command line; a router listens on ``endpoint`` and links with the router at ``link``; a
    process with ``trace_dir`` writes its per-hop trace there."""
    module = {"router": "orchestrator.router", "network": "network", "plant": "plant", "agent": "agents"}[role]
    cmd = [sys.executable, "-m", module, "--run", run_id]
    if tls_dir is not None:  # a path: the key material stays in the files
        cmd += ["--tls-dir", str(tls_dir)]
    if role == "router":
        if tls_dir is not None:
            cmd += ["--access-control", str(tls_dir / secure.POLICY_FILE)]
        if link is not None:
            cmd += ["--id", str(pid), "--connect", _loopback(link)]
        return [*cmd, "--listen", endpoint]
    if role == "agent":
        cmd += ["--id", str(pid)]
    if trace_dir is not None:
        cmd += ["--trace-dir", str(trace_dir)]
    return [*cmd, "--connect", endpoint]


def _loopback(endpoint: str) -> str:
    """How a process on this host reaches a router listening on ``endpoint`` (a wildcard address: loopback)."""
    return endpoint.replace("0.0.0.0", "127.0.0.1")


def check_deployment(sc: Scenario, opts: LaunchOptions) -> None:
    """What the run's processes cannot be (exit 2 naming the option, before anything is written): a process
    started by hand (``--external``) that the scenario has not, or several routers (``deployment.routers`` > 1)
    with what they do not combine with."""
    ids = [v.id for v in sc.vehicles]
    known = {("network", 0), ("plant", 0), *(("agent", i) for i in ids)}
    for role, id_ in opts.external:
        if (role, id_) not in known:
            which = f"agents {', '.join(map(str, ids))}" if role == "agent" else f"one {role}, id 0"
            raise ConfigError("--external", f"{role}:{id_} is no process of scenario {sc.name!r} (it has {which})")
    if sc.deployment.routers == 1:
        return
    if opts.connect is not None:
        raise ConfigError("--routers", "--connect joins an existing router: up starts no router to link with it")
    if opts.secure:  # router-to-router links would need mutual TLS and each router the others' traffic in its ACL
        raise ConfigError("--routers", "secure mode runs one router: several routers are not supported with --secure")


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
    """The orchestrator's own session: a client of the run's router, with a short lease so that a frozen
    orchestrator's token lapses within seconds and the children end by themselves."""
    return ZenohOptions(mode="client", connect=(_loopback(endpoint),), tls=tls,
                        cfg=(f"transport/link/tx/lease:{ORCHESTRATOR_LEASE_MS}",))


class _Group:
    """The children of the run in one process group that the orchestrator owns."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.pgid: int | None = None
        self.children: list[ProcessInfo] = []

    def _popen(self, role: str, pid_: int, command: list[str], stdout: int | None, cwd: Path | None,
               env: dict[str, str] | None) -> subprocess.Popen[bytes]:
        with open(self.logs / f"{role}-{pid_}.log", "ab") as log_file:  # a restart appends to the same log
            popen = subprocess.Popen(
                command, stdin=subprocess.DEVNULL, stdout=stdout if stdout is not None else log_file,
                stderr=log_file, process_group=self.pgid or 0, cwd=cwd,
                env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
            )
        if self.pgid is None:
            self.pgid = popen.pid
        return popen

    def spawn(self, role: str, pid_: int, command: list[str], stdout: int | None = None, cwd: Path | None = None,
              env: dict[str, str] | None = None, signalled: bool = False, router: int | None = None,
              end_after: str = "", stop_allowance_s: float = 0.0) -> ProcessInfo:
        popen = self._popen(role, pid_, command, stdout, cwd, env)
        info = ProcessInfo(role, pid_, popen.pid, command, popen=popen, signalled=signalled, router=router,
                           end_after=end_after, stop_allowance_s=stop_allowance_s)
        self.children.append(info)
        return info

    def respawn(self, child: ProcessInfo) -> None:
        """Start a dead child again with its command (``orchestrator.processes.supervision``)."""
        child.popen = self._popen(child.role, child.id, child.command, None, None, None)
        child.pid, child.exit_code = child.popen.pid, None
        child.restarts += 1

    def dead(self) -> ProcessInfo | None:
        """The first child that has exited, if any."""
        for child in self.children:
            if child.popen is not None and child.exit_code is None and child.popen.poll() is not None:
                child.exit_code = child.popen.returncode
                return child
        return None

    def stop(self, timeout_s: float) -> None:
        """Wait for the children told to stop to exit, ending each signalled one (the autopilots, and the router
        that carried the others' final words) with SIGTERM as soon as what it outlives has exited, then kill what
        is left of the group."""
        told = [c for c in self.children if not c.signalled]
        signalled = [c for c in self.children if c.signalled]
        first = {c.end_after for c in signalled if c.end_after}
        deadline = time.monotonic() + timeout_s
        for child in (c for c in told if c.role in first):
            _wait_until_exiting(child, deadline + child.stop_allowance_s)
        # the autopilots go as soon as their simulator (the plant) is gone: PX4's simulator link then spins on its
        # closed socket, a core per autopilot, and the plant's own exit with it: its last (Zenoh) thread finished
        # only once PX4 was killed (seen: stops of 15-46 s, the plant left behind after SIGKILL)
        self._end([c for c in signalled if c.end_after], min(timeout_s, OUTLIVED_GRACE_S))
        for child in told:  # the plant again too: its exit code, once its last thread has finished
            self._wait(child, deadline + child.stop_allowance_s)
        self._end([c for c in signalled if not c.end_after], timeout_s)
        if self.pgid is not None:
            try:
                os.killpg(self.pgid, signal.SIGKILL)  # anything left, grandchildren included
            except ProcessLookupError:
                pass

    def _end(self, children: list[ProcessInfo], timeout_s: float) -> None:
        """SIGTERM to those still running, then wait for them (bounded)."""
        for child in children:
            if child.popen is not None and child.popen.poll() is None:
                child.popen.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for child in children:
            self._wait(child, deadline)

    @staticmethod
    def _wait(child: ProcessInfo, deadline: float) -> None:
        if child.popen is None:
            return
        try:
            child.exit_code = child.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            child.popen.kill()
            try:
                child.exit_code = child.popen.wait(timeout=KILL_WAIT_S)
            except subprocess.TimeoutExpired:
                # seen here: a process whose main thread had exited while two of eclipse-zenoh's "Watchdog"
                # threads, started during its exit, stayed in a futex wait: a zombie that never finishes, which
                # an unbounded wait would make the orchestrator wait for forever
                log.warning("%s %d (pid %d) did not finish exiting after SIGKILL; left behind", child.role,
                            child.id, child.popen.pid)


def _wait_until_exiting(child: ProcessInfo, deadline: float) -> None:
    """Wait (bounded) until the child has exited or its main thread has (Linux: a zombie whose last threads are
    still finishing), polled every 50 ms."""
    while child.popen is not None and child.popen.poll() is None and time.monotonic() < deadline:
        try:
            with open(f"/proc/{child.popen.pid}/stat") as f:
                if f.read().rsplit(") ", 1)[1][0] == "Z":
                    return
        except (OSError, IndexError):  # no /proc (macOS): only its exit counts
            pass
        time.sleep(0.05)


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


def run_status(rec: Recording, wall_s: float) -> RunStatus:
    """Where the run is, from its recording: steps, solves and broadcasts so far, the formation |distance error|
    at the last recorded step (worst follower) and the link messages sent but not yet recorded as delivered or
    dropped."""
    k = rec.steps_recorded
    info = rec.info
    solves = int(rec.triggered[:k].sum()) if k else 0
    err = float("nan")
    if k:
        p = rec.states[k][:, list(POS)]
        lead = p[rec.index(info.leader_id)]
        errs = [abs(float(np.linalg.norm(p[rec.index(i)] - lead) - np.linalg.norm(info.offsets_m[i])))
                for i in info.followers]
        err = max(errs, default=0.0)
    sent_bytes = rec.telemetry["broadcast_bytes"][:k] > 0
    sent = int(sent_bytes.sum())
    out_degree = {src: sum(1 for s, _ in info.links if s == src) for src, _ in info.links}
    sent_links = sum(int(sent_bytes[:, rec.index(src)].sum()) * n for src, n in out_degree.items())
    return RunStatus(steps=k, total_steps=info.steps, sim_s=k * info.dt_s, wall_s=wall_s, solves=solves,
                     broadcasts=sent, error_m=err, in_flight=max(sent_links - len(rec.links), 0))


class _Progress:
    """The run's live status from the start message on (nothing with ``quiet``)."""

    def __init__(self, rec: Recording, quiet: bool) -> None:
        self.rec, self.quiet = rec, quiet
        self.display = Display()
        self.t0 = time.monotonic()

    def show(self, final: bool = False) -> None:
        """Show the status (the display keeps the rate); ``final`` shows it anyway and ends the bar's line."""
        if self.quiet:
            return
        status = run_status(self.rec, time.monotonic() - self.t0)
        self.display.status(format_run(status), status.fraction, final, short=format_run_short(status))
        if final:
            self.display.close()

    def close(self) -> None:
        """End the bar's line of a run that stopped before its end."""
        self.display.close()


def run_processes(resolved: Resolved, opts: LaunchOptions,
                  started: Callable[[list[ProcessInfo], tuple[str, ...]], None] | None = None,
                  on_step: Callable[[Recording], object] | None = None) -> LaunchResult:
    """Run ``resolved`` as real processes; returns how it ended (never raises for a failed child).

    Args:
        resolved: the scenario resolved for its controller.
        opts: launch options.
        started: called with the processes and the routers' endpoints once every process is spawned (the
            manifest is written there).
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
    others = resolved.scenario.deployment.routers - 1  # each on its own loopback port (never with --connect, --secure)
    endpoints = (endpoint, *(f"tcp/127.0.0.1:{free_tcp_port()}" for _ in range(others)))
    behind = {("network", 0): 0, ("plant", 0): 0, **{("agent", i): r for i, r in router_of(resolved.scenario).items()}}
    tls: TlsFiles | None = None
    external = set(opts.external)
    autopilots = []
    if opts.px4_sitl is not None:
        autopilots = px4_sitl.autopilots(opts.px4_sitl, opts.run_dir, resolved.plant)
    expected = [("network", 0), ("plant", 0)] + [("agent", a.id) for a in resolved.agents]
    status, failure = "failed", ""
    supervisor: Supervisor | None = None
    first_step: float | None = None
    t_end: float | None = None
    progress: _Progress | None = None
    journal = Journal(opts.run_dir / JOURNAL, resolved.info)
    try:
        if opts.tls_dir is not None:
            tls = tls_files(prepare_secure(resolved, opts, endpoint), secure.ORCHESTRATOR.name)
        if opts.connect is None:
            _start_routers(group, endpoints, opts)
        with ZenohBus(open_session(_session_options(endpoint, tls)), inbox=True, owns_session=True,
                      poll_s=RECORDER_POLL_S) as bus:
            slices = config_slices(resolved)
            payloads = {key: wire.encode_config(data) for key, data in slices.items()}  # a restart updates its own
            for role, pid_ in slices:
                bus.serve(keys.config(role, pid_), lambda key=(role, pid_): payloads[key])
            bus.declare_token(keys.alive("orchestrator", 0))
            attach_recorder(bus, keys, rec, journal.append)

            def reported(*states: str) -> set[tuple[str, int]]:
                # from the recording itself: a second subscription could run later than the recorder's
                return {key for key, msg in rec.status.items() if msg.state in states}

            for ap in autopilots:  # first: they take seconds to boot, the plant waits on their health
                group.spawn("px4", ap.vehicle, list(ap.command), cwd=ap.cwd, env=ap.env, signalled=True,
                            end_after="plant")
            for role, pid_ in expected:
                if (role, pid_) not in external:
                    r = behind[(role, pid_)]
                    group.spawn(role, pid_, _command(role, pid_, opts.run_id, _loopback(endpoints[r]), opts.tls_dir,
                                                     trace_dir=logs if opts.trace else None),
                                router=r, stop_allowance_s=resolved.plant.stop_allowance_s if role == "plant" else 0.0)
            for role, pid_ in sorted(external):  # where it connects is its own: the router is not known
                group.children.append(ProcessInfo(role, pid_, None, ["(started by hand)"], external=True))
            if started is not None:
                started(group.children, endpoints)
            if external and not opts.quiet:
                where = ", ".join(f"{r}:{i} on {endpoints[behind.get((r, i), 0)]}" for r, i in sorted(external))
                print(f"waiting for {where} (run id {opts.run_id}"
                      + (f"; start them with --tls-dir {opts.tls_dir}" if opts.tls_dir else "") + ")", flush=True)

            supervisor = Supervisor(opts.restart)
            before_restart: dict[tuple[str, int], object] = {}  # the status a restarted process said last

            def check() -> None:
                if stop_reason:
                    raise _Interrupted(stop_reason[0])
                if (child := group.dead()) is not None:
                    said = rec.status.get((child.role, child.id))
                    why = f": {said.detail}" if said is not None and said.state == "error" and said.detail else ""
                    refused = supervisor.on_death(child.role, child.id, child.exit_code, rec.steps_recorded,
                                                  time.monotonic() - t_up)
                    if refused is not None:
                        raise _RunFailed(f"{refused} (pid {child.pid}){why}")
                    restart(child)
                for key in supervisor.waiting():
                    said = rec.status.get(key)
                    if said is not None and said is not before_restart.get(key) and said.state in ("ready", "running"):
                        supervisor.on_ready(*key, time.monotonic() - t_up)

            def restart(child: ProcessInfo) -> None:
                key = (child.role, child.id)
                seqs = [seq for sender, seq in rec.plans if sender == child.id]
                payloads[key] = wire.encode_config({**slices[key], "rejoin": {"first_seq": max(seqs, default=0) + 1}})
                before_restart[key] = rec.status.get(key)
                log.warning("%s %d exited with code %s at step %d: starting it again", *key, child.exit_code,
                            rec.steps_recorded)
                group.respawn(child)
                if started is not None:
                    started(group.children, endpoints)  # the manifest shows the new pid

            deadline = time.monotonic() + opts.ready_timeout_s
            while not set(expected) <= reported("ready", "running", "done"):
                check()
                if time.monotonic() > deadline:
                    missing = sorted(set(expected) - reported("ready", "running", "done"))
                    raise _RunFailed(f"not ready within {opts.ready_timeout_s:.0f} s: {missing}")
                bus.pump(0.05)
                journal.flush_if_due()
            bus.publish(keys.status("orchestrator", 0),
                        wire.encode(wire.StatusMessage(id=0, seq=0, k=0, role="orchestrator", state="start")))
            progress = _Progress(rec, opts.quiet)
            last_progress, last_k = time.monotonic(), -1
            steps = resolved.info.steps
            while not (("plant", 0) in reported("done") and rec.steps_recorded >= steps):
                check()
                bus.pump(0.05)
                journal.flush_if_due()  # the appends flush too; this covers a quiet bus
                k = rec.steps_recorded
                if on_step is not None:
                    on_step(rec)
                if first_step is None and bool(rec.state_seen.any()):
                    first_step = time.monotonic()
                    journal.mark("first_step")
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
        if progress is not None:
            progress.close()
        t_end = t_end or time.monotonic()
        record_timing(rec, t_end - (first_step or t_end), (first_step or t_end) - t_up)
        rec.restarts = [r.to_dict() for r in supervisor.restarts] if supervisor is not None else []
        if status != "completed":
            _broadcast_stop(keys, _session_options(endpoint, tls), status)
        group.stop(opts.stop_timeout_s)
        journal.close()
        if opts.tls_dir is not None:
            secure.remove_keys(opts.tls_dir)  # worthless once the router is gone (the CA's key was never kept)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if failure:
        log.error("run %s: %s", opts.run_id, failure)
    return LaunchResult(status, rec, group.children, endpoints, failure)


class _RunFailed(Exception):
    pass


def _start_routers(group: _Group, endpoints: tuple[str, ...], opts: LaunchOptions) -> None:
    """Router 0 on ``endpoints[0]``, then the others at once, each linked with router 0; returns once each has
    said ``ready`` (for r > 0: linked)."""
    deadline = time.monotonic() + opts.ready_timeout_s

    def spawn(r: int) -> ProcessInfo:
        command = _command("router", r, opts.run_id, endpoints[r], opts.tls_dir, link=endpoints[0] if r else None)
        return group.spawn("router", r, command, stdout=subprocess.PIPE, signalled=True, router=r)

    def ready(r: int, router: ProcessInfo) -> None:
        if not wait_line(router.popen, b"ready", max(deadline - time.monotonic(), 0.0)):  # type: ignore[arg-type]
            raise _RunFailed(f"the Zenoh router {r} did not come up on {endpoints[r]}"
                             + (f" linked with {endpoints[0]}" if r else "") + f" (see logs/router-{r}.log)")

    ready(0, spawn(0))
    for r, router in [(r, spawn(r)) for r in range(1, len(endpoints))]:
        ready(r, router)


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


__all__ = ["LaunchOptions", "LaunchResult", "ProcessInfo", "check_deployment", "config_slices", "prepare_secure",
           "run_processes", "run_status"]
