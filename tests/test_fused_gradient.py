"""The fused value-and-gradient of the population (``population_value_and_grad``, refine).

Its reverse pass runs from the per-sample cost back to the joint rows and
sums the rows' cotangents with the spline coefficients by hand, so every
entry of its gradient is checked against a central finite difference of
the fused population cost (float64), on the paper cost and on the dense
cost with a weighted impact (the branches the hand-written sums and the
impact term take), with and without refine's penalty scaling.

Compiles: the fused value-and-gradient (in blocks of 2, so that the blocked
layout and its padding are what is checked; without the impact branch for
the paper problem, whose impact weight is 0, as population_value_and_grad
and refine compile it) and the population cost, once per problem (two
problems).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_problem_gradients import _points  # tests/test_problem_gradients.py

import edaq_jax as e
from edaq_jax.biped.cost import DENSE_CONSTRAINTS
from edaq_jax.search.gradient import _fused_value_and_grad, impact_branch

# Central difference in radians.  Round-off of the two float64 costs is about
# 1e-14 |cost| / h = 1e-8 |cost|; truncation is O(h^2) on smooth pieces and
# O(h) |g| where a squared hinge switches inside the step, ~ 1e-6 |g|; the
# tolerance (relative to the largest entry of the gradient) covers both with
# a margin of 10.
FD_STEP = 1e-6
FD_RTOL = 1e-5
# Of tests/test_problem_gradients.py's gaits, the two that lie on no kink.
# The other two sit on kinks by construction, where the derivative is that
# of one piece (docs/differentiable.md) and a central difference averages
# the two pieces, so the two differ for every step (1e-4 to 1e-7 rad): at
# the mid-range gait all key poses are equal, so in double support the
# front foot lies on the stance foot (front heel x = -heel length and toe
# x = toe length to 3e-17, the support interval's min and max tie) and the
# swing sole is flat (heel z = toe z to 1e-16 at sample 12, a tie in GC1's
# min); at the knees-on-their-limit gait the knee trajectories sit on their
# upper limit (q - upper = 0 at samples, the GC2 hinge's kink).  Moved off
# the kinks (the mid-range gait by 1e-3 rad at random, the knees 1e-3 rad
# inside their limit), both match their central differences (checked here).
CHECKED_POINTS = ("near-feasible", "beyond the joint limits")


def _checked_points() -> dict[str, np.ndarray]:
    points = _points()
    checked = {k: points[k] for k in CHECKED_POINTS}
    rng = np.random.default_rng(7)
    checked["mid-range, moved off its kinks"] = points["mid-range"] + 1e-3 * rng.standard_normal(
        (3, 6)
    )
    knees = points["random, knees on their limit"].copy()
    knees[:, [1, 4]] -= 1e-3
    checked["knees 1e-3 rad inside their limit"] = knees
    return checked


PENALTY_FIELDS = tuple(name.lower() for name in DENSE_CONSTRAINTS)


def _problems() -> dict[str, e.GaitProblem]:
    # A 1.5 N m servo so that TC is active at some gaits (as test_problem_gradients).
    model = e.BipedModel(torque_limit_nm=1.5)
    return {
        "paper": e.GaitProblem.create(model=model),
        "dense, weighted impact": e.GaitProblem.create(
            model=model, gait=e.GaitSpec(dense_cost=True), weights=e.CostWeights(impact=1.0)
        ),
    }


@pytest.mark.parametrize("name", list(_problems()))
def test_fused_gradient_matches_central_differences(x64, name):
    problem = _problems()[name]
    points = _checked_points()
    # The checked points in blocks of 2: the blocked layout (three blocks
    # vmapped, the last padded) that populations larger than GRADIENT_BLOCK
    # take, with no compile more than a batch of 2.
    batch = np.stack(list(points.values()))  # (5, 3, 6)
    # The paper problem (impact weight 0) without the impact branch, as
    # population_value_and_grad and refine compile it; the weighted one with it.
    fused = jax.jit(
        functools.partial(_fused_value_and_grad, block=2, impact_branch=impact_branch(problem))
    )
    cost = jax.jit(lambda p, x: p.population_cost(x))
    steps = FD_STEP * np.eye(18).reshape(18, 1, 3, 6)
    shifted = np.concatenate([batch[None] + steps, batch[None] - steps])  # (36, 5, 3, 6)
    for scale in (1.0, 1e-2):
        weights = {k: getattr(problem.weights, k) * scale for k in PENALTY_FIELDS}
        scaled = problem.replace(weights=dataclasses.replace(problem.weights, **weights))
        objective, true_cost, grad = fused(problem, jnp.asarray(batch), scale)
        np.testing.assert_allclose(true_cost, problem.population_cost(batch), rtol=1e-12)
        np.testing.assert_allclose(objective, scaled.population_cost(batch), rtol=1e-12)
        values = np.asarray(cost(scaled, jnp.asarray(shifted.reshape(-1, 3, 6)))).reshape(36, -1)
        fd = ((values[:18] - values[18:]) / (2 * FD_STEP)).T.reshape(-1, 3, 6)
        for i, point in enumerate(points):
            g = np.asarray(grad[i])
            assert np.abs(g).max() > 0, f"{name}, {point}: zero gradient"
            np.testing.assert_allclose(
                g, fd[i], rtol=0, atol=FD_RTOL * np.abs(g).max(), err_msg=f"{name}, {point}"
            )


def test_impact_branch_is_left_out_only_for_a_concrete_zero_weight():
    paper = e.GaitProblem.paper()
    assert not impact_branch(paper)
    assert impact_branch(paper.replace(weights=e.CostWeights(impact=1.0)))
    seen = []
    jax.jit(lambda p: seen.append(impact_branch(p)) or 0.0)(paper)
    assert seen == [True]  # traced: the weight could be anything
