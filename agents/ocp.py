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

The solvers (``SolverConfig``): ``ipopt`` (reference), ``fatrop``, and ``sqpmethod`` with a QP solver
(``sqp-hpipm`` …) and a convex Hessian (:func:`gauss_newton_hessian`), optionally one step per solve (``rti``)
and with the Jacobian compiled to C once per OCP and machine (``jit``, :func:`compiled_jacobian`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass

import casadi as ca
import numpy as np

from agents.build import COMPILER_FLAGS, CompileError, build_lock, cache_dir, compile_library
from agents.config import OcpConfig, SolverConfig
from agents.separation import SeparationRows
from agents.sqp import NativeSqp, NativeSqpUnavailable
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
            deadline = None if sc.budget_s is None or guess is None else t0 + sc.budget_s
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


@dataclass(frozen=True)
class SolveResult:
    """What a solver backend returns.

    Attributes:
        w: the variables at the end of the solve.
        lam_x, lam_g: the multipliers (for the next warm start).
        success: converged (or, for one real-time iteration, the QP step was taken).
        iterations: (SQP or interior-point) iterations.
        status: the solver's return status.
        over_budget: stopped at the deadline by :class:`SolveBudget`.
        fallback: this is the fallback's result (the configured solver failed first).
    """

    w: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    success: bool
    iterations: int
    status: str
    over_budget: bool = False
    fallback: bool = False


STOPPED_AT_BUDGET = "User_Requested_Stop"  # what sqpmethod and IPOPT report when the iteration callback stops them


class SolveBudget(ca.Callback):
    """``nlpsol``'s iteration callback: asks the solver to stop once the solve's wall-clock deadline has passed.

    Called after every iteration (an iteration itself is not interrupted), it reads ``deadline``
    (``time.perf_counter()`` seconds; infinite: no budget), which :meth:`NlpSolver.solve` sets per solve.
    """

    def __init__(self, pb: StagedProblem) -> None:
        ca.Callback.__init__(self)
        self.deadline = float("inf")
        self._sizes = {"x": len(pb.lbw), "lam_x": len(pb.lbw), "g": len(pb.lbg), "lam_g": len(pb.lbg),
                       "p": int(pb.nlp["p"].numel()), "lam_p": int(pb.nlp["p"].numel()), "f": 1}
        self.construct("solve_budget", {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "stop"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self._sizes[ca.nlpsol_out(i)])

    def eval(self, arg: list) -> list:
        return [1 if time.perf_counter() >= self.deadline else 0]


class BufferedCall:
    """A casadi Function called through its ``FunctionBuffer``: it reads its inputs from, and writes its outputs
    into, numpy arrays it holds, so a call converts nothing to or from ``DM``.

    Converting the vectors of one solve (x0, p, the multipliers in; x, g and the multipliers out) cost about
    0.45 ms of a 2.5 ms solve, each 466-vector 0.05-0.1 ms (docs/speed.md); the solutions are the same to the bit.
    The outputs are overwritten by the next call: copy what is kept.
    """

    def __init__(self, fn: ca.Function, fixed: dict[str, np.ndarray]) -> None:
        """``fixed``: inputs that never change (the bounds), written once."""
        self.fn = fn
        self.buffer, self._eval = fn.buffer()
        self.inputs = {name: np.zeros(fn.nnz_in(i)) for i, name in enumerate(fn.name_in())}
        self.outputs = {name: np.zeros(fn.nnz_out(i)) for i, name in enumerate(fn.name_out())}
        for i, name in enumerate(fn.name_in()):
            self.buffer.set_arg(i, memoryview(self.inputs[name]))
        for i, name in enumerate(fn.name_out()):
            self.buffer.set_res(i, memoryview(self.outputs[name]))
        for name, value in fixed.items():
            self.inputs[name][:] = value
        self._varying = [name for name in self.inputs if name not in fixed]

    def __call__(self, **args: np.ndarray) -> dict[str, np.ndarray]:
        """Evaluate with ``args`` (an input not given and not fixed is zero, as in a ``Function`` call).

        Raises:
            RuntimeError: the evaluation failed (casadi's own error, or a nonzero return code).
            KeyboardInterrupt: a signal handler raised it during the evaluation (SIGINT, or a sweep's SIGTERM).
                casadi checks for signals while it evaluates and turns the handler's KeyboardInterrupt into a
                RuntimeError, which would make a stopped run one more failed solve.
        """
        for name in self._varying:
            value = args.get(name)
            if value is None:
                self.inputs[name].fill(0.0)
            else:
                self.inputs[name][:] = value
        try:
            self._eval()
        except RuntimeError as exc:
            if str(exc).splitlines()[-1:] == ["KeyboardInterrupt"]:
                raise KeyboardInterrupt(f"{self.fn.name()}: interrupted") from None
            raise
        if self.buffer.ret() != 0:
            raise RuntimeError(f"{self.fn.name()}: evaluation failed (return code {self.buffer.ret()})")
        return self.outputs

    def stats(self) -> dict:
        """The last call's statistics (``Function.stats`` of the buffer's own memory)."""
        return self.buffer.stats()


class NlpSolver:
    """The ``nlpsol`` of the stage-wise problem that :class:`SolverConfig` names.

    With ``rti`` it holds two: one SQP step per solve when warm, and the full SQP for a cold start (one step
    from a held state would be a poor first plan). With ``fallback = "ipopt"`` a failed solve is retried by
    IPOPT (the Gauss–Newton SQP converges linearly, slowly in the far-from-reference fly-ins of large
    generated formations, where IPOPT needs up to 90 iterations too).
    """

    def __init__(self, sc: SolverConfig, pb: StagedProblem) -> None:
        self.sc, self.pb = sc, pb
        self.compiled = False
        self._fallback: NlpSolver | None = None
        self._native: NativeSqp | None = None
        if sc.name == "sqp-native":
            try:
                self._native = NativeSqp(pb, sc.tol, sc.tol_du, sc.hpipm, sc.qp_warm_start)
                self.compiled = True
                self.budget = None
                return
            except NativeSqpUnavailable as exc:  # e.g. no compiler on the machine: casadi's sqpmethod instead
                log.warning("sqp-native unavailable (%s); solving with sqp-hpipm", exc)
                self.sc = sc = dataclasses.replace(sc, name="sqp-hpipm")
        jac_fg = None
        if sc.jit and sc.name.startswith("sqp-"):
            jac_fg = compiled_jacobian(pb)
            self.compiled = jac_fg is not None
        # only a budgeted solver pays for the callback (a Python call per iteration)
        self.budget = SolveBudget(pb) if sc.budget_s is not None else None
        name = "K_i_" + sc.name.replace("-", "_")
        plugin, opts = solver_options(sc, pb, jac_fg, self.budget)
        bounds = {"lbx": pb.lbw, "ubx": pb.ubw, "lbg": pb.lbg, "ubg": pb.ubg}  # they never change
        self._warm = BufferedCall(ca.nlpsol(name, plugin, pb.nlp, opts), bounds)
        self._cold = self._warm
        if sc.rti:
            full = dataclasses.replace(sc, rti=False)
            plugin, opts = solver_options(full, pb, jac_fg, self.budget)
            self._cold = BufferedCall(ca.nlpsol(name + "_cold", plugin, pb.nlp, opts), bounds)

    def solve(self, w0: np.ndarray, p: np.ndarray, lam: tuple[np.ndarray, np.ndarray] | None,
              cold: bool = False, deadline: float | None = None) -> SolveResult:
        """One solve from ``w0`` with parameters ``p`` and, if given, the previous solve's multipliers.

        When it fails and ``fallback`` is ``ipopt``, IPOPT solves the same instance from the same start (built
        on the first failure); the status then reads ``<own status> -> ipopt: <IPOPT's status>``. With
        ``budget_s`` the solve stops at the first iteration that ends past its deadline (``time.perf_counter()``
        seconds; by default ``budget_s`` from now), and the fallback runs only if time is left, to the same one.
        A ``cold`` solve (no plan to shift: the agent's first) has no budget: stopped, it would leave the agent
        with no plan to run and the next step's solve as far from done (a cold start takes the same iterations
        from its own stopped iterate, measured), so the formation would never start.
        """
        if self.sc.budget_s is not None and (self.budget is not None or self._native is not None):
            if cold:
                deadline = float("inf")
            elif deadline is None:
                deadline = time.perf_counter() + self.sc.budget_s
            if self.budget is not None:
                self.budget.deadline = deadline
        res = self._solve_native(w0, p, lam, cold, deadline) if self._native is not None else \
            self._solve(w0, p, lam, cold)
        if res.success or res.over_budget or self.sc.fallback == "none" or self.sc.name == "ipopt":
            return res
        if deadline is not None and time.perf_counter() >= deadline:
            return dataclasses.replace(res, over_budget=True, status=f"{res.status} -> no time left for ipopt")
        if self._fallback is None:
            log.info("%s failed (%s): building the IPOPT fallback", self.sc.name, res.status)
            self._fallback = NlpSolver(SolverConfig(name="ipopt", max_iter=max(self.sc.max_iter, 200),
                                                    tol=self.sc.tol, warm_start=self.sc.warm_start,
                                                    budget_s=self.sc.budget_s), self.pb)
        alt = self._fallback.solve(w0, p, lam, deadline=deadline)
        return dataclasses.replace(alt, iterations=res.iterations + alt.iterations, fallback=True,
                                   status=f"{res.status} -> ipopt: {alt.status}")

    def _infeasibility(self, w: np.ndarray, g: np.ndarray) -> float:
        pb = self.pb
        return max(_violation(w, pb.lbw, pb.ubw), _violation(g, pb.lbg, pb.ubg))

    def _solve_native(self, w0: np.ndarray, p: np.ndarray, lam: tuple[np.ndarray, np.ndarray] | None,
                      cold: bool, deadline: float | None) -> SolveResult:
        sc = self.sc
        rti = sc.rti and not cold
        trials = 0 if rti or not sc.line_search else sc.line_search_trials
        out = self._native.solve(w0, p, lam, 1 if rti else sc.max_iter, trials,  # type: ignore[union-attr]
                                 float("inf") if deadline is None else deadline)
        return self._result(out.w, out.lam_x, out.lam_g, out.g, out.status, out.iterations, cold)

    def _result(self, w: np.ndarray, lam_x: np.ndarray, lam_g: np.ndarray, g: np.ndarray, status: str,
                iterations: int, cold: bool, success: bool = False) -> SolveResult:
        """A solve's result from sqpmethod's (or sqp-native's) status, read the same way for both."""
        success = success or status == "Solve_Succeeded"
        if status == "Search_Direction_Becomes_Too_Small":
            # sqpmethod: a zero QP step at a feasible point is a KKT point of the NLP (the step's optimality
            # conditions do not involve the Hessian); it stops there when the dual estimate lags, e.g. a cold
            # start that already sits at the optimum (hover on the reference)
            success = self._infeasibility(w, g) <= 10 * self.sc.tol
        if self.sc.rti and not cold:
            success = status in ("Maximum_Iterations_Exceeded", "Solve_Succeeded")
        over_budget = status == STOPPED_AT_BUDGET
        return SolveResult(w=w, lam_x=lam_x, lam_g=lam_g, success=success and not over_budget,
                           iterations=iterations, status=status, over_budget=over_budget)

    def _solve(self, w0: np.ndarray, p: np.ndarray, lam: tuple[np.ndarray, np.ndarray] | None,
               cold: bool) -> SolveResult:
        pb = self.pb
        call = self._cold if cold else self._warm
        args = {"x0": w0, "p": p}
        if lam is not None:
            args["lam_x0"], args["lam_g0"] = lam
        try:
            out = call(**args)
            stats = call.stats()
        except RuntimeError as exc:  # e.g. a QP that fails inside sqpmethod: a failed solve, not an error
            log.debug("%s raised: %s", self.sc.name, exc)
            nan = np.full(len(w0), np.nan)
            return SolveResult(nan, nan, np.full(len(pb.lbg), np.nan), False, 0, _first_line(exc))
        status = str(stats.get("return_status", ""))
        success = bool(stats.get("success", False)) or status == "Solved_To_Acceptable_Level"
        return self._result(out["x"].copy(), out["lam_x"].copy(), out["lam_g"].copy(), out["g"], status,
                            int(stats.get("iter_count", 0)), cold, success)


def _violation(value: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    return float(max(np.max(lo - value, initial=0.0), np.max(value - hi, initial=0.0)))


def _first_line(exc: Exception) -> str:
    lines = [line for line in str(exc).splitlines() if line.strip()]
    return "error: " + (lines[-1] if lines else type(exc).__name__)


def compiled_jacobian(pb: StagedProblem) -> ca.Function | None:
    """``(x, p) -> (f, ∇f, g, ∂g/∂x)`` compiled to C with gcc, from the cache when it is there.

    The key hashes the NLP itself (its serialised expression graph), the casadi version and the compiler
    flags, so a change of the OCP, of a parameter or of casadi compiles anew. Concurrent processes (the agents
    of one run) wait on a lock while the first one compiles (:mod:`agents.build`). Returns None (and logs why)
    when no compiler works.
    """
    w, p, f, g = pb.nlp["x"], pb.nlp["p"], pb.nlp["f"], pb.nlp["g"]
    nlp = ca.Function("nlp", [w, p], [f, g])
    digest = hashlib.sha256("|".join([nlp.serialize(), ca.__version__, *COMPILER_FLAGS]).encode())
    lib = cache_dir() / f"jac_fg-{digest.hexdigest()[:20]}.so"
    name = "jac_fg"
    try:
        if not lib.exists():
            with build_lock(lib):
                if not lib.exists():
                    jac = ca.Function(name, [w, p], [f, ca.gradient(f, w), g, ca.jacobian(g, w)], ["x", "p"],
                                      ["f", "grad_f_x", "g", "jac_g_x"])
                    compile_library(lib, [jac])
        return ca.external(name, str(lib))
    except CompileError as exc:
        log.warning("could not compile the OCP's Jacobian (%s); using the uncompiled one", exc)
        return None
    except (OSError, RuntimeError) as exc:  # an unwritable cache, a library that does not load
        log.warning("compiled Jacobian unavailable (%s); using the uncompiled one", exc)
        return None


def gauss_newton_hessian(pb: StagedProblem) -> ca.Function:
    """A convex Hessian of the Lagrangian: the cost's and the inequality constraints', not the dynamics'.

    The cost and the inequality rows (consistency, decaying bound, Ω_ε) are convex quadratics, so their
    curvature with multipliers clipped at 0 is positive semidefinite and exact; the RK4 dynamics' curvature is
    dropped (Gauss–Newton). The exact Hessian of the whole Lagrangian is indefinite and stalls ``sqpmethod``;
    the cost's alone ignores the soft constraints' curvature, which has weight ~100 while followers fly in.
    """
    w, par = pb.nlp["x"], pb.nlp["p"]
    lam_f = ca.SX.sym("lam_f")
    lam_g = ca.SX.sym("lam_g", pb.nlp["g"].numel())
    ineq = [i for i, eq in enumerate(pb.equality) if not eq]
    lagrangian = lam_f * pb.nlp["f"] + ca.dot(ca.fmax(lam_g[ineq], 0), pb.nlp["g"][ineq])
    hess = ca.hessian(lagrangian, w)[0]
    return ca.Function("hess_gn", [w, par, lam_f, lam_g], [hess], ["x", "p", "lam_f", "lam_g"],
                       ["hess_gamma_x_x"])


def solver_options(sc: SolverConfig, pb: StagedProblem, jac_fg: ca.Function | None = None,
                   budget: SolveBudget | None = None) -> tuple[str, dict]:
    """The ``nlpsol`` plugin and options for a solver configuration (``jac_fg``: a compiled Jacobian;
    ``budget``: the iteration callback that stops a solve at its deadline)."""
    structure = {"N": pb.n, "nx": pb.nx, "nu": pb.nu, "ng": pb.ng}
    common = {"expand": True, "print_time": False, "calc_lam_p": False}  # ∂/∂p of the solution: unused
    if budget is not None:
        common["iteration_callback"] = budget
    if sc.name == "ipopt":
        ipopt = {"print_level": 0, "sb": "yes", "max_iter": sc.max_iter, "tol": sc.tol,
                 "acceptable_tol": 1e-4, "acceptable_iter": 5}
        if sc.warm_start:
            ipopt.update({"warm_start_init_point": "yes", "mu_init": 1e-3})
        return "ipopt", {**common, "ipopt": ipopt}
    if sc.name == "fatrop":
        fatrop = {"print_level": 0, "max_iter": sc.max_iter, "tol": sc.tol}
        if sc.warm_start:
            fatrop.update({"mu_init": 1e-3})
        return "fatrop", {**common, "structure_detection": "manual", **structure, "fatrop": fatrop}
    qp = sc.name.removeprefix("sqp-")
    qp_opts: dict = {"error_on_fail": False}
    if qp == "hpipm":
        qp_opts.update({"N": pb.n, "nx": pb.nx, "nu": pb.nu, "ng": pb.ng,
                        # speed mode with residuals of 1e-5: the default 1e-8 makes a few QPs of the transient
                        # take 10x longer for no change of the SQP iterate (measured, orchestrator bench)
                        "hpipm": {"mode": "speed", "iter_max": 50, "res_g_max": 1e-5, "res_b_max": 1e-6,
                                  "res_d_max": 1e-5, "res_m_max": 1e-5}})
    elif qp == "osqp":
        qp_opts.update({"osqp": {"verbose": False, "eps_abs": 1e-8, "eps_rel": 1e-8, "max_iter": 10000,
                                 "polish": True}, "warm_start_primal": True})
    elif qp == "qrqp":
        qp_opts.update({"print_iter": False, "print_header": False, "print_info": False})
    opts = {
        **common,
        "qpsol": qp,
        "qpsol_options": qp_opts,
        "hess_lag": gauss_newton_hessian(pb),
        "max_iter": 1 if sc.rti else sc.max_iter,
        "tol_pr": sc.tol,
        "tol_du": sc.tol_du,
        "print_header": False,
        "print_iteration": False,
        "print_status": False,
    }
    opts["max_iter_ls"] = 0 if sc.rti or not sc.line_search else sc.line_search_trials
    if jac_fg is not None:
        opts["jac_fg"] = jac_fg
    return "sqpmethod", opts


def make_solver(sc: SolverConfig, pb: StagedProblem) -> NlpSolver:
    """The solver backend for ``sc``."""
    return NlpSolver(sc, pb)
