"""Figures (edaq_jax.io.figures) and outputs for robots and replay (edaq_jax.io.export).

Figures: each is written as a valid, non-trivial PNG from a real report
(the paper problem at a mid-range pose) and a fake history.  Servo
trajectories: row count, continuity across the step boundary (where the legs
swap), passage through the key poses, the left/right mapping.  CSV, MJCF
replay and atomic JSON writes.
"""

from __future__ import annotations

import json
import os
import threading

import jax.numpy as jnp
import numpy as np
import pytest

from edaq_jax.biped.gait import GaitSpec, spline_eval, spline_operator
from edaq_jax.biped.mjcf import qpos_to_joint
from edaq_jax.biped.model import JOINT_NAMES
from edaq_jax.biped.problem import GaitProblem
from edaq_jax.io import export, figures, plotting

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# A figure with axes, curves and text is tens of kB; an empty canvas a few.
MIN_PNG_BYTES = 10_000
SERVO_HZ = 100.0
# Consecutive servo rows differ by at most max|dq/dt| * dt; 2 % covers the
# finite-difference estimate of the maximum speed on a 1e4-point grid.
SPEED_BOUND_SLACK = 1.02
# spline_eval reproduces the key poses up to float64 round-off (angles O(1) rad).
KEY_POSE_ATOL_DEG = 1e-10
# MJCF writes qpos with 17 significant digits: exact up to one ulp.
MJCF_QPOS_ATOL = 1e-14


@pytest.fixture(scope="module")
def problem():
    return GaitProblem.paper()


@pytest.fixture(scope="module")
def mid_pose(problem):
    return (problem.lower + problem.upper) / 2.0


@pytest.fixture(scope="module")
def key_poses(problem):
    """An asymmetric in-bounds gait: a wrong leg swap shows as a jump."""
    rng = np.random.default_rng(20060101)
    return rng.uniform(problem.lower, problem.upper)


@pytest.fixture(scope="module")
def reports(problem, mid_pose, key_poses):
    return problem.evaluate(key_poses), problem.evaluate(mid_pose)


def _assert_png(path, returned):
    assert returned == str(path)
    with open(path, "rb") as f:
        data = f.read()
    assert data[:8] == PNG_MAGIC
    assert len(data) > MIN_PNG_BYTES, len(data)


def _fake_history(num_generations: int = 100, runs: int | None = None):
    rng = np.random.default_rng(0)
    shape = (num_generations,) if runs is None else (runs, num_generations)
    gen = 1e3 * np.exp(-np.arange(num_generations) / 10.0) + 1.2 + rng.exponential(0.3, shape)
    if runs is not None:
        gen[:, 0] = np.inf  # a run with no finite sample yet
    return {
        "best_cost": np.minimum.accumulate(gen, axis=-1),
        "gen_best": gen,
        "entropy": np.ones(shape),
    }


# --------------------------------------------------------------------------
# Figures


def test_plot_zmp_writes_png(tmp_path, reports):
    _, mid = reports
    path = tmp_path / "zmp.png"
    _assert_png(path, figures.plot_zmp(mid, path, title="mid-range pose"))
    path = tmp_path / "zmp_default_title.png"
    _assert_png(path, figures.plot_zmp(mid, path))


def test_plot_torques_writes_png(tmp_path, reports, problem):
    before, after = reports
    path = tmp_path / "torques.png"
    limit = float(problem.model.torque_limit_nm)
    _assert_png(path, figures.plot_torques(before, after, path, limit))
    with pytest.raises(ValueError, match="torque_limit_nm"):
        figures.plot_torques(before, after, tmp_path / "bad.png", 0.0)


def test_plot_convergence_writes_png(tmp_path):
    path = tmp_path / "convergence.png"
    histories = {"EDA_Q": _fake_history(), "UMDA": _fake_history(runs=4)}
    _assert_png(path, figures.plot_convergence(histories, path))
    with pytest.raises(ValueError, match="best_cost"):
        figures.plot_convergence({"EDA_Q": {"entropy": np.ones(3)}}, tmp_path / "bad.png")
    with pytest.raises(ValueError, match="histories"):
        figures.plot_convergence({}, tmp_path / "bad.png")


def test_plot_convergence_with_a_refinement_phase(tmp_path):
    path = tmp_path / "convergence.png"
    history = _fake_history()
    g = len(history["best_cost"])
    best = np.linspace(history["best_cost"][-1], history["best_cost"][-1] / 2, 5)
    refinement = {"EDA_Q": (g + np.arange(1, 6) * 2.5, best)}
    _assert_png(path, figures.plot_convergence({"EDA_Q": history}, path, refinement=refinement))


