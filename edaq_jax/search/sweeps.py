"""Sweeps: many independent runs (seeds x float hyperparameters) in one compiled call.

A sweep is a table of runs, each a seed and a value for every float field of
the strategy's ``Params`` (alpha, gamma, w_f, w_g, epsilon, ...). Runs of one
strategy (one group of shape settings: population, elites, levels,
generations) share one compiled program; each run is a *lane* of it::

    lane(seed, params) = init_run(strategy, problem, key(seed), params)
                         -> run_generations(..., num_generations)

so the key schedule is ``edaq_jax.search.fused``'s, not a copy. On every
device the lanes run in a ``lax.map`` loop (``batch_size`` of them vmapped
together per step); the run axis is sharded over the local devices with a
``Mesh`` and ``NamedSharding(P("runs"))`` (``jax.shard_map``), padded to a
multiple of the device count. Large sweeps run ``chunk_size`` runs per call.

Reproducibility: with ``batch_size=1`` (the default on CPU) each lane is the
single-run program, so lane i is bitwise ``optimize(strategy, problem,
jax.random.key(seed_i), params_i, G)`` on CPU, whatever the chunk size, the
device count or the other runs of the sweep. Vmapping runs together
(``batch_size > 1``, the default on GPUs and TPUs) batches the cost's
matrix products across runs, and XLA then rounds some float32 sums
differently: results agree to float rounding, not bitwise (docs/sweeps.md).
(The lane calls ``run_generations`` itself, not a copy of its scan: XLA then
compiles the same nested computation, which is what makes the bits agree.)

The run table (seeds x hyperparameters, their checks) is
``edaq_jax.search.sweep_table``; what a sweep returns (``SweepResult``, its
file, ``merge_results``) is ``edaq_jax.search.sweep_results``.  This module
plans (memory estimate, chunks, devices) and runs; it re-exports the public
names of both, so a user imports a sweep from here alone.

One concept (planning and running a sweep, the checks of its arguments
included, which optimize shares), so one module over 500 lines.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from edaq_jax._checks import check_count, check_size
from edaq_jax.search.fused import (
    _ByIdentity,
    as_problem_shape,
    check_run,
    init_run,
    run_generations,
)
from edaq_jax.search.strategy_setup import make_strategy
from edaq_jax.search.sweep_memory import (
    _STREAMED_CHUNK_COPIES,
    OUTPUT_BYTES_PER_RUN,
    MemoryEstimate,
    _gib,
    _host_memory_limit,
    _tree_bytes,
    default_memory_limit,
)
from edaq_jax.search.sweep_results import (
    DamagedFileError,
    SweepResult,
    best_gait_summary,
    merge_results,
)
from edaq_jax.search.sweep_table import (
    HYPERPARAMETER_RANGES,
    RunTable,
    _check_seeds,
    _grid_points,
    _lane_params,
    _seed_range,
    check_hyperparameter,
    hyperparameter_names,
    make_run_table,
)

__all__ = [
    "HYPERPARAMETER_RANGES",
    "RUN_AXIS",
    "DamagedFileError",
    "MemoryEstimate",
    "OUTPUT_BYTES_PER_RUN",
    "RunTable",
    "SweepPlan",
    "SweepResult",
    "best_gait_summary",
    "check_hyperparameter",
    "default_memory_limit",
    "estimate_memory",
    "hyperparameter_names",
    "make_run_table",
    "make_strategy",
    "merge_results",
    "optimize_sweep",
    "plan_sweep",
    "process_runs",
]

RUN_AXIS = "runs"


# Memory ----------------------------------------------------------------------


# The estimate's parts (MemoryEstimate, the limits) are edaq_jax.search.sweep_memory.


def _lane(strategy: Any, problem: Any, num_generations: int, seed: jax.Array, params: Any) -> dict:
    """One run: the single-run program, on a traced seed and params."""
    carry = init_run(strategy, problem, jax.random.key(seed), params)
    carry, history = run_generations(strategy, problem, carry, params, num_generations)
    state = carry.state
    return {
        "best_cost": state.best_cost,
        "best_key_poses": as_problem_shape(problem, state.best_key_poses, 0),
        "history": history,
    }


@functools.lru_cache(maxsize=64)
def _estimate(strategy: Any, problem_ref: _ByIdentity, num_generations: int) -> MemoryEstimate:
    problem = problem_ref.value
    params = strategy.default_params()
    seed = jax.ShapeDtypeStruct((), jnp.uint32)
    out = jax.eval_shape(functools.partial(_lane, strategy, problem, num_generations), seed, params)
    state = jax.eval_shape(lambda k: init_run(strategy, problem, k, params), jax.random.key(0))
    lower = np.asarray(problem.lower)
    gait = jax.ShapeDtypeStruct(lower.shape, jnp.asarray(lower).dtype)
    try:
        report = _tree_bytes(jax.eval_shape(problem.evaluate, gait))
    except Exception:  # a problem without a traceable evaluate: count the population only
        report = 0
    per_run = _tree_bytes(out) + _tree_bytes(params) + 8
    per_lane = 4 * _tree_bytes(state) + 2 * strategy.population_size * (report + lower.nbytes)
    # Kept per run: best cost and gait; hyperparameters as the table's float64;
    # seed, configuration and run index; the report columns (bool, 2 x float32).
    fields = len(jax.tree.leaves(params))
    kept = _tree_bytes(out) - _tree_bytes(out["history"]) + 8 * fields + 4 + 16 + 9
    return MemoryEstimate(
        per_run_bytes=int(per_run),
        per_lane_bytes=int(per_lane),
        per_run_summary_bytes=int(kept + OUTPUT_BYTES_PER_RUN),
    )


def estimate_memory(strategy: Any, problem: Any, num_generations: int) -> MemoryEstimate:
    """Per-run and per-lane bytes of a sweep of ``strategy`` on ``problem``."""
    return _estimate(strategy, _ByIdentity(problem), int(num_generations))


# The compiled chunk ---------------------------------------------------------


def _local_lanes(
    strategy: Any, problem: Any, num_generations: int, batch_size: int, seeds: Any, params: Any
) -> dict:
    """Every lane on one device: a lax.map loop, ``batch_size`` lanes vmapped per step."""
    one = functools.partial(_lane, strategy, problem, num_generations)
    n = seeds.shape[0]
    if batch_size == 1:
        return jax.lax.map(lambda x: one(*x), (seeds, params))
    if batch_size >= n:
        return jax.vmap(one)(seeds, params)
    blocks = jax.tree.map(
        lambda x: x.reshape(n // batch_size, batch_size, *x.shape[1:]), (seeds, params)
    )
    out = jax.lax.map(lambda x: jax.vmap(one)(*x), blocks)
    return jax.tree.map(lambda x: x.reshape(n, *x.shape[2:]), out)


@functools.partial(
    jax.jit, static_argnames=("strategy", "problem_ref", "num_generations", "batch_size", "mesh")
)
def _sweep_chunk(
    strategy: Any,
    problem_ref: _ByIdentity,
    seeds: jax.Array,
    params: Any,
    *,
    num_generations: int,
    batch_size: int,
    mesh: Mesh | None,
) -> dict:
    body = functools.partial(_local_lanes, strategy, problem_ref.value, num_generations, batch_size)
    if mesh is None:
        return body(seeds, params)
    spec = PartitionSpec(RUN_AXIS)
    return jax.shard_map(body, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)(
        seeds, params
    )


# Plans -----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SweepPlan:
    """A validated sweep, cut into chunks; ``run_chunk(i)`` computes chunk i.

    Build with ``plan_sweep``. Attributes:
      strategy, problem, params (base values of the fields not swept);
      table: the runs this plan computes; num_generations: G;
      chunk_size: runs per compiled call (the last chunk may be shorter);
      devices: the devices the run axis is sharded over;
      batch_size: lanes vmapped together per step on a device;
      memory: the estimate the plan was checked against.
    """

    strategy: Any
    problem: Any
    params: Any
    table: RunTable
    num_generations: int
    chunk_size: int
    devices: tuple
    batch_size: int
    memory: MemoryEstimate

    @property
    def num_runs(self) -> int:
        return len(self.table)

    @property
    def num_chunks(self) -> int:
        return -(-self.num_runs // self.chunk_size)

    def chunk_slice(self, index: int) -> slice:
        """Rows of ``table`` in chunk ``index``."""
        if not 0 <= index < self.num_chunks:
            raise ValueError(f"chunk index = {index}: must be in [0, {self.num_chunks})")
        start = index * self.chunk_size
        return slice(start, min(start + self.chunk_size, self.num_runs))

    @property
    def mesh(self) -> Mesh | None:
        if len(self.devices) == 1:
            return None
        return _mesh(self.devices)

    def _chunk_call(self, index: int) -> tuple[RunTable, tuple, dict]:
        """Chunk ``index``'s table and the arguments of its ``_sweep_chunk`` call."""
        table = self.table.take(self.chunk_slice(index))
        n = len(table)
        # Pad to a multiple of (devices x batch); padded lanes repeat the last run.
        multiple = len(self.devices) * self.batch_size
        padded = -(-n // multiple) * multiple
        pad = np.concatenate([np.arange(n), np.full(padded - n, n - 1)])
        lane_table = table.take(pad)
        seeds = lane_table.seeds
        params = _lane_params(self.strategy, self.params, lane_table)
        mesh = self.mesh
        if mesh is None:
            put = functools.partial(jax.device_put, device=self.devices[0])
        else:
            sharding = NamedSharding(mesh, PartitionSpec(RUN_AXIS))
            put = functools.partial(jax.device_put, device=sharding)
        seeds, params = jax.tree.map(put, (seeds, params))
        lanes_per_device = padded // len(self.devices)
        args = (self.strategy, _ByIdentity(self.problem), seeds, params)
        static = {
            "num_generations": self.num_generations,
            "batch_size": min(self.batch_size, lanes_per_device),
            "mesh": mesh,
        }
        return table, args, static

    def lower_chunk(self, index: int) -> jax.stages.Lowered:
        """Chunk ``index``'s program, lowered and not run (``.compile()`` compiles it,
        filling the persistent compilation cache where it is on)."""
        _, args, static = self._chunk_call(index)
        return _sweep_chunk.lower(*args, **static)

    def run_chunk(self, index: int) -> SweepResult:
        """Compute chunk ``index``: one compiled call (compiled once per padded size)."""
        table, args, static = self._chunk_call(index)
        n = len(table)
        out = _sweep_chunk(*args, **static)
        out = jax.tree.map(lambda x: np.asarray(x)[:n], out)
        best_cost = out["best_cost"]
        summary = best_gait_summary(self.problem, out["best_key_poses"])
        return SweepResult(
            table=table,
            best_cost=best_cost,
            best_key_poses=out["best_key_poses"],
            feasible=summary["feasible"] & np.isfinite(best_cost),
            zmp_margin_min_m=summary["zmp_margin_min_m"],
            peak_torque_nm=summary["peak_torque_nm"],
            history=out["history"],
            num_generations=self.num_generations,
            population_size=int(self.strategy.population_size),
        )

    def run(self, progress: Callable[[int, SweepResult], None] | None = None) -> SweepResult:
        """Every chunk in order; ``progress(index, chunk_result)`` after each."""
        parts = []
        for i in range(self.num_chunks):
            parts.append(self.run_chunk(i))
            if progress is not None:
                progress(i, parts[-1])
        return merge_results(parts)


@functools.lru_cache(maxsize=16)
def _mesh(devices: tuple) -> Mesh:
    return Mesh(np.asarray(devices, dtype=object), (RUN_AXIS,))


def _check_devices(devices: Any) -> tuple:
    if devices is None:
        return tuple(jax.local_devices())
    devices = tuple(devices)
    if not devices:
        raise ValueError("devices = (): must hold at least one device")
    local = set(jax.local_devices(backend=devices[0].platform))
    for d in devices:
        if d not in local:
            raise ValueError(f"devices: {d!r} is not a local device of this process")
    if len(set(devices)) != len(devices):
        raise ValueError(f"devices = {devices!r}: must not repeat a device")
    return devices


def plan_sweep(
    strategy: Any,
    problem: Any,
    seeds: Any,
    params_grid: Mapping[str, Sequence[float]] | Sequence[Mapping[str, float]] | None = None,
    num_generations: int = 100,
    chunk_size: int | None = None,
    devices: Sequence[Any] | None = None,
    *,
    params: Any = None,
    batch_size: int | None = None,
    max_memory_bytes: int | None = None,
    runs: slice | None = None,
    keep_histories: bool = True,
) -> SweepPlan:
    """Validate a sweep and cut it into chunks; computes nothing (but traces shapes).

    Arguments as ``optimize_sweep``, and ``keep_histories``: True (what
    ``SweepPlan.run`` does) checks the memory of every run's results held
    at once, histories included; False is for a caller that saves each
    chunk and keeps only its per-run results (``SweepResult`` without
    ``history``), as the sweep command does: the check then counts every
    run's ``per_run_summary_bytes`` and one chunk's histories, so the
    number of runs no longer multiplies the histories.

    Raises:
      FieldTypeError: a strategy, problem, params or size of the wrong type.
      ValueError: bad seeds, grid, params, sizes or devices, or a sweep whose
        memory estimate exceeds the limit (naming the largest chunk size
        that fits).
    """
    num_generations = check_count("num_generations", num_generations)
    params = check_run(strategy, problem, params)  # what optimize checks
    devices = _check_devices(devices)
    if batch_size is None:
        batch_size = 1 if devices[0].platform == "cpu" else 0  # 0: all lanes of the chunk
    else:
        batch_size = check_count("batch_size", batch_size)
    if chunk_size is not None:
        chunk_size = check_count("chunk_size", chunk_size)
    if max_memory_bytes is not None:
        max_memory_bytes = check_size("max_memory_bytes", max_memory_bytes, "bytes")
    # Check the grid and the size before building a table of it.
    _, points = _grid_points(
        params_grid, hyperparameter_names(strategy, params), type(strategy).__name__
    )
    seed_range = _seed_range(seeds)
    n_seeds = len(seed_range) if seed_range is not None else _check_seeds(seeds).size
    total = n_seeds * len(points)
    if runs is not None:
        if not isinstance(runs, slice):
            raise ValueError(f"runs = {runs!r}: must be a slice of the run table")
        total = len(range(total)[runs])
    memory = estimate_memory(strategy, problem, num_generations)
    host_limit = _host_memory_limit() if max_memory_bytes is None else int(max_memory_bytes)
    # On CPU the devices' buffers live in host memory beside the results.
    shared = devices[0].platform == "cpu"
    if shared:
        device_limit = host_limit
    else:
        device_limit = (
            default_memory_limit(devices[0]) if max_memory_bytes is None else int(max_memory_bytes)
        )

    def host_need(chunk: int) -> int:
        """Bytes the results need on the host, with chunks of ``chunk`` runs."""
        if keep_histories:
            return total * memory.per_run_bytes
        streamed = _STREAMED_CHUNK_COPIES * chunk * memory.per_run_bytes
        return total * memory.per_run_summary_bytes + streamed

    if host_need(1) > host_limit:
        raise ValueError(
            f"sweep of {total} runs: the results need about {_gib(host_need(1))} of host "
            f"memory, above the limit {_gib(host_limit)}; split it (runs=slice, or fewer "
            "seeds or values)"
        )
    d = len(devices)

    def need(chunk: int) -> int:
        """Bytes against ``device_limit``: per device, or in all (with the results) on CPU."""
        per_device = -(-chunk // d)
        lanes = per_device if batch_size == 0 else min(batch_size, per_device)
        one = memory.device_bytes(per_device, lanes)
        return host_need(chunk) + d * one if shared else one

    chunk = total if chunk_size is None else min(chunk_size, total)
    if not shared and host_need(chunk) > host_limit:
        fits = (host_limit - total * memory.per_run_summary_bytes) // (
            _STREAMED_CHUNK_COPIES * memory.per_run_bytes
        )
        raise ValueError(
            f"sweep of {total} runs with chunk_size = {chunk}: the results need about "
            f"{_gib(host_need(chunk))} of host memory, above the limit {_gib(host_limit)}: "
            f"pass chunk_size <= {max(int(fits), 1)}"
        )
    if need(chunk) > device_limit:
        fits = 0
        lo, hi = 1, chunk
        while lo <= hi:  # the largest chunk that fits
            mid = (lo + hi) // 2
            if need(mid) <= device_limit:
                fits, lo = mid, mid + 1
            else:
                hi = mid - 1
        what = "without chunking" if chunk_size is None else f"with chunk_size = {chunk}"
        hint = f"pass chunk_size <= {fits}" if fits else "no chunk size fits; use more devices"
        where = "in host memory (CPU)" if shared else "per device"
        raise ValueError(
            f"sweep of {total} runs {what} needs about {_gib(need(chunk))} {where} "
            f"({memory.per_run_bytes} bytes per run), above the limit {_gib(device_limit)}: "
            f"{hint}"
        )
    table = make_run_table(strategy, seeds, params_grid, params)
    if runs is not None:
        table = table.take(runs)
        if len(table) == 0:
            raise ValueError(f"runs = {runs!r}: selects no run of the table")
    lanes_per_chunk = -(-chunk // d)
    if batch_size == 0:
        batch_size = lanes_per_chunk
    return SweepPlan(
        strategy=strategy,
        problem=problem,
        params=params,
        table=table,
        num_generations=num_generations,
        chunk_size=chunk,
        devices=devices,
        batch_size=min(batch_size, lanes_per_chunk),
        memory=memory,
    )


# The arguments of plan_sweep, on purpose: optimize_sweep plans the sweep, then runs it.
def optimize_sweep(
    strategy: Any,
    problem: Any,
    seeds: Any,
    params_grid: Mapping[str, Sequence[float]] | Sequence[Mapping[str, float]] | None = None,
    num_generations: int = 100,
    chunk_size: int | None = None,
    devices: Sequence[Any] | None = None,
    *,
    params: Any = None,
    batch_size: int | None = None,
    max_memory_bytes: int | None = None,
    runs: slice | None = None,
) -> SweepResult:
    """Run ``strategy`` on ``problem`` for every seed and grid point.

    Run r is ``optimize(strategy, problem, jax.random.key(seed_r), params_r,
    num_generations)``, bitwise on CPU with ``batch_size=1``.

    Args:
      strategy: immutable strategy configuration (one group of shape
        settings), e.g. ``EDAQ.from_problem(problem)``.
      problem: the problem (``GaitProblem`` or the same interface).
      seeds: a count n (seeds 0 .. n - 1) or a sequence of distinct ints in
        [0, 2**32) (a repeated seed is refused: it would repeat a run
        exactly and count it twice in the medians).
      params_grid: ``{field: values}`` over float Params fields (Cartesian
        product, seeds varying fastest), a sequence of ``{field: value}``
        configurations, or None (``params`` only).
      num_generations: G per run.
      chunk_size: runs per compiled call (None: all at once, if the memory
        estimate allows).
      devices: the devices to shard the run axis over (default all local ones).
      params: values of the fields the grid leaves alone (default the
        strategy's defaults), checked as the grid is (``check_params``).
      batch_size: lanes vmapped together per step on a device, an integer
        >= 1: 1 (the CPU default) reproduces single runs bitwise; a number
        at least the lanes of a device vmaps them all at once, what None
        does on GPUs and TPUs.
      max_memory_bytes: the limit of the memory check, a finite number > 0
        (default 3/4 of a device's memory, half the host's RAM on CPU).
      runs: a slice of the run table to compute (e.g. ``process_runs(n)`` on
        one host of many); the result keeps the table's run indices.

    Returns:
      ``SweepResult`` with per-run best_cost, best_key_poses, feasible,
      zmp_margin_min_m, peak_torque_nm and history (R, G).
    """
    plan = plan_sweep(
        strategy,
        problem,
        seeds,
        params_grid,
        num_generations,
        chunk_size,
        devices,
        params=params,
        batch_size=batch_size,
        max_memory_bytes=max_memory_bytes,
        runs=runs,
    )
    return plan.run()


# Many hosts --------------------------------------------------------------------


def process_runs(
    num_runs: int, process_index: int | None = None, process_count: int | None = None
) -> slice:
    """This process's contiguous share of ``num_runs`` runs (sizes differ by at most 1).

    With ``jax.distributed.initialize()`` called first, the defaults are
    ``jax.process_index()`` and ``jax.process_count()``. Pass the slice as
    ``optimize_sweep(..., runs=...)``; ``merge_results`` joins the parts.
    """
    num_runs = check_count("num_runs", num_runs)
    index = jax.process_index() if process_index is None else process_index
    count = jax.process_count() if process_count is None else process_count
    count = check_count("process_count", count)
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
        raise ValueError(f"process_index = {index!r}: must be an integer")
    if not 0 <= index < count:
        raise ValueError(f"process_index = {index}: must be in [0, process_count = {count})")
    base, extra = divmod(num_runs, count)
    start = index * base + min(index, extra)
    return slice(start, start + base + (1 if index < extra else 0))
