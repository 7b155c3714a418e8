"""Operator console output that can never take the flight down.

A ground station's console can vanish mid-flight (the SSH session drops, the terminal is closed,
the pipe a test or a supervisor reads from goes away). Writing to it then raises (BrokenPipeError,
EIO, a closed file) — inside a signal handler that would swallow a Ctrl-C / SIGTERM, inside a
mission task it would end that vehicle's mission. :func:`say` writes and flushes, and on the first
failure stops writing to that stream for good (everything also goes to the run's ``gcs.log``).
"""

from __future__ import annotations

import contextlib
import logging
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TextIO

__all__ = ["SafeFileHandler", "console_alive", "say", "verdict"]

log = logging.getLogger("swarmgcs.console")
_dead: set[str] = set()


def say(text: str, *, err: bool = True) -> bool:
    """Print ``text`` to stderr (or stdout); False (and silence from then on) if that stream is gone."""
    name = "stderr" if err else "stdout"
    if name in _dead:
        return False
    stream: TextIO | None = sys.stderr if err else sys.stdout
    try:
        if stream is None:
            raise OSError("no stream")
        print(text, file=stream, flush=True)
    except (OSError, ValueError) as exc:  # BrokenPipeError, EIO, "I/O operation on closed file"
        _dead.add(name)
        log.warning("console %s is gone (%s): no more output there; see gcs.log", name, exc)
        return False
    return True


def console_alive(err: bool = True) -> bool:
    return ("stderr" if err else "stdout") not in _dead


class SafeFileHandler(logging.FileHandler):
    """The run's ``gcs.log``: a write error (disk full, the file system gone read-only) is reported
    once through ``on_error`` and the handler goes quiet, instead of logging's ``--- Logging
    error ---`` traceback on stderr for every record."""

    def __init__(self, path: Path, on_error: Callable[[str], None]) -> None:
        super().__init__(path, encoding="utf-8")
        self._on_error = on_error
        self.failed = False

    def emit(self, record: logging.LogRecord) -> None:
        if not self.failed:
            super().emit(record)

    def handleError(self, record: logging.LogRecord) -> None:
        if self.failed:
            return
        self.failed = True
        exc = sys.exc_info()[1]
        with contextlib.suppress(Exception):  # the report itself must not raise inside logging
            self._on_error(f"{type(exc).__name__}: {exc}" if exc is not None else "write failed")

    def flush(self) -> None:
        try:
            super().flush()
        except (OSError, ValueError) as exc:
            if not self.failed:
                self.failed = True
                with contextlib.suppress(Exception):
                    self._on_error(f"{type(exc).__name__}: {exc}")

    def close(self) -> None:
        with contextlib.suppress(OSError, ValueError):
            super().close()


def verdict(summary: Mapping[str, Any], label: str) -> str:
    """The one-line outcome of a run (``summary.json`` keys), figures rounded for a reader."""
    st = summary.get("settle_time_s")
    min_s = summary.get("min_ellipsoidal_distance")
    return (
        f"swarmgcs: {label}: {'CAPTURED' if summary['captured'] else 'NOT captured'}"
        f" (judged on {summary['judged_on']}), settle {'-' if st is None else f'{st:.1f}'} s,"
        f" min s {'-' if min_s is None else f'{min_s:.3f}'}, violations {summary['distancing_violations']},"
        f" lost {summary['vehicles_lost']}, failed {summary['vehicles_failed']}"
        + (f", re-attached {summary['vehicles_reattached']}" if summary.get("vehicles_reattached") else "")
        + ("" if summary.get("summary_written", True) else " (summary.json NOT written)")
    )
