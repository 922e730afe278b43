"""Vision: JAX ray casting vs C MuJoCo mj_multiRay, the noise model vs its formula, both
pipelines vs analytic normals, degenerate frames, jit / vmap / grad (vs finite differences)."""

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import open3d as o3d
import pytest

from vaufic_jax import robot
from vaufic_jax import scenes as sc
from vaufic_jax.vision import camera as cam
from vaufic_jax.vision import crosscheck as cc
from vaufic_jax.vision import depth_noise as dn
from vaufic_jax.vision import mujoco_depth as mjd
from vaufic_jax.vision import pipeline_jax as pj
from vaufic_jax.vision import pipeline_open3d as po
from vaufic_jax.vision import raycast as rc
from vaufic_jax.vision import region_growing as rg
from vaufic_jax.vision.types import VisionConfigError, VisionOutput

SEED = 20240605
RES = "128x96"
# Tolerances. float32 ones are bounds of the rounding analysis (they hold on any IEEE CPU,
# whatever its vector width, FMA contraction or reduction order); comparisons of two float32
# programs whose rounding differs by design (vmap vs loop, finite differences) run in float64.
# JAX (float32) vs MuJoCo C (float64) depth: a hit is ~10 float32 roundings of <= 0.3 m at an
# incidence factor 1 / cos <= 2 (the poses tilt <= 30 deg): 10 * 2 * 0.3 * 6e-8 = 4e-7 m, so
# the median stays below DEPTH_MEDIAN_TOL_M; a ray grazing the corner of the footprint edge
# between two march steps (~2-3 mm apart) can miss it, a discrete difference on a few pixels.
DEPTH_TOL_M = 1e-4
DEPTH_MEDIAN_TOL_M = 1e-6
DEPTH_MISMATCH_FRAC = 0.01  # pixels beyond DEPTH_TOL_M or with different validity
# Angles and l_s against analytic normals: the pipelines' accuracy (noise, segmentation,
# curvature under the patch), orders of magnitude above float32 rounding (~1e-4 deg).
PLANE_NORMAL_TOL_DEG = 1.0  # tilted plane, no noise (brief: ~1-2 deg)
PLANE_LS_TOL = 1e-4
CURVED_NORMAL_TOL_DEG = 2.0  # curved surfaces, D435 noise, vs the analytic normal at the centre
PIPELINES_AGREE_DEG = 1.0
STEP_NORMAL_TOL_DEG = 3.0  # beside an edge: the ramp's foot survives the segmentation
NOISE_STD_RTOL = 0.1  # sample std of 10^4 draws vs the formula
# Autodiff vs central differences of the pipeline, in float64. In float32, theta (~0.1 rad)
# carries up to N eps32 theta ~ 2e-5 rad of rounding (N = 3072 pixels summed), a CPU-dependent
# amount that the differences divide by 2 h = 4e-3: up to 5e-3, more than GRAD_ATOL. In
# float64 that is ~1e-14; what remains is the differences' truncation error over the C1 patch
# edge and the depth refinement, O(h^2), which these bound.
GRAD_RTOL = 0.05
GRAD_ATOL = 2e-3


# ---------------------------------------------------------------------------------------------
# Scenes and poses


def _heights(s: sc.Surface) -> np.ndarray:
    return np.asarray(rc.heights_of_surface(s), np.float32)


def _pose_over(s: sc.Surface, x: float, y: float, dist_m: float, tilt_deg: float, az_deg: float):
    """(p_0_cam, R_0_cam, n_s_c_true) of the camera aimed at the surface above (x, y), its
    optical axis the tool axis (TOOL_C lies on it); the true normal points into the surface."""
    pose = cc.pose_over(s, x, y, dist_m, tilt_deg, az_deg)
    return pose.p_0_cam, pose.R_0_cam, pose.n_true_c


@pytest.fixture(scope="module")
def intr() -> cam.CameraIntrinsics:
    return cam.CameraIntrinsics.preset(RES)


@pytest.fixture(scope="module")
def intr_small() -> cam.CameraIntrinsics:
    return cam.CameraIntrinsics.preset("64x48")


@pytest.fixture(scope="module")
def render(intr):
    return jax.jit(lambda h, p, R: pj.frame_jax(h, p, R, intr))


@pytest.fixture(scope="module")
def render_noisy(intr):
    return jax.jit(lambda h, p, R, key: pj.frame_jax(h, p, R, intr, dn.DepthNoiseParams(), key))


@pytest.fixture(scope="module")
def estimate(intr):
    return jax.jit(lambda d, tool, last, t: pj.estimate_jax(d, intr, tool, None, last, t))


