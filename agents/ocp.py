"""The local optimal control problem K_i(t_k) of (9)-(10), built once and re-solved with parameters.

Multiple shooting over N steps of Δt with the plant's own RK4 model (``plant.model``). One definition serves
every solver (``SolverConfig.name``): the variables and constraints are laid out stage by stage, the way the
structure-exploiting solvers (fatrop, hpipm) want them, and IPOPT solves the very same NLP.

- stage cost ‖ξ − ξ_r‖²_Q + ‖F − m g / 4‖²_P (docs/method.md: a cost on raw thrust pulls the vehicle below
  its reference), terminal cost ‖ξ_N − ξ_r,N‖²_{P_f};
- 0 ≤ F ≤ 15 N (Section 5);
- the consistency constraint (10) ‖p(s|t_k) − p^b(s|t_(k−1))‖ ≤ Δ_i on the positions of the agent's own
  previous broadcast, where a mask enables it; hard unless infeasible: an exact L1 penalty on one slack σ;
- the terminal set Ω_ε and the decaying bound ‖e(s)‖ ≤ εT/(s − t_k) of (10) as soft constraints on the
  tracking error e = ξ − ξ_r, with exact penalties; violations are reported;
- with ``disturbance_steps`` > 0 (beyond the paper) the nominal step of the first ``disturbance_steps`` stages
  carries the one-step prediction error last seen, δ̂, as an additive term: x_(k+1) = f(x_k, F_k) + δ̂. The plan
  then predicts the motion under the disturbance met, and fights it from the first step. Without it the NLP is
  the paper's, unchanged.
- with ``separation`` (beyond the paper, issue 20) the stages 1 … S carry linear rows that keep the predicted
  position clear of the other agents' held plans, each stage relaxed by one slack with an exact penalty
  (:mod:`agents.separation`, which builds them); without it the NLP is unchanged.

Stage layout (k = 0 … N), as fatrop and hpipm want it; IPOPT does not mind:

- variables: stage k holds the "states" [ξ_k, σ_k] and the "controls" [F_k, s_k] (no s_0). σ, the consistency
  slack, is one number for the whole horizon, carried as a state with σ_(k+1) = σ_k so that every constraint
  touches its own stage only; s_k relaxes the decaying bound at stage k. The terminal stage has no controls
  (hpipm's interface wants none there): its slacks s_N and s_Ω (terminal set) are states, set by two extra
  controls of stage N−1;
- constraints: for each k < N the gap x_(k+1) − step(x_k, F_k) (fatrop wants it in this sign; +I on x_(k+1)),
  then stage k's own constraints (k = 0: ξ_0 = ξ̄(t_k); k ≥ 1: consistency, decaying bound; k = N: also Ω_ε).

The solvers (``SolverConfig``, :mod:`agents.solvers`): ``ipopt`` (reference), ``fatrop``, ``sqpmethod`` with a QP
solver (``sqp-hpipm`` …) and a convex Hessian (:func:`agents.solvers.gauss_newton_hessian`), optionally one step
per solve (``rti``) and with the Jacobian compiled to C once per OCP and machine (``jit``), and ``sqp-native``,
the same SQP compiled (:mod:`agents.sqp`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass

import casadi as ca
import numpy as np

from agents.config import OcpConfig
from agents.separation import SeparationRows
from agents.solvers import SolveResult, make_solver
from plant.model import NU, NX, POS, Airframe, casadi_step, hover_linearisation

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class OcpSolution:
    """The outcome of one solve.

    Attributes:
        success: the solver converged to a finite solution.
        states: (N+1, 12) ξ*(k..k+N | t_k).
        thrusts: (N, 4) F*(k..k+N−1 | t_k) (N).
        iterations: solver iterations.
        solve_ms: wall time of the solve (ms).
        status: the solver's return status.
        consistency_slack: slack of (10) used (0 when the constraint held).
        terminal_violation: Ω_ε or the decaying bound violated (soft).
        over_budget: the solve was stopped at its wall-clock budget (``SolverConfig.budget_s``); not a success.
        fallback: the configured solver failed and the fallback (IPOPT) solved it again, rescued or not.
        separation_slacks: (S,) the separation rows' slacks σ_s (empty without separation).
    """

    success: bool
    states: np.ndarray
    thrusts: np.ndarray
    iterations: int
    solve_ms: float
    status: str
    consistency_slack: float
    terminal_violation: bool
    over_budget: bool = False
    fallback: bool = False
    separation_slacks: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))


@dataclass(frozen=True)
class OcpInstance:
    """The inputs of one solve, as :func:`recording_instances` keeps them (to replay with other solvers).

    Attributes:
        owner: which :class:`LocalOcp` solved it (one per agent), to keep each agent's warm-start chain.
        x0, reference, previous_positions, consistency_mask, guess, disturbance, separation: the arguments of
            :meth:`LocalOcp.solve`.
    """

    owner: int
    x0: np.ndarray
    reference: np.ndarray
    previous_positions: np.ndarray
    consistency_mask: np.ndarray
    guess: tuple[np.ndarray, np.ndarray] | None
    disturbance: np.ndarray | None = None
    separation: np.ndarray | None = None


_RECORDERS: list[list[OcpInstance]] = []


@contextlib.contextmanager
def recording_instances() -> Iterator[list[OcpInstance]]:
    """Within the block, every solve of every :class:`LocalOcp` of this process is appended to the list."""
    log_: list[OcpInstance] = []
    _RECORDERS.append(log_)
    try:
        yield log_
    finally:
        _RECORDERS.remove(log_)


def riccati_terminal_weight(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Solution of the discrete algebraic Riccati equation by fixed-point iteration (no SciPy needed)."""
    p = q.copy()
    for _ in range(20000):
        bp = b.T @ p
        nxt = q + a.T @ p @ a - a.T @ p @ b @ np.linalg.solve(r + bp @ b, bp @ a)
        if np.max(np.abs(nxt - p)) <= 1e-10 * max(1.0, np.max(np.abs(p))):
            return 0.5 * (nxt + nxt.T)
        p = nxt
    raise RuntimeError("Riccati iteration did not converge")


