"""The dense feasibility check: constraints between samples, with a ZMP margin.

``problem.evaluate`` checks every constraint at the M = Ns x checks_per_sample
points t = m T / M of a step, plus ZM (ZMP margin), GND (feet above the
ground) and SOLE (front sole flat and still in double support); docs/model.md,
"Feasibility between samples".  Checked here against the independent NumPy
reference evaluated on the same fine grid, on a stored gait that passes at
20 samples and fails between them, and through the population cost that
``GaitSpec.dense_cost`` makes the search optimise.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import edaq_jax.biped.reference_numpy as ref
from edaq_jax.biped.cost import CONSTRAINTS, DENSE_CONSTRAINTS, dense_summary
from edaq_jax.biped.gait import GaitSpec
from edaq_jax.biped.problem import GaitProblem, gait_cost_and_aux

FIXTURE = json.loads(
    (Path(__file__).parent / "fixtures" / "dense_infeasible_gait.json").read_text()
)
# Best gait of UMDA 1024 x 200 + refine on the paper's 20-sample cost.
INFEASIBLE_BETWEEN_SAMPLES = np.array(FIXTURE["key_poses_rad"])

# float64 on both sides, different routes (row-form chain against the
# Lagrangian and a point recursion; operator spline against a dense
# polynomial solve): agreement to round-off of O(1) quantities.
REF_ATOL = 1e-10
# The cost: ~200-term sums of penalties up to O(1e6), summed in another order.
REF_RTOL = 1e-9

VARIANT = GaitProblem.paper().replace(
    gait=GaitSpec.from_dict(
        {
            "period_s": 0.8,
            "num_samples": 24,
            "key_pose_samples": [0, 14, 19],
            "checks_per_sample": 3,
            "zmp_margin_m": 0.005,
            "sole_tolerance_m": 0.004,
            "dense_cost": True,
        }
    )
)
PROBLEMS = {"dense": GaitProblem.dense(), "variant": VARIANT}


def _gaits(problem, n, seed, spread):
    rng = np.random.default_rng(seed)
    mid = 0.5 * (problem.lower + problem.upper)
    return mid + spread * (rng.uniform(problem.lower, problem.upper, size=(n, 3, 6)) - mid)


def _weights(problem) -> dict:
    w = problem.weights
    names = DENSE_CONSTRAINTS
    return {
        "w_f": float(w.w_f),
        "w_g": float(w.w_g),
        "penalty": {c: float(w.penalty(c)) for c in names},
        "impact": float(w.impact),
    }


@pytest.mark.parametrize("name", sorted(PROBLEMS))
def test_dense_check_agrees_with_numpy_reference_on_the_fine_grid(x64, name):
    problem = PROBLEMS[name]
    gait = problem.gait
    m = gait.check_points_per_step
    gaits = [INFEASIBLE_BETWEEN_SAMPLES, *_gaits(problem, 2, 7, 0.2)]
    for x in gaits:
        r = problem.evaluate(jnp.asarray(x))
        want = ref.reference_evaluate(x, problem.model, gait, _weights(problem), points_per_step=m)
        np.testing.assert_allclose(r.dense_times_s, want["t"], rtol=0, atol=1e-15)
        assert set(r.dense_violations) == set(want["violations"]) == set(DENSE_CONSTRAINTS)
        for c in DENSE_CONSTRAINTS:
            np.testing.assert_allclose(
                r.dense_violations[c], want["violations"][c], rtol=0, atol=REF_ATOL, err_msg=c
            )
        np.testing.assert_allclose(r.dense_zmp_x, want["zmp_x"], rtol=0, atol=REF_ATOL)
        lo, hi, zmp = want["support_lo"], want["support_hi"], want["zmp_x"]
        margin = np.minimum(zmp - lo, hi - zmp)
        np.testing.assert_allclose(r.dense_zmp_margin_m, margin, rtol=0, atol=REF_ATOL)
        heel_z, toe_z = want["heel_w"][:, 1], want["toe_w"][:, 1]
        ds = want["double_support"]
        strike = np.argmax(ds)
        low, high = np.minimum(heel_z, toe_z), np.maximum(heel_z, toe_z)
        slide = np.abs(want["sole_w"][:, 0] - want["sole_w"][strike, 0])
        s = dense_summary(r)
        assert s["check_points_per_step"] == m
        np.testing.assert_allclose(s["zmp_margin_min_m"], margin.min(), atol=REF_ATOL)
        np.testing.assert_allclose(s["foot_height_min_m"], low.min(), atol=REF_ATOL)
        np.testing.assert_allclose(s["front_sole_lift_m"], high[ds].max(), atol=REF_ATOL)
        np.testing.assert_allclose(s["front_sole_sink_m"], max(-low[ds].min(), 0.0), atol=REF_ATOL)
        np.testing.assert_allclose(s["front_sole_slide_m"], slide[ds].max(), atol=REF_ATOL)
        feasible = all(want["violations"][c].max() <= 0.0 for c in DENSE_CONSTRAINTS)
        assert s["feasible"] == bool(r.dense_feasible) == feasible
        # dense_cost: the cost is the mean over the check points.
        np.testing.assert_allclose(r.cost, want["total"], rtol=REF_RTOL)
        # Every sample is a check point: the dense grid holds the 20-sample check.
        per = gait.checks_per_sample
        for c in CONSTRAINTS:
            np.testing.assert_allclose(
                r.dense_violations[c][::per], r.violations[c], rtol=0, atol=REF_ATOL, err_msg=c
            )
        np.testing.assert_allclose(r.dense_zmp_x[::per], r.zmp_x, rtol=0, atol=REF_ATOL)


@pytest.mark.parametrize("enable_x64", [False, True])
def test_gait_feasible_at_the_samples_is_caught_between_them(enable_x64):
    """The stored UMDA + refine gait: feasible at 20 samples, infeasible on the dense grid."""
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", enable_x64)
    try:
        r = GaitProblem.paper().evaluate(jnp.asarray(INFEASIBLE_BETWEEN_SAMPLES))
        assert bool(r.feasible), {k: float(v) for k, v in r.max_violation.items()}
        assert not bool(r.dense_feasible)
        s = dense_summary(r)
        violated = {k for k, v in s["constraints"].items() if not v["satisfied"]}
        assert violated == {"ZM", "GND", "SOLE"}
        # What fails, in the words: the ZMP margin under 1 cm between
        # samples (at the samples it is 1.2 cm), the swing foot below the
        # ground, and the front sole lifting and sliding in double support.
        assert s["zmp_margin_min_m"] < 0.005 < 0.01 < float(np.min(r.zmp_margin_m))
        assert s["foot_height_min_m"] < -0.005
        assert s["front_sole_lift_m"] > 0.005 and s["front_sole_slide_m"] > 0.004
    finally:
        jax.config.update("jax_enable_x64", previous)


def test_zmp_margin_is_enforced(x64):
    """ZM is violated by exactly how far the worst margin falls short of the field."""
    base = GaitProblem.paper()
    x = jnp.asarray(INFEASIBLE_BETWEEN_SAMPLES)
    worst = float(base.evaluate(x).dense_zmp_margin_min_m)
    assert 0.0 < worst < base.gait.zmp_margin_m
    for margin in (0.0, worst - 1e-4, worst + 1e-4, 0.01, 0.02):
        gait = dataclasses.replace(base.gait, zmp_margin_m=margin)
        r = base.replace(gait=gait).evaluate(x)
        np.testing.assert_allclose(
            r.dense_max_violation["ZM"], max(margin - worst, 0.0), rtol=0, atol=1e-12
        )
        assert bool(r.dense_satisfied["ZM"]) == (margin <= worst)
    # Margin 0 is the plain support constraint ZC on the same grid.
    r = base.replace(gait=dataclasses.replace(base.gait, zmp_margin_m=0.0)).evaluate(x)
    np.testing.assert_allclose(r.dense_violations["ZM"], r.dense_violations["ZC"], atol=1e-15)


def test_dense_population_cost_equals_vmap_of_the_report(x64):
    """The optimised dense cost (the hot path) against the per-gait report, vmapped."""
    problem = GaitProblem.dense()
    x = jnp.asarray(np.concatenate([INFEASIBLE_BETWEEN_SAMPLES[None], _gaits(problem, 7, 3, 0.3)]))
    cost, aux = problem.population_cost_and_aux(x)
    want_cost, want_aux = jax.jit(jax.vmap(gait_cost_and_aux, in_axes=(None, 0)))(problem, x)
    np.testing.assert_allclose(cost, want_cost, rtol=1e-12)
    for key in ("key_pose_torque_nm", "key_pose_zmp_error_m"):
        np.testing.assert_allclose(aux[key], want_aux[key], rtol=0, atol=1e-9)
    # Feasibility-first's measure is taken on the dense grid too.
    np.testing.assert_allclose(aux["violation"], want_aux["violation"], rtol=1e-12)
    assert float(aux["violation"][0]) > 0.0
    np.testing.assert_array_equal(aux["feasible"], want_aux["feasible"])
    # The dense cost of the stored gait carries its between-sample violations:
    # far above its 20-sample cost.
    assert float(cost[0]) > 10.0 * FIXTURE["cost_20_samples"]


def test_paper_preset_keeps_the_20_sample_cost():
    """dense_cost is off in the paper preset: the cost is today's 20-sample one."""
    paper = GaitProblem.paper()
    assert paper.gait.dense_cost is False and GaitProblem.dense().gait.dense_cost is True
    cost = float(paper.cost(jnp.asarray(INFEASIBLE_BETWEEN_SAMPLES, jnp.float32)))
    # float32; the stored cost came from the refine path (another summation order).
    np.testing.assert_allclose(cost, FIXTURE["cost_20_samples"], rtol=1e-6)


