"""Telemetry plausibility gate: the one place where received vehicle telemetry is judged.

Everything a vehicle link turns into state (and so everything the control law and the setpoints
are computed from) passes :meth:`TelemetryGate.check` first. A sample is dropped, with a reason,
when

- a field is not finite (``non_finite``), or outside what the message can mean
  (``out_of_range``: latitude beyond ±90°, a local position farther than ``max_range_m``, a speed
  beyond ``max_speed_m_s``, a system_status that does not exist, …);
- its vehicle timestamp (``time_boot_ms``) is older than the last accepted one (``time_backwards``),
  or ahead of it by more than the receive clock allows (``time_forward``: vehicle Δt beyond
  ``max_time_rate``·(receive Δt) + ``time_slack_s``; a future-stamped sample would otherwise
  make every genuine one after it look old);
- it is farther from the last accepted sample than the airframe can fly in the time between them
  (``jump``: ``|Δp| > v_max·Δt + pos_slack_m``; ``velocity_jump``: ``|Δv| > a_max·Δt + vel_slack_m_s``
  while the speed grew by more than ``vel_slack_m_s``: an abrupt stop, as at touchdown, is physics);
- a HEARTBEAT changes the vehicle's MAV_TYPE or autopilot (``identity``).

Times are the vehicle's own (``time_boot_ms``), so the bounds hold whatever the simulator's speed
factor. A run of at least ``reanchor_samples`` consecutive rejected samples that are consistent
with each other, span at least ``reanchor_after_s`` of vehicle time and have no accepted (nor
non-finite, nor out-of-range) sample between them becomes the new track (an EKF reset or a
reboot of the real vehicle); samples interleaved with the genuine track never do, since every
accepted sample restarts the run.

Pure: no I/O, no clocks; the state is the last accepted sample per message type.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Final

__all__ = ["GATED_TYPES", "REASONS", "PlausibilityLimits", "TelemetryGate"]

REASONS: Final = ("non_finite", "out_of_range", "time_backwards", "time_forward", "jump", "velocity_jump", "identity")
"""Every reason :meth:`TelemetryGate.check` can give."""

_EARTH_M_PER_DEG: Final = 111_319.49  # metres per degree of latitude (WGS-84 mean, equirectangular)
_MAV_STATE_MAX: Final = 8  # MAV_STATE_FLIGHT_TERMINATION
_GPS_FIX_MAX: Final = 8  # GPS_FIX_TYPE_PPP
_UINT16_MAX: Final = 0xFFFF

Vec = tuple[float, float, float]
MavMessage = Any


@dataclass(frozen=True, slots=True)
class PlausibilityLimits:
    """What the airframe can do (not what it is commanded to do) and what the fields can mean."""

    max_speed_m_s: float = 30.0
    max_accel_m_s2: float = 40.0
    max_range_m: float = 50_000.0
    """Farthest local NED position (and home) from the EKF origin taken as real."""
    min_alt_amsl_m: float = -500.0
    max_alt_amsl_m: float = 12_000.0
    max_rate_rad_s: float = 35.0
    pos_slack_m: float = 1.0
    """Allowed on top of v_max·Δt: estimator noise, quantisation (GLOBAL_POSITION_INT is 1 cm / 1e-7°)."""
    vel_slack_m_s: float = 1.0
    reanchor_samples: int = 5
    reanchor_after_s: float = 0.5
    max_time_rate: float = 20.0
    """Vehicle seconds per receive second a stream may advance (a simulator's speed-up, with margin)."""
    time_slack_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("max_speed_m_s", "max_accel_m_s2", "max_range_m", "max_rate_rad_s", "reanchor_after_s",
                     "max_time_rate", "time_slack_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        for name in ("pos_slack_m", "vel_slack_m_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if not (math.isfinite(self.min_alt_amsl_m) and math.isfinite(self.max_alt_amsl_m)
                and self.min_alt_amsl_m < self.max_alt_amsl_m):
            raise ValueError("min_alt_amsl_m < max_alt_amsl_m, both finite")
        if self.reanchor_samples < 2:
            raise ValueError(f"reanchor_samples must be >= 2, got {self.reanchor_samples}")

    @classmethod
    def for_commanded(cls, max_speed_m_s: float, max_accel_m_s2: float) -> PlausibilityLimits:
        """Limits for a vehicle commanded within (max_speed_m_s, max_accel_m_s2): the airframe can
        exceed its commands (wind, overshoot, a failsafe descent, a fall), so three times each, and
        never under 15 m/s and 20 m/s² (2 g: a free fall is 1 g)."""
        return cls(max_speed_m_s=max(3.0 * max_speed_m_s, 15.0), max_accel_m_s2=max(3.0 * max_accel_m_s2, 20.0))


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


def _norm(a: Vec, b: Vec) -> float:
    return math.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2)


def _speed(v: Vec) -> float:
    return math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)


