"""Stiffness and force shaping functions (paper eqs. rhoDot, rho, and rho_frc)."""

import jax.numpy as jnp

from vaufic_jax._pytree import array_args
from vaufic_jax.controller import switches
from vaufic_jax.controller.switches import Smoothing


@array_args
def rho_align_step(
    rho_align: jnp.ndarray, h: jnp.ndarray, rho_min: jnp.ndarray, dt: float, sm: Smoothing
) -> jnp.ndarray:
    """rho_align after one step of d rho_align / dt = h rho_align + rho_min, kept in [0, 1].

    The three cases of eq. (rhoDot) (min{rho, 0} at 1, rho inside, max{rho, 0} at 0) are
    exactly a saturation of the state to [0, 1]. Between saturations the linear ODE is
    integrated exactly over the step for h held constant,
    rho+ = e^{h dt} rho + rho_min (e^{h dt} - 1) / h, which stays stable for the large
    negative h (C >> C_m) of a hard misalignment, where explicit Euler would overshoot.
    The saturation is exact in both modes: it is continuous (a kink at 1; the lower bound is
    never crossed, rho+ >= 0 for rho >= 0), and a smooth clip applied to the state every step
    would bias it by up to temperature * ln 2 per step (rho_align could never fall to the
    re-alignment threshold nor rise to 1). `sm` is kept for a uniform signature.
    With h <= 1 the rise from rho_align(0) = 0 is bounded by rho_min (e^t - 1): full no
    earlier than ln(1 + 1 / rho_min) = 6.9 s at Table I's rho_min, not by the 5 s of the
    paper's Fig. 3 (docs/paper_readings.md, reading 8).
    """
    hdt = h * dt
    small = jnp.abs(hdt) < 1e-4
    # (e^{h dt} - 1) / h, with its series near h = 0.
    phi = jnp.where(small, dt * (1.0 + 0.5 * hdt), jnp.expm1(hdt) / jnp.where(small, 1.0, h))
    rho_next = jnp.exp(hdt) * rho_align + rho_min * phi
    return jnp.clip(rho_next, 0.0, 1.0)


@array_args
def rho_frc(
    f_d_ee: jnp.ndarray, x_err_ee: jnp.ndarray, delta_c: jnp.ndarray, sm: Smoothing
) -> jnp.ndarray:
    """Force shaping function rho_frc in [0, 1] (paper eq. rho_frc).

    1 if f_d^T x~ <= 0; 0.5 (1 + cos(pi d / delta_c)) if 0 < d <= delta_c; 0 otherwise,
    where d = f_d^T x~ / |f_d|_trans is how far the tool is beyond its desired position
    along the push (contact being lost). The paper writes x~_z for d; for the paper's
    policy (force along ee z only) they coincide, and d keeps the law meaningful for any
    force direction. Without a desired force rho_frc = 1. Smooth form: the case gate is a
    logistic in d / delta_c and the cosine argument is softly saturated to [0, 1].
    """
    f_t = f_d_ee[:3]
    f_norm2 = jnp.dot(f_t, f_t)
    has_force = f_norm2 > 0
    f_norm = jnp.sqrt(jnp.where(has_force, f_norm2, 1.0))
    d = jnp.dot(f_t, x_err_ee[:3]) / f_norm
    u = d / delta_c
    gate = switches.heaviside(u, sm)  # 1 in the cases with f_d^T x~ > 0
    fade = 0.5 * (1.0 + jnp.cos(jnp.pi * switches.clip(u, 0.0, 1.0, sm)))  # 0 beyond delta_c
    return jnp.where(has_force, (1.0 - gate) + gate * fade, 1.0)
