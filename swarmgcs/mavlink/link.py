"""MAVLink connection (one transport, many vehicles) and the per-vehicle link.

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

from __future__ import annotations

import asyncio
import collections
import contextlib
import enum
import logging
import math
from collections.abc import Callable, Collection, Iterator, Mapping
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Final, Generic, Self, TypeVar

from swarmgcs.mavlink.codec import (
    CodecStats,
    MavlinkCodec,
    decode_param_value,
    encode_param_value,
    mavlink2,
    message_id,
    param_id_bytes,
    param_value_bytes,
)
from swarmgcs.mavlink.commands import (
    CommandAck,
    CommandPolicy,
    CommandSender,
    CommandSenderStats,
    LinkClosed,
)
from swarmgcs.mavlink.plausibility import PlausibilityLimits, TelemetryGate
from swarmgcs.mavlink.px4 import Px4Mode, decode_custom_mode, do_set_mode_params, is_armed, mode_name
from swarmgcs.mavlink.transport import (
    Address,
    Endpoint,
    Transport,
    TransportClosed,
    TransportStats,
    open_transport,
    parse_url,
)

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
]

_log = logging.getLogger(__name__)

Vec3 = tuple[float, float, float]
OptVec3 = tuple[float | None, float | None, float | None]
MavMessage = Any

MAV_TYPE_GCS: Final = 6
MAV_AUTOPILOT_INVALID: Final = 8
MAV_STATE_ACTIVE: Final = 4
MAV_FRAME_LOCAL_NED: Final = 1
MAV_SYS_STATUS_SENSOR_3D_GYRO: Final = 0x01
MAV_SYS_STATUS_SENSOR_3D_ACCEL: Final = 0x02
MAV_SYS_STATUS_SENSOR_3D_MAG: Final = 0x04
MAV_SYS_STATUS_SENSOR_GPS: Final = 0x20
MAV_SYS_STATUS_PREARM_CHECK: Final = 0x10000000
_UINT16_MAX: Final = 0xFFFF
_FORCE_DISARM_MAGIC: Final = 21196.0

# SET_POSITION_TARGET_*_NED type_mask bits: a set bit means "ignore this field" (PX4 → NaN).
_POS_BITS: Final = (1, 2, 4)
_VEL_BITS: Final = (8, 16, 32)
_ACC_BITS: Final = (64, 128, 256)
_YAW_BIT: Final = 1024
_YAW_RATE_BIT: Final = 2048


# --------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------
class WaitTimeout(TimeoutError):
    """``wait_for`` (or a wait for a message) ran out of time."""


class VehicleNotReady(RuntimeError):
    """An operation needs telemetry the vehicle has not sent yet (e.g. HOME_POSITION)."""


class ParamError(Exception):
    """A parameter read/write failed."""

    def __init__(self, name: str, message: str) -> None:
        self.name = name
        super().__init__(f"parameter {name!r}: {message}")


class ParamTimeout(ParamError, TimeoutError):
    """No PARAM_VALUE came back after all retries (PX4 does not answer unknown names)."""


# --------------------------------------------------------------------------------------------
# Telemetry records (frozen; units in names; rx_t_s = loop time of reception)
# --------------------------------------------------------------------------------------------
class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE from EXTENDED_SYS_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


@dataclass(frozen=True, slots=True)
class Heartbeat:
    mav_type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int
    mode: Px4Mode | None
    armed: bool
    rx_t_s: float

    @property
    def mode_name(self) -> str:
        return mode_name(self.custom_mode)


@dataclass(frozen=True, slots=True)
class LocalPositionNed:
    time_boot_ms: int
    pos_ned_m: Vec3
    vel_ned_m_s: Vec3
    rx_t_s: float


@dataclass(frozen=True, slots=True)
class GlobalPosition:
    time_boot_ms: int
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    rel_alt_m: float
    vel_ned_m_s: Vec3
    heading_deg: float | None
    rx_t_s: float


@dataclass(frozen=True, slots=True)
class Attitude:
    time_boot_ms: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rates_rad_s: Vec3
    """(rollspeed, pitchspeed, yawspeed)."""
    rx_t_s: float


@dataclass(frozen=True, slots=True)
class SysStatus:
    sensors_present: int
    sensors_enabled: int
    sensors_health: int
    load_pct: float
    voltage_v: float | None
    current_a: float | None
    remaining_pct: int | None
    rx_t_s: float

    def _ok(self, bit: int) -> bool:
        return bool(self.sensors_present & bit) and bool(self.sensors_health & bit)

    @property
    def prearm_ok(self) -> bool:
        """MAVSDK's ``is_armable``: health bit MAV_SYS_STATUS_PREARM_CHECK (0x10000000)."""
        return bool(self.sensors_health & MAV_SYS_STATUS_PREARM_CHECK)

    @property
    def gps_ok(self) -> bool:
        """MAVSDK's ``is_global_position_ok``: GPS 0x20 in both present and health."""
        return self._ok(MAV_SYS_STATUS_SENSOR_GPS)

    @property
    def gyro_ok(self) -> bool:
        return bool(self.sensors_health & MAV_SYS_STATUS_SENSOR_3D_GYRO)

    @property
    def accel_ok(self) -> bool:
        return bool(self.sensors_health & MAV_SYS_STATUS_SENSOR_3D_ACCEL)

    @property
    def mag_ok(self) -> bool:
        return self._ok(MAV_SYS_STATUS_SENSOR_3D_MAG)


@dataclass(frozen=True, slots=True)
class GpsRaw:
    time_usec: int
    fix_type: int
    satellites: int | None
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    hdop: float | None
    rx_t_s: float

    @property
    def has_3d_fix(self) -> bool:
        return self.fix_type >= 3


@dataclass(frozen=True, slots=True)
class HomePosition:
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    pos_ned_m: Vec3
    rx_t_s: float


@dataclass(frozen=True, slots=True)
class GpsGlobalOrigin:
    """The vehicle's EKF origin: the geodetic point of its local NED (0, 0, 0)."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    rx_t_s: float


@dataclass(frozen=True, slots=True)
class Battery:
    voltage_v: float | None
    current_a: float | None
    remaining_pct: int | None
    source: str
    """"BATTERY_STATUS" or "SYS_STATUS" (used until a BATTERY_STATUS arrives, like MAVSDK)."""
    rx_t_s: float


@dataclass(frozen=True, slots=True)
class StatusText:
    severity: int
    text: str
    rx_t_s: float


@dataclass(frozen=True, slots=True)
class VehicleState:
    """Snapshot of everything known about one vehicle at loop time ``t_s``."""

    sysid: int
    compid: int
    t_s: float
    heartbeat: Heartbeat | None
    heartbeat_count: int
    landed_state: LandedState
    local_position: LocalPositionNed | None
    global_position: GlobalPosition | None
    attitude: Attitude | None
    sys_status: SysStatus | None
    gps: GpsRaw | None
    home: HomePosition | None
    gps_origin: GpsGlobalOrigin | None
    battery: Battery | None
    last_statustext: StatusText | None
    link_closed: bool = False
    implausible_since_s: float | None = None
    """While the newest LOCAL_POSITION_NED samples are being dropped as implausible: the loop time
    of the last accepted one (or of the first drop if none was ever accepted); None otherwise."""

    @property
    def heartbeat_age_s(self) -> float:
        """Seconds since the last autopilot HEARTBEAT at ``t_s``; inf if none yet."""
        return math.inf if self.heartbeat is None else self.t_s - self.heartbeat.rx_t_s

    @property
    def implausible_age_s(self) -> float:
        """Seconds the vehicle's position telemetry has been implausible (0 when it is not)."""
        return 0.0 if self.implausible_since_s is None else self.t_s - self.implausible_since_s

    @property
    def armed(self) -> bool:
        """From HEARTBEAT base_mode bit 128 only (never from the mode)."""
        return self.heartbeat is not None and self.heartbeat.armed

    @property
    def mode(self) -> Px4Mode | None:
        return None if self.heartbeat is None else self.heartbeat.mode

    @property
    def custom_mode(self) -> int | None:
        return None if self.heartbeat is None else self.heartbeat.custom_mode

    @property
    def system_status(self) -> int | None:
        return None if self.heartbeat is None else self.heartbeat.system_status

    @property
    def is_armable(self) -> bool:
        return self.sys_status is not None and self.sys_status.prearm_ok

    @property
    def has_3d_fix(self) -> bool:
        return self.gps is not None and self.gps.has_3d_fix

    @property
    def in_air(self) -> bool:
        return self.landed_state in (LandedState.IN_AIR, LandedState.TAKEOFF, LandedState.LANDING)

    def link_ok(self, max_heartbeat_age_s: float = 2.0) -> bool:
        """Heartbeats fresh and position telemetry not implausible for longer than the same age:
        a vehicle whose telemetry stays implausible looks lost, like one that is silent."""
        return (
            not self.link_closed
            and self.heartbeat_age_s <= max_heartbeat_age_s
            and self.implausible_age_s <= max_heartbeat_age_s
        )


