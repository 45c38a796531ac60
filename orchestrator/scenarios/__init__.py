"""Scenarios: TOML files loaded into frozen dataclasses, overridden with ``--set``, resolved into slices.

A scenario declares the vehicles, the topology (directed edges), the controller presets, the delay profile
and every parameter of Section 5; ``extends = "NAME"`` inherits another scenario and states only what differs.
:func:`resolve` turns it into the typed slice each process receives: one :class:`AgentConfig` per vehicle, a
:class:`PlantConfig`, a :class:`NetworkConfig`, and the :class:`RunInfo` the metrics need.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal, TypeVar

from agents.config import (
    AgentConfig,
    BroadcastConfig,
    DefenceConfig,
    LeaderPath,
    MeasuredLevelConfig,
    NeighbourSpec,
    OcpConfig,
    Padding,
    ReferenceConfig,
    ReferenceSource,
    SensingConfig,
    SeparationConfig,
    TriggerConfig,
    TriggerKind,
)
from common.config import ConfigError, build, check, parse_toml, to_mapping
from controllers.loader import check_preset
from network.emulator import LinkSpec, NetworkConfig
from network.profiles import parse_profile
from orchestrator.results.record import RunInfo
from plant.config import Backend, Clock, DisturbanceConfig, PlantConfig, Px4Config, VehicleSpec
from plant.model import NX, load_airframe

# compare's default; a scenario may name more presets
CONTROLLERS = ("edmpc", "dmpc", "decoupled", "edmpc-measured", "consensus")


def scenario_names() -> list[str]:
    """The scenarios that come with the package (``orchestrator/scenarios/*.toml``), by name."""
    folder = resources.files("orchestrator") / "scenarios"
    return sorted(p.name.removesuffix(".toml") for p in folder.iterdir() if p.name.endswith(".toml"))


def scenario_help() -> str:
    """The ``--scenario`` help of every command: the choices, generated formations, a file, the default."""
    from orchestrator.scenarios.generate import SHAPES

    return (f"one of {', '.join(scenario_names())}; gen:SHAPE:N[:key=value,...] for a generated formation of N "
            f"vehicles (SHAPE {' or '.join(SHAPES)}, e.g. gen:v:40); or a path to a .toml file (default: paper)")


CONTROLLER_HELP = (f"a controller preset of the scenario: {', '.join(CONTROLLERS)}, or one its file adds under "
                   "[controllers.NAME]")
DELAY_PROFILE_HELP = ("replaces the scenario's network.profile: one delay law (none, constant:tau=T, "
                      "uniform:min=A,max=B, spikes:base=B,max=M,p=P, reorder:min=A,max=B) joined by + with any loss "
                      "laws (loss:p=P, burst:p_gb=P,p_bg=Q), one jitter law (jitter:ms=M, realtime only) and "
                      "partitions (partition:from=S,to=S[,links=1->2;1->3]); e.g. uniform:min=1,max=4+loss:p=0.1 "
                      "(docs/stress.md)")
T = TypeVar("T")


@dataclass(frozen=True)
class VehicleEntry:
    """A vehicle of the formation (Table 2).

    Attributes:
        id: vehicle id (the paper's numbering, 1 = leader).
        initial_position_m: start position, at rest and level (m, ENU).
        offset_m: e_i, the position relative to the leader in the formation frame (m).
    """

    id: int
    initial_position_m: tuple[float, float, float]
    offset_m: tuple[float, float, float]


@dataclass(frozen=True)
class Topology:
    """The communication graph of Figure 1.

    Attributes:
        edges: directed edges (src, dst): dst builds its reference (6) from src's broadcast.
    """

    edges: tuple[tuple[int, int], ...]


@dataclass(frozen=True)
class TriggerSection:
    """Trigger parameters; ``kind`` comes from the controller preset.

    Attributes:
        zeta: ζ. lipschitz: L_p (1/s). disturbance_bound: the ω̄ the controller is designed for.
        min_interval_steps: minimum steps between solves. max_interval_steps: H_max (steps).
    """

    zeta: float = 0.4
    lipschitz: float = 1.645
    disturbance_bound: float = 0.015
    min_interval_steps: int = 1
    max_interval_steps: int = 7


@dataclass(frozen=True)
class BroadcastSection:
    """Broadcast parameters.

    Attributes:
        padding: ``hold`` | ``velocity`` | ``path`` (docs/method.md, the broadcast (5)).
    """

    padding: Padding = "hold"


@dataclass(frozen=True)
class ReferenceSection:
    """Reference parameters; the source comes from the controller preset.

    Attributes:
        frame: ``broadcast`` | ``path`` | ``neighbour``. frame_min_speed_mps: frame hold speed (m/s).
    """

    frame: Literal["broadcast", "path", "neighbour"] = "broadcast"
    frame_min_speed_mps: float = 0.1


@dataclass(frozen=True)
class NetworkSection:
    """The emulated network.

    Attributes:
        profile: the default delay profile of every link (``--delay-profile`` replaces it).
        links: per-link overrides (asymmetric links: one entry per direction).
    """

    profile: str = "uniform:min=1,max=4"
    links: tuple[LinkSpec, ...] = ()


@dataclass(frozen=True)
class RealtimeSection:
    """Realtime clock settings.

    Attributes:
        factor: wall-clock speed-up (1 = real time).
        lockstep_pace: lockstep only: at most this many simulated seconds per wall second, so that a person can
            watch the live view (``up --live-rtf``); 0 = as fast as the agents solve. The result is the same.
        failsafe_after_steps: after this many steps in a row without its agent's control, the sim plant flies a
            vehicle level with no climb or sink until a control comes again (0: hold the last control).
    """

    factor: float = 1.0
    lockstep_pace: float = 0.0
    failsafe_after_steps: int = 5


@dataclass(frozen=True)
class DeploymentSection:
    """Where the processes sit on Zenoh's router mesh (``up``).

    Attributes:
        routers: how many Zenoh routers ``up`` starts (``up --routers N``); router r > 0 connects to router 0,
            as a router on a second host would. The network, the plant and the orchestrator sit behind router 0.
        placement: the agent ids behind each router, one list per router (``[[1, 2, 3], [4, 5]]``), every
            vehicle exactly once; empty: a balanced split, contiguous in id order.
    """

    routers: int = 1
    placement: tuple[tuple[int, ...], ...] = ()

    def __post_init__(self) -> None:
        check(self.routers >= 1, "routers", f"must be >= 1, got {self.routers}")
        check(not self.placement or len(self.placement) == self.routers, "placement",
              f"{len(self.placement)} lists for {self.routers} router(s): one list per router "
              f"(set deployment.routers or up --routers to {len(self.placement)})")


@dataclass(frozen=True)
class SafetySection:
    """The safety graph beside the formation graph, the separation constraints and the last line of defence
    (issue 20, docs/safety.md); used by the presets that switch them on (``edmpc-safe``).

    Attributes:
        graph: ``all``: every agent hears every other agent's plans (small formations); ``edges``: the directed
            pairs listed in ``edges``. A pair that is a formation edge already is not doubled.
        edges: safety links [src, dst] (``graph = "edges"``): dst hears src's plans, through the same emulated
            network and delay profile as the formation links (``network.links`` may name them).
        range_m: a safety link carries a plan only while its two agents are within this distance when it is
            sent, as their broadcasts place them (m; 0: always). The formation links are not ranged.
        separation: the separation constraints' parameters (``distance_m`` is the scenario's
            ``collision_distance_m``).
        defence: the last line of defence's parameters (``distance_m`` is ``collision_distance_m``).
        sensing: sensing the other vehicles nearby, which corrects their held plans.
    """

    graph: Literal["all", "edges"] = "all"
    edges: tuple[tuple[int, int], ...] = ()
    range_m: float = 0.0
    separation: SeparationConfig = field(default_factory=SeparationConfig)
    defence: DefenceConfig = field(default_factory=DefenceConfig)
    sensing: SensingConfig = field(default_factory=SensingConfig)

    def __post_init__(self) -> None:
        check(self.range_m >= 0, "range_m", f"must be >= 0, got {self.range_m}")


@dataclass(frozen=True)
class ControllerPreset:
    """A controller of the scenario: EDMPC, DMPC, the decoupled control and the presets beyond the paper are one
    MPC under different settings (``kind = "edmpc"``); any other ``kind`` is a controller of its own.

    Attributes:
        kind: ``edmpc`` (the MPC: the settings below apply), ``consensus`` (docs/controllers.md),
            ``package.module:Class`` or the name of an ``edmpc_sil.controllers`` entry point
            (:mod:`controllers.loader`).
        params: the table handed to a controller other than ``edmpc`` (its ``Params``, if it declares them).
        step_timeout_s: a step of the controller that takes longer stops the run (exit 3), naming the step (s).
        trigger: ``event`` (7)-(8) or ``periodic``. consistency: impose (10).
        reference: ``broadcast`` (6) or ``path`` (no communication). broadcast: send plans.
        padding: the broadcast's padding past t_k + T for this preset (None: the scenario's ``broadcast.padding``).
        measured_level: the trigger level calibrated to the disturbance seen (None: the paper's O of (7)).
        bridged_losses: how many lost broadcasts in a row the padding bridges: a plan covers
            [t_k, t_k + (1 + bridged_losses) H_max + τ̄] (0: up to the next broadcast's arrival, as (5)
            reads).
        disturbance_steps: the OCP's ``disturbance_steps`` for this preset (None: the scenario's ``ocp``).
        safety_graph: hear the plans of the safety graph's agents too (``safety.graph``), and send to them.
        separation: the separation constraints on every held plan of another agent (``safety.separation``).
        conflict_trigger: solve at once on a predicted conflict with a held plan (reason ``conflict``).
        braking: fly the braking manoeuvre while the solve leaves a conflict (mode ``braking``).
        sensing: sense the vehicles nearby and correct their held plans by where they are (``safety.sensing``).
        vertical_tilt: the separation rows' ``vertical_tilt`` for this preset (None: ``safety.separation``'s).
        own_deviation: the separation rows' ``own_deviation`` for this preset (None: ``safety.separation``'s):
            linearise them about the warm start moved by where the own vehicle is off it now.
    """

    kind: str = "edmpc"
    params: dict[str, Any] = field(default_factory=dict)
    step_timeout_s: float = 60.0
    trigger: TriggerKind = "event"
    consistency: bool = True
    reference: ReferenceSource = "broadcast"
    broadcast: bool = True
    padding: Padding | None = None
    measured_level: MeasuredLevelConfig | None = None
    bridged_losses: int = 0
    disturbance_steps: int | None = None
    safety_graph: bool = False
    separation: bool = False
    conflict_trigger: bool = False
    braking: bool = False
    sensing: bool = False
    vertical_tilt: float | None = None
    own_deviation: bool | None = None

    def __post_init__(self) -> None:
        check(self.vertical_tilt is None or self.vertical_tilt >= 0, "vertical_tilt",
              f"must be >= 0, got {self.vertical_tilt}")
        check(self.bridged_losses >= 0, "bridged_losses", f"must be >= 0, got {self.bridged_losses}")
        check(self.step_timeout_s > 0, "step_timeout_s", f"must be positive, got {self.step_timeout_s}")


@dataclass(frozen=True)
class Scenario:
    """A whole scenario file (see ``orchestrator/scenarios/paper.toml`` for every key with its meaning)."""

    name: str
    vehicles: tuple[VehicleEntry, ...]
    topology: Topology
    controllers: dict[str, ControllerPreset]
    description: str = ""
    duration_s: float = 60.0
    dt_s: float = 0.2
    seed: int = 0
    controller: str = "edmpc"
    clock: Clock = "lockstep"
    plant: Backend = "sim"
    airframe: str = "paper"
    rk4_substeps: int = 2
    keeping_from_s: float = 20.0
    separation_from_s: float = 5.0
    collision_distance_m: float = 0.4
    divergence_m: float = 5.0
    neighbour_timeout_s: float = 2.0
    recovery_band_m: float = 0.3
    rho: float = 2.449489742783178
    leader_path: LeaderPath = field(default_factory=LeaderPath)
    ocp: OcpConfig = field(default_factory=OcpConfig)
    trigger: TriggerSection = field(default_factory=TriggerSection)
    broadcast: BroadcastSection = field(default_factory=BroadcastSection)
    reference: ReferenceSection = field(default_factory=ReferenceSection)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    network: NetworkSection = field(default_factory=NetworkSection)
    realtime: RealtimeSection = field(default_factory=RealtimeSection)
    px4: Px4Config = field(default_factory=Px4Config)
    deployment: DeploymentSection = field(default_factory=DeploymentSection)
    safety: SafetySection = field(default_factory=SafetySection)

    def __post_init__(self) -> None:
        check(self.duration_s > 0, "duration_s", f"must be positive, got {self.duration_s}")
        check(self.dt_s > 0, "dt_s", f"must be positive, got {self.dt_s}")
        check(math.isfinite(self.duration_s / self.dt_s), "duration_s",  # the step count must be an integer
              f"{self.duration_s} s is too many steps of {self.dt_s} s")
        check(self.seed >= 0, "seed", f"must be >= 0, got {self.seed}")
        ids = [v.id for v in self.vehicles]
        check(len(ids) >= 1, "vehicles", "needs at least one vehicle")
        check(len(set(ids)) == len(ids), "vehicles", f"duplicate ids in {ids}")
        check(all(i >= 1 for i in ids), "vehicles", f"ids must be >= 1, got {ids}")
        check(self.controller in self.controllers, "controller",
              f"{self.controller!r} is not a controller of this scenario ({', '.join(self.controllers)})")
        preset = self.controllers[self.controller]  # the one that runs is imported, and its params checked, here
        check_preset(preset.kind, preset.params, f"controllers.{self.controller}")
        for n, (src, dst) in enumerate(self.topology.edges):
            check(src in ids and dst in ids, f"topology.edges.{n}", f"[{src}, {dst}] names an unknown vehicle")
            check(src != dst, f"topology.edges.{n}", f"[{src}, {dst}] is a self-loop")
        leaders = [i for i in ids if not any(dst == i for _, dst in self.topology.edges)]
        check(len(leaders) == 1, "topology.edges", f"exactly one vehicle must have no in-neighbour, got {leaders}")
        for n, g in enumerate(self.disturbance.gusts):
            check(g.vehicle in ids, f"disturbance.gusts.{n}.vehicle", f"{g.vehicle} is not a vehicle id")
        for n, (src, dst) in enumerate(self.safety.edges):
            check(src in ids and dst in ids, f"safety.edges.{n}", f"[{src}, {dst}] names an unknown vehicle")
            check(src != dst, f"safety.edges.{n}", f"[{src}, {dst}] is a self-loop")
        known = set(self.topology.edges) | set(safety_edges(self))  # the links a preset may run on
        for n, link in enumerate(self.network.links):
            check((link.src, link.dst) in known, f"network.links.{n}",
                  f"{link.src}->{link.dst} is not an edge of the topology or of the safety graph")
        profiles = [(self.network.profile, "network.profile"),
                    *((link.profile, f"network.links.{n}.profile") for n, link in enumerate(self.network.links))]
        edges = {tuple(e) for e in known}
        for text, name in profiles:
            for law in parse_profile(text, name).outages:
                unknown = sorted(law.named_links() - edges)
                check(not unknown, name, f"{law}: {unknown} is not an edge of the topology")
        check(self.keeping_from_s >= 0, "keeping_from_s", f"must be >= 0, got {self.keeping_from_s}")
        placed = [i for ids_ in self.deployment.placement for i in ids_]
        if placed:
            check(set(placed) <= set(ids), "deployment.placement",
                  f"{sorted(set(placed) - set(ids))} is not a vehicle id")
            check(len(set(placed)) == len(placed), "deployment.placement",
                  f"{sorted({i for i in placed if placed.count(i) > 1})} placed twice")
            check(set(placed) == set(ids), "deployment.placement",
                  f"{sorted(set(ids) - set(placed))} placed behind no router (every vehicle exactly once)")

    @property
    def steps(self) -> int:
        """Number of control steps K."""
        return int(round(self.duration_s / self.dt_s))

    @property
    def leader_id(self) -> int:
        """The vehicle with no in-neighbour."""
        return next(v.id for v in self.vehicles if not any(dst == v.id for _, dst in self.topology.edges))


def safety_edges(sc: Scenario) -> tuple[tuple[int, int], ...]:
    """The safety graph's links that are not formation edges (``safety.graph``), in (src, dst) order."""
    ids = sorted(v.id for v in sc.vehicles)
    pairs = [(i, j) for i in ids for j in ids if i != j] if sc.safety.graph == "all" else \
        sorted({(int(s), int(d)) for s, d in sc.safety.edges})
    formation = {tuple(e) for e in sc.topology.edges}
    return tuple(e for e in pairs if e not in formation)


def router_of(sc: Scenario) -> dict[int, int]:
    """The router each agent sits behind (``deployment``): its placement, else contiguous blocks in id order
    whose sizes differ by at most one (the first ones larger)."""
    dep = sc.deployment
    if dep.placement:
        return {i: r for r, ids in enumerate(dep.placement) for i in ids}
    ids = sorted(v.id for v in sc.vehicles)
    q, extra = divmod(len(ids), dep.routers)
    blocks = [r for r in range(dep.routers) for _ in range(q + (r < extra))]
    return dict(zip(ids, blocks, strict=True))


def _scenario_text(name_or_path: str) -> tuple[str, str]:
    if name_or_path.startswith("gen:"):  # a generated formation, e.g. gen:v:40 (orchestrator/scenarios/generate.py)
        from orchestrator.scenarios.generate import scenario_text

        return scenario_text(name_or_path), name_or_path
    path = Path(name_or_path)
    if path.suffix == ".toml":
        if not path.exists():
            raise ConfigError("scenario", f"no such file {name_or_path}")
        return path.read_text(), str(path)
    res = resources.files("orchestrator") / "scenarios" / f"{name_or_path}.toml"
    if not res.is_file():
        raise ConfigError("scenario", f"no scenario {name_or_path!r} (available: {', '.join(scenario_names())}, "
                                      "or a .toml path)")
    return res.read_text(), f"orchestrator/scenarios/{name_or_path}.toml"


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def load_mapping(name_or_path: str, _depth: int = 0) -> dict[str, Any]:
    """The raw scenario mapping with ``extends`` resolved."""
    text, where = _scenario_text(name_or_path)
    data = parse_toml(text, "scenario", where)
    parent = data.pop("extends", None)
    if parent is not None:
        check(isinstance(parent, str), "extends", f"must be a scenario name, got {parent!r}")
        check(_depth < 8, "extends", "too deep (a cycle?)")
        data = _merge(load_mapping(parent, _depth + 1), data)
    return data


_BARE_WORD = re.compile(r"[A-Za-z0-9_.:,=+-]+")


def parse_override(assignment: str) -> tuple[list[str], Any]:
    """``dotted.key=VALUE`` with a TOML literal value; a bare word (``none``, ``uniform:min=1,max=4``) is a string."""
    key, sep, raw = assignment.partition("=")
    check(bool(sep) and bool(key.strip()), "--set", f"{assignment!r} is not dotted.key=value")
    try:
        value = parse_toml(f"v = {raw.strip()}", "--set", assignment)["v"]
    except ConfigError:
        check(bool(_BARE_WORD.fullmatch(raw.strip())), "--set", f"{assignment!r}: the value is not a TOML literal")
        value = raw.strip()
    return key.strip().split("."), value


def apply_override(data: dict[str, Any], path: list[str], value: Any) -> None:
    """Set ``data[path] = value``; list elements are addressed by index (``gusts.0.accel_mps2``)."""
    node: Any = data
    dotted = ".".join(path)
    for n, part in enumerate(path):
        last = n == len(path) - 1
        if isinstance(node, list):
            listed = ".".join(path[:n])
            check(bool(node), dotted, f"{part!r} is not an index: the list {listed} is empty here (a scenario "
                                      f"that has one, e.g. --scenario paper-gust for disturbance.gusts, or set the "
                                      f"whole list: --set {listed}=[...])")
            check(part.isascii() and part.isdigit() and int(part) < len(node), dotted,  # int() fails on "²"
                  f"{part!r} is not an index of the list {listed} (0..{len(node) - 1})")
            if last:
                node[int(part)] = value
            else:
                node = node[int(part)]
        elif isinstance(node, dict):
            if last:
                node[part] = value
            else:
                node = node.setdefault(part, {})
        else:
            raise ConfigError(dotted, f"{'.'.join(path[:n])} is not a table or a list")


def load_scenario(name_or_path: str = "paper", overrides: tuple[str, ...] = (), delay_profile: str | None = None,
                  **fields: Any) -> Scenario:
    """Load, override and validate a scenario.

    Args:
        name_or_path: a scenario name (``orchestrator/scenarios/NAME.toml``) or a TOML file path.
        overrides: ``--set`` assignments.
        delay_profile: ``--delay-profile``: replaces ``network.profile``.
        **fields: top-level values set by dedicated options (``controller``, ``seed``, ``duration_s``, ...).
    """
    data = load_mapping(name_or_path)
    for key, value in fields.items():
        if value is not None:
            data[key] = value
    if delay_profile is not None:
        data.setdefault("network", {})["profile"] = delay_profile
    for assignment in overrides:
        apply_override(data, *parse_override(assignment))
    return build(Scenario, data)


def scenario_mapping(scenario: Scenario) -> dict[str, Any]:
    """The fully resolved scenario as a plain mapping (for the manifest and ``up --from``)."""
    return to_mapping(scenario)


@dataclass(frozen=True)
class Resolved:
    """A scenario resolved for one controller: the slice of every process.

    Attributes:
        scenario: the scenario.
        agents: one agent slice per vehicle, in id order.
        plant: the plant slice.
        network: the network slice.
        info: what the recorder and the metrics need.
    """

    scenario: Scenario
    agents: tuple[AgentConfig, ...]
    plant: PlantConfig
    network: NetworkConfig
    info: RunInfo


def _within(section: str, make: Callable[[], T]) -> T:
    """Build a slice, naming the scenario section in any error (``trigger.zeta``, not ``zeta``)."""
    try:
        return make()
    except ConfigError as exc:
        raise ConfigError(f"{section}.{exc.field}", str(exc).split(": ", 1)[-1]) from None


def resolve(sc: Scenario) -> Resolved:
    """Resolve a scenario into the processes' slices for its ``controller``."""
    preset = sc.controllers[sc.controller]
    airframe = load_airframe(sc.airframe)
    overrides = {(o.src, o.dst): o.profile for o in sc.network.links}
    safety = safety_edges(sc) if preset.safety_graph else ()  # issue 20: beside the formation graph
    ranged = set(safety)  # a set: the safety graph of N agents has N(N-1) links, less the formation's
    links = tuple(LinkSpec(src, dst, overrides.get((src, dst), sc.network.profile),
                           sc.safety.range_m if (src, dst) in ranged else 0.0)  # formation links: never ranged
                  for src, dst in (*sc.topology.edges, *safety))
    # each distinct profile parsed once: a safety graph of N agents has N(N-1) links, most on one profile
    tau_max = max((parse_profile(profile).bounds()[1] for profile in {link.profile for link in links}), default=1)
    trigger = _within("trigger", lambda: TriggerConfig(kind=preset.trigger, measured=preset.measured_level,
                                                       **to_mapping(sc.trigger)))
    broadcast = BroadcastConfig(enabled=preset.broadcast, padding=preset.padding or sc.broadcast.padding,
                                pad_steps=(1 + preset.bridged_losses) * trigger.max_interval_steps + tau_max)
    reference = ReferenceConfig(source=preset.reference, **to_mapping(sc.reference))
    ocp = sc.ocp if preset.disturbance_steps is None else _within(
        "ocp", lambda: dataclasses.replace(sc.ocp, disturbance_steps=preset.disturbance_steps))
    # a realtime solve stops at its budget, by default the plant's wall-clock step; lockstep solves have none
    budget = (sc.ocp.solver.budget_s or sc.dt_s / sc.realtime.factor) if sc.clock == "realtime" else None
    ocp = dataclasses.replace(ocp, solver=dataclasses.replace(ocp.solver, budget_s=budget))
    if preset.separation:
        separation = dataclasses.replace(sc.safety.separation, distance_m=sc.collision_distance_m)
        if preset.vertical_tilt is not None:
            separation = dataclasses.replace(separation, vertical_tilt=preset.vertical_tilt)
        if preset.own_deviation is not None:
            separation = dataclasses.replace(separation, own_deviation=preset.own_deviation)
        ocp = _within("safety", lambda: dataclasses.replace(ocp, separation=separation))
    defence = dataclasses.replace(sc.safety.defence, distance_m=sc.collision_distance_m,
                                  conflict_trigger=preset.conflict_trigger, braking=preset.braking) \
        if preset.conflict_trigger or preset.braking else None
    offsets = {v.id: v.offset_m for v in sc.vehicles}
    agents = []
    for v in sorted(sc.vehicles, key=lambda v: v.id):
        x, y, z = v.initial_position_m  # at rest and level
        initial = (x, 0.0, y, 0.0, z) + (0.0,) * (NX - 5)
        agents.append(AgentConfig(  # its field names are the scenario's (trigger.max_interval_steps, ...)
                id=v.id,
                controller=sc.controller,
                dt_s=sc.dt_s,
                rk4_substeps=sc.rk4_substeps,
                airframe=airframe,
                initial_state=initial,
                offset_m=v.offset_m,
                in_neighbours=tuple(NeighbourSpec(src, offsets[src]) for src, dst in sc.topology.edges if dst == v.id),
                out_neighbours=tuple(NeighbourSpec(dst, offsets[dst]) for src, dst in sc.topology.edges if src == v.id),
                leader_path=sc.leader_path,
                ocp=ocp,
                trigger=trigger,
                consistency=preset.consistency,
                broadcast=broadcast,
                reference=reference,
                silent_after_s=sc.neighbour_timeout_s,
                kind=preset.kind,
                params=preset.params,
                step_timeout_s=preset.step_timeout_s,
                safety_in=tuple(src for src, dst in safety if dst == v.id),
                safety_out=tuple(dst for src, dst in safety if src == v.id),
                neighbour_consistency_m=sc.ocp.consistency_bound_m if preset.consistency else None,
                defence=defence,
                sensing=sc.safety.sensing if preset.sensing else None,
                flown_by_autopilot=sc.plant == "px4",  # PX4 flies the plan; the MPC's thrusts are not applied
                initial_rates=sc.px4.ocp_rates if sc.plant == "px4" else "measured",
            ))
    plant = PlantConfig(
        backend=sc.plant,
        clock=sc.clock,
        dt_s=sc.dt_s,
        steps=sc.steps,
        rk4_substeps=sc.rk4_substeps,
        airframe=airframe,
        vehicles=tuple(VehicleSpec(a.id, a.initial_state) for a in agents),
        disturbance=sc.disturbance,
        seed=sc.seed,
        realtime_factor=sc.realtime.factor,
        lockstep_pace=sc.realtime.lockstep_pace,
        failsafe_after_steps=sc.realtime.failsafe_after_steps,
        px4=sc.px4,
    )
    network = NetworkConfig(clock=sc.clock, dt_s=sc.dt_s, steps=sc.steps, seed=sc.seed, links=links,
                            realtime_factor=sc.realtime.factor)
    info = RunInfo(
        controller=sc.controller,
        dt_s=sc.dt_s,
        steps=sc.steps,
        vehicle_ids=tuple(a.id for a in agents),
        leader_id=sc.leader_id,
        offsets_m=offsets,
        leader_path=sc.leader_path,
        frame_min_speed_mps=sc.reference.frame_min_speed_mps,
        links=tuple(sc.topology.edges) + safety,
        keeping_from_s=sc.keeping_from_s,
        separation_from_s=sc.separation_from_s,
        collision_distance_m=sc.collision_distance_m,
        divergence_m=sc.divergence_m,
        neighbour_timeout_s=sc.neighbour_timeout_s,
        recovery_band_m=sc.recovery_band_m,
        thrust_max_n=airframe.thrust_max_n,
        thrust_min_n=airframe.thrust_min_n,
        clock=sc.clock,
    )
    return Resolved(sc, tuple(agents), plant, network, info)
