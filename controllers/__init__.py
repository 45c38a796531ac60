"""The one module a controller's author imports: ``from controllers import Controller, Context, Output``.

The interface is :mod:`controllers.api` (reference: ``docs/controllers.md``); :mod:`controllers.attitude`
turns a desired acceleration into motor thrusts; :mod:`controllers.loader` finds a scenario's ``kind``.
"""

from controllers.api import Account, Broadcast, Context, Controller, ControllerError, Neighbour, Output, Plan
from controllers.attitude import AttitudeGains, thrusts_for_acceleration
from controllers.formation import leader_reference, offset_in_frame

__all__ = ["Account", "AttitudeGains", "Broadcast", "Context", "Controller", "ControllerError", "Neighbour",
           "Output", "Plan", "leader_reference", "offset_in_frame", "thrusts_for_acceleration"]
