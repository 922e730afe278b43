"""The paper's performance metrics (Sec. III-C) from a `Trajectory`: numpy on the host
(`trajectory_metrics`, nested dict) and JAX on the device (`trajectory_metrics_jax`, the flat
names `METRIC_NAMES` that the batch rows and the tuner use), plus the tanks' ledger.

Motion: desired vs actual ee position in the base frame (paper Fig. 3b), MAE and RMSE per
axis. Contact: the true normal force's peak within SETTLE_S of the first contact (the
impact), its minimum and the RMSE of the true and measured force from SETTLE_S after the
first contact on (sampled at the trajectory's record rate). Force: the measured force along ee z (the robot's own estimate, as on the Panda) vs
the desired 15 N shaped by rho_frc (paper Fig. 3c). Both over the whole run, as the paper
reports them, and also over the samples in contact. Alignment: angle between the tool axis
(ee z) and the true surface normal (into the surface) while in contact.

One environment or a batch: `trajectory_metrics` and `trajectory_metrics_jax` take one
environment's `Trajectory` (leading time axis); a batched one (batch axes before time, as
`jax.vmap` of `rollout` or `experiment.run_batch` return it) goes to `batch_metrics` (a
list of the dicts), `batch_flat_metrics` ({name: array of the batch shape}) or
`batch_metrics_jax` (jitted, on the device). Which it is is read from `failed`, the one
field without a time axis: shape () for one environment, the batch shape otherwise.

Degenerate windows. The start is neither in contact nor aligned, and rho_align starts at 0
(Table I's rho_align(0)). While rho_align is at or below `realign_rho` the law re-aligns:
it resets the desired translation p_0_d to the actual p_0_ee every step
(`controller.realign`), so over those first seconds the motion error is zero by
construction, whatever the gains. The whole-run motion metrics (`motion_mae_*`,
`motion_rmse_*`) average those zeros in, and so does the `_in_contact` form for the contact
samples before alignment: they measure the time spent re-aligning as much as the tracking.
The tracking itself is `motion_*_after_align_*`: from when rho_align first reaches
`aligned_rho` (0.99) on (`rho_align_full_at_s`; nan if it never does). The force metrics
have the same kind of window: `*_settled_*` from `settle_s` after the first contact, past
the impact. Both windows are keyword arguments of every function here.
"""

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vaufic_jax.errors import Error

PAPER: dict[str, Any] = {
    "motion_mae_mm": [9.0, 8.0, 4.0],
    "motion_rmse_mm": [10.0, 10.0, 6.0],
    "force_mae_n": 2.0,
    "force_rmse_n": 3.0,
    "tank_impedance_j": {"max_at_most": 32.0, "min_above": 1.0},
    "tank_force_j": {"stays_at": 2.0, "min_above": 1.0},
    "duration_s": 20.0,
    "vision_fps": 3.0,
    "vision_latency_ms": 300.0,
}


SETTLE_S = 0.5  # s after the first contact: the impact window
ALIGNED_RHO = 0.99  # rho_align from which the robot counts as aligned (the after-align window)


class MetricsInputError(Error, ValueError):
    """A trajectory of the wrong form (a batch where one environment is expected, or the
    reverse) or a window setting out of range."""


def _batch_shape(traj: Any) -> tuple[int, ...]:
    """The batch shape of a `Trajectory`: `failed`'s (it has no time axis)."""
    return tuple(np.shape(traj.failed))


def _check_windows(settle_s: float, aligned_rho: float) -> None:
    if not (isinstance(settle_s, int | float) and math.isfinite(settle_s) and settle_s >= 0):
        raise MetricsInputError(f"settle_s must be a finite number >= 0 s, got {settle_s!r}")
    if not (isinstance(aligned_rho, int | float) and 0 < aligned_rho <= 1):
        raise MetricsInputError(f"aligned_rho must be in (0, 1], got {aligned_rho!r}")


