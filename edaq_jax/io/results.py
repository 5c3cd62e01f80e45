"""What a run leaves: ``RunOutcome``, ``ExperimentResult``, result.json and the files.

``result_json`` is the content of result.json; ``write_outputs`` writes the
figures, gait.xml, trajectory.csv and, last, result.json into the run's
folder, each through the atomic writer and recorded in the folder's manifest
first (``edaq_jax.io.rundir``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import logging
import math
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from edaq_jax._version import __version__
from edaq_jax.biped.cost import CONSTRAINTS, GaitReport, constraint_summary, dense_summary
from edaq_jax.biped.model import JOINT_NAMES
from edaq_jax.biped.problem import GaitProblem
from edaq_jax.io.atomic import to_strict_json, write_json_atomic
from edaq_jax.io.checkpoints import package_version
from edaq_jax.io.config import strategy_label
from edaq_jax.io.run_settings import RunConfig
from edaq_jax.io.rundir import read_manifest, record_written

__all__ = [
    "BEST_GAIT_FILES",
    "COMMIT_FILE",
    "NO_FINITE",
    "OUTPUT_FILES",
    "RESULT_FILE",
    "ExperimentResult",
    "RunOutcome",
    "best_gait_name",
    "git_commit",
    "recorded_commit",
    "source_commit",
    "numpy_report",
    "result_json",
    "write_outputs",
]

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

logger = logging.getLogger(__name__)

# What result.json and the summary say for a run without a finite evaluation.
NO_FINITE = "no finite evaluation"

# Outputs that show or replay the best gait: not written without a finite evaluation.
BEST_GAIT_FILES = ("zmp.png", "torques.png", "gait.png", "gait.xml", "trajectory.csv")


@dataclasses.dataclass
class RunOutcome:
    """One strategy's finished run.

    Attributes:
      name: strategy key; history: dict of (G,) numpy arrays (the ``tell``
        metrics); best_key_poses: (K, 6) rad; best_cost: float;
      first_best_key_poses: (K, 6) rad, generation 1's best sample;
      report, first_report: ``GaitReport`` of the two;
      evaluations: population size x generations;
      compile_time_s, run_time_s: seconds compiling chunks and running them
        (summed over resumed sessions);
      settings: ``{"settings": ..., "parameters": ...}``, every setting the
        strategy ran with (``edaq_jax.search.strategy_setup.strategy_settings``),
        recorded in result.json.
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
    settings: dict[str, Any]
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
        aside (``edaq_jax.io.checkpoints.restore_newest``); None otherwise.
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


def numpy_report(report: GaitReport) -> GaitReport:
    return jax.tree.map(np.asarray, report)


#: Written into a wheel at build time by setup.py (never in a source tree).
COMMIT_FILE = "_commit.txt"


def recorded_commit(package: str | os.PathLike | None = None) -> str | None:
    """The commit an installed wheel was built from (``COMMIT_FILE`` in the package
    folder, default this package's), or None where none was recorded."""
    folder = Path(package) if package is not None else Path(__file__).resolve().parents[1]
    try:
        text = (folder / COMMIT_FILE).read_text().strip()
    except OSError:
        return None
    return text or None


def source_commit() -> str | None:
    """The commit of the code that runs: the one recorded in an installed wheel,
    else the git checkout's (a source tree or an editable install), else None."""
    return recorded_commit() or git_commit()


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


