"""The simulator's end of PX4's ``simulator_mavlink`` link (what Gazebo Classic's plugin is to PX4), over pymavlink.

PX4 SITL instance n connects as a TCP client to port 4560 + n; the simulator sends ``HIL_SENSOR`` (and
``HIL_GPS``) stamped with simulated ``time_usec``, PX4 sets its clock to the stamp
(lockstep) and answers each sensor message with ``HIL_ACTUATOR_CONTROLS``. PX4 sends no answer to its first
sensor messages (about 1.2 s of simulated time while its modules start): until the first one arrives the
simulator steps on without waiting; from then on it waits for one answer per sensor message. A PX4 that closes
the link, or does not answer within the timeout (wall clock), is an :class:`AutopilotLost` naming it.
"""

from __future__ import annotations

import logging
import selectors
import socket
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from plant.px4.sensors import GpsFix, ImuSample

log = logging.getLogger(__name__)

SIMULATOR_PORT_0 = 4560  # PX4's px4-rc.mavlinksim: instance n connects to this port + n
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
_ACCEL, _GYRO, _MAG, _BARO = 0b111, 0b111000, 0b111000000, 0b1101000000000  # HIL_SENSOR.fields_updated
_GPS_FIX_3D = 3


class AutopilotLost(RuntimeError):
    """A PX4 instance closed its simulator link or stopped answering (names the vehicle)."""


@dataclass
class Actuators:
    """One ``HIL_ACTUATOR_CONTROLS``: the motor commands (0..1, PX4's ``CA_ROTOR*`` order) and whether PX4 is armed."""

    motors: np.ndarray
    armed: bool
    time_usec: int


class _Connection:
    """One PX4 instance's TCP connection and its MAVLink parser."""

    def __init__(self, vehicle: int, sock: socket.socket) -> None:
        self.vehicle = vehicle
        self.sock = sock
        self.mav = mavlink.MAVLink(None, srcSystem=vehicle, srcComponent=mavlink.MAV_COMP_ID_USER1)
        self.mav.robust_parsing = True
        self.answering = False  # PX4 has answered a sensor message: from now on every one is waited for
        self.sent_us = 0  # the stamp of the newest sensor message sent
        self.latest: Actuators | None = None

    @property
    def waiting(self) -> bool:
        """PX4 answers, and has not answered the newest sensor message yet (it stamps its answer with the time the
        sensors set, so an answer is matched to its sensor message, never counted: a late answer is no answer)."""
        return self.answering and (self.latest is None or self.latest.time_usec < self.sent_us)

    def send(self, msg: mavlink.MAVLink_message) -> None:
        self.sock.sendall(msg.pack(self.mav))

    def read(self) -> bool:
        """Read what arrived; False when PX4 closed the link."""
        try:
            data = self.sock.recv(65536)
        except BlockingIOError:
            return True
        except OSError:
            return False
        if not data:
            return False
        for msg in self.mav.parse_buffer(data) or ():
            if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS:
                self.latest = Actuators(np.array(msg.controls[:4], dtype=float), bool(msg.mode & ARMED),
                                        int(msg.time_usec))
                self.answering = True
        return True


