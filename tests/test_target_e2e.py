"""Target sources and the preflight, flown end to end against a separately started sitl-stub.

1. ``swarmgcs start`` of config/missions/px4_sitl.toml (no [sitl]: PX4's ports, target source
   "mission"; only its settle hold shortened) against ``sitl-stub`` started on its own, as PX4 SITL
   instances would be: captured,
   0 violations on truth (the stub's vehicle truth on Zenoh); the target the ground station runs is
   heard on Zenoh by an outside subscriber (what a dashboard or an agent sees).
2. Target source "mavlink": the stub flies the mission's target as MAVLink system 200
   (``--target-vehicle``); captured, 0 violations on the stub's truth.
3. No target and a vehicle that never gets GPS (``--ready-delay 1:never``) and one that is not
   there at all: every vehicle stays on the ground, one console line names the source, key and
   endpoint, each vehicle's missing piece is shown, exit 1.

Run under the flight lock: ``flock /tmp/swarmgcs-e2e.lock pytest -q tests/test_target_e2e.py``.
"""

from __future__ import annotations

import socket
from pathlib import Path
from typing import Any

import pytest
from gcs_e2e_util import (
    SITL_STUB,
    TruthRecorder,
    bundled,
    external_stub,
    free_tcp_port,
    gcs_mission_for,
    run_gcs,
    started,
    stub_ports,
    wait_ports_free,
    write_mission,
)

pytestmark = pytest.mark.e2e

N = 4
HOMES = [[3.0 * i, 0.0, 0.0] for i in range(N)]
# The separately started stubs fly in real time: their vehicles get GPS 1 s after boot, not PX4
# SITL's 11 s (what is judged starts once they are ready)
READY = ("--ready-delay", "1")
# ... and the capture ends once held 4 s, not the bundled missions' 10 s (tests/README.md "Short
# flights"): these flights fly in real time, every sim second is a wall second
SETTLE_HOLD_S = 4.0


def _tcp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _assert_captured(summary: dict[str, Any]) -> None:
    assert summary["judged_on"] == "truth", summary["judged_on"]
    assert summary["captured"] is True, {k: summary.get(k) for k in ("captured", "settle_time_s", "events")}
    assert summary["distancing_violations"] == 0
    assert summary["flight"]["judged_on"] == "truth" and summary["flight"]["distancing_violations"] == 0
    assert summary["vehicles_lost"] == 0 and summary["vehicles_failed"] == 0


def test_px4_sitl_mission_target_flies_a_separate_stub(tmp_path: Path) -> None:
    if not wait_ports_free(stub_ports(0, N), 30.0) or not _tcp_free(7447):
        pytest.skip("PX4's ports (14540.., 14550) or Zenoh's 7447 are taken on this machine")
    argv = [*SITL_STUB, "--vehicles", str(N), "--zenoh-listen", "tcp/127.0.0.1:7447",
            "--zenoh-prefix", "swarm/px4_sitl", *READY]
    with started(argv) as stub:
        assert stub.wait_line(r"^sitl-stub ready", 30.0, stream="out") is not None, stub.tail()
        with TruthRecorder(prefix="swarm/px4_sitl", connect="tcp/127.0.0.1:7447") as rec:
            # the bundled file as it ships, but for the length of the hold that ends the capture
            mission = write_mission(tmp_path / "px4_sitl.toml", bundled("px4_sitl"),
                                    control={"settle_hold_s": SETTLE_HOLD_S})
            res = run_gcs(mission, tmp_path, 400.0)
            heard = list(rec.target)
    err = "\n".join(res.stderr)
    assert res.code == 0, err[-3000:]
    s = res.summary
    assert s["target_source"] == "mission"
    _assert_captured(s)
    assert 'target: source "mission" (circle, clock from the start of the capture phase), published on ' \
           "swarm/px4_sitl/target/truth" in err
    for i, (e, n, _) in enumerate(HOMES):  # the mapped homes, before take-off
        assert f"uav{i} home in the mission frame (E, N, U) = ({e:.1f}, {n:.1f}," in err
    assert heard and {t.sender for t in heard} == {"swarmgcs"}  # a dashboard on Zenoh sees the target
    moving = [t for t in heard if abs(t.vel_enu_m_s[0]) + abs(t.vel_enu_m_s[1]) > 1.0]
    assert moving, "the published target never moved (its clock starts with the capture phase)"


def test_mavlink_target_vehicle_end_to_end(tmp_path: Path) -> None:
    off = 230
    if not wait_ports_free([*stub_ports(off, N), 14560 + off], 30.0):
        pytest.skip("the stub's ports are taken on this machine")
    base = bundled("px4_sitl")
    stub_mission = tmp_path / "stub.toml"
    write_mission(stub_mission, base, fleet={"positions_enu_m": HOMES}, zenoh={"connect": []})
    with external_stub(stub_mission, off, "--target-vehicle", "200", *READY) as stub:
        mission = gcs_mission_for(stub, tmp_path / "gcs.toml", base, N, fleet={"positions_enu_m": HOMES},
                                  target={"source": "mavlink", "url": f"udpin://127.0.0.1:{14560 + off}",
                                          "sysid": 200, "clock": "capture"},
                                  control={"settle_hold_s": SETTLE_HOLD_S, "altitude_m": 3.0})
        res = run_gcs(mission, tmp_path, 400.0)
    err = "\n".join(res.stderr)
    assert res.code == 0, err[-3000:]
    s = res.summary
    assert s["target_source"] == "mavlink"
    _assert_captured(s)
    assert s["target"]["accepted"]["GLOBAL_POSITION_INT"] > 100 and not s["target"]["rejected"]
    assert f'target: source "mavlink", sysid 200 GLOBAL_POSITION_INT / LOCAL_POSITION_NED on udpin://127.0.0.1:' \
           f"{14560 + off}" in err