def _contrast(a: float, b: float) -> float:
    """WCAG 2 contrast ratio of two relative luminances."""
    hi, lo = max(a, b), min(a, b)
    return (hi + 0.05) / (lo + 0.05)


def _luminance(rgba) -> float:
    c = [x / 12.92 if x <= 0.04045 else ((x + 0.055) / 1.055) ** 2.4 for x in rgba[:3]]
    return 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]


def test_heatmap_text_colour_has_the_better_contrast_on_every_colour():
    """Over viridis (the heat maps' map), the label colour is the one of higher contrast."""
    from matplotlib import colormaps

    cmap = colormaps["viridis"]
    for x in np.linspace(0.0, 1.0, 101):
        rgba = cmap(x)
        chosen = plotting.text_color_on(rgba)
        lum = _luminance(rgba)
        black, white = _contrast(lum, 0.0), _contrast(lum, 1.0)
        # Exact ties are impossible on this grid; the chosen colour wins.
        assert (black > white) == (chosen == "k"), (x, chosen, black, white)
        assert max(black, white) >= 4.5  # WCAG AA for text: legible on every cell
    assert plotting.text_color_on(cmap(0.0)) == "w" and plotting.text_color_on(cmap(1.0)) == "k"


def test_plot_gait_writes_png(tmp_path, reports, problem):
    for i, report in enumerate(reports):
        path = tmp_path / f"gait_{i}.png"
        _assert_png(path, figures.plot_gait(report, problem.model, path))


