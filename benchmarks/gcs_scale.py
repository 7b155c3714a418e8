"""How many vehicles one ground-station process drives at 50 Hz, against MAVSDK's offboard API.

For N = 10, 50, 100 vehicles of one ``sitl-stub`` process (real time, speed 1), each *side* flies
the same sequence — wait for the vehicles, arm, take off, switch to OFFBOARD, stream offboard
setpoints computed by the capture law (eq. 4, one vectorised call per tick for all N, static target)
for ``--duration`` seconds, land — and reports, over the streaming window only:

- the achieved rate of fresh setpoints per vehicle (min and median over vehicles, Hz);
- control-loop jitter p50 / p99 (ms): how late each 50 Hz tick ran after its schedule;
- CPU of the ground-station process (cores, and % of one core per vehicle).

Sides (each a process of its own, so its CPU is measured alone; a fresh stub for each run):

- ``start``: ``swarmgcs start MISSION --no-live --duration D`` on a generated mission with
  ``[[vehicles]]`` URLs (the product: supervisor, per-vehicle missions, monitors on Zenoh truth,
  MCAP flight log on, MQTT off). Rates are counted from ``flight.mcap`` over the capture window,
  jitter from ``summary.json`` (whole run), CPU from /proc over the capture window;
- ``start-mqtt``: the same with an ``[mqtt]`` table (state 5 Hz per vehicle, events) publishing to
  a mosquitto the benchmark starts on a free loopback port (password file, no anonymous access),
  with one subscriber on ``vehicle/+/state`` counting what arrives (the broker's and the
  subscriber's CPU are not the ground station's and are not counted);
- ``start-nolog`` / ``start-nolog-mqtt``: ``swarmgcs start --no-log`` (no ``flight.mcap``; rates
  from ``summary.json`` ``setpoint_rate_hz``, each vehicle's first to last capture setpoint),
  without / with MQTT: with ``start`` and ``start-mqtt`` the 2×2 of flight log and MQTT on/off;
- ``start-view``: ``start`` with ``--view`` and the live page open in a real browser (Debian's
  chromium driven by Playwright, on the same machine) for the whole capture window; against
  ``start`` in the same invocation (``--sides start,start-view --repeat K``): the live page's cost
  on the control loop (jitter p99) and on CPU (the browser's own CPU is not counted);
- ``start-signed``: ``start`` with MAVLink 2 signing on every link (``[security] mavlink_key_file``,
  a fresh key per run; the stub signs with the same key, and the stream trimming is signed too);
  against ``start`` in the same invocation (``--n 100 --sides start,start-signed``) what signing
  costs: ``ratio cpu_signed_over_start@N``, the jitter p99 of both, and each run's ``signing``
  (links signed, frames verified, unsigned frames used: 0);
- ``direct`` / ``direct-log``: ``swarmgcs.mavlink`` (MavlinkConnection, VehicleLink,
  SetpointStream) plus one vectorised capture tick, without / with an MCAP ``FlightLog`` writing
  each vehicle's telemetry and setpoint every tick (what the supervisor logs);
- ``mavsdk``: MAVSDK 4.x native (``mavsdk`` package), one ``Mavsdk`` per UDP port and one
  ``System`` per vehicle (PX4's port scheme puts every vehicle i > 9 on 14549, so that instance
  holds N - 9 systems), telemetry by ``subscribe_position_velocity_ned``, setpoints by the asyncio
  ``OffboardAsync.set_velocity_ned`` (each call goes through a thread-pool executor, as the
  wrapper does); ``mavsdk-sync`` calls the blocking plugin (``mavsdk.plugins.offboard.Offboard``)
  from the loop instead, MAVSDK's cheapest path.

Before a side connects, the stub's onboard streams are trimmed to what a swarm ground station
needs (``--no-trim`` keeps PX4's defaults: ~400 messages/s per vehicle, which neither side nor the
stub can carry for 50+ vehicles on one core): LOCAL_POSITION_NED 50 Hz, GLOBAL_POSITION_INT 5 Hz,
SYS_STATUS / EXTENDED_SYS_STATE 2 Hz, GPS_RAW_INT 1 Hz, HOME_POSITION / BATTERY_STATUS 0.5 Hz,
HEARTBEAT 1 Hz, the rest off; the same for every side. MAVSDK may raise rates it wants itself.
The ``start*`` sides run with ``[mavlink] streams = "all"``: the ground station leaves that trimmed
set as it is and decodes every frame of it, as MAVSDK does (its default, ``"used"``, would also
ask for ATTITUDE at 5 Hz and GPS_RAW_INT at 2 Hz and skip unread frames undecoded: docs/px4.md).

Reproduce:  /work/venv/bin/python benchmarks/gcs_scale.py [--n 10 50 100] [--duration 20]
            [--sides start,start-mqtt,start-nolog,start-nolog-mqtt,direct,direct-log,mavsdk,mavsdk-sync]
            [--port-offset 3000] [--repeat K]
The last line printed is one JSON object with every figure and the MAVSDK/swarmgcs ratios; each
run carries the machine's 1-minute load before and after it. On a shared machine jitter p99 moves
with the load more than with anything compared here: ``--repeat K`` runs K rounds per N (the sides
interleaved) and prints each side's median.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import platform
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

RATE_HZ = 50.0
ALT_M = 3.0  # flight altitude above ground (ENU z of the ring)
SPACING_M = 5.0  # spacing of the ring's vehicles, > r_v = 4 m

# stream trim: msg id -> Hz (0 = off); everything the stub streams that is not listed goes off
KEEP_HZ = {0: 1.0, 32: 50.0, 33: 5.0, 1: 2.0, 245: 2.0, 24: 1.0, 242: 0.5, 147: 0.5}
STUB_STREAM_IDS = (30, 31, 33, 105, 32, 331, 141, 83, 132, 85, 36, 111, 74, 24, 245, 1, 230, 42, 12901, 12904, 4,
                   29, 2, 147, 242, 241)


# ------------------------------------------------------------------------------ scene
def ring_radius_m(n: int) -> float:
    return max(8.0, n * SPACING_M / (2 * math.pi))


def scene(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(spawn ENU (n, 3), target ENU (3,), P (2, 2)): vehicles on a circle 25 % outside the ring."""
    r = ring_radius_m(n)
    ang = 2 * math.pi * np.arange(n) / n
    spawn = np.column_stack([1.25 * r * np.cos(ang), 1.25 * r * np.sin(ang), np.zeros(n)])
    return spawn, np.array([0.0, 0.0, ALT_M]), np.eye(2) / r**2


