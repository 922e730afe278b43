"""Batched evaluation of VA-UFIC on N random curvatures (vaufic_jax.batch.evaluate).

    python experiments/batch_eval.py --n 256 --out results/batch --chunk 16 --vision oracle

writes DIR/rows.csv (one row per environment: metrics, success reasons, seeds, surface),
DIR/summary.json (counts, success rates, distributions, machine, times, env-steps/s) and
DIR/dist_*.png. --devices K shards each chunk over K devices; on a CPU-only machine it makes K
virtual CPU devices (XLA_FLAGS, set here before jax is imported). --params FILE evaluates
tuned gains (the summary.json of tuning/optimize_gains.py, or a checkpoint's params.json)
instead of Table I.
"""

import os
import sys


def _virtual_cpu_devices(argv: list[str]) -> None:
    """Append --xla_force_host_platform_device_count=K for --devices K (before jax loads)."""
    k = None
    for i, a in enumerate(argv):
        if a == "--devices" and i + 1 < len(argv):
            k = argv[i + 1]
        elif a.startswith("--devices="):
            k = a.split("=", 1)[1]
    flags = os.environ.get("XLA_FLAGS", "")
    if k and k.isdigit() and "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={k}".strip()


_virtual_cpu_devices(sys.argv)

import argparse
import json
import pathlib

import vaufic_jax  # noqa: F401  (sets the XLA CPU flag before jax loads)

# isort: split
from vaufic_jax import batch, tuning


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, required=True, help="number of environments")
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--chunk", type=int, default=16, help="envs per jitted chunk")
    ap.add_argument("--vision", default="jax", choices=["jax", "oracle"])
    ap.add_argument("--duration", type=float, default=20.0, help="s (the paper: 20)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--devices", type=int, default=None, help="shard over the first K devices")
    ap.add_argument(
        "--noise", type=float, default=batch.DEFAULT_OBSERVER_NOISE_NM, help="torque noise, N m"
    )
    ap.add_argument("--workers", type=int, default=0, help="host processes preparing envs")
    ap.add_argument("--params", type=pathlib.Path,
                    help="tuned gains: a tuning summary.json or checkpoint params.json")  # fmt: skip
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    params = tuning.load_params(args.params) if args.params else None
    rows, summary = batch.evaluate(
        args.n, seed=args.seed, params=params, vision=args.vision, duration_s=args.duration,
        chunk_size=args.chunk, observer_noise=args.noise, devices=args.devices,
        progress=not args.no_progress, workers=args.workers,
    )  # fmt: skip
    summary["command"] = "python experiments/batch_eval.py " + " ".join(sys.argv[1:])
    batch.write_rows_csv(rows, args.out / "rows.csv")
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    batch.plot_distributions(rows, args.out)
    c, t = summary["counts"], summary["timing"]
    rate = summary["success_rate"]
    print(
        f"{c['n']} envs: {c['n_success']} success ({rate:.1%}), {c['n_setup_failed']} setup "
        f"failed, {c['n_failed']} failed; compile {t['compile_s']:.1f} s, run {t['run_s']:.1f} s, "
        f"{t['env_steps_per_s'] or 0:.0f} env-steps/s end to end "
        f"({t['device_env_steps_per_s'] or 0:.0f} waiting on {len(t['devices'])} device(s))"
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
