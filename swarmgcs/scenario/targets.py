"""Target trajectories in the mission ENU frame: position, velocity, acceleration at time t.

Kinds (``swarmgcs.config.Target``): ``static``; ``line`` (constant velocity from pos_enu_m);
``circle`` (centre pos_enu_m, radius, angular rate); ``hypotrochoid`` (the paper's flower,
x = a1 cos(w1 t) + a2 cos(w2 t), y = a1 sin(w1 t) + a2 sin(w2 t), offset by pos_enu_m);
``waypoints`` (piecewise linear at speed_m_s, stopping at the last). Motion starts at
``start_time_s``; before it the target rests at its t = 0 position.

``ramp_s`` > 0 eases the start: the path is followed in warped time σ(τ) (τ = time since start),
σ = τ²/(2R) for τ < R and τ − R/2 after, so the speed grows linearly from 0 to the path's own over
R seconds instead of jumping (a sensing-based estimator, like a real one, cannot follow a velocity
step; with R = 10 s the paper's 2.83 m/s target accelerates at 0.28 m/s², inside b_a = 0.3).
Velocity and acceleration follow by the chain rule: v = f'(σ)σ', a = f''(σ)σ'² + f'(σ)σ''.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from swarmgcs.config import Target

__all__ = ["target_state"]


def target_state(spec: Target, t_s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pos_enu_m, vel_enu_m_s, acc_enu_m_s2), each (3,) for scalar t or (T, 3) for an array."""
    t = np.asarray(t_s, dtype=float)
    tau = np.maximum(t - spec.start_time_s, 0.0)
    ramp = spec.ramp_s
    if ramp > 0:
        in_ramp = tau < ramp
        sigma = np.where(in_ramp, tau * tau / (2.0 * ramp), tau - ramp / 2.0)
        dsig = np.where(in_ramp, tau / ramp, 1.0)
        ddsig = np.where(in_ramp & (t > spec.start_time_s), 1.0 / ramp, 0.0)
        pos, vel, acc = _path_state(spec, t, sigma)
        return pos, vel * dsig[..., None], acc * (dsig * dsig)[..., None] + vel * ddsig[..., None]
    return _path_state(spec, t, tau)


def _path_state(spec: Target, t: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The path at path-time ``tau`` (derivatives with respect to tau)."""
    moving = (t > spec.start_time_s).astype(float)
    shape = (*t.shape, 3)
    p0 = np.asarray(spec.pos_enu_m, dtype=float)
    pos = np.broadcast_to(p0, shape).copy()
    vel = np.zeros(shape)
    acc = np.zeros(shape)
    if spec.kind == "static":
        pass
    elif spec.kind == "line":
        v = np.asarray(spec.vel_enu_m_s, dtype=float)
        pos = pos + tau[..., None] * v
        vel = moving[..., None] * np.broadcast_to(v, shape)
    elif spec.kind == "circle":
        R, w = spec.radius_m, spec.omega_rad_s
        th = w * tau
        pos[..., 0] += R * np.cos(th)
        pos[..., 1] += R * np.sin(th)
        vel[..., 0] = -R * w * np.sin(th) * moving
        vel[..., 1] = R * w * np.cos(th) * moving
        acc[..., 0] = -R * w * w * np.cos(th) * moving
        acc[..., 1] = -R * w * w * np.sin(th) * moving
    elif spec.kind == "hypotrochoid":
        a1, w1, a2, w2 = spec.amp1_m, spec.omega1_rad_s, spec.amp2_m, spec.omega2_rad_s
        pos[..., 0] += a1 * np.cos(w1 * tau) + a2 * np.cos(w2 * tau)
        pos[..., 1] += a1 * np.sin(w1 * tau) + a2 * np.sin(w2 * tau)
        vel[..., 0] = (-a1 * w1 * np.sin(w1 * tau) - a2 * w2 * np.sin(w2 * tau)) * moving
        vel[..., 1] = (a1 * w1 * np.cos(w1 * tau) + a2 * w2 * np.cos(w2 * tau)) * moving
        acc[..., 0] = (-a1 * w1**2 * np.cos(w1 * tau) - a2 * w2**2 * np.cos(w2 * tau)) * moving
        acc[..., 1] = (-a1 * w1**2 * np.sin(w1 * tau) - a2 * w2**2 * np.sin(w2 * tau)) * moving
    elif spec.kind == "waypoints":
        wp = np.asarray(spec.waypoints_enu_m, dtype=float)
        seg = np.diff(wp, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg_len)])
        dist = np.minimum(tau * spec.speed_m_s, cum[-1])
        k = np.clip(np.searchsorted(cum, dist, side="right") - 1, 0, len(seg) - 1)
        frac = np.where(seg_len[k] > 0, (dist - cum[k]) / np.where(seg_len[k] > 0, seg_len[k], 1.0), 0.0)
        pos = wp[k] + frac[..., None] * seg[k]
        going = (dist < cum[-1]) & (t > spec.start_time_s)
        unit = seg[k] / np.where(seg_len[k] > 0, seg_len[k], 1.0)[..., None]
        vel = going[..., None] * unit * spec.speed_m_s
    else:  # pragma: no cover - config validation forbids it
        raise ValueError(f"unknown target kind {spec.kind!r}")
    return pos, vel, acc
