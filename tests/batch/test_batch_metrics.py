"""Metrics on the device against the numpy metrics, the tanks' ledger and the success checks.

The reference is `metrics.trajectory_metrics` (numpy, float64 arithmetic), through
`metrics.flat_metrics` (the tuner's names). The JAX function is checked twice on the same
synthetic trajectories (random values, contact patterns with and without contact, frozen
failures):
- under x64 with float64 inputs: the same formulas in the same precision, so every value
  agrees to X64_RTOL (1e-12: a few ulps of float64 over sums of at most N_REC terms);
- in float32 (as on the device): sums of N_REC = 200 float32 terms carry a relative error
  of at most N_REC * 2^-24 = 1.2e-5, and arctan2 / sqrt about 1e-7; F32_RTOL = 1e-4 leaves
  8x margin, F32_ATOL = 1e-4 in each column's unit (mm, N, deg, J, s, N m) covers the
  near-zero values.
"""

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split
import importlib
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vaufic_jax import metrics, passivity, robot, rollout, so3
from vaufic_jax.batch import checks
from vaufic_jax.batch.config import SuccessCriteria
from vaufic_jax.controller import make_params

N_REC = 200
X64_RTOL = 1e-12
F32_RTOL = 1e-4
F32_ATOL = 1e-4
PATTERNS = ("random", "none", "all", "late", "failed_nan")


