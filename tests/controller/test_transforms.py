"""Every public controller function under JAX's transforms: jit, vmap (= the loop), grad;
inputs as a user passes them (Python scalars, numpy arrays, JAX arrays)."""

import zlib

import numpy as np

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split

import jax
import jax.numpy as jnp
import pytest
from scipy.spatial.transform import Rotation

from vaufic_jax import controller as ctl
from vaufic_jax import so3
from vaufic_jax.controller import monitor, realign, shaping, switches, tanks, ufic
from vaufic_jax.controller.switches import EXACT, Smoothing
from vaufic_jax.policy import WipingPolicy

SMOOTH = Smoothing(enabled=True)
# vmap vs the loop of jitted calls: two XLA programs, whose float32 rounding differs by the
# CPU's FMA contraction, vector width and summation order. The batching logic is checked in
# float64: a public function here is <= ~100 operations (controller.step ~2000) with O(1)
# condition on the generators' ranges, so the two programs agree to ~100 eps64 = 2e-14
# relative (2000 eps64 = 4e-13 for step); a switch (heaviside, trigger, branch) could flip
# only for an input within that distance of its threshold, which the fixed draws are not.
TRANSFORM_RTOL = 1e-12
STEP_VMAP_RTOL = 1e-10

GUARDED = ctl.ControllerOptions()  # the tanks on (the paper's controller)


def _exp(w):
    return Rotation.from_rotvec(np.asarray(w, np.float64)).as_matrix()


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
    *(
        (
            f"tanks.force_damping_credit_w[{reading}]",
            lambda P, b, reading=reading: tanks.force_damping_credit_w(P, b, reading),
            lambda r: (_u(r, lo=0, hi=5), _u(r, lo=0, hi=1)),
        )
        for reading in ("impedance_first", "both")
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
