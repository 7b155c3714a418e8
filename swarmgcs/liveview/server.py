"""The live page's server: aiohttp on the ground station's own event loop.

``LiveView(sup, host, port, token).run()`` is one task of the supervisor's TaskGroup. It serves
three static files shipped in the package (``static/index.html``, ``app.js``, ``style.css``: no
CDN, no build step) and one WebSocket, ``/ws``:

- server → page: a ``hello`` (mission, ellipse axes, whether this connection may command), then a
  ``snapshot`` at ``rate_hz`` wall-clock (one JSON text, built once per period for every page, only
  while a page is connected; see swarmgcs/liveview/snapshot.py), and an ``ack`` for each command;
- page → server: ``{"type": "command", "id": str, "action": "hold"|"land"|"resume",
  "vehicles": "all"|[int]}``. A connection opened without the token (``/ws?token=…``, the token
  printed at start) is read-only: its commands are refused with the reason. A command from an
  authorised page is validated like an MQTT one (swarmgcs/telemetry.py) and goes through
  ``Supervisor.operator_command``: the same ``_apply`` and the same ``operator`` event.

Never in the way of the control tick: the snapshot is built from the supervisor's own state (one
vectorised s for the fleet), encoded once and handed to each page as "the latest" (a page that is
still sending the previous one skips it); a page whose send takes longer than ``send_timeout_s``
is closed. Commands wait in a bounded queue and run one at a time. Any failure of the view is
logged as one line and the flight goes on.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import importlib.resources
import logging
import secrets
import time
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import msgspec
from aiohttp import WSMsgType, web

from swarmgcs.console import say
from swarmgcs.liveview.snapshot import build_hello, build_snapshot, json_default
from swarmgcs.telemetry import OperatorCommand

if TYPE_CHECKING:
    from swarmgcs.supervisor import Supervisor

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "LiveView", "new_token", "parse_hostport"]

log = logging.getLogger("swarmgcs.liveview")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
_MAX_MSG_BYTES = 4096
_MAX_ID_LEN = 128
_STATIC = {"/": ("index.html", "text/html"), "/app.js": ("app.js", "text/javascript"),
           "/style.css": ("style.css", "text/css")}  # fmt: skip
READ_ONLY_REASON = "read-only view: commands need the token printed at start (open the URL with ?token=…)"


def new_token() -> str:
    return secrets.token_urlsafe(16)


def parse_hostport(text: str | None, default_port: int = DEFAULT_PORT) -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT``, ``PORT`` or ``HOST`` (None/empty: the defaults). ValueError if bad."""
    if not text:
        return DEFAULT_HOST, default_port
    host, sep, port_s = text.rpartition(":")
    if not sep:
        if text.isdigit():
            host, port_s = DEFAULT_HOST, text
        else:
            host, port_s = text, str(default_port)
    host = host.strip("[]") or DEFAULT_HOST
    if not port_s.isdigit() or not 0 <= int(port_s) <= 65535:
        raise ValueError(f"{text!r}: expected HOST:PORT with a port 0..65535")
    return host, int(port_s)




_ENC = msgspec.json.Encoder(enc_hook=json_default)


def _dumps(obj: Any) -> str:
    return _ENC.encode(obj).decode()


async def _no_content() -> web.Response:
    return web.Response(status=204)


class _CmdWire(msgspec.Struct, forbid_unknown_fields=True):
    type: Literal["command"]
    id: str
    action: Literal["hold", "land", "resume"]
    vehicles: Literal["all"] | list[int]


@dataclass(eq=False)
class _Page:
    ws: web.WebSocketResponse
    authorised: bool
    latest: str | None = None
    acks: deque[str] = field(default_factory=lambda: deque(maxlen=32))
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    skipped: int = 0

    def offer(self, snapshot: str) -> None:
        if self.latest is not None:
            self.skipped += 1  # still sending the previous one: this page skips a snapshot
        self.latest = snapshot
        self.wake.set()

    def ack(self, text: str) -> None:
        self.acks.append(text)
        self.wake.set()


