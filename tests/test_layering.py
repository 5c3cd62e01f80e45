"""The package's layers import one way only (docs/architecture.md).

Every ``import`` of an ``edaq_jax`` module anywhere in a module's source
counts: at the top, inside functions and under ``TYPE_CHECKING`` alike, since
a deferred import is still a dependency.  The layers, bottom to top:

- base: ``edaq_jax._pytree``, ``edaq_jax._version``, ``edaq_jax._json``,
  ``edaq_jax._checks``;
- ``edaq_jax.biped`` (the physics) and ``edaq_jax.strategies`` (the search
  distributions), side by side and blind to each other;
- ``edaq_jax.io`` (what lands on disk);
- ``edaq_jax.search`` (runs, sweeps, gradients, the polish);
- the tools: ``edaq_jax.cli`` and the command modules at the top level
  (``run``, ``sweep``, ``bench``, ``replay``).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import edaq_jax

PACKAGE = Path(edaq_jax.__file__).parent

BASE = "base"
TOOLS = "tools"
# layer -> the layers it may import (itself included)
ALLOWED = {
    BASE: {BASE},
    "biped": {BASE, "biped"},
    "strategies": {BASE, "strategies"},
    "io": {BASE, "biped", "strategies", "io"},
    "search": {BASE, "biped", "strategies", "io", "search"},
    TOOLS: {BASE, "biped", "strategies", "io", "search", TOOLS},
}
_BASE_MODULES = {"_pytree", "_version", "_json", "_checks"}


def layer_of(module: str) -> str:
    """The layer of a dotted module name under edaq_jax ("edaq_jax.biped.cost")."""
    parts = module.split(".")
    assert parts[0] == "edaq_jax", module
    if len(parts) == 1:
        return BASE  # the package itself: lazy names only (checked separately)
    head = parts[1]
    if head in ALLOWED and head not in (BASE, TOOLS):
        return head
    if head in _BASE_MODULES:
        return BASE
    return TOOLS  # cli/ and the top-level command modules


def _targets(node: ast.AST, module: str) -> list[str]:
    """The edaq_jax modules an import node names, resolved to where they live."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name.split(".")[0] == "edaq_jax"]
    if not isinstance(node, ast.ImportFrom):
        return []
    if node.level:  # relative: resolve against the importing module's package
        base = module.split(".")[: -node.level]
        name = ".".join(base + ([node.module] if node.module else []))
    else:
        name = node.module or ""
    if name.split(".")[0] != "edaq_jax":
        return []
    if name != "edaq_jax":
        return [name]
    # ``from edaq_jax import X``: a lazily exported name or a subpackage
    out = []
    for alias in node.names:
        target = edaq_jax._LAZY.get(alias.name)
        out.append(f"edaq_jax.{target}" if target else f"edaq_jax.{alias.name}")
    return out


def layering_violations(sources: dict[str, str]) -> list[str]:
    """'importer -> imported' for every import that runs against the layers.

    ``sources`` maps a dotted module name to its source text.
    """
    bad = []
    for module, text in sorted(sources.items()):
        if module == "edaq_jax":
            continue  # the package's lazy re-exports sit above every layer by design
        have = layer_of(module)
        for node in ast.walk(ast.parse(text)):
            for target in _targets(node, module):
                if layer_of(target) not in ALLOWED[have]:
                    bad.append(f"{module} ({have}) -> {target} ({layer_of(target)})")
    return bad


def package_sources() -> dict[str, str]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path.read_text()
    return out


def test_the_package_imports_one_way() -> None:
    sources = package_sources()
    assert {"edaq_jax.biped.cost", "edaq_jax.search.fused", "edaq_jax.io.export"} <= set(sources)
    assert layering_violations(sources) == []


