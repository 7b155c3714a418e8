"""Supervisor._tick (no flight): the fleet's telemetry goes to the one controller and its setpoints,
mapped to each vehicle's NED frame, to each vehicle's setpoint stream; a vehicle without a fresh
finite measurement gets nothing, a vehicle whose estimate is lost gets the hold setpoint."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarmgcs import schema
from swarmgcs.bus import Latest
from swarmgcs.capture.controller import Controller, ControllerConfig, Measured, TargetEstimate
from swarmgcs.config import load_mission
from swarmgcs.frames import Geodetic, LocalFrame
from swarmgcs.mavlink import LocalNedSetpoint
from swarmgcs.mission import Phase, VehicleMission
from swarmgcs.supervisor import RunOptions, Supervisor
from swarmgcs.supervisor.clock import MissionClock


class _Stream:
    def __init__(self) -> None:
        self.sent: list[LocalNedSetpoint] = []

    def update(self, sp: LocalNedSetpoint) -> None:
        self.sent.append(sp)


def _vehicle(sup: Supervisor, i: int, pos: list[float], vel: list[float]) -> VehicleMission:
    o = sup.mission.origin
    v = VehicleMission(index=i, sysid=i + 1, conn=None, ctx=sup.ctx)  # type: ignore[arg-type]
    v.phase = Phase.CAPTURE
    v.frame = LocalFrame.from_origins(Geodetic(o.lat_deg, o.lon_deg, o.alt_m), sup.ctx.mission_origin)
    v.stream = _Stream()  # type: ignore[assignment]
    m = (np.asarray(pos, dtype=float), np.asarray(vel, dtype=float))
    v.measured_enu = lambda max_age_s: m  # type: ignore[method-assign]
    return v


def _sent(v: VehicleMission) -> list[LocalNedSetpoint]:
    s: Any = v.stream
    return s.sent


def test_tick_sends_the_controllers_setpoints_in_each_vehicles_frame(tmp_path: Path) -> None:
    mission = load_mission("quickstart")  # planar, altitude 5 m, random estimate errors
    sup = Supervisor(mission, RunOptions(mission_path=Path("x")), tmp_path)
    pos = [[12.0, -3.0, 5.0], [-9.0, 4.0, 5.2], [0.0, -14.0, 4.9], [np.nan, 0.0, 5.0]]
    vel = [[0.5, 0.0, 0.0], [0.0, -1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.0]]
    sup.vehicles = [_vehicle(sup, i, p, v) for i, (p, v) in enumerate(zip(pos, vel, strict=True))]
    tgt = (np.array([1.0, 2.0, 5.0]), np.array([0.3, -0.2, 0.0]), np.array([0.0, 0.05, 0.0]))
    # the same controller, from the same seeded state, called directly
    ref = Controller(ControllerConfig.from_mission(mission))
    state = ref.initial_state((4, 2), np.random.default_rng(mission.fleet.seed + 101))
    x = np.asarray(pos)[:, :2]
    v = np.asarray(vel)[:, :2]
    sp, flags, _ = ref.step(state, Measured(x, v),
                            TargetEstimate(*(a[:2] for a in tgt)), None, 0.02)  # fmt: skip
    sup._tick(sup.vehicles, tgt, 0.02)
    for i in range(3):
        (got,) = _sent(sup.vehicles[i])
        assert got.vel_ned_m_s is not None and got.acc_ned_m_s2 is not None and got.pos_ned_m is not None
        # mission ENU -> NED with the same origin: north = y, east = x; altitude held (z down)
        np.testing.assert_allclose(np.array(got.vel_ned_m_s[:2], dtype=float), sp.vel_m_s[i, ::-1], atol=1e-9)
        np.testing.assert_allclose(np.array(got.acc_ned_m_s2[:2], dtype=float), sp.acc_m_s2[i, ::-1], atol=1e-9)
        z_ned = got.pos_ned_m[2]
        assert got.vel_ned_m_s[2] is None and z_ned is not None and abs(z_ned + 5.0) < 1e-6
    assert flags.hold[3] and _sent(sup.vehicles[3]) == [LocalNedSetpoint(
        pos_ned_m=(None, None, -5.0), vel_ned_m_s=(0.0, 0.0, None), acc_ned_m_s2=(0.0, 0.0, None))]
    assert all(v.setpoints_sent == 1 for v in sup.vehicles[:3]) and sup.vehicles[3].setpoints_sent == 0
    # the controller's state lives on the supervisor, not on the vehicles
    assert sup.ctl_state.err_vel_m_s.shape == (4, 2)
    assert not hasattr(sup.vehicles[0], "ref_x")


def test_mission_clock_on_the_simulators_clock_never_runs_backwards(monkeypatch: pytest.MonkeyPatch) -> None:
    """A simulator slower than its declared speed: the extrapolation from one ``clock`` sample runs
    past the next sample's stamp; "now" stands still there instead of stepping back (a setpoint
    stamped before a phase change must not come out later than it), then follows the simulator."""
    box: Latest[schema.Clock] = Latest("k", schema.Clock)
    clock = MissionClock(3.0)
    clock.follow(box)
    age = [0.0]
    monkeypatch.setattr(box, "age_s", lambda: age[0])

    class _Sample:
        def __init__(self, t_s: float) -> None:
            b = schema.encode(schema.Clock(t_s=t_s, sender="s", speed=3.0))
            self.payload = type("P", (), {"to_bytes": lambda _self: b})()

    box.on_sample(_Sample(10.0))
    age[0] = 0.1  # 0.3 s of sim time at 3x: the simulator managed only 0.1 s (its next sample)
    assert clock.now() == pytest.approx(10.3)
    box.on_sample(_Sample(10.1))
    age[0] = 0.0
    assert clock.now() == pytest.approx(10.3)  # not 10.1: stands still
    age[0] = 0.05
    assert clock.now() == pytest.approx(10.3)  # 10.25 < 10.3
    age[0] = 0.1
    assert clock.now() == pytest.approx(10.4)  # then follows the simulator again
    seen = [clock.now()]
    for k in range(1, 30):  # a stalling simulator: samples 0.1 s apart, each read 0.4 s of wall later
        box.on_sample(_Sample(10.1 + 0.1 * k))
        for a in (0.0, 0.1, 0.2, 0.4):
            age[0] = a
            seen.append(clock.now())
            assert seen[-1] <= 10.1 + 0.1 * k + 0.5 + 1e-9  # never beyond SimClock's look-ahead
    assert seen == sorted(seen)
    # no sample for seconds (a stalled simulator, or only the link to it gone: the receiver cannot
    # tell): the clock runs on from the last sample at the declared speed, never the wall time
    # since the run started (another time base); when samples return behind it, it stands still
    last_t = 10.1 + 0.1 * 29
    age[0] = 5.0
    assert clock.now() == pytest.approx(last_t + 5.0 * 3.0)
    ahead = clock.now()
    box.on_sample(_Sample(last_t + 1.0))  # the simulator back, 1 sim s on: behind the extrapolation
    age[0] = 0.0
    assert clock.now() == pytest.approx(ahead)
    # a new timebase (a simulator restarted from t = 0) is followed, not held
    box2: Latest[schema.Clock] = Latest("k", schema.Clock)
    monkeypatch.setattr(box2, "age_s", lambda: 0.0)
    box2.on_sample(_Sample(0.5))
    clock.follow(box2)
    assert clock.now() == pytest.approx(0.5)
