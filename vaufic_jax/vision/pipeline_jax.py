"""Batched JAX vision: depth frame from the height field, and the normal under the tool.

`frame_jax` renders a (noisy) depth image by ray casting; `estimate_jax` turns a depth image
into a `VisionOutput`. Both are written for one frame (fixed shapes, no Python control flow on
values): jit, vmap over frames or environments, and grad w.r.t. pose, heights and depth.

The paper segments the cloud by region growing and runs PCA on the segment (Sec. III-B);
region growing is a data-dependent flood fill, so here the segment under the tool is a soft
mask instead (the choice for batched, differentiable runs; the Open3D pipeline keeps the
paper's region growing):
- patch: points whose lateral distance r from the tool axis is below `patch_radius_m`,
  weight 1 with a smoothstep edge of width `edge_frac` R centred on R (C1 in r);
  invalid pixels (0, NaN, out of range) weigh 0;
- segment: a seed plane from the points within `seed_radius_m` of the tool axis (region
  growing's seed under the tool), then `n_irls` reweightings of the patch by
  1 / (1 + (e/s)^4) of each point's distance e to the current PCA plane
  (s = `robust_scale_m`: flat for the few mm a curved patch departs from its plane, small
  beyond), which drop points of another surface (the other side of an edge, the table)
  inside the patch as region growing would; n_irls = 0 is plain PCA of the patch;
- PCA of the weighted covariance (3x3 eigh; the normal is the smallest eigenvalue's
  eigenvector, Eq:localcurvature for l_s, eq:visual_error for theta).
The frame is a fallback (valid = 0, last valid output repeated) when no valid point lies
within `max_tool_offset_m` of the tool axis, when the patch holds fewer than `min_weight`
effective points, when less than `min_inlier_frac` of it agrees with the plane (no segment
under the tool), when the covariance is degenerate (points on a line), or
when anything is not finite.
"""

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vaufic_jax._pytree import pytree_dataclass, static_field
from vaufic_jax.vision.camera import CameraIntrinsics, backproject, lateral_distance, valid_depth
from vaufic_jax.vision.depth_noise import DepthNoiseParams, add_noise_jax
from vaufic_jax.vision.raycast import DEFAULT_GEOMETRY, HFieldGeometry, raycast_depth
from vaufic_jax.vision.types import VisionConfigError, VisionOutput, pca_frame

PATCH_RADIUS_M = 0.03  # shared default of both pipelines: about the tool pad's radius


@pytree_dataclass
class JaxVisionParams:
    """Parameters of `estimate_jax` (array leaves, so they batch and differentiate).

    patch_radius_m: lateral radius of the patch around the tool axis, m. edge_frac: width
    of its smooth edge as a fraction of the radius. max_tool_offset_m: some valid point must
    lie this close to the tool axis, m (else there is no surface under the tool).
    seed_radius_m: radius of the seed patch whose plane starts the reweighting, m.
    min_weight: least sum of patch weights (effective number of points) for a valid frame.
    robust_scale_m: scale of plane residuals in the reweighting, m. min_inlier_frac: least
    fraction of the patch weight kept by the reweighting. min_spread: least ratio of the middle
    eigenvalue to the trace (below it the points lie on a line). gap_rel: relative eigenvalue
    gap below which eigenvector gradients within a pair are dropped (degenerate pairs, e.g.
    e1/e2 of a round patch). n_irls: number of reweightings (static).
    """

    patch_radius_m: Any = PATCH_RADIUS_M
    edge_frac: Any = 0.2
    max_tool_offset_m: Any = 0.01
    seed_radius_m: Any = 0.01
    min_weight: Any = 20.0
    robust_scale_m: Any = 0.0025
    min_inlier_frac: Any = 0.5
    min_spread: Any = 1.0e-3
    gap_rel: Any = 1.0e-6
    n_irls: int = static_field(default=2)

    def check(self) -> "JaxVisionParams":
        """Raise VisionConfigError for values outside their domain (concrete values only;
        `estimate_jax` calls it unless the parameters are traced)."""
        v = {k: np.asarray(x) for k, x in vars(self).items() if k != "n_irls"}
        positive = ("patch_radius_m", "edge_frac", "max_tool_offset_m", "seed_radius_m")
        for k in (*positive, "robust_scale_m"):
            if not np.all(v[k] > 0):
                raise VisionConfigError(f"{k} must be > 0, got {v[k]}")
        if not np.all(v["seed_radius_m"] <= v["patch_radius_m"]):
            raise VisionConfigError("seed_radius_m must not exceed patch_radius_m")
        if not np.all((v["min_inlier_frac"] >= 0) & (v["min_inlier_frac"] <= 1)):
            raise VisionConfigError("min_inlier_frac must be in [0, 1]")
        if not np.all(v["min_weight"] >= 3):
            raise VisionConfigError("min_weight must be >= 3 (a plane needs 3 points)")
        if self.n_irls < 0:
            raise VisionConfigError("n_irls must be >= 0")
        return self


