"""Invariants of the VA-UFIC controller (paper Sec. II): property-based (hypothesis) checks of
rho_align's range, the tank limits and the tanks' energy balance (passivity), the unguarded
controller's energy injection, the re-alignment rotations; JAX transforms of every public
function, smooth-mode gradients vs finite differences, and parameter validation.
"""

import zlib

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
from vaufic_jax import passivity, so3
from vaufic_jax.controller import monitor, realign, shaping, switches, tanks, ufic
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
# Orthonormality, endpoints, geodesic distances of float32 rotations: products of <= ~5
# rotations, each entry ~3 roundings per product of O(1) values: 15 * 6e-8 = 1e-6 (any CPU).
ROT_ATOL = 1e-5
FD_EPS = 1e-5  # central-difference step, relative to max(|parameter|, 0.1)
FD_RTOL = 1e-5  # float64 autodiff vs central differences, relative to |FD| (truncation)
FD_ATOL = 1e-8  # plus absolute: float64 rounding of O(30) outputs over a 2e-6 step
# vmap vs the loop of jitted calls: two XLA programs, whose float32 rounding differs by the
# CPU's FMA contraction, vector width and summation order. The batching logic is checked in
# float64: a public function here is <= ~100 operations (controller.step ~2000) with O(1)
# condition on the generators' ranges, so the two programs agree to ~100 eps64 = 2e-14
# relative (2000 eps64 = 4e-13 for step); a switch (heaviside, trigger, branch) could flip
# only for an input within that distance of its threshold, which the fixed draws are not.
TRANSFORM_RTOL = 1e-12
STEP_VMAP_RTOL = 1e-10


def rotvec_strategy(max_angle=np.pi - 0.05):
    """Rotation vectors with angles in [0, max_angle]."""
    unit = st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 1e-3)
    return st.builds(
        lambda u, a: np.asarray(u) / np.linalg.norm(u) * a, unit, st.floats(0, max_angle)
    )


def _exp(w):
    return Rotation.from_rotvec(np.asarray(w, np.float64)).as_matrix()


def _angle(R):
    return np.linalg.norm(Rotation.from_matrix(np.asarray(R, np.float64)).as_rotvec())


# ============================================================================================
# rho_align stays in [0, 1]
# ============================================================================================
_rho_step = {
    sm: jax.jit(lambda r, h, m, dt, sm=sm: shaping.rho_align_step(r, h, m, dt, sm))
    for sm in (EXACT, SMOOTH)
}


@given(
    rho=st.floats(0.0, 1.0, width=32),
    h=st.one_of(
        st.floats(float(np.finfo(np.float32).min), 1.0, width=32),
        st.sampled_from(
            [float(np.finfo(np.float32).min), -1e30, -1e10, -1.0, -1e-30, 0.0, 1e-30, 1.0]
        ),
    ),
    rho_min=st.floats(1e-8, 1.0),  # rounded to float32 below
    dt=st.floats(1e-7, 0.01),
    smooth=st.booleans(),
)
def test_rho_align_in_unit_interval(rho, h, rho_min, dt, smooth):
    f = _rho_step[SMOOTH if smooth else EXACT]
    r = float(f(jnp.float32(rho), jnp.float32(h), jnp.float32(rho_min), jnp.float32(dt)))
    assert np.isfinite(r) and 0.0 <= r <= 1.0


@given(hs=st.lists(st.floats(-1e6, 1.0, width=32), min_size=1, max_size=60), rho=st.floats(0, 1))
def test_rho_align_in_unit_interval_over_sequences(hs, rho):
    r = jnp.float32(rho)
    for h in hs:
        r = _rho_step[EXACT](r, jnp.float32(h), jnp.float32(1e-3), jnp.float32(1e-3))
        assert 0.0 <= float(r) <= 1.0


@jax.jit
def _rho_5s(h):
    """rho_align from 0 after 5 s at 1 kHz at constant h, exact and smooth."""

    def body(r, _):
        return tuple(
            shaping.rho_align_step(ri, h, 1e-3, 1e-3, sm) for ri, sm in zip(r, (EXACT, SMOOTH))
        ), None

    return jax.lax.scan(body, (jnp.float32(0), jnp.float32(0)), length=5000)[0]


