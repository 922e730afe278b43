"""A user's own surface: `FunctionSurface` (a JAX height function) and `GridSurface` (a
height grid, C2 cubic spline), against the built-in kinds.

References and tolerances, stated:
- Built-in kinds unchanged: a frozen copy of the height formula (`_reference_height`, the
  formula of scenes/surfaces.py before user surfaces existed) composed as the module
  composes it gives bit-identical heights, gradients, Hessians and height-field data.
- A user function written as a built-in kind's formula: the same float32 math in another
  order, so equal to rounding: heights to HEIGHT_TOL_M, normals to NORMAL_TOL, curvatures
  to CURV_RTOL relative (plus CURV_ATOL); a short oracle rollout to the ROLL_* tolerances.
- A grid sampled from a built-in kind: the spline's truncation error, in float64 (the
  float32 rounding of the samples is below it), against the bound of cubic spline
  interpolation with spacing h and M4 = max |d^4 h / dx^4|, |d^4 h / dy^4| along each axis
  (Hall & Meyer 1976, complete cubic splines: (5/384) h^4 M4 in value, (1/24) h^3 M4 in the
  first, (3/8) h^2 M4 in the second derivative) summed over both axes, times SPLINE_SAFETY
  for the tensor product (the 1-D spline operator's norm, below 2) at points 3 cells or more
  inside the grid, where the not-a-knot ends' effect has decayed (by ~0.27 a cell).
"""

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from vaufic_jax.scenes import grid, sampler
from vaufic_jax.scenes import surfaces as S

SEED = 7
HEIGHT_TOL_M = 2e-8  # two float32 roundings of ~0.04 m (eps 6e-8 relative) and of the sine
NORMAL_TOL = 2e-6  # gradients ~0.3 m/m: a few roundings through the autodiff chain
CURV_RTOL, CURV_ATOL = 1e-5, 1e-4  # curvatures up to ~12 1/m; 1e-4 1/m where they vanish
SPLINE_SAFETY = 2.0


# ------------------------------------------------------------------------ built-ins unchanged


def _reference_smooth(s, x, y):
    h = s.offset_m + s.tilt_dhdx * x + s.tilt_dhdy * y
    h = h + s.sin_x_amp_m * jnp.sin(2 * jnp.pi * x / s.sin_x_wavelength_m + s.sin_x_phase_rad)
    h = h + s.sin_y_amp_m * jnp.sin(2 * jnp.pi * y / s.sin_y_wavelength_m + s.sin_y_phase_rad)
    kappa = s.cyl_kappa_1pm
    d = -(x - s.cyl_x_m) * jnp.sin(s.cyl_axis_angle_rad) + (y - s.cyl_y_m) * jnp.cos(
        s.cyl_axis_angle_rad
    )
    w = s.cyl_half_width_m
    dc = jnp.clip(d, -w, w)
    root = jnp.sqrt(1.0 - (kappa * dc) ** 2)
    h = h + kappa * dc**2 / (1.0 + root) + kappa * dc / root * (d - dc)
    r2 = (x - s.bump_x_m) ** 2 + (y - s.bump_y_m) ** 2
    h = h + s.bump_amp_m * jnp.exp(-r2 / (2 * s.bump_sigma_m**2))
    h = h + s.saddle_coef_1pm * (x - s.saddle_x_m) * (y - s.saddle_y_m)
    return h


def _reference_step(s, x, y):
    d = x * jnp.cos(s.step_angle_rad) + y * jnp.sin(s.step_angle_rad) - s.step_pos_m
    return 0.5 * s.step_height_m * (1.0 - jnp.tanh(d / s.step_width_m))


_reference_height = jax.jit(lambda s, x, y: _reference_smooth(s, x, y) + _reference_step(s, x, y))


def _ref_xy(s, p):
    return _reference_height(s, p[0], p[1])


@pytest.fixture(scope="module")
def kinds11():
    return S.unstack(sampler.sample_surfaces(jax.random.key(SEED), n_per_kind=1))


def _points(n=16, seed=0):
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-0.12, 0.12, n), rng.uniform(-0.24, 0.24, n)].astype(np.float32)


