"""The JAX VA-UFIC controller against an independent float64 numpy reference (paper Sec. II).

The reference, `vaufic_jax.reference.numpy_controller`, never calls the JAX library: it is
written from the paper's equations and the readings the library's docstrings name (f~ = f_d -
f_ext; only the translational stiffness varies; D from K_max and the Cartesian inertia; tanks
in the paper's x_t coordinates with the Dirac ports, mapped to energy by dS = x_t dx_t; a
per-step budget; damping credited once; rho_frc on the distance along the push; re-alignment
when rho_align <= realign_rho; rho_align integrated exactly over the step). It works in the
BASE frame (K_C,t = rho R K_max,t R^T, eq. stiffness) where the library works in the ee frame
and rotates once, so agreement also checks that equivalence. Its rotations use MuJoCo C's
quaternion functions; the rotation-level tests here compare with scipy. The same reference
drives the closed-loop comparison with C MuJoCo (tests/loop/test_reference_loop.py).

Inputs are drawn in float64, rounded to float32 (the library's dtype) and the rounded values
fed to both sides; tolerances are named below.
"""

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from vaufic_jax import controller as ctl
from vaufic_jax import so3
from vaufic_jax.controller import monitor, realign, shaping, tanks, ufic
from vaufic_jax.controller.switches import EXACT
from vaufic_jax.policy import WipingPolicy
from vaufic_jax.reference.numpy_controller import alignment_metric as ref_metric
from vaufic_jax.reference.numpy_controller import as_float64_dict, blk
from vaufic_jax.reference.numpy_controller import damping_0 as ref_damping_0
from vaufic_jax.reference.numpy_controller import (
    desired_rotation_from_normal as ref_desired_rotation,
)
from vaufic_jax.reference.numpy_controller import force_pi as ref_force_pi
from vaufic_jax.reference.numpy_controller import force_tank as ref_force_tank
from vaufic_jax.reference.numpy_controller import impedance_tank as ref_impedance_tank
from vaufic_jax.reference.numpy_controller import integrate_force_error as ref_integral
from vaufic_jax.reference.numpy_controller import motion_ee as ref_motion
from vaufic_jax.reference.numpy_controller import pose_error_0 as ref_pose_error_0
from vaufic_jax.reference.numpy_controller import pose_error_ee as ref_pose_error_ee
from vaufic_jax.reference.numpy_controller import rho_align_step as ref_rho_align_step
from vaufic_jax.reference.numpy_controller import rho_frc as ref_rho_frc
from vaufic_jax.reference.numpy_controller import step as ref_step
from vaufic_jax.reference.numpy_controller import stiffness_0 as ref_stiffness_0

# --- named tolerances (float32 library vs float64 reference) -------------------------------
# Both sides see the same float32-rounded inputs (f32 below), so the difference is the float32
# rounding of the library's own operations: n roundings of size-s values differ from exact by
# at most n eps32 s / 2 (eps32 = 1.2e-7), times the operation's condition. That bound holds on
# any IEEE CPU (vector width, FMA contraction and summation order only change which value
# inside it comes out); the counts below are per quantity.
ROT_ATOL = 3e-6  # rotation entries / vectors [rad]: ~20 roundings of O(1) values: 1.2e-6
VEC_RTOL = 2e-5  # vectors of O(1) conditioning: <= ~100 roundings: 6e-6 relative
ANGLE_ATOL = 2e-5  # theta [rad]: atan2 of a float32 cross and dot product, ~20 roundings
RHO_ATOL = 2e-6  # rho_align, rho_frc, valves in [0, 1]: ~10 roundings of O(1): 6e-7
ENERGY_ATOL_J = 2e-5  # one tank step [J]: ~4 roundings of S <= 32 J (ulp 3.8e-6): 7.6e-6
TAU_RTOL = 1e-4  # tau / max(|tau|, 1): sums of O(100) products, cancellation <= ~5: 3e-5
# Along the 240-step sequence the rounding of each step adds (the law's states are not
# amplified: bounded gains, clips): 240 * 7.6e-6 J = 1.8e-3 J, 240 * 6e-7 = 1.4e-4.
SEQ_ENERGY_ATOL_J = 2e-3
SEQ_RTOL = 2e-4  # rho_align, integral, tau along the 240-step trajectory (relative to scale)


def f32(x):
    """x rounded to float32 and back: the value both sides see."""
    return np.asarray(np.asarray(x, np.float32), np.float64)


# ============================================================================================
# Reference (float64 numpy): vaufic_jax/reference/numpy_controller.py, which imports nothing
# from the library. Local here: scipy's rotations (an independent check of both SO(3)
# implementations) and a numerical ODE solution of eq. rhoDot. Equation names are the paper's.
# ============================================================================================
def ref_exp(w):
    return Rotation.from_rotvec(w).as_matrix()


