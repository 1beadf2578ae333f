"""Renders two frames of a MuJoCo env in this fresh process: python render_frames.py ENV ROOT_X.

Writes frames.npy [2, 48, 64, 3] (qpos0 and qpos0 + 0.5, moved ROOT_X along qpos[0]) to the
working folder and prints "RENDERED with BACKEND", or prints "UNAVAILABLE REASON" where no
headless OpenGL backend works. The backend is chosen before anything imports MuJoCo.
"""

import sys

from cnap_jax.runs import rendering

backend = rendering.select_gl_backend()

import numpy as np  # noqa: E402

env_name, root_x = sys.argv[1], float(sys.argv[2])
model = rendering.mujoco_model(env_name)
qpos = np.stack([model.qpos0, model.qpos0 + 0.5])
qpos[:, 0] += root_x
try:
    frames = rendering.mujoco_frames(env_name, qpos, 64, 48)
except rendering.RenderingUnavailable as error:
    print("UNAVAILABLE", error)
else:
    np.save("frames.npy", frames)
    print("RENDERED with", backend)
