"""Target estimator (swarmgcs.estimation): convergence, online bounds vs b_v/b_a, coasting, bad samples.

Measurements come from the stub's UVDAR-like sensor model (sitl_stub.sensing.sense) with the
missions' own parameters, so "realistic noise" means what the simulator will feed the filter.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import numpy as np
import pytest

from sitl_stub.sensing import SensorParams, sense
from swarmgcs import schema
from swarmgcs.chi2 import chi2_ppf, chi2_sf
from swarmgcs.config import Target, load_mission
from swarmgcs.estimate_support import ErrorAudit, OwnStateBuffer
from swarmgcs.estimation import (
    BoundCheck,
    EstimatorEvent,
    EstimatorParams,
    Reject,
    TargetEstimator,
    Track,
    ca_matrices,
    update_many,
)
from swarmgcs.scenario.targets import target_state

PAPER_SENSING_SCENARIOS = [
    "compare_static6",
    "compare_circle6",
    "compare_circle6_split",
    "compare_flower3",
    "paper_mrs_moving",
]


def _msg(t: float, rel: np.ndarray | tuple[float, float, float], *, sig_r: float = 0.3, sig_b: float = 0.01,
         valid: bool = True, vid: int = 0) -> schema.SensedTarget:
    r = tuple(float(x) for x in rel)
    return schema.SensedTarget(t_s=t, sender="test", id=vid, rel_pos_enu_m=(r[0], r[1], r[2]),
                               range_sigma_m=sig_r, bearing_sigma_rad=sig_b, valid=valid)


@dataclasses.dataclass
class RunResult:
    audit: ErrorAudit
    events: list[EstimatorEvent]
    final_bound: BoundCheck
    final_track: Track
    bound_v: float
    bound_a: float
    pos_err_max: float
    tracks: list[Track]


def _fly(target: Target, params: EstimatorParams, sensor: SensorParams, *, duration_s: float = 60.0,
         ring_m: float = 7.5, seed: int = 1, check_after_s: float = 20.0,
         gap_s: tuple[float, float] | None = None) -> RunResult:
    """One vehicle circling the target at ``ring_m`` while sensing it at 10 Hz; the estimate is
    queried at 20 Hz (control rate) and compared with the target's true state."""
    rng = np.random.default_rng(seed)
    est = TargetEstimator(params)
    audit = ErrorAudit(params.b_v_m_s, params.b_a_m_s2, params.dim)
    events: list[EstimatorEvent] = []
    tracks: list[Track] = []
    pos_err = 0.0
    period = 1.0 / sensor.rate_hz
    for k in range(round(duration_s * sensor.rate_hz)):
        t = k * period
        p_true, _, _ = target_state(target, t)
        ang = 0.7 + 0.05 * t
        own = p_true + ring_m * np.array([math.cos(ang), math.sin(ang), 0.0])
        frame = sense(t, own[None, :], p_true, sensor, rng)
        silent = gap_s is not None and gap_s[0] <= t < gap_s[1]
        if frame.active[0] and not silent:
            m = _msg(t, frame.target_rel_m[0], sig_r=float(frame.range_sigma_m[0]),
                     sig_b=frame.bearing_sigma_rad, valid=bool(frame.target_valid[0]))
            res = est.update(m, own + rng.normal(0.0, 0.02, 3), now_s=t + 0.01)
            assert res.accepted or res.reason is Reject.OUTLIER, res
        for j in range(2):
            tq = t + j * period / 2
            e = est.estimate(tq)
            if e is None:
                continue
            tracks.append(e.track)
            p, v, a = target_state(target, tq)
            ev = audit.observe(e, v, a) if tq >= check_after_s else None
            if ev is not None:
                events.append(ev)
            if tq >= check_after_s and e.usable:
                pos_err = max(pos_err, float(np.linalg.norm((p - e.pos_enu_m)[: params.dim])))
        events.extend(est.pop_events())
    final = est.estimate(duration_s)
    assert final is not None
    events.extend(est.pop_events())
    return RunResult(audit, events, final.bound, final.track, final.bound_vel_m_s, final.bound_acc_m_s2,
                     pos_err, tracks)


