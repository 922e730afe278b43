"""The pad's force chatter at 1 kHz: Table I against tuned gains, split into bands.

    python experiments/studies/chatter/chatter.py --out experiments/studies/chatter/results/mujoco \\
        --gains ensemble=tuning/results/contact_ensemble/summary.json --vary damping_ratio@01=3

Rolls the held-out curvatures of the tuner (`tuning.TunerConfig`'s seed and stratified
kinds) out with the exact law under --contact, recording every 1 kHz step, and splits each
settled true (and observer) force error into the slow band a force controller tracks and
the fast rest (`metrics.force_error_bands`: the 0.2 s moving mean, first null at 5 Hz), with
the error's dominant frequency and the time the pad spends off the surface (true normal
force < 0.5 N). Candidates: Table I, each --gains NAME=PATH (a summary.json or a
checkpoint's params.json), and each of them again with each --vary NAME[@AXES]=VALUE, one
at a time (AXES: digits of the (6,) entries, default 2, the pushing axis z; e.g.
damping_ratio@01=3 sets the tangential damping ratios). Also their motion, impact and
alignment (`metrics.trajectory_metrics`), the costs such a change may carry, and the speed
the pad slides at (`metrics.sliding_speed_m_s`). --omega sets the wiping circle's angular
rate (the paper's 2 rad/s: 0.08 m/s on r = 0.04 m), the sliding speed at the same gains;
--damp-velocity-error runs the law with `ControllerOptions.damp_velocity_error` (outside
the paper: D (xdot_d - xdot)). Writes DIR/chatter.json, DIR/chatter.md and DIR/chatter.png
(force on the first flat curvature, error spectra).
"""

import argparse
import pathlib
import platform
import sys
import time

import vaufic_jax  # noqa: F401  (sets the XLA CPU flag before jax loads)

# isort: split
import jax
import numpy as np

from vaufic_jax import cli, controller, metrics, outputs, plots, tuning
from vaufic_jax.contact import CONTACT_MODELS
from vaufic_jax.policy import wiping_policy
from vaufic_jax.tuning.problem import eval_config, eval_model, make_rollout_batch, scenes_from_seed

OFF_SURFACE_N = 0.5  # true normal force under which the pad is off the surface (rollout's)
PLOT_WINDOW_S = (6.0, 8.0)  # the force trace's window: wiping, past the start-up


def candidates(args) -> dict[str, controller.ControllerParams]:
    out = {"table1": {}}
    for spec in args.gains:
        name, sep, path = spec.partition("=")
        if not sep or not name or name == "table1":
            raise SystemExit(f"--gains takes NAME=PATH with NAME not table1, got {spec!r}")
        out[name] = tuning.load_values(path)
    for name, values in list(out.items()):
        for spec in args.vary:
            out[f"{name}+{spec}"] = {**values, **vary(values, spec)}
    return {k: controller.make_params(**v) for k, v in out.items()}


def vary(values: dict, spec: str) -> dict:
    """{name: value} of NAME[@AXES]=VALUE on top of `values` (Table I where silent)."""
    lhs, _, v = spec.partition("=")
    name, _, axes = lhs.partition("@")
    try:
        value = float(v)
    except ValueError:
        value = None
    if value is None or name not in controller.TABLE_I or any(a not in "012345" for a in axes):
        raise SystemExit(f"--vary takes NAME[@AXES]=VALUE of a controller parameter, got {spec!r}")
    old = np.asarray(values.get(name, controller.TABLE_I[name]), float)
    if old.ndim == 0:
        return {name: value}
    new = old.copy()
    new[[int(a) for a in axes or "2"]] = value
    return {name: new.tolist()}


def env_row(tr, i: int, kind: str, dt_s: float) -> tuple[dict, np.ndarray]:
    """Environment i's row and its settled true force error (empty without contact)."""
    one = jax.tree.map(lambda a: np.asarray(a[i]), tr)
    if not one.in_contact.any():
        return {"kind": kind, "failed": True}, np.zeros(0)
    settled = metrics.settled_mask(one.t_s, one.in_contact)
    m = metrics.trajectory_metrics(one)
    f_des = one.rho_frc * one.f_d_ee[:, 2]
    e_true = one.f_true_ee[:, 2] - f_des
    true = metrics.force_error_bands(e_true, settled, dt_s)
    obs = metrics.force_error_bands(one.f_ext_ee[:, 2] - f_des, settled, dt_s)
    row = {
        "kind": kind,
        "failed": bool(one.failed),
        **{f"true_{k}": v for k, v in true.items()},
        **{f"observer_{k}": v for k, v in obs.items() if k != "peak_hz"},
        "off_surface_fraction": float(np.mean(one.f_true_ee[settled, 2] < OFF_SURFACE_N)),
        "slide_speed_mm_s": 1e3 * metrics.sliding_speed_m_s(one.p_0_ee, one.R_0_ee, settled, dt_s),
        "motion_mae_x_mm": m["motion_mae_mm"][0],
        "motion_mae_y_mm": m["motion_mae_mm"][1],
        "impact_peak_n": m["impact_peak_n"],
        "alignment_mean_deg": m["alignment_error_deg"]["mean"],
    }
    return row, e_true[settled]


