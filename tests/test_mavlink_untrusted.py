"""Untrusted input at one MavlinkConnection (real UDP on loopback, scripted autopilots):
pinned vehicle addresses, phantom sysids, the plausibility gate in the receive path.

A "forger" is a second socket that puts a real vehicle's sysid in its frames.
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

import pytest

from swarmgcs.mavlink import LocalNedSetpoint, MavlinkConnection, Px4Mode, mavlink2

try:  # pytest's default rootdir import mode puts tests/ on sys.path
    from test_mavlink_commands import FakeAutopilot, gcs_with, run
except ImportError:  # pragma: no cover - package-style test layout
    from tests.test_mavlink_commands import FakeAutopilot, gcs_with, run

pytestmark = pytest.mark.network
Msg = Any
POSCTL_ARMED = (157, Px4Mode.POSCTL.custom_mode)


def _types(fake: FakeAutopilot, mtype: str) -> list[Msg]:
    return [m for m in fake.received if m.get_type() == mtype]


def test_frames_with_a_vehicles_sysid_from_another_address_are_dropped_and_counted() -> None:
    """Forged HEARTBEAT (POSCTL armed, then disarmed), LOCAL_POSITION_NED 500 m away and a
    COMMAND_ACK, from another port: the vehicle's state does not move, each source is one event,
    and commands, setpoints and GCS heartbeats go to the real vehicle only."""

    async def scenario() -> None:
        events: list[tuple[str, int, dict[str, Any]]] = []
        real = await FakeAutopilot.start(sysid=1)
        async with gcs_with([real], heartbeat_hz=50.0, sysids=[1],
                            on_event=lambda k, s, d: events.append((k, s, d))) as conn:
            v = conn.vehicle(1)
            real.send(mavlink2.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -5.0, 0.0, 0.0, 0.0))
            await v.wait_for(lambda s: s.local_position is not None, 2.0)
            forger = await FakeAutopilot.start(sysid=1, peer=conn.local_address)
            for _ in range(5):
                forger.heartbeat(base_mode=POSCTL_ARMED[0], custom_mode=POSCTL_ARMED[1], system_status=4)
                forger.heartbeat(base_mode=29, custom_mode=Px4Mode.AUTO_LAND.custom_mode)
                forger.send(mavlink2.MAVLink_local_position_ned_message(1020, 500.0, 0.0, -5.0, 0.0, 0.0, 0.0))
            # a forged ACK for the arm command must not complete it: the real vehicle's ACK does
            real.script[mavlink2.MAV_CMD_COMPONENT_ARM_DISARM] = [lambda f, m: None, lambda f, m: f.ack(m, 0)]
            arm = asyncio.ensure_future(v.arm())
            await real.wait_for(lambda: len(real.commands) >= 1)
            forger.send(mavlink2.MAVLink_command_ack_message(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 245, 190))
            # the same socket's frames are processed in order: once the real vehicle's next heartbeat
            # is seen, every forged frame sent before it has been handled
            count = v.state.heartbeat_count
            real.heartbeat()
            s = await v.wait_for(lambda s: s.heartbeat_count > count, 2.0)
            assert s.mode is Px4Mode.AUTO_LOITER and not s.armed
            assert s.local_position is not None and s.local_position.pos_ned_m == (1.0, 2.0, -5.0)
            await v.wait_for(lambda s: v.rejected["address"] >= 16, 2.0)
            assert v.rejected["address"] == 16
            assert v.address == real.address
            ack = await arm
            assert ack.result == 0 and len(real.commands) >= 2  # answered by the retry, not the forgery
            v.send_setpoint(LocalNedSetpoint(vel_ned_m_s=(1.0, 0.0, 0.0)))
            await real.wait_message(lambda m: m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")
            await real.wait_for(lambda: len(_types(real, "HEARTBEAT")) >= 3)
        assert [e for e in events if e[0] == "address_rejected"] == [
            ("address_rejected", 1, {"source": f"127.0.0.1:{forger.address[1]}",
                                     "pinned": f"127.0.0.1:{real.address[1]}", "message": "HEARTBEAT"})]
        assert not forger.received, [m.get_type() for m in forger.received]
        forger.close()

    run(scenario())


def test_address_hijack_at_high_rate_moves_nothing() -> None:
    """500 frames with vehicle 1's sysid from another port, while setpoints stream: all go to vehicle 1."""

    async def scenario() -> None:
        real = await FakeAutopilot.start(sysid=1)
        async with gcs_with([real], sysids=[1]) as conn:
            v = conn.vehicle(1)
            forger = await FakeAutopilot.start(sysid=1, peer=conn.local_address)
            async with v.setpoint_stream(rate_hz=100.0) as stream:
                stream.update(LocalNedSetpoint(vel_ned_m_s=(0.5, 0.0, 0.0)))
                for k in range(500):
                    forger.send(mavlink2.MAVLink_local_position_ned_message(k, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0))
                    if k % 50 == 0:
                        forger.heartbeat()
                        await asyncio.sleep(0)  # let the GCS receive while the stream runs
                await v.wait_for(lambda s: v.rejected["address"] >= 510, 3.0)
                n = len(_types(real, "SET_POSITION_TARGET_LOCAL_NED"))
                await real.wait_for(lambda: len(_types(real, "SET_POSITION_TARGET_LOCAL_NED")) >= n + 5)
            assert v.address == real.address
            assert v.state.local_position is None  # none of the forged positions became telemetry
        assert _types(forger, "SET_POSITION_TARGET_LOCAL_NED") == [] and forger.received == []
        forger.close()

    run(scenario())


