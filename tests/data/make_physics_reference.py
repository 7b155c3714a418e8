"""Regenerate tests/data/physics_reference.npz: what ``Fleet`` computes, frozen.

The file holds (a) single substeps of ``Fleet`` from random states (every vehicle state: flying,
resting, touching down, lifting off, disarmed; setpoints with random NaN patterns, per-vehicle
limits, both airframes, both physics rates, with and without the PD of eq. 20) and (b) checkpoints
of short whole flights (take-off, manoeuvre, landing, disarm). tests/test_dynamics.py replays
every case through today's ``Fleet`` and asserts the same results within 1e-12 (relative to each
quantity's scale), so an optimisation of the physics code cannot change the physics unnoticed.

It was generated from the physics code before the fast substep (commit 4c0a1a4); regenerate it
only when the model is meant to change:  python tests/data/make_physics_reference.py
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from swarmgcs.scenario.airframe import load_airframe
from swarmgcs.scenario.control import Setpoints
from swarmgcs.scenario.fleet import Fleet, FleetEvent, FleetEventKind

OUT = Path(__file__).with_name("physics_reference.npz")
N = 7
CASES = 48
EVENT_CODE = {FleetEventKind.TOUCHDOWN: 0, FleetEventKind.HARD_LANDING: 1, FleetEventKind.LIFTOFF: 2}
LIMIT_FIELDS = ("xy_vel_max_m_s", "z_vel_max_up_m_s", "z_vel_max_dn_m_s", "acc_hor_max_m_s2", "tilt_max_rad")


def case_inputs(seed: int) -> dict[str, Any]:
    """The random inputs of single-substep case ``seed`` (plain arrays, stored in the file)."""
    rng = np.random.default_rng(seed)
    airframe = ("f450", "crazyflie2")[seed % 2]
    af = load_airframe(airframe)
    rate = (250.0, 500.0)[(seed // 2) % 2]
    x = np.zeros((N, 16))
    x[:, 0:2] = rng.uniform(-50, 50, (N, 2))
    x[:, 2] = rng.uniform(-30, -0.5, N)
    x[:, 3:6] = rng.uniform(-4, 4, (N, 3))
    x[:, 6:8] = rng.uniform(-0.6, 0.6, (N, 2))
    x[:, 8] = rng.uniform(-math.pi, math.pi, N)
    x[:, 9:12] = rng.uniform(-3, 3, (N, 3))
    x[:, 12:16] = rng.uniform(0.3, 1.0, (N, 4)) * af.rotor_speed_max_rad_s
    on_ground = rng.random(N) < 0.3
    x[on_ground, 2] = 0.0
    x[on_ground, 3:8] = 0.0
    x[on_ground, 9:12] = 0.0
    low = ~on_ground & (rng.random(N) < 0.3)  # about to touch down within the substep
    x[low, 2] = -rng.uniform(0.0, 0.01, int(low.sum()))
    x[low, 5] = rng.uniform(0.5, 4.0, int(low.sum()))
    armed = rng.random(N) < 0.8
    idle = rng.random(N) < 0.15
    x[idle, 12:16] = 0.0
    sp = np.full((N, 11), np.nan)  # pos 3, vel 3, acc 3, yaw, yaw rate
    sp[:, 0:3] = x[:, 0:3] + rng.uniform(-8, 8, (N, 3))
    sp[:, 3:6] = rng.uniform(-5, 5, (N, 3))
    sp[:, 6:9] = rng.uniform(-6, 6, (N, 3))
    sp[:, 9] = rng.uniform(-4, 4, N)
    sp[:, 10] = rng.uniform(-1, 1, N)
    sp[rng.random((N, 11)) < 0.45] = np.nan
    limits = np.column_stack([rng.uniform(1, 12, N), rng.uniform(0.5, 3, N), rng.uniform(0.5, 3, N),
                              rng.uniform(1, 8, N), rng.uniform(0.2, 0.9, N)])
    vel_int = rng.uniform(-1, 1, (N, 3))
    acc = rng.uniform(-5, 5, (N, 3))
    yaw_des = rng.uniform(-math.pi, math.pi, N)
    return {"airframe": airframe, "rate": rate, "pd": bool(seed % 3), "x": x, "on_ground": on_ground,
            "armed": armed, "sp": sp, "limits": limits, "vel_int": vel_int, "acc": acc, "yaw_des": yaw_des}


def fleet_from(inp: dict[str, Any]) -> Fleet:
    """A Fleet put into the case's state (private attributes: this is the substep's whole input)."""
    f = Fleet(load_airframe(inp["airframe"]), np.zeros((N, 3)) - [0, 0, 10], physics_rate_hz=inp["rate"],
              use_pd_eq20=inp["pd"])
    f._x = np.array(inp["x"], dtype=float)
    f._on_ground = np.array(inp["on_ground"], dtype=bool)
    f._armed = np.array(inp["armed"], dtype=bool)
    sp = np.asarray(inp["sp"], dtype=float)
    f._sp = Setpoints(sp[:, 0:3].copy(), sp[:, 3:6].copy(), sp[:, 6:9].copy(), sp[:, 9].copy(), sp[:, 10].copy())
    f._vel_int = np.array(inp["vel_int"], dtype=float)
    f._acc = np.array(inp["acc"], dtype=float)
    f._yaw_des = np.array(inp["yaw_des"], dtype=float)
    for i in range(N):
        f.set_vehicle_limits(i, **{k: float(v) for k, v in zip(LIMIT_FIELDS, inp["limits"][i], strict=True)})
    return f


def fleet_outputs(f: Fleet, events: list[FleetEvent]) -> dict[str, np.ndarray]:
    ev = np.array([[e.vehicle, EVENT_CODE[e.kind], e.vertical_speed_m_s, e.t_s] for e in events]).reshape(-1, 4)
    return {"x": np.array(f._x), "acc": np.array(f.acc_ned_m_s2), "vel_int": np.array(f._vel_int),
            "yaw_des": np.array(f._yaw_des), "thrust_cmd": np.array(f.thrust_cmd_N),
            "on_ground": np.array(f.on_ground), "events": ev}


def flight(airframe: str, rate: float, scalar: bool | None = None) -> tuple[np.ndarray, list[dict[str, np.ndarray]]]:
    """Six vehicles from the ground: arm, climb, fly a mixed setpoint, descend, land, disarm.

    Returns the checkpoint times and the outputs at each checkpoint (after the step that ends there).
    """
    spawn = np.column_stack([np.arange(6) * 3.0, np.zeros(6), np.zeros(6)])
    f = Fleet(load_airframe(airframe), spawn, physics_rate_hz=rate, spawn_yaw_rad=np.linspace(-1, 1, 6),
              scalar=scalar)
    nan = math.nan
    out: list[dict[str, np.ndarray]] = []
    times: list[float] = []
    events: list[FleetEvent] = []

    def run(seconds: float) -> None:
        for _ in range(round(seconds / 0.5)):
            events.extend(f.step(0.5))
            times.append(f.t_s)
            out.append(fleet_outputs(f, events))
            events.clear()

    run(0.5)  # resting, disarmed
    for i in range(6):
        f.set_armed(i, True)
        f.set_setpoint(i, pos_ned_m=[spawn[i, 0], 0.0, -2.0 - 0.3 * i], yaw_rad=0.2 * i)
    run(2.0)
    for i in range(6):
        if i % 2:
            f.set_setpoint(i, pos_ned_m=[nan, nan, -2.5], vel_ned_m_s=[1.5, -0.5, nan], yaw_rate_rad_s=0.4)
        else:
            f.set_setpoint(i, vel_ned_m_s=[-1.0, 1.0, nan], acc_ned_m_s2=[0.5, 0.0, nan], pos_ned_m=[nan, nan, -2.0])
    run(1.0)
    for i in range(6):
        f.set_setpoint(i, vel_ned_m_s=[0.0, 0.0, 1.0 + 0.4 * i])
    run(3.0)
    for i in range(6):
        f.set_armed(i, False)
    run(0.5)
    return np.array(times), out


def main() -> None:
    data: dict[str, Any] = {}
    for seed in range(CASES):
        inp = case_inputs(seed)
        f = fleet_from(inp)
        events: list[FleetEvent] = []
        f._substep(events)
        for k, v in inp.items():
            data[f"case{seed}_in_{k}"] = np.asarray(v)
        for k, v in fleet_outputs(f, events).items():
            data[f"case{seed}_out_{k}"] = v
    for j, (airframe, rate) in enumerate((("f450", 250.0), ("crazyflie2", 500.0))):
        times, outs = flight(airframe, rate)
        data[f"flight{j}_times"] = times
        for c, o in enumerate(outs):
            for k, v in o.items():
                data[f"flight{j}_cp{c}_{k}"] = v
    np.savez_compressed(OUT, **data)
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes, {CASES} substep cases, 2 flights)")


if __name__ == "__main__":
    main()
