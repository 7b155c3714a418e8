"""Flight control cascade (paper eq. 15-21) with PX4-like offboard tracking, vectorised over N.

    setpoints (pos / vel / acc, NaN = not controlled; yaw / yaw rate)
      │  position P -> velocity (+ velocity feed-forward), speed limits (MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_*)
      │  velocity P-I-D + acceleration feed-forward -> desired acceleration, MPC_ACC_HOR_MAX
      │  (position P + velocity P is the PD of eq. 20 on the reference: k_p = K_v K_p, k_d = K_v)
      ▼
    thrust vector with priorities: vertical first (thrust limits), then tilt limit, then thrust budget
      │  desired roll/pitch from the thrust direction and the desired yaw (eq. 19, exact form)
      │  collective thrust by feedback linearisation (eq. 15) on the *measured* tilt
      ▼
    attitude PD (eq. 18) on the closed-loop angular acceleration, coupling cancelled (eq. 16-17)
      ▼
    mixer (eq. 21) with saturation of ω² before the square root  ->  rotor speed commands

Conventions: world NED, body FRD, Z-Y-X Euler angles (see ``swarmgcs.scenario.dynamics``); arrays are
(N, 3) / (N,) / (N, 4) with one row per vehicle.

Where this departs from the paper as printed, and why:

- eq. 19 is the small-angle form of "tilt the thrust axis along the desired acceleration". The
  cascade uses the exact form (:func:`desired_attitude`), which reduces to eq. 19 to first order
  (in NED: θ_d = -(a_N cos ψ + a_E sin ψ)/g, φ_d = (-a_N sin ψ + a_E cos ψ)/g;
  :func:`eq19_attitude` is the literal small-angle version, used in tests);
- eq. 16 writes τ_φ = (u_φ + u_φ^pd) I_xx / l. The 1/l belongs to ref. [15]'s inputs, which are
  rotor force differences (τ = l·U); eq. 21 already has l in its rows, so here τ = I ⊙ (u^pd)
  in newton-metres. And with eq. 17 as printed, +u_φ *adds* the coupling θ̇ψ̇ (I_yy - I_zz)/I_xx
  that eq. 8 already contains; feedback linearisation must subtract it. :func:`attitude_torque`
  cancels the exact body-rate coupling Ω × (I Ω + h) (eq. 17's terms, with Euler rates ≈ body
  rates near hover), so that Ω̇ = u^pd;
- the desired Euler rates of eq. 18 are 0 for roll and pitch (as in the paper) and the
  commanded yaw rate for yaw.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from swarmgcs.scenario.airframe import Airframe
from swarmgcs.scenario.dynamics import EUL, OMG, POS, ROT, VEL, QuadParams, euler_rates

__all__ = [
    "CascadeOutput",
    "ControlGains",
    "Setpoints",
    "TrackingLimits",
    "attitude_torque",
    "cascade",
    "desired_attitude",
    "eq15_thrust",
    "eq19_attitude",
    "limit_thrust_vector",
    "mix",
    "tracking_acceleration",
    "wrap_pi",
]

Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

_MIN_TILT_COS = 0.3  # eq. 15 divides by cos φ cos θ; beyond ~72° of tilt it is capped
_WRENCH_LIMIT = 1e9  # [N, N m] input clamp of the mixer


@dataclass
class TrackingLimits:
    """PX4 MPC_* limits of the offboard tracking; mutable at runtime (PARAM_SET).

    Each field is one value for every vehicle or an (N,) array of per-vehicle values."""

    xy_vel_max_m_s: float | Array = 12.0  # MPC_XY_VEL_MAX
    z_vel_max_up_m_s: float | Array = 3.0  # MPC_Z_VEL_MAX_UP
    z_vel_max_dn_m_s: float | Array = 1.5  # MPC_Z_VEL_MAX_DN
    acc_hor_max_m_s2: float | Array = 5.0  # MPC_ACC_HOR_MAX
    tilt_max_rad: float | Array = 0.7853981633974483  # MPC_TILTMAX_AIR (45 deg)


@dataclass(frozen=True)
class ControlGains:
    """The airframe's gains as per-axis arrays (x, y, z / roll, pitch, yaw) and thrust bounds."""

    att_kp_per_s2: Array
    att_kd_per_s: Array
    pos_p_per_s: Array
    vel_p_per_s: Array
    vel_i_per_s2: Array
    vel_d: Array
    vel_i_max_m_s2: float
    thrust_min_N: float
    thrust_max_N: float

    @classmethod
    def from_airframe(cls, af: Airframe) -> ControlGains:
        g = af.gains
        return cls(
            att_kp_per_s2=np.asarray(g.att_kp_per_s2, dtype=float),
            att_kd_per_s=np.asarray(g.att_kd_per_s, dtype=float),
            pos_p_per_s=np.array([g.pos_p_xy_per_s, g.pos_p_xy_per_s, g.pos_p_z_per_s]),
            vel_p_per_s=np.array([g.vel_p_xy_per_s, g.vel_p_xy_per_s, g.vel_p_z_per_s]),
            vel_i_per_s2=np.array([g.vel_i_xy_per_s2, g.vel_i_xy_per_s2, g.vel_i_z_per_s2]),
            vel_d=np.array([g.vel_d_xy, g.vel_d_xy, g.vel_d_z]),
            vel_i_max_m_s2=g.vel_i_max_m_s2,
            thrust_min_N=g.thrust_min_frac * af.thrust_max_N,
            thrust_max_N=g.thrust_max_frac * af.thrust_max_N,
        )


