"""The "mujoco_analytic" contact: MuJoCo's solver, each pad sphere against the analytic
surface's tangent plane at its nearest point, elliptic cone (contact.mujoco_analytic).

The nearest point is checked against a brute-force search and its numpy twin; the model
against MuJoCo's own plane contact on a flat surface (where the tangent plane is the surface,
so the two must be the same simulation); its start-contact check against the geometry. The
MJX loop against the C reference loop under this model: tests/loop/test_reference_loop.py.
"""

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from vaufic_jax.scenes import sampler, surfaces

from vaufic_jax import controller, experiment, robot
from vaufic_jax.batch import environments
from vaufic_jax.contact import contact_model, mujoco_analytic
from vaufic_jax.policy import paper_policy
from vaufic_jax.reference import numpy_contact, numpy_controller
from vaufic_jax.reference.loop import reference_rollout

R_M = robot.PAD_SPHERE_RADIUS_M
BRUTE_HALF_M, BRUTE_N = 0.012, 481  # the brute-force grid: +-12 mm in 50 um steps
# A grid point is at most half a diagonal step (35 um) from the nearest point; at a
# distance e ~ 8 mm that moves the distance by under (35 um)^2 / (2 e) = 8e-8 m.
BRUTE_DIST_ATOL_M = 1e-7
TWIN_ATOL_M = 1e-12  # float64, two implementations of the same iteration


def _one_surface_per_kind(seed, kinds=sampler.KINDS):
    out = []
    for i, kind in enumerate(kinds):
        key = jax.random.PRNGKey(seed + i)
        out += surfaces.unstack(sampler.sample_surfaces(key, 1, kinds=(kind,)))
    return out


def _points_above(s, rng, n, gap_m=(0.004, 0.012)):
    """n base-frame points (n, 3) over the wiping area, gap_m above the surface below them."""
    xy = np.array([0.55, 0.0]) + rng.uniform([-0.08, -0.15], [0.08, 0.15], (n, 2))
    h = np.asarray(jax.vmap(lambda p: surfaces.height_0(s, p))(jnp.asarray(xy)))
    return np.column_stack([xy, h + rng.uniform(*gap_m, n)])


def _raised(s, dz_m):
    return s.replace(offset_m=s.offset_m + dz_m)


def test_nearest_point_is_the_brute_force_minimum_on_smooth_kinds():
    """On every kind but the step (whose edge bends tighter than a pad sphere): the distance
    to the returned point is the grid search's minimum, p - foot lies along the normal there
    (the nearest point's condition), and the normal is the surface's upward unit normal."""
    rng = np.random.default_rng(0)
    g = np.linspace(-BRUTE_HALF_M, BRUTE_HALF_M, BRUTE_N)
    smooth = tuple(k for k in sampler.KINDS if k != "step")
    for s in _one_surface_per_kind(0, smooth):
        points = _points_above(s, rng, 2)
        # float64: float32 would round the base-frame x (~0.55 m) by ~3e-8 m, the size of
        # the margins below; the iteration's own error is ~1e-9 m in distance.
        with jax.enable_x64(True):
            s64 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), s)
            for p in points:
                foot, n = (np.asarray(a) for a in surfaces.closest_point_0(s64, jnp.asarray(p)))
                X, Y = (a.ravel() for a in np.meshgrid(p[0] + g, p[1] + g))
                Z = np.asarray(surfaces.height_0(s64, jnp.stack([jnp.asarray(X), jnp.asarray(Y)])))
                brute = np.sqrt((X - p[0]) ** 2 + (Y - p[1]) ** 2 + (Z - p[2]) ** 2).min()
                e = np.linalg.norm(p - foot)
                assert brute - BRUTE_DIST_ATOL_M <= e <= brute + 1e-8
                np.testing.assert_allclose((p - foot) / e, n, atol=1e-5)
                assert foot[2] == pytest.approx(float(surfaces.height_0(s64, foot)), abs=1e-8)
                np.testing.assert_allclose(n, surfaces.normal_0(s64, foot), atol=1e-6)


