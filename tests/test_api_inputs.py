"""The API refuses what the tools and ``optimize_sweep`` refuse (issue 31, item 13).

``optimize``, ``refine``, ``hybrid``, the strategies' constructors and
``from_*`` builders, ``GaitProblem``, ``GaitSpec`` and ``BipedModel`` raise a
``TypeError`` for a value of the wrong type and a ``ValueError`` for one out
of range, each naming the field, the value and what is allowed.  Every case
raises before anything is compiled, so this file runs in seconds.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from edaq_jax import GaitProblem, optimize, optimize_sweep
from edaq_jax._checks import FieldTypeError, check_count, check_size
from edaq_jax.biped.cost import CostWeights
from edaq_jax.biped.gait import GaitSpec
from edaq_jax.biped.model import BipedModel
from edaq_jax.io.config import library_error
from edaq_jax.search.hybrid import hybrid
from edaq_jax.search.refine import refine
from edaq_jax.search.sweep_table import check_params, make_run_table
from edaq_jax.strategies import EDAQ, UMDA, GaussianEDA, RandomSearch

PROBLEM = GaitProblem.paper()
EDAQ_PAPER = EDAQ.from_problem(PROBLEM)
KEY = jax.random.key(0)
MIDDLE = (PROBLEM.lower + PROBLEM.upper) / 2
NAN_START = np.where(np.eye(3, 6, dtype=bool), np.nan, MIDDLE)  # nan at [0, 0]


def _params(**changes):
    return dataclasses.replace(EDAQ_PAPER.default_params(), **changes)


def _expect(fn, error, *fragments):
    with pytest.raises(error) as info:
        fn()
    message = str(info.value)
    for fragment in fragments:
        assert fragment in message, (fragment, message)


# optimize and optimize_sweep: the same checks -------------------------------

BAD_PARAMS = [
    # (changes, error, fragments): what optimize_sweep's grid check refuses
    ({"alpha": math.nan}, ValueError, ("alpha = nan", "(0, 1]")),
    ({"alpha": 5.0}, ValueError, ("alpha = 5.0", "(0, 1]")),
    ({"alpha": jnp.asarray(5.0)}, ValueError, ("alpha = 5.0", "(0, 1]")),
    ({"alpha": 0.1 + 0.2j}, TypeError, ("alpha = (0.1+0.2j)", "a number in (0, 1]")),
    ({"alpha": jnp.asarray(0.1 + 0j)}, TypeError, ("alpha", "complex64")),
    ({"alpha": None}, TypeError, ("alpha = None", "a number in (0, 1]")),
    ({"alpha": "a"}, TypeError, ("alpha = 'a'", "a number in (0, 1]")),
    ({"alpha": True}, TypeError, ("alpha = True", "a number")),
    ({"gamma": -0.5}, ValueError, ("gamma = -0.5", "[0, 1]")),
    ({"w_f": math.inf}, ValueError, ("w_f = inf", "[0, inf)")),
    ({"alpha": jnp.asarray([0.1, 0.2])}, ValueError, ("alpha has shape (2,)", "()")),
]


@pytest.mark.parametrize(("changes", "error", "fragments"), BAD_PARAMS)
def test_optimize_checks_params_as_the_sweep_does(changes, error, fragments):
    params = _params(**changes)
    _expect(lambda: optimize(EDAQ_PAPER, PROBLEM, KEY, params, 1), error, *fragments)


@pytest.mark.parametrize(("changes", "error", "fragments"), BAD_PARAMS)
def test_optimize_sweep_checks_its_base_params(changes, error, fragments):
    params = _params(**changes)
    _expect(
        lambda: optimize_sweep(EDAQ_PAPER, PROBLEM, 2, None, 1, params=params),
        error,
        *fragments,
    )


@pytest.mark.parametrize("value", [math.nan, 5.0, 0.1 + 0.2j])
def test_the_sweep_grid_refuses_what_optimize_refuses(value):
    with pytest.raises(ValueError, match="alpha"):
        optimize_sweep(EDAQ_PAPER, PROBLEM, 2, {"alpha": [value]}, 1)


@pytest.mark.parametrize(
    ("num", "error"), [(0, ValueError), (-1, ValueError), (2.0, TypeError), ("3", TypeError)]
)
def test_num_generations_at_least_one(num, error):
    _expect(
        lambda: optimize(EDAQ_PAPER, PROBLEM, KEY, None, num),
        error,
        f"num_generations = {num!r}",
        "an integer >= 1",
    )


def test_params_of_another_strategy_are_a_type_error():
    umda = UMDA.from_problem(PROBLEM).default_params()
    _expect(
        lambda: optimize(EDAQ_PAPER, PROBLEM, KEY, umda, 1),
        TypeError,
        "params = UMDAParams(",
        "must be EDAQParams",
    )


@pytest.mark.parametrize(
    ("call", "fragments"),
    [
        (lambda: optimize(EDAQ_PAPER, None, KEY), ("problem = None", "GaitProblem")),
        (lambda: optimize("edaq", PROBLEM, KEY), ("strategy = 'edaq'", "EDAQ.from_problem")),
        (lambda: optimize(EDAQ, PROBLEM, KEY), ("strategy = <class", "strategy object")),
        (lambda: optimize_sweep("edaq", PROBLEM, 2), ("strategy = 'edaq'",)),
        (lambda: optimize_sweep(EDAQ_PAPER, None, 2), ("problem = None",)),
        (lambda: GaitProblem.create(model="x"), ("GaitProblem.model = 'x'", "BipedModel")),
        (lambda: GaitProblem.create(gait=3), ("GaitProblem.gait = 3", "GaitSpec")),
        (lambda: GaitProblem.create(weights={}), ("GaitProblem.weights = {}", "CostWeights")),
        (lambda: GaitProblem(None, None, None), ("GaitProblem.model = None", "BipedModel")),
        (lambda: EDAQ.from_problem(None), ("problem = None", "lower and upper")),
        (lambda: UMDA.from_problem("paper"), ("problem = 'paper'",)),
        (lambda: EDAQ("a", "b"), ("EDAQ.lower = 'a'", "real (Nm, Nq) or (D,) array")),
        (lambda: EDAQ.from_bounds(None, None), ("EDAQ.lower = None",)),
        (lambda: EDAQ(PROBLEM.lower + 0j, PROBLEM.upper), ("EDAQ.lower", "complex128")),
        (lambda: GaussianEDA(PROBLEM.lower, PROBLEM.upper > 0), ("GaussianEDA.upper", "bool")),
        (lambda: RandomSearch(PROBLEM.lower, PROBLEM.upper, "16"), ("population_size = '16'",)),
        (lambda: EDAQ(PROBLEM.lower, PROBLEM.upper, 16, 4.0), ("EDAQ.num_elites = 4.0",)),
        (lambda: GaitSpec(key_pose_samples=None), ("GaitSpec.key_pose_samples = None",)),
        (lambda: GaitSpec(key_pose_samples=(0, 15.0, 17)), ("GaitSpec.key_pose_samples",)),
        (lambda: GaitSpec(num_samples="20"), ("GaitSpec.num_samples = '20'", ">= 4")),
        (lambda: BipedModel(thigh_length_m="0.1"), ("BipedModel.thigh_length_m = '0.1'",)),
        (lambda: CostWeights(tc=None), ("CostWeights.tc = None",)),
    ],
)
def test_wrong_types_are_type_errors_naming_the_field(call, fragments):
    _expect(call, TypeError, *fragments)


def test_complex_bounds_are_refused_without_a_warning():
    """Complex bounds were cast to real with a ComplexWarning; now a TypeError, no warning."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(TypeError, match="complex"):
            EDAQ(PROBLEM.lower + 0j, PROBLEM.upper + 0j)


