"""Offboard setpoints: SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT to the commander's ``Setpoint``.

Owns PX4's reading of the setpoint messages (``mavlink_receiver.cpp``): the type_mask bits (a
masked field is NaN), the frames accepted (LOCAL_NED and BODY_NED; GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT,
GLOBAL_TERRAIN_ALT_INT), the addressing, MAV_FWDEXTSP, and the rejections (a used field not finite,
force, everything ignored), each rejection a counted STATUSTEXT. Accepted setpoints go to the
vehicle's commander in world NED. Handlers take the vehicle endpoint they serve.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink2

from sitl_stub.modes import Setpoint
from sitl_stub.wire import COMPID

if TYPE_CHECKING:
    from sitl_stub.endpoint import VehicleEndpoint
    from sitl_stub.link import Link

__all__ = ["on_set_attitude_target", "on_set_position_target_global_int", "on_set_position_target_local_ned"]

# type_mask bits of SET_POSITION_TARGET_*
_M_X, _M_Y, _M_Z, _M_VX, _M_VY, _M_VZ, _M_AX, _M_AY, _M_AZ = 1, 2, 4, 8, 16, 32, 64, 128, 256
_M_FORCE, _M_YAW, _M_YAW_RATE = 512, 1024, 2048
_M_POS, _M_VEL, _M_ACC = _M_X | _M_Y | _M_Z, _M_VX | _M_VY | _M_VZ, _M_AX | _M_AY | _M_AZ
_USED_BITS = (_M_X, _M_Y, _M_Z, _M_VX, _M_VY, _M_VZ, _M_AX, _M_AY, _M_AZ, _M_YAW, _M_YAW_RATE)


def _finite(values: Sequence[float]) -> bool:
    return all(math.isfinite(v) for v in values)


def _reject_setpoint(ep: VehicleEndpoint, text: str) -> None:
    ep.hub.stats_setpoints_rejected += 1
    ep.statustext(2, text)


def on_set_position_target_local_ned(ep: VehicleEndpoint, msg: mavlink2.MAVLink_message, link: Link) -> None:
    if ep.params.get_int("MAV_FWDEXTSP") != 1:
        return
    if msg.target_system not in (0, ep.sysid) or msg.target_component not in (0, COMPID):
        return
    frame = msg.coordinate_frame
    name = "SET_POSITION_TARGET_LOCAL_NED"
    if frame not in (1, 8):
        _reject_setpoint(ep, f"{name} frame {frame} unsupported")
        return
    tm = int(msg.type_mask)
    pos = [math.nan if tm & b else v for b, v in ((_M_X, msg.x), (_M_Y, msg.y), (_M_Z, msg.z))]
    vel = [math.nan if tm & b else v for b, v in ((_M_VX, msg.vx), (_M_VY, msg.vy), (_M_VZ, msg.vz))]
    acc = [math.nan if tm & b else v for b, v in ((_M_AX, msg.afx), (_M_AY, msg.afy), (_M_AZ, msg.afz))]
    yaw = math.nan if tm & _M_YAW else msg.yaw
    yaw_rate = math.nan if tm & _M_YAW_RATE else msg.yaw_rate
    _offboard(ep, name, frame, tm, pos, vel, acc, yaw, yaw_rate)


def on_set_position_target_global_int(ep: VehicleEndpoint, msg: mavlink2.MAVLink_message, link: Link) -> None:
    if ep.params.get_int("MAV_FWDEXTSP") != 1:
        return
    if msg.target_system not in (0, ep.sysid) or msg.target_component not in (0, COMPID):
        return
    frame = msg.coordinate_frame
    name = "SET_POSITION_TARGET_GLOBAL_INT"
    if frame not in (5, 6, 11):
        _reject_setpoint(ep, f"{name} frame {frame} unsupported")
        return
    c = ep.commander
    if frame in (6, 11) and not c.ready:
        return  # relative altitude with no valid home: silently dropped (PX4)
    tm = int(msg.type_mask)
    pos = [math.nan, math.nan, math.nan]
    if (tm & (_M_X | _M_Y | _M_Z)) != (_M_X | _M_Y | _M_Z):
        alt = float(msg.alt)
        if tm & _M_Z:
            alt = c.home_alt_amsl_m  # placeholder, masked out below
        elif not math.isfinite(alt):
            _reject_setpoint(ep, f"{name} invalid: non-finite")
            return
        elif frame in (6, 11):
            alt += c.home_alt_amsl_m
        w = ep.hub.frames.geodetic_to_world(msg.lat_int / 1e7, msg.lon_int / 1e7, alt)
        local = ep.hub.frames.world_to_local_point(ep.index, (float(w[0]), float(w[1]), float(w[2])))
        pos = [math.nan if tm & b else v for b, v in zip((_M_X, _M_Y, _M_Z), local, strict=True)]
    vel = [math.nan if tm & b else v for b, v in ((_M_VX, msg.vx), (_M_VY, msg.vy), (_M_VZ, msg.vz))]
    acc = [math.nan if tm & b else v for b, v in ((_M_AX, msg.afx), (_M_AY, msg.afy), (_M_AZ, msg.afz))]
    yaw = math.nan if tm & _M_YAW else msg.yaw
    yaw_rate = math.nan if tm & _M_YAW_RATE else msg.yaw_rate
    _offboard(ep, name, 1, tm, pos, vel, acc, yaw, yaw_rate)


def _offboard(ep: VehicleEndpoint, name: str, frame: int, tm: int, pos: list[float], vel: list[float], acc: list[float],
              yaw: float, yaw_rate: float) -> None:
    # NaN or inf in a field that the type_mask says is used: rejected (masked fields are NaN already).
    for b, v in zip(_USED_BITS, (*pos, *vel, *acc, yaw, yaw_rate), strict=True):
        if not tm & b and not math.isfinite(v):
            _reject_setpoint(ep, f"{name} invalid: non-finite")
            return
    has_acc = (tm & _M_ACC) != _M_ACC
    if (tm & _M_FORCE) and has_acc:
        _reject_setpoint(ep, f"{name} force not supported")
        return
    c = ep.commander
    if frame == 8:  # BODY_NED: velocity by yaw, acceleration by full attitude, no position
        snap = ep.hub.snapshot()
        e = snap.euler[ep.index]
        pos = [math.nan, math.nan, math.nan]
        cy, sy = math.cos(e[2]), math.sin(e[2])
        if not math.isnan(vel[0]) or not math.isnan(vel[1]):
            vx, vy = vel[0], vel[1]
            vel = [cy * vx - sy * vy, sy * vx + cy * vy, vel[2]]
        if has_acc and _finite(acc):
            R = snap.rot[ep.index]
            acc = [float(x) for x in R @ acc]
        if not math.isnan(yaw):
            yaw = math.remainder(yaw + e[2], 2 * math.pi)
    if (tm & _M_POS == _M_POS or frame == 8) and tm & _M_VEL == _M_VEL and not has_acc:
        _reject_setpoint(ep, f"{name} invalid: all ignored")
        return
    fr = ep.hub.frames
    i = ep.index
    sp = Setpoint(
        fr.local_to_world_point(i, (pos[0], pos[1], pos[2])),
        fr.local_to_world_vec(i, (vel[0], vel[1], vel[2])),
        fr.local_to_world_vec(i, (acc[0], acc[1], acc[2])),
        yaw, yaw_rate, tm, frame,
    )
    ep.hub.stats_setpoints_accepted += 1
    c.on_offboard_setpoint(sp)


def on_set_attitude_target(ep: VehicleEndpoint, msg: mavlink2.MAVLink_message, link: Link) -> None:
    if msg.target_system not in (0, ep.sysid):
        return
    if not ep.attitude_target_warned:
        ep.attitude_target_warned = True
        ep.statustext(4, "SET_ATTITUDE_TARGET is not supported by sitl_stub")