def ref_log(R):
    return Rotation.from_matrix(R).as_rotvec()


def ref_rho_align_ode(rho_align, h, rho_min, dt):
    """eq. rhoDot integrated numerically, with its three cases as written."""

    def rhs(_, y):
        r = y[0]
        rate = h * min(max(r, 0.0), 1.0) + rho_min  # eq. rho
        if r >= 1.0:
            rate = min(rate, 0.0)
        elif r <= 0.0:
            rate = max(rate, 0.0)
        return [rate]

    sol = solve_ivp(rhs, (0.0, dt), [rho_align], method="Radau", rtol=1e-10, atol=1e-13)
    return float(np.clip(sol.y[0, -1], 0.0, 1.0))


def ref_lowpass(R_init, R_d, zeta):
    """eq. lowpassfilter: (R_d R_init^T)^zeta R_init, with scipy's rotation power."""
    rel = Rotation.from_matrix(R_d @ R_init.T) ** zeta
    return (rel * Rotation.from_matrix(R_init)).as_matrix()


# ============================================================================================
# Conversions and random inputs
# ============================================================================================
to_np = as_float64_dict  # a pytree dataclass as a dict of float64 arrays


def at(tree, k):
    """Element k of a stacked pytree, as numpy."""
    return jax.tree.map(lambda a: np.asarray(a)[k], tree)


def rand_rot(rng, scale=np.pi):
    w = rng.normal(size=3)
    w *= rng.uniform(0, scale) / np.linalg.norm(w)
    return ref_exp(w)


def rand_spd(rng, lo=0.5, hi=5.0):
    Q = rand_rot(rng)
    A = np.zeros((6, 6))
    A[:3, :3] = Q @ np.diag(rng.uniform(lo, hi, 3)) @ Q.T
    A[3:, 3:] = Q.T @ np.diag(rng.uniform(0.01 * lo, 0.1 * hi, 3)) @ Q
    X = 0.05 * rng.normal(size=(3, 3))
    A[:3, 3:], A[3:, :3] = X, X.T
    return A


def rand_params(rng):
    return ctl.make_params(
        K_max_ee=rng.uniform(5.0, 1500.0, 6),
        damping_ratio=rng.uniform(0.3, 1.2, 6),
        C_m=rng.uniform(0.3, 3.0),
        alpha=rng.uniform(0.1, 3.0),
        xi=rng.uniform(0.0, 0.3),
        gamma=rng.uniform(0.0, 20.0),
        K_p=rng.uniform(0.0, 1.5, 6),
        K_i=rng.uniform(0.0, 1.0, 6),
        force_axes_ee=(rng.uniform(size=6) < 0.5).astype(float),
        force_integral_limit_ns=rng.uniform(1.0, 40.0),
        delta_c=rng.uniform(0.01, 0.08),
        rho_min=rng.uniform(1e-4, 0.1),
        realign_T_s=rng.uniform(0.2, 2.0),
        realign_rho=rng.uniform(0.001, 0.2),
    )


def rand_policy(rng):
    f = np.zeros(6)
    f[2] = rng.uniform(-20, 20)
    f[:2] = rng.normal(size=2) * rng.choice([0.0, 5.0])
    return WipingPolicy(
        force_ee=jnp.asarray(f, jnp.float32),
        radius_m=jnp.asarray(rng.uniform(0, 0.1), jnp.float32),
        omega_rad_s=jnp.asarray(rng.uniform(0, 4), jnp.float32),
        drift_m_s=jnp.asarray(rng.uniform(-0.05, 0.05), jnp.float32),
    )


def make_sensed(**kw):
    kw = {k: jnp.asarray(np.asarray(v, np.float32)) for k, v in kw.items()}
    kw["vision_ok"] = kw["vision_ok"] > 0.5
    return ctl.Sensed(**kw)


def rand_sensed(rng, t, p_d, R_d, *, pos_err=0.03, rot_err=0.3):
    return make_sensed(**rand_sensed_np(rng, t, p_d, R_d, pos_err=pos_err, rot_err=rot_err))


