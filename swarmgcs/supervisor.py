"""The fleet supervisor: vehicle missions, the capture loop, monitors, outputs, shutdown.

Structure (one asyncio.TaskGroup, every task named):

- ``uav<i>.mission`` per vehicle: its state machine (swarmgcs.mission), from link-up to landed;
- ``fleet.capture``: the capture law (eq. 4-5) for every vehicle in CAPTURE at the control rate,
  evaluated in one vectorised call, each vehicle's setpoint handed to its own setpoint stream.
  (Evaluating the law in one numpy call instead of N per-vehicle tasks costs one call's overhead
  per tick instead of N; the per-vehicle *missions* stay independent tasks, so a lost vehicle only
  drops out of the array.)
- ``fleet.monitor``: invariants on the ground station's own estimates and, when a simulator
  publishes it on Zenoh, on ground truth; the run is judged on truth when there is truth.
- ``fleet.ui``: the live terminal view (or plain progress lines when stdout is not a terminal).

Shutdown: the first Ctrl-C / SIGTERM sets ``stop`` with "land": every mission lands its vehicle
and waits for disarm (bounded, shielded). A second Ctrl-C exits at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import signal
import sys
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from swarmgcs.bus import TruthCache, ZenohBus
from swarmgcs.capture import (
    CaptureParams,
    capture_control,
    closing_speed_guard,
    ellipsoidal_distance,
    interaction_from_offsets,
    interaction_term,
    target_state,
)
from swarmgcs.capture.errors import BoundedErrors
from swarmgcs.capture.reference import feedback_setpoint, limit_norm, reference_step
from swarmgcs.config import ConfigError, Mission, vehicle_urls
from swarmgcs.console import say, verdict
from swarmgcs.flightlog import FlightLog, jsonable, write_summary_json
from swarmgcs.frames import FrameStack, Geodetic, LocalFrame
from swarmgcs.inputs import PeerStates, SensedFleet
from swarmgcs.mavlink import CommandError, LinkClosed, LocalNedSetpoint, MavlinkConnection, WaitTimeout
from swarmgcs.mavlink.connection import rejected_summary
from swarmgcs.mavlink.keys import KeyFileError, SigningTimestamp, read_key_file
from swarmgcs.mavlink.plausibility import PlausibilityLimits
from swarmgcs.mission import TERMINAL, MissionContext, Phase, VehicleMission
from swarmgcs.monitor import CaptureMonitor
from swarmgcs.rundir import make_run_dir
from swarmgcs.sensing import SimClock
from swarmgcs.sitlproc import SitlError, SitlProcess
from swarmgcs.telemetry import OperatorCommand, Telemetry

__all__ = ["RunOptions", "run_mission"]

log = logging.getLogger("swarmgcs.supervisor")


@dataclass
class RunOptions:
    mission_path: Path
    duration_s: float | None = None
    json_out: bool = False
    runs_dir: Path = Path("runs")
    live: bool | None = None  # None: live view when stdout is a terminal
    flight_log: bool = True  # False (``--no-log``): no flight.mcap (measurements; `swarmgcs report` needs it)
    owned: tuple[int, ...] | None = None
    """Vehicles this process flies (None: the whole fleet). ``swarmgcs agent`` flies one; the
    others are peers heard on Zenoh (``uav/<id>/state``)."""
    vehicle_urls: dict[int, str] = field(default_factory=dict)  # per-vehicle URL overrides (agent --vehicle)
    zenoh_connect: tuple[str, ...] = ()  # extra Zenoh endpoints to connect to (agent --zenoh-connect)


@dataclass
class _Stats:
    tick_jitter_s: list[float] = field(default_factory=list)  # ticks with vehicles in capture
    all_tick_jitter_s: list[float] = field(default_factory=list)  # every tick (start-up and landing too)
    ticks: int = 0
    target_stale_ticks: int = 0
    lost_target_ticks: dict[int, int] = field(default_factory=dict)  # sensing: ticks held without an estimate
    events: list[dict[str, Any]] = field(default_factory=list)


class Supervisor:
    def __init__(self, mission: Mission, opts: RunOptions, run_dir: Path) -> None:
        self.mission = mission
        self.opts = opts
        self.run_dir = run_dir
        cap = mission.capture
        self.params = CaptureParams.from_config(cap)
        self.d = cap.dim
        self.speed = mission.sitl.speed if mission.sitl is not None else 1.0
        self.n = mission.fleet.count
        self.owned: tuple[int, ...] = tuple(range(self.n)) if opts.owned is None else tuple(opts.owned)
        self.agent = opts.owned is not None
        self.target_from_sensing = mission.estimation.source == "sensing"
        self.neighbors_from_sensing = mission.sensing.neighbors == "sensing"
        self.sensed: SensedFleet | None = None
        self.peers: PeerStates | None = None
        self.stats = _Stats()
        self._truth: TruthCache | None = None
        self._sim_clock: SimClock | None = None
        self.t0 = time.monotonic()
        self.capture_started: float | None = None
        altitude = None
        if cap.dim == 2:
            ctl_alt = mission.control.altitude_m
            altitude = ctl_alt if ctl_alt is not None else mission.target.pos_enu_m[2]
        self.altitude_enu_m = altitude
        o = mission.origin
        self.ctx = MissionContext(
            speed=self.speed,
            control_rate_hz=mission.control.rate_hz,
            takeoff_alt_m=self._takeoff_alt,
            altitude_enu_m=altitude,
            mission_origin=Geodetic(o.lat_deg, o.lon_deg, o.alt_m),
            ready_timeout_s=mission.control.ready_timeout_s,
            link_timeout_s=mission.control.link_timeout_s,
            end_action=mission.control.end_action,
            on_event=self._event,
        )
        self.vehicles: list[VehicleMission] = []
        self.errors = BoundedErrors(
            (self.n, self.d),
            cap.b_v,
            cap.b_a,
            mission.estimation.errors,
            mission.estimation.error_tau_s,
            np.random.default_rng(mission.fleet.seed + 101),
        )
        c = cap.c
        hold = self.settle_hold_s
        self.mon_est = CaptureMonitor(cap.P_array, c, hold, dim=self.d)
        self.mon_truth = CaptureMonitor(cap.P_array, c, hold, dim=self.d)
        self.flightlog: FlightLog | None = None
        self.telemetry: Telemetry | None = None
        self.missions_done = asyncio.Event()
        self._frames: FrameStack | None = None  # the last tick's vehicles' frames, stacked
        self._ticked = asyncio.Event()  # set by the capture loop after each tick (the monitor follows it)
        self._own_captured = False  # agent: our vehicle contained and held (shared with the peers)

    @property
    def settle_hold_s(self) -> float:
        """How long every vehicle must stay contained for the capture to count: the mission's
        ``settle_hold_s``, but at most half the capture phase when ``--duration`` shortens it (a
        20 s run of a mission that asks for an 80 s hold is judged on holding for 10 s)."""
        hold = self.mission.control.settle_hold_s
        if self.opts.duration_s is not None:
            hold = min(hold, 0.5 * self.opts.duration_s)
        return hold

    # --------------------------------------------------------------------------- time and events
    @property
    def truth(self) -> TruthCache | None:
        """The simulator's truth and clock on Zenoh (set when the mission has a simulator)."""
        return self._truth

    @truth.setter
    def truth(self, truth: TruthCache | None) -> None:
        self._truth = truth
        self._sim_clock = SimClock(truth.clock) if truth is not None else None

    def sim_now(self) -> float:
        """Mission time in sim seconds: the simulator's own clock (Zenoh ``clock``) when it publishes
        one, extrapolated from the newest sample by at most 0.5 s (:class:`SimClock`); else wall
        time × the declared speed. (A simulator that cannot keep up with its speed factor, or stalls,
        must not make the ground station's clock run ahead.)"""
        clock = self._sim_clock
        if clock is not None:
            now = clock.now()
            if now is not None and clock.box.age_s() < 1.0:
                return now
        return (time.monotonic() - self.t0) * self.speed

    def _event(self, kind: str, vid: int, detail: dict[str, Any]) -> None:
        ev = {"t_s": round(self.sim_now(), 3), "kind": kind, "vehicle": vid, **detail}
        self.stats.events.append(ev)
        if self.flightlog is not None:
            self.flightlog.write("/events", ev["t_s"], {k: v for k, v in ev.items() if k != "t_s"})
        if self.telemetry is not None:
            self.telemetry.publish_event({"sim_t_s": ev["t_s"], **{k: v for k, v in ev.items() if k != "t_s"}})
        if kind != "phase":
            log.warning("event: %s", ev)
        if kind in ("error", "end_failed") and not self.opts.json_out:
            # the operator is told why on the console, not only in gcs.log / summary.json
            name = f"uav{vid}"
            where = f" in {detail['phase']}" if "phase" in detail else ""
            say(f"swarmgcs: {name} FAILED{where}: {detail.get('error')}")

    def _takeoff_alt(self, frame: LocalFrame) -> float:
        tz = self.altitude_enu_m if self.altitude_enu_m is not None else target_state(self.mission.target, 0.0)[0][2]
        return float(max(tz - frame.t_enu_m[2], 1.0))

    # ------------------------------------------------------------------------------- target
    def target_now(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The target's position/velocity/acceleration (ENU) from Zenoh, None if stale."""
        if self.truth is None:
            return None
        box = self.truth.target
        if box.value is None or box.age_s() * self.speed > self.mission.sensing.coast_s:
            return None
        m = box.value
        return np.asarray(m.pos_enu_m), np.asarray(m.vel_enu_m_s), np.asarray(m.acc_enu_m_s2)

    # ------------------------------------------------------------------------------ capture loop
    async def capture_loop(self) -> None:
        rate = self.mission.control.rate_hz
        period = 1.0 / (rate * self.speed)
        loop = asyncio.get_running_loop()
        nxt = loop.time()
        target_lost_reported = False
        last_sim = self.sim_now()
        while not self.ctx.capture_over.is_set():
            self._ticked.set()
            nxt += period
            delay = nxt - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            now = loop.time()
            late = now - nxt
            if late > period:  # missed ticks are skipped, not bunched
                nxt = now
            self.stats.ticks += 1
            self.stats.all_tick_jitter_s.append(max(late, 0.0))
            sim = self.sim_now()
            # the reference model integrates the simulator's elapsed time (bounded around nominal)
            dt_sim = min(max(sim - last_sim, 0.25 / rate), 4.0 / rate)
            last_sim = sim
            self._share_states(sim)
            active = [v for v in self.vehicles if v.phase is Phase.CAPTURE and v.stream is not None]
            if not active:
                continue
            self.stats.tick_jitter_s.append(max(late, 0.0))  # a tick that controls vehicles
            if self.target_from_sensing:
                self._tick(active, None, dt_sim)
                continue
            tgt = self.target_now()
            if tgt is None:
                self.stats.target_stale_ticks += 1
                if not target_lost_reported:
                    self._event("target_lost", -1, {"coast_s": self.mission.sensing.coast_s})
                    target_lost_reported = True
                continue  # no update: each stream's stale guard holds its vehicle
            if target_lost_reported:
                self._event("target_regained", -1, {})
                target_lost_reported = False
            self._tick(active, tgt, dt_sim)

    def _share_states(self, sim_t: float) -> None:
        """Every control tick: own telemetry to the sensing inputs (each measurement is placed from
        the vehicle's position at its time) and to the peers (``uav/<id>/state``)."""
        if self.sensed is None and self.peers is None:
            return
        fresh = max(0.3 / self.speed, 0.05)
        for v in self.vehicles:
            m = v.measured_enu(max_age_s=fresh)
            if m is None:
                continue
            if self.sensed is not None:
                self.sensed.push_own(v.index, sim_t, m[0], m[1])
            if self.peers is not None:
                self.peers.publish(v.index, sim_t, m[0], m[1], str(v.phase), captured=self._own_captured)

    def _tick(self, active: list[VehicleMission], tgt: tuple[np.ndarray, ...] | None, dt_sim: float) -> None:
        d = self.d
        ctl = self.mission.control
        p = self.params
        meas = []
        vs = []
        for v in active:
            m = v.measured_enu(max_age_s=max(0.3 / self.speed, 0.05))
            if m is not None:
                meas.append(m)
                vs.append(v)
        if not vs:
            return
        now = self.sim_now()
        if tgt is None:  # the target from each vehicle's own relative sensing
            assert self.sensed is not None
            est = self.sensed.targets([v.index for v in vs], now)
            for row in np.flatnonzero(~est.usable).tolist():
                v = vs[row]
                assert v.stream is not None
                v.stream.update(v._hold_setpoint())  # estimate lost beyond coast_s: hold (event raised)
                self.stats.lost_target_ticks[v.index] = self.stats.lost_target_ticks.get(v.index, 0) + 1
            keep = np.flatnonzero(est.usable)
            if keep.size == 0:
                return
            vs = [vs[row] for row in keep.tolist()]
            meas = [meas[row] for row in keep.tolist()]
            pT, vhat, ahat = est.pos_enu_m[keep], est.vel_enu_m_s[keep], est.acc_enu_m_s2[keep]
            # The closing-speed guard must hold for the true target velocity: tighten it by the
            # larger of the mission's b_v and the filter's own online bound on its velocity error.
            guard_b_v: float | np.ndarray = np.maximum(self.mission.capture.b_v, est.bound_vel_m_s[keep])
        x = np.array([m[0][:d] for m in meas])
        vel = np.array([m[1][:d] for m in meas])
        if tgt is not None:
            guard_b_v = self.mission.capture.b_v
            idx = np.array([v.index for v in vs])
            pT, vT, aT = (a[:d] for a in tgt)
            ev_all, ea_all = self.errors.step(
                dt_sim, np.zeros((self.n, d)) if self.errors.mode == "random" else self._z_all(pT), p.P
            )
            vhat = vT + ev_all[idx]
            ahat = aT + ea_all[idx]
        h = self._interaction(vs, x, now)
        cap_cfg = self.mission.capture
        if ctl.setpoint_mode == "reference":
            xr = np.array([v.ref_x if v.ref_x is not None else x[k] for k, v in enumerate(vs)])
            vr0 = np.array([v.ref_v if v.ref_v is not None else vel[k] for k, v in enumerate(vs)])
            u = capture_control(xr, vr0, pT, vhat, ahat, p, h=h)
            xr, vr, acc, limited = reference_step(
                xr, vr0, u, p.mass_kg, dt_sim, x, vel, ctl.reanchor_gain, ctl.max_speed_m_s, ctl.max_accel_m_s2
            )
            w, guard = closing_speed_guard(
                x - pT, vr - vhat, p.P, cap_cfg.closing_rate_s, cap_cfg.closing_margin_m, guard_b_v
            )
            vr = vhat + w
            vcmd = vr
            acc = _drop_inward(acc, x - pT, p.P, guard)
            for k, v in enumerate(vs):
                v.ref_x, v.ref_v = xr[k], vr[k]
        else:
            u = capture_control(x, vel, pT, vhat, ahat, p, h=h)
            vcmd, acc, limited = feedback_setpoint(
                vel, u, p.mass_kg, ctl.feedback_tau_s, ctl.max_speed_m_s, ctl.max_accel_m_s2
            )
            w, guard = closing_speed_guard(
                x - pT, vcmd - vhat, p.P, cap_cfg.closing_rate_s, cap_cfg.closing_margin_m, guard_b_v
            )
            vcmd, _ = limit_norm(vhat + w, ctl.max_speed_m_s)
            acc = _drop_inward(acc, x - pT, p.P, guard)
        for k in np.flatnonzero(limited).tolist():
            vs[k].limit_ticks += 1
        self._send_all(vs, vcmd, acc)

    def _interaction(self, vs: list[VehicleMission], x: np.ndarray, now: float) -> np.ndarray:
        """The neighbour term h_i of eq. 5: from sensed neighbours, or from positions (our own
        vehicles' telemetry, plus the peers' shared states when other processes fly them)."""
        p = self.params
        if self.neighbors_from_sensing:
            assert self.sensed is not None
            off, valid = self.sensed.neighbor_offsets([v.index for v in vs], now)
            return interaction_from_offsets(off, valid, p.repulsion_kind, p.sigma, p.r_v_m)
        if self.peers is None:
            return interaction_term(x, p.repulsion_kind, p.sigma, p.r_v_m)
        others = self.peers.positions(max(0.3 / self.speed, 0.25), _AIRBORNE)[:, : self.d]
        if others.shape[0] == 0:
            return interaction_term(x, p.repulsion_kind, p.sigma, p.r_v_m)
        return interaction_term(np.vstack([x, others]), p.repulsion_kind, p.sigma, p.r_v_m)[: x.shape[0]]

    def _z_all(self, pT: np.ndarray) -> np.ndarray:
        z = np.zeros((self.n, self.d))
        for v in self.vehicles:
            m = v.measured_enu(max_age_s=math.inf)
            if m is not None:
                z[v.index] = m[0][: self.d] - pT
        return z

    def _send_all(self, vs: list[VehicleMission], vel_enu: np.ndarray, acc_enu: np.ndarray) -> None:
        """One tick's setpoints: mapped to each vehicle's NED frame in one operation, then sent
        (and logged) vehicle by vehicle. Planar capture holds the mission altitude in each frame."""
        d = self.d
        k = len(vs)
        vframes = [v.frame for v in vs if v.frame is not None]
        assert len(vframes) == k
        frames = self._frames
        if frames is None or not frames.same(vframes):  # stacked again only when the fleet changes
            frames = self._frames = FrameStack(vframes)
        va = np.zeros((k, 2, 3))  # (vehicle, velocity/acceleration, ENU axis)
        va[:, 0, :d] = vel_enu
        va[:, 1, :d] = acc_enu
        va_ned = frames.vecs_to_ned(va).tolist()
        vel_log = va[:, 0].tolist()
        acc_log = va[:, 1].tolist()
        z_ned: list[float] = []
        if d == 2:
            assert self.altitude_enu_m is not None
            z_ned = frames.points_to_ned(np.tile([0.0, 0.0, self.altitude_enu_m], (k, 1)))[:, 2].tolist()
        now = self.sim_now()
        fl = self.flightlog
        mode = self.mission.control.setpoint_mode
        pos_log = None if self.altitude_enu_m is None else [None, None, self.altitude_enu_m]
        for row, v in enumerate(vs):
            assert v.stream is not None
            vn, an = va_ned[row]
            if d == 2:
                sp = LocalNedSetpoint(
                    pos_ned_m=(None, None, z_ned[row]),
                    vel_ned_m_s=(vn[0], vn[1], None),
                    acc_ned_m_s2=(an[0], an[1], None),
                )
            else:
                sp = LocalNedSetpoint(vel_ned_m_s=(vn[0], vn[1], vn[2]), acc_ned_m_s2=(an[0], an[1], an[2]))
            v.stream.update(sp)
            v.setpoints_sent += 1
            if v.first_setpoint_t is None:
                v.first_setpoint_t = now
            v.last_setpoint_t = now
            if fl is not None:
                fl.write(
                    f"/vehicle/{v.index}/setpoint",
                    now,
                    {"vel_enu_m_s": vel_log[row], "acc_enu_m_s2": acc_log[row], "pos_enu_m": pos_log,
                     "setpoint_mode": mode},
                )  # fmt: skip

    # --------------------------------------------------------------------------------- monitor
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
            if tgt is not None and capturing and not frozen:
                ids, pos = [], []
                for v in capturing:
                    m = v.measured_enu(max_age_s=math.inf)
                    if m is not None:
                        ids.append(v.index)
                        pos.append(m[0])
                if ids:
                    self.mon_est.update(self.sim_now(), ids, np.array(pos), tgt[0])
                if self.truth is not None and self.truth.target.value is not None:
                    tids, tpos = [], []
                    for v in capturing:
                        tv = self.truth.vehicles[v.index].value
                        if tv is not None:
                            tids.append(v.index)
                            tpos.append(tv.pos_enu_m)
                    if tids:
                        for ev in self.mon_truth.update(
                            self.sim_now(), tids, np.array(tpos), np.asarray(self.truth.target.value.pos_enu_m)
                        ):
                            if ev.kind in ("distancing_violation", "separation"):
                                self._event(ev.kind, ev.vehicle, dict(ev.detail))
            ids_capturing = {v.index for v in capturing}
            for v in self.vehicles:
                if v.index not in ids_capturing and not frozen:
                    self.mon_est.forget(v.index)
                    self.mon_truth.forget(v.index)
            # End of capture: duration reached, or captured and held (on the judging monitor).
            if self.capture_started is not None and not self.ctx.capture_over.is_set():
                elapsed = self.sim_now() - self.capture_started
                judge = self.mon_truth if self.truth is not None and self.mon_truth.last_s else self.mon_est
                in_phase = any(v.phase is Phase.CAPTURE for v in self.vehicles)
                self._own_captured = bool(judge.captured and elapsed >= hold)
                if elapsed >= duration or (self._own_captured and self._peers_captured()) or not in_phase:
                    self._event("capture_over", -1, {"elapsed_s": round(elapsed, 2), "captured": judge.captured})
                    self.ctx.capture_over.set()
            if all(v.phase in TERMINAL for v in self.vehicles):
                self.ctx.capture_over.set()
                return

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
        started = {str(Phase.CAPTURE), str(Phase.HOLD), *(str(p) for p in TERMINAL), str(Phase.END)}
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

    def _audit_estimates(self) -> None:
        """Sensing: each vehicle's target estimate against the simulator's truth (when there is one):
        errors beyond b_v, b_a become events; estimates go to the flight log."""
        if self.sensed is None:
            return
        tt = self.truth.target.value if self.truth is not None else None
        if tt is not None and self.truth is not None and self.truth.target.age_s() * self.speed < 1.0:
            for vid, ev in self.sensed.audit(tt):
                self._event(ev.kind, vid, dict(ev.detail))
        fl = self.flightlog
        if fl is None:
            return
        now = self.sim_now()
        for v in self.vehicles:
            est = self.sensed.estimate(v.index, now)
            if est is None:
                continue
            fl.write(
                f"/vehicle/{v.index}/estimate",
                now,
                {
                    "target_pos_enu_m": est.pos_enu_m.tolist(),
                    "target_vel_enu_m_s": est.vel_enu_m_s.tolist(),
                    "target_acc_enu_m_s2": est.acc_enu_m_s2.tolist(),
                    "track": est.track.name,
                    "bound_vel_m_s": _finite(est.bound_vel_m_s),
                    "bound_acc_m_s2": _finite(est.bound_acc_m_s2),
                    "age_s": _finite(est.age_s),
                },
            )

    async def _between_ticks(self, period_s: float) -> None:
        """Wait about ``period_s``, then until the next capture tick has run (bounded by ``period_s``).

        The monitor (truth checks, the flight-log and MQTT samples of every vehicle: milliseconds
        at 100 vehicles) then runs in the gap after a tick instead of delaying the next one; with
        no capture loop running it simply runs every ~1.8 periods."""
        await asyncio.sleep(0.8 * period_s)
        self._ticked.clear()
        await _wait_event(self._ticked, period_s)

    def _log_sample(self, tgt: tuple[np.ndarray, np.ndarray, np.ndarray] | None) -> None:
        fl = self.flightlog
        tm = self.telemetry
        t = self.sim_now()
        rows: list[tuple[VehicleMission, tuple[np.ndarray, np.ndarray], bool]] = []
        for v in self.vehicles:
            m = v.measured_enu(max_age_s=math.inf)
            if m is None or v.link is None:
                continue
            due = tm is not None and tm.state_due(v.index)
            if fl is not None or due:
                rows.append((v, m, due))
        s_all: list[float | None] = [None] * len(rows)
        if tgt is not None and rows:
            d = self.d
            z = np.array([m[0][:d] for _, m, _ in rows]) - tgt[0][:d]
            s_all = ellipsoidal_distance(z, self.params.P).tolist()
        for (v, m, due), sval in zip(rows, s_all, strict=True):
            assert v.link is not None
            st = v.link.state
            rec = {
                "pos_enu_m": m[0].tolist(),
                "vel_enu_m_s": m[1].tolist(),
                "s": sval,
                "mode": st.heartbeat.mode_name if st.heartbeat else None,
                "armed": st.armed,
                "mission_state": str(v.phase),
                "link_age_s": _finite(st.heartbeat_age_s * self.speed),
                "battery": (st.battery.remaining_pct / 100.0)
                if st.battery is not None and st.battery.remaining_pct is not None
                else None,
            }
            if fl is not None:
                fl.write(f"/vehicle/{v.index}/telemetry", t, rec)
            if tm is not None and due:
                tm.publish_state(v.index, {"sim_t_s": t, **rec})
        if fl is None:
            return
        if self.truth is not None:
            tv = self.truth.target.value
            if tv is not None:
                fl.write("/target/truth", t, {"pos_enu_m": list(tv.pos_enu_m), "vel_enu_m_s": list(tv.vel_enu_m_s)})
            for i, box in enumerate(self.truth.vehicles):
                vt = box.value
                if vt is not None:
                    fl.write(
                        f"/vehicle/{i}/truth", t, {"pos_enu_m": list(vt.pos_enu_m), "vel_enu_m_s": list(vt.vel_enu_m_s)}
                    )
        elif tgt is not None:
            fl.write("/target/estimate", t, {"pos_enu_m": tgt[0].tolist(), "vel_enu_m_s": tgt[1].tolist()})

    # ------------------------------------------------------------------------------- operator
    async def operator_loop(self, tm: Telemetry) -> None:
        """Operator commands from MQTT (already authenticated and validated by Telemetry)."""
        while True:
            cmd = await tm.commands.get()
            ok, reason = await self._apply(cmd)
            tm.ack(cmd.id, ok, reason)
            self._event(
                "operator",
                -1,
                {"id": cmd.id, "action": cmd.action, "vehicles": list(cmd.vehicles), "ok": ok, "reason": reason},
            )

    async def _apply(self, cmd: OperatorCommand) -> tuple[bool, str]:
        by_id = {v.index: v for v in self.vehicles}
        reasons: list[str] = []
        for vid in cmd.vehicles:
            v = by_id.get(vid)
            if v is None:
                reasons.append(f"unknown vehicle {vid}")
                continue
            try:
                async with asyncio.timeout(self.ctx.deadline(5.0) + 1.0):
                    if cmd.action == "hold":
                        r = await v.operator_hold()
                    elif cmd.action == "resume":
                        r = await v.operator_resume()
                    else:
                        r = v.operator_land()
            except (TimeoutError, CommandError, WaitTimeout, LinkClosed) as err:
                r = f"{v.name}: {type(err).__name__}: {err}"
            if r is not None:
                reasons.append(r)
        return (not reasons, "; ".join(reasons))

    # ------------------------------------------------------------------------------------ UI
    async def ui_loop(self, live: bool) -> None:
        if not live:
            last = ""
            while not await _wait_event(self.missions_done, 1.0):
                line = " ".join(f"{v.name}:{v.phase}" for v in self.vehicles)
                if line != last and not self.opts.json_out:
                    say(f"[{self.sim_now():7.1f} s] {line}")
                    last = line
            return
        from rich.live import Live

        try:
            with Live(self._table(), refresh_per_second=4, transient=False) as lv:
                while not await _wait_event(self.missions_done, 0.25):
                    lv.update(self._table())
                lv.update(self._table())
        except (OSError, ValueError) as exc:  # the terminal went away: the flight goes on without a view
            log.warning("live view stopped: %s", exc)
            while not await _wait_event(self.missions_done, 1.0):
                pass

    def _table(self) -> Any:
        from rich.table import Table

        t = Table(title=f"swarmgcs — {self.mission.name}  t = {self.sim_now():.1f} s", expand=False)
        for col in ("vehicle", "state", "mode", "armed", "link age s", "s = zᵀPz", "dist to target m"):
            t.add_column(col)
        tgt = self.target_now()
        for v in self.vehicles:
            st = v.link.state if v.link is not None else None
            mode = st.heartbeat.mode_name if st is not None and st.heartbeat is not None else "-"
            armed = "yes" if st is not None and st.armed else "no"
            age = f"{st.heartbeat_age_s * self.speed:.1f}" if st is not None and st.heartbeat else "-"
            m = v.measured_enu(max_age_s=math.inf)
            s_txt, dist_txt = "-", "-"
            if m is not None and tgt is not None:
                z = m[0][: self.d] - tgt[0][: self.d]
                s_txt = f"{float(ellipsoidal_distance(z, self.params.P)):.3f}"
                dist_txt = f"{float(np.linalg.norm(m[0] - tgt[0])):.1f}"
            t.add_row(v.name, str(v.phase), mode, armed, age, s_txt, dist_txt)
        judge = self.mon_truth if self.mon_truth.last_s else self.mon_est
        c2 = self.params.c**2
        inside = sum(1 for s in judge.last_s.values() if 1.0 < s <= c2)
        t.caption = (
            f"contained {inside}/{self.n}  (1 < s ≤ c² = {c2:.2f})   violations {judge.violations}   "
            f"settle {judge.settle_time_s if judge.settle_time_s is not None else '-'}"
        )
        return t

    # ------------------------------------------------------------------------------- summary
    def summary(self) -> dict[str, Any]:
        judged_on = "truth" if self.truth is not None and self.mon_truth.samples else "telemetry"
        judge = self.mon_truth if judged_on == "truth" else self.mon_est
        lost = [v.index for v in self.vehicles if v.phase is Phase.LOST]
        failed = [v.index for v in self.vehicles if v.phase in (Phase.FAILED, Phase.FAILSAFE)]
        jit = np.asarray(self.stats.tick_jitter_s) * 1000.0
        jit_all = np.asarray(self.stats.all_tick_jitter_s) * 1000.0
        out: dict[str, Any] = {
            "mission": self.mission.name,
            "judged_on": judged_on,
            **judge.summary(),
            "vehicles_lost": len(lost),
            "vehicles_failed": len(failed),
            "setpoint_mode": self.mission.control.setpoint_mode,
            "setpoint_rate_hz": {v.name: _rate(v) for v in self.vehicles},
            "loop_jitter_ms_p50": float(np.percentile(jit, 50)) if jit.size else None,
            "loop_jitter_ms_p99": float(np.percentile(jit, 99)) if jit.size else None,
            "loop_jitter_ms_p99_whole_run": float(np.percentile(jit_all, 99)) if jit_all.size else None,
            "loop_jitter_ticks": {"capture": int(jit.size), "whole_run": int(jit_all.size)},
            "vehicles": {
                v.name: {
                    "sysid": v.sysid,
                    "final_phase": str(v.phase),
                    "error": v.error,
                    "reattached": v.reattached,
                    "limit_active_ticks": v.limit_ticks,
                }
                for v in self.vehicles
            },
            "telemetry_estimate": self.mon_est.summary(),
            "target_stale_ticks": self.stats.target_stale_ticks,
            "estimation": self.sensed.summary()
            if self.sensed is not None
            else {"source": "truth", "errors": self.mission.estimation.errors},
            "neighbors": self.mission.sensing.neighbors,
            "target_lost_ticks": {f"uav{k}": n for k, n in sorted(self.stats.lost_target_ticks.items())},
            "owned": list(self.owned),
            "agent": self.agent,
            "peers_heard": self.peers.heard() if self.peers is not None else None,
            "zenoh_rejected": self.truth.rejected() if self.truth is not None else 0,
            "zenoh_rejected_by_reason": {  # swarmgcs/bus.py: malformed, future, out_of_order (+ resync events)
                "truth": self.truth.rejected_by_reason() if self.truth is not None else {},
                "peers": self.peers.rejected_by_reason() if self.peers is not None else {},
            },
            "mavlink_rejected": rejected_summary({v.name: v.link for v in self.vehicles},
                                                 [v.conn for v in self.vehicles]),
            "mqtt": None
            if self.telemetry is None
            else {k: getattr(self.telemetry.stats, k) for k in _MQTT_STATS},
            "events": self.stats.events[-500:],
            "speed": self.speed,
            "run_dir": str(self.run_dir),
        }
        out["success"] = bool(out["captured"] and out["distancing_violations"] == 0 and not lost and not failed)
        return out


# ------------------------------------------------------------------------------------ entry


@contextlib.asynccontextmanager
async def _signals(sup: Supervisor) -> AsyncIterator[None]:
    loop = asyncio.get_running_loop()
    count = {"n": 0}

    def on_signal(signame: str) -> None:
        # Stop first, talk after: the console may be gone (SIGHUP: the terminal or SSH session
        # closed), and nothing said to it may keep the vehicles from landing.
        count["n"] += 1
        if count["n"] == 1:
            sup.ctx.land_all = True
            sup.ctx.stop.set()
            sup.ctx.capture_over.set()
            sup._event("shutdown", -1, {"signal": signame})
            say(f"\nswarmgcs: {signame}: landing every vehicle (again to exit at once)")
        elif signame == "SIGINT":  # a second Ctrl-C: the operator wants out now
            say("swarmgcs: exiting now")
            os._exit(130)
        else:  # a repeated SIGTERM / SIGHUP: the landing goes on (it is bounded)
            log.warning("%s while landing: ignored (a second Ctrl-C exits at once)", signame)

    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        try:
            loop.add_signal_handler(sig, on_signal, sig.name)
            installed.append(sig)
        except (NotImplementedError, RuntimeError):  # pragma: no cover - non-main thread
            pass
    try:
        yield
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)


