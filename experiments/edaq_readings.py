"""The pre-registered comparison of EDA_Q's readings: ``python experiments/edaq_readings.py``.

The protocol (strategies, problems, budgets, seeds, statistics and the rule
that chooses EDAQ's default reading) is written in docs/results.md, section
"EDA_Q readings: the pre-registered comparison"; this script carries it out.
Each (problem, budget, strategy) cell runs all seeds in one jitted call
(``jax.vmap`` of the fused run over the seed keys). Results go to
``--out`` (readings.json, readings.csv); ``--update-docs`` also rewrites the
block between ``<!-- readings:start -->`` and ``<!-- readings:end -->`` of
docs/results.md.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import _cli  # noqa: E402
from compare_strategies import _environment, _g, write_block  # noqa: E402

import edaq_jax as e  # noqa: E402
from edaq_jax.cli.common import (
    OneLineParser,  # noqa: E402
    integer,  # noqa: E402
)
from edaq_jax.io.export import write_text_atomic  # noqa: E402
from edaq_jax.search.fused import init_run, step  # noqa: E402
from edaq_jax.strategies.synthetic import SYNTHETIC_PROBLEMS, SyntheticProblem, grid_optimum  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
RESULTS_MD = REPO / "docs" / "results.md"
START, END = "<!-- readings:start -->", "<!-- readings:end -->"
READING_NAMES = ("literal", "ranked", "conditional", "pooled", "pooled-fitness")
CONTROLS = ("independent", "umda")
STRATEGIES = READING_NAMES + CONTROLS
PROBLEMS = ("gait", *SYNTHETIC_PROBLEMS)
# name -> (population, elites, generations)
BUDGETS = {"paper": (16, 4, 100), "large": (1024, 64, 200)}
ALPHA = 0.05  # significance level of the decision rule (after Holm)


def make_problem(name: str) -> Any:
    """``"gait"`` (the paper's problem) or a synthetic problem by name."""
    if name == "gait":
        return e.GaitProblem.paper()
    return SyntheticProblem(name)


def make_strategy(name: str, problem: Any, n: int, nb: int, nd: int = 20) -> Any:
    if name == "umda":
        return e.UMDA.from_problem(problem, n, nb, nd)
    return e.EDAQ.from_problem(problem, n, nb, nd, variant=name)


def run_cell(strategy: Any, problem: Any, seeds: Sequence[int], generations: int) -> dict:
    """All seeds of one cell in one compiled call: histories (S, G) and timing."""
    params = strategy.default_params()

    def one(key: jax.Array) -> dict:
        carry = init_run(strategy, problem, key, params)

        def body(c, _):
            return step(strategy, problem, c, params)

        _, hist = jax.lax.scan(body, carry, None, length=generations)
        return {k: hist[k] for k in ("best_cost", "entropy")}

    keys = jnp.stack([jax.random.key(int(s)) for s in seeds])
    t0 = time.perf_counter()
    compiled = jax.jit(jax.vmap(one)).lower(keys).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(keys))
    run_s = time.perf_counter() - t0
    return {
        "best_cost": np.asarray(out["best_cost"], dtype=np.float64),
        "entropy": np.asarray(out["entropy"], dtype=np.float64),
        "compile_s": compile_s,
        "s_per_generation": run_s / (len(seeds) * generations),
    }


def _holm(pvalues: dict) -> dict:
    """Holm step-down adjusted p-values of a family {name: p}."""
    names = sorted(pvalues, key=lambda k: pvalues[k])
    m, running, out = len(names), 0.0, {}
    for rank, name in enumerate(names):
        running = max(running, min(1.0, (m - rank) * pvalues[name]))
        out[name] = running
    return out


