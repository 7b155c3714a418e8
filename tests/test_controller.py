"""swarmgcs.capture.controller: the one composition of law, setpoint mode, errors, limits, guard
and feed-forward trim that every path (live, agent, offline, benchmarks) flies."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from swarmgcs.capture import CaptureParams, balance_level, ellipsoidal_distance
from swarmgcs.capture.controller import (
    Controller,
    ControllerConfig,
    Measured,
    Neighbours,
    TargetEstimate,
    egress_step,
    reach_m,
    takeoff_clear,
    takeoff_horizon_s,
)

P = np.diag([1 / 16, 1 / 9])
PARAMS = CaptureParams(P=P, alpha=11.57, beta=1.0, gamma=10.0, c=1.5, mass_kg=1.0, sigma=1.0, r_v_m=2.0)
MRS = replace(PARAMS, gamma=1.0)  # weak damping: the attraction wins near the ring (the guard's case)
ZERO = np.zeros(2)
STATIC = TargetEstimate(ZERO, ZERO, ZERO)


def _ctl(params: CaptureParams = PARAMS, **kw: object) -> Controller:
    base = ControllerConfig(params=params, closing_rate_s=0.0, closing_margin_m=0.0, closing_lag_s=0.0)
    return Controller(replace(base, **kw))  # type: ignore[arg-type]


def _state(c: Controller, n: int = 1, seed: int = 0):  # type: ignore[no-untyped-def]
    return c.initial_state((n, 2), np.random.default_rng(seed))


def test_feedback_setpoint_points_at_the_ring_and_feeds_the_law_forward() -> None:
    c = _ctl(setpoint_mode="feedback", feedback_tau_s=0.3, max_speed_m_s=100.0, max_accel_m_s2=100.0)
    far = np.array([[12.0, 0.0]])  # s = 9: outside the ring, attraction toward the target
    sp, fl, _ = c.step(_state(c), Measured(far, np.zeros((1, 2))), STATIC, None, 0.02)
    assert fl.commanded[0] and not fl.hold[0]
    assert sp.acc_m_s2[0, 0] < 0 and abs(sp.acc_m_s2[0, 1]) < 1e-12
    np.testing.assert_allclose(sp.vel_m_s, sp.acc_m_s2 * 0.3)  # v = v_meas + a·τ from rest


def test_reference_mode_carries_its_state_and_settles_on_the_balance_ellipsoid() -> None:
    """A perfect tracker (the vehicle is where the reference is) and a static target: the
    reference model is the paper's double integrator and rests at s* = 1 + 1/α."""
    c = _ctl(setpoint_mode="reference", reanchor_gain=0.0, max_speed_m_s=100.0, max_accel_m_s2=1e3)
    st0 = _state(c)
    x = np.array([[10.0, 0.0]])
    v = np.zeros((1, 2))
    _, fl, st1 = c.step(st0, Measured(x, v), STATIC, None, 0.01)
    assert fl.commanded[0]
    assert st1.ref_valid[0] and not st0.ref_valid[0]
    assert st1.ref_pos_m[0, 0] < 10.0  # integrated inward from the measured state
    state = st1
    for _ in range(3000):
        x, v = state.ref_pos_m.copy(), state.ref_vel_m_s.copy()
        sp, _, state = c.step(state, Measured(x, v), STATIC, None, 0.01)
    s = float(ellipsoidal_distance(state.ref_pos_m, P)[0])
    assert abs(s - balance_level(PARAMS.alpha)) < 2e-3
    assert np.linalg.norm(sp.vel_m_s) < 1e-3


def test_an_agent_not_controlled_restarts_its_reference_from_the_measured_state() -> None:
    c = _ctl(setpoint_mode="reference")
    st = _state(c, n=2)
    x = np.array([[10.0, 0.0], [0.0, 8.0]])
    _, _, st = c.step(st, Measured(x, np.zeros((2, 2))), STATIC, None, 0.02)
    _, fl, st = c.step(st, Measured(x, np.zeros((2, 2)), active=np.array([True, False])), STATIC, None, 0.02)
    assert fl.commanded.tolist() == [True, False] and not fl.hold.any()  # not asked: no setpoint at all
    assert st.ref_valid.tolist() == [True, False]
    x2 = np.array([[10.0, 0.0], [0.0, 6.0]])
    _, _, st = c.step(st, Measured(x2, np.zeros((2, 2))), STATIC, None, 0.02)
    assert abs(st.ref_pos_m[1, 1] - 6.0) < 0.01  # from where it is now, not from the old reference


