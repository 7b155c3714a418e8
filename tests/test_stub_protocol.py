"""sitl_stub against a raw pymavlink client over real UDP on 127.0.0.1 (issue 4, acceptance 2-5).

One 3-vehicle stub (speed 3) serves the flight and command tests; vehicle 0 flies the full flow
(arm, takeoff, offboard velocity, hold, RTL, land, auto-disarm), vehicle 1 the offboard rules and
the offboard-loss failsafe, vehicle 2 stays on the ground for the command, parameter and message-
interval tests. Rates and bad input get their own stub at 1x so that wall time is sim time.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import random
import socket
import struct
import time
from collections.abc import Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2
from stub_util import (
    MODE_ALTCTL,
    MODE_LAND,
    MODE_LOITER,
    MODE_OFFBOARD,
    MODE_POSCTL,
    MODE_RTL,
    MODE_TAKEOFF,
    NAN,
    VEL_ONLY_MASK,
    MavClient,
    SetpointStreamer,
    StubProcess,
    free_port_offset,
    run_stub,
)

pytestmark = pytest.mark.network

SPEED = 3.0
READY_DELAY = 9.0
ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4


def _f2i(f: float) -> int:
    return int(struct.unpack("<i", struct.pack("<f", f))[0])


def _i2f(i: int) -> float:
    return float(struct.unpack("<f", struct.pack("<i", i))[0])


@pytest.fixture(scope="module")
def stub() -> Iterator[tuple[StubProcess, list[MavClient]]]:
    k = free_port_offset(3)
    clients = [MavClient(14540 + k + i) for i in range(3)]
    try:
        with run_stub(["--vehicles", "3", "--speed", str(SPEED), "--ready-delay", str(READY_DELAY),
                       "--no-gcs-link"],
                      n_vehicles=3, port_offset=k) as sp:
            yield sp, clients
            assert sp.alive(), "stub died"
    finally:
        for c in clients:
            c.close()


def _wall(sim_s: float) -> float:
    """A generous wall-clock bound for sim_s of sim time (the machine may run the stub below SPEED)."""
    return sim_s / SPEED * 3.0 + 2.0


def _ready(c: MavClient, sysid: int) -> None:
    """Pre-flight checks pass and the estimate is ready: SYS_STATUS's pre-arm bit (as on PX4, whose
    heartbeat says STANDBY seconds before the vehicle can arm)."""
    ss = c.wait_type("SYS_STATUS", _wall(READY_DELAY), sysid,
                     lambda m: bool(m.onboard_control_sensors_health & 0x10000000))
    assert ss is not None, f"vehicle {sysid} never ready"


def _sim_wait(c: MavClient, sysid: int, sim_s: float) -> None:
    """Let sim_s of the stub's sim time pass (by its ATTITUDE stamps), whatever the real-time factor."""
    m = c.wait_type("ATTITUDE", 2, sysid)
    assert m is not None
    t_end = m.time_boot_ms + sim_s * 1000
    assert c.wait_type("ATTITUDE", _wall(sim_s), sysid, lambda a: a.time_boot_ms >= t_end) is not None


def _hb(c: MavClient, sysid: int, cond: object = None, timeout: float = 5.0) -> mavlink2.MAVLink_message:
    m = c.wait_type("HEARTBEAT", timeout, sysid, cond)  # type: ignore[arg-type]
    assert m is not None, f"no matching HEARTBEAT from sysid {sysid}"
    return m


def _local(c: MavClient, sysid: int, timeout: float = 2.0) -> mavlink2.MAVLink_message:
    m = c.wait_type("LOCAL_POSITION_NED", timeout, sysid)
    assert m is not None
    return m


# ------------------------------------------------------------------------------------------ rates, bad input
ONBOARD_HZ = {
    "ATTITUDE": 100, "ATTITUDE_QUATERNION": 50, "GLOBAL_POSITION_INT": 50, "HIGHRES_IMU": 50,
    "LOCAL_POSITION_NED": 30, "ODOMETRY": 30, "ALTITUDE": 10, "ATTITUDE_TARGET": 10, "DISTANCE_SENSOR": 10,
    "POSITION_TARGET_LOCAL_NED": 10, "SERVO_OUTPUT_RAW": 10, "TIMESYNC": 10, "VFR_HUD": 10, "GPS_RAW_INT": 8,
    "EXTENDED_SYS_STATE": 5, "SYS_STATUS": 5, "ESTIMATOR_STATUS": 1, "HEARTBEAT": 1, "MISSION_CURRENT": 1,
    "OPEN_DRONE_ID_LOCATION": 1, "OPEN_DRONE_ID_SYSTEM": 1, "PING": 1, "SCALED_PRESSURE": 1, "SYSTEM_TIME": 1,
    "BATTERY_STATUS": 0.5, "HOME_POSITION": 0.5, "VIBRATION": 0.5,
}


def _check_rates(counts: dict[str, int], window_s: float) -> list[str]:
    """Each count within 10 % of PX4's rate x window (and at least +-1 message for the slow ones)."""
    bad = []
    for name, hz in ONBOARD_HZ.items():
        expected = hz * window_s
        got = counts.get(name, 0)
        # the window opens and closes on an ATTITUDE, so ATTITUDE itself counts one short
        if name == "ATTITUDE":
            expected -= 1
        if abs(got - expected) > max(0.1 * expected, 1.0):
            bad.append(f"{name}: {got} in {window_s:.2f} sim s, expected {expected:g}")
    return bad


