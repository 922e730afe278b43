"""Rows, summary, CSV and plots of a batched evaluation (host side, numpy only).

A row is one environment: who it is (index, seed, kind, start pose, keys, surface fields,
q0 and the IK residual), whether it ran (`setup_failed` with `setup_error`, `chunk_crashed`),
its metrics (`metrics.METRIC_NAMES`, the tuner's names), its tanks' ledger
(`passivity.LEDGER_NAMES`, `tank_*_crossed`), the success reasons (`checks.REASONS`),
`success`, and `failure_reason`: "" for a success, else every reason it failed, "+"-joined.
Every row has every column (nan / False where an environment did not run).
"""

from __future__ import annotations

import csv
import math
import pathlib
from types import SimpleNamespace
from typing import Any

import numpy as np

from vaufic_jax import metrics, passivity, report
from vaufic_jax.ablation import bootstrap_mean_ci
from vaufic_jax.scenes import KINDS
from vaufic_jax.scenes.surfaces import FIELDS as SURFACE_FIELDS

from .checks import REASONS
from .config import BatchConfig
from .environments import setup_reasons

_BOOL_OUT = ("failed", "tank_impedance_crossed", "tank_force_crossed", *REASONS, "success")
_IDENTITY = (
    "index", "seed", "kind", "setup_failed", "setup_error", "chunk_crashed", "success",
    "failure_reason",
)  # fmt: skip
_NOT_METRICS = {
    *_IDENTITY, "key_0", "key_1", "fail_step", "failed", "surface_attempts", "setup_attempt",
    "ik_start", "tank_impedance_crossed", "tank_force_crossed", *REASONS,
}  # fmt: skip
_INPUT_PREFIXES = ("surf_", "start_", "observer_noise", "q0_", "ik_")


def _env_columns(envs: Any, j: int, cfg: BatchConfig) -> dict[str, Any]:
    code = int(envs.setup_code[j])
    row: dict[str, Any] = {
        "index": int(envs.index[j]),
        "seed": int(cfg.seed),
        "kind": KINDS[int(envs.kind[j])],
        "setup_failed": code != 0,
        "setup_error": "+".join(setup_reasons(code)),
        "chunk_crashed": False,
        "success": False,
        "failure_reason": "",
        "start_x_m": float(envs.start_x_m[j]),
        "start_y_m": float(envs.start_y_m[j]),
        "start_clearance_m": float(envs.start_clearance_m[j]),
        "start_tilt_deg": float(envs.start_tilt_deg[j]),
        "observer_noise_nm": float(cfg.observer_noise_nm),
        "key_0": int(envs.key[j, 0]),
        "key_1": int(envs.key[j, 1]),
        "surface_attempts": int(envs.surface_attempts[j]),
        "setup_attempt": int(envs.setup_attempt[j]),
        "ik_pos_err_m": float(envs.ik_pos_err_m[j]),
        "ik_rot_err_rad": float(envs.ik_rot_err_rad[j]),
        "ik_start": int(envs.ik_start[j]),
        "start_lift_m": float(envs.start_lift_m[j]),
        "start_pad_clearance_m": float(envs.start_pad_clearance_m[j]),
    }
    for i in range(envs.q0.shape[1]):
        row[f"q0_j{i + 1}_rad"] = float(envs.q0[j, i])
    for f in SURFACE_FIELDS:  # a user's surface (FunctionSurface, GridSurface) has none: nan
        v = getattr(envs.surface, f, None)
        row[f"surf_{f}"] = float("nan") if v is None else float(v[j])
    return row


def _outcome_columns(out: dict[str, np.ndarray] | None, j: int) -> dict[str, Any]:
    """Metrics, ledger, reasons of row j (None: the environment did not run)."""
    row: dict[str, Any] = {}
    for name in (*metrics.METRIC_NAMES, *passivity.LEDGER_NAMES):
        row[name] = float("nan") if out is None else float(out[name][j])
    for name in _BOOL_OUT:
        row[name] = False if out is None else bool(out[name][j])
    row["fail_step"] = -1 if out is None else int(out["fail_step"][j])
    return row


