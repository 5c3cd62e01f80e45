"""Layouts of the population cost and what each costs: ``python experiments/cost_layouts.py``.

Measures, in one process, float32 population cost + aux (what EDA_Q calls)
at one population size for:

- ``vmap``: ``jax.vmap`` of the per-gait cost (``evaluate_gait`` on (Ns,)
  rows; the form the derivative and the tests use);
- ``one variadic reduction``: the population as a trailing axis, every
  per-gait output (cost, largest violation, key-pose torques and ZMP errors
  as masked sums) from one variadic reduction over the Ns samples (what
  ``population_cost`` was up to commit 68370a9; written here from the same
  ``cost.gait_terms``);
- ``stored per-sample array``: the product's ``population_cost``: one
  elementwise loop storing the signed per-sample summand, two reductions of
  it, and the key-pose quantities from the key-pose samples alone;

with XLA's cost analysis of each compiled program (flops, transcendentals and
bytes per gait; sqrt and divide count as transcendentals) and its number of
fusions.  Prints a markdown table (docs/performance.md quotes it).
"""

from __future__ import annotations

import functools
import os
import re
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from edaq_jax.biped import cost
from edaq_jax.biped.problem import GaitProblem

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _cli  # noqa: E402


def one_variadic_reduction(model, gait, weights, batch):
    """Cost and aux with every per-gait output from one variadic reduction over the samples.

    (No impact term: the paper's weight is 0, and ``measure`` uses the paper preset.)
    """
    dtype = batch.dtype
    ns = gait.num_samples
    key_poses = jnp.transpose(batch, (1, 2, 0))
    t = cost.gait_terms(model, gait, key_poses, with_impact=False)
    total, _, _, _ = cost._per_sample_cost(model, gait, weights, t)
    worst = functools.reduce(jnp.maximum, t.violations.values())
    zmp_error = jnp.abs(t.chain.zmp_x - (t.support_lo + t.support_hi) / 2.0)
    zero = jnp.zeros((), dtype)
    picked = []
    for k in gait.key_pose_samples:
        mask = jnp.reshape(np.arange(ns) == k, (ns, 1))
        picked += [jnp.where(mask, x, zero) for x in (*t.tau, zmp_error)]
    shape = (ns,) + batch.shape[:1]
    operands = tuple(jnp.broadcast_to(x, shape) for x in (total, worst, *picked))
    inits = (zero, jnp.asarray(-jnp.inf, dtype)) + (zero,) * len(picked)

    def combine(a, b):
        rest = (x + y for x, y in zip(a[2:], b[2:], strict=True))
        return (a[0] + b[0], jnp.maximum(a[1], b[1]), *rest)

    sums = jax.lax.reduce(operands, inits, combine, (0,))
    per_key = jnp.stack(sums[2:]).reshape(len(gait.key_pose_samples), 7, -1)
    costs = jnp.where(jnp.isnan(sums[1]), jnp.nan, sums[0] / ns)
    return costs, {
        "key_pose_torque_nm": per_key[:, :6].transpose(2, 0, 1),
        "key_pose_zmp_error_m": per_key[:, 6].T,
        "feasible": sums[1] <= 0.0,
    }


def _variants(problem):
    m, g, w = problem.model, problem.gait, problem.weights
    return {
        "vmap of the per-gait cost": lambda x: cost._vmapped_cost_and_aux(m, g, w, x),
        "one variadic reduction (before)": lambda x: one_variadic_reduction(m, g, w, x),
        "stored per-sample array (population_cost)": lambda x: cost._population_fused(m, g, w, x),
    }


def measure(
    population: int = 4096, repeats: int = 15, seed: int = 0, progress: bool = False
) -> list[dict]:
    """One row per layout; ``progress``: a bar on stderr over the compiles and the
    rounds of timed calls (off by default)."""
    problem = GaitProblem.paper()
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.uniform(problem.lower, problem.upper, (population, 3, 6)), jnp.float32)
    fns = {name: jax.jit(f) for name, f in _variants(problem).items()}
    rows = []
    bar = _cli.bar(len(fns) + repeats, "cost_layouts", quiet=not progress, unit="step")
    for name, fn in fns.items():
        bar.set_postfix_str(f"compile: {name}")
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
        bar.update(1)
    bar.set_postfix_str("timing")
    for _ in range(repeats):  # interleaved, so load changes hit every variant alike
        for row in rows:
            t = time.perf_counter()
            jax.block_until_ready(row["fn"](x))
            row["times"].append(time.perf_counter() - t)
        bar.update(1)
    bar.close()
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
    parser = _cli.parser("cost_layouts.py", __doc__.split("\n\n")[0], None)
    parser.add_argument("--population", type=_cli.positive_int, default=4096, help="(4096)")
    parser.add_argument("--repeats", type=_cli.positive_int, default=15, help="(15)")
    args = parser.parse_args(argv)
    out = _cli.check_out(parser, args.out)
    rows = measure(args.population, args.repeats, progress=not args.quiet)
    text = markdown(rows, args.population)
    _cli.write_out(out, "cost_layouts", text, [])
    print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
