"""Helpers for the sitl_stub tests: run ``sitl-stub`` as a child process, talk raw MAVLink over UDP.

Every wait is bounded; nothing sleeps where a message can be awaited.
"""

from __future__ import annotations

import collections
import math
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

from gcs_e2e_util import parse_stub_speed, register_speed_source
from pymavlink.dialects.v20 import common as mavlink2

NAN = math.nan
REPLY_TYPES = frozenset({"AUTOPILOT_VERSION", "MESSAGE_INTERVAL", "PARAM_VALUE", "GPS_GLOBAL_ORIGIN"})


def free_port_offset(n_vehicles: int) -> int:
    """A port offset K whose PX4-scheme ports (14540+K.., 14580+K.., 18570+K..) are free on loopback,
    reserved for this test process (tests/conftest.py::free_port_offset)."""
    from conftest import free_port_offset as reserve

    return reserve(n_vehicles)


@dataclass
class StubProcess:
    proc: subprocess.Popen[str]
    ready_line: str
    port_offset: int
    stderr_lines: list[str]

    def onboard_port(self, i: int) -> int:
        """Where vehicle i sends its onboard link (the client binds this)."""
        return 14540 + self.port_offset + min(i, 9)

    def onboard_local(self, i: int) -> int:
        return 14580 + self.port_offset + i

    def gcs_local(self, i: int) -> int:
        return 18570 + self.port_offset + i

    @property
    def gcs_port(self) -> int:
        return 14550 + self.port_offset

    def alive(self) -> bool:
        return self.proc.poll() is None


@contextmanager
def run_stub(args: Sequence[str], *, n_vehicles: int, ready_timeout_s: float = 20.0,
             port_offset: int | None = None) -> Iterator[StubProcess]:
    """Start ``python -m sitl_stub.cli ARGS --port-offset K``; yield once the ready line is printed."""
    k = free_port_offset(n_vehicles) if port_offset is None else port_offset
    # INFO: the stub then reports the speed it achieved when it stops (the "machine too slow" check)
    level = [] if "--log-level" in args else ["--log-level", "INFO"]
    cmd = [sys.executable, "-m", "sitl_stub.cli", *args, *level, "--port-offset", str(k)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stderr_lines: list[str] = []

    def pump_err() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            stderr_lines.append(line)

    threading.Thread(target=pump_err, daemon=True).start()
    line_box: list[str] = []

    def read_ready() -> None:
        assert proc.stdout is not None
        line_box.append(proc.stdout.readline())

    t = threading.Thread(target=read_ready, daemon=True)
    t.start()
    t.join(ready_timeout_s)
    # its account of the speed it achieved, for the "machine too slow" check (tests/gcs_e2e_util.py)
    register_speed_source(lambda: [r for r in [parse_stub_speed("".join(line_box) + "".join(stderr_lines),
                                                                f"sitl-stub pid {proc.pid}")] if r is not None])
    try:
        if not line_box or not line_box[0].startswith("sitl-stub ready"):
            raise RuntimeError(f"stub did not get ready: {line_box!r}; stderr: {''.join(stderr_lines)[-2000:]}")
        yield StubProcess(proc, line_box[0].strip(), k, stderr_lines)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)