def synthetic(pattern: str, seed: int, dtype=np.float32) -> dict[str, np.ndarray]:
    """One environment's trajectory fields (time axis first) with a contact `pattern`."""
    rng = np.random.default_rng(seed)
    n = N_REC
    t = (np.arange(n) + 1) * 0.01
    w = rng.normal(0, 0.3, (n, 3))
    R = np.stack([np.asarray(so3.exp(jnp.asarray(v))) for v in w]) @ robot.R_0_EE_DOWN
    normal = rng.normal(0, 0.1, (n, 3)) + np.array([0.0, 0.0, 1.0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    contact = {
        "random": rng.random(n) < 0.7,
        "none": np.zeros(n, bool),
        "all": np.ones(n, bool),
        "late": np.arange(n) >= n - 3,
        "failed_nan": rng.random(n) < 0.5,
    }[pattern]
    rho = np.clip(rng.uniform(-0.2, 1.2, n), 0, 1) * (0.98 if pattern == "none" else 1.0)
    tr = dict(
        t_s=t,
        q=robot.Q_READY + rng.normal(0, 0.1, (n, 7)),
        p_0_ee=rng.normal(0, 0.01, (n, 3)),
        R_0_ee=R,
        p_0_d=rng.normal(0, 0.01, (n, 3)),
        x_err_ee=rng.normal(0, 0.01, (n, 6)),
        f_ext_ee=rng.normal(0, 5, (n, 6)),
        f_true_ee=rng.normal(0, 5, (n, 6)),
        f_d_ee=np.tile([0, 0, 15.0, 0, 0, 0], (n, 1)),
        rho_align=rho,
        rho_frc=rng.uniform(0, 1, n),
        C=rng.uniform(0, 1, n),
        theta_rad=rng.uniform(0, 0.3, n),
        zeta=rng.uniform(0, 1, n),
        S_ti_j=24.5 + np.cumsum(rng.normal(0, 0.1, n)),
        S_tf_j=np.clip(2.0 + np.cumsum(rng.normal(0, 0.02, n)), 1.0, 2.0),
        tau_nm=rng.normal(0, 5, (n, 7)),
        surface_normal_0=normal,
        surface_height_m=rng.uniform(0, 0.06, n),
        in_contact=contact,
        failed=np.asarray(pattern == "failed_nan"),
        fail_step=np.asarray(n * 5 if pattern == "failed_nan" else n * 10, np.int32),
    )
    tr = {k: (v.astype(dtype) if v.dtype.kind == "f" else v) for k, v in tr.items()}
    if pattern == "failed_nan":  # frozen NaNs from the failure on, as a failed env records
        for k in ("p_0_ee", "f_ext_ee", "tau_nm", "S_ti_j"):
            tr[k][n // 2 :] = np.nan
    return tr


def _compare(got: dict, want: dict, rtol: float, atol: float) -> dict:
    bad = {}
    for k in metrics.METRIC_NAMES:
        g, w = float(got[k]), want[k]
        if math.isnan(w) and math.isnan(g):
            continue
        if not (abs(g - w) <= atol + rtol * abs(w)):
            bad[k] = (g, w)
    if bool(got["failed"]) != want["failed"]:
        bad["failed"] = (bool(got["failed"]), want["failed"])
    return bad


def test_metric_names_align_with_the_tuner():
    """Every scalar the tuner reports (vaufic_jax.tuning.heldout._scalar_metrics) is a metric
    of the batch rows under the same name, with the same value."""
    heldout = importlib.import_module("vaufic_jax.tuning.heldout")  # the module, not the function

    tr = synthetic("random", seed=7)
    m = metrics.trajectory_metrics(rollout.Trajectory(**tr))
    tuner, flat = heldout._scalar_metrics(m), metrics.flat_metrics(m)
    assert set(tuner) - {"failed"} <= set(metrics.METRIC_NAMES)
    for k, v in tuner.items():
        assert v == flat[k] or (math.isnan(v) and math.isnan(flat[k])), k
    assert len(set(metrics.METRIC_NAMES)) == len(metrics.METRIC_NAMES)


@pytest.mark.parametrize("pattern", PATTERNS)
def test_device_metrics_equal_numpy_metrics_in_float64(pattern):
    tr = synthetic(pattern, seed=PATTERNS.index(pattern), dtype=np.float64)
    with np.errstate(all="ignore"):
        want = metrics.flat_metrics(metrics.trajectory_metrics(rollout.Trajectory(**tr)))
    with jax.enable_x64(True):
        traj = rollout.Trajectory(**{k: jnp.asarray(v) for k, v in tr.items()})
        got = jax.device_get(jax.jit(metrics.trajectory_metrics_jax)(traj))
        assert got["force_mae_n"].dtype == np.float64
    assert _compare(got, want, X64_RTOL, 0.0) == {}


def test_device_metrics_match_numpy_in_float32_batched():
    """vmapped over a batch of the patterns, float32: within the derived tolerance."""
    trs = [synthetic(p, seed=10 + i) for i, p in enumerate(PATTERNS)]
    batch = rollout.Trajectory(**{k: np.stack([t[k] for t in trs]) for k in trs[0]})
    got = jax.device_get(jax.jit(jax.vmap(metrics.trajectory_metrics_jax))(batch))
    for i, tr in enumerate(trs):
        with np.errstate(all="ignore"):
            want = metrics.flat_metrics(metrics.trajectory_metrics(rollout.Trajectory(**tr)))
        row = {k: v[i] for k, v in got.items()}
        assert _compare(row, want, F32_RTOL, F32_ATOL) == {}, PATTERNS[i]


def test_no_contact_gives_nan_where_numpy_gives_none():
    tr = synthetic("none", seed=3)
    got = jax.device_get(jax.jit(metrics.trajectory_metrics_jax)(rollout.Trajectory(**tr)))
    for k in ("first_contact_s", "alignment_mean_deg", "alignment_max_deg",
              "force_mae_in_contact_n", "motion_mae_in_contact_x_mm", "rho_align_full_at_s"):  # fmt: skip
        assert math.isnan(got[k]), k
    assert got["contact_loss_fraction"] == 1.0 and got["lateral_force_max_n"] == 0.0


# ------------------------------------------------------------------------------------ ledger


def _books(tr: dict, S0=(24.5, 2.0)) -> passivity.PassivityLedger:
    """A ledger whose lowest / highest levels are those of the recorded traces (and the
    initial levels), flows zero: what the checks read from it."""
    z = np.float32(0.0)
    acc = [
        passivity.TankAccount(
            stored_j=z,
            released_j=z,
            discarded_j=z,
            min_j=np.float32(min(s0, np.min(S))),
            max_j=np.float32(max(s0, np.max(S))),
        )
        for S, s0 in ((tr["S_ti_j"], S0[0]), (tr["S_tf_j"], S0[1]))
    ]
    return passivity.PassivityLedger(z, z, z, z, z, *acc)


def test_ledger_row_margins_and_excess():
    """The row's margins and excess from the books' lowest and highest levels; excess only
    below the lower limit, summed over both tanks."""
    tr = synthetic("random", seed=5)
    lim = (1.0, 32.0, 1.0, 2.0)
    books = _books(tr)
    row = jax.device_get(
        jax.jit(passivity.ledger_row)(books, (tr["S_ti_j"][-1], tr["S_tf_j"][-1]), (24.5, 2.0), lim)
    )
    assert set(row) == set(passivity.LEDGER_NAMES)
    assert row["tank_impedance_initial_j"] == 24.5 and row["tank_force_final_j"] == tr["S_tf_j"][-1]
    assert row["tank_impedance_margin_low_j"] == pytest.approx(min(24.5, tr["S_ti_j"].min()) - 1.0)
    assert row["tank_force_margin_high_j"] == pytest.approx(0.0)  # S_tf starts at its 2 J max
    assert row["passivity_excess_j"] == 0.0
    low = books.replace(impedance=books.impedance.replace(min_j=np.float32(0.25)))
    row = jax.device_get(passivity.ledger_row(low, (1.0, 2.0), (24.5, 2.0), lim))
    assert row["tank_impedance_excess_j"] == pytest.approx(0.75)
    assert row["passivity_excess_j"] == pytest.approx(0.75)


# ------------------------------------------------------------------------------------ checks


def _clean() -> dict[str, np.ndarray]:
    """A trajectory in contact from sample 5 on, inside every limit."""
    n = 20
    z = lambda *s: np.zeros((n, *s), np.float32)  # noqa: E731
    R = np.broadcast_to(robot.R_0_EE_DOWN.astype(np.float32), (n, 3, 3)).copy()
    normal = z(3)
    normal[:, 2] = 1.0
    contact = np.zeros(n, bool)
    contact[5:] = True
    q = np.broadcast_to(robot.Q_READY.astype(np.float32), (n, 7)).copy()
    return dict(
        t_s=np.arange(n, dtype=np.float32) * 0.01, q=q, p_0_ee=z(3), R_0_ee=R, p_0_d=z(3),
        x_err_ee=z(6), f_ext_ee=z(6), f_true_ee=z(6), f_d_ee=z(6), rho_align=z(), rho_frc=z(),
        C=z(), theta_rad=z(), zeta=z(), S_ti_j=z() + 24.5, S_tf_j=z() + 2.0, tau_nm=z(7),
        surface_normal_0=normal, surface_height_m=z(), in_contact=contact,
        failed=np.asarray(False), fail_step=np.asarray(200, np.int32),
    )  # fmt: skip


_row = jax.jit(checks.device_row)
_LIM = checks.limits(SuccessCriteria(), make_params())


@pytest.mark.parametrize(
    ("edit", "reason"),
    [
        (lambda tr: tr["tau_nm"].__setitem__((3, 4), 12.5), "ok_torque_limits"),  # > 12 N m
        (
            lambda tr: tr["q"].__setitem__((3, 3), robot.JOINT_POS_LIMITS_RAD[3, 1] + 0.01),
            "ok_joint_limits",
        ),
        (lambda tr: tr["S_ti_j"].__setitem__(9, 32.5), "ok_tanks"),  # S_t,i max 32 J
        (lambda tr: tr["S_tf_j"].__setitem__(9, 0.9), "ok_tanks"),  # S_t,f min 1 J
        (lambda tr: tr["in_contact"].__setitem__(slice(8, 10), False), "ok_contact_held"),
        (lambda tr: tr["in_contact"].__setitem__(slice(None), False), "ok_first_contact"),
        (lambda tr: tr["p_0_ee"].__setitem__((7, 0), np.nan), "ok_no_failure"),
        (lambda tr: tr.__setitem__("failed", np.asarray(True)), "ok_no_failure"),
    ],
)
def test_success_reasons_flag_each_violation(edit, reason):
    clean = _clean()
    row = jax.device_get(_row(rollout.Trajectory(**clean, ledger=_books(clean)), _LIM))
    assert row["success"], {r: row[r] for r in checks.REASONS}
    tr = _clean()
    edit(tr)
    row = jax.device_get(_row(rollout.Trajectory(**tr, ledger=_books(tr)), _LIM))
    assert not row[reason] and not row["success"]
    if reason == "ok_tanks":
        assert row["tank_impedance_crossed"] or row["tank_force_crossed"]
    # Losing 2 of 15 contact samples (13 %) breaks "contact held" but not "first contact".
    if reason == "ok_contact_held":
        assert row["ok_first_contact"]
        assert row["contact_loss_fraction"] == pytest.approx(2 / 15)


def test_force_error_bands_split_a_slow_and_a_fast_sine():
    """0.5 Hz (amplitude 1 N) + 30 Hz (3 N) at 1 kHz over 20 s: each band's RMS is its sine's
    A / sqrt(2) times the 0.201 s boxcar's gain at that frequency (slow) or one minus it
    (fast), to the window's shrinking ends (0.1 s of 20 s) and the other sine's leak."""
    dt, L = 1e-3, 201  # samples in the centred window of 0.2 s
    t = np.arange(20_000) * dt
    f1, f2, a, b = 0.5, 30.0, 1.0, 3.0
    e = a * np.sin(2 * np.pi * f1 * t) + b * np.sin(2 * np.pi * f2 * t)
    gain = lambda f: abs(np.sin(np.pi * f * L * dt) / (L * np.sin(np.pi * f * dt)))  # noqa: E731
    mask = t >= 0.5
    bands = metrics.force_error_bands(e, mask, dt)
    np.testing.assert_allclose(bands["slow_rms_n"], a / np.sqrt(2) * gain(f1), rtol=1e-2)
    fast = np.hypot(a * (1 - gain(f1)), b * (1 - gain(f2))) / np.sqrt(2)
    np.testing.assert_allclose(bands["fast_rms_n"], fast, rtol=1e-2)
    np.testing.assert_allclose(bands["total_rms_n"], np.hypot(a, b) / np.sqrt(2), rtol=1e-2)
    assert bands["peak_hz"] == pytest.approx(f2, abs=0.1)
    assert math.isnan(metrics.force_error_bands(e, np.zeros_like(mask), dt)["slow_rms_n"])
    with pytest.raises(ValueError, match="contiguous"):
        metrics.force_error_bands(e, mask & (t < 5.0) | (t > 6.0), dt)


def test_sliding_speed_is_the_circles_r_omega_in_a_tilted_ee_frame():
    """A circle of r = 0.04 m at 2 rad/s in the x-y plane of a tilted ee frame, with a drift
    along its z that must not count: r omega, to the central difference's (omega dt)^2 / 6."""
    dt, r, w = 1e-3, 0.04, 2.0
    t = np.arange(5_000) * dt
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])  # ee frame, tilted about x
    p_ee = np.stack([r * np.sin(w * t), r * np.cos(w * t), 0.01 * t], axis=1)
    p_0 = np.array([0.5, 0.0, 0.3]) + p_ee @ R.T
    R_0 = np.broadcast_to(R, (t.size, 3, 3))
    speed = metrics.sliding_speed_m_s(p_0, R_0, t >= 0.5, dt)
    assert speed == pytest.approx(r * w, rel=1e-5)
    assert math.isnan(metrics.sliding_speed_m_s(p_0, R_0, np.zeros(t.size, bool), dt))


# ------------------------------------------------------------------------- batches, windows


def _same(a, b) -> bool:
    """Nested dicts / lists of floats equal, nan equal to nan."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def _batch(trs, shape=None):
    fields = {k: np.stack([t[k] for t in trs]) for k in trs[0]}
    if shape is not None:
        fields = {k: v.reshape(shape + v.shape[1:]) for k, v in fields.items()}
    return rollout.Trajectory(**fields)


def test_batch_metrics_equal_the_per_environment_metrics():
    """batch_metrics / batch_flat_metrics of a batched Trajectory (batch axis before time)
    are the per-slice results exactly, for (n,) and (n, m) batches; batch_metrics_jax is the
    vmapped device metrics; one environment and a batch are told apart by `failed`."""
    trs = [synthetic(p, seed=20 + i) for i, p in enumerate(PATTERNS)] + [synthetic("all", 99)]
    one = [rollout.Trajectory(**t) for t in trs]
    with np.errstate(all="ignore"):
        want = [metrics.trajectory_metrics(t) for t in one]
        got = metrics.batch_metrics(_batch(trs))
        assert _same(got, want)
        flat = metrics.batch_flat_metrics(_batch(trs))
        for i, w in enumerate(want):
            assert _same({k: v[i].item() for k, v in flat.items()}, metrics.flat_metrics(w))
        assert flat["failed"].dtype == bool and flat["force_mae_n"].shape == (6,)
        nested = metrics.batch_metrics(_batch(trs, (2, 3)))
        assert _same(nested, [want[:3], want[3:]])
        flat2 = metrics.batch_flat_metrics(_batch(trs, (2, 3)))
        np.testing.assert_array_equal(flat2["impact_peak_n"], flat["impact_peak_n"].reshape(2, 3))
    dev = jax.device_get(jax.jit(metrics.batch_metrics_jax)(_batch(trs, (2, 3))))
    ref = jax.device_get(jax.jit(jax.vmap(metrics.trajectory_metrics_jax))(_batch(trs)))
    for k, v in ref.items():
        np.testing.assert_array_equal(dev[k], v.reshape(2, 3), err_msg=k)
    with pytest.raises(metrics.MetricsInputError, match=r"batch shape \(6,\).*batch_metrics"):
        metrics.trajectory_metrics(_batch(trs))
    with pytest.raises(metrics.MetricsInputError, match="use batch_metrics"):
        metrics.trajectory_metrics_jax(_batch(trs))
    with pytest.raises(metrics.MetricsInputError, match="use trajectory_metrics"):
        metrics.batch_metrics(one[0])


def test_windows_are_arguments():
    """settle_s and aligned_rho move the settled and after-alignment windows (numpy and JAX
    alike); the defaults are SETTLE_S and ALIGNED_RHO."""
    tr = synthetic("random", seed=5, dtype=np.float64)
    traj = rollout.Trajectory(**tr)
    base = metrics.flat_metrics(metrics.trajectory_metrics(traj))
    same = metrics.trajectory_metrics(traj, settle_s=metrics.SETTLE_S, aligned_rho=0.99)
    assert _same(metrics.flat_metrics(same), base)
    m = metrics.flat_metrics(metrics.trajectory_metrics(traj, settle_s=1.0, aligned_rho=0.5))
    # by hand: after-align MAE x from the first rho_align >= 0.5; settled RMSE from 1 s on
    start = int(np.argmax(tr["rho_align"] >= 0.5))
    e_x = 1e3 * np.abs(tr["p_0_ee"][start:, 0] - tr["p_0_d"][start:, 0])
    assert m["motion_mae_after_align_x_mm"] == pytest.approx(e_x.mean(), rel=1e-12)
    assert m["rho_align_full_at_s"] == tr["t_s"][start]
    c = tr["in_contact"]
    settled = tr["t_s"] >= tr["t_s"][np.argmax(c)] + 1.0
    f_err = tr["f_ext_ee"][:, 2] - tr["rho_frc"] * tr["f_d_ee"][:, 2]
    assert m["force_rmse_settled_n"] == pytest.approx(np.sqrt(np.mean(f_err[settled] ** 2)))
    with jax.enable_x64(True):
        jt = rollout.Trajectory(**{k: jnp.asarray(v) for k, v in tr.items()})
        fn = jax.jit(lambda t: metrics.trajectory_metrics_jax(t, settle_s=1.0, aligned_rho=0.5))
        got = jax.device_get(fn(jt))
    assert _compare(got, m, X64_RTOL, 0.0) == {}
    for bad in (dict(settle_s=-1.0), dict(aligned_rho=0.0), dict(aligned_rho=1.5)):
        with pytest.raises(metrics.MetricsInputError):
            metrics.trajectory_metrics(traj, **bad)
