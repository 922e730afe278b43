"""The passivity ledger: every joule the controller's active parts and its two tanks move.

    ledger = init(S_ti_0_j, S_tf_0_j)
    ledger = update(ledger, info, dt)        once per physics step (rollout does it)
    row = ledger_row(ledger, S_ti_0_j, S_tf_0_j, limits_j)   the per-environment numbers

The paper's passivity argument (Sec. II-C) is that the variable stiffness and the force
loop only inject what their tanks hold: each port draws from a tank that starts with
S_t(0) - S_min, is credited with dissipated damping power, and stops (its valve closes)
at S_min. The ledger sums, every 1 kHz step (not at the record rate), in joules:

- the ports' work on the robot: the variable spring, xdot^T sigma_i f_var,req, and the
  force loop, xdot^T gain_f rho_frc f_f, each as `injected` (its positive part) and `net`
  (signed); the damping's dissipation xdot^T D xdot;
- per tank: `stored` (credited dissipation plus what its port absorbed), `released` (what
  its port drew), `discarded` (what the upper limit clipped), and the lowest and highest
  level over every step. The books close: S_T = S_0 + stored - released - discarded, up to
  the float rounding of the sums;
- `excess`: max(0, S_min - lowest level), the energy the port injected beyond what the
  tank allowed. With the tanks it is 0 by construction (the per-step budget of
  `controller.tanks`); without them (`ControllerOptions(use_tanks=False)`) the tanks only
  keep the books and this is the deficit: "passive" becomes a number, not a claim.

`excess` is per tank: it cannot see energy that both tanks were credited with. With the
paper's literal damping credit (`ControllerOptions(damping_credit="both")`) each tank's books
close and neither goes below S_min, yet the tanks together store the dissipation twice;
`combined_excess_j` checks the two tanks as one system: what the ports put into the robot
beyond the tanks' initial energy above their lower limits plus the damping's dissipation.
"""

from __future__ import annotations

import jax.numpy as jnp

from vaufic_jax._pytree import pytree_dataclass

TANKS = ("impedance", "force")
# An excess below this is the float32 rounding of a level at S_min (~1e-7 J at 1 J; the budget
# is re-evaluated every step, so the rounding does not accumulate), not an injection.
EXCESS_TOL_J = 1e-4


@pytree_dataclass
class TankAccount:
    """One tank's books over the run [J]."""

    stored_j: jnp.ndarray  # () credited dissipation + energy its port absorbed
    released_j: jnp.ndarray  # () energy its port drew
    discarded_j: jnp.ndarray  # () energy clipped at the upper limit
    min_j: jnp.ndarray  # () lowest level over every step (the initial level included)
    max_j: jnp.ndarray  # () highest level


@pytree_dataclass
class PassivityLedger:
    """One environment's energy accounts, summed every step [J] (module doc)."""

    var_spring_injected_j: jnp.ndarray  # () int max(xdot^T f_var, 0) dt
    var_spring_net_j: jnp.ndarray  # () int xdot^T f_var dt
    force_loop_injected_j: jnp.ndarray  # () int max(xdot^T f_force, 0) dt
    force_loop_net_j: jnp.ndarray  # () int xdot^T f_force dt
    damping_j: jnp.ndarray  # () int xdot^T D xdot dt (dissipated)
    impedance: TankAccount
    force: TankAccount


def _account_init(S0) -> TankAccount:
    z = jnp.zeros_like(S0)
    return TankAccount(stored_j=z, released_j=z, discarded_j=z, min_j=S0, max_j=S0)


def init(S_ti_0_j, S_tf_0_j) -> PassivityLedger:
    """Empty books with the tanks at their initial levels."""
    S_ti_0_j, S_tf_0_j = jnp.asarray(S_ti_0_j), jnp.asarray(S_tf_0_j)
    z = jnp.zeros_like(S_ti_0_j)
    return PassivityLedger(
        var_spring_injected_j=z, var_spring_net_j=z, force_loop_injected_j=z,
        force_loop_net_j=z, damping_j=z,
        impedance=_account_init(S_ti_0_j), force=_account_init(S_tf_0_j),
    )  # fmt: skip


def _account_update(a: TankAccount, step, dt) -> TankAccount:
    """A tank's books after one `controller.tanks.TankStep`."""
    return TankAccount(
        stored_j=a.stored_j + dt * (step.credit_w + jnp.maximum(-step.paid_w, 0.0)),
        released_j=a.released_j + dt * jnp.maximum(step.paid_w, 0.0),
        discarded_j=a.discarded_j + dt * step.discarded_w,
        min_j=jnp.minimum(a.min_j, step.S_next_j),
        max_j=jnp.maximum(a.max_j, step.S_next_j),
    )


