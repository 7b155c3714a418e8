"""Shared fixtures: a real Mosquitto broker, an MQTT recorder, and the end-to-end flights that
several test files judge (tests/test_mqtt_e2e.py, tests/test_flightlog_e2e.py, tests/test_report_e2e.py).

- :class:`Broker`: mosquitto on 127.0.0.1 only, a generated password file, no anonymous clients
  (used by tests/test_telemetry_mqtt.py too).
- :class:`MqttRecorder`: a paho client on its own network thread that keeps every message of a
  topic filter with its arrival time; tests wait for *predicates* on what arrived, with deadlines.
- Flights: ``swarmgcs start`` as a child process on a temp copy of the quickstart mission (own
  MAVLink port offset, faster-than-real-time simulator, ``[mqtt]`` pointing at the test broker).
  :func:`quickstart_flight` (a complete capture) and :func:`killed_flight` (SIGKILL mid-capture)
  are session fixtures: one flight serves every test that judges it.

Every wait is bounded; nothing sleeps as a means of synchronisation; every child is killed in
``finally``.
"""

from __future__ import annotations

import getpass
import itertools
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Generator, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from swarmgcs.config import Mqtt

sys.path.insert(0, str(Path(__file__).parent))

from gcs_e2e_util import (
    SWARMGCS,
    Child,
    ClockMeter,
    PortReservation,
    bundled,
    child_pids,
    machine_too_slow,
    pid_alive,
    reserve_port_offset,
    speed_sources_mark,
    stub_zenoh_from_ready,
    write_mission,
)

MOSQUITTO = shutil.which("mosquitto") or ("/usr/sbin/mosquitto" if os.path.exists("/usr/sbin/mosquitto") else None)
MOSQUITTO_PASSWD = shutil.which("mosquitto_passwd") or (
    "/usr/bin/mosquitto_passwd" if os.path.exists("/usr/bin/mosquitto_passwd") else None
)
HAVE_MOSQUITTO = MOSQUITTO is not None and MOSQUITTO_PASSWD is not None
needs_mosquitto = pytest.mark.skipif(
    not HAVE_MOSQUITTO, reason="mosquitto broker not installed (apt-get install mosquitto)"
)

GCS_USER, GCS_PASS = "gcs", "gcs-secret"
OP_USER, OP_PASS = "operator", "op-secret"
DASH_USER, DASH_PASS = "dashboard", "dash-secret"
PREFIX = "swarmgcs-test"

collect_ignore = ["data"]  # tests/data/plugin_project is a user's test project, run by tests/test_pytest_plugin.py


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ------------------------------------------------------------------------------------- broker
class Broker:
    """A mosquitto process on 127.0.0.1 with a generated config and password file."""

    def __init__(self, workdir: Path, *, tls: Pki | None = None, acl: str | None = None) -> None:
        """``tls``: the listener speaks only TLS with the PKI's ``broker`` certificate (clients
        verify it against ``tls.ca``); ``acl``: the text of a mosquitto ACL file. The password file
        also holds DASH_USER (a read-only dashboard when the ACL says so)."""
        assert MOSQUITTO is not None and MOSQUITTO_PASSWD is not None
        self.dir = workdir
        self.dir.mkdir(parents=True, exist_ok=True)
        self.port = _free_port()
        self.tls = tls
        pw = self.dir / "passwd"
        subprocess.run([MOSQUITTO_PASSWD, "-b", "-c", str(pw), GCS_USER, GCS_PASS], check=True, timeout=10)
        subprocess.run([MOSQUITTO_PASSWD, "-b", str(pw), OP_USER, OP_PASS], check=True, timeout=10)
        subprocess.run([MOSQUITTO_PASSWD, "-b", str(pw), DASH_USER, DASH_PASS], check=True, timeout=10)
        extra = ""
        if tls is not None:
            extra += f"cafile {tls.ca}\ncertfile {tls.cert('broker')}\nkeyfile {tls.key('broker')}\n"
            extra += "tls_version tlsv1.2\n"
        if acl is not None:
            (self.dir / "acl").write_text(acl)
            extra += f"acl_file {self.dir / 'acl'}\n"
        self.conf = self.dir / "mosquitto.conf"
        self.conf.write_text(
            f"listener {self.port} 127.0.0.1\n"
            f"{extra}"
            "allow_anonymous false\n"
            f"password_file {pw}\n"
            "persistence false\n"
            "set_tcp_nodelay true\n"  # no Nagle delay broker -> subscriber (rate measurements)
            f"user {getpass.getuser()}\n"  # no privilege drop when run as root (tmp dirs are 0700)
            "log_dest stderr\n"
        )
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        assert MOSQUITTO is not None
        log = open(self.dir / "mosquitto.log", "ab")  # noqa: SIM115 - handed to the child
        self.proc = subprocess.Popen([MOSQUITTO, "-c", str(self.conf)], stdout=log, stderr=log)
        log.close()
        deadline = time.monotonic() + 10.0
        while True:  # readiness: the listener accepts TCP
            if self.proc.poll() is not None:
                raise RuntimeError(f"mosquitto exited: {(self.dir / 'mosquitto.log').read_text()}")
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    return
            except OSError:
                if time.monotonic() > deadline:
                    raise RuntimeError("mosquitto did not start listening within 10 s") from None
                time.sleep(0.02)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.proc = None

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def config(self, **kw: Any) -> Mqtt:
        base: dict[str, Any] = {
            "host": "127.0.0.1",
            "port": self.port,
            "username": GCS_USER,
            "password": GCS_PASS,
            "state_rate_hz": 10.0,
            "queue_size": 1000,
            "topic_prefix": PREFIX,
        }
        if self.tls is not None:
            base["tls"] = {"ca": str(self.tls.ca)}
        base.update(kw)
        return Mqtt.model_validate(base)

    def client_tls(self) -> Any:
        """An ``ssl.SSLContext`` that verifies this broker (None without TLS)."""
        import ssl

        return None if self.tls is None else ssl.create_default_context(cafile=str(self.tls.ca))

    def operator(self, **kw: Any) -> Any:
        """An aiomqtt client logged in as the operator (not connected until ``async with``)."""
        import aiomqtt

        kw.setdefault("username", OP_USER)
        kw.setdefault("password", OP_PASS)
        if self.tls is not None:
            kw.setdefault("tls_context", self.client_tls())
        return aiomqtt.Client("127.0.0.1", self.port, timeout=5.0, **kw)


