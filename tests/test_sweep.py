"""Sweeps: lanes reproduce single runs bitwise; chunks, devices and hosts change nothing.

The gait-problem checks run at 3 generations (the lane program compiles in
seconds; the bitwise claim does not depend on the budget). Multi-device runs
use 4 simulated CPU devices in a subprocess (XLA_FLAGS must be set before
JAX starts).
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from edaq_jax import optimize, sweep
from edaq_jax.cli import sweep_outputs
from edaq_jax.search.sweeps import (
    SweepResult,
    check_hyperparameter,
    make_run_table,
    merge_results,
    optimize_sweep,
    plan_sweep,
    process_runs,
)
from edaq_jax.strategies import EDAQ, UMDA, RandomSearch

TESTS = Path(__file__).parent
REPO = TESTS.parent
sys.path.insert(0, str(TESTS))
from toy_problem import ToyProblem  # noqa: E402

G = 3
SEEDS = 4
ALPHAS = (0.05, 0.1, 0.2)
TOY = ToyProblem()
ONE_DEVICE = jax.devices()[:1]
# Vmapped lanes batch the cost's float32 sums across runs; XLA may round them
# differently from the single-run program (a few ulp per generation).
_BATCHED_TOLERANCE = 1e-5
# The report columns come from one vmapped gait_report over the best gaits,
# whose float32 sums round differently from problem.evaluate's (unbatched).
_REPORT_TOLERANCE = 1e-5
# The toy sweep most tests share (one compiled program per shape).
TOY_GRID = {"alpha": [0.05, 0.3]}
TOY_SEEDS = 3
TOY_G = 4


def _params_with(strategy, **values):
    base = strategy.default_params()
    changes = {
        k: jnp.asarray(v, dtype=jnp.asarray(getattr(base, k)).dtype) for k, v in values.items()
    }
    return type(base)(**{**vars(base), **changes})


def _single(strategy, problem, seed, alpha, num_generations=G):
    params = _params_with(strategy, alpha=alpha) if alpha is not None else None
    return optimize(strategy, problem, jax.random.key(seed), params, num_generations)


def _env(**extra):
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    env.update(extra)
    return env


@pytest.fixture(scope="module")
def gait_sweeps():
    """EDA_Q and UMDA on the paper problem: 4 seeds x 3 alphas, 3 generations."""
    problem = sweep.paper_problem()
    out = {}
    for name, cls in (("edaq", EDAQ), ("umda", UMDA)):
        strategy = cls.from_problem(problem)
        out[name] = (
            strategy,
            optimize_sweep(strategy, problem, SEEDS, {"alpha": ALPHAS}, G, devices=ONE_DEVICE),
        )
    return problem, out


# --------------------------------------------------------------------------- library


@pytest.mark.parametrize("name", ["edaq", "umda"])
def test_lane_equals_single_run_bitwise(gait_sweeps, name):
    """Every lane is bitwise ``optimize`` with its seed and alpha (CPU, batch_size=1)."""
    problem, sweeps_ = gait_sweeps
    strategy, result = sweeps_[name]
    assert len(result) == SEEDS * len(ALPHAS)
    for r in range(len(result)):
        seed, alpha = int(result.table.seeds[r]), float(result.table.values["alpha"][r])
        single = _single(strategy, problem, seed, alpha)
        np.testing.assert_array_equal(result.best_cost[r], single.best_cost)
        np.testing.assert_array_equal(result.best_key_poses[r], single.best_key_poses)
        for metric, values in single.history.items():
            np.testing.assert_array_equal(result.history[metric][r], values, err_msg=metric)
        assert bool(result.feasible[r]) == bool(single.report.feasible)


def test_run_table_order_and_values(gait_sweeps):
    _, sweeps_ = gait_sweeps
    _, result = sweeps_["edaq"]
    t = result.table
    np.testing.assert_array_equal(t.seeds, np.tile(np.arange(SEEDS), len(ALPHAS)))
    np.testing.assert_array_equal(t.values["alpha"], np.repeat(ALPHAS, SEEDS))
    np.testing.assert_array_equal(t.values["gamma"], 0.1)  # not swept: the default, shortest
    assert t.swept == ("alpha",)
    assert result.history["best_cost"].shape == (len(t), G)
    assert result.evaluations == 16 * G
    assert np.all(np.diff(result.history["best_cost"], axis=1) <= 0)


def test_chunked_equals_unchunked():
    """7 runs in chunks of 3 (the last one short) equal one chunk of 7.

    (EDA_Q on the gait problem: ``test_cli_kill_and_resume``.)
    """
    s = RandomSearch.from_problem(TOY)
    whole = optimize_sweep(s, TOY, 7, None, TOY_G)
    plan = plan_sweep(s, TOY, 7, None, TOY_G, chunk_size=3)
    assert plan.num_chunks == 3
    chunked = plan.run()
    for field in SweepResult._ARRAYS:
        np.testing.assert_array_equal(getattr(whole, field), getattr(chunked, field), field)
    for metric in whole.history:
        np.testing.assert_array_equal(whole.history[metric], chunked.history[metric])


def test_batched_lanes_agree_to_rounding():
    """Vmapped lanes (the accelerator default) agree with the single-run lanes."""
    s = RandomSearch.from_problem(TOY)
    one = optimize_sweep(s, TOY, 7, None, TOY_G)
    plan = plan_sweep(s, TOY, 7, None, TOY_G, batch_size=7)
    assert plan.batch_size == 7
    np.testing.assert_allclose(
        plan.run().history["best_cost"], one.history["best_cost"], rtol=_BATCHED_TOLERANCE
    )


_SHARDED_SCRIPT = textwrap.dedent(
    """
    import sys
    import jax
    import numpy as np
    sys.path.insert(0, sys.argv[1])
    from toy_problem import ToyProblem
    from edaq_jax.strategies import EDAQ, RandomSearch
    from edaq_jax.search.sweeps import plan_sweep

    assert len(jax.devices()) == 4, jax.devices()
    problem = ToyProblem()
    out = {}
    for name, s, grid in [("edaq", EDAQ.from_problem(problem), {"alpha": [0.05, 0.3]})]:
        plan = plan_sweep(s, problem, 3, grid, 4)  # TOY_SEEDS, TOY_GRID, TOY_G
        assert len(plan.devices) == 4
        res = plan.run()
        out[name + "/best_cost"] = res.best_cost
        out[name + "/best_key_poses"] = res.best_key_poses
        out[name + "/history"] = res.history["best_cost"]
    np.savez(sys.argv[2], **out)
    """
)


def test_sharded_over_four_devices_equals_one_device(tmp_path):
    """6 runs (not a multiple of 4: padded to 8) on 4 simulated CPU devices."""
    expected = {}
    for name, s, grid in [("edaq", EDAQ.from_problem(TOY), TOY_GRID)]:
        res = optimize_sweep(s, TOY, TOY_SEEDS, grid, TOY_G, devices=ONE_DEVICE)
        expected[name + "/best_cost"] = res.best_cost
        expected[name + "/best_key_poses"] = res.best_key_poses
        expected[name + "/history"] = res.history["best_cost"]
    np.savez(tmp_path / "one.npz", **expected)
    out = tmp_path / "four.npz"
    proc = subprocess.run(
        [sys.executable, "-c", _SHARDED_SCRIPT, str(TESTS), str(out)],
        env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    one, four = np.load(tmp_path / "one.npz"), np.load(out)
    assert sorted(one.files) == sorted(four.files)
    for key in one.files:
        np.testing.assert_array_equal(four[key], one[key], err_msg=key)


def test_process_runs_split_and_merge(tmp_path):
    for n, count in [(10, 3), (2, 4), (7, 1)]:
        slices = [process_runs(n, i, count) for i in range(count)]
        covered = [r for sl in slices for r in range(n)[sl]]
        assert covered == list(range(n))
        sizes = [len(range(n)[sl]) for sl in slices]
        assert max(sizes) - min(sizes) <= 1
    s = RandomSearch.from_problem(TOY)
    whole = optimize_sweep(s, TOY, 7, None, TOY_G)
    parts = []
    for i in range(7):  # seven "hosts", each writing its part
        part = optimize_sweep(s, TOY, 7, None, TOY_G, runs=process_runs(7, i, 7))
        parts.append(SweepResult.load(part.save(tmp_path / f"part-{i}.npz")))
    merged = merge_results(parts[::-1])
    np.testing.assert_array_equal(merged.table.run_index, np.arange(7))
    for field in SweepResult._ARRAYS:
        np.testing.assert_array_equal(getattr(merged, field), getattr(whole, field))
    with pytest.raises(ValueError, match="process_index = 3"):
        process_runs(6, 3, 3)


def test_paired_configurations():
    s = EDAQ.from_problem(TOY)
    table = make_run_table(s, [7, 8], [{"w_f": 0.8, "w_g": 0.2}, {"w_f": 0.2, "w_g": 0.8}])
    np.testing.assert_array_equal(table.values["w_f"], [0.8, 0.8, 0.2, 0.2])
    np.testing.assert_array_equal(table.values["w_g"], [0.2, 0.2, 0.8, 0.8])
    np.testing.assert_array_equal(table.seeds, [7, 8, 7, 8])
    assert table.swept == ("w_f", "w_g")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"seeds": []}, "at least one seed"),
        ({"seeds": [-1]}, r"\[0, 2\*\*32\)"),
        ({"seeds": [2**32]}, r"\[0, 2\*\*32\)"),
        ({"params_grid": {"alpha": []}}, r"params_grid\['alpha'\] = \[\]"),
        ({"params_grid": []}, "at least one configuration"),
        ({"params_grid": {"beta": [0.1]}}, "'beta' is not a hyperparameter of EDAQ"),
        ({"params_grid": {"alpha": [0.0]}}, r"alpha = 0.0: must be in \(0, 1\]"),
        ({"params_grid": {"alpha": [1.5]}}, r"alpha = 1.5: must be in \(0, 1\]"),
        ({"params_grid": {"gamma": [-0.1]}}, r"gamma = -0.1: must be in \[0, 1\]"),
        ({"params_grid": {"w_f": [float("nan")]}}, "w_f = nan"),
        ({"num_generations": 0}, "num_generations = 0"),
        ({"chunk_size": 0}, "chunk_size = 0"),
        ({"runs": slice(50, 60)}, "selects no run"),
    ],
)
def test_bad_input_raises(kwargs, match):
    args = {"seeds": 2, "params_grid": None, "num_generations": 2, **kwargs}
    with pytest.raises(ValueError, match=match):
        plan_sweep(EDAQ.from_problem(TOY), TOY, **args)


def test_unknown_field_for_umda():
    with pytest.raises(ValueError, match="'gamma' is not a hyperparameter of UMDA"):
        plan_sweep(UMDA.from_problem(TOY), TOY, 2, {"gamma": [0.1]}, 2)


def test_too_large_without_chunking_is_refused():
    s = EDAQ.from_problem(TOY)
    limit = 400_000
    with pytest.raises(ValueError, match=r"without chunking .* pass chunk_size <= (\d+)") as err:
        plan_sweep(s, TOY, 100, {"alpha": [0.1, 0.2]}, 50, max_memory_bytes=limit)
    fits = int(err.value.args[0].rsplit("<= ", 1)[1])
    plan = plan_sweep(s, TOY, 100, {"alpha": [0.1, 0.2]}, 50, fits, max_memory_bytes=limit)
    assert plan.chunk_size == fits and plan.num_chunks > 1
    with pytest.raises(ValueError, match="host memory"):
        plan_sweep(s, TOY, 10**6, {"alpha": [0.1, 0.2]}, 50, 100, max_memory_bytes=limit)


def test_check_hyperparameter_ranges():
    assert check_hyperparameter("alpha", 1) == 1.0
    assert check_hyperparameter("gamma", 0.0) == 0.0
    assert check_hyperparameter("custom", 3.5) == 3.5
    for name, value in [("alpha", 0), ("epsilon", 1.1), ("w_g", -1), ("custom", np.inf)]:
        with pytest.raises(ValueError, match=name):
            check_hyperparameter(name, value)
    with pytest.raises(ValueError, match="must be a number"):
        check_hyperparameter("alpha", True)


# --------------------------------------------------------------------------- CLI


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def must_show(tmp_path_factory, gait_sweeps):
    """The issue's Must show at small size (in process: it reuses the fixture's programs)."""
    out = tmp_path_factory.mktemp("sweep") / "out"
    argv = ["--strategies", "edaq,umda", "--seeds", str(SEEDS), "--alpha", "0.05,0.1,0.2"]
    assert sweep.main([*argv, "--generations", str(G), "--out", str(out), "--quiet"]) == 0
    return out


def test_cli_must_show(must_show, gait_sweeps, tmp_path):
    rows = _read_csv(must_show / "sweep.csv")
    assert len(rows) == 2 * SEEDS * len(ALPHAS)
    assert [r["run"] for r in rows] == [str(i) for i in range(len(rows))]
    assert {r["strategy"] for r in rows} == {"edaq", "umda"}
    assert all(r["gamma"] == "" for r in rows if r["strategy"] == "umda")
    assert all(r["gamma"] == "0.1" for r in rows if r["strategy"] == "edaq")
    assert all(r["evaluations"] == str(16 * G) for r in rows)
    (row,) = [r for r in rows if (r["strategy"], r["seed"], r["alpha"]) == ("edaq", "3", "0.1")]
    problem, sweeps_ = gait_sweeps
    single = _single(sweeps_["edaq"][0], problem, 3, 0.1)
    assert row["best_cost"] == repr(float(single.best_cost))
    np.testing.assert_allclose(
        float(row["zmp_margin_min_m"]),
        float(jnp.min(single.report.zmp_margin_m)),
        rtol=_REPORT_TOLERANCE,
    )
    np.testing.assert_allclose(
        float(row["peak_torque_nm"]),
        float(jnp.max(jnp.abs(single.report.tau))),
        rtol=_REPORT_TOLERANCE,
    )
    assert row["feasible"] == str(bool(single.report.feasible))
    # Every row equals the library sweep (same seed, same alpha).
    for strategy in ("edaq", "umda"):
        result = sweeps_[strategy][1]
        mine = [r for r in rows if r["strategy"] == strategy]
        assert [float(r["best_cost"]) for r in mine] == result.best_cost.astype(float).tolist()

    history = np.load(must_show / "history.npz")
    assert history["best_cost"].shape == (len(rows), G)
    summary = json.loads((must_show / "summary.json").read_text())
    assert len(summary["configurations"]) == 2 * len(ALPHAS)
    assert all(c["n"] == SEEDS for c in summary["configurations"])
    # UMDA has no reading: an empty cell, no "reading" among its settings.
    assert all(r["reading"] == "" for r in rows if r["strategy"] == "umda")
    assert all(
        "reading" not in c["settings"] and c["label"] == "UMDA"
        for c in summary["configurations"]
        if c["strategy"] == "umda"
    )
    for name in ("convergence.png", "heatmap.png", "plan.json"):
        assert (must_show / name).stat().st_size > 0


def test_cli_kill_and_resume(must_show, tmp_path, monkeypatch, capsys):
    """Killed after the first chunk (and mid-write of the second), resumed: same outputs."""
    from edaq_jax.search import sweeps

    out = tmp_path / "resumed"
    argv = ["--strategies", "edaq,umda", "--seeds", str(SEEDS), "--alpha", "0.05,0.1,0.2"]
    argv += ["--generations", str(G), "--out", str(out), "--quiet"]
    original = sweeps.SweepPlan.run_chunk
    calls = []

    def killed(self, index):
        calls.append(index)
        if len(calls) == 2:
            (out / "checkpoints" / "group001-chunk00000.npz.tmp").write_bytes(b"\x00half")
            raise KeyboardInterrupt
        return original(self, index)

    monkeypatch.setattr(sweeps.SweepPlan, "run_chunk", killed)
    assert sweep.main(argv) == 130
    assert "--resume" in capsys.readouterr().err
    assert sorted(p.name for p in (out / "checkpoints").glob("*.npz")) == [
        "group000-chunk00000.npz"
    ]
    assert not (out / "sweep.csv").exists()
    monkeypatch.setattr(sweeps.SweepPlan, "run_chunk", original)
    with pytest.raises(SystemExit) as err:  # an --out holding a sweep needs --overwrite
        sweep.main(argv)
    assert err.value.code == 2
    assert sweep.main(["--resume", str(out), "--quiet"]) == 0
    assert _read_csv(out / "sweep.csv") == _read_csv(must_show / "sweep.csv")
    for key in ("best_cost", "gen_mean", "seed"):
        np.testing.assert_array_equal(
            np.load(out / "history.npz")[key], np.load(must_show / "history.npz")[key]
        )
    assert (out / "summary.json").read_text() == (must_show / "summary.json").read_text()


def test_cli_alpha_gamma_with_strategy_lacking_gamma(tmp_path, monkeypatch, capsys):
    """The documented alpha x gamma sweep over EDA_Q and UMDA (which has no gamma).

    It used to crash in the heat map after all its compute. Also: the tables are
    written before any figure, a figure that fails is reported and skipped, and
    a --resume of the finished sweep rewrites the same tables.
    """
    out = tmp_path / "out"
    argv = ["--strategies", "edaq,umda", "--seeds", "2", "--alpha", "0.05,0.1"]
    argv += ["--gamma", "0.1,0.5", "--generations", str(G), "--out", str(out), "--quiet"]
    assert sweep.main(argv) == 0
    assert (out / "heatmap.png").stat().st_size > 0
    rows = _read_csv(out / "sweep.csv")
    assert len(rows) == 2 * 2 * 2 + 2 * 2  # EDA_Q: seeds x alpha x gamma; UMDA: seeds x alpha
    history = np.load(out / "history.npz")
    for i, r in enumerate(rows):  # a row points to its best gait in history.npz
        assert r["best_gait"] == f"history.npz:best_key_poses[{i}]"
    assert history["best_key_poses"].shape == (len(rows), 3, 6)
    gaits = {r["strategy"]: np.asarray(history["best_key_poses"][i]) for i, r in enumerate(rows)}
    problem = sweep.paper_problem()
    # The last UMDA row points to a gait of its cost (float32 rounding of a re-evaluation).
    np.testing.assert_allclose(
        float(problem.cost(jnp.asarray(gaits["umda"]))), float(rows[-1]["best_cost"]), rtol=1e-5
    )
    before = {f: (out / f).read_bytes() for f in ("sweep.csv", "summary.json")}

    def broken(*args, **kwargs):
        raise RuntimeError("no display\nat all")

    (out / "heatmap.png").unlink()
    monkeypatch.setattr(sweep_outputs, "draw_heatmap", broken)
    capsys.readouterr()
    assert sweep.main(["--resume", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "edaq_jax.sweep: warning: heatmap.png not drawn (RuntimeError: no display at all)"
    ]
    assert not (out / "heatmap.png").exists()
    assert (out / "convergence.png").stat().st_size > 0
    assert {f: (out / f).read_bytes() for f in before} == before


def _config(tmp_path: Path, text: str) -> str:
    path = tmp_path / "grid.toml"
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--alpha", "0"], "edaq.alpha: 0.0; allowed: a value in (0, 1]"),
        (["--alpha", "1.5"], "edaq.alpha: 1.5; allowed: a value in (0, 1]"),
        (["--gamma", "-0.1"], "edaq.gamma: -0.1; allowed: a value in [0, 1]"),
        (["--alpha", "0.1,,0.2"], "no empty item"),
        (["--alpha", "x"], "alpha: 'x'; allowed: a number"),
        (["--strategies", "edaq,foo"], "strategies: 'foo' (not a strategy); allowed: edaq,"),
        (["--seeds", "0"], "seeds: '0'; allowed: a count"),
        (["--seeds", "5:5"], "seeds: '5:5'"),
        (
            ["--population-size", "16", "--num-elites", "16"],
            "edaq.num_elites: 16; allowed: 1 <= num_elites < population_size = 16",
        ),
        (
            ["--strategies", "umda", "--gamma", "0.1,0.5"],
            "gamma: [0.1, 0.5] (not a hyperparameter of any selected strategy)",
        ),
        (["--seeds", "100000000", "--alpha", "0.1,0.2"], "host memory"),
        # 10,000 runs: their per-run summaries (kept over every chunk) dominate
        # the one chunk and the devices' fixed buffers, so the limit sits between
        # the smallest chunk's need and the whole sweep's on one device or two.
        (["--seeds", "10000", "--max-memory-gb", "0.0075"], "pass --chunk-size <="),
        (["--heatmap", "alpha"], "heatmap: 'alpha'; allowed: two different"),
        (["--resume", "NOWHERE"], "resume: "),
        (["--config", "CONFIG:beta = [0.1]"], "config.beta"),
        (["--config", "CONFIG:alpha = [0.1, 0.0]"], "edaq.alpha: 0.0; allowed: "),
        (
            ["--config", "CONFIG:[grid]\nepsilon = 2.0"],
            "edaq.epsilon: 2.0; allowed: a value in [0, 1]",
        ),
        (["--config", "CONFIG:not toml {"], "allowed: valid TOML or JSON"),
    ],
)
def test_cli_bad_input(tmp_path, capsys, argv, needle):
    out = tmp_path / "out"
    argv = [
        _config(tmp_path, a.removeprefix("CONFIG:")) if a.startswith("CONFIG:") else a for a in argv
    ]
    argv = [str(tmp_path / "nowhere") if a == "NOWHERE" else a for a in argv]
    extra = [] if "--resume" in argv else ["--out", str(out), "--generations", str(G)]
    with pytest.raises(SystemExit) as err:
        sweep.main([*argv, *extra, "--quiet"])
    assert err.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("edaq_jax.sweep: error: "), lines
    assert needle in lines[0]
    assert not out.exists()


def test_cli_bad_generations(tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        sweep.main(["--generations", "0", "--out", str(tmp_path / "out")])
    assert err.value.code == 2
    assert "generations: '0'; allowed: an integer >= 1" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_cli_refuses_existing_sweep_and_exit_status(tmp_path):
    """Through the real entry point: exit status 2, one stderr line, nothing touched."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "plan.json").write_text("{}")
    proc = subprocess.run(
        [sys.executable, "-m", "edaq_jax.sweep", "--seeds", "2", "--out", str(out)],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "already holds a sweep" in lines[0], proc.stderr
    assert sorted(p.name for p in out.iterdir()) == ["plan.json"]
    assert (out / "plan.json").read_text() == "{}"


def test_cli_config_file_and_flag_override(tmp_path):
    """A TOML config fills the grid; a flag replaces its key; nothing is written."""
    config = _config(
        tmp_path,
        'strategies = ["edaq", "umda"]\nseeds = "2:5"\ngenerations = 3\n'
        "[grid]\nalpha = [0.05, 0.2]\ngamma = [0.1, 0.5]\n",
    )
    out = tmp_path / "out"
    spec, groups, got_out, quiet = sweep.prepare(
        {"alpha": "0.1", "out": str(out)}, config_file=config
    )
    assert spec.strategies == ("edaq", "umda") and spec.seeds == range(2, 5)
    assert spec.grid == {"gamma": [0.1, 0.5], "alpha": [0.1]}
    assert [g.plan.num_runs for g in groups] == [3 * 2, 3]  # umda: no gamma
    assert [g.offset for g in groups] == [0, 6]
    np.testing.assert_array_equal(groups[1].plan.table.values["alpha"], 0.1)
    assert got_out == out and not out.exists() and not quiet
    json_config = tmp_path / "grid.json"
    json_config.write_text(json.dumps({"strategies": "random", "seeds": [4, 9], "generations": G}))
    spec, groups, _, _ = sweep.prepare({"out": str(out)}, config_file=str(json_config))
    assert spec.seeds == (4, 9) and groups[0].plan.table.fields == ()


def test_cli_names_the_edaq_reading_in_every_output(tmp_path, capsys):
    """Must show (issue 30): ``--strategies edaq`` runs the default reading and says
    which in plan.json, summary.json, sweep.csv, the closing table and the figures."""
    import dataclasses

    from edaq_jax.strategies.edaq import DEFAULT_VARIANT, READINGS

    out = tmp_path / "A"
    argv = ["--strategies", "edaq", "--seeds", "2", "--generations", "5", "--out", str(out)]
    assert sweep.main(argv) == 0
    printed = capsys.readouterr().out
    reading = dataclasses.asdict(READINGS[DEFAULT_VARIANT])
    plan = json.loads((out / "plan.json").read_text())
    assert plan["strategy_settings"]["edaq"]["variant"] == DEFAULT_VARIANT == "pooled"
    assert plan["strategy_settings"]["edaq"]["reading"] == reading
    (config,) = json.loads((out / "summary.json").read_text())["configurations"]
    assert config["label"] == "EDA_Q (pooled)"
    assert config["settings"] == plan["strategy_settings"]["edaq"]
    rows = _read_csv(out / "sweep.csv")
    assert [r["reading"] for r in rows] == ["pooled", "pooled"]
    (line,) = [x for x in printed.splitlines() if x.startswith("EDA_Q")]
    assert line.startswith("EDA_Q (pooled) ")
    # Another reading by name, beside the default: each labelled as it ran.
    from edaq_jax.cli.sweep_spec import strategy_settings

    assert strategy_settings("edaq:literal")["reading"] == dataclasses.asdict(READINGS["literal"])
    assert strategy_settings("edaq:literal")["variant"] == "literal"


def test_cli_draws_the_reading_in_figure_titles(tmp_path, monkeypatch):
    from edaq_jax.cli import sweep_outputs
    from edaq_jax.cli.sweep_spec import resolve_spec

    titles = []

    def keep(fig, path, **kwargs):
        titles.extend(ax.get_title() for ax in fig.axes)

    monkeypatch.setattr(sweep_outputs, "save_figure", keep)
    spec, _ = resolve_spec({"strategies": ["edaq", "edaq:literal"], "seeds": 2, "generations": 2})
    from types import SimpleNamespace

    groups = [SimpleNamespace(strategy_name=n, sizes={}) for n in spec.strategies]
    history = {"best_cost": np.ones((2, 2), np.float32)}
    table = SimpleNamespace(configuration=np.zeros(2, int), values={}, fields=())
    results = [SimpleNamespace(history=history, table=table, best_cost=np.ones(2)) for _ in groups]
    sweep_outputs.draw_convergence(tmp_path / "c.png", spec, groups, results)
    assert titles[0].startswith("EDA_Q (pooled) (") and titles[1].startswith("EDA_Q (literal) (")
