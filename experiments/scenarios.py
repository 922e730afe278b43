"""The named scenarios of vaufic_jax.scenarios (docs/scenarios.md): one run each, a Fig. 3-like
panel figure, the y-z path and the trigger figures.

    python experiments/scenarios.py --vision jax --scenario ledge_realign

writes <name>_panels.png, <name>_yz.png and <name>.json per scenario into --out.
"""

import argparse
import json
import pathlib
import sys
import time

import vaufic_jax  # noqa: F401  (sets the XLA CPU flag before jax loads)

# isort: split
import jax
import numpy as np

from vaufic_jax import cli, controller, metrics, outputs, plots, report, scenarios
from vaufic_jax.vision.modes import IN_LOOP_MODES


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--out", type=pathlib.Path, default=pathlib.Path("experiments/results/scenarios")
    )
    ap.add_argument("--vision", default="jax", choices=IN_LOOP_MODES)
    ap.add_argument("--duration", type=float, default=None, help="s (default: 20)")
    ap.add_argument(
        "--scenario", action="append", choices=sorted(scenarios.SCENARIOS),
        help="repeatable; default: all",
    )  # fmt: skip
    cli.add_output_flags(ap)
    args = ap.parse_args()
    if not cli.write_results(args, __file__, lambda out: _run(args, out)):
        return
    print(f"wrote {args.out}")


def _run(args: argparse.Namespace, out: outputs.OutDir) -> None:
    duration = 20.0 if args.duration is None else args.duration
    for name in args.scenario or list(scenarios.SCENARIOS):
        sc = scenarios.SCENARIOS[name]
        params = sc.make_params()
        t0 = time.perf_counter()
        traj, _, _ = scenarios.run(sc, vision=args.vision, duration_s=duration)
        traj = jax.tree.map(np.asarray, traj)
        wall = time.perf_counter() - t0
        found = scenarios.mechanism_metrics(traj, params)
        title = f"{name} ({args.vision} vision)"
        plots.plot_scenario_panels(
            traj, params, out.file(f"{name}_panels.png"), found["realign_starts_s"], title
        )
        plots.plot_yz(traj, sc.surface(), out.file(f"{name}_yz.png"), title=title)
        doc = {
            "command": "python experiments/scenarios.py " + " ".join(sys.argv[1:]),
            "machine": report.machine(),
            "scenario": name,
            "params": controller.params_to_json(params),  # the scenario's gains
            "exercises": sc.exercises,
            "checks": sc.checks,
            "vision": args.vision,
            "duration_s": duration,
            "wall_time_s_with_compile": wall,
            "mechanism": found,
            "metrics": metrics.trajectory_metrics(traj),
        }
        out.write_json(f"{name}.json", doc)
        print(name, json.dumps(found))


if __name__ == "__main__":
    cli.run(main)
