"""The Panda model and vaufic_jax.robot vs independent references: Franka's DH formula (numpy),
MuJoCo C vs MJX on the same state, gravity compensation, IK."""

import vaufic_jax  # noqa: F401  (sets the XLA CPU flag before jax is imported)

# isort: split
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from vaufic_jax.scenes import grid

from vaufic_jax import robot

SURFACE_HEIGHT_M = 0.02

# Tolerances.
FK_DH_ATOL = 1e-9  # flange pose vs the DH product (float64, m and rotation entries)
# MJX float32 vs C float64. Kinematics: a site position sums ~8 body offsets rotated by
# float32 frames, ~40 roundings of values < 1 m at half an ulp (3e-8): 1.2e-6 m, on any CPU.
MJX_POS_ATOL_M = 2e-6  # MJX float32 vs C float64: site positions
MJX_ROT_ATOL = 2e-6  # site rotation matrix entries
MJX_M_RTOL = 1e-4  # mass matrix, relative to its largest entry
MJX_BIAS_RTOL = 1e-4  # qfrc_bias relative to its largest entry (>= 1 N m)
MJX_QPOS_ATOL = 1e-6  # one step, rad
MJX_QVEL_FREE_ATOL = 1e-4  # one step out of contact, rad/s
# One step in contact: two Newton solvers (float32 MJX, float64 C) stop at slightly different
# iterates; measured 4e-5 rad/s. Another CPU changes MJX's float32 rounding by ulps, which the
# contact solve amplifies by its condition (the same on every CPU), so 12x the measured value.
MJX_QVEL_CONTACT_ATOL = 5e-4
CONTACT_PENETRATION_M = 2e-4  # contact states: pad pressed this far into the flat surface
MJX_JAC_ATOL = 2e-6  # J_0_ee entries (m or 1)
LAMBDA_RTOL = 5e-4  # regularised Cartesian inertia vs the exact inverse, wiping poses
LAMBDA_REG_RTOL = 1e-3  # vs the same regularised formula in numpy float64, any pose
GRAVCOMP_DRIFT_C_RAD = 1e-8  # 2 s of tau = qfrc_bias in C, float64 (measured 0)
GRAVCOMP_DRIFT_MJX_RAD = 1e-5  # 1 s in MJX, float32 (measured 1e-7)
IK_POS_TOL_M, IK_ROT_TOL_RAD = 1e-4, 1e-3

DH = np.array(  # a_{i-1} (m), d_i (m), alpha_{i-1} (rad): Franka's modified DH, flange last
    [
        [0.0, 0.333, 0.0],
        [0.0, 0.0, -np.pi / 2],
        [0.0, 0.316, np.pi / 2],
        [0.0825, 0.0, np.pi / 2],
        [-0.0825, 0.384, -np.pi / 2],
        [0.0, 0.0, np.pi / 2],
        [0.088, 0.0, np.pi / 2],
        [0.0, 0.107, 0.0],
    ]
)


