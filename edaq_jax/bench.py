"""Benchmarks: ``python -m edaq_jax.bench [--quick] [--out DIR]``.

Measures in one process, after warm-up, as medians of repeats:

- population_cost throughput (gaits/s) by population and dtype;
- the floor: XLA sin + cos throughput here times the implementation's
  transcendental count per gait (XLA cost analysis of the unoptimised
  single-gait cost), and the fraction of it reached;
- the NumPy reference cost (edaq_jax.biped.reference_numpy) on the same gaits;
- a fused paper-size run (16 x 100) after compile, and its compile time;
- value-and-gradient of the population cost (``population_value_and_grad``):
  compile time, throughput and its time over the population cost's at each
  population (the two interleaved, medians, the same warm-up), and the
  deterministic ratio of XLA's operation counts the hybrid's budget uses;
- sweep throughput and the share of ask + tell against evaluation;
- the sweep command (``python -m edaq_jax.sweep --strategies edaq``, the
  largest sweep size's runs, warm compile cache, in a child process, per
  phase) over the bare ``jax.vmap`` of ``optimize`` after compile;
- EDA_Q ask + tell against evosax CMA-ES ask + tell (18 dims, population 16);
- per strategy, the rate of a whole run (ask, cost, tell, history) over the
  cost alone's, at population 16 over --search-lanes lanes: the search's own
  work against the cost's (``edaq_jax.search.overhead``).

Writes bench.json, bench.md and throughput.png into --out.  Speed is shown
here, never asserted in tests.
"""

from __future__ import annotations

import argparse
import contextlib
import sys

from edaq_jax.cli.bench_tool import (
    MAX_REPEATS,
    check_sizes,
    markdown_table,
    run_bench,
    write_outputs,
)


def _sizes(text: str) -> tuple[int, ...]:
    """argparse type: a comma list of integers >= 1."""
    try:
        values = tuple(int(t) for t in text.split(","))
    except ValueError:
        values = ()
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}; allowed: a comma list of integers >= 1")
    return values


def _repeats(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}; allowed: an integer >= 1")
    return value


def _names(text: str) -> tuple[str, ...]:
    """argparse type: a comma list of names (checked against the strategies in
    ``check_sizes``, which imports them)."""
    names = tuple(t.strip() for t in text.split(","))
    if not all(names):
        raise argparse.ArgumentTypeError(f"{text!r}; allowed: a comma list of strategy names")
    return names


PROG = "edaq_jax.bench"


def build_parser() -> argparse.ArgumentParser:
    from edaq_jax._version import __version__
    from edaq_jax.cli.common import OneLineParser

    parser = OneLineParser(
        prog=PROG,
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="sizes are checked before any measurement: --repeats at most "
        f"{MAX_REPEATS} (the median of more is no more precise); --populations and "
        "--sweep-sizes by the memory their rows need, estimated from shapes (the gait "
        "report per gait, the sweep's runs and lanes), against 3/4 of the device's memory "
        "(half the RAM on a CPU).\n\n"
        "exit status: 0 done; 2 bad input, a size too large or --out in use by another run "
        "(one line on stderr, checked before any measurement); 1 a file could not be "
        "written (one line naming the path and the cause); 130 interrupted (SIGINT), 143 "
        "terminated (SIGTERM): stopped between two timed calls, nothing written (a "
        "signal while the outputs are written lets them finish: 0).",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("--quick", action="store_true", help="small sizes, under a minute")
    parser.add_argument("--out", default="bench_out", help="output directory")
    parser.add_argument(
        "--repeats",
        type=_repeats,
        default=None,
        help=f"timed repeats per measurement, 1 to {MAX_REPEATS}",
    )
    parser.add_argument(
        "--populations",
        type=_sizes,
        default=None,
        metavar="N[,N...]",
        help="population sizes of the throughput rows (default: the preset's)",
    )
    parser.add_argument(
        "--sweep-sizes",
        type=_sizes,
        default=None,
        metavar="R[,R...]",
        help="runs per sweep of the sweep rows (default: the preset's)",
    )
    parser.add_argument(
        "--search-lanes",
        type=_repeats,
        default=None,
        metavar="L",
        help="lanes of the search-work rows (default: 256 with --quick, else 2000)",
    )
    parser.add_argument(
        "--search-strategies",
        type=_names,
        default=None,
        metavar="NAME[,NAME...]",
        help="strategies of the search-work rows, as experiments/search_overhead.py "
        "names them (default: all; with --quick edaq:pooled, umda, cmaes)",
    )
    parser.add_argument(
        "--quiet",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="no progress bar and no closing table",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    from edaq_jax.cli.common import stop_signals

    # SIGINT/SIGTERM taken first, acted on between timed calls (never inside JAX).
    with stop_signals():
        return _main(argv)


def _main(argv: list[str] | None) -> int:
    from edaq_jax.cli.common import cannot_write, check_stop, os_error_of, stopped_status
    from edaq_jax.io.config import ConfigError
    from edaq_jax.io.rundir import check_out_path, check_unlocked, lock_out_dir

    parser = build_parser()
    args = parser.parse_args(argv)
    out = None
    try:
        try:
            # Before any measurement (they take minutes): a folder that can be written
            # and that no other run holds, and sizes that fit (cli/bench_tool.check_sizes).
            out = check_out_path(args.out, "out")
            check_unlocked(out, "out")
            check_sizes(
                args.quick,
                args.repeats,
                args.populations,
                args.sweep_sizes,
                search_strategies=args.search_strategies,
            )
        except ValueError as exc:
            parser.error(str(exc))
        check_stop()
        made = not out.exists()
        try:
            out.mkdir(parents=True, exist_ok=True)
            with lock_out_dir(out):
                result = run_bench(
                    quick=args.quick,
                    repeats=args.repeats,
                    populations=args.populations,
                    sweep_sizes=args.sweep_sizes,
                    progress=not args.quiet,
                    search_lanes=args.search_lanes,
                    search_strategies=args.search_strategies,
                )
                check_stop()  # the last safe point: from here the outputs are written whole
                write_outputs(result, str(out))
        except BaseException:
            if made:  # a folder this call made and left empty goes again
                with contextlib.suppress(OSError):
                    out.rmdir()
            raise
    except ConfigError as exc:
        parser.error(str(exc))
    except KeyboardInterrupt as exc:
        what, status = stopped_status(exc)
        where = f" to {out}" if out is not None else ""
        print(f"{PROG}: {what}; nothing written{where}", file=sys.stderr)
        return status
    except Exception as exc:
        err = os_error_of(exc)
        if err is None:
            raise
        print(f"{PROG}: error: {cannot_write(err, out)}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(markdown_table(result))
    return 0


if __name__ == "__main__":
    from edaq_jax.cli.common import run_command

    run_command(main, PROG)
