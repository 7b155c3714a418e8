"""The mission clock: mission time in sim seconds, and the speed factor between sim and wall time.

It follows the simulator's own clock (Zenoh ``clock``) once one is published (:meth:`MissionClock.follow`),
else wall time × the declared speed. Every part of the supervisor reads time from it
(``Supervisor.sim_now``); the wall-clock deadlines of the vehicle missions are scaled by the same
speed (``swarmgcs.mission.MissionContext``)."""

from __future__ import annotations

import time
from typing import Any

from swarmgcs.sensing import SimClock

# A clock sample older than this (wall s) is stale: the simulator's clock no longer reaches us (a
# router outage, a cut link, a stalled simulator) and the mission clock runs on by itself.
STALE_AFTER_S = 1.0


class MissionClock:
    """Sim time of one run: from the simulator's clock when it is fresh, else from the wall clock."""

    def __init__(self, speed: float) -> None:
        self.speed = speed
        self.t0 = time.monotonic()  # wall time of the start of the run
        self._sim: SimClock | None = None
        self._floor = -float("inf")  # the latest time given out since the simulator's clock was first heard

    def follow(self, box: Any) -> None:
        """Follow the simulator's clock sample (a ``swarmgcs.bus`` box), or none (None)."""
        self._sim = SimClock(box) if box is not None else None
        self._floor = -float("inf")

    def now(self) -> float:
        """Mission time in sim seconds.

        - The simulator's own clock (Zenoh ``clock``) while its newest sample is fresh (younger
          than :data:`STALE_AFTER_S`), extrapolated from it by at most 0.5 s (:class:`SimClock`:
          a simulator that cannot keep up with its speed factor, or stalls, must not make the
          ground station's clock run ahead).
        - Once heard, but stale (the clock's samples no longer arrive: a router outage): the
          last sample's time plus the wall time since it arrived × the declared speed (a step
          forward at :data:`STALE_AFTER_S`, the time the extrapolation stood still), as the
          simulator runs on while only the link to it is gone. Never the wall time since the
          start of the run: that is another time base (the simulator started earlier), and
          events stamped in it during an outage would lie seconds before it.
        - Never before a time it has already given out since the clock was first heard, so
          event stamps, the flight log and the states this process publishes (which peers reject
          when out of order) do not go back when the clock returns from an outage behind the
          extrapolation (a simulator slower than its speed factor): the mission clock then stands
          still until the simulator's catches up.
        - Before the simulator's first clock sample: wall time since the start × the speed.
        """
        clock = self._sim
        if clock is not None:
            msg = clock.box.value
            if msg is not None:
                age = clock.box.age_s()
                if age < STALE_AFTER_S:
                    t = float(msg.t_s) + min(age * msg.speed, clock.max_ahead_s)
                else:
                    t = float(msg.t_s) + age * self.speed
                t = max(t, self._floor)
                self._floor = t
                return t
        return (time.monotonic() - self.t0) * self.speed
