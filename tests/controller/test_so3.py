"""SO(3) exp / log / power (vaufic_jax.so3) against scipy, at the identity and a half turn,
and their gradients (finite, and equal to the analytic ones at the identity)."""

import numpy as np

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split

import jax
import jax.numpy as jnp
import pytest
from scipy.spatial.transform import Rotation

from vaufic_jax import so3

# float32 against scipy in float64. Bounds from the rounding analysis, valid on any IEEE CPU
# (FMA contraction and vector code change which float32 value comes out, not the bound):
ROT_ATOL = 2e-6  # Rodrigues: ~10 roundings of entries <= 1, half an ulp each (3e-8): 3e-7
VEC_ATOL = 2e-6  # log via the quaternion: ~15 roundings of O(1) values, away from pi
# Within 1e-3 rad of pi the axis comes from the quaternion's vector part |v| ~ 1 but its angle
# from w ~ 5e-4: a rounding of w (3e-8 of O(1) inputs, amplified by the 1 + tr cancellation,
# ~1e3) moves the angle by ~6e-5 rad.
PI_ATOL = 2e-4
GRAD_ATOL = 1e-5  # Jacobian entries of exp at 0: a handful of roundings of O(1) terms

exp_b = jax.jit(jax.vmap(so3.exp))
log_b = jax.jit(jax.vmap(so3.log))
power_b = jax.jit(jax.vmap(so3.power))
jac_log_exp = jax.jit(jax.jacrev(lambda x: so3.log(so3.exp(x))))  # identity where log o exp = id


def _rotvecs(rng, n, lo, hi):
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return (u * rng.uniform(lo, hi, (n, 1))).astype(np.float32)


def test_rank_promotion_is_strict():
    """conftest.py makes implicit rank promotion an error for the whole suite."""
    with pytest.raises(ValueError, match="rank"):
        jnp.ones(3) + jnp.ones((2, 3))


def test_hat_is_cross_product():
    rng = np.random.default_rng(0)
    w, v = rng.normal(size=(2, 3)).astype(np.float32)
    np.testing.assert_allclose(so3.hat(jnp.asarray(w)) @ v, np.cross(w, v), rtol=1e-6)


@pytest.mark.parametrize(
    "lo,hi",
    [(0.0, 1e-7), (1e-7, 1e-5), (1e-5, 1e-2), (1e-2, 3.0), (3.0, np.pi - 1e-3)],
    ids=["tiny", "below_series", "small", "generic", "near_pi"],
)
def test_exp_log_round_trip_and_scipy(lo, hi):
    rng = np.random.default_rng(int(1e6 * hi) % 2**31)
    w = _rotvecs(rng, 64, lo, hi)
    R = np.asarray(exp_b(jnp.asarray(w)))
    np.testing.assert_allclose(
        R, Rotation.from_rotvec(w.astype(np.float64)).as_matrix(), atol=ROT_ATOL
    )
    w_back = np.asarray(log_b(jnp.asarray(R)))
    np.testing.assert_allclose(w_back, w, atol=VEC_ATOL)
    # log vs scipy on the same float32 matrices
    np.testing.assert_allclose(
        w_back, Rotation.from_matrix(R.astype(np.float64)).as_rotvec(), atol=VEC_ATOL
    )


def test_log_near_and_at_pi():
    """Within 1e-3 rad of a half turn the angle is still right and exp(log R) = R; at exactly
    pi the axis is recovered up to sign (both are the same rotation)."""
    rng = np.random.default_rng(1)
    w = _rotvecs(rng, 64, np.pi - 1e-3, np.pi)
    R = np.asarray(exp_b(jnp.asarray(w)))
    w_back = np.asarray(log_b(jnp.asarray(R)))
    np.testing.assert_allclose(
        np.linalg.norm(w_back, axis=1), np.linalg.norm(w, axis=1), atol=PI_ATOL
    )
    same = np.abs(w_back - w).max(axis=1) < PI_ATOL
    flipped = np.abs(w_back + w).max(axis=1) < PI_ATOL  # angle pi: w and -w coincide
    assert np.all(same | flipped)
    np.testing.assert_allclose(np.asarray(exp_b(jnp.asarray(w_back))), R, atol=10 * ROT_ATOL)
    for axis in np.eye(3, dtype=np.float32):  # exact half turns about the axes
        R_pi = Rotation.from_rotvec(np.pi * axis.astype(np.float64)).as_matrix().astype(np.float32)
        wp = np.asarray(so3.log(jnp.asarray(R_pi)))
        assert np.linalg.norm(wp) == pytest.approx(np.pi, abs=1e-5)
        np.testing.assert_allclose(np.abs(wp), np.pi * axis, atol=1e-5)