def _f32(*xs):
    return [jnp.asarray(x, jnp.float32) for x in xs]


TOOL_C = np.array([0.0, 0.0, 0.15])  # a point on the optical axis: tool axis = camera axis


# ---------------------------------------------------------------------------------------------
# Camera


def test_presets_keep_the_d435_field_of_view():
    for name in cam.PRESETS:
        k = cam.CameraIntrinsics.preset(name)
        assert abs(k.hfov_deg - 89.4) < 0.2 and abs(k.vfov_deg - 58.6) < 0.2, name


def test_bad_intrinsics_and_inputs_raise_domain_errors(intr):
    with pytest.raises(VisionConfigError):
        cam.CameraIntrinsics(64, 48, -1.0, 30.0, 31.5, 23.5)
    with pytest.raises(VisionConfigError):
        cam.CameraIntrinsics.d435(64, 48, min_depth_m=3.5)
    with pytest.raises(VisionConfigError):
        cam.CameraIntrinsics.preset("1x1")
    with pytest.raises(VisionConfigError):
        pj.estimate_jax(jnp.zeros((10, 10)), intr, jnp.asarray(TOOL_C))
    with pytest.raises(VisionConfigError):
        po.estimate_open3d(np.zeros((10, 10)), intr, TOOL_C)
    with pytest.raises(VisionConfigError):
        rc.raycast_depth(jnp.zeros((5, 5)), jnp.zeros(3), jnp.eye(3), intr)
    with pytest.raises(VisionConfigError):
        dn.DepthNoiseParams(speckle_prob=1.5).check()
    with pytest.raises(VisionConfigError):
        pj.estimate_jax(
            jnp.zeros(intr.shape),
            intr,
            jnp.asarray(TOOL_C),
            pj.JaxVisionParams(patch_radius_m=-0.01),
        )
    with pytest.raises(VisionConfigError):
        po.Open3DVisionParams(patch_radius_m=0.1, crop_radius_m=0.05)


def test_backprojection_matches_open3d(intr):
    rng = np.random.default_rng(SEED)
    depth = rng.uniform(0.2, 0.5, intr.shape).astype(np.float32)
    P = np.asarray(cam.backproject(depth, intr, np)).reshape(-1, 3)
    P_o3d = np.asarray(po.depth_to_cloud(depth, intr).points)
    # numpy float32: 3 exactly rounded operations of values <= 0.5 m, <= 2e-7 m off
    np.testing.assert_allclose(P_o3d, P, atol=1e-6)
    uv = cam.project(P, intr, np)
    vv, uu = np.meshgrid(np.arange(intr.height), np.arange(intr.width), indexing="ij")
    np.testing.assert_allclose(uv, np.stack([uu.ravel(), vv.ravel()], -1), atol=1e-3)


