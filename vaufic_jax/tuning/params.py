"""The tuner's parameter space: log-space gains inside physical bounds, load and save.

    theta (name -> log(value))  --to_params-->  ControllerParams (Table I elsewhere)

`K_max_ee` (6,), `C_m`, `alpha`, `xi`, `gamma` (`DEFAULT_NAMES`) and `K_p`, `K_i` (6,),
`delta_c` (`FORCE_NAMES`); the tuner takes both by default (`TunerConfig.names`).
`damping_ratio` (6,) (`DAMPING_NAMES`: opt-in, `optimize_gains.py --tune-damping`) is
Table I's damping coefficient; its tangential (x, y) entries damp the pad's sliding chatter
under MuJoCo's height-field contact (docs/contact.md, "Sliding chatter"). All are positive,
so every tuner works on theta = log(value), clipped in log space to `BOUNDS` (physical
ranges: translational stiffness 50-5000 N/m, z 1-500 N/m, rotational 10-1000 N m/rad,
damping ratios 0.1-10, ...). Outside a bound the clip's gradient is 0, so the gradient tuner
projects theta back onto its box after every update, and CMA-ES samples in the unbounded
log space and is scored at the projected point (the same `to_params`). `to_params` writes
exp(theta) into a validated `make_params()` base with `.replace` inside jit. Inactive
entries (the force PI's x, y, rotational axes are off by `force_axes_ee`) get an exactly
zero gradient and stay at Table I.

Degenerate gradients: the monitor's gains (`C_m` above all, which sets where h = 1 - C / C_m
turns negative) act on the motion error mostly through the start's re-alignment, while
rho_align sits near 0 and the desired translation is reset to the actual one every step;
there the motion term's dL/dC_m says when that reset ends, not how well the tool tracks
(`tuning.loss`, the `motion` term; `metrics`, "Degenerate windows").

A gain schedule (`TunerConfig.schedule`, `controller.schedule`, issue 28) adds one entry,
theta["schedule"]: the schedule's weights as one vector, unbounded (the schedule's own
tanh keeps every scheduled gain inside `BOUNDS`), not projected. `to_params` writes it
into `base.schedule` (so `base` must carry the schedule's structure: `make_schedule`), and
`params_json` / `params_from_values` save and rebuild it with the fixed gains.
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vaufic_jax import controller
from vaufic_jax.controller import ControllerParams
from vaufic_jax.controller import schedule as schedule_mod
from vaufic_jax.errors import Error


class TuningError(Error, ValueError):
    """Bad tuner input: unknown parameter names, bounds, loss weights or a stale checkpoint."""


# Physical bounds (lo, hi) of the tunable parameters; the tuners see log(value).
BOUNDS: dict[str, tuple[Any, Any]] = {
    # translation x, y in N/m; z (the pushing axis, Table I: 10) in N/m; rotation in N m/rad
    "K_max_ee": ([50.0, 50.0, 1.0, 10.0, 10.0, 10.0], [5000.0, 5000.0, 500.0, 1e3, 1e3, 1e3]),
    "C_m": (0.1, 10.0),  # alignment margin [-]
    "alpha": (1e-3, 100.0),  # tactile signal strength [1/(N m)]
    "xi": (1e-3, 100.0),  # vision angle signal strength [1/rad]
    "gamma": (1e-3, 100.0),  # curvature signal strength [-]
    "K_p": (1e-2, 10.0),  # force P gain [-]
    "K_i": (1e-2, 10.0),  # force I gain [1/s]
    "delta_c": (5e-3, 0.2),  # contact-loss margin [m]
    "damping_ratio": (0.1, 10.0),  # Table I's "damping coefficient" per axis [-]
}
DEFAULT_NAMES = ("K_max_ee", "C_m", "alpha", "xi", "gamma")
FORCE_NAMES = ("K_p", "K_i", "delta_c")
DAMPING_NAMES = ("damping_ratio",)

Theta = dict[str, jax.Array]  # name -> log(value), shape () or (6,); SCHEDULE: weights
SCHEDULE = "schedule"  # theta's key of a schedule's weights, and the JSON key of a schedule


def _box(output: str) -> tuple[float, float]:
    """(log lo, log hi) of a schedule output: its parameter's `BOUNDS` at its entry."""
    field, idx = schedule_mod.OUTPUTS[output]
    i = idx[0] if idx is not None else 2  # K_p, K_i: one factor, the z (force) axis's box
    lo, hi = (float(np.broadcast_to(np.asarray(b, float), (6,))[i]) for b in BOUNDS[field])
    return float(np.log(lo)), float(np.log(hi))


