"""What every contact model provides (one entry of `vaufic_jax.contact.CONTACT_MODELS`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
from mujoco import mjx

from vaufic_jax.errors import Error


class ContactConfigError(Error, ValueError):
    """An unknown contact model, or contact parameters out of range."""


@dataclasses.dataclass(frozen=True)
class ContactModel:
    """A pad-surface contact model.

    prepare(m) -> m: the MJX model this contact runs on (MuJoCo's contact off, or which
      pairs it collides and under which cone).
    fwd_position(m, d, surface) -> d: mjx.fwd_position as this contact needs it (the loop's
      position stage: kinematics, inertia, collision, constraint rows).
    step(m, d, surface, kin, params) -> (d_next, f_true_0): one physics step from `d` (after
      fwd_position/fwd_velocity and with d.ctrl set): the contact's forces, MJX's actuation,
      acceleration, constraint solve and Euler integration; f_true_0 (6,) is the true wrench
      BY the tool pad ON the surface at the ee point, base frame [N; N m], that acted over the
      step. kin = (p_0_ee (3,), R_0_ee (3, 3), J_0_ee (6, 7), v_0_ee (6,)) at d.
    """

    name: str
    summary: str
    prepare: Callable[[mjx.Model], mjx.Model]
    fwd_position: Callable[..., mjx.Data]
    step: Callable[..., tuple[mjx.Data, jax.Array]]
