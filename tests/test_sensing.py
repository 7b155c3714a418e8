"""UVDAR-like sensing: the stub's sensor statistics, and the Zenoh path publisher -> SensingInput.

Network tests use two loopback peers with explicit ``tcp/127.0.0.1:<free port>`` endpoints and
multicast scouting off. Every wait is bounded and waits for a condition, never a fixed sleep.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
import sys
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest
import zenoh

from sitl_stub.sensing import Detection, SensingPublisher, SensorParams, noisy_relative, random_outages, sense
from swarmgcs import schema
from swarmgcs.bus import Latest, ZenohBus, zenoh_config
from swarmgcs.capture import interaction_from_offsets
from swarmgcs.config import Sensing, load_mission
from swarmgcs.estimation import EstimatorParams, Track
from swarmgcs.inputs import SensedFleet
from swarmgcs.sensing import SensingInput, SimClock, sensing_prefix, stack_neighbor_offsets
from swarmgcs.sensing_hub import SensingHub

PREFIX = "swarm/test-sensing"


# ------------------------------------------------------------------------------------- sensor model
def test_range_noise_grows_with_range_and_bearing_is_tighter() -> None:
    rng = np.random.default_rng(0)
    frac, sig_b = 0.05, 0.01
    stats = {}
    for r in (2.0, 6.0, 12.0):
        true = np.tile([r / math.sqrt(2), r / math.sqrt(2), 0.0], (20000, 1))
        meas, reported = noisy_relative(true, frac, 0.02, sig_b, rng)
        r_meas = np.linalg.norm(meas, axis=1)
        u = true[0] / r
        bearing_err = np.arccos(np.clip(meas @ u / r_meas, -1.0, 1.0))  # angle off the line of sight
        stats[r] = (np.std(r_meas - r), np.sqrt(np.mean(bearing_err**2) / 2.0), np.mean(reported))
    for r, (sd_r, sd_b, rep) in stats.items():
        assert sd_r == pytest.approx(frac * r, rel=0.05)  # σ_range = frac · r
        assert rep == pytest.approx(frac * r, rel=0.05)  # and the receiver is told so
        assert sd_b == pytest.approx(sig_b, rel=0.05)  # σ per perpendicular axis, independent of r
        assert sd_r > 2.0 * r * sd_b  # range noisier than bearing (tangential metres) at every range
    assert stats[2.0][0] < stats[6.0][0] < stats[12.0][0]


def test_no_detection_beyond_max_range_or_neighbor_radius() -> None:
    rng = np.random.default_rng(1)
    p = SensorParams(range_noise_frac=0.0, range_noise_min_m=0.0, bearing_noise_rad=0.0)
    pos = np.array([[0.0, 0.0, 10.0], [3.9, 0.0, 10.0], [8.0, 0.0, 10.0], [14.0, 0.0, 10.0], [0.0, 16.0, 10.0]])
    tgt = np.array([0.0, 1.0, 10.0])
    f = sense(0.0, pos, tgt, p, rng)
    # the target: 1 m, 4.0 m, 8.06 m, 14.04 m (all ≤ 15 m) and 15 m -> vehicle 4 is at exactly 15 m: detected
    assert f.target_valid.tolist() == [True, True, True, True, True]
    f = sense(0.0, pos, np.array([0.0, -0.5, 10.0]), p, rng)  # vehicle 4 now 16.5 m away
    assert f.target_valid.tolist() == [True, True, True, True, False]
    assert f.target_reason[4] == Detection.OUT_OF_RANGE
    np.testing.assert_allclose(f.target_rel_m[0], [0.0, -0.5, 0.0], atol=1e-12)  # target − own, ENU
    np.testing.assert_array_equal(f.target_rel_m[4], 0.0)
    # neighbours within 4 m only, never oneself
    assert np.flatnonzero(f.neighbor_mask[0]).tolist() == [1]
    assert np.flatnonzero(f.neighbor_mask[1]).tolist() == [0]
    assert not f.neighbor_mask[2].any() and not f.neighbor_mask[3].any()
    np.testing.assert_allclose(f.neighbor_rel_m[0, 1], pos[1] - pos[0], atol=1e-12)


def test_dropout_rate_matches_probability() -> None:
    rng = np.random.default_rng(2)
    p = SensorParams(dropout_prob=0.2)
    pos = np.array([[0.0, 0.0, 10.0], [2.0, 0.0, 10.0]])
    n_frames = 2500
    missed_t = missed_n = 0
    for k in range(n_frames):
        f = sense(0.1 * k, pos, np.array([0.0, 7.0, 10.0]), p, rng)
        missed_t += int(np.sum(f.target_reason == Detection.DROPOUT))
        missed_n += int(2 - f.neighbor_mask.sum())
    n = 2 * n_frames
    tol = 4.0 * math.sqrt(0.2 * 0.8 / n)
    assert abs(missed_t / n - 0.2) < tol
    assert abs(missed_n / n - 0.2) < tol


def test_outages_silence_the_sensor() -> None:
    rng = np.random.default_rng(3)
    p = SensorParams(outages_s=((5.0, 6.0),), vehicle_outages_s=((), ((1.0, 2.0),)))
    pos = np.array([[0.0, 0.0, 10.0], [2.0, 0.0, 10.0]])
    tgt = np.array([0.0, 7.0, 10.0])
    assert sense(0.5, pos, tgt, p, rng).active.tolist() == [True, True]
    f = sense(1.5, pos, tgt, p, rng)
    assert f.active.tolist() == [True, False]
    assert f.target_reason[1] == Detection.OUTAGE and not f.neighbor_mask[1].any()
    assert f.neighbor_mask[0, 1]  # vehicle 0 still sees vehicle 1 (only 1's sensor is down)
    f = sense(5.5, pos, tgt, p, rng)
    assert f.active.tolist() == [False, False] and not f.target_valid.any()
    assert sense(6.0, pos, tgt, p, rng).active.all()  # windows are [t0, t1)
    outs = random_outages(4, 3.0, (20.0, 40.0), np.random.default_rng(0))
    assert all(len(w) == 1 and 20.0 <= w[0][0] <= 40.0 and w[0][1] - w[0][0] == 3.0 for w in outs)


def test_occlusion_by_a_vehicle_in_front_of_the_target() -> None:
    rng = np.random.default_rng(4)
    p = SensorParams(occlusion=True, occluder_radius_m=0.3, bearing_noise_rad=0.0, range_noise_frac=0.0)
    tgt = np.array([0.0, 0.0, 10.0])
    pos = np.array([[10.0, 0.0, 10.0], [5.0, 0.1, 10.0], [-3.0, 0.0, 10.0]])  # 1 blocks 0; 2 is behind the target
    f = sense(0.0, pos, tgt, p, rng)
    assert f.target_reason.tolist() == [Detection.OCCLUDED, Detection.DETECTED, Detection.DETECTED]
    pos[1, 1] = 1.0  # 1 m off the line of sight: no longer in the cone
    assert sense(0.0, pos, tgt, p, rng).target_valid.all()
    assert sense(0.0, pos, tgt, SensorParams(occlusion=False), rng).target_valid.all()


def test_sensor_is_reproducible_from_a_seed() -> None:
    pos = np.random.default_rng(9).uniform(-5, 5, (6, 3))
    a = sense(1.0, pos, np.zeros(3), SensorParams(dropout_prob=0.3), np.random.default_rng(5))
    b = sense(1.0, pos, np.zeros(3), SensorParams(dropout_prob=0.3), np.random.default_rng(5))
    np.testing.assert_array_equal(a.target_rel_m, b.target_rel_m)
    np.testing.assert_array_equal(a.neighbor_mask, b.neighbor_mask)


def test_params_from_config_and_validation() -> None:
    cfg = Sensing(dropout_prob=0.1, outages_s=[[3.0, 6.0]], occlusion=True)
    p = SensorParams.from_config(cfg)
    assert (p.max_range_m, p.neighbor_radius_m, p.rate_hz) == (15.0, 4.0, 10.0)
    assert p.outages_s == ((3.0, 6.0),) and p.dropout_prob == 0.1 and p.occlusion
    with pytest.raises(ValueError, match="dropout_prob"):
        SensorParams(dropout_prob=1.5)


def test_neighbor_offsets_feed_the_repulsion_term() -> None:
    """offset = −rel = x_i − x_j: the repulsion pushes i away from j."""
    off = -np.array([[1.0, 0.0]])  # neighbour 1 m east of me
    h = interaction_from_offsets(off, np.array([True]), "quadratic", 1.0, 4.0)
    assert h[0] < 0.0 and h[1] == 0.0  # pushed west


def test_sim_clock_follows_the_clock_topic(monkeypatch: pytest.MonkeyPatch) -> None:
    box: Latest[schema.Clock] = Latest("k", schema.Clock)
    clock = SimClock(box)
    assert clock.now() is None

    class _Payload:
        def __init__(self, b: bytes) -> None:
            self._b = b

        def to_bytes(self) -> bytes:
            return self._b

    class _Sample:
        def __init__(self, b: bytes) -> None:
            self.payload = _Payload(b)

    box.on_sample(_Sample(schema.encode(schema.Clock(t_s=12.0, sender="s", speed=2.0))))
    now = clock.now()
    assert now is not None and 12.0 <= now <= 12.0 + clock.max_ahead_s
    # no newer sample: the simulator is behind its speed (or stalled); "now" stops one period on
    with monkeypatch.context() as mp:
        mp.setattr(box, "age_s", lambda: 0.05)  # 0.1 s of sim time at speed 2: on time
        assert clock.now() == pytest.approx(12.1)
        mp.setattr(box, "age_s", lambda: 0.5)  # 1 s of sim time at speed 2 without a sample
        assert clock.now() == pytest.approx(12.0 + clock.max_ahead_s)
    box.on_sample(_Sample(schema.encode(schema.Clock(t_s=12.1, sender="s", speed=2.0))))
    now = clock.now()
    assert now is not None and 12.1 <= now < 12.1 + clock.max_ahead_s


# ------------------------------------------------------------------------------------------- Zenoh
def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _until(pred: Callable[[], bool], timeout_s: float = 5.0, what: str = "condition") -> None:
    """Wait (bounded) until ``pred()`` holds, yielding to the loop between checks."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.005)


