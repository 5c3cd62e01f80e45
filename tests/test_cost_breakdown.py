"""experiments/cost_breakdown.py at a tiny size: its outputs, not its timings."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "experiments"))
import cost_breakdown  # noqa: E402

# The candidate's sin and cos are within 1e-7 of libm's; the cost amplifies
# that (its ZMP quotient), but by far less than this.
CANDIDATE_RTOL = 1e-3


def test_help_and_version_run_no_work(capsys):
    for flag in ("--help", "--version"):
        with pytest.raises(SystemExit) as stop:
            cost_breakdown.main([flag])
        assert stop.value.code == 0
    assert "cost_breakdown.py" in capsys.readouterr().out


def test_tiny_breakdown_writes_positive_finite_parts(tmp_path, capsys):
    argv = ["--population", "8", "--repeats", "1", "--profile-calls", "1"]
    argv += ["--parts", "sincos,vector-sincos", "--quiet", "--out", str(tmp_path)]
    assert cost_breakdown.main(argv) == 0
    result = json.loads((tmp_path / "cost_breakdown.json").read_text())
    assert {"rows", "floor_fraction", "load_start", "load_end", "profile_us_per_call"} <= set(
        result
    )
    assert [r["part"] for r in result["rows"]] == ["full", "sincos", "vector-sincos"]
    for row in result["rows"]:
        for key in ("time_s", "gaits_per_s", "flops_per_gait", "floor_fraction"):
            assert math.isfinite(row[key]) and row[key] > 0, (row["part"], key)
        assert math.isfinite(row["share"])
    full, ablation, candidate = result["rows"]
    # The stand-in has no libm sin or cos: XLA counts 12 transcendentals fewer per sample.
    assert ablation["transcendentals_per_gait"] < full["transcendentals_per_gait"]
    assert candidate["cost_max_relative_change"] < CANDIDATE_RTOL
    for key in ("floor_fraction", "sincos_per_s", "floor_evals_per_s"):
        assert math.isfinite(result[key]) and result[key] > 0, key
    assert result["profile_us_per_call"] and result["hlo_by_kind"]["transcendental"] > 0
    assert (tmp_path / "cost_breakdown.md").read_text() == capsys.readouterr().out


def test_stand_ins_are_undone_after_tracing():
    from edaq_jax.biped import cost
    from edaq_jax.biped import dynamics as dyn

    before = (cost.gait_terms, cost.joint_rows, dyn.chain_rows, dyn.double_support_rows)
    for part in cost_breakdown.PARTS:
        with cost_breakdown._patched(part):
            pass
    assert (cost.gait_terms, cost.joint_rows, dyn.chain_rows, dyn.double_support_rows) == before
