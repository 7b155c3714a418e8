"""Live capture invariants: distancing, containment, separation, settle time.

``CaptureMonitor`` is fed one sample at a time (time, positions of the vehicles that are in
CAPTURE, target position) and keeps the DESIGN §10 summary figures. The ground station feeds it
twice: with its own estimates (telemetry) and, when a simulator publishes it, with ground truth;
the summary says which one judged the run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.distance import pdist

from swarmgcs.capture import ellipsoidal_distance

__all__ = ["CaptureMonitor", "MonitorEvent"]


@dataclass(frozen=True)
class MonitorEvent:
    t_s: float
    kind: str  # "distancing_violation", "containment_entered", "containment_left", "separation"
    vehicle: int
    detail: dict[str, float]


@dataclass
class CaptureMonitor:
    """Online invariants over vehicles identified by integer ids."""

    P: np.ndarray
    c: float
    settle_hold_s: float
    separation_limit_m: float = 0.0
    dim: int = 3
    min_s: float = math.inf
    violations: int = 0
    min_separation_m: float = math.inf
    last_s: dict[int, float] = field(default_factory=dict)
    _inside: dict[int, bool] = field(default_factory=dict)
    _contained: dict[int, bool] = field(default_factory=dict)
    _last_out_t: float | None = None
    _first_t: float | None = None
    _last_t: float | None = None
    _samples: int = 0

    def update(
        self, t_s: float, ids: list[int], pos_enu_m: np.ndarray, target_enu_m: np.ndarray
    ) -> list[MonitorEvent]:
        """One sample; pos_enu_m is (len(ids), 3). Returns the events it raised."""
        events: list[MonitorEvent] = []
        if not ids:
            return events
        d = self.dim
        z = np.asarray(pos_enu_m, dtype=float)[:, :d] - np.asarray(target_enu_m, dtype=float)[:d]
        s = ellipsoidal_distance(z, self.P)
        if self._first_t is None:
            self._first_t = t_s
        self._last_t = t_s
        self._samples += 1
        c2 = self.c**2
        any_out = False
        for k, vid in enumerate(ids):
            sk = float(s[k])
            self.last_s[vid] = sk
            self.min_s = min(self.min_s, sk)
            inside = sk <= 1.0
            if inside and not self._inside.get(vid, False):
                self.violations += 1
                events.append(MonitorEvent(t_s, "distancing_violation", vid, {"s": sk}))
            self._inside[vid] = inside
            contained = sk <= c2
            was = self._contained.get(vid)
            if contained and was is not True:
                events.append(MonitorEvent(t_s, "containment_entered", vid, {"s": sk}))
            elif not contained and was is True:
                events.append(MonitorEvent(t_s, "containment_left", vid, {"s": sk}))
            self._contained[vid] = contained
            any_out |= not contained
        if any_out:
            self._last_out_t = t_s
        if len(ids) > 1:
            dist = pdist(np.asarray(pos_enu_m, dtype=float))  # condensed: pairs (i < j) row by row
            k = int(np.argmin(dist))
            dmin = float(dist[k])
            if dmin < self.min_separation_m:
                if dmin < self.separation_limit_m <= self.min_separation_m:
                    iu = np.triu_indices(len(ids), 1)  # pdist's pair order (only when an event is raised)
                    i, j = int(iu[0][k]), int(iu[1][k])
                    events.append(MonitorEvent(t_s, "separation", ids[i], {"other": ids[j], "distance_m": dmin}))
                self.min_separation_m = dmin
        return events

    def forget(self, vid: int) -> None:
        """A vehicle left CAPTURE (lost, landing): it no longer counts for containment."""
        self._contained.pop(vid, None)
        self._inside.pop(vid, None)

    @property
    def samples(self) -> int:
        return self._samples

    @property
    def settle_time_s(self) -> float | None:
        """Time (from the first sample) after which every vehicle stayed contained."""
        if self._first_t is None or self._last_t is None:
            return None
        if not all(self._contained.values()) or not self._contained:
            return None
        t_in = self._first_t if self._last_out_t is None else self._last_out_t
        return t_in - self._first_t

    @property
    def captured(self) -> bool:
        st = self.settle_time_s
        if st is None or self._first_t is None or self._last_t is None:
            return False
        held = (self._last_t - self._first_t) - st
        return held >= self.settle_hold_s

    def summary(self) -> dict[str, Any]:
        return {
            "captured": self.captured,
            "settle_time_s": self.settle_time_s,
            "min_ellipsoidal_distance": self.min_s if math.isfinite(self.min_s) else None,
            "final_ellipsoidal_distance": {str(k): v for k, v in sorted(self.last_s.items())},
            "distancing_violations": self.violations,
            "containment_c": self.c,
            "min_separation_m": self.min_separation_m if math.isfinite(self.min_separation_m) else None,
            "samples": self._samples,
        }

