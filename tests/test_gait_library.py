"""experiments/gait_library.py: the period rules, its input checks and a tiny library.

The tiny library (two searched step lengths and one beyond the legs' reach,
the walking preset at 80 x 2 with 2 refinement steps and 3 polish
iterations, 3-step replays, a one-rung push ladder) is ``long``: its compiles
take minutes on a loaded 2-core machine.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).parent
sys.path.insert(0, str(TESTS.parent / "experiments"))
import gait_library  # noqa: E402

from edaq_jax.io.config import ConfigError  # noqa: E402

TINY = {"population_size": 80, "generations": 2, "refine_steps": 2, "polish_iterations": 3}
_PERIOD_TOL = 1e-12  # float arithmetic of one product and one quotient


def test_period_rules():
    """constant keeps the reference period; walk-ratio keeps step x period."""
    assert gait_library.period_for(0.3, "constant", 0.15, 1.0) == 1.0
    for step in (0.1, 0.15, 0.3):
        period = gait_library.period_for(step, "walk-ratio", 0.15, 1.0)
        assert abs(step * period - 0.15) < _PERIOD_TOL
    with pytest.raises(ValueError, match="period_rule"):
        gait_library.period_for(0.2, "froude", 0.15, 1.0)


def test_reach_limit_is_the_legs_and_the_foothold_boxes():
    robot = {"model": {}, "gait": {}, "weights": {}}
    assert gait_library.reach_limit_m(robot) == pytest.approx(2 * 0.16 + 2 * 0.01)
    robot["model"] = {"thigh_length_m": 0.1}
    assert gait_library.reach_limit_m(robot) == pytest.approx(2 * 0.18 + 2 * 0.01)


@pytest.mark.parametrize(
    "argv, field",
    [
        (["--step-lengths", "0.3,0.2"], "step_lengths"),
        (["--step-lengths", "0.1,abc"], "step_lengths"),
        (["--step-lengths", "0,0.2"], "step_lengths"),
        (["--step-lengths", "0.1001,0.1004"], "step_lengths"),  # one gait name
        (["--pushes", "0.5,0.2"], "pushes"),
        (["--seeds", "0"], "seeds"),
        (["--steps", "0"], "steps"),
        (["--period-rule", "froude"], "period_rule"),
        (["--population-size", "1"], "population_size"),
    ],
)
def test_bad_input_is_one_line_naming_the_field(argv, field, tmp_path, capsys):
    """Exit 2, one line on stderr naming the field and what is allowed, nothing written."""
    out = tmp_path / "lib"
    with pytest.raises(SystemExit) as exc:
        gait_library.main([*argv, "--out", str(out), "--quiet"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and field in lines[0] and "allowed" in lines[0], err
    assert "Traceback" not in err
    assert not out.exists()


def test_an_existing_library_is_kept_without_overwrite(tmp_path, capsys):
    """A library.json in --out is refused before any work (one line), and left as it was."""
    out = tmp_path / "lib"
    out.mkdir()
    (out / gait_library.LIBRARY_FILE).write_text("{}\n")
    with pytest.raises(SystemExit) as exc:
        gait_library.main(["--step-lengths", "0.15", "--out", str(out), "--quiet"])
    assert exc.value.code == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and "out" in lines[0] and "--overwrite" in lines[0]
    assert sorted(p.name for p in out.iterdir()) == [gait_library.LIBRARY_FILE]
    assert (out / gait_library.LIBRARY_FILE).read_text() == "{}\n"


def test_run_overrides_outside_the_run_fields_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="run_overrides.seed"):
        gait_library.run_gait_library((0.15,), tmp_path / "lib", {"seed": 3})
    assert not (tmp_path / "lib").exists()


@pytest.fixture(scope="module")
def tiny_library(tmp_path_factory):
    out = tmp_path_factory.mktemp("gait_library") / "lib"
    library = gait_library.run_gait_library(
        (0.15, 0.2, 0.4), out, TINY, num_steps=3, pushes_ns=(0.5,), command="tiny"
    )
    return out, library


@pytest.mark.long
def test_tiny_library_files(tiny_library):
    """library.json's fields per gait, the named keyframes, the figure and the table."""
    mujoco = pytest.importorskip("mujoco")
    out, library = tiny_library
    on_disk = json.loads((out / gait_library.LIBRARY_FILE).read_text())
    assert on_disk == library
    assert library["period_rule"]["name"] == "constant"
    assert [g["id"] for g in library["gaits"]] == ["step_0.150m", "step_0.200m", "step_0.400m"]
    searched, unreachable = library["gaits"][:2], library["gaits"][2]
    assert unreachable["status"] == "unreachable" and "reach" in unreachable["note"]
    assert library["summary"]["searched"] == 2 and library["summary"]["unreachable"] == 1
    for g in searched:
        assert g["status"] == "searched"
        assert g["speed_m_s"] == pytest.approx(g["step_length_m"] / g["period_s"])
        assert g["gait"]["step_length_m"] == pytest.approx(g["step_length_m"])  # what the run used
        assert g["gait"]["period_s"] == pytest.approx(g["period_s"])
        assert len(g["key_poses_rad"]) == 3 and all(len(row) == 6 for row in g["key_poses_rad"])
        assert g["timing"]["key_pose_times_s"][0] == 0.0
        assert 0.0 < g["timing"]["double_support_share"] < 1.0
        assert isinstance(g["cost"], float) and isinstance(g["dense_feasible"], bool)
        margins = g["margins_scale_units"]
        assert set(margins["by_constraint"]) >= {"GC1", "ZC", "ZM", "SOLE", "TP"}
        assert margins["smallest"] == min(margins["by_constraint"].values())
        # The soft minimum is never above the true one: a violated check shows below 0.
        assert g["dense_feasible"] or margins["smallest"] < 0
        for mode in ("controller", "open_loop"):
            walk = g["walks"][mode]
            assert isinstance(walk["walked"], bool) and isinstance(walk["fell"], bool)
            assert walk["distance_ratio"] is not None and walk["foot_slip_max_m"] is not None
        push = g["walks"]["push_with_controller"]
        assert push["ladder_ns"] == [0.5]
        assert "forward_ns" in push and "backward_ns" in push
        assert (out / g["walks"]["replay_file"]).is_file()
        xml = (out / g["mjcf"]).read_text()
        m = mujoco.MjModel.from_xml_string(xml)
        names = [m.key(k).name for k in range(m.nkey)]
        assert names == [f"{g['id']}_{p}" for p in ("lift_off", "apex", "heel_strike")]
        assert names == g["keyframes"]
        assert list(m.key_time) == pytest.approx(g["timing"]["key_pose_times_s"])
    png = (out / gait_library.FIGURE_FILE).read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    table = (out / gait_library.TABLE_FILE).read_text()
    assert "| 0.15 |" in table and "unreachable" in table and "Command: `tiny`" in table


@pytest.mark.long
def test_tiny_library_is_not_replaced_without_overwrite(tiny_library):
    """Again without --overwrite: refused before any work; with it, the runs of the
    same settings are kept (not run again) and the library is written anew."""
    out, library = tiny_library
    with pytest.raises(ConfigError, match="overwrite"):
        gait_library.run_gait_library((0.15,), out, TINY, num_steps=3, pushes_ns=(0.5,))
    again = gait_library.run_gait_library(
        (0.15,), out, TINY, num_steps=3, pushes_ns=(0.5,), overwrite=True
    )
    (g,) = again["gaits"]
    assert g["run_time_s"] is None  # the earlier run was kept
    assert g["key_poses_rad"] == library["gaits"][0]["key_poses_rad"]
    (out / gait_library.LIBRARY_FILE).unlink()  # a library that stopped part way
    with pytest.raises(ConfigError, match="population_size = 80, not 96"):
        gait_library.run_gait_library((0.15,), out, {**TINY, "population_size": 96}, num_steps=3)
