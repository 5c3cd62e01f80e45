"""The fast tier of the test suite (``make test``) and its record of test times.

A test is ``long`` when its function (all its parameters, setup to teardown) took at
least LONG_SECONDS in the full run recorded in tests/durations.tsv, except the
cheapest function of each file, which stays, so that every file is still exercised
by make test.  A test written after the record is in the fast tier until the record
is made again (``make test-times``); ``@pytest.mark.long`` marks one by hand.  The
record is of this 2-core machine under load (its header says); the threshold was
chosen so that the fast tier's recorded time, spread over two workers, is under
eight minutes (docs/performance.md, "The test tiers").

``python tests/tiers.py TIMES`` writes tests/durations.tsv from an ``EDAQ_TEST_TIMES``
file of a full run (``make test-times`` runs the suite and does it).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

DURATIONS_FILE = Path(__file__).with_name("durations.tsv")
LONG_SECONDS = 10.0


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


def long_tests(times: dict[str, float], threshold: float = LONG_SECONDS) -> set[str]:
    """The functions at or above ``threshold`` seconds, less each file's cheapest."""
    by_file: dict[str, list[tuple[float, str]]] = {}
    for name, seconds in times.items():
        by_file.setdefault(name.split("::", 1)[0], []).append((seconds, name))
    long = set()
    for entries in by_file.values():
        cheapest = min(entries)[1]
        long |= {name for seconds, name in entries if seconds >= threshold and name != cheapest}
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


def write_durations(times: dict[str, float], path: Path, note: str) -> None:
    """tests/durations.tsv: a header saying where the times come from, then one
    ``file::function<TAB>seconds`` line per function, sorted by name."""
    lines = [f"# {note}", "# file::function<TAB>seconds (setup + call + teardown, all parameters)"]
    lines += [f"{name}\t{seconds:.1f}" for name, seconds in sorted(times.items())]
    path.write_text("\n".join(lines) + "\n")


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python tests/tiers.py TIMES (an EDAQ_TEST_TIMES file)", file=sys.stderr)
        return 2
    times = aggregate_times(Path(argv[0]).read_text().splitlines())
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
