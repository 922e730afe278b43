"""Which open choices make the paper's experiment act as the paper's Fig. 3 describes.

    python experiments/studies/fig3_identification/fig3_identification.py \\
        --out experiments/studies/fig3_identification/results/cpu [--only GROUP,...]

The paper's experiment (its surface, policy, start, Table I) is run once per variant of
one open choice (or a combination), and each run is scored against the paper's description
of its Fig. 3 (Sec. IV, `DESCRIPTION`): rho_align reaches 1 by 5 s; it dips below 0.5 while
wiping and a re-alignment starts mid-run; rho_frc falls where the path descends and
recovers; the whole-run motion and force errors within the paper's; the tanks within their
limits, S_t,f at 2 J.

Variants that are traced (controller parameters, the start configuration, the observer's
noise and bias) run as one vmapped program per group; a group is the variants sharing the
loop's static configuration (contact parameters, vision rate and latency), so each group
compiles once (the persistent cache keeps it). Each group's rows and traces are written to
`DIR/groups/GROUP.json` / `.npz` as soon as it finishes, and a re-run skips a group whose
files hold the same variants (resumable). Then `DIR/study.json` (every row, the checks, the
C decomposition), `DIR/study.md` (the table) and the figures (`panels_*.png`: a reading's
Fig. 3 panels against the described behaviour, `summary.png`: every variant's checks).

JAX vision (64x48 depth frames, 3 FPS, 300 ms) and the smooth contact, 20 s, as the paper's
experiment's ablations run (`vaufic_jax.commands.paper`).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import pathlib
import sys
import time
from typing import Any

import vaufic_jax  # first: sets the XLA CPU flag before jax loads

# isort: split
import jax
import jax.numpy as jnp
import numpy as np
from vaufic_jax.scenes import surfaces

from vaufic_jax import (
    controller,
    experiment,
    metrics,
    outputs,
    passivity,
    robot,
    rollout,
    sensing,
)
from vaufic_jax.contact import SmoothContactParams
from vaufic_jax.controller import ControllerOptions
from vaufic_jax.policy import paper_policy
from vaufic_jax.vision.depth_noise import DepthNoiseParams

DURATION_S = 20.0
RECORD_EVERY = 10  # 10 ms samples
# rho_frc "decreases, particularly when the robot moves down": its mean where the tool
# descends below its mean where it climbs by more than this
DESCENT_MARGIN = 0.02
WIPING_FROM_S = 5.0  # "Subsequently": after the 0-5 s alignment the description speaks of

# The paper's description of its Fig. 3 (Sec. IV), one check each (`checks`).
DESCRIPTION = {
    "rho_align_1_by_5s": "rho_align initially decreases and then progressively increases over 0-5 s",
    "rho_align_dips_mid_run": "Subsequently, it fluctuates between 0 - 1 whenever the contact "
    "alignment changes (here: below 0.5 after 5 s)",
    "realign_mid_run": "the robot adjusts its posture to align with the contact when rho_align "
    "is zero (here: a re-alignment rotation starts after 5 s)",
    "rho_frc_falls_descending": "rho_frc decreases, particularly when the robot moves down the "
    "surface due to the margin delta_c (here: below 0.9 after 5 s, lower on average by more than "
    "0.02 where the tool descends than where it climbs)",
    "rho_frc_recovers": "increasing rho_frc to one such as at approximately around 7 s (here: "
    "back to >= 0.99 after its lowest point)",
    "motion_within_paper": "absolute mean error of 9, 8 and 4 mm ... root mean square errors "
    "approximately 10, 10 and 6 mm (here: each <= the paper's)",
    "force_within_paper": "mean absolute deviation of app. 2 N ... root mean square error ... "
    "app. 3 N (here: <= 2 N and <= 3 N)",
    "tanks_as_paper": "S_t,i remains below 32 J and decreases ... S_t,f remains constant at 2 J "
    "(here: S_t,i max <= 32 J and min > 1 J, S_t,f min >= 1.9 J)",
}


@dataclasses.dataclass(frozen=True)
class Variant:
    """One reading or setting. factor: the open choice it varies (or "combination").

    params: `controller.make_params` overrides (traced). start: `experiment.StartPose`
    overrides (the start configuration is traced). observer: `sensing.observer_params`
    arguments (traced). contact: `SmoothContactParams` overrides and loop: `LoopConfig`
    overrides (static: one compile per distinct pair, its group)."""

    name: str
    factor: str
    params: dict[str, Any] = dataclasses.field(default_factory=dict)
    start: dict[str, Any] = dataclasses.field(default_factory=dict)
    observer: dict[str, Any] = dataclasses.field(default_factory=dict)
    contact: dict[str, Any] = dataclasses.field(default_factory=dict)
    loop: dict[str, Any] = dataclasses.field(default_factory=dict)
    note: str = ""

    def group(self) -> str:
        parts = [f"{k}-{_label(v)}" for k, v in sorted(self.contact.items())]
        parts += [f"{k}-{_label(v)}" for k, v in sorted(self.loop.items())]
        return "default" if not parts else "_".join(parts).replace(".", "p")


def _label(v: Any) -> str:
    """A loop value in a group's name: a dataclass by its fields that differ from its
    defaults (`depth_noise_params-subpixel-0p16`), anything else as str."""
    if dataclasses.is_dataclass(v):
        d = type(v)()
        return "-".join(f"{f.name}-{getattr(v, f.name)}" for f in dataclasses.fields(v)
                        if getattr(v, f.name) != getattr(d, f.name)) or "default"  # fmt: skip
    return str(v)


# Joint torque bias patterns [N m] for the observer (a real Panda's sensors carry offsets
# of ~0.1-0.5 N m after calibration): one joint at a time would be arbitrary, so a fixed
# pattern over all seven, scaled.
_BIAS_PATTERN = np.array([0.3, -0.5, 0.2, 0.5, -0.2, 0.3, -0.1])


def variants() -> list[Variant]:
    """The study's variants (see the module docstring and README.md)."""
    V = Variant
    out = [V("baseline", "baseline", note="the committed defaults")]
    # eq. rhoDot / h: initial value, rho_min, range of h
    out += [
        V(f"rho_align_0={v:g}", "rho_align_0", params={"rho_align_0": v}) for v in (0.01, 0.1, 1.0)
    ]
    out += [V(f"rho_min={v:g}", "rho_min", params={"rho_min": v}) for v in (0.003, 0.01, 0.03)]
    # the margin C_m and the tactile strength alpha (how C_m is read against C's units)
    out += [V(f"C_m={v:g}", "C_m", params={"C_m": v}) for v in (0.1, 0.2, 0.3, 0.5)]
    out += [V(f"alpha={v:g}", "alpha", params={"alpha": v}) for v in (3.0, 10.0)]
    # re-alignment threshold and T
    out += [
        V(f"realign_rho={v:g}", "realign_rho", params={"realign_rho": v}) for v in (0.05, 0.2, 0.5)
    ]
    out += [V(f"realign_T_s={v:g}", "realign_T_s", params={"realign_T_s": v}) for v in (0.3, 3.0)]
    # delta_c (the force shaping margin)
    out += [V(f"delta_c={v:g}", "delta_c", params={"delta_c": v}) for v in (0.01, 0.02)]
    # start pose and tilt
    out += [V(f"clearance={v:g}", "start", start={"clearance_m": v}) for v in (0.005, 0.03)]
    out += [V(f"tilt={v:g}", "start", start={"tilt_deg": v}) for v in (0.0, 20.0)]
    out += [V("start_y=0.03", "start", start={"xy_s": (0.0, 0.03)})]
    # the observer: torque noise and bias
    out += [V(f"obs_noise={v:g}", "observer", observer={"noise_std_nm": v}) for v in (0.1, 0.5)]
    out += [V(f"obs_bias_x{v:g}", "observer", observer={"bias_nm": (v * _BIAS_PATTERN).tolist()})
            for v in (1.0, 3.0)]  # fmt: skip
    # friction (model-level: its own compile); the paper: lateral forces up to 10 N
    out += [V(f"mu={v:g}", "friction", contact={"friction_mu": v}) for v in (0.3, 0.8)]
    # pad / surface compliance (a 3D-printed part on a table, a foam-backed pad)
    out += [V(f"pad_k={v:g}", "compliance", contact={"stiffness_n_m": v}) for v in (3000.0,)]
    # vision: latency and rate (static), noise off
    out += [
        V("vision_fast", "vision", loop={"vision_latency_steps": 33, "vision_period_steps": 33})
    ]
    out += [V("no_depth_noise", "vision", loop={"depth_noise": False})]
    return out + combinations() + followup()


