"""EDA_Q: an EDA whose inter-pose probability model is learnt by Q-learning.

Paper: Hu, Zhou, Sun, IROS 2006, section V-C, eq. (12)-(17). Each joint j at
key pose i takes one of Nd evenly spaced levels in its limits. The model is a
first-pose marginal P1[j], transfer tables T[i, j] (row = level at pose i,
column = level at pose i + 1; the Q-table with state = level at pose i and
action = level at pose i + 1) and marginals P[i, j] derived from them by
eq. (14). docs/edaq.md maps every equation to the code and gives the reason
for each reading of the paper.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp

from edaq_jax._pytree import pytree_dataclass
from edaq_jax.strategies.base import (
    INVERSE_EPSILON,
    BoxStrategy,
    check_config,
    float_dtype,
    generation_metrics,
    inverse_cdf_levels,
    level_grid,
    levels_to_angles,
    mean_entropy,
    minmax_normalize,
    normalize_distribution,
    problem_bounds,
    sanitize_fitness,
    select_elites,
    update_best,
)


@pytree_dataclass
class EDAQParams:
    """Float hyperparameters (arrays, so a sweep can vmap them).

    Attributes:
      alpha: learning rate of eq. (12) and (13) (paper: 0.1).
      gamma: discount of the max term in eq. (12) (paper: 0.1).
      w_f: weight of the local (inverse torque) reward, eq. (15) (paper: 0.5).
      w_g: weight of the global (inverse ZMP error) reward, eq. (15) (paper: 0.5).
      epsilon: exploration floor: after every update each distribution is
        mixed ``(1 - epsilon) p + epsilon / Nd`` (not in the paper).
    """

    alpha: jax.Array
    gamma: jax.Array
    w_f: jax.Array
    w_g: jax.Array
    epsilon: jax.Array


@pytree_dataclass
class EDAQState:
    """EDA_Q search state.

    Attributes:
      first_pose_marginal: (Nq, Nd) P1, distribution of each joint's level at
        key pose 1.
      transfer_table: (Nm - 1, Nq, Nd, Nd) T; ``T[i, j, s, a]`` is the
        probability that joint j goes from level s at pose i to level a at
        pose i + 1. Rows (last axis) are distributions.
      marginals: (Nm, Nq, Nd) P from eq. (14); ``marginals[0]`` is P1.
      levels: (N, Nm, Nq) int32 levels of the last ``ask``, used by ``tell``.
      best_cost: () best finite fitness so far (+inf before any).
      best_key_poses: (Nm, Nq) radians, the sample that reached best_cost.
      generation: () int32 number of ``tell`` calls.
    """

    first_pose_marginal: jax.Array
    transfer_table: jax.Array
    marginals: jax.Array
    levels: jax.Array
    best_cost: jax.Array
    best_key_poses: jax.Array
    generation: jax.Array


def propagate_marginals(first_pose_marginal: jax.Array, transfer_table: jax.Array) -> jax.Array:
    """Eq. (14): P[i + 1] = normalise(T[i]^T P[i]), starting from P1.

    Args:
      first_pose_marginal: (Nq, Nd).
      transfer_table: (Nm - 1, Nq, Nd, Nd).

    Returns:
      (Nm, Nq, Nd) marginals.
    """
    marginals = [first_pose_marginal]
    for i in range(transfer_table.shape[0]):
        nxt = jnp.einsum("js,jsa->ja", marginals[-1], transfer_table[i])  # eq. (14)
        marginals.append(normalize_distribution(nxt))
    return jnp.stack(marginals)


def edaq_rewards(
    torque_nm: jax.Array, zmp_error_m: jax.Array, valid: jax.Array, params: EDAQParams
) -> jax.Array:
    """Eq. (15)-(17): rewards of the selected samples.

    r = w_f * N(1 / |tau_ij|) + w_g * N(1 / f_i), with N the min-max map into
    [0, 1] over the selected samples (per pose and joint for the local term,
    per pose for the global term). Non-finite terms and samples with
    ``valid`` False get 0.

    Args:
      torque_nm: (Nb, Nm, Nq) joint torques at the key poses.
      zmp_error_m: (Nb, Nm) |x_zmp - x_desired| at the key poses.
      valid: (Nb,) bool, True for selected samples with finite fitness.

    Returns:
      (Nb, Nm, Nq) rewards, finite.
    """
    inv_torque = 1.0 / (jnp.abs(torque_nm) + INVERSE_EPSILON)
    inv_zmp = 1.0 / (jnp.abs(zmp_error_m) + INVERSE_EPSILON)
    r_local = minmax_normalize(inv_torque, valid[:, None, None], axis=0)  # eq. (16)
    r_global = minmax_normalize(inv_zmp, valid[:, None], axis=0)  # eq. (17)
    dtype = r_local.dtype
    w_f = jnp.asarray(params.w_f).astype(dtype)
    w_g = jnp.asarray(params.w_g).astype(dtype)
    reward = w_f * r_local + w_g * r_global[:, :, None]  # eq. (15)
    return jnp.where(jnp.isfinite(reward) & valid[:, None, None], reward, 0.0)


@dataclasses.dataclass(frozen=True)
class EDAQ(BoxStrategy):
    """EDA_Q (paper section V-C): immutable configuration.

    Attributes:
      lower, upper: (Nm, Nq) joint limits in radians (stored as tuples).
      population_size: N samples per generation (paper: 16, called Ns there).
      num_elites: Nb selected samples (paper: 4).
      num_levels: Nd levels per joint and key pose (paper: 20).
    """

    num_elites: int = 4
    num_levels: int = 20

    def _check(self) -> None:
        check_config(type(self).__name__, self.population_size, self.num_elites, self.num_levels)

    @classmethod
    def from_problem(
        cls, problem: Any, population_size: int = 16, num_elites: int = 4, num_levels: int = 20
    ) -> EDAQ:
        """EDA_Q over ``problem.lower`` .. ``problem.upper`` (paper defaults)."""
        lower, upper = problem_bounds(problem)
        return cls(lower, upper, population_size, num_elites, num_levels)

    def default_params(self) -> EDAQParams:
        """The paper's hyperparameters plus the exploration floor 1e-3."""
        dtype = float_dtype()
        f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
        return EDAQParams(alpha=f(0.1), gamma=f(0.1), w_f=f(0.5), w_g=f(0.5), epsilon=f(1e-3))

    def init(self, key: jax.Array, params: EDAQParams) -> EDAQState:
        """Uniform tables (step 1 of the paper's algorithm). ``key`` is unused."""
        del key, params
        dtype = float_dtype()
        nm, nq = self.shape
        nd = self.num_levels
        first = jnp.full((nq, nd), 1.0 / nd, dtype=dtype)
        transfer = jnp.full((nm - 1, nq, nd, nd), 1.0 / nd, dtype=dtype)
        lower, upper = self.bounds()
        return EDAQState(
            first_pose_marginal=first,
            transfer_table=transfer,
            marginals=propagate_marginals(first, transfer),
            levels=jnp.zeros((self.population_size, nm, nq), dtype=jnp.int32),
            best_cost=jnp.asarray(jnp.inf, dtype=dtype),
            best_key_poses=0.5 * (lower + upper),
            generation=jnp.asarray(0, dtype=jnp.int32),
        )

    def ask(
        self, key: jax.Array, state: EDAQState, params: EDAQParams
    ) -> tuple[jax.Array, EDAQState]:
        """Ancestral sampling along the key poses (step 2).

        Returns:
          population (N, Nm, Nq) angles in radians, and the state holding the
          sampled levels.
        """
        del params
        nm, nq = self.shape
        n = self.population_size
        u = jax.random.uniform(key, (nm, n, nq), dtype=state.first_pose_marginal.dtype)
        level = inverse_cdf_levels(state.first_pose_marginal, u[0])  # (N, Nq)
        levels = [level]
        joint = jnp.arange(nq)[None, :]
        for i in range(nm - 1):
            rows = state.transfer_table[i][joint, level]  # (N, Nq, Nd): row picked by pose i
            level = inverse_cdf_levels(rows, u[i + 1])
            levels.append(level)
        levels = jnp.stack(levels, axis=1).astype(jnp.int32)
        grid = level_grid(self.lower, self.upper, self.num_levels)
        return levels_to_angles(levels, grid), dataclasses.replace(state, levels=levels)

    def tell(
        self,
        key: jax.Array,
        population: jax.Array,
        fitness: jax.Array,
        aux: Mapping[str, jax.Array],
        state: EDAQState,
        params: EDAQParams,
    ) -> tuple[EDAQState, dict[str, jax.Array]]:
        """Selection, rewards and the updates of eq. (12)-(14) (steps 3-4).

        Args:
          key: unused (the update is deterministic).
          population: (N, Nm, Nq) the samples ``ask`` returned.
          fitness: (N,) cost, minimised; non-finite ranks worst.
          aux: ``"key_pose_torque_nm"`` (N, Nm, Nq), ``"key_pose_zmp_error_m"``
            (N, Nm) and ``"feasible"`` (N,).

        Returns:
          the new state and the metrics (``base.METRIC_NAMES`` plus
          ``transfer_entropy``).
        """
        del key
        nm, nq = self.shape
        n, nd = self.population_size, self.num_levels
        torque, zmp_error = _reward_inputs(aux, n, nm, nq)
        fitness, finite = sanitize_fitness(fitness, n)
        dtype = fitness.dtype
        alpha = jnp.asarray(params.alpha).astype(dtype)
        gamma = jnp.asarray(params.gamma).astype(dtype)

        elite, valid = select_elites(fitness, finite, self.num_elites)  # step 3
        levels = state.levels[elite]  # (Nb, Nm, Nq)
        reward = edaq_rewards(torque[elite], zmp_error[elite], valid, params)

        # eq. (13): P1 <- (1 - alpha) P1 + alpha R1, R1 the reward-weighted
        # histogram of the selected levels at pose 1.
        onehot = jax.nn.one_hot(levels[:, 0, :], nd, dtype=dtype)  # (Nb, Nq, Nd)
        weighted = jnp.sum(reward[:, 0, :, None] * onehot, axis=0)
        counts = jnp.sum(valid.astype(dtype)[:, None, None] * onehot, axis=0)
        w_total = jnp.sum(weighted, axis=-1, keepdims=True)
        c_total = jnp.sum(counts, axis=-1, keepdims=True)
        hist = jnp.where(w_total > 0, weighted, counts)
        h_total = jnp.where(w_total > 0, w_total, c_total)
        r1 = jnp.where(h_total > 0, hist / jnp.where(h_total > 0, h_total, 1.0), 0.0)
        first = state.first_pose_marginal
        first = jnp.where(h_total > 0, (1.0 - alpha) * first + alpha * r1, first)  # eq. (13)
        first = normalize_distribution(first, params.epsilon)

        # eq. (12): one Q-learning step per selected transition (s, a), best
        # sample first; the max term is the largest probability of the next
        # pose's marginal P[i + 1] of generation k (the paper's
        # max Pro_{i+1,i+1,j}), the reward that of the sample at pose i + 1.
        max_next = jnp.max(state.marginals[1:], axis=-1)  # (Nm - 1, Nq)
        pose = jnp.arange(nm - 1)[:, None]
        joint = jnp.arange(nq)[None, :]

        def q_update(table: jax.Array, sample: tuple) -> tuple[jax.Array, None]:
            lv, r, ok = sample
            s, a = lv[:-1], lv[1:]  # (Nm - 1, Nq) levels at pose i and i + 1
            q = table[pose, joint, s, a]
            q_new = q + alpha * (r[1:] + gamma * max_next - q)  # eq. (12)
            # Only these entries change, so sanitising them here keeps the
            # whole table finite and non-negative (normalize_distribution's
            # first step) without a pass over the table.
            q_new = jnp.where(jnp.isfinite(q_new) & (q_new > 0), q_new, 0.0)
            return table.at[pose, joint, s, a].set(jnp.where(ok, q_new, q)), None

        transfer, _ = jax.lax.scan(q_update, state.transfer_table, (levels, reward, valid))
        transfer = normalize_distribution(transfer, params.epsilon, sanitize=False)

        marginals = propagate_marginals(first, transfer)  # eq. (14)

        best_cost, best_key_poses, gen_best = update_best(
            state.best_cost, state.best_key_poses, population, fitness, finite
        )
        new_state = EDAQState(
            first_pose_marginal=first,
            transfer_table=transfer,
            marginals=marginals,
            levels=state.levels,
            best_cost=best_cost,
            best_key_poses=best_key_poses,
            generation=state.generation + 1,
        )
        metrics = generation_metrics(
            fitness, finite, aux, best_cost, gen_best, mean_entropy(marginals)
        )
        metrics["transfer_entropy"] = mean_entropy(transfer)
        return new_state, metrics


def _reward_inputs(
    aux: Mapping[str, jax.Array] | None, n: int, nm: int, nq: int
) -> tuple[jax.Array, jax.Array]:
    """Key-pose torques (N, Nm, Nq) and ZMP errors (N, Nm) from ``aux``, checked."""
    if aux is None:
        raise ValueError(
            "EDAQ.tell: aux is None: must hold key_pose_torque_nm, key_pose_zmp_error_m"
        )
    dtype = float_dtype()
    expected = {"key_pose_torque_nm": (n, nm, nq), "key_pose_zmp_error_m": (n, nm)}
    out = []
    for name, shape in expected.items():
        if name not in aux:
            raise ValueError(f"EDAQ.tell: aux has no {name!r}: keys are {sorted(aux)}")
        value = jnp.asarray(aux[name]).astype(dtype)
        if value.shape != shape:
            raise ValueError(f"EDAQ.tell: aux[{name!r}] has shape {value.shape}: must be {shape}")
        out.append(value)
    return out[0], out[1]
