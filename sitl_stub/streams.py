"""Telemetry streams: PX4's message set and default rates per link mode, scheduled for N vehicles.

Rates are PX4 v1.16 SITL as measured (docs/px4.md): the *onboard* link (14540+i) and the *normal*
(GCS, 14550) link with the rates that ``px4-rc.mavlink`` raises on it. Rates are in sim time (a
``--speed K`` world sends K times as many messages per wall second, like PX4 lockstep with
PX4_SIM_SPEED_FACTOR). Messages the pymavlink ``common`` dialect cannot encode (CURRENT_MODE,
LINK_NODE_STATUS, TIME_ESTIMATE_TO_TARGET, EVENT, CURRENT_EVENT_SEQUENCE) are not sent.

Scheduling is vectorised: one (N, S) array of next-due times and intervals per link mode, so a
tick costs a few numpy operations plus one encode per message actually due. A stream is sent at
most once per world tick (250 Hz by default), so intervals shorter than a tick run at the tick rate.
Start phases are staggered per vehicle and stream so N vehicles do not burst in the same tick.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Generic, TypeVar, overload

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from sitl_stub.wire import Codec

if TYPE_CHECKING:
    from sitl_stub.commander import Commander
    from sitl_stub.world import Frames
    from swarmgcs.scenario.fleet import Fleet

__all__ = [
    "AUTOPILOT_CAPABILITIES",
    "BUILDERS",
    "CODECS",
    "FLIGHT_SW_VERSION",
    "MESSAGE_CLASSES",
    "STREAMS",
    "Snapshot",
    "StreamDef",
    "StreamSchedule",
    "build_message",
    "stream_message",
]

Args = tuple[Any, ...]
"""A message's constructor arguments, in pymavlink's order (``MESSAGE_CLASSES[k](*args)``)."""

AUTOPILOT_CAPABILITIES = 59647  # measured on PX4 v1.16 SITL (docs/px4.md)
FLIGHT_SW_VERSION = (1 << 24) | (16 << 16) | (0 << 8) | 255  # v1.16.0, FIRMWARE_VERSION_TYPE_OFFICIAL
GRAVITY_M_S2 = 9.80665
MAG_NED_GAUSS = (0.215, 0.008, 0.43)  # Zurich
UINT16_MAX = 65535
_GRAVITY_NED = np.array([0.0, 0.0, GRAVITY_M_S2])

# MAV_SYS_STATUS_SENSOR bits
GYRO, ACCEL, MAG, ABS_PRESSURE, DIFF_PRESSURE, GPS = 0x1, 0x2, 0x4, 0x8, 0x10, 0x20
ANG_RATE, ATT_STAB, YAW_POS, Z_ALT, XY_POS, MOTORS = 0x400, 0x800, 0x1000, 0x2000, 0x4000, 0x8000
RC_RECEIVER, AHRS, LOGGING, BATTERY, PREARM = 0x10000, 0x200000, 0x1000000, 0x2000000, 0x10000000


@dataclass(frozen=True, slots=True)
class StreamDef:
    name: str
    msg_id: int
    onboard_hz: float
    normal_hz: float


STREAMS: tuple[StreamDef, ...] = (
    StreamDef("HEARTBEAT", 0, 1.0, 1.0),
    StreamDef("ATTITUDE", 30, 100.0, 50.0),
    StreamDef("ATTITUDE_QUATERNION", 31, 50.0, 50.0),
    StreamDef("GLOBAL_POSITION_INT", 33, 50.0, 50.0),
    StreamDef("HIGHRES_IMU", 105, 50.0, 0.0),
    StreamDef("LOCAL_POSITION_NED", 32, 30.0, 50.0),
    StreamDef("ODOMETRY", 331, 30.0, 0.0),
    StreamDef("ALTITUDE", 141, 10.0, 1.0),
    StreamDef("ATTITUDE_TARGET", 83, 10.0, 50.0),
    StreamDef("DISTANCE_SENSOR", 132, 10.0, 0.5),
    StreamDef("POSITION_TARGET_LOCAL_NED", 85, 10.0, 50.0),
    StreamDef("SERVO_OUTPUT_RAW", 36, 10.0, 50.0),
    StreamDef("TIMESYNC", 111, 10.0, 0.0),
    StreamDef("VFR_HUD", 74, 10.0, 4.0),
    StreamDef("GPS_RAW_INT", 24, 8.0, 5.0),
    StreamDef("EXTENDED_SYS_STATE", 245, 5.0, 1.0),  # measured 5.0 Hz; MAVSDK's action plugin sets 1 Hz
    StreamDef("SYS_STATUS", 1, 5.0, 1.0),
    StreamDef("ESTIMATOR_STATUS", 230, 1.0, 0.5),
    StreamDef("MISSION_CURRENT", 42, 1.0, 1.0),
    StreamDef("OPEN_DRONE_ID_LOCATION", 12901, 1.0, 1.0),
    StreamDef("OPEN_DRONE_ID_SYSTEM", 12904, 1.0, 1.0),
    StreamDef("PING", 4, 1.0, 0.1),
    StreamDef("SCALED_PRESSURE", 29, 1.0, 1.0),
    StreamDef("SYSTEM_TIME", 2, 1.0, 0.0),
    StreamDef("BATTERY_STATUS", 147, 0.5, 0.5),
    StreamDef("HOME_POSITION", 242, 0.5, 0.5),
    StreamDef("VIBRATION", 241, 0.5, 0.1),
    StreamDef("GPS_GLOBAL_ORIGIN", 49, 0.0, 0.0),  # known (SET_MESSAGE_INTERVAL / REQUEST_MESSAGE), off
)
STREAM_INDEX: dict[int, int] = {s.msg_id: k for k, s in enumerate(STREAMS)}
# Messages that REQUEST_MESSAGE can produce besides the streams.
ON_REQUEST_ONLY = frozenset({148})  # AUTOPILOT_VERSION


def _default_intervals(onboard: bool) -> np.ndarray:
    hz = np.array([s.onboard_hz if onboard else s.normal_hz for s in STREAMS])
    with np.errstate(divide="ignore"):
        return np.where(hz > 0, 1.0 / np.where(hz > 0, hz, 1.0), np.inf)


class StreamSchedule:
    """Next-due times and intervals of every stream for N vehicles on one kind of link."""

    def __init__(self, n: int, *, onboard: bool, t0_s: float = 0.0, index_base: int = 0) -> None:
        self.n = n
        self.default_interval_s = _default_intervals(onboard)
        self.interval_s = np.tile(self.default_interval_s, (n, 1))
        # staggered phases in [0, 1) per (vehicle, stream) of the whole fleet (a --workers shard's
        # vehicles start at index_base); HEARTBEAT starts within 0.1-0.6 s
        i = index_base + np.arange(n)[:, None]
        k = np.arange(len(STREAMS))[None, :]
        phase = (i * 0.6180339887 + k * 0.3772) % 1.0
        finite = np.where(np.isfinite(self.interval_s), self.interval_s, 0.0)
        self.next_due_s = t0_s + phase * np.minimum(finite, 1.0)
        self.next_due_s[:, 0] = t0_s + 0.1 + 0.5 * phase[:, 0]

    def due(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(vehicle indices, stream indices) due at ``t_s``; advances their next-due times."""
        mask = self.next_due_s <= t_s
        if not mask.any():
            return np.empty(0, dtype=np.intp), np.empty(0, dtype=np.intp)
        vi, si = np.nonzero(mask)
        nd = self.next_due_s[vi, si] + self.interval_s[vi, si]
        self.next_due_s[vi, si] = np.where(nd <= t_s, t_s + self.interval_s[vi, si], nd)
        return vi, si

    def set_interval(self, i: int, stream: int, interval_s: float, t_s: float) -> None:
        """interval_s: > 0 interval, 0 default, < 0 off (MAV_CMD_SET_MESSAGE_INTERVAL semantics)."""
        if interval_s == 0:
            iv = float(self.default_interval_s[stream])
        elif interval_s < 0:
            iv = math.inf
        else:
            iv = interval_s
        self.interval_s[i, stream] = iv
        if math.isfinite(iv):
            self.next_due_s[i, stream] = min(self.next_due_s[i, stream], t_s + iv) if math.isfinite(
                self.next_due_s[i, stream]) else t_s + iv
        else:
            self.next_due_s[i, stream] = math.inf

    def interval_us(self, i: int, stream: int) -> int:
        iv = float(self.interval_s[i, stream])
        return -1 if not math.isfinite(iv) else round(iv * 1e6)


