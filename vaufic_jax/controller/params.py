"""Controller parameters (a pytree of arrays: batchable, differentiable) and static options.

Defaults are the paper's Table I, each value beside its symbol; values the paper does not
give are marked "(ours)" with the reason. `make_params` validates before any `jit`.
"""

from typing import Any

import jax.numpy as jnp
import numpy as np

from vaufic_jax._dtypes import default_float
from vaufic_jax._pytree import pytree_dataclass, static_field
from vaufic_jax.controller import schedule
from vaufic_jax.controller.switches import Smoothing
from vaufic_jax.errors import Error


class InvalidParameterError(Error, ValueError):
    """A controller parameter is outside the range where the paper's law is defined."""


@pytree_dataclass
class ControllerParams:
    """VA-UFIC parameters. Vectors (6,) are [x, y, z, rx, ry, rz] in the end-effector frame."""

    K_max_ee: jnp.ndarray  # (6,) K_max: N/m (translation), N m/rad (rotation). Table I
    damping_ratio: jnp.ndarray  # (6,) "damping coefficient" of Table I, read as damping ratios
    # () contact alignment margin C_m (h = 1 - C / C_m). Table I. Its gradient through the
    # motion error is degenerate while rho_align sits near 0 at the start (re-alignment
    # resets the desired translation: `vaufic_jax.metrics`, `tuning.loss`).
    C_m: jnp.ndarray
    alpha: jnp.ndarray  # () signal strength of the tactile error |f_ext^T x~|. Table I
    xi: jnp.ndarray  # () signal strength of the vision angle theta [1/rad]. Table I
    gamma: jnp.ndarray  # () signal strength of the local curvature l_s. Table I
    K_p: jnp.ndarray  # (6,) proportional force gain K_p (diag). Table I
    K_i: jnp.ndarray  # (6,) integral force gain K_i [1/s] (diag). Table I
    force_axes_ee: jnp.ndarray  # (6,) 0/1 axes the force PI acts on (ours, see ufic.force_pi)
    force_integral_limit_ns: jnp.ndarray  # () anti-windup bound on |int f~ dt| [N s] (ours)
    delta_c: jnp.ndarray  # () contact-loss margin delta_c [m]. Table I
    rho_min: jnp.ndarray  # () rho_min [1/s]. Table I
    rho_align_0: jnp.ndarray  # () rho_align(0): 0 in the paper's eq. (rhoDot)
    x_ti_0: jnp.ndarray  # () impedance tank state x_t,i(0) (S = x^2 / 2 = 24.5 J). Table I
    S_ti_max_j: jnp.ndarray  # () upper limit of S_t,i [J]. Table I
    S_ti_min_j: jnp.ndarray  # () lower limit of S_t,i [J]. Table I
    x_tf_0: jnp.ndarray  # () force tank state x_t,f(0) (S = 2 J). Table I
    S_tf_max_j: jnp.ndarray  # () upper limit of S_t,f [J]. Table I
    S_tf_min_j: jnp.ndarray  # () lower limit of S_t,f [J]. Table I
    valve_band_j: jnp.ndarray  # () width of the sigma / kappa ramps at the tank limits [J] (ours)
    realign_T_s: jnp.ndarray  # () duration T of the rotation low-pass (eq. zeta) [s] (ours)
    realign_rho: jnp.ndarray  # () rho_align at or below which the robot re-aligns (ours)
    # A gain schedule (`controller.schedule.Schedule`, issue 28): the gains above become
    # functions of what the controller senses. None (the default): the fixed gains, Table I.
    schedule: Any = None

    @property
    def S_ti_0_j(self) -> jnp.ndarray:
        return 0.5 * self.x_ti_0**2

    @property
    def S_tf_0_j(self) -> jnp.ndarray:
        return 0.5 * self.x_tf_0**2


