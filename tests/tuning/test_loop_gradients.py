"""The tuner's loss through the whole MJX loop (slow): its gradient against central finite
differences, float32 against float64, forward against reverse mode, CMA-ES on the real loop
(a contact ensemble), and the held-out evaluation in the C reference loop against the MJX
loop.

Gradient reference: float32 finite differences of the loop are useless in contact (the
float32 loss jumps by ~0.5 % between parameters 3e-3 apart in log space: rounding is
amplified by the contact dynamics; measured), so the reference is float64 central
differences (h = 1e-5) of the same loss, and the tuner's float32 gradient is compared with
the float64 gradient.
"""

import json
import math
import pathlib

import vaufic_jax  # noqa: F401  (first: XLA flags)

# isort: split

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vaufic_jax import controller, rollout, tuning
from vaufic_jax.policy import paper_policy

SEED = 0
FD_RTOL = 1e-3  # float64 autodiff vs float64 central differences (measured ~1e-6)
FD_STEP = 1e-5  # log-space step of the float64 differences
# float32 vs float64 gradient: rounding amplified by the contact. Measured 0.1-0.3 % with the
# MuJoCo contact (AMD, 2026-12-13); with the smooth contact (the tuner's default since
# 2026-12-15) up to 3.2 % on d/d K_p,z (Intel Xeon): the stiff first impact at ~0.09 s, whose
# sensitivity to the pad's approach speed the 110 ms horizon ends inside of.
F32_VS_F64_RTOL = 0.05
# The population's call and the reference's are two XLA programs (vmapped over candidates or
# not): float32 rounding, amplified by the contact as above (seen 0.4 % on the smooth
# contact's "contact" term in CI at -O0, within 1e-4 before).
CROSS_PROGRAM_RTOL = 1e-2
GRAD_HORIZON_S = 0.2  # first contact at ~0.09 s: 110 ms of contact, before the first
# vision release (300 ms latency), so theta = l_s = 0
GRAD_NAMES = ("K_max_ee", "C_m", "alpha", "K_p")
# rho_align(0) = 0.5 so the monitor's gains act from the start (with Table I's 0 it stays
# ~1e-3 for a second and d loss / d C_m is ~1e-13).
GRAD_BASE = dict(rho_align_0=0.5)
CHECKED = (("C_m", None), ("alpha", None), ("K_max_ee", 0), ("K_p", 2))


# ------------------------------------------------------------------------------------------
# Gradients of the full loss through the whole loop (slow: each gradient graph compiles
# for ~2-4 min on 2 cores)


def _f64(tree):
    return jax.tree.map(
        lambda a: (
            jnp.asarray(a, jnp.float64) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a
        ),
        tree,
    )


def _rollout_x64(params, scene, policy, key, *, model, config):
    """rollout.rollout with the loop carry cast to float64 (the observer's state is created
    in float32, which a float64 scan rejects); otherwise the same blocks."""
    m = rollout.prepare_model(model, scene, config)
    carry = _f64(rollout.init_carry(params, scene, policy, key, m, config))
    block = rollout.make_block(params, scene, policy, key, m, config)
    n_blocks = config.n_steps // config.record_every
    carry, recs = rollout.scan_blocks(block, carry, n_blocks)
    return rollout.finish(recs, scene, carry)


@pytest.fixture(scope="module")
def grad_setup():
    scenes, keys, _ = tuning.scenes_from_seed(SEED, 1)
    base = controller.make_params(**GRAD_BASE)
    return scenes, keys, base, tuning.train_config(GRAD_HORIZON_S, 0.05, "oracle", True)


@pytest.fixture(scope="module")
def grad_x64(grad_setup):
    scenes, keys, base, cfg = grad_setup
    with jax.enable_x64(True):
        scenes, base = _f64(scenes), _f64(base)
        loss = tuning.make_loss_fn(
            tuning.train_model(), cfg, tuning.LossConfig(), base, _f64(paper_policy()), _rollout_x64
        )
        theta = _f64(tuning.from_params(base, GRAD_NAMES))
        f = tuning.make_value_and_grad(loss).lower(theta, scenes, keys).compile()
        value, grad, info = f(theta, scenes, keys)

        def shifted(name, idx, s):
            th = dict(theta)
            th[name] = th[name] + s if idx is None else th[name].at[idx].add(s)
            return float(f(th, scenes, keys)[0])

        fd = {
            (n, i): (shifted(n, i, FD_STEP) - shifted(n, i, -FD_STEP)) / (2 * FD_STEP)
            for n, i in CHECKED
        }
    return theta, value, grad, info, fd


