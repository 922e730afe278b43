"""Batch gradients of the training loss: per-environment value_and_grad and how they combine.

- Full horizon by default rather than truncated backpropagation (`TunerConfig.truncate_s`),
  because the gains act through slow state: cutting the whole carry every 0.5 s zeroes
  d/dC_m and d/dalpha (they act through rho_align), and 3 s windows do not align the
  gradient better with the loss's slope (below). Measured cost (`benchmark_tuner.py
  --cost-only --measure-cost`, 2-core CPU, 2026-12-13): one value_and_grad of the full
  20 s on 8 curvatures 289 s vs 42 s forward (6.9x), 1.42 GB RSS high-water (compile
  included).
- Batch: each environment's gradient is taken separately inside `lax.map` (a scan over the
  environments) and averaged, so memory is one environment's tape and not the batch's.
- Chaotic gradients: through seconds of sliding contact the per-environment gradient
  norms span 1-300 on most curvatures and 1e4-4e11 on some (often a saddle): the contact
  dynamics are chaotic, and the local gradient is dominated by components (the z and
  rotational stiffness) along which the loss hardly changes over a 10 % step. So the batch
  gradient is the mean of the environments' unit gradients (`aggregate="direction"`): each
  curvature votes with a direction, none sets the step alone, and adam, which drops the
  scale anyway, follows the vote. Measured (`benchmark_tuner.py --gradient-quality 0,3`,
  4 curvatures x 12 s at Table I): the cosine between the batch gradient and the loss's
  slope over +-10 % steps is 0.42 with this vote, 0.32 with the plain mean and 0.02 with
  the median-clipped mean; truncating backprop to 3 s windows gives 0.32, 0.31 and 0.04,
  so the full horizon is the default.
- Float32: the tuner's float32 gradient agrees with the float64 gradient to ~0.2 %, and the
  float64 gradient with float64 central differences to ~1e-6 (0.2 s in contact; tests).
  The float32 loss itself is rough: it jumps by ~0.5 % between parameters 3e-3 apart in
  log space (rounding amplified by the contact dynamics), so float32 finite differences,
  and any gradient-free method, see noise that the gradient does not.
- Failures: an environment that fails (NaN / blow-up, `Trajectory.failed`) or whose gradient
  is not finite is left out of the batch mean of that step (counted in the step's report).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax

from vaufic_jax.tuning.params import TuningError


def _batch_mean(values: jax.Array, ok: jax.Array) -> jax.Array:
    w = ok.astype(values.dtype).reshape(ok.shape + (1,) * (values.ndim - 1))
    return jnp.sum(w * values, axis=0) / jnp.maximum(jnp.sum(ok), 1)


def _bcast(ok: jax.Array, g: jax.Array) -> jax.Array:
    return ok.reshape(ok.shape + (1,) * (g.ndim - 1))


AGGREGATES = ("direction", "clip", "mean")


def combine(
    grads: dict[str, jax.Array],
    norms: jax.Array,
    ok: jax.Array,
    aggregate: str = "direction",
    clip_factor: float | None = 3.0,
) -> tuple[dict[str, jax.Array], jax.Array]:
    """(batch gradient, per-environment scale (n,)) from per-environment gradients (leading
    axis n), their norms (n,) and which environments count (n,) bool. `aggregate`:
      "direction": the mean of the unit gradients, each environment votes with a direction
        and its norm is dropped (adam discards the overall scale anyway);
      "clip": each gradient clipped to `clip_factor` times the batch's median norm (None:
        no clipping), then the mean;
      "mean": the plain mean.
    Environments with ok False get scale 0 and are left out of the mean."""
    if aggregate not in AGGREGATES:
        raise TuningError(f"aggregate must be one of {AGGREGATES}, got {aggregate!r}")
    if aggregate == "direction":
        scale = 1.0 / jnp.maximum(norms, 1e-30)
    elif aggregate == "mean" or clip_factor is None:
        scale = jnp.ones_like(norms)
    else:
        median = jnp.nanmedian(jnp.where(ok, norms, jnp.nan))
        scale = jnp.minimum(1.0, clip_factor * median / jnp.maximum(norms, 1e-30))
    scale = jnp.where(ok, scale, 0.0)
    clean = jax.tree.map(lambda g: jnp.where(_bcast(ok, g), _bcast(scale, g) * g, 0.0), grads)
    return jax.tree.map(lambda g: _batch_mean(g, ok), clean), scale


def make_env_value_and_grad(loss_fn: Callable) -> Callable:
    """Jitted f(theta, scenes, keys) -> (values (n,), terms {name: (n,)}, grads (n, ...),
    norms (n,), ok (n,) bool): each environment's value_and_grad inside `lax.map` (one tape
    at a time); ok is False where the environment failed or a value or gradient is not
    finite."""
    vg = jax.value_and_grad(loss_fn, has_aux=True)

    def one(theta, sk):
        (val, (terms, failed)), g = vg(theta, *sk)
        norm = optax.tree.norm(g)
        return val, terms, g, norm, jnp.isfinite(val) & jnp.isfinite(norm) & ~failed

    @jax.jit
    def f(theta, scenes, keys):
        return jax.lax.map(lambda sk: one(theta, sk), (scenes, keys))

    return f


def make_value_and_grad(
    loss_fn: Callable, clip_factor: float | None = 3.0, aggregate: str = "clip"
) -> Callable:
    """Jitted f(theta, scenes, keys) -> (mean loss, grad, info) over a batch (leading axis).

    Each environment's value_and_grad (`make_env_value_and_grad`), combined by `combine`
    (`aggregate`, `clip_factor`); failed or non-finite environments are left out. On some
    curvatures the gradient through seconds of contact explodes (measured: norms 1e4-4e11
    on one of 4 training curvatures, 1-300 on the others), and one such environment would
    otherwise set the whole step's direction.
    info: {"loss", "grad_norm", "clip_scale": (n,), "terms": {name: (n,)}, "ok": (n,) bool}.
    """
    if aggregate not in AGGREGATES:
        raise TuningError(f"aggregate must be one of {AGGREGATES}, got {aggregate!r}")
    per_env = make_env_value_and_grad(loss_fn)

    @jax.jit
    def f(theta, scenes, keys):
        vals, terms, grads, norms, ok = per_env(theta, scenes, keys)
        grad, scale = combine(grads, norms, ok, aggregate, clip_factor)
        loss = _batch_mean(jnp.where(ok, vals, 0.0), ok)
        info = {"loss": vals, "grad_norm": norms, "clip_scale": scale, "terms": terms, "ok": ok}
        return loss, grad, info

    return f


def make_value(loss_fn: Callable) -> Callable:
    """Jitted f(theta, scenes, keys) -> (mean loss, info): the forward pass only."""

    @jax.jit
    def f(theta, scenes, keys):
        vals, (terms, failed) = jax.lax.map(lambda sk: loss_fn(theta, *sk), (scenes, keys))
        ok = ~failed & jnp.isfinite(vals)
        loss = _batch_mean(jnp.where(ok, vals, 0.0), ok)
        return loss, {"loss": vals, "terms": terms, "ok": ok}

    return f
