"""MavlinkConnection / VehicleLink / transports over real loopback sockets (UDP, TCP, a pty)."""

from __future__ import annotations

import asyncio
import math
import os
import struct
from collections.abc import Awaitable, Callable
from typing import Any

import pytest

from swarmgcs.mavlink import (
    Endpoint,
    LandedState,
    LinkClosed,
    LocalNedSetpoint,
    MavlinkCodec,
    MavlinkConnection,
    ParamError,
    ParamTimeout,
    Px4Mode,
    VehicleLink,
    VehicleNotReady,
    WaitTimeout,
    encode_param_value,
    mavlink2,
    parse_url,
)
from swarmgcs.mavlink.keys import signing_timestamp_now

try:  # pytest's default rootdir import mode puts tests/ on sys.path
    from test_mavlink_commands import FakeAutopilot, gcs_with, run
except ImportError:  # pragma: no cover - package-style test layout
    from tests.test_mavlink_commands import FakeAutopilot, gcs_with, run

Msg = Any
INT32, REAL32 = mavlink2.MAV_PARAM_TYPE_INT32, mavlink2.MAV_PARAM_TYPE_REAL32


async def with_vehicle(body: Callable[[FakeAutopilot, VehicleLink, MavlinkConnection], Awaitable[None]]) -> None:
    fake = await FakeAutopilot.start(sysid=1)
    async with gcs_with([fake]) as conn:
        await body(fake, conn.vehicle(1), conn)


# --------------------------------------------------------------------------------------------
# URL parsing
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("url", "expected"),
    [
        ("udpin://0.0.0.0:14540", Endpoint("udpin", "0.0.0.0", 14540)),
        ("udpin://:14550", Endpoint("udpin", "0.0.0.0", 14550)),
        ("udp://:14540", Endpoint("udpin", "0.0.0.0", 14540)),
        ("udpin://[::]:14540", Endpoint("udpin", "::", 14540)),
        ("udpin://127.0.0.1:0", Endpoint("udpin", "127.0.0.1", 0)),
        ("udpout://127.0.0.1:14580", Endpoint("udpout", "127.0.0.1", 14580)),
        ("tcpout://localhost:5760", Endpoint("tcpout", "localhost", 5760)),
        ("tcp://10.0.0.2:5760", Endpoint("tcpout", "10.0.0.2", 5760)),
        ("serial:///dev/ttyACM0:921600", Endpoint("serial", path="/dev/ttyACM0", baudrate=921600)),
        ("serial:///dev/ttyUSB0", Endpoint("serial", path="/dev/ttyUSB0", baudrate=57600)),
        ("serial://COM3:57600", Endpoint("serial", path="COM3", baudrate=57600)),
        ("  UDPIN://0.0.0.0:14540 ", Endpoint("udpin", "0.0.0.0", 14540)),
    ],
)
def test_parse_url(url: str, expected: Endpoint) -> None:
    assert parse_url(url) == expected
    assert parse_url(expected.url) == expected


@pytest.mark.parametrize(
    ("url", "reason"),
    [
        ("0.0.0.0:14540", "missing '<scheme>://'"),
        ("http://x:1", "unknown scheme 'http'"),
        ("udpin://0.0.0.0", "missing ':port'"),
        ("udpin://0.0.0.0:abc", "not a number"),
        ("udpin://0.0.0.0:70000", "out of range"),
        ("udpout://127.0.0.1:0", "out of range 1..65535"),
        ("udpout://:14580", "needs a host"),
        ("tcpout://", "missing host:port"),
        ("udpin://::1:14540", "brackets"),
        ("udpin://[::1:14540", "unterminated"),
        ("udpin://0.0.0.0:14540/x", "unexpected path"),
        ("serial://", "missing serial device path"),
        ("serial:///dev/ttyACM0:fast", "baud rate 'fast'"),
        ("serial:///dev/ttyACM0:0", "positive"),
        ("serial://:57600", "missing serial device path"),
    ],
)
def test_parse_url_errors(url: str, reason: str) -> None:
    with pytest.raises(ValueError, match="bad MAVLink connection URL") as info:
        parse_url(url)
    assert reason in str(info.value)


def test_parse_url_type_error() -> None:
    with pytest.raises(TypeError):
        parse_url(14540)  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# Discovery, heartbeat, state
