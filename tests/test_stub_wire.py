"""sitl_stub's stream encoder (``sitl_stub.wire.Codec``) is byte for byte pymavlink's ``pack``.

No sockets: a stub's fleet, commanders and endpoint hub are built and stepped in-process; every
stream's builder arguments are framed both ways in several vehicle states (on the ground without
GPS, ready, armed in OFFBOARD with a setpoint, flying), with different sequence numbers and sysids.
"""

from __future__ import annotations

import asyncio
import math
import time
import types

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl_stub import endpoint, stream_batch, streams
from sitl_stub.app import Stub, StubConfig
from sitl_stub.modes import Setpoint
from sitl_stub.wire import Codec, encode_v2

Payloads = dict[tuple[int, tuple[int, ...]], list[bytes | None]]
BATCH_INDICES = ((0, 1, 2), (1,), (0, 2))


def _capture(snap: streams.Snapshot, out: list[streams.Snapshot], scalar: list[list[list[streams.Args | None]]],
             batch: list[Payloads]) -> None:
    """The snapshot, every stream's builder arguments and every batch builder's payloads now (a
    snapshot is lazy, and the commanders live: what the builders give changes as the world steps on)."""
    out.append(snap)
    scalar.append([[streams.BUILDERS[k](snap, i) for i in range(3)] for k in range(len(streams.STREAMS))])
    batch.append({(k, idx): build(snap, np.array(idx, dtype=np.intp))
                  for k, build in stream_batch.BATCH_BUILDERS.items() for idx in BATCH_INDICES})


