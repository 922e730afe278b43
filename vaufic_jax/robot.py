"""The torque-controlled Franka Panda of the wiping scene: model loading, ids, IK, ee kinematics.

Frames: 0 is the robot base (= MuJoCo world; x forward, z up, table top at z = 0). The
end-effector frame ee sits at the centre of the tool pad's contact plane with the flange's axes
(z out of the flange, into the surface; x = flange x); the flange frame is Franka's (DH d = 0.107
after joint 7). The camera frame is OpenCV's (x right, y down, z forward = ee z), R_ee_camera = I.
Everything else about the model (parameters and their sources) is in `scenes/mjcf/panda.xml`
and `scenes/mjcf/wiping_scene.xml`.

C MuJoCo functions here (`load_model`, `solve_ik`, `ee_pose`) are numpy, float64, for setup and
reference; `ee_kinematics_mjx` is the JAX one the controller uses inside `jit`.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from vaufic_jax import so3
from vaufic_jax._pytree import pytree_dataclass
from vaufic_jax.errors import Error
from vaufic_jax.scenes import grid

_MJCF_DIR = pathlib.Path(str(importlib.resources.files("vaufic_jax.scenes") / "mjcf"))
SCENE_XML: pathlib.Path = _MJCF_DIR / "wiping_scene.xml"
PANDA_XML: pathlib.Path = _MJCF_DIR / "panda.xml"

N_JOINTS = 7
# Franka Control Interface documentation, Panda (panda.xml cites it).
JOINT_POS_LIMITS_RAD = np.array(
    [
        [-2.8973, 2.8973],
        [-1.7628, 1.7628],
        [-2.8973, 2.8973],
        [-3.0718, -0.0698],
        [-2.8973, 2.8973],
        [-0.0175, 3.7525],
        [-2.8973, 2.8973],
    ]
)  # (7, 2) [min, max], rad
JOINT_VEL_LIMITS_RAD_S = np.array([2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100])  # (7,)
JOINT_TORQUE_LIMITS_NM = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])  # (7,)

TOOL_LENGTH_M = 0.105  # flange to the pad's contact plane along flange z (panda.xml)
PAD_SPHERE_RADIUS_M = 0.008  # the pad's contact spheres (panda.xml)

# Tool pointing straight down with ee x = base x (so ee y = -base y): R_0_ee = diag(1, -1, -1).
R_0_EE_DOWN = np.diag([1.0, -1.0, -1.0])
# Ready pose target: 0.10 m above the table over the surface centre (heights stay <= 0.06 m).
P_0_EE_READY = np.array([grid.P_0_SURFACE[0], grid.P_0_SURFACE[1], 0.10])
# The arm in its x-z plane (q1 = q3 = q5 = 0) with the ee at P_0_EE_READY, R_0_EE_DOWN (an exact
# 4-joint solution, rounded to 1e-4 rad: the ee is within 0.03 mm, 1e-4 rad of the target).
Q_READY = np.array([0.0, 0.3730, 0.0, -2.2222, 0.0, 2.5952, 0.0])


class HeightFieldError(Error, ValueError):
    """Height-field data of the wrong shape or range, or a scene that does not match `grid`."""


class RobotInputError(Error, ValueError):
    """A pose, configuration or option given to the robot functions is malformed."""


class UnreachableError(Error, ValueError):
    """`solve_ik` found no configuration within the joint limits that reaches the pose."""


@dataclasses.dataclass(frozen=True)
class RobotIds:
    """MuJoCo ids of the scene's named objects (static Python ints, usable inside `jit`)."""

    ee_site: int
    flange_site: int
    camera_site: int
    ee_body: int  # the tool body: ee site and pad spheres (welded to link 7; camera on a child)
    pad_geoms: tuple[int, ...]  # the pad's contact spheres
    surface_geom: int
    hfield: int
    flange_cam: int
    overview_cam: int


