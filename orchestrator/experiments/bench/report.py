"""The bench's targets and its readable table."""

from __future__ import annotations

import logging
from typing import Any

from orchestrator.experiments.bench.config import CONTROLLER_BENCH

log = logging.getLogger(__name__)


def _target(name: str, value: float | None, op: str, bound: float, unit: str) -> dict[str, Any]:
    met = None if value is None else (value <= bound if op == "<=" else value >= bound)
    return {"name": name, "value": value, "target": f"{op} {bound:g}{unit}", "met": met}


FINISHED = ("completed", "diverged")  # run statuses of a run that stepped to its end


def targets(result: dict[str, Any]) -> list[dict[str, Any]]:
    """The speed targets (docs/speed.md) against the measured values (those measured in this bench)."""
    out = []
    if "solver" in result:
        s = result["solver"]
        out += [_target("solver median", s["median_ms"], "<=", 1, " ms"),
                _target("solver p95 / median", s["p95_ms"] / s["median_ms"] if s["median_ms"] else None, "<=", 3,
                        "x"),
                _target("speedup over IPOPT", result["speedup"], ">=", 15, "x"),
                _target("RTI median", result["rti"]["median_ms"], "<=", 3, " ms")]
    a = result.get("accuracy")
    if a:
        out.append(_target("closed-loop metrics vs IPOPT", a["max_abs_difference_m"], "<=", 1e-4, " m"))
    r = result.get("run")
    if r:
        out += [_target(f"RTF EDMPC ({r['duration_s']:g} s run)", r["rtf_edmpc"], ">=", 50, ""),
                _target(f"RTF DMPC ({r['duration_s']:g} s run)", r["rtf_dmpc"], ">=", 20, ""),
                _target("work outside the solver (EDMPC)", r["overhead_ms_per_step"], "<=", 2, " ms/step"),
                _target("start-up (warm caches)", result.get("startup_s"), "<=", 5, " s")]
    c = result.get("controller")
    if c:
        out += [_target("testbed per step outside the controller (in process)", c["testbed_ms_per_step"], "<=", 2,
                        " ms/step"),
                _target("the same through the processes (consensus)", c["processes_ms_per_step"], "<=", 2,
                        " ms/step")]
    rows = result.get("scaling")
    if rows:
        first = result["scaling_settings"]["profiles"][0]
        at_40 = [row for row in rows if row["n"] == 40 and row["profile"] == first]
        big = max(rows, key=lambda row: row["n"])
        peaks = [row["peak_rss_mb_per_agent"] for row in rows if row["peak_rss_mb_per_agent"] is not None]
        at_100 = [row for row in rows if row["n"] == 100 and row["profile"] == first]
        out += [_target(f"RTF at N = 40 ({first})", at_40[0]["rtf"] if at_40 else None, ">=", 2, ""),
                _target(f"RTF at N = 100 ({first})", at_100[0]["rtf"] if at_100 else None, ">=", 0.5, "")]
        for row in at_40[:1] + at_100[:1]:  # issue 21: no fallback at scale, the formation held
            lo, hi = row["distance_error_m"]
            known = row.get("solves") and row.get("solver_fallbacks") is not None  # a run without metrics: none
            share = 100 * row["solver_fallbacks"] / row["solves"] if known else None
            out += [_target(f"fallbacks at N = {row['n']} ({first})", share, "<=", 1, " % of solves"),
                    _target(f"distance error at N = {row['n']} ({first})",
                            max(abs(lo), abs(hi)) if lo is not None and hi is not None else None, "<=", 0.3, " m")]
        out += [
                _target(f"wall-time exponent in N ({first})", result.get("scaling_exponent"), "<=", 1.2, ""),
                # the target "finish a 60 s run": a run that lost its formation (diverged) has finished too
                _target(f"N = {big['n']} runs finished", float(all(row["status"] in FINISHED for row in rows
                                                                    if row["n"] == big["n"])), ">=", 1, ""),
                _target("peak RSS per agent", max(peaks) if peaks else None, "<=", 250, " MB"),
                _target("memory of the largest run (PSS)", result.get("memory_mb_total"), "<=", 24 * 1024, " MB")]
    t = result.get("transport")
    if t:
        out.append(_target("plan publish->receive median", t["zenoh"]["median_ms"], "<=", 1, " ms"))
    sec = result.get("secure")
    if sec:
        out += [_target("secure start-up overhead", sec["startup_s"]["overhead_pct"], "<=", 10, " %"),
                _target("secure start-up, added for certain", sec["startup_added_pct"], "<=", 10, " %"),
                _target("secure per-step overhead", sec["ms_per_step"]["overhead_pct"], "<=", 10, " %")]
    rt = result.get("routers")
    if rt:
        out.append(_target("two-router wall ratio", rt["wall_ratio"], "<=", 1.10, ""))
    rec = result.get("recording")
    if rec:
        share = rec["share_of_run_wall"]
        out += [_target("run.mcap writing / lockstep run wall", None if share is None else 100 * share, "<=", 5, " %"),
                _target(f"run.mcap size ({rec['steps']} steps)", rec["bytes"] / 1e6, "<=", 20, " MB")]
    return out


