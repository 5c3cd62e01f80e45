"""The MuJoCo replay's files: the run folder it reads and the plots it writes.

``load_run`` reads a run folder's result.json (the robot, the gait, the best
key poses); ``plot_replay`` draws torso pitch, hip height and the measured
centre of pressure against the planned ZMP (replay.png); ``render_gif`` and
``frame_strip`` render the walk where headless rendering works.  Every file
goes through ``export``'s atomic writer.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from edaq_jax.biped.gait import GaitSpec
from edaq_jax.biped.model import NUM_JOINTS, BipedModel
from edaq_jax.biped.simulate import ReplayConfig, simulate
from edaq_jax.io import export
from edaq_jax.io.config import ConfigError

__all__ = [
    "ANIMATION_FILE",
    "PLOT_FILE",
    "REPLAY_FILE",
    "frame_strip",
    "load_run",
    "plot_replay",
    "render_gif",
]

REPLAY_FILE = "replay.json"
PLOT_FILE = "replay.png"
ANIMATION_FILE = "replay.gif"


def load_run(run_dir: str | os.PathLike) -> tuple[BipedModel, GaitSpec, np.ndarray, dict[str, Any]]:
    """(model, gait, best key poses (K, 6) rad, result) of a run folder's result.json."""
    path = Path(run_dir) / "result.json"
    if not path.is_file():
        raise ConfigError(
            "DIR", str(run_dir), "a run's output folder", reason="no result.json there"
        )
    try:
        result = json.loads(path.read_text())
        model = BipedModel.from_dict(dict(result["model"]))
        gait = GaitSpec.from_dict(dict(result["gait"]))
        if result.get("finite_evaluation") is False:
            raise ValueError(
                f"{path}: the run had no finite evaluation, so it has no best gait to replay"
            )
        key_poses = np.asarray(result["best_key_poses_rad"], dtype=np.float64)
    except (KeyError, TypeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a result.json of edaq_jax.run ({exc})") from exc
    want = (gait.num_key_poses, NUM_JOINTS)
    if key_poses.shape != want or not np.all(np.isfinite(key_poses)):
        raise ValueError(
            f"{path}: best_key_poses_rad must be finite {want} (the gait's key poses x joints), "
            f"got {key_poses.shape}"
        )
    return model, gait, key_poses, result


def plot_replay(sim: dict[str, Any], model: BipedModel, path: str | os.PathLike, title: str) -> str:
    """Torso pitch, hip height and CoP vs planned ZMP over time (PNG)."""
    s = sim["series"]
    t = s["t_s"]
    # An Agg canvas of its own, as in io.figures: no pyplot state, no backend change.
    fig = Figure(figsize=(8, 7))
    FigureCanvasAgg(fig)
    ax = fig.subplots(3, 1, sharex=True)
    ax[0].plot(t, np.degrees(s["torso_pitch_planned_rad"]), "k--", lw=1, label="planned")
    ax[0].plot(t, np.degrees(s["torso_pitch_rad"]), "C0", lw=1, label="MuJoCo")
    ax[0].set_ylabel("torso pitch (deg)")
    ax[0].legend(loc="upper right", fontsize=8)
    ax[1].plot(t, s["hip_height_planned_m"] * 100, "k--", lw=1, label="planned")
    ax[1].plot(t, s["hip_height_m"] * 100, "C0", lw=1, label="MuJoCo")
    ax[1].set_ylabel("hip height (cm)")
    ax[2].plot(t, s["zmp_x_m"] * 100, "k--", lw=1, label="planned ZMP")
    ax[2].plot(t, s["cop_x_m"] * 100, "C1", lw=0.8, label="measured CoP")
    ax[2].axhline(-float(model.heel_length_m) * 100, color="0.6", lw=0.8)
    ax[2].axhline(float(model.toe_length_m) * 100, color="0.6", lw=0.8)
    ax[2].set_ylabel("x from stance sole point (cm)")
    ax[2].set_xlabel("time (s)")
    ax[2].legend(loc="upper right", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    export.save_figure(fig, path, dpi=100)
    return str(path)


def render_gif(
    model: BipedModel,
    gait: GaitSpec,
    key_poses: Any,
    config: ReplayConfig,
    path: str | os.PathLike,
    *,
    fps: float = 25.0,
    width: int = 320,
    height: int = 240,
    frame_done: Any = None,
    encoding: Any = None,
) -> str | None:
    """Render the replay to an animated GIF; None if headless rendering fails.

    Needs an OpenGL backend (MUJOCO_GL=egl or osmesa, set before mujoco is
    first imported).  Returns the reason on failure instead of raising.
    ``frame_done``: called with no argument after each frame is rendered (about
    ``fps`` x the walk's seconds of them: a progress bar's count); ``encoding``:
    called with no argument once the frames are in, before the GIF is encoded.
    """
    frames: list[Any] = []
    state: dict[str, Any] = {}

    def grab(mujoco: Any, m: Any, d: Any) -> None:
        if "renderer" not in state:
            state["renderer"] = mujoco.Renderer(m, height, width)
        r = state["renderer"]
        r.update_scene(d, camera="side")
        frames.append(r.render().copy())
        if frame_done is not None:
            frame_done()

    try:
        simulate(
            model,
            gait,
            key_poses,
            config,
            frame_callback=grab,
            frame_hz=fps,
        )
    except Exception as exc:  # no GL context: report, do not fail the replay
        return f"rendering unavailable: {type(exc).__name__}: {str(exc).splitlines()[0]}"
    finally:
        if "renderer" in state:
            state["renderer"].close()
    if encoding is not None:
        encoding()
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    buf = io.BytesIO()
    images[0].save(
        buf, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0
    )
    export.write_bytes_atomic(path, buf.getvalue())
    return None


# render_gif's arguments, plus how many frames over how many steps: both render the walk.
def frame_strip(
    model: BipedModel,
    gait: GaitSpec,
    key_poses: Any,
    config: ReplayConfig,
    path: str | os.PathLike,
    *,
    num_frames: int = 8,
    span_steps: int = 2,
    width: int = 240,
    height: int = 240,
) -> str | None:
    """A PNG strip of ``num_frames`` rendered frames evenly spread over the first
    ``span_steps`` steps; None on success, else why rendering failed."""
    if num_frames < 1 or span_steps < 1:
        raise ValueError(f"num_frames = {num_frames!r}, span_steps = {span_steps!r}: must be >= 1")
    frames: list[Any] = []
    state: dict[str, Any] = {}
    cfg = dataclasses.replace(config, num_steps=span_steps)
    every_s = span_steps * float(gait.period_s) / num_frames

    def grab(mujoco: Any, m: Any, d: Any) -> None:
        if len(frames) >= num_frames:
            return
        if "renderer" not in state:
            state["renderer"] = mujoco.Renderer(m, height, width)
        r = state["renderer"]
        r.update_scene(d, camera="side")
        frames.append(r.render().copy())

    try:
        simulate(model, gait, key_poses, cfg, frame_callback=grab, frame_hz=1.0 / every_s)
    except Exception as exc:  # no GL context
        return f"rendering unavailable: {type(exc).__name__}: {str(exc).splitlines()[0]}"
    finally:
        if "renderer" in state:
            state["renderer"].close()
    from PIL import Image

    strip = np.concatenate(frames, axis=1)
    buf = io.BytesIO()
    Image.fromarray(strip).save(buf, format="PNG")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    export.write_bytes_atomic(path, buf.getvalue())
    return None
