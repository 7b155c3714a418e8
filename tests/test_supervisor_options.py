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
