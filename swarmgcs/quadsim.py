"""Batch runner: the paper's capture law (eq. 4-5) flying N simulated quadrotors directly.

No MAVLink and no sockets: the law is evaluated at the control rate on the vehicles' measured
(true) state by the ground station's controller and its setpoints go straight into
``swarmgcs.scenario.fleet.Fleet`` as offboard setpoints; the Fleet flies them through the full cascade
(eq. 15-21) and rigid-body model (eq. 8-14). The offline counterpart of a stub flight, and the
paper's §IV-A MATLAB experiment (Crazyflie 2.0, static target) with and without the PD of eq. 20.

Public API
----------
``run_quadrotor_capture(spawn_enu_m, target_pos_enu_m, params, *, ...) -> QuadCaptureResult``

Phases, in sim time t_s from 0:

1. *Hover to the target's altitude* (paper §IV-A: "the agents first hover to the desired
   altitude"): every agent starts resting on the ground below its x-y spawn point (or, with
   ``start_on_ground=False``, in flight at ``spawn_enu_m``), is armed and flies a position
   setpoint (x_spawn, y_spawn, z_target). The phase ends when every agent is within
   ``hover_tol_m`` of it and slower than 0.1 m/s (``capture_start_s``); RuntimeError after
   ``hover_timeout_s``.
2. *Capture* for ``duration_s``: every 1/control_rate_hz the ground station's controller
   (swarmgcs.capture.controller: the law of eq. 4-5 in its setpoint mode, the estimate-error
   process, speed/acceleration limits, the closing-speed guard, the feed-forward trim) is
   evaluated on the measured positions and velocities with the target's state (``target_fn``);
   its velocity setpoint and acceleration feed-forward go to the vehicles as PX4 offboard
   velocity setpoints (all three axes).

   - ``use_pd_eq20=True``: the vehicle tracks the velocity with its velocity PID loop plus the
     feed-forward (PX4's cascade);
   - ``use_pd_eq20=False``: in x and y the acceleration goes directly to eq. 19 (the paper's
     u_x = u_x^sw), no velocity feedback; the law's own -α P z and -γ (v - v̂_T) terms on the
     measured state close the loop.

Judged by the ground station's monitor (swarmgcs.monitor.BatchMonitor) at the control rate on the
true state: over the capture phase (``settle_time_s`` from capture start, ``min_s``,
``distancing_violations``, ``min_separation_m``) and over every airborne sample from take-off
(``flight_min_s``, ``flight_violations``). The time series start at t = 0 (both phases) at the
control rate; ``capture_start_s`` marks the switch.

Frames: inputs and outputs are in the mission ENU frame (x east, y north, z up, metres); the
Fleet flies in NED with the same origin (x_n = y_e, y_n = x_e, z_n = -z_e).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypedDict, Unpack

import numpy as np
import numpy.typing as npt

from swarmgcs.capture import CaptureParams, ellipsoidal_distance
from swarmgcs.capture.controller import Controller, ControllerConfig, Measured, TargetEstimate
from swarmgcs.monitor import BatchMonitor
from swarmgcs.scenario.airframe import Airframe, load_airframe
from swarmgcs.scenario.fleet import Fleet, FleetEvent, FleetEventKind

TargetFn = Callable[[float], tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]]

__all__ = [
    "QuadBatchResult",
    "QuadCaptureResult",
    "double_integrator_settle_s",
    "enu_to_ned",
    "ned_to_enu",
    "paper_matlab_controller",
    "paper_matlab_spawn",
    "run_quadrotor_batch",
    "run_quadrotor_capture",
]

Array = npt.NDArray[np.float64]


def enu_to_ned(v: npt.ArrayLike) -> Array:
    """(..., 3) ENU -> NED: (x_n, y_n, z_n) = (y_e, x_e, -z_e)."""
    a = np.asarray(v, dtype=float)
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def ned_to_enu(v: npt.ArrayLike) -> Array:
    """(..., 3) NED -> ENU (the same swap, it is its own inverse)."""
    return enu_to_ned(v)


@dataclass
class QuadCaptureResult:
    """Time series (control rate, from t = 0) and summary of one run."""

    t_s: Array  # (K,)
    pos_enu_m: Array  # (K, N, 3)
    vel_enu_m_s: Array  # (K, N, 3)
    s: Array  # (K, N) ellipsoidal distance z^T P z
    target_enu_m: Array  # (K, 3)
    capture_start_s: float
    captured: bool
    settle_time_s: float | None  # from capture start
    min_s: float  # over agents and the capture phase
    distancing_violations: int
    min_separation_m: float
    final_s: list[float]
    containment_c: float
    use_pd_eq20: bool
    airframe: str
    hard_landings: int
    flight_min_s: float = math.inf  # over every airborne sample, take-off included
    flight_violations: int = 0
    guard_active_s: float = 0.0  # agent-seconds of the capture phase with the closing-speed guard acting
    events: list[FleetEvent] = field(default_factory=list, repr=False)

    @property
    def settle_time_from_start_s(self) -> float | None:
        """Settle time counted from t = 0 (hover phase included)."""
        return None if self.settle_time_s is None else self.capture_start_s + self.settle_time_s

    def summary(self) -> dict[str, Any]:
        return {
            "airframe": self.airframe,
            "pd_eq20": self.use_pd_eq20,
            "captured": self.captured,
            "capture_start_s": round(self.capture_start_s, 3),
            "settle_time_s": None if self.settle_time_s is None else round(self.settle_time_s, 3),
            "min_ellipsoidal_distance": self.min_s,
            "final_ellipsoidal_distance": self.final_s,
            "distancing_violations": self.distancing_violations,
            "containment_c": self.containment_c,
            "min_separation_m": self.min_separation_m,
            "hard_landings": self.hard_landings,
            "flight_min_ellipsoidal_distance": self.flight_min_s,
            "flight_distancing_violations": self.flight_violations,
        }


class FlightOptions(TypedDict, total=False):
    """Keyword options of :func:`run_quadrotor_capture` and :func:`run_quadrotor_batch`."""

    airframe: Airframe | str  # an Airframe or a name for load_airframe ["crazyflie2"]
    use_pd_eq20: bool  # fly the reference with the PD of eq. 20, else the acceleration into eq. 19 [True]
    duration_s: float  # length of the capture phase [40 s]
    control_rate_hz: float  # rate of the controller and the setpoints [50 Hz]
    physics_rate_hz: float | None  # Fleet substep rate [None: the simulator's 500 Hz]
    target_vel_enu_m_s: npt.ArrayLike | None  # constant target velocity [None: static]
    start_on_ground: bool  # start on the ground below the spawn points, else hovering there [True]
    hover_tol_m: float  # position tolerance that ends the hover phase [0.1 m]
    hover_timeout_s: float  # RuntimeError if the hover phase takes longer [30 s]
    settle_hold_s: float  # how long the fleet must stay contained to count as captured [5 s]
    controller: ControllerConfig | None  # [None: default_controller(params)]
    target_fn: TargetFn | None  # the target's (pos, vel, acc) ENU at capture time t [None: a line]
    error_rng: np.random.Generator | None  # the error process's generator [None: seed 0]
    altitude_enu_m: float | None  # capture altitude, required with a planar law [None: the target's]


def run_quadrotor_capture(
    spawn_enu_m: npt.ArrayLike,
    target_pos_enu_m: npt.ArrayLike,
    params: CaptureParams,
    **options: Unpack[FlightOptions],
) -> QuadCaptureResult:
    """Fly the capture law on N quadrotors (see the module docstring).

    Args:
        spawn_enu_m: (N, 3) start positions, mission ENU [m]; with ``start_on_ground`` only x-y
            are used (the agent rests on the ground below).
        target_pos_enu_m: (3,) target position at the start of the capture phase, ENU [m].
        params: the law's parameters (P must be 3x3; ``params.c`` is the containment c).
        options: the keyword options of :class:`FlightOptions` (defaults there, in brackets).
    """
    spawn = np.atleast_2d(np.asarray(spawn_enu_m, dtype=float))
    if spawn.ndim != 2 or spawn.shape[1] != 3:
        raise ValueError(f"spawn_enu_m must be (N, 3), got {spawn.shape}")
    fl = _fly(spawn[None], target_pos_enu_m, params, options)
    pos = fl.pos_enu_m[:, 0]
    s = ellipsoidal_distance(pos[..., : fl.dim] - fl.target_enu_m[:, None, : fl.dim], params.P)
    captured = bool(fl.judge.captured[0])
    settle = float(fl.judge.settle_time_s[0])
    return QuadCaptureResult(
        t_s=fl.t_s,
        pos_enu_m=pos,
        vel_enu_m_s=fl.vel_enu_m_s[:, 0],
        s=s,
        target_enu_m=fl.target_enu_m,
        capture_start_s=fl.capture_start_s,
        captured=captured,
        settle_time_s=settle if captured else None,
        min_s=float(fl.judge.min_s[0]),
        distancing_violations=int(fl.judge.violations[0]),
        min_separation_m=float(fl.judge.min_separation_m[0]),
        final_s=[float(q) for q in s[-1]],
        containment_c=params.c,
        use_pd_eq20=options.get("use_pd_eq20", True),
        airframe=fl.airframe,
        hard_landings=sum(e.kind == FleetEventKind.HARD_LANDING for e in fl.events),
        flight_min_s=float(fl.flight.min_s[0]),
        flight_violations=int(fl.flight.violations[0]),
        guard_active_s=float(fl.guard_active_s[0]),
        events=fl.events,
    )


@dataclass
class QuadBatchResult:
    """Per-run figures of R independent runs flown side by side (:func:`run_quadrotor_batch`)."""

    captured: npt.NDArray[np.bool_]  # (R,)
    settle_time_s: Array  # (R,) from capture start; NaN where not captured
    min_s: Array  # (R,) over agents and the capture phase
    distancing_violations: npt.NDArray[np.int_]  # (R,)
    min_separation_m: Array  # (R,)
    flight_min_s: Array  # (R,) over every airborne sample, take-off included
    flight_violations: npt.NDArray[np.int_]  # (R,)
    guard_active_s: Array  # (R,) agent-seconds of the capture phase with the guard acting
    hard_landings: int
    capture_start_s: float


def run_quadrotor_batch(
    spawn_enu_m: npt.ArrayLike, target_pos_enu_m: npt.ArrayLike, params: CaptureParams,
    **options: Unpack[FlightOptions],
) -> QuadBatchResult:
    """R independent runs of :func:`run_quadrotor_capture` in one vectorised fleet: ``spawn_enu_m``
    is (R, N, 3); the runs share the target and the keyword arguments, each run's agents see only
    each other (the controller's neighbour term is per run), each is judged on its own. The capture
    phase starts for all runs once every run has reached its hover (a run that got there first
    keeps hovering). For Monte-Carlo studies (benchmarks/guard_montecarlo.py)."""
    spawn = np.asarray(spawn_enu_m, dtype=float)
    if spawn.ndim != 3 or spawn.shape[2] != 3:
        raise ValueError(f"spawn_enu_m must be (R, N, 3), got {spawn.shape}")
    fl = _fly(spawn, target_pos_enu_m, params, options)
    captured = np.asarray(fl.judge.captured, dtype=bool)
    return QuadBatchResult(
        captured=captured,
        settle_time_s=np.where(captured, fl.judge.settle_time_s, np.nan),
        min_s=np.asarray(fl.judge.min_s, dtype=float),
        distancing_violations=np.asarray(fl.judge.violations),
        min_separation_m=np.asarray(fl.judge.min_separation_m, dtype=float),
        flight_min_s=np.asarray(fl.flight.min_s, dtype=float),
        flight_violations=np.asarray(fl.flight.violations),
        guard_active_s=fl.guard_active_s,
        hard_landings=sum(e.kind == FleetEventKind.HARD_LANDING for e in fl.events),
        capture_start_s=fl.capture_start_s,
    )


@dataclass
class _Flight:
    t_s: Array  # (K,)
    pos_enu_m: Array  # (K, R, N, 3)
    vel_enu_m_s: Array  # (K, R, N, 3)
    target_enu_m: Array  # (K, 3)
    capture_start_s: float
    judge: BatchMonitor
    flight: BatchMonitor
    guard_active_s: Array  # (R,)
    events: list[FleetEvent]
    airframe: str
    dim: int


def _fly(
    spawn: Array,
    target_pos_enu_m: npt.ArrayLike,
    params: CaptureParams,
    options: FlightOptions,
) -> _Flight:
    """The two phases for R runs × N agents (``spawn`` (R, N, 3)); the fleet holds R·N vehicles."""
    o = options
    airframe = o.get("airframe", "crazyflie2")
    use_pd_eq20, duration_s = o.get("use_pd_eq20", True), o.get("duration_s", 40.0)
    control_rate_hz, physics_rate_hz = o.get("control_rate_hz", 50.0), o.get("physics_rate_hz")
    target_vel_enu_m_s, start_on_ground = o.get("target_vel_enu_m_s"), o.get("start_on_ground", True)
    hover_tol_m, hover_timeout_s = o.get("hover_tol_m", 0.1), o.get("hover_timeout_s", 30.0)
    settle_hold_s, controller, target_fn = o.get("settle_hold_s", 5.0), o.get("controller"), o.get("target_fn")
    error_rng, altitude_enu_m = o.get("error_rng"), o.get("altitude_enu_m")
    af = load_airframe(airframe) if isinstance(airframe, str) else airframe
    d = params.dim
    if d == 2 and altitude_enu_m is None:
        raise ValueError("a planar law (P 2x2) needs altitude_enu_m (the capture altitude)")
    if not (control_rate_hz > 0 and duration_s > 0):
        raise ValueError("control_rate_hz and duration_s must be > 0")
    runs, n = spawn.shape[0], spawn.shape[1]
    m = runs * n
    flat = spawn.reshape(m, 3)
    xT0 = np.asarray(target_pos_enu_m, dtype=float).reshape(3)
    vT0 = np.zeros(3) if target_vel_enu_m_s is None else np.asarray(target_vel_enu_m_s, dtype=float).reshape(3)

    def line(t: float) -> tuple[Array, Array, Array]:
        return xT0 + vT0 * t, vT0, np.zeros(3)

    tfn = target_fn if target_fn is not None else line
    ctl = Controller(controller if controller is not None else default_controller(params))
    rng = error_rng if error_rng is not None else np.random.default_rng(0)
    shape = (runs, n, params.dim) if runs > 1 else (n, params.dim)
    state = ctl.initial_state(shape, rng)
    P = params.P
    dt = 1.0 / control_rate_hz

    start = flat.copy()
    if start_on_ground:
        start[:, 2] = 0.0
    fleet = Fleet(af, enu_to_ned(start), physics_rate_hz=physics_rate_hz, use_pd_eq20=use_pd_eq20)
    alt = xT0[2] if altitude_enu_m is None else float(altitude_enu_m)
    hover_ned = enu_to_ned(np.column_stack([flat[:, 0], flat[:, 1], np.full(m, alt)]))
    for i in range(m):
        fleet.set_armed(i, True)
    fleet.set_setpoints(pos_ned_m=hover_ned, yaw_rad=np.zeros(m))

    ts: list[float] = []
    ps: list[Array] = []
    vs: list[Array] = []
    tg: list[Array] = []
    events: list[FleetEvent] = []
    flight = BatchMonitor(P, params.c, settle_hold_s, runs=runs, agents=n, dim=d)  # take-off and capture
    judge = BatchMonitor(P, params.c, settle_hold_s, runs=runs, agents=n, dim=d)  # the capture phase

    def record(target: Array) -> None:
        ts.append(fleet.t_s)
        pos = ned_to_enu(fleet.pos_ned_m).reshape(runs, n, 3)
        ps.append(pos)
        vs.append(ned_to_enu(fleet.vel_ned_m_s).reshape(runs, n, 3))
        tg.append(target.copy())
        airborne = ~fleet.on_ground.reshape(runs, n)
        flight.update(fleet.t_s, pos, target, airborne)

    # Phase 1: hover to the target's altitude (the target waits at its capture start position)
    record(tfn(0.0)[0])
    while True:
        events += fleet.step(dt)
        record(tfn(0.0)[0])
        err = np.linalg.norm(fleet.pos_ned_m - hover_ned, axis=1)
        speed = np.linalg.norm(fleet.vel_ned_m_s, axis=1)
        if np.all(err <= hover_tol_m) and np.all(speed <= 0.1) and not fleet.on_ground.any():
            break
        if fleet.t_s > hover_timeout_s:
            raise RuntimeError(f"hover phase did not converge in {hover_timeout_s} s (max error {err.max():.3f} m)")
    t0 = fleet.t_s
    judge.update(0.0, ps[-1], tg[-1])

    # Phase 2: capture, the ground station's controller on the measured state; the vehicles track
    # its velocity setpoints with its acceleration feed-forward (PX4 offboard velocity control)
    steps = round(duration_s * control_rate_hz)
    guard_ticks = np.zeros(runs)
    for _ in range(steps):
        tc = fleet.t_s - t0
        pT, vT, aT = tfn(tc)
        x = ned_to_enu(fleet.pos_ned_m).reshape(*shape[:-1], 3)
        v = ned_to_enu(fleet.vel_ned_m_s).reshape(*shape[:-1], 3)
        sp, flags, state = ctl.step(
            state, Measured(x[..., :d], v[..., :d]), TargetEstimate(pT[:d], vT[:d], aT[:d]), None, dt
        )
        guard_ticks += np.count_nonzero(flags.guard.reshape(runs, n), axis=1)
        vel = sp.vel_m_s.reshape(m, d)
        acc = sp.acc_m_s2.reshape(m, d)
        if d == 3:
            fleet.set_setpoints(vel_ned_m_s=enu_to_ned(vel), acc_ned_m_s2=enu_to_ned(acc), yaw_rad=np.zeros(m))
        else:  # planar: x-y velocity and feed-forward, altitude held by a z position setpoint (as live)
            vel3 = np.column_stack([vel, np.full(m, np.nan)])
            acc3 = np.column_stack([acc, np.full(m, np.nan)])
            pos3 = np.column_stack([np.full((m, 2), np.nan), np.full(m, alt)])
            fleet.set_setpoints(
                pos_ned_m=enu_to_ned(pos3), vel_ned_m_s=enu_to_ned(vel3), acc_ned_m_s2=enu_to_ned(acc3),
                yaw_rad=np.zeros(m),
            )
        events += fleet.step(dt)
        tgt = tfn(fleet.t_s - t0)[0]
        record(tgt)
        judge.update(fleet.t_s - t0, ps[-1], tgt)

    return _Flight(
        t_s=np.asarray(ts), pos_enu_m=np.asarray(ps), vel_enu_m_s=np.asarray(vs), target_enu_m=np.asarray(tg),
        capture_start_s=t0, judge=judge, flight=flight, guard_active_s=guard_ticks * dt, events=events,
        airframe=af.name, dim=d,
    )  # fmt: skip


def default_controller(params: CaptureParams) -> ControllerConfig:
    """The ground station's defaults (swarmgcs.config.Control, Capture) around ``params``."""
    return ControllerConfig(params=params)


# --------------------------------------------------------------------------------------------
# Reproduction of the paper's Fig. 5-6 (docs/results.md, "Quadrotor model (issue 3)")
# --------------------------------------------------------------------------------------------


def paper_matlab_controller(params: CaptureParams) -> ControllerConfig:
    """The controller of the §IV-A scenario: the defaults around ``params`` with the closing-speed
    guard of config/missions/paper_matlab_static.toml (2 s⁻¹, no margin: with γ = 10 it never acts)."""
    return ControllerConfig(params=params, closing_rate_s=2.0, closing_margin_m=0.0)


def paper_matlab_spawn(n: int = 6, seed: int = 3) -> Array:
    """Start points of the §IV-A scenario: x-y uniform in [-12, 12]² m (as
    config/missions/paper_matlab_static.toml), ≥ 2 m apart, outside the distancing ellipse at
    the target's altitude (s > 1.2 there); z = 0 (on the ground)."""
    P2 = np.diag([1 / 16, 1 / 9])
    rng = np.random.default_rng(seed)
    pts: list[Array] = []
    while len(pts) < n:
        c = rng.uniform(-12.0, 12.0, 2)
        if c @ P2 @ c > 1.2 and all(np.linalg.norm(c - p) >= 2.0 for p in pts):
            pts.append(c)
    return np.column_stack([np.asarray(pts), np.zeros(n)])


def double_integrator_settle_s(
    start_enu_m: Array, target_pos_enu_m: Array, params: CaptureParams, duration_s: float, dt_s: float = 0.005
) -> float | None:
    """Settle time of the paper's reference model alone (eq. 1 + eq. 4, semi-implicit Euler) from
    rest at ``start_enu_m``: the baseline the quadrotor runs are compared with. It is the
    controller's reference mode with a vehicle that is exactly where its reference is (no limits,
    no guard, no re-anchoring), judged by the same monitor."""
    cfg = ControllerConfig(
        params=params, setpoint_mode="reference", max_speed_m_s=1e6, max_accel_m_s2=1e9, reanchor_gain=0.0,
        closing_rate_s=0.0,
    )  # fmt: skip
    ctl = Controller(cfg)
    x = np.asarray(start_enu_m, dtype=float).copy()
    v = np.zeros_like(x)
    state = ctl.initial_state(x.shape, np.random.default_rng(0))
    zero = np.zeros(x.shape[-1])
    mon = BatchMonitor(params.P, params.c, 0.0, runs=1, agents=x.shape[0], dim=x.shape[-1])
    tgt = np.asarray(target_pos_enu_m, dtype=float)
    steps = round(duration_s / dt_s)
    for k in range(steps):
        mon.update(k * dt_s, x[None], tgt)
        _, _, state = ctl.step(state, Measured(x, v), TargetEstimate(tgt, zero, zero), None, dt_s)
        x, v = state.ref_pos_m, state.ref_vel_m_s
    st = float(mon.settle_time_s[0])
    return None if not np.isfinite(st) or st >= duration_s - 2 * dt_s else st


def _plot(res: QuadCaptureResult, path: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c2 = res.containment_c**2
    fig, ax = plt.subplots(figsize=(7.0, 4.0), dpi=120)
    for i in range(res.s.shape[1]):
        ax.plot(res.t_s, res.s[:, i], lw=1.2, label=f"agent {i + 1}")
    ax.axhline(1.0, color="red", ls="--", lw=1.2, label="s = 1 (distancing)")
    ax.axhline(c2, color="green", ls="--", lw=1.2, label=f"s = c² = {c2:g} (containment)")
    ax.axvline(res.capture_start_s, color="0.5", ls=":", lw=1.0, label="capture starts")
    if res.settle_time_s is not None:
        ax.axvline(res.capture_start_s + res.settle_time_s, color="k", ls=":", lw=1.0, label="all settled")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("$z^T P z$")
    ax.set_title(title)
    ax.set_ylim(0.0, min(float(res.s.max()) * 1.05, 25.0))
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="upper right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _main() -> None:
    import argparse
    import json

    ap = argparse.ArgumentParser(description="Paper §IV-A on the quadrotor model; writes Fig. 5-6 style plots")
    ap.add_argument("--out", default="docs/img", help="directory for quad_s_vs_t_{pd,nopd}.png")
    ap.add_argument("--seeds", default="3", help="comma-separated spawn seeds (plots use the first)")
    ap.add_argument("--duration", type=float, default=30.0)
    args = ap.parse_args()
    params = CaptureParams(
        P=np.diag([1 / 16, 1 / 9, 1 / 4]),
        alpha=11.57,
        beta=1.0,
        gamma=10.0,
        c=1.5,
        mass_kg=1.0,
        repulsion_kind="quadratic",
        sigma=1.0,
        r_v_m=2.0,
    )
    target = np.array([0.0, 0.0, 2.0])
    for j, seed in enumerate(int(s) for s in args.seeds.split(",")):
        spawn = paper_matlab_spawn(seed=seed)
        hover = spawn.copy()
        hover[:, 2] = target[2]
        row: dict[str, Any] = {
            "seed": seed,
            "double_integrator_settle_s": double_integrator_settle_s(hover, target, params, args.duration),
        }
        for pd in (True, False):
            res = run_quadrotor_capture(spawn, target, params, use_pd_eq20=pd, duration_s=args.duration,
                                        controller=paper_matlab_controller(params))  # fmt: skip
            row["pd" if pd else "nopd"] = res.summary()
            if j == 0:
                name = "pd" if pd else "nopd"
                _plot(
                    res,
                    f"{args.out}/quad_s_vs_t_{name}.png",
                    f"Crazyflie 2.0 ×6, {'with' if pd else 'without'} the PD of eq. 20 (seed {seed})",
                )
        print(json.dumps(row))


if __name__ == "__main__":
    _main()
