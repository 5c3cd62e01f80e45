"""docs/architecture.md stays true: its paths exist and its "first change"
walkthrough (adding a constraint end to end) names every place a
constraint lives.

The walkthrough is checked the way a reviewer would check a new constraint:
every constraint the dense check has today must be present in each place
the walkthrough lists.  A constraint added without one of them, or a
refactor that moves one of those places without updating the walkthrough,
fails here.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import edaq_jax as e
from edaq_jax.biped import cost, reference_numpy
from edaq_jax.biped.gait import GaitSpec

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "architecture.md"


def _doc() -> str:
    return DOC.read_text()


def test_every_path_the_doc_names_exists() -> None:
    paths = set(re.findall(r"`((?:edaq_jax/|tests/|docs/)?[\w/]+\.(?:py|md))`", _doc()))
    paths |= set(re.findall(r"\b((?:tests|docs)/[\w/]+\.(?:py|md))", _doc()))
    assert len(paths) > 15
    missing = []
    for p in sorted(paths):
        candidates = [ROOT / p, ROOT / "edaq_jax" / p]
        if not any(c.exists() for c in candidates):
            missing.append(p)
    assert missing == []


def test_every_package_folder_is_in_the_doc() -> None:
    package = Path(e.__file__).parent
    folders = sorted(p.name for p in package.iterdir() if (p / "__init__.py").exists())
    assert folders == ["biped", "cli", "io", "search", "strategies"]
    for name in folders:
        assert f"`edaq_jax/{name}/`" in _doc(), name


@pytest.mark.parametrize("folder", ["io", "search"])
def test_every_module_of_io_and_search_is_in_the_doc(folder: str) -> None:
    """The table names each module of the two folders the run's pieces live in,
    so a renamed or new module there shows up in the doc."""
    package = Path(e.__file__).parent / folder
    modules = sorted(p.stem for p in package.glob("*.py") if p.stem != "__init__")
    row = next(line for line in _doc().splitlines() if line.startswith(f"| `edaq_jax/{folder}/`"))
    assert [m for m in modules if f"`{m}`" not in row] == []


def _dense_margins_keys(problem: e.GaitProblem) -> set[str]:
    """The constraint names constraint_margins returns (traced, not compiled)."""
    kp = (problem.lower + problem.upper) / 2
    x = jnp.asarray(kp)[..., None]  # (3, 6, 1): one gait, batch last

    def margins(x):
        t = cost.gait_terms(problem.model, problem.gait, x, dense=True)
        return cost.constraint_margins(problem.model, problem.gait, t, x)

    return set(jax.eval_shape(margins, x))


def test_every_dense_constraint_is_in_each_place_the_walkthrough_lists() -> None:
    p = e.GaitProblem.paper()
    names = cost.DENSE_CONSTRAINTS
    assert set(cost.CONSTRAINTS) < set(names)
    # 3. its scale
    assert set(cost.violation_scales(p.model, p.gait)) == set(names)
    # 4. its weight: CostWeights.<name in lower case>, read by penalty()
    weight_fields = {f.name for f in dataclasses.fields(cost.CostWeights)}
    for name in names:
        assert name.lower() in weight_fields, name
        assert p.weights.penalty(name) == getattr(p.weights, name.lower())
    # 5. its signed margin
    assert _dense_margins_keys(p) == set(names)
    # 6. the independent check: the NumPy reference has the violation and scale
    kp = np.asarray((p.lower + p.upper) / 2, dtype=np.float64)
    ref = reference_numpy.reference_evaluate(
        kp, p.model, p.gait, points_per_step=p.gait.num_samples
    )
    assert set(ref["violations"]) == set(names)
    assert set(ref["constraint_scales"]) == set(names)
    # 7. the docs: a row of docs/model.md's constraint table
    model_md = (ROOT / "docs" / "model.md").read_text()
    for name in names:
        assert re.search(rf"^\| {name} \|", model_md, re.M), name


def test_the_walkthrough_names_the_functions_it_asks_to_change() -> None:
    doc = _doc()
    section = doc[doc.index("## A first change") :]
    for name in ("gait_terms", "violation_scales", "constraint_margins"):
        assert f"`{name}`" in section
        assert callable(getattr(cost, name)), name
    assert "GaitSpec._POSITIVE" in section and "torso_pitch_limit_rad" in GaitSpec._POSITIVE
    assert "weights.penalty(K)" in section
