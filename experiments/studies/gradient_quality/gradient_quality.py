"""Gradient quality: each gradient estimator's gradients at Table I against the training
loss's central differences, per curvature and for the batch.

    python experiments/studies/gradient_quality/gradient_quality.py --out DIR \
        --estimators first_order --fd-step 0.1,0.03,0.01,0.003 --noise-samples 4 --per-term

On the training batch at Table I, each estimator of --estimators (`truncated` cuts the
backward pass every --truncate s, default 3; the sampled estimators use --samples K and
--sigma) against the loss's central differences of +-h per parameter in log space, for every
h of --fd-step (e.g. 0.1,0.01: one compile, 20 forward rollouts of the batch per h): each
curvature's gradient against its own slope (env_cos; env_cos_batch_slope against the
batch's, as the first measurements reported), and each aggregate's batch gradient against
the batch slope (cos; "mean" is the gradient of the batch loss, "direction" a vote that even
an exact gradient does not align with it). A large h measures the loss's change at that
scale (a secant), a small one its local slope, until float rounding dominates:
--noise-samples K evaluates the loss at K offsets of ~1e-6 and reports the rms residual from
the first-order gradient's linear prediction (env_noise_rms), the noise a difference of step
h carries as ~noise / h. --per-term adds the forward-mode Jacobian of every loss term and
the terms' slopes (which term a disagreement comes from). JAX_ENABLE_X64=1 runs it all in
float64. Each estimator's time against the forward loss. Writes DIR/gradient_quality.json.
The study: README.md beside this script; docs/gradients.md has the measurements.
"""

import argparse
import dataclasses
import json
import os
import pathlib
import time

import vaufic_jax  # noqa: F401  (sets the XLA CPU flag before jax loads)

# isort: split
import jax
import jax.numpy as jnp
import numpy as np

from vaufic_jax import cli, controller, report, tuning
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
    out = {"config": cfg.to_json(), "kinds": list(kinds), "machine": report.machine(),
           "x64": bool(jax.config.jax_enable_x64),
           "load_average_before": list(os.getloadavg()), "fd_steps_log": steps,
           "flat_names": _flat_names(theta0), "terms": list(terms), "env_loss": env0.tolist(),
           "env_terms": T0.tolist(), "forward_s": t_fwd,
           "slope": {f"{h:g}": fd[h][0].tolist() for h in steps},
           "env_slope": {f"{h:g}": fd[h][1].tolist() for h in steps},
           "estimators": {}}  # fmt: skip
    key = jax.random.PRNGKey(a.seed)
    for name in a.estimators.split(","):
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
    ap.add_argument("--out", type=pathlib.Path, required=True)
    d = tuning.TunerConfig()
    ap.add_argument("--n-train", type=int, default=d.n_train)
    ap.add_argument("--duration", type=float, default=d.duration_s, help="s per training rollout")
    ap.add_argument("--vision", default=d.vision, choices=IN_LOOP_MODES)
    ap.add_argument("--contact", default=d.contact, choices=sorted(CONTACT_MODELS),
                    help="training rollouts' contact model")  # fmt: skip
    ap.add_argument(
        "--estimators",
        default="first_order",
        help="gradient estimators, e.g. first_order,truncated,randomized_smoothing,alpha_order",
    )
    ap.add_argument("--truncate", type=float, default=d.truncate_s,
                    help="truncated backprop window, s (0: full horizon)")  # fmt: skip
    ap.add_argument("--samples", type=int, default=4, help="K of the sampled estimators")
    ap.add_argument("--autodiff", default="auto", choices=tuning.gradients.AUTODIFF,
                    help="how the first-order gradients are taken")  # fmt: skip
    ap.add_argument("--sigma", type=float, default=0.05, help="their log-space std")
    ap.add_argument("--seed", type=int, default=0, help="the sampled estimators' noise")
    ap.add_argument("--fd-step", default="0.1",
                    help="log-space steps of the central differences, e.g. 0.1,0.01")  # fmt: skip
    ap.add_argument("--noise-samples", type=int, default=0,
                    help="loss evaluations at ~1e-6 offsets: float rounding noise of the loss")  # fmt: skip
    ap.add_argument("--per-term", action="store_true",
                    help="forward-mode Jacobian of every loss term and per-term slopes")  # fmt: skip
    cli.add_output_flags(ap)
    a = ap.parse_args()
    cli.write_results(
        a, __file__, lambda out: out.write_json("gradient_quality.json", gradient_quality(a))
    )


if __name__ == "__main__":
    cli.run(main)
