"""Gradient-based tuning of VA-UFIC's gains through the whole MJX loop (and a baseline).

    theta (log-space gains)  --to_params-->  ControllerParams  --rollout-->  Trajectory
    Trajectory --loss_terms--> weighted loss;  jax.value_and_grad over all of it;  optax.adam

What is differentiated, and how (every choice named):
- Parameters: `K_max_ee` (6,), `C_m`, `alpha`, `xi`, `gamma` by default; `K_p`, `K_i` (6,),
  `delta_c` on request. All are positive, so the optimiser works on theta = log(value),
  clipped in log space to `BOUNDS` (physical ranges: translational stiffness 50-5000 N/m,
  z 1-500 N/m, rotational 10-1000 N m/rad, ...). Outside a bound the clip's gradient is 0,
  so after every update theta is also projected back onto its box (the optimiser's state is
  not reset). `to_params` writes exp(theta) into a validated `make_params()` base with
  `.replace` inside jit. Inactive entries (the force PI's x, y, rotational axes are off by
  `force_axes_ee`) get an exactly zero gradient and stay at Table I.
- Law: the smooth surrogate (`Smoothing(enabled=True, temperature)`) during training; the
  exact law for every evaluation. Physics: `solver_iterations=1` during training (reverse
  mode cannot go through MJX's solver `while_loop` otherwise: docs/mjx_facts.md); the scene's
  normal iterations for evaluation.
- Horizon: 12 s of simulated time per training rollout by default (a flag), 20 s for
  evaluation. With Table I's rho_align(0) = 0 and rho_min = 0.001, rho_align rises
  logistically and the tool does not wipe for the first ~5 s: on two training curvatures
  (20 s, Table I, measured) the mean rho_align is 0.04 over 2-5 s, 0.48 over 5-8 s and 1.00
  after 8 s, and the path error (below) is 6500 (mm/s)^2 over 2-5 s (a tool standing still
  scores ~6400), 4200 over 5-8 s and 780 after 8 s. A 5 s horizon therefore sees only the
  ramp, where standing still is as good as wiping and the gains barely matter; 12 s holds
  the contact transient, the ramp and 4 s of wiping at full stiffness.
- Memory: `LoopConfig(checkpoint=True)`, a `jax.checkpoint` around every 1 kHz step, so
  reverse mode stores one loop carry per step and recomputes the step's intermediates.
  Full horizon by default rather than truncated backpropagation (`truncate_s`, available),
  because the gains act through slow state: cutting the whole carry every 0.5 s zeroes
  d/dC_m and d/dalpha (they act through rho_align), and 3 s windows do not align the
  gradient better with the loss's slope (below). Measured cost (`benchmark_tuner.py
  --cost-only --measure-cost`, 2-core CPU, 2026-12-13): one value_and_grad of the full
  20 s on 8 curvatures 289 s vs 42 s forward (6.9x), 1.42 GB RSS high-water (compile
  included).
- Batch: each environment's gradient is taken separately inside `lax.map` (a scan over the
  environments) and averaged, so memory is one environment's tape and not the batch's. A
  `lax.map` and not a `vmap`, because the loop's vision capture is a `lax.cond` on the step
  index, which vmap turns into a select that casts a depth frame every step (~45x slower,
  measured); unbatched, the cond stays a branch.
- Chaotic gradients: through seconds of sliding contact the per-environment gradient
  norms span 1-300 on most curvatures and 1e4-4e11 on some (often a saddle): the contact
  dynamics are chaotic, and the local gradient is dominated by components (the z and
  rotational stiffness) along which the loss hardly changes over a 10 % step. So the batch
  gradient is the mean of the environments' unit gradients (`aggregate="direction"`): each
  curvature votes with a direction, none sets the step alone, and adam, which drops the
  scale anyway, follows the vote. Measured (`benchmark_tuner.py --gradient-quality 0,3`,
  4 curvatures x 12 s at Table I): the cosine between the batch gradient and the loss's
  slope over +-10 % steps is 0.42 with this vote, 0.32 with the plain mean and 0.02 with
  the median-clipped mean; truncating backprop to 3 s windows (`truncate_s`) gives 0.32,
  0.31 and 0.04, so the full horizon is the default. Since the loss also jumps between
  steps (measured: one curvature's alignment term 5 -> 128 deg^2 from one step to the
  next), `tune` keeps the step of lowest loss (`TuneResult.best_params`).
- Float32: the tuner's float32 gradient agrees with the float64 gradient to ~0.2 %, and the
  float64 gradient with float64 central differences to ~1e-6 (0.2 s in contact; tests).
  The float32 loss itself is rough: it jumps by ~0.5 % between parameters 3e-3 apart in
  log space (rounding amplified by the contact dynamics), so float32 finite differences,
  and any gradient-free method, see noise that the gradient does not.
- Vision: "jax" (depth frames cast against the height field and the JAX PCA pipeline) by
  default, so gamma sees the estimated local curvature l_s; "oracle" gives l_s = 0 and
  hence no gradient for gamma. No frame is released before 300 ms (the latency).
- Failures: an environment that fails (NaN / blow-up, `Trajectory.failed`) or whose gradient
  is not finite is left out of the batch mean of that step (counted in the step's report).

Loss (per environment, from the recorded `Trajectory`; `LossConfig` holds the weights):
    force      MSE of f_ext_ee z (observer estimate, as the paper's metric) against
               rho_frc f_d z (force_target="rho_frc", the paper's Fig. 3c) or f_d z [N^2]
    motion     mean |p_0_ee - p_0_d|^2 [mm^2] (the paper's motion metric)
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
Default weights make each term ~1 at a "bad but plausible" level: force 1 per N^2 (1 N RMS),
motion 0.01 per mm^2 (10 mm RMS), path 0.01 per (mm/s)^2 (10 mm/s RMS; standing still costs
64), alignment 0.1 per deg^2 (~3 deg), contact 10 (10 % of the time out of contact), tank 10
per J^2 (0.3 J below the margin).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from vaufic_jax import controller, experiment, metrics, robot, rollout
from vaufic_jax.controller import ControllerOptions, ControllerParams, Smoothing
from vaufic_jax.errors import Error
from vaufic_jax.policy import WipingPolicy, paper_policy
from vaufic_jax.scenes import sample_surfaces, unstack


class TuningError(Error, ValueError):
    """Bad tuner input: unknown parameter names, bounds, loss weights or a stale checkpoint."""


# ----------------------------------------------------------------------------------------------
# Parameter transform


# Physical bounds (lo, hi) of the tunable parameters; the optimiser sees log(value).
BOUNDS: dict[str, tuple[Any, Any]] = {
    # translation x, y in N/m; z (the pushing axis, Table I: 10) in N/m; rotation in N m/rad
    "K_max_ee": ([50.0, 50.0, 1.0, 10.0, 10.0, 10.0], [5000.0, 5000.0, 500.0, 1e3, 1e3, 1e3]),
    "C_m": (0.1, 10.0),  # alignment margin [-]
    "alpha": (1e-3, 100.0),  # tactile signal strength [1/(N m)]
    "xi": (1e-3, 100.0),  # vision angle signal strength [1/rad]
    "gamma": (1e-3, 100.0),  # curvature signal strength [-]
    "K_p": (1e-2, 10.0),  # force P gain [-]
    "K_i": (1e-2, 10.0),  # force I gain [1/s]
    "delta_c": (5e-3, 0.2),  # contact-loss margin [m]
}
DEFAULT_NAMES = ("K_max_ee", "C_m", "alpha", "xi", "gamma")
FORCE_NAMES = ("K_p", "K_i", "delta_c")

Theta = dict[str, jax.Array]  # name -> log(value), shape () or (6,)


def check_names(names: Sequence[str]) -> tuple[str, ...]:
    names = tuple(names)
    bad = [n for n in names if n not in BOUNDS]
    if bad or not names or len(set(names)) != len(names):
        raise TuningError(f"tunable names must be distinct, from {sorted(BOUNDS)}; got {names}")
    return names


def log_bounds(names: Sequence[str]) -> tuple[Theta, Theta]:
    """(log lo, log hi) per name, float32."""
    lo = {n: jnp.log(jnp.asarray(BOUNDS[n][0], jnp.float32)) for n in names}
    hi = {n: jnp.log(jnp.asarray(BOUNDS[n][1], jnp.float32)) for n in names}
    return lo, hi


def project(theta: Theta) -> Theta:
    """theta clipped onto its log-space box (jittable)."""
    lo, hi = log_bounds(tuple(theta))
    return {n: jnp.clip(v, lo[n], hi[n]) for n, v in theta.items()}


def from_params(params: ControllerParams, names: Sequence[str] = DEFAULT_NAMES) -> Theta:
    """theta = log of `params`' values of `names`; raises TuningError outside BOUNDS."""
    names = check_names(names)
    theta = {}
    for n in names:
        v = np.asarray(getattr(params, n), np.float32)
        lo, hi = (np.broadcast_to(np.asarray(b, np.float32), v.shape) for b in BOUNDS[n])
        if np.any(v < lo * (1 - 1e-6)) or np.any(v > hi * (1 + 1e-6)):
            raise TuningError(f"{n}={v} is outside the tuner's bounds [{lo}, {hi}]")
        theta[n] = jnp.log(jnp.asarray(v))
    return theta


