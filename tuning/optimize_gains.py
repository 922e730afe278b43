"""Tune VA-UFIC's gains through the MJX loop: `vaufic_jax.commands.tune` (the installed
command `vaufic-tune`); `--help` lists the flags.

    python tuning/optimize_gains.py --out results/tuning [--method adam|cmaes]
    python tuning/optimize_gains.py --out /tmp/quick --quick      # the pipeline, minutes
"""

import vaufic_jax  # noqa: F401  (sets the XLA CPU flag before jax loads)

# isort: split
from vaufic_jax import cli
from vaufic_jax.commands.tune import main

if __name__ == "__main__":
    cli.run(main)
