"""MAVLink 2 signing in the ground station (docs/mavlink_boundary.md, "MAVLink signing").

Unit tests of the key file and the persistent timestamp; a MavlinkConnection against scripted
signing autopilots on real loopback UDP (forged unsigned and wrong-key frames from the vehicle's
own address, replays, a pin moved by a signed frame); and stub flights under the e2e lock (a
signed capture with forged and replayed frames from the vehicle's own address, and a ground station
with the wrong key).
"""

from __future__ import annotations

import asyncio
import os
import secrets
import stat
import threading
from pathlib import Path
from typing import Any

import pytest

from swarmgcs.config import ConfigError, mission_from_dict
from swarmgcs.mavlink import MavlinkConnection, Px4Mode, mavlink2
from swarmgcs.mavlink.codec import MavlinkCodec
from swarmgcs.mavlink.keys import KeyFileError, SigningTimestamp, new_key_file, read_key_file, signing_timestamp_now

try:  # pytest's default rootdir import mode puts tests/ on sys.path
    from gcs_e2e_util import bundled
    from test_mavlink_commands import FakeAutopilot, run
except ImportError:  # pragma: no cover - package-style test layout
    from tests.gcs_e2e_util import bundled
    from tests.test_mavlink_commands import FakeAutopilot, run

Msg = Any
POSCTL_ARMED = (157, Px4Mode.POSCTL.custom_mode)


# ------------------------------------------------------------------------------- key files
def test_new_key_file_is_32_random_bytes_mode_0600_and_never_overwritten(tmp_path: Path) -> None:
    p = new_key_file(tmp_path / "sub" / "k.key")
    assert stat.S_IMODE(p.stat().st_mode) == 0o600
    key, warning = read_key_file(p)
    assert len(key) == 32 and warning is None
    before = p.read_bytes()
    with pytest.raises(FileExistsError):
        new_key_file(p)
    assert p.read_bytes() == before
    assert read_key_file(new_key_file(tmp_path / "k2.key"))[0] != key


def test_key_file_errors_name_the_path_never_the_key(tmp_path: Path) -> None:
    with pytest.raises(KeyFileError, match="no such key file"):
        read_key_file(tmp_path / "missing.key")
    short = tmp_path / "short.key"
    short.write_bytes(b"\x01" * 31)
    with pytest.raises(KeyFileError, match="exactly 32 raw bytes, this one has 31"):
        read_key_file(short)
    hexfile = tmp_path / "hex.key"
    hexfile.write_text(secrets.token_hex(32))  # text hex is not the format: 64 bytes
    with pytest.raises(KeyFileError, match="has 64"):
        read_key_file(hexfile)
    with pytest.raises(KeyFileError, match="not a regular file"):
        read_key_file(tmp_path)
    shared = tmp_path / "shared.key"
    shared.write_bytes(secrets.token_bytes(32))
    os.chmod(shared, 0o644)
    _, warning = read_key_file(shared)
    assert warning is not None and "0644" in warning and "chmod 600" in warning


def _mission(**security: Any) -> dict[str, Any]:
    return {**bundled("quickstart"), "name": "signed", "security": security}


