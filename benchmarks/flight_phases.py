"""Where a test flight's wall time goes, phase by phase (docs/results.md, "Suite time").

Flies the default suite's typical flight (``tests/test_e2e.py::test_capture_scenario[static6-feedback]``:
the bundled compare_static6 mission at 3×, settle hold 10 s, end on capture) through the same
harness the tests use (``tests/gcs_e2e_util.py``: ``swarmgcs start`` as a child, a Zenoh truth
recorder on the simulator) and splits its wall time with the child's console lines (stamped as
they arrive) and gcs.log (stamped by the ground station):

    start -> simulator up      interpreter start, imports, mission load, simulator child started and ready
    simulator up -> heartbeat  Zenoh bus, MAVLink links, first heartbeat of every vehicle
    heartbeat -> armed         the vehicles' GPS fix / pre-arm (ready_delay_s of sim time)
    armed -> capture           take-off, pre-stream, OFFBOARD
    capture                    capture phase (settle hold)
    landing                    egress and landing, to the last vehicle DONE
    DONE -> verdict            links closed, simulator stopped, flight log closed, summary written
    verdict -> exit            the ground station's interpreter exit
    truth recorder close       the test side: its Zenoh session closed

    python benchmarks/flight_phases.py [--runs 1] [--speed 3] [--mission compare_static6]

Run it under the flight lock on a shared machine (``flock /tmp/swarmgcs-e2e.lock python ...``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import re
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from gcs_e2e_util import (
    SWARMGCS,
    Child,
    TruthRecorder,
    bundled,
    child_pids,
    cpu_seconds,
    find_run_dir,
    sitl_rtf,
    stub_zenoh_from_ready,
    wait_ports_free,
    write_mission,
)

from swarmgcs.testing import reserve_port_offset, stub_ports

_LOG_RE = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) \S+ \S+: (.*)$")


class StampedChild(Child):
    """A Child whose console lines carry their arrival time (time.time())."""

    def __init__(self, argv: list[str], **kw: Any) -> None:
        self.stamps: list[tuple[float, str, str]] = []
        super().__init__(argv, **kw)

    def _pump(self, stream: Any, buf: list[str]) -> None:
        name = "out" if buf is self.out else "err"
        for line in stream:
            with self._cond:
                self.stamps.append((time.time(), name, line.rstrip("\n")))
                buf.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()


def _gcs_log(run_dir: Path) -> list[tuple[float, str]]:
    out = []
    for line in (run_dir / "gcs.log").read_text(errors="replace").splitlines():
        m = _LOG_RE.match(line)
        if m:
            t = dt.datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()
            out.append((t, m.group(2)))
    return out


def _last(log: list[tuple[float, str]], pattern: str, n: int | None = None) -> float:
    """Time of the n-th match (all vehicles: the last of them); nan if absent."""
    hits = [t for t, msg in log if re.search(pattern, msg)]
    if not hits:
        return float("nan")
    return hits[-1] if n is None else hits[min(n, len(hits)) - 1]


class CpuSampler:
    """CPU seconds of the ground station and of its simulator child, sampled every 0.5 s until stopped."""

    def __init__(self, gcs_pid: int) -> None:
        import threading

        self.gcs_pid = gcs_pid
        self.gcs_s = 0.0
        self.sim_s = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.5):
            try:
                self.gcs_s = cpu_seconds(self.gcs_pid)
                sims = child_pids(self.gcs_pid)
                if sims:
                    self.sim_s = max(self.sim_s, sum(cpu_seconds(p) for p in sims))
            except (OSError, IndexError, ValueError):
                continue

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


def fly_once(mission_name: str, speed: float, offset: int, work: Path, profile: Path | None = None) -> dict[str, float]:
    base = bundled(mission_name)
    n = int(base["fleet"]["count"])
    mission = {**base, "sitl": {"airframe": "f450", "speed": speed, "port_offset": offset},
               "control": {**base.get("control", {}), "setpoint_mode": "feedback", "settle_hold_s": 10.0}}
    path = write_mission(work / f"{mission_name}.toml", mission)
    t_ports = time.time()
    if not wait_ports_free(stub_ports(offset, n), 120.0):
        raise SystemExit(f"ports of offset {offset} busy")
    t0 = time.time()
    cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    gcs = SWARMGCS if profile is None else [sys.executable, "-m", "cProfile", "-o", str(profile), "-m", "swarmgcs"]
    ch = StampedChild([*gcs, "start", str(path), "--no-live"], cwd=work)
    sampler = CpuSampler(ch.pid)
    try:
        m = ch.wait_line(r"simulator up \((.*)\)\s*$", 60.0)
        assert m is not None, ch.tail()
        t_up = time.time()
        zp = stub_zenoh_from_ready(m.group(1))
        assert zp is not None
        rec = TruthRecorder(prefix=zp[1], connect=zp[0]).__enter__()
        code = ch.wait_exit(240.0)
        t_exit = time.time()
        sampler.stop()
        assert code is not None, ch.tail()
        t_close0 = time.time()
        rec.__exit__(None, None, None)
        t_close1 = time.time()
        ch.join_output()
    finally:
        ch.stop()
    cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    run_dir = find_run_dir(ch.out)
    assert run_dir is not None, ch.tail()
    run_dir = run_dir if run_dir.is_absolute() else work / run_dir
    log = _gcs_log(run_dir)
    verdict = next(t for t, s, line in ch.stamps if s == "out" and "run folder:" in line)
    t_hb = _last(log, r"first heartbeat", n)
    t_arm = _last(log, r"PREFLIGHT -> ARM", n)
    t_cap = _last(log, r"capture_started")
    t_over = _last(log, r"capture_over")
    t_done = _last(log, r"-> DONE", n)
    phases = {
        "ports free (before start)": t0 - t_ports,
        "start -> simulator up": t_up - t0,
        "simulator up -> heartbeat": t_hb - t_up,
        "heartbeat -> armed": t_arm - t_hb,
        "armed -> capture": t_cap - t_arm,
        "capture": t_over - t_cap,
        "landing": t_done - t_over,
        "DONE -> verdict": verdict - t_done,
        "verdict -> exit": t_exit - verdict,
        "truth recorder close": t_close1 - t_close0,
        "total": t_close1 - t_ports,
        "CPU s (ground station + simulator)": (cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime),
        "  of which ground station (sampled)": sampler.gcs_s,
        "  of which simulator (sampled)": sampler.sim_s,
    }
    sim_t = re.search(r"stopped at t=(\S+) s", sitl_rtf(run_dir))
    sim_s = float(sim_t.group(1)) if sim_t else float("nan")
    phases["simulated s (the simulator's clock)"] = sim_s
    phases["ground station CPU s per sim s"] = sampler.gcs_s / sim_s
    phases["simulator CPU s per sim s"] = sampler.sim_s / sim_s
    print(f"  exit {code}; {sitl_rtf(run_dir)}", file=sys.stderr)
    return phases


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mission", default="compare_static6")
    ap.add_argument("--speed", type=float, default=3.0)
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--profile", type=Path, default=None, help="cProfile the ground station into this file")
    args = ap.parse_args()
    rows = []
    n = int(bundled(args.mission)["fleet"]["count"])
    for _ in range(args.runs):
        with tempfile.TemporaryDirectory(prefix="flight_phases_") as d, reserve_port_offset(n) as res:
            rows.append(fly_once(args.mission, args.speed, res.offset, Path(d), args.profile))
    print(f"{args.mission} at {args.speed:g}x, {args.runs} run(s): wall seconds per phase")
    for key in rows[0]:
        vals = [r[key] for r in rows]
        print(f"  {key:36s} " + "  ".join(f"{v:6.2f}" for v in vals))


if __name__ == "__main__":
    main()
