"""Rigid curved surfaces as one parametric height field h(x, y), with analytic ground truth.

A `Surface` is a pytree of float arrays; the height is a sum of terms, each switched off by a zero
amplitude, so surfaces of different kinds batch under `jax.vmap` through one formula:

    h(x, y) = offset
            + A_x sin(2 pi x / lambda_x + phi_x) + A_y sin(2 pi y / lambda_y + phi_y)      sinusoids
            + c(d_cyl)                                                                  cylinder
            + A_b exp(-((x - x_b)^2 + (y - y_b)^2) / (2 sigma^2))                       bump / dip
            + k_s (x - x_s)(y - y_s)                                                    saddle
            + g_x x + g_y y                                                             tilted plane
            + H (1 - tanh(d_step / w)) / 2                                              edge / step

with c(d) = kappa d^2 / (1 + sqrt(1 - kappa^2 d^2)) for |d| <= w_cyl (a circular arc of radius
1 / |kappa|, d the signed distance from the axis), continued by its tangent planes beyond.

Frames and units: (x, y) in metres in the surface frame S (origin at `grid.P_0_SURFACE`, the
centre of the part's 0.26 x 0.51 m footprint, axes parallel to the base frame 0, z up); heights
in metres above the table (z = 0 in both frames). Helpers ending in `_0` take base-frame points.

Conventions (choices the paper leaves open):
- The paper's surface h = 0.02 sin(pi / 0.19 y + 0.44) + 0.02 m does not say where y = 0 is; here
  y is measured from the part's centre (`paper_surface`).
- `normal` points up (+z, out of the material); the controller flips it.
- Curvatures are those of the graph z = h(x, y) w.r.t. the upward normal: positive where the
  surface bends towards the normal (concave: trough, dip, valley), negative where it is convex
  (ridge, bump, crest). A convex cylinder of radius R has k_min = -1 / R on its arc.
- The cylinder is a circular arc of half-width w about its axis, continued tangentially by planes
  beyond |d| = w (C1: the slope is continuous, the curvature jumps from 1/R to 0 there).
- The step is a smooth tanh edge, deliberately steeper than the smooth-surface limits (with w =
  2.5 mm and H = 2 cm its slope reaches H / (2 w) = 4). The 8.1 mm height-field grid renders it
  as a ramp over about one cell; the analytic surface is the sharper one. Slope and curvature
  limits apply to the surface without its step term.

A user's own surface (docs/surfaces.md): `from_function(fn)`, a `FunctionSurface` with the
height of a JAX function h(x, y) [m] (normals and curvatures by autodiff), and
`from_grid(heights)`, a `GridSurface` through a regular height grid [m] (a C2 cubic spline:
continuous normals and curvatures). Every function here takes any of the three
(`AnySurface`), dispatching at trace time; the built-in `Surface` runs the formula above
unchanged.

Heights are validated when a surface is built (`validate`, called by every constructor):
within [0, ELEVATION_M] (plus `height_tol_m` for float rounding), smooth-part slope and
curvature within `SurfaceLimits`, feature centres inside the reachable box around the wiping
path. `hfield_data` clips to [0, 1] only to remove that rounding; no other clipping happens.
"""

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vaufic_jax._dtypes import default_float
from vaufic_jax._pytree import pytree_dataclass, static_field
from vaufic_jax.errors import Error

from .grid import (
    BASE_M,
    ELEVATION_M,
    NCOL,
    NROW,
    P_0_SURFACE,
    SIZE_X_M,
    SIZE_Y_M,
    X_GRID_M,
    Y_GRID_M,
)

# MuJoCo <hfield size="..."> for the shared grid: (radius x, radius y, elevation z, base z), m.
HFIELD_SIZE = (SIZE_X_M / 2, SIZE_Y_M / 2, ELEVATION_M, BASE_M)
# Validation grid: the height-field grid refined by this factor (nodes plus cell midpoints).
VALIDATION_REFINE = 2


class InvalidSurfaceError(Error, ValueError):
    """Surface parameters that are physically absurd, leave [0, ELEVATION_M], or are out of reach."""


@dataclasses.dataclass(frozen=True)
class SurfaceLimits:
    """Physical limits a surface must obey (checked on the validation grid).

    max_slope: |grad h| of the smooth part (without the step term), default 0.45 (24.2 deg).
    min_radius_m: smallest radius of curvature 1 / max(|k_max|, |k_min|) of the smooth part,
      default 0.08 m, above the flat tool's size.
    min_step_width_m: smallest tanh width w of the edge term (finite slope H / (2 w)).
    feature_half_x_m, feature_half_y_m: feature centres (bump, cylinder axis point, saddle,
      the edge's foot point) must lie in |x| <= 0.10 m, |y| <= 0.20 m of S, the robot's reach
      around the wiping path (starts near the centre, circles of +-0.04 m moving along y).
    height_tol_m: float rounding allowed outside [0, ELEVATION_M].
    """

    max_slope: float = 0.45
    min_radius_m: float = 0.08
    min_step_width_m: float = 0.001
    feature_half_x_m: float = 0.10
    feature_half_y_m: float = 0.20
    height_tol_m: float = 1e-6


DEFAULT_LIMITS = SurfaceLimits()


@pytree_dataclass
class Surface:
    """Parameters of h(x, y) (module docstring); every field a float array, shape () or (batch,).

    Distances in m, angles in rad, curvatures and the saddle coefficient in 1/m, slopes in m/m.
    A term is off when its amplitude (`sin_x_amp_m`, `sin_y_amp_m`, `cyl_kappa_1pm`,
    `bump_amp_m`, `saddle_coef_1pm`, `tilt_*`, `step_height_m`) is zero; its other fields keep
    safe non-zero defaults so the formula stays finite.
    """

    offset_m: jax.Array
    # Sinusoid along x: A sin(2 pi x / wavelength + phase).
    sin_x_amp_m: jax.Array
    sin_x_wavelength_m: jax.Array
    sin_x_phase_rad: jax.Array
    # Sinusoid along y.
    sin_y_amp_m: jax.Array
    sin_y_wavelength_m: jax.Array
    sin_y_phase_rad: jax.Array
    # Cylinder: signed curvature of the cross-section (< 0 convex ridge, > 0 concave trough),
    # axis direction angle from +x, a point on the axis, half-width of the circular arc.
    cyl_kappa_1pm: jax.Array
    cyl_axis_angle_rad: jax.Array
    cyl_x_m: jax.Array
    cyl_y_m: jax.Array
    cyl_half_width_m: jax.Array
    # Gaussian bump (amp > 0) or dip (amp < 0).
    bump_amp_m: jax.Array
    bump_sigma_m: jax.Array
    bump_x_m: jax.Array
    bump_y_m: jax.Array
    # Saddle k (x - x_s)(y - y_s): principal curvatures +-k at its centre.
    saddle_coef_1pm: jax.Array
    saddle_x_m: jax.Array
    saddle_y_m: jax.Array
    # Tilted plane through the origin of S.
    tilt_dhdx: jax.Array
    tilt_dhdy: jax.Array
    # Edge: the surface drops by step_height_m when crossing the line {p . u = step_pos_m},
    # u = (cos, sin)(step_angle_rad), along +u, over a tanh of width step_width_m.
    step_height_m: jax.Array
    step_pos_m: jax.Array
    step_angle_rad: jax.Array
    step_width_m: jax.Array

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """() for one surface, (n,) for a stacked batch."""
        return tuple(jnp.shape(self.offset_m))