def make_schedule(kind: str, names: Sequence[str], hidden: int = 16) -> schedule_mod.Schedule:
    """A zero-residual schedule of `kind` over the tuned groups `names`
    (`schedule.outputs_for`), its box the tuner's `BOUNDS`."""
    outputs = schedule_mod.outputs_for(tuple(names))
    if not outputs:
        raise TuningError(f"no schedulable gains among {list(names)}")
    lo, hi = zip(*(_box(o) for o in outputs), strict=True)
    try:
        return schedule_mod.make_schedule(kind, outputs, lo, hi, hidden=hidden)
    except schedule_mod.ScheduleError as e:
        raise TuningError(str(e)) from e


def check_names(names: Sequence[str]) -> tuple[str, ...]:
    names = tuple(names)
    bad = [n for n in names if n not in BOUNDS]
    if bad or not names or len(set(names)) != len(names):
        raise TuningError(f"tunable names must be distinct, from {sorted(BOUNDS)}; got {names}")
    return names


def log_bounds(names: Sequence[str]) -> tuple[Theta, Theta]:
    """(log lo, log hi) per name, float32."""
    lo = {n: jnp.log(jnp.asarray(BOUNDS[n][0], jnp.float32)) for n in names}
    hi = {n: jnp.log(jnp.asarray(BOUNDS[n][1], jnp.float32)) for n in names}
    return lo, hi


def project(theta: Theta) -> Theta:
    """theta clipped onto its log-space box (jittable); a schedule's weights unchanged."""
    lo, hi = log_bounds(tuple(n for n in theta if n != SCHEDULE))
    return {n: v if n == SCHEDULE else jnp.clip(v, lo[n], hi[n]) for n, v in theta.items()}


def from_params(params: ControllerParams, names: Sequence[str] = DEFAULT_NAMES) -> Theta:
    """theta = log of `params`' values of `names`; raises TuningError outside BOUNDS."""
    names = check_names(names)
    theta = {}
    for n in names:
        v = np.asarray(getattr(params, n), np.float32)
        lo, hi = (np.broadcast_to(np.asarray(b, np.float32), v.shape) for b in BOUNDS[n])
        if np.any(v < lo * (1 - 1e-6)) or np.any(v > hi * (1 + 1e-6)):
            raise TuningError(f"{n}={v} is outside the tuner's bounds [{lo}, {hi}]")
        theta[n] = jnp.log(jnp.asarray(v))
    return theta


def to_params(theta: Theta, base: ControllerParams) -> ControllerParams:
    """The physical parameters: exp of theta clipped to BOUNDS, written into `base` (a
    validated `make_params()`), so every theta gives a physical controller. Jittable.
    theta[SCHEDULE]: the weights of `base.schedule` (module doc)."""
    theta = project(theta)
    out = base.replace(**{n: jnp.exp(v) for n, v in theta.items() if n != SCHEDULE})
    if SCHEDULE in theta:
        if base.schedule is None:
            raise TuningError("theta has schedule weights but base has no schedule")
        out = out.replace(schedule=base.schedule.replace(weights=theta[SCHEDULE]))
    return out


def params_json(params: ControllerParams, names: Sequence[str]) -> dict[str, Any]:
    """The values of `names`, and the schedule (`schedule.to_json`) where params has one."""
    out = {n: np.asarray(getattr(params, n)).tolist() for n in names}
    if params.schedule is not None:
        out[SCHEDULE] = schedule_mod.to_json(params.schedule)
    return out