def to_params(theta: Theta, base: ControllerParams) -> ControllerParams:
    """The physical parameters: exp of theta clipped to BOUNDS, written into `base` (a
    validated `make_params()`), so every theta gives a physical controller. Jittable."""
    return base.replace(**{n: jnp.exp(v) for n, v in project(theta).items()})


def params_json(params: ControllerParams, names: Sequence[str]) -> dict[str, Any]:
    return {n: np.asarray(getattr(params, n)).tolist() for n in names}


def load_params(path: str | pathlib.Path) -> ControllerParams:
    """Table I with the tuned values of a run: its `summary.json` ("tuned") or a
    checkpoint's `params.json` ("params"); validated by `make_params`."""
    doc = json.loads(pathlib.Path(path).read_text())
    values = doc.get("tuned", doc.get("params"))
    if not isinstance(values, dict):
        raise TuningError(f"{path} has neither 'tuned' (summary.json) nor 'params' (checkpoint)")
    return controller.make_params(**values)


# ----------------------------------------------------------------------------------------------
# Loss


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Weights and constants of the training objective (module docstring: the terms)."""

    force: float = 1.0  # per N^2
    motion: float = 0.01  # per mm^2
    path: float = 0.01  # per (mm/s)^2
    alignment: float = 0.1  # per deg^2
    contact: float = 10.0  # per unit fraction of time out of contact
    tank: float = 10.0  # per J^2
    force_target: str = "rho_frc"  # "rho_frc" (the paper's metric) or "f_d"
    contact_force_n: float = 0.5  # f_min of the contact-loss sigmoid (= rollout.CONTACT_FORCE_N)
    contact_width_n: float = 0.5  # width of the sigmoid
    tank_margin_j: float = 0.5  # penalty starts at S_min + margin
    path_window: int = 10  # recorded samples over which the path velocity is taken

    TERMS = ("force", "motion", "path", "alignment", "contact", "tank")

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
        return self

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LossConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        bad = set(d) - known
        if bad:
            raise TuningError(f"unknown loss settings {sorted(bad)}; known: {sorted(known)}")
        types = {f.name: type(getattr(cls(), f.name)) for f in dataclasses.fields(cls)}
        return cls(**{k: types[k](v) for k, v in d.items()}).validate()

    def with_overrides(self, spec: str) -> LossConfig:
        """`"force=1,motion=0.02"` (the command line's --weights) on top of self."""
        d = dataclasses.asdict(self)
        for item in filter(None, (s.strip() for s in spec.split(","))):
            if "=" not in item:
                raise TuningError(f"--weights entries are name=value, got {item!r}")
            k, v = item.split("=", 1)
            d[k.strip()] = v.strip()
        return LossConfig.from_dict(d)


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

    relu2 = lambda x: jnp.maximum(x, 0.0) ** 2  # noqa: E731
    tank = jnp.mean(
        relu2(params.S_ti_min_j + cfg.tank_margin_j - traj.S_ti_j)
        + relu2(params.S_tf_min_j + cfg.tank_margin_j - traj.S_tf_j)
    )
    return {
        "force": force,
        "motion": motion,
        "path": path,
        "alignment": alignment,
        "contact": contact_loss,
        "tank": tank,
    }


def weighted(terms: dict[str, jax.Array], cfg: LossConfig) -> jax.Array:
    return sum(getattr(cfg, t) * terms[t] for t in LossConfig.TERMS)


# ----------------------------------------------------------------------------------------------
# Scenes and compiled functions


def scenes_from_seed(
    seed: int, n: int, start: experiment.StartPose | None = None
) -> tuple[rollout.Scene, jax.Array, tuple[str, ...]]:
    """n scenes on sampled curvatures (`sample_surfaces(PRNGKey(seed))`, the first n whose
    start pose is reachable), stacked; their noise keys (n, 2); their kinds."""
    if n < 1:
        raise TuningError(f"need at least one scene, got n={n}")
    start = experiment.StartPose() if start is None else start
    surfs, kinds = sample_surfaces(jax.random.PRNGKey(seed), 3 * n + 4, return_kinds=True)
    scenes, names = [], []
    for s, kind in zip(unstack(surfs), kinds, strict=True):
        try:
            scenes.append(experiment.make_scene(experiment.model_for(s), s, start))
        except robot.UnreachableError:
            continue
        names.append(kind)
        if len(scenes) == n:
            break
    if len(scenes) < n:
        raise TuningError(f"only {len(scenes)} of {3 * n + 4} sampled surfaces are reachable")
    batch = jax.tree.map(lambda *a: jnp.stack(a), *scenes)
    keys = jax.random.split(jax.random.PRNGKey(seed + 10_000), n)
    return batch, keys, tuple(names)


def train_config(
    duration_s: float,
    temperature: float,
    vision: str = "jax",
    checkpoint: bool = True,
    truncate_s: float | None = None,
) -> rollout.LoopConfig:
    """Loop configuration of a training rollout: smooth law, checkpointed steps, backprop
    truncated every `truncate_s` (None: the full horizon)."""
    opts = ControllerOptions(smoothing=Smoothing(enabled=True, temperature=temperature))
    config = rollout.LoopConfig(
        duration_s=duration_s, vision=vision, checkpoint=checkpoint, options=opts
    )
    if truncate_s is not None:
        steps = round(truncate_s / config.dt_s)
        config = config.replace(truncate_steps=steps - steps % config.record_every)
    return config.validate()


def train_model() -> Any:
    """MJX model for reverse mode: one solver iteration (docs/mjx_facts.md, fact 7)."""
    return rollout.put_model(robot.load_model(solver_iterations=1))


def eval_config(duration_s: float = 20.0, vision: str = "jax") -> rollout.LoopConfig:
    """The exact law (default options) for evaluation."""
    return rollout.LoopConfig(duration_s=duration_s, vision=vision).validate()


def make_loss_fn(
    model: Any,
    config: rollout.LoopConfig,
    loss_cfg: LossConfig,
    base: ControllerParams,
    policy: WipingPolicy | None = None,
    rollout_fn: Callable = rollout.rollout,
) -> Callable[[Theta, rollout.Scene, jax.Array], tuple[jax.Array, tuple]]:
    """loss(theta, scene, key) -> (weighted loss, (terms, failed)) for ONE environment.

    rollout_fn: `rollout.rollout` or a drop-in with its signature (the tests' float64 loop).
    """
    policy = paper_policy() if policy is None else policy
    loss_cfg.validate()

    def loss(theta, scene, key):
        params = to_params(theta, base)
        traj = rollout_fn(params, scene, policy, key, model=model, config=config)
        terms = loss_terms(traj, params, loss_cfg, policy)
        return weighted(terms, loss_cfg), (terms, traj.failed)

    return loss


def _batch_mean(values: jax.Array, ok: jax.Array) -> jax.Array:
    w = ok.astype(values.dtype).reshape(ok.shape + (1,) * (values.ndim - 1))
    return jnp.sum(w * values, axis=0) / jnp.maximum(jnp.sum(ok), 1)


AGGREGATES = ("direction", "clip", "mean")


def make_value_and_grad(
    loss_fn: Callable, clip_factor: float | None = 3.0, aggregate: str = "clip"
) -> Callable:
    """Jitted f(theta, scenes, keys) -> (mean loss, grad, info) over a batch (leading axis).

    Each environment's value_and_grad is taken inside `lax.map` (one tape at a time). The
    environments that failed or gave non-finite gradients are left out of the mean. How the
    remaining ones are combined (`aggregate`):
      "direction": the mean of the unit gradients, each environment votes with a direction
        and its norm is dropped (adam discards the overall scale anyway);
      "clip": each gradient clipped to `clip_factor` times the batch's median norm (None:
        no clipping), then the mean;
      "mean": the plain mean.
    On some curvatures the gradient through seconds of contact explodes (measured: norms
    1e4-4e11 on one of 4 training curvatures, 1-300 on the others), and one such
    environment would otherwise set the whole step's direction.
    info: {"loss", "grad_norm", "clip_scale": (n,), "terms": {name: (n,)}, "ok": (n,) bool}.
    """
    if aggregate not in AGGREGATES:
        raise TuningError(f"aggregate must be one of {AGGREGATES}, got {aggregate!r}")
    vg = jax.value_and_grad(loss_fn, has_aux=True)

    def one(theta, sk):
        (val, (terms, failed)), g = vg(theta, *sk)
        norm = optax.tree.norm(g)
        return val, terms, g, norm, jnp.isfinite(val) & jnp.isfinite(norm) & ~failed

    @jax.jit
    def f(theta, scenes, keys):
        vals, terms, grads, norms, ok = jax.lax.map(lambda sk: one(theta, sk), (scenes, keys))
        if aggregate == "direction":
            scale = 1.0 / jnp.maximum(norms, 1e-30)
        elif aggregate == "mean" or clip_factor is None:
            scale = jnp.ones_like(norms)
        else:
            median = jnp.nanmedian(jnp.where(ok, norms, jnp.nan))
            scale = jnp.minimum(1.0, clip_factor * median / jnp.maximum(norms, 1e-30))
        scale = jnp.where(ok, scale, 0.0)
        clean = jax.tree.map(lambda g: jnp.where(_bcast(ok, g), _bcast(scale, g) * g, 0.0), grads)
        grad = jax.tree.map(lambda g: _batch_mean(g, ok), clean)
        loss = _batch_mean(jnp.where(ok, vals, 0.0), ok)
        info = {"loss": vals, "grad_norm": norms, "clip_scale": scale, "terms": terms, "ok": ok}
        return loss, grad, info

    return f


def make_value(loss_fn: Callable) -> Callable:
    """Jitted f(theta, scenes, keys) -> (mean loss, info): the forward pass only."""

    @jax.jit
    def f(theta, scenes, keys):
        vals, (terms, failed) = jax.lax.map(lambda sk: loss_fn(theta, *sk), (scenes, keys))
        ok = ~failed & jnp.isfinite(vals)
        loss = _batch_mean(jnp.where(ok, vals, 0.0), ok)
        return loss, {"loss": vals, "terms": terms, "ok": ok}

    return f


def _bcast(ok: jax.Array, g: jax.Array) -> jax.Array:
    return ok.reshape(ok.shape + (1,) * (g.ndim - 1))


def make_rollout_batch(model: Any, config: rollout.LoopConfig, policy=None) -> Callable:
    """Jitted f(params, scenes, keys) -> batched Trajectory (lax.map over environments)."""
    policy = paper_policy() if policy is None else policy

    @jax.jit
    def f(params, scenes, keys):
        return jax.lax.map(
            lambda sk: rollout.rollout(params, sk[0], policy, sk[1], model=model, config=config),
            (scenes, keys),
        )

    return f


# ----------------------------------------------------------------------------------------------
# The tuner


@dataclasses.dataclass(frozen=True)
class TunerConfig:
    """Everything a tuning run depends on (saved with its checkpoint; resume checks it)."""

    names: tuple[str, ...] = DEFAULT_NAMES
    steps: int = 20
    n_train: int = 4
    train_seed: int = 0
    duration_s: float = 12.0  # simulated s per training rollout (rho_align ramps over ~8 s)
    learning_rate: float = 0.1  # adam, in log space: ~10 % per step at most
    aggregate: str = "direction"  # how per-env gradients combine (make_value_and_grad)
    clip_factor: float | None = 3.0  # aggregate="clip": x the batch median norm
    temperature: float = 0.05  # smooth-law width
    vision: str = "jax"
    checkpoint: bool = True
    truncate_s: float | None = None  # truncated backprop window [s] (None: full horizon)
    loss: LossConfig = LossConfig()
    n_heldout: int = 8
    heldout_seed: int = 1
    eval_duration_s: float = 20.0

    def validate(self) -> TunerConfig:
        check_names(self.names)
        self.loss.validate()
        if self.steps < 0 or self.n_train < 1 or self.n_heldout < 0:
            raise TuningError("steps >= 0, n_train >= 1 and n_heldout >= 0 are needed")
        if self.train_seed == self.heldout_seed:
            raise TuningError("the held-out seed must differ from the training seed")
        if self.truncate_s is not None and not 0 < self.truncate_s <= self.duration_s:
            raise TuningError(
                f"truncate_s must be in (0, duration_s] or None, got {self.truncate_s}"
            )
        if self.aggregate not in AGGREGATES:
            raise TuningError(f"aggregate must be one of {AGGREGATES}, got {self.aggregate!r}")
        if self.clip_factor is not None and not self.clip_factor > 0:
            raise TuningError(f"clip_factor must be > 0 or None, got {self.clip_factor}")
        if not (self.learning_rate > 0 and self.temperature > 0 and self.duration_s > 0):
            raise TuningError("learning_rate, temperature and duration_s must be > 0")
        if self.vision not in ("jax", "oracle", "none"):
            raise TuningError(f"vision must be jax, oracle or none, got {self.vision!r}")
        return self

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["names"] = list(self.names)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TunerConfig:
        d = dict(d)
        d["names"] = tuple(d["names"])
        d["loss"] = LossConfig.from_dict(d["loss"])
        return cls(**d).validate()


def _optimizer(cfg: TunerConfig) -> optax.GradientTransformation:
    return optax.adam(cfg.learning_rate)


def _write_atomic(path: pathlib.Path, write: Callable[[str], None]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(str(tmp))
    os.replace(tmp, path)


def save_checkpoint(
    ckpt_dir: pathlib.Path,
    cfg: TunerConfig,
    step: int,
    theta: Theta,
    opt_state: Any,
    history: list[dict[str, Any]],
    base: ControllerParams,
) -> None:
    """DIR/params.json (physical values, readable) and DIR/state.npz (theta, optimiser)."""
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    params = to_params(theta, base)
    doc = {
        "step": step,
        "config": cfg.to_json(),
        "params": params_json(params, cfg.names),
        "log_params": {n: np.asarray(v).tolist() for n, v in theta.items()},
        "history": history,
    }
    _write_atomic(ckpt_dir / "params.json", lambda p: pathlib.Path(p).write_text(_dumps(doc)))
    arrays = {f"theta/{n}": np.asarray(v) for n, v in theta.items()}
    for i, leaf in enumerate(jax.tree.leaves(opt_state)):
        arrays[f"opt/{i:04d}"] = np.asarray(leaf)
    arrays["step"] = np.asarray(step)
    _write_atomic(ckpt_dir / "state.npz", lambda p: _savez(p, arrays))


def _savez(path: str, arrays: dict[str, np.ndarray]) -> None:
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def load_checkpoint(ckpt_dir: pathlib.Path, cfg: TunerConfig) -> tuple[int, Theta, Any, list]:
    """(step, theta, opt_state, history) of a checkpoint written with the same config."""
    doc = json.loads((ckpt_dir / "params.json").read_text())
    saved = TunerConfig.from_json(doc["config"])
    same = dataclasses.replace(saved, steps=cfg.steps) == dataclasses.replace(cfg, steps=cfg.steps)
    if not same:
        raise TuningError(
            f"checkpoint in {ckpt_dir} was written with another configuration "
            f"({saved}); resume with the same settings (only --steps may change)"
        )
    with np.load(ckpt_dir / "state.npz") as z:
        theta = {n: jnp.asarray(z[f"theta/{n}"]) for n in cfg.names}
        leaves = [jnp.asarray(z[k]) for k in sorted(k for k in z.files if k.startswith("opt/"))]
        step = int(z["step"])
    template = _optimizer(cfg).init(theta)
    treedef = jax.tree.structure(template)
    if treedef.num_leaves != len(leaves):
        raise TuningError("checkpoint optimiser state does not match the optimiser")
    return step, theta, jax.tree.unflatten(treedef, leaves), doc["history"]


def _dumps(doc: Any) -> str:
    return json.dumps(doc, indent=1, default=_json_default)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray | jax.Array):
        return np.asarray(o).tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o))


