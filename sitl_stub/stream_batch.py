"""The most frequent streams' payloads for many vehicles at once (numpy), byte for byte the builders'.

ATTITUDE, ATTITUDE_QUATERNION, GLOBAL_POSITION_INT, HIGHRES_IMU, LOCAL_POSITION_NED and ODOMETRY
are 310 of the 407.5 messages a vehicle sends per sim second on the onboard link. Each has a
batch builder here: given the tick's ``Snapshot`` and the (ascending) indices of the vehicles it is
due for, it fills one numpy structured array laid out as the MAVLink payload (the fields of the
pymavlink class in wire order, little endian, packed) and returns each vehicle's payload bytes,
or None where the scalar builder (``sitl_stub.streams``) returns None. The values are the scalar
builders' to the bit: the same float64 arithmetic (numpy's ``rint`` is Python's ``round``, half to
even; ``mod`` and ``degrees`` are Python's ``%`` and ``math.degrees``), the same float32 rounding
as ``struct``; tests/test_stub_wire.py compares the two on every stream in several vehicle states.

A batch costs a few numpy calls whatever its size, so ``BATCH_MIN`` vehicles or more use it; fewer
go through the scalar builders (at N = 1 a batch would cost more than it saves).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from sitl_stub.streams import STREAM_INDEX, pressure_hpa

if TYPE_CHECKING:
    from sitl_stub.streams import Snapshot

__all__ = ["BATCH_BUILDERS", "BATCH_MIN", "payload_dtype"]

BATCH_MIN = 4

_NP_CODE = {"B": "u1", "b": "i1", "H": "<u2", "h": "<i2", "I": "<u4", "i": "<i4", "Q": "<u8", "q": "<i8",
            "f": "<f4", "d": "<f8"}


def payload_dtype(cls: type[mavlink2.MAVLink_message]) -> np.dtype:
    """The packed little-endian structured dtype of ``cls``'s payload, fields named as pymavlink's."""
    fmt = cls.unpacker.format
    if isinstance(fmt, bytes):
        fmt = fmt.decode()
    codes = re.findall(r"(\d*)([a-zA-Z])", fmt.lstrip("<"))
    if len(codes) != len(cls.ordered_fieldnames):
        raise ValueError(f"{cls.msgname}: format {fmt!r} does not match its fields")
    fields = []
    for (count, code), name, length in zip(codes, cls.ordered_fieldnames, cls.array_lengths, strict=True):
        if code not in _NP_CODE:
            raise ValueError(f"{cls.msgname}: field {name!r} of type {code!r}")
        n = int(count) if count else 1
        if n != max(1, length):
            raise ValueError(f"{cls.msgname}: field {name!r} length {n} != {length}")
        fields.append((name, _NP_CODE[code], (n,)) if length else (name, _NP_CODE[code]))
    dt = np.dtype(fields)  # packed: numpy aligns nothing unless asked
    if dt.itemsize != cls.unpacker.size:
        raise ValueError(f"{cls.msgname}: dtype size {dt.itemsize} != {cls.unpacker.size}")
    return dt


def _split(rec: np.ndarray) -> list[bytes | None]:
    raw = rec.tobytes()
    size = rec.dtype.itemsize
    return [raw[j:j + size] for j in range(0, len(raw), size)]


_DT_ATTITUDE = payload_dtype(mavlink2.MAVLink_attitude_message)
_DT_ATTITUDE_Q = payload_dtype(mavlink2.MAVLink_attitude_quaternion_message)
_DT_GPI = payload_dtype(mavlink2.MAVLink_global_position_int_message)
_DT_IMU = payload_dtype(mavlink2.MAVLink_highres_imu_message)
_DT_LPN = payload_dtype(mavlink2.MAVLink_local_position_ned_message)
_DT_ODOM = payload_dtype(mavlink2.MAVLink_odometry_message)
_DT_ALT = payload_dtype(mavlink2.MAVLink_altitude_message)
_DT_ATT_TARGET = payload_dtype(mavlink2.MAVLink_attitude_target_message)
_DT_DIST = payload_dtype(mavlink2.MAVLink_distance_sensor_message)
_DT_SERVO = payload_dtype(mavlink2.MAVLink_servo_output_raw_message)
_DT_VFR = payload_dtype(mavlink2.MAVLink_vfr_hud_message)
_DT_GPS = payload_dtype(mavlink2.MAVLink_gps_raw_int_message)
_TIMESYNC = mavlink2.MAVLink_timesync_message.unpacker


def _attitude(s: Snapshot, idx: np.ndarray) -> list[bytes | None]:
    rec = np.empty(idx.size, _DT_ATTITUDE)
    e, w = s.euler_arr[idx], s.omega_arr[idx]
    rec["time_boot_ms"] = s.time_boot_ms
    rec["roll"], rec["pitch"], rec["yaw"] = e[:, 0], e[:, 1], e[:, 2]
    rec["rollspeed"], rec["pitchspeed"], rec["yawspeed"] = w[:, 0], w[:, 1], w[:, 2]
    return _split(rec)


def _attitude_quaternion(s: Snapshot, idx: np.ndarray) -> list[bytes | None]:
    rec = np.zeros(idx.size, _DT_ATTITUDE_Q)
    q, w = s.quat_arr[idx], s.omega_arr[idx]
    rec["time_boot_ms"] = s.time_boot_ms
    rec["q1"], rec["q2"], rec["q3"], rec["q4"] = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    rec["rollspeed"], rec["pitchspeed"], rec["yawspeed"] = w[:, 0], w[:, 1], w[:, 2]
    return _split(rec)


def _i16(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(x), -32768, 32767)


def _global_position_int(s: Snapshot, idx: np.ndarray) -> list[bytes | None]:
    rec = np.empty(idx.size, _DT_GPI)
    lat, lon, alt = s.geodetic_arr
    v = s.vel_w[idx]
    rec["time_boot_ms"] = s.time_boot_ms
    rec["lat"] = np.rint(lat[idx] * 1e7)
    rec["lon"] = np.rint(lon[idx] * 1e7)
    rec["alt"] = np.rint(alt[idx] * 1000.0)
    rec["relative_alt"] = np.rint((s.home_z_arr[idx] - s.pos_w[idx, 2]) * 1000.0)
    rec["vx"], rec["vy"], rec["vz"] = _i16(v[:, 0] * 100.0), _i16(v[:, 1] * 100.0), _i16(v[:, 2] * 100.0)
    rec["hdg"] = np.rint(np.mod(np.degrees(s.euler_arr[idx, 2]), 360.0) * 100.0) % 36000
    out = _split(rec)
    ready = s.ready
    for j, i in enumerate(idx.tolist()):
        if not ready[i]:
            out[j] = None
    return out


def _highres_imu(s: Snapshot, idx: np.ndarray) -> list[bytes | None]:
    rec = np.empty(idx.size, _DT_IMU)
    f, w, m = s.specific_force_arr[idx], s.omega_arr[idx], s.mag_body_arr[idx]
    alt = s.geodetic_arr[2][idx]
    rec["time_usec"] = s.time_usec
    rec["xacc"], rec["yacc"], rec["zacc"] = f[:, 0], f[:, 1], f[:, 2]
    rec["xgyro"], rec["ygyro"], rec["zgyro"] = w[:, 0], w[:, 1], w[:, 2]
    rec["xmag"], rec["ymag"], rec["zmag"] = m[:, 0], m[:, 1], m[:, 2]
    rec["abs_pressure"] = [pressure_hpa(a) for a in alt.tolist()]  # Python's pow, as the scalar builder
    rec["diff_pressure"] = 0.0
    rec["pressure_alt"] = alt
    rec["temperature"] = 25.0
    rec["fields_updated"] = 0x1FFF
    rec["id"] = 0
    return _split(rec)


def _local_position_ned(s: Snapshot, idx: np.ndarray) -> list[bytes | None]:
    rec = np.empty(idx.size, _DT_LPN)
    p, v = s.local_pos_arr[idx], s.local_vel_arr[idx]
    rec["time_boot_ms"] = s.time_boot_ms
    rec["x"], rec["y"], rec["z"] = p[:, 0], p[:, 1], p[:, 2]
    rec["vx"], rec["vy"], rec["vz"] = v[:, 0], v[:, 1], v[:, 2]
    return _split(rec)


def _odometry(s: Snapshot, idx: np.ndarray) -> list[bytes | None]:
    rec = np.zeros(idx.size, _DT_ODOM)
    p, q, vb, w = s.local_pos_arr[idx], s.quat_arr[idx], s.vel_body_arr[idx], s.omega_arr[idx]
    rec["time_usec"] = s.time_usec
    rec["x"], rec["y"], rec["z"] = p[:, 0], p[:, 1], p[:, 2]
    rec["q"] = q
    rec["vx"], rec["vy"], rec["vz"] = vb[:, 0], vb[:, 1], vb[:, 2]
    rec["rollspeed"], rec["pitchspeed"], rec["yawspeed"] = w[:, 0], w[:, 1], w[:, 2]
    rec["pose_covariance"] = math.nan
    rec["velocity_covariance"] = math.nan
    rec["frame_id"] = 1
    rec["child_frame_id"] = 12
    return _split(rec)


def _clamp01(x: np.ndarray) -> np.ndarray:
    """``max(0.0, min(1.0, x))`` as Python evaluates it (NaN -> 1.0, -0.0 -> 0.0)."""
    y = np.where(x < 1.0, x, 1.0)
    return np.where(y > 0.0, y, 0.0)


def _throttle(s: Snapshot, idx: np.ndarray) -> np.ndarray:
    if not s.thrust_max_N > 0:
        return np.zeros(idx.size)
    return _clamp01(s.thrust_arr[idx] / s.thrust_max_N)


def _altitude(s: Snapshot, idx: np.ndarray) -> list[bytes | None]:
    rec = np.empty(idx.size, _DT_ALT)
    alt = s.geodetic_arr[2][idx]
    z = s.pos_w[idx, 2]
    rec["time_usec"] = s.time_usec
    rec["altitude_monotonic"] = alt
    rec["altitude_amsl"] = alt
    rec["altitude_local"] = -s.local_pos_arr[idx, 2]
    rec["altitude_relative"] = s.home_z_arr[idx] - z
    rec["altitude_terrain"] = math.nan
    rec["bottom_clearance"] = -z
    return _split(rec)


def _attitude_target(s: Snapshot, idx: np.ndarray) -> list[bytes | None]:
    rec = np.zeros(idx.size, _DT_ATT_TARGET)
    rec["time_boot_ms"] = s.time_boot_ms
    rec["q"] = s.quat_arr[idx]
    rec["thrust"] = _throttle(s, idx)
    return _split(rec)


def _distance_sensor(s: Snapshot, idx: np.ndarray) -> list[bytes | None]:
    rec = np.zeros(idx.size, _DT_DIST)
    rec["time_boot_ms"] = s.time_boot_ms
    rec["min_distance"] = 10
    rec["max_distance"] = 4000
    rec["current_distance"] = np.clip(np.rint(-s.pos_w[idx, 2] * 100.0 + 10.0), 0, 65535)
    rec["orientation"] = 25
    rec["signal_quality"] = 100
    return _split(rec)


def _servo_output_raw(s: Snapshot, idx: np.ndarray) -> list[bytes | None]:
    rec = np.zeros(idx.size, _DT_SERVO)
    rec["time_usec"] = s.time_usec & 0xFFFFFFFF
    pwm = 1000.0 + np.rint(1000.0 * _clamp01(s.rotor_arr[idx] / s.rotor_max))
    pwm[~s.armed_arr[idx]] = 900.0
    rec["servo1_raw"], rec["servo2_raw"], rec["servo3_raw"], rec["servo4_raw"] = (
        pwm[:, 0], pwm[:, 1], pwm[:, 2], pwm[:, 3])
    return _split(rec)


def _timesync(s: Snapshot, idx: np.ndarray) -> list[bytes | None]:
    payload = _TIMESYNC.pack(0, s.time_usec * 1000)  # the same for every vehicle
    return [payload] * idx.size


def _vfr_hud(s: Snapshot, idx: np.ndarray) -> list[bytes | None]:
    rec = np.empty(idx.size, _DT_VFR)
    v = s.vel_w[idx]
    gs = [math.hypot(a, b) for a, b in zip(v[:, 0].tolist(), v[:, 1].tolist(), strict=True)]  # Python's hypot
    rec["airspeed"] = gs
    rec["groundspeed"] = gs
    rec["alt"] = s.geodetic_arr[2][idx]
    rec["climb"] = -v[:, 2]
    rec["heading"] = np.rint(np.mod(np.degrees(s.euler_arr[idx, 2]), 360.0)) % 360
    rec["throttle"] = np.rint(100.0 * _throttle(s, idx))
    return _split(rec)


def _gps_raw_int(s: Snapshot, idx: np.ndarray) -> list[bytes | None]:
    rec = np.empty(idx.size, _DT_GPS)
    lat, lon, alt = s.geodetic_arr
    v = s.vel_w[idx]
    vx, vy = v[:, 0].tolist(), v[:, 1].tolist()
    vel = np.array([math.hypot(a, b) for a, b in zip(vx, vy, strict=True)])  # Python's hypot and atan2
    cog = np.degrees([math.atan2(b, a) for a, b in zip(vx, vy, strict=True)])
    ready = s.ready_arr[idx]
    alt_mm = np.rint(alt[idx] * 1000.0)
    rec["time_usec"] = s.time_usec
    rec["lat"] = np.where(ready, np.rint(lat[idx] * 1e7), 0)
    rec["lon"] = np.where(ready, np.rint(lon[idx] * 1e7), 0)
    rec["alt"] = np.where(ready, alt_mm, 0)
    rec["eph"] = np.where(ready, 70, 65535)
    rec["epv"] = np.where(ready, 110, 65535)
    rec["vel"] = np.where(ready, np.rint(vel * 100.0), 0)
    rec["cog"] = np.where(ready & (vel > 0.2), np.rint(np.mod(cog, 360.0) * 100.0) % 36000, 65535)
    rec["fix_type"] = np.where(ready, 3, 1)
    rec["satellites_visible"] = np.where(ready, 12, 0)
    rec["alt_ellipsoid"] = np.where(ready, alt_mm, 0)
    rec["h_acc"] = np.where(ready, 500, 0)
    rec["v_acc"] = np.where(ready, 800, 0)
    rec["vel_acc"] = np.where(ready, 200, 0)
    rec["hdg_acc"] = 0
    rec["yaw"] = 0
    return _split(rec)


BatchBuilder = Callable[["Snapshot", np.ndarray], "list[bytes | None]"]
BATCH_BUILDERS: dict[int, BatchBuilder] = {
    STREAM_INDEX[mavlink2.MAVLINK_MSG_ID_ATTITUDE]: _attitude,
    STREAM_INDEX[mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION]: _attitude_quaternion,
    STREAM_INDEX[mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT]: _global_position_int,
    STREAM_INDEX[mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU]: _highres_imu,
    STREAM_INDEX[mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED]: _local_position_ned,
    STREAM_INDEX[mavlink2.MAVLINK_MSG_ID_ODOMETRY]: _odometry,
    STREAM_INDEX[mavlink2.MAVLINK_MSG_ID_ALTITUDE]: _altitude,
    STREAM_INDEX[mavlink2.MAVLINK_MSG_ID_ATTITUDE_TARGET]: _attitude_target,
    STREAM_INDEX[mavlink2.MAVLINK_MSG_ID_DISTANCE_SENSOR]: _distance_sensor,
    STREAM_INDEX[mavlink2.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW]: _servo_output_raw,
    STREAM_INDEX[mavlink2.MAVLINK_MSG_ID_TIMESYNC]: _timesync,
    STREAM_INDEX[mavlink2.MAVLINK_MSG_ID_VFR_HUD]: _vfr_hud,
    STREAM_INDEX[mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT]: _gps_raw_int,
}
"""Stream index -> batch builder (the payloads of the due vehicles, in the order given)."""