def _quat_from_euler(e: np.ndarray) -> np.ndarray:
    h = e / 2
    c, s = np.cos(h), np.sin(h)  # (elementwise the same bits as per column)
    cr, cp, cy = c[:, 0], c[:, 1], c[:, 2]
    sr, sp, sy = s[:, 0], s[:, 1], s[:, 2]
    q = np.empty((e.shape[0], 4))
    q[:, 0] = cr * cp * cy + sr * sp * sy
    q[:, 1] = sr * cp * cy - cr * sp * sy
    q[:, 2] = cr * sp * cy + sr * cp * sy
    q[:, 3] = cr * cp * sy - sr * sp * cy
    return q


def _rot_from_euler(e: np.ndarray) -> np.ndarray:
    """(N, 3, 3) body FRD -> NED, Z-Y-X."""
    c, s = np.cos(e), np.sin(e)
    cr, cp, cy = c[:, 0], c[:, 1], c[:, 2]
    sr, sp, sy = s[:, 0], s[:, 1], s[:, 2]
    R = np.empty((e.shape[0], 3, 3))
    R[:, 0, 0] = cp * cy
    R[:, 0, 1] = sr * sp * cy - cr * sy
    R[:, 0, 2] = cr * sp * cy + sr * sy
    R[:, 1, 0] = cp * sy
    R[:, 1, 1] = sr * sp * sy + cr * cy
    R[:, 1, 2] = cr * sp * sy - sr * cy
    R[:, 2, 0] = -sp
    R[:, 2, 1] = sr * cp
    R[:, 2, 2] = cr * cp
    return R