def best_gait_name(run: RunOutcome, generations: int) -> str:
    """Which gait a run's best is, in the words the figures and the summary use.

    ``"polished gait"`` when the polish's gait was accepted, ``"refined gait"``
    when the refinement lowered the search's best, else ``"best gait of G
    generations"`` (the search's own).
    """
    if run.polish is not None and run.polish["accepted"]:
        return "polished gait"
    if run.refine is not None and run.refine["refined_best_cost"] < run.refine["eda_best_cost"]:
        return "refined gait"
    return f"best gait of {generations} generations"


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
        keep = (
            "strategy",
            "label",
            "history",
            "key_pose_joint_names",
            "first_generation",
            "evaluations",
        )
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
        # The name the summary and the figures print: EDA_Q's reading named.
        "label": strategy_label(run.name, settings["settings"].get("variant")),
        **settings,
        "best_cost": run.best_cost,
        # Every metric tell returned, under tell's own names (as in the sweep's history.npz).
        "history": dict(run.history),
        "key_pose_joint_names": list(JOINT_NAMES),
        "best_key_poses_rad": run.best_key_poses,
        "best_key_poses_deg": np.degrees(run.best_key_poses.astype(np.float64)),
        "feasible": bool(r.feasible),
        "constraints": constraint_summary(r.max_violation, r.satisfied, CONSTRAINTS),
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
    out = {
        "config": c.to_dict(),
        "commit": source_commit(),
        "created_utc": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "seed": c.seed,
        "generations": c.generations,
        "population_size": c.population_size,
        **_run_json(result.main, result.main.settings),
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
            "jaxlib": package_version("jaxlib"),
            "numpy": np.__version__,
            "orbax-checkpoint": package_version("orbax-checkpoint"),
            "python": sys.version.split()[0],
        },
    }
    compare = [r for n, r in result.runs.items() if n != c.strategy]
    if compare:
        out["compare"] = _run_json(compare[0], compare[0].settings)
    return to_strict_json(out)


def _polish_x(run: RunOutcome, config: RunConfig) -> float:
    """Where the polish's point goes on convergence.png: after the last phase
    before it, its cost evaluations added, in generations of this run's population."""
    per_generation = run.evaluations / config.generations
    before = run.evaluations if run.refine is None else run.refine["evaluation_equivalents"]
    return (before + run.polish["evaluations"]) / per_generation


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
    # A line a figure: on a loaded machine each takes seconds (the tools show it).
    say = lambda name: logger.info("writing %s ...", name)  # noqa: E731
    labels = {n: strategy_label(n, config.edaq_variant) for n in result.runs}
    # Every figure names the gait it shows: the polished, the refined or the search's.
    gait = f"{best_gait_name(main, config.generations)} (cost {main.best_cost:.4g})"
    if main.found:
        say("zmp.png and torques.png")
        figures.plot_zmp(
            main.report, paths["zmp.png"], title=f"{labels[main.name]}: ZMP of the {gait}"
        )
        figures.plot_torques(
            main.first_report if main.first_found else None,
            main.report,
            paths["torques.png"],
            float(problem.model.torque_limit_nm),
            after=f"After learning: the {gait}",
        )
    histories = {labels[n]: r.history for n, r in result.runs.items()}
    refinement = {
        labels[n]: (
            # evaluation equivalents in generations of this run's population
            r.refine["history"]["evaluation_equivalents"] * config.generations / r.evaluations,
            r.refine["history"]["best_cost"],
        )
        for n, r in result.runs.items()
        if r.refine is not None and config.refine_steps > 0
    }
    polish = {
        labels[n]: (_polish_x(r, config), r.polish["cost"], r.polish["accepted"])
        for n, r in result.runs.items()
        if r.polish is not None
    }
    say("convergence.png")
    figures.plot_convergence(
        histories,
        paths["convergence.png"],
        refinement=refinement,
        polish=polish,
        best=(labels[main.name], gait) if main.found else None,
    )
    if main.found:
        say("gait.png, gait.xml, trajectory.csv and result.json")
        figures.plot_gait(
            main.report, problem.model, paths["gait.png"], title=f"{labels[main.name]}: {gait}"
        )
        export.write_replay_mjcf(
            paths["gait.xml"], problem.model, main.best_key_poses, problem.gait
        )
        times_s, table = export.servo_trajectory(
            main.best_key_poses, problem.gait, config.servo_hz, model=problem.model
        )
        export.write_trajectory_csv(paths["trajectory.csv"], times_s, table)
    write_json_atomic(paths[RESULT_FILE], result_json(result))
    return paths