def test_guard_limits_the_closing_speed_and_drops_the_inward_feed_forward() -> None:
    rate = 2.0
    on = _ctl(MRS, closing_rate_s=rate, max_speed_m_s=50.0, max_accel_m_s2=50.0, feedback_tau_s=0.3)
    off = _ctl(MRS, closing_rate_s=0.0, max_speed_m_s=50.0, max_accel_m_s2=50.0, feedback_tau_s=0.3)
    x = np.array([[4.8, 0.0]])  # s = 1.44, 0.8 m outside the distancing ellipse along x
    v = np.array([[-2.0, 0.0]])  # closing fast
    sp_off, fl_off, _ = off.step(_state(off), Measured(x, v), STATIC, None, 0.02)
    sp_on, fl_on, _ = on.step(_state(on), Measured(x, v), STATIC, None, 0.02)
    assert not fl_off.guard[0] and fl_on.guard[0]
    dist = (1.44 - 1.0) / (2.0 * 4.8 / 16.0)  # (s − 1)/(2‖Pz‖)
    assert sp_off.vel_m_s[0, 0] < -rate * dist  # without the guard it closes faster than allowed
    assert sp_on.vel_m_s[0, 0] == pytest.approx(-rate * dist, rel=1e-9)
    assert sp_on.vel_m_s[0, 1] == pytest.approx(sp_off.vel_m_s[0, 1])  # tangential part untouched
    # the feed-forward: no inward (−x) part where the guard acts
    assert sp_off.acc_m_s2[0, 0] < 0.0 <= sp_on.acc_m_s2[0, 0]


def _fly_lagged(c: Controller, inward_m_s2: float, tau_s: float = 0.8) -> float:
    """The smallest s of one agent falling onto a static target's 5 m circle (the paper's MRS
    gains as config/missions/px4_sitl.toml) on a vehicle that follows its velocity setpoint with a
    first-order lag τ (PX4 SIH: 50 % of a step in 0.55 s) and ignores the feed-forward, pushed
    inward by ``inward_m_s2`` (what is left of a drag a slow velocity integrator has not caught
    up with): a steady shortfall of inward·τ behind its command."""
    st = c.initial_state((1, 2), np.random.default_rng(0))
    P5 = c.config.params.P
    x, v = np.array([[0.0, -6.0]]), np.zeros((1, 2))
    tgt, h, s_min = TargetEstimate(ZERO, ZERO, ZERO), 0.002, np.inf
    for _ in range(int(15.0 / 0.02)):
        sp, _, st = c.step(st, Measured(x, v), tgt, None, 0.02)
        for _ in range(10):
            v = v + ((sp.vel_m_s - v) / tau_s + np.array([0.0, inward_m_s2])) * h
            x = x + v * h
            s_min = min(s_min, float(ellipsoidal_distance(x, P5)[0]))
    return s_min


def test_damped_guard_keeps_a_lagging_vehicle_outside_where_the_command_only_guard_did_not() -> None:
    """docs/capture.md "The damped barrier": on real PX4 (SIH) a vehicle that kept closing while
    its command said outward dipped to s = 0.989. The same on a lagged plant: the command-only
    guard (closing_lag_s = 0) lets it through s = 1, the damped barrier (the defaults, τ = 0.8 s,
    gain 1) keeps it out."""
    params = CaptureParams(P=np.diag([0.04, 0.04]), alpha=11.57, beta=10.0, gamma=1.0, c=1.5, mass_kg=2.0,
                           sigma=1.0, r_v_m=4.0)  # fmt: skip
    kw: dict[str, object] = {"closing_rate_s": 0.5, "closing_margin_m": 0.3}
    command_only = _ctl(params, closing_lag_s=0.0, **kw)
    damped = Controller(ControllerConfig(params=params, closing_rate_s=0.5, closing_margin_m=0.3))
    assert damped.config.closing_lag_s == 0.8 and damped.config.closing_lag_gain == 1.0
    assert _fly_lagged(command_only, 0.5) < 1.0
    assert _fly_lagged(damped, 0.5) > 1.0
    assert _fly_lagged(damped, 0.0) > _fly_lagged(command_only, 0.0) > 1.0


