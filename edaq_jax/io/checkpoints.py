"""A run's checkpoints: orbax steps in ``<out>/checkpoints``, sealed and checked.

Every step is sealed after orbax has finalised it: an integrity record
(``INTEGRITY_FILE``, the size and sha256 of each of its files) is written
last.  Orbax's atomic commit keeps a cut-short write from looking like a
step; only this record checks a committed step's bytes (orbax restores a
byte flipped in an array file silently; docs/edaq.md).
``checkpoint_damage`` says why a step cannot be trusted; a damaged step is
moved to ``checkpoints-damaged/`` (``DAMAGED_SUBDIR``), never deleted.
``Checkpointer`` writes the steps of a run (in orbax's background thread when
asked; a signal never interrupts a write); ``restore_newest`` reads the newest
intact one; ``numerics`` is what besides the config changes a run's numbers,
stored in each step and compared on ``--resume``.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import importlib.metadata
import json
import logging
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from edaq_jax.io.atomic import link_error, write_json_atomic, write_text_atomic
from edaq_jax.io.config import ConfigError
from edaq_jax.io.run_settings import RunConfig
from edaq_jax.io.rundir import (
    CHECKPOINT_SUBDIR,
    DAMAGED_SUBDIR,
    find_link,
    read_manifest,
    record_written,
)
from edaq_jax.io.stop import stop_deferred

logger = logging.getLogger(__name__)

__all__ = [
    "CHECKPOINTS_KEPT",
    "CHECKPOINT_FORMAT",
    "DAMAGED_SUBDIR",
    "INTEGRITY_FILE",
    "Checkpointer",
    "check_numerics",
    "checkpoint_damage",
    "complete_steps",
    "settings_of_damaged",
    "step_folders",
    "latest_checkpoint",
    "newest_intact",
    "numerics",
    "package_version",
    "restore_newest",
    "stored_checkpoint",
    "unrecorded_steps",
]

CHECKPOINTS_KEPT = 2

# Written into checkpoint metadata; a checkpoint of another layout is refused
# (2: integrity record and the numerics it was computed with).
CHECKPOINT_FORMAT = 2

# Written last into every checkpoint step: the sha256 of each of its files.
INTEGRITY_FILE = "edaq_integrity.json"


def latest_checkpoint(out_dir: str | os.PathLike) -> int | None:
    """Generation of the newest complete checkpoint in ``out_dir/checkpoints``.

    Orbax writes a step into a temporary folder and renames it when it is
    complete, so half-written steps (killed mid-save) are not counted.
    """
    steps = complete_steps(Path(out_dir) / CHECKPOINT_SUBDIR)
    return steps[-1] if steps else None


def complete_steps(directory: Path) -> list[int]:
    """The steps orbax finalised (a folder named by its generation, with meta/)."""
    return [s for s in step_folders(directory) if (directory / str(s) / "meta").is_dir()]


def step_folders(directory: Path) -> list[int]:
    """Every step folder, complete or not (a partial one lacks meta/ or more);
    orbax's temporaries carry a suffix and are not counted; links are not followed."""
    if not directory.is_dir():
        return []
    steps = []
    for child in directory.iterdir():
        if child.name.isdigit() and child.is_dir() and not child.is_symlink():
            steps.append(int(child.name))
    return sorted(steps)


def unrecorded_steps(out_dir: Path) -> list[int]:
    """Complete checkpoint steps in ``out_dir`` that no manifest records."""
    recorded = set(read_manifest(out_dir))
    return [
        s
        for s in complete_steps(out_dir / CHECKPOINT_SUBDIR)
        if f"{CHECKPOINT_SUBDIR}/{s}" not in recorded
    ]


def newest_intact(out_dir: Path) -> int | None:
    """Generation of the newest step in ``out_dir`` that ``checkpoint_damage`` passes,
    or None (also when the folder cannot be read)."""
    directory = out_dir / CHECKPOINT_SUBDIR
    try:
        for step_ in reversed(step_folders(directory)):
            if checkpoint_damage(directory / str(step_), step_) is None:
                return step_
    except OSError:
        return None
    return None


