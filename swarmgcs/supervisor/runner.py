"""Running a mission: the run folder, gcs.log and the flight log opened; the simulator child, the
Zenoh bus, the target source, the MAVLink links (with their signing keys) and the inputs wired;
the fleet's tasks started in one TaskGroup; then the verdict written (summary.json) and the exit
status returned, whatever failed on the way."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import sys
import time
from collections.abc import Callable
from typing import Any

from swarmgcs.bus import TruthCache, ZenohBus
from swarmgcs.config import ConfigError, Mission, vehicle_key_files, vehicle_urls
from swarmgcs.console import SafeFileHandler, say, verdict
from swarmgcs.flightlog import FlightLog, jsonable, write_summary_json
from swarmgcs.heap import frozen_startup_heap
from swarmgcs.inputs import PeerStates, SensedFleet
from swarmgcs.mavlink import MavlinkConnection
from swarmgcs.mavlink.keys import KeyFileError, SigningTimestamp, read_key_file
from swarmgcs.mavlink.plausibility import PlausibilityLimits
from swarmgcs.mavlink.rates import stream_plan
from swarmgcs.mission import VehicleMission
from swarmgcs.preflight import readiness_loop
from swarmgcs.rundir import open_run_dir
from swarmgcs.sitlproc import SitlError, SitlProcess
from swarmgcs.supervisor.core import _describe
from swarmgcs.supervisor.fleet import Supervisor
from swarmgcs.supervisor.options import RunOptions
from swarmgcs.supervisor.shutdown import _signals
from swarmgcs.supervisor.verdict import _minimal_summary
from swarmgcs.target_source import MissionTarget, TargetSource, ZenohTarget
from swarmgcs.telemetry import Telemetry

log = logging.getLogger("swarmgcs.supervisor")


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
            # what is asked of and read from each vehicle ([mavlink] streams, swarmgcs/mavlink/rates.py)
            used = mission.mavlink.streams == "used"
            plan = stream_plan(mission.control.rate_hz) if used else None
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
                        signing_key=key, signing_link_id=i % 256, signing_timestamp=ts0,
                        stream_plan=plan, skip_unused=used))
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
            # up: no full collection of the start-up heap in flight (a 35-70 ms loop stall; swarmgcs/heap.py)
            stack.enter_context(frozen_startup_heap())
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
