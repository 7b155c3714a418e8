"""Helpers for the ground-station end-to-end and fault tests (tests/test_e2e.py, tests/test_faults_gcs.py).

- test-local mission files: a bundled mission loaded as a dict, tables overridden, written back as TOML;
- ``swarmgcs start`` / ``sitl-stub`` as child processes whose output is pumped by threads, with
  *condition* waits that have deadlines (a line on stderr, a predicate on ground truth);
- a Zenoh recorder of the stub's ground truth (``<prefix>/uav/<id>/truth``), independent of the
  ground station, so the fault tests judge what the vehicles really did;
- process bookkeeping from /proc (children of a pid, CPU seconds).

Every wait here is bounded; nothing sleeps as a means of synchronisation.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarmgcs import schema
from swarmgcs.config import bundled_mission_dir

# the mission-test machinery of the pytest plugin (swarmgcs/testing.py): TOML writer, port
# reservation and ports, the simulator's account of its speed
from swarmgcs.testing import (  # noqa: F401 - re-exported to the test files
    _SPEED_RE,
    SLOW_RTF_FRACTION,
    PortReservation,
    StubSpeed,
    dump_toml,
    parse_stub_speed,
    reserve_port_offset,
    run_dir_speed,
    stub_ports,
    udp_free,
)

# F450 body size used by the separation assertions: the prop-tip span of the stub's F450, i.e.
# 2 × (arm 0.225 m × 1.55) = 0.70 m (sitl_stub/app.py::_body_radius_m: arm + 10-inch prop). It is
# stricter than the 0.45 m motor-to-motor diagonal of the DJI F450 frame.
F450_MOTOR_TO_MOTOR_M = 0.45
F450_BODY_SPAN_M = 2 * 0.225 * 1.55

SWARMGCS = [sys.executable, "-c", "from swarmgcs.cli import main; main()"]
SITL_STUB = [sys.executable, "-c", "from sitl_stub.cli import main; main()"]


# ------------------------------------------------------------------------------------ missions
def bundled(name: str) -> dict[str, Any]:
    """A bundled mission (config/missions/<name>.toml) as a dict."""
    return tomllib.loads((bundled_mission_dir() / f"{name}.toml").read_text())


def write_mission(path: Path, base: dict[str, Any], **tables: Any) -> Path:
    """Write ``base`` with each given table merged in (None removes a table; ``vehicles`` is a list)."""
    data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
    for name, table in tables.items():
        if table is None:
            data.pop(name, None)
        elif name == "vehicles":
            data[name] = table  # a list of inline tables
        else:
            data[name] = {**data.get(name, {}), **table}
    # the e2e flights end once captured and held (control.duration_s is the whole capture phase
    # otherwise), unless a test says otherwise
    data.setdefault("control", {}).setdefault("end_on_capture", True)
    path.write_text(dump_toml(data))
    return path


def vehicle_urls_px4(n: int, port_offset: int) -> list[dict[str, Any]]:
    """[[vehicles]] entries for a separately started stub: PX4's onboard ports, 14549 shared by i > 9."""
    return [{"url": f"udpin://127.0.0.1:{14540 + port_offset + min(i, 9)}", "sysid": i + 1} for i in range(n)]