def onboard_port(i: int, offset: int) -> int:
    return 14540 + offset + min(i, 9)


def mission_dict(n: int, offset: int, duration_s: float, zenoh: str | None, with_sitl: bool,
                 mqtt: dict[str, Any] | None = None, key_file: Path | None = None) -> dict[str, Any]:
    spawn, tgt, P = scene(n)
    m: dict[str, Any] = {
        "name": f"gcs_scale_{n}",
        "capture": {"dim": 2, "alpha": 3.0, "beta": 10.0, "gamma": 1.0, "P": P.tolist(), "c": 1.5,
                    "b_v": 0.0, "b_a": 0.0, "mass_kg": 2.5, "closing_rate_s": 1.0, "closing_margin_m": 0.3,
                    "repulsion": {"kind": "quadratic", "sigma": 1.0, "r_v_m": 4.0}},
        "target": {"kind": "static", "pos_enu_m": tgt.tolist()},
        "estimation": {"errors": "none"},
        "fleet": {"count": n, "positions_enu_m": spawn.tolist()},
        # --duration ends the run; a settle hold longer than it keeps the capture going until then
        "control": {"rate_hz": RATE_HZ, "setpoint_mode": "reference", "altitude_m": ALT_M,
                    "duration_s": duration_s + 1001.0, "settle_hold_s": duration_s + 1000.0, "end_action": "land",
                    "ready_timeout_s": 120.0, "geofence_radius_m": max(1000.0, 2.0 * ring_radius_m(n))},
        # like for like with MAVSDK: the trimmed streams (trim_streams) as they are, every frame decoded
        "mavlink": {"streams": "all"},
    }
    if with_sitl:
        m["sitl"] = {"airframe": "f450", "speed": 1.0, "port_offset": offset}
    else:
        m["vehicles"] = [{"url": f"udpin://127.0.0.1:{onboard_port(i, offset)}", "sysid": i + 1} for i in range(n)]
    if zenoh is not None:
        m["zenoh"] = {"connect": [zenoh]}
    if mqtt is not None:
        m["mqtt"] = mqtt
    if key_file is not None:  # MAVLink 2 signing: the stub reads the same key from its mission
        m["security"] = {"mavlink_key_file": str(key_file)}
    return m


def _toml(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml(x)}" for k, x in v.items()) + " }"
    raise TypeError(type(v))


def write_toml(path: Path, data: dict[str, Any]) -> Path:
    lines = [f"{k} = {_toml(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{kk} = {_toml(vv)}" for kk, vv in v.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


# ----------------------------------------------------------------------------- processes
def cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text()
    parts = f[f.rfind(")") + 2:].split()
    return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")


class Proc:
    """A child with its output lines pumped by threads (waits are on lines, with deadlines)."""

    def __init__(self, argv: Sequence[str], cwd: Path | None = None) -> None:
        self.p = subprocess.Popen(list(argv), cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  stdin=subprocess.DEVNULL, start_new_session=True)
        self.out: list[str] = []
        self.err: list[str] = []
        self.cond = threading.Condition()
        self.threads = [threading.Thread(target=self._pump, args=(stream, buf), daemon=True)
                        for stream, buf in ((self.p.stdout, self.out), (self.p.stderr, self.err))]
        for t in self.threads:
            t.start()

    def _pump(self, stream: Any, buf: list[str]) -> None:
        for line in stream:
            with self.cond:
                buf.append(line.rstrip("\n"))
                self.cond.notify_all()
        with self.cond:
            self.cond.notify_all()

    def wait_line(self, pattern: str, timeout_s: float, err: bool = True) -> re.Match[str] | None:
        rx, buf, seen = re.compile(pattern), (self.err if err else self.out), 0
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while True:
                for line in buf[seen:]:
                    if m := rx.search(line):
                        return m
                seen = len(buf)
                rem = deadline - time.monotonic()
                if rem <= 0 or self.p.poll() is not None:
                    return None
                self.cond.wait(min(rem, 0.5))

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(10)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.p.pid, signal.SIGKILL)
                self.p.wait(5)
        for t in self.threads:  # the last lines (e.g. the stub's rtf line) are in the buffers after this
            t.join(5.0)


def free_tcp() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def stub(n: int, offset: int, mission: Path, zenoh: str | None) -> Iterator[Proc]:
    argv = [sys.executable, "-c", "from sitl_stub.cli import main; main()", "--mission", str(mission),
            "--port-offset", str(offset), "--ready-delay", "1", "--no-gcs-link", "--log-level", "INFO"]
    if zenoh is not None:
        argv += ["--zenoh-listen", zenoh]
    p = Proc(argv)
    try:
        if p.wait_line(r"^sitl-stub ready", 60.0, err=False) is None:
            raise RuntimeError(f"stub not ready: {p.err[-5:]}")
        yield p
    finally:
        p.stop()


