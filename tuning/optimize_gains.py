"""Tune VA-UFIC's K_max, C_m and signal strengths through the MJX loop: adam on gradients
of the whole loop, or CMA-ES (evosax) with the population vmapped through the loop.

    python tuning/optimize_gains.py --out results/tuning [--method adam|cmaes]
    python tuning/optimize_gains.py --out /tmp/quick --quick      # the pipeline, minutes

Trains on sampled curvatures (smooth law, 1 solver iteration, checkpointed steps; see
`vaufic_jax.tuning`), then evaluates Table I and the tuned gains (the training step or
candidate of lowest loss) on held-out curvatures with the exact law for 20 s, and with
--transfer-contact / --transfer-reference under other contact models and in the C reference
loop. Writes DIR/checkpoint/{params.json,state.npz} after every step (generation; both files
or neither), DIR/summary.json, DIR/loss.png and DIR/heldout.png (each atomically) and
DIR/run.json (the run's settings and status).

The same command again continues the run from its checkpoint (after a kill, or with more
--steps; with --steps no larger than the checkpoint's it re-evaluates a finished run). A DIR
that holds a run of other settings is refused with the fields that differ; --force starts
over, and --resume insists on a checkpoint to continue. DIR is locked while a run writes it.
Before compiling, the run's cost is printed and a run past --max-hours is refused.

Cost on a 2-core CPU (measured 2026-12-15, adam, the defaults: 11 curvatures x 20 s): the
gradient compiles in ~80 s, a step takes 55-65 s, the held-out evaluation (11 curvatures x
20 s, Table I and tuned) 44 s; 20 steps take ~23 min, with --transfer-contact mujoco
--transfer-reference mujoco 26 min, peak RSS 1.6 GB. --quick: 137 s. On one H100
(2026-12-21, forward mode, which --autodiff auto takes on a GPU) the default run took
12.3 min in two resumed calls: ~2 min of setup and compile, steps of 23-29 s (README,
"Tuning the gains by gradient").
"""

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import vaufic_jax

# isort: split
import jax

from vaufic_jax import budget, cli, controller, outputs, plots, tuning
from vaufic_jax.contact import CONTACT_MODELS
from vaufic_jax.tuning import checkpoint
from vaufic_jax.vision.modes import IN_LOOP_MODES

# --quick: the whole pipeline in a few minutes on a 2-core CPU (a demonstration, not a
# tuning: 3 s horizons see only the contact transient, rho_align barely rises).
QUICK = dict(n_train=2, duration=3.0, steps=4, n_heldout=2, eval_duration=5.0)