def _signing_key(mission: Mission) -> tuple[bytes | None, int | None]:
    """(key, first signing timestamp) of ``[security] mavlink_key_file``, or (None, None)."""
    path = mission.security.mavlink_key_file
    if path is None:
        return None, None
    try:
        key, warning = read_key_file(path)
    except KeyFileError as err:
        raise ConfigError(f"security.mavlink_key_file: {err}") from None
    if warning is not None:
        log.warning("%s", warning)
        say(f"swarmgcs: warning: {warning}")
    return key, SigningTimestamp(path).start()


async def _fly(sup: Supervisor, zenoh_connect: list[str], live: bool) -> None:
    mission = sup.mission
    urls = vehicle_urls(mission)
    for i, url in sup.opts.vehicle_urls.items():
        urls[i] = url
    sysids: list[int] = []
    for i in range(sup.n):
        given = mission.vehicles[i].sysid if mission.vehicles else None
        sysids.append(given if given is not None else i + 1)
    prefix = f"{mission.zenoh.prefix.rstrip('/')}/{mission.name}"
    zc = list(mission.zenoh.connect) + zenoh_connect + list(sup.opts.zenoh_connect)
    listen = list(mission.zenoh.listen)
    if mission.zenoh.mode == "peer" and not listen:
        # Peers that only connect to a hub never get each other's samples (docs/zenoh.md §4): the
        # ground station (and every agent) also listens on loopback, any port, so that gossip links
        # it directly to the other agents and to any other publisher connected to the same hub.
        listen = ["tcp/127.0.0.1:0"]
    bus = ZenohBus(listen, zc, mode=mission.zenoh.mode, multicast_scouting=mission.zenoh.multicast_scouting)
    with bus:
        sup.truth = TruthCache(bus, prefix, sup.n)
        async with contextlib.AsyncExitStack() as stack:
            conns: dict[str, MavlinkConnection] = {}
            # untrusted input (swarmgcs/mavlink/plausibility.py): only the mission's sysids become
            # vehicles; telemetry the airframe cannot produce is dropped, counted, one event per episode
            limits = PlausibilityLimits.for_commanded(mission.control.max_speed_m_s, mission.control.max_accel_m_s2)

            def mav_event(index: dict[int, int]) -> Callable[[str, int, dict[str, Any]], None]:
                return lambda kind, sid, d: sup._event(kind, index.get(sid, -1), {"sysid": sid, **d})

            key, ts0 = _signing_key(mission)  # MAVLink 2 signing (docs/mavlink_boundary.md)
            if key is not None:
                stamp = SigningTimestamp(str(mission.security.mavlink_key_file))
                stack.callback(lambda: stamp.save(max((c.codec.signing_timestamp for c in conns.values()), default=0)))
            for i in sup.owned:
                if urls[i] not in conns:
                    index = {sysids[j]: j for j in sup.owned if urls[j] == urls[i]}
                    conns[urls[i]] = await stack.enter_async_context(MavlinkConnection(
                        urls[i], name=urls[i], sysids=index, plausibility=limits, on_event=mav_event(index),
                        signing_key=key, signing_link_id=i % 256, signing_timestamp=ts0))
            sup.vehicles = [
                VehicleMission(index=i, sysid=sysids[i], conn=conns[urls[i]], ctx=sup.ctx) for i in sup.owned
            ]
            if sup.target_from_sensing or sup.neighbors_from_sensing:
                sup.sensed = stack.enter_context(
                    SensedFleet(bus, mission, sup.owned, asyncio.get_running_loop(), sup.sim_now,
                                on_event=lambda vid, ev: sup._event(ev.kind, vid, dict(ev.detail)))
                )
            if sup.agent:
                sup.peers = PeerStates(bus, prefix, sup.n, sup.owned, sender=f"agent-{'-'.join(map(str, sup.owned))}")
                stack.callback(sup.peers.close)
            if mission.mqtt is not None and sup.agent:
                log.warning("agent mode: [mqtt] is not used (one broker session per fleet, not per agent)")
                if not sup.opts.json_out:
                    say("swarmgcs: agent mode: [mqtt] telemetry is off (run it from one process)")
            elif mission.mqtt is not None:
                sup.telemetry = await stack.enter_async_context(Telemetry(mission.mqtt, mission.name, range(sup.n)))
            async with asyncio.TaskGroup() as tg:
                op = None
                if sup.telemetry is not None:
                    op = tg.create_task(sup.operator_loop(sup.telemetry), name="fleet.operator")
                cap = tg.create_task(sup.capture_loop(), name="fleet.capture")
                mon = tg.create_task(sup.monitor_loop(), name="fleet.monitor")
                ui = tg.create_task(sup.ui_loop(live), name="fleet.ui")
                async with asyncio.TaskGroup() as missions:
                    for v in sup.vehicles:
                        missions.create_task(v.run(), name=f"{v.name}.mission")
                # every mission has ended (landed, held, lost or failed): stop the fleet loops
                sup.missions_done.set()
                sup.ctx.capture_over.set()
                for t in (cap, mon, op):
                    if t is not None:
                        t.cancel()
                await ui


