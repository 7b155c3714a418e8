"""The telemetry plausibility gate (swarmgcs/mavlink/plausibility.py): pure unit tests.

The kinematic bounds are physics: between two samples Δt apart (vehicle time) the airframe can move
at most v_max·Δt (+ a slack for estimator noise) and change its velocity by at most a_max·Δt.
"""

from __future__ import annotations

import math

import pytest

from swarmgcs.mavlink import mavlink2
from swarmgcs.mavlink.plausibility import GATED_TYPES, REASONS, PlausibilityLimits, TelemetryGate

LIM = PlausibilityLimits(max_speed_m_s=10.0, max_accel_m_s2=20.0, pos_slack_m=0.5, vel_slack_m_s=0.5)


def gate() -> TelemetryGate:
    return TelemetryGate(LIM)


def test_first_sample_passes_on_range_checks_alone() -> None:
    g = gate()
    assert g.check_local_position(1000, (5.0, -3.0, -10.0), (1.0, 0.0, 0.0)) is None


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("field", range(6))
def test_non_finite_local_position_fields(bad: float, field: int) -> None:
    vals = [1.0, 2.0, -3.0, 0.1, 0.2, 0.0]
    vals[field] = bad
    g = gate()
    assert g.check_local_position(10, tuple(vals[:3]), tuple(vals[3:])) == "non_finite"  # type: ignore[arg-type]


def test_out_of_range_local_position() -> None:
    g = gate()
    assert g.check_local_position(10, (LIM.max_range_m + 1.0, 0.0, 0.0), (0.0, 0.0, 0.0)) == "out_of_range"
    assert g.check_local_position(10, (0.0, 0.0, -5.0), (LIM.max_speed_m_s + 1.0, 0.0, 0.0)) == "out_of_range"


def test_position_jump_bound_is_speed_times_interval_plus_slack() -> None:
    g = gate()
    assert g.check_local_position(1000, (0.0, 0.0, -5.0), (0.0, 0.0, 0.0)) is None
    dt = 0.1  # 100 ms later: reachable = 10 m/s · 0.1 s + 0.5 m = 1.5 m
    assert g.check_local_position(1000 + 100, (1.45, 0.0, -5.0), (1.0, 0.0, 0.0)) is None
    assert g.check_local_position(1000 + 200, (1.45 + LIM.max_speed_m_s * dt + 0.6, 0.0, -5.0),
                                  (1.0, 0.0, 0.0)) == "jump"
    # the rejected sample did not move the reference: a genuine next one is judged from 1.45 m
    assert g.check_local_position(1000 + 300, (2.5, 0.0, -5.0), (1.0, 0.0, 0.0)) is None


def test_a_long_gap_allows_a_long_travel() -> None:
    g = gate()
    assert g.check_local_position(0, (0.0, 0.0, -5.0), (0.0, 0.0, 0.0)) is None
    # 30 s of silence (a link outage): 290 m is within 10 m/s · 30 s
    assert g.check_local_position(30_000, (290.0, 0.0, -5.0), (0.0, 0.0, 0.0)) is None


def test_velocity_jump_bound_is_accel_times_interval_plus_slack() -> None:
    g = gate()
    assert g.check_local_position(0, (0.0, 0.0, -5.0), (0.0, 0.0, 0.0)) is None
    # 20 ms: Δv at most 20 m/s² · 0.02 s + 0.5 = 0.9 m/s
    assert g.check_local_position(20, (0.0, 0.0, -5.0), (0.85, 0.0, 0.0)) is None
    assert g.check_local_position(40, (0.02, 0.0, -5.0), (2.0, 0.0, 0.0)) == "velocity_jump"


def test_time_going_backwards_is_dropped() -> None:
    g = gate()
    assert g.check_local_position(5000, (0.0, 0.0, -5.0), (0.0, 0.0, 0.0)) is None
    assert g.check_local_position(4999, (0.0, 0.0, -5.0), (0.0, 0.0, 0.0)) == "time_backwards"
    assert g.check_local_position(5000, (0.0, 0.0, -5.0), (0.0, 0.0, 0.0)) is None  # same stamp, same place


