"""How deep is the dense check's feasible set?  The largest smallest margin, per torso limit.

For each torso pitch limit (GaitSpec.torso_pitch_limit_rad; a large value
leaves the torso free) and each start gait: ``polish.feasible_depth`` (max s
subject to every windowed constraint margin >= s, SLSQP, in scale units of
``cost.violation_scales``), then the constrained polish from the deepest
gait, and the polished gait's cost and torso range.  A positive depth means
gaits exist that meet every constraint with that much to spare; a negative
one that the constraints conflict near the start.  docs/walking.md quotes
the table::

    .venv/bin/python experiments/feasible_depth.py --start runs/walk_check/seed_0/result.json
    .venv/bin/python experiments/feasible_depth.py --start DIR/result.json --model FILE

The gait space is each start's own (the model, gait and weights its
result.json records: a run with ``--model FILE`` is measured in the space
it searched); ``--model FILE`` measures every start in that file's space
instead, a start of another timing or number of key poses entering it as
its own trajectory sampled at the file's key-pose instants.  Each row names
the space (step, period, key-pose samples) and the constraints binding at
the deepest gait (within ``BINDING_SCALE_UNITS`` of the depth).
``--trajectory closed_chain`` measures the closed-chain trajectory's set
(docs/model.md, "The closed-chain trajectory") from its runs' gaits.

With ``--out DIR`` the rows also go to DIR/feasible_depth.json.
``--max-iterations N`` caps both SLSQP solves (the depth solve's default
200, the polish's 100; the test suite's small size).
Importable: ``depth_table(problem, starts, limits)`` (one problem, or one per start).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import _cli  # noqa: E402

from edaq_jax import GaitProblem  # noqa: E402
from edaq_jax.biped.closed_chain import TRAJECTORIES  # noqa: E402
from edaq_jax.biped.cost import CostWeights  # noqa: E402
from edaq_jax.biped.gait import GaitSpec, spline_eval  # noqa: E402
from edaq_jax.biped.model import BipedModel  # noqa: E402
from edaq_jax.cli.common import integer, one_of  # noqa: E402
from edaq_jax.io import compile_cache, export  # noqa: E402
from edaq_jax.io.config import ConfigError  # noqa: E402
from edaq_jax.io.run_settings import RunConfig, build_problem, load_model_file  # noqa: E402
from edaq_jax.search import polish  # noqa: E402

# A row binds at the deepest gait when its margin is within this of the depth
# (scale units): SLSQP stops with the active rows equal to about 1e-6, so
# 0.002 (a fifth of today's depth) keeps the active set and little else.
BINDING_SCALE_UNITS = 0.002


def binding_rows(problem: GaitProblem, key_poses: np.ndarray, depth: float) -> list[str]:
    """Rows within ``BINDING_SCALE_UNITS`` of ``depth``: 'NAME[row]@s1,s2' (sample intervals)."""
    g = np.asarray(polish.window_margins(problem, jnp.asarray(key_poses, dtype=jnp.float32)))
    names = polish.row_names(problem)
    where: dict[str, list[str]] = {}
    for name, margin in zip(names, g, strict=True):
        if margin <= depth + BINDING_SCALE_UNITS:
            row, _, interval = name.partition("@")
            where.setdefault(row, []).append(interval)
    return [f"{row}@{','.join(intervals)}" for row, intervals in where.items()]


def problem_of_result(result: dict[str, Any]) -> GaitProblem:
    """The problem a run's result.json was searched in: its model, gait and weights."""
    return GaitProblem.create(
        BipedModel.from_dict(dict(result["model"])),
        GaitSpec.from_dict(dict(result["gait"])),
        CostWeights.from_dict(dict(result.get("weights", {}))),
    )


def start_in(problem: GaitProblem, key_poses: np.ndarray, gait: GaitSpec) -> np.ndarray:
    """A start of ``gait``'s space in ``problem``'s: its trajectory at ``problem``'s key poses.

    The same array where the two spaces sample the step alike; otherwise the
    start's joint angles at the instants of ``problem``'s key poses (the
    spline through them is near, not equal to, the start's trajectory).
    """
    target = problem.gait
    same = (
        gait.key_pose_samples == target.key_pose_samples and gait.num_samples == target.num_samples
    )
    if same:
        return np.asarray(key_poses)
    u = np.asarray(target.key_pose_samples, dtype=np.float64) / target.num_samples
    return spline_eval(key_poses, gait, u * float(gait.period_s))


