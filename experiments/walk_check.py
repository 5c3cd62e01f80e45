"""Do the default preset's gaits walk?  Many seeds, each run then replayed in MuJoCo.

For each seed 0 .. S-1: ``python -m edaq_jax.run`` with the default preset
(or the overrides given) into OUT/seed_<k>/, then ``edaq_jax.replay`` of its
best gait (N steps, with the robustness replays, on the ground given) there.
Reports the share of seeds whose gait is feasible (as result.json says; on
the dense grid where result.json carries that check), the share that walks N
steps (no fall, at least 80 % of the planned distance, no foot slip over
2 cm: replay.json's ``walked``) and the share that stays up, the median
distance, of the whole walk and of its second half (the steady state), the
median foot slip, the median largest push survived (forward, backward and
the smaller of the two), how different the seeds' final gaits are (the
largest key-pose distance between two of them, and the number of distinct
gaits: ``gait_spread``) and the median time per run.  Writes
OUT/walk_check.json and prints a Markdown table; with ``--update-docs`` it
also writes that table into docs/results.md (between the walk_check
markers) and a strip of frames of seed 0's walk to
docs/figures/walk_strip.png.  Full size (docs/walking.md)::

    .venv/bin/python experiments/walk_check.py --seeds 30 --out runs/walk_check

A seed whose OUT/seed_<k>/result.json exists, from the same run
configuration (the preset's values included: ``_cli.run_or_reuse``), is not
run again (the replay is redone): an interrupted check continues.
Importable: ``run_walk_check(num_seeds=2, ...)``.
"""

from __future__ import annotations

import argparse
import itertools
import os
import statistics
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edaq_jax.biped import simulate as sim
from edaq_jax.cli import replay_tool
from edaq_jax.cli.common import OneLineParser, integer, one_of
from edaq_jax.io import export, replay_files, run_settings

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _cli  # noqa: E402

# Two seeds' gaits within this (max |difference| over key poses and joints)
# count as one gait: the float32 round-off of one optimum is ~1e-5 rad, and
# 1e-3 rad (0.06 deg) moves a foot by well under a millimetre.
SAME_GAIT_RAD = 1e-3

DOCS_BEGIN = "<!-- walk_check:begin -->"
DOCS_END = "<!-- walk_check:end -->"
ROOT = Path(__file__).resolve().parents[1]


def _dense_feasible(result: Mapping[str, Any]) -> bool | None:
    """Feasibility on the dense check grid (result.json's ``dense_check``)."""
    dense = result.get("dense_check")
    if isinstance(dense, Mapping) and "feasible" in dense:
        return bool(dense["feasible"])
    return None


