"""experiments/dense_search.py at tiny size (2 seeds, 8 x 2)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import edaq_jax as e

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "experiments"))
import dense_search  # noqa: E402

# The judged paper cost is the population path's, the search's the same path
# inside the run: equal up to float32 rounding of the batch layout.
_COST_RTOL = 1e-5


def test_run_dense_search_small(tmp_path):
    """Every arm runs; a cell's judgement is the paper cost and the dense check of
    the stored search best; the paper arms' search best cost is that paper cost."""
    result = dense_search.run_dense_search(
        seeds=2, population_size=8, generations=2, strategies=("cmaes",), out=tmp_path,
        log=lambda _: None,
    )  # fmt: skip
    rows = {(r["strategy"], r["arm"]): r for r in result["rows"]}
    assert set(rows) == {("cmaes", arm) for arm in dense_search.ARMS}
    paper, dense = e.GaitProblem.paper(), e.GaitProblem.dense()
    for arm, (cost, _) in dense_search.ARMS.items():
        row = rows[("cmaes", arm)]
        assert row["seeds"] == 2 and 0 <= row["dense_feasible"] <= 2
        assert row["q25"] <= row["median"] <= row["q75"]
        with np.load(tmp_path / "cells" / f"cmaes__{arm}__8x2__2seeds.npz") as f:
            best, best_cost = f["best_key_poses"], f["best_cost"]
            judged, feasible = f["paper_cost"], f["dense_feasible"]
        told = paper if cost == "paper" else dense
        for x, c, j, ok in zip(best, best_cost, judged, feasible, strict=True):
            report = told.evaluate(jnp.asarray(x))
            np.testing.assert_allclose(c, float(report.cost), rtol=_COST_RTOL)
            np.testing.assert_allclose(j, float(paper.cost(jnp.asarray(x))), rtol=_COST_RTOL)
            assert bool(ok) == bool(report.dense_feasible)
        assert row["median"] == pytest.approx(float(np.median(judged)))
    saved = json.loads((tmp_path / "dense_search.json").read_text())
    assert len(saved["rows"]) == 4 and saved["seeds"] == 2
    assert "| strategy | arm | dense |" in (tmp_path / "dense_search.md").read_text()
    assert (tmp_path / "dense_search.csv").read_text().startswith("arm,")


def test_cells_resume_from_out(tmp_path, monkeypatch):
    """A second call with the same out takes its cells from out/cells/."""
    kwargs = dict(seeds=2, population_size=8, generations=2, arms=("paper-ff",), out=tmp_path)
    first = dense_search.run_dense_search(**kwargs, log=lambda _: None)
    monkeypatch.setattr(dense_search, "run_cell", lambda *a: pytest.fail("ran a stored cell"))
    again = dense_search.run_dense_search(**kwargs, log=lambda _: None)
    assert [r["median"] for r in again["rows"]] == [r["median"] for r in first["rows"]]


def test_cli_help_version_and_bad_names(capsys):
    with pytest.raises(SystemExit) as done:
        dense_search.main(["--help"])
    assert done.value.code == 0 and "--arms" in capsys.readouterr().out
    with pytest.raises(SystemExit) as done:
        dense_search.main(["--version"])
    assert done.value.code == 0 and "edaq_jax" in capsys.readouterr().out
    with pytest.raises(SystemExit) as done:
        dense_search.main(["--arms", "dense-lagrangian"])
    assert done.value.code == 2 and "dense-ff" in capsys.readouterr().err
