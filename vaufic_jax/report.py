"""Provenance and tables for the numbers the scripts write (machine, date, versions)."""

from __future__ import annotations

import datetime
import os
import platform
from typing import Any

import jax
import mujoco


def machine() -> dict[str, Any]:
    """Where and when a number was measured."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "devices": [str(d) for d in jax.devices()],
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, list | tuple):
        return " / ".join(_fmt(x) for x in v)
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


_ROWS = [
    ("motion MAE x/y/z [mm]", lambda m: m["motion_mae_mm"], "9 / 8 / 4"),
    ("motion RMSE x/y/z [mm]", lambda m: m["motion_rmse_mm"], "10 / 10 / 6"),
    ("motion MAE after rho_align = 1 [mm]", lambda m: m["motion_mae_after_align_mm"], "-"),
    ("rho_align reaches 1 at [s]", lambda m: m["rho_align_full_at_s"], "~5"),
    ("force MAE [N] (measured vs rho_frc f_d)", lambda m: m["force_mae_n"], "~2"),
    ("force RMSE [N]", lambda m: m["force_rmse_n"], "~3"),
    ("force MAE, true contact force [N]", lambda m: m["force_true_mae_n"], "-"),
    ("force RMSE measured / true, from 0.5 s after first contact [N]", lambda m: [m["force_rmse_settled_n"], m["force_true_rmse_settled_n"]], "-"),
    ("true normal force min, from 0.5 s after first contact [N]", lambda m: m["force_true_min_settled_n"], "-"),
    ("impact peak, true normal force [N]", lambda m: m["impact_peak_n"], "-"),
    ("S_t,i min / max [J]", lambda m: [m["tank_impedance_j"]["min"], m["tank_impedance_j"]["max"]], "> 1 / <= 32"),
    ("S_t,f min / max [J]", lambda m: [m["tank_force_j"]["min"], m["tank_force_j"]["max"]], "stays at 2"),
    ("contact loss after first contact", lambda m: m["contact_loss_fraction"], "-"),
    ("alignment error mean / max [deg]", lambda m: [m["alignment_error_deg"]["mean"], m["alignment_error_deg"]["max"]], "-"),
    ("first contact [s]", lambda m: m["first_contact_s"], "-"),
    ("duration [s]", lambda m: m["duration_s"], "20"),
    ("failed", lambda m: m["failed"], "-"),
]  # fmt: skip


def metrics_table(columns: dict[str, dict], with_paper: bool = True) -> str:
    """A markdown table: one row per metric, one column per run (and the paper's values)."""
    names = list(columns)
    head = "| metric | " + " | ".join(names) + (" | paper |" if with_paper else " |")
    sep = "|---" * (len(names) + 1 + int(with_paper)) + "|"
    lines = [head, sep]
    for label, get, paper in _ROWS:
        cells = [_fmt(get(columns[n])) for n in names]
        lines.append(
            f"| {label} | " + " | ".join(cells) + (f" | {paper} |" if with_paper else " |")
        )
    return "\n".join(lines)


def metrics_markdown(out: dict[str, Any]) -> str:
    """metrics.md of experiments/paper_wiping.py."""
    mach = out["machine"]
    parts = [
        "# Paper wiping experiment: metrics",
        "",
        f"`{out['command']}` on {mach['cpu']} ({mach['cores']} cores), {mach['date']}, "
        f"jax {mach['jax']}, mujoco {mach['mujoco']}; vision: {out['vision']}; "
        f"contact: {out.get('contact', 'mujoco')}; "
        f"wall time {out['wall_time_s']:.0f} s.",
        "",
        metrics_table({"VA-UFIC (this run)": out["main"]}),
    ]
    if "vision_pipeline" in out:
        v = out["vision_pipeline"]
        parts += [
            "",
            f"Vision pipeline (Open3D, two threads): {v['frames']} frames, "
            f"latency mean {_fmt(v['latency_ms_mean'])} ms (p95 {_fmt(v['latency_ms_p95'])} ms), "
            f"valid {_fmt(v['valid_fraction'])}; the paper: 3 FPS, 300 ms.",
        ]
    if "ablations" in out:
        abl = {k: v for k, v in out["ablations"].items() if k != "vision"}
        parts += ["", f"## Ablations (paper surface, {out['ablations']['vision']} vision)", ""]
        parts.append(metrics_table(abl))
    if "surfaces" in out:
        srf = {k: v for k, v in out["surfaces"].items() if k != "vision"}
        parts += ["", f"## Curvature family (VA-UFIC, {out['surfaces']['vision']} vision)", ""]
        parts.append(metrics_table(srf, with_paper=False))
    return "\n".join(parts) + "\n"
