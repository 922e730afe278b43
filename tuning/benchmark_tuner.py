"""Gradient tuner (adam through the MJX loop) vs CMA-ES (evosax, the population vmapped
through the loop) at equal rollouts, and the cost of one gradient of the full experiment.

    python tuning/benchmark_tuner.py --out DIR                 # DIR/tuner_vs_cmaes.{png,json}
    python tuning/benchmark_tuner.py --out DIR --measure-cost  # DIR/cost.json as well
    python tuning/benchmark_tuner.py --out DIR --cost-only --gradient-quality first_order

Counting: one rollout = one environment simulated over the training horizon. A CMA-ES
generation costs population x n_train rollouts. A gradient step (forward + backward of
every environment) costs n_train x r rollout-equivalents, r = (time of value_and_grad) /
(time of the forward loss) measured in this run on the same batch and compiled functions.
Both methods optimise the same training objective (smooth law, 1 solver iteration) on the
same curvatures, start at Table I and get the same --budget of rollouts; each runs --seeds
times (the first-order gradient is deterministic: adam runs once). The report gives the
rollouts each needs to reach CMA-ES's final loss (mean over its seeds), and wall-clock
curves (CMA-ES's vmapped population is cheaper per rollout than the lax.map forward).
--resume continues each run from its checkpoint in DIR and reuses the finished ones (the
cost ratios are measured again).

--gradient-quality NAME,NAME,..: at Table I on the training batch, each gradient
estimator's gradients (`truncated` cuts the backward pass every --truncate s, default 3; the
sampled estimators use --samples K and --sigma) against the loss's central differences of
+-h per parameter in log space, for every h of --fd-step (e.g. 0.1,0.01: one compile, 20
forward rollouts of the batch per h): each curvature's gradient against its own slope
(env_cos; env_cos_batch_slope against the batch's, as the first measurements reported), and
each aggregate's batch gradient against the batch slope (cos; "mean" is the gradient of the
batch loss, "direction" a vote that even an exact gradient does not align with it). A large
h measures the loss's change at that scale (a secant), a small one its local slope, until
float rounding dominates: --noise-samples K evaluates the loss at K offsets of ~1e-6 and
reports the rms residual from the first-order gradient's linear prediction (env_noise_rms),
the noise a difference of step h carries as ~noise / h. --per-term adds the forward-mode
Jacobian of every loss term and the terms' slopes (which term a disagreement comes from).
JAX_ENABLE_X64=1 runs it all in float64. Each estimator's time against the forward loss.
DIR/gradient_quality.json, with the command. docs/gradients.md has the measurements.

--measure-cost: time and RSS high-water of one value_and_grad of the full 20 s experiment
on --cost-n (8) curvatures vs the forward loss of the same batch, each in a subprocess
(RSS is per process), compile time reported apart, and the call's own buffers by XLA's
memory analysis (temporaries, arguments, outputs: what the run needs once compiled).
"""

import argparse
import dataclasses
import json
import os
import pathlib
import resource
import subprocess
import sys
import time

import vaufic_jax  # noqa: F401  (sets the XLA CPU flag before jax loads)

# isort: split
import jax
import jax.numpy as jnp
import numpy as np

from vaufic_jax import cli, controller, outputs, plots, report, tuning
from vaufic_jax.contact import CONTACT_MODELS
from vaufic_jax.vision.modes import IN_LOOP_MODES


def _setup(n: int, duration_s: float, cfg: tuning.TunerConfig, checkpoint: bool = True):
    """n training scenes, their keys and kinds, Table I and the training loss of `cfg`."""
    scenes, keys, kinds = tuning.scenes_from_seed(cfg.train_seed, n, stratify=cfg.stratify)
    base = controller.make_params()
    c = dataclasses.replace(cfg, duration_s=duration_s, checkpoint=checkpoint)
    loss = tuning.training_loss(c, base)
    scenes = tuning.with_reference(c, scenes, keys, base)
    return scenes, keys, kinds, base, loss


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def _rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # KiB on Linux


