"""Frozen dataclasses registered as pytrees: arrays are leaves, `static` fields are not; and
`array_args`, the input convention of the public pure functions."""

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, TypeVar

import jax
import jax.numpy as jnp

T = TypeVar("T")
F = TypeVar("F", bound=Callable[..., Any])


def static_field(**kwargs: Any) -> Any:
    """A dataclass field that is pytree metadata (hashable, part of the jit cache key)."""
    return dataclasses.field(metadata={"static": True}, **kwargs)


def pytree_dataclass(cls: type[T]) -> type[T]:
    """Make `cls` a frozen dataclass and register it; fields marked static are metadata."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    meta = [f.name for f in fields if f.metadata.get("static", False)]
    jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)

    def replace(self: T, **changes: Any) -> T:
        return dataclasses.replace(self, **changes)

    cls.replace = replace
    return cls


def _to_jax(x: Any) -> Any:
    return x if isinstance(x, (jax.Array, bool, str)) else jnp.asarray(x)


def array_args(fn: F) -> F:
    """Decorator of the public pure functions: every array leaf of the arguments (Python
    scalars, numpy arrays, lists of numbers; inside pytrees too) becomes a JAX array before
    `fn` runs, so a call with Python floats or numpy arrays computes what the call with JAX
    arrays computes, in the library's dtype (numpy float64 -> float32 unless x64 is on).
    JAX arrays and tracers pass unchanged, and so do Python bools and strings (static
    switches such as `tanks.impedance_tank(..., guarded=False)` or a reading's name); static
    pytree fields (options) are not leaves."""

    @functools.wraps(fn)
    def wrapped(*args: Any, **kwargs: Any) -> Any:
        args, kwargs = jax.tree.map(_to_jax, (args, kwargs))
        return fn(*args, **kwargs)

    return wrapped  # type: ignore[return-value]
