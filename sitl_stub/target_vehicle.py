"""``sitl-stub --target-vehicle SYSID``: the mission's ``[target]`` flown as a second autopilot.

The target vehicle sends, as a PX4 vehicle's onboard link would, from its own UDP socket to
127.0.0.1:``TARGET_PORT`` + the port offset: HEARTBEAT (1 Hz, quadrotor, PX4, armed, OFFBOARD),
GPS_GLOBAL_ORIGIN (1 Hz, its EKF origin: the ground under its start point), GLOBAL_POSITION_INT and
LOCAL_POSITION_NED (20 Hz each), all from :func:`swarmgcs.scenario.targets.target_state` on the
stub's world clock, the same path the stub publishes as ``target/truth``. It lets the ground
station's ``[target] source = "mavlink"`` be flown end to end without PX4 (docs/targets.md).
"""

from __future__ import annotations

import logging
import socket
from typing import TYPE_CHECKING

import numpy as np
import pymap3d
from pymavlink.dialects.v20 import common as mavlink2

from sitl_stub.wire import encode_v2
from sitl_stub.world import GeoOrigin

if TYPE_CHECKING:
    from swarmgcs.config import Target

__all__ = ["TARGET_PORT", "TargetVehicle"]

TARGET_PORT = 14560
"""Where the target vehicle sends (plus the stub's port offset): beside PX4's 14540..14549."""

log = logging.getLogger("sitl_stub.target_vehicle")

_RATE_HZ = 20.0


class TargetVehicle:
    """A world-clock hook: the target's telemetry as MAVLink from system ``sysid``."""

    def __init__(self, target: Target, sysid: int, origin: GeoOrigin, *, port_offset: int = 0,
                 rate_hz: float = 250.0) -> None:
        from swarmgcs.scenario.targets import target_state

        self._state = target_state
        self.target = target
        self.sysid = sysid
        self.origin = origin
        self.remote = ("127.0.0.1", TARGET_PORT + port_offset)
        self.mav = mavlink2.MAVLink(None, sysid, 1)
        p0 = np.asarray(target_state(target, 0.0)[0], dtype=float)
        lat, lon, alt = pymap3d.enu2geodetic(p0[0], p0[1], 0.0, origin.lat_deg, origin.lon_deg, origin.alt_m)
        self.home_geo = (float(lat), float(lon), float(alt))
        self.home_enu = np.array([p0[0], p0[1], 0.0])
        self._every = max(1, round(rate_hz / _RATE_HZ))
        self._slow_every = max(1, round(rate_hz))
        self.sock: socket.socket | None = None
        self.sent = 0

    def open(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setblocking(False)
        s.bind(("127.0.0.1", 0))
        self.sock = s

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def _send(self, msg: mavlink2.MAVLink_message) -> None:
        if self.sock is None:
            return
        try:
            self.sock.sendto(encode_v2(self.mav, msg), self.remote)
            self.sent += 1
        except OSError:  # nobody listening (ICMP unreachable) or a full buffer: dropped, as UDP is
            pass
        self.mav.seq = (self.mav.seq + 1) % 256

    def on_tick(self, t_s: float, dt_s: float, tick: int) -> None:
        if tick % self._every:
            return
        ms = int(t_s * 1000) & 0xFFFFFFFF
        if tick % self._slow_every == 0:
            self._send(mavlink2.MAVLink_heartbeat_message(2, 12, 128 | 1 | 4 | 8 | 16, (6 << 16), 4, 3))
            la, lo, al = self.home_geo
            self._send(mavlink2.MAVLink_gps_global_origin_message(round(la * 1e7), round(lo * 1e7), round(al * 1000),
                                                                  int(t_s * 1e6)))
        p, v, _ = (np.asarray(x, dtype=float) for x in self._state(self.target, t_s))
        o = self.origin
        lat, lon, alt = pymap3d.enu2geodetic(p[0], p[1], p[2], o.lat_deg, o.lon_deg, o.alt_m)
        self._send(mavlink2.MAVLink_global_position_int_message(
            ms, round(float(lat) * 1e7), round(float(lon) * 1e7), round(float(alt) * 1000),
            round((p[2] - self.home_enu[2]) * 1000), round(v[1] * 100), round(v[0] * 100), round(-v[2] * 100), 0))
        rel = p - self.home_enu  # local NED of its EKF origin (the ground under its start point)
        self._send(mavlink2.MAVLink_local_position_ned_message(
            ms, float(rel[1]), float(rel[0]), float(-rel[2]), float(v[1]), float(v[0]), float(-v[2])))