def test_security_table_is_checked_at_load_and_holds_no_key(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as err:
        mission_from_dict(_mission(mavlink_key_file=str(tmp_path / "none.key")), "m.toml")
    assert "security.mavlink_key_file" in str(err.value) and "none.key" in str(err.value)
    with pytest.raises(ConfigError, match=r"security\.mavlink_key_fil"):
        mission_from_dict(_mission(mavlink_key_fil="x"), "m.toml")
    key_path = new_key_file(tmp_path / "ok.key")
    key = key_path.read_bytes()
    m = mission_from_dict(_mission(mavlink_key_file=str(key_path)), "m.toml")
    assert m.security.mavlink_key_file == str(key_path)
    for text in (repr(m), str(m), m.model_dump_json()):
        assert key.hex() not in text and key.hex().upper() not in text
    # create_key: a missing file is made at first use by `swarmgcs start`, not an error at load
    m2 = mission_from_dict(_mission(mavlink_key_file=str(tmp_path / "later.key"), create_key=True), "m.toml")
    assert m2.security.create_key and not (tmp_path / "later.key").exists()


def test_per_vehicle_keys_are_checked_at_load_one_key_per_link(tmp_path: Path) -> None:
    from swarmgcs.config import vehicle_key_files

    fleet_key, k0, k1 = (new_key_file(tmp_path / f"{n}.key") for n in ("fleet", "uav0", "uav1"))
    q = bundled("quickstart")
    n = q["fleet"]["count"]

    def mission(vehicles: list[dict[str, Any]], **security: Any) -> dict[str, Any]:
        return {**q, "name": "per_vehicle", "vehicles": vehicles, "security": security}

    urls = [{"url": f"udpin://127.0.0.1:{15540 + i}", "sysid": i + 1} for i in range(n)]
    own = [dict(urls[0], mavlink_key_file=str(k0)), dict(urls[1], mavlink_key_file=str(k1)), *urls[2:]]
    m = mission_from_dict(mission(own, mavlink_key_file=str(fleet_key)), "m.toml")
    assert vehicle_key_files(m) == [str(k0), str(k1)] + [str(fleet_key)] * (n - 2)  # own key, else the fleet's
    m = mission_from_dict(mission(own), "m.toml")
    assert vehicle_key_files(m) == [str(k0), str(k1)] + [None] * (n - 2)  # the others unsigned
    # a missing or short key file: the error names the vehicle's key path and the file, never a key
    bad = [dict(urls[0], mavlink_key_file=str(tmp_path / "none.key")), *urls[1:]]
    with pytest.raises(ConfigError) as err:
        mission_from_dict(mission(bad), "m.toml")
    assert "m.toml: vehicles[0].mavlink_key_file: " in str(err.value) and "none.key: no such key file" in str(err.value)
    short = tmp_path / "short.key"
    short.write_bytes(b"\x07" * 16)
    with pytest.raises(ConfigError, match=r"vehicles\[1\]\.mavlink_key_file: .*short\.key: .*this one has 16"):
        mission_from_dict(mission([urls[0], dict(urls[1], mavlink_key_file=str(short)), *urls[2:]]), "m.toml")
    # created at first use with create_key: not an error at load
    later = [dict(urls[0], mavlink_key_file=str(tmp_path / "later.key")), *urls[1:]]
    m = mission_from_dict(mission(later, create_key=True), "m.toml")
    assert vehicle_key_files(m)[0] == str(tmp_path / "later.key")
    # two vehicles on one url are one link: one key
    shared = [dict(urls[0], mavlink_key_file=str(k0)), dict(urls[1], url=urls[0]["url"], mavlink_key_file=str(k1)),
              *urls[2:]]
    with pytest.raises(ConfigError, match=r"m\.toml: vehicles\[1\]\.mavlink_key_file: .*uav1\.key: vehicles\[0\] "
                                          r"shares url udpin://127\.0\.0\.1:15540 and signs with .*uav0\.key: "
                                          "one link signs with one key"):
        mission_from_dict(mission(shared), "m.toml")
    same = [dict(urls[0], mavlink_key_file=str(k0)), dict(urls[1], url=urls[0]["url"], mavlink_key_file=str(k0)),
            *urls[2:]]
    mission_from_dict(mission(same), "m.toml")  # the same key file: fine


def test_the_stub_signs_each_vehicle_with_its_key_from_the_mission(tmp_path: Path) -> None:
    from gcs_e2e_util import write_mission

    from sitl_stub.cli import build_config

    k0, fleet_key = new_key_file(tmp_path / "uav0.key"), new_key_file(tmp_path / "fleet.key")
    q = bundled("quickstart")
    n = q["fleet"]["count"]
    vehicles = [{"url": f"udpin://127.0.0.1:{15540 + i}", "sysid": i + 1} for i in range(n)]
    vehicles[0]["mavlink_key_file"] = str(k0)
    path = write_mission(tmp_path / "m.toml", {**q, "name": "stub_keys", "vehicles": vehicles},
                         security={"mavlink_key_file": str(fleet_key)})
    cfg, _ = build_config(["--mission", str(path)])
    assert cfg.signing_key == (k0.read_bytes(),) + (fleet_key.read_bytes(),) * (n - 1)
    cfg, _ = build_config(["--mission", str(path), "--signing-key", "ab" * 32])  # one key for all, given
    assert cfg.signing_key == bytes.fromhex("ab" * 32)


def test_the_stubs_fast_setpoint_path_checks_signatures_as_pymavlink_does() -> None:
    """sitl_stub decodes a lone SET_POSITION_TARGET_LOCAL_NED directly (no pymavlink parse); on a
    signed link only one signed with the key and not a replay, the rest left to pymavlink to refuse."""
    from sitl_stub.link import Link

    key = secrets.token_bytes(32)
    link = object.__new__(Link)  # only its codec state is used here
    link.mav = mavlink2.MAVLink(None, 1, 1)
    link.mav.robust_parsing = True  # as the stub's

    def spt(mav: Any, x: float) -> bytes:
        return bytes(mavlink2.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, 1, 0b110111111000, x, 2.0, -5.0, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav))

    gcs = _signer(key, sysid=255)
    unsigned = mavlink2.MAVLink(None, srcSystem=255, srcComponent=1)
    m = link._fast_setpoint(spt(unsigned, 1.0))  # a link without a key: unsigned is the normal case
    assert m is not None and m.x == 1.0 and not m._signed
    assert link._fast_setpoint(spt(gcs, 1.0)) is None  # signed frames on an unsigned link: pymavlink's
    s = link.mav.signing
    s.secret_key, s.sign_outgoing, s.timestamp = key, True, signing_timestamp_now()
    good = spt(gcs, 3.0)
    m = link._fast_setpoint(good)
    assert m is not None and m.x == 3.0 and m._signed and m.get_header().incompat_flags == 1
    assert link._fast_setpoint(good) is None  # replay
    assert link._fast_setpoint(spt(unsigned, 9.0)) is None
    assert link._fast_setpoint(spt(_signer(secrets.token_bytes(32), sysid=255), 9.0)) is None  # wrong key
    old = _signer(key, sysid=255, link_id=5, timestamp=signing_timestamp_now() - 120 * 100_000)
    assert link._fast_setpoint(spt(old, 9.0)) is None  # a new stream two minutes old
    m = link._fast_setpoint(spt(gcs, 4.0))
    assert m is not None and m.x == 4.0  # the genuine stream goes on
    # what the fast path refused, pymavlink refuses too (the stub's slow path)
    for frame in (good, spt(unsigned, 9.0)):
        parsed = link.mav.parse_buffer(frame) or []
        assert parsed and all(isinstance(x, mavlink2.MAVLink_bad_data) for x in parsed), parsed


