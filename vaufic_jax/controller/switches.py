"""Every switch of the control law in an exact and a smooth form, over one code path.

The paper's law is full of case distinctions (lambda, the saturations of rho_align, the
cases of rho_frc, the tank valves). `Smoothing` is a static option: with
``enabled=False`` (the default) each function below is the paper's exact switch; with
``enabled=True`` it is a smooth surrogate whose width is ``temperature`` times the
switch's own scale, so gradients flow through it. Arguments are passed already divided by
their physical scale, so one dimensionless temperature serves every switch.
"""

import math
import numbers

import jax
import jax.numpy as jnp

from vaufic_jax._pytree import array_args, pytree_dataclass, static_field


@pytree_dataclass
class Smoothing:
    """Static choice of exact or smooth switches.

    enabled: False -> exact law (simulation, evaluation); True -> smooth law (gradients).
    temperature: width of each smooth switch, as a fraction of the switch's own scale.
    """

    enabled: bool = static_field(default=False)
    temperature: float = static_field(default=0.05)

    def __post_init__(self) -> None:
        """Checked when built: enabled a bool, temperature a finite number > 0."""
        t = self.temperature
        if not isinstance(self.enabled, bool):
            msg = f"Smoothing.enabled must be a bool, got {self.enabled!r}"
        elif (
            isinstance(t, bool) or not isinstance(t, numbers.Real) or not math.isfinite(t) or t <= 0
        ):
            msg = f"Smoothing.temperature must be a finite number > 0, got {t!r}"
        else:
            return
        from vaufic_jax.controller.params import InvalidParameterError  # (params imports us)

        raise InvalidParameterError(msg)


EXACT = Smoothing()


@array_args
def heaviside(x: jnp.ndarray, sm: Smoothing) -> jnp.ndarray:
    """1 where x > 0, else 0; smooth: logistic of width `temperature`."""
    if sm.enabled:
        return jax.nn.sigmoid(x / sm.temperature)
    return (x > 0).astype(jnp.result_type(x, jnp.float32))


@array_args
def softplus(x: jnp.ndarray, sm: Smoothing) -> jnp.ndarray:
    """max(x, 0); smooth: `temperature * log(1 + exp(x / temperature))`."""
    if sm.enabled:
        return sm.temperature * jax.nn.softplus(x / sm.temperature)
    return jnp.maximum(x, 0.0)


@array_args
def clip(x: jnp.ndarray, lo: jnp.ndarray, hi: jnp.ndarray, sm: Smoothing) -> jnp.ndarray:
    """Saturation of x to [lo, hi]; smooth: difference of two softplus ramps, then a hard
    clip (a no-op up to O(temperature * exp(-1 / temperature))) so the bounds hold exactly."""
    if sm.enabled:
        x = lo + softplus(x - lo, sm) - softplus(x - hi, sm)
    return jnp.clip(x, lo, hi)


@array_args
def minimum(a: jnp.ndarray, b: jnp.ndarray, sm: Smoothing) -> jnp.ndarray:
    """min(a, b); smooth: a - softplus(a - b)."""
    return a - softplus(a - b, sm)


@array_args
def cosine_ramp(u: jnp.ndarray) -> jnp.ndarray:
    """C1 ramp: 0 for u <= 0, (1 - cos(pi u)) / 2 on (0, 1), 1 for u >= 1.

    This is the smooth transition function the paper asks for inside the tank valves
    (sigma in (0, 1] above the lower limit, kappa in [0, 1] below the upper limit) but does
    not give; it is smooth in both modes, so it needs no surrogate.
    """
    u = jnp.clip(u, 0.0, 1.0)
    return 0.5 * (1.0 - jnp.cos(jnp.pi * u))
