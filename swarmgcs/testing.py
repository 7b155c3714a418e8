"""Mission tests: fly a mission on the bundled simulator and judge it (the ``swarm_flight`` pytest
fixture of :mod:`swarmgcs.pytest_plugin` is a thin layer over this module).

:func:`fly_mission` writes a copy of the mission with the requested simulator speed, capture
duration and a MAVLink port offset reserved for this flight (:func:`reserve_port_offset`: a lock
file per block of ports, so flights of parallel processes, e.g. pytest-xdist workers, never share
a port), runs ``swarmgcs start`` on it as a child process (bounded: SIGTERM lands the fleet, then
SIGKILL), and returns the verdict of its ``summary.json`` as a :class:`FlightResult`. When the
simulator did not hold the requested speed (its own account in ``sitl.log``: an achieved real-time
factor below 90 % of the speed, or a stall), it raises :class:`MachineTooSlow` instead: the
verdict of such a flight is on the machine, not on the mission.

This module needs no pytest; the test suite's own helpers (tests/gcs_e2e_util.py) use its port
reservation, TOML writer and speed accounts.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
import tomllib
from collections.abc import Mapping, Sequence
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from swarmgcs.config import ConfigError, load_mission, resolve_mission_path

__all__ = [
    "FlightError",
    "FlightResult",
    "MachineTooSlow",
    "PortReservation",
    "StubSpeed",
    "VehicleOutcome",
    "dump_toml",
    "fly_mission",
    "parse_stub_speed",
    "reserve_port_offset",
    "run_dir_speed",
]


# ------------------------------------------------------------------------------------ TOML
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"non-finite value {v!r} in a mission")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def dump_toml(data: Mapping[str, Any]) -> str:
    """TOML text of a mission dict: top-level scalars and arrays (an array of tables, e.g.
    ``vehicles``, inline), then one [table] per dict (nested dicts inline)."""
    head = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    out = ["\n".join(head)]
    for k, v in data.items():
        if isinstance(v, dict):
            out.append(f"[{k}]\n" + "\n".join(f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()))
    return "\n\n".join(out) + "\n"


# ----------------------------------------------------------------------------------- ports
PORT_BLOCK = 20  # port offsets are reserved in blocks of 20 (the 11-port onboard + GCS block of PX4's scheme)
PORT_OFFSET_RANGE = (4000, 10000)  # above the project's own tests' fixed offsets (< 4000); [sitl] port_offset <= 10000


def stub_ports(port_offset: int, n: int) -> list[int]:
    """The UDP ports sitl_stub binds for ``n`` vehicles at ``port_offset`` (docs/sitl_stub.md)."""
    k = port_offset
    return sorted({14540 + k + min(i, 9) for i in range(n)} | {14550 + k}
                  | {14580 + k + i for i in range(n)} | {18570 + k + i for i in range(n)})


def udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


def _lock_dir() -> Path:
    d = Path(tempfile.gettempdir()) / f"swarmgcs-ports-{os.getuid()}"
    d.mkdir(mode=0o700, exist_ok=True)
    return d


@dataclass
class PortReservation:
    """A port offset held by this process (a ``flock`` on one file per block) until ``release()``
    or the process ends."""

    offset: int
    n_vehicles: int
    _files: list[IO[bytes]] = field(default_factory=list, repr=False)

    def release(self) -> None:
        for fh in self._files:
            with suppress(OSError):
                fh.close()  # closing the file drops its flock
        self._files = []

    def __enter__(self) -> PortReservation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def reserve_port_offset(n_vehicles: int, *, lo: int = PORT_OFFSET_RANGE[0], hi: int = PORT_OFFSET_RANGE[1],
                        seed: int | None = None) -> PortReservation:
    """A MAVLink port offset whose simulator ports (:func:`stub_ports`) are free now and reserved
    against every other caller of this function on the machine (any process): each offset block
    of PORT_BLOCK ports has a lock file, taken with a non-blocking ``flock`` and held by the
    returned :class:`PortReservation`. Offsets are tried in a random order (``seed``)."""
    import random

    if n_vehicles < 1:
        raise ValueError(f"n_vehicles must be >= 1, got {n_vehicles}")
    blocks = math.ceil(max(n_vehicles, 11) / PORT_BLOCK)  # offsets k..k+max(n, 11)-1 are used
    candidates = list(range(lo - lo % PORT_BLOCK, hi - blocks * PORT_BLOCK + 1, PORT_BLOCK))
    random.Random(os.getpid() ^ time.monotonic_ns() if seed is None else seed).shuffle(candidates)
    d = _lock_dir()
    for k in candidates:
        res = PortReservation(k, n_vehicles)
        ok = True
        for b in range(blocks):
            fh = open(d / f"{k + b * PORT_BLOCK}.lock", "ab")  # noqa: SIM115 - held by the reservation
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                fh.close()
                ok = False
                break
            res._files.append(fh)
        if ok and all(udp_free(p) for p in stub_ports(k, n_vehicles)):
            return res
        res.release()
    raise RuntimeError(f"no free MAVLink port offset for {n_vehicles} vehicles in {lo}..{hi}")


# ----------------------------------------------------------------- the simulator's achieved speed
SLOW_RTF_FRACTION = 0.9  # achieved below 90 % of the declared speed: too slow to judge the flight
_STOPPED_RE = re.compile(r"stopped at t=(\S+) s \(rtf ([\d.]+), (\d+) slips\)")
_SPEED_RE = re.compile(r"\bspeed ([\d.]+)x\b")


@dataclass(frozen=True)
class StubSpeed:
    """One simulator run's account of its speed."""

    source: str  # where it was read (a sitl.log, a sitl-stub child)
    speed: float | None  # declared sim seconds per wall second (None: not known to the reader)
    rtf: float  # achieved real-time factor, averaged over the run
    slips: int  # stalls of > 0.25 s wall the stub gave up catching up
    sim_s: float  # sim time reached
    live: bool = False  # measured by a subscriber of its clock topic, not the stub's own account

    @property
    def too_slow(self) -> bool:
        """Stalled at least once, or below SLOW_RTF_FRACTION of its speed on average over a run of
        at least 2 s of wall time (a shorter run's average is start-up noise)."""
        if self.slips > 0:
            return True
        long_enough = self.rtf > 0 and self.sim_s / self.rtf >= 2.0
        return self.speed is not None and long_enough and self.rtf < SLOW_RTF_FRACTION * self.speed

    def describe(self) -> str:
        of = f"{self.speed:g}×" if self.speed is not None else "its speed"
        return (f"stub achieved {self.rtf:.2f}× of {of} ({self.slips} stalls > 0.25 s, "
                f"{self.sim_s:.0f} sim s; {self.source})")


