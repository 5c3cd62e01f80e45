"""Command line: ``python -m edaq_jax.run`` (interim: evaluates the paper preset)."""

from __future__ import annotations

import edaq_jax as e


def main() -> int:
    problem = e.GaitProblem.paper()
    mid = (problem.lower + problem.upper) / 2
    print(f"paper preset, mid-range key poses: cost = {float(problem.cost(mid)):.6g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
