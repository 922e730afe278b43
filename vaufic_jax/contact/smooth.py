"""A smooth, differentiable, passive pad-surface contact against the scene's analytic surface.

This model replaces MuJoCo's constraint solver altogether (`prepare` switches its contacts
and joint limits off, so MJX solves nothing): the pad-surface contact below, and smooth
joint stops (`joint_stop_torque`). Why no solver at all: with no constraint active, MJX's
single Newton iteration searches along a direction that is zero up to rounding, and its
line search divides by the direction's curvature (solver._linesearch: alpha = -deriv_0 /
deriv_1); the forward value survives, but reverse mode returns NaN (measured: the paper's
experiment, smooth law, NaN gradients from 3 s on, at a varying ~10 % of the steps).

The pad's face, N points
in the ee frame, is pressed against the true surface h(x, y) of `scenes.surfaces` (not the
height-field grid) by a penalty force, applied to the robot through MJX's
`qfrc_applied = J_ee^T w` (docs/contact.md has the derivations and measurements). Per point
p_i with velocity v_i:

    delta_i(p)  = (h(x, y) - z) n_z(x, y)             penetration along the surface normal
                                                      (m): the distance to the tangent plane
                                                      below p, exact for a plane
    d_i         = w softplus(delta_i / w)             C-infinity activation of width w
    rate_i      = grad delta_i . v_i                  d delta_i / dt (m/s)
    c_i         = k_i d_i beta |grad delta_i|^2       the point's damping (N s/m)
    beta_i      = beta s(c_i / c_max,i)               s(b) = (1 + b^8)^(-1/8): c_i capped,
                                                      smoothly, at c_max,i = c_max / N
    F_n,i       = k_i d_i softplus_e(1 + beta_i rate_i) (-grad delta_i)
                                                      Hunt-Crossley: damping grows with the
                                                      penetration, and it never pulls
                                                      (softplus_e: max(., 0) smoothed, e = 0.01)
    F_t,i       = -mu |F_n,i| v_t,i / sqrt(|v_t,i|^2 + v_s^2)   regularised Coulomb friction,
                                                      v_t,i = v_i without its part along F_n,i
    w_0         = sum_i [F_i ; (p_i - p_ee) x F_i],   F_i = F_n,i + F_t,i

-grad delta is the surface normal n up to O(delta x curvature) (below 1 % here). Taking the
force along -grad delta rather than n makes the elastic part exactly conservative: it is
-grad of the potential U = sum_i k_i int d(delta) d delta, so over any closed motion the
contact only dissipates (damping -k d beta_i rate^2 <= 0, friction -mu |F_n| |v_t|^2 / ... <=
0); the damping's cap only scales beta_i >= 0, so it keeps both properties.

w_0 is the wrench ON the robot at the ee point (base frame); the loop's ground truth is -w_0
(by the robot on the surface), and the robot's momentum observer senses it through the
dynamics, as it senses MuJoCo's constraint force in the "mujoco" model.

Choices (the numbers are the defaults of `SmoothContactParams`, measured in docs/contact.md):
- k: total normal stiffness 24 kN/m, split evenly over the points. Today's compliant MuJoCo
  pad (solref 0.03 1, solimp 0.3 0.9 0.004) settles at 0.63 mm compression under 15 N on a
  flat surface (C and MJX alike); 15 N / 24 kN/m = 0.625 mm.
- w = 0.1 mm: the force at zero penetration is k w ln 2 = 1.7 N and falls to 0.1 N at
  0.3 mm clearance, so gradients see contact a fraction of a millimetre early while the
  static compression moves by under 1 %.
- beta = 20 s/m: at the 15 N static load the damping is k d beta = 300 N s/m, about the
  critical damping 2 sqrt(k m) of the pad against the arm's 1-9 kg Cartesian inertia.
- c_max = 740 N s/m: the loop integrates the contact force explicitly (semi-implicit Euler,
  dt = 1 ms), which damps a velocity-proportional force c v stably only while c dt / m < 2;
  with the smallest Cartesian mass m_min = 0.74 kg (the start pose) c_max = m_min / dt keeps
  a factor 2 of margin. Uncapped, k d beta grows with the penetration: a pad pushed 5-7 mm
  into a step's wall (4 points) reached ~1500 N s/m, and the normal force flipped between
  30 and 300 N on alternate steps until the joint speeds blew up (docs/contact.md, "Deep
  penetration"). At the static load each point's c_i = 43 N s/m of c_max,i = 106: the cap
  changes it by 1e-4 relative; it acts in the first touch's impact (impact peaks ~16 %
  lower, measured in docs/contact.md).
- mu = 0.5, as the MuJoCo pairs (the paper's high-friction part).
- v_s = 10 mm/s: below v_s the friction is viscous with slope mu F_n / v_s. Semi-implicit
  Euler keeps the slip from flipping sign each step only while that slope times dt stays
  below the smallest Cartesian mass (0.74 kg at the start pose): v_s >= mu F_n dt / m_min
  = 10 mm/s at 15 N. At the policy's ~80 mm/s wiping speed friction is 99 % of Coulomb's.
- The pad face: a centre point and a ring of n_points - 1 points at pad_radius_m = 20 mm in
  the contact plane (ee z = 0). A tilted pad feels a restoring moment from the ring; the
  patch is continuous as the pad slides because the surface is.
- Joint stops: beyond each joint's range a spring k_q = 500 N m/rad with a softplus
  activation of width 0.01 rad and a damper c_q = 5 N m s/rad gated by the same activation's
  slope: passive (a potential plus dissipation), stiff enough to hold the arm's 87 N m motors
  within 0.2 rad, and explicit-Euler stable on the Panda's distal links (inertia >= 0.01 kg
  m^2: sqrt(k_q / I) dt = 0.22, c_q dt / I = 0.5).
"""

