"""The command line every script in experiments/ shares.

Each script parses its own sizes with ``parser()`` (``--help`` exits before
anything runs), then:

- ``--out DIR`` writes the figures and the markdown block (``<name>.md``)
  into DIR;
- ``--update-docs`` (off by default) replaces the script's block in its doc
  (docs/results.md, docs/edaq.md) and its figures in docs/figures/; the
  block records ``command_line(...)``, the command that actually made it;
- ``--quiet`` turns off the progress on stderr: ``bar`` over the work where
  it has a count (cells, seeds, strategies, ...), ``phase`` (a ticking
  elapsed-time line) or ``stage`` (one line) where it has none.  stdout (the
  markdown) is the same with or without it; under ``--quiet`` only errors
  reach stderr.

Without --out or --update-docs, a script prints its markdown and writes nothing.
"""

from __future__ import annotations

import argparse
import contextlib
import shlex
import sys
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from edaq_jax.cli.common import OneLineParser, stage_messages
from edaq_jax.io.export import write_bytes_atomic, write_text_atomic

REPO = Path(__file__).resolve().parent.parent
DOCS = REPO / "docs"
FIGURES = DOCS / "figures"


# The package's one-line parser (the team's CLI rule), under the name scripts use.
Parser = OneLineParser


def parser(script: str, description: str, doc: str | None) -> Parser:
    """A parser for ``experiments/<script>`` with --version, --quiet, --out (and
    --update-docs when it has a doc)."""
    p = Parser(
        prog=f"experiments/{script}",
        description=description,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_version(p)
    add_quiet(p)
    p.add_argument(
        "--out",
        metavar="DIR",
        default=None,
        help="write the figures and the markdown block here (default: nothing written)",
    )
    if doc is not None:
        p.add_argument(
            "--update-docs",
            action="store_true",
            help=f"replace this script's block in {doc} and its figures in docs/figures/ "
            "(off by default)",
        )
    return p


def add_version(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``--version``: the script's name and the edaq_jax version (every script has it)."""
    from edaq_jax._version import __version__

    p.add_argument("--version", action="version", version=f"%(prog)s (edaq_jax {__version__})")
    return p


def add_quiet(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``--quiet``: no progress on stderr (``parser()`` adds it; a script that builds
    its own parser calls this, so every script has the same flag)."""
    p.add_argument(
        "--quiet",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="no progress bar or stage line on stderr, only errors (stdout is the same)",
    )
    return p


def bar(work: Iterable[Any] | int, desc: str, quiet: bool, unit: str = "it") -> Any:
    """A tqdm bar on stderr over ``work`` (an iterable, or a count to ``update``),
    named ``desc``; disabled (nothing written) when ``quiet``.

    Write to it (``update``, ``set_postfix_str``), never read it to decide
    anything: a disabled tqdm lacks some attributes (``postfix``)."""
    from tqdm import tqdm

    options = dict(desc=desc, unit=unit, file=sys.stderr, disable=quiet, dynamic_ncols=True)
    if isinstance(work, int) and not isinstance(work, bool):
        return tqdm(total=work, **options)
    return tqdm(work, **options)


def phase(message: str, desc: str, quiet: bool) -> contextlib.AbstractContextManager[None]:
    """A phase without a count: an elapsed-time line ticking on stderr while it
    runs, gone when it ends (``edaq_jax.io.progress.phase``); none when ``quiet``."""
    from edaq_jax.io.progress import phase as progress_phase

    return progress_phase(message, desc, progress=not quiet)


def stage(quiet: bool) -> Callable[[str], None]:
    """A function that prints one stage line on stderr (nothing when ``quiet``)."""
    return stage_messages(quiet=quiet)


def echo(text: str) -> None:
    """``print(text)`` to stdout, with any bar on stderr cleared around it (so a
    terminal shows the line whole); stdout gets exactly what print writes."""
    from tqdm import tqdm

    tqdm.write(text, file=sys.stdout)


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}; allowed: an integer >= 1") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}; allowed: an integer >= 1")
    return value


def float_list(text: str) -> tuple[float, ...]:
    """argparse type: a comma list of numbers, e.g. ``0.05,0.1``."""
    items = [t.strip() for t in text.split(",")]
    try:
        values = tuple(float(t) for t in items)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}; allowed: a comma list of numbers") from None
    return values


def command_line(script: str, argv: Sequence[str]) -> str:
    """The command as a user types it: ``python experiments/<script> <argv>``."""
    return " ".join(["python", f"experiments/{script}", *map(shlex.quote, argv)])


def check_out(p: argparse.ArgumentParser, out: str | None) -> Path | None:
    """--out as a folder that can be created (an existing file is an error)."""
    if out is None:
        return None
    path = Path(out)
    if path.exists() and not path.is_dir():
        p.error(f"--out = {out!r}: exists and is not a folder")
    return path


def write_out(out: Path | None, name: str, markdown: str, figures: Sequence[Path]) -> None:
    """Write ``<name>.md`` and copies of the figures into ``out`` (if given)."""
    if out is None:
        return
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / f"{name}.md", markdown)
    for f in figures:
        if Path(f).resolve().parent != out.resolve():
            write_bytes_atomic(out / Path(f).name, Path(f).read_bytes())


def name_list(kind: str, allowed: Sequence[str]) -> Callable[[str], list[str]]:
    """argparse type: a comma list of names from ``allowed`` (``kind`` names the field
    in argparse's messages)."""

    def parse(text: str) -> list[str]:
        items = [t.strip() for t in text.split(",") if t.strip()]
        if not items or any(t not in allowed for t in items):
            raise argparse.ArgumentTypeError(
                f"{text!r}; allowed: a comma list of names from {', '.join(allowed)}"
            )
        return items

    parse.__name__ = kind
    return parse


def write_rows_csv(path: Path, rows: Sequence[dict]) -> None:
    """``rows`` (dicts) as a CSV file, one column per key any row has, sorted."""
    import csv
    import io

    buf = io.StringIO(newline="")
    writer = csv.DictWriter(buf, fieldnames=sorted({k for r in rows for k in r}))
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(Path(path), buf.getvalue())


def write_table_outputs(
    out: Path, stem: str, result: dict, rows: Sequence[dict], block: str
) -> None:
    """A comparison's three files in ``out``: ``stem``.json (``result``), ``stem``.csv
    (``rows``) and ``stem``.md (the markdown ``block`` the docs get)."""
    import json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / f"{stem}.json", json.dumps(result, indent=1))
    write_rows_csv(out / f"{stem}.csv", rows)
    write_text_atomic(out / f"{stem}.md", block)


def write_block(path: Path, start: str, end: str, block: str, title: str) -> None:
    """Replace the text between ``start`` and ``end`` in ``path`` (create it if needed)."""
    path = Path(path)
    text = path.read_text() if path.exists() else "# Results\n"
    new = f"{start}\n{block}{end}"
    if start in text and end in text and text.index(start) < text.index(end):
        i, j = text.index(start), text.index(end) + len(end)
        text = text[:i] + new + text[j:]
    else:
        text = text.rstrip("\n") + f"\n\n## {title}\n\n{new}\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, text)


def run_or_reuse(
    values: dict[str, Any], run_dir: Path, *, out: Path, allowed: str, overwrite: bool = False
) -> tuple[dict[str, Any], float]:
    """One ``python -m edaq_jax.run`` of ``values`` into ``run_dir``, or its earlier
    result: (result.json, wall time s of the run; 0 when an earlier result was kept).

    An earlier result.json is kept only if its whole run configuration (the preset
    merged, the robot tables resolved) equals the one ``values`` give, but for
    ``run_settings.RESULT_NEUTRAL`` (the model file's path, the checkpoint
    interval): a preset changed since is a different run.  One of other settings
    is refused (``ConfigError`` on ``out``, naming the first difference, with
    ``allowed``) unless ``overwrite``; a run interrupted before its result
    (checkpoints, no result.json) is resumed.
    """
    import json
    import time

    from edaq_jax.io import results as run_results
    from edaq_jax.io import run_settings, rundir
    from edaq_jax.io.config import ConfigError
    from edaq_jax.search import checkpointed, preflight

    result_path = run_dir / run_results.RESULT_FILE
    wanted = json.loads(json.dumps(run_settings.load_run_config(values)[0].to_dict()))
    if result_path.exists():
        result = json.loads(result_path.read_text())
        stored = json.loads(json.dumps(result.get("config", {})))
        diff = next(
            (
                f"{key} = {stored.get(key)!r}, not {value!r}"
                for key, value in wanted.items()
                if key not in run_settings.RESULT_NEUTRAL and stored.get(key) != value
            ),
            None,
        )
        if diff is None:
            return result, 0.0
        if not overwrite:
            raise ConfigError("out", str(out), allowed, reason=f"{run_dir} holds a run with {diff}")
    plan = None
    if not result_path.exists() and (run_dir / rundir.CHECKPOINT_SUBDIR).is_dir():
        try:  # an interrupted run of the same settings continues
            plan = preflight.prepare_run(values, resume=run_dir)
        except ConfigError:
            if not overwrite:
                raise
    if plan is None:
        plan = preflight.prepare_run(values, overwrite=overwrite)
    t0 = time.perf_counter()
    checkpointed.execute(plan)
    return json.loads(result_path.read_text()), time.perf_counter() - t0
