"""Less of the vehicles' wire (swarmgcs/mavlink/rates.py): the stream rates asked for after the first
heartbeat, and frames nothing reads skipped undecoded (MavlinkCodec.decode(wanted=...)), over real
loopback UDP against a scripted autopilot."""

from __future__ import annotations

import asyncio
import logging
import math
import random
from typing import Any

import pytest

from swarmgcs.config import ConfigError, mission_from_dict
from swarmgcs.mavlink import MavlinkCodec, MavlinkConnection, VehicleLink, mavlink2
from swarmgcs.mavlink.keys import signing_timestamp_now
from swarmgcs.mavlink.rates import (
    STOPPED_STREAMS,
    USED_MESSAGE_IDS,
    message_ids,
    request_streams,
    stream_plan,
)

try:  # pytest's default rootdir import mode puts tests/ on sys.path
    from test_mavlink_commands import FAILED, FAST, FakeAutopilot, gcs_with, run, silent
except ImportError:  # pragma: no cover - package-style test layout
    from tests.test_mavlink_commands import FAILED, FAST, FakeAutopilot, gcs_with, run, silent

Msg = Any
m = mavlink2


def _pack(msg: Msg, sysid: int = 1, key: bytes | None = None, v1: bool = False) -> bytes:
    mav = (m.MAVLink(None, srcSystem=sysid, srcComponent=1))
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = signing_timestamp_now()
    if v1:
        from pymavlink.dialects.v10 import common as mavlink1

        mav1 = mavlink1.MAVLink(None, srcSystem=sysid, srcComponent=1)
        return bytes(mavlink1.MAVLink_heartbeat_message(2, 12, 29, 0, 3, 3).pack(mav1))
    return bytes(msg.pack(mav))


def _lpn(x: float = 1.0) -> Msg:
    # stamped 1 s per metre: a plausible track whatever order a test sends them in
    return m.MAVLink_local_position_ned_message(int(1000 * x), x, 2.0, -3.0, 0.1, 0.2, 0.3)


