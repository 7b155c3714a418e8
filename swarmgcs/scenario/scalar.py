"""One physics substep of a small fleet in plain Python floats: the same model, the same operations.

For a fleet of a few vehicles, :meth:`swarmgcs.scenario.fleet.Fleet._substep`'s numpy form costs
mostly numpy's per-call overhead (several thousand instructions per call on arrays of six
numbers, some 500 calls per substep), not arithmetic. :func:`substep` computes the same substep
vehicle by vehicle on Python floats with the ``math`` module: the control cascade of
``swarmgcs.scenario.control.cascade`` (eq. 15-21 with PX4 offboard tracking), one RK4 step of
``swarmgcs.scenario.dynamics.derivative_packed`` (eq. 8-13) and ``ground_contact``, term by term in
the same order. Results agree with the numpy form to rounding (``math`` and numpy's sin/cos/hypot
may differ in the last bit, and BLAS may sum the small matrix products in another order);
tests/test_dynamics.py checks both against the frozen reference of tests/data/physics_reference.npz.
``Fleet`` uses this path up to :data:`SCALAR_MAX_VEHICLES` vehicles and the numpy form above.

A vehicle that is disarmed, resting and whose rotors are stopped (ω = 0 exactly) is not
integrated: its step is exactly the identity on the state (the ground holds it, nothing turns),
which is what the full computation gives, so it is skipped (PX4's land detector keeps a landed,
disarmed vehicle still in the same way). Only its yaw reference follows a yaw-rate setpoint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from swarmgcs.scenario.control import _MIN_TILT_COS, _WRENCH_LIMIT, ControlGains, TrackingLimits
from swarmgcs.scenario.dynamics import _MIN_COS_PITCH, QuadParams

__all__ = ["SCALAR_MAX_VEHICLES", "ScalarModel", "SubstepResult", "substep"]

SCALAR_MAX_VEHICLES = 16
"""Largest fleet stepped by :func:`substep`: the two forms cost about the same at 16-24 F450s
(per substep, 250 Hz, on this 2-core machine: 8 vehicles 0.25 ms here vs 0.63 ms numpy, 16 about
0.65 ms both, 32 1.2 ms vs 0.77 ms)."""

_PI = math.pi
_TWO_PI = 2.0 * math.pi
_INF = math.inf
_LIMIT_FIELDS = ("xy_vel_max_m_s", "z_vel_max_up_m_s", "z_vel_max_dn_m_s", "acc_hor_max_m_s2", "tilt_max_rad")


def _wrap(a: float) -> float:
    return (a + _PI) % _TWO_PI - _PI


def _clip(v: float, lo: float, hi: float) -> float:
    return min(max(v, lo), hi)


@dataclass(frozen=True, slots=True)
class ScalarModel:
    """The airframe's numbers as Python floats (from QuadParams and ControlGains)."""

    m: float
    g: float
    ix: float
    iy: float
    iz: float
    jr: float
    tau_m: float
    dm: tuple[float, float, float]  # drag / mass
    alloc: tuple[tuple[float, float, float, float], ...]  # (4, 4)
    mixer: tuple[tuple[float, float, float, float], ...]  # (4, 4)
    spin: tuple[float, float, float, float]
    lo: float  # ω_min²
    hi: float  # ω_max²
    hard_landing_m_s: float
    kp_att: tuple[float, float, float]
    kd_att: tuple[float, float, float]
    kp_pos: tuple[float, float, float]
    kp_vel: tuple[float, float, float]
    ki_vel: tuple[float, float, float]
    kd_vel: tuple[float, float, float]
    i_max: float
    thrust_min_N: float
    thrust_max_N: float
    dyn: tuple[float, ...] = ()  # the constants of _derivative, in its order (set by build)

    @classmethod
    def build(cls, p: QuadParams, gains: ControlGains) -> ScalarModel:
        def t3(a: object) -> tuple[float, float, float]:
            v = [float(x) for x in a]  # type: ignore[attr-defined]
            return v[0], v[1], v[2]

        def t4x4(a: object) -> tuple[tuple[float, float, float, float], ...]:
            return tuple((float(r[0]), float(r[1]), float(r[2]), float(r[3])) for r in a)  # type: ignore[attr-defined]

        I = t3(p.inertia_kg_m2)
        drag = t3(p.drag_N_s_m)
        alloc = t4x4(p.allocation)
        spin = (float(p.spin[0]), float(p.spin[1]), float(p.spin[2]), float(p.spin[3]))
        dm = (drag[0] / p.mass_kg, drag[1] / p.mass_kg, drag[2] / p.mass_kg)
        dyn = (*alloc[0], *alloc[1], *alloc[2], *alloc[3], float(p.mass_kg), float(p.gravity_m_s2), *dm, *I,
               float(p.rotor_inertia_kg_m2), *spin, float(p.tau_motor_s))
        return cls(
            m=float(p.mass_kg), g=float(p.gravity_m_s2), ix=I[0], iy=I[1], iz=I[2], jr=float(p.rotor_inertia_kg_m2),
            tau_m=float(p.tau_motor_s), dm=(drag[0] / p.mass_kg, drag[1] / p.mass_kg, drag[2] / p.mass_kg),
            alloc=t4x4(p.allocation), mixer=t4x4(p.mixer),
            spin=(float(p.spin[0]), float(p.spin[1]), float(p.spin[2]), float(p.spin[3])),
            lo=float(p.rotor_speed_min_rad_s) ** 2, hi=float(p.rotor_speed_max_rad_s) ** 2,
            hard_landing_m_s=float(p.hard_landing_speed_m_s),
            kp_att=t3(gains.att_kp_per_s2), kd_att=t3(gains.att_kd_per_s), kp_pos=t3(gains.pos_p_per_s),
            kp_vel=t3(gains.vel_p_per_s), ki_vel=t3(gains.vel_i_per_s2), kd_vel=t3(gains.vel_d),
            i_max=float(gains.vel_i_max_m_s2), thrust_min_N=float(gains.thrust_min_N),
            thrust_max_N=float(gains.thrust_max_N), dyn=dyn,
        )


