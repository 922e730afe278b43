"""Offscreen video of a trajectory with MuJoCo's renderer (EGL or OSMesa).

MuJoCo picks its GL backend from ``MUJOCO_GL`` when it first creates a context; on a
machine without a GPU use ``MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa`` (Debian package
libosmesa6). `render_video` returns None with the reason when the machine cannot render.
"""

from __future__ import annotations

import pathlib
import warnings

import mujoco
import numpy as np

from vaufic_jax import robot


def render_video(
    model: mujoco.MjModel,
    traj,
    path: pathlib.Path,
    *,
    fps: int = 15,
    height: int = 384,  # multiples of 16: no resizing by the H.264 encoder
    width: int = 512,
    camera: str = "overview",
) -> str | None:
    """Write an MP4 (GIF if the path says so) of the recorded joint trajectory.

    Returns None on success, else the reason the video was skipped.
    """
    try:
        import imageio.v2 as imageio

        renderer = mujoco.Renderer(model, height, width)
    except Exception as e:  # no GL context on this machine
        return f"no offscreen GL context ({type(e).__name__}: {e}); set MUJOCO_GL=osmesa or egl"
    t = np.asarray(traj.t_s)
    q = np.asarray(traj.q)
    dt = float(t[1] - t[0])
    stride = max(1, round(1.0 / (fps * dt)))
    data = mujoco.MjData(model)
    try:
        # The writer starts ffmpeg with subprocess (fork, then exec at once); JAX's at-fork
        # hook warns that os.fork() and its threads may deadlock, which does not apply to a
        # child that only execs. Only that warning, only here.
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", r"os\.fork\(\) was called", RuntimeWarning)
            with imageio.get_writer(str(path), fps=fps) as writer:
                for i in range(0, len(t), stride):
                    data.qpos[: robot.N_JOINTS] = q[i]
                    mujoco.mj_forward(model, data)
                    renderer.update_scene(data, camera=camera)
                    writer.append_data(renderer.render())
    except Exception as e:
        return f"rendering failed ({type(e).__name__}: {e})"
    finally:
        renderer.close()
    return None
