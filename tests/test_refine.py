"""refine and hybrid at small sizes (default float32), and the hybrid's budget account.

Compiles are the cost here, so the tests share one problem object and a few
shapes: every refine call below has 5 starts (the hybrid's best so far plus
Nb = 4 elites), and the hybrid and the refine check use the same EDA_Q
configuration.
"""

from __future__ import annotations

import functools
import importlib.util
import math
import os
import pathlib

import jax
import numpy as np
import optax
import pytest

import edaq_jax as e
from edaq_jax.search import hybrid as hybrid_module
from edaq_jax.search import refine as refine_module

NUM_GENERATIONS = 4
REFINE_STEPS = 12
NUM_STARTS = 5  # best so far + Nb = 4 elites
# float32 cost recomputed by a differently fused program (vmapped vs not).
COST_RTOL = 1e-5


@functools.cache
def _problem() -> e.GaitProblem:
    return e.GaitProblem.paper()


@functools.cache
def _hybrid() -> hybrid_module.HybridResult:
    return hybrid_module.hybrid(
        _problem(), jax.random.key(3), num_generations=NUM_GENERATIONS, refine_steps=REFINE_STEPS
    )


def _starts(seed: int = 0) -> np.ndarray:
    p = _problem()
    u = np.random.default_rng(seed).uniform(size=(NUM_STARTS, 3, 6))
    return (p.lower + (p.upper - p.lower) * u).astype(np.float32)


def test_refine_shapes_with_leading_axes():
    starts = _starts().reshape(1, NUM_STARTS, 3, 6)
    out = refine_module.refine(_problem(), starts, steps=REFINE_STEPS)
    assert out.key_poses.shape == (1, NUM_STARTS, 3, 6)
    assert out.cost.shape == out.initial_cost.shape == (1, NUM_STARTS)
    for name in ("cost", "best_cost", "penalty_scale"):
        assert out.history[name].shape == (1, NUM_STARTS, REFINE_STEPS)
    # Geometric continuation from the default 1e-3 to the full penalty weight.
    scale = np.asarray(out.history["penalty_scale"][0, 0])
    np.testing.assert_allclose(
        scale[[0, -1]], [refine_module.DEFAULT_PENALTY_SCHEDULE, 1.0], rtol=1e-5
    )
    assert np.all(np.diff(scale) > 0)
    assert np.all(np.asarray(out.cost) < np.asarray(out.initial_cost))


def test_float16_starts_are_cast_up_as_the_problem_does():
    """float16 starts failed inside optax; they are cast to float32 first (README),
    so they run the float32 program of the other tests on the float32 values."""
    starts = _starts().astype(np.float16)
    out = refine_module.refine(_problem(), starts, steps=REFINE_STEPS)
    assert out.key_poses.dtype == np.float32
    same = refine_module.refine(_problem(), starts.astype(np.float32), steps=REFINE_STEPS)
    np.testing.assert_array_equal(out.key_poses, same.key_poses)
    np.testing.assert_array_equal(out.cost, same.cost)


def test_refine_clips_starts_outside_the_limits():
    p = _problem()
    starts = _starts()
    starts[0] = p.upper + 0.5
    out = refine_module.refine(p, starts, steps=REFINE_STEPS)
    x = np.asarray(out.key_poses)
    assert np.all(x >= p.lower - 1e-7) and np.all(x <= p.upper + 1e-7)
    clipped = refine_module.refine(p, np.clip(starts, p.lower, p.upper), steps=REFINE_STEPS)
    np.testing.assert_array_equal(out.initial_cost, clipped.initial_cost)
    np.testing.assert_array_equal(out.key_poses, clipped.key_poses)


def test_sigmoid_parameterization_and_callable_schedule():
    p = _problem()
    schedule = optax.linear_schedule(0.01, 1.0, REFINE_STEPS - 1)
    out = refine_module.refine(
        p, _starts(1), steps=REFINE_STEPS, parameterization="sigmoid", penalty_schedule=schedule
    )
    x = np.asarray(out.key_poses)
    assert np.all(x >= p.lower - 1e-7) and np.all(x <= p.upper + 1e-7)
    scale = np.asarray(out.history["penalty_scale"][0])
    np.testing.assert_allclose(scale[[0, -1]], [0.01, 1.0], rtol=1e-5)
    assert np.all(np.asarray(out.cost) <= np.asarray(out.initial_cost))
    assert np.all(np.asarray(out.cost) < np.asarray(out.initial_cost))


