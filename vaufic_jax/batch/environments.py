"""Environments for batched evaluation, prepared in batched JAX on the device.

    envs = make_envs(model, seed, indices, kinds=..., start_jitter=...)    # jittable

Environment i of `seed` is a pure function of (seed, i): every random stream is
fold_in(fold_in(PRNGKey(seed), stream), i) (streams: 0 surface, 1 rollout noise, 2 start
pose). Its inputs never depend on its chunk, its position in it, or n.
- Surface: `scenes.sampler.sample_surfaces_batched` on stream 0, the same kinds, ranges and
  limits as the numpy `sample_surfaces`, validated in JAX on the same grid. Its random stream
  is JAX's, so for a given seed it draws other surfaces than the per-environment numpy sampler
  did before (same distributions; tests compare them). Everything downstream of the surface
  is the same computation as before: the same surface and start pose give the same row.
- Start pose: the paper's `experiment.StartPose` with uniform jitter of the pad's xy,
  clearance and tilt, u = uniform(stream 2, (4,), -1, 1) exactly as before. The clearance is
  measured under the pad's centre; a drawn start whose pad face would reach into the surface
  (a pad over the lower side of a step, its rim over the upper side) is raised until the
  face's lowest point is at that clearance (`lift_touching_starts`, `StartJitter.
  lift_touching`), and `start_clearance_m` is the raised one. Other starts are unchanged.
- q0: `robot.solve_ik_mjx_batch` (damped least squares on the MJX kinematics, the C solver's
  iteration and restarts), converged when within 1e-4 m and 1e-3 rad (`solve_ik`'s tolerances).
- Out of contact at the start, as the loop's contact model sees it (`LoopConfig.contact`):
  "mujoco": the MJX collider (`mjx.collision`, the loop's own contacts) on the environment's
  height field at q0 finds no pad sphere penetrating, the same check as the C `mj_forward` +
  `ncon` before; `start_pad_clearance_m` is then the smallest distance of a pad sphere to the
  analytic surface (tangent-plane estimate). "mujoco_analytic": every pad sphere is clear of
  the analytic surface (its distance to the nearest surface point, `surfaces.
  closest_point_0`, the geometry that model collides); the clearance is the smallest such
  distance. "smooth": every point of the smooth model's pad
  face is above the analytic surface; `start_pad_clearance_m` is their smallest clearance.
Setup failures are data, not exceptions: `setup_code` is a bitmask of SETUP_REASONS (0: ok),
and the environment stays in its row. With resample_attempts = k > 0, a failed environment
redraws its surface and start pose (keys fold_in(stream key, r), r = 1..k) until one passes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from vaufic_jax import experiment, robot, rollout
from vaufic_jax._pytree import pytree_dataclass
from vaufic_jax.contact import SmoothContactParams, smooth
from vaufic_jax.scenes import KINDS, grid, surfaces
from vaufic_jax.scenes.sampler import MAX_ATTEMPTS_BATCHED, sample_surfaces_batched
from vaufic_jax.scenes.surfaces import Surface

from .config import StartJitter

STREAM_SURFACE, STREAM_ROLLOUT, STREAM_START = 0, 1, 2
# setup_code bits (an environment can fail for several reasons at once).
SETUP_REASONS = {
    1: "no_valid_surface",  # no draw passed the surface limits in MAX_ATTEMPTS_BATCHED
    2: "ik_not_converged",  # no IK start reached 1e-4 m, 1e-3 rad within the joint limits
    4: "start_in_contact",  # a pad sphere penetrates the surface at q0
}
_BASE_START = experiment.StartPose()
DEFAULT_SMOOTH = SmoothContactParams()
DEFAULT_CONTACT = rollout.DEFAULT_CONFIG.contact  # the loop's default contact model


@pytree_dataclass
class EnvBatch:
    """n environments (leading axis n): what a rollout needs and what its row reports.

    index (n,) int32 environment index; kind (n,) int32 index into scenes.KINDS; surface
    fields (n,); start_x_m, start_y_m (surface frame), start_clearance_m (m), start_tilt_deg
    (deg) (n,); key (n, 2) uint32 rollout key (torque and depth noise); q0 (n, 7) rad;
    ik_pos_err_m, ik_rot_err_rad (n,) IK residual at q0; ik_start (n,) int32 which IK start
    converged (0: Q_READY); surface_attempts (n,) int32 (1-based); setup_attempt (n,) int32
    (0: the first draw; r: the r-th redraw); start_lift_m (n,) m how far the drawn start was
    raised (`lift_touching_starts`; included in start_clearance_m); start_pad_clearance_m (n,)
    m; setup_code (n,) int32 bitmask of SETUP_REASONS (0: ready to run).
    """

    index: jax.Array
    kind: jax.Array
    surface: Surface
    start_x_m: jax.Array
    start_y_m: jax.Array
    start_clearance_m: jax.Array
    start_tilt_deg: jax.Array
    key: jax.Array
    q0: jax.Array
    ik_pos_err_m: jax.Array
    ik_rot_err_rad: jax.Array
    ik_start: jax.Array
    surface_attempts: jax.Array
    setup_attempt: jax.Array
    start_lift_m: jax.Array
    start_pad_clearance_m: jax.Array
    setup_code: jax.Array

    @property
    def n(self) -> int:
        return int(self.index.shape[0])


def stream_keys(seed: jax.Array, indices: jax.Array, stream: int) -> jax.Array:
    """(n, 2) uint32: fold_in(fold_in(PRNGKey(seed), stream), i) for each index i."""
    root = jax.random.fold_in(jax.random.PRNGKey(seed), stream)
    return jax.vmap(lambda i: jax.random.fold_in(root, i))(indices)


def _redraw(keys: jax.Array, attempt: jax.Array) -> jax.Array:
    """Attempt 0: the keys themselves; attempt r > 0: fold_in(key, r)."""
    folded = jax.vmap(lambda k: jax.random.fold_in(k, attempt))(keys)
    return jnp.where(attempt == 0, keys, folded)


def jittered_starts(keys: jax.Array, jitter: StartJitter) -> dict[str, jax.Array]:
    """Start poses from stream-2 keys (n, 2): u = uniform(key, (4,), -1, 1) (as before)."""
    u = jax.vmap(lambda k: jax.random.uniform(k, (4,), minval=-1.0, maxval=1.0))(keys)
    b = _BASE_START
    return dict(
        start_x_m=b.xy_s[0] + jitter.xy_m * u[:, 0],
        start_y_m=b.xy_s[1] + jitter.xy_m * u[:, 1],
        start_clearance_m=b.clearance_m + jitter.clearance_m * u[:, 2],
        start_tilt_deg=b.tilt_deg + jitter.tilt_deg * u[:, 3],
    )


def start_targets(
    surface: Surface, x_m: jax.Array, y_m: jax.Array, clearance_m: jax.Array, tilt_deg: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """`experiment.start_pose_0` for a batch: (p_0_ee (n, 3) m, R_0_ee (n, 3, 3))."""

    def one(s, x, y, c, tilt):
        h = surfaces.height(s, x, y)
        p = jnp.asarray(grid.P_0_SURFACE, jnp.float32) + jnp.stack([x, y, h + c])
        a = jnp.deg2rad(tilt)
        ca, sa = jnp.cos(a), jnp.sin(a)
        z, o = jnp.zeros_like(a), jnp.ones_like(a)
        Rx = jnp.stack([jnp.stack([o, z, z]), jnp.stack([z, ca, -sa]), jnp.stack([z, sa, ca])])
        return p, Rx @ jnp.asarray(robot.R_0_EE_DOWN, jnp.float32)

    return jax.vmap(one)(surface, x_m, y_m, clearance_m, tilt_deg)


def lift_touching_starts(
    surface: Surface, starts: dict[str, jax.Array], params: SmoothContactParams
) -> tuple[dict[str, jax.Array], jax.Array]:
    """(starts, lift_m (n,)): each start whose pad face (`smooth.pad_points_ee`) at the target
    pose is at or below the surface, raised by lift_m so that the face's lowest point is
    start_clearance_m above the surface under it (vertically); lift_m = 0 elsewhere."""
    p, R = start_targets(
        surface, starts["start_x_m"], starts["start_y_m"], starts["start_clearance_m"],
        starts["start_tilt_deg"],
    )  # fmt: skip
    face_ee = smooth.pad_points_ee(params).astype(p.dtype)  # (n_points, 3)

    def lowest_gap_m(s, p, R):
        pts = p + face_ee @ R.T  # (n_points, 3) base frame
        return jnp.min(pts[:, 2] - jax.vmap(lambda x: surfaces.height_0(s, x))(pts))

    gap = jax.vmap(lowest_gap_m)(surface, p, R)
    c = starts["start_clearance_m"]
    lift = jnp.where(gap <= 0.0, c - gap, 0.0)
    return {**starts, "start_clearance_m": c + lift}, lift


def _start_contact_mujoco(m: mjx.Model, surface: Surface, q: jax.Array, _params):
    """(any pad sphere penetrates the height field at q, smallest pad-sphere distance to the
    analytic surface, m: the tangent-plane estimate)."""
    ids = robot.robot_ids(m)
    m_s = m.replace(hfield_data=surfaces.hfield_data(surface).astype(m.hfield_data.dtype))
    d = robot.make_data(m_s)
    d = mjx.kinematics(m_s, d.replace(qpos=d.qpos.at[: robot.N_JOINTS].set(q)))
    touching = jnp.any(mjx.collision(m_s, d)._impl.contact.dist < 0)
    c = d.geom_xpos[jnp.asarray(ids.pad_geoms)]  # (n_pads, 3) sphere centres, base frame

    def clearance(p):
        gap = p[2] - surfaces.height_0(surface, p)
        g = surfaces.gradient_0(surface, p)
        return gap / jnp.sqrt(1.0 + g @ g) - robot.PAD_SPHERE_RADIUS_M

    return touching, jnp.min(jax.vmap(clearance)(c))


def _start_contact_mujoco_analytic(m: mjx.Model, surface: Surface, q: jax.Array, _params):
    """(a pad sphere reaches the analytic surface at q, the smallest sphere-surface distance,
    m: as contact.mujoco_analytic collides them)."""
    ids = robot.robot_ids(m)
    d = robot.make_data(m)
    d = mjx.kinematics(m, d.replace(qpos=d.qpos.at[: robot.N_JOINTS].set(q)))

    def distance(c):
        foot, n = surfaces.closest_point_0(surface, c)
        return (c - foot) @ n - robot.PAD_SPHERE_RADIUS_M

    dist = jax.vmap(distance)(d.geom_xpos[jnp.asarray(ids.pad_geoms)])
    return jnp.any(dist < 0.0), jnp.min(dist)


def _start_contact_smooth(m: mjx.Model, surface: Surface, q: jax.Array, params):
    """(a point of the smooth model's pad face is at or below the surface at q, the smallest
    clearance of its points, m: minus the model's penetration)."""
    ids = robot.robot_ids(m)
    d = robot.make_data(m)
    d = mjx.kinematics(m, d.replace(qpos=d.qpos.at[: robot.N_JOINTS].set(q)))
    p = d.site_xpos[ids.ee_site]
    R = d.site_xmat[ids.ee_site].reshape(3, 3)
    pen = smooth.point_forces(params, surface, p, R, jnp.zeros(6, p.dtype)).penetration_m
    return jnp.any(pen >= 0.0), -jnp.max(pen)


# The start-contact check of each contact model (`LoopConfig.contact`): the geometry that
# model's loop collides.
START_CONTACT = {
    "mujoco": _start_contact_mujoco,
    "mujoco_analytic": _start_contact_mujoco_analytic,
    "smooth": _start_contact_smooth,
}


def setup(
    m: mjx.Model,
    surface: Surface,
    starts: dict[str, jax.Array],
    keys: jax.Array,
    *,
    index: jax.Array,
    kind: jax.Array,
    surface_ok: jax.Array | None = None,
    surface_attempts: jax.Array | None = None,
    start_lift_m: jax.Array | None = None,
    contact: str = DEFAULT_CONTACT,
    smooth_contact: SmoothContactParams = DEFAULT_SMOOTH,
) -> EnvBatch:
    """Environments from given surfaces (n,), start poses (dict of (n,) arrays named as in
    EnvBatch) and rollout keys (n, 2): IK and the start-contact check of the contact model
    `contact` ("mujoco": the pad spheres against the height field, MJX's collider;
    "mujoco_analytic": the pad spheres' distance to the analytic surface; "smooth": the smooth
    model's pad face against the analytic surface), batched (jittable)."""
    n = index.shape[0]
    p, R = start_targets(
        surface, starts["start_x_m"], starts["start_y_m"], starts["start_clearance_m"],
        starts["start_tilt_deg"],
    )  # fmt: skip
    ik = robot.solve_ik_mjx_batch(m, p, R, jnp.asarray(robot.Q_READY, jnp.float32))
    check = START_CONTACT[contact]
    touching, clearance = jax.vmap(lambda s, q: check(m, s, q, smooth_contact))(surface, ik.q)
    surface_ok = jnp.ones(n, bool) if surface_ok is None else surface_ok
    code = (
        jnp.where(surface_ok, 0, 1) + jnp.where(ik.converged, 0, 2) + jnp.where(touching, 4, 0)
    ).astype(jnp.int32)
    return EnvBatch(
        index=jnp.asarray(index, jnp.int32),
        kind=jnp.asarray(kind, jnp.int32),
        surface=surface,
        **{k: jnp.asarray(v, jnp.float32) for k, v in starts.items()},
        key=jnp.asarray(keys, jnp.uint32),
        q0=ik.q,
        ik_pos_err_m=ik.pos_err_m,
        ik_rot_err_rad=ik.rot_err_rad,
        ik_start=ik.start,
        surface_attempts=(jnp.ones(n, jnp.int32) if surface_attempts is None else surface_attempts),
        setup_attempt=jnp.zeros(n, jnp.int32),
        start_lift_m=jnp.zeros(n, jnp.float32) if start_lift_m is None else start_lift_m,
        start_pad_clearance_m=clearance,
        setup_code=code,
    )


def make_envs(
    m: mjx.Model,
    seed: jax.Array,
    indices: jax.Array,
    *,
    kinds: tuple[str, ...] = KINDS,
    stratify: bool = False,
    start_jitter: StartJitter | None = None,
    resample_attempts: int = 0,
    max_surface_attempts: int = MAX_ATTEMPTS_BATCHED,
    contact: str = DEFAULT_CONTACT,
    smooth_contact: SmoothContactParams = DEFAULT_SMOOTH,
) -> EnvBatch:
    """Environments `indices` (n,) of `seed` (module doc), batched and jittable (seed and
    indices may be traced; kinds, stratify, jitter and resample_attempts are static; jitter
    None: the default `StartJitter()`). stratify: environment i is of kind
    kinds[i % len(kinds)] (sampling by kind) instead of a kind drawn from its key."""
    start_jitter = StartJitter() if start_jitter is None else start_jitter
    indices = jnp.asarray(indices, jnp.int32)
    kind_table = jnp.asarray([KINDS.index(k) for k in kinds], jnp.int32)
    given_kind = (indices % len(kinds)).astype(jnp.int32) if stratify else None
    k_surf = stream_keys(seed, indices, STREAM_SURFACE)
    k_start = stream_keys(seed, indices, STREAM_START)
    k_roll = stream_keys(seed, indices, STREAM_ROLLOUT)

    def attempt(r: jax.Array) -> EnvBatch:
        s, kind, ok, used = sample_surfaces_batched(
            _redraw(k_surf, r), kinds=kinds, kind=given_kind, max_attempts=max_surface_attempts
        )
        starts = jittered_starts(_redraw(k_start, r), start_jitter)
        lift = None
        if start_jitter.lift_touching:
            starts, lift = lift_touching_starts(s, starts, smooth_contact)
        envs = setup(
            m, s, starts, k_roll, index=indices, kind=kind_table[kind], surface_ok=ok,
            surface_attempts=used, start_lift_m=lift, contact=contact,
            smooth_contact=smooth_contact,
        )  # fmt: skip
        return envs.replace(setup_attempt=jnp.full_like(envs.setup_attempt, r))

    if resample_attempts == 0:
        return attempt(jnp.zeros((), jnp.int32))

    def cond(c):
        r, envs = c
        return (r <= resample_attempts) & jnp.any(envs.setup_code != 0)

    def body(c):
        r, envs = c
        new = attempt(r)
        take = envs.setup_code != 0  # keep the first attempt that passed
        pick = lambda a, b: jnp.where(take.reshape(take.shape + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
        return r + 1, jax.tree.map(pick, new, envs)

    shape = jax.eval_shape(attempt, jnp.zeros((), jnp.int32))
    none_yet = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shape)
    none_yet = none_yet.replace(setup_code=jnp.full(indices.shape, -1, jnp.int32))
    return jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), none_yet))[1]


