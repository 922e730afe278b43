"""The training objective: weighted terms of one environment's recorded `Trajectory`.

    loss(theta, scene, key) = sum_t  w_t * term_t(rollout(to_params(theta), scene, key))

Terms (per environment; `LossConfig` holds the weights):
    force      MSE of f_ext_ee z (observer estimate, as the paper's metric) against
               rho_frc f_d z (force_target="rho_frc", the paper's Fig. 3c) or f_d z [N^2]
    motion     mean |p_0_ee - p_0_d|^2 [mm^2] (the paper's motion metric), over the whole
               run. Degenerate over the first seconds: rho_align starts at 0 and, while it
               is at or below realign_rho, the law resets p_0_d to p_0_ee every step, so
               those samples are 0 by construction and dL/dC_m (and the other monitor
               gains' alpha, xi, gamma) through this term measures when the re-alignment
               releases p_0_d, not how well the tool tracks. This term has no settled
               window (settle_s is the force terms'); the metrics' after-alignment window
               is `metrics.trajectory_metrics(aligned_rho=...)`, and `path` below is the
               term that cannot be won by staying in re-alignment.
    path       mean |v_ee - v_d|^2 in the tool plane (ee x, y) [(mm/s)^2]: v_ee the tool's
               velocity R_0_ee(t)^T (p_0_ee(t + tau) - p_0_ee(t)) / tau, v_d the policy's
               (x_d(t + tau) - x_d(t)) / tau, tau = `path_window` recorded samples (0.1 s at
               the default record_every). Needed because `motion` alone is gameable: while
               rho_align <= realign_rho the law resets p_0_d to p_0_ee, so gains that keep
               rho_align at 0 (alpha, xi large, C_m small) make motion = 0 while the tool
               never wipes; a (1+1)-ES found exactly that (loss 28 -> 13.6 in 97
               evaluations, measured) before this term existed. A velocity and not a
               position against the path anchored at t = 0, because the law re-anchors the
               policy where the hold ends: a position error would then hold a constant
               offset x_d(t_release) - x_d(0) that oscillates with the release time (the
               circle), a velocity error does not. A tool that stands still scores
               |v_d|^2 ~ (r w)^2 = 6400 (mm/s)^2.
    alignment  mean over contact samples of 2 (1 - cos a) (180/pi)^2 ~ a^2 [deg^2], a the
               angle between the tool z and the true normal into the surface; the contact
               mask (true normal force > 0.5 N) is a stop-gradient weight
    contact    after the first contact, mean sigmoid((f_min - f_true z) / width): the soft
               fraction of time out of contact (f_min = 0.5 N, width 0.5 N) [-]
    tank       mean relu(S_min + margin - S)^2 over both tanks [J^2]: tank depletion
    force_settled       MSE of f_ext_ee z against the same target, from `settle_s` (0.5 s)
                        after the first contact on [N^2]: the tracking error once the
                        impact has passed (its root is metrics' force_rmse_settled_n)
    force_true_settled  the same with the true contact force f_true_ee z [N^2]
                        (force_true_rmse_settled_n)
    impact     the peak true normal force f_true_ee z within `settle_s` of the first
               contact [N] (impact_peak_n; the recorded samples, every record_every steps)
    torque     sum over the joints of max(0, peak |tau_j| / limit_j - (1 - torque_margin)),
               the commanded torques on the recorded samples against
               `robot.JOINT_TORQUE_LIMITS_NM` (what the batch's `ok_torque_limits` checks;
               a real Panda stops past them). Absolute in either form (0 at Table I);
               weight 0 by default (added 2026-12-24: a schedule run failed 16 of 256
               sampled curvatures by these limits alone, docs/tuning.md)
The first-contact time is read from the trajectory's contact mask (stop-gradient), so the
windows move with the gains but are not differentiated through.
Weights of the absolute form, `LossConfig()` (the tuner's default until 2026-12-15; the
tuner now uses `LossConfig.relative_preset()`, below; measurements in docs/tuning.md):
force_settled and force_true_settled 20 per N^2 (Table I's settled RMSE of ~0.14 N scores 0.4 each), motion 0.01
per mm^2 (10 mm RMS), path 0.01 per (mm/s)^2 (10 mm/s RMS; standing still costs 64),
alignment 0.1 per deg^2 (~3 deg), contact 10 (10 % of the time out of contact), tank 10 per
J^2 (0.3 J below the margin), impact 0.02 per N (Table I's ~80 N scores 1.6: raising the
force gains, which cuts the settled error, raises the impact, and this term prices it).
`force` (the whole run, the first contact's transient included, which makes the loss ripple
at the 1 % scale: docs/gradients.md) weighs 0; it was the force term of the first objective
(force 1, no settled terms, no impact).

Relative form (`LossConfig.relative`, `relative_preset()`): each performance term of each
curvature divided by Table I's on the same curvature (`relative_terms`; contact and tank,
0 at Table I, stay absolute), so that every curvature counts by its relative change, as
the goals are stated. In absolute form one curvature can set the mean: on the default
training set (11 kinds, 20 s, Table I, exact law) the step curvature's settled force MSE is
6.6 N^2 against 0.015-0.063 on the other ten (docs/tuning.md), so the tuner lowered K_p,z
and K_i,z for the step and the settled force rose on 11 of 11 held-out curvatures (+16 %).

Constraints (relative form only; issue 28): `impact_hinge` and `alignment_hinge` turn the
goals "impact peak and alignment error no higher than Table I's" from trade-offs into
penalties that are 0 while a curvature meets them:
    w_hinge * max(0, term / term_table1 - (1 - hinge_margin))
per curvature, beside the term's own weight (the preset's weights stay as they are). Our
choice, not the paper's: the goal is on the held-out means, and a per-curvature hinge is
stricter (every curvature at or below Table I's implies the mean); it is linear, so its
price per 1 % of excess is w_hinge / 100 whatever the excess, and a weight of 10 makes 1 %
more impact cost as much as 10 % of settled force error. The margin (e.g. 0.02) aims below
Table I, so that held-out curvatures the run did not see also stay below. 0 (the default):
off, and the loss is exactly the preset's.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from vaufic_jax import metrics, robot, rollout
from vaufic_jax.controller import ControllerParams
from vaufic_jax.policy import WipingPolicy, paper_policy
from vaufic_jax.tuning.params import Theta, TuningError, to_params


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Weights and constants of the training objective (module docstring: the terms)."""

    force: float = 0.0  # per N^2
    motion: float = 0.01  # per mm^2
    path: float = 0.01  # per (mm/s)^2
    alignment: float = 0.1  # per deg^2
    contact: float = 10.0  # per unit fraction of time out of contact
    tank: float = 10.0  # per J^2
    force_settled: float = 20.0  # per N^2, observer, from settle_s after the first contact
    force_true_settled: float = 20.0  # per N^2, true contact force, same window
    impact: float = 0.02  # per N of the first-contact peak of the true normal force
    force_target: str = "rho_frc"  # "rho_frc" (the paper's metric) or "f_d"
    contact_force_n: float = 0.5  # f_min of the contact-loss sigmoid (= rollout.CONTACT_FORCE_N)
    contact_width_n: float = 0.5  # width of the sigmoid
    tank_margin_j: float = 0.5  # penalty starts at S_min + margin
    path_window: int = 10  # recorded samples over which the path velocity is taken
    settle_s: float = metrics.SETTLE_S  # the impact window after the first contact [s]
    relative: bool = False  # terms relative to Table I's per curvature (module docstring)
    impact_hinge: float = 0.0  # per unit of impact / Table I's above 1 - hinge_margin
    alignment_hinge: float = 0.0  # per unit of alignment / Table I's above 1 - hinge_margin
    hinge_margin: float = 0.0  # the hinges start this fraction below Table I's value
    torque: float = 0.0  # per unit of peak |tau_j| / limit_j above 1 - torque_margin, summed
    torque_margin: float = 0.05  # the torque term starts this fraction below the limits

    TERMS = (
        "force", "motion", "path", "alignment", "contact", "tank",
        "force_settled", "force_true_settled", "impact", "torque",
    )  # fmt: skip
    HINGES = (("impact_hinge", "impact"), ("alignment_hinge", "alignment"))  # (weight, term)

    @classmethod
    def relative_preset(cls) -> LossConfig:
        """The relative objective's weights: at Table I every performance term is 1, so a
        weight is the price of a 100 % change of that term (on every curvature)."""
        return cls(force=0.0, motion=1.0, path=1.0, alignment=0.5, contact=10.0, tank=10.0,
                   force_settled=1.0, force_true_settled=1.0, impact=1.0, relative=True)  # fmt: skip

    def __post_init__(self) -> None:
        self.validate()  # built valid

    def absolute_form(self) -> LossConfig:
        """The same weights scoring absolute terms (Table I's own terms are taken with it):
        relative off, and the hinges, which read relative terms, off too."""
        return dataclasses.replace(self, relative=False, impact_hinge=0.0, alignment_hinge=0.0)

    def validate(self) -> LossConfig:
        for t in self.TERMS:
            w = getattr(self, t)
            if not (math.isfinite(w) and w >= 0):
                raise TuningError(f"loss weight {t} must be finite and >= 0, got {w}")
        if self.force_target not in ("rho_frc", "f_d"):
            raise TuningError(f"force_target must be rho_frc or f_d, got {self.force_target!r}")
        if not (self.contact_width_n > 0 and self.tank_margin_j >= 0):
            raise TuningError("contact_width_n must be > 0 and tank_margin_j >= 0")
        if self.path_window < 1:
            raise TuningError(f"path_window must be >= 1 sample, got {self.path_window}")
        if not self.settle_s >= 0:
            raise TuningError(f"settle_s must be >= 0, got {self.settle_s}")
        for h, _ in self.HINGES:
            w = getattr(self, h)
            if not (math.isfinite(w) and w >= 0):
                raise TuningError(f"loss weight {h} must be finite and >= 0, got {w}")
            if w > 0 and not self.relative:
                raise TuningError(f"{h} is relative to Table I's term: it needs relative=True")
        for name in ("hinge_margin", "torque_margin"):
            m = getattr(self, name)
            if not (math.isfinite(m) and 0 <= m < 1):
                raise TuningError(f"{name} must be in [0, 1), got {m}")
        return self

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LossConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        bad = set(d) - known
        if bad:
            raise TuningError(f"unknown loss settings {sorted(bad)}; known: {sorted(known)}")
        types = {f.name: type(getattr(cls(), f.name)) for f in dataclasses.fields(cls)}
        return cls(**{k: _parse(types[k], v) for k, v in d.items()}).validate()

    def with_overrides(self, spec: str) -> LossConfig:
        """`"force=1,motion=0.02"` (the command line's --weights) on top of self."""
        d = dataclasses.asdict(self)
        for item in filter(None, (s.strip() for s in spec.split(","))):
            if "=" not in item:
                raise TuningError(f"--weights entries are name=value, got {item!r}")
            k, v = item.split("=", 1)
            d[k.strip()] = v.strip()
        return LossConfig.from_dict(d)


