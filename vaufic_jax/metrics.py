"""The paper's performance metrics (Sec. III-C) from a `Trajectory` (numpy, host side).

Motion: desired vs actual ee position in the base frame (paper Fig. 3b), MAE and RMSE per
axis. Contact: the true normal force's peak within SETTLE_S of the first contact (the
impact), its minimum and the RMSE of the true and measured force from SETTLE_S after the
first contact on (sampled at the trajectory's record rate). Force: the measured force along ee z (the robot's own estimate, as on the Panda) vs
the desired 15 N shaped by rho_frc (paper Fig. 3c). Both over the whole run, as the paper
reports them, and also over the samples in contact. Alignment: angle between the tool axis
(ee z) and the true surface normal (into the surface) while in contact.
"""

from typing import Any

import numpy as np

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


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    c = np.linalg.norm(np.cross(a, b), axis=-1)
    return np.degrees(np.arctan2(c, np.sum(a * b, axis=-1)))


def _mae_rmse(e: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    if e.shape[axis] == 0:
        nan = np.full(np.delete(e.shape, axis), np.nan)
        return nan, nan
    return np.mean(np.abs(e), axis=axis), np.sqrt(np.mean(e**2, axis=axis))


def trajectory_metrics(traj: Any, *, force_axis: int = 2) -> dict[str, Any]:
    """Metrics of one environment's trajectory (arrays with leading time axis)."""
    tr = {k: np.asarray(v) for k, v in vars(traj).items()}
    contact = tr["in_contact"].astype(bool)
    first = int(np.argmax(contact)) if contact.any() else len(contact)

    e_mm = 1e3 * (tr["p_0_ee"] - tr["p_0_d"])  # (n, 3)
    mae, rmse = _mae_rmse(e_mm)
    mae_c, rmse_c = _mae_rmse(e_mm[contact])
    # After the start-up: from when rho_align first reaches 0.99 (full stiffness).
    aligned = tr["rho_align"] >= 0.99
    t_aligned = float(tr["t_s"][np.argmax(aligned)]) if aligned.any() else None
    mae_a, rmse_a = _mae_rmse(e_mm[np.cumsum(aligned) > 0])

    f_des = tr["rho_frc"] * tr["f_d_ee"][:, force_axis]
    f_err = tr["f_ext_ee"][:, force_axis] - f_des
    f_err_true = tr["f_true_ee"][:, force_axis] - f_des
    fmae, frmse = _mae_rmse(f_err)
    fmae_c, frmse_c = _mae_rmse(f_err[contact])
    ftmae, ftrmse = _mae_rmse(f_err_true)
    settled = tr["t_s"] >= (tr["t_s"][first] + SETTLE_S if contact.any() else np.inf)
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