@dataclass(frozen=True, slots=True)
class ParamValue:
    name: str
    value: float | int
    param_type: int
    index: int
    count: int


@dataclass(frozen=True, slots=True)
class LinkStats:
    transport: TransportStats
    codec: CodecStats
    commands: CommandSenderStats
    foreign_messages: int
    """Messages from sysids with no VehicleLink (GCSs, unknown systems), our own echoes, sysid 0."""
    handler_errors: int
    rejected: Mapping[str, int] = field(default_factory=dict)
    """Connection-level drops by reason (``phantom_sysid``); per-vehicle drops are on each VehicleLink."""


# --------------------------------------------------------------------------------------------
# Offboard setpoints
# --------------------------------------------------------------------------------------------
def _check_vec(name: str, vec: OptVec3 | None) -> str | None:
    """Raises on a wrong shape (a programming error); returns a problem for non-finite values (data)."""
    if vec is None:
        return None
    if len(vec) != 3:
        raise ValueError(f"{name} must have 3 components, got {len(vec)}")
    for v in vec:
        if v is not None and not math.isfinite(v):
            return f"{name} has a non-finite component: {vec!r}"
    return None


@dataclass(frozen=True, slots=True)
class LocalNedSetpoint:
    """A SET_POSITION_TARGET_LOCAL_NED (frame LOCAL_NED) setpoint; ``None`` = axis not controlled.

    Examples (with ``yaw_rad=0.0``): velocity + acceleration → type_mask 2055; x–y velocity and
    acceleration with z position (planar capture; PX4 holds altitude) → 2339; velocity only with
    yaw free → 3527.

    Construction never raises on values: a non-finite component (computed in flight from bad data)
    makes a setpoint that is not ``finite`` (``problem`` says why); :meth:`SetpointStream.update`
    refuses it and holds, :meth:`VehicleLink.send_setpoint` raises ``ValueError``. A wrong shape
    or a setpoint that controls no axis is a programming error: ``ValueError`` at construction.
    """

    pos_ned_m: OptVec3 | None = None
    vel_ned_m_s: OptVec3 | None = None
    acc_ned_m_s2: OptVec3 | None = None
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None
    _mask: int = field(default=0, init=False, repr=False, compare=False)
    problem: str | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        problems = [
            _check_vec("pos_ned_m", self.pos_ned_m),
            _check_vec("vel_ned_m_s", self.vel_ned_m_s),
            _check_vec("acc_ned_m_s2", self.acc_ned_m_s2),
        ]
        for name in ("yaw_rad", "yaw_rate_rad_s"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int | float) and math.isfinite(v)):
                problems.append(f"{name} must be finite or None, got {v!r}")
        mask = self._compute_mask()
        if mask & 0x1FF == 0x1FF:
            raise ValueError("setpoint controls no position, velocity or acceleration axis")
        object.__setattr__(self, "_mask", mask)  # frozen: computed once (sent up to 50 times a second)
        object.__setattr__(self, "problem", next((p for p in problems if p is not None), None))

    @property
    def finite(self) -> bool:
        """Every controlled component is finite (only such setpoints are ever sent)."""
        return self.problem is None

    @property
    def type_mask(self) -> int:
        return self._mask

    def _compute_mask(self) -> int:
        mask = 0
        for vec, bits in ((self.pos_ned_m, _POS_BITS), (self.vel_ned_m_s, _VEL_BITS), (self.acc_ned_m_s2, _ACC_BITS)):
            for i, bit in enumerate(bits):
                if vec is None or vec[i] is None:
                    mask |= bit
        if self.yaw_rad is None:
            mask |= _YAW_BIT
        if self.yaw_rate_rad_s is None:
            mask |= _YAW_RATE_BIT
        return mask

    def hold(self) -> LocalNedSetpoint:
        """Zero velocity and acceleration, keeping a commanded z position and yaw."""
        z = self.pos_ned_m[2] if self.pos_ned_m is not None else None
        return LocalNedSetpoint(
            pos_ned_m=(None, None, z) if z is not None else None,
            vel_ned_m_s=(0.0, 0.0, None if z is not None else 0.0),
            acc_ned_m_s2=(0.0, 0.0, None if z is not None else 0.0),
            yaw_rad=self.yaw_rad,
            yaw_rate_rad_s=None if self.yaw_rad is not None else (0.0 if self.yaw_rate_rad_s is not None else None),
        )


def _fields(vec: OptVec3 | None) -> Vec3:
    if vec is None:
        return (0.0, 0.0, 0.0)
    return (
        0.0 if vec[0] is None else float(vec[0]),
        0.0 if vec[1] is None else float(vec[1]),
        0.0 if vec[2] is None else float(vec[2]),
    )


# --------------------------------------------------------------------------------------------
# Mailboxes (scoped registrations)
# --------------------------------------------------------------------------------------------
T = TypeVar("T")


class _Mailbox(Generic[T]):
    """Bounded drop-oldest queue with a wake-up event and a closed state."""

    __slots__ = ("_maxsize", "closed_reason", "dropped", "event", "items")

    def __init__(self, maxsize: int) -> None:
        self.items: collections.deque[T] = collections.deque()
        self._maxsize = maxsize
        self.event = asyncio.Event()
        self.closed_reason: str | None = None
        self.dropped = 0

    def put(self, item: T) -> None:
        if len(self.items) >= self._maxsize:
            self.items.popleft()
            self.dropped += 1
        self.items.append(item)
        self.event.set()

    def close(self, reason: str) -> None:
        self.closed_reason = reason
        self.event.set()

    async def get_until(self, deadline: float) -> T | None:
        if not self.items and self.closed_reason is None:
            self.event.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout_at(deadline):
                    await self.event.wait()
        if self.items:
            return self.items.popleft()
        if self.closed_reason is not None:
            raise LinkClosed(self.closed_reason)
        return None


class MessageSubscription:
    """Received messages of one vehicle (all components), bounded, oldest dropped when full."""

    def __init__(self, box: _Mailbox[MavMessage]) -> None:
        self._box = box

    @property
    def dropped(self) -> int:
        return self._box.dropped

    def get_nowait(self) -> MavMessage | None:
        return self._box.items.popleft() if self._box.items else None

    async def get(self, timeout_s: float) -> MavMessage:
        """The next message; raises WaitTimeout, or LinkClosed once closed and drained."""
        msg = await self._box.get_until(asyncio.get_running_loop().time() + timeout_s)
        if msg is None:
            raise WaitTimeout(f"no message within {timeout_s} s")
        return msg


@dataclass(slots=True)
class _Matcher:
    predicate: Callable[[MavMessage], bool]
    box: _Mailbox[MavMessage]