def stored_checkpoint(out_dir: Path) -> tuple[RunConfig, dict[str, Any], int]:
    """(config, metadata, step) of the newest intact checkpoint; ``ConfigError`` if none.

    Reads only: a damaged step is skipped here and moved aside by the resumed
    run (``restore_newest``, from ``edaq_jax.search.checkpointed``). When no step is
    intact, the metadata of the newest step whose integrity record still
    vouches for it (``settings_of_damaged``) is returned, with ``meta["rerun"]``
    set: the resumed run starts again from generation 0 with those settings.
    """
    directory = Path(out_dir) / CHECKPOINT_SUBDIR
    steps = step_folders(directory)
    if not complete_steps(directory) and not any(
        (directory / str(s) / INTEGRITY_FILE).is_file() for s in steps
    ):
        raise ConfigError(
            "resume",
            str(out_dir),
            f"a folder holding a complete checkpoint in {CHECKPOINT_SUBDIR}/ "
            "(the --out of an interrupted run)",
        )
    damaged = []
    for step_ in reversed(steps):
        damage = checkpoint_damage(directory / str(step_), step_)
        if damage is None:
            try:
                meta = _read_meta(directory, step_)
            except ConfigError as exc:
                damage = exc.reason
            else:
                break
        damaged.append(f"step {step_}: {damage}")
    else:
        found = settings_of_damaged(directory)
        if found is None:
            raise ConfigError(
                "resume",
                str(out_dir),
                "a folder with an intact checkpoint, or one whose settings are intact (start "
                "the run again with --overwrite, or give another --out)",
                reason=f"no intact checkpoint; {'; '.join(damaged)}",
            )
        step_, meta = found
        meta = {**meta, "rerun": "; ".join(damaged)}
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ConfigError(
            "resume",
            str(out_dir),
            f"a checkpoint of format {CHECKPOINT_FORMAT} (edaq_jax.run of this version)",
            reason=f"step {step_} has format {meta.get('format')!r}",
        )
    try:
        return RunConfig.from_dict(meta["config"]), meta, step_
    except (ConfigError, KeyError, TypeError) as exc:
        raise ConfigError(
            "resume", str(out_dir), "a readable checkpoint config", reason=str(exc)
        ) from None


