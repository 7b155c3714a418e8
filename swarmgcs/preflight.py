"""What the console says before take-off, and the lines of events that change the verdict.

- :func:`vehicle_problem`: why a vehicle is not ready to arm yet, in one line: no heartbeat on
  its URL; a heartbeat but no position (LOCAL_POSITION_NED, the EKF origin); no 3D GPS fix; PX4
  not armable (the SYS_STATUS sensors enabled but unhealthy, the pre-arm bit, PX4's last
  STATUSTEXT).
- :func:`readiness_loop`: while vehicles wait for their link or their pre-arm checks, each one's
  problem is printed once it has lasted :data:`REPORT_AFTER_S` and again whenever it changes; once
  every vehicle has a position, each one's home in the mission frame (the geometry before
  take-off) and a warning when two take off within :data:`MIN_HOME_SPACING_M` of each other.
- :func:`verdict_line`: the console line of an event that changes the verdict (target lost,
  vehicle lost, failsafe), once per event.

Nothing here commands a vehicle; every wait is bounded by the mission's own tasks.
"""

from __future__ import annotations

import asyncio
import math
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from swarmgcs.console import say

if TYPE_CHECKING:
    from swarmgcs.mission import VehicleMission
    from swarmgcs.supervisor import Supervisor

__all__ = ["MIN_HOME_SPACING_M", "REPORT_AFTER_S", "close_homes", "readiness_loop", "sys_status_text",
           "vehicle_problem", "verdict_line"]

REPORT_AFTER_S = 5.0  # wall seconds a vehicle waits before its problem is printed
MIN_HOME_SPACING_M = 2.0  # two take-off spots closer than this: a warning

# MAV_SYS_STATUS_SENSOR bits (common.xml), the names PX4's SYS_STATUS stream reports
_SENSOR_BITS = (
    (0x1, "gyro"), (0x2, "accelerometer"), (0x4, "magnetometer"), (0x8, "barometer"),
    (0x10, "airspeed"), (0x20, "GPS"), (0x40, "optical flow"), (0x80, "vision position"),
    (0x100, "laser position"), (0x200, "ground truth"), (0x400, "rate control"),
    (0x800, "attitude control"), (0x1000, "yaw position"), (0x2000, "altitude control"),
    (0x4000, "position control"), (0x8000, "motor outputs"), (0x10000, "RC receiver"),
    (0x20000, "gyro 2"), (0x40000, "accelerometer 2"), (0x80000, "magnetometer 2"),
    (0x100000, "geofence"), (0x200000, "AHRS"), (0x400000, "terrain"), (0x800000, "reverse motor"),
    (0x1000000, "logging"), (0x2000000, "battery"), (0x4000000, "proximity"), (0x8000000, "satcom"),
    (0x20000000, "obstacle avoidance"), (0x40000000, "propulsion"),
)
_PREARM = 0x10000000
_STATUSTEXT_MAX_AGE_S = 30.0


def sys_status_text(present: int, enabled: int, health: int) -> str:
    """SYS_STATUS health in words: the sensors enabled but unhealthy, and the pre-arm bit."""
    bad = [name for bit, name in _SENSOR_BITS if enabled & bit and not health & bit]
    parts = []
    if bad:
        parts.append("unhealthy " + ", ".join(bad))
    parts.append("pre-arm checks pass" if health & _PREARM else "pre-arm checks failing")
    return "SYS_STATUS: " + "; ".join(parts)


def vehicle_problem(v: VehicleMission, url: str, link_timeout_s: float) -> str | None:
    """Why ``v`` is not ready to arm (one line), None when it is (or is past the pre-arm stage)."""
    from swarmgcs.mission import Phase

    if v.phase not in (Phase.WAIT_LINK, Phase.PREFLIGHT):
        return None
    link = v.link if v.link is not None else v.conn.vehicles.get(v.sysid)
    st = link.state if link is not None else None
    if st is None or st.heartbeat is None:
        heard = sorted(s for s, lk in v.conn.vehicles.items() if lk.state.heartbeat is not None)
        others = f" (heard sysid {', '.join(map(str, heard))} there)" if heard else ""
        return f"no heartbeat from sysid {v.sysid} on {url}{others}"
    if not st.link_ok(link_timeout_s):
        return f"heartbeat from sysid {v.sysid} on {url} stopped {st.heartbeat_age_s:.1f} s ago"
    missing = []
    if st.local_position is None:
        missing.append("no LOCAL_POSITION_NED")
    if st.gps_origin is None and st.home is None:
        missing.append("no EKF origin (GPS_GLOBAL_ORIGIN / HOME_POSITION)")
    if st.gps is None:
        missing.append("no GPS_RAW_INT")
    elif not st.has_3d_fix:
        missing.append(f"no 3D GPS fix (fix_type {st.gps.fix_type})")
    notes = []
    if st.sys_status is None:
        notes.append("no SYS_STATUS")
    elif not st.is_armable or missing:
        ss = st.sys_status
        notes.append(sys_status_text(ss.sensors_present, ss.sensors_enabled, ss.sensors_health))
    txt = st.last_statustext
    if txt is not None and st.t_s - txt.rx_t_s < _STATUSTEXT_MAX_AGE_S:
        notes.append(f"PX4 says {txt.text!r}")
    if missing:
        return "heartbeat but no position: " + ", ".join(missing) + ("; " + "; ".join(notes) if notes else "")
    if not st.is_armable:
        return "not armable: " + "; ".join(notes)
    return None


