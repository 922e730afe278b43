"""controller.step's smooth-mode gradients against central finite differences (float64),
and parameter validation (Table I accepted, bad values rejected with a clear error)."""

import numpy as np

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split

import jax
import jax.numpy as jnp
import pytest
from scipy.spatial.transform import Rotation

from vaufic_jax import controller as ctl
from vaufic_jax.controller import realign
from vaufic_jax.controller.switches import Smoothing
from vaufic_jax.policy import paper_policy

SMOOTH = Smoothing(enabled=True)
FD_EPS = 1e-5  # central-difference step, relative to max(|parameter|, 0.1)
FD_RTOL = 1e-5  # float64 autodiff vs central differences, relative to |FD| (truncation)
FD_ATOL = 1e-8  # plus absolute: float64 rounding of O(30) outputs over a 2e-6 step


def _exp(w):
    return Rotation.from_rotvec(np.asarray(w, np.float64)).as_matrix()


# ============================================================================================
# Smooth-mode gradients of controller.step vs central finite differences (float64)
# ============================================================================================
GRAD_NAMES = ("K_max_ee", "C_m", "alpha", "xi", "gamma", "K_p", "K_i", "delta_c")


def _fd_case(at_identity: bool):
    """A step in the interior of every smooth switch: rho_align 0.5, rho_frc fading (the tool
    1 cm past its desired position along the push), tanks mid-range with no budget cap,
    |xdot^T f_f| >> the lambda switch width, vision on. at_identity: zero pose error."""
    f64 = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
    params = jax.tree.map(f64, ctl.make_params(force_axes_ee=np.ones(6), rho_min=0.01))
    policy = jax.tree.map(f64, paper_policy())
    R = _exp([0.2, -0.4, 0.3])
    p = np.array([0.4, 0.1, 0.35])
    state = ctl.ControllerState(
        rho_align=f64(0.5),
        force_integral_ee=f64([1.0, -2.0, 3.0, 0.5, -0.2, 0.1]),
        S_ti_j=f64(10.0),
        S_tf_j=f64(1.6),
        realign=realign.RealignState(
            R_init_0=f64(R), R_target_0=f64(R), t_start_s=f64(-5.0), offset_0=f64(p)
        ),
    )
    if at_identity:
        p_s, R_s = p, R
    else:  # 1 cm past the desired position along ee z (the push), plus lateral error, rotated
        p_s, R_s = p + R @ [0.004, -0.003, 0.01], _exp([0.05, 0.02, -0.03]) @ R
    sensed = ctl.Sensed(
        t_s=f64(0.0),
        p_0_ee=f64(p_s),
        R_0_ee=f64(R_s),
        v_0_ee=f64([0.05, -0.04, 0.1, 0.2, -0.1, 0.3]),
        J_0_ee=f64(np.random.default_rng(0).normal(size=(6, 7))),
        Lambda_0=f64(np.diag([3, 3, 3, 0.1, 0.1, 0.1])),
        tau_bias=f64(np.arange(7.0)),
        f_ext_ee=f64([1.0, -2.0, 12.0, 0.1, 0.2, -0.1]),
        n_s_0=f64(_exp([0.1, 0.1, 0.0]) @ R[:, 2]),
        l_s=f64(0.02),
        vision_ok=jnp.asarray(True),
    )
    return params, state, sensed, policy


def _fd_out(theta, params, state, sensed, policy):
    """tau and the next state of one smooth step, as one vector, at parameters theta."""
    opts = ctl.ControllerOptions(smoothing=SMOOTH)
    tau, nxt, _ = ctl.step(params.replace(**theta), state, sensed, policy, dt=1e-3, options=opts)
    return jnp.concatenate(
        [tau, nxt.rho_align[None], nxt.force_integral_ee, nxt.S_ti_j[None], nxt.S_tf_j[None]]
    )


_fd_f = jax.jit(_fd_out)
_fd_jac = jax.jit(jax.jacrev(_fd_out))  # reverse mode: the rows are jax.grad of each output


