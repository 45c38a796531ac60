"""The local optimal control problem K_i(t_k) of (9)-(10), built once and re-solved with parameters.

Multiple shooting over N steps of Δt with the plant's own RK4 model (``plant.model``). Decision variables,
stage-wise as structure-exploiting solvers want them: x0, F0, x1, F1, ..., x_N, then the slacks.

- stage cost ‖ξ − ξ_r‖²_Q + ‖F − m g / 4‖²_P (SPEC section 2: a cost on raw thrust pulls the vehicle below
  its reference), terminal cost ‖ξ_N − ξ_r,N‖²_{P_f};
- 0 ≤ F ≤ 15 N (Section 5);
- the consistency constraint (10) ‖p(s|t_k) − p^b(s|t_(k−1))‖ ≤ Δ_i on the positions of the agent's own
  previous broadcast, where a mask enables it; hard unless infeasible: an exact L1 penalty on one slack;
- the terminal set Ω_ε and the decaying bound ‖e(s)‖ ≤ εT/(s − t_k) of (10) as soft constraints on the
  tracking error e = ξ − ξ_r, with exact penalties; violations are reported.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from agents.config import OcpConfig
from plant.model import NU, NX, POS, Airframe, hover_linearisation, rk4_step, _CasadiMath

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
    """

    success: bool
    states: np.ndarray
    thrusts: np.ndarray
    iterations: int
    solve_ms: float
    status: str
    consistency_slack: float
    terminal_violation: bool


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
        self.n = n = cfg.horizon_steps
        self.airframe = airframe
        self.hover = np.full(NU, airframe.hover_thrust_n)
        q = np.diag(cfg.q_diag)
        p = np.diag(cfg.p_diag)
        if cfg.terminal_weight == "riccati":
            a, b = hover_linearisation(airframe, dt_s, rk4_substeps)
            pf = riccati_terminal_weight(a, b, q, p)
        else:
            pf = q
        self.terminal_weight = pf

        xs = [ca.SX.sym(f"x{j}", NX) for j in range(n + 1)]
        us = [ca.SX.sym(f"u{j}", NU) for j in range(n)]
        s_cons = ca.SX.sym("s_consistency")
        s_term = ca.SX.sym("s_terminal")
        s_decay = ca.SX.sym("s_decay", n)
        x0 = ca.SX.sym("x_init", NX)
        ref = ca.SX.sym("ref", NX, n + 1)
        prev = ca.SX.sym("prev_pos", 3, n + 1)
        mask = ca.SX.sym("mask", n + 1)

        step = ca.Function("step", [xs[0], us[0]], [rk4_step(xs[0], us[0], airframe, dt_s, rk4_substeps, _CasadiMath)])
        eps2 = cfg.terminal_set_eps**2
        cost = 0
        g, lbg, ubg = [xs[0] - x0], [0.0] * NX, [0.0] * NX
        for j in range(n):
            e = xs[j] - ref[:, j]
            du = us[j] - self.hover
            cost += ca.bilin(ca.DM(q), e, e) + ca.bilin(ca.DM(p), du, du)
            g.append(step(xs[j], us[j]) - xs[j + 1])
            lbg += [0.0] * NX
            ubg += [0.0] * NX
        e_n = xs[n] - ref[:, n]
        cost += ca.bilin(ca.DM(pf), e_n, e_n)
        # (10): consistency with the own previous broadcast, relaxed by one slack (exact penalty).
        for j in range(1, n + 1):
            d = xs[j][list(POS)] - prev[:, j]
            g.append(mask[j] * (ca.sumsqr(d) - cfg.consistency_bound_m**2) - s_cons)
            lbg.append(-ca.inf)
            ubg.append(0.0)
        # (10): the decaying bound ‖e(s)‖ ≤ εT/(s − t_k) and the terminal set Ω_ε, soft.
        for j in range(1, n + 1):
            e = xs[j] - ref[:, j]
            g.append(ca.sumsqr(e) - eps2 * (n / j) ** 2 - s_decay[j - 1])
            lbg.append(-ca.inf)
            ubg.append(0.0)
        g.append(ca.sumsqr(e_n) - eps2 - s_term)
        lbg.append(-ca.inf)
        ubg.append(0.0)
        cost += cfg.consistency_penalty * s_cons + cfg.terminal_set_penalty * s_term
        cost += cfg.decay_bound_penalty * ca.sum1(s_decay)

        w = []
        for j in range(n):
            w += [xs[j], us[j]]
        w += [xs[n], s_cons, s_term, s_decay]
        self._nw = int(ca.vertcat(*w).numel())
        params = ca.vertcat(x0, ca.vec(ref), ca.vec(prev), mask)
        nlp = {"x": ca.vertcat(*w), "p": params, "f": cost, "g": ca.vertcat(*g)}
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        lbw, ubw = [], []
        for _ in range(n):
            lbw += [-np.inf] * NX + [airframe.thrust_min_n] * NU
            ubw += [np.inf] * NX + [airframe.thrust_max_n] * NU
        lbw += [-np.inf] * NX + [0.0] * (2 + n)
        ubw += [np.inf] * NX + [np.inf] * (2 + n)
        self._lbw, self._ubw = np.array(lbw), np.array(ubw)
        sc = cfg.solver
        opts = {
            "expand": True,
            "print_time": False,
            "ipopt": {
                "print_level": 0,
                "sb": "yes",
                "max_iter": sc.max_iter,
                "tol": sc.tol,
                "acceptable_tol": 1e-4,
                "acceptable_iter": 5,
            },
        }
        if sc.warm_start:
            opts["ipopt"].update({"warm_start_init_point": "yes", "mu_init": 1e-3})
        self._solver = ca.nlpsol("K_i", "ipopt", nlp, opts)
        self._stride = NX + NU
        self._lam_x: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None

    def initial_guess(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A cold-start guess: the state held, hover thrust."""
        return np.repeat(x0[None, :], self.n + 1, axis=0), np.repeat(self.hover[None, :], self.n, axis=0)

    def _pack(self, states: np.ndarray, thrusts: np.ndarray) -> np.ndarray:
        w = np.zeros(self._nw)
        for j in range(self.n):
            w[j * self._stride : j * self._stride + NX] = states[j]
            w[j * self._stride + NX : (j + 1) * self._stride] = thrusts[j]
        w[self.n * self._stride : self.n * self._stride + NX] = states[self.n]
        return w

    def _unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        body = w[: self.n * self._stride].reshape(self.n, self._stride)
        states = np.vstack([body[:, :NX], w[self.n * self._stride : self.n * self._stride + NX]])
        return states, body[:, NX:].copy(), w[self.n * self._stride + NX :]

    def solve(
        self,
        x0: np.ndarray,
        reference: np.ndarray,
        previous_positions: np.ndarray,
        consistency_mask: np.ndarray,
        guess: tuple[np.ndarray, np.ndarray] | None,
    ) -> OcpSolution:
        """Solve K_i(t_k) from the measured state.

        Args:
            x0: ξ_i(t_k).
            reference: (N+1, 12) ξ_i,r over the horizon.
            previous_positions: (N+1, 3) positions of the own previous broadcast at the same absolute steps.
            consistency_mask: (N+1,) 1 where (10) applies, 0 elsewhere.
            guess: (states, thrusts) warm start (the shifted previous solution), or None for a cold start.
        """
        states0, thrusts0 = guess if guess is not None else self.initial_guess(x0)
        w0 = self._pack(states0, thrusts0)
        p = np.concatenate([x0, reference.T.ravel(order="F"), previous_positions.T.ravel(order="F"), consistency_mask])
        args = {"x0": w0, "p": p, "lbx": self._lbw, "ubx": self._ubw, "lbg": self._lbg, "ubg": self._ubg}
        warm = guess is not None and self.cfg.solver.warm_start and self._lam_x is not None
        if warm:
            args["lam_x0"], args["lam_g0"] = self._lam_x, self._lam_g
        t0 = time.perf_counter()
        out = self._solver(**args)
        solve_ms = (time.perf_counter() - t0) * 1e3
        stats = self._solver.stats()
        w = np.array(out["x"]).ravel()
        states, thrusts, slacks = self._unpack(w)
        status = str(stats.get("return_status", ""))
        success = bool(stats.get("success", False)) or status == "Solved_To_Acceptable_Level"
        success = success and bool(np.all(np.isfinite(w)))
        if success:
            self._lam_x = np.array(out["lam_x"]).ravel()
            self._lam_g = np.array(out["lam_g"]).ravel()
        tol = self.cfg.slack_tolerance
        return OcpSolution(
            success=success,
            states=states,
            thrusts=np.clip(thrusts, self.airframe.thrust_min_n, self.airframe.thrust_max_n),
            iterations=int(stats.get("iter_count", 0)),
            solve_ms=solve_ms,
            status=status,
            consistency_slack=float(slacks[0]) if slacks[0] > tol else 0.0,
            terminal_violation=bool(slacks[1] > tol or np.any(slacks[2:] > tol)),
        )
