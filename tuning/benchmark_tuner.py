"""Gradient tuner (adam through the MJX loop) vs a gradient-free (1+1)-ES at equal rollouts,
and the cost of one gradient of the full 20 s experiment.

    python tuning/benchmark_tuner.py --out DIR                 # DIR/tuner_vs_baseline.{png,json}
    python tuning/benchmark_tuner.py --out DIR --measure-cost  # DIR/cost.json as well
    python tuning/benchmark_tuner.py --out DIR --cost-only --gradient-quality 0,3

Counting: one rollout = one environment simulated over the training horizon. An ES
evaluation costs n_train rollouts. A gradient step (forward + backward of every
environment) costs n_train x r rollout-equivalents, r = (time of value_and_grad) / (time of
the forward loss) measured in this run on the same batch and compiled functions. Both
methods optimise the same training objective (smooth law, 1 solver iteration) and start at
Table I; the ES gets the budget the gradient steps used.

--gradient-quality W,W,..: at Table I on the training batch, the cosine between the
tuner's gradient (per aggregate, backprop truncated every W s, 0 = the full horizon) and
the slope the loss shows over a large step, central differences of +-h (--fd-step, 0.1 in
log space, ~10 %) per parameter: what an optimiser would want to follow through chaotic
contact, where the local gradient and the finite-scale slope differ. DIR/gradient_quality.json.

--measure-cost: time and RSS high-water of one value_and_grad of the full 20 s experiment
on --cost-n (8) curvatures vs the forward loss of the same batch, each in a subprocess
(RSS is per process), compile time reported apart.
"""

import argparse
import dataclasses
import json
import pathlib
import resource
import subprocess
import sys
import time

import vaufic_jax  # noqa: F401  (sets the XLA CPU flag before jax loads)

# isort: split
import jax
import numpy as np

from vaufic_jax import controller, plots, report, tuning


def _setup(n: int, duration_s: float, cfg: tuning.TunerConfig, checkpoint: bool = True):
    """n training scenes, their keys and kinds, Table I and the training loss of `cfg`."""
    scenes, keys, kinds = tuning.scenes_from_seed(cfg.train_seed, n)
    base = controller.make_params()
    train = tuning.train_config(duration_s, cfg.temperature, cfg.vision, checkpoint, cfg.truncate_s)
    loss = tuning.make_loss_fn(tuning.train_model(), train, cfg.loss, base)
    return scenes, keys, kinds, base, loss


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def _rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # KiB on Linux


def child(mode: str, n: int, duration_s: float, checkpoint: bool) -> dict:
    """One measurement in this process: compile, then one call."""
    cfg = tuning.TunerConfig()
    scenes, keys, _, base, loss = _setup(n, duration_s, cfg, checkpoint)
    theta = tuning.from_params(base, cfg.names)
    rss0 = _rss_gb()
    f = tuning.make_value(loss) if mode == "forward" else tuning.make_value_and_grad(loss)
    t0 = time.perf_counter()
    compiled = f.lower(theta, scenes, keys).compile()
    compile_s = time.perf_counter() - t0
    rss_compile = _rss_gb()
    out, run_s = _timed(compiled, theta, scenes, keys)
    return {
        "mode": mode, "n_envs": n, "duration_s": duration_s, "checkpoint": checkpoint,
        "compile_s": compile_s, "run_s": run_s, "env_steps_per_s": n * duration_s * 1e3 / run_s,
        "rss_before_compile_gb": rss0, "rss_peak_after_compile_gb": rss_compile,
        "rss_peak_gb": _rss_gb(), "loss": float(out[0]), "ok": np.asarray(out[-1]["ok"]).tolist(),
    }  # fmt: skip


def measure_cost(n: int, duration_s: float, extra: list[str]) -> dict:
    runs = {}
    modes = [("forward", duration_s, True), ("grad", duration_s, True)]
    for spec in extra:  # e.g. "grad:2:0" = gradient, 2 s, no checkpoint
        m, d, c = spec.split(":")
        modes.append((m, float(d), c == "1"))
    for mode, d, ck in modes:
        cmd = [sys.executable, __file__, "--child", mode, "--cost-n", str(n)]
        cmd += ["--cost-duration", str(d), "--cost-checkpoint", str(int(ck))]
        print("measuring", mode, f"{n} envs x {d} s, checkpoint={ck}", flush=True)
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
        line = [ln for ln in res.stdout.splitlines() if ln.startswith("{")]
        if res.returncode or not line:
            runs[f"{mode}_{d:g}s_ckpt{int(ck)}"] = {"error": res.stderr[-2000:]}
            continue
        runs[f"{mode}_{d:g}s_ckpt{int(ck)}"] = r = json.loads(line[-1])
        print(json.dumps(r), flush=True)
    fwd = runs.get(f"forward_{duration_s:g}s_ckpt1", {})
    grd = runs.get(f"grad_{duration_s:g}s_ckpt1", {})
    out = {"runs": runs, "machine": report.machine()}
    if "run_s" in fwd and "run_s" in grd:
        out["grad_over_forward_time"] = grd["run_s"] / fwd["run_s"]
        out["grad_rss_peak_gb"] = grd["rss_peak_gb"]
        out["goal"] = {"time_ratio_at_most": 10.0, "rss_gb_at_most": 4.0}
        out["meets_goal"] = bool(out["grad_over_forward_time"] <= 10 and grd["rss_peak_gb"] <= 4)
    return out


