"""A gait library: the walking preset's gait at each step length, replayed, in one file.

For each step length s (default 0.10, 0.15, ..., 0.40 m) and its period T(s)
by the period rule, the walking preset's pipeline of ``python -m edaq_jax.run``
(search, gradient refinement, constrained polish) runs on a ``--model`` file
that sets ``step_length_m`` and ``period_s`` in its ``[gait]`` table over the
preset's robot (and over ``--model FILE``'s, if given), into
OUT/runs/step_<s>m/seed_<k>/; the best seed's gait (dense feasible first, then
the lowest cost) is replayed in MuJoCo with the balance controller and open
loop, and pushed forward and backward with the controller (the largest push
of the ladder survived, ``biped.simulate.largest_push``).  Writes into OUT:

- library.json: per gait the step length, period and speed, the key poses
  and their instants, the cost, the dense check and the smallest constraint
  margin of each constraint (scale units), the walks and the pushes;
- mjcf/step_<s>m.xml: the robot with the gait's key poses as named
  keyframes (``step_<s>m_lift_off``, ``_apex``, ``_heel_strike``);
- gait_library.png: cost, peak torque and largest push against speed;
- gait_library.md: the table (also printed).

Period rules (``--period-rule``): ``constant`` (the default) keeps the
preset's period at every step length, so the speed is s / T; ``walk-ratio``
keeps s x T at the preset's value (T = T0 s0 / s, the walk ratio of human
gait), so the speed grows as s^2.  A step longer than the legs can reach with
both feet at their footholds (2 (l3 + l4) plus the foothold tolerance each
side) is recorded as unreachable and not searched.  Full size
(docs/walking.md, "A gait library")::

    .venv/bin/python experiments/gait_library.py --out runs/gait_library

A seed whose result.json exists from the same settings is not run again (an
interrupted library continues); a library.json already in OUT is replaced
only with ``--overwrite``.  Importable: ``run_gait_library(...)``.
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from edaq_jax.biped import simulate as sim
from edaq_jax.cli import replay_tool
from edaq_jax.cli.common import integer, one_of
from edaq_jax.io import export, replay_files, run_settings, rundir
from edaq_jax.io import results as run_results
from edaq_jax.io.config import ConfigError

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _cli  # noqa: E402

SCRIPT = "gait_library.py"
DOC = "docs/walking.md"
DOCS_BEGIN = "<!-- gait_library:begin -->"
DOCS_END = "<!-- gait_library:end -->"
DOCS_FIGURE = "gait_library.png"

LIBRARY_FILE = "library.json"
TABLE_FILE = "gait_library.md"
FIGURE_FILE = "gait_library.png"
MJCF_DIR = "mjcf"
MODELS_DIR = "models"
RUNS_DIR = "runs"

DEFAULT_STEP_LENGTHS_M = (0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40)
MAX_STEP_LENGTH_M = 1.0  # five leg lengths of the paper's robot: a typo, not a gait
PERIOD_RULES = ("constant", "walk-ratio")
# The key poses' meaning in the paper (section II-B): the rear foot lifts, the
# swing foot at its highest point, heel strike.
KEY_POSE_NAMES = ("lift_off", "apex", "heel_strike")
# Fields a run may give differently without another result (run_settings).
_NEUTRAL = (*run_settings.RESULT_NEUTRAL,)
# The run settings this script passes on to each run (the walking preset's otherwise).
RUN_FIELDS = ("population_size", "num_elites", "generations", "refine_steps", "polish_iterations")


def gait_id(step_length_m: float) -> str:
    """``step_0.150m``: a gait's name in the library's files and keyframes."""
    return f"step_{step_length_m:.3f}m"


def period_for(step_length_m: float, rule: str, ref_step_m: float, ref_period_s: float) -> float:
    """T(s) in s: ``constant`` T0; ``walk-ratio`` T0 s0 / s (s x T fixed at s0 x T0)."""
    if rule == "constant":
        return float(ref_period_s)
    if rule == "walk-ratio":
        return float(ref_period_s) * float(ref_step_m) / float(step_length_m)
    raise ValueError(f"period_rule = {rule!r}; allowed: one of {', '.join(PERIOD_RULES)}")


def reach_limit_m(robot: Mapping[str, Mapping[str, Any]]) -> float:
    """The longest step both feet can stand at their footholds: 2 (l3 + l4) + 2 tol.

    In double support the hip must be within l3 + l4 of each ankle, the ankles
    one step apart (each within the foothold tolerance of its place).
    """
    from edaq_jax.biped.gait import GaitSpec
    from edaq_jax.biped.model import BipedModel

    model = BipedModel.from_dict(dict(robot["model"]))
    gait = GaitSpec.from_dict(dict(robot["gait"]))
    legs = float(model.shank_length_m) + float(model.thigh_length_m)
    return 2.0 * legs + 2.0 * float(gait.foothold_tolerance_m)


def _walk_fields(metrics: Mapping[str, Any]) -> dict[str, Any]:
    keys = (
        "walked",
        "fell",
        "fall_reason",
        "walk_shortfalls",
        "steps_completed",
        "distance_m",
        "planned_distance_m",
        "distance_ratio",
        "second_half_speed_m_s",
        "foot_slip_max_m",
        "peak_torque_nm",
        "tracking_rms_deg",
    )
    return {k: metrics.get(k) for k in keys}


def constraint_margins(config: run_settings.RunConfig, key_poses: Any) -> dict[str, Any]:
    """The gait's smallest margin of each dense-check constraint, in scale units.

    ``polish.window_margins`` (a soft minimum over each sample interval, at
    most 0.012 scale units below the true minimum): >= 0 is satisfied; 1 is
    one foothold tolerance, one half-foot of ZMP, 0.1 rad of torso
    (``cost.violation_scales``).  Also the smallest of all and its row.
    """
    import jax.numpy as jnp
    import numpy as np

    from edaq_jax.search import polish

    problem = run_settings.build_problem(config)
    margins = np.asarray(polish.window_margins(problem, jnp.asarray(key_poses)), dtype=float)
    names = polish.row_names(problem)
    by_constraint: dict[str, float] = {}
    for name, value in zip(names, margins, strict=True):
        head = name.split("[", 1)[0]
        by_constraint[head] = min(by_constraint.get(head, math.inf), float(value))
    worst = int(np.argmin(margins))
    return {
        "smallest": float(margins[worst]),
        "binding": names[worst],
        "by_constraint": by_constraint,
    }


def mjcf_keyframes(path: Path, name: str, model: Any, gait: Any, key_poses: Any) -> list[str]:
    """Write the robot with the gait's key poses as named keyframes; returns the names."""
    import numpy as np

    from edaq_jax.biped.gait import spline_eval
    from edaq_jax.biped.mjcf import to_mjcf

    times = key_pose_times(gait)
    q = spline_eval(np.asarray(key_poses, dtype=np.float64), gait, np.asarray(times), model)
    names = [f"{name}_{pose}" for pose in key_pose_labels(len(times))]
    export.write_text_atomic(path, to_mjcf(model, keyframes=q, key_times=times, key_names=names))
    return names


