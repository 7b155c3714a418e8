"""MAVLink value types of the ground station: errors, telemetry records, the vehicle-state
snapshot, link counters and the offboard setpoint (frozen dataclasses; units in field names)."""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Final

from swarmgcs.mavlink.codec import CodecStats
from swarmgcs.mavlink.commands import CommandSenderStats
from swarmgcs.mavlink.px4 import Px4Mode, mode_name
from swarmgcs.mavlink.transport import TransportStats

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

