"""Keep mujoco-mjx's "warp is not installed" lines off the user's console.

`mujoco.mjx` imports its optional Warp backend (`mujoco.mjx.warp`) eagerly, and that module
`print`s to stdout when the `warp` package is missing::

    Failed to import warp: No module named 'warp'
    Failed to import mujoco_warp: No module named 'warp'

vaufic_jax does not use the Warp backend (its MJX calls use the JAX implementation), so for
it a missing `warp` is not news. While `mujoco.mjx.warp` executes, its stdout goes through a
line filter that drops exactly those two lines, and only when the cause is that `warp` is not
installed (`No module named 'warp'`); any other output, including a Warp that is installed
but fails to import, still reaches the console. The filter is a one-shot import hook
(`sys.meta_path`): it costs nothing until mjx is imported, removes itself then, and does
nothing if mjx was imported before vaufic_jax.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import importlib.machinery
import io
import re
import sys
from collections.abc import Iterator

WARP_MODULE = "mujoco.mjx.warp"
# The lines mujoco/mjx/warp/__init__.py prints when `import warp` raises ModuleNotFoundError.
DROPPED = re.compile(r"^Failed to import (warp|mujoco_warp): No module named 'warp'$")


class _LineFilter(io.TextIOBase):
    """A text stream that forwards whole lines to `target`, except those matching `DROPPED`."""

    def __init__(self, target):
        self._target = target
        self._partial = ""

    def write(self, s: str) -> int:
        self._partial += s
        *lines, self._partial = self._partial.split("\n")
        for line in lines:
            if not DROPPED.match(line):
                self._target.write(line + "\n")
        return len(s)

    def flush(self) -> None:
        if self._partial:
            self._target.write(self._partial)
            self._partial = ""
        self._target.flush()


@contextlib.contextmanager
def filtered_stdout() -> Iterator[None]:
    """Route `sys.stdout` through `_LineFilter` for the duration of the block."""
    real = sys.stdout
    filt = _LineFilter(real)
    sys.stdout = filt
    try:
        yield
    finally:
        sys.stdout = real
        filt.flush()


class _QuietWarpFinder(importlib.abc.MetaPathFinder):
    """Finds `mujoco.mjx.warp` with the other finders and runs its module code filtered."""

    def find_spec(self, fullname, path, target=None):
        if fullname != WARP_MODULE:
            return None
        uninstall()  # one shot; and the lookup below must not find this finder again
        spec = importlib.machinery.PathFinder.find_spec(fullname, path, target)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        exec_module = spec.loader.exec_module

        def quiet_exec_module(module):
            with filtered_stdout():
                exec_module(module)

        spec.loader.exec_module = quiet_exec_module
        return spec


_FINDER = _QuietWarpFinder()


def install() -> bool:
    """Install the one-shot hook; False (and nothing installed) if mjx's warp module was
    already imported."""
    if WARP_MODULE in sys.modules:
        return False
    if _FINDER not in sys.meta_path:
        sys.meta_path.insert(0, _FINDER)
    return True


def uninstall() -> None:
    with contextlib.suppress(ValueError):
        sys.meta_path.remove(_FINDER)
