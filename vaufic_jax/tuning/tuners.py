"""The tuners and their run state: configuration, checkpoints, adam through the loop.

    tune(cfg, out_dir) -> TuneResult    adam on the mean training loss (gradients.py)

Every step is checkpointed (`out_dir/checkpoint/{params.json, state.npz}`) and `resume`
continues with the optimiser's state. Since the loss jumps between steps through contact
events (measured: one curvature's alignment term 5 -> 128 deg^2 from one step to the next),
`tune` keeps the step of lowest loss (`TuneResult.best_params`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
import optax

from vaufic_jax import controller, rollout
from vaufic_jax.controller import ControllerParams
from vaufic_jax.tuning.gradients import AGGREGATES, make_value_and_grad
from vaufic_jax.tuning.loss import LossConfig, make_loss_fn
from vaufic_jax.tuning.params import (
    DEFAULT_NAMES,
    Theta,
    TuningError,
    check_names,
    from_params,
    params_json,
    project,
    to_params,
)
from vaufic_jax.tuning.problem import scenes_from_seed, train_config, train_model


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
        theta = {n: jax.numpy.asarray(z[f"theta/{n}"]) for n in cfg.names}
        leaves = [
            jax.numpy.asarray(z[k]) for k in sorted(k for k in z.files if k.startswith("opt/"))
        ]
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