# Today's depth noise (`DepthNoiseParams()`): subpixel 0.08 px, so the axial sigma
# z^2 subpixel / (f_px B) is 0.084 mm at the flange camera's 0.15 m to the pad's contact
# point (the start pose's camera site is 0.150 m from the ee site). The sweep scales it
# 0.5x-4x through subpixel (sigma is linear in it): 4x is today's model at 0.3 m, or a
# poorly textured part (0.32 px); 11x, a bound beyond this camera's geometry, is today's
# model at 0.5 m (0.93 mm).
NOISE_SCALES = (0.5, 2.0, 4.0, 11.0)
CAMERA_DEPTH_M = 0.15


def followup() -> list[Variant]:
    """The two readings the first runs could not vary (issue 30 follow-up): the depth
    noise's level (`LoopConfig.depth_noise_params`, sigma 0.5x-4x today's, 11x as a bound)
    and the vision latency at the paper's 3 FPS (0 and 100 ms against 300 ms), each alone
    and with the threshold at 0.2; the force tank's damping credit read as the paper writes it
    (`ControllerOptions(damping_credit="both")`: the whole xdot^T D xdot to both tanks),
    alone, from a 5 mm start and with the threshold at 0.2."""
    V = Variant
    base = DepthNoiseParams()
    out = []
    for k in NOISE_SCALES:
        loop = {"depth_noise_params": DepthNoiseParams(subpixel=float(k * base.subpixel))}
        out += [
            V(f"depth_sigma_x{k:g}", "vision", loop=loop),
            V(f"depth_sigma_x{k:g}+realign_rho=0.2", "combination", params={"realign_rho": 0.2},
              loop=loop),
        ]  # fmt: skip
    for lat in (0, 100):
        loop = {"vision_latency_steps": lat}
        out += [
            V(f"vision_latency={lat}ms", "vision", loop=loop),
            V(f"vision_latency={lat}ms+realign_rho=0.2", "combination",
              params={"realign_rho": 0.2}, loop=loop),
        ]  # fmt: skip
    # 30 FPS with a latency below its period, beside "vision_fast" (33 / 33, latency =
    # period; it released no frame before `rollout.vision_clock`'s fix, README).
    out += [
        V(
            "vision_30fps_32ms",
            "vision",
            loop={"vision_latency_steps": 32, "vision_period_steps": 33},
        ),
    ]
    # The default credit again, with its ledger (the first groups kept none): the pairs.
    loop = {"options": ControllerOptions()}
    out += [
        V("credit_impedance_first", "tank_credit", loop=loop, note="the baseline, with its ledger"),
        V("credit_impedance_first+clearance=0.005", "tank_credit", start={"clearance_m": 0.005},
          loop=loop),
    ]  # fmt: skip
    loop = {"options": ControllerOptions(damping_credit="both")}
    out += [
        V("credit_both", "tank_credit", loop=loop,
          note="the paper's literal damping credit: xdot^T D xdot to both tanks"),
        V("credit_both+clearance=0.005", "combination", start={"clearance_m": 0.005}, loop=loop),
        V("credit_both+realign_rho=0.2", "combination", params={"realign_rho": 0.2}, loop=loop),
    ]  # fmt: skip
    return out