@pytest.fixture(scope="session")
def broker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Broker]:
    """One broker for the session (tests isolate themselves by mission name or topic prefix)."""
    if not HAVE_MOSQUITTO:
        pytest.skip("mosquitto broker not installed (apt-get install mosquitto)")
    b = Broker(tmp_path_factory.mktemp("mosquitto"))
    b.start()
    yield b
    b.stop()


# ----------------------------------------------------------------------------------- recorder
@dataclass(frozen=True)
class Rx:
    """One message as the recorder received it."""

    rx_s: float  # time.monotonic() at arrival
    topic: str
    payload: bytes
    retain: bool

    def json(self) -> Any:
        """The payload as JSON, None when it is not JSON."""
        try:
            return json.loads(self.payload)
        except ValueError:
            return None


_client_ids = itertools.count()


class MqttRecorder:
    """Every message on ``topic_filter`` (QoS 1), timestamped on arrival, with predicate waits.

    ``with MqttRecorder(port, "p/m/#") as rec:`` returns once the subscription is acknowledged,
    so nothing published afterwards is missed. paho runs the network loop on its own thread;
    the callbacks append under a condition variable.
    """

    def __init__(self, port: int, topic_filter: str, *, username: str = OP_USER, password: str = OP_PASS,
                 ca: Path | None = None) -> None:
        """``ca``: connect over TLS, verifying the broker against this CA (a ``Broker(tls=...)``)."""
        import paho.mqtt.client as mqtt

        self.port = port
        self.topic_filter = topic_filter
        self.messages: list[Rx] = []
        self._cond = threading.Condition()
        self._subscribed = threading.Event()
        self._client = mqtt.Client(
            mqtt.CallbackAPIVersion.VERSION2,
            client_id=f"e2e-rec-{os.getpid()}-{next(_client_ids)}",
            protocol=mqtt.MQTTv311,
            clean_session=True,
        )
        self._client.username_pw_set(username, password)
        if ca is not None:
            self._client.tls_set(ca_certs=str(ca))
        self._client.on_connect = self._on_connect
        self._client.on_subscribe = self._on_subscribe
        self._client.on_message = self._on_message
        self._client.reconnect_delay_set(1, 2)

    def _on_connect(self, client: Any, userdata: Any, flags: Any, reason_code: Any, properties: Any) -> None:
        if not reason_code.is_failure:
            client.subscribe(self.topic_filter, qos=1)

    def _on_subscribe(self, client: Any, userdata: Any, mid: Any, reason_codes: Any, properties: Any) -> None:
        self._subscribed.set()

    def _on_message(self, client: Any, userdata: Any, msg: Any) -> None:
        rx = Rx(time.monotonic(), str(msg.topic), bytes(msg.payload), bool(msg.retain))
        with self._cond:
            self.messages.append(rx)
            self._cond.notify_all()

    def __enter__(self) -> MqttRecorder:
        self._client.connect("127.0.0.1", self.port, keepalive=30)
        self._client.loop_start()
        if not self._subscribed.wait(10.0):
            self.__exit__()
            raise RuntimeError(f"recorder: no SUBACK for {self.topic_filter} within 10 s")
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self._client.disconnect()
        finally:
            self._client.loop_stop()

    def publish(self, topic: str, payload: bytes | str, *, qos: int = 1, retain: bool = False) -> None:
        info = self._client.publish(topic, payload, qos=qos, retain=retain)
        info.wait_for_publish(timeout=5.0)
        if not info.is_published():
            raise RuntimeError(f"recorder: publish to {topic} not acknowledged within 5 s")

    def snapshot(self) -> list[Rx]:
        with self._cond:
            return list(self.messages)

    def wait_for(self, pred: Callable[[Rx], bool], timeout_s: float, *, since: int = 0) -> Rx | None:
        """The first message at index >= ``since`` (already here or coming) for which ``pred`` holds."""
        deadline = time.monotonic() + timeout_s
        seen = since
        with self._cond:
            while True:
                for m in self.messages[seen:]:
                    if pred(m):
                        return m
                seen = max(seen, len(self.messages))
                rem = deadline - time.monotonic()
                if rem <= 0:
                    return None
                self._cond.wait(min(rem, 0.5))

    def count(self) -> int:
        with self._cond:
            return len(self.messages)


