"""The tuners with cheap stand-ins for the MJX loss: batch masking and aggregation, adam's
resume and backtracking, CMA-ES (convergence, resume, failed candidates, the box), contact
ensembles, configuration round trips and stratified scenes."""

import itertools
import json
import pathlib

import vaufic_jax  # noqa: F401  (first: XLA flags)

# isort: split

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vaufic_jax import controller, tuning

SEED = 0


# ------------------------------------------------------------------------------------------
# Batch mean, tuner loop and resume, with cheap stand-ins for the MJX loss


def _fake_loss(theta, scene, key):
    """A smooth stand-in with the loss function's signature: scene = (target (), bad ())."""
    target, bad = scene
    val = (theta["C_m"] - target) ** 2 + jnp.sum((theta["K_max_ee"] - 2.0 * target) ** 2)
    terms = {t: val for t in tuning.LossConfig.TERMS}
    return jnp.where(bad > 1.5, jnp.nan, val), (terms, bad > 0.5)


def test_batch_mean_leaves_out_failed_and_nonfinite_envs():
    f = tuning.make_value_and_grad(_fake_loss)
    theta = {"C_m": jnp.asarray(0.0), "K_max_ee": jnp.zeros(6)}
    keys = jnp.zeros((3, 2), jnp.uint32)
    targets = jnp.array([1.0, 5.0, 7.0])
    loss, grad, info = f(theta, (targets, jnp.array([0.0, 1.0, 2.0])), keys)  # 2nd failed, 3rd NaN
    np.testing.assert_array_equal(info["ok"], [True, False, False])
    np.testing.assert_allclose(loss, 1.0 + 6 * 4.0, rtol=1e-6)
    np.testing.assert_allclose(grad["C_m"], -2.0, rtol=1e-6)
    _, grad_all, _ = f(theta, (targets, jnp.zeros(3)), keys)  # norms 10, 50, 70: unclipped
    np.testing.assert_allclose(grad_all["C_m"], np.mean(-2 * np.asarray(targets)), rtol=1e-6)


def test_outlier_gradient_is_clipped_to_a_multiple_of_the_median():
    f = tuning.make_value_and_grad(_fake_loss, clip_factor=3.0)
    theta = {"C_m": jnp.asarray(0.0), "K_max_ee": jnp.zeros(6)}
    targets = np.array([1.0, 1.0, 100.0])
    _, grad, info = f(theta, (jnp.asarray(targets), jnp.zeros(3)), jnp.zeros((3, 2), jnp.uint32))
    norms = 2 * targets * np.sqrt(1 + 6 * 4)  # |d/dtheta| at theta = 0
    np.testing.assert_allclose(info["grad_norm"], norms, rtol=1e-5)
    scale = np.minimum(1.0, 3.0 * np.median(norms) / norms)
    np.testing.assert_allclose(info["clip_scale"], scale, rtol=1e-5)
    np.testing.assert_allclose(grad["C_m"], np.mean(-2 * targets * scale), rtol=1e-5)
    assert scale[2] < 0.05


def test_direction_aggregate_averages_unit_gradients():
    f = tuning.make_value_and_grad(_fake_loss, aggregate="direction")
    theta = {"C_m": jnp.asarray(0.0), "K_max_ee": jnp.zeros(6)}
    targets = np.array([1.0, -2.0, 1e6])  # gradients of opposite sign, one exploding
    _, grad, info = f(theta, (jnp.asarray(targets), jnp.zeros(3)), jnp.zeros((3, 2), jnp.uint32))
    unit_c_m = -2 * targets / info["grad_norm"]  # each env's d/dC_m over its norm
    np.testing.assert_allclose(grad["C_m"], np.mean(unit_c_m), rtol=1e-5)
    assert abs(float(grad["C_m"])) < 0.1  # one vote each: the outlier does not dominate
    with pytest.raises(tuning.TuningError, match="aggregate"):
        tuning.make_value_and_grad(_fake_loss, aggregate="median")


def _fake_tune(tmp_path, steps, resume, lr=0.1, autodiff="auto"):
    cfg = tuning.TunerConfig(
        names=("K_max_ee", "C_m"), steps=steps, n_train=2, learning_rate=lr,
        estimator=tuning.EstimatorConfig(autodiff=autodiff),
    )  # fmt: skip
    data = ((jnp.array([0.0, 1.0]), jnp.zeros(2)), jnp.zeros((2, 2), jnp.uint32))
    vg = tuning.make_value_and_grad(_fake_loss)
    return tuning.tune(cfg, tmp_path, resume=resume, progress=False, value_and_grad=vg, data=data)


