"""The package version: the installed distribution's, else pyproject.toml's (a source tree)."""

from __future__ import annotations

import importlib.metadata
import tomllib
from pathlib import Path

DISTRIBUTION = "edaq_jax"


def _from_pyproject() -> str | None:
    path = Path(__file__).resolve().parent.parent / "pyproject.toml"
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, ValueError):
        return None
    project = data.get("project", {})
    return project.get("version") if project.get("name") == DISTRIBUTION else None


def package_version() -> str:
    """The version string, e.g. "0.1.0"; "0+unknown" when neither source is available.

    The installed distribution's metadata first (what pip reports); a source tree
    that is not installed falls back to the pyproject.toml beside the package.
    """
    try:
        return importlib.metadata.version(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:
        return _from_pyproject() or "0+unknown"


__version__ = package_version()