def test_camera_pose_from_ee_composes_the_mount():
    rng = np.random.default_rng(SEED)
    R_0_ee = cam.look_at_rotation(rng.normal(size=3))
    R_ee_c = cam.look_at_rotation(rng.normal(size=3))
    p_0_ee, p_ee_c = rng.normal(size=3), rng.normal(size=3)
    p, R = cam.camera_pose_from_ee(p_0_ee, R_0_ee, p_ee_c, R_ee_c, np)
    np.testing.assert_allclose(R, R_0_ee @ R_ee_c, atol=1e-12)
    # The ee origin seen from the camera, mapped back to the base frame, is p_0_ee.
    tool_c, axis_c = cam.tool_axis_in_camera(np.zeros(3), p_ee_c, R_ee_c, np)
    np.testing.assert_allclose(p + R @ tool_c, p_0_ee, atol=1e-12)
    np.testing.assert_allclose(R @ axis_c, R_0_ee[:, 2], atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Ray casting vs C MuJoCo


def _compare_depth(d_jax: np.ndarray, d_mj: np.ndarray) -> tuple[float, float]:
    both = (d_jax > 0) & (d_mj > 0)
    err = np.abs(d_jax - d_mj)[both]
    bad = np.sum(err > DEPTH_TOL_M) + np.sum((d_jax > 0) != (d_mj > 0))
    return float(np.median(err)), float(bad / d_jax.size)


@pytest.mark.parametrize("kind", ["paper", "sampled"])
def test_jax_depth_matches_mujoco_multiray(kind, intr, render):
    rng = np.random.default_rng(SEED)
    s = (
        sc.paper_surface()
        if kind == "paper"
        else sc.unstack(sc.sample_surfaces(jax.random.key(SEED), 1))[0]
    )
    H = _heights(s)
    model = mjd.hfield_model(H)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    for _ in range(3):
        x, y = rng.uniform(-0.12, 0.12), rng.uniform(-0.24, 0.24)
        p, R, _ = _pose_over(
            s, x, y, rng.uniform(0.1, 0.25), rng.uniform(0, 30), rng.uniform(0, 360)
        )
        d_jax = np.asarray(render(*_f32(H, p, R)))
        d_mj = mjd.depth_mujoco(model, data, p, R, intr)
        med, bad = _compare_depth(d_jax, d_mj)
        assert (d_mj > 0).mean() > 0.5
        assert med < DEPTH_MEDIAN_TOL_M and bad < DEPTH_MISMATCH_FRAC, (med, bad)


def test_jax_depth_matches_mujoco_in_the_wiping_scene(intr, render):
    """The flange camera site of the Panda scene, robot geoms hidden by geomgroup."""
    s = sc.paper_surface()
    model = robot.load_model(np.asarray(sc.hfield_data(s)))
    data = mujoco.MjData(model)
    data.qpos[:7] = robot.Q_READY
    mujoco.mj_forward(model, data)
    site = robot.robot_ids(model).camera_site
    p, R = data.site_xpos[site].copy(), data.site_xmat[site].reshape(3, 3).copy()
    d_mj = mjd.depth_mujoco(model, data, p, R, intr, geomgroup=mjd.SCENE_ONLY_GEOMGROUP)
    d_jax = np.asarray(render(*_f32(_heights(s), p, R)))
    med, bad = _compare_depth(d_jax, d_mj)
    assert (d_mj > 0).mean() > 0.9
    assert med < DEPTH_MEDIAN_TOL_M and bad < DEPTH_MISMATCH_FRAC, (med, bad)
    # With every group visible the tool and camera bracket block part of the view.
    d_all = mjd.depth_mujoco(model, data, p, R, intr)
    assert np.mean(np.abs(d_all - d_mj) > DEPTH_TOL_M) > 0.01


def test_depth_gradients_match_a_plane_in_closed_form(intr_small):
    intr = intr_small
    """Flat plate at height h (the floor at h too: an infinite plane), camera tilted:
    z_c = (p_z - h) r_z / (-d_z) per pixel."""
    h0 = 0.02
    geom = rc.HFieldGeometry(floor_z_m=h0)
    H = jnp.full((sc.grid.NROW, sc.grid.NCOL), h0, jnp.float32)
    R = cam.look_at_rotation([0.2, 0.1, -1.0])
    p = np.asarray(sc.grid.P_0_SURFACE) + np.array([0.0, 0.0, 0.18])
    rays = cam.pixel_rays_c(intr).astype(np.float64)
    d_z = (rays @ R.T)[..., 2]
    z_ref = (p[2] - h0) * rays[..., 2] / (-d_z)
    f = jax.jit(
        lambda H, pz: rc.raycast_depth(
            H, jnp.asarray(p, jnp.float32).at[2].set(pz), jnp.asarray(R, jnp.float32), intr, geom
        )
    )
    z = np.asarray(f(H, jnp.float32(p[2])))
    np.testing.assert_allclose(z, z_ref, atol=2e-6)
    # d z / d (all heights) = -r_z / (-d_z) and d z / d p_z = +r_z / (-d_z), per pixel.
    u, v = intr.width // 3, intr.height // 4
    g_H, g_pz = jax.grad(lambda H, pz: f(H, pz)[v, u], argnums=(0, 1))(H, jnp.float32(p[2]))
    ref = rays[v, u, 2] / (-d_z[v, u])
    assert abs(float(jnp.sum(g_H)) + ref) < 1e-4 and abs(float(g_pz) - ref) < 1e-4


# ---------------------------------------------------------------------------------------------
# Noise model


def test_noise_matches_its_formula_in_both_backends(intr):
    z0 = 0.6  # far enough for sigma (0.34 mm) to dwarf the 0.1 mm quantisation
    clean = np.full(intr.shape, z0, np.float32)
    params = dn.DepthNoiseParams(speckle_prob=0.05)
    sigma = float(dn.axial_sigma_m(z0, params))
    assert abs(sigma - z0**2 * 0.08 / (428.0 * 0.05)) < 1e-12
    d_np = dn.add_noise_np(clean, intr, params, np.random.default_rng(SEED))
    d_jx = np.asarray(dn.add_noise_jax(jnp.asarray(clean), intr, params, jax.random.key(SEED)))
    for d in (d_np, d_jx):
        kept = d > 0
        assert abs(1 - kept.mean() - 0.05) < 0.01  # speckle dropouts
        assert abs(np.std(d[kept] - z0) / sigma - 1) < NOISE_STD_RTOL
        assert abs(np.mean(d[kept] - z0)) < 3 * sigma / math.sqrt(kept.sum())
        q = d[kept] / 1e-4
        assert np.max(np.abs(q - np.round(q))) < 1e-2  # quantised to 0.1 mm
    # Seeded: the same key gives the same image, another key another one.
    again = np.asarray(dn.add_noise_jax(jnp.asarray(clean), intr, params, jax.random.key(SEED)))
    other = np.asarray(dn.add_noise_jax(jnp.asarray(clean), intr, params, jax.random.key(SEED + 1)))
    assert np.array_equal(again, d_jx) and not np.array_equal(other, d_jx)


def test_noise_drops_grazing_and_out_of_range_pixels(intr, render):
    params = dn.DepthNoiseParams(speckle_prob=0.0)
    H = jnp.full((sc.grid.NROW, sc.grid.NCOL), 0.02, jnp.float32)
    centre = np.asarray(sc.grid.P_0_SURFACE) + np.array([0.0, 0.0, 0.02])
    for tilt_deg, dropped in ((20.0, False), (84.0, True)):
        view = np.array([math.sin(math.radians(tilt_deg)), 0.0, -math.cos(math.radians(tilt_deg))])
        R = cam.look_at_rotation(view, (0.0, 1.0, 0.0))
        clean = np.asarray(render(*_f32(H, centre - 0.3 * view, R)))
        noisy = dn.add_noise_np(clean, intr, params, np.random.default_rng(SEED))
        # The centre pixel sees the plate at tilt_deg incidence.
        c = (intr.height // 2, intr.width // 2)
        assert clean[c] > 0 and (noisy[c] == 0) == dropped, tilt_deg
    near = np.full(intr.shape, 0.05, np.float32)  # below the D435's min depth
    assert not np.any(dn.add_noise_np(near, intr, params, np.random.default_rng(SEED)))


# ---------------------------------------------------------------------------------------------
# Both pipelines on surfaces with known normals


def _both(depth: np.ndarray, intr, estimate, last=None, t=0.0, tool=TOOL_C):
    last = VisionOutput.default() if last is None else last
    out_j = estimate(
        jnp.asarray(depth, jnp.float32), jnp.asarray(tool, jnp.float32), last, jnp.float32(t)
    )
    out_o = po.estimate_open3d(depth, intr, tool, None, last, t)
    return out_j, out_o


def _check_contract(out: VisionOutput) -> None:
    for v in vars(out).values():
        assert np.all(np.isfinite(np.asarray(v)))
    n, e1, e2 = (np.asarray(out.n_s_c), np.asarray(out.e1_c), np.asarray(out.e2_c))
    # Unit norm and the cross product: a few float32 ulps (1e-7) of unit vectors. theta vs
    # acos(n_z): acos turns a rounding d of n_z near 1 into sqrt(2 d) = 7e-4 rad for d = 4 ulp.
    assert abs(np.linalg.norm(n) - 1) < 1e-5 and n[2] > 0
    np.testing.assert_allclose(np.cross(e1, e2), n, atol=1e-4)
    assert abs(math.acos(min(1.0, float(n[2]))) - float(out.theta_rad)) < 1e-3
    assert 0 <= float(out.l_s) <= 1 / 3 + 1e-6


def test_both_pipelines_recover_a_tilted_plane(intr, render, estimate):
    s = sc.tilted_plane(0.1, -0.06)
    H = _heights(s)
    rng = np.random.default_rng(SEED)
    for _ in range(3):
        p, R, n_true = _pose_over(
            s,
            rng.uniform(-0.05, 0.05),
            rng.uniform(-0.1, 0.1),
            0.15,
            rng.uniform(0, 25),
            rng.uniform(0, 360),
        )
        depth = np.asarray(render(*_f32(H, p, R)))
        for out in _both(depth, intr, estimate):
            _check_contract(out)
            assert float(out.valid) == 1.0
            assert cc.angle_deg(out.n_s_c, n_true) < PLANE_NORMAL_TOL_DEG
            assert float(out.l_s) < PLANE_LS_TOL
            assert abs(float(out.theta_rad) - math.acos(n_true[2])) < math.radians(
                PLANE_NORMAL_TOL_DEG
            )


def test_both_pipelines_on_curved_surfaces_with_noise(intr, render_noisy, estimate):
    rng = np.random.default_rng(SEED)
    for s in (sc.paper_surface(), sc.bump(0.02, 0.06), sc.saddle(0.6)):
        H = _heights(s)
        for k in range(2):
            p, R, n_true = _pose_over(
                s,
                rng.uniform(-0.06, 0.06),
                rng.uniform(-0.15, 0.15),
                rng.uniform(0.12, 0.2),
                rng.uniform(0, 25),
                rng.uniform(0, 360),
            )
            depth = np.asarray(render_noisy(*_f32(H, p, R), jax.random.key(k)))
            out_j, out_o = _both(depth, intr, estimate)
            for out in (out_j, out_o):
                _check_contract(out)
                assert float(out.valid) == 1.0
                assert cc.angle_deg(out.n_s_c, n_true) < CURVED_NORMAL_TOL_DEG
            assert cc.angle_deg(out_j.n_s_c, out_o.n_s_c) < PIPELINES_AGREE_DEG
            assert abs(float(out_j.l_s) - float(out_o.l_s)) < 0.2 * float(out_o.l_s) + 1e-4


def test_segment_under_the_tool_ignores_the_other_side_of_an_edge(intr, render, estimate):
    """Tool 1.5 cm from a 2 cm step (rendered as a ramp over one 8 mm grid cell): the patch
    (r = 3 cm) straddles it. Both pipelines keep the tool's side (flat: the normal is straight
    up); plain PCA of the patch tilts by 20 deg or more."""
    s = sc.step(0.02, 0.05, math.pi / 2, 0.0025)
    H = _heights(s)
    for y_tool in (0.035, 0.065):  # upper (y < 0.05) and lower side
        p, R, n_true = _pose_over(s, 0.0, y_tool, 0.15, 10.0, 30.0)
        depth = np.asarray(render(*_f32(H, p, R)))
        for out in _both(depth, intr, estimate):
            assert float(out.valid) == 1.0
            assert cc.angle_deg(out.n_s_c, n_true) < STEP_NORMAL_TOL_DEG, y_tool
        plain = pj.estimate_jax(
            jnp.asarray(depth), intr, jnp.asarray(TOOL_C, jnp.float32), pj.JaxVisionParams(n_irls=0)
        )
        assert cc.angle_deg(plain.n_s_c, n_true) > 15.0


# ---------------------------------------------------------------------------------------------
# Degenerate frames: a defined fallback, never a NaN, for both pipelines


def _plane_depth(intr, z=0.15) -> np.ndarray:
    return np.full(intr.shape, z, np.float32)


def _degenerate_frames(intr) -> dict[str, np.ndarray]:
    half = _plane_depth(intr)
    half[:, : intr.width // 2 + 8] = 0.0  # the tool axis (image centre) sees nothing
    line = np.zeros(intr.shape, np.float32)
    line[intr.height // 2, :] = 0.15
    nan = np.full(intr.shape, np.nan, np.float32)
    return {
        "empty": np.zeros(intr.shape, np.float32),
        "blocked": np.full(intr.shape, 0.02, np.float32),
        "nan": nan,
        "no_segment_under_tool": half,
        "points_on_a_line": line,
    }


LAST = VisionOutput(
    n_s_c=jnp.array([0.6, 0.0, 0.8]),
    e1_c=jnp.array([0.8, 0.0, -0.6]),
    e2_c=jnp.array([0.0, 1.0, 0.0]),
    l_s=jnp.float32(0.01),
    theta_rad=jnp.float32(math.acos(0.8)),
    valid=jnp.float32(1.0),
    capture_time_s=jnp.float32(1.0),
)


@pytest.mark.parametrize(
    "name", ["empty", "blocked", "nan", "no_segment_under_tool", "points_on_a_line"]
)
def test_degenerate_frames_fall_back(name, intr, estimate):
    depth = _degenerate_frames(intr)[name]
    for last, expect_n in ((None, [0.0, 0.0, 1.0]), (LAST, LAST.n_s_c)):
        for out in _both(depth, intr, estimate, last=last, t=2.0):
            for v in vars(out).values():
                assert np.all(np.isfinite(np.asarray(v))), name
            assert float(out.valid) == 0.0
            np.testing.assert_allclose(out.n_s_c, expect_n, atol=1e-6)
            assert float(out.capture_time_s) == 2.0
            if last is None:
                assert float(out.theta_rad) == 0.0 and float(out.l_s) == 0.0


def test_tool_given_as_a_pixel(intr, render, estimate):
    """The tool axis as the ray through the principal point: the same estimate as the
    optical axis through TOOL_C (the same line). Two descriptions of one line give patch
    weights that differ by rounding; the JAX side is compared in float64 (rounding ~N eps64
    ~ 3e-12 rad on the normal, whose eigenvalue gap is most of the trace), the Open3D side
    computes in float64 itself. 1e-3 deg = 1.7e-5 rad: a wrong axis moves it by degrees."""
    s = sc.paper_surface()
    p, R, _ = _pose_over(s, 0.0, 0.05, 0.15, 10.0, 0.0)
    depth = np.asarray(render(*_f32(_heights(s), p, R)))
    point_c, axis_c = cam.tool_axis_from_pixel(intr.cx, intr.cy, intr)
    with jax.enable_x64(True):
        d64, tool64 = jnp.asarray(depth, jnp.float64), jnp.asarray(TOOL_C, jnp.float64)
        point_j, axis_j = (jnp.asarray(x, jnp.float64) for x in (point_c, axis_c))
        out_j = pj.estimate_jax(d64, intr, point_j, None, None, 0.0, axis_j)
        ref_j = pj.estimate_jax(d64, intr, tool64)
    out_o = po.estimate_open3d(depth, intr, point_c, None, None, 0.0, axis_c)
    ref_o = po.estimate_open3d(depth, intr, TOOL_C)
    for by_pixel, by_point in ((out_j, ref_j), (out_o, ref_o)):
        assert float(by_pixel.valid) == 1.0
        assert cc.angle_deg(by_pixel.n_s_c, by_point.n_s_c) < 1e-3


def test_one_plane_and_partial_nans_are_valid(intr, estimate):
    """A constant depth back-projects every point to the same z exactly (z = depth), so the
    covariance's z row is exactly zero: l_s = 0 and n = [0, 0, 1] up to the eigensolver's
    few ulps, on any CPU."""
    plane = _plane_depth(intr)
    holes = plane.copy()
    holes[::3, ::2] = np.nan
    for depth in (plane, holes):
        for out in _both(depth, intr, estimate, last=LAST):
            _check_contract(out)
            assert float(out.valid) == 1.0 and float(out.l_s) < 1e-6
            np.testing.assert_allclose(out.n_s_c, [0.0, 0.0, 1.0], atol=1e-5)


# ---------------------------------------------------------------------------------------------
# Region growing (PCL's algorithm over Open3D's KD-tree)


def test_region_growing_separates_two_perpendicular_planes():
    rng = np.random.default_rng(SEED)
    g = np.linspace(0.0, 0.05, 25)
    a, b = np.meshgrid(g, g)
    floor = np.stack([a.ravel(), b.ravel(), np.zeros(a.size)], -1)
    wall = np.stack([a.ravel(), np.zeros(a.size), b.ravel() + 0.002], -1)
    pts = np.concatenate([floor, wall]) + rng.normal(scale=1e-5, size=(2 * a.size, 3))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    search = o3d.geometry.KDTreeSearchParamHybrid(0.006, 30)
    pcd.estimate_covariances(search)
    pcd.estimate_normals(search)
    lam = np.linalg.eigvalsh(np.asarray(pcd.covariances))
    curv = lam[:, 0] / lam.sum(-1)
    labels = rg.region_growing(pcd, curv, rg.RegionGrowingParams(min_cluster_size=50))
    lf, lw = labels[: a.size], labels[a.size :]
    # The two big regions: each plane's interior is one label, different from the other's.
    main_f = np.bincount(lf[lf >= 0]).argmax()
    main_w = np.bincount(lw[lw >= 0]).argmax()
    assert main_f != main_w
    assert np.mean(lf == main_f) > 0.8 and np.mean(lw == main_w) > 0.8
    assert not np.any(lw == main_f) and not np.any(lf == main_w)


def test_region_growing_keeps_a_smooth_curved_surface_in_one_region():
    g = np.linspace(-0.04, 0.04, 41)
    a, b = np.meshgrid(g, g)
    z = 0.02 * np.sin(np.pi / 0.19 * b)  # the paper's curvature
    pcd = o3d.geometry.PointCloud(
        o3d.utility.Vector3dVector(np.stack([a.ravel(), b.ravel(), z.ravel()], -1))
    )
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(0.008, 30))
    labels = rg.region_growing(pcd, np.zeros(a.size), rg.RegionGrowingParams())
    assert np.all(labels == 0)


# ---------------------------------------------------------------------------------------------
# JAX pipeline: jit, vmap, grad


def _f64(tree):
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), tree)


def _final_eigenvalues(depth, intr, tool, last, t, monkeypatch) -> np.ndarray:
    """Eigenvalues (3,) of the covariance `estimate_jax` ends with (eager call, spied)."""
    seen = []
    real = pj.eigh_sym3

    def spy(S, gap_rel=1.0e-6):
        lam, V = real(S, gap_rel)
        seen.append(np.asarray(lam))
        return lam, V

    with monkeypatch.context() as mp:
        mp.setattr(pj, "eigh_sym3", spy)
        pj.estimate_jax(depth, intr, tool, None, last, t)
    return seen[-1]


# vmapped and looped calls are different XLA programs: their sums over the N = H W pixels run
# in different orders (and, in float32, with CPU-dependent vector widths and FMA). A weighted
# covariance entry then differs by up to ~N eps tr(S); PCA turns that into an eigenvector
# change of that over the gap to the nearest eigenvalue (first-order perturbation), and the
# two reweightings (n_irls) feed it back once more each: c = 8 covers mean subtraction and
# both. In float32 the bound is ~1e-3 for a round patch (e1's gap is small), useless as a
# test, and the measured differences are CPU-dependent (1.7e-5 on an Intel Xeon, below 1e-5
# on an AMD EPYC); so the batching logic is checked in float64, where it is ~1e-9.
VMAP_PERTURBATION_FACTOR = 8


def test_estimate_jax_vmaps_like_a_loop(intr, render, estimate, monkeypatch):
    """vmap over frames (one degenerate) equals the loop of single calls, in float64, within
    the rounding bound of each frame's PCA (see above)."""
    s = sc.paper_surface()
    H = _heights(s)
    rng = np.random.default_rng(SEED)
    frames, times = [], []
    for k in range(4):
        p, R, _ = _pose_over(
            s, 0.0, rng.uniform(-0.15, 0.15), 0.15, rng.uniform(0, 25), rng.uniform(0, 360)
        )
        frames.append(np.array(render(*_f32(H, p, R))))
        times.append(0.3 * k)
    frames[2][:] = 0.0  # one degenerate frame inside the batch
    with jax.enable_x64(True):
        D = jnp.asarray(np.stack(frames), jnp.float64)
        last = _f64(LAST)
        lasts = jax.tree.map(lambda x: jnp.stack([x] * 4), last)
        tool = jnp.asarray(TOOL_C, jnp.float64)
        ts = jnp.asarray(times, jnp.float64)
        batched = jax.jit(jax.vmap(lambda d, la, t: pj.estimate_jax(d, intr, tool, None, la, t)))(
            D, lasts, ts
        )
        eps = np.finfo(np.float64).eps
        n_pix = intr.width * intr.height
        for k in range(4):
            one = estimate(D[k], tool, last, ts[k])
            if float(one.valid) > 0.5:
                lam = _final_eigenvalues(D[k], intr, tool, last, ts[k], monkeypatch)
                gap = min(lam[1] - lam[0], lam[2] - lam[1])
                tol = VMAP_PERTURBATION_FACTOR * n_pix * eps * lam.sum() / gap
                assert tol < 1e-6, (k, lam)  # the check is meaningful for these frames
            else:
                tol = 0.0  # a fallback repeats `last` exactly
            for a, b in zip(
                jax.tree.leaves(one), jax.tree.leaves(jax.tree.map(lambda x: x[k], batched))
            ):
                assert np.asarray(a).dtype == np.float64
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=tol)
    assert list(np.asarray(batched.valid)) == [1.0, 1.0, 0.0, 1.0]


