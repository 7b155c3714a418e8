"""Offline predicts live: ``swarmgcs sim`` with the quadrotor model (the stub's F450 airframe and
PX4-like cascade, flown by the ground station's own controller and judged by its own monitor)
against a flight of the same mission on the stub.

The offline run starts its capture with the vehicles hovering above their spawn points and the
target where it was when the live capture started, and lasts as long as the live capture phase
plus the settle hold (swarmgcs.sim.predict_flight).
Tolerances (capture phase): min s within 0.15, settle time within 5 s, min separation within
1.5 m. They are the room left by what differs between the two: the estimate-error realisation
(random, b_v = b_a = 0.2), the live vehicles' take-off and OFFBOARD switch at slightly different
times, and the link's and the loop's latency.
"""

from __future__ import annotations

from typing import Any

import pytest

from swarmgcs.config import load_mission
from swarmgcs.sim import predict_flight

pytestmark = [pytest.mark.e2e, pytest.mark.network]

MIN_S_TOL = 0.15
SETTLE_TOL_S = 5.0
SEPARATION_TOL_M = 1.5


def test_offline_quadrotor_run_predicts_the_stub_flight(quickstart_flight: Any) -> None:
    live = quickstart_flight.summary
    assert live is not None and live["success"], live
    off = predict_flight(load_mission(str(quickstart_flight.mission_path)), live)
    report = (f"live: min s {live['min_ellipsoidal_distance']:.3f}, settle {live['settle_time_s']}, "
              f"sep {live['min_separation_m']:.2f} | offline: min s {off.min_ellipsoidal_distance:.3f}, "
              f"settle {off.settle_time_s}, sep {off.min_separation_m:.2f}")  # fmt: skip
    print(report)
    assert off.captured and off.distancing_violations == 0, report
    assert abs(off.min_ellipsoidal_distance - live["min_ellipsoidal_distance"]) <= MIN_S_TOL, report
    assert off.settle_time_s is not None and live["settle_time_s"] is not None
    assert abs(off.settle_time_s - live["settle_time_s"]) <= SETTLE_TOL_S, report
    assert abs(off.min_separation_m - live["min_separation_m"]) <= SEPARATION_TOL_M, report
