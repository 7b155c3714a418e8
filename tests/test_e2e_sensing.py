"""Capture from relative sensing alone, end to end through the stub (issue 6, acceptance 1-3).

The missions (``config/missions/sensing_*.toml``) take the target only from each vehicle's own
UVDAR-like measurements (``estimation.source = "sensing"``, a Kalman filter per vehicle) and the
neighbour term only from sensed neighbours (``sensing.neighbors = "sensing"``), with 10 % of the
detections dropped and one 3 s outage per vehicle at a random time of the capture phase. The
stub simulates the sensor (sitl_stub/sensing.py) and publishes it on Zenoh; the ground station
never reads ``target/truth`` for control (its monitor and estimate audit do).

Judged like tests/test_e2e.py, on the stub's truth recorded independently; and the estimate's
errors against truth are either within the mission's b_v, b_a or reported as events.

Default suite (at speed 3): the flower (3 vehicles) in one process and an outage beyond the coast
time. Opt-in (``-m soak``): the flower flown as one ``swarmgcs agent`` process per vehicle (at 2),
and at speed 1 the MRS 5 and 4 runs, the other comparison scenarios and MRS 5 as agents (each ~2 min
of wall time), whose figures are in docs/results.md.
"""

from __future__ import annotations

import json
import math
import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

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

SPEED = float(os.environ.get("SWARMGCS_E2E_SENSING_SPEED", "3"))  # default-suite flights (2-3 vehicles)
AGENTS_SPEED = 2.0  # one process per vehicle plus the stub: more processes than the 2 cores at 3x
SOAK_SPEED = float(os.environ.get("SWARMGCS_E2E_SOAK_SPEED", "1"))  # the 4-6 vehicle paper scenarios
FLIGHT_TIMEOUT_S = 420.0  # wall: ~25 s to capture, ~110 s of capture at most, landing

SCENARIOS = {
    # name: (bundled mission, port offset)
    "flower3": ("sensing_flower3", 1000),
    "mrs5": ("sensing_mrs5", 1050),
    "mrs4": ("sensing_mrs4", 1100),
    "static6": ("sensing_static6", 1150),
    "circle6": ("sensing_circle6", 1200),
    "circle6_split": ("sensing_circle6_split", 1250),
    "flower3_agents": ("sensing_flower3", 1300),
    "mrs5_agents": ("sensing_mrs5", 1350),
}


def _context(r: RunResult) -> str:
    s = r.summary
    keys = ("captured", "settle_time_s", "min_ellipsoidal_distance", "distancing_violations", "min_separation_m",
            "vehicles_lost", "vehicles_failed", "judged_on", "agent_exit_codes")
    events = [e for e in s.get("events", []) if e.get("kind") not in ("phase",)][:16]
    est = s.get("estimation")
    return (f"exit {r.code}; {sitl_rtf(r.run_dir)}; " + ", ".join(f"{k}={s.get(k)}" for k in keys)
            + f"\nestimation {est}\nevents {events}\nstderr tail: {r.stderr[-8:]}")


