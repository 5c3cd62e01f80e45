"""The two test tiers stay what the README says: ``make test`` leaves out the tests
marked ``long`` (tests/tiers.py picks them from tests/durations.tsv; a hand mark
also counts) and still runs some test of every test file; ``make test-all`` (CI's
``.ci/run``) runs everything."""

from __future__ import annotations

import ast
import re
from pathlib import Path

from tiers import (
    DURATIONS_FILE,
    aggregate_times,
    long_tests,
    merge_times,
    read_durations,
    write_durations,
)

ROOT = Path(__file__).resolve().parents[1]


def _is_long_mark(node: ast.expr) -> bool:
    """``pytest.mark.long`` (or a list/tuple holding it, as ``pytestmark`` may be)."""
    if isinstance(node, (ast.List, ast.Tuple)):
        return any(_is_long_mark(n) for n in node.elts)
    return ast.unparse(node) == "pytest.mark.long"


def _tests_and_long(path: Path) -> tuple[list[str], set[str], bool]:
    """The file's test functions, those marked long, and whether the whole file is."""
    tree = ast.parse(path.read_text())
    whole = any(
        isinstance(n, ast.Assign)
        and any(isinstance(t, ast.Name) and t.id == "pytestmark" for t in n.targets)
        and _is_long_mark(n.value)
        for n in tree.body
    )
    tests, long = [], set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name.startswith(
            "test_"
        ):
            tests.append(node.name)
            if any(_is_long_mark(d) for d in node.decorator_list):
                long.add(node.name)
    return tests, long, whole


def test_every_test_file_keeps_a_test_in_the_fast_tier() -> None:
    files = sorted(ROOT.glob("tests/test_*.py"))
    assert len(files) > 30
    recorded = long_tests(read_durations(DURATIONS_FILE))
    assert recorded  # the record exists and the fast tier leaves something out
    all_long = []
    for path in files:
        tests, long, whole = _tests_and_long(path)
        rel = f"tests/{path.name}"
        long |= {t for t in tests if f"{rel}::{t}" in recorded}
        if tests and (whole or set(tests) <= long):
            all_long.append(path.name)
    assert all_long == [], f"every test of these files is long: {all_long}"


def test_long_tests_keep_each_file_s_cheapest_function_then_fill_the_budget() -> None:
    times = {"tests/a.py::t1": 30.0, "tests/a.py::t2": 20.0, "tests/a.py::t3": 1.0}
    times |= {"tests/b.py::t1": 50.0, "tests/b.py::t2": 40.0}
    # The cheapest of each file (a::t3, b::t2: 41 s) always stays.
    assert long_tests(times, budget=0.0) == {"tests/a.py::t1", "tests/a.py::t2", "tests/b.py::t1"}
    # Then the rest from the cheapest up: a::t2 (61 s), a::t1 (91 s), b::t1 (141 s).
    assert long_tests(times, budget=61.0) == {"tests/a.py::t1", "tests/b.py::t1"}
    assert long_tests(times, budget=100.0) == {"tests/b.py::t1"}
    assert long_tests(times, budget=141.0) == set()


def test_a_fast_record_raises_only_the_charges_it_paid() -> None:
    full = {"tests/a.py::compiles_first": 0.1, "tests/a.py::unit": 0.2, "tests/a.py::long": 90.0}
    fast = {"tests/a.py::compiles_first": 340.0, "tests/a.py::unit": 0.9, "tests/a.py::new": 3.0}
    merged = merge_times(full, [fast], charge=20.0)
    # The first fast test of the file paid the compile the full run charged to `long`;
    # the unit test's 0.9 s is the loaded machine, not a charge; `new` only the fast run has.
    assert merged == {
        "tests/a.py::compiles_first": 340.0,
        "tests/a.py::unit": 0.2,
        "tests/a.py::long": 90.0,
        "tests/a.py::new": 3.0,
    }
    assert merge_times(full, []) == full


def test_times_add_up_per_function_and_round_trip(tmp_path: Path) -> None:
    lines = [
        "tests/a.py::t1[x]\tsetup\t1.0",
        "tests/a.py::t1[x]\tcall\t2.5",
        "tests/a.py::t1[y]\tcall\t3.0",
        "tests/a.py::t2\tcall\t0.5",
        "truncated line",
    ]
    times = aggregate_times(lines)
    assert times == {"tests/a.py::t1": 6.5, "tests/a.py::t2": 0.5}
    path = tmp_path / "durations.tsv"
    write_durations(times, path, "a note")
    assert path.read_text().startswith("# a note\n")
    assert read_durations(path) == times
    assert read_durations(tmp_path / "missing.tsv") == {}


def test_the_mark_is_recognised_in_both_forms(tmp_path: Path) -> None:
    sample = tmp_path / "test_sample.py"
    sample.write_text(
        "import pytest\n\n@pytest.mark.long\n@pytest.mark.parametrize('a', [1])\n"
        "def test_a(a):\n    pass\n\ndef test_b():\n    pass\n"
    )
    assert _tests_and_long(sample) == (["test_a", "test_b"], {"test_a"}, False)
    sample.write_text("import pytest\npytestmark = [pytest.mark.long]\ndef test_a():\n    pass\n")
    assert _tests_and_long(sample)[2] is True


def _recipe(target: str) -> list[str]:
    lines = (ROOT / "Makefile").read_text().splitlines()
    start = lines.index(f"{target}: venv")
    recipe = []
    for line in lines[start + 1 :]:
        if not line.startswith("\t"):
            break
        recipe.append(line.strip())
    return recipe


def test_make_test_is_the_fast_tier_and_ci_runs_everything() -> None:
    pytest_line = [line for line in _recipe("test") if "-m pytest" in line]
    assert len(pytest_line) == 1 and "-m 'not long'" in pytest_line[0]
    everything = [line for line in _recipe("test-all") if "-m pytest" in line]
    assert len(everything) == 1 and not re.search(r"\s-m\s+'", everything[0])
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert "make test-all" in ci
    assert "long:" in (ROOT / "pyproject.toml").read_text()
