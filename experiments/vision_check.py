"""Cross-check the Open3D and JAX vision pipelines on the same noisy frames; frame rates.

    python experiments/vision_check.py --out DIR [--poses 40] [--family-poses 8]

Writes DIR/vision.json: per resolution, the angle between the two pipelines' normals and each
against the analytic normal at the patch centre (mean, p95, max, deg), each pipeline's l_s,
their frame rates (JAX also batched), beside the paper's 3 FPS / 300 ms; and the JAX depth vs
C MuJoCo mj_multiRay. Prints a summary.
"""

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split
import argparse
import pathlib

import numpy as np

from vaufic_jax import cli, outputs
from vaufic_jax import scenes as sc
from vaufic_jax.vision import crosscheck as cc
from vaufic_jax.vision.camera import CameraIntrinsics
from vaufic_jax.vision.depth_noise import DepthNoiseParams


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--poses", type=int, default=40, help="poses over the paper surface")
    ap.add_argument("--family-poses", type=int, default=8, help="poses per family surface")
    ap.add_argument("--mount-poses", type=int, default=20, help="paper poses, scene's camera mount")
    ap.add_argument("--resolutions", nargs="+", default=["212x120", "424x240"])
    ap.add_argument("--batch", type=int, default=64, help="frames vmapped in the JAX timing")
    ap.add_argument("--seed", type=int, default=0)
    cli.add_output_flags(ap)
    args = ap.parse_args()
    cli.write_results(args, __file__, lambda out: _run(args, out))


def _run(args: argparse.Namespace, out: outputs.OutDir) -> None:
    rng = np.random.default_rng(args.seed)
    noise = DepthNoiseParams()
    scenes = {"paper": (sc.paper_surface(), None)}
    scenes.update({k: (s, None) for k, s in cc.family_surfaces().items()})
    scenes = {
        k: (s, cc.sample_poses(s, args.poses if k == "paper" else args.family_poses, rng))
        for k, (s, _) in scenes.items()
    }
    mount = cc.scene_mount()
    mount_scene = {
        "paper": (
            scenes["paper"][0],
            cc.sample_poses(scenes["paper"][0], args.mount_poses, rng, (0.0, 0.03), mount=mount),
        )
    }
    report = {
        "machine": cc.machine(),
        "paper": {"fps": cc.PAPER_FPS, "loop_ms": cc.PAPER_LOOP_MS},
        "setup": {
            "camera_to_surface_m": [0.1, 0.2],
            "max_tilt_deg": 25.0,
            "tool_axis": "camera optical axis (R_ee_c = I, camera centred on the tool axis)",
            "noise": {k: float(np.asarray(v)) for k, v in vars(noise).items()},
            "poses": {k: len(p) for k, (_, p) in scenes.items()},
            "scene_mount": {
                "p_ee_c_m": mount[0].tolist(),
                "R_ee_c": mount[1].tolist(),
                "ee_to_surface_m": [0.0, 0.03],
                "poses": args.mount_poses,
            },
            "seed": args.seed,
        },
        "resolutions": {},
    }
    for res in args.resolutions:
        intr = CameraIntrinsics.preset(res)
        frames = cc.render_frames(scenes, intr, noise, args.seed)
        rows = cc.compare(frames, intr)
        by_scene = {k: cc.summarize([r for r in rows if r["scene"] == k]) for k in scenes}
        report["resolutions"][res] = {
            "all": cc.summarize(rows),
            "paper": by_scene["paper"],
            "family": cc.summarize([r for r in rows if r["scene"] != "paper"]),
            "by_scene": by_scene,
            "timing": cc.timing(frames, intr, args.batch),
        }
        mount_frames = cc.render_frames(mount_scene, intr, noise, args.seed + 1)
        report["resolutions"][res]["paper_scene_mount"] = cc.summarize(
            cc.compare(mount_frames, intr)
        )
    low = CameraIntrinsics.preset(args.resolutions[0])
    report["depth_jax_vs_mujoco"] = cc.depth_agreement(
        sc.paper_surface(), scenes["paper"][1][:10], low
    )
    report["machine"]["load_average_1_5_15_end"] = cc.machine()["load_average_1_5_15"]
    out.write_json("vision.json", report)

    print(f"paper: {cc.PAPER_FPS:.0f} FPS, {cc.PAPER_LOOP_MS:.0f} ms loop")
    for res, r in report["resolutions"].items():
        a, t = r["all"], r["timing"]
        print(
            f"{res}: valid o3d {a['valid_rate_open3d']:.2f} jax {a['valid_rate_jax']:.2f} | "
            f"o3d-jax {a['open3d_vs_jax_deg']['mean']:.2f}/{a['open3d_vs_jax_deg']['p95']:.2f}/"
            f"{a['open3d_vs_jax_deg']['max']:.2f} deg | vs analytic o3d "
            f"{a['open3d_vs_analytic_deg']['mean']:.2f}/{a['open3d_vs_analytic_deg']['p95']:.2f} "
            f"jax {a['jax_vs_analytic_deg']['mean']:.2f}/{a['jax_vs_analytic_deg']['p95']:.2f} "
            f"deg (mean/p95) | l_s o3d {a['l_s_open3d']['mean']:.2e} jax {a['l_s_jax']['mean']:.2e}"
        )
        m = r["paper_scene_mount"]
        print(
            f"  scene mount (paper): valid o3d {m['valid_rate_open3d']:.2f} jax "
            f"{m['valid_rate_jax']:.2f} | vs analytic o3d {m['open3d_vs_analytic_deg']['mean']:.2f}"
            f"/{m['open3d_vs_analytic_deg']['p95']:.2f} jax {m['jax_vs_analytic_deg']['mean']:.2f}"
            f"/{m['jax_vs_analytic_deg']['p95']:.2f} deg"
        )
        print(
            f"  FPS: open3d {t['open3d']['fps']:.1f} ({t['open3d']['ms_per_frame']:.0f} ms; "
            f"2 mm voxels {t['open3d_voxel_2mm']['fps']:.1f}), "
            f"jax {t['jax']['fps_single']:.0f} single, "
            f"{t['jax']['fps_per_frame_batched']:.0f} per frame batched x{t['jax']['batch']}; "
            f"render jax {t['render_ms']['jax_single']:.0f} ms, "
            f"mujoco {t['render_ms']['mujoco_multiray']:.0f} ms"
        )
    d = report["depth_jax_vs_mujoco"]
    print(
        f"depth jax vs mujoco: median {d['median_abs_err_m']:.1e} m, "
        f"beyond {d['tol_m']:.0e} m: {100 * d['frac_pixels_beyond_tol_or_validity_differs']:.2f} %"
    )
    print(f"wrote {args.out / 'vision.json'}")


if __name__ == "__main__":
    cli.run(main)
