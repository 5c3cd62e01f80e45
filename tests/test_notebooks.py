"""Every notebook in notebooks/ runs top to bottom in a fresh kernel.

The notebooks are stored without outputs (the README says why); here each is
executed with nbclient in a python3 kernel of this venv, at small size
(EDAQ_NB_SMALL=1, read by each notebook's first code cell) so that the suite
stays fast; any cell error fails the test. The full-size runs (the
notebooks' default sizes, each under 3 minutes on a laptop-class CPU) are
marked slow and run only with EDAQ_FULL=1.

Small runs are compile bound, so the kernels get two speed-ups that change
no result a test checks: XLA's backend optimisation level 0 (compiles about
twice as fast, runs slower: irrelevant at small size) and JAX's persistent
compilation cache under .pytest_cache (a second run skips most compiles).
"""

from __future__ import annotations

import os
import pathlib
import time

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = ROOT / "notebooks"
EXPECTED = (
    "01_paper_reproduction",
    "02_differentiable_cost",
    "03_hybrid_and_sweeps",
    "04_codesign",
)
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
KERNEL = "python3"


def _execute(path: pathlib.Path, workdir: pathlib.Path) -> nbformat.NotebookNode:
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(
        nb, timeout=600, kernel_name=KERNEL, resources={"metadata": {"path": str(workdir)}}
    )
    client.execute()  # raises CellExecutionError on the first failing cell
    return nb


def _first_code_cell(nb: nbformat.NotebookNode) -> nbformat.NotebookNode:
    return next(c for c in nb.cells if c.cell_type == "code")


def _stdout(cell: nbformat.NotebookNode) -> str:
    return "".join(o.get("text", "") for o in cell.get("outputs", []) if o.output_type == "stream")


def test_the_four_notebooks_exist():
    assert {p.stem for p in NOTEBOOKS} >= set(EXPECTED), [p.name for p in NOTEBOOKS]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_is_stored_without_outputs_and_has_size_parameters(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    assert nb.metadata.kernelspec.name == KERNEL
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"cell {i} has outputs"
    source = _first_code_cell(nb).source
    assert "EDAQ_NB_SMALL" in source and "NUM_" in source, "first code cell: size parameters"
    # The API's compilation cache (issue 30): a second session skips the compiles.
    assert "edaq_jax.enable_compile_cache()" in source, "first code cell: the compilation cache"


@pytest.fixture
def small_kernel_env(monkeypatch, request, tmp_path_factory):
    """Environment the kernels inherit (nbclient starts them with os.environ)."""
    monkeypatch.setenv("EDAQ_NB_SMALL", "1")
    if getattr(request.config, "cache", None) is not None:
        cache = request.config.cache.mkdir("jax_compilation_cache_notebooks")
    else:  # -p no:cacheprovider: a cache for this session only
        cache = tmp_path_factory.getbasetemp() / "jax_compilation_cache_notebooks"
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(cache))
    flags = os.environ.get("XLA_FLAGS", "")
    monkeypatch.setenv("XLA_FLAGS", f"{flags} --xla_backend_optimization_level=0".strip())


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_at_small_size(path, tmp_path, small_kernel_env):
    nb = _execute(path, tmp_path)
    # The first code cell prints its sizes: proves the kernel saw EDAQ_NB_SMALL.
    assert "EDAQ_NB_SMALL=1" in _stdout(_first_code_cell(nb))
    errors = [o for c in nb.cells for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("EDAQ_FULL"), reason="full-size notebooks: EDAQ_FULL=1")
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_at_default_size(path, tmp_path, monkeypatch):
    monkeypatch.delenv("EDAQ_NB_SMALL", raising=False)
    t0 = time.perf_counter()
    nb = _execute(path, tmp_path)
    wall_s = time.perf_counter() - t0
    assert "EDAQ_NB_SMALL=0" in _stdout(_first_code_cell(nb))
    print(f"{path.name}: {wall_s:.1f} s at default size")
