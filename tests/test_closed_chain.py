"""The closed-chain trajectory (GaitSpec.trajectory = "closed_chain", edaq_jax.closed_chain).

In double support the front sole is flat on the ground where it landed, by
construction; the rear foot starts flat at its foothold; q' and q'' are the
time derivatives of q; the trajectory is C2 and leg-swap periodic; the
fused gradient follows it; and the spline option reproduces the cost the
project computed before the option existed.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from edaq_jax.biped import cost as cost_module
from edaq_jax.biped.closed_chain import smoothstep
from edaq_jax.biped.gait import GaitSpec, joint_rows, trajectory_eval
from edaq_jax.biped.problem import GaitProblem
from edaq_jax.search import gradient

FIXTURES = os.path.join(os.path.dirname(__file__), "fixtures")
MODEL = GaitProblem.paper().model
CLOSED = dataclasses.replace(GaitSpec.paper(), trajectory="closed_chain")
STEP = float(CLOSED.step_length_m)
# Float32 rounding of a foot position computed along the 0.3 m chain from the
# stance sole (sin, cos and sums of 0.08 m links, each ~1e-8 m) stays far
# below the GND constraint's allowance for the same rounding
# (cost.GROUND_ROUNDING_M, 1 um); a held foot is within it.
HOLD_ATOL_F32_M = cost_module.GROUND_ROUNDING_M
# Float64: the same rounding at eps64 (~1e-16 per operation).
HOLD_ATOL_F64_M = 1e-12
# Central differences with h = 1e-7 s: truncation h^2 |q''''| / 6 (it shrinks
# 100-fold per decade of h; 2e-7 of the largest rate at this h on a gait whose
# late swing nears a straight knee, q'' ~ 1e5 rad/s^2) plus rounding
# eps |q'| / h ~ 1e-7 rad/s^2: 1e-5 of the largest rate leaves a margin.
FD_STEP_S = 1e-7
FD_RTOL = 1e-5


def _ik(dx: float, dz: float) -> tuple[float, float]:
    """Shank and thigh angles (law of cosines, flexed knee) for a hip at (dx, dz) from the ankle."""
    l3, l4 = float(MODEL.shank_length_m), float(MODEL.thigh_length_m)
    k = np.arccos((dx * dx + dz * dz - l3 * l3 - l4 * l4) / (2 * l3 * l4))
    shank = np.arctan2(dx, dz) + np.arctan2(l4 * np.sin(k), l3 + l4 * np.cos(k))
    return shank, shank - k


def _pose(hip_x, hip_z, torso, foot_x, foot_z, foot_pitch) -> np.ndarray:
    """Joint angles (6,) of the stance foot at 0, the other sole point at (foot_x, foot_z)."""
    l2 = float(MODEL.ankle_height_m)
    th1, th2 = _ik(hip_x, hip_z - l2)
    ax, az = foot_x + l2 * np.sin(foot_pitch), foot_z + l2 * np.cos(foot_pitch)
    th5, th4 = _ik(hip_x - ax, hip_z - az)
    return np.array([th1, th1 - th2, torso - th2, torso - th4, th5 - th4, th5 - foot_pitch])


def random_gaits(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3, 6) random key poses of crouched gaits whose hip stays within reach of both feet.

    Key pose 1 with the rear foot flat at -step, key pose 2 with the swing
    foot in the air, key pose 3 with the front foot flat at +step; hip
    height, hip position and torso pitch drawn at random.
    """
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        h = rng.uniform(0.12, 0.15)
        out.append(
            [
                _pose(rng.uniform(-0.09, -0.06), h, rng.uniform(-0.1, 0.1), -STEP, 0.0, 0.0),
                _pose(rng.uniform(0.0, 0.03), h, rng.uniform(-0.1, 0.1), 0.09, 0.035, 0.05),
                _pose(rng.uniform(0.06, 0.09), h, rng.uniform(-0.1, 0.1), STEP, 0.0, 0.0),
            ]
        )
    return np.asarray(out)