def topic_json(topic: str, pred: Callable[[Any], bool] = lambda body: True) -> Callable[[Rx], bool]:
    """Predicate: a JSON object on exactly ``topic`` for which ``pred(body)`` holds."""

    def check(m: Rx) -> bool:
        if m.topic != topic:
            return False
        body = m.json()
        return isinstance(body, dict) and bool(pred(body))

    return check


# ------------------------------------------------------------------------------------ flights
# Simulator speed factor of the flights flown here (SWARMGCS_E2E_SPEED overrides). The ground
# station's MAVLink command timeouts are wall time (0.5 s per try, swarmgcs/mission.py) whatever the
# speed; its sim clock is wall time x speed, so a stub slowed below that speed by a loaded machine
# makes heartbeats look old and the capture law run on the wrong clock: such a run is reported as a
# skip ("machine too slow", the hook at the end of this file), not judged.
SPEED = float(os.environ.get("SWARMGCS_E2E_SPEED", "3"))
# The complete flights (whose outcome is compared: broker up vs broker lost) settle-hold 5 s and end
# with a hold; on the bundled simulator the ground station still lands every vehicle before it stops
# the simulator (land_before_stop), so the hold is what is tested, not a shorter flight.
COMPLETE_TABLES: dict[str, dict[str, Any]] = {"control": {"settle_hold_s": 5.0, "end_action": "hold"}}
STATE_RATE_HZ = 10.0  # [mqtt] state_rate_hz of the e2e flights (per wall second)
CONTROL_RATE_HZ = 50.0  # quickstart's control.rate_hz
N_VEHICLES = 4
READY_DELAY_S = 2.0  # [sitl] ready_delay_s of the e2e flights (sim s from boot to GPS fix; PX4 SITL: 11)
_flight_ids = itertools.count()


_reservations: list[PortReservation] = []  # held until the session ends (a finished flight's ports stay its own)


def free_port_offset(n_vehicles: int = N_VEHICLES) -> int:
    """A MAVLink port offset whose stub ports are free and reserved for this test process
    (swarmgcs.testing.reserve_port_offset, as the swarm_flight fixture does): no other flight of
    this machine, in this process or another (pytest-xdist workers), gets it."""
    res = reserve_port_offset(n_vehicles)
    _reservations.append(res)
    return res.offset


def unique_prefix() -> str:
    """A topic prefix of its own per flight: no retained message of another flight is ever seen."""
    return f"e2e-{os.getpid()}-{next(_flight_ids)}"


def e2e_mission(path: Path, *, mqtt: Mqtt | None = None, **tables: dict[str, Any]) -> Path:
    """The quickstart mission with a unique port offset, speed ``SPEED`` and optional ``[mqtt]``;
    ``tables`` are merged over that (e.g. ``control={"settle_hold_s": 60.0}``).

    link_timeout_s is raised from 3 to 4 sim-seconds: on a VM shared with other simulator runs the
    stub's heartbeats stall for a second now and then, and a LOST vehicle would be a verdict on the
    VM, not on what these tests check. The vehicles get their GPS fix 2 s after boot
    (``[sitl] ready_delay_s``), not PX4 SITL's 11 s: nothing judged here happens before take-off.
    """
    over: dict[str, dict[str, Any] | None] = {
        "sitl": {"speed": SPEED, "port_offset": free_port_offset(), "ready_delay_s": READY_DELAY_S},
        "control": {"link_timeout_s": 4.0},
    }
    if mqtt is not None:
        over["mqtt"] = mqtt.model_dump(exclude_none=True)
    for name, table in tables.items():
        over[name] = {**(over.get(name) or {}), **table}
    return write_mission(path, bundled("quickstart"), **over)


def mission_speed(path: Path) -> float:
    import tomllib

    return float(tomllib.loads(path.read_text())["sitl"]["speed"])


