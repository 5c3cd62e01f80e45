"""CMA-ES on the joint-limit box, the peer a user would pick instead of EDA_Q.

The covariance matrix adaptation evolution strategy as Hansen's tutorial
states it ("The CMA Evolution Strategy: A Tutorial", arXiv:1604.00772, 2016;
the equation numbers below are its), with its default active update
(negative recombination weights, eq. 53). It searches u in the unit box
[0, 1]^D, D = Nm Nq, the box's variables in row order, starting at the
middle with step ``init_std`` (a fraction of every variable's range); a
sample is evaluated at ``lower + (upper - lower) clip(u, 0, 1)``.

Boundary handling (docs/edaq.md, "The peers"): CMA-ES is told the cost of
the clipped sample plus ``boundary_weight ||u - clip(u, 0, 1)||^2``, so a
step that leaves the box ranks below one that stays in; with the weight 0
(clipping alone) the step size diverges at populations >= 128 on the gait.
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
    no_best_yet,
    sanitize_fitness,
    select_elites,
)

# The step size is kept in [SIGMA_MIN, SIGMA_MAX] box widths: a guard against
# underflow and overflow (a NaN step froze a float32 run of evosax's CMA-ES,
# issue 28), not the boundary handling, which keeps it far inside.
SIGMA_MIN = 1e-12
SIGMA_MAX = 1e4

# Full float32 in every product: accelerators would round to TF32 or bf16 by
# default, coarser than the steps CMA-ES takes once it converges (CPU: no change).
HIGHEST = jax.lax.Precision.HIGHEST


@pytree_dataclass
class CMAESParams:
    """Attributes:
    init_std: sigma^(0), the initial step size as a fraction of every
      variable's range (0.25).
    boundary_weight: w of the boundary penalty w ||u - clip(u)||^2 added to
      the cost CMA-ES ranks by, u in the unit box (100; 0 is clipping alone).
    """

    init_std: jax.Array
    boundary_weight: jax.Array


@pytree_dataclass
class CMAESState:
    """Attributes (u the unit box [0, 1]^D, D = Nm Nq):
    mean: (D,) m, the distribution's mean in u (it may leave the box).
    sigma: () the step size, in box widths.
    path_sigma: (D,) p_sigma, the conjugate evolution path (eq. 43).
    path_c: (D,) p_c, the evolution path (eq. 45).
    cov: (D, D) C, the covariance matrix (eq. 47).
    eig_basis: (D, D) B, C's eigenvectors as columns (C = B diag(eig_std)^2 B^T).
    eig_std: (D,) the square roots of C's eigenvalues.
    unit_population: (N, D) the last ``ask``'s samples in u, before clipping.
    best_cost, best_key_poses (Nm, Nq), best_violation, generation: as in
      ``EDAQState``.
    """

    mean: jax.Array
    sigma: jax.Array
    path_sigma: jax.Array
    path_c: jax.Array
    cov: jax.Array
    eig_basis: jax.Array
    eig_std: jax.Array
    unit_population: jax.Array
    best_cost: jax.Array
    best_key_poses: jax.Array
    best_violation: jax.Array
    generation: jax.Array


@dataclasses.dataclass(frozen=True)
class CMAConstants:
    """The tutorial's default strategy parameters for N samples in D dimensions.

    Attributes:
      weights: (N,) w_i by rank, best first: positive for the mu = N // 2
        best (sum 1), negative for the rest (eq. 49-53).
      mu_eff: the variance-effective selection mass of the positive weights (eq. 8).
      c_sigma, d_sigma: cumulation and damping of the step size (eq. 55).
      c_c: cumulation of the rank-one path (eq. 56).
      c_1, c_mu: learning rates of the rank-one and rank-mu updates (eq. 57, 58).
      chi_n: E||N(0, I)||, approximated as on the tutorial's p. 28.
    """

    weights: np.ndarray
    mu_eff: float
    c_sigma: float
    d_sigma: float
    c_c: float
    c_1: float
    c_mu: float
    chi_n: float


def cma_constants(population_size: int, num_dims: int) -> CMAConstants:
    """The default weights and learning rates (Hansen 2016, Table 1 and eq. 48-58)."""
    n, d = population_size, num_dims
    mu = n // 2
    w_prime = math.log((n + 1) / 2) - np.log(np.arange(1, n + 1))  # eq. (48)
    pos, neg = w_prime[:mu], w_prime[mu:]
    mu_eff = pos.sum() ** 2 / np.sum(pos**2)  # eq. (8)
    mu_eff_minus = neg.sum() ** 2 / np.sum(neg**2) if neg.size and np.any(neg != 0) else 0.0
    c_sigma = (mu_eff + 2) / (d + mu_eff + 5)  # eq. (55)
    d_sigma = 1 + 2 * max(0.0, math.sqrt((mu_eff - 1) / (d + 1)) - 1) + c_sigma  # eq. (55)
    c_c = (4 + mu_eff / d) / (d + 4 + 2 * mu_eff / d)  # eq. (56)
    alpha_cov = 2.0
    c_1 = alpha_cov / ((d + 1.3) ** 2 + mu_eff)  # eq. (57)
    c_mu = min(
        1 - c_1, alpha_cov * (mu_eff - 2 + 1 / mu_eff) / ((d + 2) ** 2 + alpha_cov * mu_eff / 2)
    )  # eq. (58)
    weights = np.where(w_prime >= 0, w_prime / pos.sum(), 0.0)
    if mu_eff_minus > 0 and c_mu > 0:
        alpha_minus = min(
            1 + c_1 / c_mu,  # eq. (50)
            1 + 2 * mu_eff_minus / (mu_eff + 2),  # eq. (51)
            (1 - c_1 - c_mu) / (d * c_mu),  # eq. (52)
        )
        weights = np.where(
            w_prime >= 0, weights, alpha_minus * w_prime / np.abs(neg.sum())
        )  # eq. (53)
    chi_n = math.sqrt(d) * (1 - 1 / (4 * d) + 1 / (21 * d**2))
    return CMAConstants(weights, mu_eff, c_sigma, d_sigma, c_c, c_1, c_mu, chi_n)


def boundary_penalty(unit_population: jax.Array, weight: jax.Array) -> jax.Array:
    """(N,) ``weight ||u - clip(u, 0, 1)||^2``: how far each sample left the unit box."""
    outside = unit_population - jnp.clip(unit_population, 0.0, 1.0)
    return weight * jnp.sum(outside**2, axis=-1)


def unit_to_box(strategy: BoxStrategy, unit_population: jax.Array) -> jax.Array:
    """(N, D) samples in u to (N, Nm, Nq) radians, clipped to the joint limits."""
    lower, upper = strategy.bounds()
    unit = jnp.clip(unit_population.reshape(-1, *strategy.shape), 0.0, 1.0)
    return lower + (upper - lower) * unit.astype(lower.dtype)


def ranking(
    strategy: BoxStrategy,
    fitness: jax.Array,
    unit_population: jax.Array,
    weight: jax.Array,
    aux: Mapping[str, jax.Array] | None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Every sample's index, best first, by the cost plus the boundary penalty.

    Non-finite costs rank last. Under feasibility-first selection the
    feasible samples come first (``select_elites``), and the penalty is added
    to the violation as well: leaving the box is then a violated constraint,
    so the penalty still ranks the samples while none is feasible.

    Returns:
      (order (N,) int, fitness (N,) as the default float dtype, finite (N,) bool).
    """
    fitness, finite = sanitize_fitness(fitness, strategy.population_size)
    penalty = boundary_penalty(unit_population, weight.astype(fitness.dtype))
    told = fitness + penalty
    violation = strategy.selection_violation(aux)
    if violation is not None:
        violation = violation + penalty
    order, _ = select_elites(told, finite & jnp.isfinite(told), strategy.population_size, violation)
    return order, fitness, finite


