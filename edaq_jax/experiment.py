"""Deprecated: ``edaq_jax.experiment`` was split by concern (issue 17); use the new modules.

The old names still import from here for one release, with a
``DeprecationWarning``. Where each went (docs/architecture.md)::

  ASYNC_CHECKPOINTS      edaq_jax.search.checkpointed
  BEST_GAIT_FILES        edaq_jax.io.results
  CHECKPOINTS_KEPT       edaq_jax.io.checkpoints
  CHECKPOINT_FORMAT      edaq_jax.io.checkpoints
  CHECKPOINT_SUBDIR      edaq_jax.io.rundir
  COMPARE_STRATEGY       edaq_jax.io.run_settings
  CONFIG_KEYS            edaq_jax.io.run_settings
  ConfigError            edaq_jax.io.config
  DAMAGED_SUBDIR         edaq_jax.io.checkpoints
  DEFAULT_PRESET         edaq_jax.io.run_settings
  ExperimentResult       edaq_jax.io.results
  INTEGRITY_FILE         edaq_jax.io.checkpoints
  LOCK_FILE              edaq_jax.io.rundir
  MANIFEST_FILE          edaq_jax.io.rundir
  MAX_SEED               edaq_jax.io.run_settings
  MAX_TRAJECTORY_ROWS    edaq_jax.search.preflight
  NO_FINITE              edaq_jax.io.results
  OUTPUT_FILES           edaq_jax.io.results
  PRESETS                edaq_jax.io.run_settings
  RESULT_FILE            edaq_jax.io.results
  ROBOT_TABLES           edaq_jax.io.run_settings
  RunConfig              edaq_jax.io.run_settings
  RunOutcome             edaq_jax.io.results
  RunPlan                edaq_jax.search.preflight
  RunSetup               edaq_jax.search.strategy_setup
  STRATEGIES             edaq_jax.io.run_settings
  STRATEGY_NAMES         edaq_jax.io.run_settings
  STRATEGY_SETTINGS      edaq_jax.search.strategy_setup
  SizeEstimate           edaq_jax.search.preflight
  WALKING_VARIANT        edaq_jax.io.run_settings
  build_problem          edaq_jax.io.run_settings
  build_runs             edaq_jax.search.strategy_setup
  build_strategy         edaq_jax.search.strategy_setup
  check_out_path         edaq_jax.io.rundir
  check_run_size         edaq_jax.search.preflight
  check_settings_used    edaq_jax.search.strategy_setup
  check_stop             edaq_jax.io.stop
  check_unlocked         edaq_jax.io.rundir
  checkpoint_damage      edaq_jax.io.checkpoints
  chunk_lengths          edaq_jax.search.checkpointed
  default_out_dir        edaq_jax.io.rundir
  estimate_run_size      edaq_jax.search.preflight
  execute                edaq_jax.search.checkpointed
  format_summary         edaq_jax.cli.summary
  git_commit             edaq_jax.io.results
  latest_checkpoint      edaq_jax.io.checkpoints
  load_config_file       edaq_jax.io.run_settings
  load_model_file        edaq_jax.io.run_settings
  load_run_config        edaq_jax.io.run_settings
  lock_out_dir           edaq_jax.io.rundir
  numerics               edaq_jax.io.checkpoints
  os_error_line          edaq_jax.cli.common
  os_error_of            edaq_jax.cli.common
  prepare_run            edaq_jax.search.preflight
  preset_config          edaq_jax.io.run_settings
  raise_or_defer         edaq_jax.io.stop.request_stop
  read_manifest          edaq_jax.io.rundir
  record_written         edaq_jax.io.rundir
  remove_recorded        edaq_jax.io.rundir
  result_json            edaq_jax.io.results
  run_experiment         edaq_jax.search.checkpointed
  strategy_settings      edaq_jax.search.strategy_setup
  write_outputs          edaq_jax.io.results

Private helpers of the old module are not re-exported.
"""

# ruff: noqa: E402
from __future__ import annotations

import warnings