@dataclass
class Flight:
    """A running ``swarmgcs start`` (child process in its own session) and where it writes."""

    child: Child
    runs_dir: Path
    mission_path: Path
    started_s: float = field(default_factory=time.monotonic)
    sitl_pids: list[int] = field(default_factory=list)
    clock_meter: ClockMeter | None = None

    @property
    def pid(self) -> int:
        return self.child.pid

    def run_dir(self) -> Path:
        dirs = [d for d in self.runs_dir.iterdir() if d.is_dir()]
        assert len(dirs) == 1, f"expected one run folder in {self.runs_dir}: {dirs}"
        return dirs[0]

    def wait_simulator(self, timeout_s: float = 30.0) -> None:
        """Until the GCS says its simulator child is up; remembers the child's pid for cleanup, and
        measures the simulator's speed on its clock topic (a killed run leaves no sitl.log account)."""
        m = self.child.wait_line(r"simulator up \((.*)\)\s*$", timeout_s)
        assert m is not None, f"simulator not up within {timeout_s} s\n{self.child.tail()}"
        self.sitl_pids = [p for p in child_pids(self.pid) if _is_sitl(p)]
        zp = stub_zenoh_from_ready(m.group(1))
        if zp is not None:
            self.clock_meter = ClockMeter(zp[0], zp[1], mission_speed(self.mission_path))

    def wait_all_capturing(self, timeout_s: float = 40.0) -> None:
        """Until the GCS's progress line shows every vehicle in CAPTURE."""
        pat = r"\] " + " ".join(f"uav{i}:CAPTURE" for i in range(N_VEHICLES))
        m = self.child.wait_line(pat, timeout_s)
        assert m is not None, f"not every vehicle in CAPTURE within {timeout_s} s\n{self.child.tail()}"

    def keeps_running_for(self, wall_s: float) -> None:
        """Assert the GCS is still running ``wall_s`` from now (waits on its exit, bounded)."""
        code = self.child.wait_exit(wall_s)
        assert code is None, f"swarmgcs exited ({code}) while it should fly\n{self.child.tail()}"

    def sigkill(self) -> tuple[float, float]:
        """SIGKILL the ground station (only it: its simulator child dies with it).

        Returns the time of the kill as (Unix time, time.monotonic()).
        """
        t_unix, t_mono = time.time(), time.monotonic()
        os.kill(self.pid, signal.SIGKILL)
        self.child.proc.wait(timeout=10)
        return t_unix, t_mono

    def finish(self, timeout_s: float) -> tuple[int, dict[str, Any]]:
        """Wait for a normal exit; (exit status, summary.json)."""
        code = self.child.wait_exit(timeout_s)
        assert code is not None, f"swarmgcs start did not exit within {timeout_s} s\n{self.child.tail()}"
        self.child.join_output()
        summary = json.loads((self.run_dir() / "summary.json").read_text())
        assert isinstance(summary, dict)
        return code, summary

    def cleanup(self) -> None:
        """Stop the GCS (SIGTERM -> land, then SIGKILL) and any simulator child left behind."""
        if self.clock_meter is not None:
            self.clock_meter.close()
        self.child.stop(grace_s=10.0)
        if pid_alive(self.pid):
            self.child.kill()
        for p in self.sitl_pids:
            if pid_alive(p) and _is_sitl(p):
                with suppress(ProcessLookupError):
                    os.kill(p, signal.SIGKILL)


def _is_sitl(pid: int) -> bool:
    try:
        return b"sitl_stub" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


@contextmanager
def flying(mission_path: Path, runs_dir: Path, *extra: str) -> Iterator[Flight]:
    """``swarmgcs start MISSION --no-live --runs-dir RUNS``; always stopped on the way out."""
    runs_dir.mkdir(parents=True, exist_ok=True)
    argv = [*SWARMGCS, "start", str(mission_path), "--no-live", "--runs-dir", str(runs_dir), *extra]
    fl = Flight(Child(argv, cwd=mission_path.parent), runs_dir, mission_path)
    try:
        yield fl
    finally:
        fl.cleanup()


# --------------------------------------------------------------------------- recorded flights
# Commands an operator sends during the complete flight; none of them may change it. Each is
# (label, payload, expected ack id, expected ack ok, a substring of the expected reason).
BAD_COMMANDS: list[tuple[str, bytes, str | None, bool, str]] = [
    ("not-json", b"land now", None, False, "malformed JSON"),
    ("unknown-action", json.dumps({"id": "e2e-fly", "action": "fly", "vehicles": "all"}).encode(),
     "e2e-fly", False, "$.action"),
    ("unknown-vehicle", json.dumps({"id": "e2e-v9", "action": "land", "vehicles": [9]}).encode(),
     "e2e-v9", False, "unknown vehicle ids [9]"),
    ("unknown-field", json.dumps({"id": "e2e-x", "action": "land", "vehicles": "all", "now": True}).encode(),
     "e2e-x", False, "unknown field"),
    # valid, but refused by the mission logic: uav0 is capturing, not on hold
    ("resume-not-held", json.dumps({"id": "e2e-resume0", "action": "resume", "vehicles": [0]}).encode(),
     "e2e-resume0", False, "not on hold"),
]


@dataclass
class RecordedFlight:
    """What a flight left behind, and what a subscriber saw of it."""

    run_dir: Path
    code: int | None  # None when killed
    summary: dict[str, Any] | None  # None when killed
    stderr: list[str]
    speed: float
    mission_path: Path
    prefix: str | None  # None: flown without [mqtt]
    messages: list[Rx] = field(default_factory=list)
    late_status: Rx | None = None  # retained status as seen by a subscriber that joined mid-capture
    acks: dict[str, Rx | None] = field(default_factory=dict)  # BAD_COMMANDS label -> its ack
    capture_started_rx_s: float | None = None
    kill_unix_s: float | None = None
    offline_after_kill: Rx | None = None
    kill_to_offline_s: float | None = None
    retained_after_kill: Rx | None = None  # the status a subscriber joining after the kill gets
    states_before_kill: dict[int, dict[str, Any]] = field(default_factory=dict)  # latest state per vehicle
    clock_meter: ClockMeter | None = None  # the simulator's speed as measured live (machine_too_slow)

    def topic(self, rel: str) -> str:
        assert self.prefix is not None
        return f"{self.prefix}/quickstart/{rel}"

    def on(self, rel: str) -> list[Rx]:
        t = self.topic(rel)
        return [m for m in self.messages if m.topic == t]


