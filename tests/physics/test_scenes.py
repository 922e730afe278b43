"""Scenes: analytic surfaces vs MuJoCo's height field (C mj_ray), finite differences, hand values;
the sampler's determinism and limits; domain errors."""

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from vaufic_jax import scenes as sc

grid = sc.grid

SEED = 20240601
DX_M = grid.SIZE_X_M / (grid.NCOL - 1)
DY_M = grid.SIZE_Y_M / (grid.NROW - 1)
# Linear interpolation on MuJoCo's hfield triangles (right triangles with legs DX, DY): the error
# is at most M R^2 / 2, R = half the hypotenuse (smallest enclosing circle), i.e.
# M (DX^2 + DY^2) / 8 with M the largest |second directional derivative| (Hessian spectral norm)
# over the cell. M is sampled on a 9 x 9 lattice in the cell, hence the safety factor.
INTERP_SAFETY = 1.5
# float32 bounds below are rounding analyses, valid on any IEEE CPU (vector width, FMA and
# summation order change which float32 value comes out, not these bounds):
# - heights: a term A f(2 pi x / lambda + phase) rounds its argument (|arg| <= ~20 rad,
#   ulp 2e-6) and its value; over the <= 8 terms of h (<= 0.06 m) that is
#   8 * (0.06 * 2e-6 + 2 * 0.06 * 6e-8) ~ 1e-6 m; the hfield stores h / 0.06 in float32
#   (0.06 * 6e-8 = 4e-9 m) and mj_ray interpolates in float64.
RAY_ABS_TOL_M = 2e-6
NODE_TOL_M = 2e-6  # ray at a grid node vs the analytic height there
FD_STEP_GRAD_M = 1e-6  # central differences of h in float64 (rounding 1e-16 * 0.06 / 1e-6)
FD_STEP_HESS_M = 1e-5
# - gradients: the same roundings times d/dx of each term, <= 4 m/m (the step's tanh edge,
#   H / 2 w) over an argument rounding of ulp(20 rad) / |d arg / dx| ... : ~10 roundings of
#   <= 4 m/m at eps32 plus 2e-6 rad of argument: 10 * 4 * 6e-8 + 4 * 2e-6 ~ 1e-5 m/m.
GRAD_TOL = 2e-5  # float32 autodiff vs float64 finite differences, m/m
NORMAL_TOL = 1e-5  # n = [-g, 1] / |.|: the gradient's error, no larger (|dn/dg| <= 1)
UNIT_TOL = 1e-6  # |n| - 1: ~4 roundings of a unit vector (4 * 1.2e-7)
CURV_RTOL = 2e-3  # relative to max(1, |k|) of the point
SAMPLER_SLACK = 0.02  # limits are checked on a ~4 mm grid; off-grid values may exceed by this


def _kinds() -> dict[str, sc.Surface]:
    return {
        "paper": sc.paper_surface(),
        "flat": sc.flat(0.025),
        "sinusoid_x": sc.sinusoid("x", 0.012, 0.2, 0.7),
        "sinusoid_y": sc.sinusoid("y", 0.008, 0.2, -1.0, offset_m=0.02),
        "cylinder_convex": sc.cylinder(True, 0.15, 0.04, 1.3, (0.02, -0.03)),
        "cylinder_concave": sc.cylinder(False, 0.1, 0.03, 1.6, (-0.03, 0.05)),
        "bump": sc.bump(0.02, 0.045, (0.03, -0.06)),
        "dip": sc.dip(0.015, 0.06, (-0.04, 0.1)),
        "saddle": sc.saddle(-0.7, (0.02, 0.04)),
        "tilted_plane": sc.tilted_plane(-0.12, 0.05),
        "step": sc.step(0.02, 0.03, 2.0, 0.0025),
        "mixed": sc.combine(sc.sinusoid("x", 0.006, 0.3, 0.2), sc.bump(0.01, 0.05, (0.0, 0.05))),
    }


KINDS = _kinds()


