"""The gradient tuner: adam in log space on the mean training loss, through the loop, with
a decaying step and backtracking.

Each step takes the batch gradient (`gradients.make_value_and_grad`) at the current point,
updates theta with adam and projects it back onto its box (`params.project`; the
optimiser's state is not reset), then checkpoints. Two safeguards, both measured to matter
on the default objective (docs/tuning.md, "Why these defaults"):

- Step size: cosine decay from `learning_rate` to `lr_decay` x it over `lr_decay_steps`
  accepted steps (`optax.cosine_decay_schedule`; lr_decay 1: constant). At a constant 0.1
  the default objective's loss stopped falling after 8 steps and rose again.
- Backtracking: a point is accepted only if every training curvature that succeeded at
  the last accepted point (the anchor) still succeeds, and the mean loss over those
  curvatures is no higher than the anchor's (the loss is evaluated at theta itself, without
  noise, for every estimator). Otherwise the step from the anchor is halved and the new
  point evaluated, up to `backtrack` times; then the run stops (no descent along adam's
  direction). backtrack None accepts every step (as before 2026-12-15). Without it, a step
  that makes one curvature fail drops that curvature from the mean (a failed rollout has no
  gradient), so the loss seems to fall while the gains break it (measured: one of 4
  curvatures lost at step 6-12). A curvature that already fails at the start stays out of
  the comparison until a step makes it succeed; before 2026-12-24 any failure rejected the
  step, so a start that failed one of 64 curvatures could never move (docs/tuning.md).

Each evaluation, accepted or not, is a step of the history (with its per-curvature `env_ok`)
and costs its rollouts. The result (`TuneResult.best_params`) is, with backtracking, the last
accepted point; without it, `best_entry`'s.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from vaufic_jax import compile_cache, controller, rollout
from vaufic_jax.tuning.checkpoint import resume_from, save_checkpoint
from vaufic_jax.tuning.config import TunerConfig, TuneResult
from vaufic_jax.tuning.gradients import SAMPLED, make_value, make_value_and_grad
from vaufic_jax.tuning.loss import ensemble_loss, make_loss_fn
from vaufic_jax.tuning.params import (
    TuningError,
    from_params,
    params_from_values,
    params_json,
    project,
    to_params,
)
from vaufic_jax.tuning.problem import (
    eval_config,
    eval_model,
    scenes_for,
    train_config,
    train_model,
)


def optimizer(cfg: TunerConfig) -> optax.GradientTransformation:
    """adam with the step size of `cfg` (cosine decay over the first lr_decay_steps accepted
    steps, then constant; not tied to `steps`, so a resumed run with more steps continues
    the same path)."""
    if cfg.lr_decay == 1.0:
        return optax.adam(cfg.learning_rate)
    lr = optax.cosine_decay_schedule(cfg.learning_rate, cfg.lr_decay_steps, alpha=cfg.lr_decay)
    return optax.adam(lr)


def _search_state(theta, opt_state, loss=np.inf) -> dict:
    """What the backtracking carries between steps (checkpointed with adam's state): the
    last accepted point and its loss, the adam step taken from it, the fraction of that
    step being tried and the rejections in a row."""
    zeros = jax.tree.map(jnp.zeros_like, theta)
    return {
        "opt": opt_state, "anchor": theta, "anchor_loss": jnp.asarray(loss, jnp.float32),
        "delta": zeros, "scale": jnp.asarray(1.0, jnp.float32),
        "rejections": jnp.asarray(0, jnp.int32),
    }  # fmt: skip


def training_loss(cfg: TunerConfig, base: controller.ControllerParams | None = None):
    """The training loss of `cfg` for one environment (`loss.make_loss_fn`; under several
    contact models `loss.ensemble_loss`)."""
    base = cfg.base_params() if base is None else base
    fns = tuple(_contact_loss(cfg, c, base) for c in cfg.contacts)
    return fns[0] if len(fns) == 1 else ensemble_loss(fns, cfg.contacts, cfg.loss.relative)


def _contact_loss(cfg: TunerConfig, contact: str, base: controller.ControllerParams):
    if cfg.train_exact:  # the evaluation's loop (CMA-ES needs no gradient)
        config = eval_config(cfg.duration_s, cfg.vision, contact, cfg.damp_velocity_error)
        model = eval_model()
    else:
        model = train_model()
        config = train_config(
            cfg.duration_s, cfg.temperature, cfg.vision, cfg.checkpoint, cfg.backprop_window_s,
            contact, cfg.damp_velocity_error,
        )  # fmt: skip
    return make_loss_fn(model, config, cfg.loss, base)


def training_data(
    cfg: TunerConfig, base: controller.ControllerParams | None = None
) -> tuple[Any, jax.Array]:
    """(scenes, keys) of cfg's training set (`problem.scenes_for`), the scenes paired with
    Table I's terms on them where the loss is relative (`with_reference`)."""
    scenes, keys = scenes_for(cfg.scene_prep, cfg.train_seed, cfg.n_train, cfg.stratify)[:2]
    return with_reference(cfg, scenes, keys, base), keys


def with_reference(
    cfg: TunerConfig, scenes: Any, keys: jax.Array, base: controller.ControllerParams | None = None
) -> Any:
    """scenes, or (scenes, Table I's absolute terms on them under cfg's training loop) for
    the relative loss (`loss.relative_terms`): one forward pass of the batch (per contact
    model of an ensemble: (scenes, (terms per model)))."""
    if not cfg.loss.relative:
        return scenes
    base = cfg.base_params() if base is None else base
    if len(cfg.contacts) > 1:  # Table I's terms under each model (`loss.ensemble_loss`)
        refs = tuple(
            with_reference(dataclasses.replace(cfg, contact=c), scenes, keys, base)[1]
            for c in cfg.contacts
        )
        return scenes, refs
    absolute = dataclasses.replace(cfg, loss=cfg.loss.absolute_form())
    value = make_value(training_loss(absolute, base), cfg.env_batch)
    _, info = value(from_params(base, cfg.names), scenes, keys)
    if not bool(np.all(np.asarray(info["ok"]))):
        bad = np.flatnonzero(~np.asarray(info["ok"])).tolist()
        raise TuningError(f"Table I fails on training curvatures {bad}: no reference to scale by")
    return scenes, info["terms"]


def step_key(cfg: TunerConfig, base: controller.ControllerParams) -> tuple:
    """What the step program that `tune_adam` builds from cfg (`make_value_and_grad` of
    `training_loss(cfg, base)`) depends on besides its arguments' shapes and the package:
    `compile_cache.compile_whole`'s key. The whole config (every field has a stable repr),
    but `steps` (how many times the program is called: a resumed run with more steps loads
    the same program), and base's digest."""
    return ("vaufic_jax.tuning.adam.value_and_grad", dataclasses.replace(cfg, steps=0),
            compile_cache.array_digest(base))  # fmt: skip


def best_entry(history: list[dict]) -> dict | None:
    """The history entry of lowest finite loss among those with the most environments ok
    (every environment, where some entry has them all), or None for an empty history."""
    finite = [h for h in history if np.isfinite(h["loss"])] or history
    if not finite:
        return None
    most = max(h["n_ok"] for h in finite)
    return min((h for h in finite if h["n_ok"] == most), key=lambda h: h["loss"])


def anchor_ok(history: list[dict], n_envs: int) -> np.ndarray:
    """(n_envs,) bool: the curvatures that succeeded at the last accepted entry, those that
    a step must keep (module doc, backtracking). A history written before `env_ok` was
    recorded: every curvature (the rule of then)."""
    last = last_accepted(history)
    if last is None or "env_ok" not in last:
        return np.ones(n_envs, bool)
    return np.asarray(last["env_ok"], bool)


def last_accepted(history: list[dict]) -> dict | None:
    """The last accepted history entry (the backtracking's anchor), or None."""
    return next((h for h in reversed(history) if h["accepted"]), None)


def tune_adam(
    cfg: TunerConfig,
    out_dir: pathlib.Path,
    *,
    resume: bool = False,
    progress: bool = True,
    value_and_grad: Callable | None = None,
    data: tuple[rollout.Scene, jax.Array] | None = None,
) -> TuneResult:
    """Adam on the mean training loss; checkpoint to out_dir/checkpoint after every step.

    value_and_grad / data: a `make_value_and_grad` function (jitted or already compiled;
    called as f(theta, scenes, keys, key)) and its (scenes, keys) to reuse (tests,
    benchmarks; as `training_data` gives them: with a relative loss the scenes carry Table
    I's terms, `with_reference`); built from cfg when None. The estimator's key at step k is
    fold_in(PRNGKey(cfg.seed), k), so a resumed run draws the same noise.
    """
    cfg.validate()
    ckpt = pathlib.Path(out_dir) / "checkpoint"
    base = cfg.base_params()
    ours = value_and_grad is None  # a function of cfg and base alone: kept whole
    if value_and_grad is None:
        value_and_grad = make_value_and_grad(
            training_loss(cfg, base), cfg.clip_factor, cfg.aggregate, cfg.estimator, cfg.env_batch
        )
    opt = optimizer(cfg)
    theta = cfg.start_theta()
    search = _search_state(theta, opt.init(theta))
    step0, history = 0, []
    if (found := resume_from(ckpt, cfg, search, resume)) is not None:
        step0, theta, search, history = found
    if data is not None:
        scenes, keys = data
    elif step0 < cfg.steps:
        scenes, keys = training_data(cfg, base)
    else:  # a finished run re-evaluated: no training set (nor Table I's pass over it) needed
        scenes = keys = None
    n = cfg.n_train if keys is None else len(keys)

    @jax.jit
    def update(theta, opt_state, grad):
        upd, opt_state = opt.update(grad, opt_state, theta)
        new = project(optax.apply_updates(theta, upd))
        return new, opt_state, jax.tree.map(lambda a, b: a - b, new, theta)

    @jax.jit
    def backtrack(anchor, delta, scale):
        return project(jax.tree.map(lambda a, d: a + scale * d, anchor, delta))

    key = jax.random.PRNGKey(cfg.seed)
    t0 = time.perf_counter()
    compiled = value_and_grad
    if hasattr(value_and_grad, "lower") and step0 < cfg.steps:  # jitted, not yet compiled
        args = (theta, scenes, keys, key)
        if ours and jax.process_count() == 1:  # a later process loads it, untraced
            compiled, _ = compile_cache.compile_whole(value_and_grad, args, step_key(cfg, base))
        else:
            compiled = value_and_grad.lower(*args).compile()
    compile_s = time.perf_counter() - t0

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=min(step0, cfg.steps), desc="adam", unit="step")
    n_per_env = cfg.estimator.samples + 1 if cfg.estimator.name in SAMPLED else 1
    for step in range(step0, cfg.steps):
        if cfg.backtrack is not None and int(search["rejections"]) > cfg.backtrack:
            break  # stopped: no descent along the last direction
        t1 = time.perf_counter()
        loss, grad, info = compiled(theta, scenes, keys, jax.random.fold_in(key, step))
        loss = float(loss)
        wall = time.perf_counter() - t1
        ok = np.asarray(info["ok"])
        kept = anchor_ok(history, len(ok))  # those the anchor had: none may fail now
        on_kept = float(np.mean(np.asarray(info["loss"])[kept])) if kept.any() else -np.inf
        accepted = (
            not history
            or cfg.backtrack is None
            or (bool(np.all(ok[kept])) and on_kept <= float(search["anchor_loss"]))
        )
        history.append(
            {
                "step": step,
                "loss": loss,
                "accepted": accepted,
                "step_scale": float(search["scale"]),
                "terms": {k: float(np.mean(np.asarray(v)[ok])) if np.any(ok) else None
                          for k, v in info["terms"].items()},
                "n_ok": int(np.sum(ok)),
                "env_ok": ok.tolist(),
                "grad_norm": float(optax.tree.norm(grad)),
                "env_grad_norm": np.asarray(info["grad_norm"]).tolist(),
                "env_clip_scale": np.asarray(info["clip_scale"]).tolist(),
                "estimator": {k: np.asarray(v).tolist() for k, v in info["estimator"].items()},
                "params": params_json(to_params(theta, base), cfg.names),
                "rollouts": (history[-1]["rollouts"] if history else 0) + n * n_per_env,
                "wall_s": wall,
            }
        )  # fmt: skip
        if accepted:
            new, opt_state, delta = update(theta, search["opt"], grad)
            search = {**_search_state(theta, opt_state, loss), "delta": delta}
            theta = new
        else:
            rejections = search["rejections"] + 1
            scale = search["scale"] / 2
            search = {**search, "scale": scale, "rejections": rejections}
            theta = backtrack(search["anchor"], search["delta"], scale)
            if int(rejections) > cfg.backtrack:  # (backtrack is not None here)
                theta = search["anchor"]  # stop at the last accepted point
        save_checkpoint(ckpt, cfg, step + 1, theta, search, history, base)
        if bar is not None:
            bar.set_postfix(loss=f"{loss:.4g}", ok=history[-1]["n_ok"], acc=int(accepted))
            bar.update(1)
    if bar is not None:
        bar.close()
    best = (last_accepted(history) if cfg.backtrack is not None else None) or best_entry(history)
    best_params = params_from_values(best["params"]) if best else to_params(theta, base)
    return TuneResult(
        theta, to_params(theta, base), history, compile_s, step0,
        best["step"] if best else step0, best_params,
    )  # fmt: skip
