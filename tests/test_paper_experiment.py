"""experiments/paper_experiment.py at tiny size: histories, table and doc block."""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "experiments"))

from paper_experiment import run_paper_experiment, summary_table, write_block  # noqa: E402


def test_paper_experiment_tiny(tmp_path):
    results = run_paper_experiment(num_seeds=2, num_generations=3)
    for r in results.values():
        h = r["best_cost"]
        assert h.shape == (2, 3)
        assert np.all(np.diff(h, axis=1) <= 0), "best-so-far must never increase"
    table = summary_table(results)
    assert "EDA_Q" in table and "UMDA" in table
    doc = tmp_path / "doc.md"
    doc.write_text("before\n<!-- paper:start -->\nold\n<!-- paper:end -->\nafter\n")
    write_block(str(doc), "paper", table)
    text = doc.read_text()
    assert "old" not in text and table in text and text.startswith("before")
    assert text.rstrip().endswith("after")
