"""Fault injection for the sweep, the bench and the replay (issue 31).

The run's own cases are tests/test_faults.py. Here: a sweep's plan.json and
chunk files sealed (an edited plan is refused with one line, a chunk that is
not this sweep's is moved aside and recomputed, never merged); SIGINT and
SIGTERM at safe points (exit 130/143, one line, no traceback, no crash); the
size bounds checked before anything is written; a full disk as one line
naming the path and the cause, exit 1.

The sweeps are in-process and small (UMDA, 2 seeds, 2 generations, a chunk
per run, two groups); the subprocess cases are few and bounded.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from edaq_jax import sweep

# Two groups (num_elites 2 and 3), two chunks each: four chunk files.
SWEEP_ARGS = ["--strategies", "umda", "--seeds", "2", "--alpha", "0.1", "--generations", "2"]
SWEEP_ARGS += ["--num-elites", "2,3", "--chunk-size", "1", "--quiet"]
OUTPUTS = ("sweep.csv", "summary.json", "history.npz")


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("tools") / "sweep"
    assert sweep.main([*SWEEP_ARGS, "--out", str(out)]) == 0
    assert len(list((out / "checkpoints").glob("*.npz"))) == 4
    return out


def _copy(reference: Path, dest: Path, *, outputs: bool = False) -> Path:
    """A copy of the reference sweep as a killed one leaves it (no tables)."""
    shutil.copytree(reference, dest)
    if not outputs:
        for name in (*OUTPUTS, "convergence.png", "heatmap.png"):
            (dest / name).unlink(missing_ok=True)
    return dest


def _one_line(capsys: pytest.CaptureFixture[str], argv: list[str], status: int) -> str:
    capsys.readouterr()
    try:
        got = sweep.main(argv)
    except SystemExit as exc:
        got = exc.code
    err = capsys.readouterr().err
    assert got == status, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def _chunk(out: Path, group: int, chunk: int) -> Path:
    return out / "checkpoints" / f"group{group:03d}-chunk{chunk:05d}.npz"


# Item 5: the plan and the chunks sealed ----------------------------------------------


@pytest.mark.parametrize(
    ("edit", "label"),
    [
        (lambda p: p["sizes"].update(num_elites=[2, 4]), "num_elites 3 -> 4"),
        (lambda p: p.update(seeds={"range": [0, 3, 1]}), "seeds 2 -> 3"),
        (lambda p: p["grid"].update(alpha=[0.2]), "alpha 0.1 -> 0.2"),
        (lambda p: p.update(generations=3), "generations 2 -> 3"),
    ],
)
def test_an_edited_plan_is_refused_with_one_line_and_nothing_changes(
    reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], edit, label: str
) -> None:
    out = _copy(reference, tmp_path / "sweep")
    plan = json.loads((out / "plan.json").read_text())
    edit(plan)
    (out / "plan.json").write_text(json.dumps(plan, indent=2))
    listing = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    line = _one_line(capsys, ["--resume", str(out)], 2)
    assert line.startswith(f"edaq_jax.sweep: error: {out / 'plan.json'} ("), (label, line)
    assert "differs from the sha256 it was written with" in line, line
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == listing
    assert not (out / "sweep.csv").exists()


def test_a_plan_without_its_seal_is_refused(
    reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = _copy(reference, tmp_path / "sweep")
    plan = json.loads((out / "plan.json").read_text())
    del plan["sha256"]
    (out / "plan.json").write_text(json.dumps(plan))
    line = _one_line(capsys, ["--resume", str(out)], 2)
    assert "(no sha256 record)" in line, line


@pytest.mark.parametrize(
    ("replace", "why"),
    [
        ((0, 0), "records chunk 0, not 1"),  # a sibling's file over group 0's chunk 1
        ((1, 1), "records group 1, not 0"),  # another group's
    ],
)
def test_a_chunk_swapped_for_another_is_recomputed_never_merged(
    reference: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    replace: tuple[int, int],
    why: str,
) -> None:
    out = _copy(reference, tmp_path / "sweep")
    shutil.copyfile(_chunk(out, *replace), _chunk(out, 0, 1))
    capsys.readouterr()
    assert sweep.main(["--resume", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert err.count("moved to") == 1 and why in err and "Traceback" not in err, err
    (moved,) = (out / "checkpoints-damaged").iterdir()
    assert moved.name.startswith(_chunk(out, 0, 1).name + ".damaged-")
    for name in OUTPUTS[:2]:
        assert (out / name).read_text() == (reference / name).read_text(), name


def test_a_chunk_of_another_sweep_is_recomputed(
    reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Another sweep with the same runs and shapes but another alpha: its chunk
    passes every check of the runs; only the plan's record tells it apart."""
    other = tmp_path / "other"
    args = [a if a != "0.1" else "0.3" for a in SWEEP_ARGS]
    assert sweep.main([*args, "--out", str(other)]) == 0
    out = _copy(reference, tmp_path / "sweep")
    shutil.copyfile(_chunk(other, 1, 0), _chunk(out, 1, 0))
    capsys.readouterr()
    assert sweep.main(["--resume", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "computed for another sweep than this plan.json" in err, err
    assert (out / "sweep.csv").read_text() == (reference / "sweep.csv").read_text()


# Items 7, 8, 9: signals ---------------------------------------------------------------

from test_faults import _signal_during  # noqa: E402  (tests/test_faults.py)


@pytest.mark.parametrize(
    ("where", "signame", "status", "hint"),
    [
        ("prepare", "SIGINT", 130, "interrupted; nothing written"),
        ("run_chunk", "SIGINT", 130, "interrupted; continue with"),
        ("run_chunk", "SIGTERM", 143, "terminated; continue with"),
    ],
)
def test_sweep_signal_stops_at_a_safe_point_with_one_line(
    reference: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    where: str,
    signame: str,
    status: int,
    hint: str,
) -> None:
    """The handler only records the signal; the sweep stops at its next safe point
    (after the planning, between chunks): the chunk being computed is still saved,
    and --resume finishes with the uninterrupted result."""
    from edaq_jax.cli import sweep_tool
    from edaq_jax.search import sweeps

    owner = sweep_tool if where == "prepare" else sweeps.SweepPlan
    _signal_during(monkeypatch, owner, where, getattr(signal, signame))
    out = tmp_path / "sweep"
    line = _one_line(capsys, [*SWEEP_ARGS, "--out", str(out)], status)
    assert line.startswith(f"edaq_jax.sweep: {hint}"), line
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored
    if where == "prepare":
        assert not out.exists()
        return
    assert len(list((out / "checkpoints").glob("*.npz"))) == 1  # the first chunk, kept
    monkeypatch.undo()
    assert sweep.main(["--resume", str(out), "--quiet"]) == 0
    assert (out / "sweep.csv").read_text() == (reference / "sweep.csv").read_text()


def test_sweep_signal_while_the_outputs_are_written_lets_them_finish(
    reference: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Item 9: a signal once the last chunk is in: the outputs are written whole, exit 0."""
    from edaq_jax.cli import sweep_tool

    out = _copy(reference, tmp_path / "sweep")
    _signal_during(monkeypatch, sweep_tool, "write_outputs", signal.SIGINT)
    assert sweep.main(["--resume", str(out), "--quiet"]) == 0
    for name in OUTPUTS:
        assert (out / name).exists(), name


_LATE = """
import os, signal, sys
from edaq_jax.cli.common import run_command, stop_signals

def main():
    with stop_signals():
        print("outputs written", flush=True)
    os.kill(os.getpid(), signal.{sig})  # after main's handlers are gone
    return {status}

run_command(main, "tool")
"""


@pytest.mark.parametrize(("sig", "status"), [("SIGINT", 0), ("SIGTERM", 0), ("SIGINT", 2)])
def test_a_signal_after_the_outputs_keeps_the_status(sig: str, status: int) -> None:
    """Item 9: the tools' __main__ (cli.common.run_command) takes a signal that arrives
    after main has returned without dying by it (status -2 before) or a traceback."""
    proc = subprocess.run(
        [sys.executable, "-c", _LATE.format(sig=sig, status=status)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == status, proc
    assert proc.stdout == "outputs written\n" and proc.stderr == "", proc


def _startup_s(module: str) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", f"import {module}"], check=True)
    return 1.5 * (time.perf_counter() - t0)


def test_sweep_sigint_during_its_start_up_exits_130_without_a_traceback(tmp_path: Path) -> None:
    """Item 7: SIGINT in the first seconds (the JAX import, the planning, the first
    compile) used to print a KeyboardInterrupt traceback and die by the signal."""
    startup = _startup_s("edaq_jax.sweep")
    for i, delay in enumerate((startup + 0.5, startup + 3.0)):
        out = tmp_path / f"sweep{i}"
        proc = subprocess.Popen(
            [sys.executable, "-m", "edaq_jax.sweep", *SWEEP_ARGS, "--out", str(out)],
            stderr=subprocess.PIPE,
            text=True,
        )
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=600)
        assert proc.returncode in (0, 130), (delay, err)
        assert "Traceback" not in err and "Exception ignored" not in err, (delay, err)
        if proc.returncode == 130:
            assert err.splitlines()[-1].startswith("edaq_jax.sweep: interrupted; "), err


@pytest.mark.slow
def test_bench_sigint_exits_130_without_a_crash(tmp_path: Path) -> None:
    """Item 8: the bench, interrupted, used to die by SIGSEGV after its line in 3 of 6
    trials (the interpreter's teardown with XLA's threads still running)."""
    startup = _startup_s("edaq_jax.bench")
    # --quiet: no progress bar, so the interrupt's line is all of stderr.
    args = ["--quick", "--repeats", "1", "--populations", "16", "--sweep-sizes", "2", "--quiet"]
    for i, delay in enumerate((startup + 2.0, startup + 6.0, startup + 10.0)):
        out = tmp_path / f"bench{i}"
        proc = subprocess.Popen(
            [sys.executable, "-m", "edaq_jax.bench", *args, "--out", str(out)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=600)
        assert proc.returncode in (0, 130), (delay, proc.returncode, err)
        assert "Traceback" not in err, (delay, err)
        if proc.returncode == 130:
            assert err.strip().splitlines() == [
                f"edaq_jax.bench: interrupted; nothing written to {out}"
            ]
            assert not out.exists()


# Item 10: sizes checked before anything is written ------------------------------------


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--populations", "1000000000000"], "populations: 1000000000000 (its row needs about"),
        (["--repeats", "1000000000000"], "repeats: 1000000000000; allowed: an integer in [1, 100]"),
        (["--repeats", "101"], "repeats: 101; allowed"),
    ],
)
def test_bench_sizes_are_refused_with_one_line_before_anything(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], needle: str
) -> None:
    from edaq_jax import bench

    out = tmp_path / "bench"
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:
        bench.main(["--quick", *argv, "--out", str(out)])
    assert exit_.value.code == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert needle in line, line
    assert not out.exists()


def test_bench_sweep_sizes_too_large_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from edaq_jax.cli import bench_tool
    from edaq_jax.io.config import ConfigError

    with pytest.raises(ConfigError, match=r"sweep_sizes: 1000000000000 \(its row needs"):
        bench_tool.check_sizes(True, None, (16,), (10**12,))
    bench_tool.check_sizes(True, 3, (16,), (2,))  # the test sizes pass


@pytest.mark.parametrize(
    ("name", "value", "bound"),
    [("refine_steps", 10**12, 100_000), ("polish_iterations", 10**12, 10_000)],
)
def test_run_refine_and_polish_sizes_are_bounded(name: str, value: int, bound: int) -> None:
    from edaq_jax.io import run_settings
    from edaq_jax.io.config import ConfigError

    config = run_settings.preset_config("paper")
    match = rf"{name}: {value}; allowed: an integer in \[0, {bound}\]"
    with pytest.raises(ConfigError, match=match):
        config.replace(**{name: value})
    assert getattr(config.replace(**{name: bound}), name) == bound


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with the result.json fields the replay reads (test_replay's walking gait)."""
    from edaq_jax.biped.gait import GaitSpec
    from edaq_jax.biped.model import BipedModel
    from edaq_jax.io import export
    from edaq_jax.io.results import _fields

    fixtures = json.loads((Path(__file__).parent / "fixtures" / "replay_gaits.json").read_text())
    out = tmp_path_factory.mktemp("tools") / "run"
    out.mkdir()
    export.write_json_atomic(
        out / "result.json",
        {
            "model": _fields(BipedModel.paper()),
            "gait": _fields(GaitSpec.paper()),
            "best_key_poses_rad": fixtures["walks"]["key_poses_rad"],
            "feasible": True,
            "seed": 0,
            "config": {"servo_hz": 100.0},
        },
    )
    return out


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--steps", "1000000000"], "steps: 1000000000 (2e+12 physics steps); allowed: a walk"),
        (["--steps", "1000000"], "steps: 1000000 (2e+09 physics steps)"),
        (["--timestep", "1e-12"], "timestep: 1e-12 (1e+13 physics steps)"),
    ],
)
def test_replay_sizes_are_refused_with_one_line_at_once(
    run_dir: Path, capsys: pytest.CaptureFixture[str], argv: list[str], needle: str
) -> None:
    from edaq_jax import replay

    before = sorted(p.name for p in run_dir.iterdir())
    t0 = time.perf_counter()
    with pytest.raises(SystemExit) as exit_:
        replay.main([str(run_dir), *argv, "--no-render"])
    assert time.perf_counter() - t0 < 30  # refused before simulating, not after
    assert exit_.value.code == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("edaq_jax.replay: error: ") and needle in line, line
    assert sorted(p.name for p in run_dir.iterdir()) == before


# Item 12: a full disk -------------------------------------------------------------------


def _enospc_on(monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    """The atomic writer fails as a full disk does on ``name`` (a write's OSError
    names no file, as the real one: the tool must name it)."""
    from edaq_jax.io import atomic

    original = atomic.atomic_file  # under write_bytes_atomic and the streamed outputs

    def full(path):
        if os.path.basename(os.fspath(path)) == name:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return original(path)

    monkeypatch.setattr(atomic, "atomic_file", full)


@pytest.mark.parametrize("name", ["convergence.png", "history.npz", "sweep.csv"])
def test_sweep_full_disk_on_an_output_is_exit_1_naming_it(
    reference: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    name: str,
) -> None:
    """A figure that cannot be written used to be a warning and exit 0 (heatmap.png is
    drawn only where a hyperparameter is swept; it goes through the same writer)."""
    out = _copy(reference, tmp_path / "sweep")
    _enospc_on(monkeypatch, name)
    line = _one_line(capsys, ["--resume", str(out), "--quiet"], 1)
    assert line.startswith(f"edaq_jax.sweep: error: cannot write {out / name}: "), line
    assert "No space left on device (ENOSPC)" in line and f"--resume {out}" in line
    monkeypatch.undo()
    assert sweep.main(["--resume", str(out), "--quiet"]) == 0
    assert (out / name).exists()


def test_replay_full_disk_is_exit_1_naming_the_file(
    run_dir: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from edaq_jax import replay

    out = tmp_path / "run"
    shutil.copytree(run_dir, out)
    _enospc_on(monkeypatch, "replay.json")
    capsys.readouterr()
    argv = [str(out), "--steps", "1", "--no-robustness", "--no-render"]
    want = f"edaq_jax.replay: error: cannot write {out / 'replay.json'}: " + (
        "No space left on device (ENOSPC)"
    )
    # --quiet: the error is all of stderr; without it, the last line after the stage lines.
    assert replay.main([*argv, "--quiet"]) == 1
    assert capsys.readouterr().err.strip().splitlines() == [want]
    assert replay.main(argv) == 1
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1] == want and "replaying 1 steps" in err
    assert not (out / "replay.json").exists()


def test_bench_full_disk_is_exit_1_naming_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """It used to say ``cannot write None``."""
    from edaq_jax import bench

    monkeypatch.setattr(bench, "run_bench", lambda **kw: {"quick": True})
    monkeypatch.setattr(bench, "check_sizes", lambda *a, **kw: None)
    _enospc_on(monkeypatch, "bench.json")
    out = tmp_path / "bench"
    capsys.readouterr()
    assert bench.main(["--quick", "--out", str(out)]) == 1
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line == (
        f"edaq_jax.bench: error: cannot write {out / 'bench.json'}: "
        "No space left on device (ENOSPC)"
    ), line


def test_a_damaged_chunk_is_never_moved_through_a_link(tmp_path):
    """A checkpoints-damaged/ link planted while a sweep runs (after its start-up
    scan) is refused when a damaged chunk is moved, and the chunk stays."""
    from edaq_jax.cli import sweep_folder
    from edaq_jax.io.config import ConfigError

    out = tmp_path / "sweep"
    (out / "checkpoints").mkdir(parents=True)
    chunk = out / "checkpoints" / "group0_chunk0.npz"
    chunk.write_bytes(b"damaged")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (out / sweep_folder.DAMAGED_DIR).symlink_to(elsewhere)
    with pytest.raises(ConfigError, match="checkpoints-damaged"):
        sweep_folder._move_aside(chunk, "damaged")
    assert chunk.read_bytes() == b"damaged" and not any(elsewhere.iterdir())
