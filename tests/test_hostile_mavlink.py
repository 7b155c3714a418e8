"""Hostile and corrupt MAVLink during real stub flights (issue 14, the MAVLink boundary).

Real UDP on loopback, a real ``swarmgcs start`` with its simulator child, judged on the stub's own
ground truth (Zenoh) and on the run's summary.json and flight log:

- **from another address** (anyone on the network can send a datagram to a GCS port): NaN,
  infinite and absurd LOCAL_POSITION_NED with a real vehicle's sysid, forged HEARTBEATs (POSCTL
  armed, disarmed), forged positions 500 m away, an address hijack at 500 Hz from another port,
  and heartbeats of phantom sysids. None of it moves a vehicle: the capture succeeds, the forgers
  receive nothing (no setpoint, no heartbeat), every frame is counted in summary.json and each
  source is one event;
- **from the vehicle's own address** (a corrupting link: a relay between the stub and the ground
  station injects and corrupts frames): non-finite, out-of-range, backwards-in-time and jumping
  samples are dropped by the plausibility gate and counted; the ground station does not crash, no
  setpoint is computed from them (the flight log holds only plausible telemetry and finite
  setpoints); when every position of a vehicle stays implausible for longer than
  ``control.link_timeout_s``, that vehicle looks lost: it is declared LOST and PX4's offboard-loss
  failsafe takes it, while the others go on capturing; heard plausibly again once landed, it is
  re-attached (landed, disarmed), never while its telemetry stays implausible.
"""

from __future__ import annotations

import math
import os
import select
import socket
import threading
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from gcs_e2e_util import (
    bundled,
    finish_run,
    gcs_with_truth,
    stub_ports,
    wait_ports_free,
    write_mission,
)
from pymavlink.dialects.v20 import common as mav

from swarmgcs import schema
from swarmgcs.flightlog import read_flightlog

pytestmark = [pytest.mark.e2e, pytest.mark.network]

SPEED = float(os.environ.get("SWARMGCS_E2E_SPEED", "2"))
N = 3
READY_DELAY_S = 2.0  # GPS fix 2 s after boot ([sitl] ready_delay_s), not PX4 SITL's 11 s: attacks start in the capture
COM_OF_LOSS_T_S = 1.0
FAILSAFE_MARGIN_S = 1.0
HB_POSCTL_ARMED = mav.MAVLink_heartbeat_message(2, 12, 157, 0x00030000, 4, 3)
HB_DISARMED_LAND = mav.MAVLink_heartbeat_message(2, 12, 29, 0x06040000, 3, 3)


