"""Bad input and config files: the one error type and the one file reader.

Every command line (``edaq_jax.run``, ``.sweep``, ``.bench``, ``.replay``)
reports bad input as ``ConfigError``, one line::

    edaq_jax.<tool>: error: <field>: <value> (<reason>); allowed: <what>

and reads its ``--config`` file with ``read_config_file``: TOML or JSON, the
keys a tool allows (an unknown one is refused with the list), paths taken
relative to the file's folder, nested tables (a sweep's ``[grid]``) checked
the same way. ``library_error`` turns the ``"<field> = <value>: must be
<what>"`` messages of the library's own checks into a ``ConfigError``.
"""

from __future__ import annotations

import ast
import json
import os
import re
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "NO_VALUE",
    "STRATEGIES",
    "STRATEGY_NAMES",
    "ConfigError",
    "library_error",
    "read_config_file",
    "read_table",
    "strategy_label",
]

NO_VALUE = object()  # a ConfigError that names no single value

# The strategies every tool knows (``--strategy``, ``--strategies``) and the name
# each prints; here, free of JAX, so that a tool's ``--help`` imports none.
STRATEGIES = ("edaq", "umda", "random", "gaussian", "cmaes", "snes", "edaq_chain")
STRATEGY_NAMES = {
    "edaq": "EDA_Q",
    "umda": "UMDA",
    "random": "random search",
    "gaussian": "Gaussian EDA",
    "cmaes": "CMA-ES",
    "snes": "SNES",
    "edaq_chain": "EDA_Q (Gaussian chain)",
}


def strategy_label(name: str, variant: str | None = None) -> str:
    """The name a tool prints for strategy ``name``, EDA_Q's reading always named.

    ``"edaq"`` runs a reading (``variant``, else the library's default), so its
    label says which: ``"EDA_Q (pooled)"``, ``"EDA_Q (literal)"``; ``"edaq:<reading>"``
    (the sweep's form) names its own. Other strategies have one form each.
    """
    base, colon, named = name.partition(":")
    if base != "edaq":
        return STRATEGY_NAMES[base]
    if not colon and variant is None:
        from edaq_jax.strategies.edaq import DEFAULT_VARIANT  # imports JAX: only when asked

        variant = DEFAULT_VARIANT
    return f"{STRATEGY_NAMES[base]} ({named if colon else variant})"


class ConfigError(ValueError):
    """Bad user input: names the field, the value given and what is allowed.

    ``str(error)`` is one line: ``"<field>: <value> (<reason>); allowed: <allowed>"``
    (without ``: <value>`` when ``value`` is ``NO_VALUE``).
    """

    def __init__(self, field: str, value: Any, allowed: str, reason: str | None = None) -> None:
        self.field, self.value, self.allowed, self.reason = field, value, allowed, reason
        shown = value.tolist() if isinstance(value, (np.ndarray, np.generic)) else value
        text = field if value is NO_VALUE else f"{field}: {shown!r}"
        if reason:
            text += f" ({reason})"
        super().__init__(" ".join(f"{text}; allowed: {allowed}".split()))


class _Shown:
    """A value known only as the text a message showed it as (its repr is that text)."""

    def __init__(self, text: str) -> None:
        self.text = text

    def __repr__(self) -> str:
        return self.text