# --------------------------------------------------------------------------------------------
@pytest.mark.network
def test_discovery_and_gcs_heartbeat_and_task_names() -> None:
    async def scenario() -> None:
        fake = await FakeAutopilot.start(sysid=1)
        async with gcs_with([fake], heartbeat_hz=50.0, name="gcs") as conn:
            names = {t.get_name() for t in asyncio.all_tasks()}
            assert {"gcs.receive", "gcs.heartbeat"} <= names
            v = conn.vehicle(1)
            assert v.state.mode is Px4Mode.AUTO_LOITER and not v.state.armed
            assert v.state.heartbeat_age_s < 1.0 and v.state.link_ok()
            hb = await fake.wait_message(lambda m: m.get_type() == "HEARTBEAT")
            assert (hb.type, hb.autopilot, hb.system_status) == (6, 8, 4)
            assert (hb.get_srcSystem(), hb.get_srcComponent()) == (245, 190)
        assert conn.closed
        assert not any(t.get_name().startswith("gcs.") for t in asyncio.all_tasks())

    run(scenario())


@pytest.mark.network
def test_armed_comes_from_base_mode_only() -> None:
    async def body(fake: FakeAutopilot, v: VehicleLink, conn: MavlinkConnection) -> None:
        # After auto-disarm PX4 shows OFFBOARD again, disarmed, system_status 0.
        fake.heartbeat(custom_mode=Px4Mode.OFFBOARD.custom_mode, base_mode=29, system_status=0)
        s = await v.wait_for(lambda s: s.mode is Px4Mode.OFFBOARD, 2.0)
        assert not s.armed and s.system_status == 0
        fake.heartbeat(custom_mode=Px4Mode.AUTO_LOITER.custom_mode, base_mode=157, system_status=4)
        s = await v.wait_for(lambda s: s.armed, 2.0)
        assert s.mode is Px4Mode.AUTO_LOITER and s.heartbeat is not None and s.heartbeat.mode_name == "Hold"

    run(with_vehicle(body))


def _battery_status() -> Msg:
    cells = [4000, 4100, 4200] + [0xFFFF] * 7
    return mavlink2.MAVLink_battery_status_message(0, 0, 0, 2500, cells, 1234, -1, -1, 77)


@pytest.mark.network
def test_telemetry_decoded_with_units() -> None:
    async def body(fake: FakeAutopilot, v: VehicleLink, conn: MavlinkConnection) -> None:
        present = 0x80000000 | 0x20 | 0x7
        health = present | 0x10000000
        fake.send(mavlink2.MAVLink_sys_status_message(present, present, health, 250, 12600, 150, 80, 0, 0, 0, 0, 0, 0))
        fake.send(mavlink2.MAVLink_gps_raw_int_message(1, 3, 473977420, 85455940, 488000, 70, 100, 0, 0, 12))
        fake.send(mavlink2.MAVLink_local_position_ned_message(1500, 1.0, 2.0, -3.0, 0.1, 0.2, -0.3))
        fake.send(
            mavlink2.MAVLink_global_position_int_message(1500, 473977420, 85455940, 491000, 3000, 10, -20, 30, 9000)
        )
        fake.send(mavlink2.MAVLink_attitude_message(1500, 0.1, -0.2, 1.5, 0.01, 0.02, 0.03))
        fake.send(mavlink2.MAVLink_home_position_message(473977420, 85455940, 488000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0))
        fake.send(mavlink2.MAVLink_gps_global_origin_message(473977420, 85455940, 488000))
        fake.send(mavlink2.MAVLink_extended_sys_state_message(0, 2))
        fake.send(mavlink2.MAVLink_statustext_message(6, b"Takeoff detected"))
        s = await v.wait_for(lambda s: s.last_statustext is not None, 2.0)
        assert s.is_armable and s.has_3d_fix and s.in_air and s.landed_state is LandedState.IN_AIR
        assert s.sys_status is not None and s.sys_status.gps_ok and s.sys_status.load_pct == 25.0
        assert s.battery is not None and s.battery.source == "SYS_STATUS" and s.battery.voltage_v == 12.6
        assert s.gps is not None and s.gps.satellites == 12 and s.gps.hdop == 0.7
        assert s.local_position is not None and s.local_position.pos_ned_m == (1.0, 2.0, -3.0)
        assert s.local_position.time_boot_ms == 1500
        assert s.local_position.vel_ned_m_s == pytest.approx((0.1, 0.2, -0.3))
        g = s.global_position
        assert g is not None and g.lat_deg == pytest.approx(47.397742) and g.alt_amsl_m == 491.0
        assert g.rel_alt_m == 3.0 and g.vel_ned_m_s == (0.1, -0.2, 0.3) and g.heading_deg == 90.0
        assert s.attitude is not None and s.attitude.yaw_rad == pytest.approx(1.5)
        assert s.home is not None and s.home.alt_amsl_m == 488.0
        assert s.gps_origin is not None and s.gps_origin.lon_deg == pytest.approx(8.545594)
        assert s.last_statustext is not None and s.last_statustext.text == "Takeoff detected"
        # landed_state 0 keeps the previous value; BATTERY_STATUS takes over from SYS_STATUS
        fake.send(mavlink2.MAVLink_extended_sys_state_message(0, 0))
        fake.send(_battery_status())
        s = await v.wait_for(lambda s: s.battery is not None and s.battery.source == "BATTERY_STATUS", 2.0)
        assert s.landed_state is LandedState.IN_AIR
        assert s.battery is not None and s.battery.voltage_v == pytest.approx(12.3)
        assert s.battery.current_a == pytest.approx(12.34) and s.battery.remaining_pct == 77

    run(with_vehicle(body))