class _FakeClock:
    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


@contextlib.contextmanager
def _peers() -> Iterator[tuple[zenoh.Session, ZenohBus]]:
    """A listening stub-side session and a GCS ZenohBus connected to it (loopback only)."""
    ep = f"tcp/127.0.0.1:{_free_port()}"
    stub = zenoh.open(zenoh_config([ep], []))
    try:
        with ZenohBus((), [ep]) as bus:
            yield stub, bus
    finally:
        stub.close()


@contextlib.asynccontextmanager
async def _consumer(si: SensingInput) -> AsyncIterator[None]:
    async with asyncio.TaskGroup() as tg:
        task = tg.create_task(si.run(), name=f"uav{si.vehicle_id}.sensing")
        try:
            yield
        finally:
            task.cancel()


def _params(**kw: Any) -> EstimatorParams:
    return EstimatorParams(b_v_m_s=0.3, b_a_m_s2=0.3, **kw)


async def _connect(pub: Callable[[], None], seen: Callable[[], bool], timeout_s: float = 5.0) -> None:
    """Publish until the subscriber sees something (Zenoh links up asynchronously)."""
    deadline = time.monotonic() + timeout_s
    while not seen():
        if time.monotonic() > deadline:
            raise AssertionError("no sample crossed the Zenoh link")
        pub()
        await asyncio.sleep(0.01)


