"""The vision stage's output contract and its errors.

`VisionOutput` is what the controller consumes from either pipeline (Open3D for single
runs, JAX for batched runs): the surface normal in the camera frame, the segment's principal
in-plane directions, the local curvature l_s (paper Eq:localcurvature) and the orientation
error theta (paper eq:visual_error).
"""

from typing import Any

import jax
import jax.numpy as jnp

from vaufic_jax._dtypes import default_float
from vaufic_jax._pytree import pytree_dataclass
from vaufic_jax.errors import Error


class VisionConfigError(Error, ValueError):
    """A vision parameter, intrinsic or input shape is invalid (raised before any jit)."""


@pytree_dataclass
class VisionOutput:
    """One vision estimate, in the camera optical frame c (z along the view, x right, y down).

    n_s_c: (3,) unit surface normal, oriented along the viewing direction, i.e. INTO the
        surface (n_s_c[2] > 0). The paper's PCA normal has no sign; this orientation is the
        one its re-alignment needs (r_z' = n_s^0 = R_0_c n_s_c, eq:ZProjection, with the ee z
        axis pointing at the surface).
    e1_c, e2_c: (3,) principal in-plane directions (long, short edge of the segment;
        eigenvectors of the largest and middle eigenvalue). Signs: e1_c[0] >= 0, and
        e2_c = n_s_c x e1_c so that [e1, e2, n] is right-handed.
    l_s: () local curvature |lambda_3 / tr(Sigma)| (paper Eq:localcurvature), lambda_3 the
        smallest eigenvalue of the segment's covariance Sigma. Unitless, in [0, 1/3].
    theta_rad: () |acos(n_s_c . [0, 0, 1])| (paper eq:visual_error), rad, in [0, pi/2].
    valid: () float, 1.0 if this frame gave a usable estimate, 0.0 if it is a fallback.
    capture_time_s: () capture time of the frame this output was computed from, s. In a
        fallback the geometry fields are older (the last valid frame's); the capture time is
        still this frame's (the choice the paper leaves open: the output is "released" for
        this frame).
    """

    n_s_c: Any
    e1_c: Any
    e2_c: Any
    l_s: Any
    theta_rad: Any
    valid: Any
    capture_time_s: Any

    @staticmethod
    def default(capture_time_s: float = 0.0) -> "VisionOutput":
        """The output before any valid frame: n = [0, 0, 1], theta = 0, l_s = 0, valid = 0;
        in the library's float dtype (`vaufic_jax._dtypes`)."""
        f = default_float()
        return VisionOutput(
            n_s_c=jnp.array([0.0, 0.0, 1.0], f),
            e1_c=jnp.array([1.0, 0.0, 0.0], f),
            e2_c=jnp.array([0.0, 1.0, 0.0], f),
            l_s=jnp.zeros((), f),
            theta_rad=jnp.zeros((), f),
            valid=jnp.zeros((), f),
            capture_time_s=jnp.asarray(capture_time_s, f),
        )

    @staticmethod
    def fallback(last: "VisionOutput", capture_time_s: Any = None) -> "VisionOutput":
        """A degenerate frame's output: `last`'s geometry (so the last valid normal, or the
        default before any valid frame) with valid = 0; capture time of this frame if given."""
        t = last.capture_time_s if capture_time_s is None else capture_time_s
        f = jnp.result_type(last.valid, default_float())
        return last.replace(valid=jnp.zeros((), f), capture_time_s=jnp.asarray(t, f))

    @staticmethod
    def select(ok: Any, new: "VisionOutput", last: "VisionOutput") -> "VisionOutput":
        """`new` where `ok` (scalar bool), else `VisionOutput.fallback(last, new's time)`.

        Works under jit and vmap; the unselected branch may hold NaNs (a double `where` at the
        producer keeps their gradients out).
        """
        old = VisionOutput.fallback(last, new.capture_time_s)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old)


def pca_frame(lam: Any, V: Any, xp: Any = jnp) -> tuple[Any, Any, Any, Any, Any]:
    """Orient PCA eigenvectors by the contract of `VisionOutput` (numpy or jax.numpy: `xp`).

    lam: (3,) eigenvalues in ascending order; V: (3, 3) eigenvectors in columns.
    Returns (n_s_c, e1_c, e2_c, l_s, theta_rad). theta is computed as
    atan2(|n_xy|, n_z), equal to acos(n_z) for a unit n but with finite gradients at n_z = 1.
    """
    n = V[:, 0]
    n = n * xp.where(n[2] < 0.0, -1.0, 1.0)
    e1 = V[:, 2]
    e1 = e1 * xp.where(e1[0] < 0.0, -1.0, 1.0)
    e2 = xp.cross(n, e1)
    trace = xp.sum(lam)
    l_s = xp.abs(lam[0] / xp.where(trace > 0.0, trace, 1.0))
    nxy2 = n[0] ** 2 + n[1] ** 2
    nxy = xp.where(nxy2 > 0.0, xp.sqrt(xp.where(nxy2 > 0.0, nxy2, 1.0)), 0.0)
    theta = xp.abs(xp.arctan2(nxy, n[2]))
    return n, e1, e2, l_s, theta