TABLE_I: dict[str, Any] = dict(
    K_max_ee=[1000.0, 1000.0, 10.0, 200.0, 200.0, 200.0],  # K_max = diag[1000,1000,10,200,200,200]
    damping_ratio=[0.7, 0.7, 0.7, 1.0, 1.0, 1.0],  # damping coefficient = diag[0.7,0.7,0.7,1,1,1]
    C_m=0.9,  # C_m = 0.9
    alpha=1.0,  # alpha = 1
    xi=0.08,  # xi = 0.08
    gamma=10.0,  # gamma = 10
    K_p=[0.6] * 6,  # K_p = 0.6 I
    K_i=[0.3] * 6,  # K_i = 0.3 I
    force_axes_ee=[0.0, 0.0, 1.0, 0.0, 0.0, 0.0],  # (ours) the axes where the policy pushes
    force_integral_limit_ns=30.0,  # (ours) K_i * 30 N s = 9 N of integral action at most
    delta_c=0.04,  # delta_c = 0.04 m
    rho_min=0.001,  # rho_min = 0.001
    rho_align_0=0.0,  # rho_align(0) = 0
    x_ti_0=7.0,  # x_t,i(0) = 7
    S_ti_max_j=32.0,  # upper S_t,i = 32 J
    S_ti_min_j=1.0,  # lower S_t,i = 1 J
    x_tf_0=2.0,  # x_t,f(0) = 2
    S_tf_max_j=2.0,  # upper S_t,f = 2 J
    S_tf_min_j=1.0,  # lower S_t,f = 1 J
    valve_band_j=0.25,  # (ours) valves open fully 0.25 J inside the limits
    realign_T_s=1.0,  # (ours) the paper gives no T; 1 s is slow against the 2 rad/s policy
    realign_rho=0.005,  # (ours) rho_align settles near -rho_min / h, never exactly 0
)

_VECTOR6 = ("K_max_ee", "damping_ratio", "K_p", "K_i", "force_axes_ee")


def make_params(**overrides: Any) -> ControllerParams:
    """Table I parameters with `overrides`, validated; raises InvalidParameterError.

    Accepts scalars for the (6,) fields (broadcast) and rejects matrices: the paper's gains
    are diagonal, given here by their diagonals. Arrays are in the library's float dtype
    (float32; float64 where jax_enable_x64 is on: `vaufic_jax._dtypes`).
    """
    unknown = set(overrides) - set(TABLE_I)
    if unknown:
        raise InvalidParameterError(f"unknown controller parameters: {sorted(unknown)}")
    values = {**TABLE_I, **overrides}
    dtype = default_float()  # validated in the dtype the law will run in
    arrays = {}
    for name, value in values.items():
        a = np.asarray(value, dtype=dtype)
        if name in _VECTOR6:
            if a.ndim == 2:
                if a.shape != (6, 6) or np.any(a != np.diag(np.diagonal(a))):
                    raise InvalidParameterError(
                        f"{name} must be diagonal (give its 6 diagonal entries); got shape {a.shape}"
                        " with off-diagonal entries"
                    )
                a = np.diagonal(a).copy()
            a = np.broadcast_to(a, (6,)) if a.ndim == 0 else a
            if a.shape != (6,):
                raise InvalidParameterError(f"{name} must have shape (6,), got {a.shape}")
        elif a.ndim != 0:
            raise InvalidParameterError(f"{name} must be a scalar, got shape {a.shape}")
        arrays[name] = a
    _validate(arrays)
    return ControllerParams(**{k: jnp.asarray(v) for k, v in arrays.items()})


def require_params(params: Any, where: str) -> ControllerParams:
    """`params` if it is ControllerParams; else InvalidParameterError saying what to pass
    (a dict of values is turned into parameters by `make_params(**values)`)."""
    if isinstance(params, ControllerParams):
        return params
    hint = (
        ": build them with controller.make_params(**values)"
        if isinstance(params, dict)
        else " (controller.make_params())"
    )
    raise InvalidParameterError(
        f"{where} takes ControllerParams, got {type(params).__name__}{hint}"
    )


def params_to_json(params: ControllerParams) -> dict[str, Any]:
    """Every parameter's value as JSON numbers and lists (the gains a result was made with),
    and the gain schedule where there is one (`schedule.to_json`)."""
    out = {name: np.asarray(getattr(params, name)).tolist() for name in TABLE_I}
    if params.schedule is not None:
        out["schedule"] = schedule.to_json(params.schedule)
    return out