def test_signing_timestamp_never_goes_back(tmp_path: Path) -> None:
    key_path = new_key_file(tmp_path / "k.key")
    stamp = SigningTimestamp(key_path)
    assert stamp.path == tmp_path / "k.key.timestamp" and stamp.stored() == 0
    now = signing_timestamp_now()
    t1 = stamp.start()
    assert t1 >= now and stamp.stored() == t1
    # a run that signed far ahead of the wall clock (or a clock set back): the next run starts after it
    future = now + 10 * 365 * 86400 * 100_000
    stamp.save(future)
    assert stamp.stored() == future
    assert SigningTimestamp(key_path).start() == future + 1
    stamp.save(now)  # an older value never replaces a later one
    assert stamp.stored() == future + 1
    stamp.path.write_text("garbage")
    assert stamp.stored() == 0 and stamp.start() >= now


# ------------------------------------------------------------------------------- the codec
def _signer(key: bytes, sysid: int = 1, link_id: int = 0, timestamp: int | None = None) -> Any:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    mav.signing.secret_key = key
    mav.signing.link_id = link_id
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = signing_timestamp_now() if timestamp is None else timestamp
    return mav


def _lp(t_ms: int, x: float = 1.0) -> Msg:
    return mavlink2.MAVLink_local_position_ned_message(t_ms, x, 2.0, -5.0, 0.0, 0.0, 0.0)


