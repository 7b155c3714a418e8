"""The capture controller: the one place where the law's pieces are composed into setpoints.

Every path that flies the law calls :meth:`Controller.step` — the live ground station
(``Supervisor._tick``, so ``swarmgcs start`` and ``swarmgcs agent`` alike), the offline
simulator (``swarmgcs sim``, both models) and the benchmarks. One step, for every agent at once
(arrays ``(..., N, d)``; any leading batch axis, e.g. R seeds offline):

1. which agents are controlled: those the caller marks ``active`` whose measured state is
   finite and whose target estimate is usable and finite; an active agent without one gets the
   *hold* setpoint (zero velocity, zero feed-forward) and ``flags.hold``;
2. the estimate-error process (``BoundedErrors`` modes, the paper's ‖v_T − v̂_T‖ ≤ b_v,
   ‖a_T − â_T‖ ≤ b_a) adds its errors to the estimate (mode ``none`` when the estimate is a real
   sensing estimate with its own error);
3. the law (eq. 4-5, :func:`capture_control`) in the setpoint mode:
   ``reference`` — on the double-integrator reference state (x_r, v_r) carried in
   :class:`ControllerState`, integrated with a_r = u/m and re-anchored toward the measured state;
   the setpoint is v_r with a_r as feed-forward; ``feedback`` — on the measured state, setpoint
   v + a·τ with a = u/m;
4. acceleration and speed limits (by norm);
5. the closing-speed guard (:func:`closing_speed_guard`, docs/capture.md) on the commanded
   velocity relative to the estimated target velocity, damped by the *measured* one (the vehicle's
   lag ``closing_lag_s`` and the gain on its shortfall ``closing_lag_gain``), tightened by b_v (or
   by the estimate's own online bound when larger), then the speed limit again;
6. where the guard acts, the inward-normal part of the acceleration feed-forward is dropped, so a
   vehicle is never pushed toward the target by an attraction the guard has cancelled.

Whatever the inputs, the setpoints are finite (non-finite inputs make an agent hold).

The state is explicit and returned anew (the error process's random generator is the one
mutable part: it advances). An agent that is not controlled in a step loses its reference state,
so it restarts from its measured state when it is controlled again (after an operator hold, a
lost estimate, a link gap).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Literal

import numpy as np

from swarmgcs.capture.errors import advance_errors, initial_errors
from swarmgcs.capture.law import (
    _POS_LIMIT_M,
    _VEL_LIMIT_M_S,
    CaptureParams,
    capture_control,
    closing_speed_guard,
    interaction_from_offsets,
    interaction_term,
)
from swarmgcs.capture.reference import feedback_setpoint, limit_norm, reference_step

if TYPE_CHECKING:
    from swarmgcs.config import Mission

__all__ = [
    "Controller",
    "ControllerConfig",
    "ControllerState",
    "Flags",
    "Measured",
    "Neighbours",
    "Setpoints",
    "TargetEstimate",
    "egress_step",
    "reach_m",
    "takeoff_clear",
    "takeoff_horizon_s",
    "trim_feedforward",
]

SetpointMode = Literal["reference", "feedback"]
_MAX_DT_S = 1.0


@dataclass(frozen=True)
class ControllerConfig:
    """Everything the controller needs besides its state (built from a mission by :meth:`from_mission`)."""

    params: CaptureParams
    setpoint_mode: SetpointMode = "feedback"
    max_speed_m_s: float = 5.0
    max_accel_m_s2: float = 4.0
    feedback_tau_s: float = 0.3
    reanchor_gain: float = 0.5
    closing_rate_s: float = 0.5  # the mission default (swarmgcs.config.Capture)
    closing_margin_m: float = 0.3
    closing_lag_s: float = 0.8  # the damped barrier (closing_speed_guard); 0: off
    closing_lag_gain: float = 1.0
    b_v: float = 0.0
    b_a: float = 0.0
    errors: str = "none"
    error_tau_s: float = 2.0

    @classmethod
    def from_mission(cls, mission: Mission, errors: str | None = None) -> ControllerConfig:
        """The mission's controller. ``errors`` (the offline simulator's) overrides
        ``estimation.errors``; otherwise with ``estimation.source = "sensing"`` no errors are
        injected (the estimate has its own)."""
        cap, ctl, est = mission.capture, mission.control, mission.estimation
        mode = errors if errors is not None else ("none" if est.source == "sensing" else est.errors)
        return cls(
            params=CaptureParams.from_config(cap),
            setpoint_mode=ctl.setpoint_mode,
            max_speed_m_s=ctl.max_speed_m_s,
            max_accel_m_s2=ctl.max_accel_m_s2,
            feedback_tau_s=ctl.feedback_tau_s,
            reanchor_gain=ctl.reanchor_gain,
            closing_rate_s=cap.closing_rate_s,
            closing_margin_m=cap.closing_margin_m,
            closing_lag_s=cap.closing_lag_s,
            closing_lag_gain=cap.closing_lag_gain,
            b_v=cap.b_v,
            b_a=cap.b_a,
            errors=mode,
            error_tau_s=est.error_tau_s,
        )


@dataclass(frozen=True)
class ControllerState:
    """Reference-model state per agent (mission frame) and the error process's state."""

    ref_pos_m: np.ndarray  # (..., N, d)
    ref_vel_m_s: np.ndarray  # (..., N, d)
    ref_valid: np.ndarray  # (..., N) bool: False -> restart from the measured state
    err_vel_m_s: np.ndarray  # (..., N, d)
    err_acc_m_s2: np.ndarray  # (..., N, d)
    rng: np.random.Generator