@dataclass(slots=True)
class _Sample:
    t_ms: int
    pos_m: Vec
    vel_m_s: Vec | None
    rx_t_s: float | None = None


@dataclass(slots=True)
class _Track:
    last: _Sample | None = None
    run: list[_Sample] = field(default_factory=list)
    """Consecutive rejected (finite, in-range) samples consistent with each other."""


def kinematic_reason(prev: _Sample, new: _Sample, lim: PlausibilityLimits) -> str | None:
    """Why ``new`` cannot follow ``prev`` (vehicle times), or None."""
    if new.t_ms < prev.t_ms:
        return "time_backwards"
    dt = (new.t_ms - prev.t_ms) / 1000.0
    if (new.rx_t_s is not None and prev.rx_t_s is not None
            and dt > lim.max_time_rate * max(new.rx_t_s - prev.rx_t_s, 0.0) + lim.time_slack_s):
        return "time_forward"
    if _norm(new.pos_m, prev.pos_m) > lim.max_speed_m_s * dt + lim.pos_slack_m:
        return "jump"
    if (new.vel_m_s is not None and prev.vel_m_s is not None
            and _norm(new.vel_m_s, prev.vel_m_s) > lim.max_accel_m_s2 * dt + lim.vel_slack_m_s
            and _speed(new.vel_m_s) > _speed(prev.vel_m_s) + lim.vel_slack_m_s):
        # an abrupt *stop* is physics (touchdown, a contact), not a forgery: only a speed the
        # airframe could not have gained in dt counts
        return "velocity_jump"
    return None


