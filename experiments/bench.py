"""Full-size benchmark: ``python experiments/bench.py [--out DIR]``.

Populations up to 65,536 in float32 and float64, sweeps of 1,000 and 10,000
paper-size runs.  ``run_bench_small`` is the importable small version the
tests call.  The numbers go into docs/performance.md.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from edaq_jax import bench
from edaq_jax.cli import bench_tool


def run_bench_small(out_dir: str, progress: bool = False) -> dict:
    """Every measurement at tiny sizes (seconds, not minutes): for tests."""
    result = bench_tool.run_bench(
        quick=True,
        repeats=1,
        populations=(16, 64),
        sweep_sizes=(4,),
        grad_populations=(16,),
        progress=progress,
        search_lanes=4,
        search_strategies=("umda",),
    )
    bench_tool.write_outputs(result, out_dir)
    return result


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m edaq_jax.bench`` at full size, into bench_out/full unless --out is given."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--out" not in argv:
        argv += ["--out", "bench_out/full"]
    return bench.main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
