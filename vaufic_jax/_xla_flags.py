"""The XLA CPU flag that makes `jax.vmap` over `mjx.step` fast (docs/mjx_facts.md, fact 1).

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


def virtual_cpu_devices(argv: list[str]) -> None:
    """For a command line's `--devices K`: append --xla_force_host_platform_device_count=K to
    ``XLA_FLAGS`` (K virtual CPU devices, so a CPU-only machine shards over K), unless the
    user set the count. Must run before jax is imported."""
    k = None
    for i, a in enumerate(argv):
        if a == "--devices" and i + 1 < len(argv):
            k = argv[i + 1]
        elif a.startswith("--devices="):
            k = a.split("=", 1)[1]
    flags = os.environ.get("XLA_FLAGS", "")
    if k and k.isdigit() and "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={k}".strip()
