"""The one judge of a capture: distancing, containment, separation, settle time.

``BatchMonitor`` holds the invariants for R runs × N agents at once (the offline simulator feeds
it every control period with all its seeds); ``CaptureMonitor`` is the same judge for one fleet
whose vehicles are identified by integer ids, fed one sample at a time by the ground station
(the live supervisor and every ``swarmgcs agent``). Definitions, once for every path:

- a *distancing violation* is an entry of an agent into s = zᵀPz ≤ 1 (staying inside is one);
- an agent is *contained* while s ≤ c²;
- *settle time*: from the first sample to the last sample at which some tracked agent was not
  contained (0 if none ever was); defined only while every tracked agent is contained;
- *captured*: settled and held contained for ``settle_hold_s`` since;
- *separation*: the least distance between two agents present in the same sample.

An agent that leaves the judged set (lost, landing) is ``forget``-ten: it no longer counts for
containment, and entering s ≤ 1 again after it comes back is a new violation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from swarmgcs.capture import ellipsoidal_distance

__all__ = ["BatchMonitor", "BatchSample", "CaptureMonitor", "MonitorEvent"]


@dataclass(frozen=True)
class MonitorEvent:
    t_s: float
    kind: str  # "distancing_violation", "containment_entered", "containment_left", "separation"
    vehicle: int
    detail: dict[str, float]


@dataclass(frozen=True)
class BatchSample:
    """What one :meth:`BatchMonitor.update` saw: s (R, N) (NaN where absent) and the transitions."""

    s: np.ndarray
    violation: np.ndarray  # (R, N) entered s ≤ 1
    entered: np.ndarray  # (R, N) became contained
    left: np.ndarray  # (R, N) stopped being contained
    separation_pair: np.ndarray  # (R, 2) closest pair this sample (-1: fewer than two present)
    separation_m: np.ndarray  # (R,) its distance (inf: none)
    separation_event: np.ndarray  # (R,) the separation limit was crossed for the first time


class BatchMonitor:
    """The invariants for ``runs`` × ``agents`` (see the module docstring)."""

    def __init__(
        self, P: np.ndarray, c: float, settle_hold_s: float, runs: int = 1, agents: int = 0, dim: int = 3,
        separation_limit_m: float = 0.0,
    ) -> None:  # fmt: skip
        self.P = np.asarray(P, dtype=float)
        self.c = float(c)
        self.settle_hold_s = float(settle_hold_s)
        self.dim = dim
        self.separation_limit_m = separation_limit_m
        self.runs = runs
        self.min_s = np.full(runs, np.inf)
        self.violations = np.zeros(runs, dtype=int)
        self.min_separation_m = np.full(runs, np.inf)
        self.last_out_t = np.full(runs, np.nan)
        self.first_t: float | None = None
        self.last_t: float | None = None
        self.samples = 0
        self.agents = 0
        self.last_s = np.zeros((runs, 0))
        self._inside = np.zeros((runs, 0), dtype=bool)
        self._contained = np.zeros((runs, 0), dtype=bool)
        self._tracked = np.zeros((runs, 0), dtype=bool)
        self.grow(agents)

    def grow(self, agents: int) -> None:
        """Make room for at least ``agents`` agents (new ones untracked)."""
        extra = agents - self.agents
        if extra <= 0:
            return
        R = self.runs
        self.last_s = np.hstack([self.last_s, np.full((R, extra), np.nan)])
        self._inside = np.hstack([self._inside, np.zeros((R, extra), dtype=bool)])
        self._contained = np.hstack([self._contained, np.zeros((R, extra), dtype=bool)])
        self._tracked = np.hstack([self._tracked, np.zeros((R, extra), dtype=bool)])
        self.agents = agents

    def update(
        self, t_s: float, pos_m: np.ndarray, target_m: np.ndarray, present: np.ndarray | None = None
    ) -> BatchSample:
        """One sample: ``pos_m`` (R, N, ≥d), ``target_m`` (R, ≥d) or (≥d,), ``present`` (R, N)
        marks the agents sampled (None: all; absent agents keep their state)."""
        d = self.dim
        pos = np.asarray(pos_m, dtype=float)
        R, N = pos.shape[0], pos.shape[1]
        self.grow(N)
        tgt = np.asarray(target_m, dtype=float)
        tgt = tgt[..., :d] if tgt.ndim == 1 else tgt[:, None, :d]
        here = np.ones((R, N), dtype=bool) if present is None else np.asarray(present, dtype=bool)
        here = here & np.all(np.isfinite(pos[..., :d]), axis=-1)
        z = np.where(here[..., None], pos[..., :d] - tgt, np.nan)
        s = ellipsoidal_distance(z, self.P)
        if self.agents > N:
            pad = self.agents - N
            s = np.hstack([s, np.full((R, pad), np.nan)])
            here = np.hstack([here, np.zeros((R, pad), dtype=bool)])
        if here.any():
            if self.first_t is None:
                self.first_t = t_s
            self.last_t = t_s
            self.samples += 1
        c2 = self.c**2
        with np.errstate(invalid="ignore"):
            inside = here & (s <= 1.0)
            contained = here & (s <= c2)
        was_contained = self._tracked & self._contained
        violation = inside & ~self._inside
        entered = contained & ~was_contained
        left = here & ~contained & was_contained
        self.violations += violation.sum(axis=1)
        self.min_s = np.fmin(self.min_s, np.where(here, s, np.inf).min(axis=1, initial=np.inf))
        self._inside = np.where(here, inside, self._inside)
        self._contained = np.where(here, contained, self._contained)
        self._tracked = self._tracked | here
        self.last_s = np.where(here, s, self.last_s)
        any_out = (here & ~contained).any(axis=1)
        self.last_out_t = np.where(any_out, t_s, self.last_out_t)
        pair, dmin, sep_ev = self._separation(pos, here[:, :N])  # in 3-D even for a planar capture
        return BatchSample(s, violation, entered, left, pair, dmin, sep_ev)

    def _separation(self, pos: np.ndarray, here: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        R, N = here.shape
        pair = np.full((R, 2), -1)
        dmin = np.full(R, np.inf)
        if N < 2:
            return pair, dmin, np.zeros(R, dtype=bool)
        i, j = np.triu_indices(N, 1)
        both = here[:, i] & here[:, j]
        dist = np.where(both, np.linalg.norm(pos[:, i, :] - pos[:, j, :], axis=-1), np.inf)
        k = np.argmin(dist, axis=1)
        dmin = dist[np.arange(R), k]
        has = np.isfinite(dmin)
        pair = np.where(has[:, None], np.stack([i[k], j[k]], axis=1), -1)
        lim = self.separation_limit_m
        event = has & (dmin < lim) & (self.min_separation_m >= lim)
        self.min_separation_m = np.fmin(self.min_separation_m, dmin)
        return pair, dmin, event

    def forget(self, mask: np.ndarray) -> None:
        """Agents (R, N) that left the judged set: no longer counted for containment."""
        m = np.asarray(mask, dtype=bool)
        if m.shape[1] < self.agents:
            m = np.hstack([m, np.zeros((m.shape[0], self.agents - m.shape[1]), dtype=bool)])
        self._tracked &= ~m
        self._contained &= ~m
        self._inside &= ~m

    @property
    def settle_time_s(self) -> np.ndarray:
        """(R,) settle time per run, NaN where not every tracked agent is contained."""
        if self.first_t is None:
            return np.full(self.runs, np.nan)
        settled = self._tracked.any(axis=1) & np.all(~self._tracked | self._contained, axis=1)
        t_in = np.where(np.isnan(self.last_out_t), self.first_t, self.last_out_t)
        return np.where(settled, t_in - self.first_t, np.nan)

    @property
    def captured(self) -> np.ndarray:
        """(R,) settled and held for settle_hold_s."""
        st = self.settle_time_s
        if self.first_t is None or self.last_t is None:
            return np.zeros(self.runs, dtype=bool)
        with np.errstate(invalid="ignore"):
            return np.isfinite(st) & ((self.last_t - self.first_t) - st >= self.settle_hold_s - 1e-9)


class CaptureMonitor:
    """The judge for one fleet of vehicles with integer ids (a one-run :class:`BatchMonitor`)."""

    def __init__(
        self, P: np.ndarray, c: float, settle_hold_s: float, separation_limit_m: float = 0.0, dim: int = 3
    ) -> None:
        self.batch = BatchMonitor(P, c, settle_hold_s, runs=1, dim=dim, separation_limit_m=separation_limit_m)
        self.last_s: dict[int, float] = {}

    @property
    def P(self) -> np.ndarray:
        return self.batch.P

    @property
    def c(self) -> float:
        return self.batch.c

    @property
    def settle_hold_s(self) -> float:
        return self.batch.settle_hold_s

    @property
    def separation_limit_m(self) -> float:
        return self.batch.separation_limit_m

    @property
    def min_s(self) -> float:
        return float(self.batch.min_s[0])

    @property
    def violations(self) -> int:
        return int(self.batch.violations[0])

    @property
    def min_separation_m(self) -> float:
        return float(self.batch.min_separation_m[0])

    def update(
        self, t_s: float, ids: list[int], pos_enu_m: np.ndarray, target_enu_m: np.ndarray
    ) -> list[MonitorEvent]:
        """One sample; pos_enu_m is (len(ids), 3). Returns the events it raised."""
        if not ids:
            return []
        b = self.batch
        n = max(max(ids) + 1, b.agents)
        pos = np.full((1, n, np.asarray(pos_enu_m).shape[-1]), np.nan)
        pos[0, ids] = pos_enu_m
        here = np.zeros((1, n), dtype=bool)
        here[0, ids] = True
        smp = b.update(t_s, pos, np.asarray(target_enu_m, dtype=float), here)
        events: list[MonitorEvent] = []
        for vid in ids:
            sk = float(smp.s[0, vid])
            if not math.isfinite(sk):
                continue
            self.last_s[vid] = sk
            if smp.violation[0, vid]:
                events.append(MonitorEvent(t_s, "distancing_violation", vid, {"s": sk}))
            if smp.entered[0, vid]:
                events.append(MonitorEvent(t_s, "containment_entered", vid, {"s": sk}))
            elif smp.left[0, vid]:
                events.append(MonitorEvent(t_s, "containment_left", vid, {"s": sk}))
        if smp.separation_event[0]:
            i, j = (int(q) for q in smp.separation_pair[0])
            events.append(MonitorEvent(t_s, "separation", i, {"other": j, "distance_m": float(smp.separation_m[0])}))
        return events

    def forget(self, vid: int) -> None:
        """A vehicle left the judged set (lost, landing): it no longer counts for containment."""
        b = self.batch
        if vid < b.agents:
            m = np.zeros((1, b.agents), dtype=bool)
            m[0, vid] = True
            b.forget(m)

    @property
    def samples(self) -> int:
        return self.batch.samples

    @property
    def settle_time_s(self) -> float | None:
        st = float(self.batch.settle_time_s[0])
        return st if math.isfinite(st) else None

    @property
    def captured(self) -> bool:
        return bool(self.batch.captured[0])

    def summary(self) -> dict[str, Any]:
        return {
            "captured": self.captured,
            "settle_time_s": self.settle_time_s,
            "min_ellipsoidal_distance": self.min_s if math.isfinite(self.min_s) else None,
            "final_ellipsoidal_distance": {str(k): v for k, v in sorted(self.last_s.items())},
            "distancing_violations": self.violations,
            "containment_c": self.c,
            "min_separation_m": self.min_separation_m if math.isfinite(self.min_separation_m) else None,
            "samples": self.samples,
        }
