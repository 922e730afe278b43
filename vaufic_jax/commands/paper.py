"""The paper's wiping experiment (Sec. III), its figures, metrics and ablations.

    vaufic-paper --out results/paper     # = python experiments/paper_wiping.py

writes fig2_yz.png, fig3_panels.png, metrics.json, metrics.md, wiping.mp4 (if the machine
can render), and, unless --no-ablations, the ablations and the curvature-family surfaces,
each atomically, into a locked folder (run.json: the run and its provenance). The same
command over its own finished run does nothing; a folder of another run is refused unless
--force. On a machine without a display, video renders offscreen (MUJOCO_GL=osmesa, set
by the entry point and the script before mujoco loads).
"""

import argparse
import pathlib
import sys
import time

import jax
import numpy as np
from tqdm import tqdm

from vaufic_jax import (
    budget,
    cli,
    controller,
    experiment,
    metrics,
    outputs,
    plots,
    render,
    report,
    rollout,
)  # fmt: skip
from vaufic_jax.contact import CONTACT_MODELS
from vaufic_jax.vision.modes import IN_LOOP_MODES

# The run's kind in its folder's manifest (`cli.run_identity`): the script's name, so that
# `vaufic-paper` and the script resume and recognise the same folders.
SCRIPT = "experiments/paper_wiping.py"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--vision", default="open3d", choices=["open3d", *IN_LOOP_MODES])
    ap.add_argument(
        "--contact", default=experiment.DEFAULT_CONTACT, choices=sorted(CONTACT_MODELS),
        help="pad-surface contact model (docs/contact.md)",
    )  # fmt: skip
    ap.add_argument("--duration", type=float, default=20.0, help="s (the paper: 20)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-ablations", action="store_true")
    ap.add_argument("--no-video", action="store_true")
    cli.add_output_flags(ap)
    args = ap.parse_args()
    try:
        loop = rollout.LoopConfig(duration_s=args.duration).validate()
    except rollout.LoopConfigError as e:
        ap.error(f"--duration: {e}")
    est = budget.estimate(
        n_envs=1, chunk_size=1, n_steps=loop.n_steps, record_every=loop.record_every,
        devices=(jax.devices()[0],),
    )  # fmt: skip
    budget.check(est, device=jax.devices()[0], what="the paper's experiment")
    cli.write_results(args, SCRIPT, lambda out: _run(args, out))


def _run(args: argparse.Namespace, out_dir: outputs.OutDir) -> None:
    params = controller.make_params()
    paper = experiment.family_surfaces()["paper"]

    t0 = time.perf_counter()
    bar = tqdm(
        total=1,
        desc=f"paper experiment ({args.vision} vision, {args.contact} contact)",
        unit="block",
    )

    def progress(i, n):
        bar.total = n
        bar.n = i
        bar.refresh()

    traj, cm, vstats = experiment.run(
        paper, params=params, vision=args.vision, contact=args.contact, duration_s=args.duration,
        seed=args.seed, progress=progress,
    )  # fmt: skip
    traj = jax.tree.map(np.asarray, traj)
    bar.close()
    wall = time.perf_counter() - t0
    main_m = metrics.trajectory_metrics(traj)
    plots.plot_yz(traj, paper, out_dir.file("fig2_yz.png"))
    plots.plot_panels(traj, params, out_dir.file("fig3_panels.png"))
    out = {
        "machine": report.machine(),
        "command": f"python {SCRIPT} " + " ".join(sys.argv[1:]),
        "vision": args.vision,
        "contact": args.contact,
        "params": controller.params_to_json(params),  # the gains used (Table I)
        "wall_time_s": wall,
        "main": main_m,
        "paper": metrics.PAPER,
    }
    if vstats is not None:
        out["vision_pipeline"] = vstats.summary()
    if not args.no_video:
        with out_dir.target("wiping.mp4") as tmp:
            why = render.render_video(cm, traj, tmp)
            if why is not None:  # a renderer that gave up part-way: no half a video
                tmp.unlink(missing_ok=True)
        out["video"] = "wiping.mp4" if why is None else f"skipped: {why}"
        print("video:", out["video"])

    if not args.no_ablations:
        bv = "jax" if args.vision == "open3d" else args.vision
        out["ablations"] = {"vision": bv}
        for name, opts in tqdm(experiment.ABLATIONS.items(), desc="ablations"):
            tr, _, _ = experiment.run(
                paper, params=params, options=opts, vision=bv, contact=args.contact,
                duration_s=args.duration, seed=args.seed,
            )  # fmt: skip
            out["ablations"][name] = metrics.trajectory_metrics(jax.tree.map(np.asarray, tr))
        fam = experiment.family_surfaces()
        tb = jax.tree.map(np.asarray, experiment.run_batch(
            list(fam.values()), params=params, vision=bv, contact=args.contact,
            duration_s=args.duration, seed=args.seed,
        ))  # fmt: skip
        out["surfaces"] = {"vision": bv}
        for i, (name, surf) in enumerate(fam.items()):
            tr_i = jax.tree.map(lambda a, i=i: a[i], tb)
            out["surfaces"][name] = metrics.trajectory_metrics(tr_i)
            path = out_dir.file(f"surface_{name}_yz.png")
            plots.plot_yz(tr_i, surf, path, title=f"surface: {name}")

    out_dir.write_json("metrics.json", out)
    out_dir.write_text("metrics.md", report.metrics_markdown(out))
    print(report.metrics_markdown(out))
    print(f"wrote {args.out}")
