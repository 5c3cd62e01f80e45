"""Packaging and provenance: the version, --version on every command line, console
scripts, the py.typed marker, the licence and the extras the docs name."""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import edaq_jax
from edaq_jax import _version

REPO = Path(__file__).resolve().parent.parent
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
SCRIPTS = PYPROJECT["project"]["scripts"]
sys.path.insert(0, str(REPO / "experiments"))


def test_version_matches_pyproject():
    assert edaq_jax.__version__ == PYPROJECT["project"]["version"] == "0.1.0"
    assert _version._from_pyproject() == edaq_jax.__version__


def test_version_falls_back_to_pyproject(monkeypatch):
    """Not installed (no distribution metadata): the pyproject beside the package."""

    def missing(name):
        raise _version.importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(_version.importlib.metadata, "version", missing)
    assert _version.package_version() == PYPROJECT["project"]["version"]


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_console_script_entry_points_print_the_version(name, capsys):
    """Each console script's target is a CLI main that answers --version."""
    module, func = SCRIPTS[name].split(":")
    main = getattr(importlib.import_module(module), func)
    with pytest.raises(SystemExit) as err:
        main(["--version"])
    assert err.value.code == 0
    assert capsys.readouterr().out.strip().endswith(edaq_jax.__version__)


def test_console_scripts_cover_every_cli():
    assert SCRIPTS == {
        "edaq-run": "edaq_jax.run:main",
        "edaq-sweep": "edaq_jax.sweep:main",
        "edaq-bench": "edaq_jax.bench:main",
    }


# Every script of experiments/ (the folder's listing, so a new script without
# --version fails here); _cli.py is their shared command line, not a script.
EXPERIMENT_SCRIPTS = sorted(
    p.stem for p in (REPO / "experiments").glob("*.py") if not p.name.startswith("_")
)


def test_experiment_scripts_are_listed():
    assert {"dense_check", "edaq_diagnosis", "edaq_readings", "walk_check", "bench"} <= set(
        EXPERIMENT_SCRIPTS
    )


@pytest.mark.parametrize("script", EXPERIMENT_SCRIPTS)
def test_experiment_scripts_print_the_version(script, capsys):
    """The README's promise: every experiments script answers --version (exit 0)."""
    main = importlib.import_module(script).main
    with pytest.raises(SystemExit) as err:
        main(["--version"])
    assert err.value.code == 0
    assert edaq_jax.__version__ in capsys.readouterr().out


