"""The EDA_Q -> gradient hybrid and its budget in cost-evaluation equivalents.

``hybrid`` runs EDA_Q (``edaq_jax.optimize``) and refines its elites
(``edaq_jax.search.refine``), and accounts for the whole budget in
cost-evaluation equivalents (``Budget``, ``count_budget``: one
value-and-gradient = ``gradient_cost_ratio`` evaluations, counted from XLA's
operation counts).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from edaq_jax._checks import FieldTypeError, check_count, describe
from edaq_jax._pytree import pytree_dataclass, static_field
from edaq_jax.biped.problem import GaitProblem, gait_report
from edaq_jax.search.fused import OptimizeResult, _ByIdentity, check_run, key_batch, optimize
from edaq_jax.search.gradient import (
    _population_cost,
    _population_value_and_grad,
    impact_branch,
)
from edaq_jax.search.refine import (
    DEFAULT_PARAMETERIZATION,
    DEFAULT_PENALTY_SCHEDULE,
    RefineResult,
    refine,
)
from edaq_jax.strategies.base import level_grid, levels_to_angles
from edaq_jax.strategies.edaq import EDAQ

__all__ = [
    "RATIO_BATCH",
    "RATIO_METHODS",
    "Budget",
    "HybridResult",
    "count_budget",
    "final_population",
    "gradient_cost_ratio",
    "hybrid",
    "interleaved_medians",
]

# Budget -------------------------------------------------------------------

_RATIO_CACHE: dict[tuple, float] = {}
# The batch at which the ratio is counted: XLA's operation count of both
# programs grows linearly with it, so the ratio does not depend on it.
RATIO_BATCH = 16


def _flops(fn: Callable, *args: Any) -> float:
    """XLA's operation count of ``fn(*args)``, from the lowered (unoptimised) program."""
    return _count(jax.jit(fn).lower(*args).cost_analysis())


def _compiled_flops(fn: Callable, *args: Any) -> float:
    """XLA's operation count of ``fn(*args)``, from the compiled (optimised) program.

    Counts what XLA's fusion recomputes (a value copied into several loops
    is counted in each), so it is nearer the wall-time ratio than the
    lowered count; it depends on the jax/XLA build and backend.
    """
    return _count(jax.jit(fn).lower(*args).compile().cost_analysis())


def interleaved_medians(
    fns: tuple[Callable[[], Any], ...], repeats: int, min_time_s: float = 0.0, max_rounds: int = 50
) -> tuple[float, ...]:
    """Median wall times (s) of no-argument calls made alternately, one of each per round.

    At least ``repeats`` rounds, more until ``min_time_s`` has passed (at
    most ``max_rounds``); each call's result is waited for.  Alternating the
    calls exposes them to the same load, so their ratio is fair on a busy
    machine.  The caller warms them up (compiles) first.
    """
    times: list[list[float]] = [[] for _ in fns]
    start = time.perf_counter()
    while len(times[0]) < repeats or (
        time.perf_counter() - start < min_time_s and len(times[0]) < max_rounds
    ):
        for fn, out in zip(fns, times, strict=True):
            t = time.perf_counter()
            jax.block_until_ready(fn())
            out.append(time.perf_counter() - t)
    return tuple(float(np.median(t)) for t in times)


def _count(analysis: Any) -> float:
    if isinstance(analysis, list):  # older jax: one dict per computation
        analysis = analysis[0]
    return float(analysis.get("flops", 0.0)) + float(analysis.get("transcendentals", 0.0))


def _in_bounds_batch(problem: GaitProblem, batch_size: int, dtype: Any) -> jax.Array:
    lower = jnp.asarray(problem.lower, dtype)
    upper = jnp.asarray(problem.upper, dtype)
    u = jax.random.uniform(jax.random.key(0), (batch_size,) + problem.key_poses_shape, dtype)
    return lower + (upper - lower) * u


RATIO_METHODS = ("flops", "compiled", "measured")


