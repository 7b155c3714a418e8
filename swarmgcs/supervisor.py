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
import collections
import contextlib
import json
import logging
import math
import os
import signal
import sys
import time
from collections.abc import AsyncIterator, Callable, Coroutine
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from swarmgcs.bus import TruthCache, ZenohBus
from swarmgcs.capture import CaptureParams, ellipsoidal_distance
from swarmgcs.capture.controller import (
    Controller,
    ControllerConfig,
    Measured,
    Neighbours,
    TargetEstimate,
    egress_step,
    reach_m,
    takeoff_horizon_s,
)
from swarmgcs.config import ConfigError, Mission, vehicle_key_files, vehicle_urls
from swarmgcs.console import SafeFileHandler, say, verdict
from swarmgcs.flightlog import FlightLog, jsonable, write_summary_json
from swarmgcs.frames import FrameStack, Geodetic, LocalFrame
from swarmgcs.inputs import PeerStates, SensedFleet
from swarmgcs.mavlink import (
    CommandError,
    CommandPolicy,
    LinkClosed,
    LocalNedSetpoint,
    MavlinkConnection,
    WaitTimeout,
)
from swarmgcs.mavlink.connection import rejected_summary
from swarmgcs.mavlink.keys import KeyFileError, SigningTimestamp, read_key_file
from swarmgcs.mavlink.plausibility import PlausibilityLimits
from swarmgcs.mission import END_TIMEOUT_S, TERMINAL, MissionContext, Phase, VehicleMission
from swarmgcs.monitor import CaptureMonitor
from swarmgcs.preflight import readiness_loop, verdict_line
from swarmgcs.rundir import open_run_dir
from swarmgcs.scenario.targets import target_state
from swarmgcs.sensing import SimClock
from swarmgcs.sitlproc import SitlError, SitlProcess, exit_text
from swarmgcs.target_source import MissionTarget, TargetSource, ZenohTarget, geofence_reason, resolve_source
from swarmgcs.telemetry import OperatorCommand, Telemetry