# Per pixel, a depth is ~100 roundings (48 march steps, 3 refinements, the noise model) of
# magnitude <= 0.3 m: ~100 * 0.3 m * eps. In float32 that is 2e-6 m, and the noise model's
# 0.1 mm quantisation turns a rounding difference at a quantisation boundary into a 1e-4 m
# jump (expected on a few pixels per frame whenever the two programs round differently, which
# depends on the CPU's FMA and vector code); in float64 it is 7e-15 m and a boundary is hit
# with probability ~1e-10 per pixel. So the batching logic is checked in float64.
FRAME_VMAP_ATOL_M = 1e-12


def test_frame_jax_vmaps_over_poses_and_terrains(intr_small):
    """Batched terrains and poses (the `in_axes` way of batching scenes) equal a loop
    (float64, see above)."""
    surfs = [sc.paper_surface(), sc.bump(0.02, 0.05)]
    poses = [_pose_over(s, 0.02, -0.03, 0.15, 15.0, 60.0 * k) for k, s in enumerate(surfs)]
    noise = dn.DepthNoiseParams()
    keys = jax.random.split(jax.random.key(SEED), 2)

    def frame(h, p, r, k):
        return pj.frame_jax(h, p, r, intr_small, noise, k)

    with jax.enable_x64(True):
        Hs = jnp.asarray(np.stack([_heights(s) for s in surfs]), jnp.float64)
        P = jnp.asarray(np.stack([p for p, _, _ in poses]), jnp.float64)
        R = jnp.asarray(np.stack([r for _, r, _ in poses]), jnp.float64)
        batched = jax.jit(jax.vmap(frame))(Hs, P, R, keys)
        assert batched.dtype == jnp.float64
        for k in range(2):
            np.testing.assert_allclose(
                batched[k], jax.jit(frame)(Hs[k], P[k], R[k], keys[k]), atol=FRAME_VMAP_ATOL_M
            )
    assert not np.allclose(batched[0], batched[1])


