"""`compile_cache.compile_whole`: a compiled program kept whole in the cache folder, loaded
back without tracing, and every way it must fall back to compiling; the batch evaluation's
`ProgramCache`, which keeps its programs whole the same way."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vaufic_jax import compile_cache, controller


def _fn():
    return jax.jit(lambda p, x: (p.replace(C_m=p.C_m * x), jnp.sum(p.K_max_ee) * x))


def _files(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(compile_cache.AOT_PREFIX))


def test_compile_whole_loads_the_same_program_back(tmp_path):
    params = controller.make_params()
    args = (params, jnp.float32(2.0))
    first, how = compile_cache.compile_whole(_fn(), args, ("t", 1), folder=tmp_path)
    assert how == "compiled" and len(_files(tmp_path)) == 1
    again, how = compile_cache.compile_whole(_fn(), args, ("t", 1), folder=tmp_path)
    assert how == "loaded"
    a, b = first(*args), again(*args)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))  # the same executable


def test_compile_whole_compiles_for_another_key_shape_or_options(tmp_path):
    params = controller.make_params()
    args = (params, jnp.float32(2.0))
    compile_cache.compile_whole(_fn(), args, ("t", 1), folder=tmp_path)
    assert compile_cache.compile_whole(_fn(), args, ("t", 2), folder=tmp_path)[1] == "compiled"
    wide = (params, jnp.ones(3, jnp.float32))  # another argument shape
    assert compile_cache.compile_whole(_fn(), wide, ("t", 1), folder=tmp_path)[1] == "compiled"
    opts = {"xla_backend_optimization_level": 0}
    got = compile_cache.compile_whole(_fn(), args, ("t", 1), compiler_options=opts, folder=tmp_path)
    assert got[1] == "compiled" and len(_files(tmp_path)) == 4


def test_compile_whole_keeps_nothing_for_a_key_without_a_stable_form(tmp_path):
    """An object known only by its address would name a file no other process finds."""
    params = controller.make_params()
    compiled, how = compile_cache.compile_whole(
        _fn(), (params, jnp.float32(2.0)), ("t", object()), folder=tmp_path
    )
    assert how == "compiled" and not list(tmp_path.iterdir())
    assert float(compiled(params, jnp.float32(2.0))[1]) > 0


def test_compile_whole_recompiles_over_a_damaged_file(tmp_path):
    params = controller.make_params()
    args = (params, jnp.float32(2.0))
    compile_cache.compile_whole(_fn(), args, ("t", 1), folder=tmp_path)
    (path,) = [tmp_path / n for n in _files(tmp_path)]
    path.write_bytes(path.read_bytes()[:100])  # truncated
    compiled, how = compile_cache.compile_whole(_fn(), args, ("t", 1), folder=tmp_path)
    assert how == "compiled" and float(compiled(*args)[1]) == float(_fn()(*args)[1])
    assert compile_cache.compile_whole(_fn(), args, ("t", 1), folder=tmp_path)[1] == "loaded"


def test_compile_whole_without_a_cache_folder_keeps_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(compile_cache, "_jax_cache_folder", lambda: None)
    params = controller.make_params()
    compiled, how = compile_cache.compile_whole(_fn(), (params, jnp.float32(2.0)), ("t", 1))
    assert how == "compiled" and float(compiled(params, jnp.float32(2.0))[1]) > 0
    assert not list(tmp_path.iterdir())


def test_array_digest_sees_values_shapes_and_dtypes():
    a = {"x": np.zeros(3, np.float32)}
    assert compile_cache.array_digest(a) == compile_cache.array_digest(
        {"x": np.zeros(3, np.float32)}
    )
    assert compile_cache.array_digest(a) != compile_cache.array_digest(
        {"x": np.ones(3, np.float32)}
    )
    assert compile_cache.array_digest(a) != compile_cache.array_digest(
        {"x": np.zeros(4, np.float32)}
    )
    assert compile_cache.array_digest(a) != compile_cache.array_digest(
        {"x": np.zeros(3, np.float64)}
    )


def _batch_like(n):
    """(key, lower) of a program as `batch.running` builds them: sharded over a mesh of the
    devices, lowered from shapes, its key naming the devices and the size."""
    from vaufic_jax.batch import running

    batch, _ = running.shardings(tuple(jax.devices()))
    f = jax.jit(lambda x: jnp.sin(x) * 2.0 + jnp.cos(x) ** 2, in_shardings=batch,
                out_shardings=batch)  # fmt: skip
    key = ("test", tuple(jax.devices()), n)
    return key, lambda: f.lower(jax.ShapeDtypeStruct((n,), jnp.float32))


def test_batch_program_cache_keeps_loads_and_falls_back(tmp_path, monkeypatch):
    """A second `ProgramCache` (as a second process would) loads the program the first one
    compiled, bit for bit; a damaged file, a key without a stable form and keep_whole=False
    each compile (the plain program), and only a stable key writes a file."""
    from vaufic_jax.batch import ProgramCache

    monkeypatch.setattr(compile_cache, "_jax_cache_folder", lambda: str(tmp_path))
    n = 2 * len(jax.devices())
    key, lower = _batch_like(n)
    x = jnp.arange(n, dtype=jnp.float32)
    first = ProgramCache()
    compiled, _ = first.get(key, lower)
    assert first.how[key] == "compiled" and len(_files(tmp_path)) == 1
    assert first.get(key, lower)[1] == 0.0  # in memory
    again = ProgramCache()
    loaded, _ = again.get(key, lower)
    assert again.how[key] == "loaded"
    np.testing.assert_array_equal(np.asarray(compiled(x)), np.asarray(loaded(x)))
    (path,) = [tmp_path / f for f in _files(tmp_path)]
    path.write_bytes(b"not a program")
    damaged = ProgramCache()
    assert damaged.get(key, lower)[0] is not None and damaged.how[key] == "compiled"
    np.testing.assert_array_equal(np.asarray(damaged.get(key, lower)[0](x)), np.asarray(loaded(x)))
    unstable = (*key, object())
    plain = ProgramCache()
    plain.get(unstable, lower)
    off = ProgramCache(keep_whole=False)
    off.get(("off", *key), lower)
    assert plain.how[unstable] == "compiled" and off.how[("off", *key)] == "compiled"
    assert len(_files(tmp_path)) == 1  # neither kept anything


def test_batch_program_keys_are_stable_text_and_name_the_settings():
    """The batch's two keys have a text form that another process builds again (nothing
    shown by its address: a fresh cache and model give the same text), and a static setting
    that changes a program changes its key."""
    from vaufic_jax.batch import BatchConfig, ProgramCache, running

    cfg = BatchConfig(n=4, vision="oracle", duration_s=0.3, devices=1).validate()
    cache = ProgramCache()
    size = cfg.rounded_chunk()
    cache.model()  # outside a trace (a model first built inside it would hold tracers)
    params = cfg.controller_params()
    observer = running.sensing.observer_params(noise_std_nm=cfg.observer_noise_nm)
    args = running._shapes((params, observer, running.checks.limits(cfg.criteria, params)))

    def texts(c, pc):
        prep = running._prepare_program(pc, c, size)[0]
        run = running._run_program(pc, c, size, *running._prepared_envs(pc, c, size), args)[0]
        return running.file_key(prep), running.file_key(run)

    a = texts(cfg, cache)
    assert all(isinstance(t, str) and " at 0x" not in t for t in a)
    assert texts(cfg, ProgramCache()) == a
    for change in ({"contact": "mujoco"}, {"duration_s": 0.4}, {"vision": "none"}):
        b = texts(dataclasses.replace(cfg, **change), cache)
        assert b[1] != a[1], change  # the run program's key
    jitter = dataclasses.replace(cfg.start_jitter, xy_m=0.02)
    assert texts(dataclasses.replace(cfg, start_jitter=jitter), cache)[0] != a[0]

    # The run program's key names the prepared environments by settings, not by their
    # traced shapes: the settings it leaves out must change no shape.
    def shapes(c):
        s = running._prepared_envs(cache, c, size)[1]()
        return jax.tree.structure(s), jax.tree.leaves(s)

    for change in ({"kinds": ("flat", "step")}, {"start_jitter": jitter}):
        other = dataclasses.replace(cfg, **change)
        assert texts(other, cache)[1] == a[1] and shapes(other) == shapes(cfg), change


_PROCESS = """
import sys, vaufic_jax, jax, jax.numpy as jnp
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
from vaufic_jax import compile_cache
# a LAPACK call (eigh): a program loaded whole must find jaxlib's kernels initialized
f = jax.jit(lambda x: jnp.linalg.eigh(jnp.outer(x, x) + jnp.eye(3))[0] + jnp.sin(x))
if sys.argv[3] == "jit":  # into JAX's own cache only: a later process reads it back
    print("jit", float(f(jnp.ones(3))[0]), "- -")
