"""Monte-Carlo of the closing-speed guard on the stub's airframe: elliptical rings, moving targets,
the paper's MRS gains (alpha = 11.57, beta = 10, gamma = 1, 2.5 kg), random bounded estimate errors.

Each scenario is a bundled F450 mission with its distancing circle replaced by an ellipse of
semi-axes ``--axes`` (default 8 x 6 m; c = 1.5 as bundled), flown by ``swarmgcs sim``'s quadrotor
model (``[sim] model = "quadrotor"``: the stub's F450 airframe and PX4-like cascade, the ground
station's own controller and judge) for ``--seeds`` seeds (spawn points and error realisation;
the seeds of one scenario fly side by side in one vectorised fleet, each seed's agents on their
own) and every guard candidate of ``--guards``
(``closing_rate_s:closing_margin_m[:closing_lag_s[:closing_lag_gain]]``; the lag and gain default
to 0 and 1: the command-only guard). Scenario ``px4_circle`` is config/missions/px4_sitl.toml
(4 vehicles, its own 5 m circle kept, a 15 m circle at 1.5 m/s). ``--drag-per-s`` gives the F450
another linear drag per unit mass (the stub's F450: 0.12 s⁻¹; PX4 SIH's quadrotor, KDV 1 N s/m on
1 kg: 1.0 s⁻¹, which its slow velocity integrator fights, docs/px4.md). Prints one JSON line per
run and a markdown table per guard (min s over every seed, violations, settle time).

    python benchmarks/guard_montecarlo.py --seeds 20 --jobs 2 \
        --guards 1.0:0.3,2.0:0.0,1.0:0.0,0.5:0.3,0.0:0.0,0.5:0.6,0.3:0.3
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from swarmgcs.config import bundled_mission_dir, load_mission, mission_from_dict

SCENARIOS = {
    # name: (bundled mission, what moves)
    "mrs_line": ("paper_mrs_moving", "line, 2.83 m/s"),
    "circle6": ("compare_circle6", "circle r 10 m, 1 m/s"),
    "circle6_split": ("compare_circle6_split", "circle r 10 m, 1 m/s, two groups"),
    "flower3": ("compare_flower3", "hypotrochoid"),
    "px4_circle": ("px4_sitl", "circle r 15 m, 1.5 m/s, 5 m circle"),
}
KEEP_P = {"px4_circle"}  # flown with the mission's own distancing ellipsoid


@dataclass(frozen=True)
class Job:
    scenario: str
    seeds: tuple[int, ...]
    rate_s: float
    margin_m: float
    axes_m: tuple[float, float]
    duration_s: float
    lag_s: float = 0.0
    lag_gain: float = 1.0
    airframe: str = "f450"


def _mission(job: Job) -> Any:
    path = bundled_mission_dir() / f"{SCENARIOS[job.scenario][0]}.toml"
    data = load_mission(str(path)).model_dump()
    a, b = job.axes_m
    if job.scenario not in KEEP_P:
        data["capture"]["P"] = [[1.0 / a**2, 0.0], [0.0, 1.0 / b**2]]
    data["capture"].update(closing_rate_s=job.rate_s, closing_margin_m=job.margin_m, closing_lag_s=job.lag_s,
                           closing_lag_gain=job.lag_gain)  # fmt: skip
    data.pop("vehicles", None)  # px4_sitl's real-vehicle URLs: the offline model flies its fleet
    data["sim"].update(model="quadrotor", airframe=job.airframe, duration_s=job.duration_s)
    return mission_from_dict(data)


def _airframe(drag_per_s: float | None, out_dir: Path) -> str:
    """The F450, or the F450 with ``drag_per_s`` × its mass of linear drag (a file in ``out_dir``)."""
    if drag_per_s is None:
        return "f450"
    from swarmgcs.scenario.airframe import airframe_search_dirs, load_airframe

    af = load_airframe("f450")
    src = next(d / "f450.toml" for d in airframe_search_dirs() if (d / "f450.toml").is_file()).read_text()
    drag = drag_per_s * af.mass_kg
    lines = [f"drag_N_s_m = [{drag}, {drag}, {drag}]" if ln.startswith("drag_N_s_m") else ln for ln in src.splitlines()]
    path = out_dir / f"f450_drag{drag_per_s:g}.toml"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def run(job: Job) -> list[dict[str, Any]]:
    """Every seed of one scenario and guard, flown side by side (swarmgcs.sim.run_mission_quadrotor_seeds)."""
    from swarmgcs.sim import run_mission_quadrotor_seeds

    r = run_mission_quadrotor_seeds(_mission(job), job.seeds)
    return [
        {
            "scenario": job.scenario, "seed": seed, "closing_rate_s": job.rate_s, "closing_margin_m": job.margin_m,
            "closing_lag_s": job.lag_s, "closing_lag_gain": job.lag_gain, "airframe": Path(job.airframe).stem,
            "captured": bool(r.captured[k]), "min_s": float(r.min_s[k]),
            "violations": int(r.distancing_violations[k]),
            "settle_s": None if not np.isfinite(r.settle_time_s[k]) else float(r.settle_time_s[k]),
            "min_separation_m": float(r.min_separation_m[k]), "flight_min_s": float(r.flight_min_s[k]),
            "guard_active_s": float(r.guard_active_s[k]),
        }
        for k, seed in enumerate(job.seeds)
    ]  # fmt: skip


def _table(rows: list[dict[str, Any]]) -> str:
    out = ["| scenario | target | seeds | captured | violations | min s | 5th pct of per-seed min s "
           "| settle s median / max | min separation m | guard active, agent·s median |",
           "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, (_, what) in SCENARIOS.items():
        rs = [r for r in rows if r["scenario"] == name]
        if not rs:
            continue
        mins = np.array([r["min_s"] for r in rs])
        settle = [r["settle_s"] for r in rs if r["settle_s"] is not None]
        st = f"{np.median(settle):.1f} / {max(settle):.1f}" if settle else "-"
        out.append(f"| {name} | {what} | {len(rs)} | {sum(r['captured'] for r in rs)} | "
                   f"{sum(r['violations'] for r in rs)} | {mins.min():.3f} | {np.percentile(mins, 5):.3f} | "
                   f"{st} | {min(r['min_separation_m'] for r in rs):.2f} | "
                   f"{np.median([r['guard_active_s'] for r in rs]):.0f} |")  # fmt: skip
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    ap.add_argument("--guards", default="0.5:0.3:0.8:1",
                    help="rate_s:margin_m[:lag_s[:lag_gain]],... (default: the chosen one)")
    ap.add_argument("--drag-per-s", type=float, default=None,
                    help="linear drag per unit mass of the F450, s⁻¹ (default: the F450's own, 0.12; PX4 SIH: 1.0)")
    ap.add_argument("--axes", default="8,6", help="semi-axes of the distancing ellipse, m")
    ap.add_argument("--duration", type=float, default=30.0, help="capture phase, s")
    ap.add_argument("--jobs", type=int, default=1)
    args = ap.parse_args()
    a, b = (float(x) for x in args.axes.split(","))
    guards = [(*g, 0.0, 1.0)[:4] for g in (tuple(float(x) for x in spec.split(":")) for spec in args.guards.split(","))]
    seeds = tuple(range(args.first_seed, args.first_seed + args.seeds))
    import tempfile

    tmp = Path(tempfile.mkdtemp(prefix="guard_mc_"))
    airframe = _airframe(args.drag_per_s, tmp)
    jobs = [Job(s, seeds, g[0], g[1], (a, b), args.duration, g[2], g[3], airframe)
            for g in guards for s in args.scenarios.split(",")]  # fmt: skip
    rows: list[dict[str, Any]] = []
    with ProcessPoolExecutor(max_workers=args.jobs) as ex:
        for batch in ex.map(run, jobs):
            for row in batch:
                rows.append(row)
                print(json.dumps(row), flush=True)
    for rate, margin, lag, gain in guards:
        sel = [r for r in rows if (r["closing_rate_s"], r["closing_margin_m"], r["closing_lag_s"],
                                   r["closing_lag_gain"]) == (rate, margin, lag, gain)]  # fmt: skip
        print(f"\nguard closing_rate_s = {rate}, closing_margin_m = {margin}, closing_lag_s = {lag}, "
              f"closing_lag_gain = {gain}, ellipse {a} x {b} m, airframe {Path(airframe).stem}, "
              f"capture {args.duration} s\n{_table(sel)}")  # fmt: skip
    sys.stdout.flush()


if __name__ == "__main__":
    main()
