"""CMA-ES and SNES: one generation against evosax's, convergence on quadratics,
the boundary penalty, the guards, any box, the run's checkpoints and the sweep.

The shared strategy suite (tests/test_strategies.py) runs both as well.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from edaq_jax import optimize, run, sweep
from edaq_jax.search.sweeps import optimize_sweep
from edaq_jax.strategies import CMAES, SNES, EDAQChain
from edaq_jax.strategies.cmaes import SIGMA_MAX, cma_constants
from edaq_jax.strategies.snes import snes_utilities

evosax = pytest.importorskip("evosax")
from evosax.algorithms import CMA_ES as EvosaxCMAES  # noqa: E402
from evosax.algorithms import SNES as EvosaxSNES  # noqa: E402
from evosax.algorithms.distribution_based.cma_es import eigen_decomposition  # noqa: E402

# float32 sums of N = 12 weighted samples and a 10 x 10 eigendecomposition:
# a few ulp of values near 1.
_FLOAT32_TOLERANCE = 2e-6
N, D = 12, 10


def _unit_box(d: int = D) -> tuple[np.ndarray, np.ndarray]:
    """The unit box as a (d, 1) chain: the strategy's u is then x itself."""
    return np.zeros((d, 1)), np.ones((d, 1))


# --------------------------------------------------------------------------- against evosax


