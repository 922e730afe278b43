"""The energy tanks' invariants (paper Sec. II-D), property-based (hypothesis): the tank
limits, the tanks' energy balance (passivity), the unguarded controller's energy injection
against the guarded one's bound, and the passivity ledger's books."""

import numpy as np

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split

import jax
import jax.numpy as jnp
import pytest
from hypothesis import example, given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from vaufic_jax import controller as ctl
from vaufic_jax import passivity
from vaufic_jax.controller.switches import EXACT, Smoothing
from vaufic_jax.policy import WipingPolicy, paper_policy

SMOOTH = Smoothing(enabled=True)
N_SEQ = 240  # rollout length shared with test_controller_reference.py (one compile)

# --- named tolerances ---------------------------------------------------------------------
# One float32 tank update S + dt (credit - sigma P): the product's rounding (eps32 times a draw
# of at most S - S_min < 31 J: 1.9e-6 J) and the sum's (ulp(32 J) / 2 = 1.9e-6 J), so a tank
# ends at most ~4e-6 J below its lower limit, on any CPU (an FMA only drops a rounding).
TANK_TOL_J = 1e-5
# The same level, computed once for the record and once for the ledger: XLA may fuse the
# two copies differently (FMA), so they may differ by one float32 ulp at <= 32 J.
LEVEL_ULP_J = float(np.spacing(np.float32(32.0)))
# A guarded port's injection vs its bound over the 240 steps of the hand-made trajectories
# below: 240 S roundings (240 * 1.9e-6 J) plus the info signals' powers recomputed outside the
# tank (a 6-term dot, 6 eps32 |v| |f| dt <= 6 * 6e-8 * 0.75 m/s * 150 N * 10 ms = 4e-7 J a
# step): <= 6e-4 J. The random trajectories of the energy-balance test reach 45 J a step,
# where the same count gives ~4e-3 J: that identity is checked in float64 instead
# (BALANCE64_TOL_J: 240 * 45 J * eps64 * ~10 roundings = 2.4e-11 J).
BALANCE_TOL_J = 1e-3
TANK64_TOL_J = 1e-10
BALANCE64_TOL_J = 1e-9


def _exp(w):
    return Rotation.from_rotvec(np.asarray(w, np.float64)).as_matrix()


# ============================================================================================
# Random trajectories for the tank properties
# ============================================================================================
def _rand_spd(rng, scale):
    Q = _exp(rng.normal(size=3))
    L = np.zeros((6, 6))
    L[:3, :3] = Q @ np.diag(rng.uniform(0.5, 5.0, 3)) @ Q.T
    L[3:, 3:] = Q @ np.diag(rng.uniform(0.005, 0.5, 3)) @ Q.T
    return L * scale


def _rodrigues(w):
    t = np.linalg.norm(w)
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if t < 1e-9:
        return np.eye(3) + K
    return np.eye(3) + np.sin(t) / t * K + (1 - np.cos(t)) / t**2 * (K @ K)