def test_guard_is_tightened_by_b_v_and_by_the_estimators_bound() -> None:
    c = _ctl(MRS, closing_rate_s=2.0, b_v=0.2, max_speed_m_s=50.0, max_accel_m_s2=50.0)
    x = np.array([[4.8, 0.0], [4.8, 0.0]])
    v = np.full((2, 2), 0.0) + np.array([-2.0, 0.0])
    tgt = TargetEstimate(ZERO, ZERO, ZERO, usable=np.array([True, True]), bound_vel_m_s=np.array([0.0, 0.5]))
    sp, fl, _ = c.step(_state(c, n=2), Measured(x, v), tgt, Neighbours(), 0.02)
    assert fl.guard.all()
    dist = (1.44 - 1.0) / (2.0 * 4.8 / 16.0)
    # the two agents are 0 m apart: their repulsion has no direction, so x-components are the law's
    assert sp.vel_m_s[0, 0] == pytest.approx(-2.0 * dist + 0.2)
    assert sp.vel_m_s[1, 0] == pytest.approx(-2.0 * dist + 0.5)


def test_speed_and_acceleration_limits_hold_and_are_flagged() -> None:
    for mode in ("feedback", "reference"):
        c = _ctl(setpoint_mode=mode, max_speed_m_s=2.0, max_accel_m_s2=1.5, closing_rate_s=2.0)
        x = np.array([[40.0, 30.0], [4.5, 0.1]])
        v = np.array([[6.0, -5.0], [-4.0, 0.0]])
        sp, fl, _ = c.step(_state(c, n=2), Measured(x, v), STATIC, None, 0.02)
        assert np.all(np.linalg.norm(sp.vel_m_s, axis=-1) <= 2.0 + 1e-12), mode
        assert np.all(np.linalg.norm(sp.acc_m_s2, axis=-1) <= 1.5 + 1e-12), mode
        assert fl.limited[0], mode


def test_a_lost_estimate_holds_the_agent() -> None:
    c = _ctl()
    x = np.array([[10.0, 0.0], [0.0, 8.0]])
    tgt = TargetEstimate(np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2)), usable=np.array([True, False]))
    sp, fl, st = c.step(_state(c, n=2), Measured(x, np.zeros((2, 2))), tgt, None, 0.02)
    assert fl.commanded.tolist() == [True, False] and fl.hold.tolist() == [False, True]
    np.testing.assert_array_equal(sp.vel_m_s[1], 0.0)
    np.testing.assert_array_equal(sp.acc_m_s2[1], 0.0)
    assert not st.ref_valid[1]


def test_injected_errors_push_the_way_their_mode_says() -> None:
    """On the ring at rest: adversarial_in makes the setpoint more inward than exact estimates,
    adversarial_out more outward; random errors stay within their bounds."""
    x = np.array([[4.8, 0.0]])
    out = {}
    for mode in ("none", "adversarial_in", "adversarial_out"):
        c = _ctl(errors=mode, b_v=0.3, b_a=0.3, max_speed_m_s=50.0, max_accel_m_s2=50.0)
        sp, _, st = c.step(_state(c), Measured(x, np.zeros((1, 2))), STATIC, None, 0.02)
        out[mode] = sp.vel_m_s[0, 0]
    assert out["adversarial_in"] < out["none"] < out["adversarial_out"]
    c = _ctl(errors="random", b_v=0.3, b_a=0.2)
    st = _state(c, n=5)
    for _ in range(50):
        _, _, st = c.step(st, Measured(np.full((5, 2), 9.0), np.zeros((5, 2))), STATIC, None, 0.1)
        assert np.all(np.linalg.norm(st.err_vel_m_s, axis=-1) <= 0.3 + 1e-12)
        assert np.all(np.linalg.norm(st.err_acc_m_s2, axis=-1) <= 0.2 + 1e-12)


def test_neighbours_repel_and_peers_count_without_being_commanded() -> None:
    c = _ctl(max_speed_m_s=50.0, max_accel_m_s2=50.0)
    x = np.array([[10.0, 0.0]])
    alone, _, _ = c.step(_state(c), Measured(x, np.zeros((1, 2))), STATIC, None, 0.02)
    peer = Neighbours(others_pos_m=np.array([[10.0, 1.0], [np.nan, np.nan]]))
    pushed, fl, _ = c.step(_state(c), Measured(x, np.zeros((1, 2))), STATIC, peer, 0.02)
    assert fl.commanded.shape == (1,)
    assert pushed.acc_m_s2[0, 1] < alone.acc_m_s2[0, 1]  # pushed away from the peer at +y
    sensed = Neighbours(offsets_m=np.array([[[0.0, -1.0]]]), valid=np.array([[True]]))
    by_sensing, _, _ = c.step(_state(c), Measured(x, np.zeros((1, 2))), STATIC, sensed, 0.02)
    np.testing.assert_allclose(by_sensing.acc_m_s2, pushed.acc_m_s2)