@pytest.fixture(scope="module")
def fns():
    """Jitted, vmapped (over points) ground-truth functions shared by the tests."""
    pts = lambda f: jax.jit(jax.vmap(f, in_axes=(None, 0, 0)))  # noqa: E731
    return {
        "height": pts(sc.height),
        "gradient": pts(sc.gradient),
        "normal": pts(sc.normal),
        "hessian": pts(sc.hessian),
        "curvature": pts(sc.curvature),
    }


@pytest.fixture(scope="module")
def hfield_model():
    xml = f"""
    <mujoco>
      <asset>
        <hfield name="part" nrow="{grid.NROW}" ncol="{grid.NCOL}"
                size="{" ".join(str(v) for v in sc.HFIELD_SIZE)}"/>
      </asset>
      <worldbody>
        <geom name="part" type="hfield" hfield="part"
              pos="{" ".join(str(v) for v in grid.P_0_SURFACE)}"/>
      </worldbody>
    </mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d


def _ray_heights(m, d, s: sc.Surface, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Base-frame z where C MuJoCo's ray straight down from z = 1 m hits the hfield of s."""
    m.hfield_data[:] = np.asarray(sc.hfield_data(s))
    geomid = np.zeros(1, np.int32)
    z = np.empty(len(x))
    for i, (xi, yi) in enumerate(zip(x, y)):
        pnt = np.array([grid.P_0_SURFACE[0] + xi, grid.P_0_SURFACE[1] + yi, 1.0])
        dist = mujoco.mj_ray(m, d, pnt, np.array([0.0, 0.0, -1.0]), None, 1, -1, geomid)
        assert dist > 0 and geomid[0] == 0
        z[i] = 1.0 - dist
    return z


def _random_points(rng: np.random.Generator, n: int, inset_m: float = 1e-4):
    x = rng.uniform(-grid.SIZE_X_M / 2 + inset_m, grid.SIZE_X_M / 2 - inset_m, n)
    y = rng.uniform(-grid.SIZE_Y_M / 2 + inset_m, grid.SIZE_Y_M / 2 - inset_m, n)
    return x, y


@pytest.mark.parametrize("name", list(KINDS))
def test_hfield_matches_analytic_surface_under_mj_ray(name, hfield_model, fns):
    s = KINDS[name]
    m, d = hfield_model
    rng = np.random.default_rng(SEED)
    x, y = _random_points(rng, 150)
    z_ray = _ray_heights(m, d, s, x, y)
    h = np.asarray(fns["height"](s, x, y), np.float64) + grid.P_0_SURFACE[2]
    # Local interpolation bound from the Hessian over each point's cell.
    c0 = np.clip(np.floor((x - grid.X_GRID_M[0]) / DX_M), 0, grid.NCOL - 2)
    r0 = np.clip(np.floor((y - grid.Y_GRID_M[0]) / DY_M), 0, grid.NROW - 2)
    u = np.linspace(0.0, 1.0, 9)
    cx = grid.X_GRID_M[0] + (c0[:, None, None] + u[None, :, None]) * DX_M
    cy = grid.Y_GRID_M[0] + (r0[:, None, None] + u[None, None, :]) * DY_M
    cx, cy = np.broadcast_arrays(cx, cy)
    hs = np.asarray(fns["hessian"](s, cx.ravel(), cy.ravel()), np.float64)
    m_cell = np.abs(np.linalg.eigvalsh(hs)).max(axis=1).reshape(len(x), -1).max(axis=1)
    bound = INTERP_SAFETY * m_cell * (DX_M**2 + DY_M**2) / 8 + RAY_ABS_TOL_M
    err = np.abs(z_ray - h)
    assert np.all(err <= bound), (name, err.max(), bound[np.argmax(err - bound)])
    if name == "paper":  # the bound is tight enough to mean something: 0.14 mm here
        assert bound.max() < 1.5e-4
        assert err.max() > 1e-6  # and interpolation is actually visible (not a trivial pass)

    # At grid nodes the hfield is exact: this pins MuJoCo's data order (row = y, col = x).
    rows = rng.integers(1, grid.NROW - 1, 40)
    cols = rng.integers(1, grid.NCOL - 1, 40)
    xn, yn = grid.X_GRID_M[cols], grid.Y_GRID_M[rows]
    z_node = _ray_heights(m, d, s, xn, yn)
    h_node = np.asarray(fns["height"](s, xn, yn), np.float64)
    assert np.max(np.abs(z_node - h_node)) < NODE_TOL_M


