"""Outputs for a real robot and for replay: servo tables, CSV, MJCF, strict JSON.

The optimiser's gait is one step in stance/swing labels (``JOINT_NAMES``).
A servo needs physical joints over consecutive steps, with the legs taking
turns; ``servo_trajectory`` does that relabelling.  Every writer here goes
through ``edaq_jax.io.atomic.write_bytes_atomic`` (temporary file in the
target's folder, then ``os.replace``), so a crash never leaves a
half-written file under the target's name.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

from edaq_jax.biped.gait import LEG_SWAP, GaitSpec, spline_eval
from edaq_jax.biped.mjcf import to_mjcf
from edaq_jax.biped.model import JOINT_NAMES, NUM_JOINTS, BipedModel

# The atomic writers live in edaq_jax.io.atomic; re-exported here, where they
# were first (figures, bench, replay and the gradient tools import them from here).
from edaq_jax.io.atomic import (
    save_figure,
    to_strict_json,
    write_bytes_atomic,
    write_json_atomic,
    write_npz_atomic,
    write_text_atomic,
)

# Columns of a servo table, per physical joint (not stance/swing).
PHYSICAL_JOINT_NAMES = (
    "left_hip",
    "left_knee",
    "left_ankle",
    "right_hip",
    "right_knee",
    "right_ankle",
)
TRAJECTORY_CSV_HEADER = ("time_s",) + tuple(f"{n}_deg" for n in PHYSICAL_JOINT_NAMES)

# Index into q (JOINT_NAMES order) of each physical column while the right leg
# stands: stance = right, swing = left.  While the left leg stands the stance
# and swing halves of q exchange roles, i.e. the map is composed with LEG_SWAP.
_RIGHT_STANCE_COLUMNS = tuple(
    JOINT_NAMES.index(("swing_" if side == "left" else "stance_") + kind)
    for side, kind in (n.split("_") for n in PHYSICAL_JOINT_NAMES)
)
_LEFT_STANCE_COLUMNS = tuple(LEG_SWAP[i] for i in _RIGHT_STANCE_COLUMNS)

# Relative tolerance when counting servo ticks in a span: 2 T f is an integer
# up to float rounding for the usual rates (100 Hz, T = 1 s gives 200).
_TICK_RTOL = 1e-9


def _positive_finite(field: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{field} = {value!r}: must be a finite number > 0") from err
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{field} = {v!r}: must be a finite number > 0")
    return v


def _check_key_poses(key_poses: Any) -> np.ndarray:
    y = np.asarray(key_poses, dtype=np.float64)
    if y.ndim != 2 or y.shape[1] != NUM_JOINTS:
        raise ValueError(
            f"key_poses: shape {y.shape} given; expected (K, {NUM_JOINTS}) joint angles in rad"
        )
    if not np.all(np.isfinite(y)):
        raise ValueError("key_poses: joint angles must be finite radians")
    return y


def _num_ticks(span_s: float, rate_hz: float) -> int:
    """Number of instants i / rate_hz in [0, span_s)."""
    x = span_s * rate_hz
    nearest = round(x)
    if abs(x - nearest) <= _TICK_RTOL * max(1.0, x):
        return int(nearest)
    return math.ceil(x)


def servo_trajectory(
    key_poses: Any,
    gait: GaitSpec,
    servo_hz: float = 100.0,
    *,
    num_steps: int = 2,
    model: BipedModel | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Joint angles per physical joint at the servo rate, over consecutive steps.

    Convention: the right leg stands during the first step (t in [0, T)), the
    left during the second, and so on alternately; t = 0 is key pose 1 (the
    rear foot lifts).  Step s uses the same spline as step 0
    (``gait.spline_eval`` at t - s T) with stance and swing relabelled, which
    is continuous across step boundaries because the spline is leg-swap
    periodic (q(T) = S q(0), docs/model.md).  Angles keep the anatomical sign
    of docs/model.md on both legs: ankle dorsiflexion, knee flexion and hip
    flexion (thigh forward of the torso) positive.

    Args:
      key_poses: (K, 6) joint angles in rad, ``JOINT_NAMES`` order.
      gait: timing (period T = ``gait.period_s``).
      servo_hz: servo update rate in Hz, > 0.
      num_steps: number of steps (paper: one step per gait cycle); default 2,
        one per leg.
      model: the robot; needed by ``gait.trajectory = "closed_chain"``.

    Returns:
      times_s: (n,) instants i / servo_hz in [0, num_steps T), n ~ num_steps T servo_hz.
      table: (n, 6) angles in degrees, columns ``PHYSICAL_JOINT_NAMES``
        (left hip, knee, ankle, right hip, knee, ankle).
    """
    rate = _positive_finite("servo_hz", servo_hz)
    if isinstance(num_steps, bool) or not isinstance(num_steps, (int, np.integer)):
        raise ValueError(f"num_steps = {num_steps!r}: must be an integer >= 1")
    if num_steps < 1:
        raise ValueError(f"num_steps = {num_steps!r}: must be an integer >= 1")
    y = _check_key_poses(key_poses)
    period = _positive_finite("gait.period_s", gait.period_s)
    n = _num_ticks(num_steps * period, rate)
    times = np.arange(n, dtype=np.float64) / rate
    step = np.floor(times / period).astype(np.int64)
    local = times - step * period
    # Rounding can put an instant on the wrong side of a step boundary; move
    # it so that 0 <= local < T holds and the leg labels match the step.
    late = local >= period
    step, local = np.where(late, step + 1, step), np.where(late, local - period, local)
    early = local < 0.0
    step, local = np.where(early, step - 1, step), np.where(early, local + period, local)
    q = spline_eval(y, gait, local, model)
    columns = np.where(
        (step % 2 == 0)[:, None],
        np.asarray(_RIGHT_STANCE_COLUMNS)[None, :],
        np.asarray(_LEFT_STANCE_COLUMNS)[None, :],
    )
    table = np.degrees(np.take_along_axis(q, columns, axis=1))
    return times, table


