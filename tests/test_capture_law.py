"""Properties of the capture law (paper eq. 4-7)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from swarmgcs.capture import (
    CaptureParams,
    balance_level,
    barrier_term,
    containment_margin,
    ellipsoidal_distance,
    interaction_from_offsets,
    interaction_term,
    repulsion_force,
    repulsion_magnitude,
    semi_axes_m,
)
from swarmgcs.capture.law import capture_control, closing_speed_guard  # the law itself, under test

P3 = np.diag([1 / 16, 1 / 9, 1 / 4])
P2 = np.diag([1 / 36, 1 / 36])

finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)
anyfinite = st.floats(allow_nan=False, allow_infinity=False)
alphas = st.floats(min_value=0.5, max_value=50.0)
kinds = st.sampled_from(["quadratic", "linear"])


@st.composite
def spd(draw: st.DrawFn, d: int) -> np.ndarray:
    a = draw(arrays(float, (d, d), elements=st.floats(-2, 2)))
    return a @ a.T + draw(st.floats(0.01, 1.0)) * np.eye(d)


@given(alpha=alphas, direction=arrays(float, 3, elements=st.floats(-1, 1)), P=spd(3))
@settings(max_examples=200, deadline=None)
def test_single_agent_balances_on_s_star(alpha: float, direction: np.ndarray, P: np.ndarray) -> None:
    """With no neighbours, a static target and v = 0, u = 0 exactly on s* = 1 + 1/α, and the
    net radial force points inward outside it and outward inside it."""
    if np.linalg.norm(direction) < 1e-3:
        direction = np.array([1.0, 0.0, 0.0])
    params = CaptureParams(P=P, alpha=alpha, beta=0.0, gamma=10.0)
    s_star = balance_level(alpha)
    zero = np.zeros((1, 3))

    def u_at(level: float) -> np.ndarray:
        z = direction / np.sqrt(direction @ P @ direction) * np.sqrt(level)
        return capture_control(z[None], zero, np.zeros(3), zero, zero, params)[0]

    assert np.allclose(u_at(s_star), 0.0, atol=1e-9 * (1 + alpha))
    normal = P @ direction
    assert u_at(s_star * 1.05 + 0.01) @ normal < 0  # outside the balance: pulled in
    assert u_at(1.0 + 0.5 * (s_star - 1.0)) @ normal > 0  # between s = 1 and s*: pushed out


def test_balance_in_simulation_single_agent() -> None:
    """Integrating one double integrator from far away settles on s*."""
    params = CaptureParams(P=P3, alpha=11.57, beta=0.0, gamma=10.0)
    x = np.array([[10.0, 5.0, 3.0]])
    v = np.zeros((1, 3))
    zero = np.zeros((1, 3))
    dt = 0.002
    for _ in range(int(30 / dt)):
        u = capture_control(x, v, np.zeros(3), zero, zero, params)
        v = v + u * dt
        x = x + v * dt
    assert abs(float(ellipsoidal_distance(x, P3)[0]) - balance_level(11.57)) < 1e-4


@given(
    z=arrays(float, 3, elements=finite),
    eps=st.floats(1e-6, 0.4),
)
@settings(max_examples=300, deadline=None)
def test_barrier_pushes_outward_and_is_finite(z: np.ndarray, eps: float) -> None:
    b = barrier_term(z[None], P3, eps)[0]
    assert np.all(np.isfinite(b))
    Pz = P3 @ z
    if np.linalg.norm(Pz) > 1e-9:
        assert b @ Pz > 0  # along the outward normal, also for s <= 1
        assert np.linalg.norm(b) <= np.linalg.norm(Pz) / eps * (1 + 1e-9)
    else:
        assert np.linalg.norm(b) > 0  # at the centre: a bounded push along +x


@given(y=arrays(float, (5, 3), elements=finite), kind=kinds, sigma=st.floats(0.01, 100), r_v=st.floats(0.01, 50))
@settings(max_examples=300, deadline=None)
def test_repulsion_bounded_and_zero_beyond_range(y: np.ndarray, kind: str, sigma: float, r_v: float) -> None:
    f = repulsion_force(y, kind, sigma, r_v)  # type: ignore[arg-type]
    r = np.linalg.norm(y, axis=-1)
    mag = np.linalg.norm(f, axis=-1)
    assert np.all(np.isfinite(f))
    assert np.all(mag <= sigma * (1 + 1e-12))  # eq. 6: g(r)·r <= σ
    assert np.all(mag[r >= r_v] == 0.0)  # eq. 7
    inside = (r > 0) & (r < r_v)
    # repulsive: along +y (away from the neighbour)
    assert np.all(np.einsum("ij,ij->i", f[inside], y[inside]) > 0)


@given(kind=kinds)
def test_repulsion_monotone_decreasing(kind: str) -> None:
    r = np.linspace(0.0, 3.0, 301)
    m = repulsion_magnitude(r, kind, 2.0, 2.0)  # type: ignore[arg-type]
    assert np.all(np.diff(m) <= 0)
    assert m[0] == 2.0 and m[-1] == 0.0


@given(
    pos=arrays(float, (4, 3), elements=finite),
    vel=arrays(float, (4, 3), elements=finite),
    tgt=arrays(float, 3, elements=finite),
    vhat=arrays(float, (4, 3), elements=finite),
    ahat=arrays(float, (4, 3), elements=finite),
    alpha=alphas,
    kind=kinds,
)
@settings(max_examples=300, deadline=None)
def test_law_finite_everywhere(
    pos: np.ndarray, vel: np.ndarray, tgt: np.ndarray, vhat: np.ndarray, ahat: np.ndarray, alpha: float, kind: str
) -> None:
    params = CaptureParams(P=P3, alpha=alpha, repulsion_kind=kind, r_v_m=3.0)  # type: ignore[arg-type]
    u = capture_control(pos, vel, tgt, vhat, ahat, params)
    assert u.shape == (4, 3)
    assert np.all(np.isfinite(u))


@given(
    pos=arrays(float, (3, 3), elements=anyfinite),
    vel=arrays(float, (3, 3), elements=anyfinite),
)
@settings(max_examples=200, deadline=None)
def test_law_finite_for_extreme_inputs(pos: np.ndarray, vel: np.ndarray) -> None:
    """Any finite float (up to ±1.8e308) gives a finite output (inputs are clipped first)."""
    params = CaptureParams(P=P3)
    u = capture_control(pos, vel, np.zeros(3), vel, vel, params)
    assert np.all(np.isfinite(u))


def test_law_inside_distancing_pushes_out_not_nan() -> None:
    params = CaptureParams(P=P3)
    zero = np.zeros((3, 3))
    pos = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [4.0, 0.0, 0.0]])  # s = 0, 1/16, exactly 1
    u = capture_control(pos, zero, np.zeros(3), zero, zero, CaptureParams(P=P3, beta=0.0))
    assert np.all(np.isfinite(u))
    assert u[1, 0] > 0 and u[2, 0] > 0 and np.linalg.norm(u[0]) > 0
    del params


def test_law_matches_eq4_term_by_term() -> None:
    rng = np.random.default_rng(3)
    x = rng.normal(size=(3, 3)) * 6
    v = rng.normal(size=(3, 3))
    vh = rng.normal(size=(3, 3))
    ah = rng.normal(size=(3, 3))
    xT = np.array([0.5, -0.3, 0.2])
    p = CaptureParams(P=P3, alpha=11.57, beta=2.0, gamma=10.0, mass_kg=1.3, r_v_m=20.0, sigma=1.5)
    u = capture_control(x, v, xT, vh, ah, p)
    for i in range(3):
        z = x[i] - xT
        s = z @ P3 @ z
        h = np.zeros(3)
        for j in range(3):
            if j != i:
                y = x[i] - x[j]
                r = np.linalg.norm(y)
                h += 1.5 * max(1 - r / 20.0, 0.0) ** 2 / r * y
        expect = -11.57 * P3 @ z + 2.0 * h + P3 @ z / (s - 1) - 10.0 * (v[i] - vh[i]) + 1.3 * ah[i]
        assert np.allclose(u[i], expect, rtol=1e-12, atol=1e-12)


def test_interaction_batched_and_from_offsets_agree() -> None:
    rng = np.random.default_rng(1)
    pos = rng.normal(size=(2, 5, 2)) * 2  # two runs of five agents in d = 2
    h = interaction_term(pos, "linear", 1.0, 3.0)
    for r in range(2):
        offsets = pos[r][:, None, :] - pos[r][None, :, :]
        valid = ~np.eye(5, dtype=bool)
        h2 = interaction_from_offsets(offsets, valid, "linear", 1.0, 3.0)
        assert np.allclose(h[r], h2)
    mask = np.zeros((5, 5), dtype=bool)
    assert np.allclose(interaction_term(pos[0], "linear", 1.0, 3.0, mask), 0.0)


@given(
    z=arrays(float, 3, elements=st.floats(-20, 20)),
    w=arrays(float, 3, elements=st.floats(-20, 20)),
    rate=st.floats(0.1, 10.0),
)
@settings(max_examples=300, deadline=None)
def test_closing_guard_limits_only_the_inward_normal(z: np.ndarray, w: np.ndarray, rate: float) -> None:
    w2, active = closing_speed_guard(z[None], w[None], P3, rate)
    n = P3 @ z
    nn = np.linalg.norm(n)
    if nn < 1e-9:
        return
    n = n / nn
    s = z @ P3 @ z
    dist = (s - 1.0) / (2 * nn)  # signed distance: inside (s < 1) the guard pushes outward
    assert w2[0] @ n >= -rate * dist - 1e-9
    tangential = w - (w @ n) * n
    assert np.allclose(w2[0] - (w2[0] @ n) * n, tangential, atol=1e-9)
    if not active[0]:
        assert np.array_equal(w2[0], w)


@given(
    z=arrays(float, 3, elements=st.floats(-20, 20)),
    w=arrays(float, 3, elements=st.floats(-20, 20)),
    w_meas=arrays(float, 3, elements=st.floats(-20, 20)),
    rate=st.floats(0.1, 10.0),
    lag=st.floats(0.0, 2.0),
    gain=st.floats(0.0, 3.0),
)
@settings(max_examples=300, deadline=None)
def test_damped_guard_only_adds_outward_normal_speed_to_the_command_only_guard(
    z: np.ndarray, w: np.ndarray, w_meas: np.ndarray, rate: float, lag: float, gain: float
) -> None:
    """The damped barrier (measured closing speed, lag, gain) never asks for less outward speed
    than the command-only guard, changes nothing tangentially, and is the command-only guard at
    lag 0 or without a measurement."""
    base, base_on = closing_speed_guard(z[None], w[None], P3, rate, 0.2, 0.1)
    w2, on = closing_speed_guard(z[None], w[None], P3, rate, 0.2, 0.1, w_meas=w_meas[None], lag_s=lag, lag_gain=gain)
    n = P3 @ z
    nn = np.linalg.norm(n)
    if nn < 1e-9:
        return
    n = n / nn
    assert w2[0] @ n >= base[0] @ n - 1e-9
    assert np.allclose(w2[0] - (w2[0] @ n) * n, w - (w @ n) * n, atol=1e-9)
    assert not (base_on[0] and not on[0])
    assert np.isfinite(w2).all()
    same, _ = closing_speed_guard(z[None], w[None], P3, rate, 0.2, 0.1, w_meas=w_meas[None], lag_s=0.0, lag_gain=gain)
    assert np.array_equal(same, base)


def _lagged_plant(lag_s: float, gain: float, shortfall_m_s2: float, tau_s: float = 0.8) -> np.ndarray:
    """A vehicle that follows its velocity setpoint with a first-order lag τ = 0.8 s (PX4 SIH: 50 %
    of a step in 0.55 s) and a steady inward shortfall, under the guard alone (rate 0.5 s⁻¹, so
    rate·τ = 0.4 > 1/4; margin 0.3 m) while the command keeps closing at 1 m/s. Returns s(t)."""
    P = np.diag([0.04, 0.04])  # a 5 m circle, as config/missions/px4_sitl.toml
    x, v = np.array([[0.0, -7.0]]), np.array([[0.0, 1.0]])  # closing at 1 m/s, 2 m out
    dt, out = 0.005, []
    for _ in range(int(20.0 / dt)):
        w, _ = closing_speed_guard(x, np.array([[0.0, 1.0]]), P, 0.5, 0.3, 0.0, w_meas=v, lag_s=lag_s,
                                   lag_gain=gain)  # fmt: skip
        v = v + ((w - v) / tau_s + np.array([[0.0, shortfall_m_s2]])) * dt
        x = x + v * dt
        out.append(float(ellipsoidal_distance(x, P)[0]))
    return np.array(out)


def test_damped_guard_keeps_a_lagging_vehicle_out_where_the_command_only_guard_lets_it_through() -> None:
    # a pure lag: the command-only loop τ·d'' + d' + rate·d = 0 rings (dips below where it ends)
    s_cmd = _lagged_plant(0.0, 0.0, 0.0)
    assert s_cmd.min() < s_cmd[-1] - 0.005
    s_damped = _lagged_plant(0.8, 1.0, 0.0)
    assert s_damped.min() >= s_damped[-1] - 1e-6  # real roots: it never comes back up
    # a steady shortfall of 0.16 m/s (0.2 m/s² × τ): through s = 1 before, outside after
    assert _lagged_plant(0.0, 0.0, 0.2).min() < 1.0
    s_fix = _lagged_plant(0.8, 1.0, 0.2)
    assert s_fix.min() > 1.0
    assert s_fix.min() >= s_fix[-1] - 1e-6


def test_ellipsoid_metrics() -> None:
    assert np.allclose(sorted(semi_axes_m(P3)), [2.0, 3.0, 4.0])
    assert np.allclose(semi_axes_m(P2, 2.25), [9.0, 9.0])
    m = containment_margin(P3, 11.57, 10.0, 1.0, 1.5, 0.0, 0.0)
    assert m.s_outer == m.s_inner == balance_level(11.57)
    m2 = containment_margin(P3, 11.57, 10.0, 1.0, 1.5, 0.1, 0.1)
    assert 1.0 < m2.s_inner < balance_level(11.57) < m2.s_outer
    # the outer level balances the disturbance
    lam = np.linalg.eigvalsh(P3).min()
    assert np.isclose(np.sqrt(lam * m2.s_outer) * (11.57 - 1 / (m2.s_outer - 1)), m2.disturbance_N)


def test_sparse_interaction_matches_dense() -> None:
    rng = np.random.default_rng(5)
    pos = rng.uniform(-10, 10, size=(200, 3))
    sparse = interaction_term(pos, "quadratic", 1.0, 2.5)
    dense = interaction_term(pos, "quadratic", 1.0, 2.5, neighbor_mask=np.ones((200, 200), dtype=bool))
    assert np.allclose(sparse, dense, atol=1e-12)
