"""Physics of sitl_stub: airframe loading, eq. 8-14, mixer eq. 21, motor lag eq. 13, ground."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmgcs.scenario.airframe import (
    STANDARD_GRAVITY_M_S2,
    Airframe,
    AirframeError,
    airframe_search_dirs,
    load_airframe,
)
from swarmgcs.scenario.control import mix
from swarmgcs.scenario.dynamics import (
    ROT,
    STATE_SIZE,
    QuadParams,
    QuadState,
    allocation_matrix,
    derivative,
    euler_rates,
    paper_wrench,
    rk4_step,
    rotation_matrix,
    rotor_wrench,
    thrust_axis_ned,
)
from swarmgcs.scenario.fleet import Fleet, FleetEventKind

AIRFRAMES = ["crazyflie2", "f450"]
G = STANDARD_GRAVITY_M_S2
_PARAMS = {n: QuadParams.from_airframe(load_airframe(n)) for n in AIRFRAMES}


@pytest.fixture(scope="module", params=AIRFRAMES)
def airframe(request: pytest.FixtureRequest) -> Airframe:
    return load_airframe(request.param)


def _state(n: int, z: float = -10.0, rotor: float = 0.0) -> np.ndarray:
    x = np.zeros((n, STATE_SIZE))
    x[:, 2] = z
    x[:, ROT] = rotor
    return x


# --- airframe files ---------------------------------------------------------------------------


def test_airframes_load_with_physical_values(airframe: Airframe) -> None:
    assert airframe.source_file == f"{airframe.name}.toml"
    assert airframe.thrust_to_weight > 1.2  # can climb and manoeuvre
    assert airframe.hover_rotor_speed_rad_s < airframe.rotor_speed_max_rad_s
    Ixx, Iyy, Izz = airframe.inertia_kg_m2
    assert Izz > max(Ixx, Iyy)  # flat quadrotor
    assert Ixx + Iyy >= Izz  # triangle inequality of a rigid body


def test_crazyflie_uses_the_published_identification_set() -> None:
    cf = load_airframe("crazyflie2")
    assert cf.mass_kg == 0.027
    assert cf.arm_length_m == 0.046
    assert cf.k_f_N_s2 == pytest.approx(1.28192e-8)
    assert cf.kappa_m == pytest.approx(5.964552e-3, rel=1e-6)
    assert cf.configuration == "plus"
    f450 = load_airframe("f450")
    assert f450.mass_kg == 2.5
    assert f450.arm_length_m == 0.225


def test_airframes_are_shipped_as_package_data() -> None:
    """The fallback directory (swarmgcs/data -> ../config, installed as package data) has them."""
    fallback = airframe_search_dirs()[1]
    for name in AIRFRAMES:
        assert (fallback / f"{name}.toml").is_file()


def test_load_by_path_and_missing_name(tmp_path: Path) -> None:
    src = Path(__file__).resolve().parent.parent / "config" / "airframes" / "f450.toml"
    assert load_airframe(str(src)).name == "f450"
    with pytest.raises(AirframeError, match="nope"):
        load_airframe("nope")


_CF_TOML = Path(__file__).resolve().parent.parent / "config" / "airframes" / "crazyflie2.toml"


def _variant(tmp_path: Path, key: str | None, new_line: str) -> Path:
    """crazyflie2.toml with the line of ``key`` replaced by ``new_line`` (dropped when empty);
    with key None, ``new_line`` is added to the top-level table."""
    out: list[str] = []
    for ln in _CF_TOML.read_text().splitlines():
        if key is not None and re.match(rf"{re.escape(key)}\s*=", ln):
            if new_line:
                out.append(new_line)
            continue
        if key is None and ln.startswith("[gains]"):
            out.append(new_line)
        out.append(ln)
    path = tmp_path / "variant.toml"
    path.write_text("\n".join(out) + "\n")
    return path


@pytest.mark.parametrize(
    ("key", "new_line", "match"),
    [
        (None, "mass_lb = 0.06", r"variant\.toml: unknown key mass_lb"),
        ("mass_kg", "", r"variant\.toml: missing key mass_kg"),
        ("mass_kg", "mass_kg = -0.027", r"variant\.toml: mass_kg must be > 0"),
        ("mass_kg", "mass_kg = 0.0", r"variant\.toml: mass_kg must be > 0"),
        ("mass_kg", 'mass_kg = "light"', r"variant\.toml: mass_kg must be a number"),
        ("inertia_kg_m2", "inertia_kg_m2 = [1e-5, 0.0, 2e-5]", r"variant\.toml: inertia_kg_m2\[1\] must be > 0"),
        ("inertia_kg_m2", "inertia_kg_m2 = [1e-5, 2e-5]", r"inertia_kg_m2 must be a list of 3"),
        ("configuration", 'configuration = "h"', r"configuration must be one of plus, x"),
        ("rotor_speed_max_rad_s", "rotor_speed_max_rad_s = 100.0", r"rotor_speed_max_rad_s: .*cannot lift"),
        ("att_kp_per_s2", "", r"variant\.toml: missing key gains\.att_kp_per_s2"),
        ("vel_p_xy_per_s", "vel_p_xy_per_s = -1.0", r"variant\.toml: gains\.vel_p_xy_per_s must be > 0"),
        ("vel_d_z", "vel_d_z = 0.1\nvel_ff = 1.0", r"variant\.toml: unknown key gains\.vel_ff"),
    ],
    ids=[
        "unknown",
        "missing",
        "negative",
        "zero",
        "type",
        "vec-zero",
        "vec-len",
        "enum",
        "too-weak",
        "missing-gain",
        "negative-gain",
        "unknown-gain",
    ],
)
def test_airframe_errors_name_file_and_key(tmp_path: Path, key: str | None, new_line: str, match: str) -> None:
    with pytest.raises(AirframeError, match=match):
        load_airframe(str(_variant(tmp_path, key, new_line)))


def test_airframe_invalid_toml(tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    path.write_text("mass_kg = = 1\n")
    with pytest.raises(AirframeError, match=r"broken\.toml: invalid TOML"):
        load_airframe(str(path))


# --- eq. 8: hover and free fall ---------------------------------------------------------------


def test_hover_equilibrium_open_loop(airframe: Airframe) -> None:
    """ω_hover from m g = 4 k_F ω² is an equilibrium: zero derivative, < 1 cm drift in 10 s."""
    p = QuadParams.from_airframe(airframe)
    w_h = math.sqrt(airframe.mass_kg * G / (4.0 * airframe.k_f_N_s2))
    assert p.hover_rotor_speed_rad_s == pytest.approx(w_h)
    x = _state(1, rotor=w_h)
    cmd = np.full((1, 4), w_h)
    d = derivative(QuadState(x[:, 0:3], x[:, 3:6], x[:, 6:9], x[:, 9:12], x[:, 12:16]), cmd, p)
    np.testing.assert_allclose(d.acc_ned_m_s2, 0.0, atol=1e-12)
    np.testing.assert_allclose(d.omega_dot_body_rad_s2, 0.0, atol=1e-12)
    np.testing.assert_allclose(d.rotor_acc_rad_s2, 0.0, atol=1e-12)
    h = 1.0 / 500.0
    for _ in range(5000):
        x = rk4_step(x, cmd, p, h)
    assert np.linalg.norm(x[0, 0:3] - [0.0, 0.0, -10.0]) < 0.01


def test_hover_closed_loop_drift(airframe: Airframe) -> None:
    fleet = Fleet(airframe, np.array([[1.0, 2.0, -5.0]]))
    fleet.step(10.0)
    assert np.linalg.norm(fleet.pos_ned_m[0] - [1.0, 2.0, -5.0]) < 0.01
    np.testing.assert_allclose(fleet.rotor_speed_rad_s[0], airframe.hover_rotor_speed_rad_s, rtol=1e-3)
    np.testing.assert_allclose(fleet.thrust_N[0], airframe.mass_kg * G, rtol=1e-3)


def test_free_fall_matches_g_t2_over_2(airframe: Airframe) -> None:
    """Zero thrust, no drag: z_ned(t) = z0 + g t²/2 (NED: z grows downwards), x, y constant."""
    p = QuadParams.from_airframe(dataclasses.replace(airframe, drag_N_s_m=(0.0, 0.0, 0.0)))
    x = _state(3, z=-100.0)
    x[:, 0] = [0.0, 5.0, -3.0]
    cmd = np.zeros((3, 4))
    h = 1.0 / 500.0
    for _ in range(1000):
        x = rk4_step(x, cmd, p, h)
    t = 1000 * h
    np.testing.assert_allclose(x[:, 2], -100.0 + 0.5 * G * t * t, rtol=0, atol=1e-9)
    np.testing.assert_allclose(x[:, 5], G * t, atol=1e-9)
    np.testing.assert_allclose(x[:, 0], [0.0, 5.0, -3.0], atol=1e-12)


def test_drag_gives_terminal_velocity() -> None:
    af = load_airframe("f450")
    p = QuadParams.from_airframe(af)
    x = _state(1, z=-1e4)
    for _ in range(200):
        x = rk4_step(x, np.zeros((1, 4)), p, 0.5)
    assert x[0, 5] == pytest.approx(af.mass_kg * G / af.drag_N_s_m[2], rel=1e-3)


# --- eq. 9-12 and the mixer eq. 21 ------------------------------------------------------------


def test_allocation_is_eq9_eq11_in_frd() -> None:
    """For '+', A equals eq. 9-12 with the z-up -> FRD reflection (τθ, τψ change sign)."""
    l, kf, km = 0.046, 1.28192e-8, 7.64608e-11
    A = allocation_matrix("plus", l, kf, km)
    rng = np.random.default_rng(0)
    w = rng.uniform(0.0, 2600.0, size=(50, 4))
    paper = paper_wrench(w, l, kf, km)
    frd = (w * w) @ A.T
    np.testing.assert_allclose(frd, paper * [1.0, 1.0, -1.0, -1.0], rtol=1e-12, atol=1e-18)


@pytest.mark.parametrize("configuration", ["plus", "x"])
def test_mixer_inverts_eq9_eq11_exactly(airframe: Airframe, configuration: str) -> None:
    af = dataclasses.replace(airframe, configuration=configuration)  # type: ignore[arg-type]
    p = QuadParams.from_airframe(af)
    np.testing.assert_allclose(p.mixer @ p.allocation, np.eye(4), atol=1e-9)
    rng = np.random.default_rng(1)
    w_true = rng.uniform(0.4, 0.9, size=(200, 4)) * af.rotor_speed_max_rad_s
    wrench = rotor_wrench(w_true, p)
    w_back = mix(wrench[:, 0], wrench[:, 1:], p)
    np.testing.assert_allclose(w_back, w_true, rtol=1e-9)
    if configuration == "plus":
        paper = paper_wrench(w_back, af.arm_length_m, af.k_f_N_s2, af.k_m_N_m_s2)
        np.testing.assert_allclose(paper * [1.0, 1.0, -1.0, -1.0], wrench, rtol=1e-9, atol=1e-15)


def test_x_layout_torques_point_the_right_way() -> None:
    """X frame: rotors 1 (front-right) + 4 (back-right) up -> roll left (τx < 0), etc."""
    A = allocation_matrix("x", 0.225, 1e-5, 1.6e-7)
    t_front = A @ np.array([1.0, 1.0, 0.0, 0.0])
    t_right = A @ np.array([1.0, 0.0, 0.0, 1.0])
    assert t_front[2] > 0 and abs(t_front[1]) < 1e-18  # nose up
    assert t_right[1] < 0 and abs(t_right[2]) < 1e-18  # right side up = roll left
    assert np.isclose(t_front[2], 2e-5 * 0.225 / math.sqrt(2))


_finite_or_not = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.floats(min_value=-1e3, max_value=1e3),
)


@settings(max_examples=300, deadline=None)
@given(
    thrust=_finite_or_not,
    tx=_finite_or_not,
    ty=_finite_or_not,
    tz=_finite_or_not,
    name=st.sampled_from(AIRFRAMES),
)
def test_mixer_never_nan_and_within_limits(thrust: float, tx: float, ty: float, tz: float, name: str) -> None:
    p = _PARAMS[name]
    w = mix(np.array([thrust]), np.array([[tx, ty, tz]]), p)
    assert np.isfinite(w).all()
    assert (w >= p.rotor_speed_min_rad_s - 1e-9).all()
    assert (w <= p.rotor_speed_max_rad_s + 1e-9).all()


def test_mixer_gives_yaw_the_lowest_priority() -> None:
    """A yaw demand far beyond the rotors' authority is scaled down; thrust and roll are kept."""
    p = _PARAMS["crazyflie2"]
    thrust = np.array([0.027 * G])
    tau = np.array([[2e-4, 0.0, 1.0]])
    got = rotor_wrench(mix(thrust, tau, p), p)
    np.testing.assert_allclose(got[0, :3], [thrust[0], 2e-4, 0.0], rtol=1e-9, atol=1e-15)
    assert 0.0 < got[0, 3] < 1.0