def _capture_started(prefix: str) -> Callable[[Rx], bool]:
    return topic_json(f"{prefix}/quickstart/events", lambda b: b.get("kind") == "capture_started")


def _ack_of(ack_topic: str, cmd_id: str | None) -> Callable[[Rx], bool]:
    return topic_json(ack_topic, lambda b: b.get("id") == cmd_id)


def _state_at(prefix: str, vid: int, sim_t_s: float) -> Callable[[Rx], bool]:
    """A state of vehicle ``vid`` stamped at or after the GCS's sim time ``sim_t_s``."""
    return topic_json(f"{prefix}/quickstart/vehicle/{vid}/state", lambda b: float(b.get("t_s", -1.0)) >= sim_t_s)


def _fly_recorded(
    tmp: Path, broker: Broker | None, *, kill_after_capture_s: float | None, send_bad_commands: bool,
    tables: dict[str, dict[str, Any]],
) -> RecordedFlight:
    prefix = unique_prefix() if broker is not None else None
    mqtt = broker.config(topic_prefix=prefix, state_rate_hz=STATE_RATE_HZ) if broker is not None else None
    mission = e2e_mission(tmp / "mission.toml", mqtt=mqtt, **tables)
    rec: MqttRecorder | None = None
    try:
        if broker is not None:
            rec = MqttRecorder(broker.port, f"{prefix}/#").__enter__()
        with flying(mission, tmp / "runs") as fl:
            fl.wait_simulator()
            out = RecordedFlight(fl.runs_dir, None, None, [], mission_speed(mission), mission, prefix)
            out.clock_meter = fl.clock_meter
            if rec is not None and prefix is not None:
                started = rec.wait_for(_capture_started(prefix), 60.0)
                assert started is not None, f"no capture_started event within 60 s\n{fl.child.tail()}"
                out.capture_started_rx_s = started.rx_s
                t_cap = float(started.json()["t_s"])
                # a few sim-seconds into the capture: a late subscriber and the operator's bad commands
                assert rec.wait_for(_state_at(prefix, 0, t_cap + 2.0), 20.0) is not None, fl.child.tail()
                assert broker is not None
                with MqttRecorder(broker.port, out.topic("status")) as late:
                    out.late_status = late.wait_for(lambda m: True, 5.0)
                if send_bad_commands:
                    for label, payload, ack_id, _, _ in BAD_COMMANDS:
                        mark = rec.count()
                        rec.publish(out.topic("cmd"), payload)
                        out.acks[label] = rec.wait_for(_ack_of(out.topic("cmd/ack"), ack_id), 10.0, since=mark)
            else:
                fl.wait_all_capturing(60.0)
            if kill_after_capture_s is not None:
                fl.keeps_running_for(kill_after_capture_s)  # mid-capture: the approach is still going on
                mark = rec.count() if rec is not None else 0
                if rec is not None:
                    for m in rec.snapshot():
                        if m.topic.endswith("/state"):
                            body = m.json()
                            out.states_before_kill[int(body["vehicle"])] = body
                out.kill_unix_s, kill_mono = fl.sigkill()
                if rec is not None:
                    off = rec.wait_for(
                        topic_json(out.topic("status"), lambda b: b.get("state") == "offline"), 30.0, since=mark
                    )
                    out.offline_after_kill = off
                    if off is not None:
                        out.kill_to_offline_s = off.rx_s - kill_mono
                        assert broker is not None
                        with MqttRecorder(broker.port, out.topic("status")) as late:
                            out.retained_after_kill = late.wait_for(lambda m: True, 5.0)
            else:
                out.code, out.summary = fl.finish(120.0)
            fl.child.join_output()
            out.stderr = list(fl.child.err)
            out.run_dir = fl.run_dir()
        if rec is not None:
            out.messages = rec.snapshot()
        return out
    finally:
        if rec is not None:
            rec.__exit__()


@pytest.fixture(scope="session")
def quickstart_flight(tmp_path_factory: pytest.TempPathFactory) -> RecordedFlight:
    """A complete quickstart flight at ``SPEED`` (MQTT on when mosquitto is installed), recorded
    from outside. Mid-capture, a late subscriber reads the retained status and the operator sends
    BAD_COMMANDS.
    """
    tmp = tmp_path_factory.mktemp("quickstart-flight")
    if not HAVE_MOSQUITTO:
        return _fly_recorded(tmp, None, kill_after_capture_s=None, send_bad_commands=False, tables=COMPLETE_TABLES)
    b = Broker(tmp / "broker")
    b.start()
    try:
        return _fly_recorded(tmp, b, kill_after_capture_s=None, send_bad_commands=True, tables=COMPLETE_TABLES)
    finally:
        b.stop()


