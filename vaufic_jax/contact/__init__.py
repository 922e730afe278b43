"""Pad-surface contact: one module per model, one table, one call in the loop.

    CONTACT_MODELS["mujoco"]   MuJoCo/MJX constraint contact of the pad spheres with the
                               height field (`mujoco_contact`)
    CONTACT_MODELS["mujoco_analytic"]   the same solver and pad, each sphere against the
                               analytic surface's tangent plane at its nearest point, elliptic
                               cone (`mujoco_analytic`)
    CONTACT_MODELS["smooth"]   a smooth penalty contact of the pad face with the analytic
                               surface, applied as an external force (`smooth`)
    contact_model(name) -> ContactModel     (raises ContactConfigError)

Every step of the loop (`rollout._env_step`) calls the model twice: `fwd_position(...)` is
its position stage (`init_carry` calls it too), and `step(...)` applies the contact, advances
MJX and returns the true contact wrench (`types.ContactModel`). Choosing between them:
docs/contact.md.
"""

from __future__ import annotations

import jax.numpy as jnp
from mujoco import mjx

from vaufic_jax.contact import mujoco_analytic, mujoco_contact, smooth
from vaufic_jax.contact.smooth import SmoothContactParams
from vaufic_jax.contact.types import ContactConfigError, ContactModel
from vaufic_jax.robot import N_JOINTS


def advance(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """The rest of mjx.step after fwd_position/fwd_velocity: actuation, acceleration,
    constraint solve (skipped without constraint rows, as mjx.forward does), Euler."""
    d = mjx.fwd_actuation(m, d)
    d = mjx.fwd_acceleration(m, d)
    d = mjx.solve(m, d) if d._impl.efc_J.size else d.replace(qacc=d.qacc_smooth)
    return mjx.euler(m, d)


def _fwd_position(m, d, surface):
    del surface
    return mjx.fwd_position(m, d)


def _mujoco_step(m, d, surface, kin, params):
    del surface, kin, params
    d = advance(m, d)
    return d, mujoco_contact.contact_wrench_ground_truth(m, d)


def _smooth_step(m, d, surface, kin, params: SmoothContactParams):
    p, R, J, v = kin
    w_on_robot_0 = smooth.contact_wrench(params, surface, p, R, v)
    q, qd = d.qpos[:N_JOINTS], d.qvel[:N_JOINTS]
    stops = smooth.joint_stop_torque(params, q, qd, m.jnt_range[:N_JOINTS])
    qfrc = jnp.zeros_like(d.qfrc_applied).at[:N_JOINTS].set(J.T @ w_on_robot_0 + stops)
    d = advance(m, d.replace(qfrc_applied=qfrc))
    return d, -w_on_robot_0


CONTACT_MODELS: dict[str, ContactModel] = {
    "mujoco": ContactModel(
        name="mujoco",
        summary="MuJoCo's pad-sphere vs height-field constraint contact (compliant pad)",
        prepare=mujoco_contact.prepare,
        fwd_position=_fwd_position,
        step=_mujoco_step,
    ),
    "mujoco_analytic": ContactModel(
        name="mujoco_analytic",
        summary="MuJoCo's constraint contact of the pad spheres with the analytic surface "
        "(tangent planes at the nearest points, elliptic cone)",
        prepare=mujoco_analytic.prepare,
        fwd_position=mujoco_analytic.fwd_position,
        step=_mujoco_step,
    ),
    "smooth": ContactModel(
        name="smooth",
        summary="smooth Hunt-Crossley penalty of the pad face on the analytic surface",
        prepare=smooth.prepare,
        fwd_position=_fwd_position,
        step=_smooth_step,
    ),
}


def contact_model(name: str) -> ContactModel:
    """The table's entry for `name` (raises ContactConfigError naming the choices)."""
    try:
        return CONTACT_MODELS[name]
    except (KeyError, TypeError):
        raise ContactConfigError(
            f"contact must be one of {sorted(CONTACT_MODELS)}, got {name!r}"
        ) from None


__all__ = [
    "CONTACT_MODELS",
    "ContactConfigError",
    "ContactModel",
    "SmoothContactParams",
    "advance",
    "contact_model",
]
