"""pytest plugin for mission tests (registered as ``swarmgcs`` through the ``pytest11`` entry point).

The ``swarm_flight`` fixture flies a mission on the bundled simulator and returns its judged
result (:class:`swarmgcs.testing.FlightResult`)::

    def test_my_ring(swarm_flight):
        r = swarm_flight("missions/my_ring.toml", speed=10, duration_s=60)
        assert r.captured and r.violations == 0 and r.min_s > 1.05

- A relative mission path is looked up next to the test file first, then in the working
  directory; a bare name (``"quickstart"``) is a bundled mission.
- Every flight reserves its own MAVLink port offset (a lock per port block), so tests run in
  parallel with pytest-xdist (``pytest -n 2``).
- The run folder (flight.mcap, summary.json, sitl.log, gcs.log) is deleted when the test passes
  and kept when it fails: the result's repr, which pytest prints in the assertion message, names
  it, and the report adds a ``swarm_flight`` section listing it. ``--swarm-keep-runs`` keeps every
  run folder; ``--swarm-runs-dir DIR`` puts them under DIR instead of the test's ``tmp_path``.
- When the simulator did not hold the requested speed (its achieved real-time factor below 90 %
  of it, or a stall), the test is skipped with ``machine too slow: ...`` (``--swarm-too-slow=fail``
  makes that a failure): never a verdict judged at a speed the flight did not run at.
"""

from __future__ import annotations

import re
import shutil
from collections.abc import Generator, Iterator, Mapping
from pathlib import Path
from typing import Any, Protocol

import pytest

from swarmgcs.testing import FlightResult, MachineTooSlow, fly_mission

__all__ = ["FlightResult", "SwarmFlight", "swarm_flight"]

_FLIGHTS = pytest.StashKey[list[Path]]()
_FAILED = pytest.StashKey[bool]()


class SwarmFlight(Protocol):
    """The ``swarm_flight`` fixture's value."""

    def __call__(self, mission: str | Path, *, speed: float = 1.0, duration_s: float | None = None,
                 tables: Mapping[str, Mapping[str, Any]] | None = None,
                 timeout_s: float | None = None) -> FlightResult: ...


def pytest_addoption(parser: pytest.Parser) -> None:
    g = parser.getgroup("swarmgcs", "swarmgcs mission tests (swarm_flight fixture)")
    g.addoption("--swarm-keep-runs", action="store_true", default=False,
                help="keep the run folder of every flight (default: only of failed tests)")
    g.addoption("--swarm-runs-dir", default=None, metavar="DIR",
                help="put the flights' run folders under DIR (default: the test's tmp_path)")
    g.addoption("--swarm-too-slow", choices=("skip", "fail"), default="skip",
                help="a flight whose simulator did not hold the requested speed: skip (default) or fail")


def _resolve(mission: str | Path, test_dir: Path) -> str | Path:
    p = Path(mission)
    if not p.is_absolute() and (test_dir / p).exists():
        return test_dir / p
    return mission  # the working directory's, or a bundled name (swarmgcs.config.resolve_mission_path)


@pytest.fixture
def swarm_flight(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[SwarmFlight]:
    """Fly a mission on the bundled simulator at a chosen speed; the judged result (see the module)."""
    cfg = request.config
    base = Path(cfg.getoption("--swarm-runs-dir")) / _safe(request.node.nodeid) if cfg.getoption(
        "--swarm-runs-dir") else tmp_path
    flights: list[Path] = []
    request.node.stash[_FLIGHTS] = flights

    def fly(mission: str | Path, *, speed: float = 1.0, duration_s: float | None = None,
            tables: Mapping[str, Mapping[str, Any]] | None = None, timeout_s: float | None = None) -> FlightResult:
        workdir = base / f"flight{len(flights)}-{Path(str(mission)).stem}"
        flights.append(workdir)
        try:
            return fly_mission(_resolve(mission, request.path.parent), workdir, speed=speed, duration_s=duration_s,
                               tables=tables, timeout_s=timeout_s)
        except MachineTooSlow as err:
            if cfg.getoption("--swarm-too-slow") == "fail":
                pytest.fail(f"{err.reason} (run folder {err.run_dir})", pytrace=False)
            pytest.skip(f"{err.reason} (run folder {err.run_dir})")

    yield fly
    if not request.node.stash.get(_FAILED, False) and not cfg.getoption("--swarm-keep-runs"):
        for d in flights:
            shutil.rmtree(d, ignore_errors=True)


def _safe(nodeid: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", nodeid)[-120:]


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Generator[None, Any, None]:
    flights = item.stash.get(_FLIGHTS, None)
    exc = call.excinfo.value if call.excinfo is not None else None
    if flights and isinstance(exc, AssertionError) and call.when == "call":
        # the assertion message names the run folders (pytest shortens a long repr of the result)
        named = ", ".join(str(d / "runs") for d in flights)
        exc.args = (f"{exc.args[0] if exc.args else ''}\nswarm_flight run folder kept: {named}", *exc.args[1:])
    outcome = yield
    rep = outcome.get_result()
    if not flights or rep.when not in ("setup", "call"):
        return
    if rep.failed:
        item.stash[_FAILED] = True
        kept = [str(d / "runs") for d in flights if d.exists()]
        rep.sections.append(("swarm_flight", "run folders kept: " + ", ".join(kept)))
