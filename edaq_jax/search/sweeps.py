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
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import math
import os
import zipfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from edaq_jax.biped.problem import GaitProblem, gait_report
from edaq_jax.search.fused import _ByIdentity, init_run, run_generations
from edaq_jax.strategies import EDAQ, UMDA, GaussianEDA, RandomSearch

__all__ = [
    "HYPERPARAMETER_RANGES",
    "RUN_AXIS",
    "STRATEGY_NAMES",
    "MemoryEstimate",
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

# Allowed values of every known Params field: (low, high, low_closed, high_closed).
# A field not listed here (a new strategy's) must only be finite.
HYPERPARAMETER_RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "alpha": (0.0, 1.0, False, True),  # learning rate, eq. (12), (13); UMDA; Gaussian EDA
    "gamma": (0.0, 1.0, True, True),  # discount of eq. (12)
    "w_f": (0.0, math.inf, True, False),  # reward weights of eq. (15)
    "w_g": (0.0, math.inf, True, False),
    "epsilon": (0.0, 1.0, True, True),  # exploration floor
    "init_std": (0.0, 1.0, False, True),  # Gaussian EDA, fractions of a joint's range
    "std_floor": (0.0, 1.0, True, True),
}

# The order of hyperparameter columns in tables; others follow alphabetically.
_FIELD_ORDER = tuple(HYPERPARAMETER_RANGES)

STRATEGY_NAMES = ("edaq", "umda", "random", "gaussian")

_SEED_LIMIT = 2**32


def make_strategy(
    name: str,
    problem: Any,
    population_size: int = 16,
    num_elites: int = 4,
    num_levels: int = 20,
) -> Any:
    """The strategy ``name`` (one of ``STRATEGY_NAMES``, or ``"edaq:<variant>"``).

    Sizes a strategy does not have (random search: elites and levels; the
    Gaussian EDA: levels) are ignored.
    """
    base, colon, variant = name.partition(":")
    if base == "edaq":
        if colon:  # "edaq:<variant>", an EDA_Q reading by name
            return EDAQ.from_problem(problem, population_size, num_elites, num_levels, variant)
        return EDAQ.from_problem(problem, population_size, num_elites, num_levels)
    if name == "umda":
        return UMDA.from_problem(problem, population_size, num_elites, num_levels)
    if name == "gaussian":
        return GaussianEDA.from_problem(problem, population_size, num_elites)
    if name == "random":
        return RandomSearch.from_problem(problem, population_size)
    raise ValueError(f"strategy = {name!r}: must be one of {', '.join(STRATEGY_NAMES)}")


# Hyperparameters -----------------------------------------------------------


def hyperparameter_names(strategy: Any, params: Any = None) -> tuple[str, ...]:
    """The sweepable fields of the strategy's Params: scalar float leaves."""
    if params is None:
        params = strategy.default_params()
    names = []
    for field in dataclasses.fields(params):
        value = getattr(params, field.name)
        if np.ndim(value) == 0 and jnp.issubdtype(jnp.asarray(value).dtype, jnp.floating):
            names.append(field.name)
    return _ordered(names)


def _ordered(names: Iterable[str]) -> tuple[str, ...]:
    names = set(names)
    known = [n for n in _FIELD_ORDER if n in names]
    return tuple(known + sorted(names - set(known)))


def _range_text(name: str) -> str:
    lo, hi, lo_closed, hi_closed = HYPERPARAMETER_RANGES[name]
    left = "[" if lo_closed else "("
    right = "]" if hi_closed else ")"
    hi_text = "inf" if math.isinf(hi) else f"{hi:g}"
    return f"{left}{lo:g}, {hi_text}{right}"


