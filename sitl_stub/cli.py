"""``sitl-stub``: a PX4-SITL-compatible MAVLink autopilot flying N simulated quadrotors.

    sitl-stub --vehicles 3 --airframe f450 [--mission MISSION] [--speed K] [--signing-key HEX]
              [--port-offset K] [--zenoh-listen tcp/127.0.0.1:7447] [--link-fault SPEC] ...

Prints one ready line naming the ports, then runs until Ctrl-C / SIGTERM (exit 0). Bad arguments
or a bad mission: one clear message on stderr, exit 2. A port already in use: exit 1. With
``--workers K`` (K > 1; default ``$SITL_STUB_WORKERS`` or 1) the vehicles run in K processes under
one clock (sitl_stub/shards.py); a worker that dies or stops answering: a message naming it, exit 3.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import os
import re
import signal
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from sitl_stub.link import LinkFaultSpec
from sitl_stub.params import param_table
from sitl_stub.world import GeoOrigin

__all__ = ["build_config", "main", "parse_link_fault", "parse_workers"]


class _ArgError(Exception):
    pass


def parse_link_fault(spec: str, n: int) -> dict[int, LinkFaultSpec]:
    """``VEH:key=val,...`` with VEH an index, ``a-b`` or ``*``; keys loss (%), delay_ms, outage=T0-T1[+T2-T3]."""
    m = re.fullmatch(r"\s*(\*|\d+(?:-\d+)?)\s*:\s*(.+)", spec)
    if not m:
        raise _ArgError(f"--link-fault {spec!r}: expected VEH:key=value,... (VEH = index, a-b or *)")
    sel, body = m.groups()
    if sel == "*":
        vehicles = list(range(n))
    elif "-" in sel:
        a, b = (int(x) for x in sel.split("-"))
        vehicles = list(range(a, b + 1))
    else:
        vehicles = [int(sel)]
    if not vehicles or any(not 0 <= v < n for v in vehicles):
        raise _ArgError(f"--link-fault {spec!r}: vehicle index out of range 0..{n - 1}")
    loss, delay_s, outages = 0.0, 0.0, []
    for item in body.split(","):
        key, _, val = item.partition("=")
        key, val = key.strip(), val.strip()
        try:
            if key == "loss":
                loss = float(val)
                if not 0.0 <= loss <= 100.0:
                    raise ValueError
            elif key == "delay_ms":
                delay_s = float(val) / 1000.0
                if not (math.isfinite(delay_s) and delay_s >= 0):
                    raise ValueError
            elif key == "outage":
                for w in val.split("+"):
                    t0, t1 = (float(x) for x in w.split("-"))
                    if not (0 <= t0 < t1):
                        raise ValueError
                    outages.append((t0, t1))
            else:
                raise _ArgError(f"--link-fault {spec!r}: unknown key {key!r} (loss, delay_ms, outage)")
        except ValueError:
            raise _ArgError(f"--link-fault {spec!r}: bad value for {key}: {val!r}") from None
    f = LinkFaultSpec(loss, delay_s, tuple(outages))
    return dict.fromkeys(vehicles, f)


def parse_ready_delays(specs: Sequence[str], n: int) -> tuple[float, dict[int, float]]:
    """``--ready-delay`` values: ``S`` for every vehicle, ``VEH:S`` for vehicle index VEH; S a
    number of sim seconds >= 0 or ``never`` (that vehicle never gets GPS nor passes pre-arm)."""
    default = 11.0
    by: dict[int, float] = {}
    for spec in specs:
        veh, sep, val = spec.rpartition(":")
        val = val.strip()
        try:
            s = math.inf if val == "never" else float(val)
        except ValueError:
            raise _ArgError(f"--ready-delay {spec!r}: expected [VEH:]SECONDS or [VEH:]never") from None
        if math.isnan(s) or s < 0 or (math.isinf(s) and val != "never"):
            raise _ArgError(f"--ready-delay {spec!r}: seconds must be >= 0 (or never)")
        if not sep:
            default = s
            continue
        if not veh.strip().isdigit() or not 0 <= int(veh) < n:
            raise _ArgError(f"--ready-delay {spec!r}: vehicle index out of range 0..{n - 1}")
        by[int(veh)] = s
    return default, by


def parse_workers(value: str | None, n: int) -> int:
    """``--workers`` (or ``$SITL_STUB_WORKERS`` when it is not given): 1..64 or ``auto`` (one per CPU),
    at most one per vehicle."""
    where = "--workers"
    if value is None:
        value = os.environ.get("SITL_STUB_WORKERS")
        where = "SITL_STUB_WORKERS"
        if value is None or not value.strip():
            return 1
    value = value.strip()
    if value == "auto":
        k = os.cpu_count() or 1
    else:
        try:
            k = int(value)
        except ValueError:
            raise _ArgError(f"{where} {value!r}: expected a number of processes 1..64 or 'auto'") from None
        if not 1 <= k <= 64:
            raise _ArgError(f"{where} {value!r}: expected a number of processes 1..64 or 'auto'")
    return max(1, min(k, n))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sitl-stub",
        description="PX4-SITL-compatible MAVLink autopilot flying N simulated quadrotors "
                    "(vehicle i: sysid i+1, onboard UDP 14580+i -> 14540+i, GCS UDP 18570+i -> 14550).")
    p.add_argument("--vehicles", type=int, default=None, help="number of vehicles (default 1, or the mission's)")
    p.add_argument("--airframe", default=None, help="airframe name or TOML path (default f450)")
    p.add_argument("--mission", default=None, help="mission TOML: origin, spawn points, target, [sitl], [zenoh]")
    p.add_argument("--speed", type=float, default=None, help="sim seconds per wall second (default 1)")
    p.add_argument("--signing-key", default=None, metavar="HEX", help="MAVLink 2 signing key, 64 hex digits")
    p.add_argument("--port-offset", type=int, default=None, metavar="K", help="shift every UDP port by K")
    p.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh listen endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh connect endpoint (repeatable)")
    p.add_argument("--zenoh-auth-from-mission", action="store_true",
                   help="use the mission's [zenoh] TLS and user/password (the ground station passes this)")
    p.add_argument("--zenoh-prefix", default=None, help="key prefix (default <mission zenoh.prefix>/<mission name>)")
    p.add_argument("--ready-delay", action="append", default=[], metavar="[VEH:]S",
                   help="sim seconds from boot to GPS fix / pre-arm OK (PX4 SITL: ~11; default 11); "
                        "VEH:S for vehicle index VEH only, S = never: that vehicle never gets GPS (repeatable)")
    p.add_argument("--target-vehicle", type=int, default=None, metavar="SYSID",
                   help="also fly the mission's [target] as MAVLink system SYSID, sending to "
                        "127.0.0.1:14560 + port offset (needs --mission)")
    p.add_argument("--rate-hz", type=float, default=250.0, help="world/physics rate in sim Hz (default 250)")
    p.add_argument("--no-gcs-link", action="store_true", help="no GCS link (18570+i -> 14550)")
    p.add_argument("--coalesce-datagrams", action="store_true",
                   help="a vehicle's stream frames of one tick share a datagram per link, for scale runs "
                        "(default: one MAVLink frame per UDP datagram, as PX4 sends)")
    p.add_argument("--link-fault", action="append", default=[], metavar="SPEC",
                   help="VEH:loss=PCT,delay_ms=MS,outage=T0-T1[+T2-T3] (VEH index, a-b or *; sim seconds)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="initial PX4 parameter value for every vehicle (like PX4_PARAM_<name>)")
    p.add_argument("--seed", type=int, default=0, help="random seed (link loss)")
    p.add_argument("--sensing", choices=["auto", "on", "off"], default="auto",
                   help="publish UVDAR-like relative sensing on Zenoh (auto: when the mission's "
                        "estimation.source or sensing.neighbors is \"sensing\")")
    p.add_argument("--workers", default=None, metavar="K",
                   help="run the vehicles in K processes under one lock-stepped clock (1..64, at most one per "
                        "vehicle; 'auto': one per CPU); default $SITL_STUB_WORKERS or 1")
    p.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def _mission_keys(mission: Any) -> tuple[bytes | None, ...] | None:
    """Each vehicle's signing key from the mission ([[vehicles]] / [security] mavlink_key_file), or None."""
    from swarmgcs.config import vehicle_key_files
    from swarmgcs.mavlink.keys import KeyFileError, read_key_file

    files = vehicle_key_files(mission)
    if all(f is None for f in files):
        return None
    out: list[bytes | None] = []
    for i, f in enumerate(files):
        own = bool(mission.vehicles) and mission.vehicles[i].mavlink_key_file is not None
        where = f"vehicles[{i}].mavlink_key_file" if own else "security.mavlink_key_file"
        try:
            out.append(None if f is None else read_key_file(f)[0])
        except KeyFileError as err:
            raise _ArgError(f"mission {where}: {err}") from None
    return tuple(out)