from __future__ import annotations

import copy
import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from vaufic_jax.contact.types import ContactConfigError
from vaufic_jax.scenes import surfaces


@dataclasses.dataclass(frozen=True)
class SmoothContactParams:
    """Static parameters of the smooth contact (module docstring: why these values).

    stiffness_n_m: total normal stiffness of the pad, N/m (each point gets 1 / n_points).
    activation_width_m: softplus width w of the penetration, m.
    hc_damping_s_m: Hunt-Crossley beta, s/m.
    friction_mu: Coulomb coefficient.
    slip_reg_m_s: regularising slip speed v_s, m/s.
    n_points: points of the pad face (centre + ring of n_points - 1), >= 4.
    pad_radius_m: radius of the ring, m.
    joint_stop_*: the joint stops beyond each joint's range (N m/rad, rad, N m s/rad).
    max_damping_n_s_m: c_max, the soft cap on the pad's total normal damping, N s/m (each
      point's is capped at c_max / n_points).
    """

    stiffness_n_m: float = 24_000.0
    activation_width_m: float = 1e-4
    hc_damping_s_m: float = 20.0
    friction_mu: float = 0.5
    slip_reg_m_s: float = 0.01
    n_points: int = 7
    pad_radius_m: float = 0.02
    joint_stop_stiffness_nm_rad: float = 500.0
    joint_stop_width_rad: float = 0.01
    joint_stop_damping_nms_rad: float = 5.0
    max_damping_n_s_m: float = 740.0

    def validate(self) -> SmoothContactParams:
        positive = {
            "stiffness_n_m": self.stiffness_n_m,
            "activation_width_m": self.activation_width_m,
            "slip_reg_m_s": self.slip_reg_m_s,
            "pad_radius_m": self.pad_radius_m,
            "joint_stop_stiffness_nm_rad": self.joint_stop_stiffness_nm_rad,
            "joint_stop_width_rad": self.joint_stop_width_rad,
            "max_damping_n_s_m": self.max_damping_n_s_m,
        }
        for name, v in positive.items():
            if not (math.isfinite(v) and v > 0):
                raise ContactConfigError(f"{name} must be a finite number > 0, got {v!r}")
        nonneg = (
            ("hc_damping_s_m", self.hc_damping_s_m),
            ("friction_mu", self.friction_mu),
            ("joint_stop_damping_nms_rad", self.joint_stop_damping_nms_rad),
        )
        for name, v in nonneg:
            if not (math.isfinite(v) and v >= 0):
                raise ContactConfigError(f"{name} must be a finite number >= 0, got {v!r}")
        if isinstance(self.n_points, bool) or not isinstance(self.n_points, int):
            raise ContactConfigError(f"n_points must be an int, got {self.n_points!r}")
        if self.n_points < 4:
            raise ContactConfigError(
                f"n_points must be >= 4 (a centre and a ring of 3 feel moments about both "
                f"tool axes), got {self.n_points}"
            )
        return self


