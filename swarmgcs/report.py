"""Paper-style figures of one run (``swarmgcs report RUN_DIR``), from ``flight.mcap`` + ``summary.json``.

Figures (PNG, matplotlib Agg, no pyplot state):

- ``xy_trajectories.png`` — x–y paths of the vehicles and of the target, with the distancing
  (s = 1, red), balance (s = 1 + 1/α, blue) and containment (s = c², green) ellipses around the
  target's position at the end of the capture phase (paper Fig. 3, 7–9, 11, 13, 15, 17). Paths
  are drawn up to that moment (the ``capture_over`` event; the end of the log without one), so
  the landing after the capture, while the target moves on, does not pull them off the ring. In
  3-D the ellipses are the sections of the ellipsoids in the target's horizontal plane.
- ``ellipsoidal_distance.png`` — s_i = zᵀPz against time with the lines s = 1 and s = c²
  (Fig. 5–6). s is recomputed from ``/target/truth`` when the run has ground truth, otherwise the
  ground station's own ``s`` from telemetry is plotted.
- ``altitude.png`` — z against time, target dashed (Fig. 4).
- ``tracking_error.png`` — ‖x_i − x_T‖ against time (Fig. 10, 12, 14, 16).
- The time plots shade the capture phase (``capture_started`` to ``capture_over`` events) in grey.
  Each vehicle's curve carries its own marker shape at a few times staggered between vehicles
  (:func:`_mark_indices`), so a curve lying exactly under the others (all vehicles at one
  altitude) still shows its colour and shape, as in print.
- Every vehicle's curve is a matplotlib ``Line2D`` with ``gid = "vehicle <id>"``
  (:func:`draw_figures` returns the figure objects; tests inspect the plotted data).
- ``report.txt`` — a short text summary (mission, duration, per-vehicle s statistics, the
  ``summary.json`` fields, events by kind).

Inputs are the record schemas documented in :mod:`swarmgcs.flightlog` (``/run/meta``,
``/vehicle/<id>/telemetry``, ``/target/truth``; fallback target: ``/vehicle/<id>/estimate``).
A torn log (a crashed run) is reported up to its last record.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from swarmgcs.report_data import ReportError, RunData, VehicleSeries, load_run

__all__ = ["FIGURES", "ReportError", "RunData", "draw_figures", "load_run", "make_report", "vehicle_gid"]

_MAX_PLOT_POINTS = 20_000
# time plots: per vehicle a marker shape, drawn at _MARKS_PER_CURVE times (staggered between vehicles)
_MARKERS = ("o", "s", "^", "D", "v", "P", "X")
_MARKS_PER_CURVE = 8

FIGURES = ("xy_trajectories.png", "ellipsoidal_distance.png", "altitude.png", "tracking_error.png")


# ---------------------------------------------------------------------------------------------
# computations
# ---------------------------------------------------------------------------------------------


def _target_at(run: RunData, t: np.ndarray) -> np.ndarray | None:
    """Target position interpolated at times t (held constant outside its samples)."""
    if run.target_t_s.size == 0:
        return None
    return np.column_stack([np.interp(t, run.target_t_s, run.target_pos_enu_m[:, k]) for k in range(3)])


def _s_series(run: RunData, v: VehicleSeries) -> tuple[np.ndarray, str]:
    tgt = _target_at(run, v.t_s)
    if run.target_source == "/target/truth" and tgt is not None:
        z = (v.pos_enu_m - tgt)[:, : run.dim]
        return np.einsum("ni,ij,nj->n", z, run.P, z), "from ground truth"
    if np.isfinite(v.s_reported).any():
        return v.s_reported, "as estimated by the ground station"
    if tgt is not None:
        z = (v.pos_enu_m - tgt)[:, : run.dim]
        return np.einsum("ni,ij,nj->n", z, run.P, z), f"from {run.target_source}"
    return v.s_reported, "unavailable"


def _ellipse_xy(P: np.ndarray, level: float, n: int = 256) -> np.ndarray:
    """Points (n, 2) of {z : z_xyᵀ P_xy z_xy = level} (the horizontal section through the centre)."""
    Pxy = P[:2, :2]
    lam, V = np.linalg.eigh(Pxy)
    th = np.linspace(0.0, 2.0 * np.pi, n)
    circle = np.vstack([np.cos(th), np.sin(th)])
    pts: np.ndarray = (V @ (np.sqrt(level / lam)[:, None] * circle)).T
    return pts


def _decimate(*arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    n = len(arrays[0])
    if n <= _MAX_PLOT_POINTS:
        return arrays
    idx = np.linspace(0, n - 1, _MAX_PLOT_POINTS).astype(int)
    return tuple(a[idx] for a in arrays)


def _mark_indices(t: np.ndarray, k: int, n: int, t_lo: float, t_hi: float) -> list[int]:
    """Sample indices of curve ``k`` of ``n`` that carry its markers.

    ``_MARKS_PER_CURVE`` marker times evenly over the common time span [t_lo, t_hi], curve k's
    shifted by (k + 1/2)/n of the spacing: where curves lie on top of each other their markers
    sit side by side, never on one spot. No markers beyond ``len(_MARKERS)`` curves (then the
    curves are told apart by colour only, and have no legend either past 12).
    """
    if t.size == 0 or n > len(_MARKERS) or not t_hi > t_lo:
        return []
    step = (t_hi - t_lo) / _MARKS_PER_CURVE
    times = t_lo + step * (np.arange(_MARKS_PER_CURVE) + (k + 0.5) / n)
    times = times[(times >= t[0]) & (times <= t[-1])]
    idx = np.searchsorted(t, times).clip(0, t.size - 1)
    return sorted(set(idx.tolist()))


def vehicle_gid(vid: str) -> str:
    """The ``gid`` of vehicle ``vid``'s curves in every figure."""
    return f"vehicle {vid}"


