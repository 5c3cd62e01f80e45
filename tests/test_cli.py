"""``python -m edaq_jax.run`` and its library pieces: outputs, bad input, kill and resume.

In-process runs (``run.main``) share compiled chunks: equal robot
descriptions give the same problem object, so only the first run of each
(strategy, robot, chunk length) compiles. Subprocesses share a persistent
XLA compilation cache in a temporary folder, so only the first of them
compiles.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from edaq_jax import run
from edaq_jax.biped.cost import CONSTRAINTS, DENSE_CONSTRAINTS
from edaq_jax.biped.model import JOINT_NAMES
from edaq_jax.cli import summary
from edaq_jax.io import checkpoints, run_settings, rundir
from edaq_jax.io.config import ConfigError, strategy_label
from edaq_jax.search import checkpointed, preflight

# The paper preset: small populations (the default walking preset is 1024 x 200).
SMALL = ["--preset", "paper", "--generations", "6", "--checkpoint-every", "2"]
SMALL += ["--checkpoint-seconds", "0"]
CLI = [sys.executable, "-m", "edaq_jax.run"]
PNGS = ("zmp.png", "torques.png", "convergence.png", "gait.png")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# Long enough that a SIGKILL lands well inside the run; chunks of 20
# generations take about as long as one checkpoint write.
KILL_ARGS = ["--preset", "paper", "--generations", "300", "--checkpoint-every", "20", "--quiet"]
KILL_ARGS += ["--checkpoint-seconds", "0"]
WAIT_S = 240.0


@pytest.fixture(scope="module")
def cache_env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """Environment for CLI subprocesses: one persistent compilation cache."""
    cache = tmp_path_factory.mktemp("xla_cache")
    return dict(
        os.environ,
        JAX_COMPILATION_CACHE_DIR=str(cache),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
    )


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """One small in-process run of the paper preset: (out dir, result.json)."""
    out = tmp_path_factory.mktemp("paper") / "out"
    assert run.main([*SMALL, "--out", str(out), "--quiet"]) == 0
    return out, json.loads((out / "result.json").read_text())


def _main_error(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """Run the CLI in-process, expect exit status 2, return its one stderr line."""
    with pytest.raises(SystemExit) as info:
        run.main(argv)
    assert info.value.code == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("edaq_jax.run: error: ")
    assert "Traceback" not in captured.err
    return lines[0]


def _non_increasing(values: list) -> bool:
    x = np.array([math.inf if v is None else v for v in values])
    return bool(np.all(np.diff(x) <= 0))


# Outputs -----------------------------------------------------------------


def test_outputs_and_result_fields(paper_run: tuple[Path, dict]) -> None:
    out, r = paper_run
    for name in PNGS:
        assert (out / name).read_bytes()[:8] == PNG_MAGIC, name
    assert "<key" in (out / "gait.xml").read_text()
    for key in ("config", "strategy", "seed", "best_cost", "history", "best_key_poses_rad"):
        assert key in r
    assert r["strategy"] == "edaq" and r["seed"] == 0
    assert r["config"]["population_size"] == 16 and r["config"]["generations"] == 6
    h = r["history"]
    # Every metric EDA_Q's tell returns, under its own name (as in a sweep's history.npz).
    for key in ("best_cost", "gen_mean", "gen_best", "entropy", "feasible_fraction"):
        assert len(h[key]) == 6, key
    assert "transfer_entropy" in h and "mean_cost" not in h
    # Every setting the strategy ran with, including those no flag sets (epsilon).
    assert r["settings"] == {
        "population_size": 16,
        "num_elites": 4,
        "num_levels": 20,
        "constraint_handling": "penalty",
        "variant": "literal",
        "regrid_every": 0,
    }
    assert set(r["parameters"]) == {"alpha", "gamma", "w_f", "w_g", "epsilon"}
    assert r["parameters"]["epsilon"] == pytest.approx(1e-3) and r["parameters"]["gamma"] == (
        pytest.approx(0.1)
    )
    # Provenance: the commit of this checkout (tests run in one), a UTC time, joint names.
    assert r["commit"] is None or len(r["commit"].removesuffix("-dirty")) == 40
    assert r["created_utc"].endswith("Z") and r["created_utc"][:2] == "20"
    assert r["key_pose_joint_names"] == list(JOINT_NAMES)
    assert _non_increasing(h["best_cost"])
    assert r["best_cost"] == h["best_cost"][-1] == min(v for v in h["gen_best"] if v is not None)
    assert np.shape(r["best_key_poses_rad"]) == (3, 6)
    np.testing.assert_allclose(
        r["best_key_poses_deg"], np.degrees(r["best_key_poses_rad"]), rtol=1e-12
    )
    assert isinstance(r["feasible"], bool)
    assert set(r["constraints"]) == set(CONSTRAINTS)
    for c in r["constraints"].values():
        assert c["max_violation"] >= 0 and isinstance(c["satisfied"], bool)
    for key in ("zmp_margin_min_m", "peak_torque_nm", "impact_energy_loss_j"):
        assert math.isfinite(r[key]), key
    dense = r["dense_check"]
    assert dense["check_points_per_step"] == 200 and isinstance(dense["feasible"], bool)
    assert set(dense["constraints"]) == set(DENSE_CONSTRAINTS)
    assert dense["feasible"] == all(c["satisfied"] for c in dense["constraints"].values())
    assert r["gait"]["dense_cost"] is False and r["gait"]["zmp_margin_m"] == 0.01
    assert r["evaluations"] == 16 * 6
    assert r["compile_time_s"] > 0 and r["run_time_s"] > 0
    assert r["versions"]["jax"] and r["versions"]["edaq_jax"]
    assert r["model"]["torso_mass_kg"] == 1.0 and r["gait"]["key_pose_samples"] == [0, 15, 17]
    assert np.shape(r["first_generation"]["best_key_poses_rad"]) == (3, 6)
    assert "compare" not in r
    # trajectory.csv: two steps at 100 Hz of the 1 s paper gait, time + 6 joints.
    rows = (out / "trajectory.csv").read_text().splitlines()
    assert rows[0].split(",")[0] == "time_s" and len(rows[0].split(",")) == 7
    assert len(rows) == 1 + 200
    # Checkpoints: the last two chunks (generations 4 and 6), nothing half-written.
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["4", "6"]
    assert not [
        p for p in out.iterdir() if p.name.startswith(".") and p.name != rundir.MANIFEST_FILE
    ]


def test_config_file_flag_override_and_overwrite(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], paper_run: tuple[Path, dict]
) -> None:
    config = tmp_path / "run.toml"
    config.write_text(
        'preset = "paper"\nstrategy = "edaq"\ngenerations = 4\ncheckpoint_every = 2\nseed = 5\n'
    )
    out = tmp_path / "out"
    out.mkdir()
    (out / "result.json").write_text("earlier")
    argv = ["--config", str(config), "--seed", "0", "--out", str(out), "--overwrite"]
    assert run.main(argv) == 0
    captured = capsys.readouterr()
    for label in ("best cost", "feasible", "ZMP margin", "peak torque", "evaluations"):
        assert label in captured.out
    assert "EDA_Q" in captured.err  # the progress bar
    r = json.loads((out / "result.json").read_text())
    assert r["config"]["seed"] == 0 and r["config"]["generations"] == 4
    # Same seed and sizes: the first 4 generations equal those of the 6-generation run.
    assert r["history"]["best_cost"] == paper_run[1]["history"]["best_cost"][:4]


def test_model_file_and_compare(tmp_path: Path, paper_run: tuple[Path, dict]) -> None:
    model = tmp_path / "robot.toml"
    model.write_text("[model]\ntorso_mass_kg = 2.0\n")
    out = tmp_path / "out"
    argv = ["--preset", "paper", "--model", str(model), "--compare", "--generations", "4"]
    argv += ["--checkpoint-every", "2"]
    assert run.main([*argv, "--quiet", "--out", str(out)]) == 0
    r = json.loads((out / "result.json").read_text())
    assert r["model"]["torso_mass_kg"] == 2.0
    assert r["config"]["robot"]["model"] == {"torso_mass_kg": 2.0}
    # Same seed and bounds: the same first population, a different cost.
    assert r["history"]["gen_best"][0] != paper_run[1]["history"]["gen_best"][0]
    assert r["strategy"] == "edaq" and r["compare"]["strategy"] == "umda"
    assert len(r["compare"]["history"]["best_cost"]) == 4
    assert r["compare"]["evaluations"] == r["evaluations"] == 64
    assert _non_increasing(r["compare"]["history"]["best_cost"])
    assert r["compare"]["history"]["best_cost"] != r["history"]["best_cost"]
    assert (out / "convergence.png").read_bytes()[:8] == PNG_MAGIC


def test_dense_cost_model_file_and_summary(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """[gait] dense_cost = true: the search optimises the dense cost; the table shows the check,
    says why each phase changed the best, and the figures name the gait they show."""
    titles = _figure_titles(monkeypatch)
    model = tmp_path / "dense.toml"  # the file of docs/results.md
    model.write_text("[gait]\ndense_cost = true\n")
    out = tmp_path / "out"
    argv = ["--model", str(model), "--generations", "2", "--checkpoint-every", "2"]
    # The walking preset's phases (EDA_Q, refinement, polish) all run on the
    # dense cost, at smoke size: the preset's 1024 gaits, 100 refinement steps
    # and 200 polish iterations would check nothing more here.
    argv += ["--population-size", "64", "--num-elites", "8"]
    argv += ["--refine-steps", "2", "--polish-iterations", "3"]
    assert run.main([*argv, "--out", str(out)]) == 0
    table = capsys.readouterr().out
    r = json.loads((out / "result.json").read_text())
    assert r["refine"]["steps"] == 2 and r["polish"]["max_iterations"] == 3
    assert r["gait"]["dense_cost"] is True and r["dense_check"]["check_points_per_step"] == 200
    problem = run_settings.build_problem(run_settings.RunConfig(robot=r["config"]["robot"]))
    assert problem.gait.dense_cost and problem.gait.check_points_per_step == 200
    # best_cost is the dense cost of the best gait (float32 rounding).
    best = np.asarray(r["best_key_poses_rad"], np.float32)
    assert r["best_cost"] == pytest.approx(float(problem.cost(best)), rel=1e-5)
    dense = r["dense_check"]
    verdict = "yes" if dense["feasible"] else "no"
    violated = " ".join(k for k, v in dense["constraints"].items() if not v["satisfied"]) or "-"
    lines = {k: v.strip() for k, _, v in (line.partition("  ") for line in table.splitlines())}
    assert lines["feasible, dense (200/step)"] == verdict
    assert lines["dense: violated"] == violated
    assert float(lines["dense: zmp margin min (m)"]) == pytest.approx(
        dense["zmp_margin_min_m"], rel=1e-3
    )
    # One line a phase, in order, each with the reason the result.json fields give.
    heads = ("generations:", "refinement:", "polish:", "reported:")
    story = [line for line in table.splitlines() if line.startswith(heads)]
    assert [line.partition(":")[0] + ":" for line in story] == list(heads)
    polish = r["polish"]
    if polish["dense_feasible_start"]:
        assert "passes the dense check" in story[2]
    else:
        assert "fails the dense check" in story[2]
        assert all(name in story[2] for name in polish["dense_violations_start"])
        assert polish["dense_violations_start"], "a gait failing the check violates something"
    assert ("becomes the best" in story[2]) == polish["accepted"]
    assert story[3].endswith(f"cost {r['best_cost']:.6g}")
    # The walking preset's search against the peer the comparison found ahead of it.
    peer = [line for line in table.splitlines() if line.startswith("search: ")]
    assert peer == [summary.walking_peer_line("walking", run_settings.WALKING_STRATEGY)]
    assert "CMA-ES was 11 % ahead" in peer[0] and "--strategy cmaes runs it" in peer[0]
    assert peer[0].endswith("walked open loop on 0 of 10 seeds, this search's on 10")
    # The figures name the gait the run reports (the polished one when it was accepted).
    gait = "polished gait" if polish["accepted"] else None
    shown = gait or titles["zmp.png"][0].partition("ZMP of the ")[2].partition(" (cost")[0]
    assert shown in story[3]
    label = strategy_label(run_settings.WALKING_STRATEGY)  # the walking preset's search
    assert titles["zmp.png"][0].startswith(f"{label}: ZMP of the {shown} (cost ")
    assert f"reported best is the {shown}" in titles["convergence.png"][0]
    assert titles["gait.png"][0].startswith(f"{label}: {shown} (cost ")


# Bad input -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "field"),
    [
        (["--population-size", "16", "--num-elites", "16"], "num_elites"),
        (["--population-size", "0"], "population_size"),
        (["--population-size", "1", "--num-elites", "1"], "population_size"),
        (["--num-elites", "0"], "num_elites"),
        (["--num-levels", "1"], "num_levels"),
        (["--generations", "0"], "generations"),
        (["--checkpoint-every", "0"], "checkpoint_every"),
        (["--alpha", "0"], "alpha"),
        (["--alpha", "1.5"], "alpha"),
        (["--alpha", "nan"], "alpha"),
        (["--gamma", "-0.1"], "gamma"),
        (["--gamma", "1.01"], "gamma"),
        (["--w-f", "-1"], "w_f"),
        (["--w-g", "-0.5"], "w_g"),
        (["--seed", "-1"], "seed"),
        (["--servo-hz", "0"], "servo_hz"),
        (["--strategy", "bobyqa"], "--strategy"),
        (["--population-size", "sixteen"], "--population-size"),
        (["--no-such-flag"], "--no-such-flag"),
        (["--compare", "--strategy", "umda"], "compare"),
        # A setting the strategy does not use is refused, as the sweep CLI refuses it.
        (["--strategy", "gaussian", "--gamma", "0.5"], "gamma"),
        (["--strategy", "umda", "--w-f", "0.8"], "w_f"),
        (["--strategy", "random", "--num-elites", "3"], "num_elites"),
        (["--strategy", "gaussian", "--num-levels", "10"], "num_levels"),
        (["--strategy", "random", "--alpha", "0.2"], "alpha"),
        (["--strategy", "cmaes", "--alpha", "0.2"], "alpha"),
        (["--strategy", "snes", "--num-elites", "3"], "num_elites"),
        (["--strategy", "umda", "--edaq-variant", "literal"], "edaq_variant"),
    ],
)
def test_bad_flag_values(
    argv: list[str], field: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    line = _main_error([*argv, "--out", str(out)], capsys)
    # the one error form names the field as its config key: --population-size -> population_size
    assert f" {field.lstrip('-').replace('-', '_')}: " in line or f" {field}" in line
    assert not out.exists()


def test_unused_setting_names_the_strategies_that_use_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    line = _main_error(["--strategy", "gaussian", "--gamma", "0.5", "--out", str(out)], capsys)
    assert "gamma: 0.5 (strategy gaussian does not use gamma)" in line
    assert "a strategy that uses it (edaq, edaq_chain)" in line
    # With --compare the setting may be the main strategy's: EDA_Q uses gamma, UMDA does not.
    plan = preflight.prepare_run({"gamma": 0.5, "compare": True, "out": str(out)})
    assert plan.config.gamma == 0.5 and not out.exists()
    config = tmp_path / "run.toml"
    config.write_text('strategy = "umda"\ngamma = 0.3\n')  # a config file is checked too
    assert "gamma: 0.3" in _main_error(["--config", str(config), "--out", str(out)], capsys)


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("generations = [", "config"),  # malformed TOML
        ("generations = 5\nbogus = 1\n", "config.bogus"),
        ('population_size = "16"\n', "population_size"),
        ("population_size = 16.0\n", "population_size"),
        ("alpha = 2.0\n", "alpha"),
        ('strategy = "bobyqa"\n', "strategy"),
        ("compare = 1\n", "compare"),
    ],
)
def test_bad_config_files(
    text: str, field: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "run.toml"
    config.write_text(text)
    out = tmp_path / "out"
    line = _main_error(["--config", str(config), "--out", str(out)], capsys)
    assert f"error: {field}:" in line
    assert not out.exists()


@pytest.mark.parametrize(
    ("name", "text", "field"),
    [
        ("robot.json", '{"model": {"torso_mass_kg": 2.0', "model"),  # malformed JSON
        ("robot.json", '{"model": {"torso_mass_kg": -1.0}}', "model.torso_mass_kg"),
        ("robot.json", '{"model": {"torso_mass_kg": "heavy"}}', "model.torso_mass_kg"),
        ("robot.toml", "[model]\nwings = 2\n", "model.wings"),
        ("robot.toml", "[gait]\nperiod_s = 0.0\n", "gait.period_s"),
        ("robot.toml", "[gait]\nkey_pose_samples = [0, 15, 25]\n", "gait.key_pose_samples"),
        ("robot.toml", "[weights]\nimpact = -1.0\n", "weights.impact"),
        ("robot.toml", '[gait]\ndense_cost = "yes"\n', "gait.dense_cost"),
        ("robot.toml", "[gait]\nchecks_per_sample = 0\n", "gait.checks_per_sample"),
        ("robot.toml", "[arms]\nlength_m = 0.1\n", "model.arms"),
        ("robot.toml", "knee_upper_rad = 0.0\n", "model.knee_lower_rad"),
    ],
)
def test_bad_model_files(
    name: str, text: str, field: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model = tmp_path / name
    model.write_text(text)
    out = tmp_path / "out"
    line = _main_error(["--model", str(model), "--out", str(out)], capsys)
    assert f"error: {field}" in line
    assert not out.exists()


def test_unreadable_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    missing = str(tmp_path / "missing.toml")
    assert "config: " in _main_error(["--config", missing, "--out", str(out)], capsys)
    assert "model: " in _main_error(["--model", missing, "--out", str(out)], capsys)
    assert "model: " in _main_error(["--model", str(tmp_path), "--out", str(out)], capsys)
    assert not out.exists()


def test_existing_result_is_refused_and_kept(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "result.json").write_text("earlier")
    assert "out: " in _main_error(["--out", str(out)], capsys)
    assert (out / "result.json").read_text() == "earlier"
    assert [p.name for p in out.iterdir()] == ["result.json"]
    # An interrupted run's folder is refused too: --resume continues it.
    interrupted = tmp_path / "interrupted"
    (interrupted / "checkpoints" / "20" / "meta").mkdir(parents=True)
    assert "--resume" in _main_error(["--out", str(interrupted)], capsys)


def test_resume_refusals(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], paper_run: tuple[Path, dict]
) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "resume: " in _main_error(["--resume", str(empty)], capsys)
    assert "resume: " in _main_error(["--resume", str(tmp_path / "none")], capsys)
    assert list(empty.iterdir()) == []
    done = paper_run[0]
    # A finished run holds result.json; an explicit config that differs is refused too.
    assert "out: " in _main_error(["--resume", str(done)], capsys)
    line = _main_error(["--resume", str(done), "--seed", "3", "--overwrite"], capsys)
    assert "seed: 3" in line and "allowed" in line
    other = tmp_path / "other"
    assert "out: " in _main_error(["--resume", str(done), "--out", str(other)], capsys)
    # Values equal to the stored ones are accepted.
    plan = preflight.prepare_run({"seed": 0, "generations": 6}, resume=done, overwrite=True)
    assert plan.resume and plan.config.generations == 6 and plan.config.checkpoint_every == 2


def test_one_line_error_in_a_subprocess(tmp_path: Path, cache_env: dict[str, str]) -> None:
    out = tmp_path / "r2"
    proc = subprocess.run(
        [*CLI, "--preset", "paper", "--population-size", "16", "--num-elites", "16"]
        + ["--out", str(out)],
        capture_output=True,
        text=True,
        env=cache_env,
        timeout=WAIT_S,
    )
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("edaq_jax.run: error: ")
    assert "num_elites: 16" in proc.stderr and "allowed" in proc.stderr
    assert not out.exists()


# Library pieces ------------------------------------------------------------


def test_config_merging_and_paths(tmp_path: Path) -> None:
    (tmp_path / "robot.toml").write_text("torso_mass_kg = 1.5\nperiod_s = 0.8\n")
    config = tmp_path / "run.json"
    # alpha is the discrete EDA_Q's (the walking preset's continuous EDA_Q has none).
    fields = {"model": "robot.toml", "generations": 7, "alpha": 0.2, "strategy": "edaq"}
    config.write_text(json.dumps(fields))
    plan = preflight.prepare_run({"alpha": 0.3, "out": str(tmp_path / "o")}, config_file=config)
    c = plan.config
    assert (c.generations, c.alpha, c.gamma) == (7, 0.3, 0.1)
    # The model file's fields win over the preset's, table by table: the walking
    # preset's step stays, the file's period is added.
    preset_gait = run_settings.PRESETS["walking"]["robot"]["gait"]
    assert c.robot["model"] == {"torso_mass_kg": 1.5}
    assert c.robot["gait"] == {**preset_gait, "period_s": 0.8}
    assert preset_gait == {"step_length_m": run_settings.WALKING_STEP_LENGTH_M}
    assert run_settings.build_problem(c).gait.period_s == 0.8
    assert run_settings.RunConfig.from_dict(c.to_dict()) == c
    assert not (tmp_path / "o").exists()


def test_chunk_lengths() -> None:
    assert checkpointed.chunk_lengths(0, 100, 10) == [10] * 10
    assert checkpointed.chunk_lengths(0, 25, 10) == [10, 10, 5]
    assert checkpointed.chunk_lengths(20, 25, 10) == [5]
    assert checkpointed.chunk_lengths(0, 3, 10) == [3]
    assert checkpointed.chunk_lengths(25, 25, 10) == []


def test_half_written_steps_are_not_checkpoints(tmp_path: Path) -> None:
    ckpt = tmp_path / "checkpoints"
    (ckpt / "20").mkdir(parents=True)
    (ckpt / "20" / "meta").mkdir()
    (ckpt / "40.orbax-checkpoint-tmp").mkdir()
    (ckpt / "40.orbax-checkpoint-tmp" / "meta").mkdir()
    assert checkpoints.latest_checkpoint(tmp_path) == 20


# Kill and resume -------------------------------------------------------------


def _steps(directory: Path) -> tuple[list[int], list[str]]:
    """(complete steps, names of half-written ones) in a checkpoint folder."""
    try:
        names = os.listdir(directory)
    except FileNotFoundError:
        return [], []
    return sorted(int(n) for n in names if n.isdigit()), [n for n in names if "tmp" in n]


def _wait_for(proc: subprocess.Popen, condition, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not condition():
        if proc.poll() is not None:
            pytest.fail(f"the run ended (status {proc.returncode}) before {what}")
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.0005)


def test_kill_and_resume_is_bit_identical(tmp_path: Path, cache_env: dict[str, str]) -> None:
    ref_dir, dir_ = tmp_path / "uninterrupted", tmp_path / "killed"
    ckpt = dir_ / "checkpoints"
    devnull = subprocess.DEVNULL
    procs = []
    try:
        victim = subprocess.Popen(
            [*CLI, *KILL_ARGS, "--out", str(dir_)], env=cache_env, stderr=devnull
        )
        procs.append(victim)
        _wait_for(victim, lambda: _steps(ckpt)[0], "a first checkpoint")
        # The victim has filled the compilation cache: the uninterrupted run
        # starts now and compiles nothing.
        reference = subprocess.Popen(
            [*CLI, *KILL_ARGS, "--out", str(ref_dir)], env=cache_env, stderr=devnull
        )
        procs.append(reference)
        # 1. Kill while a checkpoint is being written (orbax's temporary step exists).
        _wait_for(victim, lambda: _steps(ckpt)[1], "a checkpoint write")
        victim.send_signal(signal.SIGKILL)
        assert victim.wait() == -signal.SIGKILL
        done_at_kill = _steps(ckpt)[0][-1]
        # 2. Resume, and kill again while a chunk runs (no write in progress).
        resumed = subprocess.Popen(
            [*CLI, "--resume", str(dir_), "--quiet"], env=cache_env, stderr=devnull
        )
        procs.append(resumed)

        def computing() -> bool:
            steps, writing = _steps(ckpt)
            return bool(steps) and steps[-1] > done_at_kill and not writing

        _wait_for(resumed, computing, "a checkpoint of the resumed run")
        time.sleep(0.005)  # inside the next chunk
        resumed.send_signal(signal.SIGKILL)
        assert resumed.wait() == -signal.SIGKILL
        assert not (dir_ / "result.json").exists()
        # 3. Resume to the end.
        final = subprocess.run(
            [*CLI, "--resume", str(dir_), "--quiet"],
            env=cache_env,
            capture_output=True,
            text=True,
            timeout=WAIT_S,
        )
        assert final.returncode == 0, final.stderr
        assert reference.wait(timeout=WAIT_S) == 0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    a = json.loads((dir_ / "result.json").read_text())
    b = json.loads((ref_dir / "result.json").read_text())
    assert 0 < a["resumed_from_generation"] < 300 and b["resumed_from_generation"] is None
    assert a["best_cost"] == b["best_cost"]
    assert a["best_key_poses_rad"] == b["best_key_poses_rad"]
    assert a["history"] == b["history"]
    assert a["first_generation"] == b["first_generation"]
    assert len(a["history"]["best_cost"]) == 300 and _non_increasing(a["history"]["best_cost"])
    assert len(_steps(ckpt)[0]) == 2 and not _steps(ckpt)[1]


def test_refine_steps_hybrid(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--refine-steps refines the EDA_Q result and counts the budget honestly.

    With --compare the summary shows the refinement as its own phase (UMDA is
    not refined, so its row there is "-") and both counts of the budget.
    """
    out = tmp_path / "hybrid"
    argv = ["--preset", "paper", "--generations", "4", "--refine-steps", "30", "--compare"]
    argv += ["--out", str(out)]
    assert run.main(argv) == 0
    table = capsys.readouterr().out
    # Columns are separated by two or more spaces (labels and cells use single ones).
    cells = [re.split(r"\s{2,}", line.strip()) for line in table.splitlines()]
    lines = {c[0]: c[1:] for c in cells if len(c) == 3}
    assert lines["refinement"] == ["30 steps x 5 starts", "-"]
    assert lines["best cost, after refinement"][1] == "-"
    assert lines["search's best: dense-feasible"] == ["no", "no"]  # 4 generations
    assert "evaluation equivalents, total" in lines and "evaluations, generations" in lines
    result = json.loads((out / "result.json").read_text())
    info = result["refine"]
    assert info["steps"] == 30 and info["num_starts"] == 1 + 4  # best + Nb elites
    assert info["refined_best_cost"] <= info["eda_best_cost"]
    assert info["search_dense_feasible"] is False
    assert result["best_cost"] == pytest.approx(
        min(info["refined_best_cost"], info["eda_best_cost"])
    )
    assert result["best_cost"] < result["history"]["best_cost"][-1]  # refinement helped
    want = 16 * 4 + info["ranking_evaluations"] + 30 * 5 * info["gradient_cost_ratio"]
    assert info["evaluation_equivalents"] == pytest.approx(want)
    assert result["evaluation_equivalents"] == info["evaluation_equivalents"]
    assert result["compare"]["evaluation_equivalents"] == result["compare"]["evaluations"] == 64
    assert result["evaluations"] == 64  # the generations' cost evaluations only
    assert _non_increasing(result["history"]["best_cost"])
    # The refinement's own history: one point per step, never above the EDA phase's best.
    phase = info["history"]
    assert len(phase["best_cost"]) == 30 and _non_increasing(phase["best_cost"])
    assert phase["best_cost"][0] <= info["eda_best_cost"]
    assert phase["best_cost"][-1] == pytest.approx(result["best_cost"])
    assert phase["evaluation_equivalents"][-1] == pytest.approx(info["evaluation_equivalents"])
    assert (out / "convergence.png").read_bytes()[:8] == PNG_MAGIC


