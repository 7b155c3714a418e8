"""The control loop: every control tick, the fleet's measurements and the target estimate to the one
controller (``swarmgcs/capture/controller.py``), its setpoints mapped to each vehicle's NED frame and
handed to the vehicles' setpoint streams; vehicles in EGRESS flown away from the target by the
controller's egress step; the fleet's states shared with the sensing inputs and the peers."""

from __future__ import annotations

import asyncio

import numpy as np

from swarmgcs.capture.controller import Measured, Neighbours, TargetEstimate, egress_step
from swarmgcs.frames import FrameStack
from swarmgcs.inputs import PeerStates
from swarmgcs.mavlink import LocalNedSetpoint
from swarmgcs.mission import Phase, VehicleMission
from swarmgcs.supervisor.core import SupervisorCore


class ControlLoop(SupervisorCore):
    """The ``fleet.capture`` task of :class:`~swarmgcs.supervisor.Supervisor` (the module docstring)."""

    async def capture_loop(self) -> None:
        rate = self.mission.control.rate_hz
        period = 1.0 / (rate * self.speed)
        loop = asyncio.get_running_loop()
        nxt = loop.time()
        target_lost_reported = False
        peers_lost: set[int] = set()  # the peers of this episode of peers_lost
        last_sim = self.sim_now()
        while True:  # cancelled once every mission has ended (EGRESS outlives the capture phase)
            self._ticked.set()
            nxt += period
            delay = nxt - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            now = loop.time()
            late = now - nxt
            if late > period:  # missed ticks are skipped, not bunched
                nxt = now
            self.stats.ticks += 1
            self.stats.all_tick_jitter_s.append(max(late, 0.0))
            sim = self.sim_now()
            # the reference model integrates the simulator's elapsed time (bounded around nominal)
            dt_sim = min(max(sim - last_sim, 0.25 / rate), 4.0 / rate)
            last_sim = sim
            self._share_states(sim)
            leaving = [v for v in self.vehicles if v.phase is Phase.EGRESS and v.stream is not None]
            if leaving:
                self._egress_tick(leaving)
            active = [v for v in self.vehicles if v.phase is Phase.CAPTURE and v.stream is not None]
            if not active or self.ctx.capture_over.is_set():
                continue
            self.stats.tick_jitter_s.append(max(late, 0.0))  # a tick that controls vehicles
            unknown = self._peers_unknown()  # peers in capture whose state went stale
            if unknown:
                self.stats.peer_stale_ticks += 1
                if not peers_lost:
                    self._event("peers_lost", -1, {"peers": unknown})
                peers_lost.update(unknown)
            elif peers_lost:  # heard again, or silent for so long that they are taken as gone
                gone = self._peer_age_limits()[1]
                assert self.peers is not None
                dead = sorted(j for j in peers_lost if self.peers.peers[j].age_s() > gone)
                if dead:
                    self._event("peers_gone", -1, {"peers": dead})
                else:
                    self._event("peers_regained", -1, {})
                peers_lost = set()
            if self.target_from_sensing:
                if unknown:
                    self._hold_all(active)
                    continue
                self._tick(active, None, dt_sim)
                continue
            tgt = self.target_now()
            if tgt is None:
                self.stats.target_stale_ticks += 1
                if not target_lost_reported:
                    self._event("target_lost", -1, {"coast_s": self.mission.sensing.coast_s})
                    target_lost_reported = True
                continue  # no update: each stream's stale guard holds its vehicle
            if target_lost_reported:
                self._event("target_regained", -1, {})
                target_lost_reported = False
            if unknown:
                self._hold_all(active)
                continue
            self._tick(active, tgt, dt_sim)

    def _peers_unknown(self) -> list[int]:
        """Agent: the peers whose vehicle may be close and moving but whose position is not known:
        last heard in capture, and silent for longer than the neighbour term's freshness bound
        (:meth:`_peer_age_limits`) but not yet for as long as it takes to declare a peer gone.
        While there is one, this process holds its vehicles (a router outage: every agent holds
        within that bound, instead of flying on without its neighbours' repulsion). Empty without
        peers or with neighbours from relative sensing."""
        if self.peers is None or self.neighbors_from_sensing:
            return []
        fresh, gone = self._peer_age_limits()
        out = []
        for j, box in self.peers.peers.items():
            m = box.value
            if m is not None and m.phase in _AIRBORNE and fresh < box.age_s() <= gone:
                out.append(j)
        return out

    def _peer_age_limits(self) -> tuple[float, float]:
        """(fresh, gone) in wall seconds: a peer's state enters the neighbour term at its shared
        position while it is at most ``fresh`` old (0.3 s of sim time, at least 0.25 s); older than
        ``gone`` (twice the link timeout, at least 2 s: ``PeerStates.stale_after_s``, the bound
        after which a peer no longer counts for the fleet's start and end of capture) it enters as
        a fixed obstacle at its last position: its agent is dead or cut off, and its vehicle is in
        its autopilot's offboard-loss failsafe or held by its own agent, near where it was last
        heard."""
        return max(0.3 / self.speed, 0.25), PeerStates.stale_after_s(self.ctx.link_timeout_wall_s())

    def _hold_all(self, vs: list[VehicleMission]) -> None:
        for v in vs:
            assert v.stream is not None
            v.stream.update(v._hold_setpoint())

    def _share_states(self, sim_t: float) -> None:
        """Every control tick: own telemetry to the sensing inputs (each measurement is placed from
        the vehicle's position at its time) and to the peers (``uav/<id>/state``)."""
        if self.sensed is None and self.peers is None:
            return
        fresh = max(0.3 / self.speed, 0.05)
        for v in self.vehicles:
            m = v.measured_enu(max_age_s=fresh)
            if m is None:
                continue
            if self.sensed is not None:
                self.sensed.push_own(v.index, sim_t, m[0], m[1])
            if self.peers is not None:
                self.peers.publish(v.index, sim_t, m[0], m[1], str(v.phase), captured=self._own_captured)

    def _tick(self, active: list[VehicleMission], tgt: tuple[np.ndarray, ...] | None, dt_sim: float) -> None:
        """One control tick: the fleet's arrays to the controller (swarmgcs.capture.controller),
        its setpoints to the vehicles; a vehicle without a usable estimate holds."""
        d, n = self.d, self.n
        fresh = max(0.3 / self.speed, 0.05)
        pos = np.full((n, d), np.nan)
        vel = np.full((n, d), np.nan)
        asked = np.zeros(n, dtype=bool)
        for v in active:
            m = v.measured_enu(max_age_s=fresh)
            if m is not None:
                pos[v.index], vel[v.index] = m[0][:d], m[1][:d]
                asked[v.index] = True
        if not asked.any():
            return
        vs = [v for v in active if asked[v.index]]
        idx = np.array([v.index for v in vs])
        now = self.sim_now()
        if tgt is None:  # the target from each vehicle's own relative sensing
            assert self.sensed is not None
            est = self.sensed.targets(idx.tolist(), now)
            pT, vT, aT = (np.full((n, d), np.nan) for _ in range(3))
            usable = np.zeros(n, dtype=bool)
            bound = np.zeros(n)
            pT[idx], vT[idx], aT[idx] = est.pos_enu_m[:, :d], est.vel_enu_m_s[:, :d], est.acc_enu_m_s2[:, :d]
            usable[idx], bound[idx] = est.usable, est.bound_vel_m_s
            target = TargetEstimate(pT, vT, aT, usable=usable, bound_vel_m_s=bound)
            for vid in idx[~est.usable].tolist():  # estimate lost beyond coast_s: hold (event raised)
                self.stats.lost_target_ticks[vid] = self.stats.lost_target_ticks.get(vid, 0) + 1
        else:
            target = TargetEstimate(*(a[:d] for a in tgt))
        sp, flags, self.ctl_state = self.controller.step(
            self.ctl_state, Measured(pos, vel, active=asked), target, self._neighbours(idx, now), dt_sim
        )
        for v in vs:
            if flags.hold[v.index]:
                assert v.stream is not None
                v.stream.update(v._hold_setpoint())
            elif flags.limited[v.index]:
                v.limit_ticks += 1
        go = [v for v in vs if flags.commanded[v.index]]
        if go:
            gi = np.array([v.index for v in go])
            self._send_all(go, sp.vel_m_s[gi], sp.acc_m_s2[gi])

    def _egress_tick(self, vs: list[VehicleMission]) -> None:
        """EGRESS: each vehicle flown away from the target by the controller's egress step until
        the target cannot reach it before it has landed and disarmed; then it may land."""
        d = self.d
        fresh = max(0.3 / self.speed, 0.05)
        rows = [(v, m) for v in vs if (m := v.measured_enu(max_age_s=fresh)) is not None]
        target = self._target_for([v for v, _ in rows]) if rows else None
        if not rows or target is None:
            for v in vs:
                assert v.stream is not None
                v.stream.update(v._hold_setpoint())
            return
        x = np.array([m[0][:d] for _, m in rows])
        vel = np.array([m[1][:d] for _, m in rows])
        horizon = np.array([
            max(float(m[0][2]) - (v.frame.t_enu_m[2] if v.frame is not None else 0.0), 0.0) / LAND_SPEED_M_S
            + LAND_OVERHEAD_S for v, m in rows
        ])  # fmt: skip
        speed = min(EGRESS_SPEED_M_S, self.mission.control.max_speed_m_s)
        sp, ok, clear = egress_step(self.controller.config, Measured(x, vel), target, speed, horizon)
        dist = np.linalg.norm(x - np.broadcast_to(np.asarray(target.pos_m, dtype=float), x.shape), axis=-1)
        go = []
        for k, (v, _) in enumerate(rows):
            if clear[k] and not v.egress_clear.is_set():
                v.egress_clear.set()
                self._event("egress_clear", v.index, {"distance_m": round(float(dist[k]), 2),
                                                      "landing_s": round(float(horizon[k]), 1)})  # fmt: skip
            if ok[k] and not clear[k]:
                go.append(k)
            else:
                assert v.stream is not None
                v.stream.update(v._hold_setpoint())
        if go:
            # planar capture: descend to EGRESS_ALT_M above home on the way out (s is planar; the
            # landing that is left is short, so the clearance it needs is small)
            low = np.array([(v.frame.t_enu_m[2] if v.frame is not None else 0.0) + EGRESS_ALT_M for v, _ in rows])
            alt = np.minimum(low, self.altitude_enu_m) if d == 2 and self.altitude_enu_m is not None else None
            self._send_all([rows[k][0] for k in go], sp.vel_m_s[go], sp.acc_m_s2[go], None if alt is None else alt[go])

    def _neighbours(self, idx: np.ndarray, now: float) -> Neighbours | None:
        """Where the neighbour term h_i of eq. 5 comes from: sensed neighbours, or positions (our
        own vehicles' telemetry, plus the peers' shared states when other processes fly them)."""
        if self.neighbors_from_sensing:
            assert self.sensed is not None
            off, valid = self.sensed.neighbor_offsets(idx.tolist(), now)
            full = np.zeros((self.n, *off.shape[1:]))
            fvalid = np.zeros((self.n, *valid.shape[1:]), dtype=bool)
            full[idx], fvalid[idx] = off, valid
            return Neighbours(offsets_m=full[..., : self.d], valid=fvalid)
        if self.peers is None:
            return None
        fresh, gone = self._peer_age_limits()
        rows = []
        for box in self.peers.peers.values():
            m = box.value
            if m is None or m.phase not in _AIRBORNE:
                continue
            age = box.age_s()
            if age <= fresh or age > gone:  # in between: unknown, the capture loop holds (_peers_unknown)
                rows.append(m.pos_enu_m)
        return Neighbours(others_pos_m=np.asarray(rows, dtype=float).reshape(-1, 3)[:, : self.d])

    def _send_all(
        self, vs: list[VehicleMission], vel_enu: np.ndarray, acc_enu: np.ndarray, alt_enu_m: np.ndarray | None = None
    ) -> None:
        """One tick's setpoints: mapped to each vehicle's NED frame in one operation, then sent
        (and logged) vehicle by vehicle. Planar capture holds the mission altitude in each frame."""
        d = self.d
        k = len(vs)
        vframes = [v.frame for v in vs if v.frame is not None]
        assert len(vframes) == k
        frames = self._frames
        if frames is None or not frames.same(vframes):  # stacked again only when the fleet changes
            frames = self._frames = FrameStack(vframes)
        va = np.zeros((k, 2, 3))  # (vehicle, velocity/acceleration, ENU axis)
        va[:, 0, :d] = vel_enu
        va[:, 1, :d] = acc_enu
        va_ned = frames.vecs_to_ned(va).tolist()
        vel_log = va[:, 0].tolist()
        acc_log = va[:, 1].tolist()
        z_ned: list[float] = []
        if d == 2:
            assert self.altitude_enu_m is not None
            alt = np.full(k, self.altitude_enu_m) if alt_enu_m is None else np.asarray(alt_enu_m, dtype=float)
            pts = np.zeros((k, 3))
            pts[:, 2] = alt
            z_ned = frames.points_to_ned(pts)[:, 2].tolist()
        now = self.sim_now()
        fl = self.flightlog
        mode = self.mission.control.setpoint_mode
        pos_log = None if self.altitude_enu_m is None else [None, None, self.altitude_enu_m]
        alt_log = None if alt_enu_m is None or d != 2 else np.asarray(alt_enu_m, dtype=float).tolist()
        for row, v in enumerate(vs):
            assert v.stream is not None
            vn, an = va_ned[row]
            if d == 2:
                sp = LocalNedSetpoint(
                    pos_ned_m=(None, None, z_ned[row]),
                    vel_ned_m_s=(vn[0], vn[1], None),
                    acc_ned_m_s2=(an[0], an[1], None),
                )
            else:
                sp = LocalNedSetpoint(vel_ned_m_s=(vn[0], vn[1], vn[2]), acc_ned_m_s2=(an[0], an[1], an[2]))
            v.stream.update(sp)
            v.setpoints_sent += 1
            if v.first_setpoint_t is None:
                v.first_setpoint_t = now
            v.last_setpoint_t = now
            if fl is not None:
                fl.write(
                    f"/vehicle/{v.index}/setpoint",
                    now,
                    {"vel_enu_m_s": vel_log[row], "acc_enu_m_s2": acc_log[row],
                     "pos_enu_m": pos_log if alt_log is None else [None, None, alt_log[row]],
                     "setpoint_mode": mode},
                )  # fmt: skip


# PX4 defaults the egress clearance is sized with (the take-off gate's: controller.takeoff_horizon_s)
LAND_SPEED_M_S = 0.7  # MPC_LAND_SPEED
LAND_OVERHEAD_S = 5.0  # mode switch, land detection, COM_DISARM_LAND (2 s), with margin
EGRESS_SPEED_M_S = 3.0  # relative to the target, along the outward normal
EGRESS_ALT_M = 1.5  # planar capture: the height above home a vehicle descends to while it leaves

_AIRBORNE = frozenset({str(Phase.CAPTURE)})
"""Peers whose shared position enters the neighbour term: those in capture, as in one process."""

