"""Command line: ``python -m edaq_jax.sweep``, many runs over seeds x hyperparameters.

Parses the grid (flags, or a TOML/JSON ``--config`` file that the flags
override), runs it with ``edaq_jax.search.sweeps`` chunk by chunk (a checkpoint
after each), and writes sweep.csv, history.npz, summary.json,
convergence.png and heatmap.png into ``--out``. docs/sweeps.md describes
the files; ``--help`` the flags.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import datetime
import errno
import functools
import itertools
import json
import math
import os
import sys
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edaq_jax.cli.common import OneLineParser
from edaq_jax.io.export import save_figure, write_npz_atomic

PROG = "edaq_jax.sweep"

PLAN_FILE = "plan.json"
CSV_FILE = "sweep.csv"
HISTORY_FILE = "history.npz"
SUMMARY_FILE = "summary.json"
CONVERGENCE_FILE = "convergence.png"
HEATMAP_FILE = "heatmap.png"
CHECKPOINT_DIR = "checkpoints"
OUTPUT_FILES = (PLAN_FILE, CSV_FILE, HISTORY_FILE, SUMMARY_FILE, CONVERGENCE_FILE, HEATMAP_FILE)
PLAN_FORMAT = 1
# Keys every plan.json holds (besides "format").
PLAN_KEYS = ("strategies", "seeds", "grid", "sizes", "generations", "chunk_size", "batch_size")
PLAN_KEYS += ("max_memory_gb", "heatmap")
# --max-memory-gb above this (1 EiB) is refused: no machine has it, and the byte
# count must stay an integer.
MAX_MEMORY_GB = 2.0**30
PARTS_DIR = "parts"
LAYOUT_FILE = "layout.json"
PROCESS_FLAGS = (
    "coordinator",
    "num_processes",
    "process_id",
    "distributed",
    "init_timeout",
    "heartbeat_timeout",
)
INIT_TIMEOUT_S = 300  # jax.distributed.initialize's default
HEARTBEAT_TIMEOUT_S = 100  # likewise

# Every float Params field of the known strategies (EDAQParams, UMDAParams,
# GaussianEDAParams); a flag --name-with-dashes each. Kept here, not derived
# from the strategies, so ``--help`` needs no JAX import.
HYPERPARAMETERS = ("alpha", "gamma", "w_f", "w_g", "epsilon", "init_std", "std_floor")
SIZE_FIELDS = ("population_size", "num_elites", "num_levels")
METRICS = ("best_cost", "gen_best", "gen_mean", "entropy", "feasible_fraction")
STRATEGIES = ("edaq", "umda", "random", "gaussian")
STRATEGY_LABELS = {
    "edaq": "EDA_Q",
    "umda": "UMDA",
    "random": "random search",
    "gaussian": "Gaussian EDA",
}


def _strategy_label(name: str) -> str:
    """``"EDA_Q"`` for edaq, ``"EDA_Q (pooled)"`` for edaq:pooled, ..."""
    base, colon, variant = name.partition(":")
    return STRATEGY_LABELS[base] + (f" ({variant})" if colon else "")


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

EPILOG = """\
grid: every hyperparameter flag takes a comma list; the runs of a strategy are
the Cartesian product of the lists of the hyperparameters it has, each with
every seed. A hyperparameter a strategy lacks (umda has no gamma) does not
multiply its runs; its column is empty in sweep.csv. --population-size,
--num-elites and --num-levels take lists too: each combination is a group,
one compiled program (a strategy without elites or levels ignores them).
seeds: a count (32: seeds 0..31), a range (10:20: seeds 10..19) or a list (1,5,9).

config file (--config FILE, TOML or JSON): keys are the flag names with
underscores; hyperparameter lists at the top level or in a [grid] table, e.g.
  strategies = ["edaq", "umda"]
  seeds = 32
  [grid]
  alpha = [0.05, 0.1, 0.2]
flags on the command line win.

outputs in --out (default sweeps/<timestamp>/): plan.json (the resolved sweep),
checkpoints/ (one .npz per finished chunk), then history.npz, summary.json,
sweep.csv, then the figures convergence.png and heatmap.png (a figure that
cannot be drawn is reported and skipped). --resume DIR continues a
killed sweep from its checkpoints with identical results. Bad input: one line
on stderr, exit status 2, nothing written.