def stub_rtf(p: Proc) -> str:
    lines = [x for x in p.err if "stopped at t=" in x]
    m = re.search(r"\(rtf [^)]*\)", lines[-1]) if lines else None
    return m.group(0) if m else "?"


MQTT_USER, MQTT_PASS = "gcs", "gcs-bench-secret"
MQTT_STATE_HZ = 5.0


@contextlib.contextmanager
def mqtt_broker(workdir: Path) -> Iterator[int]:
    """A mosquitto on 127.0.0.1:<free port> with a password file (no anonymous clients); yields the port."""
    import getpass
    import shutil

    exe = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
    pw_exe = shutil.which("mosquitto_passwd") or "/usr/bin/mosquitto_passwd"
    if not (os.path.exists(exe) and os.path.exists(pw_exe)):
        raise RuntimeError("mosquitto / mosquitto_passwd not installed (apt-get install mosquitto)")
    d = workdir / "mosquitto"
    d.mkdir(parents=True, exist_ok=True)
    pw = d / "passwd"
    subprocess.run([pw_exe, "-b", "-c", str(pw), MQTT_USER, MQTT_PASS], check=True, timeout=10)
    port = free_tcp()
    conf = d / "mosquitto.conf"
    conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous false\npassword_file {pw}\npersistence false\n"
                    f"set_tcp_nodelay true\nuser {getpass.getuser()}\nlog_dest stderr\n")
    with open(d / "mosquitto.log", "ab") as log:
        p = subprocess.Popen([exe, "-c", str(conf)], stdout=log, stderr=log, stdin=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 10.0
        while True:  # ready when the listener accepts TCP
            if p.poll() is not None:
                raise RuntimeError(f"mosquitto exited: {(d / 'mosquitto.log').read_text()[-500:]}")
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                    break
            except OSError:
                if time.monotonic() > deadline:
                    raise RuntimeError("mosquitto did not listen within 10 s") from None
                time.sleep(0.02)
        yield port
    finally:
        p.terminate()
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


class StateCounter:
    """An MQTT subscriber (paho, its own thread) counting ``vehicle/+/state`` messages."""

    def __init__(self, port: int, mission: str) -> None:
        import paho.mqtt.client as mqtt

        self.count = 0
        self.vehicles: set[str] = set()
        self._c = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"gcs-scale-sub-{os.getpid()}")
        self._c.username_pw_set(MQTT_USER, MQTT_PASS)
        topic = f"swarmgcs/{mission}/vehicle/+/state"
        self._c.on_connect = lambda c, _u, _f, _rc, _p: c.subscribe(topic, qos=0)
        self._c.on_message = self._on_message
        self._c.connect("127.0.0.1", port, keepalive=30)
        self._c.loop_start()

    def _on_message(self, _c: Any, _u: Any, msg: Any) -> None:
        self.count += 1
        self.vehicles.add(msg.topic.rsplit("/", 2)[-2])

    def close(self) -> None:
        self._c.disconnect()
        self._c.loop_stop()


def start_supports_no_log() -> bool:
    """Whether this swarmgcs has ``swarmgcs start --no-log`` (no flight log)."""
    out = subprocess.run([sys.executable, "-c", "from swarmgcs.cli import main; main()", "start", "--help"],
                         check=False, capture_output=True, text=True, timeout=60)
    return "--no-log" in out.stdout


def trim_streams(n: int, offset: int, timeout_s: float = 30.0, key: bytes | None = None) -> int:
    """SET_MESSAGE_INTERVAL for every stream of every vehicle, sent from the port the side will bind.

    COMMAND_ACK does not say which message id it answers, so a vehicle counts as trimmed once it
    has ACCEPTED one round of all its commands; a round with a missing ACK is sent again (the
    commands are idempotent). With ``key`` (a signing stub) the commands are signed with it.
    Returns how many vehicles were trimmed.
    """
    from pymavlink.dialects.v20 import common as mav

    ports = sorted({onboard_port(i, offset) for i in range(n)})
    socks: dict[int, socket.socket] = {}
    for port in ports:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        s.bind(("127.0.0.1", port))
        s.setblocking(False)
        socks[port] = s
    enc = mav.MAVLink(None, 255, 190)
    if key is not None:
        enc.signing.secret_key, enc.signing.sign_outgoing, enc.signing.link_id = key, True, 200
        enc.signing.timestamp = int((time.time() - 1420070400) * 100_000)
    dec = mav.MAVLink(None, 255, 190)
    dec.robust_parsing = True
    addr: dict[int, tuple[str, int]] = {}
    acks: dict[int, int] = {}
    done: set[int] = set()
    sent_at: dict[int, float] = {}
    deadline = time.monotonic() + timeout_s
    try:
        while len(done) < n and time.monotonic() < deadline:
            for s in socks.values():
                with contextlib.suppress(BlockingIOError):
                    while True:
                        data, a = s.recvfrom(65535)
                        for m in dec.parse_buffer(data) or []:
                            sid = m.get_srcSystem()
                            if m.get_type() == "HEARTBEAT":
                                addr[sid] = a
                            elif m.get_type() == "COMMAND_ACK" and m.command == 511 and m.result == 0:
                                acks[sid] = acks.get(sid, 0) + 1
                                if acks[sid] >= len(STUB_STREAM_IDS):
                                    done.add(sid)
            now = time.monotonic()
            for sid, a in addr.items():
                if sid in done or now - sent_at.get(sid, -1e9) < 1.0:
                    continue
                sent_at[sid], acks[sid] = now, 0
                port = onboard_port(sid - 1, offset)
                for mid in STUB_STREAM_IDS:
                    hz = KEEP_HZ.get(mid, 0.0)
                    msg = mav.MAVLink_command_long_message(sid, 1, 511, 0, float(mid), 1e6 / hz if hz > 0 else -1.0,
                                                           math.nan, math.nan, math.nan, math.nan, 0.0)
                    socks[port].sendto(msg.pack(enc), a)
            time.sleep(0.01)  # non-blocking sockets polled at 100 Hz until every vehicle has answered
    finally:
        for s in socks.values():
            s.close()
    return len(done)


