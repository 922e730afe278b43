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
from vaufic_jax._xla_flags import COUNT_FLAG, CPU_FLAG, DEVICES_ENV, usable_cores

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
    flags = out.stdout.split()
    assert "--xla_cpu_use_fusion_emitters=true" in flags and CPU_FLAG not in flags


def _count(code: str, **env) -> list[str]:
    base = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", DEVICES_ENV)}
    out = _run(code, {**base, **env})
    assert out.returncode == 0, out.stderr
    return out.stdout.split()


def test_one_cpu_device_per_core_by_default():
    """No setting: one XLA CPU device per usable core, and jax lists them."""
    code = "import vaufic_jax, jax; print(vaufic_jax.CPU_DEVICE_COUNT, len(jax.devices('cpu')))"
    cores = str(usable_cores())
    assert _count(code) == [cores, cores]


def test_device_count_env_flag_and_user_choice():
    """VAUFIC_CPU_DEVICES sets the count; --devices K (a command line) replaces the package's
    default, also in a child that inherited it; a count in the user's XLA_FLAGS is kept."""
    show = "import os, vaufic_jax; print(vaufic_jax.CPU_DEVICE_COUNT, os.environ['XLA_FLAGS'])"
    assert _count(show, VAUFIC_CPU_DEVICES="3")[-1] == f"{COUNT_FLAG}=3"
    replace = (
        "import os, vaufic_jax; from vaufic_jax import _xla_flags\n"
        "_xla_flags.virtual_cpu_devices(['--devices', '2']); print(os.environ['XLA_FLAGS'])"
    )
    flags = _count(replace, VAUFIC_CPU_DEVICES="3")
    assert f"{COUNT_FLAG}=2" in flags and f"{COUNT_FLAG}=3" not in flags
    user = _count(show, XLA_FLAGS=f"{COUNT_FLAG}=5", VAUFIC_CPU_DEVICES="3")
    assert user[0] == "None" and f"{COUNT_FLAG}=5" in user and f"{COUNT_FLAG}=3" not in user
    kept = _count(replace, XLA_FLAGS=f"{COUNT_FLAG}=5")
    assert f"{COUNT_FLAG}=5" in kept and f"{COUNT_FLAG}=2" not in kept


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