def random_trajectory(
    seed, *, dt, v_scale, jump_m, pull, lam_scale, f_scale, l_s_burst, n=N_SEQ, dtype=np.float32
):
    """A plausible random motion: AR(1) twist integrated into the pose, with pose jumps
    (disturbances that stretch the spring) and a pull back toward the start at rate `pull`
    [1/s] (the spring releasing its energy: the impedance tank pays), misalignment bursts
    (stiffness changes through rho_align), contact forces, vision dropouts. Returns stacked
    `Sensed` inputs."""
    rng = np.random.default_rng(seed)
    p0 = np.array([0.5, 0.0, 0.3])
    noise = 0.44 * v_scale * rng.normal(size=(n, 6)) * [1, 1, 1, 2, 2, 2]
    jumps = rng.normal(size=(n, 3)) * jump_m * (rng.uniform(size=(n, 1)) < 0.03)
    R = _rodrigues(rng.normal(size=3) * 0.5)
    p, v = p0.copy(), np.zeros(6)
    ps, Rs, vs = np.empty((n, 3)), np.empty((n, 3, 3)), np.empty((n, 6))
    for k in range(n):
        v = 0.9 * v + noise[k]
        v[:3] += 0.1 * (-pull * (p - p0) - v[:3])  # first-order lag toward -pull (p - p0)
        p = p + dt * v[:3] + jumps[k]
        R = _rodrigues(dt * v[3:]) @ R
        ps[k], Rs[k], vs[k] = p, R, v
    burst = (np.arange(n) // 30) % 2 == 1
    n_s = Rs[:, :, 2] + 0.2 * rng.normal(size=(n, 3))
    Lam = _rand_spd(rng, lam_scale)[None] * rng.uniform(0.5, 1.5, (n, 1, 1))
    arrays = dict(
        t_s=np.arange(n) * dt,
        p_0_ee=ps,
        R_0_ee=Rs,
        v_0_ee=vs,
        J_0_ee=rng.normal(size=(n, 6, 7)) * 0.4,
        Lambda_0=Lam,
        tau_bias=rng.normal(size=(n, 7)),
        f_ext_ee=f_scale * (rng.normal(size=(n, 6)) + np.array([0, 0, 3, 0, 0, 0])),
        n_s_0=n_s,
        l_s=rng.uniform(0, 1, n) * np.where(burst, l_s_burst, 0.01),
    )
    arrays = {k: jnp.asarray(np.asarray(a, dtype)) for k, a in arrays.items()}
    sensed = ctl.Sensed(vision_ok=jnp.asarray(rng.uniform(size=n) < 0.7), **arrays)
    return sensed, p0, np.eye(3)


trajectory_args = dict(
    seed=st.integers(0, 2**31 - 1),
    log_dt=st.floats(-3.5, -2.0),  # dt in [0.3 ms, 10 ms]
    log_v=st.floats(-3.0, 0.7),  # twist scale 1 mm/s ... 5 m/s
    log_jump=st.floats(-4.0, -0.5),  # pose jumps 0.1 mm ... 30 cm
    pull=st.floats(0.0, 20.0),  # pull back toward the start [1/s]
    log_lam=st.floats(-4.0, 1.0),  # Cartesian inertia scale (damping credit)
    f_scale=st.floats(0.0, 20.0),
    l_s_burst=st.floats(0.0, 5.0),
    u_ti=st.floats(0.0, 1.0),  # initial tank energies, as fractions of their ranges
    u_tf=st.floats(0.0, 1.0),
    log_K=st.floats(1.0, 3.5),  # translational stiffness 10 ... 3000 N/m
)
# Always tried first: the regimes where the limits bind (hypothesis' random draws reach them
# only now and then): a stiff spring stretched by jumps and released toward the set point
# drains both tanks to their lower limits (the per-step budget binds); a large inertia
# (damping credit) fills them to their upper limits.
_ARG_NAMES = tuple(trajectory_args)
DRAIN = dict(zip(_ARG_NAMES, (1, -2.0, 0.0, -0.7, 20.0, -4.0, 15.0, 0.0, 0.3, 0.5, 3.5)))
FILL = dict(zip(_ARG_NAMES, (2, -2.0, 0.3, -4.0, 0.0, 1.0, 1.0, 2.0, 0.95, 0.9, 2.0)))


def _run_trajectory(controller_fns, options, dtype=np.float32, **kw):
    S_ti_0 = 1.001 + kw["u_ti"] * 30.998  # inside the limits after float32 rounding of x_t(0)
    S_tf_0 = 1.001 + kw["u_tf"] * 0.998
    K = 10 ** kw["log_K"]
    params = ctl.make_params(
        x_ti_0=np.sqrt(2 * S_ti_0),
        x_tf_0=np.sqrt(2 * S_tf_0),
        K_max_ee=[K, K, 10.0, 200.0, 200.0, 200.0],
        rho_align_0=0.5,
        force_axes_ee=[0, 0, 1, 0, 0, 0],
        rho_min=0.05,
    )
    dt = 10 ** kw["log_dt"]
    sensed, p0, R0 = random_trajectory(
        kw["seed"],
        dt=dt,
        v_scale=10 ** kw["log_v"],
        jump_m=10 ** kw["log_jump"],
        pull=kw["pull"],
        lam_scale=10 ** kw["log_lam"],
        f_scale=kw["f_scale"],
        l_s_burst=kw["l_s_burst"],
        dtype=dtype,
    )
    # Through numpy: paper_policy()'s scalars are weakly typed, and a weak-typed pytree would
    # compile the rollout a second time (the reference test passes strongly typed float32).
    policy = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), paper_policy())
    state0 = ctl.init(params, jnp.asarray(p0, dtype), jnp.asarray(R0, dtype), policy)
    out = controller_fns.rollout(options)(
        params, state0, sensed, policy, jnp.full(N_SEQ, dt, dtype)
    )
    return params, state0, dtype(dt), jax.tree.map(np.asarray, out)


