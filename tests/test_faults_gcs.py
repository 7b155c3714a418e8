"""Ground-station faults end to end (issue 5, acceptance 3), judged on the simulator's ground truth.

- **link cut** mid-capture (``[sitl] faults``: vehicle 1's link goes silent in both directions for
  16 s): the ground station marks it LOST and the others stay captured; the stub's truth shows the
  cut vehicle failing safe through PX4's offboard-loss failsafe (leaves OFFBOARD within
  COM_OF_LOSS_T, descends in place, lands, disarms) while the others stay in OFFBOARD; when its
  link comes back the ground station re-attaches it (seen landed and disarmed: DONE);
- **SIGKILL** of the ground station mid-capture (stub started separately): every vehicle leaves
  OFFBOARD within COM_OF_LOSS_T + a margin, none keeps flying on its last setpoint (no climb, no
  horizontal travel beyond a braking distance), all land and disarm; the crash-safe flight log is
  still readable;
- **SIGTERM** mid-capture: the ground station lands every vehicle (AUTO_LAND in truth), waits for
  the disarm, exits within 30 s, and its simulator child is gone;
- **a command that fails**: (1) a vehicle whose URL nobody answers on (no heartbeat within
  ``control.ready_timeout_s``): that vehicle FAILED with a WaitTimeout naming it, the other flies
  and lands; (2) the autopilot refuses the OFFBOARD switch (``--param COM_OF_LOSS_T=-1``: the
  stub's offboard check can never pass, like PX4's "no offboard signal"): the vehicle FAILED with
  the typed rejection in the summary and is landed and disarmed. Both end with exit status 1.

Timings are the simulator's sim time from its truth stream. The tests with a separately started
stub run it at speed 1, because a ground station without ``[sitl]`` assumes real time.
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from gcs_e2e_util import (
    SWARMGCS,
    TruthRecorder,
    bundled,
    child_pids,
    external_stub,
    finish_run,
    gcs_mission_for,
    gcs_with_truth,
    pid_alive,
    sitl_rtf,
    started,
    stub_ports,
    udp_free,
    wait_ports_free,
    write_mission,
)

from swarmgcs import schema
from swarmgcs.flightlog import read_flightlog

pytestmark = [pytest.mark.e2e, pytest.mark.network]

SPEED = float(os.environ.get("SWARMGCS_E2E_SPEED", "3"))
AGENTS_SPEED = 2.0  # one process per vehicle plus the stub: more processes than the 2 cores at 3x
COM_OF_LOSS_T_S = 1.0  # the stub's (and PX4's) default offboard-loss timeout
FAILSAFE_MARGIN_S = 1.0  # detection granularity (50 Hz commander, 20 Hz truth) and the last setpoint's age
ALTITUDE_M = 3.0  # low flights keep the fault tests short
BRAKING_M = 2.5  # horizontal travel allowed after a failsafe: braking from ring speed (≤ 2 m/s) in place
# GPS fix 2 s after boot ([sitl] ready_delay_s) instead of PX4 SITL's 11 s: every fault here comes once
# the vehicles are in the capture (the link cut's outage, timed on the sim clock, is set for this delay)
READY_DELAY_S = 2.0


def _base(name: str, n: int, **control: Any) -> dict[str, Any]:
    """The quickstart (tuned capture, circling target) cut down to n vehicles, flown low."""
    q = bundled("quickstart")
    fleet = {**q["fleet"], "count": n, "positions_enu_m": q["fleet"]["positions_enu_m"][:n]}
    return {**q, "name": name, "fleet": fleet, "control": {**q["control"], "altitude_m": ALTITUDE_M, **control}}


def _console_names(r: Any, *words: str) -> bool:
    """True if one line the operator sees (stdout or stderr) contains every word."""
    return any(all(w in line for w in words) for line in r.stdout + r.stderr)


def _flying_offboard(n: int) -> Any:
    def pred(latest: dict[int, schema.VehicleTruth]) -> bool:
        return len(latest) == n and all(v.armed and v.mode == "OFFBOARD" and not v.on_ground
                                        for v in latest.values())
    return pred


def _landed_disarmed(n: int) -> Any:
    def pred(latest: dict[int, schema.VehicleTruth]) -> bool:
        return len(latest) == n and all(v.on_ground and not v.armed for v in latest.values())
    return pred


def _all_in_capture_line(n: int) -> str:
    return r"^\[\s*[\d.]+ s\] " + " ".join(rf"uav{i}:CAPTURE" for i in range(n)) + r"\s*$"


def _failsafe_track(track: list[schema.VehicleTruth], t_from: float) -> tuple[schema.VehicleTruth,
                                                                             list[schema.VehicleTruth]]:
    """The first sample at/after ``t_from`` that is not OFFBOARD, and the samples from it on."""
    after = [m for m in track if m.t_s >= t_from]
    k = next((i for i, m in enumerate(after) if m.mode != "OFFBOARD"), None)
    assert k is not None, f"never left OFFBOARD after t={t_from:.2f} s: last {after[-1:] if after else track[-1:]}"
    return after[k], after[k:]


def _assert_failed_safe(track: list[schema.VehicleTruth], t_loss: float, what: str) -> str:
    """Offboard-loss failsafe on truth: out of OFFBOARD within COM_OF_LOSS_T + margin, down in place, disarmed.

    Returns a one-line account (printed by the tests; ``pytest -s`` shows it)."""
    first, rest = _failsafe_track(track, t_loss)
    ctx = f"{what}: failsafe sample {first}"
    assert first.t_s - t_loss <= COM_OF_LOSS_T_S + FAILSAFE_MARGIN_S, ctx
    assert first.armed, f"{ctx}: the failsafe should fly the vehicle down, not drop it"
    z0 = first.pos_enu_m[2]
    xy0 = np.asarray(first.pos_enu_m[:2])
    assert max(m.pos_enu_m[2] for m in rest) <= z0 + 0.3, f"{ctx}: climbed after the failsafe"
    travel = max(float(np.linalg.norm(np.asarray(m.pos_enu_m[:2]) - xy0)) for m in rest)
    assert travel < BRAKING_M, f"{ctx}: moved {travel:.2f} m horizontally: still flying on old setpoints?"
    assert any(m.mode == "OFFBOARD" for m in track if m.t_s < t_loss), f"{what}: was not in OFFBOARD before"
    assert rest[-1].on_ground and not rest[-1].armed, f"{what}: not landed and disarmed: {rest[-1]}"
    t_disarm = next(m.t_s for m in rest if not m.armed)
    return (f"{what}: {first.mode} {first.t_s - t_loss:.2f} s after the loss, from {z0:.1f} m; "
            f"{travel:.2f} m horizontal travel; disarmed {t_disarm - t_loss:.1f} s after the loss")


# ----------------------------------------------------------------------------------- link cut
def test_link_cut_mid_capture_others_stay_captured(tmp_path: Path) -> None:
    """Vehicle 1's link is cut mid-capture: it is LOST and fails safe; the other two stay captured;
    heard again after the cut, it is re-attached (landed, disarmed)."""
    offset, n, cut = 1550, 3, 1  # fixed offsets are distinct across the test files (pytest -n 2)
    # Sim timeline: ready at 2 s ([sitl] ready_delay_s), CAPTURE from ~10 s, contained from ~21 s;
    # the link of vehicle 1 dies at 31 s for 16 s (LOST at ~34 s, landed from 3 m and disarmed by
    # its failsafe by ~43 s, heard again at 47 s: inside the re-attach window of
    # swarmgcs/mission.py, 30 s after LOST). settle_hold_s keeps the capture phase running well
    # past the cut. The outage is timed on the sim clock: it moves with the ready delay.
    t0, t1 = 31.0, 47.0
    mission = _base("fault_linkcut", n, settle_hold_s=20.0, duration_s=120.0)
    mission["sitl"] = {"airframe": "f450", "speed": SPEED, "port_offset": offset, "ready_delay_s": READY_DELAY_S,
                       "faults": [{"vehicle": cut, "outages_s": [[t0, t1]]}]}
    path = write_mission(tmp_path / "linkcut.toml", mission)
    assert wait_ports_free(stub_ports(offset, n), 120.0)
    with gcs_with_truth(path, tmp_path) as (ch, rec):
        r = finish_run(ch, tmp_path, 240.0)
        assert rec.wait_for(lambda latest: not latest[cut].armed and latest[cut].on_ground, 10.0)
        track = rec.of(cut)
        others = {i: rec.of(i) for i in range(n) if i != cut}
    s = r.summary
    ctx = (f"exit {r.code}; {sitl_rtf(r.run_dir)}; "
           f"{ {k: (v['final_phase'], v['error']) for k, v in s['vehicles'].items()} }; "
           f"events {[e for e in s['events'] if e['kind'] != 'phase'][:10]}")
    # the ground station: the cut vehicle LOST from CAPTURE, the rest captured and landed normally
    assert s["judged_on"] == "truth", ctx
    assert any(e["kind"] == "phase" and e["vehicle"] == cut and e["from"] == "CAPTURE" and e["to"] == "LOST"
               for e in s["events"]), f"the cut did not happen mid-capture\n{ctx}"
    # heard again after the cut: re-attached, seen landed and disarmed
    assert s["vehicles"][f"uav{cut}"]["final_phase"] == "DONE" and s["vehicles"][f"uav{cut}"]["reattached"], ctx
    assert any(e["kind"] == "reattached" and e["vehicle"] == cut and e["armed"] is False for e in s["events"]), ctx
    assert s["link_losses"] == {f"uav{cut}": 1} and s["vehicles_reattached"] == 1, ctx
    assert all(s["vehicles"][f"uav{i}"]["final_phase"] == "DONE" for i in others), ctx
    assert s["vehicles_failed"] == 0, ctx
    assert s["captured"] is True and s["distancing_violations"] == 0, ctx
    assert all(1.0 < v <= s["containment_c"] ** 2 for k, v in s["final_ellipsoidal_distance"].items()
               if int(k) != cut), ctx
    assert r.code == 1 and s["success"] is False, ctx  # a vehicle lost for a while is not a success (README)
    # the truth: the cut vehicle fell back through the offboard-loss failsafe ...
    print(_assert_failed_safe(track, t0, f"uav{cut}"))
    print(f"others: captured {s['captured']}, settle {s['settle_time_s']} s, min s {s['min_ellipsoidal_distance']}, "
          f"min separation {s['min_separation_m']} m")
    assert first_non_offboard_mode(track, t0) in ("POSCTL", "AUTO_LAND", "ALTCTL"), ctx
    # ... while the others stayed in OFFBOARD through the outage
    for i, tr in others.items():
        during = [m for m in tr if t0 <= m.t_s <= t0 + 10.0]
        assert during and all(m.mode == "OFFBOARD" and m.armed for m in during), f"uav{i} left OFFBOARD\n{ctx}"


def first_non_offboard_mode(track: list[schema.VehicleTruth], t_from: float) -> str:
    return _failsafe_track(track, t_from)[0].mode


# ----------------------------------------------------------------------------------- SIGKILL
def test_sigkill_mid_capture_vehicles_fail_safe(tmp_path: Path) -> None:
    """The ground station is SIGKILLed mid-capture: every vehicle fails safe on its own and lands."""
    offset, n = 600, 3
    base = _base("fault_sigkill", n)
    stub_m = write_mission(tmp_path / "stub.toml", base, sitl={"airframe": "f450", "speed": 1.0,
                                                                "port_offset": offset})
    assert wait_ports_free(stub_ports(offset, n), 120.0)
    with external_stub(stub_m, offset, "--ready-delay", "1") as stub, \
            TruthRecorder(prefix=stub.prefix, connect=stub.zenoh_endpoint) as rec:
        gcs_m = gcs_mission_for(stub, tmp_path / "gcs.toml", base, n)
        with started([*SWARMGCS, "start", str(gcs_m), "--no-live"], cwd=tmp_path) as gcs:
            assert gcs.wait_line(_all_in_capture_line(n), 60.0), gcs.tail()
            assert rec.wait_for(_flying_offboard(n), 10.0), rec.latest()
            t_kill = max(v.t_s for v in rec.latest().values())
            gcs.kill()
            assert gcs.proc.returncode == -signal.SIGKILL
        # the vehicles are on their own now: failsafe, land, disarm (sim = wall at speed 1)
        assert rec.wait_for(lambda lt: all(v.mode != "OFFBOARD" for v in lt.values()),
                            COM_OF_LOSS_T_S + FAILSAFE_MARGIN_S + 2.0), rec.latest()
        assert rec.wait_for(_landed_disarmed(n), 40.0), rec.latest()
        for i in range(n):
            print(_assert_failed_safe(rec.of(i), t_kill, f"uav{i}"))
        assert stub.child.proc.poll() is None, "the stub must outlive a ground station it did not start"
    # the flight log of the killed run is still readable (crash-safe MCAP)
    runs = sorted((tmp_path / "runs").glob("*"))
    assert len(runs) == 1
    log = read_flightlog(runs[0] / "flight.mcap")
    assert log.get("/run/meta") and all(log.get(f"/vehicle/{i}/telemetry") for i in range(n)), sorted(log)


# ----------------------------------------------------------------------------------- SIGTERM
def test_sigterm_mid_capture_lands_and_disarms_all(tmp_path: Path) -> None:
    """SIGTERM mid-capture: every vehicle lands and disarms, the GCS exits within 30 s, its stub is gone."""
    offset, n = 1600, 3
    mission = _base("fault_sigterm", n)
    mission["sitl"] = {"airframe": "f450", "speed": SPEED, "port_offset": offset, "ready_delay_s": READY_DELAY_S}
    path = write_mission(tmp_path / "sigterm.toml", mission)
    assert wait_ports_free(stub_ports(offset, n), 120.0)
    with gcs_with_truth(path, tmp_path) as (ch, rec):
        stubs = child_pids(ch.pid)
        assert len(stubs) == 1, f"expected one simulator child, found {stubs}"
        assert ch.wait_line(_all_in_capture_line(n), 90.0), ch.tail()
        assert rec.wait_for(_flying_offboard(n), 10.0), rec.latest()
        t_term = max(v.t_s for v in rec.latest().values())
        t_wall = time.monotonic()
        ch.proc.send_signal(signal.SIGTERM)
        code = ch.wait_exit(30.0)
        assert code is not None, f"still running 30 s after SIGTERM\n{ch.tail()}"
        exit_wall_s = time.monotonic() - t_wall
        r = finish_run(ch, tmp_path, 5.0)
        latest = rec.latest()
        tracks = {i: rec.of(i) for i in range(n)}
    ctx = f"exit {r.code} after {exit_wall_s:.1f} s; {sitl_rtf(r.run_dir)}; stderr {r.stderr[-6:]}"
    assert any("SIGTERM: landing every vehicle" in line for line in r.stderr), ctx
    s = r.summary
    assert any(e["kind"] == "shutdown" and e.get("signal") == "SIGTERM" for e in s["events"]), ctx
    assert all(v["final_phase"] == "DONE" and v["error"] is None for v in s["vehicles"].values()), s["vehicles"]
    assert r.code == 1, ctx  # interrupted before the capture was held: not a success
    print(f"SIGTERM: exit {r.code} after {exit_wall_s:.1f} s wall")
    # truth: every vehicle flew AUTO_LAND after the signal and ended on the ground, disarmed
    assert _landed_disarmed(n)(latest), latest
    for i, tr in tracks.items():
        modes = {m.mode for m in tr if m.t_s > t_term}
        assert "AUTO_LAND" in modes, f"uav{i} modes after SIGTERM: {modes}"
    # the simulator child is gone with its ground station, and its ports are free again
    assert not pid_alive(stubs[0]), f"simulator child {stubs[0]} outlived the ground station"
    assert all(udp_free(p) for p in stub_ports(offset, n))


# ----------------------------------------------------------------------------- failed commands
def _run_against(name: str, stub_args: list[str], urls: Any, tmp_path: Path, offset: int, n_stub: int, n: int,
                 **control: Any) -> tuple[Any, dict[int, list[schema.VehicleTruth]]]:
    base = _base(name, n, **control)
    stub_base = _base(name, n_stub)
    stub_m = write_mission(tmp_path / "stub.toml", stub_base, sitl={"airframe": "f450", "speed": 1.0,
                                                                     "port_offset": offset})
    assert wait_ports_free(stub_ports(offset, n_stub), 120.0)
    with external_stub(stub_m, offset, "--ready-delay", "1", *stub_args) as stub, \
            TruthRecorder(prefix=stub.prefix, connect=stub.zenoh_endpoint) as rec:
        gcs_m = gcs_mission_for(stub, tmp_path / "gcs.toml", base, n, urls=urls(stub) if urls else None)
        with started([*SWARMGCS, "start", str(gcs_m), "--no-live", "--duration", "3"], cwd=tmp_path) as gcs:
            r = finish_run(gcs, tmp_path, 120.0)
        rec.wait_for(_landed_disarmed(n_stub), 5.0)
        return r, {i: rec.of(i) for i in range(n_stub)}


def test_vehicle_nobody_answers_for_fails_alone(tmp_path: Path) -> None:
    """uav1's URL is a port nothing sends to: uav1 FAILED (no heartbeat, named), uav0 flies and lands; exit 1."""
    offset = 800
    dead_port = 14540 + offset + 7  # the stub has 1 vehicle: nothing ever sends to this port

    def urls(stub: Any) -> list[dict[str, Any]]:
        return [{"url": f"udpin://127.0.0.1:{14540 + offset}", "sysid": 1},
                {"url": f"udpin://127.0.0.1:{dead_port}", "sysid": 2}]

    # ready_timeout_s bounds uav1's wait (and, at half of it, the take-off gate's wait for uav1's position)
    r, truth = _run_against("fault_nolink", [], urls, tmp_path, offset, n_stub=1, n=2, ready_timeout_s=4.0)
    s = r.summary
    ctx = f"exit {r.code}; {s['vehicles']}; stdout {r.stdout}; stderr {r.stderr[-6:]}"
    v1 = s["vehicles"]["uav1"]
    assert v1["final_phase"] == "FAILED", ctx
    assert v1["error"] and "WaitTimeout" in v1["error"] and "sysid 2" in v1["error"], ctx
    assert str(dead_port) in v1["error"], ctx  # the message names the connection that stayed silent
    assert s["vehicles"]["uav0"]["final_phase"] == "DONE" and s["vehicles"]["uav0"]["error"] is None, ctx
    assert s["vehicles_failed"] == 1 and s["success"] is False, ctx
    assert r.code == 1, ctx
    assert any("failed 1" in line for line in r.stdout), ctx
    assert truth[0] and truth[0][-1].on_ground and not truth[0][-1].armed, truth[0][-1:]
    assert any(m.mode == "OFFBOARD" for m in truth[0]), "uav0 should have flown its capture"
    # the operator is told why, on the console (not only in gcs.log / summary.json)
    assert _console_names(r, "uav1", "no heartbeat"), f"no console line says why uav1 failed\n{ctx}"


