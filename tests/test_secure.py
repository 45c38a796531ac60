"""Secure mode: the policy builder, the certificate files, and every attack tried against a secure router.

The attacks run against a router this module starts with a run's policy (its own port per test), with the real
certificates of that run: a client without a certificate, with one of another CA, over plain TCP, and with agent
3's certificate putting on, reading from, serving and declaring the keys of others. Each checks that what the
router refuses never arrives, with a fence: the owner of the key (or the attacker on a key of its own) publishes
after the attack, and the receiver waits for that fence, so everything the attack could have delivered would
have been delivered before it (one transport delivers in order). A control with agent 3 allowed to put
everywhere shows that the attacker's puts do leave its session. The last test makes a secure ``up`` under
attack, with agent 3 started by hand, and compares it with the plain run.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from agents.agent import Agent
from agents.node import AgentNode
from common.config import ConfigError
from network import wire
from network.bus import (
    CA_FILE,
    InMemoryBus,
    KeySpace,
    TlsFiles,
    ZenohOptions,
    free_tcp_port,
    key_matches,
    start_router,
    tls_files,
    zenoh_config,
)
from network.emulator import NetworkNode
from orchestrator.processes import secure
from orchestrator.processes.harness import attach_recorder
from orchestrator.processes.launch import config_slices
from orchestrator.processes.secure import ORCHESTRATOR, ROUTER, Identity, access_control, make_pki, run_rights
from orchestrator.results.record import Recording
from orchestrator.scenarios import Resolved, load_scenario, resolve
from plant.node import PlantNode
from plant.sim import SimPlant
from tests.conftest import wait_for, without_timing

TIMEOUT_S = 10.0


def _resolved(**fields: object) -> Resolved:
    return resolve(load_scenario("paper", (), **{"duration_s": 4.0, **fields}))


# ------------------------------------------------------------------------------------------------ the policy


@pytest.mark.unit
def test_run_rights_give_each_process_exactly_its_keys() -> None:
    keys = KeySpace("r")
    rights = run_rights(keys, _resolved())
    agents = [Identity("agent", i) for i in range(1, 6)]
    assert set(rights) == {ORCHESTRATOR, Identity("network", 0), Identity("plant", 0), *agents}
    a3 = rights[Identity("agent", 3)]
    assert set(a3.puts) == {keys.tx(3), keys.ctrl(3), keys.status("agent", 3)}
    assert set(a3.subscribes) == {keys.clock(), keys.rx(3, 1), keys.deliveries(), keys.stop()}
    assert a3.queries == (keys.config("agent", 3),) and a3.serves == ()
    assert a3.tokens == (keys.alive("agent", 3),) and a3.watches == (keys.alive("orchestrator", "*"),)
    plant = rights[Identity("plant", 0)]
    assert set(plant.puts) == {keys.clock(), keys.status("plant", 0)}
    assert set(plant.subscribes) == {*(keys.ctrl(i) for i in range(1, 6)), keys.status("orchestrator", 0),
                                     keys.stop()}
    network = rights[Identity("network", 0)]
    assert set(network.puts) == {keys.rx(2, 1), keys.rx(3, 1), keys.rx(4, 2), keys.rx(5, 3), keys.deliveries(),
                                 keys.link_records(), keys.status("network", 0)}
    # lockstep: the senders' controls (they name the plans broadcast; the network waits for them)
    assert set(network.subscribes) == {*(keys.tx(i) for i in (1, 2, 3)), *(keys.ctrl(i) for i in (1, 2, 3)),
                                       keys.stop()}
    orch = rights[ORCHESTRATOR]
    assert set(orch.serves) == {keys.config(r, i) for r, i in config_slices(_resolved())}
    assert set(orch.puts) == {keys.stop(), keys.status("orchestrator", 0)}
    assert orch.queries == () and orch.watches == ()
    # one writer per key: nobody may put on a key of another
    writers: dict[str, Identity] = {}
    for who, r in rights.items():
        for key in r.puts:
            assert writers.setdefault(key, who) == who, key
    # and nobody reads what no one writes
    for who, r in rights.items():
        for key_expr in r.subscribes:
            assert any(key_matches(key_expr, key) for key in writers), (who, key_expr)


@pytest.mark.unit
def test_realtime_and_px4_runs_have_no_deliveries_and_px4_has_its_autopilots() -> None:
    keys = KeySpace("r")
    rights = run_rights(keys, _resolved(clock="realtime"))
    every = {k for r in rights.values() for k in (*r.puts, *r.subscribes)}
    assert keys.deliveries() not in every  # and the network, which paces deliveries by the wall clock, no clock
    assert keys.clock() not in rights[Identity("network", 0)].subscribes
    px4 = run_rights(keys, _resolved(clock="realtime", plant="px4"))
    pilot = px4[Identity("autopilot", 4)]
    assert pilot.queries == (keys.config("plant", 0),) and pilot.puts == () and pilot.subscribes == (keys.stop(),)
    assert set(pilot.watches) == {keys.alive("plant", 0), keys.alive("orchestrator", "*")}


class _Tap:
    """A node's view of the in-memory bus that notes every key it publishes on and subscribes to."""

    def __init__(self, bus: InMemoryBus) -> None:
        self.bus, self.puts, self.subscribes, self.watches = bus, set(), set(), set()

    def publish(self, key: str, payload: bytes) -> None:
        self.puts.add(key)
        self.bus.publish(key, payload)

    def subscribe(self, key_expr: str, callback: Callable[[str, bytes], None]) -> None:
        self.subscribes.add(key_expr)
        self.bus.subscribe(key_expr, callback)

    def watch_liveliness(self, key_expr: str, on_change: Callable[[str, bool], None]) -> None:
        self.watches.add(key_expr)  # the in-memory bus has no liveliness: noted only

    def close(self) -> None:
        pass


