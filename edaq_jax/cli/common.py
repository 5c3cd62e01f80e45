"""What every command line of the project shares: one-line argparse errors.

The team's CLI rule: bad input is one line on stderr, exit status 2, no
traceback. ``OneLineParser`` is the one parser class that does it for
``edaq_jax.run``, ``.sweep``, ``.bench``, ``.replay`` and experiments/.
"""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Iterator
from typing import Any, NoReturn


class OneLineParser(argparse.ArgumentParser):
    """argparse with one-line errors and exit status 2.

    The line is ``<prog>: error: <message> (usage: <prog> <usage_hint>; see
    --help)``: argparse's usage block folded into a hint.

    Args:
      usage_hint: what follows the program name in the hint (default
        ``[options]``); the other arguments are argparse's.
    """

    def __init__(self, *args: Any, usage_hint: str = "[options]", **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.usage_hint = usage_hint

    def error(self, message: str) -> NoReturn:
        text = " ".join(str(message).split())
        self.exit(
            2, f"{self.prog}: error: {text} (usage: {self.prog} {self.usage_hint}; see --help)\n"
        )


# Signals ----------------------------------------------------------------------------
#
# A signal handler that raises can put its exception anywhere in Python code:
# inside a gc callback (where "Exception ignored" swallows it and the run goes
# on) or a callback from XLA's compiler (which crashed). So the handlers of the
# command lines only record the signal; the command raises it at its next safe
# point (``check_stop``): after the imports, after each compile, between
# chunks, before the outputs. Nothing here imports JAX, so the handlers can be
# installed before the seconds JAX takes to import.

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
