"""The VA-UFIC controller: one 1 kHz step composing Sec. II (pure, jittable, vmappable).

    init(params, p_0_ee, R_0_ee, policy) -> ControllerState
    step(params, state, sensed, policy, dt=..., options=...) -> (tau (7,), state, ControlInfo)

Final law (end of Sec. II-C, with the readings of docs/paper_readings.md):
    f^ee = -K_const x~ - D xdot - sigma_i rho_align K_max,t x~
           + rho_frc (lambda + sigma_f (1 - lambda)) f_f^ee
    tau  = J^T blkdiag(R, R) f^ee + qfrc_bias        (gravity and Coriolis compensation)
Which stiffness varies (docs/paper_readings.md, reading 2): eq. (stiffness) shapes the
translational stiffness K_C,t = rho_align R K_max,t R^T; the rotational stiffness K_max,r
stays constant (K_const = diag(0, 0, 0, K_max,r)), so the robot can re-orient while
rho_align = 0.
Outside the paper, `ControllerOptions.damp_velocity_error` adds the feed-forward damping
D_t xdot_d,t to the guarded variable port (module `params`, ControllerOptions):
    f^ee = ... - D xdot + sigma_i (-rho_align K_max,t x~ + D_t xdot_d,t) + ...
With a gain schedule (`params.schedule`, module `schedule`, issue 28) the gains of step k
are the fixed ones times exp(r[k]), r the schedule's rate-limited residual, updated at the
end of the step from that step's signals; `params.schedule = None` traces none of it.
K_var(t) = rho_align(t) K_max,t(t) then varies through both factors, and the impedance
tank still pays the port's whole power xdot^T sigma_i f_var,req (the variable spring is a
port, not a storage: module `tanks`), which is where 1/2 x~^T dK_var/dt x~ goes.
"""

import jax
import jax.numpy as jnp

from vaufic_jax import so3
from vaufic_jax._pytree import array_args, pytree_dataclass
from vaufic_jax.controller import monitor, realign, schedule, shaping, tanks, ufic
from vaufic_jax.controller.params import ControllerOptions, ControllerParams
from vaufic_jax.controller.schedule import ScheduleState
from vaufic_jax.policy import WipingPolicy

_TRANS = jnp.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
DEFAULT_OPTIONS = ControllerOptions()


@pytree_dataclass
class ControllerState:
    rho_align: jnp.ndarray  # () stiffness shaping function in [0, 1]
    force_integral_ee: jnp.ndarray  # (6,) int f~ dt [N s, N m s]
    S_ti_j: jnp.ndarray  # () impedance tank energy [J]
    S_tf_j: jnp.ndarray  # () force tank energy [J]
    realign: realign.RealignState
    schedule: ScheduleState | None = None  # with params.schedule: its residual


@pytree_dataclass
class Sensed:
    """What the robot knows at one step (base frame 0 unless named otherwise)."""

    t_s: jnp.ndarray  # () time
    p_0_ee: jnp.ndarray  # (3,) ee position [m]
    R_0_ee: jnp.ndarray  # (3, 3) ee orientation
    v_0_ee: jnp.ndarray  # (6,) ee twist J qd: linear [m/s], angular [rad/s]
    J_0_ee: jnp.ndarray  # (6, nv) ee Jacobian, rows linear then angular
    Lambda_0: jnp.ndarray  # (6, 6) Cartesian inertia (J M^-1 J^T)^-1
    tau_bias: jnp.ndarray  # (nv,) Coriolis, centrifugal and gravity torques qfrc_bias [N m]
    f_ext_ee: jnp.ndarray  # (6,) wrench the robot exerts on the environment, ee frame [N, N m]
    n_s_0: jnp.ndarray  # (3,) held vision normal, into the surface, base frame
    l_s: jnp.ndarray  # () held vision local curvature
    vision_ok: jnp.ndarray  # () bool: a vision normal is available


@pytree_dataclass
class ControlInfo:
    """Signals of one step for plots, metrics and tests."""

    rho_align: jnp.ndarray  # () used this step
    rho_frc: jnp.ndarray  # ()
    C: jnp.ndarray  # () alignment metric
    h: jnp.ndarray  # () normalised coefficient
    theta_rad: jnp.ndarray  # () angle between the seen normal and ee z
    zeta: jnp.ndarray  # () progress of the re-alignment rotation
    realign_reset: jnp.ndarray  # () weight of the desired-translation reset
    S_ti_j: jnp.ndarray  # () impedance tank energy after the step
    S_tf_j: jnp.ndarray  # ()
    sigma_i: jnp.ndarray  # ()
    sigma_f: jnp.ndarray  # ()
    beta_i: jnp.ndarray  # ()
    beta_f: jnp.ndarray  # ()
    lam: jnp.ndarray  # () lambda of the force tank
    p_0_d: jnp.ndarray  # (3,) desired position
    R_0_d: jnp.ndarray  # (3, 3) desired orientation
    x_err_ee: jnp.ndarray  # (6,) pose error x - x_d
    f_d_ee: jnp.ndarray  # (6,) policy force
    f_f_ee: jnp.ndarray  # (6,) PI force law output (before rho_frc and the tank)
    f_cmd_ee: jnp.ndarray  # (6,) total commanded wrench
    P_var_w: jnp.ndarray  # () power the guarded variable spring injects [W]
    P_force_w: jnp.ndarray  # () power the guarded force loop injects [W]
    P_damp_w: jnp.ndarray  # () damping power xdot^T D xdot [W]
    tank_i: tanks.TankStep  # the impedance tank's step (its flows: the passivity ledger)
    tank_f: tanks.TankStep  # the force tank's step