def _quat() -> Msg:
    return m.MAVLink_attitude_quaternion_message(10, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def _imu() -> Msg:
    return m.MAVLink_highres_imu_message(10, *([0.0] * 13), 0)


def _types(msgs: list[Msg]) -> list[str]:
    return [x.get_type() for x in msgs]


# --------------------------------------------------------------------------------------------
# The codec: skipping frames by the id in their header
# --------------------------------------------------------------------------------------------
def test_unwanted_frames_are_skipped_and_counted_wanted_ones_decoded() -> None:
    codec = MavlinkCodec()
    data = _pack(_quat()) + _pack(_lpn(4.0)) + _pack(_imu()) + _pack(_quat())
    out = codec.decode(data, wanted=USED_MESSAGE_IDS)
    assert _types(out) == ["LOCAL_POSITION_NED"] and out[0].x == pytest.approx(4.0)
    st = codec.stats
    assert st.skipped_by_id == {31: 2, 105: 1} and st.rx_skipped == 3
    assert st.rx_messages == 1 and st.rx_bad == 0
    only_unwanted = codec.decode(_pack(_quat()), wanted=USED_MESSAGE_IDS)
    assert only_unwanted == [] and codec.stats.rx_bad == 0


def test_skipping_keeps_every_check_on_what_is_decoded() -> None:
    codec = MavlinkCodec()
    bad_crc = bytearray(_pack(_lpn()))
    bad_crc[-1] ^= 0xFF
    assert codec.decode(bytes(bad_crc), wanted=USED_MESSAGE_IDS) == []
    assert codec.stats.rx_bad == 1  # a wanted frame still has its CRC checked
    # garbage in front: the rest of the datagram goes to pymavlink, which resyncs and counts it
    out = codec.decode(b"junk" + _pack(_lpn(7.0)), wanted=USED_MESSAGE_IDS)
    assert _types(out) == ["LOCAL_POSITION_NED"] and codec.stats.rx_bad == 2
    # an unwanted frame cut off at the end of the datagram is not skipped blind: counted truncated
    out = codec.decode(_pack(_lpn()) + _pack(_quat())[:-5], wanted=USED_MESSAGE_IDS)
    assert _types(out) == ["LOCAL_POSITION_NED"] and codec.stats.rx_bad == 3
    # an unknown incompatibility flag: not a frame this parser may skip; pymavlink decides
    odd = bytearray(_pack(_quat()))
    odd[2] = 0x02
    codec.decode(bytes(odd), wanted=USED_MESSAGE_IDS)
    assert codec.stats.rx_skipped == 0
    # MAVLink 1 frames are read by their header too
    out = codec.decode(_pack(None, v1=True), wanted=USED_MESSAGE_IDS)
    assert _types(out) == ["HEARTBEAT"]
    assert codec.decode(_pack(None, v1=True), wanted=frozenset()) == [] and codec.stats.skipped_by_id == {0: 1}


def test_signed_frames_are_skipped_by_their_full_length() -> None:
    key = bytes(range(32))
    codec = MavlinkCodec()
    codec.enable_signing(key, accept_unsigned=lambda _i: False)
    data = _pack(_quat(), key=key) + _pack(_lpn(2.5), key=key)
    out = codec.decode(data, wanted=USED_MESSAGE_IDS)
    assert _types(out) == ["LOCAL_POSITION_NED"] and out[0].x == pytest.approx(2.5)
    assert codec.stats.skipped_by_id == {31: 1} and codec.stats.rx_bad == 0
    # unsigned, wanted: refused as before
    assert codec.decode(_pack(_lpn()), wanted=USED_MESSAGE_IDS) == []
    assert codec.signing_rejected.get("unsigned") == 1


def test_skipping_decodes_exactly_what_full_decoding_keeps() -> None:
    """Any run of valid frames of mixed ids: the wanted decode is the full decode filtered."""
    rng = random.Random(17)
    makers = [_lpn, _quat, _imu, lambda: m.MAVLink_heartbeat_message(2, 12, 29, 0, 3, 3),
              lambda: m.MAVLink_attitude_message(5, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0),
              lambda: m.MAVLink_timesync_message(1, 2)]
    for _ in range(200):
        data = b"".join(_pack(rng.choice(makers)(), sysid=rng.randint(1, 3)) for _ in range(rng.randint(1, 6)))
        full = MavlinkCodec().decode(data)
        kept = MavlinkCodec().decode(data, wanted=USED_MESSAGE_IDS)
        want = [(x.get_type(), x.get_srcSystem()) for x in full if x.get_msgId() in USED_MESSAGE_IDS]
        assert [(x.get_type(), x.get_srcSystem()) for x in kept] == want


def test_stream_links_are_never_skipped() -> None:
    codec = MavlinkCodec()
    out = codec.decode(_pack(_quat()) + _pack(_lpn()), datagram=False, wanted=USED_MESSAGE_IDS)
    assert _types(out) == ["ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"] and codec.stats.rx_skipped == 0


# --------------------------------------------------------------------------------------------
# The plan and the config key
# --------------------------------------------------------------------------------------------
def test_stream_plan_asks_for_what_is_read_and_stops_the_rest() -> None:
    plan = dict(stream_plan(50.0))
    assert plan[m.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == 50.0  # one fresh position per control tick
    assert dict(stream_plan(400.0))[m.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == 250.0
    assert all(plan[i] == 0.0 for i in STOPPED_STREAMS)
    assert not set(STOPPED_STREAMS) & USED_MESSAGE_IDS
    assert all(hz > 0 for i, hz in plan.items() if i in USED_MESSAGE_IDS)
    assert m.MAVLINK_MSG_ID_HEARTBEAT not in plan  # PX4 fails SET_MESSAGE_INTERVAL for HEARTBEAT
    with pytest.raises(ValueError):
        stream_plan(math.nan)
    assert message_ids(["ATTITUDE_QUATERNION", "UNKNOWN_410"]) == frozenset({31, 410})
    assert message_ids(["NOT_A_MESSAGE"]) is None


def test_config_key_mavlink_streams() -> None:
    assert mission_from_dict({"name": "x"}).mavlink.streams == "used"
    assert mission_from_dict({"name": "x", "mavlink": {"streams": "all"}}).mavlink.streams == "all"
    with pytest.raises(ConfigError, match=r"m\.toml: mavlink\.streams: .*'used' or 'all'"):
        mission_from_dict({"name": "x", "mavlink": {"streams": "some"}}, "m.toml")
    with pytest.raises(ConfigError, match=r"mavlink\.rate_hz: unknown key"):
        mission_from_dict({"name": "x", "mavlink": {"rate_hz": 5}}, "m.toml")


# --------------------------------------------------------------------------------------------
# On a connection
# --------------------------------------------------------------------------------------------
def _intervals(fake: FakeAutopilot) -> dict[int, float]:
    return {int(c.param1): float(c.param2) for c in fake.commands if c.command == 511}


@pytest.mark.network
def test_streams_asked_after_the_first_heartbeat_and_unused_frames_skipped() -> None:
    async def scenario() -> None:
        fake = await FakeAutopilot.start(sysid=1)
        plan = stream_plan(50.0)
        async with gcs_with([fake], stream_plan=plan, skip_unused=True) as conn:
            v = conn.vehicle(1)
            async with asyncio.timeout(5.0):
                await v.streams_done.wait()
            assert v.stream_rates == {i: "ACCEPTED" for i, _ in plan}
            sent = _intervals(fake)
            assert sent[32] == 20000.0 and sent[30] == 200000.0  # µs of vehicle time
            assert all(sent[i] == -1.0 for i in STOPPED_STREAMS)
            assert all(math.isnan(c.param3) and math.isnan(c.param7) for c in fake.commands if c.command == 511)
            # PX4 goes on sending what it was told to stop until it acts: skipped, not decoded
            fake.send_raw(_pack(_quat()) + _pack(_lpn(6.0)))
            s = await v.wait_for(lambda s: s.local_position is not None, 2.0)
            assert s.local_position is not None and s.local_position.pos_ned_m[0] == 6.0
            assert conn.stats.codec.skipped_by_id == {31: 1}
            assert "ATTITUDE_QUATERNION" not in v.message_counts
            # a subscription decodes its types while it lasts
            with v.subscribe({"ATTITUDE_QUATERNION"}) as sub:
                fake.send_raw(_pack(_quat()))
                got = await sub.get(timeout_s=2.0)
                assert got.get_type() == "ATTITUDE_QUATERNION"
            fake.send_raw(_pack(_quat()) + _pack(_lpn(6.5)))
            await v.wait_for(lambda s: s.local_position is not None and s.local_position.pos_ned_m[0] == 6.5, 2.0)
            assert conn.stats.codec.skipped_by_id == {31: 2}

    run(scenario())


@pytest.mark.network
def test_refused_streams_are_logged_once_and_the_link_goes_on(caplog: pytest.LogCaptureFixture) -> None:
    unknown = {m.MAVLINK_MSG_ID_OPEN_DRONE_ID_LOCATION, m.MAVLINK_MSG_ID_VIBRATION}

    def px4_like(fake: FakeAutopilot, cmd: Msg) -> None:
        fake.ack(cmd, FAILED if int(cmd.param1) in unknown else 0)

    async def scenario() -> None:
        fake = await FakeAutopilot.start(sysid=1)
        fake.script[511] = [px4_like]
        async with gcs_with([fake], stream_plan=stream_plan(50.0), skip_unused=True) as conn:
            v = conn.vehicle(1)
            async with asyncio.timeout(5.0):
                await v.streams_done.wait()
            assert v.stream_rates is not None
            assert {i for i, r in v.stream_rates.items() if r != "ACCEPTED"} == unknown
            assert len(v.stream_rates) == len(stream_plan(50.0))  # the refusals did not stop the rest
            assert (await v.arm()).result == 0

    with caplog.at_level(logging.INFO, logger="swarmgcs.mavlink.link"):
        run(scenario())
    lines = [r.getMessage() for r in caplog.records if "stream rates" in r.getMessage()]
    assert len(lines) == 1 and "OPEN_DRONE_ID_LOCATION: FAILED" in lines[0] and "VIBRATION: FAILED" in lines[0]


@pytest.mark.network
def test_a_vehicle_that_never_answers_is_given_up_on_bounded() -> None:
    async def scenario() -> None:
        fake = await FakeAutopilot.start(sysid=1)
        fake.script[511] = [silent()]
        async with gcs_with([fake]) as conn:
            v: VehicleLink = conn.vehicle(1)
            results = await request_streams(v, stream_plan(50.0), policy=FAST)
            assert list(results.values()) == ["no ACK", "no ACK"]  # two unanswered, then it stops
            assert len([c for c in fake.commands if c.command == 511]) == 2 * (FAST.retries + 1)

    run(scenario())


@pytest.mark.network
def test_without_a_plan_nothing_is_asked_and_everything_decoded() -> None:
    async def scenario() -> None:
        fake = await FakeAutopilot.start(sysid=1)
        async with gcs_with([fake]) as conn:
            v = conn.vehicle(1)
            fake.send_raw(_pack(_quat()) + _pack(_lpn(3.0)))
            await v.wait_for(lambda s: s.local_position is not None, 2.0)
            assert v.message_counts["ATTITUDE_QUATERNION"] == 1 and conn.stats.codec.rx_skipped == 0
            assert v.stream_rates is None and not _intervals(fake)

    run(scenario())


def test_connection_rejects_nothing_new() -> None:
    # the constructor's defaults keep the library's behaviour (the ground station opts in)
    conn = MavlinkConnection("udpin://127.0.0.1:0")
    assert conn.stream_plan is None and conn._wanted is None


# --------------------------------------------------------------------------------------------
# The receive wait (Transport.recv_batch): one shared wake-up timer, still bounded
# --------------------------------------------------------------------------------------------
def test_recv_batch_waits_are_bounded_and_woken_by_data_and_close() -> None:
    from swarmgcs.mavlink.transport import Transport, TransportClosed
    from swarmgcs.mavlink.urls import parse_url

    class QueueOnly(Transport):
        def send(self, data: bytes, addr: Any = None) -> bool:
            return True

        async def aclose(self) -> None:
            self._mark_closed("closed")

    async def scenario() -> None:
        loop = asyncio.get_running_loop()
        t = QueueOnly(parse_url("udpin://127.0.0.1:1"))
        # nothing came: [] (the test's own deadline, run(), catches a wait that would not end)
        assert await t.recv_batch(8, timeout_s=0.05) == []
        # a long wait after a short one is still woken by data at once
        loop.call_soon(t._feed, b"a", None)
        assert await t.recv_batch(8, timeout_s=30.0) == [(b"a", None)]
        # a shorter wait than the pending timer's gets its own, earlier one
        assert await t.recv_batch(8, timeout_s=0.01) == []
        waiter = asyncio.create_task(t.recv_batch(8, timeout_s=30.0))
        await asyncio.sleep(0)
        await t.aclose()  # close wakes a waiter: it raises, never hangs
        with pytest.raises(TransportClosed):
            await waiter
        assert t._wake is None

    run(scenario())
