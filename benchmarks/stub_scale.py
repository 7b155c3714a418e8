"""sitl_stub at scale: N vehicles streaming PX4's onboard rates while a load generator flies them offboard.

For each N, ``sitl-stub --vehicles N --speed 1 --ready-delay 0`` runs as a child process. One load
generator (this process) uses a single UDP socket, like a MAVLink router: it sends every vehicle a
position setpoint (hover 2 m above its spawn point) at 50 Hz to its onboard port, switches it to
OFFBOARD and arms it, and counts the telemetry every vehicle sends back (the stub replies to the
address it last heard from). Messages are counted by their header bytes (sysid, msgid), not
decoded, so that the generator is not the bottleneck.

Figures per N over a ``--window`` (after ``--warmup``): telemetry messages/s per vehicle against
PX4's onboard total, mean and minimum ATTITUDE rate, the physics real-time factor (sim seconds per
wall second, from the ATTITUDE ``time_boot_ms`` stamps), the stub's CPU (% of one core, from
/proc) and its CPU seconds per simulated second (the figure that does not depend on what else the
machine runs: below 1.0, one core flies that N in real time), the generator's CPU and achieved
setpoint rate. The last line is one JSON object.

With ``--workers K ...`` every N also runs with the stub's vehicles in K processes
(``sitl-stub --workers K``, one lock-stepped clock); the single-process figure is always measured in
the same run for comparison. CPU then counts the main process and every worker, and the per-vehicle
figure is CPU seconds per simulated second per vehicle, in % of one core.

    python benchmarks/stub_scale.py                  # N = 10, 50, 100, 200
    python benchmarks/stub_scale.py --n 100 --window 10 --gcs
    python benchmarks/stub_scale.py --n 100 200 --workers 2 [--coalesce-datagrams]   # PX4 framing by default
    python benchmarks/stub_scale.py --n 100 --window 6 --profile /tmp/stub.prof   # cProfile of the stub
    python benchmarks/stub_scale.py --n 1 100 --window 5 --inprocess [--profile /tmp/ticks.prof]
    python benchmarks/stub_scale.py --n 100 --window 4 --inprocess --off sendto   # what one part costs
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import defaultdict

from pymavlink.dialects.v20 import common as mavlink2

from sitl_stub.streams import STREAMS

ONBOARD_TOTAL_HZ = sum(s.onboard_hz for s in STREAMS)
ATTITUDE_ID = 30
POS_ONLY_MASK = 3576  # x, y, z used; velocity, acceleration, yaw, yaw rate ignored


def _proc_cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    out: list[int] = []
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                out.extend(int(c) for c in f.read().split())
    except OSError:
        pass
    return out


def _tree_cpu_s(pids: list[int]) -> float:
    """CPU seconds of the stub and its workers (the pids alive for the whole window)."""
    total = 0.0
    for p in pids:
        with contextlib.suppress(OSError):
            total += _proc_cpu_s(p)
    return total


def _start_stub(n: int, offset: int, gcs: bool, workers: int = 1, profile: str | None = None,
                coalesce: bool = False) -> tuple[subprocess.Popen[str], str]:
    prof = ["-m", "cProfile", "-o", profile] if profile else []
    cmd = [sys.executable, *prof, "-m", "sitl_stub.cli", "--vehicles", str(n), "--ready-delay", "0",
           "--port-offset", str(offset), "--workers", str(workers)]
    if not gcs:
        cmd.append("--no-gcs-link")
    if coalesce:
        cmd.append("--coalesce-datagrams")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    box: list[str] = []
    t = threading.Thread(target=lambda: box.append(proc.stdout.readline() if proc.stdout else ""), daemon=True)
    t.start()
    t.join(60)
    if not box or not box[0].startswith("sitl-stub ready"):
        proc.kill()
        raise RuntimeError(f"stub for N={n} did not start: {box}")
    return proc, box[0].strip()


def run_one(n: int, *, offset: int, warmup_s: float, window_s: float, gcs: bool, workers: int = 1,
            profile: str | None = None, coalesce: bool = False) -> dict[str, float]:
    proc, _ready = _start_stub(n, offset, gcs, workers, profile, coalesce)
    pids = [proc.pid, *_children(proc.pid)]
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, 33, 64 << 20)  # SO_RCVBUFFORCE (root)
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 64 << 20)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    tx = mavlink2.MAVLink(None, 245, 190)
    addrs = [("127.0.0.1", 14580 + offset + i) for i in range(n)]
    setpoints = [mavlink2.MAVLink_set_position_target_local_ned_message(
        0, i + 1, 1, 1, POS_ONLY_MASK, 0.0, 0.0, -2.0, 0, 0, 0, 0, 0, 0, 0, 0).pack(tx) for i in range(n)]
    offboard = [mavlink2.MAVLink_command_long_message(i + 1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0).pack(tx)
                for i in range(n)]
    arm = [mavlink2.MAVLink_command_long_message(i + 1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(tx) for i in range(n)]
    counts: dict[int, int] = defaultdict(int)
    att_counts: dict[int, int] = defaultdict(int)
    att_first: dict[int, int] = {}
    att_last: dict[int, int] = {}
    hb_armed: dict[int, bool] = {}
    sent = 0
    period = 1.0 / 50.0
    t0 = time.monotonic()
    t_cmd = t0 + 0.5
    t_arm = t0 + 1.0
    t_window = t0 + warmup_s
    t_end = t_window + window_s
    cpu0 = cpu_self0 = 0.0
    counting = False
    next_tick = t0
    buf = bytearray(2048)
    while True:
        now = time.monotonic()
        if now >= t_end:
            break
        if not counting and now >= t_window:
            counting = True
            counts.clear()
            att_counts.clear()
            att_first.clear()
            att_last.clear()
            sent = 0
            cpu0 = _tree_cpu_s(pids)
            cpu_self0 = time.process_time()
        if now >= next_tick:
            for i in range(n):
                sock.sendto(setpoints[i], addrs[i])
            sent += n
            next_tick += period
            if next_tick < now - period:
                next_tick = now + period
        if t_cmd and now >= t_cmd:
            for i in range(n):
                sock.sendto(offboard[i], addrs[i])
            t_cmd = 0.0
        if t_arm and now >= t_arm:
            for i in range(n):
                sock.sendto(arm[i], addrs[i])
            t_arm = 0.0
        # drain what has arrived: one frame per datagram (PX4, the default) or a vehicle's
        # frames of one tick (the stub's default); frames are walked by their length byte
        while True:
            try:
                nbytes = sock.recv_into(buf)
            except BlockingIOError:
                break
            o = 0
            while o + 12 <= nbytes and buf[o] == 0xFD:
                sysid = buf[o + 5]
                msgid = buf[o + 7] | (buf[o + 8] << 8) | (buf[o + 9] << 16)
                counts[sysid] += 1
                if msgid == ATTITUDE_ID:
                    att_counts[sysid] += 1
                    (tb,) = struct.unpack_from("<I", buf, o + 10)
                    att_first.setdefault(sysid, tb)
                    att_last[sysid] = tb
                elif msgid == 0:  # HEARTBEAT base_mode (after custom_mode, type, autopilot)
                    hb_armed[sysid] = bool(buf[o + 10 + 4 + 2] & 128)
                o += 12 + buf[o + 1] + (13 if buf[o + 2] & 1 else 0)
        time.sleep(0.0005)
    wall = time.monotonic() - t_window
    cpu_stub = (_tree_cpu_s(pids) - cpu0) / wall * 100.0
    cpu_gen = (time.process_time() - cpu_self0) / wall * 100.0
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
    sock.close()
    per_vehicle = [counts.get(i + 1, 0) / wall for i in range(n)]
    att = [att_counts.get(i + 1, 0) / wall for i in range(n)]
    rtf = [(att_last[s] - att_first[s]) / 1000.0 / wall for s in att_first if s in att_last]
    rtf_mean = sum(rtf) / len(rtf) if rtf else 0.0
    return {
        "n": n,
        "workers": workers,
        "gcs_link": gcs,
        "coalesce_datagrams": coalesce,
        "window_s": round(wall, 2),
        "telemetry_msgs_per_s_per_vehicle_mean": round(sum(per_vehicle) / n, 1),
        "telemetry_msgs_per_s_per_vehicle_min": round(min(per_vehicle), 1),
        "px4_onboard_total_hz": ONBOARD_TOTAL_HZ,
        "attitude_hz_mean": round(sum(att) / n, 1),
        "attitude_hz_min": round(min(att), 1),
        "rtf_mean": round(sum(rtf) / len(rtf), 3) if rtf else 0.0,
        "rtf_min": round(min(rtf), 3) if rtf else 0.0,
        "stub_cpu_pct_of_core": round(cpu_stub, 1),
        # CPU seconds the stub spends per simulated second: independent of other load on the machine;
        # < 1.0 means one core can run this N in real time
        "stub_cpu_s_per_sim_s": round(cpu_stub / 100.0 / rtf_mean, 3) if rtf else 0.0,
        # the same per vehicle, in % of one core (issue 18's figure)
        "stub_cpu_pct_per_sim_s_per_vehicle": round(cpu_stub / rtf_mean / n, 3) if rtf else 0.0,
        "loadgen_cpu_pct_of_core": round(cpu_gen, 1),
        "setpoints_hz_per_vehicle": round(sent / wall / n, 1),
        "armed": sum(hb_armed.values()),
    }


class _NullSendto:
    """A socket whose ``sendto`` sends nothing (``--off sendto``); the rest is the real socket's."""

    def __init__(self, sock: socket.socket) -> None:
        self._sock = sock

    def sendto(self, data: bytes, addr: object) -> int:
        return len(data)

    def __getattr__(self, name: str) -> object:
        return getattr(self._sock, name)