def _flood(stub_ports: list[int], gcs_ports: list[int], victim_ports: list[int], duration_s: float,
           rate_hz: float, seed: int, stop: Any = None) -> None:
    """Bad input at every port + a rate_hz flood of valid frames at vehicle 0 (child process), for
    ``duration_s`` at most or until ``stop`` (a multiprocessing Event) is set."""
    rng = random.Random(seed)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = mavlink2.MAVLink(None, 245, 190)
    wrong = mavlink2.MAVLink(None, 1, 1)  # spoofing the vehicle's own ids
    nan, inf = math.nan, math.inf
    valid: list[bytes] = []
    for cmd in (400, 22, 21, 20, 176, 192, 179, 185, 511, 512, 520, 410, 31000):
        for val in (nan, inf, -inf, 1e38):
            valid.append(mavlink2.MAVLink_command_long_message(1, 1, cmd, 0, val, val, val, val, val, val, val)
                         .pack(tx))
    for tm in (0, 3527, 511, 4095, 512 | 7):
        valid.append(mavlink2.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, 1, tm, nan, inf, -inf, inf, nan, 1e30, inf, inf, nan, inf, nan).pack(tx))
    valid.append(mavlink2.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", nan, 9).pack(tx))
    valid.append(mavlink2.MAVLink_param_set_message(1, 1, b"MAV_SYS_ID", inf, 6).pack(tx))
    valid.append(mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(wrong))
    valid.append(mavlink2.MAVLink_command_long_message(7, 9, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(tx))  # other ids
    valid.append(mavlink2.MAVLink_set_position_target_local_ned_message(
        0, 7, 1, 1, 3527, 0, 0, 0, 5, 0, 0, 0, 0, 0, 0, 0).pack(tx))
    setpoint = mavlink2.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 3527, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(tx)

    def garbage() -> bytes:
        kind = rng.randrange(4)
        if kind == 0:
            return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
        good = rng.choice(valid)
        if kind == 1:
            return good[: rng.randrange(1, len(good))]  # truncated
        if kind == 2:
            b = bytearray(good)
            b[-1] ^= 0xFF  # bad CRC
            return bytes(b)
        return b"\xfd\xff" + bytes(rng.randrange(256) for _ in range(20))  # claims a long payload

    pool = [garbage() for _ in range(600)]  # made up front: the flood process stays light
    t_end = time.monotonic() + duration_s
    sent = 0
    t0 = time.monotonic()
    while time.monotonic() < t_end and not (stop is not None and stop.is_set()):
        for port in stub_ports + gcs_ports:
            sock.sendto(rng.choice(pool), ("127.0.0.1", port))
        for port in victim_ports:
            sock.sendto(rng.choice(valid), ("127.0.0.1", port))
        for _ in range(40):
            sock.sendto(setpoint, ("127.0.0.1", stub_ports[0]))
        sent += 40 + len(stub_ports) + len(gcs_ports) + len(victim_ports)
        ahead = sent / rate_hz - (time.monotonic() - t0)
        if ahead > 0:
            time.sleep(ahead)
    sock.close()


def test_rates_10s_and_bad_input_flood() -> None:
    """Acceptance 3 (onboard rates over 10 s within 10 %) and 4 (bad input + 10 000 msg/s flood)."""
    k = free_port_offset(3)
    clients = [MavClient(14540 + k + i) for i in range(3)]
    gcs = MavClient(14550 + k)
    try:
        with run_stub(["--vehicles", "3", "--ready-delay", "1"], n_vehicles=3, port_offset=k) as sp:
            for i, c in enumerate(clients):
                _hb(c, i + 1)
                c.heartbeat(i + 1)
            clients[2].collect(1.0)
            counts, sim_s, wall_s = clients[2].collect_sim(10.0, 3, timeout_s=45)
            bad = _check_rates(counts, sim_s)
            assert not bad, bad
            # rates are per sim second (as PX4 lockstep); the real-time factor only has to show no hang
            # (a loaded shared machine slows the stub; benchmarks/stub_scale.py measures it properly)
            assert sim_s / wall_s > 0.25, f"real-time factor {sim_s / wall_s:.2f}"
            # forwarding (-f): a client heartbeat on the onboard link shows up on 14550
            clients[0].heartbeat(1)
            assert gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 245, 2) is not None
            # now: garbage at every port of every vehicle, valid-but-wrong frames at vehicles 0 and 1,
            # a 10 000 msg/s flood at vehicle 0; vehicle 2 must keep its rates
            stub_ports = [sp.onboard_local(i) for i in range(3)]
            gcs_ports = [sp.gcs_local(i) for i in range(3)]
            ctx = multiprocessing.get_context("fork")
            # the flood lasts as long as the measurement under it (bounded: 1 s + collect_sim's 8.5 s)
            stop = ctx.Event()
            proc = ctx.Process(target=_flood, args=(stub_ports, gcs_ports, [sp.onboard_local(0), sp.gcs_local(1)],
                                                    10.0, 10_000.0, os.getpid(), stop))
            proc.start()
            try:
                clients[2].collect(1.0)
                counts, sim_s, wall_s = clients[2].collect_sim(4.0, 3, timeout_s=8.5)
                flooded_throughout = proc.is_alive()
            finally:
                stop.set()
                proc.join(timeout=15)
                if proc.is_alive():
                    proc.kill()
            assert flooded_throughout, "the flood ended before the measurement under it"
            bad = _check_rates(counts, sim_s)
            assert not bad, f"vehicle 2 rates under flood: {bad}"
            assert sim_s / wall_s > 0.25, f"real-time factor under flood {sim_s / wall_s:.2f}"
            assert sp.alive()
            # the attacked vehicles still answer and stream
            for i in (0, 1):
                c = clients[i]
                answered = None
                for attempt in range(3):  # the stub may still be working off the flood's backlog
                    c.collect(0.3)
                    c.heartbeat(i + 1)  # the flood's frames redirected the replies: be heard again
                    c.collect(0.2)
                    answered = c.ack_result(i + 1, 31000 + attempt, wait_s=1.5)
                    if answered is not None:
                        break
                assert answered == UNSUPPORTED
                assert c.wait_type("ATTITUDE", 3, i + 1) is not None
            assert not any("Traceback" in line for line in sp.stderr_lines), "".join(sp.stderr_lines)[-3000:]
    finally:
        for c in [*clients, gcs]:
            c.close()


# ------------------------------------------------------------------------------------------ signing
def test_signing_accept_reject_replay() -> None:
    key = bytes(range(32))
    k = free_port_offset(1)
    c = MavClient(14540 + k)
    try:
        with run_stub(["--vehicles", "1", "--ready-delay", "0", "--signing-key", key.hex(), "--no-gcs-link"],
                      n_vehicles=1, port_offset=k):
            hb = _hb(c, 1)
            assert hb.get_header().incompat_flags & 1  # the stub signs what it sends
            # unsigned commands are rejected (no ACK); unsigned HEARTBEAT is accepted
            c.heartbeat(1)
            assert c.command(1, 31000, wait_s=0.6) == []
            # signed with the right key: accepted, and the stub's replies verify with the key
            c.setup_signing(key, link_id=3)
            acks = c.command(1, 31000)
            assert acks == [(31000, UNSUPPORTED, 245, 190)]
            ack_msg = mavlink2.MAVLink_command_long_message(1, 1, 31001, 0, 0, 0, 0, 0, 0, 0, 0)
            buf = ack_msg.pack(c.tx)
            c.tx.seq = (c.tx.seq + 1) % 256
            c.send_raw(buf, 1)
            assert c.wait_type("COMMAND_ACK", 1, 1, lambda m: m.command == 31001) is not None
            # replaying the same signed bytes (same timestamp) is rejected
            c.send_raw(buf, 1)
            assert c.wait_type("COMMAND_ACK", 0.6, 1, lambda m: m.command == 31001) is None
            # an old timestamp on a new stream (> 1 min behind) is rejected
            old = MavClient(0)
            old.setup_signing(key, link_id=9)
            old.tx.signing.timestamp -= 100_000 * 120
            stale = mavlink2.MAVLink_command_long_message(1, 1, 31002, 0, 0, 0, 0, 0, 0, 0, 0).pack(old.tx)
            old.close()
            c.send_raw(stale, 1)
            assert c.wait_type("COMMAND_ACK", 0.6, 1, lambda m: m.command == 31002) is None
            # a wrong key is rejected
            wrong = MavClient(0)
            wrong.setup_signing(bytes(32 * [7]), link_id=4)
            bad = mavlink2.MAVLink_command_long_message(1, 1, 31003, 0, 0, 0, 0, 0, 0, 0, 0).pack(wrong.tx)
            wrong.close()
            c.send_raw(bad, 1)
            assert c.wait_type("COMMAND_ACK", 0.6, 1, lambda m: m.command == 31003) is None
            # received telemetry verifies with the key (the client's parser rejects bad signatures)
            assert c.wait_type("ATTITUDE", 1, 1, lambda m: m._signed) is not None
    finally:
        c.close()


# ------------------------------------------------------------------------------------------ boot
def test_heartbeat_boot_and_readiness(stub: tuple[StubProcess, list[MavClient]]) -> None:
    _sp, clients = stub
    c = clients[2]
    hb = _hb(c, 3)
    assert (hb.type, hb.autopilot, hb.mavlink_version) == (2, 12, 3)
    assert hb.get_srcComponent() == 1
    assert hb.base_mode == 29 and hb.custom_mode == MODE_LOITER  # Hold, disarmed
    assert hb.system_status == 0  # the first heartbeats come before the readiness delay
    # still before the readiness delay (READY_DELAY sim s): pre-arm not OK, no 3D fix, arming refused
    c.collect(0.05)
    att = c.wait_type("ATTITUDE", 1, 3)
    assert att is not None
    if att.time_boot_ms >= (READY_DELAY - 2.0) * 1000:  # the checks below need the stub still booting
        pytest.skip(f"machine too slow: the stub was {att.time_boot_ms / 1000:.1f} sim s past boot before the "
                    f"first pre-readiness check (needs < {READY_DELAY - 2.0:.0f} s)")
    ss = c.wait_type("SYS_STATUS", 1, 3)
    assert ss is not None and not ss.onboard_control_sensors_health & 0x10000000
    assert not ss.onboard_control_sensors_present & 0x20  # no GPS yet (PX4: present once the EKF uses it)
    assert c.ack_result(3, 400, 1) == TEMP_REJECTED
    assert c.ack_result(3, 512, 242) == DENIED  # no home yet
    hb = _hb(c, 3, lambda m: m.system_status == 3, timeout=_wall(READY_DELAY))
    ss = c.wait_type("SYS_STATUS", _wall(READY_DELAY), 3,
                     lambda m: bool(m.onboard_control_sensors_health & 0x10000000))  # MAV_SYS_STATUS_PREARM_CHECK
    assert ss is not None
    # PX4 v1.16 SITL's bits once ready: present 0x300402f, enabled 0x301402f (RC required but missing),
    # health 0x1320c83f; no GEOFENCE (0x100000) bit
    assert (ss.onboard_control_sensors_present, ss.onboard_control_sensors_enabled,
            ss.onboard_control_sensors_health) == (0x300402F, 0x301402F, 0x1320C83F)
    gps = c.wait_type("GPS_RAW_INT", 2, 3, lambda m: m.fix_type == 3)
    assert gps is not None
    home = c.wait_type("HOME_POSITION", 5, 3)
    assert home is not None and abs(home.x) < 0.01 and abs(home.y) < 0.01
    # vehicle 2 spawns 6 m east of the origin: its geodetic position says so, its local position is ~0
    gp = c.wait_type("GLOBAL_POSITION_INT", 2, 3)
    lp = _local(c, 3)
    assert gp is not None and abs(lp.x) < 0.05 and abs(lp.y) < 0.05
    east_m = (gp.lon / 1e7 - 8.545594) * math.cos(math.radians(47.397742)) * 111_320.0
    assert east_m == pytest.approx(6.0, abs=0.2)


# ------------------------------------------------------------------------------------------ commands
def test_command_acks_edge_cases(stub: tuple[StubProcess, list[MavClient]]) -> None:
    """docs/px4.md on a fresh, disarmed vehicle (sysid 3)."""
    _, clients = stub
    c = clients[2]
    _ready(c, 3)
    # ACK addressing: to the sender's ids
    acks = c.command(3, 31000)
    assert acks == [(31000, UNSUPPORTED, 245, 190)]
    # DO_SET_MODE is ACKed twice; OFFBOARD accepted while disarmed with no setpoints
    acks = c.command(3, 176, 1, 6, 0, n_acks=2)
    assert acks == [(176, ACCEPTED, 245, 190)] * 2
    hb = _hb(c, 3, lambda m: m.custom_mode == MODE_OFFBOARD)
    assert hb.system_status == 0  # pre-flight checks fail: no offboard signal
    assert c.ack_result(3, 400, 1) == TEMP_REJECTED
    # takeoff while disarmed: accepted, mode AUTO.TAKEOFF, not armed
    assert c.ack_result(3, 22, *[NAN] * 7) == ACCEPTED
    hb = _hb(c, 3, lambda m: m.custom_mode == MODE_TAKEOFF)
    assert not hb.base_mode & 128
    # bit test on param1 (MAVSDK sends 1|128 when armed)
    assert c.command(3, 176, 1 | 128, 4, 3, n_acks=2) == [(176, ACCEPTED, 245, 190)] * 2
    _hb(c, 3, lambda m: m.custom_mode == MODE_LOITER)
    # unsupported AUTO sub-modes
    assert c.ack_result(3, 176, 1, 4, 1) == TEMP_REJECTED
    assert c.ack_result(3, 176, 1, 4, 7) == TEMP_REJECTED
    # POSCTL / ALTCTL accepted while disarmed (no RC: system_status 0), arming then refused
    assert c.ack_result(3, 176, 1, 3, 0) == ACCEPTED
    assert _hb(c, 3, lambda m: m.custom_mode == MODE_POSCTL).system_status == 0
    assert c.ack_result(3, 176, 1, 2, 0) == ACCEPTED
    assert _hb(c, 3, lambda m: m.custom_mode == MODE_ALTCTL).system_status == 0
    assert c.ack_result(3, 400, 1) == TEMP_REJECTED
    # arm / disarm in Hold; repeated requests are ACCEPTED
    assert c.ack_result(3, 176, 1, 4, 3) == ACCEPTED
    _hb(c, 3, lambda m: m.custom_mode == MODE_LOITER and m.system_status == 3)
    assert c.ack_result(3, 400, 1) == ACCEPTED
    assert _hb(c, 3).base_mode & 128
    assert c.ack_result(3, 400, 1) == ACCEPTED
    assert c.ack_result(3, 400, 0) == ACCEPTED
    assert c.ack_result(3, 400, 0) == ACCEPTED
    assert not _hb(c, 3).base_mode & 128
    # param1 rounds half away from zero; other values unsupported
    assert c.ack_result(3, 400, 0.5) == ACCEPTED
    assert _hb(c, 3).base_mode & 128
    assert c.ack_result(3, 400, 0) == ACCEPTED
    assert c.ack_result(3, 400, 2) == UNSUPPORTED
    assert c.ack_result(3, 400, NAN) == UNSUPPORTED
    # DO_REPOSITION needs param2 bit 0
    assert c.ack_result(3, 192, -1, 1, 0, NAN, NAN, NAN, NAN) == ACCEPTED
    assert c.ack_result(3, 192, -1, 0, 0, NAN, NAN, NAN, NAN) == UNSUPPORTED
    # addressing: another sysid or component gets no ACK; component 0 (broadcast) does
    assert c.command(3, 400, 0, tsys=99, wait_s=0.4) == []
    assert c.command(3, 400, 0, tcomp=2, wait_s=0.4) == []
    assert c.ack_result(3, 400, 0, tcomp=0) == ACCEPTED
    # capabilities: also with target_system 0
    acks = c.command(3, 520, 1, tsys=0)
    assert acks and acks[0][1] == ACCEPTED
    av = c.wait_type("AUTOPILOT_VERSION", 2, 3)
    assert av is not None and av.capabilities == 59647
    # REQUEST_MESSAGE: produced -> ACCEPTED (message first), unknown -> DENIED
    assert c.ack_result(3, 512, 242) == ACCEPTED
    assert c.ack_result(3, 512, 49) == ACCEPTED  # GPS_GLOBAL_ORIGIN on request
    assert c.ack_result(3, 512, 9999) == DENIED
    # SET_MESSAGE_INTERVAL rejections
    assert c.ack_result(3, 511, 0, 200000, NAN, NAN, NAN, NAN, NAN) == FAILED  # HEARTBEAT
    assert c.ack_result(3, 511, 9999, 200000, NAN, NAN, NAN, NAN, NAN) == FAILED  # unknown stream
    assert c.ack_result(3, 511, 30, 200000, 5, NAN, NAN, NAN, NAN) == FAILED  # param3 set
    assert c.ack_result(3, 511, 245, 1e6, NAN, NAN, NAN, NAN, NAN) == ACCEPTED  # what MAVSDK sends
    assert c.ack_result(3, 511, 245, 0, NAN, NAN, NAN, NAN, NAN) == ACCEPTED


def test_parameters(stub: tuple[StubProcess, list[MavClient]]) -> None:
    _, clients = stub
    c = clients[2]
    _hb(c, 3)
    c.send(mavlink2.MAVLink_param_request_list_message(3, 1), 3)
    seen: dict[int, mavlink2.MAVLink_message] = {}
    count = None
    deadline = time.monotonic() + 5
    first: mavlink2.MAVLink_message | None = None
    while time.monotonic() < deadline and (count is None or len(seen) < count):
        m = c.wait_type("PARAM_VALUE", max(0.01, deadline - time.monotonic()), 3)
        if m is not None:
            first = first or m
            if m.param_id == "_HASH_CHECK":  # PX4 sends its parameter hash first (UINT32, index -1)
                assert m.param_type == 5 and m.param_index == 65535
                continue
            seen[m.param_index] = m
            count = m.param_count
    assert first is not None and first.param_id == "_HASH_CHECK"
    assert count is not None and len(seen) == count and sorted(seen) == list(range(count))
    names = [seen[i].param_id for i in range(count)]
    assert names == sorted(names)
    by_name = {seen[i].param_id: seen[i] for i in range(count)}
    for required in ("MAV_SYS_ID", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_DISARM_LAND", "COM_DISARM_PRFLT",
                     "MIS_TAKEOFF_ALT", "MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN",
                     "MPC_TILTMAX_AIR", "MPC_ACC_HOR_MAX", "MAV_FWDEXTSP", "RTL_RETURN_ALT"):
        assert required in by_name
    # bytewise INT32: MAV_SYS_ID = 3 arrives as the float whose bytes are int 3
    sysid = by_name["MAV_SYS_ID"]
    assert sysid.param_type == 6 and _f2i(sysid.param_value) == 3
    # read by name and by index
    c.send(mavlink2.MAVLink_param_request_read_message(3, 1, b"MIS_TAKEOFF_ALT", -1), 3)
    m = c.wait_type("PARAM_VALUE", 2, 3, lambda m: m.param_id == "MIS_TAKEOFF_ALT")
    assert m is not None and m.param_type == 9 and m.param_value == pytest.approx(2.5)
    c.send(mavlink2.MAVLink_param_request_read_message(3, 1, b"", 0), 3)
    m = c.wait_type("PARAM_VALUE", 2, 3, lambda m: m.param_index == 0)
    assert m is not None and m.param_id == names[0]
    # unknown name: no answer
    c.send(mavlink2.MAVLink_param_request_read_message(3, 1, b"NO_SUCH_PARAM", -1), 3)
    assert c.wait_type("PARAM_VALUE", 0.6, 3, lambda m: m.param_id == "NO_SUCH_PARAM") is None
    # set REAL32 and bytewise INT32: echoed with the new value
    c.send(mavlink2.MAVLink_param_set_message(3, 1, b"COM_OF_LOSS_T", 2.0, 9), 3)
    m = c.wait_type("PARAM_VALUE", 2, 3, lambda m: m.param_id == "COM_OF_LOSS_T")
    assert m is not None and m.param_value == pytest.approx(2.0)
    c.send(mavlink2.MAVLink_param_set_message(3, 1, b"COM_OBL_RC_ACT", _i2f(4), 6), 3)
    m = c.wait_type("PARAM_VALUE", 2, 3, lambda m: m.param_id == "COM_OBL_RC_ACT")
    assert m is not None and m.param_type == 6 and _f2i(m.param_value) == 4
    # type mismatch: refused (no echo) with a STATUSTEXT
    c.send(mavlink2.MAVLink_param_set_message(3, 1, b"COM_OBL_RC_ACT", 5.0, 9), 3)
    st = c.wait_type("STATUSTEXT", 2, 3, lambda m: "mismatch" in m.text)
    assert st is not None
    c.send(mavlink2.MAVLink_param_request_read_message(3, 1, b"COM_OBL_RC_ACT", -1), 3)
    m = c.wait_type("PARAM_VALUE", 2, 3, lambda m: m.param_id == "COM_OBL_RC_ACT")
    assert m is not None and _f2i(m.param_value) == 4
    # restore
    c.send(mavlink2.MAVLink_param_set_message(3, 1, b"COM_OBL_RC_ACT", _i2f(0), 6), 3)
    c.send(mavlink2.MAVLink_param_set_message(3, 1, b"COM_OF_LOSS_T", 1.0, 9), 3)
    assert c.wait_type("PARAM_VALUE", 2, 3, lambda m: m.param_id == "COM_OF_LOSS_T" and m.param_value == 1.0)


def _sim_rate(msgs: list[mavlink2.MAVLink_message]) -> float:
    """Messages per sim second, from their time_boot_ms stamps."""
    if len(msgs) < 2:
        return 0.0
    span_s = (msgs[-1].time_boot_ms - msgs[0].time_boot_ms) / 1000.0
    return (len(msgs) - 1) / span_s if span_s > 0 else 0.0


def test_set_message_interval_changes_measured_rate(stub: tuple[StubProcess, list[MavClient]]) -> None:
    _, clients = stub
    c = clients[2]
    assert _sim_rate(c.collect_msgs(1.0, "ATTITUDE", 3)) == pytest.approx(100.0, rel=0.1)
    assert c.ack_result(3, 511, 30, 200000, NAN, NAN, NAN, NAN, NAN) == ACCEPTED
    c.collect(0.3)
    assert _sim_rate(c.collect_msgs(2.0, "ATTITUDE", 3)) == pytest.approx(5.0, rel=0.1)
    c.send(mavlink2.MAVLink_command_long_message(3, 1, 510, 0, 30, 0, 0, 0, 0, 0, 0), 3)
    mi = c.wait_type("MESSAGE_INTERVAL", 2, 3)
    assert mi is not None and (mi.message_id, mi.interval_us) == (30, 200000)
    assert c.ack_result(3, 511, 30, -1, NAN, NAN, NAN, NAN, NAN) == ACCEPTED  # stop
    c.collect(0.3)
    assert c.collect_msgs(1.0, "ATTITUDE", 3) == []
    assert c.ack_result(3, 511, 30, 0, NAN, NAN, NAN, NAN, NAN) == ACCEPTED  # default again
    c.collect(0.3)
    assert _sim_rate(c.collect_msgs(1.0, "ATTITUDE", 3)) == pytest.approx(100.0, rel=0.1)


# ------------------------------------------------------------------------------------------ flight
def test_full_flight_arm_takeoff_offboard_hold_rtl_land_autodisarm(stub: tuple[StubProcess, list[MavClient]]) -> None:
    _, clients = stub
    c = clients[0]
    _ready(c, 1)
    # takeoff altitude from the parameter (NAV_TAKEOFF with NaN param7)
    c.send(mavlink2.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 3.0, 9), 1)
    assert c.wait_type("PARAM_VALUE", 2, 1, lambda m: m.param_id == "MIS_TAKEOFF_ALT") is not None
    assert c.ack_result(1, 400, 1) == ACCEPTED
    assert _hb(c, 1, lambda m: m.base_mode & 128).system_status == 4
    assert c.ack_result(1, 22, *[NAN] * 7) == ACCEPTED
    _hb(c, 1, lambda m: m.custom_mode == MODE_TAKEOFF)
    assert c.wait_type("EXTENDED_SYS_STATE", 3, 1, lambda m: m.landed_state == 3) is not None  # TAKEOFF
    _hb(c, 1, lambda m: m.custom_mode == MODE_LOITER, timeout=_wall(15))  # takeoff done -> Hold
    lp = _local(c, 1)
    assert lp.z == pytest.approx(-3.0, abs=0.35)
    assert c.wait_type("EXTENDED_SYS_STATE", 2, 1, lambda m: m.landed_state == 2) is not None  # IN_AIR
    # disarm in the air is refused unless forced; armed, OFFBOARD needs a live setpoint stream
    assert c.ack_result(1, 400, 0) == TEMP_REJECTED
    assert c.ack_result(1, 176, 1 | 128, 6, 0) == TEMP_REJECTED
    # offboard: stream first, then switch (two ACKs), then fly north at 2 m/s
    with SetpointStreamer(c, 1, type_mask=VEL_ONLY_MASK, vx=0.0, vy=0.0, vz=0.0) as st:
        c.collect(0.4)
        assert c.command(1, 176, 1 | 128, 6, 0, n_acks=2) == [(176, ACCEPTED, 245, 190)] * 2
        hb = _hb(c, 1, lambda m: m.custom_mode == MODE_OFFBOARD)
        assert hb.base_mode == 145
        x0 = _local(c, 1).x
        st.set(type_mask=VEL_ONLY_MASK, vx=2.0, vy=0.0, vz=0.0)
        _sim_wait(c, 1, 6.0)
        lp = _local(c, 1)
        assert lp.vx == pytest.approx(2.0, abs=0.4) and abs(lp.vy) < 0.3 and lp.x - x0 > 7.0
        # Hold (MAVSDK hold(): DO_SET_MODE AUTO/LOITER)
        assert c.ack_result(1, 176, 1 | 128, 4, 3) == ACCEPTED
    _hb(c, 1, lambda m: m.custom_mode == MODE_LOITER)
    lp = c.wait_type("LOCAL_POSITION_NED", _wall(15.0), 1, lambda m: math.hypot(m.vx, m.vy) < 0.2)
    assert lp is not None
    # RTL: climbs to the cone altitude, flies home; land on the way down; auto-disarm after landing
    assert c.ack_result(1, 20) == ACCEPTED
    _hb(c, 1, lambda m: m.custom_mode == MODE_RTL)
    home = c.wait_type("LOCAL_POSITION_NED", _wall(30.0), 1, lambda m: math.hypot(m.x, m.y) < 1.5)
    assert home is not None and home.z < -5.0  # came back above the return altitude's cone
    assert c.ack_result(1, 21, 0, 0, 0, NAN, NAN, NAN, NAN) == ACCEPTED
    _hb(c, 1, lambda m: m.custom_mode == MODE_LAND)
    assert c.wait_type("EXTENDED_SYS_STATE", 3, 1, lambda m: m.landed_state == 4) is not None  # LANDING
    assert c.wait_type("EXTENDED_SYS_STATE", _wall(40.0), 1, lambda m: m.landed_state == 1) is not None
    hb = _hb(c, 1, lambda m: not m.base_mode & 128, timeout=_wall(8.0))
    assert hb.custom_mode == MODE_LOITER  # back to the last user mode that allows arming
    lp = _local(c, 1)
    assert math.hypot(lp.x, lp.y) < 2.0 and abs(lp.z) < 0.1