@pytest.mark.network
def test_wait_for_times_out_and_rechecks_time_based_predicates() -> None:
    async def body(fake: FakeAutopilot, v: VehicleLink, conn: MavlinkConnection) -> None:
        with pytest.raises(WaitTimeout, match="never"):
            await v.wait_for(lambda s: False, 0.05, what="never")
        # No more heartbeats come: a heartbeat-age predicate must still fire without traffic.
        s = await v.wait_for(lambda s: s.heartbeat_age_s > 0.3, 2.0)
        assert not s.link_ok(max_heartbeat_age_s=0.3)

    run(with_vehicle(body))


# --------------------------------------------------------------------------------------------
# Demultiplexing
# --------------------------------------------------------------------------------------------
@pytest.mark.network
def test_two_vehicles_on_one_udpin_port_are_demultiplexed() -> None:
    async def scenario() -> None:
        f1, f2 = await FakeAutopilot.start(sysid=1), await FakeAutopilot.start(sysid=2)
        async with gcs_with([f1, f2]) as conn:
            v1, v2 = conn.vehicle(1), conn.vehicle(2)
            assert set(conn.vehicles) == {1, 2}
            assert v1.address == f1.address and v2.address == f2.address
            f1.send(mavlink2.MAVLink_local_position_ned_message(1, 1.0, 0.0, 0.0, 0, 0, 0))
            f2.send(mavlink2.MAVLink_local_position_ned_message(1, 2.0, 0.0, 0.0, 0, 0, 0))
            s1 = await v1.wait_for(lambda s: s.local_position is not None, 2.0)
            s2 = await v2.wait_for(lambda s: s.local_position is not None, 2.0)
            assert s1.local_position is not None and s1.local_position.pos_ned_m[0] == 1.0
            assert s2.local_position is not None and s2.local_position.pos_ned_m[0] == 2.0
            ack = await v2.arm()
            assert ack.source_system == 2
            assert [c.target_system for c in f2.commands] == [2]
            assert f1.commands == []  # routed to vehicle 2's address only
            v1.send_setpoint_local_ned(vel_ned_m_s=(1.0, 0.0, 0.0))
            await f1.wait_message(lambda m: m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")
            assert not any(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for m in f2.received)

    run(scenario())


@pytest.mark.network
def test_two_sysids_behind_one_address_like_a_router() -> None:
    async def scenario() -> None:
        router = await FakeAutopilot.start(sysid=1)
        second = mavlink2.MAVLink(None, srcSystem=2, srcComponent=1)
        async with gcs_with([router]) as conn:
            router.send(mavlink2.MAVLink_heartbeat_message(2, 12, 29, 393216, 3, 3), second)
            v2 = await conn.wait_vehicle(2, timeout_s=2.0)
            assert v2.state.mode is Px4Mode.OFFBOARD and conn.vehicle(1).state.mode is Px4Mode.AUTO_LOITER
            assert v2.address == router.address

    run(scenario())


@pytest.mark.network
def test_non_vehicles_do_not_become_vehicles() -> None:
    async def body(fake: FakeAutopilot, v: VehicleLink, conn: MavlinkConnection) -> None:
        other_gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        camera = mavlink2.MAVLink(None, srcSystem=3, srcComponent=100)
        me = mavlink2.MAVLink(None, srcSystem=245, srcComponent=190)
        fake.send(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), other_gcs)  # QGC
        fake.send(mavlink2.MAVLink_heartbeat_message(30, 8, 0, 0, 4, 3), camera)  # not compid 1
        fake.send(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), me)  # our own echo
        # telemetry from sysid 1's other component must not overwrite the autopilot's state
        companion = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
        fake.send(mavlink2.MAVLink_local_position_ned_message(1, 9.0, 9.0, 9.0, 0, 0, 0), companion)
        fake.send(mavlink2.MAVLink_local_position_ned_message(1, 1.0, 0.0, 0.0, 0, 0, 0))
        s = await v.wait_for(lambda s: s.local_position is not None, 2.0)
        assert s.local_position is not None and s.local_position.pos_ned_m == (1.0, 0.0, 0.0)
        assert set(conn.vehicles) == {1}
        assert conn.stats.foreign_messages == 3
        assert v.message_counts["LOCAL_POSITION_NED"] == 2

    run(with_vehicle(body))


