"""vaufic_jax: differentiable, batched VA-UFIC (Karacan et al.) on a Franka Panda in MJX.

Importing this package, before anything else:
- puts ``--xla_cpu_use_fusion_emitters=false`` into ``XLA_FLAGS`` (`vaufic_jax._xla_flags`;
  why: docs/mjx_facts.md), which only works if jax has not been imported yet;
- keeps mujoco-mjx's "Failed to import warp" lines off the console when the optional Warp
  backend is simply not installed (`vaufic_jax._quiet_imports`).
It changes no JAX configuration. The library computes in JAX's default float dtype:
float32, or float64 where the user enabled ``jax_enable_x64`` (`vaufic_jax._dtypes`).

`Error` is the base class of every domain error the package raises (`vaufic_jax.errors`).
"""

from vaufic_jax._xla_flags import apply_cpu_flag as _apply_cpu_flag

XLA_CPU_FLAG_APPLIED = _apply_cpu_flag()

from vaufic_jax import _quiet_imports  # noqa: E402

_quiet_imports.install()

from vaufic_jax.errors import Error  # noqa: E402

__all__ = ["XLA_CPU_FLAG_APPLIED", "Error"]
