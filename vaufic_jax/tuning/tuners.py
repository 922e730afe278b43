"""The tuner entry point: `tune(cfg, out_dir)` runs `cfg.method` ("adam": gradients
through the loop, `adam.py`; "cmaes": CMA-ES over the same log-space box, `cmaes.py`)."""

from __future__ import annotations

import pathlib
from collections.abc import Callable

import jax

from vaufic_jax import rollout
from vaufic_jax.tuning.adam import tune_adam
from vaufic_jax.tuning.cmaes import tune_cmaes
from vaufic_jax.tuning.config import TunerConfig, TuneResult


def tune(
    cfg: TunerConfig,
    out_dir: pathlib.Path,
    *,
    resume: bool = False,
    progress: bool = True,
    value_and_grad: Callable | None = None,
    population_value: Callable | None = None,
    data: tuple[rollout.Scene, jax.Array] | None = None,
) -> TuneResult:
    """Tune with `cfg.method`, checkpointing to out_dir/checkpoint after every step
    (`resume` continues). value_and_grad (adam) / population_value (cmaes) and data:
    precompiled batch functions and their (scenes, keys), to reuse (tests, benchmarks)."""
    if cfg.method == "cmaes":
        return tune_cmaes(
            cfg, out_dir, resume=resume, progress=progress,
            population_value=population_value, data=data,
        )  # fmt: skip
    return tune_adam(
        cfg, out_dir, resume=resume, progress=progress, value_and_grad=value_and_grad, data=data
    )
