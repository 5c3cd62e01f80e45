"""Shared pytest configuration for edaq_jax.

Nothing here changes JAX's global configuration at import time: float64 and
strict dtype promotion are opt-in per test through the ``x64`` and
``strict_promotion`` fixtures, which restore the previous value afterwards.

Hypothesis runs under the "ci" profile (25 examples, no deadline) unless
``EDAQ_FULL`` is set, in which case the "full" profile (200 examples) is used.

``make test`` distributes with ``--dist loadgroup``: every test without an
``xdist_group`` mark is put in its file's group here, so each file still runs
whole on one worker (its module-scoped fixtures are built once), as under
``--dist loadfile``; tests/test_docs_commands.py marks each documented
command a group of its own, so those subprocess cases spread over both workers.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from typing import Any

import jax
import pytest
from hypothesis import HealthCheck, settings
from tiers import DURATIONS_FILE, function_of, long_tests, read_durations


def pytest_configure(config: pytest.Config) -> None:
    """The session's persistent compilation cache, in a folder of this session
    (not the user's ~/.cache): the CLIs, in-process or as subprocesses, use it,
    and so do the tests' own computations, so a program that several tests
    build (the same cost under a new closure) compiles once per session.
    tests/test_dense_check.py and tests/test_polish.py on one worker: 348 s
    without it, 321 s with it (load about 1.7)."""
    if "EDAQ_JAX_COMPILE_CACHE" not in os.environ:
        folder = tempfile.mkdtemp(prefix="edaq-test-xla-cache-")
        os.environ["EDAQ_JAX_COMPILE_CACHE"] = config.edaq_cache_folder = folder
    from edaq_jax.io.compile_cache import enable_compile_cache

    enable_compile_cache()


def pytest_unconfigure(config: pytest.Config) -> None:
    folder = getattr(config, "edaq_cache_folder", None)
    if folder is not None:
        shutil.rmtree(folder, ignore_errors=True)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Group each test without an ``xdist_group`` mark by its file (see the docstring),
    and mark ``long`` the tests ``tiers.long_tests`` picks from tests/durations.tsv."""
    long = long_tests(read_durations(DURATIONS_FILE))
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))
        if function_of(item.nodeid) in long:
            item.add_marker(pytest.mark.long)


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """With ``EDAQ_TEST_TIMES=FILE``, append each test phase's duration to FILE as it
    ends (``nodeid<TAB>phase<TAB>seconds``): the times survive a run that is stopped,
    which ``--durations`` (printed at the end) does not. Under xdist the controller
    writes them (the workers' reports reach it)."""
    path = os.environ.get("EDAQ_TEST_TIMES")
    if path and "PYTEST_XDIST_WORKER" not in os.environ:
        with open(path, "a", encoding="utf-8") as f:
            f.write(f"{report.nodeid}\t{report.when}\t{report.duration:.3f}\n")


def _full_size() -> bool:
    return bool(os.environ.get("EDAQ_FULL"))


# The fixtures below only toggle idempotent global flags (or read the
# environment), so sharing one fixture value across all examples of a
# Hypothesis test is correct; suppress the health check that warns about it.
_SHARED = dict(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
settings.register_profile("ci", max_examples=25, **_SHARED)
settings.register_profile("full", max_examples=200, **_SHARED)
settings.load_profile("full" if _full_size() else "ci")


def _override_config(name: str, value: Any) -> Iterator[None]:
    """Set a jax.config flag for the duration of a fixture, then restore it."""
    previous = getattr(jax.config, name)
    jax.config.update(name, value)
    try:
        yield
    finally:
        jax.config.update(name, previous)


@pytest.fixture
def x64() -> Iterator[None]:
    """Enable float64 in JAX for one test (the installed jax has no
    ``jax.experimental.enable_x64``, so this uses ``jax.config.update``)."""
    yield from _override_config("jax_enable_x64", True)


@pytest.fixture
def strict_promotion() -> Iterator[None]:
    """Use strict dtype promotion (no implicit mixing of dtypes) for one test."""
    yield from _override_config("jax_numpy_dtype_promotion", "strict")


@pytest.fixture
def full_size() -> bool:
    """True when EDAQ_FULL is set: slow tests should then run at full size."""
    return _full_size()
