"""Environments prepared in batched JAX: the sampler, the IK, the start checks, (seed, i).

References: the numpy sampler (`sample_surfaces`) and `surfaces.validate` for the surfaces,
MuJoCo C (`robot.solve_ik`, `mj_kinematics`, `mj_forward` + `ncon`) for q0 and the start's
contact check.

Tolerances, stated:
- IK_FK_TOL_M / IK_FK_TOL_RAD = 1e-5: the JAX IK iterates to float32 resolution (measured
  2.5e-7 m, 5e-7 rad under MuJoCo C's float64 forward kinematics); 1e-5 is 40x that and 10x
  below solve_ik's own tolerance (1e-4 m, 1e-3 rad).
- IK_Q_TOL_RAD = 1e-5: q against solve_ik run to 1e-7 m, 1e-6 rad from the same start (the
  same iteration; measured 8e-7 rad apart). Against solve_ik at its default tolerances q
  differs by up to ~1e-3 rad (it stops at the first iterate within 1e-4 m, 1e-3 rad).
- KS_CRIT: two-sample Kolmogorov-Smirnov bound for alpha = 1e-4 per field (Bonferroni over
  the 25 fields and the kinds), c(alpha) sqrt(2 / n) with c = 2.15.
"""

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from vaufic_jax.scenes import KINDS, sample_surfaces, sampler, surfaces
from vaufic_jax.scenes.surfaces import FIELDS

from vaufic_jax import experiment, robot, rollout
from vaufic_jax.batch import environments as E
from vaufic_jax.batch.config import StartJitter
from vaufic_jax.contact import smooth

SEED = 0
IK_FK_TOL_M = 1e-5
IK_FK_TOL_RAD = 1e-5
IK_Q_TOL_RAD = 1e-5
N_DIST = 330
KS_CRIT = 2.15 * math.sqrt(2 / N_DIST)


@pytest.fixture(scope="module")
def model():
    return rollout.put_model(robot.load_model())


@pytest.fixture(scope="module")
def make(model):
    return jax.jit(lambda seed, idx: E.make_envs(model, seed, idx))


@pytest.fixture(scope="module")
def envs8(make):
    return jax.device_get(make(jnp.uint32(SEED), jnp.arange(8)))


def _host_surface(envs, i) -> surfaces.Surface:
    return jax.tree.map(lambda a: np.asarray(a)[i], envs.surface)


def _start(envs, i) -> experiment.StartPose:
    return experiment.StartPose(
        xy_s=(float(envs.start_x_m[i]), float(envs.start_y_m[i])),
        clearance_m=float(envs.start_clearance_m[i]),
        tilt_deg=float(envs.start_tilt_deg[i]),
    )


# ------------------------------------------------------------------------------------ sampler


@pytest.fixture(scope="module")
def sampled():
    keys = E.stream_keys(jnp.uint32(SEED), jnp.arange(N_DIST), E.STREAM_SURFACE)
    return jax.device_get(jax.jit(sampler.sample_surfaces_batched)(keys))


def test_batched_surfaces_pass_the_numpy_validation(sampled):
    s, _, ok, used = sampled
    assert ok.all() and (used >= 1).all() and (used <= sampler.MAX_ATTEMPTS_BATCHED).all()
    for si in surfaces.unstack(s):
        surfaces.validate(si)  # raises InvalidSurfaceError on any violated limit


def test_batched_sampler_draws_the_numpy_samplers_distributions(sampled):
    """Same kinds (frequencies) and, field by field, the same distributions (KS test) as
    `sample_surfaces` (different random streams: the samples themselves differ)."""
    s, kind, _, _ = sampled
    ref = sample_surfaces(jax.random.PRNGKey(SEED + 1), N_DIST)
    counts = np.bincount(kind, minlength=len(KINDS))
    p = 1 / len(KINDS)
    sd = math.sqrt(N_DIST * p * (1 - p))
    assert np.all(np.abs(counts - N_DIST * p) < 4.5 * sd), counts
    for f in FIELDS:
        a = np.sort(np.asarray(getattr(s, f), np.float64))
        b = np.sort(np.asarray(getattr(ref, f), np.float64))
        grid = np.concatenate([a, b])
        d = np.abs(np.searchsorted(a, grid, "right") - np.searchsorted(b, grid, "right"))
        assert d.max() / N_DIST < KS_CRIT, f