# --------------------------------------------------------------------------------------------
# VehicleLink
# --------------------------------------------------------------------------------------------
class VehicleLink:
    """One vehicle (sysid) on a :class:`MavlinkConnection`: telemetry, waits, operations.

    Created by the connection; do not construct directly.
    """

    def __init__(self, conn: MavlinkConnection, sysid: int, compid: int) -> None:
        self._conn = conn
        self.sysid = sysid
        self.compid = compid
        self.name = f"vehicle{sysid}"
        self._loop = asyncio.get_running_loop()
        self._addr: Address | None = None
        self._gate = TelemetryGate(conn.plausibility)
        self.rejected: collections.Counter[str] = collections.Counter()
        """Frames of this sysid dropped, by reason: ``"<TYPE>:<reason>"`` from the plausibility gate
        (see swarmgcs.mavlink.plausibility), ``"address"`` for frames from another address than
        the pinned one."""
        self._rejected_sources: set[Address] = set()
        self._episode_t: dict[str, float] = {}
        self._implausible_since: float | None = None
        self.setpoints_refused = 0
        """Setpoints with a non-finite component refused by a SetpointStream (a hold was sent instead)."""
        self._updated = asyncio.Event()
        self._matchers: list[_Matcher] = []
        self._param_locks: dict[str, asyncio.Lock] = {}
        self.message_counts: collections.Counter[str] = collections.Counter()
        """Messages received from this sysid, by type name (all components)."""
        # telemetry
        self._hb: Heartbeat | None = None
        self._hb_count = 0
        self._landed = LandedState.UNDEFINED
        self._local: LocalPositionNed | None = None
        self._global: GlobalPosition | None = None
        self._attitude: Attitude | None = None
        self._sys_status: SysStatus | None = None
        self._gps: GpsRaw | None = None
        self._home: HomePosition | None = None
        self._origin: GpsGlobalOrigin | None = None
        self._battery: Battery | None = None
        self._statustext: StatusText | None = None
        self.autopilot_version: MavMessage | None = None

    def __repr__(self) -> str:
        return f"<VehicleLink sysid={self.sysid} compid={self.compid} on {self._conn.name}>"

    # -- state --------------------------------------------------------------------------------
    @property
    def state(self) -> VehicleState:
        return VehicleState(
            sysid=self.sysid,
            compid=self.compid,
            t_s=self._loop.time(),
            heartbeat=self._hb,
            heartbeat_count=self._hb_count,
            landed_state=self._landed,
            local_position=self._local,
            global_position=self._global,
            attitude=self._attitude,
            sys_status=self._sys_status,
            gps=self._gps,
            home=self._home,
            gps_origin=self._origin,
            battery=self._battery,
            last_statustext=self._statustext,
            link_closed=self._conn.closed,
            implausible_since_s=self._implausible_since,
        )

    @property
    def local_position(self) -> LocalPositionNed | None:
        """The newest LOCAL_POSITION_NED (what ``state.local_position`` gives, without building a
        whole snapshot: the control loop reads it for every vehicle at every tick)."""
        return self._local

    def loop_time(self) -> float:
        """The event-loop clock the ``rx_t_s`` stamps use (``state.t_s``)."""
        return self._loop.time()

    @property
    def address(self) -> Address | None:
        """The vehicle's pinned remote address (UDP links): learned from its first autopilot
        HEARTBEAT on this connection; frames with its sysid from any other address are dropped
        (``rejected["address"]``). None before that and on stream links (TCP, serial)."""
        return self._addr

    @property
    def reanchored(self) -> int:
        """Times a self-consistent run of rejected samples was taken as the vehicle's new track."""
        return self._gate.reanchored

    def heartbeat_age_s(self) -> float:
        return math.inf if self._hb is None else self._loop.time() - self._hb.rx_t_s

    async def wait_for(
        self, predicate: Callable[[VehicleState], bool], timeout_s: float, *, what: str = ""
    ) -> VehicleState:
        """Wait until ``predicate(state)`` holds; returns that state.

        Re-evaluated on every telemetry update and at least every 0.25 s (so predicates on
        ``heartbeat_age_s`` work). Raises :class:`WaitTimeout` or :class:`LinkClosed`.
        """
        deadline = self._loop.time() + timeout_s
        state = self.state
        while not predicate(state):
            if self._conn.closed:
                raise LinkClosed(self._conn.close_reason)
            remaining = deadline - self._loop.time()
            if remaining <= 0:
                raise WaitTimeout(
                    f"{self.name}: {what or 'condition'} not met within {timeout_s} s "
                    f"(heartbeat age {state.heartbeat_age_s:.1f} s, mode "
                    f"{state.heartbeat.mode_name if state.heartbeat else '?'}, armed {state.armed})"
                )
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(min(remaining, 0.25)):
                    await self._updated.wait()
            state = self.state
        return state

    async def wait_heartbeat(self, timeout_s: float) -> VehicleState:
        """Wait for the next autopilot HEARTBEAT."""
        count = self._hb_count
        return await self.wait_for(lambda s: s.heartbeat_count > count, timeout_s, what="a heartbeat")

    @contextlib.contextmanager
    def subscribe(self, types: Collection[str] | None = None, *, maxsize: int = 256) -> Iterator[MessageSubscription]:
        """Scoped subscription to this sysid's raw messages (type names, e.g. ``{"STATUSTEXT"}``)."""
        wanted = frozenset(types) if types is not None else None

        def pred(msg: MavMessage) -> bool:
            return wanted is None or msg.get_type() in wanted

        with self._expect(pred, maxsize=maxsize) as box:
            yield MessageSubscription(box)

    # -- commands -----------------------------------------------------------------------------
    async def command_long(
        self, command: int, params: tuple[float, ...] | list[float] = (), *, policy: CommandPolicy | None = None
    ) -> CommandAck:
        """Raw COMMAND_LONG to this vehicle's autopilot; unset params NaN."""
        return await self._conn.commands.command_long(self.sysid, self.compid, command, params, policy=policy)

    async def command_int(
        self,
        command: int,
        *,
        frame: int,
        params: tuple[float, ...] | list[float] = (),
        x: int = 0,
        y: int = 0,
        z: float = math.nan,
        policy: CommandPolicy | None = None,
    ) -> CommandAck:
        return await self._conn.commands.command_int(
            self.sysid, self.compid, command, frame=frame, params=params, x=x, y=y, z=z, policy=policy
        )

    async def arm(self, *, policy: CommandPolicy | None = None) -> CommandAck:
        """MAV_CMD_COMPONENT_ARM_DISARM p1=1. PX4 answers TEMPORARILY_REJECTED when checks fail."""
        return await self.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), policy=policy)

    async def disarm(self, force: bool = False, *, policy: CommandPolicy | None = None) -> CommandAck:
        """p1=0; ``force`` adds p2=21196 (PX4 then skips the landed check: a kill in the air)."""
        params = (0.0, _FORCE_DISARM_MAGIC) if force else (0.0,)
        return await self.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, params, policy=policy)

    async def takeoff(self, alt_m: float | None = None, *, policy: CommandPolicy | None = None) -> CommandAck:
        """MAV_CMD_NAV_TAKEOFF to ``alt_m`` metres above home, or to MIS_TAKEOFF_ALT if None.

        PX4 reads param7 as an AMSL altitude (navigator takeoff.cpp), so a relative altitude is
        converted with HOME_POSITION; raises :class:`VehicleNotReady` if no home is known yet.
        ``None`` sends param7 = NaN, as MAVSDK does.
        """
        if alt_m is None:
            return await self.takeoff_amsl(None, policy=policy)
        if not math.isfinite(alt_m):
            raise ValueError(f"takeoff altitude must be finite, got {alt_m!r}")
        if self._home is None:
            raise VehicleNotReady(f"{self.name}: no HOME_POSITION yet; cannot convert {alt_m} m above home to AMSL")
        return await self.takeoff_amsl(self._home.alt_amsl_m + alt_m, policy=policy)

    async def takeoff_amsl(self, alt_amsl_m: float | None, *, policy: CommandPolicy | None = None) -> CommandAck:
        """MAV_CMD_NAV_TAKEOFF with param7 = ``alt_amsl_m`` (NaN if None); other params NaN."""
        p7 = math.nan if alt_amsl_m is None else float(alt_amsl_m)
        params = (math.nan,) * 6 + (p7,)
        return await self.command_long(mavlink2.MAV_CMD_NAV_TAKEOFF, params, policy=policy)

    async def set_mode(
        self, mode: Px4Mode, *, confirm_timeout_s: float | None = None, policy: CommandPolicy | None = None
    ) -> CommandAck:
        """MAV_CMD_DO_SET_MODE (p1=1 custom, p2 main, p3 sub).

        With ``confirm_timeout_s`` also waits for a HEARTBEAT showing the mode (WaitTimeout).
        """
        ack = await self.command_long(mavlink2.MAV_CMD_DO_SET_MODE, do_set_mode_params(mode), policy=policy)
        if confirm_timeout_s is not None:
            await self.wait_for(lambda s: s.mode is mode, confirm_timeout_s, what=f"heartbeat in {mode.label}")
        return ack

    async def hold(self, *, confirm_timeout_s: float | None = None, policy: CommandPolicy | None = None) -> CommandAck:
        """Hold = AUTO.LOITER via DO_SET_MODE (as MAVSDK's hold())."""
        return await self.set_mode(Px4Mode.AUTO_LOITER, confirm_timeout_s=confirm_timeout_s, policy=policy)

    async def return_to_launch(
        self, *, confirm_timeout_s: float | None = None, policy: CommandPolicy | None = None
    ) -> CommandAck:
        return await self.set_mode(Px4Mode.AUTO_RTL, confirm_timeout_s=confirm_timeout_s, policy=policy)

    async def land(self, *, policy: CommandPolicy | None = None) -> CommandAck:
        """MAV_CMD_NAV_LAND with all params NaN (land where it is)."""
        return await self.command_long(mavlink2.MAV_CMD_NAV_LAND, (math.nan,) * 7, policy=policy)

    async def set_message_interval(
        self, msg_id: int, rate_hz: float | None, *, policy: CommandPolicy | None = None
    ) -> CommandAck:
        """MAV_CMD_SET_MESSAGE_INTERVAL: ``rate_hz`` > 0 sets it, 0 stops the stream, None restores
        the default. Unused params are NaN (PX4 fails the command if param3/4/7 are nonzero)."""
        if rate_hz is None:
            interval_us = 0.0
        elif rate_hz == 0:
            interval_us = -1.0
        elif math.isfinite(rate_hz) and rate_hz > 0:
            interval_us = 1e6 / rate_hz
        else:
            raise ValueError(f"rate_hz must be > 0, 0 (stop) or None (default), got {rate_hz!r}")
        return await self.command_long(
            mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), interval_us), policy=policy
        )

    async def request_message(
        self,
        msg_id: int,
        *,
        wait_s: float | None = None,
        params: tuple[float, ...] = (),
        policy: CommandPolicy | None = None,
    ) -> MavMessage | None:
        """MAV_CMD_REQUEST_MESSAGE (512). With ``wait_s``, also waits for (and returns) the message
        itself from the autopilot component; the matcher is registered before the command is sent."""
        if len(params) > 6:
            raise ValueError("at most 6 extra params")

        def pred(msg: MavMessage) -> bool:
            return bool(message_id(msg) == msg_id and msg.get_srcComponent() == self.compid)

        with self._expect(pred, maxsize=4) as box:
            await self.command_long(mavlink2.MAV_CMD_REQUEST_MESSAGE, (float(msg_id), *params), policy=policy)
            if wait_s is None:
                return None
            msg = await box.get_until(self._loop.time() + wait_s)
            if msg is None:
                raise WaitTimeout(f"{self.name}: message {msg_id} not received within {wait_s} s of the request")
            return msg

    # -- parameters ---------------------------------------------------------------------------
    async def param_get(self, name: str, *, timeout_s: float = 0.5, retries: int = 3) -> ParamValue:
        """PARAM_REQUEST_READ by name; PX4 bytewise encoding decoded (INT32 → int)."""
        pid = param_id_bytes(name)
        async with self._param_lock(name):
            with self._expect(self._param_pred(name), maxsize=8) as box:
                for _attempt in range(retries + 1):
                    self._send(mavlink2.MAVLink_param_request_read_message(self.sysid, self.compid, pid, -1))
                    msg = await box.get_until(self._loop.time() + timeout_s)
                    if msg is not None:
                        return _param_value(msg)
        raise ParamTimeout(name, f"no PARAM_VALUE after {retries + 1} requests")

    async def param_set(
        self,
        name: str,
        value: float | int,
        *,
        param_type: int | None = None,
        timeout_s: float = 0.5,
        retries: int = 4,
    ) -> ParamValue:
        """PARAM_SET with PX4 bytewise encoding, confirmed by the PARAM_VALUE echo.

        ``param_type`` defaults to INT32 for ``int`` and REAL32 for ``float`` values (it must
        match the parameter's type on the vehicle). Raises :class:`ParamError` if the vehicle
        echoes a different value, :class:`ParamTimeout` if it never answers.
        """
        if param_type is None:
            if isinstance(value, bool):
                raise TypeError("bool is not a parameter value; pass 0 or 1")
            param_type = mavlink2.MAV_PARAM_TYPE_INT32 if isinstance(value, int) else mavlink2.MAV_PARAM_TYPE_REAL32
        want = encode_param_value(value, param_type)
        codec = self._conn.codec
        other: ParamValue | None = None
        async with self._param_lock(name):
            with self._expect(self._param_pred(name), maxsize=8) as box:
                for _attempt in range(retries + 1):
                    # Re-encoded per try: a signed frame must not be replayed with an old timestamp.
                    data = codec.encode_param_set(self.sysid, self.compid, name, value, param_type)
                    self._conn._send_bytes(data, self._addr)
                    deadline = self._loop.time() + timeout_s
                    msg = await box.get_until(deadline)
                    while msg is not None:
                        if param_value_bytes(msg) == want:
                            return _param_value(msg)
                        other = _param_value(msg)
                        msg = await box.get_until(deadline)
        if other is not None:
            raise ParamError(name, f"vehicle kept {other.value!r} (type {other.param_type}) instead of {value!r}")
        raise ParamTimeout(name, f"no PARAM_VALUE echo after {retries + 1} PARAM_SETs")

    def _param_pred(self, name: str) -> Callable[[MavMessage], bool]:
        def pred(msg: MavMessage) -> bool:
            return bool(
                msg.get_type() == "PARAM_VALUE" and msg.get_srcComponent() == self.compid and msg.param_id == name
            )

        return pred

    def _param_lock(self, name: str) -> asyncio.Lock:
        return self._param_locks.setdefault(name, asyncio.Lock())

    # -- offboard setpoints -------------------------------------------------------------------
    def send_setpoint(self, setpoint: LocalNedSetpoint) -> int:
        """Send one SET_POSITION_TARGET_LOCAL_NED (frame 1, targeted at this autopilot).

        Returns the type_mask. Raises LinkClosed when the link is closed, ValueError for a setpoint
        with a non-finite component (nothing is sent; a :class:`SetpointStream` holds instead).
        """
        if setpoint.problem is not None:
            raise ValueError(f"{self.name}: setpoint not sent: {setpoint.problem}")
        mask = setpoint.type_mask
        x, y, z = _fields(setpoint.pos_ned_m)
        vx, vy, vz = _fields(setpoint.vel_ned_m_s)
        ax, ay, az = _fields(setpoint.acc_ned_m_s2)
        yaw = 0.0 if setpoint.yaw_rad is None else float(setpoint.yaw_rad)
        yaw_rate = 0.0 if setpoint.yaw_rate_rad_s is None else float(setpoint.yaw_rate_rad_s)
        msg = mavlink2.MAVLink_set_position_target_local_ned_message(
            self._conn.time_boot_ms(),
            self.sysid,
            self.compid,
            MAV_FRAME_LOCAL_NED,
            mask,
            x, y, z, vx, vy, vz, ax, ay, az,
            yaw,
            yaw_rate,
        )  # fmt: skip
        self._send(msg)
        return mask

    def send_setpoint_local_ned(
        self,
        *,
        pos_ned_m: OptVec3 | None = None,
        vel_ned_m_s: OptVec3 | None = None,
        acc_ned_m_s2: OptVec3 | None = None,
        yaw_rad: float | None = None,
        yaw_rate_rad_s: float | None = None,
    ) -> int:
        """Keyword form of :meth:`send_setpoint`; e.g. planar capture (mask 2339)::

        link.send_setpoint_local_ned(pos_ned_m=(None, None, -10.0), vel_ned_m_s=(vx, vy, None),
                                     acc_ned_m_s2=(ax, ay, None), yaw_rad=0.0)
        """
        return self.send_setpoint(
            LocalNedSetpoint(
                pos_ned_m=pos_ned_m,
                vel_ned_m_s=vel_ned_m_s,
                acc_ned_m_s2=acc_ned_m_s2,
                yaw_rad=yaw_rad,
                yaw_rate_rad_s=yaw_rate_rad_s,
            )
        )

    def setpoint_stream(self, rate_hz: float = 20.0, max_age_s: float = 0.25) -> SetpointStream:
        """An async context manager streaming setpoints with a stale-setpoint hold (see SetpointStream)."""
        return SetpointStream(self, rate_hz=rate_hz, max_age_s=max_age_s)

    # -- internals ----------------------------------------------------------------------------
    def _send(self, msg: MavMessage) -> None:
        self._conn._send_message(msg, self._addr)

    @contextlib.contextmanager
    def _expect(self, predicate: Callable[[MavMessage], bool], *, maxsize: int) -> Iterator[_Mailbox[MavMessage]]:
        box: _Mailbox[MavMessage] = _Mailbox(maxsize)
        if self._conn.closed:
            box.close(self._conn.close_reason)
        matcher = _Matcher(predicate, box)
        self._matchers.append(matcher)
        try:
            yield box
        finally:
            self._matchers.remove(matcher)

    def _notify(self) -> None:
        self._updated.set()
        self._updated.clear()

    def _on_closed(self, reason: str) -> None:
        for matcher in self._matchers:
            matcher.box.close(reason)
        self._notify()

    def _handle(self, msg: MavMessage, addr: Address | None) -> None:
        mtype: str = msg.get_type()
        autopilot = msg.get_srcComponent() == self.compid
        pin = False
        if addr is not None and addr != self._addr:
            if self._addr is not None and not self._conn._address_change_allowed(self, msg, addr):
                self._reject_address(addr, mtype)
                return
            # not pinned yet: the first autopilot HEARTBEAT pins (once it passes the gate, below)
            pin = self._addr is not None or (autopilot and mtype == "HEARTBEAT")
        now = self._loop.time()
        if autopilot:
            reason = self._gate.check(mtype, msg, now)
            if reason is not None:
                self._reject_sample(mtype, reason, now)
                return
            if mtype == "LOCAL_POSITION_NED":
                self._implausible_since = None
        if pin:
            if self._addr is None:
                _log.info("%s: address pinned to %s", self.name, _fmt_addr(addr))
            else:
                _log.warning("%s: address moved %s → %s (signed)", self.name, _fmt_addr(self._addr), _fmt_addr(addr))
            self._addr = addr
        self.message_counts[mtype] += 1
        for matcher in tuple(self._matchers):
            if matcher.predicate(msg):
                matcher.box.put(msg)
        if not autopilot:
            return
        handler = _HANDLERS.get(mtype)
        if handler is not None:
            handler(self, msg, now)
            self._notify()

    def _reject_address(self, addr: Address, mtype: str) -> None:
        self.rejected["address"] += 1
        if addr in self._rejected_sources or len(self._rejected_sources) >= _MAX_EVENT_SOURCES:
            return
        self._rejected_sources.add(addr)
        _log.warning(
            "%s: dropping frames with its sysid from %s (pinned to %s), first a %s",
            self.name, _fmt_addr(addr), _fmt_addr(self._addr), mtype,
        )
        self._conn._event("address_rejected", self.sysid, {"source": _fmt_addr(addr), "pinned": _fmt_addr(self._addr),
                                                           "message": mtype})

    def _reject_sample(self, mtype: str, reason: str, now: float) -> None:
        key = f"{mtype}:{reason}"
        self.rejected[key] += 1
        if mtype == "LOCAL_POSITION_NED" and self._implausible_since is None:
            self._implausible_since = self._local.rx_t_s if self._local is not None else now
        # one line per episode: a drop after EPISODE_GAP_S without one of this type starts a new one
        last = self._episode_t.get(mtype)
        self._episode_t[mtype] = now
        if last is None or now - last > _EPISODE_GAP_S:
            _log.warning("%s: implausible %s (%s): dropped (%d so far)", self.name, mtype, reason, self.rejected[key])
            self._conn._event("telemetry_rejected", self.sysid, {"message": mtype, "reason": reason,
                                                                 "count": self.rejected[key]})

    # Telemetry handlers: (self, msg, rx_t_s). Listed in _HANDLERS below.
    def _on_heartbeat(self, m: MavMessage, t: float) -> None:
        prev = self._hb
        hb = Heartbeat(
            mav_type=int(m.type),
            autopilot=int(m.autopilot),
            base_mode=int(m.base_mode),
            custom_mode=int(m.custom_mode),
            system_status=int(m.system_status),
            mode=decode_custom_mode(int(m.custom_mode)),
            armed=is_armed(int(m.base_mode)),
            rx_t_s=t,
        )
        self._hb = hb
        self._hb_count += 1
        if prev is None:
            _log.info("%s: first heartbeat, mode %s, armed %s", self.name, hb.mode_name, hb.armed)
        elif prev.custom_mode != hb.custom_mode or prev.armed != hb.armed:
            _log.info("%s: mode %s → %s, armed %s → %s", self.name, prev.mode_name, hb.mode_name, prev.armed, hb.armed)
        self._conn._notify()

    def _on_sys_status(self, m: MavMessage, t: float) -> None:
        voltage = None if int(m.voltage_battery) == _UINT16_MAX else int(m.voltage_battery) / 1000.0
        current = None if int(m.current_battery) < 0 else int(m.current_battery) / 100.0
        remaining = None if int(m.battery_remaining) < 0 else int(m.battery_remaining)
        self._sys_status = SysStatus(
            sensors_present=int(m.onboard_control_sensors_present),
            sensors_enabled=int(m.onboard_control_sensors_enabled),
            sensors_health=int(m.onboard_control_sensors_health),
            load_pct=int(m.load) / 10.0,
            voltage_v=voltage,
            current_a=current,
            remaining_pct=remaining,
            rx_t_s=t,
        )
        if self._battery is None or self._battery.source == "SYS_STATUS":
            self._battery = Battery(voltage, current, remaining, "SYS_STATUS", t)

    def _on_extended_sys_state(self, m: MavMessage, t: float) -> None:
        value = int(m.landed_state)
        if value != 0:  # 0 = undefined: keep the previous value (MAVSDK)
            try:
                self._landed = LandedState(value)
            except ValueError:
                _log.debug("%s: unknown landed_state %d", self.name, value)

    def _on_local_position_ned(self, m: MavMessage, t: float) -> None:
        self._local = LocalPositionNed(
            time_boot_ms=int(m.time_boot_ms),
            pos_ned_m=(float(m.x), float(m.y), float(m.z)),
            vel_ned_m_s=(float(m.vx), float(m.vy), float(m.vz)),
            rx_t_s=t,
        )

    def _on_global_position_int(self, m: MavMessage, t: float) -> None:
        hdg = int(m.hdg)
        self._global = GlobalPosition(
            time_boot_ms=int(m.time_boot_ms),
            lat_deg=int(m.lat) * 1e-7,
            lon_deg=int(m.lon) * 1e-7,
            alt_amsl_m=int(m.alt) / 1000.0,
            rel_alt_m=int(m.relative_alt) / 1000.0,
            vel_ned_m_s=(int(m.vx) / 100.0, int(m.vy) / 100.0, int(m.vz) / 100.0),
            heading_deg=None if hdg == _UINT16_MAX else hdg / 100.0,
            rx_t_s=t,
        )

    def _on_attitude(self, m: MavMessage, t: float) -> None:
        self._attitude = Attitude(
            time_boot_ms=int(m.time_boot_ms),
            roll_rad=float(m.roll),
            pitch_rad=float(m.pitch),
            yaw_rad=float(m.yaw),
            rates_rad_s=(float(m.rollspeed), float(m.pitchspeed), float(m.yawspeed)),
            rx_t_s=t,
        )

    def _on_gps_raw_int(self, m: MavMessage, t: float) -> None:
        sats = int(m.satellites_visible)
        eph = int(m.eph)
        self._gps = GpsRaw(
            time_usec=int(m.time_usec),
            fix_type=int(m.fix_type),
            satellites=None if sats == 255 else sats,
            lat_deg=int(m.lat) * 1e-7,
            lon_deg=int(m.lon) * 1e-7,
            alt_amsl_m=int(m.alt) / 1000.0,
            hdop=None if eph == _UINT16_MAX else eph / 100.0,
            rx_t_s=t,
        )

    def _on_home_position(self, m: MavMessage, t: float) -> None:
        self._home = HomePosition(
            lat_deg=int(m.latitude) * 1e-7,
            lon_deg=int(m.longitude) * 1e-7,
            alt_amsl_m=int(m.altitude) / 1000.0,
            pos_ned_m=(float(m.x), float(m.y), float(m.z)),
            rx_t_s=t,
        )

    def _on_gps_global_origin(self, m: MavMessage, t: float) -> None:
        self._origin = GpsGlobalOrigin(
            lat_deg=int(m.latitude) * 1e-7,
            lon_deg=int(m.longitude) * 1e-7,
            alt_amsl_m=int(m.altitude) / 1000.0,
            rx_t_s=t,
        )

    def _on_battery_status(self, m: MavMessage, t: float) -> None:
        if int(m.id) != 0 and self._battery is not None and self._battery.source == "BATTERY_STATUS":
            return  # track battery 0 only once it is known
        cells = [*m.voltages, *getattr(m, "voltages_ext", ())]
        total_mv = 0
        for i, mv in enumerate(cells):
            if mv == _UINT16_MAX or (i >= 10 and mv == 0):
                break
            total_mv += int(mv)
        current = int(m.current_battery)
        remaining = int(m.battery_remaining)
        self._battery = Battery(
            voltage_v=total_mv / 1000.0 if total_mv > 0 else None,
            current_a=None if current < 0 else current / 100.0,
            remaining_pct=None if remaining < 0 else remaining,
            source="BATTERY_STATUS",
            rx_t_s=t,
        )

    def _on_statustext(self, m: MavMessage, t: float) -> None:
        text = m.text if isinstance(m.text, str) else bytes(m.text).decode("utf-8", "replace")
        self._statustext = StatusText(severity=int(m.severity), text=text.rstrip("\x00"), rx_t_s=t)
        _log.info("%s: STATUSTEXT[%d] %s", self.name, self._statustext.severity, self._statustext.text)

    def _on_autopilot_version(self, m: MavMessage, t: float) -> None:
        self.autopilot_version = m


