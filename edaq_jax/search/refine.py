"""Gradient refinement of key poses with optax (``refine``) and its optimiser protocol.

``refine`` runs an optax optimiser on the cost in the key poses, keeping them
inside the joint limits, as one jitted ``lax.scan`` over any number of
starting gaits, whose gradients come from one fused pass over the batch
(``edaq_jax.search.gradient``).  Optimisers built the same way share one
compiled program (``_OptimizerKey``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from edaq_jax._checks import FieldTypeError, check_count, describe
from edaq_jax._pytree import pytree_dataclass
from edaq_jax.biped import cost as cost_module
from edaq_jax.biped.problem import GaitProblem, check_angles, problem_cost
from edaq_jax.search.gradient import _fused_value_and_grad, impact_branch

__all__ = [
    "DEFAULT_LEARNING_RATE",
    "DEFAULT_PARAMETERIZATION",
    "DEFAULT_PENALTY_SCHEDULE",
    "PARAMETERIZATIONS",
    "RefineResult",
    "default_optimizer",
    "refine",
]

# "clip": projected descent, x <- clip(x + update, lower, upper).
# "sigmoid": x = lower + (upper - lower) * sigmoid(z), descent on z.
PARAMETERIZATIONS = ("clip", "sigmoid")
DEFAULT_PARAMETERIZATION = "clip"
DEFAULT_LEARNING_RATE = 0.02
# Penalty continuation: the penalty weights start at this fraction of their
# value and rise geometrically to it over the steps. Measured on the EDA_Q
# best gaits of 30 seeds, 200 steps (docs/differentiable.md): median refined
# cost 0.149 against 0.605 without continuation.
DEFAULT_PENALTY_SCHEDULE = 1e-3

# A start on a joint limit has logit +-inf; the sigmoid map starts it this
# fraction of the range inside instead (the best-so-far still begins at the
# exact start, so refine never returns a worse gait than it was given).
_SIGMOID_MARGIN = 1e-3

_DEFAULT_OPTIMIZER: optax.GradientTransformation | None = None
# Every penalty weight of CostWeights (those of the dense check included).
_PENALTY_NAMES = cost_module.DENSE_CONSTRAINTS


def _structure(obj: Any, keep: list, depth: int = 0) -> Any:
    """A hashable key equal for two objects built the same way (same code, same values).

    Functions compare by code, defaults and closure cells (recursively), tuples
    and NamedTuples (optax transformations, chains) by their items, arrays by
    shape, dtype and bytes, numbers and strings by type and value. Anything
    else (a mutable list or dict, an unknown object) by identity; ``keep``
    holds those objects so their ids stay theirs while the key lives.
    """
    if depth > 64:
        keep.append(obj)
        return ("id", id(obj))
    if obj is None or isinstance(obj, (bool, int, float, complex, str, bytes)):
        return ("value", type(obj).__name__, obj)
    if isinstance(obj, types.FunctionType):
        cells = []
        for cell in obj.__closure__ or ():
            try:
                contents = cell.cell_contents
            except ValueError:  # an empty cell
                cells.append(("empty",))
                continue
            cells.append(("self",) if contents is obj else _structure(contents, keep, depth + 1))
        return (
            "function",
            obj.__code__,
            _structure(obj.__defaults__, keep, depth + 1),
            _structure(tuple(sorted((obj.__kwdefaults__ or {}).items())), keep, depth + 1),
            tuple(cells),
        )
    if isinstance(obj, functools.partial):
        return (
            "partial",
            _structure(obj.func, keep, depth + 1),
            _structure(obj.args, keep, depth + 1),
            _structure(tuple(sorted(obj.keywords.items())), keep, depth + 1),
        )
    if isinstance(obj, tuple):
        return ("tuple", type(obj), tuple(_structure(x, keep, depth + 1) for x in obj))
    if isinstance(obj, (np.ndarray, np.generic, jax.Array)) and not isinstance(
        obj, jax.core.Tracer
    ):
        a = np.asarray(obj)
        return ("array", a.shape, str(a.dtype), a.tobytes())
    if isinstance(obj, (type, types.ModuleType, types.BuiltinFunctionType)):
        return ("object", obj)  # classes, modules and builtins are shared by every instance
    keep.append(obj)
    return ("id", id(obj))


class _OptimizerKey:
    """Static-argument handle on an optax transformation, equal by structure.

    Every ``optax.adam(0.02)`` is a new object of new closures; keyed by
    identity, each would compile ``refine`` again (a minute or two on CPU).
    Two transformations with equal ``_structure`` run the same code on the
    same values, so they share one compiled program.
    """

    __slots__ = ("optimizer", "_key", "_keep")

    def __init__(self, optimizer: Any) -> None:
        self.optimizer = optimizer
        self._keep: list = []
        self._key = _structure(optimizer, self._keep)

    def __hash__(self) -> int:
        return hash(self._key)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _OptimizerKey) and other._key == self._key


def default_optimizer() -> optax.GradientTransformation:
    """``optax.adam(0.02)``, one object per process (so its jit is reused)."""
    global _DEFAULT_OPTIMIZER
    if _DEFAULT_OPTIMIZER is None:
        _DEFAULT_OPTIMIZER = optax.adam(DEFAULT_LEARNING_RATE)
    return _DEFAULT_OPTIMIZER


@pytree_dataclass
class RefineResult:
    """Outcome of ``refine``; leading axes ``...`` are those of the starts.

    Attributes:
      key_poses: (..., 3, 6) rad, the best gait seen (the start included).
      cost: (...) its cost.
      initial_cost: (...) the cost of the start (clipped into the limits).
      history: dict of (..., steps) arrays: ``cost`` (true cost of the
        iterate evaluated at each step, before its update; step 0 is the
        start), ``best_cost`` (best so far, never increasing),
        ``penalty_scale`` (the continuation factor on the penalties) and
        ``linesearch_steps`` (line-search trials of each step, each one more
        value-and-gradient; 0 for optimisers without a line search).
      final_key_poses: (..., 3, 6) the iterate after the last update (not
        evaluated: ``steps`` value-and-gradient calls evaluate the start and
        the first ``steps - 1`` updates).
    """

    key_poses: jax.Array
    cost: jax.Array
    initial_cost: jax.Array
    history: dict
    final_key_poses: jax.Array


def _check_parameterization(name: str) -> str:
    if name not in PARAMETERIZATIONS:
        raise ValueError(
            f"parameterization = {name!r}: must be one of {', '.join(map(repr, PARAMETERIZATIONS))}"
        )
    return name


def _penalty_scales(schedule: Any, steps: int, dtype: Any) -> jax.Array:
    """The (steps,) continuation factors on the penalties.

    They are an input of the compiled scan, so every schedule shares one
    program.
    """
    if schedule is None:
        return jnp.ones((steps,), dtype)
    if callable(schedule):
        scales = jnp.asarray(jax.vmap(schedule)(jnp.arange(steps))).astype(dtype)
        if scales.shape != (steps,) or not bool(jnp.all(jnp.isfinite(scales) & (scales >= 0))):
            raise ValueError(
                f"penalty_schedule: the callable gave {np.asarray(scales)!r} for steps "
                f"0..{steps - 1}: must give one finite scale >= 0 per step"
            )
        return scales
    try:
        s0 = float(schedule)
    except (TypeError, ValueError):
        s0 = math.nan
    if not (math.isfinite(s0) and 0.0 < s0 <= 1.0):
        raise ValueError(
            f"penalty_schedule = {schedule!r}: must be None, a float in (0, 1] (the initial "
            "penalty scale, ramped geometrically to 1) or a callable step -> scale"
        )
    frac = np.arange(steps) / max(steps - 1, 1)
    return jnp.asarray(s0 ** (1.0 - frac), dtype)  # geometric: s0 at step 0, 1 at the last


def _is_counter(path: tuple, leaf: jax.Array) -> bool:
    """Whether a leaf of the vmapped optimiser state is an optax step counter.

    optax names its step counters ``count`` (adam's, L-BFGS's, schedules',
    ``reduce_on_plateau``'s); they advance alike for every start, so
    ``_update_each`` passes them to the vmapped update unbatched.  L-BFGS
    indexes its memory by its counter: unbatched, that is a dynamic slice
    and update; batched, a gather and a scatter, which XLA:CPU's opt-in
    multi-output fusion (``EDAQ_JAX_XLA_FLAGS=1``) aborts on
    (docs/performance.md).
    """
    key = path[-1] if path else None
    name = getattr(key, "name", None) or getattr(key, "key", None)
    return (
        name == "count"
        and jnp.ndim(leaf) == 1
        and jnp.issubdtype(jnp.result_type(leaf), jnp.integer)
    )


def _update_each(optimizer, grad, opt_state, z, objective, value_fn):
    """``optimizer.update`` of each start (the leading axis), with its own state.

    One optimiser per start (a line search must not couple the starts):
    ``jax.vmap`` of the update, with ``value``, ``grad`` and ``value_fn``
    (of one start's z) for the extra-args protocol.  optax's step counters
    (``_is_counter``) enter unbatched, as they are the same for every start.
    """
    axes = jax.tree_util.tree_map_with_path(
        lambda p, a: None if _is_counter(p, a) else 0, opt_state
    )
    shared = jax.tree_util.tree_map_with_path(
        lambda p, a: a[0] if _is_counter(p, a) else a, opt_state
    )

    def update_one(grad, opt_state, z, objective):
        return optimizer.update(grad, opt_state, z, value=objective, grad=grad, value_fn=value_fn)

    return jax.vmap(update_one, in_axes=(0, axes, 0, 0))(grad, shared, z, objective)


@functools.partial(jax.jit, static_argnames=("optimizer_key", "with_impact"))
def _refine_batch(
    problem: GaitProblem,
    starts: jax.Array,
    penalty_scales: jax.Array,
    sigmoid: jax.Array,
    optimizer_key: _OptimizerKey,
    with_impact: bool = True,
) -> RefineResult:
    """``refine`` on a flat batch (B, 3, 6): one ``lax.scan`` of len(penalty_scales).

    Each step evaluates the whole batch's objective and gradient in one fused
    pass (``_fused_value_and_grad``) and updates each start with its own
    optimiser state (``jax.vmap`` of the update, so a line search sees one
    start's objective).

    ``sigmoid`` is a traced bool that picks the parameterisation, so both
    share one compiled program (the elementwise maps cost nothing next to
    the cost).  ``with_impact`` (static): ``gradient.impact_branch(problem)``.
    """
    # The whole GradientTransformationExtraArgs protocol: line searches
    # (optax.lbfgs) get value, grad and value_fn; plain transformations ignore them.
    optimizer = optax.with_extra_args_support(optimizer_key.optimizer)
    dtype = starts.dtype
    lower = jnp.asarray(problem.lower, dtype)
    upper = jnp.asarray(problem.upper, dtype)
    span = upper - lower

    def to_x(z: jax.Array) -> jax.Array:
        return jnp.where(sigmoid, lower + span * jax.nn.sigmoid(z), z)

    def to_z(x: jax.Array) -> jax.Array:
        u = jnp.clip((x - lower) / span, _SIGMOID_MARGIN, 1.0 - _SIGMOID_MARGIN)
        return jnp.where(sigmoid, jnp.log(u) - jnp.log1p(-u), x)

    starts = jnp.clip(starts, lower, upper)
    batch = starts.shape[0]

    def body(carry, step):
        z, opt_state, best_x, best_cost = carry  # each with the leading batch axis
        count, scale = step
        x_of_z, pullback = jax.vjp(to_x, z)
        # Step 0 evaluates the start itself (the sigmoid map moves a start
        # on a limit slightly inside), so the best is never worse than it.
        x = jnp.where(count == 0, starts, x_of_z)
        # The whole batch in one fused value-and-gradient pass.
        objective, cost, grad_x = _fused_value_and_grad(
            problem, x, scale, impact_branch=with_impact
        )
        (grad,) = pullback(grad_x)
        improved = jnp.isfinite(cost) & (cost < best_cost)
        best_x = jnp.where(improved[:, None, None], x, best_x)
        best_cost = jnp.where(improved, cost, best_cost)
        # A non-finite gradient (none seen in bounds; it guards the scan) is a zero step.
        grad = jnp.where(jnp.isfinite(grad), grad, 0.0)

        weights = problem.weights
        scaled_problem = problem.replace(
            weights=dataclasses.replace(
                weights, **{k.lower(): scale * weights.penalty(k) for k in _PENALTY_NAMES}
            )
        )

        def value_fn(z_: jax.Array) -> jax.Array:
            # The objective this step descends, as a function of one start's
            # z (line searches, which also differentiate it): the cost with
            # the penalty weights scaled (the penalties are linear in them),
            # so its gradient is problem_cost's forward-mode rule.
            return problem_cost(scaled_problem, to_x(z_))

        updates, opt_state = _update_each(optimizer, grad, opt_state, z, objective, value_fn)
        z = optax.apply_updates(z, updates)
        z = jnp.where(sigmoid, z, jnp.clip(z, lower, upper))  # "clip": the projection
        # Line-search trials of this step (optax's zoom line search counts them;
        # each is one more value-and-gradient of one start): 0 without one.
        trials = optax.tree_utils.tree_get(opt_state, "num_linesearch_steps", default=None)
        trials = jnp.zeros((batch,), jnp.int32) if trials is None else trials.astype(jnp.int32)
        return (z, opt_state, best_x, best_cost), (cost, best_cost, trials)

    z0 = to_z(starts)
    carry0 = (z0, jax.vmap(optimizer.init)(z0), starts, jnp.full((batch,), jnp.inf, dtype))
    counts = jnp.arange(penalty_scales.shape[0])
    (z, _, best_x, best_cost), (costs, bests, trials) = jax.lax.scan(
        body, carry0, (counts, penalty_scales)
    )
    return RefineResult(
        key_poses=best_x,
        cost=best_cost,
        initial_cost=costs[0],
        history={
            "cost": costs.T,
            "best_cost": bests.T,
            "linesearch_steps": trials.T,
            "penalty_scale": jnp.broadcast_to(penalty_scales, (batch,) + penalty_scales.shape),
        },
        final_key_poses=to_x(z),
    )


def refine(
    problem: GaitProblem,
    key_poses: Any,
    optimizer: optax.GradientTransformation | None = None,
    steps: int = 200,
    *,
    parameterization: str = DEFAULT_PARAMETERIZATION,
    penalty_schedule: float | Callable[[jax.Array], jax.Array] | None = DEFAULT_PENALTY_SCHEDULE,
) -> RefineResult:
    """Gradient descent on the key poses, kept within the joint limits.

    Args:
      problem: the gait problem; its ``lower``/``upper`` are the joint limits.
      key_poses: (K, 6) or (..., K, 6) starting key poses, rad: real and
        finite, within one turn (2 pi, ``biped.problem.MAX_ABS_ANGLE_RAD``);
        integer, float16 and bfloat16 starts are cast up to the default
        float dtype. A start
        outside the limits is first clipped into them. All starts run in one
        compiled, vmapped ``lax.scan``; it compiles once per optimizer
        structure, number of starts, steps and dtype: two optimizers built
        the same way (``optax.adam(0.02)`` twice) share one program.
      optimizer: an optax ``GradientTransformation`` or
        ``GradientTransformationExtraArgs`` (default ``optax.adam(0.02)``).
        ``update`` receives ``value`` (the continuation objective at the
        iterate), ``grad`` and ``value_fn`` (that objective as a function of
        the optimised variable), so line-search optimisers such as
        ``optax.lbfgs()`` and ``optax.contrib.reduce_on_plateau`` work. Their
        extra evaluations of ``value_fn`` are not in ``steps``.
      steps: value-and-gradient evaluations per start (step 0 evaluates the
        start itself).
      parameterization: ``"clip"`` (default: projected descent, the iterate
        is clipped to the limits after each step) or ``"sigmoid"`` (descent
        on z with x = lower + (upper - lower) sigmoid(z)). docs/differentiable.md
        gives the measurement behind the default.
      penalty_schedule: continuation of the penalty weights: a float s0 in
        (0, 1] (the penalties are scaled by s0 at step 0, rising
        geometrically to their full weight at the last step; default 1e-3),
        None (full weights throughout) or a callable step -> scale (e.g. an
        optax schedule). The best gait is always chosen by the true cost.

    Returns:
      ``RefineResult``: the best gait seen (never worse than the start), its
      cost and the histories, with the leading axes of ``key_poses``.

    Raises:
      FieldTypeError: a problem that is not a ``GaitProblem``; complex,
        boolean or text key poses; a steps count that is not an integer.
      ValueError: a bad shape, a NaN, infinite or beyond-a-turn angle, steps
        < 1, an unknown parameterization or a bad penalty schedule.
    """
    if not isinstance(problem, GaitProblem):
        raise FieldTypeError(
            f"problem = {describe(problem)}: must be a GaitProblem (e.g. GaitProblem.paper())"
        )
    steps = check_count("steps", steps)
    parameterization = _check_parameterization(parameterization)
    shape = tuple(np.shape(key_poses))
    want = problem.key_poses_shape
    if len(shape) < 2 or shape[-2:] != want:
        nk, nq = want
        raise ValueError(
            f"key_poses: shape {shape} given; expected ({nk}, {nq}) or (..., {nk}, {nq}) "
            "(key poses x joints, radians)"
        )
    # Integers, float16 and bfloat16 are cast up to the default float dtype;
    # complex, boolean, NaN and infinite starts are refused here, not in optax.
    x = check_angles(key_poses, "key_poses")
    lead = shape[:-2]
    flat = x.reshape((-1,) + want)
    if optimizer is None:
        optimizer = default_optimizer()
    scales = _penalty_scales(penalty_schedule, steps, flat.dtype)
    sigmoid = jnp.asarray(parameterization == "sigmoid")
    if not isinstance(optimizer, optax.GradientTransformation):
        raise ValueError(
            f"optimizer = {optimizer!r}: must be an optax GradientTransformation "
            "(e.g. optax.adam(0.02), optax.lbfgs())"
        )
    out = _refine_batch(
        problem, flat, scales, sigmoid, _OptimizerKey(optimizer), impact_branch(problem)
    )
    return jax.tree_util.tree_map(lambda a: a.reshape(lead + a.shape[1:]), out)
