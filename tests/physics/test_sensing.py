"""The momentum observer and the wrench estimate vs MuJoCo's constraint forces (C and MJX)."""

import vaufic_jax  # noqa: F401  (sets the XLA CPU flag before jax is imported)

# isort: split
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from vaufic_jax.scenes import grid

from vaufic_jax import robot, sensing
from vaufic_jax.contact import mujoco_contact

DT_S = 1e-3
SURFACE_HEIGHT_M = 0.02  # flat height field at this height
PUSH_N = 15.0  # the paper's desired normal force
PRESS_STEPS = 1000  # 1 s at 1 kHz
AVG_STEPS = 100  # average the last 100 ms
# Joint PD towards the configuration with the pad on the surface (N m/rad, N m s/rad).
KP_Q = np.array([100.0, 100.0, 100.0, 100.0, 30.0, 30.0, 30.0])
KD_Q = np.array([10.0, 10.0, 10.0, 10.0, 2.0, 2.0, 2.0])

# Tolerances.
OBS_VS_TRUTH_FORCE_N = 0.1  # observer wrench vs MJX ground truth, static contact, float32
OBS_VS_TRUTH_MOMENT_NM = 0.01
# MJX ground truth vs C mj_contactForce at the same state. With the compliant pad (solimp
# 0.3 ... 0.9) the two Newton solvers (float32 MJX, float64 C, 4 iterations each) stop at
# forces 1.7 % apart (0.27 N of 16 N measured; 0.02 N with the earlier stiff contact): the
# bound is on the solvers' agreement as much as on the decoding.
TRUTH_VS_C_FORCE_N = 0.5
# Moments: measured 0.038 N m, the split of the load among the 3 spheres differs more.
TRUTH_VS_C_MOMENT_NM = 0.06
JT_W_VS_QFRC_NM = 1e-3  # J_ee^T w_on_robot vs qfrc_constraint (same MJX forces)
NORMAL_FORCE_BAND_N = 2.0  # pressed normal force is 15 N +- this (the joint PD adds ~1.3 N)
# K_O dt = 1 on C data: r_{k+1} vs qfrc_constraint_k. The float32 update is ~20 roundings of
# values of the torques' scale: 20 * 6e-8 = 1.2e-6 relative (measured < 1e-7), on any CPU.
DEADBEAT_REL = 1e-5
NOISE_STD_REL = 0.07  # empirical std of the residual vs the filtered-noise formula
# Damped pseudo-inverse of J^T recovers a wrench: the damping's (1e-3 / sigma_min(J))^2 < 1e-4
# bias (sensing.wrench_on_robot_from_torque) dominates float32 rounding (cond(J J^T) eps32).
PINV_REL = 1e-4


def _flat(height_m: float) -> np.ndarray:
    return np.full(grid.NROW * grid.NCOL, height_m / grid.ELEVATION_M)


@pytest.fixture(scope="module")
def scene():
    model = robot.load_model(_flat(SURFACE_HEIGHT_M))
    p_surface = np.array([*grid.P_0_SURFACE[:2], SURFACE_HEIGHT_M])
    q_touch = robot.solve_ik(model, p_surface, robot.R_0_EE_DOWN, robot.Q_READY)
    q_start = robot.solve_ik(
        model, p_surface + np.array([0.0, 0.0, 0.002]), robot.R_0_EE_DOWN, q_touch
    )
    return model, q_touch, q_start


@pytest.fixture
def mjx_rank_promotion():
    """MJX itself relies on implicit rank promotion, which tests/conftest.py makes an error."""
    with jax.numpy_rank_promotion("allow"):
        yield


@pytest.fixture(scope="module")
def press(scene):
    """1 s in MJX: gravity compensation + joint PD to q_touch + 15 N down through J^T, from 2 mm
    above the surface; the observer runs inside the scan on the robot's own signals."""
    model, q_touch, q_start = scene
    mx = mjx.put_model(model)
    params = sensing.observer_params()
    kp, kd, qt = (jnp.asarray(a, jnp.float32) for a in (KP_Q, KD_Q, q_touch))
    push_0 = jnp.array([0.0, 0.0, -PUSH_N, 0.0, 0.0, 0.0])  # force by the robot, base frame

    def step(carry, _):
        d, obs = carry
        d = mjx.forward(mx, d)
        _, R, J, _ = robot.ee_kinematics_mjx(mx, d)
        tau = d.qfrc_bias + kp * (qt - d.qpos) - kd * d.qvel + J.T @ push_0
        d_next = mjx.step(mx, d.replace(ctrl=tau))
        # Step k's M and qfrc_bias (d's forward pass), the torque actually applied (clipped).
        obs = sensing.observer_update(
            params,
            obs,
            mjx.full_m(mx, d),
            d.qvel,
            d_next.qvel,
            d_next.qfrc_actuator,
            d.qfrc_bias,
            DT_S,
        )
        out = {
            "f_obs_ee": sensing.f_ext_by_robot_ee(R, J, obs.r),
            "f_true_0": mujoco_contact.contact_wrench_ground_truth(mx, d_next),
            "R": R,
            "J": J,
            "qfrc_constraint": d_next.qfrc_constraint,
            "qpos": d.qpos,  # the state the step's forces belong to
            "qvel": d.qvel,
        }
        return (d_next, obs), out

    d0 = mjx.make_data(model).replace(qpos=jnp.asarray(q_start, jnp.float32))
    roll = jax.jit(lambda d, o: jax.lax.scan(step, (d, o), None, length=PRESS_STEPS))
    with jax.numpy_rank_promotion("allow"):  # MJX relies on it; tests/conftest.py raises
        (d_end, _), trace = roll(d0, sensing.observer_init())
    return mx, d_end, jax.tree.map(np.asarray, trace)


