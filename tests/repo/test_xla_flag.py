"""The XLA CPU flag that batching depends on (docs/mjx_facts.md, facts 1-2)."""

import os
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from vaufic_jax import robot
from vaufic_jax._xla_flags import CPU_FLAG

PER_ENV_RATIO_BOUND = 2.0  # batch-8 per-env cost <= 2x one env (measured ~0.2-0.5; bug: ~300x)


def _run(code: str, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )


def test_import_appends_flag_to_user_flags():
    env = {**os.environ, "XLA_FLAGS": "--xla_dump_to=/tmp/nowhere_vaufic"}
    code = "import os, vaufic_jax; print(os.environ['XLA_FLAGS']); print(vaufic_jax.XLA_CPU_FLAG_APPLIED)"
    out = _run(code, env)
    assert out.returncode == 0, out.stderr
    flags, applied = out.stdout.split("\n")[:2]
    assert "--xla_dump_to=/tmp/nowhere_vaufic" in flags and CPU_FLAG in flags
    assert applied == "True"


def test_import_after_jax_warns():
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    code = (
        "import warnings, jax\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    import vaufic_jax\n"
        "print(vaufic_jax.XLA_CPU_FLAG_APPLIED, any('after jax' in str(x.message) for x in w))"
    )
    out = _run(code, env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-2:] == ["False", "True"]


def test_user_choice_respected():
    env = {**os.environ, "XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}
    out = _run("import os, vaufic_jax; print(os.environ['XLA_FLAGS'])", env)
    assert out.stdout.strip() == "--xla_cpu_use_fusion_emitters=true"


@pytest.mark.slow
@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the slowdown is XLA:CPU's")
def test_batched_cpu_rollout_is_not_slow():
    """Per-env cost of a batch-8 scan of mjx.step vs a single-env scan, in this process."""
    assert CPU_FLAG in os.environ.get("XLA_FLAGS", "")
    m = mjx.put_model(robot.load_model())
    d0 = mjx.make_data(m).replace(qpos=jnp.zeros(m.nq).at[:7].set(jnp.asarray(robot.Q_READY)))

    def roll(d):
        def body(d, _):
            d = mjx.step(m, d.replace(ctrl=d.qfrc_bias[:7]))
            return d, None

        return jax.lax.scan(body, d, None, length=100)[0].qpos

    single = jax.jit(roll)
    batch = jax.jit(jax.vmap(roll))
    d8 = jax.tree.map(lambda a: jnp.stack([a] * 8), d0)

    def best_of(f, x, n=3):
        jax.block_until_ready(f(x))  # compile
        ts = []
        for _ in range(n):
            t = time.perf_counter()
            jax.block_until_ready(f(x))
            ts.append(time.perf_counter() - t)
        return min(ts)

    t1 = best_of(single, d0)
    t8 = best_of(batch, d8)
    ratio = (t8 / 8) / t1
    print(f"per-env cost ratio batch 8 / single: {ratio:.2f} (t1 {t1 * 1e3:.1f} ms)")
    assert np.isfinite(ratio) and ratio < PER_ENV_RATIO_BOUND
