"""A sweep's memory: what the up-front check counts (``MemoryEstimate``) and its limits.

``edaq_jax.search.sweeps`` measures the shapes (``estimate_memory``, by
``jax.eval_shape`` of a lane) and checks a plan against them
(``plan_sweep``); the numbers and the limits are here.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any

import jax
import jax.numpy as jnp

__all__ = ["OUTPUT_BYTES_PER_RUN", "MemoryEstimate", "default_memory_limit"]


@dataclasses.dataclass(frozen=True)
class MemoryEstimate:
    """Bytes a sweep needs, estimated from shapes (``jax.eval_shape``).

    Attributes:
      per_run_bytes: what every run keeps until its chunk returns: its
        inputs, history (G x metrics), best gait and cost.
      per_lane_bytes: working memory of one lane while it runs: its state
        and, twice over, the full report of every sample of a population
        (the cost's intermediates); counted once per vmapped lane.
      per_run_summary_bytes: what a run keeps once its chunk is saved, when
        its histories go to disk (``plan_sweep(keep_histories=False)``, the
        sweep command): its seed, hyperparameters, indices, best cost and
        gait and report columns, and what the command's output writing
        holds per run (``OUTPUT_BYTES_PER_RUN``). Independent of G.
    """

    per_run_bytes: int
    per_lane_bytes: int
    per_run_summary_bytes: int = 0

    def device_bytes(self, runs_per_device: int, batch_size: int) -> int:
        return runs_per_device * self.per_run_bytes + batch_size * self.per_lane_bytes


# What the sweep command's output writing holds per run besides the per-run
# results (measured with tracemalloc, tests/test_sweep.py): history.npz's run,
# seed and strategy columns (a name of up to 16 characters) and best gaits,
# one generation's best cost, the float64 copies of the summary and heat map.
OUTPUT_BYTES_PER_RUN = 256

# Copies of one chunk's results the host holds at once when histories go to
# disk: the chunk as it returns, and a chunk file read back by the writer with
# the bytes of one array it converts.
_STREAMED_CHUNK_COPIES = 2


def _tree_bytes(tree: Any) -> int:
    total = 0
    for x in jax.tree.leaves(tree):
        if hasattr(x, "shape"):
            # PRNG key arrays: count their key data (two uint32 for threefry).
            itemsize = 8 if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x.dtype.itemsize
            total += math.prod(x.shape) * itemsize
    return total


def default_memory_limit(device: Any) -> int:
    """Bytes a sweep may use on ``device``: 3/4 of its memory, or half the host's RAM."""
    try:
        stats = device.memory_stats()
    except Exception:  # backends without memory statistics
        stats = None
    if stats and stats.get("bytes_limit"):
        return int(0.75 * stats["bytes_limit"])
    return _host_memory_limit()


def _host_memory_limit() -> int:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 2
    except (ValueError, OSError, AttributeError):
        return 4 * 2**30


def _gib(n: float) -> str:
    return f"{n / 2**30:.3g} GiB"
