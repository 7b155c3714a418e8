"""The fleet's take-off gate: no vehicle takes off until the target is known (preflight) and cannot
reach any vehicle's spot before that vehicle is capturing (docs/capture.md)."""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from swarmgcs.capture.controller import reach_m, takeoff_horizon_s
from swarmgcs.console import say
from swarmgcs.mission import VehicleMission
from swarmgcs.supervisor.core import SupervisorCore

log = logging.getLogger("swarmgcs.supervisor")


class TakeoffGate(SupervisorCore):
    """The take-off gate of :class:`~swarmgcs.supervisor.Supervisor` (the module docstring)."""

    def _clear_for_takeoff(self, v: VehicleMission) -> bool:
        """Take-off gate, for the fleet at once (a vehicle taking off among capturing ones would
        not be avoided by them): released, and latched, once every vehicle that reports a position
        is clear of the target (:meth:`_spot_clear`) and every vehicle reports one (or half the
        ready timeout has passed)."""
        if self._takeoff_released:
            return True
        if not self.target_from_sensing and not self._target_ready():
            return False
        seen = [w for w in self.vehicles if w.frame is not None and w.measured_enu(max_age_s=math.inf) is not None]
        waited = time.monotonic() - self.t0 > 0.5 * self.ctx.deadline(self.ctx.ready_timeout_s)
        if v in seen and (len(seen) == len(self.vehicles) or waited) and all(self._spot_clear(w) for w in seen):
            self._takeoff_released = True
        return self._takeoff_released

    def _target_ready(self) -> bool:
        """Preflight: a fresh target inside the flight volume before anyone arms. Missing for
        TARGET_WAIT_S (sim) after the first vehicle is ready: one console line naming the source,
        key and endpoint, and the fleet stops on the ground (exit 1)."""
        why = self._target_problem()
        if why is None:
            self._no_target_since = None
            return True
        now = time.monotonic()
        if self._no_target_since is None:
            self._no_target_since = now
            log.warning("waiting for the target: %s", why)
        if self.no_target is None and now - self._no_target_since > self.ctx.deadline(TARGET_WAIT_S):
            self.no_target = why
            self._event("no_target", -1, {"reason": why})
            say(f"swarmgcs: {why}: not arming, every vehicle stays on the ground")
            self.ctx.stop.set()
            self.ctx.capture_over.set()
        return False

    def _spot_clear(self, v: VehicleMission) -> bool:
        """The target cannot come within the distancing ellipsoid of this vehicle's spot before it
        is capturing (climb, pre-stream, OFFBOARD switch), or nothing is known of the target."""
        m = v.measured_enu(max_age_s=math.inf)
        target = self._target_for([v])
        if m is None or v.frame is None or target is None:
            return True
        usable = target.usable is None or bool(np.asarray(target.usable)[0])
        if not usable:
            return True
        d = self.d
        climb_m = self._takeoff_alt(v.frame)
        horizon = float(takeoff_horizon_s(climb_m))
        cap = self.mission.capture
        pT, vT, aT = (np.asarray(a, dtype=float).reshape(-1, d)[0] for a in (target.pos_m, target.vel_m_s,
                                                                              target.acc_m_s2))  # fmt: skip
        reach = float(reach_m(cap.P_array, vT, aT, cap.b_v, horizon))
        return bool(np.linalg.norm(m[0][:d] - pT) >= reach)


TARGET_WAIT_S = 10.0
"""Sim seconds the take-off gate waits for a target once a vehicle is ready, before the fleet is
refused (preflight, docs/targets.md)."""

