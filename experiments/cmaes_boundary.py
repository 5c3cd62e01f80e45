"""CMA-ES and SNES boundary handling: does the step size stay bounded?

For every population size, boundary weight w (0: clipping alone) and
strategy, a few seeds of ``CMAES`` / ``SNES`` on ``GaitProblem.paper()``,
float32; per run, over all generations: the largest per-coordinate step in
box widths (CMA-ES: sigma times the largest eigenvalue's square root; SNES:
the largest std), its value at the end, the share of sample coordinates
outside the box in the last generation, and the best cost. docs/edaq.md,
"The peers", quotes the full size::

    .venv/bin/python experiments/cmaes_boundary.py --populations 16,128,1024 \\
        --generations 100 --seeds 3

Importable: ``run_boundary(...)`` with small defaults, which the tests call.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from edaq_jax.biped.problem import GaitProblem
from edaq_jax.search.fused import init_run, step
from edaq_jax.strategies import CMAES, SNES

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _cli  # noqa: E402

STRATEGIES = {"cmaes": CMAES, "snes": SNES}


def _largest_step(state: Any) -> jax.Array:
    """The largest per-coordinate std of the search distribution, in box widths."""
    if hasattr(state, "eig_std"):
        return state.sigma * jnp.max(state.eig_std)
    return jnp.max(state.std)


def run_boundary(
    populations: Sequence[int] = (8,),
    weights: Sequence[float] = (0.0, 100.0),
    strategies: Sequence[str] = ("cmaes", "snes"),
    num_generations: int = 4,
    num_seeds: int = 2,
    problem: Any = None,
    progress: bool = False,
) -> list[dict[str, Any]]:
    """One row per (strategy, population, weight): medians over the seeds.

    ``progress``: a bar on stderr over the rows (off by default: tests).

    Returns:
      rows with ``strategy, population_size, boundary_weight``, and the
      medians ``max_step`` (largest step over the run), ``final_step``,
      ``outside_share`` (last generation) and ``best_cost``; ``finite`` is
      True when every run's step stayed finite.
    """
    problem = GaitProblem.paper() if problem is None else problem
    rows = []
    total = len(strategies) * len(populations) * len(weights)
    bar = _cli.bar(total, "cmaes_boundary", quiet=not progress, unit="row")
    for name in strategies:
        for n in populations:
            strategy = STRATEGIES[name].from_problem(problem, n)
            base = strategy.default_params()

            def one(key, weight, strategy=strategy, base=base):
                params = dataclasses.replace(base, boundary_weight=weight)
                carry = init_run(strategy, problem, key, params)

                def body(c, _):
                    c, metrics = step(strategy, problem, c, params)
                    u = c.state.unit_population
                    outside = jnp.mean(((u < 0) | (u > 1)).astype(u.dtype))
                    return c, (_largest_step(c.state), outside, metrics["best_cost"])

                _, (steps, outside, best) = jax.lax.scan(body, carry, None, num_generations)
                return steps, outside, best

            run = jax.jit(jax.vmap(one, in_axes=(0, None)))
            keys = jax.vmap(jax.random.key)(jnp.arange(num_seeds, dtype=jnp.uint32))
            for w in weights:
                bar.set_postfix_str(f"{name} N={n} w={w:g}")
                steps, outside, best = (
                    np.asarray(a, dtype=np.float64)
                    for a in run(keys, jnp.asarray(w, dtype=base.boundary_weight.dtype))
                )
                rows.append(
                    {
                        "strategy": name,
                        "population_size": n,
                        "boundary_weight": float(w),
                        "max_step": float(np.median(np.max(steps, axis=1))),
                        "final_step": float(np.median(steps[:, -1])),
                        "outside_share": float(np.median(outside[:, -1])),
                        "best_cost": float(np.median(best[:, -1])),
                        "finite": bool(np.all(np.isfinite(steps))),
                    }
                )
                bar.update(1)
    bar.close()
    return rows


def markdown(rows: Sequence[dict[str, Any]], num_generations: int, num_seeds: int) -> str:
    """The table docs/edaq.md quotes."""
    lines = [
        f"Medians over {num_seeds} seeds, {num_generations} generations, "
        "GaitProblem.paper(), float32.",
        "",
        "| strategy | N | w | largest step (box widths) | final step | outside, last gen | "
        "best cost |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['strategy']} | {r['population_size']} | {r['boundary_weight']:g} | "
            f"{r['max_step']:.3g} | {r['final_step']:.3g} | {100 * r['outside_share']:.0f} % | "
            f"{r['best_cost']:.4g} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    from _cli import float_list, parser, positive_int

    p = parser("cmaes_boundary.py", "CMA-ES and SNES step sizes against the box.", None)
    p.add_argument(
        "--populations",
        type=lambda text: tuple(positive_int(t) for t in text.split(",")),
        default=(16, 128, 1024),
    )
    p.add_argument("--weights", type=float_list, default=(0.0, 100.0))
    p.add_argument("--generations", type=positive_int, default=100)
    p.add_argument("--seeds", type=positive_int, default=3)
    args = p.parse_args(argv)
    rows = run_boundary(
        args.populations,
        args.weights,
        num_generations=args.generations,
        num_seeds=args.seeds,
        progress=not args.quiet,
    )
    print(markdown(rows, args.generations, args.seeds), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
