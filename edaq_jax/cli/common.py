"""What every command line of the project shares: one-line argparse errors.

The team's CLI rule: bad input is one line on stderr, exit status 2, no
traceback. ``OneLineParser`` is the one parser class that does it for
``edaq_jax.run``, ``.sweep``, ``.bench``, ``.replay`` and experiments/.
"""

from __future__ import annotations

import argparse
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

__all__ = ["OneLineParser", "check_stop", "clear_stop", "request_stop", "stop_deferred"]
