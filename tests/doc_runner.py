"""Runs documented commands of one program, one after another, in this process.

tests/test_docs_commands.py starts one of these per program (``python -m
edaq_jax.run``, ``experiments/walk_check.py``, ...) and sends it the
program's documented commands, each as one JSON line on stdin: ``{"argv":
[...], "cwd": ..., "stdout": FILE, "stderr": FILE}``.  Each command runs as
``python ARGV`` would run it (``runpy``, ``__name__ == "__main__"``), its file
descriptors 1 and 2 sent to the files named, and its exit status is
answered as one JSON line ``{"rc": N}`` on the runner's own stdout.  A
request with ``"parse_only": true`` stops once the command's arguments are
parsed (tests/test_docs_parse.py: every documented command's arguments
checked in seconds, in the fast tier).

Why: a documented command at small size is mostly tracing and lowering
(the compiles come from the session's persistent cache), and in one
process the second and later commands of a program reuse the first one's
traced and compiled programs (experiments/walk_check.py at the test's
sizes, load about 8: 68 s for the first command, 8-10 s for each one
after it).  The first command of each program still starts from a fresh
interpreter.

Between commands the working directory, ``sys.argv``, ``sys.path``,
``sys.stdout`` and ``sys.stderr``, the warning filters, the SIGINT/SIGTERM
handlers, the environment variables and every ``jax.config`` value a
command changed are put back, so no command sees another's settings.
``os._exit`` (``cli.common.run_command`` leaves with it, skipping the
interpreter's teardown) ends the command, not the runner: it raises here.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import runpy
import signal
import sys
import traceback
import warnings


class _Exit(BaseException):
    """``os._exit(status)`` called by a command."""

    def __init__(self, status: int) -> None:
        super().__init__(status)
        self.status = status


def _raise_exit(status: int) -> None:
    raise _Exit(status)


def _status(code: object) -> int:
    """The exit status of ``SystemExit(code)``, as the interpreter makes it."""
    if code is None:
        return 0
    if isinstance(code, int):
        return code
    print(code, file=sys.stderr)
    return 1


def _jax_values() -> dict:
    if "jax" not in sys.modules:
        return {}
    return dict(sys.modules["jax"].config.values)


def _restore_jax(before: dict) -> None:
    if "jax" not in sys.modules:
        return
    config = sys.modules["jax"].config
    for name, value in before.items():
        if config.values.get(name) != value:
            with contextlib.suppress(Exception):
                config.update(name, value)


class _Parsed(SystemExit):
    """The command's arguments were parsed (a parse-only request stops there).
    An exit with status 0, so that a tool's own wrapper (``cli.common.run_command``
    catches every exception as a defect) leaves as for ``--help``."""

    def __init__(self) -> None:
        super().__init__(0)


def _stop_after_parse():
    """Make ``ArgumentParser.parse_args`` raise ``_Parsed`` once it has returned;
    returns the function that puts it back."""
    original = argparse.ArgumentParser.parse_args

    def parse_args(self, *args, **kwargs):
        original(self, *args, **kwargs)
        raise _Parsed

    argparse.ArgumentParser.parse_args = parse_args
    return lambda: setattr(argparse.ArgumentParser, "parse_args", original)


def run_one(argv: list[str], parse_only: bool = False) -> int:
    """Run ``python *argv`` here (``-m MODULE ARGS`` or ``SCRIPT ARGS``): its exit
    status.  ``parse_only``: stop once its arguments are parsed (status 0), so
    only argparse's checks run and no work."""
    if argv[0] == "-m":
        module, args = argv[1], argv[2:]
        sys.argv = [module, *args]  # run_module puts the module's file in argv[0]
        target = lambda: runpy.run_module(module, run_name="__main__", alter_sys=True)  # noqa: E731
    else:
        script, args = argv[0], argv[1:]
        sys.argv = [script, *args]
        sys.path.insert(0, os.path.dirname(os.path.abspath(script)))  # as `python SCRIPT` does
        target = lambda: runpy.run_path(script, run_name="__main__")  # noqa: E731
    restore = _stop_after_parse() if parse_only else lambda: None
    try:
        target()
    except _Parsed:
        return 0
    except SystemExit as exc:
        return _status(exc.code)
    except _Exit as exc:
        return exc.status
    except BaseException:  # noqa: BLE001 -- as the interpreter: the traceback, status 1
        traceback.print_exc()
        return 1
    finally:
        restore()
    return 0


def serve() -> None:
    import jax  # noqa: F401 -- its config's values before any command (no backend starts)

    reply = os.fdopen(os.dup(1), "w", buffering=1)
    os._exit = _raise_exit  # see the module docstring
    for line in sys.stdin:
        request = json.loads(line)
        cwd, path, argv0 = os.getcwd(), list(sys.path), list(sys.argv)
        streams = sys.stdout, sys.stderr
        environ = dict(os.environ)
        filters = list(warnings.filters)
        handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        jax_before = _jax_values()
        saved = [os.dup(1), os.dup(2)]
        with open(request["stdout"], "wb") as out, open(request["stderr"], "wb") as err:
            os.dup2(out.fileno(), 1)
            os.dup2(err.fileno(), 2)
            try:
                os.chdir(request["cwd"])
                rc = run_one(request["argv"], request.get("parse_only", False))
            finally:
                for stream in (sys.stdout, sys.stderr, *streams):
                    with contextlib.suppress(Exception):
                        stream.flush()
                sys.stdout, sys.stderr = streams
                os.dup2(saved[0], 1)
                os.dup2(saved[1], 2)
                for fd in saved:
                    os.close(fd)
                os.chdir(cwd)
                sys.path[:], sys.argv = path, argv0
                os.environ.clear()
                os.environ.update(environ)
                warnings.filters[:] = filters
                for s, handler in handlers.items():
                    signal.signal(s, handler)
                _restore_jax(jax_before)
        reply.write(json.dumps({"rc": rc}) + "\n")


if __name__ == "__main__":
    serve()