class LiveView:
    """The live page of one supervisor (see the module docstring)."""

    def __init__(
        self,
        sup: Supervisor,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        token: str | None = None,
        *,
        rate_hz: float = 15.0,
        send_timeout_s: float = 2.0,
        command_queue_size: int = 8,
    ) -> None:
        self.sup = sup
        self.host = host
        self.port = port
        self.token = token if token is not None else new_token()
        self.rate_hz = rate_hz
        self.send_timeout_s = send_timeout_s
        self.pages: set[_Page] = set()
        self.started = asyncio.Event()
        self.bound_port: int | None = None
        self._cmds: asyncio.Queue[tuple[OperatorCommand, _Page]] = asyncio.Queue(maxsize=command_queue_size)
        self._seen: deque[str] = deque(maxlen=1024)
        self.snapshots = 0
        self.build_s = 0.0  # total time spent building and encoding snapshots
        self.skipped = 0  # snapshots a page skipped (still sending the previous one), pages gone included

    # ------------------------------------------------------------------------- urls
    def url(self, with_token: bool = True) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        port = self.bound_port if self.bound_port is not None else self.port
        base = f"http://{host}:{port}/"
        return f"{base}?token={self.token}" if with_token else base

    # ------------------------------------------------------------------------- task
    async def run(self) -> None:
        """Serve until cancelled. A failure (port taken, a bug) is one log line; it never raises."""
        runner: web.AppRunner | None = None
        try:
            app = web.Application()
            app.router.add_get("/ws", self._ws)
            for path in _STATIC:
                app.router.add_get(path, self._static)
            app.router.add_get("/favicon.ico", lambda _r: _no_content())
            runner = web.AppRunner(app, access_log=None, handle_signals=False, shutdown_timeout=1.0)
            await runner.setup()
            site = web.TCPSite(runner, self.host, self.port)
            await site.start()
            addrs = runner.addresses
            self.bound_port = int(addrs[0][1]) if addrs else self.port
            self.started.set()
            log.info("live view on %s", self.url(with_token=False))
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._broadcast(), name="view.broadcast")
                tg.create_task(self._command_loop(), name="view.commands")
        except Exception as err:  # the view is never worth a flight
            log.warning("live view stopped: %s: %s", type(err).__name__, err)
            if not self.started.is_set() and not self.sup.opts.json_out:
                say(f"swarmgcs: live view off: {type(err).__name__}: {err}")
            self.started.set()
        finally:
            if self.snapshots:
                log.info("live view: %d snapshots, %.2f ms each to build and encode (mean), %d skipped by pages",
                         self.snapshots, 1000.0 * self.build_s / self.snapshots, self.skipped)  # fmt: skip
            if runner is not None:
                with contextlib.suppress(Exception):
                    async with asyncio.timeout(3.0):
                        await asyncio.shield(self._close(runner))

    async def _close(self, runner: web.AppRunner) -> None:
        for p in list(self.pages):
            with contextlib.suppress(Exception):
                async with asyncio.timeout(0.5):
                    await p.ws.close()
        await runner.cleanup()

    async def _broadcast(self) -> None:
        period = 1.0 / self.rate_hz
        loop = asyncio.get_running_loop()
        nxt = loop.time()
        seq = 0
        while True:
            nxt += period
            await asyncio.sleep(max(nxt - loop.time(), 0.0))
            if loop.time() - nxt > period:
                nxt = loop.time()
            if not self.pages:
                continue
            await self._after_tick()
            t0 = time.perf_counter()
            text = _dumps(build_snapshot(self.sup, seq))
            self.build_s += time.perf_counter() - t0
            self.snapshots += 1
            seq += 1
            for p in self.pages:
                p.offer(text)

    async def _after_tick(self) -> None:
        """Until the next control tick has run (bounded by one control period): the snapshot is
        then built in the gap after a tick, as the supervisor's monitor is, not in front of one."""
        ticked = getattr(self.sup, "_ticked", None)
        if not isinstance(ticked, asyncio.Event):
            return
        period = 1.0 / (self.sup.mission.control.rate_hz * self.sup.speed)
        ticked.clear()
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(period):
                await ticked.wait()

    async def _command_loop(self) -> None:
        while True:
            cmd, page = await self._cmds.get()
            ok, reason = await self.sup.operator_command(cmd, source="view")
            page.ack(_dumps({"type": "ack", "id": cmd.id, "ok": ok, "reason": reason, "action": cmd.action,
                             "vehicles": list(cmd.vehicles)}))  # fmt: skip

    # ------------------------------------------------------------------------- http
    async def _static(self, request: web.Request) -> web.Response:
        name, ctype = _STATIC[request.path]
        body = importlib.resources.files("swarmgcs.liveview").joinpath("static", name).read_bytes()
        return web.Response(body=body, content_type=ctype, headers={"Cache-Control": "no-store"})

    async def _ws(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=_MAX_MSG_BYTES)
        await ws.prepare(request)
        authorised = hmac.compare_digest(request.query.get("token", "").encode(), self.token.encode())
        page = _Page(ws, authorised)
        page.ack(_dumps(build_hello(self.sup, authorised, self.rate_hz)))
        self.pages.add(page)
        try:
            async with asyncio.TaskGroup() as tg:
                sender = tg.create_task(self._send_loop(page), name="view.page.send")
                async for msg in ws:
                    if msg.type == WSMsgType.TEXT:
                        self._on_text(page, msg.data)
                    elif msg.type == WSMsgType.ERROR:
                        break
                sender.cancel()
        except Exception as err:
            log.info("live view: page dropped: %s: %s", type(err).__name__, err)
        finally:
            self.pages.discard(page)
            self.skipped += page.skipped
        return ws

    async def _send_loop(self, page: _Page) -> None:
        ws = page.ws
        try:
            while not ws.closed:
                await page.wake.wait()
                page.wake.clear()
                while page.acks:
                    async with asyncio.timeout(self.send_timeout_s):
                        await ws.send_str(page.acks.popleft())
                if page.latest is not None:
                    text, page.latest = page.latest, None
                    async with asyncio.timeout(self.send_timeout_s):
                        await ws.send_str(text)
        except (TimeoutError, ConnectionError) as err:  # a slow or gone page is dropped
            log.info("live view: page dropped (%s)", type(err).__name__)
            with contextlib.suppress(Exception):
                await ws.close()

    def _on_text(self, page: _Page, data: str) -> None:
        def refuse(cmd_id: str | None, reason: str) -> None:
            page.ack(_dumps({"type": "ack", "id": cmd_id, "ok": False, "reason": reason}))
            log.warning("live view: command %r refused: %s", cmd_id, reason)

        try:
            obj = msgspec.json.decode(data)
        except msgspec.DecodeError as err:
            refuse(None, f"malformed JSON: {err}")
            return
        if not isinstance(obj, dict):
            refuse(None, "a message must be a JSON object")
            return
        raw_id = obj.get("id")
        cmd_id = raw_id if isinstance(raw_id, str) and 0 < len(raw_id) <= _MAX_ID_LEN else None
        if cmd_id is None:
            refuse(None, f"'id' must be a non-empty string of at most {_MAX_ID_LEN} characters")
            return
        if not page.authorised:
            refuse(cmd_id, READ_ONLY_REASON)
            return
        try:
            wire = msgspec.convert(obj, _CmdWire)
        except msgspec.ValidationError as err:
            refuse(cmd_id, f"invalid command: {err}")
            return
        if cmd_id in self._seen:
            refuse(cmd_id, "duplicate command id")
            return
        self._seen.append(cmd_id)
        known = {v.index for v in self.sup.vehicles}
        if wire.vehicles == "all":
            vehicles, all_vehicles = tuple(sorted(known)), True
        else:
            unknown = sorted(set(wire.vehicles) - known)
            if not wire.vehicles or unknown:
                refuse(cmd_id, f"unknown vehicle ids {unknown} (known: {sorted(known)})" if unknown
                       else "'vehicles' must be \"all\" or a non-empty list of vehicle ids")  # fmt: skip
                return
            vehicles, all_vehicles = tuple(sorted(set(wire.vehicles))), False
        cmd = OperatorCommand(cmd_id, wire.action, vehicles, all_vehicles, time.time())
        try:
            self._cmds.put_nowait((cmd, page))
        except asyncio.QueueFull:
            refuse(cmd_id, "busy: command queue full")
