"""Figures of the paper's experiment (Figs. 2 and 3) from a `Trajectory`, of a tuning run
(loss per step, held-out metrics, tuner against tuner, the front between weightings), of the
ablation study (paired differences with their CIs), and the figure saver every module and
script uses (matplotlib, Agg)."""

from __future__ import annotations

import pathlib
from collections.abc import Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import matplotlib.ticker
import numpy as np

from vaufic_jax import metrics
from vaufic_jax.controller import ControllerParams
from vaufic_jax.scenes import grid, surfaces


def save_figure(fig, path: pathlib.Path, dpi: int = 120) -> None:
    """Write `fig` to `path` atomically (a temporary name, then rename) and close it (the
    figures of every module and script)."""
    from vaufic_jax.outputs import atomic_target

    try:
        with atomic_target(path) as tmp:
            fig.savefig(tmp, dpi=dpi)
    finally:
        plt.close(fig)


def _np(traj) -> dict[str, np.ndarray]:
    """The recorded time series of a `Trajectory` as numpy arrays (not its ledger)."""
    return {k: np.asarray(v) for k, v in vars(traj).items() if k != "ledger"}


def plot_yz(traj, surface: surfaces.Surface, path: pathlib.Path, title: str = "") -> None:
    """Fig. 2: the ee's y-z trajectory in the base frame against the surface model, both
    axes in mm."""
    tr = _np(traj)
    x_mean = float(np.mean(tr["p_0_ee"][:, 0]) - grid.P_0_SURFACE[0])
    ys = np.linspace(tr["p_0_ee"][:, 1].min() - 0.03, tr["p_0_ee"][:, 1].max() + 0.03, 400)
    hs = np.asarray(jax.vmap(lambda y: surfaces.height(surface, jnp.asarray(x_mean), y))(ys))
    fig, ax = plt.subplots(figsize=(7, 3.2), constrained_layout=True)
    x_base_mm = 1e3 * (x_mean + grid.P_0_SURFACE[0])
    ax.fill_between(1e3 * ys, 0, 1e3 * hs, color="0.85",
                    label=f"surface model, section at x = {x_base_mm:.0f} mm (mean ee x)")  # fmt: skip
    c = tr["in_contact"].astype(bool)
    y_mm, z_mm = 1e3 * tr["p_0_ee"][:, 1], 1e3 * tr["p_0_ee"][:, 2]
    ax.plot(y_mm, z_mm, color="C0", lw=0.8, label="ee (tool pad)")
    ax.plot(y_mm[c], z_mm[c], ".", ms=1.5, color="C3", label="in contact")
    ax.set_xlabel("y in base frame [mm]")
    ax.set_ylabel("z in base frame [mm]")
    fig.suptitle(title or "Visuo-tactile exploration: y-z trajectory vs surface model")
    # The legend above the axes: it never hides the path.
    ax.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=3, fontsize=8, frameon=False,
              borderaxespad=0.1)  # fmt: skip
    save_figure(fig, path, dpi=150)


# ----------------------------------------------------------------------------------------------
# Fig. 3 and the scenarios' panels


def realign_windows(t_s: np.ndarray, zeta: np.ndarray) -> list[tuple[float, float]]:
    """The re-alignment windows [s]: the runs of samples where the re-alignment rotation is
    under way (zeta < 1, eq. zeta), each as (first sample, last sample + one record step)."""
    t_s, on = np.asarray(t_s), np.asarray(zeta) < 1.0
    if not on.any():
        return []
    dt = float(t_s[1] - t_s[0]) if t_s.size > 1 else 0.0
    edges = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0] - 1
    return [(float(t_s[a]), float(t_s[b]) + dt) for a, b in zip(starts, ends, strict=True)]


def impact(tr: dict[str, np.ndarray]) -> tuple[float, float] | None:
    """(t [s], f [N]) of the first-contact peak of the true normal force: its maximum from the
    first contact to `metrics.SETTLE_S` later (`metrics.trajectory_metrics`' impact_peak_n);
    None without contact."""
    contact = tr["in_contact"].astype(bool)
    if not contact.any():
        return None
    first = int(np.argmax(contact))
    window = (np.arange(contact.size) >= first) & ~metrics.settled_mask(tr["t_s"], contact)
    i = int(np.flatnonzero(window)[np.argmax(tr["f_true_ee"][window, 2])])
    return float(tr["t_s"][i]), float(tr["f_true_ee"][i, 2])