@pytest.mark.network
def test_round_trip_publisher_to_estimator() -> None:
    async def main() -> None:
        loop = asyncio.get_running_loop()
        clock = _FakeClock()
        pos = np.array([[0.0, 0.0, 10.0], [2.0, 1.0, 10.0], [3.0, -1.0, 10.0], [20.0, 0.0, 10.0]])
        tgt = np.array([2.0, 8.0, 10.0])
        params = SensorParams(dropout_prob=0.0, vehicle_outages_s=((), ((4.0, 5.0),)))
        with _peers() as (stub, bus), SensingPublisher(PREFIX, 4, params, session=stub, seed=1) as pub, \
                SensingInput(bus, PREFIX, 1, Sensing(), loop, params=_params(), clock=clock) as si:
            stamps: list[float] = []
            si.on_update = lambda m: stamps.append(m.t_s)
            k = [0]

            def step() -> bool:
                """Publish the next frame; True if vehicle 1 sent something."""
                k[0] += 1
                clock.t = k[0] / 10.0
                si.set_own_state(clock.t, pos[1], np.zeros(3))
                frame = pub.publish(clock.t, pos, tgt)
                assert frame is not None
                return bool(frame.active[1])

            async with _consumer(si):
                def step_once() -> None:
                    step()

                await _connect(step_once, lambda: bool(stamps))
                while clock.t < 8.0:
                    if step():
                        await _until(lambda: stamps[-1] >= clock.t - 1e-9, 2.0, f"frame t={clock.t:.1f}")
                await _until(lambda: si.stats.neighbors_accepted >= 60, 3.0, "neighbour sets")
            t = [clock.t]
            est = si.target_estimate(t[0])
            assert est is not None and est.track is Track.TRACKING
            np.testing.assert_allclose(est.pos_enu_m, tgt, atol=0.3)
            off, valid = si.neighbor_offsets(t[0])
            assert sorted(si.neighbor_ids().tolist()) == [0, 2] and valid.all()
            order = np.argsort(si.neighbor_ids())
            np.testing.assert_allclose(off[order], pos[1] - pos[[0, 2]], atol=0.5)  # z_i − z_j = −rel
            assert not any(4.0 <= s < 5.0 - 1e-9 for s in stamps)  # the outage silenced vehicle 1
            assert pub.stats.silent == 10
            s = si.stats
            assert s.rejected == 0 and s.dropped_oldest == 0 and s.dropped_handover == 0
            # padded stack for the vectorised law; vehicle 1's neighbours are 1.4-2.2 m away
            off3, val3 = stack_neighbor_offsets([si], t[0], 2)
            assert off3.shape == (1, 2, 2) and val3.all()

    asyncio.run(asyncio.wait_for(main(), 20.0))


