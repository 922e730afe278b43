"""The contact models: the smooth pad-surface contact against physics and its numpy twin,
the table of models, and the MuJoCo pad it is calibrated to (docs/contact.md).

The law's checks run in float64 (`enable_x64`), where the model is exact up to rounding of
a few dozen operations (~1e-14 relative), so the MJX-vs-numpy tolerance of 1e-9 leaves room
for the different evaluation orders without depending on the CPU's float32 rounding.
"""

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split

import dataclasses
import json
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from vaufic_jax.scenes import sampler, surfaces

from vaufic_jax import contact, controller, experiment, robot, rollout
from vaufic_jax.contact import smooth
from vaufic_jax.policy import WipingPolicy, paper_policy
from vaufic_jax.reference import numpy_contact, numpy_controller
from vaufic_jax.reference.loop import reference_rollout

P = smooth.SmoothContactParams()
C_NP = dataclasses.asdict(P)
R_DOWN = np.asarray(robot.R_0_EE_DOWN, float)  # ee z into the surface
LAW_RTOL = 1e-9  # float64, two implementations of the same closed form
MUJOCO_PAD_COMPRESSION_M = 0.63e-3  # measured below (test_static_compression_matches_...)


def _flat(h=0.02):
    return surfaces.flat(h)


def _wrench(params, surface, p, R, v):
    with jax.enable_x64(True):
        f = lambda s, p, R, v: smooth.contact_wrench(params, s, p, R, v)  # noqa: E731
        s64 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), surface)
        args = (jnp.asarray(p, jnp.float64), jnp.asarray(R, jnp.float64), jnp.asarray(v, float))
        return np.asarray(jax.jit(f)(s64, *args))


def _on_flat(depth_m, h=0.02, R=R_DOWN, v=np.zeros(6)):
    """Wrench on the robot with the ee point depth_m below a flat surface at height h."""
    p = np.array([0.55, 0.0, h - depth_m])
    return _wrench(P, _flat(h), p, R, v)


def test_table_and_config_validation():
    assert set(contact.CONTACT_MODELS) == {"mujoco", "mujoco_analytic", "smooth"}
    with pytest.raises(contact.ContactConfigError, match="mujoco"):
        contact.contact_model("rigid")
    with pytest.raises(rollout.LoopConfigError, match="contact must be one of"):
        rollout.LoopConfig(contact="rigid").validate()
    with pytest.raises(rollout.LoopConfigError, match="vision must be one of"):
        rollout.LoopConfig(vision="camera").validate()
    for bad in (
        dict(stiffness_n_m=-1.0),
        dict(activation_width_m=0.0),
        dict(friction_mu=float("nan")),
        dict(n_points=3),
        dict(n_points=7.0),
    ):
        with pytest.raises(rollout.LoopConfigError):
            rollout.LoopConfig(smooth_contact=P.__class__(**bad)).validate()


@pytest.mark.slow
def test_static_load_balances_and_compression_is_calibrated():
    """Aligned pad on a flat surface: the normal force is the sum of the points' springs,
    no lateral force, no moment; 15 N compresses it by k^-1 15 N within the activation."""
    lo, hi = 0.0, 3e-3
    for _ in range(60):  # bisection for the depth carrying 15 N
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _on_flat(mid)[2] < 15.0 else (lo, mid)
    w = _on_flat(lo)
    np.testing.assert_allclose(w[2], 15.0, rtol=1e-6)
    np.testing.assert_allclose(w[[0, 1, 3, 4, 5]], 0.0, atol=1e-9)
    # softplus: d = delta + w log(1 + exp(-delta / w)), so delta = 15 / k up to 5e-3 relative
    np.testing.assert_allclose(lo, 15.0 / P.stiffness_n_m, rtol=5e-3)
    assert abs(lo / MUJOCO_PAD_COMPRESSION_M - 1.0) < 0.2


@pytest.mark.parametrize("axis", [0, 1])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_tilt_gives_a_restoring_moment(axis, sign):
    """Tilting the pressed pad about an ee axis loads the ring points on the side that went
    down: the moment on the robot turns it back (opposes the tilt)."""
    a = sign * np.radians(2.0)
    u = R_DOWN[:, axis]  # the tilt axis in the base frame
    K = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    R = (np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K) @ R_DOWN
    m = _on_flat(0.6e-3, R=R)[3:]
    assert sign * (m @ u) < -0.01  # N m: opposes the rotation by a about u


