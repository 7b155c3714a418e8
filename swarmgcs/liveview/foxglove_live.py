"""Foxglove live: the flight log's channels streamed with the Foxglove SDK's WebSocket server.

``swarmgcs start --foxglove [PORT]`` wraps the run's :class:`~swarmgcs.flightlog.FlightLog` (or
nothing, with ``--no-log``) in a :class:`FoxgloveTee`: every record written to flight.mcap is also
logged on a Foxglove channel of the same topic, JSON message encoding, with the same JSON Schema
(:func:`swarmgcs.flightlog.schema_for_topic`) and the same log time (``t_s``). So a layout made on
a recorded flight.mcap shows the live flight too (docs/foxglove_layout.json, docs/liveview.md).

Besides the flight log's channels, the tee publishes ``/scene`` (``foxglove.SceneUpdate``, live
only, 5 Hz wall clock while a client subscribes): each vehicle as a sphere with its name, coloured
by mission state, the target, and the distancing (s = 1), balance (s = 1 + 1/α) and containment
(s = c²) ellipses around it (the x–y section of P through the target), for the 3D panel.

The SDK's server runs on its own (Rust) threads; ``Channel.log`` only hands the encoded bytes
over, and is skipped while no client subscribes to the channel. Encoding is msgspec's (the same
as the flight log's).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from swarmgcs.flightlog import FlightLog, schema_for_topic
from swarmgcs.liveview.snapshot import json_default

__all__ = ["DEFAULT_FOXGLOVE_PORT", "FoxgloveTee", "start_foxglove"]

log = logging.getLogger("swarmgcs.liveview.foxglove")

DEFAULT_FOXGLOVE_PORT = 8766




_STATE_RGB = {"CAPTURE": (0.56, 0.14, 0.67), "HOLD": (0.98, 0.75, 0.18), "END": (0.43, 0.30, 0.25),
              "DONE": (0.62, 0.62, 0.62), "LOST": (0.0, 0.0, 0.0), "FAILED": (0.72, 0.11, 0.11)}  # fmt: skip
_ELLIPSE_RGB = {"distancing": (0.83, 0.18, 0.18), "balance": (0.18, 0.49, 0.20), "containment": (0.08, 0.40, 0.75)}


class FoxgloveTee:
    """``write``/``write_meta``/``aclose`` of a FlightLog, also streamed to Foxglove clients."""

    def __init__(
        self,
        inner: FlightLog | None,
        port: int | None = DEFAULT_FOXGLOVE_PORT,
        host: str = "127.0.0.1",
        name: str = "swarmgcs",
        *,
        scene_period_s: float = 0.2,
        scene_clock: str = "wall",
    ) -> None:
        import foxglove

        self._fg = foxglove
        self.inner = inner
        # port None: no server (the channels go to whatever sink is open, e.g. foxglove.open_mcap)
        self.server = foxglove.start_server(name=name, host=host, port=port) if port is not None else None
        self.port = int(self.server.port) if self.server is not None else 0
        self._scene_period_s = scene_period_s
        self._scene_on_sim = scene_clock == "sim"
        self._channels: dict[str, Any] = {}
        self._enc = msgspec.json.Encoder(enc_hook=json_default)
        self._meta: tuple[float, bytes] | None = None
        self._meta_repeated = time.monotonic()
        self.logged = 0
        self.errors = 0
        self._scene_ch: Any = None
        self._scene_t = 0.0
        self._ellipses: list[tuple[str, np.ndarray]] = []  # (name, unit-free x–y outline at that level)
        self._pos: dict[int, tuple[list[float], str]] = {}  # vehicle -> (pos_enu_m, mission_state)
        self._target: list[float] | None = None
        self._t_s = 0.0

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

    def write(self, topic: str, t_s: float, msg: Mapping[str, Any], raw: bytes | None = None) -> bool:
        ok = self.inner.write(topic, t_s, msg) if self.inner is not None else True
        try:
            ch = self._channel(topic)
            if topic == "/run/meta" or ch.has_sinks():
                data = raw if raw is not None else self._enc.encode(msg)
                if topic == "/run/meta":
                    self._meta = (t_s, data)
                ch.log(data, log_time=max(int(t_s * 1e9), 0))
                self.logged += 1
            self._t_s = t_s
            if topic in {"/target/truth", "/target/estimate"}:
                self._target = list(msg["pos_enu_m"])
            elif topic.endswith("/telemetry") and topic.startswith("/vehicle/"):
                self._pos[int(topic.split("/")[2])] = (list(msg["pos_enu_m"]), str(msg.get("mission_state")))
            now = time.monotonic()
            clock = t_s if self._scene_on_sim else now
            if clock - self._scene_t >= self._scene_period_s or clock < self._scene_t:
                self._scene_t = clock
                self._scene()
            if self.server is not None and now - self._meta_repeated > 1.0:  # for clients that joined late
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
        from swarmgcs.liveview.snapshot import levels

        pxy = np.asarray(P, dtype=float)[:2, :2]
        ang = np.linspace(0.0, 2.0 * np.pi, 73)
        circle = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        for name, lvl in levels(alpha, c).items():  # points z with zᵀ P_xy z = lvl
            scale = np.sqrt(lvl / np.einsum("ij,jk,ik->i", circle, pxy, circle))
            self._ellipses.append((name, circle * scale[:, None]))
        meta = {"mission": mission, "P": np.asarray(P, dtype=float).tolist(), "c": float(c), "alpha": float(alpha),
                "dim": int(dim), "vehicles": [int(v) for v in vehicles], **extra}  # fmt: skip
        inner, self.inner = self.inner, None
        try:
            return self.write("/run/meta", t_s, meta)
        finally:
            self.inner = inner

    def _scene(self) -> None:
        fg = self._fg
        if self._scene_ch is None:
            self._scene_ch = fg.channels.SceneUpdateChannel("/scene")
        if not self._scene_ch.has_sinks():
            return
        m = fg.messages
        ts = m.Timestamp(sec=int(self._t_s), nsec=int((self._t_s % 1.0) * 1e9))

        def pose(p: Sequence[float]) -> Any:
            return m.Pose(position=m.Vector3(x=p[0], y=p[1], z=p[2]), orientation=m.Quaternion(x=0, y=0, z=0, w=1))

        ents = []
        for vid, (p, state) in sorted(self._pos.items()):
            r, g, b = _STATE_RGB.get(state, (0.4, 0.5, 0.55))
            ents.append(m.SceneEntity(
                timestamp=ts, frame_id="enu", id=f"uav{vid}",
                spheres=[m.SpherePrimitive(pose=pose(p), size=m.Vector3(x=0.7, y=0.7, z=0.3),
                                           color=m.Color(r=r, g=g, b=b, a=1.0))],
                texts=[m.TextPrimitive(pose=pose([p[0], p[1], p[2] + 0.6]), billboard=True, font_size=14.0,
                                       scale_invariant=True, color=m.Color(r=0, g=0, b=0, a=1), text=f"uav{vid}")],
            ))  # fmt: skip
        if self._target is not None:
            t = self._target
            ents.append(m.SceneEntity(
                timestamp=ts, frame_id="enu", id="target",
                spheres=[m.SpherePrimitive(pose=pose(t), size=m.Vector3(x=0.5, y=0.5, z=0.5),
                                           color=m.Color(r=1.0, g=0.6, b=0.0, a=1.0))],
            ))  # fmt: skip
            for name, outline in self._ellipses:
                r, g, b = _ELLIPSE_RGB[name]
                pts = [m.Point3(x=t[0] + float(x), y=t[1] + float(y), z=t[2]) for x, y in outline]
                ents.append(m.SceneEntity(
                    timestamp=ts, frame_id="enu", id=f"ellipse/{name}",
                    lines=[m.LinePrimitive(type=m.LinePrimitiveLineType.LineStrip, pose=pose([0, 0, 0]),
                                           thickness=2.0, scale_invariant=True, points=pts,
                                           color=m.Color(r=r, g=g, b=b, a=1.0))],
                ))  # fmt: skip
        self._scene_ch.log(m.SceneUpdate(entities=ents), log_time=max(int(self._t_s * 1e9), 0))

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
                if self.server is not None:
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


def foxglove_mcap(run_dir: str | Path, out: str | Path | None = None) -> Path:
    """A copy of ``RUN_DIR/flight.mcap`` with the ``/scene`` channel the live stream has (the 3D
    panel of docs/foxglove_layout.json), written with the Foxglove SDK: ``RUN_DIR/foxglove.mcap``.

    ``python -m swarmgcs.liveview.foxglove_live RUN_DIR``
    """
    import foxglove

    from swarmgcs.flightlog import FlightLogReader

    run = Path(run_dir)
    dst = Path(out) if out is not None else run / "foxglove.mcap"
    dec = msgspec.json.Decoder(dict[str, Any])
    with foxglove.open_mcap(dst, allow_overwrite=True):
        tee = FoxgloveTee(None, None, scene_period_s=0.2, scene_clock="sim")
        for m in FlightLogReader(run / "flight.mcap").messages():
            msg = dec.decode(m.data)
            if m.topic == "/run/meta":
                tee.write_meta(m.t_s, **msg)
            else:
                tee.write(m.topic, m.t_s, msg, raw=bytes(m.data))
    return dst


if __name__ == "__main__":
    import sys

    print(foxglove_mcap(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else None))
