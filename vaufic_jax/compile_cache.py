"""JAX's persistent compilation cache, on in one call.

    import vaufic_jax
    vaufic_jax.enable_compile_cache()   # before the first jit

A loop's first compile costs tens of seconds on a 2-core CPU; with the cache a later process
that compiles the same program (same shapes, static settings and jax version) reads it back
in a few seconds. The cache is keyed by the program, not by the values of traced arguments:
pass gains and scenes as arguments of the jitted function, not as closed-over constants, or
each new value is a new program (docs/api.md).
"""

import os
import pathlib

ENV_VAR = "JAX_COMPILATION_CACHE_DIR"
DEFAULT_DIR = pathlib.Path("~/.cache/vaufic_jax/jax")


def cache_dir(path: str | os.PathLike | None = None) -> pathlib.Path:
    """The folder `enable_compile_cache(path)` uses: `path`, else $JAX_COMPILATION_CACHE_DIR,
    else ~/.cache/vaufic_jax/jax."""
    chosen = path if path is not None else os.environ.get(ENV_VAR) or DEFAULT_DIR
    return pathlib.Path(chosen).expanduser().resolve()


def enable_compile_cache(path: str | os.PathLike | None = None) -> pathlib.Path:
    """Turn on JAX's persistent compilation cache in `cache_dir(path)` (created if missing)
    and return that folder. Safe to call again (the last folder wins); programs compiled
    before the call are not written to it."""
    import jax

    folder = cache_dir(path)
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    return folder
