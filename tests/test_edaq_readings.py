"""Every EDA_Q reading: valid tables under any values, a loop-by-loop NumPy
transcription of its ``tell``, the generic reward protocol, and a fixed-seed
statistical check that the default reading beats UMDA on a chain problem."""

from __future__ import annotations

import sys
from pathlib import Path

import hypothesis.extra.numpy as hnp
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings

import edaq_jax as e
from edaq_jax.strategies.base import conditional_entropy, rank_normalize
from edaq_jax.strategies.edaq import DEFAULT_VARIANT, READINGS, EDAQReading, propagate_marginals
from edaq_jax.strategies.synthetic import SYNTHETIC_PROBLEMS, SyntheticProblem, grid_optimum

sys.path.insert(0, str(Path(__file__).parent))
from toy_problem import ToyProblem  # noqa: E402

PROBLEM = ToyProblem()
EVALUATE = jax.jit(PROBLEM.population_cost_and_aux)
N, NB, ND = 16, 4, 20
# float32 tables against a float64 loop: a few roundings per update.
_REFERENCE_TOLERANCE = 2e-6
_SUM_TOLERANCE = 1e-5
_JITTED: dict = {}


def strategy(variant: str) -> e.EDAQ:
    return e.EDAQ.from_problem(PROBLEM, N, NB, ND, variant=variant)


def jitted(variant: str):
    if variant not in _JITTED:
        s = strategy(variant)
        _JITTED[variant] = (jax.jit(s.init), jax.jit(s.ask), jax.jit(s.tell))
    return _JITTED[variant]


def assert_valid(state) -> None:
    for p in (state.first_pose_marginal, state.transfer_table, state.marginals):
        p = np.asarray(p)
        assert np.all(np.isfinite(p)) and np.all(p > 0)
        np.testing.assert_allclose(p.sum(axis=-1), 1.0, atol=_SUM_TOLERANCE)
    np.testing.assert_allclose(
        state.marginals,
        propagate_marginals(state.first_pose_marginal, state.transfer_table),
        atol=1e-6,
    )


_any_float = st.floats(width=32, allow_nan=True, allow_infinity=True)


@pytest.mark.parametrize("variant", tuple(READINGS))
@settings(max_examples=8, deadline=None)
@given(
    fitness=hnp.arrays(np.float32, (N,), elements=_any_float),
    torque=hnp.arrays(np.float32, (N, 3, 6), elements=_any_float),
    zmp=hnp.arrays(np.float32, (N, 3), elements=_any_float),
    with_aux=st.booleans(),
    seed=st.integers(0, 2**31 - 1),
)
def test_tables_stay_distributions(variant, fitness, torque, zmp, with_aux, seed):
    """NaN/inf fitness and reward storms, with and without reward inputs."""
    s = strategy(variant)
    init, ask, tell = jitted(variant)
    params = s.default_params()
    keys = jax.random.split(jax.random.key(seed), 5)
    state = init(keys[0], params)
    aux = {"local_cost": torque, "global_cost": zmp} if with_aux else None
    for k_ask, k_tell, f in ((keys[1], keys[2], fitness), (keys[3], keys[4], fitness[::-1])):
        population, state = ask(k_ask, state, params)
        state, metrics = tell(k_tell, population, f, state, params, aux=aux)
        assert_valid(state)
        assert np.isfinite(float(metrics["transfer_entropy"]))


# --------------------------------------------------------------------------- NumPy transcription


def _normalize(values: np.ndarray, how: str) -> np.ndarray:
    """N over the valid elites (all finite here): min-max or rank, larger is better."""
    if how == "minmax":
        lo, hi = values.min(), values.max()
        return np.ones_like(values) if hi == lo else (values - lo) / (hi - lo)
    n = len(values)
    return np.array([(n - sum(1 for w in values if w > v)) / n for v in values])