@dataclass(frozen=True)
class Measured:
    """The agents' measured state; ``active`` (..., N) marks the agents to control (None: all)."""

    pos_m: np.ndarray
    vel_m_s: np.ndarray
    active: np.ndarray | None = None


@dataclass(frozen=True)
class TargetEstimate:
    """Each agent's estimate of the target (broadcast against (..., N, d)).

    ``usable`` (..., N): False where the estimate is lost (the agent holds). ``bound_vel_m_s``
    (..., N): the estimator's own bound on its velocity error; the guard is tightened by the
    larger of it and ``b_v``."""

    pos_m: np.ndarray
    vel_m_s: np.ndarray
    acc_m_s2: np.ndarray
    usable: np.ndarray | None = None
    bound_vel_m_s: np.ndarray | None = None


@dataclass(frozen=True)
class Neighbours:
    """Where the neighbour term h of eq. 5 comes from (default: the controlled agents' own positions).

    ``others_pos_m`` (M, d): more agents (flown by other processes) that repel but are not
    controlled here. ``offsets_m`` (..., N, K, d) with ``valid`` (..., N, K): sensed
    z_i − z_j per agent instead of positions."""

    others_pos_m: np.ndarray | None = None
    offsets_m: np.ndarray | None = None
    valid: np.ndarray | None = None


@dataclass(frozen=True)
class Setpoints:
    """Velocity setpoint and acceleration feed-forward per agent (zero where not controlled)."""

    vel_m_s: np.ndarray
    acc_m_s2: np.ndarray


@dataclass(frozen=True)
class Flags:
    """Per agent (..., N): ``commanded`` (a capture setpoint), ``hold`` (asked to control but
    without a usable estimate or measurement: the hold setpoint), ``limited`` (a speed or
    acceleration limit acted), ``guard`` (the closing-speed guard acted)."""

    commanded: np.ndarray
    hold: np.ndarray
    limited: np.ndarray
    guard: np.ndarray


def trim_feedforward(acc: np.ndarray, z: np.ndarray, P: np.ndarray, guard: np.ndarray) -> np.ndarray:
    """Where ``guard`` is set, remove the inward-normal part of the feed-forward ``acc``."""
    if not np.any(guard):
        return acc
    n = z @ P.T
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    inward = np.minimum(np.einsum("...i,...i->...", acc, n), 0.0)
    return acc - np.where(guard, inward, 0.0)[..., None] * n


def _finite_rows(a: np.ndarray) -> np.ndarray:
    return np.all(np.isfinite(a), axis=-1)