def settings_of_damaged(directory: Path) -> tuple[int, dict[str, Any]] | None:
    """(step, metadata) of the newest step whose metadata its integrity record still
    vouches for (a damaged array leaves the run's settings readable), or None.

    What a resume with no intact step reruns from generation 0: the same
    settings give the same computation.
    """
    for step_ in reversed(step_folders(directory)):
        step_dir = directory / str(step_)
        if _damage(step_dir, step_, prefix="meta/") is not None:
            continue
        try:
            meta = json.loads((step_dir / "meta" / "metadata").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if isinstance(meta, dict):
            return step_, meta
    return None


def _manager(directory: Path, *, create: bool = True, async_save: bool = False):
    """Orbax manager keeping the latest ``CHECKPOINTS_KEPT`` steps.

    With ``async_save`` a save returns once the arrays are copied to host and
    orbax writes them in a background thread (``wait_until_finished`` joins
    it); otherwise a step is complete when ``save`` returns. With
    ``create=False`` it only reads (orbax's read-only mode logs warnings).
    """
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(
        preservation_policy=ocp.checkpoint_managers.LatestN(n=CHECKPOINTS_KEPT),
        enable_async_checkpointing=async_save,
        create=create,
        cleanup_tmp_directories=create,  # a step half-written by a killed run
    )
    return ocp.CheckpointManager(directory.resolve(), options=options)


def _read_meta(directory: Path, step: int) -> dict[str, Any]:
    import orbax.checkpoint as ocp

    manager = _manager(directory, create=False)
    try:
        restored = manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        meta = restored["meta"]
        if not isinstance(meta, Mapping):
            raise TypeError(f"metadata is a {type(meta).__name__}")
        return dict(meta)
    except Exception as exc:  # noqa: BLE001 - any unreadable checkpoint is a user error
        raise ConfigError(
            "resume",
            str(directory.parent),
            "a folder with a readable checkpoint",
            reason=f"step {step}: unreadable metadata ({type(exc).__name__})",
        ) from None
    finally:
        manager.close()


def _file_digests(step_dir: Path) -> dict[str, list[Any]]:
    """relative path -> [size in bytes, sha256 hex] of every file of a checkpoint step."""
    digests = {}
    for path in sorted(step_dir.rglob("*")):
        if path.is_file() and path.name != INTEGRITY_FILE:
            h = hashlib.sha256()
            with open(path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
            digests[path.relative_to(step_dir).as_posix()] = [path.stat().st_size, h.hexdigest()]
    return digests


def _seal(step_dir: Path, step: int) -> None:
    """Write the step's integrity record, last: a sealed step is complete and checkable."""
    record = {"format": 1, "step": step, "algorithm": "sha256", "files": _file_digests(step_dir)}
    write_json_atomic(step_dir / INTEGRITY_FILE, record)


def checkpoint_damage(step_dir: str | os.PathLike, step: int) -> str | None:
    """Why a checkpoint step cannot be trusted, or None when it is intact.

    Intact: its integrity record (written last, after orbax finalised the
    step) is readable, names this step, and every file it lists has the
    recorded size and sha256 (the arrays, the metadata and orbax's own files).
    """
    return _damage(Path(step_dir), step, prefix="")


def _damage(step_dir: Path, step: int, prefix: str) -> str | None:
    """``checkpoint_damage`` of the recorded files whose names start with ``prefix``
    (at least one must be recorded)."""
    try:
        record = json.loads((step_dir / INTEGRITY_FILE).read_text(encoding="utf-8"))
        files = record["files"]
        ok = record["step"] == step and isinstance(files, dict) and bool(files)
        expected = {str(k): (int(v[0]), str(v[1])) for k, v in files.items()} if ok else {}
        expected = {k: v for k, v in expected.items() if k.startswith(prefix)}
        ok = ok and bool(expected)
    except FileNotFoundError:
        return "no integrity record (not sealed: interrupted while saving, or an older version)"
    except (OSError, ValueError, KeyError, TypeError, IndexError):
        return "unreadable integrity record"
    if not ok:
        return "unreadable integrity record"
    try:
        actual = _file_digests(step_dir)
    except OSError as exc:
        return f"unreadable file ({exc.strerror or exc})"
    for name, (size, digest) in expected.items():
        if name not in actual:
            return f"{name} is missing"
        if actual[name][0] != size:
            return f"{name} has {actual[name][0]} bytes, {size} were written"
        if actual[name][1] != digest:
            return f"{name} differs from what was written (sha256)"
    return None


def _move_aside(directory: Path, step: int, reason: str) -> Path:
    """Move a damaged step to ``<out>/checkpoints-damaged/<step>.damaged-<UTC time>``."""
    root = directory.parent / DAMAGED_SUBDIR
    link = find_link(directory.parent, DAMAGED_SUBDIR)
    if link is not None:  # never move a step out of the run's folder through a link
        raise link_error(directory.parent, link, "resume")
    root.mkdir(exist_ok=True)
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
    dest, i = root / f"{step}.damaged-{stamp}", 0
    while dest.exists():
        i += 1
        dest = root / f"{step}.damaged-{stamp}-{i}"
    os.replace(directory / str(step), dest)
    write_text_atomic(dest.with_name(dest.name + ".reason.txt"), reason + "\n")
    return dest


def restore_newest(
    directory: Path, target: Any
) -> tuple[int | None, dict[str, Any] | None, list[dict]]:
    """The newest intact step of ``directory``, restored into the shapes of ``target``.

    Damaged or partial steps (``checkpoint_damage``: a missing ``meta/``, no
    integrity record, bytes that differ; or bytes orbax cannot read) newer
    than it are moved aside (``DAMAGED_SUBDIR``), never deleted, so the
    resumed run can write those steps again.

    Returns:
      (step, restored, damaged): ``restored["state"]`` the tree,
      ``restored["meta"]`` its metadata; damaged lists ``{"step", "reason",
      "moved_to"}`` of every step moved aside. ``(None, None, damaged)`` when
      no step is intact (every one moved aside): the run starts from 0.
    """
    import orbax.checkpoint as ocp

    damaged = []
    for step_ in reversed(step_folders(directory)):
        reason = checkpoint_damage(directory / str(step_), step_)
        if reason is None:
            manager = _manager(directory, create=False)
            try:
                restored = manager.restore(
                    step_,
                    args=ocp.args.Composite(
                        state=ocp.args.StandardRestore(target), meta=ocp.args.JsonRestore()
                    ),
                )
            except Exception as exc:  # noqa: BLE001 - intact bytes orbax cannot read
                reason = f"unreadable by orbax ({type(exc).__name__})"
            finally:
                manager.close()
        if reason is not None:
            moved = _move_aside(directory, step_, reason)
            damaged.append({"step": step_, "reason": reason, "moved_to": str(moved)})
            continue
        return step_, restored, damaged
    return None, None, damaged


def package_version(package: str) -> str:
    """The installed version of ``package``, or ``"unknown"``."""
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def numerics(setups: Mapping[str, Any]) -> dict[str, Any]:
    """What, besides the config, changes a run's numbers: stored in every checkpoint.

    ``setups``: name -> a run's setup with ``strategy`` and ``params``
    (``edaq_jax.search.strategy_setup.RunSetup``, taken as plain data: io
    imports nothing of search).

    The floating-point precision (``JAX_ENABLE_X64``), the jax and jaxlib
    versions, and each strategy's static options (its repr) and parameters.
    """
    return {
        "precision": "float64" if jax.config.jax_enable_x64 else "float32",
        "jax": jax.__version__,
        "jaxlib": package_version("jaxlib"),
        "strategies": {n: repr(s.strategy) for n, s in setups.items()},
        "params": {
            n: {
                f.name: np.asarray(getattr(s.params, f.name)).tolist()
                for f in dataclasses.fields(s.params)
            }
            for n, s in setups.items()
        },
    }


_NUMERICS_TEXT = {
    "precision": ("precision", "set or unset JAX_ENABLE_X64 as for the interrupted run"),
    "jax": ("jax version", "resume with the jax it was run with"),
    "jaxlib": ("jaxlib version", "resume with the jaxlib it was run with"),
    "strategies": ("strategy static options", "resume with the edaq_jax it was run with"),
    "params": ("strategy parameters", "resume with the edaq_jax it was run with"),
}


def check_numerics(stored: Any, now: Mapping[str, Any], out_dir: Path, step: int) -> None:
    """Refuse to resume a computation other than the one checkpointed."""
    stored = stored if isinstance(stored, Mapping) else {}
    for key, (what, how) in _NUMERICS_TEXT.items():
        if stored.get(key) != now[key]:
            was, is_ = stored.get(key), now[key]
            if isinstance(was, Mapping) and isinstance(is_, Mapping):
                names = sorted(n for n in set(was) | set(is_) if was.get(n) != is_.get(n))
                was = {n: was.get(n) for n in names}
                is_ = {n: is_.get(n) for n in names}
            raise ConfigError(
                "resume",
                str(out_dir),
                f"the {what} of the checkpoint ({how})",
                reason=f"checkpoint {step} was computed with {what} {was}, this process has "
                f"{is_}; the resumed result would differ from the interrupted run's",
            )


class Checkpointer:
    """Writes checkpoints at most every ``interval_s`` seconds and seals each one.

    A step is sealed (its integrity record written) once orbax has finalised
    it: at once for a synchronous save, or when the background write is
    joined (before the next save and in ``finish``) for an asynchronous one.
    """

    def __init__(self, directory: Path, interval_s: float, async_save: bool) -> None:
        self.directory = directory
        self.interval_s = interval_s
        self.async_save = async_save
        self.manager = _manager(directory, async_save=async_save)
        self.pending: int | None = None
        self.last = time.perf_counter()
        self.time_s = 0.0  # seconds the run waited for checkpoint writes
        self.saves = 0

    def due(self, *, final: bool) -> bool:
        return final or time.perf_counter() - self.last >= self.interval_s

    def save(self, generation: int, tree: Any, meta: Mapping[str, Any]) -> None:
        with stop_deferred():
            self._save(generation, tree, meta)

    def _save(self, generation: int, tree: Any, meta: Mapping[str, Any]) -> None:
        import orbax.checkpoint as ocp

        t0 = time.perf_counter()
        self._join()
        record_written(self.directory.parent, f"{CHECKPOINT_SUBDIR}/{generation}")
        # Copies: the history arrays are filled in place by later chunks while
        # an asynchronous write may still be reading them.
        tree = jax.tree.map(lambda x: np.array(x) if isinstance(x, np.ndarray) else x, tree)
        self.manager.save(
            generation,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(dict(meta))
            ),
            force=True,
        )
        self.pending = generation
        if not self.async_save:
            self._join()
        self.saves += 1
        self.last = time.perf_counter()
        self.time_s += self.last - t0

    def finish(self) -> None:
        """Join a write in progress and seal its step (timed)."""
        t0 = time.perf_counter()
        with stop_deferred():
            self._join()
        self.time_s += time.perf_counter() - t0

    def _join(self) -> None:
        if self.pending is not None:
            # Tried once: a step whose write or seal failed stays unsealed (damaged).
            step_, self.pending = self.pending, None
            self.manager.wait_until_finished()
            _seal(self.directory / str(step_), step_)

    def close(self) -> None:
        """Seal a step still being written (a run stopped by a signal between chunks
        leaves its newest checkpoint complete and sealed), then close orbax.

        A write or seal that fails here (the disk filled) leaves the step
        unsealed, so a resume moves it aside; the exception the run is
        stopping with is the one that propagates.
        """
        with stop_deferred():
            try:
                self._join()
            except Exception as exc:  # noqa: BLE001 - closing after another failure
                logger.debug("a checkpoint was left unsealed: %r", exc)
            finally:
                self.manager.close()
