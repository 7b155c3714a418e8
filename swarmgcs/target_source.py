"""Where the ground station takes the target from: ``[target] source`` (docs/targets.md).

- ``"mission"``: the ground station runs the mission's ``[target]`` trajectory itself
  (:func:`swarmgcs.scenario.targets.target_state`), its clock starting when the capture phase
  starts (``clock = "capture"``) or when the ground station starts (``clock = "start"``); it is
  published on Zenoh as ``<prefix>/<mission>/target/truth`` (sender ``swarmgcs``) so agents and
  dashboards see the same target. It is the target's truth: the judge uses it.
- ``"zenoh"``: an outside tracker (or the bundled simulator) publishes ``target/truth``.
- ``"mavlink"``: a MAVLink system (:mod:`swarmgcs.target_mavlink`).
- ``"sensing"``: each vehicle's own relative sensing (``estimation.source = "sensing"``).
- ``"auto"``: ``"sensing"`` with ``estimation.source = "sensing"``; ``"zenoh"`` when a simulator
  (``[sitl]``) or a tracker (``[zenoh]`` endpoints) is configured; else ``"mission"``.

Every source answers :meth:`TargetSource.now` (position, velocity, acceleration in mission ENU,
None when it has no fresh target: the capture loop then holds every vehicle, event
``target_lost``) and :meth:`TargetSource.missing` (one line: source, key or URL, what is missing).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from swarmgcs import schema
from swarmgcs.config import ConfigError, Mission
from swarmgcs.scenario.targets import target_state

if TYPE_CHECKING:
    from swarmgcs.bus import TruthCache, ZenohBus

__all__ = [
    "MissionTarget",
    "TargetSource",
    "ZenohTarget",
    "geofence_reason",
    "resolve_source",
]

log = logging.getLogger("swarmgcs.target")

Triple = tuple[np.ndarray, np.ndarray, np.ndarray]
PUBLISH_RATE_HZ = 20.0  # the mission target on Zenoh: the bundled simulator's truth rate
SENDER = "swarmgcs"


def resolve_source(mission: Mission) -> str:
    """The effective target source of ``mission`` (``auto`` resolved); ConfigError names the key
    when ``[target] source`` contradicts ``estimation.source``."""
    src = mission.target.source
    sensing = mission.estimation.source == "sensing"
    if src == "auto":
        if sensing:
            return "sensing"
        z = mission.zenoh
        return "zenoh" if mission.sitl is not None or z.connect or z.listen else "mission"
    if (src == "sensing") != sensing:
        raise ConfigError(
            f"mission {mission.name!r}: target.source = {src!r} but estimation.source = "
            f"{mission.estimation.source!r}: relative sensing needs both set to \"sensing\""
        )
    return src


def geofence_reason(mission: Mission, pos_enu_m: np.ndarray) -> str | None:
    """Why a target at ``pos_enu_m`` cannot be captured inside the mission's flight volume, or None."""
    c = mission.control
    p = np.asarray(pos_enu_m, dtype=float)
    if not np.all(np.isfinite(p)):
        return "not finite"
    horiz = float(math.hypot(p[0], p[1]))
    if horiz > c.geofence_radius_m:
        return f"{horiz:.0f} m from the origin, beyond control.geofence_radius_m = {c.geofence_radius_m:g} m"
    if p.shape[0] > 2 and float(p[2]) > c.geofence_ceiling_m:
        return f"at {float(p[2]):.0f} m, above control.geofence_ceiling_m = {c.geofence_ceiling_m:g} m"
    return None


class TargetSource(Protocol):
    kind: str

    def now(self) -> Triple | None:
        """The usable target (mission ENU), None when there is none fresh."""

    def truth(self) -> schema.TargetTruth | None:
        """The target's true state when this source defines it (the mission's own trajectory)."""

    def describe(self) -> str:
        """One line for the console at start: the source, its key / URL."""

    def missing(self) -> str:
        """One line: why there is no target (source, key or URL, endpoint, what is missing)."""

    async def run(self) -> None:
        """The source's own task (publishing, receiving); returns only when cancelled."""


def _endpoints(mission: Mission, extra: list[str]) -> str:
    z = mission.zenoh
    eps = [*z.connect, *extra]
    parts = []
    if eps:
        parts.append("connect " + ", ".join(eps))
    if z.listen:
        parts.append("listen " + ", ".join(z.listen))
    return "; ".join(parts) if parts else "no Zenoh endpoint configured"