DEFAULT_PARAMS = SmoothContactParams()
_NEVER_PULL_WIDTH = 0.01  # e of softplus_e(1 + beta ddelta): dimensionless


def pad_points_ee(params: SmoothContactParams) -> jax.Array:
    """The pad face's points in the ee frame, (n_points, 3) m: the centre, then a ring."""
    n_ring = params.n_points - 1
    a = 2.0 * jnp.pi * jnp.arange(n_ring) / n_ring
    ring = params.pad_radius_m * jnp.stack([jnp.cos(a), jnp.sin(a), jnp.zeros_like(a)], -1)
    return jnp.concatenate([jnp.zeros((1, 3)), ring], axis=0)


def _softplus(x: jax.Array, width: float) -> jax.Array:
    return width * jax.nn.softplus(x / width)


def damping_cap(b: jax.Array) -> jax.Array:
    """s(b) = (1 + b^8)^(-1/8) for b >= 0: ~1 below b = 1/2 (1e-3 at b = 0.42), ~1 / b above 2,
    so s(b) b, the capped damping over c_max, rises to 1 smoothly. Both branches are finite
    for every b (no NaN gradient)."""
    lo, hi = jnp.minimum(b, 1.0), jnp.maximum(b, 1.0)
    return jnp.where(b <= 1.0, (1.0 + lo**8) ** -0.125, (1.0 + hi**-8) ** -0.125 / hi)


def _penetration(surface: surfaces.Surface, p_0: jax.Array) -> jax.Array:
    """delta(p) (): the distance of base-frame p_0 (3,) below the surface's tangent plane at
    the point under it, m (negative: clearance)."""
    h, g = surfaces.height_and_gradient_0(surface, p_0)
    return (h - p_0[2]) * jax.lax.rsqrt(1.0 + g @ g)


@dataclasses.dataclass(frozen=True)
class PointForces:
    """Per point of the pad (leading axis n_points): what the contact law computed."""

    p_0: jax.Array  # (n, 3) point positions, base frame, m
    normal_0: jax.Array  # (n, 3) unit -grad delta: the upward surface normal to O(delta kappa)
    penetration_m: jax.Array  # (n,) delta (negative: clearance)
    f_n: jax.Array  # (n,) normal force magnitude |F_n,i|, N
    f_0: jax.Array  # (n, 3) total force on the robot at each point, base frame, N


jax.tree_util.register_dataclass(
    PointForces, data_fields=["p_0", "normal_0", "penetration_m", "f_n", "f_0"], meta_fields=[]
)


