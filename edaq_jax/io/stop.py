"""Safe points for a signal: a long computation stops where it is safe to stop.

A signal handler that raises can put its exception anywhere in Python code:
inside a gc callback (where "Exception ignored" swallows it and the run goes
on) or a callback from XLA's compiler (which crashed). So the handlers of the
command lines only record the signal (``request_stop``); the run raises it at
its next safe point (``check_stop``): after the imports, after each compile,
between chunks, before the outputs; ``stop_deferred`` marks a block no signal
interrupts (a checkpoint write). The run (``edaq_jax.search.checkpointed``) and the
checkpoint writer (``edaq_jax.io.checkpoints``) call these, so they sit in the
io layer rather than with the command lines; nothing here imports JAX, so the
handlers can be installed before the seconds JAX takes to import.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

__all__ = ["check_stop", "clear_stop", "request_stop", "stop_deferred"]

_STOP: dict[str, Any] = {"depth": 0, "pending": None}


def request_stop(exc: BaseException) -> None:
    """For a signal handler: keep ``exc`` for the next safe point.

    A second signal while the first waits raises at once (an impatient
    second Ctrl-C), except during a checkpoint write (``stop_deferred``).
    """
    if _STOP["pending"] is None or _STOP["depth"]:
        if _STOP["pending"] is None:
            _STOP["pending"] = exc
        return
    _STOP["pending"] = None
    raise exc


def check_stop() -> None:
    """A safe point: raise the exception a signal left, if any (not inside
    ``stop_deferred``)."""
    if _STOP["pending"] is not None and not _STOP["depth"]:
        exc, _STOP["pending"] = _STOP["pending"], None
        raise exc


def clear_stop() -> None:
    """Forget a pending signal (a command's ``main`` starting afresh)."""
    _STOP["pending"] = None


@contextlib.contextmanager
def stop_deferred() -> Iterator[None]:
    """A block no signal interrupts (a checkpoint write); its end is a safe point."""
    _STOP["depth"] += 1
    try:
        yield
    finally:
        _STOP["depth"] -= 1
    check_stop()