@pytest.mark.slow
def test_observer_wrench_converges_to_ground_truth(press):
    _, _, tr = press
    sl = slice(-AVG_STEPS, None)
    f_true_ee = np.concatenate(
        [
            np.einsum("nji,nj->ni", tr["R"][sl], tr["f_true_0"][sl, :3]),
            np.einsum("nji,nj->ni", tr["R"][sl], tr["f_true_0"][sl, 3:]),
        ],
        axis=1,
    ).mean(0)
    f_obs_ee = tr["f_obs_ee"][sl].mean(0)
    # Pressing down with 15 N reads f_ext_ee[2] ~ +15 N (wrench by the robot, ee frame).
    assert abs(f_true_ee[2] - PUSH_N) < NORMAL_FORCE_BAND_N, f_true_ee
    np.testing.assert_allclose(f_obs_ee[:3], f_true_ee[:3], atol=OBS_VS_TRUTH_FORCE_N)
    np.testing.assert_allclose(f_obs_ee[3:], f_true_ee[3:], atol=OBS_VS_TRUTH_MOMENT_NM)
    # Before contact the estimate is zero and then rises: it is not a constant.
    assert np.abs(tr["f_obs_ee"][:5]).max() < OBS_VS_TRUTH_FORCE_N


@pytest.mark.slow
def test_ground_truth_consistent_with_qfrc_constraint(press):
    """All contacts are on the tool body, so sum J_c^T f_c = J_ee^T (wrench on robot at ee)."""
    _, _, tr = press
    tau = np.einsum("nij,ni->nj", tr["J"], -tr["f_true_0"])
    scale = max(1.0, np.abs(tr["qfrc_constraint"]).max())
    np.testing.assert_allclose(tau, tr["qfrc_constraint"], atol=JT_W_VS_QFRC_NM * scale)


@pytest.mark.slow
def test_ground_truth_matches_c_contact_force(press, mjx_rank_promotion):
    """The last step's MJX contact forces vs C's at the same state (before that step)."""
    mx, d_end, tr = press
    model = robot.load_model(_flat(SURFACE_HEIGHT_M))
    ids = robot.robot_ids(model)
    truth = np.asarray(mujoco_contact.contact_wrench_ground_truth(mx, d_end))
    np.testing.assert_allclose(truth, tr["f_true_0"][-1], atol=1e-6)
    dc = mujoco.MjData(model)
    dc.qpos[:], dc.qvel[:], dc.ctrl[:] = tr["qpos"][-1], tr["qvel"][-1], d_end.ctrl
    dc.qacc_warmstart[:] = d_end.qacc_warmstart
    mujoco.mj_forward(model, dc)
    assert dc.ncon > 0
    p_ee = dc.site_xpos[ids.ee_site]
    w = np.zeros(6)
    for i in range(dc.ncon):
        con = dc.contact[i]
        f6 = np.zeros(6)
        mujoco.mj_contactForce(model, dc, i, f6)
        frame = con.frame.reshape(3, 3)
        f_on_geom2, t_on_geom2 = frame.T @ f6[:3], frame.T @ f6[3:]
        sign = 1.0 if con.geom[1] in ids.pad_geoms else -1.0
        w[:3] += sign * f_on_geom2
        w[3:] += sign * (np.cross(con.pos - p_ee, f_on_geom2) + t_on_geom2)
    f_by_robot_c = -w
    np.testing.assert_allclose(truth[:3], f_by_robot_c[:3], atol=TRUTH_VS_C_FORCE_N)
    np.testing.assert_allclose(truth[3:], f_by_robot_c[3:], atol=TRUTH_VS_C_MOMENT_NM)
    # The robot pushes down on the surface: force by the robot along base -z.
    assert f_by_robot_c[2] < -0.9 * PUSH_N


