"""The run table of a sweep: which strategy, which seeds, which hyperparameter values.

A sweep is a table of runs, each a seed and a value for every float field of
the strategy's ``Params`` (``make_run_table``: every grid point with every
seed, seeds varying fastest).  The values are checked against
``HYPERPARAMETER_RANGES`` here, before anything is compiled.
``edaq_jax.search.sweeps`` plans and runs the table.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from edaq_jax._checks import FieldTypeError, describe, is_traced

__all__ = [
    "HYPERPARAMETER_RANGES",
    "RunTable",
    "check_hyperparameter",
    "check_params",
    "hyperparameter_names",
    "make_run_table",
]

# Allowed values of every known Params field: (low, high, low_closed, high_closed).
# A field not listed here (a new strategy's) must only be finite.
HYPERPARAMETER_RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "alpha": (0.0, 1.0, False, True),  # learning rate, eq. (12), (13); UMDA; Gaussian EDA
    "gamma": (0.0, 1.0, True, True),  # discount of eq. (12)
    "w_f": (0.0, math.inf, True, False),  # reward weights of eq. (15)
    "w_g": (0.0, math.inf, True, False),
    "epsilon": (0.0, 1.0, True, True),  # exploration floor
    "init_std": (0.0, 1.0, False, True),  # Gaussian EDA, CMA-ES, SNES: fractions of a range
    "std_floor": (0.0, 1.0, True, True),
    "boundary_weight": (0.0, math.inf, True, False),  # CMA-ES, SNES, EDAQChain: box penalty
    "mean_rate": (0.0, 1.0, False, True),  # EDAQChain: its means' learning rate
}

# The order of hyperparameter columns in tables; others follow alphabetically.
_FIELD_ORDER = tuple(HYPERPARAMETER_RANGES)

_SEED_LIMIT = 2**32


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
    """``value`` as a float, or an error naming the field, the value and the range.

    Raises:
      FieldTypeError: not a real number (None, a string, a bool, a complex).
      ValueError: NaN, infinite or outside ``HYPERPARAMETER_RANGES[name]``.
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(
        value, (int, float, np.integer, np.floating)
    ):
        what = f" in {_range_text(name)}" if name in HYPERPARAMETER_RANGES else " (finite)"
        raise FieldTypeError(f"{name} = {describe(value)}: must be a number{what}")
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


def check_params(strategy: Any, params: Any) -> Any:
    """The strategy's params, checked as ``optimize_sweep`` checks its grid.

    ``None`` gives ``strategy.default_params()``. Otherwise ``params`` must be
    of the type of the strategy's defaults (``EDAQParams`` for ``EDAQ``), and
    every concrete leaf real, of the default's shape, finite and within
    ``HYPERPARAMETER_RANGES`` (``check_hyperparameter``). Leaves being traced
    (the sweep vmaps over params) have no value to check and pass.

    Raises:
      FieldTypeError: params of another strategy or not params at all; a
        leaf that is not a real number.
      ValueError: a leaf of the wrong shape, or out of range.
    """
    default = strategy.default_params()
    if params is None:
        return default
    if type(params) is not type(default):
        raise FieldTypeError(
            f"params = {describe(params)}: must be {type(default).__name__}, the params of "
            f"{type(strategy).__name__} (its default_params(), changed with dataclasses.replace)"
        )
    for field in dataclasses.fields(default):
        value = getattr(params, field.name)
        if is_traced(value):
            continue
        shape = np.shape(getattr(default, field.name))
        if isinstance(value, (np.ndarray, jax.Array)):
            real = jnp.issubdtype(value.dtype, jnp.floating) or jnp.issubdtype(
                value.dtype, jnp.integer
            )
            if not real:
                raise FieldTypeError(
                    f"{field.name} = {describe(value)}: must be a real number, not {value.dtype}"
                )
            if value.shape != shape:
                raise ValueError(
                    f"{field.name} has shape {value.shape}: must be {shape}, the shape of "
                    f"{type(strategy).__name__}'s default (one run; optimize_sweep runs many)"
                )
            values = np.asarray(value).astype(np.float64).reshape(-1).tolist()
        elif shape == ():
            values = [value]
        else:
            raise FieldTypeError(
                f"{field.name} = {describe(value)}: must be an array of shape {shape}"
            )
        for v in values:
            check_hyperparameter(field.name, v)
    return params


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
    # A repeated seed repeats a run bit for bit (the same key) and counts it
    # twice in the medians over seeds: refused, not dropped, so the table
    # has the length the caller asked for.
    _, first, counts = np.unique(array, return_index=True, return_counts=True)
    if (counts > 1).any():
        i = int(np.flatnonzero(counts > 1)[0])
        again = int(np.flatnonzero(array == array[first[i]])[1])
        raise ValueError(
            f"seeds[{again}] = {int(array[again])}: must be distinct (it repeats "
            f"seeds[{int(first[i])}]; a repeated seed repeats the same run)"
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
      seeds: a count n (seeds 0 .. n - 1) or a sequence of distinct integers
        in [0, 2**32).
      params_grid: ``{field: values}`` (the Cartesian product of the value
        lists), or a sequence of ``{field: value}`` configurations (for paired
        values such as (w_f, w_g)), or None (one configuration: ``params``).
      params: the values of the fields the grid leaves alone; default
        ``strategy.default_params()``.

    Raises:
      ValueError: empty seeds or grid, a repeated seed, an unknown field, a
        value out of range.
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