@pytest.mark.unit
def test_the_rights_are_what_the_nodes_do() -> None:
    """The in-memory closed loop with every node on a tap: each publishes only on its puts and subscribes to
    exactly its subscriptions (the process shell adds stop; the orchestrator's are the recorder's)."""
    resolved, keys, bus = _resolved(), KeySpace("tap"), InMemoryBus()
    rights = run_rights(keys, resolved)
    taps = {who: _Tap(bus) for who in rights}
    attach_recorder(taps[ORCHESTRATOR], keys, Recording(resolved.info))
    for cfg in resolved.agents:
        AgentNode(Agent(cfg), taps[Identity("agent", cfg.id)], keys)
    NetworkNode(resolved.network, taps[Identity("network", 0)], keys)
    plant = PlantNode(resolved.plant, taps[Identity("plant", 0)], keys, SimPlant(resolved.plant), wait_for_start=True)
    plant.start()
    bus.pump()
    assert plant.done
    for who, tap in taps.items():
        shell = {keys.stop()} if who != ORCHESTRATOR else set()
        assert tap.subscribes | shell == set(rights[who].subscribes), who
        assert tap.puts <= set(rights[who].puts), (who, tap.puts - set(rights[who].puts))
        assert tap.puts or who == ORCHESTRATOR, who  # the orchestrator's start and stop come from launch
        assert tap.watches <= set(rights[who].watches), (who, tap.watches)
    assert taps[Identity("network", 0)].puts >= {keys.rx(2, 1), keys.rx(5, 3), keys.deliveries()}


@pytest.mark.unit
def test_access_control_is_default_deny_per_certificate_and_zenoh_takes_it() -> None:
    keys = KeySpace("acl")
    rights = run_rights(keys, _resolved())
    acl = access_control(rights)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert len(rules) == len(acl["rules"])  # unique ids
    assert all(r["permission"] == "allow" for r in rules.values())
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert {s["id"] for s in acl["subjects"]} == {who.name for who in rights}
    for s in subjects.values():
        assert s["cert_common_names"] == [s["id"]] and s["link_protocols"] == ["tls"]
    by_subject = {p["subjects"][0]: p["rules"] for p in acl["policies"]}

    def allowed(name: str, message: str, flow: str) -> set[str]:
        return {k for rid in by_subject[name] for k in rules[rid]["key_exprs"]
                if rules[rid]["messages"] == [message] and rules[rid]["flows"] == [flow]}

    assert allowed("agent-3", "put", "ingress") == {keys.tx(3), keys.ctrl(3), keys.status("agent", 3)}
    assert allowed("agent-3", "put", "egress") == {keys.clock(), keys.rx(3, 1), keys.deliveries(), keys.stop()}
    # a publisher learns of the subscriptions its keys match, the recorder's wildcards included
    assert allowed("agent-3", "declare_subscriber", "egress") == {
        keys.tx(3), keys.tx("*"), keys.ctrl(3), keys.ctrl("*"), keys.status("*", "*")}
    assert allowed("agent-3", "declare_queryable", "ingress") == set()
    assert allowed("agent-3", "liveliness_token", "ingress") == {keys.alive("agent", 3)}
    assert allowed("orchestrator-0", "declare_queryable", "ingress") == set(rights[ORCHESTRATOR].serves)
    assert all(m not in json.dumps(acl) for m in ('"delete"', '"liveliness_query"'))  # nobody may
    zenoh_config(ZenohOptions(mode="router", cfg=(f"access_control:{json.dumps(acl)}",)))  # a valid section


