"""The MAVSDK side both PX4 plants share: the error they raise, waiting on telemetry, and MAVSDK's own log.

MAVSDK 4.x
    Since 4.0 the ``mavsdk`` package is the native binding (ctypes over the C++ library): there is no
    ``mavsdk_server`` process and no ``System(mavsdk_server_address, port)``; a ``Mavsdk`` instance gets a
    connection and hands out the systems it discovers, and every plugin is built from a system (sync:
    ``Telemetry(system)``, callbacks on MAVSDK's threads; async: ``TelemetryAsync(system)``). Code written for
    ``mavsdk`` < 4 does not run against these modules and vice versa.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator, Callable
from typing import Any, TypeVar

T = TypeVar("T")


class Px4Error(RuntimeError):
    """PX4 SITL could not be reached, prepared or commanded (names the vehicle and what failed)."""


async def discover_autopilot(mavsdk: Any) -> Any:
    """Wait for a connected autopilot on this ``Mavsdk`` instance (unbounded: the caller bounds it).

    Waits on ``on_new_system()`` rather than ``Mavsdk.first_autopilot()``: in mavsdk 4.1.0, cancelling a
    pending ``first_autopilot()`` (one vehicle failed, the others' waits are cancelled) can make its timeout
    callback run into a released ctypes trampoline; that crashed the process here (SIGSEGV).
    """
    changed = asyncio.Event()

    async def watch() -> None:
        async for _ in mavsdk.on_new_system():
            changed.set()

    watcher = asyncio.ensure_future(watch())
    try:
        await asyncio.sleep(0)  # one turn of the loop, not a timed wait: the watcher subscribes first
        while True:
            for system in await mavsdk.get_systems():
                if await system.has_autopilot() and await system.is_connected():
                    return system
            await changed.wait()
            changed.clear()
    finally:
        watcher.cancel()
        await asyncio.gather(watcher, return_exceptions=True)


async def first(stream: AsyncIterator[T], pred: Callable[[T], bool], remaining_s: float, timeout_s: float,
                 what: str) -> T:
    """Wait for the first sample of ``stream`` that satisfies ``pred``.

    Args:
        stream: a telemetry subscription.
        pred: the condition.
        remaining_s: how long to wait (s).
        timeout_s: the configured bound the message names (s).
        what: what is awaited, for the message.

    Raises:
        Px4Error: no sample did within ``remaining_s``, or the stream ended.
    """
    last: T | None = None
    try:
        async with asyncio.timeout(remaining_s):
            async for sample in stream:
                last = sample
                if pred(sample):
                    return sample
    except TimeoutError:
        raise Px4Error(f"{what} within {timeout_s:.1f} s (last sample: {_describe(last)})") from None
    finally:
        aclose = getattr(stream, "aclose", None)
        if aclose is not None:
            await aclose()
    raise Px4Error(f"{what}: the telemetry stream ended")


def describe_health(h: object) -> str:
    names = ("is_gyrometer_calibration_ok", "is_accelerometer_calibration_ok",
             "is_magnetometer_calibration_ok", "is_local_position_ok", "is_global_position_ok",
             "is_home_position_ok", "is_armable")
    return ", ".join(f"{n.removeprefix('is_')}={getattr(h, n, '?')}" for n in names)


def _describe(sample: object) -> str:
    if sample is None:
        return "none"
    if hasattr(sample, "is_armable"):
        return describe_health(sample)
    return repr(vars(sample)) if hasattr(sample, "__dict__") else repr(sample)


_LEVELS = {0: logging.DEBUG, 1: logging.INFO, 2: logging.WARNING, 3: logging.ERROR}
_mavsdk_log = logging.getLogger("mavsdk")
_log_routes = [0]


def route_mavsdk_log() -> None:
    """Send the MAVSDK library's own log lines to the ``mavsdk`` logger instead of stdout."""
    from mavsdk.logging import log_subscribe

    def forward(level: int, message: str, _file: str | None, _line: int) -> bool:
        _mavsdk_log.log(_LEVELS.get(int(level), logging.INFO), "%s", message)
        return True  # handled: MAVSDK does not print it too

    if _log_routes[0] == 0:
        log_subscribe(forward)
    _log_routes[0] += 1


def unroute_mavsdk_log() -> None:
    from mavsdk.logging import log_unsubscribe

    _log_routes[0] -= 1
    if _log_routes[0] == 0:
        log_unsubscribe()