def gradient_cost_ratio(
    problem: GaitProblem,
    batch_size: int = RATIO_BATCH,
    *,
    method: str = "flops",
    repeats: int = 20,
    refresh: bool = False,
) -> float:
    """One value-and-gradient in cost-evaluation equivalents, counted deterministically.

    The ratio of XLA's operation counts (flops plus transcendentals, from
    its cost analysis of the lowered programs) of ``population_value_and_grad``
    and of the fused population cost (``GaitProblem.population_cost``) on
    the same batch of ``batch_size`` gaits.  It depends on the code and the
    dtype only, never on the machine or its load, which is what a budget
    compared across runs needs; the ratio of wall times differs from it by
    how well XLA fuses each program, and ``python -m edaq_jax.bench``
    measures that (``grad_ratio``, interleaved medians) beside it
    (docs/differentiable.md gives both).  Both counts grow linearly with the
    batch, so the ratio barely depends on it.  Cached once per process,
    backend, dtype, batch size and problem (its gait and weights decide the
    programs: a dense cost or a weighted impact counts differently);
    ``refresh=True`` counts again.

    Args:
      problem: the problem whose programs are counted.
      batch_size: gaits per call.
      method: ``"flops"`` (default, what ``hybrid`` counts with): the
        lowered programs' operation counts, as above; ``"compiled"``: the
        optimised programs' counts, which include what XLA's fusion
        recomputes (deterministic for one jax/XLA build and backend, and
        nearer the wall-time ratio); ``"measured"``: the ratio of the median
        wall times of the two compiled programs called alternately
        ``repeats`` times after a warm-up (depends on the machine and its
        load: not for budgets compared across runs).
      repeats: calls of each program for ``"measured"``.
      refresh: count (or measure) again instead of returning the cached value.

    Returns:
      the ratio (> 0).
    """
    batch_size = check_count("batch_size", batch_size)
    if method not in RATIO_METHODS:
        raise ValueError(
            f"gradient_cost_ratio.method = {method!r}: must be one of {', '.join(RATIO_METHODS)}"
        )
    if method == "measured":
        repeats = check_count("repeats", repeats)
    dtype = jnp.result_type(float)
    cache_key = (
        method,
        repeats if method == "measured" else None,
        jax.default_backend(),
        str(dtype),
        batch_size,
        repr(problem.gait),
        repr(problem.weights),
    )
    if not refresh and cache_key in _RATIO_CACHE:
        return _RATIO_CACHE[cache_key]
    batch = _in_bounds_batch(problem, batch_size, dtype)
    # The program population_value_and_grad runs for this problem (without
    # the impact branch where its weight is 0).
    vg = functools.partial(_population_value_and_grad, impact_branch=impact_branch(problem))
    if method == "measured":
        on_device = jax.tree.map(jnp.asarray, problem)
        calls = tuple(
            functools.partial(jax.jit(f), on_device, batch) for f in (vg, _population_cost)
        )
        for call in calls:  # compile and warm up
            jax.block_until_ready(call())
        t_vg, t_cost = interleaved_medians(calls, repeats)
        ratio = t_vg / t_cost
    else:
        count = _flops if method == "flops" else _compiled_flops
        ratio = count(vg, problem, batch) / count(_population_cost, problem, batch)
    if not (math.isfinite(ratio) and ratio > 0):  # pragma: no cover - XLA always counts
        raise RuntimeError(f"gradient_cost_ratio: {method} gave {ratio!r}")
    _RATIO_CACHE[cache_key] = float(ratio)
    return float(ratio)


@dataclasses.dataclass(frozen=True)
class Budget:
    """Evaluation budget of a hybrid run, in cost-evaluation equivalents.

    Attributes:
      eda_evaluations: num_generations * population_size (per run).
      rank_evaluations: cost evaluations to rank the final population
        (population_size when it is re-derived, else 0).
      gradient_steps: refine_steps * num_refined value-and-gradient calls.
      gradient_cost_ratio: one value-and-gradient in evaluations
        (``gradient_cost_ratio``: XLA's operation counts, deterministic).
      gradient_equivalents: gradient_steps * gradient_cost_ratio.
      total_equivalents: eda_evaluations + rank_evaluations +
        gradient_equivalents (refine's step 0 evaluates each start with the
        gradient, so it adds no plain cost evaluations).
      num_runs: how many independent runs (seeds) this budget is for; the
        counts above are per run.
    """

    eda_evaluations: int
    rank_evaluations: int
    gradient_steps: int
    gradient_cost_ratio: float
    gradient_equivalents: float
    total_equivalents: float
    num_runs: int = 1

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


