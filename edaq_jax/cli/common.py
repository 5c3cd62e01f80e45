"""What every command line of the project shares: one-line errors and signals.

The team's CLI rule: bad input is one line on stderr, exit status 2, no
traceback. ``OneLineParser`` is the one parser class that does it for
``edaq_jax.run``, ``.sweep``, ``.bench``, ``.replay`` and experiments/; the
line is ``<prog>: error: <field>: <value>; allowed: <what>``
(``edaq_jax.io.config.ConfigError``). A file that cannot be written is one
line too, exit status 1 (``os_error_of``, ``os_error_line``). Nothing here
imports JAX at import time.
"""

from __future__ import annotations

import argparse
import errno
import os
from pathlib import Path
from typing import Any, NoReturn

# The signal plumbing of every command line: the run and its checkpoint writer
# call it too, so it lives in the io layer (edaq_jax.io.stop); re-exported here.
from edaq_jax.io.stop import check_stop, clear_stop, request_stop, stop_deferred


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


__all__ = [
    "OneLineParser",
    "cannot_write",
    "check_stop",
    "clear_stop",
    "os_error_line",
    "os_error_of",
    "request_stop",
    "stop_deferred",
]


# Errors of the file system ------------------------------------------------------


def os_error_of(exc: BaseException) -> OSError | None:
    """The ``OSError`` behind ``exc`` (itself, or in its cause/context chain), or None.

    Orbax and the figure writers re-raise a failed write as their own
    exception types; the disk's reason is found in the chain.
    """
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, OSError):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


def cannot_write(err: OSError, where: str | os.PathLike | None) -> str:
    """``cannot write <path>: <cause> (<ERRNO>)``: the path the error names, else ``where``."""
    name = errno.errorcode.get(err.errno, "") if err.errno else ""
    path = err.filename if err.filename is not None else where
    cause = err.strerror or str(err) or type(err).__name__
    return f"cannot write {path}: {cause}" + (f" ({name})" if name else "")


def os_error_line(err: OSError, out_dir: str | os.PathLike | None) -> str:
    """One line for a failed write or read of a run: the path, the cause, what was kept.

    E.g. ``cannot write runs/x/checkpoints/40/...: No space left on device
    (ENOSPC); the checkpoint of generation 20 is intact: free space and
    continue with --resume runs/x``.
    """
    text = cannot_write(err, out_dir)
    if out_dir is not None:
        from edaq_jax.io.checkpoints import newest_intact  # imports JAX

        step = newest_intact(Path(out_dir))
        if step is not None:
            text += (
                f"; the checkpoint of generation {step} is intact: fix the cause and continue "
                f"with --resume {out_dir}"
            )
        else:
            text += "; no checkpoint was completed: fix the cause and run again"
    return " ".join(text.split())
