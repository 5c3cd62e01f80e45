"""A sweep's output folder: the checks, the manifest, the chunk files.

The folder rule is ``edaq_jax.run``'s (``edaq_jax.io.rundir``): checked before
anything is written, every file recorded in the folder's manifest before it is
written, ``--overwrite`` removing only what a manifest records, the folder
locked while a sweep runs in it. Every file goes through the atomic writer
(``edaq_jax.io.atomic``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edaq_jax.cli.sweep_spec import PLAN_FILE
from edaq_jax.io.atomic import write_text_atomic
from edaq_jax.io.config import ConfigError
from edaq_jax.io.rundir import (
    CHECKPOINT_SUBDIR,
    MANIFEST_FILE,
    check_out_path,
    find_link,
    link_error,
    read_manifest,
    record_written,
    remove_recorded,
)

__all__ = [
    "CHECKPOINT_DIR",
    "LAYOUT_FILE",
    "OUTPUT_FILES",
    "PARTS_DIR",
    "check_out",
    "chunk_path",
    "clear_recorded",
    "per_run",
    "chunk_mismatch",
    "chunk_provenance",
    "sealed_chunk",
    "record",
    "write_atomic",
]

CSV_FILE = "sweep.csv"
HISTORY_FILE = "history.npz"
SUMMARY_FILE = "summary.json"
CONVERGENCE_FILE = "convergence.png"
HEATMAP_FILE = "heatmap.png"
OUTPUT_FILES = (PLAN_FILE, CSV_FILE, HISTORY_FILE, SUMMARY_FILE, CONVERGENCE_FILE, HEATMAP_FILE)
CHECKPOINT_DIR = CHECKPOINT_SUBDIR  # one .npz per finished chunk
PARTS_DIR = "parts"
LAYOUT_FILE = "layout.json"
# Damaged chunk files are moved here (never deleted), as a run's damaged steps
# (edaq_jax.io.checkpoints.DAMAGED_SUBDIR, not imported: it would import JAX).
DAMAGED_DIR = "checkpoints-damaged"


def _holds_sweep(out: Path) -> bool:
    return out.is_dir() and (
        any((out / f).exists() for f in OUTPUT_FILES)
        or (out / CHECKPOINT_DIR).exists()
        or (out / PARTS_DIR).exists()
    )


def check_out(out: Path, overwrite: bool) -> None:
    """``ConfigError`` unless a new sweep may write into ``out``; writes nothing.

    The run's rule (``edaq_jax.io.rundir.check_out_path``: a folder that exists
    or can be made, and written), and: no earlier sweep there unless
    ``overwrite``, and then only files a sweep recorded writing.
    """
    check_out_path(out, "out")
    if _holds_sweep(out) and not overwrite:
        raise ConfigError(
            "out",
            str(out),
            "a folder without a sweep (replace it with --overwrite, continue it with "
            "--resume, or choose another --out)",
            reason="it already holds a sweep",
        )
    if overwrite and _unrecorded(out):
        files = _unrecorded(out)
        raise ConfigError(
            "overwrite",
            True,
            f"a folder whose chunk files a sweep recorded in {MANIFEST_FILE} (move them "
            "away yourself, or choose another --out)",
            reason=f"{out} holds chunk files no sweep recorded writing "
            f"({', '.join(files[:3])}{', ...' if len(files) > 3 else ''}), so --overwrite "
            "does not delete them",
        )


def _sweep_files(out: Path) -> list[str]:
    """What a sweep writes into ``out`` (relative paths), found by the names it uses."""
    chunk = "group[0-9][0-9][0-9]-chunk[0-9][0-9][0-9][0-9][0-9].npz"
    found = [f for f in OUTPUT_FILES if (out / f).is_file()]
    found += [str(p.relative_to(out)) for p in sorted((out / CHECKPOINT_DIR).glob(chunk))]
    parts = out / PARTS_DIR
    found += [str(p.relative_to(out)) for p in sorted(parts.glob(f"process[0-9]*/{chunk}"))]
    if (parts / LAYOUT_FILE).is_file():
        found.append(f"{PARTS_DIR}/{LAYOUT_FILE}")
    return found


def _unrecorded(out: Path) -> list[str]:
    """Chunk and part files in ``out`` that no manifest records as a sweep's."""
    recorded = set(read_manifest(out))

    def covered(f: str) -> bool:
        return any(str(p) in recorded for p in (Path(f), *Path(f).parents))

    return [f for f in _sweep_files(out) if not covered(f) and f not in OUTPUT_FILES]


