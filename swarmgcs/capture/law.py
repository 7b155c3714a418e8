"""The capture law of the paper, eq. 4-5, vectorised over agents (and any leading batch axes).

    u_i = -α P z_i + β h_i + P z_i / (s_i - 1) - γ (v_i - v̂_T) + m â_T
    h_i = Σ_{j∈N_i} g(‖z_i - z_j‖) (z_i - z_j),      s_i = z_iᵀ P z_i

Shapes: positions and velocities are ``(..., N, d)`` with d = 2 or 3; the target and its
estimates broadcast against them (``(d,)``, ``(..., 1, d)`` or ``(..., N, d)``). The output is
the control *force* per agent in newtons, ``(..., N, d)``; the double-integrator acceleration is
``u / mass_kg``.

Behaviour at and inside the distancing boundary (s ≤ 1 + barrier_eps): the barrier
coefficient 1/(s - 1) is capped at 1/barrier_eps, so the barrier becomes a bounded push along
the ellipsoid's outward normal P z that dominates the attraction (1/eps ≫ α); the law never
divides by zero. At z = 0 exactly (agent at the target's centre, where P z = 0 has no direction)
the push is taken along +x of the mission frame. Inputs are clipped to |x| ≤ 1e6 m and
|v| ≤ 1e4 m/s (far outside any flight) so every intermediate stays finite in float64: for
finite inputs the output is always finite. Callers that need to know about violations check
``ellipsoidal_distance`` themselves (the monitors do).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from swarmgcs.capture.repulsion import RepulsionKind, repulsion_force

if TYPE_CHECKING:
    from swarmgcs.config import Capture

__all__ = [
    "CaptureParams",
    "barrier_term",
    "capture_control",
    "closing_speed_guard",
    "ellipsoidal_distance",
    "interaction_from_offsets",
    "interaction_term",
]

_POS_LIMIT_M = 1e6
_VEL_LIMIT_M_S = 1e4
_DENSE_MAX_AGENTS = 64  # above this, neighbours within r_v come from a k-d tree (O(N log N))


def _interaction_sparse(pos: np.ndarray, kind: RepulsionKind, sigma: float, r_v_m: float) -> np.ndarray:
    from scipy.spatial import cKDTree

    pairs = cKDTree(pos).query_pairs(r_v_m, output_type="ndarray")
    h = np.zeros_like(pos)
    if len(pairs) == 0:
        return h
    i, j = pairs[:, 0], pairs[:, 1]
    f = repulsion_force(pos[i] - pos[j], kind, sigma, r_v_m)
    np.add.at(h, i, f)
    np.subtract.at(h, j, f)
    return h


@dataclass(frozen=True)
class CaptureParams:
    """Parameters of eq. 4-5 (see swarmgcs.config.Capture for their meaning and defaults)."""

    P: np.ndarray
    alpha: float = 11.57
    beta: float = 1.0
    gamma: float = 10.0
    c: float = 1.5
    mass_kg: float = 1.0
    gain: float = 1.0
    barrier_eps: float = 1e-3
    repulsion_kind: RepulsionKind = "quadratic"
    sigma: float = 1.0
    r_v_m: float = 1.0

    @property
    def dim(self) -> int:
        return int(self.P.shape[0])

    @classmethod
    def from_config(cls, cap: Capture) -> CaptureParams:
        return cls(
            P=cap.P_array,
            alpha=cap.alpha,
            beta=cap.beta,
            gamma=cap.gamma,
            c=cap.c,
            mass_kg=cap.mass_kg,
            gain=cap.gain,
            barrier_eps=cap.barrier_eps,
            repulsion_kind=cap.repulsion.kind,
            sigma=cap.repulsion.sigma,
            r_v_m=cap.repulsion.r_v_m,
        )


def ellipsoidal_distance(z: np.ndarray, P: np.ndarray) -> np.ndarray:
    """s = zᵀ P z over the last axis of z (..., d) -> (...)."""
    return np.einsum("...i,ij,...j->...", z, P, z)


def barrier_term(z: np.ndarray, P: np.ndarray, eps: float) -> np.ndarray:
    """P z / (s - 1) with the coefficient capped at 1/eps (see the module docstring)."""
    Pz = z @ P.T
    s = np.einsum("...i,...i->...", z, Pz)
    coef = 1.0 / np.maximum(s - 1.0, eps)
    norm = np.linalg.norm(Pz, axis=-1)
    degenerate = norm < 1e-12
    if np.any(degenerate):
        fallback = np.zeros_like(Pz)
        fallback[..., 0] = 1.0
        Pz = np.where(degenerate[..., None], fallback, Pz)
    return coef[..., None] * Pz


def interaction_term(
    pos: np.ndarray,
    kind: RepulsionKind,
    sigma: float,
    r_v_m: float,
    neighbor_mask: np.ndarray | None = None,
) -> np.ndarray:
    """h_i of eq. 5 from all agents' positions (..., N, d).

    z_i - z_j = x_i - x_j, so the target drops out. ``neighbor_mask`` (..., N, N) restricts
    N_i (True where j is a neighbour of i); the diagonal is always excluded.
    """
    n = pos.shape[-2]
    if neighbor_mask is None and pos.ndim == 2 and n > _DENSE_MAX_AGENTS:
        return _interaction_sparse(pos, kind, sigma, r_v_m)
    diff = pos[..., :, None, :] - pos[..., None, :, :]  # (..., N, N, d): x_i - x_j
    f = repulsion_force(diff, kind, sigma, r_v_m)
    mask = ~np.eye(n, dtype=bool)
    if neighbor_mask is not None:
        mask = mask & neighbor_mask
    return np.einsum("...ijd,...ij->...id", f, mask.astype(f.dtype))


def interaction_from_offsets(
    offsets: np.ndarray, valid: np.ndarray, kind: RepulsionKind, sigma: float, r_v_m: float
) -> np.ndarray:
    """h_i from sensed neighbours: ``offsets`` (..., K, d) are z_i - z_j = x_i - x_j
    (minus the sensed relative position of neighbour j), ``valid`` (..., K) marks real entries."""
    f = repulsion_force(offsets, kind, sigma, r_v_m)
    return np.einsum("...kd,...k->...d", f, valid.astype(f.dtype))


def capture_control(
    pos_enu_m: np.ndarray,
    vel_enu_m_s: np.ndarray,
    target_pos_enu_m: np.ndarray,
    vhat_T: np.ndarray,
    ahat_T: np.ndarray,
    params: CaptureParams,
    neighbor_mask: np.ndarray | None = None,
    h: np.ndarray | None = None,
) -> np.ndarray:
    """Eq. 4: the control force u_i (N) per agent, shape (..., N, d).

    ``h`` overrides the interaction term (e.g. from sensed neighbours); otherwise it is computed
    from ``pos_enu_m`` with ``neighbor_mask``.
    """
    x = np.clip(np.asarray(pos_enu_m, dtype=float), -_POS_LIMIT_M, _POS_LIMIT_M)
    v = np.clip(np.asarray(vel_enu_m_s, dtype=float), -_VEL_LIMIT_M_S, _VEL_LIMIT_M_S)
    xT = np.clip(np.asarray(target_pos_enu_m, dtype=float), -_POS_LIMIT_M, _POS_LIMIT_M)
    vT = np.clip(np.asarray(vhat_T, dtype=float), -_VEL_LIMIT_M_S, _VEL_LIMIT_M_S)
    aT = np.clip(np.asarray(ahat_T, dtype=float), -_VEL_LIMIT_M_S, _VEL_LIMIT_M_S)
    P = params.P
    z = x - xT
    if h is None:
        h = interaction_term(x, params.repulsion_kind, params.sigma, params.r_v_m, neighbor_mask)
    u = (
        -params.alpha * (z @ P.T)
        + params.beta * h
        + barrier_term(z, P, params.barrier_eps)
        - params.gamma * (v - vT)
        + params.mass_kg * aT
    )
    return params.gain * u


def closing_speed_guard(
    z: np.ndarray, w: np.ndarray, P: np.ndarray, rate_s: float, margin_m: float = 0.0,
    b_v: float | np.ndarray = 0.0, w_meas: np.ndarray | None = None, lag_s: float = 0.0,
    lag_gain: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Limit how fast an agent may close on the distancing ellipsoid (a velocity-level barrier).

    The barrier term of eq. 4 is the gradient of ½·ln(s - 1): it can only absorb a kinetic energy
    E by letting s - 1 shrink like exp(-2E), so a heavy agent arriving at speed (the attraction
    drives the relative speed toward α‖Pz‖/γ) dips through s = 1 in any finite-precision
    implementation. This guard keeps the closing speed along the outward normal n = Pz/‖Pz‖ below
    ``rate_s`` times the distance to the surface, d ≈ (s - 1)/(2‖Pz‖), so the surface is
    approached at most exponentially and never crossed; inside it (after a disturbance) the limit
    becomes an outward push proportional to the depth. It leaves every other velocity alone and
    is inactive in steady state on the ring (w ≈ 0). ``rate_s <= 0`` disables it. ``margin_m`` moves
    the guarded surface out by that distance, for vehicles that lag their commands (keep it inside
    the balance ellipsoid, which lies about a·(√(1 + 1/α) - 1) outside a semi-axis a). ``w`` is
    relative to the *estimated* target velocity; with ``b_v`` (the bound on its error) the limit is
    tightened by b_v so that it holds for the true target velocity too.

    The damped barrier (``w_meas``, the agent's *measured* velocity relative to the estimated
    target velocity, with ``lag_s`` = τ > 0, the time constant with which the vehicle follows its
    velocity setpoint, and ``lag_gain`` = K): a vehicle that lags its command keeps closing at
    its measured speed for about τ after the command turned, and one that follows its command
    with a steady shortfall (drag against a slow velocity integrator) does not do what the
    command says at all, so a limit met by the command alone lets it through the surface (with
    a pure lag the loop τ·d'' + d' + rate·d = 0 rings once rate·τ > 1/4). Two terms act on the
    measured normal speed w_m: the floor is also taken at the distance predicted τ/(1 + K)
    ahead, F = -rate·(d + τ/(1 + K)·w_m) + b_v, and where w_m is below F the command is raised
    by K times the shortfall, F + K·(F - w_m). For a first-order lag with a steady shortfall β,
    τ·w' = w_cmd - w - β, the loop becomes (τ/(1 + K)·λ + 1)(λ + rate) = 0: real roots -rate and
    -(1 + K)/τ whatever rate·τ, no ringing, and the shortfall leaves the agent at most
    β/((1 + K)·rate) inside the guarded surface (so ``margin_m`` covers β ≤ (1 + K)·rate·margin).
    ``lag_s = 0`` (or no ``w_meas``) gives the command-only guard.

    z: (..., d) position relative to the target; w, w_meas: (..., d) velocities relative to the
    (estimated) target velocity; ``b_v`` a scalar or one bound per agent (...). Returns (limited w,
    active mask (...)).
    """
    if rate_s <= 0.0:
        return w, np.zeros(w.shape[:-1], dtype=bool)
    Pz = z @ P.T
    norm = np.linalg.norm(Pz, axis=-1)
    safe = np.maximum(norm, 1e-12)
    n = Pz / safe[..., None]
    s = np.einsum("...i,...i->...", z, Pz)
    dist = (s - 1.0) / (2.0 * safe) - margin_m  # signed: negative inside the guarded surface
    w_n = np.einsum("...i,...i->...", w, n)
    floor = -rate_s * dist + b_v
    if w_meas is not None and lag_s > 0.0:
        wm_n = np.einsum("...i,...i->...", w_meas, n)
        k = max(lag_gain, 0.0)
        floor = np.maximum(floor, -rate_s * (dist + lag_s / (1.0 + k) * wm_n) + b_v)
        floor = floor + k * np.maximum(floor - wm_n, 0.0)
    active = (w_n < floor) & (norm > 1e-12)
    corr = np.where(active, floor - w_n, 0.0)
    return w + corr[..., None] * n, active
