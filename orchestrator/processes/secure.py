"""Secure mode (``up --secure``): a per-run CA, one certificate per process, and the router's access control.

The orchestrator makes a fresh certificate authority for every run, issues one certificate per process whose
common name is the process identity (``agent-3``, ``plant-0``, ...), and throws the CA's private key away, so
nobody can issue another certificate for the run. The files go to a private folder of the run (``secrets/``,
mode 0700, every file 0600); processes get the folder's path (``--tls-dir``), never key material. The router
listens on ``tls/`` only, with mutual TLS, and Zenoh's access control lets each identity put, subscribe,
query, serve and declare liveliness only on the keys of its role: :func:`run_rights` says which, from the
run's :class:`~network.bus.KeySpace` and its resolved processes, and :func:`access_control` turns that into
the router's ``access_control`` configuration (default: deny).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from common.config import ConfigError
from network.bus import CA_FILE, KeySpace, identity, key_matches, tls_file_names

SECRETS_DIR = "secrets"  # the run folder's private folder
POLICY_FILE = "access_control.json"  # the router's policy, beside the certificates
ROUTER_HOSTS = ("localhost", "127.0.0.1", "::1")  # the names a client may connect to the router by
VALIDITY = dt.timedelta(days=2)  # a run's certificates outlive any run, not by much

if TYPE_CHECKING:
    from cryptography import x509

    from orchestrator.scenarios import Resolved


@dataclass(frozen=True, order=True)
class Identity:
    """A process of a run as its certificate names it: ``<role>-<id>``."""

    role: str
    id: int

    @property
    def name(self) -> str:
        """The certificate's common name and the files' stem."""
        return identity(self.role, self.id)


ROUTER = Identity("router", 0)
ORCHESTRATOR = Identity("orchestrator", 0)


@dataclass(frozen=True)
class Rights:
    """What one process may do through the router, as key expressions of its run.

    Attributes:
        puts: keys it publishes on.
        subscribes: key expressions it subscribes to (the router sends it only samples on these).
        queries: keys it queries (replies on them come back).
        serves: keys it answers queries on.
        tokens: liveliness tokens it declares.
        watches: liveliness key expressions it watches (a liveliness subscriber, with history).
    """

    puts: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()
    queries: tuple[str, ...] = ()
    serves: tuple[str, ...] = ()
    tokens: tuple[str, ...] = ()
    watches: tuple[str, ...] = ()


# ---------------------------------------------------------------------------------------------------- the policy


def _process_rights(keys: KeySpace, me: Identity) -> Rights:
    """What every process run by :func:`network.runtime.run_process` does besides its node."""
    return Rights(
        puts=(keys.status(me.role, me.id),),
        subscribes=(keys.stop(),),
        queries=(keys.config(me.role, me.id),),
        tokens=(keys.alive(me.role, me.id),),
        watches=(keys.alive(ORCHESTRATOR.role, "*"),),
    )


def _merge(*parts: Rights) -> Rights:
    def union(name: str) -> tuple[str, ...]:
        return tuple(dict.fromkeys(k for p in parts for k in getattr(p, name)))

    return Rights(**{name: union(name) for name in Rights.__dataclass_fields__})


def run_rights(keys: KeySpace, resolved: Resolved) -> dict[Identity, Rights]:
    """Every identity of the resolved run and its rights: exactly what each node publishes, reads and declares.

    Agent i puts ``tx/i``, ``ctrl/i``, ``telemetry/i``, ``status/agent/i`` and reads its state, the plans its
    in-neighbours send it and (lockstep) the deliveries; the plant puts the states, the clock and its status and
    reads the controls and the orchestrator's start; the network reads the plans of the senders and (lockstep)
    the clock and puts the deliveries to every receiver, ``deliveries`` and the link records; the orchestrator
    serves every config slice, says start and stop, and reads what the recorder records. With the PX4 plant,
    one ``autopilot-i`` per vehicle (``python -m orchestrator.px4_sitl`` started by hand) reads the plant's slice
    and the stop message.

    Args:
        keys: the run's keys.
        resolved: the resolved scenario.
    """
    lockstep = resolved.plant.clock == "lockstep"
    agents = {cfg.id: cfg for cfg in resolved.agents}
    vehicles = [v.id for v in resolved.plant.vehicles]
    links = [(link.src, link.dst) for link in resolved.network.links]
    processes = [Identity("network", 0), Identity("plant", 0), *(Identity("agent", i) for i in agents)]
    rights: dict[Identity, Rights] = {}
    for i, cfg in agents.items():
        me = Identity("agent", i)
        rights[me] = _merge(_process_rights(keys, me), Rights(
            puts=(keys.tx(i), keys.ctrl(i)),
            # the plant's one message a step holds every vehicle's state, so every agent reads them all
            subscribes=(keys.clock(), *(keys.rx(i, n.id) for n in cfg.in_neighbours),
                        *(keys.rx(i, src) for src in cfg.safety_in),  # the safety graph's (issue 20)
                        *((keys.deliveries(),) if lockstep else ())),
        ))
    network = Identity("network", 0)
    rights[network] = _merge(_process_rights(keys, network), Rights(
        puts=(*(keys.rx(dst, src) for src, dst in links), *((keys.deliveries(),) if lockstep else ()),
              keys.link_records()),
        # lockstep: the senders' controls name the plans they broadcast, which the network waits for
        subscribes=(*(keys.tx(src) for src in sorted({src for src, _ in links})),
                    *((keys.ctrl(src) for src in sorted({src for src, _ in links})) if lockstep else ())),
    ))
    plant = Identity("plant", 0)
    rights[plant] = _merge(_process_rights(keys, plant), Rights(
        puts=(keys.clock(),),
        subscribes=(*(keys.ctrl(i) for i in vehicles), keys.status(ORCHESTRATOR.role, ORCHESTRATOR.id)),
        # a restarted agent (orchestrator.processes.supervision) is handed the state it waits on when its token is back
        watches=(keys.alive("agent", "*"),),
    ))
    rights[ORCHESTRATOR] = Rights(
        puts=(keys.status(ORCHESTRATOR.role, ORCHESTRATOR.id), keys.stop()),
        # what orchestrator.processes.harness.attach_recorder subscribes to
        subscribes=(keys.clock(), keys.ctrl("*"), keys.tx("*"), keys.link_records(), keys.status("*", "*")),
        serves=tuple(keys.config(p.role, p.id) for p in processes),
        tokens=(keys.alive(ORCHESTRATOR.role, ORCHESTRATOR.id),),
    )
    if resolved.plant.backend == "px4":
        for i in vehicles:
            me = Identity("autopilot", i)
            rights[me] = Rights(queries=(keys.config("plant", 0),), subscribes=(keys.stop(),),
                                watches=(keys.alive("plant", 0), keys.alive(ORCHESTRATOR.role, "*")))
    return dict(sorted(rights.items()))


# (the field of Rights, the message, the flow): ingress is what the router takes from the process, egress what it
# sends the process. A subscriber's samples come out of the router, a queryable's queries too, and so on.
_GRANTS: tuple[tuple[str, str, str], ...] = (
    ("puts", "put", "ingress"),
    ("subscribes", "declare_subscriber", "ingress"),
    ("subscribes", "put", "egress"),
    ("queries", "query", "ingress"),
    ("queries", "reply", "egress"),
    ("serves", "declare_queryable", "ingress"),
    ("serves", "query", "egress"),
    ("serves", "reply", "ingress"),
    ("tokens", "liveliness_token", "ingress"),
    ("watches", "declare_liveliness_subscriber", "ingress"),
    ("watches", "liveliness_token", "egress"),
)


def _learns(rights: Mapping[Identity, Rights], puts: tuple[str, ...]) -> tuple[str, ...]:
    """The subscriptions of the run that match one of ``puts``: a Zenoh 1.x publisher sends only while it knows
    of a matching subscriber (the router declares them to it), so it must be allowed to learn of those."""
    subscriptions = sorted({s for r in rights.values() for s in r.subscribes})
    return tuple(s for s in subscriptions if any(key_matches(s, key) for key in puts))


def access_control(rights: Mapping[Identity, Rights]) -> dict[str, Any]:
    """The router's ``access_control`` section: default deny, and one subject per identity (its certificate's
    common name, over TLS) allowed exactly its :class:`Rights`, plus learning of the subscriptions its puts match.

    The publications are checked as they come in (a put on a key not its own is dropped by the router), the
    subscriptions both as they are declared and as each sample goes out, likewise queries, replies and tokens.
    """
    rules, subjects, policies = [], [], []
    for who, r in rights.items():
        mine = []
        grants = [(getattr(r, field), field, message, flow) for field, message, flow in _GRANTS]
        grants.append((_learns(rights, r.puts), "puts", "declare_subscriber", "egress"))
        for key_exprs, field, message, flow in grants:
            if not key_exprs:
                continue
            rule_id = f"{who.name}/{field}/{message}/{flow}"
            rules.append({"id": rule_id, "permission": "allow", "flows": [flow], "messages": [message],
                          "key_exprs": list(key_exprs)})
            mine.append(rule_id)
        subjects.append({"id": who.name, "cert_common_names": [who.name], "link_protocols": ["tls"]})
        if mine:
            policies.append({"id": who.name, "rules": mine, "subjects": [who.name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# ---------------------------------------------------------------------------------------------- the certificates


def _write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` with mode 0600 from its creation (an existing file is replaced)."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)  # whatever the umask


def _name(common_name: str) -> x509.Name:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "edmpc-sil"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def private_dir(path: Path) -> Path:
    """Create ``path`` (mode 0700) or tighten it to 0700; ConfigError naming ``--secure`` if it cannot be."""
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(path, 0o700)
    except OSError as exc:
        raise ConfigError("--secure", f"cannot make the private folder {path}: {exc.strerror or exc}") from None
    return path


def make_pki(directory: Path, identities: Iterable[Identity], run_id: str,
             hosts: tuple[str, ...] = ROUTER_HOSTS) -> Path:
    """Issue a fresh CA and one certificate per identity into ``directory`` (0700, files 0600).

    Writes ``ca.pem`` (the CA's certificate: the CA's key is never written) and ``<role>-<id>.pem`` /
    ``<role>-<id>.key`` per identity. The router's certificate is a TLS server's, with ``hosts`` as its subject
    alternative names; every other is a TLS client's. Keys are P-256 (ECDSA), PKCS#8 PEM.

    Returns:
        ``directory``.
    """
    # imported here: a plain run (the router, the orchestrator) never pays for cryptography's import
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    private_dir(directory)
    for stale in [*directory.glob("*.pem"), *directory.glob("*.key"), directory / POLICY_FILE]:
        stale.unlink(missing_ok=True)  # a run folder used again: nothing of the last run's PKI stays valid here
    now = dt.datetime.now(dt.UTC) - dt.timedelta(minutes=5)  # clock skew between processes of one machine
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = _name(f"edmpc-sil run {run_id} CA")
    ca_cert = (
        x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
        .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now).not_valid_after(now + VALIDITY)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                     crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    _write_private(directory / CA_FILE, ca_cert.public_bytes(serialization.Encoding.PEM))
    for who in identities:
        key = ec.generate_private_key(ec.SECP256R1())
        server = who == ROUTER
        builder = (
            x509.CertificateBuilder().subject_name(_name(who.name)).issuer_name(ca_name)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now).not_valid_after(now + VALIDITY)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH if server
                                                  else ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        )
        if server:
            builder = builder.add_extension(x509.SubjectAlternativeName([_san(h) for h in hosts]), critical=False)
        cert = builder.sign(ca_key, hashes.SHA256())
        cert_name, key_name = tls_file_names(who.name)
        _write_private(directory / cert_name, cert.public_bytes(serialization.Encoding.PEM))
        _write_private(directory / key_name, key.private_bytes(serialization.Encoding.PEM,
                                                              serialization.PrivateFormat.PKCS8,
                                                              serialization.NoEncryption()))
    return directory


def _san(host: str) -> x509.GeneralName:
    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def remove_keys(directory: Path) -> list[Path]:
    """Delete the private keys of ``directory`` (at the end of a run: the certificates and the policy stay, to
    be read); the paths deleted."""
    keys = sorted(directory.glob("*.key"))
    for path in keys:
        path.unlink(missing_ok=True)
    return keys


def write_policy(directory: Path, policy: Mapping[str, Any]) -> Path:
    """Write the router's access-control policy as JSON (0600) into the private folder; its path."""
    path = directory / POLICY_FILE
    _write_private(path, json.dumps(policy, indent=2).encode())
    return path


def read_policy(path: Path) -> dict[str, Any]:
    """The policy written by :func:`write_policy`; ConfigError naming ``--access-control`` if unreadable."""
    try:
        policy = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError("--access-control", f"cannot read {path}: {exc}") from None
    if not isinstance(policy, dict) or policy.get("enabled") is not True:
        raise ConfigError("--access-control", f"{path} is not an enabled access_control section")
    return policy


__all__ = ["ORCHESTRATOR", "POLICY_FILE", "ROUTER", "SECRETS_DIR", "Identity", "Rights", "access_control",
           "make_pki", "private_dir", "read_policy", "remove_keys", "run_rights", "write_policy"]