def robot_ids(model: mujoco.MjModel | mjx.Model) -> RobotIds:
    """Look the scene's named objects up in a C or MJX model (raises if one is missing)."""

    def get(typ: mujoco.mjtObj, name: str) -> int:
        i = mjx.name2id(model, typ, name)
        if i < 0:
            raise RobotInputError(f"the model has no {typ.name} named {name!r}")
        return int(i)

    obj = mujoco.mjtObj
    ee_site = get(obj.mjOBJ_SITE, "ee")
    pads = []
    while mjx.name2id(model, obj.mjOBJ_GEOM, f"pad_{len(pads)}") >= 0:
        pads.append(get(obj.mjOBJ_GEOM, f"pad_{len(pads)}"))
    if not pads:
        raise RobotInputError("the model has no tool pad geoms pad_0, pad_1, ...")
    return RobotIds(
        ee_site=ee_site,
        flange_site=get(obj.mjOBJ_SITE, "flange"),
        camera_site=get(obj.mjOBJ_SITE, "camera"),
        ee_body=int(np.asarray(model.site_bodyid)[ee_site]),
        pad_geoms=tuple(pads),
        surface_geom=get(obj.mjOBJ_GEOM, "surface"),
        hfield=get(obj.mjOBJ_HFIELD, "surface"),
        flange_cam=get(obj.mjOBJ_CAMERA, "flange_cam"),
        overview_cam=get(obj.mjOBJ_CAMERA, "overview"),
    )


def validate_hfield_data(hfield_data: np.ndarray) -> np.ndarray:
    """Check heights (fractions of `grid.ELEVATION_M`) of shape (NROW * NCOL,) or (NROW, NCOL).

    Returns them flat, float32 (MuJoCo's storage), row r = y index, column c = x index.
    """
    h = np.asarray(hfield_data)
    n = grid.NROW * grid.NCOL
    if h.shape not in ((n,), (grid.NROW, grid.NCOL)):
        raise HeightFieldError(
            f"hfield_data must have shape ({n},) or ({grid.NROW}, {grid.NCOL}) "
            f"(NROW * NCOL of vaufic_jax.scenes.grid), got {h.shape}"
        )
    if not np.issubdtype(h.dtype, np.number) or np.iscomplexobj(h):
        raise HeightFieldError(f"hfield_data must be real numbers, got dtype {h.dtype}")
    h = h.astype(np.float64).reshape(-1)
    if not np.all(np.isfinite(h)):
        raise HeightFieldError("hfield_data has non-finite values")
    if h.min() < 0.0 or h.max() > 1.0:
        raise HeightFieldError(
            "hfield_data are fractions of grid.ELEVATION_M and must lie in [0, 1], got "
            f"[{h.min():.4g}, {h.max():.4g}]"
        )
    return h.astype(np.float32)


def _check_scene_matches_grid(model: mujoco.MjModel, hf: int, geom: int) -> None:
    expected = {
        "nrow": (model.hfield_nrow[hf], grid.NROW),
        "ncol": (model.hfield_ncol[hf], grid.NCOL),
        "size": (
            tuple(model.hfield_size[hf]),
            (grid.SIZE_X_M / 2, grid.SIZE_Y_M / 2, grid.ELEVATION_M, grid.BASE_M),
        ),
        "surface pos": (tuple(model.geom_pos[geom]), tuple(grid.P_0_SURFACE)),
        "surface quat": (tuple(model.geom_quat[geom]), (1.0, 0.0, 0.0, 0.0)),
    }
    for what, (got, want) in expected.items():
        if not np.allclose(got, want, rtol=0.0, atol=1e-9):
            raise HeightFieldError(
                f"{SCENE_XML.name}: height field {what} is {got}, but "
                f"vaufic_jax.scenes.grid says {want}"
            )


