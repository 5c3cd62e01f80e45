"""The API's conventions (issue 30, item 5): a batch of keys in ``optimize``,
``from_bounds`` on every strategy, flat 1-D boxes, and the compilation cache
for API and notebook users.

Everything runs on the toy and synthetic problems (programs that compile in
seconds), never the gait problem.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import edaq_jax
from edaq_jax import optimize
from edaq_jax.strategies import CMAES, EDAQ, SNES, UMDA, EDAQChain, GaussianEDA, RandomSearch
from edaq_jax.strategies.synthetic import SyntheticProblem

sys.path.insert(0, str(Path(__file__).parent))
from toy_problem import ToyProblem  # noqa: E402

TOY = ToyProblem()
STRATEGIES = (EDAQ, EDAQChain, UMDA, GaussianEDA, RandomSearch, CMAES, SNES)
G = 3
S = 4
# A batch of keys is one vmapped program.  Measured (toy problem, 3
# generations, 4 keys): EDAQ, UMDA, GaussianEDA, RandomSearch and SNES lanes
# are bitwise the single runs; CMA-ES (3.8e-5 relative) and EDAQChain (7e-8)
# batch their covariance's matrix products and eigendecomposition, which XLA
# rounds differently from the single run's in float32; a rounding difference
# in a sample moves every later generation a little.
# (Key poses: 1e-5 rad absolute, as a value near 0 has no relative scale.)
_CMA_TOLERANCE = 2e-4


def _lanes_equal_single_runs(strategy, problem, keys, batched, rtol=0.0):
    check = np.testing.assert_array_equal if rtol == 0 else _close(rtol)
    for s in range(keys.shape[0]):
        single = optimize(strategy, problem, keys[s], num_generations=G)
        check(batched.best_cost[s], single.best_cost)
        check(batched.best_key_poses[s], single.best_key_poses)
        for metric, values in single.history.items():
            check(batched.history[metric][s], values, err_msg=metric)


def _close(rtol):
    def check(actual, desired, err_msg=""):
        np.testing.assert_allclose(actual, desired, rtol=rtol, atol=1e-5, err_msg=err_msg)

    return check


# A batch of keys in optimize ------------------------------------------------


@pytest.mark.parametrize("cls, rtol", [(EDAQ, 0.0), (CMAES, _CMA_TOLERANCE)])
def test_a_batch_of_keys_gives_one_lane_per_key(cls, rtol):
    """``optimize(s, p, split(key, S))``: lane s is the single run with key s
    (bitwise for EDA_Q; to rounding for CMA-ES)."""
    strategy = cls.from_problem(TOY)
    keys = jax.random.split(jax.random.key(3), S)
    batched = optimize(strategy, TOY, keys, num_generations=G)
    assert batched.best_cost.shape == (S,)
    assert batched.best_key_poses.shape == (S, 3, 6)
    assert batched.history["best_cost"].shape == (S, G)
    _lanes_equal_single_runs(strategy, TOY, keys, batched, rtol)
    # The lanes differ: each key is a run of its own.
    assert len(set(np.asarray(batched.best_cost).tolist())) > 1


def test_a_batch_of_raw_keys_and_an_eager_report():
    """Raw uint32 keys (S, 2) batch too; the report (SyntheticProblem's is eager
    Python floats) is one per lane, stacked."""
    problem = SyntheticProblem("separable-sphere")
    strategy = UMDA.from_problem(problem)
    keys = jax.random.split(jax.random.PRNGKey(0), S)
    assert keys.shape == (S, 2)
    batched = optimize(strategy, problem, keys, num_generations=G)
    assert batched.report["cost"].shape == (S,)
    np.testing.assert_allclose(batched.report["cost"], batched.best_cost, rtol=1e-6)
    _lanes_equal_single_runs(strategy, problem, keys, batched)


@pytest.mark.parametrize(
    "key, shape",
    [
        (jnp.zeros((2, 2, 2), jnp.uint32), "(2, 2, 2)"),
        (jnp.zeros((3,), jnp.uint32), "(3,)"),
        (jax.random.split(jax.random.key(0), (2, 2)), "(2, 2)"),
    ],
)
def test_a_key_of_another_shape_is_refused(key, shape):
    with pytest.raises(ValueError, match=r"key has shape .*: must be one PRNG key or a batch"):
        optimize(RandomSearch.from_problem(TOY), TOY, key, num_generations=1)
    assert shape


# from_bounds on every strategy, flat boxes ------------------------------------

D = 5
LOWER_FLAT = -2.0 * np.ones(D)
UPPER_FLAT = np.linspace(1.0, 3.0, D)
TARGET = np.linspace(-0.5, 0.7, D)


class FlatSphere:
    """A user's objective on D scalars: populations (N, D), box (D,)."""

    lower, upper = LOWER_FLAT, UPPER_FLAT

    def population_cost_and_aux(self, x):
        return jnp.sum((x - jnp.asarray(TARGET, x.dtype)) ** 2, axis=-1), {}

    def evaluate(self, x):
        return {"cost": jnp.sum((x - jnp.asarray(TARGET, x.dtype)) ** 2)}


