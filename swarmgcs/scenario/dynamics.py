"""Quadrotor rigid-body dynamics (paper eq. 8-14), vectorised over N vehicles.

Frames and the paper
--------------------
The paper writes eq. 8 with z up: ``m p̈ = -m g e3 + F R e3`` and a body frame whose z axis
points along the thrust (FLU). Here, as in PX4, the world frame is **NED** (z down, metres, ground
plane at z = 0) and the body frame **FRD** (x forward, y right, z down). Both changes are the
reflection T = diag(1, -1, -1) applied to the world and to the body axes, so that

- eq. 8 becomes ``m v̇ = m g e3 - F R e3 - D v``: gravity along +z (down), thrust along the body
  -z axis (the thrust magnitude F of eq. 9-10 is unchanged); ``D`` is an optional linear drag
  (not in the paper; zero gives eq. 8 exactly);
- ``I Ω̇ = -Ω × (I Ω + h) + τ`` with the rotors' angular momentum h (its gyroscopic effect is
  the J_r ω_r term of eq. 17, which eq. 8 leaves out);
- the torques of eq. 11 keep the paper's rotor numbering and spin directions and turn into
  ``τ_FRD = T τ_paper = (l (F2 - F4), l (F1 - F3), -(M1 - M2 + M3 - M4))``: rotor 2 (left)
  still rolls right-wing-down, rotor 1 (front) now pitches nose-up (positive FRD pitch);
- eq. 14 is used unchanged: with roll φ, pitch θ, yaw ψ of the Z-Y-X sequence, R(φ, θ, ψ) =
  Rz(ψ) Ry(θ) Rx(φ) maps FRD body vectors to NED world vectors (the aerospace convention), e.g.
  a positive pitch raises the nose and a positive yaw turns from north towards east.

Motors (eq. 13)
---------------
The paper writes ``ω̇_i = τ_m (ω_i^des - ω_i)`` and calls τ_m a gain, i.e. a rate [1/s]. The
airframe stores the *time constant* ``tau_motor_s`` = 1/τ_m [s], so ``ω̇ = (ω_des - ω)/tau_motor_s``
and a step reaches 1 - 1/e ≈ 63 % after tau_motor_s seconds (= "1/τ_m" in the paper's notation).

Integration
-----------
The state of N vehicles is one packed float array ``(N, 16)``, see :data:`STATE_SIZE` and the
slices below; :class:`QuadState` is the typed view with units in the field names.
:func:`rk4_step` advances it by one fixed step with the rotor command held (zero-order hold, as a
digital controller does). The default rate, :data:`DEFAULT_PHYSICS_RATE_HZ` = 500 Hz, comes from
the fastest mode of the Crazyflie: its motor lag (12.5 ms) and the roll/pitch loop (ω_n = 20
rad/s, crossover ≈ 32 rad/s): 2 ms steps give 6 steps per motor time constant, an RK4 local
error of order (h/τ)^5 / 120 ≈ 1e-6 of a transient, and a zero-order-hold phase loss at the
attitude crossover of ω h / 2 ≈ 2°. RK4 rather than semi-implicit Euler: for the same accuracy
semi-implicit Euler needs steps ≪ 12.5 ms (its error is first order: free fall from rest is off
by g t h / 2), and 4 derivative evaluations at 500 Hz cost less than 1 at ≥ 2 kHz once the
controller, which runs once per step, is counted.

Ground contact
--------------
:func:`ground_contact` is applied after every step: the ground is the plane z_ned = 0. A vehicle
whose step ends at or below it is put on it (z = 0, level, zero linear and angular velocity). A
vehicle that was already resting stays exactly where it was (no sliding, no yaw creep) until its
thrust exceeds its weight, which the step itself shows by ending above the ground (lift-off).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from swarmgcs.scenario.airframe import STANDARD_GRAVITY_M_S2, Airframe

__all__ = [
    "DEFAULT_PHYSICS_RATE_HZ",
    "EUL",
    "OMG",
    "POS",
    "ROT",
    "STATE_SIZE",
    "VEL",
    "ContactResult",
    "QuadParams",
    "QuadState",
    "QuadStateDot",
    "allocation_matrix",
    "derivative",
    "derivative_packed",
    "euler_rates",
    "ground_contact",
    "pack",
    "paper_wrench",
    "rk4_step",
    "rotation_matrix",
    "rotor_wrench",
    "thrust_axis_ned",
    "unpack",
]

Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

DEFAULT_PHYSICS_RATE_HZ = 500.0

# Packed state layout (N, 16): position NED [m], velocity NED [m/s], Euler roll/pitch/yaw [rad],
# body rates p/q/r FRD [rad/s], rotor speeds ω1..ω4 [rad/s].
POS = slice(0, 3)
VEL = slice(3, 6)
EUL = slice(6, 9)
OMG = slice(9, 12)
ROT = slice(12, 16)
STATE_SIZE = 16

_MIN_COS_PITCH = 1e-6  # guard of the Euler kinematics at θ = ±90° (never reached in flight)


@dataclass(frozen=True)
class QuadState:
    """State of N vehicles (world NED, body FRD); every array has N rows."""

    pos_ned_m: Array  # (N, 3)
    vel_ned_m_s: Array  # (N, 3)
    euler_rad: Array  # (N, 3) roll φ, pitch θ, yaw ψ (Z-Y-X, eq. 14)
    omega_body_rad_s: Array  # (N, 3) p, q, r
    rotor_speed_rad_s: Array  # (N, 4) ω1..ω4 (paper numbering)


@dataclass(frozen=True)
class QuadStateDot:
    """Time derivative of :class:`QuadState`."""

    vel_ned_m_s: Array  # d pos / dt
    acc_ned_m_s2: Array  # d vel / dt
    euler_rate_rad_s: Array  # d euler / dt
    omega_dot_body_rad_s2: Array  # d omega / dt
    rotor_acc_rad_s2: Array  # d rotor speed / dt


@dataclass(frozen=True)
class QuadParams:
    """Numeric model of one airframe, derived once from :class:`Airframe` (see ``from_airframe``).

    ``allocation`` maps squared rotor speeds [rad²/s²] to (F [N], τx, τy, τz [N m]) in FRD
    (eq. 9-12 in this module's frames); ``mixer`` is its inverse (eq. 21). ``spin`` is +1 for a
    rotor spinning about +z_FRD (rotors 1, 3), -1 otherwise; h = J_r Σ spin_i ω_i along z_FRD.
    """

    mass_kg: float
    gravity_m_s2: float
    inertia_kg_m2: Array  # (3,) Ixx, Iyy, Izz
    rotor_inertia_kg_m2: float
    k_f_N_s2: float
    k_m_N_m_s2: float
    arm_length_m: float
    tau_motor_s: float
    rotor_speed_min_rad_s: float
    rotor_speed_max_rad_s: float
    drag_N_s_m: Array  # (3,)
    hard_landing_speed_m_s: float
    allocation: Array  # (4, 4)
    mixer: Array  # (4, 4)
    spin: Array  # (4,)

    @classmethod
    def from_airframe(cls, af: Airframe, gravity_m_s2: float = STANDARD_GRAVITY_M_S2) -> QuadParams:
        alloc = allocation_matrix(af.configuration, af.arm_length_m, af.k_f_N_s2, af.k_m_N_m_s2)
        return cls(
            mass_kg=af.mass_kg,
            gravity_m_s2=gravity_m_s2,
            inertia_kg_m2=np.asarray(af.inertia_kg_m2, dtype=float),
            rotor_inertia_kg_m2=af.rotor_inertia_kg_m2,
            k_f_N_s2=af.k_f_N_s2,
            k_m_N_m_s2=af.k_m_N_m_s2,
            arm_length_m=af.arm_length_m,
            tau_motor_s=af.tau_motor_s,
            rotor_speed_min_rad_s=af.rotor_speed_min_rad_s,
            rotor_speed_max_rad_s=af.rotor_speed_max_rad_s,
            drag_N_s_m=np.asarray(af.drag_N_s_m, dtype=float),
            hard_landing_speed_m_s=af.hard_landing_speed_m_s,
            allocation=alloc,
            mixer=np.linalg.inv(alloc).astype(np.float64),
            spin=np.array([1.0, -1.0, 1.0, -1.0]),
        )

    @property
    def hover_rotor_speed_rad_s(self) -> float:
        return float(np.sqrt(self.mass_kg * self.gravity_m_s2 / (4.0 * self.k_f_N_s2)))

    @property
    def thrust_max_N(self) -> float:
        return 4.0 * self.k_f_N_s2 * self.rotor_speed_max_rad_s**2


def allocation_matrix(configuration: str, arm_length_m: float, k_f_N_s2: float, k_m_N_m_s2: float) -> Array:
    """A with (F, τx, τy, τz)_FRD = A · (ω1², ω2², ω3², ω4²).

    Rotor i sits at angle β_i from the nose (clockwise seen from above, i.e. towards +y_FRD):
    plus: β = 0°, -90°, 180°, 90° (front, left, back, right, the paper's Fig. 2); x: the same
    turned by +45°. A thrust f_i along -z at r_i = l (cos β_i, sin β_i, 0) gives the torque
    r_i × (0, 0, -f_i) = (-y_i f_i, x_i f_i, 0); the drag moment is -spin_i k_M ω_i² about z.
    For "plus" the rows are exactly eq. 9 and eq. 11 mapped to FRD (see the module docstring).
    """
    if configuration == "plus":
        beta = np.radians([0.0, -90.0, 180.0, 90.0])
    elif configuration == "x":
        beta = np.radians([45.0, -45.0, 225.0, 135.0])
    else:
        raise ValueError(f"unknown configuration {configuration!r}")
    x = arm_length_m * np.cos(beta)
    y = arm_length_m * np.sin(beta)
    x[np.abs(x) < 1e-15 * arm_length_m] = 0.0
    y[np.abs(y) < 1e-15 * arm_length_m] = 0.0
    spin = np.array([1.0, -1.0, 1.0, -1.0])
    return np.vstack(
        [
            k_f_N_s2 * np.ones(4),
            -k_f_N_s2 * y,
            k_f_N_s2 * x,
            -k_m_N_m_s2 * spin,
        ]
    )


def paper_wrench(rotor_speed_rad_s: Array, arm_length_m: float, k_f_N_s2: float, k_m_N_m_s2: float) -> Array:
    """Eq. 9-12 exactly as printed (paper frame, z up, '+' layout): (N, 4) -> (N, 4) of
    (F, τφ, τθ, τψ). Reference for tests; the simulator uses :func:`rotor_wrench` (FRD)."""
    w2 = np.asarray(rotor_speed_rad_s, dtype=float) ** 2
    Fi = k_f_N_s2 * w2  # eq. 10
    Mi = k_m_N_m_s2 * w2  # eq. 12
    F = Fi.sum(axis=-1)  # eq. 9
    l = arm_length_m
    tau_phi = l * (Fi[..., 1] - Fi[..., 3])  # eq. 11
    tau_theta = l * (Fi[..., 2] - Fi[..., 0])
    tau_psi = Mi[..., 0] - Mi[..., 1] + Mi[..., 2] - Mi[..., 3]
    return np.stack([F, tau_phi, tau_theta, tau_psi], axis=-1)


def rotor_wrench(rotor_speed_rad_s: Array, params: QuadParams) -> Array:
    """(F [N], τx, τy, τz [N m]) in FRD from rotor speeds (N, 4) -> (N, 4)."""
    w = np.asarray(rotor_speed_rad_s, dtype=float)
    return (w * w) @ params.allocation.T


def rotation_matrix(euler_rad: Array) -> Array:
    """Eq. 14: R = Rz(ψ) Ry(θ) Rx(φ), body -> world, for euler (N, 3) -> (N, 3, 3)."""
    e = np.asarray(euler_rad, dtype=float)
    s = np.sin(e)
    c = np.cos(e)
    sf, st, sp = s[..., 0], s[..., 1], s[..., 2]
    cf, ct, cp = c[..., 0], c[..., 1], c[..., 2]
    R = np.empty((*e.shape[:-1], 3, 3))
    R[..., 0, 0] = ct * cp
    R[..., 0, 1] = sf * st * cp - cf * sp
    R[..., 0, 2] = cf * st * cp + sf * sp
    R[..., 1, 0] = ct * sp
    R[..., 1, 1] = sf * st * sp + cf * cp
    R[..., 1, 2] = cf * st * sp - sf * cp
    R[..., 2, 0] = -st
    R[..., 2, 1] = sf * ct
    R[..., 2, 2] = cf * ct
    return R


def thrust_axis_ned(euler_rad: Array) -> Array:
    """R e3 (the body z axis in NED), the third column of eq. 14: (N, 3) -> (N, 3)."""
    e = np.asarray(euler_rad, dtype=float)
    s = np.sin(e)
    c = np.cos(e)
    sf, st, sp = s[..., 0], s[..., 1], s[..., 2]
    cf, ct, cp = c[..., 0], c[..., 1], c[..., 2]
    return np.stack([cf * st * cp + sf * sp, cf * st * sp - sf * cp, cf * ct], axis=-1)


def euler_rates(euler_rad: Array, omega_body_rad_s: Array) -> Array:
    """Z-Y-X Euler angle rates from body rates: (φ̇, θ̇, ψ̇) = W(φ, θ) Ω, shapes (N, 3)."""
    e = np.asarray(euler_rad, dtype=float)
    w = np.asarray(omega_body_rad_s, dtype=float)
    sf = np.sin(e[..., 0])
    cf = np.cos(e[..., 0])
    ct = np.cos(e[..., 1])
    ct = np.where(np.abs(ct) < _MIN_COS_PITCH, np.copysign(_MIN_COS_PITCH, ct), ct)
    tt = np.sin(e[..., 1]) / ct
    p, q, r = w[..., 0], w[..., 1], w[..., 2]
    a = q * sf + r * cf
    return np.stack([p + a * tt, q * cf - r * sf, a / ct], axis=-1)


def derivative_packed(x: Array, rotor_cmd_rad_s: Array, params: QuadParams) -> Array:
    """Eq. 8-13 on the packed state (N, 16) with rotor commands (N, 4) -> d x / dt (N, 16)."""
    m = params.mass_kg
    I = params.inertia_kg_m2
    e = x[:, EUL]
    s = np.sin(e)
    c = np.cos(e)
    sf, st, sp = s[:, 0], s[:, 1], s[:, 2]
    cf, ct, cp = c[:, 0], c[:, 1], c[:, 2]
    v = x[:, VEL]
    w = x[:, OMG]
    om = x[:, ROT]
    wrench = (om * om) @ params.allocation.T  # eq. 9-12: F, τx, τy, τz
    f_m = wrench[:, 0] / m
    out = np.empty_like(x)
    out[:, POS] = v
    # eq. 8 (NED): v̇ = g e3 - (F/m) R e3 - (D/m) v, R e3 from eq. 14
    acc = out[:, VEL]
    acc[:, 0] = -f_m * (cf * st * cp + sf * sp)
    acc[:, 1] = -f_m * (cf * st * sp - sf * cp)
    acc[:, 2] = params.gravity_m_s2 - f_m * (cf * ct)
    acc -= v * (params.drag_N_s_m / m)
    # Euler kinematics (Z-Y-X)
    ct_safe = np.where(np.abs(ct) < _MIN_COS_PITCH, np.copysign(_MIN_COS_PITCH, ct), ct)
    p, q, r = w[:, 0], w[:, 1], w[:, 2]
    a = q * sf + r * cf
    out[:, 6] = p + a * (st / ct_safe)
    out[:, 7] = q * cf - r * sf
    out[:, 8] = a / ct_safe
    # eq. 8 rotational part with rotor gyroscopics: I Ω̇ = τ - Ω × (I Ω + h e3)
    Lx = I[0] * p
    Ly = I[1] * q
    Lz = I[2] * r + params.rotor_inertia_kg_m2 * (om @ params.spin)
    out[:, 9] = (wrench[:, 1] - (q * Lz - r * Ly)) / I[0]
    out[:, 10] = (wrench[:, 2] - (r * Lx - p * Lz)) / I[1]
    out[:, 11] = (wrench[:, 3] - (p * Ly - q * Lx)) / I[2]
    # eq. 13: first-order motor lag
    out[:, ROT] = (rotor_cmd_rad_s - om) / params.tau_motor_s
    return out


def pack(state: QuadState) -> Array:
    """QuadState -> packed (N, 16)."""
    return np.concatenate(
        [
            np.asarray(state.pos_ned_m, dtype=float),
            np.asarray(state.vel_ned_m_s, dtype=float),
            np.asarray(state.euler_rad, dtype=float),
            np.asarray(state.omega_body_rad_s, dtype=float),
            np.asarray(state.rotor_speed_rad_s, dtype=float),
        ],
        axis=1,
    )


def unpack(x: Array) -> QuadState:
    """Packed (N, 16) -> QuadState (copies)."""
    return QuadState(
        pos_ned_m=x[:, POS].copy(),
        vel_ned_m_s=x[:, VEL].copy(),
        euler_rad=x[:, EUL].copy(),
        omega_body_rad_s=x[:, OMG].copy(),
        rotor_speed_rad_s=x[:, ROT].copy(),
    )


def derivative(state: QuadState, rotor_cmd_rad_s: Array, params: QuadParams) -> QuadStateDot:
    """Eq. 8-13: the time derivative of ``state`` under rotor commands (N, 4) [rad/s]."""
    d = derivative_packed(pack(state), np.asarray(rotor_cmd_rad_s, dtype=float), params)
    return QuadStateDot(
        vel_ned_m_s=d[:, POS],
        acc_ned_m_s2=d[:, VEL],
        euler_rate_rad_s=d[:, EUL],
        omega_dot_body_rad_s2=d[:, OMG],
        rotor_acc_rad_s2=d[:, ROT],
    )


def rk4_step(x: Array, rotor_cmd_rad_s: Array, params: QuadParams, dt_s: float) -> Array:
    """One classical Runge-Kutta step of eq. 8-13 with the rotor command held over the step."""
    h2 = 0.5 * dt_s
    k1 = derivative_packed(x, rotor_cmd_rad_s, params)
    k2 = derivative_packed(x + h2 * k1, rotor_cmd_rad_s, params)
    k3 = derivative_packed(x + h2 * k2, rotor_cmd_rad_s, params)
    k4 = derivative_packed(x + dt_s * k3, rotor_cmd_rad_s, params)
    return x + (dt_s / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)


@dataclass(frozen=True)
class ContactResult:
    """Outcome of :func:`ground_contact` for one step."""

    x: Array  # (N, 16) state after contact
    on_ground: BoolArray  # (N,)
    touchdown: BoolArray  # (N,) reached the ground during this step
    liftoff: BoolArray  # (N,) left the ground during this step
    impact_speed_m_s: Array  # (N,) downward speed at touchdown (0 where no touchdown)


def ground_contact(x_prev: Array, x_new: Array, on_ground_prev: BoolArray) -> ContactResult:
    """Ground plane z_ned = 0 after one step from ``x_prev`` to ``x_new`` (both (N, 16)).

    - resting before and the step ends at or below the ground: restore the previous pose (no
      sliding, no yaw creep), level, zero velocities; rotor speeds evolve freely;
    - airborne before and the step ends at or below the ground: touchdown; z = 0, level, zero
      velocity; ``impact_speed_m_s`` is the downward speed the step ended with;
    - resting before and the step ends above the ground: lift-off (thrust beat weight).
    """
    below = x_new[:, 2] >= 0.0
    touchdown = below & ~on_ground_prev
    stay = below & on_ground_prev
    liftoff = on_ground_prev & ~below
    impact = np.where(touchdown, np.maximum(x_new[:, 5], 0.0), 0.0)
    if np.any(below):
        x = x_new.copy()
        if np.any(stay):
            x[stay, 0:2] = x_prev[stay, 0:2]
            x[stay, 8] = x_prev[stay, 8]
        x[below, 2] = 0.0
        x[below, 3:8] = 0.0  # velocity, roll, pitch
        x[below, 9:12] = 0.0  # body rates
    else:
        x = x_new
    return ContactResult(x=x, on_ground=below, touchdown=touchdown, liftoff=liftoff, impact_speed_m_s=impact)