def check_hyperparameter(name: str, value: Any) -> float:
    """``value`` as a float, or ``ValueError`` naming the field, value and range."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} = {value!r}: must be a number")
    x = float(value)
    if name in HYPERPARAMETER_RANGES:
        lo, hi, lo_closed, hi_closed = HYPERPARAMETER_RANGES[name]
        ok = math.isfinite(x) and (x >= lo if lo_closed else x > lo)
        ok = ok and (x <= hi if hi_closed else x < hi)
        if not ok:
            raise ValueError(f"{name} = {x!r}: must be in {_range_text(name)}")
    elif not math.isfinite(x):
        raise ValueError(f"{name} = {x!r}: must be finite")
    return x


def _shortest(value: Any) -> float:
    """The shortest decimal that rounds to ``value`` in its own dtype, as a float.

    A float32 default 0.1 is recorded as 0.1 (not 0.10000000149011612):
    casting it back to float32 gives the value the run used.
    """
    x = np.asarray(value)
    return float(np.format_float_positional(x[()], unique=True, trim="-"))


# The run table ---------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RunTable:
    """The runs of one strategy's sweep, in run order.

    Attributes:
      seeds: (R,) uint32 seeds; run r uses ``jax.random.key(seeds[r])``.
      values: field -> (R,) float64, the value of every hyperparameter
        (``hyperparameter_names``) in every run, swept or not.
      swept: the fields the grid set, in the order given.
      configuration: (R,) int, index of the run's grid point (its
        hyperparameter combination); runs of one configuration differ only
        in the seed.
      run_index: (R,) int, the run's row in the full table (a slice of a
        table keeps its rows' indices).
    """

    seeds: np.ndarray
    values: dict[str, np.ndarray]
    swept: tuple[str, ...]
    configuration: np.ndarray
    run_index: np.ndarray

    def __len__(self) -> int:
        return int(self.seeds.shape[0])

    @property
    def fields(self) -> tuple[str, ...]:
        return tuple(self.values)

    def take(self, index: Any) -> RunTable:
        """The runs ``index`` (a slice or integer array) of this table."""
        return RunTable(
            seeds=self.seeds[index],
            values={k: v[index] for k, v in self.values.items()},
            swept=self.swept,
            configuration=self.configuration[index],
            run_index=self.run_index[index],
        )

    def rows(self) -> list[dict[str, Any]]:
        """One dict per run: run, seed, configuration and every hyperparameter."""
        out = []
        for r in range(len(self)):
            row = {
                "run": int(self.run_index[r]),
                "seed": int(self.seeds[r]),
                "configuration": int(self.configuration[r]),
            }
            row.update({k: float(v[r]) for k, v in self.values.items()})
            out.append(row)
        return out


def _seed_range(seeds: Any) -> range | None:
    """A count or a range as a checked range (not enumerated); None for other input."""
    if isinstance(seeds, (int, np.integer)) and not isinstance(seeds, bool):
        if seeds < 1:
            raise ValueError(f"seeds = {seeds!r}: a count must be >= 1")
        seeds = range(int(seeds))
    if not isinstance(seeds, range):
        return None
    if len(seeds) == 0:
        raise ValueError(f"seeds = {seeds!r}: must hold at least one seed")
    for s in (seeds[0], seeds[-1]):
        if not 0 <= s < _SEED_LIMIT:
            raise ValueError(f"seeds = {seeds!r}: {s} is outside [0, 2**32)")
    return seeds


def _check_seeds(seeds: Any) -> np.ndarray:
    as_range = _seed_range(seeds)
    if as_range is not None:
        return np.arange(as_range.start, as_range.stop, as_range.step, dtype=np.int64).astype(
            np.uint32
        )
    try:
        array = np.asarray(list(seeds) if not isinstance(seeds, np.ndarray) else seeds)
    except TypeError:
        raise ValueError(f"seeds = {seeds!r}: must be a count or a sequence of integers") from None
    if array.ndim != 1 or array.size == 0:
        raise ValueError(f"seeds = {seeds!r}: must hold at least one seed (a 1-D sequence)")
    if array.dtype == bool or not np.issubdtype(array.dtype, np.integer):
        raise ValueError(f"seeds = {seeds!r}: must be integers")
    bad = (array < 0) | (array >= _SEED_LIMIT)
    if bad.any():
        raise ValueError(
            f"seeds[{int(np.argmax(bad))}] = {int(array[bad][0])}: must be in [0, 2**32)"
        )
    return array.astype(np.uint32)


def _grid_points(
    params_grid: Mapping[str, Sequence[float]] | Sequence[Mapping[str, float]] | None,
    names: tuple[str, ...],
    strategy_name: str,
) -> tuple[tuple[str, ...], list[dict[str, float]]]:
    """(swept fields, list of configurations) from a grid or an explicit list."""

    def check_name(name: Any) -> str:
        if name not in names:
            allowed = ", ".join(names) if names else "none (it has no float hyperparameters)"
            raise ValueError(
                f"params_grid: {name!r} is not a hyperparameter of {strategy_name}; "
                f"allowed: {allowed}"
            )
        return name

    if params_grid is None:
        return (), [{}]
    if isinstance(params_grid, Mapping):
        swept = tuple(check_name(k) for k in params_grid)
        axes = []
        for name in swept:
            values = params_grid[name]
            if isinstance(values, (str, bytes)) or not isinstance(values, Iterable):
                values = [values]
            values = [check_hyperparameter(name, v) for v in values]
            if not values:
                raise ValueError(f"params_grid[{name!r}] = []: must hold at least one value")
            axes.append(values)
        return swept, [dict(zip(swept, combo, strict=True)) for combo in itertools.product(*axes)]
    points = list(params_grid)
    if not points:
        raise ValueError("params_grid = []: must hold at least one configuration")
    swept: list[str] = []
    out = []
    for i, point in enumerate(points):
        if not isinstance(point, Mapping):
            raise ValueError(f"params_grid[{i}] = {point!r}: must be a mapping field -> value")
        for name in point:
            check_name(name)
            if name not in swept:
                swept.append(name)
        out.append({k: check_hyperparameter(k, v) for k, v in point.items()})
    return tuple(swept), out


def make_run_table(
    strategy: Any,
    seeds: Any,
    params_grid: Mapping[str, Sequence[float]] | Sequence[Mapping[str, float]] | None = None,
    params: Any = None,
) -> RunTable:
    """Every configuration of the grid, each with every seed (seeds vary fastest).

    Args:
      seeds: a count n (seeds 0 .. n - 1) or a sequence of integers in [0, 2**32).
      params_grid: ``{field: values}`` (the Cartesian product of the value
        lists), or a sequence of ``{field: value}`` configurations (for paired
        values such as (w_f, w_g)), or None (one configuration: ``params``).
      params: the values of the fields the grid leaves alone; default
        ``strategy.default_params()``.

    Raises:
      ValueError: empty seeds or grid, an unknown field, a value out of range.
    """
    if params is None:
        params = strategy.default_params()
    names = hyperparameter_names(strategy, params)
    seeds = _check_seeds(seeds)
    swept, points = _grid_points(params_grid, names, type(strategy).__name__)
    base = {name: _shortest(getattr(params, name)) for name in names}
    n_seeds, n_points = seeds.size, len(points)
    values = {
        name: np.repeat([p.get(name, base[name]) for p in points], n_seeds).astype(np.float64)
        for name in names
    }
    return RunTable(
        seeds=np.tile(seeds, n_points),
        values=values,
        swept=swept,
        configuration=np.repeat(np.arange(n_points), n_seeds),
        run_index=np.arange(n_seeds * n_points),
    )


def _lane_params(strategy: Any, params: Any, table: RunTable) -> Any:
    """Params with a leading run axis: swept fields from the table, others broadcast."""
    if params is None:
        params = strategy.default_params()
    names = set(table.values)
    changes = {}
    r = len(table)
    for field in dataclasses.fields(params):
        leaf = jnp.asarray(getattr(params, field.name))
        if field.name in names:
            changes[field.name] = np.asarray(table.values[field.name], dtype=leaf.dtype)
        else:
            changes[field.name] = np.broadcast_to(np.asarray(leaf), (r, *leaf.shape))
    return dataclasses.replace(params, **changes)


# Results -------------------------------------------------------------------


@dataclasses.dataclass
class SweepResult:
    """Outcome of a sweep (or of a slice of one); numpy arrays, run order.

    Attributes:
      table: the runs (seed and hyperparameters of each).
      best_cost: (R,) best cost of each run (+inf if none was finite).
      best_key_poses: (R, Nm, Nq) radians, each run's best gait.
      feasible: (R,) bool, the best gait satisfies every constraint.
      zmp_margin_min_m: (R,) min over samples of the best gait's distance
        from the ZMP to the nearer support edge (NaN for a problem that is not
        a ``GaitProblem``).
      peak_torque_nm: (R,) max |tau| over samples and joints (NaN likewise).
      history: metric -> (R, G), each run's per-generation ``tell`` metrics
        (``best_cost`` is the best so far).
      num_generations, population_size: G and N (evaluations = N * G per run).
    """

    table: RunTable
    best_cost: np.ndarray
    best_key_poses: np.ndarray
    feasible: np.ndarray
    zmp_margin_min_m: np.ndarray
    peak_torque_nm: np.ndarray
    history: dict[str, np.ndarray]
    num_generations: int
    population_size: int

    def __len__(self) -> int:
        return len(self.table)

    @property
    def evaluations(self) -> int:
        """Cost evaluations per run: population size x generations."""
        return self.population_size * self.num_generations

    _ARRAYS = ("best_cost", "best_key_poses", "feasible", "zmp_margin_min_m", "peak_torque_nm")

    def take(self, index: Any) -> SweepResult:
        """The runs ``index`` (slice or integer array) of this result."""
        return dataclasses.replace(
            self,
            table=self.table.take(index),
            history={k: v[index] for k, v in self.history.items()},
            **{k: getattr(self, k)[index] for k in self._ARRAYS},
        )

    def save(self, path: str | os.PathLike) -> Path:
        """Write to an .npz atomically (a temporary file, fsync, then rename).

        The file holds a sha256 of all its arrays (``integrity``), which
        ``load`` checks besides the zip format's CRC-32 of each array.
        """
        path = Path(path)
        arrays = {k: getattr(self, k) for k in self._ARRAYS}
        arrays.update({f"history/{k}": v for k, v in self.history.items()})
        arrays.update({f"values/{k}": v for k, v in self.table.values.items()})
        arrays.update(
            seeds=self.table.seeds,
            configuration=self.table.configuration,
            run_index=self.table.run_index,
        )
        meta = {
            "swept": list(self.table.swept),
            "num_generations": self.num_generations,
            "population_size": self.population_size,
        }
        arrays["meta"] = np.asarray(json.dumps(meta))
        arrays[_INTEGRITY_KEY] = np.asarray(_arrays_digest(arrays))
        from edaq_jax.io.export import write_npz_atomic

        write_npz_atomic(path, arrays)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> SweepResult:
        """Read a result written by ``save``.

        Raises:
          DamagedFileError: the file is truncated, fails a CRC-32 or its sha256
            record, or lacks an array (``OSError`` if it cannot be read at all).
        """
        try:
            # Our own file object: np.load leaks its own when the zip is unreadable.
            with open(path, "rb") as f, np.load(f, allow_pickle=False) as npz:
                data = {k: npz[k] for k in npz.files}
            if _INTEGRITY_KEY in data:
                recorded = str(data.pop(_INTEGRITY_KEY))
                if recorded != _arrays_digest(data):
                    raise DamagedFileError(f"{path}: arrays differ from their sha256 record")
            return cls._from_arrays(data)
        except (zipfile.BadZipFile, EOFError, KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, DamagedFileError):
                raise
            raise DamagedFileError(f"{path}: damaged ({type(exc).__name__}: {exc})") from None

    @classmethod
    def _from_arrays(cls, data: Mapping[str, np.ndarray]) -> SweepResult:
        files = list(data)
        meta = json.loads(str(data["meta"]))
        table = RunTable(
            seeds=data["seeds"],
            values={k.split("/", 1)[1]: data[k] for k in files if k.startswith("values/")},
            swept=tuple(meta["swept"]),
            configuration=data["configuration"],
            run_index=data["run_index"],
        )
        return cls(
            table=table,
            history={k.split("/", 1)[1]: data[k] for k in files if k.startswith("history/")},
            num_generations=int(meta["num_generations"]),
            population_size=int(meta["population_size"]),
            **{k: data[k] for k in cls._ARRAYS},
        )


_INTEGRITY_KEY = "integrity"


class DamagedFileError(ValueError):
    """A sweep result file that is truncated or whose bytes changed since ``save``."""


def _arrays_digest(arrays: Mapping[str, Any]) -> str:
    """sha256 over every array's name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def merge_results(parts: Sequence[SweepResult]) -> SweepResult:
    """Join results of one table's slices (chunks, processes) in run-index order."""
    if not parts:
        raise ValueError("parts = []: must hold at least one SweepResult")
    first = parts[0]
    for p in parts[1:]:
        if (p.num_generations, p.population_size, p.table.fields) != (
            first.num_generations,
            first.population_size,
            first.table.fields,
        ):
            raise ValueError("merge_results: parts come from different sweeps")
    cat = lambda xs: np.concatenate(list(xs))  # noqa: E731
    index = cat(p.table.run_index for p in parts)
    order = np.argsort(index, kind="stable")
    if np.any(np.diff(index[order]) == 0):
        raise ValueError("merge_results: a run appears in more than one part")
    table = RunTable(
        seeds=cat(p.table.seeds for p in parts)[order],
        values={k: cat(p.table.values[k] for p in parts)[order] for k in first.table.fields},
        swept=first.table.swept,
        configuration=cat(p.table.configuration for p in parts)[order],
        run_index=index[order],
    )
    return SweepResult(
        table=table,
        history={k: cat(p.history[k] for p in parts)[order] for k in first.history},
        num_generations=first.num_generations,
        population_size=first.population_size,
        **{k: cat(getattr(p, k) for p in parts)[order] for k in SweepResult._ARRAYS},
    )


