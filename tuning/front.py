"""The front between weightings of the objective: issue 13's goal metrics of several finished
tuning runs side by side, as the relative change of the held-out mean against Table I.

    python tuning/front.py --out tuning/results/front_relative \
        default=tuning/results/optimize_gains guarded=tuning/results/front_relative/guarded

Each NAME=DIR is an `optimize_gains.py` output folder (its summary.json). Prints, per
evaluation (the held-out one and each transfer the runs share), a markdown table: per goal
metric, each run's relative change and on how many held-out curvatures it improved; the
weights that differ from the relative preset head the columns. Writes DIR/front.json (the
same numbers) and DIR/front.png.
"""

import argparse
import json
import pathlib

from vaufic_jax import plots
from vaufic_jax.tuning import LossConfig
from vaufic_jax.tuning.heldout import GOALS, NO_LOWER

LABELS = {
    "force_rmse_settled_n": "settled force RMSE, observer",
    "force_true_rmse_settled_n": "settled force RMSE, true",
    "motion_mae_x_mm": "motion MAE x",
    "motion_mae_y_mm": "motion MAE y",
    "impact_peak_n": "impact peak",
    "alignment_mean_deg": "alignment error mean",
    "contact_loss_fraction": "contact loss",
    "tank_impedance_min_j": "min S_t,i",
    "tank_force_min_j": "min S_t,f",
}
HELDOUT = "heldout"  # the run's own evaluation (the training contact); "transfer": the others


def weights_changed(summary: dict) -> str:
    """The run's loss weights that differ from the relative preset ("preset weights" if none,
    "absolute objective" for a run on the absolute form)."""
    preset, used = LossConfig.relative_preset(), summary["config"]["loss"]
    diff = [f"{t}={used[t]:g}" for t in LossConfig.TERMS if used[t] != getattr(preset, t)]
    return (", ".join(diff) or "preset weights") if used["relative"] else "absolute objective"


def evaluation_changes(ev: dict) -> dict[str, dict]:
    """Per goal metric of one evaluation: the relative change of the mean, whether the goal
    is met, and on how many curvatures the tuned gains are better (tanks: higher)."""
    out = {}
    for k in (*GOALS, *NO_LOWER):
        g, d = ev["goals"][k], ev["tuned_minus_table1"][k]
        better = d["n_higher"] if k in NO_LOWER else d["n_lower"]
        out[k] = {"relative_change": g.get("relative_change"), "goal": GOALS.get(k, 0.0),
                  "met": g["met"], "n_better": better, "n": d["n"]}  # fmt: skip
    return out


def front(runs: dict[str, dict]) -> dict:
    """{evaluation: {run: {metric: change}}} over the evaluations every run has, with the
    runs' changed weights and training losses."""
    first, *rest = runs.values()
    shared = [
        e for e in first.get("transfer") or {} if all(e in (s.get("transfer") or {}) for s in rest)
    ]
    table = {}
    for e in [HELDOUT, *shared]:
        evs = {n: s[HELDOUT] if e == HELDOUT else s["transfer"][e] for n, s in runs.items()}
        ev = next(iter(evs.values()))
        label = f"{ev['loop']} loop, {ev['contact']} contact, {ev['vision']} vision"
        table[label] = {n: evaluation_changes(v) for n, v in evs.items()}
    meta = {
        n: {"weights": weights_changed(s), "method": s["config"]["method"],
            "train_loss": [s["train"]["loss"][0], min(s["train"]["loss"])]}
        for n, s in runs.items()
    }  # fmt: skip
    return {"runs": meta, "evaluations": table}


def _cell(c: dict) -> str:
    if c["relative_change"] is None:
        return "-"
    return f"{100 * c['relative_change']:+.0f} % ({c['n_better']}/{c['n']})"


def markdown(result: dict) -> str:
    names = list(result["runs"])
    lines = []
    for ev, table in result["evaluations"].items():
        lines += [f"\n{ev}:\n", "| metric | goal | " + " | ".join(
            f"{n} ({result['runs'][n]['weights']})" for n in names) + " |",
            "|---|---|" + "---|" * len(names)]  # fmt: skip
        for k in (*GOALS, *NO_LOWER):
            goal = "no lower" if k in NO_LOWER else f"{100 * GOALS[k]:+.0f} %"
            lines.append(f"| {LABELS[k]} | {goal} | " +
                         " | ".join(_cell(table[n][k]) for n in names) + " |")  # fmt: skip
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", metavar="NAME=DIR")
    ap.add_argument("--out", type=pathlib.Path, required=True)
    a = ap.parse_args()
    runs = {}
    for item in a.runs:
        name, sep, folder = item.partition("=")
        if not sep:
            ap.error(f"runs are NAME=DIR, got {item!r}")
        runs[name] = json.loads((pathlib.Path(folder) / "summary.json").read_text())
    result = front(runs)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "front.json").write_text(json.dumps(result, indent=1))
    plots.plot_front(result, [LABELS[k] for k in (*GOALS, *NO_LOWER)], a.out / "front.png")
    print(markdown(result))
    print(f"\nwrote {a.out}/front.json, front.png")


if __name__ == "__main__":
    main()
