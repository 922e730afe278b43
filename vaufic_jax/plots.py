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
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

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
    """Fig. 2: the ee's y-z trajectory in the base frame against the surface model."""
    tr = _np(traj)
    x_mean = float(np.mean(tr["p_0_ee"][:, 0]) - grid.P_0_SURFACE[0])
    ys = np.linspace(tr["p_0_ee"][:, 1].min() - 0.03, tr["p_0_ee"][:, 1].max() + 0.03, 400)
    hs = np.asarray(
        jnp.stack([surfaces.height(surface, jnp.asarray(x_mean), jnp.asarray(y)) for y in ys])
    )
    fig, ax = plt.subplots(figsize=(7, 3.2), constrained_layout=True)
    ax.fill_between(ys, 0, 1e3 * hs, color="0.85", label=f"surface model at x = {x_mean:+.3f} m")
    c = tr["in_contact"].astype(bool)
    ax.plot(tr["p_0_ee"][:, 1], 1e3 * tr["p_0_ee"][:, 2], color="C0", lw=0.8, label="ee (tool pad)")
    ax.plot(
        tr["p_0_ee"][c, 1], 1e3 * tr["p_0_ee"][c, 2], ".", ms=1.5, color="C3", label="in contact"
    )
    ax.set_xlabel("y in base frame [m]")
    ax.set_ylabel("z [mm]")
    ax.set_title(title or "Visuo-tactile exploration: y-z trajectory vs surface model")
    ax.legend(loc="upper left", fontsize=8)
    save_figure(fig, path, dpi=150)


def _force_panel(ax, tr: dict[str, np.ndarray], true_alpha: float) -> None:
    """Fig. 3c: the force along ee z, observer and true, against rho_frc f_d."""
    t = tr["t_s"]
    ax.plot(t, tr["rho_frc"] * tr["f_d_ee"][:, 2], "--", color="k", label=r"$\rho_{frc} f_d$")
    ax.plot(t, tr["f_ext_ee"][:, 2], color="C0", lw=0.8, label="measured (observer)")
    ax.plot(t, tr["f_true_ee"][:, 2], color="C1", lw=0.4, alpha=true_alpha,
            label="true contact force")  # fmt: skip
    ax.set_ylabel(r"$f_z^{ee}$ [N]")
    ax.set_ylim(-5, 45)
    ax.legend(loc="upper right", fontsize=7)


def _tank_panel(ax, tr: dict[str, np.ndarray], params: ControllerParams) -> None:
    """Fig. 3d: both tank levels with their limits (the last panel: it carries the t axis)."""
    t = tr["t_s"]
    ax.plot(t, tr["S_ti_j"], color="C0", label=r"$S_{t,i}$")
    ax.plot(t, tr["S_tf_j"], color="C1", label=r"$S_{t,f}$")
    for v, col, ls in (
        (params.S_ti_max_j, "C0", ":"), (params.S_ti_min_j, "C0", ":"),
        (params.S_tf_max_j, "C1", "--"), (params.S_tf_min_j, "C1", "--"),
    ):  # fmt: skip
        ax.axhline(float(v), color=col, ls=ls, lw=0.8)
    ax.set_ylabel("tank energy [J]")
    ax.set_xlabel("t [s]")
    ax.legend(loc="upper right", fontsize=8)


def plot_panels(traj, params: ControllerParams, path: pathlib.Path, title: str = "") -> None:
    """Fig. 3: a) rho_align, rho_frc; b) desired vs actual motion (base frame); c) shaped
    desired vs measured force along ee z; d) tank energies with their limits."""
    tr = _np(traj)
    t = tr["t_s"]
    fig, axs = plt.subplots(4, 1, figsize=(7, 9), sharex=True, constrained_layout=True)
    a = axs[0]
    a.plot(t, tr["rho_align"], label=r"$\rho_{align}$")
    a.plot(t, tr["rho_frc"], label=r"$\rho_{frc}$")
    a.set_ylabel("shaping [-]")
    a.set_ylim(-0.05, 1.05)
    a.legend(loc="lower right", fontsize=8)
    b = axs[1]
    for i, n in enumerate("xyz"):
        b.plot(t, 1e3 * tr["p_0_d"][:, i], "--", color=f"C{i}", lw=0.8, label=f"{n} desired")
        b.plot(t, 1e3 * tr["p_0_ee"][:, i], color=f"C{i}", lw=0.8, label=f"{n} actual")
    b.set_ylabel("position [mm]")
    b.legend(loc="upper left", fontsize=7, ncol=3)
    _force_panel(axs[2], tr, true_alpha=0.6)
    _tank_panel(axs[3], tr, params)
    for ax, tag in zip(axs, "abcd", strict=True):
        ax.text(0.005, 0.92, f"{tag})", transform=ax.transAxes, fontsize=9, va="top")
    if title:
        fig.suptitle(title)
    save_figure(fig, path, dpi=150)


def plot_scenario_panels(
    traj, params: ControllerParams, path: pathlib.Path, realign_starts_s=(), title: str = ""
) -> None:
    """Fig. 3 for a scenario (vaufic_jax.scenarios): a) rho_align with the re-alignment
    threshold, rho_frc; b) the re-alignment low-pass zeta (eq. zeta) and the seen angle theta
    (eq. visual_error); c) the force along ee z, observer and true, against rho_frc f_d; d) both
    tank levels with their limits. Dotted verticals: re-alignment starts."""
    tr = _np(traj)
    t = tr["t_s"]
    fig, axs = plt.subplots(4, 1, figsize=(7, 8), sharex=True, constrained_layout=True)
    a = axs[0]
    a.plot(t, tr["rho_align"], label=r"$\rho_{align}$")
    a.plot(t, tr["rho_frc"], label=r"$\rho_{frc}$")
    a.axhline(float(params.realign_rho), color="k", ls="--", lw=0.8, label="re-alignment threshold")
    a.set_ylabel("shaping [-]")
    a.set_ylim(-0.05, 1.05)
    a.legend(loc="lower left", fontsize=7)
    b = axs[1]
    b.plot(t, tr["zeta"], color="C2", label=r"$\zeta$ (re-alignment progress)")
    b.set_ylabel(r"$\zeta$ [-]")
    b.set_ylim(-0.05, 1.05)
    b2 = b.twinx()
    b2.plot(t, np.degrees(tr["theta_rad"]), color="C4", lw=0.8, label=r"$\theta$ (seen)")
    b2.set_ylabel(r"$\theta$ [deg]")
    lines = b.get_lines() + b2.get_lines()
    b.legend(lines, [ln.get_label() for ln in lines], loc="lower right", fontsize=7)
    _force_panel(axs[2], tr, true_alpha=0.7)
    _tank_panel(axs[3], tr, params)
    axs[3].set_yscale("log")
    for ax, tag in zip(axs, "abcd", strict=True):
        for ts in realign_starts_s:
            ax.axvline(ts, color="0.5", ls=":", lw=0.8)
        ax.text(0.005, 0.92, f"{tag})", transform=ax.transAxes, fontsize=9, va="top")
    if title:
        fig.suptitle(title)
    save_figure(fig, path, dpi=110)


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
    of each method (`tuning/benchmark_tuner.py`'s result)."""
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
