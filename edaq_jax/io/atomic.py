"""Atomic file writes: the one helper every writer of the package goes through.

``atomic_file`` opens a temporary file in the target's folder and, when its
block ends, flushes it to disk and renames it over the target
(``os.replace``), so a reader sees the old file or the new one, never a
part, and a crash never leaves a half-written file under the target's name.
``write_bytes_atomic`` writes bytes through it; the others are conveniences
on top (text, strict JSON, ``.npz`` streamed into the file, a Matplotlib
figure); a large file written piece by piece (a sweep's history.npz and
sweep.csv) uses ``atomic_file`` itself.

Inside a tool's output folder (``guarded_folder``: the folder a tool holds
the lock of, ``edaq_jax.io.rundir.lock_out_dir``) no symbolic link is
followed: each folder below it is opened with ``O_NOFOLLOW`` relative to the
one above (``open_folder``), the file is created and renamed relative to
that descriptor, and a link in the way is refused (``ConfigError`` naming
it), so a link planted in the folder cannot send a write elsewhere.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import secrets
import stat
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np

# In the base layer (the physics' MuJoCo replay returns JSON-ready metrics too);
# re-exported here beside the writer that uses it.
from edaq_jax._json import to_strict_json
from edaq_jax.io.config import ConfigError

__all__ = [
    "TEMP_SUFFIX",
    "atomic_file",
    "guarded_folder",
    "link_error",
    "open_folder",
    "save_figure",
    "to_strict_json",
    "write_bytes_atomic",
    "write_json_atomic",
    "write_npz_atomic",
    "write_text_atomic",
]


# A temporary file is ".<target name>.<8 random characters>.tmp" beside its target
# (edaq_jax.io.rundir removes those a killed process left).
TEMP_SUFFIX = ".tmp"

# The folders whose insides are written without following links (innermost last).
_GUARDED: list[str] = []

_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_DIRECTORY = getattr(os, "O_DIRECTORY", 0)


@contextlib.contextmanager
def guarded_folder(folder: str | os.PathLike) -> Iterator[None]:
    """Within the block, every ``write_bytes_atomic`` into ``folder`` (or below it)
    follows no symbolic link below ``folder``; ``folder`` itself may be one."""
    _GUARDED.append(os.path.abspath(folder))
    try:
        yield
    finally:
        _GUARDED.remove(os.path.abspath(folder))


def link_error(
    folder: str | os.PathLike, link: str | os.PathLike, field: str = "out"
) -> ConfigError:
    """The one-line refusal of a symbolic link found inside a tool's output folder."""
    try:
        target = os.readlink(link)
    except OSError:
        target = "elsewhere"
    return ConfigError(
        field,
        str(folder),
        "a folder without symbolic links where the tools write (remove the link, or choose "
        "another --out)",
        reason=f"{link} is a symbolic link to {target}; it is not followed",
    )


def open_folder(root: str | os.PathLike, parts: Sequence[str]) -> int:
    """A descriptor of ``root/parts[0]/parts[1]/...`` opened without following a link
    below ``root`` (``root`` itself is opened as given); the caller closes it.

    Raises ``ConfigError`` (``link_error``) naming the first component that is a
    symbolic link, ``OSError`` for the rest (a missing folder: ``FileNotFoundError``).
    """
    fd = os.open(root, os.O_RDONLY | _DIRECTORY)
    path = os.fspath(root)
    try:
        for part in parts:
            path = os.path.join(path, part)
            try:
                child = os.open(part, os.O_RDONLY | _DIRECTORY | _NOFOLLOW, dir_fd=fd)
            except OSError as exc:
                if exc.errno in (errno.ELOOP, errno.ENOTDIR) and os.path.islink(path):
                    raise link_error(root, path) from None
                raise
            os.close(fd)
            fd = child
    except BaseException:
        os.close(fd)
        raise
    return fd