@pytest.mark.parametrize("smooth", [False, True], ids=["exact", "smooth"])
@given(**trajectory_args)
@example(**DRAIN)
@example(**FILL)
def test_tank_energies_within_limits(controller_fns, smooth, **kw):
    opts = ctl.ControllerOptions(smoothing=SMOOTH if smooth else EXACT)
    params, _, _, (_, states, infos) = _run_trajectory(controller_fns, opts, **kw)
    for S, lo, hi in (
        (states.S_ti_j, params.S_ti_min_j, params.S_ti_max_j),
        (states.S_tf_j, params.S_tf_min_j, params.S_tf_max_j),
    ):
        assert np.all(np.isfinite(S))
        assert S.min() >= float(lo) - TANK_TOL_J, (S.min(), float(lo))
        assert S.max() <= float(hi), (S.max(), float(hi))
    assert np.all(np.isfinite(infos.f_cmd_ee))


def _energy_accounts(dt, infos):
    """Per-step energies [J] of the exact law, from the info signals alone:
    paid_i = sigma_i xdot^T f_var,req (= P_var_w), paid_f = sigma_f (1 - lambda) P_f,
    credit_i = beta_i xdot^T D xdot, credit_f = lambda beta_f ((1 - beta_i) xdot^T D xdot - P_f)
    (when lambda = 1 the force loop is applied in full, so P_f = P_force_w)."""
    lam, P_f = infos.lam.astype(np.float64), infos.P_force_w.astype(np.float64)
    P_damp, b_i, b_f = (infos.P_damp_w.astype(np.float64), infos.beta_i, infos.beta_f)
    return dict(
        injected=dt * (infos.P_var_w.astype(np.float64) + P_f),
        paid_i=dt * infos.P_var_w.astype(np.float64),
        paid_f=dt * (1.0 - lam) * P_f,
        credit_i=dt * b_i * P_damp,
        credit_f=dt * lam * b_f * ((1.0 - b_i) * P_damp - P_f),
    )