@pytest.mark.parametrize(
    ("module", "line", "expected"),
    [
        (
            "edaq_jax.biped.cost",
            "from edaq_jax.cli.common import OneLineParser",
            "edaq_jax.biped.cost (biped) -> edaq_jax.cli.common (tools)",
        ),
        (
            "edaq_jax.biped.cost",
            "def f():\n    from edaq_jax import run",
            "edaq_jax.biped.cost (biped) -> edaq_jax.run (tools)",
        ),
        (
            "edaq_jax.strategies.edaq",
            "from edaq_jax import GaitProblem",
            "edaq_jax.strategies.edaq (strategies) -> edaq_jax.biped.problem (biped)",
        ),
        (
            "edaq_jax.io.export",
            "from ..search import fused",
            "edaq_jax.io.export (io) -> edaq_jax.search (search)",
        ),
        (
            "edaq_jax.biped.model",
            "import edaq_jax.strategies.base",
            "edaq_jax.biped.model (biped) -> edaq_jax.strategies.base (strategies)",
        ),
    ],
)
def test_a_wrong_way_import_is_reported(module: str, line: str, expected: str) -> None:
    sources = package_sources()
    sources[module] = sources[module] + "\n" + line + "\n"
    assert layering_violations(sources) == [expected]


@pytest.mark.parametrize("old", ["edaq_jax.cost", "edaq_jax.sweeps", "edaq_jax.experiment"])
def test_the_module_paths_of_before_the_split_are_gone(old: str) -> None:
    """No alias for a pre-split path (0.1.0 has no published users): it fails to
    import in a fresh interpreter, and the package has no import hook left.

    The interpreter sees this checkout's package only (``-S``: no site-packages,
    whose editable install may point at another checkout); ``import edaq_jax``
    needs nothing outside the standard library.
    """
    import os
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": str(PACKAGE.parent)}
    done = subprocess.run(
        [sys.executable, "-S", "-c", f"import {old}"], capture_output=True, text=True, env=env
    )
    assert done.returncode == 1
    assert f"ModuleNotFoundError: No module named '{old}'" in done.stderr
    assert not hasattr(edaq_jax, "_MOVED")
    assert not any(type(f).__module__ == "edaq_jax" for f in sys.meta_path)


def test_a_config_file_is_read_one_way_for_run_and_sweep(tmp_path: Path) -> None:
    """One reader (io.config.read_config_file): paths relative to the file,
    unknown keys refused naming the allowed ones, in the run's and the sweep's file."""
    from edaq_jax.cli import sweep_spec
    from edaq_jax.io import run_settings
    from edaq_jax.io.config import ConfigError

    path = tmp_path / "sub" / "c.toml"
    path.parent.mkdir()
    path.write_text('out = "o"\nseeds = 2\n[grid]\nalpha = [0.1]\n')
    assert sweep_spec.load_config_file(path) == {
        "out": str(path.parent / "o"),
        "seeds": 2,
        "alpha": [0.1],
    }
    path.write_text('out = "o"\ngenerations = 2\n')
    assert run_settings.load_config_file(path) == {"out": str(path.parent / "o"), "generations": 2}
    for text, load, field in [
        ("beta = 1\n", run_settings.load_config_file, "config.beta"),
        ("beta = 1\n", sweep_spec.load_config_file, "config.beta"),
        ("[grid]\nbeta = [1]\n", sweep_spec.load_config_file, "config.grid.beta"),
    ]:
        path.write_text(text)
        with pytest.raises(ConfigError) as info:
            load(path)
        assert info.value.field == field
        assert str(info.value).startswith(f"{field}: ") and "; allowed: " in str(info.value)


LONG_MODULE_LINES = 550


def test_a_long_module_says_why_it_stays_whole() -> None:
    """Issue 17: no module over ~500 lines unless it is one concept, and its docstring says so."""
    long = {}
    for module, text in package_sources().items():
        if text.count("\n") <= LONG_MODULE_LINES:
            continue
        doc = ast.get_docstring(ast.parse(text)) or ""
        if "over 500 lines" not in " ".join(doc.split()):
            long[module] = text.count("\n")
    assert long == {}
