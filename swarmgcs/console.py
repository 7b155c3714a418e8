"""Operator console output that can never take the flight down.

A ground station's console can vanish mid-flight (the SSH session drops, the terminal is closed,
the pipe a test or a supervisor reads from goes away). Writing to it then raises (BrokenPipeError,
EIO, a closed file) — inside a signal handler that would swallow a Ctrl-C / SIGTERM, inside a
mission task it would end that vehicle's mission. :func:`say` writes and flushes, and on the first
failure stops writing to that stream for good (everything also goes to the run's ``gcs.log``).
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Mapping
from typing import Any, TextIO

__all__ = ["console_alive", "say", "verdict"]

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


def verdict(summary: Mapping[str, Any], label: str) -> str:
    """The one-line outcome of a run (``summary.json`` keys), figures rounded for a reader."""
    st = summary.get("settle_time_s")
    min_s = summary.get("min_ellipsoidal_distance")
    return (
        f"swarmgcs: {label}: {'CAPTURED' if summary['captured'] else 'NOT captured'}"
        f" (judged on {summary['judged_on']}), settle {'-' if st is None else f'{st:.1f}'} s,"
        f" min s {'-' if min_s is None else f'{min_s:.3f}'}, violations {summary['distancing_violations']},"
        f" lost {summary['vehicles_lost']}, failed {summary['vehicles_failed']}"
    )