def _plot_vehicles_t(ax: Any, series: Sequence[tuple[str, np.ndarray, np.ndarray]], label: bool = True) -> None:
    """Vehicle curves y(t) of a time plot: colour + marker shape per vehicle (markers staggered)."""
    cols = _colors(len(series))
    spans = [(float(t[0]), float(t[-1])) for _, t, _ in series if t.size]
    t_lo = min((a for a, _ in spans), default=0.0)
    t_hi = max((b for _, b in spans), default=0.0)
    n = len(series)
    for k, ((vid, t, y), col) in enumerate(zip(series, cols, strict=True)):
        marks = _mark_indices(t, k, n, t_lo, t_hi)
        ax.plot(t, y, color=col, lw=1.1, marker=_MARKERS[k] if marks else None, ms=4.5, markevery=marks or None,
                label=f"vehicle {vid}" if label else None, gid=vehicle_gid(vid))


# ---------------------------------------------------------------------------------------------
# figures
# ---------------------------------------------------------------------------------------------


def _colors(n: int) -> list[Any]:
    from matplotlib import colormaps

    # red, blue and green are the ellipses' colours (as in the paper): vehicles use the others
    palette = [colormaps["tab10"](i) for i in (1, 4, 5, 6, 7, 8, 9)]
    if n <= len(palette):
        return palette[:n]
    cmap = colormaps["plasma"]
    return [cmap(0.9 * i / max(1, n - 1)) for i in range(n)]


def _new_figure(w: float = 7.0, h: float = 5.0) -> Any:
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=120, layout="constrained")


def _legend(ax: Any, n_vehicles: int) -> None:
    if n_vehicles <= 12:
        ax.legend(loc="best", fontsize="small")


def _shade_capture(ax: Any, run: RunData, label: bool) -> None:
    """Grey band over the capture phase (to the end of the log when it has no end)."""
    if run.capture_start_s is None:
        return
    end = run.capture_end_s
    if end is None:
        ends = [float(v.t_s[-1]) for v in run.vehicles.values() if v.t_s.size]
        end = max(ends, default=run.capture_start_s)
    ax.axvspan(run.capture_start_s, end, color="0.92", zorder=0, lw=0, label="capture phase" if label else None)


