"""Layouts of the population cost and what each costs: ``python experiments/cost_layouts.py``.

Measures, in one process, float32 population cost + aux (what EDA_Q calls)
at one population size for:

- ``vmap``: ``jax.vmap`` of the per-gait cost (``evaluate_gait`` on (Ns,)
  rows; the form the derivative and the tests use);
- ``fused, all samples``: the population as a trailing axis, every output from
  one variadic reduction over the Ns samples (the product's
  ``population_cost``);
- ``fused, sample pairs``: the same with the samples laid out (Ns / 2, 2) and
  the reduction over the pairs first, then per-output sums (tried; slower);

with XLA's cost analysis of each compiled program (flops, transcendentals and
bytes per gait; sqrt and divide count as transcendentals) and its number of
fusions.  Prints a markdown table (docs/performance.md quotes it).
"""

from __future__ import annotations

import argparse
import re
import time

import jax
import jax.numpy as jnp
import numpy as np

from edaq_jax import cost
from edaq_jax.problem import GaitProblem


def _variants(problem):
    m, g, w = problem.model, problem.gait, problem.weights
    return {
        "vmap of the per-gait cost": lambda x: cost._vmapped_cost_and_aux(m, g, w, x),
        "fused, all samples (population_cost)": lambda x: cost._population_fused(m, g, w, x),
        "fused, sample pairs": lambda x: cost._population_fused(m, g, w, x, pair_samples=True),
    }


def measure(population: int = 4096, repeats: int = 15, seed: int = 0) -> list[dict]:
    problem = GaitProblem.paper()
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.uniform(problem.lower, problem.upper, (population, 3, 6)), jnp.float32)
    fns = {name: jax.jit(f) for name, f in _variants(problem).items()}
    rows = []
    for name, fn in fns.items():
        compiled = fn.lower(x).compile()
        analysis = compiled.cost_analysis()
        analysis = analysis[0] if isinstance(analysis, list) else analysis
        entry = compiled.as_text()
        entry = entry[entry.index("ENTRY") :]
        jax.block_until_ready(fn(x))
        rows.append(
            {
                "name": name,
                "fn": fn,
                "flops": analysis["flops"] / population,
                "transcendentals": analysis["transcendentals"] / population,
                "bytes": analysis["bytes accessed"] / population,
                "fusions": len(re.findall(r" fusion\(", entry)),
                "times": [],
            }
        )
    for _ in range(repeats):  # interleaved, so load changes hit every variant alike
        for row in rows:
            t = time.perf_counter()
            jax.block_until_ready(row["fn"](x))
            row["times"].append(time.perf_counter() - t)
    for row in rows:
        row["gaits_per_s"] = population / float(np.median(row.pop("times")))
        del row["fn"]
    return rows


def markdown(rows: list[dict], population: int) -> str:
    lines = [
        f"`python experiments/cost_layouts.py --population {population}`, float32, cost + aux:",
        "",
        "| layout | gaits/s | flops / gait | transcendentals / gait | bytes / gait | fusions |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['name']} | {r['gaits_per_s']:,.0f} | {r['flops']:,.0f} | "
            f"{r['transcendentals']:,.0f} | {r['bytes']:,.0f} | {r['fusions']} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--population", type=int, default=4096)
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args(argv)
    if args.population < 1 or args.repeats < 1:
        parser.error("--population and --repeats must be >= 1")
    print(markdown(measure(args.population, args.repeats), args.population), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
