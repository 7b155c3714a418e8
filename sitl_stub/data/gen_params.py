"""Generate ``px4_params_v1_16.json``: PX4 v1.16's parameters (name, type, default) as PX4 SITL
reports them for the SIH quadrotor (airframe 10040_sihsim_quadx), from PX4's own definition files.

Nothing of PX4 is built. The script uses PX4's own tools, from the given source tree, the way the
PX4 build does (``src/lib/parameters/CMakeLists.txt``):

1. ``Tools/module_config/generate_params.py`` turns the modules' ``module.yaml`` files into
   ``PARAM_DEFINE_*`` C code (board ``px4_sitl``, ``--ethernet``, the SITL ``timer_config.cpp``);
2. ``src/lib/parameters/px4params`` (``srcscanner`` + ``srcparser``) reads every ``*.c`` / ``*.h``
   of the selected module directories and the generated code (``parameters_injected.xml``, UAVCAN
   node parameters, is left out: SITL has no UAVCAN);
3. the literal ``param set`` / ``param set-default`` lines of the SITL start-up scripts for the SIH
   quadrotor (``rcS``, ``rc.mc_defaults``, ``px4-rc.simulator`` and the airframe file) override the
   defaults, as they do at PX4's first boot.

Which modules: a built SITL carries the parameters of every compiled module (1812 for
``px4_sitl_default``), but PARAM_REQUEST_LIST only reports the parameters that running code looked
up (PX4 marks a parameter "used" on ``param_find``): 904 on PX4 v1.16 SITL with the SIH quadrotor.
``MODULE_DIRS`` below is therefore the set of source directories of the modules and libraries that
PX4's start-up scripts run for this airframe (``rcS``, ``rc.vehicle_setup`` → ``rc.mc_apps``,
``px4-rc.simulator`` → SIH, ``px4-rc.mavlink``, ``rc.logging``), i.e. the default board's modules
minus fixed-wing, rover, UUV, airship, VTOL, the alternative estimators, examples and tests; and
``EXCLUDE`` drops the parameters of those modules that the quadrotor never looks up (unused
instances, other vehicle types), ``LOOKED_UP_ELSEWHERE`` adds the few parameters of modules that do
not run but are looked up by the scripts or by running modules, and ``RUNTIME_VALUES`` sets the
values a booted SITL holds that no script line sets literally. These rules were checked against
the PARAM_REQUEST_LIST of a PX4 v1.16.0 SITL (SIH quadrotor) built from the same commit: the same
904 names, types and defaults (apart from values the running system learns: EKF2_MAG_DECL, and
SIH_LOC_* which follow PX4_HOME_*; sitl_stub sets SIH_LOC_* from its origin). The count is printed
and stored in the file.

Regenerate (PX4 source at tag v1.16.0, commit 6ea3539157ca; needs ``pyyaml`` and ``jinja2``)::

    python sitl_stub/data/gen_params.py --px4 /path/to/PX4-Autopilot \\
        --out sitl_stub/data/px4_params_v1_16.json
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

# Source directories (relative to the PX4 tree) whose parameters are in the table.
MODULE_DIRS: tuple[str, ...] = (
    # libraries linked into the running modules
    "src/lib/battery",
    "src/lib/circuit_breaker",
    "src/lib/collision_prevention",
    "src/lib/mixer_module",
    "src/lib/systemlib",
    "src/lib/weather_vane",
    # drivers started for SITL
    "src/drivers/camera_trigger",
    "src/drivers/gps",
    # modules rcS / rc.mc_apps / px4-rc.simulator / px4-rc.mavlink start for the SIH quadrotor
    "src/modules/camera_feedback",
    "src/modules/commander",
    "src/modules/commander/failure_detector",
    "src/modules/commander/HealthAndArmingChecks",
    "src/modules/control_allocator",
    "src/modules/dataman",
    "src/modules/ekf2",
    "src/modules/events",
    "src/modules/flight_mode_manager",
    "src/modules/flight_mode_manager/tasks/Auto",
    "src/modules/flight_mode_manager/tasks/AutoFollowTarget",
    "src/modules/flight_mode_manager/tasks/ManualAccelerationSlow",
    "src/modules/flight_mode_manager/tasks/Orbit",
    "src/modules/gimbal",
    "src/modules/gyro_calibration",
    "src/modules/land_detector",
    "src/modules/load_mon",
    "src/modules/logger",
    "src/modules/manual_control",
    "src/modules/mavlink",
    "src/modules/mc_att_control",
    "src/modules/mc_autotune_attitude_control",
    "src/modules/mc_hover_thrust_estimator",
    "src/modules/mc_pos_control",
    "src/modules/mc_rate_control",
    "src/modules/navigator",
    "src/modules/payload_deliverer",
    "src/modules/rc_update",
    "src/modules/sensors",
    "src/modules/sensors/vehicle_acceleration",
    "src/modules/sensors/vehicle_air_data",
    "src/modules/sensors/vehicle_angular_velocity",
    "src/modules/sensors/vehicle_gps_position",
    "src/modules/sensors/vehicle_imu",
    "src/modules/sensors/vehicle_magnetometer",
    "src/modules/simulation/battery_simulator",
    "src/modules/simulation/pwm_out_sim",
    "src/modules/simulation/sensor_baro_sim",
    "src/modules/simulation/sensor_gps_sim",
    "src/modules/simulation/sensor_mag_sim",
    "src/modules/simulation/simulator_sih",
)

# Parameters of the selected modules that the running quadrotor never looks up (regular expressions
# on the whole name), with the reason.
EXCLUDE: tuple[tuple[str, str], ...] = (
    (r"CA_HELI_.*|CA_SP0_.*|CA_SV_(CS|TL).*|CA_MAX_SVO_THROW|CA_ROTOR\d+_TILT",
     "control allocation of helicopters, spacecraft, control surfaces and tilting rotors"),
    (r"HIL_ACT_.*", "pwm_out_sim's HIL outputs (SIH drives PWM_MAIN_*)"),
    (r"CAL_(ACC|GYRO)3_(?!ID).*|CAL_BARO[1-3]_(?!ID).*|CAL_MAG[23]_(?!ID|ROT).*",
     "calibration of sensor instances SITL does not have (3 IMUs, 1 barometer, 2 magnetometers)"),
    (r"SENS_FLOW_.*|SENS_DPRES_(ANSC|REV)|SENS_EN_THERMAL|SENS_EXT_I2C_PRB|SENS_INT_BARO_EN",
     "optical flow, airspeed, thermal and I2C sensor options (no such sensors)"),
    (r"MAV_\d_.*", "serial MAVLink instances (SITL starts its UDP links from px4-rc.mavlink)"),
    (r"BAT[23]_.*", "second and third battery"),
    (r"GPS_(?!UBX_DYNMODEL).*", "the GPS driver (SIH uses sensor_gps_sim)"),
    (r"TRIG_(?!MODE|INTERFACE).*", "camera trigger (not started: TRIG_MODE 0)"),
    (r"MNT_(?!MODE_IN).*", "gimbal (not started: MNT_MODE_IN -1)"),
    (r"COM_MODE\d_HASH|TRIM_(PITCH|ROLL|YAW)", "external-mode registrations and fixed-wing trims"),
    (r"EKF2_MULTI_.*|EKF2_SEL_.*", "multi-EKF and its selector (single EKF)"),
    (r"EV_TSK_.*", "event tasks of the events module (off)"),
    (r"LNDFW_.*", "the fixed-wing land detector"),
    (r"MIS_DIST_1WP|MIS_TKO_LAND_REQ", "mission feasibility checks (no mission)"),
    (r"RC_RSSI_PWM_.*", "PWM RSSI input"),
    (r"SDLOG_(ALGORITHM|EXCH_KEY|KEY)", "encrypted logging"),
    (r"SYS_BL_UPDATE|SYS_CAL_(ACCEL|BARO|GYRO)|SYS_DM_BACKEND", "NuttX boot and calibration options"),
)

# Parameters of modules that do not run, looked up by the start-up scripts (``param compare``)
# or by running modules (commander's checks, the land detector, ...).
LOOKED_UP_ELSEWHERE: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("src/modules/airspeed_selector", ("ASPD_SCALE_1",)),
    ("src/modules/attitude_estimator_q", ("ATT_EN",)),
    ("src/lib/fw_performance_model", ("FW_AIRSPD_MAX", "FW_AIRSPD_TRIM")),
    ("src/modules/fw_att_control", ("FW_PSP_OFF",)),
    ("src/modules/fw_pos_control", ("FW_T_CLMB_R_SP", "FW_T_SINK_R_SP")),
    ("src/modules/rover_pos_control", ("GND_SPEED_THR_SC",)),
    ("src/modules/local_position_estimator", ("LPE_EN",)),
    ("src/modules/simulation/sensor_agp_sim", ("SENS_EN_AGPSIM",)),
    ("src/modules/vtol_att_control", ("VT_B_DEC_I", "VT_B_DEC_MSS")),
)

# Values a booted SITL holds that no start-up line sets literally: rcS sets SYS_AUTOSTART to the
# airframe's number and clears SYS_AUTOCONFIG after the first-boot reset; the sensors module assigns
# the simulated barometer (device id 6620172) to the first calibration slot.
RUNTIME_VALUES: dict[str, int | float] = {
    "SYS_AUTOSTART": 10040,
    "SYS_AUTOCONFIG": 0,
    "CAL_BARO0_ID": 6620172,
    "CAL_BARO0_PRIO": 50,
}

# Start-up scripts (in order) whose literal `param set` / `param set-default` lines are applied.
STARTUP_SCRIPTS: tuple[str, ...] = (
    "ROMFS/px4fmu_common/init.d-posix/rcS",
    "ROMFS/px4fmu_common/init.d-posix/airframes/10040_sihsim_quadx",
    "ROMFS/px4fmu_common/init.d/rc.mc_defaults",
    "ROMFS/px4fmu_common/init.d-posix/px4-rc.simulator",
)

_PARAM_SET = re.compile(r"^\s*param\s+(set-default|set)\s+(?:-s\s+)?([A-Z0-9_]+)\s+(\S+)")
_TYPES = {"INT32": 6, "FLOAT": 9}


def _parse_dirs(px4: Path, dirs: list[Path]) -> list[tuple[str, str, str, bool]]:
    sys.path.insert(0, str(px4 / "src/lib/parameters"))
    from px4params import srcparser, srcscanner  # type: ignore[import-not-found]  # PX4's own parser

    parser = srcparser.SourceParser()
    if not srcscanner.SourceScanner().ScanDir([str(d) for d in dirs], parser):
        raise SystemExit("PX4's source scanner failed")
    out = []
    for group in parser.GetParamGroups():
        for p in group.GetParams():
            out.append((p.GetName(), p.GetType(), p.GetDefault(), bool(p.GetVolatile())))
    return out


def _module_yaml_params(px4: Path, dirs: list[Path], tmp: Path) -> Path:
    yamls = sorted(str(f) for d in dirs for f in d.glob("*.yaml") if f.is_file())
    out = tmp / "module_params.c"
    cmd = [sys.executable, str(px4 / "Tools/module_config/generate_params.py"), "--params-file", str(out),
           "--ethernet", "--timer-config", str(px4 / "boards/px4/sitl/src/timer_config.cpp"),
           "--board", "px4_sitl", "--config-files", *yamls]
    subprocess.run(cmd, check=True, cwd=px4, capture_output=True)
    return out


def _startup_overrides(px4: Path) -> dict[str, str]:
    values: dict[str, str] = {}
    for script in STARTUP_SCRIPTS:
        for line in (px4 / script).read_text().splitlines():
            m = _PARAM_SET.match(line.split("#", 1)[0])
            if m and "$" not in m.group(3):
                values[m.group(2)] = m.group(3)
    return values


def _value(ptype: str, text: str) -> int | float:
    if ptype == "INT32":
        return int(float(text))
    return float(text)


def generate(px4: Path) -> dict[str, object]:
    dirs = [px4 / d for d in MODULE_DIRS]
    missing = [str(d) for d in dirs if not d.is_dir()]
    if missing:
        raise SystemExit(f"not a PX4 v1.16 source tree (missing {missing})")
    with tempfile.TemporaryDirectory() as t:
        gen = _module_yaml_params(px4, dirs, Path(t))
        found = _parse_dirs(px4, [*dirs, gen.parent])
    for d, names in LOOKED_UP_ELSEWHERE:
        with tempfile.TemporaryDirectory() as t:
            extra_dirs = [px4 / d]
            if any((px4 / d).glob("*.yaml")):
                extra_dirs.append(_module_yaml_params(px4, [px4 / d], Path(t)).parent)
            found += [p for p in _parse_dirs(px4, extra_dirs) if p[0] in names]
    excl = [re.compile(rx) for rx, _ in EXCLUDE]
    table: dict[str, tuple[int, int | float]] = {}
    volatile: set[str] = set()
    for name, ptype, default, is_volatile in found:
        if any(rx.fullmatch(name) for rx in excl):
            continue
        if ptype not in _TYPES:
            raise SystemExit(f"{name}: unexpected type {ptype!r}")
        table[name] = (_TYPES[ptype], _value(ptype, default or "0"))
        if is_volatile:
            volatile.add(name)
    overrides = _startup_overrides(px4)
    applied = {}
    for name, text in overrides.items():
        if name in table:
            ptype = "INT32" if table[name][0] == 6 else "FLOAT"
            table[name] = (table[name][0], _value(ptype, text))
            applied[name] = table[name][1]
    for name, value in RUNTIME_VALUES.items():
        table[name] = (table[name][0], value)
        applied[name] = value
    commit = subprocess.run(["git", "-C", str(px4), "rev-parse", "HEAD"], check=False, capture_output=True,
                            text=True).stdout.strip()
    return {
        "source": f"PX4-Autopilot v1.16.0 ({commit or 'unknown commit'}): parameter definitions of MODULE_DIRS "
                  "in sitl_stub/data/gen_params.py, defaults overridden by the SIH quadrotor start-up scripts",
        "regenerate": "python sitl_stub/data/gen_params.py --px4 /path/to/PX4-Autopilot "
                      "--out sitl_stub/data/px4_params_v1_16.json",
        "count": len(table),
        "startup_overrides": dict(sorted(applied.items())),
        "volatile": sorted(volatile & set(table)),
        "params": [[n, *table[n]] for n in sorted(table)],
    }


def write(doc: dict[str, object], out: Path) -> None:
    params = doc["params"]
    assert isinstance(params, list)
    head = {k: v for k, v in doc.items() if k != "params"}
    lines = [json.dumps(head, separators=(",", ":"))[:-1] + ',"params":[']
    lines += [json.dumps(p, separators=(",", ":")) + ("," if i + 1 < len(params) else "")
              for i, p in enumerate(params)]
    lines.append("]}")
    out.write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    ap.add_argument("--px4", type=Path, required=True, help="PX4-Autopilot source tree (tag v1.16.0)")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("px4_params_v1_16.json"))
    args = ap.parse_args(argv)
    doc = generate(args.px4.resolve())
    write(doc, args.out)
    print(f"{doc['count']} parameters -> {os.fspath(args.out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
