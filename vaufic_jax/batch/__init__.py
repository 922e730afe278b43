"""Batched evaluation: N random curvatures, one row of the paper's metrics per environment.

    from vaufic_jax import batch
    rows, summary = batch.evaluate(batch.BatchConfig(n=256, seed=0, vision="oracle"))

Environment i depends on (seed, i) alone; environments are prepared on the device in batched
JAX (surfaces, IK, start checks: `environments`), rolled out in sharded chunks that overlap
with preparation and row building (`running`), with metrics, the tanks' ledger and the
success reasons computed on the device (`checks`), and reported as rows, a summary, CSV and
plots (`reporting`). Settings are one validated `BatchConfig` (`config`). Into a result
folder, locked, written atomically and resumable after a kill: `evaluate_to` (`folder`).
"""

from .checks import REASONS
from .config import (
    DEFAULT_OBSERVER_NOISE_NM,
    BatchConfig,
    BatchConfigError,
    StartJitter,
    SuccessCriteria,
    round_chunk,
)
from .environments import SETUP_REASONS, EnvBatch, envs_from_surfaces, make_envs
from .folder import FolderResult, estimate, evaluate_to, run_identity
from .reporting import (
    metric_columns,
    passivity_summary,
    per_kind_metrics,
    per_kind_metrics_table,
    per_kind_table,
    plot_distributions,
    summarize,
    write_rows_csv,
)
from .running import ProgramCache, evaluate, evaluate_envs

__all__ = [
    "DEFAULT_OBSERVER_NOISE_NM",
    "REASONS",
    "SETUP_REASONS",
    "BatchConfig",
    "BatchConfigError",
    "EnvBatch",
    "FolderResult",
    "ProgramCache",
    "StartJitter",
    "SuccessCriteria",
    "envs_from_surfaces",
    "estimate",
    "evaluate",
    "evaluate_envs",
    "evaluate_to",
    "make_envs",
    "metric_columns",
    "passivity_summary",
    "per_kind_metrics",
    "per_kind_metrics_table",
    "per_kind_table",
    "plot_distributions",
    "round_chunk",
    "run_identity",
    "summarize",
    "write_rows_csv",
]
