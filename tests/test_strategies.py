"""One suite every strategy passes (EDAQ, UMDA, RandomSearch, GaussianEDA, CMAES, SNES,
EDAQChain), on ToyProblem, plus checks of EDA_Q's equations against a loop-by-loop NumPy
reference."""

from __future__ import annotations

import dataclasses
import logging
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from edaq_jax.search.fused import (
    _run_generations_jit,
    concatenate_histories,
    finish,
    init_run,
    optimize,
    run_generations,
    step,
)
from edaq_jax.strategies import (
    CMAES,
    EDAQ,
    METRIC_NAMES,
    SNES,
    UMDA,
    EDAQChain,
    EDAQState,
    GaussianEDA,
    RandomSearch,
    edaq_rewards,
    propagate_marginals,
)
from edaq_jax.strategies.base import update_best

sys.path.insert(0, str(Path(__file__).parent))
from toy_problem import ToyProblem  # noqa: E402

# Distributions are float32: sums of 20 probabilities are exact to a few ulp.
_SUM_TOLERANCE = 1e-5
# float32 reference comparisons (a few roundings per update).
_REFERENCE_TOLERANCE = 1e-6

PROBLEM = ToyProblem()
EVALUATE = jax.jit(PROBLEM.population_cost_and_aux)
N, NB, ND = 16, 4, 20
STRATEGY_NAMES = ("edaq", "umda", "random_search", "gaussian", "cmaes", "snes", "edaq_chain")


def make_strategy(name: str, problem=PROBLEM):
    if name == "edaq":
        return EDAQ.from_problem(problem, population_size=N, num_elites=NB, num_levels=ND)
    if name == "umda":
        return UMDA.from_problem(problem, population_size=N, num_elites=NB, num_levels=ND)
    if name == "random_search":
        return RandomSearch.from_problem(problem, population_size=N)
    if name == "gaussian":
        return GaussianEDA.from_problem(problem, population_size=N, num_elites=NB)
    if name == "cmaes":
        return CMAES.from_problem(problem, population_size=N)
    if name == "snes":
        return SNES.from_problem(problem, population_size=N)
    if name == "edaq_chain":
        return EDAQChain.from_problem(problem, population_size=N)
    raise KeyError(name)


STRATEGIES = {name: make_strategy(name) for name in STRATEGY_NAMES}
# One generation count for the fused runs, so each strategy's scan compiles once.
G = 6


@pytest.fixture(autouse=True)
def _strict(strict_promotion):
    """Every test here runs under strict dtype promotion (no silent mixing)."""
    yield


_JITTED: dict[str, tuple] = {}


def jitted(name: str):
    """(init, ask, tell) jitted once per strategy for the property tests."""
    if name not in _JITTED:
        s = STRATEGIES[name]
        _JITTED[name] = (jax.jit(s.init), jax.jit(s.ask), jax.jit(s.tell))
    return _JITTED[name]


def distributions(state) -> list[np.ndarray]:
    """The arrays of a state whose last axis must be a probability distribution."""
    names = ("first_pose_marginal", "transfer_table", "marginals")
    return [np.asarray(getattr(state, n)) for n in names if hasattr(state, n)]


