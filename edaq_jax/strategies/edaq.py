"""EDA_Q: an EDA whose inter-pose probability model is learnt by Q-learning.

Paper: Hu, Zhou, Sun, IROS 2006, section V-C, eq. (12)-(17). Each joint j at
key pose i takes one of Nd evenly spaced levels in its limits. The model is a
first-pose marginal P1[j], transfer tables T[i, j] (row = level at pose i,
column = level at pose i + 1; the Q-table with state = level at pose i and
action = level at pose i + 1) and marginals P[i, j] derived from them by
eq. (14).

The paper leaves open how its rewards are normalised, what the max term of
eq. (12) is and how Q-values become probabilities; each defensible answer is
an ``EDAQReading`` and the named ones are in ``READINGS`` (``"literal"`` is
the reading of the paper's text the project started from). docs/edaq.md maps
every equation to the code and gives the reason for each reading.

One concept, so one module over 500 lines: the paper's section V-C, every
equation of it here, so docs/edaq.md maps each equation to lines of this one
file and a reading's switches sit beside the updates they change.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping

import jax
import jax.numpy as jnp

from edaq_jax._pytree import pytree_dataclass
from edaq_jax.strategies.base import (
    INVERSE_EPSILON,
    BoxStrategy,
    check_config,
    check_regrid,
    conditional_entropy,
    finish_generation,
    float_dtype,
    inverse_cdf_levels,
    levels_to_angles,
    mean_entropy,
    minmax_normalize,
    narrowed_window,
    no_best_yet,
    normalize_distribution,
    rank_normalize,
    regrid_due,
    sanitize_fitness,
    select_elites,
    strategy_grid,
)

# The aux names any problem may supply for EDA_Q's rewards (lower is better,
# like the paper's torques and ZMP errors): a local cost per pose and
# variable, and a global cost per pose. The gait problem's key-pose torques
# and ZMP errors are read under their own names when these are absent.
LOCAL_COST_KEY = "local_cost"
GLOBAL_COST_KEY = "global_cost"
_GAIT_LOCAL_KEY = "key_pose_torque_nm"
_GAIT_GLOBAL_KEY = "key_pose_zmp_error_m"

_NORMALIZATIONS = ("minmax", "rank")
_REWARDS = ("paper", "fitness", "mixed")
_UPDATES = ("entry", "pooled", "independent")
_BOOTSTRAPS = ("marginal", "next_row")


@dataclasses.dataclass(frozen=True)
class EDAQReading:
    """One reading of the points eq. (12)-(17) leave open (hashable, static).

    Attributes:
      normalization: the operator N of eq. (16)-(17) over the selected
        samples: ``"minmax"`` (best 1, worst 0) or ``"rank"`` (the k-th best
        of n gets (n - k) / n, so heavy tails do not crush the rewards).
      reward: ``"paper"``, eq. (15) from the local and global costs (the
        fitness ranks when the problem supplies none); ``"fitness"``, N of
        the elites' standing in the full cost (constraint terms included);
        ``"mixed"``, the mean of the two.
      update: how the selected transitions change a transfer table.
        ``"entry"``: eq. (12) on each visited entry, one elite after the
        other, then rows renormalised. ``"pooled"``: every visited row moves
        by alpha towards the reward-weighted histogram of the actions taken
        from it (eq. (12) with the Q target spread over the row, so frequency
        accumulates as in eq. (13)); with ``prior`` > 0 every row is shrunk
        towards the histogram of all elites at pose i + 1. ``"independent"``:
        a control with no chain: every row of T[i] gets the eq. (13) update
        of pose i + 1, so rows stay equal and poses are sampled
        independently.
      bootstrap: the max term of eq. (12). ``"marginal"``: max_l P[i+1, j, l]
        as the paper writes it (the same for every transition of a pose and
        joint). ``"next_row"``: Q-learning's max_a' T[i + 1, j, a, a'], the
        value of the state the action reached, 0 after the last key pose.
      prior: ``"pooled"`` only: weight, in units of reward, of the all-elite
        histogram in each row's target (0: rows never visited keep their
        values).
    """

    normalization: str = "minmax"
    reward: str = "paper"
    update: str = "entry"
    bootstrap: str = "marginal"
    prior: float = 0.0

    def __post_init__(self) -> None:
        for field, allowed in (
            ("normalization", _NORMALIZATIONS),
            ("reward", _REWARDS),
            ("update", _UPDATES),
            ("bootstrap", _BOOTSTRAPS),
        ):
            value = getattr(self, field)
            if value not in allowed:
                raise ValueError(
                    f"EDAQReading.{field} = {value!r}: must be one of {', '.join(allowed)}"
                )
        prior = self.prior
        if isinstance(prior, bool) or not isinstance(prior, (int, float)) or not prior >= 0:
            raise ValueError(f"EDAQReading.prior = {prior!r}: must be a number >= 0")
        object.__setattr__(self, "prior", float(prior))


# The named readings (docs/edaq.md gives the reason for each; docs/results.md
# the pre-registered comparison that chose the default).
READINGS: dict[str, EDAQReading] = {
    "literal": EDAQReading(),
    "ranked": EDAQReading(normalization="rank", reward="mixed", bootstrap="next_row"),
    "conditional": EDAQReading(
        normalization="rank", reward="mixed", update="pooled", bootstrap="next_row"
    ),
    "pooled": EDAQReading(
        normalization="rank", reward="mixed", update="pooled", bootstrap="next_row", prior=1.0
    ),
    "pooled-fitness": EDAQReading(
        normalization="rank", reward="fitness", update="pooled", bootstrap="next_row", prior=1.0
    ),
    "independent": EDAQReading(
        normalization="rank", reward="mixed", update="independent", bootstrap="next_row"
    ),
}
DEFAULT_VARIANT = "pooled"


def resolve_reading(variant: str | EDAQReading) -> EDAQReading:
    """The ``EDAQReading`` of a name in ``READINGS`` (or the reading itself)."""
    if isinstance(variant, EDAQReading):
        return variant
    if isinstance(variant, str) and variant in READINGS:
        return READINGS[variant]
    raise ValueError(
        f"EDAQ.variant = {variant!r}: must be an EDAQReading or one of {', '.join(READINGS)}"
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
      grid_lower, grid_upper: (Nm, Nq) the window the levels span (the joint
        limits unless ``regrid_every > 0``).
      best_cost: () the best so far's fitness (+inf before any): the lowest
        finite fitness under penalty selection; under feasibility-first the
        fitness of the best in Deb's order, which can rise when a first
        feasible sample replaces an infeasible one (``base.update_best``).
      best_key_poses: (Nm, Nq) radians, the sample that reached best_cost.
      best_violation: () its total normalised violation under
        feasibility-first selection (0 when feasible); 0 under penalty
        selection once a best exists (+inf before any).
      generation: () int32 number of ``tell`` calls.
    """

    first_pose_marginal: jax.Array
    transfer_table: jax.Array
    marginals: jax.Array
    levels: jax.Array
    grid_lower: jax.Array
    grid_upper: jax.Array
    best_cost: jax.Array
    best_key_poses: jax.Array
    best_violation: jax.Array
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
    torque_nm: jax.Array | None,
    zmp_error_m: jax.Array | None,
    valid: jax.Array,
    params: EDAQParams,
    *,
    fitness: jax.Array | None = None,
    reading: EDAQReading | str = "literal",
    shape: tuple[int, int, int] | None = None,
) -> jax.Array:
    """Eq. (15)-(17): rewards of the selected samples, under a reading.

    The paper's reward is r = w_f * N(1 / |tau_ij|) + w_g * N(1 / f_i), N over
    the selected samples (per pose and joint for the local term, per pose for
    the global term). ``reading.reward`` chooses it (``"paper"``), N of the
    elites' standing in the fitness (``"fitness"``: the lowest fitness is
    best) or the mean of both (``"mixed"``); with no local and global costs
    (None) the fitness term is used alone. Non-finite terms and samples with
    ``valid`` False get 0.

    Args:
      torque_nm: (Nb, Nm, Nq) local costs (the gait's key-pose torques), or None.
      zmp_error_m: (Nb, Nm) global costs (the gait's key-pose ZMP errors), or None.
      valid: (Nb,) bool, True for selected samples with finite fitness.
      fitness: (Nb,) the selected samples' fitness; needed unless
        ``reading.reward == "paper"`` and both costs are given.
      shape: (Nb, Nm, Nq), needed when the costs are None.

    Returns:
      (Nb, Nm, Nq) rewards, finite and >= 0.
    """
    reading = resolve_reading(reading)
    normalize = rank_normalize if reading.normalization == "rank" else minmax_normalize
    have_costs = torque_nm is not None and zmp_error_m is not None
    parts = []
    if have_costs and reading.reward in ("paper", "mixed"):
        inv_torque = 1.0 / (jnp.abs(torque_nm) + INVERSE_EPSILON)
        inv_zmp = 1.0 / (jnp.abs(zmp_error_m) + INVERSE_EPSILON)
        r_local = normalize(inv_torque, valid[:, None, None], axis=0)  # eq. (16)
        r_global = normalize(inv_zmp, valid[:, None], axis=0)  # eq. (17)
        dtype = r_local.dtype
        w_f = jnp.asarray(params.w_f).astype(dtype)
        w_g = jnp.asarray(params.w_g).astype(dtype)
        parts.append(w_f * r_local + w_g * r_global[:, :, None])  # eq. (15)
    if not parts or reading.reward in ("fitness", "mixed"):
        if fitness is None:
            raise ValueError(
                "edaq_rewards: fitness is None: needed for reward "
                f"{reading.reward!r} (or when the local and global costs are missing)"
            )
        if have_costs:
            shape = torque_nm.shape
        elif shape is None:
            raise ValueError("edaq_rewards: shape is None: needed without local and global costs")
        standing = normalize(-jnp.asarray(fitness), valid, axis=0)
        parts.append(jnp.broadcast_to(standing[:, None, None], shape))
    reward = parts[0] if len(parts) == 1 else 0.5 * (parts[0] + parts[1])
    return jnp.where(jnp.isfinite(reward) & valid[:, None, None], reward, 0.0)