@dataclasses.dataclass
class TuneResult:
    """theta, params: after the last update; best_*: the evaluated step of lowest training
    loss (the contact dynamics make the loss jump between steps, so the last step need not
    be the best)."""

    theta: Theta
    params: ControllerParams
    history: list[dict[str, Any]]  # per step: loss, terms, grad norm, wall time
    compile_s: float
    resumed_from: int
    best_step: int
    best_params: ControllerParams


def tune(
    cfg: TunerConfig,
    out_dir: pathlib.Path,
    *,
    resume: bool = False,
    progress: bool = True,
    value_and_grad: Callable | None = None,
    data: tuple[rollout.Scene, jax.Array] | None = None,
) -> TuneResult:
    """Adam on the mean training loss; checkpoint to out_dir/checkpoint after every step.

    value_and_grad / data: a `make_value_and_grad` function (jitted or already compiled) and
    its (scenes, keys) to reuse (tests, benchmarks); built from cfg when None.
    """
    cfg.validate()
    out_dir = pathlib.Path(out_dir)
    ckpt = out_dir / "checkpoint"
    base = controller.make_params()
    if data is None:
        scenes, keys, _ = scenes_from_seed(cfg.train_seed, cfg.n_train)
    else:
        scenes, keys = data
    if value_and_grad is None:
        loss_fn = make_loss_fn(
            train_model(),
            train_config(
                cfg.duration_s, cfg.temperature, cfg.vision, cfg.checkpoint, cfg.truncate_s
            ),
            cfg.loss,
            base,
        )
        value_and_grad = make_value_and_grad(loss_fn, cfg.clip_factor, cfg.aggregate)
    opt = _optimizer(cfg)
    if resume and (ckpt / "state.npz").exists():
        step0, theta, opt_state, history = load_checkpoint(ckpt, cfg)
    else:
        step0, theta, history = 0, from_params(base, cfg.names), []
        opt_state = opt.init(theta)

    @jax.jit
    def update(theta, opt_state, grad):
        upd, opt_state = opt.update(grad, opt_state, theta)
        return project(optax.apply_updates(theta, upd)), opt_state

    t0 = time.perf_counter()
    compiled = value_and_grad
    if hasattr(value_and_grad, "lower") and step0 < cfg.steps:  # jitted, not yet compiled
        compiled = value_and_grad.lower(theta, scenes, keys).compile()
    compile_s = time.perf_counter() - t0

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=min(step0, cfg.steps), desc="tuning", unit="step")
    for step in range(step0, cfg.steps):
        t1 = time.perf_counter()
        loss, grad, info = compiled(theta, scenes, keys)
        loss = float(loss)
        wall = time.perf_counter() - t1
        history.append(
            {
                "step": step,
                "loss": loss,
                "terms": {k: float(np.mean(np.asarray(v)[np.asarray(info["ok"])]))
                          if np.any(info["ok"]) else None for k, v in info["terms"].items()},
                "n_ok": int(np.sum(info["ok"])),
                "grad_norm": float(optax.tree.norm(grad)),
                "env_grad_norm": np.asarray(info["grad_norm"]).tolist(),
                "env_clip_scale": np.asarray(info["clip_scale"]).tolist(),
                "params": params_json(to_params(theta, base), cfg.names),
                "wall_s": wall,
            }
        )  # fmt: skip
        theta, opt_state = update(theta, opt_state, grad)
        save_checkpoint(ckpt, cfg, step + 1, theta, opt_state, history, base)
        if bar is not None:
            bar.set_postfix(loss=f"{loss:.4g}", ok=history[-1]["n_ok"])
            bar.update(1)
    if bar is not None:
        bar.close()
    ok = [h for h in history if np.isfinite(h["loss"]) and h["n_ok"] == len(keys)]
    best = min(ok or history, key=lambda h: h["loss"]) if history else None
    best_params = controller.make_params(**best["params"]) if best else to_params(theta, base)
    return TuneResult(
        theta, to_params(theta, base), history, compile_s, step0,
        best["step"] if best else step0, best_params,
    )  # fmt: skip