def test_presets(tmp_path: Path) -> None:
    """The walking preset is the default; a flag wins over its preset; paper is the old default."""
    walking = preflight.prepare_run({"out": str(tmp_path / "w")}).config
    assert walking.preset == "walking" and walking == run_settings.preset_config("walking")
    assert (walking.population_size, walking.num_elites, walking.generations) == (1024, 64, 200)
    assert walking.edaq_variant == run_settings.WALKING_VARIANT
    # The pre-registered comparison's best EDA_Q form (docs/results.md).
    assert walking.strategy == run_settings.WALKING_STRATEGY == "edaq_chain"
    paper = preflight.prepare_run({"preset": "paper", "out": str(tmp_path / "p")}).config
    assert paper == run_settings.RunConfig(), "the paper preset is the paper's values"
    assert paper.edaq_variant == "literal" and paper.population_size == 16
    mixed = preflight.prepare_run({"preset": "paper", "population_size": 64}).config
    assert mixed.population_size == 64 and mixed.generations == 100
    with pytest.raises(ConfigError, match="preset: 'fast'"):
        preflight.prepare_run({"preset": "fast"})


def _one_line_parser():
    from edaq_jax.cli.common import OneLineParser, integer, number, one_of

    p = OneLineParser(prog="tool")
    p.add_argument("--preset", type=one_of(("paper", "walking")), choices=("paper", "walking"))
    p.add_argument("--population-size", type=integer)
    p.add_argument("--alpha", type=number)
    p.add_argument("DIR", nargs="?")
    return p


