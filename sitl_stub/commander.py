"""PX4 commander + navigator emulation for one vehicle: arming, modes, auto modes, failsafes.

What is modelled (PX4 Commander.cpp, UserModeIntention.cpp, failsafe.cpp):

- **Boot** disarmed in AUTO_LOITER (Hold). The vehicle becomes *ready* (GPS 3D fix, pre-arm bit,
  home and global position valid) ``ready_delay_s`` of sim time after boot (PX4 SITL needs ~11 s).
- **Mode intention**: a user mode change (DO_SET_MODE, NAV_TAKEOFF, NAV_LAND, RTL, DO_REPOSITION)
  is always allowed while disarmed (even OFFBOARD with no setpoints, or POSCTL with no RC: the
  rejection comes at arming); while armed it needs ``can_run(mode)``. On disarm the mode returns to
  the last user mode that does not prevent arming (Takeoff, Land and RTL are skipped).
- **can_run**: no RC exists, so MANUAL/ALTCTL/POSCTL/STABILIZED/ACRO never run; MISSION has no
  mission; OFFBOARD needs a setpoint newer than COM_OF_LOSS_T; Hold/Takeoff/Land/RTL need a valid
  position (ready).
- **Arming** (ARM_DISARM): needs ready and ``can_run`` of the current mode, else
  TEMPORARILY_REJECTED. Disarm in the air needs 21196 (kill). Auto-disarm COM_DISARM_LAND after
  landing, COM_DISARM_PRFLT after arming without takeoff.
- **Offboard loss** (armed in OFFBOARD, last setpoint older than COM_OF_LOSS_T): the action of
  COM_OBL_RC_ACT. For 0/1/2 (Position/Altitude/Stabilized) with no RC this is what PX4 v1.16 did
  (docs/px4.md): the heartbeat shows POSCTL/ALTCTL/STABILIZED, the vehicle descends in
  place at landing speed, lands and auto-disarms; after the disarm the heartbeat shows OFFBOARD
  again. 3 Return, 4 Land, 5 Hold fly those modes; 6 Terminate cuts the motors; 7 Disarm disarms.
  Like PX4's mode-fallback failsafe, it clears when setpoints resume (back to OFFBOARD), on a user
  mode change, or on disarm.
- **Auto modes** fly through the fleet's position/velocity cascade: Takeoff climbs at MPC_TKO_SPEED
  to param7 (AMSL, at least MIS_TAKEOFF_ALT above home) or MIS_TAKEOFF_ALT, then switches to Hold;
  Hold keeps a position (or flies to a DO_REPOSITION target at MPC_XY_CRUISE); Land descends with
  PX4's MPC_LAND_ALT1/ALT2 profile; RTL climbs to the cone-limited RTL_RETURN_ALT, flies home and
  lands.
- **Battery**: current ∝ thrust (8 A per kg of airframe at hover), capacity BAT1_CAPACITY (5000 mAh
  when it is unset, -1 as in PX4 SITL), never below SIM_BAT_MIN_PCT (PX4 SITL's simulated battery
  stops there too).

All times are sim seconds. The commander is pure logic over the ``FleetLike`` interface: no I/O.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from sitl_stub.params import ParamStore

__all__ = [
    "MAV_RESULT_ACCEPTED",
    "MAV_RESULT_DENIED",
    "MAV_RESULT_FAILED",
    "MAV_RESULT_TEMPORARILY_REJECTED",
    "MAV_RESULT_UNSUPPORTED",
    "Commander",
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

FORCE_MAGIC = 21196
GRAVITY_M_S2 = 9.80665
LAND_DETECT_S = 1.0  # on the ground this long -> landed (PX4 LNDMC_TRIG_TIME)
TAKEOFF_ALT_TOL_M = 0.3
HOVER_CURRENT_A_PER_KG = 8.0
IDLE_CURRENT_A = 0.3

# MAV_MODE_FLAG bits
_CUSTOM = 1
_DEFAULT_CAPACITY_MAH = 5000.0
_PREFLIGHT_PASS_S = 2.0  # PX4 v1.16 SITL: heartbeat STANDBY from the 3rd heartbeat after start
_AUTO = 4
_GUIDED = 8
_STABILIZE = 16
_MANUAL = 64
_ARMED = 128


class NavState(enum.Enum):
    """PX4 navigation states: value = (main_mode, sub_mode, base_mode flags) of the HEARTBEAT."""

    MANUAL = (1, 0, _MANUAL | _STABILIZE)
    ALTCTL = (2, 0, _MANUAL | _STABILIZE)
    POSCTL = (3, 0, _MANUAL | _STABILIZE | _GUIDED)
    ORBIT = (3, 1, _MANUAL | _STABILIZE | _GUIDED)
    POSITION_SLOW = (3, 2, _MANUAL | _STABILIZE | _GUIDED)
    AUTO_TAKEOFF = (4, 2, _AUTO | _GUIDED | _STABILIZE)
    AUTO_LOITER = (4, 3, _AUTO | _GUIDED | _STABILIZE)
    AUTO_MISSION = (4, 4, _AUTO | _GUIDED | _STABILIZE)
    AUTO_RTL = (4, 5, _AUTO | _GUIDED | _STABILIZE)
    AUTO_LAND = (4, 6, _AUTO | _GUIDED | _STABILIZE)
    AUTO_FOLLOW_TARGET = (4, 8, _AUTO | _GUIDED | _STABILIZE)
    AUTO_PRECLAND = (4, 9, _AUTO | _GUIDED | _STABILIZE)
    AUTO_VTOL_TAKEOFF = (4, 10, _AUTO | _GUIDED | _STABILIZE)
    ACRO = (5, 0, _MANUAL)
    OFFBOARD = (6, 0, _STABILIZE)
    STAB = (7, 0, _MANUAL | _STABILIZE)
    TERMINATION = (1, 0, 0)

    @property
    def custom_mode(self) -> int:
        main, sub, _ = self.value
        return (main << 16) | (sub << 24)

    @property
    def base_flags(self) -> int:
        return _CUSTOM | self.value[2]


# Modes that need manual control (RC/joystick), which the stub never has.
_NEEDS_RC = frozenset({NavState.MANUAL, NavState.ALTCTL, NavState.POSCTL, NavState.POSITION_SLOW,
                       NavState.ORBIT, NavState.STAB, NavState.ACRO})
# Modes the stub cannot fly at all (no mission, no follow target, no precision landing, no VTOL).
_NEVER_RUNS = frozenset({NavState.AUTO_MISSION, NavState.AUTO_FOLLOW_TARGET, NavState.AUTO_PRECLAND,
                         NavState.AUTO_VTOL_TAKEOFF, NavState.TERMINATION})
# PX4 modePreventsArming: not restored after disarm (UserModeIntention _nav_state_after_disarming).
_PREVENTS_ARMING = frozenset({NavState.AUTO_LAND, NavState.AUTO_RTL, NavState.AUTO_PRECLAND,
                              NavState.AUTO_FOLLOW_TARGET, NavState.TERMINATION, NavState.AUTO_TAKEOFF})

_AUTO_SUB = {
    0: NavState.AUTO_MISSION, 2: NavState.AUTO_TAKEOFF, 3: NavState.AUTO_LOITER, 4: NavState.AUTO_MISSION,
    5: NavState.AUTO_RTL, 6: NavState.AUTO_LAND, 8: NavState.AUTO_FOLLOW_TARGET, 9: NavState.AUTO_PRECLAND,
    10: NavState.AUTO_VTOL_TAKEOFF,
}
_POSCTL_SUB = {0: NavState.POSCTL, 1: NavState.ORBIT, 2: NavState.POSITION_SLOW}
_MAIN = {1: NavState.MANUAL, 2: NavState.ALTCTL, 5: NavState.ACRO, 6: NavState.OFFBOARD,
         7: NavState.STAB, 8: NavState.ACRO}


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class _Action(enum.Enum):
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


_NAN3 = (math.nan, math.nan, math.nan)


class _Goto:
    """A reference point moving toward a goal at bounded speeds (position + velocity feed-forward)."""

    def __init__(self, start: np.ndarray, goal: np.ndarray) -> None:
        self.ref = np.array(start, dtype=float)
        self.goal = np.array(goal, dtype=float)
        self.vel = np.zeros(3)

    def advance(self, dt_s: float, v_xy: float, v_up: float, v_dn: float) -> None:
        d = self.goal - self.ref
        dxy = float(math.hypot(d[0], d[1]))
        step = np.zeros(3)
        if dxy > 1e-9:
            s = min(dxy, v_xy * dt_s)
            step[:2] = d[:2] * (s / dxy)
        vmax_z = v_up if d[2] < 0 else v_dn
        step[2] = max(-vmax_z * dt_s, min(vmax_z * dt_s, float(d[2])))
        self.ref += step
        self.vel = step / dt_s if dt_s > 0 else np.zeros(3)

    @property
    def reached(self) -> bool:
        return bool(np.allclose(self.ref, self.goal, atol=1e-6))


class Commander:
    """Commander of vehicle ``index`` of a fleet."""

    def __init__(
        self,
        index: int,
        fleet: FleetLike,
        params: ParamStore,
        *,
        mass_kg: float,
        ready_delay_s: float = 11.0,
        home_alt_amsl_m: float = 488.0,
        text: Callable[[int, str], None] | None = None,
        geodetic_to_world: Callable[[float, float, float], np.ndarray] | None = None,
    ) -> None:
        self.index = index
        self._fleet = fleet
        self.params = params
        self._mass_kg = mass_kg
        self.ready_delay_s = ready_delay_s
        self._text = text or (lambda severity, s: None)
        self.geodetic_to_world = geodetic_to_world  # (lat_deg, lon_deg, alt_amsl_m) -> world NED
        self.t_s = 0.0
        self.armed = False
        self._user_nav = NavState.AUTO_LOITER
        self._nav_after_disarm = NavState.AUTO_LOITER
        self._failsafe_nav: NavState | None = None  # displayed nav state while a failsafe acts
        self._failsafe_action: _Action | None = None
        self._action = _Action.IDLE
        self.landed = True
        self._on_ground_since = 0.0
        self._landed_since = 0.0
        self._took_off_since_arming = False
        self._armed_t = 0.0
        self.last_setpoint_t = -math.inf
        self.last_setpoint: Setpoint | None = None
        self.active_setpoint: Setpoint | None = None  # what the vehicle tracks now (world NED)
        self.home_ned_m = np.array(fleet.pos_ned_m[index], dtype=float)
        self.home_alt_amsl_m = home_alt_amsl_m
        self._goto: _Goto | None = None
        self._yaw_hold = float(fleet.euler_rad[index][2])
        self._takeoff_rel_alt_m = math.nan
        self._rtl_phase = ""
        self._land_xy = self.home_ned_m[:2].copy()
        self._reposition: tuple[np.ndarray, float] | None = None
        self.drained_mAh = 0.0
        self.current_A = 0.0

    # ----------------------------------------------------------------------------- state views
    @property
    def ready(self) -> bool:
        return self.t_s >= self.ready_delay_s

    @property
    def nav_state(self) -> NavState:
        return self._failsafe_nav if self._failsafe_nav is not None else self._user_nav

    @property
    def user_nav_state(self) -> NavState:
        return self._user_nav

    @property
    def in_failsafe(self) -> bool:
        return self._failsafe_nav is not None

    @property
    def offboard_signal(self) -> bool:
        """PX4 offboardCheck: a valid setpoint newer than COM_OF_LOSS_T (and a valid estimate)."""
        return self.ready and (self.t_s - self.last_setpoint_t) <= self.params["COM_OF_LOSS_T"]

    def can_run(self, nav: NavState) -> bool:
        if nav in _NEEDS_RC or nav in _NEVER_RUNS:
            return False
        if nav is NavState.OFFBOARD:
            return self.offboard_signal
        return self.ready

    @property
    def prearm_ok(self) -> bool:
        """PX4 pre_flight_checks_pass: canArm(current nav state)."""
        return self.ready and self.can_run(self.nav_state) and self.nav_state not in (
            NavState.AUTO_LAND, NavState.AUTO_RTL, NavState.TERMINATION)

    @property
    def base_mode(self) -> int:
        return self.nav_state.base_flags | (_ARMED if self.armed else 0)

    @property
    def custom_mode(self) -> int:
        return self.nav_state.custom_mode

    @property
    def preflight_checks_pass(self) -> bool:
        """PX4's vehicle_status.pre_flight_checks_pass as PX4 v1.16 SITL showed it: true from ~2 s
        after boot, long before GPS and the estimate are ready (the pre-arm bit waits for those),
        false while the selected mode cannot run for lack of RC or of an offboard signal."""
        if self.t_s < min(_PREFLIGHT_PASS_S, self.ready_delay_s):
            return False
        nav = self.nav_state
        if nav in _NEEDS_RC or nav in _NEVER_RUNS:
            return False
        if nav is NavState.OFFBOARD:
            return (self.t_s - self.last_setpoint_t) <= self.params["COM_OF_LOSS_T"]
        return True

    @property
    def system_status(self) -> int:
        """MAV_STATE as PX4's HEARTBEAT stream computes it (``streams/HEARTBEAT.hpp``)."""
        if self.nav_state is NavState.TERMINATION:
            return 7  # FLIGHT_TERMINATION
        if self.armed:
            return 5 if self.in_failsafe else 4  # CRITICAL / ACTIVE
        return 3 if self.preflight_checks_pass else 0  # STANDBY / UNINIT

    @property
    def landed_state(self) -> LandedState:
        if self.landed:
            return LandedState.ON_GROUND
        if self._action is _Action.TAKEOFF:
            return LandedState.TAKEOFF
        if self._action is _Action.LAND or (self._action is _Action.RTL and self._rtl_phase == "land"):
            return LandedState.LANDING
        return LandedState.IN_AIR

    @property
    def battery_remaining_frac(self) -> float:
        cap = self.params["BAT1_CAPACITY"]
        if cap <= 0.0:  # PX4's -1 (unknown): the stub simulates a 5000 mAh pack
            cap = _DEFAULT_CAPACITY_MAH
        floor = self.params["SIM_BAT_MIN_PCT"] / 100.0
        return max(floor, 1.0 - self.drained_mAh / cap)

    def battery_voltage_V(self) -> float:
        cells = max(1, self.params.get_int("BAT1_N_CELLS"))
        soc = self.battery_remaining_frac
        return cells * (3.5 + 0.7 * soc) - 0.005 * self.current_A

    # ----------------------------------------------------------------------------- mode changes
    def _user_change(self, nav: NavState, *, force: bool = False) -> bool:
        """UserModeIntention::change."""
        if self.nav_state is NavState.TERMINATION:
            return False
        if not (force or not self.armed) and not self.can_run(nav):
            return False
        self._user_nav = nav
        if nav not in _PREVENTS_ARMING:
            self._nav_after_disarm = nav
        self._clear_failsafe()
        self._enter(nav)
        return True

    def _clear_failsafe(self) -> None:
        self._failsafe_nav = None
        self._failsafe_action = None

    def _pos(self) -> np.ndarray:
        return np.array(self._fleet.pos_ned_m[self.index], dtype=float)

    def _yaw(self) -> float:
        return float(self._fleet.euler_rad[self.index][2])

    def _enter(self, nav: NavState) -> None:
        """Start flying ``nav`` (user intention or failsafe)."""
        pos = self._pos()
        self._yaw_hold = self._yaw()
        self._goto = None
        if not self.armed:
            self._action = _Action.IDLE
            return
        if nav is NavState.OFFBOARD:
            self._action = _Action.OFFBOARD
            if self.last_setpoint is not None and self.offboard_signal:
                self._apply(self.last_setpoint)
        elif nav is NavState.AUTO_TAKEOFF:
            self._start_takeoff(pos)
        elif nav is NavState.AUTO_LOITER:
            self._start_hold(pos)
        elif nav is NavState.AUTO_LAND:
            self._start_land(pos)
        elif nav is NavState.AUTO_RTL:
            self._start_rtl(pos)
        else:
            # A mode that cannot run while armed is only reached as a failsafe display mode; the
            # action was set by the failsafe.
            pass

    def _start_takeoff(self, pos: np.ndarray) -> None:
        rel = self._takeoff_rel_alt_m
        if not math.isfinite(rel):
            rel = self.params["MIS_TAKEOFF_ALT"]
        goal = np.array([pos[0], pos[1], self.home_ned_m[2] - rel])
        if not self.landed and pos[2] < goal[2]:
            goal[2] = pos[2]  # already above the takeoff altitude: just hold
        self._goto = _Goto(pos, goal)
        self._action = _Action.TAKEOFF
        if self.landed:
            self._fleet.reset_integrators(self.index)

    def _start_hold(self, pos: np.ndarray) -> None:
        if self.landed:
            self._action = _Action.IDLE
            return
        goal = pos
        if self._reposition is not None:
            goal, yaw = self._reposition
            if math.isfinite(yaw):
                self._yaw_hold = yaw
            self._reposition = None
        self._goto = _Goto(pos, goal)
        self._action = _Action.HOLD

    def _start_land(self, pos: np.ndarray) -> None:
        self._land_xy = pos[:2].copy()
        self._action = _Action.IDLE if self.landed else _Action.LAND

    def _start_rtl(self, pos: np.ndarray) -> None:
        if self.landed:
            self._action = _Action.IDLE
            return
        home = self.home_ned_m
        dxy = float(math.hypot(pos[0] - home[0], pos[1] - home[1]))
        rel_now = home[2] - pos[2]
        ret = self.params["RTL_RETURN_ALT"]
        cone = self.params["RTL_CONE_ANG"]
        if 0 < cone < 90:
            ret = min(ret, dxy / math.tan(math.radians(cone)))
        ret = max(ret, rel_now)
        self._goto = _Goto(pos, np.array([pos[0], pos[1], home[2] - ret]))
        self._rtl_phase = "climb" if dxy > 1.0 else "land"
        if self._rtl_phase == "land":
            self._land_xy = home[:2].copy()
        self._action = _Action.RTL

    # ----------------------------------------------------------------------------- commands
    def handle_command(self, command: int, p: tuple[float, ...], *, frame: int = -1) -> int:
        """A COMMAND_LONG/COMMAND_INT already addressed to this vehicle; returns MAV_RESULT.

        ``p`` is (param1..param7); for COMMAND_INT param5/6 are already degrees (x, y / 1e7) and
        ``frame`` is the COMMAND_INT frame (-1 for COMMAND_LONG).
        """
        if command == 400:
            return self._cmd_arm(p)
        if command == 22:
            return self._cmd_takeoff(p)
        if command == 21:
            return MAV_RESULT_ACCEPTED if self._user_change(NavState.AUTO_LAND, force=True) else (
                MAV_RESULT_TEMPORARILY_REJECTED)
        if command == 20:
            return MAV_RESULT_ACCEPTED if self._user_change(NavState.AUTO_RTL) else (
                MAV_RESULT_TEMPORARILY_REJECTED)
        if command == 176:
            return self._cmd_set_mode(p)
        if command == 192:
            return self._cmd_reposition(p, frame)
        if command == 179:
            return self._cmd_set_home(p)
        if command == 185:
            if math.isfinite(p[0]) and p[0] > 0.5:
                self._terminate("Flight termination by command")
            return MAV_RESULT_ACCEPTED
        return MAV_RESULT_UNSUPPORTED

    def _cmd_arm(self, p: tuple[float, ...]) -> int:
        if not math.isfinite(p[0]):
            return MAV_RESULT_UNSUPPORTED
        action = int(math.copysign(math.floor(abs(p[0]) + 0.5), p[0]))  # lroundf
        forced = math.isfinite(p[1]) and round(p[1]) == FORCE_MAGIC
        if action == 1:
            return self.arm()
        if action == 0:
            return self.disarm("Disarmed by external command", forced=forced)
        return MAV_RESULT_UNSUPPORTED

    def arm(self) -> int:
        if self.armed:
            return MAV_RESULT_ACCEPTED
        nav = self.nav_state
        ok = self.ready and self.can_run(nav) and nav not in (NavState.AUTO_LAND, NavState.AUTO_RTL,
                                                                NavState.TERMINATION)
        if not ok:
            self._text(2, "Arming denied: Resolve system health failures first")
            return MAV_RESULT_TEMPORARILY_REJECTED
        self.armed = True
        self._armed_t = self.t_s
        self._took_off_since_arming = False
        self.home_ned_m = self._pos()  # PX4 sets home on arming (on the ground)
        self._fleet.reset_integrators(self.index)
        self._fleet.set_armed(self.index, True)
        self._text(6, "Armed by external command")
        self._enter(nav)
        self._refresh_idle()
        return MAV_RESULT_ACCEPTED

    def disarm(self, reason: str, *, forced: bool = False) -> int:
        if not self.armed:
            return MAV_RESULT_ACCEPTED
        if not self.landed and not forced:
            self._text(2, "Disarming denied: not landed")
            return MAV_RESULT_TEMPORARILY_REJECTED
        self._do_disarm(reason)
        return MAV_RESULT_ACCEPTED

    def _do_disarm(self, reason: str) -> None:
        self.armed = False
        self._fleet.set_armed(self.index, False)
        self._text(6, reason)
        self._clear_failsafe()
        if self._user_nav is not NavState.TERMINATION:
            self._user_nav = self._nav_after_disarm
        self._action = _Action.IDLE
        self._goto = None
        self.active_setpoint = None

    def _terminate(self, reason: str) -> None:
        self._text(0, reason)
        self.armed = False
        self._fleet.set_armed(self.index, False)
        self._user_nav = NavState.TERMINATION
        self._nav_after_disarm = NavState.TERMINATION
        self._clear_failsafe()
        self._action = _Action.TERMINATED
        self.active_setpoint = None

    def _cmd_takeoff(self, p: tuple[float, ...]) -> int:
        alt_amsl = p[6]
        rel = math.nan
        if math.isfinite(alt_amsl):
            rel = max(alt_amsl - self.home_alt_amsl_m, self.params["MIS_TAKEOFF_ALT"])
        self._takeoff_rel_alt_m = rel
        ok = self._user_change(NavState.AUTO_TAKEOFF)
        return MAV_RESULT_ACCEPTED if ok else MAV_RESULT_TEMPORARILY_REJECTED

    def _cmd_set_mode(self, p: tuple[float, ...]) -> int:
        """Commander.cpp DO_SET_MODE: bit test on param1, custom main/sub in param2/param3."""
        base = int(p[0]) if math.isfinite(p[0]) else 0
        desired: NavState | None = None
        if base & _CUSTOM:
            main = int(p[1]) if math.isfinite(p[1]) else 0
            sub = int(p[2]) if math.isfinite(p[2]) else 0
            if main == 4:
                desired = _AUTO_SUB.get(sub)
                if desired is None:
                    self._text(2, "Unsupported auto mode")
                    return MAV_RESULT_TEMPORARILY_REJECTED
            elif main == 3:
                desired = _POSCTL_SUB.get(sub, NavState.POSCTL)
            else:
                desired = _MAIN.get(main)
        elif base & _AUTO:
            desired = NavState.AUTO_MISSION
        elif base & _MANUAL:
            if base & _GUIDED:
                desired = NavState.POSCTL
            elif base & _STABILIZE:
                desired = NavState.STAB
            else:
                desired = NavState.MANUAL
        if desired is None:
            return MAV_RESULT_ACCEPTED  # PX4: TRANSITION_NOT_CHANGED -> ACCEPTED
        if desired is self._user_nav and not self.in_failsafe:
            return MAV_RESULT_ACCEPTED
        ok = self._user_change(desired, force=desired is NavState.AUTO_LAND)
        return MAV_RESULT_ACCEPTED if ok else MAV_RESULT_TEMPORARILY_REJECTED

    def _cmd_reposition(self, p: tuple[float, ...], frame: int) -> int:
        flags = int(p[1]) if math.isfinite(p[1]) else 0
        if (flags & 1) == 0 or (flags & ~1) != 0:
            return MAV_RESULT_UNSUPPORTED
        self._reposition = self._reposition_goal(p, frame) if self.armed and not self.landed else None
        ok = self._user_change(NavState.AUTO_LOITER)
        return MAV_RESULT_ACCEPTED if ok else MAV_RESULT_TEMPORARILY_REJECTED

    def _reposition_goal(self, p: tuple[float, ...], frame: int) -> tuple[np.ndarray, float] | None:
        pos = self._pos()
        lat, lon, alt = p[4], p[5], p[6]
        if self.geodetic_to_world is None:
            return None
        if math.isfinite(alt) and frame in (6, 3):  # GLOBAL_RELATIVE_ALT(_INT): above home
            alt = alt + self.home_alt_amsl_m
        if math.isfinite(lat) and math.isfinite(lon) and math.isfinite(alt):
            goal = self.geodetic_to_world(lat, lon, alt)
        elif math.isfinite(lat) and math.isfinite(lon):
            goal = self.geodetic_to_world(lat, lon, self.home_alt_amsl_m)
            goal[2] = pos[2]
        else:
            goal = pos.copy()
            if math.isfinite(alt):
                goal[2] = self.geodetic_to_world_alt(alt)
        return goal, p[3]

    def geodetic_to_world_alt(self, alt_amsl_m: float) -> float:
        return float(self.home_ned_m[2] - (alt_amsl_m - self.home_alt_amsl_m))

    def _cmd_set_home(self, p: tuple[float, ...]) -> int:
        if math.isfinite(p[0]) and p[0] > 0.5:
            self.home_ned_m = self._pos()
            return MAV_RESULT_ACCEPTED
        if self.geodetic_to_world is None or not all(math.isfinite(v) for v in p[4:7]):
            return MAV_RESULT_DENIED
        self.home_ned_m = self.geodetic_to_world(p[4], p[5], p[6])
        self.home_alt_amsl_m = p[6]
        return MAV_RESULT_ACCEPTED

    # ----------------------------------------------------------------------------- offboard
    def on_offboard_setpoint(self, sp: Setpoint) -> None:
        """A valid SET_POSITION_TARGET_*: proof of life; flown only while in OFFBOARD."""
        self.last_setpoint = sp
        self.last_setpoint_t = self.t_s
        if self._failsafe_action is not None and self._user_nav is NavState.OFFBOARD and self.armed:
            # PX4's mode-fallback failsafe clears when its condition clears
            self._clear_failsafe()
            self._text(6, "Offboard signal regained")
            self._enter(NavState.OFFBOARD)
        if self.armed and self.nav_state is NavState.OFFBOARD:
            self._action = _Action.OFFBOARD
            self._apply(sp)

    def _apply(self, sp: Setpoint) -> None:
        self.active_setpoint = sp
        self._fleet.set_setpoint(
            self.index,
            pos_ned_m=sp.pos_ned_m,
            vel_ned_m_s=sp.vel_ned_m_s,
            acc_ned_m_s2=sp.acc_ned_m_s2,
            yaw_rad=sp.yaw_rad,
            yaw_rate_rad_s=sp.yaw_rate_rad_s,
        )

    # ----------------------------------------------------------------------------- periodic
    def tick(self, t_s: float, dt_s: float) -> None:
        """Advance to sim time ``t_s`` (``dt_s`` since the previous tick)."""
        self.t_s = t_s
        i = self.index
        on_ground = bool(self._fleet.on_ground[i])
        self._update_landed(on_ground)
        self._update_battery(dt_s)
        if self.armed:
            self._check_offboard_loss()
            self._check_auto_disarm()
        if self.armed:
            self._fly(dt_s)

    def _update_landed(self, on_ground: bool) -> None:
        if not on_ground:
            self._on_ground_since = math.inf
            if self.landed:
                self.landed = False
                if self.armed:
                    self._took_off_since_arming = True
                    self._text(6, "Takeoff detected")
            return
        if self._on_ground_since == math.inf:
            self._on_ground_since = self.t_s
        if not self.landed and self.t_s - self._on_ground_since >= LAND_DETECT_S:
            self.landed = True
            self._landed_since = self.t_s
            if self.armed:
                self._text(6, "Landing detected")
                self._on_landed()

    def _on_landed(self) -> None:
        if self._action in (_Action.LAND, _Action.RTL, _Action.HOLD, _Action.TAKEOFF):
            self._action = _Action.IDLE
            self._goto = None
        self._refresh_idle()

    def _update_battery(self, dt_s: float) -> None:
        if self.armed:
            hover_N = self._mass_kg * GRAVITY_M_S2
            thrust = float(self._fleet.thrust_N[self.index])
            self.current_A = IDLE_CURRENT_A + HOVER_CURRENT_A_PER_KG * self._mass_kg * max(thrust, 0.0) / hover_N
        else:
            self.current_A = 0.0
        self.drained_mAh += self.current_A * dt_s / 3.6

    def _check_offboard_loss(self) -> None:
        if self._user_nav is not NavState.OFFBOARD or self.in_failsafe or self.offboard_signal:
            return
        act = self.params.get_int("COM_OBL_RC_ACT")
        self._text(4, "Failsafe activated: no offboard signal")
        if act == 7:
            self._do_disarm("Disarmed by failsafe (offboard loss)")
            return
        if act == 6:
            self._terminate("Flight termination: offboard loss")
            return
        display = {1: NavState.ALTCTL, 2: NavState.STAB, 3: NavState.AUTO_RTL, 4: NavState.AUTO_LAND,
                   5: NavState.AUTO_LOITER}.get(act, NavState.POSCTL)
        self._failsafe_nav = display
        pos = self._pos()
        self._yaw_hold = self._yaw()
        self._goto = None
        if display is NavState.AUTO_RTL:
            self._start_rtl(pos)
        elif display is NavState.AUTO_LOITER:
            self._start_hold(pos)
        else:
            self._start_land(pos)  # Land, and the no-RC fallback of Position/Altitude/Stabilized
        self._failsafe_action = self._action

    def _check_auto_disarm(self) -> None:
        if not self.landed:
            return
        if self._took_off_since_arming:
            t_land = self.params["COM_DISARM_LAND"]
            if t_land > 0 and self.t_s - self._landed_since >= t_land:
                self._do_disarm("Disarmed by landing")
        else:
            t_pre = self.params["COM_DISARM_PRFLT"]
            if t_pre > 0 and self.t_s - self._armed_t >= t_pre and self._action is not _Action.TAKEOFF:
                self._do_disarm("Disarmed by auto preflight disarming")

    def _refresh_idle(self) -> None:
        if self.armed and self._action is _Action.IDLE:
            # armed on the ground, waiting: push down (motors at idle), keep the heading
            sp = Setpoint(_NAN3, (0.0, 0.0, 0.5), _NAN3, yaw_rad=self._yaw_hold)
            self._apply(sp)

    def _speeds(self) -> tuple[float, float, float]:
        p = self.params
        return (min(p["MPC_XY_CRUISE"], p["MPC_XY_VEL_MAX"]), p["MPC_Z_VEL_MAX_UP"], p["MPC_Z_VEL_MAX_DN"])

    def _land_speed(self, pos: np.ndarray) -> float:
        p = self.params
        h = self.home_ned_m[2] - pos[2]
        alt1, alt2 = p["MPC_LAND_ALT1"], p["MPC_LAND_ALT2"]
        v_fast, v_land = p["MPC_Z_VEL_MAX_DN"], p["MPC_LAND_SPEED"]
        if h >= alt1:
            return v_fast
        if h <= alt2 or alt1 <= alt2:
            return v_land
        return v_land + (v_fast - v_land) * (h - alt2) / (alt1 - alt2)

    def _track_goto(self, dt_s: float, v_xy: float, v_up: float, v_dn: float) -> None:
        assert self._goto is not None
        self._goto.advance(dt_s, v_xy, v_up, v_dn)
        g = self._goto
        self._apply(Setpoint(tuple(g.ref.tolist()), tuple(g.vel.tolist()), _NAN3,  # type: ignore[arg-type]
                             yaw_rad=self._yaw_hold, type_mask=0b110111000000))

    def _fly(self, dt_s: float) -> None:
        act = self._action
        pos = self._pos()
        v_xy, v_up, v_dn = self._speeds()
        if act is _Action.TAKEOFF and self._goto is not None:
            self._track_goto(dt_s, v_xy, self.params["MPC_TKO_SPEED"], v_dn)
            if self._goto.reached and abs(pos[2] - self._goto.goal[2]) < TAKEOFF_ALT_TOL_M:
                goal = self._goto.goal.copy()
                # navigator: takeoff done -> Hold at the takeoff point
                self._user_nav = NavState.AUTO_LOITER
                self._nav_after_disarm = NavState.AUTO_LOITER
                self._action = _Action.HOLD
                self._goto = _Goto(goal, goal)
        elif act is _Action.HOLD and self._goto is not None:
            self._track_goto(dt_s, v_xy, v_up, v_dn)
        elif act is _Action.LAND:
            vz = self._land_speed(pos)
            self._apply(Setpoint((float(self._land_xy[0]), float(self._land_xy[1]), math.nan),
                                 (math.nan, math.nan, vz), _NAN3, yaw_rad=self._yaw_hold))
        elif act is _Action.RTL and self._goto is not None:
            self._fly_rtl(pos, dt_s, v_xy, v_up, v_dn)
        elif act is _Action.IDLE:
            self._refresh_idle()

    def _fly_rtl(self, pos: np.ndarray, dt_s: float, v_xy: float, v_up: float, v_dn: float) -> None:
        assert self._goto is not None
        home = self.home_ned_m
        if self._rtl_phase == "land":
            vz = self._land_speed(pos)
            self._apply(Setpoint((float(self._land_xy[0]), float(self._land_xy[1]), math.nan),
                                 (math.nan, math.nan, vz), _NAN3, yaw_rad=self._yaw_hold))
            return
        self._track_goto(dt_s, v_xy, v_up, v_dn)
        if not self._goto.reached:
            return
        if self._rtl_phase == "climb":
            self._rtl_phase = "return"
            self._goto = _Goto(self._goto.goal, np.array([home[0], home[1], self._goto.goal[2]]))
        elif self._rtl_phase == "return" and float(np.linalg.norm(pos[:2] - home[:2])) < 1.0:
            self._rtl_phase = "land"
            self._land_xy = home[:2].copy()