def test_tune_resume_continues_optimizer_state(tmp_path: pathlib.Path):
    straight = _fake_tune(tmp_path / "a", 6, resume=False)
    _fake_tune(tmp_path / "b", 3, resume=False)
    resumed = _fake_tune(tmp_path / "b", 6, resume=True)
    assert resumed.resumed_from == 3
    assert [h["step"] for h in resumed.history] == list(range(6))
    for n in straight.theta:
        np.testing.assert_allclose(resumed.theta[n], straight.theta[n], rtol=1e-6)
    np.testing.assert_allclose(
        [h["loss"] for h in resumed.history], [h["loss"] for h in straight.history], rtol=1e-6
    )
    assert straight.history[-1]["loss"] < straight.history[0]["loss"]
    losses = [h["loss"] for h in straight.history]
    assert straight.best_step == int(np.argmin(losses))
    best = straight.history[straight.best_step]["params"]
    np.testing.assert_allclose(straight.best_params.K_max_ee, best["K_max_ee"], rtol=1e-6)
    ckpt = tmp_path / "b" / "checkpoint"
    assert (ckpt / "params.json").exists() and (ckpt / "state.npz").exists()
    # theta stays in its box (the fake optimum of K_max z = 2 * target is below 1 N/m in log)
    lo, _ = tuning.log_bounds(("K_max_ee",))
    assert np.all(np.asarray(resumed.theta["K_max_ee"]) >= np.asarray(lo["K_max_ee"]))
    with pytest.raises(tuning.TuningError, match=r"learning_rate: 0.1 \(saved\) vs 0.2 \(now\)"):
        _fake_tune(tmp_path / "b", 8, resume=True, lr=0.2)
    with pytest.raises(tuning.TuningError, match="holds a checkpoint"):  # never overwritten
        _fake_tune(tmp_path / "b", 8, resume=False)
    # How the gradient is taken may change on resume (the same gradient): e.g. on a GPU.
    assert _fake_tune(tmp_path / "b", 7, resume=True, autodiff="reverse").resumed_from == 6


def _cliff_loss(theta, scene, key):
    """(C_m - 0.5)^2 whose rollout fails beyond C_m = 0.3 (a cliff before the minimum, as a
    step curvature that the gains break)."""
    val = (theta["C_m"] - 0.5) ** 2 + jnp.sum(theta["K_max_ee"] ** 2)
    return val, ({t: val for t in tuning.LossConfig.TERMS}, theta["C_m"] > 0.3)


def _cliff_tune(tmp_path, steps, resume=False, backtrack=2, lr=0.25):
    cfg = tuning.TunerConfig(
        names=("K_max_ee", "C_m"), steps=steps, n_train=2, learning_rate=lr, lr_decay=1.0,
        backtrack=backtrack,
    )  # fmt: skip
    data = ((jnp.zeros(2), jnp.zeros(2)), jnp.zeros((2, 2), jnp.uint32))
    vg = tuning.make_value_and_grad(_cliff_loss)
    return tuning.tune(cfg, tmp_path, resume=resume, progress=False, value_and_grad=vg, data=data)


def test_adam_backtracks_from_a_failing_step_and_stops(tmp_path: pathlib.Path):
    """From theta = 0 (log space), adam steps of 0.25 towards the minimum at C_m = 0.5
    cross the cliff; a failing point is rejected, the step from the last accepted point
    halved, and after `backtrack` halvings in a row the run stops there."""
    res = _cliff_tune(tmp_path / "a", steps=30)
    h = res.history
    acc = [e for e in h if e["accepted"]]
    assert all(e["n_ok"] == 2 for e in acc)  # no accepted point fails a curvature
    assert np.all(np.diff([e["loss"] for e in acc]) <= 0)  # accepted losses never rise
    anchor_loss = h[0]["loss"]
    for e in h[1:]:  # rejected: a failed curvature or a loss above the last accepted point
        assert e["accepted"] == (e["n_ok"] == 2 and e["loss"] <= anchor_loss)
        anchor_loss = e["loss"] if e["accepted"] else anchor_loss
    assert any(not e["accepted"] and e["n_ok"] < 2 for e in h)  # the cliff was hit
    for prev, e in itertools.pairwise(h):  # a rejection halves the next try
        if not prev["accepted"] or e["step_scale"] < 1.0:
            assert e["step_scale"] in (prev["step_scale"] / 2, 1.0)
    assert len(h) < 30 and [e["accepted"] for e in h[-3:]] == [False] * 3  # stopped
    assert h[res.best_step]["accepted"] and res.best_step == acc[-1]["step"]
    np.testing.assert_allclose(res.best_params.C_m, acc[-1]["params"]["C_m"], rtol=1e-6)
    # Resume of a stopped run evaluates nothing more; a run cut short resumes identically.
    again = _cliff_tune(tmp_path / "a", steps=30, resume=True)
    assert len(again.history) == len(h)
    _cliff_tune(tmp_path / "b", steps=len(h) - 2)
    resumed = _cliff_tune(tmp_path / "b", steps=30, resume=True)
    assert [e["loss"] for e in resumed.history] == pytest.approx([e["loss"] for e in h])
    # Without backtracking every step is taken, into the failing region.
    blind = _cliff_tune(tmp_path / "c", steps=8, backtrack=None)
    assert all(e["accepted"] for e in blind.history)
    assert any(e["n_ok"] < 2 for e in blind.history)