def _parse(kind: type, v: Any) -> Any:
    if kind is bool and isinstance(v, str):
        if v.lower() not in ("0", "1", "true", "false"):
            raise TuningError(f"a boolean loss setting takes 0/1/true/false, got {v!r}")
        return v.lower() in ("1", "true")
    return kind(v)


# Terms made relative in the relative form, and the floor [the term's unit] under Table I's
# value that the division takes (a term of ~0 at Table I would otherwise explode).
RELATIVE_FLOORS = {
    "force": 1e-4, "motion": 1.0, "path": 1.0, "alignment": 0.01, "force_settled": 1e-4,
    "force_true_settled": 1e-4, "impact": 1.0,
}  # fmt: skip


def relative_terms(terms: dict[str, jax.Array], ref: dict[str, jax.Array]) -> dict:
    """terms / max(ref, floor) for `RELATIVE_FLOORS`' terms (ref: Table I's on the same
    curvature, stop-gradient), the others as they are."""
    return {
        t: v / jnp.maximum(jax.lax.stop_gradient(ref[t]), RELATIVE_FLOORS[t])
        if t in RELATIVE_FLOORS else v
        for t, v in terms.items()
    }  # fmt: skip


def loss_terms(
    traj: rollout.Trajectory,
    params: ControllerParams,
    cfg: LossConfig,
    policy: WipingPolicy | None = None,
) -> dict[str, jax.Array]:
    """The unweighted terms (scalars) of one environment's trajectory (module docstring).

    policy: the trajectory's policy (default: the paper's), for the path velocity."""
    policy = paper_policy() if policy is None else policy
    fz = traj.f_ext_ee[:, 2]
    fd = traj.f_d_ee[:, 2]
    target = traj.rho_frc * fd if cfg.force_target == "rho_frc" else fd
    force = jnp.mean((fz - target) ** 2)

    e_mm = 1e3 * (traj.p_0_ee - traj.p_0_d)
    motion = jnp.mean(jnp.sum(e_mm**2, axis=-1))

    # Path: tool velocity in the tool plane against the policy's, over `path_window` samples.
    k = cfg.path_window
    if traj.t_s.shape[0] <= k:
        raise TuningError(f"path_window={k} needs more than {k} recorded samples")
    x_d = jax.vmap(policy.motion_ee)(traj.t_s)[:, :2]  # (n, 2) ee frame
    tau = (traj.t_s[k:] - traj.t_s[:-k])[:, None]  # (n - k, 1) [s]
    dp_ee = jnp.einsum("nji,nj->ni", traj.R_0_ee[:-k], traj.p_0_ee[k:] - traj.p_0_ee[:-k])
    dv_mm_s = 1e3 * (dp_ee[:, :2] - (x_d[k:] - x_d[:-k])) / tau
    path = jnp.mean(jnp.sum(dv_mm_s**2, axis=-1))

    contact = jax.lax.stop_gradient(traj.in_contact.astype(fz.dtype))
    cos = jnp.sum(traj.R_0_ee[:, :, 2] * -traj.surface_normal_0, axis=-1)
    a2_deg2 = 2.0 * (1.0 - cos) * (180.0 / math.pi) ** 2
    alignment = jnp.sum(contact * a2_deg2) / jnp.maximum(jnp.sum(contact), 1.0)

    after = jax.lax.cummax(contact, axis=0)
    after = jnp.where(jnp.sum(after) > 0, after, jnp.ones_like(after))  # never touched: all
    out = jax.nn.sigmoid((cfg.contact_force_n - traj.f_true_ee[:, 2]) / cfg.contact_width_n)
    contact_loss = jnp.sum(after * out) / jnp.sum(after)

    # After the first contact: the settled window and the impact window.
    any_contact = jnp.any(contact > 0)
    t_first = jnp.where(any_contact, traj.t_s[jnp.argmax(contact)], jnp.inf)
    settled = jax.lax.stop_gradient((traj.t_s >= t_first + cfg.settle_s).astype(fz.dtype))
    n_settled = jnp.maximum(jnp.sum(settled), 1.0)
    force_settled = jnp.sum(settled * (fz - target) ** 2) / n_settled
    force_true_settled = jnp.sum(settled * (traj.f_true_ee[:, 2] - target) ** 2) / n_settled
    impact_window = (traj.t_s >= t_first) & (traj.t_s < t_first + cfg.settle_s)
    impact = jnp.max(jnp.where(impact_window, traj.f_true_ee[:, 2], 0.0))

    relu2 = lambda x: jnp.maximum(x, 0.0) ** 2  # noqa: E731
    tank = jnp.mean(
        relu2(params.S_ti_min_j + cfg.tank_margin_j - traj.S_ti_j)
        + relu2(params.S_tf_min_j + cfg.tank_margin_j - traj.S_tf_j)
    )
    # Torque: each joint's peak commanded |tau| over its limit (the batch's ok_torque_limits
    # on the same recorded samples), past 1 - torque_margin.
    peak = jnp.max(jnp.abs(traj.tau_nm), axis=0) / jnp.asarray(robot.JOINT_TORQUE_LIMITS_NM)
    torque = jnp.sum(jnp.maximum(peak - (1.0 - cfg.torque_margin), 0.0))
    return {
        "force": force,
        "motion": motion,
        "path": path,
        "alignment": alignment,
        "contact": contact_loss,
        "tank": tank,
        "force_settled": force_settled,
        "force_true_settled": force_true_settled,
        "impact": impact,
        "torque": torque,
    }