@pytest.mark.parametrize("scenario", PAPER_SENSING_SCENARIOS)
def test_converges_within_mission_bounds(scenario: str) -> None:
    """With the missions' sensing noise (5 % range, 10 mrad bearing) and 10 % dropouts, the truth
    errors after convergence stay within b_v, b_a, and the online bound says so (no excess event)."""
    mission = load_mission(scenario)
    params = EstimatorParams.from_mission(mission)
    sensor = SensorParams.from_config(mission.sensing, dropout_prob=0.1)
    ring = 6.0 * math.sqrt(1.0 + 1.0 / mission.capture.alpha) + 1.0  # between balance and containment
    r = _fly(mission.target, params, sensor, ring_m=ring, seed=7)
    s = r.audit.summary()
    assert s["samples"] > 700
    assert s["max_vel_err_m_s"] <= params.b_v_m_s, s
    assert s["max_acc_err_m_s2"] <= params.b_a_m_s2, s
    assert r.pos_err_max < 1.0
    assert r.final_bound is BoundCheck.WITHIN
    assert r.bound_v <= params.b_v_m_s and r.bound_a <= params.b_a_m_s2
    kinds = [e.kind for e in r.events]
    assert "estimate_bound_exceeded" not in kinds and "estimate_error_exceeded" not in kinds, kinds
    assert "target_lost" not in kinds
    # the covariance bound is honest: truth errors beyond it are rare (99 % bound)
    assert s["over_own_bound"] <= 0.03 * s["samples"], s


@pytest.mark.parametrize("kind", ["static", "line", "circle", "hypotrochoid"])
def test_converges_on_each_target_kind(kind: Literal["static", "line", "circle", "hypotrochoid"]) -> None:
    target = Target(kind=kind, pos_enu_m=[0.0, 0.0, 10.0], vel_enu_m_s=[2.0, 2.0, 0.0], radius_m=10.0,
                    omega_rad_s=0.1)
    params = EstimatorParams(b_v_m_s=0.3, b_a_m_s2=0.3, dim=3)
    r = _fly(target, params, SensorParams(), duration_s=40.0, seed=3)
    s = r.audit.summary()
    assert s["p99_vel_err_m_s"] < 0.2 and s["p99_acc_err_m_s2"] < 0.1, s
    assert r.final_bound is BoundCheck.WITHIN


def test_noise_beyond_the_bounds_is_reported() -> None:
    """Range noise 6x the default (30 %): the filter cannot meet b_v = 0.3 m/s. The online bound
    reports the excess as an event after settle_s, and the truth audit sees it too."""
    mission = load_mission("compare_circle6")
    params = EstimatorParams.from_mission(mission)
    sensor = SensorParams.from_config(mission.sensing, range_noise_frac=0.3, dropout_prob=0.1)
    r = _fly(mission.target, params, sensor, seed=11)
    kinds = [e.kind for e in r.events]
    assert "estimate_bound_exceeded" in kinds
    first = next(e for e in r.events if e.kind == "estimate_bound_exceeded")
    assert first.t_s >= params.settle_s - 1e-9  # not before the settle window
    assert float(first.detail["bound_vel_m_s"]) > params.b_v_m_s
    assert r.final_bound is BoundCheck.EXCEEDED
    assert r.audit.summary()["over_b_v"] > 0
    assert "estimate_error_exceeded" in kinds


def test_coasts_through_a_short_dropout_and_is_lost_beyond_coast_s() -> None:
    target = Target(kind="circle", pos_enu_m=[0.0, 0.0, 10.0], radius_m=10.0, omega_rad_s=0.1)
    params = EstimatorParams(b_v_m_s=0.3, b_a_m_s2=0.3, dim=2, coast_s=1.5, stale_s=0.5)
    # 1 s without samples: COASTING, never LOST, errors still within the bounds
    r = _fly(target, params, SensorParams(), duration_s=40.0, gap_s=(30.0, 31.0), check_after_s=20.0)
    assert Track.COASTING in r.tracks and Track.LOST not in r.tracks
    assert r.audit.summary()["max_vel_err_m_s"] <= 0.3
    # 3 s without samples: LOST after coast_s, an event each way
    r = _fly(target, params, SensorParams(), duration_s=40.0, gap_s=(30.0, 33.0), check_after_s=20.0)
    lost = [e for e in r.events if e.kind == "target_lost"]
    regained = [e for e in r.events if e.kind == "target_regained"]
    assert len(lost) == 1 and len(regained) == 1
    assert 30.0 + 1.5 - 0.11 <= lost[0].t_s <= 30.0 + 1.5 + 0.11
    assert 33.0 - 1e-6 <= regained[0].t_s <= 33.2
    assert r.final_track is Track.TRACKING