def parse_config(argv=None) -> tuple[tuning.TunerConfig, argparse.Namespace]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    d = tuning.TunerConfig()
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--quick", action="store_true",
                    help="defaults " + ", ".join(f"--{k.replace('_', '-')} {v}"
                                                 for k, v in QUICK.items()))  # fmt: skip
    ap.add_argument("--resume", action="store_true",
                    help="insist on continuing DIR/checkpoint (the same command resumes anyway)")  # fmt: skip
    ap.add_argument("--method", default=d.method, choices=tuning.METHODS)
    ap.add_argument("--steps", type=int, default=d.steps, help="adam steps / CMA-ES generations")
    ap.add_argument("--n-train", type=int, default=d.n_train)
    ap.add_argument("--train-seed", type=int, default=d.train_seed)
    ap.add_argument("--duration", type=float, default=d.duration_s, help="s per training rollout")
    ap.add_argument("--lr", type=float, default=d.learning_rate, help="adam, log space")
    ap.add_argument("--lr-decay", type=float, default=d.lr_decay,
                    help="adam: cosine decay to this fraction of --lr over 20 accepted steps "
                    "(1: constant)")  # fmt: skip
    ap.add_argument("--backtrack", type=int, default=d.backtrack,
                    help="adam: halvings of a step that fails a curvature or raises the loss, "
                    "then stop (-1: accept every step)")  # fmt: skip
    ap.add_argument("--no-stratify", action="store_true",
                    help="training and held-out kinds at random, not cycling through the kinds")  # fmt: skip
    ap.add_argument("--aggregate", default=d.aggregate, choices=tuning.AGGREGATES,
                    help="how per-curvature gradients combine")  # fmt: skip
    ap.add_argument("--clip-factor", type=float, default=d.clip_factor,
                    help="per-env gradient clip, x the batch median norm (0: off)")  # fmt: skip
    ap.add_argument(
        "--estimator",
        default=d.estimator.name,
        choices=tuning.ESTIMATORS,
        help="adam's gradient estimator (vaufic_jax.tuning.gradients)",
    )
    ap.add_argument(
        "--samples",
        type=int,
        default=d.estimator.samples,
        help="K perturbed copies (randomized_smoothing, zeroth/alpha_order)",
    )
    ap.add_argument(
        "--smoothing-sigma", type=float, default=d.estimator.sigma, help="their log-space std"
    )
    ap.add_argument(
        "--autodiff",
        default=d.estimator.autodiff,
        choices=tuning.gradients.AUTODIFF,
        help="first-order gradients by reverse or forward mode (jacfwd); auto: forward on a "
        "GPU or for at most 12 parameters, e.g. --no-force-gains (README, 'Cost of a gradient')",
    )
    ap.add_argument(
        "--bias-tol",
        type=float,
        default=d.estimator.bias_tol,
        help="alpha_order: gamma / |zeroth-order mean|",
    )
    ap.add_argument("--seed", type=int, default=d.seed,
                    help="the tuner's randomness (CMA-ES, sampled estimators)")  # fmt: skip
    ap.add_argument("--population", type=int, default=d.population,
                    help="CMA-ES candidates per generation (0: 4 + 3 ln n)")  # fmt: skip
    ap.add_argument("--sigma0", type=float, default=d.sigma0, help="CMA-ES step, log space")
    ap.add_argument("--temperature", type=float, default=d.temperature, help="smooth-law width")
    ap.add_argument("--vision", default=d.vision, choices=IN_LOOP_MODES)
    ap.add_argument("--contact", nargs="+", default=[d.contact], choices=sorted(CONTACT_MODELS),
                    help="training rollouts' contact model; several (cmaes): each curvature "
                    "under each, e.g. --contact smooth mujoco")  # fmt: skip
    ap.add_argument("--train-exact", action="store_true",
                    help="cmaes: train with the exact law and the scene's solver iterations "
                    "(the evaluation's loop) instead of the smooth law and 1 iteration")  # fmt: skip
    ap.add_argument("--damp-velocity-error", action="store_true",
                    help="outside the paper: every loop damps xdot_d - xdot (ControllerOptions; "
                    "Table I too)")  # fmt: skip
    ap.add_argument("--eval-contact", default=d.eval_contact, choices=sorted(CONTACT_MODELS),
                    help="held-out evaluation's contact model (default: the loop's)")  # fmt: skip
    ap.add_argument("--no-checkpoint", action="store_true", help="no jax.checkpoint per step")
    ap.add_argument("--env-batch", type=int, default=d.env_batch,
                    help="adam: environments vmapped together (1: least memory; the default, "
                    "= --n-train: one pass, ~2x faster on 2 CPU cores)")  # fmt: skip
    ap.add_argument("--truncate", type=float, default=d.truncate_s,
                    help="truncated backprop window, s (0: full horizon)")  # fmt: skip
    ap.add_argument("--start", type=pathlib.Path, default=None,
                    help="start from another run's tuned gains (its summary.json or "
                    "checkpoint/params.json) instead of Table I")  # fmt: skip
    ap.add_argument("--no-force-gains", action="store_true",
                    help="tune K_max, C_m, alpha, xi, gamma only (not K_p, K_i, delta_c)")  # fmt: skip
    ap.add_argument("--tune-damping", action="store_true",
                    help="also tune the damping ratios (6,): the tangential ones damp the "
                    "pad's sliding chatter under MuJoCo's contact (docs/contact.md)")  # fmt: skip
    ap.add_argument("--loss-config", type=pathlib.Path, help="JSON of LossConfig fields")
    ap.add_argument("--weights", default="", help='e.g. "force=1,motion=0.02,contact=5"')
    ap.add_argument("--absolute", action="store_true",
                    help="the absolute objective (LossConfig(): weights per unit of each term) "
                    "instead of the relative one (LossConfig.relative_preset: each curvature's "
                    "terms over Table I's); --weights on top of either")  # fmt: skip
    ap.add_argument("--transfer-contact", nargs="*", default=[], choices=sorted(CONTACT_MODELS),
                    help="also evaluate the held-out set under these contact models")  # fmt: skip
    ap.add_argument("--transfer-reference", nargs="*", default=[], choices=sorted(CONTACT_MODELS),
                    help="also evaluate the held-out set in the C reference loop (oracle "
                    "vision) under these contact models, and the MJX loop with the same "
                    "vision beside it")  # fmt: skip
    ap.add_argument("--n-heldout", type=int, default=d.n_heldout)
    ap.add_argument("--heldout-seed", type=int, default=d.heldout_seed)
    ap.add_argument("--eval-duration", type=float, default=d.eval_duration_s)
    ap.add_argument("--jax-cache", type=pathlib.Path, help="persistent compilation cache dir")
    ap.add_argument("--max-hours", type=float, default=budget.DEFAULT_MAX_HOURS,
                    help="refuse a run that cannot finish within this time at the fastest "
                    "measured rate")  # fmt: skip
    cli.add_output_flags(ap)
    if "--quick" in (sys.argv[1:] if argv is None else argv):
        ap.set_defaults(**QUICK)  # explicit flags still win
    a = ap.parse_args(argv)
    if a.force and a.resume:
        ap.error("--force starts over and --resume continues: give one of them")
    loss = tuning.LossConfig() if a.absolute else tuning.LossConfig.relative_preset()
    try:
        if a.loss_config:
            loss = tuning.LossConfig.from_dict(outputs.read_json(a.loss_config, "--loss-config"))
        loss = loss.with_overrides(a.weights)
    except (vaufic_jax.Error, TypeError, ValueError) as e:
        ap.error(f"--loss-config / --weights: {e}")
    names = tuning.DEFAULT_NAMES + (() if a.no_force_gains else tuning.FORCE_NAMES)
    names += tuning.DAMPING_NAMES if a.tune_damping else ()
    est = tuning.EstimatorConfig(
        name=a.estimator, samples=a.samples, sigma=a.smoothing_sigma, bias_tol=a.bias_tol,
        autodiff=a.autodiff,
    )  # fmt: skip
    cfg = tuning.TunerConfig(
        names=names, method=a.method, steps=a.steps, n_train=a.n_train, train_seed=a.train_seed,
        duration_s=a.duration, learning_rate=a.lr, lr_decay=a.lr_decay,
        backtrack=None if a.backtrack < 0 else a.backtrack, stratify=not a.no_stratify,
        aggregate=a.aggregate,
        clip_factor=a.clip_factor or None, estimator=est, seed=a.seed, population=a.population,
        sigma0=a.sigma0, temperature=a.temperature, vision=a.vision,
        contact=a.contact[0] if len(a.contact) == 1 else tuple(a.contact),
        train_exact=a.train_exact, eval_contact=a.eval_contact,
        damp_velocity_error=a.damp_velocity_error,
        checkpoint=not a.no_checkpoint, env_batch=a.env_batch, truncate_s=a.truncate or None, loss=loss,
        n_heldout=a.n_heldout, heldout_seed=a.heldout_seed, eval_duration_s=a.eval_duration,
        start=tuning.load_values(a.start) if a.start else None,
    ).validate()  # fmt: skip
    return cfg, a


