"""The ablation study: VA-UFIC against each ablation, paired over N sampled curvatures and
the named scenarios.

    python experiments/ablations.py --n 256 --out experiments/results/ablations_cpu

Every variant (`experiment.ABLATIONS`: no vision, no tanks, constant stiffness, tactile-only
monitor, no force shaping) runs the same N environments of `--seed` as VA-UFIC
(`batch.evaluate`), and each metric is compared environment by environment with a bootstrap
CI (`vaufic_jax.ablation`); then the same for the named scenarios (`vaufic_jax.scenarios`,
docs/scenarios.md) in --replicates jittered copies each (`ablation.ScenarioStudy`). Writes
DIR/rows_<variant>.csv and DIR/scenario_rows_<variant>.csv, DIR/study.json (settings, the
paired differences over all environments, per surface kind and per scenario, each
variant's passivity counts, machine, times), DIR/study.md (the tables), DIR/ablation_all.png
and one figure per scenario (and per kind with --figures-per-kind). --n 0 runs the
scenarios only; --scenarios "" none.
"""

import argparse
import dataclasses
import pathlib
import sys
import time

import vaufic_jax  # noqa: F401  (sets the XLA CPU flag before jax loads)

# isort: split
from vaufic_jax.scenes import KINDS

from vaufic_jax import ablation, batch, budget, cli, outputs, plots, report
from vaufic_jax.contact import CONTACT_MODELS
from vaufic_jax.experiment import ABLATIONS
from vaufic_jax.scenarios import SCENARIOS
from vaufic_jax.vision.modes import IN_LOOP_MODES


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=256, help="sampled curvatures")
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=20.0, help="s (the paper: 20)")
    ap.add_argument("--vision", default="oracle", choices=IN_LOOP_MODES)
    ap.add_argument("--contact", default=batch.BatchConfig.contact, choices=sorted(CONTACT_MODELS))
    ap.add_argument("--chunk", type=int, default=None, help="envs per compiled chunk")
    ap.add_argument("--kinds", default=",".join(KINDS), help="comma list of surface kinds")
    ap.add_argument("--ablations", default=",".join(a for a in ABLATIONS if a != ablation.BASE),
                    help="comma list of experiment.ABLATIONS to compare with va_ufic")  # fmt: skip
    ap.add_argument("--n-boot", type=int, default=2000, help="bootstrap resamples")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS),
                    help="comma list of scenarios.SCENARIOS ('' for none)")  # fmt: skip
    ap.add_argument("--replicates", type=int, default=16, help="jittered copies per scenario")
    ap.add_argument("--figures-per-kind", action="store_true")
    ap.add_argument("--no-progress", action="store_true")
    cli.add_output_flags(ap)
    args = ap.parse_args()
    names = tuple(a.strip() for a in args.ablations.split(",") if a.strip())
    scenario_names = tuple(a.strip() for a in args.scenarios.split(",") if a.strip())
    study = ablation.ScenarioStudy(replicates=args.replicates, seed=args.seed,
                                   vision=args.vision, contact=args.contact,
                                   duration_s=args.duration)  # fmt: skip
    config = None
    try:
        ablation.variants(names)
        bad = [n for n in scenario_names if n not in SCENARIOS]
        if bad:
            raise ablation.AblationError(f"unknown scenarios {bad}; known {tuple(SCENARIOS)}")
        if args.n:
            config = batch.BatchConfig(
                n=args.n, seed=args.seed, vision=args.vision, contact=args.contact,
                duration_s=args.duration, chunk_size=args.chunk,
                kinds=tuple(k.strip() for k in args.kinds.split(",") if k.strip()),
            ).validate()  # fmt: skip
    except (batch.BatchConfigError, ablation.AblationError) as e:
        ap.error(str(e))
    if config is not None:
        variants = ablation.ablation_configs(config, names).values()
        est = budget.total([batch.estimate(c, c.n) for c in variants])
        budget.check(est, device=config.resolved_devices()[0], what="this ablation study")
        print(f"cost of the sampled curvatures: {est.text()}")
    cli.write_results(
        args, __file__, lambda out: _run(args, out, config, names, scenario_names, study)
    )


