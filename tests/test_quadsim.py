"""Paper §IV-A (MATLAB) scenario on the quadrotor model: swarmgcs.quadsim.run_quadrotor_capture.

The three simulations (the paper scenario with and without the PD term, the planar F450 mission)
are independent: a module fixture flies them in two spawned worker processes at once."""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Iterator
from concurrent.futures import BrokenExecutor, Future, ProcessPoolExecutor
from typing import Any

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


def paper_run(use_pd_eq20: bool) -> QuadCaptureResult:
    return run_quadrotor_capture(
        paper_matlab_spawn(), TARGET, PARAMS, airframe="crazyflie2", use_pd_eq20=use_pd_eq20, duration_s=DURATION_S,
        controller=paper_matlab_controller(PARAMS),
    )


def planar_f450_run() -> Any:
    """The bundled quickstart on `[sim] model = "quadrotor"` (F450), 30 s, seed 0."""
    from swarmgcs.config import load_mission, mission_from_dict
    from swarmgcs.sim import run_mission_quadrotor

    data = load_mission("quickstart").model_dump()
    data["sim"].update(model="quadrotor", airframe="f450", duration_s=30.0, settle_hold_s=5.0)
    return run_mission_quadrotor(mission_from_dict(data), seed=0, target_t0_s=20.0)


_RUNS = {"pd": (paper_run, True), "no-pd": (paper_run, False), "planar": (planar_f450_run,)}


@pytest.fixture(scope="module")
def runs(request: pytest.FixtureRequest) -> Iterator[dict[str, Future[Any]]]:
    """The selected tests' simulations, started together in two worker processes."""
    wanted: set[str] = set()
    for item in request.session.items:
        if item.path == request.path:
            cs = getattr(item, "callspec", None)
            if cs is not None and "run" in cs.params:
                wanted.add("pd" if cs.params["run"] else "no-pd")
            elif item.name.startswith("test_a_planar_f450_mission"):
                wanted.add("planar")
    workers = max(1, min(2, os.cpu_count() or 1))
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
    try:
        yield {k: pool.submit(*_RUNS[k]) for k in _RUNS if k in wanted}
    finally:  # an interrupted run does not wait for the batches nobody will judge
        pool.shutdown(wait=True, cancel_futures=True)


def _result(runs: dict[str, Future[Any]], key: str) -> Any:
    fut = runs.get(key)
    if fut is not None:
        try:
            return fut.result(timeout=500)
        except BrokenExecutor:  # the pool failed (a worker died): fly it here
            pass
    fn, *args = _RUNS[key]
    return fn(*args)


@pytest.fixture(scope="module", params=[True, False], ids=["pd", "no-pd"])
def run(request: pytest.FixtureRequest, runs: dict[str, Future[Any]]) -> QuadCaptureResult:
    result: QuadCaptureResult = _result(runs, "pd" if request.param else "no-pd")
    return result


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


def test_a_planar_f450_mission_flies_through_the_ground_stations_controller(runs: dict[str, Future[Any]]) -> None:
    """`[sim] model = "quadrotor"` on the bundled quickstart (planar ring, F450, circling target,
    random estimate errors): captured with no violation, every vehicle in the ring at the end."""
    from swarmgcs.config import load_mission

    m = load_mission("quickstart")
    r = _result(runs, "planar")
    c2 = m.capture.c**2
    assert r.captured and r.distancing_violations == 0 and r.min_ellipsoidal_distance > 1.0
    assert all(1.0 < s <= c2 for s in r.final_ellipsoidal_distance)
    assert r.min_separation_m > 0.7  # the stub's F450 span