def test_adam_descends_past_a_curvature_that_fails_from_the_start(tmp_path: pathlib.Path):
    """One of 3 training curvatures fails at every point (`_fake_loss`'s bad = 1): a step
    must keep the others and lower their mean. Before 2026-12-24 any failure rejected the
    step, and a 64-curvature run whose start failed one never moved (docs/tuning.md)."""
    cfg = tuning.TunerConfig(
        names=("K_max_ee", "C_m"), steps=8, n_train=3, learning_rate=0.1, lr_decay=1.0,
        backtrack=2,
    )  # fmt: skip
    data = ((jnp.array([0.2, 0.4, 0.3]), jnp.array([0.0, 0.0, 1.0])), jnp.zeros((3, 2), jnp.uint32))
    vg = tuning.make_value_and_grad(_fake_loss)
    res = tuning.tune(cfg, tmp_path, progress=False, value_and_grad=vg, data=data)
    h = res.history
    assert all(e["n_ok"] == 2 and e["env_ok"] == [True, True, False] for e in h)
    acc = [e for e in h if e["accepted"]]
    assert len(acc) >= 4 and np.all(np.diff([e["loss"] for e in acc]) < 0)
    assert res.best_step == acc[-1]["step"] and acc[-1]["loss"] < 0.9 * h[0]["loss"]
    # A history written before env_ok: the rule of then (every curvature must succeed).
    old = [{k: v for k, v in h[0].items() if k != "env_ok"}]
    assert tuning.adam.anchor_ok(old, 3).all()
    assert tuning.adam.anchor_ok(h, 3).tolist() == [True, True, False]


def test_best_entry_prefers_the_most_curvatures_ok_then_the_lowest_loss():
    h = [{"loss": 1.0, "n_ok": 3}, {"loss": 0.5, "n_ok": 2}, {"loss": 0.8, "n_ok": 3},
         {"loss": float("nan"), "n_ok": 3}]  # fmt: skip
    assert tuning.adam.best_entry(h) is h[2]
    assert tuning.adam.best_entry(h[1:2]) is h[1] and tuning.adam.best_entry([]) is None


def test_tuner_config_new_fields_validate_and_old_files_keep_their_meaning():
    with pytest.raises(tuning.TuningError, match="lr_decay"):
        tuning.TunerConfig(lr_decay=0.0).validate()
    with pytest.raises(tuning.TuningError, match="backtrack"):
        tuning.TunerConfig(backtrack=-1).validate()
    old = tuning.TunerConfig().to_json()
    for k in ("lr_decay", "backtrack", "stratify"):
        del old[k]
    cfg = tuning.TunerConfig.from_json(old)  # a run saved before they existed
    assert (cfg.lr_decay, cfg.backtrack, cfg.stratify) == (1.0, None, False)


def test_a_run_saved_before_a_loss_field_existed_resumes_with_its_default():
    """A checkpoint's config without the torque term (added 2026-12-24) is the same run as
    today's with the term at its default weight 0, and not with another weight."""
    from vaufic_jax.tuning import checkpoint

    now = tuning.TunerConfig(loss=tuning.LossConfig.relative_preset()).to_json()
    saved = json.loads(json.dumps(now))
    del saved["loss"]["torque"], saved["loss"]["torque_margin"]
    assert checkpoint.resume_key(saved) == checkpoint.resume_key(now)
    other = json.loads(json.dumps(now))
    other["loss"]["torque"] = 10.0
    assert checkpoint.resume_key(saved) != checkpoint.resume_key(other)


