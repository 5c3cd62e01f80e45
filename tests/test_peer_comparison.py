"""experiments/peer_comparison.py at small size, and the coupled problems it adds."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from edaq_jax.strategies.synthetic import (
    COUPLED_PROBLEMS,
    SyntheticProblem,
    _targets,
    grid_optimum,
)

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "experiments"))
import peer_comparison  # noqa: E402


@pytest.mark.parametrize(
    ("name", "optimum"),
    [("chain-rosenbrock", np.full((3, 6), 0.75)), ("chain-ellipsoid", _targets())],
)
def test_coupled_problems_have_their_stated_optimum(name, optimum):
    problem = SyntheticProblem(name)
    assert float(problem.cost(jnp.asarray(optimum, jnp.float32))) == pytest.approx(0.0, abs=1e-9)
    rng = np.random.default_rng(0)
    batch = jnp.asarray(rng.uniform(size=(8, 3, 6)), jnp.float32)
    cost, aux = problem.population_cost_and_aux(batch)
    assert np.all(np.asarray(cost) > 0)
    np.testing.assert_allclose(np.asarray(aux["local_cost"]).sum(axis=(1, 2)), cost, rtol=1e-5)
    # Coupled: moving pose 1 alone changes the terms of pose 2.
    moved = batch.at[:, 0, :].add(0.01)
    local = np.asarray(problem.population_cost_and_aux(moved)[1]["local_cost"])
    assert np.any(local[:, 1] != np.asarray(aux["local_cost"])[:, 1])


def test_grid_optimum_refuses_the_coupled_problems():
    for name in COUPLED_PROBLEMS:
        with pytest.raises(ValueError, match="grid_optimum: name"):
            grid_optimum(name)


def test_run_comparison_small(tmp_path):
    """Two seeds, a tiny budget with two splits, on the gait and a coupled problem:
    the split with the lower median is kept, the tests against CMA-ES are there, and
    the gait's rows count dense-feasible seeds.  B3's first split is B1's, so its
    cells come from the store (12 cells run, not 18: each is a compile)."""
    budgets = {"B1": ((8, 2),), "B3": ((8, 2), (16, 2))}
    result = peer_comparison.run_comparison(
        seeds=2,
        problems=("gait", "chain-ellipsoid"),
        strategies=("edaq:pooled", "edaq_chain", "cmaes"),
        budgets=budgets,
        out=tmp_path,
        log=lambda _: None,
    )
    rows = {(r["problem"], r["budget"], r["strategy"]): r for r in result["rows"]}
    assert len(rows) == 2 * 2 * 3
    for key, row in rows.items():
        assert row["q25"] <= row["median"] <= row["q75"]
        assert (key[2] == "cmaes") == ("p_less_than_cmaes" not in row)
        assert ("dense_feasible" in row) == (key[0] == "gait")
    assert rows[("gait", "B3", "cmaes")]["split"] in ("8x2", "16x2")
    assert result["best_form"] in ("edaq:pooled", "edaq_chain")
    assert any("p_holm" in r for r in result["rows"])
    saved = json.loads((tmp_path / "peers.json").read_text())
    assert saved["best_form"] == result["best_form"]
    assert "| problem | budget |" in (tmp_path / "peers.md").read_text()
    assert (tmp_path / "peers.csv").read_text().startswith("budget,")


def test_cells_are_stored_shared_and_resumed(tmp_path, monkeypatch):
    """A split two budgets share runs once, and a second call with the same out
    takes every cell from out/cells/ (an interrupted comparison resumes)."""
    calls = []
    real = peer_comparison.run_cell

    def counting(strategy, problem, keys, generations):
        calls.append((type(strategy).__name__, strategy.population_size, generations))
        return real(strategy, problem, keys, generations)

    monkeypatch.setattr(peer_comparison, "run_cell", counting)
    budgets = {"B2": ((8, 2),), "B3": ((8, 2), (4, 4))}
    kwargs = dict(seeds=2, problems=("chain-ellipsoid",), strategies=("cmaes",), log=lambda _: None)
    first = peer_comparison.run_comparison(budgets=budgets, out=tmp_path, **kwargs)
    assert calls == [("CMAES", 8, 2), ("CMAES", 4, 4)]
    assert len(list((tmp_path / "cells").glob("*.npz"))) == 2
    calls.clear()
    again = peer_comparison.run_comparison(budgets=budgets, out=tmp_path, **kwargs)
    assert calls == []
    assert [r["median"] for r in again["rows"]] == [r["median"] for r in first["rows"]]