def limit_rows(limits: TrackingLimits, n: int) -> list[tuple[float, ...]]:
    """Per-vehicle (xy_vel_max, z_vel_max_up, z_vel_max_dn, acc_hor_max, tilt_max) rows."""
    cols = []
    for name in _LIMIT_FIELDS:
        v = getattr(limits, name)
        if isinstance(v, float | int):
            cols.append([float(v)] * n)
        elif isinstance(v, np.ndarray) and v.shape == (n,) and v.dtype == np.float64:
            cols.append(v.tolist())
        else:
            cols.append(np.broadcast_to(np.asarray(v, dtype=float), (n,)).tolist())
    return list(zip(*cols, strict=True))


def _derivative(x: list[float], c: float, k: list[float] | None, cmd: list[float], K: tuple[float, ...]) -> list[float]:
    """Eq. 8-13 for one vehicle at the state x + c k (x itself when k is None), term by term as
    ``dynamics.derivative_packed`` (positions do not enter it). K: :attr:`ScalarModel.dyn`."""
    _, _, _, v0, v1, v2, e0, e1, e2, p, q, r, o1, o2, o3, o4 = x
    if k is not None:
        _, _, _, k3, k4, k5, k6, k7, k8, k9, k10, k11, k12, k13, k14, k15 = k
        v0 = v0 + c * k3
        v1 = v1 + c * k4
        v2 = v2 + c * k5
        e0 = e0 + c * k6
        e1 = e1 + c * k7
        e2 = e2 + c * k8
        p = p + c * k9
        q = q + c * k10
        r = r + c * k11
        o1 = o1 + c * k12
        o2 = o2 + c * k13
        o3 = o3 + c * k14
        o4 = o4 + c * k15
    (a00, a01, a02, a03, a10, a11, a12, a13, a20, a21, a22, a23, a30, a31, a32, a33,
     m, g, dm0, dm1, dm2, ix, iy, iz, jr, s0, s1, s2, s3, tau) = K
    sin = math.sin
    cos = math.cos
    sf = sin(e0)
    st = sin(e1)
    sp = sin(e2)
    cf = cos(e0)
    ct = cos(e1)
    cp = cos(e2)
    w1 = o1 * o1
    w2 = o2 * o2
    w3 = o3 * o3
    w4 = o4 * o4
    f_m = (a00 * w1 + a01 * w2 + a02 * w3 + a03 * w4) / m
    tx = a10 * w1 + a11 * w2 + a12 * w3 + a13 * w4
    ty = a20 * w1 + a21 * w2 + a22 * w3 + a23 * w4
    tz = a30 * w1 + a31 * w2 + a32 * w3 + a33 * w4
    acc0 = -f_m * (cf * st * cp + sf * sp) - v0 * dm0
    acc1 = -f_m * (cf * st * sp - sf * cp) - v1 * dm1
    acc2 = (g - f_m * (cf * ct)) - v2 * dm2
    if abs(ct) < _MIN_COS_PITCH:
        ct = math.copysign(_MIN_COS_PITCH, ct)
    aa = q * sf + r * cf
    Lx = ix * p
    Ly = iy * q
    Lz = iz * r + jr * (o1 * s0 + o2 * s1 + o3 * s2 + o4 * s3)
    c0, c1, c2, c3 = cmd
    return [
        v0, v1, v2, acc0, acc1, acc2,
        p + aa * (st / ct), q * cf - r * sf, aa / ct,
        (tx - (q * Lz - r * Ly)) / ix, (ty - (r * Lx - p * Lz)) / iy, (tz - (p * Ly - q * Lx)) / iz,
        (c0 - o1) / tau, (c1 - o2) / tau, (c2 - o3) / tau, (c3 - o4) / tau,
    ]