def _until(t: np.ndarray, t_end: float | None) -> np.ndarray:
    """Index mask of samples up to t_end (all samples when t_end is None)."""
    return np.ones(t.shape, dtype=bool) if t_end is None else t <= t_end


def _draw_xy(run: RunData) -> Any:
    fig = _new_figure(7.0, 6.5)
    ax = fig.add_subplot()
    cols = _colors(len(run.vehicles))
    t_end = run.capture_end_s
    for (vid, v), col in zip(run.vehicles.items(), cols, strict=True):
        keep = _until(v.t_s, t_end)
        if not keep.any():
            continue
        (p,) = _decimate(v.pos_enu_m[keep])
        ax.plot(p[:, 0], p[:, 1], color=col, lw=1.2, label=f"vehicle {vid}", gid=vehicle_gid(vid))
        ax.plot(p[0, 0], p[0, 1], "o", color=col, ms=4)
        ax.plot(p[-1, 0], p[-1, 1], "s", color=col, ms=5)
    keep_t = _until(run.target_t_s, t_end)
    if keep_t.any():
        (tp,) = _decimate(run.target_pos_enu_m[keep_t])
        ax.plot(tp[:, 0], tp[:, 1], "k--", lw=1.0, label="target")
        centre = tp[-1, :2]
        ax.plot(centre[0], centre[1], "k*", ms=9)
        for level, col, name in (
            (1.0, "tab:red", "distancing s = 1"),
            (1.0 + 1.0 / run.alpha, "tab:blue", f"balance s = 1 + 1/α = {1 + 1 / run.alpha:.3f}"),
            (run.c**2, "tab:green", f"containment s = c² = {run.c**2:.3g}"),
        ):
            e = _ellipse_xy(run.P, level) + centre
            ax.plot(e[:, 0], e[:, 1], color=col, lw=1.6, label=name)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    end_txt = "end" if t_end is None else f"end of capture, t = {t_end:.0f} s"
    ax.set_title(f"{run.mission}: trajectories in the x–y plane (○ start, □ {end_txt})")
    ax.grid(True, alpha=0.3)
    _legend(ax, len(run.vehicles) + 4)
    return fig


def _draw_s(run: RunData) -> Any:
    series = []
    how = "unavailable"
    s_max = 0.0
    for vid, v in run.vehicles.items():
        s, how = _s_series(run, v)
        t, s = _decimate(v.t_s, s)
        series.append((vid, t, s))
        if np.isfinite(s).any():
            s_max = max(s_max, float(np.nanmax(s)))
    c2 = run.c**2
    zoom = s_max > 3.0 * c2  # a second panel on the ring when the approach dwarfs it
    fig = _new_figure(7.0, 7.5 if zoom else 5.0)
    axes = fig.subplots(2, 1, sharex=True) if zoom else [fig.add_subplot()]
    for k, ax in enumerate(axes):
        _shade_capture(ax, run, label=k == 0)
        _plot_vehicles_t(ax, series, label=k == 0)
        ax.axhline(1.0, color="tab:red", ls="--", lw=1.4, label="s = 1 (distancing)" if k == 0 else None)
        ax.axhline(
            1.0 + 1.0 / run.alpha, color="tab:blue", ls=":", lw=1.2, label="s = 1 + 1/α (balance)" if k == 0 else None
        )
        ax.axhline(c2, color="tab:green", ls="--", lw=1.4, label=f"s = c² = {c2:.3g} (containment)" if k == 0 else None)
        ax.set_ylabel(r"$s = z^\mathsf{T} P z$")
        ax.grid(True, alpha=0.3)
    if s_max > 20.0 * c2:
        axes[0].set_yscale("log")
    else:
        axes[0].set_ylim(0.0, max(1.1 * s_max, 1.3 * c2))
    if zoom:
        axes[1].set_ylim(0.8, 1.0 + 1.3 * (c2 - 1.0) + 0.2)
        axes[1].set_title("zoom on the ring", fontsize="medium")
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title(f"{run.mission}: ellipsoidal distance to the target ({how})")
    _legend(axes[0], len(series) + 4)
    return fig