def test_log_of_identity_and_quaternion_sign():
    np.testing.assert_array_equal(log_b(jnp.eye(3)[None])[0], np.zeros(3))
    rng = np.random.default_rng(2)
    R = np.asarray(exp_b(jnp.asarray(_rotvecs(rng, 32, 0, np.pi))))
    q = np.asarray(jax.jit(jax.vmap(so3.to_quaternion))(jnp.asarray(R)))
    q_ref = Rotation.from_matrix(R.astype(np.float64)).as_quat(scalar_first=True)
    q_ref *= np.sign(q_ref[:, :1])  # w >= 0
    np.testing.assert_allclose(q, q_ref, atol=5e-6)  # Shepperd: ~20 roundings of O(1): 6e-7
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)


@jax.jit
def _identity_grads():
    """The gradients checked below, in one compile."""
    J_exp = jax.jacfwd(so3.exp)(jnp.zeros(3))  # (3, 3, 3)
    w = jnp.array([[0.0, 0, 0], [1e-8, 1e-8, 1e-8], [1e-4, 0, 0], [0.3, -0.2, 0.1]])
    J_log_exp = jax.vmap(jax.jacrev(lambda x: so3.log(so3.exp(x))))(w)
    g_log = jax.grad(lambda R: jnp.sum(so3.log(R) ** 2 + so3.log(R)))(jnp.eye(3))
    g_angle = jax.grad(lambda a: so3.angle_between(a, jnp.array([0.0, 0, 2])))(
        jnp.array([0.0, 0, 1])
    )
    g_power = jax.grad(lambda z: jnp.sum(so3.power(jnp.eye(3), z)))(jnp.float32(0.5))
    return J_exp, J_log_exp, g_log, g_angle, g_power


def test_gradients_finite_and_exact_at_identity():
    """d exp / dw at 0 is hat(e_k); d (log o exp) / dw is the identity at 0 and near it;
    gradients of log at R = I, of angle_between for parallel vectors and of power at the
    identity are finite."""
    J_exp, J_log_exp, *grads = _identity_grads()
    for k, (x, y, z) in enumerate(np.eye(3)):
        hat_k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])  # d exp(w) / d w_k at w = 0
        np.testing.assert_allclose(J_exp[:, :, k], hat_k, atol=GRAD_ATOL)
    np.testing.assert_allclose(J_log_exp, np.broadcast_to(np.eye(3), (4, 3, 3)), atol=1e-4)
    assert all(np.all(np.isfinite(g)) for g in grads)


def test_gradient_near_pi_finite():
    w = jnp.asarray([0.0, 0.0, np.pi - 1e-4], jnp.float32)
    J = jac_log_exp(w)
    assert np.all(np.isfinite(J))
    # 1e-4 rad from pi the axis is known to eps32 / 1e-4 = 6e-4 relative, J amplifies by <= ~10
    np.testing.assert_allclose(J, np.eye(3), atol=5e-2)


def test_power_endpoints_and_geodesic():
    rng = np.random.default_rng(3)
    w = _rotvecs(rng, 32, 0, np.pi - 0.01)
    R = exp_b(jnp.asarray(w))
    n = len(w)
    np.testing.assert_allclose(
        power_b(R, jnp.zeros(n)), np.broadcast_to(np.eye(3), (n, 3, 3)), atol=ROT_ATOL
    )
    np.testing.assert_allclose(power_b(R, jnp.ones(n)), R, atol=10 * ROT_ATOL)
    z = rng.uniform(0, 1, n).astype(np.float32)
    want = np.stack(
        [Rotation.from_rotvec(zk * wk.astype(np.float64)).as_matrix() for zk, wk in zip(z, w)]
    )
    np.testing.assert_allclose(power_b(R, jnp.asarray(z)), want, atol=10 * ROT_ATOL)


def test_angle_between_matches_acos():
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(2, 64, 3)).astype(np.float32)
    got = jax.jit(jax.vmap(so3.angle_between))(jnp.asarray(a), jnp.asarray(b))
    a64, b64 = a.astype(np.float64), b.astype(np.float64)
    cos = np.sum(a64 * b64, 1) / np.linalg.norm(a64, axis=1) / np.linalg.norm(b64, axis=1)
    # atan2(|a x b|, a . b) in float32: ~10 roundings of O(|a||b|) values, relative to
    # |a||b|: <= 10 * 6e-8 rad (acos is taken in float64 here)
    np.testing.assert_allclose(got, np.arccos(cos), atol=2e-6)
    assert float(so3.angle_between(jnp.array([0.0, 0, 1]), jnp.array([0.0, 0, 3]))) == 0.0
    assert float(
        so3.angle_between(jnp.array([0.0, 0, 1]), jnp.array([0.0, 0, -3]))
    ) == pytest.approx(np.pi)
