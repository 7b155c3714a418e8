"""Watching a flight live: the ground station's own web page, and Foxglove.

- :class:`~swarmgcs.liveview.server.LiveView`: ``swarmgcs start --view [HOST:PORT]`` (docs/liveview.md);
- :class:`~swarmgcs.liveview.foxglove_live.FoxgloveTee`: ``swarmgcs start --foxglove [PORT]``, the
  flight log's channels streamed with the Foxglove SDK's WebSocket server.
"""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING

from swarmgcs.console import say
from swarmgcs.liveview.server import DEFAULT_HOST, DEFAULT_PORT, LiveView, new_token, parse_hostport

if TYPE_CHECKING:
    from swarmgcs.supervisor import Supervisor

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "LiveView", "new_token", "parse_hostport", "start_view"]


def start_view(sup: Supervisor, tg: asyncio.TaskGroup) -> asyncio.Task[None]:
    """Start the live page of ``sup`` as a task of ``tg``; the URL (with the token) is printed
    once the port is bound."""
    assert sup.opts.view is not None
    host, port = sup.opts.view
    view = LiveView(sup, host, port, sup.opts.view_token)
    sup.liveview = view

    async def serve() -> None:
        async def announce() -> None:
            await view.started.wait()
            if view.bound_port is not None:
                say(f"live view: {view.url()}   (without ?token=… the page is read-only)")

        async with asyncio.TaskGroup() as inner:
            inner.create_task(announce(), name="view.announce")
            await view.run()

    return tg.create_task(serve(), name="fleet.view")
