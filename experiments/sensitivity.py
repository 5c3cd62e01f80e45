"""Is EDA_Q insensitive to its parameters? alpha x gamma x (w_f, w_g), many seeds per cell.

    python experiments/sensitivity.py --update-docs

sweeps EDA_Q on the paper's gait problem over alpha in {0.02, 0.05, 0.1, 0.2,
0.4}, gamma in {0, 0.1, 0.5, 0.9} and the reward weights (w_f, w_g) in
{(0.5, 0.5), (0.8, 0.2), (0.2, 0.8)} (eq. 15; the cost's own weights stay at
the paper preset, so every cell minimises the same cost), 32 seeds per cell,
100 generations, population 16: 1,920 runs through ``optimize_sweep``. It
compares the spread of the cell medians with the spread across seeds inside
a cell and tests the cells with Kruskal-Wallis (all cells, and each factor
with the others pooled), and prints the tables; ``--update-docs`` writes them
between ``<!-- sensitivity:start -->`` and ``<!-- sensitivity:end -->`` in
docs/results.md and a heat map into docs/figures/; ``--out DIR`` writes both
into DIR. ``--help`` lists the sizes (``--seeds``, ``--alpha``, ...).

``run_sensitivity`` is the importable entry point (small defaults for tests).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edaq_jax.biped.problem import GaitProblem
from edaq_jax.io.export import save_figure
from edaq_jax.io.plotting import annotate_cells
from edaq_jax.search import sweeps

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _cli  # noqa: E402
from compare_strategies import (  # noqa: E402
    _environment,
    _relative,
    describe_problem,
    write_block,
)

REPO = Path(__file__).resolve().parent.parent
RESULTS_MD = REPO / "docs" / "results.md"
FIGURES = REPO / "docs" / "figures"
START, END = "<!-- sensitivity:start -->", "<!-- sensitivity:end -->"

FULL_ALPHAS = (0.02, 0.05, 0.1, 0.2, 0.4)
FULL_GAMMAS = (0.0, 0.1, 0.5, 0.9)
FULL_WEIGHTS = ((0.5, 0.5), (0.8, 0.2), (0.2, 0.8))
FULL_SEEDS = 32
FULL_GENERATIONS = 100


@dataclasses.dataclass
class SensitivityResult:
    """What ``run_sensitivity`` returns.

    Attributes:
      sweep: the ``SweepResult`` (runs = cells x seeds).
      cells: one dict per cell: alpha, gamma, w_f, w_g, n, median, q25, q75,
        iqr, feasible_fraction.
      stats: the spread and Kruskal-Wallis numbers.
      markdown: the block written between the markers.
      figures: paths written (empty without ``out_dir``).
    """

    sweep: Any
    cells: list[dict[str, Any]]
    stats: dict[str, Any]
    markdown: str
    figures: list[Path]


def _kruskal(groups: Sequence[np.ndarray]) -> dict[str, float | None]:
    from scipy.stats import kruskal

    groups = [g for g in groups if g.size]
    if len(groups) < 2:
        return {"h": None, "p": None}
    try:
        test = kruskal(*groups)
    except ValueError:  # every value identical
        return {"h": 0.0, "p": 1.0}
    return {"h": float(test.statistic), "p": float(test.pvalue)}


def cell_statistics(result: Any) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Per-cell medians and the across-cell / across-seed comparison."""
    table = result.table
    cost = result.best_cost.astype(np.float64)
    cells = []
    groups = []
    for c in np.unique(table.configuration):
        idx = np.flatnonzero(table.configuration == c)
        q25, med, q75 = np.percentile(cost[idx], [25, 50, 75])
        cells.append(
            {
                **{k: float(table.values[k][idx[0]]) for k in ("alpha", "gamma", "w_f", "w_g")},
                "n": int(idx.size),
                "median": float(med),
                "q25": float(q25),
                "q75": float(q75),
                "iqr": float(q75 - q25),
                "feasible_fraction": float(np.mean(result.feasible[idx])),
            }
        )
        groups.append(cost[idx])
    medians = np.array([c["median"] for c in cells])
    iqrs = np.array([c["iqr"] for c in cells])
    m25, m75 = np.percentile(medians, [25, 75])
    stats = {
        "cells": len(cells),
        "seeds_per_cell": cells[0]["n"],
        "median_of_cell_medians": float(np.median(medians)),
        "cell_median_min": float(medians.min()),
        "cell_median_max": float(medians.max()),
        "cell_median_iqr": float(m75 - m25),
        "within_cell_iqr_median": float(np.median(iqrs)),
        "kruskal_cells": _kruskal(groups),
        "best_cell": cells[int(np.argmin(medians))],
        "worst_cell": cells[int(np.argmax(medians))],
        "feasible_fraction": float(np.mean(result.feasible)),
    }
    stats["spread_ratio"] = (
        stats["cell_median_iqr"] / stats["within_cell_iqr_median"]
        if stats["within_cell_iqr_median"] > 0
        else None
    )
    factors = {}
    for name, key in (("alpha", ("alpha",)), ("gamma", ("gamma",)), ("weights", ("w_f", "w_g"))):
        levels = sorted({tuple(float(table.values[k][r]) for k in key) for r in range(len(cost))})
        pooled = []
        per_level = []
        for level in levels:
            sel = np.ones(len(cost), bool)
            for k, v in zip(key, level, strict=True):
                sel &= table.values[k] == v
            pooled.append(cost[sel])
            per_level.append(
                {"level": level, "median": float(np.median(cost[sel])), "n": int(sel.sum())}
            )
        factors[name] = {"levels": per_level, **_kruskal(pooled)}
    stats["factors"] = factors
    return cells, stats


