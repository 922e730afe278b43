"""The float dtype the library creates its arrays in.

JAX's default float dtype: float32, or float64 where the user enabled ``jax_enable_x64``
(``JAX_ENABLE_X64=1``, ``jax.config.update("jax_enable_x64", True)`` or the
``jax.enable_x64(True)`` context). The library never changes that setting. Parameters,
policies, scenes, observer and controller state are created in this dtype, and the loop's
state takes the dtype of MJX's data (the same one, where the model was put in the same mode),
so a whole rollout runs in float32 by default and in float64 when asked.

Fixed dtypes, where the library needs them, are written where they are needed: MuJoCo stores
height fields in float32 (`rollout._hfield` casts to the model's field), step counters are
int32, and the surfaces' parameters are float32 like the height field MuJoCo simulates (cast
their leaves to float64 for a float64 ground truth). See docs/mjx_facts.md for the MJX dtypes.
"""

import jax
import jax.numpy as jnp
import numpy as np


def default_float() -> np.dtype:
    """float32, or float64 where jax_enable_x64 is on (read at call time)."""
    return np.dtype(jax.dtypes.canonicalize_dtype(jnp.float64))
