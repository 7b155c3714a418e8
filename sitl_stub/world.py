"""The simulated world: clock, fleet stepping, frames, target, contacts, ground truth.

- **Clock**: sim time ``t_s`` advances in fixed steps of ``1 / rate_hz`` (default 250 Hz, PX4 SIH's
  loop). Real time by default; ``speed = K`` runs K times faster than the wall clock. When the CPU
  cannot keep up, sim time slips (it never bursts to catch up by more than ``max_batch`` steps) and
  the achieved real-time factor is measured (:attr:`World.rtf`).
- **Frames** (docs/architecture.md §2): the fleet flies in *world NED* whose origin is the mission origin (ground at
  z = 0). Each vehicle's PX4 local NED frame has its origin at that vehicle's spawn point; both are
  tangent planes of the WGS-84 ellipsoid, so world <-> local is an exact rigid transform
  (rotation ``R_i`` + translation) and geodetic positions come from pymap3d, consistent for all
  vehicles.
- **Contacts** (``ContactMonitor``): vehicle-vehicle (centres closer than two body radii) and
  vehicle-target (closer than body radius + target radius) are detected at ``contact_rate_hz`` and
  logged once per contact.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import pymap3d

from sitl_stub.geodetic import NedToGeodetic

if TYPE_CHECKING:
    from swarmgcs.scenario.fleet import Fleet

__all__ = ["Contact", "ContactMonitor", "Frames", "GeoOrigin", "World", "enu_to_ned"]

log = logging.getLogger("sitl_stub.world")


@dataclass(frozen=True, slots=True)
class GeoOrigin:
    """Geodetic origin of the mission frame (default: PX4 SITL / Gazebo home)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """(..., 3) ENU -> NED (x_n = y_e, y_n = x_e, z_n = -z_e); the same map is its own inverse up to z."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def _ecef_from_ned(lat_deg: float, lon_deg: float) -> np.ndarray:
    """Rotation taking NED components at (lat, lon) to ECEF components (columns = N, E, D axes)."""
    phi, lam = math.radians(lat_deg), math.radians(lon_deg)
    sp, cp, sl, cl = math.sin(phi), math.cos(phi), math.sin(lam), math.cos(lam)
    return np.array([
        [-sp * cl, -sl, -cp * cl],
        [-sp * sl, cl, -cp * sl],
        [cp, 0.0, -sp],
    ])


class Frames:
    """World NED (mission origin) <-> per-vehicle local NED (spawn origin) <-> geodetic."""

    def __init__(self, origin: GeoOrigin, spawn_world_ned_m: np.ndarray) -> None:
        self.origin = origin
        spawn = np.asarray(spawn_world_ned_m, dtype=float).reshape(-1, 3)
        self.n = spawn.shape[0]
        self.spawn_world_ned_m = spawn
        lat, lon, alt = pymap3d.ned2geodetic(spawn[:, 0], spawn[:, 1], spawn[:, 2],
                                             origin.lat_deg, origin.lon_deg, origin.alt_m)
        self.spawn_geodetic = np.stack([np.atleast_1d(lat), np.atleast_1d(lon), np.atleast_1d(alt)], axis=1)
        r0 = _ecef_from_ned(origin.lat_deg, origin.lon_deg)
        # world_from_local[i] = R0^T R_i
        self.world_from_local = np.stack([
            r0.T @ _ecef_from_ned(float(self.spawn_geodetic[i, 0]), float(self.spawn_geodetic[i, 1]))
            for i in range(self.n)
        ]) if self.n else np.zeros((0, 3, 3))
        self._r: list[list[float]] = self.world_from_local.reshape(self.n, 9).tolist()
        self._t: list[list[float]] = spawn.tolist()
        self._to_geodetic = NedToGeodetic(origin.lat_deg, origin.lon_deg, origin.alt_m)

    # -- arrays over all vehicles
    def world_to_local(self, pos_world: np.ndarray) -> np.ndarray:
        return np.einsum("nji,nj->ni", self.world_from_local, pos_world - self.spawn_world_ned_m)

    def vec_world_to_local(self, v_world: np.ndarray) -> np.ndarray:
        return np.einsum("nji,nj->ni", self.world_from_local, v_world)

    def world_to_geodetic(self, pos_world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(lat_deg, lon_deg, alt_m) of world-NED points (N, 3): ``pymap3d.ned2geodetic`` (WGS-84),
        bit for bit, with the origin's part computed once (``sitl_stub.geodetic``)."""
        pos_world = np.asarray(pos_world, dtype=np.float64).reshape(-1, 3)
        return self._to_geodetic(pos_world[:, 0], pos_world[:, 1], pos_world[:, 2])

    # -- one vehicle (pure Python: a 3x3 product is cheaper than a numpy call at this size)
    def local_to_world_point(self, i: int, p: tuple[float, float, float]) -> tuple[float, float, float]:
        """A local NED point (NaN components allowed) to world NED.

        With every component finite the exact rigid transform is used; with NaN components (axes not
        controlled) only the translation is applied per axis (the frames differ by < 1e-5 rad per
        100 m of spawn distance, i.e. sub-millimetre here).
        """
        t = self._t[i]
        if math.isfinite(p[0]) and math.isfinite(p[1]) and math.isfinite(p[2]):
            r = self._r[i]
            return (r[0] * p[0] + r[1] * p[1] + r[2] * p[2] + t[0], r[3] * p[0] + r[4] * p[1] + r[5] * p[2] + t[1],
                    r[6] * p[0] + r[7] * p[1] + r[8] * p[2] + t[2])
        return p[0] + t[0], p[1] + t[1], p[2] + t[2]

    def local_to_world_vec(self, i: int, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2]):
            r = self._r[i]
            return (r[0] * v[0] + r[1] * v[1] + r[2] * v[2], r[3] * v[0] + r[4] * v[1] + r[5] * v[2],
                    r[6] * v[0] + r[7] * v[1] + r[8] * v[2])
        return v

    def world_to_local_point(self, i: int, p: tuple[float, float, float]) -> tuple[float, float, float]:
        t = self._t[i]
        d = (p[0] - t[0], p[1] - t[1], p[2] - t[2])
        return self.world_to_local_vec(i, d)

    def world_to_local_vec(self, i: int, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2]):
            r = self._r[i]  # transpose
            return (r[0] * v[0] + r[3] * v[1] + r[6] * v[2], r[1] * v[0] + r[4] * v[1] + r[7] * v[2],
                    r[2] * v[0] + r[5] * v[1] + r[8] * v[2])
        return v

    def geodetic_to_world(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        o = self.origin
        n, e, d = pymap3d.geodetic2ned(lat_deg, lon_deg, alt_m, o.lat_deg, o.lon_deg, o.alt_m)
        return np.array([float(n), float(e), float(d)])


@dataclass(frozen=True, slots=True)
class Contact:
    """A detected contact (logged once when it starts)."""

    t_s: float
    kind: str  # "vehicle-vehicle" | "vehicle-target"
    a: int
    b: int  # other vehicle index, or -1 for the target
    distance_m: float


class ContactMonitor:
    """Vehicle-vehicle (centres closer than two body radii) and vehicle-target (closer than body radius
    + target radius) contacts over all vehicles; each contact logged once, when it starts."""

    def __init__(self, body_radius_m: float, target_radius_m: float, contacts: list[Contact]) -> None:
        self.body_radius_m = body_radius_m
        self.target_radius_m = target_radius_m
        self.contacts = contacts
        self._in_contact: set[tuple[int, int]] = set()

    def check(self, t_s: float, pos: np.ndarray, target_ned: np.ndarray | None) -> None:
        """``pos`` (N, 3) world NED of every vehicle; ``target_ned`` (3,) or None (no target)."""
        n = pos.shape[0]
        now: set[tuple[int, int]] = set()
        if n > 1:
            d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
            ii, jj = np.nonzero(np.triu(d < 2 * self.body_radius_m, k=1))
            for a, b in zip(ii.tolist(), jj.tolist(), strict=True):
                now.add((a, b))
                if (a, b) not in self._in_contact:
                    self._contact(Contact(t_s, "vehicle-vehicle", a, b, float(d[a, b])))
        if target_ned is not None:
            dt = np.linalg.norm(pos - target_ned[None, :], axis=1)
            for a in np.nonzero(dt < self.body_radius_m + self.target_radius_m)[0].tolist():
                now.add((a, -1))
                if (a, -1) not in self._in_contact:
                    self._contact(Contact(t_s, "vehicle-target", a, -1, float(dt[a])))
        self._in_contact = now

    def _contact(self, c: Contact) -> None:
        self.contacts.append(c)
        other = "target" if c.b < 0 else f"vehicle {c.b}"
        log.warning("t=%.2f s contact: vehicle %d with %s (%.2f m)", c.t_s, c.a, other, c.distance_m)


TickHook = Callable[[float, float, int], None]  # (t_s, dt_s, tick index)


@dataclass
class _Stats:
    ticks: int = 0
    slips: int = 0
    wall_start: float = 0.0
    sim_start: float = 0.0
    step_time_s: float = 0.0
    contacts: list[Contact] = field(default_factory=list)


class World:
    """Clock + fleet stepping + hooks (commanders, telemetry streams, truth publishing).

    ``fleet`` is ``swarmgcs.scenario.fleet.Fleet`` (world NED). ``hooks`` run after every physics step, in
    order, with (t_s, dt_s, tick). ``target_ned`` (optional) gives the target's world-NED position at
    a sim time, for contact detection.
    """

    def __init__(
        self,
        fleet: Fleet,
        *,
        rate_hz: float = 250.0,
        speed: float = 1.0,
        body_radius_m: float = 0.3,
        target_radius_m: float = 0.3,
        target_ned: Callable[[float], np.ndarray] | None = None,
        contact_rate_hz: float = 25.0,
        max_batch: int = 50,
        max_batch_wall_s: float = 0.01,
    ) -> None:
        if rate_hz <= 0 or speed <= 0:
            raise ValueError("rate_hz and speed must be > 0")
        self.fleet = fleet
        self.dt_s = 1.0 / rate_hz
        self.speed = speed
        self.t_s = 0.0
        self.tick = 0
        self.hooks: list[TickHook] = []
        self.body_radius_m = body_radius_m
        self.target_radius_m = target_radius_m
        self.target_ned = target_ned
        self._contact_every = max(1, round(rate_hz / contact_rate_hz))
        self._max_batch = max_batch
        self._max_batch_wall_s = max_batch_wall_s
        self.stats = _Stats()
        self.contacts = ContactMonitor(body_radius_m, target_radius_m, self.stats.contacts)
        self.contacts_enabled = True  # a shard of a --workers run leaves contacts to the main process
        self.events: list[object] = []

    @property
    def rtf(self) -> float:
        """Achieved real-time factor: sim seconds per wall second since start (target: ``speed``)."""
        wall = time.monotonic() - self.stats.wall_start
        return (self.t_s - self.stats.sim_start) / wall if wall > 0 else 0.0

    def step_once(self) -> None:
        """Advance one physics step and run the hooks (usable without the clock, e.g. in tests)."""
        t0 = time.perf_counter()
        events = self.fleet.step(self.dt_s)
        self.t_s += self.dt_s
        self.tick += 1
        for ev in events or ():
            log.info("fleet event: %s", ev)
        if self.contacts_enabled and self.tick % self._contact_every == 0:
            self._check_contacts()
        for hook in self.hooks:
            hook(self.t_s, self.dt_s, self.tick)
        self.stats.step_time_s += time.perf_counter() - t0
        self.stats.ticks += 1

    def _check_contacts(self) -> None:
        tgt = self.target_ned(self.t_s) if self.target_ned is not None else None
        self.contacts.check(self.t_s, np.asarray(self.fleet.pos_ned_m), tgt)

    async def run(self) -> None:
        """Step the world forever, paced to ``speed`` x wall time. Cancel to stop."""
        loop = asyncio.get_running_loop()
        period = self.dt_s / self.speed
        self.stats.wall_start = time.monotonic()
        self.stats.sim_start = self.t_s
        t_ref = loop.time()
        k = 0
        while True:
            now = loop.time()
            due = t_ref + k * period
            if due > now:
                await asyncio.sleep(due - now)
                continue
            # catch up, but yield to the I/O callbacks at least every max_batch_wall_s
            t_batch_end = time.perf_counter() + self._max_batch_wall_s
            batch = 0
            while t_ref + k * period <= loop.time() and batch < self._max_batch:
                self.step_once()
                k += 1
                batch += 1
                if time.perf_counter() > t_batch_end:
                    break
            if t_ref + k * period < loop.time() - 0.25:
                # more than 0.25 s behind the wall clock: slip instead of bursting
                self.stats.slips += 1
                t_ref = loop.time() - k * period
            await asyncio.sleep(0)
