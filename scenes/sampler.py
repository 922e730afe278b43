"""A seedable sampler of random rigid curvatures within stated physical limits.

Each sample draws one kind (uniformly among `kinds`), its shape parameters from the ranges below,
and is kept only if it passes `surfaces.validate` with the limits (heights in [0, ELEVATION_M],
smooth-part slope <= 0.45, radius of curvature >= 0.08 m, feature centres in |x| <= 0.10 m,
|y| <= 0.20 m of S) on the validation grid; otherwise it is redrawn. The offset is drawn last,
uniformly among those that keep the surface within [MARGIN_M, ELEVATION_M - MARGIN_M].

Deterministic given the key: sample i uses a numpy generator seeded by (key data, i), so it does
not depend on n (the first m of n samples equal `sample_surfaces(key, m)`).

Sampling by kind: `sample_surfaces(key, n_per_kind=m, kinds=...)` (or `stratified=True` with
n) gives the kinds in turn, m of each; the j-th sample of a kind is seeded by (key data, the
kind, j), so it does not depend on the other kinds asked for. In JAX:
`stratified_batch_keys` then `sample_surfaces_batched(keys, kinds=..., kind=...)`, and
`BatchConfig(stratify=True)` for a batched evaluation.

`sample_surfaces_batched` is the same sampler in JAX for a whole batch at once (one key per
sample, vectorised rejection, validation on the same grid in JAX); batched evaluation uses it.
Its random stream is JAX's: it draws other samples than `sample_surfaces` from the same
distributions.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np

from .grid import ELEVATION_M
from .surfaces import (
    _DEFAULTS,
    DEFAULT_LIMITS,
    FIELDS,
    InvalidSurfaceError,
    Surface,
    SurfaceLimits,
    _host_surface,
    grid_stats,
    stack,
    validate,
)

KINDS = (
    "flat",
    "sinusoid_x",
    "sinusoid_y",
    "cylinder_convex",
    "cylinder_concave",
    "bump",
    "dip",
    "saddle",
    "tilted_plane",
    "step",
    "mixed",  # two distinct smooth terms summed (e.g. sinusoid + bump)
)
MARGIN_M = 0.003  # kept between the surface and both ends of [0, ELEVATION_M]
MAX_ATTEMPTS = 200  # redraws per sample before giving up (acceptance is far above 1 %)

# Parameter ranges (uniform), m / rad / 1/m; rejection enforces the limits on top of them.
SIN_AMP_M = (0.004, 0.02)
SIN_WAVELENGTH_M = (0.12, 0.5)
CYL_RADIUS_M = (0.08, 0.4)
CYL_HALF_WIDTH_M = (0.02, 0.1)
BUMP_AMP_M = (0.005, 0.03)
BUMP_SIGMA_M = (0.03, 0.08)
SADDLE_COEF_1PM = (0.3, 1.0)
TILT_DHDX = (-0.2, 0.2)
TILT_DHDY = (-0.1, 0.1)
STEP_HEIGHT_M = (0.008, 0.03)
STEP_WIDTH_M = (0.002, 0.003)
_SMOOTH_COMPONENTS = ("sinusoid_x", "sinusoid_y", "cylinder", "bump", "saddle", "tilted_plane")


def _centre(rng: np.random.Generator, limits: SurfaceLimits) -> tuple[float, float]:
    return (
        rng.uniform(-limits.feature_half_x_m, limits.feature_half_x_m),
        rng.uniform(-limits.feature_half_y_m, limits.feature_half_y_m),
    )


def _shape_fields(
    kind: str, rng: np.random.Generator, limits: SurfaceLimits, scale: float = 1.0
) -> dict[str, float]:
    """Shape parameters of one kind, without the offset; `scale` shrinks amplitudes (mixed)."""
    if kind == "flat":
        return {}
    if kind in ("sinusoid_x", "sinusoid_y"):
        a = kind[-1]
        return {
            f"sin_{a}_amp_m": scale * rng.uniform(*SIN_AMP_M),
            f"sin_{a}_wavelength_m": rng.uniform(*SIN_WAVELENGTH_M),
            f"sin_{a}_phase_rad": rng.uniform(0, 2 * math.pi),
        }
    if kind in ("cylinder", "cylinder_convex", "cylinder_concave"):
        convex = {"cylinder": rng.random() < 0.5, "cylinder_convex": True}.get(kind, False)
        radius = rng.uniform(*CYL_RADIUS_M) / scale
        # Widest arc whose rim slope kappa w / sqrt(1 - (kappa w)^2) is within max_slope.
        s = limits.max_slope
        w_max = min(CYL_HALF_WIDTH_M[1], radius * s / math.sqrt(1 + s**2))
        x, y = _centre(rng, limits)
        return {
            "cyl_kappa_1pm": (-1.0 if convex else 1.0) / radius,
            "cyl_axis_angle_rad": rng.uniform(0, math.pi),
            "cyl_x_m": x,
            "cyl_y_m": y,
            "cyl_half_width_m": rng.uniform(min(CYL_HALF_WIDTH_M[0], w_max), w_max),
        }
    if kind in ("bump", "dip"):
        sign = 1.0 if kind == "bump" else -1.0
        if scale != 1.0:
            sign = 1.0 if rng.random() < 0.5 else -1.0
        x, y = _centre(rng, limits)
        return {
            "bump_amp_m": sign * scale * rng.uniform(*BUMP_AMP_M),
            "bump_sigma_m": rng.uniform(*BUMP_SIGMA_M),
            "bump_x_m": x,
            "bump_y_m": y,
        }
    if kind == "saddle":
        x, y = _centre(rng, limits)
        sign = 1.0 if rng.random() < 0.5 else -1.0
        return {
            "saddle_coef_1pm": sign * scale * rng.uniform(*SADDLE_COEF_1PM),
            "saddle_x_m": x,
            "saddle_y_m": y,
        }
    if kind == "tilted_plane":
        return {
            "tilt_dhdx": scale * rng.uniform(*TILT_DHDX),
            "tilt_dhdy": scale * rng.uniform(*TILT_DHDY),
        }
    if kind == "step":
        angle = rng.uniform(0, 2 * math.pi)
        # Foot point pos * u inside the feature box.
        u = np.array([math.cos(angle), math.sin(angle)])
        box = np.array([limits.feature_half_x_m, limits.feature_half_y_m])
        pos_max = float(np.min(box / np.maximum(np.abs(u), 1e-9)))
        return {
            "step_height_m": rng.uniform(*STEP_HEIGHT_M),
            "step_pos_m": rng.uniform(-pos_max, pos_max),
            "step_angle_rad": angle,
            "step_width_m": rng.uniform(*STEP_WIDTH_M),
        }
    if kind == "mixed":
        first, second = rng.choice(len(_SMOOTH_COMPONENTS), size=2, replace=False)
        fields = _shape_fields(_SMOOTH_COMPONENTS[first], rng, limits, scale=0.6)
        fields.update(_shape_fields(_SMOOTH_COMPONENTS[second], rng, limits, scale=0.6))
        return fields
    raise InvalidSurfaceError(f"unknown surface kind {kind!r}; known: {KINDS}")


def _try_sample(kind: str, rng: np.random.Generator, limits: SurfaceLimits) -> Surface | None:
    s0 = _host_surface(_shape_fields(kind, rng, limits))
    st = grid_stats(s0)
    lo, hi = float(st.h_min), float(st.h_max)
    room = ELEVATION_M - 2 * MARGIN_M - (hi - lo)
    if room < 0:
        return None
    offset = MARGIN_M - lo + rng.uniform(0, room)
    s = s0.replace(offset_m=s0.offset_m + np.float32(offset))
    try:
        return validate(s, limits)
    except InvalidSurfaceError:
        return None


def _key_entropy(key: jax.Array) -> list[int]:
    data = np.asarray(jax.random.key_data(key), dtype=np.uint32).ravel()
    return [int(v) for v in data]


def _check_kinds(
    kinds: tuple[str, ...] | list[str] | None, distinct: bool = True
) -> tuple[str, ...]:
    """kinds as a tuple (None: `KINDS`). Random kinds may repeat a name (it is drawn more
    often); stratified kinds must be distinct (a repeat would repeat its samples)."""
    kinds = KINDS if kinds is None else tuple(kinds)
    if not kinds:
        raise InvalidSurfaceError("kinds must not be empty")
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        raise InvalidSurfaceError(f"unknown surface kinds {bad}; known: {KINDS}")
    if distinct and len(set(kinds)) != len(kinds):
        raise InvalidSurfaceError(f"stratified kinds must be distinct, got {kinds}")
    return kinds


def _count(name: str, v: object) -> int:
    if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
        raise InvalidSurfaceError(f"{name} must be an int >= 1, got {v!r}")
    return int(v)


def stratified_kinds(n: int, kinds: tuple[str, ...] | list[str] | None = None) -> tuple[str, ...]:
    """The kind of each of n stratified samples: `kinds` (default `KINDS`) in turn, sample i
    of kind kinds[i % len(kinds)], so the first m * len(kinds) samples hold m of each."""
    kinds = _check_kinds(kinds)
    return tuple(kinds[i % len(kinds)] for i in range(_count("n", n)))


def sample_surfaces(
    key: jax.Array,
    n: int | None = None,
    *,
    kinds: tuple[str, ...] | list[str] | None = None,
    n_per_kind: int | None = None,
    stratified: bool = False,
    limits: SurfaceLimits = DEFAULT_LIMITS,
    return_kinds: bool = False,
) -> Surface | tuple[Surface, tuple[str, ...]]:
    """Random surfaces (a batched `Surface`, fields (n,)), each verified against `limits` on
    the validation grid (rejection), deterministic given `key`.

    kinds: the kinds drawn (default: all `KINDS`; distinct when stratified).
    Random kinds (default): each sample's kind uniform among `kinds`; sample i depends on
      (key, i) alone, so the first m of n samples equal `sample_surfaces(key, m)`.
    stratified=True: sample i is of kind kinds[i % len(kinds)] (`stratified_kinds`), the
      j-th of its kind (j = i // len(kinds)), drawn from (key, the kind, j) alone: the j-th
      bump is the same whichever other kinds are asked for, in any order, and however many.
    n_per_kind=m (instead of n): m of each kind, stratified (n = m len(kinds), in the order
      above: kinds[0], kinds[1], ..., kinds[0], ...).
    return_kinds: also the kind name of each sample (tuple of n str).
    """
    if (n is None) == (n_per_kind is None):
        raise InvalidSurfaceError(f"give n or n_per_kind (one of them), got {n=}, {n_per_kind=}")
    if not isinstance(stratified, bool):
        raise InvalidSurfaceError(f"stratified must be a bool, got {stratified!r}")
    stratified = stratified or n_per_kind is not None
    kinds = _check_kinds(kinds, distinct=stratified)
    if n_per_kind is not None:
        n = _count("n_per_kind", n_per_kind) * len(kinds)
    n = _count("n", n)
    entropy = _key_entropy(key)
    out, names = [], []
    for i in range(n):
        if stratified:
            kind = kinds[i % len(kinds)]
            spawn = (1, KINDS.index(kind), i // len(kinds))  # (key, kind, j): 3 entries
            rng = np.random.default_rng(np.random.SeedSequence(entropy, spawn_key=spawn))
        else:  # the original stream: (key, i), the kind its first draw
            rng = np.random.default_rng(np.random.SeedSequence(entropy, spawn_key=(i,)))
            kind = kinds[int(rng.integers(len(kinds)))]
        for _ in range(MAX_ATTEMPTS):
            s = _try_sample(kind, rng, limits)
            if s is not None:
                break
        else:
            raise InvalidSurfaceError(
                f"no {kind!r} surface within {limits} after {MAX_ATTEMPTS} draws"
            )
        out.append(s)
        names.append(kind)
    batch = stack(out)
    return (batch, tuple(names)) if return_kinds else batch


# ----------------------------------------------------------------------------------------------
# The batched sampler: the same kinds, ranges and limits in JAX, for a whole batch at once.
#
# Its random stream is JAX's, not numpy's: for the same key it draws other surfaces than
# `sample_surfaces` (same distributions, tested). Each environment has its own key (its
# surfaces depend on that key alone); rejection is vectorised: attempt a of every environment
# draws from fold_in(fold_in(key, 1), a), and each keeps its first valid attempt (after
# max_attempts, the last draw, flagged invalid). Which pass of the loop draws an attempt
# depends on the batch; what it draws does not, so a result never depends on the batch.

MAX_ATTEMPTS_BATCHED = 32  # lowest acceptance (cylinders, saddles) ~0.35: 0.65^32 = 1e-6 missed
_N_U = 8  # uniforms per component draw
_FIELD_INDEX = {name: i for i, name in enumerate(FIELDS)}
_DEFAULT_VECTOR = np.asarray([_DEFAULTS[f] for f in FIELDS], np.float32)
# The fields each smooth component of "mixed" sets (disjoint across components).
_OWNED = {
    "sinusoid_x": ("sin_x_",),
    "sinusoid_y": ("sin_y_",),
    "cylinder": ("cyl_",),
    "bump": ("bump_",),
    "saddle": ("saddle_",),
    "tilted_plane": ("tilt_",),
}


def _lerp(u: jax.Array, lo_hi: tuple[float, float] | tuple[jax.Array, jax.Array]) -> jax.Array:
    return lo_hi[0] + u * (lo_hi[1] - lo_hi[0])


def _centre_jax(u0: jax.Array, u1: jax.Array, limits: SurfaceLimits) -> tuple[jax.Array, jax.Array]:
    bx, by = limits.feature_half_x_m, limits.feature_half_y_m
    return _lerp(u0, (-bx, bx)), _lerp(u1, (-by, by))


def _shape_fields_jax(
    kind: str, u: jax.Array, limits: SurfaceLimits, scale: float = 1.0
) -> dict[str, jax.Array]:
    """`_shape_fields` of one kind from the uniforms u (_N_U,) in [0, 1) (same ranges)."""
    if kind == "flat":
        return {}
    if kind in ("sinusoid_x", "sinusoid_y"):
        a = kind[-1]
        return {
            f"sin_{a}_amp_m": scale * _lerp(u[0], SIN_AMP_M),
            f"sin_{a}_wavelength_m": _lerp(u[1], SIN_WAVELENGTH_M),
            f"sin_{a}_phase_rad": 2 * math.pi * u[2],
        }
    if kind in ("cylinder", "cylinder_convex", "cylinder_concave"):
        convex = {"cylinder": u[5] < 0.5, "cylinder_convex": True, "cylinder_concave": False}[kind]
        radius = _lerp(u[0], CYL_RADIUS_M) / scale
        s = limits.max_slope
        w_max = jnp.minimum(CYL_HALF_WIDTH_M[1], radius * s / math.sqrt(1 + s**2))
        x, y = _centre_jax(u[2], u[3], limits)
        return {
            "cyl_kappa_1pm": jnp.where(convex, -1.0, 1.0) / radius,
            "cyl_axis_angle_rad": math.pi * u[1],
            "cyl_x_m": x,
            "cyl_y_m": y,
            "cyl_half_width_m": _lerp(u[4], (jnp.minimum(CYL_HALF_WIDTH_M[0], w_max), w_max)),
        }
    if kind in ("bump", "dip"):
        sign = 1.0 if kind == "bump" else -1.0
        if scale != 1.0:
            sign = jnp.where(u[5] < 0.5, 1.0, -1.0)
        x, y = _centre_jax(u[2], u[3], limits)
        return {
            "bump_amp_m": sign * scale * _lerp(u[0], BUMP_AMP_M),
            "bump_sigma_m": _lerp(u[1], BUMP_SIGMA_M),
            "bump_x_m": x,
            "bump_y_m": y,
        }
    if kind == "saddle":
        x, y = _centre_jax(u[2], u[3], limits)
        sign = jnp.where(u[5] < 0.5, 1.0, -1.0)
        return {
            "saddle_coef_1pm": sign * scale * _lerp(u[0], SADDLE_COEF_1PM),
            "saddle_x_m": x,
            "saddle_y_m": y,
        }
    if kind == "tilted_plane":
        return {
            "tilt_dhdx": scale * _lerp(u[0], TILT_DHDX),
            "tilt_dhdy": scale * _lerp(u[1], TILT_DHDY),
        }
    if kind == "step":
        angle = 2 * math.pi * u[0]
        box = jnp.asarray([limits.feature_half_x_m, limits.feature_half_y_m], jnp.float32)
        dirn = jnp.stack([jnp.cos(angle), jnp.sin(angle)])
        pos_max = jnp.min(box / jnp.maximum(jnp.abs(dirn), 1e-9))
        return {
            "step_height_m": _lerp(u[1], STEP_HEIGHT_M),
            "step_pos_m": _lerp(u[2], (-pos_max, pos_max)),
            "step_angle_rad": angle,
            "step_width_m": _lerp(u[3], STEP_WIDTH_M),
        }
    raise InvalidSurfaceError(f"unknown surface kind {kind!r}; known: {KINDS}")


def _vector(fields: dict[str, jax.Array]) -> jax.Array:
    """The fields as one (len(FIELDS),) vector, defaults where not given."""
    v = jnp.asarray(_DEFAULT_VECTOR)
    for name, x in fields.items():
        v = v.at[_FIELD_INDEX[name]].set(x)
    return v


def _mixed_vector(u1: jax.Array, u2: jax.Array, pick: jax.Array, limits: SurfaceLimits):
    """Two distinct smooth components at scale 0.6 (as `_shape_fields("mixed")`)."""
    n = len(_SMOOTH_COMPONENTS)
    first = jnp.minimum((pick[0] * n).astype(jnp.int32), n - 1)
    second = (first + 1 + jnp.minimum((pick[1] * (n - 1)).astype(jnp.int32), n - 2)) % n
    v = jnp.asarray(_DEFAULT_VECTOR)
    for c, name in enumerate(_SMOOTH_COMPONENTS):
        owned = np.asarray([f.startswith(_OWNED[name]) for f in FIELDS])
        for which, u in ((first, u1), (second, u2)):
            vc = _vector(_shape_fields_jax(name, u, limits, scale=0.6))
            v = jnp.where(owned & (which == c), vc, v)
    return v


def _surface(v: jax.Array) -> Surface:
    return Surface(**{name: v[i] for i, name in enumerate(FIELDS)})


def parameters_ok(s: Surface, limits: SurfaceLimits = DEFAULT_LIMITS) -> jax.Array:
    """`surfaces.check_parameters` as a jittable boolean (one surface; vmap for a batch)."""
    f = {name: getattr(s, name) for name in FIELDS}
    ok = jnp.all(jnp.stack([jnp.isfinite(v) for v in f.values()]))
    ok &= (f["sin_x_wavelength_m"] > 0) & (f["sin_y_wavelength_m"] > 0) & (f["bump_sigma_m"] > 0)
    ok &= (f["cyl_half_width_m"] >= 0) & (f["step_width_m"] >= limits.min_step_width_m)
    ok &= jnp.abs(f["cyl_kappa_1pm"] * f["cyl_half_width_m"]) < 1
    ok &= jnp.abs(f["cyl_kappa_1pm"]) <= 1 / limits.min_radius_m
    ok &= jnp.abs(f["step_height_m"]) <= ELEVATION_M
    bx, by = limits.feature_half_x_m, limits.feature_half_y_m
    angle = f["step_angle_rad"]
    features = (
        (f["cyl_kappa_1pm"], f["cyl_x_m"], f["cyl_y_m"]),
        (f["bump_amp_m"], f["bump_x_m"], f["bump_y_m"]),
        (f["saddle_coef_1pm"], f["saddle_x_m"], f["saddle_y_m"]),
        (f["step_height_m"], f["step_pos_m"] * jnp.cos(angle), f["step_pos_m"] * jnp.sin(angle)),
    )
    for amp, x, y in features:
        ok &= (amp == 0) | ((jnp.abs(x) <= bx) & (jnp.abs(y) <= by))
    return ok


def _attempt(key: jax.Array, kind: jax.Array, kinds: tuple[str, ...], limits: SurfaceLimits):
    """One draw for one environment: (surface vector with its offset, valid) (`_try_sample`)."""
    u = jax.random.uniform(key, (3, _N_U), jnp.float32)
    table = []
    for k in kinds:
        if k == "mixed":
            table.append(_mixed_vector(u[0], u[1], u[2, 1:3], limits))
        else:
            table.append(_vector(_shape_fields_jax(k, u[0], limits)))
    v0 = jnp.stack(table)[kind]
    s0 = _surface(v0)
    st = grid_stats(s0)
    room = ELEVATION_M - 2 * MARGIN_M - (st.h_max - st.h_min)
    offset = MARGIN_M - st.h_min + u[2, 0] * jnp.maximum(room, 0.0)
    tol = limits.height_tol_m
    valid = (room >= 0) & parameters_ok(s0, limits)
    valid &= (st.h_min + offset >= -tol) & (st.h_max + offset <= ELEVATION_M + tol)
    valid &= st.max_slope <= limits.max_slope
    valid &= st.max_abs_curvature <= 1 / limits.min_radius_m
    v = v0.at[_FIELD_INDEX["offset_m"]].add(offset)
    return v, valid


def stratified_batch_keys(
    key: jax.Array,
    n: int | None = None,
    *,
    n_per_kind: int | None = None,
    kinds: tuple[str, ...] | list[str] | None = None,
) -> tuple[jax.Array, jax.Array]:
    """(keys (n, 2) uint32, kind (n,) int32 index into `kinds`) of n stratified samples for
    `sample_surfaces_batched(keys, kinds=kinds, kind=kind)`: sample i of kind kinds[i % K]
    (K = len(kinds), distinct; default `KINDS`), the j-th of its kind (j = i // K), its key
    fold_in(fold_in(key, KINDS.index(kind)), j), so that the j-th sample of a kind depends on
    (key, kind, j) alone. n_per_kind=m instead of n: n = m K. key: a raw (2,) uint32 key
    (`jax.random.PRNGKey`)."""
    if (n is None) == (n_per_kind is None):
        raise InvalidSurfaceError(f"give n or n_per_kind (one of them), got {n=}, {n_per_kind=}")
    kinds = _check_kinds(kinds)
    n = _count("n", n) if n_per_kind is None else _count("n_per_kind", n_per_kind) * len(kinds)
    i = np.arange(n)
    kind = i % len(kinds)
    global_kind = np.asarray([KINDS.index(k) for k in kinds])[kind]
    fold = jax.vmap(lambda c, j: jax.random.fold_in(jax.random.fold_in(key, c), j))
    return fold(jnp.asarray(global_kind), jnp.asarray(i // len(kinds))), jnp.asarray(
        kind, jnp.int32
    )


def sample_surfaces_batched(
    keys: jax.Array,
    *,
    kinds: tuple[str, ...] | list[str] | None = None,
    kind: jax.Array | None = None,
    limits: SurfaceLimits = DEFAULT_LIMITS,
    max_attempts: int = MAX_ATTEMPTS_BATCHED,
) -> tuple[Surface, jax.Array, jax.Array, jax.Array]:
    """One random surface per key, batched in JAX (jittable; see the comment above).

    keys: (n, 2) uint32, one per environment. Returns (surfaces with fields (n,), kind (n,)
    int32 index into `kinds`, valid (n,) bool, attempts (n,) int32: the attempt that gave it,
    1-based). kind None: each kind drawn from fold_in(key, 0), uniformly among `kinds`
    (default `KINDS`); kind (n,) int32 index into `kinds`: those kinds (sampling by kind:
    `stratified_batch_keys`, or `jnp.arange(n) % len(kinds)`). The shape parameters and the
    offset as in `sample_surfaces`, validated against `limits` on the validation grid
    (`grid_stats`) and `parameters_ok`, in JAX. valid False: no attempt of max_attempts
    passed (the row keeps the last draw; flag it).
    """
    kinds = KINDS if kinds is None else tuple(kinds)
    if not kinds or any(k not in KINDS for k in kinds):
        raise InvalidSurfaceError(f"kinds must be a non-empty subset of {KINDS}, got {kinds}")
    if isinstance(max_attempts, bool) or not isinstance(max_attempts, int) or max_attempts < 1:
        raise InvalidSurfaceError(f"max_attempts must be an int >= 1, got {max_attempts!r}")
    keys = jnp.asarray(keys)
    n = keys.shape[0]
    if kind is None:
        kind = jax.vmap(lambda k: jax.random.randint(jax.random.fold_in(k, 0), (), 0, len(kinds)))(
            keys
        ).astype(jnp.int32)
    else:
        if jnp.shape(kind) != (n,):
            raise InvalidSurfaceError(f"kind must have shape ({n},), got {jnp.shape(kind)}")
        if not isinstance(kind, jax.core.Tracer):
            k_np = np.asarray(kind)
            if not np.issubdtype(k_np.dtype, np.integer) or np.any(
                (k_np < 0) | (k_np >= len(kinds))
            ):
                raise InvalidSurfaceError(
                    f"kind must be int indices in [0, {len(kinds)}) into kinds, got {k_np}"
                )
        kind = jnp.asarray(kind, jnp.int32)
    attempt_keys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys)
    draw = jax.vmap(lambda k, c: _attempt(k, c, kinds, limits))

    # Work in slots: each pass draws the next attempt of up to `slots` pending environments
    # (lowest index first), so the grid validation, the costly part, runs about as often as
    # attempts are needed (mean ~1.5 per environment) plus the last passes' empty slots,
    # rather than n times the largest attempt count in the batch. Environment i's attempts
    # are still fold_in(attempt key, 0, 1, ...) in order, whichever pass draws them.
    slots = min(n, max(16, -(-n // 8)))

    def cond(c):
        a, found, _, _ = c
        return jnp.any(~found & (a < max_attempts))

    def body(c):
        a, found, v, used = c
        pending = ~found & (a < max_attempts)
        idx = jnp.nonzero(pending, size=slots, fill_value=n)[0]  # n: an empty slot
        gi = jnp.minimum(idx, n - 1)
        ai = a[gi]
        v_new, ok = draw(jax.vmap(jax.random.fold_in)(attempt_keys[gi], ai), kind[gi])
        v = v.at[idx].set(v_new, mode="drop")  # the last draw stays if none passes
        found = found.at[idx].set(ok, mode="drop")
        used = used.at[idx].set(ai + 1, mode="drop")
        return a.at[idx].set(ai + 1, mode="drop"), found, v, used

    init = (
        jnp.zeros(n, jnp.int32),
        jnp.zeros(n, bool),
        jnp.broadcast_to(jnp.asarray(_DEFAULT_VECTOR), (n, len(FIELDS))),
        jnp.zeros(n, jnp.int32),
    )
    _, found, v, used = jax.lax.while_loop(cond, body, init)
    return jax.vmap(_surface)(v), kind, found, used