def test_mixer_saturation_keeps_torque_when_possible() -> None:
    """Asking for full thrust plus a roll torque: the collective is reduced, the torque kept."""
    p = _PARAMS["crazyflie2"]
    tau = np.array([[1e-3, 0.0, 0.0]])
    w = mix(np.array([10.0 * p.thrust_max_N]), tau, p)
    got = rotor_wrench(w, p)
    assert got[0, 0] < p.thrust_max_N
    np.testing.assert_allclose(got[0, 1:], tau[0], rtol=1e-9, atol=1e-15)


# --- eq. 13: motor lag --------------------------------------------------------------------------


def test_motor_lag_reaches_63_percent_in_tau(airframe: Airframe) -> None:
    """ω̇ = (ω_des - ω)/τ_m (time constant τ_m = 1/"τ_m" of eq. 13): 1 - 1/e after τ_m."""
    p = QuadParams.from_airframe(airframe)
    x = _state(1, z=-100.0)
    target = 0.8 * airframe.rotor_speed_max_rad_s
    cmd = np.full((1, 4), target)
    steps = 50
    for _ in range(steps):
        x = rk4_step(x, cmd, p, airframe.tau_motor_s / steps)
    np.testing.assert_allclose(x[0, ROT] / target, 1.0 - math.exp(-1.0), rtol=1e-7)


