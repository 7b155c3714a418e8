"""Bounded target-estimate errors (the paper's assumption ‖v_T − v̂_T‖ ≤ b_v, ‖a_T − â_T‖ ≤ b_a).

Modes: ``none``; ``random`` (an Ornstein-Uhlenbeck process per agent with time constant tau,
projected onto the ball of radius b, so the bound always holds and is often approached);
``adversarial_in`` / ``adversarial_out`` (the worst case at the bounds, chosen every step along
each agent's ellipsoid normal Pz so that the resulting force γ·e_v + m·e_a pushes it toward the
target, against distancing, or away from it, against containment).
"""

from __future__ import annotations

import numpy as np

__all__ = ["ERROR_MODES", "BoundedErrors", "advance_errors", "initial_errors", "project_ball"]

ERROR_MODES = ("none", "random", "adversarial_in", "adversarial_out")


def project_ball(e: np.ndarray, radius: float) -> np.ndarray:
    """Scale each vector (last axis) down to norm ≤ radius."""
    n = np.linalg.norm(e, axis=-1, keepdims=True)
    scale = np.where(n > radius, radius / np.maximum(n, 1e-300), 1.0)
    return e * scale


def _along_normal(z: np.ndarray, P: np.ndarray, b: float, inward: bool) -> np.ndarray:
    normal = z @ P.T
    n = np.linalg.norm(normal, axis=-1, keepdims=True)
    unit = np.where(n > 1e-12, normal / np.maximum(n, 1e-12), 0.0)
    return (-b if inward else b) * unit


def initial_errors(
    shape: tuple[int, ...], b_v: float, b_a: float, mode: str, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The error process's state at t = 0: (e_v, e_a), each of ``shape`` = (..., N, d)."""
    if mode not in ERROR_MODES:
        raise ValueError(f"unknown error mode {mode!r}")
    if mode == "random":
        return (project_ball(rng.normal(size=shape) * b_v, b_v), project_ball(rng.normal(size=shape) * b_a, b_a))
    return np.zeros(shape), np.zeros(shape)


def advance_errors(
    e_v: np.ndarray, e_a: np.ndarray, mode: str, b_v: float, b_a: float, tau_s: float, dt_s: float,
    z: np.ndarray, P: np.ndarray, rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """One step of the error process (the generator ``rng`` advances); returns the new (e_v, e_a).

    z: the agents' positions relative to the target (used by the adversarial modes)."""
    if mode == "random":
        a = np.exp(-dt_s / tau_s)
        b = np.sqrt(1.0 - a * a)
        return (
            project_ball(a * e_v + b * b_v * rng.normal(size=e_v.shape), b_v),
            project_ball(a * e_a + b * b_a * rng.normal(size=e_a.shape), b_a),
        )
    if mode in ("adversarial_in", "adversarial_out"):
        inward = mode == "adversarial_in"
        return _along_normal(z, P, b_v, inward), _along_normal(z, P, b_a, inward)
    return e_v, e_a


class BoundedErrors:
    """Velocity and acceleration estimate errors for agents of shape ``shape`` = (..., N, d)
    (a stateful wrapper of :func:`initial_errors` / :func:`advance_errors`)."""

    def __init__(
        self, shape: tuple[int, ...], b_v: float, b_a: float, mode: str, tau_s: float, rng: np.random.Generator
    ) -> None:
        self.mode = mode
        self.b_v, self.b_a, self.tau_s = b_v, b_a, tau_s
        self.rng = rng
        self.e_v, self.e_a = initial_errors(shape, b_v, b_a, mode, rng)

    def step(self, dt_s: float, z: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance by dt_s (z: current positions relative to the target) and return (e_v, e_a)."""
        self.e_v, self.e_a = advance_errors(
            self.e_v, self.e_a, self.mode, self.b_v, self.b_a, self.tau_s, dt_s, z, P, self.rng
        )
        return self.e_v, self.e_a
