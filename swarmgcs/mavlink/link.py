"""MAVLink connection (one transport, many vehicles) and the per-vehicle link.

This module gathers the public names of ``types.py`` (records, errors, the setpoint),
``vehicle.py`` (VehicleLink), ``stream.py`` (SetpointStream) and ``connection.py``
(MavlinkConnection); firmware specifics sit behind ``autopilot.py`` (PX4 in ``px4.py``) and the
untrusted-input checks in ``plausibility.py``.

``MavlinkConnection`` owns one transport, one codec and two named tasks in a TaskGroup
(``"{name}.receive"`` and ``"{name}.heartbeat"``); it demultiplexes received messages by sysid
into :class:`VehicleLink` objects, one per vehicle, created when an autopilot's HEARTBEAT is
first heard (or on demand with :meth:`MavlinkConnection.vehicle`).

``VehicleLink`` keeps the vehicle's telemetry (exposed as a frozen :class:`VehicleState`
snapshot; units in field names), lets callers ``await link.wait_for(predicate, timeout_s)``
instead of polling, and offers typed operations (arm, takeoff, set_mode, land, params, message
rates, offboard setpoints). Times are event-loop monotonic seconds (``loop.time()``).

Usage::

    async with MavlinkConnection("udpin://0.0.0.0:14540") as conn:
        v = await conn.wait_vehicle(1, timeout_s=10)
        await v.wait_for(lambda s: s.is_armable and s.has_3d_fix, timeout_s=30)
        await v.arm()
"""

from swarmgcs.mavlink.connection import MavlinkConnection, rejected_summary
from swarmgcs.mavlink.stream import SetpointStream
from swarmgcs.mavlink.types import (
    Attitude,
    Battery,
    GlobalPosition,
    GpsGlobalOrigin,
    GpsRaw,
    Heartbeat,
    HomePosition,
    LandedState,
    LinkStats,
    LocalNedSetpoint,
    LocalPositionNed,
    ParamError,
    ParamTimeout,
    ParamValue,
    StatusText,
    SysStatus,
    VehicleNotReady,
    VehicleState,
    WaitTimeout,
)
from swarmgcs.mavlink.vehicle import MessageSubscription, VehicleLink

__all__ = [
    "Attitude",
    "Battery",
    "GlobalPosition",
    "GpsGlobalOrigin",
    "GpsRaw",
    "Heartbeat",
    "HomePosition",
    "LandedState",
    "LinkStats",
    "LocalNedSetpoint",
    "LocalPositionNed",
    "MavlinkConnection",
    "MessageSubscription",
    "ParamError",
    "ParamTimeout",
    "ParamValue",
    "SetpointStream",
    "StatusText",
    "SysStatus",
    "VehicleLink",
    "VehicleNotReady",
    "VehicleState",
    "WaitTimeout",
    "rejected_summary",
]

