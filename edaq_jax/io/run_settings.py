"""A run's configuration: ``RunConfig``, its presets and checks, config and model files.

``load_run_config`` merges a preset < a ``--config`` file < the flags given;
``RunConfig`` checks every value (``ConfigError`` names the field, the value
and what is allowed); ``load_model_file`` reads a robot description and
``build_problem`` turns the config's robot into a ``GaitProblem``. Writes
nothing and runs nothing: ``edaq_jax.search.strategy_setup`` builds the
strategies, ``edaq_jax.search.preflight`` validates a whole invocation.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from edaq_jax.biped.cost import CostWeights
from edaq_jax.biped.gait import GaitSpec
from edaq_jax.biped.model import BipedModel
from edaq_jax.biped.problem import GaitProblem
from edaq_jax.io.config import (
    NO_VALUE,
    STRATEGIES,
    STRATEGY_NAMES,
    ConfigError,
    read_config_file,
    read_table,
)
from edaq_jax.strategies.base import CONSTRAINT_HANDLING
from edaq_jax.strategies.edaq import DEFAULT_VARIANT, READINGS

__all__ = [
    "COMPARE_STRATEGY",
    "CONFIG_KEYS",
    "DEFAULT_PRESET",
    "MAX_SEED",
    "PRESETS",
    "ROBOT_TABLES",
    "STRATEGIES",
    "STRATEGY_NAMES",
    "WALKING_PEER",
    "WALKING_PEER_WALKS",
    "WALKING_STRATEGY",
    "WALKING_VARIANT",
    "RunConfig",
    "build_problem",
    "load_config_file",
    "load_model_file",
    "load_run_config",
    "preset_config",
]

# EDA_Q's reading in the walking preset (the pre-registered comparison's winner).
WALKING_VARIANT = DEFAULT_VARIANT
# The walking preset's search: the best EDA_Q form of the pre-registered
# comparison (the lowest median best cost on the gait at 1024 x 200), the
# continuous EDA_Q (docs/results.md, "EDA_Q against CMA-ES").
WALKING_STRATEGY = "edaq_chain"
# What that comparison measured for the walking preset's search against the
# peer ahead of it (median best cost on the gait, 1024 x 200, 30 seeds): the
# run's summary says it and how to pick the peer.
WALKING_PEER = ("cmaes", "CMA-ES", 0.1132, 0.1261)
# On the walking preset itself (issue 28's pipeline question, docs/results.md
# "Every strategy on the 10 cm preset"): the seeds whose final gait walks 10
# steps open loop with the peer and with the preset's search, of those run.
WALKING_PEER_WALKS = (0, 10, 10)
# The walking preset's step: 10 cm, not the paper's 15 cm (Ds = 30 cm read as
# the stride). Its feasible set keeps room at an upright torso (depth +0.0094
# at 0.2 rad, where 15 cm has none), and its gaits walk by replay.json's
# definition, open loop and with the controller, where the 15 cm gait stays up
# but covers 0.76 of the distance and slides 6 cm (docs/walking.md, "The
# walking preset's step"). The gait library gives other speeds.
WALKING_STEP_LENGTH_M = 0.10


COMPARE_STRATEGY = "umda"

ROBOT_TABLES = ("model", "gait", "weights")

MAX_SEED = 2**32 - 1  # jax.random.key keeps 32 bits of the seed in float32 mode
# --refine-steps: each step is a value-and-gradient call on the refined gaits
# (about 5x a cost evaluation, docs/performance.md; ~1 ms at the paper's size
# on a CPU), and result.json keeps every step's cost and gradient norm per
# gait: 10^5 steps (1000x the walking preset's 100) are minutes to hours and a
# result.json of tens of MB; 10^12 used to fail in NumPy after the search.
MAX_REFINE_STEPS = 100_000
# --polish-iterations: SLSQP on 18 variables and the dense constraints, one
# compiled pass and a QP each; it stops at convergence in tens of iterations
# (the walking preset allows 200), so 10^4 is 50x that margin, about an hour.
MAX_POLISH_ITERATIONS = 10_000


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
        ``edaq_jax.strategies.edaq.READINGS`` (docs/edaq.md); the paper
        preset (these defaults) uses ``"literal"``, the paper's text as
        written; the walking preset, like the library, ``DEFAULT_VARIANT``.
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
    # the strategy and its hyperparameters (docs/edaq.md)
    strategy: str = "edaq"
    population_size: int = 16  # N
    num_elites: int = 4  # Nb
    num_levels: int = 20  # Nd, levels per joint angle
    alpha: float = 0.1  # learning rate, eq. (12)
    gamma: float = 0.1  # discount, eq. (12)
    w_f: float = 0.5  # reward weight of the ZMP error, eq. (15)
    w_g: float = 0.5  # reward weight of the torque, eq. (15)
    edaq_variant: str = "literal"
    constraint_handling: str = "penalty"
    regrid_every: int = 0
    # the run: its length, seed and checkpoints
    generations: int = 100
    seed: int = 0
    checkpoint_every: int = 10
    checkpoint_seconds: float = 5.0
    # after the search: the comparison run, the exported servo rate, refine and polish
    compare: bool = False
    servo_hz: float = 100.0
    refine_steps: int = 0
    polish_iterations: int = 0
    # the robot: a model file, or field overrides by table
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
RESULT_NEUTRAL = ("model", "checkpoint_seconds")

# Named starting points of a run; a flag or config key given explicitly wins
# over its preset's value. "paper" is the paper's experiment as its text reads:
# 16 x 100 and EDA_Q's "literal" reading of eq. (12)-(17), kept so that the
# paper's own run can be repeated (every output names the reading: result.json's
# settings.variant and label, the summary, the figure titles); "walking" (the
# CLI's default) searches with WALKING_STRATEGY, the EDA_Q form that won the
# pre-registered comparison (docs/results.md, "EDA_Q against CMA-ES"), and
# then refines and polishes (docs/walking.md); its edaq_variant is the
# library's default reading (DEFAULT_VARIANT, pooled), which `--strategy edaq`
# runs there, as the sweep, the notebooks and EDAQ.from_problem do.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "walking": {
        "strategy": WALKING_STRATEGY,
        "edaq_variant": WALKING_VARIANT,
        "population_size": 1024,
        "num_elites": 64,
        "generations": 200,
        "refine_steps": 100,
        "polish_iterations": 200,
        "robot": {"model": {}, "gait": {"step_length_m": WALKING_STEP_LENGTH_M}, "weights": {}},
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
    if not 0 <= c.refine_steps <= MAX_REFINE_STEPS:
        raise ConfigError(
            "refine_steps",
            c.refine_steps,
            f"an integer in [0, {MAX_REFINE_STEPS}] (0: no refinement; more would take "
            "hours and fill result.json with its per-step history)",
        )
    if not 0 <= c.polish_iterations <= MAX_POLISH_ITERATIONS:
        raise ConfigError(
            "polish_iterations",
            c.polish_iterations,
            f"an integer in [0, {MAX_POLISH_ITERATIONS}] (0: no polish; SLSQP converges in "
            "tens of iterations here)",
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


def load_config_file(path: str | os.PathLike) -> dict[str, Any]:
    """Read a ``--config`` file: keys are the flag names with underscores.

    ``model`` and ``out`` (paths) are taken relative to the config file's
    folder (``edaq_jax.io.config.read_config_file``, the reader every tool
    uses). Returns the keys as given; ``RunConfig`` checks the values.
    """
    return read_config_file(
        path, CONFIG_KEYS, path_keys=("model", "out"), bool_keys=("quiet",), field="config"
    )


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
    data = read_table(path, "model")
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
        return cached_problem(json.dumps(config.robot, sort_keys=True))
    except (ValueError, TypeError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise _robot_error(exc, config.robot) from None


@functools.lru_cache(maxsize=16)
def cached_problem(robot_json: str) -> GaitProblem:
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
        return ConfigError("model", NO_VALUE, "a consistent robot description", reason=str(exc))
    table, name, value, text = tables[m.group(1)], m.group(2), m.group(3), m.group(4)
    given = robot.get(table, {}).get(name, value)
    reason, sep, allowed = text.partition("; allowed: ")
    if not sep:
        reason, allowed = None, re.sub(r"^must (be )?", "", text)
    return ConfigError(f"{table}.{name}", NO_VALUE if given is None else given, allowed, reason)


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
