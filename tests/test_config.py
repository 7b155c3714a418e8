"""Mission files are validated at load: errors name the file and the key path, exit status 2."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from swarmgcs.config import (
    ConfigError,
    bundled_mission_dir,
    check_flight,
    load_mission,
    mission_from_dict,
    spawn_positions_enu_m,
    takeoff_gate_error,
    vehicle_urls,
)

MISSIONS = sorted(bundled_mission_dir().glob("*.toml"))

GOOD = """
name = "t"
[capture]
P = [[0.0625, 0.0, 0.0], [0.0, 0.111111, 0.0], [0.0, 0.0, 0.25]]
c = 1.5
[target]
pos_enu_m = [0.0, 0.0, 5.0]
[fleet]
count = 3
"""


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "swarmgcs", *args], capture_output=True, text=True, timeout=120, check=False
    )


@pytest.mark.parametrize("path", MISSIONS, ids=[p.stem for p in MISSIONS])
def test_bundled_missions_load(path: Path) -> None:
    m = load_mission(path)
    assert m.name == path.stem
    pos = spawn_positions_enu_m(m)
    assert pos.shape == (m.fleet.count, 3)


BAD = [
    ("unknown_key", GOOD + "[capture.repulsion]\nsigmaa = 1.0\n", "capture.repulsion.sigmaa: unknown key"),
    ("unknown_top", GOOD + "[capturee]\nalpha = 1.0\n", "capturee: unknown key"),
    ("wrong_type", GOOD.replace("c = 1.5", 'c = "1.5"'), "capture.c"),
    ("non_spd", GOOD.replace("0.25]]", "-0.25]]"), "P must be positive definite"),
    ("non_symmetric", GOOD.replace("[0.0, 0.111111, 0.0]", "[0.1, 0.111111, 0.0]"), "P must be symmetric"),
    ("P_shape", GOOD.replace("[0.0, 0.0, 0.25]]", "[0.0, 0.0, 0.25], [1.0, 1.0, 1.0]]"), "3x3"),
    ("c_le_1", GOOD.replace("c = 1.5", "c = 1.0"), "capture.c: Input should be greater than 1"),
    ("alpha_le_0", GOOD + "", "capture.alpha"),
    ("neg_bound", GOOD.replace("c = 1.5", "c = 1.5\nb_v = -0.1"), "capture.b_v"),
    ("rate_le_0", GOOD + "[control]\nrate_hz = 0\n", "control.rate_hz"),
    ("bad_url", GOOD + '[[vehicles]]\nurl = "udpin://:14540"\n' * 3, "vehicles[0].url"),
    (
        "bad_url_2",
        GOOD + '[[vehicles]]\nurl = "udpin://0.0.0.0:14540"\n' * 2 + '[[vehicles]]\nurl = "http://x:1"\n',
        "vehicles[2].url",
    ),
    ("nan", GOOD.replace("c = 1.5", "c = nan"), "capture.c"),
    ("syntax", GOOD + "[capture\n", "TOML syntax error"),
]
BAD[7] = ("alpha_le_0", GOOD.replace("c = 1.5", "c = 1.5\nalpha = -1.0"), "capture.alpha")


@pytest.mark.parametrize(("case", "text", "expect"), BAD, ids=[b[0] for b in BAD])
def test_bad_mission_message_names_key(tmp_path: Path, case: str, text: str, expect: str) -> None:
    f = tmp_path / f"{case}.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_mission(f)
    msg = str(info.value)
    assert str(f) in msg
    assert expect in msg, msg


def test_syntax_error_names_line(tmp_path: Path) -> None:
    f = tmp_path / "syn.toml"
    f.write_text('name = "x"\n\n[capture]\nalpha = = 3\n')
    with pytest.raises(ConfigError, match=r"line 4"):
        load_mission(f)


def test_missing_file() -> None:
    with pytest.raises(ConfigError, match="no such mission file"):
        load_mission("/nonexistent/mission.toml")


def test_bundled_name_resolves() -> None:
    assert load_mission("paper_matlab_static").name == "paper_matlab_static"


def test_vehicle_urls_from_sitl_and_explicit(tmp_path: Path) -> None:
    f = tmp_path / "a.toml"
    f.write_text(GOOD + "[sitl]\nport_offset = 10\n")
    assert vehicle_urls(load_mission(f)) == [f"udpin://127.0.0.1:{14550 + i}" for i in range(3)]
    f.write_text(GOOD.replace("count = 3", "count = 12") + "[sitl]\n")
    urls = vehicle_urls(load_mission(f))
    assert urls[9] == urls[11] == "udpin://127.0.0.1:14549" and urls[8] == "udpin://127.0.0.1:14548"
    f.write_text(GOOD)
    with pytest.raises(ConfigError, match="nothing to fly"):
        vehicle_urls(load_mission(f))


@pytest.mark.parametrize(
    ("text", "expect"),
    [
        (GOOD + "[fleetx]\n", "fleetx: unknown key"),
        (GOOD.replace("0.25]]", "-0.25]]"), "capture.P"),
        ("name = 'x'\n[capture\n", "TOML syntax error"),
    ],
    ids=["unknown_key", "non_spd", "syntax"],
)
def test_cli_bad_mission_exit_2_no_traceback(tmp_path: Path, text: str, expect: str) -> None:
    f = tmp_path / "m.toml"
    f.write_text(text)
    for cmd in ("check", "sim"):
        r = run_cli(cmd, str(f))
        assert r.returncode == 2, r.stderr
        assert "Traceback" not in r.stderr
        assert expect in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1


def test_cli_missing_file_exit_2() -> None:
    r = run_cli("check", "/nonexistent/x.toml")
    assert r.returncode == 2 and "no such mission file" in r.stderr and "Traceback" not in r.stderr


def test_cli_check_prints_derived_quantities() -> None:
    r = run_cli("check", "paper_matlab_static")
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "4.000, 3.000, 2.000 m" in out
    assert "s* = 1 + 1/α = 1.0864" in out
    assert "c = 1.5" in out
    assert "margin OK" in out


# ------------------------------------------------------------------ semantic validation (issue 14)
QUICK = (bundled_mission_dir() / "quickstart.toml").read_text()


def _sub(old: str, new: str) -> str:
    assert old in QUICK, old
    return QUICK.replace(old, new, 1)


UNSAFE = [
    ("alt_negative", _sub("altitude_m = 5.0", "altitude_m = -50.0"), "control.altitude_m: -50 m must be within"),
    ("alt_huge", _sub("altitude_m = 5.0", "altitude_m = 1e9"), "control.altitude_m: 1e+09 m must be within"),
    ("alt_below_takeoff", _sub("altitude_m = 5.0", "altitude_m = 2.0"), "control.altitude_m"),
    ("alt_above_ceiling", _sub("altitude_m = 5.0", "altitude_m = 50.0\ngeofence_ceiling_m = 40.0"),
     "control.altitude_m"),
    ("name_long", _sub('name = "quickstart"', 'name = "' + "a" * 5000 + '"'), "name: must be 1-64"),
    ("name_wild", _sub('name = "quickstart"', 'name = "q*"'), "name: must be"),
    ("name_slash", _sub('name = "quickstart"', 'name = "../x"'), "name: must be"),
    ("prefix_empty", QUICK + '[zenoh]\nprefix = ""\n', "zenoh.prefix: must be"),
    ("prefix_wild", QUICK + '[zenoh]\nprefix = "**"\n', "zenoh.prefix: must be"),
    ("prefix_dollar", QUICK + '[zenoh]\nprefix = "a/$*"\n', "zenoh.prefix: must be"),
    ("prefix_slash", QUICK + '[zenoh]\nprefix = "a//b"\n', "zenoh.prefix: must be"),
    ("prefix_long", QUICK + f'[zenoh]\nprefix = "{"a" * 101}"\n', "zenoh.prefix: must be"),
    ("endpoint", QUICK + '[zenoh]\nconnect = ["tcp/x"]\n', "zenoh.connect[0]: expected an endpoint"),
    ("mqtt_topic_wild", QUICK + '[mqtt]\ntopic_prefix = "a/#"\n', "mqtt.topic_prefix: must be"),
    ("count_2000", _sub("count = 4", "count = 2000").replace("positions_enu_m", "# "), "fleet.count"),
    ("P_tiny", _sub("P = [[0.04, 0.0], [0.0, 0.04]]", "P = [[1e-300, 0.0], [0.0, 1e-300]]"),
     "capture.P: P's distancing semi-axes (1e+150, 1e+150 m) must lie within [0.1 m, 10000 m]"),
    ("P_huge", _sub("P = [[0.04, 0.0], [0.0, 0.04]]", "P = [[1e6, 0.0], [0.0, 0.04]]"),
     "capture.P: P's distancing semi-axes"),
    ("hold_ge_duration", _sub("settle_hold_s = 10.0", "settle_hold_s = 60.0"),
     "control.settle_hold_s: 60 s is not shorter"),
    ("sim_hold", QUICK + "[sim]\nduration_s = 5.0\nsettle_hold_s = 5.0\n", "sim.settle_hold_s"),
    ("speed_huge", _sub("rate_hz = 50.0", "rate_hz = 50.0\nmax_speed_m_s = 1e9"), "control.max_speed_m_s"),
    ("accel_inf", _sub("rate_hz = 50.0", "rate_hz = 50.0\nmax_accel_m_s2 = inf"), "control.max_accel_m_s2"),
    ("rate_tiny", _sub("rate_hz = 50.0", "rate_hz = 0.1"), "control.rate_hz"),
    ("link_timeout", _sub("rate_hz = 50.0", "rate_hz = 50.0\nlink_timeout_s = 1e9"), "control.link_timeout_s"),
    ("ready_timeout", _sub("rate_hz = 50.0", "rate_hz = 50.0\nready_timeout_s = 1e9"), "control.ready_timeout_s"),
    ("duration_huge", _sub("duration_s = 60.0", "duration_s = 1e12"), "control.duration_s"),
    ("target_fast", _sub("omega_rad_s = 0.1", "omega_rad_s = 1.0"), "target: the target moves at up to 15 m/s"),
    ("target_away", _sub('kind = "circle"', 'kind = "line"\nvel_enu_m_s = [4.0, 0.0, 0.0]').replace(
        "rate_hz = 50.0", "rate_hz = 50.0\ngeofence_radius_m = 200.0"),
     "reaches 489 m from the origin within 120 s, beyond"),
    ("target_radius", _sub("radius_m = 15.0", "radius_m = 1e9"), "target.radius_m"),
    ("spawn_far", _sub("[-6.0, -22.0, 0.0]", "[-6.0, -2200.0, 0.0]"), "fleet.positions_enu_m[0]: spawn point"),
    ("spawn_inf", _sub("[-6.0, -22.0, 0.0]", "[-6.0, -inf, 0.0]"), "fleet.positions_enu_m[0][1]"),
    ("faults_vehicle", QUICK.replace("speed = 1.0", "speed = 1.0\nfaults = [{vehicle = 7}]"), "sitl.faults[0].vehicle"),
    ("faults_window", QUICK.replace("speed = 1.0", "speed = 1.0\nfaults = [{vehicle = 1, outages_s = [[5.0, 1.0]]}]"),
     "sitl.faults[0].outages_s[0]: [5, 1]: the start must be before the end"),
    ("sense_window", QUICK + "[sensing]\nrandom_outage_window_s = [9.0, 1.0]\n", "sensing.random_outage_window_s"),
    ("ground_3d", _sub("dim = 2", "dim = 3").replace(
        "P = [[0.04, 0.0], [0.0, 0.04]]", "P = [[0.04, 0, 0], [0, 0.04, 0], [0, 0, 0.04]]"),
     "flown into the ground"),
    ("origin_alt", QUICK + "[origin]\nalt_m = 1e9\n", "origin.alt_m"),
    ("airframe_unknown", _sub('airframe = "f450"', 'airframe = "no_such_frame"'),
     "sitl.airframe: airframe 'no_such_frame' not found"),
    ("airframe_not_toml", _sub('airframe = "f450"', 'airframe = "/etc/hostname"'), "sitl.airframe"),
    ("sim_steps", QUICK + "[sim]\nduration_s = 1e5\ndt_s = 1e-5\n",
     "sim.dt_s: 100000 s in steps of 1e-05 s is 1e+10 steps"),
    ("spawn_deep", _sub("[-6.0, -22.0, 0.0]", "[-6.0, -22.0, -5000.0]"), "fleet.positions_enu_m[0]: spawn point"),
    ("P_default_dim2", _sub("P = [[0.04, 0.0], [0.0, 0.04]]", ""), "capture.P: P must be a 2x2 matrix for dim = 2"),
    ("on_reattach", _sub('end_action = "land"', 'end_action = "land"\non_reattach = "carry_on"'),
     "control.on_reattach: Input should be 'land' or 'resume'"),
]


@pytest.mark.parametrize(("case", "text", "expect"), UNSAFE, ids=[u[0] for u in UNSAFE])
def test_unsafe_values_are_refused_naming_the_key(tmp_path: Path, case: str, text: str, expect: str) -> None:
    """Values that type-check but would fly a vehicle into the ground, away, or crash a run."""
    f = tmp_path / f"{case}.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_mission(f)
    msg = str(info.value)
    assert msg.startswith(str(f)) and expect in msg, msg
    assert len(msg.splitlines()) <= 11


def test_duplicate_sysid_refused() -> None:
    data = tomllib.loads(GOOD)
    data["vehicles"] = [{"url": f"udpin://127.0.0.1:{14540 + i}", "sysid": 2} for i in range(3)]
    data["target"] = {"pos_enu_m": [0.0, 0.0, 5.0]}
    with pytest.raises(ConfigError, match=r"vehicles\[0\]\.sysid: sysid 2 is given to more than one vehicle"):
        mission_from_dict(data)


def test_deep_nesting_and_huge_file_are_one_clear_error(tmp_path: Path) -> None:
    deep = tmp_path / "deep.toml"
    deep.write_text('name = "x"\na = ' + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(ConfigError, match="nested too deeply"):
        load_mission(deep)
    big = tmp_path / "big.toml"
    big.write_text(GOOD + "#" + "x" * (2 << 20) + "\n")
    with pytest.raises(ConfigError, match="larger than 1024 KiB"):
        load_mission(big)
    nested: dict[str, object] = {}
    cur = nested
    for _ in range(5000):
        cur["a"] = {}
        cur = cur["a"]  # type: ignore[assignment]
    with pytest.raises(ConfigError):
        mission_from_dict({**tomllib.loads(GOOD), "description": nested})


def test_many_errors_are_capped(tmp_path: Path) -> None:
    f = tmp_path / "many.toml"
    f.write_text(GOOD + "".join(f'[[vehicles]]\nurl = "bad{i}"\n' for i in range(50)))
    with pytest.raises(ConfigError) as info:
        load_mission(f)
    lines = str(info.value).splitlines()
    assert len(lines) == 11 and lines[-1].endswith("... and 40 more errors")


def test_start_duration_is_checked_against_the_geofence() -> None:
    """A circling target stays inside the fence whatever --duration; a line does not."""
    m = load_mission("quickstart")
    check_flight(m, "q", 1e4)
    line = mission_from_dict({**tomllib.loads(QUICK), "target": {"kind": "line", "pos_enu_m": [0.0, 0.0, 5.0],
                                                                 "vel_enu_m_s": [1.0, 0.0, 0.0]}})
    check_flight(line, "q", 60.0)
    with pytest.raises(ConfigError, match=r"beyond control\.geofence_radius_m"):
        check_flight(line, "q", 2000.0)
    for bad in (float("nan"), -1.0, 1e9):
        with pytest.raises(ConfigError, match="--duration"):
            check_flight(m, "q", bad)


@pytest.mark.parametrize("cmd", ["check", "start"])
def test_cli_unsafe_mission_exit_2_before_flying(tmp_path: Path, cmd: str) -> None:
    f = tmp_path / "m.toml"
    f.write_text(_sub("altitude_m = 5.0", "altitude_m = -50.0"))
    r = run_cli(cmd, str(f), *(["--runs-dir", str(tmp_path / "runs")] if cmd == "start" else []))
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and "control.altitude_m" in r.stderr
    assert not (tmp_path / "runs").exists()  # refused before any run folder or simulator
    extra = ["--duration", "1e9", "--runs-dir", str(tmp_path / "runs")] if cmd == "start" else []
    r = run_cli(cmd, "quickstart", *extra)
    assert r.returncode == (2 if cmd == "start" else 0), r.stderr
    assert "Traceback" not in r.stderr


def test_spawn_positions_vectorised_still_seeded(tmp_path: Path) -> None:
    """1000 vehicles in a dense box are placed (spacing relaxed), quickly, reproducibly."""
    data = tomllib.loads(QUICK)
    data["fleet"] = {"count": 1000, "box_min_enu_m": [-15.0, -15.0, 0.0], "box_max_enu_m": [15.0, 15.0, 0.0]}
    m = mission_from_dict(data)
    a, b = spawn_positions_enu_m(m), spawn_positions_enu_m(m)
    assert a.shape == (1000, 3) and np.array_equal(a, b)
    assert np.all((a[:, :2] >= -15.0) & (a[:, :2] <= 15.0))
    d = np.hypot(*(a[:, None, :2] - a[None, :, :2]).transpose(2, 0, 1))
    assert np.min(d[np.triu_indices(1000, 1)]) > 0.0


def test_a_mission_whose_take_off_gate_could_never_open_is_refused(tmp_path: Path) -> None:
    """A climb so long that the circling target is always within reach of a take-off spot: check
    and start refuse it (exit 2, the fleet key named) before any simulator; the quickstart climb,
    16.4 m (the target is far enough on the other side of its circle), and real vehicles (spots
    not known) pass."""
    data = tomllib.loads(QUICK)
    never = mission_from_dict({**data, "control": {**data["control"], "altitude_m": 100.0}})
    err = takeoff_gate_error(never, spawn_positions_enu_m(never))
    assert err is not None and err[0] == "fleet.positions_enu_m" and "control.altitude_m" in err[1], err
    for alt in (5.0, 16.4):
        m = mission_from_dict({**data, "control": {**data["control"], "altitude_m": alt}})
        assert takeoff_gate_error(m, spawn_positions_enu_m(m)) is None, alt
    real = {k: v for k, v in data.items() if k != "sitl"}
    real["vehicles"] = [{"url": f"udpin://127.0.0.1:{14540 + i}"} for i in range(4)]
    m = mission_from_dict({**real, "control": {**data["control"], "altitude_m": 100.0}})
    assert takeoff_gate_error(m, spawn_positions_enu_m(m)) is None
    f = tmp_path / "m.toml"
    f.write_text(_sub("altitude_m = 5.0", "altitude_m = 100.0"))
    for cmd in ("check", "start"):
        r = run_cli(cmd, str(f), *(["--runs-dir", str(tmp_path / "runs")] if cmd == "start" else []))
        assert r.returncode == 2 and "fleet.positions_enu_m: the take-off gate" in r.stderr, r.stderr
        assert "Traceback" not in r.stderr and not (tmp_path / "runs").exists()