@dataclasses.dataclass(frozen=True)
class EDAQ(BoxStrategy):
    """EDA_Q (paper section V-C): immutable configuration.

    Attributes:
      lower, upper: (Nm, Nq) joint limits in radians (stored as tuples).
      population_size: N samples per generation (paper: 16, called Ns there).
      num_elites: Nb selected samples (paper: 4).
      num_levels: Nd levels per joint and key pose (paper: 20).
      variant: the reading of eq. (12)-(17): a name in ``READINGS`` or an
        ``EDAQReading`` (docs/edaq.md).
      regrid_every: multi-resolution grid (not in the paper): every this many
        generations each variable's levels are re-spread over a window around
        its marginal and the tables carried over (``_regrid``); 0 keeps the
        fixed grid.
    """

    num_elites: int = 4
    num_levels: int = 20
    variant: str | EDAQReading = DEFAULT_VARIANT
    regrid_every: int = 0

    def _check(self) -> None:
        check_config(type(self).__name__, self.population_size, self.num_elites, self.num_levels)
        check_regrid(type(self).__name__, self.regrid_every)
        resolve_reading(self.variant)

    @property
    def reading(self) -> EDAQReading:
        """The ``EDAQReading`` this strategy runs."""
        return resolve_reading(self.variant)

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
            grid_lower=lower,
            grid_upper=upper,
            **no_best_yet(lower, upper),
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
        grid = strategy_grid(self, state)
        return levels_to_angles(levels, grid), dataclasses.replace(state, levels=levels)

    # The signature of base.Strategy.tell, restated with this strategy's state and
    # params types (a repeat the protocol asks for, not logic to share).
    def tell(
        self,
        key: jax.Array,
        population: jax.Array,
        fitness: jax.Array,
        state: EDAQState,
        params: EDAQParams,
        *,
        aux: Mapping[str, jax.Array] | None = None,
    ) -> tuple[EDAQState, dict[str, jax.Array]]:
        """Selection, rewards and the updates of eq. (12)-(14) (steps 3-4).

        Args:
          key: unused (the update is deterministic).
          population: (N, Nm, Nq) the samples ``ask`` returned.
          fitness: (N,) cost, minimised; non-finite ranks worst.
          aux: optional. ``"local_cost"`` (N, Nm, Nq) and ``"global_cost"``
            (N, Nm), or the gait's ``"key_pose_torque_nm"`` and
            ``"key_pose_zmp_error_m"``, feed eq. (15); without them the
            rewards come from the fitness ranks. ``"feasible"`` (N,) feeds
            the feasible_fraction metric.

        Returns:
          the new state and the metrics (``base.METRIC_NAMES`` plus
          ``transfer_entropy``, the visit-weighted conditional entropy).
        """
        del key
        reading = self.reading
        nm, nq = self.shape
        n, nd = self.population_size, self.num_levels
        local_cost, global_cost = _reward_inputs(aux, n, nm, nq)
        fitness, finite = sanitize_fitness(fitness, n)
        dtype = fitness.dtype
        alpha = jnp.asarray(params.alpha).astype(dtype)
        gamma = jnp.asarray(params.gamma).astype(dtype)

        elite, valid = select_elites(
            fitness, finite, self.num_elites, self.selection_violation(aux)
        )  # step 3
        levels = state.levels[elite]  # (Nb, Nm, Nq)
        reward = edaq_rewards(
            None if local_cost is None else local_cost[elite],
            None if global_cost is None else global_cost[elite],
            valid,
            params,
            fitness=fitness[elite],
            reading=reading,
            shape=levels.shape,
        )

        # eq. (13): P1 <- (1 - alpha) P1 + alpha R1, R1 the reward-weighted
        # histogram of the selected levels at pose 1.
        first = _pbil_step(
            state.first_pose_marginal, levels[:, 0, :], reward[:, 0, :], valid, alpha, nd
        )
        first = normalize_distribution(first, params.epsilon)

        # The Q target of eq. (12) for each selected transition (s, a):
        # r of the sample at pose i + 1 plus gamma times the max term.
        s, a = levels[:, :-1], levels[:, 1:]  # (Nb, Nm - 1, Nq)
        value_next = _bootstrap_value(state, a, reading.bootstrap)
        target = reward[:, 1:] + gamma * value_next  # (Nb, Nm - 1, Nq)

        if reading.update == "entry":
            transfer = _entry_update(state.transfer_table, s, a, target, valid, alpha)
            transfer = normalize_distribution(transfer, params.epsilon, sanitize=False)
        elif reading.update == "pooled":
            transfer = _pooled_update(
                state.transfer_table, s, a, target, valid, alpha, reading.prior
            )
            transfer = normalize_distribution(transfer, params.epsilon)
        else:  # "independent": every row gets eq. (13) of pose i + 1
            nxt = jax.vmap(
                lambda p, lv, r: _pbil_step(p, lv, r, valid, alpha, nd), in_axes=(0, 1, 1)
            )(state.transfer_table[:, :, 0, :], a, reward[:, 1:])  # (Nm - 1, Nq, Nd)
            transfer = jnp.broadcast_to(nxt[:, :, None, :], state.transfer_table.shape)
            transfer = normalize_distribution(transfer, params.epsilon)

        marginals = propagate_marginals(first, transfer)  # eq. (14)
        grid_lower, grid_upper = state.grid_lower, state.grid_upper
        if self.regrid_every > 0:
            due = regrid_due(self, state.generation + 1)
            lower, upper = self.bounds()
            moved = _regrid(first, transfer, marginals, grid_lower, grid_upper, lower, upper)
            moved = (
                normalize_distribution(moved[0], params.epsilon),
                normalize_distribution(moved[1], params.epsilon),
                *moved[2:],
            )
            first, transfer, grid_lower, grid_upper = (
                jnp.where(due, new, old)
                for new, old in zip(moved, (first, transfer, grid_lower, grid_upper), strict=True)
            )
            marginals = propagate_marginals(first, transfer)

        new_state, metrics = finish_generation(
            state,
            population,
            fitness,
            finite,
            aux,
            mean_entropy(marginals),
            self.selection_violation(aux),
            first_pose_marginal=first,
            transfer_table=transfer,
            marginals=marginals,
            grid_lower=grid_lower,
            grid_upper=grid_upper,
        )
        metrics["transfer_entropy"] = conditional_entropy(marginals, transfer)
        return new_state, metrics