def rand_sensed_np(rng, t, p_d, R_d, *, pos_err=0.03, rot_err=0.3):
    """Random sensed inputs as a dict of numpy arrays (see `make_sensed`)."""
    R = ref_exp(rng.normal(size=3) * rot_err / np.sqrt(3)) @ R_d
    n = ref_exp(rng.normal(size=3) * 0.3) @ R[:, 2]
    f_ext = rng.normal(size=6) * np.array([4, 4, 8, 0.5, 0.5, 0.5]) + np.array([0, 0, 12, 0, 0, 0])
    return dict(
        t_s=t,
        p_0_ee=p_d + rng.normal(size=3) * pos_err,
        R_0_ee=R,
        v_0_ee=rng.normal(size=6) * np.array([0.3, 0.3, 0.3, 1.0, 1.0, 1.0]),
        J_0_ee=rng.normal(size=(6, 7)) * 0.4,
        Lambda_0=rand_spd(rng),
        tau_bias=rng.normal(size=7) * 5,
        f_ext_ee=f_ext,
        n_s_0=n * rng.uniform(0.5, 2.0),
        l_s=rng.uniform(0, 0.1) * rng.choice([0.1, 1, 10]),
        vision_ok=float(rng.uniform() < 0.8),
    )


def rand_state(rng, params):
    P = to_np(params)
    R_i, R_t = rand_rot(rng), rand_rot(rng)
    return ctl.ControllerState(
        rho_align=jnp.asarray(
            rng.choice([rng.uniform(0, 1), rng.uniform(0, 0.01), 1.0]), jnp.float32
        ),
        force_integral_ee=jnp.asarray(rng.normal(size=6) * 5, jnp.float32).clip(
            -P["force_integral_limit_ns"], P["force_integral_limit_ns"]
        ),
        S_ti_j=jnp.asarray(
            rng.choice([rng.uniform(1, 32), rng.uniform(1, 1.3), rng.uniform(31.8, 32)]),
            jnp.float32,
        ),
        S_tf_j=jnp.asarray(rng.choice([rng.uniform(1, 2), rng.uniform(1, 1.02), 2.0]), jnp.float32),
        realign=realign.RealignState(
            R_init_0=jnp.asarray(R_i, jnp.float32),
            R_target_0=jnp.asarray(R_t, jnp.float32),
            t_start_s=jnp.asarray(rng.uniform(-2.5, 0.5), jnp.float32),
            offset_0=jnp.asarray(rng.normal(size=3) * 0.3, jnp.float32),
        ),
    )


def random_case(seed):
    """Random params, policy, state and sensed inputs near the commanded pose."""
    rng = np.random.default_rng(seed)
    params, policy = rand_params(rng), rand_policy(rng)
    state = rand_state(rng, params)
    t = rng.uniform(0.0, 3.0)
    # Sense near the pose the controller will command (so errors are cm and tenths of rad).
    rs = to_np(state.realign)
    x_d = ref_motion(to_np(policy), f32(t))
    p_d = rs["offset_0"] + rs["R_target_0"] @ x_d[:3]
    sensed = rand_sensed(rng, t, p_d, rs["R_target_0"], pos_err=rng.choice([0.005, 0.05]))
    return params, policy, state, sensed, rng.choice([0.001, 0.004])


# ============================================================================================
# Function-level comparisons
# ============================================================================================
N_RANDOM = 24


@pytest.fixture(scope="module")
def rng():
    return np.random.default_rng(20240611)


def test_so3_exp_log_vs_scipy(rng):
    exp_j, log_j = jax.jit(jax.vmap(so3.exp)), jax.jit(jax.vmap(so3.log))
    w = rng.normal(size=(64, 3))
    w *= rng.uniform(0, np.pi - 1e-3, (64, 1)) / np.linalg.norm(w, axis=1, keepdims=True)
    w = f32(w)
    R_ref = np.stack([ref_exp(x) for x in w])
    np.testing.assert_allclose(exp_j(jnp.asarray(w, jnp.float32)), R_ref, atol=ROT_ATOL)
    R32 = jnp.asarray(R_ref, jnp.float32)
    w_ref = np.stack([ref_log(r) for r in f32(R_ref)])
    np.testing.assert_allclose(log_j(R32), w_ref, atol=10 * ROT_ATOL)  # log amplifies near pi


def test_pose_error_vs_base_frame_reference(rng):
    f = jax.jit(ufic.pose_error_ee)
    for _ in range(N_RANDOM):
        p, p_d = f32(rng.normal(size=3)), f32(rng.normal(size=3))
        R, R_d = f32(rand_rot(rng)), None
        R_d = f32(rand_rot(rng, 2.5) @ R)
        got = f(*(jnp.asarray(a, jnp.float32) for a in (p, R, p_d, R_d)))
        want = ref_pose_error_ee(p, R, p_d, R_d)
        np.testing.assert_allclose(got, want, atol=10 * ROT_ATOL)


