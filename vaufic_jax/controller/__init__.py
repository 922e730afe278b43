"""VA-UFIC controller (paper Sec. II) as pure functions over explicit state.

Every public function of the controller modules (and of `vaufic_jax.so3`) takes Python
scalars, numpy arrays or JAX arrays (`vaufic_jax._pytree.array_args`).
"""

from vaufic_jax.controller.params import (
    TABLE_I,
    ControllerOptions,
    ControllerParams,
    InvalidParameterError,
    make_params,
    params_to_json,
    require_params,
)
from vaufic_jax.controller.switches import EXACT, Smoothing
from vaufic_jax.controller.vaufic import ControlInfo, ControllerState, Sensed, init, step

__all__ = [
    "EXACT",
    "TABLE_I",
    "ControlInfo",
    "ControllerOptions",
    "ControllerParams",
    "ControllerState",
    "InvalidParameterError",
    "Sensed",
    "Smoothing",
    "init",
    "make_params",
    "params_to_json",
    "require_params",
    "step",
]