def test_friction_opposes_slip_and_saturates_at_coulomb():
    for v_xy in ([0.05, 0.0], [-0.02, 0.03], [0.0, -0.2]):
        v = np.array([*v_xy, 0.0, 0.0, 0.0, 0.0])
        w = _on_flat(0.6e-3, v=v)
        f_t, f_n = w[:2], w[2]
        assert f_t @ v[:2] < 0
        np.testing.assert_allclose(f_t / np.linalg.norm(f_t), -v[:2] / np.linalg.norm(v[:2]))
        speed = np.linalg.norm(v_xy)
        coulomb = P.friction_mu * f_n * speed / np.sqrt(speed**2 + P.slip_reg_m_s**2)
        np.testing.assert_allclose(np.linalg.norm(f_t), coulomb, rtol=1e-9)
        assert np.linalg.norm(f_t) <= P.friction_mu * f_n


def test_never_pulls_and_damps_compression():
    """Hunt-Crossley: pressing in (v_z < 0 for ee z down... base z velocity < 0) adds force,
    pulling out fast drives the normal force to ~0, never below."""
    rest = _on_flat(0.6e-3)[2]
    pressing = _on_flat(0.6e-3, v=np.array([0, 0, -0.02, 0, 0, 0.0]))[2]
    leaving = _on_flat(0.6e-3, v=np.array([0, 0, 1.0, 0, 0, 0.0]))[2]
    # beta scaled by the damping cap at this penetration (d = rest / k on every point): 6e-5.
    b = rest * P.hc_damping_s_m / P.max_damping_n_s_m
    with jax.enable_x64(True):
        beta = P.hc_damping_s_m * float(smooth.damping_cap(jnp.asarray(b)))
    np.testing.assert_allclose(pressing, rest * (1 + beta * 0.02), rtol=1e-6)
    assert 0.0 <= leaving < 1e-6 * rest


def _along(surface, path_p, R, v):
    with jax.enable_x64(True):
        s64 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), surface)
        R64, v64 = jnp.asarray(R, jnp.float64), jnp.asarray(v, jnp.float64)
        f = jax.jit(jax.vmap(lambda p: smooth.contact_wrench(P, s64, p, R64, v64)))
        jf = jax.jit(jax.vmap(jax.jacfwd(lambda p: smooth.contact_wrench(P, s64, p, R64, v64))))
        pp = jnp.asarray(path_p, jnp.float64)
        return np.asarray(f(pp)), np.asarray(jf(pp))


def test_wrench_is_continuous_across_grid_edges_and_the_activation():
    """Slide the pressed pad over the paper surface across many cells of the old height-field
    grid (8.1 mm, where MuJoCo's contact set jumps), and push it through the activation: the
    wrench changes by no more than its autodiff derivative predicts between samples 20 um
    apart (a jump would exceed it by orders of magnitude)."""
    s = surfaces.paper_surface()
    y = np.linspace(-0.03, 0.05, 4001)  # 20 um steps across ~10 grid rows and diagonals
    x = 0.55 + 0.3 * (y + 0.03) * 0.1
    z = np.asarray(
        [
            float(surfaces.height_0(s, jnp.array([a, b, 0.0])))
            for a, b in zip(x[::400], y[::400], strict=True)
        ]
    )
    z = np.interp(y, y[::400], z) - 0.4e-3
    path = np.stack([x, y, z], -1)
    w, dw_dp = _along(s, path, R_DOWN, np.zeros(6))
    step = np.diff(path, axis=0)
    predicted = np.einsum("nij,nj->ni", 0.5 * (dw_dp[1:] + dw_dp[:-1]), step)
    scale = np.abs(w).max(0) + 1e-3
    assert np.max(np.abs(np.diff(w, axis=0) - predicted) / scale) < 1e-4
    # Through the activation: depth from -1 mm (clear) to +1 mm.
    depth = np.linspace(-1e-3, 1e-3, 2001)
    path = np.stack([np.full_like(depth, 0.55), np.zeros_like(depth), 0.02 - depth], -1)
    w, dw_dp = _along(_flat(), path, R_DOWN, np.zeros(6))
    assert np.all(np.diff(w[:, 2]) > 0)  # monotone: deeper is harder
    assert w[0, 2] < 1e-3 and w[-1, 2] > 20.0
    predicted = np.einsum("nij,nj->ni", 0.5 * (dw_dp[1:] + dw_dp[:-1]), np.diff(path, axis=0))
    assert np.max(np.abs(np.diff(w[:, 2]) - predicted[:, 2])) < 1e-4 * w[-1, 2]


