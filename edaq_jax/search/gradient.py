"""The value-and-gradient kernels of the cost in the key poses.

The cost (``cost.evaluate_gait``) is a pure JAX function of the (3, 6) key
poses, differentiable almost everywhere (docs/differentiable.md lists every
non-smooth point).  Here: forward-mode ``value_and_grad`` of a function of a
small argument (``forward_value_and_grad``), the fused value-and-gradient of
a population in one pass (``population_value_and_grad``, which ``refine``
descends) and Hessian-vector products.  ``edaq_jax.search.refine`` runs an
optax optimiser on them; ``edaq_jax.search.hybrid`` runs EDA_Q then refines.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from edaq_jax.biped import cost as cost_module
from edaq_jax.biped._linalg import trig_sincos
from edaq_jax.biped.gait import (
    LEG_SWAP,
    _points,
    hold_feet,
    spline_pairs,
    spline_rows,
)
from edaq_jax.biped.model import NUM_JOINTS, _is_concrete
from edaq_jax.biped.problem import (
    GaitProblem,
    _on_device,
    check_key_poses,
    key_poses_shape,
    problem_cost,
    problem_cost_without_impact,
)
from edaq_jax.biped.problem import population_cost_and_aux as _population_cost_and_aux

__all__ = [
    "forward_value_and_grad",
    "hessian_vector_product",
    "impact_branch",
    "population_value_and_grad",
]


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


#: Gaits per block of the fused gradient's layout (``_fused_value_and_grad``).
GRADIENT_BLOCK = 8


def impact_branch(problem: GaitProblem) -> bool:
    """Whether the fused gradient must compile the impact term's branch.

    False only where the problem's impact weight is a concrete 0 (the paper
    preset): the caller then passes ``impact_branch=False`` as a static
    argument and the program leaves the branch out (it would not run, but
    compiling it took about 45 % of the gradient's compile time:
    docs/performance.md).  A traced weight (a derivative with respect to
    the problem, a problem traced by an enclosing jit) keeps it.
    """
    weight = problem.weights.impact
    return not (_is_concrete(weight) and float(weight) == 0.0)


def _fused_value_and_grad(
    problem: GaitProblem,
    batch: jax.Array,
    penalty_scale: Any = 1.0,
    block: int = GRADIENT_BLOCK,
    impact_branch: bool = True,
):
    """Objective, cost and the objective's gradient of a batch (N, K, 6), in one fused pass.

    Blocks of ``block`` gaits (the batch padded with copies of its first
    gait to a whole number of blocks; a static size) vmapped over, so that every
    per-sample array is laid out (block, sample, gait in block): the one
    reduction over the samples, whose loop runs over the gaits outermost,
    then reads nearby memory instead of one row per sample N floats apart
    (at N = 4,096 the per-gait time was twice that at 256; docs/performance.md).
    ``impact_branch=False`` (static) leaves out the impact term, for a
    problem whose impact weight is 0 (``impact_branch(problem)``).
    """
    n = batch.shape[0]
    size = int(block)
    if n <= size:
        return _fused_block(problem, batch, penalty_scale, impact_branch)
    blocks = -(-n // size)
    pad = blocks * size - n
    if pad:
        batch = jnp.concatenate([batch, jnp.broadcast_to(batch[:1], (pad,) + batch.shape[1:])])
    out = jax.vmap(_fused_block, in_axes=(None, 0, None, None))(
        problem, batch.reshape((blocks, size) + batch.shape[1:]), penalty_scale, impact_branch
    )
    objective, total, grad = (v.reshape((blocks * size,) + v.shape[2:])[:n] for v in out)
    return objective, total, grad


def _fused_block(
    problem: GaitProblem, batch: jax.Array, penalty_scale: Any = 1.0, impact_branch: bool = True
):
    """``_fused_value_and_grad`` of one block (or of a batch of at most one block).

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
      ``(objective, cost, grad)``: (N,), (N,) and (N, K, 6), grad of the objective.
    """
    model, gait, weights = problem.model, problem.gait, problem.weights
    dtype = batch.dtype
    dense = gait.dense_cost
    ns = gait.check_points_per_step if dense else gait.num_samples
    n = batch.shape[0]
    scale = jnp.asarray(penalty_scale, dtype)
    key_poses = jnp.transpose(batch, (1, 2, 0))
    rows = spline_rows(key_poses, gait, dense=dense)
    sincos = trig_sincos(gait.trig, stored_values=True)  # GaitSpec.trig's, stored
    held = None
    if gait.trajectory != "spline":
        # The closed chain is elementwise in the spline's rows: its pullback
        # turns the rows' cotangents into the spline rows' (below).
        u = _points(gait, dense, None, None)
        rows, held = jax.vjp(lambda r: hold_feet(model, gait, r, u, 1), rows)

    def per_sample(rows, key_poses):
        t = cost_module.gait_terms(
            model, gait, key_poses, with_impact=False, dense=dense, rows=rows, sincos=sincos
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
    for k in range(gait.num_key_poses):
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
    grad = jnp.stack(sums[2:]).reshape(key_poses_shape(gait) + (n,)) + direct

    # The impact term (0 in the paper preset) only when weighted, as in the
    # cost; its gradient by forward mode, one jvp per key-pose entry vmapped
    # (the 6 x 6 impact solve's reverse pass alone took about 35 s to compile
    # and 12 ms to run at population 256, forward mode 8 s and 0.5 ms:
    # docs/performance.md).
    def impact(key_poses):
        def term(y):
            strike = cost_module.strike_impact(model, gait, y, sincos)
            return cost_module._impact_term(model, weights, strike)

        basis = jnp.eye(key_poses.shape[0] * key_poses.shape[1], dtype=dtype)
        basis = basis.reshape((-1,) + key_poses.shape[:2] + (1,))

        def along(tangent):
            return jax.jvp(term, (key_poses,), (jnp.broadcast_to(tangent, key_poses.shape),))

        value, slopes = jax.vmap(along, out_axes=(None, 0))(basis)
        return value, slopes.reshape(key_poses.shape)

    if impact_branch:
        impact_value, impact_grad = jax.lax.cond(
            weights.impact != 0.0,
            impact,
            lambda y: (jnp.zeros((n,), dtype), jnp.zeros_like(y)),
            key_poses,
        )
    else:
        impact_value, impact_grad = jnp.zeros((n,), dtype), jnp.zeros_like(key_poses)
    grad = jnp.transpose(grad + impact_grad, (2, 0, 1)).astype(dtype)
    return sums[0] + impact_value, sums[1] + impact_value, grad


def _population_value_and_grad(problem: GaitProblem, batch: jax.Array, impact_branch: bool = True):
    objective, _, grad = _fused_value_and_grad(problem, batch, impact_branch=impact_branch)
    return objective, grad


def _population_cost(problem: GaitProblem, batch: jax.Array) -> jax.Array:
    return _population_cost_and_aux(problem, batch)[0]  # the fused pass


_population_value_and_grad_jit = jax.jit(
    _population_value_and_grad, static_argnames=("impact_branch",)
)


def population_value_and_grad(problem: GaitProblem, batch: Any) -> tuple[jax.Array, jax.Array]:
    """Costs and their gradients for a batch of gaits, in one compiled call.

    Args:
      problem: the gait problem (an argument of the compiled call: other
        numbers of the same shapes reuse it).
      batch: (N, K, 6) key poses, rad.

    Returns:
      ``(costs, grads)``: (N,) and (N, K, 6); ``grads[i]`` is the gradient
      of ``problem.cost`` at ``batch[i]`` (the fused reverse pass,
      ``_fused_value_and_grad``; the impact branch is compiled only where the
      problem's impact weight is not a concrete 0: ``impact_branch``).
    """
    x = check_key_poses(batch, batched=True, shape=problem.key_poses_shape)
    branch = impact_branch(problem)
    return _population_value_and_grad_jit(
        _on_device(problem) if _is_concrete(x) else problem, x, impact_branch=branch
    )


def hessian_vector_product(problem: GaitProblem, key_poses: Any, vector: Any) -> jax.Array:
    """H v: the derivative of the cost's gradient at ``key_poses`` along ``vector``.

    Forward over the gradient (``jax.jvp`` of ``jax.grad``); the gradient is
    ``problem_cost``'s forward-mode rule, so this is forward over forward,
    exact (no finite difference) wherever the cost is twice differentiable
    (between the kinks of docs/differentiable.md; the squared hinges make
    the Hessian jump where a constraint switches).  Jitted per dtype.  As
    for the fused gradient (``impact_branch``), a problem whose impact weight
    is a concrete 0 (the default weights, every preset) differentiates the cost
    without the impact term, which is 0 there: the same numbers, compiled
    about 7 times faster (16 s against 111 s for the paper problem in
    float64 here: docs/differentiable.md).

    Args:
      key_poses: (K, 6) rad; vector: (K, 6).

    Returns:
      (K, 6) = H vector, H the (6 K, 6 K) Hessian of the cost in the key poses
      (18 x 18 for the paper's K = 3).
    """
    shape = problem.key_poses_shape
    x = check_key_poses(key_poses, batched=False, shape=shape)
    v = jnp.asarray(vector, x.dtype)
    if v.shape != shape:
        raise ValueError(f"vector: shape {v.shape} given; expected {shape}")
    return _hvp_jit(
        _on_device(problem) if _is_concrete(x) else problem,
        x,
        v,
        impact_branch=impact_branch(problem),
    )


@functools.partial(jax.jit, static_argnames=("impact_branch",))
def _hvp_jit(
    problem: GaitProblem, x: jax.Array, v: jax.Array, impact_branch: bool = True
) -> jax.Array:
    # Without the impact branch (a concrete impact weight of 0) the cost is
    # problem_cost_without_impact: the same numbers, and the second
    # derivatives of the 6 x 6 impact solve, which are then not compiled, took
    # about 95 of its 111 s of compile for the paper problem (docs/differentiable.md).
    cost = problem_cost if impact_branch else problem_cost_without_impact
    gradient = jax.grad(cost, argnums=1)
    return jax.jvp(lambda y: gradient(problem, y), (x,), (v,))[1]