many processes: start the same command in every process with --coordinator
HOST:PORT --num-processes N --process-id I (or --distributed under srun/mpirun);
each computes its share into --out/parts/, process 0 merges into the files above.
If a process died, rerun all with --resume DIR and the same process options
(only missing parts run), or finish it in one process with --resume DIR alone.
"""


class SweepInputError(ValueError):
    """Bad user input; ``str(error)`` is one line naming the field and value."""


def build_parser() -> argparse.ArgumentParser:
    """The parser; flags not given stay out of the namespace (so --config can fill them)."""
    p = OneLineParser(
        prog=PROG,
        description="Hyperparameter sweeps of EDA_Q and its baselines on the paper's biped "
        "gait problem: many seeds and values in one compiled call per group.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        argument_default=argparse.SUPPRESS,
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    p.add_argument(
        "--strategies",
        help=f"comma list of {', '.join(STRATEGIES)}, or edaq:<variant> for an EDA_Q reading "
        "(docs/edaq.md; default edaq)",
    )
    p.add_argument("--seeds", help="count, range a:b, or list (default 32)")
    for name in HYPERPARAMETERS:
        p.add_argument("--" + name.replace("_", "-"), dest=name, metavar="VALUES")
    p.add_argument("--population-size", dest="population_size", metavar="N[,N...]")
    p.add_argument("--num-elites", dest="num_elites", metavar="NB[,NB...]")
    p.add_argument("--num-levels", dest="num_levels", metavar="ND[,ND...]")
    p.add_argument("--generations", metavar="G", help="generations per run (default 100)")
    p.add_argument("--config", metavar="FILE", help="TOML or JSON file of the same keys")
    p.add_argument("--out", metavar="DIR", help="output folder (default sweeps/<timestamp>/)")
    p.add_argument("--chunk-size", dest="chunk_size", metavar="RUNS", help="runs per call")
    p.add_argument("--batch-size", dest="batch_size", metavar="LANES", help="runs vmapped per step")
    p.add_argument("--max-memory-gb", dest="max_memory_gb", metavar="GB")
    p.add_argument("--heatmap", metavar="A,B", help="two hyperparameters for heatmap.png")
    p.add_argument("--resume", metavar="DIR", help="continue the sweep in DIR")
    p.add_argument("--overwrite", action="store_true", help="replace a sweep in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    many = p.add_argument_group(
        "many processes (jax.distributed; docs/sweeps.md)",
        "each process runs its share of every group into --out/parts/, a folder all of "
        "them can write; process 0 merges after a barrier",
    )
    many.add_argument("--coordinator", metavar="HOST:PORT", help="address of process 0")
    many.add_argument("--num-processes", dest="num_processes", metavar="N")
    many.add_argument("--process-id", dest="process_id", metavar="I", help="this process, 0..N-1")
    many.add_argument(
        "--distributed",
        action="store_true",
        help="detect what is not given from the cluster launcher (SLURM, Open MPI)",
    )
    many.add_argument(
        "--init-timeout",
        dest="init_timeout",
        metavar="S",
        help=f"seconds to wait for all processes to connect (default {INIT_TIMEOUT_S})",
    )
    many.add_argument(
        "--heartbeat-timeout",
        dest="heartbeat_timeout",
        metavar="S",
        help=f"seconds of silence after which a process counts as dead "
        f"(default {HEARTBEAT_TIMEOUT_S})",
    )
    p.add_argument(
        "--no-compile-cache",
        action="store_true",
        help="do not use JAX's persistent compilation cache (also: EDAQ_JAX_COMPILE_CACHE=off)",
    )
    return p


def _version() -> str:
    from edaq_jax._version import __version__

    return __version__


# Parsing values -----------------------------------------------------------


def _items(field: str, value: Any) -> list[Any]:
    """A comma string, a list or a scalar as a list of items."""
    if isinstance(value, str):
        items = [v.strip() for v in value.split(",")]
        if not value.strip() or any(v == "" for v in items):
            raise SweepInputError(f"{field} = {value!r}: must be a comma list with no empty item")
        return items
    if isinstance(value, (list, tuple)):
        if not value:
            raise SweepInputError(f"{field} = []: must hold at least one value")
        return list(value)
    return [value]


def _float_list(field: str, value: Any) -> list[float]:
    out = []
    for item in _items(field, value):
        if isinstance(item, bool):
            raise SweepInputError(f"{field} = {item!r}: must be a number")
        try:
            out.append(float(item))
        except (TypeError, ValueError):
            raise SweepInputError(f"{field} = {item!r}: must be a number") from None
    return out


def _int(field: str, value: Any, minimum: int = 1) -> int:
    if isinstance(value, bool):
        raise SweepInputError(f"{field} = {value!r}: must be an integer >= {minimum}")
    try:
        x = int(value) if isinstance(value, str) else value
    except ValueError:
        raise SweepInputError(f"{field} = {value!r}: must be an integer >= {minimum}") from None
    if not isinstance(x, int) or x < minimum:
        raise SweepInputError(f"{field} = {value!r}: must be an integer >= {minimum}")
    return x


def _int_list(field: str, value: Any) -> list[int]:
    out = []
    for item in _items(field, value):
        x = _int(field, item)
        if x not in out:
            out.append(x)
    return out


def parse_seeds(value: Any) -> range | tuple[int, ...]:
    """``32`` (seeds 0..31), ``"10:20"`` (10..19), ``"1,5,9"`` or a list.

    Counts and ranges stay ``range`` objects (never enumerated here).
    """
    allowed = "a count (32), a range a:b (10:20) or a list (1,5,9) of integers in [0, 2**32)"

    def bad() -> SweepInputError:
        return SweepInputError(f"seeds = {value!r}: must be {allowed}")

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


# The sweep specification ------------------------------------------------------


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
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> SweepSpec:
        if not isinstance(data, Mapping):
            raise SweepInputError(f"{PLAN_FILE}: {type(data).__name__}; allowed: a table of keys")
        if data.get("format") != PLAN_FORMAT:
            raise SweepInputError(
                f"{PLAN_FILE}: format = {data.get('format')!r}; allowed: {PLAN_FORMAT}"
            )
        missing = [k for k in PLAN_KEYS if k not in data]
        if missing:
            raise SweepInputError(
                f"{PLAN_FILE}: missing {', '.join(missing)}; allowed: the plan.json a sweep "
                "of this version writes (start a new sweep)"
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
                f"{PLAN_FILE}: unreadable ({type(exc).__name__}: {exc}); allowed: the "
                "plan.json a sweep of this version writes (start a new sweep)"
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
        except SweepInputError as exc:
            raise SweepInputError(f"{PLAN_FILE}: {exc}") from None
        return spec


def load_config_file(path: str | os.PathLike) -> dict[str, Any]:
    """Keys of a TOML or JSON ``--config`` file (the [grid] table flattened)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise SweepInputError(f"config = {str(path)!r}: cannot be read ({exc.strerror})") from None
    errors = []
    data = None
    for loads in (tomllib.loads, json.loads):
        try:
            data = loads(text)
            break
        except ValueError as exc:
            errors.append(" ".join(str(exc).split()))
    if data is None:
        raise SweepInputError(f"config = {str(path)!r}: must be TOML or JSON ({'; '.join(errors)})")
    if not isinstance(data, dict):
        raise SweepInputError(f"config = {str(path)!r}: must hold a table of keys")
    out = {}
    for key, value in data.items():
        if key not in CONFIG_KEYS:
            raise SweepInputError(
                f"config.{key} = {value!r}: unknown key; allowed: {', '.join(CONFIG_KEYS)}"
            )
        if key == "grid":
            if not isinstance(value, dict):
                raise SweepInputError(f"config.grid = {value!r}: must be a table")
            for name, values in value.items():
                if name not in HYPERPARAMETERS:
                    raise SweepInputError(
                        f"config.grid.{name} = {values!r}: unknown hyperparameter; "
                        f"allowed: {', '.join(HYPERPARAMETERS)}"
                    )
                out[name] = values
        else:
            out[key] = value
    if "out" in out and isinstance(out["out"], str):
        p = Path(out["out"]).expanduser()
        out["out"] = str(p if p.is_absolute() else path.parent / p)
    return out


def resolve_spec(values: Mapping[str, Any]) -> tuple[SweepSpec, dict[str, Any]]:
    """(spec, options) from flag/config values; validates the syntax of every field."""
    v = {**DEFAULTS, **values}
    strategies = []
    for name in _items("strategies", v["strategies"]):
        base, colon, variant = name.partition(":")
        if base not in STRATEGIES or (colon and base != "edaq"):
            raise SweepInputError(
                f"strategies: {name!r} is not a strategy; allowed: {', '.join(STRATEGIES)}, "
                "or edaq:<variant>"
            )
        if colon:
            from edaq_jax.strategies.edaq import READINGS

            if variant not in READINGS:
                raise SweepInputError(
                    f"strategies: {name!r}: unknown EDA_Q variant {variant!r}; "
                    f"allowed: {', '.join(READINGS)}"
                )
        if name not in strategies:
            strategies.append(name)
    grid = {name: _float_list(name, v[name]) for name in HYPERPARAMETERS if name in v}
    sizes = {name: _int_list(name, v[name]) for name in SIZE_FIELDS}
    heatmap = None
    if v["heatmap"] is not None:
        heatmap = tuple(_items("heatmap", v["heatmap"]))
        if len(heatmap) != 2 or heatmap[0] == heatmap[1]:
            raise SweepInputError(
                f"heatmap = {v['heatmap']!r}: must name two different hyperparameters"
            )
        for name in heatmap:
            if name not in HYPERPARAMETERS:
                raise SweepInputError(
                    f"heatmap: {name!r} is not a hyperparameter; allowed: "
                    f"{', '.join(HYPERPARAMETERS)}"
                )
    max_memory_gb = None
    if v["max_memory_gb"] is not None:
        max_memory_gb = _float_list("max_memory_gb", v["max_memory_gb"])[0]
        if not (math.isfinite(max_memory_gb) and 0 < max_memory_gb <= MAX_MEMORY_GB):
            raise SweepInputError(
                f"max_memory_gb = {max_memory_gb!r}: must be > 0 and at most {MAX_MEMORY_GB:.0f}"
            )
    spec = SweepSpec(
        strategies=tuple(strategies),
        seeds=parse_seeds(v["seeds"]),
        grid=grid,
        sizes=sizes,
        generations=_int("generations", v["generations"]),
        chunk_size=None if v["chunk_size"] is None else _int("chunk_size", v["chunk_size"]),
        batch_size=None if v["batch_size"] is None else _int("batch_size", v["batch_size"]),
        max_memory_gb=max_memory_gb,
        heatmap=heatmap,
    )
    out = v["out"]
    if out is not None and not (isinstance(out, (str, os.PathLike)) and str(out).strip()):
        # Path("") is the current folder: the sweep would write among the user's files.
        raise SweepInputError(
            f"out = {out!r}: must be a folder path (omit it for sweeps/<timestamp>/)"
        )
    options = {"out": out, "quiet": bool(v["quiet"])}
    return spec, options