def test_lost_status_without_any_new_sample() -> None:
    est = TargetEstimator(EstimatorParams(b_v_m_s=0.3, b_a_m_s2=0.3, coast_s=1.0, stale_s=0.3))
    assert est.estimate(0.0) is None  # no data yet
    own = np.zeros(3)
    for k in range(5):
        assert est.update(_msg(0.1 * k, (5.0, 0.0, 0.0)), own, now_s=0.1 * k).accepted
    e = est.estimate(0.5)
    assert e is not None and e.track is Track.TRACKING and e.usable
    e = est.estimate(1.0)
    assert e is not None and e.track is Track.COASTING and e.usable
    e = est.estimate(1.41)
    assert e is not None and e.track is Track.LOST and not e.usable
    assert [ev.kind for ev in est.pop_events()] == ["target_lost"]
    # the bound grows while coasting
    e2 = est.estimate(3.0)
    assert e2 is not None and e2.bound_vel_m_s > e.bound_vel_m_s


@pytest.mark.parametrize(
    ("sample_t", "now", "reason"),
    [(10.0, 10.0 - 0.3, Reject.FUTURE), (10.0, 10.0 + 0.6, Reject.STALE), (9.5, 10.0, Reject.OUT_OF_ORDER),
     (9.9, 10.0, Reject.OUT_OF_ORDER)],
    ids=["future", "stale", "out-of-order", "duplicate-or-older"],
)
def test_timestamps_rejected(sample_t: float, now: float, reason: Reject) -> None:
    est = TargetEstimator(EstimatorParams(b_v_m_s=0.3, b_a_m_s2=0.3, stale_s=0.5, future_s=0.25))
    own = np.zeros(3)
    assert est.update(_msg(9.9, (5.0, 0.0, 0.0)), own, now_s=9.9).accepted
    res = est.update(_msg(sample_t, (5.0, 0.0, 0.0)), own, now_s=now)
    assert not res.accepted and res.reason is reason and res.detail
    assert est.rejects[reason] == 1 and est.rejected == 1
    assert est.updates == 1  # the filter did not move


@pytest.mark.parametrize(
    "bad",
    [
        _msg(1.0, (math.nan, 0.0, 0.0)),
        _msg(1.0, (math.inf, 0.0, 0.0)),
        _msg(1.0, (1e7, 0.0, 0.0)),
        _msg(1.0, (5.0, 0.0, 0.0), sig_r=0.0),
        _msg(1.0, (5.0, 0.0, 0.0), sig_r=math.nan),
        _msg(1.0, (5.0, 0.0, 0.0), sig_b=-1.0),
        _msg(math.nan, (5.0, 0.0, 0.0)),
    ],
    ids=["nan", "inf", "absurd", "zero-sigma", "nan-sigma", "negative-bearing-sigma", "nan-time"],
)
def test_malformed_samples_rejected(bad: schema.SensedTarget) -> None:
    est = TargetEstimator(EstimatorParams(b_v_m_s=0.3, b_a_m_s2=0.3))
    res = est.update(bad, np.zeros(3), now_s=1.0)
    assert not res.accepted and res.reason is Reject.MALFORMED
    assert est.estimate(1.0) is None


def test_no_own_state_and_no_detection() -> None:
    est = TargetEstimator(EstimatorParams(b_v_m_s=0.3, b_a_m_s2=0.3))
    res = est.update(_msg(1.0, (5.0, 0.0, 0.0)), None, now_s=1.0)
    assert res.reason is Reject.NO_OWN_STATE
    res = est.update(_msg(1.1, (0.0, 0.0, 0.0), valid=False), None, now_s=1.1)
    assert res.accepted and est.no_detection == 1 and est.estimate(1.1) is None