def hinge_terms(scored: dict[str, jax.Array], cfg: LossConfig) -> dict[str, jax.Array]:
    """The constraints' penalties (unweighted), max(0, scored term - (1 - hinge_margin)),
    of relative terms `scored` (`relative_terms`: 1 = Table I's value on the curvature);
    {} unless cfg.relative (module docstring, "Constraints")."""
    if not cfg.relative:
        return {}
    return {h: jnp.maximum(scored[t] - (1.0 - cfg.hinge_margin), 0.0)
            for h, t in LossConfig.HINGES if getattr(cfg, h) > 0}  # fmt: skip


def weighted(terms: dict[str, jax.Array], cfg: LossConfig) -> jax.Array:
    """The loss of `terms` (relative ones where cfg.relative: the hinges read them)."""
    total = sum(getattr(cfg, t) * terms[t] for t in LossConfig.TERMS)
    return total + sum(getattr(cfg, h) * v for h, v in hinge_terms(terms, cfg).items())


def make_loss_fn(
    model: Any,
    config: rollout.LoopConfig,
    loss_cfg: LossConfig,
    base: ControllerParams,
    policy: WipingPolicy | None = None,
    rollout_fn: Callable = rollout.rollout,
) -> Callable[[Theta, rollout.Scene, jax.Array], tuple[jax.Array, tuple]]:
    """loss(theta, scene, key) -> (weighted loss, (terms, failed)) for ONE environment; the
    terms are the absolute ones in either form. With loss_cfg.relative, scene is (scene,
    ref): Table I's terms on it (`reference_data`).

    rollout_fn: `rollout.rollout` or a drop-in with its signature (the tests' float64 loop).
    """
    policy = paper_policy() if policy is None else policy
    loss_cfg.validate()

    def loss(theta, scene, key):
        if loss_cfg.relative:  # scene = (scene, Table I's terms on it): `reference_data`
            scene, ref = scene
        params = to_params(theta, base)
        traj = rollout_fn(params, scene, policy, key, model=model, config=config)
        terms = loss_terms(traj, params, loss_cfg, policy)
        scored = relative_terms(terms, ref) if loss_cfg.relative else terms
        return weighted(scored, loss_cfg), (terms, traj.failed)

    return loss


