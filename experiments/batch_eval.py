"""Batched evaluation of VA-UFIC on N sampled curvatures: `vaufic_jax.commands.batch` (the
installed command `vaufic-batch`); `--help` lists the flags.

    python experiments/batch_eval.py --n 256 --out results/batch --chunk 64 --vision oracle
"""

import sys

from vaufic_jax import _xla_flags

_xla_flags.virtual_cpu_devices(sys.argv)  # --devices K: K virtual CPU devices, before jax loads

# isort: split
from vaufic_jax import cli, distributed

if __name__ == "__main__":
    cli.run(lambda: distributed.join_from_argv(sys.argv[1:]))  # before any JAX computation
    from vaufic_jax.commands.batch import main

    distributed.run_command(main)