# Groups and plans -------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Group:
    """One strategy at one combination of sizes: one compiled program.

    Attributes:
      strategy_name; sizes: the sizes the strategy has (others absent);
      plan: its ``SweepPlan``; offset: its first row in the sweep.
    """

    strategy_name: str
    sizes: dict[str, int]
    plan: Any
    offset: int


@functools.lru_cache(maxsize=1)
def paper_problem() -> Any:
    """The paper's gait problem, one object per process (so compiled programs are reused)."""
    from edaq_jax.biped.problem import GaitProblem

    return GaitProblem.paper()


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
                raise SweepInputError(f"{name}: {exc}") from None
            members.append((name, sizes, strategy, sweeps.hyperparameter_names(strategy)))
    known = {name: fields for name, _, _, fields in members}
    all_fields = {f for fields in known.values() for f in fields}
    for name in spec.grid:
        if name not in all_fields:
            have = "; ".join(f"{s} has {', '.join(fs) or 'none'}" for s, fs in known.items())
            raise SweepInputError(f"{name}: not a hyperparameter of any selected strategy ({have})")
    for name in spec.heatmap or ():
        if name not in all_fields:
            raise SweepInputError(
                f"heatmap: {name!r} is not a hyperparameter of any selected strategy"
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
            )
        except ValueError as exc:
            text = str(exc).replace("params_grid", "grid").replace("chunk_size", "--chunk-size")
            raise SweepInputError(f"{name}: {text}") from None
        groups.append(Group(name, sizes, plan, offset))
        offset += plan.num_runs
    return groups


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


# Output folder ----------------------------------------------------------------


def default_out_dir(now: datetime.datetime | None = None) -> Path:
    now = now or datetime.datetime.now()
    return Path("sweeps") / now.strftime("%Y%m%d-%H%M%S")


def _holds_sweep(out: Path) -> bool:
    return out.is_dir() and (
        any((out / f).exists() for f in OUTPUT_FILES)
        or (out / CHECKPOINT_DIR).exists()
        or (out / PARTS_DIR).exists()
    )


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise SweepInputError(f"out = {str(out)!r}: exists and is not a folder")
    if _holds_sweep(out) and not overwrite:
        raise SweepInputError(
            f"out = {str(out)!r}: already holds a sweep; pass --overwrite to replace it "
            "or --resume to continue it"
        )
    parent = out if out.exists() else next((p for p in out.parents if p.exists()), Path("."))
    if not parent.is_dir():
        raise SweepInputError(f"out = {str(out)!r}: {str(parent)!r} is a file, not a folder")
    if not os.access(parent, os.W_OK):
        raise SweepInputError(f"out = {str(out)!r}: {str(parent)!r} is not writable")
    if overwrite and _unrecorded(out):
        files = _unrecorded(out)
        raise SweepInputError(
            f"overwrite: {str(out)!r} holds chunk files no sweep recorded writing "
            f"({', '.join(files[:3])}{', ...' if len(files) > 3 else ''}), so --overwrite "
            "does not delete them; move them away yourself or choose another --out"
        )


def _sweep_files(out: Path) -> list[str]:
    """What a sweep writes into ``out`` (relative paths), found by the names it uses."""
    chunk = "group[0-9][0-9][0-9]-chunk[0-9][0-9][0-9][0-9][0-9].npz"
    found = [f for f in OUTPUT_FILES if (out / f).is_file()]
    found += [str(p.relative_to(out)) for p in sorted((out / CHECKPOINT_DIR).glob(chunk))]
    parts = out / PARTS_DIR
    found += [str(p.relative_to(out)) for p in sorted(parts.glob(f"process[0-9]*/{chunk}"))]
    if (parts / LAYOUT_FILE).is_file():
        found.append(f"{PARTS_DIR}/{LAYOUT_FILE}")
    return found


def _unrecorded(out: Path) -> list[str]:
    """Chunk and part files in ``out`` that no manifest records as a sweep's."""
    from edaq_jax.io.rundir import read_manifest

    recorded = set(read_manifest(out))

    def covered(f: str) -> bool:
        return any(str(p) in recorded for p in (Path(f), *Path(f).parents))

    return [f for f in _sweep_files(out) if not covered(f) and f not in OUTPUT_FILES]


def _clear(out: Path) -> list[str]:
    """--overwrite: remove what earlier sweeps recorded writing; return it.

    A sweep records every file before writing it (the folder's manifest, as
    ``edaq_jax.run`` does); only those go, and folders left empty. Anything
    else (a file of the user's, checkpoints-damaged/) stays.
    """
    from edaq_jax.io.rundir import remove_recorded

    removed = remove_recorded(out, checkpoints=True)
    folders = [*(out / PARTS_DIR).glob("process*"), out / PARTS_DIR, out / CHECKPOINT_DIR]
    for folder in folders:
        with contextlib.suppress(OSError):
            folder.rmdir()  # only if empty
    return removed


def _report_cleared(out: Path, removed: Sequence[str]) -> None:
    if removed:
        print(f"--overwrite removed from {out}: {', '.join(removed)}", file=sys.stderr)


def _record(out: Path, *paths: Path) -> None:
    """Record files this sweep is about to write in ``out`` (what --overwrite removes)."""
    from edaq_jax.io.rundir import record_written

    record_written(out, *(str(Path(p).relative_to(out)) for p in paths))


def _write_atomic(path: Path, text: str) -> None:
    from edaq_jax.io.export import write_text_atomic

    write_text_atomic(path, text)


def _chunk_path(out: Path, group: int, chunk: int) -> Path:
    return out / CHECKPOINT_DIR / f"group{group:03d}-chunk{chunk:05d}.npz"


DAMAGED_DIR = "checkpoints-damaged"


