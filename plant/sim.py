"""The ``sim`` backend: integrates the 12-state model (4) of every vehicle with disturbances and gusts."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from plant.config import DisturbanceConfig, PlantConfig
from plant.model import NX, VEL, rk4_step


class PlantBackend(Protocol):
    """What the plant process drives: the sim integrator, or PX4 SITL through MAVSDK."""

    def states(self) -> dict[int, np.ndarray]:
        """The current state ξ of every vehicle (ENU, docs/method.md)."""
        ...

    def command(self, vehicle: int, k: int, thrust: np.ndarray, prediction: np.ndarray, t0: float) -> None:
        """Vehicle's control for step k has just arrived (both clocks); a backend that flies on the wall clock
        (PX4 SIH) acts on it at once, never blocking; the PX4 simulator keeps the plan for the step.

        Args:
            vehicle: the vehicle id.
            k: the step.
            thrust: F1..F4 (N), clipped to the airframe's bounds.
            prediction: (n, 12) the plan's states for steps k, k+1, … (may be empty).
            t0: ``time.monotonic()`` when the states of step k were read.
        """
        ...

    def apply(self, k: int, thrusts: dict[int, np.ndarray]) -> None:
        """Apply each vehicle's motor thrusts over [k, k+1) and advance to step k + 1 (never blocks in realtime)."""
        ...

    def measured(self) -> dict[int, np.ndarray] | None:
        """What each vehicle's agent measures, where it is not the true state (PX4's estimate); None: the truth."""
        ...

    def agent_lost(self, vehicle: int) -> None:
        """The vehicle's agent is gone (its liveliness token left during the run)."""
        ...

    def finish(self) -> None:
        """The run's last step is flown, before the plant says it is done (PX4 as simulator: land now, while
        the autopilots are still served)."""
        ...

    def counters(self) -> dict[str, int]:
        """The backend's own counts for the plant's final status (PX4: setpoints sent and refused)."""
        ...

    def close(self) -> None:
        """Release what the backend holds."""
        ...


class Disturbance:
    """One seeded stream of ω per vehicle: direction uniform on the unit sphere of ℝ¹², magnitude in [0, ω̄]."""

    def __init__(self, bound: float, seed: int, vehicle: int) -> None:
        self.bound = bound
        self._rng = np.random.default_rng(np.random.SeedSequence([seed, 7, vehicle]))

    def draw(self) -> np.ndarray:
        """ω for one step, held over the step."""
        direction = self._rng.standard_normal(NX)
        direction /= np.linalg.norm(direction)
        return direction * self._rng.uniform(0.0, self.bound)


def gust_acceleration(disturbance: DisturbanceConfig, vehicle: int, t_s: float) -> np.ndarray:
    """The gusts' part of ξ̇ for ``vehicle`` at time ``t_s`` (held over the step that starts then)."""
    w = np.zeros(NX)
    for g in disturbance.gusts:
        if g.vehicle == vehicle and g.t0_s <= t_s < g.t0_s + g.duration_s:
            w[list(VEL)] += g.accel_mps2
    return w


class SimPlant:
    """All vehicles of a run, integrated with RK4 and zero-order-hold thrust and disturbance.

    The vehicles are integrated together: :func:`plant.model.rk4_step` takes a (12, n) batch as it takes one
    state, so a step costs one pass of NumPy calls for the formation, not one per vehicle.
    """

    def __init__(self, cfg: PlantConfig) -> None:
        self.cfg = cfg
        self.ids = [v.id for v in cfg.vehicles]
        self._x = np.array([v.initial_state for v in cfg.vehicles], dtype=float)  # (n, 12), rows in id order
        self._dist = [Disturbance(cfg.disturbance.bound, cfg.seed, i) for i in self.ids]

    def states(self) -> dict[int, np.ndarray]:
        """The current state of every vehicle."""
        return {i: x.copy() for i, x in zip(self.ids, self._x, strict=True)}

    def command(self, vehicle: int, k: int, thrust: np.ndarray, prediction: np.ndarray, t0: float) -> None:
        """Nothing at once: the thrusts are integrated over the step by :meth:`apply`."""

    def apply(self, k: int, thrusts: dict[int, np.ndarray]) -> None:
        """Integrate every vehicle over [k, k+1)."""
        cfg = self.cfg
        w = np.array([d.draw() + gust_acceleration(cfg.disturbance, i, k * cfg.dt_s)
                      for i, d in zip(self.ids, self._dist, strict=True)])
        f = np.array([np.asarray(thrusts[i], dtype=float) for i in self.ids])
        self._x = rk4_step(self._x.T, f.T, cfg.airframe, cfg.dt_s, cfg.rk4_substeps, disturbance=w.T).T.copy()

    def measured(self) -> None:
        """The agents measure the truth."""
        return None

    def agent_lost(self, vehicle: int) -> None:
        """Nothing: the vehicle holds its last control (the node's failsafe acts in realtime)."""

    def finish(self) -> None:
        """Nothing to bring down."""

    def counters(self) -> dict[str, int]:
        """None."""
        return {}

    def close(self) -> None:
        """Nothing to release."""
