"""Failsafes and detectors of the stub's commander: land detector, battery, offboard loss, auto-disarm.

Owns what the commander checks every tick on its own (PX4 land_detector, battery simulation,
failsafe.cpp, Commander auto-disarm): the land detector (on the ground LAND_DETECT_S -> landed,
"Takeoff detected" / "Landing detected"), the battery (current ∝ thrust, 8 A per kg of airframe at
hover), the offboard-loss failsafe (armed in OFFBOARD with no setpoint for COM_OF_LOSS_T: the
COM_OBL_RC_ACT action, no-RC fallbacks descend in place) and auto-disarm (COM_DISARM_LAND after a
landing, COM_DISARM_PRFLT after arming without takeoff). A mixin of
``sitl_stub.commander.Commander`` on top of ``sitl_stub.navigator.Navigator``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

from sitl_stub.modes import Action, NavState
from sitl_stub.navigator import Navigator

__all__ = ["GRAVITY_M_S2", "HOVER_CURRENT_A_PER_KG", "IDLE_CURRENT_A", "LAND_DETECT_S", "Failsafes"]

GRAVITY_M_S2 = 9.80665
LAND_DETECT_S = 1.0  # on the ground this long -> landed (PX4 LNDMC_TRIG_TIME)
HOVER_CURRENT_A_PER_KG = 8.0
IDLE_CURRENT_A = 0.3


class Failsafes(Navigator):
    """Per-tick checks of the commander (a mixin: see the module docstring)."""

    # What the failsafes need from the commander beyond the navigator's (sitl_stub.commander.Commander).
    if TYPE_CHECKING:
        t_s: float
        _mass_kg: float
        _text: Callable[[int, str], None]
        _failsafe_nav: NavState | None
        _failsafe_action: Action | None
        _on_ground_since: float
        _landed_since: float
        _took_off_since_arming: bool
        _armed_t: float
        drained_mAh: float
        current_A: float

        @property
        def in_failsafe(self) -> bool: ...

        def _do_disarm(self, reason: str) -> None: ...

        def _terminate(self, reason: str) -> None: ...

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
        if self._action in (Action.LAND, Action.RTL, Action.HOLD, Action.TAKEOFF):
            self._action = Action.IDLE
            self._goto = None
        self._refresh_idle()

    def _update_battery(self, dt_s: float, thrust_N: float | None = None) -> None:
        if self.armed:
            hover_N = self._mass_kg * GRAVITY_M_S2
            thrust = float(self._fleet.thrust_N[self.index]) if thrust_N is None else thrust_N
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
            if t_pre > 0 and self.t_s - self._armed_t >= t_pre and self._action is not Action.TAKEOFF:
                self._do_disarm("Disarmed by auto preflight disarming")
