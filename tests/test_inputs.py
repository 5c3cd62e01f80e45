"""Bad input is refused with a ValueError that names the field, the value and
what is allowed (STYLE.md, "Types and errors").

Every case raises before anything is traced or compiled, so this file runs in
about a second.
"""

from __future__ import annotations

import math
import re

import jax.numpy as jnp
import numpy as np
import pytest

from edaq_jax.biped.cost import CostWeights
from edaq_jax.biped.gait import GaitSpec
from edaq_jax.biped.model import BipedModel
from edaq_jax.biped.problem import GaitProblem, check_key_poses

PROBLEM = GaitProblem.paper()


def _raises(fn, *fragments: str) -> str:
    """Call fn, expect a ValueError whose message contains every fragment."""
    with pytest.raises(ValueError) as info:
        fn()
    message = str(info.value)
    for fragment in fragments:
        assert fragment in message, (fragment, message)
    return message


# ------------------------------------------------------------- key-pose shapes

SINGLE_GAIT_METHODS = ["cost", "evaluate", "cost_and_aux"]
BATCH_METHODS = ["population_cost", "population_cost_and_aux"]


@pytest.mark.parametrize("method", SINGLE_GAIT_METHODS)
@pytest.mark.parametrize("shape", [(3, 5), (2, 6), (18,), (4, 3, 6), (), (3, 6, 1)])
def test_single_gait_wrong_shape(method, shape):
    fn = getattr(PROBLEM, method)
    _raises(lambda: fn(np.zeros(shape)), "key_poses", f"shape {shape}", "expected (3, 6)")


@pytest.mark.parametrize("method", BATCH_METHODS)
@pytest.mark.parametrize("shape", [(4, 3, 5), (4, 2, 6), (18,), (3, 6), (2, 4, 3, 6)])
def test_batch_wrong_shape(method, shape):
    fn = getattr(PROBLEM, method)
    message = _raises(lambda: fn(np.zeros(shape)), "batch", f"shape {shape}")
    assert re.search(r"\(.?N.?, 3, 6\)", message), message  # what is allowed


def test_shape_error_for_jax_arrays_and_lists():
    _raises(lambda: PROBLEM.cost(jnp.zeros((3, 5))), "key_poses", "shape (3, 5)", "(3, 6)")
    _raises(lambda: PROBLEM.cost([[0.0] * 6] * 2), "key_poses", "shape (2, 6)", "(3, 6)")


def test_good_shapes_pass_the_check():
    # Lists and integer arrays are accepted (converted to a float dtype).
    for x in ([[0.0] * 6] * 3, np.zeros((3, 6), int), jnp.zeros((3, 6))):
        out = check_key_poses(x, batched=False)
        assert out.shape == (3, 6) and jnp.issubdtype(out.dtype, jnp.floating)
    assert check_key_poses(np.zeros((7, 3, 6)), batched=True).shape == (7, 3, 6)


# ------------------------------------------------------------- non-finite angles


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("method", SINGLE_GAIT_METHODS)
def test_single_gait_non_finite_angle(bad, method):
    x = np.zeros((3, 6))
    x[1, 4] = bad
    fn = getattr(PROBLEM, method)
    _raises(lambda: fn(x), "key_poses[1, 4]", repr(bad), "finite")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("method", BATCH_METHODS)
def test_batch_non_finite_angle(bad, method):
    x = np.zeros((5, 3, 6))
    x[3, 2, 0] = bad
    fn = getattr(PROBLEM, method)
    _raises(lambda: fn(jnp.asarray(x)), "batch[3, 2, 0]", repr(bad), "finite")


def test_non_finite_float32_angle():
    x = np.zeros((3, 6), np.float32)
    x[0, 0] = np.nan
    _raises(lambda: PROBLEM.cost(x), "key_poses[0, 0]", "nan", "finite")


# ------------------------------------------------------------- robot parameters


@pytest.mark.parametrize(
    "field, value",
    [
        ("shank_mass_kg", 0.0),
        ("thigh_length_m", -1),
        ("foot_mass_kg", -0.1),
        ("torso_length_m", 0.0),
        ("heel_length_m", -0.05),
        ("gravity_m_s2", 0.0),
        ("torque_limit_nm", -2.9),
        ("joint_speed_limit_rad_s", 0.0),
        ("friction_coefficient", 0.0),
    ],
)
def test_non_positive_model_parameter(field, value):
    _raises(lambda: BipedModel(**{field: value}), f"BipedModel.{field}", repr(float(value)), "> 0")
    _raises(
        lambda: BipedModel.from_dict({field: value}),
        f"BipedModel.{field}",
        repr(float(value)),
        "> 0",
    )


@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_non_finite_model_parameter(value):
    _raises(lambda: BipedModel(torso_mass_kg=value), "torso_mass_kg", repr(value), "finite")


