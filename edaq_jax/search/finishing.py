"""The phases after a run's generations: the gradient refinement and the polish.

``refine_phase`` is the EDA -> gradient hybrid of ``--refine-steps``
(``edaq_jax.search.refine.refine`` from the best gait and the final elites);
``polish_phase`` the SLSQP polish of ``--polish-iterations``
(``edaq_jax.search.polish``). Each returns the run's ``RunOutcome`` with its
record (``refine``, ``polish``) and, when it found a better gait, that gait.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from edaq_jax.biped.cost import DENSE_CONSTRAINTS
from edaq_jax.biped.problem import GaitProblem
from edaq_jax.io.progress import phase
from edaq_jax.io.results import RunOutcome, numpy_report
from edaq_jax.io.run_settings import RunConfig
from edaq_jax.search.strategy_setup import RunSetup

__all__ = ["polish_phase", "refine_phase"]

logger = logging.getLogger(__name__)


def refine_phase(
    run: RunOutcome,
    setup: RunSetup,
    state: Any,
    problem: GaitProblem,
    config: RunConfig,
    progress: bool = False,
) -> RunOutcome:
    """The hybrid: gradient refinement of the best gait and the final elites.

    Starts: the best so far, plus the ``num_elites`` best of the final
    population for strategies that keep its levels (EDA_Q, UMDA).  The
    budget is counted in evaluation equivalents with the measured ratio of
    one value-and-gradient to one cost evaluation.  ``progress``: the phase's
    elapsed-time line on stderr (``phase``).
    """
    strategy = setup.strategy
    ranked = hasattr(strategy, "num_levels") and hasattr(state, "levels")
    message = (
        f"refinement: {'ranking the final population, then ' if ranked else ''}compiling "
        f"and running {config.refine_steps} gradient steps from "
        f"{1 + (strategy.num_elites if ranked else 0)} starts, then measuring a gradient's "
        "cost against a cost evaluation ..."
    )
    with phase(message, "refinement", progress):
        return _refine(run, setup, state, problem, config, ranked)


def _refine(
    run: RunOutcome,
    setup: RunSetup,
    state: Any,
    problem: GaitProblem,
    config: RunConfig,
    ranked: bool,
) -> RunOutcome:
    from edaq_jax.search.hybrid import final_population, gradient_cost_ratio
    from edaq_jax.search.refine import refine

    strategy = setup.strategy
    starts = [np.asarray(run.best_key_poses)[None]]
    ranking = 0
    if ranked:
        population = final_population(strategy, state)
        costs = np.asarray(problem.population_cost(population))
        order = np.argsort(np.where(np.isfinite(costs), costs, np.inf), kind="stable")
        starts.append(np.asarray(population)[order[: strategy.num_elites]])
        ranking = len(costs)
    starts = jnp.asarray(np.concatenate(starts), dtype=jnp.asarray(run.best_key_poses).dtype)
    t0 = time.perf_counter()
    refined = refine(problem, starts, steps=config.refine_steps)
    jax.block_until_ready(refined.cost)
    refine_time_s = time.perf_counter() - t0
    costs = np.asarray(refined.cost)
    i = int(np.argmin(np.where(np.isfinite(costs), costs, np.inf)))
    t0 = time.perf_counter()
    ratio = gradient_cost_ratio(problem)
    ratio_time_s = time.perf_counter() - t0
    best = np.asarray(refined.key_poses[i])
    num_starts = int(starts.shape[0])
    step_equivalents = num_starts * ratio  # one value-and-gradient per start and step
    # The phase's own curve: best over every start so far, after each step, on an
    # axis of evaluation equivalents counted from the start of the run.
    step_best = np.minimum.accumulate(
        np.nanmin(np.asarray(refined.history["best_cost"], np.float64).reshape(num_starts, -1), 0)
    )
    info = {
        "steps": config.refine_steps,
        "num_starts": num_starts,
        "eda_best_cost": run.best_cost,
        # Whether the search's own best gait passed the dense check, before
        # any refinement or polish (the summary says so).
        "search_dense_feasible": bool(run.report.dense_feasible),
        "refined_best_cost": float(costs[i]),
        "gradient_cost_ratio": ratio,
        "ranking_evaluations": ranking,
        "evaluation_equivalents": (
            run.evaluations + ranking + config.refine_steps * step_equivalents
        ),
        "history": {
            "best_cost": np.minimum(step_best, run.best_cost),
            "evaluation_equivalents": run.evaluations
            + ranking
            + step_equivalents * np.arange(1, config.refine_steps + 1),
        },
        "run_time_s": refine_time_s,
        "ratio_time_s": ratio_time_s,
    }
    if not costs[i] < run.best_cost:
        return dataclasses.replace(run, refine=info)
    return dataclasses.replace(
        run,
        best_key_poses=best,
        best_cost=float(costs[i]),
        report=numpy_report(problem.evaluate(best)),
        refine=info,
    )


def polish_phase(
    run: RunOutcome,
    problem: GaitProblem,
    config: RunConfig,
    compiling: Any = None,
    progress: bool = False,
) -> RunOutcome:
    """The constrained polish (edaq_jax.search.polish) of the best gait so far.

    Its gait replaces the best when it passes the dense check and the best
    does not, or passes it at a lower cost; the cost is then the penalty
    cost of the problem like every best_cost (no penalty is left), so it may
    be above the infeasible gait's it replaces.  ``compiling``: the polish's
    pass compiling since the run began (``polish.CompileInBackground``), or None.
    ``progress``: a bar on stderr over the SLSQP iterations (it stops at
    convergence, usually well before ``polish_iterations``).
    """
    from tqdm import tqdm

    from edaq_jax.search import polish

    t0 = time.perf_counter()
    if compiling is not None:  # idempotent: the polish's own wait then returns at once
        with phase(
            "polish: waiting for its compile (started with the search) ...",
            "polish compile",
            progress,
        ):
            compiling.result()
    logger.info(
        "polish: SLSQP on the dense check's constraints, up to %d iterations ...",
        config.polish_iterations,
    )
    bar = tqdm(
        total=config.polish_iterations,
        unit="it",
        desc="polish",
        file=sys.stderr,
        disable=not progress,
        dynamic_ncols=True,
    )
    with bar:
        res = polish.polish(
            problem,
            run.best_key_poses,
            max_iterations=config.polish_iterations,
            compiling=compiling,
            callback=lambda: bar.update(1),
        )
    elapsed = time.perf_counter() - t0
    start_dense = bool(run.report.dense_feasible)
    kp = jnp.asarray(res.key_poses, dtype=jnp.asarray(run.best_key_poses).dtype)
    report = numpy_report(problem.evaluate(kp))
    cost = float(report.cost)
    accept = res.dense_feasible and (not start_dense or cost < run.best_cost)
    info = {
        "method": "SLSQP on the dense check's constraints (edaq_jax.search.polish)",
        "iterations": res.iterations,
        "max_iterations": config.polish_iterations,
        "converged": res.converged,
        "message": res.message,
        "objective_start": res.start_objective,
        "objective": res.objective,
        "min_margin": res.min_margin,
        "backoff": polish.DEFAULT_BACKOFF,
        "dense_feasible_start": start_dense,
        # Which dense constraints the gait it started from violates, and by how
        # much (each in its own unit): the summary says why the best changed.
        "dense_violations_start": {
            name: float(run.report.dense_max_violation[name])
            for name in DENSE_CONSTRAINTS
            if not bool(run.report.dense_satisfied[name])
        },
        "dense_feasible": res.dense_feasible,
        "cost_start": run.best_cost,
        "cost": cost,
        "accepted": accept,
        "evaluations": res.evaluations,
        "solve_time_s": res.seconds,
        "time_s": elapsed,
    }
    if not accept:
        return dataclasses.replace(run, polish=info)
    return dataclasses.replace(
        run, best_key_poses=np.asarray(kp), best_cost=cost, report=report, polish=info
    )