def test_equal_optimizers_share_one_compiled_program():
    """A new ``optax.adam(0.02)`` object is the default's structure: no new compile.

    (The STYLE.md no-recompile check: the jitted function's cache does not grow.)
    """
    p = _problem()
    first = refine_module.refine(p, _starts(2), optax.adam(refine_module.DEFAULT_LEARNING_RATE), 3)
    size = refine_module._refine_batch._cache_size()
    again = refine_module.refine(p, _starts(2), optax.adam(refine_module.DEFAULT_LEARNING_RATE), 3)
    assert refine_module._refine_batch._cache_size() == size
    np.testing.assert_array_equal(np.asarray(first.key_poses), np.asarray(again.key_poses))


def test_optimizer_key_is_structural():
    """Equal by code and captured values; different values or transforms differ."""
    key = refine_module._OptimizerKey

    def chained(lr):
        return optax.chain(
            optax.clip_by_global_norm(1.0), optax.adam(optax.exponential_decay(lr, 4, 0.5))
        )

    assert key(optax.adam(0.02)) == key(optax.adam(0.02))
    assert hash(key(optax.adam(0.02))) == hash(key(optax.adam(0.02)))
    assert key(optax.adam(0.02)) != key(optax.adam(0.03))
    assert key(optax.adam(0.02)) != key(optax.sgd(0.02))
    assert key(chained(0.05)) == key(chained(0.05)) != key(chained(0.04))
    assert key(optax.lbfgs()) == key(optax.lbfgs())
    # A captured mutable object is compared by identity, never by its current contents.
    box = [0.02]
    assert refine_module._structure(box, []) == refine_module._structure(box, [])
    assert refine_module._structure(box, []) != refine_module._structure([0.02], [])


def test_step_counters_enter_the_per_start_update_unbatched():
    """optax's step counters (fields named ``count``) are picked out, nothing else
    (a plateau count differs per start), and the per-start update gives the same
    numbers as a plain vmap of each start's update."""
    plateau = optax.chain(optax.adam(0.02), optax.contrib.reduce_on_plateau(patience=2))
    z = jax.numpy.asarray(_starts(1)[:3])
    state = jax.vmap(plateau.init)(z)
    picked = [
        jax.tree_util.keystr(path)
        for path, leaf in jax.tree_util.tree_flatten_with_path(state)[0]
        if refine_module._is_counter(path, leaf)
    ]
    assert picked == ["[0][0].count", "[1].count"]

    optimizer = optax.with_extra_args_support(optax.lbfgs())
    state = jax.vmap(optimizer.init)(z)

    def value_fn(y):
        return jax.numpy.sum((y - 0.1) ** 2)

    value, grad = jax.vmap(jax.value_and_grad(value_fn))(z)
    for _ in range(2):  # the second step reads the L-BFGS memory the first wrote
        got, got_state = refine_module._update_each(optimizer, grad, state, z, value, value_fn)
        want, want_state = jax.vmap(
            lambda g, s, y, v: optimizer.update(g, s, y, value=v, grad=g, value_fn=value_fn)
        )(grad, state, z, value)
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6)
        for a, b in zip(jax.tree.leaves(got_state), jax.tree.leaves(want_state), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
        z, state = optax.apply_updates(z, got), got_state
        value, grad = jax.vmap(jax.value_and_grad(value_fn))(z)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["lbfgs", "clip+adam(exponential_decay)+reduce_on_plateau"])
def test_refine_with_extra_args_optimizers(name):
    """The GradientTransformationExtraArgs protocol: line search (value, grad, value_fn),
    and a chained schedule with a plateau rule (value) run and never worsen a start.

    The schedule and the plateau rule are one chain, so one refine compile (they
    were two optimisers, 45 and 39 s at load 6, nearly all of it compile); the
    plateau rule still fails the run if refine does not pass it the value, and
    the chain is held to what each of the two was (it runs, never worsens a
    start, moves one downhill)."""
    optimizers = {
        "lbfgs": lambda: optax.lbfgs(),
        "clip+adam(exponential_decay)+reduce_on_plateau": lambda: optax.chain(
            optax.clip_by_global_norm(1.0),
            optax.adam(optax.exponential_decay(0.05, 4, 0.5)),
            optax.contrib.reduce_on_plateau(patience=2),
        ),
    }
    out = refine_module.refine(_problem(), _starts(3), optimizers[name](), REFINE_STEPS)
    cost, initial = np.asarray(out.cost), np.asarray(out.initial_cost)
    assert np.all(np.isfinite(cost)) and np.all(cost <= initial)
    assert np.any(cost < initial)  # the optimiser moved at least one start downhill
    history = np.asarray(out.history["best_cost"])
    assert np.all(np.diff(history, axis=-1) <= 0)


