"""The paper's scenario in closed loop, in process (the in-memory harness runs the same nodes as `up`).

These are the acceptance figures of the core: the band of Section 5 for EDMPC, DMPC and the decoupled control
side by side, the gust, the literal reading, convergence without delays and disturbance, determinism.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from orchestrator.processes.harness import run_in_memory
from orchestrator.results.metrics import compute_metrics
from orchestrator.scenarios import load_scenario, resolve
from tests.conftest import harness_run, without_timing

pytestmark = pytest.mark.closed_loop


_run = harness_run

def _band(m: dict[str, Any]) -> tuple[float, float]:
    f = m["formation"]
    return f["distance_error_min_m"], f["distance_error_max_m"]


def test_paper_edmpc_inside_the_papers_band() -> None:
    m, rec = _run("paper", "edmpc")
    lo, hi = _band(m)
    assert -0.21 <= lo and hi <= 0.19, (lo, hi)  # Section 5: [−0.21 m, 0.19 m]
    assert m["thrust_bound_violations"] == 0 and m["nan_count"] == 0
    assert not m["diverged"] and m["min_separation_m"] is not None
    assert np.isfinite(rec.states).all()
    assert m["totals"]["solver_failures"] == 0
    # one link message per broadcast per out-neighbour, delivered, dropped or still in flight at the end
    per_agent, net = m["per_agent"], m["network"]
    out_degree = {"1": 2, "2": 1, "3": 1, "4": 0, "5": 0}
    assert net["sent"] == sum(per_agent[i]["broadcasts"] * d for i, d in out_degree.items())
    assert net["sent"] == net["delivered"] + net["dropped"] + net["in_flight"]
    # every follower composes the formation: its own keeping-phase error is small too
    for fid, f in m["formation"]["per_follower"].items():
        assert abs(f["distance_error_max_m"]) < 0.19 and abs(f["distance_error_min_m"]) < 0.21, fid


def test_edmpc_needs_at_most_a_quarter_of_dmpcs_solves_and_broadcasts() -> None:
    e, _ = _run("paper", "edmpc")
    d, _ = _run("paper", "dmpc")
    assert e["totals"]["solves"] <= 0.25 * d["totals"]["solves"]
    assert e["totals"]["broadcasts"] <= 0.25 * d["totals"]["broadcasts"]
    assert d["totals"]["trigger_reasons"]["periodic"] > 0 and e["totals"]["trigger_reasons"]["periodic"] == 0


def test_dmpc_and_decoupled_side_by_side() -> None:
    d, _ = _run("paper", "dmpc")
    c, _ = _run("paper", "decoupled")
    for m in (d, c):
        lo, hi = _band(m)
        assert -0.21 <= lo and hi <= 0.19
        assert m["thrust_bound_violations"] == 0 and m["nan_count"] == 0
    assert c["totals"]["broadcasts"] == 0 and c["network"]["sent"] == 0
    # DMPC, solving every step, keeps the formation tighter than the event-triggered controllers
    assert d["formation"]["shape_error_max_m"] < _run("paper", "edmpc")[0]["formation"]["shape_error_max_m"]


@pytest.mark.parametrize("controller", ["edmpc", "dmpc", "decoupled"])
def test_paper_gust_loses_the_formation_for_every_controller(controller: str) -> None:
    m, _ = _run("paper-gust", controller)
    lo, hi = _band(m)
    assert hi > 0.5  # a 3 m/s² gust for 1 s, unknown to the controllers, is beyond the band for all
    assert m["min_separation_m"] < 0.4 and m["near_misses"] >= 1
    assert m["nan_count"] == 0 and m["totals"]["solver_failures"] == 0
    assert m["totals"]["trigger_reasons"]["deviation"] >= (1 if controller != "dmpc" else 0)


def test_edmpc_measured_keeps_the_formation_on_a_quarter_of_dmpcs_broadcasts() -> None:
    m, _ = _run("paper", "edmpc-measured")
    d, _ = _run("paper", "dmpc")
    c, _ = _run("paper", "decoupled")
    lo, hi = _band(m)
    assert -0.05 <= lo and hi <= 0.05, (lo, hi)
    shape = m["formation"]["shape_error_max_m"]
    assert shape <= 0.07 and shape <= c["formation"]["shape_error_max_m"]
    assert m["totals"]["broadcasts"] <= 0.25 * d["totals"]["broadcasts"]
    # counted from t = 0 (issue 20) its fly-in from Table 2's starts comes within 0.4 m: edmpc-safe keeps clear
    # (tests/test_separation.py); every near miss is in the fly-in
    assert all(p["closest_at_s"] < 5.0 for p in m["safety"]["per_pair"].values() if p["near_misses"])
    assert m["nan_count"] == 0 and m["totals"]["solver_failures"] == 0
    assert m["totals"]["trigger_reasons"]["neighbour"] == 0  # calm flight moves no reference that far


def test_edmpc_measured_halves_the_gusts_error_and_its_followers_react() -> None:
    m, rec = _run("paper-gust", "edmpc-measured")
    c, _ = _run("paper-gust", "decoupled")
    assert m["formation"]["distance_error_max_m"] <= 0.5 * c["formation"]["distance_error_max_m"]
    assert m["nan_count"] == 0 and m["totals"]["solver_failures"] == 0
    gust = slice(150, 160)  # 30 s .. 32 s
    assert "deviation" in set(rec.reasons[gust, rec.index(1)])
    reacted = [f for f in rec.info.followers if "neighbour" in set(rec.reasons[gust, rec.index(f)])]
    assert len(reacted) >= 3, reacted


def test_paper_literal_runs_to_the_end_and_shows_why_it_loses_the_formation() -> None:
    m, rec = _run("paper-literal", "edmpc")
    assert rec.steps_recorded == 300 and m["nan_count"] == 0
    lo, hi = _band(m)
    assert hi > 1.0  # the formation is lost ...
    totals = m["totals"]
    assert totals["stale_solves"] > 0  # ... because references come from plans that are mostly padding
    ages = [a["plan_age_steps"]["max"] for a in m["per_agent"].values() if a["plan_age_steps"]["max"] is not None]
    assert max(ages) > 25  # plans older than a whole horizon
    pads = [a["reference_padding_fraction"]["max"] for a in m["per_agent"].values()]
    assert max(pads) == pytest.approx(1.0)
    assert all(a["inter_event_steps"]["max"] == 25 for a in m["per_agent"].values())


def test_without_delays_and_disturbance_the_tracking_converges() -> None:
    m, _ = _run("paper", "edmpc", "disturbance.bound=0", 'network.profile="none"')
    lo, hi = _band(m)
    assert max(abs(lo), abs(hi)) <= 0.05
    assert m["formation"]["shape_error_max_m"] <= 0.05


def test_same_seed_same_metrics_other_seed_other_metrics() -> None:
    sc = load_scenario("paper", duration_s=20.0)
    a = compute_metrics(run_in_memory(resolve(sc)))
    b = compute_metrics(run_in_memory(resolve(sc)))
    assert without_timing(a) == without_timing(b)
    c = compute_metrics(run_in_memory(resolve(load_scenario("paper", duration_s=20.0, seed=1))))
    assert without_timing(a) != without_timing(c)
    assert not math.isnan(a["formation"]["whole_run"]["distance_error_max_m"])


def test_solves_rescued_by_the_fallback_are_counted_per_agent_and_in_total() -> None:
    # an iteration limit of 1: every SQP solve fails and IPOPT solves it again, so each solve is a fallback and
    # none a failure; the default limit needs none on the paper scenario
    limited = load_scenario("paper", ("ocp.solver.max_iter=1",), duration_s=2.0)
    m = compute_metrics(run_in_memory(resolve(limited)))
    assert m["totals"]["solves"] > 0
    assert m["totals"]["solver_fallbacks"] == m["totals"]["solves"]
    assert m["totals"]["solver_failures"] == 0
    assert all(a["solver_fallbacks"] == a["solves"] for a in m["per_agent"].values())
    plain = compute_metrics(run_in_memory(resolve(load_scenario("paper", duration_s=2.0))))
    assert plain["totals"]["solver_fallbacks"] == 0 and plain["totals"]["solves"] > 0
