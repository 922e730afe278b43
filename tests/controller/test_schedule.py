"""The gain schedule (`controller.schedule`, issue 28): a zero schedule is the fixed gains,
every schedule stays inside the tuner's box, and no schedule gets energy past the tanks."""

import math

import numpy as np

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split

import jax
import jax.numpy as jnp
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from vaufic_jax import controller as ctl
from vaufic_jax import passivity, tuning
from vaufic_jax.controller import schedule as sc
from vaufic_jax.policy import paper_policy

NAMES = tuning.DEFAULT_NAMES + tuning.FORCE_NAMES + tuning.DAMPING_NAMES
OUTPUTS = sc.outputs_for(NAMES)
N = 200
# A zero schedule multiplies every gain by exp(0) = 1 exactly and adds exactly 0 to r, so
# the two programs compute the same numbers; only XLA fusing the two programs differently
# (an FMA contracted in one and not the other) could move a value, by float32 roundings of
# the torque (|tau| <= ~1e3 N m here: ulp 6e-5) amplified over N open-loop steps through
# the controller's slow state. On the 2-core AMD EPYC it is bit for bit.
ZERO_TOL = 1e-3
# One float32 rounding of a log-space bound (|log g| <= 9.3) before exp: 1e-6 relative.
BOX_RTOL = 1e-5
# Ledger sums over N float32 steps of a 32 J tank (test_tank_properties: BALANCE_TOL_J).
BALANCE_TOL_J = 1e-3


def _schedule(kind, weights=None, tau_s=0.02, outputs=OUTPUTS):
    s = tuning.make_schedule(kind, NAMES)
    if outputs != OUTPUTS:  # a subset, with the tuner's box of each
        idx = [OUTPUTS.index(o) for o in outputs]
        s = sc.make_schedule(kind, outputs, [s.log_lo[i] for i in idx], [s.log_hi[i] for i in idx])
    return sc.make_schedule(
        kind, s.outputs, s.log_lo, s.log_hi, hidden=s.hidden, tau_s=tau_s, r_max=s.r_max,
        weights=weights,
    )  # fmt: skip


def _policy():  # strongly typed float32 leaves (one compile for every test)
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), paper_policy())


