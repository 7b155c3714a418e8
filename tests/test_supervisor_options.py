"""How command-line options shape the supervisor's judgement (no flight needed)."""

from __future__ import annotations

from pathlib import Path

import pytest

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


# ------------------------------------------------------------------ outputs that cannot kill a flight
def test_gcs_log_on_a_full_disk_reports_once_and_prints_no_logging_traceback(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """/dev/full answers every write with ENOSPC: the handler reports it once, then stays quiet;
    logging's own '--- Logging error ---' traceback never reaches stderr."""
    import logging

    from swarmgcs.console import SafeFileHandler

    errors: list[str] = []
    h = SafeFileHandler(Path("/dev/full"), on_error=errors.append)
    lg = logging.getLogger("swarmgcs.test.fulldisk")
    lg.propagate = False
    lg.addHandler(h)
    try:
        for k in range(50):
            lg.warning("record %d", k)
    finally:
        lg.removeHandler(h)
        h.close()
    err = capsys.readouterr().err
    assert len(errors) == 1 and "No space left on device" in errors[0], errors
    assert h.failed and "Logging error" not in err and "Traceback" not in err, err


def test_a_run_folder_that_cannot_be_made_falls_back_to_a_temporary_one(tmp_path: Path) -> None:
    import shutil

    from swarmgcs.rundir import open_run_dir

    a_file = tmp_path / "runs"
    a_file.write_text("x")
    d, why = open_run_dir(a_file, "m")
    try:
        assert why is not None and str(a_file) in why and ("Not a directory" in why or "File exists" in why), why
        assert d.is_dir() and not d.is_relative_to(tmp_path)
    finally:
        shutil.rmtree(d, ignore_errors=True)
    # a name far longer than a file name may be: the folder name is cut, nothing fails
    d, why = open_run_dir(tmp_path / "ok", "n" * 5000 + "/../x")
    assert why is None and d.parent == tmp_path / "ok" and len(d.name) <= 16 + 64 and "/" not in d.name


def test_exit_texts_name_the_signal_or_the_status() -> None:
    from swarmgcs.sitlproc import exit_text

    assert exit_text(-9) == "signal 9" and exit_text(1) == "status 1" and exit_text(0) == "status 0"


def test_a_second_sigint_exits_at_once_only_after_a_second_and_once_the_landing_started(tmp_path: Path) -> None:
    from swarmgcs.mission import Phase
    from swarmgcs.supervisor import _exit_at_once

    sup = Supervisor(load_mission("quickstart"), RunOptions(mission_path=Path("x")), tmp_path)

    class V:
        phase = Phase.CAPTURE

    sup.vehicles = [V(), V()]  # type: ignore[list-item]
    assert not _exit_at_once(sup, 100.0)  # no first signal yet
    sup.signal_t = 100.0
    assert not _exit_at_once(sup, 100.003)  # `timeout -s INT`: two within milliseconds
    assert not _exit_at_once(sup, 102.0)  # later, but no vehicle has started its landing
    sup.vehicles[1].phase = Phase.END
    assert not _exit_at_once(sup, 100.5) and _exit_at_once(sup, 101.0)


def test_verdict_says_when_vehicles_were_reattached_and_when_the_summary_was_not_written() -> None:
    from swarmgcs.console import verdict

    s = {"captured": False, "judged_on": "truth", "settle_time_s": None, "min_ellipsoidal_distance": None,
         "distancing_violations": 0, "vehicles_lost": 0, "vehicles_failed": 0, "vehicles_reattached": 2,
         "summary_written": False}
    assert verdict(s, "m").endswith("lost 0, failed 0, re-attached 2 (summary.json NOT written)")
