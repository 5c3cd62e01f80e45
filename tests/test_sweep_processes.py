"""Sweeps over many processes: real ``jax.distributed`` processes on localhost.

Every process is ``python -m edaq_jax.sweep`` in its own subprocess with 2
simulated CPU devices (``--xla_force_host_platform_device_count=2``) and the
coordinator on 127.0.0.1:<free port>; every subprocess runs under a timeout,
and the failures (wrong coordinator, mismatched sweeps) are bounded by
``--init-timeout``.

The sweep is tiny (EDA_Q and random search, 5 seeds, 2 generations, chunks of
2 runs, so every chunk of every process compiles to the same shapes). All the
subprocesses of the module share a persistent compilation cache, which the
one-process reference fills: the processes then trace but do not compile.
A cached executable is the compiled program itself, so the bits do not
depend on it.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from edaq_jax import sweep
from edaq_jax.search.sweeps import process_runs

REPO = Path(__file__).parent.parent
SPEC = ["--strategies", "edaq,random", "--seeds", "5", "--generations", "2", "--chunk-size", "2"]
# Generous for a loaded machine; every run is bounded by it.
_PROCESS_TIMEOUT_S = 600
# Processes start together; this bounds how long the others wait for a slow import.
_INIT_TIMEOUT_S = 240
# A SIGKILLed process is dropped after this; long enough that a live process on a
# loaded machine keeps its heartbeats.
_HEARTBEAT_S = 10
OUTPUTS = ("sweep.csv", "summary.json")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    env = dict(os.environ)
    env.update(
        PYTHONPATH=str(REPO),
        JAX_PLATFORMS="cpu",
        XLA_FLAGS="--xla_force_host_platform_device_count=2",
        JAX_COMPILATION_CACHE_DIR=str(tmp_path_factory.mktemp("jax_cache")),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="-1",
    )
    return env


def _command(*args: str) -> list[str]:
    return [sys.executable, "-m", "edaq_jax.sweep", *args, "--quiet"]


def _process_flags(port: int, count: int, index: int, init_timeout: int = _INIT_TIMEOUT_S):
    return [
        "--coordinator",
        f"127.0.0.1:{port}",
        "--num-processes",
        str(count),
        "--process-id",
        str(index),
        "--init-timeout",
        str(init_timeout),
        "--heartbeat-timeout",
        str(_HEARTBEAT_S),
    ]


def _start(env, args_of_process, envs=None) -> list[subprocess.Popen]:
    envs = envs or [env] * len(args_of_process)
    return [
        subprocess.Popen(
            _command(*args), env=e, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE
        )
        for args, e in zip(args_of_process, envs, strict=True)
    ]


def _slurm_env(env, count: int, index: int, job_id: int) -> dict[str, str]:
    """What srun sets for task ``index`` of ``count`` on one node (what jax reads of it)."""
    return {
        **env,
        "SLURM_JOB_ID": str(job_id),
        "SLURM_STEP_NODELIST": "localhost",
        "SLURM_NTASKS": str(count),
        "SLURM_PROCID": str(index),
        "SLURM_LOCALID": str(index),
    }


def _slurm_job_id() -> int:
    """A job id whose coordinator port (jax: 61440 + id % 4096) is free now."""
    for _ in range(100):
        port = _free_port()
        if port >= 61440:
            return port - 61440
    with socket.socket() as s:
        for port in range(61440, 65536):
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port - 61440
    raise RuntimeError("no free port in 61440..65535")


def _finish(procs: list[subprocess.Popen]) -> list[tuple[int, str]]:
    """(exit status, stderr) of each process; kills them all if one outlives the timeout."""
    deadline = time.monotonic() + _PROCESS_TIMEOUT_S
    out = []
    try:
        for p in procs:
            _, err = p.communicate(timeout=max(1.0, deadline - time.monotonic()))
            out.append((p.returncode, err.decode()))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    return out


def _run_processes(env, out: Path, count: int, *extra: str) -> list[tuple[int, str]]:
    port = _free_port()
    return _finish(_start(env, [[*extra, *_process_flags(port, count, i)] for i in range(count)]))


def _error_lines(stderr: str) -> list[str]:
    """Our lines on stderr (jax's C++ logging writes its own, prefixed W/I/E + date)."""
    return [line for line in stderr.splitlines() if line.startswith("edaq_jax.sweep")]


def _assert_same_outputs(got: Path, want: Path) -> None:
    for name in OUTPUTS:
        assert (got / name).read_bytes() == (want / name).read_bytes(), name
    a, b = np.load(got / "history.npz"), np.load(want / "history.npz")
    assert sorted(a.files) == sorted(b.files)
    for key in a.files:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    for name in ("convergence.png", "plan.json"):
        assert (got / name).stat().st_size > 0


@pytest.fixture(scope="module")
def reference(env, tmp_path_factory) -> Path:
    """The one-process sweep of SPEC (it also fills the compilation cache)."""
    out = tmp_path_factory.mktemp("one") / "out"
    proc = subprocess.run(
        _command(*SPEC, "--out", str(out)),
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=_PROCESS_TIMEOUT_S,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


@pytest.mark.parametrize(
    ("count", "launch"), [(2, "flags"), (3, "slurm")], ids=["2-flags", "3-slurm"]
)
def test_processes_merge_equals_one_process(env, reference, tmp_path, count, launch):
    """2 processes (3 + 2 runs per group) and 3 (2 + 2 + 1): outputs equal bit for bit.

    2: --coordinator, --num-processes, --process-id. 3: --distributed, with the
    SLURM variables srun sets for 3 tasks on one node (coordinator localhost).
    """
    out = tmp_path / "out"
    if launch == "flags":
        results = _run_processes(env, out, count, *SPEC, "--out", str(out))
    else:
        job = _slurm_job_id()
        args = [*SPEC, "--out", str(out), "--distributed", "--init-timeout", str(_INIT_TIMEOUT_S)]
        envs = [_slurm_env(env, count, i, job) for i in range(count)]
        results = _finish(_start(env, [args] * count, envs))
    for i, (code, err) in enumerate(results):
        assert code == 0, f"process {i}: {err[-3000:]}"
        assert _error_lines(err) == [], err
    _assert_same_outputs(out, reference)
    parts = sorted(p.relative_to(out).as_posix() for p in (out / "parts").rglob("*.npz"))
    sizes = [len(range(5)[process_runs(5, i, count)]) for i in range(count)]
    want = [
        f"parts/process{i:04d}/group{g:03d}-chunk{c:05d}.npz"
        for i in range(count)
        for g in range(2)
        for c in range(-(-sizes[i] // 2))
    ]
    assert parts == sorted(want)
    assert not (out / "checkpoints").exists()


def test_sigkill_then_resume(env, reference, tmp_path):
    """Process 1 killed after its EDA_Q chunk: the merge refuses naming it; --resume finishes.

    Both ways: all processes again with --resume and the process flags (process 0
    has nothing left to run), and --resume alone, in one process.
    """
    out = tmp_path / "out"
    port = _free_port()
    procs = _start(env, [[*SPEC, "--out", str(out), *_process_flags(port, 2, i)] for i in (0, 1)])
    first = out / "parts" / "process0001" / "group000-chunk00000.npz"
    deadline = time.monotonic() + _PROCESS_TIMEOUT_S
    while not first.exists() and procs[1].poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    os.kill(procs[1].pid, signal.SIGKILL)
    (code0, err0), (code1, _) = _finish(procs)
    assert code1 == -signal.SIGKILL
    assert first.exists()
    assert not (out / "parts" / "process0001" / "group001-chunk00000.npz").exists()
    assert code0 == 1, err0[-3000:]
    (line,) = _error_lines(err0)
    assert "the part of process(es) 1 of 2 is missing or incomplete" in line, line
    assert "process 1: 1 of 2 chunks" in line and "--resume" in line, line
    assert not (out / "sweep.csv").exists() and not (out / "summary.json").exists()
    kept = {p: p.stat().st_mtime_ns for p in (out / "parts").rglob("*.npz")}
    alone = tmp_path / "alone"
    shutil.copytree(out, alone)

    results = _run_processes(env, out, 2, "--resume", str(out))
    for i, (code, err) in enumerate(results):
        assert code == 0, f"process {i}: {err[-3000:]}"
    _assert_same_outputs(out, reference)
    assert {p: p.stat().st_mtime_ns for p in kept} == kept  # finished chunks not rerun

    proc = subprocess.run(
        _command("--resume", str(alone)),
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=_PROCESS_TIMEOUT_S,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    _assert_same_outputs(alone, reference)


def test_wrong_coordinator_fails_fast(env, tmp_path):
    """Nobody listens at the coordinator: a one-line error after --init-timeout, no hang."""
    out = tmp_path / "out"
    start = time.monotonic()
    flags = _process_flags(_free_port(), 2, 1, init_timeout=3)
    ((code, err),) = _finish(_start(env, [[*SPEC, "--out", str(out), *flags]]))
    assert code == 2, err[-3000:]
    (line,) = _error_lines(err)
    assert "jax.distributed did not start within 3 s" in line and "127.0.0.1:" in line, line
    assert "Traceback" not in err
    assert time.monotonic() - start < _PROCESS_TIMEOUT_S
    assert not out.exists()


def test_mismatched_sweeps_fail_in_every_process(env, tmp_path):
    """Process 1 was given other seeds: both stop with the same one-line error."""
    out = tmp_path / "out"
    port = _free_port()
    other = [a if a != "5" else "4" for a in SPEC]
    procs = _start(
        env,
        [
            [*SPEC, "--out", str(out), *_process_flags(port, 2, 0)],
            [*other, "--out", str(out), *_process_flags(port, 2, 1)],
        ],
    )
    for code, err in _finish(procs):
        assert code == 2, err[-3000:]
        (line,) = _error_lines(err)
        assert "process 1 in seeds differ from process 0" in line, line
    assert not out.exists()


def test_distributed_without_a_cluster_is_refused(env, tmp_path):
    """--distributed outside SLURM / Open MPI and with no --coordinator: exit 2, one line."""
    out = tmp_path / "out"
    clean = {k: v for k, v in env.items() if not k.startswith(("SLURM_", "OMPI_", "PMI"))}
    ((code, err),) = _finish(_start(clean, [[*SPEC, "--out", str(out), "--distributed"]]))
    assert code == 2, err[-3000:]
    (line,) = _error_lines(err)
    assert "no cluster launcher detected" in line, line
    assert not out.exists()


def test_library_start_timeout_is_logged_not_printed(env):
    """processes.start's default on_timeout logs (CRITICAL) and exits 2; with logging
    unconfigured the message still reaches stderr, through logging's last resort."""
    code = (
        "import logging, sys\n"
        "from edaq_jax.search import processes\n"
        "if sys.argv[1] == 'quiet':\n"
        "    logging.getLogger('edaq_jax').addHandler(logging.NullHandler())\n"
        "processes._default_on_timeout('start timed out')\n"
    )
    for mode, expected in (("plain", "start timed out"), ("quiet", "")):
        done = subprocess.run(
            [sys.executable, "-c", code, mode], env=env, capture_output=True, text=True, timeout=120
        )
        assert done.returncode == 2, done.stderr[-3000:]
        assert done.stdout == ""
        assert done.stderr.strip() == expected, mode


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--coordinator", "127.0.0.1:1234"], "without --num-processes, --process-id"),
        (
            ["--num-processes", "2", "--process-id", "2", "--coordinator", "h:1"],
            "process_id: 2; allowed: an integer in [0, num_processes = 2)",
        ),
        (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"], "HOST:PORT"),
        (["--distributed", "--num-processes", "0"], "num_processes: '0'; allowed: an integer >= 1"),
        (["--distributed", "--init-timeout", "0"], "init_timeout: '0'"),
        (["--distributed", "NO-OUT"], "out (required with many processes"),
    ],
)
def test_process_flags_bad_input(tmp_path, capsys, argv, needle):
    out = tmp_path / "out"
    where = [] if "NO-OUT" in argv else ["--out", str(out)]
    argv = [a for a in argv if a != "NO-OUT"]
    with pytest.raises(SystemExit) as err:
        sweep.main([*argv, "--seeds", "2", *where, "--quiet"])
    assert err.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], lines
    assert not out.exists()


def test_resume_with_other_process_count_is_refused(tmp_path, capsys):
    out = tmp_path / "out"
    (out / "parts").mkdir(parents=True)
    (out / "parts" / "layout.json").write_text('{"num_processes": 2, "nonce": "x"}')
    spec, _ = sweep.resolve_spec({"seeds": 2})
    (out / "plan.json").write_text(json.dumps(spec.to_json()))
    flags = ["--coordinator", "127.0.0.1:1", "--num-processes", "3", "--process-id", "0"]
    with pytest.raises(SystemExit) as err:
        sweep.main(["--resume", str(out), *flags, "--quiet"])
    assert err.value.code == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "num_processes: 3 (" in line and "was split over 2 processes" in line, line