def clear_recorded(out: Path) -> list[str]:
    """--overwrite: remove what earlier sweeps recorded writing; return it.

    A sweep records every file before writing it (the folder's manifest, as
    ``edaq_jax.run`` does); only those go, and folders left empty. Anything
    else (a file of the user's, checkpoints-damaged/) stays.
    """
    removed = remove_recorded(out, checkpoints=True)
    folders = [*(out / PARTS_DIR).glob("process*"), out / PARTS_DIR, out / CHECKPOINT_DIR]
    for folder in folders:
        with contextlib.suppress(OSError):
            folder.rmdir()  # only if empty
    return removed


def report_cleared(out: Path, removed: Sequence[str]) -> None:
    if removed:
        print(f"--overwrite removed from {out}: {', '.join(removed)}", file=sys.stderr)


def record(out: Path, *paths: Path) -> None:
    """Record files this sweep is about to write in ``out`` (what --overwrite removes)."""
    record_written(out, *(str(Path(p).relative_to(out)) for p in paths))


def write_atomic(path: Path, text: str) -> None:
    """``edaq_jax.io.atomic.write_text_atomic``: the one atomic writer."""
    write_text_atomic(path, text)


def per_run(result: Any) -> Any:
    """A chunk's ``SweepResult`` without its histories (nor its record): what a
    sweep keeps of a chunk once its file holds them."""
    return dataclasses.replace(result, history={}, provenance={})


def chunk_path(out: Path, group: int, chunk: int) -> Path:
    return out / CHECKPOINT_DIR / f"group{group:03d}-chunk{chunk:05d}.npz"


def chunk_provenance(group: Any, group_index: int, chunk: int, **more: int) -> dict[str, Any]:
    """What a chunk file records about where it belongs: the sweep's plan
    (``SweepSpec.digest``), its group and chunk (and, in parts/, its process)."""
    return {"plan_sha256": group.plan_sha256, "group": group_index, "chunk": chunk, **more}


def chunk_mismatch(part: Any, plan: Any, chunk: int, provenance: Mapping[str, Any]) -> str | None:
    """Why ``part`` (a loaded chunk file) is not chunk ``chunk`` of ``plan`` in the
    sweep ``provenance`` names, or None if it is.

    The record catches a file of another sweep (or of this folder before its
    plan.json was edited) and a sibling's file put in its place; the runs
    (seeds, hyperparameters, run indices, sizes) are compared too.
    """
    recorded = part.provenance
    if recorded.get("plan_sha256") != provenance["plan_sha256"]:
        return f"it was computed for another sweep than this {PLAN_FILE}"
    for key, want in provenance.items():
        if recorded.get(key) != want:
            return f"it records {key} {recorded.get(key)!r}, not {want!r}"
    want = plan.table.take(plan.chunk_slice(chunk))
    same = (
        len(part) == len(want)
        and part.num_generations == plan.num_generations
        and part.population_size == int(plan.strategy.population_size)
        and np.array_equal(part.table.run_index, want.run_index)
        and np.array_equal(part.table.seeds, want.seeds)
        and part.table.fields == want.fields
        and all(np.array_equal(part.table.values[k], want.values[k]) for k in want.fields)
        and all(len(getattr(part, k)) == len(want) for k in part._ARRAYS)
    )
    return None if same else "it holds other runs than the chunk's"


def _move_aside(path: Path, why: str) -> None:
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
    out = path.parent.parent
    dest = out / DAMAGED_DIR / f"{path.name}.damaged-{stamp}"
    # A link planted while the sweep ran would carry the file out of the folder.
    for relative in (path.relative_to(out), Path(DAMAGED_DIR)):
        link = find_link(out, str(relative))
        if link is not None:
            raise link_error(out, link, "out")
    dest.parent.mkdir(exist_ok=True)
    os.replace(path, dest)
    print(f"warning: {why}; moved to {dest}; running its chunk again", file=sys.stderr)


def sealed_chunk(path: Path, plan: Any, chunk: int, provenance: Mapping[str, Any]) -> Any:
    """The chunk file's result if it is intact and this sweep's chunk, else None.

    A file that is damaged (truncated, failing its checksums) or belongs
    elsewhere (``chunk_mismatch``) is moved to checkpoints-damaged/ with a
    warning (never deleted), so its chunk runs again.
    """
    from edaq_jax.search import sweeps

    if not path.exists():
        return None
    try:
        part = sweeps.SweepResult.load(path)
    except sweeps.DamagedFileError as exc:
        _move_aside(path, str(exc))
        return None
    why = chunk_mismatch(part, plan, chunk, provenance)
    if why is not None:
        _move_aside(path, f"{path}: {why}")
        return None
    return part