def test_sampled_surface_depends_on_its_key_alone(sampled):
    """A sub-batch in another order draws the same surfaces for the same keys: the same
    kinds, draws and attempts, and the same values up to float32 rounding (the batch of 6
    and that of 256 are two XLA programs, vectorised differently: seen 1 ulp apart)."""
    keys = E.stream_keys(jnp.uint32(SEED), jnp.arange(N_DIST), E.STREAM_SURFACE)
    pick = np.asarray([17, 3, 250, 41, 0, 99])
    sub = jax.device_get(jax.jit(sampler.sample_surfaces_batched)(keys[pick]))
    for a, b in zip(jax.tree.leaves(sub), jax.tree.leaves(sampled), strict=True):
        b = np.asarray(b)[pick]
        if np.issubdtype(b.dtype, np.floating):  # a few roundings of O(1) values
            np.testing.assert_allclose(a, b, rtol=8 * np.finfo(b.dtype).eps, atol=0)
        else:
            np.testing.assert_array_equal(a, b)


def test_sampler_rejects_like_the_limits():
    """Limits no draw can meet (radius of curvature >= 0.5 m, cylinders of radius <= 0.4 m)
    give flagged surfaces after max_attempts, not an exception."""
    keys = E.stream_keys(jnp.uint32(SEED), jnp.arange(3), E.STREAM_SURFACE)
    lim = surfaces.SurfaceLimits(min_radius_m=0.5)
    _, _, ok, used = jax.jit(
        lambda k: sampler.sample_surfaces_batched(
            k, kinds=("cylinder_convex",), limits=lim, max_attempts=3
        )
    )(keys)
    assert not np.asarray(ok).any() and (np.asarray(used) == 3).all()


def test_batched_sampler_by_kind():
    """Sampling by kind in JAX: `stratified_batch_keys` gives m of each kind in turn, each
    sample from (key, kind, j) alone (the j-th bump is the same with other kinds asked for),
    valid and of its kind; `kind=` is refused out of range."""
    kinds = ("bump", "step", "saddle")
    key = jax.random.PRNGKey(SEED)
    keys, kind = sampler.stratified_batch_keys(key, n_per_kind=2, kinds=kinds)
    np.testing.assert_array_equal(kind, [0, 1, 2, 0, 1, 2])
    draw = jax.jit(sampler.sample_surfaces_batched, static_argnames=("kinds",))
    s, k_out, ok, _ = jax.device_get(draw(keys, kinds=kinds, kind=kind))
    np.testing.assert_array_equal(k_out, kind)
    assert ok.all()
    assert np.all(s.bump_amp_m[[0, 3]] > 0) and np.all(s.step_height_m[[1, 4]] > 0)
    assert np.all(s.saddle_coef_1pm[[2, 5]] != 0) and np.all(s.bump_amp_m[[1, 2, 4, 5]] == 0)
    for si in surfaces.unstack(s):
        surfaces.validate(si)
    # the steps asked for alone get the same keys (a surface depends on its key and kind
    # alone: test_sampled_surface_depends_on_its_key_alone)
    keys_b, kind_b = sampler.stratified_batch_keys(key, 2, kinds=("step",))
    np.testing.assert_array_equal(keys_b, np.asarray(keys)[[1, 4]])
    np.testing.assert_array_equal(kind_b, [0, 0])
    with pytest.raises(surfaces.InvalidSurfaceError, match="kind must be int indices"):
        sampler.sample_surfaces_batched(keys, kinds=kinds, kind=jnp.full(6, 3, jnp.int32))
    with pytest.raises(surfaces.InvalidSurfaceError, match="kind must have shape"):
        sampler.sample_surfaces_batched(keys, kinds=kinds, kind=jnp.zeros(5, jnp.int32))