class Controller:
    """The capture controller for a mission (see the module docstring)."""

    def __init__(self, config: ControllerConfig) -> None:
        self.config = config

    def initial_state(self, shape: tuple[int, ...], rng: np.random.Generator) -> ControllerState:
        """State for agents of ``shape`` = (..., N, d): no reference yet, the error process at t = 0."""
        c = self.config
        e_v, e_a = initial_errors(shape, c.b_v, c.b_a, c.errors, rng)
        return ControllerState(
            ref_pos_m=np.zeros(shape), ref_vel_m_s=np.zeros(shape), ref_valid=np.zeros(shape[:-1], dtype=bool),
            err_vel_m_s=e_v, err_acc_m_s2=e_a, rng=rng,
        )  # fmt: skip

    def step(
        self,
        state: ControllerState,
        measured: Measured,
        target: TargetEstimate,
        neighbours: Neighbours | None,
        dt_s: float,
    ) -> tuple[Setpoints, Flags, ControllerState]:
        c = self.config
        p = c.params
        P = p.P
        dt = float(dt_s) if np.isfinite(dt_s) else 0.0
        dt = min(max(dt, 0.0), _MAX_DT_S)
        x_in = np.asarray(measured.pos_m, dtype=float)
        shape = x_in.shape
        lead = shape[:-1]
        v_in = np.broadcast_to(np.asarray(measured.vel_m_s, dtype=float), shape)
        asked = np.ones(lead, dtype=bool) if measured.active is None else np.broadcast_to(measured.active, lead)
        pT_in = np.broadcast_to(np.asarray(target.pos_m, dtype=float), shape)
        vT_in = np.broadcast_to(np.asarray(target.vel_m_s, dtype=float), shape)
        aT_in = np.broadcast_to(np.asarray(target.acc_m_s2, dtype=float), shape)
        usable = np.ones(lead, dtype=bool) if target.usable is None else np.broadcast_to(target.usable, lead)
        ok = (
            asked & usable & _finite_rows(x_in) & _finite_rows(v_in)
            & _finite_rows(pT_in) & _finite_rows(vT_in) & _finite_rows(aT_in)
        )  # fmt: skip
        okv = ok[..., None]
        # the law's own input range (swarmgcs.capture.law), so the guard's arithmetic stays finite too
        x = np.clip(np.where(okv, x_in, 0.0), -_POS_LIMIT_M, _POS_LIMIT_M)
        v = np.clip(np.where(okv, v_in, 0.0), -_VEL_LIMIT_M_S, _VEL_LIMIT_M_S)
        pT = np.clip(np.where(okv, pT_in, 0.0), -_POS_LIMIT_M, _POS_LIMIT_M)
        vT = np.clip(np.where(okv, vT_in, 0.0), -_VEL_LIMIT_M_S, _VEL_LIMIT_M_S)
        aT = np.clip(np.where(okv, aT_in, 0.0), -_VEL_LIMIT_M_S, _VEL_LIMIT_M_S)
        z = x - pT

        e_v, e_a = advance_errors(
            state.err_vel_m_s, state.err_acc_m_s2, c.errors, c.b_v, c.b_a, c.error_tau_s, dt, z, P, state.rng
        )
        vhat = vT + e_v
        ahat = aT + e_a
        guard_b_v: float | np.ndarray = c.b_v
        if target.bound_vel_m_s is not None:
            bound = np.broadcast_to(np.asarray(target.bound_vel_m_s, dtype=float), lead)
            guard_b_v = np.maximum(c.b_v, np.where(np.isfinite(bound), bound, 0.0))
        h = self._interaction(x, ok, neighbours)

        if c.setpoint_mode == "reference":
            start = ~(state.ref_valid & ok) | ~_finite_rows(state.ref_pos_m) | ~_finite_rows(state.ref_vel_m_s)
            xr0 = np.where(start[..., None], x, state.ref_pos_m)
            vr0 = np.where(start[..., None], v, state.ref_vel_m_s)
            u = capture_control(xr0, vr0, pT, vhat, ahat, p, h=h)
            xr, vr, acc, limited = reference_step(
                xr0, vr0, u, p.mass_kg, dt, x, v, c.reanchor_gain, c.max_speed_m_s, c.max_accel_m_s2
            )
            vcmd = vr
        else:
            u = capture_control(x, v, pT, vhat, ahat, p, h=h)
            vcmd, acc, limited = feedback_setpoint(
                v, u, p.mass_kg, c.feedback_tau_s, c.max_speed_m_s, c.max_accel_m_s2
            )
        w, guard = closing_speed_guard(z, vcmd - vhat, P, c.closing_rate_s, c.closing_margin_m, guard_b_v,
                                       w_meas=v - vhat, lag_s=c.closing_lag_s, lag_gain=c.closing_lag_gain)
        vcmd, v_lim = limit_norm(vhat + w, c.max_speed_m_s)
        acc = trim_feedforward(acc, z, P, guard)
        good = ok & _finite_rows(vcmd) & _finite_rows(acc)
        goodv = good[..., None]
        vcmd = np.where(goodv, vcmd, 0.0)
        acc = np.where(goodv, acc, 0.0)

        if c.setpoint_mode == "reference":
            ref_pos = np.where(goodv, xr, state.ref_pos_m)
            ref_vel = np.where(goodv, vcmd, state.ref_vel_m_s)  # the guarded reference velocity
        else:
            ref_pos, ref_vel = state.ref_pos_m, state.ref_vel_m_s
        new_state = replace(state, ref_pos_m=ref_pos, ref_vel_m_s=ref_vel, ref_valid=good, err_vel_m_s=e_v,
                            err_acc_m_s2=e_a)  # fmt: skip
        flags = Flags(commanded=good, hold=asked & ~good, limited=(limited | v_lim) & good, guard=guard & good)
        return Setpoints(vel_m_s=vcmd, acc_m_s2=acc), flags, new_state

    def _interaction(self, x: np.ndarray, ok: np.ndarray, nb: Neighbours | None) -> np.ndarray:
        p = self.config.params
        kind, sigma, r_v = p.repulsion_kind, p.sigma, p.r_v_m
        if nb is not None and nb.offsets_m is not None:
            off = np.asarray(nb.offsets_m, dtype=float)
            valid = np.ones(off.shape[:-1], dtype=bool) if nb.valid is None else np.asarray(nb.valid, dtype=bool)
            valid = valid & _finite_rows(off) & ok[..., None]
            return interaction_from_offsets(np.where(valid[..., None], off, 0.0), valid, kind, sigma, r_v)
        others = None
        if nb is not None and nb.others_pos_m is not None:
            o = np.asarray(nb.others_pos_m, dtype=float).reshape(-1, x.shape[-1])
            others = o[_finite_rows(o)]
        if x.ndim == 2:
            h = np.zeros_like(x)
            idx = np.flatnonzero(ok)
            if idx.size:
                pos = x[idx] if others is None or others.shape[0] == 0 else np.vstack([x[idx], others])
                h[idx] = interaction_term(pos, kind, sigma, r_v)[: idx.size]
            return h
        if others is not None and others.shape[0]:
            raise ValueError("others_pos_m is supported without a batch axis only")
        if np.all(ok):
            return interaction_term(x, kind, sigma, r_v)
        mask = ok[..., :, None] & ok[..., None, :]
        return interaction_term(x, kind, sigma, r_v, neighbor_mask=mask) * ok[..., None]


