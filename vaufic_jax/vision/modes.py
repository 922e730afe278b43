"""The loop's vision modes: one table entry each, validated once (`vision_mode`).

    "jax"       depth frames cast against the height field, JAX PCA pipeline (in the loop)
    "oracle"    the normal of the exact surface's segment under the tool (`oracle`), no
                camera, l_s = 0 (in the loop; fast batched studies)
    "none"      no vision: theta = l_s = 0
    "external"  a host pipeline (Open3D, `rollout_host`) sets the held output between
                jitted blocks; `rollout.rollout` alone cannot run it

A mode's `capture(m, d, surface, key, config, ids)` returns one frame's output at the
current state: (n_s_0 (3,) normal into the surface in the base frame, l_s (), ok () bool).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax.numpy as jnp

from vaufic_jax.scenes import grid
from vaufic_jax.vision import oracle, pipeline_jax
from vaufic_jax.vision.camera import CameraIntrinsics
from vaufic_jax.vision.types import VisionConfigError


@dataclasses.dataclass(frozen=True)
class VisionMode:
    """name; summary; capture: the in-loop frame (None: nothing is captured inside the jitted
    loop); host: the output comes from a pipeline on the host (needs `rollout_host`)."""

    name: str
    summary: str
    capture: Callable | None
    host: bool = False


def _capture_oracle(m, d, surface, key, config, ids):
    del m, key, config
    p_0_ee = d.site_xpos[ids.ee_site]
    z_0_ee = d.site_xmat[ids.ee_site].reshape(3, 3)[:, 2]
    n_0 = oracle.oracle_normal_0(surface, p_0_ee, z_0_ee)
    return n_0, jnp.zeros((), n_0.dtype), jnp.asarray(True)


def _capture_jax(m, d, surface, key, config, ids):
    del surface
    intr = CameraIntrinsics.preset(config.camera_preset)
    p_ee = d.site_xpos[ids.ee_site]
    p_cam = d.site_xpos[ids.camera_site]
    R_cam = d.site_xmat[ids.camera_site].reshape(3, 3)
    heights = m.hfield_data.reshape(grid.NROW, grid.NCOL) * grid.ELEVATION_M
    noise = config.depth_noise_params if config.depth_noise else None
    depth = pipeline_jax.frame_jax(heights, p_cam, R_cam, intr, noise=noise, key=key)
    tool_c = R_cam.T @ (p_ee - p_cam)
    tool_axis_c = R_cam.T @ d.site_xmat[ids.ee_site].reshape(3, 3)[:, 2]
    out = pipeline_jax.estimate_jax(depth, intr, tool_c, tool_axis_c=tool_axis_c)
    return R_cam @ out.n_s_c, out.l_s, out.valid > 0.5


VISION_MODES: dict[str, VisionMode] = {
    "jax": VisionMode("jax", "flange depth camera (JAX ray caster) + JAX PCA", _capture_jax),
    "oracle": VisionMode(
        "oracle", "segment normal of the exact surface under the tool, l_s = 0", _capture_oracle
    ),
    "none": VisionMode("none", "no vision (theta = l_s = 0)", None),
    "external": VisionMode("external", "host pipeline (Open3D) beside the loop", None, True),
}
# Modes a jitted, batched loop can run by itself.
IN_LOOP_MODES = tuple(name for name, mode in VISION_MODES.items() if not mode.host)


def vision_mode(name: str) -> VisionMode:
    """The table's entry for `name` (raises VisionConfigError naming the choices)."""
    try:
        return VISION_MODES[name]
    except (KeyError, TypeError):
        raise VisionConfigError(
            f"vision must be one of {sorted(VISION_MODES)}, got {name!r}"
        ) from None
