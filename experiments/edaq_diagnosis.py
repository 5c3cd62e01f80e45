"""What EDA_Q's update does to its tables: ``python experiments/edaq_diagnosis.py``.

Per generation and seed, for each reading asked for: the distribution of the
rewards over the elites (10th, 50th, 90th percentile and mean), the share of
elite transitions whose probability the update of eq. (12) lowers (after
the rows are renormalised), the entropy of each pose's marginal and the
visit-weighted conditional entropy of each transfer table. Writes
diagnosis.npz and diagnosis.json to ``--out`` and, with ``--update-docs``,
docs/figures/edaq_diagnosis.png (docs/edaq.md shows and explains it).
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import edaq_jax as e
from edaq_jax.cli.common import OneLineParser, integer
from edaq_jax.io.export import save_figure, write_npz_atomic, write_text_atomic
from edaq_jax.search.fused import init_run
from edaq_jax.strategies.base import select_elites
from edaq_jax.strategies.edaq import READINGS, _reward_inputs, edaq_rewards

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _cli  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
FIGURE = REPO / "docs" / "figures" / "edaq_diagnosis.png"
BUDGETS = {"paper": (16, 4, 100), "large": (1024, 64, 200)}


def _entropy(p: jax.Array) -> jax.Array:
    tiny = jnp.finfo(p.dtype).tiny
    return -jnp.sum(p * jnp.log(jnp.maximum(p, tiny)), axis=-1)


def diagnose(
    variant: str, problem, population: int, elites: int, generations: int, seeds: Sequence[int]
) -> dict:
    """(seeds, generations, ...) arrays of the diagnostics for one reading."""
    s = e.EDAQ.from_problem(problem, population, elites, 20, variant=variant)
    params = s.default_params()
    nm, nq = s.shape

    def generation(carry, _):
        key, ask_key, tell_key = jax.random.split(carry.key, 3)
        pop, before = s.ask(ask_key, carry.state, params)
        fitness, aux = problem.population_cost_and_aux(pop)
        after, metrics = s.tell(tell_key, pop, fitness, before, params, aux=aux)
        # The rewards tell used, recomputed from the same inputs.
        finite = jnp.isfinite(fitness)
        elite, valid = select_elites(fitness, finite, elites)
        local, glob = _reward_inputs(aux, population, nm, nq)
        lv = before.levels[elite]
        reward = edaq_rewards(
            local[elite],
            glob[elite],
            valid,
            params,
            fitness=fitness[elite],
            reading=s.reading,
            shape=lv.shape,
        )
        pose = jnp.arange(nm - 1)[None, :, None]
        joint = jnp.arange(nq)[None, None, :]
        sa = (pose, joint, lv[:, :-1], lv[:, 1:])
        lowered = after.transfer_table[sa] < before.transfer_table[sa]
        weight = jnp.broadcast_to(valid[:, None, None], lowered.shape)
        share = jnp.sum(lowered & weight) / jnp.maximum(jnp.sum(weight), 1)
        r = jnp.where(valid[:, None, None], reward, jnp.nan).ravel()
        out = {
            "reward_q": jnp.nanpercentile(r, jnp.array([10.0, 50.0, 90.0])),
            "reward_mean": jnp.nanmean(r),
            "share_lowered": share,
            "marginal_entropy": jnp.mean(_entropy(after.marginals), axis=-1),  # (Nm,)
            "conditional_entropy": jnp.mean(
                jnp.sum(after.marginals[:-1] * _entropy(after.transfer_table), axis=-1), axis=-1
            ),  # (Nm - 1,)
            "best_cost": metrics["best_cost"],
        }
        return type(carry)(state=after, key=key), out

    def run(key):
        carry = init_run(s, problem, key, params)
        _, hist = jax.lax.scan(generation, carry, None, length=generations)
        return hist

    keys = jnp.stack([jax.random.key(int(seed)) for seed in seeds])
    hist = jax.jit(jax.vmap(run))(keys)
    return {k: np.asarray(v, dtype=np.float64) for k, v in hist.items()}


def draw(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    budgets = sorted({b for b, _ in results})
    fig, axes = plt.subplots(len(budgets), 4, figsize=(16, 3.4 * len(budgets)), squeeze=False)
    for row, budget in enumerate(budgets):
        for (b, variant), h in results.items():
            if b != budget:
                continue
            gens = np.arange(1, h["share_lowered"].shape[1] + 1)
            med = np.median(h["reward_q"][:, :, 1], axis=0)
            (line,) = axes[row, 0].plot(gens, med, label=variant)
            axes[row, 0].fill_between(
                gens,
                np.median(h["reward_q"][:, :, 0], axis=0),
                np.median(h["reward_q"][:, :, 2], axis=0),
                color=line.get_color(),
                alpha=0.15,
            )
            axes[row, 1].plot(gens, np.median(h["share_lowered"], axis=0), label=variant)
            for i in range(h["marginal_entropy"].shape[2]):
                axes[row, 2].plot(
                    gens,
                    np.median(h["marginal_entropy"][:, :, i], axis=0),
                    color=line.get_color(),
                    linestyle=("-", "--", ":")[i % 3],
                    label=f"{variant} pose {i + 1}",
                )
            for i in range(h["conditional_entropy"].shape[2]):
                axes[row, 3].plot(
                    gens,
                    np.median(h["conditional_entropy"][:, :, i], axis=0),
                    color=line.get_color(),
                    linestyle=("-", "--")[i % 2],
                    label=f"{variant} T{i + 1}",
                )
        n, nb, g = BUDGETS[budget]
        titles = (
            f"reward over the elites (median, 10-90 %)\n{n} x {g}, {nb} elites",
            "share of elite transitions lowered",
            "marginal entropy per pose (nats)",
            "conditional entropy per table (nats)",
        )
        for ax, title in zip(axes[row], titles, strict=True):
            ax.set_title(title, fontsize=9)
            ax.set_xlabel("generation")
            ax.grid(alpha=0.3)
        axes[row, 2].axhline(np.log(20), color="grey", lw=0.8)
        axes[row, 3].axhline(np.log(20), color="grey", lw=0.8)
        axes[row, 1].set_ylim(0, 1)
        for ax in axes[row]:
            ax.legend(fontsize=6)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        save_figure(fig, path, dpi=90)
    finally:
        plt.close(fig)


def run_diagnosis(
    variants: Sequence[str] = ("literal",),
    budgets: Sequence[str] = ("paper",),
    seeds: Sequence[int] = (0, 1),
    generations: int | None = None,
    out: Path | None = None,
    figure: Path | None = None,
    progress: bool = False,
) -> dict:
    """Diagnostics per (budget, reading); small defaults for tests.

    ``progress``: a bar on stderr over the (budget, reading) cells and a stage
    line before the figure (off by default)."""
    problem = e.GaitProblem.paper()
    results = {}
    bar = _cli.bar(len(budgets) * len(variants), "edaq_diagnosis", quiet=not progress, unit="cell")
    for budget in budgets:
        n, nb, g = BUDGETS[budget]
        for variant in variants:
            bar.set_postfix_str(f"{budget} {variant}")
            results[(budget, variant)] = diagnose(
                variant, problem, n, nb, generations or g, list(seeds)
            )
            bar.update(1)
    bar.close()
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        flat = {f"{b}/{v}/{k}": a for (b, v), h in results.items() for k, a in h.items()}
        write_npz_atomic(out / "diagnosis.npz", flat)
        summary = {
            f"{b}/{v}": {
                "final_marginal_entropy_median": np.median(
                    h["marginal_entropy"][:, -1], 0
                ).tolist(),
                "final_conditional_entropy_median": np.median(
                    h["conditional_entropy"][:, -1], 0
                ).tolist(),
                "share_lowered_mean": float(np.mean(h["share_lowered"])),
                "reward_median": float(np.median(h["reward_q"][:, :, 1])),
                "final_best_cost_median": float(np.median(h["best_cost"][:, -1])),
            }
            for (b, v), h in results.items()
        }
        write_text_atomic(out / "diagnosis.json", json.dumps(summary, indent=1))
    if figure is not None:
        _cli.stage(quiet=not progress)(f"edaq_diagnosis: drawing {figure} ...")
        draw(results, Path(figure))
    return results


def main(argv: Sequence[str] | None = None) -> int:
    parser = OneLineParser(
        prog="edaq_diagnosis.py", description="Diagnose EDA_Q's table updates on the gait problem."
    )
    _cli.add_version(parser)
    _cli.add_quiet(parser)
    parser.add_argument(
        "--variants",
        type=_cli.name_list("readings", tuple(READINGS)),
        default=["literal", e.strategies.edaq.DEFAULT_VARIANT],
        help="comma list of readings (default: literal and the default reading)",
    )
    parser.add_argument(
        "--budgets",
        type=_cli.name_list("budgets", tuple(BUDGETS)),
        default=list(BUDGETS),
        help="paper, large",
    )
    parser.add_argument("--seeds", type=integer, default=10, help="seeds 0..N-1 (default 10)")
    parser.add_argument("--out", type=Path, default=Path("runs/edaq_diagnosis"))
    parser.add_argument(
        "--update-docs", action="store_true", help=f"write {FIGURE.relative_to(REPO)}"
    )
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds: {args.seeds}; allowed: an integer >= 1")
    t0 = time.perf_counter()
    variants = list(dict.fromkeys(args.variants))
    run_diagnosis(
        variants,
        args.budgets,
        range(args.seeds),
        out=args.out,
        figure=FIGURE if args.update_docs else args.out / "edaq_diagnosis.png",
        progress=not args.quiet,
    )
    print((args.out / "diagnosis.json").read_text())
    print(f"{time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
