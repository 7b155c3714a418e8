"""The stub's velocity-step response against PX4 v1.16 SIH's (docs/px4.md).

Each airframe hovers at 10 m, then gets a velocity-only offboard setpoint of 2 m/s north (vz = 0,
no position: PX4's type_mask 3527, as measured on SIH) for 12 s, and, beside it, the same step
with the altitude held by a z position setpoint (what the ground station sends in a planar
capture). Printed per airframe and variant: time to 50 %, 75 % and 90 % of the step, the mean
of the last 2 s, overshoot, and PX4 SIH's figures for the same step (50 % in about 0.55 s, 75 %
in 1.2-1.9 s, 90 % in 5.6-11 s, last 2 s 1.76-1.92 m/s).

    python benchmarks/velocity_step.py [--airframes f450,crazyflie2] [--step 2.0]

The last line is one JSON object with all figures.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from swarmgcs.scenario.airframe import load_airframe
from swarmgcs.scenario.fleet import Fleet

NAN = math.nan
PX4_SIH = {"t50_s": 0.55, "t75_s": [1.2, 1.9], "t90_s": [5.6, 11.0], "last_2s_m_s": [1.76, 1.92]}


def step_response(airframe: str, step_m_s: float = 2.0, duration_s: float = 12.0,
                  dt_s: float = 0.01) -> dict[str, dict[str, float | None]]:  # fmt: skip
    """Figures of the two variants (``velocity_only``, ``z_held``) for one airframe."""
    af = load_airframe(airframe)
    z0 = -10.0
    fleet = Fleet(af, np.array([[0.0, 0.0, z0], [0.0, 50.0, z0]]))
    ts, vs = [], []
    for _ in range(round(duration_s / dt_s)):
        fleet.set_setpoint(0, vel_ned_m_s=[step_m_s, 0.0, 0.0])
        fleet.set_setpoint(1, pos_ned_m=[NAN, NAN, z0], vel_ned_m_s=[step_m_s, 0.0, NAN])
        fleet.step(dt_s)
        ts.append(fleet.t_s)
        vs.append(fleet.vel_ned_m_s[:, 0].copy())
    t, v = np.asarray(ts), np.asarray(vs)

    def first(col: int, frac: float) -> float | None:
        idx = np.flatnonzero(v[:, col] >= frac * step_m_s)
        return float(t[idx[0]]) if idx.size else None

    out = {}
    for col, name in ((0, "velocity_only"), (1, "z_held")):
        out[name] = {
            "t50_s": first(col, 0.5), "t75_s": first(col, 0.75), "t90_s": first(col, 0.9),
            "last_2s_m_s": float(v[t >= duration_s - 2.0, col].mean()),
            "overshoot_frac": float(max(0.0, v[:, col].max() / step_m_s - 1.0)),
        }  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--airframes", default="f450,crazyflie2")
    ap.add_argument("--step", type=float, default=2.0, help="m/s")
    args = ap.parse_args()
    figures = {af: step_response(af, args.step) for af in args.airframes.split(",")}
    print("| airframe, variant | 50 % s | 75 % s | 90 % s | mean of last 2 s m/s | overshoot |")
    print("|---|---|---|---|---|---|")
    for af, variants in figures.items():
        for name, f in variants.items():
            cells = [f"{f[k]:.2f}" if f[k] is not None else "-" for k in ("t50_s", "t75_s", "t90_s", "last_2s_m_s")]
            print(f"| {af}, {name} | {' | '.join(cells)} | {100 * (f['overshoot_frac'] or 0.0):.1f} % |")
    print("| PX4 v1.16 SIH (1 kg quad), velocity only | 0.55 | 1.2-1.9 | 5.6-11 | 1.76-1.92 | - |")
    print(json.dumps({"step_m_s": args.step, "stub": figures, "px4_sih": PX4_SIH}))


if __name__ == "__main__":
    main()