def test_deadbeat_observer_reproduces_c_constraint_force(scene):
    """K_O dt = 1: r_{k+1} = M_k (qd_{k+1} - qd_k)/dt - tau_c + qfrc_bias = qfrc_constraint_k,
    on a C MuJoCo step in contact (exactness of the discrete model)."""
    model, q_touch, _ = scene
    d = mujoco.MjData(model)
    d.qpos[:7] = q_touch
    params = sensing.observer_params(gain_per_s=1.0 / DT_S)
    update = jax.jit(sensing.observer_update)
    M = np.zeros((7, 7))
    jacp, jacr = np.zeros((3, 7)), np.zeros((3, 7))
    ee = robot.robot_ids(model).ee_site
    checked = 0
    for k in range(60):
        mujoco.mj_forward(model, d)
        mujoco.mj_jacSite(model, d, jacp, jacr, ee)
        d.ctrl[:] = d.qfrc_bias + KP_Q * (q_touch - d.qpos) - KD_Q * d.qvel
        d.ctrl[:] += jacp.T @ [0.0, 3.0, -PUSH_N]  # press and slide a little
        mujoco.mj_forward(model, d)
        mujoco.mj_fullM(model, d, M)
        qd, tau_c, bias = d.qvel.copy(), d.qfrc_actuator.copy(), d.qfrc_bias.copy()
        qfrc_c = d.qfrc_constraint.copy()
        mujoco.mj_step(model, d)
        if k % 20 == 19:
            obs = update(
                params,
                sensing.observer_init(),
                *(jnp.asarray(a, jnp.float32) for a in (M, qd, d.qvel, tau_c, bias)),
                DT_S,
            )
            scale = max(1.0, np.abs(qfrc_c).max())
            np.testing.assert_allclose(np.asarray(obs.r), qfrc_c, atol=DEADBEAT_REL * scale)
            checked += int(np.abs(qfrc_c).max() > 1.0)
    assert checked >= 2, "the test never saw a real contact force"


def _static_residuals(params, key, n_steps):
    """Observer on a robot at rest with no external torque: r only sees the sensor."""
    z = jnp.zeros(7)

    def body(state, k):
        state = sensing.observer_update(params, state, jnp.eye(7), z, z, z, z, DT_S, k)
        return state, state.r

    keys = None if key is None else jax.random.split(key, n_steps)
    if keys is None:
        return jax.lax.scan(lambda s, _: body(s, None), sensing.observer_init(), None, n_steps)[1]
    return jax.lax.scan(body, sensing.observer_init(), keys)[1]


def test_noise_and_bias_have_the_stated_statistics():
    gain, std = 100.0, 0.5
    bias = np.linspace(-0.3, 0.3, 7)
    params = sensing.observer_params(gain_per_s=gain, noise_std_nm=std, bias_nm=bias)
    r = np.asarray(jax.jit(_static_residuals, static_argnums=2)(params, jax.random.key(0), 50_000))
    r = r[1000:]  # past the 10 ms transient
    a = gain * DT_S
    expected_std = std * np.sqrt(a / (2.0 - a))
    np.testing.assert_allclose(r.std(0), expected_std, rtol=NOISE_STD_REL)
    np.testing.assert_allclose(r.mean(0), -bias, atol=5 * expected_std * np.sqrt(2 / a / len(r)))
    # Noiseless: the key does not matter and r converges to -bias exactly.
    quiet = sensing.observer_params(gain_per_s=gain, bias_nm=bias)
    r1 = np.asarray(_static_residuals(quiet, jax.random.key(1), 2000))
    r2 = np.asarray(_static_residuals(quiet, None, 2000))
    np.testing.assert_allclose(r1, r2, atol=0)
    np.testing.assert_allclose(r1[-1], -bias, atol=1e-5)


def test_pinv_recovers_wrench(scene):
    model, q_touch, _ = scene
    d = mujoco.MjData(model)
    rng = np.random.default_rng(3)
    jacp, jacr = np.zeros((3, 7)), np.zeros((3, 7))
    for _ in range(5):
        d.qpos[:] = rng.uniform(*robot.JOINT_POS_LIMITS_RAD.T) * 0.8 + 0.2 * q_touch
        mujoco.mj_kinematics(model, d)
        mujoco.mj_comPos(model, d)
        mujoco.mj_jacSite(model, d, jacp, jacr, robot.robot_ids(model).ee_site)
        J = np.vstack([jacp, jacr])
        w = rng.normal(size=6) * [10, 10, 10, 1, 1, 1]
        w_hat = np.asarray(
            sensing.wrench_on_robot_from_torque(jnp.asarray(J), jnp.asarray(J.T @ w))
        )
        np.testing.assert_allclose(w_hat, w, atol=PINV_REL * np.abs(w).max())
        f_ee = np.asarray(sensing.f_ext_by_robot_ee(jnp.eye(3), jnp.asarray(J), J.T @ w))
        np.testing.assert_allclose(f_ee, -w, atol=1e-2)


def test_bad_observer_parameters_raise():
    with pytest.raises(sensing.SensingInputError):
        sensing.observer_params(gain_per_s=-1.0)
    with pytest.raises(sensing.SensingInputError):
        sensing.observer_params(gain_per_s=5000.0)  # K_O dt > 1 at 1 kHz
    with pytest.raises(sensing.SensingInputError):
        sensing.observer_params(noise_std_nm=-0.1)
    with pytest.raises(sensing.SensingInputError):
        sensing.observer_params(bias_nm=np.zeros(6))
    with pytest.raises(sensing.SensingInputError):
        sensing.observer_init(jnp.zeros(3))
    assert isinstance(sensing.SensingInputError("x"), ValueError)