def test_smooth_rho_align_tracks_exact():
    """The smooth law must keep the exact law's rho_align dynamics (it only changes switches):
    5 s at 1 kHz rising (h = 1) and under hard misalignment (h = -100), where rho_align must
    fall below the default re-alignment threshold (0.005) for re-alignment to ever fire."""
    for h in (1.0, -100.0):
        r_e, r_s = (float(x) for x in _rho_5s(jnp.float32(h)))
        assert r_s == pytest.approx(r_e, rel=1e-4, abs=1e-7), (h, r_s, r_e)
    assert r_s < float(ctl.TABLE_I["realign_rho"])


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


# ============================================================================================
# Smooth-mode switches are continuous
# ============================================================================================
def test_smooth_tank_budget_is_continuous():
    """In smooth mode the valve after the per-step budget must be continuous in the drawn
    power, also where the draw crosses the budget S - S_min (the exact law has a kink there)."""
    imp = jax.jit(
        lambda P: tanks.impedance_tank(
            jnp.float32(1.5),
            P,
            jnp.float32(0),
            jnp.float32(1),
            jnp.float32(32),
            jnp.float32(0.25),
            1e-3,
            SMOOTH,
        )
    )
    P_edge = 500.0  # dt * P = S - S_min = 0.5 J
    below, above = (float(imp(jnp.float32(P_edge * (1 + s))).sigma) for s in (-1e-4, 1e-4))
    assert abs(above - below) < 1e-3, (below, above)
    for P in (P_edge * 1.0001, 2 * P_edge, 10 * P_edge):  # never draws more than the budget
        step = imp(jnp.float32(P))
        assert float(step.S_next_j) >= 1.0 - TANK_TOL_J


# ============================================================================================
# Re-alignment rotations
# ============================================================================================
_lowpass = jax.jit(realign.lowpass_rotation)
_desired = jax.jit(realign.desired_rotation_from_normal)


@given(
    w_init=rotvec_strategy(),
    w_rel=rotvec_strategy(),
    zetas=st.lists(st.floats(0, 1), min_size=2, max_size=6),
)
def test_lowpass_rotation_properties(w_init, w_rel, zetas):
    R_i = jnp.asarray(_exp(w_init), jnp.float32)
    R_d = jnp.asarray(_exp(w_rel) @ _exp(w_init), jnp.float32)
    theta = np.linalg.norm(w_rel)
    for z_end, R_end in ((0.0, R_i), (1.0, R_d)):
        np.testing.assert_allclose(
            _lowpass(R_i, R_d, jnp.float32(z_end)), R_end, atol=ROT_ATOL * 10
        )
    prev = -1.0
    for z in sorted(zetas):
        R = np.asarray(_lowpass(R_i, R_d, jnp.float32(z)), np.float64)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=ROT_ATOL)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=ROT_ATOL)
        # On the geodesic: distance zeta * theta from R_init and (1 - zeta) * theta to R_d.
        d_i = _angle(R @ np.asarray(R_i, np.float64).T)
        d_d = _angle(np.asarray(R_d, np.float64) @ R.T)
        assert d_i == pytest.approx(z * theta, abs=1e-4)
        assert d_d == pytest.approx((1 - z) * theta, abs=1e-4)
        assert d_i >= prev - 1e-5  # monotone along it
        prev = d_i


