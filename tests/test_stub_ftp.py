"""MAVLink FTP of sitl_stub against pymavlink's own FTP client (``pymavlink.mavftp.MAVFTP``, the code
behind MAVProxy's ``ftp`` and ``param ftp``), and a fuzz of 10 000 malformed requests (issue 19).

What PX4 v1.16 SITL answered (measured with pymavlink on a PX4 v1.16.0 SITL, SIH quadrotor) is what
the tests ask: PX4 has no ``@PARAM/param.pck`` (an ArduPilot virtual file), so a parameter download
over FTP is NAKed FileNotFound at once and the client falls back to PARAM_REQUEST_LIST, which
delivers PX4's 904 parameters; ``/`` and ``/etc/extras`` list as on PX4; the component metadata
announced by COMPONENT_METADATA downloads by burst read and checks against its CRC.
"""

from __future__ import annotations

import importlib.util
import json
import lzma
import queue
import random
import re
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator import mavgen
from pymavlink.mavftp import MAVFTP, FtpError
from stub_util import StubProcess, free_port_offset, run_stub

from sitl_stub.params import param_table

pytestmark = pytest.mark.network

DATA = Path(__file__).parent / "data"
PX4_SITL_COUNT = 904
_HDR = struct.Struct("<HBBBBBBI")
ACK, NAK = 128, 129


@pytest.fixture(scope="module")
def stub() -> Iterator[StubProcess]:
    k = free_port_offset(1)
    with run_stub(["--vehicles", "1", "--speed", "1", "--ready-delay", "1", "--no-gcs-link"],
                  n_vehicles=1, port_offset=k) as sp:
        yield sp
        assert sp.alive(), "stub died"


@pytest.fixture()
def master(stub: StubProcess) -> Iterator[mavutil.mavfile]:
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{stub.onboard_port(0)}", source_system=245,
                                   source_component=190)
    try:
        assert m.wait_heartbeat(timeout=10) is not None
        yield m
    finally:
        m.close()


def _crc32_px4(data: bytes) -> int:
    return zlib.crc32(data, 0xFFFFFFFF) ^ 0xFFFFFFFF


def test_param_download_over_ftp_falls_back_like_mavproxy(master: mavutil.mavfile, tmp_path: object) -> None:
    ftp = MAVFTP(master, 1, 1)
    ftp.cmd_getparams([str(tmp_path) + "/params.parm"])
    ret = ftp.process_ftp_reply("OpenFileRO", timeout=10)
    assert ret.error_code == FtpError.FileNotFound  # the NAK, not a timeout (that would be FtpError.Fail)
    # MAVProxy's fallback: PARAM_REQUEST_LIST, then the missing indices one by one
    master.mav.param_request_list_send(1, 1)
    seen: dict[int, mavlink2.MAVLink_message] = {}
    count: int | None = None
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and (count is None or len(seen) < count):
        m = master.recv_match(type="PARAM_VALUE", blocking=True, timeout=1)
        if m is None:
            if count is not None:
                for i in set(range(count)) - set(seen):
                    master.mav.param_request_read_send(1, 1, b"", i)
            continue
        if m.param_id == "_HASH_CHECK":
            continue
        seen[m.param_index] = m
        count = m.param_count
    assert count is not None and len(seen) == count
    assert abs(count - PX4_SITL_COUNT) <= 0.05 * PX4_SITL_COUNT
    specs, index = param_table()
    names = ["BAT1_N_CELLS", "CA_ROTOR_COUNT", "COM_DISARM_LAND", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_RC_IN_MODE",
             "EKF2_GPS_DELAY", "IMU_GYRO_RATEMAX", "MAV_TYPE", "MIS_TAKEOFF_ALT", "MPC_ACC_HOR_MAX", "MPC_LAND_SPEED",
             "MPC_TILTMAX_AIR", "MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_DN", "NAV_DLL_ACT", "RTL_RETURN_ALT", "SDLOG_PROFILE",
             "SYS_AUTOSTART", "SIM_BAT_MIN_PCT"]
    by_name = {m.param_id: m for m in seen.values()}
    for name in names:
        spec = specs[index[name]]
        m = by_name[name]
        assert m.param_type == int(spec.type), name
        value = struct.unpack("<i", struct.pack("<f", m.param_value))[0] if m.param_type == 6 else m.param_value
        assert value == pytest.approx(spec.default), name