def _rt_mul(R: np.ndarray, a: np.ndarray) -> np.ndarray:
    """R_n^T a_n for (N, 3, 3) R and (N, 3) a: ``np.einsum("nji,nj->ni", R, a)``'s bits, fewer calls."""
    return R[:, 0, :] * a[:, 0:1] + R[:, 1, :] * a[:, 1:2] + R[:, 2, :] * a[:, 2:3]


def _rt_mul_1(r: list[float], a: Sequence[float]) -> list[float]:
    """``_rt_mul`` for one vehicle: R^T a, R row-major (9 values), the same operations in the same order."""
    a0, a1, a2 = a[0], a[1], a[2]
    return [r[0] * a0 + r[3] * a1 + r[6] * a2, r[1] * a0 + r[4] * a1 + r[7] * a2, r[2] * a0 + r[5] * a1 + r[8] * a2]


_FRAME_LISTS: dict[int, tuple[Frames, list[list[float]], list[list[float]]]] = {}


def _frame_lists(frames: Frames) -> tuple[list[list[float]], list[list[float]]]:
    """(world_from_local row-major per vehicle, spawn_world_ned_m per vehicle) as lists, made once per Frames."""
    got = _FRAME_LISTS.get(id(frames))
    if got is None or got[0] is not frames:
        if len(_FRAME_LISTS) > 16:
            _FRAME_LISTS.clear()
        got = (frames, frames.world_from_local.reshape(-1, 9).tolist(), frames.spawn_world_ned_m.tolist())
        _FRAME_LISTS[id(frames)] = got
    return got[1], got[2]


def pressure_hpa(alt_amsl_m: float) -> float:
    return 1013.25 * (1.0 - 2.25577e-5 * alt_amsl_m) ** 5.25588


T = TypeVar("T")


class _per_tick(Generic[T]):
    """``functools.cached_property`` without its lock (Python 3.11 takes an RLock on every first
    access; a snapshot lives one tick in one thread): computed once, then read from the instance."""

    def __init__(self, func: Callable[[Any], T]) -> None:
        self.func = func
        self.name = func.__name__
        self.__doc__ = func.__doc__

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    @overload
    def __get__(self, obj: None, cls: type) -> _per_tick[T]: ...

    @overload
    def __get__(self, obj: object, cls: type) -> T: ...

    def __get__(self, obj: object | None, cls: type) -> T | _per_tick[T]:
        if obj is None:
            return self
        value = self.func(obj)
        obj.__dict__[self.name] = value
        return value