def _random_inputs(seed, n=N, dt=1e-3, jump_m=0.02):
    """A random contact-like motion: AR(1) twist, pose jumps that stretch the spring, a
    normal force around 10 N, bursts of curvature and misalignment."""
    rng = np.random.default_rng(seed)
    p0 = np.array([0.5, 0.0, 0.3])
    p, v = p0.copy(), np.zeros(6)
    ps, vs = np.empty((n, 3)), np.empty((n, 6))
    for k in range(n):
        v = 0.9 * v + 0.05 * rng.normal(size=6)
        v[:3] += 0.1 * (-10.0 * (p - p0) - v[:3])
        p = p + dt * v[:3] + rng.normal(size=3) * jump_m * (rng.uniform() < 0.03)
        ps[k], vs[k] = p, v
    burst = (np.arange(n) // 25) % 2 == 1
    R = Rotation.from_rotvec(rng.normal(size=3) * 0.3).as_matrix()
    L = np.diag(np.r_[rng.uniform(0.5, 5.0, 3), rng.uniform(0.01, 0.5, 3)])
    f = 5.0 * rng.normal(size=(n, 6)) + np.r_[0, 0, 10.0, 0, 0, 0]
    sensed = ctl.Sensed(
        t_s=jnp.asarray(np.arange(n) * dt, jnp.float32),
        p_0_ee=jnp.asarray(ps, jnp.float32),
        R_0_ee=jnp.asarray(np.broadcast_to(R, (n, 3, 3)), jnp.float32),
        v_0_ee=jnp.asarray(vs, jnp.float32),
        J_0_ee=jnp.asarray(rng.normal(size=(n, 6, 7)) * 0.4, jnp.float32),
        Lambda_0=jnp.asarray(np.broadcast_to(L, (n, 6, 6)), jnp.float32),
        tau_bias=jnp.zeros((n, 7)),
        f_ext_ee=jnp.asarray(f, jnp.float32),
        n_s_0=jnp.asarray(R[:, 2] + 0.3 * burst[:, None] * rng.normal(size=(n, 3)), jnp.float32),
        l_s=jnp.asarray(np.where(burst, rng.uniform(0, 0.2, n), 0.01), jnp.float32),
        vision_ok=jnp.ones(n, bool),
    )
    return sensed, p0, R


def _rollout(controller_fns, params, sensed, p0, R, dts, options=ctl.ControllerOptions()):
    policy = _policy()
    state0 = ctl.init(params, jnp.asarray(p0, jnp.float32), jnp.asarray(R, jnp.float32), policy)
    dts = jnp.broadcast_to(jnp.asarray(dts, jnp.float32), sensed.t_s.shape)
    return controller_fns.rollout(options)(params, state0, sensed, policy, dts), dts


@pytest.mark.slow  # two controller rollouts compiled (8 s on a busy 2-core CPU)
@pytest.mark.parametrize("kind", sc.KINDS)
def test_zero_schedule_rollout_is_the_fixed_gain_rollout(controller_fns, kind):
    """Table I with a zero-residual schedule (linear: W = 0; mlp: its output layer 0) steps
    exactly as Table I without one: the fixed-gain runs are members of the family."""
    sensed, p0, R = _random_inputs(0)
    fixed = ctl.make_params(rho_align_0=0.5)
    (tau0, s0, _), _ = _rollout(controller_fns, fixed, sensed, p0, R, 1e-3)
    sched = fixed.replace(schedule=_schedule(kind))
    (tau1, s1, _), _ = _rollout(controller_fns, sched, sensed, p0, R, 1e-3)
    np.testing.assert_allclose(np.asarray(tau1), np.asarray(tau0), rtol=0, atol=ZERO_TOL)
    for a, b in ((s1.S_ti_j, s0.S_ti_j), (s1.rho_align, s0.rho_align)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=ZERO_TOL)
    assert float(jnp.max(jnp.abs(s1.schedule.r))) == 0.0  # the residual is exactly 0
    assert s0.schedule is None


@settings(max_examples=10)
@given(
    seed=st.integers(0, 2**31 - 1),
    log_scale=st.floats(-2.0, 3.0),
    kind=st.sampled_from(sc.KINDS),
    edge=st.booleans(),
)
def test_every_schedule_keeps_the_gains_inside_the_box(seed, log_scale, kind, edge):
    """Whatever the weights (up to 1e3) and features, every scheduled gain lies inside the
    tuner's BOUNDS and within exp(+-r_max) of its fixed value; fixed gains on a box edge
    (edge) included. bounded(0) is exactly 0."""
    rng = np.random.default_rng(seed)
    s = _schedule(kind)
    w = rng.normal(size=s.weights.shape) * 10**log_scale
    s = s.replace(weights=jnp.asarray(w, jnp.float32))
    lo, hi = np.exp(s.log_lo), np.exp(s.log_hi)
    gains = np.exp(rng.uniform(s.log_lo, s.log_hi))
    if edge:
        gains = np.where(rng.uniform(size=gains.shape) < 0.5, lo, hi)
    values = {}
    for g, o in zip(gains, s.outputs, strict=True):
        field, idx = sc.OUTPUTS[o]
        v = values.get(field, np.asarray(ctl.TABLE_I[field], np.float64) * np.ones(6))
        if idx is None:
            v = g if np.ndim(ctl.TABLE_I[field]) == 0 else v * 0 + g
        else:
            v = v.copy()
            v[idx[0]] = g
        values[field] = v
    params = ctl.make_params(**values)
    phi = jnp.asarray(rng.normal(size=sc.N_FEATURES) * 3.0, jnp.float32)
    r = _bounded(s, params, phi)
    got = np.array([float(sc._fixed(sc.apply(s, params, r), o)) for o in s.outputs])
    assert np.all(got >= lo * (1 - BOX_RTOL)) and np.all(got <= hi * (1 + BOX_RTOL)), (got, lo, hi)
    ratio = got / gains
    assert np.all(np.abs(np.log(ratio)) <= s.r_max * (1 + BOX_RTOL))
    assert np.all(np.asarray(sc.bounded(s, params, jnp.zeros(len(s.outputs)))) == 0.0)


@jax.jit
def _bounded(s, params, phi):
    return sc.bounded(s, params, sc._net(s, phi))


def _accounts(params, infos, dts):
    """(cumulative energy the two ports injected, the tanks' bound: initial budget plus
    the credited damping, cumulative) [J], from the step infos (test_tank_properties)."""
    i = jax.tree.map(lambda a: np.asarray(a, np.float64), infos)
    dt = np.asarray(dts, np.float64)
    injected = np.cumsum(dt * (i.P_var_w + i.P_force_w))
    credit = dt * (
        i.beta_i * i.P_damp_w + i.lam * i.beta_f * ((1 - i.beta_i) * i.P_damp_w - i.P_force_w)
    )
    budget = float(params.S_ti_0_j - params.S_ti_min_j + params.S_tf_0_j - params.S_tf_min_j)
    return injected, budget + np.cumsum(credit)


def _excess(params, out, dts):
    led0 = passivity.init(params.S_ti_0_j, params.S_tf_0_j)
    step = lambda led, x: (passivity.update(led, x[0], x[1]), None)  # noqa: E731
    books = jax.lax.scan(step, led0, (out[2], dts))[0]
    lim = (params.S_ti_min_j, params.S_ti_max_j, params.S_tf_min_j, params.S_tf_max_j)
    final = (out[1].S_ti_j[-1], out[1].S_tf_j[-1])
    row = passivity.ledger_row(books, final, (params.S_ti_0_j, params.S_tf_0_j), lim)
    return float(row["passivity_excess_j"])


@pytest.mark.slow  # a compiled controller rollout per kind, 25 examples (14 s, busy CPU)
@given(
    seed=st.integers(0, 2**31 - 1), log_scale=st.floats(0.0, 3.0), kind=st.sampled_from(sc.KINDS)
)
def test_adversarial_schedules_get_no_energy_past_the_tanks(controller_fns, seed, log_scale, kind):
    """Random schedules of weights up to 1e3 with no rate limit to speak of (tau_s = 1 ms =
    dt: every gain jumps to its bound's target every step), the stiffness, the force gains
    and the damping driven as hard as the box allows, over a motion with spring-stretching
    jumps: the ports inject at most the tanks' initial budget plus the credited damping, at
    every step, and the ledger's excess is 0."""
    rng = np.random.default_rng(seed)
    s = _schedule(kind, tau_s=1e-3)
    w = rng.normal(size=s.weights.shape) * 10**log_scale
    params = ctl.make_params(rho_align_0=0.5, rho_min=0.05).replace(
        schedule=s.replace(weights=jnp.asarray(w, jnp.float32))
    )
    sensed, p0, R = _random_inputs(seed % 1000, dt=2e-3)
    out, dts = _rollout(controller_fns, params, sensed, p0, R, 2e-3)
    injected, bound = _accounts(params, out[2], dts)
    assert np.all(injected <= bound + BALANCE_TOL_J), (injected.max(), bound)
    assert _excess(params, out, dts) <= passivity.EXCESS_TOL_J
    assert float(jnp.max(jnp.abs(out[1].schedule.r))) > 0.5  # the schedule did act


def _pumping_inputs():
    """test_tank_properties' stiffness-variation cycle: stretch the spring 15 cm along the
    ee x axis while misaligned (l_s high), hold it while aligned, release it: 4 cycles."""
    a = 0.15
    R = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    p0, e_x = np.array([0.5, 0.0, 0.3]), R[:, 0]
    p, v, l_s, dts = [], [], [], []
    for _ in range(4):
        for _ in range(10):
            p.append(p0), v.append(np.zeros(6)), l_s.append(100.0), dts.append(0.02)
        for k in range(20):
            p.append(p0 + e_x * a * k / 20), l_s.append(100.0), dts.append(0.01)
            v.append(np.r_[e_x * a / (20 * 0.01), np.zeros(3)])
        for _ in range(10):
            p.append(p0 + e_x * a), v.append(np.zeros(6)), l_s.append(0.0), dts.append(0.5)
        for k in range(20):
            p.append(p0 + e_x * a * (1 - k / 20)), l_s.append(0.0), dts.append(0.01)
            v.append(np.r_[-e_x * a / (20 * 0.01), np.zeros(3)])
    n = len(p)
    sensed = ctl.Sensed(
        t_s=jnp.asarray(np.cumsum([0.0, *dts[:-1]]), jnp.float32),
        p_0_ee=jnp.asarray(np.array(p), jnp.float32),
        R_0_ee=jnp.asarray(np.broadcast_to(R, (n, 3, 3)), jnp.float32),
        v_0_ee=jnp.asarray(np.array(v), jnp.float32),
        J_0_ee=jnp.ones((n, 6, 7)) * 0.1,
        Lambda_0=jnp.zeros((n, 6, 6)),
        tau_bias=jnp.zeros((n, 7)),
        f_ext_ee=jnp.zeros((n, 6)),
        n_s_0=jnp.asarray(np.broadcast_to(R[:, 2], (n, 3)), jnp.float32),
        l_s=jnp.asarray(l_s, jnp.float32),
        vision_ok=jnp.ones(n, bool),
    )
    return sensed, p0, R, np.asarray(dts, np.float32)


@pytest.mark.slow  # three compiled controller rollouts (11 s, busy CPU)
def test_a_stiffness_pumping_schedule_is_stopped_by_the_impedance_tank(controller_fns):
    """A schedule that pumps K_max,x the way rho_align does (soft while the spring is
    stretched, x3 while it is released: weight +50 on rho_align) injects ~3x the energy
    of the unscheduled cycle without tanks (the 1/2 x~^T dK/dt x~ of the scheduled K_max
    included); with them, the injection stays within the tanks' budget and the ledger
    shows no excess."""
    sensed, p0, R, dts = _pumping_inputs()
    base = ctl.make_params(rho_align_0=1.0, rho_min=0.1, realign_rho=0.0)
    s = _schedule("linear", outputs=("K_max_x",), tau_s=0.01)
    w = np.zeros(s.weights.shape, np.float32)
    w[sc.FEATURES.index("rho_align")] = 50.0  # K_max,x x3 once aligned, x1 .. x3 in between
    sched = base.replace(schedule=s.replace(weights=jnp.asarray(w)))
    unguarded = ctl.ControllerOptions(use_tanks=False)
    injected = {}
    for name, params in (("fixed", base), ("scheduled", sched)):
        out, d = _rollout(controller_fns, params, sensed, p0, R, dts, unguarded)
        injected[name] = _accounts(params, out[2], d)[0][-1]
    assert injected["scheduled"] > 2.0 * injected["fixed"] > 60.0, injected
    out, d = _rollout(controller_fns, sched, sensed, p0, R, dts)
    inj, bound = _accounts(sched, out[2], d)
    assert np.all(inj <= bound + BALANCE_TOL_J) and bound[-1] == pytest.approx(24.5, abs=1e-4)
    assert _excess(sched, out, d) <= passivity.EXCESS_TOL_J
    out_u, d = _rollout(controller_fns, sched, sensed, p0, R, dts, unguarded)
    assert _excess(sched, out_u, d) > 40.0  # without the tanks the books show the excess


def test_schedule_json_round_trip_and_errors():
    s = _schedule("mlp")
    s = s.replace(weights=jnp.arange(s.weights.size, dtype=jnp.float32) * 1e-3)
    back = sc.from_json(sc.to_json(s))
    assert back.outputs == s.outputs and back.kind == "mlp"
    np.testing.assert_array_equal(np.asarray(back.weights), np.asarray(s.weights))
    with pytest.raises(sc.ScheduleError, match="outputs"):
        sc.make_schedule("linear", ("K_max_rx",), (0.0,), (1.0,))
    with pytest.raises(sc.ScheduleError, match="kind"):
        sc.make_schedule("rbf", ("C_m",), (0.0,), (1.0,))
    assert "K_max_rx" not in sc.OUTPUTS  # the rotational stiffness (K_const) is never scheduled
    assert math.isclose(s.r_max, math.log(3.0))