# ------------------------------------------------------------------------------------------ the certificates


@pytest.mark.unit
def test_certificates_keys_and_their_modes(tmp_path: Path) -> None:
    old = os.umask(0)  # the modes must not depend on the umask
    try:
        folder = make_pki(tmp_path / "run" / "secrets", [ROUTER, ORCHESTRATOR, Identity("agent", 3)], "r1")
    finally:
        os.umask(old)
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    names = sorted(p.name for p in folder.iterdir())
    assert names == ["agent-3.key", "agent-3.pem", CA_FILE, "orchestrator-0.key", "orchestrator-0.pem",
                     "router-0.key", "router-0.pem"]  # no CA key: nobody can issue another certificate
    for path in folder.iterdir():
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    ca = x509.load_pem_x509_certificate((folder / CA_FILE).read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for name, eku in (("router-0", ExtendedKeyUsageOID.SERVER_AUTH), ("agent-3", ExtendedKeyUsageOID.CLIENT_AUTH)):
        cert = x509.load_pem_x509_certificate((folder / f"{name}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        assert list(cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value) == [eku]
        assert b"PRIVATE KEY" in (folder / f"{name}.key").read_bytes()
    router = x509.load_pem_x509_certificate((folder / "router-0.pem").read_bytes())
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "localhost" in san.get_values_for_type(x509.DNSName)
    assert {str(ip) for ip in san.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "::1"}
    # a second PKI in the same folder replaces the first one whole
    make_pki(folder, [ROUTER], "r2")
    assert sorted(p.name for p in folder.iterdir()) == [CA_FILE, "router-0.key", "router-0.pem"]
    assert secure.remove_keys(folder) == [folder / "router-0.key"]
    assert sorted(p.name for p in folder.iterdir()) == [CA_FILE, "router-0.pem"]


@pytest.mark.unit
def test_tls_files_fail_loud_naming_the_option(tmp_path: Path) -> None:
    folder = make_pki(tmp_path / "secrets", [ROUTER, Identity("agent", 3)], "r")
    files = tls_files(folder, "agent-3")
    assert files == TlsFiles(str(folder / CA_FILE), str(folder / "agent-3.pem"), str(folder / "agent-3.key"))
    with pytest.raises(ConfigError, match="--tls-dir.*agent-2"):
        tls_files(folder, "agent-2")
    os.chmod(folder / "agent-3.key", 0o644)
    with pytest.raises(ConfigError, match="--tls-dir.*0644"):
        tls_files(folder, "agent-3")
    with pytest.raises(ConfigError, match="--connect"):
        ZenohOptions(connect=("tcp/127.0.0.1:7447",), tls=files)
    with pytest.raises(ConfigError, match="--listen"):
        ZenohOptions(mode="router", listen=("tcp/127.0.0.1:7447",), tls=files)


@pytest.mark.integration
@pytest.mark.parametrize(("args", "field"), [
    (["up", "--secure", "--connect", "tcp/127.0.0.1:7447"], "--connect"),
    (["up", "--secure", "--listen", "tcp/127.0.0.1:7447"], "--listen"),
    (["-m", "agents", "--id", "3", "--run", "x", "--connect", "tls/127.0.0.1:9", "--tls-dir", "missing"],
     "--tls-dir"),
    (["-m", "agents", "--id", "3", "--run", "x", "--connect", "tcp/127.0.0.1:9", "--tls-dir", "SECRETS"],
     "--connect"),
    (["-m", "orchestrator.router", "--run", "x", "--listen", "tls/127.0.0.1:9", "--tls-dir", "SECRETS"],
     "--tls-dir"),  # without --access-control
])
def test_bad_secure_options_exit_2_naming_the_option(cli, tmp_path: Path, args: list[str], field: str) -> None:
    folder = make_pki(tmp_path / "secrets", [ROUTER, Identity("agent", 3)], "x")
    args = [str(folder) if a == "SECRETS" else a for a in args]
    run = cli(*args[2:], module=args[1]) if args[0] == "-m" else cli(*args, out=tmp_path / "run")
    assert run.wait(60) == 2
    assert field in run.output()


# ---------------------------------------------------------------------------------------------- the attacks


def _kind(sample: zenoh.Sample) -> str:
    return "PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE"


_NO_DELIVERIES = np.zeros((0, 3), np.int64)


@dataclass
class _Received:
    """What a session's subscriptions received, waited on with a condition."""

    samples: list[tuple[str, str, bytes]] = field(default_factory=list)  # (key, kind, payload)
    changed: threading.Condition = field(default_factory=threading.Condition)

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.changed:
            self.samples.append((str(sample.key_expr), _kind(sample), sample.payload.to_bytes()))
            self.changed.notify_all()

    def on(self, key: str) -> list[bytes]:
        with self.changed:
            return [p for k, _, p in self.samples if k == key]

    def wait(self, condition: Callable[[], bool], what: str, timeout_s: float = TIMEOUT_S) -> None:
        with self.changed:
            assert self.changed.wait_for(condition, timeout_s), f"timed out waiting for {what}"


@dataclass
class _Secure:
    """A secure router of the test's own with a run's policy, and the run's certificates."""

    endpoint: str
    folder: Path
    keys: KeySpace
    sessions: list[zenoh.Session] = field(default_factory=list)

    def files(self, name: str) -> TlsFiles:
        return tls_files(self.folder, name)

    def session(self, name: str) -> zenoh.Session:
        """A client session with ``name``'s certificate."""
        session = zenoh.open(zenoh_config(ZenohOptions(connect=(self.endpoint,), tls=self.files(name))))
        self.sessions.append(session)
        return session


def _policy_with(acl: dict, name: str, rule: dict) -> dict:
    acl = json.loads(json.dumps(acl))
    acl["rules"].append(rule)
    next(p for p in acl["policies"] if p["subjects"] == [name])["rules"].append(rule["id"])
    return acl


@pytest.fixture(params=["policy"])
def secure_router(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[_Secure]:
    """The paper run's policy on a router of this test's own (param ``open``: agent 3 may also put anywhere)."""
    keys = KeySpace(f"sec-{uuid.uuid4().hex[:8]}")
    rights = run_rights(keys, _resolved())
    folder = make_pki(tmp_path / "secrets", [ROUTER, *rights], keys.run_id)
    acl = access_control(rights)
    if request.param == "open":
        acl = _policy_with(acl, "agent-3", {"id": "attack", "permission": "allow", "flows": ["ingress"],
                                            "messages": ["put"], "key_exprs": [f"{keys.prefix}/**"]})
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    with start_router(endpoint, tls=tls_files(folder, "router-0"), access_control=acl):
        net = _Secure(endpoint, folder, keys)
        try:
            yield net
        finally:
            for session in net.sessions:
                session.close()


def _refused(conf: zenoh.Config) -> str:
    with pytest.raises(zenoh.ZError) as exc:
        zenoh.open(conf).close()
    return str(exc.value)


@pytest.mark.integration
def test_no_certificate_another_ca_or_the_routers_own_cannot_connect(secure_router: _Secure, tmp_path: Path) -> None:
    net = secure_router
    # TLS without a client certificate: the router asks for one (mutual TLS)
    no_cert = zenoh_config(ZenohOptions(connect=(net.endpoint,)))
    no_cert.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(net.folder / CA_FILE)))
    assert "Unable to connect" in _refused(no_cert)
    # a certificate for "agent-2" from a CA of the attacker's own
    forged = make_pki(tmp_path / "forged", [Identity("agent", 2)], "forged")
    _refused(zenoh_config(ZenohOptions(connect=(net.endpoint,), tls=tls_files(forged, "agent-2"))))
    # the run's CA but the router's own certificate (a server's, not a client's)
    _refused(zenoh_config(ZenohOptions(connect=(net.endpoint,), tls=net.files("router-0"))))
    # while the run's own certificates do connect, by 127.0.0.1 and by localhost
    net.session("agent-3")
    net.session("agent-2").close()
    zenoh.open(zenoh_config(ZenohOptions(connect=(net.endpoint.replace("127.0.0.1", "localhost"),),
                                         tls=net.files("plant-0")))).close()


@pytest.mark.integration
def test_a_plain_tcp_client_gets_nothing(secure_router: _Secure) -> None:
    net = secure_router
    port = net.endpoint.rsplit(":", 1)[1]
    _refused(zenoh_config(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",),
                                       cfg=("transport/unicast/open_timeout:2000",))))


@pytest.mark.integration
def test_a_process_refuses_a_router_of_another_ca(tmp_path: Path) -> None:
    """A fake router (its certificate from another CA, for the same host names) gets no process of the run."""
    run = make_pki(tmp_path / "run", [ROUTER, Identity("agent", 3)], "run")
    fake = make_pki(tmp_path / "fake", [ROUTER], "fake")
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    with start_router(endpoint, tls=tls_files(fake, "router-0")):
        _refused(zenoh_config(ZenohOptions(connect=(endpoint,), tls=tls_files(run, "agent-3"))))


def _until_received(publisher: zenoh.Session, key: str, receiver: _Received, payload: bytes) -> None:
    """``publisher`` puts ``payload`` on ``key``, again every 50 ms (bounded), until ``receiver`` has it."""
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline:
        publisher.put(key, payload)
        with receiver.changed:
            if receiver.changed.wait_for(lambda: payload in receiver.on(key), 0.05):
                return
    pytest.fail(f"{key}: {payload!r} never arrived")


def _marker(attacker: zenoh.Session, net: _Secure, witness: _Received) -> None:
    """Agent 3 puts on its own tx/3 until the network (allowed to read it) has it: by then the router has
    handled everything agent 3 sent before (one transport, in order)."""
    _until_received(attacker, net.keys.tx(3), witness, uuid.uuid4().bytes)


_fence = _until_received  # the owner of a key puts on it until its reader has it


def _forged(keys: KeySpace) -> dict[str, tuple[str, str, bytes]]:
    """Agent 3's forgeries: key -> (who may put there, who reads it, a message that would be taken)."""
    k = 3
    return {
        keys.tx(2): ("agent-2", "network-0", b"plan of 2"),
        keys.ctrl(2): ("agent-2", "plant-0", wire.encode(wire.ControlMessage(id=2, seq=k, k=k, thrust=np.zeros(4)))),
        keys.clock(): ("plant-0", "agent-2", wire.encode(wire.ClockMessage(
            id=0, seq=k, k=k, vehicles=np.array([2]), states=np.ones((1, 12))))),
        keys.status("plant", 0): ("plant-0", "orchestrator-0",
                                  wire.encode(wire.StatusMessage(id=0, seq=0, k=k, role="plant", state="done"))),
        keys.rx(2, 1): ("network-0", "agent-2", b"plan of 1 for 2"),
        keys.deliveries(): ("network-0", "agent-2",
                            wire.encode(wire.DeliveriesMessage(id=0, seq=k, k=k, delivered=_NO_DELIVERIES))),
        keys.link_records(): ("network-0", "orchestrator-0", b"link record"),
        keys.stop(): ("orchestrator-0", "plant-0", wire.encode(wire.StopMessage(id=0, seq=0, k=0, reason="attack"))),
        keys.status("orchestrator", 0): ("orchestrator-0", "plant-0", wire.encode(
            wire.StatusMessage(id=0, seq=0, k=0, role="orchestrator", state="start"))),
    }


@pytest.mark.integration
@pytest.mark.parametrize("secure_router", ["policy", "open"], indirect=True)
def test_agent_3_cannot_put_on_the_keys_of_others(secure_router: _Secure, request: pytest.FixtureRequest) -> None:
    """Agent 3's certificate puts (and deletes) on the keys of agent 2, the plant, the network and the
    orchestrator; their readers, with their own rights, get none of it. With ``open`` (agent 3 allowed to put
    anywhere: a control) the same puts do arrive, so they did leave agent 3's session."""
    net, opened = secure_router, request.node.callspec.params["secure_router"] == "open"
    forged = _forged(net.keys)
    readers = {name: _Received() for name in {reader for _, reader, _ in forged.values()} | {"network-0"}}
    sessions = {name: net.session(name) for name in {*readers, *(owner for owner, _, _ in forged.values())}}
    for key, (_owner, reader, _payload) in forged.items():
        sessions[reader].declare_subscriber(key, readers[reader])
    sessions["network-0"].declare_subscriber(net.keys.tx(3), readers["network-0"])
    for key, (owner, reader, _payload) in forged.items():  # every subscription in place
        _fence(sessions[owner], key, readers[reader], b"ready")
    attacker = net.session("agent-3")
    for key, (_owner, _reader, payload) in forged.items():
        for _ in range(3):
            attacker.put(key, payload)
        attacker.delete(key)
    _marker(attacker, net, readers["network-0"])
    for key, (owner, reader, payload) in forged.items():
        _fence(sessions[owner], key, readers[reader], b"fence")
        got = readers[reader].on(key)
        if opened:
            assert got.count(payload) == 3 and got.index(payload) < got.index(b"fence"), key
        else:
            assert payload not in got, key
            assert {p for p in got} == {b"ready", b"fence"}, key
    kinds = {kind for r in readers.values() for _, kind, _ in r.samples}
    assert kinds == {"PUT"}  # no delete ever got through


@pytest.mark.integration
def test_agent_3_reads_nothing_of_others(secure_router: _Secure) -> None:
    """Agent 3's certificate subscribes to everything of the run, to others' states, plans, controls and
    deliveries, queries others' config slices and watches every liveliness token: it gets only its own."""
    net, keys = secure_router, secure_router.keys
    attacker, got, seen = net.session("agent-3"), _Received(), []
    plant, network, orch = net.session("plant-0"), net.session("network-0"), net.session("orchestrator-0")
    agent2 = net.session("agent-2")
    orch.declare_queryable(keys.config("agent", 2), lambda q: q.reply(keys.config("agent", 2), b"slice of 2"))
    orch.declare_queryable(keys.config("plant", 0), lambda q: q.reply(keys.config("plant", 0), b"plant slice"))
    orch.declare_queryable(keys.config("agent", 3), lambda q: q.reply(keys.config("agent", 3), b"slice of 3"))
    tokens = [orch.liveliness().declare_token(keys.alive("orchestrator", 0)),  # kept: a dropped token is undeclared
              plant.liveliness().declare_token(keys.alive("plant", 0))]
    forbidden = [f"{keys.prefix}/**", keys.tx(2), keys.tx("*"), keys.rx(2, 1), keys.rx("*", "*"), keys.ctrl(2),
                 keys.ctrl("*"), keys.link_records(), keys.status("*", "*"), keys.config("*", "*")]
    for key_expr in forbidden:
        attacker.declare_subscriber(key_expr, got)
    attacker.liveliness().declare_subscriber(f"{keys.prefix}/**", lambda s: seen.append(str(s.key_expr)),
                                             history=True)
    attacker.declare_subscriber(keys.clock(), got)  # its own, declared last: it is in place once it gets one
    _fence(plant, keys.clock(), got, b"ready")
    # the others' traffic while agent 3 listens; each reaches its own reader first, then agent 3 gets a fence
    readers = {name: _Received() for name in ("agent-2", "network-0", "plant-0", "orchestrator-0")}
    traffic = [(agent2, keys.tx(2), "network-0"), (network, keys.rx(2, 1), "agent-2"),
               (agent2, keys.ctrl(2), "plant-0"), (network, keys.link_records(), "orchestrator-0")]
    sessions = {"agent-2": agent2, "network-0": network, "plant-0": plant, "orchestrator-0": orch}
    for _, key, reader in traffic:
        sessions[reader].declare_subscriber(key, readers[reader])
    for publisher, key, reader in traffic:
        _fence(publisher, key, readers[reader], b"secret")
    _fence(plant, keys.clock(), got, b"fence")
    assert {k for k, _, _ in got.samples} == {keys.clock()}, got.samples  # the plant's step only (every state)
    # queries: none of the others' slices; its own, yes
    assert [r for r in attacker.get(keys.config("agent", 2), timeout=1.0)] == []
    assert [r for r in attacker.get(keys.config("plant", 0), timeout=1.0)] == []
    assert [r for r in attacker.get(keys.config("*", "*"), timeout=1.0)] == []
    own = [r.ok.payload.to_bytes() for r in attacker.get(keys.config("agent", 3), timeout=TIMEOUT_S) if r.ok]
    assert own == [b"slice of 3"]
    # liveliness: a get or a watch on the whole run sees nothing; the orchestrator's token through its own watch
    assert [r for r in attacker.liveliness().get(f"{keys.prefix}/**", timeout=1.0)] == []
    assert seen == []
    allowed: list[str] = []
    attacker.liveliness().declare_subscriber(keys.alive("orchestrator", "*"), lambda s: allowed.append(
        str(s.key_expr)), history=True)
    wait_for(lambda: allowed, TIMEOUT_S, "agent 3 to see the orchestrator's token")
    assert set(seen) <= {keys.alive("orchestrator", 0)}  # the same sample, matched by both watches locally
    assert all(t is not None for t in tokens)


@pytest.mark.integration
@pytest.mark.parametrize("mode", ["peer", "router"])
def test_agent_3_joining_as_a_peer_or_a_router_gets_no_more(secure_router: _Secure, mode: str) -> None:
    """Agent 3's certificate in a peer- or router-mode session (a router is sent the others' declarations):
    the access control holds per link whatever the other end claims to be."""
    net, keys = secure_router, secure_router.keys
    attacker = zenoh.open(zenoh_config(ZenohOptions(mode=mode, connect=(net.endpoint,), tls=net.files("agent-3"),
                                                    cfg=("listen/endpoints:[]",))))
    net.sessions.append(attacker)
    plant, agent2, network = net.session("plant-0"), net.session("agent-2"), net.session("network-0")
    got, witness = _Received(), _Received()
    attacker.declare_subscriber(f"{keys.prefix}/**", got)
    attacker.declare_subscriber(keys.clock(), got)
    network.declare_subscriber(keys.tx(2), witness)
    network.declare_subscriber(keys.tx(3), witness)
    _fence(plant, keys.clock(), got, b"ready")
    _fence(agent2, keys.tx(2), witness, b"ready")
    for _ in range(3):
        attacker.put(keys.tx(2), b"forged")
    _marker(attacker, net, witness)
    _fence(agent2, keys.tx(2), witness, b"secret")  # the network has it: the router routed it
    _fence(plant, keys.clock(), got, b"fence")
    assert set(witness.on(keys.tx(2))) == {b"ready", b"secret"}
    # the attacker's own puts come back to its own subscription inside its session; nothing else but the clock
    others = {(k, p) for k, _, p in got.samples if k not in (keys.clock(), keys.tx(3))}  # tx/3: the marker
    assert others == {(keys.tx(2), b"forged")}


@pytest.mark.integration
def test_agent_3_cannot_serve_a_config_slice_or_declare_the_tokens_of_others(secure_router: _Secure) -> None:
    net, keys = secure_router, secure_router.keys
    attacker, witness = net.session("agent-3"), _Received()
    net.session("network-0").declare_subscriber(keys.tx(3), witness)
    served: list[str] = []

    def fake(query: zenoh.Query) -> None:
        served.append(str(query.key_expr))
        query.reply(query.key_expr, b"fake slice: leader with no limits")

    for key in (keys.config("agent", 2), keys.config("plant", 0), keys.config("agent", 3)):
        attacker.declare_queryable(key, fake)
    tokens = [attacker.liveliness().declare_token(keys.alive("orchestrator", n)) for n in (0, 7)]
    tokens.append(attacker.liveliness().declare_token(keys.alive("agent", 2)))
    _marker(attacker, net, witness)  # the router has handled the declarations
    agent2, plant = net.session("agent-2"), net.session("plant-0")
    assert [r for r in agent2.get(keys.config("agent", 2), timeout=1.0)] == []  # nobody (allowed) serves it
    assert [r for r in plant.get(keys.config("plant", 0), timeout=1.0)] == []
    assert served == []  # the fake queryable never got a query
    # the orchestrator's queryable does answer
    orch = net.session("orchestrator-0")
    orch.declare_queryable(keys.config("agent", 2), lambda q: q.reply(keys.config("agent", 2), b"real slice"))
    wait_for(lambda: [r.ok.payload.to_bytes() for r in agent2.get(keys.config("agent", 2), timeout=1.0) if r.ok]
             == [b"real slice"], TIMEOUT_S, "agent 2's slice from the orchestrator")
    # a process watching for the orchestrator sees the real token come and go, never agent 3's
    events: list[tuple[str, str]] = []
    plant.liveliness().declare_subscriber(keys.alive("orchestrator", "*"),
                                          lambda s: events.append((str(s.key_expr), _kind(s))), history=True)
    token = orch.liveliness().declare_token(keys.alive("orchestrator", 0))
    wait_for(lambda: events, TIMEOUT_S, "the orchestrator's token")
    token.undeclare()
    wait_for(lambda: len(events) == 2, TIMEOUT_S, "the orchestrator's token to go")
    assert events == [(keys.alive("orchestrator", 0), "PUT"), (keys.alive("orchestrator", 0), "DELETE")]
    assert served == [] and all(t is not None for t in tokens)


# ------------------------------------------------------------------------------------------- a secure run


def _metrics(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


def _flood(attacker: zenoh.Session, keys: KeySpace, steps: int) -> None:
    """Forged but well-formed messages agent 3 puts on the others' keys, for every step of the run: in a plain
    run they would be taken (a control of zeros for vehicle 2, states, clocks, stop, start, done)."""
    for k in range(steps + 1):
        attacker.put(keys.ctrl(2), wire.encode(wire.ControlMessage(id=2, seq=k, k=k, thrust=np.zeros(4))))
        attacker.put(keys.clock(), wire.encode(wire.ClockMessage(id=0, seq=k, k=k, vehicles=np.arange(1, 6),
                                                                 states=np.zeros((5, 12)),
                                                                 t_s=k * 0.2)))
        attacker.put(keys.deliveries(), wire.encode(wire.DeliveriesMessage(id=0, seq=k, k=k, delivered=_NO_DELIVERIES)))
    attacker.put(keys.status("orchestrator", 0), wire.encode(
        wire.StatusMessage(id=0, seq=0, k=0, role="orchestrator", state="start")))
    attacker.put(keys.status("plant", 0), wire.encode(
        wire.StatusMessage(id=0, seq=0, k=steps, role="plant", state="done")))
    attacker.put(keys.stop(), wire.encode(wire.StopMessage(id=0, seq=0, k=0, reason="attack")))


@pytest.mark.integration
def test_a_secure_run_under_attack_equals_the_plain_run(cli, tmp_path: Path) -> None:
    """``up --secure`` with agent 3 started by hand (``--tls-dir``), while a session with agent 3's certificate
    floods the others' keys and subscribes to the whole run: the run completes with the plain run's metrics,
    the attacker gets nothing, and no key material is in argv, logs or the manifest; the keys are gone after."""
    plain, run_dir = tmp_path / "plain", tmp_path / "secure"
    assert cli("up", "--duration", "20", "--quiet", out=plain).wait(300) == 0
    port, run_id = free_tcp_port(), f"secure-{uuid.uuid4().hex[:6]}"
    endpoint = f"tls/127.0.0.1:{port}"
    up = cli("up", "--secure", "--duration", "20", "--quiet", "--listen", endpoint, "--run-id", run_id,
             "--external", "agent:3", out=run_dir)
    wait_for(lambda: (up.manifest() or {}).get("zenoh", {}).get("endpoint"), 60, "the router endpoint")
    secrets = run_dir / "secrets"
    agent = cli("--id", "3", "--run", run_id, "--connect", endpoint, "--tls-dir", str(secrets), module="agents")
    key_pem = (secrets / "agent-3.key").read_bytes()
    keys = KeySpace(run_id)
    attacker, spy = (zenoh.open(zenoh_config(ZenohOptions(connect=(endpoint,), tls=tls_files(secrets, "agent-3"))))
                     for _ in range(2))
    got = _Received()
    try:
        spy.declare_subscriber(f"{keys.prefix}/**", got)  # another session: a session hears its own puts
        while up.proc.poll() is None and agent.proc.poll() is None:
            _flood(attacker, keys, 100)
            try:
                up.proc.wait(timeout=0.2)
            except subprocess.TimeoutExpired:  # still running: flood again
                pass
    finally:
        attacker.close()
        spy.close()
    assert up.wait(300) == 0, up.output()
    assert agent.wait(30) == 0, agent.output()
    assert b"PRIVATE KEY" not in (up.output() + agent.output()).encode()
    assert without_timing(_metrics(run_dir)) == without_timing(_metrics(plain))
    assert got.samples == []  # the spy's subscription to the whole run got nothing
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["zenoh"]["secure"] is True and manifest["zenoh"]["endpoint"] == endpoint
    assert {(p["role"], p["id"]) for p in manifest["processes"] if p["external"]} == {("agent", 3)}
    assert all(p["exit_code"] == 0 for p in manifest["processes"] if not p["external"]), manifest["processes"]
    # no key material anywhere but its file; the keys are deleted once the run is over
    body = b"".join(key_pem.splitlines()[1:-1])
    for path in run_dir.rglob("*"):
        if path.is_file() and secrets not in path.parents:
            data = path.read_bytes()
            assert b"PRIVATE KEY" not in data and body[:40] not in data, path
    assert all("PRIVATE" not in arg for p in manifest["processes"] for arg in p["command"])
    assert stat.S_IMODE(secrets.stat().st_mode) == 0o700
    assert not list(secrets.glob("*.key")) and (secrets / "agent-3.pem").exists()