_EPISODE_GAP_S: Final = 2.0
"""Drops of one message type closer together than this are one episode (one log line, one event)."""
_MAX_EVENT_SOURCES: Final = 64
"""Distinct foreign addresses (or phantom sysids) given an event each; beyond that only counted."""


def _fmt_addr(addr: Address | None) -> str:
    if addr is None:
        return "?"
    return f"{addr[0]}:{addr[1]}" if len(addr) >= 2 else str(addr)


def rejected_summary(
    links: Mapping[str, VehicleLink | None], conns: Collection[MavlinkConnection]
) -> dict[str, Any]:
    """What was refused at the MAVLink boundary, for a run summary: per vehicle name, frames dropped
    by reason (``"<TYPE>:<reason>"``, ``"address"``), setpoints refused, re-anchors and the pinned
    address; per connection, phantom sysids, undecodable frames (``bad_frames``: bad CRC, truncated,
    garbage), messages of no vehicle (``foreign_messages``: includes the phantoms, other GCSs) and
    ``handler_errors`` (0 unless a bug); ``total`` over all drops."""
    vehicles: dict[str, Any] = {}
    total = 0
    for name, link in links.items():
        if link is None:
            vehicles[name] = None
            continue
        rejected = dict(sorted(link.rejected.items()))
        total += sum(rejected.values()) + link.setpoints_refused
        vehicles[name] = {
            "rejected": rejected,
            "setpoints_refused": link.setpoints_refused,
            "reanchored": link.reanchored,
            "address": _fmt_addr(link.address) if link.address is not None else None,
        }
    connections = {}
    for conn in dict.fromkeys(conns):
        bad = conn.codec.stats.rx_bad
        connections[conn.name] = {**dict(conn.rejected), "bad_frames": bad, "foreign_messages": conn._foreign,
                                  "handler_errors": conn._handler_errors}
        total += sum(conn.rejected.values()) + bad
    return {"total": total, "vehicles": vehicles, "connections": connections}