@pytest.mark.parametrize(
    ("argv", "line"),
    [
        (["--preset", "x"], "preset: 'x'; allowed: paper, walking"),
        (["--population-size", "x"], "population_size: 'x'; allowed: an integer"),
        (["--alpha", "a"], "alpha: 'a'; allowed: a number"),
        # argparse's own messages: kept, on one line, after the field they are about
        (["--alpha"], "alpha: expected one argument"),
        (["--bogus"], "unrecognized arguments: --bogus"),
    ],
)
def test_every_tool_writes_one_error_form(
    argv: list[str], line: str, capsys: pytest.CaptureFixture
) -> None:
    """The argument types refuse in the project's words; argparse only adds the field."""
    with pytest.raises(SystemExit) as info:
        _one_line_parser().parse_args(argv)
    err = capsys.readouterr().err
    assert info.value.code == 2 and err.count("\n") == 1
    assert err == f"tool: error: {line} (usage: tool [options]; see --help)\n"


@pytest.mark.parametrize(
    ("message", "line"),
    [
        (
            "ReplayConfig.kp_nm_rad = -1.0: must be a finite number > 0",
            "kp_nm_rad: -1.0; allowed: a finite number > 0",
        ),
        # already in the form, or naming no value: kept as they are
        ("alpha: 0.0; allowed: 0 < alpha <= 1", "alpha: 0.0; allowed: 0 < alpha <= 1"),
        ("a message\non two lines", "a message on two lines"),
    ],
)
def test_a_library_message_takes_the_one_error_form(message: str, line: str) -> None:
    from edaq_jax.cli.common import error_text

    assert error_text(message) == line