def _target_json(t: float, vid: int = 0, *, v: int = 1, extra: dict[str, Any] | None = None) -> bytes:
    d: dict[str, Any] = {"t_s": t, "sender": "evil", "id": vid, "rel_pos_enu_m": [5.0, 0.0, 0.0],
                         "range_sigma_m": 0.3, "bearing_sigma_rad": 0.01, "valid": True, "v": v}
    d.update(extra or {})
    return msgspec.json.encode(d)


@pytest.mark.network
def test_bad_input_is_rejected_and_counted() -> None:
    async def main() -> None:
        loop = asyncio.get_running_loop()
        clock = _FakeClock(10.0)
        with _peers() as (stub, bus), SensingInput(bus, PREFIX, 0, Sensing(), loop, params=_params(),
                                                   clock=clock) as si:
            si.set_own_state(10.0, np.zeros(3), np.zeros(3))
            kt, kn = schema.key_sense_target(PREFIX, 0), schema.key_sense_neighbors(PREFIX, 0)
            # BLOCK: Zenoh's default for put is to drop under congestion; every bad sample must arrive
            pt = stub.declare_publisher(kt, congestion_control=zenoh.CongestionControl.BLOCK)
            pn = stub.declare_publisher(kn, congestion_control=zenoh.CongestionControl.BLOCK)
            stamps: list[float] = []
            si.on_update = lambda m: stamps.append(m.t_s)
            async with _consumer(si):
                probe_t = [9.6]

                def probe() -> None:
                    probe_t[0] += 1e-4
                    pt.put(_target_json(probe_t[0]))

                await _connect(probe, lambda: bool(stamps))
                # a marker after every probe (same session and key: delivered in order)
                pt.put(_target_json(9.7))
                await _until(lambda: stamps[-1] == 9.7, 3.0, "the marker")
                base = si.stats
                bad_target = [
                    (b"not json at all", "malformed"),
                    (b"{}", "malformed"),
                    (b"\xff\xfe\x00garbage", "malformed"),
                    (b"x" * 200_000, "malformed"),
                    (_target_json(10.0, extra={"rel_pos_enu_m": [None, 0.0, 0.0]}), "malformed"),  # NaN as null
                    (_target_json(10.0, extra={"rel_pos_enu_m": [1e300, 0.0, 0.0]}), "malformed"),
                    (_target_json(10.0, extra={"range_sigma_m": -1.0}), "malformed"),
                    (_target_json(10.0, extra={"unknown_field": 1}), "malformed"),
                    (_target_json(10.0, v=2), "wrong_version"),
                    (_target_json(10.0, v=7, extra={"new_field": [1, 2]}), "wrong_version"),
                    (_target_json(10.0, vid=3), "wrong_id"),
                    (_target_json(10.5), "future"),
                    (_target_json(9.2), "stale"),
                    (_target_json(9.8), "accepted"),
                    (_target_json(9.75), "out_of_order"),
                ]
                nb_ok = msgspec.json.encode({"t_s": 9.9, "sender": "e", "id": 0, "v": 1,
                                             "neighbors": [{"id": 1, "rel_pos_enu_m": [1.0, 0.0, 0.0]}]})
                bad_neighbors = [
                    (b"[1, 2, 3]", "malformed"),
                    (msgspec.json.encode({"t_s": 9.9, "sender": "e", "id": 0, "v": 1,
                                          "neighbors": [{"id": 0, "rel_pos_enu_m": [1.0, 0.0, 0.0]}]}), "malformed"),
                    (msgspec.json.encode({"t_s": 9.9, "sender": "e", "id": 0, "v": 3, "neighbors": []}),
                     "wrong_version"),
                    (msgspec.json.encode({"t_s": 9.0, "sender": "e", "id": 0, "v": 1, "neighbors": []}), "stale"),
                    (msgspec.json.encode({"t_s": 11.0, "sender": "e", "id": 0, "v": 1, "neighbors": []}), "future"),
                    (nb_ok, "neighbors_accepted"),
                ]
                for payload, _ in bad_target:
                    pt.put(payload)
                for payload, _ in bad_neighbors:
                    pn.put(payload)
                total = len(bad_target) + len(bad_neighbors)
                await _until(lambda: si.stats.received >= base.received + total, 5.0,
                             f"{total} bad samples (received {si.stats.received - base.received})")
                assert si.stats.received == base.received + total
                await _until(lambda: si.queue_size == 0 and si.pending_handover == 0, 2.0)
                s = si.stats
                # sense/frame (what the stub sends): its target and neighbour parts judged as above,
                # each on its own; a frame that does not decode, names another vehicle or has
                # another version is one rejected sample
                pf = stub.declare_publisher(schema.key_sense_frame(PREFIX, 0),
                                            congestion_control=zenoh.CongestionControl.BLOCK)

                def frame(t: float, **kw: Any) -> bytes:
                    d: dict[str, Any] = {"t_s": t, "sender": "evil", "id": 0, "rel_pos_enu_m": [5.0, 0.0, 0.0],
                                         "range_sigma_m": 0.3, "bearing_sigma_rad": 0.01, "valid": True,
                                         "neighbors": [{"id": 2, "rel_pos_enu_m": [1.0, 0.0, 0.0]}], "v": 1}
                    d.update(kw)
                    return msgspec.json.encode(d)

                bad_frames = [b"{}", b"\x00" * 70_000, frame(9.95, id=3), frame(9.95, v=2),
                              frame(9.95, extra=1), frame(9.95, neighbors=[{"id": 0, "rel_pos_enu_m": [1, 0, 0]}]),
                              frame(9.97, rel_pos_enu_m=[None, 0, 0]), frame(9.98)]
                for payload in bad_frames:
                    pf.put(payload)
                await _until(lambda: si.stats.received >= s.received + len(bad_frames), 5.0, "the frames")
                await _until(lambda: si.queue_size == 0 and si.pending_handover == 0, 2.0)
                f = si.stats
                assert (f.malformed - s.malformed, f.wrong_id - s.wrong_id, f.wrong_version - s.wrong_version) == (
                    4 + 1, 1, 1)  # {}, zeros, extra field, null coordinate (none decodes); the self-neighbour part
                # accepted: the target of the self-neighbour frame (9.95), both parts of the last one
                assert (f.target_accepted - s.target_accepted, f.neighbors_accepted - s.neighbors_accepted) == (2, 1)
                assert f.out_of_order == s.out_of_order and f.received == s.received + len(bad_frames)
                pf.undeclare()
            want: dict[str, int] = {}
            for _, reason in bad_target + bad_neighbors:
                want[reason] = want.get(reason, 0) + 1
            got = {
                "malformed": s.malformed - base.malformed,
                "wrong_version": s.wrong_version - base.wrong_version,
                "wrong_id": s.wrong_id - base.wrong_id,
                "future": s.future - base.future,
                "stale": s.stale - base.stale,
                "out_of_order": s.out_of_order - base.out_of_order,
                "accepted": s.target_accepted - base.target_accepted,
                "neighbors_accepted": s.neighbors_accepted - base.neighbors_accepted,
            }
            assert got == want
            est = si.target_estimate(10.0)  # still working
            assert est is not None and est.usable
            np.testing.assert_allclose(est.pos_enu_m, [5.0, 0.0, 0.0], atol=0.5)

    asyncio.run(asyncio.wait_for(main(), 20.0))