def test_stratified_scenes_cover_every_kind_and_do_not_depend_on_n():
    from vaufic_jax.scenes import KINDS

    scenes, keys, kinds = tuning.scenes_from_seed(5, len(KINDS) + 1, stratify=True)
    assert sorted(kinds[: len(KINDS)]) == sorted(KINDS) and kinds[-1] == kinds[0]
    assert keys.shape == (len(KINDS) + 1, 2)
    few, _, few_kinds = tuning.scenes_from_seed(5, 3, stratify=True)
    assert few_kinds == kinds[:3]
    for a, b in zip(jax.tree.leaves(few), jax.tree.leaves(scenes), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[:3])
    _, _, other = tuning.scenes_from_seed(6, len(KINDS), stratify=True)
    assert other != kinds[: len(KINDS)]  # the seed permutes the order


THETA0 = tuning.from_params(controller.make_params(), tuning.DEFAULT_NAMES)  # Table I


def _quadratic_loss(theta, scene, key):
    """theta's squared distance to Table I + shift (scene = (shift (), bad ())); the mean
    over the scenes' shifts 0.2, 0.4 is 10 (d - 0.3)^2 + 0.1 per entry offset d from
    Table I: minimal (0.1) at Table I + 0.3, inside the box."""
    shift, bad = scene
    val = sum(jnp.sum((theta[n] - THETA0[n] - shift) ** 2) for n in theta)
    return val, ({t: val for t in tuning.LossConfig.TERMS}, bad > 0.5)


CMA_DATA = ((jnp.array([0.2, 0.4]), jnp.zeros(2)), jnp.zeros((2, 2), jnp.uint32))


def _cma_tune(tmp_path, steps, resume=False, seed=SEED):
    cfg = tuning.TunerConfig(
        names=tuning.DEFAULT_NAMES, method="cmaes", steps=steps, n_train=2, seed=seed
    )
    f = tuning.make_population_value(_quadratic_loss)
    return tuning.tune(
        cfg, tmp_path, resume=resume, progress=False, population_value=f, data=CMA_DATA
    )


CMA_GENERATIONS = 120  # 10 dims, population 10: ~1e-5 of the start's loss by then (seed 0)


def test_cmaes_converges_on_a_quadratic_through_the_tuner(tmp_path: pathlib.Path):
    res = _cma_tune(tmp_path, CMA_GENERATIONS)
    excess = np.array([h["loss"] for h in res.history]) - 0.1  # above the minimum
    start = 10 * 0.3**2  # Table I is 0.3 (log) from the optimum in each of the 10 entries
    assert len(res.history) == CMA_GENERATIONS and res.history[0]["n_ok"] == 2
    assert excess[-1] < 1e-3 * start
    assert res.history[-1]["rollouts"] == CMA_GENERATIONS * 10 * 2  # default population 10
    theta0 = tuning.from_params(controller.make_params(), tuning.DEFAULT_NAMES)
    for n in res.theta:  # the search mean, at the optimum
        np.testing.assert_allclose(res.theta[n], theta0[n] + 0.3, atol=0.02)
    best = tuning.from_params(res.best_params, tuning.DEFAULT_NAMES)
    assert sum(float(jnp.sum((best[n] - theta0[n] - 0.3) ** 2)) for n in best) == (
        pytest.approx(excess.min(), rel=1e-2, abs=1e-6)
    )


def test_cmaes_resume_reproduces_the_uninterrupted_run(tmp_path: pathlib.Path):
    straight = _cma_tune(tmp_path / "a", 8)
    _cma_tune(tmp_path / "b", 3)
    resumed = _cma_tune(tmp_path / "b", 8, resume=True)
    assert resumed.resumed_from == 3
    assert [h["pop_loss"] for h in resumed.history] == [h["pop_loss"] for h in straight.history]
    for n in straight.theta:
        np.testing.assert_array_equal(resumed.theta[n], straight.theta[n])
    other = _cma_tune(tmp_path / "c", 3, seed=SEED + 1)  # the seed matters
    assert other.history[0]["pop_loss"] != straight.history[0]["pop_loss"]


