"""Control cascade of sitl_stub (eq. 15-21 + PX4-like offboard tracking), both airframes.

Bounds for the 1 m/s velocity step, and why:

- time to 50 % ≤ 0.8 s. The velocity loop is PX4's (MPC_XY_VEL_P_ACC = 1.8 /s): a first-order
  response with a 0.56 s time constant reaches 50 % after 0.39 s; the attitude loop and the
  motor lag add roughly 2ζ/ω_n + τ_m ≈ 0.1-0.2 s. PX4 SIH with the same gains measured 50 % of a
  2 m/s step in 0.55 s (docs/px4.md); 0.8 s is that figure with 45 % margin.
- 10-90 % rise time ≤ 2.0 s: 2.2/K_v = 1.22 s for the first-order part plus the inner-loop lag
  and the slower integrator/drag mode. (PX4 SIH needs 5-11 s to 90 % because its drag of
  1 N s/m on 1 kg is fought by a slow integrator; our airframes have 0.12-0.31 /s of drag.)
- overshoot ≤ 10 %: the P-I zero at K_i/K_p = 0.22 /s winds the integrator to ≈ 0.2 m/s² during
  the rise while the drag needs 0.12-0.31 m/s², so the F450 (least drag) overshoots ≈ 5 %.
- steady-state error ≤ 0.03 m/s (mean over 8-10 s): the integrator removes the drag bias.
- altitude held by a z position setpoint beside the x-y velocity: within 5 cm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from swarmgcs.scenario.airframe import STANDARD_GRAVITY_M_S2, load_airframe
from swarmgcs.scenario.control import (
    ControlGains,
    Setpoints,
    TrackingLimits,
    attitude_torque,
    desired_attitude,
    eq19_attitude,
    limit_thrust_vector,
    mix,
)
from swarmgcs.scenario.dynamics import STATE_SIZE, QuadParams, derivative_packed, euler_rates
from swarmgcs.scenario.fleet import Fleet

AIRFRAMES = ["crazyflie2", "f450"]
NAN = float("nan")
Z0 = -5.0
SINE_AMP_M_S = 1.0
SINE_W_RAD_S = 2.0 * math.pi / 4.0
HOLD_OFFSET = np.array([2.0, 1.0, -1.0])  # relative to the spawn point


@dataclass
class Run:
    t: np.ndarray  # (K,)
    pos: np.ndarray  # (K, N, 3) relative to each spawn
    vel: np.ndarray  # (K, N, 3)
    euler: np.ndarray  # (K, N, 3)


@pytest.fixture(scope="module", params=AIRFRAMES)
def scenario(request: pytest.FixtureRequest) -> Run:
    """Five vehicles of one airframe flown together for 12 s (the Fleet is vectorised):

    0: velocity step 1 m/s north, z position held; 1: sinusoidal velocity, velocity only;
    2: the same with the acceleration feed-forward; 3: position step to HOLD_OFFSET, then hold;
    4: yaw step to 90° while holding position.
    """
    af = load_airframe(request.param)
    spawn = np.array([[10.0 * i, 0.0, Z0] for i in range(5)])
    fleet = Fleet(af, spawn)
    ts, ps, vs, es = [], [], [], []
    dt = 0.01
    for _ in range(1200):
        t = fleet.t_s
        v = SINE_AMP_M_S * math.sin(SINE_W_RAD_S * t)
        a = SINE_AMP_M_S * SINE_W_RAD_S * math.cos(SINE_W_RAD_S * t)
        fleet.set_setpoint(0, pos_ned_m=[NAN, NAN, Z0], vel_ned_m_s=[1.0, 0.0, NAN])
        fleet.set_setpoint(1, pos_ned_m=[NAN, NAN, Z0], vel_ned_m_s=[v, 0.0, NAN])
        fleet.set_setpoint(2, pos_ned_m=[NAN, NAN, Z0], vel_ned_m_s=[v, 0.0, NAN], acc_ned_m_s2=[a, 0.0, NAN])
        fleet.set_setpoint(3, pos_ned_m=spawn[3] + HOLD_OFFSET)
        fleet.set_setpoint(4, pos_ned_m=spawn[4], yaw_rad=math.pi / 2)
        fleet.step(dt)
        ts.append(fleet.t_s)
        ps.append(fleet.pos_ned_m - spawn)
        vs.append(fleet.vel_ned_m_s.copy())
        es.append(fleet.euler_rad.copy())
    return Run(np.asarray(ts), np.asarray(ps), np.asarray(vs), np.asarray(es))


def _first_time(t: np.ndarray, y: np.ndarray, level: float) -> float:
    idx = np.flatnonzero(y >= level)
    assert idx.size, f"never reached {level}"
    return float(t[idx[0]])


def test_velocity_step_1m_s(scenario: Run) -> None:
    t, vx = scenario.t, scenario.vel[:, 0, 0]
    t10, t50, t90 = (_first_time(t, vx, q) for q in (0.1, 0.5, 0.9))
    overshoot = vx.max() - 1.0
    steady = vx[(t >= 8.0) & (t <= 10.0)].mean()
    assert t50 <= 0.8, t50
    assert t90 - t10 <= 2.0, (t10, t90)
    assert overshoot <= 0.10, overshoot
    assert abs(steady - 1.0) <= 0.03, steady
    assert np.abs(scenario.pos[:, 0, 2]).max() <= 0.05  # altitude held by the z position setpoint
    assert np.abs(scenario.vel[:, 0, 1]).max() <= 0.02  # no cross-axis motion


def test_position_hold_within_5cm(scenario: Run) -> None:
    t = scenario.t
    err = np.linalg.norm(scenario.pos[:, 3, :] - HOLD_OFFSET, axis=1)
    assert err[0] > 2.0  # it did have to move
    assert err[t >= 7.0].max() <= 0.05
    err_yaw = np.linalg.norm(scenario.pos[:, 4, :], axis=1)
    assert err_yaw.max() <= 0.05  # holding position through a 90° yaw step


def test_yaw_step_tracked(scenario: Run) -> None:
    yaw = scenario.euler[:, 4, 2]
    t = scenario.t
    assert abs(yaw[t >= 3.0] - math.pi / 2).max() <= math.radians(2.0)
    assert yaw.max() <= math.pi / 2 + math.radians(5.0)  # ≤ 5° overshoot


def test_acceleration_feedforward_reduces_lag(scenario: Run) -> None:
    t = scenario.t
    ref = SINE_AMP_M_S * np.sin(SINE_W_RAD_S * t)
    win = t >= 4.0
    rms_v = np.sqrt(np.mean((scenario.vel[win, 1, 0] - ref[win]) ** 2))
    rms_va = np.sqrt(np.mean((scenario.vel[win, 2, 0] - ref[win]) ** 2))
    assert rms_va < 0.5 * rms_v, (rms_v, rms_va)

    def lag_s(v: np.ndarray) -> float:
        lags = np.arange(0, 80)  # 0..0.8 s in 10 ms
        err = [np.mean((v[win][k:] - ref[win][: len(ref[win]) - k]) ** 2) for k in lags]
        return float(lags[int(np.argmin(err))] * 0.01)

    assert lag_s(scenario.vel[:, 1, 0]) >= 0.2
    assert lag_s(scenario.vel[:, 2, 0]) <= 0.5 * lag_s(scenario.vel[:, 1, 0])


@pytest.mark.parametrize("name", AIRFRAMES)
def test_offboard_setpoint_semantics(name: str) -> None:
    """Acceleration only, mixed axes, yaw rate, nothing finite, limits changed at runtime."""
    af = load_airframe(name)
    fleet = Fleet(af, np.array([[0.0, 0.0, -20.0], [20.0, 0.0, -20.0], [40.0, 0.0, -20.0]]))
    fleet.limits.tilt_max_rad = math.radians(20.0)
    fleet.limits.xy_vel_max_m_s = 3.0
    fleet.set_setpoint(0, pos_ned_m=[NAN, NAN, -20.0], acc_ned_m_s2=[1.0, 0.0, NAN])  # acc only in x-y
    fleet.set_setpoint(1, pos_ned_m=[NAN, NAN, -20.0], vel_ned_m_s=[10.0, 10.0, NAN])  # above the limit
    fleet.set_setpoint(2, pos_ned_m=[NAN, NAN, -20.0], acc_ned_m_s2=[50.0, 0.0, NAN], yaw_rate_rad_s=0.5)
    max_tilt = 0.0
    max_dz = 0.0
    yaws = []
    for _ in range(300):
        fleet.step(0.01)
        e = fleet.euler_rad
        max_tilt = max(max_tilt, float(np.arccos(np.cos(e[2, 0]) * np.cos(e[2, 1]))))
        max_dz = max(max_dz, float(np.abs(fleet.pos_ned_m[:, 2] + 20.0).max()))
        yaws.append(e[2, 2])
    # acceleration-only is open loop: 1 m/s² against the linear drag D for 3 s gives
    # v = (a m / D)(1 - exp(-D t / m)), a little less for the attitude response time
    tau_drag = af.mass_kg / af.drag_N_s_m[0]
    v_expected = 1.0 * tau_drag * (1.0 - math.exp(-3.0 / tau_drag))
    assert 0.9 * v_expected <= fleet.vel_ned_m_s[0, 0] <= 1.01 * v_expected
    # velocity limit MPC_XY_VEL_MAX = 3 m/s, applied to the horizontal norm (setpoint: 14 m/s)
    assert 2.7 <= np.hypot(*fleet.vel_ned_m_s[1, :2]) <= 3.1  # limit on the setpoint: small overshoot
    assert fleet.vel_ned_m_s[1, 0] == pytest.approx(fleet.vel_ned_m_s[1, 1], rel=0.02)  # direction kept
    # tilt limit and altitude priority, yaw rate tracked while tilted
    assert max_tilt <= math.radians(20.5)
    assert max_dz <= 0.1
    yaw_rate = np.diff(np.unwrap(yaws))[-100:].mean() / 0.01
    assert yaw_rate == pytest.approx(0.5, abs=0.02)
    # nothing finite: every axis holds zero velocity
    for i in range(3):
        fleet.set_setpoint(i)
    fleet.step(10.0)
    assert np.abs(fleet.vel_ned_m_s).max() <= 0.1


def test_use_pd_eq20_false_flies_acceleration_open_loop() -> None:
    """Without the PD of eq. 20, x-y axes carrying an acceleration ignore position/velocity."""
    af = load_airframe("crazyflie2")
    with_pd = Fleet(af, np.array([[0.0, 0.0, -5.0]]))
    no_pd = Fleet(af, np.array([[0.0, 0.0, -5.0]]), use_pd_eq20=False)
    for f in (with_pd, no_pd):
        f.set_setpoint(0, pos_ned_m=[0.0, 0.0, -5.0], vel_ned_m_s=[0.0, 0.0, 0.0], acc_ned_m_s2=[0.5, 0.0, 0.0])
        f.step(2.0)
    assert abs(with_pd.pos_ned_m[0, 0]) < 0.3  # position loop fights the feed-forward
    assert no_pd.pos_ned_m[0, 0] > 0.6  # ≈ a t²/2 = 1 m minus the attitude lag
    assert abs(no_pd.pos_ned_m[0, 2] + 5.0) < 0.02  # altitude loop still active


# --- pure-function checks of eq. 15-21 ---------------------------------------------------------


@pytest.mark.parametrize("name", AIRFRAMES)
def test_attitude_law_linearises_rotational_dynamics(name: str) -> None:
    """Eq. 16-18 + mixer eq. 21 into eq. 8: the body angular acceleration equals u^pd exactly
    (coupling Ω × IΩ and rotor gyroscopics cancelled), away from rotor saturation."""
    af = load_airframe(name)
    p = QuadParams.from_airframe(af)
    gains = ControlGains.from_airframe(af)
    rng = np.random.default_rng(2)
    n = 20
    eul = rng.uniform(-0.2, 0.2, (n, 3))
    omg = rng.uniform(-1.0, 1.0, (n, 3))
    rot = np.full((n, 4), p.hover_rotor_speed_rad_s) * rng.uniform(0.95, 1.05, (n, 4))
    eul_d = eul + rng.uniform(-0.02, 0.02, (n, 3))
    rate_d = np.zeros((n, 3))
    thrust = np.full(n, af.mass_kg * STANDARD_GRAVITY_M_S2)
    for _ in range(5):  # the rotors' own momentum h enters the torque: iterate to a fixed point
        tau = attitude_torque(eul, omg, rot, eul_d, rate_d, p, gains)
        rot = mix(thrust, tau, p)
    x = np.zeros((n, STATE_SIZE))
    x[:, 6:9] = eul
    x[:, 9:12] = omg
    x[:, 12:16] = rot  # rotors spinning at the commanded speeds
    omega_dot = derivative_packed(x, rot, p)[:, 9:12]
    err = eul_d - eul
    u_pd = gains.att_kp_per_s2 * err + gains.att_kd_per_s * (rate_d - euler_rates(eul, omg))
    np.testing.assert_allclose(omega_dot, u_pd, rtol=1e-6, atol=1e-6 * np.abs(u_pd).max())


def test_desired_attitude_reduces_to_eq19_for_small_angles() -> None:
    g = STANDARD_GRAVITY_M_S2
    rng = np.random.default_rng(3)
    a = rng.uniform(-0.05, 0.05, (50, 2))
    yaw = rng.uniform(-math.pi, math.pi, 50)
    t_vec = np.column_stack([-a[:, 0], -a[:, 1], np.full(50, g)])
    roll, pitch = desired_attitude(t_vec, yaw)
    roll19, pitch19 = eq19_attitude(a[:, 0], a[:, 1], yaw, g)
    np.testing.assert_allclose(roll, roll19, atol=1e-6)
    np.testing.assert_allclose(pitch, pitch19, atol=1e-6)
    # signs in NED/FRD: accelerate north -> nose down; east -> right wing down
    r, pch = desired_attitude(np.array([[-1.0, 0.0, g], [0.0, -1.0, g]]), np.zeros(2))
    assert pch[0] < 0 and abs(r[0]) < 1e-12
    assert r[1] > 0 and abs(pch[1]) < 1e-12


def test_thrust_vector_limits_priorities() -> None:
    af = load_airframe("crazyflie2")
    p = QuadParams.from_airframe(af)
    gains = ControlGains.from_airframe(af)
    lim = TrackingLimits()
    acc = np.array([[30.0, 0.0, 0.0], [3.0, 0.0, -20.0], [0.0, 0.0, 30.0]])
    t, sat_xy, sat_z = limit_thrust_vector(acc, p, gains, lim)
    g = p.gravity_m_s2
    t_max = gains.thrust_max_N / p.mass_kg
    norms = np.linalg.norm(t, axis=1)
    assert (norms <= t_max + 1e-9).all()
    # 0: level flight keeps its vertical thrust g, horizontal cut by the budget (T/W 1.33 < 1/cos 45°)
    assert t[0, 2] == pytest.approx(g)
    assert norms[0] == pytest.approx(t_max)
    # 1: climb demand saturates vertical thrust first, nothing left for the horizontal
    assert t[1, 2] == pytest.approx(t_max) and abs(t[1, 0]) < 1e-9 and sat_xy[1] and sat_z[1]
    # 2: descent demand: thrust floor keeps the body axis pointing down
    assert t[2, 2] == pytest.approx(gains.thrust_min_N / p.mass_kg) and sat_z[2]


def test_setpoints_empty_is_all_nan() -> None:
    sp = Setpoints.empty(3)
    assert np.isnan(sp.pos_ned_m).all() and np.isnan(sp.yaw_rate_rad_s).all()


@pytest.mark.parametrize("airframe", AIRFRAMES)
def test_velocity_step_2m_s_reaches_half_when_px4_sih_does(airframe: str) -> None:
    """PX4 v1.16 SIH, a velocity-only offboard setpoint of 2 m/s from hover: 50 % in about 0.55 s
    (docs/px4.md). The stub's cascade has PX4's gains: the same within 0.1 s of sim time
    (``python benchmarks/velocity_step.py`` prints the whole response beside SIH's)."""
    fleet = Fleet(load_airframe(airframe), np.array([[0.0, 0.0, -10.0]]))
    t_half = None
    for _ in range(200):
        fleet.set_setpoint(0, vel_ned_m_s=[2.0, 0.0, 0.0])
        fleet.step(0.01)
        if fleet.vel_ned_m_s[0, 0] >= 1.0:
            t_half = fleet.t_s
            break
    assert t_half is not None
    assert abs(t_half - 0.55) <= 0.1, t_half