class SimulatorServer:
    """The simulator links of every vehicle of a run (one listening port per PX4 instance).

    Args:
        ports: vehicle id → TCP port its PX4 instance connects to.
        host: the address to listen on (127.0.0.1; every interface in a container network).
    """

    def __init__(self, ports: dict[int, int], host: str = "127.0.0.1") -> None:
        self.ports = dict(ports)
        self._listeners: dict[int, socket.socket] = {}
        self._links: dict[int, _Connection] = {}
        self._selector = selectors.DefaultSelector()
        try:
            for vehicle, port in self.ports.items():
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                s.bind((host, port))
                s.listen(1)
                s.setblocking(False)
                self._listeners[vehicle] = s
        except OSError:
            self.close()
            raise

    @property
    def connected(self) -> set[int]:
        """The vehicles whose PX4 has connected."""
        return set(self._links)

    def accept(self, wait_s: float) -> set[int]:
        """Accept the PX4 instances that connect within ``wait_s``; returns the vehicles still missing."""
        deadline = time.monotonic() + wait_s
        sel = selectors.DefaultSelector()
        for v in self._listeners:
            if v not in self._links:
                sel.register(self._listeners[v], selectors.EVENT_READ, v)
        while len(self._links) < len(self._listeners) and (remaining := deadline - time.monotonic()) > 0:
            for key, _ in sel.select(remaining):
                conn, _addr = key.fileobj.accept()  # type: ignore[union-attr]
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                conn.setblocking(False)
                link = _Connection(key.data, conn)
                self._links[key.data] = link
                self._selector.register(conn, selectors.EVENT_READ, link)
                sel.unregister(key.fileobj)
                log.info("simulator: vehicle %d's PX4 connected on port %d", key.data, self.ports[key.data])
        sel.close()
        return {v for v in self._listeners if v not in self._links}

    def send_sensors(self, time_usec: int, samples: dict[int, ImuSample]) -> None:
        """One ``HIL_SENSOR`` to every vehicle's PX4."""
        for vehicle, s in samples.items():
            link = self._links[vehicle]
            fields = _ACCEL | _GYRO
            mag = (0.0, 0.0, 0.0)
            pressure, pressure_alt = 0.0, 0.0
            if s.mag is not None:
                fields |= _MAG
                mag = tuple(float(m) for m in s.mag)
            if s.pressure_hpa is not None:
                fields |= _BARO
                pressure, pressure_alt = s.pressure_hpa, float(s.pressure_alt_m or 0.0)
            a, g = s.accel, s.gyro
            self._send(link, mavlink.MAVLink_hil_sensor_message(
                time_usec, float(a[0]), float(a[1]), float(a[2]), float(g[0]), float(g[1]), float(g[2]), *mag,
                pressure, 0.0, pressure_alt, s.temperature_c, fields, 0))
            link.sent_us = time_usec

    def send_gps(self, time_usec: int, fixes: dict[int, GpsFix]) -> None:
        """One ``HIL_GPS`` to every vehicle's PX4 (velocities in cm/s, accuracies in cm)."""
        for vehicle, f in fixes.items():
            vn, ve, vd = (int(round(100 * v)) for v in f.vel_ned)
            speed = int(round(100 * float(np.hypot(f.vel_ned[0], f.vel_ned[1]))))
            self._send(self._links[vehicle], mavlink.MAVLink_hil_gps_message(
                time_usec, _GPS_FIX_3D, int(round(f.lat_deg * 1e7)), int(round(f.lon_deg * 1e7)),
                int(round(f.alt_m * 1000)), max(int(round(100 * f.eph_m)), 1), max(int(round(100 * f.epv_m)), 1),
                speed, vn, ve, vd, 65535, 16, 0, 0))

    def _send(self, link: _Connection, msg: mavlink.MAVLink_message) -> None:
        try:
            link.send(msg)
        except OSError as exc:
            raise AutopilotLost(f"vehicle {link.vehicle}'s PX4 (simulator port {self.ports[link.vehicle]}) closed "
                                f"its link: {exc}") from None

    def actuators(self, timeout_s: float, vehicles: Iterable[int] | None = None) -> dict[int, Actuators | None]:
        """Wait until every answering PX4 has answered every sensor message sent (wall clock, bounded).

        Returns:
            vehicle → its newest actuator message (None before its first).

        Raises:
            AutopilotLost: a PX4 closed its link, or did not answer within ``timeout_s``.
        """
        chosen = list(self._links) if vehicles is None else list(vehicles)
        deadline = time.monotonic() + timeout_s
        self.drain()  # the answer to the first sensor message may be in already: from then on each one is waited for
        while True:
            waiting = [v for v in chosen if self._links[v].waiting]
            if not waiting:
                break
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                names = ", ".join(f"vehicle {v} (simulator port {self.ports[v]})" for v in waiting)
                raise AutopilotLost(f"{names}: PX4 did not answer its sensors within {timeout_s:.1f} s "
                                    f"(px4.autopilot_timeout_s): the autopilot stopped answering")
            for key, _ in self._selector.select(remaining):
                link: _Connection = key.data
                if not link.read():
                    raise AutopilotLost(f"vehicle {link.vehicle}'s PX4 (simulator port {self.ports[link.vehicle]}) "
                                        f"closed its simulator link: the autopilot ended")
        return {v: self._links[v].latest for v in chosen}

    def drain(self) -> None:
        """Read whatever has arrived, without waiting."""
        for key, _ in self._selector.select(0):
            link: _Connection = key.data
            if not link.read():
                raise AutopilotLost(f"vehicle {link.vehicle}'s PX4 (simulator port {self.ports[link.vehicle]}) "
                                    f"closed its simulator link: the autopilot ended")

    def close(self, vehicles: Sequence[int] | None = None) -> None:
        """Close the links (of ``vehicles``, else all) and the listening sockets."""
        for v in list(self._links) if vehicles is None else vehicles:
            link = self._links.pop(v, None)
            if link is not None:
                self._selector.unregister(link.sock)
                link.sock.close()
        if vehicles is None:
            for s in self._listeners.values():
                s.close()
            self._listeners.clear()
            self._selector.close()
