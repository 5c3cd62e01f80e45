"""A tool's output folder: its default, the checks, the manifest and the lock.

The one out-dir rule of ``edaq_jax.run`` and ``edaq_jax.sweep`` (and
``edaq_jax.bench``'s ``--out``):

- the default is ``<root>/<UTC timestamp>`` (``runs/`` or ``sweeps/``), with
  a ``-1``, ``-2``, ... suffix if that exists (``default_out_dir``);
- ``check_out_path`` refuses an empty path, a file, or a folder that cannot
  be made or written, before anything is written;
- every file a tool writes there is recorded in the folder's manifest
  (``MANIFEST_FILE``) before it is written (``record_written``), and
  ``--overwrite`` removes only what a manifest records (``remove_recorded``):
  a file of the user's stays;
- ``lock_out_dir`` holds an advisory lock for the duration of a run, so a
  second run on the folder is refused at once (``check_unlocked`` checks
  without taking it).
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import shutil
from pathlib import Path

from edaq_jax.io.atomic import write_json_atomic
from edaq_jax.io.config import ConfigError

__all__ = [
    "CHECKPOINT_SUBDIR",
    "LOCK_FILE",
    "MANIFEST_FILE",
    "check_out_path",
    "check_unlocked",
    "check_writable",
    "default_out_dir",
    "lock_out_dir",
    "read_manifest",
    "record_written",
    "remove_recorded",
]

# The folder of a run's (orbax steps) or a sweep's (chunk files) checkpoints.
CHECKPOINT_SUBDIR = "checkpoints"

# What a run or sweep wrote into its --out (relative paths, recorded before each
# write): --overwrite removes only these.
MANIFEST_FILE = ".edaq_jax_manifest.json"
# Held (flock) by the process running in the folder; it holds the owner's PID.
LOCK_FILE = ".edaq_jax.lock"


def default_out_dir(now: datetime.datetime | None = None, root: str = "runs") -> Path:
    """``<root>/<UTC timestamp>``; a suffix ``-1``, ``-2``, ... if that exists.

    ``root`` is ``runs`` for ``edaq_jax.run``, ``sweeps`` for ``edaq_jax.sweep``.
    """
    now = now or datetime.datetime.now(datetime.UTC)
    base = Path(root) / now.strftime("%Y%m%dT%H%M%SZ")
    path, i = base, 0
    while path.exists():
        i += 1
        path = base.with_name(f"{base.name}-{i}")
    return path


def check_writable(path: Path, field: str) -> None:
    parent = path
    while not parent.exists():
        if parent.parent == parent:
            break
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise ConfigError(field, str(path), "a directory path", reason=f"{parent} is a file")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(
            field, str(path), "a directory you can write to", reason=f"{parent} is not writable"
        )


def check_out_path(path: str | os.PathLike, field: str = "out") -> Path:
    """``ConfigError`` unless ``path`` names a folder that exists or can be made and
    written: not empty (``Path("")`` is the current folder, where outputs would
    land among the user's files), not a file, not under a file. Writes nothing."""
    if not str(path).strip():
        raise ConfigError(field, str(path), "a folder path (omit the option for its default)")
    path = Path(path).expanduser()
    if path.exists() and not path.is_dir():
        raise ConfigError(field, str(path), "a directory", reason="it is a file")
    check_writable(path, field)
    return path


def read_manifest(out_dir: str | os.PathLike) -> list[str]:
    """The paths (relative to ``out_dir``) earlier runs recorded writing there."""
    try:
        data = json.loads((Path(out_dir) / MANIFEST_FILE).read_text())
    except (OSError, ValueError):
        return []
    files = data.get("files") if isinstance(data, dict) else None
    if not isinstance(files, list):
        return []
    return [f for f in files if isinstance(f, str) and _is_inside(f)]


def _is_inside(relative: str) -> bool:
    parts = Path(relative).parts
    return bool(parts) and not Path(relative).is_absolute() and ".." not in parts


def record_written(out_dir: str | os.PathLike, *relative: str) -> None:
    """Add ``relative`` paths to ``out_dir``'s manifest (before writing them, so a
    crash mid-write still leaves them recorded)."""
    known = read_manifest(out_dir)
    new = [r for r in relative if r not in known]
    if new:
        write_json_atomic(Path(out_dir) / MANIFEST_FILE, {"format": 1, "files": known + new})


def remove_recorded(out_dir: str | os.PathLike, *, checkpoints: bool) -> list[str]:
    """--overwrite: remove what the manifest records (outputs; checkpoint steps and
    orbax's temporaries of them with ``checkpoints``); return what was removed.

    Nothing else is touched: a file the user put there stays, and so do the
    damaged checkpoints moved to checkpoints-damaged/.
    """
    out = Path(out_dir)
    removed, kept = [], []
    for rel in read_manifest(out):
        is_step = rel.startswith(f"{CHECKPOINT_SUBDIR}/")
        if is_step and not checkpoints:
            kept.append(rel)
            continue
        targets = [out / rel]
        if is_step:  # orbax writes a step under a temporary name first
            targets += sorted((out / CHECKPOINT_SUBDIR).glob(f"{Path(rel).name}.orbax-*"))
        for path in targets:
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            elif path.exists() or path.is_symlink():
                path.unlink()
            else:
                continue
            removed.append(str(path.relative_to(out)))
    write_json_atomic(out / MANIFEST_FILE, {"format": 1, "files": kept})
    return removed


def _lock_holder(fd: int) -> str:
    with contextlib.suppress(OSError, ValueError):
        return f"PID {int(os.pread(fd, 32, 0).decode().strip())}"
    return "another process"


def _locked_error(out_dir: Path, fd: int, field: str) -> ConfigError:
    return ConfigError(
        field,
        str(out_dir),
        "a folder no other run is using (wait for it to end, or choose another --out)",
        reason=f"locked by {_lock_holder(fd)}, which is running: {out_dir / LOCK_FILE}",
    )


def check_unlocked(out_dir: str | os.PathLike, field: str = "out") -> None:
    """``ConfigError`` if a running process holds ``out_dir``'s lock; writes nothing."""
    try:
        import fcntl
    except ImportError:  # no advisory locks on this platform
        return
    try:
        fd = os.open(Path(out_dir) / LOCK_FILE, os.O_RDONLY)
    except OSError:
        return  # no lock file: nobody holds it
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            raise _locked_error(Path(out_dir), fd, field) from None
        fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


@contextlib.contextmanager
def lock_out_dir(out_dir: str | os.PathLike, field: str = "out"):
    """Hold an exclusive lock on an output folder for the duration of the block.

    The lock is an advisory ``flock`` on ``<out>/.edaq_jax.lock``, which holds
    the owner's PID; the kernel releases it when the owner dies, so the lock
    file of a killed run is stale and simply taken over. A second run on the
    folder gets a ``ConfigError`` at once. The file is removed at the end.
    """
    try:
        import fcntl
    except ImportError:  # no advisory locks on this platform
        yield None
        return
    path = Path(out_dir) / LOCK_FILE
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            error = _locked_error(Path(out_dir), fd, field)
            os.close(fd)
            raise error from None
        try:  # the holder before us may have removed the file: lock the one in place
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield path
    finally:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
        os.close(fd)
