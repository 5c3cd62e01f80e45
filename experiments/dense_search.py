"""Searches that find dense-feasible gaits themselves (issue 28, deliverable 3).

    python experiments/dense_search.py --update-docs

runs CMA-ES, EDA_Q (``pooled``), the continuous EDA_Q (``edaq_chain``) and
UMDA on the gait at 1024 x 200 under four constraint handlings (arms):

- ``paper-penalty``: ``GaitProblem.paper()``, penalty selection (today);
- ``paper-ff``: the same cost, feasibility-first selection (Deb 2000);
- ``dense-penalty``: ``GaitProblem.dense()`` (the cost on the dense check's
  grid, 200 samples per step), penalty selection;
- ``dense-ff``: the dense cost, feasibility-first selection;

and reports, per strategy and arm, the share of seeds whose search best
passes the dense check before any refine or polish, and the median [IQR] of
the search best's paper cost (``GaitProblem.paper().cost``, so the four arms
are compared on one scale). The block between ``<!-- dense-search:start -->``
and ``<!-- dense-search:end -->`` in docs/results.md (section "Dense-feasible
searches") is written by ``--update-docs``; ``--out DIR`` writes
dense_search.json, dense_search.csv, dense_search.md and the finished cells
(an interrupted run resumes from them); without either it prints the block.

``run_dense_search`` is the importable entry point (small defaults for tests).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import edaq_jax as e

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _cli  # noqa: E402
from compare_strategies import write_block  # noqa: E402
from peer_comparison import SEED_KEY, _load_cell, _save_cell, make_strategy, run_cell  # noqa: E402

RESULTS_MD = _cli.DOCS / "results.md"
START, END = "<!-- dense-search:start -->", "<!-- dense-search:end -->"
PROTOCOL_SEEDS = 30  # jax.random.split(jax.random.key(SEED_KEY), 30): the protocol's keys

# strategy name -> the name peer_comparison.make_strategy builds (its protocol's
# sizes: EDAs Nb = N / 4 and 20 levels, the peers their own defaults).
STRATEGIES = {"cmaes": "cmaes", "edaq": "edaq:pooled", "edaq_chain": "edaq_chain", "umda": "umda"}
# arm -> (the cost the search is told, selection's constraint handling)
ARMS = {
    "paper-penalty": ("paper", "penalty"),
    "paper-ff": ("paper", "feasibility_first"),
    "dense-penalty": ("dense", "penalty"),
    "dense-ff": ("dense", "feasibility_first"),
}


def make_problem(cost: str) -> e.GaitProblem:
    """``GaitProblem.paper()`` or ``GaitProblem.dense()``."""
    return e.GaitProblem.dense() if cost == "dense" else e.GaitProblem.paper()


def judge(best_key_poses: np.ndarray) -> tuple[np.ndarray, list[bool]]:
    """(paper cost (S,), dense-feasible per seed) of the seeds' search bests."""
    paper = e.GaitProblem.paper()
    x = jnp.asarray(best_key_poses)
    cost = np.asarray(paper.population_cost(x), dtype=np.float64)
    feasible = [bool(paper.evaluate(g).dense_feasible) for g in x]
    return cost, feasible


def summarise(strategy: str, arm: str, cell: dict) -> dict:
    q25, med, q75 = np.percentile(cell["paper_cost"], [25, 50, 75])
    return {
        "strategy": strategy,
        "arm": arm,
        "seeds": int(len(cell["paper_cost"])),
        "dense_feasible": int(sum(cell["dense_feasible"])),
        "median": float(med),
        "q25": float(q25),
        "q75": float(q75),
        "s_per_generation": float(cell["s_per_generation"]),
        "compile_s": float(cell["compile_s"]),
    }


def markdown(rows: Sequence[dict], command: str, seconds: float, load: str, size: str) -> str:
    lines = [
        f"Made by `{command}` ({seconds:.0f} s; load average {load}; {size}). dense: "
        "seeds whose search best passes the dense check before any refine or polish; "
        "paper cost: `GaitProblem.paper().cost` of the search best, median [IQR]; s / gen: "
        "wall time per generation of all seeds vmapped, compile excluded.",
        "",
        "| strategy | arm | dense | paper cost median [IQR] | s / gen |",
        "| --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['strategy']} | {r['arm']} | {r['dense_feasible']} / {r['seeds']} | "
            f"{r['median']:.4g} [{r['q25']:.4g}, {r['q75']:.4g}] | "
            f"{r['s_per_generation']:.3g} |"
        )
    return "\n".join(lines) + "\n"


