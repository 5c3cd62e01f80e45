"""The strategy protocol and the pieces every strategy shares.

A strategy is immutable configuration (a frozen, hashable dataclass: sizes and
the joint-limit box as tuples), so it can be closed over or passed as a static
argument to ``jax.jit``. Its methods are pure functions of explicit ``State``
and ``Params`` pytrees, in the evosax shape::

    params = strategy.default_params()
    state = strategy.init(key, params)
    population, state = strategy.ask(key, state, params)   # (N, Nm, Nq) radians
    state, metrics = strategy.tell(key, population, fitness, state, params, aux=aux)

Fitness is minimised. A non-finite fitness value (NaN, +inf or -inf) marks a
failed evaluation: it ranks worst, never becomes the best so far and gives no
reward.

One concept (what every strategy shares: the protocol, the level grids,
selection, the best so far, the end of a generation, the distributions'
normalisation and entropy), so one module over 500 lines: a new strategy
finds every shared piece in one place.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, Protocol, Self

import jax
import jax.numpy as jnp
import numpy as np

from edaq_jax._checks import FieldTypeError, describe

# Added to |tau| and f before taking the inverse in the rewards (eq. 16, 17),
# so a zero torque or a zero ZMP error gives a large finite value, not inf.
INVERSE_EPSILON = 1e-12

# How selection treats the constraints: "penalty" ranks by the (penalised)
# fitness alone; "feasibility_first" is Deb's (2000) order (select_elites).
CONSTRAINT_HANDLING = ("penalty", "feasibility_first")

METRIC_NAMES = ("best_cost", "gen_best", "gen_mean", "entropy", "feasible_fraction")


class Strategy(Protocol):
    """What ``edaq_jax.search.fused`` needs from a strategy."""

    population_size: int

    def default_params(self) -> Any: ...

    def init(self, key: jax.Array, params: Any) -> Any: ...

    def ask(self, key: jax.Array, state: Any, params: Any) -> tuple[jax.Array, Any]: ...

    def tell(
        self,
        key: jax.Array,
        population: jax.Array,
        fitness: jax.Array,
        state: Any,
        params: Any,
        *,
        aux: Mapping[str, jax.Array] | None = None,
    ) -> tuple[Any, dict[str, jax.Array]]: ...


def float_dtype() -> np.dtype:
    """The default JAX float dtype: float32, or float64 when x64 is enabled."""
    return jax.dtypes.canonicalize_dtype(jnp.float64)


def check_config(
    cls_name: str,
    population_size: int,
    num_elites: int | None = None,
    num_levels: int | None = None,
) -> None:
    """Raise ``ValueError`` naming the field when a size is out of range."""

    def _int(name: str, value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise FieldTypeError(f"{cls_name}.{name} = {describe(value)}: must be an integer")
        return int(value)

    n = _int("population_size", population_size)
    if n < 2:
        raise ValueError(f"{cls_name}.population_size = {n}: must be >= 2")
    if num_elites is not None:
        nb = _int("num_elites", num_elites)
        if not 1 <= nb < n:
            raise ValueError(
                f"{cls_name}.num_elites = {nb}: must satisfy 1 <= num_elites < "
                f"population_size = {n}"
            )
    if num_levels is not None:
        nd = _int("num_levels", num_levels)
        if nd < 2:
            raise ValueError(f"{cls_name}.num_levels = {nd}: must be >= 2")


def _real_array(cls_name: str, name: str, value: Any) -> np.ndarray:
    """``value`` as a float64 array, or ``FieldTypeError`` if it is not real numbers."""
    try:
        array = np.asarray(value)
    except (TypeError, ValueError):  # ragged nested lists
        array = np.asarray(None, dtype=object)
    if array.dtype.kind not in "iuf":
        raise FieldTypeError(
            f"{cls_name}.{name} = {describe(value)}: must be a real (Nm, Nq) or (D,) array "
            "of joint limits in radians (float or integer)"
        )
    return array.astype(np.float64)


def box_shape(shape: tuple[int, ...]) -> tuple[int, ...]:
    """The (Nm, Nq) shape a strategy searches for a box of ``shape``: a flat
    (D,) box is (D, 1), D scalar variables in a chain; others are unchanged."""
    return (shape[0], 1) if len(shape) == 1 else tuple(shape)


def bounds_to_tuples(cls_name: str, lower: Any, upper: Any) -> tuple[tuple, tuple]:
    """Validate a joint-limit box and return it as hashable tuples of tuples.

    Args:
      lower, upper: (Nm, Nq) joint limits in radians (key poses x joints), or
        a flat (D,) box, stored as (D, 1) (``box_shape``): real numbers
        (float or integer; complex, boolean, text and None are refused with
        a ``FieldTypeError``, not cast).
    """
    lo = _real_array(cls_name, "lower", lower)
    hi = _real_array(cls_name, "upper", upper)
    if lo.ndim not in (1, 2):
        raise ValueError(
            f"{cls_name}.lower has shape {lo.shape}: must be 2-D (key poses, joints) or a "
            "flat (D,) box"
        )
    if hi.ndim == lo.ndim == 1:
        lo, hi = lo[:, None], hi[:, None]
    if hi.shape != lo.shape:
        raise ValueError(
            f"{cls_name}.upper has shape {hi.shape}: must equal lower's shape {lo.shape}"
        )
    if lo.shape[0] < 1 or lo.shape[1] < 1:
        raise ValueError(f"{cls_name}.lower has shape {lo.shape}: must be non-empty")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError(f"{cls_name}.lower/upper: must be finite, got {lo!r}, {hi!r}")
    if not np.all(lo < hi):
        bad = tuple(int(i) for i in np.argwhere(~(lo < hi))[0])
        raise ValueError(
            f"{cls_name}.lower{list(bad)} = {lo[bad]!r} >= upper{list(bad)} = {hi[bad]!r}: "
            "must have lower < upper everywhere"
        )
    as_tuple = lambda a: tuple(tuple(float(v) for v in row) for row in a)  # noqa: E731
    return as_tuple(lo), as_tuple(hi)


@dataclasses.dataclass(frozen=True)
class BoxStrategy:
    """Configuration shared by all strategies: the joint-limit box and N.

    Attributes:
      lower, upper: (Nm, Nq) joint limits in radians, stored as tuples so the
        strategy is hashable (arrays are accepted and converted); a flat (D,)
        box is stored as (D, 1), a chain over D scalar variables.
      population_size: N, samples per generation.
      constraint_handling: ``"penalty"`` (selection by the penalised cost, the
        paper) or ``"feasibility_first"`` (Deb 2000, ``select_elites``; needs
        ``aux["violation"]``); keyword only.
    """

    lower: tuple
    upper: tuple
    population_size: int = 16
    constraint_handling: str = dataclasses.field(default="penalty", kw_only=True)

    def __post_init__(self) -> None:
        name = type(self).__name__
        lo, hi = bounds_to_tuples(name, self.lower, self.upper)
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)
        if self.constraint_handling not in CONSTRAINT_HANDLING:
            raise ValueError(
                f"{name}.constraint_handling = {self.constraint_handling!r}: must be one of "
                f"{', '.join(CONSTRAINT_HANDLING)}"
            )
        self._check()

    def selection_violation(self, aux: Mapping[str, jax.Array] | None) -> jax.Array | None:
        """``aux["violation"]`` (N,) under feasibility-first selection, else None."""
        if self.constraint_handling == "penalty":
            return None
        name = type(self).__name__
        if aux is None or "violation" not in aux:
            keys = "none" if aux is None else sorted(aux)
            raise ValueError(
                f"{name}.tell: constraint_handling = 'feasibility_first' needs "
                f"aux['violation'] (N,), the total normalised violation; aux keys: {keys}"
            )
        violation = jnp.asarray(aux["violation"]).astype(float_dtype())
        if violation.shape != (self.population_size,):
            raise ValueError(
                f"{name}.tell: aux['violation'] has shape {violation.shape}: must be "
                f"({self.population_size},)"
            )
        return violation

    def _check(self) -> None:
        check_config(type(self).__name__, self.population_size)

    @classmethod
    def from_problem(cls, problem: Any, *args: Any, **kwargs: Any) -> Any:
        """This strategy over ``problem.lower`` .. ``problem.upper`` (the joint limits).

        The other arguments are the class's own fields after ``lower`` and
        ``upper``, in order (``population_size``, then e.g. ``num_elites``,
        ``num_levels``), and the keyword-only ``constraint_handling``.
        """
        return cls(*problem_bounds(problem), *args, **kwargs)

    @classmethod
    def from_bounds(cls, lower: Any, upper: Any, *args: Any, **kwargs: Any) -> Self:
        """This strategy on any box objective: ``lower``, ``upper`` of shape
        (Nm, Nq), or (D,) (stored as (D, 1)).

        Populations have shape (N, Nm, Nq) (N, D, 1 for a flat box;
        ``optimize`` and the sweeps hand a problem with a flat box its own
        (N, D)).  A chain (EDA_Q, EDAQChain) runs along the first axis.  The
        other arguments are those of ``from_problem``: the class's own fields
        after the box, in order, and the keyword-only ``constraint_handling``.
        """
        return cls(lower, upper, *args, **kwargs)

    @property
    def shape(self) -> tuple[int, int]:
        """(Nm, Nq): key poses x joints."""
        return len(self.lower), len(self.lower[0])

    def bounds(self) -> tuple[jax.Array, jax.Array]:
        """(lower, upper) as (Nm, Nq) arrays of the default float dtype."""
        dtype = float_dtype()
        return jnp.asarray(self.lower, dtype=dtype), jnp.asarray(self.upper, dtype=dtype)


def problem_bounds(problem: Any) -> tuple[np.ndarray, np.ndarray]:
    """``problem.lower`` and ``problem.upper`` as float64 numpy arrays.

    Raises:
      FieldTypeError: ``problem`` has no ``lower`` and ``upper`` (None, a
        string, a model instead of a problem).
    """
    lower, upper = getattr(problem, "lower", None), getattr(problem, "upper", None)
    if lower is None or upper is None or callable(lower) or callable(upper):  # str.lower
        raise FieldTypeError(
            f"problem = {describe(problem)}: must be a problem with lower and upper bounds "
            "(a GaitProblem, e.g. GaitProblem.paper(), or a SyntheticProblem)"
        )
    return (
        _real_array("problem", "lower", lower),
        _real_array("problem", "upper", upper),
    )


def level_grid(lower: tuple, upper: tuple, num_levels: int) -> jax.Array:
    """The Nd evenly spaced values of every variable, both limits included.

    Returns:
      (Nm, Nq, Nd) angles in radians; [..., 0] is exactly lower and [..., -1]
      exactly upper.
    """
    lo = np.asarray(lower, dtype=np.float64)[..., None]
    hi = np.asarray(upper, dtype=np.float64)[..., None]
    t = np.linspace(0.0, 1.0, num_levels)
    grid = lo + (hi - lo) * t
    grid[..., 0] = lo[..., 0]
    grid[..., -1] = hi[..., 0]
    return jnp.asarray(grid, dtype=float_dtype())


def window_grid(grid_lower: jax.Array, grid_upper: jax.Array, num_levels: int) -> jax.Array:
    """The Nd evenly spaced values of each variable's current window.

    Args:
      grid_lower, grid_upper: (Nm, Nq) window of every variable (the joint
        limits until a multi-resolution step narrows it).

    Returns:
      (Nm, Nq, Nd); [..., 0] is exactly grid_lower and [..., -1] grid_upper.
    """
    t = jnp.linspace(0.0, 1.0, num_levels, dtype=grid_lower.dtype)
    grid = grid_lower[..., None] + (grid_upper - grid_lower)[..., None] * t
    return grid.at[..., -1].set(grid_upper)


def narrowed_window(
    p: jax.Array,
    grid_lower: jax.Array,
    grid_upper: jax.Array,
    box_lower: jax.Array,
    box_upper: jax.Array,
    num_sigmas: float = 3.0,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """A multi-resolution step: a window around each distribution, and the rebinning.

    The new window of a variable is centred on its distribution's mean and is
    ``2 (num_sigmas std + one current level spacing)`` wide, at least one
    level spacing of the full box (so the resolution gets at most Nd - 1
    times finer than the paper's grid) and at most the box, shifted to stay
    inside the box. Probability moves to the new levels by the overlap of
    the cells (each level the centre of a cell one spacing wide) of the old
    and new grids.

    Args:
      p: (Nm, Nq, Nd) distributions on the current windows.
      grid_lower, grid_upper: (Nm, Nq) current windows.
      box_lower, box_upper: (Nm, Nq) the joint limits.

    Returns:
      (new_lower, new_upper, rebin) with rebin (Nm, Nq, Nd, Nd), ``rebin[k, m]``
      the share of old level k's cell that falls in new level m's cell (rows
      sum to at most 1: mass outside the new window is dropped).
    """
    nd = p.shape[-1]
    x = window_grid(grid_lower, grid_upper, nd)
    mean = jnp.sum(p * x, axis=-1)
    std = jnp.sqrt(jnp.maximum(jnp.sum(p * (x - mean[..., None]) ** 2, axis=-1), 0.0))
    spacing = (grid_upper - grid_lower) / (nd - 1)
    box_half = (box_upper - box_lower) / 2.0
    half = jnp.clip(num_sigmas * std + spacing, box_half / (nd - 1), box_half)
    centre = jnp.clip(mean, box_lower + half, box_upper - half)
    new_lower, new_upper = centre - half, centre + half
    new_x = window_grid(new_lower, new_upper, nd)
    new_spacing = (new_upper - new_lower) / (nd - 1)
    lo_old = x - spacing[..., None] / 2
    hi_old = x + spacing[..., None] / 2
    lo_new = new_x - new_spacing[..., None] / 2
    hi_new = new_x + new_spacing[..., None] / 2
    overlap = jnp.minimum(hi_old[..., :, None], hi_new[..., None, :]) - jnp.maximum(
        lo_old[..., :, None], lo_new[..., None, :]
    )
    rebin = jnp.maximum(overlap, 0.0) / spacing[..., None, None]
    return new_lower, new_upper, rebin


def check_regrid(cls_name: str, regrid_every: Any) -> None:
    """``regrid_every``: an integer >= 0 (0: the paper's fixed grid)."""
    if isinstance(regrid_every, bool) or not isinstance(regrid_every, (int, np.integer)):
        raise ValueError(f"{cls_name}.regrid_every = {regrid_every!r}: must be an integer >= 0")
    if regrid_every < 0:
        raise ValueError(f"{cls_name}.regrid_every = {regrid_every}: must be an integer >= 0")


def strategy_grid(strategy: Any, state: Any) -> jax.Array:
    """(Nm, Nq, Nd) level values: the fixed grid, or the state's windows when
    the strategy re-grids (``regrid_every > 0``)."""
    if strategy.regrid_every == 0:
        return level_grid(strategy.lower, strategy.upper, strategy.num_levels)
    return window_grid(state.grid_lower, state.grid_upper, strategy.num_levels)


def regrid_due(strategy: Any, generation: jax.Array) -> jax.Array:
    """True after every ``regrid_every``-th ``tell`` (generation counted after it)."""
    return (generation % max(strategy.regrid_every, 1)) == 0


def levels_to_angles(levels: jax.Array, grid: jax.Array) -> jax.Array:
    """Map integer levels (N, Nm, Nq) to angles (N, Nm, Nq) through ``grid``."""
    values = jnp.broadcast_to(grid, levels.shape + grid.shape[-1:])
    return jnp.take_along_axis(values, levels[..., None], axis=-1)[..., 0]


def sanitize_fitness(fitness: jax.Array, population_size: int) -> tuple[jax.Array, jax.Array]:
    """Cast fitness to the default float dtype; return it and its finite mask."""
    fitness = jnp.asarray(fitness).astype(float_dtype())
    if fitness.shape != (population_size,):
        raise ValueError(
            f"fitness has shape {fitness.shape}: must be (population_size,) = ({population_size},)"
        )
    return fitness, jnp.isfinite(fitness)


def violation_excess(violation: jax.Array) -> jax.Array:
    """Feasibility-first's key: the violation above 0, 0 when feasible, +inf
    where it is NaN (a NaN violation ranks as the largest)."""
    return jnp.where(jnp.isnan(violation), jnp.inf, jnp.maximum(violation, 0.0))


def select_elites(
    fitness: jax.Array, finite: jax.Array, num_elites: int, violation: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """Indices of the Nb lowest finite fitness values, best first.

    Non-finite values rank worst; ties keep population order (stable sort).
    With ``violation`` (N,), the total normalised constraint violation
    (0 when feasible), the order is feasibility-first (Deb 2000): feasible
    samples by fitness, then infeasible ones by violation (a NaN violation
    ranks as the largest).

    Returns:
      (Nb,) int indices and (Nb,) bool mask, True where the elite's fitness is
      finite (fewer than Nb finite values leave failed samples in the set).
    """
    ranked = jnp.where(finite, fitness, jnp.inf)
    if violation is None:
        # The same order either way; the comparisons' N^2 outgrow a sort of a
        # long row (CMA-ES ranks its whole population: 4096^2 at the largest split).
        if ranked.shape[0] <= STABLE_ORDER_MAX:
            order = stable_order(ranked, num_elites)
        else:
            order = jnp.argsort(ranked, stable=True)[:num_elites]
        return order, finite[order]
    excess = violation_excess(violation)
    infeasible = excess > 0
    # lexsort: the last key is the primary one; stable, so ties keep order.
    order = jnp.lexsort((jnp.where(infeasible, 0.0, ranked), excess))[:num_elites]
    return order, finite[order]


# Populations up to this size are ordered by ``stable_order``'s comparisons, larger
# ones by a stable sort (select_elites).
STABLE_ORDER_MAX = 128


def stable_order(x: jax.Array, count: int) -> jax.Array:
    """``jnp.argsort(x, stable=True)[:count]`` for a NaN-free (N,) ``x``, by comparisons.

    Each entry's rank is the number of entries below it plus the equal ones
    before it; the k-th index is the one of rank k.  N^2 comparisons and no
    sort: XLA:CPU runs a vmapped sort of a short row as a comparator call per
    step, which cost EDA_Q and UMDA more than the rest of their selection.
    """
    n = x.shape[0]
    index = jnp.arange(n, dtype=jnp.int32)
    before = index[None, :] < index[:, None]  # [b, c]: c comes before b
    below = (x[None, :] < x[:, None]) | ((x[None, :] == x[:, None]) & before)
    rank = jnp.sum(below, axis=1, dtype=jnp.int32)  # (N,) a permutation of 0..N-1
    picked = rank[None, :] == jnp.arange(count, dtype=jnp.int32)[:, None]  # (count, N)
    return jnp.sum(jnp.where(picked, index[None, :], 0), axis=1, dtype=jnp.int32)


def update_best(
    best_cost: jax.Array,
    best_key_poses: jax.Array,
    population: jax.Array,
    fitness: jax.Array,
    finite: jax.Array,
    best_violation: jax.Array | None = None,
    violation: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Best-so-far bookkeeping, in the order selection uses.

    Without ``violation`` (penalty selection) the best is the lowest finite
    fitness. With ``violation`` (N,) (feasibility-first selection) it is
    ``select_elites``' order (Deb 2000) applied across generations: a
    feasible gait (violation 0) beats every infeasible one, feasible gaits
    compare by fitness, infeasible ones by violation (fitness breaking a
    tie; a NaN violation ranks as the largest). A sample with non-finite
    fitness never becomes the best. Penalty selection is the same order
    with every violation 0.

    Args:
      best_violation: () the best's violation so far (+inf before any best);
        None is read as +inf.

    Returns:
      (best_cost, best_key_poses (Nm, Nq), best_violation, gen_best);
      gen_best is the generation's lowest finite fitness (+inf when none is
      finite), which under feasibility-first need not be the candidate.
    """
    ranked = jnp.where(finite, fitness, jnp.inf)
    gen_best = jnp.min(ranked)
    if best_violation is None:
        best_violation = jnp.asarray(jnp.inf, dtype=best_cost.dtype)
    if violation is None:
        excess = jnp.zeros_like(ranked)
        i = jnp.argmin(ranked)
    else:
        excess = jnp.where(finite, violation_excess(violation), jnp.inf).astype(ranked.dtype)
        # Feasible by fitness, infeasible by violation then fitness.
        i = jnp.lexsort((ranked, excess))[0]
    improved = finite[i] & (
        (excess[i] < best_violation) | ((excess[i] == best_violation) & (ranked[i] < best_cost))
    )
    best_cost = jnp.where(improved, ranked[i], best_cost)
    best_violation = jnp.where(improved, excess[i], best_violation)
    candidate = population[i].astype(best_key_poses.dtype)
    best_key_poses = jnp.where(improved, candidate, best_key_poses)
    return best_cost, best_key_poses, best_violation, gen_best


def no_best_yet(lower: jax.Array, upper: jax.Array) -> dict[str, jax.Array]:
    """The best-so-far fields of a fresh state: no cost yet (+inf), the box's
    middle as the best key poses, no violation yet (+inf), generation 0."""
    return dict(
        best_cost=jnp.asarray(jnp.inf, dtype=lower.dtype),
        best_key_poses=0.5 * (lower + upper),
        best_violation=jnp.asarray(jnp.inf, dtype=lower.dtype),
        generation=jnp.asarray(0, dtype=jnp.int32),
    )


def finish_generation(
    state: Any,
    population: jax.Array,
    fitness: jax.Array,
    finite: jax.Array,
    aux: Mapping[str, jax.Array] | None,
    entropy: jax.Array,
    violation: jax.Array | None = None,
    **model: jax.Array,
) -> tuple[Any, dict[str, jax.Array]]:
    """The end of every strategy's ``tell``: the new state and the metrics.

    The new state is ``state`` with the model's new arrays (``model``, by
    field name), the best so far updated from this generation
    (``update_best``, in the selection's order: ``violation`` is
    ``selection_violation(aux)``, None under penalty selection) and the
    generation counter advanced; the metrics are ``generation_metrics`` with
    the model's ``entropy``.
    """
    best_cost, best_key_poses, best_violation, gen_best = update_best(
        state.best_cost,
        state.best_key_poses,
        population,
        fitness,
        finite,
        state.best_violation,
        violation,
    )
    new_state = dataclasses.replace(
        state,
        best_cost=best_cost,
        best_key_poses=best_key_poses,
        best_violation=best_violation,
        generation=state.generation + 1,
        **model,
    )
    return new_state, generation_metrics(fitness, finite, aux, best_cost, gen_best, entropy)


def finite_update(state: Any, any_valid: jax.Array, **model: jax.Array) -> dict[str, jax.Array]:
    """The model's new arrays, or all of the state's old ones when the update is
    unusable: no valid sample this generation (``any_valid`` False) or a new
    array that is not finite everywhere. For the continuous models (CMA-ES,
    SNES, EDAQChain), whose step sizes and factorisations can overflow."""
    ok = jnp.asarray(any_valid)
    for value in model.values():
        ok = ok & jnp.all(jnp.isfinite(value))
    return {name: jnp.where(ok, value, getattr(state, name)) for name, value in model.items()}


def generation_metrics(
    fitness: jax.Array,
    finite: jax.Array,
    aux: Mapping[str, jax.Array] | None,
    best_cost: jax.Array,
    gen_best: jax.Array,
    entropy: jax.Array,
) -> dict[str, jax.Array]:
    """The metrics every ``tell`` returns (keys ``METRIC_NAMES``).

    gen_mean is the mean over finite fitness values (NaN when there are none);
    feasible_fraction is ``aux["feasible"].mean()`` (NaN when aux has none).
    """
    dtype = float_dtype()
    count = jnp.sum(finite)
    total = jnp.sum(jnp.where(finite, fitness, 0.0))
    gen_mean = jnp.where(count > 0, total / jnp.maximum(count, 1).astype(dtype), jnp.nan)
    if aux is not None and "feasible" in aux:
        feasible_fraction = jnp.mean(jnp.asarray(aux["feasible"]).astype(dtype))
    else:
        feasible_fraction = jnp.asarray(jnp.nan, dtype=dtype)
    return {
        "best_cost": best_cost,
        "gen_best": gen_best,
        "gen_mean": gen_mean.astype(dtype),
        "entropy": jnp.asarray(entropy).astype(dtype),
        "feasible_fraction": feasible_fraction,
    }


def normalize_distribution(p: jax.Array, epsilon: Any = 0.0, *, sanitize: bool = True) -> jax.Array:
    """Make every slice along the last axis a distribution with a floor.

    Negative and non-finite entries become 0; a slice summing to 0 becomes
    uniform; then ``(1 - epsilon) p + epsilon / Nd`` mixes in the exploration
    floor (``epsilon`` clipped to [0, 1]), so no level has probability 0 when
    ``epsilon > 0``.

    Args:
      sanitize: False skips the first step, for callers whose entries are
        already finite and non-negative (EDA_Q's transfer table, whose update
        sanitises the few entries it writes): on a large table that pass
        costs as much as the rest of the update.
    """
    num_levels = p.shape[-1]
    if sanitize:
        p = jnp.where(jnp.isfinite(p) & (p > 0), p, 0.0)
    total = jnp.sum(p, axis=-1, keepdims=True)
    eps = jnp.clip(jnp.asarray(epsilon).astype(p.dtype), 0.0, 1.0)
    # One divide per distribution, not per entry: a per-row scale.
    scale = (1.0 - eps) / jnp.where(total > 0, total, 1.0)
    return jnp.where(total > 0, p * scale, (1.0 - eps) / num_levels) + eps / num_levels


def inverse_cdf_levels(probs: jax.Array, u: jax.Array) -> jax.Array:
    """Categorical draws by inverting the cumulative distribution.

    Level k is drawn when ``c[k-1] <= u * c[-1] < c[k]``, ``c`` the running
    sum of ``probs`` along its last axis, so each draw costs one uniform (the
    Gumbel-max trick of ``jax.random.categorical`` costs Nd of them and two
    logarithms each). A level of probability 0 is never drawn (up to
    ``u * c[-1]`` rounding up to ``c[-1]``, which needs u within 2**-24 of 1
    and the last levels at probability 0). ``probs`` need not be normalised.

    Args:
      probs: (..., Nd) non-negative weights, broadcastable against
        ``u.shape + (Nd,)``.
      u: uniforms in [0, 1).

    Returns:
      int32 levels in [0, Nd), of the broadcast shape of ``u`` and
      ``probs[..., 0]``.
    """
    nd = probs.shape[-1]
    # Running sums as a product with the upper-triangular ones: one matmul,
    # which CPU XLA runs much faster than cumsum's reduce-window; HIGHEST
    # keeps full float32 on accelerators that would round to TF32/bf16.
    upper = jnp.triu(jnp.ones((nd, nd), dtype=probs.dtype))
    cdf = jnp.matmul(probs, upper, precision=jax.lax.Precision.HIGHEST)
    x = u.astype(cdf.dtype) * cdf[..., -1]
    return jnp.sum(cdf[..., :-1] <= x[..., None], axis=-1, dtype=jnp.int32)


def mean_entropy(p: jax.Array) -> jax.Array:
    """Mean entropy in nats of the distributions along the last axis.

    ``p log p`` is taken as 0 at p = 0 through ``log(max(p, tiny))`` (0 times
    a finite number): a select around the logarithm made XLA's CPU loop four
    times slower, and EDA_Q takes this over its whole transfer table every
    generation.
    """
    tiny = jnp.finfo(p.dtype).tiny
    return jnp.mean(-jnp.sum(p * jnp.log(jnp.maximum(p, tiny)), axis=-1))


def minmax_normalize(x: jax.Array, valid: jax.Array, axis: int = 0) -> jax.Array:
    """The paper's normalisation operator N over a set of samples.

    Min-max scaling into [0, 1] along ``axis`` (the selected samples), using
    only entries that are finite and ``valid``. Where all those entries are
    equal (or there is one) they map to 1. Invalid or non-finite entries map
    to 0.
    """
    ok = valid & jnp.isfinite(x)
    lo = jnp.min(jnp.where(ok, x, jnp.inf), axis=axis, keepdims=True)
    hi = jnp.max(jnp.where(ok, x, -jnp.inf), axis=axis, keepdims=True)
    span = hi - lo
    spread = jnp.isfinite(span) & (span > 0)
    scaled = (jnp.where(ok, x, lo) - lo) / jnp.where(spread, span, 1.0)
    scaled = jnp.where(spread, scaled, 1.0)
    return jnp.where(ok, jnp.clip(scaled, 0.0, 1.0), 0.0)


def rank_normalize(x: jax.Array, valid: jax.Array, axis: int = 0) -> jax.Array:
    """A rank-based normalisation operator N over a set of samples.

    Along ``axis`` (the selected samples), the valid finite entry with the
    largest value maps to 1 and the k-th largest to ``(n - k) / n``, n the
    number of valid finite entries (ties share the better rank), so the
    smallest maps to ``1 / n``: every valid sample keeps a positive reward
    whatever the tails of ``x``. Invalid or non-finite entries map to 0.
    """
    ok = valid & jnp.isfinite(x)
    xa = jnp.moveaxis(jnp.where(ok, x, -jnp.inf), axis, 0)
    oka = jnp.moveaxis(ok, axis, 0)
    # better[b] = number of valid entries strictly larger than entry b.
    better = jnp.sum((xa[None, :] > xa[:, None]) & oka[None, :], axis=1)
    n = jnp.sum(oka, axis=0, keepdims=True).astype(xa.dtype)
    scaled = (n - better.astype(xa.dtype)) / jnp.maximum(n, 1.0)
    return jnp.moveaxis(jnp.where(oka, scaled, 0.0), 0, axis)


def conditional_entropy(marginals: jax.Array, transfer_table: jax.Array) -> jax.Array:
    """Mean visit-weighted conditional entropy H(pose i + 1 | pose i) in nats.

    ``sum_s P[i, j, s] H(T[i, j, s, :])``, averaged over transitions i and
    variables j: each row of a transfer table counts as often as its state
    is sampled, so rows never visited (still uniform) do not mask what the
    visited ones learnt.

    Args:
      marginals: (Nm, Nq, Nd) P; only P[:-1] is used.
      transfer_table: (Nm - 1, Nq, Nd, Nd) T.
    """
    tiny = jnp.finfo(transfer_table.dtype).tiny
    row_entropy = -jnp.sum(transfer_table * jnp.log(jnp.maximum(transfer_table, tiny)), axis=-1)
    return jnp.mean(jnp.sum(marginals[:-1] * row_entropy, axis=-1))


def gaussian_entropy(std: jax.Array) -> jax.Array:
    """Mean differential entropy in nats of 1-D Gaussians with these std."""
    return jnp.mean(0.5 * math.log(2.0 * math.pi * math.e) + jnp.log(std))