def test_mavproxy_downloads_every_parameter(tmp_path: Path) -> None:
    """MAVProxy 1.8.75 as a user runs it (``mavproxy.py --master=udpin:...`` on the GCS link, its default
    modules): its parameter download tries FTP first (``@PARAM/param.pck``), gets PX4's FileNotFound NAK
    and falls back to PARAM_REQUEST_LIST, which delivers PX4 v1.16's 904 parameters.

    MAVProxy is not a project dependency (its wheel pulls vtk and opencv); the test runs where it is
    installed: ``pip install --no-deps MAVProxy==1.8.75 defusedxml pynmeagps pyserial``.
    """
    pytest.importorskip("MAVProxy")
    k = free_port_offset(1)
    with run_stub(["--vehicles", "1", "--speed", "1", "--ready-delay", "1"], n_vehicles=1, port_offset=k) as sp:
        proc = subprocess.Popen(
            [sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpin:127.0.0.1:{sp.gcs_port}",
             "--non-interactive", "--state-basedir", str(tmp_path)],
            cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        lines: queue.Queue[str] = queue.Queue()

        def pump() -> None:
            assert proc.stdout is not None
            for line in proc.stdout:
                lines.put(line.rstrip("\n"))

        threading.Thread(target=pump, daemon=True).start()
        seen: list[str] = []
        received: int | None = None
        try:
            deadline = time.monotonic() + 90
            while received is None and time.monotonic() < deadline:
                try:
                    line = lines.get(timeout=1)
                except queue.Empty:
                    assert proc.poll() is None, "MAVProxy exited:\n" + "\n".join(seen[-30:])
                    continue
                seen.append(line)
                found = re.search(r"Received (\d+) parameters", line)
                if found:
                    received = int(found.group(1))
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
        assert received is not None, "no parameter download:\n" + "\n".join(seen[-30:])
        assert received == len(param_table()[0])
        assert abs(received - PX4_SITL_COUNT) <= 0.05 * PX4_SITL_COUNT
        assert not any("(ftp)" in line for line in seen)  # not over FTP: PX4 has no param.pck
        assert sp.alive()


@pytest.fixture(scope="module")
def metadata_dialect(tmp_path_factory: pytest.TempPathFactory) -> ModuleType:
    """A pymavlink decoder for COMPONENT_INFORMATION / COMPONENT_METADATA, generated by pymavlink's mavgen
    from MAVLink's definitions (tests/data/component_information.xml): the crc_extra it checks comes from
    the field list, not from the stub."""
    out = tmp_path_factory.mktemp("dialect") / "component_information.py"
    opts = mavgen.Opts(str(out), wire_protocol="2.0", language="Python3", validate=False)
    assert mavgen.mavgen(opts, [str(DATA / "component_information.xml")])
    spec = importlib.util.spec_from_file_location("component_information", out)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _request_message(master: mavutil.mavfile, dialect: ModuleType, msg_id: int) -> tuple[Any, int]:
    """REQUEST_MESSAGE(msg_id) to the autopilot: (the reply decoded and CRC-checked, the COMMAND_ACK result).
    pymavlink hands the reply over as UNKNOWN_<id> with the whole frame in its msgbuf."""
    master.mav.command_long_send(1, 1, 512, 0, msg_id, 0, 0, 0, 0, 0, 0)
    parser = dialect.MAVLink(None)
    reply = None
    result: int | None = None
    deadline = time.monotonic() + 5
    while (reply is None or result is None) and time.monotonic() < deadline:
        m = master.recv_match(blocking=True, timeout=0.5)
        if m is None:
            continue
        if m.get_type() == f"UNKNOWN_{msg_id}":
            reply = parser.decode(bytearray(m.get_msgbuf()))  # raises on a bad CRC or length
        elif m.get_type() == "COMMAND_ACK" and m.command == 512:
            result = m.result
    assert reply is not None, f"no reply to REQUEST_MESSAGE({msg_id})"
    assert result is not None, f"no COMMAND_ACK for REQUEST_MESSAGE({msg_id})"
    return reply, result


def _ftp_get(ftp: MAVFTP, remote: str, local: Path) -> bytes:
    """``ftp get REMOTE LOCAL`` as MAVProxy's ftp module runs it: OpenFileRO, burst reads, TerminateSession."""
    ftp.cmd_get([remote, str(local)])
    ret = ftp.process_ftp_reply("OpenFileRO", timeout=10)
    assert ret.error_code == FtpError.Success, (remote, ret.error_code)
    return local.read_bytes()


def test_list_and_component_metadata_by_burst_read(master: mavutil.mavfile, metadata_dialect: ModuleType,
                                                   tmp_path: Path) -> None:
    ftp = MAVFTP(master, 1, 1)
    # PX4 answers a request whose seq + 1 is its last small reply's seq with that reply (a lost-ACK
    # resend): a second client starting at seq 0 after the first test's seq-0 request must not
    ftp.seq = 500
    ftp.cmd_list(["/"])
    listing = {e.name: e for e in ftp.list_result}
    assert {"log", "eeprom", "dataman", "parameters.bson"} <= set(listing)
    assert listing["dataman"].size_b == 1208528 and listing["log"].is_dir
    # PX4 answers both requests with the uri and CRC of its general metadata (QGroundControl asks for
    # COMPONENT_METADATA first, COMPONENT_INFORMATION being the deprecated form)
    meta, result = _request_message(master, metadata_dialect, 397)
    assert result == 0  # MAV_RESULT_ACCEPTED
    info, result = _request_message(master, metadata_dialect, 395)
    assert result == 0
    uri = meta.uri.decode() if isinstance(meta.uri, bytes) else meta.uri
    assert uri == "mftp://etc/extras/component_general.json.xz"
    info_uri = info.general_metadata_uri
    assert (info_uri.decode() if isinstance(info_uri, bytes) else info_uri) == uri
    assert info.general_metadata_file_crc == meta.file_crc
    assert info.peripherals_metadata_file_crc == 0 and not info.peripherals_metadata_uri
    ftp.cmd_list(["/etc/extras"])
    sizes = {e.name: e.size_b for e in ftp.list_result if not e.is_dir}
    general_xz = _ftp_get(ftp, uri.removeprefix("mftp://"), tmp_path / "component_general.json.xz")
    assert len(general_xz) == sizes["component_general.json.xz"]
    general = lzma.decompress(general_xz)
    assert _crc32_px4(general) == meta.file_crc  # PX4: the CRC of the uncompressed general JSON
    doc = json.loads(general)
    assert doc["version"] == 1
    [ptype] = [t for t in doc["metadataTypes"] if t["type"] == 1]  # COMP_METADATA_TYPE_PARAMETER
    assert ptype["uri"] == "mftp://etc/extras/parameters.json.xz"
    pdata = _ftp_get(ftp, ptype["uri"].removeprefix("mftp://"), tmp_path / "parameters.json.xz")
    assert _crc32_px4(pdata) == ptype["fileCrc"]  # PX4: the CRC of the compressed file
    params = json.loads(lzma.decompress(pdata))["parameters"]
    specs, _ = param_table()
    assert [p["name"] for p in params] == [s.name for s in specs]
    assert {p["type"] for p in params} == {"Int32", "Float"}


# -- fuzz ------------------------------------------------------------------------------------


class _Raw:
    """A bare UDP MAVLink client: FILE_TRANSFER_PROTOCOL requests and their replies by seq."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.5)
        self.mav = mavlink2.MAVLink(None, 245, 190)
        self.mav.robust_parsing = True
        self.remote: tuple[str, int] | None = None

    def recv(self, until: float) -> list[mavlink2.MAVLink_message]:
        out = []
        while time.monotonic() < until:
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            self.remote = addr
            for m in self.mav.parse_buffer(data) or []:
                out.append(m)
            return out
        return out

    def send_ftp(self, payload: bytes, target: tuple[int, int] = (1, 1)) -> None:
        assert self.remote is not None
        msg = mavlink2.MAVLink_file_transfer_protocol_message(0, target[0], target[1],
                                                             list(payload.ljust(251, b"\x00")[:251]))
        self.sock.sendto(msg.pack(self.mav), self.remote)
        self.mav.seq = (self.mav.seq + 1) % 256


def _malformed(rng: random.Random, seq: int) -> tuple[bytes, int, int | None]:
    """A malformed request, the opcode PX4 answers it with (ACK or NAK) and the NAK's error code (None: an ACK)."""
    kind = rng.randrange(6)
    data = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 239)))
    if kind == 0:  # size beyond the 239-byte data area
        return _HDR.pack(seq, rng.randrange(256), rng.randrange(256), rng.randrange(240, 256), 0, 0, 0,
                         rng.randrange(1 << 32)) + data, NAK, 3
    if kind == 1:  # opcodes PX4 does not know (including the reply opcodes)
        op = rng.choice([*range(16, 128), *range(128, 256)])
        return _HDR.pack(seq, 0, op, len(data), 0, 0, 0, 0) + data, NAK, 7
    if kind == 2:  # ReadFile / TerminateSession without an open session
        op = rng.choice([1, 5])
        return _HDR.pack(seq, rng.randrange(256), op, rng.randrange(0, 240), 0, 0, 0, rng.randrange(1 << 32)), NAK, 4
    if kind == 3:  # paths that do not exist (random bytes, unterminated)
        path = rng.choice([b"nonexistent/" + data[:100], b"\xff\xfe" + data[:60]])
        op = rng.choice([3, 4])
        return _HDR.pack(seq, 0, op, len(path), 0, 0, 0, rng.randrange(4)) + path, NAK, 10
    if kind == 4:  # writes: the stub's file system is read-only (FailErrno, EROFS)
        op = rng.choice([6, 8, 9, 10, 12, 13])
        return _HDR.pack(seq, 0, op, len(data[:200]), 0, 0, 0, 0) + data[:200], NAK, 2
    # truncated payloads (MAVLink 2 zero-fills them: kCmdNone, ACKed)
    return _HDR.pack(seq, 0, 0, 0, 0, 0, 0, 0)[: rng.randrange(2, 12)], ACK, None


