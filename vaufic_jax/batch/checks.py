"""Each environment's row on the device: metrics, the tanks' ledger and the success reasons.

    device_row(traj, params, limits) -> {name: () array}      one environment (vmap it)

Success (`SuccessCriteria`, every reason its own boolean `ok_*`): contact held (first contact
within `max_first_contact_s`, contact loss fraction after it at most `max_contact_loss`), no
failure (`Trajectory.failed` false and every recorded float finite), tank energies within their
limits (plus `tank_tol_j`; from the passivity ledger, i.e. at every step), joint positions within `robot.JOINT_POS_LIMITS_RAD` (plus
`joint_pos_tol_rad`) and commanded torques within `robot.JOINT_TORQUE_LIMITS_NM` (plus
`torque_tol_nm`). Joint and torque limits are checked on the recorded samples (every
`record_every` steps), not on every physics step.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from vaufic_jax import metrics, passivity, robot
from vaufic_jax.controller import ControllerParams

from .config import SuccessCriteria

REASONS = (
    "ok_first_contact",
    "ok_contact_held",
    "ok_no_failure",
    "ok_tanks",
    "ok_joint_limits",
    "ok_torque_limits",
)


def limits(criteria: SuccessCriteria, params: ControllerParams) -> dict[str, jax.Array]:
    """The criteria and the tank limits as float32 scalars (arguments, not constants, of the
    compiled program: other criteria or gains do not recompile)."""
    out = {k: jnp.asarray(v, jnp.float32) for k, v in dataclasses.asdict(criteria).items()}
    for f in ("S_ti_min_j", "S_ti_max_j", "S_tf_min_j", "S_tf_max_j"):
        out[f] = jnp.asarray(getattr(params, f), jnp.float32)
    out["S_ti_0_j"] = jnp.asarray(params.S_ti_0_j, jnp.float32)
    out["S_tf_0_j"] = jnp.asarray(params.S_tf_0_j, jnp.float32)
    return out


def device_row(traj: Any, lim: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """Metrics (`metrics.METRIC_NAMES`), ledger (`passivity.LEDGER_NAMES`), `tank_*_crossed`,
    the reasons (`REASONS`), `success` and `fail_step` of one environment's trajectory."""
    m = metrics.trajectory_metrics_jax(traj)
    tank_lim = (lim["S_ti_min_j"], lim["S_ti_max_j"], lim["S_tf_min_j"], lim["S_tf_max_j"])
    ledger = passivity.ledger_row(
        traj.ledger, (traj.S_ti_j[-1], traj.S_tf_j[-1]), (lim["S_ti_0_j"], lim["S_tf_0_j"]),
        tank_lim,
    )  # fmt: skip
    tol = lim["tank_tol_j"]
    crossed = {
        f"tank_{t}_crossed": (ledger[f"tank_{t}_margin_low_j"] < -tol)
        | (ledger[f"tank_{t}_margin_high_j"] < -tol)
        for t in ("impedance", "force")
    }
    finite = jnp.all(
        jnp.stack([jnp.all(jnp.isfinite(a)) for a in jax.tree.leaves(traj) if a.dtype.kind == "f"])
    )
    q_lo = jnp.asarray(robot.JOINT_POS_LIMITS_RAD[:, 0], traj.q.dtype)
    q_hi = jnp.asarray(robot.JOINT_POS_LIMITS_RAD[:, 1], traj.q.dtype)
    tau_max = jnp.asarray(robot.JOINT_TORQUE_LIMITS_NM, traj.tau_nm.dtype)
    first = m["first_contact_s"]
    ok = {
        "ok_first_contact": jnp.isfinite(first) & (first <= lim["max_first_contact_s"]),
        "ok_no_failure": ~m["failed"] & finite,
        "ok_tanks": ~(crossed["tank_impedance_crossed"] | crossed["tank_force_crossed"]),
        "ok_joint_limits": jnp.all(traj.q >= q_lo - lim["joint_pos_tol_rad"])
        & jnp.all(traj.q <= q_hi + lim["joint_pos_tol_rad"]),
        "ok_torque_limits": jnp.all(jnp.abs(traj.tau_nm) <= tau_max + lim["torque_tol_nm"]),
    }
    ok["ok_contact_held"] = ok["ok_first_contact"] & (
        m["contact_loss_fraction"] <= lim["max_contact_loss"]
    )
    row: dict[str, jax.Array] = {**m, **ledger, **crossed}
    row.update({r: ok[r] for r in REASONS})
    row["success"] = jnp.all(jnp.stack([ok[r] for r in REASONS]))
    row["fail_step"] = traj.fail_step
    return row