def test_hfield_data_layout_and_range():
    s = sc.cylinder(True, 0.15, 0.04, 1.3, (0.02, 0.03))
    data = np.asarray(sc.hfield_data(s))
    assert data.shape == (grid.NROW * grid.NCOL,) and data.dtype == np.float32
    assert data.min() >= 0.0 and data.max() <= 1.0
    r, c = 17, 5
    want = float(sc.height(s, grid.X_GRID_M[c], grid.Y_GRID_M[r])) / grid.ELEVATION_M
    assert data[r * grid.NCOL + c] == pytest.approx(want, abs=1e-6)


def _fd_reference(s: sc.Surface, x: np.ndarray, y: np.ndarray):
    """Gradient, Hessian and curvatures of h from float64 central differences, with the shape
    operator I^-1 II eigen-decomposed in numpy (independent of the package's formulas)."""
    with jax.enable_x64(True):
        s64 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), s)
        f = jax.jit(lambda xx, yy: sc.height(s64, xx, yy))

        def h(dx, dy):
            return np.asarray(f(jnp.asarray(x + dx), jnp.asarray(y + dy)))

        e, k = FD_STEP_GRAD_M, FD_STEP_HESS_M
        g = np.stack([(h(e, 0) - h(-e, 0)) / (2 * e), (h(0, e) - h(0, -e)) / (2 * e)], -1)
        h0 = h(0, 0)
        hxx = (h(k, 0) - 2 * h0 + h(-k, 0)) / k**2
        hyy = (h(0, k) - 2 * h0 + h(0, -k)) / k**2
        hxy = (h(k, k) - h(k, -k) - h(-k, k) + h(-k, -k)) / (4 * k**2)
    p, q = g[:, 0], g[:, 1]
    w = np.sqrt(1 + p**2 + q**2)
    first = np.stack([np.stack([1 + p**2, p * q], -1), np.stack([p * q, 1 + q**2], -1)], -2)
    second = np.stack([np.stack([hxx, hxy], -1), np.stack([hxy, hyy], -1)], -2) / w[:, None, None]
    shape_op = np.linalg.solve(first, second)
    k_pr = np.sort(np.linalg.eigvals(shape_op).real, axis=1)
    n = np.concatenate([-g, np.ones((len(x), 1))], 1) / w[:, None]
    return g, n, k_pr[:, 1], k_pr[:, 0]


@pytest.mark.parametrize("name", list(KINDS))
def test_normals_and_curvatures_match_finite_differences(name, fns):
    s = KINDS[name]
    rng = np.random.default_rng(SEED + 1)
    x, y = _random_points(rng, 200, inset_m=0.0)
    # Keep points off the cylinder's arc/plane seams, where the curvature jumps.
    f = {k: float(getattr(s, k)) for k in ("cyl_x_m", "cyl_y_m", "cyl_axis_angle_rad")}
    f["cyl_half_width_m"] = float(s.cyl_half_width_m)
    dist = -(x - f["cyl_x_m"]) * math.sin(f["cyl_axis_angle_rad"]) + (y - f["cyl_y_m"]) * math.cos(
        f["cyl_axis_angle_rad"]
    )
    keep = np.abs(np.abs(dist) - f["cyl_half_width_m"]) > 10 * FD_STEP_HESS_M
    x, y = x[keep], y[keep]
    g_fd, n_fd, kmax_fd, kmin_fd = _fd_reference(s, x, y)

    g = np.asarray(fns["gradient"](s, x, y), np.float64)
    n = np.asarray(fns["normal"](s, x, y), np.float64)
    curv = jax.tree.map(lambda a: np.asarray(a, np.float64), fns["curvature"](s, x, y))
    np.testing.assert_allclose(g, g_fd, atol=GRAD_TOL)
    np.testing.assert_allclose(n, n_fd, atol=NORMAL_TOL)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=UNIT_TOL)
    assert np.all(n[:, 2] > 0)  # up, out of the material
    scale = CURV_RTOL * np.maximum(1.0, np.maximum(np.abs(kmax_fd), np.abs(kmin_fd)))
    assert np.all(np.abs(curv.k_max - kmax_fd) <= scale), name
    assert np.all(np.abs(curv.k_min - kmin_fd) <= scale), name
    assert np.all(np.abs(curv.mean - (kmax_fd + kmin_fd) / 2) <= scale)
    assert np.all(np.abs(curv.gaussian - kmax_fd * kmin_fd) <= scale**2 + scale * np.abs(kmax_fd))
    assert np.all(curv.k_max >= curv.k_min)