def assert_valid_state(name: str, state, population=None) -> None:
    s = STRATEGIES[name]
    lower, upper = (np.asarray(b) for b in s.bounds())
    for p in distributions(state):
        assert np.all(np.isfinite(p))
        assert np.all(p > 0), "the exploration floor keeps every level possible"
        np.testing.assert_allclose(p.sum(axis=-1), 1.0, atol=_SUM_TOLERANCE)
    if isinstance(state, EDAQState):
        np.testing.assert_allclose(
            state.marginals,
            propagate_marginals(state.first_pose_marginal, state.transfer_table),
            atol=_REFERENCE_TOLERANCE,
        )
    if name == "gaussian":
        assert np.all(np.isfinite(state.mean)) and np.all(np.isfinite(state.std))
        assert np.all(state.std > 0)
        assert np.all((state.mean >= lower) & (state.mean <= upper))
    if name in ("cmaes", "snes"):
        # The model lives in the unit box; its mean may leave it, but stays finite.
        assert np.all(np.isfinite(state.mean)) and np.all(np.isfinite(state.unit_population))
        steps = np.asarray(state.sigma if name == "cmaes" else state.std)
        assert np.all(np.isfinite(steps)) and np.all(steps > 0)
    if name == "cmaes":
        cov = np.asarray(state.cov)
        assert np.all(np.isfinite(cov)) and np.array_equal(cov, cov.T)
        assert np.all(np.asarray(state.eig_std) > 0)
    if name == "edaq_chain":
        for leaf in (state.mean, state.sigma, state.chol, state.regression):
            assert np.all(np.isfinite(leaf))
        assert float(state.sigma) > 0
        assert np.all(np.diagonal(state.chol, axis1=-2, axis2=-1) > 0)
    assert not np.isnan(state.best_cost)
    best = np.asarray(state.best_key_poses)
    assert np.all(np.isfinite(best)) and np.all((best >= lower) & (best <= upper))
    if population is not None:
        pop = np.asarray(population)
        assert pop.shape == (N, 3, 6)
        assert np.all(np.isfinite(pop)) and np.all((pop >= lower) & (pop <= upper))


# --------------------------------------------------------------------------- shared suite

_any_float = st.floats(width=32, allow_nan=True, allow_infinity=True)


@pytest.mark.parametrize("name", STRATEGY_NAMES)
@settings(max_examples=15)
@given(
    fitness=hnp.arrays(np.float32, (N,), elements=_any_float),
    torque=hnp.arrays(np.float32, (N, 3, 6), elements=_any_float),
    zmp=hnp.arrays(np.float32, (N, 3), elements=_any_float),
    feasible=hnp.arrays(np.bool_, (N,)),
    seed=st.integers(0, 2**31 - 1),
)
def test_state_valid_after_tell_with_any_values(name, fitness, torque, zmp, feasible, seed):
    """NaN, inf, huge and tiny fitness and aux keep every table a distribution."""
    s = STRATEGIES[name]
    init, ask, tell = jitted(name)
    params = s.default_params()
    keys = jax.random.split(jax.random.key(seed), 5)
    state = init(keys[0], params)
    aux = {"key_pose_torque_nm": torque, "key_pose_zmp_error_m": zmp, "feasible": feasible}
    population, state = ask(keys[1], state, params)
    state, metrics = tell(keys[2], population, fitness, state, params, aux=aux)
    assert_valid_state(name, state, population)
    assert set(METRIC_NAMES) <= set(metrics)
    # A second generation from that state still samples inside the box.
    population, state = ask(keys[3], state, params)
    state, _ = tell(keys[4], population, fitness[::-1], state, params, aux=aux)
    assert_valid_state(name, state, population)
    assert int(state.generation) == 2


@pytest.mark.parametrize("name", STRATEGY_NAMES)
def test_state_valid_after_tell_with_random_fitness(name):
    s = STRATEGIES[name]
    init, ask, tell = jitted(name)
    params = s.default_params()
    key = jax.random.key(0)
    state = init(key, params)
    for _ in range(5):
        key, k_ask, k_fit, k_tell = jax.random.split(key, 4)
        population, state = ask(k_ask, state, params)
        _, aux = EVALUATE(population)
        fitness = jax.random.normal(k_fit, (N,))
        state, metrics = tell(k_tell, population, fitness, state, params, aux=aux)
        assert_valid_state(name, state, population)
    assert float(metrics["best_cost"]) == pytest.approx(float(state.best_cost))


