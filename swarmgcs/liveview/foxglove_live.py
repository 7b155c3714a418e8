"""Foxglove live: the flight log's channels streamed with the Foxglove SDK's WebSocket server.

``swarmgcs start --foxglove [PORT]`` wraps the run's :class:`~swarmgcs.flightlog.FlightLog` (or
nothing, with ``--no-log``) in a :class:`FoxgloveTee`: every record written to flight.mcap is also
logged on a Foxglove channel of the same topic, JSON message encoding, with the same JSON Schema
(:func:`swarmgcs.flightlog.schema_for_topic`) and the same log time (``t_s``). So a layout made on
a recorded flight.mcap shows the live flight too (docs/foxglove_layout.json, docs/liveview.md).

The SDK's server runs on its own (Rust) threads; ``Channel.log`` only hands the encoded bytes
over, and is skipped while no client subscribes to the channel. Encoding is msgspec's (the same
as the flight log's).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Mapping, Sequence
from typing import Any

import msgspec
import numpy as np

from swarmgcs.flightlog import FlightLog, schema_for_topic

__all__ = ["DEFAULT_FOXGLOVE_PORT", "FoxgloveTee", "start_foxglove"]

log = logging.getLogger("swarmgcs.liveview.foxglove")

DEFAULT_FOXGLOVE_PORT = 8766


def _enc_hook(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, set | frozenset | tuple):
        return list(obj)
    return str(obj)


class FoxgloveTee:
    """``write``/``write_meta``/``aclose`` of a FlightLog, also streamed to Foxglove clients."""

    def __init__(self, inner: FlightLog | None, port: int = DEFAULT_FOXGLOVE_PORT, host: str = "127.0.0.1",
                 name: str = "swarmgcs") -> None:  # fmt: skip
        import foxglove

        self._fg = foxglove
        self.inner = inner
        self.server = foxglove.start_server(name=name, host=host, port=port)
        self.port = int(self.server.port)
        self._channels: dict[str, Any] = {}
        self._enc = msgspec.json.Encoder(enc_hook=_enc_hook)
        self._meta: tuple[float, bytes] | None = None
        self._meta_repeated = time.monotonic()
        self.logged = 0
        self.errors = 0

    def _channel(self, topic: str) -> Any:
        ch = self._channels.get(topic)
        if ch is None:
            name, schema = schema_for_topic(topic)
            ch = self._fg.Channel(
                topic,
                message_encoding="json",
                schema=self._fg.Schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode()),
            )
            self._channels[topic] = ch
        return ch

    def write(self, topic: str, t_s: float, msg: Mapping[str, Any]) -> bool:
        ok = self.inner.write(topic, t_s, msg) if self.inner is not None else True
        try:
            ch = self._channel(topic)
            if topic == "/run/meta" or ch.has_sinks():
                data = self._enc.encode(msg)
                if topic == "/run/meta":
                    self._meta = (t_s, data)
                ch.log(data, log_time=max(int(t_s * 1e9), 0))
                self.logged += 1
            now = time.monotonic()
            if now - self._meta_repeated > 1.0:  # once a second: for clients that joined after the start
                self._meta_repeated = now
                self.repeat_meta()
        except Exception as err:  # Foxglove is never worth a flight
            self.errors += 1
            if self.errors == 1:
                log.warning("foxglove: %s on %s: %s", type(err).__name__, topic, err)
        return ok

    def write_meta(self, t_s: float, *, mission: str, P: Sequence[Sequence[float]] | np.ndarray, c: float,
                   alpha: float, dim: int, vehicles: Sequence[int], **extra: Any) -> bool:  # fmt: skip
        if self.inner is not None:
            self.inner.write_meta(t_s, mission=mission, P=P, c=c, alpha=alpha, dim=dim, vehicles=vehicles, **extra)
        meta = {"mission": mission, "P": np.asarray(P, dtype=float).tolist(), "c": float(c), "alpha": float(alpha),
                "dim": int(dim), "vehicles": [int(v) for v in vehicles], **extra}  # fmt: skip
        inner, self.inner = self.inner, None
        try:
            return self.write("/run/meta", t_s, meta)
        finally:
            self.inner = inner

    def repeat_meta(self) -> None:
        """Log /run/meta again (a client that subscribed after the start gets it)."""
        if self._meta is not None:
            ch = self._channels.get("/run/meta")
            if ch is not None and ch.has_sinks():
                ch.log(self._meta[1], log_time=max(int(self._meta[0] * 1e9), 0))

    async def aclose(self, timeout_s: float = 30.0) -> None:
        try:
            if self.inner is not None:
                await self.inner.aclose(timeout_s)
        finally:
            try:
                self.server.stop()
            except Exception as err:
                log.warning("foxglove: stop: %s", err)


def start_foxglove(inner: FlightLog | None, port: int, *, quiet: bool = False) -> FlightLog | FoxgloveTee | None:
    """The tee on ``port`` (its URL printed), or ``inner`` alone if the server cannot start."""
    from swarmgcs.console import say

    try:
        tee = FoxgloveTee(inner, port)
    except Exception as err:  # no SDK, port taken: the flight goes on without it
        log.warning("foxglove off: %s: %s", type(err).__name__, err)
        if not quiet:
            say(f"swarmgcs: foxglove off: {type(err).__name__}: {err}")
        return inner
    log.info("foxglove live on ws://127.0.0.1:%d", tee.port)
    say(f"foxglove: ws://127.0.0.1:{tee.port}")
    return tee