def _snapshots() -> tuple[list[streams.Snapshot], list[list[list[streams.Args | None]]], list[Payloads]]:
    """Snapshots of 3 vehicles in the states the streams distinguish, with what the builders gave."""
    out: list[streams.Snapshot] = []
    scalar: list[list[list[streams.Args | None]]] = []
    batch: list[Payloads] = []

    async def go() -> None:
        stub = Stub(StubConfig(vehicles=3, ready_delay_s=0.5, ready_delay_by_vehicle_s={2: math.inf},
                               gcs_link=False))
        hub = stub.build_vehicles(asyncio.get_running_loop())
        world = stub.world
        world.step_once()
        hub.t_s = world.t_s
        _capture(hub.snapshot(), out, scalar, batch)  # nobody ready
        for _ in range(200):
            world.step_once()
        nan3 = (math.nan, math.nan, math.nan)
        for i, c in enumerate(stub.commanders[:2]):
            p = stub.fleet.pos_ned_m[i]
            c.on_offboard_setpoint(Setpoint((float(p[0]) + 1.0, float(p[1]), float(p[2]) - 3.0), nan3, nan3))
            c.handle_command(176, (1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            c.arm()
        for k in range(400):  # climbing and moving (vehicle 2 still without GPS)
            if k % 5 == 0:
                for c in stub.commanders[:2]:
                    c.last_setpoint_t = world.t_s
            world.step_once()
            if k in (20, 399):
                hub.t_s = world.t_s
                _capture(hub.snapshot(), out, scalar, batch)

    asyncio.run(go())
    return out, scalar, batch


SNAPSHOTS, SCALAR_ARGS, BATCH_PAYLOADS = _snapshots()


@pytest.mark.parametrize("k", range(len(streams.STREAMS)), ids=[s.name for s in streams.STREAMS])
def test_every_stream_frame_is_pymavlinks_bytes(k: int) -> None:
    codec = streams.CODECS[k]
    assert codec is not None, f"{streams.STREAMS[k].name} has no codec"
    cls = streams.MESSAGE_CLASSES[k]
    assert codec.msg_id == streams.STREAMS[k].msg_id == cls.id
    compared = 0
    for snap_args in SCALAR_ARGS:
        for i in range(3):
            args = snap_args[k][i]
            if args is None:
                continue
            for seq, sysid in ((0, 1), (137, 42), (255, 255)):
                mav = mavlink2.MAVLink(None, sysid, 1)
                mav.seq = seq
                ref = cls(*args).pack(mav)
                assert codec.frame(args, seq, sysid, 1) == ref
                mav.seq = seq
                assert encode_v2(mav, cls(*args)) == ref
                rx = mavlink2.MAVLink(None, 255, 190)
                (m,) = rx.parse_buffer(ref) or []
                assert m.get_msgId() == cls.id and m.get_srcSystem() == sysid and m.get_seq() == seq
                compared += 1
    assert compared > 0


@pytest.mark.parametrize("k", sorted(stream_batch.BATCH_BUILDERS), ids=lambda k: streams.STREAMS[k].name)
def test_batch_payloads_are_the_scalar_builders_bytes(k: int) -> None:
    codec = streams.CODECS[k]
    assert codec is not None
    for snap, snap_args, payloads in zip(SNAPSHOTS, SCALAR_ARGS, BATCH_PAYLOADS, strict=True):
        for idx in BATCH_INDICES:
            got = payloads[k, idx]
            assert len(got) == len(idx)
            for j, i in enumerate(idx):
                args = snap_args[k][i]
                assert got[j] == (None if args is None else codec.pack(args)), (snap.t_s, i)


def test_request_message_builds_the_streamed_message() -> None:
    snap = SNAPSHOTS[-1]
    m = streams.build_message(mavlink2.MAVLINK_MSG_ID_ATTITUDE, snap, 0, 1)
    assert isinstance(m, mavlink2.MAVLink_attitude_message)
    assert (m.roll, m.pitch, m.yaw) == tuple(snap.euler[0])
    assert isinstance(streams.build_message(148, snap, 0, 7), mavlink2.MAVLink_autopilot_version_message)
    assert streams.build_message(mavlink2.MAVLINK_MSG_ID_STATUSTEXT, snap, 0, 1) is None
    assert streams.build_message(mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, snap, 2, 3) is None  # no GPS


def test_codec_refuses_char_fields_and_keeps_array_and_extension_fields() -> None:
    assert Codec.of(mavlink2.MAVLink_statustext_message) is None  # char[50]: pymavlink packs a raw copy
    codec = Codec(mavlink2.MAVLink_odometry_message)
    nan21 = [math.nan] * 21
    args = (1, 1, 12, 0.5, 0.0, -2.0, [1.0, 0.0, 0.0, 0.0], 0.1, 0.2, 0.3, 0.0, 0.0, 0.01, nan21, nan21, 3, 0, 7)
    mav = mavlink2.MAVLink(None, 1, 1)
    assert codec.frame(args, 0, 1, 1) == mavlink2.MAVLink_odometry_message(*args).pack(mav)
    zero = Codec(mavlink2.MAVLink_mission_current_message)  # an all-zero payload keeps one byte
    assert zero.frame((0, 0, 0, 0), 5, 1, 1) == mavlink2.MAVLink_mission_current_message(0, 0, 0, 0).pack(
        _mav_at(5))


def _mav_at(seq: int) -> mavlink2.MAVLink:
    mav = mavlink2.MAVLink(None, 1, 1)
    mav.seq = seq
    return mav


class _Sink:
    """A socket stand-in that keeps what is sent (no network)."""

    def __init__(self) -> None:
        self.datagrams: list[bytes] = []

    def sendto(self, data: bytes, addr: object) -> int:
        self.datagrams.append(bytes(data))
        return len(data)

    def fileno(self) -> int:
        return -1

    def close(self) -> None:
        pass


def _reference_send_due(hub: object, snap: streams.Snapshot, kind: object, vi: np.ndarray, si: np.ndarray) -> None:
    """The hub's send path before batches and codecs: one pymavlink message object per frame."""
    for i, k in zip(vi.tolist(), si.tolist(), strict=True):
        m = streams.stream_message(k, snap, i)
        if m is not None:
            hub.vehicles[i].links[kind].send(m)  # type: ignore[attr-defined]


def _fly(mode: str, monkeypatch: pytest.MonkeyPatch, n: int = 6, ticks: int = 300) -> list[list[bytes]]:
    """Datagrams per link of n vehicles (one never ready) over ``ticks`` world ticks."""
    async def go() -> list[list[bytes]]:
        stub = Stub(StubConfig(vehicles=n, ready_delay_s=0.2, ready_delay_by_vehicle_s={1: math.inf},
                               coalesce_datagrams=mode == "coalesce"))
        # STATUSTEXT is paced on the wall clock: pace it on sim time so that every run sends the same
        monkeypatch.setattr(endpoint, "time", types.SimpleNamespace(monotonic=lambda: stub.world.t_s, time=time.time))
        hub = stub.build_vehicles(asyncio.get_running_loop())
        hub.unix_start_s = 1.7e9  # SYSTEM_TIME the same in every run
        if mode == "reference":
            hub._send_due = lambda *a: _reference_send_due(hub, *a)  # type: ignore[method-assign]
        sinks: list[_Sink] = []
        for v in hub.vehicles:
            for link in v.links.values():
                sinks.append(_Sink())
                link.sock = sinks[-1]  # type: ignore[assignment]
        nan3 = (math.nan, math.nan, math.nan)
        for t in range(ticks):
            if t == 100:
                c = stub.commanders[0]
                p = stub.fleet.pos_ned_m[0]
                c.on_offboard_setpoint(Setpoint((float(p[0]), float(p[1]), float(p[2]) - 2.0), nan3, nan3))
                c.handle_command(176, (1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0))
                c.arm()
            if t % 5 == 0:
                stub.commanders[0].last_setpoint_t = stub.world.t_s
            stub.world.step_once()
        for v in hub.vehicles:
            for link in v.links.values():
                link.sock = None
        return [s.datagrams for s in sinks]

    return asyncio.run(go())


def test_hub_sends_the_reference_bytes_one_frame_per_datagram_or_coalesced(monkeypatch: pytest.MonkeyPatch) -> None:
    ref = _fly("reference", monkeypatch)
    single = _fly("single", monkeypatch)
    assert single == ref  # codecs change no byte, no order, no datagram boundary
    monkeypatch.setattr(stream_batch, "BATCH_MIN", 1)  # every frequent stream through its batch builder
    assert _fly("single", monkeypatch) == ref
    coalesced = _fly("coalesce", monkeypatch)
    rx = mavlink2.MAVLink(None, 255, 190)
    fewer = 0
    for link_ref, link_co in zip(ref, coalesced, strict=True):
        assert b"".join(link_co) == b"".join(link_ref)
        fewer += len(link_ref) - len(link_co)
        for d in link_co:  # whole, valid frames only
            msgs = rx.parse_buffer(d) or []
            assert msgs and all(m.get_type() != "BAD_DATA" for m in msgs)
            assert rx.buf_len() == 0
            assert len(d) <= 1400 or len(msgs) == 1
    assert fewer > 0.3 * sum(len(x) for x in ref)


@pytest.mark.parametrize("origin", [(47.397742, 8.545594, 488.0), (-33.9, 151.2, 0.0), (89.9999, 10.0, 5.0),
                                    (0.0, 0.0, -7000.0)], ids=["zurich", "sydney", "pole", "inside"])
def test_geodetic_is_pymap3ds_to_the_bit(origin: tuple[float, float, float]) -> None:
    """``sitl_stub.geodetic`` (the streams' lat/lon/alt) gives pymap3d's ``ned2geodetic`` bits, the
    regular case and the ones it hands to pymap3d (a pole, below the ellipsoid, NaN)."""
    import pymap3d

    from sitl_stub.geodetic import ned_to_geodetic

    rng = np.random.default_rng(7)
    for n in (1, 3, 6, 200):
        for scale_m in (0.01, 100.0, 1e5):
            p = rng.normal(size=(n, 3)) * scale_m
            if n == 3:
                p[1, 2] = math.nan
            ref = pymap3d.ned2geodetic(p[:, 0], p[:, 1], p[:, 2], *origin)
            got = ned_to_geodetic(p, *origin)
            for r, g in zip(ref, got, strict=True):
                assert np.array_equal(np.atleast_1d(r), g, equal_nan=True), (n, scale_m)
                assert np.array_equal(np.atleast_1d(r).view(np.int64), g.view(np.int64))
