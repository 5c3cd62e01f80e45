"""The constrained polish (edaq_jax.search.polish) and the signed constraint rows it uses.

cost.constraint_margins restates the dense check's constraints as signed
rows; the first tests keep it in step with the violations of
cost.gait_terms (the definition the reports and the penalty cost use), so
the two cannot drift apart.  Then the soft minimum's guarantee (never above
the true minimum) and the polish itself on a gait the penalty cost leaves
infeasible on the dense grid.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from edaq_jax import run
from edaq_jax.biped import cost
from edaq_jax.biped.problem import GaitProblem
from edaq_jax.io import results as run_results
from edaq_jax.io import run_settings
from edaq_jax.search import finishing, polish

FIXTURES = Path(__file__).parent / "fixtures"


def _fixture_gait(name: str) -> np.ndarray:
    data = json.loads((FIXTURES / "replay_gaits.json").read_text())
    return np.asarray(data[name]["key_poses_rad"], dtype=np.float64)


def _batch(problem: GaitProblem, n: int, seed: int) -> np.ndarray:
    """(3, 6, n) gaits: the two fixtures, the rest uniform in the bounds."""
    rng = np.random.default_rng(seed)
    lo, hi = problem.lower, problem.upper
    rand = lo + (hi - lo) * rng.uniform(size=(n - 2, 3, 6))
    gaits = np.concatenate([_fixture_gait("walks")[None], _fixture_gait("falls")[None], rand])
    return np.moveaxis(gaits, 0, -1)


def test_rows_are_satisfied_exactly_where_the_violation_is_zero() -> None:
    """Per point and constraint: all rows >= 0 <=> violation 0, and no row deficit above it.

    float64 so that a point on a boundary is not moved across it by
    rounding; the tolerance 1e-12 (in the constraint's unit) covers the
    different order of the same subtractions in the two forms.
    """
    problem = GaitProblem.paper()
    with jax.enable_x64(True):
        batch = jnp.asarray(_batch(problem, 12, seed=0), dtype=jnp.float64)
        t = cost.gait_terms(problem.model, problem.gait, batch, with_impact=False, dense=True)
        rows = cost.constraint_margins(problem.model, problem.gait, t, batch)
        assert tuple(rows) == cost.DENSE_CONSTRAINTS
        satisfied_somewhere = violated_somewhere = 0
        for name, violation in t.violations.items():
            violation = np.asarray(violation)
            stacked = np.stack(
                [np.broadcast_to(np.asarray(r), violation.shape) for r in rows[name]]
            )
            worst = stacked.min(axis=0)  # +inf where no row applies
            deficit = np.maximum(-worst, 0.0)
            np.testing.assert_array_less(deficit, violation + 1e-12, err_msg=name)
            ok_rows = worst >= -1e-12
            ok_violation = violation <= 1e-12
            np.testing.assert_array_equal(ok_rows, ok_violation, err_msg=name)
            satisfied_somewhere += int(ok_violation.any())
            violated_somewhere += int((~ok_violation).any())
    # Both outcomes occur, so the equivalence was tested on both sides.
    assert satisfied_somewhere >= 8 and violated_somewhere >= 8


def test_window_margins_never_exceed_the_hard_minimum() -> None:
    """The soft minimum per sample interval is below the true one, by at most log(per) / beta."""
    problem = GaitProblem.paper()
    gait = problem.gait
    x = jnp.asarray(_fixture_gait("walks"), dtype=jnp.float32)
    soft = np.asarray(polish.window_margins(problem, x))
    t = cost.gait_terms(problem.model, gait, x, with_impact=False, dense=True)
    rows = cost.constraint_margins(problem.model, gait, t, x)
    scales = cost.violation_scales(problem.model, gait)
    hard = []
    for name in cost.DENSE_CONSTRAINTS:
        for r in rows[name]:
            r = np.broadcast_to(
                np.asarray(r, dtype=np.float64) / scales[name], (gait.check_points_per_step,)
            )
            r = np.where(np.isinf(r), polish.INACTIVE, r)
            hard.append(r.reshape(gait.num_samples, gait.checks_per_sample).min(axis=1))
    hard = np.concatenate(hard)
    assert soft.shape == hard.shape == (len(polish.row_names(problem)),)
    bias = np.log(gait.checks_per_sample) / polish.DEFAULT_BETA
    slack = 1e-4 * np.maximum(1.0, np.abs(hard))  # float32 logsumexp
    assert np.all(soft <= hard + slack)
    assert np.all(soft >= hard - bias - slack)
    # This gait (feasible at 20 samples, not on the dense grid) has violated windows.
    assert hard.min() < 0.0


def test_polish_makes_a_dense_infeasible_gait_dense_feasible() -> None:
    """The UMDA + refine fixture misses the dense check (ZMP margin, foot under the floor,
    front sole); the polish ends feasible there with every window at the back-off."""
    problem = GaitProblem.paper()
    start = _fixture_gait("walks")
    before = problem.evaluate(jnp.asarray(start, dtype=jnp.float32))
    assert not bool(before.dense_feasible)
    result = polish.polish(problem, start, max_iterations=200)
    assert result.dense_feasible
    assert result.min_margin >= polish.DEFAULT_BACKOFF - 1e-4
    after = problem.evaluate(jnp.asarray(result.key_poses, dtype=jnp.float32))
    assert bool(after.dense_feasible) and bool(after.feasible)
    assert float(after.dense_zmp_margin_min_m) >= problem.gait.zmp_margin_m
    assert np.isfinite(result.objective) and result.objective > 0.0
    np.testing.assert_array_equal(result.start_key_poses, start)
    assert np.all(result.key_poses >= problem.lower) and np.all(result.key_poses <= problem.upper)


def test_polish_with_its_pass_compiled_in_the_background_is_the_same() -> None:
    """``compiling=CompileInBackground(...)`` (what a run passes) changes nothing in the result;
    a compile started for another beta is refused rather than silently waited for."""
    problem = GaitProblem.paper()
    start = _fixture_gait("walks")
    handle = polish.CompileInBackground(problem, jnp.float32)
    ahead = polish.polish(problem, start, max_iterations=3, compiling=handle)
    plain = polish.polish(problem, start, max_iterations=3)
    np.testing.assert_array_equal(ahead.key_poses, plain.key_poses)
    assert (ahead.objective, ahead.min_margin, ahead.evaluations) == (
        plain.objective,
        plain.min_margin,
        plain.evaluations,
    )
    assert ahead.evaluations > 1  # SLSQP ran
    refused = "compiling was started for beta = 200.0, not 50.0"
    with pytest.raises(ValueError, match=re.escape(refused)):
        polish.polish(problem, start, beta=50.0, compiling=handle)


def test_background_compile_keeps_the_callers_float64_setting_and_raises_its_error(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``jax.enable_x64`` is per thread: the compile thread must see the caller's setting
    (else a float64 run would get a float32 program); an error in it reaches ``result()``."""
    seen = []

    def fake_compile(problem, dtype, beta):
        seen.append((bool(jax.config.jax_enable_x64), jnp.dtype(dtype), beta))
        if beta == 1.0:
            raise RuntimeError("compile failed")

    monkeypatch.setattr(polish, "compile_pass", fake_compile)
    problem = GaitProblem.paper()
    with jax.enable_x64(True):
        polish.CompileInBackground(problem, jnp.float64, beta=3.0).result()
    with jax.enable_x64(False):
        polish.CompileInBackground(problem, jnp.float32, beta=3.0).result()
    assert seen == [(True, jnp.dtype("float64"), 3.0), (False, jnp.dtype("float32"), 3.0)]
    with pytest.raises(RuntimeError, match="compile failed"):
        polish.CompileInBackground(problem, jnp.float32, beta=1.0).result()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"backoff": -0.1}, "backoff = -0.1; allowed: a number in [0, 1)"),
        ({"beta": 0.0}, "beta = 0.0; allowed: a number > 0"),
        ({"tolerance": float("nan")}, "tolerance = nan; allowed: a number > 0"),
        ({"max_iterations": 0}, "max_iterations = 0; allowed: an integer >= 1"),
    ],
)
def test_polish_refuses_bad_options(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=re.escape(message)):
        polish.polish(GaitProblem.paper(), _fixture_gait("walks"), **kwargs)


