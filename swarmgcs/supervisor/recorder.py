"""The recorder sinks of the samples: each vehicle's telemetry sample (flight log ``/vehicle/<i>/telemetry``
and MQTT ``state``), the truth and target channels of the flight log, and the sensed target
estimates (flight log ``/vehicle/<i>/estimate``; their audit against truth as events). The events
themselves are fanned out by ``SupervisorCore._event``."""

from __future__ import annotations

import math

import numpy as np

from swarmgcs.capture import ellipsoidal_distance
from swarmgcs.mission import VehicleMission
from swarmgcs.supervisor.core import SupervisorCore, _finite


class Recorder(SupervisorCore):
    """What the monitor records every sample (the module docstring)."""

    def _audit_estimates(self) -> None:
        """Sensing: each vehicle's target estimate against the simulator's truth (when there is one):
        errors beyond b_v, b_a become events; estimates go to the flight log."""
        if self.sensed is None:
            return
        tt = self.truth.target.value if self.truth is not None else None
        if tt is not None and self.truth is not None and self.truth.target.age_s() * self.speed < 1.0:
            for vid, ev in self.sensed.audit(tt):
                self._event(ev.kind, vid, dict(ev.detail))
        fl = self.flightlog
        if fl is None:
            return
        now = self.sim_now()
        for v in self.vehicles:
            est = self.sensed.estimate(v.index, now)
            if est is None:
                continue
            fl.write(
                f"/vehicle/{v.index}/estimate",
                now,
                {
                    "target_pos_enu_m": est.pos_enu_m.tolist(),
                    "target_vel_enu_m_s": est.vel_enu_m_s.tolist(),
                    "target_acc_enu_m_s2": est.acc_enu_m_s2.tolist(),
                    "track": est.track.name,
                    "bound_vel_m_s": _finite(est.bound_vel_m_s),
                    "bound_acc_m_s2": _finite(est.bound_acc_m_s2),
                    "age_s": _finite(est.age_s),
                },
            )

    def _log_sample(self, tgt: tuple[np.ndarray, np.ndarray, np.ndarray] | None) -> None:
        fl = self.flightlog
        tm = self.telemetry
        t = self.sim_now()
        rows: list[tuple[VehicleMission, tuple[np.ndarray, np.ndarray], bool]] = []
        for v in self.vehicles:
            m = v.measured_enu(max_age_s=math.inf)
            if m is None or v.link is None:
                continue
            due = tm is not None and tm.state_due(v.index)
            if fl is not None or due:
                rows.append((v, m, due))
        s_all: list[float | None] = [None] * len(rows)
        if tgt is not None and rows:
            d = self.d
            z = np.array([m[0][:d] for _, m, _ in rows]) - tgt[0][:d]
            s_all = ellipsoidal_distance(z, self.params.P).tolist()
        for (v, m, due), sval in zip(rows, s_all, strict=True):
            assert v.link is not None
            st = v.link.state
            rec = {
                "pos_enu_m": m[0].tolist(),
                "vel_enu_m_s": m[1].tolist(),
                "s": sval,
                "mode": st.heartbeat.mode_name if st.heartbeat else None,
                "armed": st.armed,
                "mission_state": str(v.phase),
                "link_age_s": _finite(st.heartbeat_age_s * self.speed),
                "battery": (st.battery.remaining_pct / 100.0)
                if st.battery is not None and st.battery.remaining_pct is not None
                else None,
            }
            if fl is not None:
                fl.write(f"/vehicle/{v.index}/telemetry", t, rec)
            if tm is not None and due:
                tm.publish_state(v.index, {"sim_t_s": t, **rec})
        if fl is None:
            return
        if self.truth is not None:
            tv = self._truth_target()
            if tv is not None:
                fl.write("/target/truth", t, {"pos_enu_m": list(tv.pos_enu_m), "vel_enu_m_s": list(tv.vel_enu_m_s)})
            for i, box in enumerate(self.truth.vehicles):
                vt = box.value
                if vt is not None:
                    fl.write(
                        f"/vehicle/{i}/truth", t, {"pos_enu_m": list(vt.pos_enu_m), "vel_enu_m_s": list(vt.vel_enu_m_s)}
                    )
        elif tgt is not None:
            fl.write("/target/estimate", t, {"pos_enu_m": tgt[0].tolist(), "vel_enu_m_s": tgt[1].tolist()})
