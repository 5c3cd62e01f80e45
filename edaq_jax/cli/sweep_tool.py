"""The body of ``python -m edaq_jax.sweep``: validate, lock the folder, run, write.

``prepare`` validates everything and writes nothing; ``run_sweep`` runs every
chunk not yet checkpointed (a finished chunk is never rerun, a damaged one is
moved aside and run again); ``main`` is what ``edaq_jax.sweep.main`` calls
with its parser.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

# The imports read like cli/sweep_processes.py's: both drive a sweep folder end to end.
from edaq_jax.cli.common import (
    cannot_write,
    check_stop,
    clear_stop,
    os_error_of,
    stage_messages,
    stop_deferred,
    stop_signals,
    stopped_status,
)
from edaq_jax.cli.sweep_folder import (
    CHECKPOINT_DIR,
    PLAN_FILE,
    check_out,
    chunk_path,
    chunk_provenance,
    clear_recorded,
    per_run,
    record,
    report_cleared,
    sealed_chunk,
    write_atomic,
)
from edaq_jax.cli.sweep_outputs import format_summary, sizes_text, summary, write_outputs
from edaq_jax.cli.sweep_processes import is_split, main_processes, process_options
from edaq_jax.cli.sweep_spec import (
    Group,
    SweepInputError,
    SweepSpec,
    build_groups,
    resolve_request,
)
from edaq_jax.io.config import ConfigError
from edaq_jax.io.rundir import lock_out_dir

__all__ = ["chunk_files", "main", "prepare", "run_sweep", "use_every_core"]

PROG = "edaq_jax.sweep"


def run_sweep(spec: SweepSpec, groups: Sequence[Group], out: Path, quiet: bool = True) -> list[Any]:
    """Run every chunk not yet checkpointed in ``out``; return each group's per-run results.

    The results hold every run's numbers (best cost and gait, the report
    columns, its seed and hyperparameters) and no history: the histories stay
    in the chunk files (``chunk_files``), which ``write_outputs`` reads one at
    a time, so the sweep holds at most one chunk's histories in memory.

    A chunk's results are written to checkpoints/ atomically (temporary file,
    fsync, rename) as soon as it finishes, recording the sweep's plan
    (``SweepSpec.digest``), its group and chunk; a finished chunk is never
    rerun. A chunk file that is damaged (truncated, failing its checksums) or
    not this sweep's chunk (another sweep's, a sibling's) is moved to
    checkpoints-damaged/ with a warning and its chunk is run again, so a
    merge never mixes chunks of different settings.
    """
    from tqdm import tqdm

    from edaq_jax.search import sweeps

    (out / CHECKPOINT_DIR).mkdir(parents=True, exist_ok=True)
    parts: dict[tuple[int, int], Any] = {}
    for gi, g in enumerate(groups):
        for ci in range(g.plan.num_chunks):
            part = sealed_chunk(chunk_path(out, gi, ci), g.plan, ci, chunk_provenance(g, gi, ci))
            if part is not None:
                parts[gi, ci] = per_run(part)
    todo = [
        (gi, ci)
        for gi, g in enumerate(groups)
        for ci in range(g.plan.num_chunks)
        if (gi, ci) not in parts
    ]
    total = sum(g.plan.num_chunks for g in groups)
    bar = tqdm(
        total=total,
        initial=total - len(todo),
        unit="chunk",
        desc="sweep",
        file=sys.stderr,
        disable=quiet,
        dynamic_ncols=True,
    )
    with bar:
        for gi, ci in todo:
            check_stop()  # a safe point: between chunks
            g = groups[gi]
            bar.set_postfix_str(f"{g.strategy_name} {sizes_text(g.sizes)}")
            record(out, chunk_path(out, gi, ci))
            part = g.plan.run_chunk(ci)
            part.provenance = chunk_provenance(g, gi, ci)
            part.save(chunk_path(out, gi, ci))
            parts[gi, ci] = per_run(part)
            del part
            bar.update(1)
    check_stop()
    return [
        sweeps.merge_results([parts[gi, ci] for ci in range(g.plan.num_chunks)])
        for gi, g in enumerate(groups)
    ]


def chunk_files(out: Path, groups: Sequence[Group]) -> list[list[Path]]:
    """Each group's chunk files in run order: where ``run_sweep`` left its histories."""
    return [
        [chunk_path(out, gi, ci) for ci in range(g.plan.num_chunks)] for gi, g in enumerate(groups)
    ]


