"""Invariants of the shaping functions and re-alignment (paper Sec. II-B, II-C): rho_align
stays in [0, 1], the smooth-mode switches are continuous, the re-alignment rotations are
orthonormal geodesics with the right endpoints."""

import numpy as np

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split

import jax
import jax.numpy as jnp
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from vaufic_jax import controller as ctl
from vaufic_jax.controller import realign, shaping, tanks
from vaufic_jax.controller.switches import EXACT, Smoothing

SMOOTH = Smoothing(enabled=True)

# --- named tolerances ---------------------------------------------------------------------
# One float32 tank update S + dt (credit - sigma P): the product's rounding (eps32 times a draw
# of at most S - S_min < 31 J: 1.9e-6 J) and the sum's (ulp(32 J) / 2 = 1.9e-6 J), so a tank
# ends at most ~4e-6 J below its lower limit, on any CPU (an FMA only drops a rounding).
TANK_TOL_J = 1e-5
# Orthonormality, endpoints, geodesic distances of float32 rotations: products of <= ~5
# rotations, each entry ~3 roundings per product of O(1) values: 15 * 6e-8 = 1e-6 (any CPU).
ROT_ATOL = 1e-5


def rotvec_strategy(max_angle=np.pi - 0.05):
    """Rotation vectors with angles in [0, max_angle]."""
    unit = st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 1e-3)
    return st.builds(
        lambda u, a: np.asarray(u) / np.linalg.norm(u) * a, unit, st.floats(0, max_angle)
    )


def _exp(w):
    return Rotation.from_rotvec(np.asarray(w, np.float64)).as_matrix()


def _angle(R):
    return np.linalg.norm(Rotation.from_matrix(np.asarray(R, np.float64)).as_rotvec())


# ============================================================================================
# rho_align stays in [0, 1]
# ============================================================================================
_rho_step = {
    sm: jax.jit(lambda r, h, m, dt, sm=sm: shaping.rho_align_step(r, h, m, dt, sm))
    for sm in (EXACT, SMOOTH)
}


@given(
    rho=st.floats(0.0, 1.0, width=32),
    h=st.one_of(
        st.floats(float(np.finfo(np.float32).min), 1.0, width=32),
        st.sampled_from(
            [float(np.finfo(np.float32).min), -1e30, -1e10, -1.0, -1e-30, 0.0, 1e-30, 1.0]
        ),
    ),
    rho_min=st.floats(1e-8, 1.0),  # rounded to float32 below
    dt=st.floats(1e-7, 0.01),
    smooth=st.booleans(),
)
def test_rho_align_in_unit_interval(rho, h, rho_min, dt, smooth):
    f = _rho_step[SMOOTH if smooth else EXACT]
    r = float(f(jnp.float32(rho), jnp.float32(h), jnp.float32(rho_min), jnp.float32(dt)))
    assert np.isfinite(r) and 0.0 <= r <= 1.0


@given(hs=st.lists(st.floats(-1e6, 1.0, width=32), min_size=1, max_size=60), rho=st.floats(0, 1))
def test_rho_align_in_unit_interval_over_sequences(hs, rho):
    r = jnp.float32(rho)
    for h in hs:
        r = _rho_step[EXACT](r, jnp.float32(h), jnp.float32(1e-3), jnp.float32(1e-3))
        assert 0.0 <= float(r) <= 1.0


@jax.jit
def _rho_5s(h):
    """rho_align from 0 after 5 s at 1 kHz at constant h, exact and smooth."""

    def body(r, _):
        return tuple(
            shaping.rho_align_step(ri, h, 1e-3, 1e-3, sm) for ri, sm in zip(r, (EXACT, SMOOTH))
        ), None

    return jax.lax.scan(body, (jnp.float32(0), jnp.float32(0)), length=5000)[0]


def test_smooth_rho_align_tracks_exact():
    """The smooth law must keep the exact law's rho_align dynamics (it only changes switches):
    5 s at 1 kHz rising (h = 1) and under hard misalignment (h = -100), where rho_align must
    fall below the default re-alignment threshold (0.005) for re-alignment to ever fire."""
    for h in (1.0, -100.0):
        r_e, r_s = (float(x) for x in _rho_5s(jnp.float32(h)))
        assert r_s == pytest.approx(r_e, rel=1e-4, abs=1e-7), (h, r_s, r_e)
    assert r_s < float(ctl.TABLE_I["realign_rho"])