def _guard_of(path: str) -> str | None:
    """The innermost guarded folder holding ``path`` (compared as written, unresolved)."""
    for root in reversed(_GUARDED):
        rel = os.path.relpath(path, root)
        if rel != os.curdir and not rel.startswith(os.pardir + os.sep) and rel != os.pardir:
            return root
    return None


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> str:
    """Write ``data`` to ``path`` atomically; returns the path as a string.

    The bytes go to a temporary file in the same folder (same file system),
    are flushed to disk, then ``os.replace`` puts the file under its name: a
    reader sees the old file or the new one, never a part.  On any error the
    temporary file is removed.  A new file gets mode 0o644; an existing
    file keeps its mode.  Inside a ``guarded_folder`` a symbolic link on the
    way (a folder or the file itself) is refused with ``ConfigError``.
    """
    with atomic_file(path) as f:
        f.write(data)
    return os.fspath(path)


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[io.BufferedWriter]:
    """A binary file that becomes ``path`` atomically when the block ends without error.

    ``write_bytes_atomic`` for a file written piece by piece (a large .npz
    streamed from disk, a CSV row by row), so it need not be in memory
    whole: the same temporary file, fsync, rename and link rules.  The file
    is seekable (``zipfile`` writes into it).  On an error in the block the
    temporary file is removed and ``path`` is left as it was.
    """
    path = os.fspath(path)
    absolute = os.path.abspath(path)
    root = _guard_of(absolute)
    guarded = root is not None
    if root is None:
        root, parts = os.path.dirname(absolute), [os.path.basename(absolute)]
    else:
        parts = os.path.relpath(absolute, root).split(os.sep)
    name = parts[-1]
    fd = open_folder(root, parts[:-1])
    try:
        try:
            st = os.stat(name, dir_fd=fd, follow_symlinks=False)
        except FileNotFoundError:
            mode = 0o644
        else:
            if guarded and stat.S_ISLNK(st.st_mode):
                raise link_error(root, path)
            mode = st.st_mode & 0o777
        tmp = _create_temp(fd, name)
        try:
            tmp_fd = os.open(tmp, os.O_RDWR | _NOFOLLOW, dir_fd=fd)
            with os.fdopen(tmp_fd, "w+b") as f:
                yield f
                f.flush()
                os.fchmod(f.fileno(), mode)
                os.fsync(f.fileno())
            os.replace(tmp, name, src_dir_fd=fd, dst_dir_fd=fd)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp, dir_fd=fd)
            raise
    finally:
        os.close(fd)


def _create_temp(fd: int, name: str) -> str:
    """Create (exclusively, mode 0o600) ``.<name>.<random>.tmp`` in folder ``fd``."""
    for _ in range(100):
        tmp = f".{name}.{secrets.token_hex(4)}{TEMP_SUFFIX}"
        try:
            os.close(
                os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW, 0o600, dir_fd=fd)
            )
        except FileExistsError:
            continue
        return tmp
    raise FileExistsError(errno.EEXIST, "no free temporary name", name)


def save_figure(fig: Any, path: str | os.PathLike, **savefig: Any) -> str:
    """A Matplotlib figure as ``write_bytes_atomic`` of its PNG; returns the path.

    The image is rendered in memory first, so an interrupted render leaves no
    file; ``savefig`` are ``Figure.savefig``'s options (e.g. ``dpi``).
    """
    buf = io.BytesIO()
    fig.savefig(buf, format=savefig.pop("format", "png"), **savefig)
    return write_bytes_atomic(path, buf.getvalue())


def write_npz_atomic(path: str | os.PathLike, arrays: Mapping[str, Any]) -> str:
    """``np.savez`` of ``arrays`` into an ``atomic_file``; returns the path.

    Written straight to the temporary file (the bytes ``np.savez`` gives a
    buffer), so the archive is never held in memory beside its arrays.
    """
    with atomic_file(path) as f:
        np.savez(f, **arrays)
    return os.fspath(path)


def write_text_atomic(path: str | os.PathLike, text: str) -> str:
    """``write_bytes_atomic`` of UTF-8 text with Unix newlines; returns the path."""
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | os.PathLike, obj: Any, *, indent: int | None = 2) -> str:
    """Write ``obj`` as strict JSON (RFC 8259), atomically; returns the path.

    Non-finite floats (NaN, +-inf, also inside arrays) are written as
    ``null``, since strict JSON has no NaN; see ``to_strict_json`` for the
    other conversions.  Keys keep their order.
    """
    text = json.dumps(to_strict_json(obj), indent=indent, allow_nan=False)
    return write_text_atomic(path, text + "\n")
