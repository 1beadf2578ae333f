"""MuJoCo's headless rendering (in a fresh process, where it picks its OpenGL backend), and MountainCar's labelled frame strips."""

import os
import subprocess
import sys
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest

from cnap_jax.runs import rendering

SCRIPTS = Path(__file__).parent / "scripts"


def render_in_fresh_process(tmp_path, env_name: str, root_x: float = 0.0) -> np.ndarray:
    """Frames `[2, 48, 64, 3]` of qpos0 and qpos0 + 0.5, moved by `root_x` along qpos[0]; skips without OpenGL."""
    # A fresh process: MuJoCo reads MUJOCO_GL when it is first imported, and this one has imported it.
    env = {name: value for name, value in os.environ.items() if name != "MUJOCO_GL"}
    result = subprocess.run(
        [sys.executable, str(SCRIPTS / "render_frames.py"), env_name, str(root_x)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 0, result.stderr
    if "UNAVAILABLE" in result.stdout:
        assert "EGL" in result.stdout and "OSMesa" in result.stdout
        pytest.skip(f"no headless OpenGL here: {result.stdout.strip()}")
    return np.load(tmp_path / "frames.npy")


def test_mujoco_renders_headless_or_says_why(tmp_path):
    frames = render_in_fresh_process(tmp_path, "swimmer")
    assert frames.shape == (2, 48, 64, 3) and frames.dtype == np.uint8
    assert frames[0].std() > 10, "a blank frame"
    assert np.abs(frames[0].astype(int) - frames[1]).mean() > 1, "moving the joints should change the picture"


def test_the_floor_is_drawn_under_a_runner_far_from_the_start(tmp_path):
    # 80 m out, beyond brax's 40 m floor plane; the checkerboard should still fill the frame's bottom.
    frames = render_in_fresh_process(tmp_path, "halfcheetah", root_x=80.0)
    assert frames[0, 36:].std() > 40, "no floor under the half-cheetah"


def test_frame_strips_label_each_frame_with_its_step_and_the_last_with_the_return():
    still = rendering.mountaincar_frames(np.full(20, -0.5), 320, 240)  # A car that does not move.
    strip = rendering.frame_strip(still, episode_return=-3.0)
    assert strip.shape == (240, 8 * 320 + 7 * 4, 3)
    frames = [strip[:, i * 324 : i * 324 + 320] for i in range(8)]
    assert all(not np.array_equal(frames[i], frames[i + 1]) for i in range(7)), "the labels tell the frames apart"
    assert np.array_equal(frames[0][60:], still[0][60:]), "the label stays in the top corner"


def test_a_video_is_written_without_jaxs_fork_warning(tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    jax.numpy.zeros(1).block_until_ready()  # JAX warns at a fork once its runtime's threads are up.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rendering.write_video(np.zeros((4, 16, 16, 3), np.uint8), tmp_path / "video.mp4", fps=4)
    assert not [warning for warning in caught if "os.fork()" in str(warning.message)]
    assert (tmp_path / "video.mp4").stat().st_size > 0
