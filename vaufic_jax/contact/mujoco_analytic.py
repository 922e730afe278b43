"""MuJoCo's constraint contact of the pad spheres with the analytic surface (no grid).

The "mujoco" model's solver (MJX's Newton), pad spheres and pairs (friction 0.5, condim 3),
with the two causes of its sliding chatter replaced (docs/contact.md, "What makes it
chatter"):

- Geometry. Each pad sphere collides with a plane of its own (the scene's `pad_i_plane`)
  instead of the height field. Before every collision pass the plane is moved to the
  analytic surface's tangent plane at the point nearest the sphere's centre
  (`scenes.surfaces.closest_point_0`), so MuJoCo's sphere-plane collider returns the
  sphere's one contact with the true surface: distance |c - s| - r, normal the surface
  normal there, continuous as the pad slides. No triangle edges, no duplicate contacts.
- Friction cone: elliptic (the pyramidal cone alone still chatters on a plane).
- Pad: the pairs' solref / solimp as they are, now on one contact per sphere; that makes it
  softer at rest than the height field's pad (the comment below says by how much, and why it
  is not rescaled).

    prepare(m)          the pad pairs point at the planes; elliptic cone
    prepare_c_model(m)  the same for a C model (a copy; the reference loop)
    fwd_position(m, d, surface)   place the planes at q, then mjx.fwd_position

The C reference loop places the planes the same way with the numpy twin of the nearest
point (`reference.loop`, `reference.numpy_contact.closest_point_0`).

Choices: the planes are placed from the sphere centres of the same q (one extra kinematics
pass), not from the previous step's. The nearest point is the fixed-point iteration of
`closest_point_0` (3 iterations: exact on planes, ~1e-9 m in distance on the limits' 80 mm
radius); where the surface bends tighter than the sphere (a step's tanh edge) it is a
nearby surface point, not the nearest. The ground-truth wrench is `mujoco_contact`'s decoding.
"""

from __future__ import annotations

import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from vaufic_jax.contact.types import ContactConfigError
from vaufic_jax.robot import robot_ids
from vaufic_jax.scenes import surfaces

PLANE_NAME = "pad_{}_plane"  # the scene's inert planes, one per pad sphere (wiping_scene.xml)
# The pad is the model's pairs as they are (the scene's: solref 0.03 1, solimp 0.3 0.9 0.004
# 0.5 2, the friction rows as the normal row), now on one contact per sphere. That makes it
# 3x softer at rest than on the height field, whose spheres each get 2-7 coincident prism
# contacts: 1.88 against 0.63 mm at 15 N (the smooth model is calibrated to the 0.63).
# Matching that by scaling the pad's depth (timeconst / sqrt(3), solimp width / 3: the same
# force at a third of the depth) was measured and not taken: the impact peak doubles
# (179-181 against 91 N, paper's experiment) and the sliding pad chatters again unless the
# friction rows get a softer solref than the normal row
# (`experiments/studies/analytic_pad/analytic_pad.py`, docs/contact.md).


def plane_geoms(m: mujoco.MjModel | mjx.Model) -> tuple[int, ...]:
    """The planes' geom ids, in the order of the pad spheres (raises ContactConfigError)."""
    ids = []
    for i in range(len(robot_ids(m).pad_geoms)):
        g = int(mjx.name2id(m, mujoco.mjtObj.mjOBJ_GEOM, PLANE_NAME.format(i)))
        if g < 0 or int(np.asarray(m.geom_type)[g]) != mujoco.mjtGeom.mjGEOM_PLANE:
            raise ContactConfigError(f"the model has no plane geom {PLANE_NAME.format(i)!r}")
        ids.append(g)
    return tuple(ids)


def _pad_pairs(m: mujoco.MjModel | mjx.Model) -> np.ndarray:
    """The rows of the pad spheres' pairs with the surface, in the order of the spheres."""
    ids = robot_ids(m)
    g1, g2 = np.asarray(m.pair_geom1), np.asarray(m.pair_geom2)
    rows = []
    for i, pad in enumerate(ids.pad_geoms):
        r = np.flatnonzero((g2 == pad) & (g1 == ids.surface_geom))
        if r.size != 1:
            raise ContactConfigError(f"expected one pair of the surface with pad_{i}")
        rows.append(int(r[0]))
    return np.array(rows)


def _sameframe(m: mujoco.MjModel | mjx.Model) -> np.ndarray:
    """geom_sameframe with the planes' set to mjSAMEFRAME_NONE. The scene's planes sit at the
    world body's frame, so the compiler marks them SAMEFRAME_BODY, and C MuJoCo's kinematics
    would copy the body's pose instead of reading geom_pos and geom_quat (MJX reads them
    either way)."""
    same = np.array(m.geom_sameframe)
    same[list(plane_geoms(m))] = mujoco.mjtSameFrame.mjSAMEFRAME_NONE
    return same


def _pair_geom1(m: mujoco.MjModel | mjx.Model) -> np.ndarray:
    """pair_geom1 with each pad pair's surface geom replaced by its sphere's plane."""
    g1 = np.array(m.pair_geom1)
    g1[_pad_pairs(m)] = plane_geoms(m)
    return g1


def prepare(m: mjx.Model) -> mjx.Model:
    """The MJX model whose pad pairs collide with the planes, under the elliptic cone."""
    return m.replace(
        pair_geom1=_pair_geom1(m).astype(np.asarray(m.pair_geom1).dtype),
        geom_sameframe=_sameframe(m),
        opt=m.opt.replace(cone=mjx.ConeType.ELLIPTIC),
    )


def prepare_c_model(cm: mujoco.MjModel) -> mujoco.MjModel:
    """`prepare` for a C model: a copy."""
    cm = copy.deepcopy(cm)
    cm.pair_geom1[:] = _pair_geom1(cm)
    cm.geom_sameframe[:] = _sameframe(cm)
    cm.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    return cm


def quat_z_to(n: jax.Array | np.ndarray, xp=jnp):
    """Unit quaternions (..., 4) (w, x, y, z) turning +z onto unit vectors n (..., 3), n_z > -1."""
    q = xp.stack([1.0 + n[..., 2], -n[..., 1], n[..., 0], xp.zeros_like(n[..., 0])], -1)
    return q / xp.linalg.norm(q, axis=-1, keepdims=True)


def fwd_position(m: mjx.Model, d: mjx.Data, surface: surfaces.Surface) -> mjx.Data:
    """mjx.fwd_position with each plane on the surface's tangent plane at its sphere's nearest
    surface point (sphere centres from the kinematics at d.qpos)."""
    pads, planes = jnp.asarray(robot_ids(m).pad_geoms), jnp.asarray(plane_geoms(m))
    c_0 = mjx.kinematics(m, d).geom_xpos[pads]  # (n_pads, 3) sphere centres, base frame
    foot_0, n_0 = jax.vmap(lambda c: surfaces.closest_point_0(surface, c))(c_0)
    m = m.replace(
        geom_pos=m.geom_pos.at[planes].set(foot_0.astype(m.geom_pos.dtype)),
        geom_quat=m.geom_quat.at[planes].set(quat_z_to(n_0).astype(m.geom_quat.dtype)),
    )
    return mjx.fwd_position(m, d)