def key_pose_labels(count: int) -> list[str]:
    """The paper's names of the key poses (3), or key1 .. keyK for another count."""
    return (
        list(KEY_POSE_NAMES)
        if count == len(KEY_POSE_NAMES)
        else [f"key{k + 1}" for k in range(count)]
    )


def key_pose_times(gait: Any) -> list[float]:
    """The key poses' instants in the step, s."""
    period = float(gait.period_s)
    return [k * period / gait.num_samples for k in gait.key_pose_samples]


def _replay(
    run_dir: Path, steps: int, pushes: Sequence[float], servo_hz: float, say: Any
) -> tuple[dict[str, Any], float]:
    """Controller replay (replay.json, replay.png in the run folder), open loop, pushes."""
    t0 = time.perf_counter()
    config = sim.ReplayConfig(num_steps=steps, servo_hz=servo_hz)
    say("replay with the balance controller")
    rep = replay_tool.replay_run(
        run_dir, config, with_robustness=False, render=False, overwrite=True
    )
    model, gait, key_poses, _ = replay_files.load_run(run_dir)
    say("replay open loop")
    open_loop = sim.simulate(
        model,
        gait,
        key_poses,
        sim.ReplayConfig(num_steps=steps, servo_hz=servo_hz, **sim.OPEN_LOOP),
    )["metrics"]
    push: dict[str, Any] = {
        "ladder_ns": list(pushes),
        "step": config.push_step,
        "phase": config.push_phase,
    }
    if not pushes:
        push["note"] = "not measured (--pushes off)"
    elif steps <= config.push_step:
        push["note"] = (
            f"not measured: a push comes in step {config.push_step + 1}, the walk has {steps}"
        )
    elif rep["fell"]:
        push.update(forward_ns=0.0, backward_ns=0.0, note="falls without a push")
    else:
        for label, direction in (("forward", +1.0), ("backward", -1.0)):
            say(f"push ladder {label}")
            ladder = sim.largest_push(model, gait, key_poses, config, direction, pushes)
            push[f"{label}_ns"] = ladder["largest_survived_ns"]
            push[f"{label}_first_fall_ns"] = ladder["first_fall_ns"]
    walks = {
        "steps": steps,
        "controller": _walk_fields(rep),
        "open_loop": _walk_fields(open_loop),
        "push_with_controller": push,
    }
    return walks, time.perf_counter() - t0


