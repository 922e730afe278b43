"""The pad's force chatter against the speed it slides at, over several chatter.py runs.

    python experiments/studies/chatter/chatter_speed.py \\
        --out experiments/studies/chatter/results/speed/summary \\
        experiments/studies/chatter/results/speed/{omega2,omega1.5,omega1,omega0.5,velocity_error}

Reads each DIR/chatter.json (`chatter.py`, beside this script) and puts every candidate on one
pair of axes, whatever set its speed (a gain, the circle's rate --omega, or
--damp-velocity-error): the settled true force error's RMS against the mean tangential speed
of the ee (`metrics.sliding_speed_m_s`), means over the run's curvatures and each curvature
on its own. Writes DIR/speed.md (the candidates sorted by speed) and DIR/speed.png; the runs
must lie outside DIR.
"""

import argparse
import json
import pathlib

import numpy as np

from vaufic_jax import cli, outputs


def load(runs: list[pathlib.Path]) -> list[dict]:
    """One row per candidate of each run: its label, its law, means and per-curvature rows."""
    rows = []
    for run in runs:
        doc = json.loads((run / "chatter.json").read_text())
        for name, c in doc["candidates"].items():
            if "slide_speed_mm_s" not in c["mean"]:
                raise SystemExit(f"{run}: no sliding speed (a chatter.py run older than --omega)")
            vd = bool(doc.get("damp_velocity_error"))
            label = f"{name}, {doc.get('omega_rad_s', 2.0):g} rad/s"
            label += ", damping on xdot_d - xdot" if vd else ""
            rows.append({"label": label, "damp_velocity_error": vd, "mean": c["mean"],
                         "per_env": c["per_env"]})  # fmt: skip
    return sorted(rows, key=lambda r: r["mean"]["slide_speed_mm_s"])


def write_md(path: pathlib.Path, rows: list[dict]) -> None:
    lines = [
        "# Force chatter against sliding speed (means over each run's curvatures)",
        "",
        "| candidate, circle rate | sliding [mm/s] | true force, all [N] | > 5 Hz [N] "
        "| off the surface | motion x / y [mm] |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        m = r["mean"]
        lines.append(
            f"| {r['label']} | {m['slide_speed_mm_s']:.1f} | {m['true_total_rms_n']:.2f} "
            f"| {m['true_fast_rms_n']:.2f} | {m['off_surface_fraction']:.4f} "
            f"| {m['motion_mae_x_mm']:.1f} / {m['motion_mae_y_mm']:.1f} |"
        )
    outputs.write_atomic(path, "\n".join(lines) + "\n")


def plot(path: pathlib.Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    colors = plt.cm.tab20(np.linspace(0, 1, max(len(rows), 2)))
    for r, color in zip(rows, colors, strict=False):
        env = [e for e in r["per_env"] if not e["failed"]]
        marker = "s" if r["damp_velocity_error"] else "o"
        ax.plot(r["mean"]["slide_speed_mm_s"], r["mean"]["true_total_rms_n"], marker,
                color=color, label=r["label"])  # fmt: skip
        ax.plot([e["slide_speed_mm_s"] for e in env], [e["true_total_rms_n"] for e in env],
                ".", color=color, alpha=0.4)  # fmt: skip
    ax.set(xlabel="mean sliding speed of the ee [mm/s]", ylabel="settled true force RMSE [N]",
           title="chatter against sliding speed\n(large: means; small: curvatures; "
                 "squares: damping on xdot_d - xdot)")  # fmt: skip
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    with outputs.atomic_target(path) as tmp:
        fig.savefig(tmp, dpi=130)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("runs", nargs="+", type=pathlib.Path, help="chatter.py output folders")
    cli.add_output_flags(ap)
    args = ap.parse_args()
    missing = [str(r) for r in args.runs if not (r / "chatter.json").is_file()]
    if missing:
        ap.error(f"no chatter.json in {', '.join(missing)}")
    out_dir = args.out.resolve()
    inside = [str(r) for r in args.runs if out_dir in (r.resolve(), *r.resolve().parents)]
    if inside:
        ap.error(f"--out {args.out} holds the runs {', '.join(inside)}, but may hold this "
                 "script's outputs only (--force would remove them): choose another --out")  # fmt: skip
    rows = load(args.runs)

    def write(out: outputs.OutDir) -> None:
        write_md(out.file("speed.md"), rows)
        plot(out.file("speed.png"), rows)

    if not cli.write_results(args, __file__, write):
        return
    print((args.out / "speed.md").read_text())


if __name__ == "__main__":
    cli.run(main)