@pytest.mark.parametrize("vel_err", [False, True], ids=["paper", "velocity_error_damping"])
@given(**trajectory_args)
@example(**DRAIN)
@example(**FILL)
def test_tanks_energy_balance_and_passivity(controller_fns, vel_err, **kw):
    """The discrete energy balance of the two tanks, step by step and in total, and the
    passivity bound it implies for the guarded ports (variable spring + force loop):
        S_t[k+1] = min(S_t[k] + (credit - paid)[k], S_t,max)              (each tank, each k)
        S_t(K) - S_t(0) = sum(credit - paid) - (energy clipped at the upper limit)
        sum injected <= (S_ti(0) - S_ti,min) + (S_tf(0) - S_tf,min) + sum credited.
    With damp_velocity_error the port also carries D xdot_d: the same identities."""
    opts = ctl.ControllerOptions(damp_velocity_error=vel_err)
    with jax.enable_x64(True):  # the identity, in float64 (see BALANCE_TOL_J)
        params, state0, dt, (_, states, infos) = _run_trajectory(
            controller_fns, opts, np.float64, **kw
        )
        assert states.S_ti_j.dtype == np.float64
    acc = _energy_accounts(float(dt), infos)
    totals = {}
    for tank in ("i", "f"):
        S = np.concatenate(
            [
                [float(getattr(state0, f"S_t{tank}_j"))],
                getattr(states, f"S_t{tank}_j").astype(np.float64),
            ]
        )
        S_max = float(getattr(params, f"S_t{tank}_max_j"))
        delta = acc[f"credit_{tank}"] - acc[f"paid_{tank}"]
        unclipped = S[:-1] + delta
        np.testing.assert_allclose(S[1:], np.minimum(unclipped, S_max), atol=TANK64_TOL_J)
        clipped = np.maximum(unclipped - S_max, 0.0).sum()
        assert S[-1] - S[0] == pytest.approx(delta.sum() - clipped, abs=BALANCE64_TOL_J)
        totals[tank] = S[0] - float(getattr(params, f"S_t{tank}_min_j"))
    credited = (acc["credit_i"] + acc["credit_f"]).sum()
    injected = np.cumsum(acc["injected"])  # the bound holds at every k, not only at the end
    credited_k = np.cumsum(acc["credit_i"] + acc["credit_f"])
    assert np.all(injected <= totals["i"] + totals["f"] + credited_k + BALANCE64_TOL_J), (
        injected.max(),
        totals,
        credited,
    )


# ============================================================================================
# The unguarded controller injects energy; the guarded one stays within its bound
# ============================================================================================
GUARDED, UNGUARDED = ctl.ControllerOptions(), ctl.ControllerOptions(use_tanks=False)
TANKS_CAPACITY_J = (32.0 - 1.0) + (2.0 - 1.0)  # Table I: (S_max - S_min) of both tanks


def _inputs(p, R, v, l_s, t, n_s, Lambda_0):
    n = len(t)
    return ctl.Sensed(
        t_s=jnp.asarray(t, jnp.float32),
        p_0_ee=jnp.asarray(p, jnp.float32),
        R_0_ee=jnp.asarray(np.broadcast_to(R, (n, 3, 3)), jnp.float32),
        v_0_ee=jnp.asarray(v, jnp.float32),
        J_0_ee=jnp.ones((n, 6, 7)) * 0.1,
        Lambda_0=jnp.asarray(np.broadcast_to(Lambda_0, (n, 6, 6)), jnp.float32),
        tau_bias=jnp.zeros((n, 7)),
        f_ext_ee=jnp.zeros((n, 6)),
        n_s_0=jnp.asarray(np.broadcast_to(n_s, (n, 3)), jnp.float32),
        l_s=jnp.asarray(l_s, jnp.float32),
        vision_ok=jnp.ones(n, bool),
    )


def _injected_and_bound(params, state0, dt, out):
    infos = jax.tree.map(np.asarray, out[2])
    acc = _energy_accounts(dt, infos)
    bound = (
        float(params.S_ti_0_j - params.S_ti_min_j)
        + float(params.S_tf_0_j - params.S_tf_min_j)
        + (acc["credit_i"] + acc["credit_f"]).sum()
    )
    return np.cumsum(acc["injected"]), bound, infos


def _books(params, out, dts) -> passivity.PassivityLedger:
    """The passivity ledger of a controller rollout, folded over its step infos."""
    led0 = passivity.init(params.S_ti_0_j, params.S_tf_0_j)
    step = lambda led, x: (passivity.update(led, x[0], x[1]), None)  # noqa: E731
    return jax.lax.scan(step, led0, (out[2], jnp.broadcast_to(dts, out[0].shape[:1])))[0]


def _check_books_close(params, out, books, tol_j):
    """S_T = S_0 + stored - released - discarded for both tanks; lowest / highest levels are
    the trajectory's."""
    states = out[1]
    for S0, S, acc in (
        (params.S_ti_0_j, states.S_ti_j, books.impedance),
        (params.S_tf_0_j, states.S_tf_j, books.force),
    ):
        closing = float(S0) + float(acc.stored_j) - float(acc.released_j) - float(acc.discarded_j)
        assert float(S[-1]) == pytest.approx(closing, abs=tol_j)
        assert float(acc.min_j) == pytest.approx(min(float(S0), float(np.min(S))), abs=LEVEL_ULP_J)
        assert float(acc.max_j) == pytest.approx(max(float(S0), float(np.max(S))), abs=LEVEL_ULP_J)