@pytest.mark.network
def test_flood_is_bounded_and_counted() -> None:
    """5000 samples while the event loop is busy: the queue never exceeds its size, every sample is
    accounted for (queued, dropped-oldest or dropped in the Zenoh thread), and the input still works."""

    async def main() -> None:
        loop = asyncio.get_running_loop()
        clock = _FakeClock(0.0)
        qsize = 16
        with _peers() as (stub, bus), SensingInput(bus, PREFIX, 2, Sensing(), loop, params=_params(),
                                                   clock=clock, queue_size=qsize) as si:
            kt = schema.key_sense_target(PREFIX, 2)
            zpub = stub.declare_publisher(kt, congestion_control=zenoh.CongestionControl.BLOCK)
            stamps: list[float] = []
            si.on_update = lambda m: stamps.append(m.t_s)
            si.set_own_state(0.0, np.zeros(3), np.zeros(3))
            try:
                probe_t = [0.0]

                def probe() -> None:
                    probe_t[0] += 1e-5
                    zpub.put(_target_json(probe_t[0], vid=2))

                async with _consumer(si):
                    await _connect(probe, lambda: bool(stamps))
                    zpub.put(_target_json(0.05, vid=2))  # a marker after every probe
                    await _until(lambda: stamps[-1] == 0.05, 3.0, "the marker")
                base = si.stats
                n = 5000
                t0 = 1.0
                for k in range(n):  # the loop is blocked for the whole flood
                    zpub.put(_target_json(t0 + 1e-3 * k, vid=2))
                peak = [0]

                def settled() -> bool:
                    peak[0] = max(peak[0], si.queue_size)
                    return si.stats.received == base.received + n and si.pending_handover == 0

                await _until(settled, 10.0, "the flood to arrive")
                s = si.stats
                assert si.queue_size <= qsize and peak[0] <= qsize and s.queue_high_water <= qsize
                dropped = (s.dropped_oldest - base.dropped_oldest) + (s.dropped_handover - base.dropped_handover)
                assert si.queue_size == qsize
                assert dropped == n - qsize  # conservation: nothing lost silently
                # the newest samples survived (drop-oldest everywhere) and are usable
                t_last = t0 + 1e-3 * (n - 1)
                clock.t = t_last
                si.set_own_state(clock.t, np.zeros(3), np.zeros(3))
                assert si.drain() == qsize and si.queue_size == 0
                assert stamps[-qsize:] == [t0 + 1e-3 * k for k in range(n - qsize, n)]
                est = si.target_estimate(clock.t)
                assert est is not None and est.usable and est.age_s == 0.0
            finally:
                zpub.undeclare()

    asyncio.run(asyncio.wait_for(main(), 30.0))