def tuner_vs_baseline(a: argparse.Namespace) -> dict:
    cfg = tuning.TunerConfig(
        n_train=a.n_train, duration_s=a.duration, steps=a.grad_steps, truncate_s=a.truncate or None
    ).validate()
    scenes, keys, kinds, base, loss = _setup(a.n_train, a.duration, cfg)
    theta0 = tuning.from_params(base, cfg.names)
    t0 = time.perf_counter()
    value = tuning.make_value(loss).lower(theta0, scenes, keys).compile()
    t1 = time.perf_counter()
    vg = (
        tuning.make_value_and_grad(loss, cfg.clip_factor, cfg.aggregate)
        .lower(theta0, scenes, keys)
        .compile()
    )
    t2 = time.perf_counter()
    _, t_fwd = _timed(value, theta0, scenes, keys)
    _, t_fwd2 = _timed(value, theta0, scenes, keys)
    _, t_grad = _timed(vg, theta0, scenes, keys)
    ratio = t_grad / min(t_fwd, t_fwd2)
    print(f"forward {min(t_fwd, t_fwd2):.1f} s, gradient {t_grad:.1f} s: ratio {ratio:.2f}")

    res = tuning.tune(cfg, a.out / "grad_run", value_and_grad=vg, data=(scenes, keys))
    grad_loss = [h["loss"] for h in res.history]
    final_grad, _ = _timed(value, res.theta, scenes, keys)
    grad_x = [(k + 1) * ratio * a.n_train for k in range(len(grad_loss))]
    grad_x.append(grad_x[-1] + a.n_train)  # the final forward evaluation
    grad_loss.append(float(final_grad[0]))

    flat0, unflatten = tuning.flatten_theta(theta0)
    names = list(theta0)
    lo, hi = tuning.log_bounds(names)
    lo_f, _ = tuning.flatten_theta(lo)
    hi_f, _ = tuning.flatten_theta(hi)
    n_evals = max(2, round(len(res.history) * ratio) + 1)  # the same budget, in rollouts
    from tqdm import tqdm

    bar = tqdm(total=n_evals, desc="(1+1)-ES", unit="eval")
    raw = []

    def f(x):
        v = float(value(unflatten(x), scenes, keys)[0])
        raw.append(v)
        bar.update(1)
        return v if np.isfinite(v) else np.inf

    t3 = time.perf_counter()
    x_es, _, best = tuning.one_plus_one_es(f, flat0, lo_f, hi_f, n_evals, seed=a.seed)
    es_wall = time.perf_counter() - t3
    bar.close()
    es_params = tuning.to_params(unflatten(x_es), base)
    out = {
        "config": cfg.to_json(), "kinds": list(kinds), "machine": report.machine(),
        "compile_s": {"forward": t1 - t0, "value_and_grad": t2 - t1},
        "time_s": {"forward": min(t_fwd, t_fwd2), "value_and_grad": t_grad,
                   "grad_run": sum(h["wall_s"] for h in res.history), "es_run": es_wall},
        "rollouts_per_gradient_step": ratio * a.n_train, "grad_over_forward_time": ratio,
        "gradient": {"rollouts": grad_x, "loss": grad_loss,
                     "best": np.minimum.accumulate(grad_loss).tolist(),
                     "params": tuning.params_json(res.params, cfg.names),
                     "env_grad_norm": [h["env_grad_norm"] for h in res.history]},
        "es": {"rollouts": [(i + 1) * a.n_train for i in range(n_evals)], "loss": raw,
               "best": best, "params": tuning.params_json(es_params, cfg.names)},
        "table1_loss": grad_loss[0],
    }  # fmt: skip
    plots.plot_tuner_vs_baseline(out, a.out / "tuner_vs_baseline.png")
    return out


