"""The tanks' damping credit read two ways (paper reading 7, `ControllerOptions.damping_credit`):
each tank's books close under both; only the default stores the dissipation once, so only it
keeps the two tanks' ports inside the combined passivity bound (`passivity.combined_excess_j`),
and the ledger's per-tank excess does not see the difference. Tank steps on hand-made powers
(no loop compile): the damping dissipates P_d every step, the variable spring asks for more,
and the force loop alternates absorbing (lambda = 1: it is credited) and drawing."""

import numpy as np

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split

import types

import jax
import jax.numpy as jnp
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vaufic_jax import controller as ctl
from vaufic_jax import passivity
from vaufic_jax.controller import tanks
from vaufic_jax.controller.params import DAMPING_CREDITS
from vaufic_jax.controller.switches import EXACT

N = 200
DT = 1e-3
P = ctl.make_params()
INIT = (P.S_ti_0_j, P.S_tf_0_j)
LIM = (P.S_ti_min_j, P.S_ti_max_j, P.S_tf_min_j, P.S_tf_max_j)
# float32 sums of N steps of up to ~2e3 W x 1 ms: N * ulp(40 J) ~ 1e-3 J
BOOKS_TOL_J = 2e-3


def _run(P_d, P_var, P_f_draw, reading):
    """N steps of both tanks: (final levels, ledger)."""

    def body(c, k):
        S_i, S_f, led = c
        P_f = jnp.where(k % 2 == 0, -1e-3, P_f_draw)  # absorb (credited), then draw
        ti = tanks.impedance_tank(
            S_i, P_var, P_d, P.S_ti_min_j, P.S_ti_max_j, P.valve_band_j, DT, EXACT
        )
        P_d_f = tanks.force_damping_credit_w(P_d, ti.beta, reading)
        tf, _, gain = tanks.force_tank(
            S_f, P_f, P_d_f, P.S_tf_min_j, P.S_tf_max_j, P.valve_band_j, DT, EXACT
        )
        info = types.SimpleNamespace(
            P_var_w=ti.sigma * P_var, P_force_w=gain * P_f, P_damp_w=P_d, tank_i=ti, tank_f=tf
        )
        return (ti.S_next_j, tf.S_next_j, passivity.update(led, info, DT)), None

    c0 = (jnp.float32(INIT[0]), jnp.float32(INIT[1]), passivity.init(*INIT))
    (S_i, S_f, led), _ = jax.lax.scan(body, c0, jnp.arange(N))
    return (S_i, S_f), led


@jax.jit
def _run_both(P_d, P_var, P_f_draw):
    """Both readings in one program (one compile for every example)."""
    return {r: _run(P_d, P_var, P_f_draw, r) for r in DAMPING_CREDITS}


powers = st.tuples(
    st.floats(200.0, 1000.0),  # damping dissipation P_d [W]
    st.floats(2.0, 4.0),  # the spring asks for this times P_d: it empties its tank
    st.floats(100.0, 2000.0),  # the force loop's draw [W]
)


@settings(max_examples=15, deadline=None)
@given(powers)
def test_books_close_both_readings_and_only_the_default_stays_passive(pw):
    P_d, ratio, P_f = pw
    out = {}
    runs = _run_both(jnp.float32(P_d), jnp.float32(ratio * P_d), jnp.float32(P_f))
    for reading, (final, led) in runs.items():
        row = passivity.ledger_row(led, final, INIT, LIM)
        for i, tank in enumerate(passivity.TANKS):  # S_T = S_0 + stored - released - discarded
            a = getattr(led, tank)
            assert float(final[i]) == pytest.approx(
                float(INIT[i] + a.stored_j - a.released_j - a.discarded_j), abs=BOOKS_TOL_J
            )
        # neither tank goes below its lower limit: the per-tank excess is 0 in both readings
        assert float(row["passivity_excess_j"]) <= passivity.EXCESS_TOL_J
        out[reading] = (led, float(passivity.combined_excess_j(led, INIT, LIM)))
    led_d, exc_d = out["impedance_first"]
    led_b, exc_b = out["both"]
    assert exc_d <= BOOKS_TOL_J  # the ports stay inside the tanks' energy plus dissipation
    # the literal reading credits the force tank with the dissipation again (lambda beta_f
    # P_d every absorbing step, up to its upper limit) and its port draws it: past the bound
    assert exc_b > 0.1
    assert float(led_b.force.released_j) > float(led_d.force.released_j) + exc_b - BOOKS_TOL_J


def test_credit_readings():
    P_d, beta = jnp.float32(3.0), jnp.float32(0.25)
    assert float(tanks.force_damping_credit_w(P_d, beta)) == pytest.approx(2.25)
    assert float(tanks.force_damping_credit_w(P_d, beta, "both")) == pytest.approx(3.0)
    with pytest.raises(ValueError, match="damping credit"):
        tanks.force_damping_credit_w(P_d, beta, "neither")
    assert ctl.ControllerOptions().damping_credit == "impedance_first"
    with pytest.raises(ctl.InvalidParameterError, match="damping_credit must be one of"):
        ctl.ControllerOptions(damping_credit="paper")
    assert np.isfinite(float(tanks.force_damping_credit_w(P_d, beta, "both")))
