"""Verdict and min s of bundled missions flown on the bundled simulator at several speeds: do the
faster-than-real-time verdicts agree with real time on this machine?

Each flight goes through swarmgcs.testing.fly_mission (what the ``swarm_flight`` pytest fixture
runs): its own port offset, ``swarmgcs start`` as a child, the verdict of summary.json, and the
simulator's achieved real-time factor checked: a flight whose simulator did not hold its speed
(below 90 % of it, or a stall) prints "too slow" with what it achieved, not a verdict. Flights run
one after another (run it alone on the machine: under the flight lock on a shared one).

    python benchmarks/speed_table.py                                   # the default missions, speeds 1 5 10 20
    python benchmarks/speed_table.py --missions quickstart --speeds 1 20
    python benchmarks/speed_table.py --missions all                    # every bundled mission with [sitl]

Prints one Markdown row per mission and speed as it goes, then one JSON object (every row).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any

from swarmgcs.config import bundled_mission_dir
from swarmgcs.testing import FlightError, MachineTooSlow, fly_mission

DEFAULT_MISSIONS = ["quickstart", "quickstart_signed", "paper_mrs_moving", "compare_flower3", "sensing_flower3"]
SPEEDS = [1.0, 5.0, 10.0, 20.0]


def flyable() -> list[str]:
    """Bundled missions that fly on the bundled simulator ([sitl], no [[vehicles]])."""
    out = []
    for p in sorted(bundled_mission_dir().glob("*.toml")):
        d = tomllib.loads(p.read_text())
        if "sitl" in d and not d.get("vehicles"):
            out.append(p.stem)
    return out


def row(mission: str, speed: float, work: Path) -> dict[str, Any]:
    t0 = time.monotonic()
    try:
        r = fly_mission(mission, work / f"{mission}-{speed:g}", speed=speed)
    except MachineTooSlow as err:
        return {"mission": mission, "speed": speed, "verdict": "too slow", "note": err.reason,
                "wall_s": round(time.monotonic() - t0, 1)}
    except FlightError as err:
        return {"mission": mission, "speed": speed, "verdict": "no verdict", "note": str(err).splitlines()[0],
                "wall_s": round(time.monotonic() - t0, 1)}
    verdict = ("CAPTURED" if r.captured else "NOT captured") + ("" if r.success else " (not successful)")
    return {"mission": mission, "speed": speed, "verdict": verdict, "captured": r.captured, "success": r.success,
            "min_s": r.min_s, "min_s_flight": r.min_s_flight, "settle_s": r.settle_time_s,
            "violations": r.violations, "flight_violations": r.flight_violations, "rtf": r.rtf, "stalls": r.stalls,
            "wall_s": round(time.monotonic() - t0, 1)}


def fmt(x: float | None, spec: str) -> str:
    return "–" if x is None else format(x, spec)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--missions", nargs="+", default=DEFAULT_MISSIONS, help="bundled mission names, or 'all'")
    ap.add_argument("--speeds", nargs="+", type=float, default=SPEEDS)
    args = ap.parse_args()
    missions = flyable() if args.missions == ["all"] else args.missions
    rows = []
    print("| mission | speed | verdict | min s (capture) | min s (flight) | settle (s) | violations | "
          "achieved rtf | wall (s) |")
    print("|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory(prefix="speed-table-") as tmp:
        for m in missions:
            for sp in args.speeds:
                r = row(m, sp, Path(tmp))
                rows.append(r)
                if "min_s" in r:
                    print(f"| {m} | {sp:g} | {r['verdict']} | {fmt(r['min_s'], '.3f')} | "
                          f"{fmt(r['min_s_flight'], '.3f')} | {fmt(r['settle_s'], '.1f')} | "
                          f"{r['violations']} / {r['flight_violations']} | {fmt(r['rtf'], '.2f')} | "
                          f"{r['wall_s']:.0f} |", flush=True)
                else:
                    print(f"| {m} | {sp:g} | {r['verdict']}: {r['note']} | | | | | | {r['wall_s']:.0f} |", flush=True)
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
