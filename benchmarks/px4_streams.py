"""What a vehicle streams before and after the ground station's stream plan (docs/px4.md).

Against a running PX4 SITL instance (or the bundled simulator) on its onboard link: counts every
message for ``--window`` seconds, sends ``swarmgcs.mavlink.rates.stream_plan`` (SET_MESSAGE_INTERVAL,
as ``swarmgcs start`` does after the first heartbeat), counts again and prints both tables and each
command's result.

    python benchmarks/px4_streams.py [--url udpin://127.0.0.1:14540] [--sysid 1] [--window 5]

PX4 v1.16 SITL (one SIH instance started as README "Flying real PX4" shows) must be
running; run it under the flight lock on a shared machine.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import time

from swarmgcs.mavlink import MavlinkConnection, VehicleLink
from swarmgcs.mavlink.rates import request_streams, stream_plan


async def _count(link: VehicleLink, window_s: float) -> dict[str, float]:
    c0 = collections.Counter(link.message_counts)
    await asyncio.sleep(window_s)
    c1 = collections.Counter(link.message_counts) - c0
    return {k: round(n / window_s, 1) for k, n in sorted(c1.items())}


async def main(url: str, sysid: int, window_s: float, control_rate_hz: float) -> None:
    async with MavlinkConnection(url, sysids={sysid}) as conn:  # decodes every frame: counts them all
        link = await conn.wait_vehicle(sysid, timeout_s=60.0)
        await asyncio.sleep(2.0)
        before = await _count(link, window_s)
        print(f"before: {sum(before.values()):.0f} msg/s", before)
        t0 = time.monotonic()
        results = await request_streams(link, stream_plan(control_rate_hz))
        print(f"plan sent in {time.monotonic() - t0:.2f} s:", results)
        await asyncio.sleep(1.0)
        after = await _count(link, window_s)
        print(f"after: {sum(after.values()):.0f} msg/s", after)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--url", default="udpin://127.0.0.1:14540")
    ap.add_argument("--sysid", type=int, default=1)
    ap.add_argument("--window", type=float, default=5.0)
    ap.add_argument("--control-rate", type=float, default=50.0)
    args = ap.parse_args()
    asyncio.run(main(args.url, args.sysid, args.window, args.control_rate))