else:
    c, how = compile_cache.compile_whole(f, (jnp.ones(3),), ("k",), folder=sys.argv[2])
    # and a program as the batch evaluation keeps it (in JAX's cache folder), over 2 devices
    from vaufic_jax.batch import ProgramCache, running
    n = 2 * len(jax.devices())
    batch, _ = running.shardings(tuple(jax.devices()))
    g = jax.jit(lambda x: jnp.sin(x) * 2.0 + jnp.cos(x) ** 2, in_shardings=batch,
                out_shardings=batch)
    key = ("test", tuple(jax.devices()), n)
    lower = lambda: g.lower(jax.ShapeDtypeStruct((n,), jnp.float32))
    cache = ProgramCache()
    g = cache.get(key, lower)[0]
    print(how, float(c(jnp.ones(3))[0]), cache.how[key],
          repr(g(jnp.linspace(0.1, 3.0, n, dtype=jnp.float32)).tolist()))
"""


@pytest.mark.slow  # four fresh processes (jax and the package imported in each)
def test_compile_whole_across_processes_keeps_only_fresh_compiles(tmp_path):
    """Over a JAX cache that already holds the program (an executable read back from there
    serializes without its kernels) nothing is kept; over a cold one the program is kept,
    and the next process loads it and runs it, LAPACK call included (without jaxlib's
    LAPACK initialized the loaded program died with SIGSEGV). The same processes keep a
    program as the batch evaluation's `ProgramCache` does (lowered from shapes, sharded
    over 2 devices, in JAX's cache folder): the third compiles it, the fourth loads it and
    gives the same floats."""
    import os
    import pathlib
    import subprocess
    import sys

    root = pathlib.Path(__file__).resolve().parents[2]
    env = dict(os.environ, VAUFIC_CPU_DEVICES="2")

    def run(jax_dir, mode):
        cmd = [sys.executable, "-c", _PROCESS, str(tmp_path / jax_dir), str(tmp_path / "aot"), mode]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env, cwd=root)
        assert p.returncode == 0, p.stderr[-2000:]
        how, value, batch_how, batch_out = p.stdout.split(maxsplit=3)
        assert abs(float(value) - (1.0 + np.sin(1.0))) < 1e-5  # eigenvalues 1, 1, 4
        assert mode == "jit" or len(eval(batch_out)) == 4  # 2 devices x 2: the env taken
        return how, batch_how, batch_out.strip()

    assert run("warm_jax", "jit")[0] == "jit"
    assert run("warm_jax", "whole")[0] == "compiled" and not (tmp_path / "aot").exists()
    how, batch_how, compiled_out = run("cold_jax", "whole")
    assert how == "compiled" and len(list((tmp_path / "aot").iterdir())) == 1
    assert batch_how == "compiled"
    how, batch_how, loaded_out = run("cold_jax", "whole")
    assert how == "loaded" and batch_how == "loaded"  # the ProgramCache's, sharded over 2
    assert loaded_out == compiled_out  # bit for bit (repr of every float)
