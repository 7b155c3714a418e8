"""Agent-steps per second of the offline simulator's step — the ground station's controller
(swarmgcs.capture.controller) plus the point-mass vehicle tracking its setpoints (swarmgcs.sim) —
for n = 10, 100, 1000, against a plain per-agent Python loop of the law alone (one agent and its
neighbours at a time; less work than the controller) measured in the same run.

    python benchmarks/sim_speed.py            # prints a table; last line is one JSON object
"""

from __future__ import annotations

import json
import time

import numpy as np

from swarmgcs.capture import CaptureParams
from swarmgcs.capture.controller import Controller, ControllerConfig, Measured, TargetEstimate
from swarmgcs.sim import track_setpoints

P = np.diag([1 / 16, 1 / 9, 1 / 4])
PARAMS = CaptureParams(P=P, alpha=11.57, beta=1.0, gamma=10.0, r_v_m=2.0)
DT = 0.005


def setup(n: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    ang = rng.uniform(0, 2 * np.pi, n)
    x = np.stack([6 * np.cos(ang), 5 * np.sin(ang), rng.uniform(-1, 1, n)], axis=1)
    return x, np.zeros((n, 3))


def vectorised(n: int, min_time_s: float = 1.0) -> float:
    x, v = setup(n)
    zero = np.zeros(3)
    tgt = TargetEstimate(zero, zero, zero)
    ctl = Controller(ControllerConfig(params=PARAMS))
    state = ctl.initial_state(x.shape, np.random.default_rng(0))
    steps = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < min_time_s:
        sp, _, state = ctl.step(state, Measured(x, v), tgt, None, DT)
        v = v + track_setpoints(v, sp.vel_m_s, sp.acc_m_s2) * DT
        x = x + v * DT
        steps += 1
    return steps * n / (time.perf_counter() - t0)


def per_agent_loop(n: int, min_time_s: float = 1.0) -> float:
    """Baseline: the same equations, one agent at a time in Python (numpy on 3-vectors)."""
    x, v = setup(n)
    a, b, g, sig, rv = PARAMS.alpha, PARAMS.beta, PARAMS.gamma, PARAMS.sigma, PARAMS.r_v_m
    agent_steps = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < min_time_s:
        u = np.zeros((n, 3))
        for i in range(n):
            z = x[i]
            Pz = P @ z
            s = float(z @ Pz)
            h = np.zeros(3)
            for j in range(n):
                if j == i:
                    continue
                y = x[i] - x[j]
                r = float(np.sqrt(y @ y))
                if 0.0 < r < rv:
                    h += sig * (1 - r / rv) ** 2 / r * y
            u[i] = -a * Pz + b * h + Pz / max(s - 1.0, 1e-3) - g * v[i]
            agent_steps += 1
            if time.perf_counter() - t0 > min_time_s and i < n - 1:
                break
        v = v + u * DT
        x = x + v * DT
    return agent_steps / (time.perf_counter() - t0)


def main() -> None:
    out: dict[str, dict[str, float]] = {}
    print(f"{'n':>6} {'vectorised agent-steps/s':>26} {'per-agent loop':>16} {'speed-up':>9}")
    for n in (10, 100, 1000):
        vec = vectorised(n)
        loop = per_agent_loop(n, min_time_s=1.0 if n <= 100 else 2.0)
        out[str(n)] = {"vectorised_agent_steps_per_s": vec, "loop_agent_steps_per_s": loop, "speedup": vec / loop}
        print(f"{n:>6} {vec:>26.4g} {loop:>16.4g} {vec / loop:>9.1f}")
    print(json.dumps({"benchmark": "sim_speed", "dt_s": DT, "results": out}))


if __name__ == "__main__":
    main()