def test_builtin_kinds_bit_identical_to_the_frozen_formula(kinds11):
    """Every built-in kind computes what the formula computed before user surfaces: the
    same bits for the height and everything autodiff derives from it."""
    xy = jnp.asarray(_points())
    grad = jax.jit(jax.vmap(jax.grad(_ref_xy, argnums=1), (None, 0)))
    hess = jax.jit(jax.vmap(jax.hessian(_ref_xy, argnums=1), (None, 0)))
    for s in kinds11:
        np.testing.assert_array_equal(
            S.height(s, xy[:, 0], xy[:, 1]), _reference_height(s, xy[:, 0], xy[:, 1])
        )
        np.testing.assert_array_equal(
            jax.vmap(lambda p, s=s: S.gradient(s, p[0], p[1]))(xy), grad(s, xy)
        )
        np.testing.assert_array_equal(
            jax.vmap(lambda p, s=s: S.hessian(s, p[0], p[1]))(xy), hess(s, xy)
        )
        np.testing.assert_array_equal(S.hfield_data(s), _reference_hfield(s))


@jax.jit
def _reference_hfield(s):
    x = jnp.asarray(grid.X_GRID_M, jnp.float32)[None, :]
    y = jnp.asarray(grid.Y_GRID_M, jnp.float32)[:, None]
    data = _reference_height(s, x, y) / grid.ELEVATION_M
    return jnp.clip(data, 0.0, 1.0).reshape(grid.NROW * grid.NCOL)


# ------------------------------------------------------------- a user function = a kind's formula


def _formula_cases():
    """(built-in surface, the same height written as a user's function of (x, y))."""
    paper = S.paper_surface()
    b = S.bump(amplitude_m=0.02, sigma_m=0.05, centre_m=(0.02, -0.03))
    ob, ab, sb = float(b.offset_m), float(b.bump_amp_m), float(b.bump_sigma_m)
    sd = S.saddle(0.8, centre_m=(0.01, 0.02))
    osd, k = float(sd.offset_m), float(sd.saddle_coef_1pm)
    return {
        "paper": (paper, lambda x, y: 0.02 * jnp.sin(jnp.pi / 0.19 * y + 0.44) + 0.02),
        "bump": (
            b,
            lambda x, y: ob + ab * jnp.exp(-((x - 0.02) ** 2 + (y + 0.03) ** 2) / (2 * sb**2)),
        ),
        "saddle": (sd, lambda x, y: osd + k * (x - 0.01) * (y - 0.02)),
    }


@pytest.mark.parametrize("name", ["paper", "bump", "saddle"])
def test_function_surface_equals_the_kinds_formula(name):
    builtin, fn = _formula_cases()[name]
    user = S.from_function(fn)
    xy = jnp.asarray(_points(64, seed=1))
    p_0 = jnp.concatenate(
        [xy + jnp.asarray(grid.P_0_SURFACE[:2], jnp.float32), jnp.full((64, 1), 0.05, jnp.float32)],
        1,
    )
    for f, tol in ((S.height_0, HEIGHT_TOL_M), (S.normal_0, NORMAL_TOL)):
        a = jax.vmap(lambda p, f=f: f(user, p))(p_0)
        b = jax.vmap(lambda p, f=f: f(builtin, p))(p_0)
        np.testing.assert_allclose(a, b, rtol=0, atol=tol)
    ca = jax.vmap(lambda p: S.curvature_0(user, p))(p_0)
    cb = jax.vmap(lambda p: S.curvature_0(builtin, p))(p_0)
    for a, b in zip(ca, cb, strict=True):
        np.testing.assert_allclose(a, b, rtol=CURV_RTOL, atol=CURV_ATOL)
    np.testing.assert_allclose(S.hfield_data(user), S.hfield_data(builtin), atol=1e-6)
    fp = jax.jit(jax.vmap(lambda p: S.closest_point_0(user, p)))(p_0)
    fb = jax.jit(jax.vmap(lambda p: S.closest_point_0(builtin, p)))(p_0)
    np.testing.assert_allclose(fp[0], fb[0], atol=1e-6)  # a few float32 ulps of 0.5 m


def test_function_surface_params_batch_and_differentiate():
    """params are leaves: a batch of amplitudes under vmap, and d h / d amplitude = sin."""
    fn = lambda x, y, p: p["amp"] * jnp.sin(2 * jnp.pi * y / 0.3) + 0.03  # noqa: E731
    one = S.from_function(fn, params={"amp": jnp.asarray(0.01)})
    batch = S.stack([one, S.from_function(fn, params={"amp": jnp.asarray(0.02)})])
    assert batch.batch_shape == (2,)
    h = jax.vmap(lambda s: S.height(s, 0.0, 0.075))(batch)
    np.testing.assert_allclose(h, [0.04, 0.05], atol=1e-7)
    S.validate(batch)
    d = jax.grad(lambda a: S.height(one.replace(params={"amp": a}), 0.0, 0.05))(0.01)
    assert float(d) == pytest.approx(math.sin(2 * math.pi * 0.05 / 0.3), rel=1e-6)


