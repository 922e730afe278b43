"""Force-motion policies in the end-effector frame (paper Sec. III-B)."""

import jax.numpy as jnp

from vaufic_jax._dtypes import default_float
from vaufic_jax._pytree import array_args, pytree_dataclass


@pytree_dataclass
class WipingPolicy:
    """f_d^ee = force_ee; x_d^ee(t) = [r sin(w t), r (cos(w t) - 1) + v t, 0, 0, 0, 0].

    The paper's policy: force_ee = [0, 0, 15, 0, 0, 0] N, r = 0.04 m, w = 2 rad/s,
    v = -0.005 m/s. Positions are relative to the anchor where the policy (re)starts.
    """

    force_ee: jnp.ndarray  # (6,) [N, N m]
    radius_m: jnp.ndarray  # ()
    omega_rad_s: jnp.ndarray  # ()
    drift_m_s: jnp.ndarray  # () along ee y

    @array_args
    def motion_ee(self, t_s: jnp.ndarray) -> jnp.ndarray:
        """x_d^ee(t) (6,): translation [m] and rotation vector [rad] (zero here)."""
        wt = self.omega_rad_s * t_s
        x = self.radius_m * jnp.sin(wt)
        y = self.radius_m * (jnp.cos(wt) - 1.0) + self.drift_m_s * t_s
        z = jnp.zeros_like(x)
        return jnp.stack([x, y, z, z, z, z])

    @array_args
    def force_ee_at(self, t_s: jnp.ndarray) -> jnp.ndarray:
        """f_d^ee(t) (6,) [N, N m]: constant for the wiping policy."""
        return self.force_ee + 0.0 * t_s


def wiping_policy(
    force_z_n: float = 15.0,
    radius_m: float = 0.04,
    omega_rad_s: float = 2.0,
    drift_m_s: float = -0.005,
) -> WipingPolicy:
    """A wiping policy pushing force_z_n along ee z (defaults: the paper's, Sec. III-B), in the
    library's float dtype (`_dtypes`)."""
    f = default_float()
    return WipingPolicy(
        force_ee=jnp.array([0.0, 0.0, force_z_n, 0.0, 0.0, 0.0], f),
        radius_m=jnp.asarray(radius_m, f),
        omega_rad_s=jnp.asarray(omega_rad_s, f),
        drift_m_s=jnp.asarray(drift_m_s, f),
    )


def paper_policy() -> WipingPolicy:
    """The paper's wiping policy (Sec. III-B), in the library's float dtype (`_dtypes`)."""
    return wiping_policy()