# ---------------------------------------------------------------------------------- ports
def wait_ports_free(ports: Sequence[int], timeout_s: float) -> bool:
    """True once every UDP port can be bound (another run may still hold them)."""
    deadline = time.monotonic() + timeout_s
    ev = threading.Event()
    while True:
        if all(udp_free(p) for p in ports):
            return True
        if time.monotonic() > deadline:
            return False
        ev.wait(0.5)  # polling a resource we cannot subscribe to, bounded by the deadline


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ------------------------------------------------------------------------------- processes
class Child:
    """A child process whose stdout/stderr lines are collected by threads; lines can be awaited."""

    def __init__(self, argv: Sequence[str], *, cwd: Path | None = None, env: dict[str, str] | None = None) -> None:
        self.argv = list(argv)
        self.cwd = cwd
        self.started_unix_s = time.time()
        self.proc = subprocess.Popen(
            self.argv, cwd=cwd, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True, start_new_session=True,
        )
        self.out: list[str] = []
        self.err: list[str] = []
        self._cond = threading.Condition()
        self._threads = [threading.Thread(target=self._pump, args=(s, buf), daemon=True)
                         for s, buf in ((self.proc.stdout, self.out), (self.proc.stderr, self.err))]
        for t in self._threads:
            t.start()
        if _flies_simulator(self.argv):
            register_speed_source(lambda: _child_speeds(self))

    def _pump(self, stream: Any, buf: list[str]) -> None:
        for line in stream:
            with self._cond:
                buf.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def wait_line(self, pattern: str, timeout_s: float, *, stream: str = "err") -> re.Match[str] | None:
        """The first line (already seen or coming) matching ``pattern``, None at the deadline or at exit."""
        rx = re.compile(pattern)
        buf = self.err if stream == "err" else self.out
        deadline = time.monotonic() + timeout_s
        seen = 0
        with self._cond:
            while True:
                for line in buf[seen:]:
                    m = rx.search(line)
                    if m:
                        return m
                seen = len(buf)
                rem = deadline - time.monotonic()
                if rem <= 0 or (self.proc.poll() is not None and not any(t.is_alive() for t in self._threads)):
                    return None
                self._cond.wait(min(rem, 0.5))

    def wait_exit(self, timeout_s: float) -> int | None:
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def join_output(self, timeout_s: float = 5.0) -> None:
        for t in self._threads:
            t.join(timeout_s)

    def kill(self) -> None:
        """SIGKILL the child's whole process group (it runs in its own session)."""
        if self.proc.poll() is None:
            with suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)

    def stop(self, grace_s: float = 10.0) -> None:
        """SIGTERM, then SIGKILL after ``grace_s``; safe to call twice."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            if self.wait_exit(grace_s) is None:
                self.kill()
        self.join_output()

    def tail(self, n: int = 30) -> str:
        return "\n".join(["--- stdout", *self.out[-n:], "--- stderr", *self.err[-n:]])


def child_pids(pid: int) -> list[int]:
    """Direct children of ``pid`` (from /proc/<p>/stat)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rfind(")") + 2:].split()
        if int(fields[1]) == pid:
            out.append(int(d.name))
    return out