# --------------------------------------------------------------------------------------------
# Bad input at the GCS port
# --------------------------------------------------------------------------------------------
def _frame(msg: Msg, sysid: int = 1) -> bytes:
    return MavlinkCodec(sysid, 1).encode(msg)


HB = mavlink2.MAVLink_heartbeat_message(2, 12, 29, 50593792, 3, 3)
JUNK = {
    "random": bytes(range(0, 256, 7)) * 3,
    "magic-then-nothing": b"\xfd",
    "truncated-frame": _frame(HB)[:-3],
    "bad-crc": _frame(HB)[:-1] + b"\x00",
    "oversized": os.urandom(8000),
    "length-lies": b"\xfd\xff\x00\x00\x00\x01\x01\x00\x00\x00garbage",
    "v1-garbage": b"\xfe\x05\x00\x01\x01\x00abc",
}


@pytest.mark.network
@pytest.mark.parametrize("junk", list(JUNK.values()), ids=list(JUNK))
def test_garbage_datagrams_are_counted_and_link_survives(junk: bytes) -> None:
    async def body(fake: FakeAutopilot, v: VehicleLink, conn: MavlinkConnection) -> None:
        bad_before = conn.stats.codec.rx_bad
        count = v.state.heartbeat_count
        for _ in range(3):
            fake.send_raw(junk)
        fake.heartbeat(custom_mode=Px4Mode.OFFBOARD.custom_mode)  # same socket: arrives after the junk
        s = await v.wait_for(lambda s: s.heartbeat_count > count, 2.0)
        assert s.mode is Px4Mode.OFFBOARD
        assert conn.stats.codec.rx_bad > bad_before
        assert conn.stats.handler_errors == 0 and set(conn.vehicles) == {1}
        assert (await v.arm()).result == 0

    run(with_vehicle(body))


@pytest.mark.network
def test_unknown_ids_and_mixed_datagrams() -> None:
    async def body(fake: FakeAutopilot, v: VehicleLink, conn: MavlinkConnection) -> None:
        event = bytes([0xFD, 4, 0, 0, 0, 1, 1]) + (410).to_bytes(3, "little") + b"\x00\x01\x02\x03\x00\x00"
        pos = _frame(mavlink2.MAVLink_local_position_ned_message(1, 5.0, 0.0, 0.0, 0, 0, 0))
        fake.send_raw(b"junk" + event + b"\x00" + pos)
        s = await v.wait_for(lambda s: s.local_position is not None, 2.0)
        assert s.local_position is not None and s.local_position.pos_ned_m[0] == 5.0
        assert conn.stats.codec.unknown_by_id == {410: 1}
        assert v.message_counts["UNKNOWN_410"] == 1

    run(with_vehicle(body))


# --------------------------------------------------------------------------------------------
# Operations
# --------------------------------------------------------------------------------------------
@pytest.mark.network
def test_takeoff_converts_height_above_home_to_amsl() -> None:
    async def body(fake: FakeAutopilot, v: VehicleLink, conn: MavlinkConnection) -> None:
        with pytest.raises(VehicleNotReady, match="HOME_POSITION"):
            await v.takeoff(10.0)
        await v.takeoff()
        assert math.isnan(fake.commands[-1].param7) and fake.commands[-1].command == 22
        fake.send(mavlink2.MAVLink_home_position_message(473977420, 85455940, 488000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0))
        await v.wait_for(lambda s: s.home is not None, 2.0)
        await v.takeoff(10.0)
        assert fake.commands[-1].param7 == pytest.approx(498.0)
        assert all(math.isnan(getattr(fake.commands[-1], f"param{i}")) for i in range(1, 7))

    run(with_vehicle(body))