class MavClient:
    """A raw pymavlink client on one UDP port (like MAVSDK's udpin://0.0.0.0:PORT)."""

    def __init__(self, port: int, *, sysid: int = 245, compid: int = 190, signing_key: bytes | None = None,
                 link_id: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind(("127.0.0.1", port))
        self.port = port
        self.rx = mavlink2.MAVLink(None, sysid, compid)
        self.rx.robust_parsing = True
        self.tx = mavlink2.MAVLink(None, sysid, compid)
        if signing_key is not None:
            self.setup_signing(signing_key, link_id)
        self.remotes: dict[int, tuple[str, int]] = {}
        self.last_heartbeat: dict[int, mavlink2.MAVLink_message] = {}
        # replies that arrive while command() waits for its ACK (PX4 sends the message before the ACK)
        self._stash: collections.deque[mavlink2.MAVLink_message] = collections.deque(maxlen=200)

    def setup_signing(self, key: bytes, link_id: int = 0) -> None:
        ts = int((time.time() - 1420070400) * 100_000)
        for mav in (self.tx, self.rx):
            mav.signing.secret_key = key
            mav.signing.link_id = link_id
            mav.signing.timestamp = ts
            mav.signing.allow_unsigned_callback = lambda m, mid: True
        self.tx.signing.sign_outgoing = True

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> MavClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- receive
    def _recv(self, deadline: float) -> list[mavlink2.MAVLink_message]:
        if self._stash:
            out = list(self._stash)
            self._stash.clear()
            return out
        rem = deadline - time.monotonic()
        if rem <= 0:
            return []
        self.sock.settimeout(rem)
        try:
            data, addr = self.sock.recvfrom(65535)
        except TimeoutError:
            return []
        return self._parse(data, addr)

    def _parse(self, data: bytes, addr: tuple[str, int]) -> list[mavlink2.MAVLink_message]:
        out = []
        for m in self.rx.parse_buffer(data) or []:
            if isinstance(m, mavlink2.MAVLink_bad_data):
                continue
            self.remotes[m.get_srcSystem()] = (addr[0], addr[1])
            if m.get_type() == "HEARTBEAT":
                self.last_heartbeat[m.get_srcSystem()] = m
            out.append(m)
        return out

    def newest_queued(self, mtype: str, sysid: int) -> mavlink2.MAVLink_message | None:
        """Read everything already queued on the socket (without waiting) and return the newest
        ``mtype`` from ``sysid`` in it: what the vehicle sent last before now, however far behind
        this reader was."""
        newest = None
        self.sock.setblocking(False)
        try:
            while True:
                try:
                    data, addr = self.sock.recvfrom(65535)
                except BlockingIOError:
                    break
                for m in self._parse(data, addr):
                    if m.get_type() == mtype and m.get_srcSystem() == sysid:
                        newest = m
        finally:
            self.sock.setblocking(True)
        return newest

    def wait(self, pred: Callable[[mavlink2.MAVLink_message], bool], timeout: float) -> mavlink2.MAVLink_message | None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for m in self._recv(deadline):
                if pred(m):
                    return m
        return None

    def wait_type(self, mtype: str, timeout: float, sysid: int | None = None,
                  cond: Callable[[mavlink2.MAVLink_message], bool] | None = None) -> mavlink2.MAVLink_message | None:
        return self.wait(lambda m: m.get_type() == mtype and (sysid is None or m.get_srcSystem() == sysid)
                         and (cond is None or cond(m)), timeout)

    def collect(self, duration_s: float, sysid: int | None = None) -> collections.Counter[str]:
        c: collections.Counter[str] = collections.Counter()
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            for m in self._recv(deadline):
                if sysid is None or m.get_srcSystem() == sysid:
                    c[m.get_type()] += 1
        return c

    def collect_sim(self, sim_s: float, sysid: int, timeout_s: float) -> tuple[collections.Counter[str], float, float]:
        """Count sysid's messages over ``sim_s`` of the stub's sim time (between two ATTITUDE stamps).

        Returns (counts, sim span s, wall span s). Messages on one socket arrive in the order sent, so
        what arrives between the two ATTITUDE marks was sent in that sim window: rates per sim second,
        as in PX4's lockstep SITL, whatever the machine's load does to the real-time factor.
        """
        c: collections.Counter[str] = collections.Counter()
        t_start: int | None = None
        w_start = 0.0
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for m in self._recv(deadline):
                if m.get_srcSystem() != sysid:
                    continue
                if m.get_type() == "ATTITUDE":
                    if t_start is None:
                        t_start, w_start = m.time_boot_ms, time.monotonic()
                        continue
                    if m.time_boot_ms >= t_start + sim_s * 1000:
                        c["ATTITUDE"] += 0  # the closing mark is not counted
                        return c, (m.time_boot_ms - t_start) / 1000.0, time.monotonic() - w_start
                if t_start is not None:
                    c[m.get_type()] += 1
        raise TimeoutError(f"{sim_s} sim s of sysid {sysid} not seen within {timeout_s} s")

    def collect_msgs(self, duration_s: float, mtype: str, sysid: int) -> list[mavlink2.MAVLink_message]:
        out: list[mavlink2.MAVLink_message] = []
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            out.extend(m for m in self._recv(deadline) if m.get_type() == mtype and m.get_srcSystem() == sysid)
        return out

    # -- send
    def send(self, msg: mavlink2.MAVLink_message, sysid: int) -> None:
        buf = msg.pack(self.tx)
        self.tx.seq = (self.tx.seq + 1) % 256
        self.send_raw(buf, sysid)

    def send_raw(self, buf: bytes, sysid: int) -> None:
        addr = self.remotes.get(sysid)
        assert addr is not None, f"no address known for sysid {sysid}"
        self.sock.sendto(buf, addr)

    def heartbeat(self, sysid: int) -> None:
        self.send(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), sysid)

    def command(self, sysid: int, command: int, *p: float, tcomp: int = 1, tsys: int | None = None,
                wait_s: float = 1.0, n_acks: int = 1) -> list[tuple[int, int, int, int]]:
        """COMMAND_LONG; returns the ACKs seen for it within wait_s (stops early after n_acks).

        DO_SET_MODE (176) always waits for PX4's second ACK so that it cannot be mistaken for the
        answer to the next request.
        """
        if command == 176:
            n_acks = max(n_acks, 2)
        params = list(p) + [0.0] * (7 - len(p))
        self.send(mavlink2.MAVLink_command_long_message(sysid if tsys is None else tsys, tcomp, command, 0,
                                                        *params), sysid)
        acks: list[tuple[int, int, int, int]] = []
        keep: list[mavlink2.MAVLink_message] = []
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and len(acks) < n_acks:
            for m in self._recv(deadline):
                if m.get_type() == "COMMAND_ACK" and m.command == command and m.get_srcSystem() == sysid:
                    acks.append((m.command, m.result, m.target_system, m.target_component))
                elif m.get_type() in REPLY_TYPES:
                    keep.append(m)
        self._stash.extend(keep)
        return acks

    def ack_result(self, sysid: int, command: int, *p: float, **kw: float) -> int | None:
        acks = self.command(sysid, command, *p, **kw)  # type: ignore[arg-type]
        return acks[0][1] if acks else None

    def setpoint(self, sysid: int, *, type_mask: int, frame: int = 1, x: float = 0.0, y: float = 0.0, z: float = 0.0,
                 vx: float = 0.0, vy: float = 0.0, vz: float = 0.0, ax: float = 0.0, ay: float = 0.0,
                 az: float = 0.0, yaw: float = 0.0, yaw_rate: float = 0.0, tsys: int | None = None,
                 tcomp: int = 1) -> None:
        self.send(mavlink2.MAVLink_set_position_target_local_ned_message(
            0, sysid if tsys is None else tsys, tcomp, frame, type_mask, x, y, z, vx, vy, vz, ax, ay, az, yaw,
            yaw_rate), sysid)


