"""A run's invocation validated before anything is written: ``prepare_run``.

``prepare_run`` merges the flags, a ``--config`` file and (for ``--resume``)
the stored checkpoint's config, checks every value, the output folder (not
locked, no earlier result without ``--overwrite``), the size of the outputs
and the memory and disk the run needs (``estimate_run_size``, from array
shapes alone), and returns a ``RunPlan``; ``edaq_jax.search.checkpointed.execute``
carries it out.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NoReturn

import jax
import jax.numpy as jnp
import numpy as np

from edaq_jax.biped.problem import KEY_POSES_SHAPE, key_poses_shape
from edaq_jax.io.checkpoints import (
    CHECKPOINTS_KEPT,
    check_numerics,
    latest_checkpoint,
    numerics,
    stored_checkpoint,
    unrecorded_steps,
)
from edaq_jax.io.config import ConfigError
from edaq_jax.io.results import RESULT_FILE
from edaq_jax.io.run_settings import (
    COMPARE_STRATEGY,
    RESULT_NEUTRAL,
    RunConfig,
    build_problem,
    cached_problem,
    load_run_config,
)
from edaq_jax.io.rundir import (
    CHECKPOINT_SUBDIR,
    MANIFEST_FILE,
    check_out_path,
    check_unlocked,
    check_writable,
    default_out_dir,
)
from edaq_jax.search.strategy_setup import build_runs, check_settings_used

__all__ = [
    "MAX_TRAJECTORY_ROWS",
    "RunPlan",
    "SizeEstimate",
    "check_run_size",
    "estimate_run_size",
    "prepare_run",
]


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
        stored, meta, step_ = stored_checkpoint(out_dir)
        config, extras, _ = load_run_config(overrides, config_file, base=stored)
        if config.robot == stored.robot:
            config = config.replace(model=stored.model)
        for f in dataclasses.fields(RunConfig):
            given, was = getattr(config, f.name), getattr(stored, f.name)
            if f.name in RESULT_NEUTRAL or given == was:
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
        if "out" in extras and check_out_path(extras["out"]).resolve() != out_dir.resolve():
            raise ConfigError("out", extras["out"], f"omitted or the --resume folder ({out_dir})")
        check_numerics(meta.get("numerics"), numerics(build_runs(config)), out_dir, step_)
    else:
        config, extras, explicit = load_run_config(overrides, config_file)
        check_settings_used(config, explicit)
        # One rule for --out and a config file's out (an empty one is refused by both).
        given = extras.get("out")
        out_dir = default_out_dir() if given is None else check_out_path(given)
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
    if resume is None and overwrite and unrecorded_steps(out_dir):
        steps = ", ".join(map(str, unrecorded_steps(out_dir)))
        raise ConfigError(
            "overwrite",
            True,
            f"a folder whose checkpoints an earlier run recorded in {MANIFEST_FILE} (move "
            f"{out_dir / CHECKPOINT_SUBDIR} away yourself, or choose another --out)",
            reason=f"checkpoint steps {steps} were not recorded as written by a run, so "
            "--overwrite does not delete them",
        )
    check_writable(out_dir, "out")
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


def _state_bytes(
    name: str, n: int, nd: int, itemsize: int, shape: tuple[int, int] = KEY_POSES_SHAPE
) -> int:
    """Bytes of a strategy's search state (its leaves' shapes; tests check it).

    ``shape``: the gait's (K, 6) key poses (default the paper's (3, 6)).
    """
    nm, nq = shape
    v = nm * nq
    small = 3 * v * itemsize + 2 * itemsize + 4 + 8  # best gait, bounds, cost, violation, step, key
    if name == "edaq":
        tables = nq * nd + (nm - 1) * nq * nd * nd + v * nd  # Q_1, transfer tables, grid
        return tables * itemsize + n * v * 4 + small
    if name == "umda":
        return v * nd * itemsize + n * v * 4 + small
    if name == "gaussian":
        return small
    base = small - 2 * v * itemsize  # random search: best gait, cost, violation, step, key
    if name == "cmaes":  # mean, paths, eigenvalues; C and B; sigma; the unit samples
        return base + (4 * v + 2 * v * v + 1 + n * v) * itemsize
    if name == "edaq_chain":  # mean, paths; blocks and factors (2 Nm - 1 each); sigma; samples
        blocks = (2 * nm - 1) * nq * nq
        return base + (3 * v + 2 * blocks + 1 + n * v) * itemsize
    if name == "snes":  # mean, steps; the unit samples
        return base + (2 * v + n * v) * itemsize
    return base


@functools.lru_cache(maxsize=16)
def _report_bytes_per_sample(robot_json: str, itemsize: int) -> tuple[float, float]:
    """(intercept, slope) of one gait report's bytes against ``num_samples``.

    Measured with ``jax.eval_shape`` on this robot's gait at 20 and 40 samples
    (tracing the real size costs seconds per thousand samples); the report's
    arrays are per sample, so the size is affine in ``num_samples``.
    """
    del itemsize  # part of the cache key: the precision changes the report
    problem = cached_problem(robot_json)
    sizes = []
    for s in _PROXY_SAMPLES:
        gait = dataclasses.replace(
            problem.gait,
            num_samples=s,
            key_pose_samples=(0, 15, 17),
            apex_key_pose=-1,
            strike_key_pose=-1,
        )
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
    gait_bytes = math.prod(key_poses_shape(gait)) * isz
    report = intercept + slope * gait.num_samples + gait_bytes
    states = sum(_state_bytes(name, n, nd, isz, key_poses_shape(gait)) for name in names)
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