def test_figures_are_thread_safe(tmp_path, reports):
    """No pyplot state: figures drawn concurrently are all complete."""
    paths = [tmp_path / f"zmp_{i}.png" for i in range(4)]
    errors = []

    def draw(path, report):
        try:
            figures.plot_zmp(report, path)
        except Exception as err:  # reported below
            errors.append(err)

    threads = [threading.Thread(target=draw, args=(p, reports[i % 2])) for i, p in enumerate(paths)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for p in paths:
        _assert_png(p, str(p))


# --------------------------------------------------------------------------
# Servo trajectory

_COL = {name: i for i, name in enumerate(export.PHYSICAL_JOINT_NAMES)}
# Physical column of each JOINT_NAMES entry while the right leg stands (step 1).
_RIGHT_STANCE = {
    "stance_ankle": "right_ankle",
    "stance_knee": "right_knee",
    "stance_hip": "right_hip",
    "swing_hip": "left_hip",
    "swing_knee": "left_knee",
    "swing_ankle": "left_ankle",
}
_LEFT_STANCE = {
    k: v.replace("right", "LEFT").replace("left", "right").replace("LEFT", "left")
    for k, v in _RIGHT_STANCE.items()
}


def _max_speed_deg_s(key_poses, gait: GaitSpec) -> float:
    t = np.linspace(0.0, float(gait.period_s), 10_001)[:-1]
    q = np.degrees(spline_eval(key_poses, gait, t))
    return float(np.max(np.abs(np.diff(q, axis=0)))) / (t[1] - t[0])


@pytest.mark.parametrize("period_s", [1.0, 0.8])
def test_servo_trajectory_rows_and_times(key_poses, period_s):
    gait = GaitSpec(period_s=period_s)
    times, table = export.servo_trajectory(key_poses, gait, servo_hz=SERVO_HZ)
    n = round(2 * period_s * SERVO_HZ)
    assert times.shape == (n,) and table.shape == (n, 6)
    np.testing.assert_allclose(times, np.arange(n) / SERVO_HZ, rtol=0, atol=1e-15)
    assert np.all(np.isfinite(table))


@pytest.mark.parametrize("period_s", [1.0, 0.8])
def test_servo_trajectory_is_continuous_across_the_leg_swap(key_poses, period_s):
    gait = GaitSpec(period_s=period_s)
    _, table = export.servo_trajectory(key_poses, gait, servo_hz=SERVO_HZ)
    bound = SPEED_BOUND_SLACK * _max_speed_deg_s(key_poses, gait) / SERVO_HZ
    jumps = np.max(np.abs(np.diff(table, axis=0)), axis=1)
    boundary = round(period_s * SERVO_HZ) - 1  # rows boundary and boundary + 1 straddle T
    assert jumps[boundary] <= bound, (jumps[boundary], bound)
    assert np.max(jumps) <= bound, (np.max(jumps), bound)
    # Without the relabelling the boundary would jump by the left/right
    # difference of the pose at t = 0 (the test gait is asymmetric).
    first = np.degrees(key_poses[0])
    assert np.max(np.abs(first - first[::-1])) > 3 * bound


def test_servo_trajectory_passes_through_key_poses(key_poses):
    gait = GaitSpec.paper()
    _, table = export.servo_trajectory(key_poses, gait, servo_hz=SERVO_HZ)
    period = float(gait.period_s)
    for step, mapping in enumerate((_RIGHT_STANCE, _LEFT_STANCE)):
        for k, sample in enumerate(gait.key_pose_samples):
            row = round((step * period + sample * period / gait.num_samples) * SERVO_HZ)
            for j, name in enumerate(JOINT_NAMES):
                got = table[row, _COL[mapping[name]]]
                want = np.degrees(key_poses[k, j])
                assert abs(got - want) <= KEY_POSE_ATOL_DEG, (step, k, name, got, want)


def test_servo_trajectory_right_leg_stands_first(key_poses):
    _, table = export.servo_trajectory(key_poses, GaitSpec.paper())
    q0 = np.degrees(key_poses[0])
    np.testing.assert_allclose(
        table[0, [_COL["right_ankle"], _COL["right_knee"], _COL["right_hip"]]],
        q0[[0, 1, 2]],  # stance ankle, knee, hip
        atol=KEY_POSE_ATOL_DEG,
    )
    np.testing.assert_allclose(
        table[0, [_COL["left_hip"], _COL["left_knee"], _COL["left_ankle"]]],
        q0[[3, 4, 5]],  # swing hip, knee, ankle
        atol=KEY_POSE_ATOL_DEG,
    )


@pytest.mark.parametrize("bad", [0.0, -100.0, float("nan"), float("inf"), "fast"])
def test_servo_trajectory_rejects_bad_rate(key_poses, bad):
    with pytest.raises(ValueError, match="servo_hz"):
        export.servo_trajectory(key_poses, GaitSpec.paper(), servo_hz=bad)


def test_servo_trajectory_rejects_bad_key_poses():
    with pytest.raises(ValueError, match="key_poses"):
        export.servo_trajectory(np.zeros((3, 5)), GaitSpec.paper())
    with pytest.raises(ValueError, match="num_steps"):
        export.servo_trajectory(np.zeros((3, 6)), GaitSpec.paper(), num_steps=0)


# --------------------------------------------------------------------------
# Files


def test_trajectory_csv_header_rows_and_precision(tmp_path, key_poses):
    times, table = export.servo_trajectory(key_poses, GaitSpec.paper())
    path = tmp_path / "servo.csv"
    assert export.write_trajectory_csv(path, times, table) == str(path)
    lines = path.read_text().splitlines()
    assert lines[0] == (
        "time_s,left_hip_deg,left_knee_deg,left_ankle_deg,"
        "right_hip_deg,right_knee_deg,right_ankle_deg"
    )
    assert len(lines) == 1 + times.shape[0]
    back = np.loadtxt(path, delimiter=",", skiprows=1, dtype=np.float64)
    np.testing.assert_array_equal(back[:, 0], times)  # full precision: bit for bit
    np.testing.assert_array_equal(back[:, 1:], table)
    with pytest.raises(ValueError, match="table"):
        export.write_trajectory_csv(tmp_path / "bad.csv", times, table[:, :5])


def test_keyframes_csv(tmp_path, key_poses):
    path = tmp_path / "keys.csv"
    export.write_keyframes_csv(path, key_poses, GaitSpec.paper())
    lines = path.read_text().splitlines()
    assert lines[0].split(",")[:3] == ["key_pose", "sample", "time_s"]
    assert len(lines) == 4
    back = np.loadtxt(path, delimiter=",", skiprows=1)
    np.testing.assert_array_equal(back[:, 1], [0, 15, 17])
    np.testing.assert_array_equal(back[:, 3:], np.degrees(key_poses))


def test_replay_mjcf_loads_with_ns_keyframes(tmp_path, problem, key_poses):
    mujoco = pytest.importorskip("mujoco")
    gait = problem.gait
    path = tmp_path / "replay.xml"
    assert export.write_replay_mjcf(path, problem.model, key_poses, gait) == str(path)
    mj = mujoco.MjModel.from_xml_path(str(path))
    assert mj.nkey == gait.num_samples
    np.testing.assert_allclose(mj.key_time, np.arange(gait.num_samples) / gait.num_samples)
    # The samples of the spline: the operator (float64) applied to the key poses.
    op = spline_operator(gait.num_samples, gait.key_pose_samples)
    q = np.einsum("sjkl,kl->sj", op[0], key_poses)
    np.testing.assert_allclose(qpos_to_joint(mj.key_qpos), q, rtol=0, atol=MJCF_QPOS_ATOL)

    path = tmp_path / "replay_servo.xml"
    export.write_replay_mjcf(path, problem.model, key_poses, gait, servo_hz=SERVO_HZ)
    assert mujoco.MjModel.from_xml_path(str(path)).nkey == round(SERVO_HZ * gait.period_s)


def test_json_atomic_is_strict_and_leaves_no_temp_files(tmp_path):
    path = tmp_path / "result.json"
    obj = {
        "cost": float("nan"),
        "costs": [1.5, float("inf"), -float("inf")],
        "array": np.array([1.0, np.nan, 3.0]),
        "jax": jnp.asarray([0.5, jnp.nan]),
        "scalar": np.float32(2.0),
        "flag": np.bool_(True),
        "count": np.int64(3),
        "nested": {"t": (1, 2)},
    }
    assert export.write_json_atomic(path, obj) == str(path)
    assert sorted(os.listdir(tmp_path)) == ["result.json"]

    def refuse(name):
        raise AssertionError(f"non-strict JSON constant {name}")

    back = json.loads(path.read_text(), parse_constant=refuse)
    assert back == {
        "cost": None,
        "costs": [1.5, None, None],
        "array": [1.0, None, 3.0],
        "jax": [0.5, None],
        "scalar": 2.0,
        "flag": True,
        "count": 3,
        "nested": {"t": [1, 2]},
    }

    # A value JSON cannot hold: nothing written, the old file intact.
    with pytest.raises(TypeError):
        export.write_json_atomic(path, {"bad": object()})
    assert json.loads(path.read_text())["count"] == 3
    assert sorted(os.listdir(tmp_path)) == ["result.json"]


def test_write_bytes_atomic_cleans_up_on_failure(tmp_path):
    target = tmp_path / "occupied"
    target.mkdir()  # os.replace onto a folder fails after the temp file is written
    with pytest.raises(OSError):
        export.write_bytes_atomic(target, b"data")
    assert sorted(os.listdir(tmp_path)) == ["occupied"]
    assert os.listdir(target) == []

    path = tmp_path / "blob.bin"
    export.write_bytes_atomic(path, b"first")
    export.write_bytes_atomic(path, b"second")
    assert path.read_bytes() == b"second"
    assert sorted(os.listdir(tmp_path)) == ["blob.bin", "occupied"]


def _saved_figures(monkeypatch) -> list:
    """Every figure ``edaq_jax.io.figures`` saves from now on (still written to disk)."""
    from edaq_jax.io import gait_figure

    saved = []

    def keep(fig, path):
        saved.append(fig)
        return plotting._save(fig, path)

    monkeypatch.setattr(figures, "_save", keep)
    monkeypatch.setattr(gait_figure, "_save", keep)
    return saved


def test_convergence_shows_the_polish_and_names_the_reported_best(tmp_path, monkeypatch):
    """The polish is a point after the refinement; the title names the reported gait."""
    saved = _saved_figures(monkeypatch)
    history = _fake_history()
    g = len(history["best_cost"])
    refined = np.linspace(history["best_cost"][-1], history["best_cost"][-1] / 2, 5)
    refinement = {"EDA_Q (pooled)": (g + np.arange(1, 6) * 2.5, refined)}
    polish = {"EDA_Q (pooled)": (g + 14.0, 0.2764, True)}
    path = tmp_path / "convergence.png"
    figures.plot_convergence(
        {"EDA_Q (pooled)": history},
        path,
        refinement=refinement,
        polish=polish,
        best=("EDA_Q (pooled)", "polished gait (cost 0.2764)"),
    )
    _assert_png(path, str(path))
    (ax,) = saved[0].axes
    assert ax.get_title().endswith(
        "EDA_Q (pooled): reported best is the polished gait (cost 0.2764)"
    )
    labels = ax.get_legend_handles_labels()[1]
    assert (
        "EDA_Q (pooled): polish (SLSQP, dense check), cost 0.2764, accepted: the reported best"
        in (labels)
    )
    # The polish's point is on the axes, after the refinement's last point.
    (point,) = [line for line in ax.get_lines() if line.get_marker() == "*"]
    assert point.get_xdata()[0] == g + 14.0 and point.get_ydata()[0] == 0.2764
    assert ax.get_xlim()[1] >= g + 14.0


def test_gait_and_torque_figures_name_their_gait(tmp_path, reports, problem, monkeypatch):
    saved = _saved_figures(monkeypatch)
    before, after = reports
    figures.plot_torques(
        before, after, tmp_path / "t.png", 2.94, after="After learning: the refined gait (cost 1)"
    )
    figures.plot_gait(
        after, problem.model, tmp_path / "g.png", title="EDA_Q (literal): refined gait"
    )
    titles = [ax.get_title() for ax in saved[0].axes]
    assert any(t.startswith("After learning: the refined gait (cost 1): cost ") for t in titles)
    assert saved[1]._suptitle.get_text().startswith("EDA_Q (literal): refined gait\nGait as stick")
