"""Tuning VA-UFIC's gains through the whole MJX loop.

    theta (log-space gains)  --params.to_params-->  ControllerParams  --rollout-->  Trajectory
    Trajectory --loss.loss_terms--> weighted loss;  gradients: value_and_grad per scene,
    combined;  tuners: adam on it;  heldout: Table I vs tuned on unseen curvatures

Modules (one job each; this package only re-exports):
    params     log-space parameters, bounds, load / save of tuned gains
    loss       the training objective's terms and weights, loss(theta, scene, key)
    problem    training / held-out scenes from a seed, the training and evaluation loops
    gradients  per-environment gradients and how they combine into one batch gradient
    tuners     TunerConfig, checkpoint / resume, the tuner
    heldout    evaluation on held-out curvatures with the exact law, paired differences
Figures of a run are in `vaufic_jax.plots` (`plot_loss`, `plot_heldout`).
"""

from vaufic_jax.tuning.gradients import (
    AGGREGATES,
    combine,
    make_env_value_and_grad,
    make_value,
    make_value_and_grad,
)
from vaufic_jax.tuning.heldout import evaluate, heldout, paired, spread
from vaufic_jax.tuning.loss import LossConfig, loss_terms, make_loss_fn, weighted
from vaufic_jax.tuning.params import (
    BOUNDS,
    DEFAULT_NAMES,
    FORCE_NAMES,
    Theta,
    TuningError,
    check_names,
    flatten_theta,
    from_params,
    load_params,
    log_bounds,
    params_json,
    project,
    to_params,
)
from vaufic_jax.tuning.problem import (
    eval_config,
    make_rollout_batch,
    scenes_from_seed,
    train_config,
    train_model,
)
from vaufic_jax.tuning.tuners import (
    TunerConfig,
    TuneResult,
    load_checkpoint,
    one_plus_one_es,
    save_checkpoint,
    tune,
)

__all__ = [
    "AGGREGATES",
    "BOUNDS",
    "DEFAULT_NAMES",
    "FORCE_NAMES",
    "LossConfig",
    "Theta",
    "TuneResult",
    "TunerConfig",
    "TuningError",
    "check_names",
    "combine",
    "eval_config",
    "evaluate",
    "flatten_theta",
    "from_params",
    "heldout",
    "load_checkpoint",
    "load_params",
    "log_bounds",
    "loss_terms",
    "make_env_value_and_grad",
    "make_loss_fn",
    "make_rollout_batch",
    "make_value",
    "make_value_and_grad",
    "one_plus_one_es",
    "paired",
    "params_json",
    "project",
    "save_checkpoint",
    "scenes_from_seed",
    "spread",
    "to_params",
    "train_config",
    "train_model",
    "tune",
    "weighted",
]
