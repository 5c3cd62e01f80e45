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
import contextlib
import errno
import logging
import os
import re
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NoReturn

# The signal plumbing of every command line: the run and its checkpoint writer
# call it too, so it lives in the io layer (edaq_jax.io.stop); re-exported here.
from edaq_jax.io.stop import check_stop, clear_stop, request_stop, stop_deferred

# argparse's own messages and the library's "<name> = <value>: must be <what>",
# each rewritten into every tool's one form "<field>: <value>; allowed: <what>".
_ARGPARSE_FORMS = (
    (
        re.compile(r"^argument (\S+): invalid choice: (.*) \(choose from (.*)\)$"),
        lambda m: f"{_field(m[1])}: {m[2]}; allowed: {m[3].replace(chr(39), '')}",
    ),
    (
        re.compile(r"^argument (\S+): invalid (int|float) value: (.*)$"),
        lambda m: (
            f"{_field(m[1])}: {m[3]}; allowed: " + ("an integer" if m[2] == "int" else "a number")
        ),
    ),
    (
        re.compile(r"^argument (\S+): (.+?): must be (.*)$"),
        lambda m: f"{_field(m[1])}: {m[2]}; allowed: {m[3]}",
    ),
    (
        re.compile(r"^(?:[A-Z]\w*\.)?([a-z_]\w*) = (.+?): must be (.*)$"),
        lambda m: f"{m[1]}: {m[2]}; allowed: {m[3]}",
    ),
)


def _field(argument: str) -> str:
    """``--population-size`` -> ``population_size`` (the config key); ``DIR`` stays."""
    name = argument.split("/")[0]
    return name.lstrip("-").replace("-", "_") if name.startswith("-") else name


def error_text(message: str) -> str:
    """One line of a bad-input error, in the form every tool uses:
    ``<field>: <value>; allowed: <what>`` where the message names a value
    (argparse's type and choice errors and the library's "must be"
    messages are rewritten into it); any other message as it is, on one line.
    """
    text = " ".join(str(message).split())
    for pattern, form in _ARGPARSE_FORMS:
        m = pattern.match(text)
        if m:
            return form(m)
    return text


@contextlib.contextmanager
def library_messages(*, quiet: bool) -> Iterator[None]:
    """The library's log messages (``logging.getLogger("edaq_jax")``) on stderr
    while a command runs: its notes (INFO) unless ``quiet``, its warnings always,
    each as its bare message.  The library itself prints nothing."""
    log = logging.getLogger("edaq_jax")
    handler = logging.StreamHandler(sys.stderr)  # the stderr of this call
    handler.setFormatter(logging.Formatter("%(message)s"))
    saved = log.level, log.propagate
    log.addHandler(handler)
    log.setLevel(logging.WARNING if quiet else logging.INFO)
    log.propagate = False  # not twice where the caller configured the root logger
    try:
        yield
    finally:
        handler.flush()
        log.removeHandler(handler)
        log.level, log.propagate = saved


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
        text = error_text(message)
        self.exit(
            2, f"{self.prog}: error: {text} (usage: {self.prog} {self.usage_hint}; see --help)\n"
        )


__all__ = [
    "OneLineParser",
    "library_messages",
    "error_text",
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