def use_every_core() -> int | None:
    """One JAX CPU device per core this process may run on; returns that count.

    On CPU a sweep runs its lanes one at a time on each device (``batch_size``
    1, which keeps every lane bitwise the single run), so on JAX's one CPU
    device it computes on one core while a vmapped program uses them all.
    With a device per core the run axis is sharded over them and the lane
    loops run side by side, with the same bits (docs/sweeps.md).  Does
    nothing (returns None) where ``XLA_FLAGS`` or ``JAX_NUM_CPU_DEVICES``
    already set the count, or once JAX's backends have started (a sweep
    called from a program that used JAX before).
    """
    import jax

    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return None
    if jax.config.jax_num_cpu_devices != -1:
        return None
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # no affinity on this platform
        cores = os.cpu_count() or 1
    try:
        jax.config.update("jax_num_cpu_devices", cores)
    except RuntimeError:  # the backends are up: their device count stays
        return None
    return cores


def prepare(
    values: Mapping[str, Any],
    config_file: str | None = None,
    resume: str | None = None,
    overwrite: bool = False,
) -> tuple[SweepSpec, list[Group], Path, bool]:
    """Validate everything and write nothing: (spec, groups, out dir, quiet)."""
    spec, out, quiet = resolve_request(values, config_file, resume)
    groups = build_groups(spec)
    if resume is None:
        check_out(out, overwrite)
    return spec, groups, out, quiet


def main(parser: argparse.ArgumentParser, argv: Sequence[str] | None = None) -> int:
    """``python -m edaq_jax.sweep`` with ``parser`` (``edaq_jax.sweep.build_parser``).

    SIGINT and SIGTERM are taken first and acted on at safe points (after the
    imports and the planning, between chunks, after each chunk's computation,
    before the outputs): exit 130 (143) with one line, finished chunks kept.
    A signal while the outputs are written lets them finish: exit 0.
    """
    with stop_signals():
        return _main(parser, argv)


def _main(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> int:
    out: Path | None = None
    try:
        values = vars(parser.parse_args(argv))
        config_file = values.pop("config", None)
        resume = values.pop("resume", None)
        overwrite = values.pop("overwrite", False)
        from edaq_jax.io import compile_cache

        compile_cache.configure(enabled=not values.pop("no_compile_cache", False))
        try:
            processes = process_options(values)
        except ValueError as exc:
            parser.error(str(exc))
        if processes is not None or (resume is not None and is_split(Path(resume))):
            return main_processes(parser, values, config_file, resume, overwrite, processes)
        use_every_core()  # before the planning asks JAX for its devices
        try:
            spec, groups, out, quiet = prepare(values, config_file, resume, overwrite)
        except ValueError as exc:
            parser.error(str(exc))
        check_stop()  # after the JAX import and the planning: nothing made yet
        return _locked(parser, spec, groups, out, quiet, resume, overwrite)
    except KeyboardInterrupt as exc:
        what, status = stopped_status(exc)
        if out is not None and (out / PLAN_FILE).exists():
            hint = f"continue with: python -m {PROG} --resume {out}"
        else:
            hint = "nothing written"
        print(f"{PROG}: {what}; {hint}", file=sys.stderr)
        return status


def _locked(parser, spec, groups, out: Path, quiet: bool, resume, overwrite: bool) -> int:
    """Lock ``out``, then run and write; a failed write is one line, exit 1."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        with lock_out_dir(out):  # a second sweep on this --out refuses at once
            return _execute(parser, spec, groups, out, quiet, resume, overwrite)
    except ConfigError as exc:
        parser.error(str(exc))
    except Exception as exc:
        from edaq_jax.search.sweep_results import DamagedFileError

        if isinstance(exc, DamagedFileError):  # a chunk file changed after its chunk ran
            print(
                f"{PROG}: error: {' '.join(str(exc).split())}; continue with --resume {out} "
                "(it moves the file aside and runs its chunk again)",
                file=sys.stderr,
            )
            return 1
        err = os_error_of(exc)
        if err is None:
            raise
        text = cannot_write(err, out)
        if (out / PLAN_FILE).exists():
            text += (
                f"; finished chunks in {out / CHECKPOINT_DIR} are kept: fix the cause and "
                f"continue with --resume {out}"
            )
        print(f"{PROG}: error: {' '.join(text.split())}", file=sys.stderr)
        return 1


def _execute(parser, spec, groups, out: Path, quiet: bool, resume, overwrite: bool) -> int:
    """Create the folder, run every chunk not yet done, write the outputs."""
    if resume is None:
        if overwrite:
            report_cleared(out, clear_recorded(out))
        out.mkdir(parents=True, exist_ok=True)
        record(out, out / PLAN_FILE)
        write_atomic(out / PLAN_FILE, json.dumps(spec.to_json(), indent=2) + "\n")
    try:
        results = run_sweep(spec, groups, out, quiet)
    except SweepInputError as exc:
        parser.error(str(exc))
    stage_messages(quiet=quiet)("writing sweep.csv, history.npz, summary.json and the figures ...")
    with stop_deferred():  # the outputs are written whole; a signal now is dropped below
        write_outputs(out, spec, groups, results, history=chunk_files(out, groups))
        clear_stop()
    if not quiet:
        print(format_summary(summary(spec, groups, results), list(spec.grid)))
        print(f"outputs in {out}")
    return 0
