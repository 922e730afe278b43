"""Checkpoints of a tuning run: DIR/params.json (readable) and DIR/state.npz (arrays).

params.json: the step, the `TunerConfig`, the current physical and log parameters, the
history, the provenance (command, commit, dirty tree, machine, date). state.npz:
theta/<name>, the tuner's state as flat leaves opt/0000.., the step.

Both files or neither: a checkpoint is written into DIR.new (each file fsynced), then DIR
is moved to DIR.old, DIR.new to DIR, and DIR.old removed. A run killed between the two
renames leaves DIR.old, the last complete checkpoint, which `find_checkpoint` returns; any
DIR that exists holds a complete pair. A checkpoint that is unreadable, half missing, or of
another configuration is refused with the file, the differing fields and what to do.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import shutil
import zipfile
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vaufic_jax.controller import ControllerParams
from vaufic_jax.outputs import diff_fields, dumps, fsync_dir, fsync_file, provenance
from vaufic_jax.tuning.config import TunerConfig
from vaufic_jax.tuning.loss import LossConfig
from vaufic_jax.tuning.params import SCHEDULE, Theta, TuningError, params_json, to_params

FILES = ("params.json", "state.npz")
# May change on resume: the number of steps, and how the same gradient is taken.
RESUMABLE = ("steps", "estimator.autodiff")


def _sibling(ckpt_dir: pathlib.Path, tag: str) -> pathlib.Path:
    return ckpt_dir.with_name(f"{ckpt_dir.name}.{tag}")


def save_checkpoint(
    ckpt_dir: pathlib.Path,
    cfg: TunerConfig,
    step: int,
    theta: Theta,
    state: Any,
    history: list[dict[str, Any]],
    base: ControllerParams,
) -> None:
    """Write DIR/params.json and DIR/state.npz, both or neither (module doc); state: the
    tuner's pytree (adam's optimiser state, CMA-ES's search state)."""
    ckpt_dir = pathlib.Path(ckpt_dir)
    new, old = _sibling(ckpt_dir, "new"), _sibling(ckpt_dir, "old")
    shutil.rmtree(new, ignore_errors=True)
    new.mkdir(parents=True)
    doc = {
        "step": step,
        "config": cfg.to_json(),
        "params": params_json(to_params(theta, base), cfg.names),
        "log_params": {n: np.asarray(v).tolist() for n, v in theta.items()},
        "history": history,
        "provenance": provenance(),  # command, commit, dirty tree, machine, date
    }
    (new / "params.json").write_text(dumps(doc))
    arrays = {f"theta/{n}": np.asarray(v) for n, v in theta.items()}
    for i, leaf in enumerate(jax.tree.leaves(state)):
        arrays[f"opt/{i:04d}"] = np.asarray(leaf)
    arrays["step"] = np.asarray(step)
    with open(new / "state.npz", "wb") as f:
        np.savez(f, **arrays)
    for name in FILES:
        fsync_file(new / name)
    if ckpt_dir.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(ckpt_dir, old)
    os.replace(new, ckpt_dir)
    fsync_dir(ckpt_dir.parent)
    shutil.rmtree(old, ignore_errors=True)


def find_checkpoint(ckpt_dir: pathlib.Path) -> pathlib.Path | None:
    """The folder of the last complete checkpoint (DIR, or DIR.old after a kill between
    the renames), or None when there is none."""
    ckpt_dir = pathlib.Path(ckpt_dir)
    for d in (ckpt_dir, _sibling(ckpt_dir, "old")):
        if d.is_dir() and any((d / f).exists() for f in FILES):
            return d
    return None


def read_config(ckpt_dir: pathlib.Path) -> dict[str, Any] | None:
    """The saved `TunerConfig.to_json()` of the checkpoint in DIR (None: no checkpoint)."""
    found = find_checkpoint(ckpt_dir)
    return None if found is None else _read_doc(found)["config"]