def test_closed_load_unload_cycle_creates_no_energy():
    """Press the pad in while sliding and tilting, then retrace to the start: the work the
    surface does on the robot over the closed cycle is <= 0 (elastic part conservative,
    damping and friction dissipate). Trapezoid rule on 20 000 samples, float64."""
    s = surfaces.paper_surface()
    n = 20_000
    t = np.linspace(0.0, 2.0, n)  # s
    phase = np.sin(np.pi * t / 2.0) ** 2  # 0 -> 1 -> 0: load and unload
    p0 = np.array([0.55, -0.01, float(surfaces.height_0(s, jnp.array([0.55, -0.01, 0.0])))])
    p = p0 + np.stack([0.004 * phase, 0.01 * np.sin(np.pi * t), 1e-3 - 2.2e-3 * phase], -1)
    ang = np.radians(3.0) * np.sin(np.pi * t)  # tilt about base x, out and back
    dp = np.gradient(p, t, axis=0)
    dang = np.gradient(ang, t)
    with jax.enable_x64(True):
        s64 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), s)

        def w_at(p, a, v):
            c, si = jnp.cos(a), jnp.sin(a)
            Rx = jnp.array([[1.0, 0, 0], [0, c, -si], [0, si, c]])
            return smooth.contact_wrench(P, s64, p, Rx @ jnp.asarray(R_DOWN), v)

        v6 = np.concatenate([dp, np.stack([dang, 0 * t, 0 * t], -1)], -1)
        w = np.asarray(jax.jit(jax.vmap(w_at))(jnp.asarray(p), jnp.asarray(ang), jnp.asarray(v6)))
    power = np.sum(w * v6, axis=1)  # W, surface on robot
    work = np.trapezoid(power, t)
    loaded = np.abs(w[:, 2]).max()
    assert loaded > 20.0  # the cycle did load the pad
    assert work <= 1e-6  # J: none created (float64 trapezoid error ~1e-9 J here)
    # Without damping and friction the cycle is conservative: the work is ~0.
    elastic = dataclasses.replace(P, hc_damping_s_m=0.0, friction_mu=0.0)
    with jax.enable_x64(True):
        w_el = np.asarray(
            jax.jit(
                jax.vmap(
                    lambda p, a, v: smooth.contact_wrench(
                        elastic,
                        s64,
                        p,
                        jnp.array(
                            [[1.0, 0, 0], [0, jnp.cos(a), -jnp.sin(a)], [0, jnp.sin(a), jnp.cos(a)]]
                        )
                        @ jnp.asarray(R_DOWN),
                        v,
                    )
                )
            )(jnp.asarray(p), jnp.asarray(ang), jnp.asarray(v6))
        )
    work_el = np.trapezoid(np.sum(w_el * v6, axis=1), t)
    assert abs(work_el) < 1e-3 * np.trapezoid(np.abs(np.sum(w_el * v6, axis=1)), t)


def _one_surface_per_kind(seed):
    out = []
    for i, kind in enumerate(sampler.KINDS):
        out += surfaces.unstack(
            sampler.sample_surfaces(jax.random.PRNGKey(seed + i), 1, kinds=(kind,))
        )
    return out


def test_jax_and_numpy_models_agree_on_random_states():
    """The MJX-side law against the numpy reference on a sampled surface of every kind,
    random poses near the surface and random twists (float64)."""
    rng = np.random.default_rng(0)
    for s in _one_surface_per_kind(3):
        S = numpy_controller.as_float64_dict(s)
        for _ in range(3):
            xy = np.array([0.55, 0.0]) + rng.uniform([-0.08, -0.15], [0.08, 0.15])
            h, _, _ = numpy_contact.surface_height_derivatives(S, xy[:1] - 0.55, xy[1:])
            p = np.array([*xy, h[0] - rng.uniform(-1e-3, 2e-3)])
            axis = rng.normal(size=3)
            axis *= np.radians(rng.uniform(0, 15)) / np.linalg.norm(axis)
            K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
            a = np.linalg.norm(axis)
            Kn = K / a
            R = (np.eye(3) + np.sin(a) * Kn + (1 - np.cos(a)) * Kn @ Kn) @ R_DOWN
            v = np.concatenate([rng.normal(0, 0.05, 3), rng.normal(0, 0.5, 3)])
            w_np = numpy_contact.contact_wrench_on_robot_0(C_NP, S, p, R, v)
            w_jx = _wrench(P, s, p, R, v)
            np.testing.assert_allclose(
                w_jx, w_np, rtol=LAW_RTOL, atol=LAW_RTOL * (1 + np.abs(w_np).max())
            )