def reference_tell(state, fitness, local, glob, params, reading: EDAQReading):
    """Eq. (12)-(17) under ``reading``, with loops, independent of the vectorised code."""
    alpha, gamma = float(params.alpha), float(params.gamma)
    w_f, w_g, eps = float(params.w_f), float(params.w_g), float(params.epsilon)
    p1 = np.asarray(state.first_pose_marginal, dtype=np.float64).copy()
    t_old = np.asarray(state.transfer_table, dtype=np.float64)
    t = t_old.copy()
    p_old = np.asarray(state.marginals, dtype=np.float64)
    levels = np.asarray(state.levels)
    nm, nq, nd = p_old.shape
    elite = np.argsort(fitness, kind="stable")[:NB]

    r = np.zeros((NB, nm, nq))
    standing = _normalize(-fitness[elite].astype(np.float64), reading.normalization)
    for i in range(nm):
        r_global = _normalize(1.0 / (np.abs(glob[elite, i]) + 1e-12), reading.normalization)
        for j in range(nq):
            r_local = _normalize(1.0 / (np.abs(local[elite, i, j]) + 1e-12), reading.normalization)
            paper = w_f * r_local + w_g * r_global
            if reading.reward == "paper":
                r[:, i, j] = paper
            elif reading.reward == "fitness":
                r[:, i, j] = standing
            else:
                r[:, i, j] = 0.5 * (paper + standing)

    def pbil(p, lv, w):
        hist = np.zeros(nd)
        for b in range(NB):
            hist[lv[b]] += w[b]
        return (1 - alpha) * p + alpha * hist / hist.sum()

    for j in range(nq):
        p1[j] = pbil(p1[j], levels[elite, 0, j], r[:, 0, j])
        p1[j] = (1 - eps) * p1[j] / p1[j].sum() + eps / nd

    def value(b, i, j):
        a = levels[elite[b], i + 1, j]
        if reading.bootstrap == "marginal":
            return p_old[i + 1, j].max()
        return 0.0 if i + 1 == nm - 1 else t_old[i + 1, j, a].max()

    for i in range(nm - 1):
        for j in range(nq):
            if reading.update == "entry":
                for b in range(NB):
                    s_, a_ = levels[elite[b], i, j], levels[elite[b], i + 1, j]
                    target = r[b, i + 1, j] + gamma * value(b, i, j)
                    t[i, j, s_, a_] += alpha * (target - t[i, j, s_, a_])
            elif reading.update == "pooled":
                counts = np.zeros((nd, nd))
                for b in range(NB):
                    s_, a_ = levels[elite[b], i, j], levels[elite[b], i + 1, j]
                    counts[s_, a_] += r[b, i + 1, j] + gamma * value(b, i, j)
                pooled = counts.sum(axis=0) / counts.sum()
                for s_ in range(nd):
                    n_s = counts[s_].sum()
                    if n_s + reading.prior > 0:
                        target = (counts[s_] + reading.prior * pooled) / (n_s + reading.prior)
                        t[i, j, s_] = (1 - alpha) * t[i, j, s_] + alpha * target
            else:
                row = pbil(t_old[i, j, 0], levels[elite, i + 1, j], r[:, i + 1, j])
                t[i, j, :] = row
    t = (1 - eps) * t / t.sum(axis=-1, keepdims=True) + eps / nd
    p = [p1]
    for i in range(nm - 1):
        nxt = np.stack([t[i, j].T @ p[-1][j] for j in range(nq)])
        p.append(nxt / nxt.sum(axis=-1, keepdims=True))
    return p1, t, np.stack(p)


@pytest.mark.parametrize("variant", tuple(READINGS))
def test_tell_matches_loop_reference(variant):
    s = strategy(variant)
    init, ask, tell = jitted(variant)
    params = s.default_params()
    key = jax.random.key(5)
    state = init(key, params)
    for _ in range(3):  # non-uniform tables before the checked step
        key, k_ask, k_tell = jax.random.split(key, 3)
        population, state = ask(k_ask, state, params)
        fitness, aux = EVALUATE(population)
        checked = state
        state, _ = tell(k_tell, population, fitness, state, params, aux=aux)
    p1, t, p = reference_tell(
        checked,
        np.asarray(fitness),
        np.asarray(aux["key_pose_torque_nm"]),
        np.asarray(aux["key_pose_zmp_error_m"]),
        params,
        READINGS[variant],
    )
    np.testing.assert_allclose(state.first_pose_marginal, p1, atol=_REFERENCE_TOLERANCE)
    np.testing.assert_allclose(state.transfer_table, t, atol=_REFERENCE_TOLERANCE)
    np.testing.assert_allclose(state.marginals, p, atol=_REFERENCE_TOLERANCE)


def test_independent_reading_samples_poses_independently():
    """The no-chain control keeps every row of a table equal."""
    s = strategy("independent")
    init, ask, tell = jitted("independent")
    params = s.default_params()
    state = init(jax.random.key(0), params)
    key = jax.random.key(1)
    for _ in range(4):
        key, k_ask, k_tell = jax.random.split(key, 3)
        population, state = ask(k_ask, state, params)
        fitness, aux = EVALUATE(population)
        state, _ = tell(k_tell, population, fitness, state, params, aux=aux)
    t = np.asarray(state.transfer_table)
    np.testing.assert_allclose(t, np.broadcast_to(t[:, :, :1, :], t.shape), atol=1e-7)
    assert np.max(np.abs(t[:, :, 0, :] - 1.0 / ND)) > 1e-3, "the rows learnt something"


