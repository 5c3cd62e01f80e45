"""Does gradient refinement lower the cost of the EDA_Q best gait?

For each seed: EDA_Q at the paper's budget (population 16, 100 generations),
then ``edaq_jax.search.hybrid.hybrid``'s refinement (200 steps, the default Adam
and penalty continuation) of its best gait and of the Nb = 4 best of its
final population. The check is on the best gait's own refinement
(``refined.cost[:, 0]``); the hybrid's best over all five is reported too.
All seeds run as one vmapped EDA_Q call and one refine call. Full size
(docs/differentiable.md)::

    .venv/bin/python experiments/refine_check.py --num-seeds 30

``--choices`` also measures the design choices of ``refine`` on the same
EDA_Q best gaits (the parameterisation and the penalty continuation)::

    .venv/bin/python experiments/refine_check.py --num-seeds 30 --choices

``--out DIR`` writes the result to DIR/refine_check.json (``--json FILE``
to a file); the script writes no doc block (docs/differentiable.md quotes it).

``--optimizers`` compares L-BFGS (``optax.lbfgs()``, its zoom line search)
with the default Adam on the same EDA_Q best gaits and the same number of
refine steps, counting the line search's extra value-and-gradients::

    .venv/bin/python experiments/refine_check.py --num-seeds 30 --optimizers

Importable: ``run_refine_check(num_seeds=4, ...)``,
``run_choice_table(num_seeds=4, ...)`` and ``run_optimizer_table(num_seeds=4,
...)`` with small defaults.
"""

from __future__ import annotations

import json
import os
import sys
import time
from typing import Any

import jax
import numpy as np
import optax

from edaq_jax.biped.problem import GaitProblem, gait_report
from edaq_jax.io.export import write_text_atomic
from edaq_jax.search.hybrid import hybrid
from edaq_jax.search.refine import DEFAULT_LEARNING_RATE, PARAMETERIZATIONS, refine

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _cli  # noqa: E402

from edaq_jax.cli.common import integer  # noqa: E402

CHOICE_SCHEDULES = (None, 1e-1, 1e-2, 1e-3, 1e-4)


