"""The population cost (population axis trailing, one fused pass) equals the per-gait cost.

``GaitProblem.population_cost_and_aux`` runs ``cost.population_cost_and_aux``:
the same per-sample terms as ``evaluate_gait``, the population as the
trailing axis, the cost and the feasibility flag from one stored per-sample
array and the key-pose values from the key-pose samples alone.  Here it must
agree with ``jax.vmap`` of the
single-gait cost (the source of truth, itself checked against NumPy and
MuJoCo), and the row-form building blocks with their matrix forms.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import edaq_jax.biped.reference_numpy as ref
from edaq_jax.biped import dynamics as dyn
from edaq_jax.biped._linalg import (
    fusible,
    plain_sincos,
    stored,
    stored_sincos,
    stored_with_zero_row,
)
from edaq_jax.biped.cost import CostWeights
from edaq_jax.biped.gait import GaitSpec, joint_rows, spline_operator, spline_pairs
from edaq_jax.biped.model import BipedModel
from edaq_jax.biped.problem import (
    GaitProblem,
    gait_cost_and_aux,
    gait_report,
    population_cost_and_aux,
)

# float64 on both sides; the sums over samples run in another order and
# grouping (XLA's library sum), so they agree to round-off of ~20-term sums
# of O(1e6) penalties.
F64_RTOL = 1e-12
# The key-pose torques and ZMP errors are picked, not summed: exact up to the
# reassociated arithmetic inside the fused loop.
AUX_ATOL = 1e-9

PROBLEMS = {
    "paper": GaitProblem.paper(),
    "variant": GaitProblem.paper().replace(
        model=BipedModel.from_dict({"heel_length_m": 0.03, "toe_length_m": 0.08}),
        gait=GaitSpec.from_dict(
            {"period_s": 0.8, "num_samples": 24, "key_pose_samples": [0, 14, 19]}
        ),
        weights=CostWeights.from_dict({"impact": 0.7, "gc2": 3.0}),
    ),
    # An odd sample count (the stored per-sample buffer is Ns + 1 rows).
    "odd": GaitProblem.paper().replace(
        gait=GaitSpec.from_dict({"num_samples": 21, "key_pose_samples": [0, 15, 18]})
    ),
}


def _gaits(problem, n, seed, spread=1.0):
    rng = np.random.default_rng(seed)
    mid = 0.5 * (problem.lower + problem.upper)
    x = rng.uniform(problem.lower, problem.upper, size=(n, 3, 6))
    return mid + spread * (x - mid)


_population = jax.jit(population_cost_and_aux)
_reference = jax.jit(jax.vmap(gait_cost_and_aux, in_axes=(None, 0)))


@pytest.mark.parametrize("name", sorted(PROBLEMS))
def test_population_path_equals_vmap_of_single_gait(x64, name):
    problem = PROBLEMS[name]
    # Random gaits over the whole box (huge penalties, some free-falling with
    # the ZMP floor active) and gaits near the middle (small penalties).
    x = jnp.asarray(np.concatenate([_gaits(problem, 48, 1), _gaits(problem, 16, 2, 0.1)]))
    cost, aux = problem.population_cost_and_aux(x)
    want_cost, want_aux = _reference(problem, x)
    np.testing.assert_allclose(cost, want_cost, rtol=F64_RTOL)
    np.testing.assert_allclose(
        aux["key_pose_torque_nm"], want_aux["key_pose_torque_nm"], rtol=0, atol=AUX_ATOL
    )
    np.testing.assert_allclose(
        aux["key_pose_zmp_error_m"], want_aux["key_pose_zmp_error_m"], rtol=0, atol=AUX_ATOL
    )
    np.testing.assert_array_equal(aux["feasible"], want_aux["feasible"])
    # Feasibility-first's measure, stored in the cost's buffer (biped/cost.py).
    np.testing.assert_allclose(aux["violation"], want_aux["violation"], rtol=F64_RTOL)
    np.testing.assert_allclose(problem.population_cost(x), cost, rtol=F64_RTOL)


def test_population_path_agrees_with_numpy_reference(x64):
    """One step further: the same gaits through the independent NumPy cost."""
    problem = PROBLEMS["variant"]
    x = _gaits(problem, 4, 3, 0.15)
    w = {
        "w_f": float(problem.weights.w_f),
        "w_g": float(problem.weights.w_g),
        "penalty": {c: float(problem.weights.penalty(c)) for c in ref.CONSTRAINTS},
        "impact": float(problem.weights.impact),
    }
    got = np.asarray(problem.population_cost(jnp.asarray(x)))
    want = [ref.reference_cost(g, problem.model, problem.gait, w) for g in x]
    np.testing.assert_allclose(got, want, rtol=1e-9)


# A feasible gait of the paper problem (EDA_Q then gradient refinement,
# seed 1 of ``hybrid(p, keys 0..11, 100 generations, 200 steps)``, rounded to
# 6 digits; feasible in float64).
FEASIBLE_GAIT = np.array(
    [
        [-0.115366, 0.524402, 0.501257, -0.552585, 0.270599, 0.656214],
        [0.469255, 0.449768, -0.345235, 0.559744, 0.623991, -0.250258],
        [0.77185, 0.696661, -0.400359, 0.420537, 0.387047, -0.453065],
    ]
)


def test_population_path_feasible_flag_on_a_feasible_gait(x64):
    """The largest violation is <= 0 exactly when every constraint holds."""
    problem = PROBLEMS["paper"]
    # 16 gaits, the next test's batch: one compile of the float64 population cost
    # for both (with 32 here, the next test compiled its own: 17 s at load 9, now 0.1 s).
    x = jnp.asarray(np.concatenate([FEASIBLE_GAIT[None], _gaits(problem, 15, 4, 0.3)]))
    _, aux = problem.population_cost_and_aux(x)
    expected = [bool(problem.evaluate(g).feasible) for g in x]
    assert expected[0] and not all(expected)  # both outcomes are checked
    np.testing.assert_array_equal(aux["feasible"], expected)


def test_feasible_flag_does_not_depend_on_the_weights(x64):
    """With every weight 0 the cost summands are 0 (stored as -0.0 where violated).

    The flag is then carried by the sign bit alone; it must still match the
    per-gait report, and the costs must be exactly 0.
    """
    paper = PROBLEMS["paper"]
    zero = CostWeights.from_dict({k: 0.0 for k in CostWeights.__dataclass_fields__})
    problem = paper.replace(weights=zero)
    x = jnp.asarray(np.concatenate([FEASIBLE_GAIT[None], _gaits(paper, 15, 6, 0.3)]))
    cost, aux = problem.population_cost_and_aux(x)
    expected = [bool(problem.evaluate(g).feasible) for g in x]
    assert expected[0] and not all(expected)
    np.testing.assert_array_equal(aux["feasible"], expected)
    np.testing.assert_array_equal(cost, np.zeros(16))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_a_nan_gait_stays_in_its_lane(x64, dtype):
    """A NaN gait gets a NaN cost and is infeasible; the other gaits do not change."""
    problem = PROBLEMS["paper"]
    x = np.asarray(_gaits(problem, 16, 5), dtype=dtype)
    bad = x.copy()
    bad[3, 1, 2] = np.nan
    # The checked method refuses non-finite input; the jitted path, as used
    # inside optimize, must cope with it.
    cost, aux = _population(problem, jnp.asarray(x))
    cost_bad, aux_bad = _population(problem, jnp.asarray(bad))
    assert np.isnan(cost_bad[3]) and not bool(aux_bad["feasible"][3])
    keep = np.arange(16) != 3
    np.testing.assert_array_equal(np.asarray(cost_bad)[keep], np.asarray(cost)[keep])
    np.testing.assert_array_equal(
        np.asarray(aux_bad["key_pose_torque_nm"])[keep], np.asarray(aux["key_pose_torque_nm"])[keep]
    )


def test_float32_population_path_close_to_float64(x64):
    problem = PROBLEMS["paper"]
    x = _gaits(problem, 256, 6, 0.5)
    c32 = np.asarray(problem.population_cost(jnp.asarray(x, jnp.float32)), np.float64)
    c64 = np.asarray(problem.population_cost(jnp.asarray(x, jnp.float64)))
    # float32 through ~20 links of trigonometry and a ZMP quotient: 1e-4
    # relative, the foundation's float32 tolerance.
    np.testing.assert_allclose(c32, c64, rtol=1e-4)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_stored_with_zero_row_appends_one_zero_row(x64, dtype):
    """Bitwise: x's rows (signed zeros, NaN and infinities kept) and one row of +0."""
    x = np.array([[-0.0, np.nan, 2.5], [np.inf, -np.inf, -1.0]], dtype)
    got = np.asarray(jax.jit(stored_with_zero_row)(jnp.asarray(x)))
    want = np.concatenate([x, np.zeros((1, 3), dtype)])
    assert got.dtype == want.dtype and got.shape == (3, 3)
    np.testing.assert_array_equal(got.view(np.uint8), want.view(np.uint8))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_fusible_is_an_exact_identity(x64, dtype):
    info = np.finfo(dtype)
    values = np.array(
        [
            0.0,
            -0.0,
            1.0,
            -3.5,
            info.tiny,
            info.tiny / 4,
            info.max,
            -info.max,
            np.inf,
            -np.inf,
            np.nan,
        ],
        dtype=dtype,
    )
    rng = np.random.default_rng(0)
    values = np.concatenate([values, rng.standard_normal(1000).astype(dtype) * 1e3])
    out = np.asarray(jax.jit(fusible)(jnp.asarray(values)))
    assert out.dtype == values.dtype
    np.testing.assert_array_equal(out.view(f"u{out.itemsize}"), values.view(f"u{values.itemsize}"))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_stored_is_an_exact_identity(x64, dtype):
    info = np.finfo(dtype)
    # No subnormal: XLA:CPU may flush a divide's subnormal result to zero,
    # depending on the thread it runs on (the identity is only promised for
    # normal numbers, zeros of either sign, infinities and NaN).
    special = [0.0, -0.0, 1.0, -3.5, info.tiny, info.max, -info.max, np.inf, -np.inf]
    rng = np.random.default_rng(1)
    values = np.concatenate([np.array(special + [np.nan], dtype), rng.standard_normal(1000) * 1e3])
    values = values.astype(dtype)
    out = np.asarray(jax.jit(stored)(jnp.asarray(values)))
    assert out.dtype == values.dtype
    np.testing.assert_array_equal(
        out[:-1001].view(f"u{out.itemsize}"), values[:-1001].view(f"u{out.itemsize}")
    )
    assert np.isnan(out[len(special)])
    np.testing.assert_array_equal(out[len(special) + 1 :], values[len(special) + 1 :])