def _validate(p: dict[str, np.ndarray]) -> None:
    def need(ok: bool, msg: str) -> None:
        if not ok:
            raise InvalidParameterError(msg)

    for name, a in p.items():
        need(bool(np.all(np.isfinite(a))), f"{name} must be finite, got {a}")
    need(bool(np.all(p["K_max_ee"] >= 0)), f"K_max_ee must be >= 0, got {p['K_max_ee']}")
    need(bool(np.all(p["damping_ratio"] > 0)), "damping_ratio must be > 0 (D positive definite)")
    need(bool(np.all(p["K_p"] >= 0) and np.all(p["K_i"] >= 0)), "K_p and K_i must be >= 0")
    need(
        bool(np.all((p["force_axes_ee"] == 0) | (p["force_axes_ee"] == 1))), "force_axes_ee is 0/1"
    )
    need(p["C_m"] > 0, f"C_m must be > 0 (h = 1 - C / C_m), got {p['C_m']}")
    for name in ("alpha", "xi", "gamma"):
        need(p[name] >= 0, f"{name} must be >= 0, got {p[name]}")
    need(p["delta_c"] > 0, f"delta_c must be > 0, got {p['delta_c']}")
    need(
        p["rho_min"] > 0, f"rho_min must be > 0 (else rho_align never leaves 0), got {p['rho_min']}"
    )
    need(0 <= p["rho_align_0"] <= 1, "rho_align_0 must be in [0, 1]")
    need(p["force_integral_limit_ns"] >= 0, "force_integral_limit_ns must be >= 0")
    need(p["valve_band_j"] > 0, "valve_band_j must be > 0")
    need(p["realign_T_s"] > 0, "realign_T_s must be > 0")
    need(0 <= p["realign_rho"] < 1, "realign_rho must be in [0, 1)")
    for tank, x0 in (("ti", "x_ti_0"), ("tf", "x_tf_0")):
        lo, hi = p[f"S_{tank}_min_j"], p[f"S_{tank}_max_j"]
        s0 = 0.5 * p[x0] ** 2
        need(lo > 0, f"S_{tank}_min_j must be > 0 (the tank output y = x_t divides), got {lo}")
        need(
            lo < hi, f"tank limits inconsistent: S_{tank}_min_j={lo} must be < S_{tank}_max_j={hi}"
        )
        need(p[x0] > 0, f"{x0} must be > 0")
        need(lo <= s0 <= hi, f"initial tank energy {s0} J ({x0}) must lie in [{lo}, {hi}] J")


# Readings of the tanks' damping credit (ControllerOptions.damping_credit).
DAMPING_CREDITS = ("impedance_first", "both")


@pytree_dataclass
class ControllerOptions:
    """Static switches of the controller (ablations and the exact/smooth law).

    use_tanks: the two energy tanks (off: f = -K x~ - D xdot + rho_frc f_f, unguarded; the
      tanks then only keep the books, so the ledger shows what they would have allowed).
    adaptive_stiffness: the alignment monitor shapes K (off: rho_align held at 1).
    use_vision: vision terms in the monitor and re-alignment to the seen normal (off:
      theta = l_s = 0 and re-alignment keeps the current orientation: tactile only).
    monitor_vision_terms: include xi * theta + gamma * l_s in C (off: tactile-error-only
      monitor; re-alignment still uses the seen normal when use_vision).
    force_shaping: rho_frc shapes the force loop (paper eq. rho_frc; off: rho_frc = 1, the
      force loop pushes at full strength however far the surface is).
    damp_velocity_error: outside the paper, off by default. The translational damping acts on
      the velocity error, D (xdot_d - xdot), instead of the paper's -D xdot (eq. UFIC), which
      brakes the wiping itself (docs/contact.md, "The chatter follows the sliding speed").
      The feed-forward part D xdot_d rides the impedance tank's variable port, so the tank
      pays its power and the passivity bound is the paper's.
    smoothing: exact or smooth switches (see switches.Smoothing).
    damping_credit: how the damping's dissipation xdot^T D xdot is credited to the tanks
      (paper reading 7, `controller.tanks`): "impedance_first" (default) credits it to the
      impedance tank as far as beta_i admits and the rest, (1 - beta_i) xdot^T D xdot, to
      the force tank, so it is stored once; "both" is the paper's literal text, the whole
      dissipation to each tank (through beta_i and lambda beta_f), stored twice
      (`passivity.combined_excess_j` measures what that lets past the tanks).
    """

    use_tanks: bool = static_field(default=True)
    adaptive_stiffness: bool = static_field(default=True)
    use_vision: bool = static_field(default=True)
    monitor_vision_terms: bool = static_field(default=True)
    force_shaping: bool = static_field(default=True)
    damp_velocity_error: bool = static_field(default=False)
    smoothing: Smoothing = static_field(default=Smoothing())
    damping_credit: str = static_field(default="impedance_first")

    def __post_init__(self) -> None:
        """Checked when built: every switch a bool, `smoothing` a `Smoothing`."""
        for f in ("use_tanks", "adaptive_stiffness", "use_vision", "monitor_vision_terms",
                  "force_shaping", "damp_velocity_error"):  # fmt: skip
            if not isinstance(getattr(self, f), bool):
                raise InvalidParameterError(
                    f"ControllerOptions.{f} must be a bool, got {getattr(self, f)!r}"
                )
        if not isinstance(self.smoothing, Smoothing):
            raise InvalidParameterError(
                f"ControllerOptions.smoothing must be a Smoothing, got {self.smoothing!r}"
            )
        if self.damping_credit not in DAMPING_CREDITS:
            raise InvalidParameterError(
                f"ControllerOptions.damping_credit must be one of {DAMPING_CREDITS}, "
                f"got {self.damping_credit!r}"
            )
