"""The live view's data: one JSON-able snapshot of the fleet, built from what the supervisor has.

Pure functions of read-only data (no I/O, nothing awaited): :func:`ellipse_axes` gives the planar
section of the capture ellipsoid ``zᵀPz = s`` through the target (the x–y block of P), as the semi-
axes and rotation a canvas draws; :func:`build_snapshot` reads a :class:`~swarmgcs.supervisor.Supervisor`
(vehicles, target, events) and returns the dict the page renders.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from swarmgcs.capture import ellipsoidal_distance

if TYPE_CHECKING:
    from swarmgcs.supervisor import Supervisor

__all__ = ["EVENTS_PER_SNAPSHOT", "build_hello", "build_snapshot", "ellipse_axes", "levels"]

EVENTS_PER_SNAPSHOT = 40
"""The newest events carried by every snapshot (each with its index, so a page appends only new ones)."""


def ellipse_axes(P: np.ndarray, s: float) -> dict[str, float]:
    """Semi-axes (m) and rotation (rad, from +x/east) of the ellipse {z ∈ R²: zᵀ P_xy z = s}.

    ``P_xy`` is the x–y block of P: the section of the ellipsoid through the target's horizontal
    plane (for a planar mission it is P itself)."""
    pxy = np.asarray(P, dtype=float)[:2, :2]
    lam, vec = np.linalg.eigh(0.5 * (pxy + pxy.T))
    a = math.sqrt(s / float(lam[0]))  # the smaller eigenvalue gives the longer axis
    b = math.sqrt(s / float(lam[1]))
    return {"a_m": a, "b_m": b, "rot_rad": math.atan2(float(vec[1, 0]), float(vec[0, 0]))}


def levels(alpha: float, c: float) -> dict[str, float]:
    """The three level sets of s = zᵀPz the page draws: distancing, balance, containment."""
    return {"distancing": 1.0, "balance": 1.0 + 1.0 / alpha, "containment": c * c}


def build_hello(sup: Supervisor, authorised: bool, rate_hz: float) -> dict[str, Any]:
    """The first message to a page: what does not change during the run."""
    cap = sup.mission.capture
    lv = levels(cap.alpha, cap.c)
    P = np.asarray(sup.params.P, dtype=float)
    return {
        "type": "hello",
        "mission": sup.mission.name,
        "dim": sup.d,
        "vehicles": [f"uav{i}" for i in sup.owned],
        "ids": list(sup.owned),
        "levels": lv,
        "ellipses": {name: ellipse_axes(P, s) for name, s in lv.items()},
        "authorised": authorised,
        "rate_hz": rate_hz,
        "speed": sup.speed,
    }


def _heading_enu_rad(v: Any) -> float | None:
    """Heading in the mission frame (rad from +x/east, counter-clockwise) from the vehicle's yaw."""
    link, frame = v.link, v.frame
    att = link.state.attitude if link is not None else None
    if att is None or frame is None:
        return None
    ned = np.array([math.cos(att.yaw_rad), math.sin(att.yaw_rad), 0.0])
    enu = frame.vec_to_enu(ned)
    return math.atan2(float(enu[1]), float(enu[0]))


def _num(x: float | None, nd: int = 3) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


def build_snapshot(sup: Supervisor, seq: int) -> dict[str, Any]:
    """The fleet now: target, vehicles (position, heading, state, mode, armed, link age, s,
    distance, battery) and the newest events. Costs one vectorised s for the fleet."""
    tgt = sup.target_now()
    d = sup.d
    rows: list[dict[str, Any]] = []
    pos_list: list[np.ndarray] = []
    with_pos: list[int] = []
    for v in sup.vehicles:
        link = v.link
        st = link.state if link is not None else None
        m = v.measured_enu(max_age_s=math.inf)
        row: dict[str, Any] = {
            "id": v.index,
            "name": v.name,
            "state": str(v.phase),
            "mode": st.heartbeat.mode_name if st is not None and st.heartbeat is not None else None,
            "armed": bool(st.armed) if st is not None else False,
            "link_age_s": _num(st.heartbeat_age_s * sup.speed, 2) if st is not None else None,
            "battery": (st.battery.remaining_pct / 100.0)
            if st is not None and st.battery is not None and st.battery.remaining_pct is not None
            else None,
            "pos_enu_m": None,
            "heading_rad": None,
            "s": None,
            "dist_m": None,
        }
        if m is not None:
            row["pos_enu_m"] = [round(float(x), 3) for x in m[0]]
            row["heading_rad"] = _num(_heading_enu_rad(v))
            pos_list.append(m[0])
            with_pos.append(len(rows))
        rows.append(row)
    target = None
    if tgt is not None:
        target = {
            "pos_enu_m": [round(float(x), 3) for x in tgt[0]],
            "vel_enu_m_s": [round(float(x), 3) for x in tgt[1]],
        }
        if pos_list:
            pos = np.array(pos_list)
            z = pos[:, :d] - tgt[0][:d]
            s_all = np.atleast_1d(ellipsoidal_distance(z, sup.params.P))
            dist = np.linalg.norm(pos - tgt[0], axis=1)
            for k, r in enumerate(with_pos):
                rows[r]["s"] = _num(float(s_all[k]), 4)
                rows[r]["dist_m"] = _num(float(dist[k]), 2)
    events = sup.stats.events
    total = len(events)
    first = max(0, total - EVENTS_PER_SNAPSHOT)
    judge = sup.mon_truth if sup.mon_truth.last_s else sup.mon_est
    return {
        "type": "snapshot",
        "seq": seq,
        "t_s": round(sup.sim_now(), 3),
        "target": target,
        "vehicles": rows,
        "events_total": total,
        "events": [{"i": first + k, **e} for k, e in enumerate(events[first:])],
        "violations": judge.violations,
        "settle_time_s": judge.settle_time_s,
        "capture_started": sup.capture_started is not None,
    }


def json_default(obj: Any) -> Any:
    """msgspec ``enc_hook`` of the live view and Foxglove: numpy and sets as JSON, anything else as text."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, set | frozenset | tuple):
        return list(obj)
    return str(obj)