warnings.warn(
    "edaq_jax.experiment is split into edaq_jax.io.run_settings, search.strategy_setup, io.rundir, "
    "io.checkpoints, io.results, search.preflight, search.checkpointed and cli.summary; the old "
    "module is removed in the next release",
    DeprecationWarning,
    stacklevel=2,
)

from edaq_jax.cli.common import os_error_line, os_error_of
from edaq_jax.cli.summary import format_summary
from edaq_jax.io.checkpoints import (
    CHECKPOINT_FORMAT,
    CHECKPOINTS_KEPT,
    DAMAGED_SUBDIR,
    INTEGRITY_FILE,
    checkpoint_damage,
    latest_checkpoint,
    numerics,
)
from edaq_jax.io.config import ConfigError
from edaq_jax.io.results import (
    BEST_GAIT_FILES,
    NO_FINITE,
    OUTPUT_FILES,
    RESULT_FILE,
    ExperimentResult,
    RunOutcome,
    git_commit,
    result_json,
    write_outputs,
)
from edaq_jax.io.run_settings import (
    COMPARE_STRATEGY,
    CONFIG_KEYS,
    DEFAULT_PRESET,
    MAX_SEED,
    PRESETS,
    ROBOT_TABLES,
    STRATEGIES,
    STRATEGY_NAMES,
    WALKING_VARIANT,
    RunConfig,
    build_problem,
    load_config_file,
    load_model_file,
    load_run_config,
    preset_config,
)
from edaq_jax.io.rundir import (
    CHECKPOINT_SUBDIR,
    LOCK_FILE,
    MANIFEST_FILE,
    check_out_path,
    check_unlocked,
    default_out_dir,
    lock_out_dir,
    read_manifest,
    record_written,
    remove_recorded,
)
from edaq_jax.io.stop import check_stop
from edaq_jax.io.stop import request_stop as raise_or_defer
from edaq_jax.search.checkpointed import ASYNC_CHECKPOINTS, chunk_lengths, execute, run_experiment
from edaq_jax.search.preflight import (
    MAX_TRAJECTORY_ROWS,
    RunPlan,
    SizeEstimate,
    check_run_size,
    estimate_run_size,
    prepare_run,
)
from edaq_jax.search.strategy_setup import (
    STRATEGY_SETTINGS,
    RunSetup,
    build_runs,
    build_strategy,
    check_settings_used,
    strategy_settings,
)

__all__ = [
    "ASYNC_CHECKPOINTS",
    "BEST_GAIT_FILES",
    "CHECKPOINTS_KEPT",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_SUBDIR",
    "COMPARE_STRATEGY",
    "CONFIG_KEYS",
    "ConfigError",
    "DAMAGED_SUBDIR",
    "DEFAULT_PRESET",
    "ExperimentResult",
    "INTEGRITY_FILE",
    "LOCK_FILE",
    "MANIFEST_FILE",
    "MAX_SEED",
    "MAX_TRAJECTORY_ROWS",
    "NO_FINITE",
    "OUTPUT_FILES",
    "PRESETS",
    "RESULT_FILE",
    "ROBOT_TABLES",
    "RunConfig",
    "RunOutcome",
    "RunPlan",
    "RunSetup",
    "STRATEGIES",
    "STRATEGY_NAMES",
    "STRATEGY_SETTINGS",
    "SizeEstimate",
    "WALKING_VARIANT",
    "build_problem",
    "build_runs",
    "build_strategy",
    "check_out_path",
    "check_run_size",
    "check_settings_used",
    "check_stop",
    "check_unlocked",
    "checkpoint_damage",
    "chunk_lengths",
    "default_out_dir",
    "estimate_run_size",
    "execute",
    "format_summary",
    "git_commit",
    "latest_checkpoint",
    "load_config_file",
    "load_model_file",
    "load_run_config",
    "lock_out_dir",
    "numerics",
    "os_error_line",
    "os_error_of",
    "prepare_run",
    "preset_config",
    "raise_or_defer",
    "read_manifest",
    "record_written",
    "remove_recorded",
    "result_json",
    "run_experiment",
    "strategy_settings",
    "write_outputs",
]