def _tag(ax, tag: str) -> None:
    ax.text(0.006, 0.94, tag, transform=ax.transAxes, fontsize=9, va="top", fontweight="bold",
            bbox=dict(fc="white", ec="none", alpha=0.8, pad=1.0))  # fmt: skip


def _legend_above(ax, *args, ncol: int = 4) -> None:
    """The legend in a row above the axes: it never hides a curve."""
    ax.legend(*args, loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=ncol, fontsize=7,
              frameon=False, borderaxespad=0.1, handlelength=1.6, columnspacing=1.2)  # fmt: skip


def _shade(axs, windows, starts_s=()) -> None:
    for ax in axs:
        for a, b in windows:
            ax.axvspan(a, b, color="C8", alpha=0.18, lw=0)
        for ts in starts_s:
            ax.axvline(ts, color="0.4", ls=":", lw=0.8)


def _shaping_panel(ax, tr, params, windows, threshold: bool) -> None:
    """a) rho_align and rho_frc (dashed), the re-alignment windows shaded."""
    t = tr["t_s"]
    ax.plot(t, tr["rho_align"], color="C0", lw=1.4, label=r"$\rho_{align}$")
    ax.plot(t, tr["rho_frc"], color="C1", lw=1.4, ls="--", label=r"$\rho_{frc}$")
    if threshold:
        ax.axhline(float(params.realign_rho), color="k", ls="-.", lw=0.8,
                   label=rf"re-alignment threshold $\rho_{{align}}$ = {float(params.realign_rho):g}")  # fmt: skip
    if windows:
        ax.axvspan(0, 0, color="C8", alpha=0.18, lw=0, label=r"re-alignment ($\zeta$ < 1)")
    ax.set_ylabel("shaping [-]")
    ax.set_ylim(-0.05, 1.12)
    _legend_above(ax)


def _position_panels(axs, tr) -> None:
    """b) desired (dashed) vs actual ee position in the base frame, one axis per panel."""
    t = tr["t_s"]
    for i, (ax, n) in enumerate(zip(axs, "xyz", strict=True)):
        ax.plot(t, 1e3 * tr["p_0_d"][:, i], "--", color="k", lw=0.9)
        ax.plot(t, 1e3 * tr["p_0_ee"][:, i], color=f"C{i}", lw=1.0)
        ax.set_ylabel(f"{n} [mm]")
        ax.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(3))
    axs[0].set_title("desired $x_d$ (dashed) vs actual $x$ (solid), ee position in the base frame",
                     fontsize=8, loc="left", pad=3)  # fmt: skip


def _error_panel(ax, tr) -> None:
    """b') the motion error x~ = x - x_d (the paper's eq. of the compliance law) per axis in
    mm, its whole-run MAE and RMSE in the legend (`metrics.trajectory_metrics`')."""
    t = tr["t_s"]
    e_mm = 1e3 * (tr["p_0_ee"] - tr["p_0_d"])
    ax.axhline(0.0, color="k", lw=0.6)
    for i, n in enumerate("xyz"):
        mae, rmse = np.mean(np.abs(e_mm[:, i])), np.sqrt(np.mean(e_mm[:, i] ** 2))
        ax.plot(t, e_mm[:, i], color=f"C{i}", lw=0.9,
                label=rf"$\tilde{{x}}_{n}$: MAE {mae:.1f} mm, RMSE {rmse:.1f} mm")  # fmt: skip
    ax.set_ylabel(r"$\tilde{x} = x - x_d$ [mm]")
    _legend_above(ax, ncol=3)


# Where the impact inset may go, in the force panel's axes fraction (x0, y0, width, height):
# right, middle or left below the tracked force, then right or middle above it (the top left
# holds the impact's note); the one over the fewest samples is used.
INSET_BOXES = (
    (0.56, 0.07, 0.42, 0.5), (0.31, 0.07, 0.42, 0.5), (0.06, 0.07, 0.42, 0.5),
    (0.56, 0.42, 0.42, 0.48), (0.31, 0.42, 0.42, 0.48),
)  # fmt: skip


