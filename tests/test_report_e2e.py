"""``swarmgcs report`` on a real quickstart run (session fixture ``quickstart_flight``) draws every
figure of issue 7 / docs/telemetry.md with non-trivial content (acceptance 3).

"Non-trivial" is checked on the figure objects and on the pixels:

- every figure has one curve per vehicle holding exactly that vehicle's logged data, read here
  independently from flight.mcap, and showing the capture (on the ring at its end, at the target's
  altitude): tests/conftest.py::check_figures_show_the_flight. Whether one vehicle's curve lies
  under another's depends on the flight, so it is not judged on this run's pixels; that every curve
  stays visible when they coincide is tests/test_report.py's deterministic worst case;
- the PNGs are not blank, and the reference curves, drawn over the vehicles', are there in the
  report's colours — distancing (red), balance (blue) and containment (green) ellipses in the x–y
  plot; the lines s = 1 (red) and s = c² (green) in the s(t) plot.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
from conftest import (
    BLUE_RGB,
    GREEN_RGB,
    N_VEHICLES,
    RED_RGB,
    FigureStats,
    RecordedFlight,
    check_figures_show_the_flight,
    figure_stats,
)
from gcs_e2e_util import SWARMGCS

from swarmgcs.report import FIGURES, load_run

pytestmark = pytest.mark.e2e

LEGEND_SWATCH_PX = 60  # a legend line is ~25 x 2 px: a colour drawn as data has far more


@pytest.fixture(scope="module")
def report_dir(quickstart_flight: RecordedFlight, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("report")
    res = subprocess.run([*SWARMGCS, "report", str(quickstart_flight.run_dir), "--out", str(out)],
                         check=False, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert [Path(p).name for p in res.stdout.split()] == [*FIGURES, "report.txt"]
    return out


def _check_common(st: FigureStats, name: str) -> None:
    assert st.width >= 700 and st.height >= 500, (name, st.width, st.height)
    assert st.ink_fraction > 0.015 and st.distinct_colours > 50, (name, st.ink_fraction, st.distinct_colours)


@pytest.mark.timeout(240)
def test_every_figure_plots_each_vehicles_logged_flight(quickstart_flight: RecordedFlight) -> None:
    figs = check_figures_show_the_flight(quickstart_flight.run_dir, captured=True)
    assert len(figs) == 4


@pytest.mark.timeout(240)
def test_report_writes_every_figure_and_the_text(report_dir: Path, quickstart_flight: RecordedFlight) -> None:
    for name in FIGURES:
        assert (report_dir / name).stat().st_size > 20_000, name  # a blank 840x600 PNG is ~5 kB
    txt = (report_dir / "report.txt").read_text()
    assert "TRUNCATED" not in txt and "target: /target/truth" in txt
    assert "summary.json:" in txt and "summary.json: absent" not in txt
    for vid in range(N_VEHICLES):
        assert any(line.split()[:1] == [str(vid)] for line in txt.splitlines()), vid
    run = load_run(quickstart_flight.run_dir)
    assert not run.truncated and run.target_source == "/target/truth" and len(run.vehicles) == N_VEHICLES
    # the capture phase the figures are drawn against (x–y up to its end; grey band in the time plots)
    assert run.capture_start_s is not None and run.capture_end_s is not None
    assert 0.0 < run.capture_start_s < run.capture_end_s < max(float(v.t_s[-1]) for v in run.vehicles.values()) + 1.0


@pytest.mark.timeout(240)
def test_xy_trajectories_with_the_three_ellipses_and_the_target_path(report_dir: Path) -> None:
    st = figure_stats(report_dir / "xy_trajectories.png")
    _check_common(st, "xy")
    for what, rgb in (("distancing", RED_RGB), ("balance", BLUE_RGB), ("containment", GREEN_RGB)):
        assert st.pixels_of(rgb) > 4 * LEGEND_SWATCH_PX, (what, st.pixels_of(rgb))
    assert st.pixels_of((0, 0, 0), tol=40) > 1000  # the dashed target path (and the axes' text)


@pytest.mark.timeout(240)
def test_ellipsoidal_distance_with_the_lines_s_1_and_s_c2(report_dir: Path) -> None:
    st = figure_stats(report_dir / "ellipsoidal_distance.png")
    _check_common(st, "s(t)")
    assert st.pixels_of(RED_RGB) > 4 * LEGEND_SWATCH_PX  # s = 1
    assert st.pixels_of(GREEN_RGB) > 4 * LEGEND_SWATCH_PX  # s = c²


@pytest.mark.timeout(240)
@pytest.mark.parametrize("name", ["altitude.png", "tracking_error.png"])
def test_altitude_and_tracking_error(report_dir: Path, name: str) -> None:
    _check_common(figure_stats(report_dir / name), name)
