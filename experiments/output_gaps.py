"""The longest silence of a command: ``python experiments/output_gaps.py --command "make run"``.

Runs the command under a pseudo-terminal (so its progress bars and ticking
phase lines behave as on a user's terminal, where they show only on a tty),
notes the time of every write it makes to stdout or stderr, a redrawn bar
(``\\r``) counting as one, and reports the longest stretch without any: the
gap, where in the run it began and the last text before it.  This is how
issue 30's "a warm ``make run`` never goes more than 10 s without printing a
line or moving a bar" is measured (docs/performance.md, "The longest
silence").  Exit status: the command's own, or 1 with ``--limit S`` when a gap
exceeds S seconds (2: bad input).
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import pty
import re
import select
import shlex
import struct
import subprocess
import sys
import termios
import time

import _cli

from edaq_jax.io.export import write_text_atomic

# The terminal's escape sequences (tqdm's cursor moves), left out of the text shown.
_ESCAPES = re.compile(rb"\x1b\[[0-9;?]*[A-Za-z]")


def measure(argv: list[str], cwd: str | None = None) -> dict:
    """Run ``argv`` on a pseudo-terminal; the times of its writes and its longest gap."""
    master, slave = pty.openpty()
    # A terminal's size (rows, columns): a new pseudo-terminal has 0 x 0, and tqdm
    # draws nothing at all into 0 columns.
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    start = time.monotonic()
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=slave, stderr=slave, cwd=cwd)
    os.close(slave)
    events: list[tuple[float, bytes]] = []
    while True:
        ready, _, _ = select.select([master], [], [], 0.5)
        if not ready:
            if proc.poll() is not None:
                break
            continue
        try:
            data = os.read(master, 65536)
        except OSError:  # the slave side closed: the command ended
            break
        if not data:
            break
        events.append((time.monotonic() - start, data))
    status = proc.wait()
    os.close(master)
    end = time.monotonic() - start
    times = [0.0] + [t for t, _ in events] + [end]
    gaps = [(b - a, a) for a, b in zip(times[:-1], times[1:], strict=True)]
    longest, at = max(gaps) if gaps else (0.0, 0.0)

    def text_before(when: float) -> str:
        before = b"".join(d for t, d in events if t <= when)[-400:]
        text = _ESCAPES.sub(b"", before).decode("utf-8", "replace")
        lines = [line.strip() for line in re.split(r"[\r\n]+", text) if line.strip()]
        return lines[-1] if lines else ""

    return {
        "command": shlex.join(argv),
        "exit_status": status,
        "wall_s": end,
        "writes": len(events),
        "longest_gap_s": longest,
        "gap_starts_at_s": at,
        "text_before_gap": text_before(at),
        # The five longest, each with where it began and the text before it.
        "longest_gaps": [
            {"gap_s": g, "starts_at_s": a, "text_before": text_before(a)}
            for g, a in sorted(gaps, reverse=True)[:5]
        ],
    }


def _positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"{text!r}; allowed: seconds > 0")
    return value


def markdown(result: dict, limit: float | None) -> str:
    verdict = ""
    if limit is not None:
        verdict = f" ({'within' if result['longest_gap_s'] <= limit else 'over'} {limit:g} s)"
    return (
        f"`{result['command']}`: exit {result['exit_status']}, {result['wall_s']:.1f} s wall, "
        f"{result['writes']} writes; longest silence **{result['longest_gap_s']:.1f} s**"
        f"{verdict}, from {result['gap_starts_at_s']:.1f} s, after "
        f'"{result["text_before_gap"]}"'
    )


def main(argv: list[str] | None = None) -> int:
    p = _cli.Parser(
        prog="experiments/output_gaps.py",
        description=__doc__.split("\n\n", 1)[1],
    )
    _cli.add_version(p)
    _cli.add_quiet(p)
    p.add_argument("--command", required=True, help="the command line to run (one string)")
    p.add_argument(
        "--limit",
        type=_positive_seconds,
        default=None,
        help="exit 1 when the longest silence is over this many seconds",
    )
    p.add_argument(
        "--out",
        metavar="DIR",
        default=None,
        help="also write output_gaps.json and output_gaps.md here (default: nothing written)",
    )
    args = p.parse_args(argv)
    out = _cli.check_out(p, args.out)
    words = shlex.split(args.command)
    if not words:
        p.error(f"command: {args.command!r}; allowed: a non-empty command line")
    result = measure(words)
    text = markdown(result, args.limit)
    if out is not None:
        _cli.write_out(out, "output_gaps", text + "\n", [])
        write_text_atomic(out / "output_gaps.json", json.dumps(result, indent=2) + "\n")
    print(text)
    if result["exit_status"] != 0:
        return result["exit_status"]
    return 1 if args.limit is not None and result["longest_gap_s"] > args.limit else 0


if __name__ == "__main__":
    sys.exit(main())