def test_offboard_rules_and_offboard_loss_failsafe(stub: tuple[StubProcess, list[MavClient]]) -> None:
    _, clients = stub
    c = clients[1]
    _ready(c, 2)
    # disarmed in OFFBOARD: invalid setpoints are no proof of life
    assert c.ack_result(2, 176, 1, 6, 0) == ACCEPTED
    invalid = [
        dict(type_mask=VEL_ONLY_MASK, frame=3, vx=1.0),  # frame unsupported
        dict(type_mask=0b111111111 | 1024 | 2048),  # everything ignored
        dict(type_mask=512 | 0b111111 | 1024 | 2048, ax=1.0),  # FORCE with acceleration
        dict(type_mask=VEL_ONLY_MASK, vx=NAN),  # NaN in a used field
        dict(type_mask=VEL_ONLY_MASK, vx=math.inf),  # inf
        dict(type_mask=0b110111111000, x=math.inf),  # inf position
    ]
    texts: list[str] = []
    deadline = time.monotonic() + 1.2  # > COM_OF_LOSS_T in sim time
    while time.monotonic() < deadline:
        for sp in invalid:
            c.setpoint(2, **sp)  # type: ignore[arg-type]
        texts += [m.text for m in c.collect_msgs(0.05, "STATUSTEXT", 2)]
    texts += [m.text for m in c.collect_msgs(0.5, "STATUSTEXT", 2)]
    joined = " ".join(texts)
    assert "unsupported" in joined and "invalid" in joined, texts
    assert c.ack_result(2, 400, 1) == TEMP_REJECTED  # invalid setpoints are no proof of life
    # a valid stream is: armable in OFFBOARD (pushing down, it stays on the ground), then take off
    with SetpointStreamer(c, 2, type_mask=VEL_ONLY_MASK, vx=0.0, vy=0.0, vz=0.5):
        c.collect(0.4)
        assert c.ack_result(2, 400, 1) == ACCEPTED
        assert _hb(c, 2, lambda m: m.base_mode & 128).custom_mode == MODE_OFFBOARD
        assert c.ack_result(2, 22, *[NAN] * 7) == ACCEPTED
    _hb(c, 2, lambda m: m.custom_mode == MODE_LOITER and m.base_mode & 128, timeout=_wall(15))
    z_hold = _local(c, 2).z
    # mixed axes: x-y velocity + z position (altitude held while moving)
    mixed = 3 | 32 | 448 | 1024 | 2048
    with SetpointStreamer(c, 2, type_mask=mixed, vx=0.0, vy=0.0, z=z_hold) as st:
        c.collect(0.4)
        assert c.ack_result(2, 176, 1 | 128, 6, 0) == ACCEPTED
        _hb(c, 2, lambda m: m.custom_mode == MODE_OFFBOARD)
        st.set(type_mask=mixed, vx=0.0, vy=1.0, z=z_hold)
        _sim_wait(c, 2, 4.0)
        lp = _local(c, 2)
        assert lp.vy == pytest.approx(1.0, abs=0.25) and lp.z == pytest.approx(z_hold, abs=0.3)
        # velocity + acceleration feed-forward (type_mask 2055) and BODY_NED velocity (1479) are flown
        st.set(type_mask=2055, vx=0.0, vy=-1.0, vz=0.0, ax=0.0, ay=-1.0, az=0.0, yaw=0.0)
        _sim_wait(c, 2, 3.0)
        assert _local(c, 2).vy < -0.5
        st.set(type_mask=1479, frame=8, vx=0.0, vy=0.0, vz=0.0, yaw_rate=0.0)
        _sim_wait(c, 2, 4.0)
        lp = _local(c, 2)
        assert math.hypot(lp.vx, lp.vy) < 0.3
        # invalid setpoints interleaved with the valid stream are never flown
        for _ in range(20):
            c.setpoint(2, type_mask=VEL_ONLY_MASK, frame=3, vx=5.0)
            c.setpoint(2, type_mask=512 | 0b111111 | 1024 | 2048, ax=8.0)
            c.setpoint(2, type_mask=VEL_ONLY_MASK, vx=math.inf)
            c.collect(0.02)
        lp = _local(c, 2)
        assert math.hypot(lp.vx, lp.vy) < 0.3
        z_air = lp.z
    # stream stopped: after COM_OF_LOSS_T (1 s) the PX4 v1.16 no-RC fallback: POSCTL shown, descend,
    # land, auto-disarm, then OFFBOARD shown again (docs/px4.md). The loss starts at the
    # newest ATTITUDE already sent when the stream has stopped (not the next one read: on a loaded
    # machine this reader lags, and an old queued sample would make the failsafe look slower).
    t_stop = c.newest_queued("ATTITUDE", 2) or c.wait_type("ATTITUDE", 1, 2)
    assert t_stop is not None
    landing = c.wait_type("EXTENDED_SYS_STATE", 3, 2, lambda m: m.landed_state == 4)
    t_fs = c.wait_type("ATTITUDE", 1, 2)
    assert landing is not None and t_fs is not None
    dt_sim = (t_fs.time_boot_ms - t_stop.time_boot_ms) / 1000.0
    assert 0.8 <= dt_sim <= 1.9, dt_sim
    hb = _hb(c, 2, lambda m: m.custom_mode == MODE_POSCTL)
    assert hb.base_mode & 128 and hb.system_status == 5  # armed, CRITICAL (failsafe)
    assert z_air < -1.5
    hb = _hb(c, 2, lambda m: not m.base_mode & 128, timeout=_wall(25.0))
    assert hb.custom_mode == MODE_OFFBOARD and hb.system_status == 0
    assert abs(_local(c, 2).z) < 0.1