def test_paper_surface_by_hand():
    s = sc.paper_surface()
    k = math.pi / 0.19
    # y = 0 at the part's centre: h = 0.02 sin(0.44) + 0.02, slope dh/dy = 0.02 k cos(0.44).
    slope = 0.02 * k * math.cos(0.44)
    assert float(sc.height(s, 0.0, 0.0)) == pytest.approx(0.02 * math.sin(0.44) + 0.02, abs=1e-7)
    assert float(sc.height(s, 0.1, 0.0)) == pytest.approx(float(sc.height(s, -0.1, 0.0)))
    np.testing.assert_allclose(sc.gradient(s, 0.05, 0.0), [0.0, slope], atol=1e-6)
    want_n = np.array([0.0, -slope, 1.0]) / math.sqrt(1 + slope**2)
    np.testing.assert_allclose(sc.normal(s, 0.0, 0.0), want_n, atol=1e-6)
    # Crest at k y + 0.44 = pi / 2: h = 0.04 m, normal up, convex with radius 1 / (0.02 k^2).
    y_crest = (math.pi / 2 - 0.44) / k
    assert float(sc.height(s, 0.0, y_crest)) == pytest.approx(0.04, abs=1e-7)
    np.testing.assert_allclose(sc.normal(s, 0.0, y_crest), [0, 0, 1], atol=1e-6)
    c = sc.curvature(s, 0.0, y_crest)
    assert float(c.k_min) == pytest.approx(-0.02 * k**2, rel=1e-5)
    assert float(c.k_max) == pytest.approx(0.0, abs=1e-5)
    assert float(c.gaussian) == pytest.approx(0.0, abs=1e-5)
    assert float(c.mean) == pytest.approx(-0.01 * k**2, rel=1e-5)
    # Trough touches the table: h = 0, concave.
    y_trough = (-math.pi / 2 - 0.44) / k
    assert float(sc.height(s, 0.0, y_trough)) == pytest.approx(0.0, abs=1e-7)
    assert float(sc.curvature(s, 0.0, y_trough).k_max) == pytest.approx(0.02 * k**2, rel=1e-5)
    # Base-frame helpers subtract P_0_SURFACE.
    p_0 = np.array([grid.P_0_SURFACE[0] + 0.03, grid.P_0_SURFACE[1] + y_crest, 0.3])
    assert float(sc.height_0(s, p_0)) == pytest.approx(0.04 + grid.P_0_SURFACE[2], abs=1e-7)
    np.testing.assert_allclose(sc.normal_0(s, p_0), sc.normal(s, 0.03, y_crest), atol=1e-7)
    np.testing.assert_allclose(sc.gradient_0(s, p_0[:2]), sc.gradient(s, 0.03, y_crest))
    assert float(sc.curvature_0(s, p_0).k_min) == pytest.approx(float(c.k_min), rel=1e-6)