def load_model(
    hfield_data: np.ndarray | None = None,
    *,
    timestep: float = 1e-3,
    solver_iterations: int | None = None,
    ls_iterations: int | None = None,
    joint_limit_constraints: bool = True,
) -> mujoco.MjModel:
    """Load the wiping scene, with the surface heights `hfield_data` (None: flat, all zero).

    hfield_data: (NROW * NCOL,) or (NROW, NCOL), fractions of grid.ELEVATION_M in [0, 1];
      data[r * NCOL + c] is the height at surface-frame x = grid.X_GRID_M[c], y = grid.Y_GRID_M[r].
    timestep: s (the scene's 1e-3 is the Panda's 1 kHz loop).
    solver_iterations, ls_iterations: override the scene's Newton iterations (4) and line-search
      iterations (8); reverse-mode gradients through mjx.step need solver_iterations = 1.
    joint_limit_constraints: keep the joint position limits as hard constraints (7 more
      constraint rows; about 15 % of an MJX step in contact). False leaves the joints free (the
      real robot stops with a reflex error instead; a controller should stay inside the limits).
    Raises HeightFieldError (bad data, or an MJCF that disagrees with `grid`) and
    RobotInputError (bad options).
    """
    if not (np.isfinite(timestep) and timestep > 0.0):
        raise RobotInputError(f"timestep must be a positive number of seconds, got {timestep}")
    for name, it in (("solver_iterations", solver_iterations), ("ls_iterations", ls_iterations)):
        if it is not None and (isinstance(it, bool) or not isinstance(it, int | np.integer)):
            raise RobotInputError(f"{name} must be an int, got {it!r}")
        if it is not None and it < 1:
            raise RobotInputError(f"{name} must be >= 1, got {it}")
    h = None if hfield_data is None else validate_hfield_data(hfield_data)

    model = mujoco.MjModel.from_xml_path(str(SCENE_XML))
    hf = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_HFIELD, "surface")
    geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "surface")
    _check_scene_matches_grid(model, hf, geom)
    adr = model.hfield_adr[hf]
    model.hfield_data[adr : adr + grid.NROW * grid.NCOL] = 0.0 if h is None else h
    model.opt.timestep = timestep
    if solver_iterations is not None:
        model.opt.iterations = solver_iterations
    if ls_iterations is not None:
        model.opt.ls_iterations = ls_iterations
    if not joint_limit_constraints:
        model.jnt_limited[:] = 0
    return model


def ee_pose(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """(p_0_ee (3,) m, R_0_ee (3, 3)) from `data`'s kinematics (run mj_kinematics first)."""
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "ee")
    return data.site_xpos[i].copy(), data.site_xmat[i].reshape(3, 3).copy()


