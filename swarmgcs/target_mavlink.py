"""``[target] source = "mavlink"``: the target is a MAVLink system (docs/targets.md).

``target.url`` is where its messages arrive (``udpin://0.0.0.0:14560``, ``serial:///dev/ttyUSB0:57600``,
…); ``target.message`` says what it sends:

- ``"position"`` (default): a vehicle's own GLOBAL_POSITION_INT and LOCAL_POSITION_NED (the latter
  mapped through its EKF origin, GPS_GLOBAL_ORIGIN / HOME_POSITION) from ``target.sysid``;
- ``"follow_target"``: FOLLOW_TARGET (#144) as QGroundControl's follow-me sends it (position bit of
  ``est_capabilities`` required; velocity used when its bit is set); from ``target.sysid`` if given;
- ``"adsb"``: ADSB_VEHICLE of ``target.icao_address`` (latitude/longitude and altitude valid flags
  required; velocity from heading and horizontal speed when both flags are valid), its age from
  ``tslc``; other aircraft are counted, never used.

Position and velocity go to a constant-acceleration Kalman filter (the white-jerk model of
:func:`swarmgcs.estimation.ca_matrices`, ``estimation.jerk_psd``), which also estimates the
acceleration. The MAVLink boundary's rules apply (docs/mavlink_boundary.md): undecodable frames are
counted by the codec; the sender's address is pinned by its first accepted frame (frames from
elsewhere dropped, ``address``); other system ids dropped (``sysid``); every sample passes the
plausibility gate (:class:`~swarmgcs.mavlink.plausibility.TelemetryGate`: ``non_finite``,
``out_of_range``, ``time_backwards``, ``time_forward``, ``jump``, ``velocity_jump``). Each drop is
counted by message and reason; one ``target_rejected`` event per episode. A target with no accepted
sample for ``sensing.coast_s`` is stale: the capture loop holds (``target_lost``).
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any, Self

import numpy as np
import pymap3d

from swarmgcs import schema
from swarmgcs.config import Mission
from swarmgcs.estimation import ca_matrices
from swarmgcs.frames import Geodetic, LocalFrame
from swarmgcs.mavlink.codec import MavlinkCodec
from swarmgcs.mavlink.plausibility import PlausibilityLimits, TelemetryGate
from swarmgcs.mavlink.transport import Address, Transport, TransportClosed, open_transport, parse_url

__all__ = ["CaFilter", "MavlinkTarget"]

log = logging.getLogger("swarmgcs.target.mavlink")

_FT_POS, _FT_VEL = 0x1, 0x2  # FOLLOW_TARGET est_capabilities
_ADSB_LATLON, _ADSB_ALT, _ADSB_HEADING, _ADSB_VELOCITY, _ADSB_VVEL = 0x1, 0x2, 0x4, 0x8, 0x80
_SIGMA_POS_M = 0.3  # measurement noise of a GNSS position report
_SIGMA_VEL_M_S = 0.1
_SIGMA_POS_ADSB_M = 10.0  # ADS-B positions are coarser (NACp 8-9: < 30 m)
_SIGMA_VEL_ADSB_M_S = 1.0
_MAX_TSLC_S = 30.0


class CaFilter:
    """Constant-acceleration Kalman filter, state [p, v, a] (mission ENU), times in seconds."""

    def __init__(self, q: float, init_vel_sigma_m_s: float = 3.0, init_acc_sigma_m_s2: float = 1.0) -> None:
        self.q = q
        self._sv, self._sa = init_vel_sigma_m_s, init_acc_sigma_m_s2
        self.x: np.ndarray | None = None
        self.P = np.zeros((9, 9))
        self.t = 0.0

    def update(self, t: float, pos: np.ndarray, vel: np.ndarray | None, sig_p: float, sig_v: float) -> None:
        if self.x is None:
            self.x = np.zeros(9)
            self.x[0:3] = pos
            if vel is not None:
                self.x[3:6] = vel
            self.P = np.diag([sig_p**2] * 3 + [(sig_v if vel is not None else self._sv) ** 2] * 3 + [self._sa**2] * 3)
            self.t = t
            return
        dt = max(t - self.t, 0.0)
        if dt > 0:
            F, Q = ca_matrices(dt, self.q)
            self.x = F @ self.x
            self.P = F @ self.P @ F.T + Q
            self.t = t
        H = np.zeros((6 if vel is not None else 3, 9))
        H[0:3, 0:3] = np.eye(3)
        y = pos
        R = np.eye(3) * sig_p**2
        if vel is not None:
            H[3:6, 3:6] = np.eye(3)
            y = np.concatenate([pos, vel])
            R = np.diag([sig_p**2] * 3 + [sig_v**2] * 3)
        S = H @ self.P @ H.T + R
        K = np.linalg.solve(S, H @ self.P).T
        self.x = self.x + K @ (y - H @ self.x)
        self.P = (np.eye(9) - K @ H) @ self.P
        self.P = 0.5 * (self.P + self.P.T)

    def predict(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        if self.x is None:
            return None
        x = self.x
        dt = t - self.t
        if dt > 0:
            x = ca_matrices(dt, self.q)[0] @ x
        return x[0:3].copy(), x[3:6].copy(), x[6:9].copy()


class MavlinkTarget:
    """The target from a MAVLink system on ``target.url`` (an async context manager; :meth:`run`
    receives until cancelled)."""

    kind = "mavlink"

    def __init__(self, mission: Mission, *, speed: float = 1.0,
                 on_event: Callable[[str, int, dict[str, Any]], None] | None = None,
                 limits: PlausibilityLimits | None = None) -> None:
        t = mission.target
        assert t.url is not None
        self.mission = mission
        self.url = t.url
        self.sysid = t.sysid
        self.message = t.message
        self.icao = t.icao_address
        self.speed = speed
        self._on_event = on_event or (lambda kind, vid, d: None)
        o = mission.origin
        self._mission_origin = Geodetic(o.lat_deg, o.lon_deg, o.alt_m)
        self.gate = TelemetryGate(limits or PlausibilityLimits())
        self.filter = CaFilter(mission.estimation.jerk_psd, mission.estimation.init_vel_sigma_m_s,
                               mission.estimation.init_acc_sigma_m_s2)
        self.codec = MavlinkCodec(245, 190)
        self.transport: Transport | None = None
        self.pinned: Address | None = None
        self.frame: LocalFrame | None = None  # the target vehicle's EKF origin in the mission frame
        self.accepted: collections.Counter[str] = collections.Counter()
        self.rejected: collections.Counter[str] = collections.Counter()
        self.other_aircraft = 0  # ADSB_VEHICLE of other ICAO addresses
        self.last_accept_s: float | None = None  # monotonic
        self._episode = False  # inside a run of rejections (one event per episode)
        self._t0 = time.monotonic()

    # ------------------------------------------------------------------ lifecycle
    async def __aenter__(self) -> Self:
        self.transport = await open_transport(parse_url(self.url))
        log.info("target link %s open (local %s)", self.url, self.transport.local_address)
        return self

    async def __aexit__(self, et: type[BaseException] | None, e: BaseException | None,
                        tb: TracebackType | None) -> None:
        if self.transport is not None:
            await self.transport.aclose()

    async def run(self) -> None:
        tr = self.transport
        if tr is None:
            raise RuntimeError("target link not open")
        try:
            while True:
                batch = await tr.recv_batch(32, timeout_s=1.0)
                now = time.monotonic()
                for data, addr in batch:
                    for msg in self.codec.decode(data, datagram=tr.datagram):
                        self.feed(msg, addr, now)
                if len(batch) == 32:
                    await asyncio.sleep(0)
        except TransportClosed as err:
            log.error("target link %s closed: %s", self.url, err)
            await asyncio.Event().wait()  # stale from now on: the capture loop holds

    # ------------------------------------------------------------------ the source API
    def now(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        last = self.last_accept_s
        if last is None or (time.monotonic() - last) * self.speed > self.mission.sensing.coast_s:
            return None
        return self.filter.predict(self._sim(time.monotonic()))

    def truth(self) -> schema.TargetTruth | None:
        return None

    def describe(self) -> str:
        who = {"position": f"sysid {self.sysid} GLOBAL_POSITION_INT / LOCAL_POSITION_NED",
               "follow_target": "FOLLOW_TARGET" + (f" from sysid {self.sysid}" if self.sysid else ""),
               "adsb": f"ADSB_VEHICLE ICAO {self.icao:06X}" if self.icao is not None else "ADSB_VEHICLE"}[self.message]
        return f"target: source \"mavlink\", {who} on {self.url}"

    def missing(self) -> str:
        head = f"no target: source \"mavlink\", {self.describe().split(', ', 1)[1]}"
        if self.last_accept_s is None:
            rej = sum(self.rejected.values())
            bad = self.codec.stats.rx_bad
            what = "nothing accepted" + (f" ({rej} rejected: {dict(self.rejected)})" if rej else "")
            if bad:
                what += f", {bad} undecodable frames"
            return f"{head}: {what}"
        age = (time.monotonic() - self.last_accept_s) * self.speed
        return f"{head}: last sample {age:.1f} s old (sensing.coast_s = {self.mission.sensing.coast_s:g} s)"

    def summary(self) -> dict[str, Any]:
        return {"source": "mavlink", "url": self.url, "message": self.message, "accepted": dict(self.accepted),
                "rejected": dict(self.rejected), "bad_frames": self.codec.stats.rx_bad,
                "other_aircraft": self.other_aircraft}

    # ------------------------------------------------------------------ input
    def _sim(self, mono_s: float) -> float:
        return (mono_s - self._t0) * self.speed

    def _reject(self, mtype: str, reason: str) -> None:
        self.rejected[f"{mtype}:{reason}"] += 1
        if not self._episode:
            self._episode = True
            log.warning("target: %s dropped (%s)", mtype, reason)
            self._on_event("target_rejected", -1, {"message": mtype, "reason": reason,
                                                   "count": sum(self.rejected.values())})

    def _accept(self, mtype: str, rx_s: float, pos_enu: np.ndarray, vel_enu: np.ndarray | None,
                sig_p: float, sig_v: float, age_s: float = 0.0) -> None:
        self._episode = False
        self.accepted[mtype] += 1
        self.filter.update(self._sim(rx_s) - age_s * self.speed, pos_enu, vel_enu, sig_p, sig_v)
        self.last_accept_s = rx_s - age_s

    def _geo_to_enu(self, lat: float, lon: float, alt: float) -> np.ndarray:
        o = self._mission_origin
        e, n, u = pymap3d.geodetic2enu(lat, lon, alt, o.lat_deg, o.lon_deg, o.alt_m)
        return np.array([float(e), float(n), float(u)])

    def feed(self, msg: Any, addr: Address | None, rx_s: float) -> None:
        """One decoded message (hostile until checked)."""
        mtype = msg.get_type()
        if mtype not in _HANDLED:
            return
        sysid = int(msg.get_srcSystem())
        if self.sysid is not None and sysid != self.sysid:
            self._reject(mtype, "sysid")
            return
        if self.message == "adsb" and mtype == "ADSB_VEHICLE" and int(msg.ICAO_address) != self.icao:
            self.other_aircraft += 1  # another aircraft: not a rejection, never pinned
            return
        if self.pinned is not None and addr is not None and addr != self.pinned:
            self._reject(mtype, "address")
            return
        try:
            ok = _HANDLED[mtype](self, msg, rx_s)
        except (ValueError, TypeError, OverflowError):
            self._reject(mtype, "malformed")
            return
        if ok and self.pinned is None and addr is not None:
            self.pinned = addr
            log.info("target %s pinned at %s", self.url, addr)

    def _on_global(self, m: Any, rx: float) -> bool:
        if self.message != "position":
            return False
        lat, lon, alt = int(m.lat) * 1e-7, int(m.lon) * 1e-7, int(m.alt) / 1000.0
        vel_ned = (int(m.vx) / 100.0, int(m.vy) / 100.0, int(m.vz) / 100.0)
        why = self.gate.check_global_position(int(m.time_boot_ms), lat, lon, alt, int(m.relative_alt) / 1000.0,
                                              vel_ned, rx)
        if why is not None:
            self._reject("GLOBAL_POSITION_INT", why)
            return False
        self._accept("GLOBAL_POSITION_INT", rx, self._geo_to_enu(lat, lon, alt), _ned_to_enu(vel_ned),
                     _SIGMA_POS_M, _SIGMA_VEL_M_S)
        return True

    def _on_local(self, m: Any, rx: float) -> bool:
        if self.message != "position" or self.frame is None:
            return False  # no origin yet: GLOBAL_POSITION_INT carries the target until one arrives
        pos = (float(m.x), float(m.y), float(m.z))
        vel = (float(m.vx), float(m.vy), float(m.vz))
        why = self.gate.check_local_position(int(m.time_boot_ms), pos, vel, rx)
        if why is not None:
            self._reject("LOCAL_POSITION_NED", why)
            return False
        self._accept("LOCAL_POSITION_NED", rx, self.frame.pos_to_enu(np.array(pos)),
                     self.frame.vec_to_enu(np.array(vel)), _SIGMA_POS_M, _SIGMA_VEL_M_S)
        return True

    def _on_origin(self, m: Any, rx: float) -> bool:
        if self.message != "position":
            return False
        lat, lon, alt = int(m.latitude) * 1e-7, int(m.longitude) * 1e-7, int(m.altitude) / 1000.0
        why = self.gate.check_origin(lat, lon, alt)
        if why is not None:
            self._reject(m.get_type(), why)
            return False
        if m.get_type() == "HOME_POSITION" and self.frame is not None:
            return True  # GPS_GLOBAL_ORIGIN (the EKF origin) wins; home only stands in for it
        self.frame = LocalFrame.from_origins(Geodetic(lat, lon, alt), self._mission_origin)
        return True

    def _on_follow(self, m: Any, rx: float) -> bool:
        if self.message != "follow_target":
            return False
        caps = int(m.est_capabilities)
        if not caps & _FT_POS:
            self._reject("FOLLOW_TARGET", "no_position")
            return False
        lat, lon, alt = int(m.lat) * 1e-7, int(m.lon) * 1e-7, float(m.alt)
        v = [float(x) for x in m.vel]
        has_vel = bool(caps & _FT_VEL)
        vel_ned = (v[0], v[1], v[2]) if has_vel else (0.0, 0.0, 0.0)
        t_ms = int(m.timestamp)
        if not 0 <= t_ms < 2**53:
            self._reject("FOLLOW_TARGET", "out_of_range")
            return False
        why = self.gate.check_global_position(t_ms, lat, lon, alt, 0.0, vel_ned, rx)
        if why is None and not all(math.isfinite(float(x)) for x in m.acc):
            why = "non_finite"
        if why is not None:
            self._reject("FOLLOW_TARGET", why)
            return False
        self._accept("FOLLOW_TARGET", rx, self._geo_to_enu(lat, lon, alt),
                     _ned_to_enu(vel_ned) if has_vel else None, _SIGMA_POS_M, _SIGMA_VEL_M_S)
        return True

    def _on_adsb(self, m: Any, rx: float) -> bool:
        if self.message != "adsb":
            return False
        flags = int(m.flags)
        if not (flags & _ADSB_LATLON and flags & _ADSB_ALT):
            self._reject("ADSB_VEHICLE", "no_position")
            return False
        tslc = int(m.tslc)
        if tslc > _MAX_TSLC_S:
            self._reject("ADSB_VEHICLE", "stale")
            return False
        lat, lon, alt = int(m.lat) * 1e-7, int(m.lon) * 1e-7, int(m.altitude) / 1000.0
        vel_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
        has_vel = bool(flags & _ADSB_HEADING and flags & _ADSB_VELOCITY)
        if has_vel:
            hdg = math.radians(int(m.heading) / 100.0)
            if not 0.0 <= hdg < 2 * math.pi + 1e-9:
                self._reject("ADSB_VEHICLE", "out_of_range")
                return False
            hv = int(m.hor_velocity) / 100.0
            vz = -int(m.ver_velocity) / 100.0 if flags & _ADSB_VVEL else 0.0
            vel_ned = (hv * math.cos(hdg), hv * math.sin(hdg), vz)
        t_ms = int((rx - self._t0 - tslc) * 1000.0)
        why = self.gate.check_global_position(max(t_ms, 0), lat, lon, alt, 0.0, vel_ned, rx - tslc)
        if why is not None:
            self._reject("ADSB_VEHICLE", why)
            return False
        self._accept("ADSB_VEHICLE", rx, self._geo_to_enu(lat, lon, alt), _ned_to_enu(vel_ned) if has_vel else None,
                     _SIGMA_POS_ADSB_M, _SIGMA_VEL_ADSB_M_S, age_s=float(tslc))
        return True


def _ned_to_enu(v: tuple[float, float, float]) -> np.ndarray:
    return np.array([v[1], v[0], -v[2]], dtype=float)


_HANDLED: dict[str, Callable[[MavlinkTarget, Any, float], bool]] = {
    "GLOBAL_POSITION_INT": MavlinkTarget._on_global,
    "LOCAL_POSITION_NED": MavlinkTarget._on_local,
    "GPS_GLOBAL_ORIGIN": MavlinkTarget._on_origin,
    "HOME_POSITION": MavlinkTarget._on_origin,
    "FOLLOW_TARGET": MavlinkTarget._on_follow,
    "ADSB_VEHICLE": MavlinkTarget._on_adsb,
}
