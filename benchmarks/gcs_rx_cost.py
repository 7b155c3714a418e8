"""CPU the ground station's MAVLink receive path spends per vehicle-second, piece by piece.

- decode: one vehicle-second of PX4 v1.16's onboard streams (sitl_stub/streams.py STREAMS, one
  frame per datagram) through ``MavlinkCodec.decode``: every frame parsed, or unread ids skipped
  by their header (``wanted=USED_MESSAGE_IDS``), and the set the ground station asks for
  (``swarmgcs/mavlink/rates.py`` ``stream_plan``) with the skip;
- wake-up: ``Transport.recv_batch`` woken once per datagram (a producer feeding one per loop turn).

    python benchmarks/gcs_rx_cost.py

Pure CPU in one process (no sockets, no flight lock needed); process time, best of 5 rounds.
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from sitl_stub.streams import STREAMS
from swarmgcs.mavlink import MavlinkCodec
from swarmgcs.mavlink.rates import USED_MESSAGE_IDS, stream_plan
from swarmgcs.mavlink.transport import Transport
from swarmgcs.mavlink.urls import parse_url


def _dummy(msg_id: int) -> Any:
    cls = mavlink2.mavlink_map[msg_id]
    args: list[Any] = []
    for name in cls.fieldnames:
        alen = cls.array_lengths[cls.ordered_fieldnames.index(name)]
        ftype = cls.fieldtypes[cls.fieldnames.index(name)]
        args.append(b"x" if ftype == "char" else [1] * alen if alen else 1)
    return cls(*args)


def _one_second(rates_hz: dict[int, float]) -> list[bytes]:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    frames: list[bytes] = []
    for msg_id, hz in rates_hz.items():
        if hz > 0 and msg_id in mavlink2.mavlink_map:
            frames += [bytes(_dummy(msg_id).pack(mav))] * round(hz)
    return frames


def decode_ms(frames: list[bytes], wanted: frozenset[int] | None) -> float:
    best = float("inf")
    for _ in range(5):
        codec = MavlinkCodec()
        t0 = time.process_time()
        for f in frames:
            codec.decode(f, wanted=wanted)
        best = min(best, time.process_time() - t0)
    return best * 1e3


class _QueueOnly(Transport):
    def send(self, data: bytes, addr: Any = None) -> bool:
        return True

    async def aclose(self) -> None:
        self._mark_closed("closed")


async def _wake_us(n: int = 50_000) -> float:
    t = _QueueOnly(parse_url("udpin://127.0.0.1:1"))
    loop = asyncio.get_running_loop()

    async def consumer() -> None:
        got = 0
        while got < n:
            got += len(await t.recv_batch(32, timeout_s=1.0))

    def produce(k: int) -> None:
        t._feed(b"x", None)
        if k < n - 1:
            loop.call_soon(produce, k + 1)

    task = asyncio.create_task(consumer())
    await asyncio.sleep(0)
    t0 = time.process_time()
    loop.call_soon(produce, 0)
    await task
    return (time.process_time() - t0) / n * 1e6


def main() -> None:
    full = {s.msg_id: s.onboard_hz for s in STREAMS}
    asked = {**full, **dict(stream_plan(50.0))}
    rows = [("PX4 onboard set, every frame decoded", full, None),
            ("PX4 onboard set, unread ids skipped", full, USED_MESSAGE_IDS),
            ("asked-for set (stream_plan), skipped", asked, USED_MESSAGE_IDS)]
    for label, rates, wanted in rows:
        frames = _one_second(rates)
        print(f"decode  {label:38s} {len(frames):4d} frames: {decode_ms(frames, wanted):5.2f} ms CPU per vehicle-s")
    wake = min(asyncio.run(_wake_us()) for _ in range(3))
    print(f"wake-up Transport.recv_batch, one datagram per wake-up: {wake:.2f} us CPU")


if __name__ == "__main__":
    main()
