"""Message schemas shared by ``sitl_stub`` and ``swarmgcs`` on Zenoh (docs/zenoh.md).

The only module both sides import on the live path. Every payload is a versioned msgspec Struct
encoded as JSON, carrying its sim-time stamp ``t_s`` and the ``sender`` that published it. Field
names carry units and frames: ``pos_enu_m`` is in the mission ENU frame (x east, y north, z up,
metres, origin at the mission's geodetic origin).

Key expressions, under a configurable prefix (``<prefix>/<key>``):

- ``target/truth``: :class:`TargetTruth` (the simulated target, ground truth)
- ``uav/<id>/truth``: :class:`VehicleTruth` (``id`` is the vehicle index 0..N-1; sysid = id + 1)
- ``clock``: :class:`Clock` (sim time)
- ``uav/<id>/sense/target``: :class:`SensedTarget` (UVDAR-like relative position of the target)
- ``uav/<id>/sense/neighbors``: :class:`SensedNeighbors` (neighbours within the detection radius)
- ``uav/<id>/sense/frame``: :class:`SensedFrame` (both of the above in one message: what sitl_stub sends)
- ``uav/<id>/state``: :class:`AgentState` (a decentralised agent's shared state)

Relative positions (``rel_pos_enu_m``) are world-aligned (mission ENU axes) and point from the
sensing vehicle to the object: ``object position - own position``. For a neighbour j seen by
vehicle i the offset of eq. 5 is ``z_i - z_j = x_i - x_j = -rel_pos_enu_m``.

Decoding is strict: a payload of the wrong shape, type or version raises :class:`SchemaError`.
"""

from __future__ import annotations

from typing import TypeVar

import msgspec

__all__ = [
    "SCHEMA_VERSION",
    "AgentState",
    "Clock",
    "Message",
    "Neighbor",
    "SchemaError",
    "SensedFrame",
    "SensedNeighbors",
    "SensedTarget",
    "TargetTruth",
    "VehicleTruth",
    "decode",
    "encode",
    "key_agent_state",
    "key_clock",
    "key_sense_frame",
    "key_sense_neighbors",
    "key_sense_target",
    "key_target_truth",
    "key_vehicle_truth",
]

SCHEMA_VERSION = 1


class SchemaError(ValueError):
    """A payload that does not decode as the expected message (shape, type, version)."""