def combinations() -> list[Variant]:
    """The combinations that matter (chosen after the single-choice runs): the threshold
    with the initial value (when does the start re-align, how soon is rho_align full), the
    threshold with a lower margin (a mid-run dip), the threshold with the path over the
    crest or a tighter delta_c (rho_frc), and friction up to and past the paper's 10 N with
    the threshold and the margin."""
    V = Variant
    out = [
        V(f"realign_rho={v:g}", "realign_rho", params={"realign_rho": v}) for v in (0.1, 0.15, 0.3)
    ]
    for r0 in (0.01, 0.02, 0.05):
        for rr in (0.05, 0.1, 0.2):
            out.append(V(f"rho_align_0={r0:g}+realign_rho={rr:g}", "combination",
                         params={"rho_align_0": r0, "realign_rho": rr}))  # fmt: skip
    for cm in (0.25, 0.4):
        for rr in (0.1, 0.2):
            out.append(V(f"C_m={cm:g}+realign_rho={rr:g}", "combination",
                         params={"C_m": cm, "realign_rho": rr}))  # fmt: skip
    out += [
        V("start_y=0.03+realign_rho=0.2", "combination", params={"realign_rho": 0.2},
          start={"xy_s": (0.0, 0.03)}),
        V("delta_c=0.02+realign_rho=0.2", "combination", params={"delta_c": 0.02, "realign_rho": 0.2}),
        V("start_y=0.069", "start", start={"xy_s": (0.0, 0.069)}),
        V("start_y=0.069+realign_rho=0.2", "combination", params={"realign_rho": 0.2},
          start={"xy_s": (0.0, 0.069)}),
        V("realign_rho=0.25", "realign_rho", params={"realign_rho": 0.25}),
        V("C_m=0.3+realign_rho=0.2", "combination", params={"C_m": 0.3, "realign_rho": 0.2}),
        V("C_m=0.35+realign_rho=0.2", "combination", params={"C_m": 0.35, "realign_rho": 0.2}),
        V("rho_align_0=0.03+realign_rho=0.3", "combination",
          params={"rho_align_0": 0.03, "realign_rho": 0.3}),
        # The policy's frame at the start matters only where the start does not re-align
        # (rho_align_0 above the threshold): the start pose's frame, tilted or not.
        V("rho_align_0=0.1+tilt=0", "policy_frame", params={"rho_align_0": 0.1},
          start={"tilt_deg": 0.0}),
        V("rho_align_0=0.1+tilt=0+clearance=0.01", "policy_frame", params={"rho_align_0": 0.1},
          start={"tilt_deg": 0.0, "clearance_m": 0.01}),
        V("obs_bias_x3+obs_noise=0.5", "observer",
          observer={"noise_std_nm": 0.5, "bias_nm": (3.0 * _BIAS_PATTERN).tolist()}),
    ]  # fmt: skip
    for mu in (0.67, 1.0, 1.2):
        base = {"friction_mu": mu}
        out += [
            V(f"mu={mu:g}", "friction", contact=base),
            V(f"mu={mu:g}+realign_rho=0.2", "combination", params={"realign_rho": 0.2}, contact=base),
            V(f"mu={mu:g}+C_m=0.5", "combination", params={"C_m": 0.5}, contact=base),
            V(f"mu={mu:g}+rho_align_0=0.02+realign_rho=0.2", "combination",
              params={"rho_align_0": 0.02, "realign_rho": 0.2}, contact=base),
        ]  # fmt: skip
    return out


# --------------------------------------------------------------------------------------------
# Running a group


def _loop_config(v: Variant) -> rollout.LoopConfig:
    return rollout.LoopConfig(
        duration_s=DURATION_S,
        vision="jax",
        record_every=RECORD_EVERY,
        smooth_contact=SmoothContactParams(**v.contact),
        **v.loop,
    )


def _scene(surface, cm, v: Variant) -> rollout.Scene:
    start = experiment.StartPose(**v.start)
    obs = sensing.observer_params(**v.observer) if v.observer else None
    return experiment.make_scene(cm, surface, start, observer=obs)


def run_group(vs: list[Variant]) -> tuple[dict[str, np.ndarray], float]:
    """The variants of one group in one vmapped rollout: (trajectory arrays with a leading
    variant axis, wall time [s])."""
    surface = surfaces.paper_surface()
    cm = experiment.model_for(surface)
    config = _loop_config(vs[0])
    params = jax.tree.map(
        lambda *a: jnp.stack(a), *[controller.make_params(**v.params) for v in vs]
    )
    scenes = jax.tree.map(lambda *a: jnp.stack(a), *[_scene(surface, cm, v) for v in vs])
    m = rollout.put_model(robot.load_model())
    key = jax.random.PRNGKey(0)  # the same noise for every variant: paired comparisons
    fn = jax.jit(
        jax.vmap(
            lambda p, s: rollout.rollout(p, s, paper_policy(), key, model=m, config=config),
            in_axes=(0, 0),
        )
    )
    t0 = time.perf_counter()
    traj = jax.block_until_ready(fn(params, scenes))
    wall = time.perf_counter() - t0
    arrays = {k: np.asarray(v) for k, v in vars(traj).items() if k != "ledger"}
    arrays.update(_ledger_arrays(traj, params))
    return arrays, wall


LEDGER_PREFIX = "ledger__"