def _rk4(x: list[float], cmd: list[float], md: ScalarModel, h: float) -> list[float]:
    h2 = 0.5 * h
    K = md.dyn
    a = _derivative(x, 0.0, None, cmd, K)
    b = _derivative(x, h2, a, cmd, K)
    c = _derivative(x, h2, b, cmd, K)
    d = _derivative(x, h, c, cmd, K)
    h6 = h / 6.0
    return [
        x[0] + h6 * (a[0] + 2.0 * (b[0] + c[0]) + d[0]), x[1] + h6 * (a[1] + 2.0 * (b[1] + c[1]) + d[1]),
        x[2] + h6 * (a[2] + 2.0 * (b[2] + c[2]) + d[2]), x[3] + h6 * (a[3] + 2.0 * (b[3] + c[3]) + d[3]),
        x[4] + h6 * (a[4] + 2.0 * (b[4] + c[4]) + d[4]), x[5] + h6 * (a[5] + 2.0 * (b[5] + c[5]) + d[5]),
        x[6] + h6 * (a[6] + 2.0 * (b[6] + c[6]) + d[6]), x[7] + h6 * (a[7] + 2.0 * (b[7] + c[7]) + d[7]),
        x[8] + h6 * (a[8] + 2.0 * (b[8] + c[8]) + d[8]), x[9] + h6 * (a[9] + 2.0 * (b[9] + c[9]) + d[9]),
        x[10] + h6 * (a[10] + 2.0 * (b[10] + c[10]) + d[10]), x[11] + h6 * (a[11] + 2.0 * (b[11] + c[11]) + d[11]),
        x[12] + h6 * (a[12] + 2.0 * (b[12] + c[12]) + d[12]), x[13] + h6 * (a[13] + 2.0 * (b[13] + c[13]) + d[13]),
        x[14] + h6 * (a[14] + 2.0 * (b[14] + c[14]) + d[14]), x[15] + h6 * (a[15] + 2.0 * (b[15] + c[15]) + d[15]),
    ]