class TelemetryGate:
    """Per-vehicle plausibility state; :meth:`check` says why a message must be dropped (or None).

    Types it knows are listed in :data:`GATED_TYPES`; any other message passes.
    """

    def __init__(self, limits: PlausibilityLimits | None = None) -> None:
        self.limits = limits or PlausibilityLimits()
        self._tracks: dict[str, _Track] = {}
        self._geo_ref: tuple[float, float] | None = None  # (lat, lon) of the first accepted global fix
        self._identity: tuple[int, int] | None = None
        self.reanchored = 0

    # ------------------------------------------------------------------------------ dispatch
    def check(self, mtype: str, msg: MavMessage, rx_t_s: float | None = None) -> str | None:
        """Why ``msg`` (of type ``mtype``) must be dropped, or None; ``rx_t_s`` is its receive time
        (any monotonic clock, seconds), which bounds how far its vehicle time may advance."""
        fn = _CHECKS.get(mtype)
        return None if fn is None else fn(self, msg, rx_t_s)

    def check_local_position(self, t_ms: int, pos_ned_m: Vec, vel_ned_m_s: Vec,
                             rx_t_s: float | None = None) -> str | None:
        """LOCAL_POSITION_NED: finite, within max_range_m and max_speed_m_s, monotonic, reachable."""
        lim = self.limits
        if not _finite(*pos_ned_m, *vel_ned_m_s):
            return self._broken("LOCAL_POSITION_NED", "non_finite")
        if _speed(pos_ned_m) > lim.max_range_m or _speed(vel_ned_m_s) > lim.max_speed_m_s + lim.vel_slack_m_s:
            return self._broken("LOCAL_POSITION_NED", "out_of_range")
        return self._kinematic("LOCAL_POSITION_NED", _Sample(t_ms, pos_ned_m, vel_ned_m_s, rx_t_s))

    def check_global_position(self, t_ms: int, lat_deg: float, lon_deg: float, alt_amsl_m: float,
                              rel_alt_m: float, vel_ned_m_s: Vec, rx_t_s: float | None = None) -> str | None:
        """GLOBAL_POSITION_INT (already in degrees, metres, m/s)."""
        lim = self.limits
        if not _finite(lat_deg, lon_deg, alt_amsl_m, rel_alt_m, *vel_ned_m_s):
            return self._broken("GLOBAL_POSITION_INT", "non_finite")
        if (abs(lat_deg) > 90.0 or abs(lon_deg) > 180.0
                or not lim.min_alt_amsl_m <= alt_amsl_m <= lim.max_alt_amsl_m
                or abs(rel_alt_m) > lim.max_alt_amsl_m - lim.min_alt_amsl_m
                or _speed(vel_ned_m_s) > lim.max_speed_m_s + lim.vel_slack_m_s):
            return self._broken("GLOBAL_POSITION_INT", "out_of_range")
        ref = self._geo_ref or (lat_deg, lon_deg)
        north = (lat_deg - ref[0]) * _EARTH_M_PER_DEG
        dlon = (lon_deg - ref[1] + 180.0) % 360.0 - 180.0
        east = dlon * _EARTH_M_PER_DEG * math.cos(math.radians(ref[0]))
        reason = self._kinematic("GLOBAL_POSITION_INT", _Sample(t_ms, (north, east, -alt_amsl_m), vel_ned_m_s, rx_t_s))
        if reason is None and self._geo_ref is None:
            self._geo_ref = ref
        return reason

    def check_attitude(self, t_ms: int, roll: float, pitch: float, yaw: float, rates: Vec,
                       rx_t_s: float | None = None) -> str | None:
        lim = self.limits
        if not _finite(roll, pitch, yaw, *rates):
            return self._broken("ATTITUDE", "non_finite")
        slack = 1e-3
        if (abs(roll) > math.pi + slack or abs(pitch) > math.pi / 2 + slack or abs(yaw) > 2 * math.pi + slack
                or _speed(rates) > lim.max_rate_rad_s):
            return self._broken("ATTITUDE", "out_of_range")
        return self._kinematic("ATTITUDE", _Sample(t_ms, (0.0, 0.0, 0.0), None, rx_t_s))

    def check_heartbeat(self, mav_type: int, autopilot: int, system_status: int) -> str | None:
        if not 0 <= system_status <= _MAV_STATE_MAX:
            return "out_of_range"
        ident = (mav_type, autopilot)
        if self._identity is None:
            self._identity = ident
        elif ident != self._identity:
            return "identity"
        return None

    def check_origin(self, lat_deg: float, lon_deg: float, alt_amsl_m: float,
                     pos_ned_m: Vec = (0.0, 0.0, 0.0)) -> str | None:
        """HOME_POSITION / GPS_GLOBAL_ORIGIN: a geodetic point (and, for home, its local NED)."""
        lim = self.limits
        if not _finite(lat_deg, lon_deg, alt_amsl_m, *pos_ned_m):
            return "non_finite"
        if (abs(lat_deg) > 90.0 or abs(lon_deg) > 180.0
                or not lim.min_alt_amsl_m <= alt_amsl_m <= lim.max_alt_amsl_m
                or _speed(pos_ned_m) > lim.max_range_m):
            return "out_of_range"
        return None

    def check_gps_raw(self, fix_type: int, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> str | None:
        lim = self.limits
        if not 0 <= fix_type <= _GPS_FIX_MAX:
            return "out_of_range"
        if fix_type >= 2 and (abs(lat_deg) > 90.0 or abs(lon_deg) > 180.0
                              or not lim.min_alt_amsl_m <= alt_amsl_m <= lim.max_alt_amsl_m):
            return "out_of_range"
        return None

    # -------------------------------------------------------------------------------- state
    def _broken(self, key: str, reason: str) -> str:
        """A sample that cannot be a position at all also ends any run of candidate samples."""
        track = self._tracks.get(key)
        if track is not None:
            track.run.clear()
        return reason

    def _kinematic(self, key: str, new: _Sample) -> str | None:
        track = self._tracks.setdefault(key, _Track())
        if track.last is None:
            track.last = new
            return None
        reason = kinematic_reason(track.last, new, self.limits)
        if reason is None:
            track.last = new
            track.run.clear()
            return None
        # a self-consistent run with nothing accepted in between: the vehicle's own new track?
        if track.run and kinematic_reason(track.run[-1], new, self.limits) is not None:
            track.run.clear()
        if track.run and new.t_ms <= track.run[-1].t_ms:
            track.run.clear()
        track.run.append(new)
        lim = self.limits
        if len(track.run) >= lim.reanchor_samples and (new.t_ms - track.run[0].t_ms) / 1000.0 >= lim.reanchor_after_s:
            track.last = new
            track.run.clear()
            self.reanchored += 1
            return None
        return reason


def _local(g: TelemetryGate, m: MavMessage, rx: float | None) -> str | None:
    return g.check_local_position(int(m.time_boot_ms), (float(m.x), float(m.y), float(m.z)),
                                  (float(m.vx), float(m.vy), float(m.vz)), rx)


def _global(g: TelemetryGate, m: MavMessage, rx: float | None) -> str | None:
    return g.check_global_position(int(m.time_boot_ms), int(m.lat) * 1e-7, int(m.lon) * 1e-7, int(m.alt) / 1000.0,
                                   int(m.relative_alt) / 1000.0,
                                   (int(m.vx) / 100.0, int(m.vy) / 100.0, int(m.vz) / 100.0), rx)


def _attitude(g: TelemetryGate, m: MavMessage, rx: float | None) -> str | None:
    return g.check_attitude(int(m.time_boot_ms), float(m.roll), float(m.pitch), float(m.yaw),
                            (float(m.rollspeed), float(m.pitchspeed), float(m.yawspeed)), rx)


def _heartbeat(g: TelemetryGate, m: MavMessage, rx: float | None) -> str | None:
    return g.check_heartbeat(int(m.type), int(m.autopilot), int(m.system_status))


def _home(g: TelemetryGate, m: MavMessage, rx: float | None) -> str | None:
    return g.check_origin(int(m.latitude) * 1e-7, int(m.longitude) * 1e-7, int(m.altitude) / 1000.0,
                          (float(m.x), float(m.y), float(m.z)))


def _origin(g: TelemetryGate, m: MavMessage, rx: float | None) -> str | None:
    return g.check_origin(int(m.latitude) * 1e-7, int(m.longitude) * 1e-7, int(m.altitude) / 1000.0)


def _gps_raw(g: TelemetryGate, m: MavMessage, rx: float | None) -> str | None:
    return g.check_gps_raw(int(m.fix_type), int(m.lat) * 1e-7, int(m.lon) * 1e-7, int(m.alt) / 1000.0)


_CHECKS: Final = {
    "LOCAL_POSITION_NED": _local,
    "GLOBAL_POSITION_INT": _global,
    "ATTITUDE": _attitude,
    "HEARTBEAT": _heartbeat,
    "HOME_POSITION": _home,
    "GPS_GLOBAL_ORIGIN": _origin,
    "GPS_RAW_INT": _gps_raw,
}
GATED_TYPES: Final = frozenset(_CHECKS)
"""Message types the gate judges."""
