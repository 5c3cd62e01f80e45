"""Gradients with respect to the robot, the gait timing and the weights (float64).

``GaitProblem`` is a pytree whose leaves are every float field of
BipedModel, GaitSpec and CostWeights, so ``jax.grad(lambda q: q.cost(x))(p)``
differentiates the cost with respect to all of them at once. Each field's
derivative is checked against a central finite difference of that field
alone, at gaits chosen so that every field the cost reads has a
nonzero derivative at one of them (so no field passes by being zero on both
sides). The list of non-differentiable fields is docs/differentiable.md's.

Compiles: one reverse-mode gradient of the cost with respect to the problem
and the gait together (float64; the field check reads the first, the
Hessian-vector check the second, so the two tests share one compile), and
one cost and kink signature vmapped over a batch of (problem, gait) pairs,
which evaluates every finite difference of one gait in one call (a batch of
perturbed problems) and the kink check of the Hessian-vector directions (the
same program on a batch of gaits, padded to its size: a program of its own
compiled in 17 s at load 5).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from test_gradients import GOOD_GAIT, _kink_signature  # tests/test_gradients.py

import edaq_jax as e
from edaq_jax.biped.problem import gait_report

# Relative central-difference step: h = FD_REL_STEP * max(|field|, FD_ABS_FLOOR).
# Round-off of the difference is ~ 1e3 ulp |f| / h ~ 2e-7 |f| / (h / |field|);
# truncation is O(h^2) on the smooth pieces and O(h) where a squared hinge
# switches, ~ 1e-6 relative; the tolerance covers both with a margin of 10.
FD_REL_STEP = 1e-6
FD_ABS_FLOOR = 1e-2
FD_RTOL = 1e-5
# Round-off of the two float64 costs, relative to |cost| (about 50 ulp):
# the difference quotient carries an absolute error up to ROUNDOFF |cost| / h.
ROUNDOFF = 1e-14

# Fields this cost does not read: their derivative is exactly zero
# (docs/differentiable.md). The hip width is out of the sagittal plane; the
# ZMP margin, the sole tolerance, the torso pitch limit and the weights of the
# dense check's ZM, GND, SOLE and TP are read only by the dense check, which is the cost only with
# GaitSpec(dense_cost=True).
UNUSED_FIELDS = (
    "model.hip_width_m",
    "gait.zmp_margin_m",
    "gait.sole_tolerance_m",
    "gait.torso_pitch_limit_rad",
    "weights.zm",
    "weights.gnd",
    "weights.sole",
    "weights.tp",
)


def _problem() -> e.GaitProblem:
    # Nonzero impact weight so that the impact weight and the impact map's
    # dependence on the robot are exercised too; a 1.5 N m servo (half the
    # paper's) so that the torque limit is exceeded at the last two gaits
    # (their peak torques are 1.9 and 2.9 N m).
    return e.GaitProblem.create(
        model=e.BipedModel(torque_limit_nm=1.5), weights=e.CostWeights(impact=1.0)
    )


def _points() -> dict[str, np.ndarray]:
    p = _problem()
    rng = np.random.default_rng(15)
    fast = p.lower + (p.upper - p.lower) * rng.uniform(size=(3, 6))
    fast[:, [1, 4]] = p.upper[:, [1, 4]]  # knees on their upper limit: GC2 and VC active
    # Beyond the limits (the cost is defined there; refine clips to them):
    # both ankle, knee and hip limits violated, so GC2 reads every limit.
    beyond = (p.lower + p.upper) / 2
    beyond[:, 0] = p.lower[:, 0] - 0.1
    beyond[:, 1] = p.lower[:, 1] - 0.1
    beyond[:, 4] = p.upper[:, 4] + 0.1
    beyond[:, 3] = p.upper[:, 3] + 0.1
    return {
        "near-feasible": GOOD_GAIT,
        "mid-range": (p.lower + p.upper) / 2,
        "random, knees on their limit": fast,
        "beyond the joint limits": beyond,
    }


def _field_names(problem: e.GaitProblem) -> list[str]:
    paths = jax.tree_util.tree_flatten_with_path(problem)[0]
    return [jax.tree_util.keystr(path, simple=True, separator=".") for path, _ in paths]


@functools.cache
def _compiled():
    def probe(problem, x):
        report = gait_report(problem, x)
        return report.cost, _kink_signature(problem, report)

    # With respect to the problem and the key poses in one program.
    grad = jax.jit(jax.grad(lambda q, x: q.cost(x), argnums=(0, 1)))
    batch_probe = jax.jit(jax.vmap(probe))
    return grad, batch_probe


def _batch_size(problem: e.GaitProblem) -> int:
    """Rows of every ``batch_probe`` call: one field up and down per row pair."""
    return 2 * len(jax.tree_util.tree_leaves(problem))


def _probe_gaits(problem: e.GaitProblem, gaits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(cost, kink signature) of each of ``gaits`` (G, 3, 6) on ``problem``, through
    the field check's program: the gaits padded to its batch by repeating the last."""
    _, batch_probe = _compiled()
    rows = _batch_size(problem)
    padded = np.concatenate([gaits, np.repeat(gaits[-1:], rows - len(gaits), axis=0)])
    problems = jax.tree_util.tree_map(lambda v: jnp.asarray(np.full(rows, float(v))), problem)
    cost, sig = batch_probe(problems, jnp.asarray(padded))
    return np.asarray(cost)[: len(gaits)], np.asarray(sig)[: len(gaits)]