def pid_alive(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rfind(")") + 2:].split()[0] != "Z"


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of ``pid`` so far."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    fields = stat[stat.rfind(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# ---------------------------------------------------------------------------- ground truth
@dataclass
class TruthRecorder:
    """Every truth sample the stub publishes on Zenoh (vehicles and target), with condition waits.

    Connects to the stub's Zenoh listen endpoint (loopback peer, no scouting) and subscribes to
    ``<prefix>/uav/*/truth`` and ``<prefix>/target/truth``. Callbacks run on Zenoh's threads; the
    samples go into lists under a condition variable, so a test can wait for a predicate on the
    newest truth with a deadline. Times are the stub's own sim time (``t_s``), not the ground
    station's.
    """

    prefix: str
    connect: str
    vehicles: list[schema.VehicleTruth] = field(default_factory=list)
    target: list[schema.TargetTruth] = field(default_factory=list)
    rejected: int = 0

    def __post_init__(self) -> None:
        self._cond = threading.Condition()
        self._session: Any = None
        self._subs: list[Any] = []
        self._latest: dict[int, schema.VehicleTruth] = {}

    def __enter__(self) -> TruthRecorder:
        import zenoh

        from swarmgcs.bus import zenoh_config

        self._session = zenoh.open(zenoh_config([], [self.connect]))
        self._subs = [
            self._session.declare_subscriber(f"{self.prefix}/uav/*/truth", self._on_vehicle),
            self._session.declare_subscriber(schema.key_target_truth(self.prefix), self._on_target),
        ]
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            for sub in self._subs:
                sub.undeclare()
        finally:
            if self._session is not None:
                self._session.close()
            self._subs, self._session = [], None

    def _on_vehicle(self, sample: Any) -> None:
        try:
            msg = schema.decode(sample.payload.to_bytes(), schema.VehicleTruth)
        except schema.SchemaError:
            with self._cond:
                self.rejected += 1
            return
        with self._cond:
            self.vehicles.append(msg)
            self._latest[msg.id] = msg
            self._cond.notify_all()

    def _on_target(self, sample: Any) -> None:
        try:
            msg = schema.decode(sample.payload.to_bytes(), schema.TargetTruth)
        except schema.SchemaError:
            with self._cond:
                self.rejected += 1
            return
        with self._cond:
            self.target.append(msg)

    def of(self, vid: int) -> list[schema.VehicleTruth]:
        with self._cond:
            return [m for m in self.vehicles if m.id == vid]

    def latest(self) -> dict[int, schema.VehicleTruth]:
        with self._cond:
            return dict(self._latest)

    def wait_for(self, pred: Callable[[dict[int, schema.VehicleTruth]], bool], timeout_s: float) -> bool:
        """Wait until ``pred(newest truth per vehicle)`` holds; False at the deadline."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                if self._latest and pred(dict(self._latest)):
                    return True
                rem = deadline - time.monotonic()
                if rem <= 0:
                    return False
                self._cond.wait(min(rem, 0.5))

    def frames(self, n: int) -> list[tuple[float, dict[int, schema.VehicleTruth], schema.TargetTruth | None]]:
        """Truth grouped by sim tick: (t_s, {id: vehicle}, target) for ticks where all n vehicles reported."""
        with self._cond:
            vs, ts = list(self.vehicles), list(self.target)
        by_t: dict[float, dict[int, schema.VehicleTruth]] = {}
        for m in vs:
            by_t.setdefault(m.t_s, {})[m.id] = m
        tgt = {m.t_s: m for m in ts}
        return [(t, by_t[t], tgt.get(t)) for t in sorted(by_t) if len(by_t[t]) == n]


def stub_zenoh_from_ready(line: str) -> tuple[str, str] | None:
    """(endpoint, prefix) from a stub ready line ("... zenoh tcp/127.0.0.1:P prefix swarm/x")."""
    m = re.search(r"zenoh (\S+?) prefix (\S+?)\)?$", line.strip())
    if not m:
        return None
    return m.group(1).split(",")[0], m.group(2)


# ------------------------------------------------------------------------------ runs
@dataclass
class RunResult:
    code: int
    summary: dict[str, Any]
    run_dir: Path
    stdout: list[str]
    stderr: list[str]


def find_run_dir(stdout: Sequence[str]) -> Path | None:
    for line in stdout:
        m = re.search(r"run folder: (.+)$", line)
        if m:
            return Path(m.group(1).strip())
    return None


def load_summary(run_dir: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((run_dir / "summary.json").read_text())
    return data


@contextmanager
def started(argv: Sequence[str], *, cwd: Path | None = None) -> Iterator[Child]:
    """A child that is always stopped (SIGTERM, then SIGKILL of its process group) on the way out."""
    ch = Child(argv, cwd=cwd)
    try:
        yield ch
    finally:
        ch.stop()
        if pid_alive(ch.pid):  # pragma: no cover - stop() kills the group
            ch.kill()


def run_gcs(mission: Path | None, cwd: Path, timeout_s: float, *extra: str) -> RunResult:
    """``swarmgcs start [MISSION] --no-live``, bounded by ``timeout_s``; its summary.json."""
    argv = [*SWARMGCS, "start", *([str(mission)] if mission is not None else []), "--no-live", *extra]
    with started(argv, cwd=cwd) as ch:
        return finish_run(ch, cwd, timeout_s)


# ------------------------------------------------------------------------ truth analysis
@dataclass
class TruthCapture:
    """What the ground truth says about a capture phase (the stub's sim time, metres)."""

    t_start_s: float  # first tick with every vehicle armed in OFFBOARD
    t_end_s: float  # last tick before a vehicle left OFFBOARD
    min_s: float  # min over vehicles and ticks of zᵀPz (capture dimension)
    min_separation_m: float  # min over ticks of the smallest 3-D distance between two vehicles
    final_s: dict[int, float]
    settle_time_s: float | None  # from t_start to the last tick with a vehicle outside s <= c², None if it ends outside
    max_alt_error_m: float  # after settling: max |z_i - z_T| (planar capture holds the target's altitude)
    target_vel_enu_m_s: tuple[float, float, float]  # mean target velocity over the capture phase
    ticks: int
    flight_min_s: float = math.inf  # min of zᵀPz over every armed vehicle's every tick, take-off to disarm
    flight_ticks: int = 0  # ticks with at least one vehicle armed


def capture_end_s(summary: dict[str, Any]) -> float | None:
    """The ground station's end of the capture phase (sim s; the first agent's with ``--agents``)."""
    if summary.get("capture_end_s") is not None:
        return float(summary["capture_end_s"])
    for ev in summary.get("events", []):
        if ev.get("kind") == "capture_over":
            return float(ev["t_s"])
    return None


def analyse_capture(rec: TruthRecorder, n: int, P: Any, c: float, dim: int,
                    capture_end_s: float | None = None) -> TruthCapture:
    """Recompute the capture figures from the stub's truth alone (independent of the ground station).

    The capture phase is the span with every vehicle armed in OFFBOARD, cut at ``capture_end_s``
    (the ground station's end of capture: its vehicles stay in OFFBOARD to leave the ring after
    it). The whole-flight figure covers every armed vehicle at every tick."""
    import numpy as np

    P = np.asarray(P, dtype=float)
    frames = [f for f in rec.frames(n) if f[2] is not None]
    flight_min_s, flight_ticks = math.inf, 0
    for _, vs, tgt in frames:
        armed = [v for v in vs.values() if v.armed]
        if armed and tgt is not None:
            z = np.array([v.pos_enu_m for v in armed])[:, :dim] - np.asarray(tgt.pos_enu_m)[:dim]
            flight_min_s = min(flight_min_s, float(np.einsum("ij,jk,ik->i", z, P, z).min()))
            flight_ticks += 1
    end = math.inf if capture_end_s is None else capture_end_s
    in_cap = [t <= end and all(v.mode == "OFFBOARD" and v.armed for v in vs.values()) for t, vs, _ in frames]
    assert any(in_cap), "truth never shows every vehicle armed in OFFBOARD"
    k0 = in_cap.index(True)
    k1 = k0
    while k1 + 1 < len(frames) and in_cap[k1 + 1]:
        k1 += 1
    window = frames[k0:k1 + 1]
    min_s, min_sep = math.inf, math.inf
    last_out: float | None = None
    s_rows: list[tuple[float, Any, Any]] = []
    for t, vs, tgt in window:
        assert tgt is not None
        pos = np.array([vs[i].pos_enu_m for i in range(n)])
        z = pos[:, :dim] - np.asarray(tgt.pos_enu_m)[:dim]
        s = np.einsum("ij,jk,ik->i", z, P, z)
        min_s = min(min_s, float(s.min()))
        if n > 1:
            dist = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)
            min_sep = min(min_sep, float(dist[np.triu_indices(n, 1)].min()))
        if float(s.max()) > c**2:
            last_out = t
        s_rows.append((t, s, pos[:, 2] - tgt.pos_enu_m[2]))
    t_start, t_end = window[0][0], window[-1][0]
    final = {i: float(s_rows[-1][1][i]) for i in range(n)}
    ended_out = last_out is not None and last_out >= t_end
    settle = None if ended_out else (0.0 if last_out is None else last_out - t_start)
    t_settled = t_start if settle is None else t_start + settle
    alt_err = max((float(np.abs(dz).max()) for t, _, dz in s_rows if t >= t_settled), default=math.nan)
    vel = np.mean([np.asarray(tgt.vel_enu_m_s) for _, _, tgt in window if tgt is not None], axis=0)
    return TruthCapture(t_start, t_end, min_s, min_sep, final, settle, alt_err,
                        (float(vel[0]), float(vel[1]), float(vel[2])), len(window), flight_min_s, flight_ticks)


