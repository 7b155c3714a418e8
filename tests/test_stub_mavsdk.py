"""The REAL MAVSDK client (``mavsdk`` 4.x native) flying a 3-vehicle sitl_stub (issue 4, acceptance 1).

Each vehicle has its own ``Mavsdk`` instance on udpin://127.0.0.1:14540+K+i, all three fly at once
(in a process of their own, tests/isolated.py, so a MAVSDK abort cannot take the test run with it):
health all OK and armable, arm, takeoff() (NaN altitude -> MIS_TAKEOFF_ALT = 2.5 m), offboard
velocity NED, hold(), return_to_launch(), land(), auto-disarm. Judged on the stub's ground truth
(Zenoh ``uav/<id>/truth``) and on what MAVSDK reports (flight mode, landed state, armed).

Tolerances: takeoff altitude 2.5 ± 0.3 m; offboard 1.5 m/s north for 4 sim s: final north speed
1.5 ± 0.3 m/s, north displacement from the onset of motion 4-7 m, east drift < 0.5 m, altitude change < 1 m (PX4 itself
drifts ~1 m with velocity-only setpoints, docs/px4.md); hold: speed < 0.3 m/s; RTL + land:
back within 1.5 m of the spawn point, on the ground, disarmed.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import gc
import json
import math
import socket
import threading
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

import pytest

mavsdk = pytest.importorskip("mavsdk")
zenoh = pytest.importorskip("zenoh")

from isolated import run_isolated  # noqa: E402
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from mavsdk.plugins.offboard import VelocityNedYaw  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, LandedState  # noqa: E402
from stub_util import free_port_offset, run_stub  # noqa: E402

from swarmgcs import schema  # noqa: E402

pytestmark = [pytest.mark.network, pytest.mark.e2e]

SPEED = 4.0
N = 3
PREFIX = "swarm/mavsdk_test"


def _free_tcp_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = int(s.getsockname()[1])
    s.close()
    return port


class Truth:
    """Latest ground truth per vehicle, from Zenoh (callbacks run on zenoh's threads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.latest: dict[int, schema.VehicleTruth] = {}
        self.bad = 0

    def on_sample(self, sample: Any) -> None:
        try:
            msg = schema.decode(sample.payload.to_bytes(), schema.VehicleTruth)
        except schema.SchemaError:
            self.bad += 1
            return
        with self._lock:
            self.latest[msg.id] = msg

    def get(self, i: int) -> schema.VehicleTruth:
        with self._lock:
            return self.latest[i]


class _DaemonExecutor(concurrent.futures.ThreadPoolExecutor):
    """run_in_executor on daemon threads: a MAVSDK call that never returns cannot hang the test run's exit."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> concurrent.futures.Future[Any]:
        fut: concurrent.futures.Future[Any] = concurrent.futures.Future()

        def run() -> None:
            if not fut.set_running_or_notify_cancel():
                return
            try:
                fut.set_result(fn(*args, **kwargs))
            except BaseException as err:
                fut.set_exception(err)

        threading.Thread(target=run, daemon=True).start()
        return fut

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        pass


def _run_bounded(coro: Any, timeout_s: float) -> Any:
    loop = asyncio.new_event_loop()
    loop.set_default_executor(_DaemonExecutor())
    try:
        return loop.run_until_complete(asyncio.wait_for(coro, timeout_s))
    finally:
        with contextlib.suppress(Exception):
            loop.run_until_complete(asyncio.wait_for(loop.shutdown_asyncgens(), 5))
        loop.close()


async def _until(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.02)


def _wall(sim_s: float) -> float:
    """A generous wall-clock bound for sim_s of sim time (the machine may run the stub below SPEED)."""
    return sim_s / SPEED * 3.0 + 5.0


async def _sleep_sim(truth: Truth, i: int, dt_s: float) -> None:
    """Wait dt_s of sim time (the truth stamps), whatever the achieved real-time factor."""
    t_end = truth.get(i).t_s + dt_s
    await _until(lambda: truth.get(i).t_s >= t_end, dt_s / SPEED * 3 + 2, f"{dt_s} sim s")


async def _record(gen: AsyncIterator[Any], out: list[Any]) -> None:
    async with contextlib.aclosing(gen):  # type: ignore[type-var]
        async for v in gen:
            if not out or out[-1] != v:
                out.append(v)


async def _fly(i: int, port: int, truth: Truth) -> dict[str, Any]:
    """One vehicle's flight on its own Mavsdk instance.

    MAVSDK aborts the process if a System or plugin outlives its Mavsdk instance, and a traceback
    keeps them alive: a failure is turned into a message inside the ``async with`` and raised after.
    """
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    error: str | None = None
    result: dict[str, Any] = {}
    async with Mavsdk(cfg) as m:
        await m.add_any_connection(f"udpin://127.0.0.1:{port}")
        try:
            result = await _fly_with(m, i, truth)
        except Exception as err:  # not BaseException: cancellation propagates
            error = f"{type(err).__name__}: {err}"
        gc.collect()
    if error is not None:
        raise AssertionError(f"vehicle {i}: {error}")
    return result


async def _fly_with(m: Mavsdk, i: int, truth: Truth) -> dict[str, Any]:
    system = await m.first_autopilot(timeout_s=30)
    assert system is not None, f"vehicle {i}: no autopilot"
    tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
    modes: list[FlightMode] = []
    landed: list[LandedState] = []
    armed: list[bool] = []
    recorders = [
        asyncio.create_task(_record(tel.subscribe_flight_mode(), modes), name=f"v{i}.modes"),
        asyncio.create_task(_record(tel.subscribe_landed_state(), landed), name=f"v{i}.landed"),
        asyncio.create_task(_record(tel.subscribe_armed(), armed), name=f"v{i}.armed"),
    ]
    try:
        await _mission(i, tel, act, off, truth, modes, landed, armed)
    finally:
        for r in recorders:
            r.cancel()
        await asyncio.gather(*recorders, return_exceptions=True)
    return {"modes": list(modes), "landed": list(landed), "armed": list(armed)}


async def _mission(i: int, tel: TelemetryAsync, act: ActionAsync, off: OffboardAsync, truth: Truth,
                   modes: list[FlightMode], landed: list[LandedState], armed: list[bool]) -> None:
    async with asyncio.timeout(30):
        health_gen = tel.subscribe_health()
        async with contextlib.aclosing(health_gen):
            async for h in health_gen:
                if (h.is_gyrometer_calibration_ok and h.is_accelerometer_calibration_ok
                        and h.is_magnetometer_calibration_ok and h.is_local_position_ok
                        and h.is_global_position_ok and h.is_home_position_ok and h.is_armable):
                    break
    async with asyncio.timeout(10):
        all_ok_gen = tel.subscribe_health_all_ok()
        async with contextlib.aclosing(all_ok_gen):
            async for ok in all_ok_gen:
                if ok:
                    break
    spawn = truth.get(i).pos_enu_m
    assert modes and modes[-1] == FlightMode.HOLD
    await act.arm()
    await _until(lambda: bool(armed) and armed[-1], 5, f"v{i} armed")
    await act.takeoff()
    await _until(lambda: FlightMode.TAKEOFF in modes, 5, f"v{i} TAKEOFF mode")
    await _until(lambda: modes[-1] == FlightMode.HOLD and truth.get(i).pos_enu_m[2] > 2.0, _wall(20.0),
                 f"v{i} takeoff done")
    await _sleep_sim(truth, i, 1.0)
    z_to = truth.get(i).pos_enu_m[2]
    assert z_to == pytest.approx(2.5, abs=0.3), f"v{i} takeoff altitude {z_to}"
    # offboard velocity NED
    await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
    await off.start()
    await _until(lambda: modes[-1] == FlightMode.OFFBOARD, 5, f"v{i} OFFBOARD")
    await off.set_velocity_ned(VelocityNedYaw(1.5, 0.0, 0.0, 0.0))
    # judged from the onset of motion (MAVSDK's native plugin takes a few hundred ms to switch setpoints)
    await _until(lambda: truth.get(i).vel_enu_m_s[1] > 0.1, 3, f"v{i} starts moving north")
    p0 = truth.get(i).pos_enu_m
    await _sleep_sim(truth, i, 4.0)
    t1 = truth.get(i)
    north, east, up = (t1.pos_enu_m[1] - p0[1], t1.pos_enu_m[0] - p0[0], t1.pos_enu_m[2] - p0[2])
    assert t1.vel_enu_m_s[1] == pytest.approx(1.5, abs=0.3), f"v{i} north speed {t1.vel_enu_m_s}"
    assert 4.0 < north < 7.0 and abs(east) < 0.5 and abs(up) < 1.0, f"v{i} moved n={north} e={east} u={up}"
    # hold
    await act.hold()
    await _until(lambda: modes[-1] == FlightMode.HOLD, 5, f"v{i} HOLD")
    await _until(lambda: math.hypot(*truth.get(i).vel_enu_m_s[:2]) < 0.3, _wall(15.0), f"v{i} stopped")
    # return to launch, then land
    await act.return_to_launch()
    await _until(lambda: modes[-1] == FlightMode.RETURN_TO_LAUNCH, 5, f"v{i} RTL")
    await _until(lambda: math.dist(truth.get(i).pos_enu_m[:2], spawn[:2]) < 1.0
                 and math.hypot(*truth.get(i).vel_enu_m_s[:2]) < 0.5, _wall(40.0), f"v{i} back over home")
    await act.land()
    await _until(lambda: modes[-1] == FlightMode.LAND, 5, f"v{i} LAND")
    await _until(lambda: landed[-1] == LandedState.ON_GROUND and not armed[-1], _wall(40.0),
                 f"v{i} landed and auto-disarmed")
    # the truth samples (20 Hz sim) may trail the heartbeat MAVSDK just read
    await _until(lambda: truth.get(i).on_ground and not truth.get(i).armed, 3, f"v{i} truth: landed, disarmed")
    t2 = truth.get(i)
    assert math.dist(t2.pos_enu_m[:2], spawn[:2]) < 1.5
    await _until(lambda: modes[-1] == FlightMode.HOLD, 5, f"v{i} HOLD after disarm")


def _client(ports: list[int], ep: str) -> tuple[list[dict[str, Any]], int]:
    """The MAVSDK side of the test, run in its own process (tests/isolated.py): one Mavsdk per vehicle."""
    truth = Truth()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    session = zenoh.open(conf)
    sub = session.declare_subscriber(f"{PREFIX}/uav/*/truth", truth.on_sample)
    try:
        deadline = time.monotonic() + 10
        while len(truth.latest) < len(ports) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(truth.latest) == len(ports), "no ground truth on Zenoh"

        async def all_fly() -> list[dict[str, Any]]:
            return list(await asyncio.gather(*(_fly(i, port, truth) for i, port in enumerate(ports))))

        results = _run_bounded(all_fly(), 120)
    finally:
        sub.undeclare()
        session.close()
    return results, truth.bad


def test_mavsdk_three_vehicles_full_flight() -> None:
    k = free_port_offset(N)
    zport = _free_tcp_port()
    ep = f"tcp/127.0.0.1:{zport}"
    args = ["--vehicles", str(N), "--airframe", "f450", "--speed", str(SPEED), "--zenoh-listen", ep,
            "--zenoh-prefix", PREFIX]
    with run_stub(args, n_vehicles=N, port_offset=k) as sp:
        results, bad = run_isolated(_client, [sp.onboard_port(i) for i in range(N)], ep, timeout_s=180)
        assert sp.alive()
        assert bad == 0
    for i, r in enumerate(results):
        modes = [mm for mm in r["modes"] if mm != FlightMode.UNKNOWN]
        expected = [FlightMode.HOLD, FlightMode.TAKEOFF, FlightMode.HOLD, FlightMode.OFFBOARD, FlightMode.HOLD,
                    FlightMode.RETURN_TO_LAUNCH, FlightMode.LAND, FlightMode.HOLD]
        assert modes == expected, f"v{i} modes {modes}"
        ls = [x for x in r["landed"] if x != LandedState.UNKNOWN]
        assert ls[0] == LandedState.ON_GROUND and ls[-1] == LandedState.ON_GROUND
        for state in (LandedState.TAKING_OFF, LandedState.IN_AIR, LandedState.LANDING):
            assert state in ls, f"v{i} landed states {ls}"
        assert ls.index(LandedState.TAKING_OFF) < ls.index(LandedState.IN_AIR) < len(ls) - 1 - ls[::-1].index(
            LandedState.LANDING)
        assert r["armed"][-1] is False and True in r["armed"]
