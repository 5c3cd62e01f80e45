"""experiments/edaq_readings.py and experiments/edaq_diagnosis.py at tiny sizes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

EXPERIMENTS = Path(__file__).parent.parent / "experiments"
sys.path.insert(0, str(EXPERIMENTS))
import edaq_diagnosis  # noqa: E402
import edaq_readings  # noqa: E402


def test_readings_tiny(tmp_path: Path) -> None:
    md = tmp_path / "results.md"
    md.write_text("# Results\n\nText another engineer wrote.\n")
    result = edaq_readings.run_readings(
        seeds=range(4),
        budgets=("paper",),
        problems=("chain-mirror",),
        strategies=("literal", "pooled", "umda"),
        out=tmp_path / "out",
        update_docs=md,
        log=lambda *_: None,
    )
    rows = {r["strategy"]: r for r in result["rows"]}
    assert set(rows) == {"literal", "pooled", "umda"}
    for name in ("literal", "pooled"):
        assert 0 <= rows[name]["p_less_holm"] <= 1 and 0 <= rows[name]["p_greater_holm"] <= 1
        assert rows[name]["p_less_holm"] >= rows[name]["p_less"]
    assert "p_less" not in rows["umda"]
    assert result["winner"] in ("literal", "pooled")
    text = md.read_text()
    assert text.startswith("# Results\n\nText another engineer wrote.")
    assert "<!-- readings:start -->" in text and "chain-mirror" in text
    saved = json.loads((tmp_path / "out" / "readings.json").read_text())
    assert saved["winner"] == result["winner"]
    assert (tmp_path / "out" / "readings.csv").read_text().count("\n") == 4


def test_holm_adjustment_against_hand_values() -> None:
    adjusted = edaq_readings._holm({"a": 0.01, "b": 0.04, "c": 0.03})
    assert adjusted == pytest.approx({"a": 0.03, "c": 0.06, "b": 0.06})


def test_diagnosis_tiny(tmp_path: Path) -> None:
    results = edaq_diagnosis.run_diagnosis(
        ["literal"], ["paper"], [0, 1], generations=3, out=tmp_path, figure=tmp_path / "d.png"
    )
    h = results[("paper", "literal")]
    assert h["marginal_entropy"].shape == (2, 3, 3)
    assert h["conditional_entropy"].shape == (2, 3, 2)
    assert np.all((h["share_lowered"] >= 0) & (h["share_lowered"] <= 1))
    assert np.all(h["marginal_entropy"] <= np.log(20) + 1e-5)
    assert (tmp_path / "d.png").stat().st_size > 1000
    assert "paper/literal" in json.loads((tmp_path / "diagnosis.json").read_text())


@pytest.mark.parametrize("script", ["edaq_readings.py", "edaq_diagnosis.py"])
def test_help_runs_nothing(script: str, tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, str(EXPERIMENTS / script), "--help"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=120,
    )
    assert proc.returncode == 0 and "--update-docs" in proc.stdout
    assert not list(tmp_path.iterdir()), "--help wrote nothing"
