"""The contact models' surface geometry in plain float64 numpy: the smooth pad-surface contact
(vaufic_jax.contact.smooth) and the closest points of the "mujoco_analytic" contact.

    surface_height_derivatives(S, x, y) -> (h, grad h, Hessian h)   the surface of scenes.surfaces
    penetration_and_gradient(S, p_0) -> (delta, grad delta)
    closest_point_0(S, p_0, n_iter) -> (foot, normal)    the "mujoco_analytic" contact's planes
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


def surface_height_derivatives(
    S: dict[str, Any], x: np.ndarray, y: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """At surface-frame points x, y (n,) m: height h (n,) m above the table, its gradient
    (n, 2) and Hessian (n, 2, 2) 1/m, each term differentiated by hand."""
    f = {k: float(v) for k, v in S.items()}
    x, y = np.asarray(x, float), np.asarray(y, float)
    zero = np.zeros_like(x)
    h = f["offset_m"] + f["tilt_dhdx"] * x + f["tilt_dhdy"] * y
    g = np.stack([zero + f["tilt_dhdx"], zero + f["tilt_dhdy"]], -1)
    H = np.zeros((*x.shape, 2, 2))
    for j, u in ((0, x), (1, y)):
        name = "xy"[j]
        a, lam, ph = (
            f[f"sin_{name}_amp_m"],
            f[f"sin_{name}_wavelength_m"],
            f[f"sin_{name}_phase_rad"],
        )
        c = 2.0 * np.pi / lam
        h = h + a * np.sin(c * u + ph)
        g[..., j] += a * c * np.cos(c * u + ph)
        H[..., j, j] += -a * c * c * np.sin(c * u + ph)
    # Cylinder: arc kappa d^2 / (1 + sqrt(1 - kappa^2 d^2)) for |d| <= w, tangent beyond;
    # h'(d) = kappa d / sqrt(1 - kappa^2 d^2), h''(d) = kappa / (1 - kappa^2 d^2)^1.5 on the
    # arc and 0 beyond; d changes along u = (-sin, cos)(axis angle).
    kap, th, w = f["cyl_kappa_1pm"], f["cyl_axis_angle_rad"], f["cyl_half_width_m"]
    u = np.array([-np.sin(th), np.cos(th)])
    d = (x - f["cyl_x_m"]) * u[0] + (y - f["cyl_y_m"]) * u[1]
    dc = np.clip(d, -w, w)
    root = np.sqrt(1.0 - (kap * dc) ** 2)
    h = h + kap * dc**2 / (1.0 + root) + kap * dc / root * (d - dc)
    g = g + (kap * dc / root)[..., None] * u
    on_arc = np.abs(d) < w
    H = H + np.where(on_arc, kap / root**3, 0.0)[..., None, None] * np.outer(u, u)
    # Gaussian bump: e = A exp(-r^2 / (2 s^2)); grad = -e r / s^2, H = e (r r^T / s^4 - I / s^2).
    r = np.stack([x - f["bump_x_m"], y - f["bump_y_m"]], -1)
    sig2 = f["bump_sigma_m"] ** 2
    e = f["bump_amp_m"] * np.exp(-(r * r).sum(-1) / (2.0 * sig2))
    h = h + e
    g = g - (e / sig2)[..., None] * r
    H = H + e[..., None, None] * (r[..., :, None] * r[..., None, :] / sig2**2 - np.eye(2) / sig2)
    # Saddle k (x - x_s)(y - y_s).
    k = f["saddle_coef_1pm"]
    h = h + k * (x - f["saddle_x_m"]) * (y - f["saddle_y_m"])
    g = g + k * np.stack([y - f["saddle_y_m"], x - f["saddle_x_m"]], -1)
    H = H + k * np.array([[0.0, 1.0], [1.0, 0.0]])
    # Edge: H_s (1 - tanh(s / w)) / 2, s along e_s = (cos, sin)(angle):
    # dh/ds = -H_s (1 - t^2) / (2 w), d2h/ds2 = H_s t (1 - t^2) / w^2.
    e_s = np.array([np.cos(f["step_angle_rad"]), np.sin(f["step_angle_rad"])])
    ws, hs = f["step_width_m"], f["step_height_m"]
    t = np.tanh((x * e_s[0] + y * e_s[1] - f["step_pos_m"]) / ws)
    h = h + 0.5 * hs * (1.0 - t)
    g = g + (-0.5 * hs * (1.0 - t * t) / ws)[..., None] * e_s
    H = H + (hs * t * (1.0 - t * t) / ws**2)[..., None, None] * np.outer(e_s, e_s)
    return h, g, H


def penetration_and_gradient(S: dict[str, Any], p_0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """delta = (h - z) n_z (n,) m at base-frame points p_0 (n, 3) and its gradient (n, 3):
    d delta / d(x, y) = n_z grad h - (h - z) n_z^3 H grad h, d delta / dz = -n_z."""
    h, g, H = surface_height_derivatives(S, p_0[:, 0] - P_0_SURFACE[0], p_0[:, 1] - P_0_SURFACE[1])
    gap = P_0_SURFACE[2] + h - p_0[:, 2]
    n_z = 1.0 / np.sqrt(1.0 + (g * g).sum(-1))
    d_xy = n_z[:, None] * g - (gap * n_z**3)[:, None] * np.einsum("nij,nj->ni", H, g)
    return gap * n_z, np.column_stack([d_xy, -n_z])


def closest_point_0(
    S: dict[str, Any], p_0: np.ndarray, n_iter: int
) -> tuple[np.ndarray, np.ndarray]:
    """(the surface points nearest base-frame points p_0 (n, 3), the upward unit normals there
    (n, 3)): `n_iter` steps of x <- (p - ((p - s(x)) . n(x)) n(x))_xy from x = p_xy, the
    fixed-point iteration of scenes.surfaces.closest_point_0."""

    def point_and_normal(xy):
        h, g, _ = surface_height_derivatives(S, xy[:, 0], xy[:, 1])
        n = np.column_stack([-g, np.ones(len(h))]) / np.sqrt(1.0 + (g * g).sum(1))[:, None]
        return np.column_stack([xy, h]) + P_0_SURFACE, n

    foot, n = point_and_normal(p_0[:, :2] - P_0_SURFACE[:2])
    for _ in range(n_iter):
        e = ((p_0 - foot) * n).sum(1)
        foot, n = point_and_normal((p_0 - e[:, None] * n)[:, :2] - P_0_SURFACE[:2])
    return foot, n


def joint_stop_torque(
    C: dict[str, Any], q: np.ndarray, qd: np.ndarray, q_range: np.ndarray
) -> np.ndarray:
    """The smooth joint stops (7,) N m beyond q_range (7, 2): k w log(1 + e^(excess / w))
    against the excess, and c qd / (1 + e^(-excess / w)) against the motion."""
    w = float(C["joint_stop_width_rad"])
    k, c = float(C["joint_stop_stiffness_nm_rad"]), float(C["joint_stop_damping_nms_rad"])
    over, under = (q - q_range[:, 1]) / w, (q_range[:, 0] - q) / w
    spring = k * w * (np.logaddexp(0.0, under) - np.logaddexp(0.0, over))
    gate = 1.0 / (1.0 + np.exp(-over)) + 1.0 / (1.0 + np.exp(-under))
    return spring - c * gate * qd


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
    c_max_i = float(C["max_damping_n_s_m"]) / int(C["n_points"])
    r = pad_points_ee(C) @ R_0_ee.T  # (n, 3) lever arms, base frame
    p = p_0_ee + r
    v = v_0_ee[:3] + np.cross(v_0_ee[3:], r)
    delta, grad = penetration_and_gradient(S, p)
    rate = (grad * v).sum(1)
    # Damping along grad delta, k_i d beta |grad|^2, softly capped at c_max_i:
    # beta_i = beta (1 + (c / c_max_i)^8)^(-1/8).
    c = k_i * _softplus(delta, w) * beta * (grad * grad).sum(1)
    beta_i = beta * (1.0 + (c / c_max_i) ** 8) ** -0.125
    F_n = (k_i * _softplus(delta, w) * _softplus(1.0 + beta_i * rate, NEVER_PULL_WIDTH))[
        :, None
    ] * -grad
    f_n = np.linalg.norm(F_n, axis=1)
    n = -grad / np.linalg.norm(grad, axis=1)[:, None]
    v_t = v - (n * v).sum(1)[:, None] * n
    f = F_n - (mu * f_n / np.sqrt((v_t * v_t).sum(1) + v_s**2))[:, None] * v_t
    return np.concatenate([f.sum(0), np.cross(r, f).sum(0)])
