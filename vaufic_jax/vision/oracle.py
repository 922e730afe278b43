"""The oracle vision: the normal of the surface segment under the tool, from the exact surface.

No camera, no ray casting, no noise, no occlusion: the exact surface's normals are sampled on a
grid around the tool, weighted by the pipeline's patch (`pipeline_jax.patch_weights`: within
`patch_radius_m` of the tool axis, smooth edge), and averaged robustly in normal space: the
patch's mean normal, then `ORACLE_N_IRLS` reweightings by 1 / (1 + (a / s)^4) of each
normal's angle a to the current mean (s = `ORACLE_ANGLE_SCALE_RAD`; a^2 taken as the squared
chord, see `oracle_normal_0`). The output is that mean,
into the surface; l_s = 0.

Why not the analytic normal at the point under the tool (docs/paper_readings.md, "The
oracle's normal"): the paper's normal is the PCA of a centimetre-sized segment of the cloud,
grown by region growing, which splits the cloud where the normal turns (Sec. III-B); it is
never one point's. The two agree on the smooth curvatures (a symmetric patch's mean normal is
the centre's to second order), but at a step's edge the point normal is the edge face's,
tilted up to 81 deg over a face 2-3 mm wide, and re-aligning the tool onto it drives the arm
into a singularity. The face is a small minority of the patch, which the reweighting drops as
region growing would: the oracle reports the plateaus' normal. (A plane fitted to the patch's
points, as the camera pipeline's PCA does, is no oracle here: across an edge the two
plateaus lie at different heights, and the fit tilts 35-56 deg.)
"""

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vaufic_jax.scenes import surfaces
from vaufic_jax.vision.pipeline_jax import JaxVisionParams, patch_weights

# Sample grid: FOOTPRINT_N x FOOTPRINT_N points in the base xy plane, centred under the tool,
# spanning +-FOOTPRINT_HALF_WIDTH_FRAC * patch radius (the patch's smooth edge and a tool tilt
# of 35 deg stay inside it). Spacing at the 30 mm default: 4.9 mm, ~110 points in the patch.
FOOTPRINT_N = 17
FOOTPRINT_HALF_WIDTH_FRAC = 1.3
ORACLE_ANGLE_SCALE_RAD = float(np.deg2rad(10.0))  # normals this far from the mean weigh 1/2
ORACLE_N_IRLS = 3


def footprint_points_0(surface: surfaces.Surface, p_0_ee: jax.Array, radius_m: Any) -> jax.Array:
    """(FOOTPRINT_N**2, 3) exact surface points, base frame, on the grid under p_0_ee (3,)."""
    u = jnp.linspace(-1.0, 1.0, FOOTPRINT_N, dtype=p_0_ee.dtype)
    half = FOOTPRINT_HALF_WIDTH_FRAC * jnp.asarray(radius_m, p_0_ee.dtype)
    dx, dy = jnp.meshgrid(half * u, half * u, indexing="xy")
    xy_0 = p_0_ee[None, :2] + jnp.stack([dx.reshape(-1), dy.reshape(-1)], -1)
    z_0 = jax.vmap(lambda q: surfaces.height_0(surface, jnp.append(q, 0.0)))(xy_0)
    return jnp.concatenate([xy_0, z_0[:, None]], -1)


def _unit(v: jax.Array) -> jax.Array:
    return v / jnp.sqrt(jnp.maximum(jnp.sum(v * v), 1.0e-30))


def oracle_normal_0(
    surface: surfaces.Surface,
    p_0_ee: jax.Array,
    z_0_ee: jax.Array,
    params: JaxVisionParams | None = None,
) -> jax.Array:
    """(3,) unit normal into the surface, base frame: the robust mean of the exact surface's
    normals in the patch around the tool axis through p_0_ee (3,) along z_0_ee (3,) (module
    docstring). Falls back to the analytic normal below p_0_ee where the mean is not finite
    (never seen on valid surfaces; kept so that no NaN can leave the oracle)."""
    params = JaxVisionParams() if params is None else params
    P_0 = footprint_points_0(surface, p_0_ee, params.patch_radius_m)
    w0, _ = patch_weights(
        P_0, jnp.ones(P_0.shape[0], bool), p_0_ee, z_0_ee, params.patch_radius_m, params.edge_frac
    )
    N_0 = jax.vmap(lambda p: surfaces.normal_0(surface, p))(P_0)  # (N, 3) upward
    n_up = _unit(w0 @ N_0)
    for _ in range(ORACLE_N_IRLS):
        # The squared chord |n_i - n|^2 = 4 sin^2(a / 2) stands for a^2 (1 % off at 30 deg):
        # smooth where a normal equals the mean (every normal on a plane), where a itself
        # (acos, or atan2 of a sqrt) has an infinite derivative and its gradient is NaN.
        chord2 = jnp.sum((N_0 - n_up[None, :]) ** 2, -1)
        w = w0 / (1.0 + (chord2 / ORACLE_ANGLE_SCALE_RAD**2) ** 2)
        n_up = _unit(w @ N_0)
    analytic = surfaces.normal_0(surface, p_0_ee)
    return -jnp.where(jnp.all(jnp.isfinite(n_up)), n_up, analytic)


def oracle_normal_0_np(
    surface: surfaces.Surface, p_0_ee: np.ndarray, z_0_ee: np.ndarray
) -> np.ndarray:
    """`oracle_normal_0` for host code (the reference loop): float64 numpy in and out."""
    return np.asarray(_oracle_jit(surface, jnp.asarray(p_0_ee), jnp.asarray(z_0_ee)), float)


_oracle_jit = jax.jit(oracle_normal_0)
