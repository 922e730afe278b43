"""A schedule run's fixed gains without its schedule, on the run's held-out curvatures: how
much of the run's change the schedule makes and how much its fixed gains.

    python tuning/schedule_ablation.py --out DIR --run tuning/results/schedule_linear

Loads the run's tuned gains (`tuning.load_params`), drops the schedule (the fixed gains the
schedule multiplies), evaluates them with the run's held-out settings (`tuning.heldout`,
exact law) and compares them with the run's recorded Table I and tuned held-out results
(`tuning.goals`, `tuning.paired`). Writes DIR/ablation.json.
"""

import argparse
import pathlib

import vaufic_jax  # noqa: F401  (sets the XLA CPU flag before jax loads)

# isort: split
from vaufic_jax import cli, outputs, tuning
from vaufic_jax.tuning.heldout import goals, paired


def ablation(run: pathlib.Path) -> dict:
    doc = outputs.read_json(run / "summary.json", str(run))
    cfg = tuning.TunerConfig.from_json(doc["config"])
    params = tuning.load_params(run / "summary.json")
    if params.schedule is None:
        raise tuning.TuningError(f"{run} holds no schedule run")
    ho = tuning.heldout(cfg, {"fixed_part": params.replace(schedule=None)})
    ref = doc["heldout"]
    if ho["kinds"] != ref["kinds"]:
        raise tuning.TuningError("the held-out curvatures differ from the run's")
    fixed = {k: ho["fixed_part"][k] for k in ("summary", "per_env")}
    return {
        "run": str(run),
        "fixed_part": fixed,
        "fixed_part_vs_table1": goals(ref["table1"], fixed),
        "schedule_vs_fixed_part": goals(fixed, ref["tuned"]),
        "schedule_minus_fixed_part": paired(fixed, ref["tuned"]),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--run", type=pathlib.Path, required=True)
    cli.add_output_flags(ap)
    a = ap.parse_args()
    cli.write_results(
        a, __file__, lambda folder: folder.write_json("ablation.json", ablation(a.run))
    )


if __name__ == "__main__":
    cli.run(main)