def close_homes(homes: dict[str, np.ndarray], min_m: float = MIN_HOME_SPACING_M) -> list[tuple[str, str, float]]:
    """Pairs of vehicles whose take-off spots (mission ENU, horizontal) are closer than ``min_m``."""
    names = sorted(homes)
    out = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            d = float(np.linalg.norm(np.asarray(homes[a])[:2] - np.asarray(homes[b])[:2]))
            if d < min_m:
                out.append((a, b, d))
    return out


def _home_enu(v: VehicleMission) -> np.ndarray | None:
    """The vehicle's position on the ground in the mission frame (its mapped home)."""
    m = v.measured_enu(max_age_s=math.inf)
    return None if m is None else np.round(np.asarray(m[0], dtype=float), 1) + 0.0  # as printed, no "-0.0"


async def readiness_loop(sup: Supervisor, urls: list[str], period_s: float = 1.0) -> None:
    """Per vehicle what is missing while the fleet waits to arm; then the homes. Never raises on
    a vehicle's state; returns once every vehicle is past its pre-arm stage (or ended)."""
    from swarmgcs.mission import Phase

    quiet = sup.opts.json_out
    shown: dict[int, tuple[str, float]] = {}  # the last line printed per vehicle, and when
    since: dict[int, float] = {}  # since when each vehicle has not been ready
    homes_said = False
    timeout = sup.ctx.link_timeout_wall_s()
    while True:
        now = time.monotonic()
        waiting = 0
        for v in sup.vehicles:
            why = vehicle_problem(v, urls[v.index], timeout)
            if why is None:
                since.pop(v.index, None)
                continue
            waiting += 1
            first = since.setdefault(v.index, now)
            last = shown.get(v.index)
            # once it has lasted REPORT_AFTER_S, then when it changes, at most every REPORT_AFTER_S
            if now - first >= REPORT_AFTER_S and (last is None or (last[0] != why and now - last[1] >= REPORT_AFTER_S)):
                shown[v.index] = (why, now)
                sup._event("vehicle_not_ready", v.index, {"reason": why})
                if not quiet:
                    say(f"swarmgcs: {v.name} waiting: {why}")
        if not homes_said:
            homes = {v.name: h for v in sup.vehicles if v.frame is not None and (h := _home_enu(v)) is not None}
            left = [v for v in sup.vehicles if v.phase in (Phase.WAIT_LINK, Phase.PREFLIGHT)]
            if homes and not left:
                homes_said = True
                _say_homes(sup, homes, quiet)
        if waiting == 0 and homes_said:
            return
        if all(v.phase not in (Phase.WAIT_LINK, Phase.PREFLIGHT) for v in sup.vehicles) and homes_said:
            return
        await asyncio.sleep(period_s)


def _say_homes(sup: Supervisor, homes: dict[str, np.ndarray], quiet: bool) -> None:
    for name, h in sorted(homes.items()):
        sup._event("home", -1, {"vehicle_name": name, "home_enu_m": [round(float(x), 2) for x in h]})
        if not quiet:
            say(f"swarmgcs: {name} home in the mission frame (E, N, U) = ({h[0]:.1f}, {h[1]:.1f}, {h[2]:.1f}) m")
    for a, b, d in close_homes(homes):
        sup._event("homes_close", -1, {"vehicles": [a, b], "distance_m": round(d, 2)})
        say(f"swarmgcs: warning: {a} and {b} take off {d:.1f} m apart (< {MIN_HOME_SPACING_M:g} m): "
            "spread the homes (PX4_HOME_LAT/LON, README \"Flying real PX4\")")


def verdict_line(kind: str, vid: int, d: dict[str, Any]) -> str | None:
    """The console line of an event that changes the verdict, None for other kinds."""
    if kind == "target_lost":
        return (f"target lost (no fresh target for sensing.coast_s = {d.get('coast_s')} s): "
                "every capturing vehicle holds")
    if kind == "target_rejected":
        return f"target: {d.get('message')} dropped ({d.get('reason')}, {d.get('count')} so far)"
    if kind == "target_regained":
        return "target regained: capture resumes"
    if kind == "phase" and d.get("to") in ("LOST", "FAILSAFE"):
        extra = ", ".join(f"{k} {v}" for k, v in d.items() if k not in ("from", "to"))
        what = "lost (no heartbeat)" if d.get("to") == "LOST" else "in a PX4 failsafe (left OFFBOARD)"
        return f"uav{vid} {what} during {d.get('from')}" + (f": {extra}" if extra else "")
    return None