# refine and hybrid ----------------------------------------------------------


@pytest.mark.parametrize(
    ("starts", "error", "fragments"),
    [
        (
            np.where(np.eye(3, 6, dtype=bool), np.nan, MIDDLE),
            ValueError,
            ("key_poses[0, 0]", "nan"),
        ),
        (np.full((2, 3, 6), np.inf), ValueError, ("key_poses[0, 0, 0]", "inf")),
        (MIDDLE + 7.0, ValueError, ("key_poses[0, 0]", "one full turn")),
        (MIDDLE + 0j, TypeError, ("key_poses", "complex")),
        (MIDDLE > 0, TypeError, ("key_poses", "boolean")),
        (np.full((3, 6), "a"), TypeError, ("key_poses", "non-numeric")),
    ],
)
def test_refine_refuses_non_finite_complex_and_boolean_starts(starts, error, fragments):
    _expect(lambda: refine(PROBLEM, starts, steps=3), error, *fragments)


@pytest.mark.parametrize(
    ("call", "error", "fragments"),
    [
        (lambda: refine(None, MIDDLE), TypeError, ("problem = None", "GaitProblem")),
        (lambda: refine(PROBLEM, MIDDLE, steps=0), ValueError, ("steps = 0", ">= 1")),
        (lambda: refine(PROBLEM, MIDDLE, steps="5"), TypeError, ("steps = '5'",)),
        (lambda: hybrid(None, KEY), TypeError, ("problem = None", "GaitProblem")),
        (lambda: hybrid(PROBLEM, KEY, "edaq"), TypeError, ("strategy = 'edaq'",)),
        (lambda: hybrid(PROBLEM, KEY, num_generations=0), ValueError, ("num_generations = 0",)),
        (
            lambda: hybrid(PROBLEM, KEY, params=_params(alpha=math.nan)),
            ValueError,
            ("alpha = nan", "(0, 1]"),
        ),
        (
            lambda: hybrid(PROBLEM, KEY, params=UMDA.from_problem(PROBLEM).default_params()),
            TypeError,
            ("must be EDAQParams",),
        ),
        (lambda: hybrid(PROBLEM, KEY, refine_steps=-1), ValueError, ("refine_steps = -1",)),
        (lambda: hybrid(PROBLEM, KEY, refine_steps=1.5), TypeError, ("refine_steps = 1.5",)),
    ],
)
def test_refine_and_hybrid_check_their_arguments(call, error, fragments):
    _expect(call, error, *fragments)


