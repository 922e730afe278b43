"""Table I's loss terms per training curvature: which curvature sets which term's mean.

    python tuning/table1_terms.py --out DIR     # DIR/table1_terms.json
    python tuning/table1_terms.py --out DIR --contact mujoco --n 3   # under MuJoCo's contact

The default training set (11 curvatures, one per kind) x 20 s, JAX vision, under three loop
settings: the training loop (smooth law, 1 solver iteration), the exact law with 1
iteration, and the exact law with the scene's iterations (the evaluation's). Prints each
setting's mean terms; the JSON holds every curvature's (docs/tuning.md cites it: in
absolute form the step curvature's settled force error is ~100x the others'; under MuJoCo's
contact the training loop and the evaluation's differ, which is why CMA-ES can train on the
evaluation's, `--train-exact`).
"""

import argparse
import pathlib
import time

import vaufic_jax  # noqa: F401  (sets the XLA CPU flag before jax loads)

# isort: split
import jax
import numpy as np

from vaufic_jax import cli, controller, report, rollout, tuning
from vaufic_jax.contact import CONTACT_MODELS
from vaufic_jax.controller import ControllerOptions, Smoothing
from vaufic_jax.tuning.loss import make_loss_fn
from vaufic_jax.tuning.problem import eval_model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--contact", default="smooth", choices=sorted(CONTACT_MODELS))
    ap.add_argument("--n", type=int, default=tuning.TunerConfig().n_train, help="curvatures")
    cli.add_output_flags(ap)
    a = ap.parse_args()
    cli.write_results(
        a, __file__, lambda folder: folder.write_json("table1_terms.json", table1_terms(a))
    )


def table1_terms(a: argparse.Namespace) -> dict:
    """Table I's loss terms on the training curvatures under the three loops."""
    cfg = tuning.TunerConfig()
    scenes, keys, kinds = tuning.scenes_from_seed(cfg.train_seed, a.n, stratify=cfg.stratify)
    base = controller.make_params()
    theta = tuning.from_params(base, cfg.names)
    smooth = ControllerOptions(smoothing=Smoothing(enabled=True, temperature=cfg.temperature))
    absolute = tuning.LossConfig()  # the terms are the same in either form
    out = {"kinds": list(kinds), "duration_s": a.duration, "contact": a.contact,
           "machine": report.machine()}  # fmt: skip
    for name, model, opts in [
        ("training_loop", tuning.train_model(), smooth),  # 1 solver iteration
        ("exact_law_1_iteration", tuning.train_model(), ControllerOptions()),
        ("exact_law_scene_iterations", eval_model(), ControllerOptions()),
    ]:
        config = rollout.LoopConfig(
            duration_s=a.duration, vision=cfg.vision, options=opts, contact=a.contact
        )
        loss = make_loss_fn(model, config.validate(), absolute, base)
        f = tuning.make_value(loss, cfg.env_batch).lower(theta, scenes, keys).compile()
        t0 = time.perf_counter()
        _, info = jax.block_until_ready(f(theta, scenes, keys))
        out[f"{name}_run_s"] = time.perf_counter() - t0
        terms = {k: np.asarray(v).tolist() for k, v in info["terms"].items()}
        out[name] = terms
        print(name, {k: round(float(np.mean(v)), 3) for k, v in terms.items()}, flush=True)
    return out


if __name__ == "__main__":
    cli.run(main)