def test_damping_from_base_frame_inertia(rng):
    """D_ee from the ee-frame inertia equals the base-frame D_C rotated into the ee frame."""
    for _ in range(N_RANDOM):
        K, z = rng.uniform(0, 1500, 6), rng.uniform(0.2, 1.5, 6)
        R, Lam = rand_rot(rng), rand_spd(rng)
        K, z, R, Lam = f32(K), f32(z), f32(R), f32(Lam)
        T = blk(R)
        Lam_ee = T.T @ Lam @ T
        got = ufic.damping_ee(*(jnp.asarray(a, jnp.float32) for a in (K, z, Lam_ee)))
        want = np.diagonal(T.T @ ref_damping_0(K, z, Lam, R) @ T)
        np.testing.assert_allclose(got, want, rtol=VEC_RTOL, atol=1e-4)


def test_force_pi_and_integral(rng):
    for _ in range(N_RANDOM):
        f_d, f_ext, I = rng.normal(size=(3, 6)) * 10
        K_p, K_i = rng.uniform(0, 2, (2, 6))
        axes = (rng.uniform(size=6) < 0.5).astype(float)
        r_frc, lim, dt = rng.uniform(), rng.uniform(1, 20), 0.001
        args = [f32(a) for a in (f_d, f_ext, I, K_p, K_i, axes)]
        f_f, f_err = ufic.force_pi(*(jnp.asarray(a, jnp.float32) for a in args))
        f_f_ref, f_err_ref = ref_force_pi(*args)
        np.testing.assert_allclose(f_f, f_f_ref, rtol=VEC_RTOL, atol=1e-4)
        np.testing.assert_allclose(f_err, f_err_ref, rtol=VEC_RTOL, atol=1e-4)
        got = ufic.integrate_force_error(
            jnp.asarray(args[2], jnp.float32),
            jnp.asarray(f_err_ref, jnp.float32),
            jnp.float32(r_frc),
            jnp.float32(lim),
            dt,
        )
        want = ref_integral(args[2], f32(f_err_ref), f32(r_frc), f32(lim), dt)
        np.testing.assert_allclose(got, want, rtol=VEC_RTOL, atol=1e-5)
    # The sign reading: a too-weak push (f_ext < f_d) raises the command.
    f_f, _ = ufic.force_pi(
        jnp.array([0, 0, 15.0, 0, 0, 0]),
        jnp.array([0, 0, 10.0, 0, 0, 0]),
        jnp.zeros(6),
        jnp.full(6, 0.6),
        jnp.full(6, 0.3),
        jnp.ones(6),
    )
    assert float(f_f[2]) == pytest.approx(15.0 + 0.6 * 5.0)


def test_alignment_metric(rng):
    f = jax.jit(monitor.alignment_metric)
    for _ in range(N_RANDOM):
        f_ext, x_err = f32(rng.normal(size=6) * 10), f32(rng.normal(size=6) * 0.05)
        theta, l_s = f32(rng.uniform(0, np.pi)), f32(rng.uniform(0, 0.5))
        a, xi, g, C_m = f32(rng.uniform(0, 3, 4) + np.array([0, 0, 0, 0.1]))
        # A negative sum inside the outer |.| is reachable only with a negative weight; the
        # outer abs is still the paper's: test it with xi < 0 once in a while.
        xi = -xi if rng.uniform() < 0.2 else xi
        C, h = f(
            *(
                jnp.float32(x) if np.ndim(x) == 0 else jnp.asarray(x, jnp.float32)
                for x in (f_ext, x_err, theta, l_s, a, xi, g, C_m)
            )
        )
        C_ref, h_ref = ref_metric(f_ext, x_err, theta, l_s, a, xi, g, C_m)
        assert float(C) == pytest.approx(C_ref, rel=VEC_RTOL, abs=1e-6)
        assert float(h) == pytest.approx(h_ref, rel=VEC_RTOL, abs=1e-5)


@pytest.mark.parametrize(
    "rho,h,rho_min,dt",
    [
        (0.0, 1.0, 1e-3, 1e-3),  # leaves 0 at rho_min (case max{rho, 0})
        (1.0, 1.0, 1e-3, 1e-3),  # held at 1 (case min{rho, 0})
        (1.0, -5.0, 1e-3, 1e-3),  # leaves 1 when rho < 0
        (0.4, 0.3, 1e-3, 1e-2),
        (0.4, -1e-7, 1e-3, 1e-3),  # h ~ 0 (series branch)
        (0.5, -1e4, 1e-3, 1e-2),  # hard misalignment: settles at -rho_min / h, no overshoot
        (0.999, 1.0, 0.5, 1e-2),  # saturates at 1 inside the step
        (0.2, -300.0, 0.05, 5e-3),
    ],
)
def test_rho_align_step_vs_ode(rho, h, rho_min, dt):
    """The exact step equals both the closed form and a numerical solution of eq. rhoDot."""
    got = float(
        shaping.rho_align_step(jnp.float32(rho), jnp.float32(h), jnp.float32(rho_min), dt, EXACT)
    )
    rho, h, rho_min = f32(rho), f32(h), f32(rho_min)
    assert got == pytest.approx(ref_rho_align_step(rho, h, rho_min, dt), abs=RHO_ATOL, rel=1e-5)
    assert got == pytest.approx(ref_rho_align_ode(rho, h, rho_min, dt), abs=RHO_ATOL, rel=1e-5)