def _t_limits(t: np.ndarray) -> tuple[float, float]:
    """The panels' time axis [s]: the run with 1 % margins."""
    return float(t[0]) - 0.01 * float(t[-1]), 1.01 * float(t[-1])


def _inset_box(t, curves, xlim, ylim) -> tuple[float, float, float, float]:
    """The INSET_BOXES entry that covers the fewest samples of `curves` (ties: the first),
    its tick labels and title counted (margins left, below and above)."""
    fx = (np.asarray(t) - xlim[0]) / (xlim[1] - xlim[0])
    hits = []
    for x0, y0, w, h in INSET_BOXES:
        n = 0
        for c in curves:
            fy = (np.asarray(c) - ylim[0]) / (ylim[1] - ylim[0])
            inside = (fx > x0 - 0.05) & (fx < x0 + w + 0.01)
            n += int(np.sum(inside & (fy > y0 - 0.1) & (fy < y0 + h + 0.08)))
        hits.append(n)
    return INSET_BOXES[int(np.argmin(hits))]


def _force_panel(ax, tr: dict[str, np.ndarray]) -> None:
    """c) the force along ee z, observer and true, against rho_frc f_d, on a scale that shows
    the tracking (samples beyond it marked at its top edge); the first-contact impact in an
    inset on its full scale, placed where it hides the fewest samples."""
    t = tr["t_s"]
    f_d = tr["rho_frc"] * tr["f_d_ee"][:, 2]
    f_obs, f_true = tr["f_ext_ee"][:, 2], tr["f_true_ee"][:, 2]
    ax.plot(t, f_d, "--", color="k", lw=1.0, label=r"desired $\rho_{frc} f_d$")
    ax.plot(t, f_obs, color="C0", lw=0.9, label="measured (observer)")
    ax.plot(t, f_true, color="C1", lw=0.6, alpha=0.8, label="true contact force")
    top = max(20.0, 1.25 * float(np.max(f_d)))
    ylim = (-1.0, top)
    ax.set_ylim(*ylim)
    ax.set_ylabel(r"$f_z^{ee}$ [N]")
    hit = impact(tr)
    contact = tr["in_contact"].astype(bool)
    later = metrics.settled_mask(t, contact) & (np.maximum(f_obs, f_true) > top)
    if later.any():  # excursions after the impact window, beyond the axis
        ax.plot(t[later], np.full(later.sum(), top), "^", color="C3", ms=3, clip_on=False,
                label=f"beyond {top:.0f} N (max {np.max(np.maximum(f_obs, f_true)[later]):.0f} N)")  # fmt: skip
    _legend_above(ax, ncol=4)
    if hit is None:
        return
    t_pk, f_pk = hit
    if f_pk > top:
        ax.annotate(f"impact: {f_pk:.0f} N, off this scale (inset)", xy=(t_pk, top),
                    xytext=(t_pk + 1.2, 0.9 * top),
                    fontsize=7, va="top", arrowprops=dict(arrowstyle="->", lw=0.7))  # fmt: skip
    # The impact window, full scale: first contact -0.05 s to SETTLE_S after it.
    t0 = float(t[np.argmax(contact)])
    win = (t >= t0 - 0.05) & (t <= t0 + metrics.SETTLE_S)
    ins = ax.inset_axes(_inset_box(t, (f_d, f_obs, f_true), _t_limits(t), ylim), zorder=5)
    ins.plot(t[win], f_d[win], "--", color="k", lw=0.8)
    ins.plot(t[win], f_obs[win], color="C0", lw=0.9)
    ins.plot(t[win], f_true[win], color="C1", lw=0.8)
    ins.plot([t_pk], [f_pk], "v", color="C3", ms=4)
    ins.text(t_pk + 0.02, f_pk, f"true peak {f_pk:.1f} N at {t_pk:.2f} s", fontsize=6.5,
             va="top", color="C3")  # fmt: skip
    ins.set_ylim(min(-2.0, float(np.min(f_true[win]))), 1.12 * f_pk)
    ins.set_xlim(t[win][0], t[win][-1])
    ins.tick_params(labelsize=6, pad=1)
    ins.set_title(f"first contact at {t0:.2f} s, full scale [N]", fontsize=6.5, pad=2)


