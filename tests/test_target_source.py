"""Target sources (swarmgcs/target_source.py, swarmgcs/target_mavlink.py) without a flight.

- ``[target] source`` resolution and its config errors (they name the key);
- the mission source's clock (still until the capture phase, then the trajectory);
- the MAVLink source fed decoded frames (sans-IO) and over real UDP by a pymavlink sender:
  GLOBAL_POSITION_INT / LOCAL_POSITION_NED of a vehicle, FOLLOW_TARGET as QGroundControl sends it,
  ADSB_VEHICLE by ICAO; hostile input (NaN, out of range, jumps, other sysids, another address,
  garbage bytes) dropped and counted; a silent sender goes stale;
- the preflight's words (SYS_STATUS decoded, homes too close);
- ``sitl-stub --ready-delay VEH:never`` parsing.
"""

from __future__ import annotations

import asyncio
import math
import socket
import tomllib
from typing import Any

import numpy as np
import pymap3d
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from swarmgcs.config import ConfigError, bundled_mission_dir, mission_from_dict
from swarmgcs.preflight import close_homes, sys_status_text, verdict_line
from swarmgcs.scenario.targets import target_state
from swarmgcs.target_mavlink import MavlinkTarget
from swarmgcs.target_source import MissionTarget, geofence_reason, resolve_source

ORIGIN = (47.397742, 8.545594, 488.0)


def _px4(**target: Any) -> dict[str, Any]:
    data = tomllib.loads((bundled_mission_dir() / "px4_sitl.toml").read_text())
    data["target"] = {**data["target"], **target}
    return data


def _mavlink_mission(**target: Any) -> Any:
    t = {"source": "mavlink", "url": "udpin://127.0.0.1:14560", "sysid": 200, **target}
    return mission_from_dict(_px4(**t))


# --------------------------------------------------------------------------------- config
def test_source_resolution() -> None:
    assert resolve_source(mission_from_dict(_px4())) == "mission"
    auto = _px4(source="auto")
    assert resolve_source(mission_from_dict(auto)) == "zenoh"  # [zenoh] connect: a tracker may publish
    auto.pop("zenoh")
    assert resolve_source(mission_from_dict(auto)) == "mission"  # nothing configured: the ground station runs it
    sim = _px4(source="auto")
    sim["sitl"] = {}
    sim.pop("vehicles")
    assert resolve_source(mission_from_dict(sim)) == "zenoh"  # the bundled simulator publishes it
    sens = _px4(source="sensing")
    with pytest.raises(ConfigError, match=r"target.source = 'sensing' but estimation.source = 'truth'"):
        resolve_source(mission_from_dict(sens))


@pytest.mark.parametrize(("target", "text"), [
    ({"source": "mavlink"}, r"target: source = 'mavlink' needs url"),
    ({"source": "mavlink", "url": "udpin://0.0.0.0:14560"}, r"target: .*needs sysid"),
    ({"source": "mavlink", "url": "http://x:1", "sysid": 3}, r"target: bad connection URL"),
    ({"source": "mavlink", "url": "udpin://0.0.0.0:14560", "message": "adsb"}, r"target: .*icao_address"),
    ({"source": "mission", "url": "udpin://0.0.0.0:14560"}, r"target: url, sysid and icao_address are for"),
    ({"source": "radar"}, r"target.source"),
    ({"clock": "later"}, r"target.clock"),
    ({"source": "mavlink", "url": "udpin://0.0.0.0:14560", "sysid": 256}, r"target.sysid"),
])
def test_target_config_errors_name_the_key(target: dict[str, Any], text: str) -> None:
    with pytest.raises(ConfigError, match=text):
        mission_from_dict(_px4(**target), "px4.toml")