@contextmanager
def _junk_publisher(connect: str, prefix: str, vid: int, clock: Any) -> Iterator[dict[str, int]]:
    """Bad Zenoh input on vehicle ``vid``'s sensing topics for the whole flight (acceptance 4):
    undecodable bytes, a wrong schema version, another vehicle's id, timestamps 100 s in the future
    and 50 s stale, four times a wall second, and every 5 s a flood of 300 stale samples. Returns
    the counts sent."""
    import zenoh

    from swarmgcs import schema
    from swarmgcs.bus import zenoh_config

    sent = {"malformed": 0, "wrong_version": 0, "wrong_id": 0, "future": 0, "stale": 0, "flood": 0}
    stop = threading.Event()

    def body(t: float, **kw: Any) -> bytes:
        msg = {"t_s": t, "sender": "junk", "id": vid, "rel_pos_enu_m": [1.0, 2.0, 0.0], "range_sigma_m": 0.1,
               "bearing_sigma_rad": 0.01, "valid": True, "v": schema.SCHEMA_VERSION, **kw}
        return json.dumps(msg).encode()

    def run() -> None:
        # it listens too: peers that only connect to the same hub never see each other (docs/zenoh.md §4)
        with zenoh.open(zenoh_config(["tcp/127.0.0.1:0"], [connect])) as session:
            tgt = session.declare_publisher(schema.key_sense_target(prefix, vid))
            nbr = session.declare_publisher(schema.key_sense_neighbors(prefix, vid))
            k = 0
            while not stop.wait(0.25):  # 4 rounds per wall second: > 100 malformed in a 13 s flight
                now = clock()
                if now is None:
                    continue
                tgt.put(b"\x00\xffnot json")
                nbr.put(b'{"t_s": "soon"}')
                sent["malformed"] += 2
                tgt.put(body(now, v=99))
                sent["wrong_version"] += 1
                tgt.put(body(now, id=vid + 1))
                sent["wrong_id"] += 1
                tgt.put(body(now + 100.0))
                sent["future"] += 1
                tgt.put(body(now - 50.0))
                sent["stale"] += 1
                k += 1
                if k % 20 == 0:  # every 5 s
                    for _ in range(300):
                        tgt.put(body(now - 50.0))
                    sent["flood"] += 300

    th = threading.Thread(target=run, name="junk-publisher", daemon=True)
    th.start()
    try:
        yield sent
    finally:
        stop.set()
        th.join(10.0)


# The default-suite flights get their GPS fix READY_DELAY_S after boot ([sitl] ready_delay_s), not
# PX4 SITL's 11 s (nothing here is about readiness), and fly at 5 m instead of 10 m: their capture
# starts at ~9 s of sim time instead of ~22 s, and every sim-timed event of the mission (the target's
# start, the outage windows) moves EARLIER_S earlier with it: the same flight relative to the capture.
READY_DELAY_S = 2.0
EARLIER_S = 13.0


def _earlier(base: dict[str, Any], hold_s: float, window_s: tuple[float, float] | None = None) -> dict[str, Any]:
    """``base`` with its boot-to-fix delay cut and its sim-timed events moved with it; the capture
    held ``hold_s`` (sim s) once settled and the random outages drawn in ``window_s`` (before the shift)."""
    tgt, sen = base["target"], base["sensing"]
    lo, hi = window_s if window_s is not None else sen["random_outage_window_s"]
    return {**base,
            "target": {**tgt, "start_time_s": max(float(tgt.get("start_time_s", 0.0)) - EARLIER_S, 0.0)},
            "sensing": {**sen, "random_outage_window_s": [lo - EARLIER_S, hi - EARLIER_S],
                        "outages_s": [[a - EARLIER_S, b - EARLIER_S] for a, b in sen.get("outages_s", [])]},
            "control": {**base["control"], "settle_hold_s": hold_s},
            "sitl": {"ready_delay_s": READY_DELAY_S}}


def _fly(name: str, offset: int, tmp_path: Path, *extra: str, junk_vehicle: int | None = None,
         control: dict[str, Any] | None = None, speed: float = SPEED,
         base: dict[str, Any] | None = None) -> tuple[RunResult, TruthCapture, dict[str, Any]]:
    base = bundled(name) if base is None else base
    mission = {**base, "sitl": {**base.get("sitl", {}), "airframe": "f450", "speed": speed, "port_offset": offset},
               "control": {**base["control"], **(control or {})}}
    path = write_mission(tmp_path / f"{name}.toml", mission)
    n = int(mission["fleet"]["count"])
    if not wait_ports_free(stub_ports(offset, n), 120.0):
        pytest.fail(f"UDP ports of offset {offset} still busy after 120 s (another run holds them)")
    cap = mission["capture"]
    with gcs_with_truth(path, tmp_path, *extra) as (ch, rec):
        def sim_now() -> float | None:
            latest = rec.latest()
            return max(v.t_s for v in latest.values()) if latest else None

        if junk_vehicle is None:
            r = finish_run(ch, tmp_path, FLIGHT_TIMEOUT_S)
        else:
            with _junk_publisher(rec.connect, rec.prefix, junk_vehicle, sim_now) as sent:
                r = finish_run(ch, tmp_path, FLIGHT_TIMEOUT_S)
            mission["_junk_sent"] = sent
        truth = analyse_capture(rec, n, cap["P"], float(cap["c"]), int(cap.get("dim", 3)), capture_end_s(r.summary))
    return r, truth, mission


