"""A finished sweep's files: sweep.csv, history.npz, summary.json and the figures.

``write_outputs`` writes the tables first, then ``convergence.png`` and
``heatmap.png``; a figure that cannot be drawn is reported and skipped, never
fatal (the tables hold every number). ``format_summary`` is the closing table.
The histories are streamed from the chunk files (``cli.sweep_history``), and
sweep.csv is written row by row, so the memory the outputs need grows with
the runs only by their per-run numbers (docs/sweeps.md, "Chunks and memory").
"""

from __future__ import annotations

import csv
import io
import json
import math
import sys
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edaq_jax.cli.common import naming, os_error_of
from edaq_jax.cli.sweep_folder import (
    CONVERGENCE_FILE,
    CSV_FILE,
    HEATMAP_FILE,
    HISTORY_FILE,
    OUTPUT_FILES,
    PLAN_FILE,
    SUMMARY_FILE,
    record,
    write_atomic,
)
from edaq_jax.cli.sweep_history import ConvergenceCurves, configurations, write_history
from edaq_jax.cli.sweep_spec import (
    SIZE_FIELDS,
    Group,
    SweepSpec,
    hyperparameter_columns,
    strategy_settings,
)
from edaq_jax.io import atomic
from edaq_jax.io.atomic import save_figure
from edaq_jax.io.config import strategy_label

__all__ = [
    "draw_convergence",
    "draw_heatmap",
    "format_summary",
    "heatmap_axes",
    "summary",
    "sweep_rows",
    "write_csv",
    "write_outputs",
]

PROG = "edaq_jax.sweep"


def sizes_text(sizes: Mapping[str, int]) -> str:
    short = {"population_size": "N", "num_elites": "Nb", "num_levels": "Nd"}
    return " ".join(f"{short[k]}={v}" for k, v in sizes.items())


def _num(x: Any) -> str:
    """A float at full precision (repr of the float64 value); '' for missing."""
    x = float(x)
    return "" if math.isnan(x) else repr(x)


def sweep_rows(
    spec: SweepSpec, groups: Sequence[Group], results: Sequence[Any]
) -> tuple[list[str], Iterator[list[str]]]:
    """Header and rows of sweep.csv, one row per run (made as they are read)."""
    hp = hyperparameter_columns(groups)
    # "reading": EDA_Q's reading, named also for plain "edaq" (its default); '' for others.
    header = ["run", "strategy", "reading", "seed", *SIZE_FIELDS, "generations", *hp]
    header += ["best_cost", "feasible", "zmp_margin_min_m", "peak_torque_nm", "evaluations"]
    header.append("best_gait")
    return header, _rows(groups, results, hp)


def _rows(groups: Sequence[Group], results: Sequence[Any], hp: Sequence[str]) -> Iterator[list]:
    i = 0
    for g, res in zip(groups, results, strict=True):
        t = res.table
        for r in range(len(res)):
            reading = strategy_settings(g.strategy_name).get("variant", "")
            row = [str(g.offset + int(t.run_index[r])), g.strategy_name, reading]
            row.append(str(int(t.seeds[r])))
            row += [str(g.sizes[f]) if f in g.sizes else "" for f in SIZE_FIELDS]
            row.append(str(res.num_generations))
            row += [_num(t.values[f][r]) if f in t.values else "" for f in hp]
            row += [
                _num(res.best_cost[r]),
                str(bool(res.feasible[r])),
                _num(res.zmp_margin_min_m[r]),
                _num(res.peak_torque_nm[r]),
                str(res.evaluations),
                # Where the run's best key poses are: history.npz rows follow sweep.csv rows.
                f"{HISTORY_FILE}:best_key_poses[{i}]",
            ]
            i += 1
            yield row


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def summary(spec: SweepSpec, groups: Sequence[Group], results: Sequence[Any]) -> dict[str, Any]:
    """summary.json: per configuration the median, quartiles, IQR and feasible fraction."""
    entries = []
    for c in configurations(groups, results):
        res, idx, g = c["result"], c["index"], c["group"]
        cost = res.best_cost[idx].astype(np.float64)
        q25, med, q75 = (
            np.percentile(cost, [25, 50, 75])
            if np.isfinite(cost).all()
            else (
                np.nan,
                np.median(cost),
                np.nan,
            )
        )
        entries.append(
            {
                "strategy": g.strategy_name,
                "label": strategy_label(g.strategy_name),
                "settings": strategy_settings(g.strategy_name),
                **{f: g.sizes.get(f) for f in SIZE_FIELDS},
                "generations": res.num_generations,
                "hyperparameters": c["hyperparameters"],
                "n": int(idx.size),
                "median": _finite_or_none(med),
                "q25": _finite_or_none(q25),
                "q75": _finite_or_none(q75),
                "iqr": _finite_or_none(q75 - q25),
                "min": _finite_or_none(np.min(cost)),
                "feasible_fraction": float(np.mean(res.feasible[idx])),
                "median_zmp_margin_min_m": _finite_or_none(np.median(res.zmp_margin_min_m[idx])),
                "median_peak_torque_nm": _finite_or_none(np.median(res.peak_torque_nm[idx])),
                "evaluations": res.evaluations,
            }
        )
    return {"seeds": len(spec.seeds), "generations": spec.generations, "configurations": entries}


