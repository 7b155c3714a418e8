"""``sitl-stub --workers 2``: vehicles in two processes under one clock, seen from pymavlink clients.

The ground station must see no difference: every vehicle answers on its own ports with its own
sysid (MAV_SYS_ID follows the whole fleet's index, not the shard's), flies (arm, NAV_TAKEOFF to
MIS_TAKEOFF_ALT, Hold), and all shards share one sim clock. The clock check reads every vehicle's
GCS link on one socket (PX4's shared port 14550): datagrams reach it in the order they were sent,
and a lock-stepped shard never runs more than ``max_lead`` ticks (100 ms of sim time) beyond the
slowest shard, so at every arrival the sender's sim time is within that lead (and a 50 Hz stream's
phase) of the other shard's latest. A worker
killed mid-flight ends the stub (exit 3) with a message naming it; a stub killed with SIGKILL
leaves no worker behind holding its ports.
"""

from __future__ import annotations

import os
import signal
import socket
import struct
import subprocess
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2
from stub_util import MODE_LOITER, NAN, MavClient, StubProcess, free_port_offset, run_stub

pytestmark = pytest.mark.network

N = 4
SPEED = 2.0
ACCEPTED = 0
SHARD = {1: 0, 2: 0, 3: 1, 4: 1}  # sysid -> worker: 4 vehicles over 2 workers, contiguous
MAX_BATCH_MS = 50 * 4  # sitl_stub.shards: a shard at most max_lead = 25 ticks of 4 ms (250 Hz) ahead; 2x margin


def _wall(sim_s: float) -> float:
    return sim_s / SPEED * 3.0 + 3.0


def _workers(sp: StubProcess) -> list[int]:
    """The stub's worker processes (its multiprocessing children, not the resource tracker)."""
    out = subprocess.run(["pgrep", "-P", str(sp.proc.pid), "-f", "spawn_main"], capture_output=True, text=True,
                         timeout=5, check=False)
    return [int(p) for p in out.stdout.split()]