# ----------------------------------------------------------------------------------------------
# Evaluation


def _scalar_metrics(m: dict[str, Any]) -> dict[str, float]:
    """The paper's metrics of one trajectory as flat scalars (None -> nan)."""
    f = lambda v: float("nan") if v is None else float(v)  # noqa: E731
    out = {
        "force_mae_n": f(m["force_mae_n"]),
        "force_rmse_n": f(m["force_rmse_n"]),
        "force_true_mae_n": f(m["force_true_mae_n"]),
        "alignment_mean_deg": f(m["alignment_error_deg"]["mean"]),
        "alignment_max_deg": f(m["alignment_error_deg"]["max"]),
        "contact_loss_fraction": f(m["contact_loss_fraction"]),
        "tank_impedance_min_j": f(m["tank_impedance_j"]["min"]),
        "tank_force_min_j": f(m["tank_force_j"]["min"]),
        "failed": float(m["failed"]),
    }
    for i, ax in enumerate("xyz"):
        out[f"motion_mae_{ax}_mm"] = f(m["motion_mae_mm"][i])
        out[f"motion_rmse_{ax}_mm"] = f(m["motion_rmse_mm"][i])
    return out


def spread(values: Sequence[float]) -> dict[str, float]:
    """mean, std, median, min, max of the finite values (and how many were finite)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"mean": None, "std": None, "median": None, "min": None, "max": None, "n": 0}
    return {
        "mean": float(v.mean()),
        "std": float(v.std()),
        "median": float(np.median(v)),
        "min": float(v.min()),
        "max": float(v.max()),
        "n": int(v.size),
    }


def evaluate(
    params: ControllerParams,
    scenes: rollout.Scene,
    keys: jax.Array,
    rollout_batch: Callable,
    loss_cfg: LossConfig = LossConfig(),
) -> dict[str, Any]:
    """Per-environment metrics (`metrics.trajectory_metrics`, flattened) and loss terms of
    `params` on `scenes` with a compiled `make_rollout_batch` (use `eval_config`: exact law),
    and their spread: {"per_env": [...], "summary": {metric: spread}}."""
    traj = rollout_batch(params, scenes, keys)
    terms = jax.vmap(lambda t: loss_terms(t, params, loss_cfg))(traj)
    traj = jax.tree.map(np.asarray, traj)
    n = traj.failed.shape[0]
    per_env = []
    for i in range(n):
        m = _scalar_metrics(metrics.trajectory_metrics(jax.tree.map(lambda a, i=i: a[i], traj)))
        for k, v in terms.items():
            m[f"loss_{k}"] = float(v[i])
        m["loss"] = float(weighted({k: v[i] for k, v in terms.items()}, loss_cfg))
        per_env.append(m)
    summary = {k: spread([e[k] for e in per_env]) for k in per_env[0]}
    return {"per_env": per_env, "summary": summary}


# ----------------------------------------------------------------------------------------------
# Gradient-free baseline


def one_plus_one_es(
    f: Callable[[np.ndarray], float],
    x0: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    n_evals: int,
    *,
    sigma0: float = 0.2,
    seed: int = 0,
    callback: Callable[[int, float, np.ndarray], None] | None = None,
) -> tuple[np.ndarray, float, list[float]]:
    """(1+1)-ES with the 1/5th success rule, in log space, on the box [lo, hi] (clipped).

    f: objective of a flat log-parameter vector. Returns (best x, best f, best f after each
    evaluation). Counts the initial point as the first evaluation.
    """
    rng = np.random.default_rng(seed)
    x = np.clip(np.asarray(x0, float), lo, hi)
    fx = float(f(x))
    best = [fx]
    if callback:
        callback(1, fx, x)
    sigma = sigma0
    for i in range(1, n_evals):
        y = np.clip(x + sigma * rng.standard_normal(x.shape), lo, hi)
        fy = float(f(y))
        if np.isfinite(fy) and fy <= fx:
            x, fx = y, fy
            sigma *= math.exp(0.8)  # success: widen (1/5th rule, Kern et al. 2004)
        else:
            sigma *= math.exp(-0.2)
        best.append(fx)
        if callback:
            callback(i + 1, fx, x)
    return x, fx, best


def flatten_theta(theta: Theta) -> tuple[np.ndarray, Callable[[np.ndarray], Theta]]:
    """(flat float64 vector, unflatten) of theta (name order kept)."""
    names = list(theta)
    shapes = [np.shape(theta[n]) for n in names]
    sizes = [int(np.prod(s)) for s in shapes]
    flat = np.concatenate([np.asarray(theta[n], float).ravel() for n in names])

    def unflatten(v: np.ndarray) -> Theta:
        out, i = {}, 0
        for n, s, k in zip(names, shapes, sizes, strict=True):
            out[n] = jnp.asarray(np.reshape(v[i : i + k], s), jnp.float32)
            i += k
        return out

    return flat, unflatten


def heldout(
    cfg: TunerConfig, candidates: dict[str, ControllerParams], *, vision: str | None = None
) -> dict[str, Any]:
    """Each candidate on `cfg.n_heldout` held-out curvatures (seed `cfg.heldout_seed`) for
    `cfg.eval_duration_s` with the exact law and the scene's solver iterations:
    {name: evaluate(...)} plus the kinds and the compile / run times."""
    scenes, keys, kinds = scenes_from_seed(cfg.heldout_seed, cfg.n_heldout)
    model = rollout.put_model(robot.load_model())
    fn = make_rollout_batch(model, eval_config(cfg.eval_duration_s, vision or cfg.vision))
    t0 = time.perf_counter()
    compiled = fn.lower(next(iter(candidates.values())), scenes, keys).compile()
    out: dict[str, Any] = {"kinds": list(kinds), "compile_s": time.perf_counter() - t0}
    for name, params in candidates.items():
        t1 = time.perf_counter()
        out[name] = evaluate(params, scenes, keys, compiled, cfg.loss)
        out[name]["wall_s"] = time.perf_counter() - t1
    return out


# ----------------------------------------------------------------------------------------------
# Figures

HELDOUT_METRICS = (
    ("force_mae_n", "force MAE [N]"),
    ("force_true_mae_n", "true force MAE [N]"),
    ("motion_mae_x_mm", "motion MAE x [mm]"),
    ("motion_mae_y_mm", "motion MAE y [mm]"),
    ("motion_mae_z_mm", "motion MAE z [mm]"),
    ("loss_path", "path velocity error [(mm/s)^2]"),
    ("alignment_mean_deg", "alignment error [deg]"),
    ("contact_loss_fraction", "contact loss [-]"),
    ("tank_impedance_min_j", "min S_t,i [J]"),
    ("loss", "loss (exact law) [-]"),
)


def plot_loss(history: list[dict[str, Any]], cfg: LossConfig, path: pathlib.Path) -> None:
    """The training loss per step (left) and each weighted term relative to step 0 (right;
    terms below 1e-6 of the total are left out)."""
    from vaufic_jax.plots import plt, save_figure

    steps = [h["step"] for h in history]
    total = np.array([h["loss"] for h in history])
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    ax.plot(steps, total, "k-o", ms=3)
    ax.set_xlabel("step")
    ax.set_ylabel("training loss (smooth law, batch mean)")
    ax.grid(alpha=0.3)
    for t in LossConfig.TERMS:
        v = np.array([np.nan if h["terms"][t] is None else h["terms"][t] for h in history])
        v = getattr(cfg, t) * v
        if v.size and np.isfinite(v[0]) and v[0] > 1e-6 * total[0]:
            ax2.plot(steps, v / v[0], "-o", ms=2, label=f"{t} ({v[0]:.3g} at step 0)")
    ax2.set_xlabel("step")
    ax2.set_ylabel("weighted term / step 0")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)


def paired(before: dict[str, Any], after: dict[str, Any]) -> dict[str, Any]:
    """Per metric, the spread of after - before over the same environments (`evaluate`
    outputs) and in how many environments it fell."""
    out = {}
    for k in before["per_env"][0]:
        d = np.array(
            [b[k] - a[k] for a, b in zip(before["per_env"], after["per_env"], strict=True)]
        )
        out[k] = {**spread(d), "n_lower": int(np.sum(d < 0)), "n_higher": int(np.sum(d > 0))}
    return out


def plot_heldout(
    result: dict[str, Any], names: Sequence[str], path: pathlib.Path, duration_s: float = 20.0
) -> None:
    """Per-environment held-out metrics of each candidate (points) with mean +- std."""
    from vaufic_jax.plots import plt, save_figure

    n = len(HELDOUT_METRICS)
    cols = 3
    fig, axes = plt.subplots((n + cols - 1) // cols, cols, figsize=(10, 2.6 * ((n + 2) // 3)))
    for ax, (key, label) in zip(axes.ravel(), HELDOUT_METRICS, strict=False):
        for j, name in enumerate(names):
            v = np.array([e[key] for e in result[name]["per_env"]], float)
            ax.plot(np.full(v.shape, j) + np.linspace(-0.1, 0.1, v.size), v, "o", ms=3, alpha=0.6)
            s = result[name]["summary"][key]
            if s["mean"] is not None:
                ax.errorbar(j + 0.25, s["mean"], yerr=s["std"], fmt="ks", ms=4, capsize=3)
        ax.set_xticks(range(len(names)), names)
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    fig.suptitle(
        f"held-out curvatures, exact law, {duration_s:g} s "
        "(points: environments; square: mean +- std)"
    )
    fig.tight_layout()
    save_figure(fig, path)
