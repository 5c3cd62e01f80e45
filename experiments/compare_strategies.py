"""The paper's comparison at an equal budget: EDA_Q against four baselines.

    python experiments/compare_strategies.py --update-docs

runs EDA_Q, UMDA (the paper's "classic EDA"), random search, the diagonal
Gaussian EDA and CMA-ES (``edaq_jax.strategies.CMAES``) on the paper's gait problem, each with
population 16 for 100 generations (1,600 cost evaluations) over 30 seeds, and,
when ``edaq_jax.search.hybrid`` is present, "edaq+refine" (EDA_Q then gradient
refinement, at the same budget in evaluation equivalents). It prints the
table; ``--update-docs`` writes it between ``<!-- compare:start -->`` and
``<!-- compare:end -->`` in docs/results.md and figures into docs/figures/;
``--out DIR`` writes both into DIR. ``--help`` lists the sizes.

``run_compare`` is the importable entry point (small defaults for tests).
The strategy list is open: ``STRATEGY_RUNNERS`` maps a name to a function
``(problem, seeds, population_size, num_generations) -> StrategyOutcome``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import importlib.util
import math
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from edaq_jax.biped.problem import GaitProblem
from edaq_jax.io.export import save_figure
from edaq_jax.io.plotting import MAX_BANDS, integer_ticks
from edaq_jax.search import sweeps
from edaq_jax.strategies.edaq import DEFAULT_VARIANT

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _cli  # noqa: E402
from _cli import write_block  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
RESULTS_MD = REPO / "docs" / "results.md"
FIGURES = REPO / "docs" / "figures"
START, END = "<!-- compare:start -->", "<!-- compare:end -->"

# EDA_Q is sweeps.make_strategy("edaq"): the library's default reading, named.
LABELS = {
    "edaq": f"EDA_Q ({DEFAULT_VARIANT})",
    "umda": "UMDA (classic EDA)",
    "random": "random search",
    "gaussian": "Gaussian EDA",
    "cmaes": "CMA-ES",
    "edaq+refine": f"EDA_Q ({DEFAULT_VARIANT}) + gradient refine",
}


# Runners ------------------------------------------------------------------------


@dataclasses.dataclass
class StrategyOutcome:
    """One strategy over all seeds.

    Attributes:
      best_cost: (S,) final best cost per seed; feasible: (S,) bool;
      history: (S, G) best cost so far per generation (G the strategy's own
        number of generations; the Fig. 7 statistic reads generations 1 and 10);
      evaluations: per run, in cost-evaluation equivalents;
      note: how the budget was spent, for the table;
      tail_evaluations, tail_history: (T,) and (S, T), best so far after the
        generations (a hybrid's refinement steps), None for plain strategies.
    """

    best_cost: np.ndarray
    feasible: np.ndarray
    history: np.ndarray
    evaluations: float
    note: str = ""
    tail_evaluations: np.ndarray | None = None
    tail_history: np.ndarray | None = None


def _sweep_runner(name: str) -> Callable[..., StrategyOutcome]:
    def run(problem: Any, seeds: Sequence[int], population_size: int, num_generations: int):
        strategy = sweeps.make_strategy(name, problem, population_size)
        result = sweeps.optimize_sweep(strategy, problem, list(seeds), None, num_generations)
        return StrategyOutcome(
            best_cost=result.best_cost.astype(np.float64),
            feasible=result.feasible,
            history=result.history["best_cost"].astype(np.float64),
            evaluations=float(result.evaluations),
        )

    return run


def _hybrid_runner(
    problem: Any, seeds: Sequence[int], population_size: int, num_generations: int
) -> StrategyOutcome:
    """EDA_Q for half the generations, then gradient refinement of its elites.

    The budget, population x generations, is split: EDA_Q gets half the
    generations, ranking the final population costs N evaluations, and the
    rest buys value-and-gradient steps at ``gradient_cost_ratio`` evaluations
    each (XLA operation counts, hybrid.gradient_cost_ratio), shared by the best
    so far and the Nb elites.
    """
    from edaq_jax.search import hybrid

    budget = population_size * num_generations
    eda_generations = max(1, num_generations // 2)
    strategy = sweeps.make_strategy("edaq", problem, population_size)
    starts = strategy.num_elites + 1
    ratio = hybrid.gradient_cost_ratio(problem)
    left = budget - eda_generations * population_size - population_size
    steps = max(0, int(left // (starts * ratio)))
    keys = jax.vmap(jax.random.key)(jnp.asarray(list(seeds), dtype=jnp.uint32))
    out = hybrid.hybrid(
        problem,
        keys,
        strategy,
        None,
        eda_generations,
        refine_steps=steps,
        num_refine=strategy.num_elites,
        ratio=ratio,
    )
    best = np.asarray(out.best_cost, dtype=np.float64)
    summary = sweeps.best_gait_summary(problem, np.asarray(out.best_key_poses))
    history = np.asarray(out.eda.history["best_cost"], dtype=np.float64)
    tail = tail_x = None
    if steps > 0 and "best_cost" in out.refined.history:
        # (S, K, steps): best over the starts, and never above the EDA_Q part.
        refined = np.asarray(out.refined.history["best_cost"], dtype=np.float64)
        tail = np.minimum(np.min(refined, axis=1), history[:, -1:])
        tail_x = (
            eda_generations * population_size
            + population_size
            + ratio * starts * np.arange(1, tail.shape[1] + 1)
        )
    return StrategyOutcome(
        best_cost=best,
        feasible=summary["feasible"] & np.isfinite(best),
        history=history,
        evaluations=float(out.budget.total_equivalents),
        note=(
            f"{eda_generations} EDA_Q generations, {steps} gradient steps x {starts} starts "
            f"(1 gradient = {ratio:.2f} evaluations, XLA operation counts)"
        ),
        tail_evaluations=tail_x,
        tail_history=tail,
    )


STRATEGY_RUNNERS: dict[str, Callable[..., StrategyOutcome]] = {
    name: _sweep_runner(name) for name in ("edaq", "umda", "random", "gaussian", "cmaes")
}


def hybrid_available() -> bool:
    """True when edaq_jax.search.hybrid (with ``hybrid``) is installed beside this script."""
    if importlib.util.find_spec("edaq_jax.search.hybrid") is None:
        return False
    from edaq_jax.search import hybrid

    return hasattr(hybrid, "hybrid") and hasattr(hybrid, "gradient_cost_ratio")


if hybrid_available():
    STRATEGY_RUNNERS["edaq+refine"] = _hybrid_runner

DEFAULT_STRATEGIES = tuple(STRATEGY_RUNNERS)


# Statistics ---------------------------------------------------------------------


@dataclasses.dataclass
class CompareResult:
    """What ``run_compare`` returns.

    Attributes:
      outcomes: strategy -> ``StrategyOutcome``.
      stats: strategy -> dict of the table's numbers.
      markdown: the block written between the markers.
      figures: paths written (empty without ``out_dir``).
    """

    outcomes: dict[str, StrategyOutcome]
    stats: dict[str, dict[str, Any]]
    markdown: str
    figures: list[Path]


def _fig7_ratio(history: np.ndarray) -> np.ndarray:
    """Best at generation 10 over best at generation 1 (the last one if G < 10)."""
    g = min(10, history.shape[1]) - 1
    with np.errstate(invalid="ignore", divide="ignore"):
        return history[:, g] / history[:, 0]


def statistics(outcomes: Mapping[str, StrategyOutcome], reference: str = "edaq") -> dict:
    """Per strategy: medians, IQR, feasible fraction, Fig. 7 ratio, Mann-Whitney vs EDA_Q."""
    from scipy.stats import mannwhitneyu

    stats = {}
    ref = outcomes.get(reference)
    for name, o in outcomes.items():
        q25, med, q75 = np.percentile(o.best_cost, [25, 50, 75])
        entry = {
            "n": int(o.best_cost.size),
            "evaluations": o.evaluations,
            "median": float(med),
            "q25": float(q25),
            "q75": float(q75),
            "iqr": float(q75 - q25),
            "feasible_fraction": float(np.mean(o.feasible)),
            "gen1_median": float(np.median(o.history[:, 0])),
            "gen10_median": float(np.median(o.history[:, min(10, o.history.shape[1]) - 1])),
            "fig7_ratio_median": float(np.median(_fig7_ratio(o.history))),
            "mannwhitney_u": None,
            "mannwhitney_p": None,
            "note": o.note,
        }
        if ref is not None and name != reference:
            test = mannwhitneyu(ref.best_cost, o.best_cost, alternative="less")
            entry["mannwhitney_u"] = float(test.statistic)
            entry["mannwhitney_p"] = float(test.pvalue)
        stats[name] = entry
    return stats


def _environment() -> str:
    try:
        commit = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        commit += " (with uncommitted changes)" if dirty else ""
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    device = jax.devices()[0]
    return (
        f"{datetime.date.today().isoformat()}, commit {commit}, jax {jax.__version__}, "
        f"{device.platform} ({device.device_kind}), {platform.machine()}"
    )


def _g(x: float | None, digits: int = 4) -> str:
    if x is None or not math.isfinite(x):
        return "-"
    return f"{x:.{digits}g}"


def describe_problem(problem: Any) -> str:
    """How the tables name the problem."""
    if isinstance(problem, GaitProblem):
        return "Paper problem (`GaitProblem.paper()`)"
    return f"Problem `{type(problem).__name__}`"


def markdown_table(
    stats: Mapping[str, Mapping[str, Any]],
    *,
    problem: str,
    num_seeds: int,
    population_size: int,
    num_generations: int,
    command: str,
    seconds: float,
) -> str:
    """The block for docs/results.md: command, setting, table, notes."""
    budget = population_size * num_generations
    lines = [
        "Made by:",
        "",
        "```",
        command,
        "```",
        "",
        f"{problem}, budget {budget:,} cost evaluations per run "
        f"(population {population_size} x {num_generations} generations), seeds 0..{num_seeds - 1}"
        f" (`jax.random.key(seed)`); {_environment()}; {seconds:.0f} s wall time.",
        "",
        "| strategy | evaluations | median best cost | IQR [q25, q75] | feasible | "
        "median gen 1 | median gen 10 | Fig. 7 ratio (gen 10 / gen 1) | "
        "Mann-Whitney p (EDA_Q < row) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, s in stats.items():
        p = "-" if s["mannwhitney_p"] is None else f"{s['mannwhitney_p']:.3g}"
        lines.append(
            f"| {LABELS.get(name, name)} | {s['evaluations']:,.0f} | {_g(s['median'])} | "
            f"{_g(s['iqr'])} [{_g(s['q25'])}, {_g(s['q75'])}] | "
            f"{s['feasible_fraction']:.2f} | {_g(s['gen1_median'])} | {_g(s['gen10_median'])} | "
            f"{_g(s['fig7_ratio_median'], 3)} | {p} |"
        )
    lines += [
        "",
        "Best cost: the best of all evaluations of a run (lower is better); IQR over seeds. "
        "Feasible: fraction of seeds whose best gait satisfies every constraint. Fig. 7 ratio: "
        "per seed, best so far after generation 10 over generation 1, then the median (the "
        "paper reports about 1/2). Mann-Whitney: one-sided U test (scipy `mannwhitneyu`, "
        "`alternative='less'`) that EDA_Q's final costs are stochastically smaller than the "
        "row's.",
    ]
    notes = [f"{LABELS.get(n, n)}: {s['note']}." for n, s in stats.items() if s["note"]]
    if "cmaes" in stats:
        notes.append(
            "CMA-ES (`edaq_jax.strategies.CMAES`, Hansen's default weights and rates) "
            "searches the unit box, mean 0.5, initial step 0.25 of each joint's range; "
            "samples are clipped to the joint limits for evaluation, and CMA-ES ranks by "
            "the clipped sample's cost plus its boundary penalty (weight 100, docs/edaq.md "
            "'The peers')."
        )
    if notes:
        lines += [""] + notes
    return "\n".join(lines) + "\n"


def draw_figures(
    out_dir: Path, outcomes: Mapping[str, StrategyOutcome], population_size: int
) -> list[Path]:
    """compare_convergence.png (median, IQR) and compare_final.png (box plots)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out_dir.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(7.5, 4.5), constrained_layout=True)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    bands = len(outcomes) <= MAX_BANDS  # more overlapping bands cannot be told apart
    for name, o in outcomes.items():
        h = np.where(np.isfinite(o.history), o.history, np.nan)
        q25, med, q75 = np.nanpercentile(h, [25, 50, 75], axis=0)
        x = population_size * np.arange(1, h.shape[1] + 1)
        if o.tail_history is not None:  # a hybrid: the refinement steps after the generations
            h = np.concatenate([h, o.tail_history], axis=1)
            x = np.concatenate([x, o.tail_evaluations])
            q25, med, q75 = np.nanpercentile(h, [25, 50, 75], axis=0)
        (line,) = ax.plot(x, med, label=LABELS.get(name, name))
        if bands:
            ax.fill_between(x, q25, q75, color=line.get_color(), alpha=0.2, lw=0)
    ax.set_xlabel("cost evaluations")
    integer_ticks(ax.xaxis)
    what = "median, IQR" if bands else "median; quartiles in the table"
    ax.set_ylabel(f"best cost so far ({what} over seeds)")
    if all(np.all(o.best_cost > 0) for o in outcomes.values()):
        ax.set_yscale("log")
    ax.legend(fontsize=8)
    convergence = out_dir / "compare_convergence.png"
    save_figure(fig, convergence, dpi=120)

    fig = Figure(figsize=(7.5, 4.0), constrained_layout=True)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    ax.boxplot([o.best_cost for o in outcomes.values()])
    ax.set_xticks(
        range(1, len(outcomes) + 1), [LABELS.get(n, n) for n in outcomes], rotation=15, fontsize=8
    )
    ax.set_ylabel("final best cost")
    if all(np.all(o.best_cost > 0) for o in outcomes.values()):
        ax.set_yscale("log")
    final = out_dir / "compare_final.png"
    save_figure(fig, final, dpi=120)
    return [convergence, final]