def _transcendentals_per_element(fn, x):
    analysis = jax.jit(fn).lower(x).compile().cost_analysis()
    analysis = analysis[0] if isinstance(analysis, list) else analysis
    return analysis.get("transcendentals", 0.0) / x.size


def test_stored_sincos_values_derivative_and_one_evaluation():
    t = jnp.linspace(-4.0, 4.0, 4096, dtype=jnp.float32)
    s, c = jax.jit(stored_sincos)(t)
    np.testing.assert_array_equal(np.asarray(s), np.asarray(jax.jit(jnp.sin)(t)))
    np.testing.assert_array_equal(np.asarray(c), np.asarray(jax.jit(jnp.cos)(t)))
    dt = jnp.full_like(t, 0.5)
    _, (ds, dc) = jax.jvp(stored_sincos, (t,), (dt,))
    np.testing.assert_allclose(np.asarray(ds), 0.5 * np.cos(np.asarray(t)), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(dc), -0.5 * np.sin(np.asarray(t)), rtol=1e-6, atol=1e-7)

    # Three loops read sin and cos: XLA copies plain ones into each (6 per
    # element), the stored pair is computed once (sin, cos, two divides).
    # With XLA:CPU's multi-output fusion (``EDAQ_JAX_XLA_FLAGS=1``:
    # tests/test_xla_flags.py) the three are one loop, plain ones too.
    def three(sincos):
        def f(x):
            a, b = sincos(x)
            return a * b, a + 3.0 * b, jnp.maximum(a, b) * x

        return f

    plain = _transcendentals_per_element(three(plain_sincos), t)
    once = _transcendentals_per_element(three(stored_sincos), t)
    assert once <= 4.0, (once, plain)
    if "xla_cpu_use_multi_output_fusion" in os.environ.get("XLA_FLAGS", ""):
        assert plain <= 4.0, (once, plain)
    else:
        assert 4.0 < plain, (once, plain)


