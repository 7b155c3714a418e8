"""Offline double-integrator swarm: every paper scenario captures with no distancing violation.

The scenario batches (6 scenarios × random / adversarial_in / adversarial_out errors) are flown by
a module fixture in two worker processes: a batch costs the same whatever its number of seeds
(the runs are vectorised, the time goes into the per-step overhead), so the second core is what
shortens them. Each test still judges its own batch."""

from __future__ import annotations

import json
import multiprocessing
import os
import subprocess
import sys
from collections.abc import Iterator
from concurrent.futures import BrokenExecutor, Future, ProcessPoolExecutor

import numpy as np
import pytest

from swarmgcs.capture import balance_level
from swarmgcs.config import load_mission, mission_from_dict
from swarmgcs.sim import SimResult, run_batch

SCENARIOS = [
    "paper_matlab_static",
    "paper_mrs_moving",
    "compare_static6",
    "compare_circle6",
    "compare_circle6_split",
    "compare_flower3",
]


RANDOM_SEEDS = 20
WORST_CASE_SEEDS = 5
Batch = tuple[str, str, int]  # (scenario, errors, number of seeds)


def _batch_of(item: pytest.Item) -> Batch | None:
    params = getattr(getattr(item, "callspec", None), "params", {})
    name = getattr(item, "originalname", "")
    if name == "test_scenario_captures_on_20_seeds_random_errors":
        return params["name"], "random", RANDOM_SEEDS
    if name == "test_scenario_holds_with_worst_case_errors":
        return params["name"], params["errors"], WORST_CASE_SEEDS
    return None


@pytest.fixture(scope="module")
def batches(request: pytest.FixtureRequest) -> Iterator[dict[Batch, Future[list[SimResult]]]]:
    """The batches of the selected scenario tests of this module, flown in two worker processes
    (spawned: no fork of a process with threads); a batch a broken pool could not fly is flown
    here instead."""
    wanted = [b for item in request.session.items if item.path == request.path and (b := _batch_of(item))]
    workers = max(1, min(2, os.cpu_count() or 1))
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
    try:
        yield {b: pool.submit(run_batch, load_mission(b[0]), list(range(b[2])), b[1]) for b in dict.fromkeys(wanted)}
    finally:  # an interrupted run does not wait for the batches nobody will judge
        pool.shutdown(wait=True, cancel_futures=True)


def _results(batches: dict[Batch, Future[list[SimResult]]], batch: Batch) -> list[SimResult]:
    fut = batches.get(batch)
    if fut is not None:
        try:
            return fut.result(timeout=500)
        except BrokenExecutor:  # the pool itself failed (a worker died): fly the batch here
            pass
    name, errors, n = batch
    return run_batch(load_mission(name), list(range(n)), errors=errors)


@pytest.mark.parametrize("name", SCENARIOS)
def test_scenario_captures_on_20_seeds_random_errors(name: str, batches: dict[Batch, Future[list[SimResult]]]) -> None:
    mission = load_mission(name)
    results = _results(batches, (name, "random", RANDOM_SEEDS))
    assert len(results) == RANDOM_SEEDS
    c2 = mission.capture.c ** 2
    for r in results:
        assert r.distancing_violations == 0, (r.seed, r.min_ellipsoidal_distance)
        assert r.min_ellipsoidal_distance > 1.0
        assert r.captured, (r.seed, r.final_ellipsoidal_distance)
        assert max(r.final_ellipsoidal_distance) <= c2
        assert r.max_settled_s is not None and r.max_settled_s <= c2


@pytest.mark.parametrize("name", SCENARIOS)
@pytest.mark.parametrize("errors", ["adversarial_in", "adversarial_out"])
def test_scenario_holds_with_worst_case_errors(name: str, errors: str,
                                              batches: dict[Batch, Future[list[SimResult]]]) -> None:
    results = _results(batches, (name, errors, WORST_CASE_SEEDS))
    assert len(results) == WORST_CASE_SEEDS
    for r in results:
        assert r.distancing_violations == 0 and r.min_ellipsoidal_distance > 1.0
        assert r.captured