class LocalOcp:
    """K_i(t_k) for one agent: built once, solved per trigger with new parameters and a warm start."""

    def __init__(self, cfg: OcpConfig, airframe: Airframe, dt_s: float, rk4_substeps: int) -> None:
        self.cfg = cfg
        self.n = cfg.horizon_steps
        self.airframe = airframe
        self.hover = np.full(NU, airframe.hover_thrust_n)
        self.terminal_weight, self.problem = shared_problem(cfg, airframe, dt_s, rk4_substeps)
        self._solver = make_solver(cfg.solver, self.problem)
        self._lam_x: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None

    @property
    def compiled(self) -> bool:
        """Whether the solver runs a compiled Jacobian (``jit`` and a working compiler)."""
        return self._solver.compiled

    def reset_warm_start(self) -> None:
        """Forget the multipliers of the last solve (the next one starts dual-cold)."""
        self._lam_x = self._lam_g = None

    def replay(self, instance: OcpInstance) -> OcpSolution:
        """Solve a recorded instance."""
        i = instance
        return self.solve(i.x0, i.reference, i.previous_positions, i.consistency_mask, i.guess, i.disturbance,
                          i.separation)

    def _consistency_yields(self, res: SolveResult, consistency_mask: np.ndarray) -> bool:
        """Whether a failed solve is tried again without (10) (``SeparationConfig.consistency_yields``)."""
        sep = self.cfg.separation
        return (not res.success and not res.over_budget and sep is not None and sep.consistency_yields
                and bool(np.any(consistency_mask)))

    def initial_guess(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A cold-start guess: the state held, hover thrust."""
        return np.repeat(x0[None, :], self.n + 1, axis=0), np.repeat(self.hover[None, :], self.n, axis=0)

    def parameters(
        self,
        x0: np.ndarray,
        reference: np.ndarray,
        previous_positions: np.ndarray,
        consistency_mask: np.ndarray,
        disturbance: np.ndarray | None = None,
        separation: np.ndarray | None = None,
    ) -> np.ndarray:
        """The parameter vector of one instance (see :func:`solve` for the arguments)."""
        parts = [x0, reference.T.ravel(order="F"), previous_positions.T.ravel(order="F"), consistency_mask]
        if self.cfg.disturbance_steps:
            parts.append(np.zeros(NX) if disturbance is None else disturbance)
        if self.problem.separation is not None:
            rows = self.problem.separation
            parts.append(np.zeros(rows.params.numel()) if separation is None else separation)
        return np.concatenate(parts)

    def solve(
        self,
        x0: np.ndarray,
        reference: np.ndarray,
        previous_positions: np.ndarray,
        consistency_mask: np.ndarray,
        guess: tuple[np.ndarray, np.ndarray] | None,
        disturbance: np.ndarray | None = None,
        separation: np.ndarray | None = None,
    ) -> OcpSolution:
        """Solve K_i(t_k) from the measured state.

        Args:
            x0: ξ_i(t_k).
            reference: (N+1, 12) ξ_i,r over the horizon.
            previous_positions: (N+1, 3) positions of the own previous broadcast at the same absolute steps.
            consistency_mask: (N+1,) 1 where (10) applies, 0 elsewhere.
            guess: (states, thrusts) warm start (the shifted previous solution), or None for a cold start.
            disturbance: δ̂ (12), the one-step prediction error added to the first ``disturbance_steps`` steps
                (None: zero; ignored without ``disturbance_steps``).
            separation: the separation rows' parameters (:func:`agents.separation.parameters`; None: no
                obstacle; ignored without ``separation``).
        """
        for recorder in _RECORDERS:
            recorder.append(OcpInstance(id(self), x0.copy(), reference.copy(), previous_positions.copy(),
                                        consistency_mask.copy(), None if guess is None else
                                        (guess[0].copy(), guess[1].copy()),
                                        None if disturbance is None else disturbance.copy(),
                                        None if separation is None else separation.copy()))
        pb = self.problem
        states0, thrusts0 = guess if guess is not None else self.initial_guess(x0)
        w0 = pb.pack(states0, thrusts0)
        p = self.parameters(x0, reference, previous_positions, consistency_mask, disturbance, separation)
        warm = guess is not None and self.cfg.solver.warm_start and self._lam_x is not None
        lam = (self._lam_x, self._lam_g) if warm else None
        t0 = time.perf_counter()
        res = self._solver.solve(w0, p, lam, cold=guess is None)
        if self._consistency_yields(res, consistency_mask):  # the separation rows against (10): solve without it
            sc = self.cfg.solver
            deadline = None if sc.budget_s is None else t0 + sc.budget_s  # the same budget; a cold solve has none
            without = self._solver.solve(w0, self.parameters(x0, reference, previous_positions,
                                                             np.zeros_like(consistency_mask), disturbance, separation),
                                         None, cold=guess is None, deadline=deadline)
            log.warning("%s failed with the separation rows and (10) (%s); without (10): %s", sc.name, res.status,
                        without.status)
            res = dataclasses.replace(without, iterations=res.iterations + without.iterations, fallback=True,
                                      status=f"{res.status} -> without (10): {without.status}")
        solve_ms = (time.perf_counter() - t0) * 1e3
        w = res.w
        success = res.success and bool(np.all(np.isfinite(w)))
        if success:
            self._lam_x, self._lam_g = res.lam_x, res.lam_g
        else:
            self._lam_x = self._lam_g = None  # never warm-start from a failed solve's multipliers
            if not np.all(np.isfinite(w)):
                w = w0
        states, thrusts, sigma, s_decay, s_term = pb.unpack(w)
        tol = self.cfg.slack_tolerance
        return OcpSolution(
            success=success,
            states=states,
            thrusts=np.clip(thrusts, self.airframe.thrust_min_n, self.airframe.thrust_max_n),
            iterations=res.iterations,
            solve_ms=solve_ms,
            status=res.status,
            consistency_slack=float(sigma) if sigma > tol else 0.0,
            terminal_violation=bool(s_term > tol or np.any(s_decay > tol)),
            over_budget=res.over_budget,
            fallback=res.fallback,
            separation_slacks=w[pb.index["separation"]] if len(pb.index["separation"]) else np.zeros(0),
        )


@dataclass(frozen=True, eq=False)  # one object per build: hashed by identity (its SX graph has no equality)
class StagedProblem:
    """The NLP of K_i(t_k) in stage-wise layout, with what the solvers need to know about its structure.

    Attributes:
        nlp: ``{"x", "p", "f", "g"}`` (SX).
        lbw: variable lower bounds. ubw: upper bounds. lbg, ubg: constraint bounds.
        equality: per constraint, whether it is an equality.
        nx: per stage (N+1 entries) the number of states. nu: of controls (0 at stage N). ng: of stage
            constraints.
        n: horizon N.
        index: where the variables sit in w: ``states`` (N+1, 12), ``thrusts`` (N, 4), ``sigma``,
            ``decay`` (N), ``terminal`` and ``separation`` (S, the separation slacks; empty without).
        separation: the separation rows (None without ``OcpConfig.separation``).
    """

    nlp: dict
    lbw: np.ndarray
    ubw: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    equality: list[bool]
    nx: list[int]
    nu: list[int]
    ng: list[int]
    n: int
    index: dict[str, np.ndarray]
    separation: SeparationRows | None = None

    def pack(self, states: np.ndarray, thrusts: np.ndarray) -> np.ndarray:
        """Variables from states (N+1, 12) and thrusts (N, 4); slacks zero."""
        w = np.zeros(len(self.lbw))
        w[self.index["states"]] = states
        w[self.index["thrusts"]] = thrusts
        return w

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, float]:
        """States (N+1, 12), thrusts (N, 4), σ, decaying-bound slacks (N), terminal-set slack."""
        ix = self.index
        return (w[ix["states"]], w[ix["thrusts"]], float(w[ix["sigma"]].max()), w[ix["decay"]],
                float(w[ix["terminal"]][0]))


@functools.lru_cache(maxsize=16)
def shared_problem(cfg: OcpConfig, airframe: Airframe, dt_s: float,
                   rk4_substeps: int) -> tuple[np.ndarray, StagedProblem]:
    """The terminal weight P_f and the stage-wise NLP of one OCP, built once per process and shared by every
    :class:`LocalOcp` of the same configuration: the five agents of the paper's in-memory run have one OCP, and
    a stress worker's runs use a few. Nothing writes to them after the build (their arrays are read-only; each
    LocalOcp has its own solver). A build took 0.27 s (2026-12-23), the problem 0.09 s and P_f 0.03 s of it."""
    q = np.diag(cfg.q_diag)
    if cfg.terminal_weight == "riccati":
        a, b = hover_linearisation(airframe, dt_s, rk4_substeps)
        pf = riccati_terminal_weight(a, b, q, np.diag(cfg.p_diag))
    else:
        pf = q
    pb = _build(cfg, airframe, dt_s, rk4_substeps, pf)
    for arr in (pf, pb.lbw, pb.ubw, pb.lbg, pb.ubg, *pb.index.values()):
        arr.flags.writeable = False
    return pf, pb


def _build(cfg: OcpConfig, airframe: Airframe, dt_s: float, rk4_substeps: int,
           pf: np.ndarray) -> StagedProblem:
    """The stage-wise NLP of K_i(t_k) (layout in the module docstring)."""
    n = cfg.horizon_steps
    q = ca.DM(np.diag(cfg.q_diag))
    p = ca.DM(np.diag(cfg.p_diag))
    hover = ca.DM(np.full(NU, airframe.hover_thrust_n))
    step = casadi_step(airframe, dt_s, rk4_substeps)
    eps2 = cfg.terminal_set_eps**2
    delta2 = cfg.consistency_bound_m**2
    inf = np.inf
    x_init = ca.SX.sym("x_init", NX)
    ref = ca.SX.sym("ref", NX, n + 1)
    prev = ca.SX.sym("prev_pos", 3, n + 1)
    mask = ca.SX.sym("mask", n + 1)
    seen = ca.SX.sym("disturbance", NX) if cfg.disturbance_steps else None  # δ̂, the one-step error seen
    sep = SeparationRows(cfg.separation) if cfg.separation is not None else None  # issue 20, agents/separation.py

    w: list[ca.SX] = []
    lbw: list[float] = []
    ubw: list[float] = []
    index: dict[str, list] = {"states": [], "thrusts": [], "sigma": [], "decay": [], "terminal": [],
                              "separation": []}

    def var(name: str, size: int, lo: float, hi: float, role: str | None = None) -> ca.SX:
        v = ca.SX.sym(name, size)
        if role is not None:
            index[role].append(list(range(len(lbw), len(lbw) + size)))
        w.append(v)
        lbw.extend([lo] * size)
        ubw.extend([hi] * size)
        return v

    g: list[ca.SX] = []
    lbg: list[float] = []
    ubg: list[float] = []
    nx: list[int] = []
    nu: list[int] = []
    ng: list[int] = []
    cost: ca.SX = 0

    x = var("x0", NX, -inf, inf, "states")
    sig = var("sigma0", 1, 0.0, inf, "sigma")
    cost += cfg.consistency_penalty * sig  # σ is one number: σ_0 = σ_1 = ... = σ_N
    nx.append(NX + 1)
    s_decay = s_term = None  # the slacks of the stage: controls for 1 ≤ k < N, states at k = N
    for k in range(n + 1):
        e = x - ref[:, k]
        if k < n:
            u = var(f"u{k}", NU, airframe.thrust_min_n, airframe.thrust_max_n, "thrusts")
            controls = NU
            if k >= 1:
                s_decay = var(f"s_decay{k}", 1, 0.0, inf, "decay")
                controls += 1
            if sep is not None and sep.covers(k):  # the separation slack σ_k of stage k, a control
                s_sep = var(f"s_sep{k}", 1, 0.0, inf, "separation")
                controls += 1
            if k == n - 1:  # the terminal stage's slacks, handed on to its states (hpipm wants nu[N] = 0)
                v_decay, v_term = var("v_decay", 1, 0.0, inf), var("v_terminal", 1, 0.0, inf)
                controls += 2
            nu.append(controls)
            du = u - hover
            cost += ca.bilin(q, e, e) + ca.bilin(p, du, du)
            x_next = var(f"x{k + 1}", NX, -inf, inf, "states")
            sig_next = var(f"sigma{k + 1}", 1, 0.0, inf, "sigma")
            nominal = step(x, u) if seen is None or k >= cfg.disturbance_steps else step(x, u) + seen
            gap = [x_next - nominal, sig_next - sig]
            if k == n - 1:
                s_last = var(f"s_decay{n}", 1, 0.0, inf, "decay")
                s_term = var("s_terminal", 1, 0.0, inf, "terminal")
                gap += [s_last - v_decay, s_term - v_term]
            _append(g, lbg, ubg, ca.vertcat(*gap), 0.0, 0.0)
            nx.append(sum(int(r.numel()) for r in gap))
        else:
            nu.append(0)
            s_decay = s_last
            cost += ca.bilin(ca.DM(pf), e, e)
        rows = 0
        if k == 0:
            rows += _append(g, lbg, ubg, x - x_init, 0.0, 0.0)  # ξ_0 = ξ̄(t_k)
        else:
            d = x[list(POS)] - prev[:, k]
            # (10): consistency, relaxed by σ only if infeasible; the decaying bound, soft
            rows += _append(g, lbg, ubg, mask[k] * (ca.sumsqr(d) - delta2) - sig, -inf, 0.0)
            rows += _append(g, lbg, ubg, ca.sumsqr(e) - eps2 * (n / k) ** 2 - s_decay, -inf, 0.0)
            cost += cfg.decay_bound_penalty * s_decay
            if sep is not None and sep.covers(k):  # clear of the other agents' held plans, soft (L1)
                rows += _append(g, lbg, ubg, sep.rows(k, x[list(POS)], s_sep), 0.0, inf)
                cost += sep.cfg.penalty * s_sep
        if k == n:
            rows += _append(g, lbg, ubg, ca.sumsqr(e) - eps2 - s_term, -inf, 0.0)  # Ω_ε, soft
            cost += cfg.terminal_set_penalty * s_term
        ng.append(rows)
        if k < n:
            x, sig = x_next, sig_next

    wv = ca.vertcat(*w)
    params = ca.vertcat(x_init, ca.vec(ref), ca.vec(prev), mask, *([] if seen is None else [seen]),
                        *([] if sep is None else [sep.params]))
    return StagedProblem(
        nlp={"x": wv, "p": params, "f": cost, "g": ca.vertcat(*g)},
        lbw=np.array(lbw),
        ubw=np.array(ubw),
        lbg=np.array(lbg),
        ubg=np.array(ubg),
        equality=[lo == hi for lo, hi in zip(lbg, ubg, strict=True)],
        nx=nx,
        nu=nu,
        ng=ng,
        n=n,
        index={"states": np.array(index["states"]), "thrusts": np.array(index["thrusts"]),
               "sigma": np.array(index["sigma"]).ravel(), "decay": np.array(index["decay"]).ravel(),
               "terminal": np.array(index["terminal"]).ravel(),
               "separation": np.array(index["separation"], dtype=int).ravel()},
        separation=sep,
    )


def _append(g: list, lbg: list, ubg: list, expr: ca.SX, lo: float, hi: float) -> int:
    """Append constraint rows lo ≤ expr ≤ hi; returns the number of rows."""
    rows = int(expr.numel())
    g.append(expr)
    lbg.extend([lo] * rows)
    ubg.extend([hi] * rows)
    return rows
