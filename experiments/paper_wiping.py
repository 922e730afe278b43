"""The paper's wiping experiment (Sec. III), its figures, metrics and ablations:
`vaufic_jax.commands.paper` (the installed command `vaufic-paper`); `--help` lists the flags.

    python experiments/paper_wiping.py --out results/paper
"""

from vaufic_jax.commands import offscreen_gl

offscreen_gl()  # before mujoco loads: video on machines without a display

# isort: split
from vaufic_jax import cli
from vaufic_jax.commands.paper import main

if __name__ == "__main__":
    cli.run(main)
