"""A run's flight log and summary read into arrays for ``swarmgcs report`` (:func:`load_run`).

Inputs are the record schemas documented in :mod:`swarmgcs.flightlog` (``/run/meta``,
``/vehicle/<id>/telemetry``, ``/target/truth``; fallback target: ``/vehicle/<id>/estimate``).
A torn log (a crashed run) is read up to its last record.
"""

from __future__ import annotations

import json
import math
import re
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from swarmgcs.flightlog import FlightLogReader

__all__ = ["ReportError", "RunData", "VehicleSeries", "load_run"]

_TEL_RE = re.compile(r"^/vehicle/([^/]+)/telemetry$")
_EST_RE = re.compile(r"^/vehicle/([^/]+)/estimate$")


class ReportError(Exception):
    """The run directory cannot be reported on (missing log, no ``/run/meta``); ``str`` is user-facing."""


class _Meta(msgspec.Struct):
    mission: str
    P: list[list[float]]
    c: float
    alpha: float
    dim: int
    vehicles: list[int] = msgspec.field(default_factory=list)


class _Tel(msgspec.Struct):
    pos_enu_m: list[float]
    s: float | None = None


class _Pos(msgspec.Struct):
    pos_enu_m: list[float]


class _Est(msgspec.Struct):
    target_pos_enu_m: list[float]


class _Event(msgspec.Struct):
    kind: str = "?"


@dataclass
class VehicleSeries:
    """One vehicle's samples (time relative to the run start)."""

    t_s: np.ndarray  # (n,)
    pos_enu_m: np.ndarray  # (n, 3)
    s_reported: np.ndarray  # (n,) NaN where telemetry had no s


@dataclass
class RunData:
    """What the report needs from one run."""

    mission: str
    P: np.ndarray
    c: float
    alpha: float
    dim: int
    t0_s: float
    vehicles: dict[str, VehicleSeries]
    target_t_s: np.ndarray  # (m,)
    target_pos_enu_m: np.ndarray  # (m, 3)
    target_source: str  # "/target/truth", "/vehicle/<id>/estimate" or "none"
    truncated: bool
    records: int
    skipped: int
    events: Counter[str] = field(default_factory=Counter)
    summary: dict[str, Any] | None = None
    capture_start_s: float | None = None  # first capture_started event (relative time), if any
    capture_end_s: float | None = None  # first capture_over event (relative time), if any


def _vehicle_key(vid: str) -> tuple[int, int | str]:
    return (0, int(vid)) if vid.lstrip("-").isdigit() else (1, vid)


