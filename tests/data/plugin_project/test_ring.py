"""A user's mission tests, written against the swarm_flight fixture (swarmgcs.pytest_plugin).

tests/test_pytest_plugin.py runs this project with pytester and ``-n 2``: the first test passes on
the verdict, the second fails on it (a capture phase too short to capture). Each records its
flight in $SWARM_PLUGIN_RECORD (when set) so the outer test can check that the two flew at the
same time on different ports.
"""

import json
import os
from pathlib import Path

SPEED = float(os.environ.get("SWARM_PLUGIN_SPEED", "3"))


def _record(name, r):
    out = os.environ.get("SWARM_PLUGIN_RECORD")
    if out:
        Path(out, f"{name}.json").write_text(json.dumps({
            "port_offset": r.port_offset, "started": r.started_unix_s, "ended": r.ended_unix_s,
            "run_dir": str(r.run_dir), "captured": r.captured, "rtf": r.rtf,
        }))


def test_ring_captures(swarm_flight):
    r = swarm_flight("missions/ring.toml", speed=SPEED, duration_s=60)
    _record("captures", r)
    assert r.captured and r.violations == 0 and r.flight_violations == 0 and r.min_s > 1.0
    assert r.all_landed, r.vehicles


def test_ring_captured_in_three_seconds(swarm_flight):
    r = swarm_flight("missions/ring.toml", speed=SPEED, duration_s=3, tables={"control": {"settle_hold_s": 2.0}})
    _record("too_short", r)
    assert r.captured