def count_budget(
    num_generations: int,
    population_size: int,
    refine_steps: int,
    num_refined: int,
    ratio: float,
    *,
    rank_evaluations: int = 0,
    num_runs: int = 1,
) -> Budget:
    """The budget of EDA_Q then refinement, in cost-evaluation equivalents.

    Args:
      num_generations, population_size: the EDA run.
      refine_steps: gradient steps per refined gait; num_refined: how many.
      ratio: ``gradient_cost_ratio(problem)``.
      rank_evaluations: evaluations to rank the final population (hybrid:
        population_size when it refines final-population elites, else 0).
    """
    for name, v in (
        ("num_generations", num_generations),
        ("population_size", population_size),
        ("refine_steps", refine_steps),
        ("num_refined", num_refined),
    ):
        check_count(name, v, 0)
    if isinstance(ratio, (bool, np.bool_)) or not isinstance(
        ratio, (int, float, np.integer, np.floating)
    ):
        raise FieldTypeError(f"ratio = {describe(ratio)}: must be a finite number > 0")
    if not (math.isfinite(ratio) and ratio > 0):
        raise ValueError(f"ratio = {ratio!r}: must be a finite number > 0")
    eda = int(num_generations) * int(population_size)
    grad_steps = int(refine_steps) * int(num_refined)
    grad_eq = grad_steps * float(ratio)
    return Budget(
        eda_evaluations=eda,
        rank_evaluations=int(rank_evaluations),
        gradient_steps=grad_steps,
        gradient_cost_ratio=float(ratio),
        gradient_equivalents=grad_eq,
        total_equivalents=eda + int(rank_evaluations) + grad_eq,
        num_runs=int(num_runs),
    )


# Hybrid -------------------------------------------------------------------


def final_population(strategy: EDAQ, state: Any) -> jax.Array:
    """The last generation's population, re-derived from the levels in the state.

    Args:
      strategy: EDA_Q (or any strategy with ``lower``, ``upper`` and
        ``num_levels``); state: its state, holding ``levels`` (..., N, 3, 6).

    Returns:
      (..., N, 3, 6) key poses, rad.
    """
    grid = level_grid(strategy.lower, strategy.upper, strategy.num_levels)
    return levels_to_angles(state.levels, grid)


@functools.partial(
    jax.jit, static_argnames=("strategy", "problem_ref", "num_generations", "num_refine")
)
def _eda_and_starts(
    strategy: Any,
    problem_ref: _ByIdentity,
    keys: jax.Array,
    params: Any,
    num_generations: int,
    num_refine: int,
) -> tuple[OptimizeResult, jax.Array, jax.Array]:
    """EDA_Q over a batch of keys (one vmap) and the starts to refine, in one compile."""
    problem = problem_ref.value

    def one(key: jax.Array) -> tuple[OptimizeResult, jax.Array, jax.Array]:
        eda = optimize(strategy, problem, key, params, num_generations)
        best = eda.best_key_poses[None]
        best_cost = eda.best_cost[None]
        if num_refine == 0:
            return eda, best, best_cost
        population = final_population(strategy, eda.final_state).astype(best.dtype)
        pop_cost = jax.vmap(lambda x: gait_report(problem, x).cost)(population)
        order = jnp.argsort(jnp.where(jnp.isfinite(pop_cost), pop_cost, jnp.inf))[:num_refine]
        starts = jnp.concatenate([best, population[order]])
        return eda, starts, jnp.concatenate([best_cost, pop_cost[order]])

    return jax.vmap(one)(keys)


@pytree_dataclass
class HybridResult:
    """Outcome of ``hybrid``; with a batch of keys every array has a leading seed axis.

    Attributes:
      best_key_poses: (..., 3, 6) the best refined gait.
      best_cost: (...) its cost.
      eda: the ``OptimizeResult`` of EDA_Q (``eda.best_cost`` is the cost
        before refinement).
      starts: (..., K, 3, 6) the refined starting gaits: the best so far,
        then the best ``num_refine`` of the final population.
      start_costs: (..., K) their costs.
      refined: ``RefineResult`` with leading axes (..., K).
      budget: ``Budget`` (per run), static.
    """

    best_key_poses: jax.Array
    best_cost: jax.Array
    eda: OptimizeResult
    starts: jax.Array
    start_costs: jax.Array
    refined: RefineResult
    budget: Budget = static_field()

    @property
    def history(self) -> dict:
        """EDA_Q's per-generation history and the refinement's per-step history."""
        return {"eda": self.eda.history, "refine": self.refined.history}