def test_batch_axis_matches_runs_one_by_one() -> None:
    c = _ctl(closing_rate_s=2.0, setpoint_mode="reference")
    rng = np.random.default_rng(4)
    x = rng.uniform(-12, 12, (3, 4, 2))
    v = rng.normal(size=(3, 4, 2))
    sp, fl, _ = c.step(c.initial_state((3, 4, 2), np.random.default_rng(0)), Measured(x, v), STATIC, None, 0.02)
    for r in range(3):
        one, f1, _ = c.step(_state(c, n=4), Measured(x[r], v[r]), STATIC, None, 0.02)
        np.testing.assert_allclose(sp.vel_m_s[r], one.vel_m_s, atol=1e-12)
        np.testing.assert_allclose(sp.acc_m_s2[r], one.acc_m_s2, atol=1e-12)
        assert (fl.guard[r] == f1.guard).all()


_floats = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=150, deadline=None)
@given(
    x=arrays(np.float64, (3, 2), elements=_floats),
    v=arrays(np.float64, (3, 2), elements=_floats),
    tgt=arrays(np.float64, (3, 2), elements=_floats),
    dt=_floats,
    mode=st.sampled_from(["reference", "feedback"]),
)
def test_non_finite_inputs_never_give_a_non_finite_setpoint(
    x: np.ndarray, v: np.ndarray, tgt: np.ndarray, dt: float, mode: str
) -> None:
    c = _ctl(setpoint_mode=mode, closing_rate_s=2.0, errors="random", b_v=0.1, b_a=0.1)
    st0 = _state(c, n=3)
    target = TargetEstimate(tgt, np.zeros((3, 2)), np.zeros((3, 2)))
    sp, fl, st1 = c.step(st0, Measured(x, v), target, None, dt)
    sp, fl, _ = c.step(st1, Measured(x, v), target, None, dt)  # and from the state it left
    assert np.all(np.isfinite(sp.vel_m_s)) and np.all(np.isfinite(sp.acc_m_s2))
    assert np.all(np.linalg.norm(sp.vel_m_s, axis=-1) <= c.config.max_speed_m_s + 1e-9)
    bad = ~(np.isfinite(x).all(-1) & np.isfinite(v).all(-1) & np.isfinite(tgt).all(-1))
    assert not fl.commanded[bad].any() and fl.hold[bad].all()


def test_reach_bounds_where_the_target_can_be() -> None:
    """A point farther than reach_m stays outside the distancing ellipsoid of a target whose speed
    grows no faster than its estimated along-track acceleration and stays within b_v of that,
    whatever way it turns (sampled worst cases); the normal part of the acceleration (a circle's)
    adds nothing; a target estimated at rest is predicted to stay but for its acceleration."""
    P3 = np.diag([1 / 16, 1 / 9, 1 / 4])
    vT, aT = np.array([2.0, 0.0, 0.0]), np.array([0.0, 0.1, 0.0])
    r = float(reach_m(P3, vT, aT, 0.3, 6.0))
    assert r == pytest.approx(4.0 + 2.3 * 6.0)  # a turn, not a speed-up
    assert float(reach_m(P3, vT, np.array([0.5, 0.1, 0.0]), 0.3, 6.0)) == pytest.approx(4.0 + 2.3 * 6.0 + 0.25 * 36)
    assert float(reach_m(P3, vT, np.array([-0.5, 0.0, 0.0]), 0.3, 6.0)) == pytest.approx(r)  # slowing: no credit
    assert float(reach_m(P3, np.array([0.2, 0.0, 0.0]), np.zeros(3), 0.3, 6.0)) == pytest.approx(4.0 + 1.2)
    assert float(reach_m(P3, np.zeros(3), np.array([0.0, 0.2, 0.0]), 0.3, 6.0)) == pytest.approx(4.0 + 3.6)
    rng = np.random.default_rng(0)
    dt = 0.05
    for a_along in (0.0, 0.4):
        acc = np.array([a_along, 0.1, 0.0])
        r = float(reach_m(P3, vT, acc, 0.3, 6.0))
        for _ in range(200):
            u = rng.normal(size=3)
            x = r * u / np.linalg.norm(u)  # a point at the reach, target starting at the origin
            # a path that turns at random, its speed anywhere up to the bound
            heading = rng.normal(size=3)
            p, path = np.zeros(3), []
            for k in range(int(6.0 / dt)):
                heading += rng.normal(size=3) * 0.5
                speed = (2.3 + a_along * k * dt) * rng.uniform(0.8, 1.0)
                p = p + speed * dt * heading / np.linalg.norm(heading)
                path.append(p.copy())
            assert np.all(ellipsoidal_distance(x - np.array(path), P3) > 1.0)