def _one(traj: Any, where: str) -> None:
    shape = _batch_shape(traj)
    if shape:
        raise MetricsInputError(
            f"{where} takes one environment's trajectory; this one has batch shape {shape} "
            "(failed has no time axis): use batch_metrics / batch_flat_metrics / "
            "batch_metrics_jax"
        )


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    c = np.linalg.norm(np.cross(a, b), axis=-1)
    return np.degrees(np.arctan2(c, np.sum(a * b, axis=-1)))


def _mae_rmse(e: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    if e.shape[axis] == 0:
        nan = np.full(np.delete(e.shape, axis), np.nan)
        return nan, nan
    return np.mean(np.abs(e), axis=axis), np.sqrt(np.mean(e**2, axis=axis))


def settled_mask(t_s: np.ndarray, in_contact: np.ndarray, settle_s: float = SETTLE_S) -> np.ndarray:
    """(n,) bool: the samples from settle_s [s] after the first contact on (none without one);
    t_s (n,) s, in_contact (n,) bool."""
    contact = np.asarray(in_contact).astype(bool)
    if not contact.any():
        return np.zeros(contact.shape, bool)
    return t_s >= t_s[np.argmax(contact)] + settle_s


def trajectory_metrics(
    traj: Any,
    *,
    force_axis: int = 2,
    settle_s: float = SETTLE_S,
    aligned_rho: float = ALIGNED_RHO,
) -> dict[str, Any]:
    """Metrics of one environment's trajectory (arrays with leading time axis (n_rec, ...)),
    as a nested dict (lists per axis x, y, z; mm, N, J, deg, s). A batched trajectory
    raises MetricsInputError naming `batch_metrics`.

    settle_s [s]: the force's settled window starts this long after the first contact (the
      impact window is the time before it). aligned_rho: the after-alignment motion window
      starts where rho_align first reaches it. The whole-run and in-contact motion metrics
      are degenerate over the re-alignment at the start (module docstring): the error is
      zero there by construction; read `motion_*_after_align_mm` for the tracking.
    """
    _one(traj, "trajectory_metrics")
    _check_windows(settle_s, aligned_rho)
    tr = {k: np.asarray(v) for k, v in vars(traj).items() if k != "ledger"}
    contact = tr["in_contact"].astype(bool)
    first = int(np.argmax(contact)) if contact.any() else len(contact)

    e_mm = 1e3 * (tr["p_0_ee"] - tr["p_0_d"])  # (n, 3)
    mae, rmse = _mae_rmse(e_mm)
    mae_c, rmse_c = _mae_rmse(e_mm[contact])
    # After the start-up: from when rho_align first reaches 0.99 (full stiffness).
    aligned = tr["rho_align"] >= aligned_rho
    t_aligned = float(tr["t_s"][np.argmax(aligned)]) if aligned.any() else None
    mae_a, rmse_a = _mae_rmse(e_mm[np.cumsum(aligned) > 0])

    f_des = tr["rho_frc"] * tr["f_d_ee"][:, force_axis]
    f_err = tr["f_ext_ee"][:, force_axis] - f_des
    f_err_true = tr["f_true_ee"][:, force_axis] - f_des
    fmae, frmse = _mae_rmse(f_err)
    fmae_c, frmse_c = _mae_rmse(f_err[contact])
    ftmae, ftrmse = _mae_rmse(f_err_true)
    settled = settled_mask(tr["t_s"], contact, settle_s)
    impact = (np.arange(len(contact)) >= first) & ~settled
    f_n_true = tr["f_true_ee"][:, force_axis]

    tool_z = tr["R_0_ee"][:, :, 2]
    align = _angle_deg(tool_z, -tr["surface_normal_0"])[contact]
    lateral = np.linalg.norm(tr["f_true_ee"][:, :2], axis=-1)[contact]
    after = contact[first:]
    return {
        "motion_mae_mm": mae.tolist(),
        "motion_rmse_mm": rmse.tolist(),
        "motion_mae_in_contact_mm": mae_c.tolist(),
        "motion_rmse_in_contact_mm": rmse_c.tolist(),
        "rho_align_full_at_s": t_aligned,
        "motion_mae_after_align_mm": mae_a.tolist(),
        "motion_rmse_after_align_mm": rmse_a.tolist(),
        "force_mae_n": float(fmae),
        "force_rmse_n": float(frmse),
        "force_mae_in_contact_n": float(fmae_c),
        "force_rmse_in_contact_n": float(frmse_c),
        "force_true_mae_n": float(ftmae),
        "force_true_rmse_n": float(ftrmse),
        "force_rmse_settled_n": float(_mae_rmse(f_err[settled])[1]),
        "force_true_rmse_settled_n": float(_mae_rmse(f_err_true[settled])[1]),
        "force_true_min_settled_n": float(f_n_true[settled].min()) if settled.any() else None,
        "impact_peak_n": float(f_n_true[impact].max()) if impact.any() else None,
        "observer_error_rms_n": float(
            np.sqrt(np.mean((tr["f_ext_ee"][:, :3] - tr["f_true_ee"][:, :3]) ** 2))
        ),
        "lateral_force_max_n": float(lateral.max()) if lateral.size else 0.0,
        "tank_impedance_j": {"min": float(tr["S_ti_j"].min()), "max": float(tr["S_ti_j"].max())},
        "tank_force_j": {"min": float(tr["S_tf_j"].min()), "max": float(tr["S_tf_j"].max())},
        "duration_s": float(tr["t_s"][-1] - tr["t_s"][0] + (tr["t_s"][1] - tr["t_s"][0])),
        "first_contact_s": float(tr["t_s"][first]) if contact.any() else None,
        "contact_loss_fraction": float(1.0 - after.mean()) if after.size else 1.0,
        "alignment_error_deg": {
            "mean": float(align.mean()) if align.size else None,
            "max": float(align.max()) if align.size else None,
        },
        "rho_align": {"min": float(tr["rho_align"].min()), "max": float(tr["rho_align"].max())},
        "torque_peak_nm": np.abs(tr["tau_nm"]).max(axis=0).tolist(),
        "failed": bool(tr["failed"]),
    }


FORCE_BAND_WINDOW_S = 0.2  # the slow band's centred moving mean: first null at 5 Hz


def force_error_bands(
    f_err_n: np.ndarray, mask: np.ndarray, dt_s: float, window_s: float = FORCE_BAND_WINDOW_S
) -> dict[str, float]:
    """A force error (n,) [N] over the contiguous samples `mask` (n,) split into bands.

    slow_rms_n: RMS of the error's centred moving mean over `window_s` (a boxcar: its first
      null at 1 / window_s, 5 Hz for 0.2 s; the window shrinks at the segment's ends), the
      part a force controller tracks: the policy's force and the surface under the tool
      change on the scale of seconds (the circle at 2 rad/s: 0.3 Hz).
    fast_rms_n: RMS of the rest (error - moving mean), the chatter; total_rms_n**2 is about
      the sum of the two squares (the bands are nearly orthogonal).
    peak_hz: the frequency of the error spectrum's largest bin above 0 Hz.
    The samples must be at the physics rate (`LoopConfig.record_every = 1`): point samples
    at 100 Hz alias the height-field contact's chatter into the slow band (measured,
    docs/contact.md "Sliding chatter": 0.38 N from 100 Hz samples where 1 kHz gives 0.21 N).
    """
    idx = np.flatnonzero(mask)
    if idx.size < 2:
        nan = float("nan")
        return {"total_rms_n": nan, "slow_rms_n": nan, "fast_rms_n": nan, "peak_hz": nan}
    if np.any(np.diff(idx) != 1):
        raise ValueError("force_error_bands needs one contiguous segment of samples")
    e = np.asarray(f_err_n, float)[idx]
    half = max(round(window_s / dt_s) // 2, 0)
    c = np.concatenate([[0.0], np.cumsum(e)])
    i = np.arange(e.size)
    lo, hi = np.maximum(i - half, 0), np.minimum(i + half + 1, e.size)
    slow = (c[hi] - c[lo]) / (hi - lo)
    power = np.abs(np.fft.rfft(e)) ** 2
    freq = np.fft.rfftfreq(e.size, dt_s)
    rms = lambda x: float(np.sqrt(np.mean(x**2)))  # noqa: E731
    return {
        "total_rms_n": rms(e),
        "slow_rms_n": rms(slow),
        "fast_rms_n": rms(e - slow),
        "peak_hz": float(freq[1 + np.argmax(power[1:])]) if e.size > 2 else float("nan"),
    }


def sliding_speed_m_s(p_0_ee: np.ndarray, R_0_ee: np.ndarray, mask: np.ndarray, dt_s: float):
    """Mean tangential speed [m/s] of the ee over the samples `mask` (n,): |v_xy^ee|, the
    ee velocity (central differences of p_0_ee (n, 3), samples dt_s apart) in the ee x-y
    plane of R_0_ee (n, 3, 3). With the pad on the surface, the speed it slides at (the
    paper's circle: r omega = 0.08 m/s). NaN for fewer than 3 samples."""
    idx = np.flatnonzero(mask)
    idx = idx[(idx > 0) & (idx < len(mask) - 1)]
    if idx.size == 0:
        return float("nan")
    p = np.asarray(p_0_ee, float)
    v_0 = (p[idx + 1] - p[idx - 1]) / (2.0 * dt_s)
    v_ee = np.einsum("nji,nj->ni", np.asarray(R_0_ee, float)[idx], v_0)
    return float(np.mean(np.linalg.norm(v_ee[:, :2], axis=1)))


# ----------------------------------------------------------------------------------------------
# One set of flat metric names, and the same metrics computed on the device
#
# `flat_metrics` names the values of `trajectory_metrics` the way the tuner does
# (`alignment_mean_deg`, `motion_mae_x_mm`, `tank_impedance_min_j`, ...): one scalar per name,
# None -> nan. `trajectory_metrics_jax` computes the same scalars from one environment's
# `Trajectory` in JAX (jittable, vmap for a batch), so a batch brings back (n,) arrays only.

AXES = ("x", "y", "z")
# The flat names, in order (units last; "_in_contact", "_after_align" before the axis).
METRIC_NAMES: tuple[str, ...] = (
    *(f"motion_mae_{a}_mm" for a in AXES),
    *(f"motion_rmse_{a}_mm" for a in AXES),
    *(f"motion_mae_in_contact_{a}_mm" for a in AXES),
    *(f"motion_rmse_in_contact_{a}_mm" for a in AXES),
    "rho_align_full_at_s",
    *(f"motion_mae_after_align_{a}_mm" for a in AXES),
    *(f"motion_rmse_after_align_{a}_mm" for a in AXES),
    "force_mae_n",
    "force_rmse_n",
    "force_mae_in_contact_n",
    "force_rmse_in_contact_n",
    "force_true_mae_n",
    "force_true_rmse_n",
    "force_rmse_settled_n",
    "force_true_rmse_settled_n",
    "force_true_min_settled_n",
    "impact_peak_n",
    "observer_error_rms_n",
    "lateral_force_max_n",
    "tank_impedance_min_j",
    "tank_impedance_max_j",
    "tank_force_min_j",
    "tank_force_max_j",
    "duration_s",
    "first_contact_s",
    "contact_loss_fraction",
    "alignment_mean_deg",
    "alignment_max_deg",
    "rho_align_min",
    "rho_align_max",
    *(f"torque_peak_j{i + 1}_nm" for i in range(7)),
)


def flat_metrics(m: dict[str, Any]) -> dict[str, float]:
    """`trajectory_metrics`' dict as {METRIC_NAMES: float} (None -> nan), plus "failed"."""
    f = lambda v: float("nan") if v is None else float(v)  # noqa: E731
    out: dict[str, float] = {}
    for i, a in enumerate(AXES):
        for stat in ("mae", "rmse"):
            out[f"motion_{stat}_{a}_mm"] = f(m[f"motion_{stat}_mm"][i])
            out[f"motion_{stat}_in_contact_{a}_mm"] = f(m[f"motion_{stat}_in_contact_mm"][i])
            out[f"motion_{stat}_after_align_{a}_mm"] = f(m[f"motion_{stat}_after_align_mm"][i])
    for name in (
        "rho_align_full_at_s", "force_mae_n", "force_rmse_n", "force_mae_in_contact_n",
        "force_rmse_in_contact_n", "force_true_mae_n", "force_true_rmse_n",
        "force_rmse_settled_n", "force_true_rmse_settled_n", "force_true_min_settled_n",
        "impact_peak_n", "observer_error_rms_n", "lateral_force_max_n", "duration_s", "first_contact_s",
        "contact_loss_fraction",
    ):  # fmt: skip
        out[name] = f(m[name])
    for tank in ("impedance", "force"):
        out[f"tank_{tank}_min_j"] = f(m[f"tank_{tank}_j"]["min"])
        out[f"tank_{tank}_max_j"] = f(m[f"tank_{tank}_j"]["max"])
    out["alignment_mean_deg"] = f(m["alignment_error_deg"]["mean"])
    out["alignment_max_deg"] = f(m["alignment_error_deg"]["max"])
    out["rho_align_min"] = f(m["rho_align"]["min"])
    out["rho_align_max"] = f(m["rho_align"]["max"])
    for i, v in enumerate(m["torque_peak_nm"]):
        out[f"torque_peak_j{i + 1}_nm"] = f(v)
    out = {k: out[k] for k in METRIC_NAMES}
    out["failed"] = bool(m["failed"])
    return out


def _masked_mae_rmse(e, mask):
    """(MAE, RMSE) over the rows where mask (n,) is set, per trailing column; nan if none."""
    w = mask.reshape(mask.shape + (1,) * (e.ndim - 1))
    cnt = jnp.sum(mask)
    ez = jnp.where(w, e, 0.0)
    safe = jnp.maximum(cnt, 1)
    mae = jnp.where(cnt > 0, jnp.sum(jnp.abs(ez), axis=0) / safe, jnp.nan)
    rmse = jnp.where(cnt > 0, jnp.sqrt(jnp.sum(ez**2, axis=0) / safe), jnp.nan)
    return mae, rmse


def _max(x, axis=None):
    """max that propagates NaN as numpy's does (XLA:CPU's batched float32 max can drop it)."""
    return jnp.where(jnp.any(jnp.isnan(x), axis=axis), jnp.nan, jnp.max(x, axis=axis))


def _min(x, axis=None):
    return jnp.where(jnp.any(jnp.isnan(x), axis=axis), jnp.nan, jnp.min(x, axis=axis))


def trajectory_metrics_jax(
    traj: Any,
    *,
    force_axis: int = 2,
    settle_s: float = SETTLE_S,
    aligned_rho: float = ALIGNED_RHO,
) -> dict[str, Any]:
    """`flat_metrics(trajectory_metrics(traj))` in JAX for one environment's `Trajectory`
    (leading time axis): {METRIC_NAMES: () array} and "failed" (() bool). Jittable and
    vmappable (a batch: `batch_metrics_jax`); the float dtype follows the trajectory's
    (float64 under x64). Same formulas, with masks instead of boolean indexing: nan where the
    numpy version gives None or nan. settle_s, aligned_rho: the windows, static (as in
    `trajectory_metrics`; the motion metrics' degenerate start: module docstring)."""
    _one(traj, "trajectory_metrics_jax")
    _check_windows(settle_s, aligned_rho)
    t = traj.t_s
    n = t.shape[0]
    contact = traj.in_contact.astype(bool)
    any_contact = jnp.any(contact)
    first = jnp.where(any_contact, jnp.argmax(contact), n)
    nan = jnp.asarray(jnp.nan, t.dtype)

    e_mm = 1e3 * (traj.p_0_ee - traj.p_0_d)  # (n, 3)
    ones = jnp.ones(n, bool)
    mae, rmse = _masked_mae_rmse(e_mm, ones)
    mae_c, rmse_c = _masked_mae_rmse(e_mm, contact)
    aligned = traj.rho_align >= aligned_rho
    any_aligned = jnp.any(aligned)
    t_aligned = jnp.where(any_aligned, t[jnp.argmax(aligned)], nan)
    mae_a, rmse_a = _masked_mae_rmse(e_mm, jnp.cumsum(aligned) > 0)

    f_des = traj.rho_frc * traj.f_d_ee[:, force_axis]
    f_err = traj.f_ext_ee[:, force_axis] - f_des
    f_err_true = traj.f_true_ee[:, force_axis] - f_des
    fmae, frmse = _masked_mae_rmse(f_err, ones)
    fmae_c, frmse_c = _masked_mae_rmse(f_err, contact)
    ftmae, ftrmse = _masked_mae_rmse(f_err_true, ones)
    t_first = t[jnp.minimum(first, n - 1)]
    settled = any_contact & (t >= t_first + settle_s)
    impact = (jnp.arange(n) >= first) & ~settled
    f_n_true = traj.f_true_ee[:, force_axis]
    _, frmse_s = _masked_mae_rmse(f_err, settled)
    _, ftrmse_s = _masked_mae_rmse(f_err_true, settled)

    tool_z = traj.R_0_ee[:, :, 2]
    b = -traj.surface_normal_0
    cr = jnp.linalg.norm(jnp.cross(tool_z, b), axis=-1)
    align = jnp.degrees(jnp.arctan2(cr, jnp.sum(tool_z * b, axis=-1)))
    n_c = jnp.sum(contact)
    lateral = jnp.linalg.norm(traj.f_true_ee[:, :2], axis=-1)
    after = jnp.arange(n) >= first
    n_after = jnp.sum(after)
    obs_err = traj.f_ext_ee[:, :3] - traj.f_true_ee[:, :3]

    out: dict[str, Any] = {}
    for i, a in enumerate(AXES):
        out[f"motion_mae_{a}_mm"] = mae[i]
        out[f"motion_rmse_{a}_mm"] = rmse[i]
        out[f"motion_mae_in_contact_{a}_mm"] = mae_c[i]
        out[f"motion_rmse_in_contact_{a}_mm"] = rmse_c[i]
        out[f"motion_mae_after_align_{a}_mm"] = mae_a[i]
        out[f"motion_rmse_after_align_{a}_mm"] = rmse_a[i]
    out.update(
        rho_align_full_at_s=t_aligned,
        force_mae_n=fmae, force_rmse_n=frmse,
        force_mae_in_contact_n=fmae_c, force_rmse_in_contact_n=frmse_c,
        force_true_mae_n=ftmae, force_true_rmse_n=ftrmse,
        force_rmse_settled_n=frmse_s, force_true_rmse_settled_n=ftrmse_s,
        force_true_min_settled_n=jnp.where(
            jnp.any(settled), _min(jnp.where(settled, f_n_true, jnp.inf)), nan
        ),
        impact_peak_n=jnp.where(jnp.any(impact), _max(jnp.where(impact, f_n_true, -jnp.inf)), nan),
        observer_error_rms_n=jnp.sqrt(jnp.mean(obs_err**2)),
        lateral_force_max_n=jnp.where(n_c > 0, _max(jnp.where(contact, lateral, -jnp.inf)), 0.0),
        tank_impedance_min_j=_min(traj.S_ti_j), tank_impedance_max_j=_max(traj.S_ti_j),
        tank_force_min_j=_min(traj.S_tf_j), tank_force_max_j=_max(traj.S_tf_j),
        duration_s=t[-1] - t[0] + (t[1] - t[0]),
        first_contact_s=jnp.where(any_contact, t[jnp.minimum(first, n - 1)], nan),
        contact_loss_fraction=jnp.where(
            n_after > 0, 1.0 - jnp.sum(contact & after) / jnp.maximum(n_after, 1), 1.0
        ),
        alignment_mean_deg=jnp.where(
            n_c > 0, jnp.sum(jnp.where(contact, align, 0.0)) / jnp.maximum(n_c, 1), nan
        ),
        alignment_max_deg=jnp.where(n_c > 0, _max(jnp.where(contact, align, -jnp.inf)), nan),
        rho_align_min=_min(traj.rho_align), rho_align_max=_max(traj.rho_align),
    )  # fmt: skip
    peak = _max(jnp.abs(traj.tau_nm), axis=0)
    for i in range(peak.shape[0]):
        out[f"torque_peak_j{i + 1}_nm"] = peak[i]
    out = {k: jnp.asarray(out[k], t.dtype) for k in METRIC_NAMES}
    out["failed"] = jnp.asarray(traj.failed, bool)
    return out


# ----------------------------------------------------------------------------------------------
# A batch of environments: batch axes before the time axis (`jax.vmap` of `rollout`,
# `experiment.run_batch`), read from `failed`'s shape.


def _slice(traj: Any, i: int) -> Any:
    """Environment i along the first batch axis (every field, the ledger included)."""
    return jax.tree.map(lambda a: a[i], traj)


def batch_metrics(traj: Any, **kwargs: Any) -> list:
    """`trajectory_metrics` of each environment of a batched `Trajectory` (batch shape (n,):
    a list of n dicts; (n, m, ...): nested lists), equal to slicing by hand. kwargs: those of
    `trajectory_metrics` (force_axis, settle_s, aligned_rho). One environment's trajectory
    raises MetricsInputError naming `trajectory_metrics`."""
    shape = _batch_shape(traj)
    if not shape:
        raise MetricsInputError(
            "batch_metrics takes a batched trajectory (failed of shape (n,)); this is one "
            "environment's: use trajectory_metrics"
        )
    traj = jax.tree.map(np.asarray, traj)  # one transfer, then numpy slices
    if len(shape) == 1:
        return [trajectory_metrics(_slice(traj, i), **kwargs) for i in range(shape[0])]
    return [batch_metrics(_slice(traj, i), **kwargs) for i in range(shape[0])]


def batch_flat_metrics(traj: Any, **kwargs: Any) -> dict[str, np.ndarray]:
    """`flat_metrics` of each environment of a batched `Trajectory`, as {METRIC_NAMES and
    "failed": array of the batch shape} (float64; failed bool): the numpy metrics, per
    environment, exactly as slicing by hand gives them. kwargs as `trajectory_metrics`."""
    shape = _batch_shape(traj)
    if not shape:
        raise MetricsInputError(
            "batch_flat_metrics takes a batched trajectory (failed of shape (n,)); this is one "
            "environment's: use flat_metrics(trajectory_metrics(traj))"
        )
    traj = jax.tree.map(np.asarray, traj)
    rows = [
        flat_metrics(trajectory_metrics(jax.tree.map(lambda a, ix=ix: a[ix], traj), **kwargs))
        for ix in np.ndindex(*shape)
    ]
    return {
        k: np.asarray([r[k] for r in rows], bool if k == "failed" else np.float64).reshape(shape)
        for k in (*METRIC_NAMES, "failed")
    }


def batch_metrics_jax(traj: Any, **kwargs: Any) -> dict[str, jax.Array]:
    """`trajectory_metrics_jax` vmapped over every batch axis of a batched `Trajectory`:
    {METRIC_NAMES and "failed": array of the batch shape}, jittable (wrap in `jax.jit` with
    the kwargs closed over). kwargs as `trajectory_metrics_jax`."""
    shape = _batch_shape(traj)
    if not shape:
        raise MetricsInputError(
            "batch_metrics_jax takes a batched trajectory (failed of shape (n,)); this is one "
            "environment's: use trajectory_metrics_jax"
        )
    fn = lambda tr: trajectory_metrics_jax(tr, **kwargs)  # noqa: E731
    for _ in shape:
        fn = jax.vmap(fn)
    return fn(traj)