def test_nearest_point_is_exact_on_a_plane():
    """One iteration lands on the plane's foot point (float64: the base-frame x ~0.57 m would
    round by ~6e-8 m in float32, the size of the bounds)."""
    s = surfaces.tilted_plane(0.3, -0.2, check=False)  # steeper than the sampler draws
    with jax.enable_x64(True):
        s = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), s)
        p = jnp.array([0.57, 0.03, 0.08], jnp.float64)
        foot, n = surfaces.closest_point_0(s, p, n_iter=1)
        h_foot, h_p = float(surfaces.height_0(s, foot)), float(surfaces.height_0(s, p))
    n_true = np.array([-0.3, 0.2, 1.0]) / np.sqrt(1.13)
    np.testing.assert_allclose(n, n_true, atol=1e-6)
    assert float(foot[2]) == pytest.approx(h_foot, abs=1e-8)
    np.testing.assert_allclose(np.cross(np.asarray(p - foot), n_true), 0.0, atol=1e-7)
    # the distance along the normal is the point's height above the plane times n_z
    e = float(np.asarray(p - foot) @ n_true)
    assert e == pytest.approx((float(p[2]) - h_p) * n_true[2], abs=1e-7)


def test_numpy_twin_runs_the_same_iteration_on_every_kind():
    """numpy_contact.closest_point_0 (the C reference loop's) against the library's, float64,
    the step kind included."""
    rng = np.random.default_rng(1)
    for s in _one_surface_per_kind(2):
        p = _points_above(s, rng, 4)
        foot_np, n_np = numpy_contact.closest_point_0(
            numpy_controller.as_float64_dict(s), p, surfaces.CLOSEST_POINT_ITERATIONS
        )
        with jax.enable_x64(True):
            s64 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), s)
            foot, n = jax.vmap(lambda q: surfaces.closest_point_0(s64, q))(jnp.asarray(p))
        np.testing.assert_allclose(np.asarray(foot), foot_np, rtol=0, atol=TWIN_ATOL_M)
        np.testing.assert_allclose(np.asarray(n), n_np, rtol=0, atol=TWIN_ATOL_M)


def test_quat_turns_z_onto_the_normal():
    rng = np.random.default_rng(2)
    n = rng.normal(size=(5, 3)) * [0.4, 0.4, 0.0] + [0, 0, 1]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    for ni, q in zip(n, mujoco_analytic.quat_z_to(n, np), strict=True):
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, q)
        np.testing.assert_allclose(mat.reshape(3, 3)[:, 2], ni, atol=1e-12)


def test_prepare_points_the_pad_pairs_at_the_planes_and_leaves_the_scene():
    cm = robot.load_model()
    ids, planes = robot.robot_ids(cm), mujoco_analytic.plane_geoms(cm)
    c = mujoco_analytic.prepare_c_model(cm)
    np.testing.assert_array_equal(c.pair_geom1, planes)
    np.testing.assert_array_equal(c.pair_geom2, ids.pad_geoms)
    for k in ("pair_solref", "pair_solimp", "pair_solreffriction", "pair_friction"):
        np.testing.assert_array_equal(getattr(c, k), getattr(cm, k))  # the pad as it is
    assert c.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert (c.geom_sameframe[list(planes)] == mujoco.mjtSameFrame.mjSAMEFRAME_NONE).all()
    # The scene itself is untouched, and the planes collide with nothing in it.
    np.testing.assert_array_equal(cm.pair_geom1, ids.surface_geom)
    assert cm.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert (cm.geom_contype[list(planes)] == 0).all()
    assert (cm.geom_conaffinity[list(planes)] == 0).all()
    m = mujoco_analytic.prepare(mjx.put_model(cm))
    np.testing.assert_array_equal(m.pair_geom1, planes)
    assert m.opt.cone == mjx.ConeType.ELLIPTIC
    # One contact slot per sphere (MJX's height-field collider keeps 4 per pair).
    assert mjx.make_data(m)._impl.contact.dist.shape == (len(ids.pad_geoms),)
    assert mjx.make_data(mjx.put_model(cm))._impl.contact.dist.shape == (4 * len(ids.pad_geoms),)