# --------------------------------------------------------------------------- mission source
def test_mission_target_waits_for_the_capture_phase_then_flies_the_trajectory() -> None:
    m = mission_from_dict(_px4())
    clock = {"t": 100.0}
    t0: dict[str, float | None] = {"t": None}
    src = MissionTarget(m, lambda: clock["t"], lambda: t0["t"])
    p, v, _ = src.now()  # type: ignore[misc]
    np.testing.assert_allclose(p, target_state(m.target, 0.0)[0])
    np.testing.assert_allclose(v, 0.0)  # at rest until the capture phase
    clock["t"] = 130.0
    np.testing.assert_allclose(src.now()[0], target_state(m.target, 0.0)[0])  # type: ignore[index]
    t0["t"] = 130.0
    clock["t"] = 140.0
    p, v, _ = src.now()  # type: ignore[misc]
    ref = target_state(m.target, 10.0)
    np.testing.assert_allclose(p, ref[0])
    np.testing.assert_allclose(v, ref[1])
    assert math.isclose(float(np.linalg.norm(v)), 15.0 * 0.1)  # radius × omega
    tt = src.truth()
    assert tt.sender == "swarmgcs" and tt.t_s == 140.0
    assert "source \"mission\"" in src.describe()


def test_mission_target_clock_start() -> None:
    m = mission_from_dict(_px4(clock="start"))
    clock = {"t": 5.0}
    src = MissionTarget(m, lambda: clock["t"], lambda: None)
    clock["t"] = 25.0
    np.testing.assert_allclose(src.now()[0], target_state(m.target, 20.0)[0])  # type: ignore[index]


def test_geofence() -> None:
    m = mission_from_dict(_px4())
    assert geofence_reason(m, np.array([10.0, 0.0, 5.0])) is None
    assert "geofence_radius_m" in (geofence_reason(m, np.array([2000.0, 0.0, 5.0])) or "")
    assert "geofence_ceiling_m" in (geofence_reason(m, np.array([0.0, 0.0, 500.0])) or "")


# --------------------------------------------------------------------------- mavlink source
class _Sender:
    """Frames from one MAVLink system, decoded by the target's own codec (as on the wire)."""

    def __init__(self, src: MavlinkTarget, sysid: int = 200, compid: int = 1) -> None:
        self.src = src
        self.mav = mavlink2.MAVLink(None, sysid, compid)

    def send(self, msg: Any, addr: Any = ("127.0.0.1", 5000), rx_s: float = 0.0) -> None:
        for m in self.src.codec.decode(msg.pack(self.mav)):
            self.src.feed(m, addr, rx_s)


def _geo(e: float, n: float, u: float) -> tuple[int, int, int]:
    lat, lon, alt = pymap3d.enu2geodetic(e, n, u, *ORIGIN)
    return round(float(lat) * 1e7), round(float(lon) * 1e7), round(float(alt) * 1000)


def _gpi(t_ms: int, e: float, n: float, u: float, ve: float = 0.0, vn: float = 0.0) -> Any:
    lat, lon, alt = _geo(e, n, u)
    return mavlink2.MAVLink_global_position_int_message(t_ms, lat, lon, alt, round(u * 1000), round(vn * 100),
                                                        round(ve * 100), 0, 0)


def test_mavlink_position_tracked_and_velocity_filtered(monkeypatch: pytest.MonkeyPatch) -> None:
    src = MavlinkTarget(_mavlink_mission())
    tx = _Sender(src)
    now = {"t": 1000.0}
    monkeypatch.setattr("swarmgcs.target_mavlink.time.monotonic", lambda: now["t"])
    src._t0 = 1000.0
    for k in range(100):  # 10 s at 10 Hz, 1 m/s east
        now["t"] = 1000.0 + 0.1 * k
        tx.send(_gpi(100 * k, 0.1 * k, 20.0, 5.0, ve=1.0), rx_s=now["t"])
    p, v, a = src.now()  # type: ignore[misc]
    np.testing.assert_allclose(p, [9.9, 20.0, 5.0], atol=0.05)
    np.testing.assert_allclose(v, [1.0, 0.0, 0.0], atol=0.05)
    assert float(np.linalg.norm(a)) < 0.1
    assert src.accepted["GLOBAL_POSITION_INT"] == 100 and not src.rejected
    now["t"] += 2.0  # silent for longer than sensing.coast_s (1 s by default): stale
    assert src.now() is None
    assert "last sample" in src.missing()


