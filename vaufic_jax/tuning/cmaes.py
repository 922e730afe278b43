"""The gradient-free tuner: CMA-ES (evosax) in the same log-space box, the whole population
through one vmapped call of the loop per generation.

    ask (jit)  ->  P candidates theta_i  ->  loss of every (candidate, curvature) pair in one
    vmap of the training loop  ->  fitness_i  ->  tell (jit)

Same objective as the gradient tuner (`adam.training_loss`: smooth law, 1 solver
iteration, the same training curvatures and noise keys), or what only a gradient-free tuner
can train on: the evaluation's loop (`TunerConfig.train_exact`) and an ensemble of contact
models (`TunerConfig.contact` a tuple: every curvature under each, one call of the loop).
CMA-ES samples in the unbounded log space; a candidate is scored at its projection onto the box (`params.to_params`, as
every theta is) plus `bound_penalty` |theta - project(theta)|^2, the penalty keeping the
search distribution near the box where the projected loss is flat. A candidate for which
any curvature fails (NaN / blow-up) gets fitness NaN, which evosax ranks last (a failure
must not lower a candidate's mean by dropping its worst curvature). Randomness: one key
per generation, `fold_in(PRNGKey(cfg.seed), generation)`, so a resumed run reproduces
the uninterrupted one exactly.

The strategy (`STRATEGIES`, `tune_cmaes(strategy=...)`): "cmaes" (full covariance, every
tuning run's) or "sep_cmaes", the separable CMA-ES of Ros & Hansen (2008, PPSN X, "A
Simple Modification in CMA-ES Achieving Linear Time and Space Complexity"): a diagonal
covariance for dimensions past ~100 (a gain schedule's 123), learned (n + 2) / 3 times
faster than the full one (their c_cov^sep; `sep_rate`). evosax 0.3.2's Sep_CMA_ES keeps
the full CMA-ES's c_1 and c_mu; the paper's rates are set here (a choice: at n = 123 the
full rates leave the diagonal nearly where it starts for hundreds of generations). Both
take the same default population, 4 + floor(3 ln n) (Ros & Hansen keep CMA-ES's), and the
same sigma0.
"""

from __future__ import annotations

import pathlib
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vaufic_jax import devices, rollout
from vaufic_jax.devices import split_rows
from vaufic_jax.tuning.adam import best_entry, training_data, training_loss
from vaufic_jax.tuning.checkpoint import resume_from, save_checkpoint
from vaufic_jax.tuning.config import TunerConfig, TuneResult
from vaufic_jax.tuning.params import (
    Theta,
    TuningError,
    params_from_values,
    params_json,
    project,
    to_params,
)

# name -> evosax class (`make_strategy`): the full-covariance CMA-ES and the separable one.
STRATEGIES = {"cmaes": "CMA_ES", "sep_cmaes": "Sep_CMA_ES"}


def make_population_value(loss_fn: Callable) -> Callable:
    """Jitted f(thetas (P, ...), scenes (n, ...), keys (n, 2)) -> (loss (P,), info): each
    candidate's mean loss over the n environments, all P x n rollouts in one vmapped call
    of `loss_fn` (one environment's loss, `loss.make_loss_fn`). loss is NaN for a candidate
    where any environment failed or is not finite. info: {"loss": (P, n), "terms": {name:
    (P, n)}, "ok": (P, n) bool}."""

    def per_candidate(theta, scenes, keys):
        return jax.vmap(lambda s, k: loss_fn(theta, s, k))(scenes, keys)

    def candidates(thetas, scenes, keys):  # one device's candidates
        return jax.vmap(per_candidate, in_axes=(0, None, None))(thetas, scenes, keys)

    @jax.jit
    def f(thetas, scenes, keys):
        # the candidates over every device (`devices.split_rows`; one device: as before)
        vals, (terms, failed) = split_rows(candidates, batched=(0,))(thetas, scenes, keys)
        ok = ~failed & jnp.isfinite(vals)
        loss = jnp.where(jnp.all(ok, axis=1), jnp.mean(vals, axis=1), jnp.nan)
        return loss, {"loss": vals, "terms": terms, "ok": ok}

    return f


def bound_violation(thetas: Theta) -> jax.Array:
    """|theta - project(theta)|^2 per candidate (leading axis P)."""
    proj = jax.vmap(project)(thetas)
    sq = jax.tree.map(
        lambda a, b: jnp.sum((a - b).reshape(a.shape[0], -1) ** 2, axis=1), thetas, proj
    )
    return sum(jax.tree.leaves(sq))


def make_strategy(cfg: TunerConfig, theta0: Theta, strategy: str = "cmaes") -> tuple[Any, Any]:
    """(the evosax strategy `STRATEGIES[strategy]`, its params with std_init = cfg.sigma0)
    for theta0's structure. Raises TuningError for an unknown strategy.

    evosax (and the flax it brings) is imported here, when CMA-ES runs: the rest of the
    package, e.g. batched evaluation of tuned gains on a GPU machine, does without it."""
    if strategy not in STRATEGIES:
        raise TuningError(f"strategy must be one of {sorted(STRATEGIES)}, got {strategy!r}")
    from evosax import algorithms

    n_dims = sum(int(np.size(v)) for v in theta0.values())
    cls = getattr(algorithms, STRATEGIES[strategy])
    es = cls(population_size=cfg.population_size(n_dims), solution=theta0)
    params = es.default_params.replace(std_init=jnp.asarray(cfg.sigma0, jnp.float32))
    if strategy == "sep_cmaes":
        c_1 = params.c_1 * sep_rate(n_dims)
        params = params.replace(c_1=c_1, c_mu=jnp.minimum(1 - c_1, params.c_mu * sep_rate(n_dims)))
    return es, params