# ============================================================================================
# Smooth-mode switches are continuous
# ============================================================================================
def test_smooth_tank_budget_is_continuous():
    """In smooth mode the valve after the per-step budget must be continuous in the drawn
    power, also where the draw crosses the budget S - S_min (the exact law has a kink there)."""
    imp = jax.jit(
        lambda P: tanks.impedance_tank(
            jnp.float32(1.5),
            P,
            jnp.float32(0),
            jnp.float32(1),
            jnp.float32(32),
            jnp.float32(0.25),
            1e-3,
            SMOOTH,
        )
    )
    P_edge = 500.0  # dt * P = S - S_min = 0.5 J
    below, above = (float(imp(jnp.float32(P_edge * (1 + s))).sigma) for s in (-1e-4, 1e-4))
    assert abs(above - below) < 1e-3, (below, above)
    for P in (P_edge * 1.0001, 2 * P_edge, 10 * P_edge):  # never draws more than the budget
        step = imp(jnp.float32(P))
        assert float(step.S_next_j) >= 1.0 - TANK_TOL_J


# ============================================================================================
# Re-alignment rotations
# ============================================================================================
_lowpass = jax.jit(realign.lowpass_rotation)
_desired = jax.jit(realign.desired_rotation_from_normal)


@given(
    w_init=rotvec_strategy(),
    w_rel=rotvec_strategy(),
    zetas=st.lists(st.floats(0, 1), min_size=2, max_size=6),
)
def test_lowpass_rotation_properties(w_init, w_rel, zetas):
    R_i = jnp.asarray(_exp(w_init), jnp.float32)
    R_d = jnp.asarray(_exp(w_rel) @ _exp(w_init), jnp.float32)
    theta = np.linalg.norm(w_rel)
    for z_end, R_end in ((0.0, R_i), (1.0, R_d)):
        np.testing.assert_allclose(
            _lowpass(R_i, R_d, jnp.float32(z_end)), R_end, atol=ROT_ATOL * 10
        )
    prev = -1.0
    for z in sorted(zetas):
        R = np.asarray(_lowpass(R_i, R_d, jnp.float32(z)), np.float64)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=ROT_ATOL)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=ROT_ATOL)
        # On the geodesic: distance zeta * theta from R_init and (1 - zeta) * theta to R_d.
        d_i = _angle(R @ np.asarray(R_i, np.float64).T)
        d_d = _angle(np.asarray(R_d, np.float64) @ R.T)
        assert d_i == pytest.approx(z * theta, abs=1e-4)
        assert d_d == pytest.approx((1 - z) * theta, abs=1e-4)
        assert d_i >= prev - 1e-5  # monotone along it
        prev = d_i


@given(w=rotvec_strategy(np.pi), n=st.tuples(*[st.floats(-1, 1)] * 3), scale=st.floats(0.1, 10))
def test_desired_rotation_from_normal_properties(w, n, scale):
    n = np.asarray(n)
    if np.linalg.norm(n) < 1e-2:
        n = np.array([0.0, 0.0, 1.0])
    R = _exp(w).astype(np.float32)
    out = np.asarray(_desired(jnp.asarray(R), jnp.asarray(n * scale, jnp.float32)), np.float64)
    n_u = n / np.linalg.norm(n)
    np.testing.assert_allclose(out.T @ out, np.eye(3), atol=ROT_ATOL)
    assert np.linalg.det(out) == pytest.approx(1.0, abs=ROT_ATOL)
    np.testing.assert_allclose(out[:, 2], n_u, atol=ROT_ATOL)  # r_z' = n_s (eq. ZProjection)
    r_x = R[:, 0].astype(np.float64)
    proj = r_x - (r_x @ n_u) * n_u  # eq. XProjection
    if np.linalg.norm(proj) > 1e-2:
        np.testing.assert_allclose(out[:, 0], proj / np.linalg.norm(proj), atol=10 * ROT_ATOL)
        assert out[:, 0] @ r_x >= 0  # the projection, not its opposite
    else:  # r_x parallel to the normal: r_y projected instead (documented fallback)
        r_y = R[:, 1].astype(np.float64)
        proj_y = r_y - (r_y @ n_u) * n_u
        np.testing.assert_allclose(out[:, 1], proj_y / np.linalg.norm(proj_y), atol=1e-3)
