"""A sweep's output folder: the checks, the manifest, the chunk files.

The folder rule is ``edaq_jax.run``'s (``edaq_jax.io.rundir``): checked before
anything is written, every file recorded in the folder's manifest before it is
written, ``--overwrite`` removing only what a manifest records, the folder
locked while a sweep runs in it. Every file goes through the atomic writer
(``edaq_jax.io.atomic``).
"""

from __future__ import annotations

import contextlib
import datetime
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from edaq_jax.cli.sweep_spec import PLAN_FILE
from edaq_jax.io.atomic import write_text_atomic
from edaq_jax.io.config import ConfigError
from edaq_jax.io.rundir import (
    CHECKPOINT_SUBDIR,
    MANIFEST_FILE,
    check_out_path,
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
    "intact_chunk",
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


def chunk_path(out: Path, group: int, chunk: int) -> Path:
    return out / CHECKPOINT_DIR / f"group{group:03d}-chunk{chunk:05d}.npz"


def intact_chunk(path: Path) -> bool:
    """True if the chunk file exists and reads back intact; a damaged one is moved aside."""
    from edaq_jax.search import sweeps

    if not path.exists():
        return False
    try:
        sweeps.SweepResult.load(path)
    except sweeps.DamagedFileError as exc:
        stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
        dest = path.parent.parent / DAMAGED_DIR / f"{path.name}.damaged-{stamp}"
        dest.parent.mkdir(exist_ok=True)
        os.replace(path, dest)
        print(f"warning: {exc}; moved to {dest}; running its chunk again", file=sys.stderr)
        return False
    return True