def _mix(thrust: float, t0: float, t1: float, t2: float, md: ScalarModel) -> list[float]:
    """Eq. 21 with PX4's desaturation, as ``control.mix`` for one vehicle (unrolled over the rotors)."""
    L = _WRENCH_LIMIT
    w0 = 0.0 if math.isnan(thrust) else min(max(thrust, -L), L)
    w1 = 0.0 if math.isnan(t0) else min(max(t0, -L), L)
    w2 = 0.0 if math.isnan(t1) else min(max(t1, -L), L)
    w3 = 0.0 if math.isnan(t2) else min(max(t2, -L), L)
    lo, hi = md.lo, md.hi
    r0, r1, r2, r3 = md.mixer
    b0 = w0 * r0[0] + w1 * r0[1] + w2 * r0[2]
    b1 = w0 * r1[0] + w1 * r1[1] + w2 * r1[2]
    b2 = w0 * r2[0] + w1 * r2[1] + w2 * r2[2]
    b3 = w0 * r3[0] + w1 * r3[1] + w2 * r3[2]
    y0 = w3 * r0[3]
    y1 = w3 * r1[3]
    y2 = w3 * r2[3]
    y3 = w3 * r3[3]
    s_lo = lo - min(b0, b1, b2, b3)
    s_hi = hi - max(b0, b1, b2, b3)
    shift = min(max(0.0, s_lo), s_hi) if s_lo <= s_hi else 0.5 * (s_lo + s_hi)
    b0 += shift
    b1 += shift
    b2 += shift
    b3 += shift
    k = _INF
    if abs(y0) > 1e-9:
        k = min(k, max(hi - b0 if y0 > 0.0 else b0 - lo, 0.0) / abs(y0))
    if abs(y1) > 1e-9:
        k = min(k, max(hi - b1 if y1 > 0.0 else b1 - lo, 0.0) / abs(y1))
    if abs(y2) > 1e-9:
        k = min(k, max(hi - b2 if y2 > 0.0 else b2 - lo, 0.0) / abs(y2))
    if abs(y3) > 1e-9:
        k = min(k, max(hi - b3 if y3 > 0.0 else b3 - lo, 0.0) / abs(y3))
    k = min(max(k, 0.0), 1.0)
    sqrt = math.sqrt
    return [
        sqrt(min(max(b0 + k * y0, lo), hi)),
        sqrt(min(max(b1 + k * y1, lo), hi)),
        sqrt(min(max(b2 + k * y2, lo), hi)),
        sqrt(min(max(b3 + k * y3, lo), hi)),
    ]


@dataclass(slots=True)
class SubstepResult:
    x: list[list[float]]
    acc: list[list[float]]
    vel_int: list[list[float]]
    yaw_des: list[float]
    thrust_cmd: list[float]
    on_ground: list[bool]
    touchdown: list[tuple[int, float]]  # (vehicle, impact speed)
    liftoff: list[int]


