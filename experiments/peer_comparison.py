"""EDA_Q against CMA-ES: the pre-registered comparison of issue 28.

    python experiments/peer_comparison.py --update-docs

runs every EDA_Q reading, the continuous EDA_Q (``edaq_chain``), CMA-ES,
SNES and UMDA on the gait and the synthetic problems at the protocol's
budgets, 30 seeds a cell, and writes the table between
``<!-- peers:start -->`` and ``<!-- peers:end -->`` in docs/results.md
(section "EDA_Q against CMA-ES"; the protocol is written there, above the
block). ``--out DIR`` writes peers.json, peers.csv and peers.md into DIR;
without either it prints the block. ``--help`` lists the sizes.

The full run does not fit one session of a 2-core machine, so it resumes:
every finished cell is kept in ``DIR/cells/``, and ``--stored-only --out DIR``
reports the cells stored there without running the rest.  Its block lists
the cells not run yet, reports B3 only where all four splits have run (the
best split is a choice among them), and Holm-corrects over the protocol's
whole family (8 problems x 3 budgets), a test not yet run counting as p = 1,
so a partial report is never less conservative than the full one.

``run_comparison`` is the importable entry point (small defaults for tests).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import edaq_jax as e
from edaq_jax.search.fused import init_run, run_generations
from edaq_jax.strategies import CMAES, SNES, UMDA, EDAQChain
from edaq_jax.strategies.edaq import READINGS
from edaq_jax.strategies.synthetic import COUPLED_PROBLEMS, SYNTHETIC_PROBLEMS, SyntheticProblem

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _cli  # noqa: E402
from compare_strategies import write_block  # noqa: E402
from edaq_readings import _holm  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
RESULTS_MD = REPO / "docs" / "results.md"
START, END = "<!-- peers:start -->", "<!-- peers:end -->"

PROBLEMS = ("gait", *SYNTHETIC_PROBLEMS, *COUPLED_PROBLEMS)
READING_NAMES = tuple(f"edaq:{r}" for r in READINGS)
STRATEGIES = (*READING_NAMES, "edaq_chain", "cmaes", "snes", "umda")
EDAQ_FORMS = (*READING_NAMES, "edaq_chain")
REFERENCE = "cmaes"
# The protocol's budgets: (population, generations) splits; B3 keeps, per
# strategy and problem, the split with the lowest median.
BUDGETS: dict[str, tuple[tuple[int, int], ...]] = {
    "B1": ((16, 100),),
    "B2": ((1024, 200),),
    "B3": ((64, 3200), (256, 800), (1024, 200), (4096, 50)),
}
SEED_KEY = 2028  # jax.random.split(jax.random.key(2028), seeds)


def make_problem(name: str) -> Any:
    """The gait (the paper preset's cost) or a synthetic problem."""
    return e.GaitProblem.paper() if name == "gait" else SyntheticProblem(name)


def make_strategy(name: str, problem: Any, n: int) -> Any:
    """A strategy of the protocol at population ``n`` (EDAs: Nb = n / 4, 20 levels)."""
    nb = max(1, n // 4)
    if name.startswith("edaq:"):
        return e.EDAQ.from_problem(problem, n, nb, 20, variant=name.partition(":")[2])
    if name == "umda":
        return UMDA.from_problem(problem, n, nb, 20)
    if name == "edaq_chain":
        return EDAQChain.from_problem(problem, n)
    if name == "cmaes":
        return CMAES.from_problem(problem, n)
    if name == "snes":
        return SNES.from_problem(problem, n)
    raise ValueError(f"strategy = {name!r}: must be one of {', '.join(STRATEGIES)}")


def run_cell(strategy: Any, problem: Any, keys: jax.Array, generations: int) -> dict:
    """Every seed of one cell in one compiled call: best costs, best gaits, timing."""
    params = strategy.default_params()

    def one(key: jax.Array) -> tuple[jax.Array, jax.Array]:
        carry = init_run(strategy, problem, key, params)
        carry, _ = run_generations(strategy, problem, carry, params, generations)
        return carry.state.best_cost, carry.state.best_key_poses

    t0 = time.perf_counter()
    compiled = jax.jit(jax.vmap(one)).lower(keys).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    cost, best = jax.block_until_ready(compiled(keys))
    run_s = time.perf_counter() - t0
    return {
        "best_cost": np.asarray(cost, dtype=np.float64),
        "best_key_poses": np.asarray(best),
        "compile_s": compile_s,
        "s_per_generation": run_s / generations,
    }


def dense_feasible(problem: Any, best_key_poses: np.ndarray) -> list[bool]:
    """Whether each seed's search best passes the gait's dense check."""
    return [bool(problem.evaluate(jnp.asarray(x)).dense_feasible) for x in best_key_poses]


def summarise(cell: Mapping[str, Any]) -> dict:
    q25, med, q75 = np.percentile(cell["best_cost"], [25, 50, 75])
    row = {"median": float(med), "q25": float(q25), "q75": float(q75)}
    row["s_per_generation"] = cell["s_per_generation"]
    if "dense_feasible" in cell:
        row["dense_feasible"] = int(sum(cell["dense_feasible"]))
    return row


def statistics(cells: Mapping[tuple, Mapping[str, Any]], family: int = 0) -> dict:
    """Rows per (problem, budget, strategy) at each budget's chosen split, the
    best EDA_Q form (lowest gait median at B2) and its Holm-corrected tests.

    ``family``: the size of the Holm family; tests not among ``cells`` (a
    partial report) count as p = 1, which only raises the corrected p-values."""
    from scipy.stats import mannwhitneyu

    chosen: dict[tuple, tuple] = {}
    for problem, budget, strategy, split in cells:
        key = (problem, budget, strategy)
        median = np.median(cells[(problem, budget, strategy, split)]["best_cost"])
        if key not in chosen or median < np.median(cells[(*key, chosen[key])]["best_cost"]):
            chosen[key] = split
    rows = {}
    for key, split in chosen.items():
        row = summarise(cells[(*key, split)])
        row.update(problem=key[0], budget=key[1], strategy=key[2], split=f"{split[0]}x{split[1]}")
        rows[key] = row
    forms = [
        r
        for r in rows.values()
        if r["problem"] == "gait" and r["budget"] == "B2" and r["strategy"] in EDAQ_FORMS
    ] or [r for r in rows.values() if r["strategy"] in EDAQ_FORMS]
    best_form = min(forms, key=lambda r: r["median"])["strategy"] if forms else None
    raw = {}
    for (problem, budget, strategy), split in chosen.items():
        ref = chosen.get((problem, budget, REFERENCE))
        if strategy == REFERENCE or ref is None:
            continue
        mine = cells[(problem, budget, strategy, split)]["best_cost"]
        theirs = cells[(problem, budget, REFERENCE, ref)]["best_cost"]
        p = float(mannwhitneyu(mine, theirs, alternative="less").pvalue)
        rows[(problem, budget, strategy)]["p_less_than_cmaes"] = p
        if strategy == best_form:
            raw[(problem, budget)] = p
    padded = {**{("not run", i): 1.0 for i in range(family - len(raw))}, **raw}
    for (problem, budget), p in _holm(padded).items():
        if (problem, budget, best_form) in rows:
            rows[(problem, budget, best_form)]["p_holm"] = p
    return {"rows": rows, "best_form": best_form}


def markdown(
    stats: Mapping[str, Any],
    command: str,
    seconds: float,
    load: str,
    stored: int = 0,
    missing: Sequence[tuple[str, str, int, int]] = (),
) -> str:
    rows = stats["rows"]
    earlier = (
        f"; {stored} of its cells taken from earlier runs stored in its --out, whose "
        "compute time this does not count"
        if stored
        else ""
    )
    lines = [
        f"Made by `{command}` ({seconds:.0f} s{earlier}; load average {load}). Best cost median "
        "[IQR] at each budget's chosen split; `p` is the one-sided Mann-Whitney p that the "
        f"row is below CMA-ES (Holm-corrected for the best EDA_Q form, "
        f"`{stats['best_form']}`, marked *); dense: seeds whose search best passes the "
        "dense check (gait only).",
        "",
        "| problem | budget | strategy | split | median [IQR] | p vs CMA-ES | dense | s / gen |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    if missing:
        lines[0] += (
            f" A partial report (`--stored-only`; cells not run yet: {len(missing)}, listed "
            "below), so B3 is reported only where all its splits have run, and the Holm correction "
            "counts each test not yet run as p = 1."
        )
    for key in sorted(rows, key=lambda k: (PROBLEMS.index(k[0]), k[1], STRATEGIES.index(k[2]))):
        r = rows[key]
        p = r.get("p_holm", r.get("p_less_than_cmaes"))
        mark = "*" if "p_holm" in r else ""
        lines.append(
            f"| {r['problem']} | {r['budget']} | {r['strategy']}{mark} | {r['split']} | "
            f"{r['median']:.4g} [{r['q25']:.4g}, {r['q75']:.4g}] | "
            f"{'-' if p is None else f'{p:.2g}'} | {r.get('dense_feasible', '-')} | "
            f"{r['s_per_generation']:.3g} |"
        )
    if missing:
        lines += ["", "Not run yet: " + _missing_text(missing) + "."]
    return "\n".join(lines) + "\n"


def _missing_text(missing: Sequence[tuple[str, str, int, int]]) -> str:
    """The cells not run, one entry per problem and split: its strategies or "all"."""
    groups: dict[tuple[str, int, int], list[str]] = {}
    for problem, strategy, n, g in missing:
        groups.setdefault((problem, n, g), []).append(strategy)
    parts = []
    for (problem, n, g), names in groups.items():
        which = "every strategy" if len(names) == len(STRATEGIES) else ", ".join(names)
        parts.append(f"{problem} {n}x{g} ({which})")
    return "; ".join(parts)


def _cell_path(store: Path, problem: str, strategy: str, n: int, g: int, seeds: int) -> Path:
    return store / f"{problem}__{strategy.replace(':', '-')}__{n}x{g}__{seeds}seeds.npz"


def _load_cell(path: Path) -> dict | None:
    """A cell stored by an earlier (interrupted) comparison, or None."""
    try:
        with np.load(path) as f:
            cell = {k: f[k] for k in f.files}
    except (OSError, ValueError):
        return None
    for k in ("compile_s", "s_per_generation"):
        cell[k] = float(cell[k])
    if "dense_feasible" in cell:
        cell["dense_feasible"] = [bool(v) for v in cell["dense_feasible"]]
    return cell


def _save_cell(path: Path, cell: Mapping[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **{k: np.asarray(v) for k, v in cell.items()})
    os.replace(tmp, path)


def run_comparison(
    seeds: int = 2,
    problems: Sequence[str] = ("chain-shift",),
    strategies: Sequence[str] = ("edaq:pooled", "edaq_chain", "cmaes"),
    budgets: Mapping[str, Sequence[tuple[int, int]]] | None = None,
    out: Path | None = None,
    update_docs: Path | None = None,
    command: str = "python experiments/peer_comparison.py",
    log: Callable[[str], None] = _cli.echo,
    progress: bool = False,
    stored_only: bool = False,
) -> dict:
    """Run the cells, compute the statistics, write the outputs (small defaults for tests).

    A cell is one (problem, strategy, population, generations) on every seed;
    a split that two budgets share (B2's 1024 x 200 is one of B3's) runs once.
    With ``out``, each cell is stored under ``out/cells/`` as it finishes and
    a later call with the same ``out`` takes it from there instead of running
    it again (an interrupted comparison resumes; the seeds' keys depend only
    on their number, which the file name carries). ``log`` gets a line per cell on
    stdout (``print``'s text, clear of the bar); ``progress``: a bar on stderr over
    the cells, naming the one running (off by default: tests).  ``stored_only``
    (needs ``out``) runs nothing: the report is made of the stored cells, with
    the rest listed as not run (the module's docstring says how).
    """
    if stored_only and out is None:
        raise ValueError("stored_only = True: needs out, the folder whose cells/ it reports")
    budgets = {"B1": ((8, 3),)} if budgets is None else budgets
    keys = jax.random.split(jax.random.key(SEED_KEY), seeds)
    store = None if out is None else Path(out) / "cells"
    t0 = time.perf_counter()
    done: dict[tuple, dict] = {}
    cells = {}
    stored = 0  # cells taken from an earlier run's store
    missing: list[tuple] = []  # with stored_only, the cells not run yet
    total = len(problems) * sum(len(splits) for splits in budgets.values()) * len(strategies)
    bar = _cli.bar(total, "peer_comparison", quiet=not progress, unit="cell")
    for problem_name in problems:
        problem = make_problem(problem_name)
        for budget, splits in budgets.items():
            for n, g in splits:
                for name in strategies:
                    where = (problem_name, name, n, g)
                    bar.set_postfix_str(f"{problem_name} {budget} {n}x{g} {name}")
                    path = None if store is None else _cell_path(store, *where, seeds)
                    cell = done.get(where)
                    if cell is None and path is not None:
                        cell = _load_cell(path)
                        stored += cell is not None
                    if cell is None and stored_only:
                        if where not in missing:  # a split two budgets share: once
                            missing.append(where)
                        bar.update(1)
                        continue
                    if cell is None:
                        cell = run_cell(make_strategy(name, problem, n), problem, keys, g)
                        if problem_name == "gait":
                            best = cell["best_key_poses"]
                            cell["dense_feasible"] = dense_feasible(problem, best)
                        if path is not None:
                            _save_cell(path, cell)
                    done[where] = cell
                    cells[(problem_name, budget, name, (n, g))] = cell
                    log(
                        f"{problem_name:18s} {budget} {n:5d}x{g:<5d} {name:20s} median "
                        f"{np.median(cell['best_cost']):.4g} (compile {cell['compile_s']:.1f} s)"
                    )
                    bar.update(1)
    bar.close()
    if missing:  # B3 is a choice among its splits: only where all of them ran
        for problem_name in problems:
            for budget, splits in budgets.items():
                for name in strategies:
                    ran = [s for s in splits if (problem_name, budget, name, s) in cells]
                    if len(ran) < len(splits):
                        for s in ran:
                            del cells[(problem_name, budget, name, s)]
    family = len(problems) * len(budgets) if stored_only else 0
    stats = statistics(cells, family)
    seconds = time.perf_counter() - t0
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    block = markdown(stats, command, seconds, load, stored, missing)
    result = {
        "rows": list(stats["rows"].values()),
        "best_form": stats["best_form"],
        "seeds": seeds,
        "seconds": seconds,
        "command": command,
        "load_average": load,
        "not_run": missing,
    }
    if out is not None:
        _cli.write_table_outputs(out, "peers", result, result["rows"], block)
    if update_docs is not None:
        write_block(Path(update_docs), START, END, block, "EDA_Q against CMA-ES: results")
    if out is None and update_docs is None:
        log(block)
    return result


def build_parser() -> argparse.ArgumentParser:
    p = _cli.parser(
        "peer_comparison.py",
        "The pre-registered comparison of EDA_Q against CMA-ES (docs/results.md).",
        "docs/results.md",
    )
    p.add_argument("--seeds", type=_cli.positive_int, default=30, help="seeds (default 30)")
    p.add_argument(
        "--problems",
        type=_cli.name_list("problems", PROBLEMS),
        default=list(PROBLEMS),
        help=f"comma list from {', '.join(PROBLEMS)} (default all)",
    )
    p.add_argument(
        "--strategies",
        type=_cli.name_list("strategies", STRATEGIES),
        default=list(STRATEGIES),
        help="comma list of strategies (default all)",
    )
    p.add_argument(
        "--budgets",
        type=_cli.name_list("budgets", tuple(BUDGETS)),
        default=list(BUDGETS),
        help="comma list from B1 (16 x 100), B2 (1024 x 200), B3 (204,800 at the best "
        "split) (default all)",
    )
    p.add_argument(
        "--stored-only",
        action="store_true",
        help="run nothing: report the cells stored in --out DIR/cells, list the rest as "
        "not run (B3 only where all its splits ran; needs --out)",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    out = _cli.check_out(p, args.out)
    if args.stored_only and out is None:
        p.error("--stored-only: needs --out DIR, the folder whose cells/ it reports")
    run_comparison(
        seeds=args.seeds,
        problems=args.problems,
        strategies=args.strategies,
        budgets={b: BUDGETS[b] for b in args.budgets},
        out=out,
        update_docs=RESULTS_MD if args.update_docs else None,
        command=_cli.command_line("peer_comparison.py", sys.argv[1:] if argv is None else argv),
        progress=not args.quiet,
        stored_only=args.stored_only,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
