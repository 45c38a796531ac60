"""The two PX4 plants and what they share.

- :mod:`plant.px4.hil`: the testbed is PX4's simulator (``simulator_mavlink``, lockstep): PX4 flies the airframe the
  MPC plans with, on the testbed's clock, with the sensors of :mod:`plant.px4.sensors`.
- :mod:`plant.px4.sih`: PX4's own SIH physics on the wall clock (its vehicle, not Table 1's).
- shared: :mod:`plant.px4.link` (MAVSDK), :mod:`plant.px4.frames` (ENU/NED, setpoints), :mod:`plant.px4.params`
  (addresses, the PX4 parameter files ``hil_params.toml`` and ``sih_params.toml``).
"""
