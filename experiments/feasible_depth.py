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

``--trajectory closed_chain`` measures the closed-chain trajectory's set
(docs/model.md, "The closed-chain trajectory") from its runs' gaits.

With ``--out DIR`` the rows also go to DIR/feasible_depth.json.
``--max-iterations N`` caps both SLSQP solves (the depth solve's default
200, the polish's 100; the test suite's small size).
Importable: ``depth_table(problem, starts, limits)``.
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
from edaq_jax.cli.common import integer, one_of  # noqa: E402
from edaq_jax.io import export  # noqa: E402
from edaq_jax.search import polish  # noqa: E402


def depth_table(
    problem: GaitProblem,
    starts: Sequence[np.ndarray],
    limits: Sequence[float],
    max_iterations: int | None = None,
    progress: bool = False,
) -> list[dict[str, Any]]:
    """One row per (limit, start): depth, polished cost, its dense check, torso range.

    ``max_iterations`` caps both SLSQP solves (None: their defaults, 200 for
    the depth and 100 for the polish); ``progress``: a bar on stderr over the
    rows, naming the solve running (off by default)."""
    cap = {} if max_iterations is None else {"max_iterations": int(max_iterations)}
    rows = []
    bar = _cli.bar(len(limits) * len(starts), "feasible_depth", quiet=not progress, unit="row")
    for limit in limits:
        p = problem.replace(gait=dataclasses.replace(problem.gait, torso_pitch_limit_rad=limit))
        for i, start in enumerate(starts):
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
                    "depth": depth,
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
    starts = []
    for path in args.start:
        try:
            starts.append(np.asarray(json.loads(Path(path).read_text())["best_key_poses_rad"]))
        except (OSError, ValueError, KeyError) as exc:
            parser.error(f"--start = {path!r}: not a run's result.json ({exc})")
    problem = GaitProblem.paper()
    problem = problem.replace(gait=dataclasses.replace(problem.gait, trajectory=args.trajectory))
    rows = depth_table(problem, starts, limits, args.max_iterations, progress=not args.quiet)
    print(
        "| torso limit (rad) | start | depth (scale units) | polished cost "
        "| dense feasible | torso range (rad) |"
    )
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['torso_pitch_limit_rad']:g} | {r['start']} | {r['depth']:+.4f} | "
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
