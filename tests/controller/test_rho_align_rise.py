"""How soon rho_align can be full: the bound behind the Fig. 3 identification study.

Eq. (rhoDot) with h = 1 - C / C_m <= 1 gives rho_align(t) <= (rho_0 + rho_min) e^t - rho_min,
so from the paper's rho_align(0) = 0 with Table I's rho_min = 0.001 it is full (1) no earlier
than ln(1 + 1 / rho_min) = 6.9 s, whatever C does: the paper's "increases over 0-5 s" needs
rho_align(0) >= (1 + rho_min) e^-5 - rho_min = 0.0058 (or a larger rho_min).
`experiments/studies/fig3_identification/README.md` measures it in the loop.
"""

import math

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split

import jax
import jax.numpy as jnp
import pytest

from vaufic_jax import controller as ctl
from vaufic_jax.controller import shaping
from vaufic_jax.controller.switches import EXACT

DT_S = 1e-3
# The exact step is the ODE's solution for h held over the step; float32 sums of 8000 steps
# of O(1) values round to ~1e-3 s in the crossing time (one step).
T_TOL_S = 2e-3


@jax.jit
def _full_at_s(rho_0, rho_min, h):
    """The first time [s] rho_align reaches 1 from rho_0 at constant h (8 s at 1 kHz)."""

    def body(r, _):
        r = shaping.rho_align_step(r, h, rho_min, DT_S, EXACT)
        return r, r

    _, rs = jax.lax.scan(body, jnp.asarray(rho_0, jnp.float32), length=8000)
    return (jnp.argmax(rs >= 1.0) + 1) * DT_S


def test_from_zero_full_no_earlier_than_ln_1_plus_1_over_rho_min():
    rho_min = float(ctl.TABLE_I["rho_min"])
    bound = math.log(1.0 + 1.0 / rho_min)
    assert bound == pytest.approx(6.909, abs=1e-3)
    assert float(_full_at_s(0.0, rho_min, jnp.float32(1.0))) == pytest.approx(bound, abs=T_TOL_S)
    # Any C > 0 (h < 1) is slower still.
    assert float(_full_at_s(0.0, rho_min, jnp.float32(0.9))) > bound + 0.5


def test_initial_value_for_full_by_5_s():
    rho_min = float(ctl.TABLE_I["rho_min"])
    rho_0 = (1.0 + rho_min) * math.exp(-5.0) - rho_min  # 0.00574
    assert float(_full_at_s(rho_0, rho_min, jnp.float32(1.0))) == pytest.approx(5.0, abs=T_TOL_S)