def _friction_panel(ax, tr: dict[str, np.ndarray]) -> None:
    """c') the measured forces along ee x and y (friction), from 0.5 s after the first
    contact on scale."""
    t = tr["t_s"]
    for i, n in enumerate("xy"):
        ax.plot(t, tr["f_ext_ee"][:, i], color=f"C{i + 2}", lw=0.7, label=rf"$f_{n}^{{ee}}$")
    ax.axhline(0.0, color="k", lw=0.5)
    settled = metrics.settled_mask(t, tr["in_contact"])
    if settled.any():
        m = float(np.max(np.abs(tr["f_ext_ee"][settled, :2])))
        ax.set_ylim(-1.25 * m, 1.25 * m)
    ax.set_ylabel(r"$f_{x,y}^{ee}$ [N]")
    _legend_above(ax, ncol=2)


def _tank_panel(ax, t, level, upper, lower, name: str, log: bool = False) -> None:
    """d) one tank level [J] with its upper and lower limits, each labelled with its value."""
    ax.plot(t, level, color="C0" if name == "t,i" else "C1", lw=1.3, label=rf"$S_{{{name}}}$")
    for v, sym, where in ((upper, r"\overline{S}", "upper"), (lower, r"\underline{S}", "lower")):
        ax.axhline(v, color="C3", ls="--", lw=0.8)
        ax.annotate(rf"{where} limit ${sym}_{{{name}}}$ = {v:g} J", xy=(1.0, v),
                    xycoords=ax.get_yaxis_transform(), xytext=(-3, 2 if where == "upper" else -2),
                    textcoords="offset points", ha="right",
                    va="bottom" if where == "upper" else "top", fontsize=7, color="C3")  # fmt: skip
    lo, hi = min(float(np.min(level)), lower), max(float(np.max(level)), upper)
    if log:
        ax.set_yscale("log")
        ax.set_ylim(lo / 2.0, hi * 2.0)
    else:
        pad = 0.3 * (hi - lo)
        ax.set_ylim(lo - pad, hi + pad)
        ax.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(4))
    ax.set_ylabel(rf"$S_{{{name}}}$ [J]")


def _panels(traj, params, path, *, scenario: bool, realign_starts_s=(), title="") -> None:
    tr = _np(traj)
    t = tr["t_s"]
    windows = realign_windows(t, tr["zeta"])
    rows = ["a", "b_x", "b_y", "b_z", "b_err", "c", "c_fric", "d_i", "d_f"]
    heights = [1.0, 0.5, 0.5, 0.5, 1.0, 1.5, 0.6, 0.8, 0.8]
    if scenario:
        rows[1:4], heights[1:4] = ["b_zeta"], [0.9]
    fig, axs = plt.subplots(len(rows), 1, figsize=(7.5, 1.45 * sum(heights) + 0.8), sharex=True,
                            height_ratios=heights, constrained_layout=True)  # fmt: skip
    ax = dict(zip(rows, axs, strict=True))
    _shaping_panel(ax["a"], tr, params, windows, threshold=scenario)
    if scenario:
        b = ax["b_zeta"]
        b.plot(t, tr["zeta"], color="C2", label=r"$\zeta$ (re-alignment progress)")
        b.set_ylabel(r"$\zeta$ [-]")
        b.set_ylim(-0.05, 1.1)
        b2 = b.twinx()
        b2.plot(t, np.degrees(tr["theta_rad"]), color="C4", lw=0.8, label=r"$\theta$ (seen)")
        b2.set_ylabel(r"$\theta$ [deg]")
        lines = b.get_lines() + b2.get_lines()
        _legend_above(b, lines, [ln.get_label() for ln in lines], ncol=2)
    else:
        _position_panels([ax["b_x"], ax["b_y"], ax["b_z"]], tr)
    _error_panel(ax["b_err"], tr)
    _force_panel(ax["c"], tr)
    _friction_panel(ax["c_fric"], tr)
    _tank_panel(ax["d_i"], t, tr["S_ti_j"], float(params.S_ti_max_j), float(params.S_ti_min_j),
                "t,i", log=scenario)  # fmt: skip
    _tank_panel(ax["d_f"], t, tr["S_tf_j"], float(params.S_tf_max_j), float(params.S_tf_min_j),
                "t,f")  # fmt: skip
    _shade(axs, windows, realign_starts_s)
    tags = {"a": "a)", "b_x": "b)", "b_zeta": "b)", "b_err": "b')", "c": "c)", "c_fric": "c')",
            "d_i": "d)", "d_f": "d')"}  # fmt: skip
    for k, tag in tags.items():
        if k in ax:
            _tag(ax[k], tag)
    axs[-1].set_xlabel("t [s]")
    axs[-1].set_xlim(*_t_limits(t))
    if title:
        fig.suptitle(title)
    save_figure(fig, path, dpi=150)