_Handler = Callable[[VehicleLink, MavMessage, float], None]
_HANDLERS: Final[dict[str, _Handler]] = {
    "HEARTBEAT": VehicleLink._on_heartbeat,
    "SYS_STATUS": VehicleLink._on_sys_status,
    "EXTENDED_SYS_STATE": VehicleLink._on_extended_sys_state,
    "LOCAL_POSITION_NED": VehicleLink._on_local_position_ned,
    "GLOBAL_POSITION_INT": VehicleLink._on_global_position_int,
    "ATTITUDE": VehicleLink._on_attitude,
    "GPS_RAW_INT": VehicleLink._on_gps_raw_int,
    "HOME_POSITION": VehicleLink._on_home_position,
    "GPS_GLOBAL_ORIGIN": VehicleLink._on_gps_global_origin,
    "BATTERY_STATUS": VehicleLink._on_battery_status,
    "STATUSTEXT": VehicleLink._on_statustext,
    "AUTOPILOT_VERSION": VehicleLink._on_autopilot_version,
}
"""Telemetry handled into state. Everything else is only counted (``message_counts``) and offered
to subscriptions: e.g. ATTITUDE_QUATERNION, HIGHRES_IMU, ODOMETRY, TIMESYNC, PING, VFR_HUD,
POSITION_TARGET_LOCAL_NED, PARAM_VALUE (matched by param_get/param_set), COMMAND_ACK (routed to
the command protocol), and PX4's EVENT (410, UNKNOWN_410 in this dialect)."""


