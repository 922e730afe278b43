"""Re-alignment to the seen surface normal (paper Sec. II-B, eqs. SN2base to lowpassfilter).

When rho_align reaches 0 the robot is compliant in translation: the desired translation is
reset to the actual one, a desired orientation is built from the surface normal, the
commanded orientation moves to it along the geodesic (R_d R_init^T)^zeta R_init over T,
and the force-motion policy is re-expressed in the new frame.
"""

import jax.numpy as jnp

from vaufic_jax import so3
from vaufic_jax._pytree import array_args, pytree_dataclass
from vaufic_jax.controller import switches
from vaufic_jax.controller.switches import Smoothing


@pytree_dataclass
class RealignState:
    """R_init_0, R_target_0 (3, 3): ends of the running rotation; t_start_s (); offset_0
    (3,) [m]: the policy anchor, so the desired position is offset_0 + R_target x_d,t^ee(t).
    R_target is also the frame the policy is expressed in (the paper's "new frame")."""

    R_init_0: jnp.ndarray
    R_target_0: jnp.ndarray
    t_start_s: jnp.ndarray
    offset_0: jnp.ndarray


@array_args
def desired_rotation_from_normal(R_0_ee: jnp.ndarray, n_s_0: jnp.ndarray) -> jnp.ndarray:
    """R^0_ee,d (3, 3) from the surface normal n_s^0 (3,) pointing into the surface.

    Steps i-iv: r_x from the current orientation, projected on the plane orthogonal to
    n_s^0 (eq. XProjection), r_y' = r_z' x r_x' (eq. YProjection), r_z' = n_s^0. The paper
    leaves r_x' unnormalised; we normalise it so R is a rotation. If r_x is (nearly)
    parallel to the normal, the current r_y is projected instead and r_x' = r_y' x r_z'.
    """
    n = n_s_0 / jnp.linalg.norm(n_s_0)
    r_x, r_y = R_0_ee[:, 0], R_0_ee[:, 1]
    px = r_x - jnp.dot(r_x, n) * n
    py = r_y - jnp.dot(r_y, n) * n
    use_x = jnp.dot(px, px) > 1e-6
    px_u = px / jnp.sqrt(jnp.where(use_x, jnp.dot(px, px), 1.0))
    py_u = py / jnp.sqrt(jnp.where(use_x, 1.0, jnp.dot(py, py)))
    rx = jnp.where(use_x, px_u, jnp.cross(py_u, n))
    ry = jnp.cross(n, rx)
    return jnp.stack([rx, ry, n], axis=1)


@array_args
def lowpass_rotation(R_init: jnp.ndarray, R_target: jnp.ndarray, zeta: jnp.ndarray) -> jnp.ndarray:
    """R_input = (R_target R_init^T)^zeta R_init (eq. lowpassfilter); zeta in [0, 1]."""
    return so3.power(R_target @ R_init.T, zeta) @ R_init


@array_args
def init(p_0_ee: jnp.ndarray, R_0_ee: jnp.ndarray, x_d_t_ee_0: jnp.ndarray, T_s, t0_s=0.0):
    """Start with no rotation running (zeta = 1) and the policy anchored at the pose."""
    return RealignState(
        R_init_0=R_0_ee,
        R_target_0=R_0_ee,
        t_start_s=jnp.asarray(t0_s - T_s, dtype=p_0_ee.dtype),
        offset_0=p_0_ee - R_0_ee @ x_d_t_ee_0,
    )


@array_args
def zeta(state: RealignState, t_s, T_s) -> jnp.ndarray:
    """Progress zeta = (t - t_start) / T of the running rotation (eq. zeta), in [0, 1]."""
    return jnp.clip((t_s - state.t_start_s) / T_s, 0.0, 1.0)


@array_args
def update(
    state: RealignState,
    *,
    t_s,
    rho_align,
    rho_threshold,
    T_s,
    p_0_ee,
    R_0_ee,
    n_s_0,
    normal_ok,
    x_d_t_ee,
    sm: Smoothing,
) -> tuple[RealignState, jnp.ndarray, jnp.ndarray]:
    """One step of the re-alignment logic; returns (state, R_cmd_0 (3, 3), reset weight).

    Trigger (paper: "when rho_align equals zero"): rho_align <= rho_threshold, since
    rho_align settles near -rho_min / h > 0 under misalignment and never reaches 0 exactly.
    While triggered the desired translation is reset to the actual one, every step (smooth
    form: blended with a logistic weight in rho_align / threshold).
    A new rotation starts when triggered, no rotation is running (a trigger during one is
    ignored: the low-pass finishes first) and a normal is available (normal_ok); it starts
    from the currently commanded orientation, so the command stays continuous. Starting a
    rotation is a discrete event in both modes (there is no half-started re-alignment);
    gradients flow through the continuous signals around it.
    x_d_t_ee: the policy's translation x_d,t^ee(t) (3,).
    """
    z = zeta(state, t_s, T_s)
    R_cmd_now = lowpass_rotation(state.R_init_0, state.R_target_0, z)
    triggered = rho_align <= rho_threshold
    start = triggered & (z >= 1.0) & normal_ok
    R_target_new = jnp.where(start, desired_rotation_from_normal(R_0_ee, n_s_0), state.R_target_0)
    # Re-express the anchor in the new frame so the desired position does not jump.
    offset = state.offset_0 + (state.R_target_0 - R_target_new) @ x_d_t_ee
    if sm.enabled:
        w = switches.heaviside(1.0 - rho_align / jnp.maximum(rho_threshold, 1e-9), sm)
    else:
        w = triggered.astype(offset.dtype)
    offset = w * (p_0_ee - R_target_new @ x_d_t_ee) + (1.0 - w) * offset
    new = RealignState(
        R_init_0=jnp.where(start, R_cmd_now, state.R_init_0),
        R_target_0=R_target_new,
        t_start_s=jnp.where(start, t_s, state.t_start_s),
        offset_0=offset,
    )
    R_cmd = lowpass_rotation(new.R_init_0, new.R_target_0, zeta(new, t_s, T_s))
    return new, R_cmd, w