COST_MODES = ("forward", "grad", "jacfwd")  # the loss; its reverse- / forward-mode gradient


def child(
    mode: str, n: int, duration_s: float, checkpoint: bool, contact: str, env_batch: int,
    names: tuple[str, ...] | None = None,
) -> dict:  # fmt: skip
    """One measurement in this process: compile, then one call. names: the tuned parameters
    (None: the tuner's default)."""
    cfg = tuning.TunerConfig(contact=contact)
    cfg = cfg if names is None else dataclasses.replace(cfg, names=names).validate()
    scenes, keys, _, base, loss = _setup(n, duration_s, cfg, checkpoint)
    theta = tuning.from_params(base, cfg.names)
    rss0 = _rss_gb()
    if mode == "forward":
        f = tuning.make_value(loss, env_batch)
    else:
        autodiff = "forward" if mode == "jacfwd" else "reverse"
        est = tuning.EstimatorConfig(autodiff=autodiff)
        f = tuning.make_value_and_grad(loss, env_batch=env_batch, estimator=est)
    t0 = time.perf_counter()
    lowered = f.lower(theta, scenes, keys)  # trace and lower: the HLO module
    rss_lower = _rss_gb()
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    rss_compile = _rss_gb()
    out, run_s = _timed(compiled, theta, scenes, keys)
    ma = compiled.memory_analysis()  # XLA's buffers of the call (the run's own memory)
    buffers = None if ma is None else (
        ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes
    ) / 1e9  # fmt: skip
    return {
        "mode": mode, "n_params": tuning.flatten_theta(theta)[0].size,
        "n_envs": n, "duration_s": duration_s, "checkpoint": checkpoint,
        "contact": contact, "env_batch": env_batch,
        "compile_s": compile_s, "run_s": run_s, "env_steps_per_s": n * duration_s * 1e3 / run_s,
        "rss_before_compile_gb": rss0, "rss_peak_after_lowering_gb": rss_lower,
        "rss_peak_after_compile_gb": rss_compile,
        "rss_peak_gb": _rss_gb(), "xla_buffers_gb": buffers,
        "loss": float(out[0]), "ok": np.asarray(out[-1]["ok"]).tolist(),
    }  # fmt: skip


def measure_cost(
    n: int, duration_s: float, extra: list[str], contact: str, env_batch: int,
    names: tuple[str, ...] | None = None,
) -> dict:  # fmt: skip
    """Forward and gradient of n curvatures x duration_s, each in its own process, env_batch
    environments vmapped together in both; `extra` adds "mode:duration:checkpoint[:batch]"
    (mode one of COST_MODES); names: the tuned parameters (None: the tuner's)."""
    runs = {}
    modes = [("forward", duration_s, True, env_batch), ("grad", duration_s, True, env_batch)]
    for spec in extra:  # e.g. "grad:2:0" = gradient, 2 s, no checkpoint; "grad:2:1:8"
        m, d, c, *b = spec.split(":")
        modes.append((m, float(d), c == "1", int(b[0]) if b else env_batch))
    for mode, d, ck, b in modes:
        cmd = [sys.executable, __file__, "--child", mode, "--cost-n", str(n)]
        cmd += ["--cost-duration", str(d), "--cost-checkpoint", str(int(ck))]
        cmd += ["--contact", contact, "--env-batch", str(b)]
        cmd += ["--cost-names", ",".join(names)] if names else []
        print("measuring", mode, f"{n} envs x {d} s, checkpoint={ck}, env_batch={b}", flush=True)
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
        line = [ln for ln in res.stdout.splitlines() if ln.startswith("{")]
        name = f"{mode}_{d:g}s_ckpt{int(ck)}_batch{b}"
        if res.returncode or not line:
            runs[name] = {"error": res.stderr[-2000:]}
            continue
        runs[name] = r = json.loads(line[-1])
        print(json.dumps(r), flush=True)
    fwd = runs.get(f"forward_{duration_s:g}s_ckpt1_batch{env_batch}", {})
    grd = runs.get(f"grad_{duration_s:g}s_ckpt1_batch{env_batch}", {})
    out = {"runs": runs, "machine": report.machine()}
    if "run_s" in fwd and "run_s" in grd:
        out["grad_over_forward_time"] = grd["run_s"] / fwd["run_s"]
        out["grad_rss_peak_gb"] = grd["rss_peak_gb"]
        out["grad_xla_buffers_gb"] = grd.get("xla_buffers_gb")
        out["goal"] = {"time_ratio_at_most": 4.0, "rss_gb_at_most": 1.0}
        out["meets_goal"] = bool(out["grad_over_forward_time"] <= 4 and grd["rss_peak_gb"] <= 1)
    jac = runs.get(f"jacfwd_{duration_s:g}s_ckpt1_batch{env_batch}", {})
    if "run_s" in fwd and "run_s" in jac:
        out["jacfwd_over_forward_time"] = jac["run_s"] / fwd["run_s"]
        out["jacfwd_rss_peak_gb"] = jac["rss_peak_gb"]
    return out


