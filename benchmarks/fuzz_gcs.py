"""Fuzz the ground station's MAVLink ports during a real 4-vehicle stub capture.

``swarmgcs start`` flies the quickstart (4 F450s on its own ``sitl_stub`` child) while this script
throws ``--frames`` mutated MAVLink frames (default 10⁵) at every vehicle port of the ground
station, from the vehicles' own addresses and from other ports:

- random bytes; truncated frames; frames with flipped bytes (bad CRC, broken headers);
- valid-CRC frames with absurd fields, with the vehicle's own sysid from its own address (what only
  the plausibility gate can catch): non-finite, out-of-range, 500 m jumps, time going backwards or
  100 s ahead in LOCAL_POSITION_NED; latitudes beyond ±90° in GLOBAL_POSITION_INT, HOME_POSITION
  and GPS_GLOBAL_ORIGIN; non-finite ATTITUDE; HEARTBEATs with a system_status that does not exist
  or another autopilot;
- plausible forgeries (heartbeats in any mode, armed or not; positions; COMMAND_ACKs) with real
  sysids from other ports (what the pinned addresses catch), and phantom sysids from anywhere.

To send from a vehicle's own address, each vehicle's link runs through a relay (real UDP both ways):
the stub sends to the relay on PX4's port, the relay forwards from its own socket to the ground
station's port (the mission's ``[[vehicles]]`` URL) and back; the fuzz frames of "own address"
leave from that same socket.

Verdicts: 0 crashes (exit 0 or 1, no traceback in the console or gcs.log, 0 handler errors),
0 setpoints computed from a rejected sample (every telemetry sample in flight.mcap — what the law
was fed — finite and within 200 m, every setpoint finite, 0 setpoints refused), and the capture
still succeeds (summary.json ``success``). Prints frames/s thrown, the drops by reason from
summary.json and the verdict; the last line is one JSON object.

Reproduce (flies the simulator: hold the shared lock):
    flock /tmp/swarmgcs-e2e.lock python benchmarks/fuzz_gcs.py [--frames 100000] [--rate 6000]
        [--speed 1] [--port-offset 3500] [--seed 1]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import re
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from collections import Counter
from pathlib import Path
from typing import Any

from gcs_scale import _toml  # the benchmarks share one mission writer (run from benchmarks/)
from pymavlink.dialects.v20 import common as mav

from swarmgcs.config import bundled_mission_dir

N = 4
SWARMGCS = [sys.executable, "-c", "from swarmgcs.cli import main; main()"]
PHANTOMS = (5, 6, 42, 99, 200, 254)
ALL_CAPTURE = re.compile(r"^\[\s*[\d.]+ s\] " + " ".join(rf"uav{i}:CAPTURE" for i in range(N)) + r"\s*$")


# ------------------------------------------------------------------------------------ frames
def frame(msg: Any, sysid: int, compid: int = 1, seq: int = 0) -> bytes:
    enc = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    enc.seq = seq % 256
    return bytes(msg.pack(enc))


def plausible_message(rng: random.Random) -> Any:
    """A well-formed message a real vehicle could send (for forgeries and mutations)."""
    k = rng.randrange(6)
    t = rng.randrange(0, 2**32)
    if k == 0:
        return mav.MAVLink_heartbeat_message(2, 12, rng.choice([29, 157, 145, 93, 221]),
                                             rng.choice([0x00030000, 0x00060000, 0x06040000, 0x03040000, 0]),
                                             rng.choice([0, 3, 4, 5]), 3)
    if k == 1:
        return mav.MAVLink_local_position_ned_message(t, rng.uniform(-50, 50), rng.uniform(-50, 50),
                                                      rng.uniform(-20, 0), rng.uniform(-3, 3), rng.uniform(-3, 3), 0.0)
    if k == 2:
        return mav.MAVLink_command_ack_message(rng.choice([176, 400, 21, 22, 511, 512]), rng.randrange(0, 7),
                                               0, 0, 245, 190)
    if k == 3:
        return mav.MAVLink_extended_sys_state_message(0, rng.randrange(0, 5))
    if k == 4:
        return mav.MAVLink_global_position_int_message(t, 473977420 + rng.randrange(-1000, 1000), 85455940,
                                                       490000, 5000, 0, 0, 0, 0)
    text = b"fuzz " + bytes(rng.randrange(65, 90) for _ in range(8))
    return mav.MAVLink_statustext_message(rng.randrange(0, 8), text)


def absurd_static(rng: random.Random) -> tuple[str, Any]:
    """(expected drop, message) for absurd fields that need no live value."""
    nan, inf = math.nan, math.inf
    k = rng.randrange(8)
    if k == 0:
        vals = [1.0, 2.0, -5.0, 0.0, 0.0, 0.0]
        vals[rng.randrange(6)] = rng.choice([nan, inf, -inf])
        return "LOCAL_POSITION_NED:non_finite", mav.MAVLink_local_position_ned_message(rng.randrange(2**31), *vals)
    if k == 1:
        return "LOCAL_POSITION_NED:out_of_range", mav.MAVLink_local_position_ned_message(
            rng.randrange(2**31), rng.choice([1e6, -3e7, 1e30]), 0.0, -5.0, 0.0, 0.0, 0.0)
    if k == 2:
        return "GLOBAL_POSITION_INT:out_of_range", mav.MAVLink_global_position_int_message(
            rng.randrange(2**31), rng.choice([950_000_000, -2_000_000_000]), 85455940, 490000, 5000, 0, 0, 0, 0)
    if k == 3:
        return "HOME_POSITION:out_of_range", mav.MAVLink_home_position_message(
            -950_000_000, 85455940, 488000, 0.0, 0.0, 0.0, [1, 0, 0, 0], 0.0, 0.0, 0.0)
    if k == 4:
        return "GPS_GLOBAL_ORIGIN:out_of_range", mav.MAVLink_gps_global_origin_message(473977420, 1_900_000_000,
                                                                                        488000)
    if k == 5:
        return "ATTITUDE:non_finite", mav.MAVLink_attitude_message(rng.randrange(2**31), nan, 0.0, 0.0, 0.0, inf, 0.0)
    if k == 6:
        return "HEARTBEAT:out_of_range", mav.MAVLink_heartbeat_message(2, 12, 29, 0x03040000, rng.randrange(9, 256), 3)
    # another airframe or another autopilot than the vehicle's first heartbeat said (quad, PX4)
    return "HEARTBEAT:identity", mav.MAVLink_heartbeat_message(rng.choice([1, 13, 20]), 3, 157, 0x00030000, 4, 3)


# ------------------------------------------------------------------------------------ relays
class Relays:
    """One relay per vehicle (stub ⇄ relay ⇄ ground station), all served by one thread."""

    def __init__(self, offset: int) -> None:
        self.a: list[socket.socket] = []
        self.b: list[socket.socket] = []
        self.gcs_ports: list[int] = []
        self.stub_addr: list[tuple[str, int] | None] = [None] * N
        self.last_lp: list[Any] = [None] * N
        self.parsers = [mav.MAVLink(None) for _ in range(N)]
        for p in self.parsers:
            p.robust_parsing = True
        for i in range(N):
            a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            a.bind(("127.0.0.1", 14540 + offset + i))
            b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            b.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
            b.bind(("127.0.0.1", 0))
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
                probe.bind(("127.0.0.1", 0))
                self.gcs_ports.append(int(probe.getsockname()[1]))
            self.a.append(a)
            self.b.append(b)
        self.lock = threading.Lock()
        self.forwarded = 0
        self.to_stub: Counter[str] = Counter()
        """What reached the vehicles through the relays, by message type ("from <addr>" if not the GCS)."""
        self.up_parsers = [mav.MAVLink(None) for _ in range(N)]
        for p in self.up_parsers:
            p.robust_parsing = True
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="relays", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        socks = self.a + self.b
        while not self._stop.is_set():
            ready, _, _ = select.select(socks, [], [], 0.2)
            for sock in ready:
                try:
                    data, addr = sock.recvfrom(65535)
                except OSError:
                    continue
                if sock in self.a:
                    i = self.a.index(sock)
                    self.stub_addr[i] = (str(addr[0]), int(addr[1]))
                    for m in self.parsers[i].parse_buffer(data) or ():
                        if m.get_type() == "LOCAL_POSITION_NED":
                            with self.lock:
                                self.last_lp[i] = m
                    self.b[i].sendto(data, ("127.0.0.1", self.gcs_ports[i]))
                    self.forwarded += 1
                else:
                    i = self.b.index(sock)
                    if int(addr[1]) != self.gcs_ports[i]:
                        self.to_stub[f"from {addr[0]}:{addr[1]}"] += 1
                    for m in self.up_parsers[i].parse_buffer(data) or ():
                        t = m.get_type()
                        if t == "COMMAND_LONG":
                            t = f"COMMAND_LONG({m.command})"
                        self.to_stub[t] += 1
                    dest = self.stub_addr[i]
                    if dest is not None:
                        self.a[i].sendto(data, dest)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        for s in self.a + self.b:
            s.close()


# ------------------------------------------------------------------------------------ fuzzer
class Fuzzer:
    def __init__(self, relays: Relays, seed: int) -> None:
        self.relays = relays
        self.rng = random.Random(seed)
        self.others = []
        for _ in range(8):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            self.others.append(s)
        self.sent: Counter[str] = Counter()
        self.expected_gate: Counter[str] = Counter()
        self.send_errors = 0
        self.received_by_others = 0

    def one(self) -> None:
        rng = self.rng
        i = rng.randrange(N)
        port = self.relays.gcs_ports[i]
        own = rng.random() < 0.5
        sock = self.relays.b[i] if own else rng.choice(self.others)
        kind = rng.choices(["random", "truncated", "bitflip", "absurd", "forgery", "phantom"],
                           weights=[15, 15, 15, 30, 15, 10])[0]
        sysid = i + 1
        if kind == "random":
            data = rng.randbytes(rng.randrange(1, 280))
            if rng.random() < 0.3:
                data = b"\xfd" + data  # a MAVLink 2 magic in front of garbage
        elif kind in ("truncated", "bitflip"):
            full = frame(plausible_message(rng), rng.choice([sysid, *PHANTOMS]), seq=rng.randrange(256))
            if kind == "truncated":
                data = full[: rng.randrange(1, len(full))]
            else:
                buf = bytearray(full)
                # 1-3 distinct bits (two flips of one bit would give back the intact frame)
                for bit in rng.sample(range(8 * len(buf)), rng.randrange(1, 4)):
                    buf[bit // 8] ^= 1 << (bit % 8)
                data = bytes(buf)
        elif kind == "absurd":
            reason, msg = self._absurd(i)
            if own:
                self.expected_gate[reason] += 1
            data = frame(msg, sysid, seq=rng.randrange(256))
        elif kind == "forgery":
            if own:  # from the vehicle's own address a plausible forgery cannot be told apart: another sysid
                sid = rng.choice([s for s in range(1, N + 1) if s != sysid])
            else:
                sid = rng.choice(range(1, N + 1))
            data = frame(plausible_message(rng), sid, seq=rng.randrange(256))
        else:
            data = frame(plausible_message(rng) if rng.random() < 0.5 else
                         mav.MAVLink_heartbeat_message(2, 12, 29, 0x03040000, 3, 3), rng.choice(PHANTOMS))
        try:
            sock.sendto(data, ("127.0.0.1", port))
            self.sent[f"{kind}:{'own' if own else 'other'}"] += 1
        except OSError:  # a full send buffer: not thrown, not counted
            self.send_errors += 1

    def _absurd(self, i: int) -> tuple[str, Any]:
        rng = self.rng
        with self.relays.lock:
            m = self.relays.last_lp[i]
        if m is None or rng.random() < 0.5:
            return absurd_static(rng)
        t = int(m.time_boot_ms)
        k = rng.randrange(3)
        if k == 0:
            x = m.x + rng.choice([-1, 1]) * rng.uniform(500, 5000)
            return "LOCAL_POSITION_NED:jump", mav.MAVLink_local_position_ned_message(
                t + rng.randrange(1, 20), x, m.y, m.z, m.vx, m.vy, m.vz)
        if k == 1:
            return "LOCAL_POSITION_NED:time_backwards", mav.MAVLink_local_position_ned_message(
                max(t - rng.randrange(1000, 60_000), 0) if t > 1000 else 0, m.x, m.y, m.z, m.vx, m.vy, m.vz)
        return "LOCAL_POSITION_NED:time_forward", mav.MAVLink_local_position_ned_message(
            t + rng.randrange(100_000, 10_000_000), m.x, m.y, m.z, m.vx, m.vy, m.vz)

    def drain_others(self) -> None:
        for s in self.others:
            while True:
                try:
                    s.recvfrom(65535)
                except (BlockingIOError, OSError):
                    break
                self.received_by_others += 1

    def close(self) -> None:
        for s in self.others:
            s.close()


# ------------------------------------------------------------------------------------ mission
def write_mission(path: Path, offset: int, speed: float, gcs_ports: list[int]) -> Path:
    q = tomllib.loads((bundled_mission_dir() / "quickstart.toml").read_text())
    q["name"] = "fuzz_gcs"
    q["control"] = {**q["control"], "settle_hold_s": 20.0, "duration_s": 120.0}
    q["sitl"] = {"airframe": "f450", "speed": speed, "port_offset": offset}
    q["vehicles"] = [{"url": f"udpin://127.0.0.1:{gcs_ports[i]}", "sysid": i + 1} for i in range(N)]
    out = [f"{k} = {_toml(v)}" for k, v in q.items() if not isinstance(v, dict) and k != "vehicles"]
    for k, v in q.items():
        if isinstance(v, dict):
            out.append(f"\n[{k}]")
            out.extend(f"{kk} = {_toml(vv)}" for kk, vv in v.items())
    for v in q["vehicles"]:
        out.append(f"\n[[vehicles]]\nurl = {_toml(v['url'])}\nsysid = {v['sysid']}")
    path.write_text("\n".join(out) + "\n")
    return path


# ------------------------------------------------------------------------------------ checks
def flight_checks(run_dir: Path) -> dict[str, Any]:
    from swarmgcs.flightlog import read_flightlog

    log = read_flightlog(run_dir / "flight.mcap")
    bad_tel = bad_sp = n_tel = n_sp = 0
    for i in range(N):
        for _, rec in log.get(f"/vehicle/{i}/telemetry", []):
            n_tel += 1
            pos, vel = rec["pos_enu_m"], rec["vel_enu_m_s"]
            if not (all(math.isfinite(x) for x in (*pos, *vel)) and math.hypot(*pos[:2]) < 200.0
                    and abs(pos[2]) < 200.0 and math.hypot(*vel) < 40.0):
                bad_tel += 1
        for _, sp in log.get(f"/vehicle/{i}/setpoint", []):
            n_sp += 1
            if not all(x is None or math.isfinite(x) for k in ("vel_enu_m_s", "acc_enu_m_s2") for x in sp[k]):
                bad_sp += 1
    return {"telemetry_samples": n_tel, "implausible_telemetry_used": bad_tel, "setpoints": n_sp,
            "non_finite_setpoints": bad_sp}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--rate", type=float, default=6000.0, help="frames per second thrown")
    ap.add_argument("--speed", type=float, default=1.0)
    ap.add_argument("--port-offset", type=int, default=3500)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args(argv)
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="fuzz_gcs_"))
    workdir.mkdir(parents=True, exist_ok=True)
    relays = Relays(args.port_offset)
    fuzz = Fuzzer(relays, args.seed)
    mission = write_mission(workdir / "fuzz.toml", args.port_offset, args.speed, relays.gcs_ports)
    proc = subprocess.Popen([*SWARMGCS, "start", str(mission), "--no-live"], cwd=workdir, stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    lines: dict[str, list[str]] = {"out": [], "err": []}
    in_capture = threading.Event()

    def pump(stream: Any, key: str) -> None:
        for line in stream:
            lines[key].append(line.rstrip("\n"))
            if ALL_CAPTURE.search(line):
                in_capture.set()

    pumps = [threading.Thread(target=pump, args=(proc.stdout, "out"), daemon=True),
             threading.Thread(target=pump, args=(proc.stderr, "err"), daemon=True)]
    for t in pumps:
        t.start()
    thrown = 0
    t_throw = 0.0
    try:
        if not in_capture.wait(180.0):
            raise SystemExit(f"fuzz_gcs: the fleet never reached CAPTURE\n{lines['err'][-20:]}")
        print(f"fuzz_gcs: all {N} vehicles in CAPTURE; throwing {args.frames} frames at {args.rate:.0f}/s", flush=True)
        t0 = time.monotonic()
        pace = threading.Event()
        batch = max(1, int(args.rate / 100))
        while thrown < args.frames and proc.poll() is None:
            for _ in range(batch):
                fuzz.one()
            thrown = sum(fuzz.sent.values())
            due = t0 + thrown / args.rate
            wait = due - time.monotonic()
            if wait > 0:
                pace.wait(wait)  # a rate generator, not a synchronisation
            fuzz.drain_others()
        t_throw = time.monotonic() - t0
        print(f"fuzz_gcs: thrown {thrown} frames in {t_throw:.1f} s ({thrown / max(t_throw, 1e-9):.0f} frames/s)",
              flush=True)
        code = proc.wait(timeout=400.0)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        code = None
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=30)
        for t in pumps:
            t.join(5.0)
        fuzz.drain_others()
        fuzz.close()
        relays.close()
    run_dir = None
    for line in lines["out"]:
        m = re.search(r"run folder: (.+)$", line)
        if m:
            run_dir = Path(m.group(1).strip())
            run_dir = run_dir if run_dir.is_absolute() else workdir / run_dir
    summary = json.loads((run_dir / "summary.json").read_text()) if run_dir else {}
    gcs_log = (run_dir / "gcs.log").read_text(errors="replace") if run_dir else ""
    console = "\n".join(lines["out"] + lines["err"])
    tracebacks = console.count("Traceback") + gcs_log.count("Traceback")
    checks = flight_checks(run_dir) if run_dir else {}
    rej = summary.get("mavlink_rejected", {})
    by_reason: Counter[str] = Counter()
    for v in (rej.get("vehicles") or {}).values():
        if v:
            by_reason.update(v["rejected"])
    refused = sum(v["setpoints_refused"] for v in (rej.get("vehicles") or {}).values() if v)
    conn_totals: Counter[str] = Counter()
    for c in (rej.get("connections") or {}).values():  # counters, and the signing ones by reason (dicts)
        conn_totals.update({k: n for k, n in c.items() if isinstance(n, int)})
    crashes = int(code not in (0, 1)) + tracebacks + conn_totals.get("handler_errors", 0)
    unsafe = checks.get("implausible_telemetry_used", 1) + checks.get("non_finite_setpoints", 1) + refused
    # per message type: the reason of a live-valued sample can shift (a genuine sample that overtakes
    # it turns an intended jump into time_backwards); what matters is that every one was dropped
    expected_by_type: Counter[str] = Counter()
    dropped_by_type: Counter[str] = Counter()
    for k, n in fuzz.expected_gate.items():
        expected_by_type[k.split(":")[0]] += n
    for k, n in by_reason.items():
        dropped_by_type[k.split(":")[0]] += n
    gate_missed = {k: n - dropped_by_type.get(k, 0) for k, n in expected_by_type.items()
                   if dropped_by_type.get(k, 0) < n}
    verdict = {
        "crashes": crashes,
        "setpoints_from_rejected_samples": unsafe,
        "captured": summary.get("captured"),
        "success": summary.get("success"),
        "exit_code": code,
        "pass": bool(crashes == 0 and unsafe == 0 and summary.get("success") and thrown >= args.frames
                     and not gate_missed and fuzz.received_by_others == 0),
    }
    print(f"fuzz_gcs: sent by kind: {dict(sorted(fuzz.sent.items()))}")
    print(f"fuzz_gcs: dropped per vehicle by reason: {dict(sorted(by_reason.items()))}")
    print(f"fuzz_gcs: per connection: {dict(sorted(conn_totals.items()))}")
    expected = dict(sorted(fuzz.expected_gate.items()))
    print(f"fuzz_gcs: gate drops expected from the own-address absurd frames: {expected}"
          f"{'' if not gate_missed else f'; MISSED {gate_missed}'}")
    print(f"fuzz_gcs: flight log: {checks}; setpoints refused {refused}; forgers received {fuzz.received_by_others}")
    print(f"fuzz_gcs: the ground station sent the vehicles: {dict(sorted(relays.to_stub.items()))}")
    print(f"fuzz_gcs: verdict: exit {code}, {crashes} crashes, {unsafe} setpoints from rejected samples, captured "
          f"{summary.get('captured')}, success {summary.get('success')}, "
          f"min s {summary.get('min_ellipsoidal_distance')}, run {run_dir}")
    print(json.dumps({
        "benchmark": "fuzz_gcs", "frames_thrown": thrown, "throw_s": round(t_throw, 2),
        "frames_per_s": round(thrown / t_throw, 1) if t_throw > 0 else None, "rate_asked": args.rate,
        "speed": args.speed, "seed": args.seed, "sent": dict(fuzz.sent), "send_errors": fuzz.send_errors,
        "dropped_by_reason": dict(by_reason), "connections": dict(conn_totals),
        "expected_gate_drops": dict(fuzz.expected_gate), "gate_missed": gate_missed, "flight_log": checks,
        "setpoints_refused": refused, "forgers_received": fuzz.received_by_others, "to_vehicles": dict(relays.to_stub),
        "min_ellipsoidal_distance": summary.get("min_ellipsoidal_distance"),
        "settle_time_s": summary.get("settle_time_s"), **verdict, "run_dir": str(run_dir),
    }), flush=True)
    if not verdict["pass"]:
        sys.exit(1)


if __name__ == "__main__":
    main()