@pytest.mark.parametrize("name", STRATEGY_NAMES)
def test_best_so_far_follows_the_selection_order(name):
    """Under feasibility-first the best so far is the selection's best (Deb 2000).

    Generation 1: the lowest fitness (sample 0) is infeasible and sample 1 is
    the lowest feasible one. Generation 2: every sample is infeasible and
    below every fitness of generation 1. Penalty selection keeps the lowest
    fitness each time; feasibility-first keeps sample 1 of generation 1.
    """
    fitness = jnp.linspace(0.1, 1.6, N, dtype=jnp.float32)
    violation = jnp.zeros((N,), jnp.float32).at[0].set(1.0).at[2].set(0.5)
    for handling in ("penalty", "feasibility_first"):
        s = dataclasses.replace(STRATEGIES[name], constraint_handling=handling)
        params = s.default_params()
        tell = jax.jit(s.tell)
        state = s.init(jax.random.key(0), params)
        first, state = s.ask(jax.random.key(1), state, params)
        aux = {**EVALUATE(first)[1], "violation": violation}
        state, metrics = tell(jax.random.key(2), first, fitness, state, params, aux=aux)
        second, state = s.ask(jax.random.key(3), state, params)
        aux = {**EVALUATE(second)[1], "violation": jnp.full((N,), 0.3, jnp.float32)}
        state, _ = tell(jax.random.key(4), second, fitness - 1.0, state, params, aux=aux)
        if handling == "penalty":
            np.testing.assert_array_equal(state.best_key_poses, second[0])
            assert float(state.best_cost) == pytest.approx(float(fitness[0]) - 1.0)
            assert float(state.best_violation) == 0.0
        else:
            np.testing.assert_array_equal(state.best_key_poses, first[1])
            assert float(state.best_cost) == float(fitness[1])
            assert float(state.best_violation) == 0.0
            # gen_best stays the generation's lowest fitness, infeasible or not.
            assert float(metrics["gen_best"]) == float(fitness[0])


def test_update_best_orders_infeasible_samples_by_violation():
    """No feasible sample yet: the least violated wins, fitness breaks ties,
    a NaN violation ranks last and a non-finite fitness never becomes the best."""
    population = jnp.arange(5, dtype=jnp.float32)[:, None, None] * jnp.ones((1, 3, 6))
    fitness = jnp.asarray([0.1, 0.4, 0.3, jnp.nan, 0.0], jnp.float32)
    violation = jnp.asarray([0.9, 0.2, 0.2, 0.0, jnp.nan], jnp.float32)
    start = (jnp.asarray(jnp.inf, jnp.float32), jnp.zeros((3, 6), jnp.float32))
    finite = jnp.isfinite(fitness)
    cost, best, best_violation, gen_best = update_best(
        *start, population, fitness, finite, jnp.asarray(jnp.inf, jnp.float32), violation
    )
    assert (float(cost), float(best[0, 0]), float(best_violation)) == pytest.approx((0.3, 2, 0.2))
    assert float(gen_best) == 0.0
    # A later, less violated sample replaces it; a more violated, lower one does not.
    cost, best, best_violation, _ = update_best(
        cost, best, population, jnp.asarray([5.0, -1.0, 9.0, 9.0, 9.0]), finite,
        best_violation, jnp.asarray([0.1, 0.5, 0.3, 0.3, 0.3]),
    )  # fmt: skip
    assert (float(cost), float(best[0, 0]), float(best_violation)) == pytest.approx((5.0, 0, 0.1))
    # Only NaN violations: the lowest finite fitness is taken rather than nothing.
    cost, best, best_violation, _ = update_best(
        *start, population, fitness, finite, None, jnp.full((5,), jnp.nan, jnp.float32)
    )
    assert float(cost) == 0.0 and float(best[0, 0]) == 4.0 and float(best_violation) == np.inf


@pytest.mark.parametrize("name", STRATEGY_NAMES)
def test_same_key_same_result(name):
    s = STRATEGIES[name]
    a = optimize(s, PROBLEM, jax.random.key(3), num_generations=G)
    b = optimize(s, PROBLEM, jax.random.key(3), num_generations=G)
    c = optimize(s, PROBLEM, jax.random.key(4), num_generations=G)
    leaves_a, leaves_b = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(leaves_a) == len(leaves_b)
    for x, y in zip(leaves_a, leaves_b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.best_key_poses, c.best_key_poses)