def run_identity(cfg: tuning.TunerConfig) -> dict:
    """What a tuning folder holds: the configuration, less what a resume may change."""
    return {"kind": "optimize_gains", "config": checkpoint.resume_key(cfg.to_json())}


def _adopt(folder: pathlib.Path) -> dict | None:
    """The run of a folder written before run manifests: its checkpoint's configuration."""
    saved = checkpoint.read_config(folder / "checkpoint")
    return (
        None
        if saved is None
        else {"kind": "optimize_gains", "config": checkpoint.resume_key(saved)}
    )


def main() -> None:
    cfg, a = parse_config()
    if a.jax_cache:
        jax.config.update("jax_compilation_cache_dir", str(a.jax_cache))
    est = budget.check(tuning.estimate(cfg), device=jax.devices()[0], max_hours=a.max_hours,
                       what="this tuning run")  # fmt: skip
    with outputs.OutDir(a.out, run=run_identity(cfg), force=a.force, adopt=_adopt) as out:
        for name in ("checkpoint", "checkpoint.new", "checkpoint.old"):
            out.file(name)
        if a.resume and checkpoint.find_checkpoint(a.out / "checkpoint") is None:
            raise tuning.TuningError(f"--resume: {a.out} holds no checkpoint to continue")
        if out.state != "new":
            print(f"resuming {a.out} from its checkpoint (same settings)")
            out.reopen()
        out.progress(checkpoint="written after every step", steps=cfg.steps)
        print(f"cost: {est.text()}")
        _run(cfg, a, out)