def statistics(cells: dict) -> dict:
    """Medians, IQRs, Mann-Whitney p (vs UMDA, both sides, Holm) per cell."""
    from scipy.stats import mannwhitneyu

    rows, less, greater = {}, {}, {}
    for (problem, budget, strategy), cell in cells.items():
        final = cell["best_cost"][:, -1]
        q25, med, q75 = np.percentile(final, [25, 50, 75])
        row = {
            "problem": problem,
            "budget": budget,
            "strategy": strategy,
            "median": float(med),
            "q25": float(q25),
            "q75": float(q75),
            "entropy_final_median": float(np.median(cell["entropy"][:, -1])),
            "s_per_generation": cell["s_per_generation"],
            "compile_s": cell["compile_s"],
        }
        if cell["best_cost"].shape[1] >= 10:
            ratio = cell["best_cost"][:, 9] / cell["best_cost"][:, 0]
            row["fig7_ratio"] = float(np.median(ratio))
        rows[(problem, budget, strategy)] = row
        umda = cells.get((problem, budget, "umda"))
        if strategy != "umda" and umda is not None:
            ref = umda["best_cost"][:, -1]
            key = (problem, budget, strategy)
            less[key] = float(mannwhitneyu(final, ref, alternative="less").pvalue)
            greater[key] = float(mannwhitneyu(final, ref, alternative="greater").pvalue)
    less_h, greater_h = _holm(less), _holm(greater)
    for key in less:
        rows[key].update(
            p_less=less[key],
            p_less_holm=less_h[key],
            p_greater=greater[key],
            p_greater_holm=greater_h[key],
        )
    return rows


def choose_default(rows: dict) -> tuple[str, dict]:
    """The protocol's decision rule; returns the winner and each reading's score."""
    ratio = {
        name: rows.get(("gait", "paper", name), {}).get("fig7_ratio", math.inf)
        for name in READING_NAMES
    }
    eligible = [n for n in READING_NAMES if ratio[n] <= 0.5] or list(READING_NAMES)
    score = {}
    for name in eligible:
        wins = sum(1 for k, r in rows.items() if k[2] == name and r.get("p_less_holm", 1) < ALPHA)
        losses = sum(
            1 for k, r in rows.items() if k[2] == name and r.get("p_greater_holm", 1) < ALPHA
        )
        score[name] = {"wins": wins, "losses": losses, "score": wins - losses}
    tiebreak = {n: rows.get(("gait", "large", n), {}).get("median", math.inf) for n in eligible}
    winner = max(eligible, key=lambda n: (score[n]["score"], -tiebreak[n]))
    return winner, score


