"""JAX's persistent compilation cache, on by default for the command-line tools.

A default run is mostly compilation (the chunks and the full gait report);
with the cache a later run of the same configuration loads the compiled
programs from disk instead (docs/performance.md has the timings). The CLIs
call ``configure`` before any compilation; API and notebook users call
``edaq_jax.enable_compile_cache()`` (``enable_compile_cache`` here) once,
before their first computation; importing this module changes nothing.

The folder is, in order: ``JAX_COMPILATION_CACHE_DIR`` when the user set it
(JAX's own setting wins), the folder named by ``EDAQ_JAX_COMPILE_CACHE``,
else ``$XDG_CACHE_HOME/edaq_jax/jax-compile-cache`` (``~/.cache/...``).
``EDAQ_JAX_COMPILE_CACHE=off`` (or ``0``, ``no``, ``false``) or a CLI's
``--no-compile-cache`` turns it off.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

from edaq_jax._checks import FieldTypeError, describe

__all__ = ["ENV", "OFF_VALUES", "configure", "default_folder", "enable_compile_cache"]

ENV = "EDAQ_JAX_COMPILE_CACHE"
OFF_VALUES = ("0", "off", "no", "false")
# Programs compiling faster than this are not worth a file (JAX's default is 1 s,
# which leaves out the smaller programs of a run that add up to seconds).
MIN_COMPILE_TIME_S = 0.2


def default_folder() -> Path:
    """``$XDG_CACHE_HOME/edaq_jax/jax-compile-cache`` (``~/.cache`` without it)."""
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(root) / "edaq_jax" / "jax-compile-cache"


def configure(enabled: bool = True) -> str | None:
    """Turn the persistent cache on (or off); returns the folder in use, or None.

    Args:
      enabled: False (``--no-compile-cache``) turns it off whatever the
        environment says.

    An unusable folder (not creatable) leaves the cache off rather than
    failing the run.
    """
    setting = os.environ.get(ENV, "").strip()
    if not enabled or setting.lower() in OFF_VALUES:
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    folder = jax.config.jax_compilation_cache_dir
    if not folder:
        path = Path(setting).expanduser() if setting else default_folder()
        if _usable_folder(path) is not None:
            jax.config.update("jax_enable_compilation_cache", False)
            return None
        _use(path)
    jax.config.update("jax_enable_compilation_cache", True)
    return jax.config.jax_compilation_cache_dir


def enable_compile_cache(path: str | os.PathLike | None = None) -> str | None:
    """Turn on JAX's persistent compilation cache for this process (the API's
    and the notebooks' counterpart of what the command-line tools do).

    A later process with the same programs loads them from disk instead of
    compiling them (the first ``jax.grad(problem.cost)`` of a session takes
    minutes on a loaded 2-core machine without it).  Call it once, before the
    first computation: JAX fixes its cache folder when it first compiles.

    Args:
      path: the folder (created if missing).  None: the tools' folder, in
        their order (``JAX_COMPILATION_CACHE_DIR``, ``EDAQ_JAX_COMPILE_CACHE``,
        ``$XDG_CACHE_HOME/edaq_jax/jax-compile-cache``), and
        ``EDAQ_JAX_COMPILE_CACHE=off`` leaves the cache off.

    Returns:
      the folder in use, or None where the environment turned the cache off.

    Raises:
      FieldTypeError: ``path`` is not a string or path.
      ValueError: ``path`` cannot be a writable folder (it is a file, or
        cannot be created or written).
    """
    if path is None:
        setting = os.environ.get(ENV, "").strip()
        if setting.lower() in OFF_VALUES:
            jax.config.update("jax_enable_compilation_cache", False)
            return None
        if jax.config.jax_compilation_cache_dir:
            jax.config.update("jax_enable_compilation_cache", True)
            return jax.config.jax_compilation_cache_dir
        folder, name = (Path(setting).expanduser(), ENV) if setting else (default_folder(), None)
    elif isinstance(path, (str, os.PathLike)) and not isinstance(path, bytes):
        folder, name = Path(path).expanduser(), "path"
    else:
        raise FieldTypeError(
            f"enable_compile_cache: path = {describe(path)}: must be a folder (str or "
            "os.PathLike) or None"
        )
    problem = _usable_folder(folder)
    if problem is not None:
        field = f"{name} = {str(folder)!r}" if name else f"the default folder {str(folder)!r}"
        raise ValueError(
            f"enable_compile_cache: {field}: {problem}; allowed: a folder this process can "
            "create and write"
        )
    _use(folder)
    jax.config.update("jax_enable_compilation_cache", True)
    return jax.config.jax_compilation_cache_dir


def _usable_folder(path: Path) -> str | None:
    """None where ``path`` is (now) a writable folder, else why not."""
    if path.exists() and not path.is_dir():
        return "exists and is not a folder"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"cannot be created ({exc.strerror or exc})"
    if not os.access(path, os.W_OK | os.X_OK):
        return "is not writable"
    return None


def _use(path: Path) -> None:
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