class Snapshot:
    """The world state at one tick, with the derived quantities computed lazily (per tick, once)."""

    def __init__(self, fleet: Fleet, frames: Frames, commanders: list[Commander], t_s: float,
                 unix_start_s: float, thrust_max_N: float) -> None:
        self.fleet = fleet
        self.frames = frames
        self.cmd = commanders
        self.t_s = t_s
        self.time_boot_ms = int(t_s * 1000.0) & 0xFFFFFFFF
        self.time_usec = int(t_s * 1e6)
        self.unix_usec = int((unix_start_s + t_s) * 1e6)
        self.thrust_max_N = thrust_max_N
        self._rot_cache: dict[int, list[float]] = {}

    @_per_tick
    def pos_w(self) -> np.ndarray:
        return np.asarray(self.fleet.pos_ned_m)

    @_per_tick
    def vel_w(self) -> np.ndarray:
        return np.asarray(self.fleet.vel_ned_m_s)

    @_per_tick
    def local_pos_arr(self) -> np.ndarray:
        """``Frames.world_to_local`` (the same bits)."""
        return _rt_mul(self.frames.world_from_local, self.pos_w - self.frames.spawn_world_ned_m)

    def local_pos(self, i: int) -> list[float]:
        """Vehicle i's ``local_pos_arr`` row (the same bits, pure Python: one vehicle's worth)."""
        w = _frame_lists(self.frames)[0][i]
        p, o = self.pos[i], _frame_lists(self.frames)[1][i]
        d0, d1, d2 = p[0] - o[0], p[1] - o[1], p[2] - o[2]
        return [w[0] * d0 + w[3] * d1 + w[6] * d2, w[1] * d0 + w[4] * d1 + w[7] * d2,
                w[2] * d0 + w[5] * d1 + w[8] * d2]

    @_per_tick
    def local_vel_arr(self) -> np.ndarray:
        """``Frames.vec_world_to_local`` (the same bits)."""
        return _rt_mul(self.frames.world_from_local, self.vel_w)

    def local_vel(self, i: int) -> list[float]:
        """Vehicle i's ``local_vel_arr`` row (the same bits)."""
        return _rt_mul_1(_frame_lists(self.frames)[0][i], self.vel[i])

    @_per_tick
    def vel(self) -> list[list[float]]:
        return self.vel_w.tolist()

    @_per_tick
    def pos(self) -> list[list[float]]:
        return self.pos_w.tolist()

    @_per_tick
    def acc(self) -> list[list[float]]:
        return np.asarray(self.fleet.acc_ned_m_s2).tolist()

    @_per_tick
    def geodetic_arr(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(lat_deg, lon_deg, alt_amsl_m), each (N,): ``Frames.world_to_geodetic``'s values to the bit
        (``sitl_stub.geodetic``), for every vehicle at once."""
        return self.frames.world_to_geodetic(self.pos_w)

    @_per_tick
    def geodetic(self) -> list[tuple[float, float, float]]:
        lat, lon, alt = self.geodetic_arr
        return list(zip(lat.tolist(), lon.tolist(), alt.tolist(), strict=True))

    @_per_tick
    def euler_arr(self) -> np.ndarray:
        return np.asarray(self.fleet.euler_rad)

    @_per_tick
    def euler(self) -> list[list[float]]:
        return self.euler_arr.tolist()

    @_per_tick
    def omega_arr(self) -> np.ndarray:
        return np.asarray(self.fleet.omega_body_rad_s)

    @_per_tick
    def omega(self) -> list[list[float]]:
        return self.omega_arr.tolist()

    @_per_tick
    def quat_arr(self) -> np.ndarray:
        return _quat_from_euler(self.euler_arr)

    def quat(self, i: int) -> list[float]:
        """Vehicle i's ``quat_arr`` row (the same bits: math's sin and cos are NumPy's here)."""
        e = self.euler[i]
        h0, h1, h2 = e[0] / 2, e[1] / 2, e[2] / 2
        cr, cp, cy = math.cos(h0), math.cos(h1), math.cos(h2)
        sr, sp, sy = math.sin(h0), math.sin(h1), math.sin(h2)
        return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                cr * cp * sy - sr * sp * cy]

    def rot_of(self, i: int) -> list[float]:
        """Vehicle i's ``rot`` (row-major 9 values, the same bits)."""
        r = self._rot_cache.get(i)
        if r is None:
            e = self.euler[i]
            cr, cp, cy = math.cos(e[0]), math.cos(e[1]), math.cos(e[2])
            sr, sp, sy = math.sin(e[0]), math.sin(e[1]), math.sin(e[2])
            r = [cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy,
                 cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy,
                 -sp, sr * cp, cr * cp]
            self._rot_cache[i] = r
        return r

    @_per_tick
    def rot(self) -> np.ndarray:
        return _rot_from_euler(self.euler_arr)

    @_per_tick
    def specific_force_arr(self) -> np.ndarray:
        acc = np.asarray(self.fleet.acc_ned_m_s2) - _GRAVITY_NED
        return _rt_mul(self.rot, acc)

    def specific_force_body(self, i: int) -> list[float]:
        """Vehicle i's ``specific_force_arr`` row (the same bits; ``a - 0.0`` is ``a``)."""
        a = self.acc[i]
        return _rt_mul_1(self.rot_of(i), [a[0], a[1], a[2] - GRAVITY_M_S2])

    @_per_tick
    def mag_body_arr(self) -> np.ndarray:
        R = self.rot
        mn, me, md = MAG_NED_GAUSS
        return R[:, 0, :] * mn + R[:, 1, :] * me + R[:, 2, :] * md  # _rt_mul with a constant vector

    def mag_body(self, i: int) -> list[float]:
        """Vehicle i's ``mag_body_arr`` row (the same bits)."""
        return _rt_mul_1(self.rot_of(i), MAG_NED_GAUSS)

    @_per_tick
    def vel_body_arr(self) -> np.ndarray:
        return _rt_mul(self.rot, self.vel_w)

    def vel_body(self, i: int) -> list[float]:
        """Vehicle i's ``vel_body_arr`` row (the same bits)."""
        return _rt_mul_1(self.rot_of(i), self.vel[i])

    @_per_tick
    def home_z_arr(self) -> np.ndarray:
        return np.array([c.home_ned_m[2] for c in self.cmd], dtype=float)

    @_per_tick
    def ready(self) -> list[bool]:
        return [c.ready for c in self.cmd]

    @_per_tick
    def ready_arr(self) -> np.ndarray:
        return np.array(self.ready, dtype=bool)

    @_per_tick
    def armed_arr(self) -> np.ndarray:
        return np.array([c.armed for c in self.cmd], dtype=bool)

    @_per_tick
    def thrust_arr(self) -> np.ndarray:
        return np.asarray(self.fleet.thrust_N, dtype=float)

    @_per_tick
    def rotor_arr(self) -> np.ndarray:
        return np.asarray(self.fleet.rotor_speed_rad_s, dtype=float)

    @_per_tick
    def thrust(self) -> list[float]:
        return self.thrust_arr.tolist()

    @_per_tick
    def rotor(self) -> list[list[float]]:
        return self.rotor_arr.tolist()

    @_per_tick
    def rotor_max(self) -> float:
        return float(self.fleet.airframe.rotor_speed_max_rad_s)

    @_per_tick
    def on_ground(self) -> list[bool]:
        return np.asarray(self.fleet.on_ground).tolist()