def build_config(argv: Sequence[str] | None = None) -> tuple[object, str]:
    """Parse arguments into a StubConfig (returned as object to keep imports lazy) and the log level."""
    from sitl_stub.app import StubConfig

    args = _parser().parse_args(argv)
    mission = None
    if args.mission is not None:
        from swarmgcs.config import ConfigError, load_mission

        try:
            mission = load_mission(args.mission)
        except ConfigError as err:
            raise _ArgError(str(err)) from None
    if args.zenoh_auth_from_mission and mission is None:
        raise _ArgError("--zenoh-auth-from-mission needs --mission")
    sitl = mission.sitl if mission is not None else None
    n = args.vehicles
    spawn = None
    origin = GeoOrigin()
    target = None
    faults: dict[int, LinkFaultSpec] = {}
    zl: list[str] = []
    zc: list[str] = []
    zmode = "peer"
    prefix = "swarm/stub"
    name = "stub"
    if mission is not None:
        from swarmgcs.config import spawn_positions_enu_m

        name = mission.name
        if n is not None and n != mission.fleet.count:
            raise _ArgError(f"--vehicles {n} but mission {mission.name!r} has fleet.count = {mission.fleet.count}")
        n = mission.fleet.count
        spawn = spawn_positions_enu_m(mission)
        o = mission.origin
        origin = GeoOrigin(o.lat_deg, o.lon_deg, o.alt_m)
        target = mission.target
        zl, zc, zmode = list(mission.zenoh.listen), list(mission.zenoh.connect), mission.zenoh.mode
        prefix = f"{mission.zenoh.prefix.rstrip('/')}/{mission.name}"
        if sitl is not None:
            for lf in sitl.faults:
                if lf.vehicle >= n:
                    raise _ArgError(f"mission sitl.faults: vehicle {lf.vehicle} out of range 0..{n - 1}")
                faults[lf.vehicle] = LinkFaultSpec(lf.loss_pct, lf.delay_ms / 1000.0,
                                                   tuple((float(a), float(b)) for a, b in lf.outages_s))
    if n is None:
        n = 1
    sensing = None
    if mission is not None and (
        args.sensing == "on"
        or (args.sensing == "auto"
            and (mission.estimation.source == "sensing" or mission.sensing.neighbors == "sensing"))
    ):
        from sitl_stub.sensing import SensorParams, random_outages

        sc = mission.sensing
        rng = np.random.default_rng(mission.fleet.seed + 202)
        lo, hi = sc.random_outage_window_s
        outages = random_outages(n, sc.random_outage_s, (float(lo), float(hi)), rng)
        try:
            sensing = SensorParams.from_config(sc, vehicle_outages_s=outages)
        except ValueError as err:
            raise _ArgError(f"mission sensing: {err}") from None
    elif args.sensing == "on":
        raise _ArgError("--sensing on needs --mission (the sensor's parameters and the target)")
    if not 1 <= n <= 1000:
        raise _ArgError(f"--vehicles must be 1..1000, got {n}")
    airframe = args.airframe or (sitl.airframe if sitl is not None else "f450")
    speed = args.speed if args.speed is not None else (sitl.speed if sitl is not None else 1.0)
    if not (math.isfinite(speed) and 0 < speed <= 100):
        raise _ArgError(f"--speed must be in (0, 100], got {speed}")
    offset = args.port_offset if args.port_offset is not None else (sitl.port_offset if sitl is not None else 0)
    if not 0 <= offset <= 30000 or 18570 + offset + n > 65535:
        raise _ArgError(f"--port-offset {offset} puts ports outside 1..65535")
    key_hex = args.signing_key if args.signing_key is not None else (sitl.signing_key_hex if sitl else None)
    key: bytes | tuple[bytes | None, ...] | None = None
    if key_hex is not None:
        if not re.fullmatch(r"[0-9a-fA-F]{64}", key_hex):
            raise _ArgError("--signing-key must be 64 hex digits (32 bytes)")
        key = bytes.fromhex(key_hex)
    elif mission is not None and mission.fleet.count == n:  # the GCS's own keys, vehicle by vehicle
        key = _mission_keys(mission)
    for spec in args.link_fault:
        faults.update(parse_link_fault(spec, n))
    if args.zenoh_listen is not None:
        zl = args.zenoh_listen
    if args.zenoh_connect is not None:
        zc = args.zenoh_connect
    for ep in zl + zc:
        if not re.fullmatch(r"(tcp|udp|tls|quic|ws)/[^\s]+:\d{1,5}", ep):
            raise _ArgError(f"bad Zenoh endpoint {ep!r} (expected e.g. tcp/127.0.0.1:7447)")
    if args.zenoh_prefix is not None:
        prefix = args.zenoh_prefix
    ready_delay, by_vehicle = parse_ready_delays(args.ready_delay, n)
    if sitl is not None and sitl.ready_delay_s is not None and all(":" in s for s in args.ready_delay):
        ready_delay = sitl.ready_delay_s  # the mission's [sitl] ready_delay_s, unless --ready-delay S says otherwise
    if args.target_vehicle is not None:
        if mission is None:
            raise _ArgError("--target-vehicle needs --mission (the target's path)")
        if not 1 <= args.target_vehicle <= 255 or args.target_vehicle <= n:
            raise _ArgError(f"--target-vehicle {args.target_vehicle}: a sysid in {n + 1}..255 "
                            f"(1..{n} are the vehicles)")
    workers = parse_workers(args.workers, n)
    if not (math.isfinite(args.rate_hz) and 50 <= args.rate_hz <= 2000):
        raise _ArgError("--rate-hz must be in [50, 2000]")
    overrides: dict[str, float] = {}
    for item in args.param:
        pname, _, val = item.partition("=")
        if pname not in param_table()[1] or pname == "MAV_SYS_ID":
            raise _ArgError(f"--param {item!r}: unknown or not settable parameter {pname!r}")
        try:
            v = float(val)
        except ValueError:
            raise _ArgError(f"--param {item!r}: value is not a number") from None
        if not math.isfinite(v):
            raise _ArgError(f"--param {item!r}: value must be finite")
        overrides[pname] = v
    from swarmgcs.scenario.airframe import AirframeError, load_airframe

    try:
        load_airframe(airframe)
    except AirframeError as err:
        raise _ArgError(str(err)) from None
    cfg = StubConfig(
        vehicles=n, airframe=airframe, name=name, speed=speed, port_offset=offset, signing_key=key,
        spawn_enu_m=None if spawn is None else np.asarray(spawn, dtype=float), origin=origin, target=target,
        faults=faults, zenoh_listen=tuple(zl), zenoh_connect=tuple(zc), zenoh_mode=zmode, zenoh_prefix=prefix,
        ready_delay_s=ready_delay, ready_delay_by_vehicle_s=by_vehicle,
        target_vehicle_sysid=args.target_vehicle, rate_hz=args.rate_hz, gcs_link=not args.no_gcs_link,
        coalesce_datagrams=args.coalesce_datagrams,
        param_overrides=overrides, seed=args.seed, sensing=sensing,
        sensing_seed=(mission.fleet.seed + 303) if mission is not None else 0,
        zenoh_security=mission.zenoh if mission is not None and args.zenoh_auth_from_mission else None,
        workers=workers,
    )
    return cfg, args.log_level


