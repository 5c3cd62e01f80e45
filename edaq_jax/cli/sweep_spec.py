"""What ``python -m edaq_jax.sweep`` sweeps: the flags and config file resolved to a plan.

``resolve_request`` turns the flags, a ``--config`` file (read by
``edaq_jax.io.config.read_config_file``, the reader ``edaq_jax.run`` uses) or a
stored plan.json into a ``SweepSpec``; ``build_groups`` checks it against the
strategies and plans one compiled program per strategy and size combination
(``edaq_jax.search.sweeps.plan_sweep``). Bad input is a ``SweepInputError``
(a ``ConfigError``): ``<field>: <value>; allowed: <what>``. Nothing here imports
JAX at import time (``--help`` stays fast).

One concept (the sweep's request, from flags, config file or a sealed
plan.json, to the plan it runs), so one module over 500 lines: the plan's
seal is checked where the plan is read, beside the flags it must agree with.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from edaq_jax.io.config import (
    NO_VALUE,
    STRATEGIES,
    ConfigError,
    library_error,
    read_config_file,
)
from edaq_jax.io.rundir import default_out_dir

__all__ = [
    "CONFIG_KEYS",
    "DEFAULTS",
    "HYPERPARAMETERS",
    "PLAN_FILE",
    "STRATEGIES",
    "Group",
    "SweepInputError",
    "SweepSpec",
    "build_groups",
    "hyperparameter_columns",
    "load_config_file",
    "paper_problem",
    "parse_seeds",
    "resolve_request",
    "resolve_spec",
]

PLAN_FILE = "plan.json"

# 2: plan.json carries the sha256 of its own content (``SweepSpec.digest``), and
# each chunk file records it (issue 31): an edited plan is refused on --resume.
# 3: it records each strategy's static settings, EDA_Q's reading among them
# (issue 30): "edaq" alone runs the library's default reading, and a plan must
# say which.
PLAN_FORMAT = 3
PLAN_SEAL_KEY = "sha256"
_PLAN_ALLOWED = "the plan.json a sweep of this version writes (start a new sweep)"

# Keys every plan.json holds (besides "format").
PLAN_KEYS = ("strategies", "seeds", "grid", "sizes", "generations", "chunk_size", "batch_size")

PLAN_KEYS += ("max_memory_gb", "heatmap", "strategy_settings")

# --max-memory-gb above this (1 EiB) is refused: no machine has it, and the byte
# count must stay an integer.
MAX_MEMORY_GB = 2.0**30

# Every float Params field of the known strategies (EDAQParams, UMDAParams,
# GaussianEDAParams, CMAESParams, SNESParams, EDAQChainParams); a flag --name-with-dashes each.
# Kept here, not derived from the strategies, so ``--help`` needs no JAX import.
HYPERPARAMETERS = (
    "alpha",
    "gamma",
    "w_f",
    "w_g",
    "epsilon",
    "init_std",
    "std_floor",
    "boundary_weight",
    "mean_rate",
)

SIZE_FIELDS = ("population_size", "num_elites", "num_levels")

METRICS = ("best_cost", "gen_best", "gen_mean", "entropy", "feasible_fraction")

DEFAULTS: dict[str, Any] = {
    "strategies": ["edaq"],
    "seeds": 32,
    "population_size": [16],
    "num_elites": [4],
    "num_levels": [20],
    "generations": 100,
    "chunk_size": None,
    "batch_size": None,
    "max_memory_gb": None,
    "heatmap": None,
    "out": None,
    "quiet": False,
}

CONFIG_KEYS = tuple(DEFAULTS) + HYPERPARAMETERS + ("grid",)


class SweepInputError(ConfigError):
    """Bad input to a sweep: a ``ConfigError``, ``<field>: <value>; allowed: <what>``."""


def _items(field: str, value: Any) -> list[Any]:
    """A comma string, a list or a scalar as a list of items."""
    if isinstance(value, str):
        items = [v.strip() for v in value.split(",")]
        if not value.strip() or any(v == "" for v in items):
            raise SweepInputError(field, value, "a comma list with no empty item")
        return items
    if isinstance(value, (list, tuple)):
        if not value:
            raise SweepInputError(field, [], "a list of at least one value")
        return list(value)
    return [value]


def _float_list(field: str, value: Any) -> list[float]:
    out = []
    for item in _items(field, value):
        if isinstance(item, bool):
            raise SweepInputError(field, item, "a number")
        try:
            out.append(float(item))
        except (TypeError, ValueError):
            raise SweepInputError(field, item, "a number") from None
    return out


def parse_int(field: str, value: Any, minimum: int = 1) -> int:
    if isinstance(value, bool):
        raise SweepInputError(field, value, f"an integer >= {minimum}")
    try:
        x = int(value) if isinstance(value, str) else value
    except ValueError:
        raise SweepInputError(field, value, f"an integer >= {minimum}") from None
    if not isinstance(x, int) or x < minimum:
        raise SweepInputError(field, value, f"an integer >= {minimum}")
    return x


def _int_list(field: str, value: Any) -> list[int]:
    out = []
    for item in _items(field, value):
        x = parse_int(field, item)
        if x not in out:
            out.append(x)
    return out


def parse_seeds(value: Any) -> range | tuple[int, ...]:
    """``32`` (seeds 0..31), ``"10:20"`` (10..19), ``"1,5,9"`` or a list.

    Counts and ranges stay ``range`` objects (never enumerated here).
    """
    allowed = "a count (32), a range a:b (10:20) or a list (1,5,9) of integers in [0, 2**32)"

    def bad() -> SweepInputError:
        return SweepInputError("seeds", value, allowed)

    def as_int(item: Any) -> int:
        if isinstance(item, bool):
            raise bad()
        try:
            x = int(item) if isinstance(item, str) else item
        except ValueError:
            raise bad() from None
        if not isinstance(x, int):
            raise bad()
        return x

    if isinstance(value, str) and ":" in value:
        parts = value.split(":")
        if len(parts) not in (2, 3):
            raise bad()
        nums = [as_int(p) for p in parts]
        if len(nums) == 3 and nums[2] == 0:
            raise bad()
        seeds: range | tuple[int, ...] = range(*nums)
    elif isinstance(value, (list, tuple)) or (isinstance(value, str) and "," in value):
        seeds = tuple(dict.fromkeys(as_int(item) for item in _items("seeds", value)))
    else:
        count = as_int(value)
        if count < 1:
            raise bad()
        seeds = range(count)
    # The end points bound a range (min/max would walk through it).
    if len(seeds) == 0 or not all(0 <= s < 2**32 for s in (seeds[0], seeds[-1])):
        raise bad()
    if isinstance(seeds, tuple) and not all(0 <= s < 2**32 for s in seeds):
        raise bad()
    return seeds


def _seeds_json(seeds: range | tuple[int, ...]) -> Any:
    if isinstance(seeds, range):
        return {"range": [seeds.start, seeds.stop, seeds.step]}
    return list(seeds)


def _seeds_from_json(data: Any) -> range | tuple[int, ...]:
    if isinstance(data, dict):
        return range(*(int(x) for x in data["range"]))
    return tuple(int(s) for s in data)


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A resolved sweep: what plan.json stores.

    Attributes:
      strategies: names in order; seeds: the seed list; grid: hyperparameter
        -> values, in the order given; sizes: population_size, num_elites,
        num_levels -> value lists; generations: G; chunk_size, batch_size,
        max_memory_gb: as ``edaq_jax.search.sweeps.plan_sweep``; heatmap: two names
        or None.
    """

    strategies: tuple[str, ...]
    seeds: range | tuple[int, ...]
    grid: dict[str, list[float]]
    sizes: dict[str, list[int]]
    generations: int
    chunk_size: int | None
    batch_size: int | None
    max_memory_gb: float | None
    heatmap: tuple[str, ...] | None

    def to_json(self) -> dict[str, Any]:
        """What plan.json holds: the content and, last, its sha256 (``digest``)."""
        return {**self._content(), PLAN_SEAL_KEY: self.digest}

    @property
    def digest(self) -> str:
        """sha256 of the plan's content (its compact JSON, in key order).

        plan.json stores it and every chunk file records it, so a chunk is
        only ever merged into the sweep it was computed for.
        """
        return _content_digest(self._content())

    def _content(self) -> dict[str, Any]:
        return {
            "format": PLAN_FORMAT,
            "strategies": list(self.strategies),
            "seeds": _seeds_json(self.seeds),
            "grid": self.grid,
            "sizes": self.sizes,
            "generations": self.generations,
            "chunk_size": self.chunk_size,
            "batch_size": self.batch_size,
            "max_memory_gb": self.max_memory_gb,
            "heatmap": list(self.heatmap) if self.heatmap else None,
            "strategy_settings": {name: strategy_settings(name) for name in self.strategies},
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any], source: str = PLAN_FILE) -> SweepSpec:
        """The spec a plan.json holds, checked as a new sweep's and against its seal.

        ``source`` names the file in the errors (its path on --resume).
        """
        if not isinstance(data, Mapping):
            raise SweepInputError(
                source, NO_VALUE, "a table of keys", reason=f"a {type(data).__name__}"
            )
        if data.get("format") != PLAN_FORMAT:
            raise SweepInputError(f"{source}.format", data.get("format"), str(PLAN_FORMAT))
        missing = [k for k in PLAN_KEYS if k not in data]
        if missing:
            raise SweepInputError(
                source, NO_VALUE, _PLAN_ALLOWED, reason=f"missing {', '.join(missing)}"
            )
        try:
            spec = cls(
                strategies=tuple(data["strategies"]),
                seeds=_seeds_from_json(data["seeds"]),
                grid={k: [float(v) for v in vs] for k, vs in data["grid"].items()},
                sizes={k: [int(v) for v in vs] for k, vs in data["sizes"].items()},
                generations=int(data["generations"]),
                chunk_size=data["chunk_size"],
                batch_size=data["batch_size"],
                max_memory_gb=data["max_memory_gb"],
                heatmap=tuple(data["heatmap"]) if data["heatmap"] else None,
            )
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise SweepInputError(
                source,
                NO_VALUE,
                _PLAN_ALLOWED,
                reason=f"unreadable: {type(exc).__name__}: {exc}",
            ) from None
        # The values pass the checks a new sweep's do (a hand-edited file may not).
        values = {
            "strategies": list(spec.strategies),
            "seeds": list(spec.seeds),
            "generations": spec.generations,
            "chunk_size": spec.chunk_size,
            "batch_size": spec.batch_size,
            "max_memory_gb": spec.max_memory_gb,
            "heatmap": list(spec.heatmap) if spec.heatmap else None,
            **spec.grid,
            **spec.sizes,
        }
        try:
            resolve_spec(values)
        except ConfigError as exc:
            raise SweepInputError(
                f"{source}.{exc.field}", exc.value, exc.allowed, exc.reason
            ) from None
        # Last, the seal: a hand edit that still parses (num_elites 4 -> 5, seeds
        # 6 -> 7) must not resume as another sweep over chunks computed for this one.
        recorded = data.get(PLAN_SEAL_KEY)
        content = {k: v for k, v in data.items() if k != PLAN_SEAL_KEY}
        if recorded != _content_digest(content) or recorded != spec.digest:
            raise SweepInputError(
                source,
                NO_VALUE,
                "the plan.json the sweep wrote (restore it, or start a new sweep)",
                reason="its content differs from the sha256 it was written with: edited or damaged"
                if isinstance(recorded, str)
                else f"no {PLAN_SEAL_KEY} record",
            )
        return spec