def test_kind_invariants():
    """Each kind's defining numbers, independent of finite differences."""
    r, w = 0.3, 0.05
    ridge = sc.cylinder(True, r, w, 0.0, (0.0, 0.02))  # axis along x through y = 0.02
    c = sc.curvature(ridge, 0.07, 0.02 + 0.6 * w)  # on the arc
    assert float(c.k_min) == pytest.approx(-1 / r, rel=1e-4) and abs(float(c.k_max)) < 1e-4
    c = sc.curvature(ridge, 0.0, 0.02 - 1.5 * w)  # on the tangent plane
    assert abs(float(c.k_min)) < 1e-4 and abs(float(c.k_max)) < 1e-4
    rim = (w / r) / math.sqrt(1 - (w / r) ** 2)
    np.testing.assert_allclose(sc.gradient(ridge, 0.0, 0.02 + 2 * w), [0, -rim], atol=1e-6)
    trough = sc.cylinder(False, r, w, math.pi / 2, (0.01, 0.0))  # axis along y
    assert float(sc.curvature(trough, 0.01 + 0.3 * w, 0.1).k_max) == pytest.approx(1 / r, rel=1e-4)

    a, sigma = 0.02, 0.05
    b = sc.bump(a, sigma, (0.03, -0.02))
    c = sc.curvature(b, 0.03, -0.02)
    assert float(c.k_max) == pytest.approx(-a / sigma**2, rel=1e-5)
    assert float(c.k_min) == pytest.approx(-a / sigma**2, rel=1e-5)
    assert float(sc.curvature(sc.dip(a, sigma), 0.0, 0.0).k_min) == pytest.approx(a / sigma**2)
    s = sc.saddle(0.8, (0.01, 0.02))
    c = sc.curvature(s, 0.01, 0.02)
    assert float(c.k_max) == pytest.approx(0.8, rel=1e-5)
    assert float(c.k_min) == pytest.approx(-0.8, rel=1e-5)
    assert float(c.gaussian) == pytest.approx(-0.64, rel=1e-5)
    p = sc.tilted_plane(0.1, -0.05, 0.03)
    np.testing.assert_allclose(
        sc.normal(p, 0.04, 0.1), np.array([-0.1, 0.05, 1]) / math.sqrt(1.0125), atol=1e-7
    )
    assert float(sc.height(p, 0.1, 0.1)) == pytest.approx(0.03 + 0.01 - 0.005, abs=1e-8)
    e = sc.step(0.02, 0.05, math.pi / 2, 0.0025, offset_m=0.01)  # drops along +y at y = 0.05
    assert float(sc.height(e, 0.0, 0.0)) == pytest.approx(0.03, abs=1e-6)
    assert float(sc.height(e, 0.0, 0.1)) == pytest.approx(0.01, abs=1e-6)
    np.testing.assert_allclose(sc.gradient(e, 0.0, 0.05), [0.0, -0.02 / 0.005], atol=1e-5)


@pytest.fixture(scope="module")
def sampled():
    key = jax.random.key(SEED)
    batch, kinds = sc.sample_surfaces(key, 44, return_kinds=True)
    return key, batch, kinds


def test_sampler_deterministic_and_seed_dependent(sampled):
    key, batch, kinds = sampled
    again = sc.sample_surfaces(key, 10)
    for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(batch)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[:10])  # same key, prefix
    other = sc.sample_surfaces(jax.random.key(SEED + 1), 10)
    diff = [
        np.any(np.asarray(a) != np.asarray(b)[:10])
        for a, b in zip(jax.tree.leaves(other), jax.tree.leaves(batch))
    ]
    assert any(diff)
    assert batch.batch_shape == (44,)
    assert set(kinds) == set(sc.KINDS)  # 44 draws over 11 kinds: all appear for this seed
    only = sc.sample_surfaces(jax.random.key(3), 6, kinds=("step",))
    assert np.all(np.asarray(only.step_height_m) > 0)
    assert np.all(np.asarray(only.bump_amp_m) == 0)
    dips = sc.sample_surfaces(jax.random.key(4), 4, kinds=["dip"])
    assert np.all(np.asarray(dips.bump_amp_m) < 0)


def _leaves(batch, pick=None):
    return [np.asarray(a) if pick is None else np.asarray(a)[pick] for a in jax.tree.leaves(batch)]


