"""Target estimation from relative sensing: a constant-acceleration Kalman filter per vehicle.

Pure (no I/O, no clocks): every call takes the time explicitly, in the sensor's timebase (sim
seconds with sitl_stub). One :class:`TargetEstimator` runs per vehicle, on that vehicle's own
measurements only (decentralised).

**Measurement.** The sensed relative position r (target − own, world-aligned) plus the vehicle's
own position x_i at the measurement time gives the target's world position y = x_i + r. Its noise
is the sensor's spherical error turned into ENU, R = σ_r² uuᵀ + (‖r‖ σ_b)² (I − uuᵀ) (u the line of
sight), plus σ_own² I for the own-position error. A constant bias of x_i (GNSS) shifts x̂_T by the
same amount and cancels in z_i = x_i − x̂_T; it does not affect v̂_T, â_T.

**Model — why constant acceleration.** Eq. 4 needs v̂_T and â_T, so the state must carry an
acceleration: x = [p, v, a] ∈ R⁹ with a driven by white jerk of spectral density q (the
discretised Wiener-process-acceleration model; Bar-Shalom, Li & Kirubarajan, *Estimation with
Applications to Tracking and Navigation*, §6.2.3). The paper's targets are smooth and slow: jerk
≤ Rω³ = 0.01 m/s³ on the §IV-C circle and ≤ 0.007 m/s³ on the flower, 0 on the MRS line, so a small
q keeps the model bias far below b_a while still filtering the 0.3-0.45 m range noise at 6-9 m.
A constant-velocity model would have no â_T; a Singer model adds a manoeuvre time constant the
scenarios give no basis for; an α-β-γ filter is this filter's steady state without the covariance
that the online bound needs. Default q = 2e-4 m²/s⁵: at 10 Hz and σ = 0.45 m the steady state is
σ_v ≈ 0.077 m/s, σ_a ≈ 0.029 m/s² per axis (99 % bounds ≈ 0.23 m/s, 0.09 m/s² in 2-D; 0.26, 0.10
in 3-D). Measured on the §IV-C circle, q = 1e-4 lags the deterministic jerk enough that truth
errors leave the filter's own 99 % bound ~1-5 % of the time; q = 2e-4 does not. Rule of thumb for
other targets: q ≳ 2 s · j_max² (j_max the largest jerk, m/s³).

**Error bound (online).** The reported bound on ‖v_T − v̂_T‖ is
κ · sqrt(χ²_d⁻¹(confidence)) · sqrt(λ_max(P_vv)) over the law's d axes (likewise for a), where
κ = sqrt(max(1, NIS̄ / 3)) inflates the covariance when the normalised innovations say the filter
is over-confident (NIS̄ is an exponential average of the normalised innovation squared, whose
mean is 3 for a consistent filter). It is checked against the mission's b_v, b_a:
``CONVERGING`` for ``settle_s`` after (re)initialisation (until first within), then ``WITHIN`` or
``EXCEEDED`` (with 5 % hysteresis); each change of the latter two is an event.

**Track status.** ``TRACKING`` while the newest valid detection is at most ``stale_s`` old,
``COASTING`` (prediction only) up to ``coast_s``, then ``LOST``: the caller holds. Bound events are
not raised while LOST (the estimate is not in use).

**Rejected samples** (counted per :class:`Reject`, with the reason): malformed (non-finite or
absurd values, σ ≤ 0), from the future (> ``future_s`` ahead of now), stale (> ``stale_s`` old),
out of order (not newer than the last accepted sample), no own position at the sample's time,
outlier (innovation outside the χ² gate; after ``max_gated`` in a row the filter re-initialises).

**Size.** About 620 lines: the filter and :func:`update_many`, its vectorised twin for the
sensing hub's batches, which repeats the filter's private steps in numpy and is kept beside them
so that the two cannot drift apart (tests/test_estimation.py compares them branch by branch).
The own-state history and the error audit are in ``swarmgcs.estimate_support``, the χ² figures
in ``swarmgcs.chi2``.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from swarmgcs import schema
from swarmgcs.chi2 import chi2_ppf

if TYPE_CHECKING:
    from swarmgcs.config import Mission


__all__ = [
    "BoundCheck",
    "EstimatorEvent",
    "EstimatorParams",
    "Reject",
    "TargetEstimate",
    "TargetEstimator",
    "Track",
    "UpdateResult",
    "ca_matrices",
    "update_many",
    "vec3",
]

_MAX_ABS_M = 1.0e4  # m: a relative position or own position beyond this is malformed
_NIS_EMA = 0.05  # weight of one innovation in the NIS average


class Track(enum.Enum):
    NO_DATA = "no_data"
    TRACKING = "tracking"
    COASTING = "coasting"
    LOST = "lost"


class BoundCheck(enum.Enum):
    CONVERGING = "converging"
    WITHIN = "within"
    EXCEEDED = "exceeded"


class Reject(enum.Enum):
    MALFORMED = "malformed"
    FUTURE = "future"
    STALE = "stale"
    OUT_OF_ORDER = "out_of_order"
    NO_OWN_STATE = "no_own_state"
    OUTLIER = "outlier"


@dataclass(frozen=True, slots=True)
class EstimatorParams:
    """Filter and check parameters (times in sensor seconds)."""

    b_v_m_s: float  # mission bound on ‖v_T − v̂_T‖ (capture.b_v)
    b_a_m_s2: float  # mission bound on ‖a_T − â_T‖ (capture.b_a)
    dim: int = 3  # axes the capture law uses (bounds are checked on these)
    coast_s: float = 1.5  # s, predict-only time before LOST (sensing.coast_s)
    stale_s: float = 0.5  # s, max sample age (sensing.stale_s); also the TRACKING window
    future_s: float = 0.25  # s, tolerated lead of a sample's stamp over "now" (clock jitter)
    jerk_psd: float = 2.0e-4  # q, m²/s⁵, white-jerk spectral density per axis
    own_pos_sigma_m: float = 0.05  # m, 1-σ of the own position (short-term, telemetry)
    init_vel_sigma_m_s: float = 3.0  # m/s, prior σ of v at initialisation
    init_acc_sigma_m_s2: float = 1.0  # m/s², prior σ of a at initialisation
    bound_confidence: float = 0.99  # probability mass of the reported bound
    settle_s: float = 10.0  # s after (re)initialisation during which an excess is not yet reported
    gate_prob: float = 0.9999  # χ²₃ innovation gate
    max_gated: int = 5  # consecutive gated samples that force a re-initialisation
    hysteresis: float = 0.95  # EXCEEDED -> WITHIN only below this fraction of the bound

    def __post_init__(self) -> None:
        if self.dim not in (2, 3):
            raise ValueError("dim must be 2 or 3")
        for name in ("coast_s", "stale_s", "jerk_psd", "own_pos_sigma_m", "init_vel_sigma_m_s",
                     "init_acc_sigma_m_s2"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if not (0.0 < self.bound_confidence < 1.0 and 0.0 < self.gate_prob < 1.0):
            raise ValueError("bound_confidence and gate_prob must be in (0, 1)")
        if self.b_v_m_s < 0 or self.b_a_m_s2 < 0 or self.future_s < 0 or self.settle_s < 0:
            raise ValueError("b_v, b_a, future_s, settle_s must be >= 0")

    @classmethod
    def from_mission(cls, mission: Mission, **overrides: Any) -> EstimatorParams:
        """From ``[capture]`` (b_v, b_a, dim), ``[sensing]`` (coast_s, stale_s, future_s) and
        ``[estimation]`` (jerk_psd, own_pos_sigma_m, bound_confidence, settle_s, gate_prob) —
        fields a mission file does not have keep the defaults above."""
        cap, sen, est = mission.capture, mission.sensing, mission.estimation
        kw: dict[str, Any] = {"b_v_m_s": cap.b_v, "b_a_m_s2": cap.b_a, "dim": cap.dim,
                              "coast_s": sen.coast_s, "stale_s": sen.stale_s}
        for table, names in ((sen, ("future_s",)),
                             (est, ("jerk_psd", "own_pos_sigma_m", "bound_confidence", "settle_s", "gate_prob",
                                    "init_vel_sigma_m_s", "init_acc_sigma_m_s2"))):
            for name in names:
                if hasattr(table, name):
                    kw[name] = getattr(table, name)
        kw.update(overrides)
        return cls(**kw)


@dataclass(frozen=True, slots=True)
class TargetEstimate:
    """The target's estimated state at ``t_s`` (ENU, 3 axes) with its online error bounds."""

    t_s: float
    pos_enu_m: np.ndarray
    vel_enu_m_s: np.ndarray
    acc_enu_m_s2: np.ndarray
    cov: np.ndarray  # (9, 9) over [p, v, a]
    bound_pos_m: float
    bound_vel_m_s: float
    bound_acc_m_s2: float
    track: Track
    bound: BoundCheck
    age_s: float  # since the newest valid detection
    nis: float  # average normalised innovation squared (≈ 3 when consistent)

    @property
    def usable(self) -> bool:
        """True while the caller may use the estimate (TRACKING or COASTING)."""
        return self.track in (Track.TRACKING, Track.COASTING)


