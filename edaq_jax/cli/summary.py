"""What ``edaq_jax.run`` prints: the closing table of a run.

``format_summary`` is one column per strategy run: the best cost (and, with
the refinement and the polish, each phase's), the constraints, the dense
check, torque, energy, evaluations and timings.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np

from edaq_jax.biped.cost import CONSTRAINTS, dense_summary
from edaq_jax.io import run_settings
from edaq_jax.io.config import strategy_label
from edaq_jax.io.results import NO_FINITE, ExperimentResult, best_gait_name
from edaq_jax.strategies.edaq import DEFAULT_VARIANT

__all__ = ["format_summary", "phase_story"]

# The dense constraints measured in metres (printed in mm) and in radians;
# the others are in their own units (N, N m, rad/s), printed as they are.
_METRES = ("ZM", "GND", "SOLE")
_RADIANS = ("TP",)


def format_summary(result: ExperimentResult) -> str:
    """The closing table: one column per strategy run."""
    runs = list(result.runs.values())
    rows: list[tuple[str, list[str]]] = []

    def row(label: str, values: list[Any], fmt: str = "{:.6g}") -> None:
        rows.append((label, [v if isinstance(v, str) else fmt.format(v) for v in values]))

    def gait_row(label: str, values: list[Any], fmt: str = "{:.6g}") -> None:
        """A row about the best gait: "-" for a run that found none."""
        row(label, [v if r.found else "-" for v, r in zip(values, runs, strict=True)], fmt)

    refined = any(r.refine is not None for r in runs)
    if refined:
        # The strategy's own result first, then the refinement as its own phase,
        # so a refined run is never compared with an unrefined one on one row.
        row(
            "best cost, generations",
            [r.best_cost if r.refine is None else r.refine["eda_best_cost"] for r in runs],
        )
        row(
            "best cost, after refinement",
            ["-" if r.refine is None else r.refine["refined_best_cost"] for r in runs],
        )
        row(
            "refinement",
            [
                "-"
                if r.refine is None
                else f"{r.refine['steps']} steps x {r.refine['num_starts']} starts"
                for r in runs
            ],
        )
    if refined or any(r.polish is not None for r in runs):
        gait_row(
            "search's best: dense-feasible",
            ["yes" if _search_dense_feasible(r) else "no" for r in runs],
        )
    if any(r.polish is not None for r in runs):
        gait_row(
            "dense-feasible before the polish",
            ["-" if r.polish is None else _yes(r.polish["dense_feasible_start"]) for r in runs],
        )
        row(
            "polish (SLSQP, dense constraints)",
            [
                "-"
                if r.polish is None
                else f"{r.polish['iterations']} iterations, "
                + ("accepted" if r.polish["accepted"] else "not accepted")
                for r in runs
            ],
        )
        row(
            "best cost, after polish",
            ["-" if r.polish is None else r.polish["cost"] for r in runs],
        )
    row(
        "best cost" + (" (of the whole run)" if refined else ""),
        [r.best_cost if r.found else NO_FINITE for r in runs],
    )
    row(
        "first generation best",
        [float(r.first_report.cost) if r.first_found else NO_FINITE for r in runs],
    )
    gait_row("feasible", ["yes" if bool(r.report.feasible) else "no" for r in runs])
    for name in CONSTRAINTS:
        gait_row(
            f"{name} max violation",
            [
                f"{float(r.report.max_violation[name]):.3g}"
                + ("" if bool(r.report.satisfied[name]) else " !")
                for r in runs
            ],
        )
    gait_row("ZMP margin min (m)", [float(np.min(r.report.zmp_margin_m)) for r in runs], "{:.4g}")
    dense = [dense_summary(r.report) for r in runs]
    gait_row(
        f"feasible, dense ({dense[0]['check_points_per_step']}/step)",
        ["yes" if d["feasible"] else "no" for d in dense],
    )
    gait_row(
        "dense: violated",
        [
            " ".join(k for k, v in d["constraints"].items() if not v["satisfied"]) or "-"
            for d in dense
        ],
    )
    for key in ("zmp_margin_min", "foot_height_min", "front_sole_lift", "front_sole_slide"):
        gait_row(f"dense: {key.replace('_', ' ')} (m)", [d[f"{key}_m"] for d in dense], "{:.4g}")
    gait_row("peak torque (N m)", [float(np.max(np.abs(r.report.tau))) for r in runs], "{:.4g}")
    gait_row(
        "impact energy loss (J)", [float(r.report.impact_energy_loss_j) for r in runs], "{:.4g}"
    )
    row("evaluations" + (", generations" if refined else ""), [r.evaluations for r in runs], "{:d}")
    if refined:
        row(
            "evaluation equivalents, total",
            [
                r.evaluations if r.refine is None else r.refine["evaluation_equivalents"]
                for r in runs
            ],
            "{:,.0f}",
        )
    row("compile time (s)", [r.compile_time_s for r in runs], "{:.2f}")
    row("run time (s)", [r.run_time_s for r in runs], "{:.3f}")
    c = result.config
    names = {r.name: strategy_label(r.name, c.edaq_variant) for r in runs}
    header = ("", [names[r.name] for r in runs])
    width = max(len(label) for label, _ in rows)
    cols = [max(len(header[1][i]), *(len(vals[i]) for _, vals in rows)) for i in range(len(runs))]
    lines = []
    for label, vals in [header, *rows]:
        cells = "  ".join(v.rjust(w) for v, w in zip(vals, cols, strict=True))
        lines.append(f"{label.ljust(width)}  {cells}")
    variant = ""
    if c.strategy == "edaq":
        variant = f", EDA_Q reading {c.edaq_variant}"
        if c.edaq_variant != DEFAULT_VARIANT:  # say how to run the default
            variant += f" (the default is {DEFAULT_VARIANT}: --edaq-variant {DEFAULT_VARIANT})"
    lines.append(
        f"(preset {c.preset}: {c.generations} generations x {c.population_size} samples"
        f"{variant}, seed {c.seed}; '!' marks a violated constraint)"
    )
    peer_line = walking_peer_line(c.preset, c.strategy)
    if peer_line:
        lines.append(peer_line)
    for r in runs:
        if r.found and (r.refine is not None or r.polish is not None):
            prefix = f"{names[r.name]}, " if len(runs) > 1 else ""
            lines += [prefix + line for line in phase_story(r, c.generations)]
        if not r.found:
            lines.append(
                f"{names[r.name]}: {NO_FINITE} in {r.evaluations} samples: no best "
                "gait (its rows are '-'; no gait figures, gait.xml or trajectory.csv)"
            )
    phases = ", ".join(f"{k} {v:.2f} s" for k, v in result.compile_phases.items())
    if phases:
        lines.append(f"compile: {phases} (cache: {_cache_text()})")
    lines.append(
        f"checkpoints: {result.checkpoints_written} written, "
        f"{result.checkpoint_time_s:.2f} s waited for"
    )
    return "\n".join(lines)


def walking_peer_line(preset: str, strategy: str) -> str | None:
    """The walking preset's search against the peer ahead of it, or None.

    The numbers are the pre-registered comparison's (docs/results.md,
    "EDA_Q against CMA-ES"): the line says by how much the peer was ahead
    and how to pick it, on a run of the preset's own search, and how many
    seeds' final gaits walked with each on the preset itself ("Every
    strategy on the 10 cm preset").
    """
    if preset != "walking" or strategy != run_settings.WALKING_STRATEGY:
        return None
    name, label, peer, ours = run_settings.WALKING_PEER
    peer_walks, ours_walk, seeds = run_settings.WALKING_PEER_WALKS
    return (
        f"search: {strategy_label(strategy)}, the best EDA_Q form of the pre-registered "
        f"comparison; {label} was {100 * (ours / peer - 1):.0f} % ahead of it there "
        f"(median best cost {peer:.4g} against {ours:.4g} on the gait at 1024 x 200, "
        f"30 seeds; docs/results.md): --strategy {name} runs it, but on this preset "
        f"its final gait walked open loop on {peer_walks} of {seeds} seeds, this "
        f"search's on {ours_walk}"
    )


def _violation(name: str, value: float) -> str:
    if name in _METRES:
        return f"{name} {value * 1e3:.2g} mm"
    if name in _RADIANS:
        return f"{name} {value:.2g} rad"
    return f"{name} {value:.3g}"


def phase_story(run: Any, generations: int) -> list[str]:
    """One line per phase of a run saying why its best cost changed (or did not).

    The generations, then the refinement and the polish when they ran; the
    last line names the gait the run reports (``best_gait_name``).
    """
    if not run.found:
        return []
    refine, polish = run.refine, run.polish
    search_cost = run.best_cost if refine is None else refine["eda_best_cost"]
    if polish is not None and refine is None:
        search_cost = polish["cost_start"]
    lines = [f"generations: the search's best gait costs {search_cost:.6g}"]
    start = "search's gait"
    if refine is not None:
        if refine["refined_best_cost"] < refine["eda_best_cost"]:
            start = "refined gait"
            lines.append(
                f"refinement: {refine['steps']} gradient steps from {refine['num_starts']} "
                f"starts lowered the best cost to {refine['refined_best_cost']:.6g}"
            )
        else:
            lines.append(
                f"refinement: {refine['steps']} gradient steps from {refine['num_starts']} "
                f"starts found nothing below {refine['eda_best_cost']:.6g}; the search's gait stays"
            )
    if polish is not None:
        violated = ", ".join(
            _violation(k, v) for k, v in polish.get("dense_violations_start", {}).items()
        )
        if not polish["dense_feasible_start"]:
            fails = f"the {start} fails the dense check" + (f" ({violated})" if violated else "")
            if polish["accepted"]:
                higher = polish["cost"] > polish["cost_start"]
                lines.append(
                    f"polish: {fails}; the dense-feasible polished gait costs {polish['cost']:.6g}"
                    + (
                        f" (more than the {start}'s {polish['cost_start']:.6g}: the price "
                        "of passing)"
                        if higher
                        else ""
                    )
                    + " and becomes the best"
                )
            else:
                lines.append(
                    f"polish: {fails}; {polish['iterations']} SLSQP iterations found no "
                    f"dense-feasible gait ({polish['message']}), so the {start} stays"
                )
        elif polish["accepted"]:
            lines.append(
                f"polish: the {start} passes the dense check; the polished gait passes it too "
                f"at a lower cost, {polish['cost']:.6g}, and becomes the best"
            )
        else:
            why = (
                f"costs {polish['cost']:.6g}, not less"
                if polish["dense_feasible"]
                else "fails the dense check"
            )
            lines.append(
                f"polish: the {start} passes the dense check; the polished gait {why}, "
                f"so the {start} stays"
            )
    lines.append(f"reported: the {best_gait_name(run, generations)}, cost {run.best_cost:.6g}")
    return lines


def _cache_text() -> str:
    folder = jax.config.jax_compilation_cache_dir
    return folder if folder and jax.config.jax_enable_compilation_cache else "off"


def _yes(flag: Any) -> str:
    return "yes" if flag else "no"


def _search_dense_feasible(run: Any) -> bool:
    """Whether the search's own best gait (before refinement and polish) passed
    the dense check: recorded by the refinement, else the polish's start, else
    the run's gait itself."""
    if run.refine is not None and "search_dense_feasible" in run.refine:
        return bool(run.refine["search_dense_feasible"])
    if run.refine is None and run.polish is not None:
        return bool(run.polish["dense_feasible_start"])
    return bool(run.report.dense_feasible)