def load_run(run_dir: str | Path, progress: Callable[[int, int], None] | None = None) -> RunData:
    """Read ``flight.mcap`` (streaming; torn logs are fine) and ``summary.json`` of a run."""
    run = Path(run_dir)
    log_path = run / "flight.mcap"
    if not log_path.is_file():
        raise ReportError(f"{run}: no flight.mcap")

    def wanted(topic: str) -> bool:
        return (
            topic in ("/run/meta", "/target/truth", "/events")
            or _TEL_RE.match(topic) is not None
            or _EST_RE.match(topic) is not None
        )

    dec_meta = msgspec.json.Decoder(_Meta)
    dec_tel = msgspec.json.Decoder(_Tel)
    dec_pos = msgspec.json.Decoder(_Pos)
    dec_est = msgspec.json.Decoder(_Est)
    dec_ev = msgspec.json.Decoder(_Event)
    meta: _Meta | None = None
    t_meta: float | None = None
    tel: dict[str, tuple[list[float], list[list[float]], list[float]]] = {}
    tgt_t: list[float] = []
    tgt_p: list[list[float]] = []
    est: dict[str, tuple[list[float], list[list[float]]]] = {}
    events: Counter[str] = Counter()
    first_event_t: dict[str, float] = {}
    records = skipped = 0
    t_min = math.inf
    reader = FlightLogReader(log_path)
    for m in reader.messages(wanted, progress):
        records += 1
        t_min = min(t_min, m.t_s)
        try:
            if (mt := _TEL_RE.match(m.topic)) is not None:
                rec = dec_tel.decode(m.data)
                if len(rec.pos_enu_m) != 3:
                    raise msgspec.ValidationError("pos_enu_m must have 3 entries")
                ts, ps, ss = tel.setdefault(mt.group(1), ([], [], []))
                ts.append(m.t_s)
                ps.append(rec.pos_enu_m)
                ss.append(math.nan if rec.s is None else rec.s)
            elif m.topic == "/target/truth":
                p = dec_pos.decode(m.data).pos_enu_m
                if len(p) != 3:
                    raise msgspec.ValidationError("pos_enu_m must have 3 entries")
                tgt_t.append(m.t_s)
                tgt_p.append(p)
            elif (me := _EST_RE.match(m.topic)) is not None:
                p = dec_est.decode(m.data).target_pos_enu_m
                if len(p) != 3:
                    raise msgspec.ValidationError("target_pos_enu_m must have 3 entries")
                ets, eps = est.setdefault(me.group(1), ([], []))
                ets.append(m.t_s)
                eps.append(p)
            elif m.topic == "/events":
                kind = dec_ev.decode(m.data).kind
                events[kind] += 1
                first_event_t.setdefault(kind, m.t_s)
            elif m.topic == "/run/meta" and meta is None:
                meta = dec_meta.decode(m.data)
                t_meta = m.t_s
        except msgspec.DecodeError:  # ValidationError is a DecodeError
            skipped += 1
    if meta is None:
        raise ReportError(f"{log_path}: no /run/meta record (written at the start of every run)")
    P = np.asarray(meta.P, dtype=float)
    if meta.dim not in (2, 3) or P.shape != (meta.dim, meta.dim):
        raise ReportError(f"{log_path}: /run/meta has dim {meta.dim} and a P of shape {P.shape}")
    t0 = t_meta if t_meta is not None else t_min

    vehicles: dict[str, VehicleSeries] = {}
    for vid in sorted(tel, key=_vehicle_key):
        ts, ps, ss = tel[vid]
        order = np.argsort(np.asarray(ts), kind="stable")
        vehicles[vid] = VehicleSeries(
            t_s=np.asarray(ts)[order] - t0,
            pos_enu_m=np.asarray(ps, dtype=float)[order],
            s_reported=np.asarray(ss, dtype=float)[order],
        )
    source = "none"
    if tgt_t:
        source = "/target/truth"
    elif est:
        first = sorted(est, key=_vehicle_key)[0]
        tgt_t, tgt_p = est[first]
        source = f"/vehicle/{first}/estimate"
    if tgt_t:
        order = np.argsort(np.asarray(tgt_t), kind="stable")
        target_t = np.asarray(tgt_t)[order] - t0
        target_p = np.asarray(tgt_p, dtype=float)[order]
    else:
        target_t = np.zeros(0)
        target_p = np.zeros((0, 3))

    summary: dict[str, Any] | None = None
    sp = run / "summary.json"
    if sp.is_file():
        try:
            loaded = json.loads(sp.read_text())
            summary = loaded if isinstance(loaded, dict) else None
        except (OSError, ValueError):
            summary = None
    return RunData(
        mission=meta.mission,
        P=P,
        c=float(meta.c),
        alpha=float(meta.alpha),
        dim=int(meta.dim),
        t0_s=float(t0),
        vehicles=vehicles,
        target_t_s=target_t,
        target_pos_enu_m=target_p,
        target_source=source,
        truncated=reader.truncated,
        records=records,
        skipped=skipped,
        events=events,
        summary=summary,
        capture_start_s=first_event_t["capture_started"] - t0 if "capture_started" in first_event_t else None,
        capture_end_s=first_event_t["capture_over"] - t0 if "capture_over" in first_event_t else None,
    )