@dataclass(frozen=True, slots=True)
class EstimatorEvent:
    t_s: float
    kind: str  # target_lost | target_regained | estimate_bound_exceeded | estimate_bound_within | estimator_reset
    detail: dict[str, float | str]


@dataclass(frozen=True, slots=True)
class UpdateResult:
    accepted: bool
    reason: Reject | None = None
    detail: str = ""


_ACCEPTED = UpdateResult(True)


@dataclass(frozen=True, slots=True)
class _Measurement:
    """A target sample that passed :meth:`TargetEstimator.update`'s checks."""

    t_s: float
    rel: tuple[float, float, float]  # sensed target − own, ENU
    own: tuple[float, float, float]  # own position at t_s, ENU
    sig_r: float
    sig_b: float


def ca_matrices(dt_s: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, Q) of the 3-axis constant-acceleration model over ``dt_s``, state [p, v, a] ∈ R⁹.

    F = F₁ ⊗ I₃ and Q = q Q₁(|dt|) ⊗ I₃ with F₁, Q₁ the one-axis white-jerk model. Both come from
    one product with a constant basis (np.kron is a slow Python routine); read-only arrays.
    """
    T = float(dt_s)
    a = abs(T)
    a2 = a * a
    a3 = a2 * a
    f1 = (1.0, T, 0.5 * T * T, 0.0, 1.0, T, 0.0, 0.0, 1.0)
    q1 = (q * a3 * a2 / 20.0, q * a2 * a2 / 8.0, q * a3 / 6.0,
          q * a2 * a2 / 8.0, q * a3 / 3.0, q * a2 / 2.0,
          q * a3 / 6.0, q * a2 / 2.0, q * a)
    both = np.array((f1, q1)) @ _KRON_BASIS  # (2, 81)
    return both[0].reshape(9, 9), both[1].reshape(9, 9)


# row k of the basis is vec(E_k ⊗ I₃) for the k-th 3x3 unit matrix E_k, so vec(M ⊗ I₃) = vec(M) @ basis
_KRON_BASIS = np.stack([np.kron(np.eye(9)[k].reshape(3, 3), np.eye(3)).ravel() for k in range(9)])
_KRON_BASIS.flags.writeable = False


def vec3(v: Any) -> tuple[float, float, float] | None:
    """Three finite, not absurd floats from a tuple/array, else None (cheap: no numpy calls)."""
    try:
        if len(v) != 3:
            return None
        a, b, c = float(v[0]), float(v[1]), float(v[2])
    except (TypeError, ValueError, IndexError):
        return None
    if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
        return None
    if max(abs(a), abs(b), abs(c)) > _MAX_ABS_M:
        return None
    return a, b, c


def _inv3_sym(S: np.ndarray) -> np.ndarray | None:
    """Inverse of a symmetric 3x3 matrix by its adjugate (None if singular)."""
    (a, b, c), (_, d, e), (_, _, f) = S.tolist()
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    det = a * A + b * B + c * C
    if not (math.isfinite(det) and det > 1e-300):
        return None
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    k = 1.0 / det
    return np.array([[A * k, B * k, C * k], [B * k, D * k, E * k], [C * k, E * k, F * k]])


def _lam_max(P: np.ndarray, d: int) -> tuple[float, float, float]:
    """Largest eigenvalue of the p, v, a diagonal blocks of a 9x9 covariance, over d axes."""
    if d == 2:
        L = P.tolist()
        out = []
        for o in (0, 3, 6):
            a, b, c = L[o][o], L[o][o + 1], L[o + 1][o + 1]
            h = 0.5 * (a - c)
            out.append(max(0.5 * (a + c) + math.sqrt(h * h + b * b), 0.0))
        return out[0], out[1], out[2]
    blocks = np.stack([P[0:3, 0:3], P[3:6, 3:6], P[6:9, 6:9]])
    lam = np.maximum(np.linalg.eigvalsh(blocks)[:, -1], 0.0).tolist()
    return lam[0], lam[1], lam[2]


class TargetEstimator:
    """Constant-acceleration Kalman filter on the target's world position (see module doc).

    ``update(sample, own_pos, now_s)`` ingests one :class:`schema.SensedTarget`;
    ``estimate(t_s)`` predicts to ``t_s`` and advances the status machine (call it with
    non-decreasing times, e.g. at the control rate); ``pop_events()`` returns status changes.
    """

    def __init__(self, params: EstimatorParams) -> None:
        self.p = params
        self._x = np.zeros(9)
        self._P = np.eye(9)
        self._t_state = -math.inf  # time of _x, _P
        self._t_init = -math.inf
        self._t_last_sample = -math.inf  # newest accepted sample (valid or not)
        self._t_last_valid = -math.inf  # newest accepted valid detection
        self._initialised = False
        self._nis = 3.0
        self._gated_in_row = 0
        self._track = Track.NO_DATA
        self._bound = BoundCheck.CONVERGING
        self._ever_within = False
        self._events: list[EstimatorEvent] = []
        self._k_conf = math.sqrt(chi2_ppf(params.bound_confidence, params.dim))
        self._gate = chi2_ppf(params.gate_prob, 3)
        self.rejects: dict[Reject, int] = dict.fromkeys(Reject, 0)
        self.accepted = 0  # samples that passed the checks (valid or not)
        self.updates = 0  # Kalman updates
        self.no_detection = 0  # accepted samples with valid = False
        self.resets = 0

    # ------------------------------------------------------------------------------ ingest
    def update(self, sample: schema.SensedTarget, own_pos_enu_m: np.ndarray | tuple[float, float, float] | None,
               now_s: float) -> UpdateResult:
        """Check and apply one sample; ``own_pos_enu_m`` is the vehicle's position at ``sample.t_s``."""
        pre = self._check(sample, own_pos_enu_m, now_s)
        if isinstance(pre, UpdateResult):
            return pre
        return self._apply(pre)

    def _check(self, sample: schema.SensedTarget, own_pos_enu_m: np.ndarray | tuple[float, float, float] | None,
               now_s: float) -> UpdateResult | _Measurement:
        """The checks of :meth:`update`: the result when they end it (a rejection, or a sample with
        ``valid = False``, accepted with no Kalman step), else the measurement to apply."""
        t = sample.t_s
        sig_r, sig_b = sample.range_sigma_m, sample.bearing_sigma_rad
        rel = vec3(sample.rel_pos_enu_m)
        if not math.isfinite(t) or rel is None or not (math.isfinite(sig_r) and sig_r > 0) or not (
            math.isfinite(sig_b) and sig_b >= 0
        ):
            return self._reject(Reject.MALFORMED, "non-finite or out-of-range field")
        if t > now_s + self.p.future_s:
            return self._reject(Reject.FUTURE, f"t={t:.3f} is {t - now_s:.3f} s ahead of now")
        if now_s - t > self.p.stale_s:
            return self._reject(Reject.STALE, f"t={t:.3f} is {now_s - t:.3f} s old")
        if t <= self._t_last_sample:
            return self._reject(Reject.OUT_OF_ORDER, f"t={t:.3f} <= last {self._t_last_sample:.3f}")
        if not sample.valid:
            self._t_last_sample = t
            self.accepted += 1
            self.no_detection += 1
            return _ACCEPTED
        own = vec3(own_pos_enu_m) if own_pos_enu_m is not None else None
        if own is None:
            return self._reject(Reject.NO_OWN_STATE, "no own position at the sample time")
        return _Measurement(t, rel, own, sig_r, sig_b)

    def _apply(self, m: _Measurement) -> UpdateResult:
        """The Kalman step of a checked measurement, one sample at a time."""
        t, rel, own = m.t_s, m.rel, m.own
        y = np.array((own[0] + rel[0], own[1] + rel[1], own[2] + rel[2]))
        R = self._meas_cov(rel, m.sig_r, m.sig_b)
        if not self._initialised:
            self._init(t, y, R, keep_motion=False)
        else:
            res = self._kf_update(t, y, R)
            if res is not None:
                return res
        self._t_last_sample = t
        self._t_last_valid = t
        self.accepted += 1
        return _ACCEPTED

    def _reject(self, reason: Reject, detail: str) -> UpdateResult:
        self.rejects[reason] += 1
        return UpdateResult(False, reason, detail)

    def _meas_cov(self, rel: tuple[float, float, float], sig_r: float, sig_b: float) -> np.ndarray:
        """R = σ_r² uuᵀ + (r σ_b)² (I − uuᵀ) + σ_own² I, built from Python floats."""
        x, y, z = rel
        r = math.sqrt(x * x + y * y + z * z)
        k = 1.0 / max(r, 1e-9)
        ux, uy, uz = x * k, y * k, z * k
        t2 = max(r * sig_b, 1e-4) ** 2
        c1 = sig_r * sig_r - t2
        c2 = t2 + self.p.own_pos_sigma_m**2
        return np.array([
            [c1 * ux * ux + c2, c1 * ux * uy, c1 * ux * uz],
            [c1 * ux * uy, c1 * uy * uy + c2, c1 * uy * uz],
            [c1 * ux * uz, c1 * uy * uz, c1 * uz * uz + c2],
        ])

    def _init(self, t: float, y: np.ndarray, R: np.ndarray, *, keep_motion: bool) -> None:
        x = np.zeros(9)
        x[:3] = y
        if keep_motion:
            x[3:] = self._x[3:]
        P = np.zeros((9, 9))
        P[:3, :3] = R
        P[3:6, 3:6] = self.p.init_vel_sigma_m_s**2 * np.eye(3)
        P[6:, 6:] = self.p.init_acc_sigma_m_s2**2 * np.eye(3)
        self._x, self._P, self._t_state, self._t_init = x, P, t, t
        self._initialised = True
        self._nis = 3.0
        self._gated_in_row = 0
        self._bound = BoundCheck.CONVERGING
        self._ever_within = False
        self.updates += 1

    def _kf_update(self, t: float, y: np.ndarray, R: np.ndarray) -> UpdateResult | None:
        F, Q = ca_matrices(t - self._t_state, self.p.jerk_psd)
        x = F @ self._x
        P = F @ self._P @ F.T + Q
        innov = y - x[:3]
        S = P[:3, :3] + R
        S_inv = _inv3_sym(S)
        if S_inv is None:
            return self._reject(Reject.MALFORMED, "singular innovation covariance")
        nis = float(innov @ S_inv @ innov)
        if not math.isfinite(nis):
            return self._reject(Reject.MALFORMED, "non-finite innovation")
        if nis > self._gate:
            self._gated_in_row += 1
            if self._gated_in_row < self.p.max_gated:
                return self._reject(Reject.OUTLIER, f"innovation χ² {nis:.1f} > gate {self._gate:.1f}")
            # the target is not where the filter thinks: start again from this measurement
            self.resets += 1
            self._events.append(EstimatorEvent(t, "estimator_reset", {"nis": round(nis, 2)}))
            self._t_state = t
            self._x = x
            self._init(t, y, R, keep_motion=True)
            self._t_last_sample = t
            self._t_last_valid = t
            self.accepted += 1
            return UpdateResult(True, None, "re-initialised")
        self._gated_in_row = 0
        K = P[:, :3] @ S_inv
        P = P - K @ P[:3, :]  # (I − KH) P, then symmetrised: 9x9 and well conditioned here
        P = 0.5 * (P + P.T)
        if not np.all(np.diag(P) > 0.0):  # numerical breakdown: start again from this sample
            self.resets += 1
            self._events.append(EstimatorEvent(t, "estimator_reset", {"reason": "covariance"}))
            self._init(t, y, R, keep_motion=False)
            return None
        self._x = x + K @ innov
        self._P = P
        self._t_state = t
        self._nis += _NIS_EMA * (nis - self._nis)
        self.updates += 1
        return None

    # ------------------------------------------------------------------------------ query
    def estimate(self, t_s: float) -> TargetEstimate | None:
        """The estimate at ``t_s`` (None before the first detection); advances the status machine."""
        if not self._initialised:
            return None
        dt = t_s - self._t_state
        F, Q = ca_matrices(dt, self.p.jerk_psd)
        x = F @ self._x
        P = F @ self._P @ F.T + Q if dt > 0 else self._P
        k = math.sqrt(max(1.0, self._nis / 3.0)) * self._k_conf
        lp, lv, la = _lam_max(P, self.p.dim)
        b_p, b_v, b_a = k * math.sqrt(lp), k * math.sqrt(lv), k * math.sqrt(la)
        age = t_s - self._t_last_valid
        track = Track.TRACKING if age <= self.p.stale_s else Track.COASTING if age <= self.p.coast_s else Track.LOST
        self._advance(t_s, track, b_v, b_a, age)
        return TargetEstimate(
            t_s=t_s, pos_enu_m=x[:3], vel_enu_m_s=x[3:6], acc_enu_m_s2=x[6:], cov=P,
            bound_pos_m=b_p, bound_vel_m_s=b_v, bound_acc_m_s2=b_a,
            track=track, bound=self._bound, age_s=age, nis=self._nis,
        )

    def _advance(self, t: float, track: Track, b_v: float, b_a: float, age: float) -> None:
        if track is Track.LOST and self._track is not Track.LOST:
            self._events.append(EstimatorEvent(t, "target_lost", {"age_s": round(age, 3), "coast_s": self.p.coast_s}))
        elif track is not Track.LOST and self._track is Track.LOST:
            self._events.append(EstimatorEvent(t, "target_regained", {}))
        self._track = track
        if track is Track.LOST:
            return
        p = self.p
        over = b_v > p.b_v_m_s or b_a > p.b_a_m_s2
        under = b_v <= p.hysteresis * p.b_v_m_s and b_a <= p.hysteresis * p.b_a_m_s2
        detail: dict[str, float | str] = {"bound_vel_m_s": round(b_v, 4), "b_v": p.b_v_m_s,
                                          "bound_acc_m_s2": round(b_a, 4), "b_a": p.b_a_m_s2}
        new = self._bound
        if self._bound is BoundCheck.CONVERGING:
            if under:
                new = BoundCheck.WITHIN
            elif t - self._t_init >= p.settle_s:
                new = BoundCheck.EXCEEDED
        elif self._bound is BoundCheck.WITHIN and over:
            new = BoundCheck.EXCEEDED
        elif self._bound is BoundCheck.EXCEEDED and under:
            new = BoundCheck.WITHIN
        if new is not self._bound:
            if new is BoundCheck.EXCEEDED:
                self._events.append(EstimatorEvent(t, "estimate_bound_exceeded", detail))
            elif self._bound is BoundCheck.EXCEEDED:
                self._events.append(EstimatorEvent(t, "estimate_bound_within", detail))
            self._bound = new

    def pop_events(self) -> list[EstimatorEvent]:
        ev, self._events = self._events, []
        return ev

    @property
    def track(self) -> Track:
        return self._track

    @property
    def rejected(self) -> int:
        return sum(self.rejects.values())