def eigh_sym3(S: jax.Array, gap_rel: Any = 1.0e-6) -> tuple[jax.Array, jax.Array]:
    """Eigenvalues (3,) ascending and eigenvectors (3, 3) (columns) of a symmetric 3x3 matrix,
    with gradients that stay finite when eigenvalues repeat.

    The forward value is `jnp.linalg.eigh`'s; the derivative is first-order perturbation
    theory, dlam_j = v_j^T dS v_j, dv_j = sum_i v_i (v_i^T dS v_j) / (lam_j - lam_i), with the
    terms of pairs closer than gap_rel * tr(S) dropped (within a degenerate pair the
    eigenvectors are arbitrary; jax's own eigh gradient is inf/NaN there).
    """
    S_sg = jax.lax.stop_gradient(S)
    lam, V = jnp.linalg.eigh(S_sg)
    X = V.T @ (S - S_sg) @ V  # zero-valued, carries the tangent
    gap = lam[None, :] - lam[:, None]  # gap[i, j] = lam_j - lam_i
    eps = gap_rel * jnp.maximum(jnp.sum(jnp.abs(lam)), 1.0e-30)
    keep = jnp.abs(gap) > eps
    F = jnp.where(keep, 1.0 / jnp.where(keep, gap, 1.0), 0.0)
    return lam + jnp.diagonal(X), V + V @ (F * X)


