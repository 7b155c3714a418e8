"""Run folders: ``<runs>/<YYYYmmdd-HHMMSS>-<name>[-k]``, never reusing an existing one."""

from __future__ import annotations

import re
import tempfile
import time
from pathlib import Path

__all__ = ["make_run_dir", "open_run_dir", "run_dir_name"]

_NAME_MAX = 64  # characters of the mission name kept in the folder name (file names stop at 255 bytes)


def run_dir_name(stamp: str, name: str) -> str:
    """``<stamp>-<name>``, the name cut to 64 characters of ``[A-Za-z0-9._-]`` (others become ``_``)."""
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", name)[:_NAME_MAX].lstrip(".") or "mission"
    return f"{stamp}-{safe}"


def make_run_dir(base: Path, name: str) -> Path:
    """Create and return a fresh run folder under ``base`` (``-1``, ``-2``… when the second is taken)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    d = base / run_dir_name(stamp, name)
    k = 1
    while d.exists():
        d = base / f"{run_dir_name(stamp, name)}-{k}"
        k += 1
    d.mkdir(parents=True)
    return d


def open_run_dir(base: Path, name: str) -> tuple[Path, str | None]:
    """A run folder under ``base``; if it cannot be made (read-only, ``base`` is a file, no space…)
    a fresh folder under the system's temporary directory instead, with the reason (else None)."""
    try:
        return make_run_dir(base, name), None
    except OSError as err:
        reason = f"{base}: {err.strerror or err}"
    fallback = Path(tempfile.mkdtemp(prefix=run_dir_name(time.strftime("%Y%m%d-%H%M%S"), name) + "-"))
    return fallback, reason