def test_outliers_gated_then_reset_after_max_gated() -> None:
    p = EstimatorParams(b_v_m_s=0.3, b_a_m_s2=0.3, max_gated=5)
    est = TargetEstimator(p)
    own = np.zeros(3)
    t = 0.0
    for _ in range(100):
        est.update(_msg(t, (6.0, 0.0, 0.0)), own, now_s=t)
        t += 0.1
    # the target "jumps" 20 m: 4 samples gated, the 5th re-initialises the filter there
    results = []
    for _ in range(5):
        results.append(est.update(_msg(t, (26.0, 0.0, 0.0)), own, now_s=t))
        t += 0.1
    assert [r.reason for r in results[:4]] == [Reject.OUTLIER] * 4
    assert results[4].accepted and est.resets == 1
    assert "estimator_reset" in [e.kind for e in est.pop_events()]
    e = est.estimate(t)
    assert e is not None and abs(e.pos_enu_m[0] - 26.0) < 1.0 and e.bound is BoundCheck.CONVERGING


def test_measurement_uses_own_position_and_world_frame() -> None:
    """y = own + rel: a moving observer sees a static target as static."""
    est = TargetEstimator(EstimatorParams(b_v_m_s=0.3, b_a_m_s2=0.3))
    tgt = np.array([3.0, -2.0, 10.0])
    for k in range(200):
        t = 0.1 * k
        own = np.array([2.0 * t, 1.0, 10.0])
        est.update(_msg(t, tgt - own, sig_r=0.05, sig_b=0.001), own, now_s=t)
    e = est.estimate(19.9)
    assert e is not None
    np.testing.assert_allclose(e.pos_enu_m, tgt, atol=0.05)
    np.testing.assert_allclose(e.vel_enu_m_s, 0.0, atol=0.05)


def test_ca_matrices_are_the_kinematics() -> None:
    F, Q = ca_matrices(0.5, 1.0)
    x = np.zeros(9)
    x[0], x[3], x[6] = 1.0, 2.0, 4.0
    np.testing.assert_allclose((F @ x)[[0, 3, 6]], [1.0 + 1.0 + 0.5, 4.0, 4.0])
    assert np.allclose(Q, Q.T) and np.all(np.linalg.eigvalsh(Q) >= -1e-15)


def test_own_state_buffer() -> None:
    b = OwnStateBuffer(max_extrapolation_s=0.5)
    assert b.at(0.0) is None
    b.push(1.0, np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]))
    b.push(2.0, np.array([2.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]))
    mid, ahead = b.at(1.5), b.at(2.25)
    assert mid is not None and ahead is not None
    np.testing.assert_allclose(mid, np.array([1.0, 0.0, 0.0]))  # interpolated
    np.testing.assert_allclose(ahead, np.array([2.25, 0.0, 0.0]))  # extrapolated with velocity
    assert b.at(2.6) is None and b.at(0.4) is None  # too far
    assert not b.push(1.5, np.zeros(3), np.zeros(3))  # out of order
    assert not b.push(3.0, np.array([math.nan, 0.0, 0.0]), np.zeros(3))


def test_params_from_mission_and_validation() -> None:
    m = load_mission("paper_mrs_moving")
    p = EstimatorParams.from_mission(m)
    assert (p.b_v_m_s, p.b_a_m_s2, p.dim) == (m.capture.b_v, m.capture.b_a, m.capture.dim)
    assert (p.coast_s, p.stale_s) == (m.sensing.coast_s, m.sensing.stale_s)
    with pytest.raises(ValueError, match="dim"):
        EstimatorParams(b_v_m_s=0.1, b_a_m_s2=0.1, dim=4)
    with pytest.raises(ValueError, match="jerk_psd"):
        EstimatorParams(b_v_m_s=0.1, b_a_m_s2=0.1, jerk_psd=0.0)


