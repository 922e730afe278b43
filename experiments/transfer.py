"""Tuned gains against Table I under each contact model, paired over N sampled curvatures.

    python experiments/transfer.py --params tuning/results/optimize_gains/summary.json \\
        --n 256 --contact smooth,mujoco --out experiments/results/transfer_cpu

For each contact model (`contact.CONTACT_MODELS`), Table I and the gains of --params (a
tuning summary.json or a checkpoint's params.json) run the same N environments of --seed
with the exact law (`batch.evaluate`), and every metric is compared environment by
environment, tuned - Table I, with a bootstrap CI (`vaufic_jax.ablation.compare`): does an
improvement found under one contact model hold under the other? Writes DIR/rows_<contact>_
<gains>.csv, DIR/transfer.json and DIR/transfer.md.
"""

import argparse
import dataclasses
import pathlib
import sys
import time

import vaufic_jax  # noqa: F401  (sets the XLA CPU flag before jax loads)

# isort: split
from vaufic_jax.scenes import KINDS

from vaufic_jax import ablation, batch, budget, cli, outputs, report, tuning
from vaufic_jax.contact import CONTACT_MODELS
from vaufic_jax.vision.modes import IN_LOOP_MODES


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--params", type=pathlib.Path, required=True, help="tuned gains")
    ap.add_argument("--n", type=int, default=256, help="sampled curvatures")
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--contact", default="smooth,mujoco", help="comma list of contact models")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=20.0, help="s (the paper: 20)")
    ap.add_argument("--vision", default="oracle", choices=IN_LOOP_MODES)
    ap.add_argument("--chunk", type=int, default=None, help="envs per compiled chunk")
    ap.add_argument("--kinds", default=",".join(KINDS), help="comma list of surface kinds")
    ap.add_argument("--n-boot", type=int, default=2000, help="bootstrap resamples")
    ap.add_argument("--no-progress", action="store_true")
    cli.add_table1_for(ap)
    cli.add_output_flags(ap)
    args = ap.parse_args()
    contacts = [c.strip() for c in args.contact.split(",") if c.strip()]
    bad = [c for c in contacts if c not in CONTACT_MODELS]
    if bad or not contacts:
        ap.error(f"unknown contact models {bad}; known: {sorted(CONTACT_MODELS)}")
    try:
        tuned = tuning.load_params(args.params, fill=args.table1_for)
        base = batch.BatchConfig(
            n=args.n, seed=args.seed, vision=args.vision, duration_s=args.duration,
            chunk_size=args.chunk,
            kinds=tuple(k.strip() for k in args.kinds.split(",") if k.strip()),
        ).validate()  # fmt: skip
    except (batch.BatchConfigError, tuning.TuningError, OSError) as e:
        ap.error(str(e))
    configs = {}
    for c in contacts:
        configs[f"{c}/table1"] = dataclasses.replace(base, contact=c)
        configs[f"{c}/tuned"] = dataclasses.replace(base, contact=c, params=tuned)
    est = budget.total([batch.estimate(c, c.n) for c in configs.values()])
    budget.check(est, device=base.resolved_devices()[0], what="this transfer study")
    print(f"cost: {est.text()}")
    cli.write_results(args, __file__, lambda out: _run(args, out, base, configs, contacts))


def _run(
    args: argparse.Namespace,
    out: outputs.OutDir,
    base: batch.BatchConfig,
    configs: dict[str, batch.BatchConfig],
    contacts: list[str],
) -> None:
    t0 = time.perf_counter()
    results = ablation.run_variants(configs, progress=not args.no_progress)
    wall_s = time.perf_counter() - t0
    for name, rows in results.items():
        with out.target(f"rows_{name.replace('/', '_')}.csv") as tmp:
            batch.write_rows_csv(rows, tmp)
    mach = report.machine()
    doc = {"settings": base.to_json(), "params": str(args.params),
           "tuned_params": configs[f"{contacts[0]}/tuned"].to_json()["params"], "contacts": contacts,
           "paired": {}, "success_rate": {}, "wall_s": wall_s, "machine": mach,
           "date": mach["date"],
           "command": "python experiments/transfer.py " + " ".join(sys.argv[1:])}  # fmt: skip
    md = [f"# Tuned gains ({args.params.name}) - Table I: {args.n} curvatures x "
          f"{args.duration:g} s, {args.vision} vision ({mach['date']})", "",
          "Mean paired difference (tuned - Table I) [95 % bootstrap CI]; lower is better "
          "for every metric; one column per contact model.", ""]  # fmt: skip
    tables = {}
    for c in contacts:
        pair = {"table1": results[f"{c}/table1"], c: results[f"{c}/tuned"]}
        tables[c] = ablation.compare(pair, base="table1", n_boot=args.n_boot, seed=args.seed)
        doc["paired"][c] = ablation.to_json(tables[c])["all"][c]
        doc["success_rate"][c] = {
            g: sum(r["success"] for r in results[f"{c}/{g}"]) / args.n for g in ("table1", "tuned")
        }
    merged = {"all": {c: tables[c]["all"][c] for c in contacts}}
    md += [ablation.markdown(merged, difference="tuned - Table I"), "", "| contact | success Table I | success tuned |",
           "|---|---|---|"]  # fmt: skip
    for c in contacts:
        s = doc["success_rate"][c]
        md.append(f"| {c} | {s['table1']:.1%} | {s['tuned']:.1%} |")
    out.write_json("transfer.json", doc)
    out.write_text("transfer.md", "\n".join(md) + "\n")
    print("\n".join(md))
    print(f"wall {wall_s:.0f} s; wrote {args.out}")


if __name__ == "__main__":
    cli.run(main)
