"""Test configuration: strict JAX shape rules, a fast hypothesis profile, shared jitted
controller functions (each compile of `controller.step` costs seconds on 2 cores).

`vaufic_jax` is imported before jax so its XLA CPU flag is in place.

Tolerances: a float32 tolerance is a bound of the rounding analysis (n roundings of values of
size s, times the computation's condition), written beside it; such a bound holds on every
IEEE CPU, whatever its vector width, FMA contraction or summation order. Where two float32
computations round differently by design (vmap vs loop, two XLA programs, finite
differences) and the difference is amplified (eigenvectors, quantisation, contact), the test
checks the logic in float64 (`jax.enable_x64(True)`) instead: a tolerance measured on one CPU
is not a tolerance (docs/mjx_facts.md, fact 4).
"""

import functools
import os

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split

import jax
import pytest
from hypothesis import HealthCheck, settings

from vaufic_jax import controller as ctl

# The suite's float32 tolerances are float32's: run in JAX's default dtype whatever the caller's
# environment says (the library itself never changes this setting; float64 checks use
# `jax.enable_x64(True)` blocks, and tests/repo/test_import.py runs float64 in a subprocess).
jax.config.update("jax_enable_x64", False)

# Like diffrax: any implicit rank promotion (e.g. (3,) + (3, 1)) is an error in the tests of
# our own JAX code. Not globally: MJX itself broadcasts (3, 3) * (3,) inside mjx.step.
STRICT_RANK_MODULES = (
    "test_controller_reference",
    "test_tank_properties",
    "test_shaping_properties",
    "test_transforms",
    "test_step_gradients_and_params",
    "test_so3",
)


@pytest.fixture(autouse=True)
def _strict_rank_promotion(request):
    if request.module.__name__.rsplit(".", 1)[-1] in STRICT_RANK_MODULES:
        with jax.numpy_rank_promotion("raise"):
            yield
    else:
        yield


# "ci" (default) keeps the property tests to a few seconds; "thorough" for a long local run:
#   HYPOTHESIS_PROFILE=thorough pytest tests/...
settings.register_profile(
    "ci",
    max_examples=25,
    deadline=None,
    derandomize=True,  # fixed seeds: the same examples every run
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile(
    "thorough", max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


class ControllerFns:
    """Jitted `controller.step` and a `lax.scan` rollout of it, one compile per options.

    step(params, state, sensed, policy, dt) -> (tau, state, info)
    rollout(params, state0, sensed_seq, policy, dt_seq) -> (tau_seq, state_seq, info_seq):
      sensed_seq and dt_seq carry a leading time axis; state_seq[k] is the state after step k.
    dt is traced, so every time step shares one compile.
    """

    @functools.cache  # one instance per session
    def step(self, options: ctl.ControllerOptions):
        def f(params, state, sensed, policy, dt):
            return ctl.step(params, state, sensed, policy, dt=dt, options=options)

        return jax.jit(f)

    @functools.cache
    def rollout(self, options: ctl.ControllerOptions):
        def f(params, state0, sensed_seq, policy, dt_seq):
            def body(state, xs):
                sensed, dt = xs
                tau, state, info = ctl.step(params, state, sensed, policy, dt=dt, options=options)
                return state, (tau, state, info)

            _, (tau, states, infos) = jax.lax.scan(body, state0, (sensed_seq, dt_seq))
            return tau, states, infos

        return jax.jit(f)


@pytest.fixture(scope="session")
def controller_fns() -> ControllerFns:
    return ControllerFns()


def pytest_addoption(parser):
    parser.addoption(
        "--runslow", action="store_true", default=False, help="also run tests marked slow"
    )


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow (CI does)")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