@pytest.mark.parametrize(
    "kind, lower, upper",
    [("knee", 1.0, 0.5), ("knee", 0.5, 0.5), ("ankle", 0.3, -0.3), ("hip", 0.9, 0.8)],
)
def test_inverted_joint_limits(kind, lower, upper):
    fields = {f"{kind}_lower_rad": lower, f"{kind}_upper_rad": upper}
    for build in (lambda: BipedModel(**fields), lambda: BipedModel.from_dict(fields)):
        _raises(
            build,
            f"{kind}_lower_rad = {lower!r}",
            f"{kind}_upper_rad = {upper!r}",
            "lower joint limit must be below the upper one",
        )


def test_inverted_limit_from_one_side():
    # Only the lower limit given, above the default upper limit 1.4 rad.
    _raises(lambda: BipedModel(knee_lower_rad=1.5), "knee_lower_rad = 1.5", "knee_upper_rad = 1.4")


def test_joint_limits_out_of_range():
    _raises(lambda: BipedModel(hip_lower_rad=-2.0), "hip_lower_rad", "-2.0", "[-pi/2, pi/2 + 1]")


def test_non_numeric_model_parameter_from_dict():
    _raises(lambda: BipedModel.from_dict({"foot_mass_kg": "heavy"}), "foot_mass_kg", "'heavy'")
    _raises(lambda: BipedModel.from_dict({"foot_mass_kg": True}), "foot_mass_kg", "True")


def test_problem_bounds_follow_the_model():
    # A model with other limits gives other bounds; an inverted bound is refused.
    problem = PROBLEM.replace(model=BipedModel(knee_lower_rad=0.2))
    assert problem.lower[0, 1] == 0.2 and problem.lower[0, 4] == 0.2
    lo, hi = PROBLEM.bounds
    _raises(
        lambda: GaitProblem(PROBLEM.model, PROBLEM.gait, PROBLEM.weights, bounds=(hi, lo)),
        "GaitProblem.bounds",
        "below its upper bound",
    )


# ------------------------------------------------------------- gait timing


@pytest.mark.parametrize(
    "samples, why",
    [
        ((0, 17, 15), "increase strictly"),
        ((0, 15, 15), "increase strictly"),
        ((0, 15, 20), "below num_samples = 20"),
        ((0, 15, 25), "below num_samples = 20"),
        ((1, 15, 17), "start at 0"),
        ((0, -1, 17), "increase strictly"),
    ],
)
def test_key_pose_samples_out_of_order_or_range(samples, why):
    for build in (
        lambda: GaitSpec(key_pose_samples=samples),
        lambda: GaitSpec.from_dict({"key_pose_samples": list(samples)}),
    ):
        _raises(build, "GaitSpec.key_pose_samples", repr(samples), why)


def test_key_pose_samples_count_and_type():
    _raises(
        lambda: GaitSpec(key_pose_samples=(0, 15)),
        "key_pose_samples",
        "(0, 15)",
        "3 or more integer",
    )
    _raises(
        lambda: GaitSpec(key_pose_samples=(0, 15.0, 17)),
        "key_pose_samples",
        "15.0",
        "3 or more integer",
    )


def test_num_samples_too_small_for_the_key_poses():
    _raises(lambda: GaitSpec(num_samples=3), "GaitSpec.num_samples = 3", ">= 4")
    _raises(lambda: GaitSpec(num_samples=10), "(0, 15, 17)", "below num_samples = 10")
    _raises(lambda: GaitSpec.from_dict({"num_samples": "20"}), "num_samples = '20'", "integer")


@pytest.mark.parametrize("field", ["period_s", "step_length_m", "foothold_tolerance_m"])
@pytest.mark.parametrize("value", [0.0, -1.0, math.nan])
def test_non_positive_gait_parameter(field, value):
    allowed = "finite" if math.isnan(value) else "> 0"
    _raises(lambda: GaitSpec(**{field: value}), f"GaitSpec.{field}", repr(value), allowed)


# ------------------------------------------------------------- unknown fields


@pytest.mark.parametrize(
    "cls, unknown, known",
    [
        (BipedModel, "shin_mass_kg", "shank_mass_kg"),
        (GaitSpec, "stride_m", "step_length_m"),
        (CostWeights, "w_h", "w_g"),
    ],
)
def test_unknown_field_in_from_dict(cls, unknown, known):
    message = _raises(
        lambda: cls.from_dict({unknown: 1.0}), f"{cls.__name__}.{unknown}", "unknown field"
    )
    allowed = message.split("allowed:", 1)[1]
    assert known in allowed, message


@pytest.mark.parametrize("cls", [BipedModel, GaitSpec, CostWeights])
def test_from_dict_needs_a_table(cls):
    _raises(lambda: cls.from_dict([("a", 1.0)]), cls.__name__, "table of fields", "list")


# ------------------------------------------------------------- weights


@pytest.mark.parametrize("field", ["w_f", "w_g", "gc1", "zc", "tc", "impact"])
def test_negative_weight(field):
    _raises(lambda: CostWeights(**{field: -0.5}), f"CostWeights.{field}", "-0.5", ">= 0")
    _raises(lambda: CostWeights.from_dict({field: -1}), f"CostWeights.{field}", "-1.0", ">= 0")