def test_no_tool_leaves_a_value_to_argparse_s_own_errors() -> None:
    """Every flag of run, sweep, bench and replay that converts or restricts its
    value does it with a type of the project's (cli.common's validators or a
    tool's own), never argparse's int, float or a bare choices list."""
    import argparse

    from edaq_jax import bench, replay, sweep

    for tool in (run, sweep, bench, replay):
        for action in tool.build_parser()._actions:
            if isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
                continue
            assert action.type not in (int, float), (tool.__name__, action.dest)
            assert action.choices is None or action.type is not None, (tool.__name__, action.dest)


# What the outputs say: EDA_Q's reading, each phase's reason, the gait figures show ----


def _figure_titles(monkeypatch: pytest.MonkeyPatch) -> dict[str, list[str]]:
    """file name -> the titles (suptitle first) of every figure saved from now on."""
    from edaq_jax.io import figures, gait_figure, plotting

    titles: dict[str, list[str]] = {}

    def keep(fig: Any, path: Any) -> str:
        sup = [fig._suptitle.get_text()] if fig._suptitle is not None else []
        titles[Path(path).name] = sup + [ax.get_title() for ax in fig.axes]
        return plotting._save(fig, path)

    monkeypatch.setattr(figures, "_save", keep)
    monkeypatch.setattr(gait_figure, "_save", keep)
    return titles