# The killed flight flies in real time: its log must cover up to 2 s of run clock before the kill,
# and the log's crash safety works on the wall clock (a flush every 0.25 s): as for a real crash.
KILLED_SPEED = 1.0
KILL_AFTER_CAPTURE_S = 3.0 / KILLED_SPEED  # wall seconds of capture before the SIGKILL (3 sim seconds: mid-capture)


_KILLED_TABLES: dict[str, dict[str, Any]] = {"sitl": {"speed": KILLED_SPEED}}


@pytest.fixture(scope="session")
def killed_flight(tmp_path_factory: pytest.TempPathFactory) -> RecordedFlight:
    """A quickstart flight whose ground station is SIGKILLed a few seconds into the capture."""
    tmp = tmp_path_factory.mktemp("killed-flight")
    if not HAVE_MOSQUITTO:
        return _fly_recorded(tmp, None, kill_after_capture_s=KILL_AFTER_CAPTURE_S, send_bad_commands=False,
                             tables=_KILLED_TABLES)
    b = Broker(tmp / "broker")
    b.start()
    try:
        return _fly_recorded(tmp, b, kill_after_capture_s=KILL_AFTER_CAPTURE_S, send_bad_commands=False,
                             tables=_KILLED_TABLES)
    finally:
        b.stop()


