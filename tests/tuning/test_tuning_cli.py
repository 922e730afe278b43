"""tuning/optimize_gains.py over an existing folder, as a user re-runs it: the same command
resumes, other settings are refused with the fields named, --force starts over, a corrupt or
half checkpoint is refused with the file named, Ctrl-C says how to resume, and a checkpoint
is both files or neither. The MJX loss is replaced by a quadratic stand-in (tuning.tune with
a given value_and_grad), so the script's own logic runs in seconds."""

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split
import dataclasses
import json
import os
import pathlib
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from vaufic_jax import cli, controller, outputs, tuning
from vaufic_jax.tuning import checkpoint

ROOT = pathlib.Path(__file__).resolve().parents[2]
BASE = ["--n-train", "2", "--n-heldout", "0", "--steps", "2"]


def _script():
    from vaufic_jax.commands import tune

    return tune


def _quadratic(theta, scene, key):
    target, bad = scene
    val = sum(jnp.sum((v - target) ** 2) for v in theta.values())
    return val, ({t: val for t in tuning.LossConfig.TERMS}, bad > 0.5)


@pytest.fixture
def run(monkeypatch, capsys):
    """run(*args) -> (exit code, stdout, stderr) of optimize_gains.py with the stand-in loss;
    interrupt_at: a step at which the stand-in raises KeyboardInterrupt (after its checkpoint)."""
    mod = _script()
    vg = tuning.make_value_and_grad(_quadratic)

    def tune(cfg, out, resume, interrupt_at=None):
        data = ((jnp.linspace(0.0, 1.0, cfg.n_train), jnp.zeros(cfg.n_train)),
                jnp.zeros((cfg.n_train, 2), jnp.uint32))  # fmt: skip
        if interrupt_at is not None:  # the steps a resume may change
            cfg = dataclasses.replace(cfg, steps=interrupt_at)
        res = tuning.tune_adam(cfg, out, resume=resume, progress=False, value_and_grad=vg,
                               data=data)  # fmt: skip
        if interrupt_at is not None:
            raise KeyboardInterrupt
        return res

    def call(*args, interrupt_at=None):
        monkeypatch.setattr(
            mod.tuning, "tune", lambda cfg, out, resume: tune(cfg, out, resume, interrupt_at)
        )
        monkeypatch.setattr(sys, "argv", ["optimize_gains.py", *args])
        try:
            cli.run(mod.main, list(args))
            code = 0
        except SystemExit as e:
            code = e.code
        out, err = capsys.readouterr()
        return code, out, err

    return call