def test_rho_align_step_random(rng):
    f = jax.jit(lambda r, h, m, dt: shaping.rho_align_step(r, h, m, dt, EXACT))
    for _ in range(4 * N_RANDOM):
        r, m, dt = f32(rng.uniform()), f32(10 ** rng.uniform(-4, -1)), f32(rng.uniform(1e-4, 1e-2))
        h = f32(1.0 - 10 ** rng.uniform(-3, 4))
        got = float(f(jnp.float32(r), jnp.float32(h), jnp.float32(m), jnp.float32(dt)))
        assert got == pytest.approx(ref_rho_align_step(r, h, m, dt), abs=RHO_ATOL, rel=1e-5)


def test_rho_frc_three_cases(rng):
    f = jax.jit(lambda fd, x, dc: shaping.rho_frc(fd, x, dc, EXACT))
    delta = 0.04
    push = np.array([0, 0, 15.0, 0, 0, 0])
    # The paper's literal cases for its z-only policy: x~_z <= 0, inside (0, delta], beyond.
    for xz, want in [
        (-0.01, 1.0),
        (0.0, 1.0),
        (0.01, 0.5 * (1 + np.cos(np.pi * 0.25))),
        (delta, 0.0),
        (0.05, 0.0),
    ]:
        x = np.array([0.3, -0.2, xz, 0.1, 0.1, 0.1])
        assert float(
            f(jnp.asarray(push, jnp.float32), jnp.asarray(x, jnp.float32), jnp.float32(delta))
        ) == (pytest.approx(want, abs=RHO_ATOL))
    # No desired force: force control stays on.
    assert float(f(jnp.zeros(6), jnp.ones(6), jnp.float32(delta))) == 1.0
    cases = {"on": 0, "fade": 0, "off": 0}
    for _ in range(4 * N_RANDOM):
        f_d = f32(rng.normal(size=6) * 10)
        x = f32(rng.normal(size=6) * 0.03)
        d = f32(rng.uniform(0.01, 0.08))
        want = ref_rho_frc(f_d, x, d)
        cases["on" if want == 1 else "off" if want == 0 else "fade"] += 1
        got = float(f(jnp.asarray(f_d, jnp.float32), jnp.asarray(x, jnp.float32), jnp.float32(d)))
        assert got == pytest.approx(want, abs=1e-5)
    assert min(cases.values()) > 0, cases


def test_variable_stiffness_is_base_frame_law(rng):
    """-rho K_max,t x~ in the ee frame, rotated by R, is -K_C,t (p - p_d) with
    K_C,t = rho R K_max,t R^T (eq. stiffness); the rotational spring is R K_max,r R^T."""
    pose_err = jax.jit(ufic.pose_error_ee)
    for _ in range(N_RANDOM):
        rho, K, R = f32(rng.uniform()), f32(rng.uniform(0, 1500, 6)), f32(rand_rot(rng))
        p, p_d, R_d = (
            f32(rng.normal(size=3) * 0.1),
            f32(rng.normal(size=3) * 0.1),
            f32(rand_rot(rng, 1.0) @ R),
        )
        x_err = pose_err(*(jnp.asarray(a, jnp.float32) for a in (p, R, p_d, R_d)))
        trans = np.array([1, 1, 1, 0, 0, 0.0])
        f_ee = -(rho * trans + (1 - trans)) * K * np.asarray(x_err, np.float64)
        f_0 = blk(R) @ np.asarray(f_ee, np.float64)
        K_var, K_const = ref_stiffness_0(rho, K, R)
        want = -(K_var + K_const) @ ref_pose_error_0(p, R, p_d, R_d)
        np.testing.assert_allclose(f_0, want, rtol=1e-4, atol=1e-3)