def plot_panels(traj, params: ControllerParams, path: pathlib.Path, title: str = "") -> None:
    """Fig. 3, in the paper's order: a) rho_align, rho_frc; b) desired vs actual motion in the
    base frame per axis [mm], b') the motion error x~ = x - x_d per axis [mm]; c) shaped desired
    vs measured and true force along ee z [N], the first-contact impact in an inset on its full
    scale, c') the friction forces along ee x, y [N]; d) S_t,i, d') S_t,f [J], each on its own
    axis with its labelled limits. Shaded: re-alignment windows (zeta < 1)."""
    _panels(traj, params, path, scenario=False, title=title)


def plot_scenario_panels(
    traj, params: ControllerParams, path: pathlib.Path, realign_starts_s=(), title: str = ""
) -> None:
    """Fig. 3 for a scenario (vaufic_jax.scenarios): a) rho_align with the re-alignment
    threshold, rho_frc; b) the re-alignment low-pass zeta (eq. zeta) and the seen angle theta
    (eq. visual_error), b') the motion error x~ per axis [mm]; c), c') the forces as in
    `plot_panels`; d) S_t,i (log scale), d') S_t,f with their labelled limits. Shaded:
    re-alignment windows; dotted verticals: re-alignment starts."""
    _panels(traj, params, path, scenario=True, realign_starts_s=realign_starts_s, title=title)


# ----------------------------------------------------------------------------------------------
# Batched evaluation (vaufic_jax.batch)


def plot_success_by_kind(
    per_kind: dict[str, dict[str, Any]], path: pathlib.Path, title: str = ""
) -> None:
    """dist_success_by_kind.png: one horizontal bar per surface kind, its success rate with
    the count beside it ("920 / 922, 99.8 %"). per_kind: kind -> {"n", "n_success"} (a batch
    summary's `per_kind`), drawn top to bottom in its order."""
    kinds = list(per_kind)
    n = np.array([per_kind[k]["n"] for k in kinds], float)
    ok = np.array([per_kind[k]["n_success"] for k in kinds], float)
    rate = np.divide(ok, n, out=np.zeros_like(n), where=n > 0)
    y = np.arange(len(kinds))
    fig, ax = plt.subplots(figsize=(7, 0.32 * len(kinds) + 1.1), constrained_layout=True)
    ax.barh(y, rate, height=0.7, color=["C2" if r == 1.0 else "C1" for r in rate])
    for yi, r, o, m in zip(y, rate, ok, n, strict=True):
        pct = f"{100 * r:.1f}" if o == m or round(100 * r, 1) < 100 else f"{100 * r:.2f}"
        ax.text(1.01, yi, f"{o:.0f} / {m:.0f}, {pct} %", va="center", fontsize=8)
    ax.set_yticks(y, kinds, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, 1.3)
    ax.set_xticks(np.linspace(0, 1, 6))
    ax.set_xlabel("success rate (orange: below 100 %)")
    ax.grid(alpha=0.3, axis="x")
    ax.set_title(title or f"success by surface kind, {int(n.sum())} environments", fontsize=9)
    save_figure(fig, path, dpi=130)


def replot_batch(folder: pathlib.Path) -> list[pathlib.Path]:
    """Redraw a finished batch folder's figures from what it keeps: dist_success_by_kind.png
    from summary.json's `per_kind` (batch folders of GPU runs keep no rows.csv, so the
    histograms, drawn from the rows, are left as they are). Returns the paths written."""
    import json

    folder = pathlib.Path(folder)
    summary = json.loads((folder / "summary.json").read_text())
    path = folder / "dist_success_by_kind.png"
    plot_success_by_kind(summary["per_kind"], path)
    return [path]