def reach_m(P: np.ndarray, vel_m_s: np.ndarray, acc_m_s2: np.ndarray, b_v: float | np.ndarray,
            horizon_s: float | np.ndarray) -> np.ndarray:  # fmt: skip
    """How far the target can get from its estimated position within ``horizon_s``, plus the
    distancing ellipsoid's largest semi-axis a_max: a point farther than this (Euclidean) from the
    target stays outside E(P, x_T) over the horizon if the target's speed grows no faster than its
    estimated along-track acceleration a_∥ = â·v̂/‖v̂‖ and stays within b_v of that
    (‖v(t)‖ ≤ ‖v̂‖ + b_v + max(a_∥, 0)·t). The part of â normal to v̂ turns the path (a circle's
    centripetal acceleration) without speeding the target up, so it cannot carry it farther than
    its speed does: reach = a_max + (‖v̂‖ + b_v)·T + ½·max(a_∥, 0)·T².

    A target estimated at rest (‖v̂‖ ≤ b_v) is predicted to stay there but for its estimated
    acceleration, all of it taken as along-track (no b_v allowance: the paper's precondition, every
    agent starts outside E, is what protects it), or every spot within a_max + b_v·T of a static
    target would wait for ever. Shapes (..., d) -> (...); see docs/capture.md."""
    a_max = float(np.sqrt(1.0 / np.linalg.eigvalsh(P).min()))
    T = np.asarray(horizon_s, dtype=float)
    v = np.nan_to_num(np.asarray(vel_m_s, dtype=float))
    a = np.nan_to_num(np.asarray(acc_m_s2, dtype=float))
    speed = np.linalg.norm(v, axis=-1)
    moving = speed > b_v
    along = np.sum(a * v, axis=-1) / np.maximum(speed, 1e-12)
    grow = np.where(moving, np.maximum(along, 0.0), np.linalg.norm(a, axis=-1))
    allowance = np.where(moving, b_v, 0.0)
    return a_max + (speed + allowance) * T + 0.5 * grow * T * T


TAKEOFF_SPEED_M_S = 1.5  # PX4's MPC_TKO_SPEED: the take-off climb the gate is sized with
TAKEOFF_OVERHEAD_S = 4.0  # arming, pre-stream (1.2 s), OFFBOARD switch, with margin


def takeoff_horizon_s(climb_m: float | np.ndarray) -> np.ndarray:
    """Time from arming to capturing for a climb of ``climb_m`` (the take-off gate's horizon)."""
    return np.asarray(climb_m, dtype=float) / TAKEOFF_SPEED_M_S + TAKEOFF_OVERHEAD_S


