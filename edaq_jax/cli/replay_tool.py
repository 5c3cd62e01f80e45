"""The replay's body: play a run folder's best gait in MuJoCo and write what it measured.

``replay_run`` reads DIR/result.json, simulates (``edaq_jax.biped.simulate``)
and writes DIR/replay.json, DIR/replay.png and, where rendering works,
DIR/replay.gif (``edaq_jax.io.replay_files``); ``summary_line`` is the line
the commands print.  The command is ``python -m edaq_jax.replay DIR``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from edaq_jax.biped.balance import Balance
from edaq_jax.biped.ground import GROUND_ALLOWED
from edaq_jax.biped.planned import gait_diagnostics
from edaq_jax.biped.simulate import (
    DEFAULT_PUSHES_NS,
    OPEN_LOOP,
    WALK_MAX_FOOT_SLIP_M,
    WALK_MIN_DISTANCE_RATIO,
    ReplayConfig,
    robustness,
    simulate,
)
from edaq_jax.cli.common import number
from edaq_jax.io import export
from edaq_jax.io.replay_files import (
    ANIMATION_FILE,
    PLOT_FILE,
    REPLAY_FILE,
    load_run,
    plot_replay,
    render_gif,
)

__all__ = [
    "MAX_PHYSICS_STEPS",
    "RUN_REPLAY",
    "add_balance_flags",
    "add_ground_flag",
    "balance_fields",
    "check_replay_size",
    "replay_run",
    "summary_line",
]

# The replay's bounds, checked before it simulates (check_replay_size).  Time:
# MuJoCo takes at least ~10 us a physics step of this 9-link biped on a CPU (the
# servo and balance controller add Python work per servo tick), so 10^8 steps
# are at least ~17 minutes for one walk, and the robustness checks walk it
# about 20 times more; the default walk is 2 x 10^4 (10 steps of 1 s at 0.5 ms).
MAX_PHYSICS_STEPS = 10**8
# Memory: the walk's per-tick series (joint angles, torques, CoP, the gait
# clock), measured at ~0.5 KiB per servo tick; counted at twice that, for
# retime_max_rate times the planned ticks (room for a slowed gait clock).
BYTES_PER_TICK = 1024

# replay.json's ``written_by`` when ``python -m edaq_jax.run --replay`` wrote it:
# the run's quick replay (10 steps, no robustness checks), which a replay of
# the folder replaces without --overwrite (docs/walking.md); a replay written by
# ``python -m edaq_jax.replay`` (``written_by`` REPLAY_TOOL) is kept unless
# --overwrite, since its robustness checks may have taken minutes.
RUN_REPLAY = "edaq_jax.run --replay"
REPLAY_TOOL = "edaq_jax.replay"


def check_replay_size(config: ReplayConfig, period_s: float) -> None:
    """Refuse (``ConfigError``) a replay too long to finish or to fit in memory.

    The physics steps of one walk (``num_steps`` x ``period_s`` / ``timestep_s``)
    must be at most ``MAX_PHYSICS_STEPS``; its per-tick series at most half
    the RAM.  Computes nothing.
    """
    import math

    from edaq_jax.io.config import ConfigError

    ticks = config.num_steps * period_s * config.servo_hz
    physics = ticks * config.physics_steps_per_tick
    if physics > MAX_PHYSICS_STEPS:
        field, value = "steps", config.num_steps
        if config.physics_steps_per_tick > 1000:  # the timestep is what is off
            field, value = "timestep", config.timestep_s
        raise ConfigError(
            field,
            value,
            f"a walk of at most {MAX_PHYSICS_STEPS:.0e} physics steps (steps x period "
            f"{period_s:g} s / timestep; at >= 10 us a step, about 17 minutes)",
            reason=f"{physics:.3g} physics steps",
        )
    try:
        ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        ram = 8 * 2**30
    need = math.ceil(ticks * config.retime_max_rate) * BYTES_PER_TICK
    if need > ram // 2:
        raise ConfigError(
            "steps",
            config.num_steps,
            f"a walk whose series fit in half the RAM ({ram / 2**31:.3g} GiB)",
            reason=f"about {need / 2**30:.3g} GiB",
        )


def add_balance_flags(p: argparse.ArgumentParser) -> None:
    """The balance controller's flags (``biped.balance``; docs/walking.md, "The
    balance controller"), defaults from ``ReplayConfig``; ``balance_fields``
    reads them back.  Shared by python -m edaq_jax.replay and experiments/walk_check.py."""
    d = ReplayConfig()
    p.add_argument(
        "--pitch-feedback",
        type=number,
        default=d.pitch_feedback,
        help=f"torso-pitch feedback gain on the stance hip, rad/rad (default {d.pitch_feedback:g})",
    )
    p.add_argument(
        "--pitch-rate-feedback",
        type=number,
        default=d.pitch_rate_feedback,
        help=f"its rate term, s (default {d.pitch_rate_feedback:g})",
    )
    p.add_argument(
        "--ankle-cop-margin",
        default=_cop_text(d.ankle_cop_margin_m),
        metavar="M|off",
        help="bound the stance ankle's torque so the centre of pressure stays M m inside "
        f"the sole; off: the plain servo (default {_cop_text(d.ankle_cop_margin_m)})",
    )
    p.add_argument(
        "--foot-placement-gain",
        type=number,
        default=d.foot_placement_gain,
        help="swing foot lands this x the capture-point error beyond the deadband ahead "
        f"(default {d.foot_placement_gain:g})",
    )
    p.add_argument(
        "--foot-placement-deadband",
        type=number,
        default=d.foot_placement_deadband_m,
        help=f"m (default {d.foot_placement_deadband_m:g})",
    )
    p.add_argument(
        "--foot-placement-max",
        type=number,
        default=d.foot_placement_max_m,
        help=f"clamp of the landing offset, m (default {d.foot_placement_max_m:g})",
    )
    toe = "same" if d.ankle_toe_margin_m is None else f"{d.ankle_toe_margin_m:g}"
    p.add_argument(
        "--ankle-toe-margin",
        default=toe,
        metavar="M|same",
        help="the ankle bound's margin on the toe side only, m (negative: the CoP may pass "
        f"the toe); same: --ankle-cop-margin (default {toe})",
    )
    p.add_argument(
        "--retime-gain",
        type=number,
        default=d.retime_gain,
        help="gait clock rate 1 + this x the capture-point error beyond the deadband, 1/m "
        f"(default {d.retime_gain:g}: the spline against the wall clock)",
    )
    p.add_argument(
        "--retime-deadband",
        type=number,
        default=d.retime_deadband_m,
        help=f"m (default {d.retime_deadband_m:g})",
    )
    p.add_argument(
        "--retime-max-rate",
        type=number,
        default=d.retime_max_rate,
        help=f"the clock rate's clamp, [1/R, R] (default {d.retime_max_rate:g})",
    )
    p.add_argument(
        "--retime-forward-only",
        action=argparse.BooleanOptionalAction,
        default=d.retime_forward_only,
        help="clamp the gait clock's rate to [1, R]: it speeds a step up, never slows it "
        "(default off)",
    )
    p.add_argument(
        "--touchdown-reset",
        action=argparse.BooleanOptionalAction,
        default=d.touchdown_reset,
        help="an early swing touchdown jumps the gait clock to heel strike (default off)",
    )
    p.add_argument(
        "--open-loop",
        action="store_true",
        help="no balance controller and no re-timing: the gains above 0, the bound and "
        "the reset off (the gait's spline alone)",
    )


def add_ground_flag(p: argparse.ArgumentParser) -> None:
    """``--ground`` (``ReplayConfig.ground``; docs/walking.md, "Longer walks and
    harder ground").  Shared by python -m edaq_jax.replay and experiments/walk_check.py."""
    p.add_argument(
        "--ground",
        default=ReplayConfig().ground,
        metavar="flat|slope:DEG|steps:HEIGHT_M",
        help=f"the ground: {GROUND_ALLOWED}; a staircase's treads are one step long, "
        "its risers half way between the planned footholds (default %(default)s)",
    )


def _cop_text(margin: float | None) -> str:
    return "off" if margin is None else f"{margin:g}"


def _cop_margin(text: str) -> float | None:
    """--ankle-cop-margin: a number (m) or off."""
    if text.strip().lower() == "off":
        return None
    try:
        return float(text)
    except ValueError:
        raise ValueError(
            f"ReplayConfig.ankle_cop_margin_m = {text!r}: must be a number >= 0 (m) or off"
        ) from None


def balance_fields(args: argparse.Namespace) -> dict:
    """The balance controller's ReplayConfig fields from the flags (all off with --open-loop)."""
    if args.open_loop:
        return dict(OPEN_LOOP)
    return {
        "pitch_feedback": args.pitch_feedback,
        "pitch_rate_feedback": args.pitch_rate_feedback,
        "ankle_cop_margin_m": _cop_margin(args.ankle_cop_margin),
        "foot_placement_gain": args.foot_placement_gain,
        "foot_placement_deadband_m": args.foot_placement_deadband,
        "foot_placement_max_m": args.foot_placement_max,
        "ankle_toe_margin_m": _toe_margin(args.ankle_toe_margin),
        "retime_gain": args.retime_gain,
        "retime_deadband_m": args.retime_deadband,
        "retime_max_rate": args.retime_max_rate,
        "retime_forward_only": args.retime_forward_only,
        "touchdown_reset": args.touchdown_reset,
    }


def _toe_margin(text: str) -> float | None:
    """--ankle-toe-margin: a number (m) or same."""
    if text.strip().lower() == "same":
        return None
    try:
        return float(text)
    except ValueError:
        raise ValueError(
            f"ReplayConfig.ankle_toe_margin_m = {text!r}: must be a number (m) or same"
        ) from None


def replay_run(
    run_dir: str | os.PathLike,
    config: ReplayConfig | None = None,
    *,
    with_robustness: bool = True,
    render: bool = True,
    overwrite: bool = False,
    impulses_ns: Sequence[float] | None = None,
    written_by: str = REPLAY_TOOL,
    progress: Any = None,
) -> dict[str, Any]:
    """Replay a run folder's best gait; writes replay.json, replay.png (and replay.gif).

    ``config.servo_hz`` defaults to the run's servo_hz.  An existing
    replay.json is replaced when the run wrote it (``written_by`` RUN_REPLAY:
    its quick replay) or with ``overwrite``; otherwise refused (``ConfigError``,
    one line).  ``written_by`` is recorded in replay.json.  ``progress``:
    called with a one-line stage message before each long phase (None: silent).
    Returns the content of replay.json.
    """
    from edaq_jax.io.config import ConfigError

    out = Path(run_dir)
    model, gait, key_poses, result = load_run(out)
    if (out / REPLAY_FILE).exists() and not overwrite:
        previous = _written_by(out / REPLAY_FILE)
        if previous != RUN_REPLAY:
            raise ConfigError(
                "DIR",
                str(run_dir),
                "--overwrite to replace it",
                reason=f"{REPLAY_FILE} there was written by "
                f"{previous or 'an earlier replay'}, not by the run's --replay",
            )
    say = progress or (lambda message: None)
    if config is None:
        servo_hz = float(result.get("config", {}).get("servo_hz", ReplayConfig.servo_hz))
        config = ReplayConfig(servo_hz=servo_hz)
    check_replay_size(config, float(gait.period_s))
    Balance.check_config(model, config)  # all input checked before the first line
    say(f"replaying {config.num_steps} steps in MuJoCo ...")
    with _step_bar(config.num_steps, progress is None) as bar:
        sim = simulate(model, gait, key_poses, config, step_callback=lambda step: bar.update(1))
    report: dict[str, Any] = {
        "written_by": written_by,
        "gait_feasible": result.get("feasible"),
        "seed": result.get("seed"),
        "config": dataclasses.asdict(config),
        **sim["metrics"],
        # What ``walked`` means: no fall and these two (docs/walking.md).
        "walk_criteria": {
            "min_distance_ratio": WALK_MIN_DISTANCE_RATIO,
            "max_foot_slip_m": WALK_MAX_FOOT_SLIP_M,
        },
        "gait_diagnostics": gait_diagnostics(model, gait, key_poses),
    }
    if with_robustness:
        ladder = DEFAULT_PUSHES_NS if impulses_ns is None else impulses_ns
        say(
            f"robustness: {config.num_steps} steps each with a heavier torso, friction 0.4, "
            f"from rest, and {len(ladder)} pushes each way ..."
        )
        # At most 3 + 2 x len(ladder) walks (a ladder stops at its first fall).
        walks = (3 + 2 * len(ladder)) * config.num_steps
        with _step_bar(walks, progress is None, "robustness") as bar:
            report["robustness"] = robustness(
                model, gait, key_poses, config, ladder, step_callback=lambda step: bar.update(1)
            )
    title = summary_line(report)
    from edaq_jax.cli.common import naming
    from edaq_jax.io.rundir import MANIFEST_FILE, record_written  # for the run's --overwrite

    with naming(out / MANIFEST_FILE):
        record_written(out, PLOT_FILE, REPLAY_FILE, *([ANIMATION_FILE] if render else []))
    with naming(out / PLOT_FILE):
        plot_replay(sim, model, out / PLOT_FILE, title)
    report["plot"] = PLOT_FILE
    report["animation"] = None
    if render:
        # The GIF's frames at render_gif's 25 per second of the walk (fewer if it falls).
        frames = math.ceil(config.num_steps * float(gait.period_s) * 25.0) + 1
        say(f"rendering {ANIMATION_FILE}: {frames} frames ...")
        with (
            naming(out / ANIMATION_FILE),
            _step_bar(frames, progress is None, "render", "frame") as bar,
        ):
            reason = render_gif(
                model,
                gait,
                key_poses,
                config,
                out / ANIMATION_FILE,
                frame_done=lambda: bar.update(1),
                encoding=lambda: (bar.close(), say(f"encoding {ANIMATION_FILE} ...")),
            )
        report["animation"] = ANIMATION_FILE if reason is None else reason
    report = export.to_strict_json(report)
    with naming(out / REPLAY_FILE):
        export.write_json_atomic(out / REPLAY_FILE, report)
    return report


def _step_bar(total: int, quiet: bool, desc: str = "replay", unit: str = "step") -> Any:
    """A tqdm bar on stderr over the walk's steps or frames (disabled when ``quiet``)."""
    import sys

    from tqdm import tqdm

    return tqdm(
        total=total,
        unit=unit,
        desc=desc,
        file=sys.stderr,
        disable=quiet,
        dynamic_ncols=True,
    )


def _written_by(path: Path) -> str | None:
    """replay.json's ``written_by`` (None for a file without it or unreadable)."""
    import json

    try:
        value = json.loads(path.read_text()).get("written_by")
    except (OSError, ValueError, AttributeError):
        return None
    return value if isinstance(value, str) else None


def summary_line(report: dict[str, Any]) -> str:
    """One line: walked N steps, stayed up but did not walk (why), or fell; then
    the distance, tracking and torque (and the pushes survived)."""
    n = report["config"]["num_steps"]
    ground = report["config"].get("ground", "flat")
    on = "" if ground == "flat" else f" on {ground}"
    if report["walked"]:
        head = f"walked {n} steps{on}"
    elif not report["fell"]:
        why = "; ".join(report.get("walk_shortfalls") or [])
        head = f"stayed up {n} steps{on} but did not walk ({why})"
    else:
        head = f"fell in step {report['steps_completed'] + 1} of {n}{on} ({report['fall_reason']})"
    text = (
        f"{head}: {report['distance_m']:.3f} m of {report['planned_distance_m']:.3f} m, "
        f"tracking rms {report['tracking_rms_deg']:.1f} deg, "
        f"peak torque {report['peak_torque_nm']:.2f} / {report['torque_limit_nm']:.2f} N m"
    )
    rob = report.get("robustness")
    if rob:
        text += (
            f"; pushes survived: {rob['push_forward']['largest_survived_ns']:.1f} N s forward, "
            f"{rob['push_backward']['largest_survived_ns']:.1f} N s backward"
        )
    return text
