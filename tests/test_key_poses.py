"""Gaits of K key poses (GaitSpec.key_pose_samples of any length >= 3).

The paper's space (K = 3, samples 0, 15, 17) keeps its events and numbers;
a K = 4 space evaluates through the same cost, the population pass, the
gradients and the polish's shapes; bad event indices are refused naming the
field, the value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from edaq_jax.biped.gait import GaitSpec, joint_trajectory, spline_eval
from edaq_jax.biped.problem import GaitProblem
from edaq_jax.search import gradient

FIXTURES = Path(__file__).parent / "fixtures"
# A mid-double-support key pose after the heel strike at sample 17.
MID_DS = {"key_pose_samples": [0, 15, 17, 18], "strike_key_pose": 2}
# float32 cost of one gait against the population pass: the two sum the same
# per-sample terms in another order (docs/performance.md), a few ulps of 0.3.
POPULATION_RTOL = 1e-5
# Central differences in float64 with step 1e-6 rad: truncation ~h^2 times the
# third derivative, rounding ~1e-16 / h; both under 1e-7 of the slope here.
FD_STEP = 1e-6
FD_RTOL = 1e-5
FD_ATOL = 1e-7


def _walking_gait() -> np.ndarray:
    data = json.loads((FIXTURES / "replay_gaits.json").read_text())
    return np.asarray(data["walks"]["key_poses_rad"], dtype=np.float64)


def _four_pose_problem() -> tuple[GaitProblem, np.ndarray]:
    """The K = 4 problem and the fixture gait's trajectory sampled at its key poses."""
    paper = GaitProblem.paper()
    gait = GaitSpec.from_dict(MID_DS)
    times = np.asarray(gait.key_pose_samples) / gait.num_samples * float(gait.period_s)
    return GaitProblem.create(gait=gait), spline_eval(_walking_gait(), paper.gait, times)


def test_the_paper_space_keeps_its_events_and_shape() -> None:
    gait = GaitSpec.paper()
    assert gait.key_pose_samples == (0, 15, 17) and gait.num_key_poses == 3
    assert (gait.apex_sample, gait.strike_sample) == (15, 17)
    assert (gait.apex_key_pose, gait.strike_key_pose) == (-1, -1)  # stored as given
    fields = {f.name: getattr(gait, f.name) for f in dataclasses.fields(gait)}
    assert GaitSpec.from_dict(fields) == gait
    problem = GaitProblem.paper()
    assert problem.key_poses_shape == (3, 6) and problem.lower.shape == (3, 6)


def test_event_defaults_follow_the_key_poses() -> None:
    """The strike defaults to the last key pose and the apex to the one before,
    also after dataclasses.replace of the samples alone."""
    mid_swing = dataclasses.replace(GaitSpec.paper(), key_pose_samples=(0, 8, 15, 17))
    assert (mid_swing.apex_sample, mid_swing.strike_sample) == (15, 17)
    mid_ds = GaitSpec.from_dict(MID_DS)
    assert (mid_ds.apex_sample, mid_ds.strike_sample) == (15, 17)
    assert mid_ds.double_support().sum() == 3  # samples 17, 18, 19


@pytest.mark.parametrize(
    ("fields", "fragments"),
    [
        ({"key_pose_samples": (0, 15)}, ("key_pose_samples = (0, 15)", "3 or more")),
        (
            {"key_pose_samples": (0, 15, 17, 18), "strike_key_pose": 1},
            ("strike_key_pose = 1", "an index in [2, 3]"),
        ),
        (
            {"key_pose_samples": (0, 15, 17), "strike_key_pose": 3},
            ("strike_key_pose = 3", "an index in [2, 2]"),
        ),
        (
            {"key_pose_samples": (0, 8, 15, 17), "apex_key_pose": 3},
            ("apex_key_pose = 3", "an index in [1, 2]", "strike_key_pose = 3"),
        ),
        ({"apex_key_pose": 0}, ("apex_key_pose = 0", "after the lift-off")),
    ],
)
def test_bad_key_poses_are_refused_naming_field_value_and_what_is_allowed(
    fields: dict, fragments: tuple[str, ...]
) -> None:
    for build in (lambda: GaitSpec(**fields), lambda: GaitSpec.from_dict(dict(fields))):
        with pytest.raises(ValueError) as info:
            build()
        for fragment in fragments:
            assert fragment in str(info.value), (fragment, str(info.value))


def test_an_event_index_must_be_an_integer() -> None:
    with pytest.raises(TypeError, match=r"GaitSpec.apex_key_pose = True: must be an integer"):
        GaitSpec(apex_key_pose=True)


def test_four_key_poses_evaluate_through_every_path() -> None:
    """The spline passes through all four key poses; one gait's report and cost and
    the population pass agree (the polish's K = 4 pass runs in the docs' commands)."""
    problem, kp = _four_pose_problem()
    assert problem.key_poses_shape == (4, 6) and problem.lower.shape == (4, 6)
    q, _, _ = joint_trajectory(jnp.asarray(kp), problem.gait)
    np.testing.assert_allclose(np.asarray(q)[list(problem.gait.key_pose_samples)], kp, atol=1e-6)
    x = jnp.asarray(kp, jnp.float32)
    report = problem.evaluate(x)
    assert np.isfinite(float(report.cost))
    batch = jnp.stack([x, x + 0.01])
    costs = np.asarray(problem.population_cost(batch))
    assert costs[0] == pytest.approx(float(report.cost), rel=POPULATION_RTOL)
    assert problem.cost(x + 0.01) == pytest.approx(costs[1], rel=POPULATION_RTOL)
    with pytest.raises(ValueError, match=r"expected \(4, 6\)"):
        problem.evaluate(_walking_gait())  # a K = 3 gait in a K = 4 space


def test_four_key_pose_gradients_match_finite_differences() -> None:
    """d cost / d key poses of the K = 4 problem in float64: the custom forward-mode
    rule (jax.grad) against central differences, and the fused population
    gradient against jax.grad."""
    problem, kp = _four_pose_problem()
    with jax.enable_x64(True):
        x = jnp.asarray(kp, jnp.float64)
        grad = np.asarray(jax.grad(problem.cost)(x))
        assert grad.shape == (4, 6) and np.all(np.isfinite(grad))
        for k, j in ((0, 0), (1, 2), (2, 4), (3, 1), (3, 5)):
            step = np.zeros((4, 6))
            step[k, j] = FD_STEP
            fd = (float(problem.cost(x + step)) - float(problem.cost(x - step))) / (2 * FD_STEP)
            assert fd == pytest.approx(grad[k, j], rel=FD_RTOL, abs=FD_ATOL), (k, j)
        _, fused = gradient.population_value_and_grad(problem, x[None])
        np.testing.assert_allclose(np.asarray(fused)[0], grad, rtol=FD_RTOL, atol=FD_ATOL)