def test_sampler_by_kind_n_per_kind_and_deterministic():
    """n_per_kind=m gives m of each kind in turn; the j-th sample of a kind depends on (key,
    kind, j) alone: the same whatever other kinds are asked for, their order, or m."""
    key = jax.random.key(SEED)
    kinds = ("bump", "step", "saddle")
    batch, names = sc.sample_surfaces(key, n_per_kind=3, kinds=kinds, return_kinds=True)
    assert batch.batch_shape == (9,) and names == kinds * 3
    assert names == sc.sampler.stratified_kinds(9, kinds)
    bump = np.asarray(batch.bump_amp_m)[[0, 3, 6]]
    assert np.all(bump > 0) and np.all(np.asarray(batch.step_height_m)[[1, 4, 7]] > 0)
    assert np.all(np.asarray(batch.saddle_coef_1pm)[[2, 5, 8]] != 0)
    for s in sc.unstack(batch):
        sc.validate(s)
    again = sc.sample_surfaces(key, n_per_kind=3, kinds=kinds)
    for a, b in zip(_leaves(again), _leaves(batch), strict=True):
        np.testing.assert_array_equal(a, b)
    # the bumps alone, two of them: the first two bumps above, bit for bit
    bumps = sc.sample_surfaces(key, n_per_kind=2, kinds=("bump",))
    for a, b in zip(_leaves(bumps), _leaves(batch, [0, 3]), strict=True):
        np.testing.assert_array_equal(a, b)
    # another order of the kinds: the same samples per kind
    other = sc.sample_surfaces(key, n_per_kind=3, kinds=("saddle", "bump", "step"))
    for a, b in zip(_leaves(other, [1, 4, 7]), _leaves(batch, [0, 3, 6]), strict=True):
        np.testing.assert_array_equal(a, b)
    # stratified with an n that is not a multiple: the prefix of the n_per_kind samples
    five, names5 = sc.sample_surfaces(key, 5, kinds=kinds, stratified=True, return_kinds=True)
    assert names5 == names[:5]
    for a, b in zip(_leaves(five), _leaves(batch, slice(0, 5)), strict=True):
        np.testing.assert_array_equal(a, b)
    # another key, other samples
    new = sc.sample_surfaces(jax.random.key(SEED + 1), n_per_kind=3, kinds=kinds)
    assert any(np.any(a != b) for a, b in zip(_leaves(new), _leaves(batch), strict=True))


def test_sampler_random_kinds_unchanged_and_by_kind_errors(sampled):
    """The random-kind stream is the one it was (sample i from (key, i), its kind the first
    draw): the 44-sample fixture's kinds, pinned for this seed."""
    kinds = sampled[2]
    # the kinds the sampler drew for this seed before sampling by kind existed (the samples
    # were checked bit for bit against that code when it was added)
    assert kinds[:12] == (
        "dip", "cylinder_concave", "step", "bump", "flat", "mixed", "bump", "tilted_plane",
        "step", "tilted_plane", "cylinder_convex", "bump",
    )  # fmt: skip
    with pytest.raises(sc.InvalidSurfaceError, match="give n or n_per_kind"):
        sc.sample_surfaces(jax.random.key(0), 3, n_per_kind=2)
    with pytest.raises(sc.InvalidSurfaceError, match="give n or n_per_kind"):
        sc.sample_surfaces(jax.random.key(0))
    with pytest.raises(sc.InvalidSurfaceError, match="n_per_kind must be an int >= 1"):
        sc.sample_surfaces(jax.random.key(0), n_per_kind=0)
    with pytest.raises(sc.InvalidSurfaceError, match="distinct"):
        sc.sample_surfaces(jax.random.key(0), n_per_kind=1, kinds=("flat", "flat"))
    # random kinds may repeat a name (drawn more often), as before
    twice = sc.sample_surfaces(jax.random.key(0), 2, kinds=("flat", "flat"))
    assert twice.batch_shape == (2,)


