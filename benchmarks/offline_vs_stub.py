"""Offline prediction of a stub flight: ``swarmgcs sim``'s quadrotor model (the stub's airframe,
the ground station's controller and judge) started where the live capture started and run as long
as it lasted; prints live vs offline capture-phase figures.

    swarmgcs start MISSION --no-live            # a flight on the stub: note its run folder
    python benchmarks/offline_vs_stub.py MISSION RUN_DIR [RUN_DIR ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from swarmgcs.config import load_mission
from swarmgcs.sim import predict_flight


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mission")
    ap.add_argument("run_dirs", nargs="+", type=Path)
    args = ap.parse_args()
    mission = load_mission(args.mission)
    for rd in args.run_dirs:
        live = json.loads((rd / "summary.json").read_text())
        off = predict_flight(mission, live)
        row = {
            "mission": mission.name, "run_dir": str(rd),
            "min_s": {"stub": live["min_ellipsoidal_distance"], "offline": off.min_ellipsoidal_distance},
            "settle_s": {"stub": live["settle_time_s"], "offline": off.settle_time_s},
            "min_separation_m": {"stub": live["min_separation_m"], "offline": off.min_separation_m},
        }  # fmt: skip
        print(json.dumps(row))


if __name__ == "__main__":
    main()