def sep_rate(n_dims: int) -> float:
    """Sep-CMA-ES's covariance learning rates over the full CMA-ES's, (n + 2) / 3 (Ros &
    Hansen 2008, c_cov^sep)."""
    return (n_dims + 2) / 3


def tune_cmaes(
    cfg: TunerConfig,
    out_dir: pathlib.Path,
    *,
    resume: bool = False,
    progress: bool = True,
    population_value: Callable | None = None,
    data: tuple[rollout.Scene, jax.Array] | None = None,
    strategy: str = "cmaes",
) -> TuneResult:
    """CMA-ES (`strategy`: `STRATEGIES`, module doc) on the mean training loss; `cfg.steps`
    generations of `cfg.population_size(n)` candidates, checkpointed to out_dir/checkpoint
    after each (a checkpoint of another strategy is refused).

    population_value / data: a `make_population_value` function (jitted or compiled) and
    its (scenes, keys) to reuse (tests, benchmarks; as `adam.training_data` gives them);
    built from cfg when None. A compiled one must be lowered from candidates placed by
    `devices.replicate` (as this function lowers a jitted one).
    """
    cfg.validate()
    ckpt = pathlib.Path(out_dir) / "checkpoint"
    base = cfg.base_params()
    scenes, keys = data if data is not None else training_data(cfg, base)
    if population_value is None:
        population_value = make_population_value(training_loss(cfg, base))
    theta0 = cfg.start_theta()
    es, es_params = make_strategy(cfg, theta0, strategy)
    key = jax.random.PRNGKey(cfg.seed)
    state = es.init(key, theta0, es_params)
    gen0, history = 0, []
    if (found := resume_from(ckpt, cfg, state, resume)) is not None:
        gen0, _, state, history = found
        if history and (was := history[-1].get("strategy", "cmaes")) != strategy:
            raise TuningError(f"{ckpt} is a {was} run's checkpoint, not {strategy}'s")

    @jax.jit
    def ask(state, gen):
        k_ask, _ = jax.random.split(jax.random.fold_in(key, gen))
        pop, state = es.ask(k_ask, state, es_params)
        return pop, jax.vmap(project)(pop), bound_violation(pop), state

    @jax.jit
    def tell(state, gen, pop, fitness):
        _, k_tell = jax.random.split(jax.random.fold_in(key, gen))
        state, _ = es.tell(k_tell, pop, fitness, state, es_params)
        return state

    t0 = time.perf_counter()
    compiled = population_value
    if hasattr(population_value, "lower") and gen0 < cfg.steps:
        # Lowered with the candidates replicated over the devices, as ask returns them
        # once tell has taken the first sharded fitness (lowered from ask's first,
        # uncommitted candidates, the program took them split by rows and refused those).
        _, proj, _, _ = ask(state, gen0)
        compiled = population_value.lower(devices.replicate(proj), scenes, keys).compile()
    compile_s = time.perf_counter() - t0

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=min(gen0, cfg.steps), desc="cma-es", unit="gen")
    for gen in range(gen0, cfg.steps):
        t1 = time.perf_counter()
        pop, proj, violation, state = ask(state, gen)
        loss, info = compiled(proj, scenes, keys)
        fitness = loss + cfg.bound_penalty * violation
        state = tell(state, gen, pop, fitness)
        jax.block_until_ready(state)
        wall = time.perf_counter() - t1
        loss = np.asarray(loss)
        ok = np.asarray(info["ok"])
        i = int(np.nanargmin(loss)) if np.any(np.isfinite(loss)) else 0  # best evaluated
        best_theta = jax.tree.map(lambda a, i=i: a[i], proj)
        history.append(
            {
                "step": gen,
                **({} if strategy == "cmaes" else {"strategy": strategy}),  # cmaes: as before
                "loss": float(loss[i]),  # the generation's best candidate
                "terms": {k: float(np.mean(np.asarray(v)[i])) for k, v in info["terms"].items()},
                "n_ok": int(np.sum(ok[i])),
                "pop_loss": loss.tolist(),
                "pop_n_ok": ok.sum(axis=1).tolist(),
                "bound_violation": np.asarray(violation).tolist(),
                "sigma": float(state.std),
                "params": params_json(to_params(best_theta, base), cfg.names),
                "rollouts": (history[-1]["rollouts"] if history else 0)
                + int(ok.size) * len(cfg.contacts),
                "wall_s": wall,
            }
        )
        mean = project(es.get_mean(state))
        save_checkpoint(ckpt, cfg, gen + 1, mean, state, history, base)
        if bar is not None:
            bar.set_postfix(best=f"{loss[i]:.4g}", sigma=f"{float(state.std):.3g}")
            bar.update(1)
    if bar is not None:
        bar.close()
    mean = project(es.get_mean(state))
    best = best_entry(history)
    best_params = params_from_values(best["params"]) if best else to_params(mean, base)
    return TuneResult(
        mean, to_params(mean, base), history, compile_s, gen0,
        best["step"] if best else gen0, best_params,
    )  # fmt: skip