def test_stiffness_variation_cycle_injects_energy_without_tanks(controller_fns):
    """Stretch the spring while rho_align is ~0 (misalignment), let rho_align rise to 1 while
    it is stretched, release it stiff: each cycle injects ~(1 - rho_low) K a^2 / 2 = 11 J (the
    1/2 x~^T dK/dt x~ term of Case II). Unguarded, 4 cycles inject more than both tanks can
    ever hold; guarded, the injection stays within the tanks' initial budget."""
    a, K = 0.15, 1000.0
    params = ctl.make_params(rho_align_0=1.0, rho_min=0.1, realign_rho=0.0)
    policy = WipingPolicy(
        force_ee=jnp.zeros(6),
        radius_m=jnp.float32(0),
        omega_rad_s=jnp.float32(0),
        drift_m_s=jnp.float32(0),
    )
    R = _exp([0.3, -0.2, 0.5])
    p0 = np.array([0.5, 0.0, 0.3])
    e_x = R[:, 0]  # stretch along the ee x axis (K_max,x = 1000 N/m)
    drop, stretch, rise, release = 10, 20, 10, 20  # steps; 60 per cycle, 4 cycles = N_SEQ
    dt_s, dt_rise = 0.01, 0.5
    p, v, l_s, dts = [], [], [], []
    for _ in range(4):
        for _ in range(drop):  # at the set point; misaligned: rho_align -> ~0
            p.append(p0), v.append(np.zeros(6)), l_s.append(100.0), dts.append(0.02)
        for k in range(stretch):  # pull out to a, still misaligned (soft spring)
            p.append(p0 + e_x * a * k / stretch), l_s.append(100.0), dts.append(dt_s)
            v.append(np.r_[e_x * a / (stretch * dt_s), np.zeros(3)])
        for _ in range(rise):  # held at a, aligned: rho_align rises to 1 (no motion, no work)
            p.append(p0 + e_x * a), v.append(np.zeros(6)), l_s.append(0.0), dts.append(dt_rise)
        for k in range(release):  # released back to the set point with the stiff spring
            p.append(p0 + e_x * a * (1 - k / release)), l_s.append(0.0), dts.append(dt_s)
            v.append(np.r_[-e_x * a / (release * dt_s), np.zeros(3)])
    t = np.cumsum([0.0, *dts[:-1]])
    sensed = _inputs(np.array(p), R, np.array(v), np.array(l_s), t, R[:, 2], np.zeros((6, 6)))
    state0 = ctl.init(params, jnp.asarray(p0, jnp.float32), jnp.asarray(R, jnp.float32), policy)
    dts = jnp.asarray(dts, jnp.float32)
    results = {}
    for name, opts in (("unguarded", UNGUARDED), ("guarded", GUARDED)):
        out = controller_fns.rollout(opts)(params, state0, sensed, policy, dts)
        injected_k, bound, infos = _injected_and_bound(
            params, state0, np.asarray(dts, np.float64), out
        )
        results[name] = (injected_k, bound, infos)
    injected_k, bound, infos = results["unguarded"]
    rho = infos.rho_align
    assert rho[drop + stretch - 1] < 1e-3 and rho[drop + stretch + rise] == 1.0  # the cycle
    per_cycle = np.diff(np.r_[0.0, injected_k[59::60]])
    expected = 0.5 * K * a**2  # 11.25 J
    np.testing.assert_allclose(per_cycle, expected, rtol=0.1)  # the same energy every cycle
    injected_g, bound_g, _ = results["guarded"]
    assert injected_k[-1] > TANKS_CAPACITY_J and injected_k[-1] > 1.5 * bound_g, (
        injected_k[-1],
        bound_g,
    )
    assert injected_g.max() <= bound_g + BALANCE_TOL_J, (injected_g.max(), bound_g)
    assert bound_g == pytest.approx(24.5, abs=1e-4)  # S_ti(0) - 1 J + S_tf(0) - 1 J: no credit
    # The passivity ledger: guarded, the books close and nothing exceeds the tanks; unguarded,
    # the impedance tank's books fall below S_min by what the spring injected beyond its
    # 23.5 J (S_ti(0) - S_min, no damping credited here), computed from the ports' powers.
    for name, opts in (("unguarded", UNGUARDED), ("guarded", GUARDED)):
        out = controller_fns.rollout(opts)(params, state0, sensed, policy, dts)
        books = _books(params, out, dts)
        _check_books_close(params, out, books, BALANCE_TOL_J)
        lim = (params.S_ti_min_j, params.S_ti_max_j, params.S_tf_min_j, params.S_tf_max_j)
        S0 = (params.S_ti_0_j, params.S_tf_0_j)
        row = passivity.ledger_row(books, (out[1].S_ti_j[-1], out[1].S_tf_j[-1]), S0, lim)
        excess = float(row["passivity_excess_j"])
        if name == "guarded":
            assert excess <= passivity.EXCESS_TOL_J, excess
        else:
            want = results["unguarded"][0].max() - float(params.S_ti_0_j - params.S_ti_min_j)
            assert want > 20.0 and excess == pytest.approx(want, abs=BALANCE_TOL_J), (excess, want)


