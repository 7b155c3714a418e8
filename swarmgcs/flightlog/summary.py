"""``summary.json``: written atomically, numpy values and non-finite floats made JSON."""

from __future__ import annotations

import contextlib
import io
import math
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from swarmgcs.flightlog._format import enc_hook


def write_summary_json(run_dir: str | os.PathLike[str], summary: Mapping[str, Any]) -> Path:
    """Write ``run_dir/summary.json`` atomically (temp file + fsync + os.replace + dir fsync).

    numpy scalars/arrays are converted; NaN and ±inf become ``null`` (JSON has neither).
    Readers see either the old file or the new one, never a partial one.
    """
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    data = msgspec.json.format(msgspec.json.encode(jsonable(summary), enc_hook=enc_hook), indent=2) + b"\n"
    dst = run / "summary.json"
    fd, tmp = tempfile.mkstemp(prefix=".summary.", suffix=".json.tmp", dir=run)
    try:
        with io.FileIO(fd, "wb", closefd=True) as fh:
            fh.write(data)
            os.fsync(fh.fileno())
        os.replace(tmp, dst)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # directory fsync (not supported everywhere)
        dfd = os.open(run, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    return dst


def jsonable(obj: Any) -> Any:
    """``obj`` with numpy values made Python values and NaN/±inf made None (JSON has neither)."""
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | set | frozenset):
        return [jsonable(v) for v in obj]
    return obj
