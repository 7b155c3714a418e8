"""How command-line options shape the supervisor's judgement (no flight needed)."""

from __future__ import annotations

from pathlib import Path

from swarmgcs.config import load_mission
from swarmgcs.supervisor import RunOptions, Supervisor


def test_a_shortened_capture_phase_is_judged_on_half_of_it(tmp_path: Path) -> None:
    """`--duration 20` on a mission asking for an 80 s hold: the capture counts after 10 s held
    (it could never count otherwise); without --duration, or with a long one, the mission's hold."""
    m = load_mission("sensing_flower3")
    assert m.control.settle_hold_s == 80.0
    short = Supervisor(m, RunOptions(mission_path=Path("x"), duration_s=20.0), tmp_path)
    assert short.settle_hold_s == 10.0 and short.mon_truth.settle_hold_s == 10.0
    full = Supervisor(m, RunOptions(mission_path=Path("x")), tmp_path)
    assert full.settle_hold_s == 80.0 and full.mon_truth.settle_hold_s == 80.0
    long = Supervisor(m, RunOptions(mission_path=Path("x"), duration_s=500.0), tmp_path)
    assert long.settle_hold_s == 80.0


def test_verdict_line_rounds_its_figures_and_says_what_is_missing() -> None:
    from swarmgcs.console import verdict

    s = {"captured": True, "judged_on": "truth", "settle_time_s": 13.921328462001387,
         "min_ellipsoidal_distance": 1.1809000930506905, "distancing_violations": 0,
         "vehicles_lost": 0, "vehicles_failed": 1}
    assert verdict(s, "quickstart") == ("swarmgcs: quickstart: CAPTURED (judged on truth), settle 13.9 s, "
                                        "min s 1.181, violations 0, lost 0, failed 1")
    s.update(captured=False, settle_time_s=None, min_ellipsoidal_distance=None)
    assert verdict(s, "m").startswith("swarmgcs: m: NOT captured (judged on truth), settle - s, min s -,")