async def _main(mission: Mission, opts: RunOptions) -> tuple[int, dict[str, Any]]:
    run_dir = make_run_dir(opts.runs_dir, mission.name)
    logging.basicConfig(
        filename=run_dir / "gcs.log", level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    sup = Supervisor(mission, opts, run_dir)
    live = opts.live if opts.live is not None else (sys.stdout.isatty() and not opts.json_out)
    code = 0
    cap = mission.capture
    if opts.flight_log:
        sup.flightlog = FlightLog(run_dir / "flight.mcap").open()
        sup.flightlog.write_meta(
            0.0,
            mission=mission.name,
            P=cap.P,
            c=cap.c,
            alpha=cap.alpha,
            dim=cap.dim,
            vehicles=list(sup.owned),
            beta=cap.beta,
            gamma=cap.gamma,
            control_rate_hz=mission.control.rate_hz,
            setpoint_mode=mission.control.setpoint_mode,
            target_kind=mission.target.kind,
            start_unix_s=time.time(),
        )
    async with _signals(sup):
        try:
            if mission.sitl is not None and not sup.agent:  # an agent never starts a simulator
                async with SitlProcess(opts.mission_path, run_dir / "sitl.log") as sitl:
                    if not opts.json_out:
                        say(f"swarmgcs: simulator up ({sitl.ready_line})")
                    await _fly(sup, [sitl.zenoh_endpoint], live)
            else:
                await _fly(sup, [], live)
        except SitlError as err:
            say(f"swarmgcs: error: {err}")
            code = 3
    fl, sup.flightlog = sup.flightlog, None
    if fl is not None:
        await fl.aclose()
    summary = sup.summary()
    write_summary_json(run_dir, jsonable(summary))
    if code == 0:
        code = 0 if summary["success"] else 1
    return code, summary


def _drop_inward(acc: np.ndarray, z: np.ndarray, P: np.ndarray, guard: np.ndarray) -> np.ndarray:
    """Where the closing-speed guard acts, remove the inward-normal part of the feed-forward, so the
    vehicle is never pushed toward the target by an attraction the guard has cancelled."""
    if not np.any(guard):
        return acc
    n = z @ P.T
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    inward = np.minimum(np.einsum("ij,ij->i", acc, n), 0.0)
    return acc - np.where(guard, inward, 0.0)[:, None] * n


_AIRBORNE = frozenset({str(Phase.CAPTURE)})
"""Peers whose shared position enters the neighbour term: those in capture, as in one process."""

_MQTT_STATS = ("published", "dropped", "queued", "reconnects", "connects", "commands_expired", "commands_superseded")


def _rate(v: VehicleMission) -> float:
    """Capture setpoints per sim second, between the vehicle's first and last one."""
    if v.first_setpoint_t is None or v.last_setpoint_t is None or v.setpoints_sent < 2:
        return 0.0
    span = v.last_setpoint_t - v.first_setpoint_t
    return round((v.setpoints_sent - 1) / span, 2) if span > 0 else 0.0


async def _wait_event(ev: asyncio.Event, timeout_s: float) -> bool:
    """True if ``ev`` is set within timeout_s."""
    try:
        async with asyncio.timeout(timeout_s):
            await ev.wait()
    except TimeoutError:
        return False
    return True


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None




def run_mission(mission: Mission, opts: RunOptions) -> int:
    """Fly the mission; print the outcome; return the exit status (DESIGN §10)."""
    try:
        vehicle_urls(mission)
    except ConfigError:
        raise
    code, summary = asyncio.run(_main(mission, opts))
    if opts.json_out:
        say(json.dumps(jsonable({k: v for k, v in summary.items() if k != "events"})), err=False)
    else:
        say(verdict(summary, summary["mission"]), err=False)
        say(f"swarmgcs: run folder: {summary['run_dir']}", err=False)
    return code