@contextmanager
def gcs_with_truth(mission: Path | None, cwd: Path, *extra: str, ready_timeout_s: float = 60.0) -> Iterator[
        tuple[Child, TruthRecorder]]:
    """``swarmgcs start [MISSION]`` (with [sitl]) plus a truth recorder on its simulator's Zenoh."""
    argv = [*SWARMGCS, "start", *([str(mission)] if mission is not None else []), "--no-live", *extra]
    with started(argv, cwd=cwd) as ch:
        m = ch.wait_line(r"simulator up \((.*)\)\s*$", ready_timeout_s)
        assert m is not None, f"the ground station did not report its simulator up\n{ch.tail()}"
        zp = stub_zenoh_from_ready(m.group(1))
        assert zp is not None, f"no Zenoh endpoint in the simulator's ready line: {m.group(1)!r}"
        with TruthRecorder(prefix=zp[1], connect=zp[0]) as rec:
            yield ch, rec


def finish_run(ch: Child, cwd: Path, timeout_s: float) -> RunResult:
    """Wait (bounded) for ``swarmgcs start`` to exit; its exit status and summary.json."""
    code = ch.wait_exit(timeout_s)
    if code is None:
        raise AssertionError(f"swarmgcs start did not exit within {timeout_s} s\n{ch.tail()}")
    ch.join_output()
    run_dir = find_run_dir(ch.out)
    assert run_dir is not None, f"no 'run folder:' line on stdout\n{ch.tail()}"
    if not run_dir.is_absolute():
        run_dir = cwd / run_dir
    return RunResult(code, load_summary(run_dir), run_dir, list(ch.out), list(ch.err))