def test_valves_and_tanks(rng):
    imp = jax.jit(lambda *a: tanks.impedance_tank(*a, EXACT))
    frc = jax.jit(lambda *a: tanks.force_tank(*a, EXACT))
    band = 0.25
    seen = {"budget_i": 0, "budget_f": 0, "clip": 0, "lam0": 0, "lam1": 0}
    for _ in range(6 * N_RANDOM):
        dt = f32(rng.choice([1e-3, 1e-2]))
        v = f32(rng.normal(size=6) * rng.choice([0.1, 1.0, 5.0]))
        f_var = f32(rng.normal(size=6) * rng.choice([1.0, 50.0, 500.0]))
        f_frc = f32(rng.normal(size=6) * rng.choice([1.0, 20.0, 200.0]))
        P_damp = f32(rng.uniform(0, 50) * rng.choice([0.0, 1.0]))
        S_i = f32(rng.choice([rng.uniform(1, 32), rng.uniform(1, 1.5), rng.uniform(31.5, 32)]))
        S_f = f32(rng.choice([rng.uniform(1, 2), rng.uniform(1, 1.05), 2.0]))
        ti_ref = ref_impedance_tank(S_i, v, f_var, P_damp, 1.0, 32.0, band, dt)
        share = f32((1 - ti_ref["beta"]) * P_damp)
        tf_ref = ref_force_tank(S_f, v, f_frc, share, 1.0, 2.0, band, dt)
        ti = imp(
            jnp.float32(S_i),
            jnp.float32(v @ f_var),
            jnp.float32(P_damp),
            jnp.float32(1),
            jnp.float32(32),
            jnp.float32(band),
            jnp.float32(dt),
        )
        tf, lam, gain = frc(
            jnp.float32(S_f),
            jnp.float32(v @ f_frc),
            jnp.float32(share),
            jnp.float32(1),
            jnp.float32(2),
            jnp.float32(band),
            jnp.float32(dt),
        )
        for got, ref in ((ti, ti_ref), (tf, tf_ref)):
            assert float(got.S_next_j) == pytest.approx(ref["S_next"], abs=ENERGY_ATOL_J)
            assert float(got.sigma) == pytest.approx(ref["sigma"], abs=RHO_ATOL, rel=1e-4)
            assert float(got.beta) == pytest.approx(ref["beta"], abs=RHO_ATOL)
            assert float(got.injected_w) == pytest.approx(ref["injected"], rel=1e-4, abs=1e-3)
            assert float(got.credit_w) == pytest.approx(ref["credit"], rel=1e-4, abs=1e-3)
        assert float(lam) == tf_ref["lam"]
        assert float(gain) == pytest.approx(tf_ref["gain"], abs=RHO_ATOL, rel=1e-4)
        seen["budget_i"] += ti_ref["capped"]
        seen["budget_f"] += tf_ref["capped"]
        seen["clip"] += (ti_ref["S_next"] == 32.0) + (tf_ref["S_next"] == 2.0)
        seen["lam0" if tf_ref["lam"] == 0 else "lam1"] += 1
    assert min(seen.values()) > 0, seen  # every branch was exercised


def test_desired_rotation_from_normal(rng):
    f = jax.jit(realign.desired_rotation_from_normal)
    for k in range(N_RANDOM + 2):
        R = f32(rand_rot(rng))
        n = f32(rng.normal(size=3) * rng.uniform(0.5, 3))
        if k >= N_RANDOM:  # the fallback: the normal parallel to r_x
            n = f32(R[:, 0] * (1 if k % 2 else -2.0))
        got = f(jnp.asarray(R, jnp.float32), jnp.asarray(n, jnp.float32))
        np.testing.assert_allclose(got, ref_desired_rotation(R, n), atol=5 * ROT_ATOL)


def test_lowpass_rotation_vs_scipy_power(rng):
    f = jax.jit(realign.lowpass_rotation)
    for _ in range(N_RANDOM):
        R_i, R_d = f32(rand_rot(rng)), None
        R_d = f32(rand_rot(rng, np.pi - 0.05) @ R_i)
        z = f32(rng.uniform())
        got = f(jnp.asarray(R_i, jnp.float32), jnp.asarray(R_d, jnp.float32), jnp.float32(z))
        np.testing.assert_allclose(got, ref_lowpass(R_i, R_d, z), atol=20 * ROT_ATOL)