def test_gradients_are_finite_and_match_finite_differences(intr_small):
    """d theta / d (camera tilt) and d theta / d (surface amplitude), through ray casting and
    the JAX pipeline, vs central differences; finite everywhere."""
    intr = intr_small
    s = sc.paper_surface()
    x, y = 0.01, 0.05
    p0, _, _ = _pose_over(s, x, y, 0.15, 0.0, 0.0)
    with jax.enable_x64(True):
        _check_theta_gradients(intr, jnp.asarray(_heights(s), jnp.float64), p0)
    # Gradients of a degenerate (fallback) frame are finite too (zero), in float32.
    tool = jnp.asarray(TOOL_C, jnp.float32)
    g0 = jax.grad(lambda d: pj.estimate_jax(d, intr, tool).theta_rad)(jnp.zeros(intr.shape))
    assert np.all(np.isfinite(np.asarray(g0))) and not np.any(np.asarray(g0))


def _check_theta_gradients(intr, H0, p0):
    tool = jnp.asarray(TOOL_C, H0.dtype)

    def theta(tilt_rad, amp):
        R = jnp.array(
            [
                [1.0, 0.0, 0.0],
                [0.0, -jnp.cos(tilt_rad), jnp.sin(tilt_rad)],
                [0.0, -jnp.sin(tilt_rad), -jnp.cos(tilt_rad)],
            ]
        )
        H = 0.02 + amp * (H0 - 0.02)  # scale the paper's sinusoid about its mean
        d = pj.frame_jax(H, jnp.asarray(p0, H0.dtype), R, intr)
        return pj.estimate_jax(d, intr, tool).theta_rad

    vg = jax.jit(jax.value_and_grad(theta, argnums=(0, 1)))  # one compile for both

    def f(t, a):
        return vg(t, a)[0]

    t0, a0 = jnp.asarray(0.12, H0.dtype), jnp.asarray(1.0, H0.dtype)
    _, (g_t, g_a) = vg(t0, a0)
    assert g_t.dtype == H0.dtype
    assert np.isfinite(float(g_t)) and np.isfinite(float(g_a))
    eps_t, eps_a = 2e-3, 2e-2
    fd_t = (f(t0 + eps_t, a0) - f(t0 - eps_t, a0)) / (2 * eps_t)
    fd_a = (f(t0, a0 + eps_a) - f(t0, a0 - eps_a)) / (2 * eps_a)
    print("d theta / d tilt", float(g_t), float(fd_t), "d theta / d amp", float(g_a), float(fd_a))
    assert abs(float(g_t) - float(fd_t)) < GRAD_RTOL * abs(float(fd_t)) + GRAD_ATOL
    assert abs(float(g_a) - float(fd_a)) < GRAD_RTOL * abs(float(fd_a)) + GRAD_ATOL


