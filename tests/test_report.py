"""swarmgcs.report on a synthetic run: every figure exists and is not blank, and every vehicle's
curve stays visible when the vehicles' curves lie exactly on top of each other."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import VEHICLE_RGB, vehicle_curves, vehicle_pixels_outside_legends
from matplotlib.image import imread

from swarmgcs.flightlog import FlightLog, write_summary_json
from swarmgcs.report import FIGURES, ReportError, draw_figures, load_run, make_report

P3 = np.diag([1 / 16, 1 / 9, 1 / 4])


def _synth_run(run: Path, *, dim: int = 3, n: int = 4, duration_s: float = 20.0, close: bool = True,
               identical: bool = False) -> None:
    """n vehicles spiralling from far away onto the ring s ≈ 1.3 around a target moving in x
    (``identical``: every vehicle flies vehicle 0's path, so all their curves coincide)."""
    P = P3 if dim == 3 else P3[:2, :2]
    rate = 25.0
    log = FlightLog(run / "flight.mcap").open()
    log.write_meta(100.0, mission="synthetic", P=P, c=1.5, alpha=11.57, dim=dim, vehicles=list(range(n)))
    ax = np.sqrt(1.0 / np.diag(P3))  # semi-axes of s = 1
    for k in range(int(duration_s * rate)):
        t = k / rate
        tgt = np.array([0.5 * t, 0.2 * t, 10.0])
        log.write("/target/truth", 100.0 + t, {"pos_enu_m": tgt, "vel_enu_m_s": [0.5, 0.2, 0.0]})
        for i in range(n):
            j = 0 if identical else i
            level = 1.2 + 0.08 * j + 8.0 * math.exp(-t / (2.0 + j))
            th = 2 * np.pi * j / n + 0.1 * t
            z = np.array([ax[0] * np.cos(th), ax[1] * np.sin(th), 0.0]) * math.sqrt(level)
            alt = 10.0 * (1.0 - math.exp(-t / 2.0))
            pos = tgt + z + np.array([0.0, 0.0, alt - 10.0])
            s = float(z[:dim] @ P @ z[:dim])
            log.write(
                f"/vehicle/{i}/telemetry",
                100.0 + t,
                {"pos_enu_m": pos, "vel_enu_m_s": [0.5, 0.2, 0.0], "s": s, "mode": "OFFBOARD", "armed": True},
            )
        if k % 100 == 0:
            log.write("/events", 100.0 + t, {"kind": "mode", "vehicle": 0, "text": "OFFBOARD"})
    log.close()
    if close:
        write_summary_json(run, {"captured": True, "settle_time_s": 9.5, "min_ellipsoidal_distance": 1.3})
    else:  # a crashed run: no summary.json, and the log torn in the middle of a chunk
        blob = (run / "flight.mcap").read_bytes()
        (run / "flight.mcap").write_bytes(blob[: int(len(blob) * 0.7)])


def _check_png(path: Path) -> None:
    assert path.is_file() and path.stat().st_size > 10_000, path
    img = imread(path)
    assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 300
    gray = img[..., :3].mean(axis=2)
    assert float(gray.var()) > 1e-3, f"{path.name} looks blank"
    assert float((gray < 0.9).mean()) > 0.01, f"{path.name} has almost nothing drawn"


@pytest.mark.parametrize("dim", [3, 2], ids=["3d", "planar"])
def test_report_makes_every_figure(tmp_path: Path, dim: int) -> None:
    run = tmp_path / "run"
    _synth_run(run, dim=dim)
    paths = make_report(run, tmp_path / "out", progress=False)
    assert [p.name for p in paths] == [*FIGURES, "report.txt"]
    for p in paths[:-1]:
        _check_png(p)
    txt = paths[-1].read_text()
    assert "mission synthetic" in txt and "captured: True" in txt and "TRUNCATED" not in txt
    assert "mode × 5" in txt

    data = load_run(run)
    assert sorted(data.vehicles) == ["0", "1", "2", "3"] and data.target_source == "/target/truth"
    v = data.vehicles["2"]
    assert v.t_s[0] == pytest.approx(0.0) and v.t_s[-1] == pytest.approx(20.0 - 1 / 25)
    assert np.nanmin(v.s_reported) > 1.0


def test_report_of_a_crashed_run(tmp_path: Path) -> None:
    run = tmp_path / "run"
    _synth_run(run, close=False)
    paths = make_report(run, progress=True)  # default out dir; the progress bar path too
    assert paths[0].parent == run / "report"
    for p in paths[:-1]:
        _check_png(p)
    txt = paths[-1].read_text()
    assert "TRUNCATED" in txt and "summary.json: absent" in txt


def test_report_errors_are_clear(tmp_path: Path) -> None:
    with pytest.raises(ReportError, match=r"no flight\.mcap"):
        make_report(tmp_path, progress=False)
    with FlightLog(tmp_path / "flight.mcap") as log:
        log.write("/vehicle/0/telemetry", 1.0, {"pos_enu_m": [0, 0, 0], "vel_enu_m_s": [0, 0, 0]})
    with pytest.raises(ReportError, match=r"no /run/meta"):
        make_report(tmp_path, progress=False)


def test_every_vehicle_stays_visible_when_all_curves_coincide(tmp_path: Path) -> None:
    """The worst case of the time plots: four vehicles on exactly the same path (the same altitude,
    distance and s at every instant), each curve drawn over the previous ones. Every vehicle's
    colour must still be seen well beyond its legend entry (its staggered markers), in every
    figure where the curves coincide, and each curve keeps its own marker shape."""
    run = tmp_path / "run"
    _synth_run(run, identical=True)
    figs = draw_figures(load_run(run))
    for name in ("ellipsoidal_distance.png", "altitude.png", "tracking_error.png"):
        fig = figs[name]
        curves = vehicle_curves(fig)
        assert sorted(curves) == ["0", "1", "2", "3"], name
        first = [curves[v][0] for v in ("0", "1", "2", "3")]
        ys = [np.asarray(line.get_ydata()) for line in first]
        assert all(np.array_equal(ys[0], y) for y in ys), f"{name}: the curves should coincide in this test"
        assert len({line.get_marker() for line in first}) == 4, name  # a shape per vehicle
        marks = [set(line.get_markevery()) for line in first]
        assert all(len(m) >= 6 for m in marks) and not set.intersection(*marks), (name, marks)
        px = vehicle_pixels_outside_legends(fig)
        # a marker is ~7 px across: > 100 px means several of them show, a line alone (hidden) shows 0
        assert all(n > 100 for n in px), f"{name}: vehicle colours outside the legend on {px} px ({VEHICLE_RGB})"


def test_curves_carry_the_runs_data(tmp_path: Path) -> None:
    """Each vehicle's curve is its own logged data (z(t) here), in its own colour."""
    run = tmp_path / "run"
    _synth_run(run, n=3)
    data = load_run(run)
    alt = vehicle_curves(draw_figures(data)["altitude.png"])
    assert sorted(alt) == ["0", "1", "2"]
    for vid, (line,) in alt.items():
        v = data.vehicles[vid]
        np.testing.assert_array_equal(line.get_xdata(), v.t_s)
        np.testing.assert_array_equal(line.get_ydata(), v.pos_enu_m[:, 2])
    assert len({lines[0].get_color() for lines in alt.values()}) == 3
