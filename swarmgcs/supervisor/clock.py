"""The mission clock: mission time in sim seconds, and the speed factor between sim and wall time.

It follows the simulator's own clock (Zenoh ``clock``) once one is published (:meth:`MissionClock.follow`),
else wall time × the declared speed. Every part of the supervisor reads time from it
(``Supervisor.sim_now``); the wall-clock deadlines of the vehicle missions are scaled by the same
speed (``swarmgcs.mission.MissionContext``)."""

from __future__ import annotations

import math
import time
from typing import Any

from swarmgcs.sensing import SimClock

STALE_S = 10.0
"""Wall seconds without a ``clock`` sample after which the simulator's clock is no longer followed."""


class MissionClock:
    """Sim time of one run: from the simulator's clock when it is fresh, else from the wall clock."""

    def __init__(self, speed: float) -> None:
        self.speed = speed
        self.t0 = time.monotonic()  # wall time of the start of the run
        self._sim: SimClock | None = None
        self._sim_floor_s = -math.inf  # the latest time returned from the simulator's clock

    def follow(self, box: Any) -> None:
        """Follow the simulator's clock sample (a ``swarmgcs.bus`` box), or none (None)."""
        self._sim = SimClock(box) if box is not None else None
        self._sim_floor_s = -math.inf

    def now(self) -> float:
        """Mission time in sim seconds: the simulator's own clock (Zenoh ``clock``) when it publishes
        one, extrapolated from the newest sample by at most 0.5 s (:class:`SimClock`); else wall
        time × the declared speed. (A simulator that cannot keep up with its speed factor, or stalls,
        must not make the ground station's clock run ahead.)

        On the simulator's clock it never runs backwards: the extrapolation runs at the declared
        speed, so when the simulator is slower than that, the next sample is older than what was
        already returned (by at most ``SimClock.max_ahead_s``); "now" then stands still until the
        simulator catches up. Without that, a setpoint stamped on the extrapolation could come after
        an event (a phase change) stamped later on the next sample, in the flight log and summary.
        A sample older than that by more than ``max_ahead_s`` is a new timebase (not a late sample)
        and is followed.

        A simulator that stalls (its newest sample ages) holds "now" where it stopped, for up to
        ``STALE_S`` of wall time: wall time × speed is another timebase (it counts the simulator's
        start-up and every slip), and switching to it for a stall of a few seconds would stamp the
        events of the stall (vehicles lost) seconds ahead of the simulator and then step back.
        Beyond ``STALE_S`` the simulator's clock is taken as gone and wall time × speed runs on, so
        that nothing waits on a clock that no longer comes."""
        clock = self._sim
        if clock is not None:
            now = clock.now()
            if now is not None and clock.box.age_s() < STALE_S:
                if now < self._sim_floor_s <= now + clock.max_ahead_s:
                    return self._sim_floor_s
                self._sim_floor_s = now
                return now
        return (time.monotonic() - self.t0) * self.speed