def _heartbeat(s: Snapshot, i: int) -> Args:
    c = s.cmd[i]
    return (2, 12, c.base_mode, c.custom_mode, c.system_status, 3)


def _attitude(s: Snapshot, i: int) -> Args:
    e, w = s.euler[i], s.omega[i]
    return (s.time_boot_ms, e[0], e[1], e[2], w[0], w[1], w[2])


def _attitude_quaternion(s: Snapshot, i: int) -> Args:
    q, w = s.quat(i), s.omega[i]
    return (
        s.time_boot_ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2], [0.0, 0.0, 0.0, 0.0])


def _heading_cdeg(yaw: float) -> int:
    return round(math.degrees(yaw) % 360.0 * 100.0) % 36000


def _global_position_int(s: Snapshot, i: int) -> Args | None:
    c = s.cmd[i]
    if not c.ready:
        return None
    lat, lon, alt = s.geodetic[i]
    v = s.vel[i]
    rel = (c.home_ned_m[2] - s.pos_w[i, 2]) * 1000.0
    return (
        s.time_boot_ms, round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0), round(rel),
        _i16(v[0] * 100.0), _i16(v[1] * 100.0), _i16(v[2] * 100.0), _heading_cdeg(s.euler[i][2]))


def _i16(x: float) -> int:
    return max(-32768, min(32767, round(x)))


