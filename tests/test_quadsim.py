"""Paper §IV-A (MATLAB) scenario on the quadrotor model: swarmgcs.quadsim.run_quadrotor_capture."""

from __future__ import annotations

import numpy as np
import pytest

from swarmgcs.capture import CaptureParams, balance_level, ellipsoidal_distance
from swarmgcs.quadsim import (
    QuadCaptureResult,
    enu_to_ned,
    ned_to_enu,
    paper_matlab_controller,
    paper_matlab_spawn,
    run_quadrotor_capture,
)

P_PAPER = np.diag([1 / 16, 1 / 9, 1 / 4])
PARAMS = CaptureParams(
    P=P_PAPER, alpha=11.57, beta=1.0, gamma=10.0, c=1.5, mass_kg=1.0, repulsion_kind="quadratic", sigma=1.0, r_v_m=2.0
)
TARGET = np.array([0.0, 0.0, 2.0])
DURATION_S = 25.0


@pytest.fixture(scope="module", params=[True, False], ids=["pd", "no-pd"])
def run(request: pytest.FixtureRequest) -> QuadCaptureResult:
    return run_quadrotor_capture(
        paper_matlab_spawn(), TARGET, PARAMS, airframe="crazyflie2", use_pd_eq20=request.param, duration_s=DURATION_S,
        controller=paper_matlab_controller(PARAMS),
    )


def test_all_agents_settle_in_containment_without_violation(run: QuadCaptureResult) -> None:
    c2 = PARAMS.c**2
    assert run.captured
    assert run.settle_time_s is not None and 0.0 < run.settle_time_s <= DURATION_S - 5.0
    assert run.distancing_violations == 0
    assert run.min_s > 1.0
    assert all(1.0 < s <= c2 for s in run.final_s)
    assert run.hard_landings == 0
    assert run.min_separation_m > 0.5  # repulsion range r_v = 2 m; a Crazyflie is 0.09 m across


def test_agents_come_to_rest_on_the_balance_ellipsoid(run: QuadCaptureResult) -> None:
    """Static target, exact estimates: the quadrotors end where the double integrator does,
    near s* = 1 + 1/α (neighbours' repulsion moves them slightly outwards), and at rest."""
    s_star = balance_level(PARAMS.alpha)
    assert np.all(np.abs(np.asarray(run.final_s) - s_star) < 0.03)
    assert np.abs(run.vel_enu_m_s[-1]).max() < 0.05
    assert np.abs(run.pos_enu_m[-1, :, 2] - TARGET[2]).max() < 0.05  # at the target's altitude


def test_hover_phase_then_capture(run: QuadCaptureResult) -> None:
    k0 = int(np.searchsorted(run.t_s, run.capture_start_s))
    assert run.t_s[0] == 0.0
    np.testing.assert_allclose(run.pos_enu_m[0, :, 2], 0.0)  # started on the ground
    assert 1.0 < run.capture_start_s < 10.0
    np.testing.assert_allclose(run.pos_enu_m[k0, :, 2], TARGET[2], atol=0.1)  # at the target's altitude
    np.testing.assert_allclose(run.pos_enu_m[k0, :, :2], paper_matlab_spawn()[:, :2], atol=0.1)  # above the spawn
    assert run.t_s[-1] == pytest.approx(run.capture_start_s + DURATION_S, abs=1e-6)


def test_time_series_are_consistent(run: QuadCaptureResult) -> None:
    k, n = run.s.shape
    assert run.t_s.shape == (k,) and run.pos_enu_m.shape == (k, n, 3) and run.vel_enu_m_s.shape == (k, n, 3)
    assert np.all(np.diff(run.t_s) > 0)
    s = ellipsoidal_distance(run.pos_enu_m - run.target_enu_m[:, None, :], P_PAPER)
    np.testing.assert_allclose(s, run.s)
    summary = run.summary()
    assert summary["captured"] is True and summary["containment_c"] == 1.5


def test_frames_and_input_checks() -> None:
    v = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_array_equal(enu_to_ned(v), [[2.0, 1.0, -3.0]])
    np.testing.assert_array_equal(ned_to_enu(enu_to_ned(v)), v)
    planar = CaptureParams(P=np.diag([1 / 16, 1 / 9]))
    with pytest.raises(ValueError, match="altitude_enu_m"):
        run_quadrotor_capture(np.zeros((2, 3)), TARGET, planar)


def test_a_planar_f450_mission_flies_through_the_ground_stations_controller() -> None:
    """`[sim] model = "quadrotor"` on the bundled quickstart (planar ring, F450, circling target,
    random estimate errors): captured with no violation, every vehicle in the ring at the end."""
    from swarmgcs.config import load_mission, mission_from_dict
    from swarmgcs.sim import run_mission_quadrotor

    m = load_mission("quickstart")
    data = m.model_dump()
    data["sim"].update(model="quadrotor", airframe="f450", duration_s=30.0, settle_hold_s=5.0)
    r = run_mission_quadrotor(mission_from_dict(data), seed=0, target_t0_s=20.0)
    c2 = m.capture.c**2
    assert r.captured and r.distancing_violations == 0 and r.min_ellipsoidal_distance > 1.0
    assert all(1.0 < s <= c2 for s in r.final_ellipsoidal_distance)
    assert r.min_separation_m > 0.7  # the stub's F450 span
