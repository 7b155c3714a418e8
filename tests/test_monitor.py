"""CaptureMonitor: the live invariants the ground station judges a run on (distancing, containment,
separation, settle time), fed sample by sample as the supervisor does."""

from __future__ import annotations

import numpy as np

from swarmgcs.monitor import CaptureMonitor


def _mon(**kw: float) -> CaptureMonitor:
    # unit sphere as the distancing set; containment at s <= c^2 = 4
    return CaptureMonitor(P=np.eye(3), c=2.0, settle_hold_s=kw.get("hold", 1.0),
                          separation_limit_m=kw.get("sep", 0.5), dim=3)


def test_separation_event_names_the_closest_pair_once() -> None:
    m = _mon(sep=0.5)
    tgt = np.zeros(3)
    ids = [10, 11, 12, 13]
    pos = np.array([[3.0, 0, 0], [0, 3.0, 0], [-3.0, 0, 0], [0, -3.0, 0]])
    assert m.update(0.0, ids, pos, tgt) == []
    assert m.min_separation_m == np.float64(np.hypot(3.0, 3.0))
    pos2 = pos.copy()
    pos2[3] = [-2.8, 0.1, 0.0]  # vehicle 13 closes on vehicle 12
    ev = [e for e in m.update(0.1, ids, pos2, tgt) if e.kind == "separation"]
    assert len(ev) == 1
    assert (ev[0].vehicle, ev[0].detail["other"]) == (12, 13)
    assert abs(ev[0].detail["distance_m"] - float(np.linalg.norm(pos2[3] - pos2[2]))) < 1e-12
    # still below the limit, closer: the minimum follows, no second event
    pos3 = pos2.copy()
    pos3[3] = [-2.9, 0.05, 0.0]
    assert [e for e in m.update(0.2, ids, pos3, tgt) if e.kind == "separation"] == []
    assert abs(m.min_separation_m - float(np.linalg.norm(pos3[3] - pos3[2]))) < 1e-12


def test_violation_containment_and_settle() -> None:
    m = _mon(hold=1.0)
    tgt = np.array([1.0, 1.0, 0.0])
    ids = [0, 1]
    far = tgt + np.array([[5.0, 0, 0], [0, 5.0, 0]])  # s = 25 > c^2: not contained
    ring = tgt + np.array([[1.5, 0, 0], [0, -1.5, 0]])  # s = 2.25: contained, outside distancing
    inner = tgt + np.array([[0.5, 0, 0], [0, -1.5, 0]])  # vehicle 0 at s = 0.25: a violation
    m.update(0.0, ids, far, tgt)
    kinds = [(e.kind, e.vehicle) for e in m.update(0.5, ids, ring, tgt)]
    assert kinds == [("containment_entered", 0), ("containment_entered", 1)]
    kinds = [(e.kind, e.vehicle) for e in m.update(0.6, ids, inner, tgt)]
    assert kinds == [("distancing_violation", 0)]
    m.update(0.7, ids, inner, tgt)  # staying inside is one violation, not two
    assert m.violations == 1 and abs(m.min_s - 0.25) < 1e-12
    # settle time = the last sample with a vehicle outside (0.0 here), to the monitor's resolution
    assert m.settle_time_s == 0.0 and not m.captured  # held 0.7 s of the 1 s asked
    m.update(0.9, ids, ring, tgt)
    assert not m.captured
    m.update(1.0, ids, ring, tgt)
    assert m.captured and m.summary()["distancing_violations"] == 1


def test_batch_monitor_judges_each_run_as_the_fleet_monitor_does() -> None:
    """R runs in one BatchMonitor give, run by run, what a CaptureMonitor fed the same samples gives
    (violations, min s, settle time, captured, separation): the offline and live judges are one."""
    from swarmgcs.monitor import BatchMonitor

    rng = np.random.default_rng(3)
    R, N, T = 4, 5, 300
    P = np.diag([1 / 16, 1 / 9])
    batch = BatchMonitor(P, 1.5, 2.0, runs=R, agents=N, dim=2, separation_limit_m=0.5)
    lives = [CaptureMonitor(P, 1.5, 2.0, separation_limit_m=0.5, dim=2) for _ in range(R)]
    ang = rng.uniform(0, 2 * np.pi, (R, N))
    for k in range(T):
        t = 0.05 * k
        r = 1.02 + 2.0 * np.exp(-t / 3.0) + 0.2 * rng.normal(size=(R, N))  # some dips inside, then settle
        pos = np.stack([4.0 * r * np.cos(ang), 3.0 * r * np.sin(ang), np.zeros((R, N))], axis=-1)
        tgt = np.array([0.5, -0.5, 2.0])
        pos[..., :2] += tgt[:2]
        batch.update(t, pos, tgt)
        for j, mon in enumerate(lives):
            mon.update(t, list(range(N)), pos[j], tgt)
    for j, mon in enumerate(lives):
        assert batch.violations[j] == mon.violations and batch.min_s[j] == mon.min_s
        assert batch.min_separation_m[j] == mon.min_separation_m
        st = batch.settle_time_s[j]
        assert (mon.settle_time_s is None and np.isnan(st)) or st == mon.settle_time_s
        assert bool(batch.captured[j]) == mon.captured
    assert batch.violations.sum() > 0  # the samples did dip inside


def test_absent_and_forgotten_vehicles() -> None:
    """A vehicle missing from one sample keeps its state; one that is forgotten no longer counts
    for containment, and entering s <= 1 after it is back is a new violation."""
    m = _mon(hold=0.0)
    tgt = np.zeros(3)
    ring = np.array([[1.5, 0, 0], [0, 1.5, 0]])
    m.update(0.0, [0, 1], ring, tgt)
    m.update(0.1, [0], ring[:1] * 3.0, tgt)  # vehicle 0 out (s = 20.25), vehicle 1 not sampled
    assert m.settle_time_s is None and m.last_s[1] == 2.25
    m.forget(0)
    assert m.settle_time_s == 0.1 and m.captured  # only vehicle 1 counts now, contained
    m.update(0.2, [0], np.array([[0.5, 0, 0]]), tgt)
    m.update(0.3, [0], np.array([[0.5, 0, 0]]), tgt)
    m.forget(0)
    m.update(0.4, [0], np.array([[0.4, 0, 0]]), tgt)
    assert m.violations == 2