def eigen(cov: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(C, B, sqrt of eigenvalues) of the symmetrised C, the eigenvalues kept
    above the largest times the dtype's epsilon (below it eigh returns noise)."""
    cov = 0.5 * (cov + cov.T)
    eigenvalues, basis = jnp.linalg.eigh(cov)
    floor = jnp.max(eigenvalues) * jnp.finfo(cov.dtype).eps
    return cov, basis, jnp.sqrt(jnp.maximum(eigenvalues, floor))


@dataclasses.dataclass(frozen=True)
class CMAES(BoxStrategy):
    """CMA-ES (immutable config): ``BoxStrategy``'s box and N, nothing else.

    The weights and learning rates are the tutorial's defaults for N and
    D = Nm Nq (``cma_constants``); the default N of 16 is the paper's (the
    tutorial's default for D = 18 is 4 + 3 ln 18 = 12).
    """

    @property
    def num_dims(self) -> int:
        """D = Nm Nq, the dimension CMA-ES searches."""
        nm, nq = self.shape
        return nm * nq

    def constants(self) -> CMAConstants:
        return cma_constants(self.population_size, self.num_dims)

    def default_params(self) -> CMAESParams:
        dtype = float_dtype()
        return CMAESParams(
            init_std=jnp.asarray(0.25, dtype=dtype), boundary_weight=jnp.asarray(100.0, dtype=dtype)
        )

    def init(self, key: jax.Array, params: CMAESParams) -> CMAESState:
        """Mean at the middle of the box, C = I, step ``init_std``. ``key`` is unused."""
        del key
        lower, upper = self.bounds()
        dtype = lower.dtype
        d = self.num_dims
        sigma = jnp.clip(jnp.asarray(params.init_std).astype(dtype), SIGMA_MIN, SIGMA_MAX)
        return CMAESState(
            mean=jnp.full((d,), 0.5, dtype=dtype),
            sigma=sigma,
            path_sigma=jnp.zeros((d,), dtype=dtype),
            path_c=jnp.zeros((d,), dtype=dtype),
            cov=jnp.eye(d, dtype=dtype),
            eig_basis=jnp.eye(d, dtype=dtype),
            eig_std=jnp.ones((d,), dtype=dtype),
            unit_population=jnp.zeros((self.population_size, d), dtype=dtype),
            **no_best_yet(lower, upper),
        )

    def ask(
        self, key: jax.Array, state: CMAESState, params: CMAESParams
    ) -> tuple[jax.Array, CMAESState]:
        """population (N, Nm, Nq) radians: u = m + sigma B D z, clipped to the box."""
        del params
        z = jax.random.normal(key, (self.population_size, self.num_dims), dtype=state.mean.dtype)
        y = jnp.matmul(z * state.eig_std, state.eig_basis.T, precision=HIGHEST)  # eq. (38), (39)
        u = state.mean + state.sigma * y  # eq. (40)
        return unit_to_box(self, u), dataclasses.replace(state, unit_population=u)

    # The signature of base.Strategy.tell, restated with this strategy's state and
    # params types (a repeat the protocol asks for, not logic to share).
    def tell(
        self,
        key: jax.Array,
        population: jax.Array,
        fitness: jax.Array,
        state: CMAESState,
        params: CMAESParams,
        *,
        aux: Mapping[str, jax.Array] | None = None,
    ) -> tuple[CMAESState, dict[str, jax.Array]]:
        """One CMA-ES update from the last ``ask``'s samples (eq. 41-47).

        The samples rank by cost plus the boundary penalty; the update uses
        the unclipped samples ``state.unit_population``, and ``population``
        (the clipped ones) only for the best so far. A generation with no
        finite cost, or an update that would leave a non-finite mean, step
        or covariance, keeps the old model. The
        entropy metric is that of the per-variable Gaussians in radians,
        std = sigma sqrt(C_jj) (upper_j - lower_j).
        """
        del key
        lower, upper = self.bounds()
        dtype = lower.dtype
        k = self.constants()
        f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
        weights = f(k.weights)
        d = self.num_dims
        population = jnp.asarray(population).astype(dtype)
        u = state.unit_population
        order, fitness, finite = ranking(self, fitness, u, jnp.asarray(params.boundary_weight), aux)

        y = ((u - state.mean) / state.sigma)[order]  # y_i:lambda ~ N(0, C), best first
        y_w = jnp.sum(jnp.maximum(weights, 0.0)[:, None] * y, axis=0)  # eq. (41)
        mean = state.mean + state.sigma * y_w  # eq. (42), c_m = 1

        def inv_sqrt_c(v: jax.Array) -> jax.Array:  # C^(-1/2) v, v (..., D)
            scaled = jnp.matmul(v, state.eig_basis, precision=HIGHEST) / state.eig_std
            return jnp.matmul(scaled, state.eig_basis.T, precision=HIGHEST)

        path_sigma = (1 - f(k.c_sigma)) * state.path_sigma + jnp.sqrt(
            f(k.c_sigma * (2 - k.c_sigma) * k.mu_eff)
        ) * inv_sqrt_c(y_w)  # eq. (43)
        norm_sigma = jnp.linalg.norm(path_sigma)
        sigma = state.sigma * jnp.exp(f(k.c_sigma / k.d_sigma) * (norm_sigma / f(k.chi_n) - 1))
        sigma = jnp.clip(sigma, SIGMA_MIN, SIGMA_MAX)  # eq. (44)

        # h_sigma (p. 28): stall the rank-one path while ||p_sigma|| is large.
        g = (state.generation + 1).astype(dtype)
        debias = jnp.sqrt(1 - (1 - f(k.c_sigma)) ** (2 * g))
        h_sigma = (norm_sigma / debias < f((1.4 + 2 / (d + 1)) * k.chi_n)).astype(dtype)
        path_c = (1 - f(k.c_c)) * state.path_c + h_sigma * jnp.sqrt(
            f(k.c_c * (2 - k.c_c) * k.mu_eff)
        ) * y_w  # eq. (45)

        # Active rank-mu: a negative weight is rescaled by D / ||C^(-1/2) y_i||^2 (eq. 46).
        norms = jnp.sum(inv_sqrt_c(y) ** 2, axis=-1)
        w_circ = jnp.where(weights >= 0, weights, weights * d / jnp.maximum(norms, 1e-8))
        rank_mu = jnp.einsum("i,ij,ik->jk", w_circ, y, y, precision=HIGHEST)
        delta_h = (1 - h_sigma) * f(k.c_c * (2 - k.c_c))
        decay = 1 + f(k.c_1) * delta_h - f(k.c_1) - f(k.c_mu * k.weights.sum())
        cov = (
            decay * state.cov + f(k.c_1) * jnp.outer(path_c, path_c) + f(k.c_mu) * rank_mu
        )  # eq. (47)
        cov, basis, eig_std = eigen(cov)

        model = finite_update(
            state,
            jnp.any(finite),
            mean=mean,
            sigma=sigma,
            path_sigma=path_sigma,
            path_c=path_c,
            cov=cov,
            eig_basis=basis,
            eig_std=eig_std,
        )
        # The per-variable Gaussians' entropy in radians, 0.5 log(2 pi e) +
        # mean(log std), std = sigma sqrt(C_jj) (upper_j - lower_j), as logs. The
        # mean is a dot product: a fused reduction rounded differently inside the
        # run's scan than in a single step (1 ulp), a dot does not.
        log_width = np.mean(np.log(np.asarray(self.upper) - np.asarray(self.lower)))
        log_var = jnp.log(jnp.maximum(jnp.diagonal(model["cov"]), jnp.finfo(dtype).tiny))
        mean_log_var = jnp.dot(log_var, jnp.full((d,), 1.0 / d, dtype=dtype), precision=HIGHEST)
        entropy = (
            f(0.5 * math.log(2 * math.pi * math.e) + log_width)
            + jnp.log(model["sigma"])
            + 0.5 * mean_log_var
        )
        # The best so far is a clipped sample, inside the box: the problem's
        # violation alone orders it (the boundary penalty is the model's).
        violation = self.selection_violation(aux)
        return finish_generation(
            state, population, fitness, finite, aux, entropy, violation, **model
        )