@pytest.mark.slow
def test_make_envs_stratified_kinds(model):
    """BatchConfig(stratify=True)'s path: environment i is of kind kinds[i % len(kinds)];
    its surface still depends on (seed, i) alone (another batch of indices draws it again)."""
    kinds = ("flat", "bump", "saddle")
    prep = jax.jit(
        lambda idx: E.make_envs(model, jnp.uint32(SEED), idx, kinds=kinds, stratify=True)
    )
    envs = jax.device_get(prep(jnp.arange(6)))
    want = [KINDS.index(kinds[i % 3]) for i in range(6)]
    np.testing.assert_array_equal(envs.kind, want)
    assert np.all(envs.surface.bump_amp_m[[1, 4]] > 0)
    assert np.all(envs.surface.saddle_coef_1pm[[2, 5]] != 0)
    sub = jax.device_get(prep(jnp.asarray([4, 1, 3, 0, 2, 5])))
    for a, b in zip(jax.tree.leaves(sub.surface), jax.tree.leaves(envs.surface), strict=True):
        np.testing.assert_array_equal(a, b[[4, 1, 3, 0, 2, 5]])


# ------------------------------------------------------------------------------ environments


@pytest.mark.slow
def test_env_depends_only_on_seed_and_index(make, envs8):
    """Env i is the same in another batch, at another position, with other neighbours."""
    other = jax.device_get(make(jnp.uint32(SEED), jnp.asarray([5, 2, 7, 1, 0, 3, 4, 6])))
    pos = {int(i): j for j, i in enumerate(other.index)}
    for i in range(8):
        j = pos[i]
        for a, b in zip(jax.tree.leaves(envs8), jax.tree.leaves(other), strict=True):
            if a.dtype.kind == "f" and a.ndim > 1:  # q0: float rounding of another program
                np.testing.assert_allclose(a[i], b[j], rtol=0, atol=IK_Q_TOL_RAD)
            else:
                np.testing.assert_array_equal(a[i], b[j])
    again = jax.device_get(make(jnp.uint32(SEED + 1), jnp.arange(8)))
    assert not np.array_equal(again.key, envs8.key)
    assert len({tuple(k) for k in envs8.key.tolist()}) == 8, "every env has its own noise key"


@pytest.mark.slow
def test_rollout_key_and_start_jitter_streams_are_todays(envs8):
    """Streams 1 (noise key) and 2 (start jitter) are drawn exactly as before the batched
    preparation: fold_in(fold_in(PRNGKey(seed), stream), i), uniform(-1, 1, (4,))."""
    base, jit = experiment.StartPose(), StartJitter()
    for i in range(8):
        stream = lambda s, i=i: jax.random.fold_in(  # noqa: E731
            jax.random.fold_in(jax.random.PRNGKey(SEED), s), i
        )
        np.testing.assert_array_equal(envs8.key[i], np.asarray(stream(1)))
        u = np.asarray(jax.random.uniform(stream(2), (4,), minval=-1.0, maxval=1.0))
        assert envs8.start_x_m[i] == np.float32(base.xy_s[0] + jit.xy_m * u[0])
        assert envs8.start_tilt_deg[i] == np.float32(base.tilt_deg + jit.tilt_deg * u[3])


