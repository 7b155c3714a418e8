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

Where it lives: the mode vocabulary in ``sitl_stub.modes``, how the auto modes fly in
``sitl_stub.navigator``, the land detector, battery, offboard-loss failsafe and auto-disarm in
``sitl_stub.failsafe``; this module keeps the mode intention, arming, the command handlers and the
state views the streams read.

All times are sim seconds. The commander is pure logic over the ``FleetLike`` interface: no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from sitl_stub.failsafe import Failsafes
from sitl_stub.modes import (
    AUTO_SUB,
    DEFAULT_CAPACITY_MAH,
    FLAG_ARMED,
    FLAG_AUTO,
    FLAG_CUSTOM,
    FLAG_GUIDED,
    FLAG_MANUAL,
    FLAG_STABILIZE,
    MAIN_MODES,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_RESULT_UNSUPPORTED,
    NEEDS_RC,
    NEVER_RUNS,
    POSCTL_SUB,
    PREFLIGHT_PASS_S,
    PREVENTS_ARMING,
    Action,
    FleetLike,
    LandedState,
    NavState,
    Setpoint,
)
from sitl_stub.navigator import Goto
from sitl_stub.params import ParamStore

__all__ = [  # the mode vocabulary is re-exported for existing importers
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

FORCE_MAGIC = 21196


class Commander(Failsafes):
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
        self._failsafe_action: Action | None = None
        self._action = Action.IDLE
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
        self._goto: Goto | None = None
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
        if nav in NEEDS_RC or nav in NEVER_RUNS:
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
        return self.nav_state.base_flags | (FLAG_ARMED if self.armed else 0)

    @property
    def custom_mode(self) -> int:
        return self.nav_state.custom_mode

    @property
    def preflight_checks_pass(self) -> bool:
        """PX4's vehicle_status.pre_flight_checks_pass as PX4 v1.16 SITL showed it: true from ~2 s
        after boot, long before GPS and the estimate are ready (the pre-arm bit waits for those),
        false while the selected mode cannot run for lack of RC or of an offboard signal."""
        if self.t_s < min(PREFLIGHT_PASS_S, self.ready_delay_s):
            return False
        nav = self.nav_state
        if nav in NEEDS_RC or nav in NEVER_RUNS:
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
        if self._action is Action.TAKEOFF:
            return LandedState.TAKEOFF
        if self._action is Action.LAND or (self._action is Action.RTL and self._rtl_phase == "land"):
            return LandedState.LANDING
        return LandedState.IN_AIR

    @property
    def battery_remaining_frac(self) -> float:
        cap = self.params["BAT1_CAPACITY"]
        if cap <= 0.0:  # PX4's -1 (unknown): the stub simulates a 5000 mAh pack
            cap = DEFAULT_CAPACITY_MAH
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
        if nav not in PREVENTS_ARMING:
            self._nav_after_disarm = nav
        self._clear_failsafe()
        self._enter(nav)
        return True

    def _clear_failsafe(self) -> None:
        self._failsafe_nav = None
        self._failsafe_action = None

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
        self._action = Action.IDLE
        self._goto = None
        self.active_setpoint = None

    def _terminate(self, reason: str) -> None:
        self._text(0, reason)
        self.armed = False
        self._fleet.set_armed(self.index, False)
        self._user_nav = NavState.TERMINATION
        self._nav_after_disarm = NavState.TERMINATION
        self._clear_failsafe()
        self._action = Action.TERMINATED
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
        if base & FLAG_CUSTOM:
            main = int(p[1]) if math.isfinite(p[1]) else 0
            sub = int(p[2]) if math.isfinite(p[2]) else 0
            if main == 4:
                desired = AUTO_SUB.get(sub)
                if desired is None:
                    self._text(2, "Unsupported auto mode")
                    return MAV_RESULT_TEMPORARILY_REJECTED
            elif main == 3:
                desired = POSCTL_SUB.get(sub, NavState.POSCTL)
            else:
                desired = MAIN_MODES.get(main)
        elif base & FLAG_AUTO:
            desired = NavState.AUTO_MISSION
        elif base & FLAG_MANUAL:
            if base & FLAG_GUIDED:
                desired = NavState.POSCTL
            elif base & FLAG_STABILIZE:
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
            self._action = Action.OFFBOARD
            self._apply(sp)

    # ----------------------------------------------------------------------------- periodic
    def tick(self, t_s: float, dt_s: float, *, on_ground: bool | None = None, thrust_N: float | None = None) -> None:
        """Advance to sim time ``t_s`` (``dt_s`` since the previous tick). ``on_ground`` and
        ``thrust_N`` are this vehicle's from the fleet, read here when not given (the stub reads
        them for every vehicle at once)."""
        self.t_s = t_s
        i = self.index
        if on_ground is None:
            on_ground = bool(self._fleet.on_ground[i])
        self._update_landed(on_ground)
        self._update_battery(dt_s, thrust_N)
        if self.armed:
            self._check_offboard_loss()
            self._check_auto_disarm()
        if self.armed:
            self._fly(dt_s)