# ============================================================================================
# The whole step
# ============================================================================================
def _check_step(tau, state, info, tau_r, st_r, info_r, *, tau_scale=None):
    scale = max(np.abs(tau_r).max(), 1.0) if tau_scale is None else tau_scale
    np.testing.assert_allclose(tau, tau_r, atol=TAU_RTOL * scale)
    assert float(state.rho_align) == pytest.approx(st_r["rho_align"], abs=RHO_ATOL, rel=1e-5)
    np.testing.assert_allclose(state.force_integral_ee, st_r["force_integral_ee"], atol=1e-5)
    assert float(state.S_ti_j) == pytest.approx(st_r["S_ti_j"], abs=ENERGY_ATOL_J)
    assert float(state.S_tf_j) == pytest.approx(st_r["S_tf_j"], abs=ENERGY_ATOL_J)
    rs, rs_r = to_np(state.realign), st_r["realign"]
    assert rs["t_start_s"] == pytest.approx(rs_r["t_start_s"], abs=1e-6)
    for k in ("R_init_0", "R_target_0"):
        np.testing.assert_allclose(rs[k], rs_r[k], atol=20 * ROT_ATOL)
    np.testing.assert_allclose(rs["offset_0"], rs_r["offset_0"], atol=2e-5)
    i = to_np(info)
    for k in ("rho_frc", "sigma_i", "sigma_f", "beta_i", "beta_f", "lam", "zeta", "realign_reset"):
        assert i[k] == pytest.approx(info_r[k], abs=1e-4), k
    assert i["theta_rad"] == pytest.approx(info_r["theta_rad"], abs=ANGLE_ATOL)
    assert i["C"] == pytest.approx(info_r["C"], rel=1e-4, abs=1e-5)
    np.testing.assert_allclose(i["x_err_ee"], info_r["x_err_ee"], atol=2e-5)
    np.testing.assert_allclose(i["p_0_d"], info_r["p_0_d"], atol=2e-5)
    np.testing.assert_allclose(i["R_0_d"], info_r["R_0_d"], atol=20 * ROT_ATOL)
    f_scale = max(np.abs(info_r["f_cmd_ee"]).max(), 1.0)
    np.testing.assert_allclose(i["f_cmd_ee"], info_r["f_cmd_ee"], atol=TAU_RTOL * f_scale)
    for k in ("P_var_w", "P_force_w", "P_damp_w"):
        assert i[k] == pytest.approx(info_r[k], rel=1e-4, abs=1e-3), k


OPTION_SETS = {
    "paper": dict(),
    "no_tanks": dict(use_tanks=False),
    "tactile_only_fixed_K": dict(use_vision=False, adaptive_stiffness=False),
    "tactile_monitor_no_force_shaping": dict(monitor_vision_terms=False, force_shaping=False),
    "velocity_error_damping": dict(damp_velocity_error=True),
}


@pytest.mark.parametrize("name", list(OPTION_SETS))
def test_step_vs_reference_random(name, controller_fns):
    """`controller.step` vs `ref_step` on random parameters, policies, states and inputs."""
    opts = ctl.ControllerOptions(**OPTION_SETS[name])
    ref_kw = dict(
        use_tanks=opts.use_tanks, adaptive=opts.adaptive_stiffness, use_vision=opts.use_vision,
        monitor_vision=opts.monitor_vision_terms, force_shaping=opts.force_shaping,
        damp_velocity_error=opts.damp_velocity_error,
    )  # fmt: skip
    step = controller_fns.step(opts)
    triggered = 0
    for seed in range(N_RANDOM):
        params, policy, state, sensed, dt = random_case(seed)
        tau, st, info = step(params, state, sensed, policy, jnp.float32(dt))
        tau_r, st_r, info_r = ref_step(
            to_np(params), to_np(state), to_np(sensed), to_np(policy), f32(dt), **ref_kw
        )
        triggered += info_r["realign_reset"]
        _check_step(tau, st, info, tau_r, st_r, info_r)
    assert triggered > 0 or name == "tactile_only_fixed_K"