@dataclass(frozen=True)
class Setpoints:
    """Offboard setpoints of N vehicles (NED). NaN components are not controlled."""

    pos_ned_m: Array  # (N, 3)
    vel_ned_m_s: Array  # (N, 3)
    acc_ned_m_s2: Array  # (N, 3)
    yaw_rad: Array  # (N,)
    yaw_rate_rad_s: Array  # (N,)

    @classmethod
    def empty(cls, n: int) -> Setpoints:
        nan3 = np.full((n, 3), np.nan)
        return cls(nan3, nan3.copy(), nan3.copy(), np.full(n, np.nan), np.full(n, np.nan))


def wrap_pi(a: Array) -> Array:
    """Angles to [-π, π)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


# --------------------------------------------------------------------------------------------
# Outer loops: PX4-like position / velocity tracking
# --------------------------------------------------------------------------------------------


def _limit_velocity(vel_cmd: Array, limits: TrackingLimits) -> Array:
    vxy = np.hypot(vel_cmd[:, 0], vel_cmd[:, 1])
    scale = np.minimum(1.0, limits.xy_vel_max_m_s / np.maximum(vxy, 1e-12))
    out = vel_cmd.copy()
    out[:, 0] *= scale
    out[:, 1] *= scale
    out[:, 2] = np.minimum(np.maximum(out[:, 2], -limits.z_vel_max_up_m_s), limits.z_vel_max_dn_m_s)
    return out


def tracking_acceleration(
    pos_ned_m: Array,
    vel_ned_m_s: Array,
    acc_meas_ned_m_s2: Array,
    sp: Setpoints,
    vel_int_m_s2: Array,
    gains: ControlGains,
    limits: TrackingLimits,
    *,
    feedback_on_acc_xy: bool = True,
) -> tuple[Array, Array, BoolArray]:
    """Desired acceleration (N, 3) from setpoints with PX4 offboard semantics.

    Per axis: a finite position gives a velocity command K_p·(p_sp - p) plus the velocity
    setpoint as feed-forward where finite; a velocity alone is tracked as is; an axis with none
    of position, velocity and acceleration holds zero velocity. The velocity loop is
    K_v·(v_cmd - v) + I - K_d·a_meas; the acceleration setpoint is added as feed-forward. An axis
    with only an acceleration has no velocity loop (acceleration control). With
    ``feedback_on_acc_xy = False`` (no PD of eq. 20) x/y axes that carry an acceleration setpoint
    are flown by that acceleration alone (the paper's u_x = u_x^sw into eq. 19).

    Returns (acc_des, vel_err, vel_loop_active) ; the integrator is updated by the caller with
    :func:`_integrate` once saturation is known.
    """
    has_pos = np.isfinite(sp.pos_ned_m)
    has_vel = np.isfinite(sp.vel_ned_m_s)
    has_acc = np.isfinite(sp.acc_ned_m_s2)
    vel_cmd = np.where(has_pos, gains.pos_p_per_s * (np.where(has_pos, sp.pos_ned_m, 0.0) - pos_ned_m), 0.0)
    vel_cmd += np.where(has_vel, sp.vel_ned_m_s, 0.0)
    vel_cmd = _limit_velocity(vel_cmd, limits)
    active = has_pos | has_vel | ~has_acc
    if not feedback_on_acc_xy:
        active[:, 0:2] &= ~has_acc[:, 0:2]
    vel_err = vel_cmd - vel_ned_m_s
    acc_fb = gains.vel_p_per_s * vel_err + vel_int_m_s2 - gains.vel_d * acc_meas_ned_m_s2
    acc = np.where(active, acc_fb, 0.0) + np.where(has_acc, sp.acc_ned_m_s2, 0.0)
    # MPC_ACC_HOR_MAX on the horizontal part
    axy = np.hypot(acc[:, 0], acc[:, 1])
    scale = np.minimum(1.0, limits.acc_hor_max_m_s2 / np.maximum(axy, 1e-12))
    acc[:, 0] *= scale
    acc[:, 1] *= scale
    return acc, np.where(active, vel_err, 0.0), active


def limit_thrust_vector(
    acc_des_ned_m_s2: Array, params: QuadParams, gains: ControlGains, limits: TrackingLimits
) -> tuple[Array, BoolArray, BoolArray]:
    """Specific thrust vector t = g e3 - a (N, 3) [m/s²] within the limits, by priority.

    t points along the body z axis (down); |t| = F/m. First the vertical part is kept within
    [thrust_min, thrust_max]/m, then the horizontal part is cut to the tilt limit and to what
    the remaining thrust budget allows (PX4's "altitude has priority" rule).
    Returns (t, horizontal_saturated, vertical_saturated).
    """
    m = params.mass_kg
    t_min = gains.thrust_min_N / m
    t_max = gains.thrust_max_N / m
    tz_raw = params.gravity_m_s2 - acc_des_ned_m_s2[:, 2]
    tz = np.minimum(np.maximum(tz_raw, t_min), t_max)
    tx = -acc_des_ned_m_s2[:, 0]
    ty = -acc_des_ned_m_s2[:, 1]
    th = np.hypot(tx, ty)
    th_max = np.minimum(tz * np.tan(limits.tilt_max_rad), np.sqrt(np.maximum(t_max * t_max - tz * tz, 0.0)))
    scale = np.minimum(1.0, th_max / np.maximum(th, 1e-12))
    t = np.empty((tz.shape[0], 3))
    np.multiply(tx, scale, out=t[:, 0])
    np.multiply(ty, scale, out=t[:, 1])
    t[:, 2] = tz
    return t, scale < 1.0, tz != tz_raw


def desired_attitude(thrust_vec: Array, yaw_des_rad: Array) -> tuple[Array, Array]:
    """Roll and pitch (N,) that align the body z axis with ``thrust_vec`` (N, 3) at yaw ψ_d.

    Exact form of eq. 19: with v = Rz(-ψ_d) t, θ_d = atan2(v_x, v_z), φ_d = atan2(-v_y, |(v_x, v_z)|).
    """
    c = np.cos(yaw_des_rad)
    s = np.sin(yaw_des_rad)
    vx = c * thrust_vec[:, 0] + s * thrust_vec[:, 1]
    vy = -s * thrust_vec[:, 0] + c * thrust_vec[:, 1]
    vz = thrust_vec[:, 2]
    pitch = np.arctan2(vx, vz)
    roll = np.arctan2(-vy, np.hypot(vx, vz))
    return roll, pitch


def eq19_attitude(acc_n_m_s2: Array, acc_e_m_s2: Array, yaw_rad: Array, g: float) -> tuple[Array, Array]:
    """Eq. 19 literally, moved to NED/FRD (small angles): returns (φ_d, θ_d).

    The paper (z up, x/y its world axes) has φ_d = (u_x sin ψ - u_y cos ψ)/g and
    θ_d = (u_x cos ψ + u_y sin ψ)/g. With the reflection T = diag(1, -1, -1) of world and body
    (x stays north, y and z flip; roll keeps its sign, pitch and yaw flip) this becomes
    φ_d = (-a_N sin ψ + a_E cos ψ)/g and θ_d = -(a_N cos ψ + a_E sin ψ)/g.
    """
    s = np.sin(yaw_rad)
    c = np.cos(yaw_rad)
    return (-acc_n_m_s2 * s + acc_e_m_s2 * c) / g, -(acc_n_m_s2 * c + acc_e_m_s2 * s) / g


def eq15_thrust(tz_m_s2: Array, euler_rad: Array, params: QuadParams, gains: ControlGains) -> Array:
    """Eq. 15 in NED: F = m (g - a_z) / (cos θ cos φ) on the measured tilt, within thrust limits.

    ``tz_m_s2`` is g - a_z (the vertical specific thrust wanted, already limited).
    """
    cc = np.maximum(np.cos(euler_rad[:, 0]) * np.cos(euler_rad[:, 1]), _MIN_TILT_COS)
    return np.minimum(np.maximum(params.mass_kg * tz_m_s2 / cc, gains.thrust_min_N), gains.thrust_max_N)


# --------------------------------------------------------------------------------------------
# Inner loops: attitude (eq. 16-18) and mixer (eq. 21)
# --------------------------------------------------------------------------------------------


def attitude_torque(
    euler_rad: Array,
    omega_body_rad_s: Array,
    rotor_speed_rad_s: Array,
    euler_des_rad: Array,
    euler_rate_des_rad_s: Array,
    params: QuadParams,
    gains: ControlGains,
) -> Array:
    """Body torque (N, 3) [N m, FRD] of eq. 16-18 with the coupling cancelled.

    u^pd = k_p (ε_d - ε) + k_d (ε̇_d - ε̇) (eq. 18, yaw error wrapped to ±π), then
    τ = I ⊙ u^pd + Ω × (I Ω + h e3), h = J_r Σ spin_i ω_i: the gyroscopic and rotor terms of
    eq. 17 cancelled exactly, so that the closed loop is Ω̇ = u^pd.
    """
    err = euler_des_rad - euler_rad
    err[:, 2] = wrap_pi(err[:, 2])
    rates = euler_rates(euler_rad, omega_body_rad_s)
    u_pd = gains.att_kp_per_s2 * err + gains.att_kd_per_s * (euler_rate_des_rad_s - rates)
    I = params.inertia_kg_m2
    p, q, r = omega_body_rad_s[:, 0], omega_body_rad_s[:, 1], omega_body_rad_s[:, 2]
    Lx = I[0] * p
    Ly = I[1] * q
    Lz = I[2] * r + params.rotor_inertia_kg_m2 * (rotor_speed_rad_s @ params.spin)
    tau = I * u_pd
    tau[:, 0] += q * Lz - r * Ly
    tau[:, 1] += r * Lx - p * Lz
    tau[:, 2] += p * Ly - q * Lx
    return tau


def mix(thrust_N: Array, torque_N_m: Array, params: QuadParams) -> Array:
    """Eq. 21 with saturation: rotor speed commands (N, 4) [rad/s], never NaN.

    ω² = A⁻¹ (F, τ), brought into [ω_min², ω_max²] *before* the square root, with PX4's
    priorities (ControlAllocationSequentialDesaturation): roll and pitch first, then thrust,
    yaw last.

    1. thrust + roll/pitch part: if a rotor leaves the range, all four are shifted by the same
       amount (this changes only the collective thrust, because the torque rows of A sum to
       zero, so roll and pitch are kept) as far as that is possible;
    2. the yaw part is scaled down (by k ∈ [0, 1]) until it fits in the room left, so that a
       large yaw demand never costs thrust or roll/pitch;
    3. a final clip (only active when even roll/pitch alone do not fit).

    A NaN thrust or torque is read as 0 and ±inf as a huge value; the output is always finite.
    """
    wrench = np.concatenate([np.asarray(thrust_N, dtype=float)[:, None], torque_N_m], axis=1)
    # NaN -> 0, ±inf and absurd values -> ±1e9 (far beyond any rotor): w2 stays finite
    wrench = np.minimum(np.maximum(wrench, -_WRENCH_LIMIT), _WRENCH_LIMIT)
    wrench[np.isnan(wrench)] = 0.0
    lo = params.rotor_speed_min_rad_s**2
    hi = params.rotor_speed_max_rad_s**2
    base = wrench[:, :3] @ params.mixer[:, :3].T  # thrust, roll, pitch
    yaw = wrench[:, 3:4] * params.mixer[:, 3]  # yaw column
    s_lo = lo - base.min(axis=1)  # shift needed to lift the lowest rotor to the minimum
    s_hi = hi - base.max(axis=1)  # shift allowed before the highest rotor passes the maximum
    shift = np.where(s_lo <= s_hi, np.minimum(np.maximum(0.0, s_lo), s_hi), 0.5 * (s_lo + s_hi))
    base += shift[:, None]
    room = np.maximum(np.where(yaw > 0.0, hi - base, base - lo), 0.0)
    mag = np.abs(yaw)
    k = np.min(np.where(mag > 1e-9, room / np.maximum(mag, 1e-9), np.inf), axis=1)
    k = np.minimum(np.maximum(k, 0.0), 1.0)
    w2 = np.minimum(np.maximum(base + k[:, None] * yaw, lo), hi)
    return np.sqrt(w2)


# --------------------------------------------------------------------------------------------
# The whole cascade
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CascadeOutput:
    rotor_cmd_rad_s: Array  # (N, 4)
    thrust_cmd_N: Array  # (N,)
    acc_des_ned_m_s2: Array  # (N, 3) after limits (the acceleration the thrust vector asks for)
    euler_des_rad: Array  # (N, 3)
    vel_int_m_s2: Array  # (N, 3) updated integrator
    yaw_des_rad: Array  # (N,) updated yaw reference


def _integrate(
    vel_int: Array,
    vel_err: Array,
    active: BoolArray,
    sat_xy: BoolArray,
    sat_z: BoolArray,
    gains: ControlGains,
    dt_s: float,
) -> Array:
    """Velocity integrator with conditional integration (frozen on saturated axes) and a clamp."""
    upd = vel_int + gains.vel_i_per_s2 * vel_err * dt_s
    frozen = np.empty(vel_int.shape, dtype=bool)
    frozen[:, 0] = sat_xy
    frozen[:, 1] = sat_xy
    frozen[:, 2] = sat_z
    out = np.where(frozen, vel_int, upd)
    out = np.where(active, out, 0.0)
    return np.minimum(np.maximum(out, -gains.vel_i_max_m_s2), gains.vel_i_max_m_s2)


def cascade(
    x: Array,
    acc_meas_ned_m_s2: Array,
    sp: Setpoints,
    vel_int_m_s2: Array,
    yaw_des_rad: Array,
    armed: BoolArray,
    on_ground: BoolArray,
    params: QuadParams,
    gains: ControlGains,
    limits: TrackingLimits,
    dt_s: float,
    *,
    use_pd_eq20: bool = True,
) -> CascadeOutput:
    """One control step for N vehicles on the packed state ``x`` (N, 16) (see swarmgcs.scenario.dynamics).

    Disarmed vehicles get zero rotor commands; disarmed or resting vehicles have their velocity
    integrators reset (PX4 resets them while landed). ``yaw_des_rad`` is the yaw reference that
    a NaN yaw keeps (yaw hold) and a yaw-rate setpoint advances by ``dt_s``.
    """
    pos = x[:, POS]
    vel = x[:, VEL]
    eul = x[:, EUL]
    omg = x[:, OMG]
    rot = x[:, ROT]
    # yaw reference
    has_yaw = np.isfinite(sp.yaw_rad)
    has_rate = np.isfinite(sp.yaw_rate_rad_s)
    rate = np.where(has_rate, sp.yaw_rate_rad_s, 0.0)
    yaw_des = np.where(has_yaw, sp.yaw_rad, wrap_pi(yaw_des_rad + rate * dt_s))
    # outer loops
    acc, vel_err, active = tracking_acceleration(
        pos, vel, acc_meas_ned_m_s2, sp, vel_int_m_s2, gains, limits, feedback_on_acc_xy=use_pd_eq20
    )
    t_vec, sat_xy, sat_z = limit_thrust_vector(acc, params, gains, limits)
    resting = on_ground | ~armed
    vel_int = _integrate(vel_int_m_s2, vel_err, active & ~resting[:, None], sat_xy, sat_z, gains, dt_s)
    roll_d, pitch_d = desired_attitude(t_vec, yaw_des)
    euler_des = np.empty_like(eul)
    euler_des[:, 0] = roll_d
    euler_des[:, 1] = pitch_d
    euler_des[:, 2] = yaw_des
    thrust = eq15_thrust(t_vec[:, 2], eul, params, gains)
    rate_des = np.zeros_like(eul)
    rate_des[:, 2] = rate
    tau = attitude_torque(eul, omg, rot, euler_des, rate_des, params, gains)
    cmd = mix(thrust, tau, params)
    cmd = np.where(armed[:, None], cmd, 0.0)
    acc_des = t_vec.copy()
    acc_des[:, 0] = -t_vec[:, 0]
    acc_des[:, 1] = -t_vec[:, 1]
    acc_des[:, 2] = params.gravity_m_s2 - t_vec[:, 2]
    return CascadeOutput(
        rotor_cmd_rad_s=cmd,
        thrust_cmd_N=np.where(armed, thrust, 0.0),
        acc_des_ned_m_s2=acc_des,
        euler_des_rad=euler_des,
        vel_int_m_s2=vel_int,
        yaw_des_rad=yaw_des,
    )
