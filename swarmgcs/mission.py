"""One vehicle's mission: its state machine, from link-up to disarm (docs/safety.md lists what ends it and how).

WAIT_LINK → PREFLIGHT → ARM → TAKEOFF → PRESTREAM → OFFBOARD → CAPTURE → EGRESS → END → DONE, with LOST
(heartbeat older than control.link_timeout_s), FAILSAFE (PX4 left OFFBOARD by itself) and FAILED
(a command was refused or a wait ran out). A vehicle that is already armed and in the air when the
ground station starts is re-attached: it skips ARM and TAKEOFF. A LOST vehicle heard again within
``REATTACH_WINDOW_S`` is re-attached too, and landed (END → DONE), or, where the mission says
``control.on_reattach = "resume"`` and it was lost in the capture, flown back into it.

Every wait has a deadline in *sim* seconds (scaled by the simulator's speed factor when one is
known) and races the fleet's stop request, so Ctrl-C/SIGTERM lands every vehicle from wherever it
is. The landing at the end is bounded and shielded from cancellation.

Distancing from take-off to disarm (docs/capture.md): a vehicle arms only once the fleet says its
take-off spot is clear of the target for the time it needs to reach CAPTURE
(``MissionContext.clear_for_takeoff``), and after the capture it stays in OFFBOARD (EGRESS) —
the fleet's controller flying it away from the target — until the target cannot reach it before
it has landed and disarmed (``egress_clear``, bounded by ``egress_timeout_s``); only then END.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from swarmgcs.frames import Geodetic, LocalFrame
from swarmgcs.mavlink import (
    CommandError,
    CommandPolicy,
    CommandTemporarilyRejected,
    LinkClosed,
    LocalNedSetpoint,
    MavlinkConnection,
    Px4Mode,
    SetpointStream,
    VehicleLink,
    VehicleNotReady,
    VehicleState,
    WaitTimeout,
)

__all__ = ["MissionContext", "Phase", "StopRequested", "VehicleMission"]

log = logging.getLogger("swarmgcs.mission")
T = TypeVar("T")


class Phase(enum.StrEnum):
    WAIT_LINK = "WAIT_LINK"
    PREFLIGHT = "PREFLIGHT"
    ARM = "ARM"
    TAKEOFF = "TAKEOFF"
    PRESTREAM = "PRESTREAM"
    OFFBOARD = "OFFBOARD"
    CAPTURE = "CAPTURE"
    HOLD = "HOLD"  # operator hold (AUTO.LOITER) during capture; "resume" returns to CAPTURE
    EGRESS = "EGRESS"  # after capture, still OFFBOARD: away from the target until it cannot reach the landing spot
    END = "END"
    DONE = "DONE"
    LOST = "LOST"
    FAILSAFE = "FAILSAFE"
    FAILED = "FAILED"


TERMINAL = {Phase.DONE, Phase.LOST, Phase.FAILSAFE, Phase.FAILED}
END_TIMEOUT_S = 30.0  # the landing at the end (or on Ctrl-C / SIGTERM) is bounded by this, in wall time
REATTACH_WINDOW_S = 30.0
"""How long (sim s) a LOST vehicle's mission waits to hear it again: longer than PX4's offboard-loss
failsafe takes to land it from capture altitude (COM_OF_LOSS_T + the descent), so a vehicle heard
again is either still in the air (then it is landed) or seen landed and disarmed."""


class StopRequested(Exception):
    """The fleet was asked to stop (Ctrl-C, SIGTERM, operator land, end of mission)."""


@dataclass
class MissionContext:
    """What the vehicle missions share with the supervisor."""

    speed: float  # sim seconds per wall second
    control_rate_hz: float
    takeoff_alt_m: Callable[[LocalFrame], float]  # relative to home, from the vehicle's frame
    altitude_enu_m: float | None  # planar capture: z held here (mission ENU); None in 3-D
    mission_origin: Geodetic
    ready_timeout_s: float
    link_timeout_s: float
    end_action: str
    on_reattach: str = "land"  # control.on_reattach: a vehicle LOST in capture and heard again lands or resumes
    # take-off gate: True once the vehicle's spawn point is clear of the target (polled before ARM)
    clear_for_takeoff: Callable[[VehicleMission], bool] = lambda v: True
    egress_timeout_s: float = 60.0  # sim s: EGRESS ends in a landing after this, cleared or not
    stop: asyncio.Event = field(default_factory=asyncio.Event)
    capture_over: asyncio.Event = field(default_factory=asyncio.Event)
    land_all: bool = False  # set with stop when the stop means "land" whatever end_action says
    on_event: Callable[[str, int, dict[str, Any]], None] = lambda kind, vid, detail: None
    links_gone: str | None = None
    """Set (with ``stop``) when no vehicle can be reached any more (the simulator child died): the
    missions end LOST at once instead of commanding vehicles that are not there."""
    reattach_window_s: float = REATTACH_WINDOW_S

    def wall(self, sim_s: float) -> float:
        return sim_s / self.speed

    def deadline(self, sim_s: float) -> float:
        """Wall seconds to allow for something that takes sim_s of sim time: twice the nominal, so a
        simulator running at half its declared speed still makes it."""
        return 2.0 * sim_s / self.speed + 1.0

    def link_timeout_wall_s(self) -> float:
        """Heartbeat age (wall s) that marks a vehicle lost: link_timeout_s of sim time, but never
        under 1.5 s, so a simulator that slips behind its speed factor is not taken for a lost link."""
        return max(self.link_timeout_s / self.speed, 1.5)


@dataclass
class VehicleMission:
    """State and task of one vehicle (index ``index``, MAVLink ``sysid``)."""

    index: int
    sysid: int
    conn: MavlinkConnection
    ctx: MissionContext
    phase: Phase = Phase.WAIT_LINK
    link: VehicleLink | None = None
    frame: LocalFrame | None = None
    stream: SetpointStream | None = None
    error: str | None = None
    reattached: bool = False
    capture_t0: float | None = None
    limit_ticks: int = 0
    setpoints_sent: int = 0
    land_requested: asyncio.Event = field(default_factory=asyncio.Event)
    egress_clear: asyncio.Event = field(default_factory=asyncio.Event)  # set by the fleet in EGRESS
    first_setpoint_t: float | None = None
    last_setpoint_t: float | None = None
    link_losses: int = 0  # times the vehicle was LOST (and possibly heard again)
    cancelled_in: str | None = None  # the phase its mission was in when cancelled from outside
    lost_in_capture: bool = False  # the last LOST came during CAPTURE (or an operator hold)
    resuming: bool = False  # on_reattach = "resume": LOST in capture, waiting to be heard again or re-entering it
    _enu_cache: tuple[object, LocalFrame, tuple[np.ndarray, np.ndarray]] | None = field(
        default=None, init=False, repr=False
    )

    @property
    def name(self) -> str:
        return f"uav{self.index}"

    def set_phase(self, phase: Phase, **detail: Any) -> None:
        if phase is not self.phase:
            log.info("%s: %s -> %s %s", self.name, self.phase, phase, detail or "")
            self.ctx.on_event("phase", self.index, {"from": str(self.phase), "to": str(phase), **detail})
            self.phase = phase
            if phase is Phase.CAPTURE or phase in (Phase.DONE, Phase.FAILED, Phase.FAILSAFE, Phase.END):
                self.resuming = False

    # ------------------------------------------------------------------ telemetry in mission ENU
    def measured_enu(self, max_age_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(pos_enu_m, vel_enu_m_s) from the newest LOCAL_POSITION_NED, None if older than max_age_s.

        Mapped once per sample (the control loop, the monitor and the log all ask for it): the
        arrays are shared and read-only."""
        if self.link is None or self.frame is None:
            return None
        lp = self.link.local_position
        if lp is None or self.link.loop_time() - lp.rx_t_s > max_age_s:
            return None
        cached = self._enu_cache
        if cached is not None and cached[0] is lp and cached[1] is self.frame:
            return cached[2]
        pos = self.frame.pos_to_enu(np.asarray(lp.pos_ned_m))
        vel = self.frame.vec_to_enu(np.asarray(lp.vel_ned_m_s))
        pos.flags.writeable = False
        vel.flags.writeable = False
        self._enu_cache = (lp, self.frame, (pos, vel))
        return pos, vel

    # ---------------------------------------------------------------------------------- helpers
    async def _race(self, aw: Awaitable[T]) -> T:
        """Await ``aw`` unless the fleet stop comes first (then StopRequested)."""
        task = asyncio.ensure_future(aw)
        stopper = asyncio.ensure_future(self.ctx.stop.wait())
        lander = asyncio.ensure_future(self.land_requested.wait())
        try:
            done, _ = await asyncio.wait({task, stopper, lander}, return_when=asyncio.FIRST_COMPLETED)
            if task in done:
                return task.result()
            raise StopRequested
        finally:
            for t in (task, stopper, lander):
                if not t.done():
                    t.cancel()
                    with contextlib.suppress(asyncio.CancelledError, Exception):
                        await t

    def _policy(self) -> CommandPolicy:
        # Link latency is wall time, whatever the simulator's speed: MAVSDK's 0.5 s per try.
        return CommandPolicy(timeout_s=0.5, retries=3)

    async def _wait(self, pred: Callable[[VehicleState], bool], sim_timeout_s: float, what: str) -> VehicleState:
        assert self.link is not None
        return await self._race(self.link.wait_for(pred, self.ctx.deadline(sim_timeout_s), what=what))

    def _hold_setpoint(self) -> LocalNedSetpoint:
        if self.ctx.altitude_enu_m is not None and self.frame is not None:
            z_ned = float(self.frame.pos_to_ned(np.array([0.0, 0.0, self.ctx.altitude_enu_m]))[2])
            return LocalNedSetpoint(
                pos_ned_m=(None, None, z_ned), vel_ned_m_s=(0.0, 0.0, None), acc_ned_m_s2=(0.0, 0.0, None)
            )
        return LocalNedSetpoint(vel_ned_m_s=(0.0, 0.0, 0.0), acc_ned_m_s2=(0.0, 0.0, 0.0))

    # --------------------------------------------------------------------------------- the task
    async def run(self) -> None:
        """The whole mission of this vehicle; never raises except CancelledError.

        Whatever ends it (the mission's end, a stop, a refused command, a bug in the ground
        station, a cancellation from outside) the vehicle is sent its safe command and waited for,
        bounded and shielded (:meth:`_end`). An unexpected exception is reported to the fleet as an
        ``internal_error`` event (the supervisor then brings every vehicle down)."""
        try:
            await self._fly()
            while self.phase is Phase.LOST and await self._reattach():
                pass  # resumed capture and LOST again: wait for it again (each wait bounded)
        except StopRequested:
            pass
        except (CommandError, WaitTimeout, LinkClosed, VehicleNotReady, OSError, ValueError) as err:
            if self.ctx.links_gone is None:
                self.error = f"{type(err).__name__}: {err}"
                log.error("%s: %s in %s", self.name, self.error, self.phase)
                self.ctx.on_event("error", self.index, {"phase": str(self.phase), "error": self.error})
                self.set_phase(Phase.FAILED, error=self.error)
        except asyncio.CancelledError:
            self.cancelled_in = str(self.phase)
            self.stream = None
            await self._end_bounded()
            raise
        except Exception as err:  # a bug: this vehicle is brought down, the fleet is told
            self.error = f"internal error: {type(err).__name__}: {err}"
            log.exception("%s: internal error in %s", self.name, self.phase)
            phase = str(self.phase)
            self.set_phase(Phase.FAILED, error=self.error)
            self.ctx.on_event("internal_error", self.index, {"task": f"{self.name}.mission", "phase": phase,
                                                             "error": f"{type(err).__name__}: {err}"})
        finally:
            self.stream = None
        await self._end_bounded()

    async def _end_bounded(self) -> None:
        """:meth:`_end`, shielded from cancellation; it never raises (a failure is logged)."""
        if self.ctx.links_gone is not None and self.link is not None:
            self.set_phase(Phase.LOST, reason=self.ctx.links_gone)  # nothing left to command
            return
        try:
            await asyncio.shield(self._end())
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("%s: the end of the mission failed", self.name)
            if self.phase not in TERMINAL:
                self.set_phase(Phase.FAILED, error="end: internal error")

    async def _reattach(self) -> bool:
        """LOST: wait (bounded by ``reattach_window_s``) to hear the vehicle again. Heard: it is
        re-attached and, when the mission says ``control.on_reattach = "resume"`` and it was lost in
        the capture, is still armed in the air and the capture phase is not over, it re-enters the
        capture (pre-stream, OFFBOARD, CAPTURE: returns True once that ends); otherwise it is put in
        END and :meth:`_end` lands it (or sees it already landed, disarmed): returns False."""
        assert self.link is not None
        ctx = self.ctx
        self.link_losses += 1
        resume = ctx.on_reattach == "resume" and self.lost_in_capture
        self.resuming = resume and not (ctx.capture_over.is_set() or ctx.stop.is_set() or self.land_requested.is_set())
        try:
            st = await self._race(
                self.link.wait_for(
                    lambda s: s.link_ok(ctx.link_timeout_wall_s()),
                    ctx.deadline(ctx.reattach_window_s),
                    what="heard again after the link loss",
                )
            )
        except WaitTimeout:
            self.resuming = False
            log.warning("%s: not heard again within %.0f s of sim time: stays LOST", self.name, ctx.reattach_window_s)
            return False
        except BaseException:
            self.resuming = False
            raise
        self.reattached = True
        mode = st.heartbeat.mode_name if st.heartbeat else "?"
        go_on = (resume and st.armed and st.in_air and not ctx.capture_over.is_set() and not ctx.stop.is_set()
                 and not self.land_requested.is_set())  # fmt: skip
        ctx.on_event("reattached", self.index, {"after": "LOST", "mode": mode, "armed": st.armed,
                                                "action": "resume" if go_on else "land"})  # fmt: skip
        if go_on:
            self.lost_in_capture = False
            try:
                await self._capture_in_stream(reattached=True)
            finally:
                self.resuming = False
            return True
        self.resuming = False
        self.set_phase(Phase.END, reattached=True, armed=st.armed)
        if st.armed:  # still flying (PX4's failsafe may be bringing it down): land it; _end waits for disarm
            self.land_requested.set()
            await self.link.land(policy=self._policy())
        return False

    async def _fly(self) -> None:
        ctx = self.ctx
        self.set_phase(Phase.WAIT_LINK)
        self.link = await self._race(self.conn.wait_vehicle(self.sysid, timeout_s=ctx.deadline(ctx.ready_timeout_s)))
        link = self.link
        self.set_phase(Phase.PREFLIGHT)
        st = await self._wait(
            lambda s: (
                s.link_ok(ctx.link_timeout_wall_s())
                and s.local_position is not None
                and (s.gps_origin is not None or s.home is not None)
                and ((s.is_armable and s.has_3d_fix) or (s.armed and s.in_air))
            ),
            ctx.ready_timeout_s,
            "ready to arm (pre-arm checks, 3D fix, local position, origin)",
        )
        org = st.gps_origin if st.gps_origin is not None else st.home
        assert org is not None
        self.frame = LocalFrame.from_origins(Geodetic(org.lat_deg, org.lon_deg, org.alt_amsl_m), ctx.mission_origin)
        # the stream rates were asked for at the first heartbeat (MavlinkConnection(stream_plan=...),
        # swarmgcs/mavlink/rates.py), in the background
        if st.armed and st.in_air:
            self.reattached = True
            ctx.on_event("reattached", self.index, {"mode": st.heartbeat.mode_name if st.heartbeat else "?"})
        else:
            await self._wait_clear_for_takeoff()
            self.set_phase(Phase.ARM)
            await self._arm()
            self.set_phase(Phase.TAKEOFF)
            alt = ctx.takeoff_alt_m(self.frame)
            await self._race(link.takeoff(alt, policy=self._policy()))
            home_z = self.frame.t_enu_m[2]
            await self._wait(
                lambda s: (
                    s.armed
                    and s.local_position is not None
                    and -s.local_position.pos_ned_m[2] >= 0.9 * alt - 0.2 + 0.0 * home_z
                ),
                60.0,
                f"takeoff to {alt:.1f} m",
            )
        await self._capture_in_stream()

    async def _capture_in_stream(self, **detail: Any) -> None:
        """Pre-stream, OFFBOARD, CAPTURE (then egress and the end action) inside one setpoint
        stream: from the take-off, or again after a re-attach (``on_reattach = "resume"``)."""
        ctx = self.ctx
        link = self.link
        assert link is not None
        self.set_phase(Phase.PRESTREAM, **detail)
        rate = ctx.control_rate_hz * ctx.speed
        async with link.setpoint_stream(rate_hz=rate, max_age_s=max(3.0 / rate, ctx.wall(0.1))) as stream:
            stream.update(self._hold_setpoint())
            await self._race(asyncio.sleep(ctx.wall(1.2)))
            self.set_phase(Phase.OFFBOARD)
            await self._race(
                link.set_mode(Px4Mode.OFFBOARD, confirm_timeout_s=ctx.deadline(3.0), policy=self._policy())
            )
            self.stream = stream
            self.capture_t0 = asyncio.get_running_loop().time()
            self.set_phase(Phase.CAPTURE)
            try:
                await self._watch_capture()
            finally:
                self.stream = None
            if self.phase is Phase.CAPTURE:
                await self._egress(stream)
            if self.phase in (Phase.CAPTURE, Phase.HOLD, Phase.EGRESS):
                await self._finish_in_stream()

    # ----------------------------------------------------------------------- operator commands
    async def operator_hold(self) -> str | None:
        """Hold (AUTO.LOITER) a capturing vehicle; returns a refusal reason or None."""
        if self.phase is not Phase.CAPTURE or self.link is None:
            return f"{self.name} is {self.phase}, not capturing"
        self.set_phase(Phase.HOLD, by="operator")  # first, so the watch loop does not call it a failsafe
        try:
            await self.link.hold(confirm_timeout_s=self.ctx.deadline(3.0), policy=self._policy())
        except BaseException:
            if self.phase is Phase.HOLD:
                self.set_phase(Phase.CAPTURE, by="operator hold failed")
            raise
        return None

    async def operator_resume(self) -> str | None:
        """Back to OFFBOARD capture after an operator hold."""
        if self.phase is not Phase.HOLD or self.link is None:
            return f"{self.name} is {self.phase}, not on hold"
        await self.link.set_mode(Px4Mode.OFFBOARD, confirm_timeout_s=self.ctx.deadline(3.0), policy=self._policy())
        # the controller restarts the reference model from the measured state (the vehicle was
        # not controlled while on hold)
        self.set_phase(Phase.CAPTURE, by="operator")
        return None

    def operator_land(self) -> str | None:
        if self.phase in TERMINAL or self.phase is Phase.END:
            return f"{self.name} is {self.phase}"
        self.land_requested.set()
        return None

    async def _arm(self) -> None:
        assert self.link is not None
        for attempt in range(5):
            try:
                await self._race(self.link.arm(policy=self._policy()))
                break
            except CommandTemporarilyRejected:
                if attempt == 4:
                    raise
                await self._race(asyncio.sleep(self.ctx.wall(1.0)))
        await self._wait(lambda s: s.armed, 5.0, "armed in heartbeat")

    async def _watch_capture(self) -> None:
        """Until the capture is over: watch the link and PX4's mode."""
        assert self.link is not None
        ctx = self.ctx
        while not ctx.capture_over.is_set() and not ctx.stop.is_set() and not self.land_requested.is_set():
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(ctx.wall(0.2)):
                    await ctx.capture_over.wait()
            st = self.link.state
            if not st.link_ok(ctx.link_timeout_wall_s()):
                self.lost_in_capture = True
                self.set_phase(Phase.LOST, heartbeat_age_s=round(st.heartbeat_age_s * ctx.speed, 2))
                return
            if self.phase is Phase.HOLD:
                continue  # the operator put it in Hold: not a failsafe
            if st.mode is not Px4Mode.OFFBOARD or not st.armed:
                self.set_phase(Phase.FAILSAFE, mode=st.heartbeat.mode_name if st.heartbeat else "?", armed=st.armed)
                return

    async def _wait_clear_for_takeoff(self) -> None:
        """Stay disarmed on the ground until the fleet says the target cannot reach this spot
        before the vehicle is capturing (bounded by ready_timeout_s: then TimeoutError, FAILED)."""
        ctx = self.ctx
        if ctx.clear_for_takeoff(self):
            return
        self.ctx.on_event("takeoff_wait", self.index, {"reason": "target near the take-off spot"})
        try:
            async with asyncio.timeout(ctx.deadline(ctx.ready_timeout_s)):
                while not ctx.clear_for_takeoff(self):
                    await self._race(asyncio.sleep(ctx.wall(0.2)))
        except TimeoutError:
            raise WaitTimeout(
                f"the target stayed within reach of the take-off spot for control.ready_timeout_s = "
                f"{ctx.ready_timeout_s:g} s (take-off gate, docs/capture.md): not taking off"
            ) from None

    async def _egress(self, stream: SetpointStream) -> None:
        """After the capture, in OFFBOARD: the fleet's controller flies the vehicle away from the
        target (``self.stream``) until it sets ``egress_clear``. Skipped when the operator or a
        signal asked to land now; ends early if PX4 leaves OFFBOARD or the link is lost."""
        ctx = self.ctx
        if ctx.land_all or ctx.stop.is_set() or self.land_requested.is_set():
            return
        assert self.link is not None
        self.set_phase(Phase.EGRESS)
        self.stream = stream
        t_end = asyncio.get_running_loop().time() + ctx.wall(ctx.egress_timeout_s)
        try:
            while not self.egress_clear.is_set():
                if asyncio.get_running_loop().time() > t_end:
                    ctx.on_event("egress_timeout", self.index, {"timeout_s": ctx.egress_timeout_s})
                    return
                if ctx.stop.is_set() or self.land_requested.is_set():
                    return
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(ctx.wall(0.2)):
                        await self.egress_clear.wait()
                st = self.link.state
                if not st.link_ok(ctx.link_timeout_wall_s()):
                    self.set_phase(Phase.LOST, heartbeat_age_s=round(st.heartbeat_age_s * ctx.speed, 2))
                    return
                if st.mode is not Px4Mode.OFFBOARD or not st.armed:
                    self.set_phase(Phase.FAILSAFE, mode=st.heartbeat.mode_name if st.heartbeat else "?", armed=st.armed)
                    return
        finally:
            self.stream = None

    async def _finish_in_stream(self) -> None:
        """End of capture with the stream still alive: switch mode before it stops."""
        self.set_phase(Phase.END)
        await self._end_action()

    async def _end_action(self) -> None:
        assert self.link is not None
        land = self.ctx.land_all or self.ctx.end_action == "land" or self.land_requested.is_set()
        if land:
            await self.link.land(policy=self._policy())
        else:
            await self.link.hold(policy=self._policy())

    async def _end(self) -> None:
        """Bounded end of the mission: land (or hold) and wait for disarm, whatever happened."""
        link = self.link
        if link is None:
            if self.phase not in TERMINAL:
                self.set_phase(Phase.DONE)
            return
        try:
            async with asyncio.timeout(END_TIMEOUT_S):
                st = link.state
                if st.link_ok(self.ctx.link_timeout_wall_s()) and st.armed:
                    land = (
                        self.ctx.land_all
                        or self.ctx.end_action == "land"
                        or self.land_requested.is_set()
                        or self.phase is not Phase.END
                    )
                    if self.phase is not Phase.END or self.ctx.land_all:
                        if self.phase not in (Phase.LOST,):
                            self.set_phase(Phase.END) if self.phase not in TERMINAL else None
                        if land:
                            await link.land(policy=self._policy())
                        else:
                            await link.hold(policy=self._policy())
                    if land:
                        await link.wait_for(lambda s: not s.armed, END_TIMEOUT_S, what="disarmed after landing")
        except (CommandError, WaitTimeout, LinkClosed, TimeoutError) as err:
            log.error("%s: could not complete landing: %s", self.name, err)
            self.ctx.on_event("end_failed", self.index, {"error": str(err)})
            if self.phase not in TERMINAL:
                self.set_phase(Phase.FAILED, error=f"end: {err}")
            return
        if self.phase not in TERMINAL:
            self.set_phase(Phase.DONE)


def finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None