def _blk(R: jnp.ndarray, w: jnp.ndarray) -> jnp.ndarray:
    return jnp.concatenate([R @ w[:3], R @ w[3:]])


@array_args
def init(
    params: ControllerParams, p_0_ee: jnp.ndarray, R_0_ee: jnp.ndarray, policy: WipingPolicy
) -> ControllerState:
    """Controller state at t = 0: rho_align(0), empty integral, tanks at x_t(0)^2 / 2."""
    dtype = p_0_ee.dtype
    return ControllerState(
        rho_align=jnp.asarray(params.rho_align_0, dtype),
        force_integral_ee=jnp.zeros(6, dtype),
        S_ti_j=jnp.asarray(params.S_ti_0_j, dtype),
        S_tf_j=jnp.asarray(params.S_tf_0_j, dtype),
        realign=realign.init(
            p_0_ee, R_0_ee, policy.motion_ee(jnp.asarray(0.0))[:3], params.realign_T_s
        ),
        schedule=None if params.schedule is None else schedule.init_state(params.schedule, dtype),
    )


@array_args
def step(
    params: ControllerParams,
    state: ControllerState,
    sensed: Sensed,
    policy: WipingPolicy,
    *,
    dt: float,
    options: ControllerOptions = DEFAULT_OPTIONS,
) -> tuple[jnp.ndarray, ControllerState, ControlInfo]:
    """One control step: (tau (nv,) [N m], next state, info). See the module docstring."""
    sm = options.smoothing
    s = sensed
    sched = params.schedule
    if sched is not None:  # this step's gains: the fixed ones times exp(r)
        fixed = params
        sched_state = state.schedule
        if sched_state is None:
            sched_state = schedule.init_state(sched, s.p_0_ee.dtype)
        params = schedule.apply(sched, fixed, sched_state.r)
    R = s.R_0_ee
    t = s.t_s
    rho = state.rho_align if options.adaptive_stiffness else jnp.ones_like(state.rho_align)

    # Vision cue (docs/paper_readings.md, reading 10): the held normal, measured in the camera
    # frame at capture time and kept in the base frame; theta is its angle to the ee z axis
    # now (eq. visual_error with the latency accounted for). No normal yet: theta = l_s = 0.
    use_v = options.use_vision
    normal_ok = jnp.asarray(s.vision_ok, bool) & use_v
    theta = jnp.where(normal_ok, so3.angle_between(s.n_s_0, R[:, 2]), 0.0)
    l_s = jnp.where(normal_ok, s.l_s, 0.0)
    if not options.monitor_vision_terms:
        theta_m, l_s_m = jnp.zeros_like(theta), jnp.zeros_like(l_s)
    else:
        theta_m, l_s_m = theta, l_s

    # Re-alignment and the desired pose in the (re-expressed) policy frame.
    x_d_ee = policy.motion_ee(t)
    rs, R_cmd, reset_w = realign.update(
        state.realign,
        t_s=t,
        rho_align=rho,
        rho_threshold=params.realign_rho,
        T_s=params.realign_T_s,
        p_0_ee=s.p_0_ee,
        R_0_ee=R,
        n_s_0=s.n_s_0,
        normal_ok=normal_ok,
        x_d_t_ee=x_d_ee[:3],
        sm=sm,
    )
    p_0_d = rs.offset_0 + rs.R_target_0 @ x_d_ee[:3]
    R_0_d = R_cmd @ so3.exp(x_d_ee[3:])
    x_err = ufic.pose_error_ee(s.p_0_ee, R, p_0_d, R_0_d)  # (6,) ee frame
    v_ee = jnp.concatenate([R.T @ s.v_0_ee[:3], R.T @ s.v_0_ee[3:]])

    # Alignment monitor and shaping functions.
    C, h = monitor.alignment_metric(
        s.f_ext_ee, x_err, theta_m, l_s_m, params.alpha, params.xi, params.gamma, params.C_m
    )
    rho_next = shaping.rho_align_step(state.rho_align, h, params.rho_min, dt, sm)
    if not options.adaptive_stiffness:
        rho_next = state.rho_align
    f_d_ee = policy.force_ee_at(t)
    r_frc = shaping.rho_frc(f_d_ee, x_err, params.delta_c, sm)
    if not options.force_shaping:
        r_frc = jnp.ones_like(r_frc)

    # Impedance: constant rotational spring, variable translational spring, damping.
    Lambda_ee = jnp.zeros((6, 6), R.dtype)
    Lambda_ee = Lambda_ee.at[:3, :3].set(R.T @ s.Lambda_0[:3, :3] @ R)
    Lambda_ee = Lambda_ee.at[3:, 3:].set(R.T @ s.Lambda_0[3:, 3:] @ R)
    D_ee = ufic.damping_ee(params.K_max_ee, params.damping_ratio, Lambda_ee)
    f_const = -(1.0 - _TRANS) * params.K_max_ee * x_err - D_ee * v_ee
    f_var_req = -rho * _TRANS * params.K_max_ee * x_err
    if options.damp_velocity_error:
        # xdot_d of the policy in its (re-expressed) frame; the anchor's own motion during a
        # re-alignment is left out. The tank pays xdot^T D xdot_d through sigma_i.
        xdot_d_ee = jax.jvp(policy.motion_ee, (t,), (jnp.ones_like(t),))[1]
        v_d_ee = jnp.concatenate([R.T @ (rs.R_target_0 @ xdot_d_ee[:3]), jnp.zeros(3, R.dtype)])
        f_var_req = f_var_req + _TRANS * D_ee * v_d_ee
    P_damp = jnp.dot(v_ee, D_ee * v_ee)

    # Force loop (PI in the ee frame), shaped by rho_frc.
    f_f_ee, f_err = ufic.force_pi(
        f_d_ee, s.f_ext_ee, state.force_integral_ee, params.K_p, params.K_i, params.force_axes_ee
    )
    integral = ufic.integrate_force_error(
        state.force_integral_ee, f_err, r_frc, params.force_integral_limit_ns, dt
    )
    f_force_req = r_frc * f_f_ee

    # Energy tanks (without them, options.use_tanks = False, they only keep the books).
    ti = tanks.impedance_tank(
        state.S_ti_j, jnp.dot(v_ee, f_var_req), P_damp,
        params.S_ti_min_j, params.S_ti_max_j, params.valve_band_j, dt, sm,
        guarded=options.use_tanks,
    )  # fmt: skip
    P_damp_f = tanks.force_damping_credit_w(P_damp, ti.beta, options.damping_credit)
    tf, lam, gain_f = tanks.force_tank(
        state.S_tf_j, jnp.dot(v_ee, f_force_req), P_damp_f,
        params.S_tf_min_j, params.S_tf_max_j, params.valve_band_j, dt, sm,
        guarded=options.use_tanks,
    )  # fmt: skip
    sigma_i, S_ti, S_tf = ti.sigma, ti.S_next_j, tf.S_next_j
    sigma_f, beta_i, beta_f = tf.sigma, ti.beta, tf.beta

    f_var = sigma_i * f_var_req
    f_force = gain_f * f_force_req
    f_cmd_ee = f_const + f_var + f_force
    tau = s.J_0_ee.T @ _blk(R, f_cmd_ee) + s.tau_bias

    new_sched = None
    if sched is not None:  # the next step's residual, from this step's signals
        phi = schedule.features(
            l_s=l_s, theta=theta, C=C, h=h, rho_align=rho, rho_frc=r_frc,
            f_ext_z=s.f_ext_ee[2], f_d_z=f_d_ee[2], t_s=t, t_contact_s=sched_state.t_contact_s,
            v_t=v_ee[:3],
        )  # fmt: skip
        new_sched = schedule.update(sched, fixed, sched_state, phi, t, s.f_ext_ee[2], dt)
    new_state = ControllerState(
        rho_align=rho_next,
        force_integral_ee=integral,
        S_ti_j=S_ti,
        S_tf_j=S_tf,
        realign=rs,
        schedule=new_sched,
    )
    info = ControlInfo(
        rho_align=rho,
        rho_frc=r_frc,
        C=C,
        h=h,
        theta_rad=theta,
        zeta=realign.zeta(rs, t, params.realign_T_s),
        realign_reset=reset_w,
        S_ti_j=S_ti,
        S_tf_j=S_tf,
        sigma_i=sigma_i,
        sigma_f=sigma_f,
        beta_i=beta_i,
        beta_f=beta_f,
        lam=lam,
        p_0_d=p_0_d,
        R_0_d=R_0_d,
        x_err_ee=x_err,
        f_d_ee=f_d_ee,
        f_f_ee=f_f_ee,
        f_cmd_ee=f_cmd_ee,
        P_var_w=jnp.dot(v_ee, f_var),
        P_force_w=jnp.dot(v_ee, f_force),
        P_damp_w=P_damp,
        tank_i=ti,
        tank_f=tf,
    )
    return tau, new_state, info
