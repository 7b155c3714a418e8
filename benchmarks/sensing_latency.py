"""Zenoh sensing path: sample latency (publish -> estimator update) and sustained samples/s.

Two processes on loopback, as in a real run: a publisher child (the stub's side: ``sense()`` of
the UVDAR-like model; with ``--wire frame``, the default, one ``sense/frame`` message per vehicle
per frame as sitl_stub publishes; ``--wire separate``: one ``sense/target`` + one
``sense/neighbors`` message, as a UVDAR bridge may) listening on ``tcp/127.0.0.1:<free port>``,
and this process (the ground station's side: a ``ZenohBus`` connected to it, one
:class:`swarmgcs.sensing.SensingInput` + estimator per vehicle). Multicast scouting is off. Two
ground-station paths (``--path``), each in a run of its own, with the same publisher:

- ``hub``: one :class:`swarmgcs.sensing_hub.SensingHub` (one wildcard subscription, one thread taking
  the samples off it in batches, one loop wake-up per batch, the batch's target samples applied at
  once, vectorised over vehicles): what ``swarmgcs start`` uses (:class:`swarmgcs.inputs.SensedFleet`);
- ``per-key``: each input's own subscriptions (a zenoh-python callback thread each) and one
  consumer task per vehicle (``SensingInput.run``): the path before the hub.

The timebase is the host's CLOCK_MONOTONIC (shared by both processes): each message is stamped
with ``time.monotonic()`` just before its ``put``, and the latency is ``time.monotonic()`` when the
estimator has applied its target sample minus that stamp. It includes Zenoh (serialisation, TCP
loopback, the subscriber thread), the hand-over into the event loop and the Kalman update.
Also the frame age: applied minus the frame's sensing instant (the publisher's ``sense()`` call),
which adds the time the publisher takes to put the frame's messages before this one ("put span":
first put to last, p50). ``--stages`` also splits the latency (target samples of the paced
phase): put -> the hub's thread has the batch holding the sample (Zenoh, the thread's wake-up,
the GIL; per-key: the callback has it), -> its turn in the batch (the samples before it routed
and decoded), -> decoded, checked, handed over, -> taken by the loop (the wake-up, the GIL, the
inputs before it), -> applied (the batch's Kalman steps); it adds one decode per sample, so take
the headline figures from a run without it. "Samples" below are target samples and neighbour
sets (a frame message carries one of each).

Phases for each N in (10, 100):
- ``paced``: frames at the sensing rate (10 Hz) for ``--paced-s`` seconds: latency p50/p99/max;
- ``flood``: frames back to back for ``--flood-s`` seconds: samples/s the ground station sustains
  (target updates + neighbour sets applied per second), with what was dropped or rejected.
Also the stub-side cost of one full ``SensingPublisher.publish`` frame (sense + encode + put).

As swarmgcs does once it is up, the ground-station side freezes its start-up heap before the
phases (``gc.collect()``, ``gc.freeze()``; ``--no-gc-freeze`` keeps it in the collector's
generations), and the hub gathers a frame's burst with its default gaps (``--hub-gather-ms GAP
MAX`` to change them, ``0 0`` to hand each batch over at once).

Reproduce:  python benchmarks/sensing_latency.py [--n 10 100] [--path per-key hub] [--paced-s 5]
            [--flood-s 3] [--stages] [--hub-switch-ms 0] [--express] [--wire frame|separate]
            [--hub-gather-ms 0.2 3] [--no-gc-freeze]
The last line printed is one JSON object with all figures.
"""

from __future__ import annotations

import argparse
import asyncio
import bisect
import contextlib
import gc
import importlib.metadata
import json
import logging
import math
import os
import platform
import socket
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from sitl_stub.sensing import SensingPublisher, SensorParams, sense
from swarmgcs import schema
from swarmgcs.bus import ZenohBus, zenoh_config
from swarmgcs.config import Sensing
from swarmgcs.estimation import EstimatorParams
from swarmgcs.sensing import SensingInput
from swarmgcs.sensing_hub import GATHER_GAP_S, GATHER_MAX_S, SensingHub

