"""The README's example runs as written: build a scene, roll out, take a gradient.

SNIPPET is the README's code block; if README.md carries it (between the markers below),
the two must be identical. Slow: the gradient graph of one loop step compiles for ~2-4 min
on 2 cores, whatever the simulated duration (0.2 s here).
"""

import math
import pathlib

import pytest

README = pathlib.Path(__file__).resolve().parents[2] / "README.md"
BEGIN, END = "<!-- readme-example -->", "<!-- /readme-example -->"

SNIPPET = """\
import vaufic_jax  # first: sets the XLA CPU flag before jax loads
import jax
import jax.numpy as jnp
from vaufic_jax import controller, experiment, robot, rollout
from vaufic_jax.policy import paper_policy

surface = experiment.family_surfaces()["paper"]
scene = experiment.make_scene(experiment.model_for(surface), surface)  # IK start pose
model = rollout.put_model(robot.load_model(solver_iterations=1))  # reverse mode: 1 iteration
smooth = controller.ControllerOptions(smoothing=controller.Smoothing(enabled=True))
config = rollout.LoopConfig(duration_s=0.2, vision="oracle", options=smooth)
params = controller.make_params()  # Table I

def force_mse(log_k_rot):  # force tracking error vs the rotational stiffness (log N m/rad)
    p = params.replace(K_max_ee=params.K_max_ee.at[3:].set(jnp.exp(log_k_rot)))
    traj = rollout.rollout(p, scene, paper_policy(), jax.random.PRNGKey(0),
                           model=model, config=config)
    return jnp.mean((traj.f_ext_ee[:, 2] - traj.rho_frc * traj.f_d_ee[:, 2]) ** 2)

loss, grad = jax.jit(jax.value_and_grad(force_mse))(jnp.log(200.0))
print(f"force MSE {loss:.3f} N^2, d/dlog K_rot {grad:.4f}")
"""


def _readme_block() -> str | None:
    if not README.exists():
        return None
    text = README.read_text()
    if BEGIN not in text:
        return None
    block = text.split(BEGIN, 1)[1].split(END, 1)[0]
    lines = block.strip().splitlines()
    if lines and lines[0].startswith("```"):
        lines = lines[1:]
    if lines and lines[-1].startswith("```"):
        lines = lines[:-1]
    return "\n".join(lines) + "\n"


def test_readme_carries_the_tested_snippet():
    block = _readme_block()
    if block is None:
        pytest.skip("README.md has no readme-example block yet")
    assert block == SNIPPET


@pytest.mark.slow
def test_readme_example_runs():
    ns: dict = {}
    exec(compile(SNIPPET, "README-example", "exec"), ns)
    loss, grad = float(ns["loss"]), float(ns["grad"])
    assert math.isfinite(loss) and loss > 0
    assert math.isfinite(grad) and grad != 0.0  # the rotational stiffness acts in contact
