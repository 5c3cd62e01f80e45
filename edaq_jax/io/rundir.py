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
  without taking it);
- no symbolic link inside the folder is followed: one at its top level, in
  ``checkpoints/`` or ``checkpoints-damaged/``, or on the way to a recorded
  file is refused (``check_no_links``, one line naming it) before anything is
  written; the lock and the manifest are opened with ``O_NOFOLLOW``,
  ``--overwrite`` removes relative to folder descriptors opened the same way,
  and while the lock is held every atomic write into the folder is guarded
  (``edaq_jax.io.atomic.guarded_folder``);
- a temporary file of an atomic write that a killed process left beside a
  recorded file or the manifest (``.<name>.<random>.tmp``) is removed when
  the lock is next taken.
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import json
import os
import re
import shutil
import stat
from pathlib import Path

from edaq_jax.io.atomic import (
    TEMP_SUFFIX,
    guarded_folder,
    link_error,
    open_folder,
    write_json_atomic,
)
from edaq_jax.io.config import ConfigError

__all__ = [
    "CHECKPOINT_SUBDIR",
    "DAMAGED_SUBDIR",
    "LOCK_FILE",
    "MANIFEST_FILE",
    "check_no_links",
    "check_out_path",
    "check_unlocked",
    "check_writable",
    "default_out_dir",
    "find_link",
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
# Damaged checkpoint steps of a run (edaq_jax.io.checkpoints) and chunk files of a
# sweep are moved here, never deleted.
DAMAGED_SUBDIR = "checkpoints-damaged"

_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)

# ".<name>.<8 random characters>.tmp": edaq_jax.io.atomic's temporary files.
_TEMP = re.compile(r"^\.(?P<name>.+)\.[A-Za-z0-9_]{8}" + re.escape(TEMP_SUFFIX) + "$")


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


def find_link(out_dir: str | os.PathLike, relative: str) -> Path | None:
    """The first component of ``out_dir/relative`` below ``out_dir`` that is a
    symbolic link (the file itself included), or None."""
    path = Path(out_dir)
    for part in Path(relative).parts:
        path = path / part
        if path.is_symlink():
            return path
        if not path.exists():
            return None
    return None


def check_no_links(out_dir: str | os.PathLike, field: str = "out") -> None:
    """``ConfigError`` naming a symbolic link where the tools write in ``out_dir``:
    at its top level, in ``checkpoints/`` or ``checkpoints-damaged/``, or on the
    way to a file its manifest records. Reads only."""
    out = Path(out_dir)
    if not out.is_dir():
        return
    for folder in (out, out / CHECKPOINT_SUBDIR, out / DAMAGED_SUBDIR):
        if folder is not out and (folder.is_symlink() or not folder.is_dir()):
            continue  # a link here is named by the scan of the top level
        try:
            with os.scandir(folder) as entries:
                links = sorted(e.path for e in entries if e.is_symlink())
        except OSError:
            continue  # unreadable: the writability checks and the writes report it
        if links:
            raise link_error(out, links[0], field)
    for rel in read_manifest(out, field):
        link = find_link(out, rel)
        if link is not None:
            raise link_error(out, link, field)


