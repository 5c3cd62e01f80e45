"""Random search: uniform samples in the joint-limit box, the equal-budget floor."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import jax
import jax.numpy as jnp

from edaq_jax._pytree import pytree_dataclass
from edaq_jax.strategies.base import (
    BoxStrategy,
    float_dtype,
    generation_metrics,
    sanitize_fitness,
    update_best,
)


@pytree_dataclass
class RandomSearchParams:
    """Random search has no hyperparameters."""


@pytree_dataclass
class RandomSearchState:
    """Attributes:
    best_cost, best_key_poses (Nm, Nq), generation: as in ``EDAQState``.
    """

    best_cost: jax.Array
    best_key_poses: jax.Array
    generation: jax.Array


@dataclasses.dataclass(frozen=True)
class RandomSearch(BoxStrategy):
    """Uniform continuous sampling in [lower, upper] (immutable config).

    Attributes:
      lower, upper: (Nm, Nq) joint limits in radians (stored as tuples).
      population_size: N samples per generation.
    """

    def default_params(self) -> RandomSearchParams:
        return RandomSearchParams()

    def init(self, key: jax.Array, params: RandomSearchParams) -> RandomSearchState:
        del key, params
        lower, upper = self.bounds()
        return RandomSearchState(
            best_cost=jnp.asarray(jnp.inf, dtype=float_dtype()),
            best_key_poses=0.5 * (lower + upper),
            generation=jnp.asarray(0, dtype=jnp.int32),
        )

    def ask(
        self, key: jax.Array, state: RandomSearchState, params: RandomSearchParams
    ) -> tuple[jax.Array, RandomSearchState]:
        """population (N, Nm, Nq) radians, uniform in the box."""
        del params
        lower, upper = self.bounds()
        shape = (self.population_size, *self.shape)
        population = jax.random.uniform(key, shape, dtype=lower.dtype, minval=lower, maxval=upper)
        return population, state

    def tell(
        self,
        key: jax.Array,
        population: jax.Array,
        fitness: jax.Array,
        state: RandomSearchState,
        params: RandomSearchParams,
        *,
        aux: Mapping[str, jax.Array] | None = None,
    ) -> tuple[RandomSearchState, dict[str, jax.Array]]:
        """Track the best so far; the entropy metric is 0 (no model)."""
        del key, params
        fitness, finite = sanitize_fitness(fitness, self.population_size)
        best_cost, best_key_poses, gen_best = update_best(
            state.best_cost, state.best_key_poses, population, fitness, finite
        )
        new_state = RandomSearchState(
            best_cost=best_cost, best_key_poses=best_key_poses, generation=state.generation + 1
        )
        metrics = generation_metrics(
            fitness, finite, aux, best_cost, gen_best, jnp.zeros((), dtype=fitness.dtype)
        )
        return new_state, metrics
