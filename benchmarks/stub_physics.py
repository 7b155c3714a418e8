"""sitl_stub physics throughput: vehicle-steps per second and real-time factor vs N.

For N = 1, 10, 100, 1000 vehicles of one airframe, flying (half hovering on a position setpoint,
half on a velocity + z-position setpoint, so the whole cascade eq. 15-21 runs), this times
``Fleet.step`` at the default physics rate (one substep = control cascade + RK4 of eq. 8-13 +
ground contact for all N at once), and, in the same run, the baseline of stepping the vehicles
one by one: N separate ``Fleet`` objects of one vehicle each (the same functions on N = 1
arrays) in a Python loop. The speed-up is the ratio of vehicle-steps per second.

Real-time factor = simulated seconds per wall-clock second (> 1: faster than real time), one
process on one core.

Reproduce:  /work/venv/bin/python benchmarks/stub_physics.py [--airframe f450] [--rate 500]
The last line printed is one JSON object with all figures.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from swarmgcs.scenario.airframe import load_airframe
from swarmgcs.scenario.dynamics import DEFAULT_PHYSICS_RATE_HZ
from swarmgcs.scenario.fleet import Fleet

NAN = float("nan")


def _spawn(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.column_stack([rng.uniform(-100, 100, (n, 2)), rng.uniform(-20, -5, n)])


def _command(fleet: Fleet, offset: int = 0) -> None:
    for i in range(fleet.n):
        if (i + offset) % 2 == 0:
            fleet.set_setpoint(i, pos_ned_m=fleet.pos_ned_m[i] + [1.0, -1.0, -0.5], yaw_rad=0.3)
        else:
            fleet.set_setpoint(i, pos_ned_m=[NAN, NAN, fleet.pos_ned_m[i, 2]], vel_ned_m_s=[1.0, 0.5, NAN])


def bench_vectorised(airframe_name: str, n: int, rate_hz: float, sim_s: float) -> float:
    """Wall-clock seconds for ``sim_s`` of simulation of N vehicles in one Fleet."""
    fleet = Fleet(load_airframe(airframe_name), _spawn(n), physics_rate_hz=rate_hz)
    _command(fleet)
    fleet.step(10.0 / rate_hz)  # warm-up
    t0 = time.perf_counter()
    fleet.step(sim_s)
    return time.perf_counter() - t0


def bench_loop(airframe_name: str, n: int, rate_hz: float, substeps: int) -> float:
    """Wall-clock seconds for ``substeps`` substeps of N one-vehicle Fleets stepped in a loop."""
    af = load_airframe(airframe_name)
    spawn = _spawn(n)
    fleets = [Fleet(af, spawn[i : i + 1], physics_rate_hz=rate_hz) for i in range(n)]
    for i, f in enumerate(fleets):
        _command(f, offset=i)
        f.step(1.0 / rate_hz)  # warm-up
    h = 1.0 / rate_hz
    t0 = time.perf_counter()
    for _ in range(substeps):
        for f in fleets:
            f.step(h)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--airframe", default="crazyflie2")
    ap.add_argument("--rate", type=float, default=DEFAULT_PHYSICS_RATE_HZ, help="physics rate [Hz]")
    ap.add_argument("--sizes", default="1,10,100,1000")
    args = ap.parse_args()
    rate = args.rate
    sizes = [int(s) for s in args.sizes.split(",")]
    py = platform.python_version()
    print(f"sitl_stub physics benchmark: airframe {args.airframe}, {rate:g} Hz substeps, python {py}")
    print(f"{'N':>6} {'veh-steps/s':>13} {'RTF':>8} {'loop veh-steps/s':>17} {'loop RTF':>9} {'speed-up':>9}")
    rows = []
    for n in sizes:
        sim_s = 2.0 if n <= 100 else 1.0
        wall = bench_vectorised(args.airframe, n, rate, sim_s)
        substeps = round(sim_s * rate)
        vec_rate = n * substeps / wall
        loop_steps = max(5, round(3000 / n))
        loop_wall = bench_loop(args.airframe, n, rate, loop_steps)
        loop_rate = n * loop_steps / loop_wall
        row = {
            "n": n,
            "vehicle_steps_per_s": round(vec_rate),
            "real_time_factor": round(sim_s / wall, 3),
            "loop_vehicle_steps_per_s": round(loop_rate),
            "loop_real_time_factor": round(loop_steps / rate / loop_wall, 3),
            "speedup_vs_loop": round(vec_rate / loop_rate, 2),
        }
        rows.append(row)
        print(
            f"{n:>6} {row['vehicle_steps_per_s']:>13,} {row['real_time_factor']:>8.2f} "
            f"{row['loop_vehicle_steps_per_s']:>17,} {row['loop_real_time_factor']:>9.3f} "
            f"{row['speedup_vs_loop']:>8.1f}x"
        )
    n100 = next((r for r in rows if r["n"] == 100), None)
    print(
        json.dumps(
            {
                "benchmark": "stub_physics",
                "airframe": args.airframe,
                "physics_rate_hz": rate,
                "results": rows,
                "n100_faster_than_real_time": None if n100 is None else n100["real_time_factor"] > 1.0,
            }
        )
    )


if __name__ == "__main__":
    main()
