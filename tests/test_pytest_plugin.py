"""The pytest plugin for mission tests (swarmgcs/pytest_plugin.py, swarmgcs/testing.py).

- The test project in tests/data/plugin_project, run with pytester in a subprocess and ``-n 2``
  (pytest-xdist): one test passes on the verdict, one fails on it; the two flights fly at the
  same time on different port offsets, the failed one's run folder is kept and named in the
  failure report, the passed one's is deleted.
- The real-time-factor check: a flight whose simulator did not hold its speed is a skip that
  says so (or a failure with ``--swarm-too-slow=fail``), never a verdict (a recorded run folder
  stands in for the flight: the judgment is what is tested, not the machine).
- Port reservations: exclusive across callers, released with the reservation.
- The result object: every field from a summary.json.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from swarmgcs.testing import FlightResult, reserve_port_offset, stub_ports

pytest_plugins = ["pytester"]

PROJECT = Path(__file__).parent / "data" / "plugin_project"
# Two flights at once on a 2-core machine: two 3-vehicle stubs at 3× with their ground stations need
# more than the two cores (the stub achieved 1.72× of 3×, 31 stalls, on the CI machine), so the pair
# flies in real time, where the two stubs and ground stations need well under a core between them.
PARALLEL_SPEED = float(os.environ.get("SWARMGCS_PLUGIN_PARALLEL_SPEED", "1"))


def _summary(**over: object) -> dict[str, object]:
    base: dict[str, object] = {
        "mission": "ring", "judged_on": "truth", "captured": True, "settle_time_s": 7.25,
        "min_ellipsoidal_distance": 1.21, "distancing_violations": 0, "min_separation_m": 3.4,
        "vehicles_lost": 0, "vehicles_failed": 0, "success": True, "speed": 10.0,
        "vehicles": {"uav0": {"sysid": 1, "final_phase": "DONE", "error": None, "reattached": False},
                     "uav1": {"sysid": 2, "final_phase": "LOST", "error": "no heartbeat", "reattached": False}},
        "flight": {"min_ellipsoidal_distance": 0.93, "distancing_violations": 2},
        "events": [],
    }
    base.update(over)
    return base


def _fake_run(run_dir: Path, *, rtf: float, slips: int, speed: float = 10.0) -> None:
    run_dir.mkdir(parents=True)
    (run_dir / "summary.json").write_text(json.dumps(_summary(speed=speed)))
    (run_dir / "sitl.log").write_text(f"INFO sitl_stub.app: stopped at t=60.00 s (rtf {rtf:.2f}, {slips} slips)\n")


def test_result_from_a_run_folder(tmp_path: Path) -> None:
    _fake_run(tmp_path / "run", rtf=9.8, slips=0)
    r = FlightResult.from_run(tmp_path / "run", exit_code=1, port_offset=2040, speed=10.0,
                              started_unix_s=1.0, ended_unix_s=2.0)
    assert (r.captured, r.settle, r.min_s, r.min_s_flight, r.violations, r.flight_violations) == (
        True, 7.25, 1.21, 0.93, 0, 2)
    assert (r.rtf, r.stalls, r.exit_code, r.port_offset) == (9.8, 0, 1, 2040)
    assert r.vehicles["uav1"].final_phase == "LOST" and not r.vehicles["uav1"].ok and r.vehicles["uav0"].ok
    assert not r.all_landed
    assert str(tmp_path / "run") in repr(r)  # pytest prints the repr in a failed assertion


def test_port_reservations_are_exclusive_until_released() -> None:
    a = reserve_port_offset(4, seed=7)
    b = reserve_port_offset(4, seed=7)  # the same order of candidates: a's is taken, b gets another
    assert a.offset != b.offset
    assert not set(stub_ports(a.offset, 4)) & set(stub_ports(b.offset, 4))
    big = reserve_port_offset(30, seed=7)  # 30 vehicles: two blocks, none of them a's or b's
    assert not set(stub_ports(big.offset, 30)) & (set(stub_ports(a.offset, 4)) | set(stub_ports(b.offset, 4)))
    # another process cannot take a's offset while a holds it
    probe = ("from swarmgcs.testing import reserve_port_offset as r; "
             f"print(r(4, lo={a.offset}, hi={a.offset + 20}).offset)")
    held = subprocess.run([sys.executable, "-c", probe], check=False, capture_output=True, text=True, timeout=60)
    assert held.returncode != 0 and "no free MAVLink port offset" in held.stderr, held
    a.release()
    free = subprocess.run([sys.executable, "-c", probe], check=False, capture_output=True, text=True, timeout=60)
    assert free.returncode == 0 and int(free.stdout) == a.offset, free
    b.release()
    big.release()


_SLOW_CONFTEST = """
import json
import pytest
import swarmgcs.testing as t