def depth_table(
    problem: GaitProblem | Sequence[GaitProblem],
    starts: Sequence[np.ndarray],
    limits: Sequence[float],
    max_iterations: int | None = None,
    progress: bool = False,
) -> list[dict[str, Any]]:
    """One row per (limit, start): depth, polished cost, its dense check, torso range.

    ``problem``: one for every start, or a sequence of one per start (each
    start measured in its own space).  Each row also names the space (step,
    period, key-pose samples) and the binding rows (``binding_rows``).

    ``max_iterations`` caps both SLSQP solves (None: their defaults, 200 for
    the depth and 100 for the polish); ``progress``: a bar on stderr over the
    rows, naming the solve running (off by default)."""
    cap = {} if max_iterations is None else {"max_iterations": int(max_iterations)}
    rows = []
    bar = _cli.bar(len(limits) * len(starts), "feasible_depth", quiet=not progress, unit="row")
    problems = [problem] * len(starts) if isinstance(problem, GaitProblem) else list(problem)
    if len(problems) != len(starts):
        raise ValueError(
            f"depth_table: {len(problems)} problems for {len(starts)} starts; allowed: one "
            "problem, or one per start"
        )
    for limit in limits:
        for i, (base, start) in enumerate(zip(problems, starts, strict=True)):
            p = base.replace(gait=dataclasses.replace(base.gait, torso_pitch_limit_rad=limit))
            bar.set_postfix_str(f"limit {limit:g}, start {i}: depth")
            depth, deepest, message = polish.feasible_depth(p, start, **cap)
            bar.set_postfix_str(f"limit {limit:g}, start {i}: polish")
            res = polish.polish(p, deepest, **cap)
            report = p.evaluate(jnp.asarray(res.key_poses, dtype=jnp.float32))
            torso = np.asarray(report.theta)[:, 2]
            rows.append(
                {
                    "torso_pitch_limit_rad": float(limit),
                    "start": i,
                    "step_length_m": float(p.gait.step_length_m),
                    "period_s": float(p.gait.period_s),
                    "key_pose_samples": list(p.gait.key_pose_samples),
                    "num_samples": int(p.gait.num_samples),
                    "depth": depth,
                    "binding": binding_rows(p, deepest, depth),
                    "depth_message": message,
                    "polished_cost": float(report.cost),
                    "dense_feasible": bool(report.dense_feasible),
                    "torso_pitch_min_rad": float(torso.min()),
                    "torso_pitch_max_rad": float(torso.max()),
                }
            )
            bar.update(1)
    bar.close()
    return rows


def build_parser() -> argparse.ArgumentParser:
    p = _cli.parser("feasible_depth.py", __doc__.splitlines()[0], None)
    p.add_argument(
        "--start",
        action="append",
        required=True,
        metavar="RESULT_JSON",
        help="a run's result.json whose best gait is a start (repeatable)",
    )
    p.add_argument(
        "--model",
        metavar="FILE",
        default=None,
        help="measure every start in this robot/gait file's space (as the run's --model; "
        "default: each start's own, from its result.json)",
    )
    p.add_argument(
        "--trajectory",
        type=one_of(TRAJECTORIES),
        choices=TRAJECTORIES,
        default="spline",
        help="GaitSpec.trajectory of the problem (default %(default)s; docs/model.md)",
    )
    p.add_argument(
        "--limits",
        default="3.2,0.5,0.35,0.2",
        help="torso pitch limits in rad, comma-separated (default %(default)s; 3.2: free)",
    )
    p.add_argument(
        "--max-iterations",
        type=integer,
        default=None,
        metavar="N",
        help="cap both SLSQP solves at N iterations (default: 200 for the depth, 100 for "
        "the polish)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        limits = [float(x) for x in args.limits.split(",") if x.strip()]
    except ValueError:
        parser.error(f"--limits = {args.limits!r}: must be comma-separated numbers (rad)")
    if not limits or any(not x > 0 for x in limits):
        parser.error(f"--limits = {args.limits!r}: must be numbers > 0 (rad)")
    if args.max_iterations is not None and args.max_iterations < 1:
        parser.error(f"--max-iterations = {args.max_iterations}: must be an integer >= 1")
    # The run's persistent compile cache: the dense pass of a gait space that
    # a run has polished in is loaded, not compiled again (minutes loaded).
    compile_cache.configure()
    shared = None
    if args.model is not None:
        try:
            shared = build_problem(RunConfig(robot=load_model_file(args.model)))
        except ConfigError as exc:
            parser.error(f"--model = {args.model!r}: {exc}")
    starts, problems = [], []
    for path in args.start:
        try:
            result = json.loads(Path(path).read_text())
            key_poses = np.asarray(result["best_key_poses_rad"], dtype=np.float64)
            own = problem_of_result(result) if "gait" in result else GaitProblem.paper()
        except (OSError, ValueError, KeyError, TypeError) as exc:
            parser.error(f"--start = {path!r}: not a run's result.json ({exc})")
        if key_poses.shape != own.key_poses_shape:
            parser.error(
                f"--start = {path!r}: best_key_poses_rad has shape {key_poses.shape}; its gait "
                f"has {own.key_poses_shape}"
            )
        base = own if shared is None else shared
        starts.append(start_in(base, key_poses, own.gait))
        problems.append(
            base.replace(gait=dataclasses.replace(base.gait, trajectory=args.trajectory))
        )
    rows = depth_table(problems, starts, limits, args.max_iterations, progress=not args.quiet)
    print(
        "| torso limit (rad) | start | step (m) | period (s) | key-pose samples "
        "| depth (scale units) | binding at the deepest gait | polished cost "
        "| dense feasible | torso range (rad) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        samples = ", ".join(str(k) for k in r["key_pose_samples"])
        print(
            f"| {r['torso_pitch_limit_rad']:g} | {r['start']} | {r['step_length_m']:g} | "
            f"{r['period_s']:g} | {samples} of {r['num_samples']} | {r['depth']:+.4f} | "
            f"{' '.join(r['binding'])} | "
            f"{r['polished_cost']:.4f} | {'yes' if r['dense_feasible'] else 'no'} | "
            f"{r['torso_pitch_min_rad']:.2f} .. {r['torso_pitch_max_rad']:.2f} |"
        )
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        export.write_json_atomic(out / "feasible_depth.json", export.to_strict_json(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
