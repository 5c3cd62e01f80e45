"""The benchmark runs and writes every key the docs quote (no timing assertions)."""

import json
import math
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "experiments"))

KEYS = (
    "evals_per_s",
    "floor_evals_per_s",
    "numpy_ratio",
    "paper_run_s",
    "compile_s",
    "sweep_runs_per_s",
    "sweep_command_ratio",
    "search_rate_vs_cost",
    "search_work",
    "edaq_vs_cmaes_overhead_ratio",
    "violation_ratio",
    "grad_populations",
    "grad_compile_s",
    "grad_ratio",
    "grad_ratio_flops",
)


def test_small_bench_writes_all_keys(tmp_path, monkeypatch, capsys):
    from bench import run_bench_small  # experiments/bench.py

    from edaq_jax.io import atomic as atomic_module

    written, atomic = [], atomic_module.write_bytes_atomic

    def recording(path, data):
        written.append(os.path.abspath(path))
        return atomic(path, data)

    monkeypatch.setattr(atomic_module, "write_bytes_atomic", recording)
    run_bench_small(str(tmp_path), progress=True)
    # The bar over the measurements, on stderr, counted to the last.
    from edaq_jax.cli.bench_tool import BENCH_CASES

    err = capsys.readouterr().err
    assert "bench: 100%" in err and f"{len(BENCH_CASES)}/{len(BENCH_CASES)}" in err
    assert BENCH_CASES[-1] in err
    # Every file through the one atomic writer (issue 18: bench.md, throughput.png).
    files = sorted(str(p) for p in tmp_path.rglob("*") if p.is_file())
    assert files == sorted(set(written)) and len(files) == 3
    result = json.loads((tmp_path / "bench.json").read_text())
    for key in KEYS:
        assert key in result, key
    assert set(result["evals_per_s"]) == {"float32", "float64"}
    for rates in result["evals_per_s"].values():
        assert all(r > 0 and math.isfinite(r) for r in rates.values())
    assert result["transcendentals_per_gait"] > 0
    assert 0 < result["floor_fraction"] and result["floor_population"] in (16, 64)
    # Gradient rows: one per population, keyed by it; the ratio of medians of
    # interleaved calls, and XLA's deterministic operation-count ratio.
    assert result["grad_populations"] == [16]
    for key in ("grad_compile_s", "grad_ratio", "grad_evals_per_s"):
        assert set(result[key]) == {"16"}, key
        assert all(v >= 0 and math.isfinite(v) for v in result[key].values()), key
    assert result["grad_ratio"]["16"] > 0
    assert result["grad_ratio_flops"] > 1  # a value-and-gradient also computes the value
    assert 0 < result["sweep_ask_tell_share"] <= 1
    # The sweep command against the bare vmap: one row, every phase timed.
    from edaq_jax.cli.bench_tool import SWEEP_PHASES

    assert result["sweep_command_ratio"] > 0 and result["sweep_command_runs"] == 4
    assert set(result["sweep_phases_s"]) == {"start", *SWEEP_PHASES, "other"}
    assert all(v >= 0 for v in result["sweep_phases_s"].values())
    assert "sweep command (4 paper-size EDA_Q runs" in (tmp_path / "bench.md").read_text()
    # The search's work against the cost's, a ratio per strategy measured in one process.
    assert set(result["search_rate_vs_cost"]) == {"umda"}
    assert all(r > 0 and math.isfinite(r) for r in result["search_rate_vs_cost"].values())
    assert result["search_work"]["lanes"] == 4
    assert "umda: rate of a run / the cost alone's (4 lanes" in (tmp_path / "bench.md").read_text()
    assert (tmp_path / "bench.md").read_text().startswith("| measurement |")
    assert (tmp_path / "throughput.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("bad", ["0", "-3"])
def test_bad_repeats_is_one_line_exit_2(tmp_path, bad):
    out = tmp_path / "o"
    proc = subprocess.run(
        [sys.executable, "-m", "edaq_jax.bench", "--repeats", bad, "--out", str(out)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1
    assert f"repeats: '{bad}'; allowed: an integer >= 1" in proc.stderr
    assert not out.exists()


@pytest.mark.parametrize("disable", [False, True], ids=["bar", "quiet"])
def test_case_counter_counts_without_asking_the_bar(disable):
    """CI, stop 34: under --quiet the bench died at its second measurement,
    asking a disabled tqdm for the postfix it never has."""
    import io

    from tqdm import tqdm

    from edaq_jax.cli.bench_tool import BENCH_CASES, case_counter

    stream = io.StringIO()
    bar = tqdm(total=len(BENCH_CASES), file=stream, disable=disable)
    case = case_counter(bar, BENCH_CASES)
    for _ in BENCH_CASES:
        case()
    bar.update(1)
    bar.close()
    assert bar.n == (0 if disable else len(BENCH_CASES))
    assert (stream.getvalue() == "") == disable
