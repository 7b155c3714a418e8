"""Does a flight's reported velocity agree with the rate of its reported position?

For each run folder (``flight.mcap``, ``/vehicle/N/telemetry``: the LOCAL_POSITION_NED the ground
station flew on, in the mission frame), over sliding 1 s windows (every 0.5 s) of each vehicle:
|Δposition/Δt − mean velocity| (horizontal), split by phase (CAPTURE, and PREFLIGHT on the
ground). docs/px4.md ("Closing on the distancing ellipsoid") has what PX4 v1.16 SIH gave.

    python benchmarks/telemetry_consistency.py runs/20261221-192908-px4_sitl [...]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from swarmgcs.flightlog.reader import read_flightlog


def disagreement(run_dir: Path, window_s: float = 1.0, step_s: float = 0.5) -> dict[str, np.ndarray]:
    """Per phase, the |Δpos/Δt − mean vel| (m/s) of every full window of every vehicle."""
    log = read_flightlog(run_dir / "flight.mcap")
    out: dict[str, list[float]] = {}
    for topic, recs in log.items():
        if not (topic.startswith("/vehicle/") and topic.endswith("/telemetry")) or len(recs) < 5:
            continue
        t = np.array([r[0] for r in recs])
        pos = np.array([r[1]["pos_enu_m"][:2] for r in recs], dtype=float)
        vel = np.array([r[1]["vel_enu_m_s"][:2] for r in recs], dtype=float)
        phase = np.array([str(r[1].get("mission_state")) for r in recs])
        for a in np.arange(t[0], t[-1] - window_s, step_s):
            idx = np.flatnonzero((t >= a) & (t < a + window_s))
            if idx.size < 5 or len(set(phase[idx])) != 1:
                continue
            i0, i1 = idx[0], idx[-1]
            rate = (pos[i1] - pos[i0]) / (t[i1] - t[i0])
            out.setdefault(str(phase[i0]), []).append(float(np.linalg.norm(rate - vel[idx].mean(axis=0))))
    return {k: np.array(v) for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run folders (with flight.mcap)")
    args = ap.parse_args()
    print("| run | phase | windows | median m/s | 90th pct m/s | max m/s |\n|---|---|---|---|---|---|")
    for run in args.runs:
        for phase, d in sorted(disagreement(run).items()):
            if phase in ("CAPTURE", "PREFLIGHT"):
                p50, p90 = np.median(d), np.percentile(d, 90)
                print(f"| {run.name} | {phase} | {d.size} | {p50:.2f} | {p90:.2f} | {d.max():.2f} |")


if __name__ == "__main__":
    main()
