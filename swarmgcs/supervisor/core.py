"""The supervisor's shared state and the services every part uses.

:class:`SupervisorCore` owns the run's state (set once in ``__init__``: the mission, the
controller's state, the monitors, the outputs), the clock (``swarmgcs/supervisor/clock.py``), the
event fan-out (the events list, the flight log's ``/events``, MQTT, the console), the containment
of internal errors and unwritable outputs, and the target as the judges and the loops read it.
The other modules of this package add one concern each to it (``swarmgcs/supervisor/__init__.py``)."""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Coroutine
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from swarmgcs.bus import TruthCache
from swarmgcs.capture import CaptureParams
from swarmgcs.capture.controller import Controller, ControllerConfig, TargetEstimate
from swarmgcs.config import Mission
from swarmgcs.console import say
from swarmgcs.flightlog import FlightLog
from swarmgcs.frames import FrameStack, Geodetic, LocalFrame
from swarmgcs.inputs import PeerStates, SensedFleet
from swarmgcs.mission import MissionContext, VehicleMission
from swarmgcs.monitor import CaptureMonitor
from swarmgcs.preflight import verdict_line
from swarmgcs.scenario.targets import target_state
from swarmgcs.sitlproc import SitlProcess
from swarmgcs.supervisor.clock import MissionClock
from swarmgcs.supervisor.options import RunOptions
from swarmgcs.target_source import TargetSource, geofence_reason, resolve_source
from swarmgcs.telemetry import Telemetry

if TYPE_CHECKING:
    from swarmgcs.liveview.foxglove_live import FoxgloveTee

log = logging.getLogger("swarmgcs.supervisor")


@dataclass
class _Stats:
    tick_jitter_s: list[float] = field(default_factory=list)  # ticks with vehicles in capture
    all_tick_jitter_s: list[float] = field(default_factory=list)  # every tick (start-up and landing too)
    ticks: int = 0
    target_stale_ticks: int = 0
    peer_stale_ticks: int = 0  # agent: ticks held because a peer in capture went silent
    lost_target_ticks: dict[int, int] = field(default_factory=dict)  # sensing: ticks held without an estimate
    events: list[dict[str, Any]] = field(default_factory=list)


class SupervisorCore:
    """State, clock, events, containment and the target (the module docstring)."""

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
        self.clock = MissionClock(self.speed)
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
        # what went wrong with the ground station itself (exit status 3): SupervisorCore.contain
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
    def t0(self) -> float:
        """Wall time (monotonic) of the start of the run."""
        return self.clock.t0

    @property
    def truth(self) -> TruthCache | None:
        """The simulator's truth and clock on Zenoh (set when the mission has a simulator)."""
        return self._truth

    @truth.setter
    def truth(self, truth: TruthCache | None) -> None:
        self._truth = truth
        self.clock.follow(truth.clock if truth is not None else None)

    def sim_now(self) -> float:
        """Mission time in sim seconds (:meth:`MissionClock.now`)."""
        return self.clock.now()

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
        """The fleet's take-off gate: swarmgcs/supervisor/takeoff.py."""
        raise NotImplementedError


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


def _describe(err: BaseException) -> str:
    """One line for an exception (the first leaf of an exception group)."""
    while isinstance(err, BaseExceptionGroup) and err.exceptions:
        err = err.exceptions[0]
    return f"{type(err).__name__}: {err}"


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