@given(w=rotvec_strategy(np.pi), n=st.tuples(*[st.floats(-1, 1)] * 3), scale=st.floats(0.1, 10))
def test_desired_rotation_from_normal_properties(w, n, scale):
    n = np.asarray(n)
    if np.linalg.norm(n) < 1e-2:
        n = np.array([0.0, 0.0, 1.0])
    R = _exp(w).astype(np.float32)
    out = np.asarray(_desired(jnp.asarray(R), jnp.asarray(n * scale, jnp.float32)), np.float64)
    n_u = n / np.linalg.norm(n)
    np.testing.assert_allclose(out.T @ out, np.eye(3), atol=ROT_ATOL)
    assert np.linalg.det(out) == pytest.approx(1.0, abs=ROT_ATOL)
    np.testing.assert_allclose(out[:, 2], n_u, atol=ROT_ATOL)  # r_z' = n_s (eq. ZProjection)
    r_x = R[:, 0].astype(np.float64)
    proj = r_x - (r_x @ n_u) * n_u  # eq. XProjection
    if np.linalg.norm(proj) > 1e-2:
        np.testing.assert_allclose(out[:, 0], proj / np.linalg.norm(proj), atol=10 * ROT_ATOL)
        assert out[:, 0] @ r_x >= 0  # the projection, not its opposite
    else:  # r_x parallel to the normal: r_y projected instead (documented fallback)
        r_y = R[:, 1].astype(np.float64)
        proj_y = r_y - (r_y @ n_u) * n_u
        np.testing.assert_allclose(out[:, 1], proj_y / np.linalg.norm(proj_y), atol=1e-3)


# ============================================================================================
# JAX transforms: jit, vmap (= the loop), grad of every public function
# ============================================================================================
def _u(rng, *shape, lo=-1.0, hi=1.0):
    return np.asarray(rng.uniform(lo, hi, shape), np.float32)


def _rot(rng):
    return np.asarray(_exp(rng.normal(size=3)), np.float32)


def _policy_args(rng):
    return WipingPolicy(
        force_ee=_u(rng, 6, lo=0, hi=20),
        radius_m=_u(rng, lo=0, hi=0.1),
        omega_rad_s=_u(rng, lo=0, hi=3),
        drift_m_s=_u(rng, lo=-0.01, hi=0.01),
    )


def _realign_state(rng):
    return realign.RealignState(
        R_init_0=_rot(rng),
        R_target_0=_rot(rng),
        t_start_s=_u(rng, lo=-2, hi=1),
        offset_0=_u(rng, 3),
    )


def _params_np(rng):
    p = ctl.make_params(
        K_max_ee=rng.uniform(10, 1000, 6), C_m=rng.uniform(0.5, 2), rho_min=rng.uniform(1e-3, 0.1)
    )
    return jax.tree.map(np.asarray, p)


def _sensed_np(rng):
    return ctl.Sensed(
        t_s=_u(rng, lo=0, hi=2),
        p_0_ee=_u(rng, 3, lo=-0.05, hi=0.05),
        R_0_ee=_rot(rng),
        v_0_ee=_u(rng, 6),
        J_0_ee=_u(rng, 6, 7),
        Lambda_0=np.asarray(np.eye(6) * 2 + 0.1, np.float32),
        tau_bias=_u(rng, 7),
        f_ext_ee=_u(rng, 6, lo=-20, hi=20),
        n_s_0=_rot(rng)[:, 2],
        l_s=_u(rng, lo=0, hi=0.2),
        vision_ok=np.asarray(rng.uniform() < 0.5),
    )


def _ctl_state_np(rng):
    return ctl.ControllerState(
        rho_align=_u(rng, lo=0, hi=1),
        force_integral_ee=_u(rng, 6),
        S_ti_j=_u(rng, lo=1, hi=32),
        S_tf_j=_u(rng, lo=1, hi=2),
        realign=_realign_state(rng),
    )


