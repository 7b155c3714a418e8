"""The semantic checks of a parsed mission: what type-checks but cannot be flown safely.

:func:`semantic_errors` (run at every load by ``swarmgcs.config.mission_from_dict``): the flight
volume (capture altitude band, the target's path with the containment ellipsoid inside the
geofence), the target's speed against the vehicles', hold times against their phases, spawn boxes
and points, airframes, sysids, link faults, outage windows and signing key files.
:func:`check_flight` (``swarmgcs check`` and ``start``): those with ``--duration``, the spawn
placement, and :func:`takeoff_gate_error` (the take-off gate, docs/capture.md, must be able to
release the fleet). :func:`check_initial_positions`: explicit spawn positions.
Each error is (key path, message); ``swarmgcs.config`` re-exports the public names.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from swarmgcs.config import Mission

__all__ = ["check_flight", "check_initial_positions", "semantic_errors", "takeoff_gate_error"]

_MAX_SIM_STEPS = 2e6  # swarmgcs sim: 40 s at 5 ms is 8000


def check_flight(mission: Mission, source: str, duration_s: float | None = None) -> None:
    """What ``check`` and ``start`` verify beyond the load: a ``--duration`` within bounds and its
    flight volume (:func:`semantic_errors`), and that the fleet can be placed (spawn boxes).
    Raises ConfigError naming the key."""
    from swarmgcs.config import ConfigError, spawn_positions_enu_m

    if duration_s is not None and not (math.isfinite(duration_s) and 0.0 < duration_s <= 1e5):
        raise ConfigError("--duration must be a positive number of seconds (at most 1e5)")
    errs = semantic_errors(mission, duration_s)
    if errs:
        raise ConfigError("\n".join(f"{source}: {key}: {msg}" for key, msg in errs))
    try:
        spots = spawn_positions_enu_m(mission)
    except ConfigError as err:
        raise ConfigError(f"{source}: {err}") from None
    gate = takeoff_gate_error(mission, spots)
    if gate is not None:
        raise ConfigError(f"{source}: {gate[0]}: {gate[1]}")


def takeoff_gate_error(mission: Mission, spots_enu_m: np.ndarray) -> tuple[str, str] | None:
    """(key path, message) when the take-off gate (docs/capture.md) could never release a fleet
    flown on the bundled simulator: sampled along the mission's own target path over the first
    2 × ``control.ready_timeout_s`` (the longest the ground station waits there), the target is
    within reach of some take-off spot during every climb, or open for less than two polls of the
    gate at a stretch. None when it opens, or when the spots are not known (real vehicles)."""
    from swarmgcs.capture.controller import takeoff_clear, takeoff_horizon_s
    from swarmgcs.scenario.targets import target_state

    m, ctl = mission, mission.control
    if m.sitl is None or m.vehicles:
        return None
    d = m.capture.dim
    spots = np.asarray(spots_enu_m, dtype=float)
    alt = ctl.altitude_m if ctl.altitude_m is not None else float(target_state(m.target, 0.0)[0][2])
    climb = np.maximum(alt - spots[:, 2], 1.0)
    horizon = takeoff_horizon_s(climb)
    window_s = 2.0 * ctl.ready_timeout_s
    t = np.linspace(0.0, window_s, max(int(window_s / 0.1), 2) + 1)
    pos, vel, acc = target_state(m.target, t)
    is_open = takeoff_clear(m.capture.P_array, spots[:, :d], pos[:, :d], vel[:, :d], acc[:, :d], m.capture.b_v,
                            horizon)  # fmt: skip
    # the gate is polled every 0.2 s of wall time (sitl.speed × 0.2 s of sim time): an opening must
    # last two polls to be seen for sure
    need = max(1, math.ceil(0.4 * m.sitl.speed / float(t[1] - t[0])))
    run = 0
    for ok in is_open:
        run = run + 1 if ok else 0
        if run >= need:
            return None
    key = ("fleet.positions_enu_m" if m.fleet.positions_enu_m is not None
           else "fleet.groups" if m.fleet.groups else "fleet.box_min_enu_m")  # fmt: skip
    return key, (
        f"the take-off gate (docs/capture.md) would never release the fleet: within "
        f"2 × control.ready_timeout_s = {window_s:g} s the target's path comes within reach of a take-off spot "
        f"during every climb to the capture altitude ({alt:g} m, {float(horizon.max()):.3g} s from arming to "
        f"capturing); lower control.altitude_m or place the fleet farther from the target's path"
    )


def _extent_m(P: np.ndarray, level: float) -> np.ndarray:
    """Half-width along each axis of the ellipsoid {z : zᵀPz ≤ level}: sqrt(level·(P⁻¹)_ii)."""
    return np.sqrt(level * np.diag(np.linalg.inv(P)))


def semantic_errors(mission: Mission, duration_s: float | None = None) -> list[tuple[str, str]]:
    """(key path, message) for every value that type-checks but cannot be flown safely.

    The flight volume: the planar capture altitude in (``control.takeoff_alt_m``,
    ``control.geofence_ceiling_m``]; the target's path over the mission (``control.duration_s`` or
    ``duration_s``, plus ``control.ready_timeout_s`` to get there; ``sim.duration_s`` offline) with
    the containment ellipsoid around it, and every spawn point, within ``control.geofence_radius_m``
    of the origin and under the ceiling (and above ground, z = 0, for a 3-D capture that flies);
    the target slower than ``control.max_speed_m_s`` (``sim.speed_max_m_s`` offline); hold times
    shorter than the phase they are judged in; link faults and sysids that name real vehicles.
    """
    from swarmgcs.scenario.targets import target_state

    out: list[tuple[str, str]] = []
    m, ctl, tgt = mission, mission.control, mission.target
    flyable = m.sitl is not None or bool(m.vehicles)
    ceiling, radius = ctl.geofence_ceiling_m, ctl.geofence_radius_m
    holds = (("control", ctl.settle_hold_s, ctl.duration_s), ("sim", m.sim.settle_hold_s, m.sim.duration_s))
    for where, hold, dur in holds:
        if hold >= dur:
            out.append((f"{where}.settle_hold_s", f"{hold:g} s is not shorter than {where}.duration_s = {dur:g} s: "
                        "the capture could never be judged"))
    steps = m.sim.duration_s / m.sim.dt_s
    if steps > _MAX_SIM_STEPS:
        out.append(("sim.dt_s", f"{m.sim.duration_s:g} s in steps of {m.sim.dt_s:g} s is {steps:.3g} steps "
                    f"(at most {_MAX_SIM_STEPS:.0e}): raise dt_s or shorten duration_s"))
    if ctl.takeoff_alt_m > ceiling:
        out.append(("control.takeoff_alt_m", f"{ctl.takeoff_alt_m:g} m is above control.geofence_ceiling_m"))
    band = f"(control.takeoff_alt_m = {ctl.takeoff_alt_m:g} m, control.geofence_ceiling_m = {ceiling:g} m]"
    if ctl.altitude_m is not None and not ctl.takeoff_alt_m < ctl.altitude_m <= ceiling:
        out.append(("control.altitude_m", f"{ctl.altitude_m:g} m must be within {band}"))
    d = m.capture.dim
    if ctl.altitude_m is None and d == 2 and flyable and not ctl.takeoff_alt_m < tgt.pos_enu_m[2] <= ceiling:
        out.append(("target.pos_enu_m", f"the planar capture flies at the target's z = {tgt.pos_enu_m[2]:g} m, "
                    f"which must be within {band} (or set control.altitude_m)"))
    # the target's path, sampled (and its waypoints), with the containment ellipsoid around it
    span = ctl.duration_s if duration_s is None else max(duration_s, ctl.duration_s)
    t_end = max(m.sim.duration_s, span + ctl.ready_timeout_s) if flyable else m.sim.duration_s
    t = np.concatenate([np.linspace(0.0, t_end, 4001), [tgt.start_time_s, tgt.start_time_s + tgt.ramp_s]])
    with np.errstate(all="ignore"):
        pos, vel, _ = target_state(tgt, t)
        ext = np.zeros(3)
        ext[:d] = _extent_m(m.capture.P_array, m.capture.c**2)
    pts = pos if tgt.kind != "waypoints" else np.vstack([pos, np.asarray(tgt.waypoints_enu_m, dtype=float)])
    far = float(np.max(np.hypot(pts[:, 0], pts[:, 1]))) + float(max(ext[0], ext[1]))
    if not far <= radius:
        out.append(("target", f"the target's path with the containment ellipsoid around it reaches {far:.4g} m from "
                    f"the origin within {t_end:g} s, beyond control.geofence_radius_m = {radius:g} m"))
    if d == 3 or ctl.altitude_m is None:
        top = float(np.max(pts[:, 2])) + float(ext[2])
        if not top <= ceiling:
            out.append(("target", f"the target's path with the containment ellipsoid around it reaches "
                        f"z = {top:.4g} m, above control.geofence_ceiling_m = {ceiling:g} m"))
    if d == 3 and flyable:
        low = float(np.min(pts[:, 2])) - float(ext[2])
        if not low > 0.0:
            out.append(("target", f"the containment ellipsoid around the target reaches z = {low:.4g} m: "
                        "vehicles capturing in 3-D would be flown into the ground (z = 0)"))
    v_max = float(np.max(np.linalg.norm(vel, axis=1)))
    lim, lim_key = (ctl.max_speed_m_s, "control.max_speed_m_s")
    if not flyable:
        lim, lim_key = m.sim.speed_max_m_s, "sim.speed_max_m_s"
    if not v_max < lim:
        out.append(("target", f"the target moves at up to {v_max:.4g} m/s, not slower than {lim_key} = {lim:g} m/s: "
                    "the vehicles could not keep up"))
    # spawn points
    f = m.fleet
    boxes = [("fleet", f.box_min_enu_m, f.box_max_enu_m)] + [
        (f"fleet.groups[{k}]", g.box_min_enu_m, g.box_max_enu_m) for k, g in enumerate(f.groups)
    ]
    for key, lo, hi in boxes:
        for ax in range(3):
            if lo[ax] > hi[ax]:
                out.append((f"{key}.box_min_enu_m", f"must be <= box_max_enu_m ({lo[ax]:g} > {hi[ax]:g})"))
                break
    spawn: list[tuple[str, list[float]]] = []
    if f.positions_enu_m is not None:
        spawn = [(f"fleet.positions_enu_m[{i}]", p) for i, p in enumerate(f.positions_enu_m)]
    elif f.groups:
        spawn = [(f"fleet.groups[{k}]", c) for k, g in enumerate(f.groups) for c in _corners(g.box_min_enu_m,
                                                                                               g.box_max_enu_m)]
    else:
        spawn = [("fleet.box_max_enu_m", c) for c in _corners(f.box_min_enu_m, f.box_max_enu_m)]
    for key, p in spawn:
        if math.hypot(p[0], p[1]) > radius or not -ceiling <= p[2] <= ceiling:
            out.append((key, f"spawn point {[round(x, 3) for x in p]} lies outside the geofence "
                        f"(control.geofence_radius_m = {radius:g} m, control.geofence_ceiling_m = {ceiling:g} m)"))
            break
    # airframes the simulator (or the offline quadrotor model) will load
    airframes = [("sim.airframe", m.sim.airframe)] + ([("sitl.airframe", m.sitl.airframe)] if m.sitl else [])
    for key, name in airframes:
        err = _airframe_error(name)
        if err is not None:
            out.append((key, err))
    # sysids, link faults, outage windows
    sysids = [v.sysid for v in m.vehicles if v.sysid is not None]
    for i, v in enumerate(m.vehicles):
        if v.sysid is not None and sysids.count(v.sysid) > 1:
            out.append((f"vehicles[{i}].sysid", f"sysid {v.sysid} is given to more than one vehicle"))
            break
    windows: list[tuple[str, list[float]]] = [(f"sensing.outages_s[{k}]", w) for k, w in enumerate(m.sensing.outages_s)]
    if m.sitl is not None:
        for k, lf in enumerate(m.sitl.faults):
            if lf.vehicle >= f.count:
                out.append((f"sitl.faults[{k}].vehicle", f"vehicle {lf.vehicle} out of range 0..{f.count - 1}"))
            windows += [(f"sitl.faults[{k}].outages_s[{j}]", w) for j, w in enumerate(lf.outages_s)]
    for key, (t0, t1) in windows:
        if not t0 < t1:
            out.append((key, f"[{t0:g}, {t1:g}]: the start must be before the end"))
    lo_w, hi_w = m.sensing.random_outage_window_s
    if lo_w > hi_w:
        out.append(("sensing.random_outage_window_s", f"[{lo_w:g}, {hi_w:g}]: the start must not be after the end"))
    out += _key_errors(m)
    return out


def _key_errors(m: Mission) -> list[tuple[str, str]]:
    """Per-vehicle key files: readable 32-byte files (unless ``security.create_key``), and one key per link."""
    from swarmgcs.config import vehicle_key_files
    from swarmgcs.mavlink.keys import KeyFileError, read_key_file

    out: list[tuple[str, str]] = []
    if not m.vehicles:
        return out
    files = vehicle_key_files(m)
    first_on_url: dict[str, int] = {}
    for i, v in enumerate(m.vehicles):
        key = f"vehicles[{i}].mavlink_key_file"
        if v.mavlink_key_file is not None and not m.security.create_key:
            try:
                read_key_file(v.mavlink_key_file)
            except KeyFileError as err:
                out.append((key, str(err)))
        j = first_on_url.setdefault(v.url, i)
        if j != i and _same_path(files[i]) != _same_path(files[j]):
            out.append((key, f"{files[i]!s}: vehicles[{j}] shares url {v.url} and signs with {files[j]!s}: one link "
                             "signs with one key (give the vehicles their own ports, or the same key)"))
    return out


def _same_path(p: str | None) -> str | None:
    return None if p is None else str(Path(p).expanduser().resolve())


def _airframe_error(name: str) -> str | None:
    """Why sitl_stub could not load this airframe, or None."""
    from swarmgcs.scenario.airframe import AirframeError, load_airframe

    try:
        load_airframe(name)
    except AirframeError as err:
        return str(err)
    except (OSError, ValueError, RecursionError) as err:
        return f"airframe {name[:60]!r}: cannot be loaded ({type(err).__name__})"
    return None


def _corners(lo: Sequence[float], hi: Sequence[float]) -> list[list[float]]:
    return [[(lo, hi)[(k >> ax) & 1][ax] for ax in range(3)] for k in range(8)]


def check_initial_positions(mission: Mission, source: str) -> None:
    """Explicit ``fleet.positions_enu_m``: none inside the distancing ellipsoid of a 3-D double-integrator
    run, no two the same. Raises ConfigError naming the key."""
    from swarmgcs.config import ConfigError

    pos = mission.fleet.positions_enu_m
    if pos is None:
        return
    d = mission.capture.dim
    P = mission.capture.P_array
    tgt = np.asarray(mission.target.pos_enu_m[:d])
    if mission.target.kind == "hypotrochoid":
        tgt = np.array([mission.target.amp1_m + mission.target.amp2_m, 0.0, mission.target.pos_enu_m[2]])[:d]
    for i, p in enumerate(pos):
        z = np.asarray(p[:d]) - tgt
        if d == 3 and mission.sim.model == "double_integrator" and float(z @ P @ z) <= 1.0:
            raise ConfigError(
                f"{source}: fleet.positions_enu_m[{i}]: starts inside the distancing ellipsoid "
                f"(s = {float(z @ P @ z):.3f} <= 1)"
            )
    pts = np.asarray(pos)
    for i in range(len(pts)):
        for j in range(i + 1, len(pts)):
            if np.linalg.norm(pts[i] - pts[j]) < 1e-6:
                raise ConfigError(f"{source}: fleet.positions_enu_m[{j}]: same position as [{i}]")
