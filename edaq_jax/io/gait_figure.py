"""Stick figures of one evaluated gait: the poses overlaid in time order and a strip
of poses, with the support interval and the ZMP, as one PNG.

Lengths are drawn in cm (the robot is 30 cm tall).
"""

from __future__ import annotations

import os
from typing import Any

import matplotlib
import numpy as np
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize

from edaq_jax.biped.model import BipedModel
from edaq_jax.io.plotting import (
    _CM,
    _SUPPORT_COLOR,
    _ZMP_COLOR,
    _Cycle,
    _figure,
    _finite_range,
    _mark_phases,
    _save,
    plot_joints,
)

__all__ = ["plot_gait"]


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


def plot_gait(
    report: Any, model: BipedModel, path: str | os.PathLike, title: str | None = None
) -> str:
    """Stick figures of one cycle: overlaid poses, joint angles and a strip in time order.

    Args:
      report: ``GaitReport`` of one gait (its landmarks and absolute angles).
      model: the robot the report was evaluated with (link lengths).
      path: PNG file to write.
      title: which gait this is (a run names it: "EDA_Q (pooled): polished
        gait (cost 0.2764)"), put before the figure's own title.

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
        ("" if title is None else f"{title}\n")
        + f"Gait as stick figures: one step, {ns} samples over {cycle.period:.2f} s; "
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
    plot_joints(ax, cycle.times, q)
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