def _sm_cases(sm, tag):
    return [
        (f"switches.heaviside[{tag}]", lambda x: switches.heaviside(x, sm), lambda r: (_u(r),)),
        (f"switches.softplus[{tag}]", lambda x: switches.softplus(x, sm), lambda r: (_u(r),)),
        (
            f"switches.clip[{tag}]",
            lambda x, lo, hi: switches.clip(x, lo, hi, sm),
            lambda r: (_u(r, lo=-2, hi=2), _u(r, lo=-1, hi=0), _u(r, lo=0.1, hi=1)),
        ),
        (
            f"switches.minimum[{tag}]",
            lambda a, b: switches.minimum(a, b, sm),
            lambda r: (_u(r), _u(r)),
        ),
        (
            f"shaping.rho_align_step[{tag}]",
            lambda rho, h, m: shaping.rho_align_step(rho, h, m, 1e-3, sm),
            lambda r: (_u(r, lo=0, hi=1), _u(r, lo=-50, hi=1), _u(r, lo=1e-3, hi=0.1)),
        ),
        (
            f"shaping.rho_frc[{tag}]",
            lambda f, x, d: shaping.rho_frc(f, x, d, sm),
            lambda r: (
                _u(r, 6, lo=-20, hi=20),
                _u(r, 6, lo=-0.05, hi=0.05),
                _u(r, lo=0.01, hi=0.05),
            ),
        ),
        (
            f"tanks.impedance_tank[{tag}]",
            lambda S, P, D: tanks.impedance_tank(S, P, D, 1.0, 32.0, 0.25, 1e-3, sm),
            lambda r: (_u(r, lo=1, hi=32), _u(r, lo=-100, hi=3000), _u(r, lo=0, hi=10)),
        ),
        (
            f"tanks.force_tank[{tag}]",
            lambda S, P, D: tanks.force_tank(S, P, D, 1.0, 2.0, 0.25, 1e-3, sm),
            lambda r: (_u(r, lo=1, hi=2), _u(r, lo=-50, hi=1500), _u(r, lo=0, hi=10)),
        ),
    ]


# realign.update: exact only here; its smooth form is differentiated inside controller.step
# in test_smooth_step_gradients_match_finite_differences (one compile each is seconds).
REALIGN_CASE = [
    (
        "realign.update[exact]",
        lambda s, t, rho, p, R, n, ok, x: realign.update(
            s,
            t_s=t,
            rho_align=rho,
            rho_threshold=0.05,
            T_s=0.5,
            p_0_ee=p,
            R_0_ee=R,
            n_s_0=n,
            normal_ok=ok,
            x_d_t_ee=x,
            sm=EXACT,
        ),
        lambda r: (
            _realign_state(r),
            _u(r, lo=0, hi=2),
            _u(r, lo=0, hi=0.1),
            _u(r, 3),
            _rot(r),
            _rot(r)[:, 2],
            np.asarray(r.uniform() < 0.7),
            _u(r, 3),
        ),
    ),
]


TRANSFORM_CASES = [
    ("so3.hat", so3.hat, lambda r: (_u(r, 3),)),
    ("so3.exp", so3.exp, lambda r: (_u(r, 3, lo=-2, hi=2),)),
    ("so3.to_quaternion", so3.to_quaternion, lambda r: (_rot(r),)),
    ("so3.log", so3.log, lambda r: (_rot(r),)),
    ("so3.power", so3.power, lambda r: (_rot(r), _u(r, lo=0, hi=1))),
    ("so3.angle_between", so3.angle_between, lambda r: (_u(r, 3), _u(r, 3))),
    ("switches.cosine_ramp", switches.cosine_ramp, lambda r: (_u(r, lo=-0.5, hi=1.5),)),
    ("ufic.pose_error_ee", ufic.pose_error_ee, lambda r: (_u(r, 3), _rot(r), _u(r, 3), _rot(r))),
    (
        "ufic.damping_ee",
        ufic.damping_ee,
        lambda r: (
            _u(r, 6, lo=1, hi=1000),
            _u(r, 6, lo=0.5, hi=1),
            np.diag(_u(r, 6, lo=0.1, hi=3)),
        ),
    ),
    (
        "ufic.force_pi",
        ufic.force_pi,
        lambda r: (*(_u(r, 6, lo=-10, hi=10) for _ in range(5)), np.ones(6, np.float32)),
    ),
    (
        "ufic.integrate_force_error",
        lambda i, e, rf, lim: ufic.integrate_force_error(i, e, rf, lim, 1e-3),
        lambda r: (_u(r, 6), _u(r, 6, lo=-10, hi=10), _u(r, lo=0, hi=1), _u(r, lo=1, hi=30)),
    ),
    (
        "monitor.alignment_metric",
        monitor.alignment_metric,
        lambda r: (
            _u(r, 6, lo=-20, hi=20),
            _u(r, 6, lo=-0.1, hi=0.1),
            *(_u(r, lo=0.1, hi=2) for _ in range(6)),
        ),
    ),
    (
        "tanks.valves",
        tanks.valves,
        lambda r: (_u(r, lo=0.5, hi=33), np.float32(1), np.float32(32), np.float32(0.25)),
    ),
    (
        "realign.desired_rotation_from_normal",
        realign.desired_rotation_from_normal,
        lambda r: (_rot(r), _u(r, 3)),
    ),
    (
        "realign.lowpass_rotation",
        realign.lowpass_rotation,
        lambda r: (_rot(r), _rot(r), _u(r, lo=0, hi=1)),
    ),
    (
        "realign.init",
        realign.init,
        lambda r: (_u(r, 3), _rot(r), _u(r, 3), _u(r, lo=0.1, hi=2), _u(r, lo=0, hi=1)),
    ),
    (
        "realign.zeta",
        realign.zeta,
        lambda r: (_realign_state(r), _u(r, lo=0, hi=2), _u(r, lo=0.1, hi=2)),
    ),
    ("policy.motion_ee", WipingPolicy.motion_ee, lambda r: (_policy_args(r), _u(r, lo=0, hi=10))),
    (
        "policy.force_ee_at",
        WipingPolicy.force_ee_at,
        lambda r: (_policy_args(r), _u(r, lo=0, hi=10)),
    ),
    ("controller.init", ctl.init, lambda r: (_params_np(r), _u(r, 3), _rot(r), _policy_args(r))),
    *_sm_cases(EXACT, "exact"),
    *_sm_cases(SMOOTH, "smooth"),
    *REALIGN_CASE,
]


