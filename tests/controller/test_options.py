"""ControllerOptions and Smoothing are checked when they are built (a static switch that is
not a bool would silently pick a branch inside jit)."""

import pytest

from vaufic_jax import controller


@pytest.mark.parametrize(
    "field", ["use_tanks", "adaptive_stiffness", "use_vision", "monitor_vision_terms",
              "force_shaping", "damp_velocity_error"],
)  # fmt: skip
def test_options_switches_must_be_bools(field):
    with pytest.raises(controller.InvalidParameterError, match=f"ControllerOptions.{field}"):
        controller.ControllerOptions(**{field: 1})
    with pytest.raises(controller.InvalidParameterError, match=f"ControllerOptions.{field}"):
        controller.ControllerOptions().replace(**{field: "no"})


def test_smoothing_checked_when_built():
    with pytest.raises(controller.InvalidParameterError, match="smoothing must be a Smoothing"):
        controller.ControllerOptions(smoothing=True)
    for t in (0.0, -0.1, float("nan"), "0.05"):
        with pytest.raises(controller.InvalidParameterError, match="temperature"):
            controller.Smoothing(enabled=True, temperature=t)
    with pytest.raises(controller.InvalidParameterError, match="enabled must be a bool"):
        controller.Smoothing(enabled=1)
    assert controller.Smoothing(enabled=True, temperature=0.1).temperature == 0.1