def test_eigh_sym3_gradient_is_finite_at_repeated_eigenvalues():
    S = jnp.diag(jnp.array([1.0, 1.0, 0.1]))  # a round patch: e1, e2 degenerate
    f = lambda S: jnp.sum(pj.eigh_sym3(S)[1][:, 0] ** 3) + jnp.sum(pj.eigh_sym3(S)[0])  # noqa: E731
    g = jax.grad(f)(S)
    assert np.all(np.isfinite(np.asarray(g)))
    # Away from degeneracy it is the exact derivative: central differences in float64
    # (rounding ~eps64 |h| / 2e-3 ~ 1e-12; in float32 it would be ~1e-4, CPU-dependent), so
    # what remains is their O(step^2) truncation, well inside 1e-2 relative.
    rng = np.random.default_rng(SEED)
    A = rng.normal(size=(3, 3))
    dS = rng.normal(size=(3, 3))
    with jax.enable_x64(True):
        S = jnp.asarray(A @ A.T + np.diag([0.0, 1.0, 2.0]), jnp.float64)
        dS = jnp.asarray(dS + dS.T, jnp.float64)

        def h(S):
            lam, V = pj.eigh_sym3(S)
            return jnp.abs(V[:, 0]) @ jnp.array([1.0, 2.0, 3.0]) + lam[0]

        jvp = jax.jvp(h, (S,), (dS,))[1]
        fd = (h(S + 1e-3 * dS) - h(S - 1e-3 * dS)) / 2e-3
        assert jvp.dtype == jnp.float64
    assert abs(float(jvp) - float(fd)) < 1e-2 * abs(float(fd)) + 1e-3