def _check_pose(p: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p, R = np.asarray(p, dtype=np.float64), np.asarray(R, dtype=np.float64)
    if p.shape != (3,) or R.shape != (3, 3):
        raise RobotInputError(f"need p_0_ee (3,) and R_0_ee (3, 3), got {p.shape}, {R.shape}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(R))):
        raise RobotInputError("the pose has non-finite values")
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0.0:
        raise RobotInputError("R_0_ee is not a rotation matrix (R^T R = I, det R = +1)")
    return p, R


def _rotvec(R: np.ndarray) -> np.ndarray:
    """Axis * angle (rad) of the rotation R."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R.reshape(-1))
    vel = np.zeros(3)
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


def solve_ik(
    model: mujoco.MjModel,
    p_0_ee: np.ndarray,
    R_0_ee: np.ndarray,
    q_init: np.ndarray,
    *,
    pos_tol_m: float = 1e-4,
    rot_tol_rad: float = 1e-3,
    max_iters: int = 200,
    damping: float = 1e-3,
    restarts: int = 4,
) -> np.ndarray:
    """Joint configuration q (7,) rad putting the ee site at (p_0_ee, R_0_ee).

    Damped least squares on the site's 6-D error [p_d - p; rotvec(R_d R^T)] (base frame), with
    dq = J^T (J J^T + damping^2 I)^-1 e, steps capped at 0.2 rad and q projected into the joint
    limits (minus a 1e-3 rad margin) after each step. If q_init does not converge, `restarts`
    more starts are tried from q_init plus fixed pseudo-random offsets (seed 0). Raises
    UnreachableError when no start reaches pos_tol_m and rot_tol_rad.
    """
    p_d, R_d = _check_pose(p_0_ee, R_0_ee)
    q0 = np.asarray(q_init, dtype=np.float64)
    if q0.shape != (N_JOINTS,) or not np.all(np.isfinite(q0)):
        raise RobotInputError(f"q_init must be a finite (7,) array, got shape {q0.shape}")
    margin = 1e-3
    lo, hi = JOINT_POS_LIMITS_RAD[:, 0] + margin, JOINT_POS_LIMITS_RAD[:, 1] - margin
    data = mujoco.MjData(model)
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "ee")
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    rng = np.random.default_rng(0)
    best = (np.inf, q0)
    for attempt in range(restarts + 1):
        q = q0 if attempt == 0 else np.clip(q0 + rng.uniform(-0.5, 0.5, N_JOINTS), lo, hi)
        q = np.clip(q, lo, hi)
        for _ in range(max_iters):
            data.qpos[:N_JOINTS] = q
            mujoco.mj_kinematics(model, data)
            mujoco.mj_comPos(model, data)
            p, R = data.site_xpos[site], data.site_xmat[site].reshape(3, 3)
            e = np.concatenate([p_d - p, _rotvec(R_d @ R.T)])
            err_p, err_r = np.linalg.norm(e[:3]), np.linalg.norm(e[3:])
            if err_p < pos_tol_m and err_r < rot_tol_rad:
                return q.copy()
            if err_p + err_r < best[0]:
                best = (err_p + err_r, q.copy())
            mujoco.mj_jacSite(model, data, jacp, jacr, site)
            J = np.vstack([jacp, jacr])[:, :N_JOINTS]
            dq = J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(6), e)
            step = np.abs(dq).max()
            if step > 0.2:
                dq *= 0.2 / step
            q = np.clip(q + dq, lo, hi)
    raise UnreachableError(
        f"no configuration within the joint limits reaches p_0_ee = {p_d.round(4).tolist()} "
        f"(best position + rotation error {best[0]:.3g} after {restarts + 1} starts)"
    )


def ee_kinematics_mjx(
    mjx_model: mjx.Model, mjx_data: mjx.Data, *, lambda_eps: float = 1e-5
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """End-effector kinematics for the controller, from `mjx_data` after mjx.forward/step.

    Returns p_0_ee (3,) m, R_0_ee (3, 3), J_0_ee (6, 7) (rows: linear velocity of the ee point,
    then angular velocity, both in the base frame; J qd = [v; w]) and the Cartesian inertia
    Lambda_0 (6, 6) = (J M^-1 J^T + lambda_eps I)^-1 (paper Eq. 2's M_C).
    The regularisation lambda_eps (mixed units: 1/kg on the force block, 1/(kg m^2) on the moment
    block) bounds Lambda_0 by 1/lambda_eps near singularities and changes it by about
    lambda_eps / sigma_min(J M^-1 J^T): ~1e-4 relative over the surface, where sigma_min is
    ~0.09 1/kg (float32 Cholesky stays accurate: cond(J M^-1 J^T) ~ 2e3 there). M^-1 is applied
    by Cholesky solves (M is symmetric positive definite; no armature is needed).
    Note: mjx.step leaves site poses, M and cdof at the state before its integration; call
    mjx.forward (or use the data a step's forward computed) for the current state.
    """
    ids = robot_ids(mjx_model)
    p = mjx_data.site_xpos[ids.ee_site]
    R = mjx_data.site_xmat[ids.ee_site].reshape(3, 3)
    jacp, jacr = mjx.jac(mjx_model, mjx_data, p, ids.ee_body)  # (nv, 3) each
    J = jnp.concatenate([jacp.T, jacr.T], axis=0)[:, :N_JOINTS]  # (6, 7)
    M = mjx.full_m(mjx_model, mjx_data)[:N_JOINTS, :N_JOINTS]  # (7, 7)
    Minv_JT = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(M), J.T)  # (7, 6)
    A = J @ Minv_JT
    A = 0.5 * (A + A.T) + lambda_eps * jnp.eye(6)
    Lambda = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(A), jnp.eye(6))
    return p, R, J, 0.5 * (Lambda + Lambda.T)


# ---------------------------------------------------------------------------------------------
# Batched IK on the MJX kinematics


# The fixed restart offsets of `solve_ik` (np.random.default_rng(0), four draws of 7), so that
# both solvers try the same starts in the same order.
IK_RESTART_OFFSETS_RAD = np.random.default_rng(0).uniform(-0.5, 0.5, (4, N_JOINTS))
_IK_MARGIN_RAD = 1e-3  # as solve_ik: q stays this far inside the joint limits
# Iterations of solve_ik_mjx from one start (measured: solve_ik needs 9-16 from Q_READY).
IK_ITERATIONS = 60


@pytree_dataclass
class IkResult:
    """The outcome of `solve_ik_mjx` for one target (batch axes in front under vmap).

    q: (7,) rad, inside the joint limits minus 1e-3 rad; pos_err_m: |p_d - p| (m) and
    rot_err_rad: |rotvec(R_d R^T)| (rad) at q; converged: both below their tolerances;
    start: which start reached it (0: q_init, k: q_init + IK_RESTART_OFFSETS_RAD[k - 1]).
    """

    q: jax.Array
    pos_err_m: jax.Array
    rot_err_rad: jax.Array
    converged: jax.Array
    start: jax.Array


def make_data(m: mjx.Model) -> mjx.Data:
    """`mjx.make_data` on this process's first device. MJX's default device is
    `jax.devices()[0]`, which in a multi-process run (`vaufic_jax.distributed`) is process 0's:
    arrays there cannot enter another process's programs."""
    return mjx.make_data(m, device=jax.local_devices()[0])


def put_model(model: mujoco.MjModel) -> mjx.Model:
    """`mjx.put_model` on this process's first device (see `make_data`)."""
    return mjx.put_model(model, device=jax.local_devices()[0])


def _ee_residual(m: mjx.Model, ids: RobotIds, q: jax.Array, p_d: jax.Array, R_d: jax.Array):
    """(data after kinematics and com_pos at q, 6-D error [p_d - p; rotvec(R_d R^T)])."""
    d = make_data(m)
    d = d.replace(qpos=d.qpos.at[:N_JOINTS].set(q))
    d = mjx.com_pos(m, mjx.kinematics(m, d))
    p = d.site_xpos[ids.ee_site]
    R = d.site_xmat[ids.ee_site].reshape(3, 3)
    return d, jnp.concatenate([p_d - p, so3.log(R_d @ R.T)])


def solve_ik_mjx(
    m: mjx.Model,
    p_0_ee: jax.Array,
    R_0_ee: jax.Array,
    q_init: jax.Array,
    *,
    iterations: int = IK_ITERATIONS,
    damping: float = 1e-3,
    step_max_rad: float = 0.2,
    pos_tol_m: float = 1e-4,
    rot_tol_rad: float = 1e-3,
) -> IkResult:
    """`solve_ik`'s damped least squares from one start, on the MJX kinematics (jittable,
    vmappable; one target, batch with `jax.vmap` or use `solve_ik_mjx_batch`).

    The same iteration as the C solver: dq = J^T (J J^T + damping^2 I)^-1 e on the 6-D error
    e = [p_d - p; rotvec(R_d R^T)] (base frame), steps capped at step_max_rad (largest joint),
    q projected into the joint limits minus 1e-3 rad after each step. It runs a fixed number
    of iterations (no early stop: below the tolerances q goes on converging, to float32
    resolution, about 1e-6 m) and reports `converged` (pos_err_m < pos_tol_m and rot_err_rad <
    rot_tol_rad at the final q) instead of raising.
    """
    ids = robot_ids(m)
    lo = jnp.asarray(JOINT_POS_LIMITS_RAD[:, 0] + _IK_MARGIN_RAD, jnp.float32)
    hi = jnp.asarray(JOINT_POS_LIMITS_RAD[:, 1] - _IK_MARGIN_RAD, jnp.float32)
    p_d = jnp.asarray(p_0_ee, jnp.float32)
    R_d = jnp.asarray(R_0_ee, jnp.float32)
    eye6 = jnp.eye(6, dtype=jnp.float32)

    def iterate(i, carry):
        q, _ = carry
        d, e = _ee_residual(m, ids, q, p_d, R_d)
        jacp, jacr = mjx.jac(m, d, d.site_xpos[ids.ee_site], ids.ee_body)  # (nv, 3) each
        J = jnp.concatenate([jacp.T, jacr.T], axis=0)[:, :N_JOINTS]  # (6, 7)
        dq = J.T @ jnp.linalg.solve(J @ J.T + damping**2 * eye6, e)
        step = jnp.max(jnp.abs(dq))
        dq = dq * jnp.minimum(1.0, step_max_rad / jnp.maximum(step, 1e-30))
        # The last pass only evaluates the error at the final q (one kinematics in the program).
        return jnp.where(i < iterations, jnp.clip(q + dq, lo, hi), q), e

    q0 = jnp.clip(jnp.asarray(q_init, jnp.float32), lo, hi)
    q, e = jax.lax.fori_loop(0, iterations + 1, iterate, (q0, jnp.zeros(6, jnp.float32)))
    ep, er = jnp.linalg.norm(e[:3]), jnp.linalg.norm(e[3:])
    ok = (ep < pos_tol_m) & (er < rot_tol_rad)
    return IkResult(q=q, pos_err_m=ep, rot_err_rad=er, converged=ok,
                    start=jnp.zeros((), jnp.int32))  # fmt: skip


def _bcast(flag: jax.Array, like: jax.Array) -> jax.Array:
    return flag.reshape(flag.shape + (1,) * (like.ndim - flag.ndim))


def solve_ik_mjx_batch(
    m: mjx.Model,
    p_0_ee: jax.Array,
    R_0_ee: jax.Array,
    q_init: jax.Array,
    *,
    restarts: int = 4,
    **kwargs,
) -> IkResult:
    """`solve_ik_mjx` for n targets p_0_ee (n, 3), R_0_ee (n, 3, 3) from q_init (7,), with
    `solve_ik`'s restarts: where the first start has not converged, the starts
    q_init + IK_RESTART_OFFSETS_RAD[k] are tried in order and the first that converges is
    kept (else the start with the smallest pos + rot error, flagged not converged). The
    restarts run (for the whole batch, inside a `lax.cond`) only when a target needs them.
    Each target's result depends on its own target alone. kwargs go to `solve_ik_mjx`.
    """
    if not 0 <= restarts <= len(IK_RESTART_OFFSETS_RAD):
        raise RobotInputError(
            f"restarts must be in [0, {len(IK_RESTART_OFFSETS_RAD)}], got {restarts}"
        )
    q_init = jnp.asarray(q_init, jnp.float32)
    solve = jax.vmap(lambda p, R, q0: solve_ik_mjx(m, p, R, q0, **kwargs), in_axes=(0, 0, None))
    offsets = np.concatenate([np.zeros((1, N_JOINTS)), IK_RESTART_OFFSETS_RAD[:restarts]])

    def try_start(best: IkResult, k: jax.Array) -> tuple[IkResult, None]:
        def solve_k(best: IkResult) -> IkResult:
            r = solve(p_0_ee, R_0_ee, q_init + jnp.asarray(offsets, jnp.float32)[k])
            r = r.replace(start=jnp.full_like(r.start, k))
            # Keep the first start that converged; until one has, the smallest error.
            better = r.pos_err_m + r.rot_err_rad < best.pos_err_m + best.rot_err_rad
            take = ~best.converged & (r.converged | better)
            return jax.tree.map(lambda a, b: jnp.where(_bcast(take, a), a, b), r, best)

        # A start runs (for the whole batch) only while some target has not converged.
        return jax.lax.cond(jnp.all(best.converged), lambda b: b, solve_k, best), None

    n = jnp.shape(p_0_ee)[0]
    none = IkResult(
        q=jnp.zeros((n, N_JOINTS), jnp.float32), pos_err_m=jnp.full(n, jnp.inf),
        rot_err_rad=jnp.full(n, jnp.inf), converged=jnp.zeros(n, bool),
        start=jnp.zeros(n, jnp.int32),
    )  # fmt: skip
    return jax.lax.scan(try_start, none, jnp.arange(1 + restarts))[0]