def test_refine_rejects_a_non_optax_optimizer():
    with pytest.raises(ValueError, match="optimizer"):
        refine_module.refine(_problem(), _starts(), optimizer="adam", steps=3)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"parameterization": "tanh"}, "parameterization"),
        ({"penalty_schedule": 0.0}, "penalty_schedule"),
        ({"penalty_schedule": 2.0}, "penalty_schedule"),
        ({"penalty_schedule": "x"}, "penalty_schedule"),
    ],
)
def test_refine_rejects_bad_options(kwargs, match):
    p = _problem()
    with pytest.raises(ValueError, match=match):
        refine_module.refine(p, (p.lower + p.upper) / 2, steps=3, **kwargs)


def test_refine_rejects_bad_shape():
    with pytest.raises(ValueError, match="key_poses"):
        refine_module.refine(_problem(), np.zeros((3, 5)))


# hybrid ------------------------------------------------------------------


def test_hybrid_refines_the_elites_and_returns_the_best():
    h = _hybrid()
    p = _problem()
    assert h.starts.shape == (NUM_STARTS, 3, 6)
    np.testing.assert_array_equal(h.starts[0], h.eda.best_key_poses)
    np.testing.assert_allclose(h.start_costs[0], h.eda.best_cost, rtol=COST_RTOL)
    # The elites are the best of the final population, best first.
    population = hybrid_module.final_population(e.EDAQ.from_problem(p), h.eda.final_state)
    pop_cost = np.sort(np.asarray(p.population_cost(population)))
    np.testing.assert_allclose(h.start_costs[1:], pop_cost[: NUM_STARTS - 1], rtol=COST_RTOL)
    # Refinement: each start gets better, and the hybrid returns the best.
    refined = np.asarray(h.refined.cost)
    assert np.all(refined < np.asarray(h.start_costs))
    assert float(h.best_cost) == pytest.approx(refined.min())
    assert float(h.best_cost) < float(h.eda.best_cost)
    assert float(p.cost(h.best_key_poses)) == pytest.approx(float(h.best_cost), rel=COST_RTOL)
    x = np.asarray(h.best_key_poses)
    assert np.all(x >= p.lower - 1e-7) and np.all(x <= p.upper + 1e-7)
    assert set(h.history) == {"eda", "refine"}
    assert h.history["eda"]["best_cost"].shape == (NUM_GENERATIONS,)


def test_hybrid_budget_account_is_consistent():
    h = _hybrid()
    b = h.budget
    ratio = hybrid_module.gradient_cost_ratio(_problem())  # cached: the one hybrid used
    assert b.gradient_cost_ratio == ratio
    assert b.eda_evaluations == NUM_GENERATIONS * 16
    assert b.rank_evaluations == 16  # the final population, ranked once
    assert b.gradient_steps == REFINE_STEPS * NUM_STARTS
    assert b.gradient_equivalents == pytest.approx(REFINE_STEPS * NUM_STARTS * ratio)
    assert b.total_equivalents == pytest.approx(
        b.eda_evaluations + b.rank_evaluations + b.gradient_equivalents
    )
    assert b.num_runs == 1
    again = hybrid_module.count_budget(
        NUM_GENERATIONS, 16, REFINE_STEPS, NUM_STARTS, ratio, rank_evaluations=16
    )
    assert again == b
    assert set(b.as_dict()) >= {"total_equivalents", "gradient_cost_ratio"}


def test_gradient_cost_ratio_is_deterministic():
    """XLA's operation counts: the same on a recount, nearly the same at another batch."""
    p = _problem()
    r1 = hybrid_module.gradient_cost_ratio(p)
    # 18 tangents of the per-gait cost against one fused evaluation
    # (19.2 at the time of writing, docs/differentiable.md).
    assert math.isfinite(r1) and 2.0 < r1 < 100.0
    assert hybrid_module.gradient_cost_ratio(p) == r1
    assert hybrid_module.gradient_cost_ratio(p, refresh=True) == r1
    r2 = hybrid_module.gradient_cost_ratio(p, batch_size=4)
    assert r2 == pytest.approx(r1, rel=0.05)
    with pytest.raises(ValueError, match="batch_size"):
        hybrid_module.gradient_cost_ratio(p, batch_size=0)