def substep(
    md: ScalarModel,
    x_all: list[list[float]],
    acc_all: list[list[float]],
    sp_pos: list[list[float]],
    sp_vel: list[list[float]],
    sp_acc: list[list[float]],
    sp_yaw: list[float],
    sp_yaw_rate: list[float],
    vel_int_all: list[list[float]],
    yaw_des_all: list[float],
    armed_all: list[bool],
    on_ground_all: list[bool],
    limits: list[tuple[float, ...]],
    h: float,
    use_pd_eq20: bool,
) -> SubstepResult:
    """The cascade, one RK4 step and the ground contact for every vehicle (rows of plain lists)."""
    n = len(x_all)
    out_x: list[list[float]] = []
    out_acc: list[list[float]] = []
    out_int: list[list[float]] = []
    out_yaw: list[float] = []
    out_thr: list[float] = []
    out_og: list[bool] = []
    touchdown: list[tuple[int, float]] = []
    liftoff: list[int] = []
    g = md.g
    for i in range(n):
        x = x_all[i]
        armed = armed_all[i]
        og = on_ground_all[i]
        # yaw reference
        yr = sp_yaw_rate[i]
        rate = yr if math.isfinite(yr) else 0.0
        ys = sp_yaw[i]
        yaw_des = ys if math.isfinite(ys) else _wrap(yaw_des_all[i] + rate * h)
        out_yaw.append(yaw_des)
        if og and not armed and x[12] == 0.0 and x[13] == 0.0 and x[14] == 0.0 and x[15] == 0.0:
            # resting, disarmed, rotors stopped: the step is the identity on the state
            xn = list(x)
            xn[2] = 0.0
            xn[3] = xn[4] = xn[5] = xn[6] = xn[7] = xn[9] = xn[10] = xn[11] = 0.0
            xn[8] = _wrap(xn[8])
            out_x.append(xn)
            out_acc.append([0.0, 0.0, 0.0])
            out_int.append([0.0, 0.0, 0.0])
            out_thr.append(0.0)
            out_og.append(True)
            continue
        xy_max, up_max, dn_max, acc_hor_max, tilt_max = limits[i]
        # outer loops (control.tracking_acceleration), unrolled over x, y, z
        ps0, ps1, ps2 = sp_pos[i]
        vs0, vs1, vs2 = sp_vel[i]
        as0, as1, as2 = sp_acc[i]
        isfinite = math.isfinite
        hp0, hp1, hp2 = isfinite(ps0), isfinite(ps1), isfinite(ps2)
        hv0, hv1, hv2 = isfinite(vs0), isfinite(vs1), isfinite(vs2)
        ha0, ha1, ha2 = isfinite(as0), isfinite(as1), isfinite(as2)
        kpp = md.kp_pos
        vc0 = (kpp[0] * (ps0 - x[0]) if hp0 else 0.0) + (vs0 if hv0 else 0.0)
        vc1 = (kpp[1] * (ps1 - x[1]) if hp1 else 0.0) + (vs1 if hv1 else 0.0)
        vc2 = (kpp[2] * (ps2 - x[2]) if hp2 else 0.0) + (vs2 if hv2 else 0.0)
        act0 = hp0 or hv0 or not ha0
        act1 = hp1 or hv1 or not ha1
        act2 = hp2 or hv2 or not ha2
        if not use_pd_eq20:
            act0 = act0 and not ha0
            act1 = act1 and not ha1
        scale = min(1.0, xy_max / max(math.hypot(vc0, vc1), 1e-12))
        vc0 *= scale
        vc1 *= scale
        vc2 = min(max(vc2, -up_max), dn_max)
        vi0, vi1, vi2 = vel_int_all[i]
        am0, am1, am2 = acc_all[i]
        kpv, kdv = md.kp_vel, md.kd_vel
        err0 = vc0 - x[3]
        err1 = vc1 - x[4]
        err2 = vc2 - x[5]
        acc0 = (kpv[0] * err0 + vi0 - kdv[0] * am0 if act0 else 0.0) + (as0 if ha0 else 0.0)
        acc1 = (kpv[1] * err1 + vi1 - kdv[1] * am1 if act1 else 0.0) + (as1 if ha1 else 0.0)
        acc2 = (kpv[2] * err2 + vi2 - kdv[2] * am2 if act2 else 0.0) + (as2 if ha2 else 0.0)
        scale = min(1.0, acc_hor_max / max(math.hypot(acc0, acc1), 1e-12))
        acc0 *= scale
        acc1 *= scale
        # thrust vector (control.limit_thrust_vector)
        t_min = md.thrust_min_N / md.m
        t_max = md.thrust_max_N / md.m
        tz_raw = g - acc2
        tz = min(max(tz_raw, t_min), t_max)
        tx = -acc0
        ty = -acc1
        th_max = min(tz * math.tan(tilt_max), math.sqrt(max(t_max * t_max - tz * tz, 0.0)))
        scale = min(1.0, th_max / max(math.hypot(tx, ty), 1e-12))
        sat_xy = scale < 1.0
        sat_z = tz != tz_raw
        tx *= scale
        ty *= scale
        # velocity integrator (control._integrate): frozen on saturated axes, reset while resting
        if og or not armed:
            out_int.append([0.0, 0.0, 0.0])
        else:
            kiv, imax, nimax = md.ki_vel, md.i_max, -md.i_max
            n0 = (vi0 if sat_xy else vi0 + kiv[0] * err0 * h) if act0 else 0.0
            n1 = (vi1 if sat_xy else vi1 + kiv[1] * err1 * h) if act1 else 0.0
            n2 = (vi2 if sat_z else vi2 + kiv[2] * err2 * h) if act2 else 0.0
            out_int.append([min(max(n0, nimax), imax), min(max(n1, nimax), imax), min(max(n2, nimax), imax)])
        # desired attitude (control.desired_attitude)
        c = math.cos(yaw_des)
        s = math.sin(yaw_des)
        vx = c * tx + s * ty
        vy = -s * tx + c * ty
        pitch_d = math.atan2(vx, tz)
        roll_d = math.atan2(-vy, math.hypot(vx, tz))
        # eq. 15 on the measured tilt
        e0, e1, e2 = x[6], x[7], x[8]
        cf = math.cos(e0)
        ct = math.cos(e1)
        cc = max(cf * ct, _MIN_TILT_COS)
        thrust = _clip(md.m * tz / cc, md.thrust_min_N, md.thrust_max_N)
        # attitude PD with the coupling cancelled (control.attitude_torque)
        err0 = roll_d - e0
        err1 = pitch_d - e1
        err2 = _wrap(yaw_des - e2)
        sf = math.sin(e0)
        if abs(ct) < _MIN_COS_PITCH:
            ct = math.copysign(_MIN_COS_PITCH, ct)
        tt = math.sin(e1) / ct
        p, q, r = x[9], x[10], x[11]
        aa = q * sf + r * cf
        kp, kd = md.kp_att, md.kd_att
        u0 = kp[0] * err0 + kd[0] * (0.0 - (p + aa * tt))
        u1 = kp[1] * err1 + kd[1] * (0.0 - (q * cf - r * sf))
        u2 = kp[2] * err2 + kd[2] * (rate - aa / ct)
        sn = md.spin
        Lx = md.ix * p
        Ly = md.iy * q
        Lz = md.iz * r + md.jr * (x[12] * sn[0] + x[13] * sn[1] + x[14] * sn[2] + x[15] * sn[3])
        tau0 = md.ix * u0 + (q * Lz - r * Ly)
        tau1 = md.iy * u1 + (r * Lx - p * Lz)
        tau2 = md.iz * u2 + (p * Ly - q * Lx)
        if armed:
            cmd = _mix(thrust, tau0, tau1, tau2, md)
            out_thr.append(thrust)
        else:
            cmd = [0.0, 0.0, 0.0, 0.0]
            out_thr.append(0.0)
        # one RK4 step and the ground (dynamics.rk4_step, dynamics.ground_contact)
        xn = _rk4(x, cmd, md, h)
        below = xn[2] >= 0.0
        if below:
            if og:
                xn[0] = x[0]
                xn[1] = x[1]
                xn[8] = x[8]
            else:
                touchdown.append((i, max(xn[5], 0.0)))
            xn[2] = 0.0
            xn[3] = xn[4] = xn[5] = xn[6] = xn[7] = xn[9] = xn[10] = xn[11] = 0.0
        elif og:
            liftoff.append(i)
        xn[8] = _wrap(xn[8])
        out_x.append(xn)
        out_og.append(below)
        if below:
            out_acc.append([0.0, 0.0, 0.0])
        else:
            out_acc.append([(xn[3] - x[3]) / h, (xn[4] - x[4]) / h, (xn[5] - x[5]) / h])
    return SubstepResult(out_x, out_acc, out_int, out_yaw, out_thr, out_og, touchdown, liftoff)