def _check(r: RunResult, truth: TruthCapture, mission: dict[str, Any], min_capture_s: float = 60.0,
           covers_s: tuple[float, float] | None = None) -> None:
    c = float(mission["capture"]["c"])
    s = r.summary
    ctx = _context(r)
    tctx = f"{truth}\n{ctx}"
    assert s["judged_on"] == "truth", ctx
    assert r.code == 0 and s["success"] is True and s["captured"] is True, ctx
    assert s["distancing_violations"] == 0 and s["vehicles_lost"] == 0 and s["vehicles_failed"] == 0, ctx
    assert s["min_ellipsoidal_distance"] > 1.0, ctx
    assert all(1.0 < v <= c**2 for v in s["final_ellipsoidal_distance"].values()), ctx
    # independent truth: never inside the distancing ellipse, never closer than the body span
    assert truth.ticks > 20 and truth.min_s > 1.0, tctx
    assert truth.min_separation_m > F450_BODY_SPAN_M, tctx
    assert truth.settle_time_s is not None, tctx
    assert all(1.0 < v <= c**2 for v in truth.final_s.values()), tctx
    # the capture phase outlasted the target's start and its ramp (60 s: and the outage window)
    assert truth.t_end_s - truth.t_start_s >= min_capture_s, tctx
    if covers_s is not None:  # ... or, named: it began before and ended after these sim times
        assert truth.t_start_s < covers_s[0] and truth.t_end_s > covers_s[1], (covers_s, tctx)


def _estimation_outcome(est: dict[str, Any], events: list[dict[str, Any]], b_v: float, b_a: float) -> None:
    """Acceptance 2: the estimator's errors against truth stay within b_v, b_a, or the excess is an event."""
    assert est["source"] == "sensing" and est["audited_samples"] > 100, est
    excess = [e for e in events if e.get("kind") == "estimate_error_exceeded"]
    within = est["max_vel_err_m_s"] <= b_v and est["max_acc_err_m_s2"] <= b_a
    assert within or len(excess) == est["excess_episodes"] > 0, (est, excess)
    for e in excess:
        assert e["vel_err_m_s"] > b_v or e["acc_err_m_s2"] > b_a, e


def _estimation_checked_and_reported(name: str, r: RunResult, truth: TruthCapture, mission: dict[str, Any]) -> None:
    est = r.summary["estimation"]
    cap = mission["capture"]
    _estimation_outcome(est, r.summary["events"], float(cap["b_v"]), float(cap["b_a"]))
    print(f"\nsensing {name}: settle {r.summary['settle_time_s']} s (truth {truth.settle_time_s:.1f} s), "
          f"min s {truth.min_s:.3f}, min separation {truth.min_separation_m:.2f} m, "
          f"max |v_T err| {est['max_vel_err_m_s']} m/s (p99 {est['p99_vel_err_m_s']}, {est['excess_episodes']} "
          f"excess events), max |a_T err| {est['max_acc_err_m_s2']} m/s², {sitl_rtf(r.run_dir)}")


def _sensing_was_real(r: RunResult) -> None:
    """The run really flew on degraded sensing: detections were dropped and every vehicle's sensor
    had its outage (the stub's publisher counts silent frames; the ground station coasted)."""
    per = r.summary["estimation"]["vehicles"]
    for name, v in per.items():
        st = v["stats"]
        assert st["no_detection"] > 0, (name, st)  # ~10 % dropouts arrive as valid = false
        assert st["target_accepted"] > 200, (name, st)