def spectrum(errs: list[np.ndarray], dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean power spectrum of settled force errors, on the shortest one's frequency grid."""
    n = min(len(e) for e in errs if len(e))
    power = np.mean([np.abs(np.fft.rfft(e[-n:])) ** 2 * dt_s / n for e in errs if len(e)], axis=0)
    return np.fft.rfftfreq(n, dt_s), power


def means(rows: list[dict]) -> dict[str, float]:
    keys = [k for k, v in rows[0].items() if isinstance(v, float)]
    ok = [r for r in rows if not r["failed"]]
    return {k: float(np.nanmean([r[k] for r in ok])) for k in keys} | {"n_ok": len(ok)}


def write_md(path: pathlib.Path, doc: dict) -> None:
    cols = [
        ("true_total_rms_n", "true force, all [N]"),
        ("true_slow_rms_n", "true < 5 Hz [N]"),
        ("true_fast_rms_n", "true > 5 Hz [N]"),
        ("true_peak_hz", "peak [Hz]"),
        ("observer_total_rms_n", "observer, all [N]"),
        ("off_surface_fraction", "off the surface"),
        ("slide_speed_mm_s", "sliding [mm/s]"),
        ("motion_mae_x_mm", "motion x [mm]"),
        ("motion_mae_y_mm", "motion y [mm]"),
        ("impact_peak_n", "impact [N]"),
        ("alignment_mean_deg", "alignment [deg]"),
    ]
    lines = [
        f"# Force chatter, {doc['contact']} contact ({len(doc['kinds'])} held-out curvatures x "
        f"{doc['duration_s']:g} s, 1 kHz, settled from {metrics.SETTLE_S} s after first contact; "
        f"circle at {doc['omega_rad_s']:g} rad/s"
        + ("; damping on xdot_d - xdot, outside the paper)" if doc["damp_velocity_error"] else ")"),
        "",
        "Means over the curvatures; the change against Table I in brackets.",
        "",
        "| gains | " + " | ".join(c[1] for c in cols) + " |",
        "|---|" + "---|" * len(cols),
    ]
    ref = doc["candidates"]["table1"]["mean"]
    for name, c in doc["candidates"].items():
        cells = []
        for k, _ in cols:
            v, r = c["mean"][k], ref[k]
            rel = (
                ""
                if name == "table1" or not r or k == "true_peak_hz"
                else f" ({(v - r) / abs(r):+.0%})"
            )
            cells.append(f"{v:.3g}{rel}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "Per kind, true force all / < 5 Hz / > 5 Hz [N]:", ""]
    names = list(doc["candidates"])
    lines += ["| kind | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for i, kind in enumerate(doc["kinds"]):
        cells = []
        for n in names:
            r = doc["candidates"][n]["per_env"][i]
            cells.append(
                "failed" if r["failed"] else
                f"{r['true_total_rms_n']:.2f} / {r['true_slow_rms_n']:.3f} / {r['true_fast_rms_n']:.2f}"
            )  # fmt: skip
        lines.append(f"| {kind} | " + " | ".join(cells) + " |")
    outputs.write_atomic(path, "\n".join(lines) + "\n")


def plot(path: pathlib.Path, traces: dict, spectra: dict, kind: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 4))
    for name, (t, f_true, _) in traces.items():
        w = (t >= PLOT_WINDOW_S[0]) & (t < PLOT_WINDOW_S[1])
        ax0.plot(t[w], f_true[w], lw=0.6, label=name)
    t, _, f_des = traces["table1"]
    w = (t >= PLOT_WINDOW_S[0]) & (t < PLOT_WINDOW_S[1])
    ax0.plot(t[w], f_des[w], "k--", lw=0.8, label="rho_frc f_d (Table I)")
    ax0.set(xlabel="t [s]", ylabel="true normal force [N]", title=f"{kind}, 1 kHz")
    ax0.legend(fontsize=7)
    for name, (freq, power) in spectra.items():
        ax1.loglog(freq[1:], power[1:], lw=0.7, label=name)
    ax1.axvline(1.0 / metrics.FORCE_BAND_WINDOW_S, color="k", ls=":", lw=0.8)
    ax1.set(xlabel="frequency [Hz]", ylabel="true force error PSD [N^2/Hz]",
            title="settled error, mean over curvatures")  # fmt: skip
    ax1.legend(fontsize=7)
    fig.tight_layout()
    plots.save_figure(fig, path, dpi=130)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--gains", nargs="*", default=[], help="NAME=PATH of tuned gains")
    ap.add_argument("--vary", nargs="*", default=[],
                    help="also each candidate with NAME[@AXES]=VALUE, one at a time")  # fmt: skip
    ap.add_argument("--kinds", default="", help="comma list: only these held-out kinds")
    ap.add_argument("--contact", default="mujoco", choices=sorted(CONTACT_MODELS))
    ap.add_argument("--n", type=int, default=11, help="held-out curvatures (11: one per kind)")
    ap.add_argument("--duration", type=float, default=20.0, help="s")
    ap.add_argument("--vision", default="jax", choices=("jax", "oracle", "none"))
    ap.add_argument("--omega", type=float, default=2.0,
                    help="the wiping circle's angular rate, rad/s (the paper's: 2)")  # fmt: skip
    ap.add_argument("--damp-velocity-error", action="store_true",
                    help="outside the paper: damp xdot_d - xdot (ControllerOptions)")  # fmt: skip
    cli.add_output_flags(ap)
    args = ap.parse_args()
    if not args.omega > 0:
        ap.error(f"--omega must be > 0 rad/s, got {args.omega}")
    try:
        cands = candidates(args)
        config = eval_config(
            args.duration, args.vision, args.contact, args.damp_velocity_error
        ).replace(record_every=1)
        config.validate()
    except (tuning.TuningError, controller.InvalidParameterError, OSError) as e:
        ap.error(str(e))
    cfg = tuning.TunerConfig()
    scenes, keys, kinds = scenes_from_seed(cfg.heldout_seed, args.n, stratify=cfg.stratify)
    if args.kinds:
        keep = [i for i, k in enumerate(kinds) if k in args.kinds.split(",")]
        if not keep:
            ap.error(f"none of --kinds {args.kinds} among the held-out kinds {kinds}")
        scenes, keys = jax.tree.map(lambda a: a[np.asarray(keep)], (scenes, keys))
        kinds = tuple(kinds[i] for i in keep)
    if not cli.write_results(
        args, __file__, lambda out: _run(args, out, cands, config, scenes, keys, kinds)
    ):
        return
    print((args.out / "chatter.md").read_text())


def _run(args, out: outputs.OutDir, cands: dict, config, scenes, keys, kinds: tuple) -> None:
    policy = wiping_policy(omega_rad_s=args.omega)
    fn = make_rollout_batch(eval_model(), config, policy, env_batch=1)
    doc = {
        "command": " ".join(["python", "experiments/studies/chatter/chatter.py", *sys.argv[1:]]),
        "contact": args.contact, "n": args.n, "duration_s": args.duration, "vision": args.vision,
        "omega_rad_s": args.omega, "damp_velocity_error": args.damp_velocity_error,
        "machine": f"{platform.processor() or platform.machine()}, {jax.devices()[0].platform}",
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
        "kinds": list(kinds), "candidates": {},
    }  # fmt: skip
    flat = kinds.index("flat") if "flat" in kinds else 0
    traces, spectra = {}, {}
    for name, params in cands.items():
        t0 = time.perf_counter()
        tr = jax.block_until_ready(fn(params, scenes, keys))
        wall = time.perf_counter() - t0
        rows, errs = zip(
            *(env_row(tr, i, k, config.dt_s) for i, k in enumerate(kinds)), strict=True
        )
        doc["candidates"][name] = {"mean": means(rows), "per_env": list(rows), "wall_s": wall,
                                   "params": controller.params_to_json(params)}  # fmt: skip
        traces[name] = tuple(
            np.asarray(a[flat]) for a in (tr.t_s, tr.f_true_ee[..., 2], tr.rho_frc * tr.f_d_ee[..., 2])
        )  # fmt: skip
        spectra[name] = spectrum(errs, config.dt_s)
        m = doc["candidates"][name]["mean"]
        print(f"{name}: true {m['true_total_rms_n']:.3f} N (< 5 Hz {m['true_slow_rms_n']:.3f}, "
              f"> 5 Hz {m['true_fast_rms_n']:.3f}), off {m['off_surface_fraction']:.3f}, "
              f"{wall:.0f} s", flush=True)  # fmt: skip
    out.write_json("chatter.json", doc)
    write_md(out.file("chatter.md"), doc)
    plot(out.file("chatter.png"), traces, spectra, kinds[flat])


if __name__ == "__main__":
    cli.run(main)