def run_walk_check(
    num_seeds: int = 2,
    out_dir: str | os.PathLike = "runs/walk_check",
    run_overrides: Mapping[str, Any] | None = None,
    num_steps: int = 10,
    impulses_ns: Sequence[float] = sim.DEFAULT_PUSHES_NS,
    with_robustness: bool = True,
    balance: Mapping[str, Any] | None = None,
    first_seed: int = 0,
    progress: bool = False,
    ground: str = "flat",
) -> dict[str, Any]:
    """Run and replay ``num_seeds`` seeds; the per-seed rows and the summary.

    Args:
      num_seeds: seeds first_seed .. first_seed + num_seeds - 1.
      out_dir: one sub-folder per seed, and walk_check.json.
      run_overrides: run settings to change from the default preset, as
        ``preflight.prepare_run`` takes them (e.g. ``{"preset": "paper",
        "generations": 2}`` for a small check); default none.
      num_steps: steps each replay walks (``ReplayConfig`` defaults otherwise,
        at the run's servo rate).
      impulses_ns: the push ladder of the robustness replays.
      with_robustness: also the heavier torso, friction 0.4, from rest, pushes.
      balance: the replays' balance-controller fields of ``ReplayConfig``
        (``sim.OPEN_LOOP`` plays open loop); default: ReplayConfig's.
      first_seed: the first seed (the balance controller's gains were tuned
        on seeds 100-104, docs/walking.md, away from the evaluation's 0-29).
      progress: a bar on stderr over the seeds, naming the phase of the
        current one (its run, its replay); off by default (tests).
      ground: the replays' ground (``ReplayConfig.ground``: flat, slope:DEG,
        steps:HEIGHT_M).

    Returns:
      JSON-ready dict: ``rows`` (one per seed) and ``summary``.
    """
    if isinstance(num_seeds, bool) or not isinstance(num_seeds, int) or num_seeds < 1:
        raise ValueError(f"num_seeds = {num_seeds!r}: must be an integer >= 1")
    if isinstance(first_seed, bool) or not isinstance(first_seed, int) or first_seed < 0:
        raise ValueError(f"first_seed = {first_seed!r}: must be an integer >= 0")
    run_overrides = dict(run_overrides or {})
    for key in ("seed", "out", "quiet"):
        if key in run_overrides:
            raise ValueError(f"run_overrides.{key}: set by walk_check itself; leave it out")
    run_settings.load_run_config(run_overrides)  # the preset merged and checked: before any run
    balance = balance_settings(sim.ReplayConfig(**dict(balance or {}), ground=ground))
    out_root = Path(out_dir)
    rows = []
    bar = _cli.bar(num_seeds, "walk_check", quiet=not progress, unit="seed")
    for seed in range(first_seed, first_seed + num_seeds):
        out = out_root / f"seed_{seed}"
        bar.set_postfix_str(f"seed {seed}: run")
        values = {**run_overrides, "seed": seed, "out": str(out), "quiet": True}
        result, run_time_s = _cli.run_or_reuse(
            values, out, out=out_root, allowed="another --out (walk_check reruns no seed)"
        )
        bar.set_postfix_str(f"seed {seed}: replay")
        config = sim.ReplayConfig(
            num_steps=num_steps,
            servo_hz=float(result["config"]["servo_hz"]),
            ground=ground,
            **balance,
        )
        t0 = time.perf_counter()
        rep = replay_tool.replay_run(
            out,
            config,
            with_robustness=with_robustness,
            render=False,
            overwrite=True,
            impulses_ns=impulses_ns,
        )
        replay_time_s = time.perf_counter() - t0
        bar.update(1)
        row = {
            "seed": seed,
            "feasible": bool(result["feasible"]),
            "feasible_dense": _dense_feasible(result),
            "walked": rep["walked"],
            "stayed_up": not rep["fell"],
            "walk_shortfalls": rep["walk_shortfalls"],
            "fall_reason": rep["fall_reason"],
            "distance_m": rep["distance_m"],
            "distance_ratio": rep["distance_ratio"],
            "second_half_distance_ratio": rep["second_half_distance_ratio"],
            "second_half_speed_m_s": rep["second_half_speed_m_s"],
            "foot_slip_max_m": rep["foot_slip_max_m"],
            "peak_torque_nm": rep["peak_torque_nm"],
            "tracking_rms_deg": rep["tracking_rms_deg"],
            "key_poses_rad": result.get("best_key_poses_rad"),
            "run_time_s": run_time_s if run_time_s > 0 else None,
            "replay_time_s": replay_time_s,
        }
        if with_robustness:
            rob = rep["robustness"]
            fwd = rob["push_forward"]["largest_survived_ns"]
            back = rob["push_backward"]["largest_survived_ns"]
            row.update(
                push_forward_ns=fwd,
                push_backward_ns=back,
                push_both_ns=min(fwd, back),
                heavier_torso_walked=rob["torso_mass_x1.2"]["walked"],
                friction_0_4_walked=rob["friction_0.4"]["walked"],
                from_rest_walked=rob["start_from_rest"]["walked"],
            )
        rows.append(row)
    bar.close()
    out = {
        "rows": rows,
        "summary": summarise(rows),
        "run_overrides": run_overrides,
        "num_steps": num_steps,
        "first_seed": first_seed,
        "ground": ground,
        "balance": balance,
        "impulses_ns": list(impulses_ns),
    }
    out_root.mkdir(parents=True, exist_ok=True)
    export.write_json_atomic(out_root / "walk_check.json", export.to_strict_json(out))
    return export.to_strict_json(out)


BALANCE_FIELDS = (
    "pitch_feedback",
    "pitch_rate_feedback",
    "ankle_cop_margin_m",
    "foot_placement_gain",
    "foot_placement_deadband_m",
    "foot_placement_max_m",
    "ankle_toe_margin_m",
    "retime_gain",
    "retime_deadband_m",
    "retime_max_rate",
    "retime_forward_only",
    "touchdown_reset",
)


def balance_settings(config: sim.ReplayConfig) -> dict[str, Any]:
    """The balance controller's fields of a replay config."""
    return {k: getattr(config, k) for k in BALANCE_FIELDS}


