"""The oracle vision (`vision.oracle`): the robust mean normal of the patch under the tool,
against the analytic normal on smooth curvatures, on a step's edge (where the two must
differ), its gradients, and the in-loop mode and the reference loop using it."""

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from vaufic_jax.scenes import sampler, surfaces

from vaufic_jax.vision import oracle

SMOOTH_KINDS = tuple(k for k in sampler.KINDS if k != "step")
# The patch's mean normal equals the centre's up to the surface's third derivatives over the
# 30 mm patch (a symmetric patch cancels the second-order terms): measured <= 0.7 deg on most
# sampled smooth kinds (the paper's part: 0.3 deg), 1.1 deg on a dip and a convex cylinder
# where the feature blends into the plane (the patch is not symmetric there); bound 2 deg.
SMOOTH_TOL_DEG = 2.0
# On a plane every normal is the same: float32 rounding of ~300 unit vectors summed, ~1e-5 rad.
PLANE_TOL_DEG = 1e-3
DOWN = jnp.array([0.0, 0.0, -1.0])


def _angle_deg(a, b) -> np.ndarray:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, -1)))


def _on_surface(s, xy: np.ndarray) -> jax.Array:
    p = jnp.concatenate([jnp.asarray(xy, jnp.float32), jnp.zeros((len(xy), 1))], -1)
    z = jax.vmap(lambda q: surfaces.height_0(s, q))(p)
    return p.at[:, 2].set(z)


def _oracle_and_analytic(s, p):
    n_or = jax.vmap(lambda q: oracle.oracle_normal_0(s, q, DOWN))(p)
    n_an = -jax.vmap(lambda q: surfaces.normal_0(s, q))(p)
    return np.asarray(n_or), np.asarray(n_an)


def _xy_in_footprint(rng: np.random.Generator, n: int) -> np.ndarray:
    """n base-frame xy inside the sampled features' extent (`SurfaceLimits.feature_half_*`)."""
    return surfaces.P_0_SURFACE[:2] + rng.uniform([-0.08, -0.18], [0.08, 0.18], (n, 2))


def test_oracle_equals_the_analytic_normal_on_a_plane():
    s = surfaces.tilted_plane(0.1, -0.05)
    p = _on_surface(s, _xy_in_footprint(np.random.default_rng(0), 16))
    n_or, n_an = _oracle_and_analytic(s, p)
    assert np.all(_angle_deg(n_or, n_an) < PLANE_TOL_DEG)
    assert np.all(n_or[:, 2] < 0)  # into the surface


def test_oracle_is_the_analytic_normal_on_smooth_curvatures():
    s_all, kinds = sampler.sample_surfaces(
        jax.random.key(3), 2 * len(SMOOTH_KINDS), kinds=SMOOTH_KINDS, return_kinds=True
    )
    rng = np.random.default_rng(1)
    worst = {}
    for s, kind in zip(surfaces.unstack(s_all), kinds):
        p = _on_surface(s, _xy_in_footprint(rng, 12))
        n_or, n_an = _oracle_and_analytic(s, p)
        worst[kind] = max(worst.get(kind, 0.0), float(_angle_deg(n_or, n_an).max()))
    assert max(worst.values()) < SMOOTH_TOL_DEG, worst


def test_oracle_sees_the_plateau_at_a_step_edge():
    s = surfaces.step(height_m=0.028, width_m=0.0025)
    y = np.linspace(0.02, 0.08, 61)  # across the edge at y = 0.05
    p = _on_surface(s, surfaces.P_0_SURFACE[:2] + np.stack([np.zeros_like(y), y], -1))
    n_or, n_an = _oracle_and_analytic(s, p)
    tilt_or = _angle_deg(n_or, DOWN)
    tilt_an = _angle_deg(n_an, DOWN)
    assert tilt_an.max() > 60.0  # the edge face under the tool
    assert tilt_or.max() < 2.0  # the oracle: the plateaus' normal (measured <= 1 deg)


@pytest.mark.parametrize("kind", ["paper", "flat", "step"])
def test_oracle_is_differentiable_in_the_tool_pose(kind):
    """Finite gradients everywhere (on a plane every normal equals the mean: an angle's
    derivative is infinite there), and equal to central differences where the normal turns."""
    s = {"paper": surfaces.paper_surface(), "flat": surfaces.flat(), "step": surfaces.step()}[kind]
    p0 = _on_surface(s, surfaces.P_0_SURFACE[None, :2] + np.array([[0.0, 0.03]]))[0]

    def tilt(y):
        n = oracle.oracle_normal_0(s, p0.at[1].add(y), DOWN)
        return n[1]

    g = jax.grad(tilt)(0.0)
    assert np.isfinite(g)
    if kind == "paper":
        h = 1e-3
        fd = (tilt(h) - tilt(-h)) / (2 * h)
        assert abs(g - fd) <= 0.05 * abs(fd) + 1e-4
    jac = jax.jacobian(lambda p: oracle.oracle_normal_0(s, p, DOWN))(p0)
    assert np.all(np.isfinite(np.asarray(jac)))


def test_reference_loop_oracle_is_the_loop_oracle():
    s = surfaces.paper_surface()
    p = np.asarray(
        _on_surface(s, surfaces.P_0_SURFACE[None, :2] + np.array([[0.01, 0.02]]))[0], float
    )
    z = np.array([0.1, 0.0, -1.0]) / np.linalg.norm([0.1, 0.0, -1.0])
    n_np = oracle.oracle_normal_0_np(s, p, z)
    n_jax = np.asarray(oracle.oracle_normal_0(s, jnp.asarray(p, jnp.float32), jnp.asarray(z)))
    assert n_np.dtype == np.float64 and np.allclose(n_np, n_jax, atol=1e-6)