class ColumnSphere(FlatSphere):
    """The same objective written on the (D, 1) box every strategy took before."""

    lower, upper = LOWER_FLAT[:, None], UPPER_FLAT[:, None]

    def population_cost_and_aux(self, x):
        return super().population_cost_and_aux(x.reshape(x.shape[0], D))

    def evaluate(self, x):
        return super().evaluate(x.reshape(D))


@pytest.mark.parametrize("cls", STRATEGIES, ids=lambda c: c.__name__)
def test_every_strategy_has_from_bounds_and_takes_a_flat_box(cls):
    """One signature, ``from_bounds(lower, upper, *fields, **keywords)``, as
    ``from_problem``; a (D,) box is the (D, 1) box (the same, equal strategy)."""
    column = cls.from_bounds(LOWER_FLAT[:, None], UPPER_FLAT[:, None], 8)
    flat = cls.from_bounds(LOWER_FLAT, UPPER_FLAT, 8)
    assert flat == column == cls(LOWER_FLAT[:, None], UPPER_FLAT[:, None], 8)
    assert flat.shape == (D, 1)
    assert cls.from_problem(FlatSphere(), 8) == flat
    keyword = cls.from_bounds(LOWER_FLAT, UPPER_FLAT, 8, constraint_handling="feasibility_first")
    assert keyword.constraint_handling == "feasibility_first"


@pytest.mark.parametrize("cls", [EDAQ, UMDA, CMAES], ids=lambda c: c.__name__)
def test_a_flat_box_gives_the_column_box_results(cls):
    """Bitwise: the strategy is the same and the problem sees its own shape, so
    the runs are the same program up to a reshape of the population."""
    key = jax.random.key(1)
    flat = optimize(cls.from_bounds(LOWER_FLAT, UPPER_FLAT, 8), FlatSphere(), key, None, G)
    column = optimize(cls.from_problem(ColumnSphere(), 8), ColumnSphere(), key, None, G)
    assert flat.best_key_poses.shape == (D,)  # the problem's shape, not the strategy's
    np.testing.assert_array_equal(flat.best_key_poses, column.best_key_poses.reshape(D))
    np.testing.assert_array_equal(flat.best_cost, column.best_cost)
    np.testing.assert_array_equal(flat.report["cost"], column.report["cost"])
    for metric in column.history:
        np.testing.assert_array_equal(flat.history[metric], column.history[metric], metric)
    # The report is of the best gait, handed over in the problem's shape.
    np.testing.assert_allclose(flat.report["cost"], flat.best_cost, rtol=1e-6)


def test_a_flat_box_in_a_sweep_and_a_batch_of_keys():
    problem = FlatSphere()
    strategy = RandomSearch.from_problem(problem, 8)
    swept = edaq_jax.optimize_sweep(strategy, problem, 3, None, G)
    assert swept.best_key_poses.shape == (3, D)
    seeds = jax.vmap(jax.random.key)(jnp.arange(3))  # the sweep's keys, key(seed)
    batched = optimize(strategy, problem, seeds, None, G)
    assert batched.best_key_poses.shape == (3, D)
    # RandomSearch's draws need no cost, so the lanes are bitwise the sweep's.
    np.testing.assert_array_equal(batched.best_key_poses, swept.best_key_poses)


