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


def _flight_mission(name: str, offset: int, key_file: Path, **extra: Any) -> dict[str, Any]:
    q = bundled("quickstart_signed")
    return {**q, "name": name,
            "fleet": {**q["fleet"], "count": N_FLIGHT, "positions_enu_m": q["fleet"]["positions_enu_m"][:N_FLIGHT]},
            "control": {**q["control"], "settle_hold_s": 4.0, "duration_s": 40.0},
            "sitl": {"airframe": "f450", "speed": E2E_SPEED, "port_offset": offset},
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


@pytest.mark.e2e
@pytest.mark.network
def test_keys_provision_against_the_stub_then_signed_commands_then_refused_while_armed(tmp_path: Path) -> None:
    """A stub without a key: `swarmgcs keys provision` gives both vehicles the mission's key (each then
    answers signed); a second run finds nothing to do; a signed connection arms vehicle 0 (its signed
    command is obeyed); provisioning another key is then refused for the armed vehicle (exit 1), which
    keeps the first key."""
    import subprocess

    from gcs_e2e_util import SWARMGCS, external_stub, gcs_mission_for, stub_ports, wait_ports_free, write_mission

    offset = 3850
    key_file = new_key_file(tmp_path / "fleet.key")
    key = key_file.read_bytes()
    q = bundled("quickstart")
    base = {**q, "name": "provision",
            "fleet": {**q["fleet"], "count": N_FLIGHT, "positions_enu_m": q["fleet"]["positions_enu_m"][:N_FLIGHT]},
            "sitl": {"airframe": "f450", "speed": 1.0, "port_offset": offset}}  # no flight: real time
    stub_mission = write_mission(tmp_path / "stub.toml", base)
    assert wait_ports_free(stub_ports(offset, N_FLIGHT), 120.0)

    def provision(mission: Path) -> subprocess.CompletedProcess[str]:
        return subprocess.run([*SWARMGCS, "keys", "provision", str(mission), "--timeout", "5"], check=False,
                              capture_output=True, text=True, timeout=120, cwd=tmp_path)

    with external_stub(stub_mission, offset) as stub:
        gcs = gcs_mission_for(stub, tmp_path / "gcs.toml", base, N_FLIGHT,
                              security={"mavlink_key_file": str(key_file)})
        first = provision(gcs)
        assert first.returncode == 0, first.stdout + first.stderr
        assert [ln.split(":", 1)[0] for ln in first.stdout.splitlines()][:N_FLIGHT] == ["uav0 (sysid 1, udpin",
                                                                                        "uav1 (sysid 2, udpin"]
        assert first.stdout.count("ok: key set (signed heartbeat received)") == N_FLIGHT, first.stdout
        again = provision(gcs)
        assert again.returncode == 0 and again.stdout.count("already signs with this key") == N_FLIGHT, again.stdout
        assert key.hex() not in first.stdout + first.stderr + again.stdout + again.stderr

        async def arm_vehicle0() -> None:
            url = f"udpin://127.0.0.1:{14540 + offset}"
            async with MavlinkConnection(url, sysids=[1], signing_key=key, heartbeat_hz=2.0) as conn:
                v = await conn.wait_vehicle(1, timeout_s=5.0)
                await v.wait_for(lambda s: s.is_armable, 30.0)
                await v.arm()  # a signed command, obeyed
                await v.wait_for(lambda s: s.armed, 5.0)

        run(arm_vehicle0(), timeout_s=60.0)
        # vehicle 0 stays armed on the ground for COM_DISARM_PRFLT (10 s at speed 1): provision another key now
        other = new_key_file(tmp_path / "other.key")
        gcs2 = gcs_mission_for(stub, tmp_path / "gcs2.toml", base, N_FLIGHT, security={"mavlink_key_file": str(other)})
        res = subprocess.run([*SWARMGCS, "keys", "provision", str(gcs2), "--timeout", "1"],
                             check=False, capture_output=True, text=True, timeout=60, cwd=tmp_path)
        lines = res.stdout.splitlines()
        assert res.returncode == 1, res.stdout + res.stderr
        assert lines[0].startswith("uav0") and "FAILED: armed: refused" in lines[0], lines
        # vehicle 1 (disarmed) holds the first key: an unsigned SETUP_SIGNING with another key is ignored
        assert lines[1].startswith("uav1") and "FAILED" in lines[1] and "another key" in lines[1], lines
        # vehicle 0 kept the first key: it still answers signed with it
        final = provision(gcs)
        assert final.stdout.count("already signs with this key") == N_FLIGHT, final.stdout
    print(f"provision: {first.stdout.strip()} | armed: refused")
