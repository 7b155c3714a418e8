"""The stub's PX4 parameter set (issue 19): the generated table, PX4's wire protocol, per-vehicle values.

- the table (sitl_stub/data/px4_params_v1_16.json, generated from PX4 v1.16's definitions): its size
  is within 5 % of the 904 parameters PX4 v1.16 SITL reports for the SIH quadrotor, and 20 named
  parameters have PX4's types and defaults (values read in PX4's parameter definition files and the
  SITL start-up scripts: see each line);
- MAVSDK's param plugin ``get_all_params`` returns the whole set with those values;
- a PARAM_SET of MPC_XY_VEL_MAX on one of two vehicles limits that vehicle's measured speed only.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import math
import struct

import pytest
from isolated import run_isolated
from pymavlink.dialects.v20 import common as mavlink2
from stub_util import (
    MODE_OFFBOARD,
    VEL_ONLY_MASK,
    MavClient,
    SetpointStreamer,
    free_port_offset,
    run_stub,
)

from sitl_stub.params import SIMULATED, ParamStore, ParamType, param_table

PX4_SITL_COUNT = 904  # PARAM_REQUEST_LIST count of a real PX4 v1.16 SITL (SIH quadrotor)

# (name, type, default) as PX4 v1.16 SITL has them for the SIH quadrotor
NAMED: tuple[tuple[str, ParamType, float], ...] = (
    ("BAT1_N_CELLS", ParamType.INT32, 4),  # rcS: param set-default BAT1_N_CELLS 4
    ("CA_ROTOR_COUNT", ParamType.INT32, 4),  # airframe 10040_sihsim_quadx
    ("COM_DISARM_LAND", ParamType.REAL32, 2.0),  # commander_params.c
    ("COM_DISARM_PRFLT", ParamType.REAL32, 10.0),
    ("COM_OBL_RC_ACT", ParamType.INT32, 0),
    ("COM_OF_LOSS_T", ParamType.REAL32, 1.0),
    ("COM_RC_IN_MODE", ParamType.INT32, 1),  # rcS: param set-default COM_RC_IN_MODE 1
    ("COM_LOW_BAT_ACT", ParamType.INT32, 3),  # rcS
    ("MAV_TYPE", ParamType.INT32, 2),  # rc.mc_defaults
    ("MAV_FWDEXTSP", ParamType.INT32, 1),  # mavlink module.yaml
    ("MIS_TAKEOFF_ALT", ParamType.REAL32, 2.5),  # navigator/mission_params.c
    ("MPC_XY_VEL_MAX", ParamType.REAL32, 12.0),  # mc_pos_control
    ("MPC_XY_CRUISE", ParamType.REAL32, 5.0),
    ("MPC_Z_VEL_MAX_UP", ParamType.REAL32, 3.0),
    ("MPC_TKO_SPEED", ParamType.REAL32, 1.5),
    ("MPC_LAND_SPEED", ParamType.REAL32, 0.7),
    ("NAV_ACC_RAD", ParamType.REAL32, 2.0),  # rc.mc_defaults
    ("RTL_RETURN_ALT", ParamType.REAL32, 30.0),  # rc.mc_defaults
    ("RTL_DESCEND_ALT", ParamType.REAL32, 10.0),  # rc.mc_defaults
    ("SIH_VEHICLE_TYPE", ParamType.INT32, 0),  # airframe: param set SIH_VEHICLE_TYPE 0
)


def _f2i(f: float) -> int:
    return int(struct.unpack("<i", struct.pack("<f", f))[0])


def test_table_size_and_named_parameters() -> None:
    specs, index = param_table()
    assert abs(len(specs) - PX4_SITL_COUNT) <= 0.05 * PX4_SITL_COUNT, len(specs)
    assert [s.name for s in specs] == sorted(index)
    for name, ptype, default in NAMED:
        spec = specs[index[name]]
        assert spec.type is ptype, name
        assert spec.default == pytest.approx(default), name
    assert set(SIMULATED) <= set(index)
    assert all(len(s.name) <= 16 for s in specs)  # PARAM_VALUE.param_id is 16 chars


def test_store_is_per_vehicle_and_bytewise() -> None:
    a, b = ParamStore({"MAV_SYS_ID": 1}), ParamStore({"MAV_SYS_ID": 2})
    assert a.handle_set("MPC_XY_VEL_MAX", 3.0, 9) is None
    assert a["MPC_XY_VEL_MAX"] == 3.0 and b["MPC_XY_VEL_MAX"] == 12.0
    wire, t = b.wire_value("MAV_SYS_ID")
    assert t == 6 and _f2i(wire) == 2
    assert a.handle_set("MPC_XY_VEL_MAX", 3.0, 6) is not None  # type mismatch refused
    assert a.handle_set("NO_SUCH_PARAM", 1.0, 9) is not None


# -- MAVSDK get_all_params ---------------------------------------------------------------------

mavsdk = pytest.importorskip("mavsdk")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402


async def _all_params(port: int) -> tuple[dict[str, int], dict[str, float]]:
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    error: str | None = None
    ints: dict[str, int] = {}
    floats: dict[str, float] = {}
    async with Mavsdk(cfg) as m:
        await m.add_any_connection(f"udpin://127.0.0.1:{port}")
        try:
            system = await m.first_autopilot(timeout_s=20)
            assert system is not None, "no autopilot"
            allp = await ParamAsync(system).get_all_params()
            ints = {p.name: int(p.value) for p in allp.int_params}
            floats = {p.name: float(p.value) for p in allp.float_params}
        except Exception as err:  # MAVSDK objects must not outlive the Mavsdk instance (see test_stub_mavsdk)
            error = f"{type(err).__name__}: {err}"
        gc.collect()
    if error is not None:
        raise AssertionError(error)
    return ints, floats


def _client(port: int) -> tuple[dict[str, int], dict[str, float]]:
    """MAVSDK's get_all_params, run in its own process (tests/isolated.py)."""
    loop = asyncio.new_event_loop()
    try:
        return loop.run_until_complete(asyncio.wait_for(_all_params(port), 60))
    finally:
        with contextlib.suppress(Exception):
            loop.run_until_complete(loop.shutdown_asyncgens())
        loop.close()


