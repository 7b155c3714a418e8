"""Around the target estimator (``swarmgcs.estimation``): the history of a vehicle's own state
that places each relative measurement at its own timestamp (:class:`OwnStateBuffer`), and the
audit of estimate errors against a simulator's ground truth (:class:`ErrorAudit`)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from swarmgcs.estimation import BoundCheck, EstimatorEvent, TargetEstimate, vec3

__all__ = ["ErrorAudit", "OwnStateBuffer"]


class OwnStateBuffer:
    """Recent own (pos, vel) samples, to place a measurement at its own timestamp.

    ``at(t)`` interpolates linearly between the two samples around ``t``, or extrapolates the
    nearest one with its velocity up to ``max_extrapolation_s``; otherwise None. ``at_xyz`` is
    the same as three floats (no numpy: one lookup per target sample on the sensing path).
    """

    def __init__(self, maxlen: int = 32, max_extrapolation_s: float = 0.5) -> None:
        self._buf: deque[tuple[float, tuple[float, float, float], tuple[float, float, float]]] = deque(maxlen=maxlen)
        self.max_extrapolation_s = max_extrapolation_s

    def push(self, t_s: float, pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray) -> bool:
        p, v = vec3(pos_enu_m), vec3(vel_enu_m_s)
        if p is None or v is None or not math.isfinite(t_s):
            return False
        if self._buf and t_s <= self._buf[-1][0]:
            if t_s == self._buf[-1][0]:
                self._buf[-1] = (t_s, p, v)
                return True
            return False
        self._buf.append((t_s, p, v))
        return True

    def at(self, t_s: float) -> np.ndarray | None:
        xyz = self.at_xyz(t_s)
        return None if xyz is None else np.array(xyz)

    def at_xyz(self, t_s: float) -> tuple[float, float, float] | None:
        if not self._buf:
            return None
        buf = self._buf
        end = buf[-1] if t_s >= buf[-1][0] else buf[0] if t_s <= buf[0][0] else None
        if end is not None:
            t0, p0, v0 = end
            dt = t_s - t0
            if abs(dt) > self.max_extrapolation_s:
                return None
            return p0[0] + v0[0] * dt, p0[1] + v0[1] * dt, p0[2] + v0[2] * dt
        for k in range(len(buf) - 1, 0, -1):
            ta, pa, _ = buf[k - 1]
            tb, pb, _ = buf[k]
            if ta <= t_s <= tb:
                w = (t_s - ta) / (tb - ta)
                return pa[0] + w * (pb[0] - pa[0]), pa[1] + w * (pb[1] - pa[1]), pa[2] + w * (pb[2] - pa[2])
        return None  # pragma: no cover - the bracketing loop always finds an interval


@dataclass
class ErrorAudit:
    """Estimate errors against ground truth (when a simulator provides it), per vehicle.

    Counts samples where ‖v_T − v̂_T‖ > b_v or ‖a_T − â_T‖ > b_a, once the estimate has left
    CONVERGING and is in use; the start of an excess episode is an ``estimate_error_exceeded``
    event (an episode ends after ``clear_s`` within both bounds). Also counts where the truth
    error exceeds the filter's *own* bound (its consistency). Keeps at most ``max_kept`` errors
    for the percentiles.
    """

    b_v_m_s: float
    b_a_m_s2: float
    dim: int = 3
    clear_s: float = 2.0
    max_kept: int = 200_000
    episodes: int = 0
    samples: int = 0
    over_b_v: int = 0
    over_b_a: int = 0
    over_own_bound: int = 0
    max_vel_err_m_s: float = 0.0
    max_acc_err_m_s2: float = 0.0
    _exceeding: bool = False
    _within_since: float = -math.inf
    _vel_errs: list[float] = field(default_factory=list)
    _acc_errs: list[float] = field(default_factory=list)

    def observe(self, est: TargetEstimate, vel_true: np.ndarray, acc_true: np.ndarray) -> EstimatorEvent | None:
        if est.bound is BoundCheck.CONVERGING or not est.usable:
            return None
        d = self.dim
        ev = float(np.linalg.norm(np.asarray(vel_true, dtype=float)[:d] - est.vel_enu_m_s[:d]))
        ea = float(np.linalg.norm(np.asarray(acc_true, dtype=float)[:d] - est.acc_enu_m_s2[:d]))
        self.samples += 1
        if len(self._vel_errs) < self.max_kept:
            self._vel_errs.append(ev)
            self._acc_errs.append(ea)
        self.max_vel_err_m_s = max(self.max_vel_err_m_s, ev)
        self.max_acc_err_m_s2 = max(self.max_acc_err_m_s2, ea)
        over = False
        if ev > self.b_v_m_s:
            self.over_b_v += 1
            over = True
        if ea > self.b_a_m_s2:
            self.over_b_a += 1
            over = True
        if ev > est.bound_vel_m_s or ea > est.bound_acc_m_s2:
            self.over_own_bound += 1
        event = None
        if over:
            if not self._exceeding:
                self.episodes += 1
                event = EstimatorEvent(est.t_s, "estimate_error_exceeded", {
                    "vel_err_m_s": round(ev, 4), "b_v": self.b_v_m_s, "acc_err_m_s2": round(ea, 4),
                    "b_a": self.b_a_m_s2})
            self._exceeding = True
            self._within_since = math.inf
        else:
            self._within_since = min(self._within_since, est.t_s)
            if self._exceeding and est.t_s - self._within_since >= self.clear_s:
                self._exceeding = False
        return event

    def summary(self) -> dict[str, float | int]:
        def p99(xs: list[float]) -> float:
            return float(np.percentile(xs, 99)) if xs else 0.0

        return {
            "samples": self.samples,
            "episodes": self.episodes,
            "over_b_v": self.over_b_v,
            "over_b_a": self.over_b_a,
            "over_own_bound": self.over_own_bound,
            "max_vel_err_m_s": round(self.max_vel_err_m_s, 4),
            "max_acc_err_m_s2": round(self.max_acc_err_m_s2, 4),
            "p99_vel_err_m_s": round(p99(self._vel_errs), 4),
            "p99_acc_err_m_s2": round(p99(self._acc_errs), 4),
        }