GAITS = random_gaits(4)


def test_front_sole_held_in_double_support_float32():
    """Dense grid, float32, a batch of random gaits: in double support the front
    heel and toe are at z = 0 (sole flat: pitch 0) and the sole point at +step
    (no slide); at t = 0 the rear foot is flat at -step; the dense report agrees."""
    x = jnp.asarray(np.transpose(GAITS, (1, 2, 0)), jnp.float32)
    t = cost_module.gait_terms(MODEL, CLOSED, x, with_impact=False, dense=True)
    marks = t.chain.marks
    ds = np.asarray(t.double_support).ravel()
    heel_z, toe_z = np.asarray(marks["swing_heel"][1]), np.asarray(marks["swing_toe"][1])
    sole_x = np.asarray(marks["swing_sole"][0])
    assert ds.sum() == 3 * CLOSED.checks_per_sample  # samples 17, 18, 19
    np.testing.assert_allclose(heel_z[ds], 0.0, atol=HOLD_ATOL_F32_M)
    np.testing.assert_allclose(toe_z[ds], 0.0, atol=HOLD_ATOL_F32_M)
    np.testing.assert_allclose(sole_x[ds], STEP, atol=HOLD_ATOL_F32_M)
    np.testing.assert_allclose(np.asarray(t.front_sole_slide)[ds], 0.0, atol=HOLD_ATOL_F32_M)
    np.testing.assert_allclose(heel_z[0], 0.0, atol=HOLD_ATOL_F32_M)
    np.testing.assert_allclose(toe_z[0], 0.0, atol=HOLD_ATOL_F32_M)
    np.testing.assert_allclose(sole_x[0], -STEP, atol=HOLD_ATOL_F32_M)
    # The spline, the same key poses: the hold is not the key poses' doing.
    s = cost_module.gait_terms(MODEL, GaitSpec.paper(), x, with_impact=False, dense=True)
    assert np.abs(np.asarray(s.chain.marks["swing_heel"][1])[ds]).max() > 1e-3


def test_held_feet_float64_and_numpy_path(x64):
    """Float64: the hold is exact to 1e-12 m, and the NumPy path of the replays
    (gait.trajectory_eval) gives the JAX rows."""
    for x in GAITS[:2]:
        t = cost_module.gait_terms(MODEL, CLOSED, jnp.asarray(x), with_impact=False, dense=True)
        ds = np.asarray(t.double_support)
        for name in ("swing_heel", "swing_toe"):
            np.testing.assert_allclose(
                np.asarray(t.chain.marks[name][1])[ds], 0.0, atol=HOLD_ATOL_F64_M
            )
        u = np.arange(CLOSED.check_points_per_step) / CLOSED.check_points_per_step
        ref = trajectory_eval(x, CLOSED, u * float(CLOSED.period_s), MODEL)
        for rows, r in zip((t.q, t.dq, t.ddq), ref, strict=True):
            got = np.stack([np.asarray(a) for a in rows], -1)
            np.testing.assert_allclose(got, r, rtol=0, atol=1e-9 * (1 + np.abs(r).max()))


def _away_from(ts: np.ndarray, breaks: list[float], gap: float) -> np.ndarray:
    return np.all(np.abs(ts[:, None] - np.asarray(breaks)[None]) > gap, axis=1)


def test_rates_are_time_derivatives():
    """q' and q'' against central differences of q and q' in t (NumPy float64),
    away from the instants where q''' jumps (spline knots, blend ends)."""
    period = float(CLOSED.period_s)
    blend = CLOSED.closed_chain_blend
    strike = CLOSED.strike_sample / CLOSED.num_samples
    apex = CLOSED.apex_sample / CLOSED.num_samples
    breaks = [0.0, blend, apex, strike - blend, strike, 1.0]
    ts = np.linspace(0.0, period, 4001)
    ts = ts[_away_from(ts / period, breaks, 1e-4)]
    h = FD_STEP_S
    for x in GAITS:
        q, dq, ddq = trajectory_eval(x, CLOSED, ts, MODEL)
        qp, dqp, _ = trajectory_eval(x, CLOSED, ts + h, MODEL)
        qm, dqm, _ = trajectory_eval(x, CLOSED, ts - h, MODEL)
        fd1, fd2 = (qp - qm) / (2 * h), (dqp - dqm) / (2 * h)
        assert np.abs(fd1 - dq).max() <= FD_RTOL * np.abs(dq).max()
        assert np.abs(fd2 - ddq).max() <= FD_RTOL * np.abs(ddq).max()