def balance_label(balance: Mapping[str, Any]) -> str:
    """'open loop', or the controller's terms that are on, in words."""
    terms = []
    if balance.get("pitch_feedback") or balance.get("pitch_rate_feedback"):
        rate = balance.get("pitch_rate_feedback")
        terms.append(
            f"torso pitch {balance.get('pitch_feedback', 0):g}"
            + (f" + rate {rate:g} s" if rate else "")
        )
    if balance.get("ankle_cop_margin_m") is not None:
        terms.append(f"ankle CoP bound {balance['ankle_cop_margin_m'] * 100:g} cm")
    if balance.get("foot_placement_gain"):
        terms.append(
            f"foot placement {balance['foot_placement_gain']:g} beyond "
            f"{balance.get('foot_placement_deadband_m', 0) * 100:g} cm"
        )
    if balance.get("ankle_toe_margin_m") is not None:
        terms.append(f"toe-side margin {balance['ankle_toe_margin_m'] * 100:g} cm")
    if balance.get("retime_gain"):
        terms.append(
            f"gait clock {balance['retime_gain']:g}/m beyond "
            f"{balance.get('retime_deadband_m', 0) * 100:g} cm"
            + (" (forward only)" if balance.get("retime_forward_only") else "")
        )
    if balance.get("touchdown_reset"):
        terms.append("touchdown reset")
    return "balance controller: " + ", ".join(terms) if terms else "open loop"


def gait_spread(key_poses: Sequence[Any], same_rad: float = SAME_GAIT_RAD) -> dict[str, Any]:
    """How different the seeds' final gaits are: the largest key-pose distance
    between two of them (max |difference| over key poses and joints, rad) and the
    number of distinct gaits, gaits within ``same_rad`` of each other (directly
    or through a chain of such gaits) counted as one.  Seeds without a gait
    (None) are left out; with fewer than two gaits the distance is None."""
    gaits = [np.asarray(k, dtype=np.float64) for k in key_poses if k is not None]
    parent = list(range(len(gaits)))

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    largest = None
    for i, j in itertools.combinations(range(len(gaits)), 2):
        d = float(np.max(np.abs(gaits[i] - gaits[j])))
        largest = d if largest is None else max(largest, d)
        if d <= same_rad:
            parent[root(j)] = root(i)
    distinct = len({root(i) for i in range(len(gaits))})
    return {"gait_spread_rad": largest, "distinct_gaits": distinct}


def _median(values: Sequence[Any]) -> float | None:
    vals = [v for v in values if v is not None]
    return statistics.median(vals) if vals else None