def _run(cfg: tuning.TunerConfig, a: argparse.Namespace, out: outputs.OutDir) -> None:
    t0 = time.perf_counter()
    res = tuning.tune(cfg, a.out, resume=True)
    train_s = time.perf_counter() - t0
    plots.plot_loss(res.history, cfg.loss, out.file("loss.png"))

    table1 = controller.make_params()
    summary = {
        "config": cfg.to_json(),
        "provenance": out.manifest["provenance"],
        "machine": out.manifest["provenance"]["machine"],
        "train": {
            "method": cfg.method,
            "autodiff": _autodiff_used(cfg),
            "compile_s": res.compile_s,
            "wall_s": train_s,
            "step_wall_s": [h["wall_s"] for h in res.history],
            "resumed_from_step": res.resumed_from,
            "loss": [h["loss"] for h in res.history],
            "rollouts": [h["rollouts"] for h in res.history],
            "history": res.history,
        },
        "table1": tuning.params_json(table1, cfg.names),
        "tuned": tuning.params_json(res.best_params, cfg.names),  # the best training step
        "tuned_step": res.best_step,
        "last": tuning.params_json(res.params, cfg.names),  # last update / CMA-ES mean
        "tuned_all": controller.params_to_json(res.best_params),  # every gain the run used
    }
    if cfg.n_heldout:
        t1 = time.perf_counter()
        summary["heldout"] = ho = tuning.compare(cfg, table1, res.best_params)
        summary["heldout"]["wall_s"] = time.perf_counter() - t1
        plots.plot_heldout(ho, ("table1", "tuned"), out.file("heldout.png"), cfg.eval_duration_s)
        summary["transfer"] = tuning.transfers(
            cfg, table1, res.best_params, a.transfer_contact, a.transfer_reference
        )
        for name, h in {ho["contact"]: ho, **summary["transfer"]}.items():
            print(f"held-out, {name} contact:")
            for k, g in h["goals"].items():
                if isinstance(g, dict) and g["met"] is not None:
                    print(f"  {k:26s} table1 {g['table1']:8.4g}  tuned {g['tuned']:8.4g}  "
                          f"goal {g['goal']}: {'met' if g['met'] else 'missed'}")  # fmt: skip
    summary["wall_s"] = time.perf_counter() - t0
    out.write_text("summary.json", json.dumps(summary, indent=1, default=_default))
    out.complete(steps=len(res.history))
    print(f"{summary['wall_s']:.0f} s in all; wrote {a.out}/summary.json, loss.png"
          + (", heldout.png" if cfg.n_heldout else ""))  # fmt: skip


def _autodiff_used(cfg: tuning.TunerConfig) -> str | None:
    """How adam's first-order gradients were taken (None: no gradient taken)."""
    if cfg.method != "adam" or cfg.estimator.name == "zeroth_order":
        return None
    n_params = tuning.flatten_theta(cfg.start_theta())[0].size
    return tuning.gradients.resolve_autodiff(cfg.estimator.autodiff, n_params)


def _default(o):
    if dataclasses.is_dataclass(o):
        return dataclasses.asdict(o)
    return float(o)


if __name__ == "__main__":
    cli.run(main)