def takeoff_clear(P: np.ndarray, spots_m: np.ndarray, pos_m: np.ndarray, vel_m_s: np.ndarray, acc_m_s2: np.ndarray,
                  b_v: float, horizon_s: np.ndarray) -> np.ndarray:  # fmt: skip
    """The take-off gate's test (docs/capture.md), for target states (..., d) and take-off spots
    (N, d) with their climb horizons (N,): True (...) where every spot is farther from the target
    than :func:`reach_m` over its horizon, i.e. the target cannot come within the distancing
    ellipsoid of any spot before its vehicle is capturing."""
    pT = np.asarray(pos_m, dtype=float)[..., None, :]
    reach = reach_m(P, np.asarray(vel_m_s, dtype=float)[..., None, :], np.asarray(acc_m_s2, dtype=float)[..., None, :],
                    b_v, np.asarray(horizon_s, dtype=float))  # fmt: skip
    dist = np.linalg.norm(np.asarray(spots_m, dtype=float) - pT, axis=-1)
    return np.all(dist >= reach, axis=-1)


def egress_step(
    config: ControllerConfig, measured: Measured, target: TargetEstimate, speed_m_s: float, horizon_s: np.ndarray
) -> tuple[Setpoints, np.ndarray, np.ndarray]:
    """The end of a mission: fly each agent away from the target along the outward normal of the
    distancing ellipsoid at ``speed_m_s`` relative to the estimated target velocity (so s only
    grows), with the closing-speed guard still acting, the target's acceleration fed forward
    without its inward part, and the speed limit. Returns (setpoints, commanded (..., N), clear
    (..., N)): clear where the agent is farther from the target than :func:`reach_m` over
    ``horizon_s`` (its landing time), i.e. where it can land without the target reaching it."""
    c = config
    P = c.params.P
    x_in = np.asarray(measured.pos_m, dtype=float)
    shape = x_in.shape
    lead = shape[:-1]
    v_in = np.broadcast_to(np.asarray(measured.vel_m_s, dtype=float), shape)
    pT_in = np.broadcast_to(np.asarray(target.pos_m, dtype=float), shape)
    vT_in = np.broadcast_to(np.asarray(target.vel_m_s, dtype=float), shape)
    aT_in = np.broadcast_to(np.asarray(target.acc_m_s2, dtype=float), shape)
    asked = np.ones(lead, dtype=bool) if measured.active is None else np.broadcast_to(measured.active, lead)
    usable = np.ones(lead, dtype=bool) if target.usable is None else np.broadcast_to(target.usable, lead)
    ok = asked & usable & _finite_rows(x_in) & _finite_rows(v_in) & _finite_rows(pT_in) & _finite_rows(vT_in)
    ok = ok & _finite_rows(aT_in)
    okv = ok[..., None]
    x = np.clip(np.where(okv, x_in, 0.0), -_POS_LIMIT_M, _POS_LIMIT_M)
    pT = np.clip(np.where(okv, pT_in, 0.0), -_POS_LIMIT_M, _POS_LIMIT_M)
    vT = np.clip(np.where(okv, vT_in, 0.0), -_VEL_LIMIT_M_S, _VEL_LIMIT_M_S)
    aT = np.clip(np.where(okv, aT_in, 0.0), -_VEL_LIMIT_M_S, _VEL_LIMIT_M_S)
    z = x - pT
    Pz = z @ P.T
    norm = np.linalg.norm(Pz, axis=-1, keepdims=True)
    fallback = np.zeros_like(Pz)
    fallback[..., 0] = 1.0
    n = np.where(norm > 1e-12, Pz / np.maximum(norm, 1e-12), fallback)
    w = speed_m_s * n
    guard_b_v: float | np.ndarray = c.b_v
    if target.bound_vel_m_s is not None:
        bound = np.broadcast_to(np.asarray(target.bound_vel_m_s, dtype=float), lead)
        guard_b_v = np.maximum(c.b_v, np.where(np.isfinite(bound), bound, 0.0))
    v = np.clip(np.where(okv, v_in, 0.0), -_VEL_LIMIT_M_S, _VEL_LIMIT_M_S)
    w, _ = closing_speed_guard(z, w, P, c.closing_rate_s, c.closing_margin_m, guard_b_v, w_meas=v - vT,
                               lag_s=c.closing_lag_s, lag_gain=c.closing_lag_gain)
    vcmd, _ = limit_norm(vT + w, c.max_speed_m_s)
    acc, _ = limit_norm(trim_feedforward(aT, z, P, np.ones(lead, dtype=bool)), c.max_accel_m_s2)
    vcmd = np.where(okv, vcmd, 0.0)
    acc = np.where(okv, acc, 0.0)
    clear = ok & (np.linalg.norm(z, axis=-1) >= reach_m(P, vT, aT, guard_b_v, horizon_s))
    return Setpoints(vel_m_s=vcmd, acc_m_s2=acc), ok, clear
