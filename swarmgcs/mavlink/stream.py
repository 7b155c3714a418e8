"""Offboard setpoint streaming with a stale-setpoint hold and refusal of non-finite setpoints."""

from __future__ import annotations

import asyncio
import logging
import math
from types import TracebackType
from typing import TYPE_CHECKING, Final, Self

from swarmgcs.mavlink.commands import LinkClosed
from swarmgcs.mavlink.types import LocalNedSetpoint

if TYPE_CHECKING:
    from swarmgcs.mavlink.vehicle import VehicleLink

_log = logging.getLogger("swarmgcs.mavlink.link")

# --------------------------------------------------------------------------------------------
# SetpointStream
# --------------------------------------------------------------------------------------------
_FIRST_FILL_PERIODS: Final = 1.5


class SetpointStream:
    """Keeps a vehicle's offboard setpoints flowing at ``rate_hz`` without repeating stale ones.

    ``update(sp)`` sends ``sp`` at once. The stream task (``"vehicle{sysid}.setpoints"``) fills
    gaps: while the latest update is at most ``max_age_s`` old it re-sends it to keep the rate;
    once it is older (the control loop missed its deadline) it sends ``sp.hold()`` instead: zero
    velocity and acceleration, keeping a commanded z position and yaw. Before any update it holds
    with zero velocity. ``holding`` says which; ``hold_count`` counts hold setpoints sent.

    A setpoint with a non-finite component is never sent: ``update`` counts it in
    ``refused_count`` and sends the hold of the last good setpoint instead (one log line per run of
    refusals), so bad numbers from upstream can neither reach the vehicle nor raise in flight.
    """

    def __init__(self, link: VehicleLink, *, rate_hz: float = 20.0, max_age_s: float = 0.25) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        if not (math.isfinite(max_age_s) and max_age_s > 0):
            raise ValueError(f"max_age_s must be > 0, got {max_age_s!r}")
        self._link = link
        self._period_s = 1.0 / rate_hz
        self._max_age_s = max_age_s
        self._latest: LocalNedSetpoint | None = None
        self._latest_t = -math.inf
        self._last_tx_t = -math.inf
        self._last_was_fill = False
        self._task: asyncio.Task[None] | None = None
        self._stopping = False
        self.holding = True
        self.sent_count = 0
        self.hold_count = 0
        self.refused_count = 0
        self._refusing = False
        self.error: BaseException | None = None

    _DEFAULT_HOLD: Final = LocalNedSetpoint(vel_ned_m_s=(0.0, 0.0, 0.0), acc_ned_m_s2=(0.0, 0.0, 0.0))

    @property
    def latest(self) -> LocalNedSetpoint | None:
        return self._latest

    @property
    def running(self) -> bool:
        return self._task is not None and not self._task.done()

    def update(self, setpoint: LocalNedSetpoint) -> None:
        """Send ``setpoint`` now and make it the one the stream keeps alive (a non-finite one is
        refused: the hold of the last good setpoint is sent, and kept alive, instead)."""
        loop_t = asyncio.get_running_loop().time()
        if setpoint.problem is not None:
            self.refused_count += 1
            self._link.setpoints_refused += 1
            if not self._refusing:
                _log.warning("%s: setpoint refused (%s): holding", self._link.name, setpoint.problem)
                self._refusing = True
            setpoint = self._latest.hold() if self._latest is not None else self._DEFAULT_HOLD
            if setpoint.problem is not None:
                setpoint = self._DEFAULT_HOLD
            self.hold_count += 1
        elif self._refusing:
            _log.info("%s: setpoints finite again after %d refused", self._link.name, self.refused_count)
            self._refusing = False
        self._latest, self._latest_t = setpoint, loop_t
        self._transmit(setpoint, loop_t)
        self._last_was_fill = False
        if self.holding:
            _log.info("%s: setpoint stream live", self._link.name)
            self.holding = False

    def _transmit(self, setpoint: LocalNedSetpoint, now: float) -> None:
        self._link.send_setpoint(setpoint)
        self._last_tx_t = now
        self.sent_count += 1

    async def __aenter__(self) -> Self:
        if self._task is not None:
            raise RuntimeError("SetpointStream is not re-entrant")
        self._task = asyncio.get_running_loop().create_task(self._run(), name=f"{self._link.name}.setpoints")
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._stopping = True
        task = self._task
        if task is None:
            return
        task.cancel()
        # asyncio.wait does not raise the task's CancelledError but does propagate our own.
        await asyncio.wait({task}, timeout=2.0)
        if exc_type is None and task.done() and not task.cancelled() and task.exception() is not None:
            raise RuntimeError(f"{self._link.name}: setpoint stream failed") from task.exception()

    async def _run(self) -> None:
        # Fill-ins are timed from the last transmission, whatever sent it: while ``update`` keeps
        # the rate the stream task only wakes and goes back to sleep, so the wire rate is the
        # control rate, never twice it. The first fill-in after an update waits 1.5 periods (the
        # control loop's jitter must not let a fill-in slip in just before a punctual update);
        # later ones keep the period.
        loop = asyncio.get_running_loop()
        try:
            while not self._stopping:
                now = loop.time()
                slack = 1.0 if self._last_was_fill else _FIRST_FILL_PERIODS
                due = self._last_tx_t + slack * self._period_s
                if now < due:
                    await asyncio.sleep(due - now)
                    continue
                if self._latest is not None and now - self._latest_t <= self._max_age_s:
                    self._transmit(self._latest, now)
                else:
                    if not self.holding:
                        _log.warning(
                            "%s: no setpoint for %.2f s: holding (zero velocity)",
                            self._link.name,
                            now - self._latest_t,
                        )
                        self.holding = True
                    hold = self._latest.hold() if self._latest is not None else self._DEFAULT_HOLD
                    self._transmit(hold, now)
                    self.hold_count += 1
                self._last_was_fill = True
                if now - due > self._period_s:
                    self._last_tx_t = now  # fell behind (loop stalled): do not burst to catch up
        except LinkClosed as exc:
            self.error = exc
            _log.warning("%s: setpoint stream stopped: %s", self._link.name, exc)

