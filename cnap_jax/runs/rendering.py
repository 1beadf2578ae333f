"""Frames of a recorded episode: MuJoCo's renderer for the MJX envs, matplotlib for MountainCar.

MuJoCo renders headless through EGL or OSMesa, and it reads its choice, `MUJOCO_GL`, once,
when `mujoco` is first imported. `select_gl_backend` therefore runs before anything imports
mujoco (`python -m cnap_jax.evaluate` calls it first thing): it keeps a `MUJOCO_GL` that is
already set, and otherwise picks EGL on a GPU and OSMesa on CPU, or the other one where only
that one is installed (Mesa's EGL renders in software on CPU). `mujoco` and `brax` are
imported inside the functions that need them, so that importing this module leaves that
choice open.
"""

from __future__ import annotations

import ctypes.util
import importlib.resources
import os
import sys
import warnings
from pathlib import Path
from typing import Any

import jax
import matplotlib.image
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from cnap_jax.config import ENVS

GL_LIBRARIES = {"egl": "EGL", "osmesa": "OSMesa"}
"""MuJoCo's headless backends and the shared library each one loads."""


class RenderingUnavailable(RuntimeError):
    """Frames or a video cannot be made here; the message says why and what to install or set."""


def select_gl_backend() -> str | None:
    """Sets `MUJOCO_GL` for headless rendering if it is unset and mujoco is not imported yet.

    Returns:
      The backend in effect (`MUJOCO_GL`), or None where none is set and none can be chosen
      (no EGL or OSMesa library, or mujoco was imported first with its default, GLFW).
    """
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    if "mujoco" in sys.modules:
        return None
    preferred = ("egl", "osmesa") if jax.default_backend() == "gpu" else ("osmesa", "egl")
    for backend in preferred:
        if ctypes.util.find_library(GL_LIBRARIES[backend]):
            os.environ["MUJOCO_GL"] = backend
            return backend
    return None


def _unavailable_message(cause: str) -> str:
    backend = os.environ.get("MUJOCO_GL")
    in_effect = f"MUJOCO_GL={backend}" if backend else "no headless backend (MUJOCO_GL is unset)"
    return (
        f"MuJoCo cannot render here with {in_effect}: {cause}. Rendering needs EGL (on a GPU, or Mesa's "
        "libEGL in software) or OSMesa (apt-get install libosmesa6); set MUJOCO_GL=egl or MUJOCO_GL=osmesa "
        "before Python imports mujoco, or let python -m cnap_jax.evaluate choose."
    )


RENDERED_PLANE_HALF_SIZE = 2000.0
"""Metres: half the side of every floor plane as drawn, beyond where an episode can run."""


def mujoco_model(env_name: str) -> Any:
    """The `mujoco.MjModel` that environment `env_name` simulates through MJX."""
    import mujoco

    if env_name == "swimmer":
        return mujoco.MjModel.from_xml_path(str(importlib.resources.files("cnap_jax") / "assets" / "swimmer.xml"))
    from brax import envs as brax_envs

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Brax System, piplines", category=UserWarning)
        return brax_envs.get_environment(env_name, backend="mjx").sys.mj_model


def mujoco_frames(env_name: str, qpos: np.ndarray, width: int, height: int) -> np.ndarray:
    """Renders joint positions `[L, nq]` of `env_name` from its tracking camera: `[L, height, width, 3]` uint8."""
    import mujoco

    model = mujoco_model(env_name)
    # A plane collides as if infinite but is drawn at its size, and a fast runner leaves
    # brax's 40 m floor within an episode; drawn larger, the floor stays under it.
    # A non-uniform texture repeats a fixed number of times over the plane: scale that too.
    for plane in np.flatnonzero(model.geom_type == mujoco.mjtGeom.mjGEOM_PLANE):
        growth = np.maximum(RENDERED_PLANE_HALF_SIZE / model.geom_size[plane, :2], 1.0)
        model.geom_size[plane, :2] *= growth
        material = model.geom_matid[plane]
        if material >= 0 and not model.mat_texuniform[material]:
            model.mat_texrepeat[material] *= growth
    data = mujoco.MjData(model)
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as error:  # noqa: BLE001 - every backend fails in its own way.
        raise RenderingUnavailable(_unavailable_message(f"{type(error).__name__}: {error}")) from error
    camera = "track" if "track" in [model.camera(i).name for i in range(model.ncam)] else -1
    frames = []
    with renderer:
        for positions in qpos:
            data.qpos[:] = positions
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=camera)
            frames.append(renderer.render())
    return np.stack(frames)


