"""Ground truth on Zenoh (docs/zenoh.md): ``target/truth``, ``uav/<id>/truth``, ``clock`` under a prefix.

Loopback only by default: multicast scouting is off and the session uses only the explicit
``tcp/127.0.0.1:PORT`` listen / connect endpoints it is given. For a multi-machine swarm, pass the
``zenohd`` router's endpoint as ``connect`` (e.g. ``tcp/10.0.0.2:7447``) and ``mode = "client"``.

Payloads are :mod:`swarmgcs.schema` Structs (versioned, JSON, with ``t_s`` in sim time and a
``sender``). Publishing happens from the event loop (``put`` is a quick, non-blocking call into
zenoh's runtime); this bridge declares no subscribers, so no foreign-thread callbacks exist.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from types import TracebackType
from typing import Any

import zenoh

from swarmgcs import schema
from swarmgcs.bus import zenoh_config

__all__ = ["TruthPublisher"]

log = logging.getLogger("sitl_stub.zenoh")


class TruthPublisher:
    """A Zenoh session publishing the stub's ground truth; use as a context manager."""

    def __init__(self, prefix: str, n_vehicles: int, *, listen: Sequence[str], connect: Sequence[str],
                 mode: str = "peer", sender: str = "sitl_stub", security: Any = None) -> None:
        self.prefix = prefix.rstrip("/")
        self.sender = sender
        self._conf = zenoh_config(listen, connect, mode=mode, security=security)
        self._n = n_vehicles
        self._session: zenoh.Session | None = None
        self._pub_target: zenoh.Publisher | None = None
        self._pub_clock: zenoh.Publisher | None = None
        self._pub_uav: list[zenoh.Publisher] = []
        self.published = 0

    @property
    def session(self) -> zenoh.Session | None:
        """The open session (None when closed): other stub publishers share it and its endpoints."""
        return self._session

    def __enter__(self) -> TruthPublisher:
        self._session = zenoh.open(self._conf)
        s = self._session
        self._pub_target = s.declare_publisher(schema.key_target_truth(self.prefix))
        self._pub_clock = s.declare_publisher(schema.key_clock(self.prefix))
        self._pub_uav = [s.declare_publisher(schema.key_vehicle_truth(self.prefix, i)) for i in range(self._n)]
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        pubs = [p for p in (self._pub_target, self._pub_clock, *self._pub_uav) if p is not None]
        for p in pubs:
            try:
                p.undeclare()
            except Exception:  # closing must not fail the shutdown
                log.debug("undeclare failed", exc_info=True)
        self._pub_target = self._pub_clock = None
        self._pub_uav = []
        if self._session is not None:
            try:
                self._session.close()
            finally:
                self._session = None

    def _put(self, pub: zenoh.Publisher | None, msg: schema.TargetTruth | schema.VehicleTruth | schema.Clock) -> None:
        if pub is None:
            return
        try:
            pub.put(schema.encode(msg))
            self.published += 1
        except Exception:  # a Zenoh hiccup must not stop the simulation
            log.warning("zenoh put failed", exc_info=True)

    def clock(self, t_s: float, speed: float) -> None:
        self._put(self._pub_clock, schema.Clock(t_s=t_s, sender=self.sender, speed=speed))

    def target(self, msg: schema.TargetTruth) -> None:
        self._put(self._pub_target, msg)

    def vehicle(self, i: int, msg: schema.VehicleTruth) -> None:
        if 0 <= i < len(self._pub_uav):
            self._put(self._pub_uav[i], msg)
