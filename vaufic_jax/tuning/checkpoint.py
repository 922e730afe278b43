"""Checkpoints of a tuning run: DIR/params.json (readable) and DIR/state.npz (arrays).

params.json: the step, the `TunerConfig`, the current physical and log parameters, the
history. state.npz: theta/<name>, the tuner's state as flat leaves opt/0000.., the step.
Both are written atomically (temporary file, then rename), so an interrupted run resumes
from its last complete step.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vaufic_jax.controller import ControllerParams
from vaufic_jax.tuning.config import TunerConfig
from vaufic_jax.tuning.params import Theta, TuningError, params_json, to_params


def _write_atomic(path: pathlib.Path, write: Callable[[str], None]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(str(tmp))
    os.replace(tmp, path)


def save_checkpoint(
    ckpt_dir: pathlib.Path,
    cfg: TunerConfig,
    step: int,
    theta: Theta,
    state: Any,
    history: list[dict[str, Any]],
    base: ControllerParams,
) -> None:
    """Write DIR/params.json and DIR/state.npz; state: the tuner's pytree (adam's optimiser
    state, CMA-ES's search state)."""
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    doc = {
        "step": step,
        "config": cfg.to_json(),
        "params": params_json(to_params(theta, base), cfg.names),
        "log_params": {n: np.asarray(v).tolist() for n, v in theta.items()},
        "history": history,
    }
    _write_atomic(ckpt_dir / "params.json", lambda p: pathlib.Path(p).write_text(dumps(doc)))
    arrays = {f"theta/{n}": np.asarray(v) for n, v in theta.items()}
    for i, leaf in enumerate(jax.tree.leaves(state)):
        arrays[f"opt/{i:04d}"] = np.asarray(leaf)
    arrays["step"] = np.asarray(step)
    _write_atomic(ckpt_dir / "state.npz", lambda p: _savez(p, arrays))


def _savez(path: str, arrays: dict[str, np.ndarray]) -> None:
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def load_checkpoint(
    ckpt_dir: pathlib.Path, cfg: TunerConfig, template: Any
) -> tuple[int, Theta, Any, list]:
    """(step, theta, state, history) of a checkpoint written with the same config (only
    `steps` and the estimator's `autodiff`, which gives the same gradient, may differ);
    template: a state of the same structure (its leaves' dtypes kept)."""
    doc = json.loads((ckpt_dir / "params.json").read_text())
    saved = TunerConfig.from_json(doc["config"])
    est = dataclasses.replace(saved.estimator, autodiff=cfg.estimator.autodiff)
    same = dataclasses.replace(saved, steps=cfg.steps, estimator=est) == cfg
    if not same:
        raise TuningError(
            f"checkpoint in {ckpt_dir} was written with another configuration "
            f"({saved}); resume with the same settings (only --steps and --autodiff may change)"
        )
    with np.load(ckpt_dir / "state.npz") as z:
        theta = {n: jnp.asarray(z[f"theta/{n}"]) for n in cfg.names}
        leaves = [z[k] for k in sorted(k for k in z.files if k.startswith("opt/"))]
        step = int(z["step"])
    t_leaves, treedef = jax.tree.flatten(template)
    if len(t_leaves) != len(leaves):
        raise TuningError("checkpoint state does not match the tuner's state")
    leaves = [
        jnp.asarray(v, dtype=jnp.asarray(t).dtype) for v, t in zip(leaves, t_leaves, strict=True)
    ]
    return step, theta, jax.tree.unflatten(treedef, leaves), doc["history"]


def dumps(doc: Any) -> str:
    return json.dumps(doc, indent=1, default=_json_default)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray | jax.Array):
        return np.asarray(o).tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o))
