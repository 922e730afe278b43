"""Gradient tuner (adam through the MJX loop) vs CMA-ES (evosax, the population vmapped
through the loop) at equal rollouts; with --strategies cmaes,sep_cmaes also against the
separable CMA-ES (`tuning.cmaes.STRATEGIES`), with --schedule linear on a gain schedule's
parameters (123: the fixed gains and the schedule's weights) instead of the 10 fixed gains.

    python experiments/studies/tuner_vs_cmaes/tuner_vs_cmaes.py --out DIR --env-batch 4 --seeds 3

Counting: one rollout = one environment simulated over the training horizon. A CMA-ES
generation costs population x n_train rollouts. A gradient step (forward + backward of
every environment) costs n_train x r rollout-equivalents, r = (time of value_and_grad) /
(time of the forward loss) measured in this run on the same batch and compiled functions.
Both methods optimise the same training objective (smooth law, 1 solver iteration) on the
same curvatures, start at Table I and get the same --budget of rollouts; each runs --seeds
times (the first-order gradient is deterministic: adam runs once). --also-estimators adds
one adam run (seed 0) per other gradient estimator on the same budget. Writes
DIR/tuner_vs_cmaes.{json,png} (the rollouts each method needs to reach CMA-ES's final loss,
mean over its seeds, and wall-clock curves: CMA-ES's vmapped population is cheaper per
rollout than the lax.map forward) and each run's folder (DIR/adam_<estimator>_seed<k>,
DIR/cmaes_seed<k>, DIR/sep_cmaes_seed<k>). Every strategy takes its default population
(4 + floor(3 ln n): the same compiled population program) and the same generations. The
JSON also holds the converse reading: the rollouts each strategy needs to reach adam's
final loss (`rollouts_to_reach_adam_final`; a seed that never reaches it counted at the
ES budget, so `adam_over_es_rollouts_at_adam_final` is an upper bound where one did not;
--es-budget gives the strategies more rollouts than adam's --budget for that reading, and
`es_best_within_adam_budget_mean` is their best within adam's budget: `compare`).
The same command continues each run from its checkpoint in DIR and reuses the finished
ones (the cost ratios are measured again). The study: README.md beside this script.
"""

import argparse
import dataclasses
import pathlib
import time

import vaufic_jax  # noqa: F401  (sets the XLA CPU flag before jax loads)

# isort: split
import jax
import numpy as np

from vaufic_jax import cli, controller, devices, outputs, plots, report, tuning
from vaufic_jax.contact import CONTACT_MODELS
from vaufic_jax.vision.modes import IN_LOOP_MODES


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def _curve(history: list[dict], rollouts_per_entry: float) -> dict:
    """Loss, best-so-far, cumulative rollouts and wall-clock of one run's history; the best
    so far counts only adam's accepted points (a rejected one may fail a curvature, whose
    loss then leaves it out)."""
    loss = [h["loss"] for h in history]
    valid = [h["loss"] if h.get("accepted", True) else np.inf for h in history]
    return {
        "loss": loss,
        "best": np.fmin.accumulate(np.asarray(valid, float)).tolist(),
        "rollouts": [(k + 1) * rollouts_per_entry for k in range(len(loss))],
        "wall_s": np.cumsum([h["wall_s"] for h in history]).tolist(),
    }


def _reach(curve: dict, target: float) -> float | None:
    """Rollouts after which the run's best-so-far is at or below target (None: never)."""
    hit = [x for x, b in zip(curve["rollouts"], curve["best"], strict=True) if b <= target]
    return hit[0] if hit else None