@pytest.mark.parametrize(
    "lower, upper, fragment",
    [
        (np.zeros((2, 2, 2)), np.ones((2, 2, 2)), "must be 2-D (key poses, joints) or a flat (D,)"),
        (np.zeros(3), np.ones(4), "upper has shape (4, 1): must equal lower's shape (3, 1)"),
        (np.ones(3), np.zeros(3), "must have lower < upper"),
    ],
)
def test_bad_flat_boxes_are_refused(lower, upper, fragment):
    with pytest.raises(ValueError) as info:
        UMDA.from_bounds(lower, upper)
    assert fragment in str(info.value)
    assert "UMDA." in str(info.value)


def test_a_strategy_of_another_length_is_refused_for_a_flat_box():
    with pytest.raises(ValueError, match=r"bounds shape \(5,\) \(as \(5, 1\)\)"):
        optimize(UMDA.from_bounds(np.zeros(4), np.ones(4)), FlatSphere(), jax.random.key(0))


# The compilation cache for API and notebook users -----------------------------

_CACHE_SCRIPT = """
import json, os, sys
import jax, jax.numpy as jnp
import edaq_jax
from edaq_jax._checks import FieldTypeError

tmp = sys.argv[1]
out = {}
out["default"] = edaq_jax.enable_compile_cache()  # EDAQ_JAX_COMPILE_CACHE names tmp/env
folder = os.path.join(tmp, "cache")
out["returned"] = edaq_jax.enable_compile_cache(folder)
out["config_dir"] = jax.config.jax_compilation_cache_dir
out["enabled"] = jax.config.jax_enable_compilation_cache
# A compiled program lands in the folder (every program, for the check).
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
jax.jit(lambda x: jnp.sin(x) * 3.0)(jnp.arange(7.0)).block_until_ready()
out["files"] = len(os.listdir(folder))
open(os.path.join(tmp, "a_file"), "w").close()
errors = []
for bad in (os.path.join(tmp, "a_file"), os.path.join(tmp, "a_file", "below"), 3):
    try:
        edaq_jax.enable_compile_cache(bad)
    except (ValueError, FieldTypeError) as exc:
        errors.append([type(exc).__name__, str(exc)])
out["errors"] = errors
out["dir_after_errors"] = jax.config.jax_compilation_cache_dir
print(json.dumps(out))
"""


def test_enable_compile_cache_sets_jax_config_and_refuses_bad_paths(tmp_path):
    """In a subprocess: JAX's cache settings are the whole process's."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["EDAQ_JAX_COMPILE_CACHE"] = str(tmp_path / "env")
    proc = subprocess.run(
        [sys.executable, "-c", _CACHE_SCRIPT, str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["default"] == str(tmp_path / "env")
    assert out["returned"] == out["config_dir"] == str(tmp_path / "cache")
    assert out["enabled"] is True
    assert out["files"] >= 1
    (file_kind, file_text), (below_kind, below_text), (type_kind, type_text) = out["errors"]
    assert file_kind == below_kind == "ValueError" and type_kind == "FieldTypeError"
    assert file_text == (
        f"enable_compile_cache: path = {str(tmp_path / 'a_file')!r}: exists and is not a "
        "folder; allowed: a folder this process can create and write"
    )
    assert "a_file/below" in below_text and "cannot be created" in below_text
    assert type_text.startswith("enable_compile_cache: path = 3: must be a folder")
    assert "\n" not in file_text + below_text + type_text
    assert out["dir_after_errors"] == str(tmp_path / "cache")  # a refusal changes nothing


def test_enable_compile_cache_is_public_and_lazy():
    assert "enable_compile_cache" in edaq_jax.__all__
    from edaq_jax.io.compile_cache import enable_compile_cache

    assert edaq_jax.enable_compile_cache is enable_compile_cache