def _local_position_ned(s: Snapshot, i: int) -> Args:
    p, v = s.local_pos(i), s.local_vel(i)
    return (s.time_boot_ms, p[0], p[1], p[2], v[0], v[1], v[2])


def _highres_imu(s: Snapshot, i: int) -> Args:
    f, w, m = s.specific_force_body(i), s.omega[i], s.mag_body(i)
    alt = s.geodetic[i][2]
    return (
        s.time_usec, f[0], f[1], f[2], w[0], w[1], w[2], m[0], m[1], m[2], pressure_hpa(alt), 0.0, alt, 25.0,
        0x1FFF, 0)


def _odometry(s: Snapshot, i: int) -> Args:
    p, q, vb, w = s.local_pos(i), s.quat(i), s.vel_body(i), s.omega[i]
    nan21 = [math.nan] * 21
    return (
        s.time_usec, 1, 12, p[0], p[1], p[2], q, vb[0], vb[1], vb[2], w[0], w[1], w[2], nan21, nan21, 0, 0, 0)


def _altitude(s: Snapshot, i: int) -> Args:
    c = s.cmd[i]
    alt = s.geodetic[i][2]
    local = -s.local_pos(i)[2]
    rel = float(c.home_ned_m[2] - s.pos_w[i, 2])
    clearance = float(-s.pos_w[i, 2])
    return (s.time_usec, alt, alt, local, rel, math.nan, clearance)


def _attitude_target(s: Snapshot, i: int) -> Args:
    q = s.quat(i)
    thrust = max(0.0, min(1.0, s.thrust[i] / s.thrust_max_N)) if s.thrust_max_N > 0 else 0.0
    return (s.time_boot_ms, 0, q, 0.0, 0.0, 0.0, thrust)


def _distance_sensor(s: Snapshot, i: int) -> Args:
    h_cm = max(0, min(65535, round(-s.pos_w[i, 2] * 100.0 + 10.0)))
    return (
        s.time_boot_ms, 10, 4000, h_cm, 0, 0, 25, 0, 0.0, 0.0, [0.0, 0.0, 0.0, 0.0], 100)


def _position_target_local_ned(s: Snapshot, i: int) -> Args:
    c = s.cmd[i]
    sp = c.active_setpoint
    if sp is None:
        p, v, a, yaw, yr, mask = s.local_pos(i), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), s.euler[i][2], 0.0, 0
    else:
        p = list(s.frames.world_to_local_point(i, sp.pos_ned_m))
        v = s.frames.world_to_local_vec(i, sp.vel_ned_m_s)
        a = s.frames.world_to_local_vec(i, sp.acc_ned_m_s2)
        yaw, yr, mask = sp.yaw_rad, sp.yaw_rate_rad_s, sp.type_mask
    return (
        s.time_boot_ms, 1, mask, p[0], p[1], p[2], v[0], v[1], v[2], a[0], a[1], a[2], yaw, yr)


def _servo_output_raw(s: Snapshot, i: int) -> Args:
    c = s.cmd[i]
    if c.armed:
        r = s.rotor[i]
        pwm = [1000 + round(1000.0 * max(0.0, min(1.0, w / s.rotor_max))) for w in r]
    else:
        pwm = [900, 900, 900, 900]
    return (
        s.time_usec & 0xFFFFFFFF, 0, pwm[0], pwm[1], pwm[2], pwm[3], 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)


def _timesync(s: Snapshot, i: int) -> Args:
    return (0, s.time_usec * 1000)


def _vfr_hud(s: Snapshot, i: int) -> Args:
    v = s.vel[i]
    gs = math.hypot(v[0], v[1])
    hdg = round(math.degrees(s.euler[i][2]) % 360.0) % 360
    thr = round(100.0 * max(0.0, min(1.0, s.thrust[i] / s.thrust_max_N))) if s.thrust_max_N > 0 else 0
    return (gs, gs, hdg, thr, s.geodetic[i][2], -v[2])


