"""experiments/compare_strategies.py and experiments/sensitivity.py at tiny sizes.

The comparison runs on the toy problem (every strategy compiles in seconds);
one sensitivity run uses the paper's gait problem, the full-size default.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

TESTS = Path(__file__).parent
sys.path.insert(0, str(TESTS))
sys.path.insert(0, str(TESTS.parent / "experiments"))
import _cli  # noqa: E402
import compare_strategies  # noqa: E402
import sensitivity  # noqa: E402
from toy_problem import ToyProblem  # noqa: E402

TOY = ToyProblem()
BASELINES = ("edaq", "umda", "random", "gaussian", "cmaes")
OUTSIDE = "# Results\n\nText another engineer wrote.\n"


def _block(text: str, start: str, end: str) -> str:
    assert text.count(start) == 1 and text.count(end) == 1
    return text[text.index(start) + len(start) : text.index(end)]


@pytest.fixture(scope="module")
def compare(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    md = out / "results.md"
    md.write_text(OUTSIDE)
    result = compare_strategies.run_compare(
        num_seeds=4,
        num_generations=10,
        population_size=16,
        out_dir=out,
        strategies=BASELINES,
        problem=TOY,
        results_md=md,
    )
    return result, md


def test_compare_stats(compare):
    result, _ = compare
    assert list(result.stats) == list(BASELINES)
    for name, s in result.stats.items():
        assert s["n"] == 4 and s["evaluations"] == 160
        assert s["q25"] <= s["median"] <= s["q75"]
        assert 0.0 <= s["feasible_fraction"] <= 1.0
        assert 0.0 < s["fig7_ratio_median"] <= 1.0  # best so far never increases
        o = result.outcomes[name]
        assert o.history.shape == (4, 10) and np.all(np.diff(o.history, axis=1) <= 0)
        np.testing.assert_array_equal(o.history[:, -1], o.best_cost)
        if name == "edaq":
            assert s["mannwhitney_p"] is None
        else:
            assert 0.0 <= s["mannwhitney_p"] <= 1.0


def test_compare_table_and_figures(compare, tmp_path):
    result, md = compare
    text = md.read_text()
    assert text.startswith(OUTSIDE)
    block = _block(text, compare_strategies.START, compare_strategies.END)
    assert block.strip() == result.markdown.strip()
    assert "run_compare(4, 10, 16)" in block
    for name in BASELINES:
        assert f"| {compare_strategies.LABELS[name]} |" in block
    assert all(f.stat().st_size > 0 for f in result.figures) and len(result.figures) == 2
    # A second write replaces the block only.
    compare_strategies.write_block(
        md, compare_strategies.START, compare_strategies.END, "new\n", "unused"
    )
    again = md.read_text()
    assert (
        again.startswith(OUTSIDE)
        and _block(again, compare_strategies.START, compare_strategies.END) == "\nnew\n"
    )


def test_comparison_cmaes_is_reproducible():
    """CMA-ES through optimize_sweep: the same seed gives the same run; samples in bounds."""
    from edaq_jax.search import sweeps
    from edaq_jax.search.sweeps import optimize_sweep

    s = sweeps.make_strategy("cmaes", TOY, 16)
    # optimize_sweep refuses a repeated seed: the same seed in two sweeps.
    a, b = (optimize_sweep(s, TOY, [3], None, 10) for _ in range(2))
    np.testing.assert_array_equal(a.best_cost, b.best_cost)
    assert np.all(a.best_key_poses >= TOY.lower) and np.all(a.best_key_poses <= TOY.upper)
    assert np.all(np.isfinite(a.history["entropy"]))


def test_compare_rejects_unknown_strategy():
    with pytest.raises(ValueError, match="strategies"):
        compare_strategies.run_compare(strategies=("edaq", "nope"), problem=TOY)


def test_strategy_list_is_extensible():
    assert set(BASELINES) <= set(compare_strategies.STRATEGY_RUNNERS)
    assert ("edaq+refine" in compare_strategies.STRATEGY_RUNNERS) == (
        compare_strategies.hybrid_available()
    )


def test_sensitivity_toy(tmp_path):
    md = tmp_path / "results.md"
    md.write_text(OUTSIDE)
    result = sensitivity.run_sensitivity(
        num_seeds=4,
        alphas=(0.05, 0.2),
        gammas=(0.0, 0.5),
        weights=((0.5, 0.5), (0.8, 0.2)),
        num_generations=5,
        out_dir=tmp_path,
        problem=TOY,
        results_md=md,
    )
    assert len(result.cells) == 8 and all(c["n"] == 4 for c in result.cells)
    assert len(result.sweep) == 32
    stats = result.stats
    assert stats["cells"] == 8 and stats["seeds_per_cell"] == 4
    assert 0.0 <= stats["kruskal_cells"]["p"] <= 1.0
    assert set(stats["factors"]) == {"alpha", "gamma", "weights"}
    assert stats["cell_median_min"] <= stats["median_of_cell_medians"] <= stats["cell_median_max"]
    text = md.read_text()
    assert text.startswith(OUTSIDE)
    block = _block(text, sensitivity.START, sensitivity.END)
    assert "run_sensitivity(4" in block and "Kruskal-Wallis" in block
    assert block.count("\n| 0.") >= 8  # one row per cell
    assert result.figures[0].stat().st_size > 0


def test_sensitivity_paper_problem_smoke():
    """The default problem (the paper's gait), the smallest size."""
    result = sensitivity.run_sensitivity(num_seeds=2, num_generations=2)
    assert len(result.cells) == 2
    assert np.all(np.isfinite(result.sweep.best_cost))
    assert "paper problem" in result.markdown


# --------------------------------------------------------------------------- command lines

SCRIPTS = sorted(
    p.name for p in (TESTS.parent / "experiments").glob("*.py") if not p.name.startswith("_")
)


def _docs_snapshot() -> dict[str, bytes]:
    docs = TESTS.parent / "docs"
    return {str(p): p.read_bytes() for p in sorted(docs.rglob("*")) if p.is_file()}


def _run_script(script: str, flag: str, cwd: Path):
    """``experiments/<script> <flag>`` in a subprocess from ``cwd``; checks it wrote nothing."""
    import subprocess

    before = _docs_snapshot()
    proc = subprocess.run(
        [sys.executable, str(TESTS.parent / "experiments" / script), flag],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=cwd,
    )
    assert list(cwd.iterdir()) == []
    assert _docs_snapshot() == before
    return proc


@pytest.mark.parametrize("script", SCRIPTS)
def test_script_help_runs_nothing(script, tmp_path):
    """``--help`` prints the usage and exits 0 before any work (no file, no doc touched);
    every script has --out and --quiet."""
    proc = _run_script(script, "--help", tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage:") and "--out" in proc.stdout
    assert "--quiet" in proc.stdout


@pytest.mark.parametrize("script", SCRIPTS)
def test_script_bad_flag_is_one_line_and_exit_2(script, tmp_path):
    """An unknown flag: exit status 2, one error line on stderr, no traceback, nothing written."""
    proc = _run_script(script, "--no-such-flag", tmp_path)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2, proc.stderr
    # (A script with a required flag names that one first: argparse's order.)
    assert len(lines) == 1 and ": error: " in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""


def test_sensitivity_cli_small_out_records_its_command(tmp_path, capsys):
    """At small size with --out: the block and figure go to --out, the docs stay as they are,
    and the block names the command that made it (not the full-size one)."""
    before = _docs_snapshot()
    argv = ["--seeds", "2", "--alpha", "0.1", "--gamma", "0.1", "--weights", "0.5:0.5"]
    argv += ["--generations", "2", "--chunk-size", "2", "--out", str(tmp_path / "o")]
    assert sensitivity.main(argv) == 0
    block = (tmp_path / "o" / "sensitivity.md").read_text()
    assert "python experiments/sensitivity.py --seeds 2 --alpha 0.1" in block
    assert "1 cells x 2 seeds" in block
    assert (tmp_path / "o" / "sensitivity_heatmap.png").stat().st_size > 0
    assert _docs_snapshot() == before
    capsys.readouterr()
    with pytest.raises(SystemExit) as err:
        sensitivity.main(["--weights", "0.5"])
    assert err.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "w_f:w_g pairs" in lines[0]


@pytest.mark.parametrize("quiet", [False, True], ids=["bar", "quiet"])
def test_cli_progress_helpers_write_stderr_only_without_quiet(quiet, capsys):
    """experiments/_cli's bar (over a count and over an iterable), stage and phase
    write to stderr, and nothing at all under --quiet; echo writes exactly what
    print does to stdout either way; every script's parser has --quiet."""
    bar = _cli.bar(3, "cells", quiet)
    bar.set_postfix_str("cell 1")
    bar.update(1)
    _cli.echo("a line of the table")
    bar.update(2)
    bar.close()
    assert list(_cli.bar(["a", "b"], "seeds", quiet, unit="seed")) == ["a", "b"]
    _cli.stage(quiet)("drawing the figure ...")
    with _cli.phase("refining", "refine", quiet):
        pass
    captured = capsys.readouterr()
    assert captured.out == "a line of the table\n"
    if quiet:
        assert captured.err == ""
    else:
        assert "cells" in captured.err and "3/3" in captured.err and "cell 1" in captured.err
        assert "2/2" in captured.err and "drawing the figure ...\n" in captured.err
    p = _cli.parser("x.py", "x", None)
    assert p.parse_args(["--quiet"]).quiet and not p.parse_args([]).quiet


# Each script's --quiet at its small size is checked where it already runs:
# tests/test_docs_commands.py passes --quiet to every documented experiments/
# command and finds no bar on its stderr (a separate run of every script here
# added about ten minutes to the whole suite).


def test_output_gaps_finds_the_longest_silence_on_a_terminal(tmp_path, capsys):
    """experiments/output_gaps.py: the command sees a terminal (so bars and ticking
    lines show as for a user), a bar's redraw counts as a write, and the longest gap
    is the known sleep after the text written before it; --limit turns it into exit 1."""
    import output_gaps

    code = (
        "import os, sys, time; print('tty', os.isatty(1), os.isatty(2), flush=True); "
        "[(sys.stderr.write(f'\\rbar {i}'), sys.stderr.flush(), time.sleep(0.1))"
        " for i in range(5)]; "
        "print('\\nbefore the gap', flush=True); time.sleep(1.0); print('after')"
    )
    result = output_gaps.measure([sys.executable, "-c", code])
    assert result["exit_status"] == 0
    assert result["writes"] >= 7  # the tty line, five redraws, the two lines (some may merge)
    assert result["longest_gap_s"] >= 0.95  # the sleep; every other pause is 0.1 s
    assert result["text_before_gap"] == "before the gap"
    argv = ["--command", f"{sys.executable} -c {code!r}", "--limit", "0.5", "--out", str(tmp_path)]
    assert output_gaps.main(argv) == 1
    assert "over 0.5 s" in capsys.readouterr().out
    assert "longest silence" in (tmp_path / "output_gaps.md").read_text()
    code = "import os, time; print(os.isatty(1), os.isatty(2), flush=True); time.sleep(1.0)"
    tty = output_gaps.measure([sys.executable, "-c", code])
    assert tty["text_before_gap"] == "True True"
    # The terminal has a size: tqdm draws nothing into a new pseudo-terminal's 0 columns,
    # and the run's ticking phase line (one redraw a second) would read as silence.
    code = (
        "import time; from edaq_jax.io.progress import phase\n"
        "with phase('m', 'ticking', True): time.sleep(2.5)"
    )
    ticks = output_gaps.measure([sys.executable, "-c", code])
    assert ticks["exit_status"] == 0 and ticks["writes"] >= 3, ticks
    assert any(g["text_before"].startswith("ticking: 00:0") for g in ticks["longest_gaps"]), ticks