def test_numpy_surface_matches_the_library_surface():
    """Height, gradient and Hessian by hand (numpy) against autodiff of scenes.surfaces."""
    x = np.linspace(-0.12, 0.12, 7)
    y = np.linspace(-0.24, 0.24, 9)
    X, Y = (a.ravel() for a in np.meshgrid(x, y))
    for s in _one_surface_per_kind(5):
        h_np, g_np, H_np = numpy_contact.surface_height_derivatives(
            numpy_controller.as_float64_dict(s), X, Y
        )
        with jax.enable_x64(True):
            s64 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), s)
            pts = jnp.stack([jnp.asarray(X) + 0.55, jnp.asarray(Y), 0 * jnp.asarray(X)], -1)
            h, g = jax.vmap(lambda p: surfaces.height_and_gradient_0(s64, p))(pts)
            H = jax.vmap(lambda a, b: surfaces.hessian(s64, a, b))(jnp.asarray(X), jnp.asarray(Y))
        np.testing.assert_allclose(np.asarray(h), h_np, rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(g), g_np, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(np.asarray(H), H_np, rtol=1e-9, atol=1e-8)


def _settled_compression(contact_name):
    surf = _flat(0.02)
    m = experiment.model_for(surf)
    scene = experiment.make_scene(m, surf, experiment.StartPose(tilt_deg=0.0, clearance_m=0.005))
    still = WipingPolicy(
        force_ee=jnp.array([0, 0, 15.0, 0, 0, 0]),
        radius_m=jnp.asarray(0.0),
        omega_rad_s=jnp.asarray(0.0),
        drift_m_s=jnp.asarray(0.0),
    )
    out = reference_rollout(
        controller.make_params(), surf, np.asarray(scene.q0), still, model=m, duration_s=4.0,
        contact=contact_name,
    )  # fmt: skip
    late = slice(-50, None)  # the last 0.5 s
    return np.mean((out["surface_height_m"] - out["p_0_ee"][:, 2])[late]), np.mean(
        out["f_true_ee"][late, 2]
    )


@pytest.mark.slow
def test_static_compression_matches_the_mujoco_pad_in_the_closed_loop():
    """The calibration, measured: the robot pushes 15 N onto a flat surface with each
    contact model (C reference loop); the settled compressions agree within 20 %."""
    comp_mj, f_mj = _settled_compression("mujoco")
    comp_sm, f_sm = _settled_compression("smooth")
    comp_an, f_an = _settled_compression("mujoco_analytic")
    np.testing.assert_allclose([f_mj, f_sm, f_an], 15.0, atol=0.1)
    assert abs(comp_mj / MUJOCO_PAD_COMPRESSION_M - 1) < 0.1  # the constant above is current
    assert abs(comp_sm / comp_mj - 1.0) < 0.2
    # The same pad on one contact per sphere is softer than on the height field's 2-7
    # coincident ones (measured: 1.88 against 0.63 mm; contact.mujoco_analytic's docstring).
    assert 2.5 < comp_an / comp_mj < 3.5


def test_joint_stops_push_back_beyond_the_range_and_match_numpy():
    """The smooth model's joint stops: ~0 inside the range, a restoring spring beyond it,
    a damper that only opposes motion there; JAX vs numpy on random states (float64)."""
    q_range = np.asarray(robot.load_model().jnt_range[:7], float)
    rng = np.random.default_rng(1)
    with jax.enable_x64(True):
        f = jax.jit(lambda q, qd: smooth.joint_stop_torque(P, q, qd, jnp.asarray(q_range)))
        mid = q_range.mean(1)
        inside = np.asarray(f(jnp.asarray(mid), jnp.ones(7)))
        assert np.abs(inside).max() < 1e-6  # N m: ~0.3 rad from the limits
        beyond = np.asarray(f(jnp.asarray(q_range[:, 1] + 0.05), jnp.zeros(7)))
        w = P.joint_stop_width_rad  # spring k w softplus(excess / w) ~ k excess beyond 3 w
        spring = P.joint_stop_stiffness_nm_rad * w * np.logaddexp(0.0, 0.05 / w)
        np.testing.assert_allclose(beyond, -spring, rtol=1e-9)
        assert abs(spring / (P.joint_stop_stiffness_nm_rad * 0.05) - 1) < 2e-3
        moving_out = np.asarray(f(jnp.asarray(q_range[:, 1] + 0.05), jnp.ones(7)))
        assert np.all(moving_out < beyond)
        for _ in range(20):
            q = rng.uniform(q_range[:, 0] - 0.1, q_range[:, 1] + 0.1)
            qd = rng.normal(0, 1, 7)
            got = np.asarray(f(jnp.asarray(q), jnp.asarray(qd)))
            want = numpy_contact.joint_stop_torque(C_NP, q, qd, q_range)
            np.testing.assert_allclose(got, want, rtol=LAW_RTOL, atol=1e-12)


@pytest.mark.slow
def test_gradients_are_finite_on_every_surface_kind():
    """The tuner's kind of gradient (smooth law, smooth contact, d loss / d log K_max) on one
    sampled scene of each kind, 2 s: through the fall, the impact and the pressing, with
    vision re-alignment running. Finite everywhere (MJX's solver gave NaN here: contact.smooth)."""
    scenes = [experiment.make_scene(experiment.model_for(s), s) for s in _one_surface_per_kind(100)]
    batch = jax.tree.map(lambda *a: jnp.stack(a), *scenes)
    m = rollout.put_model(robot.load_model())
    opts = controller.ControllerOptions(smoothing=controller.Smoothing(enabled=True))
    cfg = rollout.LoopConfig(duration_s=2.0, vision="oracle", options=opts, checkpoint=True)
    params = controller.make_params()

    def loss(log_k, scene):
        p = params.replace(K_max_ee=params.K_max_ee * jnp.exp(log_k))
        tr = rollout.rollout(p, scene, paper_policy(), jax.random.PRNGKey(0), model=m, config=cfg)
        f = jnp.mean((tr.f_ext_ee[:, 2] - tr.rho_frc * tr.f_d_ee[:, 2]) ** 2)
        return f + 1e4 * jnp.mean(jnp.sum((tr.p_0_ee - tr.p_0_d) ** 2, -1))

    value, grad = jax.jit(jax.vmap(jax.value_and_grad(loss), in_axes=(None, 0)))(
        jnp.zeros(6), batch
    )
    assert np.all(np.isfinite(np.asarray(value)))
    assert np.all(np.isfinite(np.asarray(grad))), np.asarray(grad)
    assert np.all(np.abs(np.asarray(grad)).max(axis=1) > 0)  # the gains do act


def test_damping_cap_is_smooth_bounded_and_inactive_at_the_static_load():
    """s(b) b rises monotonically to 1 (the capped damping over c_max), s ~ 1 where the
    damping is well below the cap, s b ~ 1 above it; gradients finite at 0 and far above."""
    with jax.enable_x64(True):
        b = jnp.logspace(-3, 3, 601)
        sb = np.asarray(smooth.damping_cap(b) * b)
        grad = jax.vmap(jax.grad(smooth.damping_cap))(jnp.asarray([0.0, 1.0, 1e6]))
    eps = np.finfo(np.float64).eps  # s(b) b rounds to 1 +- eps far above the cap
    assert np.all(np.diff(sb) > -4 * eps) and np.all(np.diff(sb[b < 2]) > 0)
    assert sb.max() <= 1.0 + 4 * eps
    assert np.all(np.abs(sb[b <= 0.42] / np.asarray(b[b <= 0.42]) - 1) < 1e-3)
    assert np.all(sb[b >= 2.0] > 0.999)
    assert np.all(np.isfinite(np.asarray(grad)))
    # At the static 15 N load each point's damping is k_i d beta = 43 N s/m of c_max / N.
    d = 15.0 / P.stiffness_n_m
    b_static = P.stiffness_n_m * d * P.hc_damping_s_m / P.max_damping_n_s_m
    assert 1 - float(smooth.damping_cap(b_static)) < 1e-4


# The smallest Cartesian mass of the arm at the pad (docs/contact.md: the start pose), kg.
M_MIN_KG = 0.74


def test_a_deep_press_settles_under_the_loops_explicit_euler():
    """A 0.74 kg pad pushed 6 mm deep (144 N) into a flat surface, integrated as the loop
    does (semi-implicit Euler, dt = 1 ms, the contact force explicit). Uncapped, the
    Hunt-Crossley damping k d beta = 2880 N s/m gives c dt / m = 3.9 > 2: each step
    overshoots, the normal force flips between 0 and hundreds of N, and the pad never
    settles. With the cap it settles at the static balance (float64)."""
    dt, push = 1e-3, 144.0
    s = _flat(0.02)
    with jax.enable_x64(True):
        s64 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), s)
        R = jnp.asarray(R_DOWN)

        def step(c, _):
            z, vz = c
            w = smooth.contact_wrench(
                P, s64, jnp.stack([0.55, 0.0, z]), R, jnp.zeros(6).at[2].set(vz)
            )
            vz = vz + dt * (w[2] - push) / M_MIN_KG
            return (z + dt * vz, vz), w[2]

        z0 = jnp.asarray(0.02 - 0.0059)
        (_, vz), f_z = jax.lax.scan(step, (z0, jnp.asarray(0.0)), None, length=300)
    f_z = np.asarray(f_z)
    assert np.all(np.isfinite(f_z)) and abs(float(vz)) < 1e-4
    np.testing.assert_allclose(f_z[-50:], push, rtol=1e-4)
    assert f_z.max() < 1.05 * push  # no overshoot: the damping is at most m / dt


