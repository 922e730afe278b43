"""The two virtual energy tanks (paper Sec. II-C): impedance tank and force tank.

State in energy coordinates. The paper's tank state is x_t with S_t = x_t^2 / 2 and output
y_t = x_t; the Dirac ports have f_var = omega y_t and u_t = -omega^T xdot, with
omega = (...) / y_t. Every x_t divides out: the port applies the guarded force and
dS_t/dt = x_t dx_t/dt = (credited dissipation) - (power the port injects into the robot).
We integrate S_t directly with that balance, which is algebraically the paper's law, has
no division by x_t, and makes the discrete energy balance exact:
S_t[k+1] = S_t[k] + dt (credit - injected power) up to the upper-limit clip, which only
discards energy (passive).

Valves: sigma(S) = cosine_ramp((S - S_min) / band) is in (0, 1] above the lower limit and
0 at or below it; kappa(S) = cosine_ramp((S_max - S) / band) is in [0, 1] below the upper
limit and 0 at it (beta = kappa). The paper asks for such smooth transitions without
giving them. On top, a discrete-time budget caps one step's draw at S - S_min, so the tank
never crosses its lower limit even when one step's power exceeds what is left.

Unguarded (the "no tanks" ablation, guarded=False): the port applies the requested power in
full (sigma = 1, no budget) and the tank only keeps the books: the same balance, no lower
limit, so S_t falls below S_min by exactly the energy the controller injected beyond what
the tank would have allowed (the passivity ledger's excess, `rollout.PassivityLedger`).

Damping credit: the paper credits xdot^T D xdot to both tanks. Energy dissipated once
cannot be stored twice without breaking the combined passivity argument, so the damping
power goes to the impedance tank as far as beta_i admits and the remainder
(1 - beta_i) xdot^T D xdot to the force tank (through its lambda beta_f gate). That is
our reading (docs/paper_readings.md, reading 7) and the default; the paper's literal one,
the whole xdot^T D xdot to each tank, is `ControllerOptions(damping_credit="both")`
(`force_damping_credit_w`): each tank's books still close, but the two tanks together can
store, and their ports inject, up to twice what the damping dissipated
(`passivity.combined_excess_j`).
"""

import jax.numpy as jnp

from vaufic_jax._pytree import array_args, pytree_dataclass
from vaufic_jax.controller import switches
from vaufic_jax.controller.switches import Smoothing

_POWER_SCALE_W = 0.1  # scale of the lambda switch on xdot^T f_f (smooth form only)
_TINY_J = 1e-12


@pytree_dataclass
class TankStep:
    """One step of a tank: next energy and the factors the law applies."""

    S_next_j: jnp.ndarray  # () tank energy after the step [J]
    sigma: jnp.ndarray  # () valve after the discrete budget cap
    beta: jnp.ndarray  # () charging gate (kappa)
    injected_w: jnp.ndarray  # () power the tank's port injects into the robot [W]
    credit_w: jnp.ndarray  # () dissipated power credited to the tank [W]
    paid_w: jnp.ndarray  # () power the tank pays for its port (< 0: the port charges it) [W]
    discarded_w: jnp.ndarray  # () power the upper limit discards [W]


@array_args
def force_damping_credit_w(P_damp_w, beta_i, reading: str = "impedance_first"):
    """The damping power offered to the force tank [W] (before its lambda beta_f gate).

    reading (static, `ControllerOptions.damping_credit`): "impedance_first" gives the force
    tank what the impedance tank's gate beta_i did not take, (1 - beta_i) xdot^T D xdot, so
    the dissipation is stored once; "both" (the paper's text, "xdot^T D xdot to both tanks")
    gives it the whole xdot^T D xdot again."""
    if reading == "both":
        return P_damp_w
    if reading == "impedance_first":
        return (1.0 - beta_i) * P_damp_w
    raise ValueError(f"damping credit reading must be 'impedance_first' or 'both', got {reading!r}")