@pytest.mark.parametrize("name", STRATEGY_NAMES)
def test_history_shapes_and_best_so_far_never_increases(name):
    s = STRATEGIES[name]
    result = optimize(s, PROBLEM, jax.random.key(1), num_generations=G)
    assert set(METRIC_NAMES) <= set(result.history)
    for value in result.history.values():
        assert value.shape == (G,)
    best = np.asarray(result.history["best_cost"])
    assert np.all(np.diff(best) <= 0)
    assert best[-1] == float(result.best_cost)
    assert np.all(best <= np.asarray(result.history["gen_best"]))
    np.testing.assert_allclose(
        PROBLEM.population_cost(result.best_key_poses[None])[0], result.best_cost, rtol=1e-6
    )
    np.testing.assert_array_equal(
        result.report["cost"], PROBLEM.evaluate(result.best_key_poses)["cost"]
    )


@pytest.mark.parametrize("name", STRATEGY_NAMES)
def test_fused_scan_equals_python_loop(name):
    """Bitwise on CPU: one scan, and a Python loop over the jitted generation.

    The loop compiles ``step`` (ask, evaluate, tell) once and calls it G times
    with the carry's key schedule. An op-by-op (unjitted) loop draws the same
    samples but may differ in the last float32 bit, because XLA fuses the
    cost's arithmetic differently when it compiles it alone.
    """
    s = STRATEGIES[name]
    params = s.default_params()
    fused = optimize(s, PROBLEM, jax.random.key(7), params, num_generations=G)

    one_generation = jax.jit(step, static_argnums=(0, 1))
    carry = init_run(s, PROBLEM, jax.random.key(7), params)
    history = []
    for _ in range(G):
        carry, metrics = one_generation(s, PROBLEM, carry, params)
        history.append(metrics)
    for metric in fused.history:
        np.testing.assert_array_equal(
            fused.history[metric], np.stack([m[metric] for m in history]), err_msg=metric
        )
    for x, y in zip(jax.tree.leaves(fused.final_state), jax.tree.leaves(carry.state), strict=True):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("name", STRATEGY_NAMES)