def ensemble_loss(
    loss_fns: tuple[Callable, ...], contacts: tuple[str, ...], relative: bool
) -> Callable[[Theta, Any, jax.Array], tuple[jax.Array, tuple]]:
    """One environment's loss under several contact models (`TunerConfig.contact` a tuple):
    the mean of `loss_fns` (one per model, `make_loss_fn`), each its own rollout of the same
    scene and noise key. With a relative loss the scene is (scene, (Table I's terms under
    each model)), each model's terms relative to Table I under that model. failed: any
    model's rollout failed. terms: each term's mean over the models, and `term@model`."""
    if len(loss_fns) != len(contacts) or len(contacts) < 2:
        raise TuningError(f"an ensemble needs >= 2 loss functions, one per contact: {contacts}")

    def loss(theta, scene, key):
        if relative:
            scene, refs = scene
            scenes = [(scene, ref) for ref in refs]
        else:
            scenes = [scene] * len(contacts)
        outs = [f(theta, s, key) for f, s in zip(loss_fns, scenes, strict=True)]
        value = sum(v for v, _ in outs) / len(outs)
        failed = jnp.any(jnp.stack([fl for _, (_, fl) in outs]))
        terms = {t: sum(tm[t] for _, (tm, _) in outs) / len(outs) for t in LossConfig.TERMS}
        for c, (_, (tm, _)) in zip(contacts, outs, strict=True):
            terms.update({f"{t}@{c}": tm[t] for t in LossConfig.TERMS})
        return value, (terms, failed)

    return loss
