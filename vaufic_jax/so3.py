"""SO(3) exponential, logarithm and fractional power, safe for `jax.grad` everywhere.

The logarithm goes through a unit quaternion (Shepperd's branch choice), so it is accurate
at the identity and at a half turn, where ``acos((tr R - 1) / 2)`` is not.
"""

import jax.numpy as jnp

from vaufic_jax._pytree import array_args

_SMALL = 1e-6  # rad: below this angle, series expansions replace sin(t)/t and friends


@array_args
def hat(w: jnp.ndarray) -> jnp.ndarray:
    """Skew-symmetric matrix (3, 3) with hat(w) @ v == cross(w, v)."""
    x, y, z = w[0], w[1], w[2]
    o = jnp.zeros_like(x)
    return jnp.array([[o, -z, y], [z, o, -x], [-y, x, o]])


@array_args
def exp(w: jnp.ndarray) -> jnp.ndarray:
    """Rotation matrix (3, 3) of the rotation vector w (3,) [rad] (Rodrigues)."""
    t2 = jnp.dot(w, w)
    small = t2 < _SMALL**2
    t2_safe = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(t2_safe)
    a = jnp.where(small, 1.0 - t2 / 6.0, jnp.sin(t) / t)  # sin t / t
    b = jnp.where(small, 0.5 - t2 / 24.0, (1.0 - jnp.cos(t)) / t2_safe)  # (1 - cos t) / t^2
    K = hat(w)
    return jnp.eye(3, dtype=w.dtype) + a * K + b * (K @ K)


@array_args
def to_quaternion(R: jnp.ndarray) -> jnp.ndarray:
    """Unit quaternion (4,) [w, x, y, z] with w >= 0 of the rotation matrix R (3, 3)."""
    tr = jnp.trace(R)
    d = jnp.diagonal(R)
    # The four candidates of Shepperd's method; the one with the largest norm is exact.
    cands = jnp.stack(
        [
            jnp.array([1.0 + tr, R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]),
            jnp.array(
                [R[2, 1] - R[1, 2], 1.0 + 2 * d[0] - tr, R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]]
            ),
            jnp.array(
                [R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], 1.0 + 2 * d[1] - tr, R[1, 2] + R[2, 1]]
            ),
            jnp.array(
                [R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], 1.0 + 2 * d[2] - tr]
            ),
        ]
    )
    k = jnp.argmax(jnp.array([tr, d[0], d[1], d[2]]))
    q = cands[k]
    q = q / jnp.sqrt(jnp.dot(q, q))
    return jnp.where(q[0] < 0, -q, q)


@array_args
def log(R: jnp.ndarray) -> jnp.ndarray:
    """Rotation vector (3,) [rad], angle in [0, pi], of the rotation matrix R (3, 3)."""
    q = to_quaternion(R)
    v, w = q[1:], q[0]
    s2 = jnp.dot(v, v)
    small = s2 < _SMALL**2
    s = jnp.sqrt(jnp.where(small, 1.0, s2))
    # angle = 2 atan2(|v|, w); rotation vector = angle * v / |v|, -> 2 v / w near identity.
    scale = jnp.where(small, 2.0 / w * (1.0 - s2 / (3.0 * w * w)), 2.0 * jnp.arctan2(s, w) / s)
    return scale * v


@array_args
def power(R: jnp.ndarray, zeta: jnp.ndarray) -> jnp.ndarray:
    """R^zeta = exp(zeta log R): the geodesic fraction zeta in [0, 1] of the rotation R."""
    return exp(zeta * log(R))


@array_args
def angle_between(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Angle [rad] in [0, pi] between vectors a (3,) and b (3,), via atan2 (grad-safe)."""
    c = jnp.cross(a, b)
    s2 = jnp.dot(c, c)
    s = jnp.sqrt(jnp.where(s2 > 0, s2, 1.0))
    return jnp.arctan2(jnp.where(s2 > 0, s, 0.0), jnp.dot(a, b))
