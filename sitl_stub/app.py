"""The sitl_stub process: N vehicles (fleet + commanders + MAVLink endpoints), world clock, Zenoh truth.

``Stub(config).run(on_ready)`` opens every UDP endpoint (and the Zenoh session if endpoints are
configured), calls ``on_ready(line)`` once with the ready line naming the ports, then runs the world
clock under a TaskGroup until cancelled; on the way out every socket and the Zenoh session close.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from sitl_stub.commander import Commander
from sitl_stub.endpoint import EndpointHub
from sitl_stub.link import LinkFaultSpec, LinkKind, PortPlan
from sitl_stub.params import ParamStore
from sitl_stub.world import Frames, GeoOrigin, World, enu_to_ned
from swarmgcs import schema
from swarmgcs.heap import frozen_startup_heap
from swarmgcs.scenario.airframe import load_airframe
from swarmgcs.scenario.fleet import Fleet

if TYPE_CHECKING:
    from sitl_stub.sensing import SensingPublisher, SensorParams
    from sitl_stub.zenoh_bridge import TruthPublisher
    from swarmgcs.config import Target

__all__ = ["Stub", "StubConfig", "default_spawn_enu_m", "open_zenoh", "publish_sensing", "publish_truth",
           "ready_line"]

_LIMIT_PARAMS = frozenset({"MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN", "MPC_ACC_HOR_MAX",
                           "MPC_TILTMAX_AIR"})

log = logging.getLogger("sitl_stub")


def default_spawn_enu_m(n: int, spacing_m: float = 3.0) -> np.ndarray:
    """A line along east through the origin: vehicle i at (spacing·i, 0, 0) ENU."""
    out = np.zeros((n, 3))
    out[:, 0] = spacing_m * np.arange(n)
    return out


@dataclass(frozen=True)
class StubConfig:
    """Everything ``sitl-stub`` needs (times in sim seconds)."""

    vehicles: int
    airframe: str = "f450"
    name: str = "stub"
    speed: float = 1.0
    port_offset: int = 0
    # MAVLink 2 signing: one key for every vehicle, or one per vehicle (None: that vehicle unsigned)
    signing_key: bytes | tuple[bytes | None, ...] | None = None
    spawn_enu_m: np.ndarray | None = None
    origin: GeoOrigin = field(default_factory=GeoOrigin)
    target: Target | None = None
    faults: dict[int, LinkFaultSpec] = field(default_factory=dict)
    zenoh_listen: tuple[str, ...] = ()
    zenoh_connect: tuple[str, ...] = ()
    zenoh_mode: str = "peer"
    zenoh_prefix: str = "swarm/stub"
    ready_delay_s: float = 11.0
    rate_hz: float = 250.0
    commander_rate_hz: float = 50.0
    truth_rate_hz: float = 20.0
    clock_rate_hz: float = 10.0
    gcs_link: bool = True
    coalesce_datagrams: bool = False
    """A vehicle's stream frames of one tick in one datagram per link, for scale runs; off: one frame
    per datagram, as PX4 sends."""
    param_overrides: dict[str, float] = field(default_factory=dict)
    seed: int = 0
    sensing: SensorParams | None = None
    """UVDAR-like relative sensing published on Zenoh (``uav/<id>/sense/*``); None: off."""
    sensing_seed: int = 0
    zenoh_security: Any = None  # a mission's [zenoh] (TLS, user/password) for the Zenoh session
    ready_delay_by_vehicle_s: dict[int, float] = field(default_factory=dict)  # index -> s (inf: never ready)
    target_vehicle_sysid: int | None = None  # fly the target as a MAVLink system (sitl_stub/target_vehicle.py)
    workers: int = 1
    """Processes the vehicles run in (``sitl-stub --workers``); > 1 runs ``sitl_stub.shards.ShardedStub``."""
    index_base: int = 0
    """Index of the first vehicle in the whole fleet when this config is one worker's shard of a
    ``--workers`` run (sitl_stub/shards.py): sysids, ports, stream phases and fault seeds follow it."""

    @property
    def zenoh_enabled(self) -> bool:
        return bool(self.zenoh_listen or self.zenoh_connect)


class Stub:
    """One sitl_stub instance."""

    def __init__(self, cfg: StubConfig) -> None:
        if cfg.vehicles < 1:
            raise ValueError("at least one vehicle")
        self.cfg = cfg
        self.airframe = load_airframe(cfg.airframe)
        n = cfg.vehicles
        spawn_enu = cfg.spawn_enu_m if cfg.spawn_enu_m is not None else default_spawn_enu_m(n)
        spawn_enu = np.asarray(spawn_enu, dtype=float).reshape(n, 3)
        spawn_ned = enu_to_ned(spawn_enu)  # z >= 0 (at or below ground): the fleet puts it on the ground
        self.spawn_ned_m = spawn_ned
        self.fleet = Fleet(self.airframe, spawn_ned, physics_rate_hz=cfg.rate_hz)
        self.frames = Frames(cfg.origin, np.asarray(self.fleet.pos_ned_m).copy())
        self.params: list[ParamStore] = []
        self.commanders: list[Commander] = []
        for i in range(n):
            # SIH's home follows PX4_HOME_* (px4-rc.sihsim): the stub's origin
            home = {"SIH_LOC_LAT0": cfg.origin.lat_deg, "SIH_LOC_LON0": cfg.origin.lon_deg,
                    "SIH_LOC_H0": cfg.origin.alt_m}
            ps = ParamStore({**home, **cfg.param_overrides, "MAV_SYS_ID": cfg.index_base + i + 1})
            self.params.append(ps)
            ps.on_change(functools.partial(self._on_param_change, i))
        self.endpoints: EndpointHub | None = None
        self.world = World(self.fleet, rate_hz=cfg.rate_hz, speed=cfg.speed,
                           body_radius_m=self._body_radius_m(),
                           target_radius_m=cfg.target.body_radius_m if cfg.target is not None else 0.3,
                           target_ned=self._target_ned if cfg.target is not None else None)
        self._commander_every = max(1, round(cfg.rate_hz / cfg.commander_rate_hz))
        self._truth_every = max(1, round(cfg.rate_hz / cfg.truth_rate_hz))
        self._clock_every = max(1, round(cfg.rate_hz / cfg.clock_rate_hz))
        self.truth: TruthPublisher | None = None
        self.sensing: SensingPublisher | None = None
        for i, ps in enumerate(self.params):
            self._apply_limits(i, ps)

    def _body_radius_m(self) -> float:
        # arm + a propeller of about 0.55 arm lengths (F450: 0.225 m arm, 10-inch props)
        return float(self.airframe.arm_length_m * 1.55)

    def _target_ned(self, t_s: float) -> np.ndarray:
        from swarmgcs.scenario.targets import target_state

        assert self.cfg.target is not None
        pos_enu, _, _ = target_state(self.cfg.target, t_s)
        return enu_to_ned(np.asarray(pos_enu))

    # MPC_* limits of the physics are per vehicle: a PARAM_SET changes only that vehicle's.
    def _on_param_change(self, i: int, name: str, value: float) -> None:
        if name in _LIMIT_PARAMS:
            self._apply_limits(i, self.params[i])

    def _apply_limits(self, i: int, ps: ParamStore) -> None:
        self.fleet.set_vehicle_limits(
            i,
            xy_vel_max_m_s=ps["MPC_XY_VEL_MAX"],
            z_vel_max_up_m_s=ps["MPC_Z_VEL_MAX_UP"],
            z_vel_max_dn_m_s=ps["MPC_Z_VEL_MAX_DN"],
            acc_hor_max_m_s2=ps["MPC_ACC_HOR_MAX"],
            tilt_max_rad=math.radians(ps["MPC_TILTMAX_AIR"]),
        )

    def ready_line(self) -> str:
        return ready_line(self.cfg)

    # ------------------------------------------------------------------------------------------ hooks
    def _tick_commanders(self, t_s: float, dt_s: float, tick: int) -> None:
        if tick % self._commander_every:
            return
        dt = dt_s * self._commander_every
        on_ground = np.asarray(self.fleet.on_ground).tolist()
        thrust = np.asarray(self.fleet.thrust_N).tolist()
        for i, c in enumerate(self.commanders):
            c.tick(t_s, dt, on_ground=on_ground[i], thrust_N=thrust[i])

    def _tick_truth(self, t_s: float, dt_s: float, tick: int) -> None:
        pub = self.truth
        if pub is None:
            return
        if tick % self._clock_every == 0:
            pub.clock(t_s, self.cfg.speed)
        if tick % self._truth_every:
            return
        f = self.fleet
        publish_truth(pub, self.cfg.target, t_s, np.asarray(f.pos_ned_m), np.asarray(f.vel_ned_m_s),
                      np.asarray(f.euler_rad), np.asarray(f.on_ground).tolist(),
                      [c.armed for c in self.commanders], [c.nav_state.name for c in self.commanders])

    def _tick_sensing(self, t_s: float, dt_s: float, tick: int) -> None:
        pub = self.sensing
        if pub is None or self.cfg.target is None or not pub.due(t_s):
            return
        publish_sensing(pub, self.cfg.target, t_s, np.asarray(self.fleet.pos_ned_m))

    # ------------------------------------------------------------------------------------------ run
    def build_vehicles(self, loop: asyncio.AbstractEventLoop) -> EndpointHub:
        """The commanders and MAVLink endpoints (sockets not yet open), hooked to the world clock."""
        cfg = self.cfg
        hub_holder: list[EndpointHub] = []

        def text(i: int) -> Callable[[int, str], None]:
            def emit(severity: int, s: str) -> None:
                if hub_holder:
                    hub_holder[0].vehicles[i].statustext(severity, s)
            return emit

        self.commanders = [
            Commander(i, self.fleet, self.params[i], mass_kg=self.airframe.mass_kg,
                      ready_delay_s=cfg.ready_delay_by_vehicle_s.get(i, cfg.ready_delay_s),
                      home_alt_amsl_m=float(self.frames.spawn_geodetic[i, 2]), text=text(i),
                      geodetic_to_world=self.frames.geodetic_to_world)
            for i in range(cfg.vehicles)
        ]
        hub = EndpointHub(loop=loop, frames=self.frames, fleet=self.fleet, commanders=self.commanders,
                          params=self.params, ports=PortPlan(cfg.port_offset), speed=cfg.speed,
                          signing_key=cfg.signing_key, faults=cfg.faults, gcs_link=cfg.gcs_link, seed=cfg.seed,
                          coalesce=cfg.coalesce_datagrams,
                          index_base=cfg.index_base)
        hub_holder.append(hub)
        self.endpoints = hub
        self.world.hooks[:] = [self._tick_commanders, hub.on_tick, self._tick_truth, self._tick_sensing]
        return hub

    async def run(self, on_ready: Callable[[str], None] | None = None) -> None:
        cfg = self.cfg
        loop = asyncio.get_running_loop()
        hub = self.build_vehicles(loop)
        tv = None
        if cfg.target_vehicle_sysid is not None and cfg.target is not None:
            from sitl_stub.target_vehicle import TargetVehicle

            tv = TargetVehicle(cfg.target, cfg.target_vehicle_sysid, cfg.origin, port_offset=cfg.port_offset,
                               rate_hz=cfg.rate_hz)
            self.world.hooks.append(tv.on_tick)
        try:
            await hub.open()
            if tv is not None:
                tv.open()
            self.truth, self.sensing = open_zenoh(cfg)
            if on_ready is not None:
                on_ready(self.ready_line())
            # the start-up heap out of the collector's way: a full collection of it stalls the clock 30 ms
            with frozen_startup_heap():
                async with asyncio.TaskGroup() as tg:
                    tg.create_task(self.world.run(), name="world.clock")
        finally:
            hub.close()
            if tv is not None:
                tv.close()
            if self.sensing is not None:
                self.sensing.close()
                self.sensing = None
            if self.truth is not None:
                self.truth.close()
                self.truth = None
            log.info("stopped at t=%.2f s (rtf %.2f, %d slips)", self.world.t_s, self.world.rtf,
                     self.world.stats.slips)

    def link_stats(self) -> dict[str, int]:
        """Totals over all vehicles and links (for logs and benchmarks)."""
        out: dict[str, int] = {}
        if self.endpoints is None:
            return out
        for v in self.endpoints.vehicles:
            for kind, link in v.links.items():
                for k, val in vars(link.stats).items():
                    if isinstance(val, int):
                        key = f"{LinkKind(kind).name.lower()}.{k}"
                        out[key] = out.get(key, 0) + val
        return out


def _t3(v: object) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=float).reshape(3)
    return float(a[0]), float(a[1]), float(a[2])


def ready_line(cfg: StubConfig) -> str:
    """The line ``sitl-stub`` prints once every port is open (ports, sysids, speed, signing, Zenoh)."""
    plan = PortPlan(cfg.port_offset)
    n = cfg.vehicles
    last = n - 1

    def rng(a: int, b: int) -> str:
        return str(a) if a == b else f"{a}-{b}"

    parts = [
        f"sitl-stub ready: {n} vehicle{'s' if n > 1 else ''} ({cfg.airframe}) sysid {rng(1, n)}",
        f"onboard udp {rng(plan.onboard_local(0), plan.onboard_local(last))} -> "
        f"127.0.0.1:{rng(plan.onboard_remote(0), plan.onboard_remote(last))}",
    ]
    if cfg.gcs_link:
        parts.append(f"gcs udp {rng(plan.gcs_local(0), plan.gcs_local(last))} -> 127.0.0.1:{plan.gcs_remote(0)}")
    if cfg.target_vehicle_sysid is not None:
        from sitl_stub.target_vehicle import TARGET_PORT

        port = TARGET_PORT + cfg.port_offset
        parts.append(f"target vehicle sysid {cfg.target_vehicle_sysid} -> 127.0.0.1:{port}")
    parts.append(f"speed {cfg.speed:g}x")
    keys = cfg.signing_key if isinstance(cfg.signing_key, tuple) else (cfg.signing_key,)
    signed = sum(k is not None for k in keys)
    parts.append("signing off" if not signed else "signing on" if signed == len(keys)
                 else f"signing on for {signed} of {len(keys)} vehicles")
    if cfg.zenoh_enabled:
        eps = ",".join(cfg.zenoh_listen + cfg.zenoh_connect)
        parts.append(f"zenoh {eps} prefix {cfg.zenoh_prefix}")
    return "; ".join(parts)


def publish_truth(pub: TruthPublisher, target: Target | None, t_s: float, pos_ned_m: np.ndarray,
                  vel_ned_m_s: np.ndarray, euler_rad: np.ndarray, on_ground: list[bool], armed: list[bool],
                  modes: list[str]) -> None:
    """``target/truth`` (when there is a target) and every vehicle's ``uav/<id>/truth`` at ``t_s``."""
    if target is not None:
        from swarmgcs.scenario.targets import target_state

        p, v, a = target_state(target, t_s)
        pub.target(schema.TargetTruth(t_s=t_s, sender=pub.sender, pos_enu_m=_t3(p), vel_enu_m_s=_t3(v),
                                      acc_enu_m_s2=_t3(a)))
    pos = enu_to_ned(pos_ned_m).tolist()  # NED -> ENU is the same swap
    vel = enu_to_ned(vel_ned_m_s).tolist()
    eul = np.asarray(euler_rad).tolist()
    for i in range(len(pos)):
        pub.vehicle(i, schema.VehicleTruth(
            t_s=t_s, sender=pub.sender, id=i, sysid=i + 1, pos_enu_m=_t3(pos[i]), vel_enu_m_s=_t3(vel[i]),
            euler_rad=_t3(eul[i]), armed=bool(armed[i]), on_ground=bool(on_ground[i]), mode=modes[i]))


def publish_sensing(pub: SensingPublisher, target: Target, t_s: float, pos_ned_m: np.ndarray) -> None:
    """One sensing frame (if due) from every vehicle's world-NED position and the target's."""
    from swarmgcs.scenario.targets import target_state

    pos_enu = enu_to_ned(pos_ned_m)  # NED -> ENU is the same swap
    target_enu = target_state(target, t_s)[0]
    pub.publish(t_s, pos_enu, np.asarray(target_enu, dtype=float))


def open_zenoh(cfg: StubConfig) -> tuple[TruthPublisher | None, SensingPublisher | None]:
    """The truth publisher (and the sensing publisher on its session) if Zenoh endpoints are set."""
    if not cfg.zenoh_enabled:
        return None, None
    from sitl_stub.zenoh_bridge import TruthPublisher

    truth = TruthPublisher(cfg.zenoh_prefix, cfg.vehicles, listen=cfg.zenoh_listen, connect=cfg.zenoh_connect,
                           mode=cfg.zenoh_mode, security=cfg.zenoh_security)
    truth.__enter__()
    if cfg.sensing is None or cfg.target is None:
        return truth, None
    from sitl_stub.sensing import SensingPublisher

    try:
        sensing = SensingPublisher(cfg.zenoh_prefix, cfg.vehicles, cfg.sensing, session=truth.session,
                                   seed=cfg.sensing_seed)
        sensing.__enter__()
    except BaseException:
        truth.close()
        raise
    return truth, sensing