# --------------------------------------------------------------------------- pieces


def test_rank_normalize_against_a_loop():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(7, 3)).astype(np.float32)
    x[2, 0] = x[4, 0]  # a tie
    x[5, 1] = np.nan
    valid = np.array([True, True, True, True, True, True, False])
    got = np.asarray(rank_normalize(jnp.asarray(x), jnp.asarray(valid)[:, None], axis=0))
    for col in range(3):
        ok = valid & np.isfinite(x[:, col])
        n = ok.sum()
        for b in range(7):
            want = (n - np.sum(ok & (x[:, col] > x[b, col]))) / n if ok[b] else 0.0
            assert got[b, col] == pytest.approx(want)
    assert got[2, 0] == got[4, 0]


def test_conditional_entropy_weights_rows_by_visits():
    """Only the visited row counts: a uniform unvisited row does not raise it."""
    nd = 4
    t = np.full((1, 1, nd, nd), 1.0 / nd)
    t[0, 0, 0] = [0.97, 0.01, 0.01, 0.01]
    p = np.zeros((2, 1, nd))
    p[0, 0, 0] = 1.0
    h_row = -np.sum(t[0, 0, 0] * np.log(t[0, 0, 0]))
    got = float(conditional_entropy(jnp.asarray(p), jnp.asarray(t)))
    assert got == pytest.approx(h_row, rel=1e-6)
    assert got < float(e.strategies.base.mean_entropy(jnp.asarray(t)))


def test_reading_validation():
    with pytest.raises(ValueError, match="EDAQ.variant = 'nope'"):
        e.EDAQ.from_problem(PROBLEM, variant="nope")
    with pytest.raises(ValueError, match="EDAQReading.update = 'x'"):
        EDAQReading(update="x")
    with pytest.raises(ValueError, match="EDAQReading.prior = -1"):
        EDAQReading(prior=-1)
    custom = EDAQReading(normalization="rank", update="pooled", prior=2.0)
    assert e.EDAQ.from_problem(PROBLEM, variant=custom).reading == custom
    assert hash(e.EDAQ.from_problem(PROBLEM, variant="pooled")) != hash(
        e.EDAQ.from_problem(PROBLEM, variant="literal")
    )


def test_half_the_reward_inputs_is_refused():
    s = strategy("literal")
    init, ask, _ = jitted("literal")
    params = s.default_params()
    state = init(jax.random.key(0), params)
    population, state = ask(jax.random.key(1), state, params)
    with pytest.raises(ValueError, match="no 'global_cost'"):
        s.tell(
            jax.random.key(2),
            population,
            jnp.zeros(N),
            state,
            params,
            aux={"local_cost": jnp.zeros((N, 3, 6))},
        )


# --------------------------------------------------------------------------- any objective


def test_from_bounds_on_a_user_objective_in_evosax_order():
    """The docs/edaq.md example: a user's objective, no aux, evosax-order tell."""
    target = jnp.linspace(-1.0, 1.0, 8).reshape(4, 2)

    def objective(x):  # (N, 4, 2) -> (N,)
        return jnp.sum((x - target) ** 2, axis=(1, 2))

    s = e.EDAQ.from_bounds(-2 * np.ones((4, 2)), 2 * np.ones((4, 2)), 64, 8, 21)
    params = s.default_params()
    key = jax.random.key(0)
    state = s.init(key, params)

    @jax.jit
    def generation(key, state):
        k_ask, k_tell = jax.random.split(key)
        x, state = s.ask(k_ask, state, params)
        return s.tell(k_tell, x, objective(x), state, params)

    for _ in range(40):
        key, sub = jax.random.split(key)
        state, metrics = generation(sub, state)
    # A random point of the box costs about 14; the grid optimum is 0.023.
    assert float(state.best_cost) < 0.1
    assert float(metrics["entropy"]) < np.log(21) / 2


def test_synthetic_problems_and_their_grid_optimum():
    for name in SYNTHETIC_PROBLEMS:
        p = SyntheticProblem(name)
        x = jax.random.uniform(jax.random.key(0), (32, 3, 6))
        f, aux = p.population_cost_and_aux(x)
        np.testing.assert_allclose(f, aux["local_cost"].sum(axis=(1, 2)), rtol=1e-5)
        np.testing.assert_allclose(aux["global_cost"], aux["local_cost"].sum(axis=2), rtol=1e-5)
        # No point of the grid is below the dynamic-programming optimum.
        levels = jax.random.randint(jax.random.key(1), (4096, 3, 6), 0, 20) / 19.0
        assert float(jnp.min(p.population_cost(levels))) >= grid_optimum(name) - 1e-6
    with pytest.raises(ValueError, match="SyntheticProblem.name"):
        SyntheticProblem("sphere")