def _failure_reason(row: dict[str, Any]) -> str:
    if row["chunk_crashed"]:
        return "chunk_crashed"
    if row["setup_failed"]:
        return "setup:" + row["setup_error"]
    if row["success"]:
        return ""
    why = [r[3:] for r in REASONS if not row[r]]
    if row["failed"]:
        why.insert(0, f"failed_at_step_{row['fail_step']}")
    return "+".join(why)


def chunk_rows(envs: Any, out: dict[str, np.ndarray], count: int, cfg: BatchConfig) -> list[dict]:
    """The rows of a chunk's first `count` environments (the rest is padding), from its
    EnvBatch and run outputs as numpy."""
    rows = []
    for j in range(count):
        row = _env_columns(envs, j, cfg)
        row.update(_outcome_columns(None if row["setup_failed"] else out, j))
        row["failure_reason"] = _failure_reason(row)
        rows.append(row)
    return rows


def _blank_env_columns(index: int, cfg: BatchConfig) -> dict[str, Any]:
    """The environment columns of a row whose inputs never came back (nan, -1, "")."""
    z = np.zeros(1)
    dummy = SimpleNamespace(
        index=np.array([index]), kind=np.zeros(1, int), setup_code=np.zeros(1, int),
        start_x_m=z, start_y_m=z, start_clearance_m=z, start_tilt_deg=z,
        key=np.zeros((1, 2), int), surface_attempts=z, setup_attempt=z, ik_pos_err_m=z,
        ik_rot_err_rad=z, ik_start=z, start_lift_m=z, start_pad_clearance_m=z, q0=np.zeros((1, 7)),
        surface=SimpleNamespace(**{f: z for f in SURFACE_FIELDS}),
    )  # fmt: skip
    row = _env_columns(dummy, 0, cfg)
    for k, v in row.items():
        if k in ("index", "seed"):
            continue
        row[k] = "" if isinstance(v, str) else False if isinstance(v, bool) else -1 if (
            isinstance(v, int)
        ) else float("nan")  # fmt: skip
    return row


def crashed_rows(indices: np.ndarray, cfg: BatchConfig, error: str) -> list[dict[str, Any]]:
    """Flagged rows for the environments of a chunk whose program raised."""
    rows = []
    for i in indices:
        row = _blank_env_columns(int(i), cfg)
        row["chunk_crashed"] = True
        row.update(_outcome_columns(None, 0))
        row["chunk_error"] = error[:500]
        row["failure_reason"] = _failure_reason(row)
        rows.append(row)
    return rows


# ---------------------------------------------------------------------------------------------
# Summary


def metric_columns(rows: list[dict[str, Any]]) -> list[str]:
    """The numeric outcome columns (not identity, inputs, flags)."""
    cols: list[str] = []
    for r in rows:
        cols += [c for c in r if c not in cols]
    return [
        c
        for c in cols
        if c not in _NOT_METRICS and not c.startswith(_INPUT_PREFIXES) and c != "chunk_error"
    ]


