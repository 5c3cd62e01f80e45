"""Random search: uniform samples in the joint-limit box, the equal-budget floor."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import jax
import jax.numpy as jnp

from edaq_jax._pytree import pytree_dataclass
from edaq_jax.strategies.base import (
    BoxStrategy,
    finish_generation,
    no_best_yet,
    sanitize_fitness,
)


@pytree_dataclass
class RandomSearchParams:
    """Random search has no hyperparameters."""


@pytree_dataclass
class RandomSearchState:
    """No model, only the best so far: ``best_cost``, ``best_key_poses``
    (Nm, Nq), ``best_violation`` and ``generation``, as in ``EDAQState``."""

    best_cost: jax.Array
    best_key_poses: jax.Array
    best_violation: jax.Array
    generation: jax.Array


@dataclasses.dataclass(frozen=True)
class RandomSearch(BoxStrategy):
    """Uniform continuous sampling in [lower, upper] (immutable config); its
    fields are ``BoxStrategy``'s: the box and N samples per generation."""

    def default_params(self) -> RandomSearchParams:
        return RandomSearchParams()

    def init(self, key: jax.Array, params: RandomSearchParams) -> RandomSearchState:
        del key, params
        lower, upper = self.bounds()
        return RandomSearchState(
            **no_best_yet(lower, upper),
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

    # The signature of base.Strategy.tell, restated with this strategy's state and
    # params types (a repeat the protocol asks for, not logic to share).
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
        no_model = jnp.zeros((), dtype=fitness.dtype)  # the entropy metric: no model
        violation = self.selection_violation(aux)
        return finish_generation(state, population, fitness, finite, aux, no_model, violation)