def test_cma_constants_equal_evosax_defaults():
    for n, d in ((12, 10), (16, 18), (1024, 18)):
        k = cma_constants(n, d)
        ep = EvosaxCMAES(population_size=n, solution=jnp.zeros(d)).default_params
        np.testing.assert_allclose(k.weights, ep.weights, rtol=1e-5, atol=1e-7)
        for mine, theirs in (
            (k.mu_eff, ep.mu_eff),
            (k.c_sigma, ep.c_std),
            (k.d_sigma, ep.d_std),
            (k.c_c, ep.c_c),
            (k.c_1, ep.c_1),
            (k.c_mu, ep.c_mu),
            (k.chi_n, ep.chi_n),
        ):
            np.testing.assert_allclose(mine, float(theirs), rtol=1e-5)
        assert k.weights[: n // 2].sum() == pytest.approx(1.0)
        assert np.all(k.weights[n // 2 :] <= 0)


def test_one_cma_generation_equals_evosax():
    """From the same state (a full C, non-zero paths), samples and costs, the
    mean, step, both paths and C equal evosax 0.3.2's ``CMA_ES.tell``.

    evosax's h_sigma debiases with (1 - c_sigma)^(2 (counter + 2)), the
    tutorial with (1 - c_sigma)^(2 (g + 1)): our generation 5 is its counter 4.
    (evosax mixes bool and float arrays, so this runs under standard promotion;
    the shared suite runs our tell under strict promotion.)
    """
    s = CMAES.from_bounds(*_unit_box(), N)
    params = dataclasses.replace(s.default_params(), boundary_weight=jnp.float32(0.0))
    rng = np.random.default_rng(0)
    a = rng.normal(size=(D, D))
    cov, basis, eig_std = eigen_decomposition(jnp.asarray(a @ a.T / D + 0.5 * np.eye(D), "float32"))
    mean = jnp.asarray(rng.uniform(0.3, 0.7, D), jnp.float32)
    sigma = jnp.float32(0.2)
    path_sigma = jnp.asarray(0.3 * rng.normal(size=D), jnp.float32)
    path_c = jnp.asarray(0.1 * rng.normal(size=D), jnp.float32)
    y = jnp.asarray(rng.normal(size=(N, D)), jnp.float32) @ jnp.linalg.cholesky(cov).T
    u = mean + sigma * y
    fitness = jnp.asarray(rng.permutation(N), jnp.float32)

    state = dataclasses.replace(
        s.init(jax.random.key(0), params),
        mean=mean,
        sigma=sigma,
        path_sigma=path_sigma,
        path_c=path_c,
        cov=cov,
        eig_basis=basis,
        eig_std=eig_std,
        unit_population=u,
        generation=jnp.int32(5),
    )
    new, _ = jax.jit(s.tell)(jax.random.key(1), u.reshape(N, D, 1), fitness, state, params)

    es = EvosaxCMAES(population_size=N, solution=jnp.zeros(D))
    ep = es.default_params
    theirs = es.init(jax.random.key(0), mean, ep.replace(std_init=sigma)).replace(
        std=sigma, p_std=path_sigma, p_c=path_c, C=cov, B=basis, D=eig_std, generation_counter=4
    )
    theirs, _ = es.tell(jax.random.key(1), u, fitness, theirs, ep)
    for mine, ref, name in (
        (new.mean, theirs.mean, "mean"),
        (new.sigma, theirs.std, "sigma"),
        (new.path_sigma, theirs.p_std, "path_sigma"),
        (new.path_c, theirs.p_c, "path_c"),
        (new.cov, theirs.C, "cov"),
    ):
        np.testing.assert_allclose(mine, ref, atol=_FLOAT32_TOLERANCE, rtol=0, err_msg=name)
    assert float(new.sigma) != float(sigma)  # the step moved: the check is not vacuous


def test_one_snes_generation_equals_evosax():
    s = SNES.from_bounds(*_unit_box(), N)
    params = dataclasses.replace(s.default_params(), boundary_weight=jnp.float32(0.0))
    rng = np.random.default_rng(1)
    mean = jnp.asarray(rng.uniform(0.3, 0.7, D), jnp.float32)
    std = jnp.asarray(rng.uniform(0.05, 0.3, D), jnp.float32)
    u = mean + std * jnp.asarray(rng.normal(size=(N, D)), jnp.float32)
    fitness = jnp.asarray(rng.permutation(N), jnp.float32)
    state = dataclasses.replace(
        s.init(jax.random.key(0), params), mean=mean, std=std, unit_population=u
    )
    new, _ = jax.jit(s.tell)(jax.random.key(1), u.reshape(N, D, 1), fitness, state, params)

    es = EvosaxSNES(population_size=N, solution=jnp.zeros(D))
    ep = es.default_params
    np.testing.assert_allclose(snes_utilities(N), ep.weights, atol=1e-7)
    theirs = es.init(jax.random.key(0), mean, ep).replace(std=std)
    theirs, _ = es.tell(jax.random.key(1), u, fitness, theirs, ep)
    np.testing.assert_allclose(new.mean, theirs.mean, atol=_FLOAT32_TOLERANCE, rtol=0)
    np.testing.assert_allclose(new.std, theirs.std, atol=_FLOAT32_TOLERANCE, rtol=0)


# --------------------------------------------------------------------------- convergence

# A 10-D sphere and an ellipsoid (axis scales 10^(3 i / 9): condition 1e3 in
# the cost), optimum off-centre inside the box [-5, 5]^10.
_OPTIMUM = np.linspace(-1.0, 2.0, D)
_SCALES = 10.0 ** (3 * np.arange(D) / (D - 1))
_TARGET = 1e-8


def _quadratic(name: str):
    scales = jnp.asarray(np.ones(D) if name == "sphere" else _SCALES, jnp.float32)
    optimum = jnp.asarray(_OPTIMUM, jnp.float32)
    return lambda x: jnp.sum(scales * (x.reshape(x.shape[0], D) - optimum) ** 2, axis=-1)


@pytest.mark.parametrize("name", ["sphere", "ellipsoid"])
def test_cmaes_converges_like_evosax_on_a_quadratic(name):
    """Both reach 1e-8 on every seed; our median generation count is within
    20 % of evosax's (the same algorithm, so the same rate up to the draws)."""
    lower, upper = -5 * np.ones((D, 1)), 5 * np.ones((D, 1))
    s = CMAES.from_bounds(lower, upper, N)
    params = s.default_params()
    objective = _quadratic(name)
    width = jnp.asarray(upper - lower, jnp.float32).reshape(D)
    es = EvosaxCMAES(population_size=N, solution=jnp.zeros(D))
    ep = es.default_params.replace(std_init=jnp.float32(0.25))
    generations = 400

    @jax.jit
    def ours(key):
        return _count(
            lambda k, st: s.ask(k, st, params),
            lambda k, x, f, st: s.tell(k, x, f, st, params)[0],
            s.init(key, params),
            objective,
            key,
            generations,
        )

    @jax.jit
    def evosax_cma(key):
        to_x = lambda u: jnp.asarray(lower.reshape(D), jnp.float32) + width * u  # noqa: E731
        return _count(
            lambda k, st: (lambda u_st: (to_x(u_st[0]), u_st[1]))(es.ask(k, st, ep)),
            lambda k, x, f, st: es.tell(k, (x - lower.reshape(D)) / width, f, st, ep)[0],
            es.init(key, jnp.full((D,), 0.5, jnp.float32), ep),
            objective,
            key,
            generations,
        )

    keys = [jax.random.key(seed) for seed in range(3)]
    mine = [int(ours(k)) for k in keys]
    ref = [int(evosax_cma(k)) for k in keys]
    assert max(mine) < generations and max(ref) < generations, (mine, ref)
    assert np.median(mine) <= 1.2 * np.median(ref), (mine, ref)


def _count(ask, tell, state, objective, key, num_generations):
    """Jittable: the first generation (1-based) whose best is below _TARGET."""

    def body(state, key):
        k_ask, k_tell = jax.random.split(key)
        x, state = ask(k_ask, state)
        f = objective(x)
        return tell(k_tell, x, f, state), jnp.min(f)

    _, best = jax.lax.scan(body, state, jax.random.split(key, num_generations))
    below = best < _TARGET
    return jnp.where(jnp.any(below), jnp.argmax(below) + 1, num_generations)


# --------------------------------------------------------------------------- the box


def _run_box(strategy, params, objective, num_generations, seed=0):
    """(final state, largest step over the run) on a box objective, jitted.

    aux["violation"] is the objective itself: under feasibility-first
    selection every sample but the optimum is infeasible, and ranks by it.
    """

    @jax.jit
    def go(key):
        def body(state, key):
            k_ask, k_tell = jax.random.split(key)
            x, state = strategy.ask(k_ask, state, params)
            f = objective(x)
            state, _ = strategy.tell(k_tell, x, f, state, params, aux={"violation": f})
            step = state.sigma * jnp.max(state.eig_std) if hasattr(state, "sigma") else None
            step = jnp.max(state.std) if step is None else step
            return state, step

        state = strategy.init(key, params)
        return jax.lax.scan(body, state, jax.random.split(key, num_generations))

    state, steps = go(jax.random.key(seed))
    return state, float(np.max(np.asarray(steps)))


@pytest.mark.parametrize(
    ("cls", "handling"),
    [(CMAES, "penalty"), (SNES, "penalty"), (CMAES, "feasibility_first")],
)
def test_boundary_penalty_keeps_the_step_bounded_at_a_corner(cls, handling):
    """A linear cost whose minimum is the box's corner, population 128.

    With the default penalty the step shrinks onto the corner (below 1 box
    width all along) and the mean ends within 0.05 of it. For CMA-ES,
    clipping alone (w = 0) ties every sample beyond the corner and the step
    grows past 10 box widths within 100 generations (the divergence the
    penalty is for); SNES's steps do not grow so (docs/edaq.md). Under
    feasibility-first selection, with every sample infeasible, the penalty
    is added to the violation, so it still ranks the samples (without it
    the ranking is clipping alone's).
    """
    lower, upper = _unit_box(6)
    s = cls.from_bounds(lower, upper, 128, constraint_handling=handling)
    objective = lambda x: jnp.sum(x.reshape(x.shape[0], -1), axis=-1)  # noqa: E731
    default = s.default_params()
    state, bounded = _run_box(s, default, objective, 100)
    assert bounded < 1.0 and float(jnp.max(jnp.abs(state.mean))) < 0.05, (bounded, state.mean)
    assert float(state.best_cost) < 1e-3
    if cls is CMAES:
        clip_only = dataclasses.replace(
            default, boundary_weight=jnp.zeros_like(default.boundary_weight)
        )
        _, grown = _run_box(s, clip_only, objective, 100)
        assert grown > 10.0, grown


def test_the_guards_keep_the_model_when_nothing_is_finite():
    s = CMAES.from_bounds(*_unit_box(), N)
    params = s.default_params()
    state = s.init(jax.random.key(0), params)
    x, state = s.ask(jax.random.key(1), state, params)
    new, metrics = jax.jit(s.tell)(
        jax.random.key(2), x, jnp.full((N,), jnp.nan, jnp.float32), state, params
    )
    for field in ("mean", "sigma", "path_sigma", "path_c", "cov"):
        np.testing.assert_array_equal(getattr(new, field), getattr(state, field), err_msg=field)
    assert int(new.generation) == 1 and np.isinf(float(new.best_cost))
    # A huge init_std is held at SIGMA_MAX, and samples are still inside the box.
    big = dataclasses.replace(params, init_std=jnp.float32(1e30))
    state = s.init(jax.random.key(0), big)
    assert float(state.sigma) == pytest.approx(SIGMA_MAX)
    x, _ = s.ask(jax.random.key(1), state, big)
    assert np.all((np.asarray(x) >= 0) & (np.asarray(x) <= 1))


@pytest.mark.parametrize("cls", [CMAES, SNES])
def test_from_bounds_on_a_user_objective_in_evosax_order(cls):
    """As EDAQ.from_bounds' example (docs/edaq.md): any box, no aux."""
    target = jnp.linspace(-1.0, 1.0, 8).reshape(4, 2)

    def objective(x):  # (N, 4, 2) -> (N,)
        return jnp.sum((x - target) ** 2, axis=(1, 2))

    s = cls.from_bounds(-2 * np.ones((4, 2)), 2 * np.ones((4, 2)), 16)
    params = s.default_params()

    @jax.jit
    def generation(key, state):
        k_ask, k_tell = jax.random.split(key)
        x, state = s.ask(k_ask, state, params)
        return s.tell(k_tell, x, objective(x), state, params)

    state = s.init(jax.random.key(0), params)
    for key in jax.random.split(jax.random.key(1), 150):
        state, _ = generation(key, state)
    # A random point of the box costs about 14; both reach the optimum 0.
    assert float(state.best_cost) < 1e-4


# --------------------------------------------------------------------------- run and sweep

RUN_ARGS = ["--preset", "paper", "--generations", "6", "--checkpoint-every", "2"]
RUN_ARGS += ["--checkpoint-seconds", "0", "--quiet"]


_PARAMETERS = {
    "cmaes": {"init_std", "boundary_weight"},
    "snes": {"init_std", "boundary_weight"},
    "edaq_chain": {"mean_rate", "gamma", "w_f", "w_g", "init_std", "boundary_weight"},
}


@pytest.mark.parametrize("name", list(_PARAMETERS))
def test_run_resumes_from_a_checkpoint_bit_identically(name, tmp_path: Path):
    """The State pytree checkpoints: resuming from generation 4 gives the
    uninterrupted run's result (the peers and the continuous EDA_Q)."""
    ref = tmp_path / "reference"
    assert run.main([*RUN_ARGS, "--strategy", name, "--out", str(ref)]) == 0
    a = json.loads((ref / "result.json").read_text())
    assert a["strategy"] == name and set(a["parameters"]) == _PARAMETERS[name]
    out = tmp_path / "interrupted"
    shutil.copytree(ref, out)
    (out / "result.json").unlink()
    (out / "checkpoints" / "6" / "state").rename(out / "damaged-state")  # step 6 unusable
    assert run.main(["--resume", str(out), "--quiet"]) == 0
    b = json.loads((out / "result.json").read_text())
    assert b["resumed_from_generation"] == 4
    for key in ("best_cost", "best_key_poses_rad", "history", "first_generation"):
        assert a[key] == b[key], key


@pytest.mark.parametrize("cls", [CMAES, EDAQChain])
def test_sweep_lane_equals_single_run_on_the_gait(cls):
    """Every lane of a CMA-ES (or continuous EDA_Q) sweep over seeds and the
    boundary weight is the single run bitwise (CPU)."""
    problem = sweep.paper_problem()
    s = cls.from_problem(problem)
    result = optimize_sweep(
        s, problem, 3, {"boundary_weight": [0.0, 100.0]}, 3, devices=jax.devices()[:1]
    )
    base = s.default_params()
    for r in range(len(result)):
        w = jnp.asarray(result.table.values["boundary_weight"][r], dtype=base.boundary_weight.dtype)
        params = dataclasses.replace(base, boundary_weight=w)
        single = optimize(s, problem, jax.random.key(int(result.table.seeds[r])), params, 3)
        np.testing.assert_array_equal(result.best_cost[r], single.best_cost)
        np.testing.assert_array_equal(result.best_key_poses[r], single.best_key_poses)
        for metric, values in single.history.items():
            np.testing.assert_array_equal(result.history[metric][r], values, err_msg=metric)


def test_boundary_experiment_at_a_tiny_size():
    """experiments/cmaes_boundary.py's rows and table (docs/edaq.md quotes the full size)."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent.parent / "experiments"))
    import cmaes_boundary

    rows = cmaes_boundary.run_boundary(populations=(8,), num_generations=3, num_seeds=2)
    assert [(r["strategy"], r["boundary_weight"]) for r in rows] == [
        ("cmaes", 0.0),
        ("cmaes", 100.0),
        ("snes", 0.0),
        ("snes", 100.0),
    ]
    for r in rows:
        assert r["finite"] and 0 < r["max_step"] and r["final_step"] <= r["max_step"]
        assert 0.0 <= r["outside_share"] <= 1.0 and np.isfinite(r["best_cost"])
    table = cmaes_boundary.markdown(rows, 3, 2)
    assert table.count("\n| cmaes |") == 2 and table.count("\n| snes |") == 2
