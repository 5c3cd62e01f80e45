"""Command line: ``python -m edaq_jax.run`` runs the paper's experiment.

Thin by design: it parses the flags and calls the library
(``edaq_jax.search.preflight.prepare_run`` validates everything and writes
nothing, ``edaq_jax.search.checkpointed.execute`` runs and writes the outputs,
``edaq_jax.cli.summary.format_summary`` gives the closing table).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from collections.abc import Sequence

# Nothing here imports JAX: main() takes SIGINT/SIGTERM first, then imports it.
from edaq_jax.cli import common as _cli
from edaq_jax.cli.common import OneLineParser, integer, number, one_of

PROG = "edaq_jax.run"

EPILOG = """\
config file (--config FILE, TOML or JSON): keys are the flag names with
underscores (preset, strategy, population_size, num_elites, num_levels, alpha, gamma,
w_f, w_g, edaq_variant, constraint_handling, regrid_every, generations, seed,
checkpoint_every, checkpoint_seconds, compare, servo_hz, refine_steps,
polish_iterations, model, out, quiet); paths in it are relative to the file;
flags on the command line win.

model file (--model FILE, TOML or JSON): the robot, the gait timing and the
cost weights, each field overriding the paper preset (docs/model.md):
  [model]     BipedModel fields, e.g. torso_mass_kg = 1.5, thigh_length_m = 0.1,
              torque_limit_nm = 4.0, knee_upper_rad = 1.2
  [gait]      GaitSpec fields, e.g. period_s = 0.8, step_length_m = 0.12,
              swing_height_m = 0.03, num_samples = 20, key_pose_samples = [0, 15, 17]
              (3 or more key poses; apex_key_pose, strike_key_pose index them,
              e.g. experiments/gait_spaces/four_key_poses.toml)
              dense_cost = true optimises the cost on the dense feasibility check
              (checks_per_sample = 10 points per sample, zmp_margin_m = 0.01,
              sole_tolerance_m = 0.002; docs/model.md); the summary table and
              result.json report that check for every run
  [weights]   CostWeights fields (eq. 10 and penalties), e.g. w_f = 0.5, impact = 1.0
A field may also stand at the top level. Unknown names are refused.
--w-f/--w-g are EDA_Q's reward weights (eq. 15); the cost's are in [weights].

outputs in --out: result.json (written last), zmp.png, torques.png,
convergence.png, gait.png, gait.xml (MJCF with keyframes), trajectory.csv
(servo angles in degrees, two steps), checkpoints/ (the last 2 written); with
--replay also replay.json, replay.png and replay.gif (docs/walking.md).
A checkpoint is written between chunks once --checkpoint-seconds have passed
since the last, and after the last chunk; each carries an integrity record.
--resume DIR continues an interrupted run from its newest intact checkpoint
with the stored settings (a damaged newer one is moved to
checkpoints-damaged/, never deleted); with no intact one it runs again from
generation 0 with the stored settings and says so; the result is bit-identical
to an uninterrupted run. It refuses a checkpoint computed in another precision
(JAX_ENABLE_X64), jax version or strategy options. A symbolic link planted in
--out (the lock, the manifest, checkpoints/, a recorded file) is never
followed: the run refuses it (exit 2).

compiled programs are kept in JAX's persistent cache, by default in
~/.cache/edaq_jax/jax-compile-cache (EDAQ_JAX_COMPILE_CACHE=DIR picks
another folder, EDAQ_JAX_COMPILE_CACHE=off or --no-compile-cache turns it off).

sizes are checked before anything is made: a run whose memory estimate (search
states, population reports, histories) is above half the RAM (3/4 of a GPU's
memory) or whose outputs exceed the free disk is refused with the estimate and
the limit. --overwrite removes only what earlier runs recorded writing in --out
(.edaq_jax_manifest.json) and says what it removed. A run in which no sample
had a finite cost reports "no finite evaluation" and writes no best-gait files.

