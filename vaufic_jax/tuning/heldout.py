"""Held-out evaluation: candidate gains on unseen curvatures with the exact law.

    heldout(cfg, {"table1": p0, "tuned": p1}) -> {name: evaluate(...)}, paired(before, after)
    heldout(cfg, ..., loop="reference")   the same in the C reference loop (transfer)

Metrics per environment are `metrics.trajectory_metrics` (the batch evaluation's names,
flattened: `motion_mae_x_mm`, `force_rmse_settled_n`, `impact_peak_n`, ...), the loss terms
(`loss_<term>`) and the loss.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np

from vaufic_jax import controller, metrics, robot, rollout
from vaufic_jax.controller import ControllerParams
from vaufic_jax.devices import split_rows
from vaufic_jax.policy import paper_policy
from vaufic_jax.reference.loop import reference_rollout_like
from vaufic_jax.tuning.config import TunerConfig
from vaufic_jax.tuning.loss import LossConfig, loss_terms, relative_terms, weighted
from vaufic_jax.tuning.params import TuningError
from vaufic_jax.tuning.problem import (
    eval_config,
    eval_model,
    make_rollout_batch,
    scenes_from_seed,
)


def _scalar_metrics(m: dict[str, Any]) -> dict[str, float]:
    """The paper's metrics of one trajectory as flat scalars (None -> nan)."""
    f = lambda v: float("nan") if v is None else float(v)  # noqa: E731
    out = {
        "force_mae_n": f(m["force_mae_n"]),
        "force_rmse_n": f(m["force_rmse_n"]),
        "force_true_mae_n": f(m["force_true_mae_n"]),
        "force_rmse_settled_n": f(m["force_rmse_settled_n"]),
        "force_true_rmse_settled_n": f(m["force_true_rmse_settled_n"]),
        "force_true_min_settled_n": f(m["force_true_min_settled_n"]),
        "impact_peak_n": f(m["impact_peak_n"]),
        "alignment_mean_deg": f(m["alignment_error_deg"]["mean"]),
        "alignment_max_deg": f(m["alignment_error_deg"]["max"]),
        "contact_loss_fraction": f(m["contact_loss_fraction"]),
        "tank_impedance_min_j": f(m["tank_impedance_j"]["min"]),
        "tank_force_min_j": f(m["tank_force_j"]["min"]),
        "failed": float(m["failed"]),
    }
    for i, ax in enumerate("xyz"):
        out[f"motion_mae_{ax}_mm"] = f(m["motion_mae_mm"][i])
        out[f"motion_rmse_{ax}_mm"] = f(m["motion_rmse_mm"][i])
    return out