@pytest.mark.parametrize("dof", [2, 3])
def test_chi2_quantiles_match_scipy(dof: int) -> None:
    """The estimator's χ² bound and gate (closed forms, no scipy.stats import at start-up) are
    scipy's figures, over the config's range of probabilities (0.5, 1)."""
    from scipy.stats import chi2

    for p in (0.5 + 1e-9, 0.6, 0.9, 0.95, 0.99, 0.999, 0.9999, 1 - 1e-8):
        assert chi2_ppf(p, dof) == pytest.approx(float(chi2.ppf(p, dof)), rel=1e-12)
    for x in (0.0, 0.1, 1.0, 7.8, 30.0):
        assert chi2_sf(x, dof) == pytest.approx(float(chi2.sf(x, dof)), rel=1e-12, abs=1e-300)
    with pytest.raises(ValueError):
        chi2_ppf(1.0, dof)
    with pytest.raises(ValueError):
        chi2_ppf(0.5, 4)


def test_batch_update_gives_what_one_sample_at_a_time_gives() -> None:
    """update_many (the sensing hub's vectorised path) against update() on twin filters: the same
    result per sample and the same state after it, through first detections, no-detections,
    two samples of one filter in a batch, bad, early, late and out-of-order samples, outliers up
    to the reset and a missing own position."""
    rng = np.random.default_rng(7)
    n = 12
    params = EstimatorParams(b_v_m_s=0.3, b_a_m_s2=0.3)
    batch = [TargetEstimator(params) for _ in range(n)]
    single = [TargetEstimator(params) for _ in range(n)]
    tgt = np.array([3.0, 4.0, 10.0])
    outcomes: dict[str, int] = {}
    for k in range(60):
        t = 0.1 * (k + 1)
        items: list[tuple[TargetEstimator, schema.SensedTarget, np.ndarray | None, float]] = []
        twins: list[tuple[TargetEstimator, schema.SensedTarget, np.ndarray | None, float]] = []
        for i in range(n):
            own = np.array([float(i), -2.0, 10.0])
            rel = tgt - own + rng.normal(0.0, 0.2, 3)
            samples = [_msg(t, rel, vid=i)]
            if i == 0 and k % 7 == 3:
                samples = [_msg(t - 0.05, rel), _msg(t, rel)]  # two of one filter in one batch
            elif i == 1 and k % 5 == 2:
                samples = [_msg(t, rel, valid=False)]
            elif i == 2 and 20 <= k < 27:
                samples = [_msg(t, rel + 40.0)]  # outliers: gated, then a reset at max_gated
            elif i == 3 and k == 30:
                samples = [_msg(t - 5.0, rel), _msg(math.nan, rel), _msg(t + 1.0, rel), _msg(t, rel, sig_r=-1.0)]
            elif i == 6 and k == 33:
                samples = [_msg(t, rel), _msg(t - 0.01, rel)]
            for m in samples:
                o = None if (i == 5 and k == 32) else own
                items.append((batch[i], m, o, t))
                twins.append((single[i], m, o, t))
        got = update_many(items)
        want = [est.update(m, o, now) for est, m, o, now in twins]
        assert got == want, f"frame {k}"
        for r in want:
            key = "accepted" if r.accepted else r.reason.value if r.reason else "?"
            outcomes[key] = outcomes.get(key, 0) + 1
        for b, s1 in zip(batch, single, strict=True):
            np.testing.assert_allclose(b._x, s1._x, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(b._P, s1._P, rtol=1e-9, atol=1e-15)
            assert (b._t_state, b._t_last_valid, b._gated_in_row, b.updates, b.accepted, b.resets, b.rejects) == (
                s1._t_state, s1._t_last_valid, s1._gated_in_row, s1.updates, s1.accepted, s1.resets, s1.rejects)
            assert b._nis == pytest.approx(s1._nis, rel=1e-9)
            assert [e.kind for e in b.pop_events()] == [e.kind for e in s1.pop_events()]
    # every branch above was taken
    assert {"accepted", "outlier", "stale", "malformed", "future", "out_of_order", "no_own_state"} <= set(outcomes)
    assert batch[2].resets >= 1  # after max_gated outliers (and again when the samples come back)