def test_chunked_scan_equals_one_scan(name):
    s = STRATEGIES[name]
    params = s.default_params()
    whole = optimize(s, PROBLEM, jax.random.key(11), params, num_generations=G)
    carry = init_run(s, PROBLEM, jax.random.key(11), params)
    chunks = []
    for _ in range(2):
        carry, chunk = run_generations(s, PROBLEM, carry, params, G // 2)
        chunks.append(chunk)
    chunked = finish(PROBLEM, carry, chunks)
    for x, y in zip(jax.tree.leaves(whole), jax.tree.leaves(chunked), strict=True):
        np.testing.assert_array_equal(x, y)
    joined = concatenate_histories(chunks)
    np.testing.assert_array_equal(joined["best_cost"], whole.history["best_cost"])


@pytest.mark.parametrize("name", ["edaq", "umda", "cmaes", "snes"])
def test_edas_and_peers_beat_random_search(name):
    """Median best cost over 5 seeds at equal budget, 16 x 60 evaluations.

    The 60 generations run as 10 chunks of G, reusing the compiled scan.
    """

    def median_best(strategy):
        best = []
        for seed in range(5):
            carry = init_run(strategy, PROBLEM, jax.random.key(seed))
            for _ in range(60 // G):
                carry, _ = run_generations(strategy, PROBLEM, carry, None, G)
            best.append(float(carry.state.best_cost))
        return np.median(best)

    eda = median_best(STRATEGIES[name])
    random = median_best(STRATEGIES["random_search"])
    # Random search stays around 3e-2 on this 18-D quadratic; the EDAs reach ~1e-3.
    assert eda < 0.25 * random, (eda, random)


@pytest.mark.parametrize("name", STRATEGY_NAMES)
def test_no_recompile_on_second_call(name):
    s = STRATEGIES[name]
    optimize(s, PROBLEM, jax.random.key(0), num_generations=G)
    size = _run_generations_jit._cache_size()

    records: list[logging.LogRecord] = []

    class _Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            if "Compiling" in record.getMessage():
                records.append(record)

    handler = _Collect(level=logging.DEBUG)
    logger = logging.getLogger("jax")
    logger.addHandler(handler)
    try:
        with jax.log_compiles():
            optimize(s, PROBLEM, jax.random.key(1), num_generations=G)
    finally:
        logger.removeHandler(handler)
    assert _run_generations_jit._cache_size() == size
    assert not records, [r.getMessage() for r in records]


@pytest.mark.parametrize("name", STRATEGY_NAMES)
def test_float64_run(name, x64):
    """With x64 every state array is float64 and strict promotion still holds."""
    s = make_strategy(name)
    carry = init_run(s, PROBLEM, jax.random.key(0))
    carry, metrics = jax.jit(step, static_argnums=(0, 1))(s, PROBLEM, carry, s.default_params())
    for leaf in jax.tree.leaves(carry.state):
        assert leaf.dtype in (jnp.float64, jnp.int32), leaf.dtype
    assert metrics["best_cost"].dtype == jnp.float64
    assert np.isfinite(carry.state.best_cost)


def test_sweep_lane_equals_single_run():
    """vmap over seeds and alpha: each lane reproduces the run it stands for."""
    s = STRATEGIES["edaq"]
    base = s.default_params()
    alphas = jnp.asarray([0.1, 0.3], dtype=base.alpha.dtype)
    keys = jax.random.split(jax.random.key(5), 2)

    def one(key, alpha):
        params = type(base)(**{**vars(base), "alpha": alpha})
        carry = init_run(s, PROBLEM, key, params)
        return run_generations(s, PROBLEM, carry, params, G)

    carries, histories = jax.jit(jax.vmap(one))(keys, alphas)
    for lane in range(2):
        params = type(base)(**{**vars(base), "alpha": alphas[lane]})
        single = optimize(s, PROBLEM, keys[lane], params, num_generations=G)
        np.testing.assert_allclose(
            histories["best_cost"][lane], single.history["best_cost"], rtol=1e-6
        )
        np.testing.assert_allclose(
            carries.state.best_key_poses[lane], single.best_key_poses, rtol=1e-6
        )


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("cls", "kwargs", "field"),
    [
        (EDAQ, {"population_size": 1}, "population_size = 1"),
        (EDAQ, {"num_elites": 0}, "num_elites = 0"),
        (EDAQ, {"num_elites": 16}, "num_elites = 16"),
        (EDAQ, {"num_levels": 1}, "num_levels = 1"),
        (EDAQ, {"population_size": 2.5}, "population_size = 2.5"),
        (UMDA, {"num_levels": 0}, "num_levels = 0"),
        (UMDA, {"population_size": 4, "num_elites": 4}, "num_elites = 4"),
        (RandomSearch, {"population_size": 0}, "population_size = 0"),
        (GaussianEDA, {"num_elites": -1}, "num_elites = -1"),
        (CMAES, {"population_size": 1}, "population_size = 1"),
        (SNES, {"population_size": True}, "population_size = True"),
    ],
)
def test_constructor_rejects_bad_sizes(cls, kwargs, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")) as info:
        cls.from_problem(PROBLEM, **kwargs)
    assert cls.__name__ in str(info.value) and "must" in str(info.value)


def test_constructor_rejects_bad_bounds():
    lower = np.zeros((3, 6))
    with pytest.raises(ValueError, match="lower < upper"):
        EDAQ(lower, lower)
    with pytest.raises(ValueError, match="shape"):
        UMDA(np.zeros((1, 1, 6)), np.ones((1, 1, 6)))
    assert UMDA(np.zeros(6), np.ones(6)).shape == (6, 1)  # a flat box: D scalars
    with pytest.raises(ValueError, match="finite"):
        GaussianEDA(lower, np.full((3, 6), np.inf))


@pytest.mark.parametrize("name", ["edaq", "cmaes"])
def test_params_and_state_replace(name):
    """``.replace`` (evosax/flax style) on a Params and a State: the field given
    changes, every other is the same object, and the copy is the same pytree,
    usable in the jitted ask and under jit itself."""
    import dataclasses

    s = STRATEGIES[name]
    init, ask, _ = jitted(name)
    params = s.default_params()
    field = next(
        f.name for f in dataclasses.fields(params) if np.ndim(getattr(params, f.name)) == 0
    )
    old = getattr(params, field)
    new_params = params.replace(**{field: jnp.asarray(0.25, dtype=jnp.asarray(old).dtype)})
    assert type(new_params) is type(params) and float(getattr(new_params, field)) == 0.25
    assert float(getattr(params, field)) == float(old)  # the original is untouched
    for f in dataclasses.fields(params):
        if f.name != field:
            assert getattr(new_params, f.name) is getattr(params, f.name), f.name

    state = init(jax.random.key(0), params)
    best = jnp.asarray(-1.0, dtype=state.best_cost.dtype)
    new_state = state.replace(best_cost=best)
    assert float(new_state.best_cost) == -1.0 and float(state.best_cost) == np.inf
    for f in dataclasses.fields(state):
        if f.name != "best_cost":
            assert getattr(new_state, f.name) is getattr(state, f.name), f.name
    assert jax.tree.structure(new_state) == jax.tree.structure(state)

    population, _ = ask(jax.random.key(1), new_state, new_params)
    assert population.shape == (N, *np.shape(PROBLEM.lower))
    lowered = jax.jit(lambda st: st.replace(best_cost=st.best_cost - 1.0))(new_state)
    assert type(lowered) is type(state) and float(lowered.best_cost) == -2.0
    with pytest.raises(TypeError, match="unexpected keyword argument 'nothing'"):
        params.replace(nothing=1.0)


def test_every_params_and_state_class_has_replace():
    import edaq_jax.strategies as strategies

    classes = [
        c
        for n, c in vars(strategies).items()
        if isinstance(c, type) and n.endswith(("Params", "State"))
    ]
    assert len(classes) >= 2 * len(STRATEGY_NAMES)
    assert [c.__name__ for c in classes if not callable(getattr(c, "replace", None))] == []


def test_strategies_are_hashable_static_config():
    a = EDAQ.from_problem(PROBLEM)
    b = EDAQ.from_problem(PROBLEM)
    assert a == b and hash(a) == hash(b)
    assert a != EDAQ.from_problem(PROBLEM, num_levels=10)
    with pytest.raises(AttributeError):
        a.num_levels = 3  # frozen


def test_mismatched_problem_shape_is_rejected():
    s = EDAQ(np.zeros((2, 6)), np.ones((2, 6)))
    with pytest.raises(ValueError, match="shape"):
        optimize(s, PROBLEM, jax.random.key(0), num_generations=1)


# --------------------------------------------------------------------------- EDA_Q specifics


# The loop-by-loop reference of every reading's tell is in tests/test_edaq_readings.py.


def test_edaq_rewards_normalisation():
    rewards = jax.jit(edaq_rewards)
    params = STRATEGIES["edaq"].default_params()
    torque = jnp.asarray(np.random.default_rng(0).normal(size=(NB, 3, 6)), dtype=jnp.float32)
    zmp = jnp.asarray([[0.01, 0.02, 0.0], [0.02, 0.02, 0.1], [0.03, 0.02, 0.2], [0.04, 0.02, 0.3]])
    valid = jnp.ones(NB, dtype=bool)
    r = np.asarray(rewards(torque, zmp, valid, params))
    assert np.all((r >= 0) & (r <= 1))
    # Equal torques and equal ZMP errors at pose 2: both terms are 1 (degenerate case).
    equal = rewards(jnp.ones((NB, 3, 6)), zmp, valid, params)
    np.testing.assert_allclose(equal[:, 1, :], 1.0)
    # The sample with the smallest |tau| gets the full local reward.
    best = np.argmin(np.abs(np.asarray(torque)), axis=0)
    local_only = type(params)(**{**vars(params), "w_f": jnp.float32(1.0), "w_g": jnp.float32(0.0)})
    r_local = np.asarray(rewards(torque, zmp, valid, local_only))
    np.testing.assert_allclose(np.take_along_axis(r_local, best[None], axis=0), 1.0)
    # Invalid samples and non-finite aux get no reward.
    torque_nan = torque.at[0].set(jnp.nan)
    r_nan = rewards(torque_nan, zmp, valid.at[1].set(False), local_only)
    np.testing.assert_array_equal(r_nan[:2], 0.0)


def test_edaq_ancestral_sampling_follows_the_tables():
    s = EDAQ.from_problem(PROBLEM, population_size=64, num_elites=4, num_levels=5)
    params = s.default_params()
    nd = s.num_levels
    sharp = 1e-6
    first = jnp.full((6, nd), sharp).at[:, 2].set(1.0 - sharp * (nd - 1))
    shift = jnp.roll(jnp.eye(nd), 1, axis=1) * (1.0 - sharp * nd) + sharp  # s -> s + 1
    transfer = jnp.broadcast_to(shift, (2, 6, nd, nd))
    state = EDAQState(
        first_pose_marginal=first,
        transfer_table=transfer,
        marginals=propagate_marginals(first, transfer),
        levels=jnp.zeros((64, 3, 6), dtype=jnp.int32),
        grid_lower=s.bounds()[0],
        grid_upper=s.bounds()[1],
        best_cost=jnp.float32(jnp.inf),
        best_key_poses=jnp.zeros((3, 6)),
        best_violation=jnp.float32(jnp.inf),
        generation=jnp.int32(0),
    )
    population, state = jax.jit(s.ask)(jax.random.key(1), state, params)
    levels = np.asarray(state.levels)
    assert np.all(levels[:, 0] == 2) and np.all(levels[:, 1] == 3) and np.all(levels[:, 2] == 4)
    # Level 4 of 5 is exactly the upper limit, level 2 the middle of the range.
    np.testing.assert_array_equal(
        population[:, 2], np.float32(PROBLEM.upper[2])[None].repeat(64, 0)
    )
    middle = np.float32((PROBLEM.lower[0] + PROBLEM.upper[0]) / 2)
    np.testing.assert_allclose(population[:, 0], middle[None].repeat(64, 0), atol=1e-6)


def test_umda_moves_towards_elite_histogram():
    s = STRATEGIES["umda"]
    init, ask, tell = jitted("umda")
    params = s.default_params()
    state = init(jax.random.key(0), params)
    population, state = ask(jax.random.key(1), state, params)
    _, aux = EVALUATE(population)
    fitness = jnp.arange(N, dtype=jnp.float32)[::-1]  # the last four are the elites
    new, _ = tell(jax.random.key(2), population, fitness, state, params, aux=aux)
    levels = np.asarray(state.levels)[N - NB :]
    hist = np.zeros((3, 6, ND))
    for lv in levels:
        np.put_along_axis(hist, lv[..., None], np.take_along_axis(hist, lv[..., None], -1) + 1, -1)
    expected = 0.9 / ND + 0.1 * hist / NB
    expected = 0.999 * expected + 0.001 / ND
    np.testing.assert_allclose(new.marginals, expected, atol=_REFERENCE_TOLERANCE)


# --------------------------------------------------------------------------- sampling


def test_inverse_cdf_levels_draws_the_distribution():
    from scipy import stats

    from edaq_jax.strategies.base import inverse_cdf_levels

    # Unnormalised weights with zero-probability levels at the ends and inside.
    weights = np.array([0.0, 3.0, 0.0, 1.0, 0.5, 2.0, 0.0], dtype=np.float32)
    n = 200_000
    u = jax.random.uniform(jax.random.key(11), (n,))
    levels = np.asarray(jax.jit(inverse_cdf_levels)(jnp.asarray(weights), u))
    counts = np.bincount(levels, minlength=weights.size)
    assert counts.size == weights.size  # never out of range
    np.testing.assert_array_equal(counts[weights == 0], 0)
    expected = n * weights[weights > 0] / weights.sum()
    # Chi-square goodness of fit on the positive levels; p < 1e-6 would flag a
    # biased sampler (a correct one fails this once in a million seeds).
    assert stats.chisquare(counts[weights > 0], expected).pvalue > 1e-6
    # The ends of [0, 1): u = 0 gives the first positive level, the largest
    # float32 below 1 the last positive one.
    ends = jnp.asarray([0.0, np.nextafter(np.float32(1), np.float32(0))], dtype=jnp.float32)
    np.testing.assert_array_equal(inverse_cdf_levels(jnp.asarray(weights), ends), [1, 5])


def test_inverse_cdf_levels_broadcasts_rows_against_uniforms():
    from edaq_jax.strategies.base import inverse_cdf_levels

    # Row b is a point mass on level b: each uniform must pick its own row.
    rows = jnp.eye(4, dtype=jnp.float32)[None].repeat(3, axis=0)  # (3, 4, 4)
    u = jax.random.uniform(jax.random.key(0), (3, 4))
    np.testing.assert_array_equal(inverse_cdf_levels(rows, u), np.tile(np.arange(4), (3, 1)))
    # One shared distribution (Nq, Nd) against (N, Nq) uniforms.
    first = jnp.eye(4, dtype=jnp.float32)[::-1]
    out = inverse_cdf_levels(first, jax.random.uniform(jax.random.key(1), (5, 4)))
    np.testing.assert_array_equal(out, np.tile(np.arange(4)[::-1], (5, 1)))


def test_mean_entropy_matches_scipy_with_zero_entries():
    from scipy import stats

    from edaq_jax.strategies.base import mean_entropy

    rng = np.random.default_rng(4)
    p = rng.dirichlet(np.ones(20), size=(2, 6)).astype(np.float32)
    p[0, 0] = 0.0
    p[0, 0, 3] = 1.0  # a point mass: entropy 0, 0 log 0 taken as 0
    p[1, 2, :5] = 0.0
    p[1, 2] /= p[1, 2].sum()
    expected = np.mean(stats.entropy(p.astype(np.float64), axis=-1))
    # float32 logs and sums of 20 terms: a few ulp of log(20) ~ 3.
    np.testing.assert_allclose(float(mean_entropy(jnp.asarray(p))), expected, rtol=1e-6)
    assert float(mean_entropy(jnp.full((3, 20), 0.05))) == pytest.approx(np.log(20), rel=1e-6)


@pytest.mark.parametrize("n", [16, 300])
def test_elite_order_is_the_stable_sort_at_every_population(n):
    """select_elites orders by comparisons up to STABLE_ORDER_MAX and by a sort above
    it: both are jnp.argsort(stable=True), ties (repeated values, several infs from
    failed samples) kept in population order."""
    from edaq_jax.strategies.base import STABLE_ORDER_MAX, select_elites, stable_order

    rng = np.random.default_rng(n)
    fitness = rng.integers(0, n // 4, size=n).astype(np.float32)  # many ties
    finite = rng.random(n) > 0.2
    ranked = np.where(finite, fitness, np.inf)
    want = np.argsort(ranked, kind="stable")
    count = n // 2
    order, valid = select_elites(jnp.asarray(fitness), jnp.asarray(finite), count)
    np.testing.assert_array_equal(np.asarray(order), want[:count])
    np.testing.assert_array_equal(np.asarray(valid), finite[want[:count]])
    compared = stable_order(jnp.asarray(ranked), count)  # the comparisons at any size
    np.testing.assert_array_equal(np.asarray(compared), want[:count])
    assert (n <= STABLE_ORDER_MAX) == (n == 16)
