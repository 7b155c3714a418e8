"""PX4's vocabulary for the stub's commander: navigation states, landed states, results, setpoints.

Owns the HEARTBEAT encoding of each PX4 navigation state (main/sub mode, base_mode flags), the mode
tables of Commander.cpp (modes that need RC, modes the stub never runs, modes that prevent arming,
DO_SET_MODE's main/sub decoding), MAV_RESULT and MAV_LANDED_STATE values, the ``Setpoint`` the
commander flies (PX4's trajectory_setpoint, world NED) and the ``FleetLike`` interface the commander
drives. Pure data: no behaviour beyond the enum properties.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

__all__ = [
    "MAV_RESULT_ACCEPTED",
    "MAV_RESULT_DENIED",
    "MAV_RESULT_FAILED",
    "MAV_RESULT_TEMPORARILY_REJECTED",
    "MAV_RESULT_UNSUPPORTED",
    "NAN3",
    "Action",
    "FleetLike",
    "LandedState",
    "NavState",
    "Setpoint",
]

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4


# MAV_MODE_FLAG bits
FLAG_CUSTOM = 1
DEFAULT_CAPACITY_MAH = 5000.0
PREFLIGHT_PASS_S = 2.0  # PX4 v1.16 SITL: heartbeat STANDBY from the 3rd heartbeat after start
FLAG_AUTO = 4
FLAG_GUIDED = 8
FLAG_STABILIZE = 16
FLAG_MANUAL = 64
FLAG_ARMED = 128


class NavState(enum.Enum):
    """PX4 navigation states: value = (main_mode, sub_mode, base_mode flags) of the HEARTBEAT."""

    MANUAL = (1, 0, FLAG_MANUAL | FLAG_STABILIZE)
    ALTCTL = (2, 0, FLAG_MANUAL | FLAG_STABILIZE)
    POSCTL = (3, 0, FLAG_MANUAL | FLAG_STABILIZE | FLAG_GUIDED)
    ORBIT = (3, 1, FLAG_MANUAL | FLAG_STABILIZE | FLAG_GUIDED)
    POSITION_SLOW = (3, 2, FLAG_MANUAL | FLAG_STABILIZE | FLAG_GUIDED)
    AUTO_TAKEOFF = (4, 2, FLAG_AUTO | FLAG_GUIDED | FLAG_STABILIZE)
    AUTO_LOITER = (4, 3, FLAG_AUTO | FLAG_GUIDED | FLAG_STABILIZE)
    AUTO_MISSION = (4, 4, FLAG_AUTO | FLAG_GUIDED | FLAG_STABILIZE)
    AUTO_RTL = (4, 5, FLAG_AUTO | FLAG_GUIDED | FLAG_STABILIZE)
    AUTO_LAND = (4, 6, FLAG_AUTO | FLAG_GUIDED | FLAG_STABILIZE)
    AUTO_FOLLOW_TARGET = (4, 8, FLAG_AUTO | FLAG_GUIDED | FLAG_STABILIZE)
    AUTO_PRECLAND = (4, 9, FLAG_AUTO | FLAG_GUIDED | FLAG_STABILIZE)
    AUTO_VTOL_TAKEOFF = (4, 10, FLAG_AUTO | FLAG_GUIDED | FLAG_STABILIZE)
    ACRO = (5, 0, FLAG_MANUAL)
    OFFBOARD = (6, 0, FLAG_STABILIZE)
    STAB = (7, 0, FLAG_MANUAL | FLAG_STABILIZE)
    TERMINATION = (1, 0, 0)

    @property
    def custom_mode(self) -> int:
        main, sub, _ = self.value
        return (main << 16) | (sub << 24)

    @property
    def base_flags(self) -> int:
        return FLAG_CUSTOM | self.value[2]


# Modes that need manual control (RC/joystick), which the stub never has.
NEEDS_RC = frozenset({NavState.MANUAL, NavState.ALTCTL, NavState.POSCTL, NavState.POSITION_SLOW,
                       NavState.ORBIT, NavState.STAB, NavState.ACRO})
# Modes the stub cannot fly at all (no mission, no follow target, no precision landing, no VTOL).
NEVER_RUNS = frozenset({NavState.AUTO_MISSION, NavState.AUTO_FOLLOW_TARGET, NavState.AUTO_PRECLAND,
                         NavState.AUTO_VTOL_TAKEOFF, NavState.TERMINATION})
# PX4 modePreventsArming: not restored after disarm (UserModeIntention _nav_state_after_disarming).
PREVENTS_ARMING = frozenset({NavState.AUTO_LAND, NavState.AUTO_RTL, NavState.AUTO_PRECLAND,
                              NavState.AUTO_FOLLOW_TARGET, NavState.TERMINATION, NavState.AUTO_TAKEOFF})

AUTO_SUB = {
    0: NavState.AUTO_MISSION, 2: NavState.AUTO_TAKEOFF, 3: NavState.AUTO_LOITER, 4: NavState.AUTO_MISSION,
    5: NavState.AUTO_RTL, 6: NavState.AUTO_LAND, 8: NavState.AUTO_FOLLOW_TARGET, 9: NavState.AUTO_PRECLAND,
    10: NavState.AUTO_VTOL_TAKEOFF,
}
POSCTL_SUB = {0: NavState.POSCTL, 1: NavState.ORBIT, 2: NavState.POSITION_SLOW}
MAIN_MODES = {1: NavState.MANUAL, 2: NavState.ALTCTL, 5: NavState.ACRO, 6: NavState.OFFBOARD,
         7: NavState.STAB, 8: NavState.ACRO}


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Action(enum.Enum):
    """What the vehicle is physically doing (PX4 navigator / failsafe action)."""

    IDLE = "idle"          # disarmed, or armed on the ground waiting
    OFFBOARD = "offboard"
    TAKEOFF = "takeoff"
    HOLD = "hold"
    LAND = "land"          # also the no-RC descend of the offboard-loss fallback
    RTL = "rtl"
    TERMINATED = "terminated"


class FleetLike(Protocol):
    """What the commander needs from ``swarmgcs.scenario.fleet.Fleet`` (world NED, ground at z = 0)."""

    @property
    def pos_ned_m(self) -> np.ndarray: ...
    @property
    def vel_ned_m_s(self) -> np.ndarray: ...
    @property
    def euler_rad(self) -> np.ndarray: ...
    @property
    def on_ground(self) -> np.ndarray: ...
    @property
    def thrust_N(self) -> np.ndarray: ...

    def set_armed(self, i: int, armed: bool) -> None: ...

    def set_setpoint(
        self,
        i: int,
        *,
        pos_ned_m: np.ndarray | tuple[float, float, float] | None = None,
        vel_ned_m_s: np.ndarray | tuple[float, float, float] | None = None,
        acc_ned_m_s2: np.ndarray | tuple[float, float, float] | None = None,
        yaw_rad: float = math.nan,
        yaw_rate_rad_s: float = math.nan,
    ) -> None: ...

    def reset_integrators(self, i: int) -> None: ...


@dataclass(frozen=True, slots=True)
class Setpoint:
    """A trajectory setpoint in world NED (NaN = axis not controlled), as PX4's trajectory_setpoint.

    ``type_mask`` / ``frame`` are what the client sent (echoed in POSITION_TARGET_LOCAL_NED).
    """

    pos_ned_m: tuple[float, float, float]
    vel_ned_m_s: tuple[float, float, float]
    acc_ned_m_s2: tuple[float, float, float]
    yaw_rad: float = math.nan
    yaw_rate_rad_s: float = math.nan
    type_mask: int = 0
    frame: int = 1

    @property
    def has_position(self) -> bool:
        return not all(math.isnan(v) for v in self.pos_ned_m)

    @property
    def has_velocity(self) -> bool:
        return not all(math.isnan(v) for v in self.vel_ned_m_s)

    @property
    def has_acceleration(self) -> bool:
        return not all(math.isnan(v) for v in self.acc_ned_m_s2)


NAN3 = (math.nan, math.nan, math.nan)
