"""The paper's "classic EDA": independent discrete marginals, PBIL/UMDA update.

Every (key pose, joint) variable has its own distribution over the same Nd
levels EDA_Q uses; the variables are sampled independently and each
distribution moves towards the histogram of the selected samples:
P <- (1 - alpha) P + alpha H (Baluja's PBIL; UMDA is alpha = 1).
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
    check_regrid,
    finish_generation,
    float_dtype,
    inverse_cdf_levels,
    levels_to_angles,
    mean_entropy,
    narrowed_window,
    no_best_yet,
    normalize_distribution,
    regrid_due,
    sanitize_fitness,
    select_elites,
    strategy_grid,
)


@pytree_dataclass
class UMDAParams:
    """Attributes:
    alpha: learning rate towards the elite histogram (default 0.1, as EDA_Q).
    epsilon: exploration floor, ``(1 - epsilon) p + epsilon / Nd``.
    """

    alpha: jax.Array
    epsilon: jax.Array


@pytree_dataclass
class UMDAState:
    """Attributes:
    marginals: (Nm, Nq, Nd) one distribution per key pose and joint.
    levels: (N, Nm, Nq) int32 levels of the last ``ask``.
    grid_lower, grid_upper: (Nm, Nq) the window the levels span (the joint
      limits unless ``regrid_every > 0``).
    best_cost, best_key_poses (Nm, Nq), best_violation, generation: as in
      ``EDAQState``.
    """

    marginals: jax.Array
    levels: jax.Array
    grid_lower: jax.Array
    grid_upper: jax.Array
    best_cost: jax.Array
    best_key_poses: jax.Array
    best_violation: jax.Array
    generation: jax.Array


@dataclasses.dataclass(frozen=True)
class UMDA(BoxStrategy):
    """Discrete univariate EDA on the EDA_Q level grid (immutable config).

    Attributes (besides ``BoxStrategy``'s box and N):
      num_elites, num_levels: Nb, Nd as for ``EDAQ``.
      regrid_every: multi-resolution grid (not in the paper): every this many
        generations each variable's levels are re-spread over a window around
        its distribution (``base.narrowed_window``); 0 keeps the fixed grid.
    """

    num_elites: int = 4
    num_levels: int = 20
    regrid_every: int = 0

    def _check(self) -> None:
        check_config(type(self).__name__, self.population_size, self.num_elites, self.num_levels)
        check_regrid(type(self).__name__, self.regrid_every)

    def default_params(self) -> UMDAParams:
        dtype = float_dtype()
        return UMDAParams(
            alpha=jnp.asarray(0.1, dtype=dtype), epsilon=jnp.asarray(1e-3, dtype=dtype)
        )

    def init(self, key: jax.Array, params: UMDAParams) -> UMDAState:
        """Uniform marginals. ``key`` is unused."""
        del key, params
        dtype = float_dtype()
        nm, nq = self.shape
        lower, upper = self.bounds()
        return UMDAState(
            marginals=jnp.full((nm, nq, self.num_levels), 1.0 / self.num_levels, dtype=dtype),
            levels=jnp.zeros((self.population_size, nm, nq), dtype=jnp.int32),
            grid_lower=lower,
            grid_upper=upper,
            **no_best_yet(lower, upper),
        )

    def ask(
        self, key: jax.Array, state: UMDAState, params: UMDAParams
    ) -> tuple[jax.Array, UMDAState]:
        """Independent categorical samples: population (N, Nm, Nq) radians."""
        del params
        nm, nq = self.shape
        u = jax.random.uniform(key, (self.population_size, nm, nq), dtype=state.marginals.dtype)
        levels = inverse_cdf_levels(state.marginals, u)
        grid = strategy_grid(self, state)
        return levels_to_angles(levels, grid), dataclasses.replace(state, levels=levels)

    # The signature of base.Strategy.tell, restated with this strategy's state and
    # params types (a repeat the protocol asks for, not logic to share).
    def tell(
        self,
        key: jax.Array,
        population: jax.Array,
        fitness: jax.Array,
        state: UMDAState,
        params: UMDAParams,
        *,
        aux: Mapping[str, jax.Array] | None = None,
    ) -> tuple[UMDAState, dict[str, jax.Array]]:
        """PBIL step towards the histogram of the Nb best (finite) samples.

        With no finite fitness among the selected samples the marginals keep
        their values (only the floor is re-applied).
        """
        del key
        fitness, finite = sanitize_fitness(fitness, self.population_size)
        dtype = fitness.dtype
        alpha = jnp.asarray(params.alpha).astype(dtype)
        elite, valid = select_elites(
            fitness, finite, self.num_elites, self.selection_violation(aux)
        )
        # The elites' histogram by comparisons, no one-hot array; summed as
        # floats like the one-hot product was (an integer sum converted after
        # let XLA fuse the update differently: marginals off by 1 ulp).
        levels = state.levels[elite]
        hit = levels[..., None] == jnp.arange(self.num_levels, dtype=levels.dtype)
        counts = jnp.sum(
            jnp.where(hit & valid[:, None, None, None], 1.0, 0.0).astype(dtype), axis=0
        )
        total = jnp.sum(counts, axis=-1, keepdims=True)
        hist = counts / jnp.where(total > 0, total, 1.0)
        marginals = jnp.where(
            total > 0, (1.0 - alpha) * state.marginals + alpha * hist, state.marginals
        )
        marginals = normalize_distribution(marginals, params.epsilon)
        grid_lower, grid_upper = state.grid_lower, state.grid_upper
        if self.regrid_every > 0:
            lower, upper = self.bounds()
            new_lo, new_hi, rebin = narrowed_window(marginals, grid_lower, grid_upper, lower, upper)
            moved = normalize_distribution(
                jnp.einsum("ijk,ijkm->ijm", marginals, rebin), params.epsilon
            )
            due = regrid_due(self, state.generation + 1)
            marginals = jnp.where(due, moved, marginals)
            grid_lower = jnp.where(due, new_lo, grid_lower)
            grid_upper = jnp.where(due, new_hi, grid_upper)
        return finish_generation(
            state,
            population,
            fitness,
            finite,
            aux,
            mean_entropy(marginals),
            self.selection_violation(aux),
            marginals=marginals,
            grid_lower=grid_lower,
            grid_upper=grid_upper,
        )
