"""Scenario generator: larger formations for scaling runs, built on the paper scenario.

A leader and N − 1 followers on a ``v`` (two arms trailing the leader) or a ``grid`` (rows behind a front row
that holds the leader in its middle), offsets in the formation frame (forward, left, up) ``spacing_m`` apart.
The topology is a tree rooted at the leader with out-degree at most ``fanout`` (≤ 3): vehicles are attached
in order of their distance to the leader, each to the vehicle with a free slot that minimises link length
plus two spacings per hop that vehicle is from the leader. Plan age grows with every hop (the
nearest-neighbour chain along a V arm has 20 hops at N = 40) and a long link multiplies the formation frame's
error by its length (the shallowest tree links across the V, 20 m): the trade-off gives 7 hops and 3 m links
for ``v`` at N = 40, 4 hops and 2.8 m for ``grid``. Followers start on the ground at ``start_scale`` times
their offset (the paper's start 10 offsets out; the leader's path heads along +x at t = 0, so the formation
frame starts aligned with the world's x and y). Everything else (OCP, trigger, delays, duration) comes from
the base scenario through ``extends``, but the leader's path, which is widened where the formation is wide:

A rigid formation turns with its frame, so a slot R from the leader flies at up to v_L + ω R, ω the heading
rate of the leader's path (the paper's path turns at up to 0.5 rad/s). At R = 50 m (the tips of a 100-vehicle
V) that is 25.5 m/s, far outside what the OCP's model and any formation flight is meant for: the cold starts
of such scenarios took the SQP hundreds of iterations and the formation did not hold (docs/speed.md). So the
path is widened k times (amplitude × k, rate / k: the leader's speed is the same, its turns k times wider),
with the smallest k ≥ 1 that keeps v_L + |ω| R_max, a bound on every slot's speed, within ``slot_speed_mps`` all
along (2 m/s; the paper's formation, 0.5 m offsets, stays within 1.1 m/s). ``slot_speed=0`` keeps the base's
path as it is.

On the command line a generated scenario is named ``gen:SHAPE:N`` with optional ``:key=value,...``
(``--scenario gen:v:40``, ``--scenario gen:grid:20:spacing=1.5,fanout=2``);
``python -m orchestrator.scenarios.generate v 40 --out v40.toml`` writes it as a TOML file.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.config import LeaderPath
from agents.reference import leader_path_state
from common.config import ConfigError, build, check
from orchestrator.scenarios import Scenario, load_mapping, load_scenario
from plant.model import VEL

SHAPES = ("v", "grid")
PREFIX = "gen:"


@dataclass(frozen=True)
class FormationSpec:
    """A generated formation.

    Attributes:
        shape: ``v`` or ``grid``.
        vehicles: number of vehicles, the leader included.
        spacing_m: distance between neighbouring slots of the formation (m).
        fanout: largest out-degree of the topology tree (1 … 3).
        start_scale: initial positions are this many times the offsets (on the ground).
        v_half_angle_deg: half opening angle of the V (degrees).
        slot_speed_mps: the fastest a slot may fly on the leader's path (m/s): the path is widened until it
            does (module docstring); 0: the base's path unchanged.
        base: the scenario the generated one extends.
    """

    shape: str
    vehicles: int
    spacing_m: float = 1.0
    fanout: int = 3
    start_scale: float = 2.0
    v_half_angle_deg: float = 40.0
    slot_speed_mps: float = 2.0
    base: str = "paper"

    def __post_init__(self) -> None:
        check(self.shape in SHAPES, "shape", f"{self.shape!r} is not one of {', '.join(SHAPES)}")
        check(self.vehicles >= 1, "vehicles", f"must be >= 1, got {self.vehicles}")
        check(self.spacing_m > 0, "spacing_m", f"must be positive, got {self.spacing_m}")
        check(1 <= self.fanout <= 3, "fanout", f"must lie in [1, 3], got {self.fanout}")
        check(self.start_scale >= 1, "start_scale", f"must be >= 1, got {self.start_scale}")
        check(0 < self.v_half_angle_deg < 90, "v_half_angle_deg",
              f"must lie in (0, 90), got {self.v_half_angle_deg}")
        check(self.slot_speed_mps >= 0, "slot_speed_mps", f"must be >= 0, got {self.slot_speed_mps}")

    @property
    def name(self) -> str:
        """Scenario name, e.g. ``gen-v-40``."""
        return f"gen-{self.shape}-{self.vehicles}"


def offsets(spec: FormationSpec) -> list[tuple[float, float, float]]:
    """Offsets e_i relative to the leader in the formation frame (forward, left, up), the leader's first."""
    s, n = spec.spacing_m, spec.vehicles
    if spec.shape == "v":
        a = math.radians(spec.v_half_angle_deg)
        out = [(0.0, 0.0, 0.0)]
        for i in range(1, n):
            rank, side = (i + 1) // 2, (1.0 if i % 2 else -1.0)
            out.append((-rank * s * math.cos(a), side * rank * s * math.sin(a), 0.0))
        return out
    cols = max(1, math.ceil(math.sqrt(n)))
    lead = (cols - 1) // 2
    slots = [(-(k // cols) * s, ((k % cols) - lead) * s) for k in range(n)]
    # the leader takes the slot of the front row's middle; the others keep row-major order
    order = [lead] + [k for k in range(n) if k != lead]
    return [(slots[k][0], slots[k][1], 0.0) for k in order]


def path_widening(path: LeaderPath, radius_m: float, slot_speed_mps: float) -> float:
    """The smallest k ≥ 1 with max_t (v_L(t) + |ω(t)| R / k) ≤ ``slot_speed_mps`` on ``path`` widened k times.

    Widened k times (amplitude × k, rate / k) the path keeps its speeds v_L and its heading rate ω is divided
    by k; both are sampled over one period of the base path. ``slot_speed_mps`` 0: 1 (no widening).
    """
    if slot_speed_mps == 0 or radius_m == 0:
        return 1.0
    t = np.linspace(0.0, 2.0 * math.pi / path.rate_radps, 4001)
    ref = leader_path_state(t, path)
    v = np.linalg.norm(ref[:, list(VEL)], axis=1)
    omega = np.abs(np.gradient(np.unwrap(np.arctan2(ref[:, VEL[1]], ref[:, VEL[0]])), t))
    check(slot_speed_mps > v.max(), "slot_speed_mps",
          f"{slot_speed_mps:g} m/s is not above the leader's own speed on its path, {v.max():.3g} m/s")

    def fastest(k: float) -> float:
        return float(np.max(v + omega * radius_m / k))

    lo, hi = 1.0, 2.0
    if fastest(lo) <= slot_speed_mps:
        return 1.0
    while fastest(hi) > slot_speed_mps:
        lo, hi = hi, 2.0 * hi
    for _ in range(60):  # bisection: fastest() falls with k
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if fastest(mid) > slot_speed_mps else (lo, mid)
    return hi


def tree_edges(points: list[tuple[float, float, float]], fanout: int,
               hop_cost_m: float) -> list[tuple[int, int]]:
    """Edges (parent index, child index) of a tree rooted at index 0 with out-degree ≤ ``fanout``.

    Each point, nearest to the root first, joins the parent with a free slot that minimises the link length
    plus ``hop_cost_m`` per hop the parent already is from the root.
    """
    order = sorted(range(1, len(points)), key=lambda i: (_dist(points[i], points[0]), i))
    placed, degree, depth, edges = [0], {0: 0}, {0: 0}, []
    for i in order:
        parent = min((j for j in placed if degree[j] < fanout),
                     key=lambda j: (_dist(points[i], points[j]) + hop_cost_m * depth[j], j))
        edges.append((parent, i))
        degree[parent] += 1
        degree[i], depth[i] = 0, depth[parent] + 1
        placed.append(i)
    return edges


def _dist(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    return math.dist(a, b)


def formation_mapping(spec: FormationSpec) -> dict[str, Any]:
    """The scenario mapping that differs from the base: name, vehicles, topology (``extends`` the base)."""
    e = offsets(spec)
    vehicles = [
        {"id": i + 1,
         "initial_position_m": [round(spec.start_scale * o[0], 6), round(spec.start_scale * o[1], 6), 0.0],
         "offset_m": [round(o[0], 6), round(o[1], 6), round(o[2], 6)]}
        for i, o in enumerate(e)
    ]
    edges = [[p + 1, c + 1] for p, c in tree_edges(e, spec.fanout, 2.0 * spec.spacing_m)]
    base = build(LeaderPath, load_mapping(spec.base).get("leader_path", {}))
    k = path_widening(base, max(math.hypot(o[0], o[1]) for o in e), spec.slot_speed_mps)
    widened = {} if k == 1.0 else {"leader_path": {"amplitude_m": round(base.amplitude_m * k, 6),
                                                   "rate_radps": round(base.rate_radps / k, 9)}}
    return {
        "extends": spec.base,
        "name": spec.name,
        "description": (f"generated: leader + {spec.vehicles - 1} followers on a {spec.shape}, "
                        f"{spec.spacing_m:g} m apart, tree topology of out-degree <= {spec.fanout}"),
        "vehicles": vehicles,
        "topology": {"edges": edges},
        **widened,
    }


def to_toml(mapping: dict[str, Any]) -> str:
    """TOML text of a :func:`formation_mapping` (strings, numbers, lists and the vehicle tables)."""
    lines = ["# Generated by orchestrator/scenarios/generate.py: only what differs from the scenario it extends."]
    for key in ("extends", "name", "description"):
        lines.append(f"{key} = {_toml_value(mapping[key])}")
    for v in mapping["vehicles"]:
        lines += ["", "[[vehicles]]"] + [f"{k} = {_toml_value(val)}" for k, val in v.items()]
    lines += ["", "[topology]", f"edges = {_toml_value(mapping['topology']['edges'])}"]
    if "leader_path" in mapping:
        lines += ["", "[leader_path]  # widened: the formation's outer slots keep their speed (slot_speed_mps)"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in mapping["leader_path"].items()]
    lines.append("")
    return "\n".join(lines)


def _toml_value(value: Any) -> str:
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, int):
        return str(value)
    return "[" + ", ".join(_toml_value(v) for v in value) + "]"


def parse_name(name: str) -> FormationSpec:
    """``gen:SHAPE:N[:key=value,...]`` → the spec (keys: the fields of :class:`FormationSpec`)."""
    parts = name.removeprefix(PREFIX).split(":")
    digits = len(parts) > 1 and parts[1].isascii() and parts[1].isdigit()  # int() fails on "²"
    check(name.startswith(PREFIX) and len(parts) in (2, 3) and digits, "scenario",
          f"{name!r} is not gen:SHAPE:N[:key=value,...] with SHAPE one of {', '.join(SHAPES)}")
    fields: dict[str, Any] = {"shape": parts[0], "vehicles": int(parts[1])}
    types = {"spacing_m": float, "spacing": float, "fanout": int, "start_scale": float,
             "v_half_angle_deg": float, "slot_speed_mps": float, "slot_speed": float, "base": str}
    for item in filter(None, (parts[2].split(",") if len(parts) == 3 else [])):
        key, sep, raw = item.partition("=")
        check(bool(sep) and key in types, "scenario", f"{item!r}: keys are {', '.join(types)}")
        try:
            fields[{"spacing": "spacing_m", "slot_speed": "slot_speed_mps"}.get(key, key)] = types[key](raw)
        except ValueError:
            raise ConfigError("scenario", f"{item!r}: {raw!r} is not a {types[key].__name__}") from None
    return FormationSpec(**fields)


def scenario_text(name: str) -> str:
    """The TOML text of the generated scenario ``gen:...`` (what ``--scenario gen:...`` loads)."""
    return to_toml(formation_mapping(parse_name(name)))


def generate(spec: FormationSpec, overrides: tuple[str, ...] = (), **fields: Any) -> Scenario:
    """The validated scenario of ``spec`` (``overrides`` and ``fields`` as for :func:`load_scenario`)."""
    name = f"{PREFIX}{spec.shape}:{spec.vehicles}:" + ",".join(
        f"{k}={getattr(spec, k)}" for k in ("spacing_m", "fanout", "start_scale", "v_half_angle_deg",
                                            "slot_speed_mps", "base"))
    return load_scenario(name, overrides, **fields)


def main(argv: list[str] | None = None) -> int:
    """``python -m orchestrator.scenarios.generate SHAPE N [--out FILE]``: print or write the generated scenario."""
    parser = argparse.ArgumentParser(prog="python -m orchestrator.scenarios.generate",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("shape", choices=SHAPES)
    parser.add_argument("vehicles", type=int, help="number of vehicles, the leader included")
    parser.add_argument("--spacing", type=float, default=1.0, help="slot spacing (m, default 1)")
    parser.add_argument("--fanout", type=int, default=3, help="largest out-degree (default 3)")
    parser.add_argument("--start-scale", type=float, default=2.0, help="start position / offset (default 2)")
    parser.add_argument("--slot-speed", type=float, default=2.0,
                        help="widen the leader's path until no slot flies faster (m/s, default 2; 0: as the base's)")
    parser.add_argument("--base", default="paper", help="scenario to extend (default paper)")
    parser.add_argument("--out", type=Path, help="write the TOML here (default: stdout)")
    ns = parser.parse_args(argv)
    try:
        spec = FormationSpec(ns.shape, ns.vehicles, ns.spacing, ns.fanout, ns.start_scale,
                             slot_speed_mps=ns.slot_speed, base=ns.base)
        text = to_toml(formation_mapping(spec))
        generate(spec)  # validate before writing
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if ns.out is None:
        sys.stdout.write(text)
    else:
        ns.out.write_text(text)
        print(ns.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
