"""What a run will cost, estimated before it compiles, and the refusal of what cannot fit.

A run's cost is its env-steps (environments computed, padding included, x 1 kHz steps) and
the trajectory it records on the device (every `record_every` steps, `RECORD_BYTES` a
sample, for every environment of a chunk in flight). Two refusals, both before compiling:

- memory: the recorded trajectories of the chunks in flight plus `OVERHEAD_BYTES` (the
  compiled programs, the model, the compile itself) must fit the memory available (the
  host's MemAvailable on a CPU, the device's free bytes on a GPU);
- time: the run must not take longer than `max_hours` even at `FASTEST_ENV_STEPS_PER_S`,
  above the fastest rates measured on that platform. The estimate is a lower bound: a
  refused run could not have finished in time, an accepted one may still be slower.
"""

from __future__ import annotations

import dataclasses
import math

import jax

from vaufic_jax.errors import Error

# One recorded sample of `rollout.Trajectory`: 65 float32 values and one bool (t_s, q (7),
# p_0_ee (3), R_0_ee (9), p_0_d (3), x_err_ee, f_ext_ee, f_true_ee, f_d_ee (6 each), rho_align,
# rho_frc, C, theta_rad, zeta, S_ti_j, S_tf_j, tau_nm (7), surface_normal_0 (3),
# surface_height_m, in_contact), rounded up to 4 bytes for the bool. tests/batch/test_batch_folder.py
# checks it against the trajectory's real shapes.
RECORD_BYTES = 66 * 4
# Compiled programs, the MJX model and the compile's own peak (the tuner's 1.4-1.8 GB RSS).
OVERHEAD_BYTES = 2 * 2**30
# Above the fastest loop rates measured (env-steps/s per device; docs/performance.md): the smooth contact,
# oracle vision, 82k on a 2-vCPU Intel Xeon (one device), 21.0M on one H100.
FASTEST_ENV_STEPS_PER_S = {"cpu": 100_000, "gpu": 30_000_000}
DEFAULT_MAX_HOURS = 24.0


class BudgetError(Error, ValueError):
    """A run that cannot fit the machine's memory or the time allowed (estimate in the message)."""


@dataclasses.dataclass(frozen=True)
class Estimate:
    """A run's cost. env_steps: computed (padding included); n_padded: environments computed
    only to fill the last chunk; device_bytes: recorded trajectories in flight; seconds: a
    lower bound (at the fastest measured rate)."""

    env_steps: int
    n_padded: int
    device_bytes: int
    seconds: float
    platform: str

    def text(self) -> str:
        pad = f", {self.n_padded} of them padding" if self.n_padded else ""
        return (
            f"{self.env_steps:,} env-steps{pad}; {_bytes(self.device_bytes)} of recorded "
            f"trajectories in flight; at least {_duration(self.seconds)} on this {self.platform}"
        )


def _bytes(n: float) -> str:
    for unit, size in (("TB", 2**40), ("GB", 2**30), ("MB", 2**20)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n / 2**10:.0f} kB"


def _duration(s: float) -> str:
    if s >= 3600:
        return f"{s / 3600:.1f} h"
    return f"{s / 60:.1f} min" if s >= 60 else f"{s:.0f} s"


def _platform(device: jax.Device) -> str:
    return "cpu" if device.platform == "cpu" else "gpu"


def estimate(
    *,
    n_envs: int,
    chunk_size: int,
    n_steps: int,
    record_every: int,
    devices: tuple[jax.Device, ...],
    chunks_in_flight: int = 1,
    passes: float = 1.0,
) -> Estimate:
    """The cost of rolling out n_envs environments in chunks of chunk_size over devices.
    passes: rollouts per environment (a gradient costs several forward passes)."""
    n_chunks = math.ceil(n_envs / chunk_size)
    computed = n_chunks * chunk_size
    steps = int(computed * n_steps * passes)
    plat = _platform(devices[0])
    rate = FASTEST_ENV_STEPS_PER_S[plat] * len(devices)
    in_flight = min(n_chunks, chunks_in_flight) * chunk_size
    traj = in_flight * (n_steps // record_every) * RECORD_BYTES
    return Estimate(steps, computed - n_envs, int(traj), steps / rate, plat)


def total(estimates: list[Estimate]) -> Estimate:
    """The cost of several runs one after the other (memory: the largest of them)."""
    return Estimate(
        env_steps=sum(e.env_steps for e in estimates),
        n_padded=sum(e.n_padded for e in estimates),
        device_bytes=max((e.device_bytes for e in estimates), default=0),
        seconds=sum(e.seconds for e in estimates),
        platform=estimates[0].platform if estimates else "cpu",
    )


def available_bytes(device: jax.Device) -> int | None:
    """Memory a run may use: the host's MemAvailable on a CPU, the device's free bytes on a
    GPU (None where neither can be read)."""
    if device.platform != "cpu":
        stats = device.memory_stats() or {}
        if "bytes_limit" in stats:
            return int(stats["bytes_limit"] - stats.get("bytes_in_use", 0))
        return None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def check(
    est: Estimate,
    *,
    device: jax.Device,
    max_hours: float = DEFAULT_MAX_HOURS,
    what: str = "this run",
) -> Estimate:
    """Raise BudgetError if `est` cannot fit the memory available on `device` or takes
    longer than max_hours even at the fastest rate; return est."""
    if not (isinstance(max_hours, int | float) and max_hours > 0):
        raise BudgetError(f"max_hours must be > 0, got {max_hours!r}")
    avail = available_bytes(device)
    need = est.device_bytes + OVERHEAD_BYTES
    if avail is not None and need > avail:
        raise BudgetError(
            f"{what} cannot fit: {est.text()}; it needs about {_bytes(need)} and "
            f"{_bytes(avail)} are available. Shorten --duration, record less often, or use "
            "a smaller --chunk"
        )
    if est.seconds > max_hours * 3600:
        raise BudgetError(
            f"{what} would run too long: {est.text()}, over the {max_hours:g} h allowed. "
            "Shorten --duration or --n, or allow more time (--max-hours, where the script "
            "has it)"
        )
    return est
