"""The sweep command's outputs streamed from its chunk files (issue 32, deliverable 4).

history.npz written chunk by chunk equals the concatenation of every run's
histories that the command wrote before (same arrays, dtypes, shapes and
.npy bytes), summary.json, sweep.csv and the convergence quartiles do not
change, the writing's memory does not grow with the runs beyond their
per-run numbers, and ``plan_sweep(keep_histories=False)`` counts exactly that.

The sweeps here are planned for real (``build_groups``) and filled with made-up
results, so nothing compiles: what is under test is the host side.
"""

from __future__ import annotations

import dataclasses
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest

from edaq_jax.cli import sweep_history, sweep_outputs
from edaq_jax.cli.sweep_spec import METRICS, build_groups, resolve_spec
from edaq_jax.search.sweeps import SweepResult, merge_results, plan_sweep


def _spec(seeds: int, generations: int, chunk_size: int, strategies=("edaq", "random")):
    values = {
        "strategies": list(strategies),
        "seeds": seeds,
        "generations": generations,
        "chunk_size": chunk_size,
    }
    if "edaq" in strategies:  # a grid for EDA_Q; random search has no hyperparameter
        values["alpha"] = [0.1, 0.2]
    spec, _ = resolve_spec(values)
    return spec, build_groups(spec)


def _fake_chunks(groups, folder: Path, seed: int = 0) -> tuple[list, list[list[Path]]]:
    """Made-up chunk results of every group, saved as the command saves them;
    (each group's merged result with histories, each group's chunk files)."""
    rng = np.random.default_rng(seed)
    merged, files = [], []
    for gi, g in enumerate(groups):
        plan = g.plan
        parts, paths = [], []
        # EDA_Q's tell adds transfer_entropy; the other strategies lack it (NaN rows).
        names = [*METRICS, "transfer_entropy"] if g.strategy_name == "edaq" else list(METRICS)
        for ci in range(plan.num_chunks):
            table = plan.table.take(plan.chunk_slice(ci))
            n, gens = len(table), plan.num_generations
            history = {m: rng.normal(size=(n, gens)).astype(np.float32) for m in names}
            best = np.minimum.accumulate(rng.uniform(1, 2, (n, gens)), axis=1).astype(np.float32)
            best[0, :2] = np.inf  # a run without a finite cost early on
            history["best_cost"] = best
            part = SweepResult(
                table=table,
                best_cost=best[:, -1].copy(),
                best_key_poses=rng.normal(size=(n, 3, 6)).astype(np.float32),
                feasible=rng.uniform(size=n) < 0.5,
                zmp_margin_min_m=rng.normal(size=n).astype(np.float32),
                peak_torque_nm=rng.uniform(size=n).astype(np.float32),
                history=history,
                num_generations=gens,
                population_size=int(plan.strategy.population_size),
            )
            path = folder / f"group{gi:03d}-chunk{ci:05d}.npz"
            part.save(path)
            parts.append(part)
            paths.append(path)
        merged.append(merge_results(parts))
        files.append(paths)
    return merged, files


def _no_figures(monkeypatch):
    monkeypatch.setattr(sweep_outputs, "draw_convergence", lambda *a, **k: None)
    monkeypatch.setattr(sweep_outputs, "draw_heatmap", lambda *a, **k: False)


def _per_run(results):
    return [dataclasses.replace(r, history={}) for r in results]


def test_streamed_history_equals_the_concatenation(tmp_path, monkeypatch):
    _no_figures(monkeypatch)
    spec, groups = _spec(seeds=5, generations=4, chunk_size=3)
    # EDA_Q: 5 seeds x 2 alphas in 4 chunks of 3; random search: 5 runs in 2.
    assert [g.plan.num_chunks for g in groups] == [4, 2]
    (tmp_path / "chunks").mkdir()
    merged, files = _fake_chunks(groups, tmp_path / "chunks")
    streamed, whole = tmp_path / "streamed", tmp_path / "whole"
    streamed.mkdir(), whole.mkdir()
    sweep_outputs.write_outputs(streamed, spec, groups, _per_run(merged), history=files)
    sweep_outputs.write_outputs(whole, spec, groups, merged)

    # What write_outputs wrote before histories were streamed: np.savez of the
    # concatenation, NaN rows where a strategy lacks a metric.
    expected = {
        "run": np.concatenate(
            [g.offset + r.table.run_index for g, r in zip(groups, merged, strict=True)]
        ),
        "strategy": np.concatenate(
            [np.full(len(r), g.strategy_name) for g, r in zip(groups, merged, strict=True)]
        ),
        "seed": np.concatenate([r.table.seeds for r in merged]).astype(np.int64),
    }
    for m in [*METRICS, "transfer_entropy"]:
        expected[m] = np.concatenate(
            [r.history.get(m, np.full((len(r), 4), np.nan, np.float32)) for r in merged]
        )
    expected["best_key_poses"] = np.concatenate([r.best_key_poses for r in merged])
    np.savez(tmp_path / "old.npz", **expected)

    old = zipfile.ZipFile(tmp_path / "old.npz")
    for out in (streamed, whole):
        new = zipfile.ZipFile(out / "history.npz")
        assert new.namelist() == old.namelist()
        for name in old.namelist():  # the .npy bytes: header (dtype, shape) and data
            assert new.read(name) == old.read(name), name
        with np.load(out / "history.npz") as h:
            assert h["best_cost"].shape == (15, 4) and h["best_cost"].dtype == np.float32
    for name in ("summary.json", "sweep.csv"):
        assert (streamed / name).read_bytes() == (whole / name).read_bytes()
    assert not list(streamed.glob(".*.tmp"))  # the temporary .npy files are gone


