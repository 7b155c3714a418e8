"""sitl_stub link faults (loss, delay, outage windows) and the CLI's handling of bad arguments."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import pytest
from stub_util import MavClient, free_port_offset, run_stub

from sitl_stub.cli import build_config, main, parse_link_fault

SPEED = 2.0


def _sim_span_s(msgs: list) -> float:  # type: ignore[type-arg]
    return (msgs[-1].time_boot_ms - msgs[0].time_boot_ms) / 1000.0


def _recent_frac(c: MavClient, sysid: int, hz: float, wall_s: float) -> float:
    """Fraction of the expected ATTITUDE messages in the newest 2 sim seconds received (backlog ignored)."""
    msgs = c.collect_msgs(wall_s, "ATTITUDE", sysid)
    t_end = msgs[-1].time_boot_ms
    recent = [m for m in msgs if m.time_boot_ms > t_end - 2000]
    return len(recent) / (_sim_span_s(recent) * hz)


def _rtt_s(c: MavClient, sysid: int, n: int, wait_s: float = 1.0) -> list[float]:
    """Round trips of n unknown commands (distinct ids, so a late ACK is never taken for the next one)."""
    out = []
    for j in range(n):
        t0 = time.monotonic()
        acks = c.command(sysid, 31000 + j, wait_s=wait_s)
        if acks:
            out.append(time.monotonic() - t0)
    return out


@pytest.mark.network
def test_link_faults_loss_delay_outage() -> None:
    k = free_port_offset(3)
    clients = [MavClient(14540 + k + i) for i in range(3)]
    args = ["--vehicles", "3", "--ready-delay", "0", "--speed", str(SPEED), "--no-gcs-link", "--seed", "1",
            "--link-fault", "0:loss=30", "--link-fault", "1:delay_ms=300", "--link-fault", "2:outage=4-7"]
    try:
        with run_stub(args, n_vehicles=3, port_offset=k) as sp:
            for i, c in enumerate(clients):
                assert c.wait_type("HEARTBEAT", 3, i + 1) is not None
            # outage 4-7 s sim: nothing stamped inside the window arrives, before and after do
            deadline = time.monotonic() + 10
            stamps: list[int] = []
            while time.monotonic() < deadline and (not stamps or stamps[-1] < 8500):
                stamps += [m.time_boot_ms for m in clients[2].collect_msgs(0.2, "ATTITUDE", 3)]
            assert stamps and stamps[-1] >= 8500
            inside = [t for t in stamps if 4050 <= t < 6950]
            assert not inside, inside[:5]
            assert any(t < 4000 for t in stamps) and any(t >= 7000 for t in stamps)
            # loss 30 % (both directions): ~70 % of the telemetry, ~49 % of command round trips
            frac = _recent_frac(clients[0], 1, 100.0, 2.0)
            assert 0.6 < frac < 0.8, frac
            ok = len(_rtt_s(clients[0], 1, 30, wait_s=0.3)) / 30
            assert 0.2 < ok < 0.8, ok
            # delay 300 ms sim each way (150 ms wall at 2x): full rate, round trip >= 0.3 s wall
            clients[1].collect(0.3)  # drain the backlog so it does not add to the round trips
            assert _recent_frac(clients[1], 2, 100.0, 2.0) > 0.9
            rtt = _rtt_s(clients[1], 2, 3, wait_s=2.0)
            assert len(rtt) >= 2 and all(r > 0.28 for r in rtt), rtt
            clients[2].collect(0.3)
            rtt_ok = _rtt_s(clients[2], 3, 3)
            assert len(rtt_ok) == 3 and min(rtt_ok) < 0.1, rtt_ok
            # commands during an outage get no answer, after it they do (checked by the stub still answering)
            assert clients[2].ack_result(3, 31000) == 3
        assert sp.proc.returncode == 0  # SIGTERM: clean stop
    finally:
        for c in clients:
            c.close()


def test_link_fault_spec_parsing() -> None:
    f = parse_link_fault("1-2:loss=12.5,delay_ms=40,outage=3-5+8-9", 4)
    assert set(f) == {1, 2}
    assert f[1].loss_pct == 12.5 and f[1].delay_s == pytest.approx(0.04)
    assert f[1].outages_s == ((3.0, 5.0), (8.0, 9.0))
    assert set(parse_link_fault("*:loss=1", 3)) == {0, 1, 2}


def test_faults_and_settings_from_mission(tmp_path: Path) -> None:
    mission = tmp_path / "m.toml"
    mission.write_text(
        'name = "faulty"\n'
        "[origin]\nlat_deg = 47.0\nlon_deg = 8.0\nalt_m = 400.0\n"
        "[fleet]\ncount = 2\npositions_enu_m = [[0.0, 0.0, 0.0], [4.0, 0.0, 0.0]]\n"
        "[target]\nkind = 'static'\npos_enu_m = [0.0, 20.0, 5.0]\n"
        '[sitl]\nairframe = "crazyflie2"\nspeed = 3.0\nport_offset = 100\n'
        "faults = [{vehicle = 1, loss_pct = 10.0, delay_ms = 20.0, outages_s = [[1.0, 2.0]]}]\n"
        '[zenoh]\nprefix = "swarm"\nlisten = ["tcp/127.0.0.1:7999"]\n'
    )
    cfg, _ = build_config(["--mission", str(mission)])
    assert cfg.vehicles == 2 and cfg.airframe == "crazyflie2" and cfg.speed == 3.0  # type: ignore[attr-defined]
    assert cfg.port_offset == 100 and cfg.origin.lat_deg == 47.0  # type: ignore[attr-defined]
    f = cfg.faults[1]  # type: ignore[attr-defined]
    assert (f.loss_pct, f.delay_s, f.outages_s) == (10.0, 0.02, ((1.0, 2.0),))
    assert cfg.zenoh_prefix == "swarm/faulty" and cfg.zenoh_listen == ("tcp/127.0.0.1:7999",)  # type: ignore[attr-defined]
    # the command line wins over the mission
    cfg, _ = build_config(["--mission", str(mission), "--speed", "1.5", "--link-fault", "0:loss=5"])
    assert cfg.speed == 1.5 and cfg.faults[0].loss_pct == 5.0  # type: ignore[attr-defined]
    assert cfg.ready_delay_s == 11.0  # type: ignore[attr-defined]  # PX4 SITL's, without [sitl] ready_delay_s


def test_ready_delay_from_mission_unless_the_command_line_says(tmp_path: Path) -> None:
    """``[sitl] ready_delay_s`` sets every vehicle's boot-to-GPS-fix time; ``--ready-delay S`` wins,
    ``--ready-delay VEH:S`` sets that vehicle's only."""
    mission = tmp_path / "m.toml"
    mission.write_text(
        'name = "quick"\n'
        "[fleet]\ncount = 2\npositions_enu_m = [[0.0, 0.0, 0.0], [4.0, 0.0, 0.0]]\n"
        "[target]\nkind = 'static'\npos_enu_m = [0.0, 20.0, 5.0]\n"
        "[sitl]\nready_delay_s = 2.0\n"
    )
    cfg, _ = build_config(["--mission", str(mission)])
    assert (cfg.ready_delay_s, cfg.ready_delay_by_vehicle_s) == (2.0, {})  # type: ignore[attr-defined]
    cfg, _ = build_config(["--mission", str(mission), "--ready-delay", "1:never"])
    assert (cfg.ready_delay_s, cfg.ready_delay_by_vehicle_s) == (2.0, {1: math.inf})  # type: ignore[attr-defined]
    cfg, _ = build_config(["--mission", str(mission), "--ready-delay", "5"])
    assert cfg.ready_delay_s == 5.0  # type: ignore[attr-defined]


@pytest.mark.parametrize("argv, needle", [
    (["--vehicles", "0"], "--vehicles"),
    (["--speed", "-1"], "--speed"),
    (["--signing-key", "abc"], "64 hex"),
    (["--link-fault", "9:loss=5"], "out of range"),
    (["--link-fault", "0:loss=500"], "bad value"),
    (["--zenoh-listen", "not-an-endpoint"], "Zenoh endpoint"),
    (["--airframe", "no_such_frame"], "not found"),
    (["--mission", "/nonexistent/m.toml"], "no such mission"),
    (["--param", "NOPE=1"], "unknown"),
    (["--vehicles", "two"], "invalid int"),
], ids=["zero-vehicles", "neg-speed", "bad-key", "fault-index", "fault-value", "zenoh-ep", "airframe",
        "mission", "param", "not-int"])
def test_cli_bad_args_exit_2(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err, err


def test_cli_bad_args_process() -> None:
    r = subprocess.run([sys.executable, "-m", "sitl_stub.cli", "--vehicles", "0"], check=False, capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 2 and "sitl-stub: error: --vehicles" in r.stderr and "Traceback" not in r.stderr