@pytree_dataclass
class FunctionSurface:
    """A user's surface h(x, y) = offset_m + fn(x, y[, params]), m, from a JAX function.

    fn: static (hashable; part of the jit cache key): written with jax.numpy for one point
      (x, y) of S in m, returning the height above the table in m (a scalar); twice
      differentiable where the tool goes (the contact and the curvatures take its autodiff
      gradient and Hessian). It is applied elementwise (`jnp.vectorize`), so it need not
      broadcast.
    offset_m: () or (n,) m, added to fn; params: None (fn(x, y)) or a pytree of arrays passed
      as fn(x, y, params). Both are leaves: a batch is the same fn with offset_m (n,) and
      each params leaf (n, ...), e.g. amplitudes per environment, and gradients w.r.t. them
      flow. Build with `from_function` (validated).
    """

    offset_m: jax.Array
    params: Any = None
    fn: Callable[..., jax.Array] | None = static_field(default=None)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """() for one surface, (n,) for a stacked batch."""
        return tuple(jnp.shape(self.offset_m))

    def height_m(self, x: jax.Array, y: jax.Array) -> jax.Array:
        """offset_m + fn at (x, y) of S, m; broadcasts over x, y."""
        if self.params is None:
            f = jnp.vectorize(self.fn)
        else:
            f = jnp.vectorize(lambda a, b: self.fn(a, b, self.params))
        return self.offset_m + f(x, y)


@pytree_dataclass
class GridSurface:
    """A user's surface from heights on a regular grid (e.g. a scan): the C2 cubic spline
    through the samples (tensor-product cubic B-spline, not-a-knot ends), so heights,
    normals and curvatures are continuous everywhere (`from_grid`; docs/surfaces.md).

    coef_m: (ny + 2, nx + 2) m, or (n, ny + 2, nx + 2) for a batch: the B-spline
      coefficients (`from_grid` solves them from the (ny, nx) heights; a leaf: batched and
      differentiable). x0_m, y0_m: S coordinates of sample [0, 0], m; dx_m, dy_m: the
      spacing along x (columns) and y (rows), m (static). Beyond the grid the surface
      continues along its tangent plane at the grid's edge (C1 there, as the built-in
      cylinder's arc).
    """

    coef_m: jax.Array
    x0_m: float = static_field(default=0.0)
    y0_m: float = static_field(default=0.0)
    dx_m: float = static_field(default=1.0)
    dy_m: float = static_field(default=1.0)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """() for one surface, (n,) for a stacked batch."""
        return tuple(jnp.shape(self.coef_m)[:-2])

    @property
    def grid_shape(self) -> tuple[int, int]:
        """(ny, nx): the samples the spline interpolates."""
        ny, nx = jnp.shape(self.coef_m)[-2:]
        return ny - 2, nx - 2

    def height_m(self, x: jax.Array, y: jax.Array) -> jax.Array:
        """The spline at (x, y) of S, m (tangent continuation beyond the grid); broadcasts."""
        return jnp.vectorize(self._height_one)(x, y)

    def _height_one(self, x: jax.Array, y: jax.Array) -> jax.Array:
        ny, nx = self.grid_shape
        u = (x - self.x0_m) / self.dx_m  # grid coordinates, samples at integers
        v = (y - self.y0_m) / self.dy_m
        uc = jnp.clip(u, 0.0, nx - 1.0)
        vc = jnp.clip(v, 0.0, ny - 1.0)
        h, slope = jax.jvp(self._spline, (uc, vc), (u - uc, v - vc))
        return h + slope  # the tangent plane's continuation (0 inside the grid)

    def _spline(self, u: jax.Array, v: jax.Array) -> jax.Array:
        ny, nx = self.grid_shape
        i = jnp.clip(jnp.floor(u), 0, nx - 2).astype(jnp.int32)
        j = jnp.clip(jnp.floor(v), 0, ny - 2).astype(jnp.int32)
        block = jax.lax.dynamic_slice(self.coef_m, (j, i), (4, 4))  # rows: v, columns: u
        return _bspline_weights(v - j) @ block @ _bspline_weights(u - i)


AnySurface = Surface | FunctionSurface | GridSurface
SURFACE_TYPES = (Surface, FunctionSurface, GridSurface)


def is_surface(s: object) -> bool:
    """Whether `s` is a surface every function of this module takes (`AnySurface`)."""
    return isinstance(s, SURFACE_TYPES)


def _bspline_weights(t: jax.Array) -> jax.Array:
    """(4,) uniform cubic B-spline weights of coefficients j-1 .. j+2 at t in [0, 1] of cell j."""
    t2, t3 = t * t, t * t * t
    return jnp.stack([(1 - t) ** 3, 3 * t3 - 6 * t2 + 4, -3 * t3 + 3 * t2 + 3 * t + 1, t3]) / 6.0


_DEFAULTS = {
    "offset_m": 0.0,
    "sin_x_amp_m": 0.0,
    "sin_x_wavelength_m": 1.0,
    "sin_x_phase_rad": 0.0,
    "sin_y_amp_m": 0.0,
    "sin_y_wavelength_m": 1.0,
    "sin_y_phase_rad": 0.0,
    "cyl_kappa_1pm": 0.0,
    "cyl_axis_angle_rad": 0.0,
    "cyl_x_m": 0.0,
    "cyl_y_m": 0.0,
    "cyl_half_width_m": 0.05,
    "bump_amp_m": 0.0,
    "bump_sigma_m": 0.05,
    "bump_x_m": 0.0,
    "bump_y_m": 0.0,
    "saddle_coef_1pm": 0.0,
    "saddle_x_m": 0.0,
    "saddle_y_m": 0.0,
    "tilt_dhdx": 0.0,
    "tilt_dhdy": 0.0,
    "step_height_m": 0.0,
    "step_pos_m": 0.0,
    "step_angle_rad": 0.0,
    "step_width_m": 0.0025,
}
FIELDS = tuple(_DEFAULTS)


class Curvature(NamedTuple):
    """Curvatures of the graph z = h(x, y) w.r.t. the upward normal, 1/m (sign: module doc)."""

    mean: jax.Array  # H = (k_max + k_min) / 2
    gaussian: jax.Array  # K = k_max k_min, 1/m^2
    k_max: jax.Array  # larger principal curvature
    k_min: jax.Array  # smaller principal curvature


# ----------------------------------------------------------------------------------------------
# The height formula and its analytic derivatives (autodiff of the closed form).