def test_c2_at_the_phase_boundaries_and_leg_swap_periodic():
    """q, q', q'' continuous where the blends start and end and at heel strike;
    q(T-) = S q(0) with its rates (the next step starts where this one ends)."""
    period = float(CLOSED.period_s)
    blend = CLOSED.closed_chain_blend
    strike = CLOSED.strike_sample / CLOSED.num_samples
    eps = 1e-9
    for x in GAITS:
        scale = [np.abs(a).max() for a in trajectory_eval(x, CLOSED, np.linspace(0, 1, 401), MODEL)]
        for u in (blend, strike - blend, strike):
            left = trajectory_eval(x, CLOSED, [(u - eps) * period], MODEL)
            right = trajectory_eval(x, CLOSED, [u * period], MODEL)
            for a, b, s in zip(left, right, scale, strict=True):
                # A jump would be O(scale); a C2 function moves O(eps x next rate).
                assert np.abs(a - b).max() <= 1e-5 * s
        end = trajectory_eval(x, CLOSED, [period * (1 - eps)], MODEL)
        start = trajectory_eval(x, CLOSED, [0.0], MODEL)
        for a, b, s in zip(end, start, scale, strict=True):
            assert np.abs(a[0] - b[0][::-1]).max() <= 1e-5 * s


def test_soft_landing_no_impact(x64):
    """The front foot arrives with zero velocity: the impact map removes no energy.

    In float64: the loss is a difference of two kinetic energies of about
    0.28 J, so float32 rounding alone (a few ulps, 1e-7 J) would be above
    the bound; float64's is about 1e-16 J.
    """
    imp = cost_module.strike_impact(MODEL, CLOSED, jnp.asarray(GAITS[0], jnp.float64))
    spline = cost_module.strike_impact(MODEL, GaitSpec.paper(), jnp.asarray(GAITS[0], jnp.float64))
    assert float(spline.energy_loss_j) > 1e-3
    assert abs(float(imp.energy_loss_j)) <= 1e-9


def test_fused_gradient_follows_the_closed_chain():
    """The refinement's fused gradient (pullback through the closed chain) equals
    jax.grad of the per-gait cost."""
    problem = GaitProblem.paper().replace(gait=CLOSED)
    x = jnp.asarray(GAITS[:2], jnp.float32)
    _, cost, grad = gradient._fused_value_and_grad(problem, x)

    def one(y):
        return cost_module.evaluate_gait(problem.model, problem.gait, problem.weights, y).cost

    for i in range(2):
        ref = jax.grad(one)(x[i])
        np.testing.assert_allclose(float(cost[i]), float(one(x[i])), rtol=1e-5)
        np.testing.assert_allclose(
            np.asarray(grad[i]), np.asarray(ref), rtol=1e-3, atol=1e-3 * np.abs(ref).max()
        )


# Computed with the project before GaitSpec.trajectory existed (main at
# 8717f13, float32, CPU) for the two fixture gaits of tests/fixtures/replay_gaits.json.
BEFORE_POPULATION_COST = (float.fromhex("0x1.1169a2p-3"), float.fromhex("0x1.f1bd3ap+10"))
BEFORE_EVALUATE_COST = float.fromhex("0x1.1169ap-3")
BEFORE_DENSE_SOLE = float.fromhex("0x1.3acc0ep-7")
_FLOAT32_COST_RTOL = 1e-6
_FLOAT32_POSITION_ATOL_M = 1e-7