def mountaincar_frames(positions: np.ndarray, width: int, height: int) -> np.ndarray:
    """Draws the car at positions `[L]` on gymnasium's hill, y = 0.45 sin(3x) + 0.55: `[L, height, width, 3]` uint8."""
    dpi = 100
    figure = Figure(figsize=(width / dpi, height / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(figure)
    axis = figure.subplots()
    hill = np.linspace(-1.2, 0.6, 200)
    height_of = lambda x: 0.45 * np.sin(3 * x) + 0.55  # noqa: E731
    axis.plot(hill, height_of(hill), color="black")
    axis.plot([0.45, 0.45], [height_of(0.45), height_of(0.45) + 0.15], color="tab:green", linewidth=2)
    (car,) = axis.plot([], [], "o", color="tab:red", markersize=10)
    axis.set_xlim(-1.2, 0.6)
    axis.set_ylim(0.0, 1.25)
    axis.set_axis_off()
    figure.subplots_adjust(0, 0, 1, 1)
    frames = []
    for position in positions:
        car.set_data([position], [height_of(position) + 0.04])
        canvas.draw()
        frames.append(np.asarray(canvas.buffer_rgba())[..., :3].copy())
    return np.stack(frames)


def check_drawable(env_name: str) -> None:
    """Raises RenderingUnavailable unless `env_name` is a shipped env, whose frames this module draws (an added one has none)."""
    if env_name not in ENVS:
        raise RenderingUnavailable(f"frames and videos are drawn for the shipped envs ({', '.join(ENVS)}); {env_name!r} is not one of them.")


def episode_frames(env_name: str, inner_states: Any, width: int = 320, height: int = 240) -> np.ndarray:
    """Frames `[L, height, width, 3]` of the inner env states `[L, ...]` of `episodes.record_episode`.

    Raises:
      RenderingUnavailable: `check_drawable` refuses `env_name`.
    """
    check_drawable(env_name)
    if env_name == "mountaincar":
        return mountaincar_frames(np.asarray(inner_states)[:, 0], width, height)
    # brax envs keep MuJoCo's state in State.pipeline_state; the swimmer's inner state is it.
    data = getattr(inner_states, "pipeline_state", inner_states)
    return mujoco_frames(env_name, np.asarray(data.qpos), width, height)


VIDEO_FORMATS = ("mp4",)
"""The extensions `write_video` writes."""
FRAME_STRIP_FORMATS = ("png", "jpg", "jpeg", "pdf", "svg")
"""The extensions `write_frame_strip` writes (matplotlib's `imsave`)."""


def write_video(frames: np.ndarray, path: Path, fps: int) -> None:
    """Writes frames `[L, H, W, 3]` as an H.264 MP4 (needs imageio and imageio-ffmpeg)."""
    try:
        import imageio.v2 as imageio  # Optional: only videos need it.
        import imageio_ffmpeg  # noqa: F401 - imageio's ffmpeg plugin; ships its own ffmpeg.
    except ImportError as error:
        raise RenderingUnavailable(
            f"writing an MP4 needs imageio and imageio-ffmpeg ({error}): pip install imageio imageio-ffmpeg"
        ) from error
    with warnings.catch_warnings():
        # imageio-ffmpeg starts ffmpeg with a preexec_fn, so the child is forked and JAX warns of
        # a deadlock; the child only execs ffmpeg and never reaches JAX's threads.
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
        imageio.mimwrite(path, list(frames), fps=fps, codec="libx264", quality=7)


def labelled(frame: np.ndarray, text: str) -> np.ndarray:
    """`frame` `[H, W, 3]` uint8 with `text` written in its top left corner, on a white box."""
    height, width = frame.shape[:2]
    dpi = 100
    figure = Figure(figsize=(width / dpi, height / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(figure)
    figure.figimage(frame, origin="upper")
    figure.text(0.02, 0.97, text, va="top", fontsize=8, bbox={"facecolor": "white", "alpha": 0.8, "linewidth": 0})
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def frame_strip(frames: np.ndarray, count: int = 8, episode_return: float | None = None) -> np.ndarray:
    """`count` frames `[L, H, W, 3]` spread evenly over the episode, side by side `[H, W', 3]`.

    Each frame is labelled with its step, so that a car that does not move still shows the
    episode going on; the last one also with `episode_return`, if given.
    """
    steps = np.linspace(0, len(frames) - 1, count).round().astype(int)
    labels = [f"step {step}" for step in steps]
    if episode_return is not None:
        labels[-1] += f", return {episode_return:.1f}"
    picked = [labelled(frames[step], label) for step, label in zip(steps, labels)]
    # A white gap of 4 pixels tells the frames apart.
    gap = np.full((frames.shape[1], 4, frames.shape[3]), 255, np.uint8)
    return np.concatenate([part for frame in picked for part in (frame, gap)][:-1], axis=1)


def write_frame_strip(frames: np.ndarray, path: Path, count: int = 8, episode_return: float | None = None) -> np.ndarray:
    """Writes `frame_strip(frames, count, episode_return)` in the format of `path`'s extension (`FRAME_STRIP_FORMATS`) and returns it."""
    strip = frame_strip(frames, count, episode_return)
    matplotlib.image.imsave(path, strip)
    return strip
