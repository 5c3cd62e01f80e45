"""Run a strategy on a problem: one generation, a fused scan, chunks.

The key schedule makes every path give the same numbers::

    init_key, key = split(key)           # init_run
    state = strategy.init(init_key, params)
    per generation (step):
        key, ask_key, tell_key = split(key, 3)
        population, state = strategy.ask(ask_key, state, params)
        fitness, aux = problem.population_cost_and_aux(population)
        state, metrics = strategy.tell(tell_key, population, fitness, state, params, aux=aux)

so ``optimize(..., num_generations=G)``, ``run_generations`` called on chunks
that add up to G, and a Python loop over ``step`` agree.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from edaq_jax._checks import FieldTypeError, check_count, describe
from edaq_jax._pytree import pytree_dataclass
from edaq_jax.search.sweep_table import check_params
from edaq_jax.strategies.base import Strategy, box_shape, problem_bounds

__all__ = [
    "OptimizeResult",
    "RunCarry",
    "as_problem_shape",
    "check_problem",
    "check_run",
    "check_strategy",
    "concatenate_histories",
    "finish",
    "init_run",
    "key_batch",
    "optimize",
    "run_generations",
    "step",
]


@pytree_dataclass
class RunCarry:
    """What passes from one generation to the next.

    Attributes:
      state: the strategy's state.
      key: the PRNG key the next generation splits.
    """

    state: Any
    key: jax.Array


@pytree_dataclass
class OptimizeResult:
    """Outcome of a run.

    Attributes:
      history: dict of (G,) arrays, one entry per ``tell`` metric:
        ``best_cost`` (best so far: never increasing under penalty
        selection; under feasibility-first it can rise once, when the first
        feasible sample replaces an infeasible best), ``gen_best``,
        ``gen_mean``, ``entropy``, ``feasible_fraction`` (and any
        strategy-specific extras).
      best_key_poses: (Nm, Nq) radians, the best sample seen (in the shape of
        the problem's box: (D,) for a flat one).
      best_cost: () its cost (+inf if no evaluation was finite).
      final_state: the strategy state after the last generation.
      report: ``problem.evaluate(best_key_poses)``.
    """

    history: dict
    best_key_poses: jax.Array
    best_cost: jax.Array
    final_state: Any
    report: Any


class _ByIdentity:
    """Hashable handle on a problem for ``jax.jit`` static arguments.

    Problems hold arrays and need not be hashable; the compiled run is cached
    per problem object (a new, equal problem object compiles again).
    """

    __slots__ = ("value",)

    def __init__(self, value: Any) -> None:
        self.value = value

    def __hash__(self) -> int:
        return id(self.value)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _ByIdentity) and other.value is self.value


def _check_shapes(strategy: Strategy, problem: Any) -> None:
    lower, _ = problem_bounds(problem)
    shape = getattr(strategy, "shape", None)
    if shape is not None and tuple(shape) != box_shape(lower.shape):
        raise ValueError(
            f"strategy {type(strategy).__name__} has key-pose shape {tuple(shape)}: must equal "
            f"the problem's bounds shape {lower.shape}"
            + (f" (as {box_shape(lower.shape)})" if lower.ndim == 1 else "")
        )


def as_problem_shape(problem: Any, x: jax.Array, lead: int = 1) -> jax.Array:
    """``x`` (``lead`` leading axes, then the strategy's (Nm, Nq)) in the shape of
    the problem's box: a problem with a flat (D,) box gets (..., D), not the
    strategy's (..., D, 1); any other box is unchanged."""
    shape = np.shape(problem.lower)
    return x if x.shape[lead:] == shape else x.reshape(x.shape[:lead] + shape)


_STRATEGY_METHODS = ("default_params", "init", "ask", "tell")
# What a run's generations call; ``optimize`` (its report) also calls evaluate.
_PROBLEM_METHODS = ("lower", "upper", "population_cost_and_aux")


def key_batch(key: Any) -> tuple[jax.Array, bool]:
    """``key`` as an array of keys with a leading batch axis, and whether it had one.

    One key (``jax.random.key(0)``: shape (), or a raw ``PRNGKey``: (2,)) or a
    batch (S,) of them (``jax.random.split(key, S)``: (S,), raw (S, 2)).

    Raises:
      ValueError: any other shape.
    """
    key = jnp.asarray(key)
    typed = jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
    single = 0 if typed else 1
    if key.ndim not in (single, single + 1) or (not typed and key.shape[-1:] != (2,)):
        allowed = "() or (S,)" if typed else "(2,) or (S, 2)"
        raise ValueError(
            f"key has shape {key.shape}: must be one PRNG key or a batch of S keys, shape "
            f"{allowed} (jax.random.key(seed), jax.random.split(key, S))"
        )
    batched = key.ndim == single + 1
    return (key if batched else key[None]), batched


def check_strategy(strategy: Any) -> Strategy:
    """``strategy``, or ``FieldTypeError`` if it lacks the protocol's methods."""
    if isinstance(strategy, type) or not all(hasattr(strategy, m) for m in _STRATEGY_METHODS):
        raise FieldTypeError(
            f"strategy = {describe(strategy)}: must be a strategy object with "
            f"{', '.join(_STRATEGY_METHODS)} (e.g. EDAQ.from_problem(problem))"
        )
    return strategy


def check_problem(problem: Any, *, report: bool = False) -> Any:
    """``problem``, or ``FieldTypeError`` if it lacks what a run calls (with
    ``report``, also ``evaluate``, which ``optimize``'s report calls)."""
    methods = _PROBLEM_METHODS + (("evaluate",) if report else ())
    if isinstance(problem, type) or not all(hasattr(problem, m) for m in methods):
        raise FieldTypeError(
            f"problem = {describe(problem)}: must be a problem with "
            f"{', '.join(methods)} (a GaitProblem, e.g. GaitProblem.paper())"
        )
    return problem


def check_run(strategy: Any, problem: Any, params: Any) -> Any:
    """The checks of a run's arguments, before anything is traced: the
    strategy, the problem, their shapes and the params (``check_params``,
    the check ``optimize_sweep`` applies). Returns the params (the
    strategy's defaults for None)."""
    check_strategy(strategy)
    check_problem(problem)
    _check_shapes(strategy, problem)
    return check_params(strategy, params)


def init_run(strategy: Strategy, problem: Any, key: jax.Array, params: Any = None) -> RunCarry:
    """Initial carry: ``strategy.init`` on the first half of ``key``.

    Args:
      key: PRNG key of the whole run.
      params: strategy params; ``None`` means ``strategy.default_params()``.
        Concrete values are checked (``check_run``); traced ones (a sweep's
        lanes) are not.
    """
    params = check_run(strategy, problem, params)
    init_key, run_key = jax.random.split(key)
    return RunCarry(state=strategy.init(init_key, params), key=run_key)


def step(
    strategy: Strategy, problem: Any, carry: RunCarry, params: Any
) -> tuple[RunCarry, dict[str, jax.Array]]:
    """One generation: ask, evaluate the population in one call, tell.

    Returns:
      the next carry and the generation's metrics (scalars).
    """
    next_key, ask_key, tell_key = jax.random.split(carry.key, 3)
    population, state = strategy.ask(ask_key, carry.state, params)
    fitness, aux = problem.population_cost_and_aux(as_problem_shape(problem, population))
    state, metrics = strategy.tell(tell_key, population, fitness, state, params, aux=aux)
    return RunCarry(state=state, key=next_key), metrics


@functools.partial(jax.jit, static_argnames=("strategy", "problem_ref", "num"))
def _run_generations_jit(
    strategy: Strategy, problem_ref: _ByIdentity, carry: RunCarry, params: Any, num: int
) -> tuple[RunCarry, dict[str, jax.Array]]:
    def body(c: RunCarry, _: None) -> tuple[RunCarry, dict[str, jax.Array]]:
        return step(strategy, problem_ref.value, c, params)

    return jax.lax.scan(body, carry, None, length=num)


def run_generations(
    strategy: Strategy, problem: Any, carry: RunCarry, params: Any, num: int
) -> tuple[RunCarry, dict[str, jax.Array]]:
    """``num`` generations in one jitted ``lax.scan``.

    Compiles once per (strategy, problem object, num, input shapes); call it
    repeatedly with the same chunk length to run, report and checkpoint
    between chunks.

    Returns:
      the carry after the chunk and the history chunk, a dict of (num,) arrays.
    """
    num = check_count("num_generations", num, 0)
    if params is None:
        params = strategy.default_params()
    return _run_generations_jit(strategy, _ByIdentity(problem), carry, params, num)


def concatenate_histories(chunks: Sequence[Mapping[str, jax.Array]]) -> dict[str, jax.Array]:
    """Join history chunks along the generation axis."""
    if not chunks:
        raise ValueError("chunks = []: must hold at least one history chunk")
    return {name: jnp.concatenate([c[name] for c in chunks]) for name in chunks[0]}


def finish(
    problem: Any,
    carry: RunCarry,
    history: Mapping[str, jax.Array] | Sequence[Mapping[str, jax.Array]],
) -> OptimizeResult:
    """Assemble the result; evaluates the best gait with ``problem.evaluate``.

    Args:
      history: one history dict, or a sequence of chunks in run order.
    """
    if not isinstance(history, Mapping):
        history = concatenate_histories(history)
    state = carry.state
    best = as_problem_shape(problem, state.best_key_poses, 0)
    return OptimizeResult(
        history=dict(history),
        best_key_poses=best,
        best_cost=state.best_cost,
        final_state=state,
        report=problem.evaluate(best),
    )


def optimize(
    strategy: Strategy,
    problem: Any,
    key: jax.Array,
    params: Any = None,
    num_generations: int = 100,
) -> OptimizeResult:
    """Run ``strategy`` on ``problem`` for ``num_generations`` in one fused scan.

    Args:
      strategy: e.g. ``EDAQ.from_problem(problem)``.
      problem: has ``lower``, ``upper``, ``population_cost_and_aux`` and
        ``evaluate``.
      key: one PRNG key, or a batch (S,) of keys (``jax.random.split(key, S)``):
        the S runs are one vmapped, compiled call and every array of the
        result (the report too) has a leading axis S; lane s equals
        ``optimize`` with ``key[s]`` to float rounding (the batched
        population costs may round differently, as in ``hybrid``).
        The same key gives the same result.
      params: strategy params; ``None`` means the strategy's defaults.
        Checked as ``optimize_sweep`` checks them (``check_params``: the
        strategy's params type, every value real, finite and in
        ``HYPERPARAMETER_RANGES``) where concrete; traced values pass.
      num_generations: G >= 1 (paper: 100).

    Raises:
      FieldTypeError: a strategy or problem without the methods a run calls,
        params of another strategy, a value of the wrong type.
      ValueError: num_generations < 1, a hyperparameter out of range, a
        strategy whose shape differs from the problem's bounds.
    """
    num_generations = check_count("num_generations", num_generations)
    check_problem(problem, report=True)
    params = check_run(strategy, problem, params)
    keys, batched = key_batch(key)
    if not batched:
        carry = init_run(strategy, problem, keys[0], params)
        carry, history = run_generations(strategy, problem, carry, params, num_generations)
        return finish(problem, carry, history)
    carry, history = _run_batch_jit(strategy, _ByIdentity(problem), keys, params, num_generations)
    state = carry.state
    # One report per lane, outside the vmap: a problem's evaluate may be
    # eager Python (SyntheticProblem's returns floats), and each lane's report
    # is then exactly the single run's for its best gait.
    bests = as_problem_shape(problem, state.best_key_poses)
    reports = [problem.evaluate(best) for best in bests]
    return OptimizeResult(
        history=dict(history),
        best_key_poses=bests,
        best_cost=state.best_cost,
        final_state=state,
        report=jax.tree_util.tree_map(lambda *lanes: jnp.stack(lanes), *reports),
    )


@functools.partial(jax.jit, static_argnames=("strategy", "problem_ref", "num"))
def _run_batch_jit(
    strategy: Strategy, problem_ref: _ByIdentity, keys: jax.Array, params: Any, num: int
) -> tuple[RunCarry, dict[str, jax.Array]]:
    """S runs of ``num`` generations, one per key, vmapped in one compile."""

    def one(key: jax.Array) -> tuple[RunCarry, dict[str, jax.Array]]:
        carry = init_run(strategy, problem_ref.value, key, params)
        return _run_generations_jit(strategy, problem_ref, carry, params, num)

    return jax.vmap(one)(keys)
