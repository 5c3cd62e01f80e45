"""Gradient refinement of key poses with optax, and the EDA_Q -> gradient hybrid.

The cost (``cost.evaluate_gait``) is a pure JAX function of the (3, 6) key
poses, differentiable almost everywhere (docs/differentiable.md lists every
non-smooth point). ``refine`` runs an optax optimiser on it, keeping the key
poses inside the joint limits, as one jitted ``lax.scan`` over any number of
starting gaits, whose gradients come from one fused pass over the batch.
``hybrid`` runs EDA_Q (``edaq_jax.optimize``) and refines its elites, and
accounts for the whole budget in cost-evaluation equivalents (one
value-and-gradient = ``gradient_cost_ratio`` evaluations, counted from XLA's
operation counts).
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

from edaq_jax._pytree import pytree_dataclass, static_field
from edaq_jax.biped import cost as cost_module
from edaq_jax.biped.gait import (
    LEG_SWAP,
    NUM_KEY_POSES,
    _points,
    hold_feet,
    spline_pairs,
    spline_rows,
)
from edaq_jax.biped.model import NUM_JOINTS, _is_concrete
from edaq_jax.biped.problem import (
    KEY_POSES_SHAPE,
    GaitProblem,
    _on_device,
    check_key_poses,
    gait_report,
    problem_cost,
)
from edaq_jax.biped.problem import population_cost_and_aux as _population_cost_and_aux
from edaq_jax.search.fused import OptimizeResult, _ByIdentity, optimize
from edaq_jax.strategies.base import level_grid, levels_to_angles
from edaq_jax.strategies.edaq import EDAQ

__all__ = [
    "Budget",
    "HybridResult",
    "PARAMETERIZATIONS",
    "RefineResult",
    "count_budget",
    "default_optimizer",
    "final_population",
    "gradient_cost_ratio",
    "hessian_vector_product",
    "hybrid",
    "population_value_and_grad",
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


def _check_steps(steps: Any, field: str = "steps") -> int:
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"{field} = {steps!r}: must be an integer >= 1")
    return int(steps)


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


def forward_value_and_grad(fun: Callable, has_aux: bool = False) -> Callable:
    """``jax.value_and_grad`` of ``fun`` in its first argument, by forward mode.

    One ``jax.jvp`` per element of the first argument (18 for key poses),
    vmapped over the unit tangents, so the value is computed once and every
    derivative in one pass. The result equals reverse mode's up to float
    rounding and costs about the same to run, but compiles several times
    faster here: XLA's CPU compiler copies the reverse pass of the cost into
    each of its 108 reductions over the samples (a 50-60 s compile for 16
    gaits), while the forward pass has one (docs/performance.md). Use it
    where the argument is small, as the (3, 6) key poses are.

    Args:
      fun: ``fun(x, *args)`` returning a scalar, or ``(scalar, aux)`` with
        ``has_aux``.

    Returns:
      ``f(x, *args) -> (value, grad)``, or ``((value, aux), grad)`` with
      ``has_aux``; ``grad`` has the shape and dtype of x.
    """

    def value_and_grad(x: jax.Array, *args: Any):
        x = jnp.asarray(x)
        basis = jnp.eye(x.size, dtype=x.dtype).reshape((x.size,) + x.shape)

        def along(tangent: jax.Array):
            return jax.jvp(lambda y: fun(y, *args), (x,), (tangent,), has_aux=has_aux)

        if has_aux:
            values, slopes, aux = jax.vmap(along, out_axes=(None, 0, None))(basis)
        else:
            values, slopes = jax.vmap(along, out_axes=(None, 0))(basis)
        if jnp.ndim(values) != 0:
            raise ValueError(
                f"forward_value_and_grad: fun returned shape {jnp.shape(values)}: must be a scalar"
            )
        grad = jnp.reshape(slopes, x.shape).astype(x.dtype)
        return ((values, aux), grad) if has_aux else (values, grad)

    return value_and_grad


def _split_cost(problem: GaitProblem, key_poses: jax.Array, scale: jax.Array):
    """(objective with the penalties scaled by ``scale``, true cost) from one evaluation.

    The penalties are linear in their weights, so the continuation objective
    and the true cost come from the same report.
    """
    report = gait_report(problem, key_poses)
    penalties = sum(report.penalty_terms.values())
    smooth = report.zmp_term + report.torque_term + report.impact_term
    return smooth + scale * penalties, report.cost


@functools.partial(jax.jit, static_argnames=("optimizer_key",))
def _refine_batch(
    problem: GaitProblem,
    starts: jax.Array,
    penalty_scales: jax.Array,
    sigmoid: jax.Array,
    optimizer_key: _OptimizerKey,
) -> RefineResult:
    """``refine`` on a flat batch (B, 3, 6): one ``lax.scan`` of len(penalty_scales).

    Each step evaluates the whole batch's objective and gradient in one fused
    pass (``_fused_value_and_grad``) and updates each start with its own
    optimiser state (``jax.vmap`` of the update, so a line search sees one
    start's objective).

    ``sigmoid`` is a traced bool that picks the parameterisation, so both
    share one compiled program (the elementwise maps cost nothing next to
    the cost).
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
        objective, cost, grad_x = _fused_value_and_grad(problem, x, scale)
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

        def update_one(grad, opt_state, z, objective):
            # One optimiser per start (a line search must not couple the starts).
            def value_fn(z_: jax.Array) -> jax.Array:
                # The objective this step descends, as a function of z (line
                # searches, which also differentiate it): the cost with the
                # penalty weights scaled (the penalties are linear in them),
                # so its gradient is problem_cost's forward-mode rule.
                return problem_cost(scaled_problem, to_x(z_))

            return optimizer.update(
                grad, opt_state, z, value=objective, grad=grad, value_fn=value_fn
            )

        updates, opt_state = jax.vmap(update_one)(grad, opt_state, z, objective)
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
      key_poses: (3, 6) or (..., 3, 6) starting key poses, rad; a start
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
    """
    steps = _check_steps(steps)
    parameterization = _check_parameterization(parameterization)
    shape = tuple(np.shape(key_poses))
    if len(shape) < 2 or shape[-2:] != KEY_POSES_SHAPE:
        raise ValueError(
            f"key_poses: shape {shape} given; expected (3, 6) or (..., 3, 6) "
            "(key poses x joints, radians)"
        )
    x = jnp.asarray(key_poses)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    lead = shape[:-2]
    flat = x.reshape((-1,) + KEY_POSES_SHAPE)
    if optimizer is None:
        optimizer = default_optimizer()
    scales = _penalty_scales(penalty_schedule, steps, flat.dtype)
    sigmoid = jnp.asarray(parameterization == "sigmoid")
    if not isinstance(optimizer, optax.GradientTransformation):
        raise ValueError(
            f"optimizer = {optimizer!r}: must be an optax GradientTransformation "
            "(e.g. optax.adam(0.02), optax.lbfgs())"
        )
    out = _refine_batch(problem, flat, scales, sigmoid, _OptimizerKey(optimizer))
    return jax.tree_util.tree_map(lambda a: a.reshape(lead + a.shape[1:]), out)


# Budget -------------------------------------------------------------------

_RATIO_CACHE: dict[tuple, float] = {}
# The batch at which the ratio is counted: XLA's operation count of both
# programs grows linearly with it, so the ratio does not depend on it.
RATIO_BATCH = 16


def _gait_cost(problem: GaitProblem, key_poses: jax.Array) -> jax.Array:
    return gait_report(problem, key_poses).cost


def _fused_value_and_grad(problem: GaitProblem, batch: jax.Array, penalty_scale: Any = 1.0):
    """Objective, cost and the objective's gradient of a batch (N, 3, 6), in one fused pass.

    The objective is the cost with its penalties scaled by ``penalty_scale``
    (refine's continuation; 1 gives the cost itself).  The population is the
    trailing axis of every per-sample array, as in the fused population cost
    (``cost.population_cost_and_aux``).  Reverse mode runs only from the
    per-sample cost back to the 18 joint rows (q, dq, ddq of each joint at
    each sample), which is elementwise; the rows are linear in the key poses,
    so each key-pose entry's gradient is a sum over the samples of the rows'
    cotangents times the spline coefficients.  (With the closed chain,
    ``GaitSpec.trajectory = "closed_chain"``, the rows are an elementwise
    function of the spline's rows; its pullback comes first.)  The 18 sums and the two values
    are one variadic reduction over the samples, so XLA computes the whole
    reverse pass in one loop per sample and gait instead of copying it into
    one loop per sum (108 of them in plain reverse mode: docs/performance.md).

    Returns:
      ``(objective, cost, grad)``: (N,), (N,) and (N, 3, 6), grad of the objective.
    """
    model, gait, weights = problem.model, problem.gait, problem.weights
    dtype = batch.dtype
    dense = gait.dense_cost
    ns = gait.check_points_per_step if dense else gait.num_samples
    n = batch.shape[0]
    scale = jnp.asarray(penalty_scale, dtype)
    key_poses = jnp.transpose(batch, (1, 2, 0))
    rows = spline_rows(key_poses, gait, dense=dense)
    held = None
    if gait.trajectory != "spline":
        # The closed chain is elementwise in the spline's rows: its pullback
        # turns the rows' cotangents into the spline rows' (below).
        u = _points(gait, dense, None, None)
        rows, held = jax.vjp(lambda r: hold_feet(model, gait, r, u, 1), rows)

    def per_sample(rows, key_poses):
        t = cost_module.gait_terms(
            model, gait, key_poses, with_impact=False, dense=dense, rows=rows
        )
        total, zmp, torque, penalties = cost_module._per_sample_cost(model, gait, weights, t)
        objective = zmp + torque + scale * sum(penalties.values())
        return jnp.broadcast_to(objective, (ns, n)), jnp.broadcast_to(total, (ns, n))

    objective, pullback, total = jax.vjp(per_sample, rows, key_poses, has_aux=True)
    row_cotangents, direct = pullback(jnp.full((ns, n), 1.0 / ns, dtype))
    if held is not None:
        (row_cotangents,) = held(row_cotangents)
    # Each key-pose entry (k, m) feeds joint m's rows through its own
    # coefficients and joint LEG_SWAP[m]'s through the partner coefficients.
    own, partner = spline_pairs(gait.num_samples, gait.key_pose_samples, ns if dense else None)
    inv_t = 1.0 / gait.period_s
    order_scale = (1.0, inv_t, inv_t**2)
    parts = []
    for k in range(NUM_KEY_POSES):
        for m in range(NUM_JOINTS):
            acc = jnp.zeros((ns, n), dtype)
            for d in range(3):
                for j, coefs in ((m, own), (LEG_SWAP.index(m), partner)):
                    c = coefs[d, :, j, k]
                    if np.any(c):
                        c = jnp.asarray(c.reshape(ns, 1), dtype) * order_scale[d]
                        acc = acc + c * row_cotangents[d][j]
            parts.append(acc)
    zero = jnp.zeros((), dtype)
    operands = (objective / ns, total / ns, *parts)
    sums = jax.lax.reduce(
        operands,
        (zero,) * len(operands),
        lambda a, b: tuple(x + y for x, y in zip(a, b, strict=True)),
        (0,),
    )
    grad = jnp.stack(sums[2:]).reshape(KEY_POSES_SHAPE + (n,)) + direct

    # The impact term (0 in the paper preset) only when weighted, as in the cost.
    def impact(key_poses):
        def term(y):
            strike = cost_module.strike_impact(model, gait, y)
            return cost_module._impact_term(model, weights, strike)

        value, pull = jax.vjp(term, key_poses)
        return value, pull(jnp.ones_like(value))[0]

    impact_value, impact_grad = jax.lax.cond(
        weights.impact != 0.0,
        impact,
        lambda y: (jnp.zeros((n,), dtype), jnp.zeros_like(y)),
        key_poses,
    )
    grad = jnp.transpose(grad + impact_grad, (2, 0, 1)).astype(dtype)
    return sums[0] + impact_value, sums[1] + impact_value, grad


def _population_value_and_grad(problem: GaitProblem, batch: jax.Array):
    objective, _, grad = _fused_value_and_grad(problem, batch)
    return objective, grad


def _population_cost(problem: GaitProblem, batch: jax.Array) -> jax.Array:
    return _population_cost_and_aux(problem, batch)[0]  # the fused pass


_population_value_and_grad_jit = jax.jit(_population_value_and_grad)


def population_value_and_grad(problem: GaitProblem, batch: Any) -> tuple[jax.Array, jax.Array]:
    """Costs and their gradients for a batch of gaits, in one compiled call.

    Args:
      problem: the gait problem (an argument of the compiled call: other
        numbers of the same shapes reuse it).
      batch: (N, 3, 6) key poses, rad.

    Returns:
      ``(costs, grads)``: (N,) and (N, 3, 6); ``grads[i]`` is the gradient
      of ``problem.cost`` at ``batch[i]`` (forward mode, one jvp per key-pose
      entry: it compiles several times faster than reverse mode here,
      docs/performance.md).
    """
    x = check_key_poses(batch, batched=True)
    return _population_value_and_grad_jit(_on_device(problem) if _is_concrete(x) else problem, x)


def hessian_vector_product(problem: GaitProblem, key_poses: Any, vector: Any) -> jax.Array:
    """H v: the derivative of the cost's gradient at ``key_poses`` along ``vector``.

    Forward over the gradient (``jax.jvp`` of ``jax.grad``); the gradient is
    ``problem_cost``'s forward-mode rule, so this is forward over forward,
    exact (no finite difference) wherever the cost is twice differentiable
    (between the kinks of docs/differentiable.md; the squared hinges make
    the Hessian jump where a constraint switches).  Jitted per dtype.

    Args:
      key_poses: (3, 6) rad; vector: (3, 6).

    Returns:
      (3, 6) = H vector, H the (18, 18) Hessian of the cost in the key poses.
    """
    x = check_key_poses(key_poses, batched=False)
    v = jnp.asarray(vector, x.dtype)
    if v.shape != KEY_POSES_SHAPE:
        raise ValueError(f"vector: shape {v.shape} given; expected {KEY_POSES_SHAPE}")
    return _hvp_jit(_on_device(problem) if _is_concrete(x) else problem, x, v)


@jax.jit
def _hvp_jit(problem: GaitProblem, x: jax.Array, v: jax.Array) -> jax.Array:
    gradient = jax.grad(problem_cost, argnums=1)
    return jax.jvp(lambda y: gradient(problem, y), (x,), (v,))[1]


def _flops(fn: Callable, *args: Any) -> float:
    """XLA's operation count of ``fn(*args)``, from the lowered (unoptimised) program."""
    analysis = jax.jit(fn).lower(*args).cost_analysis()
    if isinstance(analysis, list):  # older jax: one dict per computation
        analysis = analysis[0]
    return float(analysis.get("flops", 0.0)) + float(analysis.get("transcendentals", 0.0))


def _in_bounds_batch(problem: GaitProblem, batch_size: int, dtype: Any) -> jax.Array:
    lower = jnp.asarray(problem.lower, dtype)
    upper = jnp.asarray(problem.upper, dtype)
    u = jax.random.uniform(jax.random.key(0), (batch_size,) + KEY_POSES_SHAPE, dtype)
    return lower + (upper - lower) * u


def gradient_cost_ratio(
    problem: GaitProblem, batch_size: int = RATIO_BATCH, *, refresh: bool = False
) -> float:
    """One value-and-gradient in cost-evaluation equivalents, counted deterministically.

    The ratio of XLA's operation counts (flops plus transcendentals, from
    its cost analysis of the lowered programs) of ``population_value_and_grad``
    and of the fused population cost (``GaitProblem.population_cost``) on
    the same batch of ``batch_size`` gaits.  It depends on the code and the
    dtype only, never on the machine or its load, which is what a budget
    compared across runs needs; the ratio of wall times differs from it by
    how well XLA fuses each program, and ``python -m edaq_jax.bench``
    measures that (``grad_ratio``, interleaved medians) beside it
    (docs/differentiable.md gives both).  Both counts grow linearly with the
    batch, so the ratio barely depends on it.  Cached once per process,
    backend, dtype, batch size and problem (its gait and weights decide the
    programs: a dense cost or a weighted impact counts differently);
    ``refresh=True`` counts again.

    Returns:
      the ratio (> 0).
    """
    batch_size = _check_steps(batch_size, "batch_size")
    dtype = jnp.result_type(float)
    cache_key = (
        jax.default_backend(),
        str(dtype),
        batch_size,
        repr(problem.gait),
        repr(problem.weights),
    )
    if not refresh and cache_key in _RATIO_CACHE:
        return _RATIO_CACHE[cache_key]
    batch = _in_bounds_batch(problem, batch_size, dtype)
    ratio = _flops(_population_value_and_grad, problem, batch) / _flops(
        _population_cost, problem, batch
    )
    if not (math.isfinite(ratio) and ratio > 0):  # pragma: no cover - XLA always counts
        raise RuntimeError(f"gradient_cost_ratio: XLA's operation counts gave {ratio!r}")
    _RATIO_CACHE[cache_key] = float(ratio)
    return float(ratio)


@dataclasses.dataclass(frozen=True)
class Budget:
    """Evaluation budget of a hybrid run, in cost-evaluation equivalents.

    Attributes:
      eda_evaluations: num_generations * population_size (per run).
      rank_evaluations: cost evaluations to rank the final population
        (population_size when it is re-derived, else 0).
      gradient_steps: refine_steps * num_refined value-and-gradient calls.
      gradient_cost_ratio: one value-and-gradient in evaluations
        (``gradient_cost_ratio``: XLA's operation counts, deterministic).
      gradient_equivalents: gradient_steps * gradient_cost_ratio.
      total_equivalents: eda_evaluations + rank_evaluations +
        gradient_equivalents (refine's step 0 evaluates each start with the
        gradient, so it adds no plain cost evaluations).
      num_runs: how many independent runs (seeds) this budget is for; the
        counts above are per run.
    """

    eda_evaluations: int
    rank_evaluations: int
    gradient_steps: int
    gradient_cost_ratio: float
    gradient_equivalents: float
    total_equivalents: float
    num_runs: int = 1

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


def count_budget(
    num_generations: int,
    population_size: int,
    refine_steps: int,
    num_refined: int,
    ratio: float,
    *,
    rank_evaluations: int = 0,
    num_runs: int = 1,
) -> Budget:
    """The budget of EDA_Q then refinement, in cost-evaluation equivalents.

    Args:
      num_generations, population_size: the EDA run.
      refine_steps: gradient steps per refined gait; num_refined: how many.
      ratio: ``gradient_cost_ratio(problem)``.
      rank_evaluations: evaluations to rank the final population (hybrid:
        population_size when it refines final-population elites, else 0).
    """
    for name, v in (
        ("num_generations", num_generations),
        ("population_size", population_size),
        ("refine_steps", refine_steps),
        ("num_refined", num_refined),
    ):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"{name} = {v!r}: must be an integer >= 0")
    if not (math.isfinite(ratio) and ratio > 0):
        raise ValueError(f"ratio = {ratio!r}: must be a finite number > 0")
    eda = int(num_generations) * int(population_size)
    grad_steps = int(refine_steps) * int(num_refined)
    grad_eq = grad_steps * float(ratio)
    return Budget(
        eda_evaluations=eda,
        rank_evaluations=int(rank_evaluations),
        gradient_steps=grad_steps,
        gradient_cost_ratio=float(ratio),
        gradient_equivalents=grad_eq,
        total_equivalents=eda + int(rank_evaluations) + grad_eq,
        num_runs=int(num_runs),
    )


# Hybrid -------------------------------------------------------------------


def final_population(strategy: EDAQ, state: Any) -> jax.Array:
    """The last generation's population, re-derived from the levels in the state.

    Args:
      strategy: EDA_Q (or any strategy with ``lower``, ``upper`` and
        ``num_levels``); state: its state, holding ``levels`` (..., N, 3, 6).

    Returns:
      (..., N, 3, 6) key poses, rad.
    """
    grid = level_grid(strategy.lower, strategy.upper, strategy.num_levels)
    return levels_to_angles(state.levels, grid)


@functools.partial(
    jax.jit, static_argnames=("strategy", "problem_ref", "num_generations", "num_refine")
)
def _eda_and_starts(
    strategy: Any,
    problem_ref: _ByIdentity,
    keys: jax.Array,
    params: Any,
    num_generations: int,
    num_refine: int,
) -> tuple[OptimizeResult, jax.Array, jax.Array]:
    """EDA_Q over a batch of keys (one vmap) and the starts to refine, in one compile."""
    problem = problem_ref.value

    def one(key: jax.Array) -> tuple[OptimizeResult, jax.Array, jax.Array]:
        eda = optimize(strategy, problem, key, params, num_generations)
        best = eda.best_key_poses[None]
        best_cost = eda.best_cost[None]
        if num_refine == 0:
            return eda, best, best_cost
        population = final_population(strategy, eda.final_state).astype(best.dtype)
        pop_cost = jax.vmap(lambda x: gait_report(problem, x).cost)(population)
        order = jnp.argsort(jnp.where(jnp.isfinite(pop_cost), pop_cost, jnp.inf))[:num_refine]
        starts = jnp.concatenate([best, population[order]])
        return eda, starts, jnp.concatenate([best_cost, pop_cost[order]])

    return jax.vmap(one)(keys)


@pytree_dataclass
class HybridResult:
    """Outcome of ``hybrid``; with a batch of keys every array has a leading seed axis.

    Attributes:
      best_key_poses: (..., 3, 6) the best refined gait.
      best_cost: (...) its cost.
      eda: the ``OptimizeResult`` of EDA_Q (``eda.best_cost`` is the cost
        before refinement).
      starts: (..., K, 3, 6) the refined starting gaits: the best so far,
        then the best ``num_refine`` of the final population.
      start_costs: (..., K) their costs.
      refined: ``RefineResult`` with leading axes (..., K).
      budget: ``Budget`` (per run), static.
    """

    best_key_poses: jax.Array
    best_cost: jax.Array
    eda: OptimizeResult
    starts: jax.Array
    start_costs: jax.Array
    refined: RefineResult
    budget: Budget = static_field()

    @property
    def history(self) -> dict:
        """EDA_Q's per-generation history and the refinement's per-step history."""
        return {"eda": self.eda.history, "refine": self.refined.history}


def hybrid(
    problem: GaitProblem,
    key: jax.Array,
    strategy: EDAQ | None = None,
    params: Any = None,
    num_generations: int = 100,
    refine_steps: int = 100,
    num_refine: int | None = None,
    *,
    optimizer: optax.GradientTransformation | None = None,
    parameterization: str = DEFAULT_PARAMETERIZATION,
    penalty_schedule: float | Callable[[jax.Array], jax.Array] | None = DEFAULT_PENALTY_SCHEDULE,
    ratio: float | None = None,
) -> HybridResult:
    """EDA_Q, then gradient refinement of its elites.

    The refined starts are the best gait so far and the ``num_refine`` best of
    the final population (default: the strategy's ``num_elites``, the paper's
    Nb; 0 refines the best so far only). The final population is re-derived
    from the levels in EDA_Q's state and evaluated once to rank it.

    Args:
      key: one PRNG key, or a batch (S,) of keys: the S EDA_Q runs are one
        vmapped call and all their starts one ``refine`` call.
      strategy: default ``EDAQ.from_problem(problem)``; params: its params.
      refine_steps: gradient steps per start (0: EDA_Q only).
      ratio: one value-and-gradient in cost evaluations, for the budget
        (default: ``gradient_cost_ratio(problem)``, the deterministic ratio
        of XLA's operation counts, once per process).

    Returns:
      ``HybridResult``, whose ``budget`` counts per run in evaluation
      equivalents.
    """
    if strategy is None:
        strategy = EDAQ.from_problem(problem)
    if refine_steps != 0:
        refine_steps = _check_steps(refine_steps, "refine_steps")
    derive = hasattr(strategy, "num_levels")
    if num_refine is None:
        num_refine = getattr(strategy, "num_elites", 0) if derive else 0
    if isinstance(num_refine, bool) or not isinstance(num_refine, (int, np.integer)):
        raise ValueError(f"num_refine = {num_refine!r}: must be an integer >= 0")
    if not 0 <= num_refine <= strategy.population_size:
        raise ValueError(
            f"num_refine = {num_refine}: must be in [0, population_size = "
            f"{strategy.population_size}]"
        )
    if num_refine > 0 and not derive:
        raise ValueError(
            f"num_refine = {num_refine}: strategy {type(strategy).__name__} keeps no "
            "population levels in its state; use num_refine=0 (refine the best so far)"
        )
    key = jnp.asarray(key)
    typed = jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
    batched = key.ndim == (1 if typed else 2)
    keys = key if batched else key[None]
    if params is None:
        params = strategy.default_params()
    eda, starts, start_costs = _eda_and_starts(
        strategy, _ByIdentity(problem), keys, params, num_generations, num_refine
    )
    if not batched:
        eda, starts, start_costs = jax.tree_util.tree_map(
            lambda a: a[0], (eda, starts, start_costs)
        )

    if refine_steps > 0:
        refined = refine(
            problem,
            starts,
            optimizer,
            refine_steps,
            parameterization=parameterization,
            penalty_schedule=penalty_schedule,
        )
        if ratio is None:
            ratio = gradient_cost_ratio(problem)
    else:
        refined = RefineResult(
            key_poses=starts,
            cost=start_costs,
            initial_cost=start_costs,
            history={},
            final_key_poses=starts,
        )
        ratio = 1.0 if ratio is None else ratio
    costs = jnp.where(jnp.isfinite(refined.cost), refined.cost, jnp.inf)
    i = jnp.argmin(costs, axis=-1)
    best_key_poses = jnp.take_along_axis(refined.key_poses, i[..., None, None, None], axis=-3)
    budget = count_budget(
        num_generations,
        strategy.population_size,
        refine_steps,
        starts.shape[-3] if refine_steps > 0 else 0,
        ratio,
        rank_evaluations=strategy.population_size if num_refine > 0 else 0,
        num_runs=int(keys.shape[0]),
    )
    return HybridResult(
        best_key_poses=best_key_poses[..., 0, :, :],
        best_cost=jnp.take_along_axis(costs, i[..., None], axis=-1)[..., 0],
        eda=eda,
        starts=starts,
        start_costs=start_costs,
        refined=refined,
        budget=budget,
    )