def test_spline_option_reproduces_the_cost_before_it():
    """trajectory = "spline" (the paper preset's) gives the numbers the project
    gave before the option, to float32 rounding (bit for bit on the CPU that
    recorded them; other CPUs and devices round the fused programs differently)."""
    gaits = json.loads(Path(FIXTURES, "replay_gaits.json").read_text())
    x = np.stack([np.asarray(gaits[k]["key_poses_rad"]) for k in ("walks", "falls")])
    problem = GaitProblem.paper()
    assert problem.gait.trajectory == "spline"
    costs, _ = problem.population_cost_and_aux(jnp.asarray(x, jnp.float32))
    report = problem.evaluate(jnp.asarray(x[0], jnp.float32))
    got = (
        *np.asarray(costs).tolist(),
        float(report.cost),
        float(report.dense_max_violation["SOLE"]),
    )
    want = (*BEFORE_POPULATION_COST, BEFORE_EVALUATE_COST, BEFORE_DENSE_SOLE)
    # The constants were recorded on one CPU; another CPU's kernels (FMA,
    # vector width) round the float32 programs differently.  The costs sit
    # 1.2e-7 to 4.2e-7 (relative) from their float64 values: 1e-6 is about 8
    # float32 ulps.  SOLE is a 9.6 mm foot position along a 0.3 m chain,
    # 1.9e-6 relative from float64: 1e-7 m is float32 rounding of that chain.
    np.testing.assert_allclose(got[:3], want[:3], rtol=_FLOAT32_COST_RTOL, atol=0)
    np.testing.assert_allclose(got[3], want[3], rtol=0, atol=_FLOAT32_POSITION_ATOL_M)


def test_smoothstep_ends():
    b, b1, b2 = smoothstep(np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(b, [0.0, 0.5, 1.0])
    np.testing.assert_allclose(b1[[0, 2]], 0.0)
    np.testing.assert_allclose(b2[[0, 2]], 0.0)


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"trajectory": "ik"}, "trajectory"),
        ({"trajectory": 1}, "trajectory"),
        ({"trajectory": "closed_chain", "closed_chain_blend": 0.0}, "closed_chain_blend"),
        ({"trajectory": "closed_chain", "closed_chain_blend": 0.5}, "closed_chain_blend"),
        ({"closed_chain_blend": True}, "closed_chain_blend"),
    ],
)
def test_bad_fields_refused(changes, field):
    with pytest.raises(ValueError, match=rf"GaitSpec\.{field} = "):
        GaitSpec.from_dict(changes)


def test_closed_chain_needs_the_robot():
    with pytest.raises(ValueError, match="needs the robot"):
        joint_rows(jnp.asarray(GAITS[0], jnp.float32), CLOSED)
    with pytest.raises(ValueError, match="needs the robot"):
        trajectory_eval(GAITS[0], CLOSED, [0.1])


def test_servo_table_plays_the_closed_chain():
    """The servo table (trajectory.csv) and the replay's targets follow the closed
    chain, not the spline; without the robot the table is refused."""
    from edaq_jax.biped.planned import spline_derivatives
    from edaq_jax.io import export

    with pytest.raises(ValueError, match="needs the robot"):
        export.servo_trajectory(GAITS[0], CLOSED, 100.0)
    times, table = export.servo_trajectory(GAITS[0], CLOSED, 100.0, num_steps=1, model=MODEL)
    q = trajectory_eval(GAITS[0], CLOSED, times, MODEL)[0]
    spline = trajectory_eval(GAITS[0], GaitSpec.paper(), times)[0]
    # Step 0 stands on the right leg: columns left hip, knee, ankle = swing
    # hip, knee, ankle (JOINT_NAMES 3, 4, 5).
    np.testing.assert_allclose(table[:, :3], np.degrees(q[:, 3:]), atol=1e-9)
    assert np.abs(table[:, :3] - np.degrees(spline[:, 3:])).max() > 1.0
    planned = spline_derivatives(GAITS[0], CLOSED, times, MODEL)
    np.testing.assert_allclose(planned[0], q, atol=0)
