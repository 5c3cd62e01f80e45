"""The drawing pieces the figures share: Agg figures (never ``pyplot``), colours,
the gait cycle's phases, heat-map cell labels and whole-number ticks.

Used by ``edaq_jax.io.figures`` (the paper's figures), ``edaq_jax.io.gait_figure``
(the stick figures) and the sweep's and the experiments' figures.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from edaq_jax.biped.model import JOINT_NAMES
from edaq_jax.io.export import save_figure

__all__ = ["MAX_BANDS", "annotate_cells", "integer_ticks", "plot_joints", "text_color_on"]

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
_KIND_COLOR = {"ankle": "C0", "knee": "C1", "hip": "C2"}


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


def plot_joints(ax: Any, times: np.ndarray, table: np.ndarray, **style: Any) -> None:
    """One line a joint of a (T, 6) table: colour by joint kind, solid with
    circles for the stance leg, dashed with squares for the swing leg."""
    for j, name in enumerate(JOINT_NAMES):
        leg, kind = name.split("_")
        ax.plot(
            times,
            table[:, j],
            color=_KIND_COLOR[kind],
            ls="-" if leg == "stance" else "--",
            marker="o" if leg == "stance" else "s",
            ms=3,
            label=_pretty(name),
            **style,
        )