def test_both_tuners_start_from_the_given_gains(tmp_path: pathlib.Path):
    """TunerConfig.start: adam's first point and CMA-ES's initial mean (steps=0: the result
    is the start); names not tuned or values outside the box raise; the config round-trips."""
    start = {"C_m": 1.5, "K_max_ee": [1500.0, 1200.0, 300.0, 50.0, 50.0, 50.0]}
    want = tuning.from_params(controller.make_params(**start), tuning.DEFAULT_NAMES)
    for method in tuning.config.METHODS:
        cfg = tuning.TunerConfig(names=tuning.DEFAULT_NAMES, method=method, steps=0, n_train=2,
                                 start=start)  # fmt: skip
        kw = (dict(population_value=tuning.make_population_value(_quadratic_loss))
              if method == "cmaes" else
              dict(value_and_grad=tuning.make_value_and_grad(_quadratic_loss)))  # fmt: skip
        res = tuning.tune(cfg, tmp_path / method, progress=False, data=CMA_DATA, **kw)
        for n in want:
            np.testing.assert_allclose(res.theta[n], want[n], rtol=1e-6)
        assert tuning.TunerConfig.from_json(cfg.to_json()) == cfg
    adam = tuning.TunerConfig(names=tuning.DEFAULT_NAMES, steps=1, n_train=2, start=start)
    vg = tuning.make_value_and_grad(_quadratic_loss)
    res = tuning.tune(adam, tmp_path / "one", progress=False, value_and_grad=vg, data=CMA_DATA)
    assert res.history[0]["params"]["C_m"] == pytest.approx(1.5, rel=1e-6)
    with pytest.raises(tuning.TuningError, match="not tuned"):
        tuning.TunerConfig(names=("C_m",), start={"gamma": 10.0}).validate()
    with pytest.raises(tuning.TuningError):
        tuning.TunerConfig(names=("C_m",), start={"C_m": 1e9}).validate()


def test_cmaes_failed_candidate_is_ranked_last_not_averaged():
    f = tuning.make_population_value(_quadratic_loss)
    theta0 = tuning.from_params(controller.make_params(), tuning.DEFAULT_NAMES)
    thetas = jax.tree.map(lambda v: jnp.stack([v, v + 1.0]), theta0)
    bad = ((jnp.array([0.0, 0.0]), jnp.array([0.0, 1.0])), CMA_DATA[1])  # 2nd scene fails
    loss, info = f(thetas, *bad)
    assert np.all(np.isnan(loss))  # every candidate has a failed scene
    loss, info = f(thetas, *CMA_DATA)
    np.testing.assert_allclose(loss, [10 * 0.1, 10 * 0.5], rtol=1e-5)  # mean of (d - s)^2
    assert info["loss"].shape == (2, 2) and bool(np.all(info["ok"]))


def _shifted_loss(offset):
    """A fake contact model's loss: _quadratic_loss + offset, its terms the value."""

    def loss(theta, scene, key):
        val, (_, failed) = _quadratic_loss(theta, scene, key)
        return val + offset, ({t: val + offset for t in tuning.LossConfig.TERMS}, failed)

    return loss


def test_contact_ensemble_loss_is_the_mean_over_models_and_fails_if_any_fails():
    f = tuning.loss.ensemble_loss((_shifted_loss(0.0), _shifted_loss(2.0)), ("a", "b"), False)
    theta = jax.tree.map(lambda v: v + 0.5, THETA0)
    scene = (jnp.asarray(0.2), jnp.asarray(0.0))
    value, (terms, failed) = f(theta, scene, None)
    single = float(_quadratic_loss(theta, scene, None)[0])
    assert float(value) == pytest.approx(single + 1.0, rel=1e-6) and not bool(failed)
    assert float(terms["motion"]) == pytest.approx(single + 1.0, rel=1e-6)
    assert float(terms["motion@b"]) - float(terms["motion@a"]) == pytest.approx(2.0, rel=1e-5)

    def fails_under_b(theta, scene, key):
        val, (tm, _) = _quadratic_loss(theta, scene, key)
        return val, (tm, jnp.asarray(True))

    g = tuning.loss.ensemble_loss((_shifted_loss(0.0), fails_under_b), ("a", "b"), False)
    assert bool(g(theta, scene, None)[1][1])
    # Relative: the scene carries one reference per model, each loss gets its own.
    seen = []

    def records(theta, scene, key):
        seen.append(scene[1])
        return _quadratic_loss(theta, scene[0], key)

    rel = tuning.loss.ensemble_loss((records, records), ("a", "b"), True)
    rel(theta, (scene, ("ref_a", "ref_b")), None)
    assert seen == ["ref_a", "ref_b"]
    with pytest.raises(tuning.TuningError, match="ensemble"):
        tuning.loss.ensemble_loss((records,), ("a",), True)