def test_count_budget_without_refinement_and_bad_input():
    b = hybrid_module.count_budget(100, 16, 0, 0, 2.0)
    assert b.total_equivalents == 1600 and b.gradient_equivalents == 0
    with pytest.raises(ValueError, match="ratio"):
        hybrid_module.count_budget(100, 16, 10, 1, -1.0)
    with pytest.raises(ValueError, match="num_generations"):
        hybrid_module.count_budget(-1, 16, 10, 1, 2.0)


def test_hybrid_rejects_bad_num_refine():
    p = _problem()
    with pytest.raises(ValueError, match="num_refine"):
        hybrid_module.hybrid(p, jax.random.key(0), num_generations=1, num_refine=17)


# experiments/refine_check.py ---------------------------------------------


def _load_refine_check():
    path = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "refine_check.py"
    spec = importlib.util.spec_from_file_location("refine_check", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_refine_check_at_tiny_size():
    rc = _load_refine_check()
    out = rc.run_refine_check(
        num_seeds=1, num_generations=NUM_GENERATIONS, refine_steps=REFINE_STEPS, problem=_problem()
    )
    assert out["num_seeds"] == 1 and len(out["eda_cost"]) == 1
    assert out["num_lowered"] == int(out["refined_cost"][0] < out["eda_cost"][0])
    assert out["num_lowered"] == 1
    assert out["hybrid_cost"][0] <= out["refined_cost"][0]
    assert out["budget_per_seed"]["eda_evaluations"] == NUM_GENERATIONS * 16


def test_refine_choice_table_at_tiny_size():
    rc = _load_refine_check()
    rows = rc.run_choice_table(
        refine_steps=REFINE_STEPS, problem=_problem(), schedules=(None, 1e-3), starts=_starts(2)
    )
    assert [(r["parameterization"], r["penalty_schedule"]) for r in rows] == [
        ("clip", None),
        ("clip", 1e-3),
        ("sigmoid", None),
        ("sigmoid", 1e-3),
    ]
    for r in rows:
        assert r["num_lowered"] == NUM_STARTS and r["median_cost"] <= r["max_cost"]


def test_refine_optimizer_table_at_tiny_size():
    """Adam and L-BFGS on the same starts; L-BFGS's line-search trials are counted."""
    rc = _load_refine_check()
    rows = rc.run_optimizer_table(refine_steps=REFINE_STEPS, problem=_problem(), starts=_starts(2))
    assert [r["optimizer"] for r in rows] == ["adam(0.02)", "lbfgs()"]
    adam, lbfgs = rows
    assert adam["value_and_grads_per_start"] == REFINE_STEPS
    assert lbfgs["value_and_grads_per_start"] > REFINE_STEPS  # the zoom line search's trials
    for r in rows:
        assert r["num_lowered"] >= 1 and r["median_cost"] <= r["max_cost"]


def test_gradient_cost_ratio_methods():
    """The optimised programs' count and the measured ratio: positive, cached, and
    the compiled count above the lowered one where XLA's fusion recomputes shared
    values; with XLA:CPU's multi-output fusion (``EDAQ_JAX_XLA_FLAGS=1``:
    tests/test_xla_flags.py) it computes each once, and the counts are close."""
    p = _problem()
    lowered = hybrid_module.gradient_cost_ratio(p, batch_size=4)
    compiled = hybrid_module.gradient_cost_ratio(p, batch_size=4, method="compiled")
    assert math.isfinite(compiled) and compiled > 0.0
    if "xla_cpu_use_multi_output_fusion" in os.environ.get("XLA_FLAGS", ""):
        assert 0.8 * lowered < compiled < 1.2 * lowered, (compiled, lowered)
    else:
        assert compiled > lowered, (compiled, lowered)
    assert hybrid_module.gradient_cost_ratio(p, batch_size=4, method="compiled") == compiled
    measured = hybrid_module.gradient_cost_ratio(p, batch_size=4, method="measured", repeats=3)
    assert math.isfinite(measured) and measured > 0.0
    with pytest.raises(ValueError, match="method = 'wall'"):
        hybrid_module.gradient_cost_ratio(p, method="wall")
    with pytest.raises(ValueError, match="repeats"):
        hybrid_module.gradient_cost_ratio(p, method="measured", repeats=0)
