"""Tuning VA-UFIC's gains through the whole MJX loop.

    theta (log-space gains) --params.to_params--> ControllerParams --rollout--> Trajectory
    Trajectory --loss.loss_terms--> weighted loss
    adam: gradients through the loop (gradients.py);  cmaes: the loss alone, vmapped
    heldout: Table I against the tuned gains on unseen curvatures, exact law

Modules (one job each; this package only re-exports):
    params     log-space parameters, bounds, load / save of tuned gains
    loss       the training objective's terms and weights, loss(theta, scene, key)
    problem    training / held-out scenes from a seed, the training and evaluation loops
    gradients  per-environment gradients and how they combine into one batch gradient
    config     TunerConfig (what a run depends on), TuneResult
    checkpoint save / load of a run's state (resume), both files or neither
    adam       the gradient tuner
    cmaes      CMA-ES (evosax), the population through one vmapped call of the loop
    tuners     tune(cfg): the method cfg names; estimate(cfg): its cost
    heldout    evaluation on held-out curvatures with the exact law, paired differences
Figures of a run are in `vaufic_jax.plots` (`plot_loss`, `plot_heldout`).
"""

from vaufic_jax.tuning.adam import training_data, training_loss, tune_adam, with_reference
from vaufic_jax.tuning.checkpoint import find_checkpoint, load_checkpoint, save_checkpoint
from vaufic_jax.tuning.cmaes import make_population_value, tune_cmaes
from vaufic_jax.tuning.config import METHODS, TunerConfig, TuneResult, default_population
from vaufic_jax.tuning.gradients import (
    AGGREGATES,
    ESTIMATOR_FNS,
    ESTIMATORS,
    Estimate,
    EstimatorConfig,
    alpha_order,
    blend_alpha,
    combine,
    first_order,
    make_env_value_and_grad,
    make_value,
    make_value_and_grad,
    randomized_smoothing,
    zeroth_order,
)
from vaufic_jax.tuning.heldout import (
    GOALS,
    NO_LOWER,
    compare,
    evaluate,
    goals,
    heldout,
    paired,
    spread,
    transfers,
)
from vaufic_jax.tuning.loss import (
    RELATIVE_FLOORS,
    LossConfig,
    loss_terms,
    make_loss_fn,
    relative_terms,
    weighted,
)
from vaufic_jax.tuning.params import (
    BOUNDS,
    DAMPING_NAMES,
    DEFAULT_NAMES,
    FORCE_NAMES,
    SCHEDULE,
    Theta,
    TuningError,
    check_names,
    flatten_theta,
    from_params,
    load_params,
    load_values,
    log_bounds,
    make_schedule,
    params_from_values,
    params_json,
    project,
    to_params,
)
from vaufic_jax.tuning.problem import (
    eval_config,
    make_rollout_batch,
    scenes_batched,
    scenes_for,
    scenes_from_seed,
    train_config,
    train_model,
)
from vaufic_jax.tuning.tuners import estimate, tune

__all__ = [
    "AGGREGATES",
    "BOUNDS",
    "DAMPING_NAMES",
    "DEFAULT_NAMES",
    "ESTIMATORS",
    "ESTIMATOR_FNS",
    "FORCE_NAMES",
    "GOALS",
    "METHODS",
    "NO_LOWER",
    "RELATIVE_FLOORS",
    "SCHEDULE",
    "Estimate",
    "EstimatorConfig",
    "LossConfig",
    "Theta",
    "TuneResult",
    "TunerConfig",
    "TuningError",
    "alpha_order",
    "blend_alpha",
    "check_names",
    "combine",
    "compare",
    "default_population",
    "estimate",
    "eval_config",
    "evaluate",
    "find_checkpoint",
    "first_order",
    "flatten_theta",
    "from_params",
    "goals",
    "heldout",
    "load_checkpoint",
    "load_params",
    "load_values",
    "log_bounds",
    "loss_terms",
    "make_env_value_and_grad",
    "make_loss_fn",
    "make_population_value",
    "make_rollout_batch",
    "make_schedule",
    "make_value",
    "make_value_and_grad",
    "paired",
    "params_from_values",
    "params_json",
    "project",
    "randomized_smoothing",
    "relative_terms",
    "save_checkpoint",
    "scenes_batched",
    "scenes_for",
    "scenes_from_seed",
    "spread",
    "to_params",
    "train_config",
    "train_model",
    "training_data",
    "training_loss",
    "transfers",
    "tune",
    "tune_adam",
    "tune_cmaes",
    "weighted",
    "with_reference",
    "zeroth_order",
]