def _value_of(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
        return _Shown(text)


# "alpha = 0.0: must be in (0, 1]", "BipedModel.torso_mass_kg = -1.0: must be > 0", ...
_MUST = re.compile(r"^([\w.\[\]'/]+) = (.*?): must (?:be |satisfy )?(.*)$", re.DOTALL)
# "params_grid: 'beta' is not a hyperparameter of EDAQ; allowed: alpha, gamma"
_ALLOWED = re.compile(r"^([\w.\[\]'/]+): (.*); allowed: (.*)$", re.DOTALL)


def library_error(
    exc: Exception,
    field: str,
    allowed: str,
    *,
    prefix: str = "",
    rename: Mapping[str, str] | None = None,
) -> ConfigError:
    """A library ``ValueError`` as a ``ConfigError``.

    A message ``"<name> = <value>: must be <what>"`` gives the field
    ``prefix + name`` (``rename`` maps a library name to the tool's, e.g.
    ``params_grid`` -> ``grid``; with a prefix, the class that owns the field,
    ``EDAQ.`` in ``EDAQ.num_elites``, is dropped), the value and ``<what>`` as
    allowed; one
    ``"<name>: <text>; allowed: <what>"`` keeps ``<text>`` as the reason. Any
    other message is the reason of an error on ``field`` with ``allowed``.
    """
    if isinstance(exc, ConfigError):
        return exc
    text = " ".join(str(exc).split())
    rename = rename or {}

    def name_of(library: str) -> str:
        if prefix:
            library = re.sub(r"^[A-Z]\w*\.", "", library)
        for old, new in rename.items():
            library = library.replace(old, new)
        return prefix + library

    m = _MUST.match(text)
    if m is not None:
        what = m.group(3)
        what = f"a value {what}" if what.startswith("in ") else what  # "in (0, 1]"
        return ConfigError(name_of(m.group(1)), _value_of(m.group(2)), what)
    m = _ALLOWED.match(text)
    if m is not None:
        return ConfigError(name_of(m.group(1)), NO_VALUE, m.group(3), reason=m.group(2))
    for old, new in rename.items():
        text = text.replace(old, new)
    return ConfigError(field, NO_VALUE, allowed, reason=text)


def read_table(path: str | os.PathLike, field: str) -> dict[str, Any]:
    """Parse a TOML or JSON file into a dict; ``ConfigError`` on ``field`` on any failure.

    A ``.json`` file is read as JSON, a ``.toml`` file as TOML, any other
    name as TOML and then JSON.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = getattr(exc, "strerror", None) or str(exc)
        raise ConfigError(field, str(path), "a readable TOML or JSON file", reason=reason) from None
    suffix = p.suffix.lower()
    parsers = {".json": ("JSON",), ".toml": ("TOML",)}.get(suffix, ("TOML", "JSON"))
    errors = []
    for kind in parsers:
        try:
            data = json.loads(text) if kind == "JSON" else tomllib.loads(text)
        except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
            errors.append(f"{kind}: {exc}")
            continue
        if not isinstance(data, dict):
            raise ConfigError(
                field, str(path), "a file whose top level is a table", reason="not a table"
            )
        return data
    raise ConfigError(field, str(path), "valid TOML or JSON", reason="; ".join(errors))


def read_config_file(
    path: str | os.PathLike,
    keys: Iterable[str],
    *,
    path_keys: Iterable[str] = (),
    bool_keys: Iterable[str] = (),
    tables: Mapping[str, Iterable[str]] | None = None,
    field: str = "config",
) -> dict[str, Any]:
    """A tool's ``--config`` file: its keys as given, checked against what it allows.

    Args:
      path: the TOML or JSON file.
      keys: the keys allowed at the top level (the tool's flag names with
        underscores); any other is refused, naming the allowed ones.
      path_keys: keys holding a path: a string, taken relative to the
        file's folder (``~`` expanded); an empty one stays empty (not the
        file's folder), so the tool refuses it as it refuses the flag.
      bool_keys: keys that must be true or false.
      tables: key -> the keys allowed inside that nested table (a sweep's
        ``[grid]``); the table is returned as a dict under its key.
      field: the name errors give the file (``config.<key>``).

    Returns:
      The file's keys and values; the values are the tool's to check.
    """
    allowed = tuple(keys)
    tables = {k: tuple(v) for k, v in (tables or {}).items()}
    data = read_table(path, field)
    for key, value in data.items():
        if key not in allowed:
            raise ConfigError(
                f"{field}.{key}", value, ", ".join(allowed), reason=f"unknown key in {path}"
            )
        if key in tables:
            if not isinstance(value, dict):
                raise ConfigError(f"{field}.{key}", value, "a table of key = value")
            for name, inner in value.items():
                if name not in tables[key]:
                    raise ConfigError(
                        f"{field}.{key}.{name}",
                        inner,
                        ", ".join(tables[key]),
                        reason=f"unknown key in {path}",
                    )
    for key in path_keys:
        if key in data:
            if not isinstance(data[key], str):
                raise ConfigError(f"{field}.{key}", data[key], "a path (a string)")
            if not data[key].strip():
                continue  # no path: left empty for the tool's own check, as from a flag
            p = Path(data[key]).expanduser()
            data[key] = str(p if p.is_absolute() else Path(path).parent / p)
    for key in bool_keys:
        if key in data and not isinstance(data[key], bool):
            raise ConfigError(f"{field}.{key}", data[key], "true or false")
    return data