def parse_stub_speed(text: str, source: str, speed: float | None = None) -> StubSpeed | None:
    """The stub's last "stopped at ..." line in ``text`` (None if it did not stop normally)."""
    m = _STOPPED_RE.findall(text)
    if not m:
        return None
    t_s, rtf, slips = m[-1]
    if speed is None:
        sp = _SPEED_RE.findall(text)
        speed = float(sp[-1]) if sp else None
    return StubSpeed(source, speed, float(rtf), int(slips), float(t_s))


def run_dir_speed(run_dir: Path, speed: float | None = None) -> StubSpeed | None:
    """The account in a run folder's sitl.log; the declared speed from ``speed`` or summary.json."""
    try:
        text = (run_dir / "sitl.log").read_text(errors="replace")
    except OSError:
        return None
    if speed is None:
        with suppress(OSError, ValueError, TypeError, KeyError):
            speed = float(json.loads((run_dir / "summary.json").read_text())["speed"])
    return parse_stub_speed(text, str(run_dir / "sitl.log"), speed)


# ---------------------------------------------------------------------------------- results
class FlightError(RuntimeError):
    """The flight gave no verdict (no summary.json, or it did not end in time); the message names
    the run folder and the tail of the ground station's output."""


class MachineTooSlow(RuntimeError):
    """The simulator did not hold the requested speed: the flight's verdict would be on the machine."""

    def __init__(self, reason: str, run_dir: Path | None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.run_dir = run_dir


@dataclass(frozen=True)
class VehicleOutcome:
    """How one vehicle's mission ended (summary.json ``vehicles``)."""

    name: str  # uav0, uav1, ...
    sysid: int
    final_phase: str  # DONE (landed and disarmed), LOST, FAILSAFE, FAILED, ... (swarmgcs.mission.Phase)
    error: str | None
    reattached: bool

    @property
    def ok(self) -> bool:
        return self.final_phase == "DONE" and self.error is None


def _opt_float(x: Any) -> float | None:
    return None if x is None else float(x)


@dataclass(frozen=True, repr=False)
class FlightResult:
    """The judged result of one flight (from its run folder's ``summary.json``).

    ``min_s`` and ``violations`` are over the capture phase (the verdict line's figures);
    ``min_s_flight`` and ``flight_violations`` over the whole flight, take-off to landing.
    """

    mission: str
    speed: float
    exit_code: int  # swarmgcs start's exit status (0 success, 1 not successful, 3 runtime failure)
    success: bool
    captured: bool
    judged_on: str  # "truth" (the simulator's ground truth) or "telemetry"
    settle_time_s: float | None
    min_s: float | None
    min_s_flight: float | None
    violations: int
    flight_violations: int
    min_separation_m: float | None
    vehicles: dict[str, VehicleOutcome]
    vehicles_lost: int
    vehicles_failed: int
    run_dir: Path
    port_offset: int
    rtf: float | None  # the simulator's achieved real-time factor (None: no account in sitl.log)
    stalls: int
    started_unix_s: float
    ended_unix_s: float
    summary: dict[str, Any] = field(compare=False)  # all of summary.json (events included)

    @property
    def settle(self) -> float | None:
        return self.settle_time_s

    @property
    def all_landed(self) -> bool:
        """Every vehicle's mission ended DONE (landed, disarmed) without an error."""
        return bool(self.vehicles) and all(v.ok for v in self.vehicles.values())

    def __repr__(self) -> str:
        def f(x: float | None, fmt: str = ".3f") -> str:
            return "-" if x is None else format(x, fmt)

        phases = ",".join(f"{k}:{v.final_phase}" for k, v in self.vehicles.items())
        return (f"FlightResult({self.mission} at {self.speed:g}x: {'CAPTURED' if self.captured else 'NOT captured'}, "
                f"settle {f(self.settle_time_s, '.1f')} s, min s {f(self.min_s)} (flight {f(self.min_s_flight)}), "
                f"violations {self.violations} (flight {self.flight_violations}), {phases}; "
                f"run folder {self.run_dir})")

    @classmethod
    def from_run(cls, run_dir: Path, *, exit_code: int, port_offset: int, speed: float,
                 started_unix_s: float, ended_unix_s: float) -> FlightResult:
        summary = json.loads((run_dir / "summary.json").read_text())
        if not isinstance(summary, dict):
            raise FlightError(f"{run_dir / 'summary.json'}: not a JSON object")
        flight = summary.get("flight") or {}
        acct = run_dir_speed(run_dir, speed)
        vehicles = {
            name: VehicleOutcome(name, int(v.get("sysid", 0)), str(v.get("final_phase")), v.get("error"),
                                 bool(v.get("reattached", False)))
            for name, v in (summary.get("vehicles") or {}).items()
        }
        return cls(
            mission=str(summary.get("mission")),
            speed=speed,
            exit_code=exit_code,
            success=bool(summary.get("success")),
            captured=bool(summary.get("captured")),
            judged_on=str(summary.get("judged_on")),
            settle_time_s=_opt_float(summary.get("settle_time_s")),
            min_s=_opt_float(summary.get("min_ellipsoidal_distance")),
            min_s_flight=_opt_float(flight.get("min_ellipsoidal_distance")),
            violations=int(summary.get("distancing_violations") or 0),
            flight_violations=int(flight.get("distancing_violations") or 0),
            min_separation_m=_opt_float(summary.get("min_separation_m")),
            vehicles=vehicles,
            vehicles_lost=int(summary.get("vehicles_lost") or 0),
            vehicles_failed=int(summary.get("vehicles_failed") or 0),
            run_dir=run_dir,
            port_offset=port_offset,
            rtf=None if acct is None else acct.rtf,
            stalls=0 if acct is None else acct.slips,
            started_unix_s=started_unix_s,
            ended_unix_s=ended_unix_s,
            summary=summary,
        )


# ---------------------------------------------------------------------------------- flying
def _absolute_files(raw: dict[str, Any], validated: Any, path: tuple[str, ...] = ()) -> None:
    """Make the mission's file values (relative to its folder, e.g. a key file) absolute, so the
    copy written elsewhere names the same files: where the validated model holds an absolute path
    for a relative string of the file."""
    for k, v in raw.items():
        got = validated.get(k) if isinstance(validated, dict) else None
        if isinstance(v, dict):
            _absolute_files(v, got, (*path, k))
        elif isinstance(v, str) and isinstance(got, str) and got != v and not Path(v).is_absolute() \
                and Path(got).is_absolute() and Path(got).is_file():
            raw[k] = got


def flight_mission(mission: str | Path, out: Path, *, speed: float, port_offset: int,
                   duration_s: float | None = None, tables: Mapping[str, Mapping[str, Any]] | None = None) -> Path:
    """Write ``out``: ``mission`` (a file or a bundled mission name) with ``[sitl]`` speed and port
    offset set, ``[control] duration_s`` if given and ``tables`` merged over its tables. Raises
    :class:`~swarmgcs.config.ConfigError` for a mission that does not load, or does not fly on the
    bundled simulator."""
    src = resolve_mission_path(mission)
    m = load_mission(src)  # a clear error, naming the key path, before anything starts
    raw = tomllib.loads(src.read_text())
    if raw.get("vehicles"):
        raise ConfigError(f"{src}: [[vehicles]] names real vehicles; a mission test flies the bundled "
                          "simulator ([sitl], no [[vehicles]])")
    _absolute_files(raw, m.model_dump(mode="json"))
    raw["sitl"] = {**raw.get("sitl", {}), "speed": float(speed), "port_offset": int(port_offset)}
    if duration_s is not None:
        raw["control"] = {**raw.get("control", {}), "duration_s": float(duration_s)}
    for name, table in (tables or {}).items():
        raw[name] = {**raw.get(name, {}), **table}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(dump_toml(raw))
    load_mission(out)  # the overrides are validated too (e.g. settle_hold_s < duration_s)
    return out


def _wall_budget_s(mission_path: Path, speed: float) -> float:
    """A generous bound on the flight's wall time: take-off gate, capture phase, egress and landing
    in sim seconds at ``speed``, plus start-up."""
    m = load_mission(mission_path)
    sim_s = m.control.ready_timeout_s + m.control.duration_s + 180.0
    return 60.0 + sim_s / speed


def _tail(path: Path, n: int = 20) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "(none)"


def _launch(mission_path: Path, runs_dir: Path, timeout_s: float, extra: Sequence[str]) -> int:
    """``swarmgcs start MISSION --no-live --no-view --runs-dir RUNS`` as a child in its own session,
    its output in RUNS/../console.log; bounded by ``timeout_s`` (then SIGTERM: the fleet lands;
    SIGKILL of the group after 60 s). Returns the exit status (negative: killed)."""
    runs_dir.mkdir(parents=True, exist_ok=True)
    argv = [sys.executable, "-m", "swarmgcs", "start", str(mission_path), "--no-live", "--no-view",
            "--runs-dir", str(runs_dir), *extra]
    with open(runs_dir.parent / "console.log", "wb") as log:
        proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        try:
            return proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=60.0)
            except subprocess.TimeoutExpired:
                with suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10.0)
            raise
        finally:
            if proc.poll() is None:  # interrupted (KeyboardInterrupt, cancellation): nothing outlives us
                with suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10.0)