@pytest.mark.parametrize("ns,kps", [(20, (0, 15, 17)), (24, (0, 14, 19)), (7, (0, 3, 5))])
def test_spline_pairs_reproduce_the_operator(ns, kps):
    op = spline_operator(ns, kps)
    own, partner = spline_pairs(ns, kps)
    rebuilt = np.zeros_like(op)
    swap = [5, 4, 3, 2, 1, 0]
    for j in range(6):
        rebuilt[:, :, j, :, j] += own[:, :, j]
        rebuilt[:, :, j, :, swap[j]] += partner[:, :, j]
    np.testing.assert_allclose(rebuilt, op, rtol=0, atol=1e-14)


def test_batched_joint_rows_equal_single(x64):
    gait = GaitSpec.paper()
    x = _gaits(PROBLEMS["paper"], 5, 7)
    batched = joint_rows(jnp.asarray(np.transpose(x, (1, 2, 0))), gait)
    for i in range(5):
        single = joint_rows(jnp.asarray(x[i]), gait)
        for d in range(3):
            for j in range(6):
                np.testing.assert_allclose(batched[d][j][:, i], single[d][j], rtol=0, atol=1e-13)


@pytest.mark.parametrize(
    "model",
    [BipedModel.paper(), BipedModel(heel_length_m=0.03, toe_length_m=0.08, torso_mass_kg=1.5)],
    ids=["paper", "asymmetric"],
)
def test_row_mass_matrix_and_impact_match_matrix_form(x64, model):
    rng = np.random.default_rng(8)
    for _ in range(6):
        th = jnp.asarray(rng.uniform(-0.8, 0.8, 6))
        dth = jnp.asarray(rng.uniform(-3, 3, 6))
        s, c = [jnp.sin(t) for t in th], [jnp.cos(t) for t in th]
        rows = dyn.mass_matrix_rows(model, s, c)
        mm = np.array([[float(rows[i][j]) for j in range(6)] for i in range(6)])
        np.testing.assert_allclose(mm, dyn.mass_matrix(model, th), rtol=0, atol=1e-13)
        got = dyn.impact_rows(model, s, c, list(dth))
        want = dyn.impact_map(model, th, dth)
        np.testing.assert_allclose(got.dtheta_plus, want.dtheta_plus, rtol=0, atol=1e-10)
        np.testing.assert_allclose(got.impulse, want.impulse, rtol=0, atol=1e-10)
        np.testing.assert_allclose(got.energy_loss_j, want.energy_loss_j, rtol=0, atol=1e-12)