def sitl_rtf(run_dir: Path) -> str:
    """The simulator's own account of its real-time factor (sitl.log 'stopped at ... (rtf X, N slips)')."""
    try:
        text = (run_dir / "sitl.log").read_text(errors="replace")
    except OSError:
        return "(no sitl.log)"
    m = re.findall(r"stopped at t=\S+ s \(rtf [^)]*\)", text)
    return m[-1] if m else "(no rtf line)"


@dataclass
class ExternalStub:
    child: Child
    zenoh_endpoint: str
    prefix: str
    port_offset: int


@contextmanager
def external_stub(mission: Path, port_offset: int, *args: str, ready_timeout_s: float = 30.0) -> Iterator[
        ExternalStub]:
    """``sitl-stub --mission MISSION --port-offset K --zenoh-listen tcp/127.0.0.1:<free>`` ARGS, until ready."""
    zp = f"tcp/127.0.0.1:{free_tcp_port()}"
    argv = [*SITL_STUB, "--mission", str(mission), "--port-offset", str(port_offset), "--zenoh-listen", zp,
            "--log-level", "INFO", *args]
    with started(argv) as ch:
        m = ch.wait_line(r"^sitl-stub ready: .*", ready_timeout_s, stream="out")
        assert m is not None, f"sitl-stub did not get ready\n{ch.tail()}"
        parsed = stub_zenoh_from_ready(m.group(0))
        assert parsed is not None, m.group(0)
        yield ExternalStub(ch, parsed[0], parsed[1], port_offset)


def gcs_mission_for(stub: ExternalStub, path: Path, base: dict[str, Any], n: int,
                    urls: list[dict[str, Any]] | None = None, **tables: Any) -> Path:
    """The ground station's side of a separately started stub: no [sitl], [[vehicles]] URLs, Zenoh to the stub."""
    return write_mission(path, base, sitl=None, vehicles=urls or vehicle_urls_px4(n, stub.port_offset),
                         zenoh={"connect": [stub.zenoh_endpoint]}, **tables)


# ------------------------------------------------------------- the simulator's achieved speed
# A flight test runs the simulator faster than real time; on a loaded machine the stub falls
# behind its declared speed, and the ground station (which paces itself on wall time × the declared
# speed) then sees late heartbeats, stale setpoints and capture laws run on the wrong clock: the test
# would fail for the machine, not for the software. The stub reports what it achieved when it stops
# (sitl_stub/app.py: "stopped at t=... s (rtf X, N slips)", on its stderr, i.e. the run folder's
# sitl.log when swarmgcs started it); a slip is a stall of > 0.25 s of wall time it gave up catching
# up. tests/conftest.py turns the failure of a flight test during which a stub was too slow into a
# skip that says so (machine_too_slow below), so a load-dependent test never gives a wrong verdict.
# Every child that flies a simulator registers here (Child.__init__, stub_util.run_stub); the
# conftest hook looks at those started during a test, and at the run folders of its fixtures.
_speed_sources: list[Callable[[], list[StubSpeed]]] = []


def register_speed_source(fn: Callable[[], list[StubSpeed]]) -> None:
    _speed_sources.append(fn)


def speed_sources_mark() -> int:
    """A mark: machine_too_slow(since=mark) looks at what registers after it."""
    return len(_speed_sources)


def _flies_simulator(argv: Sequence[str]) -> bool:
    text = " ".join(argv)
    return "sitl_stub" in text or ("swarmgcs" in text and bool({"start", "agent"} & set(argv)))


def _child_speeds(ch: Child) -> list[StubSpeed]:
    """A sitl-stub child: its stderr; a swarmgcs child: the sitl.log of its run folder(s)."""
    with ch._cond:
        out_lines, err_lines = list(ch.out), list(ch.err)
    err = "\n".join(err_lines)
    if any(line.startswith("sitl-stub ready") for line in out_lines):
        rep = parse_stub_speed("\n".join(out_lines) + "\n" + err, f"sitl-stub pid {ch.pid}")
        return [rep] if rep is not None else []
    declared = _SPEED_RE.findall(" ".join(line for line in err_lines if "simulator up" in line))
    speed = float(declared[-1]) if declared else None
    dirs = {d for d in (find_run_dir(out_lines),) if d is not None}
    if not dirs:  # killed before it said where: the runs folder it was given, newest first
        argv = ch.argv
        base = Path(argv[argv.index("--runs-dir") + 1]) if "--runs-dir" in argv else Path("runs")
        base = base if base.is_absolute() or ch.cwd is None else ch.cwd / base
        with suppress(OSError):
            dirs = {d for d in base.iterdir() if d.is_dir() and d.stat().st_mtime >= ch.started_unix_s - 1}
    reps = []
    for d in dirs:
        d = d if d.is_absolute() or ch.cwd is None else ch.cwd / d
        rep = run_dir_speed(d, speed)
        if rep is not None:
            reps.append(rep)
    return reps