def fly_mission(mission: str | Path, workdir: Path, *, speed: float = 1.0, duration_s: float | None = None,
                tables: Mapping[str, Mapping[str, Any]] | None = None, timeout_s: float | None = None,
                extra_args: Sequence[str] = ()) -> FlightResult:
    """Fly ``mission`` on the bundled simulator at ``speed`` (sim seconds per wall second) and
    judge it. ``workdir`` receives the flight's mission copy, ``console.log`` and ``runs/<run
    folder>``. ``duration_s``: the capture phase's length (``[control] duration_s``); ``tables``:
    mission tables merged over the file's (e.g. ``{"fleet": {"seed": 3}}``).

    Raises :class:`MachineTooSlow` when the simulator did not hold ``speed``, :class:`FlightError`
    when the flight gave no verdict, ConfigError for a mission that does not load."""
    if not (math.isfinite(speed) and 0.0 < speed <= 100.0):
        raise ValueError(f"speed must be in (0, 100], got {speed!r}")
    name = Path(str(mission)).stem
    n = int(load_mission(resolve_mission_path(mission)).fleet.count)
    with reserve_port_offset(n) as ports:
        path = flight_mission(mission, workdir / f"{name}.toml", speed=speed, port_offset=ports.offset,
                              duration_s=duration_s, tables=tables)
        budget = timeout_s if timeout_s is not None else _wall_budget_s(path, speed)
        runs = workdir / "runs"
        t0 = time.time()
        try:
            code = _launch(path, runs, budget, extra_args)
        except subprocess.TimeoutExpired:
            rd = _run_dir(runs)
            acct = run_dir_speed(rd, speed) if rd is not None else None
            if acct is not None and acct.too_slow:
                raise MachineTooSlow(f"machine too slow: {acct.describe()}", rd) from None
            raise FlightError(f"{name} at {speed:g}x did not end within {budget:.0f} s (run folder "
                              f"{rd or runs}); console:\n{_tail(workdir / 'console.log')}") from None
        t1 = time.time()
    rd = _run_dir(runs)
    if rd is None or not (rd / "summary.json").is_file():
        raise FlightError(f"{name} at {speed:g}x: no verdict (exit {code}, no summary.json in {rd or runs}); "
                          f"console:\n{_tail(workdir / 'console.log')}")
    acct = run_dir_speed(rd, speed)
    if acct is not None and acct.too_slow:
        raise MachineTooSlow(f"machine too slow: {acct.describe()}", rd)
    return FlightResult.from_run(rd, exit_code=code, port_offset=ports.offset, speed=speed,
                                 started_unix_s=t0, ended_unix_s=t1)


def _run_dir(runs: Path) -> Path | None:
    with suppress(OSError):
        dirs = sorted(d for d in runs.iterdir() if d.is_dir())
        if dirs:
            return dirs[-1]
    return None