def _summary(out: pathlib.Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def test_the_same_command_resumes_and_other_settings_are_refused(tmp_path, run):
    out = str(tmp_path / "run")
    code, stdout, _ = run("--out", out, *BASE)
    assert code == 0 and "cost:" in stdout
    first = _summary(tmp_path / "run")
    assert first["provenance"]["commit"] == outputs.commit()["commit"]
    assert first["tuned_all"]["K_p"]  # every gain the run used, not only the tuned ones
    assert json.loads((tmp_path / "run" / outputs.MANIFEST).read_text())["status"] == "complete"
    # Re-run with more steps: continues the checkpoint, loses nothing.
    code, stdout, _ = run("--out", out, *BASE[:-1], "4")
    assert code == 0 and "resuming" in stdout
    resumed = _summary(tmp_path / "run")
    assert resumed["train"]["resumed_from_step"] == 2 and len(resumed["train"]["loss"]) == 4
    assert resumed["train"]["loss"][:2] == first["train"]["loss"]
    # Other settings: refused, naming the field, and the run is untouched.
    code, _, err = run("--out", out, *BASE, "--lr", "0.2")
    assert code == 2 and err.count("\n") == 1
    assert "learning_rate: 0.1 (saved) vs 0.2 (now)" in err and "--force" in err
    assert _summary(tmp_path / "run") == resumed
    # --force starts over.
    code, stdout, _ = run("--out", out, *BASE, "--lr", "0.2", "--force")
    assert code == 0 and "resuming" not in stdout
    assert _summary(tmp_path / "run")["train"]["resumed_from_step"] == 0


def test_resume_insists_on_a_checkpoint(tmp_path, run):
    code, _, err = run("--out", str(tmp_path / "run"), *BASE, "--resume")
    assert code == 2 and "holds no checkpoint to continue" in err


def test_a_folder_from_before_manifests_is_adopted_by_its_checkpoint(tmp_path, run):
    out = tmp_path / "run"
    assert run("--out", str(out), *BASE)[0] == 0
    (out / outputs.MANIFEST).unlink()  # as the committed runs of earlier sessions
    code, stdout, _ = run("--out", str(out), *BASE)
    assert code == 0 and "resuming" in stdout
    (out / outputs.MANIFEST).unlink()
    code, _, err = run("--out", str(out), *BASE, "--n-train", "3")
    assert code == 2 and "n_train: 2 (saved) vs 3 (now)" in err


@pytest.mark.parametrize("damage", ["truncate_state", "truncate_params", "drop_state"])
def test_a_corrupt_checkpoint_is_refused_with_the_file_and_the_remedy(tmp_path, run, damage):
    out = tmp_path / "run"
    assert run("--out", str(out), *BASE)[0] == 0
    ckpt = out / "checkpoint"
    name = "params.json" if damage == "truncate_params" else "state.npz"
    if damage == "drop_state":
        (ckpt / name).unlink()
    else:
        data = (ckpt / name).read_bytes()
        (ckpt / name).write_bytes(data[: len(data) // 2])
    code, _, err = run("--out", str(out), *BASE)
    assert code == 2 and err.count("\n") == 1, err
    assert str(ckpt) in err and "--force" in err
    assert ("half a checkpoint" if damage == "drop_state" else f"{name} is unreadable") in err


def test_ctrl_c_says_how_to_resume_and_the_run_continues(tmp_path, run):
    out = tmp_path / "run"
    code, _, err = run("--out", str(out), *BASE[:-1], "4", interrupt_at=2)
    assert code == 130 and "interrupted" in err and "same command resumes" in err
    assert "Traceback" not in err
    assert json.loads((out / outputs.MANIFEST).read_text())["status"] == "partial"
    code, stdout, _ = run("--out", str(out), *BASE[:-1], "4")
    assert code == 0 and "resuming" in stdout
    assert _summary(out)["train"]["resumed_from_step"] == 2


def test_a_checkpoint_is_both_files_or_neither(tmp_path, monkeypatch):
    """A save killed between its two renames leaves checkpoint.old, the last complete pair;
    a save killed before them leaves the old pair in place."""
    cfg = tuning.TunerConfig(names=("C_m",), steps=3, n_train=2)
    ckpt = tmp_path / "checkpoint"
    theta = {"C_m": jnp.asarray(0.1)}
    base = controller.make_params()
    state = {"a": jnp.zeros(2)}
    checkpoint.save_checkpoint(ckpt, cfg, 1, theta, state, [], base)
    real = os.replace
    calls = []

    def crash_on_second(src, dst):
        calls.append(dst)
        if len(calls) == 2:
            raise KeyboardInterrupt  # killed between the renames
        return real(src, dst)

    monkeypatch.setattr(checkpoint.os, "replace", crash_on_second)
    with pytest.raises(KeyboardInterrupt):
        checkpoint.save_checkpoint(ckpt, cfg, 2, {"C_m": jnp.asarray(0.2)}, state, [], base)
    monkeypatch.setattr(checkpoint.os, "replace", real)
    assert not ckpt.exists() and checkpoint.find_checkpoint(ckpt) == tmp_path / "checkpoint.old"
    step, th, _, _ = checkpoint.load_checkpoint(ckpt, cfg, state)
    assert step == 1 and np.isclose(float(th["C_m"]), 0.1)
    checkpoint.save_checkpoint(ckpt, cfg, 3, {"C_m": jnp.asarray(0.3)}, state, [], base)
    assert checkpoint.load_checkpoint(ckpt, cfg, state)[0] == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint"]


def test_force_and_resume_together_are_refused_before_anything_is_removed(tmp_path, run):
    out = tmp_path / "run"
    assert run("--out", str(out), *BASE)[0] == 0
    code, _, err = run("--out", str(out), *BASE, "--force", "--resume")
    assert code == 2 and "give one of them" in err
    assert checkpoint.find_checkpoint(out / "checkpoint") is not None  # still there
    checkpoint_dir = out / "checkpoint"
    for f in checkpoint_dir.iterdir():
        f.unlink()
    checkpoint_dir.rmdir()  # a manifest of this run, but no checkpoint: --resume insists
    code, _, err = run("--out", str(out), *BASE, "--resume")
    assert code == 2 and "holds no checkpoint to continue" in err