def test_sampler_obeys_limits(sampled, fns):
    _, batch, _ = sampled
    lim = sc.DEFAULT_LIMITS
    rng = np.random.default_rng(SEED + 2)
    x, y = _random_points(rng, 400, inset_m=0.0)
    for s in sc.unstack(batch):
        h = np.asarray(fns["height"](s, x, y))
        data = np.asarray(sc.hfield_data(s))
        assert h.min() >= 0 and h.max() <= grid.ELEVATION_M
        assert data.min() >= sc.MARGIN_M / grid.ELEVATION_M * (1 - 1e-4)
        assert data.max() <= 1 - sc.MARGIN_M / grid.ELEVATION_M * (1 - 1e-4)
        smooth = s.replace(step_height_m=jnp.zeros_like(s.step_height_m))  # limits exclude edges
        g = np.asarray(fns["gradient"](smooth, x, y))
        c = fns["curvature"](smooth, x, y)
        k = np.maximum(np.abs(np.asarray(c.k_max)), np.abs(np.asarray(c.k_min)))
        assert np.linalg.norm(g, axis=1).max() <= lim.max_slope * (1 + SAMPLER_SLACK)
        assert k.max() <= (1 + SAMPLER_SLACK) / lim.min_radius_m
        f = {name: float(getattr(s, name)) for name in sc.surfaces.FIELDS}
        centres = [
            (f["cyl_kappa_1pm"], f["cyl_x_m"], f["cyl_y_m"]),
            (f["bump_amp_m"], f["bump_x_m"], f["bump_y_m"]),
            (f["saddle_coef_1pm"], f["saddle_x_m"], f["saddle_y_m"]),
            (
                f["step_height_m"],
                f["step_pos_m"] * math.cos(f["step_angle_rad"]),
                f["step_pos_m"] * math.sin(f["step_angle_rad"]),
            ),
        ]
        for amp, cx, cy in centres:
            if amp != 0:
                assert abs(cx) <= lim.feature_half_x_m and abs(cy) <= lim.feature_half_y_m
        if f["step_height_m"] != 0:
            assert 0.002 <= f["step_width_m"] <= 0.003


# vmap over surfaces vs one call each: two XLA programs, whose float32 transcendentals and
# FMA contractions may round differently on different CPUs by a few ulps of each term, more
# than the ulps of the result a float32 comparison could allow. The batching logic is
# checked in float64: ~10 roundings of h (<= 0.06 m), n (unit), k (<= 25 1/m, second
# derivatives of the terms) at eps64 = 2.2e-16 give these bounds with a 10x margin.
VMAP_HEIGHT_ATOL_M = 1e-13
VMAP_NORMAL_ATOL = 1e-13
VMAP_CURVATURE_ATOL_1PM = 1e-10
VMAP_DATA_ATOL = 1e-12  # hfield data, h / 0.06


def test_vmap_over_batch_equals_per_surface_calls(sampled):
    _, batch32, _ = sampled
    x, y = 0.031, -0.047
    with jax.enable_x64(True):
        batch = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), batch32)
        hb = jax.jit(jax.vmap(sc.height, in_axes=(0, None, None)))(batch, x, y)
        nb = jax.jit(jax.vmap(sc.normal, in_axes=(0, None, None)))(batch, x, y)
        cb = jax.jit(jax.vmap(sc.curvature, in_axes=(0, None, None)))(batch, x, y)
        db = jax.jit(jax.vmap(sc.hfield_data))(batch)  # h / 0.06 on the (float32) grid
        assert hb.dtype == nb.dtype == cb.k_min.dtype == db.dtype == jnp.float64
        for i, s in enumerate(sc.unstack(batch)[:12]):  # 8 of the 11 kinds
            np.testing.assert_allclose(hb[i], sc.height(s, x, y), rtol=0, atol=VMAP_HEIGHT_ATOL_M)
            np.testing.assert_allclose(nb[i], sc.normal(s, x, y), rtol=0, atol=VMAP_NORMAL_ATOL)
            np.testing.assert_allclose(
                cb.k_min[i], sc.curvature(s, x, y).k_min, rtol=0, atol=VMAP_CURVATURE_ATOL_1PM
            )
            np.testing.assert_allclose(db[i], sc.hfield_data(s), rtol=0, atol=VMAP_DATA_ATOL)