def _smooth_height(s: Surface, x: jax.Array, y: jax.Array) -> jax.Array:
    """All terms except the edge; broadcasts over x, y. (A user's surface, `FunctionSurface`
    or `GridSurface`, has no separate edge term: its whole height.)"""
    if not isinstance(s, Surface):
        return s.height_m(x, y)
    h = s.offset_m + s.tilt_dhdx * x + s.tilt_dhdy * y
    h = h + s.sin_x_amp_m * jnp.sin(2 * jnp.pi * x / s.sin_x_wavelength_m + s.sin_x_phase_rad)
    h = h + s.sin_y_amp_m * jnp.sin(2 * jnp.pi * y / s.sin_y_wavelength_m + s.sin_y_phase_rad)
    # Cylinder: signed distance d from the axis; arc kappa d^2 / (1 + sqrt(1 - kappa^2 d^2))
    # (= R - sqrt(R^2 - d^2) for a trough, stable at kappa = 0) for |d| <= w, tangent beyond.
    kappa = s.cyl_kappa_1pm
    d = -(x - s.cyl_x_m) * jnp.sin(s.cyl_axis_angle_rad) + (y - s.cyl_y_m) * jnp.cos(
        s.cyl_axis_angle_rad
    )
    w = s.cyl_half_width_m
    dc = jnp.clip(d, -w, w)
    root = jnp.sqrt(1.0 - (kappa * dc) ** 2)
    h = h + kappa * dc**2 / (1.0 + root) + kappa * dc / root * (d - dc)
    r2 = (x - s.bump_x_m) ** 2 + (y - s.bump_y_m) ** 2
    h = h + s.bump_amp_m * jnp.exp(-r2 / (2 * s.bump_sigma_m**2))
    h = h + s.saddle_coef_1pm * (x - s.saddle_x_m) * (y - s.saddle_y_m)
    return h


def _step_height(s: Surface, x: jax.Array, y: jax.Array) -> jax.Array:
    d = x * jnp.cos(s.step_angle_rad) + y * jnp.sin(s.step_angle_rad) - s.step_pos_m
    return 0.5 * s.step_height_m * (1.0 - jnp.tanh(d / s.step_width_m))


@jax.jit
def height(s: Surface, x: jax.Array, y: jax.Array) -> jax.Array:
    """Height h(x, y) of the surface above the table, m; (x, y) in S, m. Broadcasts over x, y.
    Every function below takes a `Surface`, a `FunctionSurface` or a `GridSurface` (`AnySurface`)
    and reads it through this height (and its autodiff derivatives)."""
    if not isinstance(s, Surface):
        return s.height_m(x, y)
    return _smooth_height(s, x, y) + _step_height(s, x, y)


def _height_xy(s: Surface, p: jax.Array, smooth_only: bool = False) -> jax.Array:
    f = _smooth_height if smooth_only else height
    return f(s, p[0], p[1])


def _point(x: jax.Array, y: jax.Array) -> jax.Array:
    return jnp.stack(jnp.broadcast_arrays(jnp.asarray(x), jnp.asarray(y)))


@jax.jit
def gradient(s: Surface, x: jax.Array, y: jax.Array) -> jax.Array:
    """(dh/dx, dh/dy) at one point (x, y) of S, m/m, shape (2,)."""
    return jax.grad(_height_xy, argnums=1)(s, _point(x, y))


@jax.jit
def hessian(s: Surface, x: jax.Array, y: jax.Array) -> jax.Array:
    """[[h_xx, h_xy], [h_xy, h_yy]] at one point of S, 1/m, shape (2, 2)."""
    return jax.hessian(_height_xy, argnums=1)(s, _point(x, y))


@jax.jit
def normal(s: Surface, x: jax.Array, y: jax.Array) -> jax.Array:
    """Unit normal (-h_x, -h_y, 1) / sqrt(1 + |grad h|^2), pointing up (+z), shape (3,)."""
    g = gradient(s, x, y)
    n = jnp.concatenate([-g, jnp.ones((1,), g.dtype)])
    return n / jnp.sqrt(1.0 + g @ g)


def _safe_sqrt(a: jax.Array) -> jax.Array:
    """sqrt(max(a, 0)) with a finite gradient at 0 (double where)."""
    pos = a > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, a, 1.0)), 0.0)


def _curvature_from_derivatives(g: jax.Array, hs: jax.Array) -> Curvature:
    p, q = g[0], g[1]
    hxx, hxy, hyy = hs[0, 0], hs[0, 1], hs[1, 1]
    w2 = 1.0 + p**2 + q**2
    gaussian = (hxx * hyy - hxy**2) / w2**2
    mean = ((1.0 + q**2) * hxx - 2.0 * p * q * hxy + (1.0 + p**2) * hyy) / (2.0 * w2**1.5)
    disc = _safe_sqrt(mean**2 - gaussian)
    return Curvature(mean=mean, gaussian=gaussian, k_max=mean + disc, k_min=mean - disc)


@jax.jit
def curvature(s: Surface, x: jax.Array, y: jax.Array) -> Curvature:
    """Mean, Gaussian and principal curvatures of z = h(x, y) at one point of S (graph formulas:
    K = (h_xx h_yy - h_xy^2) / W^4, H = ((1 + h_y^2) h_xx - 2 h_x h_y h_xy + (1 + h_x^2) h_yy)
    / (2 W^3), W^2 = 1 + |grad h|^2, k = H +- sqrt(H^2 - K)); 1/m, sign as in the module doc."""
    return _curvature_from_derivatives(gradient(s, x, y), hessian(s, x, y))


def _xy_of_p_0(p_0: jax.Array) -> tuple[jax.Array, jax.Array]:
    p_0 = jnp.asarray(p_0)
    return p_0[0] - P_0_SURFACE[0], p_0[1] - P_0_SURFACE[1]


@jax.jit
def height_0(s: Surface, p_0: jax.Array) -> jax.Array:
    """Base-frame z of the surface below the base-frame point p_0 ((2,) or (3,), m; its z is
    ignored): P_0_SURFACE[2] + h(x, y) with (x, y) = p_0[:2] - P_0_SURFACE[:2]."""
    return P_0_SURFACE[2] + height(s, *_xy_of_p_0(p_0))


@jax.jit
def gradient_0(s: Surface, p_0: jax.Array) -> jax.Array:
    """(dz/dx, dz/dy) below base-frame p_0, shape (2,) (axes of S and 0 are parallel)."""
    return gradient(s, *_xy_of_p_0(p_0))