# ----------------------------------------------------------------------------------------------
# Tuning (vaufic_jax.tuning)

HELDOUT_METRICS = (
    ("force_rmse_settled_n", "force RMSE, 0.5 s after contact [N]"),
    ("force_true_rmse_settled_n", "true force RMSE, 0.5 s after contact [N]"),
    ("impact_peak_n", "first-contact peak [N]"),
    ("force_mae_n", "force MAE [N]"),
    ("force_true_mae_n", "true force MAE [N]"),
    ("motion_mae_x_mm", "motion MAE x [mm]"),
    ("motion_mae_y_mm", "motion MAE y [mm]"),
    ("motion_mae_z_mm", "motion MAE z [mm]"),
    ("loss_path", "path velocity error [(mm/s)^2]"),
    ("alignment_mean_deg", "alignment error [deg]"),
    ("contact_loss_fraction", "contact loss [-]"),
    ("tank_impedance_min_j", "min S_t,i [J]"),
    ("loss", "loss (exact law) [-]"),
)


def plot_loss(history: list[dict[str, Any]], cfg: Any, path: pathlib.Path) -> None:
    """The training loss per step (left) and each weighted term relative to step 0 (right;
    terms below 1e-6 of the total are left out). cfg: the run's `tuning.LossConfig`."""
    steps = [h["step"] for h in history]
    total = np.array([h["loss"] for h in history])
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    ax.plot(steps, total, "k-o", ms=3)
    ax.set_xlabel("step")
    ax.set_ylabel("training loss (smooth law, batch mean)")
    ax.grid(alpha=0.3)
    for t in cfg.TERMS:
        v = np.array([np.nan if h["terms"][t] is None else h["terms"][t] for h in history])
        v = getattr(cfg, t) * v
        if v.size and np.isfinite(v[0]) and v[0] > 1e-6 * total[0]:
            ax2.plot(steps, v / v[0], "-o", ms=2, label=f"{t} ({v[0]:.3g} at step 0)")
    ax2.set_xlabel("step")
    ax2.set_ylabel("weighted term / step 0")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)