if TYPE_CHECKING:
    from swarmgcs.liveview.foxglove_live import FoxgloveTee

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
    view: tuple[str, int] | None = None  # live page (host, port): swarmgcs/liveview; None: off
    view_token: str | None = None  # the page's command token (None: a random one, printed at start)
    foxglove_port: int | None = None  # Foxglove live WebSocket server on 127.0.0.1 (None: off)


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
        self.capture_end_s: float | None = None  # sim s: the end of the capture phase
        self._takeoff_released = False  # the fleet's take-off gate, latched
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
            on_reattach=mission.control.on_reattach,
            clear_for_takeoff=self._clear_for_takeoff,
            on_event=self._event,
        )
        self.vehicles: list[VehicleMission] = []
        self.controller = Controller(ControllerConfig.from_mission(mission))
        rng = np.random.default_rng(mission.fleet.seed + 101)
        self.ctl_state = self.controller.initial_state((self.n, self.d), rng)
        c = cap.c
        hold = self.settle_hold_s
        self.mon_est = CaptureMonitor(cap.P_array, c, hold, dim=self.d)
        self.mon_truth = CaptureMonitor(cap.P_array, c, hold, dim=self.d)
        # distancing from take-off to disarm: every sample of every armed vehicle, whatever its phase
        self.mon_flight = CaptureMonitor(cap.P_array, c, hold, dim=self.d)
        self._flight_on_truth = False
        self.flightlog: FlightLog | FoxgloveTee | None = None
        self.telemetry: Telemetry | None = None
        self.liveview: Any = None  # the live page (swarmgcs/liveview), when it is on
        self.missions_done = asyncio.Event()
        self._frames: FrameStack | None = None  # the last tick's vehicles' frames, stacked
        self._ticked = asyncio.Event()  # set by the capture loop after each tick (the monitor follows it)
        self._own_captured = False  # agent: our vehicle contained and held (shared with the peers)
        # what went wrong with the ground station itself (exit status 3): swarmgcs/supervisor.py "containment"
        self.crash: dict[str, Any] | None = None  # the first internal error: task, phase, error
        self.output_errors: list[dict[str, str]] = []  # run folder, gcs.log, flight log, summary.json
        self.sim_exit: dict[str, Any] | None = None  # the simulator child died under the flight
        self.sitl: SitlProcess | None = None
        self.signal_t: float | None = None  # monotonic time of the first Ctrl-C / SIGTERM / SIGHUP
        self.key_files: dict[str, str | None] = {}  # MAVLink url -> the signing key file of its link (a path)
        self.final: dict[str, Any] = {}  # the summary with the safety keys (set at the end of the run)
        self._operator_lock = asyncio.Lock()  # operator commands (MQTT, live page) run one at a time
        # the target (swarmgcs/target_source.py): set in _fly once the bus is open
        self.target_kind = resolve_source(mission)
        self.target_src: TargetSource | None = None
        self._no_target_since: float | None = None  # monotonic: a vehicle asked to take off, no target
        self.no_target: str | None = None  # why the fleet did not take off (preflight refused)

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
        try:  # an output that fails must not end the mission that reported the event
            if self.flightlog is not None:
                self.flightlog.write("/events", ev["t_s"], {k: v for k, v in ev.items() if k != "t_s"})
            if self.telemetry is not None:
                self.telemetry.publish_event({"sim_t_s": ev["t_s"], **{k: v for k, v in ev.items() if k != "t_s"}})
        except Exception as err:
            log.exception("event %s not published", kind)
            self.contain("events", err)
        if kind == "internal_error" and vid >= 0:  # a vehicle mission hit a bug: the whole fleet comes down
            self.contain(str(detail.get("task")), str(detail.get("error")), phase=str(detail.get("phase")), emit=False)
        if kind != "phase":
            log.warning("event: %s", ev)
        if kind in ("error", "end_failed") and not self.opts.json_out:
            # the operator is told why on the console, not only in gcs.log / summary.json
            name = f"uav{vid}"
            where = f" in {detail['phase']}" if "phase" in detail else ""
            say(f"swarmgcs: {name} FAILED{where}: {detail.get('error')}")
        line = _boundary_line(kind, vid, detail) or verdict_line(kind, vid, detail)
        if line is not None and not self.opts.json_out:  # once per episode / source, never per frame
            say(f"swarmgcs: {line}")

    # ----------------------------------------------------------------------------- containment
    def fleet_phase(self) -> str:
        """Where the flight is, for an error report: STARTUP, CAPTURE, END (or LANDING after a stop)."""
        if self.ctx.stop.is_set():
            return "LANDING"
        if self.capture_started is not None:
            return "END" if self.ctx.capture_over.is_set() else "CAPTURE"
        return "STARTUP"

    def contain(self, task: str, err: BaseException | str, *, phase: str | None = None, emit: bool = True) -> None:
        """An unexpected error in a task: recorded (the first one), told in one console line (the
        traceback is in gcs.log), and every mission brought to its safe end: vehicles in capture do
        the mission's ``end_action`` (land, or hold), the others land (swarmgcs/mission.py ``_end``)."""
        text = err if isinstance(err, str) else _describe(err)
        if self.crash is None:
            # a failure that cancelled the missions from outside is placed where they were then
            cancelled = [v.cancelled_in for v in self.vehicles if v.cancelled_in is not None]
            where = phase if phase is not None else cancelled[0] if cancelled else self.fleet_phase()
            self.crash = {
                "task": task,
                "error": text,
                "phase": where,
                "t_s": round(self.sim_now(), 3),
                "vehicle_phases": {v.name: str(v.phase) for v in self.vehicles},
            }
            action = "holding" if self.mission.control.end_action == "hold" else "landing"
            say(f"swarmgcs: internal error in {task} during {where}: {text}: {action} every vehicle (see gcs.log)")
            if emit:
                self._event("internal_error", -1, {"task": task, "phase": where, "error": text})
        else:
            log.error("further internal error in %s: %s", task, text)
        self.ctx.stop.set()
        self.ctx.capture_over.set()

    async def guard(self, task: str, coro: Coroutine[Any, Any, None]) -> None:
        """Run a fleet task; an exception in it is contained (:meth:`contain`), never propagated."""
        try:
            await coro
        except asyncio.CancelledError:
            raise
        except Exception as err:
            log.error("internal error in %s", task, exc_info=err)
            self.contain(task, err)

    def output_error(self, what: str, err: BaseException | str) -> None:
        """An output that cannot be written: one console line, recorded; the flight goes on."""
        text = err if isinstance(err, str) else _describe(err)
        if any(e["output"] == what for e in self.output_errors):
            return
        self.output_errors.append({"output": what, "error": text})
        log.error("output %s: %s", what, text)
        say(f"swarmgcs: cannot write {what}: {text}" + ("" if self.missions_done.is_set() else " (the flight goes on)"))

    async def watch_simulator(self, sitl: SitlProcess) -> None:
        """The simulator child must live as long as the flight: its death is named, every mission
        ends LOST at once (nothing is left to command), exit status 3."""
        code = await sitl.wait_exit()
        t = self.sim_now()
        how = exit_text(code)
        self.sim_exit = {"returncode": code, "how": how, "t_s": round(t, 1)}
        self.ctx.links_gone = f"simulator exited ({how})"
        self.ctx.stop.set()
        self.ctx.capture_over.set()
        say(f"swarmgcs: simulator exited ({how}) at t = {t:.1f} s: vehicles lost")
        self._event("simulator_exited", -1, {"how": how, "returncode": code})

    async def land_before_stopping_simulator(self) -> None:
        """Never stop the simulator child under a flying vehicle: every vehicle still armed on a live
        link is landed (bounded), then every vehicle the simulator's truth shows in the air is waited
        for (bounded; a vehicle out of reach is landed by PX4's own failsafe). The operator is told why.
        Never raises."""
        try:
            await self._land_before_stop()
        except Exception:
            log.exception("landing before the simulator stops")

    async def _land_before_stop(self) -> None:
        if self.sitl is None or self.sim_exit is not None:
            return
        wall_timeout = self.ctx.link_timeout_wall_s()
        flying = [v for v in self.vehicles
                  if v.link is not None and v.link.state.link_ok(wall_timeout) and v.link.state.armed]
        if flying:
            names = ", ".join(v.name for v in flying)
            say(f"swarmgcs: {names} still in the air: landing before stopping the simulator")
            self._event("land_before_stop", -1, {"vehicles": [v.index for v in flying]})

            async def land(v: VehicleMission) -> None:
                assert v.link is not None
                try:
                    await v.link.land(policy=CommandPolicy(timeout_s=0.5, retries=3))
                    await v.link.wait_for(lambda s: not s.armed, END_TIMEOUT_S, what="disarmed before the stop")
                except (CommandError, WaitTimeout, LinkClosed) as err:
                    log.error("%s: not landed before the simulator stops: %s", v.name, err)

            try:
                async with asyncio.timeout(END_TIMEOUT_S + 5.0), asyncio.TaskGroup() as tg:
                    for v in flying:
                        tg.create_task(land(v), name=f"{v.name}.land")
            except TimeoutError:
                log.error("landing before the simulator stops: timed out")
        truth = self.truth
        if truth is None:
            return

        def in_air() -> list[VehicleMission]:
            out = []
            for v in self.vehicles:
                box = truth.vehicles[v.index] if v.index < len(truth.vehicles) else None
                tv = box.value if box is not None else None
                if tv is not None and box is not None and box.age_s() < 2.0 and (tv.armed or not tv.on_ground):
                    out.append(v)
            return out

        up = in_air()
        if not up:
            return
        say(f"swarmgcs: {', '.join(v.name for v in up)} still in the air (simulator truth): "
            "waiting for the landing before stopping the simulator")
        self._event("wait_landing_before_stop", -1, {"vehicles": [v.index for v in up]})
        deadline = time.monotonic() + END_TIMEOUT_S
        while up and time.monotonic() < deadline:
            await asyncio.sleep(0.25)  # polling the truth cache (Zenoh callbacks fill it), bounded
            up = in_air()
        if up:
            say(f"swarmgcs: {', '.join(v.name for v in up)} still in the air after {END_TIMEOUT_S:.0f} s: "
                "stopping the simulator anyway")

    def safety_summary(self) -> dict[str, Any]:
        """What went wrong with the ground station itself (merged into summary.json)."""
        return {
            "error": self.crash,
            "output_errors": list(self.output_errors),
            "simulator_exit": self.sim_exit,
            "link_losses": {v.name: v.link_losses for v in self.vehicles if v.link_losses},
            "vehicles_reattached": sum(1 for v in self.vehicles if v.link_losses and v.reattached),
        }

    def _takeoff_alt(self, frame: LocalFrame) -> float:
        tz = self.altitude_enu_m if self.altitude_enu_m is not None else target_state(self.mission.target, 0.0)[0][2]
        return float(max(tz - frame.t_enu_m[2], 1.0))

    # ------------------------------------------------------------------------------- target
    def target_now(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The target's position/velocity/acceleration (ENU) from its source (swarmgcs/target_source.py),
        None if stale, absent, or outside the mission's flight volume."""
        src = self.target_src
        if src is None:
            return None
        tgt = src.now()
        if tgt is None or geofence_reason(self.mission, tgt[0]) is not None:
            return None
        return tgt

    def _truth_target(self) -> Any:
        """The target's truth for the judges: the mission's own trajectory when the ground station
        runs it, else the simulator's ``target/truth`` on Zenoh (None without one)."""
        src = self.target_src
        if src is not None and (t := src.truth()) is not None:
            return t
        return self.truth.target.value if self.truth is not None else None

    def _target_problem(self) -> str | None:
        """Why there is no target to capture now (one line naming the source), or None."""
        src = self.target_src
        if src is None:
            return "no target source"
        tgt = src.now()
        if tgt is None:
            return src.missing()
        why = geofence_reason(self.mission, tgt[0])
        if why is not None:
            return f"target from source \"{src.kind}\" outside the flight volume: {why}"
        return None

    # ------------------------------------------------------------------------------ capture loop
    async def capture_loop(self) -> None:
        rate = self.mission.control.rate_hz
        period = 1.0 / (rate * self.speed)
        loop = asyncio.get_running_loop()
        nxt = loop.time()
        target_lost_reported = False
        last_sim = self.sim_now()
        while True:  # cancelled once every mission has ended (EGRESS outlives the capture phase)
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
            leaving = [v for v in self.vehicles if v.phase is Phase.EGRESS and v.stream is not None]
            if leaving:
                self._egress_tick(leaving)
            active = [v for v in self.vehicles if v.phase is Phase.CAPTURE and v.stream is not None]
            if not active or self.ctx.capture_over.is_set():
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
        """One control tick: the fleet's arrays to the controller (swarmgcs.capture.controller),
        its setpoints to the vehicles; a vehicle without a usable estimate holds."""
        d, n = self.d, self.n
        fresh = max(0.3 / self.speed, 0.05)
        pos = np.full((n, d), np.nan)
        vel = np.full((n, d), np.nan)
        asked = np.zeros(n, dtype=bool)
        for v in active:
            m = v.measured_enu(max_age_s=fresh)
            if m is not None:
                pos[v.index], vel[v.index] = m[0][:d], m[1][:d]
                asked[v.index] = True
        if not asked.any():
            return
        vs = [v for v in active if asked[v.index]]
        idx = np.array([v.index for v in vs])
        now = self.sim_now()
        if tgt is None:  # the target from each vehicle's own relative sensing
            assert self.sensed is not None
            est = self.sensed.targets(idx.tolist(), now)
            pT, vT, aT = (np.full((n, d), np.nan) for _ in range(3))
            usable = np.zeros(n, dtype=bool)
            bound = np.zeros(n)
            pT[idx], vT[idx], aT[idx] = est.pos_enu_m[:, :d], est.vel_enu_m_s[:, :d], est.acc_enu_m_s2[:, :d]
            usable[idx], bound[idx] = est.usable, est.bound_vel_m_s
            target = TargetEstimate(pT, vT, aT, usable=usable, bound_vel_m_s=bound)
            for vid in idx[~est.usable].tolist():  # estimate lost beyond coast_s: hold (event raised)
                self.stats.lost_target_ticks[vid] = self.stats.lost_target_ticks.get(vid, 0) + 1
        else:
            target = TargetEstimate(*(a[:d] for a in tgt))
        sp, flags, self.ctl_state = self.controller.step(
            self.ctl_state, Measured(pos, vel, active=asked), target, self._neighbours(idx, now), dt_sim
        )
        for v in vs:
            if flags.hold[v.index]:
                assert v.stream is not None
                v.stream.update(v._hold_setpoint())
            elif flags.limited[v.index]:
                v.limit_ticks += 1
        go = [v for v in vs if flags.commanded[v.index]]
        if go:
            gi = np.array([v.index for v in go])
            self._send_all(go, sp.vel_m_s[gi], sp.acc_m_s2[gi])

    def _target_for(self, vs: list[VehicleMission]) -> TargetEstimate | None:
        """The target for these vehicles: truth (plus nothing) or each one's own sensed estimate."""
        d = self.d
        tgt = self.target_now()
        if tgt is not None:
            return TargetEstimate(*(a[:d] for a in tgt))
        if self.sensed is None:
            return None
        est = self.sensed.targets([v.index for v in vs], self.sim_now())
        return TargetEstimate(est.pos_enu_m, est.vel_enu_m_s, est.acc_enu_m_s2, usable=est.usable,
                              bound_vel_m_s=est.bound_vel_m_s)  # fmt: skip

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

    def _egress_tick(self, vs: list[VehicleMission]) -> None:
        """EGRESS: each vehicle flown away from the target by the controller's egress step until
        the target cannot reach it before it has landed and disarmed; then it may land."""
        d = self.d
        fresh = max(0.3 / self.speed, 0.05)
        rows = [(v, m) for v in vs if (m := v.measured_enu(max_age_s=fresh)) is not None]
        target = self._target_for([v for v, _ in rows]) if rows else None
        if not rows or target is None:
            for v in vs:
                assert v.stream is not None
                v.stream.update(v._hold_setpoint())
            return
        x = np.array([m[0][:d] for _, m in rows])
        vel = np.array([m[1][:d] for _, m in rows])
        horizon = np.array([
            max(float(m[0][2]) - (v.frame.t_enu_m[2] if v.frame is not None else 0.0), 0.0) / LAND_SPEED_M_S
            + LAND_OVERHEAD_S for v, m in rows
        ])  # fmt: skip
        speed = min(EGRESS_SPEED_M_S, self.mission.control.max_speed_m_s)
        sp, ok, clear = egress_step(self.controller.config, Measured(x, vel), target, speed, horizon)
        dist = np.linalg.norm(x - np.broadcast_to(np.asarray(target.pos_m, dtype=float), x.shape), axis=-1)
        go = []
        for k, (v, _) in enumerate(rows):
            if clear[k] and not v.egress_clear.is_set():
                v.egress_clear.set()
                self._event("egress_clear", v.index, {"distance_m": round(float(dist[k]), 2),
                                                      "landing_s": round(float(horizon[k]), 1)})  # fmt: skip
            if ok[k] and not clear[k]:
                go.append(k)
            else:
                assert v.stream is not None
                v.stream.update(v._hold_setpoint())
        if go:
            # planar capture: descend to EGRESS_ALT_M above home on the way out (s is planar; the
            # landing that is left is short, so the clearance it needs is small)
            low = np.array([(v.frame.t_enu_m[2] if v.frame is not None else 0.0) + EGRESS_ALT_M for v, _ in rows])
            alt = np.minimum(low, self.altitude_enu_m) if d == 2 and self.altitude_enu_m is not None else None
            self._send_all([rows[k][0] for k in go], sp.vel_m_s[go], sp.acc_m_s2[go], None if alt is None else alt[go])

    def _neighbours(self, idx: np.ndarray, now: float) -> Neighbours | None:
        """Where the neighbour term h_i of eq. 5 comes from: sensed neighbours, or positions (our
        own vehicles' telemetry, plus the peers' shared states when other processes fly them)."""
        if self.neighbors_from_sensing:
            assert self.sensed is not None
            off, valid = self.sensed.neighbor_offsets(idx.tolist(), now)
            full = np.zeros((self.n, *off.shape[1:]))
            fvalid = np.zeros((self.n, *valid.shape[1:]), dtype=bool)
            full[idx], fvalid[idx] = off, valid
            return Neighbours(offsets_m=full[..., : self.d], valid=fvalid)
        if self.peers is None:
            return None
        return Neighbours(others_pos_m=self.peers.positions(max(0.3 / self.speed, 0.25), _AIRBORNE)[:, : self.d])

    def _send_all(
        self, vs: list[VehicleMission], vel_enu: np.ndarray, acc_enu: np.ndarray, alt_enu_m: np.ndarray | None = None
    ) -> None:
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
            alt = np.full(k, self.altitude_enu_m) if alt_enu_m is None else np.asarray(alt_enu_m, dtype=float)
            pts = np.zeros((k, 3))
            pts[:, 2] = alt
            z_ned = frames.points_to_ned(pts)[:, 2].tolist()
        now = self.sim_now()
        fl = self.flightlog
        mode = self.mission.control.setpoint_mode
        pos_log = None if self.altitude_enu_m is None else [None, None, self.altitude_enu_m]
        alt_log = None if alt_enu_m is None or d != 2 else np.asarray(alt_enu_m, dtype=float).tolist()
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
                    {"vel_enu_m_s": vel_log[row], "acc_enu_m_s2": acc_log[row],
                     "pos_enu_m": pos_log if alt_log is None else [None, None, alt_log[row]],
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
            # one truth sample for both judges (the Zenoh callbacks replace it from their own thread)
            snap = None
            if self.truth is not None and (tt := self._truth_target()) is not None:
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
                early = self.mission.control.end_on_capture and self._own_captured and self._peers_captured()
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
            tv = self._truth_target()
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
        """Operator commands from MQTT (already authenticated and validated by Telemetry). Every
        command gets one ack, also one interrupted or still waiting when the fleet stops."""
        cmd: OperatorCommand | None = None
        try:
            while True:
                cmd = await tm.commands.get()
                ok, reason = await self.operator_command(cmd)
                tm.ack(cmd.id, ok, reason)
                cmd = None
        finally:
            if cmd is not None:
                tm.ack(cmd.id, False, "interrupted: the ground station stopped taking commands")
            tm.commands.drain("not executed: the ground station stopped taking commands")

    async def operator_command(self, cmd: OperatorCommand, source: str = "mqtt") -> tuple[bool, str]:
        """Apply one validated operator command (MQTT or the live page) and record its event."""
        async with self._operator_lock:
            ok, reason = await self._apply(cmd)
        detail = {"id": cmd.id, "action": cmd.action, "vehicles": list(cmd.vehicles), "ok": ok, "reason": reason}
        if source != "mqtt":
            detail["source"] = source
        self._event("operator", -1, detail)
        return ok, reason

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
        for col in ("vehicle", "state", "mode", "armed", "link age s", "home E,N m", "s = zᵀPz", "dist to target m"):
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
            home = "-" if v.frame is None else f"{v.frame.t_enu_m[0]:.1f}, {v.frame.t_enu_m[1]:.1f}"
            t.add_row(v.name, str(v.phase), mode, armed, age, home, s_txt, dist_txt)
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
            "target_source": self.target_kind,
            "no_target": self.no_target,
            "target": getattr(self.target_src, "summary", lambda: None)(),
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
            "security": self._security_summary(),  # links authenticated, rejections (docs/security.md)
            "mqtt": None
            if self.telemetry is None
            else {k: getattr(self.telemetry.stats, k) for k in _MQTT_STATS},
            "events": self.stats.events[-500:],
            "speed": self.speed,
            "run_dir": str(self.run_dir),
        }
        fm = self.mon_flight
        out["capture_end_s"] = self.capture_end_s
        out["capture_phase"] = {k: out[k] for k in ("min_ellipsoidal_distance", "distancing_violations",
                                                    "min_separation_m", "samples")}  # fmt: skip
        out["flight"] = {
            "judged_on": "truth" if self._flight_on_truth else "telemetry",
            "min_ellipsoidal_distance": fm.min_s if math.isfinite(fm.min_s) else None,
            "distancing_violations": fm.violations,
            "min_separation_m": fm.min_separation_m if math.isfinite(fm.min_separation_m) else None,
            "samples": fm.samples,
        }
        out["success"] = bool(
            out["captured"] and out["distancing_violations"] == 0 and fm.violations == 0 and not lost and not failed
        )
        return out

    def _security_summary(self) -> dict[str, Any]:
        z, mq = self.mission.zenoh, self.mission.mqtt
        by_sender: dict[str, dict[str, int]] = {}
        if self.truth is not None:
            by_sender.update(self.truth.rejected_by_sender())
        if self.peers is not None:
            by_sender.update(self.peers.rejected_by_sender())
        conns = {v.conn.name: v.conn for v in self.vehicles}
        sig = {url: c.signing_summary() for url, c in conns.items()}
        rejected: collections.Counter[str] = collections.Counter()
        for c in sig.values():
            rejected.update(c.get("rejected", {}))
        return {
            "mavlink": {"links": len(sig), "signed_links": sum(bool(c["signed"]) for c in sig.values()),
                        "key_files": {url: self.key_files.get(url) for url in sig},
                        "rejected": dict(sorted(rejected.items())),
                        "unsigned_used": sum(int(c.get("unsigned_used", 0)) for c in sig.values())},
            "zenoh": {"tls": z.tls is not None, "usrpwd": z.user is not None, "accepts_users": z.users_file is not None,
                      "rejected_sender": sum(sum(d.values()) for d in by_sender.values()),
                      "rejected_by_sender": by_sender},
            "mqtt": None if mq is None else {"tls": mq.tls is not False, "client_cert": bool(
                getattr(mq.tls, "cert", None)), "password": mq.username is not None},
        }


# ------------------------------------------------------------------------------------ entry


@contextlib.asynccontextmanager
async def _signals(sup: Supervisor) -> AsyncIterator[None]:
    loop = asyncio.get_running_loop()
    count = {"n": 0}

    def on_signal(signame: str) -> None:
        # Stop first, talk after: the console may be gone (SIGHUP: the terminal or SSH session
        # closed), and nothing said to it may keep the vehicles from landing.
        count["n"] += 1
        now = time.monotonic()
        if count["n"] == 1:
            sup.signal_t = now
            sup.ctx.land_all = True
            sup.ctx.stop.set()
            sup.ctx.capture_over.set()
            sup._event("shutdown", -1, {"signal": signame})
            say(f"\nswarmgcs: {signame}: landing every vehicle (again to exit at once)")
        elif signame == "SIGINT" and _exit_at_once(sup, now):  # a second Ctrl-C: the operator wants out now
            say("swarmgcs: exiting now")
            os._exit(130)
        elif signame == "SIGINT":  # the same keypress twice, or `timeout -s INT` (one intent)
            count["n"] = 1
            log.warning("SIGINT %.2f s after the first, before the landing started: counted as one",
                        now - (sup.signal_t or now))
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


def _signing_key(path: str | None, key_path: str) -> tuple[bytes | None, int | None]:
    """(key, first signing timestamp) of the key file ``path`` (named ``key_path`` in the mission), or (None, None)."""
    if path is None:
        return None, None
    try:
        key, warning = read_key_file(path)
    except KeyFileError as err:
        raise ConfigError(f"{key_path}: {err}") from None
    if warning is not None:
        log.warning("%s", warning)
        say(f"swarmgcs: warning: {warning}")
    return key, SigningTimestamp(path).start()


def _save_stamp(key_file: str, urls: list[str], conns: dict[str, MavlinkConnection]) -> None:
    """Store the last signing timestamp used with ``key_file`` (on any of its links)."""
    SigningTimestamp(key_file).save(max((conns[u].codec.signing_timestamp for u in urls if u in conns), default=0))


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
        listen = [f"{'tls' if mission.zenoh.tls is not None else 'tcp'}/127.0.0.1:0"]
    bus = ZenohBus(listen, zc, mode=mission.zenoh.mode, multicast_scouting=mission.zenoh.multicast_scouting,
                   security=mission.zenoh)
    with bus:
        sup.truth = TruthCache(bus, prefix, sup.n)
        async with contextlib.AsyncExitStack() as stack:
            sup.target_src = await _target_source(sup, bus, prefix, zc, stack)
            if not sup.opts.json_out:
                say(f"swarmgcs: {sup.target_src.describe()}")
            conns: dict[str, MavlinkConnection] = {}
            # untrusted input (swarmgcs/mavlink/plausibility.py): only the mission's sysids become
            # vehicles; telemetry the airframe cannot produce is dropped, counted, one event per episode
            limits = PlausibilityLimits.for_commanded(mission.control.max_speed_m_s, mission.control.max_accel_m_s2)

            def mav_event(index: dict[int, int]) -> Callable[[str, int, dict[str, Any]], None]:
                return lambda kind, sid, d: sup._event(kind, index.get(sid, -1), {"sysid": sid, **d})

            # MAVLink 2 signing (docs/mavlink_boundary.md, docs/security.md): one key per link, a
            # vehicle's own key or the fleet's; each key file's timestamp is stored when the run ends
            key_files = vehicle_key_files(mission)
            keys: dict[str, tuple[bytes | None, int | None]] = {}
            for i in sup.owned:
                kf = key_files[i]
                if kf is not None and kf not in keys:
                    own = bool(mission.vehicles) and mission.vehicles[i].mavlink_key_file is not None
                    where = f"vehicles[{i}].mavlink_key_file" if own else "security.mavlink_key_file"
                    keys[kf] = _signing_key(kf, where)
                    stack.callback(_save_stamp, kf, [urls[j] for j in sup.owned if key_files[j] == kf], conns)
            for i in sup.owned:
                if urls[i] not in conns:
                    index = {sysids[j]: j for j in sup.owned if urls[j] == urls[i]}
                    key, ts0 = keys.get(key_files[i] or "", (None, None))
                    conns[urls[i]] = await stack.enter_async_context(MavlinkConnection(
                        urls[i], name=urls[i], sysids=index, plausibility=limits, on_event=mav_event(index),
                        signing_key=key, signing_link_id=i % 256, signing_timestamp=ts0))
                    sup.key_files[urls[i]] = key_files[i]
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
            try:
                async with asyncio.TaskGroup() as tg:
                    # every fleet task is guarded: an exception in one is contained (Supervisor.contain)
                    op = None
                    if sup.telemetry is not None:
                        op = tg.create_task(sup.guard("fleet.operator", sup.operator_loop(sup.telemetry)),
                                            name="fleet.operator")
                    cap = tg.create_task(sup.guard("fleet.capture", sup.capture_loop()), name="fleet.capture")
                    tsrc = tg.create_task(sup.guard("fleet.target", sup.target_src.run()), name="fleet.target")
                    ready = tg.create_task(sup.guard("fleet.readiness", readiness_loop(sup, urls)),
                                           name="fleet.readiness")
                    mon = tg.create_task(sup.guard("fleet.monitor", sup.monitor_loop()), name="fleet.monitor")
                    ui = tg.create_task(sup.guard("fleet.ui", sup.ui_loop(live)), name="fleet.ui")
                    view = None
                    if sup.opts.view is not None:  # the live page: its failure is one line, never the flight's
                        from swarmgcs.liveview import start_view

                        view = start_view(sup, tg)
                    simw = None
                    if sup.sitl is not None:
                        simw = tg.create_task(sup.guard("fleet.simulator", sup.watch_simulator(sup.sitl)),
                                              name="fleet.simulator")
                    async with asyncio.TaskGroup() as missions:
                        for v in sup.vehicles:
                            missions.create_task(v.run(), name=f"{v.name}.mission")
                    # every mission has ended (landed, held, lost or failed): stop the fleet loops
                    sup.missions_done.set()
                    sup.ctx.capture_over.set()
                    for t in (cap, mon, op, simw, view, tsrc, ready):
                        if t is not None:
                            t.cancel()
                    await ui
            finally:  # also when a task group failed: the simulator is never stopped under a vehicle
                await asyncio.shield(sup.land_before_stopping_simulator())


async def _target_source(sup: Supervisor, bus: ZenohBus, prefix: str, zc: list[str],
                         stack: contextlib.AsyncExitStack) -> TargetSource:
    """The mission's target source (swarmgcs/target_source.py), opened on ``stack``."""
    kind = sup.target_kind
    if kind == "mission":
        return MissionTarget(sup.mission, sup.sim_now, lambda: sup.capture_started, bus, prefix)
    if kind == "mavlink":
        from swarmgcs.target_mavlink import MavlinkTarget

        return await stack.enter_async_context(MavlinkTarget(sup.mission, speed=sup.speed, on_event=sup._event))
    assert sup.truth is not None
    return ZenohTarget(sup.mission, sup.truth, sup.speed, zc)


async def _main(mission: Mission, opts: RunOptions) -> tuple[int, dict[str, Any]]:
    """Fly, then write the verdict. Whatever fails on the way (a task, an output, the simulator)
    the vehicles are brought down first and the verdict is still returned (exit status 3)."""
    run_dir, dir_error = open_run_dir(opts.runs_dir, mission.name)
    sup = Supervisor(mission, opts, run_dir)
    if dir_error is not None:
        sup.output_error("the run folder", f"{dir_error}; this run's files go to {run_dir}")
    handler = _open_gcs_log(sup)
    try:
        code = await _fly_and_judge(sup, mission, opts)
    finally:
        if handler is not None:
            logging.getLogger().removeHandler(handler)
            with contextlib.suppress(Exception):
                handler.close()
    summary = sup.final
    return code, summary


def _open_gcs_log(sup: Supervisor) -> logging.Handler | None:
    """gcs.log on the root logger (INFO): a handler whose write errors are one console line, once."""
    try:
        handler = SafeFileHandler(sup.run_dir / "gcs.log", on_error=lambda e: sup.output_error("gcs.log", e))
    except OSError as err:
        sup.output_error("gcs.log", err)
        return None
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    if root.level > logging.INFO or root.level == logging.NOTSET:
        root.setLevel(logging.INFO)
    return handler


async def _fly_and_judge(sup: Supervisor, mission: Mission, opts: RunOptions) -> int:
    run_dir = sup.run_dir
    live = opts.live if opts.live is not None else (sys.stdout.isatty() and not opts.json_out)
    code = 0
    cap = mission.capture
    fl0: FlightLog | None = None
    if opts.flight_log:
        try:
            fl0 = FlightLog(run_dir / "flight.mcap").open()
        except OSError as err:
            sup.output_error("flight.mcap", err)
    sup.flightlog = fl0
    if opts.foxglove_port is not None:  # the flight log's channels, live (swarmgcs/liveview/foxglove_live.py)
        from swarmgcs.liveview.foxglove_live import start_foxglove

        sup.flightlog = start_foxglove(fl0, opts.foxglove_port, quiet=opts.json_out)
    if sup.flightlog is not None:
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
                t = mission.target  # a MAVLink target: the simulator flies it too (docs/targets.md)
                extra = (["--target-vehicle", str(t.sysid)] if t.source == "mavlink" and t.message == "position"
                         and t.sysid is not None and t.sysid > mission.fleet.count else [])
                async with SitlProcess(opts.mission_path, run_dir / "sitl.log", zenoh=mission.zenoh,
                                       extra_args=extra) as sitl:
                    sup.sitl = sitl
                    if not opts.json_out:
                        say(f"swarmgcs: simulator up ({sitl.ready_line})")
                    await _fly(sup, [sitl.zenoh_endpoint], live)
            else:
                await _fly(sup, [], live)
        except SitlError as err:
            say(f"swarmgcs: error: {err}")
            code = 3
        except Exception as err:  # escaped every task (the missions have ended: a TaskGroup waits for them)
            log.error("internal error in the flight", exc_info=err)
            sup.contain("fleet", err)
    fl, sup.flightlog = sup.flightlog, None
    if fl is not None:
        try:
            await fl.aclose()
        except Exception as err:
            sup.output_error("flight.mcap", err)
        if fl0 is not None and fl0.stats.error is not None:
            sup.output_error("flight.mcap", fl0.stats.error)
    try:
        summary = sup.summary()
    except Exception as err:  # a bug in the figures must not lose the verdict
        log.error("summary failed", exc_info=err)
        sup.contain("summary", err)
        summary = _minimal_summary(sup)
    def merged() -> dict[str, Any]:
        out = {**summary, **sup.safety_summary()}
        failed = code == 3 or sup.crash is not None or sup.sim_exit is not None or bool(sup.output_errors)
        out["success"] = bool(summary["success"] and not out["link_losses"] and not failed)
        return out

    try:
        write_summary_json(run_dir, jsonable(merged()))
    except (OSError, ValueError, TypeError) as err:
        sup.output_error("summary.json", err)
    final = merged()
    final["summary_written"] = not any(e["output"] == "summary.json" for e in sup.output_errors)
    if sup.crash is not None or sup.sim_exit is not None or sup.output_errors:
        code = 3  # a runtime failure of the ground station, whatever the vehicles did
    if code == 0:
        code = 0 if final["success"] else 1
    sup.final = final
    return code


def _boundary_line(kind: str, vid: int, d: dict[str, Any]) -> str | None:
    """The console line of a MAVLink-boundary event (docs/mavlink_boundary.md), None for other kinds."""
    who = f"uav{vid}" if vid >= 0 else f"sysid {d.get('sysid')}"
    if kind == "telemetry_rejected":
        return f"{who}: implausible {d.get('message')} dropped ({d.get('reason')}, {d.get('count')} so far)"
    if kind == "address_rejected":
        msg, src, pinned = d.get("message", "frames"), d.get("source"), d.get("pinned")
        return f"{who}: {msg} from {src} ignored (vehicle pinned at {pinned})"
    if kind == "phantom_sysid":
        return f"sysid {d.get('sysid')} from {d.get('source')} ignored: not a vehicle of this mission"
    return None


def _minimal_summary(sup: Supervisor) -> dict[str, Any]:
    """The verdict's keys when the full summary could not be computed."""
    return {
        "mission": sup.mission.name,
        "judged_on": "telemetry",
        "captured": False,
        "settle_time_s": None,
        "min_ellipsoidal_distance": None,
        "distancing_violations": 0,
        "vehicles_lost": sum(1 for v in sup.vehicles if v.phase is Phase.LOST),
        "vehicles_failed": sum(1 for v in sup.vehicles if v.phase in (Phase.FAILED, Phase.FAILSAFE)),
        "vehicles": {v.name: {"sysid": v.sysid, "final_phase": str(v.phase), "error": v.error} for v in sup.vehicles},
        "events": sup.stats.events[-500:],
        "run_dir": str(sup.run_dir),
        "success": False,
    }


def _describe(err: BaseException) -> str:
    """One line for an exception (the first leaf of an exception group)."""
    while isinstance(err, BaseExceptionGroup) and err.exceptions:
        err = err.exceptions[0]
    return f"{type(err).__name__}: {err}"


def _exit_at_once(sup: Supervisor, now: float) -> bool:
    """A second Ctrl-C exits at once only when it is a second press: at least 1 s after the first
    (``timeout -s INT`` and a bouncing key send two within milliseconds) and after the landing started."""
    if sup.signal_t is None or now - sup.signal_t < 1.0:
        return False
    return any(v.phase is Phase.END or v.phase in TERMINAL for v in sup.vehicles) or not sup.vehicles


TARGET_WAIT_S = 10.0
"""Sim seconds the take-off gate waits for a target once a vehicle is ready, before the fleet is
refused (preflight, docs/targets.md)."""

# PX4 defaults the egress clearance is sized with (the take-off gate's: controller.takeoff_horizon_s)
LAND_SPEED_M_S = 0.7  # MPC_LAND_SPEED
LAND_OVERHEAD_S = 5.0  # mode switch, land detection, COM_DISARM_LAND (2 s), with margin
EGRESS_SPEED_M_S = 3.0  # relative to the target, along the outward normal
EGRESS_ALT_M = 1.5  # planar capture: the height above home a vehicle descends to while it leaves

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
    """Fly the mission; print the outcome; return the exit status (README, "Exit status")."""
    try:
        vehicle_urls(mission)
    except ConfigError:
        raise
    try:
        code, summary = asyncio.run(_main(mission, opts))
    except Exception as err:  # before the flight started (nothing flies yet): one line, exit 3
        log.error("internal error", exc_info=err)
        say(f"swarmgcs: internal error: {_describe(err)}")
        return 3
    if opts.json_out:
        say(json.dumps(jsonable({k: v for k, v in summary.items() if k != "events"})), err=False)
    else:
        say(verdict(summary, summary["mission"]), err=False)
        say(f"swarmgcs: run folder: {summary['run_dir']}", err=False)
    return code