BATCH_MIN = 4  # fewer Kalman steps than this in a round: one at a time (numpy's per-call cost dominates)


def update_many(
    items: Sequence[tuple[TargetEstimator, schema.SensedTarget, np.ndarray | tuple[float, float, float] | None, float]],
) -> list[UpdateResult]:
    """:meth:`TargetEstimator.update` for many (filter, sample, own position, now) at once.

    The same checks and the same result per sample as one ``update`` call each, in order per
    filter; the Kalman steps of the samples that reach one run as one numpy computation over
    the batch (stacked 9x9 matrices), so a frame of N vehicles costs a few dozen numpy calls
    instead of N times as many. A filter's k-th sample of the batch goes in round k (after its
    earlier ones). A sample whose step leaves the common path (first detection, singular
    innovation covariance, outside the gate, covariance breakdown) is applied on its own by
    ``update``'s code, from the same state, so the batch changes no outcome.
    """
    out: list[UpdateResult] = [_ACCEPTED] * len(items)
    rounds: list[list[int]] = []
    seen: dict[int, int] = {}
    for idx, item in enumerate(items):
        r = seen.get(id(item[0]), 0)
        seen[id(item[0])] = r + 1
        if r == len(rounds):
            rounds.append([])
        rounds[r].append(idx)
    for rnd in rounds:
        steps: list[tuple[int, TargetEstimator, _Measurement]] = []
        for idx in rnd:
            est, sample, own, now = items[idx]
            pre = est._check(sample, own, now)
            if isinstance(pre, UpdateResult):
                out[idx] = pre
            elif not est._initialised:
                out[idx] = est._apply(pre)
            else:
                steps.append((idx, est, pre))
        if len(steps) < BATCH_MIN:
            for idx, est, m in steps:
                out[idx] = est._apply(m)
            continue
        ok = _kf_batch([e for _, e, _ in steps], [m for _, _, m in steps])
        for (idx, est, m), done in zip(steps, ok, strict=True):
            if not done:
                out[idx] = est._apply(m)
    return out