def test_takeoff_gate_opens_for_a_circling_target_once_it_is_on_the_far_side() -> None:
    """The quickstart geometry with a 16 m climb (15 s): a target on a 15 m circle at 1.5 m/s
    passes 7 m from the spots; the gate is closed while it is near them and opens on the far side
    (the old bound, with the circle's centripetal acceleration taken as a speed-up, never did)."""
    P2 = np.eye(2) * 0.04
    spots = np.array([[-6.0, -22.0], [-2.0, -22.0], [2.0, -22.0], [6.0, -22.0]])
    horizon = takeoff_horizon_s(np.full(4, 16.4))
    th = np.linspace(0.0, 2 * np.pi, 361)
    pos = 15.0 * np.stack([np.cos(th), np.sin(th)], axis=-1)
    vel = 1.5 * np.stack([-np.sin(th), np.cos(th)], axis=-1)
    acc = -0.01 * pos  # centripetal: -ω² x
    clear = takeoff_clear(P2, spots, pos, vel, acc, 0.2, horizon)
    assert clear.any() and not clear.all()
    assert not clear[np.argmin(np.abs(th - 1.5 * np.pi))]  # nearest the spots: closed
    assert clear[np.argmin(np.abs(th - 0.5 * np.pi))]  # the far side: open
    # and it matches reach_m spot by spot
    k = 90
    d = np.linalg.norm(spots - pos[k], axis=-1)
    assert clear[k] == bool(np.all(d >= reach_m(P2, vel[k], acc[k], 0.2, horizon)))


def test_egress_moves_away_from_the_target_until_it_cannot_reach_the_landing_spot() -> None:
    cfg = ControllerConfig(params=PARAMS, closing_rate_s=2.0, b_v=0.2, b_a=0.2, max_speed_m_s=5.0)
    vT = np.array([1.5, 0.0])
    x = np.array([[6.0, 0.0], [0.0, -4.0], [40.0, 0.0]])
    tgt = TargetEstimate(ZERO, vT, ZERO)
    horizon = np.full(3, 8.0)
    sp, ok, clear = egress_step(cfg, Measured(x, np.zeros((3, 2))), tgt, 2.0, horizon)
    assert ok.all()
    w = sp.vel_m_s - vT  # relative to the target: outward along the normal Pz at 2 m/s
    n = x @ P.T
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    np.testing.assert_allclose(w[:2], 2.0 * n[:2], atol=1e-12)
    assert clear.tolist() == [False, False, True]  # 40 m > 4 + 1.7·8 = 17.6 m
    # flown as a point mass that follows its setpoint: s only grows, and it ends clear
    pos, t_end = x[:2].copy(), 0.0
    pT = np.zeros(2)
    s_prev = ellipsoidal_distance(pos - pT, P)
    for _ in range(1000):
        sp, ok, clear = egress_step(cfg, Measured(pos, np.zeros((2, 2))), TargetEstimate(pT, vT, ZERO), 2.0,
                                    horizon[:2])  # fmt: skip
        if clear.all():
            break
        pos = pos + np.where(clear[:, None], 0.0, sp.vel_m_s) * 0.05
        pT = pT + vT * 0.05
        t_end += 0.05
        s_now = ellipsoidal_distance(pos - pT, P)
        assert np.all((s_now > s_prev) | clear)
        s_prev = s_now
    assert clear.all() and t_end < 30.0
    # a lost estimate: no egress setpoint (the caller holds)
    lost = TargetEstimate(ZERO, vT, ZERO, usable=np.array([False, True, True]))
    sp, ok, _ = egress_step(cfg, Measured(x, np.zeros((3, 2))), lost, 2.0, horizon)
    assert ok.tolist() == [False, True, True] and np.all(sp.vel_m_s[0] == 0.0)
