"""The JAX gait cost agrees with the independent NumPy reference (tests/reference_numpy.py).

20 random in-bounds gaits (uniform in problem.lower .. problem.upper), float64:
the scalar cost and the per-sample torques, ZMP, support interval, contact
forces, violations and the impact map.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))

import edaq_jax.biped.reference_numpy as ref  # noqa: E402
from edaq_jax.biped.cost import CostWeights  # noqa: E402
from edaq_jax.biped.gait import GaitSpec  # noqa: E402
from edaq_jax.biped.model import BipedModel  # noqa: E402
from edaq_jax.biped.problem import GaitProblem  # noqa: E402

NUM_GAITS = 20
# Cost: both sides are float64 with different formulas (dense spline solve vs
# operator, Lagrangian closed form vs d'Alembert, lstsq vs normal equations);
# the brief's requirement.
COST_RTOL = 1e-9
# Per-sample arrays: relative to the array's largest magnitude, so entries near
# zero (torques, forces crossing zero) are compared at the same absolute level.
ARRAY_RTOL = 1e-9


def _weights_dict(w) -> dict:
    return {
        "w_f": float(w.w_f),
        "w_g": float(w.w_g),
        "penalty": {c: float(w.penalty(c)) for c in ref.CONSTRAINTS},
        "impact": float(w.impact),
    }


def _close(name, actual, expected, rtol=ARRAY_RTOL):
    actual = np.asarray(actual, dtype=np.float64)
    expected = np.asarray(expected, dtype=np.float64)
    assert actual.shape == expected.shape, (name, actual.shape, expected.shape)
    scale = max(float(np.max(np.abs(expected), initial=0.0)), 1e-12)
    np.testing.assert_allclose(actual, expected, rtol=0.0, atol=rtol * scale, err_msg=name)


@pytest.fixture(scope="module")
def gaits():
    problem = GaitProblem.paper()
    rng = np.random.default_rng(20060101)
    lo, hi = problem.lower, problem.upper
    return [rng.uniform(lo, hi) for _ in range(NUM_GAITS)]


def test_cost_agrees_with_numpy_reference(x64, gaits):
    problem = GaitProblem.paper()
    w = _weights_dict(problem.weights)
    for x in gaits:
        got = float(problem.cost(np.asarray(x, dtype=np.float64)))
        want = ref.reference_cost(x, problem.model, problem.gait, w)
        assert got == pytest.approx(want, rel=COST_RTOL), (x.tolist(), got, want)


def test_report_agrees_with_numpy_reference(x64, gaits):
    problem = GaitProblem.paper()
    for x in gaits:
        _compare_report(problem, x)


def test_variant_problem_agrees_with_numpy_reference(x64):
    """Asymmetric foot (plate centre off the sole point), T = 0.8 s, impact weighted,
    gaits near the middle of the bounds (smaller penalties, so the other terms matter)."""
    problem = GaitProblem.paper().replace(
        model=BipedModel.from_dict({"heel_length_m": 0.03, "toe_length_m": 0.08}),
        gait=GaitSpec.from_dict({"period_s": 0.8}),
        weights=CostWeights.from_dict({"impact": 0.7}),
    )
    rng = np.random.default_rng(7)
    mid = 0.5 * (problem.lower + problem.upper)
    w = _weights_dict(problem.weights)
    for _ in range(5):
        x = mid + 0.15 * (rng.uniform(problem.lower, problem.upper) - mid)
        got = float(problem.cost(np.asarray(x, dtype=np.float64)))
        want = ref.reference_cost(x, problem.model, problem.gait, w)
        assert got == pytest.approx(want, rel=COST_RTOL)
        _compare_report(problem, x)


def _compare_report(problem, x):
    w = _weights_dict(problem.weights)
    rep = problem.evaluate(np.asarray(x, dtype=np.float64))
    r = ref.reference_evaluate(x, problem.model, problem.gait, w)
    _close("q", rep.q, r["q"])
    _close("dq", rep.dq, r["dq"])
    _close("ddq", rep.ddq, r["ddq"])
    _close("theta", rep.theta, r["theta"])
    _close("link_pos", rep.link_pos, r["link_pos"])
    _close("swing_sole", rep.swing_sole, r["sole_w"])
    _close("swing_heel", rep.swing_heel, r["heel_w"])
    _close("swing_toe", rep.swing_toe, r["toe_w"])
    _close("tau", rep.tau, r["tau"])
    _close("zmp_x", rep.zmp_x, r["zmp_x"])
    _close("support_lo", rep.support_lo, r["support_lo"])
    _close("support_hi", rep.support_hi, r["support_hi"])
    assert np.asarray(rep.double_support).tolist() == r["double_support"].tolist()
    _close("front_wrench", rep.front_wrench, r["front_wrench"])
    _close("stance_force", np.asarray(rep.foot_force)[:, 0], r["rear_force"])
    _close("swing_force", np.asarray(rep.foot_force)[:, 1], r["front_force"])
    _close("stance_cop", np.asarray(rep.foot_cop_x)[:, 0], r["rear_cop"])
    ds = r["double_support"]
    _close("swing_cop_ds", np.asarray(rep.foot_cop_x)[ds, 1], r["front_cop"][ds])
    for c in ref.CONSTRAINTS:
        _close(f"violation {c}", rep.violations[c], r["violations"][c])
    _close("impact_impulse", rep.impact_impulse, r["impact_impulse"])
    _close("impact_dtheta_plus", rep.impact_dtheta_plus, r["impact_dtheta_plus"])
    assert float(rep.impact_energy_loss_j) == pytest.approx(r["impact_energy_loss"], rel=COST_RTOL)
    assert float(rep.zmp_term) == pytest.approx(r["zmp_term"], rel=COST_RTOL)
    assert float(rep.torque_term) == pytest.approx(r["torque_term"], rel=COST_RTOL)
    pen = sum(float(v) for v in rep.penalty_terms.values())
    assert pen == pytest.approx(r["penalty_term"], rel=COST_RTOL)
    for c in ref.CONSTRAINTS:
        assert float(rep.penalty_terms[c]) == pytest.approx(
            r["penalty_by_constraint"][c], rel=COST_RTOL, abs=1e-12
        ), c
    assert float(rep.impact_term) == pytest.approx(r["impact_term"], rel=COST_RTOL, abs=1e-15)
    assert float(rep.cost) == pytest.approx(r["total"], rel=COST_RTOL)