# Best-gait summaries ---------------------------------------------------------

_SUMMARY_BLOCK = 256


@jax.jit
def _gait_summary(problem: GaitProblem, key_poses: jax.Array) -> dict[str, jax.Array]:
    report = jax.vmap(gait_report, in_axes=(None, 0))(problem, key_poses)
    return {
        "feasible": report.feasible,
        "zmp_margin_min_m": jnp.min(report.zmp_margin_m, axis=-1),
        "peak_torque_nm": jnp.max(jnp.abs(report.tau), axis=(-2, -1)),
    }


def best_gait_summary(problem: Any, key_poses: Any) -> dict[str, np.ndarray]:
    """Feasibility, minimum ZMP margin and peak torque of a batch of gaits.

    One jitted ``jax.vmap(gait_report)`` per block of 256 gaits (the last
    block padded, so one compilation serves any batch size).

    Args:
      key_poses: (R, Nm, Nq) radians.

    Returns:
      ``feasible`` (R,) bool, ``zmp_margin_min_m`` (R,) m, ``peak_torque_nm``
      (R,) N m. For a problem that is not a ``GaitProblem`` ``feasible`` comes
      from ``problem.population_cost_and_aux`` (False where it has none) and
      the other two are NaN.
    """
    key_poses = np.asarray(key_poses)
    r = key_poses.shape[0]
    if not isinstance(problem, GaitProblem):
        _, aux = problem.population_cost_and_aux(jnp.asarray(key_poses))
        feasible = np.asarray(aux.get("feasible", np.zeros(r, bool)), dtype=bool).reshape(r)
        nan = np.full(r, np.nan)
        return {"feasible": feasible, "zmp_margin_min_m": nan, "peak_torque_nm": nan.copy()}
    block = _SUMMARY_BLOCK
    padded = -(-r // block) * block
    x = np.concatenate([key_poses, np.repeat(key_poses[-1:], padded - r, axis=0)])
    parts = [_gait_summary(problem, jnp.asarray(x[i : i + block])) for i in range(0, padded, block)]
    return {k: np.concatenate([np.asarray(p[k]) for p in parts])[:r] for k in parts[0]}


# Memory ----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MemoryEstimate:
    """Bytes a sweep needs, estimated from shapes (``jax.eval_shape``).

    Attributes:
      per_run_bytes: what every run keeps until its chunk returns: its
        inputs, history (G x metrics), best gait and cost.
      per_lane_bytes: working memory of one lane while it runs: its state
        and, twice over, the full report of every sample of a population
        (the cost's intermediates); counted once per vmapped lane.
    """

    per_run_bytes: int
    per_lane_bytes: int

    def device_bytes(self, runs_per_device: int, batch_size: int) -> int:
        return runs_per_device * self.per_run_bytes + batch_size * self.per_lane_bytes


def _tree_bytes(tree: Any) -> int:
    total = 0
    for x in jax.tree.leaves(tree):
        if hasattr(x, "shape"):
            # PRNG key arrays: count their key data (two uint32 for threefry).
            itemsize = 8 if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x.dtype.itemsize
            total += math.prod(x.shape) * itemsize
    return total


def _lane(strategy: Any, problem: Any, num_generations: int, seed: jax.Array, params: Any) -> dict:
    """One run: the single-run program, on a traced seed and params."""
    carry = init_run(strategy, problem, jax.random.key(seed), params)
    carry, history = run_generations(strategy, problem, carry, params, num_generations)
    state = carry.state
    return {
        "best_cost": state.best_cost,
        "best_key_poses": state.best_key_poses,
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
    return MemoryEstimate(per_run_bytes=int(per_run), per_lane_bytes=int(per_lane))


def estimate_memory(strategy: Any, problem: Any, num_generations: int) -> MemoryEstimate:
    """Per-run and per-lane bytes of a sweep of ``strategy`` on ``problem``."""
    return _estimate(strategy, _ByIdentity(problem), int(num_generations))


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

    def run_chunk(self, index: int) -> SweepResult:
        """Compute chunk ``index``: one compiled call (compiled once per padded size)."""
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
        out = _sweep_chunk(
            self.strategy,
            _ByIdentity(self.problem),
            seeds,
            params,
            num_generations=self.num_generations,
            batch_size=min(self.batch_size, lanes_per_device),
            mesh=mesh,
        )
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


def _check_positive(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} = {value!r}: must be an integer >= 1")
    return int(value)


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
) -> SweepPlan:
    """Validate a sweep and cut it into chunks; computes nothing (but traces shapes).

    Arguments as ``optimize_sweep``.

    Raises:
      ValueError: bad seeds, grid, sizes or devices, or a sweep whose memory
        estimate exceeds the limit (naming the largest chunk size that fits).
    """
    num_generations = _check_positive("num_generations", num_generations)
    devices = _check_devices(devices)
    if batch_size is None:
        batch_size = 1 if devices[0].platform == "cpu" else 0  # 0: all lanes of the chunk
    elif batch_size != 0:
        batch_size = _check_positive("batch_size", batch_size)
    if chunk_size is not None:
        chunk_size = _check_positive("chunk_size", chunk_size)
    if params is None:
        params = strategy.default_params()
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

    host_need = total * memory.per_run_bytes
    if host_need > host_limit:
        raise ValueError(
            f"sweep of {total} runs: the results need about {_gib(host_need)} of host "
            f"memory, above the limit {_gib(host_limit)}; split it (runs=slice, or fewer "
            "seeds or values)"
        )
    d = len(devices)

    def need(chunk: int) -> int:
        """Bytes against ``device_limit``: per device, or in all (with the results) on CPU."""
        per_device = -(-chunk // d)
        lanes = per_device if batch_size == 0 else min(batch_size, per_device)
        one = memory.device_bytes(per_device, lanes)
        return host_need + d * one if shared else one

    chunk = total if chunk_size is None else min(chunk_size, total)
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
      seeds: a count n (seeds 0 .. n - 1) or a sequence of ints in [0, 2**32).
      params_grid: ``{field: values}`` over float Params fields (Cartesian
        product, seeds varying fastest), a sequence of ``{field: value}``
        configurations, or None (``params`` only).
      num_generations: G per run.
      chunk_size: runs per compiled call (None: all at once, if the memory
        estimate allows).
      devices: the devices to shard the run axis over (default all local ones).
      params: values of the fields the grid leaves alone (default the
        strategy's defaults).
      batch_size: lanes vmapped together per step on a device: 1 (the CPU
        default) reproduces single runs bitwise; 0 (the default elsewhere)
        vmaps all the chunk's lanes of a device at once.
      max_memory_bytes: the limit of the memory check (default 3/4 of a
        device's memory, half the host's RAM on CPU).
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
    num_runs = _check_positive("num_runs", num_runs)
    index = jax.process_index() if process_index is None else process_index
    count = jax.process_count() if process_count is None else process_count
    count = _check_positive("process_count", count)
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
        raise ValueError(f"process_index = {index!r}: must be an integer")
    if not 0 <= index < count:
        raise ValueError(f"process_index = {index}: must be in [0, process_count = {count})")
    base, extra = divmod(num_runs, count)
    start = index * base + min(index, extra)
    return slice(start, start + base + (1 if index < extra else 0))