def _param_value(msg: MavMessage) -> ParamValue:
    ptype = int(msg.param_type)
    return ParamValue(
        name=str(msg.param_id),
        value=decode_param_value(param_value_bytes(msg), ptype),
        param_type=ptype,
        index=int(msg.param_index),
        count=int(msg.param_count),
    )


# --------------------------------------------------------------------------------------------
# SetpointStream
# --------------------------------------------------------------------------------------------
_FIRST_FILL_PERIODS: Final = 1.5


class SetpointStream:
    """Keeps a vehicle's offboard setpoints flowing at ``rate_hz`` without repeating stale ones.

    ``update(sp)`` sends ``sp`` at once. The stream task (``"vehicle{sysid}.setpoints"``) fills
    gaps: while the latest update is at most ``max_age_s`` old it re-sends it to keep the rate;
    once it is older (the control loop missed its deadline) it sends ``sp.hold()`` instead: zero
    velocity and acceleration, keeping a commanded z position and yaw. Before any update it holds
    with zero velocity. ``holding`` says which; ``hold_count`` counts hold setpoints sent.

    A setpoint with a non-finite component is never sent: ``update`` counts it in
    ``refused_count`` and sends the hold of the last good setpoint instead (one log line per run of
    refusals), so bad numbers from upstream can neither reach the vehicle nor raise in flight.
    """

    def __init__(self, link: VehicleLink, *, rate_hz: float = 20.0, max_age_s: float = 0.25) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        if not (math.isfinite(max_age_s) and max_age_s > 0):
            raise ValueError(f"max_age_s must be > 0, got {max_age_s!r}")
        self._link = link
        self._period_s = 1.0 / rate_hz
        self._max_age_s = max_age_s
        self._latest: LocalNedSetpoint | None = None
        self._latest_t = -math.inf
        self._last_tx_t = -math.inf
        self._last_was_fill = False
        self._task: asyncio.Task[None] | None = None
        self._stopping = False
        self.holding = True
        self.sent_count = 0
        self.hold_count = 0
        self.refused_count = 0
        self._refusing = False
        self.error: BaseException | None = None

    _DEFAULT_HOLD: Final = LocalNedSetpoint(vel_ned_m_s=(0.0, 0.0, 0.0), acc_ned_m_s2=(0.0, 0.0, 0.0))

    @property
    def latest(self) -> LocalNedSetpoint | None:
        return self._latest

    @property
    def running(self) -> bool:
        return self._task is not None and not self._task.done()

    def update(self, setpoint: LocalNedSetpoint) -> None:
        """Send ``setpoint`` now and make it the one the stream keeps alive (a non-finite one is
        refused: the hold of the last good setpoint is sent, and kept alive, instead)."""
        loop_t = asyncio.get_running_loop().time()
        if setpoint.problem is not None:
            self.refused_count += 1
            self._link.setpoints_refused += 1
            if not self._refusing:
                _log.warning("%s: setpoint refused (%s): holding", self._link.name, setpoint.problem)
                self._refusing = True
            setpoint = self._latest.hold() if self._latest is not None else self._DEFAULT_HOLD
            if setpoint.problem is not None:
                setpoint = self._DEFAULT_HOLD
            self.hold_count += 1
        elif self._refusing:
            _log.info("%s: setpoints finite again after %d refused", self._link.name, self.refused_count)
            self._refusing = False
        self._latest, self._latest_t = setpoint, loop_t
        self._transmit(setpoint, loop_t)
        self._last_was_fill = False
        if self.holding:
            _log.info("%s: setpoint stream live", self._link.name)
            self.holding = False

    def _transmit(self, setpoint: LocalNedSetpoint, now: float) -> None:
        self._link.send_setpoint(setpoint)
        self._last_tx_t = now
        self.sent_count += 1

    async def __aenter__(self) -> Self:
        if self._task is not None:
            raise RuntimeError("SetpointStream is not re-entrant")
        self._task = asyncio.get_running_loop().create_task(self._run(), name=f"{self._link.name}.setpoints")
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._stopping = True
        task = self._task
        if task is None:
            return
        task.cancel()
        # asyncio.wait does not raise the task's CancelledError but does propagate our own.
        await asyncio.wait({task}, timeout=2.0)
        if exc_type is None and task.done() and not task.cancelled() and task.exception() is not None:
            raise RuntimeError(f"{self._link.name}: setpoint stream failed") from task.exception()

    async def _run(self) -> None:
        # Fill-ins are timed from the last transmission, whatever sent it: while ``update`` keeps
        # the rate the stream task only wakes and goes back to sleep, so the wire rate is the
        # control rate, never twice it. The first fill-in after an update waits 1.5 periods (the
        # control loop's jitter must not let a fill-in slip in just before a punctual update);
        # later ones keep the period.
        loop = asyncio.get_running_loop()
        try:
            while not self._stopping:
                now = loop.time()
                slack = 1.0 if self._last_was_fill else _FIRST_FILL_PERIODS
                due = self._last_tx_t + slack * self._period_s
                if now < due:
                    await asyncio.sleep(due - now)
                    continue
                if self._latest is not None and now - self._latest_t <= self._max_age_s:
                    self._transmit(self._latest, now)
                else:
                    if not self.holding:
                        _log.warning(
                            "%s: no setpoint for %.2f s: holding (zero velocity)",
                            self._link.name,
                            now - self._latest_t,
                        )
                        self.holding = True
                    hold = self._latest.hold() if self._latest is not None else self._DEFAULT_HOLD
                    self._transmit(hold, now)
                    self.hold_count += 1
                self._last_was_fill = True
                if now - due > self._period_s:
                    self._last_tx_t = now  # fell behind (loop stalled): do not burst to catch up
        except LinkClosed as exc:
            self.error = exc
            _log.warning("%s: setpoint stream stopped: %s", self._link.name, exc)