def _json_float(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _ran(rows):
    return [r for r in rows if not r["setup_failed"] and not r.get("chunk_crashed", False)]


def passivity_summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Over the environments that ran: how many injected more than the tanks allow
    (`passivity_excess_j` > `passivity.EXCESS_TOL_J`), the largest excess [J] and the worst
    environment, and the energy the ports injected in total [J] (`passivity` module)."""
    ran = _ran(rows)
    ex = [(r["passivity_excess_j"], r["index"]) for r in ran]
    ex = [e for e in ex if math.isfinite(e[0])]
    worst = max(ex, default=(None, None))
    return {
        "n_excess": sum(e > passivity.EXCESS_TOL_J for e, _ in ex),
        "excess_tol_j": passivity.EXCESS_TOL_J,
        "n_checked": len(ex),
        "max_excess_j": _json_float(worst[0]),
        "max_excess_index": worst[1],
        "var_spring_injected_j": _json_float(sum(r["ledger_var_spring_injected_j"] for r in ran)),
        "force_loop_injected_j": _json_float(sum(r["ledger_force_loop_injected_j"] for r in ran)),
    }


# The metrics summarised per kind (`per_kind_metrics`): force, motion (after alignment:
# the whole-run motion error is degenerate over the re-alignment at the start, `metrics`),
# alignment, impact, contact, passivity.
KIND_METRICS: tuple[str, ...] = (
    "force_mae_n", "force_rmse_n", "force_true_rmse_settled_n", "force_true_min_settled_n",
    "impact_peak_n", "motion_mae_after_align_x_mm", "motion_mae_after_align_y_mm",
    "motion_mae_after_align_z_mm", "motion_rmse_after_align_x_mm",
    "motion_rmse_after_align_y_mm", "motion_rmse_after_align_z_mm", "alignment_mean_deg",
    "alignment_max_deg", "contact_loss_fraction", "passivity_excess_j",
)  # fmt: skip


def per_kind_metrics(
    rows: list[dict[str, Any]],
    columns: tuple[str, ...] = KIND_METRICS,
    *,
    level: float = 0.95,
    n_boot: int = 2000,
    seed: int = 0,
) -> dict[str, dict[str, dict[str, Any]]]:
    """{kind: {metric: stats}} over the environments that ran and did not fail (as the
    summary's distributions), one entry per kind present and "all". stats: n (the finite
    values), mean, std (ddof 1; None for n < 2), median, and ci_low / ci_high, the `level`
    percentile-bootstrap interval of the mean (`ablation.bootstrap_mean_ci`, seeded: the
    same rows give the same numbers); None where n = 0. Units: the metric's (its name)."""
    good = [r for r in _ran(rows) if not r.get("failed", True)]
    groups = {k: [r for r in good if r["kind"] == k] for k in KINDS}
    groups = {k: g for k, g in groups.items() if any(r["kind"] == k for r in rows)}
    groups["all"] = good
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for k, g in groups.items():
        out[k] = {}
        for c in columns:
            v = np.asarray([r.get(c, np.nan) for r in g], dtype=np.float64)
            v = v[np.isfinite(v)]
            mean, lo, hi = bootstrap_mean_ci(v, n_boot=n_boot, level=level, seed=seed)
            out[k][c] = {
                "n": int(v.size), "mean": _json_float(mean),
                "std": _json_float(float(np.std(v, ddof=1))) if v.size > 1 else None,
                "median": _json_float(float(np.median(v))) if v.size else None,
                "ci_low": _json_float(lo), "ci_high": _json_float(hi),
            }  # fmt: skip
    return out


def per_kind_metrics_table(
    table: dict[str, dict[str, dict[str, Any]]],
    columns: tuple[str, ...] = (
        "force_true_rmse_settled_n",
        "impact_peak_n",
        "motion_mae_after_align_y_mm",
        "alignment_mean_deg",
    ),
) -> str:
    """Markdown of `per_kind_metrics` (or a summary's "per_kind_metrics"): a row per kind,
    a column per metric, each cell "mean +- std [ci_low, ci_high] (n)"."""
    lines = ["| kind | " + " | ".join(columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for kind, ms in table.items():
        cells = []
        for c in columns:
            st = ms.get(c)
            if not st or not st["n"]:
                cells.append("n/a")
                continue
            sd = "" if st["std"] is None else f" +- {st['std']:.3g}"
            cells.append(f"{st['mean']:.3g}{sd} [{st['ci_low']:.3g}, {st['ci_high']:.3g}] "
                         f"({st['n']})")  # fmt: skip
        lines.append(f"| {kind} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def summarize(
    rows: list[dict[str, Any]], *, settings: dict | None = None, timing: dict | None = None
) -> dict[str, Any]:
    """summary.json: counts (setup failures by reason, loop failures, crashed chunks, tank
    crossings), success rate over all n (setup failures count as failures) and over the
    environments that ran, the per-kind table, the per-kind metric summaries (mean, std,
    bootstrap CI of the mean: `per_kind_metrics`), mean / median / p5 / p95 / min / max of
    each metric over the environments that ran and did not fail, machine, date, times,
    rates."""
    ran = _ran(rows)
    good = [r for r in ran if not r.get("failed", True)]
    n_ok = sum(r["success"] for r in rows)
    reasons: dict[str, int] = {}
    for r in rows:
        for why in filter(None, r.get("setup_error", "").split("+")):
            reasons[why] = reasons.get(why, 0) + 1
    kinds: dict[str, dict[str, Any]] = {}
    for k in KINDS:
        rk = [r for r in rows if r["kind"] == k]
        if rk:
            s = sum(r["success"] for r in rk)
            rrk = _ran(rk)
            kinds[k] = {
                "n": len(rk), "n_success": s, "success_rate": s / len(rk),
                "n_setup_failed": len(rk) - len(rrk),
                "n_not_contact_held": sum(not r["ok_contact_held"] for r in rrk),
                "n_other_failures": sum(r["ok_contact_held"] and not r["success"] for r in rrk),
                "reasons_failed": {x: sum(not r[x] for r in rrk) for x in REASONS},
            }  # fmt: skip
    dist = {}
    for c in metric_columns(rows):
        v = np.asarray([r[c] for r in good if c in r], dtype=np.float64)
        v = v[np.isfinite(v)]
        stat = lambda f, v=v: _json_float(float(f(v))) if v.size else None  # noqa: E731
        dist[c] = {
            "n": int(v.size), "mean": stat(np.mean), "median": stat(np.median),
            "p5": stat(lambda x: np.percentile(x, 5)), "p95": stat(lambda x: np.percentile(x, 95)),
            "min": stat(np.min), "max": stat(np.max),
        }  # fmt: skip
    margins = {
        t: _json_float(min((r[f"tank_{t}_margin_low_j"] for r in ran), default=None))
        for t in ("impedance", "force")
    }
    mach = report.machine()
    return {
        "counts": {
            "n": len(rows),
            "n_setup_failed": sum(r["setup_failed"] for r in rows),
            "setup_reasons": reasons,
            "n_chunk_crashed": sum(r.get("chunk_crashed", False) for r in rows),
            "n_run": len(ran),
            "n_failed": sum(bool(r.get("failed", False)) for r in ran),
            "n_nonfinite": sum(not r["ok_no_failure"] for r in ran),
            "n_tank_crossed": sum(
                r["tank_impedance_crossed"] or r["tank_force_crossed"] for r in ran
            ),
            "n_success": n_ok,
            "reasons_failed": {r_: sum(not r[r_] for r in ran) for r_ in REASONS},
        },
        "success_rate": n_ok / len(rows) if rows else None,
        "success_rate_of_run": (sum(r["success"] for r in ran) / len(ran)) if ran else None,
        "tank_min_margin_low_j": margins,
        "passivity": passivity_summary(rows),
        "per_kind": kinds,
        "per_kind_metrics": per_kind_metrics(rows),
        "distributions": dist,
        "settings": settings or {},
        "timing": {
            k: (_json_float(v) if isinstance(v, float) else v) for k, v in (timing or {}).items()
        },
        "machine": mach,
        "date": mach["date"],
    }


def per_kind_table(summary: dict[str, Any]) -> str:
    """The per-kind success table (markdown) of a summary: per kind, environments, successes,
    setup failures, environments that ran but did not hold contact, and environments that
    held contact but failed another check (joint or torque limits, tanks, loop failure)."""
    lines = [
        "| kind | n | success | rate | setup failed | not contact held | other failures |",
        "|---|---|---|---|---|---|---|",
    ]
    tot = dict.fromkeys(("n", "n_success", "n_setup_failed", "n_not_contact_held",
                         "n_other_failures"), 0)  # fmt: skip
    for k, v in summary["per_kind"].items():
        lines.append(
            f"| {k} | {v['n']} | {v['n_success']} | {v['success_rate']:.1%} | "
            f"{v['n_setup_failed']} | {v['n_not_contact_held']} | {v['n_other_failures']} |"
        )
        for f in tot:
            tot[f] += v[f]
    crashed = summary["counts"].get("n_chunk_crashed", 0)
    if crashed:
        lines.append(f"| (in crashed chunks) | {crashed} | 0 | 0.0% | - | - | - |")
        tot["n"] += crashed
    rate = tot["n_success"] / tot["n"] if tot["n"] else 0.0
    lines.append(
        f"| all | {tot['n']} | {tot['n_success']} | {rate:.1%} | {tot['n_setup_failed']} | "
        f"{tot['n_not_contact_held']} | {tot['n_other_failures']} |"
    )
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Files


def _csv_value(v: Any) -> Any:
    return repr(v) if isinstance(v, float) else v


def write_rows_csv(rows: list[dict[str, Any]], path: pathlib.Path) -> None:
    """rows.csv: one line per env; floats written with repr (exact round trip), NaN as nan.
    The columns are every row's, in order, and `chunk_error` (empty unless a chunk crashed)."""
    cols: list[str] = []
    for r in rows:
        cols += [c for c in r if c not in cols]
    cols += [c for c in ("chunk_error",) if c not in cols]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, restval="")
        w.writeheader()
        for r in rows:
            w.writerow({k: _csv_value(v) for k, v in r.items()})


DIST_PLOTS = {
    "force_mae": ("force_mae_n", "force MAE [N]"),
    "motion_mae": ("motion_mae_*_mm", "motion MAE [mm]"),
    "alignment_error": ("alignment_mean_deg", "mean alignment error in contact [deg]"),
    "contact_loss": ("contact_loss_fraction", "contact loss fraction after first contact"),
    "tank_margin": ("tank_*_margin_low_j", "tank level minus its lower limit, minimum [J]"),
}


# The files `plot_distributions` writes.
DIST_FILES = (*(f"dist_{name}.png" for name in DIST_PLOTS), "dist_success_by_kind.png")


def plot_distributions(rows: list[dict[str, Any]], out_dir: pathlib.Path) -> list[pathlib.Path]:
    """dist_*.png: histograms of force MAE, motion MAE (x, y, z), alignment error, contact
    loss and the tanks' lowest margins over the envs that ran and did not fail, and the
    success rate by surface kind."""
    from vaufic_jax.plots import plot_success_by_kind, plt, save_figure

    good = [r for r in _ran(rows) if not r.get("failed", True)]
    paths = []
    for name, (col, label) in DIST_PLOTS.items():
        fig, ax = plt.subplots(figsize=(5, 3.2), constrained_layout=True)
        if "*" in col:
            parts = ("x", "y", "z") if col.startswith("motion") else ("impedance", "force")
            cols = [col.replace("*", a) for a in parts]
        else:
            cols = [col]
        for c in cols:
            v = np.asarray([r[c] for r in good], dtype=np.float64)
            v = v[np.isfinite(v)]
            if v.size:
                ax.hist(v, bins=min(30, max(5, v.size // 2)), alpha=0.6, label=c)
        ax.set_xlabel(label)
        ax.set_ylabel("environments")
        ax.set_title(f"{len(good)} environments")
        if len(cols) > 1:
            ax.legend(fontsize=8)
        p = out_dir / f"dist_{name}.png"
        save_figure(fig, p)
        paths.append(p)
    per_kind = {
        k: {
            "n": sum(r["kind"] == k for r in rows),
            "n_success": sum(r["success"] for r in rows if r["kind"] == k),
        }
        for k in KINDS
        if any(r["kind"] == k for r in rows)
    }
    p = out_dir / "dist_success_by_kind.png"
    plot_success_by_kind(per_kind, p)
    paths.append(p)
    return paths