@pytest.mark.slow
def test_ik_against_mujoco_c(envs8):
    """q0 puts the ee on the start pose (MuJoCo C forward kinematics), inside the joint
    limits, and equals solve_ik run to tight tolerances from the same start."""
    cm = robot.load_model()
    d = mujoco.MjData(cm)
    assert (envs8.setup_code == 0).all()
    for i in range(8):
        s, st = _host_surface(envs8, i), _start(envs8, i)
        p_want, R_want = experiment.start_pose_0(s, st)
        q = envs8.q0[i].astype(np.float64)
        d.qpos[:7] = q
        mujoco.mj_kinematics(cm, d)
        p, R = robot.ee_pose(cm, d)
        assert np.linalg.norm(p - p_want) < IK_FK_TOL_M
        assert np.arccos(np.clip((np.trace(R_want.T @ R) - 1) / 2, -1, 1)) < IK_FK_TOL_RAD
        assert envs8.ik_pos_err_m[i] < IK_FK_TOL_M and envs8.ik_rot_err_rad[i] < IK_FK_TOL_RAD
        lim = robot.JOINT_POS_LIMITS_RAD
        assert np.all(q >= lim[:, 0]) and np.all(q <= lim[:, 1])
        q_c = robot.solve_ik(cm, p_want, R_want, robot.Q_READY, pos_tol_m=1e-7, rot_tol_rad=1e-6)
        np.testing.assert_allclose(q, q_c, rtol=0, atol=IK_Q_TOL_RAD)
        q_today = experiment.start_configuration(experiment.model_for(s), s, st)
        np.testing.assert_allclose(q, q_today, rtol=0, atol=2e-3)  # solve_ik's early stop


# Starts from which the first DLS run fails but a restart succeeds (found by a random search
# over the joint box), and the restart that succeeds (1-based, in IK_RESTART_OFFSETS_RAD).
FAR_STARTS = {
    1: [-1.27, -0.05, 2.79, -0.18, 1.3, 2.02, -1.29],
    2: [-1.97, 1.66, 0.09, -2.72, 0.72, 2.91, 0.65],
}


@pytest.mark.parametrize("k", sorted(FAR_STARTS))
def test_ik_restarts_in_solve_iks_order(model, k):
    """From a far start the first run misses and restart k is the first to converge, for the
    JAX IK and for MuJoCo C's solve_ik alike (it succeeds with k restarts, not with k - 1);
    an unreachable target in the same batch is flagged with its residual."""
    cm = robot.load_model()
    q_init = np.asarray(FAR_STARTS[k])
    p = np.stack([robot.P_0_EE_READY, robot.P_0_EE_READY + np.array([0.6, 0, 0])])
    R = np.stack([robot.R_0_EE_DOWN] * 2)
    r = jax.device_get(
        jax.jit(lambda p, R, q: robot.solve_ik_mjx_batch(model, p, R, q))(
            p.astype(np.float32), R.astype(np.float32), q_init.astype(np.float32)
        )
    )
    assert r.converged.tolist() == [True, False] and r.start[0] == k
    assert r.pos_err_m[0] < IK_FK_TOL_M and r.pos_err_m[1] > 0.1
    target = (robot.P_0_EE_READY, robot.R_0_EE_DOWN, q_init)
    with pytest.raises(robot.UnreachableError):
        robot.solve_ik(cm, *target, restarts=k - 1)
    robot.solve_ik(cm, *target, restarts=k)


@pytest.mark.slow
def test_unreachable_and_touching_starts_are_flagged(model, sampled):
    """A start pose out of reach, and one inside the surface, are flagged per environment
    (setup_code), the others are unaffected; the C check (mj_forward's ncon) agrees."""
    s = jax.tree.map(lambda a: a[:4], sampled[0])
    keys = np.zeros((4, 2), np.uint32)
    good = experiment.StartPose()
    starts = [good] * 4
    e_ok = jax.device_get(E.envs_from_surfaces(model, s, starts, keys, contact="mujoco"))
    starts[1] = experiment.StartPose(xy_s=(0.6, 0.0))  # 1.15 m from the base: out of reach
    starts[2] = experiment.StartPose(clearance_m=-0.004)  # the pad 4 mm inside the surface
    e = jax.device_get(E.envs_from_surfaces(model, s, starts, keys, contact="mujoco"))
    assert e_ok.setup_code.tolist() == [0, 0, 0, 0]
    assert e.setup_code.tolist() == [0, 2, 4, 0]
    assert E.setup_reasons(2) == ["ik_not_converged"] and E.setup_reasons(6) == [
        "ik_not_converged", "start_in_contact",
    ]  # fmt: skip
    for i in (0, 3):  # the same program: the neighbours change nothing, bit for bit
        for a, b in zip(jax.tree.leaves(e), jax.tree.leaves(e_ok), strict=True):
            np.testing.assert_array_equal(a[i], b[i])
    cm = experiment.model_for(jax.tree.map(lambda a: np.asarray(a)[2], s))
    d = mujoco.MjData(cm)
    d.qpos[:7] = e.q0[2]
    mujoco.mj_forward(cm, d)
    assert d.ncon > 0 and e.start_pad_clearance_m[2] < 0