def point_forces(
    params: SmoothContactParams,
    surface: surfaces.Surface,
    p_0_ee: jax.Array,
    R_0_ee: jax.Array,
    v_0_ee: jax.Array,
) -> PointForces:
    """The contact law (module docstring) at each pad point, from the ee pose p_0_ee (3,),
    R_0_ee (3, 3) and twist v_0_ee (6,) = [v; omega] of the ee point, base frame."""
    r_0 = pad_points_ee(params).astype(p_0_ee.dtype) @ R_0_ee.T  # (n, 3) lever arms
    p_0 = p_0_ee + r_0
    v_0 = v_0_ee[:3] + jnp.cross(v_0_ee[3:], r_0)  # (n, 3)
    delta, grad = jax.vmap(jax.value_and_grad(_penetration, argnums=1), (None, 0))(surface, p_0)
    d = _softplus(delta, params.activation_width_m)
    rate = jnp.sum(grad * v_0, axis=-1)  # (n,) d delta / dt
    k_i = params.stiffness_n_m / params.n_points
    grad_sq = jnp.sum(grad * grad, axis=-1)  # (n,) > n_z^2 > 0
    c_i = k_i * d * params.hc_damping_s_m * grad_sq  # (n,) N s/m along grad delta
    beta_i = params.hc_damping_s_m * damping_cap(c_i * params.n_points / params.max_damping_n_s_m)
    f_n = k_i * d * _softplus(1.0 + beta_i * rate, _NEVER_PULL_WIDTH)
    grad_norm = jnp.sqrt(grad_sq)  # ~1 (> n_z > 0): safe
    n_0 = -grad / grad_norm[:, None]
    f_n = f_n * grad_norm
    v_t = v_0 - jnp.sum(n_0 * v_0, axis=-1, keepdims=True) * n_0
    slip = jnp.sqrt(jnp.sum(v_t * v_t, axis=-1) + params.slip_reg_m_s**2)  # > 0: safe
    f_t = -(params.friction_mu * f_n / slip)[:, None] * v_t
    return PointForces(p_0, n_0, delta, f_n, f_n[:, None] * n_0 + f_t)


def wrench_on_robot_0(forces: PointForces, p_0_ee: jax.Array) -> jax.Array:
    """(6,) [force N; moment about the ee point N m] on the robot, base frame."""
    moment = jnp.cross(forces.p_0 - p_0_ee, forces.f_0).sum(0)
    return jnp.concatenate([forces.f_0.sum(0), moment])


def joint_stop_torque(
    params: SmoothContactParams, q: jax.Array, qd: jax.Array, q_range: jax.Array
) -> jax.Array:
    """Torque (7,) N m of the smooth joint stops at q, qd (7,) for ranges q_range (7, 2) rad:
    k w softplus(excess / w) against each excess beyond the range, plus c sigmoid(excess / w)
    qd (module docstring)."""
    w = params.joint_stop_width_rad
    over = (q - q_range[:, 1]) / w  # > 0 beyond the upper limit
    under = (q_range[:, 0] - q) / w  # > 0 beyond the lower limit
    k, c = params.joint_stop_stiffness_nm_rad, params.joint_stop_damping_nms_rad
    spring = k * w * (jax.nn.softplus(under) - jax.nn.softplus(over))
    return spring - c * (jax.nn.sigmoid(over) + jax.nn.sigmoid(under)) * qd


# What this model switches off in MuJoCo: the pad-surface contacts (the scene's only ones)
# and the joint limits, i.e. every constraint row.
DISABLED = mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_LIMIT


def prepare(m: mjx.Model) -> mjx.Model:
    """The MJX model without constraint rows (`DISABLED`): MJX's solver is skipped
    (`contact.advance`)."""
    return m.replace(opt=m.opt.replace(disableflags=m.opt.disableflags | int(DISABLED)))


def prepare_c_model(cm: mujoco.MjModel) -> mujoco.MjModel:
    """`prepare` for a C model (the reference loop, the benchmark's C ceiling): a copy."""
    cm = copy.deepcopy(cm)
    cm.opt.disableflags |= int(DISABLED)
    return cm


def contact_wrench(
    params: SmoothContactParams,
    surface: surfaces.Surface,
    p_0_ee: jax.Array,
    R_0_ee: jax.Array,
    v_0_ee: jax.Array,
) -> jax.Array:
    """The wrench ON the robot at the ee point (6,), base frame (module docstring)."""
    return wrench_on_robot_0(point_forces(params, surface, p_0_ee, R_0_ee, v_0_ee), p_0_ee)