def _curve(history: list[dict], rollouts_per_entry: float) -> dict:
    """Loss, best-so-far, cumulative rollouts and wall-clock of one run's history; the best
    so far counts only adam's accepted points (a rejected one may fail a curvature, whose
    loss then leaves it out)."""
    loss = [h["loss"] for h in history]
    valid = [h["loss"] if h.get("accepted", True) else np.inf for h in history]
    return {
        "loss": loss,
        "best": np.fmin.accumulate(np.asarray(valid, float)).tolist(),
        "rollouts": [(k + 1) * rollouts_per_entry for k in range(len(loss))],
        "wall_s": np.cumsum([h["wall_s"] for h in history]).tolist(),
    }


def _reach(curve: dict, target: float) -> float | None:
    """Rollouts after which the run's best-so-far is at or below target (None: never)."""
    hit = [x for x, b in zip(curve["rollouts"], curve["best"], strict=True) if b <= target]
    return hit[0] if hit else None


def _adam_runs(a, cfg, name, loss, data, theta0, key0, t_fwd, seeds) -> tuple[list, dict]:
    """adam with estimator `name` on the benchmark's batch: its runs (`seeds` of them; a
    deterministic estimator runs once) and its cost (compile, gradient time, ratio to the
    forward)."""
    scenes, keys = data
    est = tuning.EstimatorConfig(
        name=name, samples=a.samples, sigma=a.sigma, autodiff=a.autodiff
    ).validate()
    truncate = (a.truncate or None) if name == "truncated" else None
    c = dataclasses.replace(cfg, estimator=est, truncate_s=truncate).validate()
    if c.backprop_window_s != cfg.backprop_window_s:  # the truncated loop is another graph
        loss = tuning.training_loss(c, controller.make_params())
    t0 = time.perf_counter()
    vg = (
        tuning.make_value_and_grad(loss, c.clip_factor, c.aggregate, est, c.env_batch)
        .lower(theta0, scenes, keys, key0)
        .compile()
    )
    compile_s = time.perf_counter() - t0
    t_grad = _timed(vg, theta0, scenes, keys, key0)[1]
    ratio = t_grad / t_fwd
    per_step = ratio * a.n_train
    steps = max(1, int(a.budget // per_step))
    print(f"adam/{name}: gradient {t_grad:.1f} s (ratio {ratio:.2f}), {steps} steps", flush=True)
    runs = []
    for seed in range(seeds):
        if seed and name not in tuning.gradients.SAMPLED:
            break
        cs = dataclasses.replace(c, steps=steps, seed=seed)
        res = tuning.tune(cs, a.out / f"adam_{name}_seed{seed}", resume=a.resume,
                          value_and_grad=vg, data=data)  # fmt: skip
        runs.append({"seed": seed, **_curve(res.history, per_step),
                     "n_rejected": sum(not h["accepted"] for h in res.history),
                     "params": tuning.params_json(res.best_params, cfg.names)})  # fmt: skip
    cost = {"compile_s": compile_s, "value_and_grad_s": t_grad, "grad_over_forward_time": ratio,
            "rollouts_per_gradient_step": per_step, "steps": steps}  # fmt: skip
    return runs, cost


def tuner_vs_cmaes(a: argparse.Namespace) -> dict:
    """adam (gradients, `--estimator` and each of `--also-estimators`) and CMA-ES on the
    same training objective, curvatures, horizon and rollout budget, `--seeds` seeds each
    (a deterministic gradient estimator runs once)."""
    cfg = tuning.TunerConfig(
        n_train=a.n_train, duration_s=a.duration, vision=a.vision, contact=a.contact,
        env_batch=a.env_batch,
    ).validate()  # fmt: skip
    scenes, keys, kinds = tuning.scenes_from_seed(cfg.train_seed, a.n_train, stratify=cfg.stratify)
    base = controller.make_params()
    loss = tuning.training_loss(cfg, base)
    scenes = tuning.with_reference(cfg, scenes, keys, base)
    theta0 = tuning.from_params(base, cfg.names)
    key0 = jax.random.PRNGKey(0)
    n_dims = tuning.flatten_theta(theta0)[0].size
    pop_size = cfg.population_size(n_dims) if not a.population else a.population
    t0 = time.perf_counter()
    value = tuning.make_value(loss, cfg.env_batch).lower(theta0, scenes, keys).compile()
    t1 = time.perf_counter()
    thetas = jax.tree.map(lambda v: jax.numpy.stack([v] * pop_size), theta0)
    pop = tuning.make_population_value(loss).lower(thetas, scenes, keys).compile()
    t2 = time.perf_counter()
    t_fwd = min(_timed(value, theta0, scenes, keys)[1] for _ in range(2))
    t_pop = _timed(pop, thetas, scenes, keys)[1]
    print(f"forward {t_fwd:.1f} s ({a.n_train} envs), CMA-ES generation {t_pop:.1f} s "
          f"({pop_size} x {a.n_train}, vmap)", flush=True)  # fmt: skip
    gens = max(1, int(a.budget // (pop_size * a.n_train)))
    data = (scenes, keys)
    runs, costs = {}, {}
    names = [a.estimator] + [e for e in a.also_estimators.split(",") if e and e != a.estimator]
    for name in names:
        key = "adam" if name == a.estimator else f"adam_{name}"
        seeds = a.seeds if name == a.estimator else 1  # the others: one run each (seed 0)
        runs[key], costs[key] = _adam_runs(a, cfg, name, loss, data, theta0, key0, t_fwd, seeds)
    runs["cmaes"] = []
    for seed in range(a.seeds):
        c = dataclasses.replace(cfg, method="cmaes", steps=gens, seed=seed, population=pop_size)
        res = tuning.tune(c, a.out / f"cmaes_seed{seed}", resume=a.resume,
                          population_value=pop, data=data)  # fmt: skip
        runs["cmaes"].append({"seed": seed, **_curve(res.history, pop_size * a.n_train),
                              "params": tuning.params_json(res.best_params, cfg.names)})  # fmt: skip
    cma_final = float(np.mean([r["best"][-1] for r in runs["cmaes"]]))
    reach = {m: [_reach(r, cma_final) for r in rs] for m, rs in runs.items()}
    adam_reach = [x for x in reach["adam"] if x is not None]
    cma_reach = [x for x in reach["cmaes"] if x is not None]
    out = {
        "config": dataclasses.replace(cfg, estimator=tuning.EstimatorConfig(name=a.estimator))
        .to_json(),
        "estimators": names, "kinds": list(kinds), "machine": report.machine(),
        "budget_rollouts": a.budget, "adam_steps": costs["adam"]["steps"],
        "cmaes_generations": gens, "cmaes_population": pop_size,
        "compile_s": {"forward": t1 - t0, "population": t2 - t1,
                      **{k: v["compile_s"] for k, v in costs.items()}},
        "time_s": {"forward": t_fwd, "population": t_pop,
                   **{k: v["value_and_grad_s"] for k, v in costs.items()}},
        "adam_cost": costs,
        "rollouts_per_gradient_step": costs["adam"]["rollouts_per_gradient_step"],
        "grad_over_forward_time": costs["adam"]["grad_over_forward_time"],
        "table1_loss": float(value(theta0, scenes, keys)[0]),
        "runs": runs,
        "cmaes_final_best_mean": cma_final,
        "rollouts_to_reach_cmaes_final": reach,
        "adam_over_cmaes_rollouts": (np.mean(adam_reach) / np.mean(cma_reach))
        if adam_reach and cma_reach else None,
        "goal": "adam reaches the CMA-ES final loss with at most 1/5 of its rollouts",
    }  # fmt: skip
    plots.plot_tuner_comparison(out, a.out / "tuner_vs_cmaes.png")
    return out


def _cos(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    return float(a @ b / (na * nb)) if na > 0 and nb > 0 else float("nan")


def _term_jacobian(loss, theta0, scenes, keys) -> np.ndarray:
    """(n_env, n_terms, d) forward-mode Jacobian of every loss term (LossConfig.TERMS) per
    environment (d tangents, one environment at a time): which term the gradient comes from."""

    def terms(th, scene, key):
        by_name = loss(th, scene, key)[1][0]  # one rollout
        return jnp.stack([by_name[t] for t in tuning.LossConfig.TERMS])

    jac = jax.jit(lambda th, s, k: jax.lax.map(lambda sk: jax.jacfwd(terms)(th, *sk), (s, k)))
    J = jax.block_until_ready(jac(theta0, scenes, keys))
    n = keys.shape[0]
    blocks = [
        np.asarray(J[k], float).reshape(n, len(tuning.LossConfig.TERMS), -1) for k in sorted(theta0)
    ]  # fmt: skip  (flatten_theta's order)
    return np.concatenate(blocks, axis=2)


def _flat_names(theta) -> list[str]:
    """Labels of `flatten_theta`'s entries, e.g. "K_max_ee[2]"."""
    out = []
    for n in sorted(theta):
        k = int(np.size(theta[n]))
        out += [n] if np.ndim(theta[n]) == 0 else [f"{n}[{i}]" for i in range(k)]
    return out


def gradient_quality(a: argparse.Namespace) -> dict:
    """Each estimator's gradients at Table I against the loss's central-difference slopes,
    per environment (its own slope) and for the batch, at every --fd-step."""
    cfg = tuning.TunerConfig(
        n_train=a.n_train, duration_s=a.duration, vision=a.vision, contact=a.contact
    ).validate()
    scenes, keys, kinds, base, loss = _setup(a.n_train, a.duration, cfg)
    if jax.config.jax_enable_x64:  # the surfaces' parameters are float32 (_dtypes.py)
        scenes = jax.tree.map(lambda v: v.astype(float) if v.dtype.kind == "f" else v, scenes)
    fdt = jnp.zeros(()).dtype  # float32, or float64 under JAX_ENABLE_X64=1
    theta0 = {k: v.astype(fdt) for k, v in tuning.from_params(base, cfg.names).items()}
    flat0, unflatten32 = tuning.flatten_theta(theta0)
    unflatten = lambda x: jax.tree.map(lambda v: v.astype(fdt), unflatten32(x))  # noqa: E731
    value = tuning.make_value(loss).lower(theta0, scenes, keys).compile()
    t_fwd = min(_timed(value, theta0, scenes, keys)[1] for _ in range(2))
    terms = tuning.LossConfig.TERMS

    def f(x):  # (batch loss, env losses (n,), env terms (n, n_terms))
        mean, info = value(unflatten(x), scenes, keys)
        T = np.stack([np.asarray(info["terms"][t], float) for t in terms], axis=1)
        return float(mean), np.asarray(info["loss"], float), T

    _, env0, T0 = f(flat0)
    steps = [float(h) for h in a.fd_step.split(",")]
    fd = {}
    for h in steps:  # central differences: batch, per environment, per term
        S, SE, ST = [], [], []
        for i in range(flat0.size):
            e = np.zeros_like(flat0)
            e[i] = h
            (bp, ep, tp), (bm, em, tm) = f(flat0 + e), f(flat0 - e)
            S.append((bp - bm) / (2 * h))
            SE.append((ep - em) / (2 * h))
            ST.append((tp - tm) / (2 * h))
        fd[h] = (np.asarray(S), np.stack(SE, axis=1), np.stack(ST, axis=2))
        print(f"slope h={h:g}: {np.round(fd[h][0], 4).tolist()}", flush=True)
    rng = np.random.default_rng(a.seed)  # rounding noise: loss at theta0 + ~1e-6 offsets
    noise_d = 1e-6 * rng.standard_normal((a.noise_samples, flat0.size))
    noise_env = np.stack([f(flat0 + d)[1] for d in noise_d]) if a.noise_samples else None
    out = {"command": "python tuning/benchmark_tuner.py " + " ".join(sys.argv[1:]),
           "config": cfg.to_json(), "kinds": list(kinds), "machine": report.machine(),
           "x64": bool(jax.config.jax_enable_x64),
           "load_average_before": list(os.getloadavg()), "fd_steps_log": steps,
           "flat_names": _flat_names(theta0), "terms": list(terms), "env_loss": env0.tolist(),
           "env_terms": T0.tolist(), "forward_s": t_fwd,
           "slope": {f"{h:g}": fd[h][0].tolist() for h in steps},
           "env_slope": {f"{h:g}": fd[h][1].tolist() for h in steps},
           "estimators": {}}  # fmt: skip
    key = jax.random.PRNGKey(a.seed)
    for name in a.gradient_quality.split(","):
        est = tuning.EstimatorConfig(
            name=name, samples=a.samples, sigma=a.sigma, autodiff=a.autodiff
        ).validate()
        window = (a.truncate or None) if name == "truncated" else None
        c = dataclasses.replace(cfg, estimator=est, truncate_s=window)
        per_env = tuning.make_env_value_and_grad(tuning.training_loss(c, base), est)
        t0 = time.perf_counter()
        per_env = per_env.lower(theta0, scenes, keys, key).compile()
        compile_s = time.perf_counter() - t0
        (vals, _, g, norms, ok, info), run_s = _timed(per_env, theta0, scenes, keys, key)
        G = np.stack([tuning.flatten_theta(jax.tree.map(lambda x: x[i], g))[0]  # noqa: B023
                      for i in range(len(kinds))])  # fmt: skip
        res = {"window_s": c.backprop_window_s, "samples": est.samples, "sigma": est.sigma,
               "compile_s": compile_s, "run_s": run_s, "over_forward_time": run_s / t_fwd,
               "env_loss": np.asarray(vals).tolist(), "env_ok": np.asarray(ok).tolist(),
               "env_grad_norm": np.asarray(norms).tolist(), "env_grad": G.tolist(),
               "env_cos": {}, "env_cos_batch_slope": {}, "cos": {}, "sign_agreement": {},
               "info": {k: np.asarray(v).tolist() for k, v in info.items()}}  # fmt: skip
        batch = {agg: tuning.flatten_theta(tuning.combine(g, norms, ok, agg, cfg.clip_factor)[0])[0]
                 for agg in tuning.AGGREGATES}  # fmt: skip
        for h in steps:
            S, SE, _ = fd[h]
            k = f"{h:g}"
            res["env_cos"][k] = [_cos(gi, si) for gi, si in zip(G, SE, strict=True)]
            res["env_cos_batch_slope"][k] = [_cos(gi, S) for gi in G]
            res["cos"][k] = {agg: _cos(bg, S) for agg, bg in batch.items()}
            res["sign_agreement"][k] = {agg: float(np.mean(np.sign(bg) == np.sign(S)))
                                        for agg, bg in batch.items()}  # fmt: skip
        if noise_env is not None and name == "first_order":  # residual of the linear model
            resid = noise_env - env0[None] - noise_d @ G.T
            res["env_noise_rms"] = np.sqrt(np.mean(resid**2, axis=0)).tolist()
        out["estimators"][name] = res
        print(f"{name}: " + json.dumps({k: res[k] for k in ("env_grad_norm", "env_cos", "cos")}),
              flush=True)  # fmt: skip
    if a.per_term:
        t0 = time.perf_counter()
        J = _term_jacobian(loss, theta0, scenes, keys)
        w = np.array([getattr(cfg.loss, t) for t in terms])
        out["per_term"] = {
            "time_s": time.perf_counter() - t0, "weights": w.tolist(), "jacobian": J.tolist(),
            "slope": {f"{h:g}": fd[h][2].tolist() for h in steps},
            "env_term_cos": {f"{h:g}": [[_cos(J[e, t], fd[h][2][e, t]) for t in range(len(terms))]
                                        for e in range(len(kinds))] for h in steps},
        }  # fmt: skip
    out["load_average_after"] = list(os.getloadavg())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=pathlib.Path)
    d = tuning.TunerConfig()
    ap.add_argument("--n-train", type=int, default=d.n_train)
    ap.add_argument("--duration", type=float, default=d.duration_s, help="s per training rollout")
    ap.add_argument(
        "--budget",
        type=float,
        default=600.0,
        help="rollouts per run (1 gradient step = n_train x the measured ratio)",
    )
    ap.add_argument("--seeds", type=int, default=3, help="runs per method")
    ap.add_argument(
        "--resume",
        action="store_true",
        help="continue each run from DIR/<run>/checkpoint (a finished one is reused)",
    )
    ap.add_argument("--estimator", default="first_order", choices=tuning.ESTIMATORS,
                    help="adam's gradient estimator in the comparison")  # fmt: skip
    ap.add_argument("--also-estimators", default="",
                    help="more adam runs, e.g. truncated,randomized_smoothing,alpha_order: "
                    "loss per rollout of each estimator on the same budget (one seed each)")  # fmt: skip
    ap.add_argument("--vision", default=d.vision, choices=IN_LOOP_MODES)
    ap.add_argument("--contact", default=d.contact, choices=sorted(CONTACT_MODELS),
                    help="training rollouts' contact model")  # fmt: skip
    ap.add_argument("--population", type=int, default=0, help="CMA-ES (0: 4 + 3 ln n)")
    ap.add_argument("--truncate", type=float, default=d.truncate_s,
                    help="truncated backprop window, s (0: full horizon)")  # fmt: skip
    ap.add_argument("--measure-cost", action="store_true")
    ap.add_argument("--cost-only", action="store_true", help="skip the tuner comparison")
    ap.add_argument("--cost-n", type=int, default=8)
    ap.add_argument("--cost-duration", type=float, default=20.0)
    ap.add_argument("--cost-checkpoint", type=int, default=1)
    ap.add_argument("--cost-extra", nargs="*", default=[],
                    help='mode:duration:checkpoint[:env_batch], mode forward|grad|jacfwd, e.g. '
                    '"grad:2:0" "jacfwd:3:1:4"')  # fmt: skip
    ap.add_argument("--env-batch", type=int, default=1,
                    help="environments vmapped together in the forward and gradient passes")  # fmt: skip
    ap.add_argument(
        "--gradient-quality",
        default="",
        help="estimators, e.g. first_order,truncated,randomized_smoothing,alpha_order",
    )
    ap.add_argument("--samples", type=int, default=4, help="K of the sampled estimators")
    ap.add_argument("--autodiff", default="auto", choices=tuning.gradients.AUTODIFF,
                    help="how adam's and --gradient-quality's first-order gradients are taken")  # fmt: skip
    ap.add_argument("--sigma", type=float, default=0.05, help="their log-space std")
    ap.add_argument("--seed", type=int, default=0, help="the sampled estimators' noise")
    ap.add_argument("--fd-step", default="0.1",
                    help="log-space steps of the central differences, e.g. 0.1,0.01")  # fmt: skip
    ap.add_argument("--noise-samples", type=int, default=0,
                    help="loss evaluations at ~1e-6 offsets: float rounding noise of the loss")  # fmt: skip
    ap.add_argument("--per-term", action="store_true",
                    help="forward-mode Jacobian of every loss term and per-term slopes")  # fmt: skip
    ap.add_argument("--cost-names", type=lambda s: tuple(s.split(",")), default=None,
                    help='the tuned parameters of the cost runs, e.g. "C_m,alpha,xi,gamma" '
                    "(default: the tuner's)")  # fmt: skip
    ap.add_argument("--child", choices=COST_MODES, help=argparse.SUPPRESS)
    cli.add_output_flags(ap)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(a.child, a.cost_n, a.cost_duration, bool(a.cost_checkpoint),
                               a.contact, a.env_batch, a.cost_names)))  # fmt: skip
        return
    if a.out is None:
        ap.error("--out is required")
    with cli.output_folder(a, __file__) as out_dir:
        if out_dir.state == "done":
            print(cli.done_message(out_dir))
            return
        a.resume = a.resume or out_dir.state == "resume"  # the same command continues
        for name in _run_folders(a):  # --force clears a stopped call's runs too
            out_dir.file(name)
        _studies(a, out_dir)
        out_dir.complete()


def _run_folders(a: argparse.Namespace) -> list[str]:
    """The tuning runs' folders in DIR (adam per estimator and seed, CMA-ES per seed)."""
    names = [a.estimator, *(n for n in a.also_estimators.split(",") if n)]
    adam = [f"adam_{n}_seed{s}" for n in names for s in range(a.seeds)]
    return [*adam, *(f"cmaes_seed{s}" for s in range(a.seeds)), "tuner_vs_cmaes.png"]


def _studies(a: argparse.Namespace, out_dir: outputs.OutDir) -> None:
    if not a.cost_only:
        out = tuner_vs_cmaes(a)
        out_dir.write_json("tuner_vs_cmaes.json", out)
        best = {m: min(min(r["best"]) for r in rs) for m, rs in out["runs"].items()}
        print(f"Table I {out['table1_loss']:.4g}, adam best {best['adam']:.4g}, CMA-ES best "
              f"{best['cmaes']:.4g}; rollouts to reach CMA-ES's final "
              f"{out['cmaes_final_best_mean']:.4g}: {out['rollouts_to_reach_cmaes_final']}")  # fmt: skip
    if a.gradient_quality:
        out_dir.write_json("gradient_quality.json", gradient_quality(a))
    if a.measure_cost or (a.cost_only and not a.gradient_quality):
        cost = measure_cost(
            a.cost_n, a.cost_duration, a.cost_extra, a.contact, a.env_batch, a.cost_names
        )
        out_dir.write_json("cost.json", cost)
        print(json.dumps({k: v for k, v in cost.items() if k != "runs"}, indent=1))


if __name__ == "__main__":
    cli.run(main)