def test_convergence_quartiles_by_generation_are_bitwise(tmp_path):
    spec, groups = _spec(seeds=7, generations=5, chunk_size=4)
    (tmp_path / "chunks").mkdir()
    merged, files = _fake_chunks(groups, tmp_path / "chunks", seed=3)
    per_run = {
        "run": np.arange(sum(len(r) for r in merged)),
        "strategy": np.array(["x"] * sum(len(r) for r in merged)),
        "seed": np.zeros(sum(len(r) for r in merged), np.int64),
        "best_key_poses": np.concatenate([r.best_key_poses for r in merged]),
    }
    curves = sweep_history.write_history(
        tmp_path / "history.npz", groups, _per_run(merged), files, per_run
    )
    reference = sweep_history.ConvergenceCurves.in_memory(groups, merged)
    assert len(curves) == len(reference) == 3  # EDA_Q at two alphas, random search
    for i in range(len(reference)):
        for got, want in zip(curves[i], reference[i], strict=True):
            assert got.dtype == want.dtype == np.float64
            np.testing.assert_array_equal(got, want)


def _writing_peak(tmp_path: Path, seeds: int, monkeypatch) -> tuple[int, int, list]:
    """tracemalloc peak of write_outputs (figures left out) for a sweep of ``seeds``."""
    _no_figures(monkeypatch)
    spec, groups = _spec(seeds, generations=200, chunk_size=50, strategies=("random",))
    folder = tmp_path / f"s{seeds}"
    (folder / "chunks").mkdir(parents=True)
    merged, files = _fake_chunks(groups, folder / "chunks")
    history_bytes = sum(v.nbytes for r in merged for v in r.history.values())
    results = _per_run(merged)
    del merged
    tracemalloc.start()
    try:
        sweep_outputs.write_outputs(folder, spec, groups, results, history=files)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak, history_bytes, groups


def test_writing_memory_does_not_grow_with_the_histories(tmp_path, monkeypatch):
    small, small_history, _ = _writing_peak(tmp_path, 100, monkeypatch)
    large, large_history, groups = _writing_peak(tmp_path, 1000, monkeypatch)
    assert large_history == 10 * small_history  # 1000 runs x 200 generations x 5 metrics: 4 MB
    # Holding the histories would make the peak grow ~10x with them; streamed,
    # it grows by the runs' per-run numbers only.
    assert large < 2.5 * small, (small, large)
    assert large < large_history / 4, (large, large_history)
    # The up-front estimate covers it: summaries of every run and one chunk's histories.
    memory = groups[0].plan.memory
    chunk = groups[0].plan.chunk_size
    runs = sum(g.plan.num_runs for g in groups)
    estimate = runs * memory.per_run_summary_bytes + 2 * chunk * memory.per_run_bytes
    assert large < estimate, (large, estimate)


def test_plan_counts_summaries_and_one_chunk_when_histories_stream():
    _, groups = _spec(seeds=1, generations=1000, chunk_size=100, strategies=("random",))
    plan = groups[0].plan
    memory = plan.memory
    # Kept per run: no history in it, so it does not grow with the generations.
    assert memory.per_run_summary_bytes < 1024 < memory.per_run_bytes
    _, groups_g10 = _spec(seeds=1, generations=10, chunk_size=100, strategies=("random",))
    assert groups_g10[0].plan.memory.per_run_summary_bytes == memory.per_run_summary_bytes
    runs = 100_000
    summaries = runs * memory.per_run_summary_bytes
    # A limit the histories of every run exceed, and summaries + a chunk fit.
    limit = summaries + 2 * 100 * memory.per_run_bytes + 100 * memory.per_run_bytes
    limit += plan.memory.device_bytes(100, 1) * len(plan.devices)
    assert runs * memory.per_run_bytes > limit
    args = (plan.strategy, plan.problem, runs, None, 1000)
    kwargs = {"chunk_size": 100, "max_memory_bytes": limit, "devices": plan.devices[:1]}
    with pytest.raises(ValueError, match="split it"):
        plan_sweep(*args, **kwargs)
    streamed = plan_sweep(*args, keep_histories=False, **kwargs)
    assert streamed.num_chunks == 1000
    # A chunk whose histories do not fit beside the summaries is refused, naming one that does.
    with pytest.raises(ValueError, match="chunk_size <= "):
        plan_sweep(*args, keep_histories=False, **{**kwargs, "chunk_size": 10_000})


def test_the_command_plans_with_streamed_histories(tmp_path):
    """build_groups (the command's plan) checks the streamed estimate: a sweep whose
    histories alone exceed --max-memory-gb runs in chunks."""
    values = {"strategies": ["random"], "seeds": 20_000, "generations": 1000, "chunk_size": 50}
    big, _ = resolve_spec({**values, "max_memory_gb": 0.2})
    (group,) = build_groups(big)
    assert group.plan.num_runs * group.plan.memory.per_run_bytes > 0.2 * 2**30
    assert group.plan.num_chunks == 400


def test_temporary_files_are_named_as_the_atomic_writers(tmp_path):
    """So those a killed sweep leaves are removed when its folder is next locked."""
    from edaq_jax.io import rundir

    with sweep_history._temp_files(tmp_path / "history.npz", ["best_cost", "gen_best"]):
        names = [p.name for p in tmp_path.iterdir()]
    assert len(names) == 2
    assert all(rundir._TEMP.match(n)["name"] == "history.npz" for n in names), names
    assert not list(tmp_path.iterdir())