# ------------------------------------------------------------------------------------ helpers
def _mission(name: str, offset: int, vehicles: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    q = bundled("quickstart")
    m = {**q, "name": name,
         "fleet": {**q["fleet"], "count": N, "positions_enu_m": q["fleet"]["positions_enu_m"][:N]},
         # flown low (3 m): shorter climbs and landings, the failsafe's landing too
         "control": {**q["control"], "settle_hold_s": 6.0, "duration_s": 60.0, "altitude_m": 3.0},
         "sitl": {"airframe": "f450", "speed": SPEED, "port_offset": offset, "ready_delay_s": READY_DELAY_S}}
    if vehicles is not None:
        m["vehicles"] = vehicles
    return m


def _gcs_port(offset: int, i: int) -> int:
    return 14540 + offset + min(i, 9)


def _all_in_capture_line(n: int) -> str:
    return r"^\[\s*[\d.]+ s\] " + " ".join(rf"uav{i}:CAPTURE" for i in range(n)) + r"\s*$"


def _frame(msg: Any, sysid: int, compid: int = 1) -> bytes:
    enc = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return bytes(msg.pack(enc))


def _all_offboard(latest: dict[int, schema.VehicleTruth]) -> bool:
    return len(latest) == N and all(v.armed and v.mode == "OFFBOARD" and not v.on_ground for v in latest.values())


class Listener:
    """A UDP socket on 127.0.0.1 that sends what it is told and records every datagram it receives."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = int(self.sock.getsockname()[1])
        self.received: list[bytes] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.sock], [], [], 0.2)
            if ready:
                data, _ = self.sock.recvfrom(65535)
                self.received.append(data)

    def send(self, data: bytes, port: int) -> None:
        self.sock.sendto(data, ("127.0.0.1", port))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


def _assert_no_traceback(r: Any) -> None:
    text = "\n".join(r.stdout + r.stderr)
    assert "Traceback" not in text and "ExceptionGroup" not in text, text[-3000:]


def _vehicle_rejections(summary: dict[str, Any], name: str) -> dict[str, int]:
    v = summary["mavlink_rejected"]["vehicles"][name]
    assert v is not None, summary["mavlink_rejected"]
    rejected: dict[str, int] = v["rejected"]
    return rejected


# ------------------------------------------------------------------------- from another address
def test_forged_frames_from_other_addresses_move_nothing_and_are_counted(tmp_path: Path) -> None:
    """NaN/inf/absurd positions, forged heartbeats and positions, a 500 Hz hijack and phantom sysids,
    all from other ports, during the capture: the capture succeeds, the forgers get nothing."""
    offset = 3300
    path = write_mission(tmp_path / "forged.toml", _mission("hostile_forged", offset))
    assert wait_ports_free(stub_ports(offset, N), 120.0)
    victim, victim_sysid = 1, 2
    forger, hijacker, phantom = Listener(), Listener(), Listener()
    sent: Counter[str] = Counter()
    try:
        with gcs_with_truth(path, tmp_path) as (ch, rec):
            assert ch.wait_line(_all_in_capture_line(N), 120.0), ch.tail()
            assert rec.wait_for(_all_offboard, 10.0), rec.latest()
            t_attack = max(v.t_s for v in rec.latest().values())
            port = _gcs_port(offset, victim)
            bad_positions = [(math.nan, 0.0, -5.0), (math.inf, 0.0, -5.0), (1e9, -1e9, 1e9), (500.0, 0.0, -5.0)]
            for k in range(5):
                forger.send(_frame(HB_POSCTL_ARMED, victim_sysid), port)
                forger.send(_frame(HB_DISARMED_LAND, victim_sysid), port)
                for pos in bad_positions:
                    msg = mav.MAVLink_local_position_ned_message(10_000_000 + k, *pos, 0.0, 0.0, 0.0)
                    forger.send(_frame(msg, victim_sysid), port)
                sent["forger"] += 2 + len(bad_positions)
            for sid in (77, 78):  # phantom autopilots (not in the mission) on vehicle 0's port
                for _ in range(3):
                    phantom.send(_frame(mav.MAVLink_heartbeat_message(2, 12, 29, 0x03040000, 3, 3), sid),
                                 _gcs_port(offset, 0))
                    sent["phantom"] += 1
            pace = threading.Event()
            for k in range(500):  # the hijack: ~500 Hz for ~1 s from another port, heartbeats and positions
                msg = (mav.MAVLink_heartbeat_message(2, 12, 157, 0x00060000, 4, 3) if k % 10 == 0
                       else mav.MAVLink_local_position_ned_message(k, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0))
                hijacker.send(_frame(msg, victim_sysid), port)
                sent["hijacker"] += 1
                pace.wait(0.002)  # a rate generator, not a synchronisation
            # the victim is still flown by the ground station: OFFBOARD needs its setpoints
            assert rec.wait_for(lambda lt: _all_offboard(lt) and lt[victim].t_s > t_attack + 2.0, 10.0), rec.latest()
            r = finish_run(ch, tmp_path, 240.0)
            track = rec.of(victim)
    finally:
        for sock in (forger, hijacker, phantom):
            sock.close()
    s = r.summary
    ctx = f"exit {r.code}; {s['vehicles']}; mavlink {s['mavlink_rejected']}; stderr {r.stderr[-5:]}"
    _assert_no_traceback(r)
    assert r.code == 0 and s["success"], ctx
    assert all(v["final_phase"] == "DONE" and v["error"] is None for v in s["vehicles"].values()), ctx
    # the victim never left OFFBOARD after the attack began until the end of the capture
    during = [m for m in track if t_attack <= m.t_s <= t_attack + 4.0]
    assert during and all(m.mode == "OFFBOARD" and m.armed for m in during), ctx
    # every forged frame was dropped at the pinned address, and counted
    rej = _vehicle_rejections(s, f"uav{victim}")
    assert rej == {"address": sent["forger"] + sent["hijacker"]}, ctx
    assert all(_vehicle_rejections(s, f"uav{i}") == {} for i in range(N) if i != victim), ctx  # no false alarm
    assert s["mavlink_rejected"]["vehicles"][f"uav{victim}"]["address"] != f"127.0.0.1:{forger.port}", ctx
    sources = sorted(e["source"] for e in s["events"] if e["kind"] == "address_rejected")
    assert sources == sorted([f"127.0.0.1:{forger.port}", f"127.0.0.1:{hijacker.port}"]), ctx
    # the operator is told once per foreign source on the console, not once per frame
    said = [ln for ln in r.stderr if f"uav{victim}: " in ln and "ignored (vehicle pinned at" in ln]
    assert len(said) == 2, (said, ctx)
    conn0 = s["mavlink_rejected"]["connections"][f"udpin://127.0.0.1:{_gcs_port(offset, 0)}"]
    assert conn0["phantom_sysid"] == sent["phantom"] and conn0["handler_errors"] == 0, ctx
    assert sorted(e["sysid"] for e in s["events"] if e["kind"] == "phantom_sysid") == [77, 78], ctx
    # nothing went back to the forgers: no setpoint, no command, no heartbeat
    assert forger.received == [] and hijacker.received == [] and phantom.received == [], (
        len(forger.received), len(hijacker.received), len(phantom.received))
    print(f"forged: {dict(sent)} frames dropped; capture {s['captured']}, min s {s['min_ellipsoidal_distance']}")


# ------------------------------------------------------------------- from the vehicle's own address
class CorruptingRelay:
    """A relay between one stub vehicle and the ground station (real UDP both ways).

    The stub sends vehicle i's link to ``stub_side`` (the PX4 port the GCS would bind); the relay
    forwards it from its own socket to the ground station's port, and the ground station's replies
    back to the stub. What the relay injects therefore comes from the vehicle's own address.
    ``corrupt`` replaces every LOCAL_POSITION_NED by a non-finite one.
    """

    def __init__(self, stub_side_port: int, gcs_port: int, sysid: int) -> None:
        self.a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.a.bind(("127.0.0.1", stub_side_port))
        self.b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.b.bind(("127.0.0.1", 0))
        self.gcs = ("127.0.0.1", gcs_port)
        self.sysid = sysid
        self.stub_addr: tuple[str, int] | None = None
        self.parser = mav.MAVLink(None)
        self.parser.robust_parsing = True
        self.last_lp: Any = None
        self.corrupt = False
        self.corrupted = 0
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.a, self.b], [], [], 0.2)
            for sock in ready:
                data, addr = sock.recvfrom(65535)
                if sock is self.a:
                    self.stub_addr = (str(addr[0]), int(addr[1]))
                    self._from_stub(data)
                elif self.stub_addr is not None:
                    self.a.sendto(data, self.stub_addr)

    def _from_stub(self, data: bytes) -> None:
        msgs = [m for m in self.parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]
        lp = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
        with self.lock:
            if lp:
                self.last_lp = lp[-1]
            corrupt = self.corrupt
        if not (lp and corrupt):
            self.b.sendto(data, self.gcs)
            return
        out = b""
        for m in msgs:  # the same frames, every LOCAL_POSITION_NED made non-finite
            if m.get_type() == "LOCAL_POSITION_NED":
                bad = mav.MAVLink_local_position_ned_message(m.time_boot_ms, math.nan, m.y, m.z, m.vx, m.vy, m.vz)
                out += _frame(bad, self.sysid)
                self.corrupted += 1
            else:
                out += bytes(m.get_msgbuf())
        self.b.sendto(out, self.gcs)

    def inject(self, msg: Any) -> None:
        self.b.sendto(_frame(msg, self.sysid), self.gcs)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.a.close()
        self.b.close()


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def _relay(offset: int, victim: int) -> Iterator[tuple[CorruptingRelay, int]]:
    gcs_port = _free_udp_port()
    relay = CorruptingRelay(_gcs_port(offset, victim), gcs_port, victim + 1)
    try:
        yield relay, gcs_port
    finally:
        relay.close()


def test_corrupt_telemetry_from_the_vehicles_own_address_is_gated(tmp_path: Path) -> None:
    """Injected non-finite, out-of-range, backwards and jumping samples from the vehicle's own address
    are dropped and counted, never steer; then every position of that vehicle is corrupted: it is
    declared LOST and fails safe, the others keep capturing."""
    offset, victim = 3400, 1
    assert wait_ports_free(stub_ports(offset, N), 120.0)
    with _relay(offset, victim) as (relay, gcs_port):
        vehicles = [{"url": f"udpin://127.0.0.1:{gcs_port if i == victim else _gcs_port(offset, i)}", "sysid": i + 1}
                    for i in range(N)]
        path = write_mission(tmp_path / "corrupt.toml", _mission("hostile_corrupt", offset, vehicles))
        sent: Counter[str] = Counter()
        with gcs_with_truth(path, tmp_path) as (ch, rec):
            assert ch.wait_line(_all_in_capture_line(N), 120.0), ch.tail()
            assert rec.wait_for(_all_offboard, 10.0), rec.latest()
            t_inject = max(v.t_s for v in rec.latest().values())
            # 1. interleaved with the genuine stream: 40 rounds of bad samples of every kind
            pace = threading.Event()
            for k in range(40):
                with relay.lock:
                    m = relay.last_lp
                assert m is not None, "the relay has seen no LOCAL_POSITION_NED"
                # stamped 0.3 s (vehicle time) after the relay's newest genuine sample: a genuine
                # one forwarded meanwhile cannot make it look "time_backwards" instead of a jump
                t = int(m.time_boot_ms) + 300
                kind = ("non_finite", "out_of_range", "jump", "time_backwards")[k % 4]
                pos = {"non_finite": (math.inf, m.y, m.z), "out_of_range": (1e6, m.y, m.z),
                       "jump": (m.x + 500.0, m.y, m.z), "time_backwards": (m.x, m.y, m.z)}[kind]
                relay.inject(mav.MAVLink_local_position_ned_message(t // 2 if kind == "time_backwards" else t,
                                                                    *pos, m.vx, m.vy, m.vz))
                sent[f"LOCAL_POSITION_NED:{kind}"] += 1
                relay.inject(mav.MAVLink_global_position_int_message(t, 950_000_000, 85_455_940, 490_000, 5000,
                                                                     0, 0, 0, 0))
                sent["GLOBAL_POSITION_INT:out_of_range"] += 1
                relay.inject(mav.MAVLink_attitude_message(t, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0))
                sent["ATTITUDE:non_finite"] += 1
                relay.inject(mav.MAVLink_home_position_message(-950_000_000, 0, 0, 0.0, 0.0, 0.0, [1, 0, 0, 0],
                                                               0.0, 0.0, 0.0))
                sent["HOME_POSITION:out_of_range"] += 1
                pace.wait(0.02)  # a rate generator, not a synchronisation
            assert rec.wait_for(lambda lt: _all_offboard(lt) and lt[victim].t_s > t_inject + 2.0, 10.0), rec.latest()
            # 2. every position of the victim is corrupted from now on: it must look lost
            with relay.lock:
                relay.corrupt = True
            t_corrupt = max(v.t_s for v in rec.latest().values())
            # 3. LOST on the ground station's progress line, landed and disarmed by its failsafe:
            # the corruption ends; heard plausibly again, it is re-attached (not waited for through
            # the whole re-attach window, swarmgcs/mission.py REATTACH_WINDOW_S)
            assert ch.wait_line(rf"^\[\s*[\d.]+ s\] .*\buav{victim}:LOST\b", 60.0), ch.tail()
            assert rec.wait_for(lambda lt: lt[victim].t_s > t_corrupt and lt[victim].on_ground
                                and not lt[victim].armed, 60.0), rec.latest()
            with relay.lock:
                relay.corrupt = False
            t_lift = max(v.t_s for v in rec.latest().values())
            r = finish_run(ch, tmp_path, 240.0)
            track = rec.of(victim)
            others = {i: rec.of(i) for i in range(N) if i != victim}
    s = r.summary
    ctx = f"exit {r.code}; {s['vehicles']}; mavlink {s['mavlink_rejected']}; stderr {r.stderr[-5:]}"
    _assert_no_traceback(r)
    rej = _vehicle_rejections(s, f"uav{victim}")
    for key, n in sent.items():
        if key != "LOCAL_POSITION_NED:non_finite":  # that one also counts the corrupted stream
            assert rej.get(key, 0) == n, (key, n, ctx)
    assert rej["LOCAL_POSITION_NED:non_finite"] >= sent["LOCAL_POSITION_NED:non_finite"] + 10, ctx
    assert set(rej) == set(sent), ctx  # nothing genuine was dropped
    assert all(_vehicle_rejections(s, f"uav{i}") == {} for i in range(N) if i != victim), ctx
    assert s["mavlink_rejected"]["vehicles"][f"uav{victim}"]["reanchored"] == 0, ctx
    # one event per episode (per message type), not one per frame
    evs = Counter(e["message"] for e in s["events"] if e["kind"] == "telemetry_rejected" and e["vehicle"] == victim)
    assert evs and max(evs.values()) <= 2 and sum(rej.values()) > 10 * sum(evs.values()), (evs, ctx)
    # the victim looked lost once its telemetry stayed implausible; the others captured and landed
    lost = [e for e in s["events"] if e["kind"] == "phase" and e["vehicle"] == victim and e["to"] == "LOST"]
    assert lost and lost[0]["from"] == "CAPTURE", ctx
    link_timeout_s = bundled("quickstart")["control"].get("link_timeout_s", 3.0)
    assert lost[0]["heartbeat_age_s"] < link_timeout_s, f"lost by silence, not by implausible telemetry: {ctx}"
    # implausible telemetry is never "heard again": re-attached only once the corruption ended (the
    # run clock follows the stub's 10 Hz clock topic: a sample may stand up to 0.1 s behind t_lift),
    # then seen landed and disarmed (the heartbeat it is re-attached on, 1 Hz, may still say armed)
    back = [e for e in s["events"] if e["kind"] == "reattached" and e["vehicle"] == victim]
    assert len(back) == 1 and back[0]["t_s"] > t_lift - 0.25, (t_lift, ctx)
    assert s["vehicles"][f"uav{victim}"]["final_phase"] == "DONE" and s["vehicles"][f"uav{victim}"]["reattached"], ctx
    assert track[-1].on_ground and not track[-1].armed, track[-1]
    assert all(s["vehicles"][f"uav{i}"]["final_phase"] == "DONE" for i in others), ctx
    assert r.code == 1, ctx  # a vehicle lost for a while is not a success
    # truth: PX4's offboard-loss failsafe took the victim (the stream stopped when it was declared lost)
    after = [m for m in track if m.t_s >= t_corrupt]
    first = next((m for m in after if m.mode != "OFFBOARD"), None)
    assert first is not None, f"the victim never left OFFBOARD after its telemetry was corrupted: {after[-1:]}"
    for i, tr in others.items():
        window = [m for m in tr if t_corrupt <= m.t_s <= first.t_s + 2.0]
        assert window and all(m.mode == "OFFBOARD" and m.armed for m in window), f"uav{i} left OFFBOARD\n{ctx}"
    # no setpoint was computed from a rejected sample: what the GCS believed is plausible, setpoints finite
    log = read_flightlog(r.run_dir / "flight.mcap")
    tel = log.get(f"/vehicle/{victim}/telemetry", [])
    assert tel, sorted(log)
    assert all(all(math.isfinite(x) for x in rec_["pos_enu_m"]) and math.hypot(*rec_["pos_enu_m"][:2]) < 100.0
               for _, rec_ in tel), "a rejected sample reached the ground station's telemetry"
    for i in range(N):
        for _, sp in log.get(f"/vehicle/{i}/setpoint", []):
            assert all(x is None or math.isfinite(x) for key in ("vel_enu_m_s", "acc_enu_m_s2") for x in sp[key]), sp
    print(f"corrupt: injected {dict(sent)}; corrupted {relay.corrupted}; rejected {rej}; "
          f"failsafe {first.mode} {first.t_s - t_corrupt:.2f} s after the corruption began")