def _gps_raw_int(s: Snapshot, i: int) -> Args:
    c = s.cmd[i]
    lat, lon, alt = s.geodetic[i]
    v = s.vel[i]
    vel = math.hypot(v[0], v[1])
    cog = round(math.degrees(math.atan2(v[1], v[0])) % 360.0 * 100.0) % 36000 if vel > 0.2 else UINT16_MAX
    if c.ready:
        return (
            s.time_usec, 3, round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0), 70, 110,
            round(vel * 100.0), cog, 12, round(alt * 1000.0), 500, 800, 200, 0, 0)
    return (
        s.time_usec, 1, 0, 0, 0, UINT16_MAX, UINT16_MAX, 0, UINT16_MAX, 0, 0, 0, 0, 0, 0, 0)


def _extended_sys_state(s: Snapshot, i: int) -> Args:
    return (0, int(s.cmd[i].landed_state))


def sys_status_bits(c: Commander) -> tuple[int, int, int]:
    """(present, enabled, health) as PX4 v1.16's SYS_STATUS stream fills them from its health report
    (``streams/SYS_STATUS.hpp``), values measured on PX4 v1.16 SITL (SIH): RC is missing, so it is
    enabled (required) but neither present nor healthy; GPS is present and the local position healthy
    once the estimator is ready; the pre-arm bit is "the current mode can arm". No GEOFENCE bit (PX4
    never sets it) and no MAV_SYS_STATUS_EXTENSION_USED. Armed or not, the bits are the same."""
    present = GYRO | ACCEL | MAG | ABS_PRESSURE | XY_POS | LOGGING | BATTERY
    health = GYRO | ACCEL | MAG | ABS_PRESSURE | DIFF_PRESSURE | GPS | ATT_STAB | MOTORS | AHRS | LOGGING | BATTERY
    if c.ready:
        present |= GPS
        health |= XY_POS
    if c.prearm_ok:
        health |= PREARM
    enabled = present | RC_RECEIVER  # "enabled if present or unhealthy (required, but missing)"
    return present, enabled, health


def _sys_status(s: Snapshot, i: int) -> Args:
    c = s.cmd[i]
    present, enabled, health = sys_status_bits(c)
    return (
        present, enabled, health, 200, round(c.battery_voltage_V() * 1000.0), round(c.current_A * 100.0),
        round(c.battery_remaining_frac * 100.0), 0, 0, 0, 0, 0, 0, 0, 0, 0)


def _estimator_status(s: Snapshot, i: int) -> Args:
    flags = 0x1 | 0x2 | 0x4 | 0x8 | 0x20 | 0x80 | (0x10 | 0x100 if s.cmd[i].ready else 0x400)
    return (s.time_usec, flags, 0.05, 0.05, 0.05, 0.05, 0.0, 0.0, 0.3, 0.5)


def _mission_current(s: Snapshot, i: int) -> Args:
    return (0, 0, 1, 0)


def _odid_location(s: Snapshot, i: int) -> Args:
    c = s.cmd[i]
    lat, lon, alt = s.geodetic[i]
    v = s.vel[i]
    status = 2 if not c.landed else 1  # AIRBORNE / GROUND
    direction = round(math.degrees(math.atan2(v[1], v[0])) % 360.0 * 100.0) if math.hypot(v[0], v[1]) > 0.2 else 36100
    height = float(c.home_ned_m[2] - s.pos_w[i, 2])
    return (
        0, 0, bytes(20), status, direction, round(min(25425, math.hypot(v[0], v[1]) * 100)),
        round(max(-6200, min(6200, -v[2] * 100))), round(lat * 1e7) if c.ready else 0,
        round(lon * 1e7) if c.ready else 0, alt, alt, 0, height, 10, 4, 3, 3, (s.t_s % 3600.0), 1)


