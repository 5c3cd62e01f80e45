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
import signal
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NoReturn

# The signal plumbing of every command line: the run and its checkpoint writer
# call it too, so it lives in the io layer (edaq_jax.io.stop); re-exported here.
from edaq_jax.io.stop import check_stop, clear_stop, request_stop, stop_deferred

# The library's own "<Class.>name = <value>: must be <what>" (edaq_jax._checks),
# as a tool's one form "<name>: <value>; allowed: <what>".
_LIBRARY_FORM = re.compile(r"^(?:[A-Z]\w*\.)?([a-z_]\w*) = (.+?): must be (.*)$")


def _field(argument: str) -> str:
    """``--population-size`` -> ``population_size`` (the config key); ``DIR`` stays."""
    name = argument.split("/")[0]
    return name.lstrip("-").replace("-", "_") if name.startswith("-") else name


def error_text(message: str) -> str:
    """One line of a bad-input error, in the form every tool uses:
    ``<field>: <value>; allowed: <what>``.

    The library's "must be" messages are put in that form; any other message
    (a ``ConfigError``, already in it, or one of argparse's own) is kept as it
    is, on one line.
    """
    text = " ".join(str(message).split())
    m = _LIBRARY_FORM.match(text)
    return f"{m[1]}: {m[2]}; allowed: {m[3]}" if m else text


# Argument types: each refuses a value with the project's text, which the
# parser prefixes with the field ("<field>: <value>; allowed: <what>"), so no
# line depends on the wording of argparse's own int, float and choice errors.


def integer(text: str) -> int:
    """``type=`` for an integer flag."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}; allowed: an integer") from None


def number(text: str) -> float:
    """``type=`` for a number flag (``inf`` and ``nan`` parse; the checks behind refuse them)."""
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}; allowed: a number") from None


def one_of(names: Sequence[str]) -> Callable[[str], str]:
    """``type=`` for a flag whose value is one of ``names`` (pass ``choices=names``
    too, for ``--help``'s ``{a,b}``: this refuses first, in the project's words)."""
    allowed = tuple(names)

    def choice(text: str) -> str:
        if text not in allowed:
            raise argparse.ArgumentTypeError(f"{text!r}; allowed: {', '.join(allowed)}")
        return text

    return choice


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
        # argparse's ArgumentError reaches parse_known_args below, whose field
        # and message are its attributes: no parsing of argparse's English.
        kwargs.setdefault("exit_on_error", False)
        super().__init__(*args, **kwargs)
        self.usage_hint = usage_hint

    def parse_known_args(self, args: Any = None, namespace: Any = None) -> Any:
        try:
            return super().parse_known_args(args, namespace)
        except argparse.ArgumentError as err:
            if err.argument_name is None:
                self.error(err.message)
            # a type's refusal ("'x'; allowed: an integer") or argparse's own
            # ("expected one argument"), after the field it is about
            self.error(f"{_field(err.argument_name)}: {err.message}")

    def error(self, message: str) -> NoReturn:
        text = error_text(message)
        self.exit(
            2, f"{self.prog}: error: {text} (usage: {self.prog} {self.usage_hint}; see --help)\n"
        )


def stage_messages(*, quiet: bool) -> Callable[[str], None]:
    """A function that prints one stage line ("polishing ...") on stderr, or
    nothing when ``quiet``: every tool's word for a phase without a count."""

    def say(message: str) -> None:
        if not quiet:
            print(message, file=sys.stderr, flush=True)

    return say


__all__ = [
    "OneLineParser",
    "library_messages",
    "stage_messages",
    "error_text",
    "integer",
    "number",
    "one_of",
    "cannot_write",
    "naming",
    "check_stop",
    "clear_stop",
    "os_error_line",
    "os_error_of",
    "request_stop",
    "run_command",
    "stop_deferred",
    "stop_signals",
    "Terminated",
]


# Signals -------------------------------------------------------------------------
#
# edaq_jax.run has its own copy of these (it came first); the sweep and the bench
# use these.

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled as SIGINT is (exit status 128 + 15)."""


def _record_signal(signum: int, frame: object) -> None:
    del frame
    # Raised at the command's next safe point (check_stop), never inside JAX.
    request_stop(Terminated() if signum == signal.SIGTERM else KeyboardInterrupt())


def stopped_status(exc: KeyboardInterrupt) -> tuple[str, int]:
    """("interrupted", 130) for SIGINT, ("terminated", 143) for SIGTERM."""
    return ("terminated", 143) if isinstance(exc, Terminated) else ("interrupted", 130)


@contextlib.contextmanager
def stop_signals() -> Iterator[None]:
    """SIGINT and SIGTERM recorded for the next safe point while the block runs
    (``request_stop``; a second signal raises at once), the previous handlers
    restored after it and a signal still pending dropped.  Outside the main
    thread signals are left alone."""
    try:
        previous = {s: signal.signal(s, _record_signal) for s in _SIGNALS}
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        clear_stop()


def run_command(main: Callable[[], int | None], prog: str) -> NoReturn:
    """The ``__main__`` of a tool: run ``main`` and leave with its exit status.

    SIGINT and SIGTERM are recorded from here on (so none arriving before
    ``main`` installs its own handlers, or after it restored them, raises a
    KeyboardInterrupt traceback), ignored once ``main`` has returned (its
    outputs are complete: the status stays main's), and the process ends with
    ``os._exit`` after flushing stdout and stderr: the interpreter's teardown,
    where XLA's threads may still run and a signal would kill the process
    silently (status -2) or crash it, is skipped.
    """
    for s in _SIGNALS:
        signal.signal(s, _record_signal)
    try:
        status = main()
    except SystemExit as exc:  # argparse's exit 2 and --help's 0; the line is printed
        status = exc.code
    except KeyboardInterrupt as exc:  # an impatient second signal outside main's handling
        what, status = stopped_status(exc)
        print(f"{prog}: {what}", file=sys.stderr)
    except BaseException:  # a defect: its traceback, then the same exit
        import traceback

        traceback.print_exc()
        status = 1
    for s in _SIGNALS:
        signal.signal(s, signal.SIG_IGN)
    if status is None:
        status = 0
    elif not isinstance(status, int):
        print(status, file=sys.stderr)
        status = 1
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(status)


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


@contextlib.contextmanager
def naming(path: str | os.PathLike) -> Iterator[None]:
    """An ``OSError`` of the block that names no file (a failed ``write`` on a full
    disk names none) re-raised naming ``path``, so its one line says which file."""
    try:
        yield
    except OSError as exc:
        if exc.filename is not None or exc.errno is None:
            raise
        raise type(exc)(exc.errno, exc.strerror or str(exc), os.fspath(path)) from exc


def cannot_write(err: OSError, where: str | os.PathLike | None) -> str:
    """``cannot write <path>: <cause> (<ERRNO>)``: the path the error names, else ``where``.

    One line whatever the cause's text holds (an exception's message may span
    several), as every tool's error is.
    """
    name = errno.errorcode.get(err.errno, "") if err.errno else ""
    path = err.filename if err.filename is not None else where
    cause = err.strerror or str(err) or type(err).__name__
    return " ".join((f"cannot write {path}: {cause}" + (f" ({name})" if name else "")).split())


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