def _ledger_arrays(traj: Any, params: controller.ControllerParams) -> dict[str, np.ndarray]:
    """Each variant's passivity ledger (`passivity.ledger_row`) and the two tanks' combined
    excess (`passivity.combined_excess_j`), as `ledger__NAME` arrays (variants,)."""
    init = (params.S_ti_0_j, params.S_tf_0_j)
    lim = (params.S_ti_min_j, params.S_ti_max_j, params.S_tf_min_j, params.S_tf_max_j)
    final = (traj.S_ti_j[:, -1], traj.S_tf_j[:, -1])
    row = passivity.ledger_row(traj.ledger, final, init, lim)
    row["combined_excess_j"] = passivity.combined_excess_j(traj.ledger, init, lim)
    return {LEDGER_PREFIX + k: np.asarray(v) for k, v in row.items()}


def _one(arrays: dict[str, np.ndarray], i: int) -> Any:
    return rollout.Trajectory(**{k: a[i] for k, a in arrays.items()}, ledger=None)


# --------------------------------------------------------------------------------------------
# Scoring against the description


def decompose_C(
    tr: dict[str, np.ndarray], params: controller.ControllerParams
) -> dict[str, np.ndarray]:
    """C's terms per sample: alpha |f . x~| split into its translational and rotational
    products (signed), xi theta, and gamma l_s (= C - the others: every term of eq. error is
    >= 0 but the tactile product's sign)."""
    f, x = tr["f_ext_ee"], tr["x_err_ee"]
    alpha, xi = float(params.alpha), float(params.xi)
    prod = alpha * f * x  # (n, 6) signed
    trans, rot = prod[:, :3].sum(-1), prod[:, 3:].sum(-1)
    vis = xi * tr["theta_rad"]
    curv = tr["C"] - np.abs(trans + rot) - vis
    return {
        "tactile_x": prod[:, 0], "tactile_y": prod[:, 1], "tactile_z": prod[:, 2],
        "tactile_trans": trans, "tactile_rot": rot, "xi_theta": vis, "gamma_ls": curv,
    }  # fmt: skip


def alternative_C(
    tr: dict[str, np.ndarray], params: controller.ControllerParams
) -> dict[str, np.ndarray]:
    """Other readings of eq. error's tactile term on the same samples (a screen: the run
    itself used the code's reading): sum_i |f_i x~_i| (each axis's product in absolute value)
    and |f_ext| |x~| (the product of the norms, translation only)."""
    f, x = tr["f_ext_ee"], tr["x_err_ee"]
    alpha = float(params.alpha)
    vis = float(params.xi) * tr["theta_rad"]
    curv = decompose_C(tr, params)["gamma_ls"]
    return {
        "elementwise_abs": alpha * np.abs(f * x).sum(-1) + vis + curv,
        "norm_product": alpha
        * np.linalg.norm(f[:, :3], axis=-1)
        * np.linalg.norm(x[:, :3], axis=-1)
        + vis
        + curv,
    }


def realign_starts_s(t: np.ndarray, zeta: np.ndarray) -> list[float]:
    """Times [s] where a re-alignment rotation starts (zeta drops below 1)."""
    on = zeta < 1.0
    starts = np.flatnonzero(on & ~np.concatenate([[False], on[:-1]]))
    return [float(t[i]) for i in starts]