def _sequence_inputs(seed, n, dt, p0, R0):
    """n random sensed inputs near the start pose, in regimes that visit every branch:
    tank depletion (big errors released toward the set point, no damping credit), charging
    (fast, no error), misalignment bursts (large l_s: rho_align falls and re-alignment fires)
    and vision dropouts."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        phase = (k // 40) % 3
        s = rand_sensed_np(rng, k * dt, p0, R0, pos_err=[0.1, 0.002, 0.03][phase], rot_err=0.2)
        s["v_0_ee"] = s["v_0_ee"] * [0.3, 1.5, 0.3][phase]
        if phase == 0:  # moving toward the set point: the stretched spring releases energy
            e = s["p_0_ee"] - p0
            s["v_0_ee"][:3] += -1.5 * e / np.linalg.norm(e)
            s["Lambda_0"] = s["Lambda_0"] * 0.02
        burst = 30 <= k % 80 < 55
        s["l_s"] = rng.uniform(3.0, 6.0) if burst else rng.uniform(0, 0.02)
        out.append(s)
    return make_sensed(**{k: np.stack([o[k] for o in out]) for k in out[0]})


N_SEQ = 240  # shared with test_tank_properties.py (one rollout compile per options)


def _sequence_case():
    """(dt, params, policy, p0, R0, state0, inputs) of the 240-step sequence tests."""
    dt = 0.005
    params = ctl.make_params(
        rho_min=0.05,
        realign_rho=0.08,
        realign_T_s=0.0523,
        rho_align_0=0.9,
        C_m=2.0,
        x_ti_0=2.5,
        force_axes_ee=[0, 0, 1, 0, 0, 0],
    )
    policy = WipingPolicy(
        force_ee=jnp.array([0, 0, 15.0, 0, 0, 0]),
        radius_m=jnp.float32(0.04),
        omega_rad_s=jnp.float32(2.0),
        drift_m_s=jnp.float32(-0.005),
    )
    p0, R0 = np.array([0.5, 0.1, 0.3]), f32(rand_rot(np.random.default_rng(3), 1.0))
    state0 = ctl.init(params, jnp.asarray(p0, jnp.float32), jnp.asarray(R0, jnp.float32), policy)
    return dt, params, policy, state0, _sequence_inputs(7, N_SEQ, dt, p0, R0)


def test_step_sequence_vs_reference(controller_fns):
    """240 steps of random inputs: state trajectory (rho_align, integral, tanks) and the
    re-alignment events of the JAX rollout (lax.scan) equal the reference loop's."""
    dt, params, policy, state0, seq = _sequence_case()
    taus, states, _ = controller_fns.rollout(ctl.ControllerOptions())(
        params, state0, seq, policy, jnp.full(N_SEQ, dt, jnp.float32)
    )
    P, pol = to_np(params), to_np(policy)
    st = to_np(state0)
    seq, states = jax.tree.map(np.asarray, seq), jax.tree.map(np.asarray, states)
    events_ref, regimes = [], {"budget": 0, "clip_top": 0, "lam1": 0, "fade": 0}
    for k in range(N_SEQ):
        tau_r, st, info_r = ref_step(P, st, to_np(at(seq, k)), pol, f32(dt))
        if info_r["started"]:
            events_ref.append(k)
        regimes["budget"] += info_r["capped_i"] + info_r["capped_f"]
        regimes["clip_top"] += st["S_ti_j"] == P["S_ti_max_j"]
        regimes["lam1"] += info_r["lam"] == 1.0
        regimes["fade"] += 0 < info_r["rho_frc"] < 1
        sk = at(states, k)
        assert float(sk.rho_align) == pytest.approx(st["rho_align"], abs=SEQ_RTOL), k
        np.testing.assert_allclose(
            sk.force_integral_ee, st["force_integral_ee"], atol=SEQ_RTOL * 30
        )
        assert float(sk.S_ti_j) == pytest.approx(st["S_ti_j"], abs=SEQ_ENERGY_ATOL_J), k
        assert float(sk.S_tf_j) == pytest.approx(st["S_tf_j"], abs=SEQ_ENERGY_ATOL_J), k
        np.testing.assert_allclose(taus[k], tau_r, atol=SEQ_RTOL * max(np.abs(tau_r).max(), 1.0))
    t_start = np.asarray(states.realign.t_start_s)
    events_jax = [
        k for k in range(N_SEQ) if t_start[k] != (t_start[k - 1] if k else -params.realign_T_s)
    ]
    assert events_jax == events_ref
    assert len(events_ref) >= 3, events_ref
    assert min(regimes.values()) > 0, regimes


def test_no_tanks_books_vs_reference(controller_fns):
    """Without tanks the ports apply in full and the tanks only keep the books: on the same
    240 steps the JAX levels follow the reference's energy-form books, below S_min too (the
    sequence's depletion phases inject more than the impedance tank holds)."""
    dt, params, policy, state0, seq = _sequence_case()
    opts = ctl.ControllerOptions(use_tanks=False)
    taus, states, infos = controller_fns.rollout(opts)(
        params, state0, seq, policy, jnp.full(N_SEQ, dt, jnp.float32)
    )
    P, pol, st = to_np(params), to_np(policy), to_np(state0)
    seq, states = jax.tree.map(np.asarray, seq), jax.tree.map(np.asarray, states)
    S_ti_ref = []
    for k in range(N_SEQ):
        tau_r, st, _ = ref_step(P, st, to_np(at(seq, k)), pol, f32(dt), use_tanks=False)
        S_ti_ref.append(st["S_ti_j"])
        sk = at(states, k)
        assert float(sk.S_ti_j) == pytest.approx(st["S_ti_j"], abs=SEQ_ENERGY_ATOL_J), k
        assert float(sk.S_tf_j) == pytest.approx(st["S_tf_j"], abs=SEQ_ENERGY_ATOL_J), k
        np.testing.assert_allclose(taus[k], tau_r, atol=SEQ_RTOL * max(np.abs(tau_r).max(), 1.0))
    assert np.all(np.asarray(infos.sigma_i) == 1.0) and np.all(np.asarray(infos.sigma_f) == 1.0)
    assert min(S_ti_ref) < P["S_ti_min_j"] - 1.0, min(S_ti_ref)  # the regime is visited