def test_offboard_switch_rejected_is_failed_and_landed(tmp_path: Path) -> None:
    """The autopilot rejects DO_SET_MODE(OFFBOARD): the vehicle FAILED with the typed rejection, landed, exit 1."""
    offset, n = 900, 2
    r, truth = _run_against("fault_rejected", ["--param", "COM_OF_LOSS_T=-1"], None, tmp_path, offset,
                            n_stub=n, n=n)
    s = r.summary
    ctx = f"exit {r.code}; {s['vehicles']}; stdout {r.stdout}; stderr {r.stderr[-6:]}"
    for i in range(n):
        v = s["vehicles"][f"uav{i}"]
        assert v["final_phase"] == "FAILED", ctx
        assert v["error"] and "DO_SET_MODE" in v["error"] and "TEMPORARILY_REJECTED" in v["error"], ctx
        assert any(e["kind"] == "error" and e["vehicle"] == i and e["phase"] == "OFFBOARD" for e in s["events"]), ctx
        # the truth: it took off, never flew OFFBOARD, and was brought down and disarmed
        tr = truth[i]
        assert max(m.pos_enu_m[2] for m in tr) > 0.8 * ALTITUDE_M, f"uav{i} never took off"
        assert all(m.mode != "OFFBOARD" for m in tr), f"uav{i} flew OFFBOARD although it was refused"
        assert any(m.mode == "AUTO_LAND" for m in tr), f"uav{i} was not landed by the ground station"
        assert tr[-1].on_ground and not tr[-1].armed, tr[-1]
    assert s["vehicles_failed"] == n and s["success"] is False, ctx
    assert r.code == 1, ctx
    # the operator is told why, on the console (not only in gcs.log / summary.json)
    assert _console_names(r, "uav0", "TEMPORARILY_REJECTED"), f"no console line says why uav0 failed\n{ctx}"