def _gait_entry(
    step: float,
    period: float,
    robot: Mapping[str, Any],
    out: Path,
    seeds: Sequence[int],
    run_overrides: Mapping[str, Any],
    steps: int,
    pushes: Sequence[float],
    overwrite: bool,
    reach_m: float,
    say: Any,
) -> dict[str, Any]:
    """One gait of the library: its runs, the chosen seed's gait, replays and files."""
    name = gait_id(step)
    entry: dict[str, Any] = {
        "id": name,
        "step_length_m": step,
        "period_s": period,
        "speed_m_s": step / period,
    }
    if step > reach_m:
        entry.update(
            status="unreachable",
            note=f"step {step:g} m is beyond the legs' reach with both feet at their footholds "
            f"({reach_m:.3f} m = 2 (l3 + l4) + 2 foothold tolerances): not searched",
        )
        return entry
    model_rel = Path(MODELS_DIR) / f"{name}.json"
    rundir.record_written(out, str(model_rel))
    tables = {t: dict(v) for t, v in robot.items()}
    tables["gait"] = {**tables["gait"], "step_length_m": step, "period_s": period}
    (out / MODELS_DIR).mkdir(exist_ok=True)
    export.write_json_atomic(out / model_rel, tables)
    runs = []
    for seed in seeds:
        run_dir = out / RUNS_DIR / name / f"seed_{seed}"
        say(f"{name} seed {seed}: run")
        values = {
            **run_overrides,
            "model": str(out / model_rel),
            "seed": seed,
            "out": str(run_dir),
            "quiet": True,
        }
        result, run_time_s = _cli.run_or_reuse(
            values,
            run_dir,
            out=out,
            allowed="another --out, or --overwrite to run it again",
            overwrite=overwrite,
        )
        runs.append((seed, run_dir, result, run_time_s))

    def rank(item: tuple) -> tuple:
        result = item[2]
        dense = (result.get("dense_check") or {}).get("feasible")
        cost = result.get("best_cost")
        return (not dense, not result.get("feasible"), cost if cost is not None else math.inf)

    seed, run_dir, result, run_time_s = min(runs, key=rank)
    entry["seeds"] = [
        {
            "seed": s,
            "cost": r.get("best_cost"),
            "dense_feasible": (r.get("dense_check") or {}).get("feasible"),
            "run_time_s": t if t > 0 else None,
        }
        for s, _, r, t in runs
    ]
    entry["seed"] = seed
    entry["run_dir"] = str(run_dir.relative_to(out))
    if result.get("finite_evaluation") is False:
        entry.update(status="no finite evaluation", note=result.get("note"))
        return entry
    model, gait, key_poses, _ = replay_files.load_run(run_dir)
    config = run_settings.RunConfig.from_dict(result["config"])
    dense = result.get("dense_check") or {}
    entry.update(
        status="searched",
        gait=result["gait"],
        timing={
            "period_s": float(gait.period_s),
            "num_samples": gait.num_samples,
            "key_pose_samples": list(gait.key_pose_samples),
            "key_pose_times_s": key_pose_times(gait),
            "double_support_s": float(gait.period_s)
            * (1.0 - gait.strike_sample / gait.num_samples),
            "double_support_share": 1.0 - gait.strike_sample / gait.num_samples,
        },
        key_pose_joint_names=result["key_pose_joint_names"],
        key_poses_rad=result["best_key_poses_rad"],
        cost=result["best_cost"],
        cost_terms=result.get("cost_terms"),
        feasible=result["feasible"],
        dense_feasible=dense.get("feasible"),
        dense_check=dense,
        peak_torque_nm=result.get("peak_torque_nm"),
        torque_limit_nm=float(model.torque_limit_nm),
        polish=None
        if result.get("polish") is None
        else {
            k: result["polish"].get(k)
            for k in ("converged", "accepted", "dense_feasible", "message")
        },
    )
    say(f"{name}: constraint margins")
    entry["margins_scale_units"] = constraint_margins(config, key_poses)
    xml_rel = Path(MJCF_DIR) / f"{name}.xml"
    rundir.record_written(out, str(xml_rel))
    (out / MJCF_DIR).mkdir(exist_ok=True)
    entry["mjcf"] = str(xml_rel)
    entry["keyframes"] = mjcf_keyframes(out / xml_rel, name, model, gait, key_poses)
    walks, replay_time_s = _replay(run_dir, steps, pushes, float(result["config"]["servo_hz"]), say)
    walks["replay_file"] = str(run_dir.relative_to(out) / replay_files.REPLAY_FILE)
    entry["walks"] = walks
    entry["run_time_s"] = run_time_s if run_time_s > 0 else None
    entry["replay_time_s"] = replay_time_s
    return entry


