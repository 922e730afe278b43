"""Two tuning runs' tuned gains against each other on their shared held-out curvatures.

    python tuning/compare_heldout.py --out DIR --before tuning/results/optimize_gains \
        --after tuning/results/schedule_linear

Each run is an `optimize_gains.py` folder; both must hold the same held-out curvatures (the
same kinds, seeds and settings) and the same Table I there (checked: their Table I means
agree to 1e-3). Per goal metric and tank minimum: the before and after held-out means, the
relative change of the mean (after against before, as `tuning.goals` computes it against
Table I) and the paired per-curvature differences (`tuning.paired`: on how many the after
run is lower). Writes DIR/compare.json.
"""

import argparse
import pathlib

from vaufic_jax import cli, outputs
from vaufic_jax.tuning import TuningError
from vaufic_jax.tuning.heldout import GOALS, NO_LOWER, goals, paired

TABLE1_RTOL = 1e-3


def compare(before: dict, after: dict) -> dict:
    hb, ha = before["heldout"], after["heldout"]
    if hb["kinds"] != ha["kinds"]:
        raise TuningError(f"the runs hold other held-out kinds: {hb['kinds']} / {ha['kinds']}")
    for k in (*GOALS, *NO_LOWER):
        a, b = hb["table1"]["summary"][k]["mean"], ha["table1"]["summary"][k]["mean"]
        if a is not None and abs(a - b) > TABLE1_RTOL * max(abs(a), 1e-9):
            raise TuningError(f"Table I's held-out {k} differs: {a} / {b} (other curvatures?)")
    g = goals(hb["tuned"], ha["tuned"])  # "table1" in its fields: the before run here
    return {
        "kinds": hb["kinds"],
        "change": {
            k: {
                "before": v["table1"],
                "after": v["tuned"],
                "relative_change": v.get("relative_change"),
            }
            for k, v in g.items()
            if isinstance(v, dict)
        },
        "after_minus_before": paired(hb["tuned"], ha["tuned"]),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--before", type=pathlib.Path, required=True)
    ap.add_argument("--after", type=pathlib.Path, required=True)
    cli.add_output_flags(ap)
    a = ap.parse_args()
    docs = [outputs.read_json(p / "summary.json", str(p)) for p in (a.before, a.after)]
    result = {"before": str(a.before), "after": str(a.after), **compare(*docs)}
    for k, v in result["change"].items():
        rel = v["relative_change"]
        print(f"{k:28s} {v['before']:10.4g} -> {v['after']:10.4g}"
              + (f"  {100 * rel:+6.1f} %" if rel is not None else ""))  # fmt: skip
    cli.write_results(a, __file__, lambda folder: folder.write_json("compare.json", result))


if __name__ == "__main__":
    cli.run(main)
