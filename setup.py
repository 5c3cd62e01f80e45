"""Build hook: record the git commit a wheel is built from (edaq_jax/_commit.txt).

Everything else is in pyproject.toml.  A run's result.json records the commit
of the code that made it: a source checkout (an editable install) asks git
(``edaq_jax.io.results.git_commit``); an installed wheel has no checkout, so
the commit is written into the wheel here, at build time.  A build without
git (from an sdist) writes nothing and result.json records null.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py


def _git(*args: str) -> str | None:
    try:
        return subprocess.run(
            ["git", "-C", str(Path(__file__).resolve().parent), *args],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None


class BuildPyWithCommit(build_py):
    """``build_py`` that adds ``_commit.txt`` (HEAD, ``-dirty`` when tracked
    files differ) to the built package; not in editable installs, which ask git."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return
        head = _git("rev-parse", "HEAD")
        if not head:
            return
        dirty = _git("status", "--porcelain", "--untracked-files=no")
        target = Path(self.build_lib) / "edaq_jax" / "_commit.txt"
        target.write_text(head + ("-dirty" if dirty else "") + "\n")


if __name__ == "__main__":  # setuptools runs this file as __main__; tests import the hook
    setup(cmdclass={"build_py": BuildPyWithCommit})
