"""What a batched evaluation runs: one `BatchConfig`, validated once before anything compiles.

    config = BatchConfig(n=256, seed=0, vision="oracle", chunk_size=64).validate()

Every setting of a run lives here (the loop's vision, duration and controller options, the
controller parameters, chunking and devices, how environments are drawn and what counts as a
success); `loop_config()` is the static part the compiled programs depend on. Errors are
`BatchConfigError` (a ValueError), raised by `validate()`, never from inside `jit`.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Sequence

import jax
import numpy as np

from vaufic_jax import rollout, sensing
from vaufic_jax.contact import SmoothContactParams
from vaufic_jax.controller import ControllerOptions, ControllerParams, params_to_json
from vaufic_jax.controller.params import InvalidParameterError
from vaufic_jax.errors import Error
from vaufic_jax.experiment import StartPose
from vaufic_jax.scenes import KINDS
from vaufic_jax.vision.modes import IN_LOOP_MODES

# (ours) Joint torque sensor noise std: the paper gives none; 0.05 N m is small against the
# ~1-5 N m contact torques of 15 N at the Panda's reach and keeps the observer's force
# estimate noise well under 1 N (std 0.05 * sqrt(K_O dt / (2 - K_O dt)) ~ 0.011 N m).
DEFAULT_OBSERVER_NOISE_NM = 0.05


class BatchConfigError(Error, ValueError):
    """Inconsistent batch-evaluation settings (sizes, seeds, devices, jitter, criteria)."""


def _is_int(x: object) -> bool:
    return isinstance(x, int | np.integer) and not isinstance(x, bool)


@dataclasses.dataclass(frozen=True)
class StartJitter:
    """Half-widths of the uniform jitter around the paper's start pose (`StartPose()`).

    xy_m: pad centre's surface-frame x and y, each +-xy_m (m).
    clearance_m: +-clearance_m around 0.015 m (must stay below it: the start is out of contact).
    tilt_deg: +-tilt_deg around the 10 deg tilt about base x (the start is not aligned).
    lift_touching: a drawn start whose pad face (the smooth model's points) would be at or
      below the surface is raised until its lowest point is clearance_m above the surface
      under it (the clearance is measured under the pad's centre, so a pad over the lower
      side of an edge can reach into the upper side). False: such a start is flagged
      (start_in_contact). Starts clear of the surface are unchanged, bit for bit.
    """

    xy_m: float = 0.01
    clearance_m: float = 0.005
    tilt_deg: float = 5.0
    lift_touching: bool = True

    def validate(self, base: StartPose | None = None) -> StartJitter:
        base = StartPose() if base is None else base
        vals = (self.xy_m, self.clearance_m, self.tilt_deg)
        if not all(isinstance(v, int | float) and math.isfinite(v) and v >= 0 for v in vals):
            raise BatchConfigError(f"start jitter must be finite and >= 0, got {self}")
        if not isinstance(self.lift_touching, bool):
            raise BatchConfigError(f"lift_touching must be a bool, got {self.lift_touching!r}")
        if self.clearance_m >= base.clearance_m:
            raise BatchConfigError(
                f"clearance jitter {self.clearance_m} m must be below the base clearance "
                f"{base.clearance_m} m (the start must stay above the surface)"
            )
        return self


@dataclasses.dataclass(frozen=True)
class SuccessCriteria:
    """When an environment counts as a success; thresholds are ours.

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
        ok = all(isinstance(v, int | float) and math.isfinite(v) and v >= 0 for v in vals)
        if not ok or self.max_contact_loss > 1:
            raise BatchConfigError(f"success criteria must be finite, >= 0 (loss <= 1): {self}")
        return self


@dataclasses.dataclass(frozen=True)
class BatchConfig:
    """One batched evaluation (environment i of `seed` depends on (seed, i) alone).

    n: environments 0 .. n-1 (`evaluate(config, indices=...)` runs others).
    seed: int >= 0; every random stream of an environment is folded from (seed, i).
    vision: "oracle" (the true normal under the tool: fast studies), "jax" (depth camera and
      the JAX pipeline), "none".
    duration_s: simulated seconds per environment (the paper: 20).
    record_every: the trajectory (on the device only) keeps every n-th 1 kHz step; metrics and
      limit checks see these samples.
    contact: the loop's pad-surface contact model (`contact.CONTACT_MODELS`: "mujoco", the
      MJX constraint contact of the pad spheres with the height field; "mujoco_analytic", the
      same with each sphere against the analytic surface's tangent plane and the elliptic
      cone; "smooth", a penalty contact of the pad face with the analytic surface);
      smooth_contact: its parameters.
      The start pose's contact check follows the same model.
    options: the controller's static switches (ablations, smooth law).
    params: controller parameters (None: Table I, `make_params()`).
    chunk_size: environments per compiled program call (rounded up to a multiple of the
      device count); the last chunk is padded with copies of its last environment. Chunks
      overlap: while one runs, the next is queued and the previous one's rows are built.
      None (default): as few chunks as AUTO_CHUNK_PER_DEVICE allows, evened out so that
      padding is at most one environment per device and chunk.
    devices: None (all of `jax.devices()`: on a CPU-only machine one per core), an int k
      (the first k) or a sequence of devices; each chunk is sharded over them along its
      batch axis. With several processes, this process's devices (`jax.local_devices()`).
    kinds: surface kinds drawn, uniformly (default: all `scenes.KINDS`).
    stratify: sampling by kind: environment i is of kind kinds[i % len(kinds)], so n =
      m len(kinds) holds m of each (its surface still drawn from (seed, i) alone); False
      (default): each environment's kind drawn at random from its key.
    start_jitter: jitter of the start pose around the paper's.
    observer_noise_nm: joint torque sensor noise std (N m), the same for all environments
      (the noise sequence is per environment: its key).
    resample_attempts: 0 (default): an environment whose setup fails (no valid surface, start
      pose unreachable or touching the surface) is kept as a flagged row. k > 0: up to k more
      draws of its surface and start pose (from its own keys: still a function of (seed, i))
      before it is flagged; the attempt used is in the row.
    criteria: what counts as a success (`SuccessCriteria`).
    pipeline_depth: chunks in flight at once (2: one running, one queued).
    """

    n: int = 16
    seed: int = 0
    vision: str = "jax"
    duration_s: float = 20.0
    record_every: int = 10
    contact: str = rollout.DEFAULT_CONFIG.contact
    smooth_contact: SmoothContactParams = dataclasses.field(default_factory=SmoothContactParams)
    options: ControllerOptions = dataclasses.field(default_factory=ControllerOptions)
    params: ControllerParams | None = None
    chunk_size: int | None = None
    devices: int | Sequence[jax.Device] | None = None
    kinds: tuple[str, ...] = KINDS
    stratify: bool = False
    start_jitter: StartJitter = StartJitter()
    observer_noise_nm: float = DEFAULT_OBSERVER_NOISE_NM
    resample_attempts: int = 0
    criteria: SuccessCriteria = SuccessCriteria()
    pipeline_depth: int = 2

    def __post_init__(self) -> None:
        self._check_settings()  # built valid; the devices are checked by `validate`

    def validate(self) -> BatchConfig:
        """Check every setting (and the devices); return self. Raises BatchConfigError."""
        self._check_settings()
        try:
            sensing.observer_params(noise_std_nm=self.observer_noise_nm)
        except sensing.SensingInputError as e:
            raise BatchConfigError(str(e)) from e
        self.resolved_devices()
        return self

    def _check_settings(self) -> None:
        """Every field but the devices (no array is built: runs when the config is built)."""
        if not _is_int(self.n) or self.n < 1:
            raise BatchConfigError(f"n must be an int >= 1, got {self.n!r}")
        if not _is_int(self.seed) or not 0 <= self.seed < 2**32:
            raise BatchConfigError(f"seed must be an int in [0, 2**32), got {self.seed!r}")
        if self.vision not in IN_LOOP_MODES:  # "external" needs a host loop (rollout_host)
            raise BatchConfigError(f"vision must be one of {IN_LOOP_MODES}, got {self.vision!r}")
        if self.chunk_size is not None and (not _is_int(self.chunk_size) or self.chunk_size < 1):
            raise BatchConfigError(f"chunk_size must be an int >= 1, got {self.chunk_size!r}")
        if not _is_int(self.pipeline_depth) or self.pipeline_depth < 1:
            raise BatchConfigError(
                f"pipeline_depth must be an int >= 1, got {self.pipeline_depth!r}"
            )
        if not _is_int(self.resample_attempts) or not 0 <= self.resample_attempts <= 64:
            raise BatchConfigError(
                f"resample_attempts must be an int in [0, 64], got {self.resample_attempts!r}"
            )
        kinds = tuple(self.kinds)
        if not kinds or any(k not in KINDS for k in kinds) or len(set(kinds)) != len(kinds):
            raise BatchConfigError(f"kinds must be distinct names from {KINDS}, got {kinds}")
        if not isinstance(self.stratify, bool):
            raise BatchConfigError(f"stratify must be a bool, got {self.stratify!r}")
        if not isinstance(self.smooth_contact, SmoothContactParams):
            raise BatchConfigError(
                f"smooth_contact must be SmoothContactParams: {self.smooth_contact!r}"
            )
        if not isinstance(self.options, ControllerOptions):
            raise BatchConfigError(f"options must be ControllerOptions, got {self.options!r}")
        if self.params is not None and not isinstance(self.params, ControllerParams):
            raise BatchConfigError(f"params must be ControllerParams or None, got {self.params!r}")
        if not isinstance(self.start_jitter, StartJitter):
            raise BatchConfigError(f"start_jitter must be a StartJitter, got {self.start_jitter!r}")
        if not isinstance(self.criteria, SuccessCriteria):
            raise BatchConfigError(f"criteria must be SuccessCriteria, got {self.criteria!r}")
        self.start_jitter.validate(StartPose())
        self.criteria.validate()
        noise = self.observer_noise_nm
        if isinstance(noise, bool) or not isinstance(noise, numbers.Real) or not noise >= 0:
            raise BatchConfigError(f"observer_noise_nm must be a number >= 0, got {noise!r}")
        if not math.isfinite(noise):
            raise BatchConfigError(f"observer_noise_nm must be finite, got {noise!r}")
        loop = self.loop_config()
        if loop.n_steps // loop.record_every < 2:
            raise BatchConfigError(
                f"duration_s={self.duration_s} records {loop.n_steps // loop.record_every} "
                f"sample(s) (every {loop.record_every} steps); the metrics need at least 2"
            )

    def loop_config(self) -> rollout.LoopConfig:
        """The loop's static configuration (part of the compiled programs' cache key)."""
        if not _is_int(self.record_every):
            raise BatchConfigError(f"record_every must be an int, got {self.record_every!r}")
        if not isinstance(self.duration_s, int | float) or not math.isfinite(self.duration_s):
            raise BatchConfigError(f"duration_s must be a finite number, got {self.duration_s!r}")
        try:
            return rollout.LoopConfig(
                duration_s=float(self.duration_s),
                vision=self.vision,
                record_every=int(self.record_every),
                options=self.options,
                contact=self.contact,
                smooth_contact=self.smooth_contact,
            ).validate()
        except rollout.LoopConfigError as e:
            raise BatchConfigError(str(e)) from e

    def controller_params(self) -> ControllerParams:
        from vaufic_jax.controller import make_params

        try:
            return make_params() if self.params is None else self.params
        except InvalidParameterError as e:  # pragma: no cover (Table I is valid)
            raise BatchConfigError(str(e)) from e

    def resolved_devices(self) -> tuple[jax.Device, ...]:
        """None: all of `jax.devices()`; an int k: its first k; or the given devices. One of
        several processes (`vaufic_jax.distributed`): of `jax.local_devices()`."""
        avail = jax.devices() if jax.process_count() == 1 else jax.local_devices()
        d = self.devices
        if d is None:
            return tuple(avail)
        if _is_int(d):
            if not 1 <= d <= len(avail):
                raise BatchConfigError(
                    f"devices={d} but {len(avail)} are available ({avail[0].platform}); for "
                    "virtual CPU devices set XLA_FLAGS=--xla_force_host_platform_device_count=K "
                    "before jax is imported"
                )
            return tuple(avail[: int(d)])
        if isinstance(d, bool | str) or not isinstance(d, Sequence):
            raise BatchConfigError(f"devices must be None, an int or a sequence, got {d!r}")
        out = tuple(d)
        if not out or not all(isinstance(x, jax.Device) for x in out):
            raise BatchConfigError(f"devices must be a non-empty sequence of jax devices: {d!r}")
        return out

    def rounded_chunk(self) -> int:
        """chunk_size rounded up to a multiple of the device count (None: `auto_chunk`)."""
        devices = self.resolved_devices()
        if self.chunk_size is None:
            return auto_chunk(self.n, len(devices), devices[0].platform)
        return round_chunk(self.chunk_size, len(devices))

    def to_json(self) -> dict:
        """The settings as JSON-able data (for summary.json), the gains used included."""
        return dict(
            n=int(self.n), seed=int(self.seed), vision=self.vision, contact=self.contact,
            smooth_contact=dataclasses.asdict(self.smooth_contact),
            duration_s=float(self.duration_s), record_every=int(self.record_every),
            options=repr(self.options), params_default=self.params is None,
            params=params_to_json(self.controller_params()),
            chunk_size=self.rounded_chunk(), devices=[str(x) for x in self.resolved_devices()],
            kinds=list(self.kinds), stratify=self.stratify,
            start_jitter=dataclasses.asdict(self.start_jitter),
            observer_noise_nm=float(self.observer_noise_nm),
            resample_attempts=int(self.resample_attempts),
            criteria=dataclasses.asdict(self.criteria), pipeline_depth=int(self.pipeline_depth),
        )  # fmt: skip


# Largest automatic chunk per device: on CPU the rate per env-step is flat from ~64 on (and a
# chunk's rows arrive sooner); on a GPU it grows with the batch up to ~16k (H100, measured by
# experiments/benchmark.py: 4.19M env-steps/s at 16384, 4.75M at 65536, 0.85M at 2048).
AUTO_CHUNK_PER_DEVICE = {"cpu": 64, "gpu": 16384, "cuda": 16384, "rocm": 16384, "tpu": 16384}


def auto_chunk(n: int, n_devices: int, platform: str) -> int:
    """The chunk size for n environments: ceil(n / k) for the fewest chunks k within
    AUTO_CHUNK_PER_DEVICE[platform] per device, rounded up to a multiple of n_devices."""
    cap = AUTO_CHUNK_PER_DEVICE.get(platform, 64) * n_devices
    k = -(-int(n) // cap)
    return round_chunk(-(-int(n) // k), n_devices)


def round_chunk(chunk_size: int, n_devices: int) -> int:
    """chunk_size rounded up to a multiple of the device count."""
    if not _is_int(chunk_size):
        raise BatchConfigError(f"chunk_size must be an int, got {chunk_size!r}")
    if chunk_size < 1:
        raise BatchConfigError(f"chunk_size must be >= 1, got {chunk_size}")
    return -(-int(chunk_size) // n_devices) * n_devices
