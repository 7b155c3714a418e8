"""The judge: the ``fleet.monitor`` task. It starts the capture phase (every vehicle and peer in
capture), feeds the capture-phase monitors (telemetry estimate and truth) and the whole-flight
monitor (every armed vehicle, take-off to disarm), and ends the capture phase (duration reached,
or captured and held with ``control.end_on_capture``). The verdict built from the monitors is in
``swarmgcs/supervisor/verdict.py``."""

from __future__ import annotations

import asyncio
import math
import time
from typing import Any

import numpy as np

from swarmgcs.inputs import PeerStates
from swarmgcs.mission import TERMINAL, Phase, VehicleMission
from swarmgcs.supervisor.core import _wait_event
from swarmgcs.supervisor.recorder import Recorder


class Judge(Recorder):
    """The ``fleet.monitor`` task of :class:`~swarmgcs.supervisor.Supervisor` (the module docstring)."""

    async def monitor_loop(self) -> None:
        period = 0.05 / self.speed  # 20 Hz in sim time
        duration = self.opts.duration_s if self.opts.duration_s is not None else self.mission.control.duration_s
        hold = self.settle_hold_s
        while True:
            await self._between_ticks(period)
            # Vehicles in CAPTURE whose telemetry is still fresh: one whose link has just gone silent is
            # no longer under control (PX4's offboard-loss failsafe has it) and is judged as lost,
            # not as a capture violation, from its last fresh sample on.
            capturing = [
                v for v in self.vehicles
                if v.phase is Phase.CAPTURE and v.measured_enu(max_age_s=max(0.5 / self.speed, 0.25)) is not None
            ]
            if (
                capturing
                and self.capture_started is None
                and all(v.phase in (Phase.CAPTURE, *TERMINAL) for v in self.vehicles)
                and self._peers_in_capture()
            ):
                self.capture_started = self.sim_now()
                self._event("capture_started", -1, {"vehicles": len(capturing)})
            tgt = self.target_now()
            if tgt is None and self.target_from_sensing:
                tgt = self._estimated_target(capturing)
            self._log_sample(tgt)
            self._audit_estimates()
            frozen = self.ctx.capture_over.is_set()  # the run is judged on the capture phase only
            # one truth sample for both judges (the Zenoh callbacks replace it from their own thread)
            snap = None
            if self.truth is not None and (tt := self._truth_target()) is not None and self._truth_fresh():
                vts = [box.value for box in self.truth.vehicles]
                if any(vt is not None for vt in vts):  # truth needs the vehicles' too (a tracker alone is not)
                    snap = (tt, vts)
            if tgt is not None and capturing and not frozen:
                ids, pos = [], []
                for v in capturing:
                    m = v.measured_enu(max_age_s=math.inf)
                    if m is not None:
                        ids.append(v.index)
                        pos.append(m[0])
                if ids:
                    self.mon_est.update(self.sim_now(), ids, np.array(pos), tgt[0])
                if snap is not None:
                    tids, tpos = [], []
                    for v in capturing:
                        tv = snap[1][v.index]
                        if tv is not None:
                            tids.append(v.index)
                            tpos.append(tv.pos_enu_m)
                    if tids:
                        for ev in self.mon_truth.update(
                            self.sim_now(), tids, np.array(tpos), np.asarray(snap[0].pos_enu_m)
                        ):
                            if ev.kind in ("distancing_violation", "separation"):
                                self._event(ev.kind, ev.vehicle, dict(ev.detail))
            self._judge_flight(snap)
            ids_capturing = {v.index for v in capturing}
            for v in self.vehicles:
                if v.index not in ids_capturing and not frozen:
                    self.mon_est.forget(v.index)
                    self.mon_truth.forget(v.index)
            # End of capture: duration reached, or captured and held (on the judging monitor).
            if self.capture_started is not None and not self.ctx.capture_over.is_set():
                elapsed = self.sim_now() - self.capture_started
                judge = self.mon_truth if self.truth is not None and self.mon_truth.last_s else self.mon_est
                in_phase = any(v.phase is Phase.CAPTURE or v.resuming for v in self.vehicles)
                self._own_captured = bool(judge.captured and elapsed >= hold)
                # not while the target is stale (an agent cut off from its router): its peers then look
                # silent, and "captured and held" is not current
                early = (self.mission.control.end_on_capture and self._own_captured and self._peers_captured()
                         and (self.target_from_sensing or self.target_now() is not None))
                if elapsed >= duration or early or not in_phase:
                    self.capture_end_s = self.sim_now()
                    self._event("capture_over", -1, {"elapsed_s": round(elapsed, 2), "captured": judge.captured})
                    self.ctx.capture_over.set()
            if all(v.phase in TERMINAL and not v.resuming for v in self.vehicles):
                self.ctx.capture_over.set()
                return

    def _judge_flight(self, snap: tuple[Any, list[Any]] | None) -> None:
        """The whole-flight judge: distancing (and separation) of every armed vehicle, from
        take-off to disarm, on truth (``snap``: this iteration's target and vehicles) when the
        simulator publishes it, else on telemetry."""
        now = self.sim_now()
        ids: list[int] = []
        pos: list[np.ndarray] = []
        if snap is not None:
            for v in self.vehicles:
                tv = snap[1][v.index]
                if tv is not None and tv.armed:
                    ids.append(v.index)
                    pos.append(np.asarray(tv.pos_enu_m))
            target = np.asarray(snap[0].pos_enu_m)
            self._flight_on_truth = True
        else:
            tgt = self.target_now()
            if tgt is None:
                return
            target = tgt[0]
            for v in self.vehicles:
                m = v.measured_enu(max_age_s=max(0.5 / self.speed, 0.25))
                if m is not None and v.link is not None and v.link.state.armed:
                    ids.append(v.index)
                    pos.append(m[0])
        armed = set(ids)
        for v in self.vehicles:
            if v.index not in armed:
                self.mon_flight.forget(v.index)
        if not ids:
            return
        by_id = {v.index: v for v in self.vehicles}
        for ev in self.mon_flight.update(now, ids, np.array(pos), target):
            if ev.kind in ("distancing_violation", "separation"):
                self._event(f"flight_{ev.kind}", ev.vehicle, {**ev.detail, "phase": str(by_id[ev.vehicle].phase)})

    def _truth_fresh(self) -> bool:
        """The simulator's truth is current: the mission's own target trajectory, or a
        ``target/truth`` sample younger than 0.5 s of sim time (at least 0.25 s of wall time; the
        simulator publishes it at 20 Hz with the vehicles' truth). When its samples stop (an
        agent's router is gone) nothing is judged on the last ones: a vehicle is not counted as
        held in the ring, nor its capture ended, on positions that no longer arrive."""
        src = self.target_src
        if src is not None and src.truth() is not None:
            return True
        return self.truth is not None and self.truth.target.age_s() <= max(0.5 / self.speed, 0.25)

    # ---------------------------------------------------------------------------- peers, sensing
    def _peer_silent(self, j: int) -> bool:
        """A peer that no longer counts for the fleet's start and end of capture: silent for longer
        than twice the link timeout, or never heard once the ready timeout has passed."""
        assert self.peers is not None
        box = self.peers.peers[j]
        if box.value is None:
            return time.monotonic() - self.t0 > self.ctx.deadline(self.ctx.ready_timeout_s)
        return box.age_s() > PeerStates.stale_after_s(self.ctx.link_timeout_wall_s())

    def _peers_in_capture(self) -> bool:
        """Agent: every peer has reached capture (or ended, or is silent): capture time starts for all."""
        if self.peers is None:
            return True
        started = {str(Phase.CAPTURE), str(Phase.HOLD), *(str(p) for p in TERMINAL), str(Phase.EGRESS), str(Phase.END)}
        return all(
            self._peer_silent(j) or self.peers.last_phase(j) in started for j in self.peers.peers
        )

    def _peers_captured(self) -> bool:
        """Agent: every live peer reports its vehicle captured and held (or has left capture)."""
        if self.peers is None:
            return True
        for j, box in self.peers.peers.items():
            m = box.value
            if self._peer_silent(j) or m is None:
                continue
            if m.phase == str(Phase.CAPTURE) and not m.captured:
                return False
        return True

    def _estimated_target(
        self, capturing: list[VehicleMission]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Without truth: the mean of the usable target estimates (for the telemetry-side monitor)."""
        if self.sensed is None:
            return None
        now = self.sim_now()
        ests = [e for v in (capturing or self.vehicles) if (e := self.sensed.estimate(v.index, now)) is not None]
        ests = [e for e in ests if e.usable]
        if not ests:
            return None
        return (
            np.mean([e.pos_enu_m for e in ests], axis=0),
            np.mean([e.vel_enu_m_s for e in ests], axis=0),
            np.mean([e.acc_enu_m_s2 for e in ests], axis=0),
        )

    async def _between_ticks(self, period_s: float) -> None:
        """Wait about ``period_s``, then until the next capture tick has run (bounded by ``period_s``).

        The monitor (truth checks, the flight-log and MQTT samples of every vehicle: milliseconds
        at 100 vehicles) then runs in the gap after a tick instead of delaying the next one; with
        no capture loop running it simply runs every ~1.8 periods."""
        await asyncio.sleep(0.8 * period_s)
        self._ticked.clear()
        await _wait_event(self._ticked, period_s)
