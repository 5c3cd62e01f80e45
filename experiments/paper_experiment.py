"""The paper's experiment over many seeds: ``python experiments/paper_experiment.py``.

EDA_Q with the paper preset (population 16, 4 elites, 20 levels,
alpha = gamma = 0.1, w_f = w_g = 0.5, 100 generations) and the classic EDA
(UMDA) at the same budget, over ``num_seeds`` seeds.  Reports the median
best-so-far cost at generations 1, 10 and 100 beside the paper's claim
(Fig. 7: the objective halves within the first 10 iterations and converges
by 100) and prints a markdown table; ``--update-docs`` writes it into
docs/edaq.md between the markers ``<!-- paper:start -->`` and
``<!-- paper:end -->`` with the command that made it; ``--out DIR`` writes
it to DIR/paper.md.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import jax
import numpy as np

import edaq_jax as e

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOC = os.path.join(ROOT, "docs", "edaq.md")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _cli  # noqa: E402


def run_paper_experiment(
    num_seeds: int = 3, num_generations: int = 100, progress: bool = False
) -> dict:
    """Best-so-far histories of EDA_Q and UMDA, (seeds, G) each, plus feasibility.

    ``progress``: a bar on stderr over the runs (strategies x seeds), naming the
    one running (off by default)."""
    problem = e.GaitProblem.paper()
    out = {}
    # The paper's experiment: EDA_Q as the paper's text reads (the "literal"
    # reading, docs/edaq.md) against UMDA.
    strategies = {
        "EDA_Q (literal)": e.EDAQ.from_problem(problem, variant="literal"),
        "UMDA": e.UMDA.from_problem(problem),
    }
    bar = _cli.bar(len(strategies) * num_seeds, "paper_experiment", quiet=not progress, unit="run")
    for name, strategy in strategies.items():
        hist, feasible = [], []
        for seed in range(num_seeds):
            bar.set_postfix_str(f"{name}, seed {seed}")
            r = e.optimize(strategy, problem, jax.random.key(seed), None, num_generations)
            hist.append(np.asarray(r.history["best_cost"], dtype=np.float64))
            feasible.append(bool(r.report.feasible))
            bar.update(1)
        out[name] = {"best_cost": np.stack(hist), "feasible": np.asarray(feasible)}
    bar.close()
    return out


def summary_table(results: dict) -> str:
    """Markdown: median (IQR) best cost at generations 1, 10 and last, per strategy."""
    num_gen = next(iter(results.values()))["best_cost"].shape[1]
    gens = [g for g in (1, 10, num_gen) if g <= num_gen]
    head = "| strategy | seeds | " + " | ".join(f"best at gen {g}" for g in gens)
    head += " | gen 10 / gen 1 | feasible |"
    lines = [head, "|" + "---|" * (len(gens) + 4)]
    for name, r in results.items():
        h = r["best_cost"]
        cells = []
        for g in gens:
            col = h[:, g - 1]
            q1, med, q3 = np.percentile(col, [25, 50, 75])
            cells.append(f"{med:.4g} ({q1:.4g}-{q3:.4g})")
        ratio = np.median(h[:, min(9, num_gen - 1)] / h[:, 0])
        lines.append(
            f"| {name} | {h.shape[0]} | "
            + " | ".join(cells)
            + f" | {ratio:.3f} | {r['feasible'].mean():.0%} |"
        )
    return "\n".join(lines) + "\n"


def write_block(path: str, marker: str, text: str) -> None:
    """Replace the block between ``<!-- marker:start -->`` and ``<!-- marker:end -->``."""
    from compare_strategies import write_block as write_marked  # experiments/, beside this file

    start, end = f"<!-- {marker}:start -->", f"<!-- {marker}:end -->"
    write_marked(Path(path), start, end, text, "Results on the paper experiment")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _cli.parser("paper_experiment.py", __doc__.split("\n\n")[0], "docs/edaq.md")
    parser.add_argument("--seeds", type=_cli.positive_int, default=20, help="seeds 0..N-1 (20)")
    parser.add_argument("--generations", type=_cli.positive_int, default=100, help="per run (100)")
    args = parser.parse_args(argv)
    out = _cli.check_out(parser, args.out)
    results = run_paper_experiment(args.seeds, args.generations, progress=not args.quiet)
    table = summary_table(results)
    block = f"Made by `{_cli.command_line('paper_experiment.py', argv)}`:\n\n{table}"
    if args.update_docs:
        write_block(DOC, "paper", block)
    _cli.write_out(out, "paper", block, [])
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