def test_default_reading_is_a_known_name():
    assert DEFAULT_VARIANT in READINGS
    assert e.EDAQ.from_problem(PROBLEM).variant == DEFAULT_VARIANT


# --------------------------------------------------------------------------- multi-resolution grid


def test_narrowed_window_moves_mass_by_overlap():
    """A loop over cells, and a concentrated distribution keeps its mean."""
    from edaq_jax.strategies.base import narrowed_window, window_grid

    nd = 5
    p = jnp.asarray([[[0.0, 0.02, 0.96, 0.02, 0.0]]])
    lo, hi = jnp.zeros((1, 1)), jnp.ones((1, 1))
    new_lo, new_hi, rebin = narrowed_window(p, lo, hi, lo, hi)
    x, y = np.linspace(0, 1, nd), np.asarray(window_grid(new_lo, new_hi, nd))[0, 0]
    h, g = 0.25, (float(new_hi[0, 0]) - float(new_lo[0, 0])) / (nd - 1)
    for k in range(nd):
        for m in range(nd):
            want = max(0.0, min(x[k] + h / 2, y[m] + g / 2) - max(x[k] - h / 2, y[m] - g / 2)) / h
            assert float(rebin[0, 0, k, m]) == pytest.approx(want, abs=1e-6)
    assert float(new_hi[0, 0] - new_lo[0, 0]) < 1.0, "the window narrowed"
    moved = np.asarray(jnp.einsum("ijk,ijkm->ijm", p, rebin))[0, 0]
    assert moved.sum() == pytest.approx(1.0, abs=1e-6), "no mass inside the box is lost"
    assert np.dot(moved, y) == pytest.approx(0.5, abs=1e-6), "the mean stays"


@pytest.mark.parametrize("name", ["edaq", "umda"])
def test_regrid_keeps_distributions_and_refines_the_answer(name):
    """On a smooth problem the windows narrow and the best cost beats the fixed grid."""
    problem = SyntheticProblem("separable-sphere")
    kwargs = {"regrid_every": 5}
    if name == "edaq":
        fixed = e.EDAQ.from_problem(problem, 64, 8, 20, variant="pooled")
        multi = e.EDAQ.from_problem(problem, 64, 8, 20, variant="pooled", **kwargs)
    else:
        fixed = e.UMDA.from_problem(problem, 64, 8, 20)
        multi = e.UMDA.from_problem(problem, 64, 8, 20, **kwargs)
    a = e.optimize(fixed, problem, jax.random.key(0), num_generations=150)
    b = e.optimize(multi, problem, jax.random.key(0), num_generations=150)
    st_ = b.final_state
    for dist in [st_.marginals] + ([st_.transfer_table] if name == "edaq" else []):
        d = np.asarray(dist)
        assert np.all(np.isfinite(d)) and np.all(d > 0)
        np.testing.assert_allclose(d.sum(axis=-1), 1.0, atol=_SUM_TOLERANCE)
    width = np.asarray(st_.grid_upper - st_.grid_lower)
    assert np.all(width < 0.1) and np.all(width >= 1.0 / 19 - 1e-6)
    assert float(b.best_cost) < 0.2 * grid_optimum("separable-sphere"), "finer than the grid"
    assert float(b.best_cost) < float(a.best_cost)
    with pytest.raises(ValueError, match="regrid_every = -1"):
        e.UMDA.from_problem(problem, regrid_every=-1)


# --------------------------------------------------------------------------- statistics


def _final_best(strategy, problem, seeds, generations):
    from edaq_jax.search.fused import init_run, step

    params = strategy.default_params()

    def one(key):
        carry = init_run(strategy, problem, key, params)
        carry, _ = jax.lax.scan(
            lambda c, _: step(strategy, problem, c, params), carry, None, length=generations
        )
        return carry.state.best_cost

    keys = jnp.stack([jax.random.key(s) for s in seeds])
    return np.asarray(jax.jit(jax.vmap(one))(keys))


def test_default_edaq_beats_umda_on_a_chain_problem():
    """Fixed seeds 0..19, chain-mirror at the paper budget: one-sided Mann-Whitney."""
    from scipy.stats import mannwhitneyu

    problem = SyntheticProblem("chain-mirror")
    seeds = range(20)
    edaq = _final_best(e.EDAQ.from_problem(problem, 16, 4, 20), problem, seeds, 100)
    umda = _final_best(e.UMDA.from_problem(problem, 16, 4, 20), problem, seeds, 100)
    p = mannwhitneyu(edaq, umda, alternative="less").pvalue
    assert p < 0.05, (np.median(edaq), np.median(umda), p)