def _is_float(x):
    return jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)


def _grad_all_floats(fn, args):
    """Gradient of the sum of every float output w.r.t. every float input leaf."""
    leaves, treedef = jax.tree.flatten(args)
    mask = [_is_float(x) for x in leaves]

    def loss(float_leaves):
        it = iter(float_leaves)
        full = [next(it) if m else x for x, m in zip(leaves, mask, strict=True)]
        out = fn(*jax.tree.unflatten(treedef, full))
        return sum(jnp.sum(o) for o in jax.tree.leaves(out) if _is_float(o))

    return jax.grad(loss)([x for x, m in zip(leaves, mask, strict=True) if m])


def _f64(tree):
    """Float leaves as float64 (call inside jax.enable_x64); bools and ints unchanged."""
    return jax.tree.map(lambda x: np.asarray(x, np.float64) if _is_float(x) else x, tree)


def _assert_trees_close(a, b, rtol=TRANSFORM_RTOL):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        if x.dtype == bool:
            np.testing.assert_array_equal(x, y)
        else:
            np.testing.assert_allclose(x, y, rtol=rtol, atol=rtol * max(1.0, np.abs(y).max()))


@pytest.mark.parametrize("name,fn,gen", TRANSFORM_CASES, ids=[c[0] for c in TRANSFORM_CASES])
def test_public_function_transforms(name, fn, gen):
    """jax.jit and jax.vmap in float32 (the library's dtype), and jax.grad of the sum of the
    float outputs w.r.t. every float input is finite; jax.vmap over a batch of 4 equals the
    loop of jitted single calls (checked in float64, see TRANSFORM_RTOL)."""
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    batch = [gen(rng) for _ in range(4)]
    stacked = jax.tree.map(lambda *xs: np.stack(xs), *batch)
    vout32 = jax.jit(jax.vmap(fn))(*stacked)
    assert all(np.asarray(x).dtype != np.float64 for x in jax.tree.leaves(vout32)), name
    g = jax.jit(lambda a: _grad_all_floats(fn, a))(batch[0])
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(g)), name
    with jax.enable_x64(True):
        batch64, stacked64 = _f64(batch), _f64(stacked)
        jitted = jax.jit(fn)
        loop = [jitted(*args) for args in batch64]
        vout = jax.jit(jax.vmap(fn))(*stacked64)
    for k, out in enumerate(loop):
        _assert_trees_close(jax.tree.map(lambda x, k=k: x[k], vout), out)  # vmap == loop


