"""The smooth pad-surface contact (vaufic_jax.contact.smooth) in plain float64 numpy.

    surface_height_gradient(S, x, y) -> (h, (dh/dx, dh/dy))     the surface of scenes.surfaces
    contact_wrench_on_robot_0(C, S, p_0_ee, R_0_ee, v_0_ee) -> (6,)

S is the surface as a dict of float64 scalars (numpy_controller.as_float64_dict of a
`Surface`), C the contact parameters as a dict (`dataclasses.asdict(SmoothContactParams())`).
Written again from the formulas in the docstrings of `scenes/surfaces.py` and
`vaufic_jax/contact/smooth.py`, with hand-derived gradients (no autodiff), so that the
reference loop checks the MJX loop's contact and surface code rather than reusing it. Imports
nothing from the library.
"""

from __future__ import annotations

from typing import Any

import numpy as np

P_0_SURFACE = np.array([0.55, 0.0, 0.0])  # surface-frame origin in the base frame, m
NEVER_PULL_WIDTH = 0.01


def _softplus(x: float, width: float) -> float:
    return width * np.logaddexp(0.0, x / width)


def surface_height_gradient(
    S: dict[str, Any], x: np.ndarray, y: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Height h (n,) m above the table and its gradient (n, 2) at surface-frame points
    x, y (n,) m."""
    f = {k: float(v) for k, v in S.items()}
    x, y = np.asarray(x, float), np.asarray(y, float)
    h = f["offset_m"] + f["tilt_dhdx"] * x + f["tilt_dhdy"] * y
    gx = np.full_like(x, f["tilt_dhdx"])
    gy = np.full_like(y, f["tilt_dhdy"])
    a, lam, ph = f["sin_x_amp_m"], f["sin_x_wavelength_m"], f["sin_x_phase_rad"]
    h = h + a * np.sin(2.0 * np.pi * x / lam + ph)
    gx = gx + a * np.cos(2.0 * np.pi * x / lam + ph) * 2.0 * np.pi / lam
    a, lam, ph = f["sin_y_amp_m"], f["sin_y_wavelength_m"], f["sin_y_phase_rad"]
    h = h + a * np.sin(2.0 * np.pi * y / lam + ph)
    gy = gy + a * np.cos(2.0 * np.pi * y / lam + ph) * 2.0 * np.pi / lam
    # Cylinder: arc kappa d^2 / (1 + sqrt(1 - kappa^2 d^2)) for |d| <= w, tangent beyond;
    # dh/dd = kappa d / sqrt(1 - kappa^2 d^2) on the arc (its slope at d = +-w beyond).
    kap, th, w = f["cyl_kappa_1pm"], f["cyl_axis_angle_rad"], f["cyl_half_width_m"]
    d = -(x - f["cyl_x_m"]) * np.sin(th) + (y - f["cyl_y_m"]) * np.cos(th)
    dc = np.clip(d, -w, w)
    root = np.sqrt(1.0 - (kap * dc) ** 2)
    h = h + kap * dc**2 / (1.0 + root) + kap * dc / root * (d - dc)
    slope = kap * dc / root
    gx, gy = gx - slope * np.sin(th), gy + slope * np.cos(th)
    # Gaussian bump.
    dx, dy = x - f["bump_x_m"], y - f["bump_y_m"]
    sig2 = f["bump_sigma_m"] ** 2
    e = f["bump_amp_m"] * np.exp(-(dx * dx + dy * dy) / (2.0 * sig2))
    h, gx, gy = h + e, gx - e / sig2 * dx, gy - e / sig2 * dy
    # Saddle.
    k, sx, sy = f["saddle_coef_1pm"], f["saddle_x_m"], f["saddle_y_m"]
    h, gx, gy = h + k * (x - sx) * (y - sy), gx + k * (y - sy), gy + k * (x - sx)
    # Edge: H (1 - tanh(d / w)) / 2 along u = (cos, sin)(angle).
    ca, sa = np.cos(f["step_angle_rad"]), np.sin(f["step_angle_rad"])
    t = np.tanh((x * ca + y * sa - f["step_pos_m"]) / f["step_width_m"])
    dh_ds = -0.5 * f["step_height_m"] * (1.0 - t * t) / f["step_width_m"]
    h = h + 0.5 * f["step_height_m"] * (1.0 - t)
    return h, np.stack([gx + dh_ds * ca, gy + dh_ds * sa], axis=-1)


def pad_points_ee(C: dict[str, Any]) -> np.ndarray:
    """(n, 3): the centre and a ring of n - 1 points at pad_radius_m, ee frame."""
    n_ring = int(C["n_points"]) - 1
    a = 2.0 * np.pi * np.arange(n_ring) / n_ring
    ring = float(C["pad_radius_m"]) * np.stack([np.cos(a), np.sin(a), np.zeros(n_ring)], -1)
    return np.vstack([np.zeros((1, 3)), ring])


def contact_wrench_on_robot_0(
    C: dict[str, Any],
    S: dict[str, Any],
    p_0_ee: np.ndarray,
    R_0_ee: np.ndarray,
    v_0_ee: np.ndarray,
) -> np.ndarray:
    """Wrench (6,) [N; N m about the ee point] ON the robot, base frame, from the pad face
    pressed on the surface (contact.smooth's law, point by point)."""
    k_i = float(C["stiffness_n_m"]) / int(C["n_points"])
    w, beta = float(C["activation_width_m"]), float(C["hc_damping_s_m"])
    mu, v_s = float(C["friction_mu"]), float(C["slip_reg_m_s"])
    r = pad_points_ee(C) @ R_0_ee.T  # (n, 3) lever arms, base frame
    p = p_0_ee + r
    v = v_0_ee[:3] + np.cross(v_0_ee[3:], r)
    h, g = surface_height_gradient(S, p[:, 0] - P_0_SURFACE[0], p[:, 1] - P_0_SURFACE[1])
    n = np.column_stack([-g, np.ones(len(h))]) / np.sqrt(1.0 + (g * g).sum(1))[:, None]
    delta = (P_0_SURFACE[2] + h - p[:, 2]) * n[:, 2]
    v_n = (n * v).sum(1)
    f_n = k_i * _softplus(delta, w) * _softplus(1.0 - beta * v_n, NEVER_PULL_WIDTH)
    v_t = v - v_n[:, None] * n
    f = f_n[:, None] * n - (mu * f_n / np.sqrt((v_t * v_t).sum(1) + v_s**2))[:, None] * v_t
    return np.concatenate([f.sum(0), np.cross(r, f).sum(0)])