@pytest.mark.slow
def test_smooth_contact_start_check_uses_the_smooth_pad(model, sampled):
    """With contact="smooth" the start check is the smooth model's pad face on the analytic
    surface: 4 mm inside is flagged, the paper's start (15 mm above) is not, and the
    clearance reported is that of the face's lowest point (below 15 mm: the 10 deg tilt)."""
    s = jax.tree.map(lambda a: a[:2], sampled[0])
    starts = [experiment.StartPose(), experiment.StartPose(clearance_m=-0.004)]
    e = jax.device_get(
        E.envs_from_surfaces(model, s, starts, np.zeros((2, 2), np.uint32), contact="smooth")
    )
    assert e.setup_code.tolist() == [0, 4]
    assert 0.005 < e.start_pad_clearance_m[0] < 0.015 and e.start_pad_clearance_m[1] < 0


# Float32 positions of ~0.5-1 m in the base frame through the start target and the pad's
# lever arms (~10 roundings of eps 6e-8 times 1 m): 1e-6 m bounds the lowest point's error.
LIFT_TOL_M = 1e-6


def _lowest_gap_m(s, p, R):
    """The vertical gap of the smooth pad face's lowest point at the pose (p, R), m."""
    pts = p + np.asarray(smooth.pad_points_ee(E.DEFAULT_SMOOTH)) @ R.T
    return min(float(q[2] - surfaces.height_0(s, jnp.asarray(q))) for q in pts)


def test_a_start_whose_pad_reaches_into_a_step_is_lifted_and_others_are_not():
    """The pad's centre 10 mm over the low side of a 20 mm step: its rim would be inside the
    upper side, so the start is raised until the face's lowest point is at the drawn 15 mm
    clearance; a start 30 mm inside the upper side is clear and unchanged, bit for bit."""
    s = surfaces.stack([surfaces.step(0.02, 0.0, math.pi / 2)] * 2)  # high for y < 0
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    starts = dict(start_x_m=f32([0.0, 0.0]), start_y_m=f32([0.01, -0.03]),
                  start_clearance_m=f32([0.015, 0.015]), start_tilt_deg=f32([10.0, 10.0]))  # fmt: skip
    lifted, lift = jax.device_get(
        jax.jit(lambda s, st: E.lift_touching_starts(s, st, E.DEFAULT_SMOOTH))(s, starts)
    )
    assert lift[0] > 0.015 and lift[1] == 0.0
    for k in starts:
        assert lifted[k][1] == starts[k][1]
    assert lifted["start_clearance_m"][0] == np.float32(0.015) + lift[0]
    p, R = jax.device_get(E.start_targets(s, *(f32(lifted[k]) for k in starts)))
    host = [jax.tree.map(lambda a, i=i: np.asarray(a)[i], s) for i in range(2)]
    assert abs(_lowest_gap_m(host[0], p[0], R[0]) - 0.015) < LIFT_TOL_M
    assert _lowest_gap_m(host[1], p[1], R[1]) > 0.01


# Seed 0's step environments whose drawn start put the pad's rim into the upper side
# (start_in_contact before starts were lifted; 31 of its 917 step environments in 10,000).
TOUCHING_STEP_STARTS = [522, 882, 1126, 1587, 1779, 1803, 2096, 2383]


