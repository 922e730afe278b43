"""vaufic_jax: differentiable, batched VA-UFIC (Karacan et al.) on a Franka Panda in MJX.

The three things users do, one name each (loaded on first use):

    import vaufic_jax
    vaufic_jax.enable_compile_cache()                    # persistent XLA cache, one call
    traj, model, _ = vaufic_jax.run_experiment()         # the paper's experiment (20 s)
    rows, summary = vaufic_jax.evaluate_batch(vaufic_jax.BatchConfig(n=64))
    result = vaufic_jax.tune(vaufic_jax.TunerConfig(), "results/tuning")

- `run_experiment` = `experiment.run`: one run on a surface (the paper's by default);
- `evaluate_batch` = `batch.evaluate` with `BatchConfig`: N sampled curvatures, a row each;
- `tune` = `tuning.tune` with `TunerConfig`: gains tuned through the loop, checkpointed;
- `enable_compile_cache` = `compile_cache.enable_compile_cache`.
The same as installed commands: `vaufic-paper`, `vaufic-batch`, `vaufic-tune`.

Importing this package, before anything else:
- puts ``--xla_cpu_use_fusion_emitters=false`` into ``XLA_FLAGS`` (`vaufic_jax._xla_flags`;
  why: docs/mjx_facts.md), which only works if jax has not been imported yet;
- gives XLA's CPU backend one device per usable core (``VAUFIC_CPU_DEVICES=K`` for K; the
  user's own ``--xla_force_host_platform_device_count`` wins), so that batched work on a
  CPU-only machine uses every core (`vaufic_jax._xla_flags.apply_cpu_device_count`;
  docs/performance.md);
- keeps mujoco-mjx's "Failed to import warp" lines off the console when the optional Warp
  backend is simply not installed (`vaufic_jax._quiet_imports`).
It imports neither jax nor mujoco (the names above load them when first used) and changes
no JAX configuration. The library computes in JAX's default float dtype: float32, or
float64 where the user enabled ``jax_enable_x64`` (`vaufic_jax._dtypes`).

`Error` is the base class of every domain error the package raises (`vaufic_jax.errors`).
"""

import importlib

from vaufic_jax._xla_flags import apply_cpu_device_count as _apply_cpu_device_count
from vaufic_jax._xla_flags import apply_cpu_flag as _apply_cpu_flag

XLA_CPU_FLAG_APPLIED = _apply_cpu_flag()
CPU_DEVICE_COUNT = _apply_cpu_device_count()

from vaufic_jax import _quiet_imports  # noqa: E402

_quiet_imports.install()

from vaufic_jax.errors import Error  # noqa: E402

# name -> (module, attribute): resolved on first access (PEP 562), so importing the package
# stays cheap and leaves jax unimported until the caller has had the chance to configure it.
_LAZY = {
    "run_experiment": ("vaufic_jax.experiment", "run"),
    "evaluate_batch": ("vaufic_jax.batch", "evaluate"),
    "BatchConfig": ("vaufic_jax.batch", "BatchConfig"),
    "tune": ("vaufic_jax.tuning", "tune"),
    "TunerConfig": ("vaufic_jax.tuning", "TunerConfig"),
    "enable_compile_cache": ("vaufic_jax.compile_cache", "enable_compile_cache"),
}

__all__ = ["XLA_CPU_FLAG_APPLIED", "Error", *_LAZY]


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module 'vaufic_jax' has no attribute {name!r}")
    module, attr = _LAZY[name]
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