def _dh_flange(q: np.ndarray) -> np.ndarray:
    """T_0_flange (4, 4) by Craig's convention: T = RotX(alpha) TransX(a) RotZ(theta) TransZ(d)."""
    T = np.eye(4)
    for (a, d, alpha), theta in zip(DH, [*q, 0.0], strict=True):
        ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
        T = T @ np.array(
            [
                [ct, -st, 0.0, a],
                [st * ca, ct * ca, -sa, -sa * d],
                [st * sa, ct * sa, ca, ca * d],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
    return T


def _flat(height_m: float) -> np.ndarray:
    return np.full(grid.NROW * grid.NCOL, height_m / grid.ELEVATION_M)


def _random_q(rng: np.random.Generator, n: int) -> np.ndarray:
    lo, hi = robot.JOINT_POS_LIMITS_RAD.T
    return rng.uniform(lo + 0.05, hi - 0.05, size=(n, 7))


@pytest.fixture(scope="module", autouse=True)
def mjx_rank_promotion():
    """MJX itself relies on implicit rank promotion, which tests/conftest.py makes an error."""
    with jax.numpy_rank_promotion("allow"):
        yield


@pytest.fixture(scope="module")
def model():
    return robot.load_model(_flat(SURFACE_HEIGHT_M))


@pytest.fixture(scope="module")
def ids(model):
    return robot.robot_ids(model)


def _sim(mx, d, n_steps, gravity_comp):
    """n_steps (traced) MJX steps; with gravity_comp (traced bool), ctrl = qfrc_bias(q, qd)."""

    def body(_, d):
        ctrl = jnp.where(gravity_comp, mjx.forward(mx, d).qfrc_bias, d.ctrl)
        return mjx.step(mx, d.replace(ctrl=ctrl))

    return jax.lax.fori_loop(0, n_steps, body, d)


@pytest.fixture(scope="module")
def mjx_fns(model):
    """One compile each (MJX compiles take ~10-20 s on 2 cores): forward, a simulation loop with
    a traced step count, ee kinematics."""
    mx = mjx.put_model(model)
    return mx, jax.jit(mjx.forward), jax.jit(_sim), jax.jit(robot.ee_kinematics_mjx)


def _mjx_data(model, q, qd, ctrl):
    d = mjx.make_data(model)
    return d.replace(
        qpos=jnp.asarray(q, jnp.float32),
        qvel=jnp.asarray(qd, jnp.float32),
        ctrl=jnp.asarray(ctrl, jnp.float32),
    )


def _c_data(model, q, qd, ctrl):
    d = mujoco.MjData(model)
    d.qpos[:], d.qvel[:], d.ctrl[:] = q, qd, ctrl
    return d


# --- the model ---------------------------------------------------------------------------


def test_forward_kinematics_matches_dh(model, ids):
    d = mujoco.MjData(model)
    for q in _random_q(np.random.default_rng(0), 20):
        d.qpos[:] = q
        mujoco.mj_kinematics(model, d)
        T = _dh_flange(q)
        np.testing.assert_allclose(d.site_xpos[ids.flange_site], T[:3, 3], atol=FK_DH_ATOL)
        np.testing.assert_allclose(
            d.site_xmat[ids.flange_site].reshape(3, 3), T[:3, :3], atol=FK_DH_ATOL
        )
        # ee: the flange frame moved TOOL_LENGTH_M along its z, same axes.
        p_ee, R_ee = robot.ee_pose(model, d)
        np.testing.assert_allclose(p_ee, T[:3, 3] + robot.TOOL_LENGTH_M * T[:3, 2], atol=1e-9)
        np.testing.assert_allclose(R_ee, T[:3, :3], atol=1e-9)


def test_limits_actuators_and_passive_terms(model):
    np.testing.assert_allclose(model.jnt_range, robot.JOINT_POS_LIMITS_RAD)
    assert model.jnt_limited.all()
    lim = robot.JOINT_TORQUE_LIMITS_NM
    np.testing.assert_allclose(model.actuator_ctrlrange, np.stack([-lim, lim], 1))
    np.testing.assert_allclose(model.actuator_forcerange, np.stack([-lim, lim], 1))
    assert model.actuator_ctrllimited.all() and model.actuator_forcelimited.all()
    np.testing.assert_allclose(model.actuator_gear[:, 0], 1.0)
    np.testing.assert_allclose(model.actuator_gainprm[:, 0], 1.0)
    np.testing.assert_allclose(model.actuator_biasprm, 0.0)  # no position servo
    np.testing.assert_allclose(model.actuator_trnid[:, 0], np.arange(7))
    for name in ("dof_damping", "dof_armature", "dof_frictionloss", "jnt_stiffness"):
        np.testing.assert_allclose(getattr(model, name), 0.0, err_msg=name)
    # Gaz et al.'s masses (kg), links 1-7.
    masses = [4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555, 0.735522]
    for i, m_kg in enumerate(masses):
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"link{i + 1}")
        assert model.body_mass[b] == pytest.approx(m_kg)
    free = robot.load_model(joint_limit_constraints=False)
    assert not free.jnt_limited.any()


def test_scene_options_and_collisions(model, ids):
    assert model.opt.timestep == 1e-3
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert model.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert model.nmat > 0  # mjx.ray crashes on models without materials
    # Only the explicit tool-pad/surface pairs collide.
    assert not model.geom_contype.any() and not model.geom_conaffinity.any()
    pairs = {tuple(sorted(p)) for p in zip(model.pair_geom1, model.pair_geom2, strict=True)}
    assert pairs == {tuple(sorted((ids.surface_geom, g))) for g in ids.pad_geoms}
    np.testing.assert_allclose(model.pair_friction[:, 0], 0.5)
    np.testing.assert_array_equal(model.pair_dim, 3)
    for g in ids.pad_geoms:
        assert model.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE
        assert model.geom_bodyid[g] == ids.ee_body
    np.testing.assert_allclose(model.hfield_size[ids.hfield], [0.13, 0.255, 0.06, 0.01])


def test_sites_pad_and_cameras(model, ids):
    d = mujoco.MjData(model)
    d.qpos[:] = robot.Q_READY
    mujoco.mj_kinematics(model, d)
    mujoco.mj_camlight(model, d)
    p_ee, R_ee = robot.ee_pose(model, d)
    # The ee site is the centre of the sphere bottoms, in the pad plane.
    r = model.geom_size[list(ids.pad_geoms), 0]
    bottoms = d.geom_xpos[list(ids.pad_geoms)] + r[:, None] * R_ee[:, 2]
    np.testing.assert_allclose(bottoms.mean(0), p_ee, atol=1e-9)
    np.testing.assert_allclose((bottoms - p_ee) @ R_ee[:, 2], 0.0, atol=1e-9)
    np.testing.assert_allclose(r, robot.PAD_SPHERE_RADIUS_M)
    # Camera site: OpenCV frame with R_ee_camera = I, 5-7 cm beside the tool axis.
    R_cam = d.site_xmat[ids.camera_site].reshape(3, 3)
    np.testing.assert_allclose(R_cam, R_ee, atol=1e-9)
    offset_ee = R_ee.T @ (d.site_xpos[ids.camera_site] - p_ee)
    assert 0.05 <= np.hypot(offset_ee[0], offset_ee[1]) <= 0.07
    assert offset_ee[2] < -0.1  # behind the contact plane, looking along +ee z
    # The MuJoCo camera sits at the same point and looks along its -z = ee z.
    R_mj = d.cam_xmat[ids.flange_cam].reshape(3, 3)
    np.testing.assert_allclose(d.cam_xpos[ids.flange_cam], d.site_xpos[ids.camera_site], atol=1e-9)
    np.testing.assert_allclose(-R_mj[:, 2], R_ee[:, 2], atol=1e-9)
    np.testing.assert_allclose(R_mj[:, 0], R_cam[:, 0], atol=1e-9)  # image x right
    assert model.cam_fovy[ids.flange_cam] == pytest.approx(58.0)


def test_q_ready_points_tool_down_above_surface_centre(model):
    d = mujoco.MjData(model)
    d.qpos[:] = robot.Q_READY
    mujoco.mj_kinematics(model, d)
    p, R = robot.ee_pose(model, d)
    np.testing.assert_allclose(p, robot.P_0_EE_READY, atol=1e-4)
    np.testing.assert_allclose(R, robot.R_0_EE_DOWN, atol=1e-3)
    assert p[2] > grid.ELEVATION_M + 0.03  # clear of any scene's surface
    lo, hi = robot.JOINT_POS_LIMITS_RAD.T
    assert np.all((lo < robot.Q_READY) & (robot.Q_READY < hi))


# --- load_model validation -------------------------------------------------------------------


def test_load_model_writes_and_validates_hfield():
    rng = np.random.default_rng(1)
    h = rng.uniform(0, 1, (grid.NROW, grid.NCOL))
    m = robot.load_model(h)
    np.testing.assert_allclose(m.hfield_data, h.reshape(-1).astype(np.float32))
    np.testing.assert_allclose(robot.load_model().hfield_data, 0.0)
    for bad in (np.zeros(10), np.full(grid.NROW * grid.NCOL, 1.5), -h, h.astype(complex)):
        with pytest.raises(robot.HeightFieldError):
            robot.load_model(bad)
    nan = h.copy()
    nan[3, 4] = np.nan
    with pytest.raises(robot.HeightFieldError):
        robot.load_model(nan)
    for kw in ({"timestep": 0.0}, {"solver_iterations": 0}, {"ls_iterations": 2.5}):
        with pytest.raises(robot.RobotInputError):
            robot.load_model(**kw)
    m1 = robot.load_model(timestep=2e-3, solver_iterations=1, ls_iterations=3)
    assert (m1.opt.timestep, m1.opt.iterations, m1.opt.ls_iterations) == (2e-3, 1, 3)
    assert issubclass(robot.HeightFieldError, ValueError)


# --- MJX vs C ------------------------------------------------------------------------------


def _states(model, rng):
    """(name, q, qd, ctrl): two free states and two with the pad pressed into the surface.

    The penetration is small, as in the pressing runs (~0.1 mm): deeper, the spheres also touch
    the side faces of neighbouring height-field prisms, and C (all contacts) and MJX (at most 4
    per sphere) then keep different contact sets.
    """
    out = []
    for q in _random_q(rng, 2):
        out.append(("free", q, rng.uniform(-1, 1, 7), rng.uniform(-0.5, 0.5, 7) * 12))
    for k in range(2):
        p = np.array([0.55 + 0.04 * k, -0.05 * k, SURFACE_HEIGHT_M - CONTACT_PENETRATION_M])
        q = robot.solve_ik(model, p, robot.R_0_EE_DOWN, robot.Q_READY)
        out.append(("contact", q, rng.uniform(-0.05, 0.05, 7), rng.uniform(-1, 1, 7)))
    return out


@pytest.mark.slow
def test_mjx_matches_c(model, mjx_fns):
    mx, forward, sim, _ = mjx_fns
    for name, q, qd, ctrl in _states(model, np.random.default_rng(2)):
        dc = _c_data(model, q, qd, ctrl)
        mujoco.mj_forward(model, dc)
        dx = forward(mx, _mjx_data(model, q, qd, ctrl))
        if name == "contact":  # the same contacts in both
            assert dc.ncon > 0 and dc.ncon == int(jnp.sum(dx._impl.contact.dist < 0.0))
        np.testing.assert_allclose(dx.site_xpos, dc.site_xpos, atol=MJX_POS_ATOL_M)
        np.testing.assert_allclose(
            np.asarray(dx.site_xmat).reshape(-1, 9), dc.site_xmat, atol=MJX_ROT_ATOL
        )
        M_c = np.zeros((7, 7))
        mujoco.mj_fullM(model, dc, M_c)
        M_x = np.asarray(mjx.full_m(mx, dx))
        np.testing.assert_allclose(M_x, M_c, atol=MJX_M_RTOL * np.abs(M_c).max())
        scale = max(1.0, np.abs(dc.qfrc_bias).max())
        np.testing.assert_allclose(dx.qfrc_bias, dc.qfrc_bias, atol=MJX_BIAS_RTOL * scale)
        mujoco.mj_step(model, dc)
        dx1 = sim(mx, _mjx_data(model, q, qd, ctrl), 1, False)
        np.testing.assert_allclose(dx1.qpos, dc.qpos, atol=MJX_QPOS_ATOL)
        tol = MJX_QVEL_CONTACT_ATOL if name == "contact" else MJX_QVEL_FREE_ATOL
        np.testing.assert_allclose(dx1.qvel, dc.qvel, atol=tol, err_msg=name)


def test_hfield_convention_c_and_mjx(mjx_fns):
    """data[r * NCOL + c] is the height at (X_GRID_M[c], Y_GRID_M[r]) in C and MJX alike: on a
    surface sloping along y only, contacts sit on the analytic surface and both agree."""
    _, forward, _, _ = mjx_fns

    def h_m(y):
        return 0.01 + 0.03 * (y + grid.SIZE_Y_M / 2) / grid.SIZE_Y_M

    rows = h_m(grid.Y_GRID_M) / grid.ELEVATION_M
    model = robot.load_model(np.repeat(rows[:, None], grid.NCOL, axis=1))
    mx = mjx.put_model(model)
    for y in (-0.15, 0.15):
        p = np.array([grid.P_0_SURFACE[0], y, h_m(y)])
        q = robot.solve_ik(model, p, robot.R_0_EE_DOWN, robot.Q_READY)
        dc = _c_data(model, q, np.zeros(7), np.zeros(7))
        mujoco.mj_forward(model, dc)
        assert dc.ncon > 0
        for con in dc.contact[: dc.ncon]:
            # The contact point is midway into the penetration, below the surface by dist / 2.
            z_surface = h_m(con.pos[1] - grid.P_0_SURFACE[1])
            assert abs(con.pos[2] - (z_surface + con.dist / 2)) < 2e-4
        dx = forward(mx, _mjx_data(model, q, np.zeros(7), np.zeros(7)))
        d_min = min(con.dist for con in dc.contact[: dc.ncon])
        assert float(jnp.min(dx._impl.contact.dist)) == pytest.approx(d_min, abs=1e-6)


def _wiping_poses(model):
    """Q_READY and two poses with the pad on the surface at its corners."""
    qs = [robot.Q_READY]
    for dx, dy in ((-0.1, 0.2), (0.1, -0.2)):
        p = grid.P_0_SURFACE + np.array([dx, dy, SURFACE_HEIGHT_M])
        qs.append(robot.solve_ik(model, p, robot.R_0_EE_DOWN, robot.Q_READY))
    return qs


def test_ee_kinematics_mjx_matches_c(model, ids, mjx_fns):
    mx, forward, _, ee_kin = mjx_fns
    rng = np.random.default_rng(4)
    jacp, jacr = np.zeros((3, 7)), np.zeros((3, 7))
    M = np.zeros((7, 7))
    wiping = _wiping_poses(model)
    for i, q in enumerate([*wiping, *_random_q(rng, 3)]):
        dc = _c_data(model, q, np.zeros(7), np.zeros(7))
        mujoco.mj_forward(model, dc)
        dx = forward(mx, _mjx_data(model, q, np.zeros(7), np.zeros(7)))
        p, R, J, Lam = (np.asarray(a) for a in ee_kin(mx, dx))
        p_c, R_c = robot.ee_pose(model, dc)
        np.testing.assert_allclose(p, p_c, atol=MJX_POS_ATOL_M)
        np.testing.assert_allclose(R, R_c, atol=MJX_ROT_ATOL)
        mujoco.mj_jacSite(model, dc, jacp, jacr, ids.ee_site)
        J_c = np.vstack([jacp, jacr])
        np.testing.assert_allclose(J, J_c, atol=MJX_JAC_ATOL)
        mujoco.mj_fullM(model, dc, M)
        A = J_c @ np.linalg.solve(M, J_c.T)
        Lam_reg = np.linalg.inv(A + 1e-5 * np.eye(6))  # the documented regularisation
        np.testing.assert_allclose(Lam, Lam_reg, atol=LAMBDA_REG_RTOL * np.abs(Lam_reg).max())
        if i < len(wiping):  # there the regularisation is negligible
            Lam_c = np.linalg.inv(A)
            np.testing.assert_allclose(Lam, Lam_c, atol=LAMBDA_RTOL * np.abs(Lam_c).max())
        assert np.all(np.linalg.eigvalsh(Lam) > 0)


# --- gravity compensation -----------------------------------------------------------------------


def _hold_poses(model):
    """Q_READY and two poses with the pad well above the surface."""
    qs = [robot.Q_READY]
    for p in ([0.45, 0.15, 0.25], [0.6, -0.2, 0.15]):
        qs.append(robot.solve_ik(model, np.array(p), robot.R_0_EE_DOWN, robot.Q_READY))
    return qs


def test_gravity_compensation_holds_pose_c(model):
    for q in _hold_poses(model):
        d = _c_data(model, q, np.zeros(7), np.zeros(7))
        for _ in range(2000):  # 2 s
            mujoco.mj_step1(model, d)
            d.ctrl[:] = d.qfrc_bias
            mujoco.mj_step2(model, d)
        assert d.ncon == 0
        assert np.abs(d.qpos - q).max() < GRAVCOMP_DRIFT_C_RAD
        # The torque limits suffice to hold the arm with its tool.
        assert np.all(np.abs(d.qfrc_bias) < 0.8 * robot.JOINT_TORQUE_LIMITS_NM)


@pytest.mark.slow
def test_gravity_compensation_holds_pose_mjx(model, mjx_fns):
    mx, _, sim, _ = mjx_fns
    for q in _hold_poses(model):
        d = sim(mx, _mjx_data(model, q, np.zeros(7), np.zeros(7)), 1000, True)  # 1 s
        assert np.abs(np.asarray(d.qpos) - q).max() < GRAVCOMP_DRIFT_MJX_RAD
    # Without compensation the same pose falls: the test can fail.
    d = sim(mx, _mjx_data(model, robot.Q_READY, np.zeros(7), np.zeros(7)), 100, False)
    assert np.abs(np.asarray(d.qpos) - robot.Q_READY).max() > 100 * GRAVCOMP_DRIFT_MJX_RAD


# --- IK -----------------------------------------------------------------------------------------


def test_ik_reaches_random_poses_above_surface(model):
    rng = np.random.default_rng(5)
    d = mujoco.MjData(model)
    lo, hi = robot.JOINT_POS_LIMITS_RAD.T
    for _ in range(10):
        p = grid.P_0_SURFACE + np.array(
            [
                rng.uniform(-grid.SIZE_X_M / 2, grid.SIZE_X_M / 2),
                rng.uniform(-grid.SIZE_Y_M / 2, grid.SIZE_Y_M / 2),
                rng.uniform(0.03, 0.2),
            ]
        )
        # Tool down, tilted up to 20 deg, turned up to +-60 deg about the vertical.
        axis = np.array([*rng.normal(size=2), 0.0])
        tilt = rng.uniform(0, np.deg2rad(20)) * axis / np.linalg.norm(axis)
        R = _rotvec_to_mat(tilt) @ _rotvec_to_mat([0, 0, rng.uniform(-1, 1)]) @ robot.R_0_EE_DOWN
        q = robot.solve_ik(model, p, R, robot.Q_READY)
        assert np.all((lo <= q) & (q <= hi))
        d.qpos[:] = q
        mujoco.mj_kinematics(model, d)
        p_got, R_got = robot.ee_pose(model, d)
        assert np.linalg.norm(p_got - p) < IK_POS_TOL_M
        assert np.arccos(np.clip((np.trace(R.T @ R_got) - 1) / 2, -1, 1)) < IK_ROT_TOL_RAD


def _rotvec_to_mat(v) -> np.ndarray:
    quat, R = np.zeros(4), np.zeros(9)
    v = np.asarray(v, dtype=float)
    angle = np.linalg.norm(v)
    mujoco.mju_axisAngle2Quat(quat, v / angle if angle > 0 else np.array([0, 0, 1.0]), angle)
    mujoco.mju_quat2Mat(R, quat)
    return R.reshape(3, 3)


def test_ik_unreachable_and_bad_input(model):
    with pytest.raises(robot.UnreachableError):
        robot.solve_ik(model, np.array([2.5, 0.0, 0.3]), robot.R_0_EE_DOWN, robot.Q_READY)
    assert issubclass(robot.UnreachableError, ValueError)
    with pytest.raises(robot.RobotInputError):
        robot.solve_ik(model, np.zeros(2), robot.R_0_EE_DOWN, robot.Q_READY)
    with pytest.raises(robot.RobotInputError):
        robot.solve_ik(model, np.zeros(3), 2 * np.eye(3), robot.Q_READY)
    with pytest.raises(robot.RobotInputError):
        robot.solve_ik(model, np.zeros(3), np.eye(3), np.zeros(6))