def test_fwd_position_places_each_plane_under_its_sphere():
    """In MJX, after the model's fwd_position each sphere's contact is its distance to the
    analytic surface, along the surface normal at the nearest point."""
    below = surfaces.paper_surface()
    cm = experiment.model_for(below)
    q0 = experiment.make_scene(cm, below, experiment.StartPose(clearance_m=0.004)).q0
    s = _raised(below, 0.006)  # the pad 2 mm into it
    m = contact_model("mujoco_analytic").prepare(mjx.put_model(cm))
    d = mjx.make_data(m)
    d = jax.jit(mujoco_analytic.fwd_position)(m, d.replace(qpos=d.qpos.at[:7].set(q0)), s)
    c = d._impl.contact
    pads = d.geom_xpos[np.asarray(robot.robot_ids(m).pad_geoms)]
    for i, p in enumerate(np.asarray(pads)):
        foot, n = surfaces.closest_point_0(s, p)
        assert float(c.dist[i]) == pytest.approx(float((p - foot) @ n) - R_M, abs=1e-7)
        np.testing.assert_allclose(c.frame[i].reshape(3, 3)[0], n, atol=1e-6)
    assert (np.asarray(c.dist) < 0).any()  # the start pose presses the pad into the surface


def test_on_a_flat_surface_it_is_mujocos_plane_contact():
    """Flat: every tangent plane is the surface, so the model must be the same simulation as
    MuJoCo's own plane at the surface's height under the elliptic cone (C loop, 1.5 s
    through the impact, to the last bit)."""
    s = surfaces.flat(0.02)
    cm = experiment.model_for(s)
    q0 = np.asarray(experiment.make_scene(cm, s).q0)
    plane = mujoco_analytic.prepare_c_model(cm)  # the elliptic cone; pairs reset below
    plane.pair_geom1[:] = robot.robot_ids(cm).surface_geom
    g = robot.robot_ids(cm).surface_geom
    plane.geom_type[g] = mujoco.mjtGeom.mjGEOM_PLANE
    plane.geom_pos[g] = [0.55, 0.0, float(s.offset_m)]  # the float32 height, as the loop's
    plane.geom_rbound[g] = 0.0
    kw = dict(surface=s, q0=q0, policy=paper_policy(), duration_s=1.5, record_every=10)
    a = reference_rollout(controller.make_params(), model=plane, contact="mujoco", **kw)
    b = reference_rollout(controller.make_params(), model=cm, contact="mujoco_analytic", **kw)
    assert a["in_contact"].mean() > 0.8
    for k in ("p_0_ee", "f_true_ee", "f_ext_ee", "tau_nm"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_start_contact_check_measures_the_sphere_distance():
    """batch.environments' check for this model: clear above the surface, touching when
    the start presses in, and the clearance is the smallest sphere-surface distance."""
    below = surfaces.paper_surface()
    cm = experiment.model_for(below)
    m = mjx.put_model(cm)
    q0 = experiment.make_scene(cm, below, experiment.StartPose(clearance_m=0.004)).q0
    check = environments.START_CONTACT["mujoco_analytic"]
    m_c = contact_model("mujoco_analytic").prepare(m)
    for s, touching in ((below, False), (_raised(below, 0.006), True)):
        hit, gap = check(m, s, q0, None)
        assert bool(hit) is touching
        d = mjx.make_data(m_c)
        d = jax.jit(mujoco_analytic.fwd_position)(m_c, d.replace(qpos=d.qpos.at[:7].set(q0)), s)
        collided = float(np.min(d._impl.contact.dist))  # what the loop's solver sees
        assert float(gap) == pytest.approx(collided, abs=1e-6)