@pytest.mark.network
def test_latest_value_box_pulls_the_newest_sample_and_rejects_bad_ones() -> None:
    """``ZenohBus.latest``: a ring channel read by the event loop (no Python on Zenoh's threads).
    A burst is taken in order (none rejected, each decoded once at most: the ring drops the oldest
    beyond ``PULL_RING``) and its newest sample held; malformed and out-of-order samples are
    rejected and counted; the value is kept."""

    def truth(t: float) -> bytes:
        return schema.encode(schema.TargetTruth(t_s=t, sender="test", pos_enu_m=(t, 0.0, 0.0),
                                                vel_enu_m_s=(1.0, 0.0, 0.0), acc_enu_m_s2=(0.0, 0.0, 0.0)))

    async def main() -> None:
        with _peers() as (stub, bus):
            box = bus.latest("t/target/truth", schema.TargetTruth)
            assert box.value is None and box.age_s() == math.inf
            pub = stub.declare_publisher("t/target/truth")
            await _connect(lambda: pub.put(truth(0.0)), lambda: box.value is not None)
            taken = box.received
            for k in range(1, 51):  # a burst between two reads
                pub.put(truth(float(k)))
            await _until(lambda: box.value is not None and box.value.t_s == 50.0, 5.0, "the burst's last sample")
            # taken oldest first, so no sample of the burst looked out of order; none decoded twice
            assert box.rejects.total() == 0 and 1 <= box.received - taken <= 50
            assert box.age_s() < 1.0
            pub.put(b"{not json")
            await _until(lambda: box.value is not None and box.rejects.malformed == 1, 5.0, "malformed rejected")
            pub.put(truth(10.0))
            await _until(lambda: box.value is not None and box.rejects.out_of_order == 1, 5.0, "old sample rejected")
            assert box.value is not None and box.value.t_s == 50.0 and box.value.pos_enu_m == (50.0, 0.0, 0.0)

    asyncio.run(asyncio.wait_for(main(), 20.0))


# ------------------------------------------------------------------------------------- sensing hub
class _KeyedSample:
    """What the hub reads off a Zenoh sample: its key and its payload."""

    class _Payload:
        def __init__(self, b: bytes) -> None:
            self._b = b

        def to_bytes(self) -> bytes:
            return self._b

    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr = key
        self.payload = self._Payload(payload)


def _target_sample(vid: int, t: float, *, key_vid: int | None = None) -> _KeyedSample:
    key = schema.key_sense_target(PREFIX, vid if key_vid is None else key_vid)
    return _KeyedSample(key, _target_json(t, vid))


def _neighbors_sample(vid: int, t: float) -> _KeyedSample:
    body = {"t_s": t, "sender": "s", "id": vid, "v": 1, "neighbors": [{"id": vid + 1, "rel_pos_enu_m": [1.0, 0, 0]}]}
    return _KeyedSample(schema.key_sense_neighbors(PREFIX, vid), msgspec.json.encode(body))


