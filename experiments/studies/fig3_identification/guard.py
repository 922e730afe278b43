"""The guards of a candidate default: batch success and force fidelity over 256 curvatures.

    python experiments/studies/fig3_identification/guard.py \\
        --out experiments/studies/fig3_identification/results/cpu/guard.json

Each candidate (controller-parameter overrides, `CANDIDATES`) runs the committed batch's
settings (`experiments/results/batch_cpu_smooth_256`: 256 sampled curvatures, seed 0, oracle
vision, smooth contact, 20 s, its start jitter and observer noise) through
`vaufic_jax.evaluate_batch`; the file keeps, per candidate, the counts, the success rate per
kind and the distributions the issue's guards read (true force RMSE from 0.5 s after the
first contact, its minimum, motion MAE, rho_align's full time). The committed batch is the
Table I row.
"""

import argparse
import pathlib
import time

import vaufic_jax  # first: sets the XLA CPU flag before jax loads

# isort: split
from vaufic_jax import controller, outputs

CANDIDATES = {
    "realign_rho=0.25": {"realign_rho": 0.25},
    "rho_align_0=0.03+realign_rho=0.3": {"rho_align_0": 0.03, "realign_rho": 0.3},
}
KEEP = ("force_true_rmse_settled_n", "force_true_min_settled_n", "motion_mae_x_mm",
        "motion_mae_y_mm", "motion_mae_z_mm", "rho_align_full_at_s", "contact_loss_fraction")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--only", default="", help="comma-separated candidates (default: all)")
    args = ap.parse_args()
    vaufic_jax.enable_compile_cache()
    prior = outputs.read_json(args.out) if args.out.exists() else {}
    doc = {"provenance": outputs.provenance(), "candidates": prior.get("candidates", {})}
    only = [c for c in args.only.split(",") if c]
    for name, overrides in CANDIDATES.items():
        if (only and name not in only) or name in doc["candidates"]:
            continue
        config = vaufic_jax.BatchConfig(
            n=256, seed=0, vision="oracle", duration_s=20.0, chunk_size=256,
            params=controller.make_params(**overrides),
        )  # fmt: skip
        t0 = time.perf_counter()
        _, summary = vaufic_jax.evaluate_batch(config, progress=False)
        doc["candidates"][name] = {
            "overrides": overrides,
            "wall_s": time.perf_counter() - t0,
            "counts": summary["counts"],
            "success_rate": summary["success_rate"],
            "per_kind": summary["per_kind"],
            "distributions": {k: summary["distributions"][k] for k in KEEP},
        }
        outputs.write_atomic(args.out, outputs.dumps(doc))
        print(name, summary["counts"]["n_success"], "/", summary["counts"]["n"], flush=True)


if __name__ == "__main__":
    main()