def run_compare(
    num_seeds: int = 4,
    num_generations: int = 10,
    population_size: int = 16,
    out_dir: str | Path | None = None,
    strategies: Sequence[str] = DEFAULT_STRATEGIES,
    *,
    problem: Any = None,
    results_md: str | Path | None = None,
    command: str | None = None,
    progress: bool = False,
) -> CompareResult:
    """Run every strategy on seeds 0 .. num_seeds - 1 at the same budget.

    Args:
      num_seeds, num_generations, population_size: the setting (full size:
        30, 100, 16).
      out_dir: where the figures go (None: no figures).
      strategies: names in ``STRATEGY_RUNNERS``; "edaq" is the reference of
        the Mann-Whitney tests.
      problem: default ``GaitProblem.paper()``.
      results_md: the markdown file whose compare block is replaced (None:
        none is written).
      command: the command line shown above the table.
      progress: a bar on stderr over the strategies, naming the one running
        (off by default: tests).

    Returns:
      ``CompareResult``.
    """
    unknown = [s for s in strategies if s not in STRATEGY_RUNNERS]
    if unknown or not strategies:
        raise ValueError(
            f"strategies = {tuple(strategies)!r}: must be a non-empty selection of "
            f"{', '.join(STRATEGY_RUNNERS)}"
        )
    for field, value in (
        ("num_seeds", num_seeds),
        ("num_generations", num_generations),
        ("population_size", population_size),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{field} = {value!r}: must be an integer >= 1")
    problem = GaitProblem.paper() if problem is None else problem
    seeds = list(range(num_seeds))
    t0 = time.perf_counter()
    outcomes = {}
    with _cli.bar(len(strategies), "compare", quiet=not progress, unit="strategy") as bar:
        for name in strategies:
            bar.set_postfix_str(name)
            outcomes[name] = STRATEGY_RUNNERS[name](
                problem, seeds, population_size, num_generations
            )
            bar.update(1)
    seconds = time.perf_counter() - t0
    stats = statistics(outcomes)
    if command is None:
        command = (
            f"python -c 'from compare_strategies import run_compare; run_compare({num_seeds}, "
            f"{num_generations}, {population_size})'"
        )
    block = markdown_table(
        stats,
        problem=describe_problem(problem),
        num_seeds=num_seeds,
        population_size=population_size,
        num_generations=num_generations,
        command=command,
        seconds=seconds,
    )
    figures = []
    if out_dir is not None:
        _cli.stage(quiet=not progress)(f"compare: drawing the figures in {out_dir} ...")
        figures = draw_figures(Path(out_dir), outcomes, population_size)
    if figures and results_md is not None:
        rel = [Path(_relative(f, Path(results_md).parent)) for f in figures]
        block += "\n" + " ".join(f"![{f.stem}]({f.as_posix()})" for f in rel) + "\n"
    if results_md is not None:
        write_block(Path(results_md), START, END, block, "EDA_Q against the baselines")
    return CompareResult(outcomes=outcomes, stats=stats, markdown=block, figures=figures)


def _relative(path: Path, base: Path) -> str:
    try:
        return str(path.resolve().relative_to(base.resolve()))
    except ValueError:
        return str(path.resolve())


def build_parser() -> argparse.ArgumentParser:
    p = _cli.parser("compare_strategies.py", __doc__.split("\n\n")[0], "docs/results.md")
    p.add_argument("--seeds", type=_cli.positive_int, default=30, help="seeds 0..N-1 (30)")
    p.add_argument("--generations", type=_cli.positive_int, default=100, help="per run (100)")
    p.add_argument("--population-size", type=_cli.positive_int, default=16, help="N (16)")
    p.add_argument(
        "--strategies",
        default=",".join(DEFAULT_STRATEGIES),
        help=f"comma list of {', '.join(STRATEGY_RUNNERS)} (all)",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    out = _cli.check_out(parser, args.out)
    try:
        result = run_compare(
            num_seeds=args.seeds,
            num_generations=args.generations,
            population_size=args.population_size,
            out_dir=FIGURES if args.update_docs else out,
            strategies=tuple(s.strip() for s in args.strategies.split(",")),
            results_md=RESULTS_MD if args.update_docs else None,
            command=_cli.command_line("compare_strategies.py", argv),
            progress=not args.quiet,
        )
    except ValueError as exc:
        parser.error(str(exc))
    _cli.write_out(out, "compare", result.markdown, result.figures)
    print(result.markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
