"""The XLA flags set before jax loads: the CPU flag that makes `jax.vmap` over `mjx.step` fast
(docs/mjx_facts.md, fact 1), and one XLA CPU device per core (`apply_cpu_device_count`).

With XLA:CPU's fusion emitters on (the default since jax 0.7), the gather fusions in
`mjx.smooth.kinematics` collapse batched CPU throughput by about 1000x. Turning them off
restores it and halves single-environment compile time. The flag is read once, when the
XLA backend starts, so it must be in ``XLA_FLAGS`` before jax is first imported.
"""

import importlib.metadata
import os
import sys
import warnings

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"
# XLA releases known to have the flag (measured: jaxlib 0.10.2). Later XLAs may drop it, and
# XLA aborts on an unknown flag (seen with jaxlib 0.11.2 on the CUDA image), so it is only
# set for these.
_FLAG_JAXLIB = ("0.7", "0.8", "0.9", "0.10")


def _jaxlib_knows_flag() -> bool:
    try:
        version = importlib.metadata.version("jaxlib")
    except importlib.metadata.PackageNotFoundError:
        return False
    return version.startswith(tuple(v + "." for v in _FLAG_JAXLIB))


def apply_cpu_flag() -> bool:
    """Append `CPU_FLAG` to ``XLA_FLAGS`` (keeping the user's flags); warn if too late.

    Returns True when the flag is in effect for this process: it was set before jax was
    imported (by us or by the user). Only for jaxlib releases known to have it.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" in flags:
        # The user chose a value; respect it (and say nothing if it is ours).
        return "xla_cpu_use_fusion_emitters=false" in flags
    if not _jaxlib_knows_flag():
        return False
    if "jax" in sys.modules:
        warnings.warn(
            "vaufic_jax was imported after jax: XLA_FLAGS can no longer take "
            f"{CPU_FLAG}, and batched MJX on CPU may run ~1000x slower. Import "
            "vaufic_jax first, or export XLA_FLAGS=" + CPU_FLAG + " before starting Python.",
            RuntimeWarning,
            stacklevel=3,
        )
        return False
    os.environ["XLA_FLAGS"] = (flags + " " + CPU_FLAG).strip()
    return True


DEVICES_ENV = "VAUFIC_CPU_DEVICES"
COUNT_FLAG = "--xla_force_host_platform_device_count"
# What this module put into XLA_FLAGS: a child process inherits XLA_FLAGS, and a count that
# came from here (this process or a parent) is a default that `--devices K` may replace; a
# count the user wrote is the user's.
_MARK_ENV = "_VAUFIC_CPU_DEVICE_COUNT_FLAG"


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity: taskset, cgroups' cpusets), at
    least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def _set_count(k: int) -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    ours = os.environ.get(_MARK_ENV)
    if ours and ours in flags:
        flags = " ".join(f for f in flags.split() if f != ours)
    flag = f"{COUNT_FLAG}={k}"
    os.environ["XLA_FLAGS"] = f"{flags} {flag}".strip()
    os.environ[_MARK_ENV] = flag


def _user_count_set() -> bool:
    flags = os.environ.get("XLA_FLAGS", "")
    ours = os.environ.get(_MARK_ENV)
    return COUNT_FLAG in " ".join(f for f in flags.split() if f != ours)


def apply_cpu_device_count() -> int | None:
    """One XLA CPU device per usable core, so that `jax.devices()` on a CPU-only machine lists
    them all and the batched paths (which shard their batch axis over `jax.devices()`) use
    every core without a flag. Returns the count set, or None when left alone.

    Left alone: the user set ``--xla_force_host_platform_device_count`` in ``XLA_FLAGS``, or
    jax is already imported (too late: the CPU client reads the flag once). The count is
    ``VAUFIC_CPU_DEVICES`` when set (``VAUFIC_CPU_DEVICES=1``: one device, one core's worth
    of batched work, as before), else `usable_cores()`. The flag only shapes the CPU
    backend: on a GPU machine `jax.devices()` lists the GPUs, and the CPU client's extra
    devices cost nothing. A program placed on one device (a single environment, the paper's
    experiment) runs as before: XLA's CPU devices share one thread pool.
    """
    if _user_count_set() or "jax" in sys.modules:
        return None
    want = os.environ.get(DEVICES_ENV, "").strip()
    if want:
        if want.isdigit() and int(want) >= 1:
            k = int(want)
        else:
            k = usable_cores()
            warnings.warn(
                f"{DEVICES_ENV}={want!r} is not an int >= 1: using one CPU device per core ({k})",
                RuntimeWarning,
                stacklevel=3,
            )
    else:
        k = usable_cores()
    _set_count(k)
    return k


def virtual_cpu_devices(argv: list[str]) -> None:
    """For a command line's `--devices K`: K XLA CPU devices (K virtual CPU devices, so a
    CPU-only machine shards over K), replacing the default of `apply_cpu_device_count`, unless
    the user set the count in ``XLA_FLAGS``. Must run before jax is imported."""
    k = None
    for i, a in enumerate(argv):
        if a == "--devices" and i + 1 < len(argv):
            k = argv[i + 1]
        elif a.startswith("--devices="):
            k = a.split("=", 1)[1]
    if k and k.isdigit() and int(k) >= 1 and not _user_count_set():
        _set_count(int(k))
