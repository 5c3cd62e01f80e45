"""Gradient quality of the cost, and the basic guarantees of ``refine`` (float64).

Every cost term (ZMP, torque, each constraint penalty, the impact term with a
nonzero weight) is checked against central finite differences along random
directions. The cost is piecewise smooth (docs/differentiable.md lists its
kinks), and a central difference across a kink of abs / min is off by O(1);
so every direction is first checked to cross no kink: the signs of all the
kink arguments, read from the GaitReport, must agree at x + h d and x - h d.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import edaq_jax as e
from edaq_jax.biped import dynamics as dyn
from edaq_jax.biped.problem import gait_report
from edaq_jax.search.refine import refine

# Central-difference step (rad) and tolerance. With h = 1e-6 the float64
# round-off of the difference is ~ 1e3 ulp * |f| / h ~ 2e-7 |f| (the cost
# sums thousands of operations; measured below 1e-9 |f|); truncation is
# O(h^2) on smooth pieces and O(h) where a squared hinge switches (its second
# derivative jumps), ~ 1e-6 relative. Measured worst: 5e-9 (7e-8 with an earlier cost).
FD_STEP = 1e-6
FD_RTOL = 1e-6

TERM_NAMES = ("zmp_term", "torque_term", *(f"penalty_{c}" for c in e.CONSTRAINTS), "impact_term")

# A near-feasible gait (EDA_Q then refinement, rounded): most hinges sit at
# or near their switching points here, the hardest place for gradients.
GOOD_GAIT = np.array(
    [
        [-0.158742, 0.424519, 0.63026, -0.445844, 0.123407, 0.613457],
        [0.279386, 0.026371, -0.576147, 0.445555, 0.470521, -0.29197],
        [0.487523, 0.08226, -0.705586, 0.41587, 0.438702, -0.333462],
    ]
)


@functools.cache
def _problem() -> e.GaitProblem:
    # Nonzero impact weight so the impact term has a gradient to check.
    return e.GaitProblem.create(weights=e.CostWeights(impact=1.0))


def _terms(report: e.GaitReport) -> jax.Array:
    penalties = [report.penalty_terms[c] for c in e.CONSTRAINTS]
    return jnp.stack([report.zmp_term, report.torque_term, *penalties, report.impact_term])


def _kink_signature(problem: e.GaitProblem, report: e.GaitReport) -> jax.Array:
    """Signs of every argument at which the cost has a kink (docs/differentiable.md)."""
    m = problem.model
    la, lb = m.heel_length_m, m.toe_length_m
    front_fx = report.foot_force[:, :, 0]
    fz_total = report.foot_force[:, :, 1].sum(axis=1)
    floor = getattr(dyn, "ZMP_FORCE_FLOOR_FRACTION", 0.0) * m.total_mass_kg * m.gravity_m_s2
    parts = [
        report.zmp_x > report.zmp_desired_x,  # abs in f
        report.tau > 0,  # abs in g, and in TC
        report.swing_heel[:, 0] < -la,  # min in the support interval
        report.swing_toe[:, 0] > lb,  # max in the support interval
        report.swing_heel[:, 1] < report.swing_toe[:, 1],  # lowest point of the swing foot
        front_fx > 0,  # abs in the friction cone
        report.dq > 0,  # abs in VC
        report.zmp_margin_m > 0,  # ZC hinges
        fz_total > floor,  # the floor on the ZMP's denominator
    ]
    parts += [v > 0 for v in report.violations.values()]  # every hinge
    return jnp.concatenate([jnp.ravel(p) for p in parts])


def _boundary_samples(problem: e.GaitProblem) -> np.ndarray:
    """First sample, last single-support sample, heel strike (the impact), last sample."""
    ks = problem.gait.strike_sample
    return np.array([0, ks - 1, ks, problem.gait.num_samples - 1])


def _quantities(problem: e.GaitProblem, report: e.GaitReport) -> jax.Array:
    """The terms first, then the cost and the ZMP, torques and impact at the phase boundaries."""
    boundary = _boundary_samples(problem)
    return jnp.concatenate(
        [
            _terms(report),
            report.cost[None],
            report.zmp_x[boundary],
            jnp.ravel(report.tau[boundary]),
            report.impact_energy_loss_j[None],
            report.impact_impulse,
            report.impact_dtheta_plus,
        ]
    )


@functools.cache
def _compiled():
    """(forward: batch -> (terms, kink signature), jacobian: gait -> d quantities / d x).

    Cached: one pair of jitted functions for the whole module, so each
    compiles once per dtype instead of once per call. The Jacobian is forward
    mode (``jax.jacfwd``, 18 inputs): XLA compiles reverse mode of this cost
    several times more slowly (docs/performance.md). Reverse mode is checked
    against finite differences by ``test_grad_of_problem_cost_*`` here and in
    tests/test_physics.py, and against forward mode by
    ``test_forward_value_and_grad_equals_reverse_mode``.
    """
    problem = _problem()

    def probe(x):
        report = gait_report(problem, x)
        return _terms(report), _kink_signature(problem, report)

    forward = jax.jit(jax.vmap(probe))
    jacobian = jax.jit(jax.jacfwd(lambda x: _quantities(problem, gait_report(problem, x))))
    return forward, jacobian


def _terms_at(x: np.ndarray) -> np.ndarray:
    """The terms at one gait, through the batch-of-two program the differences use
    (a batch of one would be a compile of its own)."""
    forward, _ = _compiled()
    return np.asarray(forward(jnp.asarray(np.stack([x, x])))[0])[0]


def _random_gaits(rng: np.random.Generator, num: int) -> list[np.ndarray]:
    p = _problem()
    return [p.lower + (p.upper - p.lower) * rng.uniform(size=(3, 6)) for _ in range(num)]


def _clean_directions(x: np.ndarray, rng: np.random.Generator, num: int) -> list[np.ndarray]:
    """``num`` unit directions along which [x - h d, x + h d] crosses no kink."""
    forward, _ = _compiled()
    found = []
    for _ in range(50 * num):
        d = rng.normal(size=x.shape)
        d /= np.linalg.norm(d)
        _, sig = forward(jnp.asarray(np.stack([x + FD_STEP * d, x - FD_STEP * d])))
        sig = np.asarray(sig)
        if np.array_equal(sig[0], sig[1]):
            found.append(d)
            if len(found) == num:
                return found
    raise AssertionError(f"no kink-free direction found at {x.tolist()}")


def test_every_term_gradient_matches_central_differences(x64):
    forward, jacobian = _compiled()
    rng = np.random.default_rng(20060101)
    points = [GOOD_GAIT] + _random_gaits(rng, 4)
    for x in points:
        jac = np.asarray(jacobian(jnp.asarray(x)))[: len(TERM_NAMES)]  # forward mode
        assert jac.shape == (len(TERM_NAMES), 3, 6)
        value = _terms_at(x)
        for d in _clean_directions(x, rng, 3):
            f, _ = forward(jnp.asarray(np.stack([x + FD_STEP * d, x - FD_STEP * d])))
            f = np.asarray(f)
            fd = (f[0] - f[1]) / (2 * FD_STEP)
            ad = np.tensordot(jac, d, axes=2)
            scale = np.abs(ad) + np.abs(value) + 1e-12
            err = np.abs(fd - ad) / scale
            bad = [n for n, r in zip(TERM_NAMES, err, strict=True) if not r <= FD_RTOL]
            assert not bad, (
                f"terms {bad}: gradient vs FD rel. error {err.max():.2e} at {x.tolist()}"
            )


def test_every_term_has_a_nonzero_gradient_somewhere(x64):
    """Guards the check above against a term that is identically zero."""
    _, jacobian = _compiled()
    rng = np.random.default_rng(1)
    total = sum(
        np.abs(np.asarray(jacobian(jnp.asarray(x)))[: len(TERM_NAMES)])
        for x in _random_gaits(rng, 4)
    )
    per_term = total.reshape(len(TERM_NAMES), -1).sum(axis=1)
    assert np.all(per_term > 0), dict(zip(TERM_NAMES, per_term.tolist(), strict=True))


LOWER_BENT = "lower bounds with the knees at their upper limit"


def _special_gaits() -> dict[str, np.ndarray]:
    p = _problem()
    knees = np.array([1, 4])
    lower_bent = p.lower.copy()
    lower_bent[:, knees] = p.upper[:, knees]
    one_active = (p.lower + p.upper) / 2
    one_active[2, 0] = p.upper[2, 0]
    corner = np.where(np.indices((3, 6)).sum(axis=0) % 2 == 0, p.lower, p.upper)
    return {
        "mid-range": (p.lower + p.upper) / 2,
        "upper bounds (GC2 active at every key pose)": p.upper.copy(),
        LOWER_BENT: lower_bent,
        "alternating bounds": corner,
        "mid-range with one ankle on its limit at heel strike": one_active,
        "near-feasible (hinges near their switching points)": GOOD_GAIT,
    }


# Straight knees on both legs make the closed chain singular (the contact
# Jacobian loses rank): J M^-1 J^T of the impact map and A^T A of the
# double-support solve are singular there. The cost, every term and the
# ZMP and torques must keep finite gradients (the SPD solve floors its
# pivots); the impact impulse itself is undetermined along the straight
# leg at the zero pose, so its rows are not checked at these gaits.
SINGULAR_GAITS = ("zero pose (both legs straight and vertical)", "lower bounds (straight knees)")


def _check_finite_quantities(name: str, x: np.ndarray, rows: slice = slice(None)) -> None:
    _, jacobian = _compiled()
    g = np.asarray(jacobian(jnp.asarray(x)))[rows]
    bad = np.argwhere(~np.isfinite(g))
    assert bad.size == 0, f"{name}: non-finite gradient entries (quantity, pose, joint) {bad[:5]}"
    assert np.any(g[len(TERM_NAMES)] != 0.0), f"{name}: cost gradient is identically zero"


def test_gradients_finite_at_bounds_phase_boundaries_and_impact(x64):
    """Reverse-mode gradients of every term, the cost, the ZMP and torques at the
    phase boundaries (first sample, last single-support sample, heel strike, last
    double-support sample) and the impact quantities are finite at special gaits."""
    for name, x in _special_gaits().items():
        _check_finite_quantities(name, x)


@pytest.mark.parametrize("name", SINGULAR_GAITS)
def test_cost_gradients_finite_at_the_straight_knee_singularity(x64, name):
    x = np.zeros((3, 6)) if name.startswith("zero") else _problem().lower.copy()
    value = _terms_at(x)
    assert np.all(np.isfinite(value)), f"{name}: non-finite terms {value}"
    nb = len(_boundary_samples(_problem()))
    impact_energy_row = len(TERM_NAMES) + 1 + nb + 6 * nb  # after terms, cost, ZMP, torques
    _check_finite_quantities(name, x, slice(0, impact_energy_row + 1))


def test_grad_of_problem_cost_at_mid_range_default_dtype():
    """The documented one-liner, in the default float32, and the population form of it."""
    p = e.GaitProblem.paper()
    x = (p.lower + p.upper) / 2
    g = jax.grad(p.cost)(x)
    assert g.shape == (3, 6)
    assert bool(jnp.isfinite(g).all())
    # population_value_and_grad: one call for a batch, each row the gradient
    # of its own gait (float32, another fusion of the same sums: a few ulp).
    batch = jnp.asarray(np.stack([x, GOOD_GAIT, p.lower + 0.25 * (p.upper - p.lower)]), g.dtype)
    costs, grads = e.population_value_and_grad(p, batch)
    assert costs.shape == (3,) and grads.shape == (3, 3, 6) and grads.dtype == g.dtype
    np.testing.assert_allclose(costs, p.population_cost(batch), rtol=1e-5)
    np.testing.assert_allclose(grads[0], g, rtol=0, atol=1e-5 * float(jnp.abs(g).max()))
    with pytest.raises(ValueError, match="batch"):
        e.population_value_and_grad(p, x)


# refine ------------------------------------------------------------------

REFINE_STEPS = 30


@functools.cache
def _refined_batch():
    """One batched refine in float64 of three starts (computed once per process):
    two random gaits and the near-feasible gait.

    Starts sit away from kinks: at a kink the subgradient taken depends on
    rounding (e.g. a static gait, whose front-foot Fx is 0 up to rounding
    inside an active friction-cone hinge), and a batched and an unbatched
    run may then take different first steps.
    """
    rng = np.random.default_rng(7)
    starts = np.stack(_random_gaits(rng, 2) + [GOOD_GAIT])
    out = refine(_problem(), jnp.asarray(starts), steps=REFINE_STEPS)
    return starts, jax.tree_util.tree_map(np.asarray, out)


def test_refine_lowers_the_cost(x64):
    starts, out = _refined_batch()
    cost0 = np.asarray(_problem().population_cost(jnp.asarray(starts)))
    np.testing.assert_allclose(out.initial_cost, cost0, rtol=1e-12)
    # Strictly lower from the two poor starts; never worse from the polished
    # one (Adam's first steps move every coordinate by about the learning
    # rate, too far for a gait already at a penalty wall: best-so-far keeps it).
    # (Against refine's own initial cost: the population cost sums the same
    # terms in another order, equal to it only to round-off, checked above.)
    assert np.all(out.cost[:2] < out.initial_cost[:2]), (out.cost, out.initial_cost)
    assert out.cost[2] <= out.initial_cost[2]
    # The best so far never increases and ends at the returned cost.
    assert np.all(np.diff(out.history["best_cost"], axis=-1) <= 0.0)
    np.testing.assert_array_equal(out.history["best_cost"][:, -1], out.cost)


def test_refine_returns_the_best_seen_and_stays_within_bounds(x64):
    starts, out = _refined_batch()
    p = _problem()
    for arr in (out.key_poses, out.final_key_poses):
        assert np.all(arr >= p.lower) and np.all(arr <= p.upper)
    recomputed = np.asarray(p.population_cost(jnp.asarray(out.key_poses)))
    np.testing.assert_allclose(recomputed, out.cost, rtol=1e-12)
    np.testing.assert_array_equal(out.cost, out.history["cost"].min(axis=-1))


def test_vmapped_refine_equals_per_gait_refine(x64):
    starts, out = _refined_batch()
    p = _problem()
    for i, x in enumerate(starts):
        one = refine(p, jnp.asarray(x), steps=REFINE_STEPS)
        assert one.key_poses.shape == (3, 6) and one.cost.shape == ()
        assert one.history["cost"].shape == (REFINE_STEPS,)
        # Same arithmetic, batched or not: equal up to float64 reassociation.
        np.testing.assert_allclose(np.asarray(one.key_poses), out.key_poses[i], atol=1e-10)
        np.testing.assert_allclose(float(one.cost), out.cost[i], rtol=1e-9)


@pytest.mark.parametrize("bad", [0, -1, 2.5])
def test_refine_rejects_bad_steps(bad):
    p = e.GaitProblem.paper()
    with pytest.raises(ValueError, match="steps"):
        refine(p, (p.lower + p.upper) / 2, steps=bad)


def test_forward_value_and_grad_equals_reverse_mode():
    """forward_value_and_grad against reverse mode, and on the cost itself (float32).

    The transform is generic (one jax.jvp per element of the first argument,
    vmapped), so what can go wrong in it (the value computed once, aux,
    extra arguments, the order and reshape of the basis, the dtype) shows on
    any function of a (3, 6) argument whose every entry enters the value
    differently: checked against jax.value_and_grad on one.  Reverse mode of
    the cost itself compiles for about a minute (docs/performance.md) and
    adds nothing to that check (the cost's derivatives are checked against
    finite differences above).  On the cost: the value, the aux and the
    derivative along a random direction agree with jax.jvp's.
    """
    from edaq_jax.search.gradient import forward_value_and_grad

    problem = e.GaitProblem.paper()
    rng = np.random.default_rng(12)
    x = jnp.asarray(rng.uniform(problem.lower, problem.upper, (3, 6)), jnp.float32)
    mix = jnp.asarray(rng.normal(size=(18, 18)), jnp.float32)
    ramp = jnp.arange(1.0, 19.0, dtype=jnp.float32).reshape(3, 6)

    def coupled(y, scale):
        z = jnp.sin(mix @ y.ravel())  # every entry enters every z
        return jnp.sum(z * jnp.cos(y.ravel())) + scale * jnp.sum(ramp * y**3), jnp.sum(z**2)

    (value, aux), grad = jax.jit(forward_value_and_grad(coupled, has_aux=True))(x, 0.5)
    (value_r, aux_r), grad_r = jax.jit(jax.value_and_grad(coupled, has_aux=True))(x, 0.5)
    # float32, sums in another order: a few ulp of the largest entry.
    np.testing.assert_allclose(value, value_r, rtol=1e-6)
    np.testing.assert_allclose(aux, aux_r, rtol=1e-6)
    np.testing.assert_allclose(grad, grad_r, rtol=0, atol=1e-5 * float(jnp.abs(grad_r).max()))
    assert grad.shape == x.shape and grad.dtype == x.dtype

    def split(y, scale):
        r = gait_report(problem, y)
        return r.zmp_term + scale * r.torque_term, r.cost

    (value, aux), grad = jax.jit(forward_value_and_grad(split, has_aux=True))(x, 0.5)
    d = jnp.asarray(rng.normal(size=(3, 6)), jnp.float32)
    value_j, slope_j, aux_j = jax.jit(
        lambda y, t: jax.jvp(lambda z: split(z, 0.5), (y,), (t,), has_aux=True)
    )(x, d)
    np.testing.assert_allclose(value, value_j, rtol=1e-6)
    np.testing.assert_allclose(aux, aux_j, rtol=1e-6)
    # The 18-term dot product in float32: a few ulp of |grad| |d|.
    slope = float(jnp.vdot(grad, d))
    scale = float(jnp.linalg.norm(grad) * jnp.linalg.norm(d))
    assert abs(slope - float(slope_j)) <= 1e-5 * scale, (slope, float(slope_j), scale)
    assert grad.shape == x.shape and grad.dtype == x.dtype
    v, g = forward_value_and_grad(lambda y: jnp.sum(y**3))(x)
    np.testing.assert_allclose(g, 3 * x**2, rtol=1e-6)
    with pytest.raises(ValueError, match="scalar"):
        forward_value_and_grad(lambda y: y)(x)
