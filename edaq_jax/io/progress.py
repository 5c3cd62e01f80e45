"""A phase's progress line on stderr: what a tool shows while it works without a count.

``phase`` is the project's word for tracing, compiling, a compiled loop or a
check before the run: its message goes to the log, and with ``progress`` an
elapsed-time line ticks on stderr until the phase ends, so a long silence
never looks like a hang.  Nothing here imports JAX (the run's first check
uses it before JAX has been imported).
"""

from __future__ import annotations

import contextlib
import logging
import sys
import threading
from collections.abc import Iterator

__all__ = ["TICK_S", "phase"]

logger = logging.getLogger(__name__)

# Seconds between the ticks of a phase's elapsed-time line (``phase``).
TICK_S = 1.0


@contextlib.contextmanager
def phase(message: str, desc: str, progress: bool, delay: float = 0.0) -> Iterator[None]:
    """A phase with no count (tracing, compiling, a compiled loop): its line, then
    with ``progress`` an elapsed-time line on stderr ticking every ``TICK_S``
    (a thread refreshes it; XLA and tracing let it run), gone when the phase ends,
    so a long compile never looks like a hang.

    Args:
      delay: seconds before the line first shows: a phase that may end at once
        in a one-line error (the run's checks of its input) leaves stderr to
        that line.
    """
    logger.info(message)
    if not progress:
        yield
        return
    from tqdm import tqdm

    bar = tqdm(desc=desc, bar_format="{desc}: {elapsed}", file=sys.stderr, leave=False, delay=delay)
    done = threading.Event()

    def tick() -> None:
        while not done.wait(TICK_S):
            bar.refresh()

    thread = threading.Thread(target=tick, name="edaq_jax-phase-tick", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()
        bar.close()