def test_sensing_capture_flower3(tmp_path: Path) -> None:
    """The flower on sensing alone, with bad input injected on vehicle 0's sensing topics all along:
    every bad sample is rejected and counted by reason, and the capture is unaffected."""
    name, offset = SCENARIOS["flower3"]
    # The bundled flight, shorter: GPS fix 2 s after boot and the target's start moved with it
    # (_earlier); the ring at 5 m instead of 10 m (a planar capture: the target's altitude with it, so
    # every relative vector the sensor measures is unchanged once up; less to climb and land);
    # the vehicles' 3 s outages drawn in [38, 44] s (just after the target's ramp) instead of
    # [42, 72] s (shifted), and the capture held through the ramp and them (until ~56 s, not 105 s).
    # Checked: the capture phase began while the target was at rest and ended after the last outage
    # (+ 3 s of capture after it); it starts at ~9 s, so the 43 s hold ends it after that (50 s)
    # whatever the settle time.
    base = bundled(name)
    base = _earlier({**base, "target": {**base["target"], "pos_enu_m": [0.0, 0.0, 5.0]},
                     "control": {**base["control"], "altitude_m": 5.0}}, hold_s=43.0, window_s=(51.0, 57.0))
    r, truth, mission = _fly(name, offset, tmp_path, junk_vehicle=0, base=base)
    hi = float(mission["sensing"]["random_outage_window_s"][1])
    t_ramp_end = mission["target"]["start_time_s"] + mission["target"]["ramp_s"]
    assert hi + mission["sensing"]["random_outage_s"] > t_ramp_end
    _check(r, truth, mission, min_capture_s=35.0,
           covers_s=(mission["target"]["start_time_s"], hi + mission["sensing"]["random_outage_s"] + 3.0))
    _sensing_was_real(r)
    sent = mission["_junk_sent"]
    st = r.summary["estimation"]["vehicles"]["uav0"]["stats"]
    assert sent["malformed"] > 100 and sent["flood"] >= 300, sent
    for reason in ("malformed", "wrong_version", "wrong_id", "future"):
        assert st[reason] > 0, (reason, st, sent)
    # stale junk is rejected as stale or, once newer samples were applied, as out of order
    assert st["stale"] + st["out_of_order"] + st["dropped_oldest"] + st["dropped_handover"] > 0, st
    assert st["target_accepted"] > 200, st
    _estimation_checked_and_reported(name, r, truth, mission)


@pytest.mark.soak
@pytest.mark.parametrize("scenario", ["mrs5", "mrs4", "static6", "circle6", "circle6_split"])
def test_sensing_capture_paper_scenarios(tmp_path: Path, scenario: str) -> None:
    name, offset = SCENARIOS[scenario]
    r, truth, mission = _fly(name, offset, tmp_path, speed=SOAK_SPEED)
    _check(r, truth, mission)
    _sensing_was_real(r)
    _estimation_checked_and_reported(name, r, truth, mission)


@pytest.mark.soak
@pytest.mark.parametrize("scenario", ["flower3_agents", "mrs5_agents"])
def test_sensing_capture_as_one_agent_process_per_vehicle(tmp_path: Path, scenario: str) -> None:
    """Decentralised (acceptance 3): the mission flown by one `swarmgcs agent` process per vehicle,
    each with its own vehicle, target estimate and sensed neighbours, connected only through Zenoh.

    Soak (opt-in): ~55 s of wall time for the flower at 2× (MRS 5: ~2 min at 1×). The default suite
    flies the agents in tests/test_faults_gcs.py (three agents capture; killing one fails safe only
    its vehicle) and the flower on sensing in one process above."""
    name, offset = SCENARIOS[scenario]
    # In the default suite the agents capture for 35 s (through the target's start and half its
    # ramp, not the outages: the one-process flower covers those); the soak run flies it all.
    short = scenario == "flower3_agents"
    r, truth, mission = _fly(name, offset, tmp_path, "--agents", control={"settle_hold_s": 35.0} if short else None,
                             speed=AGENTS_SPEED if short else SOAK_SPEED)
    s = r.summary
    n = int(mission["fleet"]["count"])
    assert s["agents"] == n and s["agent_exit_codes"] == {f"uav{i}": 0 for i in range(n)}, _context(r)
    _check(r, truth, mission, min_capture_s=30.0 if short else 60.0)
    for i in range(n):
        part = s["estimation"][f"uav{i}"]
        assert part["source"] == "sensing" and list(part["vehicles"]) == [f"uav{i}"], part
    print(f"\nsensing {name} as {n} agents: settle {s['settle_time_s']} s (truth {truth.settle_time_s:.1f} s), "
          f"min s {truth.min_s:.3f}, min separation {truth.min_separation_m:.2f} m, {sitl_rtf(r.run_dir)}")