def _perturbed(problem: e.GaitProblem, steps: np.ndarray) -> e.GaitProblem:
    """(2 F) problems: field i moved by +steps[i] (row 2 i) and -steps[i] (row 2 i + 1)."""
    leaves, treedef = jax.tree_util.tree_flatten(problem)
    base = np.array([float(v) for v in leaves])
    rows = np.repeat(base[None], 2 * base.size, axis=0)
    idx = np.arange(base.size)
    rows[2 * idx, idx] += steps
    rows[2 * idx + 1, idx] -= steps
    return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(c) for c in rows.T])


def test_grad_with_respect_to_every_problem_field_matches_central_differences(x64):
    problem = _problem()
    grad, batch_probe = _compiled()
    names = _field_names(problem)
    base = np.array([float(v) for v in jax.tree_util.tree_leaves(problem)])
    steps = FD_REL_STEP * np.maximum(np.abs(base), FD_ABS_FLOOR)
    moved = _perturbed(problem, steps)
    nonzero = set()
    checked = {n: 0 for n in names}
    for point, x in _points().items():
        x = jnp.asarray(x)
        g, _ = grad(problem, x)
        assert type(g) is e.GaitProblem
        ad = np.array([float(v) for v in jax.tree_util.tree_leaves(g)])
        assert np.all(np.isfinite(ad)), point
        rows = jnp.broadcast_to(x, (_batch_size(problem), *x.shape))
        cost, sig = (np.asarray(a) for a in batch_probe(moved, rows))
        fd = (cost[0::2] - cost[1::2]) / (2 * steps)
        value = float(problem.cost(x))
        for i, name in enumerate(names):
            if not np.array_equal(sig[2 * i], sig[2 * i + 1]):
                continue  # the difference crosses a kink of the cost: not comparable
            checked[name] += 1
            allowed = FD_RTOL * abs(ad[i]) + ROUNDOFF * abs(value) / steps[i]
            assert abs(fd[i] - ad[i]) <= allowed, (
                f"{name} at the {point} gait: grad {ad[i]:.9g}, central difference "
                f"{fd[i]:.9g} (allowed difference {allowed:.2e})"
            )
            if ad[i] != 0.0:
                nonzero.add(name)
    assert all(checked.values()), f"fields never checked (a kink at every point): {checked}"
    for name in UNUSED_FIELDS:
        assert name not in nonzero
    missing = sorted(set(names) - nonzero - set(UNUSED_FIELDS))
    assert not missing, f"fields with a zero derivative at every point: {missing}"


# Hessian-vector products ---------------------------------------------------

# Central difference of the gradient along v: truncation O(h^2) ~ 1e-12 on a
# twice-differentiable piece, round-off ~ 1e-13 |g| / h; the tolerance is
# relative to the largest entry of H v with a margin for the gradient's own
# float64 rounding (about 1e-9 |g|, tests/test_gradients.py).
HVP_STEP = 1e-5
HVP_RTOL = 1e-5