def _port_free(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("0.0.0.0", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def test_two_workers_answer_fly_and_share_one_clock() -> None:
    k = free_port_offset(N)
    onboard = [MavClient(14540 + k + i) for i in range(N)]
    gcs = MavClient(14550 + k)
    try:
        with run_stub(["--vehicles", str(N), "--workers", "2", "--speed", str(SPEED), "--ready-delay", "1"],
                      n_vehicles=N, port_offset=k) as sp:
            assert "workers" not in sp.ready_line, sp.ready_line  # the ground station parses it unchanged
            assert len(_workers(sp)) == 2
            # every vehicle answers on its own link, with the whole fleet's sysid
            for i, c in enumerate(onboard):
                sysid = i + 1
                assert c.wait_type("HEARTBEAT", 5, sysid) is not None, f"no HEARTBEAT from sysid {sysid}"
                c.send(mavlink2.MAVLink_param_request_read_message(sysid, 1, b"MAV_SYS_ID", -1), sysid)
                pv = c.wait_type("PARAM_VALUE", 3, sysid, lambda m: m.param_id == "MAV_SYS_ID")
                # an INT32 parameter travels byte-wise in the float (PX4's encoding)
                assert pv is not None and struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == sysid
                assert c.ack_result(sysid, 520, 1) == ACCEPTED
            # one sim clock: on the shared GCS port, a datagram never carries a sim time more than
            # one batch behind the other shard's latest, and both shards advance the same sim time
            latest: dict[int, int] = {}
            first: dict[int, int] = {}
            worst_ms = 0
            deadline = time.monotonic() + 4.0
            while time.monotonic() < deadline:
                for m in gcs._recv(deadline):
                    if m.get_type() != "ATTITUDE" or m.get_srcSystem() not in SHARD:
                        continue
                    w = SHARD[m.get_srcSystem()]
                    other = latest.get(1 - w)
                    if other is not None:
                        worst_ms = max(worst_ms, other - m.time_boot_ms)
                    latest[w] = max(latest.get(w, 0), m.time_boot_ms)
                    first.setdefault(w, m.time_boot_ms)
            assert set(latest) == {0, 1}, f"GCS link heard from shards {sorted(latest)}"
            assert worst_ms <= MAX_BATCH_MS, f"a shard ran {worst_ms} ms of sim time behind the other"
            span = [latest[w] - first[w] for w in (0, 1)]
            # (a 50 Hz stream's phase at each end, and the window may close mid-batch)
            assert abs(span[0] - span[1]) <= 40 + MAX_BATCH_MS, f"sim time advanced {span} ms in the two shards"
            assert min(span) > 2000, f"sim time advanced only {span} ms in 4 s at speed {SPEED}"
            # every vehicle flies: arm, NAV_TAKEOFF to MIS_TAKEOFF_ALT, then Hold
            for i, c in enumerate(onboard):
                sysid = i + 1
                ss = c.wait_type("SYS_STATUS", _wall(2), sysid,
                                 lambda m: bool(m.onboard_control_sensors_health & 0x10000000))
                assert ss is not None, f"vehicle {sysid} never ready"
                assert c.ack_result(sysid, 400, 1) == ACCEPTED
                assert c.ack_result(sysid, 22, *[NAN] * 7) == ACCEPTED
            for i, c in enumerate(onboard):
                sysid = i + 1
                hb = c.wait_type("HEARTBEAT", _wall(12), sysid, lambda m: m.custom_mode == MODE_LOITER
                                 and bool(m.base_mode & 128))
                assert hb is not None, f"vehicle {sysid} did not finish its takeoff"
                gp = c.wait_type("GLOBAL_POSITION_INT", 2, sysid)
                assert gp is not None and gp.relative_alt > 2000, f"vehicle {sysid} at {gp}"
            assert sp.alive()
    finally:
        for c in [*onboard, gcs]:
            c.close()


def test_a_killed_worker_ends_the_stub_with_a_clear_error() -> None:
    k = free_port_offset(N)
    with MavClient(14540 + k + N - 1) as c, run_stub(
            ["--vehicles", str(N), "--workers", "2", "--ready-delay", "0"], n_vehicles=N, port_offset=k) as sp:
        assert c.wait_type("HEARTBEAT", 5, N) is not None
        workers = _workers(sp)
        assert len(workers) == 2
        os.kill(workers[-1], signal.SIGKILL)
        code = sp.proc.wait(timeout=15)
        assert code == 3
        deadline = time.monotonic() + 5
        text = ""
        while time.monotonic() < deadline and "error: worker" not in text:  # stderr is read by a thread
            text = "".join(sp.stderr_lines)
            time.sleep(0.05)
        assert f"sitl-stub: error: worker 1 (vehicles 2-3, sysid 3-4, pid {workers[-1]}) was killed by SIGKILL" \
            in text, text[-2000:]
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not _port_free(14580 + k):
            time.sleep(0.05)
        assert _port_free(14580 + k), "worker 0 still holds vehicle 0's port"


def test_a_stub_killed_hard_leaves_no_worker_behind() -> None:
    k = free_port_offset(N)
    with run_stub(["--vehicles", str(N), "--workers", "2", "--ready-delay", "0"], n_vehicles=N,
                  port_offset=k) as sp:
        workers = _workers(sp)
        assert len(workers) == 2
        sp.proc.kill()
        sp.proc.wait(timeout=5)
        deadline = time.monotonic() + 10
        alive = workers
        while alive and time.monotonic() < deadline:
            alive = [p for p in workers if _alive(p)]
            time.sleep(0.05)
        assert not alive, f"workers {alive} outlived the stub"
        assert all(_port_free(14580 + k + i) for i in range(N))


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_workers_argument_is_checked(monkeypatch: pytest.MonkeyPatch) -> None:
    from sitl_stub.cli import _ArgError, parse_workers

    monkeypatch.delenv("SITL_STUB_WORKERS", raising=False)
    assert parse_workers(None, 4) == 1
    monkeypatch.setenv("SITL_STUB_WORKERS", "2")
    assert parse_workers(None, 4) == 2
    assert parse_workers("1", 4) == 1  # the argument wins
    monkeypatch.setenv("SITL_STUB_WORKERS", "many")
    with pytest.raises(_ArgError, match="SITL_STUB_WORKERS"):
        parse_workers(None, 4)

    assert parse_workers("2", 4) == 2
    assert parse_workers("8", 3) == 3  # at most one per vehicle
    assert parse_workers("auto", 1000) == (os.cpu_count() or 1)
    for bad in ("0", "65", "two", "nan", "-1"):
        with pytest.raises(_ArgError, match="--workers"):
            parse_workers(bad, 4)


def test_shards_are_contiguous_and_keep_the_whole_fleets_identity() -> None:
    from sitl_stub.app import StubConfig, ready_line
    from sitl_stub.link import LinkFaultSpec
    from sitl_stub.shards import ShardedStub, shard_ranges

    assert shard_ranges(5, 2) == [(0, 3), (3, 2)]
    assert shard_ranges(200, 2) == [(0, 100), (100, 100)]
    assert shard_ranges(3, 3) == [(0, 1), (1, 1), (2, 1)]
    with pytest.raises(ValueError, match="workers"):
        shard_ranges(2, 3)
    keys = (b"a" * 32, None, b"c" * 32, b"d" * 32, None)
    fault = LinkFaultSpec(loss_pct=5.0)
    cfg = StubConfig(vehicles=5, signing_key=keys, faults={1: fault, 4: fault}, ready_delay_by_vehicle_s={3: 2.0},
                     workers=2)
    st = ShardedStub(cfg, 2)
    a, b = st.shard_config(0, 3), st.shard_config(3, 2)
    assert (a.vehicles, a.index_base, b.vehicles, b.index_base) == (3, 0, 2, 3)
    assert a.signing_key == keys[:3] and b.signing_key == keys[3:]
    assert a.faults == {1: fault} and b.faults == {1: fault}  # global 4 -> index 1 of the second shard
    assert b.ready_delay_by_vehicle_s == {0: 2.0}
    assert b.spawn_enu_m is not None and b.spawn_enu_m[0, 0] == pytest.approx(9.0)  # vehicle 3 of the default line
    assert a.workers == b.workers == 1 and b.target is None and not b.zenoh_enabled
    assert st.ready_line() == ready_line(cfg) and "sysid 1-5" in st.ready_line()