def _kf_batch(ests: Sequence[TargetEstimator], ms: Sequence[_Measurement]) -> list[bool]:
    """The common-path Kalman step of :meth:`TargetEstimator._kf_update` for M filters at once.

    Commits each filter whose step stays on the common path (innovation covariance invertible,
    χ² within the gate, covariance diagonal positive) and returns which did; the others are
    left untouched for the one-sample code."""
    cols = np.array([(m.t_s, *m.rel, *m.own, m.sig_r, m.sig_b, e._t_state, e.p.jerk_psd, e.p.own_pos_sigma_m,
                      e._gate) for e, m in zip(ests, ms, strict=True)])  # (M, 13): one conversion
    t, sig_r, sig_b, t_state, q, own_sig, gate = (cols[:, k] for k in (0, 7, 8, 9, 10, 11, 12))
    rel = cols[:, 1:4]  # (M, 3)
    y = cols[:, 4:7] + rel
    X = np.array([e._x for e in ests])  # (M, 9)
    P0 = np.array([e._P for e in ests])  # (M, 9, 9)
    # R = σ_r² uuᵀ + (r σ_b)² (I − uuᵀ) + σ_own² I (as _meas_cov)
    r = np.sqrt(np.einsum("mi,mi->m", rel, rel))
    u = rel / np.maximum(r, 1e-9)[:, None]
    t2 = np.maximum(r * sig_b, 1e-4) ** 2
    c1 = sig_r * sig_r - t2
    c2 = t2 + own_sig * own_sig
    R = c1[:, None, None] * (u[:, :, None] * u[:, None, :]) + c2[:, None, None] * _EYE3
    # F, Q of the CA model (as ca_matrices)
    T = t - t_state
    a = np.abs(T)
    a2 = a * a
    a3 = a2 * a
    one, zero = np.ones_like(T), np.zeros_like(T)
    f1 = np.stack((one, T, 0.5 * T * T, zero, one, T, zero, zero, one), axis=1)
    q1 = np.stack((q * a3 * a2 / 20.0, q * a2 * a2 / 8.0, q * a3 / 6.0,
                   q * a2 * a2 / 8.0, q * a3 / 3.0, q * a2 / 2.0,
                   q * a3 / 6.0, q * a2 / 2.0, q * a), axis=1)
    FQ = (np.concatenate((f1, q1)) @ _KRON_BASIS).reshape(2, len(ms), 9, 9)
    F, Q = FQ[0], FQ[1]
    with np.errstate(all="ignore"):  # rows that leave the common path may overflow; they are redone
        x = np.einsum("mij,mj->mi", F, X)
        P = F @ P0 @ F.transpose(0, 2, 1) + Q
        innov = y - x[:, :3]
        S = P[:, :3, :3] + R
        S_inv, invertible = _inv3_sym_many(S)
        nis = np.einsum("mi,mij,mj->m", innov, S_inv, innov)
        K = P[:, :, :3] @ S_inv
        Pn = P - K @ P[:, :3, :]
        Pn = 0.5 * (Pn + Pn.transpose(0, 2, 1))
        xn = x + np.einsum("mij,mj->mi", K, innov)
        ok = invertible & np.isfinite(nis) & (nis <= gate) & np.all(np.diagonal(Pn, axis1=1, axis2=2) > 0.0, axis=1)
    done = ok.tolist()
    nis_l = nis.tolist()
    for k, e in enumerate(ests):
        if not done[k]:
            continue
        tk = ms[k].t_s
        e._gated_in_row = 0
        e._x = xn[k]
        e._P = Pn[k]
        e._t_state = tk
        e._nis += _NIS_EMA * (nis_l[k] - e._nis)
        e.updates += 1
        e._t_last_sample = tk
        e._t_last_valid = tk
        e.accepted += 1
    return done


_EYE3 = np.eye(3)
_EYE3.flags.writeable = False


def _inv3_sym_many(S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverses of symmetric 3x3 matrices (M, 3, 3) by their adjugates (as _inv3_sym), and which
    were invertible (the others' rows are garbage)."""
    a, b, c = S[:, 0, 0], S[:, 0, 1], S[:, 0, 2]
    d, e, f = S[:, 1, 1], S[:, 1, 2], S[:, 2, 2]
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    det = a * A + b * B + c * C
    good = np.isfinite(det) & (det > 1e-300)
    k = 1.0 / np.where(good, det, 1.0)
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    inv = np.stack((A, B, C, B, D, E, C, E, F), axis=1).reshape(-1, 3, 3) * k[:, None, None]
    return inv, good
