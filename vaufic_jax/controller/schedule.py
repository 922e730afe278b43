"""A gain schedule: the controller's gains as functions of what it senses (issue 28).

    gains(t) = fixed gains * exp(r(t))          r: a residual in log space, one per output
    r[k+1]   = r[k] + dt / tau_s (bounded(net(phi[k])) - r[k])        (rate limit)

The step applies it (`controller.step`): at step k the gains are the fixed ones (the
`ControllerParams` fields) times exp(r[k]); at the end of the step the features phi[k] of
that step's signals give the target residual, which r follows through a first-order
low-pass of time constant `tau_s`. The gains of a step therefore depend only on signals
of earlier steps (no algebraic loop: the monitor's C and h, computed with the scheduled
gains, are inputs of the next step's gains), and a gain changes at most at
|dr/dt| <= 2 r_max / tau_s in log space (the rate limit that keeps 1/2 x~^T dK/dt x~ small:
docs/tuning.md, "A gain schedule").

Zero residual = the fixed gains: with zero weights `net` is exactly 0, `bounded(0)` is
exactly 0, r stays 0 and the gains are g * exp(0) = g, bit for bit. `params.schedule =
None` (the default, Table I) runs no schedule code at all.

Features phi (10,), each from a signal a real Panda with its flange camera has (no
simulator ground truth), over a fixed scale so that each is O(1):
    0  l_s / 0.05                       vision's local curvature (0 while no normal is held)
    1  theta / 0.3 rad                  angle between the seen normal and the tool z
    2  tanh(C)                          the alignment monitor's C (this step's)
    3  tanh(h)                          h = 1 - C / C_m (can be very negative)
    4  rho_align                        in [0, 1]
    5  rho_frc                          in [0, 1]
    6  sigmoid((f_ext,z - 2 N) / 1 N)   contact: the observer's normal force f_ext_ee z
    7  tanh((f_d,z - f_ext,z) / 15 N)   force error of the normal axis
    8  exp(-(t - t_c) / 0.5 s) or 0     time since the first contact t_c (f_ext,z > 2 N
                                        once); 0 before it: the impact phase reads ~1
    9  tanh(|v_t| / 0.1 m/s)            tool speed (translation)
Choices not in the issue: the scales (the paper's 15 N push, the 2 rad/s x 40 mm circle's
~0.1 m/s, the observed l_s range of the families' surfaces), the 2 N contact threshold
(above the observer's noise, below the 15 N push).

Outputs (`OUTPUTS`): per-axis translational K_max (x, y, z), C_m, alpha, xi, gamma, K_p and
K_i (one factor on all six entries: only the force axes act), delta_c and, optionally, the
translational damping ratios. The rotational K_max is NOT scheduled: it is the law's
constant stiffness K_const, which no tank guards (a varying K_const would inject
1/2 x~^T dK_const/dt x~ unmetered); the translational K_max only enters through the
impedance tank's port (`controller.tanks`), which pays the port's whole power.

Bounded: output j's residual lies in [lo_j, hi_j] = [max(-r_max, log lo - log g_j),
min(r_max, log hi - log g_j)] (lo, hi the tuner's box `tuning.BOUNDS`, passed in as
`log_lo`, `log_hi`; g_j the fixed gain), through a shifted tanh that maps 0 to exactly 0:
    bounded(u) = s (tanh(u + u0) - tanh(u0)),  s = (hi - lo) / 2,  tanh(u0) = -(hi + lo) / (hi - lo)
(tanh(u0) clipped to +-0.999 where the fixed gain sits on its box edge, then the result
clipped to [lo, hi]). A clip alone would have zero gradient outside the box.

Maps (`KINDS`), in plain JAX (a few hundred parameters need no library):
    linear   u = W phi, W (n_out, 10) zero-initialised                    (10 n_out params)
    mlp      u = W2 tanh(W1 phi + b1), hidden units `hidden`; W1, b1 from a fixed seed
             (std 1 / sqrt(10)), W2 zero-initialised, so the start is the fixed gains and
             the first gradient is in W2 only
No output bias: a constant offset is what the fixed gains already tune.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from vaufic_jax._pytree import pytree_dataclass, static_field
from vaufic_jax.errors import Error

KINDS = ("linear", "mlp")
N_FEATURES = 10
FEATURES = (
    "l_s", "theta", "C", "h", "rho_align", "rho_frc", "contact", "force_error",
    "since_contact", "speed",
)  # fmt: skip
# output name -> (ControllerParams field, entries it scales: None = every entry)
OUTPUTS: dict[str, tuple[str, tuple[int, ...] | None]] = {
    "K_max_x": ("K_max_ee", (0,)),
    "K_max_y": ("K_max_ee", (1,)),
    "K_max_z": ("K_max_ee", (2,)),
    "C_m": ("C_m", None),
    "alpha": ("alpha", None),
    "xi": ("xi", None),
    "gamma": ("gamma", None),
    "K_p": ("K_p", None),
    "K_i": ("K_i", None),
    "delta_c": ("delta_c", None),
    "damping_x": ("damping_ratio", (0,)),
    "damping_y": ("damping_ratio", (1,)),
    "damping_z": ("damping_ratio", (2,)),
}
# the outputs a tuned parameter group schedules (`outputs_for`)
GROUP_OUTPUTS = {
    "K_max_ee": ("K_max_x", "K_max_y", "K_max_z"),
    "damping_ratio": ("damping_x", "damping_y", "damping_z"),
}
CONTACT_N = 2.0  # contact feature threshold on f_ext_ee z [N]
CONTACT_WIDTH_N = 1.0
IMPACT_S = 0.5  # decay of the time-since-contact feature [s]
_T0_MAX = 0.999  # |tanh(u0)| cap where a fixed gain sits on its box edge
_INIT_SEED = 0


class ScheduleError(Error, ValueError):
    """A schedule built with unknown outputs, kind or sizes."""


@pytree_dataclass
class Schedule:
    """A gain schedule's parameters (module doc). weights: (n_weights,) the map's parameters
    as one vector (the tuner's theta["schedule"]); the rest is static."""

    weights: jnp.ndarray  # (n_weights,)
    kind: str = static_field(default="linear")
    outputs: tuple[str, ...] = static_field(default=())
    hidden: int = static_field(default=16)
    tau_s: float = static_field(default=0.02)  # rate-limit low-pass time constant [s]
    r_max: float = static_field(default=math.log(3.0))  # |residual| cap [log units]
    log_lo: tuple[float, ...] = static_field(default=())  # box per output (log value)
    log_hi: tuple[float, ...] = static_field(default=())


@pytree_dataclass
class ScheduleState:
    r: jnp.ndarray  # (n_out,) the applied residual [log units]
    t_contact_s: jnp.ndarray  # () time of the first contact; -1 before it [s]


def outputs_for(names: tuple[str, ...]) -> tuple[str, ...]:
    """The schedule's outputs for the tuned parameter groups `names` (module doc: the
    rotational K_max is never scheduled)."""
    out = []
    for n in names:
        out.extend(GROUP_OUTPUTS.get(n, (n,) if n in OUTPUTS else ()))
    return tuple(out)


def n_weights(kind: str, n_out: int, hidden: int) -> int:
    if kind == "linear":
        return n_out * N_FEATURES
    if kind == "mlp":
        return hidden * N_FEATURES + hidden + n_out * hidden
    raise ScheduleError(f"schedule kind must be one of {KINDS}, got {kind!r}")


def init_weights(kind: str, n_out: int, hidden: int = 16) -> np.ndarray:
    """The start: zero output layer (the fixed gains); the MLP's hidden layer from a fixed
    seed (module doc)."""
    w = np.zeros(n_weights(kind, n_out, hidden), np.float32)
    if kind == "mlp":
        rng = np.random.default_rng(_INIT_SEED)
        k = hidden * N_FEATURES + hidden
        w[:k] = rng.normal(size=k) / math.sqrt(N_FEATURES)
    return w


def make_schedule(
    kind: str,
    outputs: tuple[str, ...],
    log_lo: tuple[float, ...],
    log_hi: tuple[float, ...],
    *,
    hidden: int = 16,
    tau_s: float = 0.02,
    r_max: float = math.log(3.0),
    weights: np.ndarray | None = None,
) -> Schedule:
    """A validated schedule (weights None: `init_weights`, the fixed gains)."""
    outputs = tuple(outputs)
    bad = [o for o in outputs if o not in OUTPUTS]
    if bad or not outputs or len(set(outputs)) != len(outputs):
        raise ScheduleError(f"schedule outputs must be distinct, from {list(OUTPUTS)}; got {bad}")
    if len(log_lo) != len(outputs) or len(log_hi) != len(outputs):
        raise ScheduleError("log_lo and log_hi need one bound per output")
    if not (tau_s > 0 and r_max > 0 and hidden >= 1):
        raise ScheduleError("tau_s and r_max must be > 0, hidden >= 1")
    size = n_weights(kind, len(outputs), hidden)
    w = init_weights(kind, len(outputs), hidden) if weights is None else np.asarray(weights)
    if w.shape != (size,):
        raise ScheduleError(f"a {kind} schedule of {len(outputs)} outputs has {size} weights")
    return Schedule(
        weights=jnp.asarray(w, jnp.float32), kind=kind, outputs=outputs, hidden=int(hidden),
        tau_s=float(tau_s), r_max=float(r_max),
        log_lo=tuple(float(x) for x in log_lo), log_hi=tuple(float(x) for x in log_hi),
    )  # fmt: skip


def to_json(s: Schedule) -> dict:
    """Everything that rebuilds the schedule (`from_json`)."""
    return {
        "kind": s.kind, "outputs": list(s.outputs), "hidden": s.hidden, "tau_s": s.tau_s,
        "r_max": s.r_max, "log_lo": list(s.log_lo), "log_hi": list(s.log_hi),
        "weights": np.asarray(s.weights).tolist(),
    }  # fmt: skip


def from_json(d: dict) -> Schedule:
    d = dict(d)
    return make_schedule(
        d["kind"], tuple(d["outputs"]), tuple(d["log_lo"]), tuple(d["log_hi"]),
        hidden=d["hidden"], tau_s=d["tau_s"], r_max=d["r_max"], weights=np.asarray(d["weights"]),
    )  # fmt: skip


def init_state(s: Schedule, dtype) -> ScheduleState:
    return ScheduleState(r=jnp.zeros(len(s.outputs), dtype), t_contact_s=jnp.asarray(-1.0, dtype))


def _fixed(params, name: str) -> jnp.ndarray:
    """The fixed value of output `name` (a scalar: the first entry it scales)."""
    field, idx = OUTPUTS[name]
    v = getattr(params, field)
    return v[idx[0]] if idx is not None else (v if v.ndim == 0 else v[2])


def apply(s: Schedule, params, r: jnp.ndarray):
    """`params` with each output's gain scaled by exp(r_j) (r = 0: params, bit for bit)."""
    f = jnp.exp(r)
    changes: dict[str, jnp.ndarray] = {}
    for j, name in enumerate(s.outputs):
        field, idx = OUTPUTS[name]
        v = changes.get(field, getattr(params, field))
        if idx is None:
            v = v * f[j]
        else:  # f_j on the entries idx, exactly 1 elsewhere (a scatter has no mul gradient)
            mask = np.zeros(v.shape, bool)
            mask[list(idx)] = True
            v = v * jnp.where(mask, f[j], jnp.ones_like(f[j]))
        changes[field] = v
    return params.replace(**changes)


def _net(s: Schedule, phi: jnp.ndarray) -> jnp.ndarray:
    n_out, w = len(s.outputs), s.weights.astype(phi.dtype)
    if s.kind == "linear":
        return w.reshape(n_out, N_FEATURES) @ phi
    H = s.hidden
    k1 = H * N_FEATURES
    W1 = w[:k1].reshape(H, N_FEATURES)
    b1 = w[k1 : k1 + H]
    W2 = w[k1 + H :].reshape(n_out, H)
    return W2 @ jnp.tanh(W1 @ phi + b1)


def bounded(s: Schedule, params, u: jnp.ndarray) -> jnp.ndarray:
    """The residual (n_out,) in [lo_j, hi_j] for the map's output u (module doc); 0 at u = 0."""
    g = jnp.stack([_fixed(params, n) for n in s.outputs]).astype(u.dtype)
    log_g = jnp.log(g)
    lo = jnp.maximum(-s.r_max, jnp.asarray(s.log_lo, u.dtype) - log_g)
    hi = jnp.minimum(s.r_max, jnp.asarray(s.log_hi, u.dtype) - log_g)
    lo, hi = jnp.minimum(lo, 0.0), jnp.maximum(hi, 0.0)
    half = 0.5 * (hi - lo)
    t0 = jnp.clip(-(hi + lo) / jnp.maximum(hi - lo, 1e-12), -_T0_MAX, _T0_MAX)
    u0 = jnp.arctanh(t0)
    return jnp.clip(half * (jnp.tanh(u + u0) - jnp.tanh(u0)), lo, hi)


def features(
    *, l_s, theta, C, h, rho_align, rho_frc, f_ext_z, f_d_z, t_s, t_contact_s, v_t
) -> jnp.ndarray:
    """phi (10,), module doc (t_contact_s < 0: no contact yet)."""
    contacted = t_contact_s >= 0.0
    since = jnp.where(contacted, jnp.exp(-jnp.maximum(t_s - t_contact_s, 0.0) / IMPACT_S), 0.0)
    return jnp.stack(
        [
            l_s / 0.05,
            theta / 0.3,
            jnp.tanh(C),
            jnp.tanh(h),
            rho_align,
            rho_frc,
            jax.nn.sigmoid((f_ext_z - CONTACT_N) / CONTACT_WIDTH_N),
            jnp.tanh((f_d_z - f_ext_z) / 15.0),
            since,
            jnp.tanh(jnp.sqrt(jnp.sum(v_t**2) + 1e-12) / 0.1),
        ]
    )


def update(
    s: Schedule, params, state: ScheduleState, phi: jnp.ndarray, t_s, f_ext_z, dt: float
) -> ScheduleState:
    """The next state: r low-passed toward bounded(net(phi)); the first-contact time set the
    first step f_ext,z exceeds CONTACT_N. `params`: the fixed gains (the box's centre)."""
    target = bounded(s, params, _net(s, phi))
    r = state.r + jnp.minimum(dt / s.tau_s, 1.0) * (target - state.r)
    first = (state.t_contact_s < 0.0) & (f_ext_z > CONTACT_N)
    t_c = jnp.where(first, t_s, state.t_contact_s)
    return ScheduleState(r=r, t_contact_s=t_c)
