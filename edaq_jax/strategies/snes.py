"""SNES, separable natural evolution strategies: the cheap peer of CMA-ES.

A diagonal Gaussian whose mean and per-variable step follow the natural
gradient of the expected rank utility (Schaul, Glasmachers, Schmidhuber,
"High Dimensions and Heavy Tails for Natural Evolution Strategies", GECCO
2011; Wierstra et al., "Natural Evolution Strategies", JMLR 15, 2014,
Algorithm 6, whose equations the comments cite). O(N D) a generation, no
matrix: a different family from CMA-ES (no evolution paths, no covariance),
on the same unit box and with the same boundary penalty as ``CMAES``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from edaq_jax._pytree import pytree_dataclass
from edaq_jax.strategies.base import (
    BoxStrategy,
    finish_generation,
    finite_update,
    float_dtype,
    gaussian_entropy,
    no_best_yet,
)
from edaq_jax.strategies.cmaes import HIGHEST, SIGMA_MAX, SIGMA_MIN, ranking, unit_to_box


@pytree_dataclass
class SNESParams:
    """Attributes (as ``CMAESParams``):
    init_std: the initial step of every variable, a fraction of its range (0.25).
    boundary_weight: w of the boundary penalty w ||u - clip(u)||^2 (100).
    """

    init_std: jax.Array
    boundary_weight: jax.Array


@pytree_dataclass
class SNESState:
    """Attributes (u the unit box [0, 1]^D, D = Nm Nq):
    mean: (D,) mu in u.
    std: (D,) sigma of every variable, in box widths.
    unit_population: (N, D) the last ``ask``'s samples in u, before clipping.
    best_cost, best_key_poses (Nm, Nq), best_violation, generation: as in
      ``EDAQState``.
    """

    mean: jax.Array
    std: jax.Array
    unit_population: jax.Array
    best_cost: jax.Array
    best_key_poses: jax.Array
    best_violation: jax.Array
    generation: jax.Array


def snes_utilities(population_size: int) -> np.ndarray:
    """(N,) rank utilities, best first: max(0, ln(N/2 + 1) - ln k) normalised
    to sum 1, minus 1 / N (Wierstra et al. 2014, sec. 3.1), so they sum to 0."""
    n = population_size
    w = np.maximum(0.0, math.log(n / 2 + 1) - np.log(np.arange(1, n + 1)))
    return w / w.sum() - 1.0 / n


@dataclasses.dataclass(frozen=True)
class SNES(BoxStrategy):
    """SNES (immutable config): ``BoxStrategy``'s box and N, nothing else.

    The learning rates are the paper's defaults for D = Nm Nq: 1 for the
    mean, (3 + ln D) / (5 sqrt D) for the steps.
    """

    @property
    def num_dims(self) -> int:
        """D = Nm Nq, the dimension SNES searches."""
        nm, nq = self.shape
        return nm * nq

    def default_params(self) -> SNESParams:
        dtype = float_dtype()
        return SNESParams(
            init_std=jnp.asarray(0.25, dtype=dtype), boundary_weight=jnp.asarray(100.0, dtype=dtype)
        )

    def init(self, key: jax.Array, params: SNESParams) -> SNESState:
        """Mean at the middle of the box, every step ``init_std``. ``key`` is unused."""
        del key
        lower, upper = self.bounds()
        dtype = lower.dtype
        d = self.num_dims
        std = jnp.clip(jnp.asarray(params.init_std).astype(dtype), SIGMA_MIN, SIGMA_MAX)
        return SNESState(
            mean=jnp.full((d,), 0.5, dtype=dtype),
            std=jnp.full((d,), std, dtype=dtype),
            unit_population=jnp.zeros((self.population_size, d), dtype=dtype),
            **no_best_yet(lower, upper),
        )

    def ask(
        self, key: jax.Array, state: SNESState, params: SNESParams
    ) -> tuple[jax.Array, SNESState]:
        """population (N, Nm, Nq) radians: u = mu + sigma z, clipped to the box."""
        del params
        z = jax.random.normal(key, (self.population_size, self.num_dims), dtype=state.mean.dtype)
        u = state.mean + state.std * z
        return unit_to_box(self, u), dataclasses.replace(state, unit_population=u)

    # The signature of base.Strategy.tell, restated with this strategy's state and
    # params types (a repeat the protocol asks for, not logic to share).
    def tell(
        self,
        key: jax.Array,
        population: jax.Array,
        fitness: jax.Array,
        state: SNESState,
        params: SNESParams,
        *,
        aux: Mapping[str, jax.Array] | None = None,
    ) -> tuple[SNESState, dict[str, jax.Array]]:
        """One natural-gradient step from the last ``ask``'s samples.

        Ranked as ``CMAES.tell`` ranks (cost plus the boundary penalty,
        non-finite last); a generation with no finite cost, or a step that
        would leave a non-finite mean or step, keeps the old ones. The
        entropy metric is that of the per-variable Gaussians in radians.
        """
        del key
        lower, upper = self.bounds()
        dtype = lower.dtype
        d = self.num_dims
        population = jnp.asarray(population).astype(dtype)
        u = state.unit_population
        order, fitness, finite = ranking(self, fitness, u, jnp.asarray(params.boundary_weight), aux)
        utilities = jnp.asarray(snes_utilities(self.population_size), dtype=dtype)
        z = ((u - state.mean) / state.std)[order]  # s_k, best first
        grad_mean = jnp.matmul(utilities, z, precision=HIGHEST)  # nabla_mu J = sum u_k s_k
        grad_std = jnp.matmul(utilities, z**2 - 1, precision=HIGHEST)  # sum u_k (s_k^2 - 1)
        lr_std = jnp.asarray((3 + math.log(d)) / (5 * math.sqrt(d)), dtype=dtype)
        mean = state.mean + state.std * grad_mean  # eta_mu = 1
        std = jnp.clip(state.std * jnp.exp(0.5 * lr_std * grad_std), SIGMA_MIN, SIGMA_MAX)
        model = finite_update(state, jnp.any(finite), mean=mean, std=std)
        entropy = gaussian_entropy(model["std"].reshape(self.shape) * (upper - lower))
        violation = self.selection_violation(aux)
        return finish_generation(
            state, population, fitness, finite, aux, entropy, violation, **model
        )
