"""Continuous diagonal-Gaussian EDA, a baseline beside the discrete EDAs.

One independent Gaussian per (key pose, joint); samples are clipped to the
joint limits; mean and std move towards the elites' sample mean and std with
learning rate alpha, the std kept above a floor (a fraction of each joint's
range) so the search never freezes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import jax
import jax.numpy as jnp

from edaq_jax._pytree import pytree_dataclass
from edaq_jax.strategies.base import (
    BoxStrategy,
    check_config,
    finish_generation,
    float_dtype,
    gaussian_entropy,
    no_best_yet,
    sanitize_fitness,
    select_elites,
)


@pytree_dataclass
class GaussianEDAParams:
    """Attributes:
    alpha: learning rate of mean and std towards the elite estimates (0.5).
    init_std: initial std as a fraction of each joint's range (0.25).
    std_floor: smallest std as a fraction of each joint's range (0.01).
    """

    alpha: jax.Array
    init_std: jax.Array
    std_floor: jax.Array


@pytree_dataclass
class GaussianEDAState:
    """Attributes:
    mean: (Nm, Nq) radians, inside the limits.
    std: (Nm, Nq) radians, positive.
    best_cost, best_key_poses (Nm, Nq), best_violation, generation: as in
      ``EDAQState``.
    """

    mean: jax.Array
    std: jax.Array
    best_cost: jax.Array
    best_key_poses: jax.Array
    best_violation: jax.Array
    generation: jax.Array


@dataclasses.dataclass(frozen=True)
class GaussianEDA(BoxStrategy):
    """Diagonal-Gaussian EDA (immutable config): ``BoxStrategy``'s box and N,
    and ``num_elites`` (Nb), the best samples the mean and std move towards."""

    num_elites: int = 4

    def _check(self) -> None:
        check_config(type(self).__name__, self.population_size, self.num_elites)

    def default_params(self) -> GaussianEDAParams:
        dtype = float_dtype()
        f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
        return GaussianEDAParams(alpha=f(0.5), init_std=f(0.25), std_floor=f(0.01))

    def init(self, key: jax.Array, params: GaussianEDAParams) -> GaussianEDAState:
        """Mean at the middle of the limits, std ``init_std`` times the range."""
        del key
        lower, upper = self.bounds()
        width = upper - lower
        init_std = jnp.asarray(params.init_std).astype(width.dtype)
        std_floor = jnp.asarray(params.std_floor).astype(width.dtype)
        return GaussianEDAState(
            mean=0.5 * (lower + upper),
            std=jnp.maximum(init_std, std_floor) * width,
            **no_best_yet(lower, upper),
        )

    def ask(
        self, key: jax.Array, state: GaussianEDAState, params: GaussianEDAParams
    ) -> tuple[jax.Array, GaussianEDAState]:
        """population (N, Nm, Nq) radians: mean + std z, clipped to the limits."""
        del params
        lower, upper = self.bounds()
        z = jax.random.normal(key, (self.population_size, *self.shape), dtype=lower.dtype)
        return jnp.clip(state.mean + state.std * z, lower, upper), state

    # The signature of base.Strategy.tell, restated with this strategy's state and
    # params types (a repeat the protocol asks for, not logic to share).
    def tell(
        self,
        key: jax.Array,
        population: jax.Array,
        fitness: jax.Array,
        state: GaussianEDAState,
        params: GaussianEDAParams,
        *,
        aux: Mapping[str, jax.Array] | None = None,
    ) -> tuple[GaussianEDAState, dict[str, jax.Array]]:
        """Move mean and std towards the elites' (finite fitness only).

        The entropy metric is the mean differential entropy in nats of the
        per-variable Gaussians, 0.5 log(2 pi e) + mean(log std), std in radians
        (clipping to the limits is ignored).
        """
        del key
        lower, upper = self.bounds()
        width = upper - lower
        dtype = width.dtype
        fitness, finite = sanitize_fitness(fitness, self.population_size)
        population = jnp.asarray(population).astype(dtype)
        alpha = jnp.asarray(params.alpha).astype(dtype)
        std_floor = jnp.asarray(params.std_floor).astype(dtype) * width

        elite, valid = select_elites(
            fitness, finite, self.num_elites, self.selection_violation(aux)
        )
        x = population[elite]
        ok = valid[:, None, None] & jnp.all(jnp.isfinite(x), axis=(1, 2), keepdims=True)
        w = ok.astype(dtype)
        count = jnp.sum(w, axis=0)
        safe = jnp.where(count > 0, count, 1.0)
        x = jnp.where(ok, x, 0.0)
        elite_mean = jnp.sum(w * x, axis=0) / safe
        elite_std = jnp.sqrt(jnp.sum(w * (x - elite_mean) ** 2, axis=0) / safe)
        mean = jnp.where(count > 0, (1.0 - alpha) * state.mean + alpha * elite_mean, state.mean)
        std = jnp.where(count > 0, (1.0 - alpha) * state.std + alpha * elite_std, state.std)
        mean = jnp.where(jnp.isfinite(mean), jnp.clip(mean, lower, upper), state.mean)
        std = jnp.where(jnp.isfinite(std), jnp.clip(std, std_floor, width), state.std)

        return finish_generation(
            state,
            population,
            fitness,
            finite,
            aux,
            gaussian_entropy(std),
            self.selection_violation(aux),
            mean=mean,
            std=std,
        )