# ------------------------------------------------------------------ a shared port under load
def test_shared_port_keeps_every_heartbeat_of_a_burst_while_the_loop_is_busy() -> None:
    """91 vehicles on one UDP port (PX4 puts every instance > 9 on 14549): a 0.4 s burst of their
    telemetry (~2000 datagrams, what 91 vehicles at ~60 msg/s send while a control tick or a GC
    pause holds the event loop) must not lose their heartbeats.

    With asyncio's default datagram endpoint the socket keeps its default receive buffer (212 kB,
    ~280 small datagrams on Linux): the rest of the burst is dropped by the kernel, and in
    ``swarmgcs start`` with 100 vehicles this is how 72 of the 91 vehicles on 14549 were declared
    LOST (benchmarks/gcs_scale.py --n 100 --sides start).
    """
    from pymavlink.dialects.v20 import common as mav

    from swarmgcs.mavlink import MavlinkConnection

    n_shared, per_vehicle = 91, 22
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    burst: list[bytes] = []
    for k in range(per_vehicle):
        for sid in range(10, 10 + n_shared):
            enc = mav.MAVLink(None, sid, 1)
            if k == sid % per_vehicle:  # each vehicle's heartbeat somewhere in the burst
                msg = mav.MAVLink_heartbeat_message(2, 12, 29, 0x03040000, 3, 3)
            else:
                msg = mav.MAVLink_local_position_ned_message(k * 20, 1.0, 2.0, -3.0, 0.1, 0.2, 0.0)
            burst.append(msg.pack(enc))

    async def run() -> int:
        async with MavlinkConnection(f"udpin://127.0.0.1:{port}", heartbeat_hz=0.0) as conn:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
                for data in burst:  # sent while this coroutine holds the loop: nothing is read yet
                    tx.sendto(data, ("127.0.0.1", port))
            # The loop is free again: every heartbeat the kernel kept is parsed within a bounded wait.
            async def heard(sid: int) -> bool:
                try:
                    await conn.wait_vehicle(sid, timeout_s=3.0)
                except Exception:
                    return False
                return True

            seen = sum(await asyncio.gather(*(heard(sid) for sid in range(10, 10 + n_shared))))
            return seen

    seen = asyncio.run(run())
    lost = n_shared - seen
    assert lost == 0, f"heartbeats of {lost} of {n_shared} vehicles lost in a {len(burst)}-datagram burst"