def test_mavlink_local_position_through_the_targets_origin() -> None:
    src = MavlinkTarget(_mavlink_mission())
    tx = _Sender(src)
    lat, lon, alt = _geo(20.0, 20.0, 0.0)
    tx.send(mavlink2.MAVLink_local_position_ned_message(0, 1.0, 2.0, -5.0, 0, 0, 0), rx_s=0.0)
    assert not src.accepted  # no origin yet: not usable
    tx.send(mavlink2.MAVLink_gps_global_origin_message(lat, lon, alt, 0), rx_s=0.0)
    tx.send(mavlink2.MAVLink_local_position_ned_message(100, 1.0, 2.0, -5.0, 0, 0, 0), rx_s=0.1)
    assert src.accepted["LOCAL_POSITION_NED"] == 1
    np.testing.assert_allclose(src.filter.x[:3], [22.0, 21.0, 5.0], atol=0.01)  # type: ignore[index]


def test_mavlink_hostile_input_dropped_and_counted() -> None:
    events: list[tuple[str, dict[str, Any]]] = []
    src = MavlinkTarget(_mavlink_mission(), on_event=lambda k, v, d: events.append((k, d)))
    tx = _Sender(src)
    tx.send(_gpi(100, 0.0, 20.0, 5.0), rx_s=0.0)
    tx.send(_gpi(150, 200.0, 20.0, 5.0), rx_s=0.1)  # 200 m in 0.05 s
    tx.send(mavlink2.MAVLink_global_position_int_message(200, 95 * 10**7, 0, 488000, 0, 0, 0, 0, 0), rx_s=0.2)
    tx.send(_gpi(50, 0.0, 20.0, 5.0), rx_s=0.3)  # older than the last accepted
    _Sender(src, sysid=77).send(_gpi(300, 0.0, 20.0, 5.0), rx_s=0.3)  # another system
    tx.send(_gpi(300, 0.1, 20.0, 5.0), addr=("10.0.0.9", 1), rx_s=0.3)  # the sysid from elsewhere
    assert src.rejected == {"GLOBAL_POSITION_INT:jump": 1, "GLOBAL_POSITION_INT:out_of_range": 1,
                            "GLOBAL_POSITION_INT:time_backwards": 1, "GLOBAL_POSITION_INT:sysid": 1,
                            "GLOBAL_POSITION_INT:address": 1}
    assert src.accepted["GLOBAL_POSITION_INT"] == 1
    assert [k for k, _ in events] == ["target_rejected"]  # one event for the episode
    tx.send(_gpi(400, 0.1, 20.0, 5.0), rx_s=0.4)
    assert src.accepted["GLOBAL_POSITION_INT"] == 2
    before = src.codec.stats.rx_bad
    for m in src.codec.decode(b"\xfd\x09garbage-bytes\x00\x01" * 3):
        src.feed(m, ("127.0.0.1", 5000), 0.5)
    assert src.codec.stats.rx_bad > before
    line = verdict_line(*events[0][:1], -1, events[0][1])
    assert line is not None and "GLOBAL_POSITION_INT dropped (jump" in line


