"""Batched evaluation: N random curvatures, one row of the paper's metrics per environment.

    rows, summary = evaluate(n, seed=0, vision="oracle", duration_s=20.0, chunk_size=16)

Every environment i is a pure function of (seed, i) (`make_env`): its surface
(`scenes.sample_surfaces` on the key fold_in(fold_in(PRNGKey(seed), 0), i), n = 1), its start
pose (the paper's `experiment.StartPose` with uniform jitter of the pad's xy, clearance and
tilt drawn from stream 2), its torque-sensor noise std, and its rollout key (stream 1: torque
noise and depth noise). Its inputs never depend on its chunk or on n. An environment whose start
pose is unreachable (or touches the surface) gets a row flagged `setup_failed` and is not
rolled out.

Environments run in jitted, vmapped chunks of `chunk_size` (the last chunk padded by repeating
its last environment, so there is one compile; padding rows are dropped). The chunk's leading
axis is sharded over a 1-D `jax.sharding.Mesh` of the devices (`NamedSharding(P("batch"))`),
so the same code runs on one device, on virtual CPU devices and on several GPUs; chunk_size is
rounded up to a multiple of the device count. The host prepares the next chunk while one runs
(on CPU, JAX dispatches asynchronously; on GPU the call blocks, so use `workers`, processes
that prepare environments in parallel).

Determinism: one compiled program (same chunk size and devices) gives bit-identical rows run
to run, with or without a failing neighbour, with or without padding. Another chunk size or
device count is another XLA program whose float32 rounding differs by an ulp from the first
step; the contact dynamics amplify it (measured: ~6e-4 relative on the metrics after 0.3 s),
so rows then agree to float tolerance, not bit for bit.

Success (`SuccessCriteria`, every reason its own boolean column `ok_*`): contact held (first
contact within `max_first_contact_s`, contact loss fraction after it at most
`max_contact_loss`), no failure (`Trajectory.failed` false and every recorded value finite),
tank energies within their limits (plus `tank_tol_j`), joint positions within
`robot.JOINT_POS_LIMITS_RAD` (plus `joint_pos_tol_rad`) and commanded torques within
`robot.JOINT_TORQUE_LIMITS_NM` (plus `torque_tol_nm`). Limits are checked on the recorded
samples (every `record_every` steps), not on every physics step.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import functools
import math
import multiprocessing
import os
import pathlib
import time
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from vaufic_jax import experiment, metrics, report, robot, rollout, sensing
from vaufic_jax.controller import ControllerOptions, ControllerParams, make_params
from vaufic_jax.errors import Error
from vaufic_jax.policy import paper_policy
from vaufic_jax.scenes import KINDS, sample_surfaces
from vaufic_jax.scenes.surfaces import FIELDS as SURFACE_FIELDS
from vaufic_jax.scenes.surfaces import Surface

# Random streams under PRNGKey(seed), each folded with the environment index.
_STREAM_SURFACE, _STREAM_ROLLOUT, _STREAM_START = 0, 1, 2
# (ours) Joint torque sensor noise std: the paper gives none; 0.05 N m is small against the
# ~1-5 N m contact torques of 15 N at the Panda's reach and keeps the observer's force
# estimate noise well under 1 N (std 0.05 * sqrt(K_O dt / (2 - K_O dt)) ~ 0.011 N m).
DEFAULT_OBSERVER_NOISE_NM = 0.05
BATCH_AXIS = "batch"


class BatchConfigError(Error, ValueError):
    """Inconsistent batch-evaluation settings (sizes, seeds, devices, jitter, criteria)."""


@dataclasses.dataclass(frozen=True)
class StartJitter:
    """Half-widths of the uniform jitter around the paper's start pose (`StartPose()`).

    xy_m: pad centre's surface-frame x and y, each +-xy_m (m).
    clearance_m: +-clearance_m around 0.015 m (must stay below it: the start is out of contact).
    tilt_deg: +-tilt_deg around the 10 deg tilt about base x (the start is not aligned).
    """

    xy_m: float = 0.01
    clearance_m: float = 0.005
    tilt_deg: float = 5.0

    def validate(self, base: experiment.StartPose) -> StartJitter:
        vals = (self.xy_m, self.clearance_m, self.tilt_deg)
        if not all(math.isfinite(v) and v >= 0 for v in vals):
            raise BatchConfigError(f"start jitter must be finite and >= 0, got {self}")
        if self.clearance_m >= base.clearance_m:
            raise BatchConfigError(
                f"clearance jitter {self.clearance_m} m must be below the base clearance "
                f"{base.clearance_m} m (the start must stay above the surface)"
            )
        return self


@dataclasses.dataclass(frozen=True)
class SuccessCriteria:
    """When an environment counts as a success (module doc); thresholds are ours.

    max_contact_loss: largest fraction of recorded samples out of contact after first contact.
    max_first_contact_s: first contact no later than this (s after the start).
    tank_tol_j: slack on the tank limits [S_min, S_max] (J), for the float32 clip at the limit.
    joint_pos_tol_rad: slack on the joint limits (MuJoCo's soft limit lets q pass slightly).
    torque_tol_nm: slack on the commanded torque limits (N m).
    """

    max_contact_loss: float = 0.05
    max_first_contact_s: float = 5.0
    tank_tol_j: float = 0.01
    joint_pos_tol_rad: float = 5e-3
    torque_tol_nm: float = 0.0

    def validate(self) -> SuccessCriteria:
        vals = dataclasses.astuple(self)
        if not all(math.isfinite(v) and v >= 0 for v in vals) or self.max_contact_loss > 1:
            raise BatchConfigError(f"success criteria must be finite, >= 0 (loss <= 1): {self}")
        return self


REASONS = (
    "ok_first_contact",
    "ok_contact_held",
    "ok_no_failure",
    "ok_tanks",
    "ok_joint_limits",
    "ok_torque_limits",
)


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """One environment, host side: everything needed to reproduce it (from `make_env`).

    surface: a single `Surface` with numpy float32 leaves; q0 (7,) rad, None if setup failed;
    key: (2,) uint32 rollout key (torque and depth noise).
    """

    index: int
    seed: int
    kind: str
    surface: Surface
    start: experiment.StartPose
    observer_noise_nm: float
    key: np.ndarray
    q0: np.ndarray | None
    setup_error: str | None = None


def _check_seed(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise BatchConfigError(f"seed must be an int >= 0, got {seed!r}")
    return int(seed)


def make_env(
    seed: int,
    index: int,
    *,
    start_jitter: StartJitter = StartJitter(),
    observer_noise: float = DEFAULT_OBSERVER_NOISE_NM,
) -> EnvSpec:
    """Environment `index` of the batch of `seed` (depends on nothing else): surface, start
    pose and q0 (IK), noise. An unreachable start gives a spec with q0 None and setup_error."""
    seed = _check_seed(seed)
    base = experiment.StartPose()
    start_jitter.validate(base)
    root = jax.random.PRNGKey(seed)
    stream = lambda s: jax.random.fold_in(jax.random.fold_in(root, s), index)  # noqa: E731
    surf_b, kinds = sample_surfaces(stream(_STREAM_SURFACE), 1, return_kinds=True)
    surface = jax.tree.map(lambda a: np.asarray(a)[0], surf_b)
    u = np.asarray(jax.random.uniform(stream(_STREAM_START), (4,), minval=-1.0, maxval=1.0))
    j = start_jitter
    start = experiment.StartPose(
        xy_s=(base.xy_s[0] + j.xy_m * float(u[0]), base.xy_s[1] + j.xy_m * float(u[1])),
        clearance_m=base.clearance_m + j.clearance_m * float(u[2]),
        tilt_deg=base.tilt_deg + j.tilt_deg * float(u[3]),
    )
    key = np.asarray(stream(_STREAM_ROLLOUT))
    common = dict(
        index=int(index), seed=seed, kind=kinds[0], surface=surface, start=start,
        observer_noise_nm=float(observer_noise), key=key,
    )  # fmt: skip
    try:
        q0 = experiment.start_configuration(experiment.model_for(surface), surface, start)
    except robot.UnreachableError as e:
        return EnvSpec(**common, q0=None, setup_error=str(e))
    return EnvSpec(**common, q0=np.asarray(q0, np.float32))


def resolve_devices(devices: int | Sequence[jax.Device] | None = None) -> tuple[jax.Device, ...]:
    """None: all of `jax.devices()`; an int k: its first k; or the given devices."""
    avail = jax.devices()
    if devices is None:
        return tuple(avail)
    if isinstance(devices, int | np.integer) and not isinstance(devices, bool):
        if not 1 <= devices <= len(avail):
            raise BatchConfigError(
                f"devices={devices} but {len(avail)} are available ({avail[0].platform}); "
                "for virtual CPU devices set XLA_FLAGS=--xla_force_host_platform_device_count=K "
                "before jax is imported"
            )
        return tuple(avail[: int(devices)])
    out = tuple(devices)
    if not out:
        raise BatchConfigError("devices must not be empty")
    return out


def round_chunk(chunk_size: int, n_devices: int) -> int:
    """chunk_size rounded up to a multiple of the device count."""
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int | np.integer):
        raise BatchConfigError(f"chunk_size must be an int, got {chunk_size!r}")
    if chunk_size < 1:
        raise BatchConfigError(f"chunk_size must be >= 1, got {chunk_size}")
    return -(-int(chunk_size) // n_devices) * n_devices


@functools.cache
def _mjx_model():
    return rollout.put_model(robot.load_model())


@functools.cache
def _chunk_fn(config: rollout.LoopConfig, devices: tuple[jax.Device, ...]):
    """(jitted vmapped rollout over a chunk, batch sharding, replicated sharding)."""
    mesh = Mesh(np.asarray(devices), (BATCH_AXIS,))
    batch, repl = NamedSharding(mesh, P(BATCH_AXIS)), NamedSharding(mesh, P())
    m = _mjx_model()

    def one(params, scene, key):
        return rollout.rollout(params, scene, paper_policy(), key, model=m, config=config)

    fn = jax.jit(
        jax.vmap(one, in_axes=(None, 0, 0)),
        in_shardings=(repl, batch, batch),
        out_shardings=batch,
    )
    return fn, batch, repl


_COMPILED: dict[Any, Any] = {}


def _compiled(config, devices, args):
    """AOT-compiled chunk function for these argument shapes (cached); (fn, compile_s)."""
    sig = jax.tree.map(lambda a: (a.shape, str(a.dtype)), args)
    key = (config, devices, jax.tree.structure(args), tuple(jax.tree.leaves(sig)))
    if key not in _COMPILED:
        fn, _, _ = _chunk_fn(config, devices)
        t0 = time.perf_counter()
        _COMPILED[key] = fn.lower(*args).compile()
        return _COMPILED[key], time.perf_counter() - t0
    return _COMPILED[key], 0.0


def _chunk_inputs(specs: list[EnvSpec], size: int):
    """Scene batch and keys (host numpy) of `specs`, padded to `size` with the last one."""
    padded = specs + [specs[-1]] * (size - len(specs))
    obs = [sensing.observer_params(noise_std_nm=s.observer_noise_nm) for s in padded]
    scenes = [
        rollout.Scene(surface=s.surface, q0=s.q0, observer=o)
        for s, o in zip(padded, obs, strict=True)
    ]
    scene = jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]), *scenes)
    keys = np.stack([s.key for s in padded])
    return scene, keys


# ---------------------------------------------------------------------------------------------
# Rows


def _flatten(prefix: str, v: Any, out: dict[str, Any]) -> None:
    if isinstance(v, dict):
        for k, x in v.items():
            _flatten(f"{prefix}_{k}", x, out)
    elif isinstance(v, list | tuple):
        names = "xyz" if len(v) == 3 else [f"j{i + 1}" for i in range(len(v))]
        for n, x in zip(names, v, strict=True):
            _flatten(f"{prefix}_{n}", x, out)
    elif isinstance(v, bool | np.bool_):
        out[prefix] = bool(v)
    else:
        out[prefix] = float("nan") if v is None else float(v)


def _spec_columns(s: EnvSpec) -> dict[str, Any]:
    row: dict[str, Any] = {
        "index": s.index,
        "seed": s.seed,
        "kind": s.kind,
        "setup_failed": s.q0 is None,
        "setup_error": s.setup_error or "",
        "start_x_m": s.start.xy_s[0],
        "start_y_m": s.start.xy_s[1],
        "start_clearance_m": s.start.clearance_m,
        "start_tilt_deg": s.start.tilt_deg,
        "observer_noise_nm": s.observer_noise_nm,
        "key_0": int(s.key[0]),
        "key_1": int(s.key[1]),
    }
    for f in SURFACE_FIELDS:
        row[f"surf_{f}"] = float(getattr(s.surface, f))
    return row


def _checks(tr: dict[str, np.ndarray], m: dict[str, Any], tanks, crit: SuccessCriteria):
    """The success reasons (booleans) of one environment's numpy trajectory and metrics."""
    finite = all(np.all(np.isfinite(a)) for a in tr.values() if a.dtype.kind == "f")
    first = m["first_contact_s"]
    tol = crit.tank_tol_j
    ti_lo, ti_hi, tf_lo, tf_hi = tanks

    def within(x, lo, hi):
        return bool(np.all(x >= lo - tol) and np.all(x <= hi + tol))

    lim = robot.JOINT_POS_LIMITS_RAD
    ok = {
        "ok_first_contact": first is not None and first <= crit.max_first_contact_s,
        "ok_no_failure": (not bool(tr["failed"])) and finite,
        "ok_tanks": within(tr["S_ti_j"], ti_lo, ti_hi) and within(tr["S_tf_j"], tf_lo, tf_hi),
        "ok_joint_limits": bool(
            np.all(tr["q"] >= lim[:, 0] - crit.joint_pos_tol_rad)
            and np.all(tr["q"] <= lim[:, 1] + crit.joint_pos_tol_rad)
        ),
        "ok_torque_limits": bool(
            np.all(np.abs(tr["tau_nm"]) <= robot.JOINT_TORQUE_LIMITS_NM + crit.torque_tol_nm)
        ),
    }
    ok["ok_contact_held"] = ok["ok_first_contact"] and (
        m["contact_loss_fraction"] <= crit.max_contact_loss
    )
    return {r: bool(ok[r]) for r in REASONS}


def _env_row(spec: EnvSpec, traj_np, j: int, tanks, crit: SuccessCriteria) -> dict[str, Any]:
    tr = {k: np.asarray(v)[j] for k, v in vars(traj_np).items()}
    with np.errstate(all="ignore"):  # a failed env's frozen NaNs give NaN metrics, by design
        m = metrics.trajectory_metrics(rollout.Trajectory(**tr))
    row = _spec_columns(spec)
    flat: dict[str, Any] = {}
    for k, v in m.items():
        _flatten(k, v, flat)
    row.update(flat)
    row["fail_step"] = int(tr["fail_step"])
    row.update(_checks(tr, m, tanks, crit))
    row["success"] = all(row[r] for r in REASONS)
    return row


def _setup_failed_row(spec: EnvSpec) -> dict[str, Any]:
    row = _spec_columns(spec)
    row.update({r: False for r in REASONS})
    row["success"] = False
    return row


# ---------------------------------------------------------------------------------------------
# Running


def _chunks(
    specs: Iterable[EnvSpec], size: int, on_setup_failed, timing: dict[str, Any]
) -> Iterator[list[EnvSpec]]:
    """Chunks of runnable specs, drawn lazily (a generator's work, or the wait for worker
    processes, happens while the previous chunk runs; its time goes to timing["host_prep_s"])."""
    buf: list[EnvSpec] = []
    it = iter(specs)
    while True:
        t0 = time.perf_counter()
        s = next(it, None)
        timing["host_prep_s"] += time.perf_counter() - t0
        if s is None:
            break
        if s.q0 is None:
            on_setup_failed(s)
            continue
        buf.append(s)
        if len(buf) == size:
            yield buf
            buf = []
    if buf:
        yield buf


def _run_settings(vision, duration_s, options, chunk_size, devices, criteria):
    """(LoopConfig, devices, rounded chunk size), validated (before any jit or worker)."""
    criteria.validate()
    if vision not in ("jax", "oracle", "none"):
        raise BatchConfigError(f"vision must be jax, oracle or none, got {vision!r}")
    options = ControllerOptions() if options is None else options
    config = rollout.LoopConfig(duration_s=duration_s, vision=vision, options=options).validate()
    devs = resolve_devices(devices)
    return config, devs, round_chunk(chunk_size, len(devs))


def run_envs(
    specs: Iterable[EnvSpec],
    *,
    params: ControllerParams | None = None,
    options: ControllerOptions | None = None,
    vision: str = "jax",
    duration_s: float = 20.0,
    chunk_size: int = 16,
    devices: int | Sequence[jax.Device] | None = None,
    criteria: SuccessCriteria = SuccessCriteria(),
    progress: bool = True,
    total: int | None = None,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Roll out `specs` (a list, or a generator consumed chunk by chunk) and return
    (rows sorted by index, timing). Raises BatchConfigError / rollout.LoopConfigError."""
    from tqdm import tqdm

    config, devs, size = _run_settings(vision, duration_s, options, chunk_size, devices, criteria)
    params = make_params() if params is None else params
    _, batch_sh, repl_sh = _chunk_fn(config, devs)
    params_dev = jax.device_put(params, repl_sh)
    tanks = tuple(
        float(getattr(params, f)) for f in ("S_ti_min_j", "S_ti_max_j", "S_tf_min_j", "S_tf_max_j")
    )
    if total is None and hasattr(specs, "__len__"):
        total = len(specs)
    bar = tqdm(
        total=total, unit="env", desc=f"batch ({vision}, {len(devs)} dev)", disable=not progress
    )
    rows: list[dict[str, Any]] = []

    def setup_failed(s: EnvSpec) -> None:
        rows.append(_setup_failed_row(s))
        bar.update(1)

    timing = {
        "compile_s": 0.0, "host_prep_s": 0.0, "dispatch_s": 0.0, "device_wait_s": 0.0,
        "host_metrics_s": 0.0, "n_chunks": 0, "n_padded": 0,
    }  # fmt: skip
    t_loop = time.perf_counter()
    pending = None

    def collect(p) -> None:
        chunk, out = p
        t0 = time.perf_counter()
        traj_np = jax.device_get(out)
        t1 = time.perf_counter()
        for j, s in enumerate(chunk):
            rows.append(_env_row(s, traj_np, j, tanks, criteria))
        timing["device_wait_s"] += t1 - t0
        timing["host_metrics_s"] += time.perf_counter() - t1
        bar.update(len(chunk))

    for chunk in _chunks(specs, size, setup_failed, timing):
        scene, keys = _chunk_inputs(chunk, size)
        args = (params_dev, jax.device_put(scene, batch_sh), jax.device_put(keys, batch_sh))
        fn, dt_compile = _compiled(config, devs, args)
        timing["compile_s"] += dt_compile
        t0 = time.perf_counter()
        out = fn(*args)  # returns at once on CPU; blocks while it runs on GPU (while loops)
        timing["dispatch_s"] += time.perf_counter() - t0
        timing["n_chunks"] += 1
        timing["n_padded"] += size - len(chunk)
        if pending is not None:
            collect(pending)
        pending = (chunk, out)
    if pending is not None:
        collect(pending)
    bar.close()
    wall = time.perf_counter() - t_loop
    n_run = sum(not r["setup_failed"] for r in rows)
    run_s = wall - timing["compile_s"]
    # The host waited this long for the devices: a lower bound on their busy time on CPU
    # (asynchronous dispatch overlaps it with host work), about all of it on GPU.
    device_s = timing["dispatch_s"] + timing["device_wait_s"]
    computed = timing["n_chunks"] * size * config.n_steps  # padding included
    timing.update(
        wall_s=wall,
        run_s=run_s,
        device_s=device_s,
        n_steps=config.n_steps,
        chunk_size=size,
        devices=[str(d) for d in devs],
        env_steps=n_run * config.n_steps,
        # End to end: useful env-steps over the wall time after compiling (host work included).
        env_steps_per_s=(n_run * config.n_steps / run_s) if n_run and run_s > 0 else None,
        device_env_steps_per_s=(computed / device_s) if computed and device_s > 0 else None,
    )
    rows.sort(key=lambda r: r["index"])
    return rows, timing


@contextlib.contextmanager
def env_specs(
    n: int,
    seed: int,
    *,
    start_jitter: StartJitter = StartJitter(),
    observer_noise: float = DEFAULT_OBSERVER_NOISE_NM,
    workers: int = 0,
) -> Iterator[Iterator[EnvSpec]]:
    """`with env_specs(n, seed) as specs:` the lazy iterator of make_env(seed, i), i < n, in
    order; with workers > 0 prepared by that many spawned processes (JAX on CPU there)."""
    if isinstance(workers, bool) or not isinstance(workers, int | np.integer) or workers < 0:
        raise BatchConfigError(f"workers must be an int >= 0, got {workers!r}")
    make = functools.partial(
        make_env, seed, start_jitter=start_jitter, observer_noise=observer_noise
    )
    if not workers:
        yield map(make, range(int(n)))
        return
    ctx = multiprocessing.get_context("spawn")
    per_task = max(1, min(8, int(n) // (4 * int(workers))))
    # Workers must not take the accelerator: importing the package initializes JAX's backends,
    # so JAX_PLATFORMS=cpu must be in their environment when they are spawned (all of them are,
    # inside pool.map, which submits every task).
    saved = os.environ.get("JAX_PLATFORMS")
    os.environ["JAX_PLATFORMS"] = "cpu"
    try:
        pool = ProcessPoolExecutor(int(workers), mp_context=ctx, initializer=_worker_init)
        results = pool.map(make, range(int(n)), chunksize=per_task)
    finally:
        if saved is None:
            del os.environ["JAX_PLATFORMS"]
        else:
            os.environ["JAX_PLATFORMS"] = saved
    try:
        yield results
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _worker_init() -> None:
    """A preparation worker: JAX on the CPU (the accelerators stay the main process's)."""
    jax.config.update("jax_platforms", "cpu")  # belt and braces: JAX_PLATFORMS is set too


def evaluate(
    n: int,
    *,
    seed: int,
    params: ControllerParams | None = None,
    options: ControllerOptions | None = None,
    vision: str = "jax",
    duration_s: float = 20.0,
    chunk_size: int = 16,
    start_jitter: StartJitter = StartJitter(),
    observer_noise: float = DEFAULT_OBSERVER_NOISE_NM,
    devices: int | Sequence[jax.Device] | None = None,
    progress: bool = True,
    criteria: SuccessCriteria = SuccessCriteria(),
    workers: int = 0,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Evaluate the loop on `n` random environments of `seed` (module doc): (rows, summary).

    vision: "jax" (depth camera + JAX pipeline) or "oracle" (true normal; fast studies).
    observer_noise: joint torque sensor noise std (N m), the same for all envs; the noise
      sequence is per env (its key).
    devices: None (all), an int k (the first k of jax.devices()) or a list of devices.
    workers: host processes preparing environments (sampling, IK: ~45 ms an env on one core),
      0 for in-process. Workers are spawned, run JAX on the CPU only, and return the same
      specs (make_env is a pure function of (seed, i)); use them when the devices outrun the
      host (GPUs).
    """
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise BatchConfigError(f"n must be an int >= 1, got {n!r}")
    seed = _check_seed(seed)
    start_jitter.validate(experiment.StartPose())
    sensing.observer_params(noise_std_nm=observer_noise)  # validates before any jit
    _run_settings(vision, duration_s, options, chunk_size, devices, criteria)
    t0 = time.perf_counter()
    run = functools.partial(
        run_envs, params=params, options=options, vision=vision, duration_s=duration_s,
        chunk_size=chunk_size, devices=devices, criteria=criteria, progress=progress, total=int(n),
    )  # fmt: skip
    with env_specs(
        n, seed, start_jitter=start_jitter, observer_noise=observer_noise, workers=workers
    ) as specs:
        rows, timing = run(specs)
    timing["workers"] = int(workers)
    timing["total_wall_s"] = time.perf_counter() - t0
    settings = dict(
        n=int(n), seed=seed, vision=vision, duration_s=duration_s, workers=int(workers),
        observer_noise_nm=observer_noise,
        start_jitter=dataclasses.asdict(start_jitter), criteria=dataclasses.asdict(criteria),
        options=repr(ControllerOptions() if options is None else options),
        params_default=params is None,
    )  # fmt: skip
    return rows, summarize(rows, settings=settings, timing=timing)


# ---------------------------------------------------------------------------------------------
# Summary and files

_NOT_METRICS = {
    "index", "seed", "kind", "setup_failed", "setup_error", "key_0", "key_1", "fail_step",
    "success", "failed", *REASONS,
}  # fmt: skip


def metric_columns(rows: list[dict[str, Any]]) -> list[str]:
    """The numeric metric columns (not seeds, surface parameters, start pose or flags)."""
    cols = list(rows[0]) if rows else []
    for r in rows:
        cols += [c for c in r if c not in cols]
    skip_prefix = ("surf_", "start_", "observer_noise")
    return [c for c in cols if c not in _NOT_METRICS and not c.startswith(skip_prefix)]


def _json_float(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def summarize(
    rows: list[dict[str, Any]], *, settings: dict | None = None, timing: dict | None = None
) -> dict[str, Any]:
    """summary.json: counts, success rate (over all n; setup failures count as failures) and
    over the envs that ran, per-kind success, mean / median / p95 of each metric over the envs
    that ran and did not fail, machine, date, times and env-steps/s."""
    ran = [r for r in rows if not r["setup_failed"]]
    good = [r for r in ran if not r.get("failed", True)]
    n_ok = sum(r["success"] for r in rows)
    kinds: dict[str, dict[str, Any]] = {}
    for k in KINDS:
        rk = [r for r in rows if r["kind"] == k]
        if rk:
            s = sum(r["success"] for r in rk)
            kinds[k] = {"n": len(rk), "n_success": s, "success_rate": s / len(rk)}
    dist = {}
    for c in metric_columns(rows):
        v = np.asarray([r[c] for r in good if c in r], dtype=np.float64)
        v = v[np.isfinite(v)]
        dist[c] = {
            "n": int(v.size),
            "mean": _json_float(float(v.mean())) if v.size else None,
            "median": _json_float(float(np.median(v))) if v.size else None,
            "p95": _json_float(float(np.percentile(v, 95))) if v.size else None,
        }
    mach = report.machine()
    return {
        "counts": {
            "n": len(rows),
            "n_setup_failed": len(rows) - len(ran),
            "n_run": len(ran),
            "n_failed": sum(bool(r.get("failed", False)) for r in ran),
            "n_success": n_ok,
            "reasons_failed": {r_: sum(not r[r_] for r in ran) for r_ in REASONS},
        },
        "success_rate": n_ok / len(rows) if rows else None,
        "success_rate_of_run": (sum(r["success"] for r in ran) / len(ran)) if ran else None,
        "per_kind": kinds,
        "distributions": dist,
        "settings": settings or {},
        "timing": {
            k: (_json_float(v) if isinstance(v, float) else v) for k, v in (timing or {}).items()
        },
        "machine": mach,
        "date": mach["date"],
    }


def write_rows_csv(rows: list[dict[str, Any]], path: pathlib.Path) -> None:
    """rows.csv: one line per env; floats written with repr (exact round trip), NaN as nan."""
    cols: list[str] = []
    for r in rows:
        cols += [c for c in r if c not in cols]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, restval="")
        w.writeheader()
        for r in rows:
            w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})


DIST_PLOTS = {
    "force_mae": ("force_mae_n", "force MAE [N]"),
    "motion_mae": ("motion_mae_mm_*", "motion MAE [mm]"),
    "alignment_error": ("alignment_error_deg_mean", "mean alignment error in contact [deg]"),
    "contact_loss": ("contact_loss_fraction", "contact loss fraction after first contact"),
}


def plot_distributions(rows: list[dict[str, Any]], out_dir: pathlib.Path) -> list[pathlib.Path]:
    """dist_*.png: histograms of force MAE, motion MAE (x, y, z), alignment error, contact
    loss over the envs that ran and did not fail, and success rate by surface kind."""
    from vaufic_jax.plots import plt, save_figure

    good = [r for r in rows if not r["setup_failed"] and not r.get("failed", True)]
    paths = []
    for name, (col, label) in DIST_PLOTS.items():
        fig, ax = plt.subplots(figsize=(5, 3.2), constrained_layout=True)
        cols = [col] if not col.endswith("*") else [col[:-1] + a for a in "xyz"]
        for c in cols:
            v = np.asarray([r[c] for r in good], dtype=np.float64)
            v = v[np.isfinite(v)]
            if v.size:
                ax.hist(v, bins=min(30, max(5, v.size // 2)), alpha=0.6, label=c)
        ax.set_xlabel(label)
        ax.set_ylabel("environments")
        ax.set_title(f"{len(good)} environments")
        if len(cols) > 1:
            ax.legend(fontsize=8)
        p = out_dir / f"dist_{name}.png"
        save_figure(fig, p)
        paths.append(p)
    fig, ax = plt.subplots(figsize=(7, 3.2), constrained_layout=True)
    ks = [k for k in KINDS if any(r["kind"] == k for r in rows)]
    rate = [np.mean([r["success"] for r in rows if r["kind"] == k]) for k in ks]
    cnt = [sum(r["kind"] == k for r in rows) for k in ks]
    ax.bar(range(len(ks)), rate, color="C2")
    ax.set_xticks(
        range(len(ks)), [f"{k}\n(n={c})" for k, c in zip(ks, cnt, strict=True)], fontsize=7
    )
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    p = out_dir / "dist_success_by_kind.png"
    save_figure(fig, p)
    paths.append(p)
    return paths


__all__ = [
    "DEFAULT_OBSERVER_NOISE_NM",
    "REASONS",
    "BatchConfigError",
    "EnvSpec",
    "StartJitter",
    "SuccessCriteria",
    "env_specs",
    "evaluate",
    "make_env",
    "metric_columns",
    "plot_distributions",
    "resolve_devices",
    "round_chunk",
    "run_envs",
    "summarize",
    "write_rows_csv",
]