# ------------------------------------------------------------------------------------------ a stub behind
@pytest.mark.slow_stub_expected
def test_commands_answered_while_behind_and_streamed_at() -> None:
    """A stub that cannot keep its speed (it steps the world in catch-up batches) still reads every
    datagram that is queued: with each vehicle streamed setpoints at 300 Hz (a ground station at
    50 Hz × speed 6), commands are answered within MAVSDK's 0.5 s per try instead of sitting behind
    seconds of queued setpoints (found in the ground station's link-cut test at speed 6)."""
    n, speed = 4, 100.0
    k = free_port_offset(n)
    clients = [MavClient(14540 + k + i) for i in range(n)]
    try:
        with run_stub(["--vehicles", str(n), "--speed", str(speed), "--ready-delay", "1", "--no-gcs-link"],
                      n_vehicles=n, port_offset=k) as sp:
            for i, c in enumerate(clients):
                _hb(c, i + 1)
                c.heartbeat(i + 1)
            streamers = [SetpointStreamer(c, i + 1, rate_hz=300.0, type_mask=VEL_ONLY_MASK)
                         for i, c in enumerate(clients)]
            for st in streamers:
                st.__enter__()
            try:
                _, sim_s, wall_s = clients[0].collect_sim(2.0, 1, timeout_s=20)
                assert sim_s / wall_s < 0.8 * speed, f"the stub keeps up ({sim_s / wall_s:.1f}x): no test"
                clients[0].collect(1.0)  # a second of streaming: the old one-datagram reader was seconds behind
                late = [cmd for cmd in range(31000, 31010) if clients[0].ack_result(1, cmd, wait_s=0.5) is None]
                assert not late, f"no ACK within 0.5 s for {late} (rtf {sim_s / wall_s:.1f})"
            finally:
                for st in streamers:
                    st.__exit__(None, None, None)
            assert sp.alive()
    finally:
        for c in clients:
            c.close()