def _draw_alt(run: RunData) -> Any:
    fig = _new_figure()
    ax = fig.add_subplot()
    _shade_capture(ax, run, label=True)
    series = []
    for vid, v in run.vehicles.items():
        t, p = _decimate(v.t_s, v.pos_enu_m)
        series.append((vid, t, p[:, 2]))
    _plot_vehicles_t(ax, series)
    if run.target_t_s.size:
        t, p = _decimate(run.target_t_s, run.target_pos_enu_m)
        ax.plot(t, p[:, 2], "k--", lw=1.0, label="target")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("z up [m]")
    ax.set_title(f"{run.mission}: altitude")
    ax.grid(True, alpha=0.3)
    _legend(ax, len(run.vehicles) + 2)
    return fig


def _draw_err(run: RunData) -> Any:
    fig = _new_figure()
    ax = fig.add_subplot()
    _shade_capture(ax, run, label=True)
    series = []
    for vid, v in run.vehicles.items():
        tgt = _target_at(run, v.t_s)
        if tgt is None:
            continue
        t, e = _decimate(v.t_s, np.linalg.norm(v.pos_enu_m - tgt, axis=1))
        series.append((vid, t, e))
    _plot_vehicles_t(ax, series)
    if run.target_t_s.size == 0:
        ax.text(0.5, 0.5, "no target position in the log", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(r"$\|x_i - x_T\|$ [m]")
    ax.set_title(f"{run.mission}: tracking error (target: {run.target_source})")
    ax.grid(True, alpha=0.3)
    _legend(ax, len(run.vehicles) + 1)
    return fig


_DRAW: dict[str, Callable[[RunData], Any]] = {
    "xy_trajectories.png": _draw_xy,
    "ellipsoidal_distance.png": _draw_s,
    "altitude.png": _draw_alt,
    "tracking_error.png": _draw_err,
}
assert tuple(_DRAW) == FIGURES


def draw_figures(run: RunData) -> dict[str, Any]:
    """Every figure of a run as a matplotlib ``Figure`` (not saved), by file name (``FIGURES`` order)."""
    return {name: draw(run) for name, draw in _DRAW.items()}


def _save(name: str) -> Callable[[RunData, Path], Path]:
    def step(run: RunData, out: Path) -> Path:
        path = out / name
        _DRAW[name](run).savefig(path)
        return path

    return step


# ---------------------------------------------------------------------------------------------
# text summary
# ---------------------------------------------------------------------------------------------


def _fmt(x: Any) -> str:
    if isinstance(x, float):
        return f"{x:.4g}"
    if isinstance(x, dict):
        return ", ".join(f"{k}: {_fmt(v)}" for k, v in x.items())
    if isinstance(x, list):
        return "[" + ", ".join(_fmt(v) for v in x) + "]"
    return str(x)


def _text(run: RunData, figures: Sequence[Path]) -> str:
    lines = [f"swarmgcs report — mission {run.mission}"]
    durations = [float(v.t_s[-1]) for v in run.vehicles.values() if v.t_s.size]
    lines.append(
        f"dim {run.dim}, alpha {run.alpha:g}, c {run.c:g} (containment s <= {run.c**2:.4g}), "
        f"balance s* = {1 + 1 / run.alpha:.4f}"
    )
    lines.append(
        f"log: {run.records} records, {len(run.vehicles)} vehicles, "
        f"{max(durations, default=0.0):.1f} s"
        + (" — TRUNCATED (the run did not close its log: crash or kill)" if run.truncated else "")
        + (f", {run.skipped} malformed records skipped" if run.skipped else "")
    )
    lines.append(f"target: {run.target_source}")
    lines.append("")
    t_a = run.capture_start_s if run.capture_start_s is not None else -math.inf
    t_b = run.capture_end_s if run.capture_end_s is not None else math.inf
    lines.append(
        "capture phase "
        + (f"{t_a:.1f}–{t_b:.1f} s" if math.isfinite(t_a) and math.isfinite(t_b) else "(no capture events: whole log)")
        + "; s ≤ 1 outside it (take-off, landing under a moving target) is not a violation"
    )
    lines.append("vehicle   samples   min s    s<=1   end s   |x_i - x_T| at end [m]   min s whole log")
    for vid, v in run.vehicles.items():
        s, _ = _s_series(run, v)
        tgt = _target_at(run, v.t_s)
        ok = np.isfinite(s)
        phase = ok & (v.t_s >= t_a) & (v.t_s <= t_b)
        min_all = float(np.min(s[ok])) if ok.any() else math.nan
        min_s = float(np.min(s[phase])) if phase.any() else math.nan
        n_viol = int(np.sum(s[phase] <= 1.0))
        k_end = int(np.flatnonzero(phase)[-1]) if phase.any() else (int(np.flatnonzero(ok)[-1]) if ok.any() else -1)
        fin_s = float(s[k_end]) if k_end >= 0 else math.nan
        fin_err = (float(np.linalg.norm(v.pos_enu_m[k_end] - tgt[k_end]))
                   if tgt is not None and len(tgt) and k_end >= 0 else math.nan)
        lines.append(f"{vid:>7}   {v.t_s.size:7d}   {min_s:6.3f}   {n_viol:4d}   {fin_s:5.3f}   {fin_err:22.2f}"
                     f"   {min_all:15.3f}")
    if run.events:
        lines.append("")
        lines.append("events: " + ", ".join(f"{k} × {n}" for k, n in sorted(run.events.items())))
    lines.append("")
    if run.summary is None:
        lines.append("summary.json: absent")
    else:
        lines.append("summary.json:")
        for k, v in run.summary.items():
            if k == "events" and isinstance(v, list):  # every event, already counted by kind above
                lines.append(f"  events: {len(v)} records")
                continue
            lines.append(f"  {k}: {_fmt(v)}")
    lines.append("")
    lines.append("figures: " + ", ".join(p.name for p in figures))
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# entry point
# ---------------------------------------------------------------------------------------------


def make_report(
    run_dir: str | Path,
    out_dir: str | Path | None = None,
    *,
    progress: bool | None = None,
) -> list[Path]:
    """Write the figures and ``report.txt`` of a run; returns their paths (figures first).

    ``out_dir`` defaults to ``RUN_DIR/report``. ``progress``: show a rich progress bar on stderr
    (default: when stderr is a terminal). Raises :class:`ReportError` for an unusable run dir.
    """
    run_path = Path(run_dir)
    out = Path(out_dir) if out_dir is not None else run_path / "report"
    out.mkdir(parents=True, exist_ok=True)
    show = sys.stderr.isatty() if progress is None else progress
    steps = [_save(name) for name in FIGURES]

    if not show:
        run = load_run(run_path)
        figures = [step(run, out) for step in steps]
    else:
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeRemainingColumn

        with Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            TaskProgressColumn(),
            TimeRemainingColumn(),
            console=Console(stderr=True),
            transient=True,
        ) as bar:
            size = (run_path / "flight.mcap").stat().st_size if (run_path / "flight.mcap").is_file() else 0
            task = bar.add_task("reading flight.mcap", total=size or None)
            run = load_run(run_path, lambda done, total: bar.update(task, completed=done, total=total))
            bar.update(task, completed=size)
            fig_task = bar.add_task("drawing figures", total=len(steps))
            figures = []
            for step in steps:
                figures.append(step(run, out))
                bar.advance(fig_task)
    txt = out / "report.txt"
    txt.write_text(_text(run, figures), encoding="utf-8")
    return [*figures, txt]