@pytest.mark.network
def test_mode_commands_and_confirmation_by_heartbeat() -> None:
    async def body(fake: FakeAutopilot, v: VehicleLink, conn: MavlinkConnection) -> None:
        fake.heartbeat_on_mode_change = True
        await v.set_mode(Px4Mode.OFFBOARD, confirm_timeout_s=2.0)
        assert v.state.mode is Px4Mode.OFFBOARD
        cmd = fake.commands[-1]
        assert (cmd.command, cmd.param1, cmd.param2, cmd.param3) == (176, 1.0, 6.0, 0.0)
        await v.hold(confirm_timeout_s=2.0)
        assert (fake.commands[-1].param2, fake.commands[-1].param3) == (4.0, 3.0)
        await v.land()
        assert fake.commands[-1].command == 21 and math.isnan(fake.commands[-1].param4)
        await v.disarm(force=True)
        assert (fake.commands[-1].param1, fake.commands[-1].param2) == (0.0, 21196.0)
        fake.heartbeat_on_mode_change = False
        with pytest.raises(WaitTimeout, match="Return"):
            await v.return_to_launch(confirm_timeout_s=0.05)

    run(with_vehicle(body))


@pytest.mark.network
def test_message_interval_and_request_message() -> None:
    async def body(fake: FakeAutopilot, v: VehicleLink, conn: MavlinkConnection) -> None:
        await v.set_message_interval(32, 50.0)
        c = fake.commands[-1]
        assert (c.command, c.param1, c.param2) == (511, 32.0, 20000.0)
        assert all(math.isnan(x) for x in (c.param3, c.param4, c.param7))
        await v.set_message_interval(245, None)
        assert fake.commands[-1].param2 == 0.0
        await v.set_message_interval(245, 0)
        assert fake.commands[-1].param2 == -1.0
        with pytest.raises(ValueError):
            await v.set_message_interval(245, -3.0)
        fake.messages_on_request[242] = lambda: mavlink2.MAVLink_home_position_message(
            1, 2, 3000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0
        )
        home = await v.request_message(242, wait_s=2.0)
        assert home is not None and home.get_type() == "HOME_POSITION"
        assert fake.commands[-1].command == 512 and fake.commands[-1].param1 == 242.0
        with pytest.raises(WaitTimeout):
            await v.request_message(148, wait_s=0.05)

    run(with_vehicle(body))


@pytest.mark.network
def test_params_bytewise_get_set() -> None:
    async def body(fake: FakeAutopilot, v: VehicleLink, conn: MavlinkConnection) -> None:
        fake.params["MAV_SYS_ID"] = (encode_param_value(1, INT32), INT32)
        fake.params["MIS_TAKEOFF_ALT"] = (encode_param_value(2.5, REAL32), REAL32)
        fake.params["WEIRD_INT"] = (encode_param_value(0, INT32), INT32)
        p = await v.param_get("MAV_SYS_ID")
        assert p.value == 1 and isinstance(p.value, int) and p.param_type == INT32 and p.count == 3
        assert (await v.param_get("MIS_TAKEOFF_ALT")).value == 2.5
        assert (await v.param_set("MIS_TAKEOFF_ALT", 5.0)).value == 5.0
        assert fake.params["MIS_TAKEOFF_ALT"] == (struct.pack("<f", 5.0), REAL32)
        assert (await v.param_set("WEIRD_INT", 0x7F800001)).value == 0x7F800001  # a NaN bit pattern
        assert (await v.param_get("WEIRD_INT")).value == 0x7F800001
        with pytest.raises(ParamTimeout):
            await v.param_get("NO_SUCH", timeout_s=0.02, retries=1)

    run(with_vehicle(body))


@pytest.mark.network
def test_param_set_reports_a_value_the_vehicle_kept() -> None:
    async def body(fake: FakeAutopilot, v: VehicleLink, conn: MavlinkConnection) -> None:
        fake.params["COM_OF_LOSS_T"] = (encode_param_value(1.0, REAL32), REAL32)
        original = fake._handle

        def stubborn(msg: Msg) -> None:  # echoes the old value, like a rejected set
            if msg.get_type() == "PARAM_SET":
                fake.send_param(msg.param_id)
                return
            original(msg)

        fake._handle = stubborn  # type: ignore[method-assign]
        with pytest.raises(ParamError, match=r"kept 1\.0"):
            await v.param_set("COM_OF_LOSS_T", 3.0, timeout_s=0.03, retries=1)

    run(with_vehicle(body))


