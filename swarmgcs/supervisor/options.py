"""How one run is asked for: :class:`RunOptions` (the command line's choices, ``swarmgcs start`` /
``swarmgcs agent``), read by every part of the supervisor."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class RunOptions:
    mission_path: Path
    duration_s: float | None = None
    json_out: bool = False
    runs_dir: Path = Path("runs")
    live: bool | None = None  # None: live view when stdout is a terminal
    flight_log: bool = True  # False (``--no-log``): no flight.mcap (measurements; `swarmgcs report` needs it)
    owned: tuple[int, ...] | None = None
    """Vehicles this process flies (None: the whole fleet). ``swarmgcs agent`` flies one; the
    others are peers heard on Zenoh (``uav/<id>/state``)."""
    vehicle_urls: dict[int, str] = field(default_factory=dict)  # per-vehicle URL overrides (agent --vehicle)
    zenoh_connect: tuple[str, ...] = ()  # extra Zenoh endpoints to connect to (agent --zenoh-connect)
    view: tuple[str, int] | None = None  # live page (host, port): swarmgcs/liveview; None: off
    view_token: str | None = None  # the page's command token (None: a random one, printed at start)
    foxglove_port: int | None = None  # Foxglove live WebSocket server on 127.0.0.1 (None: off)
