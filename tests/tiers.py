"""The fast tier of the test suite (``make test``) and its record of test times.

The fast tier is chosen from the full run recorded in tests/durations.tsv (each test
function's seconds, all its parameters, setup to teardown): the cheapest function of
each file, so that every file is still exercised by make test, then the other
functions from the cheapest up while their recorded seconds add up to no more than
FAST_BUDGET_S; every function left over is ``long``.  A test written after the
record is in the fast tier until the record is made again (``make test-times``);
``@pytest.mark.long`` marks one by hand.  The budget is worker seconds of the
record (two workers share them, less evenly than half each, since a file runs
whole on one worker), chosen so that ``make test`` on a clean clone, its install
included, stays under eight minutes here (docs/performance.md, "The test tiers").

``python tests/tiers.py FULL [FAST ...]`` writes tests/durations.tsv from
``EDAQ_TEST_TIMES`` files (``make test-times`` runs the whole suite and does it with
its own record alone).  FULL is a whole suite's record; each FAST, a fast tier's
own, raises a function's time to its own where that is at least ``CHARGE_S``
larger: a fast tier's first test of a file pays the compiles and fixtures that a
full run charges to the long test that builds them first (measured: 0.1 s in the
full run, 340 s in the fast tier, for a float64 Jacobian's first user).  A smaller
difference is the load of the machine, not a charge, and is left out, so that a
loaded fast run does not push its cheap unit tests out of the tier.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

DURATIONS_FILE = Path(__file__).with_name("durations.tsv")
FAST_BUDGET_S = 350.0
# A fast tier's record raises a function's time only by at least this much (above).
CHARGE_S = 20.0


def function_of(nodeid: str) -> str:
    """``tests/test_x.py::test_y[param]`` -> ``tests/test_x.py::test_y``."""
    return nodeid.split("[", 1)[0]


def read_durations(path: Path) -> dict[str, float]:
    """``file::function`` -> recorded seconds (empty when the record is missing)."""
    if not path.exists():
        return {}
    times = {}
    for line in path.read_text().splitlines():
        if line and not line.startswith("#"):
            name, seconds = line.split("\t")
            times[name] = float(seconds)
    return times


def long_tests(times: dict[str, float], budget: float = FAST_BUDGET_S) -> set[str]:
    """The functions left out of the fast tier: each file's cheapest stays, then the
    others from the cheapest up while the kept seconds total at most ``budget``."""
    by_file: dict[str, list[tuple[float, str]]] = {}
    for name, seconds in times.items():
        by_file.setdefault(name.split("::", 1)[0], []).append((seconds, name))
    cheapest = {min(entries)[1] for entries in by_file.values()}
    kept = sum(times[name] for name in cheapest)
    long = set()
    for seconds, name in sorted((s, n) for n, s in times.items() if n not in cheapest):
        if kept + seconds <= budget:
            kept += seconds
        else:
            long.add(name)
    return long


def aggregate_times(lines: list[str]) -> dict[str, float]:
    """Per-function seconds from ``EDAQ_TEST_TIMES`` lines (nodeid, phase, seconds)."""
    totals: dict[str, float] = {}
    for line in lines:
        parts = line.rstrip("\n").split("\t")
        if len(parts) == 3:
            name = function_of(parts[0])
            totals[name] = totals.get(name, 0.0) + float(parts[2])
    return totals


def merge_times(
    full: dict[str, float], fast: list[dict[str, float]], charge: float = CHARGE_S
) -> dict[str, float]:
    """A whole suite's times, each raised to a fast tier's where that is at least
    ``charge`` seconds larger (a compile or fixture the full run charged elsewhere);
    a function only a fast record has takes its time from there."""
    times = dict(full)
    for record in fast:
        for name, seconds in record.items():
            if name not in times or seconds >= times[name] + charge:
                times[name] = seconds
    return times


def write_durations(times: dict[str, float], path: Path, note: str) -> None:
    """tests/durations.tsv: a header saying where the times come from, then one
    ``file::function<TAB>seconds`` line per function, sorted by name."""
    lines = [f"# {note}", "# file::function<TAB>seconds (setup + call + teardown, all parameters)"]
    lines += [f"{name}\t{seconds:.1f}" for name, seconds in sorted(times.items())]
    path.write_text("\n".join(lines) + "\n")


def main(argv: list[str]) -> int:
    if not argv:
        print(
            "usage: python tests/tiers.py FULL [FAST ...] (EDAQ_TEST_TIMES files: a whole "
            "suite's, then fast tiers' that raise a function's time by at least "
            f"{CHARGE_S:g} s)",
            file=sys.stderr,
        )
        return 2
    records = [aggregate_times(Path(path).read_text().splitlines()) for path in argv]
    times = merge_times(records[0], records[1:])
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    note = f"{len(times)} test functions; recorded with load average {load} at the end"
    write_durations(times, DURATIONS_FILE, note)
    long = long_tests(times)
    kept = sum(s for n, s in times.items() if n not in long)
    print(
        f"{DURATIONS_FILE}: {len(long)} of {len(times)} functions long; the fast tier "
        f"recorded {kept:.0f} s ({kept / 2:.0f} s over two workers)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
