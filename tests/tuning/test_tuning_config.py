"""TunerConfig, LossConfig and EstimatorConfig are checked when they are built: a misspelt
mode or an out-of-range size raises TuningError naming the field (and the choices) where the
config is written, before any rollout compiles."""

import pytest

from vaufic_jax import tuning
from vaufic_jax.tuning.gradients import EstimatorConfig


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (dict(method="adamw"), r"method must be one of \('adam', 'cmaes'\)"),
        (dict(vision="camera"), "vision must be one of"),
        (dict(contact="mujoco_analitic"), r"contact must be one of \['mujoco'"),
        (dict(eval_contact="rigid"), "contact must be one of"),
        (dict(aggregate="median"), "aggregate must be one of"),
        (dict(names=("C_m", "nope")), "tunable names"),
        (dict(n_train=0), "n_train >= 1"),
        (dict(env_batch=0), "env_batch >= 1"),
        (dict(population=1), "population"),
        (dict(train_seed=1, heldout_seed=1), "held-out seed"),
        (dict(loss={"force": 1.0}), "loss must be a LossConfig"),
        (dict(estimator="truncated"), "estimator must be an EstimatorConfig"),
    ],
)  # fmt: skip
def test_tuner_config_refused_when_built(change, match):
    with pytest.raises(tuning.TuningError, match=match):
        tuning.TunerConfig(**change)


def test_loss_and_estimator_refused_when_built():
    with pytest.raises(tuning.TuningError, match="force_target must be rho_frc or f_d"):
        tuning.LossConfig(force_target="f_true")
    with pytest.raises(tuning.TuningError, match="loss weight motion"):
        tuning.LossConfig(motion=-1.0)
    with pytest.raises(tuning.TuningError, match="estimator must be one of"):
        EstimatorConfig(name="reinforce")
    with pytest.raises(tuning.TuningError, match="autodiff must be one of"):
        EstimatorConfig(autodiff="backward")


def test_start_values_checked_by_validate():
    """`start` builds controller parameters to check its values, so it is checked by
    `validate` (which `tune` calls first), not when the config is built; its names are."""
    cfg = tuning.TunerConfig(names=("C_m",), start={"C_m": 1e9})
    with pytest.raises(tuning.TuningError):
        cfg.validate()
