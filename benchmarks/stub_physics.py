"""sitl_stub physics throughput: vehicle-steps per second and real-time factor vs N.

For N = 1, 10, 100, 1000 vehicles of one airframe, flying (half hovering on a position setpoint,
half on a velocity + z-position setpoint, so the whole cascade eq. 15-21 runs), this times
``Fleet.step`` at the default physics rate (one substep = control cascade + RK4 of eq. 8-13 +
ground contact for all N at once), and, in the same run, the baseline of stepping the vehicles
one by one: N separate ``Fleet`` objects of one vehicle each (the same functions on N = 1
arrays) in a Python loop. The speed-up is the ratio of vehicle-steps per second.

Real-time factor = simulated seconds per wall-clock second (> 1: faster than real time), one
process on one core.

Second table (``--cpu-sizes``, default 6 and 100): CPU seconds per simulated second of
``Fleet.step`` as the simulator runs it (F450 at the stub's 250 Hz world rate, one substep per
tick), flying (the load above) and landed (every vehicle resting on the ground, disarmed: the wait
before take-off). ``--compare REV`` prints the same table for the physics code of git revision
REV (its ``swarmgcs`` package exported to a temporary folder and run in a subprocess), back to
back with today's on the same machine.

Reproduce:  python benchmarks/stub_physics.py [--airframe f450] [--rate 500] [--compare REV]
The last line printed is one JSON object with all figures.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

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


def bench_cpu(n: int, *, flying: bool, sim_s: float, airframe_name: str = "f450", rate_hz: float = 250.0) -> float:
    """CPU seconds per simulated second of ``Fleet.step`` in one-tick calls, as ``World.step_once`` makes them."""
    spawn = _spawn(n)
    if not flying:
        spawn[:, 2] = 0.0  # on the ground: resting, disarmed
    fleet = Fleet(load_airframe(airframe_name), spawn, physics_rate_hz=rate_hz)
    if flying:
        _command(fleet)
    h = 1.0 / rate_hz
    for _ in range(10):
        fleet.step(h)  # warm-up
    ticks = round(sim_s * rate_hz)
    t0 = time.process_time()
    for _ in range(ticks):
        fleet.step(h)
    return (time.process_time() - t0) / (ticks * h)


def cpu_table(sizes: list[int]) -> list[dict[str, Any]]:
    rows = []
    for n in sizes:
        for flying in (True, False):
            sim_s = 4.0 if n <= 10 else 2.0
            rows.append({"n": n, "state": "flying" if flying else "landed",
                         "cpu_s_per_sim_s": round(bench_cpu(n, flying=flying, sim_s=sim_s), 4)})
    return rows


def cpu_table_of_revision(rev: str, sizes: list[int]) -> list[dict[str, Any]]:
    """``cpu_table`` run on revision ``rev``'s swarmgcs package (exported with git archive)."""
    root = Path(__file__).resolve().parent.parent
    with tempfile.TemporaryDirectory(prefix="stub_physics_") as tmp:
        archive = subprocess.run(["git", "-C", str(root), "archive", rev, "swarmgcs", "config"], check=True,
                                 capture_output=True, timeout=60).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True, timeout=60)
        env = {**os.environ, "PYTHONPATH": tmp}
        code = (f"import sys, json; sys.path.insert(0, {tmp!r}); import swarmgcs; "
                f"assert swarmgcs.__file__.startswith({tmp!r}), swarmgcs.__file__; "
                f"sys.path.insert(1, {str(Path(__file__).resolve().parent)!r}); import stub_physics; "
                f"print(json.dumps(stub_physics.cpu_table({sizes!r})))")
        out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, env=env,
                             timeout=600, cwd=tmp).stdout
    return list(json.loads(out.strip().splitlines()[-1]))


def _print_cpu(title: str, rows: list[dict[str, Any]]) -> None:
    print(title)
    print(f"{'N':>6} {'state':>8} {'CPU-s per sim-s':>16} {'per vehicle':>12}")
    for r in rows:
        print(f"{r['n']:>6} {r['state']:>8} {r['cpu_s_per_sim_s']:>16.4f} {r['cpu_s_per_sim_s'] / r['n']:>12.5f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--airframe", default="crazyflie2")
    ap.add_argument("--rate", type=float, default=DEFAULT_PHYSICS_RATE_HZ, help="physics rate [Hz]")
    ap.add_argument("--sizes", default="1,10,100,1000")
    ap.add_argument("--cpu-sizes", default="6,100", help="fleet sizes of the CPU table ('' to skip it)")
    ap.add_argument("--compare", metavar="REV", help="also run the CPU table on git revision REV's physics")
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
    cpu_sizes = [int(s) for s in args.cpu_sizes.split(",") if s]
    cpu_rows = cpu_table(cpu_sizes) if cpu_sizes else []
    if cpu_rows:
        _print_cpu("Fleet.step CPU, F450, 250 Hz, one tick per call (this tree):", cpu_rows)
    base_rows = cpu_table_of_revision(args.compare, cpu_sizes) if args.compare and cpu_sizes else []
    if base_rows:
        _print_cpu(f"same, physics of revision {args.compare}:", base_rows)
        for new, old in zip(cpu_rows, base_rows, strict=True):
            print(f"  N={new['n']} {new['state']}: {old['cpu_s_per_sim_s'] / new['cpu_s_per_sim_s']:.2f}x less CPU")
    n100 = next((r for r in rows if r["n"] == 100), None)
    print(
        json.dumps(
            {
                "benchmark": "stub_physics",
                "airframe": args.airframe,
                "physics_rate_hz": rate,
                "results": rows,
                "cpu": cpu_rows,
                "cpu_baseline": {"revision": args.compare, "rows": base_rows} if base_rows else None,
                "n100_faster_than_real_time": None if n100 is None else n100["real_time_factor"] > 1.0,
            }
        )
    )


if __name__ == "__main__":
    main()