exit status: 0 done; 2 bad input (one line on stderr, nothing written);
1 a file could not be written or read (full disk, no permission: one line
naming the path and the cause; the last checkpoint stays intact);
130 interrupted (SIGINT), 143 terminated (SIGTERM): the run stops where it is;
files are written atomically, so none is left half-written.
"""


def build_parser() -> argparse.ArgumentParser:
    """The parser; a flag not given is absent from the namespace (so it can be
    told apart from a default and a --config file can fill it)."""
    from edaq_jax._version import __version__
    from edaq_jax.io import run_settings
    from edaq_jax.strategies.base import CONSTRAINT_HANDLING
    from edaq_jax.strategies.edaq import READINGS

    d = run_settings.preset_config(run_settings.DEFAULT_PRESET)
    p = OneLineParser(
        prog=PROG,
        description="EDA_Q biped gait optimisation (Hu, Zhou, Sun, IROS 2006):\n"
        "by default the walking preset (docs/walking.md; the continuous EDA_Q, edaq_chain,\n"
        "its rewards EDA_Q's default pooled reading; cmaes and snes are the peers);\n"
        "--preset paper runs the paper's experiment (EDA_Q's literal reading).",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        argument_default=argparse.SUPPRESS,
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    g = p.add_argument_group("strategy (the walking preset by default)")
    g.add_argument(
        "--preset",
        type=one_of(tuple(run_settings.PRESETS)),
        help=f"starting values of every setting below (default {run_settings.DEFAULT_PRESET}: "
        f"the continuous EDA_Q ({run_settings.WALKING_STRATEGY}, its rewards EDA_Q's "
        f"{run_settings.WALKING_VARIANT} reading), 1024 x 200, refined and polished; paper: the "
        "paper's 16 x 100 experiment with EDA_Q's literal reading of eq. (12)-(17), the "
        "paper's text as written)",
    )
    g.add_argument(
        "--strategy",
        type=one_of(run_settings.STRATEGIES),
        choices=run_settings.STRATEGIES,
        help=f"optimiser (default: {d.strategy}; umda is the paper's classic EDA)",
    )
    g.add_argument(
        "--population-size", type=integer, metavar="N", help=f"N (default {d.population_size})"
    )
    g.add_argument(
        "--num-elites", type=integer, metavar="NB", help=f"Nb < N (default {d.num_elites})"
    )
    g.add_argument(
        "--num-levels", type=integer, metavar="ND", help=f"Nd >= 2 (default {d.num_levels})"
    )
    g.add_argument("--alpha", type=number, help=f"learning rate in (0, 1] (default {d.alpha})")
    g.add_argument("--gamma", type=number, help=f"EDA_Q discount in [0, 1] (default {d.gamma})")
    g.add_argument("--w-f", type=number, help=f"EDA_Q torque reward weight (default {d.w_f})")
    g.add_argument("--w-g", type=number, help=f"EDA_Q ZMP reward weight (default {d.w_g})")
    g.add_argument(
        "--edaq-variant",
        type=one_of(tuple(READINGS)),
        choices=tuple(READINGS),
        help=f"EDA_Q's reading of eq. (12)-(17), docs/edaq.md (default {d.edaq_variant})",
    )
    g.add_argument(
        "--constraint-handling",
        type=one_of(CONSTRAINT_HANDLING),
        choices=CONSTRAINT_HANDLING,
        help="selection: penalty (the paper's penalised cost) or feasibility_first "
        f"(Deb 2000; default {d.constraint_handling})",
    )
    g.add_argument(
        "--regrid-every",
        type=integer,
        metavar="K",
        help="EDA_Q/UMDA multi-resolution grid: narrow each variable's levels around its "
        f"distribution every K generations (0: fixed grid; default {d.regrid_every})",
    )
    g.add_argument(
        "--generations", type=integer, metavar="G", help=f"budget (default {d.generations})"
    )
    g.add_argument("--seed", type=integer, help=f"PRNG seed (default {d.seed})")
    g.add_argument(
        "--compare",
        action=argparse.BooleanOptionalAction,
        help="also run UMDA with the same budget and seed",
    )
    r = p.add_argument_group("input and output")
    r.add_argument("--config", metavar="FILE", help="TOML or JSON file of settings (see below)")
    r.add_argument("--model", metavar="FILE", help="TOML or JSON robot/gait file (see below)")
    r.add_argument("--out", metavar="DIR", help="output folder (default: runs/<UTC timestamp>/)")
    r.add_argument(
        "--overwrite", action="store_true", help="replace the results of an earlier run in --out"
    )
    r.add_argument(
        "--checkpoint-every",
        type=integer,
        metavar="N",
        help=f"generations per chunk; checkpoints go between chunks (default {d.checkpoint_every})",
    )
    r.add_argument(
        "--checkpoint-seconds",
        type=number,
        metavar="S",
        help="write a checkpoint after a chunk once S seconds have passed since the last "
        f"(and after the last chunk); 0: after every chunk (default {d.checkpoint_seconds:g})",
    )
    r.add_argument("--resume", metavar="DIR", help="continue the interrupted run in DIR")
    r.add_argument("--servo-hz", type=number, help=f"trajectory.csv rate (default {d.servo_hz:g})")
    r.add_argument(
        "--refine-steps",
        type=integer,
        metavar="N",
        help="after the run, N gradient steps on the best gait and the final elites "
        "(the EDA_Q -> gradient hybrid; default 0, the paper; at most "
        f"{run_settings.MAX_REFINE_STEPS}: each step is a value-and-gradient call and a row of "
        "result.json's history)",
    )
    r.add_argument(
        "--polish-iterations",
        type=integer,
        metavar="N",
        help="after the refinement, up to N SLSQP iterations on the best gait: eq. (10) on "
        "the dense grid subject to the dense check's constraints (edaq_jax.search.polish; the "
        "walking preset's 200; default 0, the paper; at most "
        f"{run_settings.MAX_POLISH_ITERATIONS}: it converges in tens)",
    )
    r.add_argument(
        "--replay",
        action="store_true",
        help="after the run, play the best gait 10 steps in MuJoCo and write replay.json, "
        "replay.png (and replay.gif where rendering works) in --out; the robustness checks "
        "(pushes, heavier torso, friction 0.4) are python -m edaq_jax.replay DIR "
        "(docs/walking.md)",
    )
    r.add_argument(
        "--no-compile-cache",
        action="store_true",
        help="do not use JAX's persistent compilation cache (also: EDAQ_JAX_COMPILE_CACHE=off)",
    )
    r.add_argument(
        "--quiet",
        action=argparse.BooleanOptionalAction,
        help="no progress bar and no summary table",
    )
    return p


class _Terminated(KeyboardInterrupt):
    """SIGTERM, handled as SIGINT is (exit status 128 + 15)."""


def _on_signal(signum: int, frame: object) -> None:
    del frame
    # Recorded, raised at the run's next safe point (edaq_jax.cli.common.check_stop).
    _cli.request_stop(_Terminated() if signum == signal.SIGTERM else KeyboardInterrupt())


def main(argv: Sequence[str] | None = None) -> int:
    signals = (signal.SIGINT, signal.SIGTERM)
    _cli.clear_stop()
    try:
        previous = {s: signal.signal(s, _on_signal) for s in signals}
    except ValueError:  # not the main thread: leave signals alone
        return _main(argv)
    try:
        return _main(argv)
    except KeyboardInterrupt as exc:  # before the run started: nothing was written
        return _stopped(exc, None)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _stopped(exc: KeyboardInterrupt, out_dir: object) -> int:
    """The line and exit status of a run stopped by SIGINT (130) or SIGTERM (143)."""
    hint = "nothing to resume yet"
    if out_dir is not None:
        from edaq_jax.io.checkpoints import latest_checkpoint

        if latest_checkpoint(out_dir) is not None:
            hint = f"continue with: python -m edaq_jax.run --resume {out_dir}"
    what = "terminated" if isinstance(exc, _Terminated) else "interrupted"
    print(f"{PROG}: {what}; {hint}", file=sys.stderr)
    return 143 if isinstance(exc, _Terminated) else 130


def _main(argv: Sequence[str] | None) -> int:
    from edaq_jax.cli.summary import format_summary  # imports JAX (seconds)
    from edaq_jax.io import compile_cache
    from edaq_jax.io.config import ConfigError
    from edaq_jax.io.progress import phase
    from edaq_jax.search import checkpointed, preflight

    _cli.check_stop()
    parser = build_parser()
    values = vars(parser.parse_args(argv))
    config_file = values.pop("config", None)
    resume = values.pop("resume", None)
    overwrite = values.pop("overwrite", False)
    replay = values.pop("replay", False)
    if replay:  # the replay extra, checked before the run, not after it
        from edaq_jax.biped.simulate import MUJOCO_MISSING, mujoco_available

        if not mujoco_available():
            print(f"{PROG}: error: --replay: {MUJOCO_MISSING}", file=sys.stderr)
            return 2
    compile_cache.configure(enabled=not values.pop("no_compile_cache", False))
    try:
        # The first thing a run does after JAX's import: the input's checks (at
        # once) and the memory estimate, which traces the gait report (seconds).
        # On a terminal only: a refusal after the estimate is then still the one
        # line a pipe or a log receives.
        ticking = not values.get("quiet") and sys.stderr.isatty()
        with phase("checking the run's input and size", "checking", ticking, 2.0):
            plan = preflight.prepare_run(
                values, config_file=config_file, resume=resume, overwrite=overwrite
            )
    except ValueError as exc:  # ConfigError, or a library check naming its field
        parser.error(str(exc))
    _cli.check_stop()
    try:
        with _cli.library_messages(quiet=plan.quiet):
            result = checkpointed.execute(plan)
    except ConfigError as exc:
        parser.error(str(exc))
    except KeyboardInterrupt as exc:
        return _stopped(exc, plan.out_dir)
    except Exception as exc:
        err = _cli.os_error_of(exc)
        if err is None:
            raise
        print(f"{PROG}: error: {_cli.os_error_line(err, plan.out_dir)}", file=sys.stderr)
        return 1
    if not plan.quiet:
        print(format_summary(result))
    if replay:
        _cli.stage_messages(quiet=plan.quiet)("loading MuJoCo for the replay ...")
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering, before mujoco loads
        from edaq_jax.cli import replay_tool as replay_module

        try:
            report = replay_module.replay_run(
                plan.out_dir,
                overwrite=True,
                with_robustness=False,
                written_by=replay_module.RUN_REPLAY,
                progress=None if plan.quiet else _cli.stage_messages(quiet=False),
            )
        except ValueError as exc:
            parser.error(str(exc))
        if not plan.quiet:
            print(f"replay: {replay_module.summary_line(report)}")
    if not plan.quiet:
        print(f"outputs in {plan.out_dir}")
    return 0


if __name__ == "__main__":
    _cli.run_command(main, PROG)  # signals after the outputs, XLA teardown: see there