# --------------------------------------------------------------- a grid sampled from a kind


def _grid_of(s, dx, dy):
    """Heights of s at a regular grid over the footprint, spacing about dx, dy (float64)."""
    nx = round(grid.SIZE_X_M / dx) + 1
    ny = round(grid.SIZE_Y_M / dy) + 1
    xs = np.linspace(-grid.SIZE_X_M / 2, grid.SIZE_X_M / 2, nx)
    ys = np.linspace(-grid.SIZE_Y_M / 2, grid.SIZE_Y_M / 2, ny)
    h = np.asarray(S.height(s, jnp.asarray(xs)[None, :], jnp.asarray(ys)[:, None]))
    dx, dy = xs[1] - xs[0], ys[1] - ys[0]
    g = S.from_grid(h, x0_m=xs[0], y0_m=ys[0], dx_m=dx, dy_m=dy, check=False)  # (valid kinds)
    return g, dx, dy


def _d4(s, p, axis):
    e = jnp.zeros(2, p.dtype).at[axis].set(1.0)
    f = lambda t: S._height_xy(s, p + t * e)  # noqa: E731
    return jax.grad(jax.grad(jax.grad(jax.grad(f))))(jnp.zeros((), p.dtype))


# One program per surface form and grid geometry (the three surfaces share them).
_D4 = jax.jit(jax.vmap(_d4, (None, 0, None)), static_argnums=2)
_EVAL = {
    "h": jax.jit(jax.vmap(S._height_xy, (None, 0))),
    "grad": jax.jit(jax.vmap(jax.grad(S._height_xy, argnums=1), (None, 0))),
    "hess": jax.jit(jax.vmap(jax.hessian(S._height_xy, argnums=1), (None, 0))),
    "curv": jax.jit(jax.vmap(lambda s, p: jnp.stack(S.curvature(s, p[0], p[1])), (None, 0))),
}


def _fourth_derivatives(s, xy):
    """max |d^4 h / dx^4|, max |d^4 h / dy^4| over the points xy (k, 2), 1/m^3."""
    return tuple(float(jnp.max(jnp.abs(_D4(s, xy, axis)))) for axis in (0, 1))


def _grid_errors(s, dx, dy, xy):
    g, hx, hy = _grid_of(s, dx, dy)
    errs = {k: float(jnp.max(jnp.abs(f(g, xy) - f(s, xy)))) for k, f in _EVAL.items()}
    return errs, hx, hy


GRID_CASES = {
    "paper": S.paper_surface,
    "bump": lambda: S.bump(amplitude_m=0.02, sigma_m=0.05, centre_m=(0.02, -0.03)),
    "saddle_tilt": lambda: S.combine(S.saddle(0.3), S.tilted_plane(0.05, 0.02)),
}


@pytest.mark.parametrize("name", list(GRID_CASES))
def test_grid_of_a_kind_within_the_spline_error_bound(name):
    with jax.enable_x64(True):
        s = GRID_CASES[name]()
        s = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), s)
        rng = np.random.default_rng(2)
        inner = 3 * 0.0082  # three cells of the coarser grid inside the footprint
        xy = jnp.asarray(
            np.c_[
                rng.uniform(-grid.SIZE_X_M / 2 + inner, grid.SIZE_X_M / 2 - inner, 400),
                rng.uniform(-grid.SIZE_Y_M / 2 + inner, grid.SIZE_Y_M / 2 - inner, 400),
            ]
        )
        m4x, m4y = _fourth_derivatives(s, xy)
        coarse, hx, hy = _grid_errors(s, 0.0082, 0.0082, xy)
        fine, _, _ = _grid_errors(s, 0.0041, 0.0041, xy)
    bound = {
        k: SPLINE_SAFETY * c * (hx ** (4 - o) * m4x + hy ** (4 - o) * m4y)
        for k, (c, o) in {"h": (5 / 384, 0), "grad": (1 / 24, 1), "hess": (3 / 8, 2)}.items()
    }
    bound["curv"] = bound["hess"]  # |k| < 12 1/m, slope < 0.45: the Hessian's error leads
    # float64 rounding of the evaluation: ~1e-14 m of height, divided by h per derivative
    floor = {"h": 1e-14, "grad": 1e-14 / hx, "hess": 1e-14 / hx**2, "curv": 1e-14 / hx**2}
    for k, b in bound.items():
        assert coarse[k] <= b + floor[k], (k, coarse[k], b)
    if coarse["h"] > 1e-10:  # (a saddle and a plane are cubic: the spline is exact)
        assert coarse["h"] / fine["h"] > 8, (coarse["h"], fine["h"])  # order 4: 16