def _follow(t_ms: int, e: float, n: float, u: float, caps: int = 0x3, ve: float = 0.0,
            acc: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Any:
    lat, lon, alt_mm = _geo(e, n, u)
    return mavlink2.MAVLink_follow_target_message(t_ms, caps, lat, lon, alt_mm / 1000.0, [0.0, ve, 0.0],
                                                  list(acc), [1.0, 0.0, 0.0, 0.0], [0.0] * 3, [0.0] * 3, 0)


def test_follow_target_as_qgc_sends_it() -> None:
    src = MavlinkTarget(_mavlink_mission(message="follow_target", sysid=None))
    qgc = _Sender(src, sysid=255, compid=190)
    for k in range(20):
        qgc.send(_follow(1000 + 100 * k, 0.5 * k, 20.0, 5.0, ve=5.0), rx_s=0.1 * k)
    assert src.accepted["FOLLOW_TARGET"] == 20
    np.testing.assert_allclose(src.filter.x[:2], [9.5, 20.0], atol=0.1)  # type: ignore[index]
    qgc.send(_follow(3100, 10.0, 20.0, 5.0, caps=0x2), rx_s=2.1)  # no position bit
    qgc.send(_follow(3200, 10.0, 20.0, 5.0, acc=(math.nan, 0.0, 0.0)), rx_s=2.2)
    qgc.send(_follow(3300, 10.0, 20.0, 5.0, ve=math.inf), rx_s=2.3)
    qgc.send(_follow(3400, 10.0, 20.0, 5.0, ve=500.0), rx_s=2.4)
    assert src.rejected == {"FOLLOW_TARGET:no_position": 1, "FOLLOW_TARGET:non_finite": 2,
                            "FOLLOW_TARGET:out_of_range": 1}


def _adsb(icao: int, e: float, n: float, u: float, *, flags: int = 0x1 | 0x2 | 0x4 | 0x8, tslc: int = 0,
          heading_cdeg: int = 9000, hvel_cm_s: int = 200) -> Any:
    lat, lon, alt = _geo(e, n, u)
    return mavlink2.MAVLink_adsb_vehicle_message(icao, lat, lon, 1, alt, heading_cdeg, hvel_cm_s, 0, b"TGT1",
                                                 14, tslc, flags, 0)


def test_adsb_by_icao() -> None:
    src = MavlinkTarget(_mavlink_mission(message="adsb", sysid=None, icao_address=0xABCDEF))
    rx = _Sender(src, sysid=1, compid=156)
    for k in range(10):
        rx.send(_adsb(0xABCDEF, 0.2 * k, 20.0, 5.0), rx_s=0.1 * k)
        rx.send(_adsb(0x123456, 500.0, 500.0, 50.0), rx_s=0.1 * k)  # another aircraft
    assert src.accepted["ADSB_VEHICLE"] == 10 and src.other_aircraft == 10
    np.testing.assert_allclose(src.filter.x[3:5], [2.0, 0.0], atol=0.3)  # type: ignore[index]  # heading 90°: east
    rx.send(_adsb(0xABCDEF, 2.0, 20.0, 5.0, flags=0x4 | 0x8), rx_s=1.0)  # no position valid
    rx.send(_adsb(0xABCDEF, 2.0, 20.0, 5.0, tslc=200), rx_s=1.0)  # last heard 200 s ago
    rx.send(_adsb(0xABCDEF, 2.0, 20.0, 5.0, heading_cdeg=40000), rx_s=1.0)
    assert src.rejected == {"ADSB_VEHICLE:no_position": 1, "ADSB_VEHICLE:stale": 1, "ADSB_VEHICLE:out_of_range": 1}


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _until(pred: Any, timeout_s: float = 5.0) -> bool:
    """Poll the receive task's counters (no event to await there), bounded."""
    for _ in range(int(timeout_s / 0.02)):
        if pred():
            return True
        await asyncio.sleep(0.02)
    return bool(pred())


def test_follow_target_over_udp_from_pymavlink_goes_stale() -> None:
    """A pymavlink sender (mavutil, as a GCS would) on real UDP: tracked, garbage counted, then
    silence: the source says no target (the capture loop's hold)."""
    from pymavlink import mavutil

    port = _free_udp_port()
    mission = _mavlink_mission(message="follow_target", sysid=None, url=f"udpin://127.0.0.1:{port}")

    async def main() -> None:
        async with MavlinkTarget(mission) as src:
            task = asyncio.create_task(src.run())
            out = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
            try:
                for k in range(10):
                    out.mav.send(_follow(100 * k, 0.5 * k, 20.0, 5.0, ve=5.0))
                out.write(b"\xfe\x05\x00\x00not-mavlink")
                assert await _until(lambda: src.accepted["FOLLOW_TARGET"] == 10 and src.codec.stats.rx_bad >= 1)
                assert src.now() is not None
                assert await _until(lambda: src.now() is None)  # silent: stale after sensing.coast_s
                assert "last sample" in src.missing()
            finally:
                out.close()
                task.cancel()
                with pytest.raises(asyncio.CancelledError):
                    await task

    asyncio.run(main())


# ------------------------------------------------------------------------------ preflight
def test_sys_status_words() -> None:
    # the stub's (PX4's) masks before the estimate is ready: GPS enabled but unhealthy, RC missing
    txt = sys_status_text(0x300400F, 0x301400F | 0x20, 0x320883F & ~0x20)
    assert "GPS" in txt and "RC receiver" in txt and "pre-arm checks failing" in txt
    assert sys_status_text(0x300402F, 0x301402F, 0x1320C83F).endswith("pre-arm checks pass")


def test_close_homes() -> None:
    homes = {"uav0": np.array([0.0, 0.0, 0.0]), "uav1": np.array([1.0, 0.5, 0.0]), "uav2": np.array([9.0, 0, 0])}
    (a, b, d), = close_homes(homes)
    assert (a, b) == ("uav0", "uav1") and math.isclose(d, math.hypot(1.0, 0.5))


def test_stub_ready_delay_per_vehicle() -> None:
    from sitl_stub.cli import _ArgError, parse_ready_delays

    assert parse_ready_delays([], 3) == (11.0, {})
    assert parse_ready_delays(["2", "1:never"], 3) == (2.0, {1: math.inf})
    for bad in (["5:3"], ["x"], ["-1"], ["inf"]):
        with pytest.raises(_ArgError):
            parse_ready_delays(bad, 3)


class _State:
    """The VehicleState fields vehicle_problem reads."""

    def __init__(self, **kw: Any) -> None:
        from types import SimpleNamespace

        self.heartbeat = SimpleNamespace() if kw.get("heartbeat", True) else None
        self.heartbeat_age_s = 0.2
        self.local_position = kw.get("local_position")
        self.gps_origin = kw.get("gps_origin")
        self.home = None
        self.gps = kw.get("gps")
        self.sys_status = kw.get("sys_status")
        self.is_armable = kw.get("armable", False)
        self.has_3d_fix = self.gps is not None and self.gps.fix_type >= 3
        self.last_statustext = kw.get("text")
        self.t_s = 10.0

    def link_ok(self, max_age_s: float) -> bool:
        return self.heartbeat is not None


def test_vehicle_problem_says_what_is_missing() -> None:
    from types import SimpleNamespace

    from swarmgcs.mission import Phase
    from swarmgcs.preflight import vehicle_problem

    def vehicle(state: _State | None, phase: Phase = Phase.PREFLIGHT) -> Any:
        link = None if state is None else SimpleNamespace(state=state)
        other = SimpleNamespace(state=SimpleNamespace(heartbeat=object()))
        return SimpleNamespace(phase=phase, link=link, sysid=2, name="uav1",
                               conn=SimpleNamespace(vehicles={5: other}))

    url = "udpin://0.0.0.0:14541"
    assert vehicle_problem(vehicle(None, Phase.WAIT_LINK), url, 3.0) == \
        "no heartbeat from sysid 2 on udpin://0.0.0.0:14541 (heard sysid 5 there)"
    ss = SimpleNamespace(sensors_present=0x300400F, sensors_enabled=0x301400F, sensors_health=0x320883F)
    gps = SimpleNamespace(fix_type=1)
    txt = SimpleNamespace(text="Preflight Fail: No valid data from Accel", rx_t_s=9.0)
    why = vehicle_problem(vehicle(_State(local_position=object(), gps=gps, sys_status=ss, text=txt)), url, 3.0)
    assert why == ("heartbeat but no position: no EKF origin (GPS_GLOBAL_ORIGIN / HOME_POSITION), no 3D GPS fix "
                   "(fix_type 1); SYS_STATUS: unhealthy position control, RC receiver; pre-arm checks failing; "
                   "PX4 says 'Preflight Fail: No valid data from Accel'")
    ready = _State(local_position=object(), gps_origin=object(), gps=SimpleNamespace(fix_type=3), sys_status=ss)
    assert vehicle_problem(vehicle(ready), url, 3.0) == (
        "not armable: SYS_STATUS: unhealthy position control, RC receiver; pre-arm checks failing")
    ready.is_armable = True
    assert vehicle_problem(vehicle(ready), url, 3.0) is None
    assert vehicle_problem(vehicle(ready, Phase.CAPTURE), url, 3.0) is None
