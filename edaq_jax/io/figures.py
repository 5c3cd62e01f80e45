"""The paper's figures (Figs. 4-7) of a run, as PNG files; ``plot_gait`` (the stick
figures, ``edaq_jax.io.gait_figure``) is re-exported here, so a run's figures
are all importable from this module.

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

import numpy as np
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from edaq_jax.io.gait_figure import plot_gait
from edaq_jax.io.plotting import (
    _CM,
    _DS_SHADE,
    _IMPACT_COLOR,
    _LOG_RATIO,
    _SUPPORT_COLOR,
    _ZMP_COLOR,
    _ZMP_VIEW_SUPPORT_LENGTHS,
    _Cycle,
    _figure,
    _finite_range,
    _mark_phases,
    _save,
    integer_ticks,
    plot_joints,
)

__all__ = ["plot_convergence", "plot_gait", "plot_torques", "plot_zmp"]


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


def _torque_panel(ax: Any, report: Any, torque_limit_nm: float, subtitle: str) -> None:
    cycle = _Cycle(report)
    tau = np.asarray(report.tau, dtype=np.float64)
    _mark_phases(ax, cycle, label=False)
    plot_joints(ax, cycle.times, tau, lw=1.5)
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
    after: str = "After learning",
) -> str:
    """Paper Figs. 5-6: joint torques before (first generation's best) and after learning.

    Args:
      report_before, report_after: ``GaitReport`` of one gait each;
        ``report_before`` None when the first generation had no finite
        evaluation (its panel says so instead of drawing a gait).
      path: PNG file to write.
      torque_limit_nm: servo rating, drawn as ±lines (paper: 30 kg cm = 2.94 N m).
      after: the lower panel's title, naming the gait it shows (a run says
        which: "After learning: the polished gait (cost 0.2764)").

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
    _torque_panel(ax_after, report_after, limit, after)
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
    polish: Mapping[str, tuple[float, float, bool]] | None = None,
    best: tuple[str, str] | None = None,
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
      polish: strategy name -> (x, cost, accepted): the constrained polish
        after them, a marked point joined to the last phase's end (filled when
        its gait became the best, hollow when it was not accepted).
      best: (strategy name, what its reported best is, e.g. "polished gait
        (cost 0.2764)"), named in the title; None leaves the paper's title.

    Returns:
      ``path`` as a string.  The y axis is logarithmic when the positive
    values span more than two decades.  Non-finite entries (e.g. a best cost
    of +inf before any finite sample) are left out.
    """
    if not isinstance(histories, Mapping) or not histories:
        raise ValueError("histories: expected a non-empty mapping of strategy name -> history dict")
    reported = best  # (the refinement's loop below reuses the name)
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
    ends = {name: (x[-1], best[-1]) for name, (x, best) in (refinement or {}).items()}
    for name, (x, cost, accepted) in (polish or {}).items():
        color = f"C{names.index(name) % 10}" if name in names else "k"
        if name not in ends and name in histories:
            last = _finite(np.asarray(histories[name].get("best_cost", [np.nan]), np.float64))
            ends[name] = (float(last.shape[-1]), float(np.ravel(last)[-1]))
        if name in ends and math.isfinite(cost):
            ax.plot([ends[name][0], x], [ends[name][1], cost], color=color, lw=1.0, ls=":")
        what = "accepted: the reported best" if accepted else "not accepted"
        ax.plot(
            [x],
            [cost],
            marker="*",
            ms=13,
            ls="none",
            color=color,
            mfc=color if accepted else "white",
            label=f"{name}: polish (SLSQP, dense check), cost {cost:.4g}, {what}",
        )
        if math.isfinite(cost):
            values.append(np.asarray([cost]))
    v = np.concatenate(values) if values else np.zeros(0)
    positive = v[v > 0]
    if positive.size and v.size == positive.size and positive.max() > _LOG_RATIO * positive.min():
        ax.set_yscale("log")
    ax.set_xlabel(
        "epoch (generation; refinement and polish in evaluation equivalents / population)"
        if refinement or polish
        else "epoch (generation)"
    )
    integer_ticks(ax.xaxis)  # generations are whole numbers: no tick at 2.5
    ax.set_ylabel("objective function (cost)")
    title = "Objective function against epoch (cf. paper Fig. 7)"
    if reported is not None:
        title += f"\n{reported[0]}: reported best is the {reported[1]}"
    ax.set_title(title)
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