def _odid_system(s: Snapshot, i: int) -> Args:
    c = s.cmd[i]
    lat, lon, _ = s.frames.spawn_geodetic[i].tolist()
    return (
        0, 0, bytes(20), 0, 0, round(lat * 1e7) if c.ready else 0, round(lon * 1e7) if c.ready else 0,
        1, 0, -1000.0, -1000.0, 0, 0, -1000.0, (s.unix_usec // 1_000_000 - 1546300800) & 0xFFFFFFFF)


def _ping(s: Snapshot, i: int) -> Args:
    return (s.time_usec, int(s.t_s) & 0xFFFFFFFF, 0, 0)


def _scaled_pressure(s: Snapshot, i: int) -> Args:
    return (
        s.time_boot_ms, pressure_hpa(s.geodetic[i][2]), 0.0, 2500, 0)


def _system_time(s: Snapshot, i: int) -> Args:
    return (s.unix_usec, s.time_boot_ms)


def _battery_status(s: Snapshot, i: int) -> Args:
    c = s.cmd[i]
    cells = max(1, min(10, c.params.get_int("BAT1_N_CELLS")))
    v_cell_mV = round(c.battery_voltage_V() / cells * 1000.0)
    voltages = [v_cell_mV] * cells + [UINT16_MAX] * (10 - cells)
    cap = c.params["BAT1_CAPACITY"]
    frac = c.battery_remaining_frac
    t_rem = round(frac * cap / 1000.0 / max(c.current_A, 0.1) * 3600.0) if c.armed else 0
    return (
        0, 1, 3, 2500, voltages, round(c.current_A * 100.0), round(c.drained_mAh), -1, round(frac * 100.0), t_rem,
        1, [0, 0, 0, 0], 0, 0)


def home_position(s: Snapshot, i: int) -> Args | None:
    c = s.cmd[i]
    if not c.ready:
        return None
    hw = c.home_ned_m
    lat, lon, alt = s.frames.world_to_geodetic(hw[None, :])
    hl = s.frames.world_to_local_point(i, (float(hw[0]), float(hw[1]), float(hw[2])))
    return (
        round(float(lat[0]) * 1e7), round(float(lon[0]) * 1e7), round(float(alt[0]) * 1000.0), hl[0], hl[1], hl[2],
        [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, s.time_usec)


def _vibration(s: Snapshot, i: int) -> Args:
    return (s.time_usec, 0.01, 0.01, 0.01, 0, 0, 0)


def gps_global_origin(s: Snapshot, i: int) -> Args | None:
    if not s.cmd[i].ready:
        return None
    lat, lon, alt = s.frames.spawn_geodetic[i].tolist()
    return (round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0),
                                                      s.time_usec)


def autopilot_version(sysid: int) -> mavlink2.MAVLink_message:
    uid = 0x5354_5542_0000_0000 | sysid  # "STUB" + sysid
    return mavlink2.MAVLink_autopilot_version_message(
        AUTOPILOT_CAPABILITIES, FLIGHT_SW_VERSION, FLIGHT_SW_VERSION, 0, 0,
        b"\x00" * 8, b"\x00" * 8, b"\x00" * 8, 0x26AC, 0x0011, uid, [0] * 18)


Builder = Callable[[Snapshot, int], "Args | None"]
"""A stream's builder: the message's constructor arguments for vehicle ``i`` now, or None (not available)."""
BUILDERS: tuple[Builder, ...] = (
    _heartbeat, _attitude, _attitude_quaternion, _global_position_int, _highres_imu, _local_position_ned,
    _odometry, _altitude, _attitude_target, _distance_sensor, _position_target_local_ned, _servo_output_raw,
    _timesync, _vfr_hud, _gps_raw_int, _extended_sys_state, _sys_status, _estimator_status, _mission_current,
    _odid_location, _odid_system, _ping, _scaled_pressure, _system_time, _battery_status, home_position,
    _vibration, gps_global_origin,
)
assert len(BUILDERS) == len(STREAMS)
MESSAGE_CLASSES: tuple[type[mavlink2.MAVLink_message], ...] = tuple(mavlink2.mavlink_map[s.msg_id] for s in STREAMS)
CODECS: tuple[Codec | None, ...] = tuple(Codec.of(c) for c in MESSAGE_CLASSES)
"""Each stream's payload packer (``sitl_stub.wire.Codec``); None: sent as a pymavlink message."""


def stream_message(k: int, s: Snapshot, i: int) -> mavlink2.MAVLink_message | None:
    """Stream ``k``'s message for vehicle ``i`` now as a pymavlink object, or None if unavailable."""
    args = BUILDERS[k](s, i)
    return None if args is None else MESSAGE_CLASSES[k](*args)


def build_message(msg_id: int, s: Snapshot, i: int, sysid: int) -> mavlink2.MAVLink_message | None:
    """The message ``msg_id`` for vehicle ``i`` now (REQUEST_MESSAGE), or None if unavailable."""
    if msg_id == 148:
        return autopilot_version(sysid)
    k = STREAM_INDEX.get(msg_id)
    if k is None:
        return None
    return stream_message(k, s, i)


def wall_unix_s() -> float:
    return time.time()
