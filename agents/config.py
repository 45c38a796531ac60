"""The agent's resolved slice of the scenario: frozen, documented, validated at construction."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

from common.config import check
from plant.model import NX, Airframe

TriggerKind = Literal["event", "periodic"]
Padding = Literal["hold", "velocity", "path"]
FrameSource = Literal["broadcast", "path", "neighbour"]
ReferenceSource = Literal["broadcast", "path"]
ConsistencyWindow = Literal["overlap", "full"]


@dataclass(frozen=True)
class LeaderPath:
    """The leader's predefined reference path of Section 5.

    x = A (sin ωt − sin³ ωt), y = A (cos ωt − cos³ ωt), z = z0 + Az sin ωt, ψ = 0.

    Attributes:
        amplitude_m: A (m).
        rate_radps: ω (rad/s).
        altitude_m: z0 (m).
        altitude_amplitude_m: Az (m).
    """

    amplitude_m: float = 10.0
    rate_radps: float = 0.1
    altitude_m: float = 5.0
    altitude_amplitude_m: float = 1.0


@dataclass(frozen=True)
class SeparationConfig:
    """Separation constraints on the other agents' held plans in K_i(t_k) (issue 20, docs/safety.md).

    For each other agent j whose plan is held (in-neighbour or safety-graph neighbour), at the stages
    s = 1 … ``steps`` the predicted position must keep clear of j's plan: n_js·(p(s) − q_j(s)) ≥ r_j(s) − σ_s,
    the half-plane through q_j(s) + r_j(s) n_js, n_js the unit vector from q_j(s) to the own warm start (the
    linearisation of ‖p − q_j‖ ≥ r_j, which the half-plane implies), σ_s ≥ 0 penalised exactly (L1).
    r_j(s) = ``distance_m`` + min(``max_margin_m``, ``margin_m`` + min(Δ_j, ``age_growth_mps`` (a_j + s) Δt))
    + min(``max_tracking_m``, max(0, e_i + e_j − ``margin_m``)), a_j the age of j's plan (steps), Δ_j the
    consistency bound (10) of j (∞ if j imposes none), e_i and e_j the tracking errors measured over the last
    ``tracking_window_steps`` (:class:`agents.separation.TrackingErrors`: how far the own vehicle, and j, flew
    from the plans they kept to).

    Attributes:
        distance_m: the separation kept, the scenario's ``collision_distance_m`` (m).
        margin_m: allowance for the own and j's tracking error and the motion between samples (m).
        age_growth_mps: how fast j's realised path may drift off the plan held, per second of age and
            look-ahead (m/s).
        max_margin_m: the margin's cap: the formation's closest offsets leave no more (m); a margin that needs
            more is capped and counted (``margin_capped``), and the guarantee is void there.
        tracking_window_steps: the tracking errors e_i, e_j are the largest measured over this many steps (0:
            none measured, no tracking term). ``margin_m`` covers them up to its size (in the sim plant they stay
            below 3 cm); on PX4 a vehicle flies 0.16–0.26 m from its plan (docs/safety.md).
        max_tracking_m: the tracking term's cap (m): past the formation's offsets it is slack the formation pays
            for; a larger error is capped and counted as ``margin_capped``.
        steps: the stages constrained, 1 … steps (≤ N − 1).
        slots: at most this many other agents constrained per solve, the nearest first.
        radius_m: only agents whose held plan comes within this of the own warm start are constrained (m).
        penalty: exact-penalty weight on each stage's slack σ_s (per m).
        vertical_tilt: where the warm start comes closer than ``distance_m`` to q_j(s), the row's normal n_js
            is tilted by this × ẑ (up for the higher id of the pair, down for the lower; 0: never), so that an
            escape uses collective thrust, which acts at once, and not only a tilt of the attitude, which takes
            time (:func:`agents.separation.parameters`).
        own_deviation: linearise about the own warm start moved by where the own vehicle is off it now (its
            measured state minus the warm start's at k, :func:`agents.separation.deviated`), not about the warm
            start alone: a vehicle pushed off its plan sees its own conflict at the first sample.
        own_deviation_steps: the measured velocity deviation is carried on for this many steps, as
            ``SensingConfig.extrapolate_steps`` carries a sensed one.
        consistency_yields: a solve that fails with these rows and the consistency constraint (10) together is
            solved again without (10), counted as a fallback: where the rows ask the plan to leave the previous
            broadcast by more than Δ, the NLP with (10)'s one shared slack σ did not converge, for the SQP or
            IPOPT, and the agent flew its shifted plan into the conflict (docs/px4.md). False: the shifted plan.
    """

    distance_m: float = 0.4
    margin_m: float = 0.04
    age_growth_mps: float = 0.01
    max_margin_m: float = 0.08
    tracking_window_steps: int = 0
    max_tracking_m: float = 0.15
    steps: int = 10
    slots: int = 4
    radius_m: float = 3.0
    penalty: float = 1000.0
    vertical_tilt: float = 0.0
    own_deviation: bool = False
    own_deviation_steps: int = 2
    consistency_yields: bool = True

    def __post_init__(self) -> None:
        check(self.distance_m > 0, "distance_m", f"must be positive, got {self.distance_m}")
        for name in ("margin_m", "age_growth_mps", "max_margin_m", "max_tracking_m", "penalty",
                     "tracking_window_steps", "vertical_tilt", "own_deviation_steps"):
            check(getattr(self, name) >= 0, name, f"must be >= 0, got {getattr(self, name)}")
        check(self.max_margin_m >= self.margin_m, "max_margin_m",
              f"must be >= margin_m = {self.margin_m}, got {self.max_margin_m}")
        check(self.steps >= 1, "steps", f"must be >= 1, got {self.steps}")
        check(self.slots >= 1, "slots", f"must be >= 1, got {self.slots}")
        check(self.radius_m > self.distance_m, "radius_m", f"must exceed distance_m = {self.distance_m}, "
              f"got {self.radius_m}")


@dataclass(frozen=True)
class SensingConfig:
    """Sensing the other vehicles (issue 20, beyond the paper, docs/safety.md): the measured states of the
    vehicles within ``radius_m``, at the same step as the own (the plant's clock message carries them; a
    motion-capture system or onboard relative localisation in a real flight), correct their held plans before
    the separation rows and the conflict test use them. A held plan of j is shifted on the steps ahead by where
    j is off it now: Δp + Δv min(s, ``extrapolate_steps``) Δt at step k + s, Δp and Δv the sensed position and
    velocity minus the plan's at k. The plan says where j means to go; the sensing says where j is. A gust on j
    is then seen at once, not one delay later with j's next plan.

    Attributes:
        radius_m: the vehicles within this distance of the own measured position are sensed (m).
        extrapolate_steps: the steps over which the sensed velocity deviation is carried on (steps): j's own
            controller corrects its motion after it re-plans, so the deviation does not grow without end.
    """

    radius_m: float = 2.0
    extrapolate_steps: int = 2

    def __post_init__(self) -> None:
        check(self.radius_m > 0, "radius_m", f"must be positive, got {self.radius_m}")
        check(self.extrapolate_steps >= 0, "extrapolate_steps", f"must be >= 0, got {self.extrapolate_steps}")


@dataclass(frozen=True)
class DefenceConfig:
    """The last line of defence (issue 20): a conflict between the own plan and a held plan triggers a solve at
    once (reason ``conflict``) and, if the solve leaves it, a braking manoeuvre (mode ``braking``), no optimiser.

    Attributes:
        distance_m: a predicted distance below this is a conflict (m): the scenario's ``collision_distance_m``.
        lookahead_steps: the steps ahead on which the plans are compared (steps).
        conflict_trigger: solve at once on a conflict (reason ``conflict``).
        braking: fly the braking manoeuvre while a conflict remains after the solve.
        brake_gain: the braking law's gain on the closing speed towards the conflicting agent (1/s)
            (:func:`agents.separation.braking_acceleration`); the sum is clipped to ``max_accel_mps2``.
        away_accel_mps2: acceleration away from the conflicting agent (m/s²).
        max_accel_mps2: the braking law's largest acceleration (m/s²).
        defer_to_separation: with the separation rows in the OCP, brake only after a failed solve: a
            successful one already traded the conflict against its exact penalty with the model's full authority
            (the braking law's attitude loop has less: under paper-gust's gust braking flown after every
            solve cut the closest approach from 0.22 to 0.09 m, docs/safety.md).
    """

    distance_m: float = 0.4
    lookahead_steps: int = 10
    conflict_trigger: bool = True
    braking: bool = True
    brake_gain: float = 2.0
    away_accel_mps2: float = 2.0
    max_accel_mps2: float = 4.0
    defer_to_separation: bool = True

    def __post_init__(self) -> None:
        check(self.distance_m > 0, "distance_m", f"must be positive, got {self.distance_m}")
        check(self.lookahead_steps >= 1, "lookahead_steps", f"must be >= 1, got {self.lookahead_steps}")
        for name in ("brake_gain", "away_accel_mps2", "max_accel_mps2"):
            check(getattr(self, name) >= 0, name, f"must be >= 0, got {getattr(self, name)}")


SolverName = Literal["ipopt", "fatrop", "sqp-native", "sqp-hpipm", "sqp-osqp", "sqp-qrqp"]
HpipmChoice = Literal["auto", "wheel"]  # agents.hpipm.select


@dataclass(frozen=True)
class SolverConfig:
    """NLP solver behind the OCP (one OCP definition, laid out stage-wise, for all of them).

    The scenarios run ``sqp-native`` (``orchestrator/scenarios/paper.toml``), chosen on ``python -m orchestrator
    bench``: the iteration of ``sqp-hpipm`` in compiled C, about 1.4x faster than it on
    the same instances, the same closed-loop formation metrics (to 1e-6 m). The dataclass default stays the
    IPOPT reference.

    Attributes:
        name: ``ipopt`` (interior point, MUMPS, through ``nlpsol``: the reference); ``fatrop`` (the
            structure-exploiting interior point of the same NLP); ``sqp-hpipm``, ``sqp-osqp``, ``sqp-qrqp``
            (``sqpmethod`` with a Gauss–Newton Hessian — the cost's and the convex inequality rows', without the
            dynamics' curvature — and that QP solver; hpipm exploits the stage structure); ``sqp-native``
            (:mod:`agents.sqp`: the same SQP as ``sqp-hpipm``, compiled to C around hpipm's own interface, always
            compiled whatever ``jit`` says; without a working compiler it runs as ``sqp-hpipm``, with a warning).
        rti: real-time iteration: one SQP step per solve from the warm start, no line search (``sqp-*`` only);
            the solve counts as successful when its QP was solved.
        max_iter: iteration limit per solve.
        tol: convergence tolerance (IPOPT/fatrop ``tol``; SQP: primal infeasibility).
        tol_du: SQP only: dual infeasibility (norm of the Lagrangian gradient) at convergence.
        warm_start: start from the shifted previous solution (primal and dual).
        jit: ``sqp-*`` only: compile the NLP's Jacobian to C with gcc once and keep it in the cache
            (``$EDMPC_CACHE`` or ``~/.cache/edmpc-sil``, keyed by a hash of the NLP and the casadi version);
            without a working compiler the uncompiled one is used.
        fallback: ``ipopt``: a failed solve of another solver is retried by IPOPT from the same start
            (``status`` then reads ``<status> -> ipopt: <IPOPT's status>``); ``none``: reported as failed.
        line_search: ``sqp-*`` only: ``sqpmethod``'s backtracking line search on its merit function; off, every
            SQP step is taken whole (from the shifted warm start the Gauss–Newton step needs no shortening, and
            each backtracking trial costs an evaluation of the NLP). A diverging solve still falls back.
        line_search_trials: ``sqp-*`` only: backtracking trials per SQP iteration (``sqpmethod``'s
            ``max_iter_ls``; past them the last trial's step is taken). casadi's default of 3 shortens a step
            at most to 0.51 of itself, too little far from the reference: the cold starts of large generated
            formations then wander without converging (docs/speed.md). A warm solve's full step is accepted at
            the first trial, so the limit costs nothing there.
        budget_s: the wall-clock budget of one solve in a realtime run (s); None: the plant's wall-clock step,
            Δt / ``realtime.factor``. A solve still running at its budget stops at its next iteration (an
            iteration is not interrupted) and the agent runs its shifted previous plan (11), counted as
            ``budget_stops``; the IPOPT fallback runs only within what is left of the budget. A cold solve
            (the agent's first plan: there is no plan to shift) runs to its end, the plant counting the late
            steps as deadline misses. Lockstep runs solve without one: their time is simulated, and their results
            must not depend on the machine.
        hpipm: ``sqp-native`` only: which hpipm and BLASFEO its library links (:mod:`agents.hpipm`): ``auto``
            their Haswell build where ``python -m orchestrator hpipm --install`` has installed it and the CPU has
            AVX2 and FMA (its QPs about twice as fast), else casadi's wheel's; ``wheel`` always casadi's. Both
            give the same iterations; the figures agree to about 1e-6 m (float rounding), so the golden files
            are made with ``wheel``.
        qp_warm_start: ``sqp-native`` only: a QP of a solve about to converge (after a full step, the gaps below
            :data:`agents.sqp.QP_WARM_START_BELOW`) starts hpipm's interior point from the previous QP's
            multipliers and slacks; one that does not converge so is solved again cold. The same SQP iterations,
            about 30 % fewer IPM iterations (docs/speed.md).
    """

    name: SolverName = "ipopt"
    rti: bool = False
    max_iter: int = 200
    tol: float = 1e-6
    tol_du: float = 1e-2
    warm_start: bool = True
    jit: bool = True
    fallback: Literal["ipopt", "none"] = "ipopt"
    line_search: bool = True
    line_search_trials: int = 3
    budget_s: float | None = None
    hpipm: HpipmChoice = "auto"
    qp_warm_start: bool = True

    def __post_init__(self) -> None:
        check(self.max_iter >= 1, "max_iter", f"must be >= 1, got {self.max_iter}")
        check(self.line_search_trials >= 1, "line_search_trials",
              f"must be >= 1, got {self.line_search_trials}")
        check(self.budget_s is None or self.budget_s > 0, "budget_s", f"must be positive, got {self.budget_s}")
        check(self.tol > 0, "tol", f"must be positive, got {self.tol}")
        check(self.tol_du > 0, "tol_du", f"must be positive, got {self.tol_du}")
        check(not self.rti or self.name.startswith("sqp-"), "rti",
              f"real-time iteration needs an sqp-* solver, got {self.name!r}")


@dataclass(frozen=True)
class OcpConfig:
    """The local optimal control problem K_i(t_k), (9)-(10).

    Attributes:
        horizon_steps: N, prediction steps of dt (T = N dt).
        q_diag: diagonal of Q, stage weight on the tracking error ξ − ξ_r (12 entries).
        p_diag: diagonal of P, stage weight on the thrust deviation F − m g / 4 (4 entries, 1/N²).
        terminal_weight: ``riccati`` (discrete Riccati solution of the hover linearisation) or ``q``.
        terminal_set_eps: ε of Ω_ε and of the decaying bound ‖e(s)‖ ≤ εT/(s − t_k) (norm of the 12-state error).
        terminal_set_penalty: exact-penalty weight on the violation of Ω_ε (per unit of squared norm).
        decay_bound_penalty: exact-penalty weight on violations of the decaying bound.
        consistency_bound_m: Δ_i of (10), bound on the distance between the new and the previous broadcast plan (m).
        consistency_window: ``overlap`` (only where the previous broadcast is a genuine prediction) or ``full``.
        consistency_penalty: exact-penalty weight of the slack that relaxes (10) when it is infeasible.
        slack_tolerance: a slack above this counts as used.
        disturbance_steps: beyond the paper: the first this many steps of the nominal model carry the one-step
            prediction error last seen (0: the paper's model; the NLP is then unchanged).
        separation: beyond the paper: separation constraints on the other agents' held plans (None: none; the
            NLP is then unchanged).
        solver: the NLP solver.
    """

    horizon_steps: int = 25
    q_diag: tuple[float, ...] = (100.0, 1.0, 100.0, 1.0, 100.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    p_diag: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    terminal_weight: Literal["riccati", "q"] = "riccati"
    terminal_set_eps: float = 1.0
    terminal_set_penalty: float = 100.0
    decay_bound_penalty: float = 100.0
    consistency_bound_m: float = 3.58
    consistency_window: ConsistencyWindow = "overlap"
    consistency_penalty: float = 1.0e4
    slack_tolerance: float = 1.0e-4
    disturbance_steps: int = 0
    separation: SeparationConfig | None = None
    solver: SolverConfig = field(default_factory=SolverConfig)

    def __post_init__(self) -> None:
        check(self.horizon_steps >= 2, "horizon_steps", f"must be >= 2, got {self.horizon_steps}")
        check(len(self.q_diag) == NX, "q_diag", f"needs {NX} entries, got {len(self.q_diag)}")
        check(all(q >= 0 for q in self.q_diag), "q_diag", "entries must be >= 0")
        check(len(self.p_diag) == 4, "p_diag", f"needs 4 entries, got {len(self.p_diag)}")
        check(all(p > 0 for p in self.p_diag), "p_diag", "entries must be > 0")
        check(0 <= self.disturbance_steps <= self.horizon_steps, "disturbance_steps",
              f"must lie in [0, horizon_steps = {self.horizon_steps}], got {self.disturbance_steps}")
        check(self.terminal_set_eps > 0, "terminal_set_eps", f"must be positive, got {self.terminal_set_eps}")
        check(self.consistency_bound_m > 0, "consistency_bound_m", f"must be positive, got {self.consistency_bound_m}")
        for name in ("terminal_set_penalty", "decay_bound_penalty", "consistency_penalty"):
            check(getattr(self, name) >= 0, name, f"must be >= 0, got {getattr(self, name)}")
        check(self.separation is None or self.separation.steps < self.horizon_steps, "separation.steps",
              f"must be < horizon_steps = {self.horizon_steps}, got {self.separation and self.separation.steps}")


@dataclass(frozen=True)
class MeasuredLevelConfig:
    """A trigger level calibrated to the disturbance actually seen, in place of the paper's O of (7).

    The one-step prediction error δ(k) = ‖ξ̄(k) − f(ξ̄(k−1), F(k−1))‖ (the measured state against the nominal
    model's step from the previous measured state and the thrust applied) is what ω did over one step; its
    median over a window is the calm level, which a gust of a few steps does not move. The level is
    O_i(k) = gain × that median: (7) fires when the deviation from the stored plan leaves what calm flight
    accumulates over H_max steps.

    Attributes:
        gain: O_i(k) / median δ (dimensionless).
        window_steps: how many of the latest δ(k) the median is taken over (steps).
        neighbour_gain: also solve (reason ``neighbour``) when a newer in-neighbour plan moves the reference
            (6) of the stored plan by more than this × median δ in position (m): the follower reacts to what
            its neighbour met, not only to what it met itself (None: no such trigger).
        disturbance_gain: a one-step error above this × median δ is a disturbance, not calm-flight noise: with
            ``ocp.disturbance_steps`` the OCP's model carries it (below, the model carries none).
    """

    gain: float = 40.0
    window_steps: int = 50
    neighbour_gain: float | None = None
    disturbance_gain: float = 5.0

    def __post_init__(self) -> None:
        check(self.gain > 0, "gain", f"must be positive, got {self.gain}")
        check(self.neighbour_gain is None or self.neighbour_gain > 0, "neighbour_gain",
              f"must be positive, got {self.neighbour_gain}")
        check(self.disturbance_gain > 0, "disturbance_gain", f"must be positive, got {self.disturbance_gain}")
        check(self.window_steps >= 1, "window_steps", f"must be >= 1, got {self.window_steps}")


@dataclass(frozen=True)
class TriggerConfig:
    """The event trigger (7)-(8).

    Attributes:
        kind: ``event`` (7)-(8), or ``periodic`` (solve every step: the DMPC baseline).
        zeta: ζ ∈ (0, 1), the adjustment parameter of the trigger level.
        lipschitz: L_p of Assumption 3 (1/s); the paper gives none; derived from Δ_i = O L_p^(T−ζT)
            (docs/method.md, the event trigger).
        disturbance_bound: ω̄, the bound of ‖ω‖ assumed by the trigger.
        min_interval_steps: the paper's "minimum interval time" between two solves (steps).
        max_interval_steps: H_max, the longest open-loop run on a stored plan (steps); at most N.
        measured: the level calibrated to the disturbance seen (None: the paper's O of (7)).
    """

    kind: TriggerKind = "event"
    zeta: float = 0.4
    lipschitz: float = 1.645
    disturbance_bound: float = 0.015
    min_interval_steps: int = 1
    max_interval_steps: int = 7
    measured: MeasuredLevelConfig | None = None

    def __post_init__(self) -> None:
        check(0 < self.zeta < 1, "zeta", f"must lie in (0, 1), got {self.zeta}")
        check(self.lipschitz >= 0, "lipschitz", f"must be >= 0, got {self.lipschitz}")
        check(self.disturbance_bound >= 0, "disturbance_bound", f"must be >= 0, got {self.disturbance_bound}")
        check(self.min_interval_steps >= 1, "min_interval_steps", f"must be >= 1, got {self.min_interval_steps}")
        check(
            self.max_interval_steps >= self.min_interval_steps,
            "max_interval_steps",
            f"must be >= min_interval_steps = {self.min_interval_steps}, got {self.max_interval_steps}",
        )

    def threshold(self, horizon_s: float) -> float:
        """Trigger level O = ω̄ ζ T e^(L_p ζ T) of (7)."""
        zt = self.zeta * horizon_s
        return self.disturbance_bound * zt * math.exp(self.lipschitz * zt)


@dataclass(frozen=True)
class BroadcastConfig:
    """The broadcast (5).

    Attributes:
        enabled: whether the agent broadcasts its plan at all (the decoupled control does not).
        padding: how the plan is extended past t_k + T: ``hold`` the terminal state (5), ``velocity``
            (extrapolate with the terminal velocity), ``path`` (follow the formation reference path's shape).
        pad_steps: samples appended past the genuine prediction, so the plan covers [t_k, t_(k+1) + τ̄];
            the orchestrator sets it to H_max + τ̄.
    """

    enabled: bool = True
    padding: Padding = "hold"
    pad_steps: int = 11

    def __post_init__(self) -> None:
        check(self.pad_steps >= 0, "pad_steps", f"must be >= 0, got {self.pad_steps}")


@dataclass(frozen=True)
class ReferenceConfig:
    """The reference construction (6).

    Attributes:
        source: ``broadcast`` (from the in-neighbours' plans, the paper) or ``path`` (the leader's predefined
            path plus the offset: the decoupled control).
        frame: formation frame that rotates the offsets: ``broadcast`` (computed by the leader, relayed),
            ``path`` (of the leader's predefined path), ``neighbour`` (from the neighbour plan's velocity).
        frame_min_speed_mps: below this horizontal speed the frame is held, not recomputed (m/s).
    """

    source: ReferenceSource = "broadcast"
    frame: FrameSource = "broadcast"
    frame_min_speed_mps: float = 0.1


@dataclass(frozen=True)
class NeighbourSpec:
    """An in-neighbour j of this agent.

    Attributes:
        id: vehicle id of j.
        offset_m: e_j, j's formation offset relative to the leader in the formation frame (m).
    """

    id: int
    offset_m: tuple[float, float, float]


@dataclass(frozen=True)
class AgentConfig:
    """Everything agent i needs: its slice of the resolved scenario.

    Attributes:
        id: vehicle id (1 = leader).
        controller: the controller preset's name (``edmpc``, ``dmpc``, ``decoupled``, ``consensus``, …).
        dt_s: sampling period Δt (s).
        rk4_substeps: RK4 sub-steps of the nominal model per Δt (the plant uses the same).
        airframe: the vehicle's airframe.
        initial_state: ξ_i(0) (12).
        offset_m: e_i, the formation offset relative to the leader in the formation frame (m).
        in_neighbours: the agents whose plans build this agent's reference (empty for the leader).
        out_neighbours: the agents that receive this agent's broadcasts.
        leader_path: the leader's predefined reference path.
        ocp: the OCP settings.
        trigger: the trigger settings.
        consistency: whether the consistency constraint (10) is imposed.
        broadcast: broadcast settings.
        reference: reference settings.
        silent_after_s: an in-neighbour whose newest plan is older than this is silent (the reported mode,
            :func:`agents.reference.neighbour_mode`); the scenario's ``neighbour_timeout_s`` (s).
        kind: the preset's controller (:mod:`controllers.loader`): ``edmpc`` (this class's MPC settings apply),
            ``consensus``, ``package.module:Class`` or an entry point name.
        params: the preset's ``params`` table, handed to a controller other than ``edmpc``.
        step_timeout_s: a ``step`` that takes longer stops the agent process (exit 3), naming the step (s).
        safety_in: the safety graph (issue 20): the agents beyond the in-neighbours whose plans this one hears.
        safety_out: the agents beyond the out-neighbours that hear this one's plans.
        neighbour_consistency_m: Δ_j of (10) of the other agents, the bound their new plans keep to their
            previous broadcast (None: they impose none); the separation margin uses it.
        defence: the last line of defence (None: none).
        sensing: sensing the other vehicles nearby, which corrects their held plans (None: none).
        flown_by_autopilot: the plant's autopilot (PX4) flies the plan's states as setpoints and the thrusts F
            are not applied: the one-step error of the measured trigger level is taken against the plan.
        initial_rates: the angular rates of the OCP's initial state: ``measured`` (ξ̄_i(t_k)'s, the paper's) or
            ``plan`` (those the plan in force predicts at t_k; the scenario's ``px4.ocp_rates`` on the px4 plant).
    """

    id: int
    controller: str
    dt_s: float
    rk4_substeps: int
    airframe: Airframe
    initial_state: tuple[float, ...]
    offset_m: tuple[float, float, float]
    in_neighbours: tuple[NeighbourSpec, ...]
    out_neighbours: tuple[NeighbourSpec, ...]
    leader_path: LeaderPath = field(default_factory=LeaderPath)
    ocp: OcpConfig = field(default_factory=OcpConfig)
    trigger: TriggerConfig = field(default_factory=TriggerConfig)
    consistency: bool = True
    broadcast: BroadcastConfig = field(default_factory=BroadcastConfig)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    silent_after_s: float = 2.0
    kind: str = "edmpc"
    params: dict[str, Any] = field(default_factory=dict)
    step_timeout_s: float = 60.0
    safety_in: tuple[int, ...] = ()
    safety_out: tuple[int, ...] = ()
    neighbour_consistency_m: float | None = None
    defence: DefenceConfig | None = None
    sensing: SensingConfig | None = None
    flown_by_autopilot: bool = False
    initial_rates: Literal["measured", "plan"] = "measured"

    def __post_init__(self) -> None:
        check(self.step_timeout_s > 0, "step_timeout_s", f"must be positive, got {self.step_timeout_s}")
        check(self.dt_s > 0, "dt_s", f"must be positive, got {self.dt_s}")
        check(self.silent_after_s > 0, "silent_after_s", f"must be positive, got {self.silent_after_s}")
        check(self.rk4_substeps >= 1, "rk4_substeps", f"must be >= 1, got {self.rk4_substeps}")
        check(len(self.initial_state) == NX, "initial_state", f"needs {NX} entries, got {len(self.initial_state)}")
        check(
            self.trigger.max_interval_steps <= self.ocp.horizon_steps,
            "trigger.max_interval_steps",
            f"must be <= ocp.horizon_steps = {self.ocp.horizon_steps}, got {self.trigger.max_interval_steps}",
        )
        check(not self.ocp.disturbance_steps or self.trigger.measured is not None, "ocp.disturbance_steps",
              "needs the measured trigger level (it tells a disturbance from calm-flight noise)")

    @property
    def is_leader(self) -> bool:
        """The leader tracks the predefined path; it has no in-neighbours."""
        return not self.in_neighbours

    @property
    def horizon_s(self) -> float:
        """T = N Δt (s)."""
        return self.ocp.horizon_steps * self.dt_s