@array_args
def valves(S_j, S_min_j, S_max_j, band_j) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(sigma(S), kappa(S)) in [0, 1]: open above the lower and below the upper limit."""
    sigma = switches.cosine_ramp((S_j - S_min_j) / band_j)
    kappa = switches.cosine_ramp((S_max_j - S_j) / band_j)
    return sigma, kappa


def _budget(sigma, draw_w, S_j, S_min_j, dt, sm: Smoothing):
    """Scale sigma so one step draws at most S - S_min (exact in both modes' bounds).

    sigma * min(1, avail / draw): exact mode, the plain minimum; smooth mode, the smooth
    minimum (<= the exact one, so the bound still holds), applied everywhere so that it is
    continuous where the draw crosses the budget."""
    avail = jnp.maximum(S_j - S_min_j, 0.0)
    draw = dt * sigma * jnp.maximum(draw_w, 0.0)
    ratio = avail / jnp.maximum(draw, _TINY_J)
    return sigma * jnp.clip(switches.minimum(1.0, ratio, sm), 0.0, 1.0)


def _settle(S_j, credit_w, paid_w, S_max_j, dt) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(S_next, discarded_w): S + dt (credit - paid), clipped at the upper limit; what the
    clip removes is returned as power, so S_next = S + dt (credit - paid - discarded)."""
    S_free = S_j + dt * (credit_w - paid_w)
    S_next = jnp.minimum(S_free, S_max_j)
    return S_next, (S_free - S_next) / dt


@array_args
def impedance_tank(
    S_j, P_var_w, P_damp_w, S_min_j, S_max_j, band_j, dt: float, sm: Smoothing, guarded=True
) -> TankStep:
    """Impedance tank guarding the variable stiffness K_var = rho_align K_max.

    P_var_w = xdot^T f_var,req, the power the unguarded variable spring force
    f_var,req = -K_var x~ would inject. The port applies sigma f_var,req (final law:
    -sigma(S_t,i) rho_align K_max x~) and dS/dt = beta_i xdot^T D xdot - sigma P_var.
    guarded (a static Python bool): False keeps the books only (sigma = 1, module doc).
    """
    sigma, beta = valves(S_j, S_min_j, S_max_j, band_j)
    if guarded:
        sigma = _budget(sigma, P_var_w, S_j, S_min_j, dt, sm)
    else:
        sigma = jnp.ones_like(sigma)
    injected = sigma * P_var_w
    credit = beta * P_damp_w
    S_next, discarded = _settle(S_j, credit, injected, S_max_j, dt)
    return TankStep(S_next, sigma, beta, injected, credit, injected, discarded)


@array_args
def force_tank(
    S_j, P_f_w, P_damp_w, S_min_j, S_max_j, band_j, dt: float, sm: Smoothing, guarded=True
) -> tuple[TankStep, jnp.ndarray, jnp.ndarray]:
    """Force tank guarding the force controller; returns (step, lambda, gain).

    P_f_w = xdot^T (rho_frc f_f): the force loop's power into the robot. The port carries
    the force actually applied (rho_frc f_f, with rho_frc the paper's outer factor), so the
    balance is exact. lambda = 1 when P_f < 0 (the force loop absorbs energy: applied in
    full, the absorbed power and the credited damping charge the tank through beta_f);
    otherwise it is applied through the valve and paid from the tank. The law's factor is
    gain = lambda + sigma(S_t,f) (1 - lambda) (paper: final law of Sec. II-C, Case I).
    guarded (a static Python bool): False keeps the books only (sigma = 1, module doc).
    """
    lam = switches.heaviside(-P_f_w / _POWER_SCALE_W, sm)
    sigma, beta = valves(S_j, S_min_j, S_max_j, band_j)
    if guarded:
        sigma = _budget(sigma, (1.0 - lam) * P_f_w, S_j, S_min_j, dt, sm)
    else:
        sigma = jnp.ones_like(sigma)
    injected = (lam + sigma * (1.0 - lam)) * P_f_w
    credit = lam * beta * (P_damp_w - P_f_w)
    # Energy the tank pays: its valve share; the lambda share absorbs (P_f < 0) and is
    # credited through beta above.
    paid = sigma * (1.0 - lam) * P_f_w
    S_next, discarded = _settle(S_j, credit, paid, S_max_j, dt)
    step = TankStep(S_next, sigma, beta, injected, credit, paid, discarded)
    return step, lam, lam + sigma * (1.0 - lam)