def test_jax_and_numpy_models_agree_deep_in_a_steps_wall():
    """The law where the damping cap acts and |grad delta| > 1: pad points 2-8 mm inside a
    3 cm step's face, moving into it (float64)."""
    s = surfaces.step(0.03, 0.0, np.pi / 2, 0.0025)  # high side y < 0
    S = numpy_controller.as_float64_dict(s)
    rng = np.random.default_rng(1)
    for _ in range(8):
        xy = np.array([0.55 + rng.uniform(-0.05, 0.05), rng.uniform(-0.004, 0.004)])
        h, _, _ = numpy_contact.surface_height_derivatives(S, xy[:1] - 0.55, xy[1:])
        p = np.array([*xy, h[0] - rng.uniform(2e-3, 8e-3)])
        into = np.array([0.0, -0.1, 0.0])  # towards the high side, m/s
        v = np.concatenate([rng.normal(0, 0.1, 3) + into, rng.normal(0, 0.5, 3)])
        w_np = numpy_contact.contact_wrench_on_robot_0(C_NP, S, p, R_DOWN, v)
        w_jx = _wrench(P, s, p, R_DOWN, v)
        np.testing.assert_allclose(
            w_jx, w_np, rtol=LAW_RTOL, atol=LAW_RTOL * (1 + np.abs(w_np).max())
        )


