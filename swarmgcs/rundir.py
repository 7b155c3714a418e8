"""Run folders: ``<runs>/<YYYYmmdd-HHMMSS>-<name>[-k]``, never reusing an existing one."""

from __future__ import annotations

import time
from pathlib import Path

__all__ = ["make_run_dir"]


def make_run_dir(base: Path, name: str) -> Path:
    """Create and return a fresh run folder under ``base`` (``-1``, ``-2``… when the second is taken)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    d = base / f"{stamp}-{name}"
    k = 1
    while d.exists():
        d = base / f"{stamp}-{name}-{k}"
        k += 1
    d.mkdir(parents=True)
    return d
