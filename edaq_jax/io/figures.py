"""The paper's figures (Figs. 4-7) and a stick-figure strip of the gait, as PNG files.

Each function takes data and a path, writes one PNG (atomically, through
``export.write_bytes_atomic``) and returns the path.  Figures are built on
``matplotlib.figure.Figure`` with an Agg canvas of their own, never through
``pyplot``: no global figure state, so they are safe in threads, in tests and
on machines without a display, and they do not change the caller's backend.

Lengths are drawn in cm (the robot is 30 cm tall), times in s, torques in N m.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from typing import Any

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from edaq_jax.biped.model import JOINT_NAMES, BipedModel
from edaq_jax.io.export import save_figure

_CM = 100.0  # m -> cm
_DPI = 120
_SUPPORT_COLOR = "#2ca02c"
_ZMP_COLOR = "#d62728"
_DS_SHADE = "#9ecae1"
_IMPACT_COLOR = "#7b3294"
# ZMP samples further than this many support lengths outside the support
# region are drawn clipped at the axis edge, so a wild gait does not squash
# the band (and the region it should stay in) to a line.
_ZMP_VIEW_SUPPORT_LENGTHS = 1.5
# The y axis of the convergence plot is logarithmic when the data span more
# than this ratio (two decades).
_LOG_RATIO = 100.0


# --------------------------------------------------------------------------
# Shared pieces


def _figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


# With more configurations than this in one panel, convergence plots draw the
# medians only: overlapping IQR bands of many lines cannot be told apart.
MAX_BANDS = 3


def text_color_on(rgba: Any) -> str:
    """ "k" or "w", whichever reads better on a cell of colour ``rgba`` (WCAG luminance)."""

    def linear(c: float) -> float:
        return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4

    r, g, b = (linear(float(c)) for c in rgba[:3])
    luminance = 0.2126 * r + 0.7152 * g + 0.0722 * b
    # Contrast with black (L + 0.05) / 0.05 against white 1.05 / (L + 0.05): equal at L ~ 0.179.
    return "k" if luminance > 0.179 else "w"


def annotate_cells(ax: Any, image: Any, grid: np.ndarray, fmt: str = "{:.4g}") -> None:
    """Write each finite value of a heat map in its cell, in black or white by the cell colour."""
    for i in range(grid.shape[0]):
        for j in range(grid.shape[1]):
            if np.isfinite(grid[i, j]):
                color = text_color_on(image.cmap(image.norm(grid[i, j])))
                ax.text(
                    j, i, fmt.format(grid[i, j]), ha="center", va="center", fontsize=7, color=color
                )


def integer_ticks(axis: Any) -> None:
    """Whole-number ticks only (generations, counts)."""
    from matplotlib.ticker import MaxNLocator

    axis.set_major_locator(MaxNLocator(integer=True))


def _save(fig: Figure, path: str | os.PathLike) -> str:
    return save_figure(fig, path, dpi=_DPI)


class _Cycle:
    """Timing of one evaluated gait, read from a report."""

    def __init__(self, report: Any) -> None:
        self.times = np.asarray(report.times_s, dtype=np.float64)
        if self.times.ndim != 1 or self.times.shape[0] < 2:
            raise ValueError(
                f"report.times_s: shape {self.times.shape}; expected (Ns,) with Ns >= 2 "
                "(one gait, not a batch)"
            )
        self.dt = float(self.times[1] - self.times[0])
        self.period = float(self.times[-1]) + self.dt
        self.double_support = np.asarray(report.double_support, dtype=bool)
        ds = np.flatnonzero(self.double_support)
        self.strike = int(ds[0]) if ds.size else None
        self.strike_time = None if self.strike is None else float(self.times[self.strike])
        # Edges of each sample's interval [t_k, t_k+1), for step drawings.
        self.edges = np.append(self.times, self.period)

    def step(self, values: np.ndarray) -> np.ndarray:
        """Per-sample values, repeated at the end so a step-post line reaches T."""
        return np.append(values, values[-1])


def _mark_phases(ax: Any, cycle: _Cycle, *, label: bool = True, text: bool = True) -> None:
    """Shade double support, mark the landing impact, name the phases."""
    ax.set_xlim(0.0, cycle.period)
    if cycle.strike_time is None:
        return
    ax.axvspan(
        cycle.strike_time,
        cycle.period,
        color=_DS_SHADE,
        alpha=0.35,
        lw=0,
        zorder=0,
        label="double support" if label else None,
    )
    ax.axvline(
        cycle.strike_time,
        color=_IMPACT_COLOR,
        lw=1.5,
        ls="-.",
        zorder=1,
        label="landing impact (heel strike)" if label else None,
    )
    if text:
        trans = ax.get_xaxis_transform()
        # Just above the axes, clear of the data.
        for x, name in (
            (cycle.strike_time / 2.0, "single support"),
            ((cycle.strike_time + cycle.period) / 2.0, "double support"),
        ):
            ax.text(
                x, 1.01, name, transform=trans, ha="center", va="bottom", fontsize=8, color="0.3"
            )


def _finite_range(a: np.ndarray, default: tuple[float, float]) -> tuple[float, float]:
    """(min, max) of the finite entries of ``a``; ``default`` when there are none."""
    a = np.asarray(a, dtype=np.float64)
    a = a[np.isfinite(a)]
    return (float(np.min(a)), float(np.max(a))) if a.size else default


def _pretty(name: str) -> str:
    return name.replace("_", " ")


# --------------------------------------------------------------------------
# Fig. 4: ZMP in the support region


def plot_zmp(report: Any, path: str | os.PathLike, title: str | None = None) -> str:
    """Paper Fig. 4: the ZMP over one cycle inside the support region.

    Args:
      report: a ``GaitReport`` of one gait (``times_s``, ``zmp_x``,
        ``zmp_desired_x``, ``support_lo``, ``support_hi``, ``double_support``).
      path: PNG file to write.
      title: figure title; default names the figure and the report's cost.

    Returns:
      ``path`` as a string.  The support interval of each sample is a band
    (held until the next sample), the desired ZMP (its middle line) dashed,
    double support shaded and the landing impact marked at the strike sample.
    """
    cycle = _Cycle(report)
    zmp = np.asarray(report.zmp_x, dtype=np.float64) * _CM
    mid = np.asarray(report.zmp_desired_x, dtype=np.float64) * _CM
    lo = np.asarray(report.support_lo, dtype=np.float64) * _CM
    hi = np.asarray(report.support_hi, dtype=np.float64) * _CM

    fig = _figure(10.0, 4.8)
    ax = fig.add_subplot()
    _mark_phases(ax, cycle)
    ax.fill_between(
        cycle.edges,
        cycle.step(lo),
        cycle.step(hi),
        step="post",
        color=_SUPPORT_COLOR,
        alpha=0.25,
        lw=0,
        label="support region",
    )
    ax.step(cycle.edges, cycle.step(lo), where="post", color=_SUPPORT_COLOR, lw=1)
    ax.step(cycle.edges, cycle.step(hi), where="post", color=_SUPPORT_COLOR, lw=1)
    ax.step(
        cycle.edges,
        cycle.step(mid),
        where="post",
        color="k",
        ls="--",
        lw=1.2,
        label="desired ZMP (middle line)",
    )

    # View: the band plus the ZMP, but not more than a few support lengths
    # around the band; samples outside are drawn clipped at the edge.
    band_lo = _finite_range(lo, (-1.0, 1.0))[0]
    band_hi = max(_finite_range(hi, (-1.0, 1.0))[1], band_lo + 1.0)
    reach = _ZMP_VIEW_SUPPORT_LENGTHS * (band_hi - band_lo)
    zmp_lo, zmp_hi = _finite_range(zmp, (band_lo, band_hi))
    y_lo = max(min(band_lo, zmp_lo), band_lo - reach)
    y_hi = min(max(band_hi, zmp_hi), band_hi + reach)
    pad = 0.08 * (y_hi - y_lo)
    y_lo, y_hi = y_lo - pad, y_hi + pad
    clipped = np.clip(zmp, y_lo + pad / 2, y_hi - pad / 2)
    off = ~np.isfinite(zmp) | (zmp != clipped)
    ax.plot(cycle.times, clipped, color=_ZMP_COLOR, marker="o", ms=4, lw=1.8, label="ZMP", zorder=3)
    if np.any(off):
        ax.plot(
            cycle.times[off],
            clipped[off],
            ls="none",
            marker="^",
            ms=8,
            mfc="white",
            color=_ZMP_COLOR,
            zorder=4,
            label=f"ZMP off scale or not finite: {int(np.sum(off))} of {zmp.shape[0]} samples",
        )
    ax.set_ylim(y_lo, y_hi)
    ax.set_xlabel("time in the cycle (s)")
    ax.set_ylabel("ZMP x (cm, stance sole point at 0)")
    if title is None:
        margin = np.asarray(report.zmp_margin_m, dtype=np.float64) * _CM
        title = (
            f"ZMP of the gait (cf. paper Fig. 4): cost {float(report.cost):.4g}, "
            f"least ZMP margin {float(np.min(margin)):.2f} cm (< 0: outside)"
        )
    ax.set_title(title, pad=16)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


# --------------------------------------------------------------------------
# Figs. 5-6: joint torques before and after learning

_KIND_COLOR = {"ankle": "C0", "knee": "C1", "hip": "C2"}


def _torque_panel(ax: Any, report: Any, torque_limit_nm: float, subtitle: str) -> None:
    cycle = _Cycle(report)
    tau = np.asarray(report.tau, dtype=np.float64)
    _mark_phases(ax, cycle, label=False)
    for j, name in enumerate(JOINT_NAMES):
        leg, kind = name.split("_")
        ax.plot(
            cycle.times,
            tau[:, j],
            color=_KIND_COLOR[kind],
            ls="-" if leg == "stance" else "--",
            marker="o" if leg == "stance" else "s",
            ms=3,
            lw=1.5,
            label=_pretty(name),
        )
    for sign in (1.0, -1.0):
        ax.axhline(
            sign * torque_limit_nm,
            color="k",
            lw=1.2,
            ls=":",
            label=f"servo limit ±{torque_limit_nm:.2f} N m" if sign > 0 else None,
        )
    ax.axhline(0.0, color="0.6", lw=0.6)
    peak = _finite_range(np.abs(tau), (0.0, 0.0))[1]
    ax.set_title(
        f"{subtitle}: cost {float(report.cost):.4g}, peak |torque| {peak:.2f} N m, "
        f"mean sum |torque| {float(np.mean(np.sum(np.abs(tau), axis=1))):.2f} N m",
        fontsize=10,
        pad=14,
    )
    ax.set_ylabel("joint torque (N m)")
    lim = max(peak, torque_limit_nm) * 1.15
    ax.set_ylim(-lim, lim)
    ax.grid(alpha=0.3)


def plot_torques(
    report_before: Any | None,
    report_after: Any,
    path: str | os.PathLike,
    torque_limit_nm: float,
) -> str:
    """Paper Figs. 5-6: joint torques before (first generation's best) and after learning.

    Args:
      report_before, report_after: ``GaitReport`` of one gait each;
        ``report_before`` None when the first generation had no finite
        evaluation (its panel says so instead of drawing a gait).
      path: PNG file to write.
      torque_limit_nm: servo rating, drawn as ±lines (paper: 30 kg cm = 2.94 N m).

    Returns:
      ``path`` as a string.  Two panels, one curve per joint (``JOINT_NAMES``:
    solid stance leg, dashed swing leg), double support shaded, the landing
    impact marked.  Each panel has its own torque scale (both always show
    the limit lines), so a learned gait is readable next to a wild one.
    """
    limit = float(torque_limit_nm)
    if not (math.isfinite(limit) and limit > 0.0):
        raise ValueError(f"torque_limit_nm = {torque_limit_nm!r}: must be a finite number > 0")
    fig = _figure(9.0, 7.5)
    ax_before, ax_after = fig.subplots(2, 1, sharex=True)
    if report_before is None:
        ax_before.text(
            0.5,
            0.5,
            "Before learning: no finite evaluation in the first generation",
            transform=ax_before.transAxes,
            ha="center",
            va="center",
            color="C3",
        )
        ax_before.set_yticks([])
    else:
        _torque_panel(ax_before, report_before, limit, "Before learning (first generation's best)")
    _torque_panel(ax_after, report_after, limit, "After learning")
    ax_after.set_xlabel("time in the cycle (s)")
    handles, labels = (
        ax_before if report_before is not None else ax_after
    ).get_legend_handles_labels()
    cycle = _Cycle(report_after if report_before is None else report_before)
    if cycle.strike_time is not None:
        handles += [
            Patch(color=_DS_SHADE, alpha=0.35, label="double support"),
            Line2D([], [], color=_IMPACT_COLOR, ls="-.", label="landing impact"),
        ]
        labels += ["double support", "landing impact"]
    fig.legend(handles, labels, loc="outside lower center", ncol=5, fontsize=8)
    fig.suptitle("Joint torques over one step (cf. paper Figs. 5 and 6)")
    return _save(fig, path)


# --------------------------------------------------------------------------
# Fig. 7: objective against epoch


def _finite(a: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(a), a, np.nan)


def _run_quartiles(a: np.ndarray) -> np.ndarray:
    """(3, G) 25th, 50th, 75th percentile over runs of (R, G), NaN where no run is finite."""
    out = np.full((3, a.shape[1]), np.nan)
    cols = np.any(np.isfinite(a), axis=0)  # all-NaN columns would warn
    if np.any(cols):
        out[:, cols] = np.nanpercentile(a[:, cols], [25, 50, 75], axis=0)
    return out


def plot_convergence(
    histories: Mapping[str, Mapping[str, Any]],
    path: str | os.PathLike,
    refinement: Mapping[str, tuple[Any, Any]] | None = None,
) -> str:
    """Paper Fig. 7: objective value against epoch for one or more strategies.

    Args:
      histories: strategy name -> history (as ``OptimizeResult.history``)
        with ``best_cost`` (best so far) and/or ``gen_best`` (generation
        best), each (G,) for one run, or (R, G) for R runs (drawn as the
        median with the 25-75 % band).
      path: PNG file to write.
      refinement: strategy name -> (x, best_cost), each (S,): a gradient
        refinement after the generations, drawn as its own dashed phase;
        x in generation equivalents (evaluation equivalents / population size).

    Returns:
      ``path`` as a string.  The y axis is logarithmic when the positive
    values span more than two decades.  Non-finite entries (e.g. a best cost
    of +inf before any finite sample) are left out.
    """
    if not isinstance(histories, Mapping) or not histories:
        raise ValueError("histories: expected a non-empty mapping of strategy name -> history dict")
    fig = _figure(8.0, 4.5)
    ax = fig.add_subplot()
    values = []
    for i, (name, history) in enumerate(histories.items()):
        series = {k: history[k] for k in ("best_cost", "gen_best") if k in history}
        if not series:
            raise ValueError(
                f"histories[{name!r}]: has neither 'best_cost' nor 'gen_best' "
                f"(keys: {sorted(history)})"
            )
        color = f"C{i % 10}"
        for key, style in (("gen_best", dict(lw=1.0, alpha=0.55, ls="-")), ("best_cost", {})):
            if key not in series:
                continue
            a = _finite(np.asarray(series[key], dtype=np.float64))
            if a.ndim not in (1, 2) or a.shape[-1] < 1:
                raise ValueError(
                    f"histories[{name!r}][{key!r}]: shape {a.shape}; expected (G,) or (R, G)"
                )
            what = "best so far" if key == "best_cost" else "generation best"
            epochs = np.arange(1, a.shape[-1] + 1)
            if a.ndim == 2:
                q25, med, q75 = _run_quartiles(a)
                if key == "best_cost":
                    ax.fill_between(epochs, q25, q75, color=color, alpha=0.2, lw=0)
                a = med
                what += f", median of {series[key].shape[0]} runs"
            kwargs = dict(color=color, lw=2.0, label=f"{name}: {what}")
            kwargs.update(style)
            ax.plot(epochs, a, **kwargs)
            values.append(a[np.isfinite(a)])
    names = list(histories)
    for name, (x, best) in (refinement or {}).items():
        color = f"C{names.index(name) % 10}" if name in names else "k"
        x, best = np.asarray(x, np.float64), _finite(np.asarray(best, np.float64))
        ax.plot(x, best, color=color, lw=2.0, ls="--", label=f"{name}: gradient refinement")
        ax.axvline(x[0], color=color, lw=0.8, ls=":", alpha=0.7)
        values.append(best[np.isfinite(best)])
    v = np.concatenate(values) if values else np.zeros(0)
    positive = v[v > 0]
    if positive.size and v.size == positive.size and positive.max() > _LOG_RATIO * positive.min():
        ax.set_yscale("log")
    ax.set_xlabel(
        "epoch (generation; refinement in evaluation equivalents / population)"
        if refinement
        else "epoch (generation)"
    )
    integer_ticks(ax.xaxis)  # generations are whole numbers: no tick at 2.5
    ax.set_ylabel("objective function (cost)")
    ax.set_title("Objective function against epoch (cf. paper Fig. 7)")
    never = [
        name
        for name, h in histories.items()
        if not np.isfinite(np.asarray(h.get("best_cost", h.get("gen_best")), np.float64)).any()
    ]
    if never:
        ax.text(
            0.5,
            0.5,
            f"no finite evaluation: {', '.join(never)}",
            transform=ax.transAxes,
            ha="center",
            va="center",
            color="C3",
            fontsize=12,
        )
    ax.grid(alpha=0.3)
    ax.grid(alpha=0.1, which="minor")
    ax.legend(fontsize=8)
    return _save(fig, path)


# --------------------------------------------------------------------------
# Stick figures


def _up(theta: np.ndarray) -> np.ndarray:
    """Body up direction e(theta) = (sin, cos), (..., 2)."""
    return np.stack([np.sin(theta), np.cos(theta)], axis=-1)


def _skeleton(report: Any, model: BipedModel) -> dict[str, np.ndarray]:
    """Landmarks (Ns, 2) in cm of every sample, stance foot frame (docs/model.md)."""
    theta = np.asarray(report.theta, dtype=np.float64)
    ns = theta.shape[0]
    la, lb = float(model.heel_length_m), float(model.toe_length_m)
    l2, l3, l4 = (
        float(model.ankle_height_m),
        float(model.shank_length_m),
        float(model.thigh_length_m),
    )
    hip = np.asarray(report.hip, dtype=np.float64)
    stance_ankle = np.tile([0.0, l2], (ns, 1))
    pts = {
        "stance_heel": np.tile([-la, 0.0], (ns, 1)),
        "stance_toe": np.tile([lb, 0.0], (ns, 1)),
        "stance_sole": np.zeros((ns, 2)),
        "stance_ankle": stance_ankle,
        "stance_knee": stance_ankle + l3 * _up(theta[:, 0]),
        "hip": hip,
        "torso_top": np.asarray(report.torso_top, dtype=np.float64),
        "swing_knee": hip - l4 * _up(theta[:, 3]),
        "swing_ankle": np.asarray(report.swing_ankle, dtype=np.float64),
        "swing_sole": np.asarray(report.swing_sole, dtype=np.float64),
        "swing_heel": np.asarray(report.swing_heel, dtype=np.float64),
        "swing_toe": np.asarray(report.swing_toe, dtype=np.float64),
    }
    return {k: v * _CM for k, v in pts.items()}


# (from, to, part): the segments drawn for one pose.
_SEGMENTS = (
    ("stance_heel", "stance_toe", "stance_sole"),
    ("stance_sole", "stance_ankle", "stance"),
    ("stance_ankle", "stance_knee", "stance"),
    ("stance_knee", "hip", "stance"),
    ("hip", "torso_top", "torso"),
    ("hip", "swing_knee", "swing"),
    ("swing_knee", "swing_ankle", "swing"),
    ("swing_ankle", "swing_sole", "swing"),
    ("swing_heel", "swing_toe", "swing_sole"),
)
_PART_COLOR = {
    "stance": "#1f77b4",
    "stance_sole": "#1f77b4",
    "torso": "0.25",
    "swing": "#ff7f0e",
    "swing_sole": "#ff7f0e",
}


def _draw_pose(
    ax: Any,
    pts: dict[str, np.ndarray],
    k: int,
    dx: float,
    *,
    color: Any = None,
    alpha: float = 1.0,
    lw: float = 2.0,
) -> None:
    for a, b, part in _SEGMENTS:
        xy = np.stack([pts[a][k], pts[b][k]])
        ax.plot(
            xy[:, 0] + dx,
            xy[:, 1],
            color=_PART_COLOR[part] if color is None else color,
            alpha=alpha,
            lw=lw * (1.8 if part.endswith("sole") else 1.0),
            solid_capstyle="round",
        )
    ax.plot(pts["hip"][k, 0] + dx, pts["hip"][k, 1], "o", color="0.25", ms=lw + 1, alpha=alpha)


def plot_gait(report: Any, model: BipedModel, path: str | os.PathLike) -> str:
    """Stick figures of one cycle: overlaid poses, joint angles and a strip in time order.

    Args:
      report: ``GaitReport`` of one gait (its landmarks and absolute angles).
      model: the robot the report was evaluated with (link lengths).
      path: PNG file to write.

    Returns:
      ``path`` as a string.  Top left: every sample overlaid in the stance
    foot's frame, coloured by time, with the ZMP of each sample on the ground
    and the support intervals (single support: the stance sole; double
    support: the hull of both soles).  Top right: the joint angles.  Bottom:
    the poses side by side in time order (every sample, or every other one
    for Ns > 12, always the heel strike), stance leg blue, swing leg orange,
    each with its support interval (green bar) and ZMP (red triangle, hollow
    when outside the support interval).
    """
    cycle = _Cycle(report)
    pts = _skeleton(report, model)
    ns = cycle.times.shape[0]
    zmp = np.asarray(report.zmp_x, dtype=np.float64) * _CM
    lo = np.asarray(report.support_lo, dtype=np.float64) * _CM
    hi = np.asarray(report.support_hi, dtype=np.float64) * _CM
    every = 1 if ns <= 12 else 2
    shown = list(range(0, ns, every))
    if cycle.strike is not None and cycle.strike not in shown:
        shown = sorted(shown + [cycle.strike])

    xs = np.concatenate([v[:, 0] for v in pts.values()] + [lo, hi])
    zs = np.concatenate([v[:, 1] for v in pts.values()])
    x_min, x_max = _finite_range(xs, (-10.0, 10.0))
    x_max = max(x_max, x_min + 1.0)
    z_top = max(_finite_range(zs, (1.0, 1.0))[1], 1.0)
    ground = -0.15 * z_top  # room below z = 0 for the ZMP and support marks
    width = x_max - x_min
    spacing = width * 1.15

    # Size the strip row so that its equal-aspect axes fill the width.
    fig_width = 14.0
    strip_height = (z_top * 1.45 - ground * 1.6) / (len(shown) * spacing) * fig_width + 1.5
    fig = _figure(fig_width, 5.2 + strip_height)
    grid = fig.add_gridspec(2, 2, height_ratios=[5.2, strip_height], width_ratios=[1.0, 1.25])
    status = "feasible" if bool(report.feasible) else "infeasible"
    fig.suptitle(
        f"Gait as stick figures: one step, {ns} samples over {cycle.period:.2f} s; "
        f"cost {float(report.cost):.4g}, {status}"
    )

    # Overlay, coloured by time.
    ax = fig.add_subplot(grid[0, 0])
    cmap = matplotlib.colormaps["viridis"]
    colors = cmap(np.linspace(0.0, 1.0, ns))
    ax.axhspan(ground * 1.6, 0.0, color="0.92", zorder=0)
    ax.axhline(0.0, color="0.35", lw=1)
    for k in range(ns):
        alpha = 0.35 + 0.65 * k / max(ns - 1, 1)
        _draw_pose(ax, pts, k, 0.0, color=colors[k], alpha=alpha, lw=1.4)
    single = np.flatnonzero(~cycle.double_support)
    for k, z, alpha, name in (
        (int(single[0]) if single.size else None, 0.4, 0.7, "single support"),
        (cycle.strike, 0.9, 0.35, "double support"),
    ):
        if k is not None:
            ax.plot(
                [lo[k], hi[k]],
                [ground * z] * 2,
                color=_SUPPORT_COLOR,
                lw=5,
                alpha=alpha,
                solid_capstyle="butt",
                label=f"support interval, {name}",
            )
    ax.scatter(
        np.clip(zmp, x_min - 0.1 * width, x_max + 0.1 * width),
        np.full(ns, ground * 1.3),
        c=colors,
        marker="^",
        s=30,
        zorder=4,
        edgecolors=_ZMP_COLOR,
        linewidths=0.8,
        label="ZMP of each sample",
    )
    ax.set_aspect("equal")
    ax.set_xlim(x_min - 0.1 * width, x_max + 0.1 * width)
    ax.set_ylim(ground * 1.6, z_top * 1.05)
    ax.set_xlabel("x (cm, stance sole point at 0)")
    ax.set_ylabel("z (cm)")
    ax.set_title("Poses overlaid (colour = time)", fontsize=10)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2, fontsize=8)
    sm = ScalarMappable(cmap=cmap, norm=Normalize(0.0, float(cycle.times[-1])))
    fig.colorbar(sm, ax=ax, label="time (s)", shrink=0.8)

    # Joint angles.
    ax = fig.add_subplot(grid[0, 1])
    _mark_phases(ax, cycle)
    q = np.degrees(np.asarray(report.q, dtype=np.float64))
    for j, name in enumerate(JOINT_NAMES):
        leg, kind = name.split("_")
        ax.plot(
            cycle.times,
            q[:, j],
            color=_KIND_COLOR[kind],
            ls="-" if leg == "stance" else "--",
            marker="o" if leg == "stance" else "s",
            ms=3,
            label=_pretty(name),
        )
    ax.axhline(0.0, color="0.6", lw=0.6)
    ax.set_xlabel("time in the cycle (s)")
    ax.set_ylabel("joint angle (deg, flexion / dorsiflexion > 0)")
    ax.set_title("Joint angles", fontsize=10, pad=14)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    ax.grid(alpha=0.3)

    # Strip in time order.
    ax = fig.add_subplot(grid[1, :])
    ax.axhline(0.0, color="0.35", lw=1)
    for i, k in enumerate(shown):
        dx = i * spacing - x_min
        _draw_pose(ax, pts, k, dx, lw=1.8)
        ax.plot(
            [lo[k] + dx, hi[k] + dx],
            [ground * 0.5] * 2,
            color=_SUPPORT_COLOR,
            lw=4,
            solid_capstyle="butt",
            alpha=0.8,
        )
        inside = bool(lo[k] <= zmp[k] <= hi[k])
        z_x = float(np.clip(zmp[k], x_min, x_max)) if np.isfinite(zmp[k]) else x_min
        ax.plot(
            z_x + dx,
            ground,
            marker="^",
            ms=7,
            color=_ZMP_COLOR,
            mfc=_ZMP_COLOR if inside else "white",
            ls="none",
        )
        phase = "double support" if cycle.double_support[k] else "single support"
        if k == cycle.strike:
            phase = "heel strike"
        ax.text(
            dx + (x_min + x_max) / 2.0,
            z_top * 1.04,
            f"t = {cycle.times[k]:.2f} s\n{phase}",
            ha="center",
            va="bottom",
            fontsize=8,
        )
    ax.set_aspect("equal")
    ax.set_xlim(-0.05 * spacing, len(shown) * spacing)
    ax.set_ylim(ground * 1.6, z_top * 1.45)
    ax.set_xticks([])
    ax.set_ylabel("z (cm)")
    ax.set_title(
        "Poses in time order (blue: stance leg, orange: swing leg, green: support interval, "
        "red triangle: ZMP, hollow when outside it)",
        fontsize=10,
    )
    return _save(fig, path)


__all__ = ["plot_convergence", "plot_gait", "plot_torques", "plot_zmp"]