def test_contact_ensemble_config_is_cmaes_only_and_round_trips():
    cfg = tuning.TunerConfig(method="cmaes", contact=("smooth", "mujoco"), train_exact=True)
    assert cfg.validate().contacts == ("smooth", "mujoco")
    assert tuning.TunerConfig.from_json(json.loads(json.dumps(cfg.to_json()))) == cfg
    assert tuning.TunerConfig().contacts == ("smooth",)
    for bad in (
        dict(contact=("smooth", "mujoco")),  # adam
        dict(train_exact=True),  # adam: reverse mode through the solver's iterations
        dict(method="cmaes", contact=("smooth", "smooth")),
        dict(method="cmaes", contact=()),
        dict(method="cmaes", contact=("smooth", "rubber")),
    ):
        with pytest.raises(tuning.TuningError):
            tuning.TunerConfig(**bad).validate()


def test_damp_velocity_error_reaches_every_loop_of_a_run():
    """TunerConfig.damp_velocity_error: in the training loops (smooth and exact), the held-out
    evaluation's, and the round trip; a config saved before the field keeps the paper's law."""
    cfg = tuning.TunerConfig(damp_velocity_error=True)
    assert tuning.TunerConfig.from_json(json.loads(json.dumps(cfg.to_json()))) == cfg
    old = tuning.TunerConfig().to_json()
    del old["damp_velocity_error"]
    assert not tuning.TunerConfig.from_json(old).damp_velocity_error
    for flag in (False, True):
        train = tuning.train_config(1.0, 0.05, "oracle", True, damp_velocity_error=flag)
        assert train.options.damp_velocity_error is flag and train.options.smoothing.enabled
        ev = tuning.eval_config(1.0, "oracle", damp_velocity_error=flag)
        assert ev.options.damp_velocity_error is flag and not ev.options.smoothing.enabled


def test_cmaes_penalises_candidates_outside_the_box():
    theta = tuning.from_params(controller.make_params(), ("C_m",))
    lo, hi = tuning.log_bounds(("C_m",))
    thetas = {"C_m": jnp.stack([theta["C_m"], hi["C_m"] + 0.5, lo["C_m"] - 2.0])}
    np.testing.assert_allclose(tuning.cmaes.bound_violation(thetas), [0.0, 0.25, 4.0], rtol=1e-5)


def test_flatten_theta_round_trip():
    theta = tuning.from_params(controller.make_params(), tuning.DEFAULT_NAMES)
    flat, unflatten = tuning.flatten_theta(theta)
    assert flat.shape == (10,)
    back = unflatten(flat)
    for n in theta:
        np.testing.assert_allclose(back[n], theta[n], rtol=1e-7)


def test_flatten_theta_order_does_not_depend_on_the_dicts_order():
    """A gradient comes out of jit with its keys sorted; theta is built in DEFAULT_NAMES'
    order. Both must flatten alike, or a gradient is compared with a permuted slope."""
    theta = tuning.from_params(controller.make_params(), tuning.DEFAULT_NAMES)
    through_jit = jax.jit(lambda t: t)(theta)
    assert list(through_jit) != list(theta)  # the premise: jit reorders the keys
    np.testing.assert_array_equal(
        tuning.flatten_theta(theta)[0], tuning.flatten_theta(through_jit)[0]
    )


def test_env_batch_gives_the_same_gradient_as_one_at_a_time():
    """lax.map one environment at a time vs vmapped in pairs: the same per-env values and
    gradients (a quadratic stand-in for the loop, so only the batching differs)."""
    theta = {"C_m": jnp.asarray(0.5), "K_max_ee": jnp.arange(6.0)}
    scenes = (jnp.array([1.0, 5.0, 7.0]), jnp.array([0.0, 1.0, 0.0]))  # the 2nd failed
    keys = jnp.zeros((3, 2), jnp.uint32)
    g1 = tuning.make_env_value_and_grad(_fake_loss)(theta, scenes, keys)
    g2 = tuning.make_env_value_and_grad(_fake_loss, env_batch=2)(theta, scenes, keys)
    for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g2), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
    with pytest.raises(tuning.TuningError, match="env_batch"):
        tuning.TunerConfig(env_batch=0).validate()
