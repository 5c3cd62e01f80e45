"""EDA_Q with a continuous model: a Gaussian chain over the key poses.

The paper's future work (section VII): "The probability model presented in
this paper is discrete for simplicity. For continuous problem, different
model ... can also be easily incorporated into this method."  This is that
model, kept in the shape of the discrete one (docs/edaq.md, "The continuous
model" maps every line to its equation):

- the discrete first-pose marginal P1 becomes a Gaussian over pose 1, and
  each transfer table T[i] (pose i -> pose i + 1) a linear-Gaussian
  conditional ``u[i+1] = m[i+1] + B[i] (u[i] - m[i]) + A[i+1] z``, so poses
  are sampled ancestrally along the chain, as ``EDAQ.ask`` samples levels;
- the Q-learning rewards of eq. (15)-(17) (the same ``edaq_rewards``, the
  same readings) weight the update: each pose's mean moves by ``mean_rate``
  towards the elites' mean weighted by the Q value of reaching that pose
  (its reward plus gamma times the value of the poses after it, the
  continuous reading of eq. (12)'s target), and the chain's covariance
  blocks towards the elites' weighted second moments (eq. (13)'s
  "towards the reward-weighted histogram");
- the spread is adapted as CMA-ES adapts it (cumulative step-size
  adaptation and a rank-one evolution path, Hansen 2016), because a
  maximum-likelihood fit of truncation-selected samples shrinks the
  variance by a constant factor each generation and stalls (the failure
  the discrete model's exploration floor patches).

The search runs in the box normalised to [0, 1] per variable.  Samples
outside it are evaluated clipped, and ranked by the cost plus
``boundary_weight * ||u - clip(u)||^2`` (the boundary handling measured for
the peers, docs/edaq.md), so the step size cannot run away.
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
    check_config,
    finish_generation,
    finite_update,
    float_dtype,
    no_best_yet,
    violation_excess,
)
from edaq_jax.strategies.cmaes import CMAConstants, boundary_penalty, cma_constants, ranking
from edaq_jax.strategies.edaq import (
    DEFAULT_VARIANT,
    EDAQReading,
    _reward_inputs,
    edaq_rewards,
    resolve_reading,
)

# Relative jitter added to a covariance block's diagonal before its Cholesky
# factor, so a block that has collapsed along one direction stays factorable
# in float32 (1e-6 of the block's mean variance: below the 1e-3 relative
# accuracy a search at step 1e-3 of the box needs).
_JITTER = 1e-6
# Step-size bounds in box widths: below 1e-12 float32 samples no longer move;
# above 4 every sample sits on the box's faces.
_SIGMA_MIN, _SIGMA_MAX = 1e-12, 4.0


@pytree_dataclass
class EDAQChainParams:
    """Float hyperparameters (arrays, so a sweep can vmap them).

    Attributes:
      mean_rate: learning rate of the means, the continuous model's alpha of
        eq. (13) (1.0, the whole Q-weighted step, as CMA-ES's c_m; named apart
        from the tables' alpha, whose 0.1 would stall a Gaussian's mean).
      gamma: discount of the value of the later poses in the Q target (paper: 0.1).
      w_f, w_g: weights of the local and global rewards, eq. (15) (paper: 0.5, 0.5).
      init_std: initial step size, in box widths (0.25).
      boundary_weight: w of the boundary penalty w ||u - clip(u)||^2 in the
        ranking fitness (100, as the peers', docs/edaq.md, "The peers").
    """

    mean_rate: jax.Array
    gamma: jax.Array
    w_f: jax.Array
    w_g: jax.Array
    init_std: jax.Array
    boundary_weight: jax.Array


@pytree_dataclass
class EDAQChainState:
    """The Gaussian chain and its adaptation paths, in the normalised box.

    Attributes:
      mean: (Nm, Nq) in box units (0 lower limit, 1 upper).
      sigma: () step size in box widths.
      cov_diag: (Nm, Nq, Nq) covariance of each pose (in units of sigma^2).
      cov_next: (Nm - 1, Nq, Nq) ``cov_next[i] = Cov(u[i+1], u[i])``.
      chol: (Nm, Nq, Nq) lower Cholesky factors: of ``cov_diag[0]``, then of
        each conditional covariance of pose i + 1 given pose i.
      regression: (Nm - 1, Nq, Nq) ``B[i] = cov_next[i] cov_diag[i]^-1``.
      path_sigma: (Nm, Nq) conjugate evolution path (step size).
      path_cov: (Nm, Nq) evolution path (rank-one update).
      unclipped: (N, Nm, Nq) the last ``ask``'s samples before clipping.
      best_cost, best_key_poses, best_violation, generation: as in ``EDAQState``.
    """

    mean: jax.Array
    sigma: jax.Array
    cov_diag: jax.Array
    cov_next: jax.Array
    chol: jax.Array
    regression: jax.Array
    path_sigma: jax.Array
    path_cov: jax.Array
    unclipped: jax.Array
    best_cost: jax.Array
    best_key_poses: jax.Array
    best_violation: jax.Array
    generation: jax.Array


@dataclasses.dataclass(frozen=True)
class EDAQChain(BoxStrategy):
    """EDA_Q with a Gaussian-chain model (the paper's continuous future work).

    Attributes:
      lower, upper: (Nm, Nq) joint limits in radians (stored as tuples).
      population_size: N samples per generation.
      num_elites: Nb selected samples (0: N // 2, CMA-ES's mu).
      reward_reading: the reading whose rewards weight the update (a name in
        ``edaq.READINGS`` or an ``EDAQReading``; its ``normalization`` and
        ``reward`` are used, the table-update switches do not apply).
    """

    num_elites: int = 0
    reward_reading: str | EDAQReading = DEFAULT_VARIANT

    def _check(self) -> None:
        name = type(self).__name__
        n = self.population_size
        check_config(name, n)
        nb = self.num_elites
        if isinstance(nb, bool) or not isinstance(nb, (int, np.integer)):
            raise ValueError(f"{name}.num_elites = {nb!r}: must be an integer")
        if nb != 0:
            check_config(name, n, int(nb))
        resolve_reading(self.reward_reading)

    @property
    def reading(self) -> EDAQReading:
        """The ``EDAQReading`` whose rewards weight the update."""
        return resolve_reading(self.reward_reading)

    @property
    def elites(self) -> int:
        """Nb: ``num_elites``, or N // 2 when it is 0."""
        return int(self.num_elites) or max(1, self.population_size // 2)

    @property
    def dimension(self) -> int:
        """D = Nm * Nq."""
        nm, nq = self.shape
        return nm * nq

    def constants(self) -> CMAConstants:
        """CMA-ES's learning rates (Hansen 2016, table 1) for D and mu = Nb: those
        of a population of 2 Nb, whose positive weights are ``_rank_weights``'."""
        return cma_constants(2 * self.elites, self.dimension)

    def default_params(self) -> EDAQChainParams:
        """mean_rate 1, the paper's gamma, w_f and w_g, step 0.25, penalty 100."""
        dtype = float_dtype()
        f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
        return EDAQChainParams(
            mean_rate=f(1.0),
            gamma=f(0.1),
            w_f=f(0.5),
            w_g=f(0.5),
            init_std=f(0.25),
            boundary_weight=f(100.0),
        )

    def init(self, key: jax.Array, params: EDAQChainParams) -> EDAQChainState:
        """Mean at the box's middle, identity covariance, step ``init_std``."""
        del key
        dtype = float_dtype()
        nm, nq = self.shape
        eye = jnp.eye(nq, dtype=dtype)
        lower, upper = self.bounds()
        cov_diag = jnp.broadcast_to(eye, (nm, nq, nq))
        cov_next = jnp.zeros((nm - 1, nq, nq), dtype=dtype)
        chol, regression = _chain_factors(cov_diag, cov_next)
        return EDAQChainState(
            mean=jnp.full((nm, nq), 0.5, dtype=dtype),
            sigma=jnp.clip(jnp.asarray(params.init_std).astype(dtype), _SIGMA_MIN, _SIGMA_MAX),
            cov_diag=cov_diag,
            cov_next=cov_next,
            chol=chol,
            regression=regression,
            path_sigma=jnp.zeros((nm, nq), dtype=dtype),
            path_cov=jnp.zeros((nm, nq), dtype=dtype),
            unclipped=jnp.zeros((self.population_size, nm, nq), dtype=dtype),
            **no_best_yet(lower, upper),
        )

    def ask(
        self, key: jax.Array, state: EDAQChainState, params: EDAQChainParams
    ) -> tuple[jax.Array, EDAQChainState]:
        """Ancestral sampling along the key poses (the continuous ``EDAQ.ask``).

        Returns:
          population (N, Nm, Nq) radians (the samples clipped to the box) and
          the state holding the unclipped samples.
        """
        del params
        lower, upper = self.bounds()
        z = jax.random.normal(key, (self.population_size, *self.shape), dtype=lower.dtype)
        u = state.mean + state.sigma * _chain_map(state.chol, state.regression, z)
        x = lower + (upper - lower) * jnp.clip(u, 0.0, 1.0)
        return x, dataclasses.replace(state, unclipped=u)

    # The signature of base.Strategy.tell, restated with this strategy's state and
    # params types (a repeat the protocol asks for, not logic to share).
    def tell(
        self,
        key: jax.Array,
        population: jax.Array,
        fitness: jax.Array,
        state: EDAQChainState,
        params: EDAQChainParams,
        *,
        aux: Mapping[str, jax.Array] | None = None,
    ) -> tuple[EDAQChainState, dict[str, jax.Array]]:
        """Selection, Q-weighted means, chain covariance and step size.

        Args:
          key: unused (the update is deterministic).
          population: (N, Nm, Nq) the samples ``ask`` returned (clipped).
          fitness: (N,) cost, minimised; non-finite ranks worst.
          aux: as ``EDAQ.tell``: the local and global costs feed eq. (15),
            ``"violation"`` feasibility-first selection, ``"feasible"`` the
            feasible_fraction metric.

        Returns:
          the new state and the metrics (``base.METRIC_NAMES`` plus ``sigma``).
        """
        del key
        nm, nq = self.shape
        n, nb = self.population_size, self.elites
        rates = self.constants()
        dtype = float_dtype()
        f = lambda v: jnp.asarray(v).astype(dtype)  # noqa: E731
        mean_rate, gamma = f(params.mean_rate), f(params.gamma)

        # Ranked by the cost plus the boundary penalty (the peers' ranking:
        # under feasibility-first the penalty joins the violation).
        u = state.unclipped
        unit = u.reshape(n, -1)
        weight = f(params.boundary_weight)
        order, fitness, finite = ranking(self, fitness, unit, weight, aux)
        elite = order[:nb]
        told = jnp.where(finite, fitness + boundary_penalty(unit, weight), jnp.inf)
        valid = finite[elite] & jnp.isfinite(told[elite])
        local_cost, global_cost = _reward_inputs(aux, n, nm, nq)
        reward = edaq_rewards(
            None if local_cost is None else local_cost[elite],
            None if global_cost is None else global_cost[elite],
            valid,
            params,
            fitness=told[elite],
            reading=self.reading,
            shape=(nb, nm, nq),
        )  # eq. (15)-(17), (Nb, Nm, Nq)

        # The Q value of reaching pose i: its reward plus gamma times the
        # value of the poses after it (eq. (12)'s target, the max over the
        # next action replaced by the action the elite took).
        pose_reward = jnp.mean(reward, axis=-1)  # (Nb, Nm)

        def back(later: jax.Array, r: jax.Array) -> tuple[jax.Array, jax.Array]:
            q = r + gamma * later
            return q, q

        _, q = jax.lax.scan(back, jnp.zeros((nb,), dtype), pose_reward.T, reverse=True)
        q = jnp.where(valid[:, None], jnp.maximum(q.T, 0.0), 0.0)  # (Nb, Nm)
        violation = self.selection_violation(aux)
        if violation is not None:
            # Feasibility-first (Deb 2000) inside the elite as well: the Q
            # values (>= 0) order the feasible elites, the infeasible ones come
            # after them, least violated first. The rewards read the cost's
            # parts, not the violation, so ordering by Q alone gives the most
            # weight to infeasible elites that cost less (measured on the
            # gait's dense cost: 0 of 10 seeds ever dense-feasible).
            excess = violation_excess(violation + boundary_penalty(unit, weight))[elite]
            q = jnp.where(excess[:, None] > 0, -excess[:, None], q)
        # The Q values order the elites at each pose; CMA-ES's recombination
        # weights (log ranks) turn the order into amounts (measured: the
        # rewards' own magnitudes, rank- or min-max-normalised, move the mean
        # too little per generation; docs/edaq.md).
        weights = _rank_weights(q, valid)  # (Nb, Nm): per pose
        whole = _rank_weights(q[:, :1], valid)[:, 0]  # the chain's value from pose 1

        y = (u[elite] - state.mean) / state.sigma  # (Nb, Nm, Nq) steps in sigma units
        step = jnp.einsum("bi,bij->ij", weights, y)  # Q-weighted mean step per pose
        mean = state.mean + mean_rate * state.sigma * step  # eq. (13), continuous
        mu_eff = 1.0 / jnp.sum(whole**2)

        # Cumulative step-size adaptation on the whitened mean step.
        c_sigma, c_c = rates.c_sigma, rates.c_c
        z_step = _chain_whiten(state.chol, state.regression, mean_rate * step)
        path_sigma = (1.0 - c_sigma) * state.path_sigma + jnp.sqrt(
            c_sigma * (2.0 - c_sigma) * mu_eff
        ) * z_step
        norm = jnp.sqrt(jnp.sum(path_sigma**2))
        gen = (state.generation + 1).astype(dtype)
        h_sigma = (
            norm / jnp.sqrt(1.0 - (1.0 - c_sigma) ** (2.0 * gen))
            < (1.4 + 2.0 / (self.dimension + 1.0)) * rates.chi_n
        )
        path_cov = (1.0 - c_c) * state.path_cov + h_sigma.astype(dtype) * jnp.sqrt(
            c_c * (2.0 - c_c) * mu_eff
        ) * mean_rate * step

        # The chain's blocks move towards the elites' weighted second moments
        # (rank mu) and the evolution path (rank one).
        c_1, c_mu = rates.c_1, rates.c_mu
        keep = 1.0 - c_1 - c_mu
        moment_diag = jnp.einsum("b,bij,bik->ijk", whole, y, y)
        moment_next = jnp.einsum("b,bij,bik->ijk", whole, y[:, 1:], y[:, :-1])
        rank_one_diag = jnp.einsum("ij,ik->ijk", path_cov, path_cov)
        rank_one_next = jnp.einsum("ij,ik->ijk", path_cov[1:], path_cov[:-1])
        cov_diag = keep * state.cov_diag + c_1 * rank_one_diag + c_mu * moment_diag
        cov_next = keep * state.cov_next + c_1 * rank_one_next + c_mu * moment_next
        log_step = rates.c_sigma / rates.d_sigma * (norm / rates.chi_n - 1.0)
        sigma = jnp.clip(state.sigma * jnp.exp(log_step), _SIGMA_MIN, _SIGMA_MAX)
        chol, regression = _chain_factors(cov_diag, cov_next)

        # A generation with no finite elite, or whose update is not finite,
        # leaves the model as it was.
        model = finite_update(
            state,
            jnp.any(valid),
            mean=mean,
            sigma=sigma,
            cov_diag=cov_diag,
            cov_next=cov_next,
            chol=chol,
            regression=regression,
            path_sigma=path_sigma,
            path_cov=path_cov,
        )
        lower, upper = self.bounds()
        new_state, metrics = finish_generation(
            state,
            population,
            fitness,
            finite,
            aux,
            _chain_entropy(model["chol"], model["sigma"], upper - lower),
            self.selection_violation(aux),
            **model,
        )
        metrics["sigma"] = new_state.sigma
        return new_state, metrics


def _rank_weights(q: jax.Array, valid: jax.Array) -> jax.Array:
    """Recombination weights (Nb, K) from Q values (Nb, K), each column summing to 1.

    The elite with the k-th highest Q value in a column gets
    ``log(Nb + 1/2) - log(k)`` (Hansen 2016, eq. (49)), invalid elites 0;
    ties keep the selection order (best fitness first).
    """
    nb = q.shape[0]
    score = jnp.where(valid[:, None], q, -jnp.inf)
    rank = jnp.argsort(jnp.argsort(-score, axis=0, stable=True), axis=0, stable=True)
    w = jnp.where(valid[:, None], math.log(nb + 0.5) - jnp.log(rank.astype(q.dtype) + 1.0), 0.0)
    total = jnp.sum(w, axis=0, keepdims=True)
    return w / jnp.where(total > 0, total, 1.0)


def _cholesky(cov: jax.Array) -> jax.Array:
    """Lower Cholesky factor of each (..., Nq, Nq) block, with a relative jitter."""
    nq = cov.shape[-1]
    sym = 0.5 * (cov + jnp.swapaxes(cov, -1, -2))
    scale = jnp.trace(sym, axis1=-2, axis2=-1)[..., None, None] / nq
    return jnp.linalg.cholesky(sym + _JITTER * scale * jnp.eye(nq, dtype=cov.dtype))


def _chain_factors(cov_diag: jax.Array, cov_next: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The chain's conditionals from its blocks (the continuous eq. (14)).

    ``B[i] = C[i+1, i] C[i, i]^-1`` and the conditional covariance
    ``C[i+1, i+1] - B[i] C[i, i+1]``: the Gaussian with these blocks whose
    pose i + 2 is independent of pose i given pose i + 1.

    Returns:
      (Nm, Nq, Nq) Cholesky factors (pose 1's, then the conditionals') and
      (Nm - 1, Nq, Nq) regressions.
    """
    chol_diag = _cholesky(cov_diag[:-1])
    # B[i]^T = C[i, i]^-1 C[i, i+1], by two triangular solves.
    half = jax.scipy.linalg.solve_triangular(chol_diag, jnp.swapaxes(cov_next, -1, -2), lower=True)
    regression_t = jax.scipy.linalg.solve_triangular(
        jnp.swapaxes(chol_diag, -1, -2), half, lower=False
    )
    regression = jnp.swapaxes(regression_t, -1, -2)
    conditional = cov_diag[1:] - regression @ jnp.swapaxes(cov_next, -1, -2)
    chol = jnp.concatenate([_cholesky(cov_diag[:1]), _cholesky(conditional)], axis=0)
    return chol, regression


def _chain_map(chol: jax.Array, regression: jax.Array, z: jax.Array) -> jax.Array:
    """Standard normals z (..., Nm, Nq) to chain samples y (ancestral)."""
    ys = [jnp.einsum("jk,...k->...j", chol[0], z[..., 0, :])]
    for i in range(regression.shape[0]):
        ys.append(
            jnp.einsum("jk,...k->...j", regression[i], ys[-1])
            + jnp.einsum("jk,...k->...j", chol[i + 1], z[..., i + 1, :])
        )
    return jnp.stack(ys, axis=-2)


def _chain_whiten(chol: jax.Array, regression: jax.Array, y: jax.Array) -> jax.Array:
    """The inverse of ``_chain_map`` for one (Nm, Nq) step: C^-1/2 y."""
    prev = jnp.concatenate([jnp.zeros_like(y[:1]), y[:-1]], axis=0)
    predicted = jnp.concatenate(
        [jnp.zeros_like(y[:1]), jnp.einsum("ijk,ik->ij", regression, prev[1:])], axis=0
    )
    residual = (y - predicted)[..., None]
    return jax.scipy.linalg.solve_triangular(chol, residual, lower=True)[..., 0]


def _chain_entropy(chol: jax.Array, sigma: jax.Array, width: jax.Array) -> jax.Array:
    """Mean differential entropy per variable in nats, in radians (clipping ignored)."""
    log_det = jnp.log(jnp.abs(jnp.diagonal(chol, axis1=-2, axis2=-1)))
    return (
        0.5 * math.log(2.0 * math.pi * math.e)
        + jnp.log(sigma)
        + jnp.mean(log_det)
        + jnp.mean(jnp.log(width))
    )
