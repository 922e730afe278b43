"""What `import vaufic_jax` does to the user's process: it sets the XLA CPU flag (tested in
test_xla_flag.py) and nothing else in JAX's configuration, it prints nothing about
mujoco-mjx's optional Warp backend, and the library follows the user's float dtype: float32
by default (test_rollout.py checks the loop's), float64 where the user enabled x64.

Each check runs in a fresh interpreter (import-time behaviour, process-wide settings).
"""

import io
import json
import os
import subprocess
import sys
import textwrap

import pytest

from vaufic_jax import _quiet_imports


def _run(code: str, timeout_s: float = 120.0, **env: str) -> subprocess.CompletedProcess:
    full_env = {k: v for k, v in os.environ.items() if k not in ("JAX_ENABLE_X64", "XLA_FLAGS")}
    full_env.update(env)
    out = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        env=full_env,
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    assert out.returncode == 0, out.stderr
    return out


def test_import_changes_no_jax_config():
    """Every jax.config value is the same before and after `import vaufic_jax` (jax imported
    first here, so the XLA flag's warning is expected and filtered)."""
    code = """
        import warnings
        import jax
        jax.config.update("jax_enable_x64", True)
        before = dict(jax.config.values)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # the XLA flag comes too late
            import vaufic_jax, vaufic_jax.rollout, vaufic_jax.batch, vaufic_jax.tuning
        after = dict(jax.config.values)
        print(sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k)))
    """
    assert _run(code).stdout.strip() == "[]"


def test_import_prints_nothing_about_warp():
    """mujoco.mjx prints two "Failed to import warp" lines when the optional `warp` package
    is missing; through vaufic_jax they stay off the console (stdout and stderr)."""
    code = """
        import sys
        import vaufic_jax
        import vaufic_jax.rollout
        from mujoco import mjx
        print("warp module imported:", "mujoco.mjx.warp" in sys.modules)
        print("hook left:", any("QuietWarp" in type(f).__name__ for f in sys.meta_path))
    """
    out = _run(code)
    assert "warp module imported: True" in out.stdout  # the check is not vacuous
    assert "hook left: False" in out.stdout  # one shot
    lines = (out.stdout + out.stderr).splitlines()
    assert not [s for s in lines if "Failed to import" in s], lines


def test_warp_filter_drops_only_the_missing_warp_lines():
    """Another failure (a Warp that is installed but broken) and other output still show."""
    sink = io.StringIO()
    real = sys.stdout
    sys.stdout = sink
    try:
        with _quiet_imports.filtered_stdout():
            print("Failed to import warp: No module named 'warp'")
            print("Failed to import mujoco_warp: No module named 'warp'")
            print("Failed to import warp: CUDA driver version is insufficient")
            print("Failed to import mujoco_warp: No module named 'mujoco.mjx.third_party'")
            print("partial line", end="")
    finally:
        sys.stdout = real
    assert sink.getvalue() == (
        "Failed to import warp: CUDA driver version is insufficient\n"
        "Failed to import mujoco_warp: No module named 'mujoco.mjx.third_party'\n"
        "partial line"
    )