PREFIX = "swarm/bench-sensing"
PATHS = ("per-key", "hub")
WIRES = ("frame", "separate")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _positions(n: int) -> tuple[np.ndarray, np.ndarray]:
    """N vehicles on a 7.5 m ring around a target, 2.5-3 m apart for small N (neighbours seen)."""
    ang = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    r = max(7.5, 2.8 * n / (2 * np.pi))
    pos = np.column_stack([r * np.cos(ang), r * np.sin(ang), np.full(n, 10.0)])
    return pos, np.array([0.0, 0.0, 10.0])


# ------------------------------------------------------------------------------------------ publisher
def run_publisher(endpoint: str, n: int, paced_s: float, flood_s: float, rate_hz: float, express: bool,
                  wire: str) -> None:
    """Child process: wait for "go" on stdin, then the paced and flood phases."""
    session = zenoh.open(zenoh_config([endpoint], []))
    if wire == "frame":
        pubs_f = [session.declare_publisher(schema.key_sense_frame(PREFIX, i), express=express) for i in range(n)]
    else:
        pubs_t = [session.declare_publisher(schema.key_sense_target(PREFIX, i), express=express) for i in range(n)]
        pubs_n = [session.declare_publisher(schema.key_sense_neighbors(PREFIX, i), express=express)
                  for i in range(n)]
    pos, tgt = _positions(n)
    params = SensorParams(dropout_prob=0.0)
    rng = np.random.default_rng(0)
    print("ready", flush=True)
    sys.stdin.readline()

    spans_s: list[float] = []  # paced frames: first put's stamp to the last put's return
    starts_s: list[float] = []  # paced frames: the sensing instant (just before sense())

    def frame(phase: str) -> int:
        """One sensor frame; returns the samples sent (a target and a neighbour set per vehicle)."""
        t_sense = time.monotonic()
        f = sense(t_sense, pos, tgt, params, rng)
        t_first = time.monotonic()
        for i in range(n):
            rel = f.target_rel_m[i]
            nb = [schema.Neighbor(id=int(j), rel_pos_enu_m=(float(f.neighbor_rel_m[i, j, 0]),
                                                             float(f.neighbor_rel_m[i, j, 1]),
                                                             float(f.neighbor_rel_m[i, j, 2])))
                  for j in np.flatnonzero(f.neighbor_mask[i])]
            rel3 = (float(rel[0]), float(rel[1]), float(rel[2]))
            t = time.monotonic()
            if wire == "frame":
                pubs_f[i].put(schema.encode(schema.SensedFrame(
                    t_s=t, sender=phase, id=i, rel_pos_enu_m=rel3, range_sigma_m=float(f.range_sigma_m[i]),
                    bearing_sigma_rad=f.bearing_sigma_rad, valid=True, neighbors=nb)))
                continue
            pubs_t[i].put(schema.encode(schema.SensedTarget(
                t_s=t, sender=phase, id=i, rel_pos_enu_m=rel3,
                range_sigma_m=float(f.range_sigma_m[i]), bearing_sigma_rad=f.bearing_sigma_rad, valid=True)))
            pubs_n[i].put(schema.encode(schema.SensedNeighbors(t_s=time.monotonic(), sender=phase, id=i,
                                                                neighbors=nb)))
        if phase == "paced":
            spans_s.append(time.monotonic() - t_first)
            starts_s.append(t_sense)
        return 2 * n

    sent = {"paced": 0, "flood": 0}
    t0 = time.monotonic()
    k = 0
    while time.monotonic() - t0 < paced_s:
        due = t0 + k / rate_hz
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)  # pacing the publisher, not synchronising with anything
        sent["paced"] += frame("paced")
        k += 1
    t1 = time.monotonic()
    while time.monotonic() - t1 < flood_s:
        sent["flood"] += frame("flood")
    flood_wall = time.monotonic() - t1
    spans = sorted(spans_s) or [math.nan]
    print(json.dumps({"sent": sent, "flood_wall_s": flood_wall,
                      "frame_put_span_ms_p50": round(spans[len(spans) // 2] * 1e3, 3),
                      "frame_put_span_ms_max": round(spans[-1] * 1e3, 3), "frame_starts_s": starts_s}), flush=True)
    sys.stdin.readline()  # keep the session up until the parent has drained
    for p in (pubs_f if wire == "frame" else [*pubs_t, *pubs_n]):
        p.undeclare()
    session.close()


# ------------------------------------------------------------------------------------------ subscriber
def _publisher_frame_cost(n: int, frames: int = 50) -> float:
    """ms per SensingPublisher.publish frame (sense + encode + put) with no subscriber."""
    ep = f"tcp/127.0.0.1:{_free_port()}"
    pos, tgt = _positions(n)
    with SensingPublisher(PREFIX + "/cost", n, SensorParams(rate_hz=1e9), listen=[ep]) as pub:
        pub.publish(0.0, pos, tgt)
        t0 = time.perf_counter()
        for k in range(frames):
            pub.publish(1.0 + k, pos, tgt)
        return (time.perf_counter() - t0) / frames * 1e3


_batch_t = threading.local()  # when the hub's thread got the batch it is delivering (--stages)


class _TracedHub(SensingHub):
    """A SensingHub that stamps each batch as its thread gets it (``--stages`` only)."""

    def deliver(self, samples: Any) -> None:
        _batch_t.t = time.monotonic()
        super().deliver(samples)


class _Traced(SensingInput):
    """A SensingInput that stamps each target sample at every stage (``--stages`` only: the extra
    decode in the subscriber's thread costs a few µs per sample). trace[t_s] = [the hub's thread has
    the batch (per-key: the callback has the sample), its turn in the batch, handed over, taken by
    the loop]; the hook adds the applied time."""

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.trace: dict[float, list[float]] = {}

    def _receive(self, sample: Any, kind: Any) -> bool:
        t_cb = time.monotonic()
        wake = super()._receive(sample, kind)
        if kind is schema.SensedTarget or kind is schema.SensedFrame:
            t_done = time.monotonic()
            try:
                raw = bytes(sample.payload.to_bytes())
                m: schema.SensedTarget | schema.SensedFrame = (
                    schema.decode(raw, schema.SensedFrame) if kind is schema.SensedFrame
                    else schema.decode(raw, schema.SensedTarget))
            except schema.SchemaError:
                return wake
            self.trace[m.t_s] = [getattr(_batch_t, "t", t_cb), t_cb, t_done]
        return wake

    def _stamp_handover(self) -> None:
        t = time.monotonic()
        with self._lock:
            items = [*self._queue._queue, *self._handover]  # type: ignore[attr-defined]
        for m in items:
            tr = self.trace.get(m.t_s) if isinstance(m, schema.SensedTarget) else None
            if tr is not None and len(tr) == 3:
                tr.append(t)

    def _transfer(self) -> None:
        self._stamp_handover()
        super()._transfer()

    def _take(self) -> list[schema.SensedTarget]:
        self._stamp_handover()
        return super()._take()


async def bench(n: int, path: str, paced_s: float, flood_s: float, rate_hz: float,
                stages: bool = False, express: bool = False, hub_switch_s: float | None = None,
                wire: str = "frame", gc_freeze: bool = True, gather_s: tuple[float, float] | None = None,
                ) -> dict[str, Any]:
    ep = f"tcp/127.0.0.1:{_free_port()}"
    child = await asyncio.create_subprocess_exec(
        sys.executable, __file__, "--publisher", ep, "--n", str(n), "--paced-s", str(paced_s),
        "--flood-s", str(flood_s), "--rate", str(rate_hz), "--wire", wire, *(["--express"] if express else []),
        stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE)
    assert child.stdin is not None and child.stdout is not None
    loop = asyncio.get_running_loop()
    try:
        line = (await asyncio.wait_for(child.stdout.readline(), 20.0)).decode()
        if line.strip() != "ready":
            raise RuntimeError(f"publisher did not start: {line!r}")
        lat: dict[str, list[float]] = {"paced": [], "flood": []}
        paced_pairs: list[tuple[float, float]] = []  # (put stamp, applied) of paced target samples
        first_last: dict[str, list[float]] = {"paced": [math.inf, -math.inf], "flood": [math.inf, -math.inf]}
        params = EstimatorParams(b_v_m_s=0.3, b_a_m_s2=0.3, stale_s=0.5)
        pos, _ = _positions(n)
        hub_kind = _TracedHub if stages else SensingHub
        gap_s, max_s = (GATHER_GAP_S, GATHER_MAX_S) if gather_s is None else gather_s
        with ZenohBus((), [ep]) as bus, hub_kind(bus, PREFIX, loop, switch_interval_s=hub_switch_s,
                                                 gather_gap_s=gap_s, gather_max_s=max_s) as hub:
            kind = _Traced if stages else SensingInput
            inputs = [kind(bus, PREFIX, i, Sensing(), loop, params=params, clock=time.monotonic,
                           queue_size=16, hub=hub if path == "hub" else None) for i in range(n)]
            if path == "hub":
                hub.start()

            at_flood: list[int] = []  # samples applied (target + neighbours) when the flood began

            def applied() -> int:
                return sum(st.target_accepted + st.neighbors_accepted for st in (si.stats for si in inputs))

            stage_rows: list[list[float]] = []  # paced: [put, batch, its turn, handed over, taken, applied]

            def hook(m: schema.SensedTarget) -> None:
                now = time.monotonic()
                lat[m.sender].append(now - m.t_s)
                if m.sender == "paced":
                    paced_pairs.append((m.t_s, now))
                if stages and m.sender == "paced":
                    tr = inputs[m.id].trace.pop(m.t_s, None)  # type: ignore[attr-defined]
                    if tr is not None and len(tr) == 4:
                        stage_rows.append([m.t_s, *tr, now])
                fl = first_last[m.sender]
                fl[0], fl[1] = min(fl[0], now), max(fl[1], now)
                if m.sender == "flood" and not at_flood:
                    at_flood.append(applied())

            for si in inputs:
                si.on_update = hook

            async def own_state() -> None:  # telemetry stand-in: own position at 20 Hz
                while True:
                    t = time.monotonic()
                    for i, si in enumerate(inputs):
                        si.set_own_state(t, pos[i], np.zeros(3))
                    await asyncio.sleep(0.05)

            async def until(pred: Callable[[], bool], timeout_s: float) -> None:
                """Poll a condition that has no callback, bounded."""
                async with asyncio.timeout(timeout_s):
                    while not pred():  # noqa: ASYNC110 - no event to wait on (Zenoh link state, queues)
                        await asyncio.sleep(0.01)

            await until(lambda: bool(list(bus.session.info.peers_zid())), 10.0)  # link to the publisher up
            if gc_freeze:  # as swarmgcs does once it is up (swarmgcs.heap, swarmgcs.supervisor.runner)
                gc.collect()
                gc.freeze()
            async with asyncio.TaskGroup() as tg:
                # the old path applies samples in one task per vehicle; the hub applies them on arrival
                tasks = [tg.create_task(si.run(), name=f"uav{si.vehicle_id}.sensing")
                         for si in inputs if path == "per-key"]
                tasks.append(tg.create_task(own_state(), name="bench.own_state"))
                child.stdin.write(b"go\n")
                await child.stdin.drain()
                done = await asyncio.wait_for(child.stdout.readline(), paced_s + flood_s + 60.0)
                report = json.loads(done)
                # what is still in flight gets applied (or goes stale) before the counters are read
                with contextlib.suppress(TimeoutError):
                    await until(lambda: not any(si.queue_size or si.pending_handover for si in inputs), 5.0)
                for t in tasks:
                    t.cancel()
            stats = [si.stats for si in inputs]
            applied_in_flood = applied() - (at_flood[0] if at_flood else 0)
            for si in inputs:
                si.close()
        child.stdin.write(b"bye\n")
        await child.stdin.drain()
    finally:
        gc.unfreeze()  # each run starts from the same heap
        try:
            await asyncio.wait_for(child.wait(), 10.0)
        except TimeoutError:
            child.kill()
            await child.wait()

    def pct(xs: list[float], q: float) -> float:
        return round(float(np.percentile(xs, q)) * 1e3, 3) if xs else math.nan

    stage_figs: dict[str, Any] = {}
    if stages and stage_rows:
        a = np.array(stage_rows)
        names = ["put->thread_has_batch", "->its_turn_in_batch", "->decoded_handed_over", "->taken_by_loop",
                 "->applied", "total"]
        d = [*(a[:, k + 1] - a[:, k] for k in range(5)), a[:, 5] - a[:, 0]]
        stage_figs = {nm: {"p50": pct(list(x), 50), "p99": pct(list(x), 99), "max": pct(list(x), 100)}
                      for nm, x in zip(names, d, strict=True)}
        stage_figs["samples"] = len(stage_rows)

    # frame age: applied minus the frame's sensing instant (includes the publisher's span of puts)
    starts = sorted(report.get("frame_starts_s", []))
    ages = [now - starts[k] for t_put, now in paced_pairs if (k := bisect.bisect_right(starts, t_put) - 1) >= 0]
    sent = report["sent"]
    tot = {k: sum(getattr(s, k) for s in stats) for k in (
        "received", "target_accepted", "neighbors_accepted", "stale", "dropped_oldest", "dropped_handover",
        "out_of_order", "malformed", "no_own_state")}
    flood_applied = len(lat["flood"])
    fl = first_last["flood"]
    flood_span = max(fl[1] - fl[0], 1e-9) if flood_applied else math.nan
    paced_targets = len(lat["paced"])
    return {
        "vehicles": n,
        "path": path,
        "express": express,
        "wire": wire,
        "switch_interval_ms": round(sys.getswitchinterval() * 1e3, 3),
        "gc_freeze": gc_freeze,
        "hub_gather_ms": [round(gap_s * 1e3, 3), round(max_s * 1e3, 3)] if path == "hub" else None,
        "paced_rate_hz": rate_hz,
        "paced_samples": sent["paced"],
        "paced_target_updates": paced_targets,
        "latency_ms_p50": pct(lat["paced"], 50),
        "latency_ms_p99": pct(lat["paced"], 99),
        "latency_ms_max": pct(lat["paced"], 100),
        "frame_age_ms_p50": pct(ages, 50),
        "frame_age_ms_p99": pct(ages, 99),
        "flood_sent": sent["flood"],
        "flood_publish_per_s": round(sent["flood"] / report["flood_wall_s"]),
        "flood_target_updates": flood_applied,
        "flood_target_updates_per_s": round(flood_applied / flood_span) if flood_applied else 0,
        "flood_applied_samples_per_s": round(applied_in_flood / flood_span) if flood_applied else 0,
        "flood_latency_ms_p50": pct(lat["flood"], 50),
        "flood_latency_ms_p99": pct(lat["flood"], 99),
        "received": tot["received"],
        "dropped_oldest": tot["dropped_oldest"],
        "dropped_handover": tot["dropped_handover"],
        "rejected_stale": tot["stale"],
        "rejected_other": tot["out_of_order"] + tot["malformed"] + tot["no_own_state"],
        "stub_publish_frame_ms": round(_publisher_frame_cost(n), 3),
        "publisher_frame_put_span_ms_p50": report.get("frame_put_span_ms_p50"),
        "publisher_frame_put_span_ms_max": report.get("frame_put_span_ms_max"),
        **({"stages_ms": stage_figs} if stages else {}),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--publisher", metavar="ENDPOINT", help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, nargs="*", default=[10, 100])
    ap.add_argument("--path", nargs="*", choices=PATHS, default=list(PATHS),
                    help="hub: one SensingHub for every vehicle (what swarmgcs uses); per-key: each "
                         "SensingInput's own subscriptions and a consumer task (the path before the hub)")
    ap.add_argument("--paced-s", type=float, default=5.0)
    ap.add_argument("--flood-s", type=float, default=3.0)
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--express", action="store_true", help="publish with Zenoh's express flag (no batching)")
    ap.add_argument("--wire", choices=WIRES, default="frame",
                    help="frame: one sense/frame message per vehicle and frame, as sitl_stub publishes; "
                         "separate: a sense/target and a sense/neighbors message (as a UVDAR bridge may)")
    ap.add_argument("--hub-switch-ms", type=float, default=0.0,
                    help="lower the GIL switch interval to this for the hub runs (SensingHub switch_interval_s; "
                         "default 0: Python's own, 5 ms, as swarmgcs runs); restored after each hub run")
    ap.add_argument("--hub-gather-ms", type=float, nargs=2, metavar=("GAP", "MAX"),
                    help="the hub thread's burst gathering (SensingHub gather_gap_s, gather_max_s; default: "
                         "the hub's, as swarmgcs runs; 0 0: hand each batch over at once)")
    ap.add_argument("--no-gc-freeze", action="store_true",
                    help="keep the start-up heap in the collector's generations (swarmgcs freezes it once up)")
    ap.add_argument("--stages", action="store_true",
                    help="also time each stage of the path (adds a decode per sample in Zenoh's thread)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)  # per-sample rejection warnings would flood the output
    if args.publisher:
        run_publisher(args.publisher, args.n[0], args.paced_s, args.flood_s, args.rate, args.express, args.wire)
        return

    rows = []
    zv = importlib.metadata.version("eclipse-zenoh")
    print(f"sensing latency: loopback Zenoh {zv}, python {platform.python_version()}, {platform.machine()}, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    print(f"{'N':>5} {'path':>8} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'flood applied/s':>16} "
          f"{'flood sent/s':>13} {'dropped':>8} {'stale':>7} {'stub frame ms':>14} {'age p50/p99 ms':>15} "
          f"{'put span ms':>12}")
    for n, path in [(n, path) for n in args.n for path in args.path]:
        before = sys.getswitchinterval()
        try:
            row = asyncio.run(bench(n, path, args.paced_s, args.flood_s, args.rate, args.stages, args.express,
                                    args.hub_switch_ms / 1e3 if args.hub_switch_ms > 0 else None, args.wire,
                                    gc_freeze=not args.no_gc_freeze,
                                    gather_s=None if args.hub_gather_ms is None
                                    else (args.hub_gather_ms[0] / 1e3, args.hub_gather_ms[1] / 1e3)))
        finally:
            sys.setswitchinterval(before)
        rows.append(row)
        print(f"{n:>5} {path:>8} {row['latency_ms_p50']:>8.2f} {row['latency_ms_p99']:>8.2f} "
              f"{row['latency_ms_max']:>8.2f} {row['flood_applied_samples_per_s']:>16,} "
              f"{row['flood_publish_per_s']:>13,} "
              f"{row['dropped_oldest'] + row['dropped_handover']:>8} {row['rejected_stale']:>7} "
              f"{row['stub_publish_frame_ms']:>14.2f} "
              f"{row['frame_age_ms_p50']:>7.2f}/{row['frame_age_ms_p99']:<7.2f} "
              f"{row['publisher_frame_put_span_ms_p50']:>12.2f}")
        for name, fig in row.get("stages_ms", {}).items():
            if isinstance(fig, dict):
                print(f"      {name:<24} p50 {fig['p50']:7.2f}  p99 {fig['p99']:7.2f}  max {fig['max']:7.2f} ms")
    cmd = "python " + " ".join(["benchmarks/sensing_latency.py", *sys.argv[1:]])
    print(json.dumps({"benchmark": "sensing_latency", "command": cmd, "python": platform.python_version(),
                      "zenoh": zv, "cpus": os.cpu_count(), "load_average_1min": round(os.getloadavg()[0], 2),
                      "results": rows}))


if __name__ == "__main__":
    main()