class ZenohTarget:
    """``target/truth`` heard on Zenoh (a tracker, or the bundled simulator)."""

    kind = "zenoh"

    def __init__(self, mission: Mission, truth: TruthCache, speed: float, endpoints: list[str]) -> None:
        self.mission = mission
        self.cache = truth
        self.speed = speed
        self.key = truth.target.key
        self._eps = _endpoints(mission, endpoints)

    def now(self) -> Triple | None:
        box = self.cache.target
        m = box.value
        if m is None or box.age_s() * self.speed > self.mission.sensing.coast_s:
            return None
        return np.asarray(m.pos_enu_m), np.asarray(m.vel_enu_m_s), np.asarray(m.acc_enu_m_s2)

    def truth(self) -> schema.TargetTruth | None:
        return None

    def describe(self) -> str:
        return f"target: source \"zenoh\", {self.key} ({self._eps})"

    def missing(self) -> str:
        box = self.cache.target
        rej = box.rejects.total()
        if box.value is None:
            what = "nothing received" + (f" ({rej} samples rejected)" if rej else "")
        else:
            coast = self.mission.sensing.coast_s
            what = f"last sample {box.age_s() * self.speed:.1f} s old (sensing.coast_s = {coast:g} s)"
        return f"no target: source \"zenoh\", key {self.key} ({self._eps}): {what}"

    async def run(self) -> None:
        await asyncio.Event().wait()


class MissionTarget:
    """The mission's ``[target]`` trajectory, run by the ground station and published on Zenoh.

    ``sim_now()`` is the mission clock; ``capture_t0()`` the sim time the capture phase started
    (None before). With ``clock = "capture"`` the target stays at its t = 0 state until then."""

    kind = "mission"

    def __init__(self, mission: Mission, sim_now: Callable[[], float], capture_t0: Callable[[], float | None],
                 bus: ZenohBus | None = None, prefix: str = "") -> None:
        self.spec = mission.target
        self.mission = mission
        self.sim_now = sim_now
        self.capture_t0 = capture_t0
        self.t_start = sim_now()
        self.key = schema.key_target_truth(prefix) if prefix else ""
        self._bus = bus
        self.published = 0

    def target_time_s(self) -> float:
        """Trajectory time: since the capture phase started (0 before), or since the start."""
        now = self.sim_now()
        if self.spec.clock == "start":
            return max(now - self.t_start, 0.0)
        t0 = self.capture_t0()
        return 0.0 if t0 is None else max(now - t0, 0.0)

    def now(self) -> Triple | None:
        p, v, a = target_state(self.spec, self.target_time_s())
        return np.asarray(p, dtype=float), np.asarray(v, dtype=float), np.asarray(a, dtype=float)

    def truth(self) -> schema.TargetTruth:
        p, v, a = self.now()  # type: ignore[misc]
        return schema.TargetTruth(t_s=self.sim_now(), sender=SENDER, pos_enu_m=_t3(p), vel_enu_m_s=_t3(v),
                                  acc_enu_m_s2=_t3(a))

    def describe(self) -> str:
        clock = "from the start of the capture phase" if self.spec.clock == "capture" else "from the start"
        where = f", published on {self.key}" if self.key else ""
        return f"target: source \"mission\" ({self.spec.kind}, clock {clock}){where}"

    def missing(self) -> str:  # the trajectory is always there; only the geofence can refuse it
        return "no target: source \"mission\""

    async def run(self) -> None:
        if self._bus is None or not self.key:
            await asyncio.Event().wait()
            return
        import zenoh

        # REMOTE: this process's own truth subscriber (which accepts only the simulator's sender) never
        # sees it; the control loop reads the trajectory directly
        pub = self._bus.session.declare_publisher(self.key, allowed_destination=zenoh.Locality.REMOTE)
        try:
            period = 1.0 / PUBLISH_RATE_HZ
            while True:
                try:
                    pub.put(schema.encode(self.truth()))
                    self.published += 1
                except Exception:  # a publisher that fails must not end the flight
                    log.warning("mission target: publish failed", exc_info=True)
                await asyncio.sleep(period)
        finally:
            with contextlib.suppress(Exception):
                pub.undeclare()


def _t3(v: Any) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=float).reshape(3)
    return float(a[0]), float(a[1]), float(a[2])