def test_a_consistent_new_track_is_taken_after_the_reanchor_time() -> None:
    """An EKF reset (or a reboot): the vehicle's own samples, consistent with each other, but not with
    the old track. Taken once they span reanchor_after_s with reanchor_samples of them."""
    g = gate()
    assert g.check_local_position(0, (0.0, 0.0, -5.0), (0.0, 0.0, 0.0)) is None
    t, reasons = 100, []
    while True:
        r = g.check_local_position(t, (50.0, 0.0, -5.0), (0.0, 0.0, 0.0))  # 50 m away, steady
        reasons.append(r)
        if r is None:
            break
        t += 20
        assert t < 5000
    assert set(reasons[:-1]) == {"jump"}
    assert (t - 100) / 1000.0 >= LIM.reanchor_after_s and len(reasons) >= LIM.reanchor_samples
    assert g.reanchored == 1
    # rebooted: time starts again from 0, the new stream is consistent → taken again later
    t2, n = 0, 0
    while g.check_local_position(t2, (50.0, 0.0, -5.0), (0.0, 0.0, 0.0)) is not None:
        t2, n = t2 + 20, n + 1
        assert n < 200
    assert g.reanchored == 2


def test_forged_samples_interleaved_with_the_real_track_never_take_over() -> None:
    """A forger sending a steady position 500 m away, ten times as often as the vehicle, from the
    vehicle's own address: every genuine sample restarts the run, so the forged track never wins."""
    g = gate()
    t = 0
    assert g.check_local_position(t, (0.0, 0.0, -5.0), (1.0, 0.0, 0.0)) is None
    forged_accepted = 0
    for k in range(1, 300):  # 6 s at 50 Hz real
        for j in range(10):
            if g.check_local_position(t + 2 * j, (500.0, 0.0, -5.0), (0.0, 0.0, 0.0)) is None:
                forged_accepted += 1
        t = 20 * k
        assert g.check_local_position(t, (0.02 * k, 0.0, -5.0), (1.0, 0.0, 0.0)) is None
    assert forged_accepted == 0 and g.reanchored == 0


def test_global_position_ranges_and_jumps() -> None:
    g = gate()
    ok = (47.397742, 8.545594, 490.0, 2.0, (0.0, 0.0, 0.0))
    assert g.check_global_position(0, *ok) is None
    assert g.check_global_position(10, 91.0, 8.5, 490.0, 2.0, (0.0, 0.0, 0.0)) == "out_of_range"
    assert g.check_global_position(10, 47.4, 181.0, 490.0, 2.0, (0.0, 0.0, 0.0)) == "out_of_range"
    assert g.check_global_position(10, 47.4, 8.5, 1e7, 2.0, (0.0, 0.0, 0.0)) == "out_of_range"
    assert g.check_global_position(10, 47.4, 8.5, math.nan, 2.0, (0.0, 0.0, 0.0)) == "non_finite"
    # 0.001° of latitude is ~111 m: not in 100 ms at 10 m/s
    assert g.check_global_position(100, 47.398742, 8.545594, 490.0, 2.0, (0.0, 0.0, 0.0)) == "jump"
    # ~0.5 m north in 100 ms: fine
    assert g.check_global_position(100, 47.3977465, 8.545594, 490.0, 2.0, (0.0, 0.0, 0.0)) is None


def test_attitude_heartbeat_origin_gps() -> None:
    g = gate()
    assert g.check_attitude(0, 0.1, -0.1, 3.0, (0.1, 0.0, 0.0)) is None
    assert g.check_attitude(10, math.nan, 0.0, 0.0, (0.0, 0.0, 0.0)) == "non_finite"
    assert g.check_attitude(10, 0.0, 2.0, 0.0, (0.0, 0.0, 0.0)) == "out_of_range"  # pitch beyond ±90°
    assert g.check_attitude(10, 0.0, 0.0, 0.0, (100.0, 0.0, 0.0)) == "out_of_range"
    assert g.check_attitude(10, 0.0, 0.0, 0.1, (0.0, 0.0, 0.0)) is None
    assert g.check_attitude(5, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0)) == "time_backwards"
    assert g.check_heartbeat(2, 12, 3) is None
    assert g.check_heartbeat(2, 12, 99) == "out_of_range"
    assert g.check_heartbeat(2, 3, 3) == "identity"  # suddenly ArduPilot
    assert g.check_heartbeat(13, 12, 3) == "identity"  # suddenly a hexarotor
    assert g.check_heartbeat(2, 12, 4) is None
    assert g.check_origin(47.4, 8.5, 488.0) is None
    assert g.check_origin(47.4, 8.5, 488.0, (math.inf, 0.0, 0.0)) == "non_finite"
    assert g.check_origin(-91.0, 8.5, 488.0) == "out_of_range"
    assert g.check_gps_raw(0, 0.0, 0.0, 0.0) is None  # no fix: zeros are fine
    assert g.check_gps_raw(3, 95.0, 8.5, 488.0) == "out_of_range"
    assert g.check_gps_raw(42, 47.0, 8.5, 488.0) == "out_of_range"


