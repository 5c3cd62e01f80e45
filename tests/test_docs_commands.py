"""Every command and config file shown in README.md and docs/*.md runs, at small size.

Extractive, so a command added to the docs is picked up without editing this
file: commands are read from the fenced blocks without a language (or
``sh``/``bash``/``console``) and from inline code that starts with a command
word (``python``, ``make``, ``edaq-run``, ...); config files are the fenced
``toml`` and ``json`` blocks, classified by their keys. Each command is
normalised (``.venv/bin/python`` -> this interpreter, ``make T`` -> the
Makefile's recipe, ``edaq-run`` -> its entry point) and run as written with
small-size flags appended (argparse: the last value wins), in a scratch copy
of docs/ and experiments/ (so ``--update-docs`` and relative ``--out`` paths
write there, never into the checkout). A command no rule covers fails
``test_every_doc_command_has_a_rule``, naming it.

Not run, with the reason: environment setup (``python -m venv``, ``pip
install``), the test suite itself (``make test``, ``python -m pytest``),
``make clean`` and ``jupyter lab``. Python code blocks are API examples, not commands (the
notebooks and the unit tests run the API).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import re
import select
import shlex
import shutil
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
DOC_FILES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]

# Flags appended to each program so a documented command runs in seconds.
# argparse keeps the last value of a flag, so these override the command's own.
SMALL = {
    # Population 80 keeps every preset's num_elites (walking: 64) valid without
    # naming --num-elites (which a strategy without elites would refuse).
    "edaq_jax.run": [
        *("--generations", "2", "--checkpoint-every", "2", "--population-size", "80", "--quiet"),
    ],
    "edaq_jax.sweep": ["--seeds", "2", "--generations", "2", "--quiet"],
    # --quick: `edaq-bench` is then `make bench`'s run; the full-size path runs
    # as experiments/bench.py's case below.
    "edaq_jax.bench": [
        *("--quick", "--populations", "16", "--sweep-sizes", "4", "--repeats", "1"),
        *("--search-lanes", "4", "--search-strategies", "umda"),
    ],
    "experiments/bench.py": [
        *("--populations", "16", "--sweep-sizes", "4", "--repeats", "1"),
        *("--search-lanes", "4", "--search-strategies", "umda"),
    ],
    "experiments/sensitivity.py": [
        *("--seeds", "2", "--alpha", "0.1", "--gamma", "0.1", "--weights", "0.5:0.5"),
        *("--generations", "2", "--chunk-size", "2"),
    ],
    "experiments/compare_strategies.py": ["--seeds", "2", "--generations", "2"],
    "experiments/paper_experiment.py": ["--seeds", "2", "--generations", "2"],
    "experiments/refine_check.py": [
        *("--num-seeds", "2", "--num-generations", "2", "--refine-steps", "2"),
    ],
    "experiments/cost_layouts.py": ["--population", "16", "--repeats", "1"],
    "experiments/cost_breakdown.py": [
        *("--population", "8", "--repeats", "1", "--profile-calls", "1", "--parts", "sincos"),
    ],
    "experiments/search_overhead.py": [
        *("--lanes", "8", "--repeats", "1", "--generations", "1", "--strategies", "umda"),
    ],
    "experiments/cmaes_boundary.py": ["--populations", "8", "--generations", "2", "--seeds", "2"],
    # The smallest of the protocol's budgets: B2 and B3 are fixed sizes (up to
    # 4096 x 50 and 64 x 3200 per cell), not shrinkable by a flag; a split
    # shared by two budgets, B3's choice among its splits and the Holm
    # correction over budgets are tests/test_peer_comparison.py's, at tiny budgets.
    "experiments/peer_comparison.py": [
        *("--seeds", "2", "--problems", "chain-shift", "--strategies", "cmaes,edaq_chain"),
        *("--budgets", "B1"),
    ],
    # Its smallest size: the paper budget (16 x 100), one seed, one reading.
    "experiments/edaq_diagnosis.py": [
        *("--budgets", "paper", "--seeds", "1", "--variants", "literal"),
    ],
    # A tiny run is made in DIR first (test_doc_command_runs); one step, no extras.
    "edaq_jax.replay": ["--steps", "1", "--no-robustness", "--no-render", "--overwrite"],
    "experiments/walk_check.py": [
        *("--seeds", "1", "--generations", "2", "--population-size", "80"),
        *("--refine-steps", "2", "--polish-iterations", "3", "--steps", "1", "--no-robustness"),
    ],
    # A tiny run is made in DIR first, as for the replay; one torso limit and
    # 3 SLSQP iterations (each iteration is a dense-grid pass with its Jacobian).
    "experiments/feasible_depth.py": ["--limits", "0.35", "--max-iterations", "3"],
    # One searched step length and one beyond the legs' reach (not searched), the
    # walk_check sizes, 3-step replays and one push; --overwrite, since the docs
    # show the command with and without --update-docs on one --out; --quiet, so
    # the measured command (with it) and the plain one are one case.
    "experiments/gait_library.py": [
        *("--step-lengths", "0.15,0.4", "--generations", "2", "--population-size", "80"),
        *("--refine-steps", "2", "--polish-iterations", "3", "--steps", "3", "--pushes", "0.5"),
        *("--overwrite", "--quiet"),
    ],
    # One strategy, two arms (paper and dense cost), the tiny size of tests/test_dense_search.py.
    "experiments/dense_search.py": [
        *("--seeds", "2", "--population-size", "8", "--generations", "2"),
        *("--strategies", "cmaes", "--arms", "paper-ff,dense-ff"),
    ],
    # It runs the command it is given: here a trivial one (the docs' is `make run`).
    "experiments/output_gaps.py": ["--command", f"{sys.executable} -c pass"],
    "experiments/edaq_readings.py": [
        *("--seeds", "2", "--budgets", "paper", "--problems", "separable-sphere"),
        *("--strategies", "literal"),
    ],
}
# A flag the small sizes shrink only when the command uses it.
SMALL_IF_PRESENT = {"--refine-steps": "2", "--polish-iterations": "3"}
SKIPPED = {
    "venv": "creates the environment the suite runs in",
    "pip": "installs the project (the suite runs on the installed package)",
    "pytest": "the test suite itself",
    "make test": "the test suite itself",
    "make test-all": "the whole test suite itself",
    "make test-times": "the whole test suite itself, timed",
    "make clean": "deletes caches and build artefacts in the checkout",
    "jupyter": "starts an interactive server (tests/test_notebooks.py runs the notebooks)",
    "cluster": "a cluster's coordinator address or shared folder "
    "(tests/test_sweep_processes.py starts real processes on localhost)",
    "srun": "needs a SLURM cluster (tests/test_sweep_processes.py starts real processes)",
    "taskset": "pins processes of a multi-process measurement to cores "
    "(tests/test_sweep_processes.py starts real processes)",
}
COMMAND_WORD = re.compile(
    r"^(?:time\s+)?(?:[A-Z_]+=\S+\s+)*"
    r"(?:python[\d.]*|\.venv/bin/\w+|make|edaq-[a-z]+)(?:\s|$)"
)
FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```", re.S | re.M)
# Inline code may wrap onto the next line (not across a blank line).
INLINE = re.compile(r"(?<!`)`((?:[^`\n]|\n(?!\s*\n))+)`(?!`)")
PLACEHOLDER = "DIR"  # docs write --out DIR for "a folder of your choice"
# Programs whose commands each run in a process of their own; every other program's
# commands run one after another in a runner process of that program (tests/doc_runner.py).
OWN_PROCESS = ("ruff", "python -c")
RUNNER = Path(__file__).resolve().with_name("doc_runner.py")
# Programs that run another program's pipeline share its runner: walk_check.py runs
# the walking preset's `edaq_jax.run` in process (so `make run` and the first
# walk_check case compiled the same programs side by side on the two workers).
SHARES_RUNNER = {"experiments/walk_check.py": "edaq_jax.run"}


def _runner_of(program: str) -> str:
    return SHARES_RUNNER.get(program, program)


# The subprocesses' XLA flags (test_doc_command_runs' scratch fixture).
XLA_FLAGS = "--xla_backend_optimization_level=0"


@dataclasses.dataclass(frozen=True)
class DocItem:
    """A command line or a config file found in a doc."""

    source: str  # "docs/sweeps.md:212"
    kind: str  # "command" or "config"
    text: str
    lang: str = ""


def _line(text: str, pos: int) -> int:
    return text.count("\n", 0, pos) + 1


def extract(path: Path) -> list[DocItem]:
    """Commands and config files shown in one markdown file, in order."""
    text = path.read_text()
    rel = path.relative_to(REPO).as_posix()
    items = []
    fenced_spans = []
    for m in FENCE.finditer(text):
        fenced_spans.append(m.span())
        lang, body = m.group(1).lower(), m.group(2)
        where = f"{rel}:{_line(text, m.start())}"
        if lang in ("", "sh", "bash", "console", "shell"):
            for line in body.replace("\\\n", " ").splitlines():
                line = line.strip().removeprefix("$ ")
                if not line or line.startswith("#"):
                    continue
                items += [DocItem(where, "command", part.strip()) for part in line.split("&&")]
        elif lang in ("toml", "json"):
            items.append(DocItem(where, "config", body, lang))
    for m in INLINE.finditer(text):
        if any(a <= m.start() < b for a, b in fenced_spans):
            continue
        code = " ".join(m.group(1).split())
        if COMMAND_WORD.match(code):
            items.append(DocItem(f"{rel}:{_line(text, m.start())}", "command", code))
    return items


def _makefile_recipe(target: str) -> list[str]:
    """The recipe lines of a Makefile target."""
    lines = (REPO / "Makefile").read_text().splitlines()
    out, inside = [], False
    for line in lines:
        if re.match(rf"^{re.escape(target)}\s*:", line):
            inside = True
            continue
        if inside:
            if line.startswith("\t"):
                out.append(line.strip())
            elif line.strip():
                break
    return out


def _console_scripts() -> dict[str, str]:
    data = tomllib.loads((REPO / "pyproject.toml").read_text())
    return {name: target.split(":")[0] for name, target in data["project"]["scripts"].items()}


@dataclasses.dataclass(frozen=True)
class Invocation:
    """A normalised command: program key and arguments (None: skipped, with reason)."""

    program: str | None
    args: tuple[str, ...] = ()
    skip: str | None = None


def normalise(command: str) -> Invocation:
    """The program and arguments a doc command runs (raises ValueError if no rule fits)."""
    words = shlex.split(command)
    while words and (words[0] == "time" or re.match(r"^[A-Z_]+=", words[0])):
        words = words[1:]  # `time` and environment settings change no output
    if not words:
        raise ValueError(f"{command!r}: empty")
    head, rest = words[0], words[1:]
    if head == "make":
        target = rest[0] if rest else "run"
        if f"make {target}" in SKIPPED:
            return Invocation(None, skip=SKIPPED[f"make {target}"])
        variables = dict(w.split("=", 1) for w in rest[1:] if "=" in w)
        recipe = [r for r in _makefile_recipe(target) if "$(VPY)" in r or "ruff" in r]
        if not recipe:
            raise ValueError(f"{command!r}: Makefile target {target!r} runs no known program")
        line = recipe[-1].replace("$(VPY)", "python").replace("$(VENV)/bin/", "")
        line = line.replace("$(LINT_PATHS)", "edaq_jax tests experiments")
        line = re.sub(r"\$\((\w+)\)", lambda v: variables.get(v.group(1), ""), line)
        return normalise(line)
    head = head.removeprefix(".venv/bin/")
    if head in _console_scripts():
        return Invocation(_console_scripts()[head], tuple(rest))
    if head in ("jupyter", "srun", "taskset"):
        return Invocation(None, skip=SKIPPED[head])
    if "HOST:PORT" in rest or any(w.startswith("/shared/") for w in rest):
        return Invocation(None, skip=SKIPPED["cluster"])
    if head == "pip":
        return Invocation(None, skip=SKIPPED["pip"])
    if head == "ruff":
        return Invocation("ruff", tuple(rest))
    if re.fullmatch(r"python[\d.]*", head):
        if rest[:2] == ["-m", "venv"]:
            return Invocation(None, skip=SKIPPED["venv"])
        if rest[:2] == ["-m", "pytest"]:
            return Invocation(None, skip=SKIPPED["pytest"])
        if rest[:1] == ["-c"] and len(rest) >= 2:
            return Invocation("python -c", tuple(rest))  # a one-liner of the API, as written
        if len(rest) >= 2 and rest[0] == "-m" and rest[1] in SMALL:
            return Invocation(rest[1], tuple(rest[2:]))
        if rest and rest[0] in SMALL:
            return Invocation(rest[0], tuple(rest[1:]))
    raise ValueError(f"{command!r}: no rule runs it; add one to tests/test_docs_commands.py")


def classify_config(item: DocItem) -> tuple[str, str]:
    """(program, flag) that reads a documented config file, from its keys."""
    data = tomllib.loads(item.text) if item.lang == "toml" else json.loads(item.text)
    from edaq_jax import sweep
    from edaq_jax.io import run_settings

    keys = set(data)
    if keys <= set(sweep.CONFIG_KEYS):
        return "edaq_jax.sweep", "--config"
    if keys & {"model", "gait", "weights"}:
        return "edaq_jax.run", "--model"
    if keys <= set(run_settings.CONFIG_KEYS):
        return "edaq_jax.run", "--config"
    raise ValueError(f"{item.source}: config with keys {sorted(keys)} matches no program")


def _items() -> list[DocItem]:
    return [item for path in DOC_FILES for item in extract(path)]


def _canonical(args: list[str]) -> tuple:
    """What a small-size command line runs, as argparse reads it: the positional
    words in order and each flag's last value (so ``--seeds 30 ... --seeds 1`` and
    ``--seeds 10 ... --seeds 1`` are one run), without ``--out`` (where a command
    writes changes nothing about what it runs).  A flag followed by a word that is
    not a flag is read as taking it as its value; a switch read so keeps the word
    in the key, so two lines are only ever merged when they run the same.  (A merged
    line's own values of the flags the small sizes override are not parsed.)"""
    flags: dict[str, str | None] = {}
    words = []
    i = 0
    while i < len(args):
        word = args[i]
        if word.startswith("--") and "=" in word:
            name, value = word.split("=", 1)
            flags[name] = value
        elif word.startswith("--") and i + 1 < len(args) and not args[i + 1].startswith("-"):
            flags[word] = args[i + 1]
            i += 1
        elif word.startswith("--"):
            flags[word] = None
        else:
            words.append(word)
        i += 1
    flags.pop("--out", None)
    return tuple(words), tuple(sorted(flags.items()))


def _cases() -> list:
    """One pytest param per distinct small-size run (first source shown)."""
    seen: dict[tuple, list[str]] = {}
    params = []
    for item in _items():
        if item.kind == "config":
            key = ("config", item.text)
        else:
            try:
                inv = normalise(item.text)
            except ValueError:
                continue  # reported by test_every_doc_command_has_a_rule
            if inv.program is None:
                params.append(
                    pytest.param(
                        item,
                        id=f"{item.source} {item.text}",
                        marks=pytest.mark.skip(reason=inv.skip),
                    )
                )
                continue
            key = (inv.program, _canonical(_small(inv.program, list(inv.args))))
        if key in seen:
            seen[key].append(item.source)
            continue
        seen[key] = [item.source]
        case_id = f"{item.source} {item.text[:60]}"
        # The cases of one program are a work unit of their own under `make test`'s
        # --dist loadgroup (tests/conftest.py groups every other test by its file):
        # they run one after another in that program's runner (_run_in_runner), and
        # the programs spread over both workers instead of bounding the suite on one.
        # A one-liner (python -c) or ruff is a unit of its own.
        program = _program(item)
        own = program in OWN_PROCESS
        group = f"docs-case {case_id}" if own else f"docs-program {_runner_of(program)}"
        marks = [pytest.mark.slow, pytest.mark.xdist_group(group)]
        params.append(pytest.param(item, id=case_id, marks=marks))
    # Each program's cases next to each other (in the docs' order), so that a run
    # without xdist also keeps each program's runner up for all of its cases.
    first = {}
    for p in params:
        first.setdefault(_param_program(p), len(first))
    return sorted(params, key=lambda p: first[_param_program(p)])


def _param_program(param) -> str:
    """The program a case runs ("" for a skipped one: those keep their place first)."""
    if any(m.name == "skip" for m in param.marks):
        return ""
    return _runner_of(_program(param.values[0]))


def test_every_doc_command_has_a_rule():
    """A command shown in the docs that no rule covers is a failure naming it."""
    items = _items()
    problems = []
    for item in items:
        try:
            if item.kind == "command":
                normalise(item.text)
            else:
                classify_config(item)
        except (ValueError, tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
            problems.append(f"{item.source}: {exc}")
    assert not problems, "\n".join(problems)
    # The extractor finds what the docs are known to show (it cannot silently find nothing).
    texts = [i.text for i in items]
    assert "make run" in texts
    assert any("edaq_jax.sweep" in t and "--gamma" in t for t in texts)
    assert any("experiments/sensitivity.py" in t for t in texts)
    assert sum(i.kind == "config" for i in items) >= 2


def _program(item: DocItem) -> str:
    return classify_config(item)[0] if item.kind == "config" else normalise(item.text).program


def test_each_program_is_a_work_unit_of_its_own(request):
    """Under --dist loadgroup the programs spread over the workers: the cases of
    one runner (a program, or those of ``SHARES_RUNNER``) are one group, those of
    two runners never, a one-liner or ruff is a group of its own, and a test
    without a group of its own keeps its file's (tests/conftest.py)."""
    params = _cases()
    runnable = [p for p in params if not any(m.name == "skip" for m in p.marks)]
    group_of = {}
    for p in runnable:
        (group,) = [m.args[0] for m in p.marks if m.name == "xdist_group"]
        group_of.setdefault(group, set()).add(_runner_of(_program(p.values[0])))
    assert all(len(programs) == 1 for programs in group_of.values()), group_of
    programs = [next(iter(v)) for v in group_of.values()]
    shared = [p for p in programs if p not in OWN_PROCESS]
    assert len(shared) == len(set(shared)) > 10
    own = [p for p in runnable if _program(p.values[0]) in OWN_PROCESS]
    assert len(programs) - len(shared) == len(own) >= 2
    assert request.node.get_closest_marker("xdist_group").args == ("tests/test_docs_commands.py",)


def _doc_out_folders() -> list[tuple[str, str]]:
    """(folder, source) of every ``--out`` a doc command names inside the
    checkout (DIR, a folder of the user's choice, and absolute paths such as a
    cluster's /shared/ aside)."""
    found = []
    for item in _items():
        if item.kind != "command":
            continue
        words = shlex.split(item.text.replace("\\\n", " "))
        for i, word in enumerate(words[:-1]):
            if word == "--out" and words[i + 1] != PLACEHOLDER and words[i + 1][0] != "/":
                found.append((words[i + 1], item.source))
    return found


@pytest.mark.skipif(not (REPO / ".git").exists(), reason="not a git checkout")
def test_every_documented_output_folder_is_git_ignored():
    """A user who copies a doc's command must not fill the checkout with
    untracked files: every ``--out`` the docs name is ignored by .gitignore."""
    found = _doc_out_folders()
    assert ("runs/sens-small", "docs/results.md:9") in found  # the README's example
    folders = sorted({folder for folder, _ in found})
    proc = subprocess.run(
        ["git", "check-ignore", "--no-index", *folders],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert proc.returncode in (0, 1), proc.stderr  # 1: some path is not ignored
    ignored = set(proc.stdout.split())
    bad = [f"{source}: --out {folder}" for folder, source in found if folder not in ignored]
    assert not bad, "not git-ignored (put it under runs/):\n" + "\n".join(bad)


def _session_cache(tmp_path_factory) -> str:
    """The session's compilation cache (tests/conftest.py sets EDAQ_JAX_COMPILE_CACHE;
    both xdist workers inherit it, so their in-process CLIs and every subprocess
    here share one folder), or a folder of this worker's own where it is off."""
    from edaq_jax.io import compile_cache

    setting = os.environ.get(compile_cache.ENV, "").strip()
    if setting and setting.lower() not in compile_cache.OFF_VALUES:
        Path(setting).mkdir(parents=True, exist_ok=True)
        return setting
    return str(tmp_path_factory.mktemp("xla_cache"))


@pytest.fixture(scope="session")
def scratch(tmp_path_factory) -> Iterator[dict]:
    """A scratch copy of docs/ and experiments/ (one per worker: tmp_path_factory's
    base folder is per worker) and the session's compilation cache.

    Session-scoped: under --dist loadgroup a worker runs these cases between
    other files' tests, and a module-scoped copy would be rebuilt each time."""
    root = tmp_path_factory.mktemp("docs_commands")
    for name in ("docs", "experiments"):
        shutil.copytree(REPO / name, root / name, ignore=shutil.ignore_patterns("__pycache__"))
    env = dict(os.environ)
    # The commands run at small size, so they are mostly compilation: XLA's
    # CPU backend at optimisation level 0 compiles them faster (the generated
    # code runs the same operations, unoptimised; docs/performance.md has the
    # timings). Any XLA_FLAGS of the suite's own environment are dropped.
    env["XLA_FLAGS"] = XLA_FLAGS
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    # Scripts in experiments/ read JAX's own variable; the CLIs take it first too.
    env["JAX_COMPILATION_CACHE_DIR"] = _session_cache(tmp_path_factory)
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    env["MPLBACKEND"] = "Agg"
    state = {"root": root, "env": env, "count": [0], "tiny_run": None, "runner": None}
    yield state
    _close_runner(state)


def _close_runner(scratch: dict) -> None:
    if scratch["runner"] is not None:
        _, proc = scratch["runner"]
        scratch["runner"] = None
        proc.stdin.close()  # the runner's loop ends
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        proc.stdout.close()


# A runner holding more than this (its compiled programs: walk_check.py's grew to
# 3.8 GB over 11 commands) is replaced by a fresh one before its next command.
RUNNER_RSS_LIMIT = 6 << 30


def _rss_bytes(pid: int) -> int:
    """Resident memory of a process (0 where /proc does not say)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def _run_in_runner(scratch: dict, program: str, argv: list[str], cwd: Path, work: str):
    """Run ``argv`` (``_argv``'s, without the interpreter) in ``program``'s runner
    (tests/doc_runner.py), started here when another program's (or none) is up:
    one runner lives at a time, so a worker holds one program's compiled
    programs at most (a fresh one replaces it past ``RUNNER_RSS_LIMIT``).
    Returns (exit status, stderr); a runner that died is a failure of the
    command it ran (its stderr tells why)."""
    if scratch["runner"] is not None and (
        scratch["runner"][0] != program or _rss_bytes(scratch["runner"][1].pid) > RUNNER_RSS_LIMIT
    ):
        _close_runner(scratch)
    if scratch["runner"] is None:
        proc = subprocess.Popen(
            [sys.executable, str(RUNNER)],
            cwd=scratch["root"],
            env=scratch["env"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        scratch["runner"] = (program, proc)
    proc = scratch["runner"][1]
    out, err = (scratch["root"] / f"{work}.{name}" for name in ("stdout", "stderr"))
    request = {"argv": argv, "cwd": str(cwd), "stdout": str(out), "stderr": str(err)}
    reply = None
    try:
        proc.stdin.write(json.dumps(request) + "\n")
        proc.stdin.flush()
        # A loaded 2-core machine compiles the refine scan in minutes.
        ready = select.select([proc.stdout], [], [], 1800)[0]
        reply = proc.stdout.readline() if ready else None
    except BrokenPipeError:
        pass
    stderr = err.read_text(errors="replace") if err.exists() else ""
    if not reply:
        proc.kill()
        scratch["runner"] = None
        for pipe in (proc.stdin, proc.stdout):
            with contextlib.suppress(OSError):  # a broken pipe to a dead runner
                pipe.close()
        return -1, stderr + f"\nthe runner of {program} died or timed out ({proc.wait()})"
    return json.loads(reply)["rc"], stderr


def _tiny_run(scratch: dict) -> Path:
    """A tiny run folder (paper preset, 2 generations), made once per worker;
    each case that reads a run folder gets a copy of it."""
    if scratch["tiny_run"] is None:
        root = scratch["root"]
        run = [sys.executable, "-m", "edaq_jax.run", "--preset", "paper", "--out", "tiny_run"]
        made = subprocess.run(
            [*run, *("--generations", "2", "--quiet")],
            cwd=root,
            env=scratch["env"],
            capture_output=True,
            text=True,
            timeout=1800,
        )
        assert made.returncode == 0, made.stderr[-3000:]
        scratch["tiny_run"] = root / "tiny_run"
    return scratch["tiny_run"]


def _argv(program: str, args: list[str]) -> list[str]:
    if program == "ruff":
        return [str(Path(sys.executable).with_name("ruff")), *args]
    if program == "python -c":
        return [sys.executable, *args]
    if program.startswith("experiments/"):
        return [sys.executable, program, *args]
    return [sys.executable, "-m", program, *args]


def _small(program: str, args: list[str]) -> list[str]:
    args = list(args)
    for flag, value in SMALL_IF_PRESENT.items():
        if flag in args:
            args += [flag, value]
    if program == "edaq_jax.run":
        # A preset that refines and polishes (the default walking preset) does
        # 2 refinement steps and 3 polish iterations here.
        from edaq_jax.io import run_settings

        preset = args[args.index("--preset") + 1] if "--preset" in args else None
        values = run_settings.PRESETS.get(preset or run_settings.DEFAULT_PRESET, {})
        for flag, key in (
            ("--refine-steps", "refine_steps"),
            ("--polish-iterations", "polish_iterations"),
        ):
            if flag not in args and values.get(key):
                args += [flag, SMALL_IF_PRESENT[flag]]
    # Every experiments/ script takes --quiet (its progress bars off); the test
    # below checks that no bar reached stderr.
    quiet = ["--quiet"] if program.startswith("experiments/") else []
    return args + SMALL.get(program, []) + quiet


def case_args(item: DocItem, root: Path, work: str) -> tuple[str | None, list[str]]:
    """The program a documented command or config runs and its arguments as
    documented: a config is written to ROOT/WORK.LANG and passed by its flag,
    and a command's DIR (the docs' "folder of your choice") becomes WORK."""
    if item.kind == "config":
        program, flag = classify_config(item)
        path = root / f"{work}.{item.lang}"
        path.write_text(item.text)
        return program, [flag, str(path), "--out", work]
    inv = normalise(item.text)
    args = [
        work + a[len(PLACEHOLDER) :] if a == PLACEHOLDER or a.startswith(PLACEHOLDER + "/") else a
        for a in inv.args
    ]
    return inv.program, args


@pytest.mark.parametrize("item", _cases())
def test_doc_command_runs(item: DocItem, scratch):
    root, env = scratch["root"], scratch["env"]
    scratch["count"][0] += 1
    work = f"case{scratch['count'][0]:02d}"
    program, args = case_args(item, root, work)
    # Tools that lint or read the checkout run in it; the rest in the scratch copy.
    cwd = REPO if program == "ruff" else root
    if program in ("edaq_jax.replay", "experiments/feasible_depth.py"):
        # It reads a run folder: a copy of a tiny one.
        shutil.copytree(_tiny_run(scratch), root / work)
    before = {p: p.read_bytes() for p in (REPO / "docs").rglob("*") if p.is_file()}
    argv = _argv(program, _small(program, args))
    if program in OWN_PROCESS:
        proc = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=1800)
        returncode, stderr = proc.returncode, proc.stderr
    else:
        returncode, stderr = _run_in_runner(scratch, _runner_of(program), argv[1:], cwd, work)
    assert returncode == 0, f"{item.source}: {item.text}\n{stderr[-3000:]}"
    assert "Traceback" not in stderr, stderr[-3000:]
    if program.startswith("experiments/"):  # --quiet: no bar (tqdm redraws with a \r)
        assert "\r" not in stderr, stderr[-3000:]
    # Nothing in the checkout's docs changed (--update-docs rewrote the scratch copy).
    assert {p: p.read_bytes() for p in (REPO / "docs").rglob("*") if p.is_file()} == before
    if program == "edaq_jax.run" and "--out" in args:
        out = Path(cwd) / args[args.index("--out") + 1]
        assert json.loads((out / "result.json").read_text())["generations"] == 2
    if program == "edaq_jax.sweep" and "--out" in args:
        out = Path(cwd) / args[args.index("--out") + 1]
        assert (out / "sweep.csv").read_text().count("\n") >= 2
    if "--update-docs" in args:
        script = program.removeprefix("experiments/")
        docs_text = "".join(p.read_text() for p in (root / "docs").glob("*.md"))
        assert f"python experiments/{script} " in docs_text
