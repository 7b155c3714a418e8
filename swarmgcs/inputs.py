"""Where the capture law's inputs come from when they are not the ground station's own telemetry.

- :class:`SensedFleet`: relative sensing (``uav/<id>/sense/*``, docs/zenoh.md) for the vehicles this
  process flies: one :class:`swarmgcs.sensing.SensingInput` (subscriptions, target Kalman filter,
  latest neighbour set) per vehicle, the estimate-versus-truth audit when a simulator publishes
  truth, and the vectorised views the fleet tick needs (targets and neighbour offsets as arrays).
- :class:`PeerStates`: the shared state of the vehicles flown by *other* processes
  (``uav/<id>/state``, one ``swarmgcs agent`` per vehicle): their positions for the neighbour
  term when ``sensing.neighbors = "telemetry"``, their phases for the fleet's start and end of
  capture; and the publisher of this process's own vehicles' states.

Both are I/O at the edge (Zenoh callbacks decode in Zenoh's thread, everything else runs on the
event loop); the math stays in :mod:`swarmgcs.capture` and :mod:`swarmgcs.estimation`.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from swarmgcs import schema
from swarmgcs.estimate_support import ErrorAudit
from swarmgcs.estimation import EstimatorEvent, TargetEstimate
from swarmgcs.sensing import SensingInput, sensing_prefix, stack_neighbor_offsets
from swarmgcs.sensing_hub import SensingHub

if TYPE_CHECKING:
    from swarmgcs.bus import Latest, ZenohBus
    from swarmgcs.config import Mission

__all__ = ["PeerStates", "SensedFleet", "SensedTargets"]

log = logging.getLogger("swarmgcs.inputs")


@dataclass(frozen=True, slots=True)
class SensedTargets:
    """The target as each of ``k`` vehicles estimates it (capture dimension d)."""

    pos_enu_m: np.ndarray  # (k, d)
    vel_enu_m_s: np.ndarray  # (k, d)
    acc_enu_m_s2: np.ndarray  # (k, d)
    usable: np.ndarray  # (k,) bool: TRACKING or COASTING; False means hold the vehicle
    bound_vel_m_s: np.ndarray  # (k,) the filter's own online bound on its velocity error (inf if unusable)


class SensedFleet:
    """Relative sensing for the vehicles ``owned`` by this process (a context manager)."""

    def __init__(
        self,
        bus: ZenohBus,
        mission: Mission,
        owned: Iterable[int],
        loop: asyncio.AbstractEventLoop,
        clock: Callable[[], float | None],
        on_event: Callable[[int, EstimatorEvent], None] | None = None,
    ) -> None:
        cap = mission.capture
        self.dim = cap.dim
        self.inputs: dict[int, SensingInput] = {}
        self.audits: dict[int, ErrorAudit] = {}
        ids = list(owned)
        # one subscription for the whole fleet, or one per vehicle when this process flies a part of
        # it (an agent): Zenoh then sends it only its own vehicles' sensing (swarmgcs.sensing_hub.SensingHub)
        every = set(ids) >= set(range(mission.fleet.count))
        self.hub = SensingHub(bus, sensing_prefix(mission), loop, vehicles=None if every else ids)
        try:
            for i in ids:
                self.inputs[i] = SensingInput.from_mission(bus, mission, i, loop, clock, on_event=on_event,
                                                           hub=self.hub)
                self.audits[i] = ErrorAudit(cap.b_v, cap.b_a, dim=cap.dim)
            self.hub.start()
        except BaseException:
            self.close()
            raise
        self.on_event = on_event

    def __enter__(self) -> SensedFleet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.hub.close()
        for si in self.inputs.values():
            si.close()

    # ------------------------------------------------------------------------------ inputs
    def push_own(self, vid: int, t_s: float, pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray) -> None:
        """Vehicle ``vid``'s own position at ``t_s`` (each measurement is placed from it)."""
        si = self.inputs.get(vid)
        if si is not None:
            si.set_own_state(t_s, pos_enu_m, vel_enu_m_s)

    def estimate(self, vid: int, t_s: float) -> TargetEstimate | None:
        si = self.inputs.get(vid)
        return si.target_estimate(t_s) if si is not None else None

    def targets(self, ids: Sequence[int], t_s: float) -> SensedTargets:
        d = self.dim
        k = len(ids)
        pos, vel, acc = np.zeros((k, d)), np.zeros((k, d)), np.zeros((k, d))
        usable = np.zeros(k, dtype=bool)
        bound_v = np.full(k, np.inf)
        for row, vid in enumerate(ids):
            est = self.estimate(vid, t_s)
            if est is None or not est.usable:
                continue
            pos[row], vel[row], acc[row] = est.pos_enu_m[:d], est.vel_enu_m_s[:d], est.acc_enu_m_s2[:d]
            usable[row] = True
            bound_v[row] = est.bound_vel_m_s
        return SensedTargets(pos, vel, acc, usable, bound_v)

    def neighbor_offsets(self, ids: Sequence[int], t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """((k, K, d) offsets z_i − z_j, (k, K) valid) for ``interaction_from_offsets``."""
        return stack_neighbor_offsets([self.inputs[i] for i in ids], t_s, self.dim)

    # ------------------------------------------------------------------------------ audit
    def audit(self, truth: schema.TargetTruth) -> list[tuple[int, EstimatorEvent]]:
        """Each vehicle's estimate at the truth sample's time against it (events on excess)."""
        out: list[tuple[int, EstimatorEvent]] = []
        vel, acc = np.asarray(truth.vel_enu_m_s), np.asarray(truth.acc_enu_m_s2)
        for vid, si in self.inputs.items():
            est = si.estimator.estimate(truth.t_s)
            if est is None:
                continue
            ev = self.audits[vid].observe(est, vel, acc)
            if ev is not None:
                out.append((vid, ev))
        return out

    def summary(self) -> dict[str, Any]:
        per: dict[str, Any] = {}
        for vid, si in self.inputs.items():
            st = si.stats
            per[f"uav{vid}"] = {
                "audit": self.audits[vid].summary(),
                "track": si.estimator.track.name,
                "rejected": st.rejected,
                "stats": {k: v for k, v in vars(st).items() if isinstance(v, int | float)},
            }
        audits = [a.summary() for a in self.audits.values()]
        worst_v = max((float(a["max_vel_err_m_s"]) for a in audits), default=0.0)
        worst_a = max((float(a["max_acc_err_m_s2"]) for a in audits), default=0.0)
        return {
            "source": "sensing",
            "excess_episodes": int(sum(int(a["episodes"]) for a in audits)),
            "samples_over_b_v": int(sum(int(a["over_b_v"]) for a in audits)),
            "samples_over_b_a": int(sum(int(a["over_b_a"]) for a in audits)),
            "audited_samples": int(sum(int(a["samples"]) for a in audits)),
            "max_vel_err_m_s": round(worst_v, 4),
            "max_acc_err_m_s2": round(worst_a, 4),
            "p99_vel_err_m_s": max((float(a["p99_vel_err_m_s"]) for a in audits), default=0.0),
            "p99_acc_err_m_s2": max((float(a["p99_acc_err_m_s2"]) for a in audits), default=0.0),
            "rejected_samples": int(sum(int(p["rejected"]) for p in per.values())),
            "hub": asdict(self.hub.stats),  # unrouted: samples on sensing keys of no vehicle flown here
            "vehicles": per,
        }


class PeerStates:
    """Other processes' vehicles (``uav/<id>/state``) and the publisher of our own."""

    def __init__(self, bus: ZenohBus, prefix: str, n_vehicles: int, owned: Iterable[int], sender: str) -> None:
        from swarmgcs.bus import clock_box, future_limit, rejected_senders

        self.owned = frozenset(owned)
        self.sender = sender
        # agents stamp their states with the simulator's clock: one stamped beyond it is rejected
        # (and an implausible stamp cannot lock a peer out: swarmgcs/bus.py Latest)
        self._clock = clock_box(bus, prefix)
        clock = self._clock
        self.peers: dict[int, Latest[schema.AgentState]] = {
            j: bus.latest(
                schema.key_agent_state(prefix, j),
                schema.AgentState,
                now=lambda: future_limit(clock),
                allow=bus.allow_for("agent_state", j),
            )
            for j in range(n_vehicles)
            if j not in self.owned
        }
        self._pubs = {i: bus.session.declare_publisher(schema.key_agent_state(prefix, i)) for i in self.owned}
        self.put_errors = 0
        self._rejected_senders = rejected_senders

    def close(self) -> None:
        pubs, self._pubs = self._pubs, {}
        for p in pubs.values():
            try:
                p.undeclare()
            except Exception:  # closing must not fail the shutdown
                log.debug("undeclare failed", exc_info=True)

    def publish(
        self, vid: int, t_s: float, pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray, phase: str, *, captured: bool
    ) -> None:
        pub = self._pubs.get(vid)
        if pub is None:
            return
        msg = schema.AgentState(
            t_s=t_s,
            sender=self.sender,
            id=vid,
            pos_enu_m=(float(pos_enu_m[0]), float(pos_enu_m[1]), float(pos_enu_m[2])),
            vel_enu_m_s=(float(vel_enu_m_s[0]), float(vel_enu_m_s[1]), float(vel_enu_m_s[2])),
            phase=phase,
            captured=captured,
        )
        try:
            pub.put(schema.encode(msg))
        except Exception:  # a Zenoh hiccup must not stop control
            self.put_errors += 1
            log.warning("uav%d: state publish failed", vid, exc_info=True)

    def fresh(self, max_age_s: float) -> dict[int, schema.AgentState]:
        """Peers heard within ``max_age_s`` wall seconds."""
        out: dict[int, schema.AgentState] = {}
        for j, box in self.peers.items():
            m = box.value
            if m is not None and box.age_s() <= max_age_s:
                out[j] = m
        return out

    def positions(self, max_age_s: float, phases: frozenset[str] | None = None) -> np.ndarray:
        """(K, 3) positions of fresh peers (in one of ``phases`` if given)."""
        rows = [m.pos_enu_m for m in self.fresh(max_age_s).values() if phases is None or m.phase in phases]
        return np.asarray(rows, dtype=float).reshape(-1, 3)

    def rejected_by_reason(self) -> dict[str, int]:
        """Rejected peer-state samples per reason (summed over peers)."""
        out: dict[str, int] = {}
        for box in self.peers.values():
            for k, v in vars(box.rejects).items():
                out[k] = out.get(k, 0) + v
        return out

    def rejected_by_sender(self) -> dict[str, dict[str, int]]:
        """Peer-state samples rejected for their ``sender``: per key, per sender name."""
        return self._rejected_senders([self._clock, *self.peers.values()])

    def heard(self) -> int:
        return sum(1 for box in self.peers.values() if box.value is not None)

    def ever_heard(self, j: int) -> bool:
        box = self.peers.get(j)
        return box is not None and box.value is not None

    def last_phase(self, j: int) -> str | None:
        box = self.peers.get(j)
        return box.value.phase if box is not None and box.value is not None else None

    @staticmethod
    def stale_after_s(link_timeout_wall_s: float) -> float:
        """A peer silent this long (wall s) no longer counts for the fleet's start and end."""
        return max(2.0 * link_timeout_wall_s, 2.0) if math.isfinite(link_timeout_wall_s) else 5.0