def test_python_m_run_version():
    """The Must show, through the real entry point."""
    proc = subprocess.run(
        [sys.executable, "-m", "edaq_jax.run", "--version"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"edaq_jax.run {edaq_jax.__version__}"


@pytest.mark.skipif(shutil.which("edaq-run") is None, reason="console scripts not installed")
def test_installed_console_script_version():
    """Where the package is installed with its scripts (pip install -e .), edaq-run works."""
    proc = subprocess.run(["edaq-run", "--version"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split()[-1] == importlib.metadata.version("edaq_jax")


def test_marker_licence_changelog_and_extras():
    assert (REPO / "edaq_jax" / "py.typed").exists()
    assert "py.typed" in PYPROJECT["tool"]["setuptools"]["package-data"]["edaq_jax"]
    licence = (REPO / "LICENSE").read_text()
    assert licence.startswith("MIT License") and "edaq_jax developers" in licence
    assert f"## [{edaq_jax.__version__}]" in (REPO / "CHANGELOG.md").read_text()
    extras = PYPROJECT["project"]["optional-dependencies"]
    assert any(d.startswith("jupyterlab") for d in extras["notebooks"])


def test_dependency_bounds_hold_here():
    """Every runtime dependency has a lower bound, and the environment meets all its bounds."""
    from importlib.metadata import version

    from packaging.requirements import Requirement  # pytest's own dependency

    for line in PYPROJECT["project"]["dependencies"]:
        requirement = Requirement(line)
        assert any(s.operator == ">=" for s in requirement.specifier), f"{line}: no lower bound"
        have = version(requirement.name)
        assert requirement.specifier.contains(have, prereleases=True), (line, have)


def test_mujoco_is_the_replay_extra():
    """MuJoCo is not a dependency of an optimise-only install: it is the replay
    extra, which make run installs and the test extra includes (the oracle)."""
    deps = [d.split(">")[0].split("=")[0].strip() for d in PYPROJECT["project"]["dependencies"]]
    assert "mujoco" not in deps
    extras = PYPROJECT["project"]["optional-dependencies"]
    assert any(d.startswith("mujoco>=") for d in extras["replay"])
    assert "edaq_jax[replay]" in extras["test"] and "edaq_jax[replay]" in extras["experiments"]
    makefile = (REPO / "Makefile").read_text()
    assert "pip install -e '.[replay]'" in makefile


_WITHOUT_MUJOCO = """
import sys
sys.modules["mujoco"] = None  # as if the replay extra were not installed
from edaq_jax.biped import simulate
assert not simulate.mujoco_available()
try:
    simulate.import_mujoco()
except ImportError as exc:
    print("library:", exc)
from edaq_jax import replay, run
print("replay status:", replay.main([sys.argv[1]]))
print("run status:", run.main(["--replay", "--out", sys.argv[2], "--generations", "1"]))
"""


def test_the_replay_asks_for_its_extra_when_mujoco_is_missing(tmp_path):
    """One line naming the extra, exit 2, before anything is read or run."""
    out = tmp_path / "new-run"
    proc = subprocess.run(
        [sys.executable, "-c", _WITHOUT_MUJOCO, str(tmp_path / "no-such-run"), str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr
    fix = "mujoco is not installed; pip install 'edaq_jax[replay]'"
    assert f"library: edaq_jax replay: {fix}" in proc.stdout
    assert "replay status: 2" in proc.stdout and "run status: 2" in proc.stdout
    assert proc.stderr.splitlines() == [
        f"edaq_jax.replay: error: {fix}",
        f"edaq_jax.run: error: --replay: {fix}",
    ]
    assert not out.exists()  # the run refused before it made its folder
    # With MuJoCo installed (this environment), the check passes.
    from edaq_jax.biped import simulate

    assert simulate.mujoco_available() is (importlib.util.find_spec("mujoco") is not None)


def _setup_module():
    """setup.py's build hook, imported without running setup()."""
    spec = importlib.util.spec_from_file_location("edaq_setup", REPO / "setup.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_wheel_build_records_the_commit(tmp_path):
    """The hook writes HEAD (and -dirty) into the built package, which is what an
    installed wheel's result.json records; an editable build writes nothing.
    (`pip wheel . --no-deps` and the wheel's edaq_jax/_commit.txt: 30 s and the
    index, so the build itself is checked by hand, docs/performance.md.)"""
    from setuptools.dist import Distribution

    from edaq_jax.io import results

    setup = _setup_module()
    head = setup._git("rev-parse", "HEAD")
    if head is None:
        pytest.skip("not a git checkout")
    hook = setup.BuildPyWithCommit(Distribution({"packages": []}))
    hook.initialize_options()
    hook.finalize_options()
    hook.build_lib = str(tmp_path)
    (tmp_path / "edaq_jax").mkdir()
    hook.run()
    recorded = results.recorded_commit(tmp_path / "edaq_jax")
    assert recorded is not None and recorded.removesuffix("-dirty") == head
    assert recorded == results.git_commit(REPO)  # the same text the checkout reports
    # An editable install (a source checkout) records nothing: git is asked there.
    (tmp_path / "edaq_jax" / results.COMMIT_FILE).unlink()
    hook.editable_mode = True
    hook.run()
    assert results.recorded_commit(tmp_path / "edaq_jax") is None


def test_result_json_commit_prefers_the_recorded_one(tmp_path, monkeypatch):
    from edaq_jax.io import results

    assert results.recorded_commit(tmp_path) is None  # no file
    (tmp_path / results.COMMIT_FILE).write_text("  \n")
    assert results.recorded_commit(tmp_path) is None  # an empty record
    # This checkout has no record (never in a source tree): git's commit.
    assert not (REPO / "edaq_jax" / results.COMMIT_FILE).exists()
    assert results.source_commit() == results.git_commit()
    # An installed wheel, outside any checkout: the recorded commit.
    monkeypatch.setattr(results, "recorded_commit", lambda: "0123abc")
    monkeypatch.setattr(results, "git_commit", lambda: None)
    assert results.source_commit() == "0123abc"
