"""JAX's persistent compilation cache, on by default for the command-line tools.

A default run is mostly compilation (the chunks and the full gait report);
with the cache a later run of the same configuration loads the compiled
programs from disk instead (docs/performance.md has the timings). The CLIs
call ``configure`` before any compilation; importing this module changes
nothing.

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

__all__ = ["ENV", "OFF_VALUES", "configure", "default_folder"]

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
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError:
            jax.config.update("jax_enable_compilation_cache", False)
            return None
        folder = str(path)
        jax.config.update("jax_compilation_cache_dir", folder)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    jax.config.update("jax_enable_compilation_cache", True)
    return folder
