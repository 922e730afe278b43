"""Batched evaluation of VA-UFIC on N random curvatures (vaufic_jax.batch.evaluate).

    python experiments/batch_eval.py --n 256 --out results/batch --chunk 64 --vision oracle

writes DIR/rows.csv (one row per environment: metrics, the tanks' ledger, success reasons,
seeds, surface, start pose, q0), DIR/summary.json (counts, success rates, per-kind table,
distributions, the gains used, provenance, times, env-steps/s), DIR/summary.md (the per-kind
table) and DIR/dist_*.png, each atomically once every chunk is in. While it runs, finished
chunks are kept in DIR/chunks/ and DIR/run.json says partial (n expected, n written): the
same command continues a killed run from its finished chunks, to the rows an uninterrupted
run writes. DIR is locked while a run writes it; a DIR holding another run is refused
(--force replaces it), one holding this run finished is left as it is.

Before compiling it prints the run's cost (env-steps, padding, the trajectories' memory, a
lower bound on the time) and refuses a run that cannot fit the memory or --max-hours. --devices K shards each chunk over K devices; on a
CPU-only machine it makes K virtual CPU devices (XLA_FLAGS, set here before jax is imported).
--params FILE evaluates tuned gains (the summary.json of tuning/optimize_gains.py, or a
checkpoint's params.json) instead of Table I. --indices re-runs chosen rows of an n-environment
run (environment i depends on (seed, i) alone, so row i is the same row as in the full run,
up to float rounding across chunk sizes):

    python experiments/batch_eval.py --n 10000 --indices 17,4033 --out results/rerun
    python experiments/batch_eval.py --n 10000 --indices @step_rows.txt --out results/step

--chunk defaults to as few chunks as fit 64
environments per CPU device or 16,384 per GPU (the device's rate grows with the batch).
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
import contextlib
import pathlib

import vaufic_jax

# isort: split
import jax
import numpy as np
from vaufic_jax.scenes import KINDS

from vaufic_jax import batch, budget, cli, tuning
from vaufic_jax.contact import CONTACT_MODELS
from vaufic_jax.vision.modes import IN_LOOP_MODES


def parse_indices(spec: str) -> np.ndarray:
    """Indices from "17,4033,100-199" (ranges inclusive) or "@FILE" (the same, or one per
    line; "#" starts a comment)."""
    if spec.startswith("@"):
        lines = pathlib.Path(spec[1:]).read_text().splitlines()
        spec = ",".join(line.split("#", 1)[0] for line in lines)
    out: list[int] = []
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ValueError(f"bad index or range {part!r} (want 17 or 100-199)")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return np.asarray(out, np.int64)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, required=True, help="number of environments")
    ap.add_argument("--indices", default=None,
                    help="run only these environments of the n: 17,4033,100-199 or @FILE")  # fmt: skip
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--chunk", type=int, default=None,
                    help="envs per compiled chunk (default: auto, config.auto_chunk)")  # fmt: skip
    ap.add_argument("--vision", default="jax", choices=IN_LOOP_MODES)
    ap.add_argument("--contact", default=batch.BatchConfig.contact, choices=sorted(CONTACT_MODELS),
                    help="pad-surface contact model of the loop (docs/contact.md)")  # fmt: skip
    ap.add_argument("--duration", type=float, default=20.0, help="s (the paper: 20)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--devices", type=int, default=None, help="shard over the first K devices")
    ap.add_argument(
        "--noise", type=float, default=batch.DEFAULT_OBSERVER_NOISE_NM, help="torque noise, N m"
    )
    ap.add_argument("--kinds", default=",".join(KINDS), help="comma list of surface kinds")
    ap.add_argument("--resample", type=int, default=0,
                    help="redraws of an environment whose setup fails (0: flag it)")  # fmt: skip
    ap.add_argument("--depth", type=int, default=2, help="chunks in flight")
    ap.add_argument("--workers", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--params", type=pathlib.Path,
                    help="tuned gains: a tuning summary.json or checkpoint params.json")  # fmt: skip
    ap.add_argument("--profile", type=pathlib.Path,
                    help="write an XLA profiler trace of the run here (TensorBoard / XProf)")  # fmt: skip
    cli.add_table1_for(ap)
    ap.add_argument("--max-hours", type=float, default=budget.DEFAULT_MAX_HOURS,
                    help="refuse a run that cannot finish within this time at the fastest "
                    "measured rate")  # fmt: skip
    ap.add_argument("--no-progress", action="store_true")
    cli.add_output_flags(ap)
    args = ap.parse_args()
    if args.workers:
        ap.error(
            "--workers is gone: environments are now prepared on the device in batched JAX "
            "(vaufic_jax.batch.environments), overlapped with the rollouts; drop the flag"
        )
    try:
        params = tuning.load_params(args.params, fill=args.table1_for) if args.params else None
    except (tuning.TuningError, vaufic_jax.Error) as e:
        ap.error(f"--params: {e}")
    config = batch.BatchConfig(
        n=args.n, seed=args.seed, vision=args.vision, contact=args.contact,
        duration_s=args.duration, params=params,
        chunk_size=args.chunk, devices=args.devices, observer_noise_nm=args.noise,
        kinds=tuple(k.strip() for k in args.kinds.split(",") if k.strip()),
        resample_attempts=args.resample, pipeline_depth=args.depth,
    )  # fmt: skip
    try:
        config.validate()
    except batch.BatchConfigError as e:
        ap.error(str(e))
    indices = None
    if args.indices is not None:
        try:
            indices = parse_indices(args.indices)
        except (OSError, ValueError) as e:
            ap.error(f"--indices: {e}")
        if len(np.unique(indices)) != indices.size:
            ap.error(f"--indices names an environment twice: {args.indices!r}")
        if indices.size == 0 or indices.max() >= args.n:
            ap.error(f"--indices must name environments in [0, {args.n}), got {args.indices!r}")

    def on_start(state, est, n_done):
        if state == "resumed":
            print(f"resuming {args.out}: {n_done} rows from an earlier run of this command")
        if est is not None:
            print(f"cost: {est.text()}")
            if est.n_padded:
                print(
                    f"note: {est.n_padded} of the {est.env_steps // config.loop_config().n_steps} "
                    f"environments computed are padding (chunks of {config.rounded_chunk()}; a "
                    "smaller --chunk computes less)"
                )

    trace = jax.profiler.trace(str(args.profile)) if args.profile else contextlib.nullcontext()
    with trace:
        res = batch.evaluate_to(
            args.out, config, indices=indices, force=args.force, max_hours=args.max_hours,
            progress=not args.no_progress, on_start=on_start,
        )  # fmt: skip
    summary = res.summary
    if res.state == "done":
        c = summary["counts"]
        print(
            f"{args.out} already holds this run, complete ({c['n']} envs, {c['n_success']} "
            "success); nothing to do (--force runs it again)"
        )
        return
    c, t = summary["counts"], summary["timing"]
    print(batch.per_kind_table(summary))
    rate = (
        f"compile {t['compile_wall_s']:.1f} s, run {t['run_s']:.1f} s, wall {t['wall_s']:.1f} s; "
        f"{t['env_steps_per_s'] or 0:,.0f} env-steps/s end to end, "
        f"{t['device_env_steps_per_s'] or 0:,.0f} on {len(t['devices'])} device(s) "
        f"(idle {t['device_idle_s']:.2f} s)"
        if "run_s" in t
        else "no chunk left to run"
    )
    print(
        f"{c['n']} envs: {c['n_success']} success ({summary['success_rate']:.1%}), "
        f"{c['n_setup_failed']} setup failed, {c['n_failed']} failed, {c['n_nonfinite']} "
        f"non-finite, {c['n_chunk_crashed']} in crashed chunks, {c['n_tank_crossed']} crossed "
        f"a tank limit; {rate}"
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    cli.run(main)
