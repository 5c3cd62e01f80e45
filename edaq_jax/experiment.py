"""The paper's experiment as library functions: config, chunked run, checkpoints, outputs.

``python -m edaq_jax.run`` is a thin parser over this module; sweeps and
notebooks call the same pieces::

    plan = prepare_run({"generations": 20}, out="runs/demo")   # validates, writes nothing
    result = run_experiment(plan.config, plan.out_dir)          # checkpoints every chunk
    write_outputs(plan.out_dir, result)                         # figures, CSV, MJCF, result.json
    print(format_summary(result))

A run is a sequence of chunks of ``checkpoint_every`` generations (the last
one shorter when the budget is not a multiple), each one jitted
``lax.scan`` compiled once per chunk length and reused. Chunk boundaries are
the multiples of ``checkpoint_every``; a resumed run takes the same chunks
from its checkpoint on, and the key schedule of ``edaq_jax.search.fused``
makes the result bit-identical to an uninterrupted run (and to
``edaq_jax.optimize`` with the same key).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import errno
import functools
import hashlib
import importlib.metadata
import json
import math
import os
import re
import shutil
import sys
import time
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NoReturn

import jax
import jax.numpy as jnp
import numpy as np

from edaq_jax._version import __version__
from edaq_jax.biped.cost import CONSTRAINTS, CostWeights, GaitReport, dense_summary
from edaq_jax.biped.gait import GaitSpec
from edaq_jax.biped.model import JOINT_NAMES, BipedModel
from edaq_jax.biped.problem import KEY_POSES_SHAPE, GaitProblem
from edaq_jax.cli import common as _cli
from edaq_jax.search.fused import RunCarry, _ByIdentity, init_run, step
from edaq_jax.strategies import EDAQ, UMDA, GaussianEDA, RandomSearch
from edaq_jax.strategies.base import CONSTRAINT_HANDLING
from edaq_jax.strategies.edaq import DEFAULT_VARIANT, READINGS

# EDA_Q's reading in the walking preset (the pre-registered comparison's winner).
WALKING_VARIANT = DEFAULT_VARIANT

__all__ = [
    "CONFIG_KEYS",
    "STRATEGIES",
    "ConfigError",
    "ExperimentResult",
    "RunConfig",
    "RunOutcome",
    "RunPlan",
    "RunSetup",
    "build_problem",
    "build_runs",
    "build_strategy",
    "check_unlocked",
    "chunk_lengths",
    "default_out_dir",
    "execute",
    "format_summary",
    "checkpoint_damage",
    "latest_checkpoint",
    "load_config_file",
    "load_model_file",
    "load_run_config",
    "lock_out_dir",
    "numerics",
    "os_error_line",
    "os_error_of",
    "prepare_run",
    "raise_or_defer",
    "result_json",
    "run_experiment",
    "write_outputs",
]

STRATEGIES = ("edaq", "umda", "random", "gaussian")
STRATEGY_NAMES = {
    "edaq": "EDA_Q",
    "umda": "UMDA",
    "random": "random search",
    "gaussian": "Gaussian EDA",
}
COMPARE_STRATEGY = "umda"
ROBOT_TABLES = ("model", "gait", "weights")
CHECKPOINT_SUBDIR = "checkpoints"
CHECKPOINTS_KEPT = 2
RESULT_FILE = "result.json"
OUTPUT_FILES = (
    "zmp.png",
    "torques.png",
    "convergence.png",
    "gait.png",
    "gait.xml",
    "trajectory.csv",
    RESULT_FILE,
)
# Written into checkpoint metadata; a checkpoint of another layout is refused
# (2: integrity record and the numerics it was computed with).
CHECKPOINT_FORMAT = 2
# Written last into every checkpoint step: the sha256 of each of its files.
INTEGRITY_FILE = "edaq_integrity.json"
# Damaged checkpoint steps are moved here (never deleted), out of orbax's sight.
DAMAGED_SUBDIR = "checkpoints-damaged"
# What a run wrote into its --out (relative paths, recorded before each write):
# --overwrite removes only these.
MANIFEST_FILE = ".edaq_jax_manifest.json"
# Orbax writes checkpoints in a background thread while the next chunk runs
# (docs/performance.md: measured against synchronous saves).
ASYNC_CHECKPOINTS = True
MAX_SEED = 2**32 - 1  # jax.random.key keeps 32 bits of the seed in float32 mode


_NO_VALUE = object()  # a ConfigError that names no single value


class ConfigError(ValueError):
    """Bad user input: names the field, the value given and what is allowed.

    ``str(error)`` is one line: ``"<field>: <value> (<reason>); allowed: <allowed>"``.
    """

    def __init__(self, field: str, value: Any, allowed: str, reason: str | None = None) -> None:
        self.field, self.value, self.allowed, self.reason = field, value, allowed, reason
        shown = value.tolist() if isinstance(value, (np.ndarray, np.generic)) else value
        text = field if value is _NO_VALUE else f"{field}: {shown!r}"
        if reason:
            text += f" ({reason})"
        super().__init__(" ".join(f"{text}; allowed: {allowed}".split()))


# Configuration -------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Everything that determines a run's result (the paper's values by default).

    Attributes:
      preset: the named starting point the other fields were filled from
        (``PRESETS``); informational once the config is built.
      strategy: one of ``STRATEGIES``.
      population_size, num_elites, num_levels: N, Nb, Nd (paper: 16, 4, 20).
      alpha: learning rate, in (0, 1] (EDA_Q eq. 12-13, UMDA, Gaussian EDA).
      gamma: EDA_Q discount of eq. (12), in [0, 1].
      w_f, w_g: EDA_Q reward weights of eq. (15), >= 0 (the cost weights of
        eq. 10 are set in the model file's ``[weights]`` table).
      constraint_handling: selection's treatment of the constraints,
        ``"penalty"`` (the paper) or ``"feasibility_first"`` (Deb 2000).
      regrid_every: EDA_Q and UMDA: generations between multi-resolution
        steps of the level grid (0: the paper's fixed grid).
      edaq_variant: EDA_Q's reading of eq. (12)-(17), a name in
        ``edaq_jax.strategies.edaq.READINGS`` (docs/edaq.md); the paper's
        values use ``"literal"``.
      generations: G, the budget (paper: 100).
      seed: PRNG seed, 0 <= seed < 2**32.
      checkpoint_every: generations per chunk; a checkpoint can be written
        only between chunks.
      checkpoint_seconds: a checkpoint is written after a chunk once this many
        seconds of wall time have passed since the last one (and always after
        the last chunk); 0 writes one after every chunk. Does not change the
        result, so a resumed run may give another value.
      compare: also run UMDA with the same budget and seed.
      servo_hz: sampling rate of trajectory.csv.
      refine_steps: gradient steps (edaq_jax.refine) on the best gait so far and
        the num_elites best of the final population after the run: the
        EDA_Q -> gradient hybrid; 0 (the paper) refines nothing.
      polish_iterations: SLSQP iterations of the constrained polish
        (edaq_jax.search.polish) of the best gait after the refinement: eq. (10) on
        the dense grid subject to the dense check's constraints; its gait
        becomes the run's best when it passes the dense check (and the best
        so far does not, or costs more); 0 (the paper) polishes nothing.
      model: the model file's path as given (informational; ``robot`` holds
        what it said).
      robot: ``{"model": {...}, "gait": {...}, "weights": {...}}``, field
        overrides of BipedModel, GaitSpec and CostWeights.
    """

    preset: str = "paper"
    strategy: str = "edaq"
    population_size: int = 16
    num_elites: int = 4
    num_levels: int = 20
    alpha: float = 0.1
    gamma: float = 0.1
    w_f: float = 0.5
    w_g: float = 0.5
    edaq_variant: str = "literal"
    constraint_handling: str = "penalty"
    regrid_every: int = 0
    generations: int = 100
    seed: int = 0
    checkpoint_every: int = 10
    checkpoint_seconds: float = 5.0
    compare: bool = False
    servo_hz: float = 100.0
    refine_steps: int = 0
    polish_iterations: int = 0
    model: str | None = None
    robot: Mapping[str, Mapping[str, Any]] = dataclasses.field(
        default_factory=lambda: {name: {} for name in ROBOT_TABLES}
    )

    def __post_init__(self) -> None:
        _validate(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> RunConfig:
        """Defaults overridden by ``values`` (keys: field names); validates."""
        allowed = tuple(f.name for f in dataclasses.fields(cls))
        for key in values:
            if key not in allowed:
                raise ConfigError(key, values[key], ", ".join(allowed), reason="unknown key")
        values = dict(values)
        if "robot" in values:
            values["robot"] = _robot_tables(values["robot"], "robot")
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready copy (``from_dict(to_dict())`` gives an equal config)."""
        d = dataclasses.asdict(self)
        d["robot"] = {k: dict(v) for k, v in self.robot.items()}
        return d

    def replace(self, **changes: Any) -> RunConfig:
        return dataclasses.replace(self, **changes)


_INT_FIELDS = (
    "population_size",
    "num_elites",
    "num_levels",
    "generations",
    "seed",
    "checkpoint_every",
    "refine_steps",
    "polish_iterations",
    "regrid_every",
)
_FLOAT_FIELDS = ("alpha", "gamma", "w_f", "w_g", "servo_hz", "checkpoint_seconds")
_BOOL_FIELDS = ("compare",)
# Keys of a --config file: RunConfig's user-facing fields plus where and how to write.
CONFIG_KEYS = tuple(f.name for f in dataclasses.fields(RunConfig) if f.name != "robot") + (
    "out",
    "quiet",
)
# Fields a resumed run may give differently: they do not change the numbers.
_RESULT_NEUTRAL = ("model", "checkpoint_seconds")


# Named starting points of a run; a flag or config key given explicitly wins
# over its preset's value. "paper" is the paper's experiment as the project
# first read it; "walking" (the CLI's default) is what docs/results.md
# ("A gait that walks") measured to give gaits that walk (docs/edaq.md).
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "walking": {
        "strategy": "edaq",
        "edaq_variant": WALKING_VARIANT,
        "population_size": 1024,
        "num_elites": 64,
        "generations": 200,
        "refine_steps": 100,
        "polish_iterations": 200,
        "robot": {"model": {}, "gait": {}, "weights": {}},
    },
}
DEFAULT_PRESET = "walking"


def preset_config(name: str) -> RunConfig:
    """The config a preset gives when nothing else is set."""
    if name not in PRESETS:
        raise ConfigError("preset", name, f"one of {', '.join(PRESETS)}")
    return RunConfig.from_dict({**RunConfig().to_dict(), **PRESETS[name], "preset": name})


def _validate(c: RunConfig) -> None:
    for name in _INT_FIELDS:
        v = getattr(c, name)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise ConfigError(name, v, "an integer")
        object.__setattr__(c, name, int(v))
    for name in _FLOAT_FIELDS:
        v = getattr(c, name)
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise ConfigError(name, v, "a number")
        object.__setattr__(c, name, float(v))
    for name in _BOOL_FIELDS:
        if not isinstance(getattr(c, name), bool):
            raise ConfigError(name, getattr(c, name), "true or false")
    if c.preset not in PRESETS:
        raise ConfigError("preset", c.preset, f"one of {', '.join(PRESETS)}")
    if c.strategy not in STRATEGIES:
        raise ConfigError("strategy", c.strategy, f"one of {', '.join(STRATEGIES)}")
    if c.constraint_handling not in CONSTRAINT_HANDLING:
        raise ConfigError(
            "constraint_handling", c.constraint_handling, f"one of {', '.join(CONSTRAINT_HANDLING)}"
        )
    if c.edaq_variant not in READINGS:
        raise ConfigError("edaq_variant", c.edaq_variant, f"one of {', '.join(READINGS)}")
    if c.population_size < 2:
        raise ConfigError("population_size", c.population_size, "an integer >= 2")
    if not 1 <= c.num_elites < c.population_size:
        raise ConfigError(
            "num_elites",
            c.num_elites,
            f"1 <= num_elites < population_size (= {c.population_size})",
        )
    if c.num_levels < 2:
        raise ConfigError("num_levels", c.num_levels, "an integer >= 2")
    if c.generations < 1:
        raise ConfigError("generations", c.generations, "an integer >= 1")
    if c.regrid_every < 0:
        raise ConfigError("regrid_every", c.regrid_every, "an integer >= 0 (0: fixed grid)")
    if c.refine_steps < 0:
        raise ConfigError("refine_steps", c.refine_steps, "an integer >= 0 (0: no refinement)")
    if c.polish_iterations < 0:
        raise ConfigError(
            "polish_iterations", c.polish_iterations, "an integer >= 0 (0: no polish)"
        )
    if c.checkpoint_every < 1:
        raise ConfigError("checkpoint_every", c.checkpoint_every, "an integer >= 1")
    if not (math.isfinite(c.checkpoint_seconds) and c.checkpoint_seconds >= 0.0):
        raise ConfigError(
            "checkpoint_seconds", c.checkpoint_seconds, "a finite number of seconds >= 0"
        )
    if not 0 <= c.seed <= MAX_SEED:
        raise ConfigError("seed", c.seed, f"an integer in [0, {MAX_SEED}]")
    if not 0.0 < c.alpha <= 1.0:
        raise ConfigError("alpha", c.alpha, "0 < alpha <= 1")
    if not 0.0 <= c.gamma <= 1.0:
        raise ConfigError("gamma", c.gamma, "0 <= gamma <= 1")
    for name in ("w_f", "w_g"):
        v = getattr(c, name)
        if not (math.isfinite(v) and v >= 0.0):
            raise ConfigError(name, v, f"a finite number >= 0 ({name} of eq. 15)")
    if not (math.isfinite(c.servo_hz) and c.servo_hz > 0.0):
        raise ConfigError("servo_hz", c.servo_hz, "a finite rate > 0 (Hz)")
    if c.compare and c.strategy == COMPARE_STRATEGY:
        raise ConfigError(
            "compare", True, f"only with a strategy other than {COMPARE_STRATEGY} (it runs UMDA)"
        )
    if c.model is not None and not isinstance(c.model, str):
        raise ConfigError("model", c.model, "a file path")
    object.__setattr__(c, "robot", _robot_tables(c.robot, "robot"))


def _robot_tables(robot: Any, field: str) -> dict[str, dict[str, Any]]:
    if not isinstance(robot, Mapping):
        raise ConfigError(field, robot, f"a table with the tables {', '.join(ROBOT_TABLES)}")
    for key in robot:
        if key not in ROBOT_TABLES:
            raise ConfigError(
                f"{field}.{key}", robot[key], ", ".join(ROBOT_TABLES), reason="unknown table"
            )
    tables = {}
    for name in ROBOT_TABLES:
        table = robot.get(name, {})
        if not isinstance(table, Mapping):
            raise ConfigError(f"{field}.{name}", table, "a table of field = value")
        tables[name] = dict(table)
    return tables


def _read_table(path: str | os.PathLike, field: str) -> dict[str, Any]:
    """Parse a TOML or JSON file into a dict; ``ConfigError`` on any failure."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = getattr(exc, "strerror", None) or str(exc)
        raise ConfigError(field, str(path), "a readable TOML or JSON file", reason=reason) from None
    suffix = p.suffix.lower()
    parsers = {".json": ("JSON",), ".toml": ("TOML",)}.get(suffix, ("TOML", "JSON"))
    errors = []
    for kind in parsers:
        try:
            data = json.loads(text) if kind == "JSON" else tomllib.loads(text)
        except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
            errors.append(f"{kind}: {exc}")
            continue
        if not isinstance(data, dict):
            raise ConfigError(
                field, str(path), "a file whose top level is a table", reason="not a table"
            )
        return data
    raise ConfigError(field, str(path), "valid TOML or JSON", reason="; ".join(errors))


def load_config_file(path: str | os.PathLike) -> dict[str, Any]:
    """Read a ``--config`` file: keys are the flag names with underscores.

    ``model`` and ``out`` (paths) are taken relative to the config file's
    folder. Returns the keys as given; ``RunConfig`` checks the values.
    """
    data = _read_table(path, "config")
    for key, value in data.items():
        if key not in CONFIG_KEYS:
            raise ConfigError(
                f"config.{key}", value, ", ".join(CONFIG_KEYS), reason=f"unknown key in {path}"
            )
    for key in ("model", "out"):
        if key in data:
            if not isinstance(data[key], str):
                raise ConfigError(f"config.{key}", data[key], "a path (a string)")
            p = Path(data[key]).expanduser()
            data[key] = str(p if p.is_absolute() else Path(path).parent / p)
    if "quiet" in data and not isinstance(data["quiet"], bool):
        raise ConfigError("config.quiet", data["quiet"], "true or false")
    return data


_ROBOT_CLASSES = {"model": BipedModel, "gait": GaitSpec, "weights": CostWeights}
# "BipedModel.torso_mass_kg = -1.0: must be > 0" and the like (model.py, gait.py, cost.py).
_LIBRARY_ERROR = re.compile(r"^(\w+)\.([\w/]+)(?: = (.*?))?: (.*)$")


def load_model_file(path: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """Read a ``--model`` file into ``{"model": ..., "gait": ..., "weights": ...}``.

    The file holds the tables ``[model]`` (BipedModel fields), ``[gait]``
    (GaitSpec fields) and ``[weights]`` (CostWeights fields), each optional;
    a field may also stand at the top level, outside any table. The values
    are checked by building the problem, so an error names the field.
    """
    data = _read_table(path, "model")
    owner = {f.name: t for t, cls in _ROBOT_CLASSES.items() for f in dataclasses.fields(cls)}
    tables: dict[str, dict[str, Any]] = {name: {} for name in ROBOT_TABLES}
    for key, value in data.items():
        if key in ROBOT_TABLES:
            if not isinstance(value, dict):
                raise ConfigError(f"model.{key}", value, "a table of field = value")
            tables[key].update(value)
        elif key in owner:
            tables[owner[key]][key] = value
        else:
            raise ConfigError(
                f"model.{key}",
                value,
                f"the tables {', '.join(ROBOT_TABLES)} or a field of one of them",
                reason=f"unknown key in {path}",
            )
    try:
        build_problem(RunConfig(robot=tables))
    except ConfigError as exc:
        raise ConfigError(exc.field, exc.value, exc.allowed, reason=f"in {path}") from None
    return tables


def build_problem(config: RunConfig) -> GaitProblem:
    """The paper's problem with the config's robot overrides; ``ConfigError`` if invalid.

    Equal robot descriptions give the same problem object, so compiled chunks
    (cached per problem object) are reused by later runs in one process.
    """
    try:
        return _problem(json.dumps(config.robot, sort_keys=True))
    except (ValueError, TypeError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise _robot_error(exc, config.robot) from None


@functools.lru_cache(maxsize=16)
def _problem(robot_json: str) -> GaitProblem:
    robot = json.loads(robot_json)
    model = BipedModel.from_dict(robot["model"])
    gait = GaitSpec.from_dict(robot["gait"])
    weights = CostWeights.from_dict(robot["weights"])
    return GaitProblem.create(model, gait, weights)


def _robot_error(exc: Exception, robot: Mapping[str, Mapping[str, Any]]) -> ConfigError:
    """Turn a model/gait/weights ``ValueError`` into a ``ConfigError`` on its field."""
    tables = {cls.__name__: table for table, cls in _ROBOT_CLASSES.items()}
    m = _LIBRARY_ERROR.match(str(exc))
    if m is None or m.group(1) not in tables:
        return ConfigError("model", _NO_VALUE, "a consistent robot description", reason=str(exc))
    table, name, value, text = tables[m.group(1)], m.group(2), m.group(3), m.group(4)
    given = robot.get(table, {}).get(name, value)
    reason, sep, allowed = text.partition("; allowed: ")
    if not sep:
        reason, allowed = None, re.sub(r"^must (be )?", "", text)
    return ConfigError(f"{table}.{name}", _NO_VALUE if given is None else given, allowed, reason)


def build_strategy(name: str, problem: GaitProblem, config: RunConfig) -> tuple[Any, Any]:
    """(strategy, params) for ``name`` with the config's sizes and hyperparameters.

    ``alpha`` sets every strategy's learning rate that has one; ``gamma``,
    ``w_f`` and ``w_g`` are EDA_Q's.
    """
    n, nb, nd = config.population_size, config.num_elites, config.num_levels
    ch = config.constraint_handling
    try:
        if name == "edaq":
            strategy = EDAQ.from_problem(
                problem,
                n,
                nb,
                nd,
                variant=config.edaq_variant,
                constraint_handling=ch,
                regrid_every=config.regrid_every,
            )
        elif name == "umda":
            strategy = UMDA.from_problem(
                problem, n, nb, nd, constraint_handling=ch, regrid_every=config.regrid_every
            )
        elif name == "gaussian":
            strategy = GaussianEDA.from_problem(problem, n, nb, constraint_handling=ch)
        elif name == "random":
            strategy = RandomSearch.from_problem(problem, n)
        else:
            raise ConfigError("strategy", name, f"one of {', '.join(STRATEGIES)}")
    except ConfigError:
        raise
    except ValueError as exc:
        raise ConfigError("strategy", name, "valid sizes", reason=str(exc)) from None
    params = strategy.default_params()
    changes = {}
    for field in ("alpha", "gamma", "w_f", "w_g"):
        if hasattr(params, field):
            old = getattr(params, field)
            changes[field] = jnp.asarray(getattr(config, field), dtype=jnp.asarray(old).dtype)
    return strategy, dataclasses.replace(params, **changes) if changes else params


# RunConfig fields that only some strategies use: Params fields (alpha, gamma,
# w_f, w_g) or static settings (num_elites, num_levels, EDA_Q's variant).
STRATEGY_SETTINGS = (
    "num_elites",
    "num_levels",
    "alpha",
    "gamma",
    "w_f",
    "w_g",
    "edaq_variant",
    "constraint_handling",
    "regrid_every",
)
# A RunConfig field named differently on the strategy.
_STRATEGY_FIELD = {"edaq_variant": "variant"}


def strategy_settings(strategy: Any, params: Any) -> dict[str, Any]:
    """Every setting a strategy runs with: its static settings and every Params field.

    Returns ``{"settings": {name: int or str}, "parameters": {name: float}}``
    (sizes, constraint handling, EDA_Q's variant; the bounds are the problem's
    and are left out); EDA_Q's epsilon and the Gaussian EDA's
    init_std and std_floor appear here although no flag sets them.
    """
    settings = {
        f.name: getattr(strategy, f.name)
        for f in dataclasses.fields(strategy)
        if isinstance(getattr(strategy, f.name), (bool, int, float, str))
    }
    parameters = {f.name: float(getattr(params, f.name)) for f in dataclasses.fields(params)}
    return {"settings": settings, "parameters": parameters}


def check_settings_used(config: RunConfig, explicit: set[str]) -> None:
    """Refuse a setting given explicitly that no strategy of the run uses.

    ``--strategy gaussian --gamma 0.5`` would otherwise be accepted and ignored
    (the sweep command line refuses the same, docs/sweeps.md).
    """
    given = [f for f in STRATEGY_SETTINGS if f in explicit]
    if not given:
        return
    problem = build_problem(config)
    names = [config.strategy] + ([COMPARE_STRATEGY] if config.compare else [])
    uses = {}
    for name in STRATEGIES:
        settings = strategy_settings(*build_strategy(name, problem, config))
        uses[name] = set(settings["settings"]) | set(settings["parameters"])
    for field in given:
        attribute = _STRATEGY_FIELD.get(field, field)
        if any(attribute in uses[name] for name in names):
            continue
        have = [name for name in STRATEGIES if attribute in uses[name]]
        run = " and ".join(names)
        raise ConfigError(
            field,
            getattr(config, field),
            f"omit it, or a strategy that uses it ({', '.join(have)})",
            reason=f"strategy {run} does not use {field}",
        )


@dataclasses.dataclass(frozen=True)
class RunSetup:
    """One strategy run of an experiment: what ``run_experiment`` iterates.

    Attributes:
      name: the strategy's key in ``STRATEGIES``.
      strategy, params: from ``build_strategy``.
      problem: shared by all runs of the experiment.
    """

    name: str
    strategy: Any
    params: Any
    problem: GaitProblem


def build_runs(config: RunConfig) -> dict[str, RunSetup]:
    """The main run and, with ``compare``, the UMDA run; all on one problem object."""
    problem = build_problem(config)
    names = [config.strategy] + ([COMPARE_STRATEGY] if config.compare else [])
    return {name: RunSetup(name, *build_strategy(name, problem, config), problem) for name in names}


def load_run_config(
    overrides: Mapping[str, Any],
    config_file: str | os.PathLike | None = None,
    base: RunConfig | None = None,
) -> tuple[RunConfig, dict[str, Any], set[str]]:
    """Merge ``base`` (default: the preset named by ``preset``, else
    ``DEFAULT_PRESET``) < ``config_file`` < ``overrides``.

    Args:
      overrides: keys of ``CONFIG_KEYS`` (the command-line flags given).
      config_file: a ``--config`` file, or None.
      base: the config to start from (a resumed run's).

    Returns:
      (config, extras, explicit): extras holds ``out`` and ``quiet`` where
      given; explicit is the set of keys the file or the overrides set.
    """
    given = load_config_file(config_file) if config_file is not None else {}
    for key, value in overrides.items():
        if key not in CONFIG_KEYS:
            raise ConfigError(key, value, ", ".join(CONFIG_KEYS), reason="unknown key")
        given[key] = value
    extras = {k: given.pop(k) for k in ("out", "quiet") if k in given}
    if base is None:
        merged = preset_config(given.get("preset", DEFAULT_PRESET)).to_dict()
    else:
        merged = base.to_dict()
    preset_robot = merged.get("robot") or {}
    merged.update(given)
    if given.get("model") is not None:
        # The model file's fields win over the preset's, table by table.
        robot = load_model_file(given["model"])
        merged["robot"] = {t: {**preset_robot.get(t, {}), **robot.get(t, {})} for t in ROBOT_TABLES}
    elif "model" in given:
        merged["robot"] = {}
    return RunConfig.from_dict(merged), extras, set(given) | set(extras)


# Output folder and plan ---------------------------------------------------


def default_out_dir(now: datetime.datetime | None = None, root: str = "runs") -> Path:
    """``runs/<UTC timestamp>``; a suffix ``-1``, ``-2``, ... if that exists."""
    now = now or datetime.datetime.now(datetime.UTC)
    base = Path(root) / now.strftime("%Y%m%dT%H%M%SZ")
    path, i = base, 0
    while path.exists():
        i += 1
        path = base.with_name(f"{base.name}-{i}")
    return path


def _check_writable(path: Path, field: str) -> None:
    parent = path
    while not parent.exists():
        if parent.parent == parent:
            break
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise ConfigError(field, str(path), "a directory path", reason=f"{parent} is a file")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(
            field, str(path), "a directory you can write to", reason=f"{parent} is not writable"
        )


def check_out_path(path: str | os.PathLike, field: str = "out") -> Path:
    """``ConfigError`` unless ``path`` names a folder that exists or can be made and
    written: not empty (``Path("")`` is the current folder, where outputs would
    land among the user's files), not a file, not under a file. Writes nothing."""
    if not str(path).strip():
        raise ConfigError(field, str(path), "a folder path (omit the option for its default)")
    path = Path(path).expanduser()
    if path.exists() and not path.is_dir():
        raise ConfigError(field, str(path), "a directory", reason="it is a file")
    _check_writable(path, field)
    return path


def read_manifest(out_dir: str | os.PathLike) -> list[str]:
    """The paths (relative to ``out_dir``) earlier runs recorded writing there."""
    try:
        data = json.loads((Path(out_dir) / MANIFEST_FILE).read_text())
    except (OSError, ValueError):
        return []
    files = data.get("files") if isinstance(data, dict) else None
    if not isinstance(files, list):
        return []
    return [f for f in files if isinstance(f, str) and _is_inside(f)]


def _is_inside(relative: str) -> bool:
    parts = Path(relative).parts
    return bool(parts) and not Path(relative).is_absolute() and ".." not in parts


def record_written(out_dir: str | os.PathLike, *relative: str) -> None:
    """Add ``relative`` paths to ``out_dir``'s manifest (before writing them, so a
    crash mid-write still leaves them recorded)."""
    from edaq_jax.io.export import write_json_atomic

    known = read_manifest(out_dir)
    new = [r for r in relative if r not in known]
    if new:
        write_json_atomic(Path(out_dir) / MANIFEST_FILE, {"format": 1, "files": known + new})


def _unrecorded_steps(out_dir: Path) -> list[int]:
    """Complete checkpoint steps in ``out_dir`` that no manifest records."""
    recorded = set(read_manifest(out_dir))
    return [
        s
        for s in _complete_steps(out_dir / CHECKPOINT_SUBDIR)
        if f"{CHECKPOINT_SUBDIR}/{s}" not in recorded
    ]


def remove_recorded(out_dir: str | os.PathLike, *, checkpoints: bool) -> list[str]:
    """--overwrite: remove what the manifest records (outputs; checkpoint steps and
    orbax's temporaries of them with ``checkpoints``); return what was removed.

    Nothing else is touched: a file the user put there stays, and so do the
    damaged checkpoints moved to checkpoints-damaged/.
    """
    out = Path(out_dir)
    removed, kept = [], []
    for rel in read_manifest(out):
        is_step = rel.startswith(f"{CHECKPOINT_SUBDIR}/")
        if is_step and not checkpoints:
            kept.append(rel)
            continue
        targets = [out / rel]
        if is_step:  # orbax writes a step under a temporary name first
            targets += sorted((out / CHECKPOINT_SUBDIR).glob(f"{Path(rel).name}.orbax-*"))
        for path in targets:
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            elif path.exists() or path.is_symlink():
                path.unlink()
            else:
                continue
            removed.append(str(path.relative_to(out)))
    from edaq_jax.io.export import write_json_atomic

    write_json_atomic(out / MANIFEST_FILE, {"format": 1, "files": kept})
    return removed


def latest_checkpoint(out_dir: str | os.PathLike) -> int | None:
    """Generation of the newest complete checkpoint in ``out_dir/checkpoints``.

    Orbax writes a step into a temporary folder and renames it when it is
    complete, so half-written steps (killed mid-save) are not counted.
    """
    steps = _complete_steps(Path(out_dir) / CHECKPOINT_SUBDIR)
    return steps[-1] if steps else None


def _complete_steps(directory: Path) -> list[int]:
    if not directory.is_dir():
        return []
    steps = []
    for child in directory.iterdir():
        # Finalised steps are plain integers; orbax's temporaries carry a suffix.
        if child.is_dir() and child.name.isdigit() and (child / "meta").is_dir():
            steps.append(int(child.name))
    return sorted(steps)


@dataclasses.dataclass(frozen=True)
class RunPlan:
    """A validated invocation: nothing has been written yet.

    Attributes:
      config: the run's configuration.
      out_dir: where outputs and checkpoints go.
      resume: True to continue from ``out_dir``'s latest checkpoint.
      overwrite: True to replace earlier outputs in ``out_dir``.
      quiet: no progress bar and no summary.
    """

    config: RunConfig
    out_dir: Path
    resume: bool = False
    overwrite: bool = False
    quiet: bool = False


def prepare_run(
    overrides: Mapping[str, Any],
    *,
    config_file: str | os.PathLike | None = None,
    resume: str | os.PathLike | None = None,
    overwrite: bool = False,
) -> RunPlan:
    """Validate an invocation completely; raise ``ConfigError``; write nothing.

    Args:
      overrides: values given on the command line (keys of ``CONFIG_KEYS``).
      config_file: optional ``--config`` file (overrides win over it).
      resume: an earlier run's folder to continue; its stored config is used
        and any key given explicitly must equal it.
      overwrite: allow replacing the outputs of an earlier run in ``out``.
    """
    if resume is not None:
        out_dir = Path(resume).expanduser()
        check_unlocked(out_dir, "resume")
        stored, meta, step_ = _stored_checkpoint(out_dir)
        config, extras, _ = load_run_config(overrides, config_file, base=stored)
        if config.robot == stored.robot:
            config = config.replace(model=stored.model)
        for f in dataclasses.fields(RunConfig):
            given, was = getattr(config, f.name), getattr(stored, f.name)
            if f.name in _RESULT_NEUTRAL or given == was:
                continue  # the model path is informational: the robot it gave is compared
            if f.name == "robot":
                raise ConfigError(
                    "model",
                    config.model,
                    "omit it or give a file describing the same robot",
                    reason=f"{out_dir} was run with another robot; --resume continues that run",
                )
            raise ConfigError(
                f.name,
                given,
                f"omit it or give {was!r}",
                reason=f"{out_dir} was run with {was!r}; --resume continues that run",
            )
        if "out" in extras and Path(extras["out"]).resolve() != out_dir.resolve():
            raise ConfigError("out", extras["out"], f"omitted or the --resume folder ({out_dir})")
        _check_numerics(meta.get("numerics"), numerics(build_runs(config)), out_dir, step_)
    else:
        config, extras, explicit = load_run_config(overrides, config_file)
        if isinstance(extras.get("out"), str) and not extras["out"].strip():
            # Path("") is the current directory: outputs would land among the user's files.
            raise ConfigError("out", extras["out"], "a folder path (omit --out for runs/<time>)")
        check_settings_used(config, explicit)
        out_dir = Path(extras["out"]) if extras.get("out") is not None else default_out_dir()
    quiet = bool(extras.get("quiet", False))
    out_dir = out_dir.expanduser()
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError("out", str(out_dir), "a directory", reason="it is a file")
    check_unlocked(out_dir, "resume" if resume is not None else "out")
    _check_output_sizes(config)
    check_run_size(config, out_dir)
    if (out_dir / RESULT_FILE).exists() and not overwrite:
        raise ConfigError(
            "out", str(out_dir), f"a folder without {RESULT_FILE} (or give --overwrite)"
        )
    if resume is None and latest_checkpoint(out_dir) is not None and not overwrite:
        raise ConfigError(
            "out",
            str(out_dir),
            "a folder without an earlier run's checkpoints (continue it with --resume "
            f"{out_dir}, replace it with --overwrite, or choose another --out)",
        )
    if resume is None and overwrite and _unrecorded_steps(out_dir):
        steps = ", ".join(map(str, _unrecorded_steps(out_dir)))
        raise ConfigError(
            "overwrite",
            True,
            f"a folder whose checkpoints an earlier run recorded in {MANIFEST_FILE} (move "
            f"{out_dir / CHECKPOINT_SUBDIR} away yourself, or choose another --out)",
            reason=f"checkpoint steps {steps} were not recorded as written by a run, so "
            "--overwrite does not delete them",
        )
    _check_writable(out_dir, "out")
    return RunPlan(config, out_dir, resume is not None, overwrite, quiet)


# trajectory.csv rows (two steps at servo_hz) above which a run is refused up front:
# about 150 bytes a row, so 150 MB; a servo runs at well under 10 kHz.
MAX_TRAJECTORY_ROWS = 1_000_000


def _check_output_sizes(config: RunConfig) -> None:
    """Refuse before any work outputs that would not fit (checked again by the writers)."""
    period_s = float(build_problem(config).gait.period_s)
    rows = 2 * period_s * config.servo_hz
    if rows > MAX_TRAJECTORY_ROWS:
        raise ConfigError(
            "servo_hz",
            config.servo_hz,
            f"at most {MAX_TRAJECTORY_ROWS / (2 * period_s):.6g} Hz for this gait "
            f"(two steps of {period_s:g} s in at most {MAX_TRAJECTORY_ROWS:,} rows)",
            reason=f"trajectory.csv would have about {rows:.3g} rows",
        )


# Bytes per history value: in result.json (a float's repr and ", ") and in Python
# while result.json is built (a float object and its list slot).
_JSON_BYTES_PER_VALUE = 26
_PYTHON_BYTES_PER_VALUE = 32
# Bytes per trajectory.csv row (13 columns of degrees), as MAX_TRAJECTORY_ROWS assumes.
_CSV_BYTES_PER_ROW = 150
# Samples of the two small gaits the per-gait report size is measured on.
_PROXY_SAMPLES = (20, 40)


@dataclasses.dataclass(frozen=True)
class SizeEstimate:
    """What a run needs, estimated from array shapes before anything runs.

    Attributes:
      device_bytes: search states (4 copies, as ``sweeps.plan_sweep`` counts
        them) of every strategy run, and twice the gait reports of the
        largest population evaluated at once.
      host_bytes: the generation histories, their checkpoint copy and the
        Python list result.json is built from.
      disk_bytes: result.json's histories, the kept checkpoints' histories
        and states, and trajectory.csv.
      parts: the terms above, by name (bytes), for the message.
    """

    device_bytes: int
    host_bytes: int
    disk_bytes: int
    parts: dict[str, int]


def _state_bytes(name: str, n: int, nd: int, itemsize: int) -> int:
    """Bytes of a strategy's search state (its leaves' shapes; tests check it)."""
    nm, nq = KEY_POSES_SHAPE
    v = nm * nq
    small = 3 * v * itemsize + itemsize + 4 + 8  # best gait, bounds, costs, counter, key
    if name == "edaq":
        tables = nq * nd + (nm - 1) * nq * nd * nd + v * nd  # Q_1, transfer tables, grid
        return tables * itemsize + n * v * 4 + small
    if name == "umda":
        return v * nd * itemsize + n * v * 4 + small
    if name == "gaussian":
        return small
    return small - 2 * v * itemsize  # random search: best gait, cost, counter, key


@functools.lru_cache(maxsize=16)
def _report_bytes_per_sample(robot_json: str, itemsize: int) -> tuple[float, float]:
    """(intercept, slope) of one gait report's bytes against ``num_samples``.

    Measured with ``jax.eval_shape`` on this robot's gait at 20 and 40 samples
    (tracing the real size costs seconds per thousand samples); the report's
    arrays are per sample, so the size is affine in ``num_samples``.
    """
    del itemsize  # part of the cache key: the precision changes the report
    problem = _problem(robot_json)
    sizes = []
    for s in _PROXY_SAMPLES:
        gait = dataclasses.replace(problem.gait, num_samples=s, key_pose_samples=(0, 15, 17))
        p = problem.replace(gait=gait)
        x = jax.ShapeDtypeStruct(KEY_POSES_SHAPE, jnp.asarray(p.lower).dtype)
        sizes.append(_leaf_bytes(jax.eval_shape(p.evaluate, x)))
    (s0, s1), (b0, b1) = _PROXY_SAMPLES, sizes
    slope = (b1 - b0) / (s1 - s0)
    return b0 - slope * s0, slope


def _leaf_bytes(tree: Any) -> int:
    return sum(math.prod(x.shape) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree))


def estimate_run_size(config: RunConfig) -> SizeEstimate:
    """Memory and disk a run of ``config`` needs, from shapes alone (nothing is built
    at the run's size, so a huge size is estimated in a fraction of a second)."""
    from edaq_jax.strategies.base import METRIC_NAMES, float_dtype

    isz = float_dtype().itemsize
    names = [config.strategy] + ([COMPARE_STRATEGY] if config.compare else [])
    n, nd, g = config.population_size, config.num_levels, config.generations
    gait = build_problem(config).gait
    intercept, slope = _report_bytes_per_sample(json.dumps(config.robot, sort_keys=True), isz)
    gait_bytes = math.prod(KEY_POSES_SHAPE) * isz
    report = intercept + slope * gait.num_samples + gait_bytes
    states = sum(_state_bytes(name, n, nd, isz) for name in names)
    values = len(names) * g * len(METRIC_NAMES)  # history values of every run
    parts = {
        "search states": 4 * states,
        "population reports": int(2 * n * report),
        "histories": values * (2 * isz + _PYTHON_BYTES_PER_VALUE),
        "result.json": values * _JSON_BYTES_PER_VALUE,
        "checkpoints": CHECKPOINTS_KEPT * (values * isz + states),
        "trajectory.csv": int(2 * float(gait.period_s) * config.servo_hz) * _CSV_BYTES_PER_ROW,
    }
    return SizeEstimate(
        device_bytes=parts["search states"] + parts["population reports"],
        host_bytes=parts["histories"],
        disk_bytes=parts["result.json"] + parts["checkpoints"] + parts["trajectory.csv"],
        parts=parts,
    )


def _size_text(n: float) -> str:
    for unit, scale in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n / 2**10:.3g} KiB"


def _size_field(config: RunConfig, parts: Mapping[str, int], keys: tuple[str, ...]) -> str:
    """The setting to blame: the one behind the largest of ``keys``."""
    biggest = max(keys, key=lambda k: parts[k])
    if biggest == "population reports":
        gait = build_problem(config).gait
        return "gait.num_samples" if gait.num_samples > 1000 else "population_size"
    if biggest == "search states":
        return "num_levels" if config.num_levels**2 > config.population_size else "population_size"
    if biggest == "trajectory.csv":
        return "servo_hz"
    return "generations"


def _size_value(config: RunConfig, field: str) -> Any:
    if field == "gait.num_samples":
        return build_problem(config).gait.num_samples
    return getattr(config, field)


def check_run_size(config: RunConfig, out_dir: Path) -> SizeEstimate:
    """Refuse (``ConfigError``) a run whose estimate is above the memory limit or the
    free disk space under ``out_dir``; return the estimate."""
    from edaq_jax.search import sweeps

    est = estimate_run_size(config)
    host_limit = sweeps._host_memory_limit()
    device = jax.devices()[0]
    shared = device.platform == "cpu"  # on CPU the device's buffers are host memory
    checks = [(est.device_bytes + est.host_bytes, host_limit, "memory", "half the host's RAM")]
    if not shared:
        checks = [
            (
                est.device_bytes,
                sweeps.default_memory_limit(device),
                "device memory",
                f"3/4 of {device.device_kind}'s memory",
            ),
            (est.host_bytes, host_limit, "host memory", "half the host's RAM"),
        ]
    for need, limit, what, rule in checks:
        if need > limit:
            keys = ("search states", "population reports", "histories")
            if what == "device memory":
                keys = keys[:2]
            elif what == "host memory":
                keys = ("histories",)
            _refuse_size(
                config,
                est,
                keys,
                f"a size whose run fits in {_size_text(limit)} of {what} ({rule})",
                f"the run would need about {_size_text(need)}",
            )
    parent = out_dir
    while not parent.exists() and parent.parent != parent:
        parent = parent.parent
    if parent.is_dir():
        free = shutil.disk_usage(parent).free
        if est.disk_bytes > free:
            _refuse_size(
                config,
                est,
                ("result.json", "checkpoints", "trajectory.csv"),
                f"a size whose outputs fit in the {_size_text(free)} free under {parent}",
                f"the outputs would take about {_size_text(est.disk_bytes)}",
            )
    return est


def _refuse_size(config: RunConfig, est: Any, keys: tuple, allowed: str, need: str) -> NoReturn:
    """The ConfigError of a run too large: the field that grows ``keys`` most, and their sizes."""
    field = _size_field(config, est.parts, keys)
    detail = ", ".join(f"{k} {_size_text(est.parts[k])}" for k in keys)
    raise ConfigError(field, _size_value(config, field), allowed, reason=f"{need}: {detail}")


def _stored_checkpoint(out_dir: Path) -> tuple[RunConfig, dict[str, Any], int]:
    """(config, metadata, step) of the newest intact checkpoint; ``ConfigError`` if none.

    Reads only: a damaged step is skipped here and moved aside by the resumed
    run (``_restore``).
    """
    directory = Path(out_dir) / CHECKPOINT_SUBDIR
    steps = _complete_steps(directory)
    if not steps:
        raise ConfigError(
            "resume",
            str(out_dir),
            f"a folder holding a complete checkpoint in {CHECKPOINT_SUBDIR}/ "
            "(the --out of an interrupted run)",
        )
    damaged = []
    for step_ in reversed(steps):
        damage = checkpoint_damage(directory / str(step_), step_)
        if damage is None:
            try:
                meta = _read_meta(directory, step_)
            except ConfigError as exc:
                damage = exc.reason
            else:
                break
        damaged.append(f"step {step_}: {damage}")
    else:
        raise ConfigError(
            "resume",
            str(out_dir),
            "a folder with an intact checkpoint (start the run again with --overwrite, "
            "or give another --out)",
            reason=f"no intact checkpoint; {'; '.join(damaged)}",
        )
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ConfigError(
            "resume",
            str(out_dir),
            f"a checkpoint of format {CHECKPOINT_FORMAT} (edaq_jax.run of this version)",
            reason=f"step {step_} has format {meta.get('format')!r}",
        )
    try:
        return RunConfig.from_dict(meta["config"]), meta, step_
    except (ConfigError, KeyError, TypeError) as exc:
        raise ConfigError(
            "resume", str(out_dir), "a readable checkpoint config", reason=str(exc)
        ) from None


# Checkpoints ---------------------------------------------------------------


def _manager(directory: Path, *, create: bool = True, async_save: bool = False):
    """Orbax manager keeping the latest ``CHECKPOINTS_KEPT`` steps.

    With ``async_save`` a save returns once the arrays are copied to host and
    orbax writes them in a background thread (``wait_until_finished`` joins
    it); otherwise a step is complete when ``save`` returns. With
    ``create=False`` it only reads (orbax's read-only mode logs warnings).
    """
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(
        preservation_policy=ocp.checkpoint_managers.LatestN(n=CHECKPOINTS_KEPT),
        enable_async_checkpointing=async_save,
        create=create,
        cleanup_tmp_directories=create,  # a step half-written by a killed run
    )
    return ocp.CheckpointManager(directory.resolve(), options=options)


def _read_meta(directory: Path, step: int) -> dict[str, Any]:
    import orbax.checkpoint as ocp

    manager = _manager(directory, create=False)
    try:
        restored = manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        meta = restored["meta"]
        if not isinstance(meta, Mapping):
            raise TypeError(f"metadata is a {type(meta).__name__}")
        return dict(meta)
    except Exception as exc:  # noqa: BLE001 - any unreadable checkpoint is a user error
        raise ConfigError(
            "resume",
            str(directory.parent),
            "a folder with a readable checkpoint",
            reason=f"step {step}: unreadable metadata ({type(exc).__name__})",
        ) from None
    finally:
        manager.close()


def _file_digests(step_dir: Path) -> dict[str, list[Any]]:
    """relative path -> [size in bytes, sha256 hex] of every file of a checkpoint step."""
    digests = {}
    for path in sorted(step_dir.rglob("*")):
        if path.is_file() and path.name != INTEGRITY_FILE:
            h = hashlib.sha256()
            with open(path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
            digests[path.relative_to(step_dir).as_posix()] = [path.stat().st_size, h.hexdigest()]
    return digests


def _seal(step_dir: Path, step: int) -> None:
    """Write the step's integrity record, last: a sealed step is complete and checkable."""
    from edaq_jax.io.export import write_json_atomic

    record = {"format": 1, "step": step, "algorithm": "sha256", "files": _file_digests(step_dir)}
    write_json_atomic(step_dir / INTEGRITY_FILE, record)


def checkpoint_damage(step_dir: str | os.PathLike, step: int) -> str | None:
    """Why a checkpoint step cannot be trusted, or None when it is intact.

    Intact: its integrity record (written last, after orbax finalised the
    step) is readable, names this step, and every file it lists has the
    recorded size and sha256 (the arrays, the metadata and orbax's own files).
    """
    step_dir = Path(step_dir)
    try:
        record = json.loads((step_dir / INTEGRITY_FILE).read_text(encoding="utf-8"))
        files = record["files"]
        ok = record["step"] == step and isinstance(files, dict) and bool(files)
        expected = {str(k): (int(v[0]), str(v[1])) for k, v in files.items()} if ok else {}
    except FileNotFoundError:
        return "no integrity record (not sealed: interrupted while saving, or an older version)"
    except (OSError, ValueError, KeyError, TypeError, IndexError):
        return "unreadable integrity record"
    if not ok:
        return "unreadable integrity record"
    try:
        actual = _file_digests(step_dir)
    except OSError as exc:
        return f"unreadable file ({exc.strerror or exc})"
    for name, (size, digest) in expected.items():
        if name not in actual:
            return f"{name} is missing"
        if actual[name][0] != size:
            return f"{name} has {actual[name][0]} bytes, {size} were written"
        if actual[name][1] != digest:
            return f"{name} differs from what was written (sha256)"
    return None


def _move_aside(directory: Path, step: int, reason: str) -> Path:
    """Move a damaged step to ``<out>/checkpoints-damaged/<step>.damaged-<UTC time>``."""
    from edaq_jax.io.export import write_text_atomic

    root = directory.parent / DAMAGED_SUBDIR
    root.mkdir(exist_ok=True)
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
    dest, i = root / f"{step}.damaged-{stamp}", 0
    while dest.exists():
        i += 1
        dest = root / f"{step}.damaged-{stamp}-{i}"
    os.replace(directory / str(step), dest)
    write_text_atomic(dest.with_name(dest.name + ".reason.txt"), reason + "\n")
    return dest


def numerics(setups: Mapping[str, RunSetup]) -> dict[str, Any]:
    """What, besides the config, changes a run's numbers: stored in every checkpoint.

    The floating-point precision (``JAX_ENABLE_X64``), the jax and jaxlib
    versions, and each strategy's static options (its repr) and parameters.
    """
    return {
        "precision": "float64" if jax.config.jax_enable_x64 else "float32",
        "jax": jax.__version__,
        "jaxlib": _version("jaxlib"),
        "strategies": {n: repr(s.strategy) for n, s in setups.items()},
        "params": {
            n: {
                f.name: np.asarray(getattr(s.params, f.name)).tolist()
                for f in dataclasses.fields(s.params)
            }
            for n, s in setups.items()
        },
    }


_NUMERICS_TEXT = {
    "precision": ("precision", "set or unset JAX_ENABLE_X64 as for the interrupted run"),
    "jax": ("jax version", "resume with the jax it was run with"),
    "jaxlib": ("jaxlib version", "resume with the jaxlib it was run with"),
    "strategies": ("strategy static options", "resume with the edaq_jax it was run with"),
    "params": ("strategy parameters", "resume with the edaq_jax it was run with"),
}


def _check_numerics(stored: Any, now: Mapping[str, Any], out_dir: Path, step: int) -> None:
    """Refuse to resume a computation other than the one checkpointed."""
    stored = stored if isinstance(stored, Mapping) else {}
    for key, (what, how) in _NUMERICS_TEXT.items():
        if stored.get(key) != now[key]:
            was, is_ = stored.get(key), now[key]
            if isinstance(was, Mapping) and isinstance(is_, Mapping):
                names = sorted(n for n in set(was) | set(is_) if was.get(n) != is_.get(n))
                was = {n: was.get(n) for n in names}
                is_ = {n: is_.get(n) for n in names}
            raise ConfigError(
                "resume",
                str(out_dir),
                f"the {what} of the checkpoint ({how})",
                reason=f"checkpoint {step} was computed with {what} {was}, this process has "
                f"{is_}; the resumed result would differ from the interrupted run's",
            )


# The chunked run ----------------------------------------------------------


def chunk_lengths(start: int, generations: int, checkpoint_every: int) -> list[int]:
    """Chunks from generation ``start`` to ``generations``, ending on multiples of
    ``checkpoint_every`` (and at ``generations``)."""
    lengths, g = [], start
    while g < generations:
        nxt = min((g // checkpoint_every + 1) * checkpoint_every, generations)
        lengths.append(nxt - g)
        g = nxt
    return lengths


@functools.partial(jax.jit, static_argnames=("strategy", "problem_ref", "num"))
def _chunk(
    strategy: Any, problem_ref: _ByIdentity, carry: RunCarry, params: Any, num: int
) -> tuple[RunCarry, tuple[dict[str, jax.Array], jax.Array]]:
    """``optimization.run_generations`` that also records the best-so-far key
    poses after each generation (the first of them is generation 1's best)."""

    def body(c: RunCarry, _: None) -> tuple[RunCarry, tuple[dict[str, jax.Array], jax.Array]]:
        c, metrics = step(strategy, problem_ref.value, c, params)
        return c, (metrics, c.state.best_key_poses)

    return jax.lax.scan(body, carry, None, length=num)


@functools.partial(jax.jit, static_argnames=("strategy", "problem_ref"))
def _init_run(strategy: Any, problem_ref: _ByIdentity, key: jax.Array, params: Any) -> RunCarry:
    """``optimization.init_run`` as one compiled program (one entry of the persistent
    cache instead of dozens of op-by-op compilations); bit-identical to it."""
    return init_run(strategy, problem_ref.value, key, params)


class _Runner:
    """One run's compiled chunks: one executable per chunk length, compiled once."""

    def __init__(self, setup: RunSetup, carry: RunCarry, first_length: int) -> None:
        self.setup = setup
        self.ref = _ByIdentity(setup.problem)
        t0 = time.perf_counter()
        self.lowered = {first_length: self._lower(first_length, carry)}
        self.compiled: dict[int, Any] = {}
        self.compile_time_s = time.perf_counter() - t0  # tracing and lowering count
        self.run_time_s = 0.0
        self.metric_shapes = self.lowered[first_length].out_info[1][0]

    def _lower(self, num: int, carry: RunCarry) -> Any:
        s = self.setup
        return _chunk.lower(s.strategy, self.ref, carry, s.params, num=num)

    def compile(self, num: int, carry: RunCarry) -> None:
        """Compile the chunk of ``num`` generations unless done."""
        if num not in self.compiled:
            t0 = time.perf_counter()
            lowered = self.lowered.pop(num, None) or self._lower(num, carry)
            self.compiled[num] = lowered.compile()
            self.compile_time_s += time.perf_counter() - t0

    def run(self, carry: RunCarry, num: int) -> tuple[RunCarry, dict[str, np.ndarray], np.ndarray]:
        """``num`` generations: (carry, metrics (num,), best key poses (num, 3, 6))."""
        self.compile(num, carry)
        t0 = time.perf_counter()
        carry, (metrics, best_key_poses) = self.compiled[num](carry, self.setup.params)
        metrics = {k: np.asarray(v) for k, v in metrics.items()}
        best_key_poses = np.asarray(best_key_poses)
        self.run_time_s += time.perf_counter() - t0
        return carry, metrics, best_key_poses


@dataclasses.dataclass
class RunOutcome:
    """One strategy's finished run.

    Attributes:
      name: strategy key; history: dict of (G,) numpy arrays (the ``tell``
        metrics); best_key_poses: (3, 6) rad; best_cost: float;
      first_best_key_poses: (3, 6) rad, generation 1's best sample;
      report, first_report: ``GaitReport`` of the two;
      evaluations: population size x generations;
      compile_time_s, run_time_s: seconds compiling chunks and running them
        (summed over resumed sessions).
    """

    name: str
    history: dict[str, np.ndarray]
    best_key_poses: np.ndarray
    best_cost: float
    first_best_key_poses: np.ndarray
    report: GaitReport
    first_report: GaitReport
    evaluations: int
    compile_time_s: float
    run_time_s: float
    refine: dict[str, Any] | None = None
    polish: dict[str, Any] | None = None

    @property
    def found(self) -> bool:
        """True if any sample of the run had a finite cost (else ``best_key_poses``
        is the strategy's never-evaluated starting placeholder, not a result)."""
        return math.isfinite(self.best_cost)

    @property
    def first_found(self) -> bool:
        """True if a sample of the first generation had a finite cost."""
        return bool(np.isfinite(np.asarray(self.history["best_cost"])[:1]).any())


# What result.json and the summary say for a run without a finite evaluation.
NO_FINITE = "no finite evaluation"
# Outputs that show or replay the best gait: not written without a finite evaluation.
BEST_GAIT_FILES = ("zmp.png", "torques.png", "gait.png", "gait.xml", "trajectory.csv")


@dataclasses.dataclass
class ExperimentResult:
    """What ``run_experiment`` returns.

    Attributes:
      config: the run's configuration; problem: the problem solved;
      runs: name -> ``RunOutcome``, the main strategy first;
      resumed_from: the checkpoint generation a resumed run started at, or None;
      checkpoint_time_s: seconds the run waited for checkpoint writes in this
        session.
      report_compile_time_s: seconds compiling ``problem.evaluate``.
      compile_phases: phase -> seconds of every compilation of this session
        (chunks per strategy summed over resumed sessions).
      checkpoints_written: checkpoints written in this session.
      resume: for a resumed run, the step used and the damaged steps moved
        aside (``_restore``); None otherwise.
    """

    config: RunConfig
    problem: GaitProblem
    runs: dict[str, RunOutcome]
    resumed_from: int | None
    checkpoint_time_s: float
    report_compile_time_s: float = 0.0
    compile_phases: dict[str, float] = dataclasses.field(default_factory=dict)
    checkpoints_written: int = 0
    resume: dict[str, Any] | None = None

    @property
    def main(self) -> RunOutcome:
        return self.runs[self.config.strategy]


def _checkpoint_tree(
    carries: Mapping[str, RunCarry],
    histories: Mapping[str, Mapping[str, np.ndarray]],
    first_best: Mapping[str, np.ndarray],
) -> dict[str, Any]:
    return {
        name: {
            "state": carries[name].state,
            "key_data": jax.random.key_data(carries[name].key),
            "history": dict(histories[name]),
            "first_best_key_poses": first_best[name],
        }
        for name in carries
    }


def _abstract(tree: Any) -> Any:
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype), tree)


def run_experiment(
    config: RunConfig,
    out_dir: str | os.PathLike | None,
    *,
    resume: bool = False,
    progress: bool = True,
    async_checkpoints: bool = ASYNC_CHECKPOINTS,
) -> ExperimentResult:
    """Run the experiment in chunks, checkpointing between chunks.

    Args:
      config: what to run.
      out_dir: the run's folder; checkpoints go into ``out_dir/checkpoints``
        (the latest ``CHECKPOINTS_KEPT`` are kept), one after a chunk once
        ``config.checkpoint_seconds`` have passed since the last, and one
        after the last chunk. None: no checkpoints.
      resume: continue from the newest intact checkpoint in ``out_dir`` (its
        generation, carries, history and first-generation best); damaged
        newer steps are moved to ``out_dir/checkpoints-damaged``.
      progress: a tqdm bar over generations and the resume notes on stderr.
      async_checkpoints: let orbax write a checkpoint in a background thread
        while the next chunk runs (its integrity record is written when the
        write is joined, before the next save and at the end).

    Returns:
      ``ExperimentResult``; histories, best cost and key poses are
      bit-identical whether or not the run was interrupted and resumed.
    """
    setups = build_runs(config)
    problem = next(iter(setups.values())).problem
    total = config.generations
    key = jax.random.key(config.seed)
    t0 = time.perf_counter()
    ref = _ByIdentity(problem)
    carries = {n: _init_run(s.strategy, ref, key, s.params) for n, s in setups.items()}
    jax.block_until_ready(carries)
    init_time_s = time.perf_counter() - t0
    check_stop()
    first_length = min(config.checkpoint_every, total)
    runners = {n: _Runner(s, carries[n], first_length) for n, s in setups.items()}
    histories = {n: _empty_history(r.metric_shapes, total) for n, r in runners.items()}
    first_best = {
        n: np.full(KEY_POSES_SHAPE, np.nan, np.asarray(c.state.best_key_poses).dtype)
        for n, c in carries.items()
    }
    generation, resume_info, checkpointer = 0, None, None
    if out_dir is not None:
        directory = Path(out_dir) / CHECKPOINT_SUBDIR
        if resume:
            generation, carries, histories, first_best, timings, resume_info = _restore(
                directory, config, setups, carries, histories, first_best
            )
            for name, (compile_s, run_s) in timings.items():
                runners[name].compile_time_s, runners[name].run_time_s = compile_s, run_s
            for note in resume_info["damaged"]:
                print(
                    f"warning: checkpoint {note['step']} is damaged ({note['reason']}); "
                    f"moved to {note['moved_to']}",
                    file=sys.stderr,
                )
            if progress or resume_info["damaged"]:
                print(f"resuming from checkpoint {generation}", file=sys.stderr, flush=True)
        checkpointer = _Checkpointer(directory, config.checkpoint_seconds, async_checkpoints)
    lengths = chunk_lengths(generation, total, config.checkpoint_every)
    if progress:
        print(
            f"compiling {' and '.join(STRATEGY_NAMES[n] for n in setups)} "
            f"({lengths[0] if lengths else 0} generations per chunk) and the gait report ...",
            file=sys.stderr,
            flush=True,
        )
    for name, runner in runners.items():
        if lengths:
            runner.compile(lengths[0], carries[name])
        check_stop()
    # Compile the full report now, not after the bar (same shapes as the best gait's).
    t0 = time.perf_counter()
    middle = ((problem.lower + problem.upper) / 2).astype(first_best[config.strategy].dtype)
    jax.block_until_ready(problem.evaluate(middle))
    report_compile_time_s = time.perf_counter() - t0
    check_stop()
    numbers = numerics(setups)
    bar = _progress_bar(config, generation) if progress else None
    try:
        for i, num in enumerate(lengths):
            for name, runner in runners.items():
                check_stop()
                carries[name], metrics, best_key_poses = runner.run(carries[name], num)
                for k, v in metrics.items():
                    histories[name][k][generation : generation + num] = v
                if generation == 0:
                    first_best[name] = best_key_poses[0]
            generation += num
            if checkpointer is not None and checkpointer.due(final=i == len(lengths) - 1):
                meta = _checkpoint_meta(generation, config, carries, runners, numbers)
                tree = _checkpoint_tree(carries, histories, first_best)
                checkpointer.save(generation, tree, meta)
            if bar is not None:
                best = ", ".join(
                    f"{n} {histories[n]['best_cost'][generation - 1]:.6g}" for n in runners
                )
                bar.set_postfix_str(f"best {best}")
                bar.update(num)
        if checkpointer is not None:
            checkpointer.finish()
        check_stop()
    finally:
        if bar is not None:
            bar.close()
        if checkpointer is not None:
            checkpointer.close()
    outcomes = {}
    for name, setup in setups.items():
        state = carries[name].state
        best = np.asarray(state.best_key_poses)
        outcomes[name] = RunOutcome(
            name=name,
            history=histories[name],
            best_key_poses=best,
            best_cost=float(np.asarray(state.best_cost)),
            first_best_key_poses=first_best[name],
            report=_numpy_report(problem.evaluate(best)),
            first_report=_numpy_report(problem.evaluate(first_best[name])),
            evaluations=setup.strategy.population_size * total,
            compile_time_s=runners[name].compile_time_s,
            run_time_s=runners[name].run_time_s,
        )
    phases = {f"{STRATEGY_NAMES[n]} chunks": r.compile_time_s for n, r in runners.items()}
    phases["initial state"] = init_time_s
    phases["gait report"] = report_compile_time_s
    if config.refine_steps > 0:
        main = config.strategy
        outcomes[main] = _refined(
            outcomes[main], setups[main], carries[main].state, problem, config
        )
        phases["refinement (compile and run)"] = outcomes[main].refine["run_time_s"]
        phases["gradient/cost ratio (compile and measure)"] = outcomes[main].refine["ratio_time_s"]
    if config.polish_iterations > 0:
        main = config.strategy
        outcomes[main] = _polished(outcomes[main], problem, config)
        phases["polish (compile and solve)"] = outcomes[main].polish["time_s"]
    return ExperimentResult(
        config,
        problem,
        outcomes,
        None if resume_info is None else resume_info["generation"],
        0.0 if checkpointer is None else checkpointer.time_s,
        report_compile_time_s,
        compile_phases=phases,
        checkpoints_written=0 if checkpointer is None else checkpointer.saves,
        resume=resume_info,
    )


def _refined(
    run: RunOutcome, setup: RunSetup, state: Any, problem: GaitProblem, config: RunConfig
) -> RunOutcome:
    """The hybrid: gradient refinement of the best gait and the final elites.

    Starts: the best so far, plus the ``num_elites`` best of the final
    population for strategies that keep its levels (EDA_Q, UMDA).  The
    budget is counted in evaluation equivalents with the measured ratio of
    one value-and-gradient to one cost evaluation.
    """
    from edaq_jax.search import gradient

    strategy = setup.strategy
    starts = [np.asarray(run.best_key_poses)[None]]
    ranking = 0
    if hasattr(strategy, "num_levels") and hasattr(state, "levels"):
        population = gradient.final_population(strategy, state)
        costs = np.asarray(problem.population_cost(population))
        order = np.argsort(np.where(np.isfinite(costs), costs, np.inf), kind="stable")
        starts.append(np.asarray(population)[order[: strategy.num_elites]])
        ranking = len(costs)
    starts = jnp.asarray(np.concatenate(starts), dtype=jnp.asarray(run.best_key_poses).dtype)
    t0 = time.perf_counter()
    refined = gradient.refine(problem, starts, steps=config.refine_steps)
    jax.block_until_ready(refined.cost)
    refine_time_s = time.perf_counter() - t0
    costs = np.asarray(refined.cost)
    i = int(np.argmin(np.where(np.isfinite(costs), costs, np.inf)))
    t0 = time.perf_counter()
    ratio = gradient.gradient_cost_ratio(problem)
    ratio_time_s = time.perf_counter() - t0
    best = np.asarray(refined.key_poses[i])
    num_starts = int(starts.shape[0])
    step_equivalents = num_starts * ratio  # one value-and-gradient per start and step
    # The phase's own curve: best over every start so far, after each step, on an
    # axis of evaluation equivalents counted from the start of the run.
    step_best = np.minimum.accumulate(
        np.nanmin(np.asarray(refined.history["best_cost"], np.float64).reshape(num_starts, -1), 0)
    )
    info = {
        "steps": config.refine_steps,
        "num_starts": num_starts,
        "eda_best_cost": run.best_cost,
        "refined_best_cost": float(costs[i]),
        "gradient_cost_ratio": ratio,
        "ranking_evaluations": ranking,
        "evaluation_equivalents": (
            run.evaluations + ranking + config.refine_steps * step_equivalents
        ),
        "history": {
            "best_cost": np.minimum(step_best, run.best_cost),
            "evaluation_equivalents": run.evaluations
            + ranking
            + step_equivalents * np.arange(1, config.refine_steps + 1),
        },
        "run_time_s": refine_time_s,
        "ratio_time_s": ratio_time_s,
    }
    if not costs[i] < run.best_cost:
        return dataclasses.replace(run, refine=info)
    return dataclasses.replace(
        run,
        best_key_poses=best,
        best_cost=float(costs[i]),
        report=_numpy_report(problem.evaluate(best)),
        refine=info,
    )


def _polished(run: RunOutcome, problem: GaitProblem, config: RunConfig) -> RunOutcome:
    """The constrained polish (edaq_jax.search.polish) of the best gait so far.

    Its gait replaces the best when it passes the dense check and the best
    does not, or passes it at a lower cost; the cost is then the penalty
    cost of the problem like every best_cost (no penalty is left), so it may
    be above the infeasible gait's it replaces.
    """
    from edaq_jax.search import polish

    t0 = time.perf_counter()
    res = polish.polish(problem, run.best_key_poses, max_iterations=config.polish_iterations)
    elapsed = time.perf_counter() - t0
    start_dense = bool(run.report.dense_feasible)
    kp = jnp.asarray(res.key_poses, dtype=jnp.asarray(run.best_key_poses).dtype)
    report = _numpy_report(problem.evaluate(kp))
    cost = float(report.cost)
    accept = res.dense_feasible and (not start_dense or cost < run.best_cost)
    info = {
        "method": "SLSQP on the dense check's constraints (edaq_jax.search.polish)",
        "iterations": res.iterations,
        "max_iterations": config.polish_iterations,
        "converged": res.converged,
        "message": res.message,
        "objective_start": res.start_objective,
        "objective": res.objective,
        "min_margin": res.min_margin,
        "backoff": polish.DEFAULT_BACKOFF,
        "dense_feasible_start": start_dense,
        "dense_feasible": res.dense_feasible,
        "cost_start": run.best_cost,
        "cost": cost,
        "accepted": accept,
        "evaluations": res.evaluations,
        "solve_time_s": res.seconds,
        "time_s": elapsed,
    }
    if not accept:
        return dataclasses.replace(run, polish=info)
    return dataclasses.replace(
        run, best_key_poses=np.asarray(kp), best_cost=cost, report=report, polish=info
    )


def _empty_history(shapes: Mapping[str, Any], total: int) -> dict[str, np.ndarray]:
    """(total,) arrays per metric: NaN (or 0 for non-float metrics) until run."""
    out = {}
    for name, shape in shapes.items():
        dtype = np.dtype(shape.dtype)
        fill = np.nan if np.issubdtype(dtype, np.floating) else 0
        out[name] = np.full((total,), fill, dtype)
    return out


def _numpy_report(report: GaitReport) -> GaitReport:
    return jax.tree.map(np.asarray, report)


def _progress_bar(config: RunConfig, start: int) -> Any:
    from tqdm import tqdm

    names = " + ".join(
        STRATEGY_NAMES[n] for n in [config.strategy] + ([COMPARE_STRATEGY] * config.compare)
    )
    return tqdm(
        total=config.generations,
        initial=start,
        unit="gen",
        desc=names,
        file=sys.stderr,
        dynamic_ncols=True,
    )


def _checkpoint_meta(generation, config, carries, runners, numbers) -> dict[str, Any]:
    return {
        "format": CHECKPOINT_FORMAT,
        "generation": generation,
        "config": config.to_dict(),
        "key_impl": str(jax.random.key_impl(next(iter(carries.values())).key)),
        "timings": {n: [r.compile_time_s, r.run_time_s] for n, r in runners.items()},
        "edaq_jax": _version("edaq_jax"),
        "numerics": numbers,
    }


# A checkpoint write is not interrupted: a signal's exception waits for its end.
_signals_deferred = _cli.stop_deferred
# For the CLI's SIGINT and SIGTERM handlers: the exception is raised at the run's
# next safe point (``_cli.check_stop``: after each compile, between chunks,
# after a checkpoint write, before the outputs), never in the middle of a
# statement, where it could land in a gc or compiler callback.
raise_or_defer = _cli.request_stop
check_stop = _cli.check_stop


class _Checkpointer:
    """Writes checkpoints at most every ``interval_s`` seconds and seals each one.

    A step is sealed (its integrity record written) once orbax has finalised
    it: at once for a synchronous save, or when the background write is
    joined (before the next save and in ``finish``) for an asynchronous one.
    """

    def __init__(self, directory: Path, interval_s: float, async_save: bool) -> None:
        self.directory = directory
        self.interval_s = interval_s
        self.async_save = async_save
        self.manager = _manager(directory, async_save=async_save)
        self.pending: int | None = None
        self.last = time.perf_counter()
        self.time_s = 0.0  # seconds the run waited for checkpoint writes
        self.saves = 0

    def due(self, *, final: bool) -> bool:
        return final or time.perf_counter() - self.last >= self.interval_s

    def save(self, generation: int, tree: Any, meta: Mapping[str, Any]) -> None:
        with _signals_deferred():
            self._save(generation, tree, meta)

    def _save(self, generation: int, tree: Any, meta: Mapping[str, Any]) -> None:
        import orbax.checkpoint as ocp

        t0 = time.perf_counter()
        self._join()
        record_written(self.directory.parent, f"{CHECKPOINT_SUBDIR}/{generation}")
        # Copies: the history arrays are filled in place by later chunks while
        # an asynchronous write may still be reading them.
        tree = jax.tree.map(lambda x: np.array(x) if isinstance(x, np.ndarray) else x, tree)
        self.manager.save(
            generation,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(dict(meta))
            ),
            force=True,
        )
        self.pending = generation
        if not self.async_save:
            self._join()
        self.saves += 1
        self.last = time.perf_counter()
        self.time_s += self.last - t0

    def finish(self) -> None:
        """Join a write in progress and seal its step (timed)."""
        t0 = time.perf_counter()
        with _signals_deferred():
            self._join()
        self.time_s += time.perf_counter() - t0

    def _join(self) -> None:
        if self.pending is not None:
            self.manager.wait_until_finished()
            _seal(self.directory / str(self.pending), self.pending)
            self.pending = None

    def close(self) -> None:
        with _signals_deferred():
            self.manager.close()


def _restore(directory, config, setups, carries, histories, first_best):
    """The newest intact checkpoint; damaged newer steps are moved aside, never deleted.

    Returns (generation, carries, histories, first_best, timings, info), info
    being ``{"generation": g, "step_used": g, "damaged": [{"step", "reason",
    "moved_to"}, ...]}``.
    """
    import orbax.checkpoint as ocp

    target = _abstract(_checkpoint_tree(carries, histories, first_best))
    impl = str(jax.random.key_impl(next(iter(carries.values())).key))
    damaged = []
    for step_ in reversed(_complete_steps(directory)):
        reason = checkpoint_damage(directory / str(step_), step_)
        if reason is None:
            manager = _manager(directory, create=False)
            try:
                restored = manager.restore(
                    step_,
                    args=ocp.args.Composite(
                        state=ocp.args.StandardRestore(target), meta=ocp.args.JsonRestore()
                    ),
                )
            except Exception as exc:  # noqa: BLE001 - intact bytes orbax cannot read
                reason = f"unreadable by orbax ({type(exc).__name__})"
            finally:
                manager.close()
        if reason is not None:
            moved = _move_aside(directory, step_, reason)
            damaged.append({"step": step_, "reason": reason, "moved_to": str(moved)})
            continue
        meta = restored["meta"]
        stored = RunConfig.from_dict(meta["config"])
        if (
            stored.replace(checkpoint_seconds=config.checkpoint_seconds) != config
            or meta.get("key_impl") != impl
        ):
            raise ConfigError(
                "resume",
                str(directory.parent),
                "a checkpoint of this configuration and PRNG implementation",
                reason=f"checkpoint {step_} differs",
            )
        _check_numerics(meta.get("numerics"), numerics(setups), directory.parent, step_)
        tree = restored["state"]
        new_carries = {}
        for name, carry in carries.items():
            leaves = jax.tree.map(jnp.asarray, tree[name]["state"])
            key = jax.random.wrap_key_data(
                jnp.asarray(tree[name]["key_data"]), impl=jax.random.key_impl(carry.key)
            )
            new_carries[name] = RunCarry(state=leaves, key=key)
        hist = {n: {k: np.array(v) for k, v in tree[n]["history"].items()} for n in carries}
        fb = {n: np.array(tree[n]["first_best_key_poses"]) for n in carries}
        timings = {n: tuple(v) for n, v in meta.get("timings", {}).items()}
        generation = int(meta["generation"])
        info = {"generation": generation, "step_used": step_, "damaged": damaged}
        return generation, new_carries, hist, fb, timings, info
    raise ConfigError(
        "resume",
        str(directory.parent),
        "a folder with an intact checkpoint",
        reason="no intact checkpoint; "
        + ("; ".join(f"step {d['step']}: {d['reason']}" for d in damaged) or "none found")
        + (f" (moved to {directory.parent / DAMAGED_SUBDIR})" if damaged else ""),
    )


# Outputs ------------------------------------------------------------------


def _version(package: str) -> str:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def git_commit(path: str | os.PathLike | None = None) -> str | None:
    """The commit of the git checkout holding ``path`` (default: this package), with
    ``-dirty`` when tracked files differ from it; None outside a git checkout."""
    import subprocess

    where = Path(path) if path is not None else Path(__file__).resolve().parent
    try:
        head = subprocess.run(
            ["git", "-C", str(where), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(where), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("-dirty" if dirty else "") if head else None


def _fields(obj: Any) -> dict[str, Any]:
    return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}


def _run_json(run: RunOutcome, settings: Mapping[str, Any]) -> dict[str, Any]:
    out = _run_json_all(run, settings)
    out["finite_evaluation"] = run.found
    if not run.first_found:
        # The first generation's "best" would be the never-sampled placeholder.
        out["first_generation"] = {k: None for k in out["first_generation"]}
        out["first_generation"]["note"] = f"{NO_FINITE} in the first generation"
    if not run.found:
        # No gait was ever evaluated finite: no best gait, no report of one.
        samples = run.evaluations
        keep = ("strategy", "history", "key_pose_joint_names", "first_generation", "evaluations")
        keep += ("evaluation_equivalents", "refine", "polish", "compile_time_s", "run_time_s")
        keep += ("finite_evaluation", *settings)
        out = {k: (v if k in keep else None) for k, v in out.items()}
        out["note"] = (
            f"{NO_FINITE}: none of the {samples} samples had a finite cost, so there is no "
            f"best gait; best_cost, best_key_poses_* and the gait's report are null and "
            f"{', '.join(BEST_GAIT_FILES)} are not written"
        )
    return out


def _run_json_all(run: RunOutcome, settings: Mapping[str, Any]) -> dict[str, Any]:
    r = run.report
    return {
        "strategy": run.name,
        **settings,
        "best_cost": run.best_cost,
        # Every metric tell returned, under tell's own names (as in the sweep's history.npz).
        "history": dict(run.history),
        "key_pose_joint_names": list(JOINT_NAMES),
        "best_key_poses_rad": run.best_key_poses,
        "best_key_poses_deg": np.degrees(run.best_key_poses.astype(np.float64)),
        "feasible": bool(r.feasible),
        "constraints": {
            name: {
                "max_violation": float(r.max_violation[name]),
                "satisfied": bool(r.satisfied[name]),
            }
            for name in CONSTRAINTS
        },
        "zmp_margin_min_m": float(np.min(r.zmp_margin_m)),
        "dense_check": dense_summary(r),
        "peak_torque_nm": float(np.max(np.abs(r.tau))),
        "impact_energy_loss_j": float(r.impact_energy_loss_j),
        "cost_terms": {
            "zmp": float(r.zmp_term),
            "torque": float(r.torque_term),
            "impact": float(r.impact_term),
            "penalties": {k: float(v) for k, v in r.penalty_terms.items()},
        },
        "first_generation": {
            "best_cost": float(run.first_report.cost),
            "best_key_poses_rad": run.first_best_key_poses,
            "feasible": bool(run.first_report.feasible),
            "peak_torque_nm": float(np.max(np.abs(run.first_report.tau))),
        },
        # Cost evaluations of the strategy's generations; with --refine-steps the
        # refinement's value-and-gradient calls come on top, counted in
        # evaluation equivalents (refine.gradient_cost_ratio each).
        "evaluations": run.evaluations,
        "evaluation_equivalents": (
            run.evaluations if run.refine is None else run.refine["evaluation_equivalents"]
        ),
        "refine": run.refine,
        "polish": run.polish,
        "compile_time_s": run.compile_time_s,
        "run_time_s": run.run_time_s,
    }


def result_json(result: ExperimentResult) -> dict[str, Any]:
    """The content of result.json (JSON-ready: lists, floats, None for non-finite)."""
    c, p = result.config, result.problem
    settings = {name: strategy_settings(*build_strategy(name, p, c)) for name in result.runs}
    out = {
        "config": c.to_dict(),
        "commit": git_commit(),
        "created_utc": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "seed": c.seed,
        "generations": c.generations,
        "population_size": c.population_size,
        **_run_json(result.main, settings[c.strategy]),
        "model": _fields(p.model),
        "gait": _fields(p.gait),
        "weights": _fields(p.weights),
        "resumed_from_generation": result.resumed_from,
        "checkpoint_time_s": result.checkpoint_time_s,
        "checkpoints_written": result.checkpoints_written,
        "report_compile_time_s": result.report_compile_time_s,
        "compile_phases_s": dict(result.compile_phases),
        "compile_cache": jax.config.jax_compilation_cache_dir
        if jax.config.jax_enable_compilation_cache
        else None,
        "resume": result.resume,
        "versions": {
            "edaq_jax": __version__,
            "jax": jax.__version__,
            "jaxlib": _version("jaxlib"),
            "numpy": np.__version__,
            "orbax-checkpoint": _version("orbax-checkpoint"),
            "python": sys.version.split()[0],
        },
    }
    compare = [r for n, r in result.runs.items() if n != c.strategy]
    if compare:
        out["compare"] = _run_json(compare[0], settings[compare[0].name])
    from edaq_jax.io.export import to_strict_json

    return to_strict_json(out)


def write_outputs(out_dir: str | os.PathLike, result: ExperimentResult) -> dict[str, Path]:
    """Write the figures, gait.xml, trajectory.csv and, last, result.json.

    Every writer of ``edaq_jax.io.export`` and ``edaq_jax.io.figures`` writes to a
    temporary file and renames it, so no file is ever half-written; a
    result.json present means every other output is complete.

    Returns:
      name -> path of every file written.
    """
    from edaq_jax.io import export, figures

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    main, problem, config = result.main, result.problem, result.config
    paths = {name: out / name for name in OUTPUT_FILES}
    if not main.found:
        # No gait had a finite cost: drawing or exporting the placeholder would
        # present a gait that was never found. An earlier run's copies go.
        recorded = set(read_manifest(out))
        for name in BEST_GAIT_FILES:
            if name in recorded:
                with contextlib.suppress(FileNotFoundError):
                    paths[name].unlink()
            del paths[name]
    record_written(out, *paths)
    title = f"{STRATEGY_NAMES[main.name]}: best gait of {config.generations} generations"
    if main.found:
        figures.plot_zmp(main.report, paths["zmp.png"], title=title)
        figures.plot_torques(
            main.first_report if main.first_found else None,
            main.report,
            paths["torques.png"],
            float(problem.model.torque_limit_nm),
        )
    histories = {STRATEGY_NAMES[n]: r.history for n, r in result.runs.items()}
    refinement = {
        STRATEGY_NAMES[n]: (
            # evaluation equivalents in generations of this run's population
            r.refine["history"]["evaluation_equivalents"] * config.generations / r.evaluations,
            r.refine["history"]["best_cost"],
        )
        for n, r in result.runs.items()
        if r.refine is not None and config.refine_steps > 0
    }
    figures.plot_convergence(histories, paths["convergence.png"], refinement=refinement)
    if main.found:
        figures.plot_gait(main.report, problem.model, paths["gait.png"])
        export.write_replay_mjcf(
            paths["gait.xml"], problem.model, main.best_key_poses, problem.gait
        )
        times_s, table = export.servo_trajectory(main.best_key_poses, problem.gait, config.servo_hz)
        export.write_trajectory_csv(paths["trajectory.csv"], times_s, table)
    export.write_json_atomic(paths[RESULT_FILE], result_json(result))
    return paths


def execute(plan: RunPlan) -> ExperimentResult:
    """Carry out a validated plan: create the folder, run, write every output.

    With ``plan.overwrite`` an earlier run's result.json goes first (and, for
    a fresh run, its checkpoints), so a crash cannot leave old results beside
    new checkpoints.
    """
    out = plan.out_dir
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        return _execute_locked(plan, out)
    except KeyboardInterrupt:
        if created and latest_checkpoint(out) is None:
            _remove_empty_run(out)
        raise


def _remove_empty_run(out: Path) -> None:
    """Undo the folder of a run stopped before its first checkpoint: what it
    recorded writing (orbax's temporary step folders), then the folders if empty."""
    remove_recorded(out, checkpoints=True)
    with contextlib.suppress(FileNotFoundError):
        (out / MANIFEST_FILE).unlink()
    for folder in (out / CHECKPOINT_SUBDIR, out):
        with contextlib.suppress(OSError):
            folder.rmdir()  # only if empty: nothing of anyone else's goes


def _execute_locked(plan: RunPlan, out: Path) -> ExperimentResult:
    with lock_out_dir(out):
        if plan.overwrite:
            # Only what earlier runs recorded writing (MANIFEST_FILE); for a resume,
            # the outputs but not the checkpoints it continues from.
            removed = remove_recorded(out, checkpoints=not plan.resume)
            if removed:
                print(
                    f"--overwrite removed from {out}: {', '.join(removed)}",
                    file=sys.stderr,
                    flush=True,
                )
        result = run_experiment(plan.config, out, resume=plan.resume, progress=not plan.quiet)
        check_stop()
        write_outputs(out, result)
    return result


LOCK_FILE = ".edaq_jax.lock"


def _lock_holder(fd: int) -> str:
    with contextlib.suppress(OSError, ValueError):
        return f"PID {int(os.pread(fd, 32, 0).decode().strip())}"
    return "another process"


def _locked_error(out_dir: Path, fd: int, field: str) -> ConfigError:
    return ConfigError(
        field,
        str(out_dir),
        "a folder no other run is using (wait for it to end, or choose another --out)",
        reason=f"locked by {_lock_holder(fd)}, which is running: {out_dir / LOCK_FILE}",
    )


def check_unlocked(out_dir: str | os.PathLike, field: str = "out") -> None:
    """``ConfigError`` if a running process holds ``out_dir``'s lock; writes nothing."""
    try:
        import fcntl
    except ImportError:  # no advisory locks on this platform
        return
    try:
        fd = os.open(Path(out_dir) / LOCK_FILE, os.O_RDONLY)
    except OSError:
        return  # no lock file: nobody holds it
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            raise _locked_error(Path(out_dir), fd, field) from None
        fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


@contextlib.contextmanager
def lock_out_dir(out_dir: str | os.PathLike, field: str = "out"):
    """Hold an exclusive lock on an output folder for the duration of the block.

    The lock is an advisory ``flock`` on ``<out>/.edaq_jax.lock``, which holds
    the owner's PID; the kernel releases it when the owner dies, so the lock
    file of a killed run is stale and simply taken over. A second run on the
    folder gets a ``ConfigError`` at once. The file is removed at the end.
    """
    try:
        import fcntl
    except ImportError:  # no advisory locks on this platform
        yield None
        return
    path = Path(out_dir) / LOCK_FILE
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            error = _locked_error(Path(out_dir), fd, field)
            os.close(fd)
            raise error from None
        try:  # the holder before us may have removed the file: lock the one in place
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield path
    finally:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
        os.close(fd)


def format_summary(result: ExperimentResult) -> str:
    """The closing table: one column per strategy run."""
    runs = list(result.runs.values())
    rows: list[tuple[str, list[str]]] = []

    def row(label: str, values: list[Any], fmt: str = "{:.6g}") -> None:
        rows.append((label, [v if isinstance(v, str) else fmt.format(v) for v in values]))

    def gait_row(label: str, values: list[Any], fmt: str = "{:.6g}") -> None:
        """A row about the best gait: "-" for a run that found none."""
        row(label, [v if r.found else "-" for v, r in zip(values, runs, strict=True)], fmt)

    refined = any(r.refine is not None for r in runs)
    if refined:
        # The strategy's own result first, then the refinement as its own phase,
        # so a refined run is never compared with an unrefined one on one row.
        row(
            "best cost, generations",
            [r.best_cost if r.refine is None else r.refine["eda_best_cost"] for r in runs],
        )
        row(
            "best cost, after refinement",
            ["-" if r.refine is None else r.refine["refined_best_cost"] for r in runs],
        )
        row(
            "refinement",
            [
                "-"
                if r.refine is None
                else f"{r.refine['steps']} steps x {r.refine['num_starts']} starts"
                for r in runs
            ],
        )
    if any(r.polish is not None for r in runs):
        row(
            "polish (SLSQP, dense constraints)",
            [
                "-"
                if r.polish is None
                else f"{r.polish['iterations']} iterations, "
                + ("accepted" if r.polish["accepted"] else "not accepted")
                for r in runs
            ],
        )
        row(
            "best cost, after polish",
            ["-" if r.polish is None else r.polish["cost"] for r in runs],
        )
    row(
        "best cost" + (" (of the whole run)" if refined else ""),
        [r.best_cost if r.found else NO_FINITE for r in runs],
    )
    row(
        "first generation best",
        [float(r.first_report.cost) if r.first_found else NO_FINITE for r in runs],
    )
    gait_row("feasible", ["yes" if bool(r.report.feasible) else "no" for r in runs])
    for name in CONSTRAINTS:
        gait_row(
            f"{name} max violation",
            [
                f"{float(r.report.max_violation[name]):.3g}"
                + ("" if bool(r.report.satisfied[name]) else " !")
                for r in runs
            ],
        )
    gait_row("ZMP margin min (m)", [float(np.min(r.report.zmp_margin_m)) for r in runs], "{:.4g}")
    dense = [dense_summary(r.report) for r in runs]
    gait_row(
        f"feasible, dense ({dense[0]['check_points_per_step']}/step)",
        ["yes" if d["feasible"] else "no" for d in dense],
    )
    gait_row(
        "dense: violated",
        [
            " ".join(k for k, v in d["constraints"].items() if not v["satisfied"]) or "-"
            for d in dense
        ],
    )
    for key in ("zmp_margin_min", "foot_height_min", "front_sole_lift", "front_sole_slide"):
        gait_row(f"dense: {key.replace('_', ' ')} (m)", [d[f"{key}_m"] for d in dense], "{:.4g}")
    gait_row("peak torque (N m)", [float(np.max(np.abs(r.report.tau))) for r in runs], "{:.4g}")
    gait_row(
        "impact energy loss (J)", [float(r.report.impact_energy_loss_j) for r in runs], "{:.4g}"
    )
    row("evaluations" + (", generations" if refined else ""), [r.evaluations for r in runs], "{:d}")
    if refined:
        row(
            "evaluation equivalents, total",
            [
                r.evaluations if r.refine is None else r.refine["evaluation_equivalents"]
                for r in runs
            ],
            "{:,.0f}",
        )
    row("compile time (s)", [r.compile_time_s for r in runs], "{:.2f}")
    row("run time (s)", [r.run_time_s for r in runs], "{:.3f}")
    header = ("", [STRATEGY_NAMES[r.name] for r in runs])
    width = max(len(label) for label, _ in rows)
    cols = [max(len(header[1][i]), *(len(vals[i]) for _, vals in rows)) for i in range(len(runs))]
    lines = []
    for label, vals in [header, *rows]:
        cells = "  ".join(v.rjust(w) for v, w in zip(vals, cols, strict=True))
        lines.append(f"{label.ljust(width)}  {cells}")
    c = result.config
    variant = f", EDA_Q reading {c.edaq_variant}" if c.strategy == "edaq" else ""
    lines.append(
        f"(preset {c.preset}: {c.generations} generations x {c.population_size} samples"
        f"{variant}, seed {c.seed}; '!' marks a violated constraint)"
    )
    for r in runs:
        if not r.found:
            lines.append(
                f"{STRATEGY_NAMES[r.name]}: {NO_FINITE} in {r.evaluations} samples: no best "
                "gait (its rows are '-'; no gait figures, gait.xml or trajectory.csv)"
            )
    phases = ", ".join(f"{k} {v:.2f} s" for k, v in result.compile_phases.items())
    if phases:
        lines.append(f"compile: {phases} (cache: {_cache_text()})")
    lines.append(
        f"checkpoints: {result.checkpoints_written} written, "
        f"{result.checkpoint_time_s:.2f} s waited for"
    )
    return "\n".join(lines)


def _cache_text() -> str:
    folder = jax.config.jax_compilation_cache_dir
    return folder if folder and jax.config.jax_enable_compilation_cache else "off"


# Errors of the file system ------------------------------------------------


def os_error_of(exc: BaseException) -> OSError | None:
    """The ``OSError`` behind ``exc`` (itself, or in its cause/context chain), or None.

    Orbax and the figure writers re-raise a failed write as their own
    exception types; the disk's reason is found in the chain.
    """
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, OSError):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


def os_error_line(err: OSError, out_dir: str | os.PathLike | None) -> str:
    """One line for a failed write or read: the path, the cause, what was kept.

    E.g. ``cannot write runs/x/checkpoints/40/...: No space left on device
    (ENOSPC); the checkpoint of generation 20 is intact: free space and
    continue with --resume runs/x``.
    """
    name = errno.errorcode.get(err.errno, "") if err.errno else ""
    path = err.filename if err.filename is not None else out_dir
    cause = err.strerror or str(err) or type(err).__name__
    text = f"cannot write {path}: {cause}" + (f" ({name})" if name else "")
    if out_dir is not None:
        step = _newest_intact(Path(out_dir))
        if step is not None:
            text += (
                f"; the checkpoint of generation {step} is intact: fix the cause and continue "
                f"with --resume {out_dir}"
            )
        else:
            text += "; no checkpoint was completed: fix the cause and run again"
    return " ".join(text.split())


def _newest_intact(out_dir: Path) -> int | None:
    directory = out_dir / CHECKPOINT_SUBDIR
    try:
        for step_ in reversed(_complete_steps(directory)):
            if checkpoint_damage(directory / str(step_), step_) is None:
                return step_
    except OSError:
        return None
    return None
