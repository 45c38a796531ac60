"""The transport and deployment sections: msgpack and Zenoh for one plan, secure mode, a second router."""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from network import wire
from network.bus import ZenohOptions, transport_latency
from orchestrator.experiments.bench.config import BenchConfig
from orchestrator.experiments.bench.runs import _execute, _median
from orchestrator.scenarios import DeploymentSection, Scenario, resolve, router_of

log = logging.getLogger(__name__)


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