def test_no_errors_static_single_agent_rests_on_balance() -> None:
    m = load_mission("paper_matlab_static")
    data = m.model_dump()
    data["fleet"] = {"count": 1, "positions_enu_m": [[8.0, 3.0, 2.0]]}
    data["estimation"]["errors"] = "none"
    one = mission_from_dict(data)
    (r,) = run_batch(one, [0])
    assert abs(r.final_ellipsoidal_distance[0] - balance_level(11.57)) < 1e-3


def test_adversarial_errors_move_rest_level_the_right_way() -> None:
    m = load_mission("paper_matlab_static")
    s_in = np.median([r.max_settled_s for r in run_batch(m, [1, 2], errors="adversarial_in")])
    s_none = np.median([r.max_settled_s for r in run_batch(m, [1, 2], errors="none")])
    s_out = np.median([r.max_settled_s for r in run_batch(m, [1, 2], errors="adversarial_out")])
    assert s_in < s_none < s_out


def test_target_kinds_are_consistent() -> None:
    """Velocity and acceleration of every target kind are the derivatives of its position."""
    from swarmgcs.config import Target
    from swarmgcs.scenario.targets import target_state

    t = np.linspace(0.0, 50.0, 5001)
    dt = t[1] - t[0]
    for spec in [
        Target(kind="line", vel_enu_m_s=[2.0, 2.0, 0.0]),
        Target(kind="circle", radius_m=10.0, omega_rad_s=0.1),
        Target(kind="hypotrochoid"),
    ]:
        p, v, a = target_state(spec, t)
        assert np.allclose(np.gradient(p, dt, axis=0)[5:-5], v[5:-5], atol=1e-3)
        assert np.allclose(np.gradient(v, dt, axis=0)[5:-5], a[5:-5], atol=1e-3)
    p, _, _ = target_state(Target(kind="hypotrochoid"), 0.0)
    assert np.allclose(p, [20.0, 0.0, 0.0])


def test_target_ramp_eases_the_start() -> None:
    """With ramp_s the speed grows linearly from 0 (acceleration = full speed / ramp_s), the
    derivatives stay consistent, and after the ramp the path is the unramped one, R/2 later."""
    from swarmgcs.config import Target
    from swarmgcs.scenario.targets import target_state

    t = np.linspace(0.0, 60.0, 6001)
    dt = t[1] - t[0]
    for kw in ({"kind": "line", "vel_enu_m_s": [2.0, 2.0, 0.0]}, {"kind": "circle"}, {"kind": "hypotrochoid"}):
        ramped = Target(start_time_s=10.0, ramp_s=10.0, **kw)  # type: ignore[arg-type]
        plain = Target(start_time_s=15.0, **kw)  # type: ignore[arg-type]
        p, v, a = target_state(ramped, t)
        smooth = (np.abs(t - 10.0) > 0.05) & (np.abs(t - 20.0) > 0.05)  # the acceleration steps at both ends
        assert np.allclose(np.gradient(p, dt, axis=0)[smooth][1:-1], v[smooth][1:-1], atol=1e-3)
        assert np.allclose(np.gradient(v, dt, axis=0)[smooth][1:-1], a[smooth][1:-1], atol=2e-3)
        assert np.all(np.linalg.norm(v[t <= 10.0], axis=1) == 0.0)
        after = t >= 20.0
        p2, v2, a2 = target_state(plain, t[after])
        assert np.allclose(p[after], p2) and np.allclose(v[after], v2) and np.allclose(a[after], a2)
    p, v, a = target_state(Target(kind="line", vel_enu_m_s=[2.0, 2.0, 0.0], start_time_s=0.0, ramp_s=10.0), 5.0)
    assert np.allclose(v, [1.0, 1.0, 0.0]) and np.allclose(a, [0.2, 0.2, 0.0])


def test_cli_sim_runs_json_distribution() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "swarmgcs", "sim", "paper_matlab_static", "--runs", "3", "--json"],
        capture_output=True, text=True, timeout=300, check=False,
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["runs"] == 3 and out["captured"] is True and out["distancing_violations"] == 0
    assert set(out["settle_time_s"]) == {"min", "median", "max"}
    assert out["settle_time_s"]["min"] <= out["settle_time_s"]["median"] <= out["settle_time_s"]["max"]