def envs_from_surfaces(
    m: mjx.Model,
    surface: Surface | list[Surface],
    starts: list[experiment.StartPose] | experiment.StartPose,
    keys: jax.Array | np.ndarray,
    *,
    kind: str | list[str] = "flat",
    index: np.ndarray | None = None,
    contact: str = DEFAULT_CONTACT,
    smooth_contact: SmoothContactParams = DEFAULT_SMOOTH,
) -> EnvBatch:
    """Environments from given surfaces (a stacked Surface with fields (n,), e.g.
    `scenes.stack` of the paper's family, or a list of them: the same environments) and
    start poses (one for all or one per surface), with rollout keys (n, 2): for evaluating
    chosen scenes through the same batched path (`evaluate_envs`)."""
    surface = surfaces.as_batch(surface, "envs_from_surfaces")
    n = surface.batch_shape[0]
    starts = [starts] * n if isinstance(starts, experiment.StartPose) else list(starts)
    kinds = [kind] * n if isinstance(kind, str) else list(kind)
    if len(starts) != n or len(kinds) != n:
        raise ValueError(f"need {n} start poses and kinds, got {len(starts)} and {len(kinds)}")
    arr = lambda v: jnp.asarray(np.asarray(v, np.float32))  # noqa: E731
    st = dict(
        start_x_m=arr([s.xy_s[0] for s in starts]), start_y_m=arr([s.xy_s[1] for s in starts]),
        start_clearance_m=arr([s.clearance_m for s in starts]),
        start_tilt_deg=arr([s.tilt_deg for s in starts]),
    )  # fmt: skip
    idx = np.arange(n) if index is None else np.asarray(index)
    return jax.jit(
        lambda s, st, k, i, c: setup(
            m, s, st, k, index=i, kind=c, contact=contact, smooth_contact=smooth_contact
        )
    )(surface, st, jnp.asarray(keys, jnp.uint32), jnp.asarray(idx, jnp.int32),
      jnp.asarray([KINDS.index(k) for k in kinds], jnp.int32))  # fmt: skip


def setup_reasons(code: int) -> list[str]:
    """The names of the bits set in one setup_code (empty: ready to run)."""
    if code < 0:
        return ["not_drawn"]
    return [name for bit, name in SETUP_REASONS.items() if code & bit]