def _adam_runs(a, cfg, name, loss, data, theta0, key0, t_fwd, seeds) -> tuple[list, dict]:
    """adam with estimator `name` on the benchmark's batch: its runs (`seeds` of them; a
    deterministic estimator runs once) and its cost (compile, gradient time, ratio to the
    forward)."""
    scenes, keys = data
    est = tuning.EstimatorConfig(
        name=name, samples=a.samples, sigma=a.sigma, autodiff=a.autodiff
    ).validate()
    truncate = (a.truncate or None) if name == "truncated" else None
    c = dataclasses.replace(cfg, estimator=est, truncate_s=truncate).validate()
    if c.backprop_window_s != cfg.backprop_window_s:  # the truncated loop is another graph
        loss = tuning.training_loss(c, c.base_params())
    t0 = time.perf_counter()
    vg = (
        tuning.make_value_and_grad(loss, c.clip_factor, c.aggregate, est, c.env_batch)
        .lower(theta0, scenes, keys, key0)
        .compile()
    )
    compile_s = time.perf_counter() - t0
    t_grad = _timed(vg, theta0, scenes, keys, key0)[1]
    ratio = t_grad / t_fwd
    per_step = ratio * a.n_train
    steps = max(1, int(a.budget // per_step))
    print(f"adam/{name}: gradient {t_grad:.1f} s (ratio {ratio:.2f}), {steps} steps", flush=True)
    runs = []
    for seed in range(seeds):
        if seed and name not in tuning.gradients.SAMPLED:
            break
        cs = dataclasses.replace(c, steps=steps, seed=seed)
        res = tuning.tune(cs, a.out / f"adam_{name}_seed{seed}", resume=a.resume,
                          value_and_grad=vg, data=data)  # fmt: skip
        runs.append({"seed": seed, **_curve(res.history, per_step),
                     "n_rejected": sum(not h["accepted"] for h in res.history),
                     "params": tuning.params_json(res.best_params, cfg.names)})  # fmt: skip
    cost = {"compile_s": compile_s, "value_and_grad_s": t_grad, "grad_over_forward_time": ratio,
            "rollouts_per_gradient_step": per_step, "steps": steps}  # fmt: skip
    return runs, cost


def tuner_vs_cmaes(a: argparse.Namespace) -> dict:
    """adam (gradients, `--estimator` and each of `--also-estimators`) and CMA-ES on the
    same training objective, curvatures, horizon and rollout budget, `--seeds` seeds each
    (a deterministic gradient estimator runs once)."""
    cfg = tuning.TunerConfig(
        n_train=a.n_train, duration_s=a.duration, vision=a.vision, contact=a.contact,
        env_batch=a.env_batch, schedule=a.schedule,
    ).validate()  # fmt: skip
    strategies = _strategies(a)
    scenes, keys, kinds = tuning.scenes_from_seed(cfg.train_seed, a.n_train, stratify=cfg.stratify)
    base = cfg.base_params()  # Table I (with a zero schedule under --schedule)
    loss = tuning.training_loss(cfg, base)
    scenes = tuning.with_reference(cfg, scenes, keys, base)
    theta0 = cfg.start_theta()
    key0 = jax.random.PRNGKey(0)
    n_dims = tuning.flatten_theta(theta0)[0].size
    pop_size = cfg.population_size(n_dims) if not a.population else a.population
    t0 = time.perf_counter()
    value = tuning.make_value(loss, cfg.env_batch).lower(theta0, scenes, keys).compile()
    t1 = time.perf_counter()
    # replicated, as tune_cmaes passes its candidates after the first generation
    thetas = devices.replicate(jax.tree.map(lambda v: np.stack([v] * pop_size), theta0))
    pop = tuning.make_population_value(loss).lower(thetas, scenes, keys).compile()
    t2 = time.perf_counter()
    t_fwd = min(_timed(value, theta0, scenes, keys)[1] for _ in range(2))
    t_pop = _timed(pop, thetas, scenes, keys)[1]
    print(f"{n_dims} parameters: forward {t_fwd:.1f} s ({a.n_train} envs), CMA-ES generation "
          f"{t_pop:.1f} s ({pop_size} x {a.n_train}, vmap)", flush=True)  # fmt: skip
    es_budget = a.es_budget or a.budget
    gens = max(1, int(es_budget // (pop_size * a.n_train)))
    data = (scenes, keys)
    runs, costs = {}, {}
    names = [a.estimator] + [e for e in a.also_estimators.split(",") if e and e != a.estimator]
    for name in names:
        key = "adam" if name == a.estimator else f"adam_{name}"
        seeds = a.seeds if name == a.estimator else 1  # the others: one run each (seed 0)
        runs[key], costs[key] = _adam_runs(a, cfg, name, loss, data, theta0, key0, t_fwd, seeds)
    for s in strategies:
        runs[s] = []
    for seed in range(a.seeds):  # seed by seed: every strategy's seed 0 first
        for s in strategies:
            c = dataclasses.replace(cfg, method="cmaes", steps=gens, seed=seed, population=pop_size)
            res = tuning.cmaes.tune_cmaes(c, a.out / f"{s}_seed{seed}", resume=a.resume,
                                          population_value=pop, data=data, strategy=s)  # fmt: skip
            runs[s].append({"seed": seed, **_curve(res.history, pop_size * a.n_train),
                            "params": tuning.params_json(res.best_params, cfg.names)})  # fmt: skip
    out = {
        "config": dataclasses.replace(cfg, estimator=tuning.EstimatorConfig(name=a.estimator))
        .to_json(),
        "estimators": names, "kinds": list(kinds), "machine": report.machine(),
        "budget_rollouts": a.budget,
        "adam_steps": costs["adam"]["steps"],
        "cmaes_generations": gens, "cmaes_population": pop_size,
        "compile_s": {"forward": t1 - t0, "population": t2 - t1,
                      **{k: v["compile_s"] for k, v in costs.items()}},
        "time_s": {"forward": t_fwd, "population": t_pop,
                   **{k: v["value_and_grad_s"] for k, v in costs.items()}},
        "adam_cost": costs,
        "rollouts_per_gradient_step": costs["adam"]["rollouts_per_gradient_step"],
        "grad_over_forward_time": costs["adam"]["grad_over_forward_time"],
        "table1_loss": float(value(theta0, scenes, keys)[0]),
        "runs": runs,
        "schedule": a.schedule, "n_params": n_dims, "strategies": strategies,
        **compare(runs, strategies, a.budget, gens * pop_size * a.n_train),
    }  # fmt: skip
    plots.plot_tuner_comparison(out, a.out / "tuner_vs_cmaes.png")
    return out


def compare(runs: dict, strategies: list[str], budget: float, es_budget: float) -> dict:
    """The readings of the runs' curves (`_curve`'s, runs["adam"] and runs[strategy]):

    - as before, against each strategy's final loss (mean over its seeds): the rollouts
      every run needs to reach it, and adam_over_<strategy>_rollouts (adam's mean over the
      strategy's mean, the runs that reach it only; None where none of either does);
      `adam_over_cmaes_rollouts` is CMA-ES's, today's field;
    - against adam's final best: the rollouts adam took to first reach it, and those each
      strategy's seeds need, a seed that never reaches it counted at `es_budget` (a lower
      bound), so adam_over_es_rollouts_at_adam_final is an upper bound where a seed did
      not; the best ES is the one needing fewest; the goal is that ratio <= 0.2;
    - each strategy's best within adam's `budget` (mean over seeds): equal rollouts."""
    es_final = {s: float(np.mean([r["best"][-1] for r in runs[s]])) for s in strategies}

    def ratio(s):
        adam = [x for r in runs["adam"] if (x := _reach(r, es_final[s])) is not None]
        es = [x for r in runs[s] if (x := _reach(r, es_final[s])) is not None]
        return float(np.mean(adam) / np.mean(es)) if adam and es else None

    adam_final = float(np.mean([r["best"][-1] for r in runs["adam"]]))
    adam_cost = float(np.mean([_reach(r, adam_final) or r["rollouts"][-1] for r in runs["adam"]]))
    to_adam = {s: [_reach(r, adam_final) for r in runs[s]] for s in strategies}
    need = {s: float(np.mean([es_budget if x is None else x for x in xs]))
            for s, xs in to_adam.items()}  # fmt: skip
    best_es = min(strategies, key=lambda s: (need[s], es_final[s]))
    within = {s: float(np.mean([min([b for x, b in zip(r["rollouts"], r["best"], strict=True)
                                     if x <= budget] or [np.inf]) for r in runs[s]]))
              for s in strategies}  # fmt: skip
    return {
        "cmaes_final_best_mean": es_final["cmaes"],
        "rollouts_to_reach_cmaes_final": {m: [_reach(r, es_final["cmaes"]) for r in rs]
                                          for m, rs in runs.items()},
        "adam_over_cmaes_rollouts": ratio("cmaes"),
        **{f"adam_over_{s}_rollouts": ratio(s) for s in strategies if s != "cmaes"},
        "es_final_best_mean": es_final,
        "rollouts_to_reach_es_final": {s: {m: [_reach(r, es_final[s]) for r in rs]
                                           for m, rs in runs.items()} for s in strategies},
        "es_best_within_adam_budget_mean": within,
        "es_budget_rollouts": es_budget,
        "adam_final_best": adam_final, "adam_rollouts_to_final": adam_cost,
        "rollouts_to_reach_adam_final": to_adam,
        "es_seeds_reaching_adam_final": {s: sum(x is not None for x in xs)
                                         for s, xs in to_adam.items()},
        "es_rollouts_to_adam_final_mean": need,
        "adam_over_es_rollouts_at_adam_final": {s: adam_cost / need[s] for s in strategies},
        "best_es": best_es,
        "adam_over_best_es_rollouts_at_adam_final": adam_cost / need[best_es],
        "goal": "adam reaches the CMA-ES final loss with at most 1/5 of its rollouts; on the "
        "schedule's parameters: adam reaches its final loss with at most 1/5 of the rollouts "
        "the best ES needs for that loss (adam_over_best_es_rollouts_at_adam_final <= 0.2)",
    }  # fmt: skip


def assemble(a: argparse.Namespace) -> dict:
    """The result of a run stopped before its end, from its run folders' checkpoints in DIR
    (--assemble RATIO, no rollout run): adam's curve at n_train x RATIO rollouts a step
    (RATIO: the gradient-over-forward time the stopped run measured and printed), each
    strategy's complete seeds (`--es-budget`'s generations; `compare` reads these only) and
    its partial ones apart (`partial_runs`). Table I's loss: adam's first evaluation (at
    Table I). No cost is measured here (no compile_s, time_s)."""
    from vaufic_jax.tuning.checkpoint import find_checkpoint

    strategies = _strategies(a)
    cfg = tuning.TunerConfig(
        n_train=a.n_train, duration_s=a.duration, vision=a.vision, contact=a.contact,
        env_batch=a.env_batch, schedule=a.schedule,
    ).validate()  # fmt: skip
    n_dims = tuning.flatten_theta(cfg.start_theta())[0].size
    pop_size = cfg.population_size(n_dims) if not a.population else a.population
    gens = max(1, int((a.es_budget or a.budget) // (pop_size * a.n_train)))

    def history(name):
        found = find_checkpoint(a.out / name / "checkpoint")
        return None if found is None else outputs.read_json(found / "params.json")["history"]

    def run(seed, hist, per_entry):
        best = tuning.adam.best_entry(hist)
        return {"seed": seed, **_curve(hist, per_entry), "params": best["params"]}

    per_step = a.assemble * a.n_train
    adam = history(f"adam_{a.estimator}_seed0")
    runs = {"adam": [run(0, adam, per_step)]}
    partial: dict[str, list] = {}
    for s in strategies:
        runs[s] = []
        for seed in range(a.seeds):
            if (h := history(f"{s}_seed{seed}")) is not None:
                (runs if len(h) >= gens else partial).setdefault(s, []).append(
                    run(seed, h[:gens], pop_size * a.n_train)
                )
    out = {
        "config": cfg.to_json(), "machine": report.machine(),
        "assembled_from_checkpoints": "the run was stopped before its end; this file was "
        "written from its run folders' checkpoints (--assemble), its complete seeds only",
        "budget_rollouts": a.budget, "adam_steps": len(adam),
        "cmaes_generations": gens, "cmaes_population": pop_size,
        "rollouts_per_gradient_step": per_step, "grad_over_forward_time": a.assemble,
        "table1_loss": adam[0]["loss"], "runs": runs, "partial_runs": partial,
        "seeds_complete": {s: [r["seed"] for r in runs[s]] for s in strategies},
        "schedule": a.schedule, "n_params": n_dims, "strategies": strategies,
        **compare(runs, strategies, a.budget, gens * pop_size * a.n_train),
    }  # fmt: skip
    plots.plot_tuner_comparison(out, a.out / "tuner_vs_cmaes.png")
    return out


def _strategies(a: argparse.Namespace) -> list[str]:
    """--strategies as a list, CMA-ES first (today's fields are CMA-ES's)."""
    names = [s for s in a.strategies.split(",") if s]
    if bad := sorted(set(names) - set(tuning.cmaes.STRATEGIES)):
        raise tuning.TuningError(f"unknown strategies {bad}: {sorted(tuning.cmaes.STRATEGIES)}")
    if "cmaes" not in names:
        raise tuning.TuningError("--strategies must include cmaes (the JSON's CMA-ES fields)")
    return ["cmaes", *dict.fromkeys(n for n in names if n != "cmaes")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=pathlib.Path, required=True)
    d = tuning.TunerConfig()
    ap.add_argument("--n-train", type=int, default=d.n_train)
    ap.add_argument("--duration", type=float, default=d.duration_s, help="s per training rollout")
    ap.add_argument(
        "--budget",
        type=float,
        default=600.0,
        help="rollouts per run (1 gradient step = n_train x the measured ratio)",
    )
    ap.add_argument("--es-budget", type=float, default=0.0,
                    help="rollouts per evolution-strategy run (0: --budget), e.g. 5x --budget "
                    "to see whether an ES reaches adam's final loss within 5x adam's rollouts")  # fmt: skip
    ap.add_argument("--seeds", type=int, default=3, help="runs per method")
    ap.add_argument(
        "--resume",
        action="store_true",
        help="continue each run from DIR/<run>/checkpoint (a finished one is reused)",
    )
    ap.add_argument("--estimator", default="first_order", choices=tuning.ESTIMATORS,
                    help="adam's gradient estimator in the comparison")  # fmt: skip
    ap.add_argument("--also-estimators", default="",
                    help="more adam runs, e.g. truncated,randomized_smoothing,alpha_order: "
                    "loss per rollout of each estimator on the same budget (one seed each)")  # fmt: skip
    ap.add_argument("--vision", default=d.vision, choices=IN_LOOP_MODES)
    ap.add_argument("--contact", default=d.contact, choices=sorted(CONTACT_MODELS),
                    help="training rollouts' contact model")  # fmt: skip
    ap.add_argument("--population", type=int, default=0,
                    help="every strategy's (0: 4 + floor(3 ln n))")  # fmt: skip
    ap.add_argument("--strategies", default="cmaes",
                    help=f"evolution strategies, comma-separated, cmaes among them: "
                    f"{','.join(tuning.cmaes.STRATEGIES)}")  # fmt: skip
    ap.add_argument("--schedule", default=None, choices=controller.schedule.KINDS,
                    help="tune a gain schedule of this kind with the fixed gains")  # fmt: skip
    ap.add_argument("--truncate", type=float, default=d.truncate_s,
                    help="truncated backprop window, s (0: full horizon)")  # fmt: skip
    ap.add_argument("--env-batch", type=int, default=1,
                    help="environments vmapped together in the forward and gradient passes")  # fmt: skip
    ap.add_argument("--samples", type=int, default=4, help="K of the sampled estimators")
    ap.add_argument("--autodiff", default="auto", choices=tuning.gradients.AUTODIFF,
                    help="how adam's first-order gradients are taken")  # fmt: skip
    ap.add_argument("--sigma", type=float, default=0.05, help="their log-space std")
    ap.add_argument("--assemble", type=float, default=0.0, metavar="RATIO",
                    help="no run: write DIR's JSON and figure from the run folders of a run "
                    "stopped before its end (its complete seeds), adam's steps counted at "
                    "n_train x RATIO rollouts (the ratio that run printed)")  # fmt: skip
    cli.add_output_flags(ap)
    a = ap.parse_args()
    if a.assemble:  # the stopped run's folder, as it is (no OutDir: that would clear it)
        doc = assemble(a)
        outputs.write_atomic(a.out / "tuner_vs_cmaes.json",
                             outputs.dumps({**doc, "provenance": outputs.provenance()}))  # fmt: skip
        print(f"{a.out}/tuner_vs_cmaes.json: complete seeds {doc['seeds_complete']}")
        return
    with cli.output_folder(a, __file__) as out_dir:
        if out_dir.state == "done":
            print(cli.done_message(out_dir))
            return
        a.resume = a.resume or out_dir.state == "resume"  # the same command continues
        for name in _run_folders(a):  # --force clears a stopped call's runs too
            out_dir.file(name)
        _study(a, out_dir)
        out_dir.complete()


def _run_folders(a: argparse.Namespace) -> list[str]:
    """The tuning runs' folders in DIR (adam per estimator and seed, CMA-ES per seed)."""
    names = [a.estimator, *(n for n in a.also_estimators.split(",") if n)]
    adam = [f"adam_{n}_seed{s}" for n in names for s in range(a.seeds)]
    es = [f"{n}_seed{s}" for n in _strategies(a) for s in range(a.seeds)]
    return [*adam, *es, "tuner_vs_cmaes.png"]


def _study(a: argparse.Namespace, out_dir: outputs.OutDir) -> None:
    out = tuner_vs_cmaes(a)
    out_dir.write_json("tuner_vs_cmaes.json", out)
    best = {m: min(min(r["best"]) for r in rs) for m, rs in out["runs"].items()}
    print(f"Table I {out['table1_loss']:.4g}, best: {best}; rollouts to reach CMA-ES's final "
          f"{out['cmaes_final_best_mean']:.4g}: {out['rollouts_to_reach_cmaes_final']}; "
          f"adam's final {out['adam_final_best']:.4g} after {out['adam_rollouts_to_final']:.0f} "
          f"rollouts, the ES need {out['es_rollouts_to_adam_final_mean']} (ratio "
          f"{out['adam_over_best_es_rollouts_at_adam_final']:.3g})")  # fmt: skip


if __name__ == "__main__":
    cli.run(main)