@pytest.mark.slow
def test_full_loss_gradient_matches_float64_finite_differences(grad_x64):
    _, value, grad, info, fd = grad_x64
    assert bool(info["ok"][0]) and np.isfinite(float(value))
    assert float(info["terms"]["contact"][0]) < 0.5  # in contact for most of the horizon
    for (n, i), ref in fd.items():
        ad = float(grad[n] if i is None else grad[n][i])
        assert abs(ref) > 1e-3, (n, i, ref)  # the check is not trivially 0 == 0
        assert abs(ad - ref) <= FD_RTOL * abs(ref), f"{n}[{i}]: autodiff {ad} vs FD {ref}"
    # Invariance: with theta = l_s = 0 (no vision frame released yet) h depends on alpha / C_m
    # only, so d/dlog C_m = -d/dlog alpha.
    np.testing.assert_allclose(float(grad["C_m"]), -float(grad["alpha"]), rtol=1e-6)


@pytest.mark.slow
def test_tuner_float32_gradient_matches_float64(grad_setup, grad_x64):
    scenes, keys, base, cfg = grad_setup
    _, value64, grad64, _, _ = grad_x64
    loss = tuning.make_loss_fn(tuning.train_model(), cfg, tuning.LossConfig(), base)
    theta = tuning.from_params(base, GRAD_NAMES)
    value, grad, _ = tuning.make_value_and_grad(loss)(theta, scenes, keys)
    assert value.dtype == jnp.float32
    np.testing.assert_allclose(float(value), float(value64), rtol=F32_VS_F64_RTOL)
    for n, i in CHECKED:
        g32 = float(grad[n] if i is None else grad[n][i])
        g64 = float(grad64[n] if i is None else grad64[n][i])
        assert abs(g32 - g64) <= F32_VS_F64_RTOL * abs(g64), f"{n}[{i}]: f32 {g32} vs f64 {g64}"
    assert math.isfinite(float(jnp.sum(grad["K_max_ee"])))


@pytest.mark.slow
def test_forward_mode_gradient_through_the_loop_equals_reverse_mode(grad_setup, grad_x64):
    """autodiff="forward" (jacfwd, no tape) through the whole float64 loop: the reverse-mode
    gradient that matches finite differences, to float64 rounding."""
    scenes, keys, base, cfg = grad_setup
    theta, value64, grad64, _, _ = grad_x64
    with jax.enable_x64(True):
        loss = tuning.make_loss_fn(
            tuning.train_model(), cfg, tuning.LossConfig(), _f64(base), _f64(paper_policy()),
            _rollout_x64,
        )  # fmt: skip
        est = tuning.EstimatorConfig(autodiff="forward")
        value, grad, info = tuning.make_value_and_grad(loss, estimator=est)(
            theta, _f64(scenes), keys
        )
    assert bool(info["ok"][0]) and float(value) == pytest.approx(float(value64), rel=1e-12)
    for n in GRAD_NAMES:
        np.testing.assert_allclose(np.asarray(grad[n]), np.asarray(grad64[n]), rtol=1e-8,
                                   atol=1e-10 * float(np.max(np.abs(grad64[n]))))  # fmt: skip