def test_sensing_outage_beyond_coast_holds_then_recaptures(tmp_path: Path) -> None:
    """A 6 s sensor outage for every vehicle (coast_s = 3.5): each filter coasts, then declares the
    target lost (an event), the vehicle holds (zero velocity) until the sensor is back, re-acquires
    the target and the capture goes on with no violation."""
    base = bundled("sensing_static6")
    # GPS fix 2 s after boot (not about readiness) and the ring at 5 m (planar capture, the target
    # with it: the same relative geometry, less to climb and land): the capture starts at ~8 s of
    # sim time; the outage ~5 s after the ring has settled (~12 s); the 22 s hold ends the capture
    # at ≥ 30 s, after t1 + 5 s whatever the settle time
    t0, t1 = 17.0, 23.0
    mission = {
        **base,
        "name": "sensing_outage",
        "target": {**base["target"], "pos_enu_m": [0.0, 0.0, 5.0]},
        "fleet": {**base["fleet"], "count": 2},
        "sensing": {**base["sensing"], "random_outage_s": 0.0, "outages_s": [[t0, t1]]},
        "control": {**base["control"], "settle_hold_s": 22.0, "altitude_m": 5.0},
        "sitl": {"airframe": "f450", "speed": SPEED, "port_offset": 1400, "ready_delay_s": READY_DELAY_S},
    }
    path = write_mission(tmp_path / "outage.toml", mission)
    assert wait_ports_free(stub_ports(1400, 2), 120.0)
    with gcs_with_truth(path, tmp_path) as (ch, rec):
        r = finish_run(ch, tmp_path, FLIGHT_TIMEOUT_S)
        truth = analyse_capture(rec, 2, base["capture"]["P"], float(base["capture"]["c"]), 2, capture_end_s(r.summary))
        tracks = {i: rec.of(i) for i in range(2)}
    s = r.summary
    ctx = _context(r)
    coast = float(base["sensing"]["coast_s"])
    for i in range(2):
        lost = [e for e in s["events"] if e["kind"] == "target_lost" and e["vehicle"] == i and e["t_s"] < t1 + 1]
        assert lost and t0 + coast - 0.3 <= lost[0]["t_s"] <= t0 + coast + 0.5, (i, lost, ctx)
        back = [e for e in s["events"] if e["kind"] == "target_regained" and e["vehicle"] == i and e["t_s"] > t0]
        assert back and back[0]["t_s"] < t1 + 1.0, (i, back, ctx)
        assert s["target_lost_ticks"][f"uav{i}"] > 0, ctx
        # holding: the vehicle stopped while it had no estimate
        held = [m for m in tracks[i] if t0 + coast + 0.5 <= m.t_s <= t1 - 0.2]
        assert held and max(math.hypot(m.vel_enu_m_s[0], m.vel_enu_m_s[1]) for m in held) < 0.3, (i, held[-1:])
    assert s["captured"] and s["distancing_violations"] == 0 and r.code == 0, ctx
    assert truth.min_s > 1.0 and truth.t_start_s < t0 - 3.0 and truth.t_end_s > t1 + 5.0, f"{truth}\n{ctx}"
    print(f"\noutage {t1 - t0:.0f} s > coast {coast} s: lost at +{lost[0]['t_s'] - t0:.2f} s, held, regained; "
          f"min s {truth.min_s:.3f}")
