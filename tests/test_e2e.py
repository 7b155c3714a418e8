"""End to end through the bundled simulator (issue 5, acceptance 1–2): ``swarmgcs start`` flies a
capture against ``sitl_stub`` and the run is judged on the stub's ground truth.

Each flight is checked twice:

- on ``summary.json`` (the ground station's verdict, which must say ``judged_on == "truth"``):
  exit 0, captured, 0 distancing violations, nobody lost or failed, every vehicle DONE, a settle
  time reported, minimum separation above the F450's body size;
- on the stub's own truth, recorded independently over Zenoh (``<prefix>/uav/<id>/truth`` and
  ``target/truth``, the stub's sim time): over the whole capture phase (every vehicle armed in
  OFFBOARD) s_i = zᵀPz > 1 and the closest two vehicles stay further apart than the body size; at
  the end every s_i is in (1, c²], the ring holds the target's altitude (planar capture) and every
  vehicle is on the ground and disarmed.

The capture phase ends at the ground station's ``capture_end_s``: after it the vehicles stay in
OFFBOARD to leave the ring (EGRESS) and land. Distancing is also checked over the whole flight
(every armed vehicle, take-off to disarm), in ``summary.json`` (``flight``) and on truth, by the
flight with a target crossing the vehicles' landing spots.

Body size: the stub's F450 with 10-inch props spans 2 × 0.225 m × 1.55 = 0.70 m tip to tip
(sitl_stub/app.py); it is stricter than the DJI F450's 0.45 m motor-to-motor diagonal.

Scenarios: the quickstart (no argument, from an empty working directory, i.e. the mission bundled
in the installed package, at the speed it ships with); the paper's MRS scenario (paper §IV-B:
5 × 2.5 kg, target at 2 m/s in x and y, altitude 10 m) in both setpoint modes; the static target
with 6 vehicles (paper §IV-C scenario 1). The bundled missions get a test-local ``[sitl]`` (speed
``SWARMGCS_E2E_SPEED``, default 3, and a port offset of their own) and ``[control]`` overrides;
their ``[capture]`` is never touched. Default suite: the static 6 (feedback; GPS fix 2 s after
boot, ``[sitl] ready_delay_s``, and the planar ring at 5 m with its target instead of 10 m) and the
crossing target (below, GPS fix at 2 s too); opt-in (``-m soak``): the no-argument quickstart at
real time, the MRS scenario (both modes), the static 6 and the quickstart in reference mode.

A simulator that cannot keep its nominal speed on a busy machine (the stub slips instead of
bursting) distorts the flight: every failure message quotes the stub's measured real-time factor
(``sitl.log``), and a failure while the stub was too slow is reported as a "machine too slow" skip
(tests/conftest.py, tests/gcs_e2e_util.py::machine_too_slow).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from gcs_e2e_util import (
    F450_BODY_SPAN_M,
    RunResult,
    TruthCapture,
    analyse_capture,
    bundled,
    capture_end_s,
    finish_run,
    gcs_with_truth,
    sitl_rtf,
    stub_ports,
    wait_ports_free,
    write_mission,
)

pytestmark = [pytest.mark.e2e, pytest.mark.network]

SPEED = float(os.environ.get("SWARMGCS_E2E_SPEED", "3"))
# GPS fix / pre-arm OK 2 s after boot ([sitl] ready_delay_s) in the default-suite flights instead of
# PX4 SITL's 11 s: none of them is about readiness (the stub's is tested in tests/test_stub_protocol.py)
READY_DELAY_S = 2.0
EARLIER_S = 11.0 - READY_DELAY_S  # sim s the take-off comes earlier
SETTLE_HOLD_S = 10.0  # sim seconds every vehicle must stay contained before the capture counts
FLIGHT_TIMEOUT_S = 240.0  # wall; a flight takes ~30 s at 3x
ALT_TOLERANCE_M = 1.0  # planar capture: |z_i - z_T| once settled (PX4 holds z within ~0.45 m, docs/px4.md)


def _context(r: RunResult) -> str:
    s = r.summary
    keys = ("captured", "settle_time_s", "min_ellipsoidal_distance", "distancing_violations", "min_separation_m",
            "vehicles_lost", "vehicles_failed", "judged_on")
    phases = {k: (v["final_phase"], v["error"]) for k, v in s.get("vehicles", {}).items()}
    events = [e for e in s.get("events", []) if e.get("kind") != "phase"][:12]
    return (f"exit {r.code}; {sitl_rtf(r.run_dir)}; " + ", ".join(f"{k}={s.get(k)}" for k in keys)
            + f"\nvehicles {phases}\nevents {events}\nstderr tail: {r.stderr[-8:]}")


def _check_capture(r: RunResult, truth: TruthCapture, mission: dict[str, Any]) -> None:
    """The assertions every capture scenario shares (summary and independent truth)."""
    cap = mission["capture"]
    c = float(cap["c"])
    s = r.summary
    ctx = _context(r)
    # the ground station's verdict, on ground truth
    assert s["judged_on"] == "truth", ctx
    assert r.code == 0, ctx
    assert s["success"] is True and s["captured"] is True, ctx
    assert s["distancing_violations"] == 0, ctx
    assert s["vehicles_lost"] == 0 and s["vehicles_failed"] == 0, ctx
    assert {v["final_phase"] for v in s["vehicles"].values()} == {"DONE"}, ctx
    assert all(v["error"] is None for v in s["vehicles"].values()), ctx
    assert s["min_ellipsoidal_distance"] > 1.0, ctx
    assert s["min_separation_m"] > F450_BODY_SPAN_M, ctx
    st = s["settle_time_s"]
    assert isinstance(st, float | int) and math.isfinite(st) and st >= 0.0, ctx
    assert all(1.0 < v <= c**2 for v in s["final_ellipsoidal_distance"].values()), ctx
    # the same, recomputed from the stub's truth alone
    tctx = f"{truth}\n{ctx}"
    assert truth.ticks > 20, tctx
    assert truth.min_s > 1.0, tctx
    assert truth.min_separation_m > F450_BODY_SPAN_M, tctx
    assert truth.settle_time_s is not None, tctx
    assert all(1.0 < v <= c**2 for v in truth.final_s.values()), tctx
    if int(cap.get("dim", 3)) == 2:
        assert truth.max_alt_error_m < ALT_TOLERANCE_M, tctx


def _landed_and_disarmed(rec_latest: dict[int, Any], n: int) -> bool:
    return len(rec_latest) == n and all(v.on_ground and not v.armed for v in rec_latest.values())


def _fly(mission_path: Path | None, mission: dict[str, Any], cwd: Path, ports: list[int]) -> tuple[
        RunResult, TruthCapture, bool]:
    if not wait_ports_free(ports, 120.0):
        pytest.fail(f"UDP ports {ports[0]}..{ports[-1]} still busy after 120 s (another run holds them)")
    n = int(mission["fleet"]["count"])
    cap = mission["capture"]
    with gcs_with_truth(mission_path, cwd) as (ch, rec):
        r = finish_run(ch, cwd, FLIGHT_TIMEOUT_S)
        landed = _landed_and_disarmed(rec.latest(), n)
        truth = analyse_capture(rec, n, cap["P"], float(cap["c"]), int(cap.get("dim", 3)), capture_end_s(r.summary))
        _FRAMES[r.run_dir] = rec.frames(n)
    return r, truth, landed


_FRAMES: dict[Path, list[Any]] = {}  # each flight's truth frames (t_s, {id: vehicle}, target), by run folder


def _frames(r: RunResult) -> list[Any]:
    return _FRAMES[r.run_dir]


@pytest.mark.soak
def test_quickstart_no_argument(tmp_path: Path) -> None:
    """`swarmgcs start` with no argument, from an empty directory: flies the bundled quickstart to capture.

    Soak (opt-in): the bundled mission flies at the speed it ships with, real time (~135 s of wall
    time on the 2-core CI machine, the longest flight of the suite). The default suite flies the
    same mission at 3× and judges it the same way (``test_capture_scenario[quickstart-reference]``
    here; the session's ``quickstart_flight`` in tests/test_mqtt_e2e.py, tests/test_report_e2e.py,
    tests/test_offline_live.py)."""
    mission = bundled("quickstart")
    ports = stub_ports(int(mission.get("sitl", {}).get("port_offset", 0)), int(mission["fleet"]["count"]))
    r, truth, landed = _fly(None, mission, tmp_path, ports)
    ctx = _context(r)
    # it says where the run folder is, and the folder is in the working directory with every output
    line = [x for x in r.stdout if "run folder:" in x]
    assert line and "runs/" in line[-1], ctx
    assert r.run_dir.parent == tmp_path / "runs", ctx
    for name in ("summary.json", "flight.mcap", "gcs.log", "sitl.log"):
        assert (r.run_dir / name).is_file(), f"{name} missing in {r.run_dir}"
    assert r.summary["mission"] == "quickstart"
    _check_capture(r, truth, mission)
    assert landed, f"truth at the end: not every vehicle on the ground and disarmed\n{ctx}"


SCENARIOS = {
    # name: (bundled mission, port offset)
    "mrs": ("paper_mrs_moving", 100),
    "static6": ("compare_static6", 300),
    "quickstart": ("quickstart", 500),
}


@pytest.mark.parametrize(
    ("scenario", "mode"),
    # The default mode (feedback) on both paper scenarios, the reference mode on the quickstart's
    # wider ring (α = 3). Reference mode on the paper's thin-ring missions (α = 11.57) lets vehicles
    # lag into the distancing ellipsoid (docs/results.md): kept as opt-in runs (-m soak). The MRS
    # scenario (5 vehicles at 10 m, ~80 s of wall time at 3×) is opt-in too: the default suite keeps
    # the static 6 and the crossing line target below. The quickstart in reference mode (~45 s) is
    # opt-in as well: its mission flies in the default suite at 3× as the session's quickstart_flight
    # (feedback, judged on truth: tests/test_mqtt_e2e.py, tests/test_offline_live.py), and the
    # reference controller is unit-tested (tests/test_controller.py).
    [pytest.param("mrs", "reference", marks=pytest.mark.soak), pytest.param("mrs", "feedback", marks=pytest.mark.soak),
     pytest.param("static6", "reference", marks=pytest.mark.soak), ("static6", "feedback"),
     pytest.param("quickstart", "reference", marks=pytest.mark.soak)],
    ids=["mrs-reference", "mrs-feedback", "static6-reference", "static6-feedback", "quickstart-reference"],
)
def test_capture_scenario(tmp_path: Path, scenario: str, mode: str) -> None:
    """Paper scenarios through the stub: every vehicle captured, no violation, separation above body size."""
    name, offset = SCENARIOS[scenario]
    offset += 50 if mode == "feedback" else 0
    base = bundled(name)
    sitl = {"airframe": "f450", "speed": SPEED, "port_offset": offset}
    control = {**base.get("control", {}), "setpoint_mode": mode, "settle_hold_s": SETTLE_HOLD_S}
    if scenario == "static6" and mode == "feedback":  # the default-suite flight, shorter:
        # the GPS fix 2 s after boot, and the ring (a planar capture) at 5 m instead of the paper's
        # 10 m with its static target: the same capture in the plane, 10 m less to climb and land
        sitl["ready_delay_s"] = READY_DELAY_S
        control["altitude_m"] = 5.0
        base = {**base, "target": {**base["target"], "pos_enu_m": [*base["target"]["pos_enu_m"][:2], 5.0]}}
    mission = {**base, "sitl": sitl, "control": control}
    path = write_mission(tmp_path / f"{name}.toml", mission)
    r, truth, landed = _fly(path, mission, tmp_path, stub_ports(offset, int(mission["fleet"]["count"])))
    assert r.summary["setpoint_mode"] == mode
    _check_capture(r, truth, mission)
    assert landed, f"truth at the end: not every vehicle on the ground and disarmed\n{_context(r)}"
    assert truth.t_end_s - truth.t_start_s >= SETTLE_HOLD_S
    if scenario in ("mrs", "static6"):
        expected_v = (2.0, 2.0) if scenario == "mrs" else (0.0, 0.0)  # paper: 2 m/s in x and y; static
        assert truth.target_vel_enu_m_s[:2] == pytest.approx(expected_v, abs=1e-6)


def test_sitl_vehicle_urls_follow_the_stubs_port_scheme_beyond_ten() -> None:
    """With [sitl], vehicle i must be reached where the stub (like PX4 SITL) sends it: 14540+K+min(i, 9).

    PX4 (px4-rc.mavlink) and sitl_stub send every instance i > 9 to 14549+K; the ground station's
    URLs for [sitl] missions must match, or vehicles 10.. never connect (no network needed here).
    """
    from sitl_stub.link import PortPlan
    from swarmgcs.config import mission_from_dict, vehicle_urls

    n, offset = 12, 100
    base = bundled("compare_static6")
    m = mission_from_dict({**base, "fleet": {**base["fleet"], "count": n},
                           "sitl": {"airframe": "f450", "speed": 1.0, "port_offset": offset}})
    ports = [int(u.rsplit(":", 1)[1]) for u in vehicle_urls(m)]
    plan = PortPlan(offset)
    assert ports == [plan.onboard_remote(i) for i in range(n)]


LAND_REACH_S = 12.0  # sim s a vehicle landing in place from 5 m would stay there (descent at 0.7 m/s, disarm)


def test_distancing_holds_from_take_off_to_disarm_with_a_target_crossing_the_landing_spots(tmp_path: Path) -> None:
    """A target on a line along the vehicles' spawn row (the take-off gate lets the fleet go while
    it is still far) and on through the ring: a vehicle that landed where it was at the end of the
    capture would be run over (checked below on truth), so the ground station must leave the ring
    (EGRESS) before landing. 0 violations over every armed sample on truth, in summary.json and
    recomputed from the stub's truth alone."""
    offset = 700
    base = bundled("quickstart")
    # GPS fix 2 s after boot: the take-off EARLIER_S earlier, so the target starts EARLIER_S × 1.5 m/s
    # nearer (at x = -60 m when the take-off would have come after PX4 SITL's 11 s): the same crossing
    x0_m = -60.0 + 1.5 * EARLIER_S
    mission = {**base, "name": "crossing",
               "target": {"kind": "line", "pos_enu_m": [x0_m, -22.0, 5.0], "vel_enu_m_s": [1.5, 0.0, 0.0]},
               "sitl": {"airframe": "f450", "speed": SPEED, "port_offset": offset, "ready_delay_s": READY_DELAY_S},
               "control": {**base["control"], "settle_hold_s": 5.0, "end_on_capture": True}}  # fmt: skip
    path = write_mission(tmp_path / "crossing.toml", mission)
    n = int(mission["fleet"]["count"])
    r, truth, landed = _fly(path, mission, tmp_path, stub_ports(offset, n))
    s, ctx = r.summary, _context(r)
    tctx = f"{truth}\n{ctx}"
    assert r.code == 0 and s["success"] is True, ctx
    # both figures in summary.json, both clean, on truth
    assert s["capture_phase"]["distancing_violations"] == 0 and s["capture_phase"]["min_ellipsoidal_distance"] > 1.0
    flight = s["flight"]
    assert flight["judged_on"] == "truth" and flight["distancing_violations"] == 0, ctx
    assert flight["min_ellipsoidal_distance"] > 1.0 and flight["samples"] > s["capture_phase"]["samples"], ctx
    # the stub's truth alone, every armed vehicle at every tick
    assert truth.flight_ticks > truth.ticks and truth.flight_min_s > 1.0, tctx
    assert landed, ctx
    events = s["events"]
    left = {e["vehicle"] for e in events if e["kind"] == "phase" and e.get("to") == "EGRESS"}
    cleared = {e["vehicle"] for e in events if e["kind"] == "egress_clear"}
    assert left == cleared == set(range(n)), ctx
    # the scenario bites: landing in place at the end of the capture would have let the target in
    t_end = capture_end_s(s)
    assert t_end is not None, ctx
    frames = [f for f in _frames(r) if f[0] >= t_end]
    assert frames, ctx
    spots = np.array([frames[0][1][i].pos_enu_m[:2] for i in range(n)])
    P = np.asarray(mission["capture"]["P"], dtype=float)
    zs = [spots - np.asarray(tg.pos_enu_m[:2]) for t, _, tg in frames if tg is not None and t <= t_end + LAND_REACH_S]
    worst = min(float(np.einsum("ij,jk,ik->i", z, P, z).min()) for z in zs)
    assert worst < 1.0, f"the target would not have reached a vehicle landing in place (min s {worst:.2f})"