class TargetTruth(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The simulated target's true state (mission ENU)."""

    t_s: float
    sender: str
    pos_enu_m: tuple[float, float, float]
    vel_enu_m_s: tuple[float, float, float]
    acc_enu_m_s2: tuple[float, float, float]
    v: int = SCHEMA_VERSION


class VehicleTruth(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One vehicle's true state (mission ENU; attitude roll/pitch/yaw of body FRD vs NED)."""

    t_s: float
    sender: str
    id: int
    sysid: int
    pos_enu_m: tuple[float, float, float]
    vel_enu_m_s: tuple[float, float, float]
    euler_rad: tuple[float, float, float]
    armed: bool
    on_ground: bool
    mode: str
    v: int = SCHEMA_VERSION


class Clock(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Simulation clock: sim time and the requested speed factor (sim seconds per wall second)."""

    t_s: float
    sender: str
    speed: float
    v: int = SCHEMA_VERSION


class SensedTarget(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One vehicle's relative measurement of the target at sim time ``t_s``.

    ``rel_pos_enu_m`` = target − own position, world-aligned (ENU axes). The 1-σ noise is given
    in spherical terms: ``range_sigma_m`` along the line of sight, ``bearing_sigma_rad`` on each
    of the two perpendicular directions. ``valid = False``: the sensor ran but did not detect
    the target (out of range, occluded, missed frame); ``rel_pos_enu_m`` is then meaningless.
    """

    t_s: float
    sender: str
    id: int
    rel_pos_enu_m: tuple[float, float, float]
    range_sigma_m: float
    bearing_sigma_rad: float
    valid: bool
    v: int = SCHEMA_VERSION


class Neighbor(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One detected neighbour: its vehicle id and relative position (neighbour − own, ENU axes)."""

    id: int
    rel_pos_enu_m: tuple[float, float, float]


class SensedNeighbors(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The neighbours one vehicle detects at sim time ``t_s`` (possibly none)."""

    t_s: float
    sender: str
    id: int
    neighbors: list[Neighbor]
    v: int = SCHEMA_VERSION


class SensedFrame(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One vehicle's whole sensor frame at sim time ``t_s``: the fields of :class:`SensedTarget`
    and the ``neighbors`` of :class:`SensedNeighbors` in one message (half the messages of the
    two keys; a receiver treats it as those two, :meth:`split`)."""

    t_s: float
    sender: str
    id: int
    rel_pos_enu_m: tuple[float, float, float]
    range_sigma_m: float
    bearing_sigma_rad: float
    valid: bool
    neighbors: list[Neighbor]
    v: int = SCHEMA_VERSION

    def split(self) -> tuple[SensedTarget, SensedNeighbors]:
        return (SensedTarget(t_s=self.t_s, sender=self.sender, id=self.id, rel_pos_enu_m=self.rel_pos_enu_m,
                             range_sigma_m=self.range_sigma_m, bearing_sigma_rad=self.bearing_sigma_rad,
                             valid=self.valid, v=self.v),
                SensedNeighbors(t_s=self.t_s, sender=self.sender, id=self.id, neighbors=self.neighbors, v=self.v))


class AgentState(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A decentralised agent's shared state (``uav/<id>/state``), mission ENU."""

    t_s: float
    sender: str
    id: int
    pos_enu_m: tuple[float, float, float]
    vel_enu_m_s: tuple[float, float, float]
    phase: str
    captured: bool = False  # the agent's own vehicle is contained (1 < s <= c^2) and has held it
    v: int = SCHEMA_VERSION


Message = TargetTruth | VehicleTruth | Clock | SensedTarget | SensedNeighbors | SensedFrame | AgentState

_T = TypeVar("_T", TargetTruth, VehicleTruth, Clock, SensedTarget, SensedNeighbors, SensedFrame, AgentState)
_encoder = msgspec.json.Encoder()


def encode(msg: Message) -> bytes:
    """JSON bytes of a message."""
    return _encoder.encode(msg)


def decode(data: bytes | bytearray | memoryview, kind: type[_T]) -> _T:
    """Decode ``data`` as ``kind``; raises SchemaError naming what is wrong."""
    try:
        msg = msgspec.json.decode(bytes(data), type=kind)
    except (msgspec.ValidationError, msgspec.DecodeError) as err:
        raise SchemaError(f"{kind.__name__}: {err}") from None
    if msg.v != SCHEMA_VERSION:
        raise SchemaError(f"{kind.__name__}: version {msg.v}, expected {SCHEMA_VERSION}")
    return msg


def key_target_truth(prefix: str) -> str:
    return f"{prefix.rstrip('/')}/target/truth"


def key_vehicle_truth(prefix: str, vehicle_id: int) -> str:
    return f"{prefix.rstrip('/')}/uav/{vehicle_id}/truth"


def key_clock(prefix: str) -> str:
    return f"{prefix.rstrip('/')}/clock"


def key_sense_target(prefix: str, vehicle_id: int) -> str:
    return f"{prefix.rstrip('/')}/uav/{vehicle_id}/sense/target"


def key_sense_neighbors(prefix: str, vehicle_id: int) -> str:
    return f"{prefix.rstrip('/')}/uav/{vehicle_id}/sense/neighbors"


def key_sense_frame(prefix: str, vehicle_id: int) -> str:
    return f"{prefix.rstrip('/')}/uav/{vehicle_id}/sense/frame"


def key_agent_state(prefix: str, vehicle_id: int) -> str:
    return f"{prefix.rstrip('/')}/uav/{vehicle_id}/state"
