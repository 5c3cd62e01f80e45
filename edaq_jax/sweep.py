"""Command line: ``python -m edaq_jax.sweep``, many runs over seeds x hyperparameters.

Thin by design: it parses the flags and calls ``edaq_jax.cli.sweep_tool``
(``prepare`` validates everything and writes nothing, ``run_sweep`` runs it
with ``edaq_jax.search.sweeps`` chunk by chunk, a checkpoint after each, and
``edaq_jax.cli.sweep_outputs.write_outputs`` writes sweep.csv, history.npz,
summary.json, convergence.png and heatmap.png into ``--out``).
docs/sweeps.md describes the files; ``--help`` the flags.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from edaq_jax.cli import sweep_tool
from edaq_jax.cli.common import OneLineParser, run_command
from edaq_jax.cli.sweep_outputs import format_summary, summary, write_outputs
from edaq_jax.cli.sweep_processes import HEARTBEAT_TIMEOUT_S, INIT_TIMEOUT_S
from edaq_jax.cli.sweep_spec import (
    CONFIG_KEYS,
    HYPERPARAMETERS,
    STRATEGIES,
    SweepInputError,
    SweepSpec,
    build_groups,
    paper_problem,
    resolve_request,
    resolve_spec,
)
from edaq_jax.cli.sweep_tool import prepare, run_sweep

__all__ = [
    "CONFIG_KEYS",
    "SweepInputError",
    "SweepSpec",
    "build_groups",
    "build_parser",
    "format_summary",
    "main",
    "paper_problem",
    "prepare",
    "resolve_request",
    "resolve_spec",
    "run_sweep",
    "summary",
    "write_outputs",
]

PROG = "edaq_jax.sweep"

EPILOG = """\
grid: every hyperparameter flag takes a comma list; the runs of a strategy are
the Cartesian product of the lists of the hyperparameters it has, each with
every seed. A hyperparameter a strategy lacks (umda has no gamma) does not
multiply its runs; its column is empty in sweep.csv. --population-size,
--num-elites and --num-levels take lists too: each combination is a group,
one compiled program (a strategy without elites or levels ignores them).
seeds: a count (32: seeds 0..31), a range (10:20: seeds 10..19) or a list (1,5,9).

config file (--config FILE, TOML or JSON): keys are the flag names with
underscores; hyperparameter lists at the top level or in a [grid] table, e.g.
  strategies = ["edaq", "umda"]
  seeds = 32
  [grid]
  alpha = [0.05, 0.1, 0.2]
flags on the command line win.

outputs in --out (default sweeps/<UTC timestamp>/): plan.json (the resolved sweep),
checkpoints/ (one .npz per finished chunk), then history.npz, summary.json,
sweep.csv, then the figures convergence.png and heatmap.png (a figure that
cannot be drawn is reported and skipped). --resume DIR continues a
killed sweep from its checkpoints with identical results. Bad input: one line
on stderr, exit status 2, nothing written.

many processes: start the same command in every process with --coordinator
HOST:PORT --num-processes N --process-id I (or --distributed under srun/mpirun);
each computes its share into --out/parts/, process 0 merges into the files above.
If a process died, rerun all with --resume DIR and the same process options
(only missing parts run), or finish it in one process with --resume DIR alone.
"""


def build_parser() -> argparse.ArgumentParser:
    """The parser; flags not given stay out of the namespace (so --config can fill them)."""
    p = OneLineParser(
        prog=PROG,
        description="Hyperparameter sweeps of EDA_Q and its baselines on the paper's biped "
        "gait problem: many seeds and values in one compiled call per group.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        argument_default=argparse.SUPPRESS,
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    p.add_argument(
        "--strategies",
        help=f"comma list of {', '.join(STRATEGIES)}, or edaq:<variant> for an EDA_Q reading "
        "(docs/edaq.md; edaq alone runs the default reading, pooled, as the run and the API "
        "do; edaq:literal is the paper preset's; default edaq)",
    )
    p.add_argument("--seeds", help="count, range a:b, or list (default 32)")
    for name in HYPERPARAMETERS:
        p.add_argument("--" + name.replace("_", "-"), dest=name, metavar="VALUES")
    p.add_argument("--population-size", dest="population_size", metavar="N[,N...]")
    p.add_argument("--num-elites", dest="num_elites", metavar="NB[,NB...]")
    p.add_argument("--num-levels", dest="num_levels", metavar="ND[,ND...]")
    p.add_argument("--generations", metavar="G", help="generations per run (default 100)")
    p.add_argument("--config", metavar="FILE", help="TOML or JSON file of the same keys")
    p.add_argument("--out", metavar="DIR", help="output folder (default sweeps/<UTC timestamp>/)")
    p.add_argument("--chunk-size", dest="chunk_size", metavar="RUNS", help="runs per call")
    p.add_argument("--batch-size", dest="batch_size", metavar="LANES", help="runs vmapped per step")
    p.add_argument("--max-memory-gb", dest="max_memory_gb", metavar="GB")
    p.add_argument("--heatmap", metavar="A,B", help="two hyperparameters for heatmap.png")
    p.add_argument("--resume", metavar="DIR", help="continue the sweep in DIR")
    p.add_argument("--overwrite", action="store_true", help="replace a sweep in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    many = p.add_argument_group(
        "many processes (jax.distributed; docs/sweeps.md)",
        "each process runs its share of every group into --out/parts/, a folder all of "
        "them can write; process 0 merges after a barrier",
    )
    many.add_argument("--coordinator", metavar="HOST:PORT", help="address of process 0")
    many.add_argument("--num-processes", dest="num_processes", metavar="N")
    many.add_argument("--process-id", dest="process_id", metavar="I", help="this process, 0..N-1")
    many.add_argument(
        "--distributed",
        action="store_true",
        help="detect what is not given from the cluster launcher (SLURM, Open MPI)",
    )
    many.add_argument(
        "--init-timeout",
        dest="init_timeout",
        metavar="S",
        help=f"seconds to wait for all processes to connect (default {INIT_TIMEOUT_S})",
    )
    many.add_argument(
        "--heartbeat-timeout",
        dest="heartbeat_timeout",
        metavar="S",
        help=f"seconds of silence after which a process counts as dead "
        f"(default {HEARTBEAT_TIMEOUT_S})",
    )
    p.add_argument(
        "--no-compile-cache",
        action="store_true",
        help="do not use JAX's persistent compilation cache (also: EDAQ_JAX_COMPILE_CACHE=off)",
    )
    return p


def _version() -> str:
    from edaq_jax._version import __version__

    return __version__


def main(argv: Sequence[str] | None = None) -> int:
    return sweep_tool.main(build_parser(), argv)


if __name__ == "__main__":
    run_command(main, PROG)
