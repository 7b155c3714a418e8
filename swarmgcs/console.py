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
from typing import TextIO

__all__ = ["console_alive", "say"]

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