class SetpointStreamer:
    """Sends a setpoint at a fixed rate from a background thread (like MAVSDK's 20 Hz offboard stream)."""

    def __init__(self, client: MavClient, sysid: int, rate_hz: float = 20.0, **sp: float) -> None:
        self.client, self.sysid, self.period = client, sysid, 1.0 / rate_hz
        self.sp = dict(sp)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._t = threading.Thread(target=self._run, daemon=True)

    def set(self, **sp: float) -> None:
        with self._lock:
            self.sp = dict(sp)

    def _run(self) -> None:
        tx = mavlink2.MAVLink(None, 245, 190)
        sock = self.client.sock  # the same socket: the stub replies to the address it last heard
        addr = self.client.remotes[self.sysid]
        next_t = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                sp = dict(self.sp)
            tm = int(sp.pop("type_mask"))
            frame = int(sp.pop("frame", 1))
            f = {k: float(sp.get(k, 0.0)) for k in ("x", "y", "z", "vx", "vy", "vz", "ax", "ay", "az", "yaw",
                                                     "yaw_rate")}
            msg = mavlink2.MAVLink_set_position_target_local_ned_message(
                0, self.sysid, 1, frame, tm, f["x"], f["y"], f["z"], f["vx"], f["vy"], f["vz"], f["ax"], f["ay"],
                f["az"], f["yaw"], f["yaw_rate"])
            sock.sendto(msg.pack(tx), addr)
            tx.seq = (tx.seq + 1) % 256
            next_t += self.period
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def __enter__(self) -> SetpointStreamer:
        self._t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._t.join(timeout=2)


# PX4 custom modes (main << 16 | sub << 24)
MODE_LOITER = 50593792
MODE_TAKEOFF = 33816576
MODE_LAND = 100925440
MODE_RTL = 84148224
MODE_OFFBOARD = 393216
MODE_POSCTL = 196608
MODE_ALTCTL = 131072

VEL_ONLY_MASK = 3527  # 0x0DC7: velocity only, yaw and yaw rate ignored