def test_hessian_vector_product_matches_differences_of_the_gradient(x64):
    from edaq_jax.search.gradient import hessian_vector_product

    problem = _problem()
    grad, _ = _compiled()  # the field test's program: its second output is d cost / d x

    def grad_x(q, y):
        return grad(q, jnp.asarray(y))[1]

    rng = np.random.default_rng(16)
    x = _points()["near-feasible"]
    compared = 0
    for _ in range(4):
        v = rng.normal(size=(3, 6))
        v /= np.linalg.norm(v)
        plus, minus = x + HVP_STEP * v, x - HVP_STEP * v
        _, sig = _probe_gaits(problem, np.stack([plus, x, minus]))
        if not (np.array_equal(sig[0], sig[1]) and np.array_equal(sig[1], sig[2])):
            continue  # a kink of the cost (or of its derivative) inside the difference
        hv = np.asarray(hessian_vector_product(problem, jnp.asarray(x), jnp.asarray(v)))
        fd = (np.asarray(grad_x(problem, plus)) - np.asarray(grad_x(problem, minus))) / (
            2 * HVP_STEP
        )
        assert hv.shape == (3, 6)
        scale = np.abs(hv).max()
        assert scale > 0
        np.testing.assert_allclose(hv, fd, rtol=0, atol=HVP_RTOL * scale)
        compared += 1
    assert compared >= 2, "fewer than two kink-free directions"


# An energy loss of at least 1 mJ is a real impact (the three gaits with one
# lose 11 to 104 mJ); below 1e-12 J it is float64 rounding of a landing at
# rest (the paper robot's energies are of order 1 J, so 1e-12 is about 1e4
# float64 ulps).
_REAL_IMPACT_J = 1e-3
_NO_IMPACT_J = 1e-12


def test_hessian_vector_product_leaves_out_a_zero_weighted_impact(x64, monkeypatch):
    """At impact weight 0 the HVP differentiates the cost without the impact term.

    Its value function equals the cost there (to float64 rounding), and the HVP equals the
    one through the impact branch (the previous test's program, run on the
    same problem with its weight set to 0) to float64 rounding: the impact
    adds 0 times its second derivatives.  Tolerance 1e-12 of the largest
    entry: two orders of summation of the same terms.
    """
    from edaq_jax.biped.problem import _cost_without_impact, _on_device
    from edaq_jax.search import gradient
    from edaq_jax.search.gradient import _hvp_jit, hessian_vector_product, impact_branch

    branches = []

    def spy(*args, impact_branch):
        branches.append(impact_branch)
        return _hvp_jit(*args, impact_branch=impact_branch)

    monkeypatch.setattr(gradient, "_hvp_jit", spy)

    weighted = _problem()
    problem = dataclasses.replace(
        weighted, weights=dataclasses.replace(weighted.weights, impact=0.0)
    )
    assert impact_branch(weighted) and not impact_branch(problem)
    value = jax.jit(_cost_without_impact)
    for point, x in _points().items():
        x = jnp.asarray(x)
        loss = float(gait_report(problem, x).impact_energy_loss_j)
        if point == "mid-range":
            # The symmetric mid-range gait lands its swing foot at rest: the
            # loss is 0 physically and a rounding error in float64 (0.0 or
            # about 3e-34 J, sign and size depending on the CPU's kernels).
            assert abs(loss) < _NO_IMPACT_J, (point, loss)
        else:
            # A real impact (0.011 to 0.10 J at these gaits), weighted 0.
            assert loss > _REAL_IMPACT_J, (point, loss)
        # Two compiled programs over the same per-sample terms (the impact
        # adds exactly 0 to one of them): equal to float64 rounding, since XLA
        # may fuse the two differently on another CPU.
        np.testing.assert_allclose(value(problem, x), problem.cost(x), rtol=1e-14, err_msg=point)
    rng = np.random.default_rng(17)
    x = jnp.asarray(_points()["random, knees on their limit"])
    for _ in range(2):
        v = jnp.asarray(rng.normal(size=(3, 6)))
        without = np.asarray(hessian_vector_product(problem, x, v))
        through = np.asarray(_hvp_jit(_on_device(problem), x, v, impact_branch=True))
        scale = np.abs(through).max()
        assert scale > 0
        np.testing.assert_allclose(without, through, rtol=0, atol=1e-12 * scale)
    assert branches == [False, False]  # hessian_vector_product took the impact-free program