# ------------------------------------------------------------------------------ agent killed
def test_killing_one_agent_process_fails_safe_only_its_vehicle(tmp_path: Path) -> None:
    """`swarmgcs start --agents` (one process per vehicle, neighbours from the agents' shared state):
    SIGKILL of vehicle 1's agent mid-capture makes only vehicle 1 fail safe; the other agents keep
    their vehicles in OFFBOARD and captured, and the launcher reports the dead agent."""
    offset, n, victim = 1450, 3, 1
    # the others' capture must go on >= 10 s past the kill (5 s after all are in OFFBOARD): settle + hold
    mission = _base("fault_agentkill", n, settle_hold_s=10.0, duration_s=60.0)
    mission["sitl"] = {"airframe": "f450", "speed": AGENTS_SPEED, "port_offset": offset, "ready_delay_s": READY_DELAY_S}
    path = write_mission(tmp_path / "agentkill.toml", mission)
    assert wait_ports_free(stub_ports(offset, n), 120.0)
    with gcs_with_truth(path, tmp_path, "--agents") as (ch, rec):
        assert rec.wait_for(_flying_offboard(n), 90.0), f"{rec.latest()}\n{ch.tail()}"
        t_all = max(v.t_s for v in rec.latest().values())
        assert rec.wait_for(lambda lt: min(v.t_s for v in lt.values()) > t_all + 5.0, 15.0)
        agents = {}
        for pid in child_pids(ch.pid):
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                argv = fh.read().split(b"\0")
            if b"agent" in argv:
                agents[int(argv[argv.index(b"--id") + 1])] = pid
        assert sorted(agents) == list(range(n)), agents
        t_kill = max(v.t_s for v in rec.latest().values())
        os.kill(agents[victim], signal.SIGKILL)
        r = finish_run(ch, tmp_path, 240.0)
        assert rec.wait_for(lambda lt: not lt[victim].armed and lt[victim].on_ground, 20.0), rec.latest()
        tracks = {i: rec.of(i) for i in range(n)}
    s = r.summary
    ctx = f"exit {r.code}; {sitl_rtf(r.run_dir)}; {s.get('agent_exit_codes')}; stderr {r.stderr[-6:]}"
    assert s["agent_exit_codes"][f"uav{victim}"] == -signal.SIGKILL, ctx
    assert all(s["agent_exit_codes"][f"uav{i}"] == 0 for i in range(n) if i != victim), ctx
    assert s["agents_without_summary"] == [victim] and s["success"] is False and r.code == 1, ctx
    # the killed agent's vehicle: PX4's offboard-loss failsafe, down in place, disarmed
    print(_assert_failed_safe(tracks[victim], t_kill, f"uav{victim}"))
    # the others: still in OFFBOARD for the next 10 s, their own verdicts captured with no violation
    for i in range(n):
        if i == victim:
            continue
        during = [m for m in tracks[i] if t_kill <= m.t_s <= t_kill + 10.0]
        assert during and all(m.mode == "OFFBOARD" and m.armed for m in during), f"uav{i} left OFFBOARD\n{ctx}"
        assert s["vehicles"][f"uav{i}"]["final_phase"] == "DONE", ctx
    assert s["distancing_violations"] == 0, ctx
    assert all(1.0 < v <= float(mission["capture"]["c"]) ** 2
               for k, v in s["final_ellipsoidal_distance"].items()), ctx