def update(ledger: PassivityLedger, info, dt) -> PassivityLedger:
    """The books after one controller step (`controller.ControlInfo` of that step)."""
    return PassivityLedger(
        var_spring_injected_j=ledger.var_spring_injected_j + dt * jnp.maximum(info.P_var_w, 0.0),
        var_spring_net_j=ledger.var_spring_net_j + dt * info.P_var_w,
        force_loop_injected_j=ledger.force_loop_injected_j + dt * jnp.maximum(info.P_force_w, 0.0),
        force_loop_net_j=ledger.force_loop_net_j + dt * info.P_force_w,
        damping_j=ledger.damping_j + dt * info.P_damp_w,
        impedance=_account_update(ledger.impedance, info.tank_i, dt),
        force=_account_update(ledger.force, info.tank_f, dt),
    )


# The per-environment row (batch rows, summaries): names and units.
_TANK_COLUMNS = (
    "initial", "final", "stored", "released", "discarded", "margin_low", "margin_high", "excess",
)  # fmt: skip
LEDGER_NAMES: tuple[str, ...] = (
    "ledger_var_spring_injected_j",
    "ledger_var_spring_net_j",
    "ledger_force_loop_injected_j",
    "ledger_force_loop_net_j",
    "ledger_damping_j",
    *(f"tank_{tank}_{what}_j" for tank in TANKS for what in _TANK_COLUMNS),
    "passivity_excess_j",
)


def ledger_row(ledger: PassivityLedger, final_j, initial_j, limits_j) -> dict[str, jnp.ndarray]:
    """{LEDGER_NAMES: () array} of one environment.

    final_j: (S_ti, S_tf) at the end of the run; initial_j: (S_ti_0, S_tf_0); limits_j:
    (S_ti_min, S_ti_max, S_tf_min, S_tf_max). margin_low = min - S_min (< 0: below the lower
    limit), margin_high = S_max - max, excess = max(0, -margin_low); passivity_excess_j is
    both tanks' excess: the energy injected beyond what the tanks allow.
    """
    out = {
        "ledger_var_spring_injected_j": ledger.var_spring_injected_j,
        "ledger_var_spring_net_j": ledger.var_spring_net_j,
        "ledger_force_loop_injected_j": ledger.force_loop_injected_j,
        "ledger_force_loop_net_j": ledger.force_loop_net_j,
        "ledger_damping_j": ledger.damping_j,
    }
    accounts = (ledger.impedance, ledger.force)
    for i, (tank, a) in enumerate(zip(TANKS, accounts, strict=True)):
        lo, hi = limits_j[2 * i], limits_j[2 * i + 1]
        p = f"tank_{tank}_"
        out[p + "initial_j"] = jnp.asarray(initial_j[i], a.min_j.dtype)
        out[p + "final_j"] = final_j[i]
        out[p + "stored_j"] = a.stored_j
        out[p + "released_j"] = a.released_j
        out[p + "discarded_j"] = a.discarded_j
        out[p + "margin_low_j"] = a.min_j - lo
        out[p + "margin_high_j"] = hi - a.max_j
        out[p + "excess_j"] = jnp.maximum(lo - a.min_j, 0.0)
    out["passivity_excess_j"] = out["tank_impedance_excess_j"] + out["tank_force_excess_j"]
    return {k: out[k] for k in LEDGER_NAMES}


def combined_excess_j(ledger: PassivityLedger, initial_j, limits_j) -> jnp.ndarray:
    """() max(0, W_ports - sum_tanks (S_0 - S_min) - E_damp) [J] at the end of the run.

    W_ports = var_spring_net_j + force_loop_net_j (the ports' net work on the robot) and
    E_damp = damping_j. The tanks' passivity argument (Sec. II-C) bounds W_ports by the
    energy the tanks start with above their lower limits plus what the damping dissipates, as
    long as each joule dissipated is credited once: 0 (up to float rounding, `EXCESS_TOL_J`)
    with the default credit and the exact law, possibly > 0 with `damping_credit="both"`.
    (The smooth law's lambda is between 0 and 1 near P_f = 0, and its share of a positive
    P_f is paid only through beta_f: near the force tank's upper limit a little passes
    unpaid.) Only the run's end is checked (the ledger keeps sums, not their history): a run
    that exceeds the bound for a while and then gives the energy back reads 0 here.
    initial_j: (S_ti_0, S_tf_0); limits_j: (S_ti_min, S_ti_max, S_tf_min, S_tf_max).
    """
    w_ports = ledger.var_spring_net_j + ledger.force_loop_net_j
    avail = (initial_j[0] - limits_j[0]) + (initial_j[1] - limits_j[2]) + ledger.damping_j
    return jnp.maximum(w_ports - avail, 0.0)