CHATTER = pathlib.Path(__file__).resolve().parents[2] / "experiments/studies/chatter/chatter.py"


@pytest.mark.slow
def test_chatter_cli_rejects_bad_vary_gains_and_omega(tmp_path):
    for bad in (["--vary", "damping_ratio@7=3"], ["--vary", "nope=1"], ["--gains", "nofile"]):
        cmd = [sys.executable, str(CHATTER), "--out", str(tmp_path), *bad]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert proc.returncode != 0 and "NAME" in proc.stderr, proc.stderr[-2000:]
    cmd = [sys.executable, str(CHATTER), "--out", str(tmp_path), "--omega", "0"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "--omega must be > 0" in proc.stderr, proc.stderr[-2000:]


def test_chatter_speed_sorts_candidates_of_several_runs_by_sliding_speed(tmp_path):
    """experiments/studies/chatter/chatter_speed.py: the candidates of two runs in one
    table, slowest first, labelled with their circle's rate; a run without chatter.json is
    an error."""

    def row(v, e):
        keys = ("off_surface_fraction", "motion_mae_x_mm", "motion_mae_y_mm")
        return {"slide_speed_mm_s": v, "true_total_rms_n": e, "true_fast_rms_n": e} | {
            k: 1.0 for k in keys
        }

    for run, omega, cands in (("a", 2.0, {"table1": (40.0, 3.0), "slow": (20.0, 1.0)}),
                              ("b", 1.0, {"table1": (30.0, 2.0)})):  # fmt: skip
        (tmp_path / run).mkdir()
        doc = {"omega_rad_s": omega, "candidates": {
            n: {"mean": row(*v), "per_env": [{**row(*v), "failed": False}]}
            for n, v in cands.items()}}  # fmt: skip
        (tmp_path / run / "chatter.json").write_text(json.dumps(doc))
    script = CHATTER.parent / "chatter_speed.py"
    out = tmp_path / "out"
    cmd = [sys.executable, str(script), "--out", str(out), str(tmp_path / "a"), str(tmp_path / "b")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    labels = [ln.split(" | ")[0][2:] for ln in (out / "speed.md").read_text().splitlines()
              if ln.startswith("| ") and "rad/s |" in ln]  # fmt: skip
    assert labels == ["slow, 2 rad/s", "table1, 1 rad/s", "table1, 2 rad/s"]
    assert (out / "speed.png").stat().st_size > 0
    cmd = [sys.executable, str(script), "--out", str(out), str(tmp_path)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "no chatter.json" in proc.stderr


def test_pad_contact_probe_model_swaps_the_surface_geom_cone_and_friction():
    """experiments/studies/chatter/pad_contact.py: the plane lies at the flat surface's
    height, the cone and the pads' sliding friction are set, and the scene's model is left
    as it was."""
    sys.path.insert(0, str(CHATTER.parent))
    try:
        import pad_contact
    finally:
        sys.path.remove(str(CHATTER.parent))
    s = surfaces.flat(0.02)
    m = pad_contact.probe_model(s, "plane", "elliptic", 0.3)
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "surface")
    assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE
    h = float(surfaces.height_0(s, jnp.array([pad_contact.SURFACE_X_M, 0.0])))
    assert m.geom_pos[g, 2] == pytest.approx(h) and h == pytest.approx(0.02, abs=1e-6)
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    np.testing.assert_array_equal(m.pair_friction[:, :2], 0.3)
    base = pad_contact.probe_model(s, "hfield", "pyramidal", 0.5)
    assert base.geom_type[g] == mujoco.mjtGeom.mjGEOM_HFIELD
    assert base.opt.cone == robot.load_model().opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    np.testing.assert_array_equal(base.pair_friction, robot.load_model().pair_friction)


@pytest.mark.slow
def test_pad_contact_cli_writes_a_row_per_setting(tmp_path):
    """experiments/studies/chatter/pad_contact.py end to end (2 s, C loop): Table I under
    the four contact settings and one more friction, a row each in the json and the
    markdown."""
    script = CHATTER.parent / "pad_contact.py"
    cmd = [sys.executable, str(script), "--out", str(tmp_path), "--duration", "2",
           "--friction", "1.0"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = json.loads((tmp_path / "pad_contact.json").read_text())["rows"]
    settings = [(r["geom"], r["cone"], r["friction"]) for r in rows]
    assert settings[:4] == [("hfield", "pyramidal", 0.5), ("hfield", "elliptic", 0.5),
                            ("plane", "pyramidal", 0.5), ("plane", "elliptic", 0.5)]  # fmt: skip
    assert len(rows) == 8 and all(r["gains"] == "table1" for r in rows)
    md = (tmp_path / "pad_contact.md").read_text()
    assert sum(ln.startswith("| table1 |") for ln in md.splitlines()) == 8


@pytest.mark.slow
def test_chatter_cli_splits_each_candidates_force_error(tmp_path):
    """experiments/studies/chatter/chatter.py on one curvature: Table I and its damped
    variant, each env's bands and the files; the bands' squares add up to the total's
    (nearly orthogonal)."""
    cmd = [sys.executable, str(CHATTER), "--out", str(tmp_path), "--n", "1", "--duration",
           "1.5", "--contact", "smooth", "--vary", "damping_ratio@01=5"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads((tmp_path / "chatter.json").read_text())
    assert list(doc["candidates"]) == ["table1", "table1+damping_ratio@01=5"]
    for c in doc["candidates"].values():
        (row,) = c["per_env"]
        assert not row["failed"]
        total, slow, fast = (row[f"true_{b}_rms_n"] for b in ("total", "slow", "fast"))
        assert 0 < slow <= total and fast > 0
        assert abs(slow**2 + fast**2 - total**2) < 0.2 * total**2
        assert 0 < row["slide_speed_mm_s"] < 200  # the circle's 80 mm/s, lagging or not
    for name in ("chatter.md", "chatter.png"):
        assert (tmp_path / name).stat().st_size > 0
