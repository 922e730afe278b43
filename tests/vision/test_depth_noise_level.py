"""The depth noise's level is a loop setting (`LoopConfig.depth_noise_params`): checked when
the config is built, and what the JAX vision stage hands the noise model (fast: the frame
functions are stubbed, nothing is compiled)."""

import numpy as np

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split

import types

import jax.numpy as jnp
import pytest

from vaufic_jax import rollout
from vaufic_jax.vision import modes
from vaufic_jax.vision.depth_noise import DepthNoiseParams


def test_default_is_todays_model():
    assert rollout.LoopConfig().depth_noise_params == DepthNoiseParams()
    c = rollout.LoopConfig(depth_noise_params=DepthNoiseParams(subpixel=0.32))
    assert c.depth_noise_params.subpixel == 0.32
    assert hash(c) == hash(rollout.LoopConfig(depth_noise_params=DepthNoiseParams(subpixel=0.32)))


@pytest.mark.parametrize(
    "bad, match",
    [
        ("loud", "must be DepthNoiseParams"),
        (DepthNoiseParams(subpixel=-0.1), "subpixel and depth_unit_m must be >= 0"),
        (DepthNoiseParams(speckle_prob=1.0), "speckle_prob"),
        (DepthNoiseParams(subpixel=float("nan")), "finite Python number"),
        (DepthNoiseParams(subpixel=np.array([0.08, 0.16])), "finite Python number"),
        (DepthNoiseParams(baseline_m=True), "finite Python number"),
    ],
)
def test_depth_noise_params_checked_when_built(bad, match):
    with pytest.raises(rollout.LoopConfigError, match=match):
        rollout.LoopConfig(depth_noise_params=bad)


@pytest.mark.parametrize("on", [True, False])
def test_jax_capture_uses_the_configs_noise(monkeypatch, on):
    seen = {}

    def frame(heights, p_cam, R_cam, intr, noise=None, key=None):
        seen["noise"] = noise
        return jnp.zeros((intr.height, intr.width))

    def estimate(depth, intr, tool_c, tool_axis_c=None):
        return types.SimpleNamespace(n_s_c=jnp.zeros(3), l_s=jnp.zeros(()), valid=jnp.ones(()))

    monkeypatch.setattr(modes.pipeline_jax, "frame_jax", frame)
    monkeypatch.setattr(modes.pipeline_jax, "estimate_jax", estimate)
    level = DepthNoiseParams(subpixel=0.04)
    config = rollout.LoopConfig(depth_noise=on, depth_noise_params=level)
    n = modes.grid.NROW * modes.grid.NCOL
    m = types.SimpleNamespace(hfield_data=jnp.zeros(n))
    d = types.SimpleNamespace(
        site_xpos=jnp.zeros((2, 3)), site_xmat=jnp.tile(jnp.eye(3), (2, 1, 1))
    )
    ids = types.SimpleNamespace(ee_site=0, camera_site=1)
    modes.VISION_MODES["jax"].capture(m, d, None, None, config, ids)
    assert seen["noise"] == (level if on else None)