# --------------------------------------------------------------------------------------------
# MavlinkConnection
# --------------------------------------------------------------------------------------------
_RX_BATCH: Final = 32
"""Datagrams parsed per turn of the receive loop (~15 µs of pymavlink each: ≤ 0.5 ms per turn)."""


class MavlinkConnection:
    """One MAVLink transport carrying any number of vehicles (demultiplexed by sysid).

    An async context manager: ``__aenter__`` opens the transport and starts the named tasks in
    a TaskGroup; ``__aexit__`` stops them, fails pending commands/waits with
    :class:`LinkClosed` and closes the transport. A transport that closes by itself (TCP EOF,
    serial unplugged) closes the connection the same way.

    Untrusted input: ``sysids`` (the vehicles this connection is for) keeps any other sysid from
    becoming a vehicle (counted as ``rejected["phantom_sysid"]``); each vehicle's address is pinned
    by its first heartbeat (see :attr:`VehicleLink.address`); received telemetry passes a
    :class:`~swarmgcs.mavlink.plausibility.TelemetryGate` built with ``plausibility``. The GCS
    HEARTBEAT goes to the pinned vehicles' addresses only. ``on_event(kind, sysid, detail)`` is
    called once per drop episode / foreign source (``telemetry_rejected``, ``address_rejected``,
    ``phantom_sysid``), never per frame.
    """

    def __init__(
        self,
        url: str | Endpoint,
        *,
        system_id: int = 245,
        component_id: int = 190,
        heartbeat_hz: float = 1.0,
        command_policy: CommandPolicy | None = None,
        signing_key: bytes | None = None,
        autopilot_component_id: int = 1,
        name: str | None = None,
        rx_queue_size: int = 4096,
        connect_timeout_s: float = 5.0,
        serial_thread: bool | None = None,
        sysids: Collection[int] | None = None,
        plausibility: PlausibilityLimits | None = None,
        on_event: Callable[[str, int, dict[str, Any]], None] | None = None,
    ) -> None:
        self.endpoint = parse_url(url) if isinstance(url, str) else url
        self.sysids: frozenset[int] | None = None if sysids is None else frozenset(int(s) for s in sysids)
        self.plausibility = plausibility or PlausibilityLimits()
        self._on_event = on_event
        self.rejected: collections.Counter[str] = collections.Counter()
        """Connection-level drops: ``phantom_sysid`` (an autopilot sysid not in ``sysids``)."""
        self._phantoms: set[int] = set()
        if not (math.isfinite(heartbeat_hz) and heartbeat_hz >= 0):
            raise ValueError(f"heartbeat_hz must be >= 0, got {heartbeat_hz!r}")
        self.name = name or self.endpoint.url
        self.system_id = system_id
        self.component_id = component_id
        self.autopilot_component_id = autopilot_component_id
        self._heartbeat_hz = heartbeat_hz
        self._rx_queue_size = rx_queue_size
        self._connect_timeout_s = connect_timeout_s
        self._serial_thread = serial_thread
        self.codec = MavlinkCodec(system_id, component_id, signing_key=signing_key)
        self.commands = CommandSender(
            self._send_to_sysid, system_id=system_id, component_id=component_id, policy=command_policy
        )
        self._transport: Transport | None = None
        self._tg: asyncio.TaskGroup | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._vehicles: dict[int, VehicleLink] = {}
        self._closed = False
        self._close_reason = "not open"
        self._started = False
        self._updated: asyncio.Event | None = None
        self._t0 = 0.0
        self._foreign = 0
        self._handler_errors = 0

    # -- lifecycle ----------------------------------------------------------------------------
    async def __aenter__(self) -> Self:
        if self._started:
            raise RuntimeError("MavlinkConnection can be entered once")
        self._started = True
        loop = asyncio.get_running_loop()
        self._t0 = loop.time()
        self._updated = asyncio.Event()
        self._transport = await open_transport(
            self.endpoint,
            rx_queue_size=self._rx_queue_size,
            connect_timeout_s=self._connect_timeout_s,
            serial_thread=self._serial_thread,
        )
        self._close_reason = "open"
        tg = asyncio.TaskGroup()
        await tg.__aenter__()
        self._tg = tg
        self._tasks.append(tg.create_task(self._receive_loop(), name=f"{self.name}.receive"))
        if self._heartbeat_hz > 0:
            self._tasks.append(tg.create_task(self._heartbeat_loop(), name=f"{self.name}.heartbeat"))
        _log.info("%s: open (local %s)", self.name, self._transport.local_address)
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> bool | None:
        self._mark_closed("connection closed")
        for task in self._tasks:
            task.cancel()
        try:
            if self._tg is not None:
                if exc_type is not None and not issubclass(exc_type, asyncio.CancelledError):
                    # Our tasks are already cancelled: let the body's own exception propagate
                    # unwrapped (TaskGroup would fold it into an ExceptionGroup).
                    await self._tg.__aexit__(None, None, None)
                else:
                    await self._tg.__aexit__(exc_type, exc, tb)
            return None
        finally:
            if self._transport is not None:
                await self._transport.aclose()

    def _mark_closed(self, reason: str) -> None:
        if self._closed:
            return
        self._closed = True
        self._close_reason = reason
        _log.info("%s: closed: %s", self.name, reason)
        self.commands.close(reason)
        for vehicle in self._vehicles.values():
            vehicle._on_closed(reason)
        self._notify()

    # -- properties ---------------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def close_reason(self) -> str:
        return self._close_reason

    @property
    def transport(self) -> Transport:
        if self._transport is None:
            raise RuntimeError("connection not open")
        return self._transport

    @property
    def local_address(self) -> Address | None:
        return None if self._transport is None else self._transport.local_address

    @property
    def vehicles(self) -> Mapping[int, VehicleLink]:
        return dict(self._vehicles)

    @property
    def stats(self) -> LinkStats:
        return LinkStats(
            transport=self.transport.stats,
            codec=self.codec.stats,
            commands=self.commands.stats,
            foreign_messages=self._foreign,
            handler_errors=self._handler_errors,
            rejected=dict(self.rejected),
        )

    def time_boot_ms(self) -> int:
        """Milliseconds since this connection opened (for outgoing time_boot_ms fields)."""
        return int((asyncio.get_running_loop().time() - self._t0) * 1000) & 0xFFFFFFFF

    # -- vehicles -----------------------------------------------------------------------------
    def vehicle(self, sysid: int) -> VehicleLink:
        """The VehicleLink for ``sysid`` (created if needed, e.g. before its first heartbeat)."""
        if not 1 <= sysid <= 255:
            raise ValueError(f"sysid must be 1..255, got {sysid}")
        if sysid == self.system_id:
            raise ValueError(f"sysid {sysid} is this ground station's own")
        if self.sysids is not None and sysid not in self.sysids:
            raise ValueError(f"sysid {sysid} is not one of this connection's vehicles {sorted(self.sysids)}")
        link = self._vehicles.get(sysid)
        if link is None:
            link = VehicleLink(self, sysid, self.autopilot_component_id)
            self._vehicles[sysid] = link
            if self._closed:
                link._on_closed(self._close_reason)
        return link

    async def wait_vehicle(self, sysid: int | None = None, *, timeout_s: float) -> VehicleLink:
        """Wait for a HEARTBEAT from ``sysid``'s autopilot (any vehicle if None)."""
        if self._updated is None:
            raise RuntimeError("connection not open")
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s

        def found() -> VehicleLink | None:
            for sid, v in self._vehicles.items():
                if (sysid is None or sid == sysid) and v._hb is not None:
                    return v
            return None

        link = found()
        while link is None:
            if self._closed:
                raise LinkClosed(self._close_reason)
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise WaitTimeout(
                    f"{self.name}: no heartbeat from {'any vehicle' if sysid is None else f'sysid {sysid}'} "
                    f"within {timeout_s} s"
                )
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(remaining):
                    await self._updated.wait()
            link = found()
        return link

    def _notify(self) -> None:
        if self._updated is not None:
            self._updated.set()
            self._updated.clear()

    # -- sending ------------------------------------------------------------------------------
    def send_message(self, msg: MavMessage, addr: Address | None = None) -> bool:
        """Encode and send a raw message (to ``addr``, or to every known remote). LinkClosed if closed."""
        return self._send_message(msg, addr)

    def _send_message(self, msg: MavMessage, addr: Address | None) -> bool:
        if self._closed:
            raise LinkClosed(self._close_reason)
        return self._send_bytes(self.codec.encode(msg), addr)

    def _send_bytes(self, data: bytes, addr: Address | None) -> bool:
        if self._closed or self._transport is None:
            raise LinkClosed(self._close_reason)
        try:
            return self._transport.send(data, addr)
        except TransportClosed as exc:
            self._mark_closed(f"transport closed: {exc}")
            raise LinkClosed(self._close_reason) from exc

    def _send_to_sysid(self, sysid: int, msg: MavMessage) -> None:
        link = self._vehicles.get(sysid)
        self._send_message(msg, None if link is None else link._addr)

    def _event(self, kind: str, sysid: int, detail: dict[str, Any]) -> None:
        if self._on_event is None:
            return
        try:
            self._on_event(kind, sysid, detail)
        except Exception:  # a recorder's failure must not stop the receive loop
            _log.exception("%s: on_event(%s) failed", self.name, kind)

    def _address_change_allowed(self, link: VehicleLink, msg: MavMessage, addr: Address) -> bool:
        """May ``link``'s pinned address move to ``addr`` on the strength of ``msg``?

        Never on an unsigned link: anyone can put a vehicle's sysid in a frame. This is the hook for
        MAVLink 2 signing: a signed link may accept a frame from a new address when the frame's
        signature was verified with the vehicle's key (the codec drops badly signed frames), so a
        vehicle whose network address changes (DHCP, a roaming radio) keeps its link.
        """
        return bool(self.codec.signing_enabled and getattr(msg, "_signed", False))

    # -- tasks --------------------------------------------------------------------------------
    def _heartbeat_targets(self) -> list[Address | None]:
        """Where the GCS HEARTBEAT goes: on a UDP-in port, the pinned vehicles only (never an
        address that merely sent something); on a fixed peer (UDP-out, TCP, serial) the peer."""
        if self.endpoint.scheme != "udpin":
            return [None]
        return list(dict.fromkeys(v._addr for v in self._vehicles.values() if v._addr is not None))

    async def _heartbeat_loop(self) -> None:
        period = 1.0 / self._heartbeat_hz
        msg = mavlink2.MAVLink_heartbeat_message(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE, 3)
        while not self._closed:
            try:
                for addr in self._heartbeat_targets():
                    self._send_message(msg, addr)
            except LinkClosed:
                return
            await asyncio.sleep(period)

    async def _receive_loop(self) -> None:
        transport = self.transport
        codec = self.codec
        datagram = transport.datagram
        try:
            while not self._closed:
                batch = await transport.recv_batch(_RX_BATCH, timeout_s=1.0)
                for data, addr in batch:
                    for msg in codec.decode(data, datagram=datagram):
                        try:
                            self._dispatch(msg, addr)
                        except Exception:
                            self._handler_errors += 1
                            if self._handler_errors <= 10:
                                _log.exception("%s: error handling %s", self.name, msg.get_type())
                if len(batch) == _RX_BATCH:
                    # More is queued: let the loop run (a control tick may be due) before the next
                    # batch. recv_batch does not suspend while its queue is non-empty, so without
                    # this a backlog of thousands of datagrams (one port shared by 91 vehicles)
                    # is parsed in one go, tens of milliseconds with the loop held.
                    await asyncio.sleep(0)
        except TransportClosed as exc:
            self._mark_closed(f"transport closed: {exc}")

    def _dispatch(self, msg: MavMessage, addr: Address | None) -> None:
        sysid = int(msg.get_srcSystem())
        if sysid in (0, self.system_id):
            self._foreign += 1
            return
        mtype = msg.get_type()
        link = self._vehicles.get(sysid)
        if link is None:
            if (
                mtype == "HEARTBEAT"
                and int(msg.get_srcComponent()) == self.autopilot_component_id
                and int(msg.autopilot) != MAV_AUTOPILOT_INVALID
                and int(msg.type) != MAV_TYPE_GCS
            ):
                if self.sysids is not None and sysid not in self.sysids:
                    self._phantom(sysid, addr)
                    return
                _log.info("%s: new vehicle sysid %d from %s", self.name, sysid, addr)
                link = self.vehicle(sysid)
            else:
                if mtype == "COMMAND_ACK" and (self.sysids is None or sysid in self.sysids):
                    self.commands.handle_ack(msg)  # a command to a vehicle not heard yet (no pin to check)
                self._foreign += 1
                return
        if mtype == "COMMAND_ACK":
            moved = addr is not None and link._addr is not None and addr != link._addr
            if moved and addr is not None and not self._address_change_allowed(link, msg, addr):
                link._reject_address(addr, mtype)
                return
            self.commands.handle_ack(msg)
        link._handle(msg, addr)

    def _phantom(self, sysid: int, addr: Address | None) -> None:
        self.rejected["phantom_sysid"] += 1
        self._foreign += 1
        if sysid in self._phantoms or len(self._phantoms) >= _MAX_EVENT_SOURCES:
            return
        self._phantoms.add(sysid)
        _log.warning("%s: heartbeat from sysid %d (%s), not a vehicle of this mission: ignored",
                     self.name, sysid, _fmt_addr(addr))
        self._event("phantom_sysid", sysid, {"source": _fmt_addr(addr)})
