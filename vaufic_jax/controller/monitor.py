"""Online contact alignment monitor (paper Sec. II-B, eqs. error and metric)."""

import jax.numpy as jnp

from vaufic_jax._pytree import array_args


@array_args
def alignment_metric(
    f_ext_ee: jnp.ndarray,
    x_err_ee: jnp.ndarray,
    theta_rad: jnp.ndarray,
    l_s: jnp.ndarray,
    alpha: jnp.ndarray,
    xi: jnp.ndarray,
    gamma: jnp.ndarray,
    C_m: jnp.ndarray,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(C, h): C = |alpha |f_ext^ee . x~^ee| + xi theta + gamma l_s|, h = 1 - C / C_m.

    f_ext^ee . x~^ee mixes N m (force times position error) and N m rad (moment times
    orientation error), as the paper's 6-D product does. h <= 1; h < 0 once C > C_m.
    On the paper's surface C is mostly the translational product (friction times the
    tracking lag) and stays below C_m once aligned (docs/paper_readings.md, reading 12).
    """
    tactile = jnp.abs(jnp.dot(f_ext_ee, x_err_ee))
    C = jnp.abs(alpha * tactile + xi * theta_rad + gamma * l_s)
    return C, 1.0 - C / C_m