def plot_heldout(
    result: dict[str, Any], names: Sequence[str], path: pathlib.Path, duration_s: float = 20.0
) -> None:
    """Per-environment held-out metrics of each candidate (points) with mean +- std
    (`tuning.heldout`'s output)."""
    n = len(HELDOUT_METRICS)
    cols = 3
    fig, axes = plt.subplots((n + cols - 1) // cols, cols, figsize=(10, 2.6 * ((n + 2) // 3)))
    for ax, (key, label) in zip(axes.ravel(), HELDOUT_METRICS, strict=False):
        for j, name in enumerate(names):
            v = np.array([e[key] for e in result[name]["per_env"]], float)
            ax.plot(np.full(v.shape, j) + np.linspace(-0.1, 0.1, v.size), v, "o", ms=3, alpha=0.6)
            s = result[name]["summary"][key]
            if s["mean"] is not None:
                ax.errorbar(j + 0.25, s["mean"], yerr=s["std"], fmt="ks", ms=4, capsize=3)
        ax.set_xticks(range(len(names)), names)
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    fig.suptitle(
        f"held-out curvatures, exact law, {duration_s:g} s "
        "(points: environments; square: mean +- std)"
    )
    fig.tight_layout()
    save_figure(fig, path)


def plot_tuner_comparison(out: dict[str, Any], path: pathlib.Path) -> None:
    """Best training loss so far against rollouts (left) and wall-clock (right), every run
    of each method (`experiments/studies/tuner_vs_cmaes/tuner_vs_cmaes.py`'s result)."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, x in zip(axes, ("rollouts", "wall_s"), strict=True):
        for i, (method, runs) in enumerate(out["runs"].items()):
            c = "C1" if method == "cmaes" else f"C{(2 + i) if i else 0}"
            for j, r in enumerate(runs):
                ax.plot(r[x], r["loss"], ".", color=c, ms=3, alpha=0.3)
                label = f"{method} (best so far, {len(runs)} run(s))" if j == 0 else None
                ax.plot(r[x], r["best"], "-", color=c, lw=1.5, alpha=0.8, label=label)
        ax.axhline(out["table1_loss"], color="k", ls=":", lw=1, label="Table I")
        ax.axhline(out["cmaes_final_best_mean"], color="C1", ls="--", lw=0.8,
                   label="CMA-ES final (mean)")  # fmt: skip
        ax.set_ylabel("training loss")
        ax.grid(alpha=0.3)
    axes[0].set_xlabel(
        f"rollouts (1 gradient step = {out['rollouts_per_gradient_step']:.1f} rollout-equivalents)"
    )
    axes[1].set_xlabel("wall-clock [s]")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def plot_front(result: dict[str, Any], labels: Sequence[str], path: pathlib.Path) -> None:
    """Weightings of the objective side by side (`tuning/front.py`'s result): per evaluation
    (a panel), each goal metric's relative change of the held-out mean against Table I, one
    bar per run; the black ticks are the goals (-30 %, or no worse: 0)."""
    evals, names = list(result["evaluations"]), list(result["runs"])
    fig, axes = plt.subplots(1, len(evals), figsize=(3.6 * len(evals) + 1.5, 4.2), sharey=True,
                             squeeze=False, constrained_layout=True)  # fmt: skip
    y, h = np.arange(len(labels)), 0.8 / len(names)
    for ax, ev in zip(axes[0], evals, strict=True):
        table = result["evaluations"][ev]
        for j, n in enumerate(names):
            v = [100 * (c["relative_change"] or 0.0) for c in table[n].values()]
            ax.barh(y + (j - (len(names) - 1) / 2) * h, v, height=h, color=f"C{j}",
                    label=f"{n} ({result['runs'][n]['weights']})")  # fmt: skip
        ax.plot([100 * c["goal"] for c in table[names[0]].values()], y, "k|", ms=14, mew=1.5)
        ax.axvline(0, color="k", lw=0.6)
        ax.set_title(ev, fontsize=9)
        ax.set_xlabel("tuned vs Table I [%]")
        ax.grid(alpha=0.3, axis="x")
    axes[0, 0].set_yticks(y, labels, fontsize=8)
    axes[0, 0].invert_yaxis()
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="outside lower center", fontsize=8)
    save_figure(fig, path)


def plot_ablation(table: dict[str, dict[str, Any]], metrics: dict[str, tuple[str, str, float]],
                  path: pathlib.Path, title: str = "") -> None:  # fmt: skip
    """The ablation study: per metric, each ablation's mean paired difference to VA-UFIC with
    its confidence interval (`ablation.compare`'s group); right of 0 is worse."""
    names = list(table)
    ms = [m for m in metrics if m in table[names[0]]]
    cols = 4
    rows = -(-len(ms) // cols)
    fig, axes = plt.subplots(
        rows, cols, figsize=(3.2 * cols, 0.35 * len(names) * rows + 1.2 * rows),
        constrained_layout=True, squeeze=False,
    )  # fmt: skip
    y = np.arange(len(names))
    for ax, m in zip(axes.flat, ms, strict=False):
        d = [table[v][m] for v in names]
        mean = np.array([x.mean for x in d])
        lo, hi = np.array([x.ci_low for x in d]), np.array([x.ci_high for x in d])
        colour = ["C3" if x.verdict == "worse" else "C2" if x.verdict == "better" else "0.5"
                  for x in d]  # fmt: skip
        ax.axvline(0.0, color="k", lw=0.6)
        for yi, mi, l, h, c in zip(y, mean, lo, hi, colour, strict=True):
            ax.errorbar(mi, yi, xerr=[[mi - l], [h - mi]], fmt="o", ms=3.5, color=c, capsize=3)
        label, unit, _ = metrics[m]
        ax.set_title(f"{label} [{unit}]", fontsize=8)
        ax.set_yticks(y, names if ax in axes[:, 0] else [""] * len(names), fontsize=7)
        ax.tick_params(axis="x", labelsize=7)
        ax.invert_yaxis()
    for ax in list(axes.flat)[len(ms) :]:
        ax.set_visible(False)
    fig.suptitle(title or "Ablation - VA-UFIC, paired over environments (95 % CI; red: worse)",
                 fontsize=9)  # fmt: skip
    save_figure(fig, path)
