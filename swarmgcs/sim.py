"""Offline batch simulation: the ground station's controller flying point-mass vehicles.

No MAVLink, no sockets: R independent runs (seeds) × N agents × d dimensions integrated together
with numpy (semi-implicit Euler at ``sim.dt_s``). The controller is the live one
(swarmgcs.capture.controller: setpoint mode, limits, closing-speed guard, feed-forward trim) at
``control.rate_hz``; the vehicles are double integrators that track its velocity setpoints with
its acceleration feed-forward the way PX4's velocity loop does. Every agent gets its own estimate of the target
velocity and acceleration with errors bounded by capture.b_v and b_a:

- ``none``: exact estimates;
- ``random``: an Ornstein-Uhlenbeck process per agent (time constant estimation.error_tau_s)
  projected onto the ball of radius b (so ‖error‖ ≤ b always, and often near it);
- ``adversarial_in`` / ``adversarial_out``: the worst case at the bounds, the error chosen every
  step along the ellipsoid's normal so that the resulting force γ·e_v + m·e_a pushes each agent
  toward the target (against distancing) or away from it (against containment).

The summary keys are the ground station's (swarmgcs.monitor) and are computed from the simulated (true) states.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from swarmgcs.capture.controller import Controller, ControllerConfig, Measured, TargetEstimate
from swarmgcs.capture.reference import limit_norm
from swarmgcs.config import Mission, spawn_positions_enu_m
from swarmgcs.monitor import BatchMonitor
from swarmgcs.scenario.targets import target_state

if TYPE_CHECKING:
    from swarmgcs.quadsim import QuadBatchResult

__all__ = ["SimResult", "predict_flight", "run_batch", "run_mission_quadrotor", "summarize_runs"]

ErrorMode = str


@dataclass
class SimResult:
    """One run's outcome (the ground station's summary keys) and, optionally, decimated time series."""

    seed: int
    captured: bool
    settle_time_s: float | None
    min_ellipsoidal_distance: float
    final_ellipsoidal_distance: list[float]
    max_final_ellipsoidal_distance: float
    distancing_violations: int
    containment_c: float
    min_separation_m: float
    max_settled_s: float | None
    guard_active_s: float = 0.0
    t_s: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    s: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0)))
    pos_enu_m: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0, 0)))
    target_enu_m: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0)))

    def summary(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "captured": self.captured,
            "settle_time_s": self.settle_time_s,
            "min_ellipsoidal_distance": self.min_ellipsoidal_distance,
            "final_ellipsoidal_distance": self.final_ellipsoidal_distance,
            "distancing_violations": self.distancing_violations,
            "containment_c": self.containment_c,
            "min_separation_m": self.min_separation_m,
            "max_settled_ellipsoidal_distance": self.max_settled_s,
            "closing_guard_active_s": self.guard_active_s,
        }


VEL_P_ACC_PER_S = 1.8
"""PX4's horizontal velocity gain (MPC_XY_VEL_P_ACC): how the point-mass vehicle tracks the
velocity setpoint, a = a_ff + K_v (v_sp − v)."""
ACC_MAX_M_S2 = 9.81
"""The acceleration a PX4 multicopter can produce horizontally at its 45° tilt limit (g·tan 45°)."""


def track_setpoints(
    vel_m_s: np.ndarray, vel_sp_m_s: np.ndarray, acc_ff_m_s2: np.ndarray, acc_max_m_s2: float = ACC_MAX_M_S2
) -> np.ndarray:
    """The point-mass vehicle's acceleration: PX4's velocity loop on the setpoint plus its feed-forward."""
    acc, _ = limit_norm(acc_ff_m_s2 + VEL_P_ACC_PER_S * (vel_sp_m_s - vel_m_s), acc_max_m_s2)
    return acc


def run_batch(
    mission: Mission,
    seeds: list[int],
    errors: ErrorMode | None = None,
    keep_series: bool = False,
    series_rate_hz: float = 20.0,
) -> list[SimResult]:
    """Simulate len(seeds) runs of the mission together; one SimResult per seed.

    Each seed draws its own initial positions (when the fleet box is random) and its own
    estimation errors. The controller (swarmgcs.capture.controller, the ground station's) runs at
    ``control.rate_hz`` on the true state; between its steps the point-mass vehicles track its
    setpoints as PX4 does (:func:`track_setpoints`), integrated at ``sim.dt_s``. Judged by the
    ground station's monitor (swarmgcs.monitor.BatchMonitor) every control period.
    """
    cap = mission.capture
    err_mode = errors or mission.estimation.errors
    ctl = Controller(ControllerConfig.from_mission(mission, errors=err_mode))
    P = ctl.config.params.P
    d = cap.dim
    R = len(seeds)
    N = mission.fleet.count
    dt = mission.sim.dt_s
    period = 1.0 / mission.control.rate_hz
    sub = max(1, round(period / dt))
    h = period / sub
    n_ctl = round(mission.sim.duration_s / period)
    rngs = [np.random.default_rng(s) for s in seeds]

    x = np.empty((R, N, d))
    for r, rng in enumerate(rngs):
        x[r] = spawn_positions_enu_m(mission, rng)[:, :d]
    v = np.zeros((R, N, d))
    state = ctl.initial_state((R, N, d), np.random.default_rng([*seeds, 7919]))
    hold = mission.sim.settle_hold_s
    mon = BatchMonitor(P, cap.c, hold, runs=R, agents=N, dim=d)
    dec = max(1, round(1.0 / (series_rate_hz * period)))
    ts: list[float] = []
    ss: list[np.ndarray] = []
    ps: list[np.ndarray] = []
    tgs: list[np.ndarray] = []
    t_end = n_ctl * period
    settled_max = np.full(R, -np.inf)
    guard_ticks = np.zeros(R, dtype=int)
    s = np.zeros((R, N))
    for k in range(n_ctl + 1):
        t = k * period
        pT, vT, aT = (arr[:d] for arr in target_state(mission.target, t))
        s = mon.update(t, x, pT).s
        if t >= t_end - hold - 1e-9:
            settled_max = np.maximum(settled_max, s.max(axis=1))
        if keep_series and k % dec == 0:
            ts.append(t)
            ss.append(s.copy())
            ps.append(x.copy())
            tgs.append(pT.copy())
        if k == n_ctl:
            break
        sp, flags, state = ctl.step(state, Measured(x, v), TargetEstimate(pT, vT, aT), None, period)
        guard_ticks += flags.guard.sum(axis=1)
        for _ in range(sub):
            v = v + track_setpoints(v, sp.vel_m_s, sp.acc_m_s2) * h
            x = x + v * h

    settle = mon.settle_time_s
    captured = mon.captured
    results = []
    for r, seed in enumerate(seeds):
        results.append(
            SimResult(
                seed=seed,
                captured=bool(captured[r]),
                settle_time_s=round(float(settle[r]), 3) if captured[r] else None,
                min_ellipsoidal_distance=float(mon.min_s[r]),
                final_ellipsoidal_distance=[float(v_) for v_ in s[r]],
                max_final_ellipsoidal_distance=float(s[r].max()),
                distancing_violations=int(mon.violations[r]),
                containment_c=cap.c,
                min_separation_m=float(mon.min_separation_m[r]),
                max_settled_s=float(settled_max[r]),
                guard_active_s=float(guard_ticks[r] * period),
                t_s=np.asarray(ts),
                s=np.asarray([q[r] for q in ss]) if ss else np.zeros((0, N)),
                pos_enu_m=np.asarray([q[r] for q in ps]) if ps else np.zeros((0, N, d)),
                target_enu_m=np.asarray(tgs) if tgs else np.zeros((0, d)),
            )
        )
    return results


def _dist(values: list[float]) -> dict[str, float | None]:
    arr = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    if arr.size == 0:
        return {"min": None, "median": None, "max": None}
    return {"min": float(arr.min()), "median": float(np.median(arr)), "max": float(arr.max())}


def summarize_runs(mission: Mission, results: list[SimResult], errors: str) -> dict[str, Any]:
    """The --runs K distribution summary (min / median / max over seeds)."""
    return {
        "mission": mission.name,
        "model": mission.sim.model,
        "errors": errors,
        "runs": len(results),
        "agents": mission.fleet.count,
        "captured": all(r.captured for r in results),
        "captured_runs": sum(r.captured for r in results),
        "distancing_violations": sum(r.distancing_violations for r in results),
        "containment_c": mission.capture.c,
        "settle_time_s": _dist([r.settle_time_s for r in results]),  # type: ignore[misc]
        "min_ellipsoidal_distance": _dist([r.min_ellipsoidal_distance for r in results]),
        "max_settled_ellipsoidal_distance": _dist([r.max_settled_s for r in results]),  # type: ignore[misc]
        "min_separation_m": _dist([r.min_separation_m for r in results]),
        "closing_guard_active_s": _dist([r.guard_active_s for r in results]),
    }


def _quadrotor_kwargs(
    mission: Mission, errors: str | None, target_t0_s: float
) -> tuple[ControllerConfig, dict[str, Any]]:
    """The controller and the keyword arguments of the quadrotor runner for ``mission``."""
    cfg = ControllerConfig.from_mission(mission, errors=errors or mission.estimation.errors)

    def target(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return target_state(mission.target, target_t0_s + t)

    altitude = None
    if cfg.params.dim == 2:
        ctl_alt = mission.control.altitude_m
        altitude = ctl_alt if ctl_alt is not None else float(target(0.0)[0][2])
    kwargs = dict(
        airframe=mission.sim.airframe, use_pd_eq20=mission.sim.pd_eq20, duration_s=mission.sim.duration_s,
        control_rate_hz=mission.control.rate_hz, settle_hold_s=mission.sim.settle_hold_s, controller=cfg,
        target_fn=target, altitude_enu_m=altitude,
    )  # fmt: skip
    return cfg, kwargs


def run_mission_quadrotor(
    mission: Mission, seed: int, errors: str | None = None, target_t0_s: float = 0.0
) -> SimResult:
    """``[sim] model = "quadrotor"``: the ground station's controller flies sitl_stub's quadrotor
    model (swarmgcs.quadsim) at ``control.rate_hz``, any target kind, planar or 3-D, with the
    estimate errors of ``errors`` (default ``estimation.errors``). The capture starts with the
    target where it is at mission time ``target_t0_s`` (a live flight's capture start)."""
    from swarmgcs.quadsim import run_quadrotor_capture

    cfg, kwargs = _quadrotor_kwargs(mission, errors, target_t0_s)
    spawn = spawn_positions_enu_m(mission, np.random.default_rng(seed))
    res = run_quadrotor_capture(
        spawn, kwargs["target_fn"](0.0)[0], cfg.params, error_rng=np.random.default_rng([seed, 7919]), **kwargs
    )
    k0 = int(np.searchsorted(res.t_s, res.capture_start_s))
    tail = res.s[k0:][-max(1, round(mission.sim.settle_hold_s * mission.control.rate_hz)) :]
    return SimResult(
        seed=seed,
        captured=res.captured,
        settle_time_s=res.settle_time_s,
        min_ellipsoidal_distance=res.min_s,
        final_ellipsoidal_distance=list(res.final_s),
        max_final_ellipsoidal_distance=max(res.final_s),
        distancing_violations=res.distancing_violations,
        containment_c=cfg.params.c,
        min_separation_m=res.min_separation_m,
        max_settled_s=float(np.max(tail)) if len(tail) else None,
        guard_active_s=res.guard_active_s,
    )


def run_mission_quadrotor_seeds(mission: Mission, seeds: Sequence[int], errors: str | None = None) -> QuadBatchResult:
    """The quadrotor model for many spawn seeds at once (one vectorised fleet, each seed's
    agents on their own, swarmgcs.quadsim.run_quadrotor_batch); the error process is drawn for
    all seeds from one generator seeded with ``seeds``."""
    from swarmgcs.quadsim import run_quadrotor_batch

    cfg, kwargs = _quadrotor_kwargs(mission, errors, 0.0)
    spawn = np.stack([spawn_positions_enu_m(mission, np.random.default_rng(s)) for s in seeds])
    return run_quadrotor_batch(
        spawn, kwargs["target_fn"](0.0)[0], cfg.params, error_rng=np.random.default_rng([*seeds, 7919]), **kwargs
    )


def predict_flight(mission: Mission, summary: dict[str, Any], airframe: str | None = None) -> SimResult:
    """The offline quadrotor run that predicts a live flight's capture phase: the live capture's
    start (``capture_started`` event) sets where the target is when the offline capture starts,
    and the offline capture lasts as long as the live one (``capture_started`` to ``capture_over``)
    plus the settle hold."""
    times = {e["kind"]: float(e["t_s"]) for e in reversed(summary.get("events", []))
             if e.get("kind") in ("capture_started", "capture_over")}  # fmt: skip
    if "capture_started" not in times or "capture_over" not in times:
        raise ValueError("the summary has no capture_started / capture_over events")
    t0, t1 = times["capture_started"], times["capture_over"]
    data = mission.model_dump()
    af = airframe or (mission.sitl.airframe if mission.sitl is not None else mission.sim.airframe)
    # as long as the live capture, plus one hold: an offline capture that settles a little later
    # than the live one is still seen to settle (and hold)
    hold = min(mission.control.settle_hold_s, max(t1 - t0, 1.0))
    data["sim"].update(model="quadrotor", airframe=af, duration_s=max(t1 - t0, 1.0) + hold,
                       settle_hold_s=hold)  # fmt: skip
    from swarmgcs.config import mission_from_dict

    return run_mission_quadrotor(mission_from_dict(data), seed=mission.fleet.seed, target_t0_s=t0)
