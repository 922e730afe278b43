"""The README's Python examples run as written, and the README stays a front door.

SNIPPETS are the README's code blocks: README.md carries each between
`<!-- readme-example:NAME -->` and `<!-- /readme-example:NAME -->`, and the block must equal
the snippet here (fast). Each snippet is executed (slow: the gradient graph of one loop step
compiles for ~2-4 min on 2 cores, the batch's two programs and the tuner's gradient for
about a minute each).
"""

import math
import pathlib
import re

import pytest

README = pathlib.Path(__file__).resolve().parents[2] / "README.md"
MAX_LINES = 200  # issue 29: the README is read in five minutes
API_BY_LINE = 100  # ... and shows the Python API within its first 100 lines

SNIPPETS = {
    "gradient": """\
import vaufic_jax  # first: sets the XLA CPU flag before jax loads

vaufic_jax.enable_compile_cache()  # compiled programs persist across processes
import jax
import jax.numpy as jnp
from vaufic_jax import controller, experiment, robot, rollout
from vaufic_jax.policy import paper_policy

surface = experiment.family_surfaces()["paper"]
scene = experiment.make_scene(experiment.model_for(surface), surface)  # IK start pose
model = rollout.put_model(robot.load_model(solver_iterations=1))  # reverse mode: 1 iteration
smooth = controller.ControllerOptions(smoothing=controller.Smoothing(enabled=True))
config = rollout.LoopConfig(duration_s=0.2, vision="oracle", options=smooth)


def force_mse(params, log_k_rot):  # force error vs the rotational stiffness (log N m/rad)
    p = params.replace(K_max_ee=params.K_max_ee.at[3:].set(jnp.exp(log_k_rot)))
    key = jax.random.PRNGKey(0)
    traj = rollout.rollout(p, scene, paper_policy(), key, model=model, config=config)
    return jnp.mean((traj.f_ext_ee[:, 2] - traj.rho_frc * traj.f_d_ee[:, 2]) ** 2)


grad_fn = jax.jit(jax.value_and_grad(force_mse, argnums=1))  # params: traced, not baked in
params = controller.make_params()  # Table I
loss, grad = grad_fn(params, jnp.log(200.0))
loss_2, _ = grad_fn(params.replace(C_m=params.C_m * 1.2), jnp.log(200.0))  # same program
print(f"force MSE {loss:.3f} N^2, d/dlog K_rot {grad:.4f}; with C_m x 1.2: {loss_2:.3f} N^2")
""",
    "batch": """\
import collections

import vaufic_jax

vaufic_jax.enable_compile_cache()
config = vaufic_jax.BatchConfig(n=64, stratify=True, vision="oracle", duration_s=1.0)
rows, summary = vaufic_jax.evaluate_batch(config)  # 64 curvatures, the 11 kinds in turn
rate = summary["timing"]["env_steps_per_s"]
print(f"{summary['success_rate']:.0%} succeed, {rate:,.0f} env-steps/s")
impacts = collections.defaultdict(list)
for row in rows:
    impacts[row["kind"]].append(row["impact_peak_n"])
for kind, peaks in sorted(impacts.items()):
    print(f"{kind:16s} {len(peaks)} envs, first-contact peak {sum(peaks) / len(peaks):5.1f} N")
""",
    "tune": """\
import pathlib

import vaufic_jax

vaufic_jax.enable_compile_cache()
from vaufic_jax import controller, tuning

# a demonstration: 2 training curvatures x 1 s, 3 adam steps; 2 held out x 3 s
config = vaufic_jax.TunerConfig(
    n_train=2, duration_s=1.0, steps=3, n_heldout=2, eval_duration_s=3.0
)
result = vaufic_jax.tune(config, pathlib.Path("runs/tune_demo"), resume=True)
held = tuning.heldout(config, {"table1": controller.make_params(), "tuned": result.best_params})
for metric in ("force_true_rmse_settled_n", "motion_mae_x_mm", "impact_peak_n"):
    before, after = (held[c]["summary"][metric]["mean"] for c in ("table1", "tuned"))
    print(f"{metric:26s} Table I {before:7.3f} -> tuned {after:7.3f}")
""",
}


def _markers(name: str) -> tuple[str, str]:
    return f"<!-- readme-example:{name} -->", f"<!-- /readme-example:{name} -->"


def _readme_block(name: str) -> str | None:
    begin, end = _markers(name)
    text = README.read_text()
    if begin not in text:
        return None
    block = text.split(begin, 1)[1].split(end, 1)[0]
    lines = block.strip().splitlines()
    if lines and lines[0].startswith("```"):
        lines = lines[1:]
    if lines and lines[-1].startswith("```"):
        lines = lines[:-1]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("name", list(SNIPPETS))
def test_readme_carries_the_tested_snippet(name):
    block = _readme_block(name)
    assert block is not None, f"README.md has no {_markers(name)[0]} block"
    assert block == SNIPPETS[name]


def test_readme_is_a_front_door():
    lines = README.read_text().splitlines()
    assert len(lines) <= MAX_LINES, f"README.md has {len(lines)} lines (at most {MAX_LINES})"
    first = next(i for i, line in enumerate(lines, 1) if re.match(r"<!-- readme-example:", line))
    assert first <= API_BY_LINE, f"the first Python example starts at line {first}"


def _run(name: str, tmp_path, monkeypatch) -> dict:
    monkeypatch.chdir(tmp_path)  # the examples write relative to the working directory
    ns: dict = {}
    exec(compile(SNIPPETS[name], f"README-example:{name}", "exec"), ns)
    return ns


@pytest.mark.slow
def test_readme_gradient_example_runs_and_a_new_value_does_not_recompile(tmp_path, monkeypatch):
    ns = _run("gradient", tmp_path, monkeypatch)
    loss, grad, loss_2 = float(ns["loss"]), float(ns["grad"]), float(ns["loss_2"])
    assert math.isfinite(loss) and loss > 0 and math.isfinite(loss_2)
    assert math.isfinite(grad) and grad != 0.0  # the rotational stiffness acts in contact
    assert ns["grad_fn"]._cache_size() == 1  # params changed value, not program


@pytest.mark.slow
def test_readme_batch_example_runs(tmp_path, monkeypatch):
    from scenes import KINDS

    ns = _run("batch", tmp_path, monkeypatch)
    rows, impacts = ns["rows"], ns["impacts"]
    assert len(rows) == 64 and set(impacts) == set(KINDS)
    assert all(math.isfinite(p) for peaks in impacts.values() for p in peaks)
    assert ns["summary"]["counts"]["n"] == 64


@pytest.mark.slow
def test_readme_tune_example_runs(tmp_path, monkeypatch):
    ns = _run("tune", tmp_path, monkeypatch)
    result, held = ns["result"], ns["held"]
    assert len(result.history) == 3 and math.isfinite(result.history[result.best_step]["loss"])
    assert (tmp_path / "runs" / "tune_demo" / "checkpoint").is_dir()
    for c in ("table1", "tuned"):
        assert math.isfinite(held[c]["summary"]["force_true_rmse_settled_n"]["mean"])
