"""The gradient tuner: adam in log space on the mean training loss, through the loop.

Each step takes the batch gradient (`gradients.make_value_and_grad`), updates theta with
adam and projects it back onto its box (`params.project`; the optimiser's state is not
reset), then checkpoints. Since the loss jumps between steps through contact events
(measured: one curvature's alignment term 5 -> 128 deg^2 from one step to the next), the
result keeps the step of lowest loss (`TuneResult.best_params`).
"""

from __future__ import annotations

import pathlib
import time
from collections.abc import Callable

import jax
import numpy as np
import optax

from vaufic_jax import controller, rollout
from vaufic_jax.tuning.checkpoint import load_checkpoint, save_checkpoint
from vaufic_jax.tuning.config import TunerConfig, TuneResult
from vaufic_jax.tuning.gradients import SAMPLED, make_value_and_grad
from vaufic_jax.tuning.loss import make_loss_fn
from vaufic_jax.tuning.params import from_params, params_json, project, to_params
from vaufic_jax.tuning.problem import scenes_from_seed, train_config, train_model


def optimizer(cfg: TunerConfig) -> optax.GradientTransformation:
    return optax.adam(cfg.learning_rate)


def training_loss(cfg: TunerConfig, base: controller.ControllerParams | None = None):
    """The training loss of `cfg` for one environment (`loss.make_loss_fn`)."""
    base = controller.make_params() if base is None else base
    config = train_config(
        cfg.duration_s, cfg.temperature, cfg.vision, cfg.checkpoint, cfg.backprop_window_s,
        cfg.contact,
    )  # fmt: skip
    return make_loss_fn(train_model(), config, cfg.loss, base)


def best_entry(history: list[dict], n_envs: int) -> dict | None:
    """The history entry of lowest loss among those where every environment was ok."""
    ok = [h for h in history if np.isfinite(h["loss"]) and h["n_ok"] == n_envs]
    return min(ok or history, key=lambda h: h["loss"]) if history else None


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
    benchmarks); built from cfg when None. The estimator's key at step k is
    fold_in(PRNGKey(cfg.seed), k), so a resumed run draws the same noise.
    """
    cfg.validate()
    ckpt = pathlib.Path(out_dir) / "checkpoint"
    base = controller.make_params()
    scenes, keys = data if data is not None else scenes_from_seed(cfg.train_seed, cfg.n_train)[:2]
    if value_and_grad is None:
        value_and_grad = make_value_and_grad(
            training_loss(cfg, base), cfg.clip_factor, cfg.aggregate, cfg.estimator, cfg.env_batch
        )
    opt = optimizer(cfg)
    theta = from_params(base, cfg.names)
    opt_state = opt.init(theta)
    step0, history = 0, []
    if resume and (ckpt / "state.npz").exists():
        step0, theta, opt_state, history = load_checkpoint(ckpt, cfg, opt_state)

    @jax.jit
    def update(theta, opt_state, grad):
        upd, opt_state = opt.update(grad, opt_state, theta)
        return project(optax.apply_updates(theta, upd)), opt_state

    key = jax.random.PRNGKey(cfg.seed)
    t0 = time.perf_counter()
    compiled = value_and_grad
    if hasattr(value_and_grad, "lower") and step0 < cfg.steps:  # jitted, not yet compiled
        compiled = value_and_grad.lower(theta, scenes, keys, key).compile()
    compile_s = time.perf_counter() - t0

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=min(step0, cfg.steps), desc="adam", unit="step")
    n = len(keys)
    n_per_env = cfg.estimator.samples + 1 if cfg.estimator.name in SAMPLED else 1
    for step in range(step0, cfg.steps):
        t1 = time.perf_counter()
        loss, grad, info = compiled(theta, scenes, keys, jax.random.fold_in(key, step))
        loss = float(loss)
        wall = time.perf_counter() - t1
        ok = np.asarray(info["ok"])
        history.append(
            {
                "step": step,
                "loss": loss,
                "terms": {k: float(np.mean(np.asarray(v)[ok])) if np.any(ok) else None
                          for k, v in info["terms"].items()},
                "n_ok": int(np.sum(ok)),
                "grad_norm": float(optax.tree.norm(grad)),
                "env_grad_norm": np.asarray(info["grad_norm"]).tolist(),
                "env_clip_scale": np.asarray(info["clip_scale"]).tolist(),
                "estimator": {k: np.asarray(v).tolist() for k, v in info["estimator"].items()},
                "params": params_json(to_params(theta, base), cfg.names),
                "rollouts": (history[-1]["rollouts"] if history else 0) + n * n_per_env,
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
    best = best_entry(history, n)
    best_params = controller.make_params(**best["params"]) if best else to_params(theta, base)
    return TuneResult(
        theta, to_params(theta, base), history, compile_s, step0,
        best["step"] if best else step0, best_params,
    )  # fmt: skip