def fixture_speeds(values: Sequence[Any]) -> list[StubSpeed]:
    """Accounts of flights a test judges through its fixtures (objects with a ``run_dir``), and of
    any run folder under its ``tmp_path``."""
    out: list[StubSpeed] = []
    for v in values:
        meter = getattr(v, "clock_meter", None)
        if isinstance(meter, ClockMeter):
            out.extend(meter.reports())
        rd = getattr(v, "run_dir", None)
        if isinstance(rd, Path):
            sp = getattr(v, "speed", None)
            rep = run_dir_speed(rd, float(sp) if isinstance(sp, int | float) else None)
            if rep is not None:
                out.append(rep)
        elif isinstance(v, Path) and v.is_dir():  # tmp_path: flights started by other means
            for log in sorted(v.glob("**/sitl.log"))[:20]:
                rep = run_dir_speed(log.parent)
                if rep is not None:
                    out.append(rep)
    return out


def machine_too_slow(since: int, fixture_values: Sequence[Any] = ()) -> str | None:
    """The skip reason when a simulator of this test (started after mark ``since``, or behind one
    of its fixtures) did not hold its speed; None when every account says it did (or none exists)."""
    reps: list[StubSpeed] = []
    for fn in _speed_sources[since:]:
        with suppress(Exception):
            reps.extend(fn())
    reps.extend(fixture_speeds(fixture_values))
    if any(not r.live for r in reps):  # the stubs' own accounts, when there are any
        reps = [r for r in reps if not r.live]
    seen: set[tuple[str, float]] = set()
    slow = []
    for r in reps:
        key = (r.source, r.sim_s)
        if r.too_slow and key not in seen:
            seen.add(key)
            slow.append(r.describe())
    return "machine too slow: " + "; ".join(slow) if slow else None


class ClockMeter:
    """The stub's achieved speed as seen live on its Zenoh ``<prefix>/clock`` (10 Hz of sim time):
    for flights whose stub cannot report when it stops (killed with its ground station). Registers
    itself as a speed source; ``close()`` ends the subscription."""

    STALL_S = 0.25  # a gap of this much wall time beyond the clock's period counts as a stall

    def __init__(self, connect: str, prefix: str, speed: float | None) -> None:
        import zenoh

        from swarmgcs.bus import zenoh_config

        self.speed = speed
        self.where = f"clock of {prefix}"
        self._samples: list[tuple[float, float]] = []  # (monotonic at arrival, sim t_s)
        self._lock = threading.Lock()
        self._session: Any = zenoh.open(zenoh_config([], [connect]))
        self._sub: Any = self._session.declare_subscriber(schema.key_clock(prefix), self._on_clock)
        register_speed_source(self.reports)

    def _on_clock(self, sample: Any) -> None:
        try:
            msg = schema.decode(sample.payload.to_bytes(), schema.Clock)
        except schema.SchemaError:
            return
        with self._lock:
            self._samples.append((time.monotonic(), msg.t_s))
            if self.speed is None:
                self.speed = msg.speed

    def reports(self) -> list[StubSpeed]:
        with self._lock:
            s = list(self._samples)
        if len(s) < 2 or s[-1][0] <= s[0][0]:
            return []
        period = (s[-1][1] - s[0][1]) / max(1, len(s) - 1) / (self.speed or 1.0)
        stalls = sum(1 for a, b in itertools.pairwise(s) if b[0] - a[0] > period + self.STALL_S)
        rtf = (s[-1][1] - s[0][1]) / (s[-1][0] - s[0][0])
        return [StubSpeed(self.where, self.speed, rtf, stalls, s[-1][1], live=True)]

    def sim_time_at(self, monotonic_s: float) -> float | None:
        """The simulator's clock at ``time.monotonic() == monotonic_s``: the newest sample received
        by then (None before the first)."""
        with self._lock:
            before = [t for mono, t in self._samples if mono <= monotonic_s]
        return before[-1] if before else None

    def close(self) -> None:
        with suppress(Exception):
            self._sub.undeclare()
        with suppress(Exception):
            self._session.close()
