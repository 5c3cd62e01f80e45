"""Every documented command's arguments parse: the fast tier's check of the docs.

tests/test_docs_commands.py runs each command of README.md and docs/*.md at
small size, which takes most of an hour and so is left to `make test-all`.
This checks, in seconds, what most often breaks a documented command: its
flags and values against the program's argparse parser (a choice that no
longer exists, a renamed flag, a placeholder left in a command: stop 38's CI
failed on ``--strategy S``).  Each command runs in one runner process
(tests/doc_runner.py) with ``parse_only``: argparse's own checks and the
project's validators run, then the command stops before any work.  A
program's checks made after parsing (files it reads, combinations of
flags) are test_docs_commands.py's.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from test_docs_commands import OWN_PROCESS, REPO, RUNNER, _argv, _items, case_args


def _requests(root) -> list[tuple[str, dict]]:
    """(source, runner request) for each documented command and config file, as written."""
    requests = []
    for n, item in enumerate(_items()):
        work = f"case{n:03d}"
        program, args = case_args(item, root, work)
        if program is None or program in OWN_PROCESS:
            continue  # not run (its reason is test_docs_commands.py's) or not argparse
        out, err = (str(root / f"{work}.{name}") for name in ("stdout", "stderr"))
        argv = _argv(program, args)[1:]
        if argv[0] != "-m":  # a script of experiments/, as the docs name it from the checkout
            argv[0] = str(REPO / argv[0])
        request = {"argv": argv, "cwd": str(root), "stdout": out, "stderr": err}
        requests.append((f"{item.source}: {item.text}", {**request, "parse_only": True}))
    return requests


def test_every_documented_command_parses(tmp_path):
    requests = _requests(tmp_path)
    assert len(requests) > 50  # the docs show about a hundred; none found is a broken extractor
    runner = subprocess.run(
        [sys.executable, str(RUNNER)],
        input="".join(json.dumps(r) + "\n" for _, r in requests),
        cwd=tmp_path,
        env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin", "MPLBACKEND": "Agg"},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert runner.returncode == 0, runner.stderr[-3000:]
    replies = [json.loads(line)["rc"] for line in runner.stdout.splitlines()]
    assert len(replies) == len(requests), runner.stderr[-3000:]
    failures = [
        f"{source}\n  {Path(request['stderr']).read_text().strip()[-500:]}"
        for (source, request), rc in zip(requests, replies, strict=True)
        if rc != 0
    ]
    assert not failures, "\n".join(failures)