@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_non_finite_weight(value):
    _raises(lambda: CostWeights(gc1=value), "CostWeights.gc1", repr(value), "finite")


def test_zero_weights_are_allowed():
    assert CostWeights(w_f=0.0, impact=0.0).w_f == 0.0


def test_non_finite_batch_is_refused_under_a_vmap_over_problems():
    """The problem is traced there (so not put on the device); the input is still checked."""
    import jax

    problem = GaitProblem.paper()
    x = np.zeros((2, 3, 6))
    x[1, 0, 4] = np.inf
    weights = jnp.asarray([0.5, 0.6])
    with pytest.raises(ValueError, match=re.escape("batch[1, 0, 4]: inf is not a finite angle")):
        jax.vmap(lambda w: problem.replace(weights=CostWeights(w_f=w)).population_cost(x))(weights)
    good = np.zeros((2, 3, 6))
    costs = jax.vmap(lambda w: problem.replace(weights=CostWeights(w_f=w)).population_cost(good))(
        weights
    )
    assert costs.shape == (2, 2) and np.isfinite(np.asarray(costs)).all()


# ------------------------------------------------------------- value types (Python API)


@pytest.mark.parametrize(
    "value, why",
    [
        ("heavy", "a str"),
        (None, "no value"),
        (True, "a boolean is not a number here"),
        ([1.0], "a list"),
        (1.0 + 0j, "a complex number"),
        (np.array([1.0 + 0j]), "an array of dtype complex128"),
        (np.array([True]), "an array of dtype bool"),
    ],
)
@pytest.mark.parametrize(
    "build, field",
    [
        (lambda v: BipedModel(torso_mass_kg=v), "BipedModel.torso_mass_kg"),
        (lambda v: GaitSpec(period_s=v), "GaitSpec.period_s"),
        (lambda v: CostWeights(gc1=v), "CostWeights.gc1"),
    ],
)
def test_non_numeric_field_values_are_refused(build, field, value, why):
    _raises(lambda: build(value), f"{field} = {value!r}", "must be a real number", why)


def test_numeric_leaves_tracers_and_batches_still_work():
    """Arrays (a batch for a sweep), NumPy scalars and tracers pass the type check."""
    import jax

    assert float(BipedModel(torso_mass_kg=np.float32(1.5)).torso_mass_kg) == 1.5
    assert BipedModel(torso_mass_kg=jnp.array([1.0, 2.0])).torso_mass_kg.shape == (2,)
    x = jnp.asarray((np.asarray(PROBLEM.lower) + np.asarray(PROBLEM.upper)) / 2)

    def cost(w):
        return PROBLEM.replace(weights=CostWeights(w_f=w)).cost(x)

    assert np.isfinite(float(jax.grad(cost)(0.5)))
    assert jax.vmap(cost)(jnp.asarray([0.5, 0.6])).shape == (2,)


# ------------------------------------------------------------- key-pose dtypes and range


MIDDLE = (np.asarray(PROBLEM.lower) + np.asarray(PROBLEM.upper)) / 2


@pytest.mark.parametrize("method", SINGLE_GAIT_METHODS)
def test_complex_boolean_and_text_gaits_are_refused(method):
    fn = getattr(PROBLEM, method)
    _raises(lambda: fn(MIDDLE + 1e-3j), "key_poses: complex values given", "real joint angles")
    _raises(lambda: fn(MIDDLE > 0), "key_poses: boolean values given")
    _raises(lambda: fn([["a"] * 6] * 3), "key_poses: non-numeric")
    _raises(lambda: PROBLEM.population_cost(MIDDLE[None] + 0j), "batch: complex values given")


def test_float16_gaits_are_cast_up_not_computed_in():
    """float16 input gives the cost of its values in the default precision (finite)."""
    half = MIDDLE.astype(np.float16)
    want = float(PROBLEM.cost(half.astype(np.float32)))
    assert float(PROBLEM.cost(half)) == want and np.isfinite(want)
    costs = PROBLEM.population_cost(np.stack([half, half]))
    assert costs.dtype == jnp.zeros(()).dtype
    assert costs[0] == costs[1]  # one program, the same input
    # The population pass and the one-gait cost are two fused programs: equal
    # to float32 rounding (1e-6, a few ulps), not bit for bit on every CPU.
    np.testing.assert_allclose(np.asarray(costs), want, rtol=1e-6)


@pytest.mark.parametrize("bad", [1e30, -7.0, 2 * math.pi + 1e-3])
def test_angles_beyond_a_full_turn_are_refused(bad):
    x = MIDDLE.copy()
    x[2, 3] = bad
    _raises(lambda: PROBLEM.cost(x), "key_poses[2, 3]", "outside [-6.28319, 6.28319] rad")
    _raises(lambda: PROBLEM.population_cost(x[None]), "batch[0, 2, 3]", "one full turn")
    x[2, 3] = 2 * math.pi  # the limit itself is allowed
    assert np.isfinite(float(PROBLEM.cost(x)))