def test_paper_preset_names_its_reading_everywhere(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Must show (issue 30): the paper preset runs EDA_Q's literal reading and says so in
    result.json, the terminal summary and the figure titles; stage lines go to stderr."""
    import dataclasses

    from edaq_jax.strategies.edaq import DEFAULT_VARIANT, READINGS

    titles = _figure_titles(monkeypatch)
    out = tmp_path / "B"
    argv = ["--strategy", "edaq", "--preset", "paper", "--generations", "5"]
    assert run.main([*argv, "--out", str(out)]) == 0
    printed = capsys.readouterr()
    r = json.loads((out / "result.json").read_text())
    assert r["label"] == "EDA_Q (literal)" and r["settings"]["variant"] == "literal"
    assert r["reading"] == dataclasses.asdict(READINGS["literal"])
    assert r["config"]["edaq_variant"] == "literal"
    header = printed.out.splitlines()[0].split()
    assert header == ["EDA_Q", "(literal)"]
    assert f"EDA_Q reading literal (the default is {DEFAULT_VARIANT}" in printed.out
    assert titles["zmp.png"][0] == (
        f"EDA_Q (literal): ZMP of the best gait of 5 generations (cost {r['best_cost']:.4g})"
    )
    assert any(t.startswith("EDA_Q (literal): best gait of 5") for t in titles["gait.png"])
    assert any("the best gait of 5 generations" in t for t in titles["torques.png"])
    assert "reported best is the best gait of 5 generations" in titles["convergence.png"][0]
    # Stage messages on stderr, one a phase, and none with --quiet.
    assert "compiling EDA_Q" in printed.err and "writing convergence.png ..." in printed.err
    assert run.main([*argv, "--out", str(tmp_path / "quiet"), "--quiet"]) == 0
    quiet = capsys.readouterr()
    assert quiet.out == "" and quiet.err == ""


def test_the_api_and_the_walking_preset_share_the_default_reading() -> None:
    from edaq_jax import EDAQ, GaitProblem
    from edaq_jax.strategies.edaq import DEFAULT_VARIANT

    assert DEFAULT_VARIANT == "pooled"
    assert EDAQ.from_problem(GaitProblem.paper()).variant == DEFAULT_VARIANT
    assert run_settings.preset_config("walking").edaq_variant == DEFAULT_VARIANT
    helptext = run.build_parser().format_help()
    assert f"{DEFAULT_VARIANT} reading" in helptext and "literal reading" in helptext


def _phase_run(**fields: Any) -> Any:
    """A RunOutcome stand-in with the fields ``phase_story`` reads."""
    from types import SimpleNamespace

    return SimpleNamespace(**{"found": True, "refine": None, "polish": None, **fields})


def _polish(**fields: Any) -> dict[str, Any]:
    base = {"iterations": 12, "message": "Optimization terminated successfully"}
    return {**base, "dense_violations_start": {}, **fields}


def test_phase_story_gives_each_phase_its_reason() -> None:
    from edaq_jax.cli.summary import phase_story

    refine = {"steps": 100, "num_starts": 65, "eda_best_cost": 0.9, "refined_best_cost": 0.1357}
    polish = _polish(
        dense_feasible_start=False,
        dense_violations_start={"ZM": 0.0021, "TP": 0.05},
        dense_feasible=True,
        cost_start=0.1357,
        cost=0.2764,
        accepted=True,
    )
    story = phase_story(_phase_run(refine=refine, polish=polish, best_cost=0.2764), 200)
    assert story == [
        "generations: the search's best gait costs 0.9",
        "refinement: 100 gradient steps from 65 starts lowered the best cost to 0.1357",
        "polish: the refined gait fails the dense check (ZM 2.1 mm, TP 0.05 rad); the "
        "dense-feasible polished gait costs 0.2764 (more than the refined gait's 0.1357: the "
        "price of passing) and becomes the best",
        "reported: the polished gait, cost 0.2764",
    ]
    # The refinement found nothing better; the polish found no dense-feasible gait.
    refine = {**refine, "refined_best_cost": 0.95}
    polish = _polish(
        dense_feasible_start=False,
        dense_violations_start={"GND": 0.0004},
        dense_feasible=False,
        cost_start=0.9,
        cost=0.8,
        accepted=False,
    )
    story = phase_story(_phase_run(refine=refine, polish=polish, best_cost=0.9), 200)
    assert story[1] == (
        "refinement: 100 gradient steps from 65 starts found nothing below 0.9; the search's "
        "gait stays"
    )
    assert story[2].startswith("polish: the search's gait fails the dense check (GND 0.4 mm); ")
    assert "found no dense-feasible gait" in story[2] and story[2].endswith(
        "the search's gait stays"
    )
    assert story[3] == "reported: the best gait of 200 generations, cost 0.9"
    # A dense-feasible start, polished to a lower cost; then one the polish did not better.
    polish = _polish(
        dense_feasible_start=True, dense_feasible=True, cost_start=0.5, cost=0.4, accepted=True
    )
    story = phase_story(_phase_run(polish=polish, best_cost=0.4), 7)
    assert story[0] == "generations: the search's best gait costs 0.5"
    assert story[1] == (
        "polish: the search's gait passes the dense check; the polished gait passes it too at a "
        "lower cost, 0.4, and becomes the best"
    )
    polish = {**polish, "cost": 0.6, "accepted": False}
    story = phase_story(_phase_run(polish=polish, best_cost=0.5), 7)
    assert story[1] == (
        "polish: the search's gait passes the dense check; the polished gait costs 0.6, not "
        "less, so the search's gait stays"
    )
    assert story[2] == "reported: the best gait of 7 generations, cost 0.5"


def test_a_failed_write_is_one_line_whatever_its_cause_says() -> None:
    """Every tool prints ``cannot_write``'s text after ``<prog>: error:``; a cause whose
    message spans lines (an exception's text) must not break the one-line form."""
    from edaq_jax.cli.common import cannot_write

    assert cannot_write(OSError("disk\nfull\n  at offset 4"), "runs/x") == (
        "cannot write runs/x: disk full at offset 4"
    )
    err = OSError(28, "No space left on device", "runs/x/zmp.png")
    assert cannot_write(err, "runs/x") == (
        "cannot write runs/x/zmp.png: No space left on device (ENOSPC)"
    )