# --------------------------------------------------------------------------------------------
# Offboard setpoints
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("setpoint", "mask"),
    [
        (LocalNedSetpoint(vel_ned_m_s=(1.0, 0.0, 0.0), acc_ned_m_s2=(0.5, 0.0, 0.0), yaw_rad=0.0), 2055),
        (
            LocalNedSetpoint(
                pos_ned_m=(None, None, -10.0), vel_ned_m_s=(1.0, 2.0, None), acc_ned_m_s2=(0.1, 0.2, None), yaw_rad=0.0
            ),
            2339,
        ),
        (LocalNedSetpoint(vel_ned_m_s=(2.0, 0.0, 0.0)), 3527),
        (LocalNedSetpoint(vel_ned_m_s=(2.0, 0.0, 0.0), yaw_rad=0.0), 2503),
        (LocalNedSetpoint(pos_ned_m=(1.0, 2.0, -3.0), yaw_rad=0.0), 2552),
        (LocalNedSetpoint(acc_ned_m_s2=(0.0, 0.0, 0.0), yaw_rad=0.0), 2111),
    ],
    ids=["vel+acc", "xy-vel-acc+z-pos", "vel-only-yaw-free", "mavsdk-velocity-ned", "position", "acc-only"],
)
def test_setpoint_type_masks(setpoint: LocalNedSetpoint, mask: int) -> None:
    assert setpoint.type_mask == mask


@pytest.mark.parametrize(
    "kwargs",
    [
        {"vel_ned_m_s": (math.nan, 0.0, 0.0)},
        {"vel_ned_m_s": (math.inf, 0.0, 0.0)},
        {"pos_ned_m": (None, None, -math.inf)},
        {"vel_ned_m_s": (0.0, 0.0, 0.0), "yaw_rad": math.nan},
    ],
    ids=["nan", "inf", "inf-z", "nan-yaw"],
)
def test_non_finite_setpoints_are_built_but_never_sent(kwargs: dict[str, Any]) -> None:
    """Bad numbers are data (computed in flight): building the setpoint must not raise, sending it must."""
    sp = LocalNedSetpoint(**kwargs)
    assert not sp.finite and sp.problem is not None and "finite" in sp.problem

    async def body(fake: FakeAutopilot, v: VehicleLink, conn: MavlinkConnection) -> None:
        sent = conn.stats.codec.tx_messages
        with pytest.raises(ValueError, match="not sent"):
            v.send_setpoint(sp)
        assert conn.stats.codec.tx_messages == sent

    run(with_vehicle(body))


@pytest.mark.parametrize(
    "kwargs",
    [{"yaw_rad": 0.0}, {"vel_ned_m_s": (None, None, None)}, {"vel_ned_m_s": (0.0, 0.0)}],
    ids=["no-axis", "all-none", "two-components"],
)
def test_malformed_setpoints_rejected(kwargs: dict[str, Any]) -> None:
    with pytest.raises(ValueError):
        LocalNedSetpoint(**kwargs)


@pytest.mark.network
def test_setpoint_stream_refuses_non_finite_setpoints_and_holds() -> None:
    """A NaN from upstream (a control law fed bad data) never reaches the wire nor raises: the
    stream sends the hold of the last good setpoint (same z, zero x-y velocity) and counts it."""

    async def body(fake: FakeAutopilot, v: VehicleLink, conn: MavlinkConnection) -> None:
        def setpoints() -> list[Msg]:
            return [m for m in fake.received if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]

        async with v.setpoint_stream(rate_hz=50.0, max_age_s=0.5) as stream:
            good = LocalNedSetpoint(pos_ned_m=(None, None, -7.0), vel_ned_m_s=(2.0, 1.0, None),
                                    acc_ned_m_s2=(0.0, 0.0, None))
            stream.update(good)
            await fake.wait_for(lambda: any(m.vx == 2.0 for m in setpoints()))
            for _ in range(5):
                stream.update(LocalNedSetpoint(pos_ned_m=(None, None, -7.0), vel_ned_m_s=(math.nan, 1.0, None),
                                               acc_ned_m_s2=(0.0, math.inf, None)))
            assert stream.refused_count == 5 and stream.latest is not None and stream.latest.finite
            n = len(setpoints())
            await fake.wait_for(lambda: len(setpoints()) >= n + 3)
            after = setpoints()[n - 1:]
            assert all(math.isfinite(x) for m in setpoints() for x in (m.x, m.y, m.z, m.vx, m.vy, m.vz,
                                                                        m.afx, m.afy, m.afz))
            assert all((m.vx, m.vy, m.z) == (0.0, 0.0, -7.0) for m in after[1:]), [(m.vx, m.z) for m in after]
            stream.update(good)  # good numbers again: live again
            await fake.wait_for(lambda: setpoints()[-1].vx == 2.0)
            assert stream.refused_count == 5

    run(with_vehicle(body))