@pytest.mark.network
def test_mavsdk_get_all_params_returns_the_full_set() -> None:
    k = free_port_offset(1)
    with run_stub(["--vehicles", "1", "--speed", "2", "--no-gcs-link"], n_vehicles=1, port_offset=k) as sp:
        ints, floats = run_isolated(_client, sp.onboard_port(0), timeout_s=90)
        assert sp.alive()
    specs, _ = param_table()
    assert len(ints) + len(floats) == len(specs)
    assert set(ints) == {s.name for s in specs if s.type is ParamType.INT32}
    for name, ptype, default in NAMED:
        got = ints[name] if ptype is ParamType.INT32 else floats[name]
        assert got == pytest.approx(default), name
    assert ints["MAV_SYS_ID"] == 1


# -- per-vehicle MPC_XY_VEL_MAX ----------------------------------------------------------------


def _speed_after(c: MavClient, sysid: int, sim_s: float) -> float:
    m0 = c.wait_type("LOCAL_POSITION_NED", 2, sysid)
    assert m0 is not None
    t_end = m0.time_boot_ms + sim_s * 1000
    m = c.wait_type("LOCAL_POSITION_NED", sim_s * 2 + 10, sysid, lambda x: x.time_boot_ms >= t_end)
    assert m is not None
    return math.hypot(m.vx, m.vy)


@pytest.mark.network
def test_mpc_xy_vel_max_set_on_one_vehicle_limits_only_that_vehicle() -> None:
    k = free_port_offset(2)
    clients = [MavClient(14540 + k + i) for i in range(2)]
    try:
        with run_stub(["--vehicles", "2", "--speed", "3", "--ready-delay", "2", "--no-gcs-link"],
                      n_vehicles=2, port_offset=k) as sp:
            for i, c in enumerate(clients):
                assert c.wait_type("HEARTBEAT", 10, i + 1) is not None
            c0 = clients[0]
            c0.send(mavlink2.MAVLink_param_set_message(1, 1, b"MPC_XY_VEL_MAX", 2.0, 9), 1)
            echo = c0.wait_type("PARAM_VALUE", 3, 1, lambda m: m.param_id == "MPC_XY_VEL_MAX")
            assert echo is not None and echo.param_value == pytest.approx(2.0)
            # the other vehicle still reports (and flies) PX4's default
            c1 = clients[1]
            c1.send(mavlink2.MAVLink_param_request_read_message(2, 1, b"MPC_XY_VEL_MAX", -1), 2)
            other = c1.wait_type("PARAM_VALUE", 3, 2, lambda m: m.param_id == "MPC_XY_VEL_MAX")
            assert other is not None and other.param_value == pytest.approx(12.0)
            for i, c in enumerate(clients):
                sysid = i + 1
                assert c.wait_type("SYS_STATUS", 20, sysid,
                                   lambda m: bool(m.onboard_control_sensors_health & 0x10000000)) is not None
                assert c.ack_result(sysid, 400, 1) == 0
                assert c.ack_result(sysid, 22, *(math.nan,) * 7) == 0
                assert c.wait_type("LOCAL_POSITION_NED", 30, sysid, lambda m: m.z < -2.0) is not None
            streamers = [SetpointStreamer(c, i + 1, type_mask=VEL_ONLY_MASK, vx=6.0) for i, c in enumerate(clients)]
            with streamers[0], streamers[1]:
                for i, c in enumerate(clients):
                    assert c.ack_result(i + 1, 176, 1, 6) == 0
                    assert c.wait_type("HEARTBEAT", 5, i + 1, lambda m: m.custom_mode == MODE_OFFBOARD) is not None
                v_limited = _speed_after(c0, 1, 6.0)
                v_free = _speed_after(c1, 2, 1.0)
            assert sp.alive()
    finally:
        for c in clients:
            c.close()
    assert v_limited == pytest.approx(2.0, abs=0.3)
    assert v_free > 4.0  # 6 m/s asked for 7 sim s (PX4's SIH-like drag: a slow tail towards 6)
