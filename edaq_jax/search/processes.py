"""Many processes on ``jax.distributed``: a bounded start, an exchange, a barrier.

What a sweep over several processes (one per host, or several on one host)
needs from the runtime, and no more: lanes are independent, so there are no
collectives, only agreement on what to run and a barrier before the merge.

- ``start`` calls ``jax.distributed.initialize`` with a watchdog: if the
  processes have not all connected after ``init_timeout_s`` (a wrong
  coordinator address, a process never started, a wrong process count),
  ``on_timeout`` gets a one-line message; jax's own timeout is set later
  than the watchdog, since jax's ends the process with a C++ check failure.
- The job runs with ``jax_enable_recoverability``: a process that dies (even
  by SIGKILL) is dropped after ``heartbeat_timeout_s`` instead of terminating
  the others, so the survivors can say which part is missing.
- ``exchange`` (every process publishes a string and reads everyone's) and
  ``publish`` / ``wait_for`` (process 0 tells the others) use the
  distributed client's key-value store; ``barrier`` is the client's
  live-node barrier, which returns once every process still alive has
  reached it. ``close`` orders the shutdown: the others disconnect first,
  then process 0, whose coordinator they talk to.

The client is ``jax._src.distributed.global_state.client`` (jax's
``DistributedRuntimeClient``; public jax has no wrapper for its key-value
store or ``get_live_nodes``); tested with jax 0.10.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import threading
from collections.abc import Callable
from typing import Any

import jax

__all__ = ["ProcessGroup", "start"]

_log = logging.getLogger(__name__)

_PREFIX = "edaq_jax/"
# jax's own initialisation timeout, after the watchdog's, so that the
# watchdog's message comes first.
_JAX_TIMEOUT_GRACE_S = 30
# How long the others wait for process 0's merge: they have nothing else to do,
# and if process 0 dies jax's runtime ends them anyway.
_MERGE_WAIT_S = 7 * 24 * 3600


def _default_on_timeout(message: str) -> None:
    # Logged, not printed (a library prints nothing of its own); with no handler
    # configured, logging's last-resort handler still puts it on stderr.
    _log.critical(message)
    os._exit(2)


@dataclasses.dataclass(frozen=True)
class ProcessGroup:
    """This process's view of the job.

    Attributes:
      process_id: this process, in [0, num_processes); num_processes: N;
      timeout_s: the bound on waits for the others while they set up.
    """

    process_id: int
    num_processes: int
    timeout_s: float
    client: Any = dataclasses.field(repr=False)

    @property
    def is_leader(self) -> bool:
        return self.process_id == 0

    def exchange(self, name: str, value: str) -> list[str]:
        """Every process's ``value`` for ``name``, in process order."""
        self.client.key_value_set(f"{_PREFIX}{name}/{self.process_id}", value)
        return [
            self.client.blocking_key_value_get(f"{_PREFIX}{name}/{i}", self._ms(self.timeout_s))
            for i in range(self.num_processes)
        ]

    def publish(self, name: str, value: str) -> None:
        """Process 0 sets ``name`` for the others' ``wait_for``."""
        self.client.key_value_set(f"{_PREFIX}{name}", value)

    def wait_for(self, name: str, timeout_s: float | None = None) -> str:
        """The value process 0 publishes as ``name`` (waits at most ``timeout_s``)."""
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        return self.client.blocking_key_value_get(f"{_PREFIX}{name}", self._ms(timeout_s))

    def wait_for_merge(self, name: str) -> str:
        return self.wait_for(name, _MERGE_WAIT_S)

    def barrier(self) -> tuple[int, ...]:
        """Wait until every live process is here; the processes still alive.

        A process that died (or disconnected) before it came is left out once
        its heartbeats stop (``heartbeat_timeout_s``).
        """
        live = self.client.get_live_nodes(list(range(self.num_processes)))
        return tuple(sorted(int(i) for i in live))

    def close(self) -> None:
        """Leave the job: the others at once, process 0 after they have gone."""
        if self.is_leader and self.num_processes > 1:
            # Returns when every other process has disconnected (the live-node
            # barrier drops them), so none talks to a coordinator that is gone.
            self.barrier()
        jax.distributed.shutdown()

    @staticmethod
    def _ms(seconds: float) -> int:
        return max(1, int(seconds * 1000))


def start(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    init_timeout_s: int = 300,
    heartbeat_timeout_s: int = 100,
    on_timeout: Callable[[str], None] = _default_on_timeout,
) -> ProcessGroup:
    """``jax.distributed.initialize`` with a bounded start; call before any JAX work.

    Args:
      coordinator: ``"host:port"`` of process 0, which runs the coordinator;
        None with the other two None: detected from the cluster launcher
        (SLURM, Open MPI, ...) as ``jax.distributed.initialize()`` does.
      num_processes, process_id: N and this process's index in [0, N).
      init_timeout_s: how long every process waits for all N to connect.
      heartbeat_timeout_s: after how long without heartbeats a process counts
        as dead.
      on_timeout: called (from a watchdog thread) with a one-line message if
        the start takes longer than ``init_timeout_s``; it must end the
        process (the default prints the message and exits with status 2).

    Raises:
      ValueError: nothing says where the coordinator is (no address given
        and no cluster launcher detected).
    """
    where = coordinator or "the address the cluster launcher gives"
    message = (
        f"jax.distributed did not start within {init_timeout_s} s: no coordinator answered "
        f"at {where}, or not all {num_processes or 'N'} processes connected (process 0 runs "
        "the coordinator; every process needs the same --coordinator and --num-processes)"
    )
    timer = threading.Timer(init_timeout_s, on_timeout, args=(message,))
    timer.daemon = True
    recoverable = jax.config.jax_enable_recoverability
    jax.config.update("jax_enable_recoverability", True)
    timer.start()
    try:
        jax.distributed.initialize(
            coordinator,
            num_processes,
            process_id,
            initialization_timeout=int(init_timeout_s) + _JAX_TIMEOUT_GRACE_S,
            heartbeat_timeout_seconds=int(heartbeat_timeout_s),
        )
    except (ValueError, RuntimeError) as exc:
        timer.cancel()
        jax.config.update("jax_enable_recoverability", recoverable)
        text = " ".join(str(exc).split())
        raise ValueError(f"jax.distributed.initialize: {text}") from None
    timer.cancel()
    from jax._src import distributed

    client = distributed.global_state.client
    return ProcessGroup(
        process_id=jax.process_index(),
        num_processes=jax.process_count(),
        timeout_s=float(init_timeout_s),
        client=client,
    )