def _g(x: float | None, digits: int = 4) -> str:
    if x is None or not math.isfinite(x):
        return "-"
    return f"{x:.{digits}g}"


def _p(x: float | None) -> str:
    return "-" if x is None else f"{x:.3g}"


def markdown_block(
    cells: Sequence[dict[str, Any]],
    stats: dict[str, Any],
    *,
    problem: str,
    num_generations: int,
    population_size: int,
    command: str,
    seconds: float,
) -> str:
    """The block for docs/results.md: command, setting, spread and tests, every cell."""
    kw = stats["kruskal_cells"]
    lines = [
        "Made by:",
        "",
        "```",
        command,
        "```",
        "",
        f"EDA_Q on the {problem}, {stats['cells']} cells x {stats['seeds_per_cell']} seeds "
        f"(seeds 0..{stats['seeds_per_cell'] - 1} in every cell), population {population_size}, "
        f"{num_generations} generations ({population_size * num_generations:,} evaluations per "
        f"run), num_elites 4, 20 levels, epsilon 1e-3; (w_f, w_g) are EDA_Q's reward weights "
        f"(eq. 15): the cost's weights stay at the paper preset, so every cell minimises the "
        f"same cost. {_environment()}; {seconds:.0f} s wall time.",
        "",
        "| statistic | value |",
        "| --- | ---: |",
        f"| median of the cell medians | {_g(stats['median_of_cell_medians'])} |",
        f"| cell medians: min .. max | {_g(stats['cell_median_min'])} .. "
        f"{_g(stats['cell_median_max'])} |",
        f"| spread across cells: IQR of the cell medians | {_g(stats['cell_median_iqr'])} |",
        f"| spread across seeds: median within-cell IQR | {_g(stats['within_cell_iqr_median'])} |",
        f"| ratio (across cells / across seeds) | {_g(stats['spread_ratio'], 3)} |",
        f"| Kruskal-Wallis over all cells: H, p | {_g(kw['h'])}, {_p(kw['p'])} |",
        f"| feasible fraction (all runs) | {stats['feasible_fraction']:.2f} |",
        "",
        "Each factor with the other two pooled (Kruskal-Wallis across its levels):",
        "",
        "| factor | median best cost per level | H | p |",
        "| --- | --- | ---: | ---: |",
    ]
    for name, f in stats["factors"].items():
        levels = ", ".join(
            f"{'/'.join(f'{v:g}' for v in lv['level'])}: {_g(lv['median'])}" for lv in f["levels"]
        )
        label = "(w_f, w_g)" if name == "weights" else name
        lines.append(f"| {label} | {levels} | {_g(f['h'])} | {_p(f['p'])} |")
    lines += [
        "",
        "Every cell (median and IQR of the final best cost over its seeds):",
        "",
        "| alpha | gamma | w_f | w_g | median | IQR [q25, q75] | feasible |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for c in cells:
        lines.append(
            f"| {c['alpha']:g} | {c['gamma']:g} | {c['w_f']:g} | {c['w_g']:g} | "
            f"{_g(c['median'])} | {_g(c['iqr'])} [{_g(c['q25'])}, {_g(c['q75'])}] | "
            f"{c['feasible_fraction']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def draw_heatmap(out_dir: Path, cells: Sequence[dict[str, Any]]) -> Path:
    """sensitivity_heatmap.png: median final cost over alpha x gamma, a panel per (w_f, w_g)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out_dir.mkdir(parents=True, exist_ok=True)
    pairs = list(dict.fromkeys((c["w_f"], c["w_g"]) for c in cells))
    alphas = sorted({c["alpha"] for c in cells})
    gammas = sorted({c["gamma"] for c in cells})
    medians = np.array([c["median"] for c in cells])
    vmin, vmax = float(np.min(medians)), float(np.max(medians))
    fig = Figure(figsize=(4.4 * len(pairs), 3.8), constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(pairs), squeeze=False)[0]
    for ax, pair in zip(axes, pairs, strict=True):
        grid = np.full((len(gammas), len(alphas)), np.nan)
        for c in cells:
            if (c["w_f"], c["w_g"]) == pair:
                grid[gammas.index(c["gamma"]), alphas.index(c["alpha"])] = c["median"]
        im = ax.imshow(grid, origin="lower", aspect="auto", vmin=vmin, vmax=vmax, cmap="viridis")
        ax.set_xticks(range(len(alphas)), [f"{a:g}" for a in alphas])
        ax.set_yticks(range(len(gammas)), [f"{g:g}" for g in gammas])
        ax.set_xlabel("alpha")
        ax.set_ylabel("gamma")
        ax.set_title(f"(w_f, w_g) = ({pair[0]:g}, {pair[1]:g})")
        annotate_cells(ax, im, grid, "{:.3g}")
    fig.colorbar(im, ax=list(axes), label="median final best cost")
    path = out_dir / "sensitivity_heatmap.png"
    save_figure(fig, path, dpi=120)
    return path


def run_sensitivity(
    num_seeds: int = 4,
    alphas: Sequence[float] = (0.05, 0.1),
    gammas: Sequence[float] = (0.1,),
    weights: Sequence[tuple[float, float]] = ((0.5, 0.5),),
    num_generations: int = 10,
    out_dir: str | Path | None = None,
    *,
    population_size: int = 16,
    problem: Any = None,
    results_md: str | Path | None = None,
    command: str | None = None,
    chunk_size: int | None = None,
    progress: bool = False,
) -> SensitivityResult:
    """EDA_Q over alpha x gamma x (w_f, w_g) with ``num_seeds`` seeds per cell.

    One ``optimize_sweep`` over all cells (seeds 0 .. num_seeds - 1 in each);
    ``chunk_size`` runs per compiled call.

    Args:
      weights: (w_f, w_g) pairs (paired, not crossed).
      out_dir: where the heat map goes (None: no figure).
      results_md: the markdown file whose sensitivity block is replaced
        (None: none is written).
      progress: a bar on stderr over the chunks (compiled calls), and a stage
        line before the heat map; off by default (tests).
    """
    problem = GaitProblem.paper() if problem is None else problem
    strategy = sweeps.make_strategy("edaq", problem, population_size)
    if not weights:
        raise ValueError("weights = (): must hold at least one (w_f, w_g) pair")
    for pair in weights:
        if len(tuple(pair)) != 2:
            raise ValueError(f"weights: {pair!r} is not a (w_f, w_g) pair")
    configurations = [
        {"alpha": a, "gamma": g, "w_f": wf, "w_g": wg}
        for (wf, wg) in weights
        for g in gammas
        for a in alphas
    ]
    if not configurations:
        raise ValueError("alphas and gammas: must each hold at least one value")
    plan = sweeps.plan_sweep(
        strategy, problem, num_seeds, configurations, num_generations, chunk_size
    )
    t0 = time.perf_counter()
    with _cli.bar(plan.num_chunks, "sensitivity", quiet=not progress, unit="chunk") as bar:
        result = plan.run(lambda i, _: bar.update(1))
    seconds = time.perf_counter() - t0
    cells, stats = cell_statistics(result)
    if command is None:
        command = (
            "python -c 'from sensitivity import run_sensitivity; "
            f"run_sensitivity({num_seeds}, {tuple(alphas)}, {tuple(gammas)}, {tuple(weights)}, "
            f"{num_generations})'"
        )
    block = markdown_block(
        cells,
        stats,
        problem=describe_problem(problem)[0].lower() + describe_problem(problem)[1:],
        num_generations=num_generations,
        population_size=population_size,
        command=command,
        seconds=seconds,
    )
    figures = []
    if out_dir is not None:
        _cli.stage(quiet=not progress)(f"sensitivity: drawing the heat map in {out_dir} ...")
        figures = [draw_heatmap(Path(out_dir), cells)]
    if figures and results_md is not None:
        rel = [Path(_relative(f, Path(results_md).parent)) for f in figures]
        block += "\n" + " ".join(f"![{f.stem}]({f.as_posix()})" for f in rel) + "\n"
    if results_md is not None:
        write_block(Path(results_md), START, END, block, "Sensitivity of EDA_Q to its parameters")
    return SensitivityResult(
        sweep=result, cells=cells, stats=stats, markdown=block, figures=figures
    )


def _weights(text: str) -> tuple[tuple[float, float], ...]:
    """argparse type: (w_f, w_g) pairs as ``0.5:0.5,0.8:0.2``."""
    pairs = []
    for item in text.split(","):
        parts = item.split(":")
        try:
            pair = tuple(float(x) for x in parts)
        except ValueError:
            pair = ()
        if len(pair) != 2:
            raise argparse.ArgumentTypeError(
                f"{text!r}; allowed: w_f:w_g pairs separated by commas, e.g. 0.5:0.5,0.8:0.2"
            )
        pairs.append(pair)
    return tuple(pairs)


def build_parser() -> argparse.ArgumentParser:
    p = _cli.parser("sensitivity.py", __doc__.split("\n\n")[0], "docs/results.md")
    p.add_argument("--seeds", type=_cli.positive_int, default=FULL_SEEDS, help="per cell (32)")
    p.add_argument(
        "--alpha",
        type=_cli.float_list,
        default=FULL_ALPHAS,
        help="comma list (0.02,0.05,0.1,0.2,0.4)",
    )
    p.add_argument(
        "--gamma", type=_cli.float_list, default=FULL_GAMMAS, help="comma list (0,0.1,0.5,0.9)"
    )
    p.add_argument(
        "--weights",
        type=_weights,
        default=FULL_WEIGHTS,
        help="(w_f, w_g) pairs, paired not crossed (0.5:0.5,0.8:0.2,0.2:0.8)",
    )
    p.add_argument(
        "--generations", type=_cli.positive_int, default=FULL_GENERATIONS, help="per run (100)"
    )
    p.add_argument("--population-size", type=_cli.positive_int, default=16, help="N (16)")
    p.add_argument(
        "--chunk-size", type=_cli.positive_int, default=480, help="runs per compiled call (480)"
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    out = _cli.check_out(parser, args.out)
    try:
        result = run_sensitivity(
            num_seeds=args.seeds,
            alphas=args.alpha,
            gammas=args.gamma,
            weights=args.weights,
            num_generations=args.generations,
            population_size=args.population_size,
            out_dir=FIGURES if args.update_docs else out,
            results_md=RESULTS_MD if args.update_docs else None,
            command=_cli.command_line("sensitivity.py", argv),
            chunk_size=args.chunk_size,
            progress=not args.quiet,
        )
    except ValueError as exc:
        parser.error(str(exc))
    _cli.write_out(out, "sensitivity", result.markdown, result.figures)
    print(result.markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