def run_gait_library(
    step_lengths_m: Sequence[float] = (0.15, 0.2),
    out_dir: str | os.PathLike = "runs/gait_library",
    run_overrides: Mapping[str, Any] | None = None,
    *,
    model_file: str | os.PathLike | None = None,
    period_rule: str = "constant",
    num_seeds: int = 1,
    first_seed: int = 0,
    num_steps: int = 10,
    pushes_ns: Sequence[float] = sim.DEFAULT_PUSHES_NS,
    overwrite: bool = False,
    progress: bool = False,
    command: str | None = None,
) -> dict[str, Any]:
    """Search, replay and write a gait for each step length; the library's content.

    Args:
      step_lengths_m: increasing step lengths in (0, MAX_STEP_LENGTH_M] m.
      out_dir: the library's folder (library.json, mjcf/, models/, runs/, figure).
      run_overrides: run settings changed from the walking preset (keys of
        RUN_FIELDS, e.g. ``{"population_size": 80, "generations": 2}``).
      model_file: a ``--model`` file whose robot and gait the library starts
        from (its step_length_m and period_s are replaced per gait; its
        period_s and step_length_m are the period rule's reference).
      period_rule: one of PERIOD_RULES.
      num_seeds, first_seed: seeds first_seed .. first_seed + num_seeds - 1
        per gait; the chosen one is dense feasible first, then the cheapest.
      num_steps: steps of each replay; pushes_ns: the push ladder (empty: none).
      overwrite: replace an earlier library in out_dir (and rerun a gait's
        runs whose settings differ); runs of the same settings are kept.
      progress: a bar on stderr over the gaits; command: recorded in library.json.

    Raises ConfigError (one line naming the field) before any work on bad input.
    """
    run_overrides = dict(run_overrides or {})
    for key in run_overrides:
        if key not in RUN_FIELDS:
            raise ConfigError(f"run_overrides.{key}", run_overrides[key], ", ".join(RUN_FIELDS))
    steps_m = _check_step_lengths(step_lengths_m)
    if period_rule not in PERIOD_RULES:
        raise ConfigError("period_rule", period_rule, f"one of {', '.join(PERIOD_RULES)}")
    for field, value, low in (
        ("num_seeds", num_seeds, 1),
        ("first_seed", first_seed, 0),
        ("num_steps", num_steps, 1),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ConfigError(field, value, f"an integer >= {low}")
    pushes = tuple(float(p) for p in pushes_ns)
    if any(not (math.isfinite(p) and p > 0) for p in pushes) or any(
        b <= a for a, b in zip(pushes[:-1], pushes[1:], strict=False)
    ):
        raise ConfigError("pushes", list(pushes), "increasing numbers > 0 (N s), or none")
    base = {**run_overrides, **({"model": str(model_file)} if model_file is not None else {})}
    base_config = run_settings.load_run_config(base)[0]  # the preset merged and checked
    robot = base_config.robot
    ref_gait = robot["gait"]
    from edaq_jax.biped.gait import GaitSpec

    ref = GaitSpec.from_dict(dict(ref_gait))
    ref_step, ref_period = float(ref.step_length_m), float(ref.period_s)
    periods = [period_for(s, period_rule, ref_step, ref_period) for s in steps_m]
    reach = reach_limit_m(robot)
    seeds = list(range(first_seed, first_seed + num_seeds))
    for s, t in zip(steps_m, periods, strict=True):  # every gait's settings checked before work
        tables = {k: dict(v) for k, v in robot.items()}
        tables["gait"] = {**tables["gait"], "step_length_m": s, "period_s": t}
        run_settings.build_problem(base_config.replace(robot=tables))
        sim.ReplayConfig(num_steps=num_steps, servo_hz=base_config.servo_hz)
    out = rundir.check_out_path(out_dir)
    if (out / LIBRARY_FILE).exists() and not overwrite:
        raise ConfigError(
            "out",
            str(out_dir),
            "another --out, or --overwrite to replace it",
            reason=f"it holds a gait library ({LIBRARY_FILE})",
        )
    rundir.check_unlocked(out)
    out.mkdir(parents=True, exist_ok=True)
    bar = _cli.bar(len(steps_m), "gait_library", quiet=not progress, unit="gait")
    gaits = []
    t_start = time.perf_counter()
    commit = run_results.git_commit()  # the code the runs ran, not the one at the end
    with rundir.lock_out_dir(out):
        for s, t in zip(steps_m, periods, strict=True):

            def say(message: str, _s: float = s) -> None:
                bar.set_postfix_str(
                    message if message.startswith("step_") else f"{gait_id(_s)}: {message}"
                )

            gaits.append(
                _gait_entry(
                    s, t, robot, out, seeds, run_overrides, num_steps, pushes, overwrite, reach, say
                )
            )
            bar.update(1)
        bar.close()
        library = {
            "what": "edaq_jax gait library (experiments/gait_library.py, docs/walking.md)",
            "command": command,
            "created_utc": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "commit": commit,
            "wall_time_s": time.perf_counter() - t_start,
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
            "period_rule": {
                "name": period_rule,
                "reference_step_length_m": ref_step,
                "reference_period_s": ref_period,
                "meaning": "T = reference period at every step"
                if period_rule == "constant"
                else "T = reference period x reference step / step (step x period fixed)",
            },
            "reach_limit_m": reach,
            "run_settings": {
                "preset": base_config.preset,
                **{k: getattr(base_config, k) for k in ("strategy", *RUN_FIELDS)},
                "model_file": None if model_file is None else str(model_file),
                "seeds": seeds,
            },
            "replay": {
                "steps": num_steps,
                "controller": replay_tool_label(),
                "walk_criteria": {
                    "min_distance_ratio": sim.WALK_MIN_DISTANCE_RATIO,
                    "max_foot_slip_m": sim.WALK_MAX_FOOT_SLIP_M,
                },
                "pushes_ns": list(pushes),
            },
            "gaits": gaits,
            "summary": summarise(gaits),
        }
        library = export.to_strict_json(library)
        rundir.record_written(out, FIGURE_FILE, TABLE_FILE, LIBRARY_FILE)
        plot_library(library, out / FIGURE_FILE)
        export.write_text_atomic(out / TABLE_FILE, markdown_table(library) + "\n")
        export.write_json_atomic(out / LIBRARY_FILE, library)  # last: its presence means done
    return library


def replay_tool_label() -> str:
    """The default replay's controller, in words (walk_check's label)."""
    import walk_check

    return walk_check.balance_label(walk_check.balance_settings(sim.ReplayConfig()))


def _check_step_lengths(values: Sequence[float]) -> list[float]:
    allowed = f"increasing step lengths in (0, {MAX_STEP_LENGTH_M:g}] m"
    try:
        steps = [float(v) for v in values]
    except (TypeError, ValueError):
        raise ConfigError("step_lengths", list(values), allowed) from None
    if (
        not steps
        or any(not (math.isfinite(s) and 0.0 < s <= MAX_STEP_LENGTH_M) for s in steps)
        or any(b <= a for a, b in zip(steps[:-1], steps[1:], strict=False))
        or len({gait_id(s) for s in steps}) != len(steps)
    ):
        raise ConfigError("step_lengths", steps, allowed + " (distinct to the millimetre)")
    return steps


def summarise(gaits: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Counts over the library's gaits."""
    searched = [g for g in gaits if g.get("status") == "searched"]

    def count(pred: Any) -> int:
        return sum(1 for g in searched if pred(g))

    return {
        "gaits": len(gaits),
        "searched": len(searched),
        "unreachable": sum(1 for g in gaits if g.get("status") == "unreachable"),
        "dense_feasible": count(lambda g: g.get("dense_feasible")),
        "walked_with_controller": count(lambda g: g["walks"]["controller"]["walked"]),
        "stayed_up_with_controller": count(lambda g: not g["walks"]["controller"]["fell"]),
        "walked_open_loop": count(lambda g: g["walks"]["open_loop"]["walked"]),
        "stayed_up_open_loop": count(lambda g: not g["walks"]["open_loop"]["fell"]),
    }


def _walk_cell(walk: Mapping[str, Any]) -> str:
    slip = walk.get("foot_slip_max_m")
    ratio = walk.get("distance_ratio")
    numbers = (
        f"{ratio:.2f}, slip {slip * 100:.1f} cm" if ratio is not None and slip is not None else ""
    )
    if walk.get("walked"):
        return f"walks ({numbers})"
    if walk.get("fell"):
        return f"falls in step {walk.get('steps_completed', 0) + 1} ({numbers})"
    return f"stays up ({numbers})"


def _push_cell(push: Mapping[str, Any]) -> str:
    if "forward_ns" not in push:
        return "n/a"
    return f"{push['forward_ns']:.1f} / {push['backward_ns']:.1f}"


def markdown_table(library: Mapping[str, Any]) -> str:
    """The library as a Markdown table, with its command."""
    n = library["replay"]["steps"]
    lines = [
        f"| step (m) | period (s) | speed (m/s) | cost (eq. 10) | dense feasible | smallest margin "
        f"(scale units, binding row) | peak torque planned / replayed (N m) | {n} steps with the "
        "controller (distance / planned) | open loop | largest push survived, controller, "
        "forward / backward (N s) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for g in library["gaits"]:
        head = f"| {g['step_length_m']:.2f} | {g['period_s']:.3f} | {g['speed_m_s']:.3f} |"
        if g.get("status") != "searched":
            lines.append(f"{head} {g.get('status')}: {g.get('note')} | | | | | | |")
            continue
        m = g["margins_scale_units"]
        walks = g["walks"]
        lines.append(
            f"{head} {g['cost']:.4g} | {'yes' if g['dense_feasible'] else 'no'} | "
            f"{m['smallest']:+.3f} ({m['binding']}) | {g['peak_torque_nm']:.2f} / "
            f"{walks['controller']['peak_torque_nm']:.2f} | {_walk_cell(walks['controller'])} | "
            f"{_walk_cell(walks['open_loop'])} | {_push_cell(walks['push_with_controller'])} |"
        )
    s = library["summary"]
    lines += [
        "",
        f"{s['searched']} of {s['gaits']} step lengths searched ({s['unreachable']} beyond the "
        f"legs' reach, {library['reach_limit_m']:.3f} m); dense feasible {s['dense_feasible']}; "
        f"walk {n} steps with the controller {s['walked_with_controller']} (stay up "
        f"{s['stayed_up_with_controller']}), open loop {s['walked_open_loop']} (stay up "
        f"{s['stayed_up_open_loop']}).  Walking: no fall, >= "
        f"{sim.WALK_MIN_DISTANCE_RATIO:.0%} of the planned distance, foot slip <= "
        f"{sim.WALK_MAX_FOOT_SLIP_M * 100:g} cm.  Period rule: {library['period_rule']['name']} "
        f"({library['period_rule']['meaning']}; reference "
        f"{library['period_rule']['reference_step_length_m']:g} m, "
        f"{library['period_rule']['reference_period_s']:g} s).",
    ]
    if library.get("command"):
        lines += ["", f"Command: `{library['command']}`"]
    return "\n".join(lines)


def plot_library(library: Mapping[str, Any], path: Path) -> None:
    """Cost, peak torque and largest push against speed (PNG)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    gaits = [g for g in library["gaits"] if g.get("status") == "searched"]
    fig = Figure(figsize=(6.0, 6.5), dpi=90, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots(3, 1, sharex=True)
    v = [g["speed_m_s"] for g in gaits]
    for g in gaits:
        filled = bool(g["dense_feasible"])
        ax[0].plot(g["speed_m_s"], g["cost"], "o", color="C0", mfc="C0" if filled else "none", ms=7)
        ax[0].annotate(
            f"{g['step_length_m']:.2f} m",
            (g["speed_m_s"], g["cost"]),
            textcoords="offset points",
            xytext=(4, 4),
            fontsize=7,
        )
    if gaits:
        ax[0].set_yscale("log")
    ax[0].set_ylabel("cost (eq. 10)")
    ax[0].set_title("filled: dense feasible; hollow: not", fontsize=8)
    ax[1].plot(v, [g["peak_torque_nm"] for g in gaits], "o-", label="planned")
    ax[1].plot(
        v,
        [g["walks"]["controller"]["peak_torque_nm"] for g in gaits],
        "s--",
        label="replayed (controller)",
    )
    if gaits:
        ax[1].axhline(gaits[0]["torque_limit_nm"], color="k", lw=0.8, ls=":", label="servo limit")
    ax[1].set_ylabel("peak torque (N m)")
    ax[1].legend(fontsize=7)
    pushes = [g["walks"]["push_with_controller"] for g in gaits]
    for key, marker, label in (("forward_ns", "^", "forward"), ("backward_ns", "v", "backward")):
        xs = [x for x, p in zip(v, pushes, strict=True) if key in p]
        ax[2].plot(xs, [p[key] for p in pushes if key in p], marker + "-", label=label)
    short = {True: "walks", False: "up"}
    for g in gaits:
        c, o = g["walks"]["controller"], g["walks"]["open_loop"]
        text = "ctl " + ("falls" if c["fell"] else short[bool(c["walked"])])
        text += "\nopen " + ("falls" if o["fell"] else short[bool(o["walked"])])
        ax[2].annotate(
            text, (g["speed_m_s"], 0), textcoords="offset points", xytext=(2, 4), fontsize=6
        )
    top = max([p.get(k, 0.0) for p in pushes for k in ("forward_ns", "backward_ns")] + [0.0])
    ax[2].set_ylim(-0.1, top + 0.4)  # room for the walk labels at the bottom
    ax[2].set_ylabel("largest push survived (N s)")
    ax[2].set_xlabel("speed (m/s)")
    ax[2].legend(fontsize=7)
    fig.suptitle(
        f"gait library, period rule {library['period_rule']['name']}, "
        f"{library['replay']['steps']} steps",
        fontsize=9,
    )
    export.save_figure(fig, path, dpi=90)


def update_docs(table: str, figure: Path, doc: Path, figures_dir: Path) -> None:
    """The table between the gait_library markers of ``doc`` (a section appended if
    absent) and the figure into ``figures_dir``."""
    _cli.write_block(doc, DOCS_BEGIN, DOCS_END, table + "\n", "A gait library")
    export.write_bytes_atomic(figures_dir / DOCS_FIGURE, figure.read_bytes())


def _step_lengths(text: str) -> list[float]:
    """argparse type: a comma list of step lengths in m."""
    try:
        return _check_step_lengths([t for t in text.split(",") if t.strip()])
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}; allowed: {exc.allowed}") from None


def _pushes(text: str) -> tuple[float, ...]:
    """argparse type: the push ladder, increasing N s, or off."""
    if text.strip().lower() in ("off", "none"):
        return ()
    allowed = "increasing numbers > 0 (N s), comma-separated, or off"
    try:
        values = tuple(float(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}; allowed: {allowed}") from None
    if (
        not values
        or any(not (math.isfinite(p) and p > 0) for p in values)
        or any(b <= a for a, b in zip(values[:-1], values[1:], strict=False))
    ):
        raise argparse.ArgumentTypeError(f"{text!r}; allowed: {allowed}")
    return values


def _at_least(low: int) -> Any:
    def parse(text: str) -> int:
        value = integer(text)
        if value < low:
            raise argparse.ArgumentTypeError(f"{text!r}; allowed: an integer >= {low}")
        return value

    return parse


def build_parser() -> argparse.ArgumentParser:
    p = _cli.parser(SCRIPT, __doc__.splitlines()[0], DOC)
    p.epilog = (
        "Each gait runs the walking preset of python -m edaq_jax.run (search, refinement, "
        "polish) with the sizes given; see the module docstring for the files written."
    )
    p.set_defaults(out="runs/gait_library")
    for action in p._actions:
        if action.dest == "out":
            action.help = "the library's folder (default runs/gait_library)"
    p.add_argument(
        "--step-lengths",
        type=_step_lengths,
        default=list(DEFAULT_STEP_LENGTHS_M),
        metavar="S1,S2,...",
        help="step lengths in m, increasing (default "
        + ",".join(f"{s:g}" for s in DEFAULT_STEP_LENGTHS_M)
        + ")",
    )
    p.add_argument(
        "--period-rule",
        type=one_of(PERIOD_RULES),
        choices=PERIOD_RULES,
        default="constant",
        help="constant: the preset's period at every step (speed = step / period); walk-ratio: "
        "step x period fixed at the preset's (default %(default)s)",
    )
    p.add_argument(
        "--model",
        default=None,
        metavar="FILE",
        help="a --model file of the runs (robot, gait and weights); its step_length_m and "
        "period_s are the period rule's reference and are replaced per gait",
    )
    p.add_argument("--seeds", type=_at_least(1), default=1, help="seeds per gait (default 1)")
    p.add_argument(
        "--first-seed", type=_at_least(0), default=0, metavar="FIRST", help="first seed (default 0)"
    )
    for flag in RUN_FIELDS:
        p.add_argument(
            "--" + flag.replace("_", "-"),
            type=_at_least(0 if flag in ("refine_steps", "polish_iterations") else 1),
            default=None,
            help="as python -m edaq_jax.run has it (default: the walking preset's)",
        )
    p.add_argument("--steps", type=_at_least(1), default=10, help="replay steps (default 10)")
    p.add_argument(
        "--pushes",
        type=_pushes,
        default=sim.DEFAULT_PUSHES_NS,
        metavar="P1,P2,...|off",
        help="push ladder in N s, increasing (default "
        + ",".join(f"{x:g}" for x in sim.DEFAULT_PUSHES_NS)
        + ")",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a library already in --out (runs of the same settings are kept)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    overrides = {k: getattr(args, k) for k in RUN_FIELDS if getattr(args, k) is not None}
    command = _cli.command_line(SCRIPT, argv)
    try:
        library = run_gait_library(
            args.step_lengths,
            args.out,
            overrides,
            model_file=args.model,
            period_rule=args.period_rule,
            num_seeds=args.seeds,
            first_seed=args.first_seed,
            num_steps=args.steps,
            pushes_ns=args.pushes,
            overwrite=args.overwrite,
            progress=not args.quiet,
            command=command,
        )
    except ValueError as exc:  # ConfigError included: one line, exit 2
        parser.error(str(exc))
    table = markdown_table(library)
    _cli.echo(table)
    if args.update_docs:
        update_docs(table, Path(args.out) / FIGURE_FILE, _cli.REPO / DOC, _cli.FIGURES)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
