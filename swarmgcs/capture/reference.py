"""Setpoint generation from the capture law: the paper's double-integrator *reference model*.

Two modes (docs/capture.md), both pure and vectorised over agents (N, d):

- ``reference``: each agent carries a reference state (x_r, v_r), integrated at the control rate
  with a_r = u/m where u is the law evaluated on that state; the vehicle tracks v_r with a_r as
  feed-forward. The reference is re-anchored toward the measured state with ``anchor_gain``
  (1/s), so it cannot drift away from a vehicle that lags it.
- ``feedback``: the law is evaluated on the measured state; the command is
  v = v_measured + a·τ with a = u/m as feed-forward.

Speed and acceleration limits are applied by norm; the returned masks say where they were active.
"""

from __future__ import annotations

import numpy as np

__all__ = ["feedback_setpoint", "limit_norm", "reference_step"]


def limit_norm(v: np.ndarray, vmax: float) -> tuple[np.ndarray, np.ndarray]:
    """Scale rows of v down to norm ≤ vmax; returns (limited, active mask)."""
    n = np.linalg.norm(v, axis=-1)
    active = n > vmax
    scale = np.where(active, vmax / np.maximum(n, 1e-300), 1.0)
    return v * scale[..., None], active


def reference_step(
    x_r: np.ndarray,
    v_r: np.ndarray,
    u: np.ndarray,
    mass_kg: float,
    dt_s: float,
    x_meas: np.ndarray,
    v_meas: np.ndarray,
    anchor_gain: float,
    vmax: float,
    amax: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One step of the reference model. Returns (x_r, v_r, a_r, limit-active mask)."""
    a_r, a_lim = limit_norm(u / mass_kg, amax)
    v_new, v_lim = limit_norm(v_r + a_r * dt_s, vmax)
    x_new = x_r + v_new * dt_s
    k = min(anchor_gain * dt_s, 1.0)
    x_new = x_new + k * (x_meas - x_new)
    v_new = v_new + k * (v_meas - v_new)
    return x_new, v_new, a_r, a_lim | v_lim


def feedback_setpoint(
    v_meas: np.ndarray, u: np.ndarray, mass_kg: float, tau_s: float, vmax: float, amax: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Velocity command v_meas + a·τ and feed-forward a = u/m. Returns (v, a, limit-active mask)."""
    a, a_lim = limit_norm(u / mass_kg, amax)
    v, v_lim = limit_norm(v_meas + a * tau_s, vmax)
    return v, a, a_lim | v_lim
