"""Which part of MuJoCo's pad contact makes the sliding pad chatter: the height field's
prism contacts, the pyramidal friction cone, or both.

    python experiments/studies/chatter/pad_contact.py --out experiments/studies/chatter/results/pad_contact

Runs Table I on the held-out flat curvature in the C reference loop (float64; `--loop mjx`:
the MJX loop, float32; oracle vision, exact law, every 1 kHz step recorded) under the
scene's MuJoCo contact and three changes of it: the surface as a MuJoCo plane at the flat
surface's height (one contact per pad sphere, no triangle edges), the elliptic friction
cone, and both. `--friction` adds Table I runs under the four at other sliding friction
coefficients; `--gains NAME=PATH` (a summary.json or params.json, as chatter.py's) runs
tuned gains beside Table I under the four, to see whether a smooth-trained improvement
holds under a MuJoCo contact that does not chatter. Per run: the
settled true-force error (RMSE, its part below 5 Hz, peak frequency; `chatter.py`'s
row), the fraction of samples with the pad off the surface, the pad's sliding speed, the
motion error and the first-contact impact. Writes DIR/pad_contact.{json,md}.

A plane is exact only for the flat kind, so this is a diagnosis, not a contact model for
curved surfaces (docs/contact.md, "What makes it chatter").
"""

import argparse
import dataclasses
import itertools
import pathlib

import vaufic_jax  # noqa: F401  (sets the XLA CPU flag before jax loads)

# isort: split
import jax
import mujoco
import numpy as np
from chatter import candidates, env_row  # chatter.py, beside this script: the same row, gains
from vaufic_jax.scenes import KINDS, surfaces

from vaufic_jax import cli, controller, outputs, robot, rollout
from vaufic_jax.policy import paper_policy
from vaufic_jax.reference.loop import reference_rollout_like
from vaufic_jax.tuning.problem import eval_config, make_rollout_batch, scenes_from_seed

HELDOUT_SEED = 1  # the tuner's held-out set (TunerConfig.heldout_seed)
SURFACE_X_M = 0.55  # the surface geom's base-frame x (wiping_scene.xml)


def probe_model(surface: surfaces.Surface, geom: str, cone: str, friction: float):
    """The scene's C model with the surface geom as `geom` ("hfield" or "plane", at the flat
    surface's height), the friction `cone` and the pad pairs' sliding `friction`."""
    m = robot.load_model(np.asarray(surfaces.hfield_data(surface)))
    m.opt.cone = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL,
                  "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}[cone]  # fmt: skip
    m.pair_friction[:, :2] = friction
    if geom == "plane":
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "surface")
        h_m = float(surfaces.height_0(surface, jax.numpy.array([SURFACE_X_M, 0.0])))
        m.geom_type[g] = mujoco.mjtGeom.mjGEOM_PLANE
        m.geom_pos[g] = [SURFACE_X_M, 0.0, h_m]
        m.geom_rbound[g] = 0.0  # a plane: no bounding sphere
    return m


def runner(scene: rollout.Scene, key, model, duration_s: float, loop: str):
    """params -> chatter.py's row of the settled true-force error, in the C reference loop or
    the MJX loop (one environment, `model` put on the device and compiled once)."""
    cfg = eval_config(duration_s=duration_s, vision="oracle", contact="mujoco")
    cfg = cfg.replace(record_every=1).validate()
    if loop == "mjx":
        fn = make_rollout_batch(rollout.put_model(model), cfg, paper_policy(), env_batch=1)
        batch = jax.tree.map(lambda a: a[None], (scene, key))

        def trajectory(params):
            return fn(params, *batch)

    else:
        fields = [f.name for f in dataclasses.fields(rollout.Trajectory) if f.name != "ledger"]

        def trajectory(params):
            out = reference_rollout_like(params, scene, paper_policy(), model=model, config=cfg)
            return rollout.Trajectory(**{k: out[k][None] for k in fields})

    return lambda params: env_row(trajectory(params), 0, "flat", cfg.dt_s)[0]


def markdown(rows: list[dict]) -> str:
    lines = ["| gains | surface geom | cone | friction | true force RMSE [N] | below 5 Hz [N] "
             "| peak [Hz] | off surface | slide speed [mm/s] | motion MAE x / y [mm] | impact [N] |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        head = f"| {r['gains']} | {r['geom']} | {r['cone']} | {r['friction']:g} |"
        if "true_total_rms_n" not in r:  # chatter.py's row of a run that never touched
            lines.append(f"{head} no contact |||||||")
            continue
        lines.append(
            f"{head} {r['true_total_rms_n']:.2f} | {r['true_slow_rms_n']:.2f} | "
            f"{r['true_peak_hz']:.0f} | {100 * r['off_surface_fraction']:.1f} % | "
            f"{r['slide_speed_mm_s']:.0f} | {r['motion_mae_x_mm']:.1f} / "
            f"{r['motion_mae_y_mm']:.1f} | {r['impact_peak_n']:.0f} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--duration", type=float, default=12.0, help="s per run")
    ap.add_argument("--friction", type=float, nargs="*", default=[],
                    help="more sliding friction coefficients (the scene's: 0.5)")  # fmt: skip
    ap.add_argument("--gains", nargs="*", default=[], help="NAME=PATH of tuned gains")
    ap.add_argument("--loop", choices=("reference", "mjx"), default="reference",
                    help="the C reference loop (float64) or the MJX loop (float32)")  # fmt: skip
    cli.add_output_flags(ap)
    a = ap.parse_args()
    params = candidates(argparse.Namespace(gains=a.gains, vary=[]))
    if not cli.write_results(a, __file__, lambda out: _run(a, out, params)):
        return
    print(f"wrote {a.out}/pad_contact.json, pad_contact.md")


def _run(a: argparse.Namespace, out: outputs.OutDir, params: dict) -> None:
    scenes, keys, kinds = scenes_from_seed(HELDOUT_SEED, len(KINDS), stratify=True)
    scene, key = jax.tree.map(lambda x: x[kinds.index("flat")], (scenes, keys))
    base = list(itertools.product(("hfield", "plane"), ("pyramidal", "elliptic"), (0.5,)))
    runs = [(name, *c) for name in params for c in base]
    runs += [("table1", g, c, mu) for mu in a.friction for g, c, _ in base]
    rows, runners = [], {}  # one runner (one compile) per contact setting
    for name, geom, cone, mu in runs:
        if (geom, cone, mu) not in runners:
            model = probe_model(scene.surface, geom, cone, mu)
            runners[geom, cone, mu] = runner(scene, key, model, a.duration, a.loop)
        row = runners[geom, cone, mu](params[name])
        rows.append({"gains": name, "geom": geom, "cone": cone, "friction": mu, **row})
        print(markdown(rows[-1:]).splitlines()[-1], flush=True)
    doc = {"kind": "flat", "heldout_seed": HELDOUT_SEED, "duration_s": a.duration,
           "gains": a.gains, "loop": a.loop, "vision": "oracle", "rows": rows,
           "params": {n: controller.params_to_json(p) for n, p in params.items()}}  # fmt: skip
    out.write_json("pad_contact.json", doc)
    out.write_text(
        "pad_contact.md",
        f"# The pad's chatter by contact setting (flat held-out curvature, "
        f"{a.duration:g} s, {a.loop} loop)\n\n{markdown(rows)}\n",
    )


if __name__ == "__main__":
    cli.run(main)