def summarise(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Shares and medians over the seeds (None where no seed reports the field)."""
    n = len(rows)

    def share(field: str) -> float | None:
        vals = [r[field] for r in rows if r.get(field) is not None]
        return sum(bool(v) for v in vals) / len(vals) if vals else None

    return {
        "num_seeds": n,
        "feasible_share": share("feasible"),
        "feasible_dense_share": share("feasible_dense"),
        "walked_share": share("walked"),
        "stayed_up_share": share("stayed_up"),
        "median_distance_m": _median([r["distance_m"] for r in rows]),
        "median_distance_ratio": _median([r["distance_ratio"] for r in rows]),
        "median_second_half_distance_ratio": _median(
            [r.get("second_half_distance_ratio") for r in rows]
        ),
        "median_second_half_speed_m_s": _median([r.get("second_half_speed_m_s") for r in rows]),
        "median_foot_slip_m": _median([r.get("foot_slip_max_m") for r in rows]),
        "median_push_forward_ns": _median([r.get("push_forward_ns") for r in rows]),
        "median_push_backward_ns": _median([r.get("push_backward_ns") for r in rows]),
        "median_push_both_ns": _median([r.get("push_both_ns") for r in rows]),
        "heavier_torso_walked_share": share("heavier_torso_walked"),
        "friction_0_4_walked_share": share("friction_0_4_walked"),
        "from_rest_walked_share": share("from_rest_walked"),
        "median_run_time_s": _median([r["run_time_s"] for r in rows]),
        "median_replay_time_s": _median([r["replay_time_s"] for r in rows]),
        **gait_spread([r.get("key_poses_rad") for r in rows]),
    }


def _fmt(value: Any, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def markdown_table(check: Mapping[str, Any], command: str) -> str:
    """The summary as a Markdown table, with the command that produced it."""
    s = check["summary"]
    n = check["num_steps"]
    ground = check.get("ground", "flat")
    where = f"{balance_label(check['balance'])}" + ("" if ground == "flat" else f", {ground}")
    slip = s.get("median_foot_slip_m")
    rows = [
        (
            "seeds",
            f"{s['num_seeds']} ({check.get('first_seed', 0)}.."
            f"{check.get('first_seed', 0) + s['num_seeds'] - 1})",
        ),
        ("feasible (result.json, 20 samples per step)", _fmt(s["feasible_share"], ".0%")),
        ("feasible on the dense grid", _fmt(s["feasible_dense_share"], ".0%")),
        (
            f"walks {n} steps in MuJoCo ({where}; no fall, >= "
            f"{sim.WALK_MIN_DISTANCE_RATIO:.0%} of the planned distance, foot slip <= "
            f"{sim.WALK_MAX_FOOT_SLIP_M * 100:g} cm)",
            _fmt(s["walked_share"], ".0%"),
        ),
        (f"stays up {n} steps (no fall)", _fmt(s.get("stayed_up_share"), ".0%")),
        ("median distance (m)", _fmt(s["median_distance_m"], ".3f")),
        ("median distance / planned", _fmt(s["median_distance_ratio"], ".2f")),
        (
            f"median distance / planned over the second half (steps {n // 2 + 1}-{n})",
            _fmt(s.get("median_second_half_distance_ratio"), ".2f"),
        ),
        (
            "median speed over the second half (m/s)",
            _fmt(s.get("median_second_half_speed_m_s"), ".3f"),
        ),
        ("median largest foot slip (cm)", _fmt(None if slip is None else slip * 100, ".1f")),
        ("median largest push survived, forward (N s)", _fmt(s["median_push_forward_ns"], ".1f")),
        (
            "median largest push survived, backward (N s)",
            _fmt(s["median_push_backward_ns"], ".1f"),
        ),
        ("median largest push survived both ways (N s)", _fmt(s["median_push_both_ns"], ".1f")),
        ("walks with the torso 20 % heavier", _fmt(s["heavier_torso_walked_share"], ".0%")),
        ("walks on friction 0.4", _fmt(s["friction_0_4_walked_share"], ".0%")),
        ("walks from rest", _fmt(s["from_rest_walked_share"], ".0%")),
        (
            "largest key-pose distance between two seeds' gaits (rad)",
            _fmt(s.get("gait_spread_rad"), ".2g"),
        ),
        (
            f"distinct gaits (within {SAME_GAIT_RAD:g} rad counted as one)",
            _fmt(s.get("distinct_gaits"), "d"),
        ),
        ("median time per run (s, noisy shared CPU)", _fmt(s["median_run_time_s"], ".1f")),
        ("median time per replay (s)", _fmt(s["median_replay_time_s"], ".1f")),
    ]
    lines = ["| measure | value |", "|---|---|"]
    lines += [f"| {a} | {b} |" for a, b in rows]
    lines += ["", f"Command: `{command}`"]
    return "\n".join(lines)


def docs_tag(check: Mapping[str, Any]) -> str:
    """The results.md markers' tag of a check: ``walk_check``, ``_open_loop`` after
    it when open loop, then ``_<N>_steps`` for other than 10 steps and the ground
    (``_slope_2``, ``_steps_0.01``) when not flat, so each table has its own place."""
    tag = "walk_check"
    if balance_label(check["balance"]) == "open loop":
        tag += "_open_loop"
    if check["num_steps"] != 10:
        tag += f"_{check['num_steps']}_steps"
    ground = check.get("ground", "flat")
    if ground != "flat":
        tag += "_" + ground.replace(":", "_")
    return tag


def update_docs(table: str, results_md: Path, tag: str = "walk_check") -> None:
    """Put ``table`` between the ``tag`` markers of results.md (appended if absent):
    ``walk_check`` (the default replay) or ``walk_check_open_loop``."""
    begin, end = f"<!-- {tag}:begin -->", f"<!-- {tag}:end -->"
    _cli.write_block(
        results_md, begin, end, table + "\n", "Walking in MuJoCo (experiments/walk_check.py)"
    )


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog="walk_check.py",
        description=__doc__.splitlines()[0],
        epilog="Run options not given keep the default preset of python -m edaq_jax.run.",
    )
    p.add_argument(
        "--seeds", type=integer, default=30, help="N seeds: FIRST .. FIRST+N-1 (default 30)"
    )
    p.add_argument(
        "--first-seed", type=integer, default=0, metavar="FIRST", help="the first seed (default 0)"
    )
    p.add_argument("--out", default="runs/walk_check", help="output folder (default %(default)s)")
    p.add_argument(
        "--preset",
        type=one_of(tuple(run_settings.PRESETS)),
        choices=tuple(run_settings.PRESETS),
        default=None,
        help=f"run preset (default: the run's, {run_settings.DEFAULT_PRESET})",
    )
    p.add_argument(
        "--strategy",
        type=one_of(run_settings.STRATEGIES),
        choices=run_settings.STRATEGIES,
        default=None,
    )
    p.add_argument("--population-size", type=integer, default=None)
    p.add_argument("--num-elites", type=integer, default=None)
    p.add_argument("--generations", type=integer, default=None)
    p.add_argument("--refine-steps", type=integer, default=None)
    p.add_argument("--polish-iterations", type=integer, default=None)
    p.add_argument(
        "--model",
        default=None,
        metavar="FILE",
        help="a --model file of the runs (robot, gait and weights fields, docs/model.md)",
    )
    replay_tool.add_balance_flags(p)  # the replay's controller flags, as edaq_jax.replay has them
    replay_tool.add_ground_flag(p)
    p.add_argument("--steps", type=integer, default=10, help="replay steps (default 10)")
    p.add_argument(
        "--pushes",
        default=",".join(f"{x:g}" for x in sim.DEFAULT_PUSHES_NS),
        help="push ladder in N s, comma-separated, increasing (default %(default)s)",
    )
    p.add_argument(
        "--robustness",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the heavier-torso, friction, from-rest and push replays (default on)",
    )
    p.add_argument(
        "--update-docs",
        action="store_true",
        help="write the table into docs/results.md and the frame strip into docs/figures/",
    )
    _cli.add_version(p)
    _cli.add_quiet(p)  # the bar over the seeds
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    overrides = {
        k: v
        for k, v in {
            "preset": args.preset,
            "strategy": args.strategy,
            "population_size": args.population_size,
            "num_elites": args.num_elites,
            "generations": args.generations,
            "refine_steps": args.refine_steps,
            "polish_iterations": args.polish_iterations,
            "model": args.model,
        }.items()
        if v is not None
    }
    try:
        pushes = tuple(float(x) for x in args.pushes.split(",") if x.strip())
    except ValueError:
        parser.error(f"--pushes = {args.pushes!r}: must be comma-separated numbers (N s)")
    if not pushes or any(b <= a for a, b in zip(pushes[:-1], pushes[1:], strict=False)):
        parser.error(f"--pushes = {args.pushes!r}: must be increasing numbers > 0 (N s)")
    if pushes[0] <= 0:
        parser.error(f"--pushes = {args.pushes!r}: must be increasing numbers > 0 (N s)")
    if args.seeds < 1:
        parser.error(f"--seeds = {args.seeds}: must be an integer >= 1")
    if args.first_seed < 0:
        parser.error(f"--first-seed = {args.first_seed}: must be an integer >= 0")
    try:
        balance = replay_tool.balance_fields(args)
        sim.ReplayConfig(num_steps=args.steps, ground=args.ground, **balance)
        check = run_walk_check(
            args.seeds,
            args.out,
            overrides,
            args.steps,
            pushes,
            args.robustness,
            balance=balance,
            first_seed=args.first_seed,
            progress=not args.quiet,
            ground=args.ground,
        )
    except ValueError as exc:
        parser.error(str(exc))
    command = "python experiments/walk_check.py " + " ".join(argv or sys.argv[1:])
    table = markdown_table(check, command.strip())
    print(table)
    if args.update_docs:
        tag = docs_tag(check)
        update_docs(table, ROOT / "docs" / "results.md", tag)
        if args.ground != "flat":  # the figure shows the flat walk
            print("frame strip: not redrawn (it shows a walk on flat ground)")
            return 0
        os.environ.setdefault("MUJOCO_GL", "egl")
        model, gait, key_poses, _ = replay_files.load_run(
            Path(args.out) / f"seed_{args.first_seed}"
        )
        strip = ROOT / "docs" / "figures" / "walk_strip.png"
        strip_config = sim.ReplayConfig(**balance)
        reason = replay_files.frame_strip(model, gait, key_poses, strip_config, strip)
        print(f"frame strip: {strip}" if reason is None else f"frame strip: {reason}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
