"""The impact and alignment constraints of the relative objective (issue 28): hinges on a
curvature's term over Table I's, 0 while it meets the goal, linear above; and a schedule
run continued from another schedule run's end point (`TunerConfig.start` with weights)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vaufic_jax import controller, tuning

HINGED = tuning.LossConfig.relative_preset().with_overrides(
    "impact_hinge=10,alignment_hinge=20,hinge_margin=0.05"
)


def _at_table1(**rel) -> dict:
    """Relative terms: every performance term 1 (Table I's value), contact, tank and torque 0."""
    terms = {t: 1.0 for t in tuning.RELATIVE_FLOORS} | {"contact": 0.0, "tank": 0.0, "torque": 0.0}
    return {t: jnp.asarray(v, jnp.float32) for t, v in (terms | rel).items()}


def test_hinges_are_off_by_default_and_zero_below_the_margin():
    preset = tuning.LossConfig.relative_preset()
    assert preset.impact_hinge == preset.alignment_hinge == preset.hinge_margin == 0.0
    assert tuning.loss.hinge_terms(_at_table1(), preset) == {}
    assert float(tuning.weighted(_at_table1(), preset)) == pytest.approx(5.5)
    below = _at_table1(impact=0.9, alignment=0.94)  # both under 1 - 0.05
    assert float(tuning.weighted(below, HINGED)) == pytest.approx(
        float(tuning.weighted(below, preset))
    )


def test_hinges_price_each_unit_of_excess_linearly():
    preset = tuning.LossConfig.relative_preset()
    # At Table I both hinges are 0.05 above their start (the margin).
    h = tuning.loss.hinge_terms(_at_table1(), HINGED)
    assert float(h["impact_hinge"]) == pytest.approx(0.05)
    assert float(h["alignment_hinge"]) == pytest.approx(0.05)
    over = _at_table1(impact=1.2, alignment=1.1)
    extra = float(tuning.weighted(over, HINGED)) - float(tuning.weighted(over, preset))
    assert extra == pytest.approx(10 * 0.25 + 20 * 0.15, rel=1e-5)
    # The slope: the term's own weight plus the hinge's above the start, the weight alone below.
    g = jax.grad(lambda x: tuning.weighted(_at_table1(impact=x), HINGED))
    assert float(g(1.2)) == pytest.approx(1.0 + 10.0)
    assert float(g(0.8)) == pytest.approx(1.0)
    ga = jax.grad(lambda x: tuning.weighted(_at_table1(alignment=x), HINGED))
    assert float(ga(1.0)) == pytest.approx(0.5 + 20.0)


def test_hinges_need_the_relative_form_and_a_margin_below_one():
    with pytest.raises(tuning.TuningError, match="needs relative=True"):
        tuning.LossConfig(impact_hinge=1.0)
    with pytest.raises(tuning.TuningError, match="hinge_margin"):
        tuning.LossConfig.relative_preset().with_overrides("hinge_margin=1")
    with pytest.raises(tuning.TuningError, match="alignment_hinge"):
        tuning.LossConfig.relative_preset().with_overrides("alignment_hinge=-1")
    # Saved configurations without the hinges load as hinge-free.
    d = {k: v for k, v in vars(tuning.LossConfig.relative_preset()).items() if "hinge" not in k}
    assert tuning.LossConfig.from_dict(d) == tuning.LossConfig.relative_preset()


def test_a_schedule_run_continues_from_another_schedule_runs_weights():
    cfg = tuning.TunerConfig(schedule="linear")
    s = cfg.base_params().schedule
    w = np.linspace(-0.2, 0.2, s.weights.size).astype(np.float32)
    values = tuning.params_json(
        controller.make_params(C_m=1.3).replace(schedule=s.replace(weights=w)), ("C_m",)
    )
    theta = tuning.TunerConfig(schedule="linear", start=values).validate().start_theta()
    np.testing.assert_array_equal(np.asarray(theta["schedule"]), w)
    assert float(theta["C_m"]) == pytest.approx(np.log(1.3))
    with pytest.raises(tuning.TuningError, match="continue it with schedule set"):
        tuning.TunerConfig(start=values).validate()
    with pytest.raises(tuning.TuningError, match="differs from the run's in"):
        tuning.TunerConfig(schedule="mlp", start=values).validate()


def test_the_absolute_form_drops_the_hinges():
    """Table I's reference terms are taken with the absolute form (`adam.with_reference`)."""
    a = HINGED.absolute_form()
    assert not a.relative and a.impact_hinge == a.alignment_hinge == 0.0
    assert a.motion == HINGED.motion and a.hinge_margin == HINGED.hinge_margin