def score(tr: dict[str, np.ndarray], params: controller.ControllerParams) -> dict[str, Any]:
    """Metrics, the C decomposition and the checks of `DESCRIPTION` for one run (and its
    passivity ledger where the group's file holds one: groups run after it was added)."""
    ledger = {
        k[len(LEDGER_PREFIX) :]: float(v) for k, v in tr.items() if k.startswith(LEDGER_PREFIX)
    }
    tr = {k: v for k, v in tr.items() if not k.startswith(LEDGER_PREFIX)}
    traj = rollout.Trajectory(**tr, ledger=None)
    m = metrics.trajectory_metrics(traj)
    t = tr["t_s"]
    late = t >= WIPING_FROM_S
    ra, rf = tr["rho_align"], tr["rho_frc"]
    starts = realign_starts_s(t, tr["zeta"])
    mid = [s for s in starts if s >= WIPING_FROM_S]
    # Where the tool descends / climbs: the true surface height under it, along time.
    dh = np.gradient(tr["surface_height_m"], t)
    desc, climb = late & (dh < -1e-3), late & (dh > 1e-3)
    rf_min = float(rf[late].min())
    i_min = int(np.flatnonzero(late)[np.argmin(rf[late])])
    recovered = bool(np.any(rf[i_min:] >= 0.99))
    parts = decompose_C(tr, params)
    C_m = float(params.C_m)
    over = late & (tr["C"] > C_m)
    full = m["rho_align_full_at_s"]
    # A dip counts once rho_align has first been full (>= 0.99) and the wiping is under way.
    after_full = late & (np.cumsum(ra >= metrics.ALIGNED_RHO) > 0)
    mae, rmse = m["motion_mae_mm"], m["motion_rmse_mm"]
    checks = {
        "rho_align_1_by_5s": full is not None and full <= 5.0,
        "rho_align_dips_mid_run": bool(np.any(ra[after_full] < 0.5)),
        "realign_mid_run": len(mid) > 0,
        "rho_frc_falls_descending": bool(
            rf_min < 0.9
            and desc.any()
            and climb.any()
            and rf[desc].mean() < rf[climb].mean() - DESCENT_MARGIN
        ),
        "rho_frc_recovers": bool(rf_min < 0.9 and recovered),
        "motion_within_paper": all(
            a <= b for a, b in zip(mae + rmse, [9, 8, 4, 10, 10, 6], strict=True)
        ),
        "force_within_paper": m["force_mae_n"] <= 2.0 and m["force_rmse_n"] <= 3.0,
        "tanks_as_paper": m["tank_impedance_j"]["max"] <= 32.0
        and m["tank_impedance_j"]["min"] > 1.0
        and m["tank_force_j"]["min"] >= 1.9,
    }
    wiping = {
        "rho_align_min": float(ra[late].min()),
        "rho_align_min_after_full": float(ra[after_full].min()) if after_full.any() else None,
        "time_rho_align_below_0p5_s": float(np.sum(ra[after_full] < 0.5) * (t[1] - t[0])),
        "realign_starts_s": starts,
        "rho_frc_min": rf_min,
        "rho_frc_mean_descending": float(rf[desc].mean()) if desc.any() else None,
        "rho_frc_mean_climbing": float(rf[climb].mean()) if climb.any() else None,
        "C_over_C_m_s": float(np.sum(over) * (t[1] - t[0])),
        "C_max": float(tr["C"][late].max()),
        "C_p95": float(np.percentile(tr["C"][late], 95)),
        "C_terms_mean_abs": {k: float(np.mean(np.abs(v[late]))) for k, v in parts.items()},
        "C_terms_at_C_max": {k: float(v[late][np.argmax(tr["C"][late])]) for k, v in parts.items()},
        "C_alternative_max": {
            k: float(v[late].max()) for k, v in alternative_C(tr, params).items()
        },
        "x_err_z_ee_max_mm": float(1e3 * tr["x_err_ee"][late, 2].max()),
        "lateral_force_axis_max_n": float(np.abs(tr["f_true_ee"][late, :2]).max()),
        "x_err_z_ee_min_mm": float(1e3 * tr["x_err_ee"][late, 2].min()),
        "S_tf_min_j": float(tr["S_tf_j"][late].min()),
        "S_tf_end_j": float(tr["S_tf_j"][-1]),
        "S_tf_min_after_full_j": float(tr["S_tf_j"][after_full].min())
        if after_full.any()
        else None,
        "theta_mean_deg": float(np.rad2deg(np.mean(tr["theta_rad"][late]))),
    }
    return {
        "ledger": ledger or None,
        "checks": checks,
        "n_checks": int(sum(checks.values())),
        "wiping": wiping,
        "metrics": {
            k: m[k]
            for k in (
                "motion_mae_mm",
                "motion_rmse_mm",
                "motion_mae_after_align_mm",
                "rho_align_full_at_s",
                "force_mae_n",
                "force_rmse_n",
                "force_true_rmse_settled_n",
                "force_true_min_settled_n",
                "impact_peak_n",
                "lateral_force_max_n",
                "tank_impedance_j",
                "tank_force_j",
                "contact_loss_fraction",
                "alignment_error_deg",
                "failed",
            )
        },
    }


# --------------------------------------------------------------------------------------------
# Files


def _variant_hash(vs: list[Variant]) -> str:
    doc = json.dumps([dataclasses.asdict(v) for v in vs], sort_keys=True, default=str)
    return hashlib.sha1(doc.encode()).hexdigest()[:12]


def load_group(gdir: pathlib.Path, g: str) -> dict[str, np.ndarray]:
    """A finished group's trajectories (leading axis: its variants)."""
    with np.load(gdir / f"{g}.npz") as z:
        return {k: z[k] for k in z.files}


def score_group(vs: list[Variant], arrays: dict[str, np.ndarray]) -> list[dict[str, Any]]:
    rows = []
    for i, v in enumerate(vs):
        tr = {k: a[i] for k, a in arrays.items()}
        rows.append(
            {"variant": dataclasses.asdict(v), **score(tr, controller.make_params(**v.params))}
        )
    return rows


def groups_of(vs: list[Variant]) -> dict[str, list[Variant]]:
    groups: dict[str, list[Variant]] = {}
    for v in vs:
        groups.setdefault(v.group(), []).append(v)
    return groups


# --------------------------------------------------------------------------------------------
# Figures

CHECK_LABELS = {
    "rho_align_1_by_5s": "rho_align = 1\nby 5 s",
    "rho_align_dips_mid_run": "rho_align < 0.5\nafter full",
    "realign_mid_run": "re-alignment\nafter 5 s",
    "rho_frc_falls_descending": "rho_frc falls\ndescending",
    "rho_frc_recovers": "rho_frc\nrecovers",
    "motion_within_paper": "motion MAE,\nRMSE <= paper",
    "force_within_paper": "force MAE,\nRMSE <= paper",
    "tanks_as_paper": "tanks as\nthe paper",
}


def plot_checks(rows: list[dict[str, Any]], path: pathlib.Path) -> None:
    """Every variant's checks against the description: a row per variant, a column per check
    (green: as described), with its C peak after 5 s against C_m."""
    import matplotlib.pyplot as plt

    from vaufic_jax.plots import save_figure

    names = list(CHECK_LABELS)
    grid_ = np.array([[r["checks"][k] for k in names] for r in rows], float)
    fig, ax = plt.subplots(figsize=(11.5, 0.24 * len(rows) + 1.6), constrained_layout=True)
    ax.imshow(grid_, cmap="RdYlGn", vmin=-0.3, vmax=1.3, aspect="auto")
    ax.set_xticks(range(len(names)), [CHECK_LABELS[k] for k in names], fontsize=6.5)
    ax.xaxis.tick_top()
    labels = [
        f"{r['variant']['name']}  (C max {r['wiping']['C_max']:.2f} / C_m "
        f"{controller.make_params(**r['variant']['params']).C_m:g})"
        for r in rows
    ]
    ax.set_yticks(range(len(rows)), labels, fontsize=7)
    for i, r in enumerate(rows):
        ax.text(len(names) - 0.5 + 0.1, i, f"{r['n_checks']}/8", va="center", fontsize=7)
    ax.set_xlim(-0.5, len(names) + 0.3)
    save_figure(fig, path, dpi=130)


