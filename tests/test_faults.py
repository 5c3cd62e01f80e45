"""Fault injection for ``python -m edaq_jax.run``: damaged checkpoints, full disks.

Every case damages a real checkpoint written by a real run (a truncated
array file, one flipped byte, a garbage metadata file, a missing or garbage
integrity record) or makes a real write fail (a small tmpfs where the test
may mount one, else the checkpoint writer raising ``ENOSPC``), then checks
the exit status, the one-line message, that nothing earlier was lost and
that the resumed result is bit-identical to the uninterrupted run's.

The runs are in-process and small (6 generations in chunks of 2, a
checkpoint after every chunk); the damaged copies are made from one
reference run.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from edaq_jax import run
from edaq_jax.cli import summary as cli_summary
from edaq_jax.io import checkpoints, compile_cache, run_settings, rundir
from edaq_jax.io import results as run_results
from edaq_jax.io.config import ConfigError
from edaq_jax.search import checkpointed, preflight, strategy_setup

# The paper preset's sizes (the default walking preset is 1024 x 200 with refinement).
ARGS = ["--preset", "paper", "--generations", "6", "--checkpoint-every", "2"]
ARGS += ["--checkpoint-seconds", "0", "--quiet"]
# What must be equal between a resumed and an uninterrupted run.
SAME = ("best_cost", "best_key_poses_rad", "history", "first_generation", "evaluations")


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """One uninterrupted run: (its folder, its result.json)."""
    out = tmp_path_factory.mktemp("faults") / "reference"
    assert run.main([*ARGS, "--out", str(out)]) == 0
    return out, json.loads((out / "result.json").read_text())


def _interrupted(reference: tuple[Path, dict], dest: Path) -> Path:
    """A copy of the reference run as an interrupted run leaves it: no result.json."""
    shutil.copytree(reference[0], dest)
    (dest / "result.json").unlink()
    return dest


def _step(out: Path, step: int) -> Path:
    return out / "checkpoints" / str(step)


def _largest_array_file(step_dir: Path) -> Path:
    files = [p for p in (step_dir / "state").rglob("*") if p.is_file() and "/d/" in p.as_posix()]
    return max(files, key=lambda p: p.stat().st_size)


def _truncate(step_dir: Path) -> None:
    f = _largest_array_file(step_dir)
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])


def _flip_byte(step_dir: Path) -> None:
    f = _largest_array_file(step_dir)
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x01
    f.write_bytes(bytes(data))


def _garbage_metadata(step_dir: Path) -> None:
    (step_dir / "meta" / "metadata").write_bytes(b"\x00not json{")


def _no_integrity_record(step_dir: Path) -> None:
    (step_dir / checkpoints.INTEGRITY_FILE).unlink()


def _garbage_integrity_record(step_dir: Path) -> None:
    (step_dir / checkpoints.INTEGRITY_FILE).write_text("[1, 2")


def _one_error_line(capsys: pytest.CaptureFixture[str], argv: list[str], status: int) -> str:
    """Run the CLI in-process expecting ``status``; return its one stderr line."""
    try:
        code = run.main(argv)
    except SystemExit as exc:
        code = exc.code
    assert code == status
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("edaq_jax.run: error: ") and "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize(
    "damage",
    [_truncate, _flip_byte, _garbage_metadata, _no_integrity_record, _garbage_integrity_record],
)
def test_damaged_newest_checkpoint_falls_back_bit_identically(
    damage, reference: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = _interrupted(reference, tmp_path / "run")
    damage(_step(out, 6))
    before = sorted(p.relative_to(_step(out, 6)) for p in _step(out, 6).rglob("*"))
    assert checkpoints.checkpoint_damage(_step(out, 6), 6) is not None
    assert checkpoints.checkpoint_damage(_step(out, 4), 4) is None
    capsys.readouterr()
    assert run.main(["--resume", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    moved = sorted((out / checkpoints.DAMAGED_SUBDIR).glob("6.damaged-*[0-9Z]"))
    assert len(moved) == 1
    assert "checkpoint 6 is damaged" in err and f"moved to {moved[0]}" in err
    assert "resuming from checkpoint 4" in err
    # Moved aside whole, never deleted; the reason is kept beside it.
    assert sorted(p.relative_to(moved[0]) for p in moved[0].rglob("*")) == before
    assert moved[0].with_name(moved[0].name + ".reason.txt").read_text().strip()
    r = json.loads((out / "result.json").read_text())
    for key in SAME:
        assert r[key] == reference[1][key], key
    assert r["resumed_from_generation"] == 4
    assert r["resume"]["step_used"] == 4 and r["resume"]["damaged"][0]["step"] == 6
    # The recomputed step 6 is sealed and intact.
    assert checkpoints.checkpoint_damage(_step(out, 6), 6) is None


def test_orbax_alone_restores_a_flipped_byte_silently_the_seal_names_it(tmp_path: Path) -> None:
    """Why the sha256 record exists beside orbax's atomic commit (docs/edaq.md).

    Orbax's commit (a temporary folder renamed, ``commit_success.txt``) keeps a
    killed write from looking complete, but nothing in a committed step checks
    its array bytes: with a byte flipped mid-file, orbax-checkpoint 0.12
    restores different numbers without an error.  If a later orbax refuses
    it, the integrity record may be redundant: reconsider it then.
    """
    import orbax.checkpoint as ocp

    rng = np.random.default_rng(0)
    tree = {
        "marginals": rng.random((3, 6, 20)).astype(np.float32),
        "history": rng.random(600).astype(np.float32),
    }
    meta = {"generation": 6}
    writer = checkpoints.Checkpointer(tmp_path, 0.0, async_save=False)
    try:
        writer.save(6, tree, meta)
    finally:
        writer.close()
    step_dir = tmp_path / "6"
    assert (step_dir / "commit_success.txt").exists()  # orbax's own commit marker
    assert checkpoints.checkpoint_damage(step_dir, 6) is None
    _flip_byte(step_dir)
    manager = checkpoints._manager(tmp_path, create=False)
    try:
        restored = manager.restore(
            6,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(tree), meta=ocp.args.JsonRestore()
            ),
        )
    finally:
        manager.close()
    changed = [k for k in tree if not np.array_equal(restored["state"][k], tree[k])]
    assert len(changed) == 1 and restored["meta"] == meta
    assert "differs from what was written (sha256)" in checkpoints.checkpoint_damage(step_dir, 6)


def test_no_intact_checkpoint_reruns_from_generation_0_and_says_so(
    reference: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Every step damaged, the settings intact (issue 31 item 6): the same computation."""
    out = _interrupted(reference, tmp_path / "run")
    _flip_byte(_step(out, 6))
    _no_integrity_record(_step(out, 4))
    capsys.readouterr()
    assert run.main(["--resume", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    notes = [line for line in err.splitlines() if "generation 0" in line]
    assert notes == [
        f"warning: no intact checkpoint in {out / 'checkpoints'}; running again from "
        "generation 0 with its settings (the same computation)"
    ], err
    moved = sorted(p.name.split(".")[0] for p in (out / checkpoints.DAMAGED_SUBDIR).iterdir())
    assert moved == ["4", "4", "6", "6"]  # each step and its reason, kept
    r = json.loads((out / "result.json").read_text())
    for key in SAME:
        assert r[key] == reference[1][key], key
    assert r["resumed_from_generation"] == 0 and r["resume"]["step_used"] is None


def test_no_intact_checkpoint_nor_settings_is_refused_and_nothing_moves(
    reference: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = _interrupted(reference, tmp_path / "run")
    _garbage_metadata(_step(out, 6))
    _no_integrity_record(_step(out, 4))
    listing = sorted(p.relative_to(out) for p in out.rglob("*"))
    line = _one_error_line(capsys, ["--resume", str(out)], 2)
    assert "no intact checkpoint" in line and "step 6: " in line and "step 4: " in line
    assert "one whose settings are intact" in line
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == listing


def test_resume_refuses_another_precision(
    reference: tuple[Path, dict], x64: None, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(ConfigError) as info:
        preflight.prepare_run({}, resume=reference[0], overwrite=True)
    text = str(info.value)
    assert info.value.field == "resume"
    assert "precision float32" in text and "float64" in text and "JAX_ENABLE_X64" in text


def test_resume_refuses_another_jax_version_or_strategy_options(
    reference: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A checkpoint (re-sealed: intact) recording other numerics is refused."""
    out = _interrupted(reference, tmp_path / "run")
    metadata = _step(out, 6) / "meta" / "metadata"
    meta = json.loads(metadata.read_text())
    meta["numerics"]["jax"] = "0.0.1"
    metadata.write_text(json.dumps(meta))
    checkpoints._seal(_step(out, 6), 6)
    line = _one_error_line(capsys, ["--resume", str(out)], 2)
    assert "jax version 0.0.1" in line and "resume: " in line
    meta["numerics"]["jax"] = checkpoints.numerics(
        strategy_setup.build_runs(run_settings.RunConfig())
    )["jax"]
    meta["numerics"]["strategies"]["edaq"] = meta["numerics"]["strategies"]["edaq"].replace(
        "num_levels=20", "num_levels=21"
    )
    metadata.write_text(json.dumps(meta))
    checkpoints._seal(_step(out, 6), 6)
    line = _one_error_line(capsys, ["--resume", str(out)], 2)
    assert "strategy static options" in line and "num_levels=21" in line
    assert not (out / "result.json").exists()


def test_enospc_while_checkpointing_is_one_line_and_resumable(
    reference: tuple[Path, dict],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The disk fills while the second checkpoint is sealed: exit 1, the first stays."""
    out = tmp_path / "run"
    seal, calls = checkpoints._seal, []

    def full_disk(step_dir: Path, step: int) -> None:
        calls.append(step)
        if len(calls) == 2:
            path = step_dir / checkpoints.INTEGRITY_FILE
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        seal(step_dir, step)

    monkeypatch.setattr(checkpoints, "_seal", full_disk)
    line = _one_error_line(capsys, [*ARGS, "--out", str(out)], 1)
    assert f"cannot write {_step(out, 4) / checkpoints.INTEGRITY_FILE}: " in line
    assert "No space left on device (ENOSPC)" in line
    assert "generation 2 is intact" in line and f"--resume {out}" in line
    monkeypatch.setattr(checkpoints, "_seal", seal)
    assert checkpoints.latest_checkpoint(out) == 4  # finalised by orbax, never sealed
    assert run.main(["--resume", str(out), "--quiet"]) == 0
    r = json.loads((out / "result.json").read_text())
    for key in SAME:
        assert r[key] == reference[1][key], key
    assert r["resume"]["damaged"][0]["step"] == 4


def _mount_tmpfs(where: Path, size: str) -> bool:
    if not hasattr(os, "geteuid") or os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    where.mkdir()
    proc = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
        capture_output=True,
        check=False,
    )
    return proc.returncode == 0


def test_full_tmpfs_is_one_line_and_resumable_after_freeing_space(
    reference: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    disk = tmp_path / "disk"
    if not _mount_tmpfs(disk, "384k"):
        pytest.skip("cannot mount a tmpfs here (needs root and mount permission)")
    try:
        out = disk / "run"
        line = _one_error_line(capsys, [*ARGS, "--out", str(out)], 1)
        assert "No space left on device (ENOSPC)" in line and f"cannot write {out}" in line
        assert "is intact" in line and f"--resume {out}" in line
        assert not (out / "result.json").exists()
        step = checkpoints.newest_intact(out)
        assert step is not None
        subprocess.run(["mount", "-o", "remount,size=16m", str(disk)], check=True)
        assert run.main(["--resume", str(out), "--quiet"]) == 0
        r = json.loads((out / "result.json").read_text())
        for key in SAME:
            assert r[key] == reference[1][key], key
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def test_time_based_checkpoints_and_a_stale_lock(
    tmp_path: Path, reference: tuple[Path, dict]
) -> None:
    """A long interval writes only the last chunk's checkpoint; the result is the same."""
    out = tmp_path / "run"
    out.mkdir()
    # The lock file a killed run left (its PID is gone): stale, taken over.
    dead = subprocess.Popen(["true"])
    dead.wait()
    (out / rundir.LOCK_FILE).write_text(f"{dead.pid}\n")
    argv = [*ARGS[:-3], "--checkpoint-seconds", "1e6", "--quiet", "--out", str(out)]
    assert run.main(argv) == 0
    assert not (out / rundir.LOCK_FILE).exists()
    r = json.loads((out / "result.json").read_text())
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["6"]
    assert r["checkpoints_written"] == 1
    for key in SAME:
        assert r[key] == reference[1][key], key
    phases = r["compile_phases_s"]
    assert {"EDA_Q chunks", "initial state", "gait report"} <= set(phases)
    assert all(v >= 0 for v in phases.values())


def test_compile_cache_settings(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import jax

    names = (
        "jax_enable_compilation_cache",
        "jax_compilation_cache_dir",
        "jax_persistent_cache_min_compile_time_secs",
    )
    saved = {n: getattr(jax.config, n) for n in names}
    try:
        jax.config.update("jax_compilation_cache_dir", None)
        monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "cache"))
        assert compile_cache.configure() == str(tmp_path / "cache")
        assert (tmp_path / "cache").is_dir() and jax.config.jax_enable_compilation_cache
        assert compile_cache.configure(enabled=False) is None
        assert not jax.config.jax_enable_compilation_cache
        monkeypatch.setenv(compile_cache.ENV, "off")
        assert compile_cache.configure() is None
        jax.config.update("jax_compilation_cache_dir", None)
        monkeypatch.delenv(compile_cache.ENV)
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
        assert compile_cache.default_folder() == tmp_path / "xdg" / "edaq_jax" / "jax-compile-cache"
        assert compile_cache.configure() == str(compile_cache.default_folder())
    finally:
        for n, v in saved.items():
            jax.config.update(n, v)


# The sweep's chunk files -------------------------------------------------------

SWEEP_ARGS = ["--strategies", "umda", "--seeds", "2", "--alpha", "0.1", "--generations", "2"]
SWEEP_ARGS += ["--chunk-size", "1", "--quiet"]


@pytest.fixture(scope="module")
def sweep_reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from edaq_jax import sweep

    out = tmp_path_factory.mktemp("faults") / "sweep"
    assert sweep.main([*SWEEP_ARGS, "--out", str(out)]) == 0
    assert len(list((out / "checkpoints").glob("*.npz"))) == 2
    return out


def test_damaged_sweep_chunks_are_moved_aside_and_rerun(
    sweep_reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from edaq_jax import sweep

    out = tmp_path / "sweep"
    shutil.copytree(sweep_reference, out)
    for name in ("sweep.csv", "summary.json", "history.npz"):
        (out / name).unlink()
    first, second = sorted((out / "checkpoints").glob("*.npz"))
    data = bytearray(first.read_bytes())
    data[len(data) // 2] ^= 0x01
    first.write_bytes(bytes(data))
    second.write_bytes(second.read_bytes()[:100])
    capsys.readouterr()
    assert sweep.main(["--resume", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert err.count("moved to") == 2 and "Traceback" not in err
    moved = sorted(p.name for p in (out / "checkpoints-damaged").iterdir())
    assert [m.split(".damaged-")[0] for m in moved] == [first.name, second.name]
    assert (out / "sweep.csv").read_text() == (sweep_reference / "sweep.csv").read_text()
    assert (out / "summary.json").read_text() == (sweep_reference / "summary.json").read_text()


def test_sweep_enospc_is_one_line_and_resumable(
    sweep_reference: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from edaq_jax import sweep
    from edaq_jax.search import sweeps

    out = tmp_path / "sweep"
    save, calls = sweeps.SweepResult.save, []

    def full_disk(self, path):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path) + ".tmp")
        return save(self, path)

    monkeypatch.setattr(sweeps.SweepResult, "save", full_disk)
    capsys.readouterr()
    assert sweep.main([*SWEEP_ARGS, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith("edaq_jax.sweep: error: cannot write ")
    assert "No space left on device (ENOSPC)" in err and f"--resume {out}" in err
    assert len(list((out / "checkpoints").glob("*.npz"))) == 1
    monkeypatch.setattr(sweeps.SweepResult, "save", save)
    assert sweep.main(["--resume", str(out), "--quiet"]) == 0
    assert (out / "sweep.csv").read_text() == (sweep_reference / "sweep.csv").read_text()


# Concurrent runs on one --out ---------------------------------------------------------


def test_second_run_on_a_locked_out_refuses_at_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    out.mkdir()
    with rundir.lock_out_dir(out) as lock:
        assert lock.read_text().strip() == str(os.getpid())
        line = _one_error_line(capsys, [*ARGS, "--out", str(out)], 2)
        assert f"locked by PID {os.getpid()}" in line and str(lock) in line
        from edaq_jax import sweep

        with pytest.raises(SystemExit) as info:
            sweep.main([*SWEEP_ARGS, "--out", str(out)])
        assert info.value.code == 2
        err = capsys.readouterr().err
        assert len(err.splitlines()) == 1 and f"locked by PID {os.getpid()}" in err
    assert list(out.iterdir()) == []  # nothing written, the lock file gone


def test_two_cli_runs_on_one_out(tmp_path: Path) -> None:
    """The first holds the lock (stopped with SIGSTOP while it does); the second exits 2."""
    import signal
    import sys

    out = tmp_path / "run"
    cli = [sys.executable, "-m", "edaq_jax.run", *ARGS, "--out", str(out)]
    log = tmp_path / "first.log"
    with open(log, "w") as stderr:
        first = subprocess.Popen(cli, stderr=stderr)
    try:
        lock = out / rundir.LOCK_FILE
        while not (lock.exists() and lock.read_text().strip() == str(first.pid)):
            assert first.poll() is None, log.read_text()
            time.sleep(0.01)
        first.send_signal(signal.SIGSTOP)
        second = subprocess.run(cli, capture_output=True, text=True, timeout=300)
        first.send_signal(signal.SIGCONT)
        assert second.returncode == 2 and second.stdout == ""
        assert second.stderr.count("\n") == 1, second.stderr
        assert f"locked by PID {first.pid}, which is running: {lock}" in second.stderr
        assert first.wait(timeout=600) == 0
    finally:
        if first.poll() is None:
            first.send_signal(signal.SIGCONT)
            first.kill()
            first.wait()
    assert (out / "result.json").exists() and not lock.exists()


# Signals and input checked before anything is created ----------------------------------


def test_sigterm_stops_with_143_and_a_resumable_folder(tmp_path: Path) -> None:
    import signal
    import sys

    out = tmp_path / "run"
    argv = ["--preset", "paper", "--generations", "100000", "--checkpoint-every", "20"]
    argv += ["--checkpoint-seconds", "0"]
    log = tmp_path / "stderr.log"
    with open(log, "w") as stderr:
        proc = subprocess.Popen(
            [sys.executable, "-m", "edaq_jax.run", *argv, "--quiet", "--out", str(out)],
            stderr=stderr,
        )
    try:
        while checkpoints.newest_intact(out) is None:
            assert proc.poll() is None, log.read_text()
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=300) == 143
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    lines = log.read_text().splitlines()
    assert (
        lines[-1]
        == f"edaq_jax.run: terminated; continue with: python -m edaq_jax.run --resume {out}"
    )
    assert "Traceback" not in log.read_text()
    assert not (out / "result.json").exists() and not (out / rundir.LOCK_FILE).exists()
    plan = preflight.prepare_run({}, resume=out)
    assert plan.resume and plan.config.generations == 100000


@pytest.mark.parametrize(
    ("argv", "field"),
    [
        (["--servo-hz", "1e300"], "servo_hz"),
        (["--checkpoint-seconds", "-1"], "checkpoint_seconds"),
        (["--checkpoint-seconds", "nan"], "checkpoint_seconds"),
        (["--out", ""], "out"),
    ],
)
def test_refused_before_anything_is_written(
    argv: list[str], field: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    if "--out" not in argv:
        argv = [*argv, "--out", str(out)]
    line = _one_error_line(capsys, argv, 2)
    assert f"error: {field}: " in line and "allowed" in line
    assert not out.exists()


@pytest.mark.parametrize("name", run_settings.STRATEGIES)
def test_compiled_initial_state_equals_op_by_op(name: str) -> None:
    """The run's jitted init (one cacheable program) gives init_run's carry: integer
    leaves and the key bit for bit, float leaves to float32 rounding (EDA_Q's
    marginals are sums of 20 products that the eager kernel and the compiled
    program may add in another order on another CPU)."""
    import jax
    import numpy as np

    from edaq_jax.search.fused import _ByIdentity, init_run

    config = run_settings.RunConfig(strategy=name)
    setup = strategy_setup.build_runs(config)[name]
    key = jax.random.key(7)
    eager = init_run(setup.strategy, setup.problem, key, setup.params)
    jitted = checkpointed._init_run(setup.strategy, _ByIdentity(setup.problem), key, setup.params)
    a, b = jax.tree.leaves(eager.state), jax.tree.leaves(jitted.state)
    assert len(a) == len(b) > 0
    for x, y in zip(a, b, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=1e-6, atol=0)
        else:
            np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(jax.random.key_data(eager.key), jax.random.key_data(jitted.key))


# Sizes that cannot fit and bad --out values: refused before anything is made -------------


def _cli_line(capsys: pytest.CaptureFixture[str], main, argv: list[str], prog: str) -> str:
    """Run a CLI main() in-process expecting exit status 2; return its one stderr line."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    assert code == 2, (out, err)
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"{prog}: error: ") and "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize(
    ("argv", "field", "part"),
    [
        (["--strategy", "edaq", "--num-levels", "1000000000"], "num_levels", "search states"),
        (["--population-size", "1000000000", "--num-elites", "4"], "population_size", "reports"),
        (["--generations", "1000000000000"], "generations", "histories"),
        (["--model", "MODEL"], "gait.num_samples", "population reports"),
    ],
)
def test_run_too_large_for_memory_is_refused_with_the_estimate(
    argv: list[str], field: str, part: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    model = tmp_path / "model.toml"
    model.write_text("[gait]\nnum_samples = 100000000\n")
    argv = [str(model) if a == "MODEL" else a for a in argv]
    line = _one_error_line(capsys, ["--preset", "paper", *argv, "--out", str(out)], 2)
    assert f"error: {field}: " in line and "the run would need about " in line
    assert f"{part} " in line and "allowed: a size whose run fits in " in line
    assert not out.exists() and not model.with_suffix(".lock").exists()


def test_run_outputs_larger_than_the_free_disk_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(preflight.shutil, "disk_usage", lambda p: usage._replace(free=10_000))
    out = tmp_path / "out"
    line = _one_error_line(capsys, [*ARGS, "--generations", "1000", "--out", str(out)], 2)
    assert "error: generations: 1000 (the outputs would take about " in line
    assert f"fit in the 9.77 KiB free under {tmp_path}" in line
    assert not out.exists()


def test_sweep_bad_input_is_one_line_before_anything_is_made(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from edaq_jax import sweep

    (tmp_path / "a_file").write_text("mine\n")
    config = tmp_path / "sweep.toml"
    config.write_text("out = 5\n")
    out = tmp_path / "sweep"
    cases = [
        (
            ["--max-memory-gb", "1e308", "--out", str(out)],
            "max_memory_gb: 1e+308; allowed: a number > 0",
        ),
        (["--config", str(config)], "config.out: 5; allowed: a path (a string)"),
        (["--out", str(tmp_path / "a_file" / "x")], "a_file is a file); allowed: a directory path"),
        (["--out", ""], "out: ''; allowed: a folder path"),
    ]
    for argv, fragment in cases:
        line = _cli_line(capsys, sweep.main, [*SWEEP_ARGS, *argv], "edaq_jax.sweep")
        assert fragment in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "sweep.toml"]
    assert (tmp_path / "a_file").read_text() == "mine\n"


def test_sweep_resume_of_a_plan_missing_a_key_is_one_line(
    sweep_reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from edaq_jax import sweep

    out = tmp_path / "sweep"
    shutil.copytree(sweep_reference, out)
    plan = json.loads((out / "plan.json").read_text())
    del plan["generations"]
    (out / "plan.json").write_text(json.dumps(plan))
    listing = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    line = _cli_line(capsys, sweep.main, ["--resume", str(out)], "edaq_jax.sweep")
    assert "plan.json (missing generations); allowed: " in line
    plan["generations"] = "two"
    (out / "plan.json").write_text(json.dumps(plan))
    listing[out / "plan.json"] = (out / "plan.json").read_bytes()
    line = _cli_line(capsys, sweep.main, ["--resume", str(out)], "edaq_jax.sweep")
    assert "plan.json (unreadable: ValueError" in line
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == listing


def test_bench_checks_and_locks_out_before_measuring(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from edaq_jax import bench

    def no_work(**kwargs):
        raise AssertionError("measured before --out was checked")

    monkeypatch.setattr(bench, "run_bench", no_work)
    (tmp_path / "a_file").write_text("mine\n")
    locked = tmp_path / "locked"
    locked.mkdir()
    cases = [
        (["--out", str(tmp_path / "a_file")], "out: "),
        (["--out", str(tmp_path / "a_file" / "x")], "a_file is a file"),
        (["--out", ""], "out: ''; allowed: a folder path"),
        (["--repeats", "0"], "repeats: '0'; allowed: an integer >= 1"),
        (["--populations", "8,x"], "populations: '8,x'; allowed: a comma list"),
        (["--search-strategies", "nope"], "search_strategies: 'nope'; allowed: one of edaq:"),
        (["--quick", "--bogus"], "unrecognized arguments: --bogus"),
    ]
    for argv, fragment in cases:
        line = _cli_line(capsys, bench.main, argv, "edaq_jax.bench")
        assert fragment in line, line
    with rundir.lock_out_dir(locked):
        line = _cli_line(capsys, bench.main, ["--out", str(locked)], "edaq_jax.bench")
        assert f"locked by PID {os.getpid()}" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "locked"]
    assert list(locked.iterdir()) == []


@pytest.mark.parametrize("name", run_settings.STRATEGIES)
def test_size_estimate_counts_the_search_state_exactly(name: str) -> None:
    """The formula (no strategy is built at the run's size) equals the state's shapes."""
    import jax

    from edaq_jax.search.fused import init_run
    from edaq_jax.strategies.base import float_dtype

    for n, nd in ((10, 7), (33, 12)):
        config = run_settings.RunConfig(strategy=name, population_size=n, num_levels=nd)
        config = config.replace(num_elites=3)
        s = strategy_setup.build_runs(config)[name]
        state = jax.eval_shape(
            lambda k, s=s: init_run(s.strategy, s.problem, k, s.params), jax.random.key(0)
        )
        measured = sum(
            8 if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x.size * x.dtype.itemsize
            for x in jax.tree.leaves(state)
        )
        assert preflight._state_bytes(name, n, nd, float_dtype().itemsize) == measured


def test_size_estimate_report_is_affine_in_num_samples() -> None:
    """The per-gait report measured at 20 and 40 samples predicts 60 samples exactly."""
    import jax
    import jax.numpy as jnp

    config = run_settings.RunConfig()
    isz = jnp.zeros(()).dtype.itemsize
    intercept, slope = preflight._report_bytes_per_sample(
        json.dumps(config.robot, sort_keys=True), isz
    )
    problem = run_settings.build_problem(config)
    p = problem.replace(gait=dataclasses.replace(problem.gait, num_samples=60))
    x = jax.ShapeDtypeStruct((3, 6), jnp.asarray(p.lower).dtype)
    assert preflight._leaf_bytes(jax.eval_shape(p.evaluate, x)) == intercept + slope * 60
    est = preflight.estimate_run_size(config)  # the default run: a few tens of MiB
    assert 0 < est.device_bytes < 2**30 and est.parts["population reports"] > 0


# Honest reports when no evaluation is finite ------------------------------------------


@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")
def test_no_finite_evaluation_is_reported_not_the_placeholder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Weights of 1e308 (inf in float32) make every cost inf: nothing was found."""
    from edaq_jax.io import replay_files

    model = tmp_path / "inf.toml"
    model.write_text("[weights]\nw_f = 1e308\nw_g = 1e308\n")
    out = tmp_path / "run"
    (out).mkdir()
    (out / "gait.xml").write_text("<mujoco/>")  # a stale best gait of an earlier run
    rundir.record_written(out, "gait.xml")
    argv = ["--preset", "paper", "--generations", "2", "--checkpoint-every", "2"]
    argv += ["--model", str(model), "--out", str(out), "--overwrite"]
    capsys.readouterr()
    assert run.main(argv) == 0
    summary = capsys.readouterr().out
    r = json.loads((out / "result.json").read_text())
    assert r["finite_evaluation"] is False and r["best_cost"] is None
    assert r["best_key_poses_rad"] is None and r["feasible"] is None
    assert r["note"].startswith("no finite evaluation: none of the 32 samples")
    assert r["first_generation"]["best_key_poses_rad"] is None
    assert r["first_generation"]["note"] == "no finite evaluation in the first generation"
    assert r["history"]["best_cost"] == [None, None]
    for name in run_results.BEST_GAIT_FILES:
        assert not (out / name).exists(), name
    assert (out / "convergence.png").stat().st_size > 0
    best_row = next(line for line in summary.splitlines() if line.startswith("best cost"))
    assert best_row.split(None, 2)[2] == "no finite evaluation"
    peak_row = next(line for line in summary.splitlines() if line.startswith("peak torque"))
    assert peak_row.split()[-1] == "-"
    assert "EDA_Q (literal): no finite evaluation in 32 samples: no best gait" in summary
    with pytest.raises(ValueError, match="no finite evaluation, so it has no best gait"):
        replay_files.load_run(out)


def test_first_generation_without_a_finite_cost_is_not_reported_as_one(tmp_path: Path) -> None:
    """A run that found gaits later: result.json, the summary and torques.png say
    the first generation had none (its history entry made non-finite)."""
    config = run_settings.preset_config("paper").replace(generations=2, checkpoint_every=2)
    result = checkpointed.run_experiment(config, None, progress=False)
    main = result.main
    main.history["best_cost"][0] = np.inf
    assert main.found and not main.first_found
    r = run_results.result_json(result)
    assert r["finite_evaluation"] is True and r["best_cost"] == main.best_cost
    assert r["first_generation"]["best_cost"] is None
    assert r["first_generation"]["note"] == "no finite evaluation in the first generation"
    line = next(
        s for s in cli_summary.format_summary(result).splitlines() if s.startswith("first gen")
    )
    assert line.endswith("no finite evaluation")
    paths = run_results.write_outputs(tmp_path, result)
    assert paths["torques.png"].stat().st_size > 0 and paths["gait.xml"].exists()


# Scope of --overwrite --------------------------------------------------------------------


def test_overwrite_removes_only_what_a_run_recorded(
    reference: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    shutil.copytree(reference[0], out)
    recorded = rundir.read_manifest(out)
    assert "result.json" in recorded and "checkpoints/6" in recorded
    (out / "notes.txt").write_text("mine\n")
    (out / "checkpoints" / "my_file").write_text("mine too\n")
    capsys.readouterr()
    assert run.main([*ARGS, "--out", str(out), "--overwrite"]) == 0
    err = capsys.readouterr().err
    assert err.startswith(f"--overwrite removed from {out}: ")
    assert "result.json" in err and "checkpoints/6" in err and "my_file" not in err
    assert (out / "notes.txt").read_text() == "mine\n"
    assert (out / "checkpoints" / "my_file").read_text() == "mine too\n"
    r = json.loads((out / "result.json").read_text())
    for key in SAME:
        assert r[key] == reference[1][key], key
    # Checkpoint steps no run recorded (the manifest lost) are refused, not deleted.
    (out / rundir.MANIFEST_FILE).unlink()
    listing = sorted(p.relative_to(out) for p in out.rglob("*"))
    line = _one_error_line(capsys, [*ARGS, "--out", str(out), "--overwrite"], 2)
    assert "error: overwrite: True (checkpoint steps 4, 6 were not recorded" in line
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == listing


def test_sweep_overwrite_removes_only_what_a_sweep_recorded(
    sweep_reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from edaq_jax import sweep

    out = tmp_path / "sweep"
    shutil.copytree(sweep_reference, out)
    (out / "checkpoints" / "notes.txt").write_text("mine\n")
    capsys.readouterr()
    assert sweep.main([*SWEEP_ARGS, "--out", str(out), "--overwrite"]) == 0
    err = capsys.readouterr().err
    assert err.startswith(f"--overwrite removed from {out}: ") and "notes.txt" not in err
    assert "checkpoints/group000-chunk00000.npz" in err and "sweep.csv" in err
    assert (out / "checkpoints" / "notes.txt").read_text() == "mine\n"
    assert (out / "sweep.csv").read_text() == (sweep_reference / "sweep.csv").read_text()
    # Chunk files no sweep recorded (the manifest lost) are refused, not deleted.
    (out / rundir.MANIFEST_FILE).unlink()
    listing = sorted(p.relative_to(out) for p in out.rglob("*"))
    line = _cli_line(
        capsys, sweep.main, [*SWEEP_ARGS, "--out", str(out), "--overwrite"], "edaq_jax.sweep"
    )
    assert "holds chunk files no sweep recorded writing" in line
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == listing


def test_every_sweep_file_goes_through_the_atomic_writer(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Figures, tables, chunk files, plan and manifest: none is written in place."""
    from edaq_jax import sweep
    from edaq_jax.io import atomic as atomic_module

    # atomic_file: the writer under write_bytes_atomic, and what the streamed
    # outputs (history.npz, sweep.csv) and the chunk files write through.
    written, atomic = [], atomic_module.atomic_file

    def recording(path):
        written.append(Path(path).resolve())
        return atomic(path)

    monkeypatch.setattr(atomic_module, "atomic_file", recording)
    out = tmp_path / "sweep"
    assert sweep.main([*SWEEP_ARGS, "--out", str(out)]) == 0
    files = {p.resolve() for p in out.rglob("*") if p.is_file()}
    assert {p.name for p in files} >= {"convergence.png", "sweep.csv", "history.npz"}
    assert files == set(written)


# SIGINT before the run has anything: during the imports, prepare and the compiles ---------


def _signal_during(monkeypatch: pytest.MonkeyPatch, owner, name: str, signum: int) -> None:
    """Make ``owner.name`` receive a real ``signum`` (to this process) as it starts."""
    import signal

    original = getattr(owner, name)

    def with_signal(*args, **kwargs):
        signal.raise_signal(signum)
        return original(*args, **kwargs)

    monkeypatch.setattr(owner, name, with_signal)


@pytest.mark.parametrize(
    ("where", "signame", "status"),
    [("prepare_run", "SIGINT", 130), ("compile", "SIGINT", 130), ("compile", "SIGTERM", 143)],
)
def test_signal_before_a_checkpoint_exits_cleanly_leaving_nothing(
    where: str,
    signame: str,
    status: int,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The handler only records the signal (an exception raised inside a gc or
    compiler callback was swallowed or crashed); the run stops at its next safe
    point, exit 130/143, no --resume hint, and the folder it made is gone."""
    import signal

    owner = preflight if where == "prepare_run" else checkpointed._Runner
    _signal_during(monkeypatch, owner, where, getattr(signal, signame))
    out = tmp_path / "run"
    capsys.readouterr()
    assert run.main([*ARGS, "--out", str(out)]) == status
    err = capsys.readouterr().err
    what = "interrupted" if status == 130 else "terminated"
    assert err.splitlines()[-1] == f"edaq_jax.run: {what}; nothing to resume yet"
    assert "Traceback" not in err
    assert not out.exists()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored


def test_sigint_at_fixed_moments_of_a_cli_run(tmp_path: Path) -> None:
    """Bounded trials, delays from a fixed seed, mostly inside the JAX import and
    the compiles: every one exits 130 with one line (or 0 if it had finished),
    never a traceback, never a partial result.

    The delays start once Python itself has started and loaded the module (the
    time ``import edaq_jax.run`` takes here, which runs none of the project's
    heavy imports): before that no code of the project runs, and Python's own
    handling applies (README, exit statuses).
    """
    import random
    import signal
    import sys

    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import edaq_jax.run"], check=True)
    startup = 1.5 * (time.perf_counter() - t0)
    delays = sorted(startup + random.Random(18).uniform(0.0, 2.5) for _ in range(3))
    for i, delay in enumerate(delays):
        out = tmp_path / f"run{i}"
        proc = subprocess.Popen(
            [sys.executable, "-m", "edaq_jax.run", *ARGS, "--out", str(out)],
            stderr=subprocess.PIPE,
            text=True,
        )
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=600)
        assert proc.returncode in (0, 130), (delay, err)
        assert "Traceback" not in err and "Exception ignored" not in err, (delay, err)
        if proc.returncode == 0:
            assert (out / "result.json").exists()
            continue
        assert err.splitlines()[-1].startswith("edaq_jax.run: interrupted; "), err
        assert not (out / "result.json").exists()
        if checkpoints.latest_checkpoint(out) is None:
            assert not out.exists(), sorted(out.rglob("*"))
            assert err.splitlines()[-1].endswith("nothing to resume yet")


# Symbolic links planted in an output folder (issue 31 items 1, 2) ------------------------


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def test_a_symlinked_lock_is_refused_by_every_tool_and_its_target_kept(
    reference: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """run, run --resume, sweep and bench --out: exit 2, one line naming the link."""
    from edaq_jax import bench, sweep

    victim = tmp_path / "v"
    victim.write_text("keep\n")
    fresh = tmp_path / "o"
    fresh.mkdir()
    resumed = _interrupted(reference, tmp_path / "run")
    for out in (fresh, resumed):
        (out / rundir.LOCK_FILE).symlink_to(victim)
    cases = [
        (run.main, [*ARGS, "--out", str(fresh)], "edaq_jax.run", fresh),
        (run.main, ["--resume", str(resumed)], "edaq_jax.run", resumed),
        (sweep.main, [*SWEEP_ARGS, "--out", str(fresh)], "edaq_jax.sweep", fresh),
        (bench.main, ["--quick", "--out", str(fresh)], "edaq_jax.bench", fresh),
    ]
    listing = _files(resumed)
    for main, argv, prog, out in cases:
        line = _cli_line(capsys, main, argv, prog)
        assert f"{out / rundir.LOCK_FILE} is a symbolic link to {victim}" in line, line
        assert victim.read_text() == "keep\n"
    assert sorted(p.name for p in fresh.iterdir()) == [rundir.LOCK_FILE]
    assert _files(resumed) == listing
    # The lock itself: a symbolic or a hard link is never written through.
    with pytest.raises(ConfigError, match="is a symbolic link"):
        with rundir.lock_out_dir(fresh):
            pass
    (fresh / rundir.LOCK_FILE).unlink()
    os.link(victim, fresh / rundir.LOCK_FILE)
    with pytest.raises(ConfigError, match="hard link"):
        with rundir.lock_out_dir(fresh):
            pass
    assert victim.read_text() == "keep\n"


def test_overwrite_through_a_symlinked_checkpoints_folder_is_refused(
    reference: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The issue's reproduction: x/10 and x/20 stay, exit 2, one line."""
    out = tmp_path / "r"
    shutil.copytree(reference[0], out)
    outside = tmp_path / "x"
    for step in ("10", "20"):
        (outside / step).mkdir(parents=True)
        (outside / step / "k").write_text("keep\n")
    shutil.rmtree(out / "checkpoints")
    (out / "checkpoints").symlink_to(outside)
    # The manifest naming those steps: --overwrite would have removed them.
    manifest = json.loads((out / rundir.MANIFEST_FILE).read_text())
    manifest["files"] += ["checkpoints/10", "checkpoints/20"]
    (out / rundir.MANIFEST_FILE).write_text(json.dumps(manifest))
    before, kept = _files(out), _files(outside)
    line = _one_error_line(capsys, [*ARGS, "--out", str(out), "--overwrite"], 2)
    assert f"{out / 'checkpoints'} is a symbolic link to {outside}" in line
    assert _files(outside) == kept and _files(out) == before
    with pytest.raises(ConfigError, match="is a symbolic link"):
        rundir.remove_recorded(out, checkpoints=True)
    assert _files(outside) == kept and _files(out) == before


def test_a_manifest_entry_through_a_link_is_never_removed(tmp_path: Path) -> None:
    out, outside = tmp_path / "out", tmp_path / "outside"
    out.mkdir()
    (outside / "sub").mkdir(parents=True)
    (outside / "sub" / "k").write_text("keep\n")
    (out / "mine.txt").write_text("written\n")
    rundir.record_written(out, "mine.txt")
    (out / "link").symlink_to(outside)
    manifest = json.loads((out / rundir.MANIFEST_FILE).read_text())
    manifest["files"].append("link/sub")
    (out / rundir.MANIFEST_FILE).write_text(json.dumps(manifest))
    for check in (
        lambda: rundir.remove_recorded(out, checkpoints=True),
        lambda: rundir.check_unlocked(out),
        lambda: rundir.record_written(out, "link/sub/new"),
    ):
        with pytest.raises(ConfigError) as info:
            check()
        assert f"{out / 'link'} is a symbolic link to {outside}" in str(info.value)
        assert (outside / "sub" / "k").read_text() == "keep\n"
        assert (out / "mine.txt").exists()  # refused before anything is removed
    (out / "link").unlink()
    assert rundir.remove_recorded(out, checkpoints=True) == ["mine.txt"]  # link/sub: gone


def test_a_symlinked_checkpoints_damaged_folder_is_refused(
    reference: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = _interrupted(reference, tmp_path / "run")
    _flip_byte(_step(out, 6))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (out / checkpoints.DAMAGED_SUBDIR).symlink_to(elsewhere)
    listing = _files(out)
    line = _one_error_line(capsys, ["--resume", str(out)], 2)
    assert f"{out / checkpoints.DAMAGED_SUBDIR} is a symbolic link to {elsewhere}" in line
    assert list(elsewhere.iterdir()) == [] and _files(out) == listing
    with pytest.raises(ConfigError, match="is a symbolic link"):  # the mover checks too
        checkpoints._move_aside(out / "checkpoints", 6, "test")
    assert list(elsewhere.iterdir()) == [] and _step(out, 6).is_dir()


def test_atomic_writes_in_a_locked_folder_follow_no_link(tmp_path: Path) -> None:
    from edaq_jax.io.atomic import write_text_atomic

    out, outside = tmp_path / "out", tmp_path / "outside"
    (out / "sub").mkdir(parents=True)
    outside.mkdir()
    (outside / "f").write_text("keep\n")
    with rundir.lock_out_dir(out):
        # Planted after the lock's own check: each write checks its own path.
        (out / "sub" / "d").symlink_to(outside)
        (out / "result.json").symlink_to(outside / "f")
        for rel in ("sub/d/new.txt", "result.json"):
            with pytest.raises(ConfigError, match="is a symbolic link"):
                write_text_atomic(out / rel, "x")
        write_text_atomic(out / "sub" / "ok.txt", "fine")
    assert sorted(p.name for p in outside.iterdir()) == ["f"]
    assert (outside / "f").read_text() == "keep\n" and (out / "sub" / "ok.txt").exists()
    assert not list(out.rglob("*.tmp"))


# Clean stops, partial steps, paths from config files, stale temporaries (items 3, 4, 11, 14)


def test_sigint_after_a_checkpoint_leaves_it_sealed_and_resume_uses_it(
    reference: tuple[Path, dict],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """SIGINT while orbax still writes checkpoint 4 in the background: the stop seals
    it, and --resume starts from it (nothing moved aside), bit-identically."""
    import signal

    save, saved = checkpoints.Checkpointer.save, []

    def save_then_signal(self, generation, tree, meta):
        save(self, generation, tree, meta)
        saved.append(generation)
        if generation == 4:
            assert self.pending == 4  # the write is still in flight (asynchronous)
            signal.raise_signal(signal.SIGINT)

    monkeypatch.setattr(checkpoints.Checkpointer, "save", save_then_signal)
    out = tmp_path / "run"
    capsys.readouterr()
    assert run.main([*ARGS, "--out", str(out)]) == 130
    assert saved == [2, 4]
    assert checkpoints.checkpoint_damage(_step(out, 4), 4) is None  # sealed, intact
    monkeypatch.setattr(checkpoints.Checkpointer, "save", save)
    capsys.readouterr()
    assert run.main(["--resume", str(out), "--quiet"]) == 0
    assert not (out / checkpoints.DAMAGED_SUBDIR).exists()
    r = json.loads((out / "result.json").read_text())
    assert r["resumed_from_generation"] == 4 and r["resume"]["damaged"] == []
    for key in SAME:
        assert r[key] == reference[1][key], key


def test_a_newest_step_without_meta_falls_back_to_the_previous(
    reference: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A partial step (no meta/) is moved aside, not written over (StepAlreadyExistsError)."""
    out = _interrupted(reference, tmp_path / "run")
    shutil.rmtree(_step(out, 6) / "meta")
    capsys.readouterr()
    assert run.main(["--resume", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "checkpoint 6 is damaged (meta/" in err and "Traceback" not in err
    r = json.loads((out / "result.json").read_text())
    assert r["resumed_from_generation"] == 4 and r["resume"]["damaged"][0]["step"] == 6
    for key in SAME:
        assert r[key] == reference[1][key], key
    assert checkpoints.checkpoint_damage(_step(out, 6), 6) is None


def test_an_empty_out_in_a_config_file_is_refused_as_the_flag_is(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from edaq_jax import sweep

    folder = tmp_path / "configs"
    folder.mkdir()
    config = folder / "run.toml"
    config.write_text('preset = "paper"\ngenerations = 2\nout = ""\n')
    from_file = _one_error_line(capsys, ["--config", str(config)], 2)
    from_flag = _one_error_line(capsys, [*ARGS, "--out", ""], 2)
    assert from_file.split(" (usage")[0] == from_flag.split(" (usage")[0]
    assert "error: out: ''; allowed: a folder path" in from_file
    sweep_config = folder / "sweep.toml"
    sweep_config.write_text('out = ""\n')
    line = _cli_line(
        capsys, sweep.main, [*SWEEP_ARGS, "--config", str(sweep_config)], "edaq_jax.sweep"
    )
    assert "error: out: ''; allowed: a folder path" in line
    assert sorted(p.name for p in folder.iterdir()) == ["run.toml", "sweep.toml"]


def test_stale_temporary_files_of_a_killed_write_are_removed_with_the_next_lock(
    tmp_path: Path,
) -> None:
    """kill -9 inside an atomic write leaves ``.<name>.<random>.tmp``: the next
    holder of the lock removes those of the manifest and of recorded files only."""
    out = tmp_path / "out"
    (out / "checkpoints").mkdir(parents=True)
    rundir.record_written(out, "result.json", "checkpoints/group000-chunk00000.npz")
    stale = [
        f".{rundir.MANIFEST_FILE}.k3j_x9a2.tmp",
        ".result.json.abcd1234.tmp",
        "checkpoints/.group000-chunk00000.npz.zz99yy88.tmp",
    ]
    mine = [".notes.txt.abcd1234.tmp", ".result.json.tmp", "result.json.abcd1234.tmp"]
    for rel in stale + mine:
        (out / rel).write_text("x")
    with rundir.lock_out_dir(out):
        pass
    left = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert left == sorted([rundir.MANIFEST_FILE, *mine])


def test_a_folder_that_cannot_be_listed_is_left_to_the_writability_checks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """No PermissionError traceback from the link scan (root reads any folder, so
    the refusal to list is simulated)."""
    (tmp_path / "link").symlink_to(tmp_path)
    with pytest.raises(ConfigError, match="is a symbolic link"):
        rundir.check_no_links(tmp_path)

    def unreadable(path):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(rundir.os, "scandir", unreadable)
    rundir.check_no_links(tmp_path)  # nothing listed, nothing refused