def run_dense_search(
    seeds: int = 2,
    dense_seeds: int | None = None,
    population_size: int = 8,
    generations: int = 2,
    strategies: Sequence[str] = ("cmaes",),
    arms: Sequence[str] = tuple(ARMS),
    out: Path | None = None,
    update_docs: Path | None = None,
    command: str = "python experiments/dense_search.py",
    log: Callable[[str], None] = _cli.echo,
    progress: bool = False,
) -> dict:
    """Run every (strategy, arm) cell, judge the search bests and write the outputs.

    The keys are the first ``seeds`` of ``jax.random.split(jax.random.key(2028),
    30)`` (more split off the same key when ``seeds`` > 30), the keys of
    docs/results.md's "EDA_Q against CMA-ES"; the dense-cost arms take the
    first ``dense_seeds`` of them (default ``seeds``: the dense cost costs
    about 20 times the paper cost per gait). With ``out``, each cell is stored
    under ``out/cells/`` as it finishes and a later call with the same ``out``
    takes it from there. ``log`` gets a line per cell on stdout (``print``'s text,
    clear of the bar); ``progress``: a bar on stderr over the cells, naming the
    one running (off by default: tests).
    """
    dense_seeds = seeds if dense_seeds is None else min(dense_seeds, seeds)
    all_keys = jax.random.split(jax.random.key(SEED_KEY), max(seeds, PROTOCOL_SEEDS))
    store = None if out is None else Path(out) / "cells"
    n, g = population_size, generations
    t0 = time.perf_counter()
    rows = []
    bar = _cli.bar(len(arms) * len(strategies), "dense_search", quiet=not progress, unit="cell")
    for arm in arms:
        cost, handling = ARMS[arm]
        problem = make_problem(cost)
        arm_seeds = dense_seeds if cost == "dense" else seeds
        keys = all_keys[:arm_seeds]
        for name in strategies:
            stem = f"{name}__{arm}__{n}x{g}__{arm_seeds}seeds"
            path = None if store is None else store / f"{stem}.npz"
            cell = None if path is None else _load_cell(path)
            bar.set_postfix_str(f"{name} {arm}")
            if cell is None:
                strategy = make_strategy(STRATEGIES[name], problem, n)
                strategy = dataclasses.replace(strategy, constraint_handling=handling)
                cell = run_cell(strategy, problem, keys, g)
                cell["paper_cost"], cell["dense_feasible"] = judge(cell["best_key_poses"])
                if path is not None:
                    _save_cell(path, cell)
            row = summarise(name, arm, cell)
            rows.append(row)
            log(
                f"{name:10s} {arm:13s} {n}x{g}: dense {row['dense_feasible']}/{arm_seeds}, paper "
                f"cost {row['median']:.4g}, {row['s_per_generation']:.3g} s/gen "
                f"(compile {row['compile_s']:.0f} s)"
            )
            bar.update(1)
    bar.close()
    seconds = time.perf_counter() - t0
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    size = f"{n} x {g}, {seeds} seeds"
    if dense_seeds < seeds:
        size += f", the dense-cost arms on the first {dense_seeds}"
    block = markdown(rows, command, seconds, load, size)
    result = {
        "rows": rows,
        "seeds": seeds,
        "dense_seeds": dense_seeds,
        "population_size": n,
        "generations": g,
        "seconds": seconds,
        "command": command,
        "load_average": load,
    }
    if out is not None:
        _cli.write_table_outputs(out, "dense_search", result, rows, block)
    if update_docs is not None:
        write_block(Path(update_docs), START, END, block, "Dense-feasible searches: results")
    if out is None and update_docs is None:
        log(block)
    return result


def build_parser() -> argparse.ArgumentParser:
    p = _cli.parser(
        "dense_search.py",
        "Share of seeds whose search best is dense-feasible, per strategy and "
        "constraint handling (docs/results.md, 'Dense-feasible searches').",
        "docs/results.md",
    )
    p.add_argument("--seeds", type=_cli.positive_int, default=30, help="seeds (default 30)")
    p.add_argument(
        "--dense-seeds",
        type=_cli.positive_int,
        default=None,
        help="seeds of the dense-cost arms, the first of --seeds' keys (default: --seeds)",
    )
    p.add_argument(
        "--population-size", type=_cli.positive_int, default=1024, help="N (default 1024)"
    )
    p.add_argument(
        "--generations", type=_cli.positive_int, default=200, help="generations (default 200)"
    )
    p.add_argument(
        "--strategies",
        type=_cli.name_list("strategies", tuple(STRATEGIES)),
        default=list(STRATEGIES),
        help=f"comma list from {', '.join(STRATEGIES)} (default all)",
    )
    p.add_argument(
        "--arms",
        type=_cli.name_list("arms", tuple(ARMS)),
        default=list(ARMS),
        help=f"comma list from {', '.join(ARMS)} (default all)",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    if args.population_size < 2:
        p.error(f"--population-size = {args.population_size}: must be >= 2")
    out = _cli.check_out(p, args.out)
    run_dense_search(
        seeds=args.seeds,
        dense_seeds=args.dense_seeds,
        population_size=args.population_size,
        generations=args.generations,
        strategies=args.strategies,
        arms=args.arms,
        out=out,
        update_docs=RESULTS_MD if args.update_docs else None,
        command=_cli.command_line("dense_search.py", sys.argv[1:] if argv is None else argv),
        progress=not args.quiet,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