async def _amain(cfg: object, log_level: str = "WARNING") -> int:
    from sitl_stub.app import Stub, StubConfig
    from sitl_stub.shards import ShardedStub, WorkerError

    assert isinstance(cfg, StubConfig)
    stub: Stub | ShardedStub
    if cfg.workers > 1:
        stub = ShardedStub(cfg, cfg.workers, log_level=log_level)
    else:
        stub = Stub(cfg)
    loop = asyncio.get_running_loop()
    task = asyncio.current_task()
    assert task is not None
    stopping: list[int] = []

    def stop(signum: int) -> None:
        stopping.append(signum)
        task.cancel()

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop, sig)

    def ready(line: str) -> None:
        print(line, flush=True)

    try:
        await stub.run(ready)
    except asyncio.CancelledError:
        if stopping:
            return 0
        raise
    except OSError as err:
        print(f"sitl-stub: {err}", file=sys.stderr)
        return 1
    except WorkerError as err:
        print(f"sitl-stub: error: {err}", file=sys.stderr, flush=True)
        return 3
    return 0


def main(argv: Sequence[str] | None = None) -> None:
    try:
        cfg, level = build_config(argv)
    except _ArgError as err:
        print(f"sitl-stub: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    logging.basicConfig(level=getattr(logging, level), format="sitl-stub %(levelname)s %(name)s: %(message)s")
    try:
        code = asyncio.run(_amain(cfg, level))
    except KeyboardInterrupt:
        code = 0
    raise SystemExit(code)


if __name__ == "__main__":
    main()