# --------------------------------------------------------------------------------- law
class Law:
    """The capture law for all vehicles in one call (feedback form: v_cmd = v + u/m·τ)."""

    def __init__(self, n: int) -> None:
        from swarmgcs.capture import CaptureParams
        from swarmgcs.config import Capture

        spawn, self.target, P = scene(n)
        self.spawn = spawn
        cap = Capture.model_validate(mission_dict(n, 0, 1.0, None, True)["capture"])
        self.params = CaptureParams.from_config(cap)
        self.P = P

    def velocities_ned(self, pos_enu: np.ndarray, vel_enu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(velocity NED (n, 3) with a z hold, acceleration NED (n, 3)) from mission-ENU states."""
        from swarmgcs.capture.controller import Controller, ControllerConfig, Measured, TargetEstimate

        p = self.params
        ctl = Controller(ControllerConfig(params=p, feedback_tau_s=0.3, max_speed_m_s=5.0, max_accel_m_s2=4.0))
        x, v = pos_enu[:, :2], vel_enu[:, :2]
        zero = np.zeros(2)
        sp, _, _ = ctl.step(
            ctl.initial_state(x.shape, np.random.default_rng(0)), Measured(x, v),
            TargetEstimate(self.target[:2], zero, zero), None, 0.02,
        )  # fmt: skip
        vcmd, acc = sp.vel_m_s, sp.acc_m_s2
        vz_up = np.clip(1.0 * (ALT_M - pos_enu[:, 2]), -1.0, 1.0)
        vel_ned = np.column_stack([vcmd[:, 1], vcmd[:, 0], -vz_up])
        acc_ned = np.column_stack([acc[:, 1], acc[:, 0], np.zeros(len(acc))])
        return vel_ned, acc_ned


def emit(result: dict[str, Any]) -> None:
    """A worker's result: one JSON line on stdout, as soon as the measurement ends (before landing)."""
    print(json.dumps(result), flush=True)


def _progress(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def ticker_stats(late_s: list[float]) -> tuple[float, float]:
    a = np.asarray(late_s) * 1000.0
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


async def tick_loop(duration_s: float, tick: Any, start: asyncio.Event, on_start: Any,
                    setup_timeout_s: float = 240.0) -> tuple[list[float], float, float]:
    """Call ``tick()`` at RATE_HZ from now on (vehicles already in OFFBOARD get their setpoints
    while the others are set up); once ``start`` is set — or at the setup deadline, with whatever
    is flying by then — call ``on_start()`` and measure for duration_s: (lateness per tick, wall s,
    process CPU s)."""
    loop = asyncio.get_running_loop()
    period = 1.0 / RATE_HZ
    late: list[float] = []
    nxt = loop.time()
    setup_deadline = nxt + setup_timeout_s
    t0: float | None = None
    c0 = 0.0
    while True:
        nxt += period
        delay = nxt - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)
        now = loop.time()
        lateness = now - nxt
        if lateness > period:
            nxt = now
        if t0 is None and (start.is_set() or now > setup_deadline):
            if not start.is_set():
                _progress(f"setup deadline ({setup_timeout_s:.0f} s): measuring the vehicles flying by now")
            on_start()
            t0, c0 = loop.time(), time.process_time()
        elif t0 is not None:
            late.append(max(lateness, 0.0))
            if now - t0 >= duration_s:
                break
        await tick()
    assert t0 is not None
    return late, loop.time() - t0, time.process_time() - c0


# ------------------------------------------------------------------------------ direct side
async def run_direct(n: int, offset: int, duration_s: float, log_path: Path | None) -> None:
    from swarmgcs.flightlog import FlightLog
    from swarmgcs.mavlink import (
        CommandPolicy,
        CommandTemporarilyRejected,
        LocalNedSetpoint,
        MavlinkConnection,
        Px4Mode,
        SetpointStream,
        VehicleLink,
    )

    law = Law(n)
    policy = CommandPolicy(timeout_s=1.0, retries=5)
    flying = asyncio.Event()
    done = asyncio.Event()
    streams: dict[int, SetpointStream] = {}
    links: dict[int, VehicleLink] = {}
    ready_count = [0]
    flog = FlightLog(log_path).open() if log_path is not None else None

    async def vehicle(i: int, conn: MavlinkConnection) -> None:
        link = await conn.wait_vehicle(i + 1, timeout_s=60.0)
        links[i] = link
        await link.wait_for(lambda s: s.is_armable and s.has_3d_fix and s.local_position is not None
                            and s.home is not None, 60.0)
        await link.set_message_interval(32, RATE_HZ, policy=policy)
        for _ in range(10):
            try:
                await link.arm(policy=policy)
                break
            except CommandTemporarilyRejected:
                await asyncio.sleep(0.5)
        await link.takeoff(ALT_M, policy=policy)
        await link.wait_for(lambda s: s.local_position is not None and -s.local_position.pos_ned_m[2] > 0.8 * ALT_M,
                            60.0)
        async with link.setpoint_stream(rate_hz=RATE_HZ, max_age_s=0.1) as st:
            z = link.state.local_position.pos_ned_m[2] if link.state.local_position else -ALT_M
            st.update(LocalNedSetpoint(pos_ned_m=(None, None, z), vel_ned_m_s=(0.0, 0.0, None)))
            await asyncio.sleep(1.2)
            await link.set_mode(Px4Mode.OFFBOARD, confirm_timeout_s=5.0, policy=policy)
            streams[i] = st
            ready_count[0] += 1
            _progress(f"direct: {ready_count[0]} of {n} in offboard")
            if ready_count[0] == n:
                flying.set()
            await done.wait()
            streams.pop(i, None)
            await link.land(policy=policy)
        await link.wait_for(lambda s: not s.armed, 60.0)

    fresh = np.zeros(n, dtype=int)

    async def tick() -> None:
        ids = sorted(streams)
        pos = np.zeros((len(ids), 3))
        vel = np.zeros((len(ids), 3))
        for k, i in enumerate(ids):
            lp = links[i].state.local_position
            if lp is None:
                continue
            pn, vn = lp.pos_ned_m, lp.vel_ned_m_s
            pos[k] = law.spawn[i] + (pn[1], pn[0], -pn[2])
            vel[k] = (vn[1], vn[0], -vn[2])
        if not ids:
            return
        vned, aned = law.velocities_ned(pos, vel)
        for k, i in enumerate(ids):
            sp = LocalNedSetpoint(pos_ned_m=(None, None, -ALT_M), vel_ned_m_s=(float(vned[k, 0]), float(vned[k, 1]),
                                                                                None),
                                  acc_ned_m_s2=(float(aned[k, 0]), float(aned[k, 1]), None))
            streams[i].update(sp)
            fresh[i] += 1
            if flog is not None:
                t = time.monotonic()
                flog.write(f"/vehicle/{i}/telemetry", t, {"pos_enu_m": pos[k].tolist(), "vel_enu_m_s": vel[k].tolist(),
                                                           "s": None, "mode": "OFFBOARD", "armed": True,
                                                           "mission_state": "CAPTURE", "link_age_s": 0.0})
                flog.write(f"/vehicle/{i}/setpoint", t, {"vel_enu_m_s": [float(vned[k, 1]), float(vned[k, 0]),
                                                                          0.0],
                                                          "acc_enu_m_s2": [float(aned[k, 1]), float(aned[k, 0]),
                                                                           0.0], "pos_enu_m": [None, None, ALT_M],
                                                          "setpoint_mode": "feedback"})

    ports = sorted({onboard_port(i, offset) for i in range(n)})
    async with contextlib.AsyncExitStack() as stack:
        conns = {p: await stack.enter_async_context(MavlinkConnection(f"udpin://127.0.0.1:{p}")) for p in ports}
        async with asyncio.TaskGroup() as tg:
            for i in range(n):
                tg.create_task(vehicle(i, conns[onboard_port(i, offset)]), name=f"uav{i}.mission")
            sent0: dict[int, int] = {}
            flying_at_start: list[int] = []

            def on_start() -> None:
                sent0.update({i: streams[i].sent_count for i in streams})
                flying_at_start.append(len(streams))
                fresh[:] = 0

            late, wall, cpu = await tick_loop(duration_s, tick, flying, on_start)
            sent = np.array([streams[i].sent_count - sent0[i] for i in sorted(streams)])
            p50, p99 = ticker_stats(late)
            emit({"fresh_hz": (fresh / wall).tolist(), "wire_hz_median": float(np.median(sent / wall)),
                  "jitter_ms_p50": p50, "jitter_ms_p99": p99, "cpu_cores": cpu / wall, "window_s": wall,
                  "flying": flying_at_start[0]})
            done.set()
    if flog is not None:
        await flog.aclose()


# ------------------------------------------------------------------------------ MAVSDK side
async def run_mavsdk(n: int, offset: int, duration_s: float, sync_setpoints: bool) -> None:
    import concurrent.futures

    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.offboard import Offboard, VelocityNedYaw

    # MAVSDK's asyncio wrapper runs every blocking call (arm, takeoff, each setpoint) in the loop's
    # default executor: give it a thread per vehicle (default: min(32, cpus + 4) = 6 here) so that
    # N vehicles' blocking actions do not queue behind each other.
    asyncio.get_running_loop().set_default_executor(concurrent.futures.ThreadPoolExecutor(max_workers=max(8, n)))
    law = Law(n)
    ports = sorted({onboard_port(i, offset) for i in range(n)})
    want = {p: sum(1 for i in range(n) if onboard_port(i, offset) == p) for p in ports}
    pos = np.zeros((n, 3))
    vel = np.zeros((n, 3))
    flying = asyncio.Event()
    done = asyncio.Event()
    ready = [0]
    fresh = np.zeros(n, dtype=int)
    offs: dict[int, Any] = {}
    sync_offs: dict[int, Any] = {}
    async with contextlib.AsyncExitStack() as stack:
        systems: dict[int, Any] = {}
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        for p in ports:
            m = await stack.enter_async_context(Mavsdk(cfg))
            await m.add_any_connection(f"udpin://0.0.0.0:{p}")
            deadline = time.monotonic() + 60.0
            while time.monotonic() < deadline:
                found = [s for s in await m.get_systems() if await s.has_autopilot()]
                if len(found) >= want[p]:
                    break
                await asyncio.sleep(0.5)
            for s in found:
                systems[await s.get_system_id() - 1] = s
            _progress(f"mavsdk: port {p}: {len(found)} of {want[p]} systems")
        if len(systems) < n:
            raise RuntimeError(f"MAVSDK found {len(systems)} of {n} vehicles")

        failed: list[str] = []

        async def vehicle(i: int, system: Any) -> None:
            try:
                await _vehicle(i, system)
            except Exception as err:  # one vehicle's failure must not stop the fleet (isolated, counted)
                failed.append(f"uav{i}: {type(err).__name__}: {err}")
                _progress(f"mavsdk: uav{i} failed: {type(err).__name__}: {err}")

        async def _vehicle(i: int, system: Any) -> None:
            tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            up = asyncio.Event()

            async def feed() -> None:
                async for pv in tel.subscribe_position_velocity_ned():
                    p, v = pv.position, pv.velocity
                    pos[i] = law.spawn[i] + (p.east_m, p.north_m, -p.down_m)
                    vel[i] = (v.east_m_s, v.north_m_s, -v.down_m_s)
                    if pos[i, 2] >= 0.8 * ALT_M:
                        up.set()

            feeder = asyncio.ensure_future(feed())
            try:
                async for h in tel.subscribe_health():
                    if h.is_armable and h.is_local_position_ok:
                        break
                if done.is_set():
                    return  # the measurement is over: do not take off any more
                for _ in range(10):
                    try:
                        await act.arm()
                        break
                    except Exception:
                        await asyncio.sleep(0.5)
                await act.set_takeoff_altitude(ALT_M)
                await act.takeoff()
                async with asyncio.timeout(60.0):
                    await up.wait()
                await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
                await off.start()
                offs[i] = off
                sync_offs[i] = Offboard(system._system)
                ready[0] += 1
                _progress(f"mavsdk: {ready[0]} of {n} in offboard")
                if ready[0] == n:
                    flying.set()
                await done.wait()
                offs.pop(i, None)
                with contextlib.suppress(Exception):
                    await off.stop()
                await act.land()
                async for armed in tel.subscribe_armed():
                    if not armed:
                        break
            finally:
                feeder.cancel()

        async def tick() -> None:
            ids = sorted(offs)
            if not ids:
                return
            vned, _ = law.velocities_ned(pos[ids], vel[ids])
            if sync_setpoints:
                for k, i in enumerate(ids):
                    sync_offs[i].set_velocity_ned(VelocityNedYaw(*(float(x) for x in vned[k]), 0.0))
                    fresh[i] += 1
            else:
                async def one(k: int, i: int) -> None:
                    await offs[i].set_velocity_ned(VelocityNedYaw(*(float(x) for x in vned[k]), 0.0))
                    fresh[i] += 1
                await asyncio.gather(*(one(k, i) for k, i in enumerate(ids)))

        async with asyncio.TaskGroup() as tg:
            for i, s in systems.items():
                tg.create_task(vehicle(i, s), name=f"uav{i}")
            flying_at_start: list[int] = []

            def on_start() -> None:
                flying_at_start.append(len(offs))
                fresh[:] = 0

            late, wall, cpu = await tick_loop(duration_s, tick, flying, on_start)
            p50, p99 = ticker_stats(late)
            emit({"fresh_hz": (fresh / wall).tolist(), "jitter_ms_p50": p50, "jitter_ms_p99": p99,
                  "cpu_cores": cpu / wall, "window_s": wall, "flying": flying_at_start[0],
                  "failed_vehicles": failed[:5], "failed_count": len(failed)})
            done.set()


# ------------------------------------------------------------------------------ start side
def run_start(n: int, offset: int, duration_s: float, workdir: Path, log: bool = True,
              mqtt: bool = False, view: bool = False, signed: bool = False) -> dict[str, Any]:
    with contextlib.ExitStack() as stack:
        cfg = None
        if mqtt:
            port = stack.enter_context(mqtt_broker(workdir))
            cfg = {"host": "127.0.0.1", "port": port, "username": MQTT_USER, "password": MQTT_PASS,
                   "state_rate_hz": MQTT_STATE_HZ, "queue_size": 1000}
        return _run_start(n, offset, duration_s, workdir, log, cfg, view, signed)


@contextlib.contextmanager
def browser_on(url: str) -> Iterator[dict[str, Any]]:
    """The live page open in Debian's chromium (Playwright), for the ``start-view`` side."""
    from playwright.sync_api import sync_playwright

    info: dict[str, Any] = {}
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path="/usr/bin/chromium", args=[
            "--no-sandbox", "--headless", "--disable-gpu", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--no-first-run"])
        try:
            page = b.new_page(viewport={"width": 1400, "height": 800})
            page.goto(url, timeout=30_000)
            page.wait_for_function("Number(document.body.dataset.seq) > 0", timeout=30_000)
            info["seq0"] = int(page.get_attribute("body", "data-seq") or 0)
            yield info
            info["snapshots_rendered"] = int(page.get_attribute("body", "data-seq") or 0) - info["seq0"]
        finally:
            b.close()


def _run_start(n: int, offset: int, duration_s: float, workdir: Path, log: bool,
               mqtt: dict[str, Any] | None, view: bool = False, signed: bool = False) -> dict[str, Any]:
    from swarmgcs.flightlog import read_flightlog

    key_file: Path | None = None
    if signed:  # one fleet key, fresh per run (swarmgcs keys new): stub and ground station both sign with it
        from swarmgcs.mavlink.keys import new_key_file

        key_file = workdir / f"fleet_{n}_{time.monotonic_ns()}.key"
        new_key_file(key_file)

    if not log and not start_supports_no_log():
        raise RuntimeError("this swarmgcs has no `swarmgcs start --no-log` (needed for the log-off sides)")
    zenoh = f"tcp/127.0.0.1:{free_tcp()}"
    stub_m = write_toml(workdir / f"stub_{n}.toml", mission_dict(n, offset, duration_s, None, True, key_file=key_file))
    gcs_m = write_toml(workdir / f"gcs_{n}.toml", mission_dict(n, offset, duration_s, zenoh, False, mqtt, key_file))
    sub = StateCounter(int(mqtt["port"]), f"gcs_scale_{n}") if mqtt is not None else None
    states = 0
    with stub(n, offset, stub_m, zenoh) as sp:
        trimmed = trim_streams(n, offset, key=key_file.read_bytes() if key_file is not None else None)
        argv = [sys.executable, "-c", "from swarmgcs.cli import main; main()", "start", str(gcs_m), "--no-live",
                "--duration", str(duration_s), "--runs-dir", str(workdir / "runs")]
        view_args = ["--view", f"127.0.0.1:{free_tcp()}"] if view else []
        g = Proc(argv + ([] if log else ["--no-log"]) + view_args, cwd=workdir)
        page: dict[str, Any] = {}
        try:
            url = g.wait_line(r"live view: (\S+)", 120.0) if view else None
            if view and url is None:
                raise RuntimeError(f"no live view URL: {g.err[-3:]}")
            # every vehicle in CAPTURE, or out of the mission (LOST/FAILED/FAILSAFE): the capture phase runs
            all_cap = r"^\[\s*[\d.]+ s\] " + " ".join(
                f"uav{i}:(CAPTURE|LOST|FAILED|FAILSAFE)" for i in range(n)) + r"\s*$"
            if g.wait_line(all_cap, 240.0) is None:
                raise RuntimeError(f"not every vehicle reached CAPTURE: {g.err[-3:]}")
            with browser_on(url.group(1)) if url is not None else contextlib.nullcontext({}) as page:
                c0, w0, s0 = cpu_s(g.p.pid), time.monotonic(), sub.count if sub else 0
                g.wait_line(r"uav\d+:END", duration_s + 60.0)
                c1, w1, s1 = cpu_s(g.p.pid), time.monotonic(), sub.count if sub else 0
            states = s1 - s0
            g.p.wait(240.0)
        finally:
            g.stop()
            if sub is not None:
                sub.close()
    m = None
    for line in g.out:
        m = re.search(r"run folder: (.+)$", line) or m
    if m is None:
        raise RuntimeError(f"no run folder: {g.out[-3:]} {g.err[-3:]}")
    run = Path(m.group(1).strip())
    run = run if run.is_absolute() else workdir / run
    summary = json.loads((run / "summary.json").read_text())
    ev = {e["kind"]: e["t_s"] for e in summary["events"] if e["kind"] in ("capture_started", "capture_over")}
    t0, t1 = ev["capture_started"], ev["capture_over"]
    if log:
        flog = read_flightlog(run / "flight.mcap", topics=lambda t: t.endswith("/setpoint"))
        fresh = [sum(1 for t, _ in flog.get(f"/vehicle/{i}/setpoint", []) if t0 <= t <= t1) / (t1 - t0)
                 for i in range(n)]
    else:  # no log: each vehicle's own capture-setpoint rate (first to last setpoint), from summary.json
        fresh = [float(summary["setpoint_rate_hz"].get(f"uav{i}", 0.0)) for i in range(n)]
    res = {"fresh_hz": fresh, "jitter_ms_p50": summary["loop_jitter_ms_p50"],
           "jitter_ms_p99": summary["loop_jitter_ms_p99"], "cpu_cores": (c1 - c0) / (w1 - w0), "window_s": t1 - t0,
           "trimmed_vehicles": trimmed, "lost": summary["vehicles_lost"], "failed": summary["vehicles_failed"],
           "stub": stub_rtf(sp), "flight_log": log}
    if signed:  # every link signed; what the signature check refused and what unsigned got through
        conns = summary["mavlink_rejected"]["connections"].values()
        sig = [c.get("signing", {}) for c in conns]
        res["signing"] = {"links": len(sig), "signed_links": sum(bool(c.get("signed")) for c in sig),
                          "verified_frames": sum(int(c.get("verified_frames", 0)) for c in sig),
                          "unsigned_used": sum(int(c.get("unsigned_used", 0)) for c in sig),
                          "rejected": sum(sum(c.get("rejected", {}).values()) for c in sig)}
    if view:
        res["view_snapshots_rendered_hz"] = page.get("snapshots_rendered", 0) / (w1 - w0)
    if mqtt is not None:
        res["mqtt"] = summary.get("mqtt")
        res["mqtt_states_received_hz_per_vehicle"] = states / (w1 - w0) / n
    return res


# ------------------------------------------------------------------------------ driver
START_SIDES = ("start", "start-mqtt", "start-nolog", "start-nolog-mqtt", "start-view", "start-signed")


def worker(side: str, n: int, offset: int, duration_s: float, workdir: Path) -> None:
    if side in ("direct", "direct-log"):
        log = workdir / f"direct_{n}.mcap" if side == "direct-log" else None
        asyncio.run(run_direct(n, offset, duration_s, log))
    elif side in ("mavsdk", "mavsdk-sync"):
        asyncio.run(run_mavsdk(n, offset, duration_s, side == "mavsdk-sync"))
    else:
        raise ValueError(side)


def run_side(side: str, n: int, offset: int, duration_s: float, workdir: Path) -> dict[str, Any]:
    if side in START_SIDES:
        res = run_start(n, offset, duration_s, workdir, log="nolog" not in side, mqtt="mqtt" in side,
                        view=side == "start-view", signed=side == "start-signed")
    else:
        stub_m = write_toml(workdir / f"stub_{n}.toml", mission_dict(n, offset, duration_s, None, True))
        with stub(n, offset, stub_m, None) as sp:
            trimmed = trim_streams(n, offset)
            w = Proc([sys.executable, __file__, "--worker", side, "--n", str(n), "--port-offset", str(offset),
                      "--duration", str(duration_s), "--workdir", str(workdir)])
            try:
                if w.wait_line(r"^\{", duration_s + 420.0, err=False) is not None:
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        w.p.wait(90.0)  # landing
            finally:
                w.stop()
            lines = [x for x in w.out if x.startswith("{")]
            if not lines:
                raise RuntimeError(f"{side} worker failed or timed out: {w.err[-6:]}")
            res = json.loads(lines[0])
            res["trimmed_vehicles"] = trimmed
        res["stub"] = stub_rtf(sp)
    f = np.asarray(res.pop("fresh_hz"))
    if side in START_SIDES:
        res["flying"] = n - int(res["lost"]) - int(res["failed"])
    res.update(rate_hz_min=float(f.min()), rate_hz_median=float(np.median(f)),
               cpu_pct_per_vehicle=100.0 * res["cpu_cores"] / max(int(res.get("flying", n)), 1))
    return res


def result_line(label: str, n: int, res: dict[str, Any]) -> str:
    mq = res.get("mqtt_states_received_hz_per_vehicle")
    load = res.get("load_1min", [math.nan, math.nan])
    return (f"{label:18s} N={n:4d}  rate min/median {res['rate_hz_min']:5.1f}/{res['rate_hz_median']:5.1f} Hz"
            f"  jitter p50/p99 {res['jitter_ms_p50']:5.2f}/{res['jitter_ms_p99']:6.2f} ms"
            f"  CPU {res['cpu_cores']:.2f} cores ({res['cpu_pct_per_vehicle']:.2f} %/vehicle)"
            f"  flying {res.get('flying', n)}/{n}  stub {res.get('stub', '?')}  load {load[0]:.1f}->{load[1]:.1f}"
            + (f"  mqtt states {mq:.2f} Hz/vehicle received" if mq is not None else ""))


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--n", type=int, nargs="+", default=[10, 50, 100])
    ap.add_argument("--duration", type=float, default=20.0, help="streaming window per run [s]")
    ap.add_argument("--sides", default=",".join((*START_SIDES, "direct", "direct-log", "mavsdk", "mavsdk-sync")))
    ap.add_argument("--port-offset", type=int, default=3000,
                    help="PX4 port offset (UDP 14540+offset...); keep it apart from tests' offsets (< 2000)")
    ap.add_argument("--repeat", type=int, default=1, help="rounds per N (sides interleaved); medians printed")
    ap.add_argument("--keep", default=None, metavar="DIR", help="work in DIR and keep run folders and logs")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--workdir", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker is not None:
        worker(args.worker, args.n[0], args.port_offset, args.duration, Path(args.workdir))
        return
    sides = [s.strip() for s in args.sides.split(",") if s.strip()]
    results: dict[str, dict[str, Any]] = {}
    with contextlib.ExitStack() as stack:
        if args.keep:
            Path(args.keep).mkdir(parents=True, exist_ok=True)
            tmp = args.keep
        else:
            tmp = stack.enter_context(tempfile.TemporaryDirectory(prefix="gcs_scale_"))
        for n in args.n:
            for rep in range(args.repeat):  # rounds interleave the sides, so slow drifts of load hit all
                for side in sides:
                    key = f"{side}@{n}" if args.repeat == 1 else f"{side}@{n}#{rep + 1}"
                    load0 = os.getloadavg()[0]
                    try:
                        res = run_side(side, n, args.port_offset, args.duration, Path(tmp))
                    except Exception as err:  # one failed side must not lose the others' figures
                        res = {"error": f"{type(err).__name__}: {err}"}
                    res["load_1min"] = [round(load0, 2), round(os.getloadavg()[0], 2)]  # before, after
                    results[key] = res
                    label = side if args.repeat == 1 else f"{side}#{rep + 1}"
                    if "error" in res:
                        print(f"{label:18s} N={n:4d}  ERROR {res['error']}", flush=True)
                        continue
                    print(result_line(label, n, res), flush=True)
            if args.repeat > 1:
                for side in sides:
                    runs = [results[f"{side}@{n}#{r + 1}"] for r in range(args.repeat)]
                    ok = [r for r in runs if "error" not in r]
                    if not ok:
                        continue
                    keys = ("jitter_ms_p50", "jitter_ms_p99", "cpu_cores", "rate_hz_min", "rate_hz_median")
                    med = {k: float(np.median([r[k] for r in ok])) for k in keys}
                    p99s = [round(r["jitter_ms_p99"], 2) for r in ok]
                    flying = min(int(r.get("flying", n)) for r in ok)
                    results[f"{side}@{n}"] = {**med, "runs": len(ok), "flying": flying, "jitter_ms_p99_all": p99s}
                    print(f"{side + ' median':18s} N={n:4d}  rate min {med['rate_hz_min']:5.1f} Hz  jitter p50/p99"
                          f" {med['jitter_ms_p50']:5.2f}/{med['jitter_ms_p99']:6.2f} ms"
                          f"  CPU {med['cpu_cores']:.2f} cores  ({len(ok)} runs; p99s {p99s})", flush=True)
    ratios: dict[str, float] = {}
    for n in args.n:
        for ours in ("start", "direct"):
            for theirs in ("mavsdk", "mavsdk-sync"):
                a, b = results.get(f"{ours}@{n}", {}), results.get(f"{theirs}@{n}", {})
                if "cpu_cores" in a and "cpu_cores" in b and a["cpu_cores"] > 0:
                    ratios[f"cpu_{theirs}_over_{ours}@{n}"] = b["cpu_cores"] / a["cpu_cores"]
        a, b = results.get(f"start@{n}", {}), results.get(f"start-signed@{n}", {})
        if "cpu_cores" in a and "cpu_cores" in b and a["cpu_cores"] > 0:  # what MAVLink 2 signing costs
            ratios[f"cpu_signed_over_start@{n}"] = b["cpu_cores"] / a["cpu_cores"]
    for k, v in ratios.items():
        print(f"ratio {k}: {v:.2f}")
    print(json.dumps({"benchmark": "gcs_scale", "rate_hz": RATE_HZ, "duration_s": args.duration,
                      "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                                  "load_1min": os.getloadavg()[0]},
                      "results": results, "ratios": ratios}))


if __name__ == "__main__":
    main()