def test_hub_routes_a_batch_by_key_and_wakes_the_loop_once() -> None:
    """Samples of several vehicles taken in batches off the hub's thread: each lands in its own
    vehicle's input (checked there as before), keys of no vehicle here are counted and dropped, the
    loop is woken once however many batches and vehicles wait, and the samples are applied on
    arrival, with no consumer task."""

    async def main() -> None:
        loop = asyncio.get_running_loop()
        clock = _FakeClock(10.0)
        bus = ZenohBus()  # never opened: with a hub the inputs declare nothing themselves
        with SensingHub(bus, PREFIX, loop) as hub:
            inputs = [SensingInput(bus, PREFIX, i, Sensing(), loop, params=_params(), clock=clock, hub=hub)
                      for i in range(3)]
            for si in inputs:
                si.set_own_state(10.0, np.zeros(3), np.zeros(3))
            frame = {"t_s": 9.85, "sender": "s", "id": 0, "rel_pos_enu_m": [5.0, 0.0, 0.0], "range_sigma_m": 0.3,
                     "bearing_sigma_rad": 0.01, "valid": True, "v": 1,
                     "neighbors": [{"id": 2, "rel_pos_enu_m": [1.0, 0, 0]}]}  # both parts for vehicle 0
            first = [*(_target_sample(i, 9.8) for i in range(3)), _neighbors_sample(1, 9.8),
                     _KeyedSample(schema.key_sense_frame(PREFIX, 0), msgspec.json.encode(frame))]
            second = [
                *(_target_sample(i, 9.9) for i in range(3)),
                _target_sample(7, 9.9),  # no input for vehicle 7 here
                _KeyedSample(f"{PREFIX}/uav/x/sense/target", _target_json(9.9, 0)),
                _KeyedSample(f"{PREFIX}/uav/1/sense/other", _target_json(9.9, 1)),
                _KeyedSample(f"{PREFIX}/elsewhere", b"{}"),
                _target_sample(1, 9.95, key_vid=2),  # vehicle 1's message on vehicle 2's key
                _KeyedSample(schema.key_sense_target(PREFIX, 0), b"not json"),
            ]
            def send() -> None:  # from a thread of its own, as the hub's thread does
                hub.deliver(first)
                hub.deliver(second)

            sender = threading.Thread(target=send)
            sender.start()
            sender.join(5.0)
            assert not sender.is_alive()
            # nothing has run on the loop yet: both batches wait behind one wake-up
            st = hub.stats
            assert (st.batches, st.wakeups, st.received, st.largest_batch) == (2, 1, 14, 9)
            assert st.unrouted == 4
            assert [si.pending_handover for si in inputs] == [4, 3, 2]
            await _until(lambda: all(si.pending_handover == 0 and si.queue_size == 0 for si in inputs), 2.0,
                         "the hub's dispatch")
            assert [si.stats.target_accepted for si in inputs] == [3, 2, 2]
            assert [si.stats.neighbors_accepted for si in inputs] == [1, 1, 0]
            assert inputs[0].stats.malformed == 1 and inputs[2].stats.wrong_id == 1
            assert sum(si.stats.rejected for si in inputs) == 2
            est = inputs[1].target_estimate(10.0)
            assert est is not None and est.usable
            # a closed input is unregistered: its samples are unrouted from then on
            inputs[2].close()
            hub.deliver([_target_sample(2, 10.0)])
            assert hub.stats.unrouted == 5 and hub.stats.wakeups == 1
            with pytest.raises(ValueError, match="already has a sensing input"):
                SensingInput(bus, PREFIX, 0, Sensing(), loop, params=_params(), clock=clock, hub=hub)

    asyncio.run(asyncio.wait_for(main(), 10.0))


def test_hub_without_apply_on_arrival_queues_for_the_consumer() -> None:
    async def main() -> None:
        loop = asyncio.get_running_loop()
        clock = _FakeClock(10.0)
        bus = ZenohBus()
        with SensingHub(bus, PREFIX, loop, apply_on_arrival=False) as hub:
            si = SensingInput(bus, PREFIX, 0, Sensing(), loop, params=_params(), clock=clock, hub=hub, queue_size=2)
            si.set_own_state(10.0, np.zeros(3), np.zeros(3))
            hub.deliver([_target_sample(0, 9.7), _target_sample(0, 9.8), _target_sample(0, 9.9)])
            await _until(lambda: si.pending_handover == 0, 2.0, "the hub's dispatch")
            s = si.stats  # bounded at both stages, drop-oldest, counted
            assert si.queue_size == 2 and s.target_accepted == 0 and s.dropped_handover == 1
            hub.deliver([_target_sample(0, 9.95)])
            await _until(lambda: si.pending_handover == 0, 2.0, "the hub's dispatch")
            assert si.queue_size == 2 and si.stats.dropped_oldest == 1
            stamps: list[float] = []
            si.on_update = lambda m: stamps.append(m.t_s)
            assert si.drain() == 2 and stamps == [9.9, 9.95]

    asyncio.run(asyncio.wait_for(main(), 10.0))