def test_fuzz_ten_thousand_malformed_requests(stub: StubProcess) -> None:
    """10 000 malformed requests in batches of 50: every one answered with PX4's NAK (or ACK), requests
    addressed to another system ignored, then 1000 payloads of random bytes, and the vehicle still serves."""
    rng = random.Random(19)
    c = _Raw(stub.onboard_port(0))
    try:
        until = time.monotonic() + 10
        while not any(m.get_type() == "HEARTBEAT" for m in c.recv(until)):
            assert time.monotonic() < until, "no heartbeat"
        c.send_ftp(bytes(_HDR.pack(0, 0, 2, 0, 0, 0, 0, 0)))  # ResetSessions (its reply is read with batch 1)
        n, batch = 10_000, 50
        seq = 10
        checked = naks = ignored = 0
        for start in range(0, n, batch):
            expect: dict[int, tuple[int, int | None]] = {}
            foreign: set[int] = set()
            for _ in range(min(batch, n - start)):
                payload, opcode, err = _malformed(rng, seq)
                reply_seq = (struct.unpack_from("<H", payload.ljust(2, b"\x00"))[0] + 1) & 0xFFFF
                if len(payload) >= 2 and err is not None and rng.random() < 0.01:
                    # an occasional request with a foreign target: PX4 ignores it
                    c.send_ftp(payload, (rng.randrange(2, 255), 1))
                    foreign.add(reply_seq)
                else:
                    expect[reply_seq] = (opcode, err)
                    c.send_ftp(payload)
                seq += 2  # never seq+1 of the previous reply: no resend of a cached reply
            # a burst started by random bytes is ended, so the next batch is not flooded
            c.send_ftp(bytes(_HDR.pack(seq, 0, 2, 0, 0, 0, 0, 0)))
            expect[seq + 1] = (ACK, None)
            seq += 2
            # read until every reply of this batch is in: replies of an earlier batch never count here
            got: dict[int, tuple[int, int]] = {}
            deadline = time.monotonic() + 10
            while not expect.keys() <= got.keys() and time.monotonic() < deadline:
                for m in c.recv(deadline):
                    if m.get_type() == "FILE_TRANSFER_PROTOCOL" and m.get_srcSystem() == 1:
                        p = bytes(m.payload)
                        s, _, op, size, _, _, _, _ = _HDR.unpack_from(p)
                        got[s] = (op, p[12] if size else 0)
            missing = sorted(expect.keys() - got.keys())
            assert not missing, f"batch {start // batch}: no reply to {len(missing)} requests (seq + 1 = {missing[:5]})"
            assert not foreign & got.keys(), "a request addressed to another system was answered"
            ignored += len(foreign)
            for s, (opcode, err) in expect.items():
                assert got[s][0] == opcode, (s, got[s], opcode, err)
                if err is not None:
                    assert got[s][1] == err, (s, got[s], err)
                checked += 1
                naks += opcode == NAK
        assert checked == n - ignored + n // batch and naks > 7000 and ignored > 0
        # then 1000 payloads of random bytes (any opcode, session, offset; bursts started at random):
        # answered somehow, never a crash
        for _ in range(1000):
            c.send_ftp(bytes(rng.randrange(256) for _ in range(251)))
        # the vehicle still answers: a valid list of "/" (resent, as a ground station resends, while the
        # replies to the random payloads drain: a request can be dropped by a full socket queue)
        path = b"/"
        deadline = time.monotonic() + 20
        ok = False
        while not ok and time.monotonic() < deadline:
            c.send_ftp(bytes(_HDR.pack(seq, 0, 2, 0, 0, 0, 0, 0)))  # ResetSessions ends any burst
            c.send_ftp(_HDR.pack(seq + 2, 0, 3, len(path), 0, 0, 0, 0) + path)
            retry_at = min(deadline, time.monotonic() + 1.0)
            while not ok and time.monotonic() < retry_at:
                for m in c.recv(retry_at):
                    if m.get_type() == "FILE_TRANSFER_PROTOCOL":
                        s, _, op, _, req, _, _, _ = _HDR.unpack_from(bytes(m.payload))
                        ok = ok or (s == seq + 3 and op == ACK and req == 3)
            seq += 4
        assert ok
        assert stub.alive()
    finally:
        c.sock.close()