def params_from_values(values: dict[str, Any]) -> ControllerParams:
    """Table I with `values` ({name: value}, `params_json`'s form: a schedule included),
    validated by `make_params`."""
    values = dict(values)
    sched = values.pop(SCHEDULE, None)
    params = controller.make_params(**values)
    if sched is not None:
        try:
            params = params.replace(schedule=schedule_mod.from_json(sched))
        except (schedule_mod.ScheduleError, KeyError, TypeError) as e:
            raise TuningError(f"cannot rebuild the schedule: {type(e).__name__}: {e}") from e
    return params


def _read_gains(path: str | pathlib.Path) -> tuple[dict[str, Any], tuple[str, ...] | None]:
    """(values, the names the run tuned: None where the file does not say) of a gains file."""
    path = pathlib.Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise TuningError(f"{path}: cannot read gains ({type(e).__name__}: {e})") from e
    values = doc.get("tuned", doc.get("params")) if isinstance(doc, dict) else None
    if not isinstance(values, dict):
        raise TuningError(
            f"{path} has neither 'tuned' (a tuning summary.json) nor 'params' (a checkpoint's "
            "params.json)"
        )
    names = (doc.get("config") or {}).get("names") if isinstance(doc, dict) else None
    return values, tuple(names) if isinstance(names, list) else None


def load_values(path: str | pathlib.Path) -> dict[str, Any]:
    """The tuned values {name: value} of a run, as its file gives them: its `summary.json`
    ("tuned") or a checkpoint's `params.json` ("params")."""
    return _read_gains(path)[0]


def load_params(path: str | pathlib.Path, fill: Sequence[str] = ()) -> ControllerParams:
    """Table I with the tuned values of a run (`load_values`), validated by `make_params`.

    The file must give every gain its run tuned (its config's `names`; a file without a
    config: `DEFAULT_NAMES + FORCE_NAMES`), or TuningError names the missing ones. fill:
    names to take at Table I's value where the file lacks them ("all": every one)."""
    values, names = _read_gains(path)
    required = names if names is not None else DEFAULT_NAMES + FORCE_NAMES
    missing = [n for n in required if n not in values]
    allowed = set(missing) if "all" in fill else set(fill)
    unknown_fill = set(fill) - set(BOUNDS) - {"all"}
    if unknown_fill:
        raise TuningError(f"cannot fill {sorted(unknown_fill)}: not tunable ({sorted(BOUNDS)})")
    if set(missing) - allowed:
        raise TuningError(
            f"{path} gives no value for {', '.join(n for n in missing if n not in allowed)}"
            f" (required: {', '.join(required)}); add them, or take Table I's value for them "
            "(--table1-for NAME,... or load_params(path, fill=...))"
        )
    try:
        return params_from_values(values)
    except controller.InvalidParameterError as e:
        raise controller.InvalidParameterError(f"{path}: {e}") from e


def flatten_theta(theta: Theta) -> tuple[np.ndarray, Callable[[np.ndarray], Theta]]:
    """(flat float64 vector, unflatten) of theta, its names in sorted order: JAX's own order
    for a dict, so a theta built in any order (`from_params`: DEFAULT_NAMES' order) and a
    gradient or a theta that went through jit or `jax.tree.map` (keys sorted) flatten alike.
    (Kept in insertion order, the two did not line up: the committed gradient-quality
    cosines before docs/gradients.md compared a gradient with a permuted slope.)"""
    names = sorted(theta)
    shapes = [np.shape(theta[n]) for n in names]
    sizes = [int(np.prod(s)) for s in shapes]
    flat = np.concatenate([np.asarray(theta[n], float).ravel() for n in names])

    def unflatten(v: np.ndarray) -> Theta:
        out, i = {}, 0
        for n, s, k in zip(names, shapes, sizes, strict=True):
            out[n] = jnp.asarray(np.reshape(v[i : i + k], s), jnp.float32)
            i += k
        return out

    return flat, unflatten