@pytest.mark.network
def test_hub_on_zenoh_takes_only_its_vehicles_keys() -> None:
    """Real sessions: a hub for every vehicle (one wildcard subscription) and a hub for vehicle 1
    only (an agent's: Zenoh sends it vehicle 1's keys alone). Both apply their samples with no
    consumer task; closing ends their threads."""

    async def main() -> None:
        loop = asyncio.get_running_loop()
        clock = _FakeClock()
        pos = np.array([[0.0, 0.0, 10.0], [2.0, 1.0, 10.0], [3.0, -1.0, 10.0]])
        tgt = np.array([2.0, 8.0, 10.0])
        ep = f"tcp/127.0.0.1:{_free_port()}"
        stub = zenoh.open(zenoh_config([ep], []))
        try:
            with ZenohBus((), [ep]) as bus_all, ZenohBus((), [ep]) as bus_one, \
                    SensingHub(bus_all, PREFIX, loop) as hub_all, \
                    SensingHub(bus_one, PREFIX, loop, vehicles=[1]) as hub_one, \
                    SensingPublisher(PREFIX, 3, SensorParams(), session=stub, seed=2) as pub:
                assert hub_one.keys == [f"{PREFIX}/uav/1/sense/*"]
                mk = lambda bus, hub, i: SensingInput(bus, PREFIX, i, Sensing(), loop,  # noqa: E731
                                                      params=_params(), clock=clock, hub=hub)
                all_in = [mk(bus_all, hub_all, i) for i in (0, 1)]  # vehicle 2 has no input here
                one = mk(bus_one, hub_one, 1)
                last: dict[int, float] = {}  # id(input) -> newest applied target stamp

                def keep_last(key: int) -> Callable[[schema.SensedTarget], None]:
                    return lambda m: last.__setitem__(key, m.t_s)

                for si in (*all_in, one):
                    si.on_update = keep_last(id(si))
                hub_all.start()
                hub_one.start()
                threads = [*hub_all._threads, *hub_one._threads]
                assert len(threads) == 2 and all(th.is_alive() for th in threads)
                k = [0]

                def step() -> None:
                    k[0] += 1
                    clock.t = k[0] / 10.0
                    for si in (*all_in, one):
                        si.set_own_state(clock.t, pos[si.vehicle_id], np.zeros(3))
                    pub.publish(clock.t, pos, tgt)

                await _connect(step, lambda: one.stats.target_accepted > 0 and all_in[0].stats.target_accepted > 0)
                for _ in range(20):
                    step()
                    await _until(lambda: all(last.get(id(si), -1.0) >= clock.t - 1e-9 for si in (*all_in, one)),
                                 3.0, f"frame t={clock.t:.1f}")
                for si in (*all_in, one):
                    est = si.target_estimate(clock.t)
                    assert est is not None and est.usable
                    np.testing.assert_allclose(est.pos_enu_m, tgt, atol=0.5)
                    assert si.stats.rejected == 0 and si.stats.dropped_handover == 0
                assert hub_all.stats.unrouted > 0  # vehicle 2's samples reach the wildcard
                assert hub_one.stats.unrouted == 0  # and never the agent's hub
                assert hub_one.stats.received == one.stats.received
            assert not any(th.is_alive() for th in threads)
        finally:
            stub.close()

    asyncio.run(asyncio.wait_for(main(), 30.0))


def test_sensed_fleet_subscribes_once_for_the_fleet_or_per_own_vehicle() -> None:
    """The ground station flying every vehicle takes the fleet's sensing on one wildcard
    subscription; an agent flying vehicle 1 subscribes to vehicle 1's keys only."""
    mission = load_mission(Path(__file__).parent.parent / "config" / "missions" / "sensing_flower3.toml")
    prefix = sensing_prefix(mission)
    n = mission.fleet.count

    async def main() -> None:
        loop = asyncio.get_running_loop()
        with ZenohBus() as bus:
            with SensedFleet(bus, mission, range(n), loop, clock=lambda: 0.0) as fleet:
                assert fleet.hub.keys == [f"{prefix}/uav/*/sense/*"] and sorted(fleet.inputs) == list(range(n))
                assert all(th.is_alive() for th in fleet.hub._threads)
                threads = list(fleet.hub._threads)
                assert fleet.summary()["hub"]["unrouted"] == 0
            assert not any(th.is_alive() for th in threads)
            with SensedFleet(bus, mission, [1], loop, clock=lambda: 0.0) as agent:
                assert agent.hub.keys == [f"{prefix}/uav/1/sense/*"] and list(agent.inputs) == [1]

    asyncio.run(asyncio.wait_for(main(), 10.0))


def test_hub_lowers_the_gil_switch_interval_and_never_raises_it() -> None:
    before = sys.getswitchinterval()

    async def main() -> None:
        loop = asyncio.get_running_loop()
        with ZenohBus() as bus:
            sys.setswitchinterval(0.005)
            with SensingHub(bus, PREFIX, loop, switch_interval_s=0.001) as hub:
                hub.start()
                assert sys.getswitchinterval() == pytest.approx(0.001)
            with SensingHub(bus, PREFIX, loop, switch_interval_s=0.002) as hub:
                hub.start()
                assert sys.getswitchinterval() == pytest.approx(0.001)
        with pytest.raises(ValueError, match="switch_interval_s"):
            SensingHub(bus, PREFIX, loop, switch_interval_s=0.0)

    try:
        asyncio.run(asyncio.wait_for(main(), 10.0))
    finally:
        sys.setswitchinterval(before)