def plot_friction(rows: list[dict[str, Any]], path: pathlib.Path) -> None:
    """What makes C exceed C_m: C's peak after 5 s (and its 95th percentile) against the
    friction coefficient, Table I otherwise, with the largest lateral force per axis while
    wiping (the paper: up to 10 N) and C_m = 0.9."""
    import matplotlib.pyplot as plt

    from vaufic_jax.plots import save_figure

    pts = []
    for r in rows:
        v = r["variant"]
        if v["params"] or v["start"] or v["observer"] or v["loop"]:
            continue
        if set(v["contact"]) - {"friction_mu"}:
            continue
        mu = v["contact"].get("friction_mu", SmoothContactParams().friction_mu)
        w = r["wiping"]
        pts.append((mu, w["C_max"], w["C_p95"], w["lateral_force_axis_max_n"]))
    pts.sort()
    mu, cmax, p95, lat = (np.array(c) for c in zip(*pts, strict=True))
    fig, ax = plt.subplots(figsize=(6.0, 3.4), constrained_layout=True)
    ax.plot(mu, cmax, "o-", color="k", label="C, max after 5 s")
    ax.plot(mu, p95, "s--", color="0.5", label="C, 95th percentile")
    ax.axhline(0.9, color="C3", ls="--", label="$C_m$ = 0.9 (Table I)")
    ax.set_xlabel(r"friction coefficient $\mu$ of the pad on the surface")
    ax.set_ylabel("C [-]")
    ax.set_ylim(0, 1.2)
    b = ax.twinx()
    b.plot(mu, lat, "^:", color="C0", label="lateral force, max per axis [N]")
    b.axhline(10.0, color="C0", lw=0.6, ls=":")
    b.set_ylabel("lateral force [N] (dotted: the paper's 10 N)", color="C0")
    lines = ax.get_lines() + b.get_lines()[:1]
    ax.legend(lines, [ln.get_label() for ln in lines], fontsize=7, loc="upper left", frameon=False)
    ax.set_title("the paper's experiment, Table I: C after 5 s against friction", fontsize=9)
    save_figure(fig, path, dpi=130)


def plot_depth_noise(rows: list[dict[str, Any]], path: pathlib.Path) -> None:
    """The depth noise's level against what the vision feeds the monitor: the mean of
    xi theta and gamma l_s after 5 s, C's peak after 5 s against C_m, and the mean seen
    angle theta, at 0 (no noise), 0.5x, 1x (today's), 2x and 4x the axial sigma, Table I."""
    import matplotlib.pyplot as plt

    from vaufic_jax.plots import save_figure

    by = {r["variant"]["name"]: r for r in rows}
    names = [("no_depth_noise", 0.0), ("baseline", 1.0)]
    names += [(f"depth_sigma_x{k:g}", k) for k in NOISE_SCALES]
    pts = sorted((k, by[n]["wiping"]) for n, k in names if n in by)
    k = np.array([p[0] for p in pts])
    w = [p[1] for p in pts]
    n0 = DepthNoiseParams()
    sig = 1e3 * CAMERA_DEPTH_M**2 * n0.subpixel / (n0.stereo_f_px * n0.baseline_m)
    fig, (a, b) = plt.subplots(1, 2, figsize=(8.4, 3.2), constrained_layout=True)
    a.plot(k, [x["C_terms_mean_abs"]["xi_theta"] for x in w], "o-", label=r"$\xi\theta$, mean")
    a.plot(k, [x["C_terms_mean_abs"]["gamma_ls"] for x in w], "s-", label=r"$\gamma l_s$, mean")
    a.plot(k, [x["C_max"] for x in w], "^--", color="k", label="C, max")
    a.axhline(0.9, color="C3", ls="--", lw=0.8, label="$C_m$ = 0.9")
    a.set_yscale("log")
    a.set_xlabel(f"axial depth sigma / today's ({sig:.3f} mm at {CAMERA_DEPTH_M:g} m)")
    a.set_ylabel("after 5 s [-]")
    a.legend(fontsize=7, frameon=False)
    b.plot(k, [x["theta_mean_deg"] for x in w], "o-", color="C2")
    b.set_xlabel("axial depth sigma / today's")
    b.set_ylabel(r"seen angle $\theta$, mean after 5 s [deg]")
    fig.suptitle("the paper's experiment, Table I: the depth noise's level", fontsize=9)
    save_figure(fig, path, dpi=130)


# The tank-credit figure's runs: (name, label, style).
CREDIT_RUNS = (
    ("credit_impedance_first", "credited once (default), 15 mm start", ("C0", "-")),
    ("credit_both", "credited to both (paper's text), 15 mm", ("C3", "-")),
    ("credit_impedance_first+clearance=0.005", "credited once, 5 mm start", ("C0", "--")),
    ("credit_both+clearance=0.005", "credited to both, 5 mm", ("C3", "--")),
)


def plot_tank_credit(traces: dict[str, dict[str, np.ndarray]], path: pathlib.Path) -> None:
    """S_t,f [J] on linear axes under the two damping-credit readings, from the 15 mm and
    the 5 mm start, with the paper's 2 J and the 1.9 J of the tanks' check."""
    import matplotlib.pyplot as plt

    from vaufic_jax.plots import save_figure

    fig, ax = plt.subplots(figsize=(7.0, 3.2), constrained_layout=True)
    for name, label, (color, ls) in CREDIT_RUNS:
        if name in traces:
            tr = traces[name]
            ax.plot(tr["t_s"], tr["S_tf_j"], color=color, ls=ls, lw=1.1, label=label)
    ax.axhline(2.0, color="k", lw=0.7, ls=":", label="2 J (the paper: S_t,f constant)")
    ax.axhline(1.9, color="0.5", lw=0.6, ls=":", label="1.9 J (the check)")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("$S_{t,f}$ [J]")
    ax.set_ylim(1.5, 2.05)
    ax.legend(fontsize=7, frameon=False, loc="lower right", ncol=2)
    ax.set_title("the paper's experiment: the force tank under the two damping credits", fontsize=9)
    save_figure(fig, path, dpi=130)