def test_population_cost_is_differentiable(x64):
    """Its derivative (taken from the vmapped single-gait cost) is the per-gait one, and
    derivatives with respect to model fields work (no model is built from tangents).

    Forward mode: reverse mode of the same rule is checked, more slowly, by
    test_gradients.py (refine differentiates the per-gait cost)."""
    problem = PROBLEMS["paper"]
    x = jnp.asarray(_gaits(problem, 2, 9, 0.2))
    dx = jnp.asarray(np.random.default_rng(10).standard_normal(x.shape))
    mass = float(problem.model.torso_mass_kg)

    def costs(b, m):
        model = dataclasses.replace(problem.model, torso_mass_kg=m)
        return problem.replace(model=model).population_cost(b)

    _, tangent = jax.jvp(costs, (x, mass), (dx, 0.0))
    for i in range(2):
        _, want = jax.jvp(problem.cost, (x[i],), (dx[i],))
        np.testing.assert_allclose(tangent[i], want, rtol=1e-10)
    _, dmass = jax.jvp(costs, (x, mass), (jnp.zeros_like(x), 1.0))
    assert np.all(np.isfinite(dmass)) and np.all(dmass != 0.0)


def test_cost_layouts_script_agrees_and_reports(x64):
    """experiments/cost_layouts.py: its layouts give the same costs and aux; a table comes out."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "experiments"))
    import cost_layouts

    problem = PROBLEMS["paper"]
    x = jnp.asarray(_gaits(problem, 8, 10))
    outs = [f(x) for f in cost_layouts._variants(problem).values()]
    for cost_, aux in outs[1:]:
        np.testing.assert_allclose(cost_, outs[0][0], rtol=F64_RTOL)
        np.testing.assert_array_equal(aux["feasible"], outs[0][1]["feasible"])
        for key in ("key_pose_torque_nm", "key_pose_zmp_error_m"):
            np.testing.assert_allclose(aux[key], outs[0][1][key], rtol=F64_RTOL, atol=1e-12)
    rows = cost_layouts.measure(population=8, repeats=1)
    table = cost_layouts.markdown(rows, 8)
    assert len(rows) == 3 and all(r["gaits_per_s"] > 0 and r["fusions"] > 0 for r in rows)
    assert table.count("\n|") == 5


def test_methods_keep_float64_parameters_after_a_float32_call():
    """The methods cache the problem on the device; the cache keys on float64 being enabled.

    A float32-mode call first (float32 parameters cached), then float64: the
    method must give the unjitted float64 value, not one computed from
    float32-rounded masses and lengths (about 1e-6 off).
    """
    problem = PROBLEMS["variant"]
    x = _gaits(problem, 8, 11, 0.3)
    problem.population_cost(jnp.asarray(x, jnp.float32)).block_until_ready()
    problem.cost(jnp.asarray(x[0], jnp.float32)).block_until_ready()
    with jax.enable_x64(True):
        x64 = jnp.asarray(x, jnp.float64)
        want = np.array([gait_report(problem, g).cost for g in x64])
        np.testing.assert_allclose(problem.population_cost(x64), want, rtol=F64_RTOL)
        np.testing.assert_allclose(problem.cost(x64[0]), want[0], rtol=1e-14)
        assert problem.population_cost(jnp.asarray(x, jnp.float32)).dtype == jnp.float32