def _cos(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


def gradient_quality(a: argparse.Namespace) -> dict:
    cfg = tuning.TunerConfig(n_train=a.n_train, duration_s=a.duration).validate()
    scenes, keys, kinds, base, loss = _setup(a.n_train, a.duration, cfg)
    theta0 = tuning.from_params(base, cfg.names)
    flat0, unflatten = tuning.flatten_theta(theta0)
    value = jax.jit(tuning.make_value(loss))
    f = lambda x: float(value(unflatten(x), scenes, keys)[0])  # noqa: E731
    h, fd = a.fd_step, []
    for i in range(flat0.size):
        e = np.zeros_like(flat0)
        e[i] = h
        fd.append((f(flat0 + e) - f(flat0 - e)) / (2 * h))
        print(f"slope {i}: {fd[-1]:.4g}", flush=True)
    fd = np.asarray(fd)
    out = {"config": cfg.to_json(), "kinds": list(kinds), "machine": report.machine(),
           "fd_step_log": h, "slope": fd.tolist(), "windows": {}}  # fmt: skip
    for w in (float(x) for x in a.gradient_quality.split(",")):
        cfg_w = dataclasses.replace(cfg, truncate_s=w or None)
        _, _, _, _, loss_w = _setup(a.n_train, a.duration, cfg_w)
        _, _, g, norms, ok = tuning.make_env_value_and_grad(loss_w)(theta0, scenes, keys)
        G = np.stack([tuning.flatten_theta(jax.tree.map(lambda x: x[i], g))[0]  # noqa: B023
                      for i in range(len(kinds))])  # fmt: skip
        cos = {}
        for agg in tuning.AGGREGATES:
            batch_g, _ = tuning.combine(g, norms, ok, agg, cfg.clip_factor)
            cos[agg] = _cos(tuning.flatten_theta(batch_g)[0], fd)
        direction = tuning.flatten_theta(tuning.combine(g, norms, ok, "direction")[0])[0]
        res = {"env_grad_norm": np.asarray(norms).tolist(), "env_ok": np.asarray(ok).tolist(),
               "env_cos": [_cos(gi, fd) for gi in G], "cos": cos,
               "sign_agreement_direction": float(np.mean(np.sign(direction) == np.sign(fd)))}  # fmt: skip
        out["windows"]["full" if not w else f"{w:g}s"] = res
        print(f"window {w or 'full'}: " + json.dumps(res), flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=pathlib.Path)
    d = tuning.TunerConfig()
    ap.add_argument("--n-train", type=int, default=d.n_train)
    ap.add_argument("--duration", type=float, default=d.duration_s, help="s per training rollout")
    ap.add_argument("--grad-steps", type=int, default=6)
    ap.add_argument("--truncate", type=float, default=d.truncate_s,
                    help="truncated backprop window, s (0: full horizon)")  # fmt: skip
    ap.add_argument("--seed", type=int, default=0, help="ES seed")
    ap.add_argument("--measure-cost", action="store_true")
    ap.add_argument("--cost-only", action="store_true", help="skip the tuner comparison")
    ap.add_argument("--cost-n", type=int, default=8)
    ap.add_argument("--cost-duration", type=float, default=20.0)
    ap.add_argument("--cost-checkpoint", type=int, default=1)
    ap.add_argument("--cost-extra", nargs="*", default=[], help='e.g. "grad:2:0" "grad:2:1"')
    ap.add_argument("--gradient-quality", default="", help="windows [s], 0 = full: 0,3")
    ap.add_argument("--fd-step", type=float, default=0.1, help="log-space step of the slope")
    ap.add_argument("--child", choices=["forward", "grad"], help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(a.child, a.cost_n, a.cost_duration, bool(a.cost_checkpoint))))
        return
    if a.out is None:
        ap.error("--out is required")
    a.out.mkdir(parents=True, exist_ok=True)
    if not a.cost_only:
        out = tuner_vs_baseline(a)
        (a.out / "tuner_vs_baseline.json").write_text(json.dumps(out, indent=1))
        print(f"adam best {min(out['gradient']['best']):.4g}, ES best {out['es']['best'][-1]:.4g},"
              f" Table I {out['table1_loss']:.4g}")  # fmt: skip
    if a.gradient_quality:
        gq = gradient_quality(a)
        (a.out / "gradient_quality.json").write_text(json.dumps(gq, indent=1))
    if a.measure_cost or (a.cost_only and not a.gradient_quality):
        cost = measure_cost(a.cost_n, a.cost_duration, a.cost_extra)
        (a.out / "cost.json").write_text(json.dumps(cost, indent=1))
        print(json.dumps({k: v for k, v in cost.items() if k != "runs"}, indent=1))


if __name__ == "__main__":
    main()