def fake_launch(mission_path, runs_dir, timeout_s, extra):
    d = runs_dir / "20261221-000000-ring"
    d.mkdir(parents=True)
    d.joinpath("summary.json").write_text(json.dumps({SUMMARY}))
    d.joinpath("sitl.log").write_text("stopped at t=60.00 s (rtf {RTF}, 0 slips)\\n")
    return 0

@pytest.fixture(autouse=True)
def _no_flight(monkeypatch):
    monkeypatch.setattr(t, "_launch", fake_launch)
"""


@pytest.mark.parametrize("rtf, option, captured, outcome", [
    (4.1, None, True, "skipped"),  # 4.1x of 10x: too slow, a skip that says so
    (4.1, "--swarm-too-slow=fail", True, "failed"),
    (9.7, None, True, "passed"),  # held its speed: the verdict stands
    (9.7, None, False, "failed"),  # ... and fails the test on the verdict, naming the run folder
])
def test_a_flight_whose_simulator_did_not_hold_its_speed_gives_no_verdict(
        pytester: pytest.Pytester, rtf: float, option: str | None, captured: bool, outcome: str) -> None:
    summary = repr(_summary(captured=captured))
    pytester.makeconftest(_SLOW_CONFTEST.replace("{SUMMARY}", summary).replace("{RTF}", f"{rtf:.2f}"))
    shutil.copytree(PROJECT / "missions", pytester.path / "missions")
    pytester.makepyfile(test_fast="""
        def test_fast_ring(swarm_flight):
            r = swarm_flight("missions/ring.toml", speed=10, duration_s=30)
            assert r.captured
    """)
    res = pytester.runpytest_inprocess("-p", "no:cacheprovider", "-rs", *([option] if option else []))
    res.assert_outcomes(**{outcome: 1})
    if rtf < 5:
        res.stdout.fnmatch_lines(["*machine too slow: stub achieved 4.10× of 10×*run folder*"])
    elif outcome == "failed":
        res.stdout.fnmatch_lines(["E  *swarm_flight run folder kept: *flight0-ring/runs",
                                  "*- swarm_flight -*", "run folders kept: *flight0-ring/runs"])


@pytest.mark.e2e
@pytest.mark.timeout(600)
def test_the_plugin_project_passes_and_fails_on_the_verdict_two_flights_in_parallel(
        pytester: pytest.Pytester, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    shutil.copytree(PROJECT / "missions", pytester.path / "missions")
    shutil.copy(PROJECT / "test_ring.py", pytester.path / "test_ring.py")
    record = tmp_path / "record"
    record.mkdir()
    monkeypatch.setenv("SWARM_PLUGIN_RECORD", str(record))
    monkeypatch.setenv("SWARM_PLUGIN_SPEED", f"{PARALLEL_SPEED:g}")
    res = pytester.runpytest_subprocess("-n", "2", "-p", "no:cacheprovider", "-rA", timeout=540)
    out = res.stdout.str()
    skips = re.findall(r"machine too slow: [^\n]*", out)
    if skips:
        pytest.skip(skips[0])
    res.assert_outcomes(passed=1, failed=1)
    rec = {p.stem: json.loads(p.read_text()) for p in record.glob("*.json")}
    assert sorted(rec) == ["captures", "too_short"], rec
    a, b = rec["captures"], rec["too_short"]
    assert a["captured"] and not b["captured"]
    # the two flew at the same time, on port offsets of their own
    assert max(a["started"], b["started"]) < min(a["ended"], b["ended"]), rec
    assert not set(stub_ports(a["port_offset"], 3)) & set(stub_ports(b["port_offset"], 3)), rec
    # the failed test's run folder is kept and named in its assertion message; the passed one's is gone
    failure = out[out.index("_ test_ring_captured_in_three_seconds _"):]
    kept = Path(b["run_dir"]).parent
    assert any(line.startswith("E ") and f"swarm_flight run folder kept: {kept}" in line
               for line in failure.splitlines()), failure[:3000]
    assert (Path(b["run_dir"]) / "summary.json").is_file() and (Path(b["run_dir"]) / "flight.mcap").is_file()
    assert not Path(a["run_dir"]).exists()
