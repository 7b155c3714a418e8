"""Navigator of the stub's commander: how each auto mode flies (Takeoff, Hold, Land, RTL) and idle.

Owns the flight side of a mode once the commander has chosen it (PX4 navigator + flight tasks):
``_enter`` starts a mode, ``_fly`` advances it each commander tick through the fleet's
position/velocity cascade. Takeoff climbs at MPC_TKO_SPEED to the takeoff altitude then switches to
Hold; Hold keeps a position or flies to a DO_REPOSITION goal at MPC_XY_CRUISE; Land descends with
PX4's MPC_LAND_ALT1/ALT2 speed profile; RTL climbs to the cone-limited RTL_RETURN_ALT, flies home
and lands; armed on the ground it idles (thrust down, heading held). ``Goto`` is the bounded-speed
reference point these modes track. A mixin of ``sitl_stub.commander.Commander``: the state it
uses is the commander's, declared below.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from sitl_stub.modes import NAN3, Action, NavState, Setpoint

if TYPE_CHECKING:
    from sitl_stub.modes import FleetLike
    from sitl_stub.params import ParamStore

__all__ = ["TAKEOFF_ALT_TOL_M", "Goto", "Navigator"]

TAKEOFF_ALT_TOL_M = 0.3


class Goto:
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


class Navigator:
    """Flies the commander's current action (a mixin: see the module docstring)."""

    # What the navigator needs from the commander (sitl_stub.commander.Commander sets these).
    if TYPE_CHECKING:
        index: int
        params: ParamStore
        _fleet: FleetLike
        armed: bool
        landed: bool
        home_ned_m: np.ndarray
        last_setpoint: Setpoint | None
        active_setpoint: Setpoint | None
        _action: Action
        _goto: Goto | None
        _yaw_hold: float
        _takeoff_rel_alt_m: float
        _rtl_phase: str
        _land_xy: np.ndarray
        _reposition: tuple[np.ndarray, float] | None
        _user_nav: NavState
        _nav_after_disarm: NavState

        @property
        def offboard_signal(self) -> bool: ...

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
            self._action = Action.IDLE
            return
        if nav is NavState.OFFBOARD:
            self._action = Action.OFFBOARD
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
        self._goto = Goto(pos, goal)
        self._action = Action.TAKEOFF
        if self.landed:
            self._fleet.reset_integrators(self.index)

    def _start_hold(self, pos: np.ndarray) -> None:
        if self.landed:
            self._action = Action.IDLE
            return
        goal = pos
        if self._reposition is not None:
            goal, yaw = self._reposition
            if math.isfinite(yaw):
                self._yaw_hold = yaw
            self._reposition = None
        self._goto = Goto(pos, goal)
        self._action = Action.HOLD

    def _start_land(self, pos: np.ndarray) -> None:
        self._land_xy = pos[:2].copy()
        self._action = Action.IDLE if self.landed else Action.LAND

    def _start_rtl(self, pos: np.ndarray) -> None:
        if self.landed:
            self._action = Action.IDLE
            return
        home = self.home_ned_m
        dxy = float(math.hypot(pos[0] - home[0], pos[1] - home[1]))
        rel_now = home[2] - pos[2]
        ret = self.params["RTL_RETURN_ALT"]
        cone = self.params["RTL_CONE_ANG"]
        if 0 < cone < 90:
            ret = min(ret, dxy / math.tan(math.radians(cone)))
        ret = max(ret, rel_now)
        self._goto = Goto(pos, np.array([pos[0], pos[1], home[2] - ret]))
        self._rtl_phase = "climb" if dxy > 1.0 else "land"
        if self._rtl_phase == "land":
            self._land_xy = home[:2].copy()
        self._action = Action.RTL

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

    def _refresh_idle(self) -> None:
        if self.armed and self._action is Action.IDLE:
            # armed on the ground, waiting: push down (motors at idle), keep the heading
            sp = Setpoint(NAN3, (0.0, 0.0, 0.5), NAN3, yaw_rad=self._yaw_hold)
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
        self._apply(Setpoint(tuple(g.ref.tolist()), tuple(g.vel.tolist()), NAN3,  # type: ignore[arg-type]
                             yaw_rad=self._yaw_hold, type_mask=0b110111000000))

    def _fly(self, dt_s: float) -> None:
        act = self._action
        pos = self._pos()
        v_xy, v_up, v_dn = self._speeds()
        if act is Action.TAKEOFF and self._goto is not None:
            self._track_goto(dt_s, v_xy, self.params["MPC_TKO_SPEED"], v_dn)
            if self._goto.reached and abs(pos[2] - self._goto.goal[2]) < TAKEOFF_ALT_TOL_M:
                goal = self._goto.goal.copy()
                # navigator: takeoff done -> Hold at the takeoff point
                self._user_nav = NavState.AUTO_LOITER
                self._nav_after_disarm = NavState.AUTO_LOITER
                self._action = Action.HOLD
                self._goto = Goto(goal, goal)
        elif act is Action.HOLD and self._goto is not None:
            self._track_goto(dt_s, v_xy, v_up, v_dn)
        elif act is Action.LAND:
            vz = self._land_speed(pos)
            self._apply(Setpoint((float(self._land_xy[0]), float(self._land_xy[1]), math.nan),
                                 (math.nan, math.nan, vz), NAN3, yaw_rad=self._yaw_hold))
        elif act is Action.RTL and self._goto is not None:
            self._fly_rtl(pos, dt_s, v_xy, v_up, v_dn)
        elif act is Action.IDLE:
            self._refresh_idle()

    def _fly_rtl(self, pos: np.ndarray, dt_s: float, v_xy: float, v_up: float, v_dn: float) -> None:
        assert self._goto is not None
        home = self.home_ned_m
        if self._rtl_phase == "land":
            vz = self._land_speed(pos)
            self._apply(Setpoint((float(self._land_xy[0]), float(self._land_xy[1]), math.nan),
                                 (math.nan, math.nan, vz), NAN3, yaw_rad=self._yaw_hold))
            return
        self._track_goto(dt_s, v_xy, v_up, v_dn)
        if not self._goto.reached:
            return
        if self._rtl_phase == "climb":
            self._rtl_phase = "return"
            self._goto = Goto(self._goto.goal, np.array([home[0], home[1], self._goto.goal[2]]))
        elif self._rtl_phase == "return" and float(np.linalg.norm(pos[:2] - home[:2])) < 1.0:
            self._rtl_phase = "land"
            self._land_xy = home[:2].copy()