def resume_key(config_json: dict[str, Any]) -> dict[str, Any]:
    """A configuration without the fields a resume may change (`RESUMABLE`)."""
    d = json.loads(json.dumps(config_json))
    d.pop("steps", None)
    if isinstance(d.get("loss"), dict):  # loss fields added since take their defaults
        d["loss"] = dataclasses.asdict(LossConfig.from_dict(d["loss"]))
    d.get("estimator", {}).pop("autodiff", None)
    if d.get("schedule") is None:  # runs without a schedule, before the field existed too
        d.pop("schedule", None)
        d.pop("schedule_hidden", None)
    if d.get("scene_prep", "python") == "python":  # the only preparation before the field
        d.pop("scene_prep", None)
    return d


def _remedy(path: pathlib.Path) -> str:
    return f"start the run over with --force, or restore {path} from a copy"


def _read_doc(found: pathlib.Path) -> dict[str, Any]:
    path = found / "params.json"
    if not path.exists():
        raise TuningError(
            f"checkpoint {found} has no params.json (half a checkpoint): {_remedy(found)}"
        )
    try:
        doc = json.loads(path.read_text())
        TunerConfig.from_json(doc["config"])
        return doc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise TuningError(
            f"checkpoint file {path} is unreadable ({type(e).__name__}: {e}): {_remedy(found)}"
        ) from e


def load_checkpoint(
    ckpt_dir: pathlib.Path, cfg: TunerConfig, template: Any
) -> tuple[int, Theta, Any, list]:
    """(step, theta, state, history) of the checkpoint in DIR (`find_checkpoint`), written
    with the same config (only `RESUMABLE` fields may differ; otherwise TuningError names
    the fields that do); template: a state of the same structure (its leaves' dtypes kept)."""
    found = find_checkpoint(ckpt_dir)
    if found is None:
        raise TuningError(f"no checkpoint in {ckpt_dir}")
    doc = _read_doc(found)
    diff = diff_fields(resume_key(doc["config"]), resume_key(cfg.to_json()))
    if diff:
        raise TuningError(
            f"the checkpoint in {found} was written with other settings: {'; '.join(diff)}. "
            "Run with the checkpoint's settings to resume it (only --steps and --autodiff may "
            "change), or --force to start over"
        )
    path = found / "state.npz"
    if not path.exists():
        raise TuningError(
            f"checkpoint {found} has no state.npz (half a checkpoint): {_remedy(found)}"
        )
    try:
        with np.load(path) as z:
            names = cfg.names + ((SCHEDULE,) if cfg.schedule is not None else ())
            theta = {n: jnp.asarray(z[f"theta/{n}"]) for n in names}
            leaves = [z[k] for k in sorted(k for k in z.files if k.startswith("opt/"))]
            step = int(z["step"])
    except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile) as e:
        raise TuningError(
            f"checkpoint file {path} is unreadable ({type(e).__name__}: {e}): {_remedy(found)}"
        ) from e
    if step != doc.get("step"):
        raise TuningError(
            f"checkpoint {found}: params.json is at step {doc.get('step')}, state.npz at step "
            f"{step} (not written together): {_remedy(found)}"
        )
    t_leaves, treedef = jax.tree.flatten(template)
    if len(t_leaves) != len(leaves):
        raise TuningError(f"checkpoint state in {path} does not match the tuner's state")
    leaves = [
        jnp.asarray(v, dtype=jnp.asarray(t).dtype) for v, t in zip(leaves, t_leaves, strict=True)
    ]
    return step, theta, jax.tree.unflatten(treedef, leaves), doc["history"]


def resume_from(
    ckpt_dir: pathlib.Path, cfg: TunerConfig, template: Any, resume: bool
) -> tuple[int, Theta, Any, list] | None:
    """The checkpoint to continue (`load_checkpoint`), None when DIR holds none. A checkpoint
    is never overwritten silently: with resume False, one in DIR raises TuningError."""
    found = find_checkpoint(ckpt_dir)
    if found is None:
        return None
    if not resume:
        raise TuningError(
            f"{ckpt_dir} holds a checkpoint (step {_read_doc(found).get('step')}): resume to "
            "continue it, or remove it to start over"
        )
    return load_checkpoint(ckpt_dir, cfg, template)
