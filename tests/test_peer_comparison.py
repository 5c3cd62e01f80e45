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
    """Two seeds, two budgets of one tiny split, on the gait and a coupled problem:
    the best EDA_Q form is the one of the lower gait median at B2, the tests against
    CMA-ES are there, and the gait's rows count dense-feasible seeds.  B2's split is
    B1's, so its cells come from the store (6 cells run, not 12: each is a compile).
    The choice among a budget's splits is test_cells_are_stored_shared_and_resumed's,
    on the coupled problem (a second split here was 6 more compiles, 3 of the gait's:
    about half of this test's 273 s at load 5-6)."""
    budgets = {"B1": ((8, 2),), "B2": ((8, 2),)}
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
    assert {row["split"] for row in rows.values()} == {"8x2"}
    forms = ("edaq:pooled", "edaq_chain")
    assert result["best_form"] == min(forms, key=lambda s: rows[("gait", "B2", s)]["median"])
    assert any("p_holm" in r for r in result["rows"])
    saved = json.loads((tmp_path / "peers.json").read_text())
    assert saved["best_form"] == result["best_form"]
    assert "| problem | budget |" in (tmp_path / "peers.md").read_text()
    assert (tmp_path / "peers.csv").read_text().startswith("budget,")


def test_cells_are_stored_shared_and_resumed(tmp_path, monkeypatch):
    """A split two budgets share runs once, a budget of two splits keeps the one of
    the lower median, and a second call with the same out takes every cell from
    out/cells/ (an interrupted comparison resumes)."""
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
    median = {}
    for split in ("8x2", "4x4"):
        with np.load(tmp_path / "cells" / f"chain-ellipsoid__cmaes__{split}__2seeds.npz") as cell:
            median[split] = np.median(cell["best_cost"])
    (b3,) = [r for r in first["rows"] if r["budget"] == "B3"]
    assert b3["split"] == ("4x4" if median["4x4"] < median["8x2"] else "8x2")  # a tie: the first
    calls.clear()
    again = peer_comparison.run_comparison(budgets=budgets, out=tmp_path, **kwargs)
    assert calls == []
    assert [r["median"] for r in again["rows"]] == [r["median"] for r in first["rows"]]


def test_stored_only_reports_what_ran_and_runs_nothing(tmp_path, monkeypatch):
    """``stored_only`` reads out/cells and runs no cell: a budget with a split not
    yet run is left out (B3 is a choice among its splits), the cells not run are
    listed, and the Holm correction counts each test not run as p = 1."""
    kwargs = dict(seeds=2, problems=("chain-ellipsoid",), log=lambda _: None)
    kwargs["strategies"] = ("edaq_chain", "cmaes")
    budgets = {"B2": ((8, 2),), "B3": ((8, 2), (4, 4))}
    full = peer_comparison.run_comparison(budgets=budgets, out=tmp_path, **kwargs)
    (tmp_path / "cells" / "chain-ellipsoid__cmaes__4x4__2seeds.npz").unlink()

    def refuse(*args):
        raise AssertionError("stored_only ran a cell")

    monkeypatch.setattr(peer_comparison, "run_cell", refuse)
    part = peer_comparison.run_comparison(budgets=budgets, out=tmp_path, stored_only=True, **kwargs)
    assert part["not_run"] == [("chain-ellipsoid", "cmaes", 4, 4)]
    rows = {(r["problem"], r["budget"], r["strategy"]): r for r in part["rows"]}
    assert ("chain-ellipsoid", "B3", "cmaes") not in rows
    b3 = rows[("chain-ellipsoid", "B3", "edaq_chain")]  # its splits ran; CMA-ES's did not
    assert "p_less_than_cmaes" not in b3 and "p_holm" not in b3
    before = {(r["budget"], r["strategy"]): r["median"] for r in full["rows"]}
    assert rows[("chain-ellipsoid", "B2", "cmaes")]["median"] == before[("B2", "cmaes")]
    b2 = rows[("chain-ellipsoid", "B2", "edaq_chain")]
    assert b2["p_holm"] == pytest.approx(min(1.0, 2 * b2["p_less_than_cmaes"]))
    block = (tmp_path / "peers.md").read_text()
    assert "cells not run yet: 1, listed below" in block
    assert "Not run yet: chain-ellipsoid 4x4 (cmaes)." in block
    with pytest.raises(ValueError, match="stored_only = True: needs out"):
        peer_comparison.run_comparison(budgets=budgets, stored_only=True, **kwargs)