@pytest.mark.slow
def test_touching_step_starts_of_seed_0_are_lifted_and_pass_setup(model, make, envs8):
    """Environments that failed setup with their pad in the step now pass it, raised by
    start_lift_m from the same draw; environments 0-7 (not lifted) are bit for bit those of
    lift_touching=False."""
    e = jax.device_get(make(jnp.uint32(SEED), jnp.asarray(TOUCHING_STEP_STARTS)))
    flat = jax.jit(
        lambda seed, idx: E.make_envs(
            model, seed, idx, start_jitter=StartJitter(lift_touching=False)
        )
    )
    plain = jax.device_get(flat(jnp.uint32(SEED), jnp.asarray(TOUCHING_STEP_STARTS)))
    assert (e.kind == KINDS.index("step")).all()
    assert (plain.setup_code == 4).all() and (e.setup_code == 0).all()
    assert (e.start_lift_m > 0).all() and (e.start_pad_clearance_m > 0).all()
    # (c + lift) - lift rounds twice in float32: within eps32 times the raised clearance.
    tol_m = np.finfo(np.float32).eps * float(e.start_clearance_m.max())
    np.testing.assert_allclose(
        e.start_clearance_m - e.start_lift_m, plain.start_clearance_m, rtol=0, atol=tol_m
    )
    old8 = jax.device_get(flat(jnp.uint32(SEED), jnp.arange(8)))
    assert (envs8.start_lift_m == 0).all()
    for a, b in zip(jax.tree.leaves(envs8), jax.tree.leaves(old8), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_start_contact_check_agrees_with_mujoco_c(model):
    """Over 48 sampled surfaces started 1-9 mm above them (the tilt brings the pad's rim
    lower): the MJX collider's verdict equals MuJoCo C's `ncon > 0` on each."""
    make = jax.jit(lambda seed, idx: E.make_envs(model, seed, idx))
    envs = jax.device_get(make(jnp.uint32(3), jnp.arange(48)))
    clear = np.linspace(0.001, 0.009, 48)
    starts = [
        experiment.StartPose(xy_s=(float(envs.start_x_m[i]), float(envs.start_y_m[i])),
                             clearance_m=float(clear[i]), tilt_deg=15.0)
        for i in range(48)
    ]  # fmt: skip
    e = jax.device_get(
        E.envs_from_surfaces(model, envs.surface, starts, envs.key, contact="mujoco")
    )
    touching = []
    for i in range(48):
        cm = experiment.model_for(_host_surface(envs, i))
        d = mujoco.MjData(cm)
        d.qpos[:7] = e.q0[i]
        mujoco.mj_forward(cm, d)
        touching.append(d.ncon > 0)
    got = (e.setup_code & 4) > 0
    assert got.tolist() == touching
    assert 0 < sum(touching) < 48, "the sweep has starts on both sides of contact"


@pytest.mark.slow
def test_resampling_redraws_only_failed_envs(model):
    """resample_attempts: an env whose first draw fails takes a later one; the others keep
    their first draw. With the jitter at its widest the tilt lowers the pad into some
    surfaces (clearance 10 mm, tilt 15 deg), and such starts are flagged, not lifted."""
    wide = StartJitter(clearance_m=0.0149, tilt_deg=20.0, lift_touching=False)
    idx = jnp.arange(24)
    plain = jax.device_get(
        jax.jit(lambda i: E.make_envs(model, jnp.uint32(SEED), i, start_jitter=wide))(idx)
    )
    again = jax.device_get(
        jax.jit(
            lambda i: E.make_envs(
                model, jnp.uint32(SEED), i, start_jitter=wide, resample_attempts=8
            )
        )(idx)
    )
    bad = plain.setup_code != 0
    assert bad.any(), "the wide jitter makes some starts fail"
    assert (again.setup_code == 0).all()
    assert (again.setup_attempt[~bad] == 0).all() and (again.setup_attempt[bad] >= 1).all()
    np.testing.assert_array_equal(again.start_x_m[~bad], plain.start_x_m[~bad])
    assert not np.array_equal(again.start_x_m[bad], plain.start_x_m[bad])