# optimize_sweep's own sizes and seeds ---------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "error", "fragments"),
    [
        ({"batch_size": 0}, ValueError, ("batch_size = 0", "an integer >= 1")),
        ({"batch_size": "4"}, TypeError, ("batch_size = '4'",)),
        ({"max_memory_bytes": math.nan}, ValueError, ("max_memory_bytes = nan", "> 0")),
        ({"max_memory_bytes": -1}, ValueError, ("max_memory_bytes = -1", "> 0")),
        ({"max_memory_bytes": 0}, ValueError, ("max_memory_bytes = 0",)),
        ({"max_memory_bytes": "8e9"}, TypeError, ("max_memory_bytes = '8e9'",)),
    ],
)
def test_sweep_sizes(kwargs, error, fragments):
    _expect(lambda: optimize_sweep(EDAQ_PAPER, PROBLEM, 2, None, 1, **kwargs), error, *fragments)


@pytest.mark.parametrize(
    ("seeds", "fragments"),
    [([1, 1], ("seeds[1] = 1", "distinct")), ((3, 5, 7, 5), ("seeds[3] = 5", "seeds[1]"))],
)
def test_repeated_seeds_are_refused(seeds, fragments):
    _expect(lambda: optimize_sweep(EDAQ_PAPER, PROBLEM, seeds, None, 1), ValueError, *fragments)


def test_distinct_seeds_make_the_table_asked_for():
    table = make_run_table(EDAQ_PAPER, [5, 3, 9])
    assert table.seeds.tolist() == [5, 3, 9]


# What is allowed still passes -----------------------------------------------


def test_valid_params_pass_and_none_gives_the_defaults():
    params = _params(alpha=0.5, gamma=jnp.asarray(0.0), w_f=np.float64(2.0), epsilon=1)
    assert check_params(EDAQ_PAPER, params) is params
    default = check_params(EDAQ_PAPER, None)
    assert float(default.alpha) == pytest.approx(0.1)


def test_traced_params_are_not_checked():
    """The sweep vmaps over params: a traced alpha has no value to check."""

    def lane(alpha):
        return check_params(EDAQ_PAPER, _params(alpha=alpha)).alpha

    out = jax.vmap(lane)(jnp.asarray([0.1, 0.2]))
    np.testing.assert_allclose(np.asarray(out), [0.1, 0.2], rtol=1e-6)


def test_long_links_are_allowed():
    """No upper bound on a length: the physics holds at any scale (docs/model.md)."""
    model = BipedModel(thigh_length_m=10.0)
    assert GaitProblem.create(model=model).model.thigh_length_m == 10.0
    with pytest.raises(ValueError, match="thigh_length_m = 0.0"):
        BipedModel(thigh_length_m=0.0)


def test_create_defaults_only_what_is_none():
    problem = GaitProblem.create(gait=GaitSpec(period_s=2.0))
    assert problem.gait.period_s == 2.0 and problem.model == BipedModel.paper()


# The checks and the tools -----------------------------------------------------


def test_a_type_error_is_also_the_value_error_the_tools_convert():
    """The tools turn library ValueErrors into their one-line error; type errors too."""
    with pytest.raises(FieldTypeError) as info:
        optimize(EDAQ_PAPER, PROBLEM, KEY, _params(alpha="a"), 1)
    assert isinstance(info.value, TypeError) and isinstance(info.value, ValueError)
    line = library_error(info.value, "alpha", "a number")
    assert line.field == "alpha" and "(0, 1]" in str(line)


@pytest.mark.parametrize(
    ("call", "error", "text"),
    [
        (lambda: check_count("n", True), TypeError, "n = True: must be an integer >= 1"),
        (lambda: check_count("n", np.int64(2), 3), ValueError, "n = 2: must be an integer >= 3"),
        (lambda: check_size("m", math.inf, "bytes"), ValueError, "m = inf: must be a finite"),
        (lambda: check_size("m", None, "bytes"), TypeError, "m = None: must be a finite"),
    ],
)
def test_the_shared_checks(call, error, text):
    _expect(call, error, text)
    assert check_count("n", np.int32(3), 3) == 3 and check_size("m", 8e9, "bytes") == 8 * 10**9