# --------------------------------------------------------------------- the spline's properties


def _paper_grid():
    """The paper's surface sampled on the shared height-field grid (its hfield_data)."""
    h = np.asarray(S.hfield_data(S.paper_surface())) * grid.ELEVATION_M
    return S.from_grid(h.reshape(grid.NROW, grid.NCOL))


def test_grid_surface_interpolates_and_is_c2():
    """Through its samples (float32 rounding), and with value, slope and curvature continuous
    across cell boundaries (C2), also where it continues beyond the grid (C1: its tangent)."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(4)
        h = 0.03 + 0.004 * rng.standard_normal((grid.NROW, grid.NCOL))  # rough: a scan
        g = S.from_grid(h, check=False)
        np.testing.assert_allclose(S.grid_heights(g), h, rtol=0, atol=1e-15)
        x_node = float(grid.X_GRID_M[10])
        y = 0.013
        eps = 1e-9
        left = S.hessian(g, x_node - eps, y)
        right = S.hessian(g, x_node + eps, y)
        # the third derivative may jump at a node: the two differ by |d3h| 2 eps, with
        # |d3h| ~ 8 x 0.004 m / (8.1 mm)^3 = 6e4 1/m^2 on this rough grid: ~1e-4 1/m
        np.testing.assert_allclose(left, right, rtol=0, atol=1e-3)
        # the slope: |d2h| 2 eps, |d2h| < 500 1/m here
        np.testing.assert_allclose(
            S.gradient(g, x_node - eps, y), S.gradient(g, x_node + eps, y), rtol=0, atol=1e-6
        )
        edge = float(grid.X_GRID_M[-1])
        g_in = S.gradient(g, edge, y)
        dh = S.height(g, edge + 0.01, y) - S.height(g, edge, y)
        assert float(dh) == pytest.approx(0.01 * float(g_in[0]), rel=1e-9)  # the tangent


def test_grid_surfaces_batch_under_vmap_and_jit():
    one = _paper_grid()
    other = S.from_grid(np.asarray(S.grid_heights(one)) * 0.5 + 0.01)
    batch = S.stack([one, other])
    assert batch.batch_shape == (2,) and one.grid_shape == (grid.NROW, grid.NCOL)
    got = jax.jit(jax.vmap(S.hfield_data))(batch)
    np.testing.assert_array_equal(got[0], S.hfield_data(one))
    np.testing.assert_array_equal(got[1], S.hfield_data(other))
    S.validate(batch)
    for a, b in zip(S.unstack(batch), (one, other), strict=True):
        np.testing.assert_array_equal(a.coef_m, b.coef_m)
    moved = S.from_grid(
        np.asarray(S.grid_heights(one)), x0_m=-0.14, y0_m=-0.26, dx_m=0.28 / 32, dy_m=0.52 / 63
    )
    with pytest.raises(S.InvalidSurfaceError, match="same static part"):
        S.stack([one, moved])


def test_paper_grid_close_to_the_paper_for_every_consumer():
    """The paper's surface on its own height-field grid serves the smooth contact, the
    oracle and the camera's height field as the analytic surface does, within the spline's
    error on this grid (8.1 mm: curvature error ~0.04 1/m, slope ~1e-5, height ~2e-8 m,
    `test_grid_of_a_kind_within_the_spline_error_bound`) plus float32 rounding."""
    from vaufic_jax.contact import SmoothContactParams, smooth
    from vaufic_jax.robot import R_0_EE_DOWN
    from vaufic_jax.vision import oracle, raycast

    ps, g = S.paper_surface(), _paper_grid()
    np.testing.assert_allclose(S.hfield_data(g), S.hfield_data(ps), rtol=0, atol=1e-6)
    np.testing.assert_allclose(
        raycast.heights_of_surface(g), raycast.heights_of_surface(ps), rtol=0, atol=1e-7
    )
    params = SmoothContactParams()
    R = jnp.asarray(R_0_EE_DOWN, jnp.float32)
    for y in (-0.02, 0.03, 0.069, 0.12):
        p = jnp.asarray([0.55, y, float(S.height(ps, 0.0, y)) - 6e-4], jnp.float32)
        v = jnp.asarray([0.0, 0.08, 0.0, 0.0, 0.0, 0.0], jnp.float32)
        w_g = smooth.contact_wrench(params, g, p, R, v)
        w_p = smooth.contact_wrench(params, ps, p, R, v)
        # 24 kN/m x (height error ~3e-8 m + rounding) on 7 points: below 0.01 N
        np.testing.assert_allclose(w_g[:3], w_p[:3], rtol=0, atol=1e-2)
        n_g = oracle.oracle_normal_0(g, p, R[:, 2])
        n_p = oracle.oracle_normal_0(ps, p, R[:, 2])
        np.testing.assert_allclose(n_g, n_p, rtol=0, atol=NORMAL_TOL)  # slope error 1e-5
        fp_g = S.closest_point_0(g, p + jnp.asarray([0, 0, 0.01]))
        fp_p = S.closest_point_0(ps, p + jnp.asarray([0, 0, 0.01]))
        np.testing.assert_allclose(fp_g[0], fp_p[0], atol=1e-6)


# ------------------------------------------------------------------------------ domain errors


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda: S.from_grid(np.zeros(64)), r"\(ny, nx\) or \(n, ny, nx\)"),
        (
            lambda: S.from_grid(np.full((3, 40), 0.02), x0_m=-0.2, y0_m=-0.3, dx_m=0.2, dy_m=0.02),
            "at least 4 x 4",
        ),
        (lambda: S.from_grid(np.where(np.eye(64, 33) > 0, np.nan, 0.02)), "non-finite"),
        (lambda: S.from_grid(np.full((10, 10), 0.02)), "needs its geometry"),
        (
            lambda: S.from_grid(
                np.full((10, 10), 0.02), x0_m=-0.1, y0_m=-0.3, dx_m=0.02, dy_m=0.07
            ),
            "out of reach",
        ),
        (
            lambda: S.from_grid(
                np.full((64, 33), 0.02), dx_m=-0.01, x0_m=0.13, y0_m=-0.3, dy_m=0.01
            ),
            "must be > 0",
        ),
        (lambda: S.from_grid(np.full((64, 33), 0.08)), "leave \\[0, ELEVATION_M"),
        (
            lambda: S.from_grid(0.03 + 0.004 * np.random.default_rng(0).standard_normal((64, 33))),
            "radius of curvature|slope",
        ),
        (lambda: S.from_function("h"), "callable"),
        (lambda: S.from_function(lambda x, y: jnp.stack([x, y])), "one height"),
        (lambda: S.from_function(lambda x, y: x / 0 * 0.0 + jnp.log(-1.0)), "not finite"),
        (lambda: S.from_function(lambda x, y: 0.1 + 0 * x), "leave \\[0, ELEVATION_M"),
        (
            lambda: S.from_function(lambda x, y: 0.03 + 0.005 * jnp.sin(2 * jnp.pi * x / 0.05)),
            "slope 0.62",
        ),
        (lambda: S.from_function(lambda x: x), "fails on one point"),
    ],
)
def test_user_surfaces_refused_before_jit(build, match):
    with pytest.raises(S.InvalidSurfaceError, match=match):
        build()


def test_traced_grids_need_check_false():
    h = np.asarray(S.grid_heights(_paper_grid()))
    f = jax.jit(lambda h: S.height(S.from_grid(h, check=False), 0.0, 0.03))
    assert float(f(h)) == pytest.approx(float(S.height(S.paper_surface(), 0.0, 0.03)), abs=1e-7)
    with pytest.raises(S.InvalidSurfaceError, match="traced"):
        jax.jit(lambda h: S.from_grid(h).coef_m)(h)
    # the height's gradient w.r.t. the scan: a local spline weight, summing to 1
    w = jax.grad(lambda h: S.height(S.from_grid(h, check=False), 0.0, 0.03))(h)
    assert float(jnp.sum(w)) == pytest.approx(1.0, abs=1e-5)


# ----------------------------------------------------------------- a short rollout on each


@pytest.mark.slow
def test_oracle_rollout_on_user_surfaces_equals_the_kinds():
    """The paper's experiment, 0.3 s with the oracle and the smooth contact (the approach,
    the first contact's 87 N impact, wiping), on the paper's surface as a user function and
    as its height-field grid, against the built-in kind. Measured on a 2-core AMD EPYC:
    positions 1.8e-7 m apart, true forces 4e-4 N (function) and 1.1e-3 N (grid); the
    tolerances are 50x those: float32 rounding through 300 steps of contact dynamics."""
    from vaufic_jax import experiment

    ps = S.paper_surface()
    fn = _formula_cases()["paper"][1]
    ref = jax.tree.map(np.asarray, experiment.run(ps, vision="oracle", duration_s=0.3)[0])
    assert ref.f_true_ee[:, 2].max() > 50  # the impact is in the window
    for s in (S.from_function(fn), _paper_grid()):
        tr = jax.tree.map(np.asarray, experiment.run(s, vision="oracle", duration_s=0.3)[0])
        np.testing.assert_allclose(tr.p_0_ee, ref.p_0_ee, rtol=0, atol=1e-5)
        np.testing.assert_allclose(tr.f_true_ee, ref.f_true_ee, rtol=0, atol=0.05)
        np.testing.assert_allclose(tr.surface_normal_0, ref.surface_normal_0, atol=1e-4)
        np.testing.assert_array_equal(tr.in_contact, ref.in_contact)


@pytest.mark.slow
def test_batch_of_grids_through_the_loop_with_camera_and_analytic_contact():
    """A batch of grid surfaces vmaps through the whole loop: the JAX depth camera (it casts
    against each environment's height field, sampled from its spline), MuJoCo's contact on
    the analytic surface (`closest_point_0` of the spline); finite, not failed, and the
    camera's frames valid."""
    from vaufic_jax import experiment

    g = _paper_grid()
    other = S.from_grid(np.asarray(S.grid_heights(g)) * 0.8 + 0.004)
    tr = experiment.run_batch([g, other], vision="jax", contact="mujoco_analytic", duration_s=0.4)
    tr = jax.tree.map(np.asarray, tr)
    assert tr.p_0_ee.shape == (2, 40, 3) and not tr.failed.any()
    assert np.isfinite(tr.p_0_ee).all() and np.isfinite(tr.f_true_ee).all()
    assert (tr.theta_rad[:, -1] > 0).all()  # a frame was released (after 0.3 s) and seen


def test_reference_loop_refuses_user_surfaces_by_name():
    from vaufic_jax import controller, robot
    from vaufic_jax.policy import paper_policy
    from vaufic_jax.reference import loop

    args = (controller.make_params(), _paper_grid(), robot.Q_READY, paper_policy())
    with pytest.raises(loop.ReferenceLoopError, match=r"built-in Surface.*GridSurface"):
        loop.reference_rollout(*args, model=robot.load_model(), duration_s=0.01, contact="smooth")
    # the height field's contact (MuJoCo C) takes it: the grid's heights, sampled
    out = loop.reference_rollout(*args, model=robot.load_model(), duration_s=0.01)
    assert np.isfinite(out["p_0_ee"]).all()


@pytest.mark.slow
def test_batch_rows_of_user_surfaces():
    """User surfaces through the batched evaluation's rows (`envs_from_surfaces` then
    `evaluate_envs`, a program of their own): the rows carry the metrics and success, and the
    built-in surface fields are nan."""
    from vaufic_jax import batch, experiment, robot, rollout

    g = _paper_grid()
    other = S.from_grid(np.asarray(S.grid_heights(g)) * 0.8 + 0.004)
    m = rollout.put_model(robot.load_model())
    keys = np.asarray(jax.random.split(jax.random.PRNGKey(0), 2))
    envs = batch.envs_from_surfaces(m, [g, other], experiment.StartPose(), keys, kind="mixed")
    cfg = batch.BatchConfig(n=2, vision="oracle", duration_s=0.3, chunk_size=2)
    rows, summary = batch.evaluate_envs(envs, cfg, progress=False)
    assert [r["index"] for r in rows] == [0, 1]
    assert all(not r["setup_failed"] and not r["failed"] for r in rows)
    assert all(r["impact_peak_n"] > 10 for r in rows) and summary["counts"]["n_run"] == 2
    assert all(math.isnan(r["surf_offset_m"]) for r in rows)
