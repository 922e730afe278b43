"""What the tuner rolls out: sampled training / held-out scenes and the loop configurations.

- Law: the smooth surrogate (`Smoothing(enabled=True, temperature)`) during training; the
  exact law for every evaluation. Physics: `solver_iterations=1` during training (MJX's
  solver iterates in a `while_loop`, which reverse mode cannot go through); the scene's
  normal iterations for evaluation (`eval_model`), and for CMA-ES's training with
  `TunerConfig.train_exact`, the exact law too.
- Contact: training rolls out with `TunerConfig.contact` ("smooth" by default: the
  differentiable pad-surface penalty contact of `vaufic_jax.contact`, no MJX collision in
  the graph), or each curvature under each of several (CMA-ES's contact ensemble,
  `loss.ensemble_loss`); held-out evaluation with `TunerConfig.eval_contact` (None: the
  loop's default), "mujoco" to judge the tuned gains under the contact they were not
  trained on.
- Horizon: 20 s of simulated time per training rollout by default (`TunerConfig`), as in
  evaluation. With Table I's rho_align(0) = 0 and rho_min = 0.001, rho_align rises
  logistically and the tool does not wipe for the first ~5 s: on two training curvatures
  (20 s, Table I, measured) the mean rho_align is 0.04 over 2-5 s, 0.48 over 5-8 s and 1.00
  after 8 s, and the path error is 6500 (mm/s)^2 over 2-5 s (a tool standing still scores
  ~6400), 4200 over 5-8 s and 780 after 8 s. A 5 s horizon therefore sees only the ramp,
  where standing still is as good as wiping. 12 s (the default until 2026-12-15) holds the
  ramp and 4 s of wiping, and what it taught did not hold over 20 s: gains tuned at 12 s
  on the 11 default curvatures lowered the 12 s training loss by 14 % (by the exact law
  too) and raised the 20 s held-out settled force by 10 % and motion y by 9 % on 11 of 11
  (docs/tuning.md).
- Memory: `LoopConfig(checkpoint=True)`, a `jax.checkpoint` around every 1 kHz step, so
  reverse mode stores one loop carry per step and recomputes the step's intermediates.
- Batch: the gradient and the held-out evaluation map environments with `lax.map`,
  `TunerConfig.env_batch` of them vmapped at a time; CMA-ES's population vmaps (forward
  only), which the loop allows: it keeps its step index unbatched, so the vision capture's `lax.cond` stays a
  branch under vmap.
- Vision: "jax" (depth frames cast against the height field and the JAX PCA pipeline) by
  default, so gamma sees the estimated local curvature l_s; "oracle" gives l_s = 0 and
  hence no gradient for gamma. No frame is released before 300 ms (the latency).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vaufic_jax import experiment, robot, rollout
from vaufic_jax.controller import ControllerOptions, Smoothing
from vaufic_jax.policy import paper_policy
from vaufic_jax.scenes import KINDS, sample_surfaces, unstack
from vaufic_jax.tuning.params import TuningError


def scenes_from_seed(
    seed: int, n: int, start: experiment.StartPose | None = None, stratify: bool = False
) -> tuple[rollout.Scene, jax.Array, tuple[str, ...]]:
    """n scenes on sampled curvatures whose start pose is reachable, stacked; their noise
    keys (n, 2); their kinds.

    stratify False: the first n reachable of `sample_surfaces(PRNGKey(seed))` (kinds at
    random). stratify True: scene i is of kind order[i % len(KINDS)], order a permutation
    of `KINDS` drawn from seed, its surface `sample_surfaces(fold_in(PRNGKey(seed), i),
    kinds=(kind,))` (while unreachable, redrawn from fold_in(PRNGKey(seed), i + k *
    STRATIFIED_STRIDE) at attempt k): every kind once before
    any twice, and scene i does not depend on n."""
    if n < 1:
        raise TuningError(f"need at least one scene, got n={n}")
    start = experiment.StartPose() if start is None else start
    if stratify:
        scenes, names = _stratified(seed, n, start)
    else:
        scenes, names = _first_reachable(seed, n, start)
    batch = jax.tree.map(lambda *a: jnp.stack(a), *scenes)
    keys = jax.random.split(jax.random.PRNGKey(seed + 10_000), n)
    return batch, keys, tuple(names)


def _scene_or_none(surf, start: experiment.StartPose) -> rollout.Scene | None:
    try:
        return experiment.make_scene(experiment.model_for(surf), surf, start)
    except robot.UnreachableError:
        return None


def _first_reachable(seed: int, n: int, start: experiment.StartPose):
    surfs, kinds = sample_surfaces(jax.random.PRNGKey(seed), 3 * n + 4, return_kinds=True)
    scenes, names = [], []
    for s, kind in zip(unstack(surfs), kinds, strict=True):
        if (scene := _scene_or_none(s, start)) is not None:
            scenes.append(scene)
            names.append(kind)
        if len(scenes) == n:
            return scenes, names
    raise TuningError(f"only {len(scenes)} of {3 * n + 4} sampled surfaces are reachable")


SCENE_PREP = ("python", "batched")  # `TunerConfig.scene_prep`
BATCHED_RESAMPLE = 4  # redraws of an environment whose setup failed (`make_envs`)


def scenes_batched(
    seed: int, n: int, stratify: bool = True, contact: str | None = None
) -> tuple[rollout.Scene, jax.Array, tuple[str, ...]]:
    """As `scenes_from_seed`, prepared in one batched, jitted call of the batch evaluation's
    environment code (`batch.environments.make_envs`: JAX's surface sampler, damped least
    squares IK on the MJX kinematics, the start-contact check of `contact`, None: the loop's
    default), at the paper's start pose (no jitter; a start whose pad would touch a step's
    upper side is raised, as the batch evaluation does). Environment i is a pure function
    of (seed, i), its kind KINDS[i % 11] with stratify; environments whose setup still fails
    after BATCHED_RESAMPLE redraws are skipped (the next index takes their place). Other
    surfaces than `scenes_from_seed`'s for the same seed (another random stream)."""
    from vaufic_jax import sensing
    from vaufic_jax.batch import environments
    from vaufic_jax.batch.config import StartJitter

    if n < 1:
        raise TuningError(f"need at least one scene, got n={n}")
    m = rollout.put_model(robot.load_model())
    jitter = StartJitter(xy_m=0.0, clearance_m=0.0, tilt_deg=0.0)
    contact = environments.DEFAULT_CONTACT if contact is None else contact
    n_draw = n + max(4, n // 8)
    make = jax.jit(
        lambda idx: environments.make_envs(
            m,
            jnp.asarray(seed, jnp.int32),
            idx,
            stratify=stratify,
            start_jitter=jitter,
            resample_attempts=BATCHED_RESAMPLE,
            contact=contact,
        )
    )
    envs = make(jnp.arange(n_draw, dtype=jnp.int32))
    ok = np.flatnonzero(np.asarray(envs.setup_code) == 0)
    if len(ok) < n:
        raise TuningError(f"only {len(ok)} of {n_draw} batched environments set up")
    take = jnp.asarray(ok[:n])
    pick = lambda a: a[take]  # noqa: E731
    obs = sensing.observer_params()
    scene = rollout.Scene(
        surface=jax.tree.map(pick, envs.surface),
        q0=pick(envs.q0),
        observer=jax.tree.map(lambda a: jnp.broadcast_to(a, (n, *jnp.shape(a))), obs),
    )
    kinds = tuple(KINDS[int(k)] for k in np.asarray(envs.kind)[ok[:n]])
    return scene, pick(envs.key), kinds


def scenes_for(
    prep: str, seed: int, n: int, stratify: bool = True
) -> tuple[rollout.Scene, jax.Array, tuple[str, ...]]:
    """`scenes_from_seed` (prep "python": one IK in Python per scene) or `scenes_batched`
    ("batched")."""
    if prep == "batched":
        return scenes_batched(seed, n, stratify=stratify)
    if prep != "python":
        raise TuningError(f"scene_prep must be one of {SCENE_PREP}, got {prep!r}")
    return scenes_from_seed(seed, n, stratify=stratify)


STRATIFIED_ATTEMPTS = 8  # draws per scene of a stratified set before giving up
STRATIFIED_STRIDE = 100_003  # fold offset of a redraw: past any scene index in use


def _stratified(seed: int, n: int, start: experiment.StartPose):
    order = np.random.default_rng(seed).permutation(len(KINDS))
    root = jax.random.PRNGKey(seed)
    scenes, names = [], []
    for i in range(n):
        kind = KINDS[order[i % len(KINDS)]]
        for attempt in range(STRATIFIED_ATTEMPTS):
            key = jax.random.fold_in(root, i + attempt * STRATIFIED_STRIDE)
            surf = sample_surfaces(key, 1, kinds=(kind,))
            if (scene := _scene_or_none(unstack(surf)[0], start)) is not None:
                break
        else:
            raise TuningError(
                f"scene {i} ({kind}): no reachable surface in {STRATIFIED_ATTEMPTS} draws"
            )
        scenes.append(scene)
        names.append(kind)
    return scenes, names


def train_config(
    duration_s: float,
    temperature: float,
    vision: str = "jax",
    checkpoint: bool = True,
    truncate_s: float | None = None,
    contact: str | None = None,
    damp_velocity_error: bool = False,
) -> rollout.LoopConfig:
    """Loop configuration of a training rollout: smooth law, checkpointed steps, backprop
    truncated every `truncate_s` (None: the full horizon), `contact` model (None: the
    loop's default), `ControllerOptions.damp_velocity_error`."""
    opts = ControllerOptions(
        smoothing=Smoothing(enabled=True, temperature=temperature),
        damp_velocity_error=damp_velocity_error,
    )
    config = rollout.LoopConfig(
        duration_s=duration_s, vision=vision, checkpoint=checkpoint, options=opts
    )
    if contact is not None:
        config = config.replace(contact=contact)
    if truncate_s is not None:
        steps = round(truncate_s / config.dt_s)
        config = config.replace(truncate_steps=steps - steps % config.record_every)
    return config.validate()


def train_model() -> Any:
    """MJX model for reverse mode: one solver iteration (the solver's while_loop)."""
    return rollout.put_model(robot.load_model(solver_iterations=1))


def eval_model() -> Any:
    """MJX model for evaluation: the scene's solver iterations."""
    return rollout.put_model(robot.load_model())


def eval_config(
    duration_s: float = 20.0,
    vision: str = "jax",
    contact: str | None = None,
    damp_velocity_error: bool = False,
) -> rollout.LoopConfig:
    """The exact law (default options but `damp_velocity_error`) for evaluation; `contact`
    None: the loop's default."""
    opts = ControllerOptions(damp_velocity_error=damp_velocity_error)
    config = rollout.LoopConfig(duration_s=duration_s, vision=vision, options=opts)
    return (config if contact is None else config.replace(contact=contact)).validate()


def make_rollout_batch(
    model: Any, config: rollout.LoopConfig, policy=None, env_batch: int = 1
) -> Callable:
    """Jitted f(params, scenes, keys) -> batched Trajectory (lax.map over environments,
    env_batch of them vmapped at a time)."""
    policy = paper_policy() if policy is None else policy

    @jax.jit
    def f(params, scenes, keys):
        return jax.lax.map(
            lambda sk: rollout.rollout(params, sk[0], policy, sk[1], model=model, config=config),
            (scenes, keys),
            batch_size=min(env_batch, keys.shape[0]),
        )

    return f