def test_no_target_and_a_vehicle_without_gps_stay_on_the_ground(tmp_path: Path) -> None:
    off = 260
    if not wait_ports_free(stub_ports(off, 3), 30.0):
        pytest.skip("the stub's ports are taken on this machine")
    zp = f"tcp/127.0.0.1:{free_tcp_port()}"
    argv = [*SITL_STUB, "--vehicles", "2", "--port-offset", str(off), "--zenoh-listen", zp,
            "--zenoh-prefix", "swarm/notarget", *READY, "--ready-delay", "1:never"]
    base = {**bundled("px4_sitl"), "name": "notarget"}
    with started(argv) as stub:
        assert stub.wait_line(r"^sitl-stub ready", 30.0, stream="out") is not None, stub.tail()
        urls = [{"url": f"udpin://127.0.0.1:{14540 + off + i}", "sysid": i + 1} for i in range(3)]
        mission = write_mission(tmp_path / "notarget.toml", base, vehicles=urls,
                                fleet={"count": 3, "positions_enu_m": HOMES[:3]},
                                target={"source": "zenoh", "clock": "capture"}, zenoh={"connect": [zp]})
        with TruthRecorder(prefix="swarm/notarget", connect=zp) as rec:
            res = run_gcs(mission, tmp_path, 200.0)
            truth = list(rec.vehicles)
    err = "\n".join(res.stderr)
    assert res.code == 1, err[-3000:]
    refusal = [line for line in res.stderr if "not arming" in line]
    assert len(refusal) == 1, err[-3000:]
    assert ('no target: source "zenoh", key swarm/notarget/target/truth (connect ' + zp) in refusal[0]
    assert "nothing received" in refusal[0]
    assert f"uav2 waiting: no heartbeat from sysid 3 on udpin://127.0.0.1:{14542 + off}" in err
    never = [line for line in res.stderr if line.startswith("swarmgcs: uav1 waiting: heartbeat but no position")]
    assert never and "no EKF origin" in never[0] and "SYS_STATUS" in never[0], err[-3000:]
    assert truth and not any(t.armed or not t.on_ground for t in truth)  # nobody left the ground
    assert res.summary["no_target"] is not None and res.summary["captured"] is False


def test_stub_target_vehicle_flies_the_missions_path(tmp_path: Path) -> None:
    """``sitl-stub --target-vehicle 200``: what the ground station's MAVLink source hears is the
    stub's own target truth on Zenoh (same path, same clock), within a few centimetres."""
    import asyncio

    import numpy as np

    from swarmgcs.config import load_mission
    from swarmgcs.target_mavlink import MavlinkTarget

    off = 290
    if not wait_ports_free([*stub_ports(off, 1), 14560 + off], 30.0):
        pytest.skip("the stub's ports are taken on this machine")
    stub_mission = write_mission(tmp_path / "stub.toml", bundled("px4_sitl"), zenoh={"connect": []},
                                 fleet={"count": 1, "positions_enu_m": HOMES[:1]}, vehicles=[
                                     {"url": f"udpin://127.0.0.1:{14540 + off}", "sysid": 1}])
    gcs = write_mission(tmp_path / "gcs.toml", bundled("px4_sitl"), zenoh={"connect": []},
                        fleet={"count": 1, "positions_enu_m": HOMES[:1]},
                        vehicles=[{"url": f"udpin://127.0.0.1:{14540 + off}", "sysid": 1}],
                        target={"source": "mavlink", "url": f"udpin://127.0.0.1:{14560 + off}", "sysid": 200})
    mission = load_mission(gcs)

    async def hear(rec: TruthRecorder) -> tuple[np.ndarray, np.ndarray]:
        async with MavlinkTarget(mission) as src:
            task = asyncio.create_task(src.run())
            try:
                for _ in range(250):  # up to 5 s for 3 s of samples (polling the counters, bounded)
                    if src.accepted["GLOBAL_POSITION_INT"] >= 60:
                        break
                    await asyncio.sleep(0.02)
                est = src.now()
                truth = rec.target[-1]
            finally:
                task.cancel()
        assert est is not None and not src.rejected, src.summary()
        return est[0], np.asarray(truth.pos_enu_m)

    with (external_stub(stub_mission, off, "--target-vehicle", "200") as stub,
          TruthRecorder(prefix=stub.prefix, connect=stub.zenoh_endpoint) as rec):
        heard, truth = asyncio.run(hear(rec))
    # 1.5 m/s target, truth and MAVLink sampled up to ~0.1 s apart
    assert float(np.linalg.norm(heard - truth)) < 0.5, (heard, truth)
