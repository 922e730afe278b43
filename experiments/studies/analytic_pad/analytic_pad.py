"""The "mujoco_analytic" pad's calibration: static compression and sliding chatter per variant.

    python experiments/studies/analytic_pad/analytic_pad.py \\
        --out experiments/studies/analytic_pad/results/default

Each variant changes the scene model's pad pairs, which `contact.mujoco_analytic` keeps as
they are: the depth scale s (timeconst / sqrt(s), solimp width / s: the same force at 1 / s
of the depth) and the friction rows' solref (solreffriction). Two runs in the C reference
loop (Table I, oracle vision, every 1 kHz step):
- the static compression: the robot pushes 15 N on a flat surface, no motion, 4 s; the
  surface height minus the ee's over the last 0.5 s (as tests/physics/test_contact.py measures it);
- the chatter: the paper's experiment, 12 s; the true normal force's standard deviation in
  each second from 6 s on (the wiping starts near 7 s).
Also the first-contact impact peak of the true normal force (1 kHz). The variants: the
scene's pad (depth scale 1, friction rows as the normal row, MuJoCo's default: the model's),
the depth scale 3 (the height field's static compression) with the friction rows as the
normal row, and the depth scale 3 with friction time constants 0.03, 0.05 and 0.1 s.
Writes DIR/analytic_pad.{json,md}.
"""

import argparse
import pathlib

import vaufic_jax  # noqa: F401  (sets the XLA CPU flag before jax loads)

# isort: split
import jax.numpy as jnp
import numpy as np
from vaufic_jax.scenes import surfaces

from vaufic_jax import cli, controller, experiment, outputs, report
from vaufic_jax.policy import WipingPolicy, paper_policy
from vaufic_jax.reference.loop import reference_rollout

SAME_AS_NORMAL = (0.0, 0.0)  # solreffriction 0 0: MuJoCo uses solref for the friction rows
VARIANTS = ((1.0, SAME_AS_NORMAL), (3.0, SAME_AS_NORMAL), (3.0, (0.03, 1.0)),
            (3.0, (0.05, 1.0)), (3.0, (0.1, 1.0)))  # fmt: skip


def pad_model(surface, depth_scale: float, friction_solref: tuple[float, float]):
    """The scene's C model for `surface` with the pad pairs of a variant."""
    cm = experiment.model_for(surface)
    cm.pair_solref[:, 0] /= np.sqrt(depth_scale)
    cm.pair_solimp[:, 2] /= depth_scale
    cm.pair_solreffriction[:] = friction_solref
    return cm


def _run(cm, surface, start, policy, duration_s):
    q0 = np.asarray(experiment.make_scene(cm, surface, start).q0)
    return reference_rollout(
        controller.make_params(), surface, q0, policy, model=cm, duration_s=duration_s,
        record_every=1, contact="mujoco_analytic",
    )  # fmt: skip


def measure(depth_scale: float, friction_solref: tuple[float, float]) -> dict:
    still = WipingPolicy(
        force_ee=jnp.array([0, 0, 15.0, 0, 0, 0]), radius_m=jnp.asarray(0.0),
        omega_rad_s=jnp.asarray(0.0), drift_m_s=jnp.asarray(0.0),
    )  # fmt: skip
    flat, paper = surfaces.flat(0.02), surfaces.paper_surface()
    press = _run(pad_model(flat, depth_scale, friction_solref), flat,
                 experiment.StartPose(tilt_deg=0.0, clearance_m=0.005), still, 4.0)  # fmt: skip
    wipe = _run(pad_model(paper, depth_scale, friction_solref), paper, experiment.StartPose(),
                paper_policy(), 12.0)  # fmt: skip
    late = slice(-500, None)
    t, f = wipe["t_s"], wipe["f_true_ee"][:, 2]
    gap_m = press["surface_height_m"][late] - press["p_0_ee"][late, 2]
    return {
        "depth_scale": depth_scale,
        "friction_solref": list(friction_solref),
        "compression_mm": 1e3 * float(np.mean(gap_m)),
        "force_n": float(np.mean(press["f_true_ee"][late, 2])),
        "wiping_force_std_n": [float(f[(t >= a) & (t < a + 1)].std()) for a in range(6, 12)],
        "lateral_force_max_n": float(np.abs(wipe["f_true_ee"][t >= 6, :2]).max()),
        "impact_peak_n": float(f[t < 1.0].max()),
    }


def markdown(rows: list[dict]) -> str:
    lines = ["| depth scale | friction rows' solref | compression at 15 N [mm] | true force std, "
             "6-7 / 7-8 / ... / 11-12 s [N] | lateral force max, 6-12 s [N] | impact [N] |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        fr = "as the normal row" if r["friction_solref"] == [0.0, 0.0] else (
            f"{r['friction_solref'][0]:g} {r['friction_solref'][1]:g}")  # fmt: skip
        std = " / ".join(f"{s:.2f}" for s in r["wiping_force_std_n"])
        lines.append(f"| {r['depth_scale']:g} | {fr} | {r['compression_mm']:.2f} | {std} | "
                     f"{r['lateral_force_max_n']:.1f} | {r['impact_peak_n']:.0f} |")  # fmt: skip
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=pathlib.Path, required=True)
    cli.add_output_flags(ap)
    a = ap.parse_args()
    if not cli.write_results(a, __file__, _measure_all):
        return
    print(f"wrote {a.out}/analytic_pad.json, analytic_pad.md")


def _measure_all(out: outputs.OutDir) -> None:
    rows = []
    for scale, fr in VARIANTS:
        rows.append(measure(scale, fr))
        print(markdown(rows[-1:]).splitlines()[-1], flush=True)
    doc = {"machine": report.machine(), "rows": rows}
    out.write_json("analytic_pad.json", doc)
    out.write_text(
        "analytic_pad.md",
        "# The mujoco_analytic pad per variant (C reference loop, Table I, oracle vision)\n\n"
        f"{markdown(rows)}\n",
    )


if __name__ == "__main__":
    cli.run(main)
