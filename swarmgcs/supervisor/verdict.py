"""The verdict: the figures of summary.json from the monitors, the vehicles, the inputs and the
outputs (:meth:`Verdict.summary`), and the minimal verdict written when those cannot be computed."""

from __future__ import annotations

import collections
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from swarmgcs.mavlink.connection import rejected_summary
from swarmgcs.mission import Phase, VehicleMission
from swarmgcs.supervisor.core import SupervisorCore

if TYPE_CHECKING:
    from swarmgcs.supervisor.fleet import Supervisor


class Verdict(SupervisorCore):
    """summary.json's figures (the module docstring)."""

    def summary(self) -> dict[str, Any]:
        judged_on = "truth" if self.truth is not None and self.mon_truth.samples else "telemetry"
        judge = self.mon_truth if judged_on == "truth" else self.mon_est
        lost = [v.index for v in self.vehicles if v.phase is Phase.LOST]
        failed = [v.index for v in self.vehicles if v.phase in (Phase.FAILED, Phase.FAILSAFE)]
        jit = np.asarray(self.stats.tick_jitter_s) * 1000.0
        jit_all = np.asarray(self.stats.all_tick_jitter_s) * 1000.0
        out: dict[str, Any] = {
            "mission": self.mission.name,
            "judged_on": judged_on,
            **judge.summary(),
            "vehicles_lost": len(lost),
            "vehicles_failed": len(failed),
            "setpoint_mode": self.mission.control.setpoint_mode,
            "setpoint_rate_hz": {v.name: _rate(v) for v in self.vehicles},
            "loop_jitter_ms_p50": float(np.percentile(jit, 50)) if jit.size else None,
            "loop_jitter_ms_p99": float(np.percentile(jit, 99)) if jit.size else None,
            "loop_jitter_ms_p99_whole_run": float(np.percentile(jit_all, 99)) if jit_all.size else None,
            "loop_jitter_ticks": {"capture": int(jit.size), "whole_run": int(jit_all.size)},
            "vehicles": {
                v.name: {
                    "sysid": v.sysid,
                    "final_phase": str(v.phase),
                    "error": v.error,
                    "reattached": v.reattached,
                    "limit_active_ticks": v.limit_ticks,
                }
                for v in self.vehicles
            },
            "telemetry_estimate": self.mon_est.summary(),
            "target_stale_ticks": self.stats.target_stale_ticks,
            "peer_stale_ticks": self.stats.peer_stale_ticks,
            "target_source": self.target_kind,
            "no_target": self.no_target,
            "target": getattr(self.target_src, "summary", lambda: None)(),
            "estimation": self.sensed.summary()
            if self.sensed is not None
            else {"source": "truth", "errors": self.mission.estimation.errors},
            "neighbors": self.mission.sensing.neighbors,
            "target_lost_ticks": {f"uav{k}": n for k, n in sorted(self.stats.lost_target_ticks.items())},
            "owned": list(self.owned),
            "agent": self.agent,
            "peers_heard": self.peers.heard() if self.peers is not None else None,
            "zenoh_rejected": self.truth.rejected() if self.truth is not None else 0,
            "zenoh_rejected_by_reason": {  # swarmgcs/bus.py: malformed, future, out_of_order (+ resync events)
                "truth": self.truth.rejected_by_reason() if self.truth is not None else {},
                "peers": self.peers.rejected_by_reason() if self.peers is not None else {},
            },
            "mavlink_rejected": rejected_summary({v.name: v.link for v in self.vehicles},
                                                 [v.conn for v in self.vehicles]),
            "security": self._security_summary(),  # links authenticated, rejections (docs/security.md)
            "mqtt": None
            if self.telemetry is None
            else {k: getattr(self.telemetry.stats, k) for k in _MQTT_STATS},
            "events": self.stats.events[-500:],
            "speed": self.speed,
            "run_dir": str(self.run_dir),
        }
        fm = self.mon_flight
        out["capture_end_s"] = self.capture_end_s
        out["capture_phase"] = {k: out[k] for k in ("min_ellipsoidal_distance", "distancing_violations",
                                                    "min_separation_m", "samples")}  # fmt: skip
        out["flight"] = {
            "judged_on": "truth" if self._flight_on_truth else "telemetry",
            "min_ellipsoidal_distance": fm.min_s if math.isfinite(fm.min_s) else None,
            "distancing_violations": fm.violations,
            "min_separation_m": fm.min_separation_m if math.isfinite(fm.min_separation_m) else None,
            "samples": fm.samples,
        }
        out["success"] = bool(
            out["captured"] and out["distancing_violations"] == 0 and fm.violations == 0 and not lost and not failed
        )
        return out

    def _security_summary(self) -> dict[str, Any]:
        z, mq = self.mission.zenoh, self.mission.mqtt
        by_sender: dict[str, dict[str, int]] = {}
        if self.truth is not None:
            by_sender.update(self.truth.rejected_by_sender())
        if self.peers is not None:
            by_sender.update(self.peers.rejected_by_sender())
        conns = {v.conn.name: v.conn for v in self.vehicles}
        sig = {url: c.signing_summary() for url, c in conns.items()}
        rejected: collections.Counter[str] = collections.Counter()
        for c in sig.values():
            rejected.update(c.get("rejected", {}))
        return {
            "mavlink": {"links": len(sig), "signed_links": sum(bool(c["signed"]) for c in sig.values()),
                        "key_files": {url: self.key_files.get(url) for url in sig},
                        "rejected": dict(sorted(rejected.items())),
                        "unsigned_used": sum(int(c.get("unsigned_used", 0)) for c in sig.values())},
            "zenoh": {"tls": z.tls is not None, "usrpwd": z.user is not None, "accepts_users": z.users_file is not None,
                      "rejected_sender": sum(sum(d.values()) for d in by_sender.values()),
                      "rejected_by_sender": by_sender},
            "mqtt": None if mq is None else {"tls": mq.tls is not False, "client_cert": bool(
                getattr(mq.tls, "cert", None)), "password": mq.username is not None},
        }


def _minimal_summary(sup: Supervisor) -> dict[str, Any]:
    """The verdict's keys when the full summary could not be computed."""
    return {
        "mission": sup.mission.name,
        "judged_on": "telemetry",
        "captured": False,
        "settle_time_s": None,
        "min_ellipsoidal_distance": None,
        "distancing_violations": 0,
        "vehicles_lost": sum(1 for v in sup.vehicles if v.phase is Phase.LOST),
        "vehicles_failed": sum(1 for v in sup.vehicles if v.phase in (Phase.FAILED, Phase.FAILSAFE)),
        "vehicles": {v.name: {"sysid": v.sysid, "final_phase": str(v.phase), "error": v.error} for v in sup.vehicles},
        "events": sup.stats.events[-500:],
        "run_dir": str(sup.run_dir),
        "success": False,
    }


_MQTT_STATS = ("published", "dropped", "queued", "reconnects", "connects", "commands_expired", "commands_superseded")


def _rate(v: VehicleMission) -> float:
    """Capture setpoints per sim second, between the vehicle's first and last one."""
    if v.first_setpoint_t is None or v.last_setpoint_t is None or v.setpoints_sent < 2:
        return 0.0
    span = v.last_setpoint_t - v.first_setpoint_t
    return round((v.setpoints_sent - 1) / span, 2) if span > 0 else 0.0