def run_inprocess(n: int, *, window_s: float, offset: int, profile: str | None, coalesce: bool = False,
                  off: str | None = None) -> dict[str, float]:
    """The stub's per-tick work without the wall clock or clients: N vehicles armed in OFFBOARD
    hovering (setpoints kept fresh), every onboard stream sent to its port, where a child process of
    this one reads and discards it (a port nobody listens on costs the sender an ICMP error per
    datagram, which a real client does not), the world stepped ``window_s`` sim seconds as fast as
    it goes. CPU seconds per sim second of the stepping thread (``time.thread_time``: the sender's
    side of the kernel's loopback delivery included, the reader's not), and with ``profile`` a
    cProfile of the steps (``python -m pstats PATH``). ``off``: one part switched off to see what
    it costs ("sendto": frames built but not sent; "commanders"; "streams": no telemetry at all)."""
    import asyncio
    import cProfile
    import math
    import select

    from sitl_stub.app import Stub, StubConfig
    from sitl_stub.modes import Setpoint

    sinks = []
    for j in range(min(n, 10)):  # the onboard remotes: 14540 + offset + min(i, 9)
        sk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sk.bind(("127.0.0.1", 14540 + offset + j))
        sk.setblocking(False)
        sinks.append(sk)
    parent = os.getpid()
    reader = os.fork()  # the reader in its own process, as a client is (not this one's GIL and CPU)
    if reader == 0:
        try:
            buf = bytearray(65536)
            while os.getppid() == parent:
                for sk in select.select(sinks, [], [], 0.2)[0]:
                    with contextlib.suppress(BlockingIOError):
                        while True:
                            sk.recv_into(buf)
        finally:
            os._exit(0)
    for sk in sinks:
        sk.close()

    async def go() -> dict[str, float]:
        stub = Stub(StubConfig(vehicles=n, ready_delay_s=0.0, port_offset=offset, gcs_link=False,
                               coalesce_datagrams=coalesce))
        hub = stub.build_vehicles(asyncio.get_running_loop())
        await hub.open()
        if off == "sendto":
            for v in hub.vehicles:
                for lk in v.links.values():
                    assert lk.sock is not None
                    lk.sock = _NullSendto(lk.sock)  # type: ignore[assignment]
        elif off == "streams":
            stub.world.hooks.remove(hub.on_tick)
        telemetry_cpu = [0.0]
        if hub.on_tick in stub.world.hooks:  # the telemetry hook's own CPU (thread time around it)
            on_tick = hub.on_tick

            def timed_on_tick(t_s: float, dt_s: float, tick: int) -> None:
                c0 = time.thread_time()
                on_tick(t_s, dt_s, tick)
                telemetry_cpu[0] += time.thread_time() - c0

            stub.world.hooks[stub.world.hooks.index(on_tick)] = timed_on_tick
        try:
            nan3 = (math.nan, math.nan, math.nan)
            stub.world.step_once()
            for i, c in enumerate(stub.commanders):
                p = stub.fleet.pos_ned_m[i]
                c.on_offboard_setpoint(Setpoint((float(p[0]), float(p[1]), float(p[2]) - 2.0), nan3, nan3))
                c.handle_command(176, (1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0))
                c.arm()
            for _ in range(50):
                stub.world.step_once()
            ticks = round(window_s / stub.world.dt_s)
            sent0 = sum(lk.stats.tx_msgs + lk.stats.tx_errors for v in hub.vehicles for lk in v.links.values())
            prof = cProfile.Profile() if profile else None
            cpu0 = time.thread_time()
            telemetry_cpu[0] = 0.0
            if prof is not None:
                prof.enable()
            if off == "commanders":
                stub.world.hooks.remove(stub._tick_commanders)
            for k in range(ticks):
                if k % 5 == 0:  # a 50 Hz setpoint stream keeps OFFBOARD alive
                    for c in stub.commanders:
                        c.last_setpoint_t = stub.world.t_s
                stub.world.step_once()
            if prof is not None and profile:
                prof.disable()
                prof.dump_stats(profile)
            cpu = time.thread_time() - cpu0
            sent = sum(lk.stats.tx_msgs + lk.stats.tx_errors for v in hub.vehicles for lk in v.links.values()) - sent0
            sim = ticks * stub.world.dt_s
            return {"n": n, "sim_s": round(sim, 2), "cpu_s_per_sim_s": round(cpu / sim, 3),
                    "cpu_pct_per_sim_s_per_vehicle": round(cpu / sim / n * 100.0, 3),
                    "telemetry_cpu_s_per_sim_s": round(telemetry_cpu[0] / sim, 3),
                    "telemetry_cpu_pct_per_sim_s_per_vehicle": round(telemetry_cpu[0] / sim / n * 100.0, 3),
                    "msgs_per_sim_s_per_vehicle": round(sent / sim / n, 1), "profiled": bool(profile)}
        finally:
            hub.close()

    try:
        return asyncio.run(go())
    finally:
        os.kill(reader, signal.SIGTERM)
        os.waitpid(reader, 0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, nargs="+", default=[10, 50, 100, 200])
    p.add_argument("--warmup", type=float, default=3.0)
    p.add_argument("--window", type=float, default=8.0)
    p.add_argument("--gcs", action="store_true", help="also run each vehicle's GCS link (18570+i -> 14550)")
    p.add_argument("--port-offset", type=int, default=5000)
    p.add_argument("--workers", type=int, nargs="+", default=[],
                   help="also run each N with the stub's vehicles in K processes (sitl-stub --workers K)")
    p.add_argument("--coalesce-datagrams", action="store_true",
                   help="run the stub with --coalesce-datagrams (a vehicle's frames of a tick in one datagram; "
                        "default: PX4's framing, one MAVLink frame per datagram)")
    p.add_argument("--profile", default=None, metavar="PATH",
                   help="run the (single-process) stub under cProfile, writing PATH (first N only)")
    p.add_argument("--off", choices=("sendto", "commanders", "streams"), default=None,
                   help="with --inprocess: switch one part off to see what it costs")
    p.add_argument("--inprocess", action="store_true",
                   help="no clients, no wall clock: the stub's per-tick CPU in this process (see run_inprocess)")
    args = p.parse_args()
    if args.inprocess:
        for n in args.n:
            r = run_inprocess(n, window_s=args.window, offset=args.port_offset, profile=args.profile,
                              coalesce=args.coalesce_datagrams, off=args.off)
            print(f"N={n:4d} in-process: {r['cpu_s_per_sim_s']:.3f} CPU s per sim s "
                  f"({r['cpu_pct_per_sim_s_per_vehicle']:.3f} % per vehicle), telemetry (EndpointHub.on_tick) "
                  f"{r['telemetry_cpu_s_per_sim_s']:.3f} ({r['telemetry_cpu_pct_per_sim_s_per_vehicle']:.3f} %), "
                  f"{r['msgs_per_sim_s_per_vehicle']:.1f} msg per sim s per vehicle", flush=True)
            args.profile = None
        return
    worker_counts = sorted({1, *(w for w in args.workers if w >= 1)})
    results = []
    print(f"# {' '.join([os.path.basename(sys.executable), *sys.argv])}  (cpu count {os.cpu_count()})")
    print(f"# PX4 onboard-link total: {ONBOARD_TOTAL_HZ:g} msg/s per vehicle; ATTITUDE 100 Hz; setpoints 50 Hz")
    if args.profile:
        worker_counts = [1]
    for n in args.n:
        for w in worker_counts:
            r = run_one(n, offset=args.port_offset, warmup_s=args.warmup, window_s=args.window, gcs=args.gcs,
                        workers=w, profile=args.profile, coalesce=args.coalesce_datagrams)
            args.profile = None
            results.append(r)
            print(f"N={n:4d} workers {w}: telemetry {r['telemetry_msgs_per_s_per_vehicle_mean']:6.1f} msg/s/vehicle "
                  f"(min {r['telemetry_msgs_per_s_per_vehicle_min']:.1f}, PX4 {ONBOARD_TOTAL_HZ:g}); "
                  f"ATTITUDE {r['attitude_hz_mean']:.1f} Hz (min {r['attitude_hz_min']:.1f}); "
                  f"RTF {r['rtf_mean']:.3f} (min {r['rtf_min']:.3f}); stub CPU {r['stub_cpu_pct_of_core']:.0f} % "
                  f"= {r['stub_cpu_s_per_sim_s']:.2f} CPU s per sim s "
                  f"({r['stub_cpu_pct_per_sim_s_per_vehicle']:.3f} % per vehicle); "
                  f"loadgen CPU {r['loadgen_cpu_pct_of_core']:.0f} %; "
                  f"setpoints {r['setpoints_hz_per_vehicle']:.1f} Hz; "
                  f"armed {r['armed']}/{n}", flush=True)
    cmd = "python benchmarks/stub_scale.py " + " ".join(sys.argv[1:])
    print(json.dumps({"benchmark": "stub_scale", "command": cmd.strip(), "results": results}))


if __name__ == "__main__":
    main()
