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
- EDA_Q ask + tell against evosax CMA-ES ask + tell (18 dims, population 16).

Writes bench.json, bench.md and throughput.png into --out.  Speed is shown
here, never asserted in tests.
"""

from __future__ import annotations

import argparse
import sys

from edaq_jax import _moved_names
from edaq_jax.cli.bench_tool import markdown_table, run_bench, write_outputs


def _sizes(text: str) -> tuple[int, ...]:
    """argparse type: a comma list of integers >= 1."""
    try:
        values = tuple(int(t) for t in text.split(","))
    except ValueError:
        values = ()
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: must be a comma list of integers >= 1")
    return values


def _repeats(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: must be an integer >= 1")
    return value


PROG = "edaq_jax.bench"


def build_parser() -> argparse.ArgumentParser:
    from edaq_jax._version import __version__
    from edaq_jax.cli.common import OneLineParser

    parser = OneLineParser(
        prog=PROG,
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="exit status: 0 done; 2 bad input or --out in use by another run (one line "
        "on stderr, checked before any measurement); 1 a file could not be written (one "
        "line naming the path and the cause); 130 interrupted (SIGINT): nothing written.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("--quick", action="store_true", help="small sizes, under a minute")
    parser.add_argument("--out", default="bench_out", help="output directory")
    parser.add_argument(
        "--repeats", type=_repeats, default=None, help="timed repeats per measurement"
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
    return parser


def main(argv: list[str] | None = None) -> int:
    from edaq_jax.cli.common import os_error_line, os_error_of
    from edaq_jax.io.config import ConfigError
    from edaq_jax.io.rundir import check_out_path, check_unlocked, lock_out_dir

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        # Before any measurement (they take minutes): a folder that can be written
        # and that no other run holds.
        out = check_out_path(args.out, "out")
        check_unlocked(out, "out")
    except ValueError as exc:
        parser.error(str(exc))
    try:
        out.mkdir(parents=True, exist_ok=True)
        with lock_out_dir(out):
            result = run_bench(
                quick=args.quick,
                repeats=args.repeats,
                populations=args.populations,
                sweep_sizes=args.sweep_sizes,
            )
            write_outputs(result, str(out))
    except ConfigError as exc:
        parser.error(str(exc))
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; nothing written to {out}", file=sys.stderr)
        return 130
    except Exception as exc:
        err = os_error_of(exc)
        if err is None:
            raise
        print(f"{PROG}: error: {os_error_line(err, None)}", file=sys.stderr)
        return 1
    print(markdown_table(result))
    return 0


# The measurements moved to edaq_jax.cli.bench_tool (issue 17).
__getattr__ = _moved_names(__name__, "edaq_jax.cli.bench_tool")

if __name__ == "__main__":
    raise SystemExit(main())