def test_feasible_depth_is_positive_with_the_default_torso_limit_and_negative_at_0_2() -> None:
    """The set the dense check leaves is thin but not empty at the default torso limit
    (0.35 rad), and empty near these starts at 0.2 rad (docs/walking.md)."""
    problem = GaitProblem.paper()
    start = _fixture_gait("walks")
    # 30 SLSQP iterations: from this start both depths settle within 15 (0.00969
    # and -0.0568, equal to 1e-6 to the default 200 iterations', which end at
    # the iteration limit after about 1,700 evaluations of the dense pass).
    iterations = 30
    depth, deepest, _ = polish.feasible_depth(problem, start, max_iterations=iterations)
    assert 0.0 < depth < 0.1
    margins = np.asarray(polish.window_margins(problem, jnp.asarray(deepest, dtype=jnp.float32)))
    assert margins.min() == pytest.approx(depth, abs=1e-5)
    tight = problem.replace(gait=dataclasses.replace(problem.gait, torso_pitch_limit_rad=0.2))
    assert polish.feasible_depth(tight, start, max_iterations=iterations)[0] < 0.0


def test_run_outcome_takes_the_polished_gait_only_when_it_is_dense_feasible(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """finishing.polish_phase: the fixture gait (dense-infeasible) is replaced by the
    polished one, at a higher penalty cost; a 3-iteration polish of a 4-generation
    paper run is recorded in result.json and the summary but not taken."""
    problem = GaitProblem.paper()
    kp = jnp.asarray(_fixture_gait("walks"), dtype=jnp.float32)
    report = run_results.numpy_report(problem.evaluate(kp))
    run_outcome = run_results.RunOutcome(
        name="edaq",
        history={},
        best_key_poses=np.asarray(kp),
        best_cost=float(report.cost),
        first_best_key_poses=np.asarray(kp),
        report=report,
        first_report=report,
        evaluations=0,
        compile_time_s=0.0,
        run_time_s=0.0,
        settings={"settings": {}, "parameters": {}},
    )
    polished = finishing.polish_phase(
        run_outcome, problem, run_settings.RunConfig(polish_iterations=200)
    )
    info = polished.polish
    assert info["accepted"] and info["dense_feasible"] and not info["dense_feasible_start"]
    assert bool(polished.report.dense_feasible)
    assert (
        polished.best_cost == pytest.approx(info["cost"]) and info["cost"] > run_outcome.best_cost
    )

    out = tmp_path / "run"
    argv = ["--preset", "paper", "--generations", "4", "--polish-iterations", "3"]
    assert run.main([*argv, "--out", str(out)]) == 0
    summary = capsys.readouterr().out
    assert re.search(r"polish \(SLSQP, dense constraints\)\s+\d iterations, not accepted", summary)
    # A 4-generation paper search never finds a dense-feasible gait: the
    # summary says so, for the search's own best and before the polish.
    assert re.search(r"search's best: dense-feasible\s+no\n", summary)
    assert re.search(r"dense-feasible before the polish\s+no\n", summary)
    result = json.loads((out / "result.json").read_text())
    info = result["polish"]
    assert info["max_iterations"] == 3 and info["iterations"] <= 3
    assert not info["accepted"] and not info["dense_feasible"]
    assert result["best_cost"] == pytest.approx(info["cost_start"])
    assert result["config"]["polish_iterations"] == 3