def _f(v: Any, spec: str = ".2f") -> str:
    return "n/a" if v is None else format(v, spec) if isinstance(v, (int, float)) else str(v)


def format_table(result: dict[str, Any]) -> str:
    """The readable report."""
    lines = [f"bench: scenario {result['scenario']}, solver {result['solver_config']}"
             + (" (--quick)" if result["quick"] else ""), ""]
    if "solver" in result:
        s = result
        lines += [f"OCP solves ({s['instances']['count']} instances of {s['instances']['agents']} agents: "
                  f"{s['instances']['source']}), wall ms per solve",
                  f"  {'':10s} {'name':22s} {'first':>8s} {'median':>8s} {'p95':>8s} {'max':>8s} "
                  f"{'iter':>5s} {'fail':>5s} {'fallb':>5s} {'build s':>8s}"]
        for key in [k for k in ("solver", "reference", "rti", "sqpmethod", "wheel") if k in s]:
            r = s[key]
            lines.append(f"  {key:10s} {r['name']:22s} {_f(r['first_ms'], '8.2f')} "
                         f"{_f(r['median_ms'], '8.2f')} {_f(r['p95_ms'], '8.2f')} {_f(r['max_ms'], '8.2f')} "
                         f"{_f(r['iterations_median'], '5.1f')} {r['failures']:5d} {r['fallbacks']:5d} "
                         f"{_f(r['build_s'], '8.2f')}")
        lines += [f"  speedup (reference median / solver median): {s['speedup']:.1f}x"]
        if "speedup_sqpmethod" in s:
            lines.append(f"  speedup over sqpmethod (the same SQP through casadi): {s['speedup_sqpmethod']:.2f}x")
        if "speedup_wheel" in s:
            lines.append(f"  speedup over the wheel's hpipm (the same SQP on casadi's generic BLASFEO): "
                         f"{s['speedup_wheel']:.2f}x")
        lines.append("")
    a = result.get("accuracy")
    if a:
        lines.append("closed-loop formation metrics, solver vs IPOPT (m): "
                     "min / max distance error, max shape error")
        for c in ("edmpc", "dmpc"):
            row = a[c]
            fmt = " / ".join(f"{row['solver'][k]:+.4f} vs {row['reference'][k]:+.4f}" for k in row["solver"])
            lines.append(f"  {c:6s} {fmt}  (max |diff| {row['max_abs_difference_m'] * 100:.2f} cm)")
        lines.append("")
    r = result.get("run")
    if r:
        lines.append(f"full lockstep runs through the processes ({r['duration_s']:g} s)")
        for c in ("edmpc", "dmpc"):
            x = r[c]
            lines.append(f"  {c:6s} {x['status']:9s} wall {_f(x['wall_s'])} s  RTF {_f(x['rtf'], '.1f')}  "
                         f"start-up {_f(x['startup_s'])} s  "
                         f"transport {_f(x['transport_ms_per_step'])} ms/step  solves {_f(x['solves'], 'd')}")
        lines.append("")
    t = result.get("trace")
    if t:
        untraced = (result.get("run") or {}).get("rtf_edmpc")
        lines.append(f"per-hop trace of an EDMPC lockstep run ({t['duration_s']:g} s, every process traced): "
                     f"{t['status']}, RTF {_f(t['rtf'], '.1f')} (untraced: {_f(untraced, '.1f')})")
        lines += [f"  {h['hop']:52s} {h['count']:6d}  median {h['median_ms']:8.3f} ms  p95 {h['p95_ms']:8.3f} ms"
                  for h in t["hops"]]
        lines.append("")
    c = result.get("controller")
    if c:
        lines.append(f"the testbed's cost outside the controllers' step, per step of the formation "
                     f"({c['duration_s']:g} s lockstep runs)")
        for name in CONTROLLER_BENCH:
            x = c[name]
            lines.append(f"  {name:9s} in process: wall {x['wall_s']:.2f} s, inside step "
                         f"{x['controller_ms_per_step']:.3f} ms/step, outside {x['testbed_ms_per_step']:.3f} ms/step")
        p = c["consensus_processes"]
        lines += [f"  consensus through the processes: {p['status']}, outside step (critical path) "
                  f"{_f(p['transport_ms_per_step'], '.3f')} ms/step, wall {_f(p['wall_s'])} s", ""]
    rec = result.get("recording")
    if rec:
        lines += [f"run.mcap of the EDMPC run: written in {rec['write_s']:.3f} s "
                  f"({_f(100 * rec['share_of_run_wall'] if rec['share_of_run_wall'] else None, '.1f')} % of its "
                  f"stepping wall time, {_f(100 * rec['share_of_up'] if rec['share_of_up'] else None, '.1f')} % of "
                  f"the whole up), {rec['bytes'] / 1e6:.2f} MB", ""]
    if result.get("scaling"):
        settings = result["scaling_settings"]
        lines.append(f"scaling: EDMPC, {settings['shape']} formations, {settings['duration_s']:g} s runs")
        lines.append(f"  {'N':>4s} {'profile':22s} {'status':9s} {'wall/sim s':>10s} {'RTF':>6s} {'start-up s':>10s} "
                     f"{'overhead ms':>11s} {'RSS MB/agent':>12s} {'PSS MB all':>10s} {'distance error m':>17s} "
                     f"{'fallbacks':>15s}")
        for row in result["scaling"]:
            lo, hi = row["distance_error_m"]
            lines.append(f"  {row['n']:4d} {row['profile']:22s} {row['status']:9s} "
                         f"{_f(row['wall_per_sim_s'], '10.3f')} {_f(row['rtf'], '6.2f')} "
                         f"{_f(row['startup_s'], '10.2f')} {_f(row['overhead_ms_per_step'], '11.2f')} "
                         f"{_f(row['peak_rss_mb_per_agent'], '12.0f')} {_f(row['memory_mb_total'], '10.0f')} "
                         f"  [{_f(lo, '+.2f')}, {_f(hi, '+.2f')}] "
                         f"{_f(row.get('solver_fallbacks'), '7.0f')} of {_f(row.get('solves'), '<6.0f')}")
        lines += ["  fitted exponent of wall time in N: " + ", ".join(
            f"{p} {_f(x)}" for p, x in result["scaling_exponents"].items()), ""]
    t = result.get("transport")
    if t:
        lines += [f"transport of a plan message ({t['bytes']} bytes)",
                  f"  msgpack encode+decode  median {t['msgpack']['median_ms']:.3f} ms  p99 "
                  f"{t['msgpack']['p99_ms']:.3f} ms",
                  f"  zenoh publish->receive median {t['zenoh']['median_ms']:.3f} ms  "
                  f"p99 {t['zenoh']['p99_ms']:.3f} ms  "
                  f"(half of the round trip, {t['zenoh']['messages']} messages)",
                  ""]
    sec = result.get("secure")
    if sec:
        lines += [f"secure mode: {sec['repeats']} plain and {sec['repeats']} secure EDMPC runs "
                  f"({sec['duration_s']:g} s, interleaved), medians; the same metrics in every run: "
                  f"{sec['same_metrics']}",
                  f"  {'':24s} {'plain':>9s} {'secure':>9s} {'overhead':>9s}"]
        for key, label in (("startup_s", "start-up s"), ("ms_per_step", "wall ms/step"),
                           ("transport_ms_per_step", "transport ms/step"), ("elapsed_s", "whole up s")):
            row = sec[key]
            lines.append(f"  {label:24s} {_f(row['plain'], '9.3f')} {_f(row['secure'], '9.3f')} "
                         f"{_f(row['overhead_pct'], '8.1f')}%")
        t = sec["transport"]
        lines += [f"  certificates and policy of a run: {sec['pki_ms']:.1f} ms; a session opens in "
                  f"{t['tcp_open_ms']:.2f} ms (tcp), {t['tls_open_ms']:.2f} ms (tls): start-up gains at most "
                  f"{sec['startup_added_ms']:.0f} ms ({_f(sec['startup_added_pct'], '.1f')} % of the plain median)",
                  f"  plan publish->receive ({t['bytes']} bytes): tcp median {t['tcp_median_ms']:.3f} ms, "
                  f"tls + access control median {t['tls_acl_median_ms']:.3f} ms", ""]
    rt = result.get("routers")
    if rt:
        lines += [f"two Zenoh routers, linked (agents {rt['placement'][0]} behind router 0, {rt['placement'][1]} "
                  f"behind router 1): {rt['repeats']} one-router and {rt['repeats']} two-router EDMPC runs "
                  f"({rt['duration_s']:g} s, interleaved), medians; the same metrics in every run: "
                  f"{rt['metrics_equal']}",
                  f"  {'':12s} {'wall s':>9s} {'start-up s':>11s} {'whole up s':>11s}"]
        for key in ("one", "two"):
            row = rt[key]
            lines.append(f"  {key + (' routers' if key == 'two' else ' router'):12s} {_f(row['wall_s'], '9.3f')} "
                         f"{_f(row['startup_s'], '11.3f')} {_f(row['elapsed_s'], '11.3f')}")
        lines += [f"  wall ratio (two / one): {_f(rt['wall_ratio'], '.3f')}", ""]
    if result.get("startup_s") is not None:
        lines += [f"start-up (up -> first step, warm caches): {result['startup_s']:.2f} s", ""]
    lines.append("targets (reported, not asserted)")
    for tg in result["targets"]:
        mark = {True: "met", False: "MISSED", None: "n/a"}[tg["met"]]
        lines.append(f"  {tg['name']:36s} {_f(tg['value'], '.3g'):>10s}  {tg['target']:>10s}  {mark}")
    return "\n".join(lines)
