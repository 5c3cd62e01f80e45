"""The phase line (edaq_jax.io.progress): a ticking elapsed time on stderr while a
phase without a count runs, nothing before its delay, nothing left behind."""

from __future__ import annotations

import sys
import time

import pytest

from edaq_jax.io import progress


@pytest.fixture
def quick_ticks(monkeypatch):
    monkeypatch.setattr(progress, "TICK_S", 0.05)


def test_a_phase_longer_than_its_delay_ticks_on_stderr(capsys, quick_ticks):
    with progress.phase("working", "working", True, delay=0.1):
        time.sleep(0.6)
    err = capsys.readouterr().err
    assert "working: 00:00" in err
    # The thread refreshed it: more than the first display.
    assert err.count("working:") >= 2


def test_a_phase_shorter_than_its_delay_writes_nothing(capsys, quick_ticks):
    """The run's input checks: a refusal in this phase is still the one line on stderr."""
    with progress.phase("checking", "checking", True, delay=2.0):
        pass
    with pytest.raises(ValueError), progress.phase("checking", "checking", True, delay=2.0):
        raise ValueError("bad input")
    assert capsys.readouterr().err == ""


def test_without_progress_only_the_log_hears_of_it(capsys, caplog):
    with caplog.at_level("INFO", logger="edaq_jax"):
        with progress.phase("tracing the report", "tracing", False):
            pass
    assert capsys.readouterr().err == ""
    assert [r.getMessage() for r in caplog.records] == ["tracing the report"]


def test_progress_does_not_import_jax():
    """The run's first phase starts before anything of JAX is needed."""
    import subprocess

    code = "import sys, edaq_jax.io.progress; print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