def test_contact_loss_force_loop_injects_energy_without_tanks(controller_fns):
    """The force loop pushing into free space while the robot moves along the push (xdot
    aligned with f_f, rho_frc = 1 since it keeps up with its desired position): P = 15 N *
    0.5 m/s for 6 s = 45 J unguarded; guarded, the force tank's 1 J (S_tf(0) - S_tf,min)."""
    speed, n, dt = 0.5, N_SEQ, 0.025
    params = ctl.make_params(rho_align_0=1.0)
    policy = WipingPolicy(
        force_ee=jnp.array([0, 15.0, 0, 0, 0, 0]),
        radius_m=jnp.float32(0),
        omega_rad_s=jnp.float32(0),
        drift_m_s=jnp.float32(speed),
    )
    R = _exp([0.1, 0.7, -0.3])
    p0 = np.array([0.5, 0.0, 0.3])
    t = np.arange(n) * dt
    p = p0 + np.outer(speed * t, R[:, 1])  # exactly on the desired path
    v = np.tile(np.r_[speed * R[:, 1], np.zeros(3)], (n, 1))
    sensed = _inputs(p, R, v, np.zeros(n), t, R[:, 2], np.zeros((6, 6)))
    state0 = ctl.init(params, jnp.asarray(p0, jnp.float32), jnp.asarray(R, jnp.float32), policy)
    dts = jnp.full(n, dt, jnp.float32)
    out_u = controller_fns.rollout(UNGUARDED)(params, state0, sensed, policy, dts)
    inj_u, _, info_u = _injected_and_bound(params, state0, dt, out_u)
    assert np.all(info_u.rho_frc > 0.999) and np.all(info_u.P_force_w > 0)
    assert inj_u[-1] == pytest.approx(15.0 * speed * n * dt, rel=1e-3)
    out_g = controller_fns.rollout(GUARDED)(params, state0, sensed, policy, dts)
    inj_g, bound_g, info_g = _injected_and_bound(params, state0, dt, out_g)
    assert inj_u[-1] > TANKS_CAPACITY_J and inj_u[-1] > 1.5 * bound_g
    assert inj_g.max() <= bound_g + BALANCE_TOL_J
    # The force port alone: within the force tank's 1 J (nothing credited: no damping, the
    # force loop never absorbs), after which its valve is shut.
    force_j = np.cumsum(dt * info_g.P_force_w.astype(np.float64))
    assert force_j.max() <= 1.0 + BALANCE_TOL_J and force_j[-1] > 0.9
    assert info_g.sigma_f[-1] < 1e-3 and float(info_g.S_tf_j[-1]) >= 1.0 - TANK_TOL_J
