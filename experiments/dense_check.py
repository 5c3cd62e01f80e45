"""The dense feasibility check: what it costs the search, and what the search reaches with it.

Two measurements (docs/model.md, "Feasibility between samples"):

- throughput: ``population_cost`` of ``GaitProblem.paper()`` (the 20-sample
  cost) against ``GaitProblem.dense()`` (the cost on the 200 check points
  with the ZMP margin), float32, the same gaits, in gaits/s (median of
  repeated calls, the two alternated so both see the same machine load);
- search: UMDA (population x generations, seed) then the hybrid's gradient
  refinement of the best gait and the final elites (``--refine-steps``), once
  on the paper cost and once on the dense cost, through
  ``edaq_jax.search.checkpointed.run_experiment`` as ``python -m edaq_jax.run`` runs
  it; for each best gait: its cost, feasible at the samples, feasible on the
  dense grid, and the dense check's worst margins.

Full size (docs/results.md, docs/performance.md)::

    .venv/bin/python experiments/dense_check.py --population-size 1024 \\
        --num-elites 64 --generations 200 --refine-steps 200 --out runs/dense_check

Importable: ``run_throughput(...)`` and ``run_search(...)`` with small
defaults, which the tests call.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from edaq_jax.biped.cost import dense_summary
from edaq_jax.biped.problem import GaitProblem
from edaq_jax.cli.bench_tool import _gaits, _median_time, machine
from edaq_jax.cli.common import OneLineParser, integer
from edaq_jax.io import run_settings
from edaq_jax.io.export import write_text_atomic
from edaq_jax.search import checkpointed

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _cli  # noqa: E402


def run_throughput(
    population_size: int = 256, repeats: int = 3, progress: bool = False
) -> dict[str, Any]:
    """gaits/s of the paper (20-sample) and dense population costs, float32.

    ``progress``: a bar on stderr over the compiles and the rounds of timed
    calls (off by default).

    Returns:
      ``{"population_size", "check_points_per_step", "paper_gaits_per_s",
      "dense_gaits_per_s", "ratio"}`` (ratio = paper / dense).
    """
    problems = {"paper": GaitProblem.paper(), "dense": GaitProblem.dense()}
    x = _gaits(problems["paper"], population_size, jnp.float32)
    bar = _cli.bar(len(problems) + repeats, "throughput", quiet=not progress, unit="step")
    for name, p in problems.items():
        bar.set_postfix_str(f"compile: {name}")
        jax.block_until_ready(p.population_cost(x))  # compile + warm-up
        bar.update(1)
    bar.set_postfix_str("timing")
    times: dict[str, list[float]] = {k: [] for k in problems}
    for _ in range(repeats):  # alternated: both see the same load
        for name, p in problems.items():
            times[name].append(
                _median_time(lambda p=p: jax.block_until_ready(p.population_cost(x)), 1, 0.3)
            )
        bar.update(1)
    bar.close()
    rate = {k: population_size / float(np.median(v)) for k, v in times.items()}
    return {
        "population_size": int(population_size),
        "check_points_per_step": problems["dense"].gait.check_points_per_step,
        "paper_gaits_per_s": rate["paper"],
        "dense_gaits_per_s": rate["dense"],
        "ratio": rate["paper"] / rate["dense"],
    }


def run_search(
    population_size: int = 32,
    num_elites: int = 8,
    generations: int = 4,
    refine_steps: int = 3,
    seed: int = 0,
    out: str | Path | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """UMDA then refine, on the paper cost and on the dense cost.

    Args:
      out: where the two runs write their outputs (``paper/``, ``dense/``);
        default a temporary folder, removed after.
      progress: a bar on stderr over the two runs, naming the one running
        (off by default).

    Returns:
      per cost (``"paper"``, ``"dense"``): the best cost, ``feasible`` (at the
      samples), ``dense_check`` (``cost.dense_summary``), the best key poses
      and the run and refine times.
    """
    results: dict[str, Any] = {
        "population_size": int(population_size),
        "num_elites": int(num_elites),
        "generations": int(generations),
        "refine_steps": int(refine_steps),
        "seed": int(seed),
    }
    costs = (("paper", False), ("dense", True))
    bar = _cli.bar(len(costs), "search", quiet=not progress, unit="run")
    with tempfile.TemporaryDirectory() as tmp, bar:
        root = Path(tmp) if out is None else Path(out)
        for name, dense in costs:
            bar.set_postfix_str(f"{name} cost: UMDA + refine")
            config = run_settings.RunConfig(
                strategy="umda",
                population_size=population_size,
                num_elites=num_elites,
                generations=generations,
                seed=seed,
                refine_steps=refine_steps,
                checkpoint_every=generations,
                robot={"model": {}, "gait": {"dense_cost": True} if dense else {}, "weights": {}},
            )
            t0 = time.perf_counter()
            result = checkpointed.run_experiment(config, root / name, progress=False)
            wall_s = time.perf_counter() - t0
            run = result.main
            results[name] = {
                "best_cost": run.best_cost,
                "feasible": bool(run.report.feasible),
                "dense_check": dense_summary(run.report),
                "best_key_poses_rad": np.asarray(run.best_key_poses, np.float64).tolist(),
                "refine": run.refine,
                "wall_s": wall_s,
            }
            bar.update(1)
    return results


def markdown(throughput: dict[str, Any], search: dict[str, Any]) -> str:
    t = throughput
    lines = [
        f"| cost | gaits/s at population {t['population_size']} |",
        "|---|---|",
        f"| paper, 20 samples | {t['paper_gaits_per_s']:,.0f} |",
        f"| dense, {t['check_points_per_step']} check points | {t['dense_gaits_per_s']:,.0f} |",
        "",
        f"UMDA {search['population_size']} x {search['generations']} "
        f"({search['num_elites']} elites, seed {search['seed']}) "
        f"+ refine {search['refine_steps']} steps:",
        "",
        "| cost optimised | best cost | feasible (20 samples) | feasible (dense) "
        "| violated (dense) | ZMP margin min (m) | foot height min (m) "
        "| front sole lift (m) | front sole slide (m) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name in ("paper", "dense"):
        r = search[name]
        d = r["dense_check"]
        violated = " ".join(k for k, v in d["constraints"].items() if not v["satisfied"]) or "-"
        lines.append(
            f"| {name} | {r['best_cost']:.4g} | {'yes' if r['feasible'] else 'no'} "
            f"| {'yes' if d['feasible'] else 'no'} | {violated} "
            f"| {d['zmp_margin_min_m']:.4g} | {d['foot_height_min_m']:.4g} "
            f"| {d['front_sole_lift_m']:.4g} | {d['front_sole_slide_m']:.4g} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = OneLineParser(prog="experiments/dense_check.py", description=__doc__.splitlines()[0])
    _cli.add_version(p)
    _cli.add_quiet(p)
    p.add_argument("--population-size", type=integer, default=1024)
    p.add_argument("--num-elites", type=integer, default=64)
    p.add_argument("--generations", type=integer, default=200)
    p.add_argument("--refine-steps", type=integer, default=200)
    p.add_argument("--seed", type=integer, default=0)
    p.add_argument("--throughput-population", type=integer, default=4096)
    p.add_argument("--out", default="runs/dense_check")
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    throughput = run_throughput(a.throughput_population, progress=not a.quiet)
    search = run_search(
        a.population_size,
        a.num_elites,
        a.generations,
        a.refine_steps,
        a.seed,
        out / "runs",
        progress=not a.quiet,
    )
    result = {"machine": machine(), "throughput": throughput, "search": search}
    # Numpy arrays and scalars (the refinement's per-step history) as lists and numbers.
    as_json = lambda o: np.asarray(o).tolist()  # noqa: E731
    write_text_atomic(out / "dense_check.json", json.dumps(result, indent=1, default=as_json))
    table = markdown(throughput, search)
    write_text_atomic(out / "dense_check.md", table)
    sys.stdout.write(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