# --- eq. 14: rotation -------------------------------------------------------------------------


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


_angle = st.floats(min_value=-math.pi, max_value=math.pi)


@settings(max_examples=200, deadline=None)
@given(phi=_angle, theta=st.floats(min_value=-1.5, max_value=1.5), psi=_angle)
def test_rotation_matrix_is_eq14(phi: float, theta: float, psi: float) -> None:
    R = rotation_matrix(np.array([[phi, theta, psi]]))[0]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(R, _rz(psi) @ _ry(theta) @ _rx(phi), atol=1e-12)
    np.testing.assert_allclose(thrust_axis_ned(np.array([[phi, theta, psi]]))[0], R[:, 2], atol=1e-12)


def test_rotation_conventions_in_ned() -> None:
    """Positive pitch raises the nose (body x gets an up = -z component); yaw 90° points east."""
    R = rotation_matrix(np.array([[0.0, 0.3, 0.0], [0.0, 0.0, math.pi / 2]]))
    assert R[0, 2, 0] < 0  # nose up
    np.testing.assert_allclose(R[1, :, 0], [0.0, 1.0, 0.0], atol=1e-12)  # nose east


def test_euler_rates_kinematics() -> None:
    e = np.array([[0.0, 0.0, 0.3], [0.2, 0.1, 0.0]])
    w = np.array([[0.0, 0.0, 0.5], [0.4, 0.0, 0.0]])
    rates = euler_rates(e, w)
    np.testing.assert_allclose(rates[0], [0.0, 0.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(rates[1], [0.4, 0.0, 0.0], atol=1e-12)  # body x rate = roll rate


def test_torque_free_rotation_conserves_angular_momentum() -> None:
    """Eq. 8 rotational part: with τ = 0 and rotors stopped, |I Ω| and energy are conserved."""
    p = _PARAMS["f450"]
    x = _state(1, z=-1e3)
    x[0, 9:12] = [1.0, -2.0, 0.5]
    I = p.inertia_kg_m2
    L0 = np.linalg.norm(I * x[0, 9:12])
    E0 = float(I @ x[0, 9:12] ** 2)
    for _ in range(2000):
        x = rk4_step(x, np.zeros((1, 4)), p, 1e-3)
    assert np.linalg.norm(I * x[0, 9:12]) == pytest.approx(L0, rel=1e-6)
    assert float(I @ x[0, 9:12] ** 2) == pytest.approx(E0, rel=1e-6)


# --- ground contact ---------------------------------------------------------------------------


def test_resting_vehicle_does_not_move(airframe: Airframe) -> None:
    """Armed on the ground, thrust below weight, sideways commands: no penetration, no sliding."""
    fleet = Fleet(airframe, np.array([[3.0, -4.0, 0.0]]), spawn_yaw_rad=np.array([0.5]))
    assert fleet.on_ground[0] and not fleet.armed[0]
    fleet.set_armed(0, True)
    fleet.set_setpoint(0, pos_ned_m=[3.0, -4.0, 1.0], acc_ned_m_s2=[3.0, 2.0, np.nan], yaw_rate_rad_s=1.0)
    events = fleet.step(5.0)
    assert events == []
    np.testing.assert_array_equal(fleet.pos_ned_m[0], [3.0, -4.0, 0.0])
    np.testing.assert_array_equal(fleet.vel_ned_m_s[0], 0.0)
    assert fleet.euler_rad[0, 2] == pytest.approx(0.5, abs=1e-12)
    assert fleet.thrust_N[0] < airframe.mass_kg * G


def test_takeoff_liftoff_and_soft_touchdown(airframe: Airframe) -> None:
    fleet = Fleet(airframe, np.array([[0.0, 0.0, 0.0]]))
    fleet.set_armed(0, True)
    fleet.set_setpoint(0, pos_ned_m=[0.0, 0.0, -1.5])
    events = fleet.step(6.0)
    assert [e.kind for e in events] == [FleetEventKind.LIFTOFF]
    assert fleet.pos_ned_m[0, 2] == pytest.approx(-1.5, abs=0.05)
    fleet.set_setpoint(0, vel_ned_m_s=[0.0, 0.0, 0.5])  # land at 0.5 m/s
    events = fleet.step(6.0)
    assert [e.kind for e in events] == [FleetEventKind.TOUCHDOWN]
    assert events[0].vertical_speed_m_s < 0.7
    assert fleet.on_ground[0] and fleet.pos_ned_m[0, 2] == 0.0


def test_hard_landing_is_reported(airframe: Airframe) -> None:
    fleet = Fleet(airframe, np.array([[0.0, 0.0, -3.0], [5.0, 0.0, -3.0]]))
    fleet.set_armed(0, False)  # vehicle 0 falls from 3 m; vehicle 1 keeps hovering
    events = fleet.step(2.0)
    kinds = [(e.vehicle, e.kind) for e in events]
    assert kinds == [(0, FleetEventKind.TOUCHDOWN), (0, FleetEventKind.HARD_LANDING)]
    assert events[1].vertical_speed_m_s > airframe.hard_landing_speed_m_s
    assert fleet.on_ground.tolist() == [True, False]
    assert fleet.pos_ned_m[0, 2] == 0.0 and np.all(fleet.vel_ned_m_s[0] == 0.0)
    assert fleet.rotor_speed_rad_s[0].max() < 1.0  # motors stopped (lag e^-t/τ)


def test_fleet_api_validation() -> None:
    af = load_airframe("crazyflie2")
    fleet = Fleet(af, np.zeros((2, 3)))
    with pytest.raises(IndexError):
        fleet.set_armed(2, True)
    with pytest.raises(ValueError, match="3 components"):
        fleet.set_setpoint(0, vel_ned_m_s=[1.0, 2.0])
    with pytest.raises(ValueError, match="finite or NaN"):
        fleet.set_setpoint(0, pos_ned_m=[0.0, np.inf, 0.0])
    with pytest.raises(ValueError):
        fleet.pos_ned_m[0, 0] = 1.0  # read-only
    with pytest.raises(ValueError, match="spawn_ned_m"):
        Fleet(af, np.zeros((2, 2)))
    fleet.step(0.0031)  # 1.55 substeps at 500 Hz: one substep now, the rest carried
    assert fleet.t_s == pytest.approx(0.002)
    fleet.step(0.0009)
    assert fleet.t_s == pytest.approx(0.004)


# --- the substep against its frozen reference ---------------------------------------------------

_REF = Path(__file__).parent / "data" / "physics_reference.npz"


def _load_ref_maker():  # type: ignore[no-untyped-def]
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_physics_reference", _REF.with_name("make_physics_reference.py"))
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _assert_same(name: str, got: np.ndarray, want: np.ndarray, rel: float = 1e-12) -> None:
    got = np.asarray(got, dtype=float)
    want = np.asarray(want, dtype=float)
    assert got.shape == want.shape, name
    scale = np.maximum(1.0, np.abs(want))
    err = np.abs(got - want) / scale
    assert np.all(err <= rel), f"{name}: max scaled difference {err.max():.3g} > {rel:g}"


@pytest.mark.parametrize("scalar", [True, False], ids=["python-floats", "numpy"])
def test_substep_matches_the_frozen_reference_on_random_states(scalar: bool) -> None:
    """One substep from 48 random states (flying, resting, touching down, lifting off, disarmed,
    random NaN setpoint patterns and per-vehicle limits, both airframes and rates, with and without
    eq. 20's PD) gives what the physics code gave when the reference was frozen
    (tests/data/make_physics_reference.py), within 1e-12 of each quantity's scale; events identical.
    Both forms of the substep: vehicle by vehicle in Python floats (small fleets) and numpy."""
    maker = _load_ref_maker()
    ref = np.load(_REF)
    for seed in range(maker.CASES):
        inp = {k: ref[f"case{seed}_in_{k}"] for k in maker.case_inputs(seed)}
        inp["airframe"] = str(inp["airframe"])
        inp["rate"] = float(inp["rate"])
        inp["pd"] = bool(inp["pd"])
        fleet = maker.fleet_from(inp)
        fleet.scalar = scalar
        events: list = []
        fleet._substep(events)
        out = maker.fleet_outputs(fleet, events)
        for k, v in out.items():
            want = ref[f"case{seed}_out_{k}"]
            if k in ("on_ground", "events"):
                assert np.array_equal(v, want) if k == "on_ground" else (
                    v.shape == want.shape and np.array_equal(v[:, :2], want[:, :2])), f"case {seed} {k}"
                if k == "events":
                    _assert_same(f"case {seed} {k}", v, want)
            else:
                _assert_same(f"case {seed} {k}", v, want)


@pytest.mark.parametrize("scalar", [True, False], ids=["python-floats", "numpy"])
def test_flights_match_the_frozen_reference(scalar: bool) -> None:
    """Two six-vehicle flights from the ground (arm, climb, mixed setpoints, landing, disarm; F450 at
    250 Hz, Crazyflie at 500 Hz) pass the frozen checkpoints every 0.5 s within 1e-9 and with the
    same events at the same times (the numpy form, used above 16 vehicles, flies the F450 one)."""
    maker = _load_ref_maker()
    ref = np.load(_REF)
    flights = (("f450", 250.0), ("crazyflie2", 500.0)) if scalar else (("f450", 250.0),)  # numpy: the stub's case
    for j, (airframe, rate) in enumerate(flights):
        times, outs = maker.flight(airframe, rate, scalar=scalar)
        np.testing.assert_array_equal(times, ref[f"flight{j}_times"])
        for c, out in enumerate(outs):
            for k, v in out.items():
                want = ref[f"flight{j}_cp{c}_{k}"]
                if k == "on_ground":
                    assert np.array_equal(v, want), f"flight {j} checkpoint {c} {k}"
                else:
                    _assert_same(f"flight {j} checkpoint {c} {k}", v, want, rel=1e-9)


def test_both_substep_forms_agree_on_a_state_that_is_not_finite() -> None:
    """An infinite angle (unreachable from finite inputs) does not raise in the Python-float form
    (math.sin raises where numpy gives NaN): that substep falls back to the numpy form, and the
    other vehicle flies on unharmed in both forms."""
    results = []
    for scalar in (True, False):
        fleet = Fleet(load_airframe("f450"), np.array([[0.0, 0.0, -5.0], [3.0, 0.0, -5.0]]), scalar=scalar)
        x = np.array(fleet._x)
        x[0, 6] = np.inf
        fleet._x = x
        with np.errstate(invalid="ignore"):
            fleet.step(0.02)
        assert np.all(np.isfinite(fleet.pos_ned_m[1]))
        results.append(np.array(fleet._x))
    np.testing.assert_array_equal(np.isnan(results[0]), np.isnan(results[1]))
    np.testing.assert_allclose(results[0][1], results[1][1], rtol=1e-12, atol=1e-12)
