"""Atomic file writes: the one helper every writer of the package goes through.

``write_bytes_atomic`` writes to a temporary file in the target's folder,
flushes it to disk and renames it over the target (``os.replace``), so a
reader sees the old file or the new one, never a part, and a crash never
leaves a half-written file under the target's name.  The others are
conveniences on top of it (text, strict JSON, ``.npz``, a Matplotlib figure).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import tempfile
from collections.abc import Mapping
from typing import Any

import numpy as np

# In the base layer (the physics' MuJoCo replay returns JSON-ready metrics too);
# re-exported here beside the writer that uses it.
from edaq_jax._json import to_strict_json

__all__ = [
    "save_figure",
    "to_strict_json",
    "write_bytes_atomic",
    "write_json_atomic",
    "write_npz_atomic",
    "write_text_atomic",
]


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> str:
    """Write ``data`` to ``path`` atomically; returns the path as a string.

    The bytes go to a temporary file in the same folder (same file system),
    are flushed to disk, then ``os.replace`` puts the file under its name: a
    reader sees the old file or the new one, never a part.  On any error the
    temporary file is removed.  A new file gets mode 0o644; an existing
    file keeps its mode.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    try:
        mode = os.stat(path).st_mode & 0o777
    except FileNotFoundError:
        mode = 0o644
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{os.path.basename(path)}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise
    return path


def save_figure(fig: Any, path: str | os.PathLike, **savefig: Any) -> str:
    """A Matplotlib figure as ``write_bytes_atomic`` of its PNG; returns the path.

    The image is rendered in memory first, so an interrupted render leaves no
    file; ``savefig`` are ``Figure.savefig``'s options (e.g. ``dpi``).
    """
    buf = io.BytesIO()
    fig.savefig(buf, format=savefig.pop("format", "png"), **savefig)
    return write_bytes_atomic(path, buf.getvalue())


def write_npz_atomic(path: str | os.PathLike, arrays: Mapping[str, Any]) -> str:
    """``np.savez`` of ``arrays`` through ``write_bytes_atomic``; returns the path."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return write_bytes_atomic(path, buf.getvalue())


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