@pytest.mark.network
def test_setpoint_on_the_wire() -> None:
    async def body(fake: FakeAutopilot, v: VehicleLink, conn: MavlinkConnection) -> None:
        mask = v.send_setpoint_local_ned(
            pos_ned_m=(None, None, -10.0), vel_ned_m_s=(1.0, 2.0, None), acc_ned_m_s2=(0.1, 0.2, None), yaw_rad=0.0
        )
        m = await fake.wait_message(lambda m: m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")
        assert mask == m.type_mask == 2339
        assert (m.target_system, m.target_component, m.coordinate_frame) == (1, 1, 1)
        assert (m.z, m.vx, m.vy) == (-10.0, 1.0, 2.0) and m.afx == pytest.approx(0.1)

    run(with_vehicle(body))


@pytest.mark.network
def test_setpoint_stream_holds_instead_of_repeating_stale_setpoints() -> None:
    async def body(fake: FakeAutopilot, v: VehicleLink, conn: MavlinkConnection) -> None:
        def setpoints() -> list[Msg]:
            return [m for m in fake.received if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]

        async with v.setpoint_stream(rate_hz=50.0, max_age_s=0.06) as stream:
            # before any update: zero-velocity hold
            await fake.wait_for(lambda: len(setpoints()) >= 1)
            first = setpoints()[0]
            assert (first.vx, first.vy, first.vz) == (0.0, 0.0, 0.0) and first.type_mask & 0x7 == 0x7
            sp = LocalNedSetpoint(
                pos_ned_m=(None, None, -10.0), vel_ned_m_s=(1.5, 0.0, None), acc_ned_m_s2=(0.0, 0.0, None), yaw_rad=0.0
            )
            stream.update(sp)
            assert not stream.holding
            # the stream keeps it alive while fresh, then holds: zero x-y velocity, same z, same yaw
            await fake.wait_for(lambda: any(m.vx == 1.5 for m in setpoints()[1:]) and setpoints()[-1].vx == 0.0)
            last = setpoints()[-1]
            assert (last.type_mask, last.z, last.vy) == (2339, -10.0, 0.0)
            assert stream.holding and stream.hold_count >= 1
        await fake.wait_for(lambda: not stream.running)
        n = len(setpoints())
        assert not stream.running and n == len(setpoints())

    run(with_vehicle(body))


# --------------------------------------------------------------------------------------------
# Other transports
# --------------------------------------------------------------------------------------------
@pytest.mark.network
def test_udpout_reaches_a_fixed_peer() -> None:
    async def scenario() -> None:
        fake = await FakeAutopilot.start(sysid=1)
        host, port = fake.address[:2]
        async with MavlinkConnection(f"udpout://{host}:{port}", heartbeat_hz=50.0) as conn:
            await fake.wait_for(lambda: fake.peer is not None)  # learned from the GCS heartbeat
            fake.heartbeat()
            v = await conn.wait_vehicle(1, timeout_s=2.0)
            assert (await v.arm()).result == 0
        fake.close()

    run(scenario())


@pytest.mark.network
def test_tcpout_and_peer_close() -> None:
    async def scenario() -> None:
        writers: list[asyncio.StreamWriter] = []
        connected = asyncio.Event()

        async def on_client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            writers.append(writer)
            connected.set()

        server = await asyncio.start_server(on_client, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        async with server, MavlinkConnection(f"tcpout://127.0.0.1:{port}") as conn:
            async with asyncio.timeout(2.0):
                await connected.wait()
            hb = MavlinkCodec(1, 1).encode(HB)
            writers[0].write(hb[:5])  # a frame split across TCP segments
            await writers[0].drain()
            writers[0].write(hb[5:])
            v = await conn.wait_vehicle(1, timeout_s=2.0)
            writers[0].close()
            with pytest.raises(LinkClosed):
                await v.wait_for(lambda s: False, 2.0)
            assert conn.closed and "transport closed" in conn.close_reason
            with pytest.raises(LinkClosed):
                await v.arm()

    run(scenario())


@pytest.mark.network
def test_tcpout_connection_refused_is_a_clear_error() -> None:
    async def scenario() -> None:
        server = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        server.close()
        await server.wait_closed()
        with pytest.raises(ConnectionError, match=f"tcpout://127.0.0.1:{port}"):
            async with MavlinkConnection(f"tcpout://127.0.0.1:{port}"):
                pass

    run(scenario())


@pytest.mark.parametrize("threaded", [False, True], ids=["fd-reader", "reader-thread"])
def test_serial_over_a_pty(threaded: bool) -> None:
    import tty

    async def scenario() -> None:
        master, slave = os.openpty()
        tty.setraw(master)
        loop = asyncio.get_running_loop()
        rx = MavlinkCodec()
        got: list[Msg] = []
        readable = asyncio.Event()

        def on_master() -> None:
            got.extend(rx.decode(os.read(master, 4096), datagram=False))
            readable.set()

        loop.add_reader(master, on_master)
        try:
            url = f"serial://{os.ttyname(slave)}:115200"
            async with MavlinkConnection(url, heartbeat_hz=50.0, serial_thread=threaded) as conn:
                os.write(master, MavlinkCodec(1, 1).encode(HB))
                v = await conn.wait_vehicle(1, timeout_s=2.0)
                assert v.state.mode is Px4Mode.AUTO_LOITER
                async with asyncio.timeout(2.0):
                    while not any(m.get_type() == "HEARTBEAT" for m in got):
                        readable.clear()
                        await readable.wait()
        finally:
            loop.remove_reader(master)
            os.close(master)
            os.close(slave)

    run(scenario())


def test_serial_missing_device_is_a_clear_error() -> None:
    async def scenario() -> None:
        with pytest.raises(ConnectionError, match="cannot open serial port"):
            async with MavlinkConnection("serial:///dev/does-not-exist:57600"):
                pass

    run(scenario())


@pytest.mark.network
def test_udpin_bind_conflict_is_a_clear_error() -> None:
    async def scenario() -> None:
        async with MavlinkConnection("udpin://127.0.0.1:0", heartbeat_hz=0) as first:
            port = first.local_address[1] if first.local_address else 0
            with pytest.raises(ConnectionError, match="cannot bind"):
                async with MavlinkConnection(f"udpin://127.0.0.1:{port}"):
                    pass

    run(scenario())


@pytest.mark.network
def test_body_exception_propagates_unwrapped_and_tasks_stop() -> None:
    async def scenario() -> None:
        with pytest.raises(KeyError, match="boom"):
            async with MavlinkConnection("udpin://127.0.0.1:0", name="boom-link"):
                raise KeyError("boom")
        assert not any(t.get_name().startswith("boom-link.") for t in asyncio.all_tasks())

    run(scenario())


@pytest.mark.network
def test_outgoing_signing() -> None:
    async def scenario() -> None:
        fake = await FakeAutopilot.start(sysid=1)
        # a signed link hears only a signing vehicle (tests/test_signing.py has the refusals)
        fake.mav.signing.secret_key = bytes(range(32))
        fake.mav.signing.sign_outgoing = True
        fake.mav.signing.timestamp = signing_timestamp_now()
        async with gcs_with([fake], signing_key=bytes(range(32))) as conn:
            await conn.vehicle(1).arm()
            [cmd] = fake.commands
            assert cmd.get_header().incompat_flags & 0x01  # MAVLINK_IFLAG_SIGNED
            assert conn.codec.signing_enabled

    run(scenario())


@pytest.mark.network
def test_udpout_resolves_localhost_to_ipv4() -> None:
    async def scenario() -> None:
        fake = await FakeAutopilot.start(sysid=1)
        async with MavlinkConnection(f"udpout://localhost:{fake.address[1]}", heartbeat_hz=50.0):
            await fake.wait_for(lambda: fake.peer is not None)
        fake.close()

    run(scenario())


@pytest.mark.network
def test_cancelling_the_owner_stops_everything() -> None:
    async def scenario() -> None:
        started = asyncio.Event()

        async def user() -> None:
            async with MavlinkConnection("udpin://127.0.0.1:0", name="cx") as conn:
                started.set()
                await conn.vehicle(1).wait_for(lambda s: False, 30.0)

        async with asyncio.TaskGroup() as tg:
            task = tg.create_task(user(), name="test.user")
            async with asyncio.timeout(2.0):
                await started.wait()
            task.cancel()
        assert task.cancelled()
        assert not any(t.get_name().startswith("cx.") for t in asyncio.all_tasks())

    run(scenario())