def _label(c: Mapping[str, Any], swept: Sequence[str], show_sizes: bool) -> str:
    """Legend text of a configuration: its swept values (and sizes, if they vary)."""
    parts = [f"{k}={v:g}" for k, v in c["hyperparameters"].items() if k in swept]
    if show_sizes:
        parts.append(sizes_text(c["group"].sizes))
    return ", ".join(parts)


def draw_convergence(
    path: Path,
    spec: SweepSpec,
    groups: Sequence[Group],
    results: Sequence[Any],
    curves: ConvergenceCurves | None = None,
) -> None:
    """convergence.png: median best-so-far across seeds, per configuration.

    A panel per strategy, all on one y axis (they minimise the same cost). The
    IQR band is drawn when a panel has at most ``plotting.MAX_BANDS`` lines;
    with more, the medians only (the quartiles are in summary.json).
    ``curves``: the quartiles (``write_history`` computes them as it writes
    history.npz); None computes them from the results' ``history``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from edaq_jax.io.plotting import MAX_BANDS, integer_ticks

    swept = [k for k, vs in spec.grid.items() if len(vs) > 1]
    show_sizes = any(len(vs) > 1 for vs in spec.sizes.values())
    configs = configurations(groups, results)
    if curves is None:
        curves = ConvergenceCurves.in_memory(groups, results)
    names = list(dict.fromkeys(g.strategy_name for g in groups))
    fig = Figure(figsize=(5.0 * len(names), 4.0), constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(names), squeeze=False, sharey=True)[0]
    gens = np.arange(1, spec.generations + 1)
    for ax, name in zip(axes, names, strict=True):
        mine = [i for i, c in enumerate(configs) if c["group"].strategy_name == name]
        bands = len(mine) <= MAX_BANDS
        for i in mine:
            c = configs[i]
            q25, med, q75 = curves[i]
            label = _label(c, swept, show_sizes) or strategy_label(name)
            (line,) = ax.plot(gens, med, lw=1.5, label=label)
            if bands:
                ax.fill_between(gens, q25, q75, color=line.get_color(), alpha=0.2, lw=0)
        what = "median, IQR" if bands else "median"
        ax.set_title(f"{strategy_label(name)} ({what} over {len(spec.seeds)} seeds)")
        ax.set_xlabel("generation")
        integer_ticks(ax.xaxis)
        if ax is axes[0]:
            ax.set_ylabel("best cost so far")
        if all(np.all(r.best_cost > 0) for r in results):  # one scale for the shared axis
            ax.set_yscale("log")
        if len(mine) <= 12:
            ax.legend(fontsize=7)
    save_figure(fig, path, dpi=110)


def heatmap_axes(spec: SweepSpec) -> tuple[str, ...]:
    """The hyperparameters of heatmap.png: --heatmap, or the first two swept ones."""
    if spec.heatmap:
        return spec.heatmap
    return tuple(k for k, vs in spec.grid.items() if len(vs) > 1)[:2]


def draw_heatmap(
    path: Path, spec: SweepSpec, groups: Sequence[Group], results: Sequence[Any]
) -> bool:
    """heatmap.png: median final cost over two hyperparameters, a panel per strategy.

    With one swept hyperparameter the rows are the strategies. Medians are
    over seeds and every other swept dimension. Returns False (and writes
    nothing) when no hyperparameter is swept.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    axes_names = heatmap_axes(spec)
    if not axes_names:
        return False
    names = list(dict.fromkeys(g.strategy_name for g in groups))

    def cells(name: str, x_name: str, y_name: str | None) -> tuple[list, list, np.ndarray]:
        xs_all, ys_all, cost = [], [], []
        for g, res in zip(groups, results, strict=True):
            if g.strategy_name != name or x_name not in res.table.values:
                continue
            xs_all.append(res.table.values[x_name])
            # A strategy without y_name (UMDA has no gamma) gives one row of cells.
            has_y = y_name is not None and y_name in res.table.values
            ys_all.append(res.table.values[y_name] if has_y else np.zeros(len(res), np.float64))
            cost.append(res.best_cost.astype(np.float64))
        if not xs_all:
            return [], [], np.zeros((0, 0))
        x, y, c = np.concatenate(xs_all), np.concatenate(ys_all), np.concatenate(cost)
        xv, yv = sorted(set(x.tolist())), sorted(set(y.tolist()))
        grid = np.full((len(yv), len(xv)), np.nan)
        for i, b in enumerate(yv):
            for j, a in enumerate(xv):
                sel = (x == a) & (y == b)
                if sel.any():
                    grid[i, j] = np.median(c[sel])
        return xv, yv, grid

    x_name = axes_names[0]
    y_name = axes_names[1] if len(axes_names) > 1 else None
    panels = []
    if y_name is None:
        rows, labels = [], []
        for name in names:
            xv, _, grid = cells(name, x_name, None)
            if len(xv):
                rows.append((xv, grid[0]))
                labels.append(strategy_label(name))
        xv = sorted({v for r in rows for v in r[0]})
        grid = np.full((len(rows), len(xv)), np.nan)
        for i, (xs, vals) in enumerate(rows):
            for a, val in zip(xs, vals, strict=True):
                grid[i, xv.index(a)] = val
        panels.append(("median final cost", xv, labels, grid, x_name, "strategy"))
    else:
        for name in names:
            xv, yv, grid = cells(name, x_name, y_name)
            has_y = any(
                y_name in res.table.values
                for g, res in zip(groups, results, strict=True)
                if g.strategy_name == name
            )
            if not len(xv):
                continue
            if not has_y:
                panels.append((strategy_label(name), xv, ["-"], grid, x_name, f"({y_name} n/a)"))
            else:
                panels.append((strategy_label(name), xv, yv, grid, x_name, y_name))
    if not panels:
        return False
    from edaq_jax.io.plotting import annotate_cells

    fig = Figure(figsize=(4.6 * len(panels), 3.8), constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    # One colour scale for every panel: they show the same cost.
    finite = np.concatenate([g[np.isfinite(g)] for *_, g, _, _ in panels] or [np.zeros(0)])
    vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (None, None)
    for ax, (title, xv, yv, grid, xlab, ylab) in zip(axes, panels, strict=True):
        im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis", vmin=vmin, vmax=vmax)
        ax.set_xticks(range(len(xv)), [f"{v:g}" for v in xv])
        ax.set_yticks(range(len(yv)), [v if isinstance(v, str) else f"{v:g}" for v in yv])
        ax.set_xlabel(xlab)
        ax.set_ylabel(ylab)
        ax.set_title(title)
        annotate_cells(ax, im, grid)
    fig.colorbar(im, ax=list(axes), label="median best cost")
    save_figure(fig, path, dpi=110)
    return True


def write_outputs(
    out: Path,
    spec: SweepSpec,
    groups: Sequence[Group],
    results: Sequence[Any],
    warn: Any = None,
    history: Sequence[Any] | None = None,
) -> dict[str, Path]:
    """The tables first (history.npz, summary.json, sweep.csv), then the figures.

    ``results`` are each group's per-run results; ``history`` says where each
    group's histories are, in run order: a list of its chunk files (what the
    sweep command passes: they are read one at a time), or None for the
    results' own ``history``.

    A figure that cannot be drawn is reported through ``warn(message)``
    (default: a line on stderr) and skipped: the tables hold every number,
    so a plotting failure never loses a finished sweep.  A figure that cannot
    be *written* (full disk, no permission: an ``OSError``) raises, as every
    other file does, so a sweep never ends with status 0 and a missing file.
    """
    record(out, *(out / f for f in OUTPUT_FILES if f != PLAN_FILE))
    if warn is None:

        def warn(message: str) -> None:
            print(f"{PROG}: warning: {message}", file=sys.stderr)

    written = {}
    pairs = list(zip(groups, results, strict=True))
    per_run = {
        "run": np.concatenate([g.offset + r.table.run_index for g, r in pairs]),
        "strategy": np.concatenate([np.full(len(r), g.strategy_name) for g, r in pairs]).astype(
            str
        ),
        "seed": np.concatenate([r.table.seeds for r in results]).astype(np.int64),
        "best_key_poses": np.concatenate([np.asarray(r.best_key_poses) for r in results]),
    }
    sources = list(results) if history is None else list(history)
    with naming(out / HISTORY_FILE):  # a full disk's write names no file
        curves = write_history(out / HISTORY_FILE, groups, results, sources, per_run)
    del per_run
    written["history"] = out / HISTORY_FILE
    with naming(out / SUMMARY_FILE):
        write_atomic(
            out / SUMMARY_FILE, json.dumps(summary(spec, groups, results), indent=2) + "\n"
        )
    written["summary"] = out / SUMMARY_FILE
    with naming(out / CSV_FILE):
        write_csv(out / CSV_FILE, *sweep_rows(spec, groups, results))
    written["csv"] = out / CSV_FILE
    figures = (
        ("convergence", CONVERGENCE_FILE, lambda *a: draw_convergence(*a, curves=curves)),
        ("heatmap", HEATMAP_FILE, draw_heatmap),
    )
    for key, name, draw in figures:
        try:
            with naming(out / name):
                drawn = draw(out / name, spec, groups, results)
        except Exception as exc:  # noqa: BLE001 - a drawing failure is not fatal; the tables are written
            if os_error_of(exc) is not None:
                raise
            warn(f"{name} not drawn ({type(exc).__name__}: {' '.join(str(exc).split())})")
            continue
        if drawn is not False:
            written[key] = out / name
    return written


def write_csv(path: Path, header: Sequence[str], rows: Iterator[Sequence[str]]) -> None:
    """sweep.csv, atomically, a row at a time (UTF-8, Unix newlines)."""
    with atomic.atomic_file(path) as f:
        text = io.TextIOWrapper(f, encoding="utf-8", newline="")
        writer = csv.writer(text, lineterminator="\n")
        writer.writerow(header)
        writer.writerows(rows)
        text.flush()
        text.detach()  # the atomic file flushes, syncs and renames it


def format_summary(summary_json: Mapping[str, Any], shown: Sequence[str] = ()) -> str:
    """A closing table: one line per configuration, labelled by the ``shown`` fields.

    The strategy column is ``strategy_label``'s: EDA_Q's reading always named.
    """
    labels = [strategy_label(e["strategy"]) for e in summary_json["configurations"]]
    width = max([14, *map(len, labels)])
    lines = [
        f"{'strategy':<{width}} {'configuration':<34} {'n':>4} {'median':>12} {'IQR':>12} "
        f"{'feasible':>8}"
    ]
    for e, label in zip(summary_json["configurations"], labels, strict=True):
        hp = ", ".join(f"{k}={v:g}" for k, v in e["hyperparameters"].items() if k in shown)
        fmt = lambda x: "-" if x is None else f"{x:.6g}"  # noqa: E731
        lines.append(
            f"{label:<{width}} {hp[:34]:<34} {e['n']:>4} "
            f"{fmt(e['median']):>12} {fmt(e['iqr']):>12} {e['feasible_fraction']:>8.2f}"
        )
    return "\n".join(lines)