def _content_digest(content: Mapping[str, Any]) -> str:
    """sha256 of ``content`` as compact JSON (keys in their order: grid order matters)."""
    text = json.dumps(content, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def load_config_file(path: str | os.PathLike) -> dict[str, Any]:
    """Keys of a TOML or JSON ``--config`` file, the ``[grid]`` table flattened.

    Read by ``edaq_jax.io.config.read_config_file`` (the reader of
    ``edaq_jax.run``): unknown keys are refused with the allowed ones, ``out``
    is taken relative to the file's folder.
    """
    data = read_config_file(
        path,
        CONFIG_KEYS,
        path_keys=("out",),
        bool_keys=("quiet",),
        tables={"grid": HYPERPARAMETERS},
        field="config",
    )
    grid = data.pop("grid", {})
    return {**data, **grid}


def resolve_spec(values: Mapping[str, Any]) -> tuple[SweepSpec, dict[str, Any]]:
    """(spec, options) from flag/config values; validates the syntax of every field."""
    v = {**DEFAULTS, **values}
    strategies = []
    for name in _items("strategies", v["strategies"]):
        base, colon, variant = name.partition(":")
        if base not in STRATEGIES or (colon and base != "edaq"):
            raise SweepInputError(
                "strategies",
                name,
                f"{', '.join(STRATEGIES)}, or edaq:<variant>",
                reason="not a strategy",
            )
        if colon:
            from edaq_jax.strategies.edaq import READINGS

            if variant not in READINGS:
                raise SweepInputError(
                    "strategies",
                    name,
                    f"edaq:<variant> with a variant in {', '.join(READINGS)}",
                    reason=f"unknown EDA_Q variant {variant!r}",
                )
        if name not in strategies:
            strategies.append(name)
    grid = {name: _float_list(name, v[name]) for name in HYPERPARAMETERS if name in v}
    sizes = {name: _int_list(name, v[name]) for name in SIZE_FIELDS}
    heatmap = None
    if v["heatmap"] is not None:
        heatmap = tuple(_items("heatmap", v["heatmap"]))
        if len(heatmap) != 2 or heatmap[0] == heatmap[1]:
            raise SweepInputError("heatmap", v["heatmap"], "two different hyperparameters")
        for name in heatmap:
            if name not in HYPERPARAMETERS:
                raise SweepInputError(
                    "heatmap", name, ", ".join(HYPERPARAMETERS), reason="not a hyperparameter"
                )
    max_memory_gb = None
    if v["max_memory_gb"] is not None:
        max_memory_gb = _float_list("max_memory_gb", v["max_memory_gb"])[0]
        if not (math.isfinite(max_memory_gb) and 0 < max_memory_gb <= MAX_MEMORY_GB):
            raise SweepInputError(
                "max_memory_gb", max_memory_gb, f"a number > 0 and at most {MAX_MEMORY_GB:.0f}"
            )
    spec = SweepSpec(
        strategies=tuple(strategies),
        seeds=parse_seeds(v["seeds"]),
        grid=grid,
        sizes=sizes,
        generations=parse_int("generations", v["generations"]),
        chunk_size=None if v["chunk_size"] is None else parse_int("chunk_size", v["chunk_size"]),
        batch_size=None if v["batch_size"] is None else parse_int("batch_size", v["batch_size"]),
        max_memory_gb=max_memory_gb,
        heatmap=heatmap,
    )
    out = v["out"]
    if out is not None and not (isinstance(out, (str, os.PathLike)) and str(out).strip()):
        # Path("") is the current folder: the sweep would write among the user's files.
        raise SweepInputError("out", out, "a folder path (omit it for sweeps/<UTC timestamp>/)")
    options = {"out": out, "quiet": bool(v["quiet"])}
    return spec, options


@dataclasses.dataclass(frozen=True)
class Group:
    """One strategy at one combination of sizes: one compiled program.

    Attributes:
      strategy_name; sizes: the sizes the strategy has (others absent);
      plan: its ``SweepPlan``; offset: its first row in the sweep;
      plan_sha256: the sweep's ``SweepSpec.digest``, which its chunk files record.
    """

    strategy_name: str
    sizes: dict[str, int]
    plan: Any
    offset: int
    plan_sha256: str = ""


@functools.lru_cache(maxsize=1)
def paper_problem() -> Any:
    """The paper's gait problem, one object per process (so compiled programs are reused)."""
    from edaq_jax.biped.problem import GaitProblem

    return GaitProblem.paper()


@functools.cache
def strategy_settings(name: str) -> dict[str, Any]:
    """The static settings a sweep runs strategy ``name`` with, besides its sizes.

    What a name alone does not say: EDA_Q's reading (``variant``, the default
    reading for plain ``edaq``, and the reading's fields under ``reading``),
    the constraint handling, the regrid interval. Read off the strategy the
    sweep builds (``edaq_jax.search.strategy_setup.static_settings``, as result.json
    records a run's), so the record cannot drift from what runs.
    """
    from edaq_jax.search import sweeps
    from edaq_jax.search.strategy_setup import static_settings

    # No Params (they are JAX arrays): the plan is written before a multi-process
    # sweep's jax.distributed.initialize, which must precede any JAX computation.
    strategy = sweeps.make_strategy(name, paper_problem(), 16, 4, 20)
    recorded = static_settings(strategy)
    out = {k: v for k, v in recorded["settings"].items() if k not in SIZE_FIELDS}
    if "reading" in recorded:
        out["reading"] = recorded["reading"]
    return out


def build_groups(spec: SweepSpec) -> list[Group]:
    """Validate the spec against the strategies and plan every group (computes nothing)."""
    from edaq_jax.search import sweeps

    problem = paper_problem()
    members = []  # (name, sizes, strategy, its hyperparameters)
    for name in spec.strategies:
        has = [f for f in SIZE_FIELDS if f == "population_size" or _has_size(name, f)]
        for combo in itertools.product(*[spec.sizes[f] for f in has]):
            sizes = dict(zip(has, combo, strict=True))
            try:
                strategy = sweeps.make_strategy(
                    name,
                    problem,
                    sizes["population_size"],
                    sizes.get("num_elites", 4),
                    sizes.get("num_levels", 20),
                )
            except ValueError as exc:
                raise _library_error(exc, name, "sizes the strategy accepts") from None
            members.append((name, sizes, strategy, sweeps.hyperparameter_names(strategy)))
    known = {name: fields for name, _, _, fields in members}
    all_fields = {f for fields in known.values() for f in fields}
    for name in spec.grid:
        if name not in all_fields:
            have = "; ".join(f"{s} has {', '.join(fs) or 'none'}" for s, fs in known.items())
            raise SweepInputError(
                name,
                spec.grid[name],
                f"a hyperparameter of a selected strategy ({have})",
                reason="not a hyperparameter of any selected strategy",
            )
    for name in spec.heatmap or ():
        if name not in all_fields:
            raise SweepInputError(
                "heatmap",
                name,
                f"a hyperparameter of a selected strategy ({', '.join(sorted(all_fields))})",
                reason="not a hyperparameter of any selected strategy",
            )
    limit = None if spec.max_memory_gb is None else int(spec.max_memory_gb * 2**30)
    groups: list[Group] = []
    offset = 0
    for name, sizes, strategy, fields in members:
        grid = {k: vs for k, vs in spec.grid.items() if k in fields}
        try:
            plan = sweeps.plan_sweep(
                strategy,
                problem,
                spec.seeds,
                grid,
                spec.generations,
                spec.chunk_size,
                batch_size=spec.batch_size,
                max_memory_bytes=limit,
                keep_histories=False,  # the command's histories stay in its chunk files
            )
        except ValueError as exc:
            raise _library_error(
                exc,
                name,
                "a sweep within the memory limit (fewer seeds or values, or --chunk-size)",
            ) from None
        groups.append(Group(name, sizes, plan, offset, spec.digest))
        offset += plan.num_runs
    return groups


def _library_error(exc: ValueError, strategy_name: str, allowed: str) -> SweepInputError:
    """A library check's message as the sweep's error on ``<strategy>.<field>``."""
    e = library_error(
        exc,
        strategy_name,
        allowed,
        prefix=f"{strategy_name}.",
        rename={"params_grid": "grid", "chunk_size": "--chunk-size"},
    )
    return SweepInputError(e.field, e.value, e.allowed, e.reason)


def _has_size(strategy_name: str, field: str) -> bool:
    strategy_name = strategy_name.partition(":")[0]
    if field == "num_elites":
        return strategy_name in ("edaq", "umda", "gaussian")
    if field == "num_levels":
        return strategy_name in ("edaq", "umda")
    return True


def hyperparameter_columns(groups: Sequence[Group]) -> tuple[str, ...]:
    """Every hyperparameter of the selected strategies, in the canonical order."""
    names = {f for g in groups for f in g.plan.table.fields}
    return tuple(n for n in HYPERPARAMETERS if n in names) + tuple(
        sorted(names - set(HYPERPARAMETERS))
    )


def resolve_request(
    values: Mapping[str, Any], config_file: str | None = None, resume: str | None = None
) -> tuple[SweepSpec, Path, bool]:
    """(spec, out dir, quiet) from flags, a config file or a stored plan; no JAX."""
    if resume is not None:
        extra = sorted(set(values) - {"quiet"})
        if extra or config_file is not None:
            given = ", ".join("--" + k.replace("_", "-") for k in extra) or "--config"
            raise SweepInputError(
                "resume",
                resume,
                f"--resume DIR alone (it takes the stored sweep of {PLAN_FILE}); remove {given}",
            )
        out = Path(resume)
        try:
            stored = json.loads((out / PLAN_FILE).read_text())
        except (OSError, ValueError) as exc:
            raise SweepInputError(
                "resume",
                resume,
                f"the folder of a sweep, holding its {PLAN_FILE}",
                reason=f"no readable {PLAN_FILE}: {exc}",
            ) from None
        spec = SweepSpec.from_json(stored, str(out / PLAN_FILE))
        quiet = bool(values.get("quiet", False))
    else:
        merged = dict(load_config_file(config_file)) if config_file is not None else {}
        merged.update(values)
        spec, options = resolve_spec(merged)
        out = Path(options["out"]) if options["out"] else default_out_dir(root="sweeps")
        quiet = options["quiet"]
    return spec, out, quiet