def spread(values: Sequence[float]) -> dict[str, float]:
    """mean, std, median, min, max of the finite values (and how many were finite)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"mean": None, "std": None, "median": None, "min": None, "max": None, "n": 0}
    return {
        "mean": float(v.mean()),
        "std": float(v.std()),
        "median": float(np.median(v)),
        "min": float(v.min()),
        "max": float(v.max()),
        "n": int(v.size),
    }


def evaluate(
    params: ControllerParams,
    scenes: rollout.Scene,
    keys: jax.Array,
    rollout_batch: Callable,
    loss_cfg: LossConfig = LossConfig(),
) -> dict[str, Any]:
    """Per-environment metrics (`metrics.trajectory_metrics`, flattened) and loss terms of
    `params` on `scenes` with a compiled `make_rollout_batch` (use `eval_config`: exact law),
    and their spread: {"per_env": [...], "summary": {metric: spread}}."""
    return evaluate_trajectories(rollout_batch(params, scenes, keys), params, loss_cfg)


def evaluate_reference(
    params: ControllerParams,
    scenes: rollout.Scene,
    config: rollout.LoopConfig,
    loss_cfg: LossConfig = LossConfig(),
) -> dict[str, Any]:
    """`evaluate` in the C reference loop (`reference.loop.reference_rollout_like`: Python
    over C MuJoCo, float64, one environment at a time; vision "oracle" or "none")."""
    model = robot.load_model()
    policy = paper_policy()
    n = jax.tree.leaves(scenes)[0].shape[0]
    runs = [
        reference_rollout_like(
            params, jax.tree.map(lambda a, i=i: a[i], scenes), policy, model=model,
            config=config, seed=i,
        )
        for i in range(n)
    ]  # fmt: skip
    fields = [f.name for f in dataclasses.fields(rollout.Trajectory) if f.name != "ledger"]
    stacked = {k: np.stack([r[k] for r in runs]) for k in fields}
    traj = rollout.Trajectory(  # float32, as the MJX loop records (metrics, loss in float32)
        **{k: a.astype(np.float32) if a.dtype == np.float64 else a for k, a in stacked.items()}
    )
    return evaluate_trajectories(traj, params, loss_cfg)


def _excess_j(ledger, params: ControllerParams, i: int) -> float:
    """Environment i's energy past both tanks [J]: max(0, S_min - the lowest level of every
    1 kHz step), summed over the tanks (`passivity`, "excess")."""
    lo_i = float(np.asarray(params.S_ti_min_j)) - float(ledger.impedance.min_j[i])
    lo_f = float(np.asarray(params.S_tf_min_j)) - float(ledger.force.min_j[i])
    return max(0.0, lo_i) + max(0.0, lo_f)


def evaluate_trajectories(
    traj: rollout.Trajectory, params: ControllerParams, loss_cfg: LossConfig = LossConfig()
) -> dict[str, Any]:
    """`evaluate` of a batch of recorded trajectories (leading axis: environments)."""
    terms = jax.vmap(lambda t: loss_terms(t, params, loss_cfg))(traj)
    traj = jax.tree.map(np.asarray, traj)
    n = traj.failed.shape[0]
    per_env = []
    for i in range(n):
        m = _scalar_metrics(metrics.trajectory_metrics(jax.tree.map(lambda a, i=i: a[i], traj)))
        if traj.ledger is not None:  # the passivity ledger's excess (0 with the tanks)
            m["passivity_excess_j"] = _excess_j(traj.ledger, params, i)
        for k, v in terms.items():
            m[f"loss_{k}"] = float(v[i])
        m["loss"] = float(weighted({k: v[i] for k, v in terms.items()}, loss_cfg))
        per_env.append(m)
    summary = {k: spread([e[k] for e in per_env]) for k in per_env[0]}
    return {"per_env": per_env, "summary": summary}


def heldout(
    cfg: TunerConfig,
    candidates: dict[str, ControllerParams],
    *,
    vision: str | None = None,
    contact: str | None = None,
    loop: str = "mjx",
) -> dict[str, Any]:
    """Each candidate on `cfg.n_heldout` held-out curvatures (seed `cfg.heldout_seed`,
    `cfg.stratify`; `cfg.env_batch` vmapped at a time) for
    `cfg.eval_duration_s` with the exact law, the scene's solver iterations and the contact
    model `contact` (None: `cfg.eval_contact`, whose None is the loop's default):
    {name: evaluate(...)} plus the kinds, the loop, contact and vision and the compile / run
    times. loop: "mjx" (the batched loop) or "reference" (the C reference loop; its vision is
    "oracle" or "none", so `vision` must be one of them). With a relative loss, each
    candidate's "loss" is relative to the "table1" candidate's terms, curvature by
    curvature."""
    if loop not in ("mjx", "reference"):
        raise TuningError(f"loop must be mjx or reference, got {loop!r}")
    for name, params in candidates.items():
        controller.require_params(params, f"heldout(candidates[{name!r}])")
    scenes, keys, kinds = scenes_from_seed(cfg.heldout_seed, cfg.n_heldout, stratify=cfg.stratify)
    config = eval_config(
        cfg.eval_duration_s, vision or cfg.vision, contact or cfg.eval_contact,
        cfg.damp_velocity_error,
    )  # fmt: skip
    compile_s = 0.0
    if loop == "reference":  # C MuJoCo, one environment at a time: nothing to compile

        def run(params: ControllerParams) -> dict[str, Any]:
            return evaluate_reference(params, scenes, config, cfg.loss)
    else:
        fn = jax.jit(  # the environments over every device (one device: as before)
            split_rows(make_rollout_batch(eval_model(), config, env_batch=cfg.env_batch), (1, 2))
        )
        programs: dict[Any, Any] = {}  # one per parameter structure (a schedule, or none)

        def run(params: ControllerParams) -> dict[str, Any]:
            nonlocal compile_s
            form = jax.tree.structure(params)
            if form not in programs:
                t0 = time.perf_counter()
                programs[form] = fn.lower(params, scenes, keys).compile()
                compile_s += time.perf_counter() - t0
            return evaluate(params, scenes, keys, programs[form], cfg.loss)

    out: dict[str, Any] = {
        "kinds": list(kinds),
        "loop": loop,
        "contact": config.contact,
        "vision": config.vision,
    }
    for name, params in candidates.items():
        t1 = time.perf_counter()
        c0 = compile_s
        out[name] = run(params)
        out[name]["wall_s"] = time.perf_counter() - t1 - (compile_s - c0)
    out["compile_s"] = compile_s
    if cfg.loss.relative and "table1" in candidates:
        for name in candidates:
            _relative_loss(out[name], out["table1"], cfg.loss)
    return out


def _relative_loss(ev: dict[str, Any], table1: dict[str, Any], loss_cfg: LossConfig) -> None:
    """Each environment's "loss" of `evaluate` output ev in the relative form, against
    Table I's terms on the same environment (the relative objective's held-out loss)."""
    for e, r in zip(ev["per_env"], table1["per_env"], strict=True):
        terms = {t: e[f"loss_{t}"] for t in LossConfig.TERMS}
        ref = {t: r[f"loss_{t}"] for t in LossConfig.TERMS}
        e["loss"] = float(weighted(relative_terms(terms, ref), loss_cfg))
    ev["summary"]["loss"] = spread([e["loss"] for e in ev["per_env"]])


def paired(before: dict[str, Any], after: dict[str, Any]) -> dict[str, Any]:
    """Per metric, the spread of after - before over the same environments (`evaluate`
    outputs) and in how many environments it fell."""
    out = {}
    for k in [k for k in before["per_env"][0] if k in after["per_env"][0]]:  # older files
        d = np.array(
            [b[k] - a[k] for a, b in zip(before["per_env"], after["per_env"], strict=True)]
        )
        out[k] = {**spread(d), "n_lower": int(np.sum(d < 0)), "n_higher": int(np.sum(d > 0))}
    return out


# Issue 13's goals on held-out curvatures (20 s, exact law): the relative change of the mean,
# tuned against Table I, at most this much (lower is better), or, for the tank minima, no
# lower than Table I's (higher is better: the margin to S_min).
GOALS: dict[str, float] = {
    "force_rmse_settled_n": -0.30,
    "force_true_rmse_settled_n": -0.30,
    "motion_mae_x_mm": -0.30,
    "motion_mae_y_mm": -0.30,
    "impact_peak_n": 0.0,
    "alignment_mean_deg": 0.0,
    "contact_loss_fraction": 0.0,
}
NO_LOWER = ("tank_impedance_min_j", "tank_force_min_j")
GOAL_RTOL = 1e-3  # "no worse" allows this relative change (float32 rounding of equal runs)


def goals(table1: dict[str, Any], tuned: dict[str, Any]) -> dict[str, Any]:
    """Per goal metric: Table I's and the tuned mean, the relative change, the goal and
    whether it is met (`evaluate` outputs on the same environments)."""
    out = {}
    for k in (*GOALS, *NO_LOWER):
        a, b = table1["summary"][k]["mean"], tuned["summary"][k]["mean"]
        if a is None or b is None:
            out[k] = {"table1": a, "tuned": b, "met": None}
            continue
        rel = (b - a) / abs(a) if a else float("inf") if b > a else 0.0
        met = rel >= -GOAL_RTOL if k in NO_LOWER else rel <= GOALS[k] + GOAL_RTOL
        goal = "no lower" if k in NO_LOWER else GOALS[k]
        out[k] = {"table1": a, "tuned": b, "relative_change": rel, "goal": goal, "met": met}
    out["all_met"] = all(v["met"] for v in out.values() if isinstance(v, dict))
    return out


def compare(
    cfg: TunerConfig, table1: ControllerParams, tuned: ControllerParams, **kw: Any
) -> dict[str, Any]:
    """`heldout` of Table I and the tuned gains as a run's summary records it: the kinds,
    compile time, each candidate's summary / per-environment metrics / wall time, and the
    paired differences "tuned_minus_table1". kw: `heldout`'s options."""
    ho = heldout(cfg, {"table1": table1, "tuned": tuned}, **kw)
    return {
        **{k: ho[k] for k in ("kinds", "loop", "contact", "vision", "compile_s")},
        **{
            k: {"summary": ho[k]["summary"], "per_env": ho[k]["per_env"], "wall_s": ho[k]["wall_s"]}
            for k in ("table1", "tuned")
        },
        "tuned_minus_table1": paired(ho["table1"], ho["tuned"]),
        "goals": goals(ho["table1"], ho["tuned"]),
    }


def transfers(
    cfg: TunerConfig,
    table1: ControllerParams,
    tuned: ControllerParams,
    contacts: Sequence[str] = (),
    reference_contacts: Sequence[str] = (),
) -> dict[str, Any]:
    """A run's "transfer" entries: `compare` under each contact model of `contacts` (the
    run's held-out vision), and for each of `reference_contacts` the MJX loop and the C
    reference loop with oracle vision, "mjx_oracle_<c>" and "reference_oracle_<c>" (the
    reference loop has no depth camera)."""
    out = {c: compare(cfg, table1, tuned, contact=c) for c in contacts}
    for c in reference_contacts:
        for loop in ("mjx", "reference"):
            out[f"{loop}_oracle_{c}"] = compare(
                cfg, table1, tuned, contact=c, vision="oracle", loop=loop
            )
    return out