def height_and_gradient_0(s: Surface, p_0: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(z of the surface below base-frame p_0 (), (dz/dx, dz/dy) (2,)) in one pass: the
    contact model's query (not jitted alone: it runs inside the loop's jit)."""
    xy = jnp.stack(_xy_of_p_0(p_0))
    h, g = jax.value_and_grad(_height_xy, argnums=1)(s, xy)
    return P_0_SURFACE[2] + h, g


@jax.jit
def normal_0(s: Surface, p_0: jax.Array) -> jax.Array:
    """Upward unit normal in the base frame below base-frame p_0, shape (3,)."""
    return normal(s, *_xy_of_p_0(p_0))


CLOSEST_POINT_ITERATIONS = 3


def closest_point_0(
    s: Surface, p_0: jax.Array, n_iter: int | None = None
) -> tuple[jax.Array, jax.Array]:
    """(the surface point nearest base-frame p_0 (3,), the upward unit normal there (3,)).

    Fixed-point iteration from x_0 = p_xy: x_{j+1} = (p - e_j n(x_j))_xy with e_j =
    (p - s(x_j)) . n(x_j), the foot of p on the tangent plane at x_j; s(x) = (x, h(x)). Exact
    after one iteration on a plane. Near the foot each iteration shrinks the error by about
    |e| kappa (e: p's distance to the surface, kappa: the curvature): 0.1 for a pad sphere
    (e ~ 8 mm) on the limits' 80 mm radius, so 3 iterations leave a lateral error of ~4 um and
    a distance error of ~1e-9 m. Where the curvature radius is below e (a step's tanh edge,
    w = 1-3 mm) the nearest point need not be unique and the iteration need not converge: it
    returns a surface point near p, not the nearest (docs/contact.md). n_iter: None reads
    CLOSEST_POINT_ITERATIONS at the call, as the C reference loop's numpy twin does.
    """
    n_iter = CLOSEST_POINT_ITERATIONS if n_iter is None else n_iter

    def point_and_normal(xy):  # s(x) in the base frame, n(x)
        h, g = jax.value_and_grad(_height_xy, argnums=1)(s, xy)
        n = jnp.concatenate([-g, jnp.ones((1,), g.dtype)]) / jnp.sqrt(1.0 + g @ g)
        return jnp.concatenate([xy, h[None]]) + P_0_SURFACE, n

    p_0 = jnp.asarray(p_0)
    foot, n = point_and_normal(jnp.stack(_xy_of_p_0(p_0)))
    for _ in range(n_iter):
        foot, n = point_and_normal((p_0 - ((p_0 - foot) @ n) * n - P_0_SURFACE)[:2])
    return foot, n


@jax.jit
def curvature_0(s: Surface, p_0: jax.Array) -> Curvature:
    """Curvatures below base-frame p_0, 1/m."""
    return curvature(s, *_xy_of_p_0(p_0))


@jax.jit
def hfield_data(s: Surface) -> jax.Array:
    """MuJoCo height-field data of `s` on the shared grid, h / ELEVATION_M, shape (NROW*NCOL,).

    MuJoCo order: data[r * NCOL + c] samples x = X_GRID_M[c], y = Y_GRID_M[r]. Clipped to [0, 1]
    only to remove float rounding (validated surfaces stay within `height_tol_m` of it). Works
    under vmap: feed a batch to `mjx.Model.hfield_data` with in_axes=0 on that field (for a
    model with several height fields, place it at `hfield_adr`).
    """
    x = jnp.asarray(X_GRID_M, jnp.float32)[None, :]
    y = jnp.asarray(Y_GRID_M, jnp.float32)[:, None]
    data = height(s, x, y) / ELEVATION_M  # (NROW, NCOL)
    return jnp.clip(data, 0.0, 1.0).reshape(NROW * NCOL)


# ----------------------------------------------------------------------------------------------
# Validation (concrete values, before any jit).


def validation_grid() -> tuple[np.ndarray, np.ndarray]:
    """(x, y) points of S, m, each (n,), where limits are checked: the height-field grid refined
    by VALIDATION_REFINE (its nodes and cell midpoints), about 4 mm apart."""
    xs = np.linspace(X_GRID_M[0], X_GRID_M[-1], (NCOL - 1) * VALIDATION_REFINE + 1)
    ys = np.linspace(Y_GRID_M[0], Y_GRID_M[-1], (NROW - 1) * VALIDATION_REFINE + 1)
    xx, yy = np.meshgrid(xs, ys)
    return xx.ravel(), yy.ravel()


class GridStats(NamedTuple):
    """Extremes of a surface over the validation grid (m, m/m, 1/m)."""

    h_min: jax.Array
    h_max: jax.Array
    max_slope: jax.Array  # max |grad h| of the smooth part (no step term)
    max_abs_curvature: jax.Array  # max(|k_max|, |k_min|) of the smooth part


def _smooth_derivatives(s: Surface, p: jax.Array) -> tuple[jax.Array, jax.Array]:
    g = jax.grad(_height_xy, argnums=1)(s, p, True)
    hs = jax.hessian(_height_xy, argnums=1)(s, p, True)
    return g, hs


@jax.jit
def grid_stats(s: Surface) -> GridStats:
    """`GridStats` of one surface on `validation_grid()` (jitted; vmap it for a batch)."""
    xs, ys = validation_grid()
    x = jnp.asarray(xs, jnp.float32)
    y = jnp.asarray(ys, jnp.float32)
    h = height(s, x, y)
    g, hs = jax.vmap(lambda p: _smooth_derivatives(s, p))(jnp.stack([x, y], axis=1))
    curv = jax.vmap(_curvature_from_derivatives)(g, hs)
    k_abs = jnp.maximum(jnp.abs(curv.k_max), jnp.abs(curv.k_min))
    return GridStats(
        h_min=h.min(),
        h_max=h.max(),
        max_slope=jnp.sqrt(jnp.max(jnp.sum(g**2, axis=1))),
        max_abs_curvature=k_abs.max(),
    )


def _concrete(s: Surface) -> dict[str, np.ndarray]:
    out = {}
    for name in FIELDS:
        value = getattr(s, name)
        if isinstance(value, jax.core.Tracer):
            raise InvalidSurfaceError(
                "cannot validate a surface with traced parameters; build it outside jit/vmap "
                "or pass check=False"
            )
        out[name] = np.asarray(value, dtype=np.float64)
    return out


def check_parameters(s: AnySurface, limits: SurfaceLimits = DEFAULT_LIMITS) -> None:
    """Raise InvalidSurfaceError for absurd parameters (no grid evaluation). Batches allowed.
    A user's surface: its form (`_check_user`: the grid's shape, spacing, finite heights and
    reach, the function's output)."""
    if not isinstance(s, Surface):
        _check_user(s)
        return
    f = _concrete(s)
    shapes = {v.shape for v in f.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) > 1:
        raise InvalidSurfaceError(f"fields must share one shape () or (n,), got {shapes}")
    for name, v in f.items():
        if not np.all(np.isfinite(v)):
            raise InvalidSurfaceError(f"{name} is not finite: {v}")
    for name in ("sin_x_wavelength_m", "sin_y_wavelength_m", "bump_sigma_m"):
        if np.any(f[name] <= 0):
            raise InvalidSurfaceError(f"{name} must be > 0, got {f[name]}")
    if np.any(f["cyl_half_width_m"] < 0):
        raise InvalidSurfaceError(f"cyl_half_width_m must be >= 0, got {f['cyl_half_width_m']}")
    if np.any(f["step_width_m"] < limits.min_step_width_m):
        raise InvalidSurfaceError(
            f"step_width_m must be >= {limits.min_step_width_m} m, got {f['step_width_m']}"
        )
    arc = np.abs(f["cyl_kappa_1pm"] * f["cyl_half_width_m"])
    if np.any(arc >= 1):
        raise InvalidSurfaceError(
            f"cylinder arc half-width must be below its radius (|kappa w| < 1), got {arc}"
        )
    if np.any(np.abs(f["cyl_kappa_1pm"]) > 1 / limits.min_radius_m):
        raise InvalidSurfaceError(
            f"cylinder radius below min_radius_m = {limits.min_radius_m} m: "
            f"kappa = {f['cyl_kappa_1pm']} 1/m"
        )
    if np.any(np.abs(f["step_height_m"]) > ELEVATION_M):
        raise InvalidSurfaceError(f"|step_height_m| > ELEVATION_M: {f['step_height_m']}")
    bx, by = limits.feature_half_x_m, limits.feature_half_y_m
    angle = f["step_angle_rad"]
    features = {
        "cylinder axis point": (f["cyl_kappa_1pm"], f["cyl_x_m"], f["cyl_y_m"]),
        "bump centre": (f["bump_amp_m"], f["bump_x_m"], f["bump_y_m"]),
        "saddle centre": (f["saddle_coef_1pm"], f["saddle_x_m"], f["saddle_y_m"]),
        "edge foot point": (
            f["step_height_m"],
            f["step_pos_m"] * np.cos(angle),
            f["step_pos_m"] * np.sin(angle),
        ),
    }
    for what, (amp, x, y) in features.items():
        out = (amp != 0) & ((np.abs(x) > bx) | (np.abs(y) > by))
        if np.any(out):
            raise InvalidSurfaceError(
                f"{what} ({x}, {y}) m out of reach: must lie in |x| <= {bx}, |y| <= {by} m of S"
            )


def validate(s: AnySurface, limits: SurfaceLimits = DEFAULT_LIMITS) -> AnySurface:
    """Check `s` (one surface or a batch) against `limits` on the validation grid; return it.

    Raises InvalidSurfaceError naming the first violated limit. Points between validation nodes
    (about 4 mm apart) are not checked: there a value can exceed its sampled extreme by about
    (second derivative) x (2 mm)^2 / 2, e.g. 25 um of height on the sharpest bump allowed.
    A user's surface (`FunctionSurface`, `GridSurface`) is checked against the same limits,
    its whole height counting as the smooth part, and must be finite there.
    """
    check_parameters(s, limits)
    if s.batch_shape:
        for i in range(s.batch_shape[0]):
            validate(jax.tree.map(lambda a, i=i: a[i], s), limits)
        return s
    st = jax.tree.map(float, grid_stats(s))
    if not isinstance(s, Surface) and not all(map(math.isfinite, st)):
        raise InvalidSurfaceError(
            f"the surface is not finite on the validation grid (height, slope or curvature): {st}"
        )
    tol = limits.height_tol_m
    if st.h_min < -tol or st.h_max > ELEVATION_M + tol:
        raise InvalidSurfaceError(
            f"heights [{st.h_min:.4f}, {st.h_max:.4f}] m leave [0, ELEVATION_M = {ELEVATION_M}] m"
        )
    if st.max_slope > limits.max_slope:
        raise InvalidSurfaceError(
            f"slope {st.max_slope:.3f} exceeds max_slope = {limits.max_slope} "
            f"({math.degrees(math.atan(limits.max_slope)):.1f} deg)"
        )
    if st.max_abs_curvature > 1 / limits.min_radius_m:
        raise InvalidSurfaceError(
            f"radius of curvature {1 / st.max_abs_curvature:.4f} m is below "
            f"min_radius_m = {limits.min_radius_m} m"
        )
    return s


# ----------------------------------------------------------------------------------------------
# Constructors.


def make_surface(
    *, check: bool = True, limits: SurfaceLimits = DEFAULT_LIMITS, **fields: float
) -> Surface:
    """A `Surface` from named fields (the rest at their off defaults), float32 jax arrays,
    validated unless check=False (needed when a field is traced, e.g. built inside jit)."""
    traced = any(isinstance(v, jax.core.Tracer) for v in fields.values())
    if traced and not check:
        unknown = set(fields) - set(FIELDS)
        if unknown:
            raise InvalidSurfaceError(f"unknown Surface fields {sorted(unknown)}")
        return Surface(
            **{k: jnp.asarray(fields.get(k, v), jnp.float32) for k, v in _DEFAULTS.items()}
        )
    if traced:
        raise InvalidSurfaceError(
            "cannot validate a surface with traced parameters; build it outside jit/vmap "
            "or pass check=False"
        )
    s = _host_surface(fields)
    if check:
        validate(s, limits)
    return jax.tree.map(jnp.asarray, s)


def _host_surface(fields: dict[str, float]) -> Surface:
    """A `Surface` with numpy float32 leaves (cheap to build and validate; jit accepts it)."""
    unknown = set(fields) - set(FIELDS)
    if unknown:
        raise InvalidSurfaceError(f"unknown Surface fields {sorted(unknown)}")
    return Surface(**{k: np.asarray(fields.get(k, v), np.float32) for k, v in _DEFAULTS.items()})


def _with_offset(
    fields: dict[str, float], offset_m: float | None, check: bool, limits: SurfaceLimits
) -> Surface:
    """offset_m=None centres the surface's height range over the part in [0, ELEVATION_M]."""
    if offset_m is None:
        s0 = _host_surface(fields)
        check_parameters(s0, limits)
        st = grid_stats(s0)
        offset_m = ELEVATION_M / 2 - (float(st.h_min) + float(st.h_max)) / 2
    return make_surface(check=check, limits=limits, offset_m=offset_m, **fields)


def paper_surface(*, check: bool = True) -> Surface:
    """The paper's part (Sec. IV): h = 0.02 sin(pi / 0.19 y + 0.44) + 0.02 m on 0.26 x 0.51 m,
    y measured from the part's centre (the paper does not say where y = 0 is). Range [0, 0.04] m,
    max slope 0.331, min radius of curvature 0.183 m."""
    return make_surface(
        check=check,
        offset_m=0.02,
        sin_y_amp_m=0.02,
        sin_y_wavelength_m=0.38,  # 2 pi / (pi / 0.19)
        sin_y_phase_rad=0.44,
    )


def flat(height_m: float = 0.02, *, check: bool = True) -> Surface:
    """A flat plate at height_m above the table."""
    return make_surface(check=check, offset_m=height_m)


def sinusoid(
    axis: str = "y",
    amplitude_m: float = 0.01,
    wavelength_m: float = 0.25,
    phase_rad: float = 0.0,
    offset_m: float | None = None,
    *,
    check: bool = True,
    limits: SurfaceLimits = DEFAULT_LIMITS,
) -> Surface:
    """offset + A sin(2 pi u / wavelength + phase), u = x or y (axis); ridges across the axis."""
    if axis not in ("x", "y"):
        raise InvalidSurfaceError(f"axis must be 'x' or 'y', got {axis!r}")
    fields = {
        f"sin_{axis}_amp_m": amplitude_m,
        f"sin_{axis}_wavelength_m": wavelength_m,
        f"sin_{axis}_phase_rad": phase_rad,
    }
    return _with_offset(fields, offset_m, check, limits)


def cylinder(
    convex: bool = True,
    radius_m: float = 0.2,
    half_width_m: float = 0.04,
    axis_angle_rad: float = 0.0,
    centre_m: tuple[float, float] = (0.0, 0.0),
    offset_m: float | None = None,
    *,
    check: bool = True,
    limits: SurfaceLimits = DEFAULT_LIMITS,
) -> Surface:
    """A cylindrical ridge (convex) or trough (concave) of radius_m about an axis through
    centre_m at axis_angle_rad from +x (0: axis along x, so a path along y crosses it); a circular
    arc for |d| <= half_width_m, tangent planes beyond. offset_m is the height on the axis."""
    if radius_m <= 0:
        raise InvalidSurfaceError(f"radius_m must be > 0, got {radius_m}")
    fields = {
        "cyl_kappa_1pm": (-1.0 if convex else 1.0) / radius_m,
        "cyl_axis_angle_rad": axis_angle_rad,
        "cyl_x_m": centre_m[0],
        "cyl_y_m": centre_m[1],
        "cyl_half_width_m": half_width_m,
    }
    return _with_offset(fields, offset_m, check, limits)


def bump(
    amplitude_m: float = 0.02,
    sigma_m: float = 0.05,
    centre_m: tuple[float, float] = (0.0, 0.0),
    offset_m: float | None = None,
    *,
    check: bool = True,
    limits: SurfaceLimits = DEFAULT_LIMITS,
) -> Surface:
    """A Gaussian bump amplitude_m high (radius of curvature sigma^2 / A at its top)."""
    fields = {
        "bump_amp_m": amplitude_m,
        "bump_sigma_m": sigma_m,
        "bump_x_m": centre_m[0],
        "bump_y_m": centre_m[1],
    }
    return _with_offset(fields, offset_m, check, limits)


def dip(
    depth_m: float = 0.02,
    sigma_m: float = 0.05,
    centre_m: tuple[float, float] = (0.0, 0.0),
    offset_m: float | None = None,
    *,
    check: bool = True,
    limits: SurfaceLimits = DEFAULT_LIMITS,
) -> Surface:
    """A Gaussian dip depth_m deep (a bump of amplitude -depth_m)."""
    return bump(-depth_m, sigma_m, centre_m, offset_m, check=check, limits=limits)


def saddle(
    coefficient_1pm: float = 0.8,
    centre_m: tuple[float, float] = (0.0, 0.0),
    offset_m: float | None = None,
    *,
    check: bool = True,
    limits: SurfaceLimits = DEFAULT_LIMITS,
) -> Surface:
    """offset + k (x - x_s)(y - y_s): principal curvatures +-k at the centre (directions at 45
    deg); its slope k |p - centre| and range grow to the part's corners (k <= 0.9 fits [0, 0.06] m)."""
    fields = {"saddle_coef_1pm": coefficient_1pm, "saddle_x_m": centre_m[0]}
    fields["saddle_y_m"] = centre_m[1]
    return _with_offset(fields, offset_m, check, limits)


def tilted_plane(
    dhdx: float = 0.1,
    dhdy: float = 0.05,
    offset_m: float | None = None,
    *,
    check: bool = True,
    limits: SurfaceLimits = DEFAULT_LIMITS,
) -> Surface:
    """A plane offset + dhdx x + dhdy y (offset_m: its height at the origin of S)."""
    return _with_offset({"tilt_dhdx": dhdx, "tilt_dhdy": dhdy}, offset_m, check, limits)


def step(
    height_m: float = 0.02,
    position_m: float = 0.05,
    direction_angle_rad: float = math.pi / 2,
    width_m: float = 0.0025,
    offset_m: float | None = None,
    *,
    check: bool = True,
    limits: SurfaceLimits = DEFAULT_LIMITS,
) -> Surface:
    """An edge: the surface drops by height_m when crossing the line {p . u = position_m},
    u = (cos, sin)(direction_angle_rad), along +u (default: at y = 0.05 m, dropping along +y, so
    a tool wiping along +y loses contact). Profile H (1 - tanh(d / width_m)) / 2, max slope
    H / (2 width_m); offset_m is the low side's height."""
    fields = {
        "step_height_m": height_m,
        "step_pos_m": position_m,
        "step_angle_rad": direction_angle_rad,
        "step_width_m": width_m,
    }
    return _with_offset(fields, offset_m, check, limits)


def combine(
    *surfaces: Surface,
    offset_m: float | None = None,
    check: bool = True,
    limits: SurfaceLimits = DEFAULT_LIMITS,
) -> Surface:
    """One surface with the shape terms of several single surfaces (their terms must be
    disjoint; tilts add). Their offsets are dropped: offset_m sets it as in the constructors
    (None: centre the range in [0, ELEVATION_M]). Raises InvalidSurfaceError if two of them use
    the same term."""
    amp_of = {
        "sin_x": "sin_x_amp_m",
        "sin_y": "sin_y_amp_m",
        "cyl": "cyl_kappa_1pm",
        "bump": "bump_amp_m",
        "saddle": "saddle_coef_1pm",
        "step": "step_height_m",
    }
    fields: dict[str, float] = {"tilt_dhdx": 0.0, "tilt_dhdy": 0.0}
    for s in surfaces:
        if not isinstance(s, Surface):
            raise InvalidSurfaceError(f"combine takes built-in surfaces, got {type(s).__name__}")
        f = _concrete(s)
        if any(v.shape for v in f.values()):
            raise InvalidSurfaceError("combine takes single surfaces, not batches")
        for name in ("tilt_dhdx", "tilt_dhdy"):
            fields[name] += float(f[name])
        for prefix, amp in amp_of.items():
            if f[amp] == 0:
                continue
            if fields.get(amp, 0.0) != 0:
                raise InvalidSurfaceError(f"two surfaces use the {prefix} term")
            for name in FIELDS:
                if name.startswith(prefix + "_"):
                    fields[name] = float(f[name])
    return _with_offset(fields, offset_m, check, limits)


def stack(surfaces: list[AnySurface] | tuple[AnySurface, ...]) -> AnySurface:
    """Stack single surfaces into one surface with a leading batch axis (n,) (every leaf:
    `Surface` fields, a `GridSurface`'s coefficients, a `FunctionSurface`'s offset and
    params). They must be of one type with the same static part (the same grid geometry,
    the same function)."""
    if not surfaces:
        raise InvalidSurfaceError("stack needs at least one surface")
    defs = {jax.tree.structure(x) for x in surfaces}
    if len(defs) != 1 or not all(is_surface(x) for x in surfaces):
        raise InvalidSurfaceError(
            "stack takes surfaces of one type with the same static part (grid geometry, "
            f"function): got {sorted({type(x).__name__ for x in surfaces})}, {len(defs)} forms"
        )
    if any(isinstance(a, jax.core.Tracer) for a in jax.tree.leaves(surfaces)):
        return jax.tree.map(lambda *a: jnp.stack(a), *surfaces)
    return jax.tree.map(lambda *a: jnp.asarray(np.stack(a)), *surfaces)  # one transfer a field


def unstack(s: Surface) -> list[Surface]:
    """The single surfaces of a batch (inverse of `stack`)."""
    if len(s.batch_shape) != 1:
        raise InvalidSurfaceError(f"unstack takes a batch (fields (n,)), got {s.batch_shape}")
    (n,) = s.batch_shape
    return [jax.tree.map(lambda a, i=i: a[i], s) for i in range(n)]


def _is_batch(s: object) -> bool:
    return is_surface(s) and len(s.batch_shape) == 1


def as_batch(surfaces: Surface | Sequence[Surface], where: str = "surfaces") -> Surface:
    """Several surfaces as one stacked `Surface` (fields (n,)): a list or tuple of single
    surfaces is stacked (`stack`), a stacked Surface is returned as it is. For the functions
    that take several surfaces (`experiment.run_batch`, `batch.envs_from_surfaces`), so a
    list and its stack give the same result. Raises InvalidSurfaceError naming `where` for
    a single unstacked surface, an empty list, or anything else."""
    if _is_batch(surfaces):
        return surfaces
    return stack(as_list(surfaces, where))


def as_list(surfaces: Surface | Sequence[Surface], where: str = "surfaces") -> list[Surface]:
    """Several surfaces as a list of single surfaces (`unstack` of a stacked Surface; a
    list or tuple of single surfaces as it is). Errors as `as_batch`."""
    if _is_batch(surfaces):
        return unstack(surfaces)
    if is_surface(surfaces):
        raise InvalidSurfaceError(
            f"{where} takes several surfaces: a list of Surface or one stacked Surface (fields "
            f"(n,), `scenes.stack`), got a single surface (batch shape {surfaces.batch_shape})"
        )
    if not isinstance(surfaces, list | tuple) or not surfaces:
        raise InvalidSurfaceError(
            f"{where} takes a non-empty list of Surface or a stacked Surface, got "
            f"{type(surfaces).__name__}"
        )
    bad = [i for i, x in enumerate(surfaces) if not is_surface(x) or x.batch_shape]
    if bad:
        raise InvalidSurfaceError(f"{where}: items {bad} are not single (unstacked) surfaces")
    return list(surfaces)


# ----------------------------------------------------------------------------------------------
# A user's own surface: from a JAX height function or from a height grid (docs/surfaces.md).


def from_function(
    fn: Callable[..., jax.Array],
    *,
    params: Any = None,
    offset_m: float = 0.0,
    check: bool = True,
    limits: SurfaceLimits = DEFAULT_LIMITS,
) -> FunctionSurface:
    """A `FunctionSurface` h(x, y) = offset_m + fn(x, y) (or fn(x, y, params)), m, (x, y) in
    S, m (the part's centre at the origin, axes of the base frame, heights above the table).

    fn: a JAX function of one point returning its height (scalar, m), twice differentiable:
      normals and curvatures are its autodiff gradient and Hessian. It is part of the jit
      cache key (define it once, not in a loop). params: None or a pytree of arrays (one
      surface; `stack` several for a batch). check: validated against `limits` on the
      validation grid (heights in [0, ELEVATION_M], slope, radius of curvature, finite),
      raising InvalidSurfaceError; check=False skips it (needed when params are traced).
    """
    if not callable(fn):
        raise InvalidSurfaceError(f"fn must be a callable h(x, y) -> m, got {fn!r}")
    s = FunctionSurface(offset_m=jnp.asarray(offset_m, default_float()), params=params, fn=fn)
    if check:
        validate(s, limits)
    return s


def _spline_matrix(n: int) -> np.ndarray:
    """(n + 2, n) float64: the cubic B-spline coefficients of the not-a-knot spline through
    n >= 4 uniform samples are this times the samples (the interpolation rows
    (c_{k-1} + 4 c_k + c_{k+1}) / 6 = h_k, and a continuous third derivative at the second and
    the second-to-last sample)."""
    return _spline_matrix_cached(int(n)).copy()


@functools.lru_cache(maxsize=32)
def _spline_matrix_cached(n: int) -> np.ndarray:
    A = np.zeros((n + 2, n + 2))
    for k in range(n):
        A[k, k : k + 3] = (1 / 6, 4 / 6, 1 / 6)
    A[n, 0:5] = (-1, 4, -6, 4, -1)
    A[n + 1, n - 3 : n + 2] = (-1, 4, -6, 4, -1)
    return np.linalg.inv(A)[:, :n]


GRID_MIN_SAMPLES = 4  # per axis: the not-a-knot spline needs 4


def from_grid(
    heights_m: Any,
    *,
    x0_m: float | None = None,
    y0_m: float | None = None,
    dx_m: float | None = None,
    dy_m: float | None = None,
    check: bool = True,
    limits: SurfaceLimits = DEFAULT_LIMITS,
) -> GridSurface:
    """A `GridSurface` through heights on a regular grid (e.g. a scan), m above the table.

    heights_m: (ny, nx), row i at y = y0_m + i dy_m, column j at x = x0_m + j dx_m (S, m); or
      (n, ny, nx) for a batch on one grid. ny, nx >= 4. Defaults: the shared height-field
      grid (`grid.NROW` x `grid.NCOL` over the part's footprint, 8.1 mm apart), so
      `from_grid(heights.reshape(NROW, NCOL))` takes a surface's `hfield_data` layout.
    The grid must cover the part's footprint (|x| <= SIZE_X_M / 2, |y| <= SIZE_Y_M / 2):
    the robot, its camera and the height field reach all of it. The surface is the C2 cubic
    spline through the samples (B-spline, not-a-knot ends): continuous normals and
    curvatures; its error against a smooth surface the grid samples is about
    (5/384) h^4 |d^4h| in height, h^3/24 |d^4h| in slope, (3/8) h^2 |d^4h| in curvature
    (h the spacing, docs/surfaces.md). check: validated as `validate` (heights in
    [0, ELEVATION_M], slope, radius of curvature) after the form (`_check_user`); check=False
    for traced heights (the spline's coefficients are then computed in JAX).
    """
    traced = isinstance(heights_m, jax.core.Tracer)
    h = heights_m if traced else np.asarray(heights_m, dtype=np.float64)
    shape = tuple(np.shape(h))
    if len(shape) not in (2, 3):
        raise InvalidSurfaceError(f"heights_m must be (ny, nx) or (n, ny, nx), got shape {shape}")
    ny, nx = shape[-2:]
    if ny < GRID_MIN_SAMPLES or nx < GRID_MIN_SAMPLES:
        raise InvalidSurfaceError(
            f"heights_m needs at least {GRID_MIN_SAMPLES} x {GRID_MIN_SAMPLES} samples (ny, nx), "
            f"got {ny} x {nx}"
        )
    if not traced and not np.all(np.isfinite(h)):
        bad = np.argwhere(~np.isfinite(h))
        raise InvalidSurfaceError(
            f"heights_m has {len(bad)} non-finite value(s) (NaN or inf), first at index "
            f"{tuple(int(v) for v in bad[0])}: fill the scan's holes before building a surface"
        )
    default = dx_m is None and dy_m is None and x0_m is None and y0_m is None
    if default and (ny, nx) != (NROW, NCOL):
        raise InvalidSurfaceError(
            f"heights_m of shape ({ny}, {nx}) needs its geometry (x0_m, y0_m, dx_m, dy_m); "
            f"without it the shared grid ({NROW}, {NCOL}) is assumed"
        )
    dx = SIZE_X_M / (NCOL - 1) if dx_m is None else dx_m
    dy = SIZE_Y_M / (NROW - 1) if dy_m is None else dy_m
    x0 = float(X_GRID_M[0]) if x0_m is None else x0_m
    y0 = float(Y_GRID_M[0]) if y0_m is None else y0_m
    for name, v in (("dx_m", dx), ("dy_m", dy), ("x0_m", x0), ("y0_m", y0)):
        if (
            isinstance(v, bool)
            or not isinstance(v, int | float | np.floating)
            or not (math.isfinite(v))
        ):
            raise InvalidSurfaceError(f"{name} must be a finite number (m), got {v!r}")
    if not (dx > 0 and dy > 0):
        raise InvalidSurfaceError(f"dx_m and dy_m must be > 0, got {dx}, {dy}")
    Ry, Rx = _spline_matrix(ny), _spline_matrix(nx)
    if traced:
        f = default_float()
        coef = jnp.einsum("ai,...ij,bj->...ab", jnp.asarray(Ry, f), h.astype(f), jnp.asarray(Rx, f))
    else:
        coef = jnp.asarray(np.einsum("ai,...ij,bj->...ab", Ry, h, Rx), default_float())
    s = GridSurface(coef_m=coef, x0_m=float(x0), y0_m=float(y0), dx_m=float(dx), dy_m=float(dy))
    if check:
        validate(s, limits)
    return s


def grid_heights(s: GridSurface) -> jax.Array:
    """The samples a `GridSurface` interpolates, (ny, nx) m (or (n, ny, nx)): the spline at
    its grid nodes (the heights it was built from, to float rounding)."""
    ny, nx = s.grid_shape
    Wy, Wx = _node_weights(ny), _node_weights(nx)
    c = s.coef_m
    return jnp.einsum("ia,...ab,jb->...ij", jnp.asarray(Wy, c.dtype), c, jnp.asarray(Wx, c.dtype))


def _node_weights(n: int) -> np.ndarray:
    """(n, n + 2): the spline's values at its n nodes from its coefficients."""
    W = np.zeros((n, n + 2))
    for k in range(n):
        W[k, k : k + 3] = (1 / 6, 4 / 6, 1 / 6)
    return W


_REACH_TOL_M = 1e-9  # float rounding of a grid's extent


def _check_user(s: FunctionSurface | GridSurface) -> None:
    """The form of a user's surface, before any limit: a GridSurface's coefficients finite
    and its grid (>= 4 x 4, spacing > 0) covering the part's footprint; a FunctionSurface's
    function callable, offset finite, and one point's height a finite scalar."""
    if isinstance(s, GridSurface):
        c = s.coef_m
        if isinstance(c, jax.core.Tracer):
            raise InvalidSurfaceError(
                "cannot validate a surface with traced parameters; build it outside jit/vmap "
                "or pass check=False"
            )
        ny, nx = s.grid_shape
        if c.ndim not in (2, 3) or ny < GRID_MIN_SAMPLES or nx < GRID_MIN_SAMPLES:
            raise InvalidSurfaceError(
                f"GridSurface coefficients of shape {c.shape}: build it with from_grid"
            )
        if not np.all(np.isfinite(np.asarray(c))):
            raise InvalidSurfaceError("GridSurface coefficients are not finite")
        x1, y1 = s.x0_m + (nx - 1) * s.dx_m, s.y0_m + (ny - 1) * s.dy_m
        need_x, need_y = (
            (float(X_GRID_M[0]), float(X_GRID_M[-1])),
            (float(Y_GRID_M[0]), float(Y_GRID_M[-1])),
        )
        if (s.x0_m > need_x[0] + _REACH_TOL_M or x1 < need_x[1] - _REACH_TOL_M
                or s.y0_m > need_y[0] + _REACH_TOL_M or y1 < need_y[1] - _REACH_TOL_M):  # fmt: skip
            raise InvalidSurfaceError(
                f"the grid covers x in [{s.x0_m:.4f}, {x1:.4f}], y in [{s.y0_m:.4f}, {y1:.4f}] m "
                f"of S; it must cover the part's footprint x in [{need_x[0]:.4f}, "
                f"{need_x[1]:.4f}], y in [{need_y[0]:.4f}, {need_y[1]:.4f}] m (out of reach "
                "otherwise: the tool, the camera and the height field reach all of it)"
            )
        return
    if isinstance(s, FunctionSurface):
        if not callable(s.fn):
            raise InvalidSurfaceError(f"FunctionSurface.fn must be callable, got {s.fn!r}")
        leaves = jax.tree.leaves((s.offset_m, s.params))
        if any(isinstance(a, jax.core.Tracer) for a in leaves):
            raise InvalidSurfaceError(
                "cannot validate a surface with traced parameters; build it outside jit/vmap "
                "or pass check=False"
            )
        if not np.all(np.isfinite(np.asarray(s.offset_m))):
            raise InvalidSurfaceError(f"offset_m is not finite: {s.offset_m}")
        one = s if not s.batch_shape else jax.tree.map(lambda a: a[0], s)
        try:
            h = jax.eval_shape(one.fn, jnp.zeros(()), jnp.zeros(()), *(
                () if one.params is None else (one.params,)))  # fmt: skip
        except Exception as e:  # the user's function: any error it raises, said as ours
            raise InvalidSurfaceError(
                f"fn(x, y) fails on one point: {type(e).__name__}: {e}"
            ) from e
        if getattr(h, "shape", None) != ():
            raise InvalidSurfaceError(
                f"fn(x, y) must return one height (a scalar) for one point, got shape "
                f"{getattr(h, 'shape', type(h).__name__)}"
            )
        return
    raise InvalidSurfaceError(f"not a surface: {type(s).__name__}")