def _regrid(
    first: jax.Array,
    transfer: jax.Array,
    marginals: jax.Array,
    grid_lower: jax.Array,
    grid_upper: jax.Array,
    box_lower: jax.Array,
    box_upper: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Narrow every variable's window around its marginal; carry the tables over.

    With R_i the rebinning of pose i (``base.narrowed_window``): P1' = P1 R_0,
    and T'_i = W_i T_i R_{i+1}, W_i[s', s] the share of new state s' that came
    from old state s (R_i[s, s'] P_i[s], normalised over s; a new state with
    no mass gets the marginal-weighted mixture of every old row). Returned
    unnormalised, without the exploration floor.
    """
    new_lo, new_hi, rebin = narrowed_window(marginals, grid_lower, grid_upper, box_lower, box_upper)
    first = jnp.einsum("jk,jkm->jm", first, rebin[0])
    src = rebin[:-1] * marginals[:-1, :, :, None]  # (Nm - 1, Nq, s, s')
    total = jnp.sum(src, axis=-2, keepdims=True)
    fallback = jnp.broadcast_to(marginals[:-1, :, :, None], src.shape)
    mix = jnp.where(total > 0, src / jnp.where(total > 0, total, 1.0), fallback)
    rows = jnp.einsum("ijsn,ijsa->ijna", mix, transfer)  # new state, old action
    transfer = jnp.einsum("ijna,ijam->ijnm", rows, rebin[1:])
    return first, transfer, new_lo, new_hi


def _pbil_step(
    p: jax.Array, levels: jax.Array, reward: jax.Array, valid: jax.Array, alpha: jax.Array, nd: int
) -> jax.Array:
    """Eq. (13) for one pose: p (Nq, Nd) towards the reward-weighted histogram.

    ``levels``, ``reward``: (Nb, Nq). When every selected reward is 0 the
    plain histogram of the valid levels is used; with no valid sample p is
    unchanged.
    """
    dtype = p.dtype
    # (Nb, Nq, Nd): the one-hot of the levels, as a mask
    hit = levels[:, :, None] == jnp.arange(nd, dtype=levels.dtype)
    weighted = jnp.sum(jnp.where(hit, reward[:, :, None], 0.0), axis=0)
    counts = jnp.sum(jnp.where(hit & valid[:, None, None], 1.0, 0.0).astype(dtype), axis=0)
    w_total = jnp.sum(weighted, axis=-1, keepdims=True)
    c_total = jnp.sum(counts, axis=-1, keepdims=True)
    hist = jnp.where(w_total > 0, weighted, counts)
    h_total = jnp.where(w_total > 0, w_total, c_total)
    r1 = jnp.where(h_total > 0, hist / jnp.where(h_total > 0, h_total, 1.0), 0.0)
    return jnp.where(h_total > 0, (1.0 - alpha) * p + alpha * r1, p)


def _bootstrap_value(state: EDAQState, action: jax.Array, bootstrap: str) -> jax.Array:
    """The max term of eq. (12) for each selected transition, (Nb, Nm - 1, Nq).

    ``"marginal"``: max_l P[i + 1, j, l] of generation k (the paper's
    max Pro_{i+1,i+1,j}). ``"next_row"``: max_a' T[i + 1, j, a, a'], the value
    of the reached state a in the next table; 0 for the last transition,
    whose pose has no table leaving it.
    """
    nb, nt, nq = action.shape
    if bootstrap == "marginal":
        max_next = jnp.max(state.marginals[1:], axis=-1)  # (Nm - 1, Nq)
        return jnp.broadcast_to(max_next, (nb, nt, nq))
    pose = jnp.arange(nt - 1)[None, :, None]
    joint = jnp.arange(nq)[None, None, :]
    # The max of the reached rows only, not of every row of the table.
    rows = state.transfer_table[1:][pose, joint, action[:, :-1]]  # (Nb, Nm - 2, Nq, Nd)
    inner = jnp.max(rows, axis=-1)
    terminal = jnp.zeros((nb, 1, nq), dtype=inner.dtype)
    return jnp.concatenate([inner, terminal], axis=1)


def _entry_update(
    table: jax.Array,
    s: jax.Array,
    a: jax.Array,
    target: jax.Array,
    valid: jax.Array,
    alpha: jax.Array,
) -> jax.Array:
    """Eq. (12) on the visited entries, one selected sample after another.

    Best sample first (a ``lax.scan``); two elites that share a cell update it
    twice, as two experiences would.
    """
    nt, nq = table.shape[:2]
    pose = jnp.arange(nt)[:, None]
    joint = jnp.arange(nq)[None, :]

    def step(tab: jax.Array, sample: tuple) -> tuple[jax.Array, None]:
        s_b, a_b, y, ok = sample
        q = tab[pose, joint, s_b, a_b]
        q_new = q + alpha * (y - q)  # eq. (12)
        # Only these entries change, so sanitising them here keeps the
        # whole table finite and non-negative (normalize_distribution's
        # first step) without a pass over the table.
        q_new = jnp.where(jnp.isfinite(q_new) & (q_new > 0), q_new, 0.0)
        return tab.at[pose, joint, s_b, a_b].set(jnp.where(ok, q_new, q)), None

    table, _ = jax.lax.scan(step, table, (s, a, target, valid))
    return table


# _entry_update's arguments plus the prior: EDAQReading.update picks one of the
# two rules, and both take the same selected samples.
def _pooled_update(
    table: jax.Array,
    s: jax.Array,
    a: jax.Array,
    target: jax.Array,
    valid: jax.Array,
    alpha: jax.Array,
    prior: float,
) -> jax.Array:
    """Eq. (12) with the Q target spread over each visited row.

    For table i, joint j and state s, the row moves by alpha towards
    ``(C[s] + prior H) / (n_s + prior)``: C[s, a] the summed Q targets of the
    selected transitions s -> a, n_s their total and H the normalised sum of
    C over all states (every elite's action at pose i + 1). A row with no
    weight (n_s + prior = 0, or no positive target at all) is unchanged.
    """
    dtype = table.dtype
    nd = table.shape[-1]
    weight = jnp.where(valid[:, None, None] & jnp.isfinite(target), target, 0.0)
    weight = jnp.maximum(weight, 0.0).astype(dtype)
    # C[s, a] by comparisons, one elite after the other (the order of the
    # one-hot product's sum), with no one-hot or table-sized intermediate.
    level = jnp.arange(nd, dtype=s.dtype)
    counts = functools.reduce(
        jnp.add,
        (
            jnp.where(
                (s[b, ..., None, None] == level[:, None]) & (a[b, ..., None, None] == level),
                weight[b, ..., None, None],
                jnp.zeros((), dtype),
            )
            for b in range(s.shape[0])
        ),
    )  # (Nm - 1, Nq, Nd, Nd)
    row_total = jnp.sum(counts, axis=-1, keepdims=True)  # (Nm - 1, Nq, Nd, 1)
    col = jnp.sum(counts, axis=-2, keepdims=True)  # (Nm - 1, Nq, 1, Nd)
    col_total = jnp.sum(col, axis=-1, keepdims=True)
    pooled = col / jnp.where(col_total > 0, col_total, 1.0)
    prior_w = jnp.where(col_total > 0, jnp.asarray(prior, dtype=dtype), 0.0)
    denom = row_total + prior_w
    row_target = (counts + prior_w * pooled) / jnp.where(denom > 0, denom, 1.0)
    return jnp.where(denom > 0, (1.0 - alpha) * table + alpha * row_target, table)


def _reward_inputs(
    aux: Mapping[str, jax.Array] | None, n: int, nm: int, nq: int
) -> tuple[jax.Array | None, jax.Array | None]:
    """Local (N, Nm, Nq) and global (N, Nm) costs from ``aux``, or (None, None).

    ``local_cost``/``global_cost`` first, then the gait's names; a problem that
    supplies neither pair gets rewards from the fitness ranks alone.
    """
    if aux is None:
        return None, None
    if LOCAL_COST_KEY in aux or GLOBAL_COST_KEY in aux:
        names = (LOCAL_COST_KEY, GLOBAL_COST_KEY)
    elif _GAIT_LOCAL_KEY in aux or _GAIT_GLOBAL_KEY in aux:
        names = (_GAIT_LOCAL_KEY, _GAIT_GLOBAL_KEY)
    else:
        return None, None
    dtype = float_dtype()
    out = []
    for name, shape in zip(names, ((n, nm, nq), (n, nm)), strict=True):
        if name not in aux:
            raise ValueError(
                f"EDAQ.tell: aux has {names[1 - len(out)]!r} but no {name!r}: "
                f"keys are {sorted(aux)}; supply both or neither"
            )
        value = jnp.asarray(aux[name]).astype(dtype)
        if value.shape != shape:
            raise ValueError(f"EDAQ.tell: aux[{name!r}] has shape {value.shape}: must be {shape}")
        out.append(value)
    return out[0], out[1]