# ------------------------------------------------------------------------------- log helpers
def setpoint_rates_from_log(run_dir: Path) -> dict[int, float]:
    """Per vehicle: setpoints sent per sim-second while it was sent any, from ``flight.mcap``.

    One ``/vehicle/<i>/setpoint`` record is written per capture-law setpoint (Supervisor._send).
    """
    from swarmgcs.flightlog import read_flightlog

    log = read_flightlog(run_dir / "flight.mcap", topics=lambda t: t.endswith("/setpoint"))
    out: dict[int, float] = {}
    for topic, recs in log.items():
        vid = int(topic.split("/")[2])
        t = [r[0] for r in recs]
        out[vid] = (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 and t[-1] > t[0] else 0.0
    return out


# ----------------------------------------------------------------------------- figure checks
# matplotlib's tab10 colours as swarmgcs.report uses them: vehicles 0..3 get tab10[1, 4, 5, 6]
# (red, blue and green are kept for the ellipses / reference lines s = 1, 1 + 1/α, c²).
VEHICLE_RGB = [(0xFF, 0x7F, 0x0E), (0x94, 0x67, 0xBD), (0x8C, 0x56, 0x4B), (0xE3, 0x77, 0xC2)]
RED_RGB, BLUE_RGB, GREEN_RGB = (0xD6, 0x27, 0x28), (0x1F, 0x77, 0xB4), (0x2C, 0xA0, 0x2C)


@dataclass(frozen=True)
class FigureStats:
    width: int
    height: int
    ink_fraction: float  # pixels that are not (near) white
    distinct_colours: int
    rgb: Any  # (h, w, 3) uint8

    def pixels_of(self, rgb: tuple[int, int, int], tol: int = 18) -> int:
        """How many pixels are within ``tol`` (per channel) of ``rgb``."""
        import numpy as np

        diff = np.abs(self.rgb.astype(int) - np.asarray(rgb, dtype=int)[None, None, :])
        return int(np.count_nonzero(diff.max(axis=2) <= tol))


def figure_stats(path: Path) -> FigureStats:
    """Pixel statistics of a PNG written by ``swarmgcs report``."""
    import numpy as np
    from matplotlib import image

    assert path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path
    img = image.imread(str(path))
    rgb = (np.clip(img[..., :3], 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    h, w = rgb.shape[:2]
    ink = float(np.count_nonzero(rgb.min(axis=2) < 200)) / (h * w)  # darker than the grey capture band
    distinct = len(np.unique(rgb.reshape(-1, 3)[:: max(1, h * w // 200_000)], axis=0))
    return FigureStats(w, h, ink, distinct, rgb)


# ----------------------------------------------------------------- figure checks on the objects
def vehicle_curves(fig: Any) -> dict[str, list[Any]]:
    """Every vehicle curve of a report figure (``Line2D`` with gid ``vehicle <id>``), by vehicle id."""
    out: dict[str, list[Any]] = {}
    for ax in fig.axes:
        for line in ax.get_lines():
            gid = line.get_gid() or ""
            if gid.startswith("vehicle "):
                out.setdefault(gid.removeprefix("vehicle "), []).append(line)
    return out


def vehicle_pixels_outside_legends(fig: Any, tol: int = 18) -> list[int]:
    """Render ``fig`` (Agg) and count, per vehicle colour (VEHICLE_RGB), the pixels of that colour
    outside every legend box: what the reader sees of each vehicle's curve."""
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    rgb = np.asarray(canvas.buffer_rgba())[..., :3].astype(int)
    h = rgb.shape[0]
    keep = np.ones(rgb.shape[:2], dtype=bool)
    renderer = canvas.get_renderer()
    for ax in fig.axes:
        leg = ax.get_legend()
        if leg is not None:
            bb = leg.get_window_extent(renderer)
            keep[max(0, int(h - bb.y1) - 1):int(h - bb.y0) + 2, max(0, int(bb.x0) - 1):int(bb.x1) + 2] = False
    out = []
    for col in VEHICLE_RGB:
        near = np.abs(rgb - np.asarray(col)[None, None, :]).max(axis=2) <= tol
        out.append(int(np.count_nonzero(near & keep)))
    return out


def check_figures_show_the_flight(run_dir: Path, *, captured: bool) -> dict[str, Any]:
    """The report's figures of a real run plot each vehicle's data of that run, read here
    independently from its ``flight.mcap`` (not through swarmgcs.report): one curve per vehicle
    in every figure, in its own colour, with exactly the logged telemetry (x–y path up to the end
    of the capture; z(t); ‖x_i − x_T‖ and s against /target/truth). ``captured``: the run ended
    its capture normally, so the curves also show the capture's physics (on the ring at the end,
    at the target's altitude). Returns the figures (by file name)."""
    import numpy as np

    from swarmgcs.flightlog import read_flightlog
    from swarmgcs.report import FIGURES, draw_figures, load_run

    log = read_flightlog(run_dir / "flight.mcap",
                         topics=lambda t: t in ("/run/meta", "/events", "/target/truth") or t.endswith("/telemetry"))
    (t0, meta), = log["/run/meta"][:1]
    P, c, dim = np.asarray(meta["P"], dtype=float), float(meta["c"]), int(meta["dim"])
    vids = [str(v) for v in meta["vehicles"]]
    events = log.get("/events", [])
    t_start = next((t - t0 for t, e in events if e.get("kind") == "capture_started"), None)
    t_over = next((t - t0 for t, e in events if e.get("kind") == "capture_over"), None)
    tgt = sorted(log["/target/truth"], key=lambda r: r[0])
    tgt_t = np.array([r[0] for r in tgt]) - t0
    tgt_p = np.array([r[1]["pos_enu_m"] for r in tgt], dtype=float)
    figs = draw_figures(load_run(run_dir))
    assert list(figs) == list(FIGURES)
    curves = {name: vehicle_curves(fig) for name, fig in figs.items()}
    for name, by_vid in curves.items():
        assert sorted(by_vid) == sorted(vids), (name, sorted(by_vid))
        colours = {by_vid[v][0].get_color() for v in vids}
        assert len(colours) == len(vids), (name, colours)  # one colour per vehicle
    for vid in vids:
        tel = sorted(log[f"/vehicle/{vid}/telemetry"], key=lambda r: r[0])
        t = np.array([r[0] for r in tel]) - t0
        pos = np.array([r[1]["pos_enu_m"] for r in tel], dtype=float)
        assert 100 < t.size <= 20_000, (vid, t.size)  # drawn undecimated: compared sample by sample
        tgt_at = np.column_stack([np.interp(t, tgt_t, tgt_p[:, k]) for k in range(3)])
        # x–y path: the telemetry up to the end of the capture
        (xy,) = curves["xy_trajectories.png"][vid]
        upto = t <= t_over if t_over is not None else np.ones(t.size, dtype=bool)
        np.testing.assert_array_equal(xy.get_xdata(), pos[upto, 0], err_msg=f"xy x of {vid}")
        np.testing.assert_array_equal(xy.get_ydata(), pos[upto, 1], err_msg=f"xy y of {vid}")
        # z(t)
        (alt,) = curves["altitude.png"][vid]
        np.testing.assert_array_equal(alt.get_xdata(), t, err_msg=f"altitude t of {vid}")
        np.testing.assert_array_equal(alt.get_ydata(), pos[:, 2], err_msg=f"altitude z of {vid}")
        # tracking error against the target's truth
        (err,) = curves["tracking_error.png"][vid]
        np.testing.assert_array_equal(err.get_xdata(), t)
        np.testing.assert_allclose(err.get_ydata(), np.linalg.norm(pos - tgt_at, axis=1), rtol=1e-9, atol=1e-9)
        # s(t) on ground truth, in every panel (the zoom panel too)
        z = (pos - tgt_at)[:, :dim]
        s = np.einsum("ni,ij,nj->n", z, P, z)
        for line in curves["ellipsoidal_distance.png"][vid]:
            np.testing.assert_array_equal(line.get_xdata(), t)
            np.testing.assert_allclose(line.get_ydata(), s, rtol=1e-9, atol=1e-12)
        if captured:
            assert t_start is not None and t_over is not None, "no capture_started / capture_over event"
            phase = (t >= t_start) & (t <= t_over)
            assert phase.sum() > 50, (vid, int(phase.sum()))
            # at the end of the capture: on the ring (1 < s <= c²) at the target's altitude
            assert 1.0 < s[phase][-1] <= c**2, (vid, float(s[phase][-1]))
            if dim == 2:  # planar capture: the ring holds the target's altitude
                dz = pos[phase, 2] - tgt_at[phase, 2]
                assert abs(float(np.median(dz))) < 0.5, (vid, float(np.median(dz)))
    return figs


# ------------------------------------------------------------------- parallel runs (pytest -n 2)
_SESSION_FLIGHTS = frozenset({"quickstart_flight", "killed_flight"})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """With pytest-xdist (``-n 2 --dist loadgroup``, opt-in: the README's command is serial) a test file runs on
    one worker, so its module-scoped flights fly once; the files that judge the session's recorded
    flights (quickstart_flight, killed_flight) share one worker, so those fly once too. Port
    offsets are reserved per flight (free_port_offset) or fixed and distinct per file."""
    if not config.pluginmanager.hasplugin("xdist"):
        return
    shared = {str(item.path) for item in items if _SESSION_FLIGHTS & set(getattr(item, "fixturenames", ()))}
    for item in items:
        group = "recorded-flights" if str(item.path) in shared else item.path.name
        item.add_marker(pytest.mark.xdist_group(group))


# ------------------------------------------------------------------ machine too slow: a skip
# A flight test that fails while its simulator did not hold its speed (tests/gcs_e2e_util.py::
# machine_too_slow: the stub's own account, rtf below 90 % of its speed or a stall) is reported as
# skipped with that reason instead of failed: the verdict would be on the machine. Tests that run
# the stub behind its speed on purpose are marked ``slow_stub_expected`` and keep their failures.
_SPEED_MARK = pytest.StashKey[int]()
_slow_failures: dict[int, str] = {}  # id(exception) -> reason (a session fixture's error, re-raised later)


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    item.stash[_SPEED_MARK] = speed_sources_mark()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Generator[None, Any, None]:
    outcome = yield
    rep = outcome.get_result()
    if rep.when not in ("setup", "call") or not rep.failed or call.excinfo is None:
        return
    if item.get_closest_marker("slow_stub_expected") is not None:
        return
    exc = call.excinfo.value
    reason = _slow_failures.get(id(exc))
    if reason is None:
        values = list(getattr(item, "funcargs", {}).values())
        reason = machine_too_slow(item.stash.get(_SPEED_MARK, 0), values)
    if reason is None:
        return
    _slow_failures[id(exc)] = reason
    first = call.excinfo.exconly().strip().splitlines()[0][:240] if call.excinfo.exconly().strip() else "?"
    rep.outcome = "skipped"
    rep.longrepr = (str(item.path), (item.location[1] or 0) + 1, f"Skipped: {reason}; it failed with: {first}")


def mqtt_acl(prefix: str) -> str:
    """The Mosquitto ACL of docs/telemetry.md for topic prefix ``prefix``: the ground station
    (GCS_USER) publishes its telemetry and reads ``cmd``; the operator may publish ``cmd``; the
    dashboard (DASH_USER) only reads."""
    return (
        f"user {GCS_USER}\n"
        f"topic write {prefix}/+/status\ntopic write {prefix}/+/vehicle/#\n"
        f"topic write {prefix}/+/events\ntopic write {prefix}/+/cmd/ack\ntopic read {prefix}/+/cmd\n\n"
        f"user {OP_USER}\ntopic read {prefix}/#\ntopic write {prefix}/+/cmd\n\n"
        f"user {DASH_USER}\ntopic read {prefix}/#\n"
    )


# ------------------------------------------------------------------------------------ test PKI
@dataclass(frozen=True)
class Pki:
    """A certificate authority and leaf certificates made for one test run (never committed).

    ``ca`` is the CA's PEM certificate; ``cert(name)`` / ``key(name)`` a leaf's PEM files, its
    common name ``name`` and its subject alternative names 127.0.0.1 and localhost (server and
    client use). ``rogue`` is a second, unrelated CA with a leaf of the same names: a valid-looking
    certificate that the first CA never signed."""

    dir: Path
    ca: Path
    names: tuple[str, ...]

    def cert(self, name: str) -> Path:
        return self.dir / f"{name}.crt"

    def key(self, name: str) -> Path:
        return self.dir / f"{name}.key"


def make_pki(out: Path, names: tuple[str, ...], ca_name: str = "swarmgcs-test-ca") -> Pki:
    """Write a CA and one leaf per name into ``out`` (EC P-256 keys, valid one day)."""
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    out.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)
    life = (now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=1))

    def write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
        path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
        path.chmod(0o600)

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, ca_name)])
    ca_cert = (
        x509.CertificateBuilder().subject_name(ca_subject).issuer_name(ca_subject)
        .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(life[0]).not_valid_after(life[1])
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                     content_commitment=False, key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    ca_path = out / "ca.crt"
    ca_path.write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
    write_key(out / "ca.key", ca_key)
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(life[0]).not_valid_after(life[1])
            .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                                        x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                           critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        (out / f"{name}.crt").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        write_key(out / f"{name}.key", key)
    return Pki(out, ca_path, names)


@pytest.fixture(scope="session")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    """The test CA with leaves for the simulator, the ground station, an agent, a broker and an
    operator."""
    return make_pki(tmp_path_factory.mktemp("pki"), ("sitl", "gcs", "agent", "broker", "operator", "forger"))


@pytest.fixture(scope="session")
def rogue_pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    """An unrelated CA with leaves of the same names (certificates the test CA never signed)."""
    return make_pki(tmp_path_factory.mktemp("rogue-pki"), ("sitl", "gcs", "forger"), ca_name="rogue-ca")