def _run(
    args: argparse.Namespace,
    out: outputs.OutDir,
    config: batch.BatchConfig | None,
    names: tuple[str, ...],
    scenario_names: tuple[str, ...],
    study: ablation.ScenarioStudy,
) -> None:
    t0 = time.perf_counter()
    results, table = {}, {}
    if args.n:
        configs = ablation.ablation_configs(config, names)
        results = ablation.run_variants(configs, progress=not args.no_progress)
        for name, rows in results.items():
            with out.target(f"rows_{name}.csv") as tmp:
                batch.write_rows_csv(rows, tmp)
        table = ablation.compare(results, group_by="kind", n_boot=args.n_boot, seed=args.seed)
    t1 = time.perf_counter()
    scen, scen_table = {}, {}
    if scenario_names:
        scen = ablation.run_scenarios(study, scenario_names, names)
        for name, rows in scen.items():
            with out.target(f"scenario_rows_{name}.csv") as tmp:
                batch.write_rows_csv(rows, tmp)
        scen_table = ablation.compare(scen, group_by="scenario", n_boot=args.n_boot, seed=args.seed)
    wall_s = time.perf_counter() - t0
    everything = {**{f"sampled/{v}": r for v, r in results.items()},
                  **{f"scenarios/{v}": r for v, r in scen.items()}}  # fmt: skip
    passivity = {v: batch.passivity_summary(rows) for v, rows in everything.items()}
    success = {v: sum(r.get("success", False) for r in rows) / len(rows)
               for v, rows in everything.items()}  # fmt: skip
    mach = report.machine()
    doc = {
        "settings": config.to_json() if args.n else None,
        "scenario_study": dataclasses.asdict(study) | {"scenarios": list(scenario_names)},
        "ablations": {v: repr(o) for v, o in ablation.variants(names).items()},
        "metrics": ablation.STUDY_METRICS,
        "success_rate": success,
        "passivity": passivity,
        "paired": ablation.to_json(table),
        "paired_scenarios": ablation.to_json(scen_table),
        "wall_s": {"sampled": t1 - t0, "scenarios": wall_s - (t1 - t0)},
        "machine": mach,
        "date": mach["date"],
        "command": "python experiments/ablations.py " + " ".join(sys.argv[1:]),
    }
    out.write_json("study.json", doc)
    md = [f"# Ablation study: {args.n} curvatures and {len(scenario_names)} scenarios x "
          f"{args.replicates} x {args.duration:g} s, {args.vision} vision, {args.contact} "
          f"contact ({mach['date']})", "",
          "Mean paired difference (ablation - VA-UFIC) [95 % bootstrap CI]; lower is better "
          "for every metric; **worse** / *better*: the CI excludes 0 and the mean exceeds the "
          "metric's resolution.", ""]  # fmt: skip
    for label, res, tab in (("sampled", results, table), ("scenario", scen, scen_table)):
        for g in tab:
            col = "kind" if label == "sampled" else "scenario"
            n = sum(1 for r in res[ablation.BASE] if g == "all" or r[col] == g)
            md += [f"## {label}: {g} ({n} environments)", "", ablation.markdown(tab, g), ""]
    md += ["## Passivity (energy injected beyond what the tanks allow)", "",
           "| variant | success | envs with excess | largest excess [J] |", "|---|---|---|---|"]  # fmt: skip
    for v, p in passivity.items():
        mx = "-" if p["max_excess_j"] is None else f"{p['max_excess_j']:.3g}"
        md.append(f"| {v} | {success[v]:.1%} | {p['n_excess']} / {p['n_checked']} | {mx} |")
    out.write_text("study.md", "\n".join(md) + "\n")
    figures = [("all", table)] if table else []
    if args.figures_per_kind:
        figures += [(g, table) for g in table if g != "all"]
    figures += [(f"scenario_{g}", scen_table) for g in scen_table if g != "all"]
    for g, tab in figures:
        key = g.removeprefix("scenario_") if g.startswith("scenario_") else g
        plots.plot_ablation(tab[key], ablation.STUDY_METRICS, out.file(f"ablation_{g}.png"),
                            title=f"Ablation - VA-UFIC, {g}, paired (95 % CI; red: worse)")  # fmt: skip
    print("\n".join(md))
    print(f"wall {wall_s:.0f} s; wrote {args.out}")


if __name__ == "__main__":
    cli.run(main)