@pytest.mark.parametrize("at_identity", [False, True], ids=["generic", "zero_pose_error"])
def test_smooth_step_gradients_match_finite_differences(at_identity):
    with jax.enable_x64(True):
        params, state, sensed, policy = _fd_case(at_identity)
        theta0 = {n: getattr(params, n) for n in GRAD_NAMES}
        rest = (params, state, sensed, policy)
        jac = _fd_jac(theta0, *rest)
        y0 = np.asarray(_fd_f(theta0, *rest))
        assert y0.dtype == np.float64
        for name in GRAD_NAMES:
            J = np.asarray(jac[name]).reshape(len(y0), -1)
            assert np.all(np.isfinite(J)), name
            base = np.asarray(theta0[name]).reshape(-1)
            shape = np.shape(theta0[name])
            for i in range(base.size):
                eps = FD_EPS * max(abs(base[i]), 0.1)
                plus, minus = base.copy(), base.copy()
                plus[i] += eps
                minus[i] -= eps
                fp = _fd_f({**theta0, name: jnp.asarray(plus.reshape(shape))}, *rest)
                fm = _fd_f({**theta0, name: jnp.asarray(minus.reshape(shape))}, *rest)
                fd = (np.asarray(fp) - np.asarray(fm)) / (2 * eps)
                err = np.linalg.norm(J[:, i] - fd)
                assert err <= FD_RTOL * np.linalg.norm(fd) + FD_ATOL, (
                    name,
                    i,
                    err,
                    np.linalg.norm(fd),
                )
                if not at_identity:  # every parameter moves the output here
                    assert np.linalg.norm(fd) > 100 * FD_ATOL, (name, i)


# ============================================================================================
# Parameter validation (before any jit)
# ============================================================================================
BAD_PARAMS = {
    "negative_K_max": dict(K_max_ee=[1000.0, -1.0, 10.0, 200.0, 200.0, 200.0]),
    "non_diagonal_6x6": dict(K_max_ee=np.diag([1000.0] * 6) + np.eye(6, k=1)),
    "non_square_matrix": dict(K_p=np.ones((6, 5))),
    "C_m_zero": dict(C_m=0.0),
    "C_m_negative": dict(C_m=-0.9),
    "impedance_tank_limits": dict(S_ti_min_j=32.0, S_ti_max_j=32.0),
    "force_tank_limits": dict(S_tf_min_j=3.0, S_tf_max_j=2.0, x_tf_0=2.0),
    "rho_min_zero": dict(rho_min=0.0),
    "rho_min_negative": dict(rho_min=-1e-3),
    "S_ti_0_above": dict(x_ti_0=9.0),  # 40.5 J > 32 J
    "S_ti_0_below": dict(x_ti_0=1.0),  # 0.5 J < 1 J
    "S_tf_0_below": dict(x_tf_0=1.0),
    "nan_scalar": dict(alpha=float("nan")),
    "nan_vector": dict(K_i=[0.3, 0.3, float("nan"), 0.3, 0.3, 0.3]),
    "inf": dict(delta_c=float("inf")),
    "vector_wrong_length": dict(K_max_ee=[1000.0] * 5),
    "scalar_given_vector": dict(C_m=[0.9, 0.9]),
    "unknown_name": dict(K_max=[1000.0] * 6),
}


@pytest.mark.parametrize("kw", list(BAD_PARAMS.values()), ids=list(BAD_PARAMS))
def test_make_params_rejects(kw):
    with pytest.raises(ctl.InvalidParameterError) as e:
        ctl.make_params(**kw)
    assert isinstance(e.value, ValueError)
    assert any(k in str(e.value) for k in kw), str(e.value)  # names the offending parameter


def test_make_params_accepts_table_i_and_diagonal_matrices():
    p = ctl.make_params()
    np.testing.assert_array_equal(p.K_max_ee, [1000, 1000, 10, 200, 200, 200])
    q = ctl.make_params(K_max_ee=np.diag([1000.0, 1000, 10, 200, 200, 200]), K_p=0.6)
    np.testing.assert_array_equal(q.K_max_ee, p.K_max_ee)
    np.testing.assert_array_equal(q.K_p, p.K_p)
    assert float(p.S_ti_0_j) == 24.5 and float(p.S_tf_0_j) == 2.0