def test_phantom_sysids_never_become_vehicles() -> None:
    """An autopilot heartbeat from a sysid that is not in the mission: counted, one event, no
    VehicleLink, no GCS heartbeat to its address, no way to command it."""

    async def scenario() -> None:
        events: list[tuple[str, int, dict[str, Any]]] = []
        real = await FakeAutopilot.start(sysid=1)
        async with gcs_with([real], heartbeat_hz=50.0, sysids=[1],
                            on_event=lambda k, s, d: events.append((k, s, d))) as conn:
            phantoms = [await FakeAutopilot.start(sysid=sid, peer=conn.local_address) for sid in (2, 7, 200)]
            for _ in range(3):
                for p in phantoms:
                    p.heartbeat()
            count = len(_types(real, "HEARTBEAT"))
            await real.wait_for(lambda: len(_types(real, "HEARTBEAT")) >= count + 5)
            await conn.vehicle(1).wait_for(lambda s: conn.rejected["phantom_sysid"] >= 9, 2.0)
            assert set(conn.vehicles) == {1} and conn.stats.rejected == {"phantom_sysid": 9}
            with pytest.raises(ValueError, match="not one of this connection's vehicles"):
                conn.vehicle(7)
            with pytest.raises(Exception, match="sysid 7"):
                await conn.wait_vehicle(7, timeout_s=0.1)
        assert sorted(e[1] for e in events if e[0] == "phantom_sysid") == [2, 7, 200]
        for p in phantoms:
            assert p.received == [], [m.get_type() for m in p.received]
            p.close()

    run(scenario())


def test_implausible_telemetry_from_the_vehicles_own_address_is_gated() -> None:
    """NaN, infinite and 500 m-jump positions from the vehicle's own socket: dropped (one event per
    episode), the last good sample is kept, and while only implausible positions come the vehicle's
    link stops being ok although its heartbeats are fresh; a good sample makes it ok again."""

    async def scenario() -> None:
        events: list[tuple[str, int, dict[str, Any]]] = []
        fake = await FakeAutopilot.start(sysid=1)
        async with gcs_with([fake], on_event=lambda k, s, d: events.append((k, s, d))) as conn:
            v = conn.vehicle(1)
            fake.send(mavlink2.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -5.0, 0.5, 0.0, 0.0))
            await v.wait_for(lambda s: s.local_position is not None, 2.0)
            bad = [(math.nan, 0.0, -5.0), (math.inf, 0.0, -5.0), (500.0, 0.0, -5.0)]
            t_ms = 1000
            for k in range(30):
                t_ms += 20
                fake.send(mavlink2.MAVLink_local_position_ned_message(t_ms, *bad[k % 3], 0.0, 0.0, 0.0))
            fake.send(mavlink2.MAVLink_local_position_ned_message(900, 1.0, 2.0, -5.0, 0.5, 0.0, 0.0))  # old stamp
            await v.wait_for(lambda s: sum(v.rejected.values()) >= 31, 2.0)
            assert dict(v.rejected) == {"LOCAL_POSITION_NED:non_finite": 20, "LOCAL_POSITION_NED:jump": 10,
                                        "LOCAL_POSITION_NED:time_backwards": 1}
            s = v.state
            assert s.local_position is not None and s.local_position.pos_ned_m == (1.0, 2.0, -5.0)
            assert s.implausible_since_s == s.local_position.rx_t_s
            # heartbeats keep coming, positions stay implausible: after 0.3 s the link is not ok
            async def keep_alive() -> None:
                while True:
                    fake.heartbeat()
                    fake.send(mavlink2.MAVLink_local_position_ned_message(t_ms + 20, math.nan, 0, 0, 0, 0, 0))
                    await asyncio.sleep(0.05)

            task = asyncio.ensure_future(keep_alive())
            try:
                s = await v.wait_for(lambda s: not s.link_ok(0.3), 3.0)
                assert s.heartbeat_age_s < 0.3 and s.implausible_age_s > 0.3
            finally:
                task.cancel()
            fake.send(mavlink2.MAVLink_local_position_ned_message(t_ms + 40, 1.5, 2.0, -5.0, 0.5, 0.0, 0.0))
            fake.heartbeat()
            s = await v.wait_for(lambda s: s.link_ok(0.3), 2.0)
            assert s.local_position is not None and s.local_position.pos_ned_m == (1.5, 2.0, -5.0)
        rejected = [e for e in events if e[0] == "telemetry_rejected"]
        # one event per (type, episode): the burst started with a NaN; later reasons within the
        # same episode are counted, not announced
        assert len(rejected) == 1 and rejected[0][2]["reason"] == "non_finite", rejected
        fake.close()

    run(scenario())


def test_signing_hook_refuses_address_moves_on_unsigned_links() -> None:
    async def scenario() -> None:
        fake = await FakeAutopilot.start(sysid=1)
        async with MavlinkConnection("udpin://127.0.0.1:0", heartbeat_hz=0.0) as conn:
            fake.peer = conn.local_address
            fake.heartbeat()
            v = await conn.wait_vehicle(1, timeout_s=2.0)
            hb = mavlink2.MAVLink_heartbeat_message(2, 12, 29, 0, 3, 3)
            assert not conn._address_change_allowed(v, hb, ("127.0.0.1", 1))
        fake.close()

    run(scenario())