def plot_compare(
    sel: list[tuple[str, dict[str, np.ndarray], controller.ControllerParams]], path: pathlib.Path
) -> None:
    """The readings' Fig. 3 panels side by side (a column each), the description drawn in:
    a) rho_align (blue), rho_frc (orange dashed), the 5 s mark and the 0.5 line, re-alignment
    starts (dotted); a') C against C_m, with its tactile translational and vision terms;
    b') the motion error per axis [mm] with the paper's MAE in the legend; c) the measured
    force against rho_frc f_d [N]; d) S_t,i and S_t,f [J] with their limits."""
    import matplotlib.pyplot as plt

    from vaufic_jax.plots import save_figure

    n = len(sel)
    fig, axs = plt.subplots(5, n, figsize=(3.4 * n + 0.6, 9.0), sharex=True, squeeze=False,
                            height_ratios=[1.0, 1.0, 1.0, 0.9, 0.9], constrained_layout=True)  # fmt: skip
    for j, (name, tr, params) in enumerate(sel):
        t = tr["t_s"]
        a = axs[0, j]
        a.plot(t, tr["rho_align"], color="C0", lw=1.2, label=r"$\rho_{align}$")
        a.plot(t, tr["rho_frc"], color="C1", lw=1.0, ls="--", label=r"$\rho_{frc}$")
        a.axvline(5.0, color="k", lw=0.7, ls=":")
        a.axhline(0.5, color="0.5", lw=0.6, ls=":")
        for s in realign_starts_s(t, tr["zeta"]):
            a.axvline(s, color="C2", lw=0.9, ls="-.")
        a.set_ylim(-0.05, 1.1)
        a.set_title(name, fontsize=8)
        parts = decompose_C(tr, params)
        b = axs[1, j]
        b.plot(t, tr["C"], color="k", lw=0.9, label="C")
        b.plot(
            t, parts["tactile_trans"], color="C3", lw=0.7, label=r"$\alpha f_t \cdot \tilde{x}_t$"
        )
        b.plot(t, parts["xi_theta"] + parts["gamma_ls"], color="C4", lw=0.7,
               label=r"$\xi\theta + \gamma l_s$")  # fmt: skip
        b.axhline(float(params.C_m), color="C3", ls="--", lw=0.8, label="$C_m$")
        b.set_ylim(-1.0, 2.0)
        e = 1e3 * (tr["p_0_ee"] - tr["p_0_d"])
        c = axs[2, j]
        for i, ax_n in enumerate("xyz"):
            mae = np.mean(np.abs(e[:, i]))
            c.plot(t, e[:, i], color=f"C{i}", lw=0.7, label=f"{ax_n}: MAE {mae:.1f}")
        c.set_ylim(-60, 60)
        f = axs[3, j]
        f.plot(t, tr["rho_frc"] * tr["f_d_ee"][:, 2], "--", color="k", lw=0.8)
        f.plot(t, tr["f_ext_ee"][:, 2], color="C0", lw=0.7)
        fe = tr["f_ext_ee"][:, 2] - tr["rho_frc"] * tr["f_d_ee"][:, 2]
        f.text(0.98, 0.05, f"MAE {np.mean(np.abs(fe)):.2f} N, RMSE {np.sqrt(np.mean(fe**2)):.2f} N",
               transform=f.transAxes, ha="right", fontsize=6.5)  # fmt: skip
        f.set_ylim(-1, 22)
        d = axs[4, j]
        d.plot(t, tr["S_ti_j"], color="C0", lw=1.0, label="$S_{t,i}$")
        d.plot(t, tr["S_tf_j"], color="C1", lw=1.0, label="$S_{t,f}$")
        for v in (32.0, 2.0, 1.0):
            d.axhline(v, color="C3", lw=0.5, ls="--")
        d.set_yscale("log")
        d.set_xlabel("t [s]")
        for ax in (a, b, c):
            ax.legend(fontsize=5.5, loc="upper right", ncol=2, frameon=False)
        if j == 0:
            a.set_ylabel("a) shaping")
            b.set_ylabel("a') C [-]")
            c.set_ylabel("b') x - x_d [mm]")
            f.set_ylabel("c) f_z^ee [N]")
            d.set_ylabel("d) tanks [J]")
        axs[-1, j].set_xlim(0, float(t[-1]) + float(t[1] - t[0]))
    fig.suptitle(
        "dotted: 5 s (rho_align = 1 by then, the paper) and 0.5; dash-dot: a "
        "re-alignment starts; paper: motion MAE 9 / 8 / 4 mm, force MAE ~2 N",
        fontsize=8,
    )
    save_figure(fig, path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--only", default="", help="comma-separated groups to run (default: all)")
    args = ap.parse_args()
    vaufic_jax.enable_compile_cache()
    gdir = args.out / "groups"
    gdir.mkdir(parents=True, exist_ok=True)
    only = [g for g in args.only.split(",") if g]
    for g, vs in groups_of(variants()).items():
        if only and g not in only:
            continue
        h = _variant_hash(vs)
        jpath, npath = gdir / f"{g}.json", gdir / f"{g}.npz"
        prior = outputs.read_json(jpath) if jpath.exists() else None
        if prior is not None and prior.get("variants_hash") == h and npath.exists():
            print(f"group {g}: run kept, rescored", flush=True)
            arrays, doc = load_group(gdir, g), prior
        else:
            print(f"group {g}: {len(vs)} variants ...", flush=True)
            t0 = time.perf_counter()
            arrays, wall = run_group(vs)
            doc = {
                "provenance": outputs.provenance(),
                "group": g,
                "variants_hash": h,
                "wall_s": time.perf_counter() - t0,
                "run_s": wall,
            }
            with outputs.atomic_target(npath) as tmp:
                with open(tmp, "wb") as f:
                    np.savez_compressed(f, **arrays)
        doc["rows"] = score_group(vs, arrays)
        outputs.write_atomic(jpath, outputs.dumps(doc))
        for r in doc["rows"]:
            print(f"  {r['variant']['name']:24s} {r['n_checks']}/8",
                  "".join(str(int(c)) for c in r["checks"].values()))  # fmt: skip
    if not only:
        summarize(args.out, gdir)


# Columns of the panels figures: the readings worth looking at side by side (README.md).
PANELS = {
    "panels_start.png": ("baseline", "rho_align_0=0.1", "rho_align_0=0.03+realign_rho=0.3",
                         "realign_rho=0.25"),
    "panels_dip.png": ("C_m=0.25+realign_rho=0.2", "C_m=0.35+realign_rho=0.2",
                       "mu=1.2+realign_rho=0.2", "start_y=0.069+realign_rho=0.2"),
    "panels_followup.png": ("credit_impedance_first", "credit_both", "depth_sigma_x4",
                            "vision_latency=0ms"),
}  # fmt: skip


def _fmt(x: Any, nd: int = 1) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, list):
        return " / ".join(f"{v:.{nd}f}" for v in x)
    return f"{x:.{nd}f}"


