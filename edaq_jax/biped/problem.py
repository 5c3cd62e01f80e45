"""The gait optimisation problem: model + timing + weights + search bounds.

The cost is written once (cost.gait_terms): for one gait it gives the report
(cost.evaluate_gait); for a population, the same per-sample terms with the
population as a trailing axis give every cost in one fused pass
(cost.population_cost_and_aux), equal to ``jax.vmap`` of the per-gait cost.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

from edaq_jax._checks import FieldTypeError, describe
from edaq_jax._pytree import pytree_dataclass, static_field
from edaq_jax.biped import cost as cost_module
from edaq_jax.biped.cost import CostWeights, GaitReport, evaluate_gait
from edaq_jax.biped.gait import NUM_KEY_POSES, GaitSpec
from edaq_jax.biped.model import NUM_JOINTS, BipedModel, _is_concrete

KEY_POSES_SHAPE = (NUM_KEY_POSES, NUM_JOINTS)  # the paper's; a problem's own: key_poses_shape
# Key-pose angles beyond this (one full turn either way) are refused for concrete
# input: no joint of the robot turns that far (its limits lie within
# [-pi/2, pi/2 + 1] rad), and at 1e30 rad sin and cos have lost every digit.
MAX_ABS_ANGLE_RAD = 2 * math.pi


def key_poses_shape(gait: GaitSpec) -> tuple[int, int]:
    """(K, 6): a gait's key poses x joints (K = ``gait.num_key_poses``; the paper's 3)."""
    return (gait.num_key_poses, NUM_JOINTS)


def _bounds_of(model: BipedModel, shape: tuple[int, int]) -> tuple:
    lo = np.broadcast_to(model.joint_lower_rad, shape)
    hi = np.broadcast_to(model.joint_upper_rad, shape)
    return tuple(map(tuple, lo.tolist())), tuple(map(tuple, hi.tolist()))


def check_key_poses(
    key_poses: Any,
    *,
    batched: bool,
    finite: bool = True,
    shape: tuple[int, int] = KEY_POSES_SHAPE,
) -> jax.Array:
    """Shape, dtype and (for concrete values) range check; returns a JAX array.

    Integer input is converted to the default float dtype, and so is float16
    or bfloat16 (their 3 digits round a joint angle by up to 1e-3 rad and
    overflow the cost's squares: they are cast up, never computed in).
    Complex, boolean and non-numeric input is refused. Concrete angles must
    be finite and within +-``MAX_ABS_ANGLE_RAD``; traced ones are not looked
    at (no check runs inside jit). ``finite=False`` leaves the range check to
    the caller (the ``GaitProblem`` methods take it from the same compiled
    call).  ``shape``: the problem's (K, 6) (``key_poses_shape``; default the
    paper's (3, 6)).
    """
    shape = tuple(shape)
    want = ("N",) + shape if batched else shape
    field = "batch" if batched else "key_poses"
    given = tuple(np.shape(key_poses))
    ok = len(given) == len(want) and given[-2:] == shape
    if not ok:
        raise ValueError(
            f"{field}: shape {given} given; expected {want} (key poses x joints, radians)"
        )
    return check_angles(key_poses, field, finite=finite)


def check_angles(key_poses: Any, field: str, *, finite: bool = True) -> jax.Array:
    """``check_key_poses`` without the shape check: dtype and range of any shape.

    For callers that take their own shapes (``refine``: (..., 3, 6));
    ``field`` names the argument in the messages, whose indices are those
    of ``key_poses``.

    Raises:
      FieldTypeError: complex, boolean or non-numeric values.
      ValueError: a concrete angle that is not finite or beyond one turn.
    """
    dtype = getattr(key_poses, "dtype", None)
    if dtype is None:
        try:
            dtype = np.asarray(key_poses).dtype
        except (TypeError, ValueError):
            dtype = np.dtype(object)
    kind = np.dtype(dtype).kind if dtype != jnp.bfloat16 else "f"
    if kind not in "iuf":
        what = {"c": "complex", "b": "boolean"}.get(kind, f"non-numeric ({dtype})")
        raise FieldTypeError(
            f"{field}: {what} values given; expected real joint angles in radians "
            "(float or integer)"
        )
    x = key_poses if isinstance(key_poses, jax.Array) else jnp.asarray(key_poses)
    if not jnp.issubdtype(x.dtype, jnp.floating) or jnp.finfo(x.dtype).bits < 32:
        x = x.astype(jnp.result_type(float))
    if finite and _is_concrete(x) and not bool(_in_range(x)):
        a = np.asarray(x)
        bad = np.argwhere(~np.isfinite(a))
        why = "is not a finite angle; joint angles must be finite radians"
        if not len(bad):
            bad = np.argwhere(np.abs(a) > MAX_ABS_ANGLE_RAD)
            why = (
                f"is outside [-{MAX_ABS_ANGLE_RAD:.6g}, {MAX_ABS_ANGLE_RAD:.6g}] rad (one full "
                "turn); joint angles must be physical radians"
            )
        where = bad[0].tolist()
        raise ValueError(f"{field}{where}: {float(a[tuple(where)])!r} {why}")
    return x


def _in_range(x: jax.Array) -> jax.Array:
    """All angles finite and within +-MAX_ABS_ANGLE_RAD (NaN compares false)."""
    return (jnp.abs(x) <= MAX_ABS_ANGLE_RAD).all()


@pytree_dataclass
class GaitProblem:
    """A gait optimisation problem.

    Attributes:
      model: the robot; gait: timing and footholds; weights: cost weights.
      lower, upper: (K, 6) search bounds = joint limits at each of the gait's
        K key poses, rad.
    """

    model: BipedModel
    gait: GaitSpec
    weights: CostWeights
    bounds: tuple = static_field(default=None)

    def __post_init__(self) -> None:
        for field, cls in (("model", BipedModel), ("gait", GaitSpec), ("weights", CostWeights)):
            value = getattr(self, field)
            if not isinstance(value, cls):
                raise FieldTypeError(
                    f"GaitProblem.{field} = {describe(value)}: must be a {cls.__name__} "
                    f"(e.g. {cls.__name__}.paper())"
                )
        if self.bounds is None:
            if not all(
                _is_concrete(v) and np.ndim(v) == 0
                for v in (self.model.ankle_lower_rad, self.model.hip_upper_rad)
            ):
                return
            object.__setattr__(self, "bounds", _bounds_of(self.model, self.key_poses_shape))
        lo, hi = np.asarray(self.bounds[0]), np.asarray(self.bounds[1])
        want = self.key_poses_shape
        if lo.shape != want or hi.shape != want:
            raise ValueError(
                f"GaitProblem.bounds: shapes {lo.shape}, {hi.shape}; expected {want} "
                "(the gait's key poses x joints)"
            )
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
            raise ValueError(
                f"GaitProblem.bounds: lower {lo.tolist()} / upper {hi.tolist()}: "
                "every lower bound must be finite and below its upper bound"
            )

    @classmethod
    def paper(cls) -> GaitProblem:
        """The paper's problem (section VI) with the documented choices of docs/model.md."""
        return cls(BipedModel.paper(), GaitSpec.paper(), CostWeights.paper())

    @classmethod
    def dense(cls) -> GaitProblem:
        """The paper's problem with the cost on the dense check (``GaitSpec.dense_cost``).

        The cost is eq. (10) and the penalties averaged over the
        ``check_points_per_step`` points of the dense grid, with the penalties
        of its ZMP margin, ground and front-sole constraints (docs/model.md).
        """
        return cls(BipedModel.paper(), GaitSpec(dense_cost=True), CostWeights.paper())

    @classmethod
    def create(
        cls,
        model: BipedModel | None = None,
        gait: GaitSpec | None = None,
        weights: CostWeights | None = None,
    ) -> GaitProblem:
        """The problem of ``model``, ``gait`` and ``weights``, each defaulting to the paper's.

        Raises:
          FieldTypeError: a part that is not a ``BipedModel``, ``GaitSpec`` or
            ``CostWeights`` (checked by the constructor).
        """
        return cls(
            BipedModel.paper() if model is None else model,
            GaitSpec.paper() if gait is None else gait,
            CostWeights.paper() if weights is None else weights,
        )

    def replace(self, **changes: Any) -> GaitProblem:
        # New bounds with a new robot, or with a gait of another number of key poses.
        resized = "gait" in changes and key_poses_shape(changes["gait"]) != self.key_poses_shape
        if ("model" in changes or resized) and "bounds" not in changes:
            changes["bounds"] = None
        return dataclasses.replace(self, **changes)

    @property
    def key_poses_shape(self) -> tuple[int, int]:
        """(K, 6): the shape of one gait's key poses in this problem."""
        return key_poses_shape(self.gait)

    @property
    def lower(self) -> np.ndarray:
        return np.asarray(self.bounds[0], dtype=np.float64)

    @property
    def upper(self) -> np.ndarray:
        return np.asarray(self.bounds[1], dtype=np.float64)

    @property
    def num_dims(self) -> int:
        return math.prod(self.key_poses_shape)

    # Single gait ----------------------------------------------------------

    def evaluate(self, key_poses) -> GaitReport:
        """Full report of one gait; key_poses (K, 6) rad."""
        return _checked_call(_evaluate, self, key_poses, batched=False)

    def cost(self, key_poses):
        """Phi (eq. 10 + penalties) of one gait; key_poses (K, 6) rad. Differentiable."""
        return _checked_call(_cost, self, key_poses, batched=False)

    def cost_and_aux(self, key_poses):
        """(cost, aux) of one gait; aux holds the key-pose torques and ZMP errors."""
        return _checked_call(_cost_and_aux, self, key_poses, batched=False)

    # Population: one vmap, one jit ----------------------------------------

    def population_cost(self, batch):
        """(N,) costs of a batch (N, K, 6) of gaits in one compiled call."""
        return _checked_call(_population_cost, self, batch, batched=True)

    def population_cost_and_aux(self, batch):
        """((N,), aux with leading axis N) for a batch (N, K, 6)."""
        return _checked_call(_population_cost_and_aux, self, batch, batched=True)


def gait_report(problem: GaitProblem, key_poses) -> GaitReport:
    """Unjitted, unchecked single-gait evaluation: the source of truth."""
    return evaluate_gait(problem.model, problem.gait, problem.weights, key_poses)


def gait_cost_and_aux(problem: GaitProblem, key_poses):
    return cost_module.gait_cost_and_aux(problem.model, problem.gait, problem.weights, key_poses)


def _with_finite_flag(fn):
    """Jit of (fn(problem, x), all of x in range): the input check in the same call."""
    return jax.jit(lambda p, x: (fn(p, x), _in_range(x)))


@functools.lru_cache(maxsize=32)
def _on_device_cached(problem: GaitProblem, x64: bool) -> GaitProblem:
    del x64  # part of the key: under float64, jnp.asarray of a float is float64
    return jax.tree.map(jnp.asarray, problem)


def _on_device(problem: GaitProblem) -> GaitProblem:
    """The problem with its number leaves as device arrays, cached per equal problem.

    Handing a jitted function the 37 Python floats of a problem converts
    each one on every call (about 90 us in all here, as long as the whole
    cost of 16 gaits).  ``jnp.asarray`` keeps Python floats weakly typed, so
    float32 gaits still run in float32 (and the cache keys on whether float64
    is enabled).  Problems with traced or array leaves are not hashable and
    pass unchanged.
    """
    try:
        return _on_device_cached(problem, bool(jax.config.jax_enable_x64))
    except TypeError:
        return problem


def _checked_call(fn, problem: GaitProblem, key_poses, *, batched: bool):
    # One dispatch for the check and the work (a separate check cost about
    # 7 % of population_cost at population 4,096).
    shape = key_poses_shape(problem.gait)
    x = check_key_poses(key_poses, batched=batched, finite=False, shape=shape)
    concrete = _is_concrete(x)
    # Inside a trace the floats stay Python floats (inlined as before): device
    # arrays there would be captured as constants of the outer computation.
    out, finite = fn(_on_device(problem) if concrete else problem, x)
    # Concrete input is always checked: from the flag, or directly should the
    # flag come back traced (an outer transformation of the problem).
    if concrete and not (_is_concrete(finite) and bool(finite)):
        check_key_poses(x, batched=batched, shape=shape)  # raises, naming the entry
    return out


@jax.custom_jvp
def problem_cost(problem: GaitProblem, key_poses) -> jax.Array:
    """Phi of one gait, whose derivatives XLA compiles fast in either mode.

    The value is ``gait_report(problem, key_poses).cost``.  Its derivative
    rule computes the whole gradient with respect to the inputs being
    differentiated by forward mode (one ``jax.jvp`` per scalar, vmapped) and
    returns its dot product with the tangent.  Reverse mode (``jax.grad``)
    then only transposes that dot product, so it compiles what forward mode
    compiles instead of the reverse pass of the cost, which XLA's CPU
    compiler copies into each of its 108 reductions over the samples (about
    6 times slower to compile: docs/performance.md).  Inputs with a zero
    tangent (the problem, under ``jax.grad(problem.cost)``; the key poses,
    under a gradient with respect to the problem) get no basis vectors.

    Args:
      problem: the gait problem (a pytree: every float field is an input);
      key_poses: (K, 6) rad.
    """
    return gait_report(problem, key_poses).cost


def _cost_without_impact(problem: GaitProblem, key_poses) -> jax.Array:
    """``problem_cost`` with the impact term left out (its weight must be 0).

    Equal to the cost bitwise where the impact weight is 0 and the impact's
    energy loss is finite (the term is then ``0.0``, and ``mean + 0.0`` is the
    mean): ``evaluate_gait``'s mean of the per-sample summand, on the grid
    the problem optimises on, without the 6 x 6 impact solve at the strike
    sample.  Its derivatives compile much faster than the cost's (the
    Hessian-vector product about 7 times: docs/differentiable.md).
    """
    model, gait, weights = problem.model, problem.gait, problem.weights
    t = cost_module.gait_terms(model, gait, key_poses, with_impact=False, dense=gait.dense_cost)
    total, _, _, _ = cost_module._per_sample_cost(model, gait, weights, t)
    return jnp.mean(total, axis=0)


def _forward_mode_jvp(cost_fn, value_fn, primals, tangents):
    """The derivative rule of ``problem_cost`` (and of its impact-free twin).

    ``cost_fn`` is the custom-derivative function itself (its value where no
    input is being differentiated, so that outer derivatives use this rule
    too); ``value_fn`` its plain definition, differentiated here by forward
    mode, one ``jax.jvp`` per active scalar input, vmapped.
    """
    leaves, treedef = jax.tree_util.tree_flatten(primals)
    tangent_leaves = treedef.flatten_up_to(tangents)
    active = [
        i
        for i, t in enumerate(tangent_leaves)
        if not isinstance(t, jax.custom_derivatives.SymbolicZero)
    ]
    if not active:
        value = cost_fn(*primals)
        return value, jnp.zeros_like(value)
    flat, unravel = jax.flatten_util.ravel_pytree([leaves[i] for i in active])

    def cost_of(v):
        values = list(leaves)
        for i, leaf in zip(active, unravel(v), strict=True):
            values[i] = leaf
        return value_fn(*jax.tree_util.tree_unflatten(treedef, values))

    def along(direction):
        return jax.jvp(cost_of, (flat,), (direction,))

    basis = jnp.eye(flat.size, dtype=flat.dtype)
    value, slopes = jax.vmap(along, out_axes=(None, 0))(basis)
    direction, _ = jax.flatten_util.ravel_pytree([tangent_leaves[i] for i in active])
    return value, jnp.dot(slopes, direction.astype(slopes.dtype)).astype(value.dtype)


problem_cost.defjvp(
    lambda primals, tangents: _forward_mode_jvp(
        problem_cost, lambda p, x: gait_report(p, x).cost, primals, tangents
    ),
    symbolic_zeros=True,
)
problem_cost_without_impact = jax.custom_jvp(_cost_without_impact)
problem_cost_without_impact.defjvp(
    lambda primals, tangents: _forward_mode_jvp(
        problem_cost_without_impact, _cost_without_impact, primals, tangents
    ),
    symbolic_zeros=True,
)

_evaluate = _with_finite_flag(gait_report)
_cost = _with_finite_flag(problem_cost)
_cost_and_aux = _with_finite_flag(gait_cost_and_aux)


def population_cost_and_aux(problem: GaitProblem, batch):
    """Unjitted, unchecked population cost: the batch (N, K, 6) as a trailing axis."""
    return cost_module.population_cost_and_aux(problem.model, problem.gait, problem.weights, batch)


_population_cost_and_aux = _with_finite_flag(population_cost_and_aux)
_population_cost = _with_finite_flag(lambda p, x: population_cost_and_aux(p, x)[0])
