"""vaufic_jax: differentiable, batched VA-UFIC (Karacan et al.) on a Franka Panda in MJX.

Importing this package first puts ``--xla_cpu_use_fusion_emitters=false`` into
``XLA_FLAGS`` (see `vaufic_jax._xla_flags`); everything else is imported after it.

`Error` is the base class of every domain error the package raises (`vaufic_jax.errors`).
"""

from vaufic_jax._xla_flags import apply_cpu_flag as _apply_cpu_flag

XLA_CPU_FLAG_APPLIED = _apply_cpu_flag()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", False)

from vaufic_jax.errors import Error  # noqa: E402

__all__ = ["XLA_CPU_FLAG_APPLIED", "Error"]