@pytest.mark.slow
def test_cmaes_contact_ensemble_through_the_real_loop(tmp_path: pathlib.Path):
    """Two generations of 4 candidates x 2 curvatures x 0.2 s under the smooth and MuJoCo
    contact with the exact law, one vmapped call per generation. At Table I each model's
    terms are its own reference (Table I under that model), the loss the mean of the models'
    relative losses, and a generation counts candidates x curvatures x models rollouts."""
    cfg = tuning.TunerConfig(
        method="cmaes", steps=2, n_train=2, duration_s=0.2, vision="oracle", population=4,
        contact=("smooth", "mujoco"), train_exact=True, n_heldout=0,
    )  # fmt: skip
    scenes, keys = tuning.training_data(cfg)
    refs = scenes[1]
    assert len(refs) == 2 and float(refs[0]["impact"][0]) != float(refs[1]["impact"][0])
    f = tuning.make_population_value(tuning.training_loss(cfg))
    table1 = tuning.from_params(controller.make_params(), cfg.names)
    loss, info = f(jax.tree.map(lambda v: v[None], table1), scenes, keys)
    per_model = []
    for j, (c, ref) in enumerate(zip(cfg.contacts, refs, strict=True)):
        terms = {t: info["terms"][f"{t}@{c}"][0] for t in tuning.LossConfig.TERMS}
        for t in tuning.LossConfig.TERMS:  # the same rollouts, two float32 programs
            np.testing.assert_allclose(
                terms[t], ref[t], rtol=CROSS_PROGRAM_RTOL, atol=1e-6, err_msg=f"{c} {t}"
            )
        other = refs[1 - j]["impact"]  # ... and not the other contact model's reference
        assert np.all(np.abs(terms["impact"] - other) > 5 * CROSS_PROGRAM_RTOL * np.abs(other)), c
        scored = tuning.loss.relative_terms(terms, ref)
        per_model.append(tuning.loss.weighted(scored, cfg.loss))
    np.testing.assert_allclose(info["loss"][0], np.mean(per_model, axis=0), rtol=1e-5)
    np.testing.assert_allclose(loss[0], np.mean(per_model), rtol=1e-5)
    # As a user runs it: tune builds its own data and population call (the same programs,
    # from the persistent compile cache).
    res = tuning.tune(cfg, tmp_path, progress=False)
    assert [h["step"] for h in res.history] == [0, 1]
    for h in res.history:
        assert len(h["pop_loss"]) == 4 and h["pop_n_ok"] == [2, 2, 2, 2]
        assert np.all(np.isfinite(h["pop_loss"])) and h["loss"] == min(h["pop_loss"])
    assert len(set(res.history[0]["pop_loss"])) == 4  # the candidates differ
    assert res.history[0]["rollouts"] == 4 * 2 * 2  # candidates x curvatures x models
    assert res.history[-1]["rollouts"] == 2 * 4 * 2 * 2
    assert {"impact@smooth", "impact@mujoco"} <= set(res.history[0]["terms"])
    doc = json.loads((tmp_path / "checkpoint" / "params.json").read_text())
    assert doc["step"] == 2 and doc["config"]["method"] == "cmaes"
    tuning.from_params(res.best_params, cfg.names)  # inside the box


@pytest.mark.slow
def test_heldout_in_the_reference_loop_matches_the_mjx_loop():
    """The C reference loop's held-out evaluation (transfer) against the MJX loop's on the
    same curvature, oracle vision, 0.6 s through the first contact: the same metrics within
    the two loops' agreement (tests/loop/test_reference_loop.py: float32 vs float64, and the
    contact's impact amplifies the difference)."""
    cfg = tuning.TunerConfig(n_heldout=1, eval_duration_s=0.6)
    cand = {"table1": controller.make_params()}
    mjx = tuning.heldout(cfg, cand, vision="oracle", contact="smooth")
    ref = tuning.heldout(cfg, cand, vision="oracle", contact="smooth", loop="reference")
    assert ref["loop"] == "reference" and ref["vision"] == "oracle"
    a, b = mjx["table1"]["per_env"][0], ref["table1"]["per_env"][0]
    # The same metrics; the MJX loop adds its passivity ledger's excess (the C reference
    # loop keeps no ledger).
    assert a.keys() - b.keys() == {"passivity_excess_j"} and b.keys() <= a.keys()
    assert a["passivity_excess_j"] == 0.0 and b["failed"] == 0.0
    for k in ("motion_mae_x_mm", "motion_mae_y_mm", "force_mae_n", "impact_peak_n"):
        assert abs(a[k] - b[k]) <= 0.05 * abs(a[k]) + 1e-3, (k, a[k], b[k])
    with pytest.raises(tuning.TuningError, match="loop"):
        tuning.heldout(cfg, cand, loop="c")
