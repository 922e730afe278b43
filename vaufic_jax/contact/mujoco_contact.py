"""MuJoCo's own contact: the pad spheres against the height field, MJX's constraint solver.

The tool pad is a tripod of 3 spheres (scenes/mjcf/panda.xml) colliding with the height
field through explicit pairs (scenes/mjcf/wiping_scene.xml: a compliant pad, solref 0.03 1,
solimp 0.3 0.9 0.004). MJX's height-field collider splits each grid cell into two
triangular prisms; contact sets and normals change at every triangle edge, which makes the
sliding pad's true force chatter (docs/contact.md). The ground truth wrench is decoded from
the solver's constraint forces as C MuJoCo's mj_contactForce does.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from vaufic_jax.robot import robot_ids


def prepare(m: mjx.Model) -> mjx.Model:
    """The scene's model as it is (its pad-surface pairs collide)."""
    return m


def _contact_forces_world(m: mjx.Model, d: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """Per contact: (force (ncon, 3), torque (ncon, 3)) on geom 2 from geom 1, world frame.

    Same decoding as mj_contactForce (pyramidal: normal = sum of the pyramid forces,
    tangential_i = (f_2i - f_2i+1) mu_i; elliptic: the rows as they are); contacts without
    constraint rows give zero.
    """
    c = d._impl.contact
    ncon = c.dist.shape[0]
    addr, dims = np.asarray(c.efc_address), np.asarray(c.dim)
    f6 = jnp.zeros((ncon, 6), d._impl.efc_force.dtype)
    pyramidal = m.opt.cone == mjx.ConeType.PYRAMIDAL
    for dim in np.unique(dims):
        idx = np.where((dims == dim) & (addr >= 0))[0]
        if idx.size == 0:
            continue
        nrow = (1 if dim == 1 else 2 * (dim - 1)) if pyramidal else dim
        f = d._impl.efc_force[addr[idx, None] + np.arange(nrow)[None]]  # (n, nrow)
        if pyramidal and dim > 1:
            mu = c.friction[idx, : dim - 1]  # (n, dim - 1)
            out = jnp.concatenate([f.sum(axis=1, keepdims=True), (f[:, 0::2] - f[:, 1::2]) * mu], 1)
        else:
            out = f
        f6 = f6.at[idx, :dim].set(out)
    frame = c.frame.reshape(ncon, 3, 3)  # rows: normal, tangent 1, tangent 2
    force = jnp.einsum("nij,ni->nj", frame, f6[:, :3])
    torque = jnp.einsum("nij,ni->nj", frame, f6[:, 3:])
    return force, torque


def contact_wrench_ground_truth(mjx_model: mjx.Model, mjx_data: mjx.Data) -> jax.Array:
    """The true f_ext (6,), base frame: wrench BY the robot's tool pad ON the surface at the ee
    point, [force (N); moment about the ee point (N m)], summed over the pad's contacts from
    MJX's constraint forces (the same decoding as C MuJoCo's mj_contactForce).

    Uses the contacts and forces of `mjx_data`'s last forward pass and the ee point stored with
    them (after mjx.step: the state before the step, which is what the forces act on).
    """
    ids = robot_ids(mjx_model)
    c = mjx_data._impl.contact
    if c.dist.shape[0] == 0:
        return jnp.zeros(6, mjx_data.qpos.dtype)
    force, torque = _contact_forces_world(mjx_model, mjx_data)  # on geom 2
    pads = jnp.asarray(ids.pad_geoms)
    on_robot = jnp.where(
        jnp.isin(c.geom[:, 1], pads), 1.0, jnp.where(jnp.isin(c.geom[:, 0], pads), -1.0, 0.0)
    )
    f_on_robot = on_robot[:, None] * force
    t_on_robot = on_robot[:, None] * torque
    p_ee = mjx_data.site_xpos[ids.ee_site]
    moment = jnp.cross(c.pos - p_ee[None, :], f_on_robot) + t_on_robot
    return -jnp.concatenate([f_on_robot.sum(0), moment.sum(0)])