def _check_table(times_s: Any, table: Any, width: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(times_s, dtype=np.float64)
    a = np.asarray(table, dtype=np.float64)
    if t.ndim != 1 or a.shape != (t.shape[0], width):
        raise ValueError(
            f"times_s, table: shapes {t.shape}, {a.shape} given; expected (n,) and (n, {width})"
        )
    return t, a


def _csv(header: tuple[str, ...], rows: np.ndarray) -> str:
    # repr of a Python float is the shortest text that reads back to the same float64.
    lines = [",".join(header)]
    lines += [",".join(repr(float(x)) for x in row) for row in rows]
    return "\n".join(lines) + "\n"


def write_trajectory_csv(path: str | os.PathLike, times_s: Any, table: Any) -> str:
    """Servo table as CSV, header ``TRAJECTORY_CSV_HEADER``; returns the path.

    Args:
      times_s: (n,) seconds; table: (n, 6) degrees, ``PHYSICAL_JOINT_NAMES``
        columns (as from ``servo_trajectory``).  Floats are written at full
        float64 precision (they read back bit for bit).
    """
    t, a = _check_table(times_s, table, len(PHYSICAL_JOINT_NAMES))
    return write_text_atomic(path, _csv(TRAJECTORY_CSV_HEADER, np.column_stack([t, a])))


def write_keyframes_csv(path: str | os.PathLike, key_poses: Any, gait: GaitSpec) -> str:
    """Key poses as CSV: ``key_pose,sample,time_s,<JOINT_NAMES>_deg``; returns the path.

    One row per key pose (1-based, as in the paper), in stance/swing labels,
    angles in degrees.
    """
    y = _check_key_poses(key_poses)
    samples = np.asarray(gait.key_pose_samples, dtype=np.float64)
    if y.shape[0] != samples.shape[0]:
        raise ValueError(
            f"key_poses: {y.shape[0]} poses given; gait.key_pose_samples has {samples.shape[0]}"
        )
    times = samples * float(gait.period_s) / gait.num_samples
    header = ("key_pose", "sample", "time_s") + tuple(f"{n}_deg" for n in JOINT_NAMES)
    lines = [",".join(header)]
    for k in range(y.shape[0]):
        cells = [str(k + 1), str(int(samples[k])), repr(float(times[k]))]
        cells += [repr(float(x)) for x in np.degrees(y[k])]
        lines.append(",".join(cells))
    return write_text_atomic(path, "\n".join(lines) + "\n")


def write_replay_mjcf(
    path: str | os.PathLike,
    model: BipedModel,
    key_poses: Any,
    gait: GaitSpec,
    servo_hz: float | None = None,
) -> str:
    """The gait as MJCF with one ``<key>`` per instant of one step; returns the path.

    The chain of ``edaq_jax.biped.mjcf.to_mjcf`` (stance foot welded to the world),
    with keyframes at the Ns sample instants t_k = k T / Ns (default), or,
    with ``servo_hz``, at the servo instants i / servo_hz in [0, T).  Each
    key's ``time`` is its instant in s and its ``qpos`` the spline's joint
    angles (stance/swing labels; MuJoCo signs per ``MUJOCO_JOINT_SIGN``).
    """
    y = _check_key_poses(key_poses)
    period = _positive_finite("gait.period_s", gait.period_s)
    if servo_hz is None:
        times = np.arange(gait.num_samples, dtype=np.float64) * (period / gait.num_samples)
    else:
        rate = _positive_finite("servo_hz", servo_hz)
        times = np.arange(_num_ticks(period, rate), dtype=np.float64) / rate
    q = spline_eval(y, gait, times, model)
    return write_text_atomic(path, to_mjcf(model, keyframes=q, key_times=times))


__all__ = [
    "PHYSICAL_JOINT_NAMES",
    "TRAJECTORY_CSV_HEADER",
    "servo_trajectory",
    "to_strict_json",
    "save_figure",
    "write_bytes_atomic",
    "write_npz_atomic",
    "write_json_atomic",
    "write_keyframes_csv",
    "write_replay_mjcf",
    "write_text_atomic",
    "write_trajectory_csv",
]