def markdown(rows: dict, winner: str, score: dict, command: str, seconds: float, seeds) -> str:
    lines = [
        "Made by:",
        "",
        "```",
        command,
        "```",
        "",
        f"Seeds {seeds[0]}..{seeds[-1]} ({len(seeds)}); {_environment()}; "
        f"{seconds:.0f} s wall time. Final best cost: median and [q25, q75] over seeds. "
        "p < UMDA / p > UMDA: one-sided Mann-Whitney U against UMDA in the same cell, "
        "Holm-corrected across every comparison of the table (each side its own family). "
        "Entropy: median final mean marginal entropy (nats; uniform = 3.00). "
        "ms/gen: wall time of the vmapped seeds over seeds x generations.",
        "",
        "| problem | budget | strategy | median best | [q25, q75] | p < UMDA | p > UMDA | "
        "entropy | ms/gen |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for (problem, budget, strategy), r in rows.items():
        pl = "-" if "p_less_holm" not in r else f"{r['p_less_holm']:.2g}"
        pg = "-" if "p_greater_holm" not in r else f"{r['p_greater_holm']:.2g}"
        lines.append(
            f"| {problem} | {budget} | {strategy} | {_g(r['median'])} | "
            f"[{_g(r['q25'])}, {_g(r['q75'])}] | {pl} | {pg} | "
            f"{r['entropy_final_median']:.2f} | {1e3 * r['s_per_generation']:.3g} |"
        )
    fig7 = [
        f"{n} {_g(rows[('gait', 'paper', n)].get('fig7_ratio'), 3)}"
        for n in STRATEGIES
        if ("gait", "paper", n) in rows
    ]
    lines += [
        "",
        "Fig. 7 ratio on the gait at 16 x 100 (median gen 10 / gen 1): " + ", ".join(fig7),
    ]
    scores = ", ".join(
        f"{n} {s['score']:+d} ({s['wins']} wins, {s['losses']} losses)" for n, s in score.items()
    )
    lines += ["", f"Decision rule scores: {scores}. Default chosen by the rule: `{winner}`."]
    return "\n".join(lines) + "\n"


def run_readings(
    seeds: Sequence[int] = (0, 1, 2),
    budgets: Sequence[str] = ("paper",),
    problems: Sequence[str] = ("chain-shift",),
    strategies: Sequence[str] = STRATEGIES,
    out: Path | None = None,
    update_docs: Path | None = None,
    command: str = "python experiments/edaq_readings.py",
    log=_cli.echo,
    progress: bool = False,
) -> dict:
    """Run the cells, compute the statistics, write outputs; small defaults for tests.

    ``log`` gets a line per cell on stdout (``print``'s text, clear of the bar);
    ``progress``: a bar on stderr over the cells, naming the one running (off
    by default: tests)."""
    seeds = [int(s) for s in seeds]
    t0 = time.perf_counter()
    cells = {}
    total = len(problems) * len(budgets) * len(strategies)
    bar = _cli.bar(total, "edaq_readings", quiet=not progress, unit="cell")
    for problem_name in problems:
        problem = make_problem(problem_name)
        for budget in budgets:
            n, nb, g = BUDGETS[budget]
            for name in strategies:
                bar.set_postfix_str(f"{problem_name} {budget} {name}")
                cell = run_cell(make_strategy(name, problem, n, nb), problem, seeds, g)
                cells[(problem_name, budget, name)] = cell
                log(
                    f"{problem_name:20s} {budget:6s} {name:15s} median "
                    f"{np.median(cell['best_cost'][:, -1]):.4g} "
                    f"(compile {cell['compile_s']:.1f} s)"
                )
                bar.update(1)
    bar.close()
    rows = statistics(cells)
    winner, score = choose_default(rows)
    seconds = time.perf_counter() - t0
    optimum = {p: grid_optimum(p) for p in problems if p != "gait"}
    result = {
        "rows": list(rows.values()),
        "winner": winner,
        "scores": score,
        "grid_optimum": optimum,
        "seeds": seeds,
        "seconds": seconds,
        "command": command,
    }
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out / "readings.json", json.dumps(result, indent=1))
        _cli.write_rows_csv(out / "readings.csv", list(rows.values()))
    if update_docs is not None:
        block = markdown(rows, winner, score, command, seconds, seeds)
        write_block(Path(update_docs), START, END, block, "EDA_Q readings: results")
    return result


def _list(allowed: Sequence[str]):
    def parse(text: str) -> list[str]:
        items = [t.strip() for t in text.split(",") if t.strip()]
        bad = [t for t in items if t not in allowed]
        if not items or bad:
            raise argparse.ArgumentTypeError(
                f"{text!r}; allowed: comma-separated names from {', '.join(allowed)}"
            )
        return items

    return parse


def main(argv: Sequence[str] | None = None) -> int:
    parser = OneLineParser(
        prog="edaq_readings.py",
        description="Run the pre-registered comparison of EDA_Q readings (docs/results.md).",
    )
    _cli.add_version(parser)
    _cli.add_quiet(parser)
    parser.add_argument("--seeds", type=integer, default=30, help="seeds 0..N-1 (default 30)")
    parser.add_argument(
        "--budgets",
        type=_list(tuple(BUDGETS)),
        default=list(BUDGETS),
        help="paper (16 x 100) and/or large (1024 x 200); default both",
    )
    parser.add_argument(
        "--problems",
        type=_list(PROBLEMS),
        default=list(PROBLEMS),
        help="gait and/or synthetic problem names; default all",
    )
    parser.add_argument(
        "--strategies",
        type=_list(STRATEGIES),
        default=list(STRATEGIES),
        help="readings and controls; default all",
    )
    parser.add_argument(
        "--out", type=Path, default=Path("runs/edaq_readings"), help="output folder"
    )
    parser.add_argument(
        "--update-docs", action="store_true", help="rewrite the block in docs/results.md"
    )
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds: {args.seeds}; allowed: an integer >= 1")
    command = "python experiments/edaq_readings.py " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    result = run_readings(
        seeds=range(args.seeds),
        budgets=args.budgets,
        problems=args.problems,
        strategies=args.strategies,
        out=args.out,
        update_docs=RESULTS_MD if args.update_docs else None,
        command=command.strip(),
        progress=not args.quiet,
    )
    print(f"default reading by the protocol's rule: {result['winner']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