def test_batched_hfield_feeds_mjx_model(sampled, hfield_model):
    from mujoco import mjx

    _, batch, _ = sampled
    m, _ = hfield_model
    mx = mjx.put_model(m)
    # MuJoCo Playground's domain-randomisation pattern: a batched field plus in_axes.
    in_axes = jax.tree.map(lambda _: None, mx).tree_replace({"hfield_data": 0})
    mb = mx.tree_replace({"hfield_data": jax.vmap(sc.hfield_data)(batch)})
    assert mb.hfield_data.shape == (44, *mx.hfield_data.shape)
    assert mb.hfield_data.dtype == mx.hfield_data.dtype
    top = jax.vmap(
        lambda model: model.hfield_data.max() * model.hfield_size[0, 2], in_axes=(in_axes,)
    )
    want = [float(sc.hfield_data(s).max()) * grid.ELEVATION_M for s in sc.unstack(batch)]
    # Same float32 ops batched and single; an FMA contraction may move a term's argument by
    # ulp(|arg| <= 5 rad) = 5e-7 rad, i.e. <= 5e-7 relative on the data: inside 1e-5.
    np.testing.assert_allclose(top(mb), want, rtol=1e-5)


def test_gradients_wrt_parameters_are_finite():
    f = jax.jit(jax.grad(lambda s: sc.height(s, 0.01, 0.02) + sc.curvature(s, 0.01, 0.02).k_min))
    for s in KINDS.values():
        g = f(s)
        assert all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree.leaves(g))


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: sc.flat(-0.01), "leave"),
        (lambda: sc.flat(0.07), "leave"),
        (lambda: sc.sinusoid("y", 0.04, 0.5, offset_m=0.03), "leave"),
        (lambda: sc.sinusoid("x", 0.01, 0.12), "slope"),
        (lambda: sc.sinusoid("x", 0.002, 0.05, offset_m=0.03), "radius of curvature"),
        (lambda: sc.sinusoid("z"), "axis"),
        (lambda: sc.sinusoid("x", 0.01, 0.0), "wavelength"),
        (lambda: sc.cylinder(True, 0.05, 0.02), "radius"),
        (lambda: sc.cylinder(True, 0.1, 0.1), "half-width"),
        (lambda: sc.cylinder(True, 0.2, 0.04, 0.0, (0.0, 0.25)), "reach"),
        (lambda: sc.cylinder(True, -0.2), "radius_m"),
        (lambda: sc.bump(0.02, 0.05, (0.12, 0.0)), "reach"),
        (lambda: sc.bump(0.02, -0.05), "sigma"),
        (lambda: sc.bump(0.03, 0.03), "slope"),
        (lambda: sc.saddle(2.0), "leave"),
        (lambda: sc.tilted_plane(0.3, 0.0), "leave"),
        (lambda: sc.step(0.02, 0.3), "reach"),
        (lambda: sc.step(0.02, 0.0, 0.0, 1e-4), "step_width"),
        (lambda: sc.step(0.08), "step_height"),
        (lambda: sc.make_surface(offset_m=float("nan")), "finite"),
        (lambda: sc.make_surface(offset_m=0.02, bogus=1.0), "unknown"),
        (lambda: sc.combine(sc.bump(), sc.dip()), "bump"),
        (lambda: sc.stack([]), "at least one"),
        (lambda: sc.sample_surfaces(jax.random.key(0), 2, kinds=("cube",)), "unknown"),
        (lambda: sc.sample_surfaces(jax.random.key(0), 0), "n must be"),
        (lambda: jax.jit(lambda a: sc.flat(a).offset_m)(0.02), "traced"),
    ],
)
def test_bad_parameters_raise(build, match):
    with pytest.raises(sc.InvalidSurfaceError, match=match):
        build()
    assert issubclass(sc.InvalidSurfaceError, ValueError)


def test_check_false_allows_tracing_and_limits_can_be_loosened():
    f = jax.jit(lambda a: sc.height(sc.flat(a, check=False), 0.0, 0.0))
    assert float(f(0.02)) == pytest.approx(0.02)
    loose = sc.SurfaceLimits(max_slope=1.0, min_radius_m=0.02)
    s = sc.sinusoid("x", 0.005, 0.1, limits=loose)  # radius 0.05 m: fits loose limits only
    assert float(sc.grid_stats(s).max_slope) == pytest.approx(2 * math.pi * 0.005 / 0.1, rel=1e-3)