def hybrid(
    problem: GaitProblem,
    key: jax.Array,
    strategy: EDAQ | None = None,
    params: Any = None,
    num_generations: int = 100,
    refine_steps: int = 100,
    num_refine: int | None = None,
    *,
    optimizer: optax.GradientTransformation | None = None,
    parameterization: str = DEFAULT_PARAMETERIZATION,
    penalty_schedule: float | Callable[[jax.Array], jax.Array] | None = DEFAULT_PENALTY_SCHEDULE,
    ratio: float | None = None,
) -> HybridResult:
    """EDA_Q, then gradient refinement of its elites.

    The refined starts are the best gait so far and the ``num_refine`` best of
    the final population (default: the strategy's ``num_elites``, the paper's
    Nb; 0 refines the best so far only). The final population is re-derived
    from the levels in EDA_Q's state and evaluated once to rank it.

    Args:
      key: one PRNG key, or a batch (S,) of keys: the S EDA_Q runs are one
        vmapped call and all their starts one ``refine`` call.
      strategy: default ``EDAQ.from_problem(problem)``; params: its params.
      refine_steps: gradient steps per start (0: EDA_Q only).
      ratio: one value-and-gradient in cost evaluations, for the budget
        (default: ``gradient_cost_ratio(problem)``, the deterministic ratio
        of XLA's operation counts, once per process).

    Returns:
      ``HybridResult``, whose ``budget`` counts per run in evaluation
      equivalents.
    """
    if not isinstance(problem, GaitProblem):
        raise FieldTypeError(
            f"problem = {describe(problem)}: must be a GaitProblem (e.g. GaitProblem.paper())"
        )
    if strategy is None:
        strategy = EDAQ.from_problem(problem)
    num_generations = check_count("num_generations", num_generations)
    params = check_run(strategy, problem, params)
    refine_steps = check_count("refine_steps", refine_steps, 0)
    derive = hasattr(strategy, "num_levels")
    if num_refine is None:
        num_refine = getattr(strategy, "num_elites", 0) if derive else 0
    if isinstance(num_refine, bool) or not isinstance(num_refine, (int, np.integer)):
        raise ValueError(f"num_refine = {num_refine!r}: must be an integer >= 0")
    if not 0 <= num_refine <= strategy.population_size:
        raise ValueError(
            f"num_refine = {num_refine}: must be in [0, population_size = "
            f"{strategy.population_size}]"
        )
    if num_refine > 0 and not derive:
        raise ValueError(
            f"num_refine = {num_refine}: strategy {type(strategy).__name__} keeps no "
            "population levels in its state; use num_refine=0 (refine the best so far)"
        )
    keys, batched = key_batch(key)
    if params is None:
        params = strategy.default_params()
    eda, starts, start_costs = _eda_and_starts(
        strategy, _ByIdentity(problem), keys, params, num_generations, num_refine
    )
    if not batched:
        eda, starts, start_costs = jax.tree_util.tree_map(
            lambda a: a[0], (eda, starts, start_costs)
        )

    if refine_steps > 0:
        refined = refine(
            problem,
            starts,
            optimizer,
            refine_steps,
            parameterization=parameterization,
            penalty_schedule=penalty_schedule,
        )
        if ratio is None:
            ratio = gradient_cost_ratio(problem)
    else:
        refined = RefineResult(
            key_poses=starts,
            cost=start_costs,
            initial_cost=start_costs,
            history={},
            final_key_poses=starts,
        )
        ratio = 1.0 if ratio is None else ratio
    costs = jnp.where(jnp.isfinite(refined.cost), refined.cost, jnp.inf)
    i = jnp.argmin(costs, axis=-1)
    best_key_poses = jnp.take_along_axis(refined.key_poses, i[..., None, None, None], axis=-3)
    budget = count_budget(
        num_generations,
        strategy.population_size,
        refine_steps,
        starts.shape[-3] if refine_steps > 0 else 0,
        ratio,
        rank_evaluations=strategy.population_size if num_refine > 0 else 0,
        num_runs=int(keys.shape[0]),
    )
    return HybridResult(
        best_key_poses=best_key_poses[..., 0, :, :],
        best_cost=jnp.take_along_axis(costs, i[..., None], axis=-1)[..., 0],
        eda=eda,
        starts=starts,
        start_costs=start_costs,
        refined=refined,
        budget=budget,
    )
