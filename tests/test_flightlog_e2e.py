"""The flight log of a real ``swarmgcs start`` run killed mid-capture (docs/telemetry.md, issue 7 acceptance 2).

A quickstart run SIGKILLed a few seconds into the capture (session fixture ``killed_flight``) leaves
a ``flight.mcap`` that is readable up to at most 2 s (run clock) before the kill, and that
``swarmgcs report`` turns into every figure.

The log's run clock is the simulator's (``swarmgcs/supervisor/clock.py``: it follows the stub's Zenoh
``clock``), so the time of the kill is taken on that clock too: the newest ``clock`` sample the
test's own subscriber (``ClockMeter``) had received when it sent the SIGKILL. Wall time since the
log's ``/run/meta.start_unix_s`` × speed is not that clock: it also counts the simulator's start-up
(it boots after the log opens) and any slip, which on a loaded machine alone use up the 2 s.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import pytest
from conftest import (
    N_VEHICLES,
    RecordedFlight,
    check_figures_show_the_flight,
    figure_stats,
)
from gcs_e2e_util import SWARMGCS

from swarmgcs.flightlog import FlightLogReader, read_flightlog
from swarmgcs.report import FIGURES

pytestmark = pytest.mark.e2e

MAX_LOSS_S = 2.0  # acceptance: the log covers up to at most the last 2 s before the kill


# nothing after the kill: the run clock runs at most 0.5 s past the simulator's newest clock sample
# (SimClock.max_ahead_s), and the ground station may have had one sample (0.1 s) more than this test
AFTER_KILL_S = 0.5 + 0.1


def _kill_sim_time(fl: RecordedFlight) -> float:
    """The simulator's clock when the test sent the SIGKILL (its newest sample by then)."""
    assert fl.kill_unix_s is not None and fl.clock_meter is not None
    kill_monotonic_s = fl.kill_unix_s - (time.time() - time.monotonic())
    t = fl.clock_meter.sim_time_at(kill_monotonic_s)
    assert t is not None, "the test's clock subscriber heard nothing before the kill"
    return t


def _kill_wall_time(fl: RecordedFlight) -> float:
    """Wall time from the log's start to the kill × speed (printed beside the simulator's clock)."""
    meta = read_flightlog(fl.run_dir / "flight.mcap", topics={"/run/meta"})["/run/meta"][0][1]
    assert fl.kill_unix_s is not None
    return (fl.kill_unix_s - float(meta["start_unix_s"])) * fl.speed


@pytest.mark.timeout(240)
def test_sigkilled_run_leaves_a_log_covering_up_to_the_last_seconds(killed_flight: RecordedFlight) -> None:
    fl = killed_flight
    path = fl.run_dir / "flight.mcap"
    assert path.is_file() and not (fl.run_dir / "summary.json").exists()  # killed: no summary
    reader = FlightLogReader(path)
    last: dict[str, float] = {}
    n = 0
    for m in reader.messages():
        n += 1
        last[m.topic] = max(last.get(m.topic, m.t_s), m.t_s)
    assert not reader.complete and reader.error is None  # torn at the tail, nothing else wrong
    t_kill = _kill_sim_time(fl)
    t_last = max(last.values())
    print(f"killed at sim time {t_kill:.2f} s (wall since the log's start x speed: {_kill_wall_time(fl):.2f} s); "
          f"{n} records, the last at {t_last:.2f} s ({t_kill - t_last:.2f} s before the kill, speed {fl.speed:g}x)")
    assert t_kill - MAX_LOSS_S <= t_last <= t_kill + AFTER_KILL_S
    # every stream the run was writing reaches that far, not only one of them
    for vid in range(N_VEHICLES):
        for kind in ("telemetry", "setpoint", "truth"):
            assert last[f"/vehicle/{vid}/{kind}"] >= t_kill - MAX_LOSS_S, (vid, kind, last)
    assert last["/target/truth"] >= t_kill - MAX_LOSS_S
    # it was killed mid-capture
    events = [m for _, m in read_flightlog(path, topics={"/events"})["/events"]]
    kinds = [e["kind"] for e in events]
    assert "capture_started" in kinds and "capture_over" not in kinds, kinds
    if fl.prefix is not None:  # the subscriber's view: every vehicle was still capturing when killed
        assert {v: st["mission_state"] for v, st in fl.states_before_kill.items()} == dict.fromkeys(
            range(N_VEHICLES), "CAPTURE")


@pytest.mark.timeout(240)
def test_report_reads_the_log_of_a_sigkilled_run(killed_flight: RecordedFlight, tmp_path: Path) -> None:
    out = tmp_path / "report"
    res = subprocess.run([*SWARMGCS, "report", str(killed_flight.run_dir), "--out", str(out)],
                         check=False, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    listed = [Path(line).name for line in res.stdout.split()]
    assert listed == [*FIGURES, "report.txt"]
    for name in FIGURES:
        st = figure_stats(out / name)
        assert st.width >= 600 and st.height >= 400 and st.ink_fraction > 0.012 and st.distinct_colours > 30, name
    # every vehicle is drawn, with its logged data up to the kill (on the figure objects: whether
    # curves cover each other on the pixels depends on the flight)
    check_figures_show_the_flight(killed_flight.run_dir, captured=False)
    txt = (out / "report.txt").read_text()
    assert "TRUNCATED" in txt and "summary.json: absent" in txt and "target: /target/truth" in txt
