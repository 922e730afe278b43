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

import collections
import functools
import os

# The suite compiles ~130 XLA programs of a second or more, most of its time on 2 cores.
# LLVM's backend at -O0 compiles them ~40 % faster (the README's tuning example, cold cache,
# beside other jobs: 216 s against 371 s). What the tests check does not depend on it: the
# float32 tolerances come from rounding bounds that hold under any instruction selection,
# FMA contraction or order (docs/mjx_facts.md, fact 4), and timing checks are ratios within
# one process. The project's commands, benchmarks and result files compile at XLA's default
# level. A level the caller set is kept; commands the tests start inherit it.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
    ).strip()

# One XLA CPU device per test process (vaufic_jax gives one per core by default): the suite
# runs one pytest-xdist worker per core already, and its compiled programs and their cached
# compiles are the one-device ones. Tests of several devices pass --devices K or set it.
os.environ.setdefault("VAUFIC_CPU_DEVICES", "1")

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
    """Files with the most slow tests first (--runslow), else the most tests first: under
    pytest-xdist's --dist loadfile --no-loadscope-reorder (tests/run.sh) the longest files
    start first and the workers finish together (xdist's own order, by test count, left the
    few-test, whole-loop files for last). Without --runslow, slow tests are skipped."""
    files = [item.nodeid.split("::", 1)[0] for item in items]
    n_tests = collections.Counter(files)
    n_slow = collections.Counter(
        f for f, it in zip(files, items, strict=True) if "slow" in it.keywords
    )
    runslow = config.getoption("--runslow")
    rank = {f: (-n_slow[f] if runslow else 0, -n_tests[f]) for f in n_tests}
    order = sorted(range(len(items)), key=lambda i: rank[files[i]])  # stable within a file
    items[:] = [items[i] for i in order]
    if runslow:
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow (CI does)")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