def test_check_dispatches_on_pymavlink_messages() -> None:
    g = gate()
    assert {"LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "ATTITUDE", "HEARTBEAT",
                           "HOME_POSITION", "GPS_GLOBAL_ORIGIN"} <= GATED_TYPES
    ok = mavlink2.MAVLink_local_position_ned_message(100, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0)
    bad = mavlink2.MAVLink_local_position_ned_message(120, math.nan, 2.0, -3.0, 0.0, 0.0, 0.0)
    assert g.check("LOCAL_POSITION_NED", ok) is None
    assert g.check("LOCAL_POSITION_NED", bad) == "non_finite"
    assert g.check("STATUSTEXT", object()) is None  # not judged
    home = mavlink2.MAVLink_home_position_message(910_000_000, 0, 0, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)
    assert g.check("HOME_POSITION", home) == "out_of_range"
    assert set(REASONS) >= {"non_finite", "out_of_range", "time_backwards", "jump", "velocity_jump"}


def test_limits_validation_and_commanded_margin() -> None:
    with pytest.raises(ValueError, match="max_speed_m_s"):
        PlausibilityLimits(max_speed_m_s=math.nan)
    with pytest.raises(ValueError, match="reanchor_samples"):
        PlausibilityLimits(reanchor_samples=1)
    lim = PlausibilityLimits.for_commanded(5.0, 3.0)
    assert lim.max_speed_m_s == 15.0 and lim.max_accel_m_s2 == 20.0
    lim = PlausibilityLimits.for_commanded(12.0, 10.0)
    assert lim.max_speed_m_s == 36.0 and lim.max_accel_m_s2 == 30.0


def test_a_run_broken_by_garbage_is_never_a_new_track() -> None:
    """Steady forged positions interleaved with non-finite ones are not consecutive: no re-anchor."""
    g = gate()
    assert g.check_local_position(0, (0.0, 0.0, -5.0), (0.0, 0.0, 0.0)) is None
    for k in range(1, 200):
        t = 20 * k
        if k % 2:
            assert g.check_local_position(t, (math.nan, 0.0, -5.0), (0.0, 0.0, 0.0)) == "non_finite"
        else:
            assert g.check_local_position(t, (500.0, 0.0, -5.0), (0.0, 0.0, 0.0)) == "jump"
    assert g.reanchored == 0


def test_a_future_stamp_cannot_lock_out_the_genuine_stream() -> None:
    """A sample stamped 100 s ahead, received 1 ms after a genuine one, is dropped (the vehicle's clock
    cannot run 1e5 times faster than the receiver's); the genuine stream goes on being accepted.
    After a real 30 s outage at a 2× simulator speed-up, the 60 s step is fine."""
    g = gate()
    assert g.check_local_position(10_000, (0.0, 0.0, -5.0), (0.0, 0.0, 0.0), rx_t_s=100.0) is None
    assert g.check_local_position(110_000, (1.0, 0.0, -5.0), (0.0, 0.0, 0.0), rx_t_s=100.001) == "time_forward"
    assert g.check_local_position(10_020, (0.0, 0.0, -5.0), (0.0, 0.0, 0.0), rx_t_s=100.02) is None
    assert g.check_local_position(70_020, (100.0, 0.0, -5.0), (0.0, 0.0, 0.0), rx_t_s=130.02) is None