def run_refine_check(
    num_seeds: int = 4,
    num_generations: int = 100,
    refine_steps: int = 200,
    seed: int = 0,
    problem: GaitProblem | None = None,
    ratio: float | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """EDA_Q then refinement of its best gait, over ``num_seeds`` seeds.

    Args:
      num_seeds: independent EDA_Q runs (keys split from ``seed``).
      num_generations: EDA_Q generations (paper: 100).
      refine_steps: gradient steps on each run's best gait.
      problem: default ``GaitProblem.paper()``.
      ratio: gradient-to-cost ratio for the budget (default: measured).
      progress: an elapsed-time line on stderr while it runs (one compiled
        call, no count; off by default).

    Returns:
      a JSON-ready dict: per seed ``eda_cost`` (EDA_Q's best),
      ``refined_cost`` (that gait refined) and ``hybrid_cost`` (the best of
      the refined elites); ``num_lowered`` (seeds where refinement strictly
      lowered the cost of the EDA_Q best gait), feasibility counts and the
      budget per seed.
    """
    problem = GaitProblem.paper() if problem is None else problem
    keys = jax.random.split(jax.random.key(seed), num_seeds)
    message = f"refine_check: EDA_Q then {refine_steps} refine steps, {num_seeds} seeds"
    with _cli.phase(message, "EDA_Q + refine", quiet=not progress):
        result = hybrid(
            problem, keys, num_generations=num_generations, refine_steps=refine_steps, ratio=ratio
        )
        feasible = jax.jit(jax.vmap(lambda x: gait_report(problem, x).feasible))
        gaits = {
            "eda": result.eda.best_key_poses,
            "refined": result.refined.key_poses[:, 0],
            "hybrid": result.best_key_poses,
        }
        num_feasible = {k: int(np.sum(feasible(x))) for k, x in gaits.items()}
    eda_cost = np.asarray(result.eda.best_cost, dtype=np.float64)
    refined_cost = np.asarray(result.refined.cost[:, 0], dtype=np.float64)
    hybrid_cost = np.asarray(result.best_cost, dtype=np.float64)
    lowered = refined_cost < eda_cost
    return {
        "num_seeds": int(num_seeds),
        "num_generations": int(num_generations),
        "refine_steps": int(refine_steps),
        "seed": int(seed),
        "eda_cost": eda_cost.tolist(),
        "refined_cost": refined_cost.tolist(),
        "hybrid_cost": hybrid_cost.tolist(),
        "num_lowered": int(lowered.sum()),
        "fraction_lowered": float(lowered.mean()),
        "eda_median_cost": float(np.median(eda_cost)),
        "refined_median_cost": float(np.median(refined_cost)),
        "hybrid_median_cost": float(np.median(hybrid_cost)),
        "eda_num_feasible": num_feasible["eda"],
        "refined_num_feasible": num_feasible["refined"],
        "hybrid_num_feasible": num_feasible["hybrid"],
        "budget_per_seed": result.budget.as_dict(),
    }


def _eda_starts(
    problem: GaitProblem, num_seeds: int, num_generations: int, seed: int, progress: bool
) -> Any:
    """The EDA_Q best gaits of ``num_seeds`` seeds (no refinement), under a phase line."""
    keys = jax.random.split(jax.random.key(seed), num_seeds)
    message = f"refine_check: EDA_Q, {num_seeds} seeds (the starts)"
    with _cli.phase(message, "EDA_Q", quiet=not progress):
        eda = hybrid(problem, keys, num_generations=num_generations, refine_steps=0, num_refine=0)
    return eda.eda.best_key_poses


def run_choice_table(
    num_seeds: int = 4,
    num_generations: int = 100,
    refine_steps: int = 200,
    seed: int = 0,
    problem: GaitProblem | None = None,
    schedules: tuple = CHOICE_SCHEDULES,
    starts: Any = None,
    progress: bool = False,
) -> list[dict[str, Any]]:
    """``refine`` of the EDA_Q best gaits of ``num_seeds`` seeds under each
    parameterisation x penalty schedule (default Adam, ``refine_steps`` steps).

    Args:
      starts: (S, 3, 6) gaits to refine instead of running EDA_Q.
      progress: a bar on stderr over the choices (and a phase line while EDA_Q
        finds the starts); off by default.

    Returns:
      one JSON-ready row per choice: median / mean / max refined cost, the
      number of seeds lowered and of feasible refined gaits.
    """
    problem = GaitProblem.paper() if problem is None else problem
    if starts is None:
        starts = _eda_starts(problem, num_seeds, num_generations, seed, progress)
    feasible = jax.jit(jax.vmap(lambda x: gait_report(problem, x).feasible))
    rows = []
    total = len(PARAMETERIZATIONS) * len(schedules)
    bar = _cli.bar(total, "refine choices", quiet=not progress, unit="choice")
    for parameterization in PARAMETERIZATIONS:
        for schedule in schedules:
            bar.set_postfix_str(f"{parameterization}, schedule {schedule}")
            out = refine(
                problem,
                starts,
                steps=refine_steps,
                parameterization=parameterization,
                penalty_schedule=schedule,
            )
            cost = np.asarray(out.cost, dtype=np.float64)
            rows.append(
                {
                    "parameterization": parameterization,
                    "penalty_schedule": schedule,
                    "median_cost": float(np.median(cost)),
                    "mean_cost": float(np.mean(cost)),
                    "max_cost": float(np.max(cost)),
                    "num_lowered": int(np.sum(cost < np.asarray(out.initial_cost))),
                    "num_feasible": int(np.sum(feasible(out.key_poses))),
                }
            )
            bar.update(1)
    bar.close()
    return rows


def _optimizers() -> dict[str, optax.GradientTransformation]:
    return {
        f"adam({DEFAULT_LEARNING_RATE})": optax.adam(DEFAULT_LEARNING_RATE),
        "lbfgs()": optax.lbfgs(),
    }


def run_optimizer_table(
    num_seeds: int = 4,
    num_generations: int = 100,
    refine_steps: int = 200,
    seed: int = 0,
    problem: GaitProblem | None = None,
    starts: Any = None,
    progress: bool = False,
) -> list[dict[str, Any]]:
    """``refine`` of the EDA_Q best gaits of ``num_seeds`` seeds with Adam and with L-BFGS.

    The same starts, steps, parameterisation ("clip") and penalty
    continuation (the defaults) for both; L-BFGS's zoom line search evaluates
    the objective and its gradient again at each trial step, which the row
    counts (``value_and_grads_per_start``: refine steps plus line-search
    trials, median over the starts). ``progress``: a bar on stderr over the
    optimisers (and a phase line while EDA_Q finds the starts); off by default.

    Returns:
      one JSON-ready row per optimiser: median / mean / max refined cost,
      seeds lowered, feasible refined gaits and the gradient evaluations.
    """
    problem = GaitProblem.paper() if problem is None else problem
    if starts is None:
        starts = _eda_starts(problem, num_seeds, num_generations, seed, progress)
    feasible = jax.jit(jax.vmap(lambda x: gait_report(problem, x).feasible))
    rows = []
    optimizers = _optimizers()
    bar = _cli.bar(len(optimizers), "refine optimisers", quiet=not progress, unit="optimiser")
    for name, optimizer in optimizers.items():
        bar.set_postfix_str(name)
        t0 = time.perf_counter()
        out = refine(problem, starts, optimizer, steps=refine_steps)
        cost = np.asarray(out.cost, dtype=np.float64)
        trials = np.asarray(out.history["linesearch_steps"]).sum(axis=-1)
        rows.append(
            {
                "optimizer": name,
                "refine_steps": int(refine_steps),
                "median_cost": float(np.median(cost)),
                "mean_cost": float(np.mean(cost)),
                "max_cost": float(np.max(cost)),
                "num_lowered": int(np.sum(cost < np.asarray(out.initial_cost))),
                "num_feasible": int(np.sum(feasible(out.key_poses))),
                "value_and_grads_per_start": float(np.median(refine_steps + trials)),
                "wall_s": time.perf_counter() - t0,
                "costs": cost.tolist(),
            }
        )
        bar.update(1)
    bar.close()
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = _cli.parser("refine_check.py", __doc__.split("\n\n")[0], None)
    parser.add_argument("--num-seeds", type=_cli.positive_int, default=30, help="(30)")
    parser.add_argument("--num-generations", type=_cli.positive_int, default=100, help="(100)")
    parser.add_argument("--refine-steps", type=_cli.positive_int, default=200, help="(200)")
    parser.add_argument("--seed", type=integer, default=0, help="first PRNG seed (0)")
    parser.add_argument("--choices", action="store_true", help="also run the choice table")
    parser.add_argument("--optimizers", action="store_true", help="also compare L-BFGS with Adam")
    parser.add_argument("--json", default=None, help="also write the result to this file")
    args = parser.parse_args(argv)
    out_dir = _cli.check_out(parser, args.out)
    t0 = time.perf_counter()
    progress = not args.quiet
    out = run_refine_check(
        args.num_seeds, args.num_generations, args.refine_steps, args.seed, progress=progress
    )
    out["wall_s"] = time.perf_counter() - t0
    out["backend"] = jax.default_backend()
    rows = zip(out["eda_cost"], out["refined_cost"], out["hybrid_cost"], strict=True)
    for i, (a, b, c) in enumerate(rows):
        print(f"seed {i:3d}: EDA_Q {a:12.4f} -> refined {b:10.4f}; hybrid best {c:10.4f}")
    budget = out["budget_per_seed"]
    print(
        f"refinement lowered the cost on {out['num_lowered']} of {out['num_seeds']} seeds; "
        f"median {out['eda_median_cost']:.4g} -> {out['refined_median_cost']:.4g} "
        f"(hybrid {out['hybrid_median_cost']:.4g}); feasible {out['eda_num_feasible']} -> "
        f"{out['refined_num_feasible']} (hybrid {out['hybrid_num_feasible']}); "
        f"budget per seed {budget['eda_evaluations']} evaluations + "
        f"{budget['gradient_equivalents']:.0f} gradient equivalents "
        f"(ratio {budget['gradient_cost_ratio']:.2f}); {out['wall_s']:.1f} s on {out['backend']}"
    )
    if args.choices:
        out["choices"] = run_choice_table(
            args.num_seeds, args.num_generations, args.refine_steps, args.seed, progress=progress
        )
        print("parameterization  s0      median     mean       max  lowered feasible")
        for r in out["choices"]:
            print(
                f"{r['parameterization']:16s} {r['penalty_schedule']!s:6s} {r['median_cost']:8.4g} "
                f"{r['mean_cost']:9.4g} {r['max_cost']:9.4g} {r['num_lowered']:6d} "
                f"{r['num_feasible']:6d}"
            )
    if args.optimizers:
        out["optimizers"] = run_optimizer_table(
            args.num_seeds, args.num_generations, args.refine_steps, args.seed, progress=progress
        )
        print("optimizer      median       mean        max  lowered feasible  v&g/start  wall")
        for r in out["optimizers"]:
            print(
                f"{r['optimizer']:12s} {r['median_cost']:8.4g} {r['mean_cost']:10.4g} "
                f"{r['max_cost']:10.4g} {r['num_lowered']:6d} {r['num_feasible']:6d} "
                f"{r['value_and_grads_per_start']:10.0f} {r['wall_s']:6.1f} s"
            )
    paths = [args.json] if args.json else []
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        paths.append(out_dir / "refine_check.json")
    for path in paths:
        write_text_atomic(path, json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