def test_codec_counts_each_refusal_and_a_forged_future_stamp_cannot_lock_out_the_vehicle() -> None:
    key = secrets.token_bytes(32)
    gcs = MavlinkCodec()
    gcs.enable_signing(key, accept_unsigned=lambda mid: mid == mavlink2.MAVLINK_MSG_ID_HEARTBEAT)
    vehicle = _signer(key)
    good = bytes(_lp(1).pack(vehicle))
    assert [m.get_type() for m in gcs.decode(good)] == ["LOCAL_POSITION_NED"]
    assert gcs.decode(good) == []  # the same frame again: a replay
    # a wrong-key frame stamped a year ahead on the vehicle's stream: refused, and the genuine
    # stream goes on (pymavlink alone would have moved the stream's timestamp before the hash check)
    forger = _signer(secrets.token_bytes(32), timestamp=signing_timestamp_now() + 365 * 86400 * 100_000)
    assert gcs.decode(bytes(_lp(2, 99.0).pack(forger))) == []
    unsigned = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    assert gcs.decode(bytes(_lp(3, 99.0).pack(unsigned))) == []
    hb = gcs.decode(bytes(mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(unsigned)))
    assert len(hb) == 1 and not hb[0].get_signed()  # tolerated as PX4 does, marked unsigned
    later = gcs.decode(bytes(_lp(4).pack(vehicle)))
    assert len(later) == 1 and later[0].get_signed() and later[0].x == 1.0
    assert gcs.signing_rejected == {"replay": 1, "bad_signature": 1, "unsigned": 1}
    assert gcs.signing_tolerated == {mavlink2.MAVLINK_MSG_ID_HEARTBEAT: 1}
    # outgoing: signed with the key, the link id, and a timestamp that only goes up
    gcs.enable_signing(key, link_id=7)
    rx = mavlink2.MAVLink(None)
    rx.signing.secret_key = key
    stamps = []
    for _ in range(3):
        frame = gcs.encode(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
        (m,) = rx.parse_buffer(frame)
        assert m.get_signed() and frame[-13] == 7
        stamps.append(int.from_bytes(frame[-12:-6], "little"))
    assert stamps == sorted(set(stamps))


# --------------------------------------------------------------------- one connection, loopback
class SigningAutopilot(FakeAutopilot):
    """A FakeAutopilot that signs every frame with ``key`` (as PX4 does once provisioned)."""

    @classmethod
    async def signing(cls, key: bytes, sysid: int = 1, peer: Any = None) -> SigningAutopilot:
        fake = await cls.start(sysid=sysid, peer=peer)
        s = fake.mav.signing
        s.secret_key, s.sign_outgoing, s.link_id, s.timestamp = key, True, 0, signing_timestamp_now()
        assert isinstance(fake, SigningAutopilot)
        return fake

    def frame(self, msg: Msg, mav: Any = None) -> bytes:
        m = mav or self.mav
        data = bytes(msg.pack(m))
        m.seq = (m.seq + 1) % 256
        return data


def test_a_signed_link_acts_only_on_frames_signed_with_the_key() -> None:
    """From the vehicle's own address: unsigned and wrong-key HEARTBEAT (POSCTL armed),
    LOCAL_POSITION_NED (500 m off) and COMMAND_ACK, and a replay of a genuine frame: none changes the
    vehicle's state or completes a command; every one is counted by reason."""
    key = secrets.token_bytes(32)

    async def scenario() -> None:
        real = await SigningAutopilot.signing(key)
        async with MavlinkConnection("udpin://127.0.0.1:0", heartbeat_hz=20.0, sysids=[1], signing_key=key,
                                     signing_link_id=3) as conn:
            real.peer = conn.local_address
            unsigned = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
            real.send_raw(bytes(mavlink2.MAVLink_heartbeat_message(2, 12, 29, 0, 3, 3).pack(unsigned)))
            with pytest.raises(Exception, match="no signed reply from sysid 1 .*only unsigned or wrongly signed"
                                                r".*does the vehicle have this key\? \(swarmgcs keys provision"):
                await conn.wait_vehicle(1, timeout_s=0.3)
            real.heartbeat()
            v = await conn.wait_vehicle(1, timeout_s=2.0)
            genuine = real.frame(_lp(1000))
            real.send_raw(genuine)
            await v.wait_for(lambda s: s.local_position is not None, 2.0)
            wrong = _signer(secrets.token_bytes(32))
            for mav in (unsigned, wrong):
                real.send_raw(bytes(mavlink2.MAVLink_heartbeat_message(2, 12, *POSCTL_ARMED, 4, 3).pack(mav)))
                real.send_raw(bytes(_lp(1020, 500.0).pack(mav)))
            real.send_raw(genuine)  # replayed: same stream, same timestamp
            # a forged ACK must not complete the arm command; the vehicle's signed one does
            real.script[mavlink2.MAV_CMD_COMPONENT_ARM_DISARM] = [lambda f, m: None, lambda f, m: f.ack(m, 0)]
            arm = asyncio.ensure_future(v.arm())
            await real.wait_for(lambda: len(real.commands) >= 1)
            for mav in (unsigned, wrong):
                real.send_raw(bytes(mavlink2.MAVLink_command_ack_message(
                    mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 245, 190).pack(mav)))
            count = v.state.heartbeat_count
            real.heartbeat()  # frames of one socket are handled in order
            s = await v.wait_for(lambda s: s.heartbeat_count > count, 2.0)
            assert s.mode is Px4Mode.AUTO_LOITER and not s.armed
            assert s.local_position is not None and s.local_position.pos_ned_m == (1.0, 2.0, -5.0)
            ack = await arm
            assert ack.result == 0 and len(real.commands) >= 2  # answered by the retry, not a forgery
            summary = conn.signing_summary()
            # the GCS's own frames are signed with the key, on its link id
            await real.wait_for(lambda: any(m.get_type() == "HEARTBEAT" for m in real.received))
            assert real.received and all(m.get_signed() and m.get_msgbuf()[-13] == 3 for m in real.received)
        assert summary["signed"] and summary["link_id"] == 3
        # wrong key: HEARTBEAT, LOCAL_POSITION_NED, COMMAND_ACK; unsigned: the LP and the ACK
        assert summary["rejected"] == {"bad_signature": 3, "replay": 1, "unsigned": 2}, summary
        assert summary["unsigned_dropped"] == {"HEARTBEAT": 3}, summary  # tolerated, never used
        assert summary["unsigned_used"] == 0
        assert v.rejected == {}  # nothing reached the plausibility gate or the pin
        real.close()

    run(scenario())


def test_only_a_signed_frame_moves_a_pinned_address() -> None:
    key = secrets.token_bytes(32)

    async def scenario() -> None:
        real = await SigningAutopilot.signing(key)
        async with MavlinkConnection("udpin://127.0.0.1:0", heartbeat_hz=0.0, sysids=[1], signing_key=key) as conn:
            real.peer = conn.local_address
            real.heartbeat()
            v = await conn.wait_vehicle(1, timeout_s=2.0)
            assert v.address == real.address
            # the same vehicle from a new port (DHCP, a roaming radio), still signing with its key
            moved = await SigningAutopilot.start(sysid=1, peer=conn.local_address)
            moved.mav = real.mav
            moved.send_raw(real.frame(_lp(2000, 3.0)))
            await v.wait_for(lambda s: s.local_position is not None and s.local_position.pos_ned_m[0] == 3.0, 2.0)
            assert v.address == moved.address
            moved.close()
        real.close()

    run(scenario())


# ----------------------------------------------------------------------------- stub flights
E2E_SPEED = float(os.environ.get("SWARMGCS_E2E_SPEED", "3"))
N_FLIGHT = 2
READY_DELAY_S = 2.0  # GPS fix 2 s after boot ([sitl] ready_delay_s), not PX4 SITL's 11 s: what is tested is in the air


def _flight_mission(name: str, offset: int, key_file: Path, **extra: Any) -> dict[str, Any]:
    q = bundled("quickstart_signed")
    return {**q, "name": name,
            "fleet": {**q["fleet"], "count": N_FLIGHT, "positions_enu_m": q["fleet"]["positions_enu_m"][:N_FLIGHT]},
            "control": {**q["control"], "settle_hold_s": 4.0, "duration_s": 40.0, "altitude_m": 3.0},
            "sitl": {"airframe": "f450", "speed": E2E_SPEED, "port_offset": offset, "ready_delay_s": READY_DELAY_S},
            "security": {"mavlink_key_file": str(key_file)}, **extra}


def _signing(summary: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {url: c["signing"] for url, c in summary["mavlink_rejected"]["connections"].items()}


@pytest.mark.e2e
@pytest.mark.network
def test_signed_flight_ignores_forged_and_replayed_frames_from_the_vehicles_own_address(tmp_path: Path) -> None:
    """quickstart_signed (2 vehicles): every link signed; during the capture a relay on vehicle 1's
    path injects unsigned and wrong-key HEARTBEAT (POSCTL armed) / LOCAL_POSITION_NED (500 m off) /
    COMMAND_ACK with its sysid, and replays its own signed frames: all refused and counted by reason,
    the capture succeeds, no unsigned frame is used."""
    from gcs_e2e_util import finish_run, gcs_with_truth, stub_ports, wait_ports_free, write_mission
    from test_hostile_mavlink import CorruptingRelay, _free_udp_port, _gcs_port

    offset, victim = 3750, 1
    key_file = new_key_file(tmp_path / "fleet.key")
    assert wait_ports_free(stub_ports(offset, N_FLIGHT), 120.0)
    gcs_port = _free_udp_port()
    relay = CorruptingRelay(_gcs_port(offset, victim), gcs_port, victim + 1)
    try:
        vehicles = [{"url": f"udpin://127.0.0.1:{gcs_port if i == victim else _gcs_port(offset, i)}", "sysid": i + 1}
                    for i in range(N_FLIGHT)]
        path = write_mission(tmp_path / "signed.toml", _flight_mission("signed_forged", offset, key_file,
                                                                         vehicles=vehicles))
        wrong = _signer(secrets.token_bytes(32), sysid=victim + 1)
        unsigned = mavlink2.MAVLink(None, srcSystem=victim + 1, srcComponent=1)
        rounds = 20
        with gcs_with_truth(path, tmp_path) as (ch, rec):
            line = r"^\[\s*[\d.]+ s\] " + " ".join(rf"uav{i}:CAPTURE" for i in range(N_FLIGHT)) + r"\s*$"
            assert ch.wait_line(line, 120.0), ch.tail()
            t_attack = max(v.t_s for v in rec.latest().values())
            replayed = 0
            pace = threading.Event()
            for _ in range(rounds):
                with relay.lock:
                    genuine = relay.last_lp
                assert genuine is not None and genuine.get_msgbuf()[2] & mavlink2.MAVLINK_IFLAG_SIGNED, (
                    "the relay saw no signed LOCAL_POSITION_NED")
                t = int(genuine.time_boot_ms) + 1
                for mav in (unsigned, wrong):
                    for msg in (mavlink2.MAVLink_heartbeat_message(2, 12, *POSCTL_ARMED, 4, 3),
                                _lp(t, 500.0),
                                mavlink2.MAVLink_command_ack_message(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
                                                                     0, 0, 0, 245, 190)):
                        relay.b.sendto(bytes(msg.pack(mav)), relay.gcs)
                relay.b.sendto(bytes(genuine.get_msgbuf()), relay.gcs)  # a replay of a frame already relayed
                replayed += 1
                pace.wait(0.05)  # a rate generator, not a synchronisation
            assert rec.wait_for(lambda lt: len(lt) == N_FLIGHT and lt[victim].t_s > t_attack + 2.0
                                and lt[victim].mode == "OFFBOARD" and lt[victim].armed, 10.0), rec.latest()
            r = finish_run(ch, tmp_path, 240.0)
            track = rec.of(victim)
    finally:
        relay.close()
    s = r.summary
    sig = _signing(s)
    ctx = f"exit {r.code}; {s['vehicles']}; signing {sig}; stderr {r.stderr[-5:]}"
    assert r.code == 0 and s["success"], ctx
    assert all(v["final_phase"] == "DONE" for v in s["vehicles"].values()), ctx
    during = [m for m in track if t_attack <= m.t_s <= t_attack + 3.0]
    assert during and all(m.mode == "OFFBOARD" and m.armed for m in during), ctx
    # every link signed, nothing unsigned used
    assert len(sig) == N_FLIGHT and all(c["signed"] and c["unsigned_used"] == 0 and c["verified_frames"] > 100
                                        for c in sig.values()), ctx
    victim_sig = sig[f"udpin://127.0.0.1:{gcs_port}"]
    other = sig[f"udpin://127.0.0.1:{_gcs_port(offset, 0)}"]
    assert other["rejected"] == {} and other["unsigned_dropped"] == {}, ctx  # no false alarm
    # wrong key: 3 per round; unsigned: LP + ACK per round (its HEARTBEAT is tolerated, then dropped)
    assert victim_sig["rejected"].get("bad_signature") == 3 * rounds, ctx
    assert victim_sig["rejected"].get("unsigned") == 2 * rounds, ctx
    assert victim_sig["rejected"].get("replay") == replayed, ctx
    assert victim_sig["unsigned_dropped"] == {"HEARTBEAT": 2 * rounds}, ctx
    assert s["mavlink_rejected"]["vehicles"][f"uav{victim}"]["rejected"] == {}, ctx  # none reached the gate
    print(f"signed flight: refused {victim_sig['rejected']}, tolerated-and-dropped {victim_sig['unsigned_dropped']}; "
          f"verified {[c['verified_frames'] for c in sig.values()]}; min s {s['min_ellipsoidal_distance']}")


@pytest.mark.e2e
@pytest.mark.network
def test_a_ground_station_with_the_wrong_key_flies_nothing(tmp_path: Path) -> None:
    """The vehicles sign with one key, the ground station has another: nothing arms or leaves the
    ground, one clear line per vehicle, exit 1."""
    from gcs_e2e_util import finish_run, gcs_with_truth, stub_ports, wait_ports_free, write_mission

    offset = 3800
    key_file = new_key_file(tmp_path / "gcs.key")
    vehicle_key = secrets.token_hex(32)
    assert wait_ports_free(stub_ports(offset, N_FLIGHT), 120.0)
    m = _flight_mission("signed_wrong_key", offset, key_file)
    m["sitl"]["signing_key_hex"] = vehicle_key  # the stub signs with this one, not the GCS's
    m["control"]["ready_timeout_s"] = 6.0
    path = write_mission(tmp_path / "wrong.toml", m)
    with gcs_with_truth(path, tmp_path) as (ch, rec):
        r = finish_run(ch, tmp_path, 120.0)
        truth = {i: rec.of(i) for i in range(N_FLIGHT)}
    s = r.summary
    ctx = f"exit {r.code}; {s['vehicles']}; stdout {r.stdout[-8:]}"
    assert r.code == 1 and not s["success"], ctx
    for i in range(N_FLIGHT):
        assert truth[i] and all(not t.armed and t.on_ground for t in truth[i]), (i, truth[i][-1:])
        assert s["vehicles"][f"uav{i}"]["final_phase"] == "FAILED", ctx
        lines = [ln for ln in r.stdout + r.stderr if ln.startswith(f"swarmgcs: uav{i} FAILED")]
        assert len(lines) == 1 and "no signed reply" in lines[0] and "does the vehicle have this key?" in lines[0] \
            and "swarmgcs keys provision" in lines[0], (lines, ctx)
    sig = _signing(s)
    assert all(c["signed"] and c["verified_frames"] == 0 and c["rejected"].get("bad_signature", 0) > 0
               for c in sig.values()), sig
    assert key_file.read_bytes().hex() not in "\n".join(r.stdout + r.stderr)
    print(f"wrong key: {[ln for ln in r.stdout + r.stderr if 'FAILED' in ln]}")


def test_keys_new_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from swarmgcs.cli import main

    p = tmp_path / "k.key"
    with pytest.raises(SystemExit) as ex:
        main(["keys", "new", str(p)])
    assert ex.value.code == 0 and stat.S_IMODE(p.stat().st_mode) == 0o600 and len(p.read_bytes()) == 32
    before = p.read_bytes()
    with pytest.raises(SystemExit) as ex:
        main(["keys", "new", str(p)])
    out = capsys.readouterr()
    assert ex.value.code == 2 and "not overwritten" in out.err and p.read_bytes() == before
    assert before.hex() not in out.out + out.err


def _provision(mission: Path, cwd: Path, *extra: str, timeout_s: float = 5.0, child: bool = False) -> Any:
    """``swarmgcs keys provision MISSION --timeout T EXTRA``: (returncode, stdout, stderr).

    In this process (``swarmgcs.cli.main`` with the same argv, its output captured): the same
    parser, command and exit status as the console script, without an interpreter start-up
    (seconds per call on a loaded 2-core machine) between the vehicle checks; ``child=True`` runs
    it as a child process, as a user types it."""
    import contextlib
    import io
    import subprocess

    from gcs_e2e_util import SWARMGCS

    argv = ["keys", "provision", str(mission), "--timeout", str(timeout_s), *extra]
    if child:
        return subprocess.run([*SWARMGCS, *argv], check=False, capture_output=True, text=True, timeout=120, cwd=cwd)
    from swarmgcs.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), pytest.raises(SystemExit) as ex:
        main(argv)
    return subprocess.CompletedProcess(argv, int(ex.value.code or 0), out.getvalue(), err.getvalue())


def _quickstart_n(name: str, offset: int, **control: Any) -> dict[str, Any]:
    q = bundled("quickstart")
    return {**q, "name": name,
            "fleet": {**q["fleet"], "count": N_FLIGHT, "positions_enu_m": q["fleet"]["positions_enu_m"][:N_FLIGHT]},
            "control": {**q["control"], **control},
            "sitl": {"airframe": "f450", "speed": 1.0, "port_offset": offset}}


@pytest.mark.e2e
@pytest.mark.network
def test_keys_provision_then_a_signed_flight_then_refused_while_armed(tmp_path: Path) -> None:
    """A stub without keys, a mission with a key per vehicle ([[vehicles]] mavlink_key_file):
    `swarmgcs keys provision` gives each vehicle its own key (each then answers signed with it; a
    second run finds nothing to do); `swarmgcs start` flies the mission signed and captures; mid-flight,
    with every vehicle armed and in OFFBOARD, a rotation to new keys (`--current-key` with the keys the
    vehicles hold, over the stub's GCS link) is refused for each vehicle, and a SETUP_SIGNING signed
    with the current key sent straight to the armed vehicle is ignored by the stub (as PX4 does): after
    the landing each vehicle still signs with its first key."""
    from gcs_e2e_util import (
        SWARMGCS,
        TruthRecorder,
        external_stub,
        finish_run,
        gcs_mission_for,
        started,
        stub_ports,
        wait_ports_free,
        write_mission,
    )

    offset = 3850
    keys = [new_key_file(tmp_path / f"uav{i}.key") for i in range(N_FLIGHT)]
    # a capture phase long enough for the mid-flight provisioning at speed 1 (in this process, 2 s
    # timeout: ~8 s for the two vehicles' checks), flown low (3 m: a shorter climb and landing)
    base = _quickstart_n("provision_flight", offset, settle_hold_s=10.0, duration_s=60.0, altitude_m=3.0)
    stub_mission = write_mission(tmp_path / "stub.toml", base)
    assert wait_ports_free(stub_ports(offset, N_FLIGHT), 120.0)

    vehicles = [{"url": f"udpin://127.0.0.1:{14540 + offset + i}", "sysid": i + 1, "mavlink_key_file": str(keys[i])}
                for i in range(N_FLIGHT)]

    with external_stub(stub_mission, offset, "--ready-delay", "1") as stub, \
            TruthRecorder(prefix=stub.prefix, connect=stub.zenoh_endpoint) as rec:
        gcs = gcs_mission_for(stub, tmp_path / "gcs.toml", base, N_FLIGHT, urls=vehicles)
        first = _provision(gcs, tmp_path, timeout_s=3.0, child=True)  # the console script, as a user runs it
        out = first.stdout.splitlines()
        assert first.returncode == 0, first.stdout + first.stderr
        for i in range(N_FLIGHT):  # each vehicle its own key, named by path
            assert out[i].startswith(f"uav{i} (sysid {i + 1}, ") and out[i].endswith(f"[{keys[i]}]"), out
            assert "ok: key set (signed heartbeat received)" in out[i], out
        again = _provision(gcs, tmp_path)
        assert again.returncode == 0 and again.stdout.count("already signs with this key") == N_FLIGHT, again.stdout
        secret = [k.read_bytes().hex() for k in keys]
        assert not any(h in first.stdout + first.stderr + again.stdout + again.stderr for h in secret)

        # the signed flight; mid-capture, key changes for armed vehicles
        new_key = new_key_file(tmp_path / "fleet.new.key")
        rotate = gcs_mission_for(stub, tmp_path / "rotate.toml", base, N_FLIGHT,  # the stub's GCS link: one port
                                 urls=[{"url": f"udpin://127.0.0.1:{14550 + offset}", "sysid": i + 1}
                                       for i in range(N_FLIGHT)], security={"mavlink_key_file": str(new_key)})
        with started([*SWARMGCS, "start", str(gcs), "--no-live"], cwd=tmp_path) as ch:
            line = r"^\[\s*[\d.]+ s\] " + " ".join(rf"uav{i}:CAPTURE" for i in range(N_FLIGHT)) + r"\s*$"
            assert ch.wait_line(line, 120.0), ch.tail()
            assert rec.wait_for(lambda lt: len(lt) == N_FLIGHT and all(v.armed and not v.on_ground
                                                                       for v in lt.values()), 10.0), rec.latest()
            t0 = max(v.t_s for v in rec.latest().values())
            refused = _provision(rotate, tmp_path, *(a for k in keys for a in ("--current-key", str(k))),
                                 timeout_s=2.0)
            # straight to vehicle 0's GCS-link port, signed with the key it holds: the stub ignores it too
            raw = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
            raw.signing.secret_key, raw.signing.sign_outgoing, raw.signing.link_id = keys[0].read_bytes(), True, 9
            raw.signing.timestamp = signing_timestamp_now()
            import socket

            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
                sock.sendto(bytes(mavlink2.MAVLink_setup_signing_message(1, 1, new_key.read_bytes(),
                                                                         signing_timestamp_now()).pack(raw)),
                            ("127.0.0.1", 18570 + offset))
            t1 = max(v.t_s for v in rec.latest().values())
            during = [m for i in range(N_FLIGHT) for m in rec.of(i) if t0 <= m.t_s <= t1]
            r = finish_run(ch, tmp_path, 240.0)
        lines = refused.stdout.splitlines()
        assert refused.returncode == 1, refused.stdout + refused.stderr
        for i in range(N_FLIGHT):
            assert lines[i].startswith(f"uav{i}") and "FAILED: armed: refused" in lines[i], lines
        assert during and all(m.armed and m.mode == "OFFBOARD" for m in during), during[-1:]
        s = r.summary
        ctx = f"exit {r.code}; {s['vehicles']}; stderr {r.stderr[-5:]}"
        assert r.code == 0 and s["success"], ctx
        sec = s["security"]["mavlink"]
        assert sec["signed_links"] == sec["links"] == N_FLIGHT and sec["unsigned_used"] == 0, sec
        assert sorted(sec["key_files"].values()) == sorted(str(k) for k in keys), sec
        assert all(c["signed"] and c["verified_frames"] > 100 for c in _signing(s).values()), _signing(s)
        assert not any(h in "\n".join(r.stdout + r.stderr) for h in secret)
        # landed and disarmed: each vehicle still holds its first key
        assert rec.wait_for(lambda lt: all(not v.armed and v.on_ground for v in lt.values()), 30.0), rec.latest()
        final = _provision(gcs, tmp_path, timeout_s=3.0)
        assert final.returncode == 0 and final.stdout.count("already signs with this key") == N_FLIGHT, final.stdout
    print(f"provision: {first.stdout.strip()} | mid-flight: {lines} | flight exit {r.code}")


@pytest.mark.e2e
@pytest.mark.network
def test_key_rotation_against_the_stub(tmp_path: Path) -> None:
    """Key rotation on the ground: vehicles hold the fleet's old key; `keys provision` of a mission naming
    the new key, with `--current-key OLD`, sends SETUP_SIGNING signed with the old key and each vehicle
    then signs with the new one; the old key is refused from then on (a ground station still holding it
    gets no signed reply), and without `--current-key` an unsigned SETUP_SIGNING cannot change a key."""
    from gcs_e2e_util import external_stub, gcs_mission_for, stub_ports, wait_ports_free, write_mission

    offset = 3900
    old, new = new_key_file(tmp_path / "fleet-2026.key"), new_key_file(tmp_path / "fleet-2027.key")
    base = _quickstart_n("rotation", offset)
    stub_mission = write_mission(tmp_path / "stub.toml", base)
    assert wait_ports_free(stub_ports(offset, N_FLIGHT), 120.0)
    with external_stub(stub_mission, offset) as stub:
        m_old = gcs_mission_for(stub, tmp_path / "old.toml", base, N_FLIGHT, security={"mavlink_key_file": str(old)})
        m_new = gcs_mission_for(stub, tmp_path / "new.toml", base, N_FLIGHT, security={"mavlink_key_file": str(new)})
        assert _provision(m_old, tmp_path, timeout_s=3.0).returncode == 0
        blocked = _provision(m_new, tmp_path, timeout_s=2.0)  # no --current-key: the vehicles keep the old key
        assert blocked.returncode == 1 and blocked.stdout.count("--current-key") == N_FLIGHT, blocked.stdout
        rotated = _provision(m_new, tmp_path, "--current-key", str(old), timeout_s=3.0)
        assert rotated.returncode == 0, rotated.stdout + rotated.stderr
        assert rotated.stdout.count("ok: rotated from the current key (signed heartbeat received)") == N_FLIGHT, \
            rotated.stdout
        assert _provision(m_new, tmp_path).stdout.count("already signs with this key") == N_FLIGHT
        gone = _provision(m_old, tmp_path, timeout_s=2.0)  # the old key is dead on every vehicle
        assert gone.returncode == 1 and gone.stdout.count("FAILED") == N_FLIGHT, gone.stdout
        assert _provision(m_new, tmp_path).stdout.count("already signs with this key") == N_FLIGHT
        text = "".join(p.stdout + p.stderr for p in (blocked, rotated, gone))
        assert old.read_bytes().hex() not in text and new.read_bytes().hex() not in text
    print(f"rotation: {rotated.stdout.strip()}")