# ============================================================================================
# Inputs as a user passes them: Python scalars and numpy arrays, as well as JAX arrays
# ============================================================================================
def _as_user_inputs(args, vectors: str):
    """0-d leaves as Python floats / bools; other leaves numpy arrays, float32 as generated or
    float64 (numpy's default; the values are float32 values, so JAX's rounding is exact)."""

    def conv(x):
        a = np.asarray(x)
        if a.ndim == 0:
            return bool(a) if a.dtype == bool else float(a)
        return a.astype(np.float64) if vectors == "float64" and a.dtype.kind == "f" else a

    return jax.tree.map(conv, args)


STEP_CASE = [
    (
        "controller.step",
        lambda p, s, se, pol: ctl.step(p, s, se, pol, dt=1e-3),
        lambda r: (_params_np(r), _ctl_state_np(r), _sensed_np(r), _policy_args(r)),
    )
]
# Public functions covered elsewhere: make_params takes Python and numpy values by design
# (test_make_params_accepts_table_i_and_diagonal_matrices); require_params and
# params_to_json check and serialise ControllerParams, no arrays of the law
# (tests/repo/test_errors.py, tests/batch/test_batch_folder.py).
NOT_IN_INPUT_CASES = {"params.make_params", "params.require_params", "params.params_to_json"}
INPUT_MODULES = {
    "so3": so3,
    "switches": switches,
    "ufic": ufic,
    "monitor": monitor,
    "shaping": shaping,
    "tanks": tanks,
    "realign": realign,
    "controller": ctl.vaufic,
    "params": ctl.params,
}


def test_input_cases_cover_every_public_controller_function():
    import inspect

    public = {
        f"{tag}.{name}"
        for tag, mod in INPUT_MODULES.items()
        for name, obj in inspect.getmembers(mod, inspect.isfunction)
        if obj.__module__ == mod.__name__ and not name.startswith("_")
    }
    covered = {c[0].split("[")[0] for c in TRANSFORM_CASES + STEP_CASE} | NOT_IN_INPUT_CASES
    assert public <= covered, sorted(public - covered)


@pytest.mark.filterwarnings("error")  # e.g. "float64 requested ... truncated" is noise
@pytest.mark.parametrize("vectors", ["float32", "float64"])
@pytest.mark.parametrize(
    "name,fn,gen", TRANSFORM_CASES + STEP_CASE, ids=[c[0] for c in TRANSFORM_CASES + STEP_CASE]
)
def test_public_functions_take_python_scalars_and_numpy(name, fn, gen, vectors):
    """Each public function called eagerly with Python scalars and numpy arrays gives what it
    gives for the same values as JAX arrays: bitwise, on any CPU, since `array_args` turns
    them into the same float32 arrays (the float64 vectors hold float32 values, so the
    conversion is exact) and the same primitives run on them."""
    args = gen(np.random.default_rng(zlib.crc32(name.encode())))
    ref = fn(*jax.tree.map(jnp.asarray, args))
    out = fn(*_as_user_inputs(args, vectors))
    for x, y in zip(jax.tree.leaves(out), jax.tree.leaves(ref), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=name)
    for x in jax.tree.leaves(out):
        assert np.asarray(x).dtype != np.float64, (name, "float64 leaked without x64")


def test_step_jit_vmap_equals_loop(controller_fns):
    """`controller.step` batched over 4 random (params, state, sensed, policy): vmap == loop."""
    rng = np.random.default_rng(4)
    batch = [
        (_params_np(rng), _ctl_state_np(rng), _sensed_np(rng), _policy_args(rng)) for _ in range(4)
    ]
    step = controller_fns.step(GUARDED)
    stacked = jax.tree.map(lambda *xs: np.stack(xs), *batch)
    vstep = jax.jit(jax.vmap(lambda *a: ctl.step(*a, dt=1e-3, options=GUARDED)))
    with jax.enable_x64(True):  # the batching logic in float64 (see TRANSFORM_RTOL)
        loop = [step(*args, np.float64(1e-3)) for args in _f64(batch)]
        vout = vstep(*_f64(stacked))
        assert vout[0].dtype == jnp.float64
    for k, out in enumerate(loop):
        _assert_trees_close(jax.tree.map(lambda x: x[k], vout), out, rtol=STEP_VMAP_RTOL)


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
