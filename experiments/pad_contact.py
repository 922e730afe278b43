"""Which part of MuJoCo's pad contact makes the sliding pad chatter: the height field's
prism contacts, the pyramidal friction cone, or both.

    python experiments/pad_contact.py --out experiments/results/pad_contact

Runs Table I on the held-out flat curvature in the C reference loop (float64, oracle vision,
exact law, every 1 kHz step recorded) under the scene's MuJoCo contact and three changes of
it: the surface as a MuJoCo plane at the flat surface's height (one contact per pad sphere,
no triangle edges), the elliptic friction cone, and both. `--friction` adds runs at other
sliding friction coefficients. Per run: the settled true-force error (RMSE, its part below
5 Hz, peak frequency; `experiments/chatter.py`'s row), the fraction of samples with the pad
off the surface and the pad's sliding speed. Writes DIR/pad_contact.{json,md}.

A plane is exact only for the flat kind, so this is a diagnosis, not a contact model for
curved surfaces (docs/contact.md, "What makes it chatter").
"""

import argparse
import itertools
import json
import pathlib

import vaufic_jax  # noqa: F401  (sets the XLA CPU flag before jax loads)

# isort: split
import jax
import mujoco
import numpy as np
from chatter import env_row  # experiments/chatter.py: the same row
from vaufic_jax.scenes import KINDS, surfaces

from vaufic_jax import controller, robot, rollout
from vaufic_jax.policy import paper_policy
from vaufic_jax.reference.loop import reference_rollout_like
from vaufic_jax.tuning.problem import eval_config, scenes_from_seed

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


def run(scene: rollout.Scene, model, duration_s: float) -> dict:
    """Table I in the C reference loop; chatter.py's row of its settled true-force error."""
    cfg = eval_config(duration_s=duration_s, vision="oracle", contact="mujoco")
    cfg = cfg.replace(record_every=1).validate()
    out = reference_rollout_like(controller.make_params(), scene, paper_policy(), model=model,
                                 config=cfg)  # fmt: skip
    fields = [f.name for f in rollout.Trajectory.__dataclass_fields__.values()]
    tr = rollout.Trajectory(**{k: out[k][None] for k in fields if k != "ledger"})
    row, _ = env_row(tr, 0, "flat", cfg.dt_s)
    return row


def markdown(rows: list[dict]) -> str:
    lines = ["| surface geom | cone | friction | true force RMSE [N] | below 5 Hz [N] | peak [Hz] "
             "| off surface | slide speed [mm/s] |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        if "true_total_rms_n" not in r:  # chatter.py's row of a run that never touched
            lines.append(f"| {r['geom']} | {r['cone']} | {r['friction']:g} | no contact |||||")
            continue
        lines.append(
            f"| {r['geom']} | {r['cone']} | {r['friction']:g} | {r['true_total_rms_n']:.2f} | "
            f"{r['true_slow_rms_n']:.2f} | {r['true_peak_hz']:.0f} | "
            f"{100 * r['off_surface_fraction']:.1f} % | {r['slide_speed_mm_s']:.0f} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--duration", type=float, default=12.0, help="s per run")
    ap.add_argument("--friction", type=float, nargs="*", default=[],
                    help="more sliding friction coefficients (the scene's: 0.5)")  # fmt: skip
    a = ap.parse_args()
    scenes, _, kinds = scenes_from_seed(HELDOUT_SEED, len(KINDS), stratify=True)
    scene = jax.tree.map(lambda x: x[kinds.index("flat")], scenes)
    combos = list(itertools.product(("hfield", "plane"), ("pyramidal", "elliptic"), (0.5,)))
    combos += [(g, c, mu) for mu in a.friction for g, c in (("plane", "pyramidal"),
                                                              ("plane", "elliptic"))]  # fmt: skip
    rows = []
    for geom, cone, mu in combos:
        row = run(scene, probe_model(scene.surface, geom, cone, mu), a.duration)
        rows.append({"geom": geom, "cone": cone, "friction": mu, **row})
        print(markdown(rows[-1:]).splitlines()[-1], flush=True)
    a.out.mkdir(parents=True, exist_ok=True)
    doc = {"kind": "flat", "heldout_seed": HELDOUT_SEED, "duration_s": a.duration,
           "params": "Table I", "loop": "reference", "vision": "oracle", "rows": rows}  # fmt: skip
    (a.out / "pad_contact.json").write_text(json.dumps(doc, indent=1))
    (a.out / "pad_contact.md").write_text(
        f"# The pad's chatter by contact setting (flat held-out curvature, Table I, "
        f"{a.duration:g} s, C reference loop)\n\n{markdown(rows)}\n"
    )
    print(f"wrote {a.out}/pad_contact.json, pad_contact.md")


if __name__ == "__main__":
    main()
