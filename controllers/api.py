"""The controller interface: what one agent's controller is given and what it returns (docs/controllers.md).

No transport here: the agent node (``agents/node.py``) hands the controller its measured state and the
in-neighbour plans the network delivered, and turns what it returns into the wire's control and plan messages.
Units are SI; steps are integers k (t = k Δt); the state is ξ = [x ẋ y ẏ z ż φ φ̇ θ θ̇ ψ ψ̇] in ENU
(``plant/model.py``), the input the four motor thrusts F1..F4 (N).
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from agents.config import LeaderPath, NeighbourSpec
from agents.reference import Plan
from plant.model import Airframe

Neighbour = NeighbourSpec  # (id, offset_m): a neighbour and its formation offset e_j


class ControllerError(RuntimeError):
    """A controller raised, returned something unusable, or took too long (the agent process exits 3)."""


@dataclass(frozen=True)
class Context:
    """What a controller of agent i is built from: its slice of the scenario.

    Attributes:
        id: the vehicle id i (the leader has no in-neighbours).
        name: the controller preset's name in the scenario (``[controllers.NAME]``).
        dt_s: the sampling period Δt (s): ``step`` is called once per step, its thrusts are held over [k, k+1).
        airframe: the vehicle's physical parameters (mass, inertia, arm, thrust bounds, hover thrust).
        initial_state: ξ_i(0) (12).
        offset_m: e_i, the offset relative to the leader in the formation frame (m).
        in_neighbours: the agents whose broadcasts this one receives, with their offsets.
        out_neighbours: the agents that receive this one's broadcasts, with their offsets.
        safety_in: the safety graph (issue 20): the other agents whose plans this one hears beyond its
            in-neighbours (delivered through ``receive`` too).
        safety_out: the agents beyond the out-neighbours that hear this one's broadcasts.
        flown_by_autopilot: the plant's autopilot flies ``Output.prediction`` with its own attitude loop (the
            px4 plants, hil and sih): the thrusts are not applied, and without a prediction PX4 holds where it is.
            The measured state's attitude is then PX4's, not the result of the thrusts, and its angular rates are
            those of PX4's attitude loop, about eight times faster than the model's: the built-in MPC starts its
            OCP from the plan's rates there (``px4.ocp_rates``, docs/px4.md).
        sensing_radius_m: the other vehicles within this distance of the own measured position are sensed:
            their measured states are handed to :meth:`Controller.sense` before each ``step`` (0: none sensed).
        leader_path: the leader's predefined reference path, known to every agent (Section 5).
        silent_after_s: the scenario's ``neighbour_timeout_s``: an in-neighbour heard of no longer than this is
            silent (s).
        params: the preset's ``params`` table from the scenario, as TOML values (or the controller's
            ``Params`` dataclass built from it, see :class:`Controller`).
    """

    id: int
    name: str
    dt_s: float
    airframe: Airframe
    initial_state: tuple[float, ...]
    offset_m: tuple[float, float, float]
    in_neighbours: tuple[Neighbour, ...]
    out_neighbours: tuple[Neighbour, ...]
    leader_path: LeaderPath = field(default_factory=LeaderPath)
    silent_after_s: float = 2.0
    params: Mapping[str, Any] = field(default_factory=dict)
    safety_in: tuple[int, ...] = ()
    safety_out: tuple[int, ...] = ()
    flown_by_autopilot: bool = False
    sensing_radius_m: float = 0.0

    @property
    def is_leader(self) -> bool:
        """The leader tracks the predefined path; it has no in-neighbours."""
        return not self.in_neighbours


@dataclass(frozen=True)
class Broadcast:
    """A plan to broadcast to the out-neighbours at step k: states over future steps, as EDMPC's (5).

    Attributes:
        states: (n, 12) predicted states of steps k, k+1, …, k+n−1 (n ≥ 1).
        frames: (n, 3, 3) the formation frame at those steps (None: the identity).
        genuine: how many leading samples are prediction rather than padding (None: all n).
    """

    states: np.ndarray
    frames: np.ndarray | None = None
    genuine: int | None = None


@dataclass(frozen=True)
class Account:
    """The controller's account of a step: what the recorder's time series hold (every field has a default).

    Attributes:
        reason: why it solved (or re-planned) at this step (``initial``, ``deviation``, ``periodic``, … or a
            name of its own); None: it did not.
        solve_ms: wall time of the solve (ms); the node measures the whole ``step`` separately.
        iterations: solver iterations.
        solver_failed: the solve failed (counted: the run's ``solver_failures``).
        over_budget: the solve was stopped at its wall-clock budget, a realtime run's (counted: the run's
            ``budget_stops``; not a failure).
        fallback: the solve needed a fallback solver (counted: the run's ``solver_fallbacks``; a failure too if
            the fallback failed as well).
        consistency_slack: a constraint needed its slack. terminal_violation: a terminal set was violated.
        plan_age_max: the oldest in-neighbour plan used, in steps since it was made (−1: none).
        plan_age_mean: the mean age of those plans (−1: none).
        padding_fraction: the share of the reference taken from plans' padding.
        deviation: a trigger's deviation ‖ξ̄ − ξ*‖ (non-finite is recorded as −1).
        reference: ξ_i,r(k), what it tracks at this step (12); None: the measured state.
        mode: what its reference rests on (``path``, ``waiting``, ``tracking``, ``silent``, ``holding``), or
            ``braking`` (the last line of defence); None: the node's reading of the delivered plans
            (:func:`agents.reference.neighbour_mode`).
        separation_rows: separation rows in use at this solve (issue 20). separation_active: of them, binding.
        separation_slack_m: the largest separation slack used (m). margin_capped: a separation margin was
            capped (the guarantee is void there).
        conflict_m: the closest predicted approach of a conflict with a held plan (m), −1 if none.
    """

    reason: str | None = None
    solve_ms: float = 0.0
    iterations: int = 0
    solver_failed: bool = False
    over_budget: bool = False
    fallback: bool = False
    consistency_slack: bool = False
    terminal_violation: bool = False
    plan_age_max: int = -1
    plan_age_mean: float = -1.0
    padding_fraction: float = 0.0
    deviation: float = 0.0
    reference: np.ndarray | None = None
    mode: str | None = None
    separation_rows: int = 0
    separation_active: int = 0
    separation_slack_m: float = 0.0
    margin_capped: bool = False
    conflict_m: float = -1.0


@dataclass(frozen=True)
class Output:
    """What the controller does at step k.

    Attributes:
        thrust: the motor thrusts F1..F4 (N) applied over [k, k+1): shape (4,), finite (the plant clips them to
            the airframe's bounds).
        broadcast: a plan to send to the out-neighbours now, or None.
        prediction: (m, 12) its predicted states of steps k, k+1, … (what the PX4 plants take setpoints from);
            None: none (PX4 then holds the take-off point).
        account: its account of the step.
    """

    thrust: np.ndarray
    broadcast: Broadcast | None = None
    prediction: np.ndarray | None = None
    account: Account = field(default_factory=Account)


class Controller(abc.ABC):
    """One agent's controller. Subclass it, implement :meth:`step`, name it in a scenario.

    ``Params``: optionally a frozen dataclass of the preset's ``params`` table; the scenario is then checked
    against it when it is loaded (a bad value exits 2 naming ``controllers.NAME.params.FIELD``) and
    ``self.params`` is an instance of it (else ``ctx.params`` as given).
    """

    Params: ClassVar[type | None] = None

    def __init__(self, ctx: Context) -> None:
        """Keep the context; ``self.plans`` holds the newest plan delivered from each in-neighbour."""
        from common.config import build

        self.ctx = ctx
        self.params: Any = build(self.Params, dict(ctx.params), "params") if self.Params else ctx.params
        self.plans: dict[int, Plan] = {}
        self.sensed: dict[int, np.ndarray] = {}

    def sense(self, k: int, states: Mapping[int, np.ndarray]) -> None:
        """The measured states ξ̄_j(k) (12) of the other vehicles within ``ctx.sensing_radius_m`` at step k, by
        vehicle id (possibly none); called before ``step(k)`` when the radius is positive. The default keeps
        them in ``self.sensed``."""
        self.sensed = dict(states)

    def receive(self, plan: Plan) -> None:
        """A plan delivered from an in-neighbour or a safety-graph neighbour (``plan.sender``), newer than any it
        sent before (the node discards older ones); called before the ``step`` it is delivered for."""
        self.plans[plan.sender] = plan

    @abc.abstractmethod
    def step(self, k: int, state: np.ndarray) -> Output:
        """The control of step k from the measured state ξ̄_i(k) (12)."""