# ------------------------------------------------------------------------- console gone, SIGHUP
def test_console_gone_then_sighup_still_lands_every_vehicle(tmp_path: Path) -> None:
    """The operator's terminal goes away mid-capture (its pipes close, then SIGHUP, as when an SSH
    session drops): writing to the console must not break anything; the SIGHUP lands every vehicle
    like SIGTERM and the ground station exits."""
    import re
    import subprocess

    from gcs_e2e_util import stub_zenoh_from_ready

    offset, n = 1500, 2
    mission = _base("fault_sighup", n)
    mission["sitl"] = {"airframe": "f450", "speed": SPEED, "port_offset": offset, "ready_delay_s": READY_DELAY_S}
    path = write_mission(tmp_path / "sighup.toml", mission)
    assert wait_ports_free(stub_ports(offset, n), 120.0)
    proc = subprocess.Popen([*SWARMGCS, "start", str(path), "--no-live"], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True, start_new_session=True)
    try:
        assert proc.stderr is not None and proc.stdout is not None
        ready = None
        for line in proc.stderr:  # bounded: the ground station reports its simulator within seconds
            m = re.search(r"simulator up \((.*)\)\s*$", line)
            if m:
                ready = m.group(1)
                break
        assert ready is not None
        zp = stub_zenoh_from_ready(ready)
        assert zp is not None
        with TruthRecorder(prefix=zp[1], connect=zp[0]) as rec:
            assert rec.wait_for(_flying_offboard(n), 90.0), rec.latest()
            proc.stdout.close()  # the terminal is gone: every later write gets EPIPE
            proc.stderr.close()  # (the SIGHUP handler's own message is then the first write to fail)
            t_hup = max(v.t_s for v in rec.latest().values())
            proc.send_signal(signal.SIGHUP)
            code = proc.wait(timeout=45.0)
            assert rec.wait_for(_landed_disarmed(n), 10.0), rec.latest()
            tracks = {i: rec.of(i) for i in range(n)}
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10.0)
    runs = sorted((tmp_path / "runs").glob("*"))
    summary = (runs[-1] / "summary.json").read_text()
    assert '"signal": "SIGHUP"' in summary, summary[-2000:]
    assert "Traceback" not in (runs[-1] / "gcs.log").read_text()
    assert code == 1  # interrupted before the capture was held: not a success, but a clean exit
    for i, tr in tracks.items():
        modes = {m.mode for m in tr if m.t_s > t_hup}
        assert "AUTO_LAND" in modes, f"uav{i} modes after SIGHUP: {modes}"
    print(f"SIGHUP with the console gone: exit {code}, every vehicle AUTO_LAND and disarmed")