def _intact_chunk(path: Path) -> bool:
    """True if the chunk file exists and reads back intact; a damaged one is moved aside."""
    from edaq_jax.search import sweeps

    if not path.exists():
        return False
    try:
        sweeps.SweepResult.load(path)
    except sweeps.DamagedFileError as exc:
        stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
        dest = path.parent.parent / DAMAGED_DIR / f"{path.name}.damaged-{stamp}"
        dest.parent.mkdir(exist_ok=True)
        os.replace(path, dest)
        print(f"warning: {exc}; moved to {dest}; running its chunk again", file=sys.stderr)
        return False
    return True


# Running ------------------------------------------------------------------------


def run_sweep(spec: SweepSpec, groups: Sequence[Group], out: Path, quiet: bool = True) -> list[Any]:
    """Run every chunk not yet checkpointed in ``out``; return each group's result.

    A chunk's results are written to checkpoints/ atomically (temporary file,
    fsync, rename) as soon as it finishes; a finished chunk is never rerun.
    A damaged chunk file (truncated, failing its checksums) is moved to
    checkpoints-damaged/ with a warning and its chunk is run again.
    """
    from tqdm import tqdm

    from edaq_jax.search import sweeps

    (out / CHECKPOINT_DIR).mkdir(parents=True, exist_ok=True)
    todo = [
        (gi, ci)
        for gi, g in enumerate(groups)
        for ci in range(g.plan.num_chunks)
        if not _intact_chunk(_chunk_path(out, gi, ci))
    ]
    total = sum(g.plan.num_chunks for g in groups)
    bar = tqdm(
        total=total,
        initial=total - len(todo),
        unit="chunk",
        desc="sweep",
        file=sys.stderr,
        disable=quiet,
        dynamic_ncols=True,
    )
    with bar:
        for gi, ci in todo:
            g = groups[gi]
            bar.set_postfix_str(f"{g.strategy_name} {_sizes_text(g.sizes)}")
            _record(out, _chunk_path(out, gi, ci))
            g.plan.run_chunk(ci).save(_chunk_path(out, gi, ci))
            bar.update(1)
    results = []
    for gi, g in enumerate(groups):
        parts = [
            sweeps.SweepResult.load(_chunk_path(out, gi, ci)) for ci in range(g.plan.num_chunks)
        ]
        result = sweeps.merge_results(parts)
        if not np.array_equal(result.table.seeds, g.plan.table.seeds):
            raise SweepInputError(
                f"{CHECKPOINT_DIR}: group {gi} does not match {PLAN_FILE}; start a new sweep"
            )
        results.append(result)
    return results


def _sizes_text(sizes: Mapping[str, int]) -> str:
    short = {"population_size": "N", "num_elites": "Nb", "num_levels": "Nd"}
    return " ".join(f"{short[k]}={v}" for k, v in sizes.items())


# Outputs ------------------------------------------------------------------------


def _num(x: Any) -> str:
    """A float at full precision (repr of the float64 value); '' for missing."""
    x = float(x)
    return "" if math.isnan(x) else repr(x)


def sweep_rows(
    spec: SweepSpec, groups: Sequence[Group], results: Sequence[Any]
) -> tuple[list[str], list[list[str]]]:
    """Header and rows of sweep.csv, one row per run."""
    hp = hyperparameter_columns(groups)
    header = ["run", "strategy", "seed", *SIZE_FIELDS, "generations", *hp]
    header += ["best_cost", "feasible", "zmp_margin_min_m", "peak_torque_nm", "evaluations"]
    header.append("best_gait")
    rows = []
    for g, res in zip(groups, results, strict=True):
        t = res.table
        for r in range(len(res)):
            row = [str(g.offset + int(t.run_index[r])), g.strategy_name, str(int(t.seeds[r]))]
            row += [str(g.sizes[f]) if f in g.sizes else "" for f in SIZE_FIELDS]
            row.append(str(res.num_generations))
            row += [_num(t.values[f][r]) if f in t.values else "" for f in hp]
            row += [
                _num(res.best_cost[r]),
                str(bool(res.feasible[r])),
                _num(res.zmp_margin_min_m[r]),
                _num(res.peak_torque_nm[r]),
                str(res.evaluations),
                # Where the run's best key poses are: history.npz rows follow sweep.csv rows.
                f"{HISTORY_FILE}:best_key_poses[{len(rows)}]",
            ]
            rows.append(row)
    return header, rows


def _configurations(groups: Sequence[Group], results: Sequence[Any]) -> list[dict[str, Any]]:
    """One entry per (group, grid point): the rows it covers and its labels."""
    out = []
    for g, res in zip(groups, results, strict=True):
        for c in np.unique(res.table.configuration):
            idx = np.flatnonzero(res.table.configuration == c)
            values = {f: float(res.table.values[f][idx[0]]) for f in res.table.fields}
            out.append({"group": g, "result": res, "index": idx, "hyperparameters": values})
    return out


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def summary(spec: SweepSpec, groups: Sequence[Group], results: Sequence[Any]) -> dict[str, Any]:
    """summary.json: per configuration the median, quartiles, IQR and feasible fraction."""
    entries = []
    for c in _configurations(groups, results):
        res, idx, g = c["result"], c["index"], c["group"]
        cost = res.best_cost[idx].astype(np.float64)
        q25, med, q75 = (
            np.percentile(cost, [25, 50, 75])
            if np.isfinite(cost).all()
            else (
                np.nan,
                np.median(cost),
                np.nan,
            )
        )
        entries.append(
            {
                "strategy": g.strategy_name,
                **{f: g.sizes.get(f) for f in SIZE_FIELDS},
                "generations": res.num_generations,
                "hyperparameters": c["hyperparameters"],
                "n": int(idx.size),
                "median": _finite_or_none(med),
                "q25": _finite_or_none(q25),
                "q75": _finite_or_none(q75),
                "iqr": _finite_or_none(q75 - q25),
                "min": _finite_or_none(np.min(cost)),
                "feasible_fraction": float(np.mean(res.feasible[idx])),
                "median_zmp_margin_min_m": _finite_or_none(np.median(res.zmp_margin_min_m[idx])),
                "median_peak_torque_nm": _finite_or_none(np.median(res.peak_torque_nm[idx])),
                "evaluations": res.evaluations,
            }
        )
    return {"seeds": len(spec.seeds), "generations": spec.generations, "configurations": entries}


def _label(c: Mapping[str, Any], swept: Sequence[str], show_sizes: bool) -> str:
    """Legend text of a configuration: its swept values (and sizes, if they vary)."""
    parts = [f"{k}={v:g}" for k, v in c["hyperparameters"].items() if k in swept]
    if show_sizes:
        parts.append(_sizes_text(c["group"].sizes))
    return ", ".join(parts)