def read_manifest(out_dir: str | os.PathLike, field: str = "out") -> list[str]:
    """The paths (relative to ``out_dir``) earlier runs recorded writing there.

    A manifest that is a symbolic link is refused (``ConfigError``), never read.
    """
    path = Path(out_dir) / MANIFEST_FILE
    try:
        fd = os.open(path, os.O_RDONLY | _NOFOLLOW)
    except OSError as exc:
        if exc.errno == errno.ELOOP or path.is_symlink():
            raise link_error(out_dir, path, field) from None
        return []
    try:
        with os.fdopen(fd, "rb") as f:
            data = json.loads(f.read())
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
    crash mid-write still leaves them recorded). A symbolic link on the way to
    one of them is refused (``ConfigError``) before anything is recorded."""
    for rel in (MANIFEST_FILE, *relative):
        link = find_link(out_dir, rel)
        if link is not None:
            raise link_error(out_dir, link)
    known = read_manifest(out_dir)
    new = [r for r in relative if r not in known]
    if new:
        write_json_atomic(Path(out_dir) / MANIFEST_FILE, {"format": 1, "files": known + new})


def remove_recorded(out_dir: str | os.PathLike, *, checkpoints: bool) -> list[str]:
    """--overwrite: remove what the manifest records (outputs; checkpoint steps and
    orbax's temporaries of them with ``checkpoints``); return what was removed.

    Nothing else is touched: a file the user put there stays, and so do the
    damaged checkpoints moved to checkpoints-damaged/. No symbolic link is
    followed: one on the way to a recorded path (or the path itself) is refused
    (``ConfigError`` naming it) before anything is removed, and each removal is
    made relative to its folder opened with ``O_NOFOLLOW``.
    """
    out = Path(out_dir)
    removing, kept = [], []
    for rel in read_manifest(out):
        is_step = rel.startswith(f"{CHECKPOINT_SUBDIR}/")
        if is_step and not checkpoints:
            kept.append(rel)
            continue
        removing.append(rel)
        if is_step and find_link(out, CHECKPOINT_SUBDIR) is None:
            # orbax writes a step under a temporary name first
            removing += [
                f"{CHECKPOINT_SUBDIR}/{p.name}"
                for p in sorted((out / CHECKPOINT_SUBDIR).glob(f"{Path(rel).name}.orbax-*"))
            ]
    for rel in (MANIFEST_FILE, *removing):
        link = find_link(out, rel)
        if link is not None:
            raise link_error(out, link)
    removed = [rel for rel in removing if _remove_inside(out, rel)]
    write_json_atomic(out / MANIFEST_FILE, {"format": 1, "files": kept})
    return removed


def _remove_inside(out: Path, relative: str) -> bool:
    """Remove ``out/relative`` (a file or a folder tree) without following a link;
    False if it is not there."""
    *folders, name = Path(relative).parts
    try:
        fd = open_folder(out, folders)
    except (FileNotFoundError, NotADirectoryError):
        return False
    try:
        try:
            st = os.stat(name, dir_fd=fd, follow_symlinks=False)
        except FileNotFoundError:
            return False
        if stat.S_ISLNK(st.st_mode):
            raise link_error(out, out / relative)
        if stat.S_ISDIR(st.st_mode):
            shutil.rmtree(name, dir_fd=fd)  # fd-based: links inside are removed, not followed
        else:
            os.unlink(name, dir_fd=fd)
    finally:
        os.close(fd)
    return True


def _remove_stale_temps(out: Path) -> list[str]:
    """Remove the temporary files of atomic writes that a killed process left beside
    the manifest or a recorded file (under the lock: no writer of ours is live)."""
    recorded = set(read_manifest(out)) | {MANIFEST_FILE}
    folders = {str(Path(r).parent) for r in recorded}
    removed = []
    for folder in sorted(folders):
        parts = [] if folder == "." else list(Path(folder).parts)
        try:
            fd = open_folder(out, parts)
        except (OSError, ConfigError):
            continue  # gone, not a folder, or a link (refused where it is written)
        try:
            for name in os.listdir(fd):
                m = _TEMP.match(name)
                rel = name if not parts else f"{folder}/{name}"
                if m is None or str(Path(rel).with_name(m["name"])) not in recorded:
                    continue
                if stat.S_ISREG(os.stat(name, dir_fd=fd, follow_symlinks=False).st_mode):
                    os.unlink(name, dir_fd=fd)
                    removed.append(rel)
        finally:
            os.close(fd)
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
    """``ConfigError`` if a running process holds ``out_dir``'s lock, or if a
    symbolic link sits where the tools write (``check_no_links``); writes nothing."""
    check_no_links(out_dir, field)
    try:
        import fcntl
    except ImportError:  # no advisory locks on this platform
        return
    try:
        fd = os.open(Path(out_dir) / LOCK_FILE, os.O_RDONLY | _NOFOLLOW)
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

    The lock file is opened with ``O_NOFOLLOW``; once it is held, a symbolic
    link in the folder is refused (``check_no_links``), stale temporary files
    of earlier atomic writes are removed, and the block's atomic writes into
    the folder follow no link (``guarded_folder``).
    """
    try:
        import fcntl
    except ImportError:  # no advisory locks on this platform
        check_no_links(out_dir, field)
        with guarded_folder(out_dir):
            yield None
        return
    path = Path(out_dir) / LOCK_FILE
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | _NOFOLLOW, 0o644)
        except OSError as exc:
            if exc.errno == errno.ELOOP or path.is_symlink():
                raise link_error(out_dir, path, field) from None
            raise
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            error = _locked_error(Path(out_dir), fd, field)
            os.close(fd)
            raise error from None
        held = os.fstat(fd)
        if not stat.S_ISREG(held.st_mode) or held.st_nlink != 1:
            # A hard link to another file (O_NOFOLLOW stops only symbolic ones).
            os.close(fd)
            raise ConfigError(
                field,
                str(out_dir),
                "a folder whose lock file is the tools' own (remove it, or choose another --out)",
                reason=f"{path} is not a plain file of its own (a hard link?); it is not written",
            )
        try:  # the holder before us may have removed the file: lock the one in place
            if os.stat(path, follow_symlinks=False).st_ino == held.st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        check_no_links(out_dir, field)
        _remove_stale_temps(Path(out_dir))
        with guarded_folder(out_dir):
            yield path
    finally:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
        os.close(fd)