@pytest.mark.slow
def test_float64_when_the_user_enables_x64():
    """JAX_ENABLE_X64=1, then import vaufic_jax: x64 stays on, and a controller step and a
    0.05 s rollout of the whole loop run in float64 (no scan-carry dtype mismatch)."""
    code = """
        import json
        import vaufic_jax
        import jax
        import jax.numpy as jnp
        import numpy as np
        from vaufic_jax import controller, experiment, rollout, sensing
        from vaufic_jax.policy import paper_policy

        out = {"x64": bool(jax.config.jax_enable_x64)}
        params, policy = controller.make_params(), paper_policy()
        R = jnp.eye(3).at[1:, 1:].multiply(-1.0)  # tool pointing down
        p = jnp.array([0.5, 0.0, 0.3])
        state = controller.init(params, p, R, policy)
        sensed = controller.Sensed(
            t_s=jnp.asarray(0.0), p_0_ee=p, R_0_ee=R, v_0_ee=jnp.zeros(6),
            J_0_ee=jnp.eye(6, 7), Lambda_0=jnp.eye(6), tau_bias=jnp.zeros(7),
            f_ext_ee=jnp.array([0.0, 0.0, 5.0, 0.0, 0.0, 0.0]), n_s_0=R[:, 2],
            l_s=jnp.asarray(0.0), vision_ok=jnp.asarray(True),
        )
        tau, state, info = jax.jit(
            lambda pa, s, se: controller.step(pa, s, se, policy, dt=1e-3)
        )(params, state, sensed)
        leaves = jax.tree.leaves((params, policy, sensing.observer_params(), tau, state, info))
        out["step"] = sorted({str(a.dtype) for a in leaves if jnp.issubdtype(a.dtype, jnp.floating)})

        surface = experiment.family_surfaces()["paper"]
        cm = experiment.model_for(surface)
        scene = experiment.make_scene(cm, surface)
        model = rollout.put_model(cm)
        config = rollout.LoopConfig(duration_s=0.05, vision="oracle")
        traj = jax.jit(
            lambda pa, sc, k: rollout.rollout(pa, sc, policy, k, model=model, config=config)
        )(params, scene, jax.random.PRNGKey(0))
        leaves = jax.tree_util.tree_leaves_with_path(traj)
        out["rollout"] = {jax.tree_util.keystr(p): str(v.dtype) for p, v in leaves}
        out["finite"] = bool(np.all(np.isfinite(traj.q))) and not bool(traj.failed)
        print(json.dumps(out))
    """
    res = json.loads(_run(code, timeout_s=300.0, JAX_ENABLE_X64="1").stdout.splitlines()[-1])
    assert res["x64"] is True
    assert res["step"] == ["float64"]
    floats = {k: v for k, v in res["rollout"].items() if v.startswith("float")}
    assert set(floats.values()) == {"float64"}, floats
    assert len(floats) >= 18 + 15  # every float field of the Trajectory and its ledger
    assert res["finite"]


@pytest.mark.parametrize("x64", ["0", "1"])
def test_default_float_follows_the_users_setting(x64):
    code = """
        import vaufic_jax
        from vaufic_jax import _dtypes, controller
        print(_dtypes.default_float(), controller.make_params().C_m.dtype)
    """
    expect = "float64" if x64 == "1" else "float32"
    assert _run(code, JAX_ENABLE_X64=x64).stdout.split() == [expect, expect]


def test_top_level_names_load_lazily():
    """`import vaufic_jax` leaves jax unimported; each top-level name is the documented
    object, loaded on first use; an unknown name is an AttributeError."""
    code = """
        import sys
        import vaufic_jax
        assert "jax" not in sys.modules and "mujoco" not in sys.modules
        from vaufic_jax import batch, compile_cache, experiment, tuning
        assert vaufic_jax.run_experiment is experiment.run
        assert vaufic_jax.evaluate_batch is batch.evaluate
        assert vaufic_jax.BatchConfig is batch.BatchConfig
        assert vaufic_jax.tune is tuning.tune
        assert vaufic_jax.TunerConfig is tuning.TunerConfig
        assert vaufic_jax.enable_compile_cache is compile_cache.enable_compile_cache
        assert set(vaufic_jax.__all__) <= set(dir(vaufic_jax))
        try:
            vaufic_jax.no_such_name
        except AttributeError as e:
            print("AttributeError", e)
    """
    assert "no_such_name" in _run(code).stdout


def test_enable_compile_cache_sets_jax_cache_dir(tmp_path):
    """One call turns the persistent cache on: the folder given, else
    $JAX_COMPILATION_CACHE_DIR; created if missing and returned."""
    code = f"""
        import jax, vaufic_jax
        here = vaufic_jax.enable_compile_cache({str(tmp_path / "a")!r})
        assert jax.config.jax_compilation_cache_dir == str(here), here
        assert here.is_dir() and here.name == "a"
        from_env = vaufic_jax.enable_compile_cache()
        assert from_env.name == "b" and jax.config.jax_compilation_cache_dir == str(from_env)
        print("ok")
    """
    assert _run(code, JAX_COMPILATION_CACHE_DIR=str(tmp_path / "b")).stdout.strip() == "ok"