def draw_convergence(
    path: Path, spec: SweepSpec, groups: Sequence[Group], results: Sequence[Any]
) -> None:
    """convergence.png: median best-so-far across seeds, per configuration.

    A panel per strategy, all on one y axis (they minimise the same cost). The
    IQR band is drawn when a panel has at most ``figures.MAX_BANDS`` lines;
    with more, the medians only (the quartiles are in summary.json).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from edaq_jax.io.figures import MAX_BANDS, integer_ticks

    swept = [k for k, vs in spec.grid.items() if len(vs) > 1]
    show_sizes = any(len(vs) > 1 for vs in spec.sizes.values())
    configs = _configurations(groups, results)
    names = list(dict.fromkeys(g.strategy_name for g in groups))
    fig = Figure(figsize=(5.0 * len(names), 4.0), constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(names), squeeze=False, sharey=True)[0]
    gens = np.arange(1, spec.generations + 1)
    for ax, name in zip(axes, names, strict=True):
        mine = [c for c in configs if c["group"].strategy_name == name]
        bands = len(mine) <= MAX_BANDS
        for c in mine:
            h = c["result"].history["best_cost"][c["index"]].astype(np.float64)
            h = np.where(np.isfinite(h), h, np.nan)
            q25, med, q75 = np.nanpercentile(h, [25, 50, 75], axis=0)
            label = _label(c, swept, show_sizes) or _strategy_label(name)
            (line,) = ax.plot(gens, med, lw=1.5, label=label)
            if bands:
                ax.fill_between(gens, q25, q75, color=line.get_color(), alpha=0.2, lw=0)
        what = "median, IQR" if bands else "median"
        ax.set_title(f"{_strategy_label(name)} ({what} over {len(spec.seeds)} seeds)")
        ax.set_xlabel("generation")
        integer_ticks(ax.xaxis)
        if ax is axes[0]:
            ax.set_ylabel("best cost so far")
        if all(np.all(r.best_cost > 0) for r in results):  # one scale for the shared axis
            ax.set_yscale("log")
        if len(mine) <= 12:
            ax.legend(fontsize=7)
    save_figure(fig, path, dpi=110)


def heatmap_axes(spec: SweepSpec) -> tuple[str, ...]:
    """The hyperparameters of heatmap.png: --heatmap, or the first two swept ones."""
    if spec.heatmap:
        return spec.heatmap
    return tuple(k for k, vs in spec.grid.items() if len(vs) > 1)[:2]


def draw_heatmap(
    path: Path, spec: SweepSpec, groups: Sequence[Group], results: Sequence[Any]
) -> bool:
    """heatmap.png: median final cost over two hyperparameters, a panel per strategy.

    With one swept hyperparameter the rows are the strategies. Medians are
    over seeds and every other swept dimension. Returns False (and writes
    nothing) when no hyperparameter is swept.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    axes_names = heatmap_axes(spec)
    if not axes_names:
        return False
    names = list(dict.fromkeys(g.strategy_name for g in groups))

    def cells(name: str, x_name: str, y_name: str | None) -> tuple[list, list, np.ndarray]:
        xs_all, ys_all, cost = [], [], []
        for g, res in zip(groups, results, strict=True):
            if g.strategy_name != name or x_name not in res.table.values:
                continue
            xs_all.append(res.table.values[x_name])
            # A strategy without y_name (UMDA has no gamma) gives one row of cells.
            has_y = y_name is not None and y_name in res.table.values
            ys_all.append(res.table.values[y_name] if has_y else np.zeros(len(res), np.float64))
            cost.append(res.best_cost.astype(np.float64))
        if not xs_all:
            return [], [], np.zeros((0, 0))
        x, y, c = np.concatenate(xs_all), np.concatenate(ys_all), np.concatenate(cost)
        xv, yv = sorted(set(x.tolist())), sorted(set(y.tolist()))
        grid = np.full((len(yv), len(xv)), np.nan)
        for i, b in enumerate(yv):
            for j, a in enumerate(xv):
                sel = (x == a) & (y == b)
                if sel.any():
                    grid[i, j] = np.median(c[sel])
        return xv, yv, grid

    x_name = axes_names[0]
    y_name = axes_names[1] if len(axes_names) > 1 else None
    panels = []
    if y_name is None:
        rows, labels = [], []
        for name in names:
            xv, _, grid = cells(name, x_name, None)
            if len(xv):
                rows.append((xv, grid[0]))
                labels.append(_strategy_label(name))
        xv = sorted({v for r in rows for v in r[0]})
        grid = np.full((len(rows), len(xv)), np.nan)
        for i, (xs, vals) in enumerate(rows):
            for a, val in zip(xs, vals, strict=True):
                grid[i, xv.index(a)] = val
        panels.append(("median final cost", xv, labels, grid, x_name, "strategy"))
    else:
        for name in names:
            xv, yv, grid = cells(name, x_name, y_name)
            has_y = any(
                y_name in res.table.values
                for g, res in zip(groups, results, strict=True)
                if g.strategy_name == name
            )
            if not len(xv):
                continue
            if not has_y:
                panels.append((_strategy_label(name), xv, ["-"], grid, x_name, f"({y_name} n/a)"))
            else:
                panels.append((_strategy_label(name), xv, yv, grid, x_name, y_name))
    if not panels:
        return False
    from edaq_jax.io.figures import annotate_cells

    fig = Figure(figsize=(4.6 * len(panels), 3.8), constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    # One colour scale for every panel: they show the same cost.
    finite = np.concatenate([g[np.isfinite(g)] for *_, g, _, _ in panels] or [np.zeros(0)])
    vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (None, None)
    for ax, (title, xv, yv, grid, xlab, ylab) in zip(axes, panels, strict=True):
        im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis", vmin=vmin, vmax=vmax)
        ax.set_xticks(range(len(xv)), [f"{v:g}" for v in xv])
        ax.set_yticks(range(len(yv)), [v if isinstance(v, str) else f"{v:g}" for v in yv])
        ax.set_xlabel(xlab)
        ax.set_ylabel(ylab)
        ax.set_title(title)
        annotate_cells(ax, im, grid)
    fig.colorbar(im, ax=list(axes), label="median best cost")
    save_figure(fig, path, dpi=110)
    return True


def write_outputs(
    out: Path,
    spec: SweepSpec,
    groups: Sequence[Group],
    results: Sequence[Any],
    warn: Any = None,
) -> dict[str, Path]:
    """The tables first (history.npz, summary.json, sweep.csv), then the figures.

    A figure that cannot be drawn is reported through ``warn(message)``
    (default: a line on stderr) and skipped: the tables hold every number,
    so a plotting failure never loses a finished sweep.
    """
    _record(out, *(out / f for f in OUTPUT_FILES if f != PLAN_FILE))
    if warn is None:

        def warn(message: str) -> None:
            print(f"{PROG}: warning: {message}", file=sys.stderr)

    written = {}
    header, rows = sweep_rows(spec, groups, results)
    strategy_col = np.concatenate(
        [np.full(len(r), g.strategy_name) for g, r in zip(groups, results, strict=True)]
    )
    history = {
        "run": np.concatenate(
            [g.offset + r.table.run_index for g, r in zip(groups, results, strict=True)]
        ),
        "strategy": strategy_col.astype(str),
        "seed": np.concatenate([r.table.seeds for r in results]).astype(np.int64),
    }
    # Every metric any strategy's tell returns (EDA_Q adds transfer_entropy);
    # NaN in the rows of a strategy that does not return it.
    names = list(METRICS) + sorted({m for r in results for m in r.history} - set(METRICS))
    for m in names:
        history[m] = np.concatenate(
            [
                r.history[m]
                if m in r.history
                else np.full((len(r), r.num_generations), np.nan, np.float32)
                for r in results
            ]
        )
    history["best_key_poses"] = np.concatenate([np.asarray(r.best_key_poses) for r in results])
    write_npz_atomic(out / HISTORY_FILE, history)
    written["history"] = out / HISTORY_FILE
    _write_atomic(out / SUMMARY_FILE, json.dumps(summary(spec, groups, results), indent=2) + "\n")
    written["summary"] = out / SUMMARY_FILE
    lines = []

    class _Sink:
        def write(self, s: str) -> None:
            lines.append(s)

    writer = csv.writer(_Sink(), lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    _write_atomic(out / CSV_FILE, "".join(lines))
    written["csv"] = out / CSV_FILE
    figures = (
        ("convergence", CONVERGENCE_FILE, draw_convergence),
        ("heatmap", HEATMAP_FILE, draw_heatmap),
    )
    for key, name, draw in figures:
        try:
            drawn = draw(out / name, spec, groups, results)
        except Exception as exc:  # noqa: BLE001 - a figure is never fatal; the tables are written
            warn(f"{name} not drawn ({type(exc).__name__}: {' '.join(str(exc).split())})")
            continue
        if drawn is not False:
            written[key] = out / name
    return written


def format_summary(summary_json: Mapping[str, Any], shown: Sequence[str] = ()) -> str:
    """A closing table: one line per configuration, labelled by the ``shown`` fields."""
    lines = [
        f"{'strategy':<14} {'configuration':<34} {'n':>4} {'median':>12} {'IQR':>12} "
        f"{'feasible':>8}"
    ]
    for e in summary_json["configurations"]:
        hp = ", ".join(f"{k}={v:g}" for k, v in e["hyperparameters"].items() if k in shown)
        fmt = lambda x: "-" if x is None else f"{x:.6g}"  # noqa: E731
        lines.append(
            f"{_strategy_label(e['strategy']):<14} {hp[:34]:<34} {e['n']:>4} "
            f"{fmt(e['median']):>12} {fmt(e['iqr']):>12} {e['feasible_fraction']:>8.2f}"
        )
    return "\n".join(lines)


# Many processes -------------------------------------------------------------------
#
# Every process runs the same command. It computes its share of every group
# (``sweeps.process_runs`` of the group's table) chunk by chunk into
# parts/processIIII/, each chunk file written atomically; process 0 merges the
# parts after a barrier into the files one process writes. docs/sweeps.md.


@dataclasses.dataclass(frozen=True)
class ProcessOptions:
    """The jax.distributed flags; None where left to the cluster launcher (--distributed)."""

    coordinator: str | None
    num_processes: int | None
    process_id: int | None
    init_timeout_s: int
    heartbeat_timeout_s: int


class PartsMissing(RuntimeError):
    """The merge found a process's part missing or incomplete; the message names them."""


def process_options(values: dict[str, Any]) -> ProcessOptions | None:
    """Pop the many-process flags from ``values`` and check them; None if none is given."""
    given = {k: values.pop(k) for k in PROCESS_FLAGS if k in values}
    if not given:
        return None
    detect = bool(given.pop("distributed", False))
    names = ("coordinator", "num_processes", "process_id")
    explicit = [k for k in names if k in given]
    flag = lambda k: "--" + k.replace("_", "-")  # noqa: E731
    if not detect and len(explicit) < len(names):
        missing = ", ".join(flag(k) for k in names if k not in given)
        shown = ", ".join(flag(k) for k in given) or "none of the three"
        raise SweepInputError(
            f"{shown} given without {missing}: pass --coordinator, --num-processes and "
            "--process-id together, or --distributed to detect them from the cluster launcher"
        )
    coordinator = given.get("coordinator")
    if coordinator is not None:
        host, sep, port = coordinator.rpartition(":")
        if not (sep and host and port.isdigit() and 1 <= int(port) <= 65535):
            raise SweepInputError(
                f"coordinator = {coordinator!r}: must be HOST:PORT with a port in 1..65535"
            )
    count = _int("num_processes", given["num_processes"]) if "num_processes" in given else None
    index = _int("process_id", given["process_id"], 0) if "process_id" in given else None
    if count is not None and index is not None and index >= count:
        raise SweepInputError(f"process_id = {index}: must be in [0, num_processes = {count})")
    return ProcessOptions(
        coordinator=coordinator,
        num_processes=count,
        process_id=index,
        init_timeout_s=_int("init_timeout", given.get("init_timeout", INIT_TIMEOUT_S)),
        heartbeat_timeout_s=_int(
            "heartbeat_timeout", given.get("heartbeat_timeout", HEARTBEAT_TIMEOUT_S)
        ),
    )


def _part_path(out: Path, process: int, group: int, chunk: int) -> Path:
    return out / PARTS_DIR / f"process{process:04d}" / f"group{group:03d}-chunk{chunk:05d}.npz"


def _is_split(out: Path) -> bool:
    return (out / PARTS_DIR / LAYOUT_FILE).exists()


def _read_layout(out: Path) -> dict[str, Any]:
    path = out / PARTS_DIR / LAYOUT_FILE
    try:
        layout = json.loads(path.read_text())
        _int("num_processes", layout["num_processes"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SweepInputError(
            f"resume = {str(out)!r}: holds no readable {PARTS_DIR}/{LAYOUT_FILE} of a sweep over "
            f"many processes ({exc}); resume a one-process sweep without the process flags"
        ) from None
    return layout


def process_share(groups: Sequence[Group], process: int, count: int) -> list[tuple[int, Any]]:
    """(group index, plan of the process's runs) for each group where it has runs."""
    from edaq_jax.search import sweeps

    share = []
    for gi, g in enumerate(groups):
        runs = sweeps.process_runs(g.plan.num_runs, process, count)
        if runs.stop > runs.start:
            share.append((gi, dataclasses.replace(g.plan, table=g.plan.table.take(runs))))
    return share


def _load_part(path: Path, plan: Any, chunk: int) -> Any:
    """The chunk file's result if it is readable and holds exactly the chunk's runs; else None."""
    from edaq_jax.search import sweeps

    try:
        part = sweeps.SweepResult.load(path)
    except Exception:  # absent, truncated, not an npz, missing arrays: all incomplete
        return None
    want = plan.table.take(plan.chunk_slice(chunk))
    same = (
        len(part) == len(want)
        and part.num_generations == plan.num_generations
        and np.array_equal(part.table.run_index, want.run_index)
        and np.array_equal(part.table.seeds, want.seeds)
        and part.table.fields == want.fields
        and all(np.array_equal(part.table.values[k], want.values[k]) for k in want.fields)
        and all(len(getattr(part, k)) == len(want) for k in part._ARRAYS)
    )
    return part if same else None


def run_part(
    out: Path, groups: Sequence[Group], process: int, count: int, quiet: bool = True
) -> int:
    """Compute the process's chunks missing or incomplete in parts/; how many it ran."""
    from tqdm import tqdm

    share = process_share(groups, process, count)
    todo = [
        (gi, plan, ci)
        for gi, plan in share
        for ci in range(plan.num_chunks)
        if _load_part(_part_path(out, process, gi, ci), plan, ci) is None
    ]
    total = sum(plan.num_chunks for _, plan in share)
    _part_path(out, process, 0, 0).parent.mkdir(parents=True, exist_ok=True)
    bar = tqdm(
        total=total,
        initial=total - len(todo),
        unit="chunk",
        desc=f"process {process}/{count}",
        file=sys.stderr,
        disable=quiet,
        dynamic_ncols=True,
    )
    with bar:
        for gi, plan, ci in todo:
            plan.run_chunk(ci).save(_part_path(out, process, gi, ci))
            bar.update(1)
    return len(todo)


def merge_parts(out: Path, groups: Sequence[Group], count: int) -> list[Any]:
    """Each group's result joined from the parts of ``count`` processes.

    Raises:
      PartsMissing: naming every process whose part has a chunk missing,
        unreadable or holding other runs than its share.
    """
    from edaq_jax.search import sweeps

    pieces: list[list[Any]] = [[] for _ in groups]
    missing: dict[int, list[int]] = {}
    for process in range(count):
        share = process_share(groups, process, count)
        chunks = sum(plan.num_chunks for _, plan in share)
        for gi, plan in share:
            for ci in range(plan.num_chunks):
                part = _load_part(_part_path(out, process, gi, ci), plan, ci)
                if part is None:
                    missing.setdefault(process, [0, chunks])[0] += 1
                else:
                    pieces[gi].append(part)
    if missing:
        names = ", ".join(str(p) for p in sorted(missing))
        detail = "; ".join(
            f"process {p}: {k} of {n} chunks" for p, (k, n) in sorted(missing.items())
        )
        raise PartsMissing(
            f"{PARTS_DIR}: the part of process(es) {names} of {count} is missing or incomplete "
            f"({detail}); nothing merged; rerun with --resume {out}"
        )
    return [sweeps.merge_results(p) for p in pieces]


def _set_up_parts(
    out: Path, spec: SweepSpec, count: int, resume: str | None, overwrite: bool
) -> str:
    """Process 0, before anyone computes: plan.json and parts/layout.json; returns its nonce.

    The nonce lets the other processes check that they see the same folder.
    """
    import secrets

    if resume is None:
        if overwrite:
            _report_cleared(out, _clear(out))
        out.mkdir(parents=True, exist_ok=True)
        _record(out, out / PLAN_FILE)
        _write_atomic(out / PLAN_FILE, json.dumps(spec.to_json(), indent=2) + "\n")
    else:
        stored = _read_layout(out)["num_processes"]
        if stored != count:
            raise SweepInputError(
                f"num_processes = {count}: {str(out)!r} was split over {stored} processes; "
                f"resume it with {stored} (or with --resume {out} alone, in one process)"
            )
    (out / PARTS_DIR).mkdir(exist_ok=True)
    # Each process writes only into its own folder: recorded whole, by process 0.
    _record(
        out, out / PARTS_DIR / LAYOUT_FILE, *(_part_path(out, i, 0, 0).parent for i in range(count))
    )
    nonce = secrets.token_hex(8)
    layout = {"num_processes": count, "nonce": nonce}
    _write_atomic(out / PARTS_DIR / LAYOUT_FILE, json.dumps(layout, indent=2) + "\n")
    return nonce


def _request_mismatch(requests: Sequence[Mapping[str, Any]]) -> str | None:
    """A one-line error when the processes were not started alike (or one failed to plan)."""
    for i, r in enumerate(requests):
        if r["error"]:
            return f"process {i}: {r['error']}"
    first = requests[0]
    differ = {}
    for i, r in enumerate(requests[1:], start=1):
        fields = [k for k in first["sweep"] if r["sweep"].get(k) != first["sweep"][k]]
        fields += [k for k in ("out", "num_processes", "resume") if r[k] != first[k]]
        if fields:
            differ[i] = fields
    if not differ:
        return None
    what = "; ".join(f"process {i} in {', '.join(fs)}" for i, fs in differ.items())
    return (
        f"the processes were started with different sweeps: {what} differ from process 0; "
        "start every process with the same flags"
    )


def _finish_here(spec: SweepSpec, groups: Sequence[Group], out: Path, quiet: bool) -> int:
    """--resume DIR of a split sweep in this one process: every missing part, then the merge."""
    count = _read_layout(out)["num_processes"]
    try:
        for process in range(count):
            run_part(out, groups, process, count, quiet)
    except KeyboardInterrupt:
        print(
            f"{PROG}: interrupted; continue with: python -m {PROG} --resume {out}", file=sys.stderr
        )
        return 130
    results = merge_parts(out, groups, count)
    _report(out, spec, groups, results, quiet)
    return 0


def _report(
    out: Path, spec: SweepSpec, groups: Sequence[Group], results: Sequence[Any], quiet: bool
) -> None:
    write_outputs(out, spec, groups, results)
    if not quiet:
        print(format_summary(summary(spec, groups, results), list(spec.grid)))
        print(f"outputs in {out}")


def main_processes(
    parser: argparse.ArgumentParser,
    values: dict[str, Any],
    config_file: str | None,
    resume: str | None,
    overwrite: bool,
    options: ProcessOptions | None,
) -> int:
    """The sweep in one of many processes (or, with ``options`` None, a split sweep's resume)."""
    try:
        if options is not None and resume is None and "out" not in values:
            if config_file is None or "out" not in load_config_file(config_file):
                raise SweepInputError(
                    "out: required with many processes (each would pick its own "
                    "sweeps/<timestamp>/); pass --out DIR, a folder every process shares"
                )
        spec, out, quiet = resolve_request(values, config_file, resume)
        if resume is None:
            _check_out(out, overwrite)
        else:
            stored = _read_layout(out)["num_processes"]
            wanted = None if options is None else options.num_processes
            if wanted is not None and wanted != stored:
                raise SweepInputError(
                    f"num_processes = {wanted}: {str(out)!r} was split over {stored} processes; "
                    f"resume it with {stored} (or with --resume {out} alone, in one process)"
                )
        if options is None:
            groups = build_groups(spec)
    except ValueError as exc:
        parser.error(str(exc))
    if options is None:
        return _finish_here(spec, groups, out, quiet)

    from jax.errors import JaxRuntimeError

    from edaq_jax.search import processes

    def timed_out(message: str) -> None:
        print(f"{PROG}: error: {message}", file=sys.stderr, flush=True)
        os._exit(2)

    try:
        group = processes.start(
            options.coordinator,
            options.num_processes,
            options.process_id,
            init_timeout_s=options.init_timeout_s,
            heartbeat_timeout_s=options.heartbeat_timeout_s,
            on_timeout=timed_out,
        )
    except ValueError as exc:
        if options.coordinator is None:
            parser.error(
                f"--distributed: no cluster launcher detected (SLURM, Open MPI, ...) that gives "
                f"the coordinator; pass --coordinator HOST:PORT, --num-processes and "
                f"--process-id ({exc})"
            )
        parser.error(str(exc))
    me, count = group.process_id, group.num_processes
    groups, error = [], None
    try:
        groups = build_groups(spec)
    except ValueError as exc:
        error = str(exc)
    request = {
        "sweep": spec.to_json(),
        "out": str(out.resolve()),
        "num_processes": count,
        "resume": resume is not None,
        "error": error,
    }
    try:
        requests = [json.loads(r) for r in group.exchange("request", json.dumps(request))]
        problem = _request_mismatch(requests)
        if problem is None and group.is_leader:
            try:
                setup = {"nonce": _set_up_parts(out, spec, count, resume, overwrite)}
            except (OSError, ValueError) as exc:
                setup = {"error": str(exc)}
            group.publish("setup", json.dumps(setup))
        elif problem is None:
            setup = json.loads(group.wait_for("setup"))
    except JaxRuntimeError as exc:
        text = " ".join(str(exc).split())[:300]
        print(
            f"{PROG}: error: process {me}: lost the other processes while setting up ({text})",
            file=sys.stderr,
        )
        return 1
    if problem is None and "error" in setup:
        problem = setup["error"]
    if problem is not None:
        group.close()
        parser.error(problem)

    failure = None
    try:
        layout = json.loads((out / PARTS_DIR / LAYOUT_FILE).read_text())
    except (OSError, ValueError):
        layout = {}
    if layout.get("nonce") != setup["nonce"]:
        failure = (
            f"out = {str(out)!r}: process {me} does not see process 0's {PARTS_DIR}/"
            f"{LAYOUT_FILE} there; --out must be a folder every process shares"
        )
    else:
        try:
            run_part(out, groups, me, count, quiet)
        except KeyboardInterrupt:
            failure = "interrupted"
        except Exception as exc:  # reported after the barrier; the merge names the part
            failure = f"process {me}: {type(exc).__name__}: {' '.join(str(exc).split())}"
    group.barrier()
    outcome: dict[str, Any] = {}
    if group.is_leader:
        try:
            results = merge_parts(out, groups, count)
            _report(out, spec, groups, results, quiet)
        except Exception as exc:  # tell the others before leaving
            outcome = {"error": " ".join(str(exc).split())}
        group.publish("finished", json.dumps(outcome))
    else:
        outcome = json.loads(group.wait_for_merge("finished"))
    group.close()
    if failure is not None:
        print(f"{PROG}: error: {failure}; continue with --resume {out}", file=sys.stderr)
        return 130 if failure == "interrupted" else 1
    if "error" in outcome:
        who = "" if group.is_leader else "process 0: "
        print(f"{PROG}: error: {who}{outcome['error']}", file=sys.stderr)
        return 1
    return 0


# main ---------------------------------------------------------------------------


def prepare(
    values: Mapping[str, Any],
    config_file: str | None = None,
    resume: str | None = None,
    overwrite: bool = False,
) -> tuple[SweepSpec, list[Group], Path, bool]:
    """Validate everything and write nothing: (spec, groups, out dir, quiet)."""
    spec, out, quiet = resolve_request(values, config_file, resume)
    groups = build_groups(spec)
    if resume is None:
        _check_out(out, overwrite)
    return spec, groups, out, quiet


def resolve_request(
    values: Mapping[str, Any], config_file: str | None = None, resume: str | None = None
) -> tuple[SweepSpec, Path, bool]:
    """(spec, out dir, quiet) from flags, a config file or a stored plan; no JAX."""
    if resume is not None:
        extra = sorted(set(values) - {"quiet"})
        if extra or config_file is not None:
            given = ", ".join("--" + k.replace("_", "-") for k in extra) or "--config"
            raise SweepInputError(
                f"resume = {resume!r}: takes the stored sweep of {PLAN_FILE}; remove {given}"
            )
        out = Path(resume)
        try:
            stored = json.loads((out / PLAN_FILE).read_text())
        except (OSError, ValueError) as exc:
            raise SweepInputError(
                f"resume = {resume!r}: holds no readable {PLAN_FILE} ({exc})"
            ) from None
        spec = SweepSpec.from_json(stored)
        quiet = bool(values.get("quiet", False))
    else:
        merged = dict(load_config_file(config_file)) if config_file is not None else {}
        merged.update(values)
        spec, options = resolve_spec(merged)
        out = Path(options["out"]) if options["out"] else default_out_dir()
        quiet = options["quiet"]
    return spec, out, quiet


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    values = vars(parser.parse_args(argv))
    config_file = values.pop("config", None)
    resume = values.pop("resume", None)
    overwrite = values.pop("overwrite", False)
    from edaq_jax.io import compile_cache

    compile_cache.configure(enabled=not values.pop("no_compile_cache", False))
    try:
        processes = process_options(values)
    except ValueError as exc:
        parser.error(str(exc))
    if processes is not None or (resume is not None and _is_split(Path(resume))):
        return main_processes(parser, values, config_file, resume, overwrite, processes)
    try:
        spec, groups, out, quiet = prepare(values, config_file, resume, overwrite)
    except ValueError as exc:
        parser.error(str(exc))
    from edaq_jax.cli.common import os_error_of
    from edaq_jax.io.config import ConfigError
    from edaq_jax.io.rundir import lock_out_dir

    try:
        out.mkdir(parents=True, exist_ok=True)
        with lock_out_dir(out):  # a second sweep on this --out refuses at once
            return _execute(parser, spec, groups, out, quiet, resume, overwrite)
    except ConfigError as exc:
        parser.error(str(exc))
    except Exception as exc:
        err = os_error_of(exc)
        if err is None:
            raise
        name = errno.errorcode.get(err.errno, "") if err.errno else ""
        where = err.filename if err.filename is not None else out
        text = f"cannot write {where}: {err.strerror or err}" + (f" ({name})" if name else "")
        if (out / PLAN_FILE).exists():
            text += (
                f"; finished chunks in {out / CHECKPOINT_DIR} are kept: fix the cause and "
                f"continue with --resume {out}"
            )
        print(f"{PROG}: error: {' '.join(text.split())}", file=sys.stderr)
        return 1


def _execute(parser, spec, groups, out: Path, quiet: bool, resume, overwrite: bool) -> int:
    """Create the folder, run every chunk not yet done, write the outputs."""
    if resume is None:
        if overwrite:
            _report_cleared(out, _clear(out))
        out.mkdir(parents=True, exist_ok=True)
        _record(out, out / PLAN_FILE)
        _write_atomic(out / PLAN_FILE, json.dumps(spec.to_json(), indent=2) + "\n")
    try:
        results = run_sweep(spec, groups, out, quiet)
    except KeyboardInterrupt:
        print(
            f"{PROG}: interrupted; continue with: python -m {PROG} --resume {out}",
            file=sys.stderr,
        )
        return 130
    except SweepInputError as exc:
        parser.error(str(exc))
    write_outputs(out, spec, groups, results)
    if not quiet:
        print(format_summary(summary(spec, groups, results), list(spec.grid)))
        print(f"outputs in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