def table_md(rows: list[dict[str, Any]]) -> str:
    """One line per variant: the checks (1/0 in `DESCRIPTION`'s order) and the numbers."""
    head = ("| variant | checks | rho_align = 1 at [s] | min after full | re-alignments after 5 s "
            "| rho_frc min | C max after 5 s (C_m) | lateral max [N] | motion MAE x/y/z [mm] "
            "| motion RMSE x/y/z [mm] | force MAE / RMSE [N] | true RMSE settled / min [N] "
            "| S_t,f min / end [J] | tanks' combined excess [J] |")  # fmt: skip
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        w, m, v = r["wiping"], r["metrics"], r["variant"]
        C_m = float(controller.make_params(**v["params"]).C_m)
        mid = [s for s in w["realign_starts_s"] if s >= WIPING_FROM_S]
        lines.append(
            f"| {v['name']} | {''.join(str(int(c)) for c in r['checks'].values())} "
            f"| {_fmt(m['rho_align_full_at_s'], 2)} | {_fmt(w['rho_align_min_after_full'], 2)} "
            f"| {len(mid)} | {w['rho_frc_min']:.2f} | {w['C_max']:.2f} ({C_m:g}) "
            f"| {w['lateral_force_axis_max_n']:.1f} | {_fmt(m['motion_mae_mm'])} "
            f"| {_fmt(m['motion_rmse_mm'])} | {m['force_mae_n']:.2f} / {m['force_rmse_n']:.2f} "
            f"| {m['force_true_rmse_settled_n']:.2f} / {_fmt(m['force_true_min_settled_n'])} "
            f"| {m['tank_force_j']['min']:.2f} / {w['S_tf_end_j']:.2f} "
            f"| {_fmt(r['ledger'] and r['ledger']['combined_excess_j'], 3)} |"
        )
    return "\n".join(lines) + "\n"


def summarize(out: pathlib.Path, gdir: pathlib.Path) -> None:
    """study.json, study.md and the figures from every group's files."""
    rows, traces = [], {}
    for g in groups_of(variants()):
        doc = outputs.read_json(gdir / f"{g}.json")
        arrays = load_group(gdir, g)
        for i, r in enumerate(doc["rows"]):
            r["group"] = g
            rows.append(r)
            if r["variant"]["name"] in {n for cols in PANELS.values() for n in cols} | {
                c[0] for c in CREDIT_RUNS
            }:
                traces[r["variant"]["name"]] = {k: a[i] for k, a in arrays.items()}
    best = max(rows, key=lambda r: r["n_checks"])
    doc = {
        "provenance": outputs.provenance(),
        "description": DESCRIPTION,
        "settings": {"duration_s": DURATION_S, "vision": "jax", "contact": "smooth",
                     "record_every": RECORD_EVERY, "wiping_from_s": WIPING_FROM_S},
        "n_variants": len(rows),
        "n_checks_max": best["n_checks"],
        "passing": {k: [r["variant"]["name"] for r in rows if r["checks"][k]] for k in DESCRIPTION},
        "rows": {r["variant"]["name"]: r for r in rows},
    }  # fmt: skip
    outputs.write_atomic(out / "study.json", outputs.dumps(doc))
    text = ("# Fig. 3 identification: every variant against the paper's description\n\n"
            "Checks, in order: " + ", ".join(DESCRIPTION) + " (1: as described).\n\n"
            + table_md(rows))  # fmt: skip
    outputs.write_atomic(out / "study.md", text)
    plot_checks(rows, out / "checks.png")
    plot_friction(rows, out / "friction.png")
    plot_depth_noise(rows, out / "depth_noise.png")
    plot_tank_credit(traces, out / "tank_credit.png")
    for name, cols in PANELS.items():
        sel = [(c, traces[c], controller.make_params(**doc["rows"][c]["variant"]["params"]))
               for c in cols if c in traces]  # fmt: skip
        plot_compare(sel, out / name)
    print(f"wrote {out / 'study.json'}, study.md, checks.png, friction.png, depth_noise.png, "
          "tank_credit.png, "
          + ", ".join(PANELS))  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
