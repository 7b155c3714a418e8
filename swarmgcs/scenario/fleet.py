"""N quadrotors of one airframe flown by the control cascade: the simulator's vehicle model.

``Fleet`` owns the packed state of N vehicles (``swarmgcs.scenario.dynamics``), their setpoints and
controller memory, and advances them in fixed physics substeps: each substep runs the control
cascade once (``swarmgcs.scenario.control.cascade``, zero-order hold) and one RK4 step of eq. 8-13, then
the ground contact. Everything is vectorised over the N vehicles; there is no Python loop over
vehicles in :meth:`Fleet.step` — except for small fleets (up to
``swarmgcs.scenario.scalar.SCALAR_MAX_VEHICLES``), where numpy's per-call overhead outweighs the
arithmetic and the same substep is computed vehicle by vehicle in Python floats
(``swarmgcs.scenario.scalar``; both forms agree to rounding and are tested against one frozen
reference). ``scalar=False`` forces the numpy form.

World frame: NED metres with the origin at the mission origin; the ground is the plane
z_ned = 0. Vehicles spawn at ``spawn_ned_m``: resting on the ground, disarmed, when z ≥ 0 there
(z is then set to 0); in flight when z < 0: armed, level, still, rotors at hover speed, holding
that position (position setpoint) until given another setpoint.

Setpoints follow PX4 offboard semantics (NaN = not controlled); see :meth:`Fleet.set_setpoint`.
``limits`` (PX4 MPC_* parameters) may be changed at any time and apply from the next substep;
:meth:`Fleet.set_vehicle_limits` changes one vehicle's.

Timing: :meth:`Fleet.step` advances by whole substeps of 1/physics_rate_hz; a ``dt_s`` that is
not a multiple carries the remainder to the next call, so ``t_s`` is always a whole number of
substeps and never runs ahead of the time asked for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

from swarmgcs.scenario.airframe import Airframe
from swarmgcs.scenario.control import ControlGains, Setpoints, TrackingLimits, cascade, wrap_pi
from swarmgcs.scenario.dynamics import (
    DEFAULT_PHYSICS_RATE_HZ,
    EUL,
    OMG,
    POS,
    ROT,
    STATE_SIZE,
    VEL,
    QuadParams,
    ground_contact,
    rk4_step,
)
from swarmgcs.scenario.scalar import SCALAR_MAX_VEHICLES, ScalarModel, limit_rows
from swarmgcs.scenario.scalar import substep as scalar_substep

__all__ = ["Fleet", "FleetEvent", "FleetEventKind", "TrackingLimits"]

Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


class FleetEventKind(StrEnum):
    TOUCHDOWN = "touchdown"
    HARD_LANDING = "hard_landing"
    LIFTOFF = "liftoff"


@dataclass(frozen=True)
class FleetEvent:
    """Something that happened to one vehicle during :meth:`Fleet.step`.

    A touchdown faster than the airframe's ``hard_landing_speed_m_s`` produces a TOUCHDOWN and
    then a HARD_LANDING event (same t_s). ``vertical_speed_m_s`` is the downward speed at
    touchdown (0 for lift-off).
    """

    vehicle: int
    t_s: float
    kind: FleetEventKind
    detail: str
    vertical_speed_m_s: float = 0.0


_A = TypeVar("_A", bound=np.ndarray[Any, Any])


def _ro(a: _A) -> _A:
    v = a.view()
    v.flags.writeable = False
    return v


def _vec3_or_nan(name: str, value: npt.ArrayLike | None) -> Array:
    if value is None:
        return np.full(3, np.nan)
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.shape != (3,):
        raise ValueError(f"{name} must have 3 components, got shape {np.shape(value)}")
    if np.isinf(arr).any():
        raise ValueError(f"{name} must be finite or NaN, got {arr.tolist()}")
    return arr


class Fleet:
    """N quadrotors of one airframe. World frame NED metres, origin at the mission origin; ground at z_ned=0."""

    def __init__(
        self,
        airframe: Airframe,
        spawn_ned_m: np.ndarray,
        *,
        physics_rate_hz: float | None = None,
        use_pd_eq20: bool = True,
        spawn_yaw_rad: np.ndarray | None = None,
        scalar: bool | None = None,
    ) -> None:
        spawn = np.atleast_2d(np.asarray(spawn_ned_m, dtype=float))
        if spawn.ndim != 2 or spawn.shape[1] != 3 or spawn.shape[0] < 1:
            raise ValueError(f"spawn_ned_m must be (N, 3), got shape {np.shape(spawn_ned_m)}")
        if not np.isfinite(spawn).all():
            raise ValueError("spawn_ned_m must be finite")
        rate = DEFAULT_PHYSICS_RATE_HZ if physics_rate_hz is None else float(physics_rate_hz)
        if not (math.isfinite(rate) and rate > 0.0):
            raise ValueError(f"physics_rate_hz must be > 0, got {physics_rate_hz!r}")
        self.n: int = spawn.shape[0]
        self.airframe: Airframe = airframe
        self.limits: TrackingLimits = TrackingLimits()
        self.t_s: float = 0.0
        self.physics_rate_hz: float = rate
        self.use_pd_eq20: bool = use_pd_eq20
        self.params: QuadParams = QuadParams.from_airframe(airframe)
        self.gains: ControlGains = ControlGains.from_airframe(airframe)
        self._h = 1.0 / rate
        self._substeps_done = 0
        self._pending_s = 0.0
        n = self.n
        x = np.zeros((n, STATE_SIZE))
        x[:, POS] = spawn
        on_ground = spawn[:, 2] >= 0.0
        x[on_ground, 2] = 0.0
        if spawn_yaw_rad is not None:
            x[:, 8] = np.broadcast_to(np.asarray(spawn_yaw_rad, dtype=float), (n,))
        x[~on_ground, ROT] = self.params.hover_rotor_speed_rad_s
        self._x = x
        self._acc = np.zeros((n, 3))
        self._on_ground = on_ground
        self._armed = ~on_ground  # vehicles spawned in the air fly; on the ground they start disarmed
        self._sp = Setpoints.empty(n)
        self._vel_int = np.zeros((n, 3))
        self._yaw_des = x[:, 8].copy()
        self._thrust_cmd = np.zeros(n)
        # spawned in the air: hold the spawn position until told otherwise
        self._sp.pos_ned_m[~on_ground] = spawn[~on_ground]
        self.scalar: bool = n <= SCALAR_MAX_VEHICLES if scalar is None else bool(scalar)
        """Step vehicle by vehicle in Python floats (swarmgcs.scenario.scalar) instead of numpy."""
        self._scalar_model = ScalarModel.build(self.params, self.gains)
        self._sp_version = 0
        self._sp_lists: tuple[object, int, tuple[list[Any], ...]] | None = None
        # the last scalar substep's results as lists, with the arrays made from them (valid while
        # those arrays are the state: the setters below that write into them drop it)
        self._lists: tuple[tuple[Any, ...], tuple[Any, ...]] | None = None

    # ---- read-only state (world NED) -----------------------------------------------------
    @property
    def pos_ned_m(self) -> Array:
        return _ro(self._x[:, POS])

    @property
    def vel_ned_m_s(self) -> Array:
        return _ro(self._x[:, VEL])

    @property
    def acc_ned_m_s2(self) -> Array:
        """Mean acceleration over the last substep (what an ideal IMU would integrate)."""
        return _ro(self._acc)

    @property
    def euler_rad(self) -> Array:
        """Roll, pitch, yaw (Z-Y-X, FRD body to NED); yaw in [-π, π)."""
        return _ro(self._x[:, EUL])

    @property
    def omega_body_rad_s(self) -> Array:
        return _ro(self._x[:, OMG])

    @property
    def rotor_speed_rad_s(self) -> Array:
        return _ro(self._x[:, ROT])

    @property
    def on_ground(self) -> BoolArray:
        return _ro(self._on_ground)

    @property
    def armed(self) -> BoolArray:
        return _ro(self._armed)

    @property
    def thrust_N(self) -> Array:
        """Actual collective thrust k_F Σ ω_i² (N,)."""
        w = self._x[:, ROT]
        return self.params.k_f_N_s2 * np.einsum("ij,ij->i", w, w)

    @property
    def thrust_cmd_N(self) -> Array:
        """Collective thrust the controller asked for in the last substep (eq. 15)."""
        return _ro(self._thrust_cmd)

    @property
    def setpoints(self) -> Setpoints:
        """The current setpoints (copies)."""
        sp = self._sp
        return Setpoints(
            sp.pos_ned_m.copy(),
            sp.vel_ned_m_s.copy(),
            sp.acc_ned_m_s2.copy(),
            sp.yaw_rad.copy(),
            sp.yaw_rate_rad_s.copy(),
        )

    # ---- commands --------------------------------------------------------------------------
    def _check_index(self, i: int) -> int:
        if not (0 <= int(i) < self.n):
            raise IndexError(f"vehicle index {i} out of range 0..{self.n - 1}")
        return int(i)

    def set_armed(self, i: int, armed: bool) -> None:
        """Arm or disarm vehicle i. Disarmed: motors commanded to 0, integrators reset."""
        i = self._check_index(i)
        if armed and not self._armed[i]:
            self._yaw_des[i] = self._x[i, 8]
        self._armed[i] = bool(armed)
        if not armed:
            self._vel_int[i] = 0.0
        self._lists = None

    def set_setpoint(
        self,
        i: int,
        *,
        pos_ned_m: npt.ArrayLike | None = None,
        vel_ned_m_s: npt.ArrayLike | None = None,
        acc_ned_m_s2: npt.ArrayLike | None = None,
        yaw_rad: float = float("nan"),
        yaw_rate_rad_s: float = float("nan"),
    ) -> None:
        """Replace vehicle i's setpoint (PX4 offboard semantics, NaN = not controlled).

        Position with velocity: velocity is feed-forward; velocity with acceleration:
        acceleration is feed-forward; mixed axes (e.g. x-y velocity + z position) work; an
        acceleration alone is flown open-loop on its axes; an axis with nothing finite holds
        zero velocity. A NaN yaw with a finite yaw rate turns at that rate; both NaN hold the
        current heading reference. Infinite values raise ValueError.
        """
        i = self._check_index(i)
        pos = _vec3_or_nan("pos_ned_m", pos_ned_m)
        vel = _vec3_or_nan("vel_ned_m_s", vel_ned_m_s)
        acc = _vec3_or_nan("acc_ned_m_s2", acc_ned_m_s2)
        if math.isinf(yaw_rad) or math.isinf(yaw_rate_rad_s):
            raise ValueError("yaw_rad and yaw_rate_rad_s must be finite or NaN")
        self._sp.pos_ned_m[i] = pos
        self._sp.vel_ned_m_s[i] = vel
        self._sp.acc_ned_m_s2[i] = acc
        self._sp.yaw_rad[i] = yaw_rad
        self._sp.yaw_rate_rad_s[i] = yaw_rate_rad_s
        self._sp_version += 1

    def set_setpoints(
        self,
        *,
        pos_ned_m: npt.ArrayLike | None = None,
        vel_ned_m_s: npt.ArrayLike | None = None,
        acc_ned_m_s2: npt.ArrayLike | None = None,
        yaw_rad: npt.ArrayLike | None = None,
        yaw_rate_rad_s: npt.ArrayLike | None = None,
    ) -> None:
        """Vectorised :meth:`set_setpoint` for all N vehicles at once ((N, 3) / (N,) arrays,
        None = all NaN). Used by batch runners; same semantics."""
        n = self.n

        def arr(value: npt.ArrayLike | None, shape: tuple[int, ...], name: str) -> Array:
            if value is None:
                return np.full(shape, np.nan)
            a = np.broadcast_to(np.asarray(value, dtype=float), shape).copy()
            if np.isinf(a).any():
                raise ValueError(f"{name} must be finite or NaN")
            return a

        self._sp = Setpoints(
            arr(pos_ned_m, (n, 3), "pos_ned_m"),
            arr(vel_ned_m_s, (n, 3), "vel_ned_m_s"),
            arr(acc_ned_m_s2, (n, 3), "acc_ned_m_s2"),
            arr(yaw_rad, (n,), "yaw_rad"),
            arr(yaw_rate_rad_s, (n,), "yaw_rate_rad_s"),
        )

    def set_vehicle_limits(self, i: int, **values: float) -> None:
        """Set vehicle i's MPC_* limits (``TrackingLimits`` field names, e.g. ``xy_vel_max_m_s=3.0``);
        the other vehicles keep theirs (a field shared by all becomes a per-vehicle array)."""
        i = self._check_index(i)
        lim = self.limits
        for name, value in values.items():
            if name not in TrackingLimits.__dataclass_fields__:
                raise AttributeError(f"TrackingLimits has no field {name!r}")
            cur = getattr(lim, name)
            arr = np.array(np.broadcast_to(np.asarray(cur, dtype=float), (self.n,)))
            arr[i] = float(value)
            setattr(lim, name, arr)

    def reset_integrators(self, i: int) -> None:
        """Zero vehicle i's velocity-loop integrators."""
        i = self._check_index(i)
        self._vel_int[i] = 0.0
        self._lists = None

    # ---- time --------------------------------------------------------------------------------
    def step(self, dt_s: float) -> list[FleetEvent]:
        """Advance by ``dt_s`` in fixed substeps (the remainder is carried); returns the events."""
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise ValueError(f"dt_s must be finite and >= 0, got {dt_s!r}")
        total = self._pending_s + dt_s
        k = math.floor(total / self._h + 1e-9)
        self._pending_s = max(0.0, total - k * self._h)
        events: list[FleetEvent] = []
        for _ in range(k):
            self._substep(events)
        return events

    def _substep(self, events: list[FleetEvent]) -> None:
        if self.scalar:
            self._substep_scalar(events)
        else:
            self._substep_numpy(events)

    def _setpoint_lists(self) -> tuple[list[Any], ...]:
        sp = self._sp
        cached = self._sp_lists
        if cached is None or cached[0] is not sp or cached[1] != self._sp_version:
            lists = (sp.pos_ned_m.tolist(), sp.vel_ned_m_s.tolist(), sp.acc_ned_m_s2.tolist(), sp.yaw_rad.tolist(),
                     sp.yaw_rate_rad_s.tolist())
            self._sp_lists = cached = (sp, self._sp_version, lists)
        return cached[2]

    def _substep_scalar(self, events: list[FleetEvent]) -> None:
        h = self._h
        pos, vel, acc, yaw, yaw_rate = self._setpoint_lists()
        arrays = (self._x, self._acc, self._vel_int, self._yaw_des, self._on_ground)
        cached = self._lists
        if cached is not None and all(a is b for a, b in zip(cached[0], arrays, strict=True)):
            state = cached[1]
        else:
            state = tuple(a.tolist() for a in arrays)
        try:
            res = scalar_substep(
                self._scalar_model, state[0], state[1], pos, vel, acc, yaw, yaw_rate, state[2], state[3],
                self._armed.tolist(), state[4], limit_rows(self.limits, self.n), h, self.use_pd_eq20,
            )
        except (ValueError, OverflowError):
            # math raises on an infinite angle where numpy gives NaN (a state that finite inputs never
            # reach): this substep in the numpy form, so that both forms behave alike
            self._substep_numpy(events)
            return
        self._x = np.array(res.x)
        self._acc = np.array(res.acc)
        self._vel_int = np.array(res.vel_int)
        self._yaw_des = np.array(res.yaw_des)
        self._thrust_cmd = np.array(res.thrust_cmd)
        self._on_ground = np.array(res.on_ground)
        self._lists = ((self._x, self._acc, self._vel_int, self._yaw_des, self._on_ground),
                       (res.x, res.acc, res.vel_int, res.yaw_des, res.on_ground))
        self._substeps_done += 1
        self.t_s = self._substeps_done * h
        if res.touchdown or res.liftoff:
            thr = self.params.hard_landing_speed_m_s
            for i, v in res.touchdown:
                events.append(FleetEvent(i, self.t_s, FleetEventKind.TOUCHDOWN, f"vz={v:.2f} m/s", v))
                if v > thr:
                    events.append(
                        FleetEvent(i, self.t_s, FleetEventKind.HARD_LANDING, f"vz={v:.2f} m/s > {thr:.2f} m/s", v)
                    )
            for i in res.liftoff:
                events.append(FleetEvent(i, self.t_s, FleetEventKind.LIFTOFF, "thrust > weight"))

    def _substep_numpy(self, events: list[FleetEvent]) -> None:
        h = self._h
        if not self._armed.any() and self._on_ground.all() and not self._x[:, ROT].any():
            self._substep_all_resting()
            return
        x = self._x
        out = cascade(
            x,
            self._acc,
            self._sp,
            self._vel_int,
            self._yaw_des,
            self._armed,
            self._on_ground,
            self.params,
            self.gains,
            self.limits,
            h,
            use_pd_eq20=self.use_pd_eq20,
        )
        x_new = rk4_step(x, out.rotor_cmd_rad_s, self.params, h)
        contact = ground_contact(x, x_new, self._on_ground)
        x_new = contact.x
        x_new[:, 8] = (x_new[:, 8] + np.pi) % (2.0 * np.pi) - np.pi
        self._acc = (x_new[:, VEL] - x[:, VEL]) / h
        if np.any(contact.on_ground):
            self._acc[contact.on_ground] = 0.0
        self._x = x_new
        self._vel_int = out.vel_int_m_s2
        self._yaw_des = out.yaw_des_rad
        self._thrust_cmd = out.thrust_cmd_N
        self._substeps_done += 1
        self.t_s = self._substeps_done * h
        self._on_ground = contact.on_ground
        if np.any(contact.touchdown) or np.any(contact.liftoff):
            self._record(events, contact.touchdown, contact.liftoff, contact.impact_speed_m_s)

    def _substep_all_resting(self) -> None:
        """Every vehicle resting, disarmed, rotors stopped: the substep is the identity on the state
        (what the full substep computes for such a vehicle; see swarmgcs.scenario.scalar), only the
        yaw reference follows a yaw-rate setpoint."""
        h = self._h
        sp = self._sp
        x = self._x.copy()
        x[:, 2] = 0.0
        x[:, 3:8] = 0.0
        x[:, 9:12] = 0.0
        x[:, 8] = (x[:, 8] + np.pi) % (2.0 * np.pi) - np.pi
        rate = np.where(np.isfinite(sp.yaw_rate_rad_s), sp.yaw_rate_rad_s, 0.0)
        self._yaw_des = np.where(np.isfinite(sp.yaw_rad), sp.yaw_rad, wrap_pi(self._yaw_des + rate * h))
        self._x = x
        self._acc = np.zeros((self.n, 3))
        self._vel_int = np.zeros((self.n, 3))
        self._thrust_cmd = np.zeros(self.n)
        self._substeps_done += 1
        self.t_s = self._substeps_done * h

    def _record(self, events: list[FleetEvent], touchdown: BoolArray, liftoff: BoolArray, impact: Array) -> None:
        thr = self.params.hard_landing_speed_m_s
        for i in np.flatnonzero(touchdown):
            v = float(impact[i])
            events.append(FleetEvent(int(i), self.t_s, FleetEventKind.TOUCHDOWN, f"vz={v:.2f} m/s", v))
            if v > thr:
                events.append(
                    FleetEvent(int(i), self.t_s, FleetEventKind.HARD_LANDING, f"vz={v:.2f} m/s > {thr:.2f} m/s", v)
                )
        for i in np.flatnonzero(liftoff):
            events.append(FleetEvent(int(i), self.t_s, FleetEventKind.LIFTOFF, "thrust > weight"))