@pytest.mark.parametrize(
    "field, value, allowed",
    [
        ("checks_per_sample", 0, "integer >= 1"),
        ("checks_per_sample", 2.5, "integer >= 1"),
        ("zmp_margin_m", -0.01, ">= 0"),
        ("zmp_margin_m", float("nan"), "finite"),
        ("sole_tolerance_m", 0.0, "> 0"),
        ("dense_cost", "yes", "true or false"),
    ],
)
def test_bad_dense_check_fields(field, value, allowed):
    for build in (lambda: GaitSpec(**{field: value}), lambda: GaitSpec.from_dict({field: value})):
        with pytest.raises(ValueError) as info:
            build()
        text = str(info.value)
        assert f"GaitSpec.{field}" in text and repr(value) in text and allowed in text, text


def test_dense_check_fields_from_a_model_file_table():
    gait = GaitSpec.from_dict({"checks_per_sample": 4, "dense_cost": True, "zmp_margin_m": 0.0})
    assert gait.check_points_per_step == 80 and gait.dense_cost and gait.zmp_margin_m == 0.0
    assert GaitSpec.paper().check_points_per_step == 200


@pytest.mark.slow
def test_dense_check_script_at_small_size(tmp_path):
    """experiments/dense_check.py: the throughput and the search, tiny sizes."""
    sys.path.insert(0, str(Path(__file__).parent.parent / "experiments"))
    import dense_check

    # main runs the throughput measurement itself (population 16, both costs):
    # checked from its JSON instead of a second run_throughput call.
    assert dense_check.main(
        ["--population-size", "16", "--num-elites", "4", "--generations", "2",
         "--refine-steps", "2", "--throughput-population", "16", "--out", str(tmp_path)]
    ) == 0  # fmt: skip
    result = json.loads((tmp_path / "dense_check.json").read_text())
    t = result["throughput"]
    assert t["population_size"] == 16 and t["check_points_per_step"] == 200
    assert t["paper_gaits_per_s"] > 0 and t["dense_gaits_per_s"] > 0
    s = result["search"]
    for name in ("paper", "dense"):
        assert set(s[name]["dense_check"]["constraints"]) == set(DENSE_CONSTRAINTS)
    # Each run optimised its own cost: the dense run's best cost is the
    # dense cost of its best gait.
    best = jnp.asarray(s["dense"]["best_key_poses_rad"], jnp.float32)
    np.testing.assert_allclose(
        float(GaitProblem.dense().cost(best)), s["dense"]["best_cost"], rtol=1e-5
    )
    assert "| dense, 200 check points |" in (tmp_path / "dense_check.md").read_text()
