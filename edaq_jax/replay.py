"""The replay command: ``python -m edaq_jax.replay DIR`` plays a run's best gait
on a floating-base MuJoCo biped and measures the walk.

It reads DIR/result.json (the gait, the robot, the timing and the servo rate
of a run), plays the gait (through the replay's balance controller, or open
loop with ``--open-loop``) for N steps with the legs alternating, and writes
DIR/replay.json, DIR/replay.png and, where headless rendering works,
DIR/replay.gif.  The simulation is
``edaq_jax.biped.simulate``, the files ``edaq_jax.io.replay_files``, the body
``edaq_jax.cli.replay_tool``; this module parses and calls.  docs/walking.md
describes the model, the servo choices and the measurements.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from edaq_jax.biped.simulate import MUJOCO_MISSING, ReplayConfig, mujoco_available
from edaq_jax.cli.common import OneLineParser, integer, number, stage_messages
from edaq_jax.cli.replay_tool import (
    MAX_PHYSICS_STEPS,
    add_balance_flags,
    add_ground_flag,
    balance_fields,
    replay_run,
    summary_line,
)
from edaq_jax.io.replay_files import load_run

PROG = "edaq_jax.replay"


def build_parser() -> argparse.ArgumentParser:
    d = ReplayConfig()
    p = OneLineParser(
        usage_hint="DIR [options]",
        prog=PROG,
        description="Play a run's best gait on a floating-base MuJoCo biped (docs/walking.md);\n"
        "writes DIR/replay.json, DIR/replay.png and, where rendering works, DIR/replay.gif.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dir", metavar="DIR", help="a run's output folder (holds result.json)")
    p.add_argument(
        "--steps",
        type=integer,
        default=d.num_steps,
        help=f"steps to walk (default {d.num_steps}); a walk of more than "
        f"{MAX_PHYSICS_STEPS:.0e} physics steps (steps x period / --timestep) or whose "
        "series exceed half the RAM is refused before it starts",
    )
    p.add_argument(
        "--kp",
        type=number,
        default=d.kp_nm_rad,
        help=f"servo stiffness N m/rad (default {d.kp_nm_rad:g})",
    )
    # One add_argument a ReplayConfig field: argparse's shape, repeated per flag.
    p.add_argument(
        "--kv",
        type=number,
        default=d.kv_nm_s_rad,
        help=f"servo damping N m s/rad (default {d.kv_nm_s_rad:g})",
    )
    p.add_argument(
        "--servo-hz",
        type=number,
        default=None,
        help="servo update rate (default: the run's servo_hz)",
    )
    p.add_argument(
        "--timestep",
        type=number,
        default=d.timestep_s,
        help=f"physics step s (default {d.timestep_s:g})",
    )
    p.add_argument(
        "--torque-limit",
        type=number,
        default=None,
        help="servo torque clamp N m (default: the model's; larger only as a diagnostic)",
    )
    p.add_argument(
        "--friction", type=number, default=None, help="ground friction (default: the model's)"
    )
    add_balance_flags(p)
    add_ground_flag(p)
    p.add_argument(
        "--robustness",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also replay with a heavier torso, friction 0.4, from rest, and pushes",
    )
    p.add_argument(
        "--render",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="write replay.gif where headless rendering works (MUJOCO_GL, default egl)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a replay.json this command wrote earlier (the run's own quick replay, "
        "from python -m edaq_jax.run --replay, is replaced without it)",
    )
    p.add_argument(
        "--quiet",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="no progress bar, no stage messages and no closing lines",
    )
    return p


def config_from_args(args: argparse.Namespace, run_dir: str) -> ReplayConfig:
    servo_hz = args.servo_hz
    if servo_hz is None:
        _, _, _, result = load_run(run_dir)
        servo_hz = float(result.get("config", {}).get("servo_hz", ReplayConfig.servo_hz))
    # The flags into the config, one keyword a field.
    return ReplayConfig(
        num_steps=args.steps,
        servo_hz=servo_hz,
        kp_nm_rad=args.kp,
        kv_nm_s_rad=args.kv,
        timestep_s=args.timestep,
        torque_limit_nm=args.torque_limit,
        friction=args.friction,
        ground=args.ground,
        **balance_fields(args),
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not mujoco_available():  # the replay extra: one line, before anything runs
        print(f"{PROG}: error: {MUJOCO_MISSING}", file=sys.stderr)
        return 2
    if args.render:
        os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco's first import
    try:
        config = config_from_args(args, args.dir)
        report = replay_run(
            args.dir,
            config,
            with_robustness=args.robustness,
            render=args.render,
            overwrite=args.overwrite,
            progress=None if args.quiet else stage_messages(quiet=False),
        )
    except ValueError as exc:
        parser.error(str(exc))
    except Exception as exc:  # a file that cannot be written: one line, exit 1
        from edaq_jax.cli.common import cannot_write, os_error_of

        err = os_error_of(exc)
        if err is None:
            raise
        print(f"{PROG}: error: {cannot_write(err, args.dir)}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(f"replay: {summary_line(report)}")
        print(f"outputs in {args.dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