def _weighted_moments(P: jax.Array, w: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(weighted mean (3,), weighted covariance (3, 3)) of points P (N, 3); zeros if w = 0."""
    W = jnp.sum(w)
    W_safe = jnp.where(W > 0.0, W, 1.0)
    mu = jnp.sum(w[:, None] * P, 0) / W_safe
    Q = P - mu[None, :]
    return mu, (Q * w[:, None]).T @ Q / W_safe


def patch_weights(
    P_c: jax.Array,
    ok: jax.Array,
    tool_point_c: jax.Array,
    tool_axis_c: jax.Array,
    radius_m: Any,
    edge_frac: Any = 0.2,
) -> tuple[jax.Array, jax.Array]:
    """(weights (N,), r (N,) m) of points P_c (N, 3) by their lateral distance r to the tool
    axis (`camera.lateral_distance`): 1 inside, 0 outside and where not `ok`, with a
    smoothstep edge of width edge_frac R centred on r = R. Flat inside and centred on R, so
    the PCA matches the Open3D pipeline's unweighted PCA of r < R (an edge
    inside R would shrink the patch and bias l_s low); smooth at the edge for gradients."""
    r = lateral_distance(P_c, tool_point_c, tool_axis_c)
    u = jnp.clip((radius_m - r) / (edge_frac * radius_m) + 0.5, 0.0, 1.0)
    return jnp.where(ok, u * u * (3.0 - 2.0 * u), 0.0), r


def estimate_jax(
    depth_m: jax.Array,
    intr: CameraIntrinsics,
    tool_point_c: jax.Array,
    params: JaxVisionParams | None = None,
    last: VisionOutput | None = None,
    capture_time_s: Any = 0.0,
    tool_axis_c: jax.Array | None = None,
) -> VisionOutput:
    """Surface normal, principal directions, l_s and theta under the tool from one depth image.

    depth_m: (H, W) z-depth, m (0 or NaN: invalid). tool_point_c: (3,) a point on the tool
    axis in the camera frame (e.g. the tool centre point), m. tool_axis_c: (3,) unit tool
    axis in the camera frame (default [0, 0, 1]: camera axis along the ee z axis).
    last: the previous output (fallback source; default `VisionOutput.default()`).
    """
    if tuple(depth_m.shape) != intr.shape:
        raise VisionConfigError(f"depth must be {intr.shape} (H, W), got {tuple(depth_m.shape)}")
    params = JaxVisionParams() if params is None else params
    if not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(params)):
        params.check()
    last = VisionOutput.default() if last is None else last
    tool_axis_c = jnp.array([0.0, 0.0, 1.0]) if tool_axis_c is None else tool_axis_c
    ok = valid_depth(depth_m, intr).reshape(-1)
    z = jnp.where(ok, depth_m.reshape(-1), 0.0)
    P = backproject(z.reshape(intr.shape), intr).reshape(-1, 3)

    w0, r = patch_weights(P, ok, tool_point_c, tool_axis_c, params.patch_radius_m, params.edge_frac)
    W0 = jnp.sum(w0)
    w = w0
    if params.n_irls > 0:  # the seed plane: the points nearest the tool axis
        w, _ = patch_weights(
            P, ok, tool_point_c, tool_axis_c, params.seed_radius_m, params.edge_frac
        )
    mu, S = _weighted_moments(P, w)
    for _ in range(params.n_irls):
        lam, V = eigh_sym3(S, params.gap_rel)
        e = (P - mu[None, :]) @ V[:, 0]
        w = w0 / (1.0 + (e / params.robust_scale_m) ** 4)
        mu, S = _weighted_moments(P, w)
    W = jnp.sum(w)
    lam, V = eigh_sym3(S, params.gap_rel)
    n, e1, e2, l_s, theta = pca_frame(lam, V, jnp)
    trace = jnp.sum(lam)
    under_tool = jnp.any(ok & (r <= params.max_tool_offset_m))
    good = (
        under_tool
        & (W0 >= params.min_weight)
        & (W >= params.min_inlier_frac * W0)
        & (trace > 0.0)
        & (lam[1] >= params.min_spread * trace)
    )
    new = VisionOutput(
        n_s_c=n,
        e1_c=e1,
        e2_c=e2,
        l_s=l_s,
        theta_rad=theta,
        valid=jnp.ones((), n.dtype),
        capture_time_s=jnp.asarray(capture_time_s, n.dtype),
    )
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in (n, e1, e2, l_s, theta)]))
    return VisionOutput.select(good & finite, new, last)


def frame_jax(
    hfield_heights_m: jax.Array,
    p_0_cam: jax.Array,
    R_0_cam: jax.Array,
    intr: CameraIntrinsics,
    noise: DepthNoiseParams | None = None,
    key: jax.Array | None = None,
    geom: HFieldGeometry = DEFAULT_GEOMETRY,
    n_march: int = 48,
    n_refine: int = 3,
) -> jax.Array:
    """Depth image (H, W), m, of the height field from the camera pose, with D435-like noise
    when `noise` is given (then `key` is required). See `raycast.raycast_depth`."""
    depth = raycast_depth(hfield_heights_m, p_0_cam, R_0_cam, intr, geom, n_march, n_refine)
    if noise is None:
        return depth
    if key is None:
        raise VisionConfigError("frame_jax with noise needs a PRNG key")
    return add_noise_jax(depth, intr, noise, key)
