"""Unified force-impedance control (paper Sec. II-A): pose error, damping, PI force law.

Frames: everything here is in the end-effector frame (ee); the composed law rotates the
final wrench to the base frame with blkdiag(R_0_ee, R_0_ee) (paper eq. frc). Because the
gains are diagonal in the ee frame (eq. stiffness: K_C,t = rho R K_max,t R^T), computing
in the ee frame and rotating once is the same law with fewer products.
"""

import jax.numpy as jnp

from vaufic_jax import so3
from vaufic_jax._pytree import array_args


@array_args
def pose_error_ee(
    p_0_ee: jnp.ndarray, R_0_ee: jnp.ndarray, p_0_d: jnp.ndarray, R_0_d: jnp.ndarray
) -> jnp.ndarray:
    """x~^ee = x - x_d (6,) in the ee frame: [R^T (p - p_d); log(R_d^T R)] [m, rad].

    Orientation error representation (paper: x~ = x - x_d, unspecified): the rotation vector
    of R_d^T R. It is the geodesic error, so -K x~ is a spring along the shortest rotation,
    the same geodesic the re-alignment low-pass (R_d R_init^T)^zeta follows; and its axis
    has the same coordinates in the desired and the current frame. Valid up to pi.
    """
    p_err_ee = R_0_ee.T @ (p_0_ee - p_0_d)
    r_err_ee = so3.log(R_0_d.T @ R_0_ee)
    return jnp.concatenate([p_err_ee, r_err_ee])


@array_args
def damping_ee(
    K_max_ee: jnp.ndarray, damping_ratio: jnp.ndarray, Lambda_ee: jnp.ndarray
) -> jnp.ndarray:
    """D_C (6,) diagonal in the ee frame: D_jj = 2 zeta_j sqrt(K_max,j Lambda_jj) [N s/m, N m s].

    Table I's "damping coefficient" diag[0.7, 0.7, 0.7, 1, 1, 1] is read as damping ratios.
    The design stiffness is K_max (not the current rho_align K_max), so D stays positive
    definite and constant in magnitude while rho_align -> 0 (the compliant re-alignment
    phase still damps the free motion), and D carries no stiffness derivative into the
    tank balance. Lambda_ee is the Cartesian inertia in the ee frame; its diagonal is used.
    """
    kl = K_max_ee * jnp.maximum(jnp.diagonal(Lambda_ee), 0.0)
    pos = kl > 0.0  # sqrt is not differentiable at 0 (K_max = 0 is allowed): double where
    return 2.0 * damping_ratio * jnp.where(pos, jnp.sqrt(jnp.where(pos, kl, 1.0)), 0.0)


@array_args
def force_pi(
    f_d_ee: jnp.ndarray,
    f_ext_ee: jnp.ndarray,
    integral_ee: jnp.ndarray,
    K_p: jnp.ndarray,
    K_i: jnp.ndarray,
    axes_ee: jnp.ndarray,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """PI force law in the ee frame (paper eq. frc), returning (f_f^ee (6,), f~^ee (6,)).

    f_f^ee = f_d + K_p f~ + K_i int f~ dt, with f~ = axes * (f_d - f_ext).

    Sign (docs/paper_readings.md, reading 1): f_ext is the wrench the robot exerts ON the
    surface, so the goal is f_ext -> f_d. The paper writes f~ = f_ext - f_d, which in rigid
    contact gives positive feedback (the integral diverges); we use f~ = f_d - f_ext, which
    converges.
    Axes: Table I gives K_p = 0.6 I, K_i = 0.3 I on all six axes; with zero desired lateral
    force, PI on the lateral axes would fight the friction that motion tracking must
    overcome and wind up. `axes_ee` selects the axes where force is controlled (default:
    ee z, where the policy pushes); all ones reproduces the literal 6-D law.
    """
    f_err_ee = axes_ee * (f_d_ee - f_ext_ee)
    f_f_ee = f_d_ee + K_p * f_err_ee + K_i * integral_ee
    return f_f_ee, f_err_ee


@array_args
def integrate_force_error(
    integral_ee: jnp.ndarray, f_err_ee: jnp.ndarray, rho_frc: jnp.ndarray, limit_ns, dt: float
) -> jnp.ndarray:
    """int f~ dt (6,) [N s], integrated only as far as the force loop is active (rho_frc),
    and clamped to +-limit_ns (anti-windup; the paper gives none): while the shaping
    function has switched force control off (contact lost) the integral is frozen."""
    return jnp.clip(integral_ee + dt * rho_frc * f_err_ee, -limit_ns, limit_ns)
