"""The gradient estimators (vaufic_jax.tuning.gradients) against exact answers.

Smooth: f = 1/2 theta^T A theta + b^T theta + c sum sin(theta), whose Gaussian smoothing
F(theta) = E f(theta + sigma w), w ~ N(0, I), has the exact gradient
A theta + b + c cos(theta) exp(-sigma^2 / 2) (the quadratic's gradient is unchanged, sin
is damped). Step: f = H(theta_0), F = Phi(theta_0 / sigma), dF/dtheta_0 = phi(theta_0 /
sigma) / sigma, and the first-order gradient is 0 wherever it exists.

Tolerances are derived from the estimators' sampling spread, at K_SIGMA standard errors
(the keys are fixed, so each check is deterministic; the margin only has to hold for the
one draw, on any CPU: the threefry draws are integer arithmetic, and everything is
float64):
  randomized smoothing: grad f(theta + sigma w) - grad F = sigma A w + c (cos(theta +
    sigma w) - E cos) has per-component std <= sigma sqrt(sum_j A_ij^2 + c^2), so the mean
    of K has standard error sigma sqrt(sum_j A_ij^2 + c^2) / sqrt(K);
  zeroth order: (f(theta + sigma w) - f(theta)) w_j / sigma = (g^T w) w_j + O(sigma), whose
    variance is |g|^2 + g_j^2 (Gaussian fourth moments), so the standard error is
    sqrt(|g|^2 + g_j^2) / sqrt(K), inflated by ZO_MARGIN for the O(sigma) terms; for the
    step |sample_j| <= |w_j| / sigma, so the standard error is at most 1 / (sigma sqrt(K)).
"""

import math

import vaufic_jax  # noqa: F401  (first: XLA flags)

# isort: split

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vaufic_jax import tuning

K_SIGMA = 5.0
ZO_MARGIN = 1.2
SIGMA = 0.05
K = 20_000  # samples: cheap for analytic functions, tight bounds
FD_STEP = 1e-6
FD_RTOL = 1e-7  # float64 central differences of a smooth function

A = np.array([[2.0, 0.5, 0.0, 0.1], [0.5, 1.0, 0.3, 0.0], [0.0, 0.3, 3.0, 0.2],
              [0.1, 0.0, 0.2, 0.5]])  # fmt: skip
B = np.array([0.3, -1.0, 0.5, 2.0])
C = 0.7
THETA = {"x": np.array([0.2, -0.4, 0.9]), "y": np.array(1.3)}  # flattened: 4 entries


def _flat(theta):
    return jnp.concatenate([jnp.ravel(theta["x"]), jnp.ravel(theta["y"])])


def _smooth(theta):
    t = _flat(theta)
    val = 0.5 * t @ jnp.asarray(A) @ t + jnp.asarray(B) @ t + C * jnp.sum(jnp.sin(t))
    return val, {"val": val}


def _smoothed_grad(t):
    return A @ t + B + C * np.cos(t) * math.exp(-(SIGMA**2) / 2)


def _step(theta):
    val = jnp.where(_flat(theta)[0] > 0.0, 1.0, 0.0) + 0.0 * jnp.sum(_flat(theta))
    return val, {}


def _theta64():
    return {k: jnp.asarray(v, jnp.float64) for k, v in THETA.items()}


def _run(name, f, theta, **kw):
    cfg = tuning.EstimatorConfig(name=name, samples=K, sigma=SIGMA, **kw).validate()
    return tuning.ESTIMATOR_FNS[name](f, theta, jax.random.PRNGKey(3), cfg)


@pytest.mark.parametrize("autodiff", tuning.gradients.AUTODIFF)
@pytest.mark.parametrize("name", ["first_order", "truncated"])
def test_first_order_is_the_exact_gradient_and_matches_finite_differences(name, autodiff):
    with jax.enable_x64(True):
        theta = _theta64()
        est = _run(name, _smooth, theta, autodiff=autodiff)
        g = np.asarray(_flat(est.grad))
        t = np.asarray(_flat(theta))
        exact = A @ t + B + C * np.cos(t)
        np.testing.assert_allclose(g, exact, rtol=1e-12)
        f = lambda v: float(_smooth({"x": v[:3], "y": v[3]})[0])  # noqa: E731
        fd = [(f(t + FD_STEP * e) - f(t - FD_STEP * e)) / (2 * FD_STEP) for e in np.eye(4)]
        np.testing.assert_allclose(g, fd, rtol=FD_RTOL)
        assert est.n_rollouts == 1 and float(est.value) == pytest.approx(f(t), rel=1e-14)


def test_randomized_smoothing_gives_the_smoothed_gradient():
    with jax.enable_x64(True):
        theta = _theta64()
        est = _run("randomized_smoothing", _smooth, theta)
        t = np.asarray(_flat(theta))
        se = SIGMA * np.sqrt(np.sum(A**2, axis=1) + C**2) / math.sqrt(K)
        err = np.abs(np.asarray(_flat(est.grad)) - _smoothed_grad(t))
        assert np.all(err <= K_SIGMA * se), (err, se)
        assert est.n_rollouts == K + 1 and int(est.info["kept"]) == K
        assert float(est.value) == pytest.approx(float(_smooth(theta)[0]), rel=1e-14)


def test_forward_mode_samples_match_reverse_mode():
    """randomized_smoothing / alpha_order with autodiff="forward": the same estimate as
    reverse mode from the same samples (only how each sample's gradient is taken differs)."""
    with jax.enable_x64(True):
        theta = _theta64()
        for name in ("randomized_smoothing", "alpha_order"):
            rev = _run(name, _smooth, theta, autodiff="reverse")
            fwd = _run(name, _smooth, theta, autodiff="forward")
            np.testing.assert_allclose(_flat(fwd.grad), _flat(rev.grad), rtol=1e-12)
            assert float(fwd.value) == float(rev.value)
    with pytest.raises(tuning.TuningError, match="autodiff"):
        tuning.EstimatorConfig(autodiff="central").validate()


def test_auto_autodiff_takes_forward_mode_on_a_gpu_or_for_few_parameters():
    r = tuning.gradients.resolve_autodiff
    n = tuning.gradients.FORWARD_MAX_PARAMS_CPU
    assert r("auto", n, "cpu") == "forward" and r("auto", n + 1, "cpu") == "reverse"
    assert r("auto", 23, "gpu") == "forward" and r("reverse", 2, "gpu") == "reverse"
    assert r("forward", 100, "cpu") == "forward"


def test_zeroth_order_gives_the_smoothed_gradient():
    with jax.enable_x64(True):
        theta = _theta64()
        est = _run("zeroth_order", _smooth, theta)
        g_ref = _smoothed_grad(np.asarray(_flat(theta)))
        se = ZO_MARGIN * np.sqrt(np.sum(g_ref**2) + g_ref**2) / math.sqrt(K)
        err = np.abs(np.asarray(_flat(est.grad)) - g_ref)
        assert np.all(err <= K_SIGMA * se), (err, se)


def test_alpha_order_prefers_first_order_on_a_smooth_function():
    with jax.enable_x64(True):
        theta = _theta64()
        est = _run("alpha_order", _smooth, theta)
        g_ref = _smoothed_grad(np.asarray(_flat(theta)))
        # the first-order samples spread ~sigma |A|, the zeroth-order ones ~|g|: alpha* ~ 1
        assert float(est.info["alpha"]) > 0.99
        se = SIGMA * np.sqrt(np.sum(A**2, axis=1) + C**2) / math.sqrt(K)
        se_zo = ZO_MARGIN * np.sqrt(np.sum(g_ref**2) + g_ref**2) / math.sqrt(K)
        a = float(est.info["alpha"])
        err = np.abs(np.asarray(_flat(est.grad)) - g_ref)
        assert np.all(err <= K_SIGMA * (a * se + (1 - a) * se_zo))


def test_on_a_step_first_order_sees_nothing_zeroth_order_the_smoothed_slope():
    """Randomized smoothing averages first-order gradients, which are 0 on both sides of a
    jump, so it is blind to the step too (Suh et al. 2022's 'empirical bias'); the
    zeroth-order estimate and the alpha-order blend see the smoothed slope."""
    with jax.enable_x64(True):
        theta = {"x": jnp.asarray([0.5 * SIGMA, 0.0, 0.0]), "y": jnp.asarray(0.0)}
        slope = math.exp(-0.125) / math.sqrt(2 * math.pi) / SIGMA  # phi(0.5) / sigma
        for name in ("first_order", "randomized_smoothing"):
            assert np.all(np.asarray(_flat(_run(name, _step, theta).grad)) == 0.0), name
        zo = np.asarray(_flat(_run("zeroth_order", _step, theta).grad))
        se = 1.0 / (SIGMA * math.sqrt(K))
        assert abs(zo[0] - slope) <= K_SIGMA * se and np.all(np.abs(zo[1:]) <= K_SIGMA * se)
        # alpha-order: the blend stays within gamma of the zeroth-order estimate
        est = _run("alpha_order", _step, theta)
        ao, info = np.asarray(_flat(est.grad)), est.info
        assert 0.0 <= float(info["alpha"]) < 1.0
        assert np.linalg.norm(ao - zo) <= float(info["gamma"]) * (1 + 1e-9)
        assert ao[0] > 0.5 * slope
        # with no bias tolerated, alpha = 0: exactly the zeroth-order estimate
        exact = _run("alpha_order", _step, theta, bias_tol=0.0)
        assert float(exact.info["alpha"]) == 0.0
        np.testing.assert_array_equal(np.asarray(_flat(exact.grad)), zo)


def test_blend_alpha_is_the_variance_optimum_when_the_constraint_is_slack():
    with jax.enable_x64(True):
        rng = np.random.default_rng(0)
        fo = jnp.asarray(1.0 + 0.1 * rng.standard_normal((4000, 3)))
        zo = jnp.asarray(1.0 + 0.3 * rng.standard_normal((4000, 3)))
        kept = jnp.ones(4000, bool)
        cfg = tuning.EstimatorConfig(name="alpha_order", bias_tol=1.0)
        alpha, info = tuning.blend_alpha(fo, zo, kept, cfg)
        v1, v0 = np.sum(np.var(fo, axis=0, ddof=1)), np.sum(np.var(zo, axis=0, ddof=1))
        np.testing.assert_allclose(float(alpha), v0 / (v0 + v1), rtol=1e-12)
        assert float(info["eps"]) < float(info["gamma"])


def test_failed_samples_are_left_out():
    """A sample whose rollout fails (non-finite value) drops out of the means."""
    with jax.enable_x64(True):
        theta = _theta64()

        def f(th):
            val, aux = _smooth(th)
            return jnp.where(_flat(th)[0] > 0.2 + SIGMA, jnp.nan, val), aux

        est = _run("randomized_smoothing", f, theta)
        kept = int(est.info["kept"])
        assert 0.8 * K < kept < 0.9 * K  # P(w_0 > 1) = 0.16
        assert np.all(np.isfinite(np.asarray(_flat(est.grad))))


def test_batch_estimator_runs_per_environment_with_its_own_noise():
    """make_value_and_grad with a sampled estimator: K copies per environment, the
    estimator's key folded with the environment index, the batch combined as before."""

    def loss(theta, scene, key):
        target, bad = scene
        val = jnp.sum((theta["C_m"] - target) ** 2) + jnp.sum(theta["K_max_ee"] ** 2)
        return val, ({t: val for t in tuning.LossConfig.TERMS}, bad > 0.5)

    est = tuning.EstimatorConfig(name="randomized_smoothing", samples=8, sigma=0.1)
    f = tuning.make_value_and_grad(loss, aggregate="mean", estimator=est)
    theta = {"C_m": jnp.asarray(0.0), "K_max_ee": jnp.zeros(6)}
    scenes = (jnp.array([1.0, 1.0, 3.0]), jnp.array([0.0, 0.0, 1.0]))  # third env failed
    keys = jnp.zeros((3, 2), jnp.uint32)
    loss_v, grad, info = f(theta, scenes, keys, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(info["ok"], [True, True, False])
    np.testing.assert_allclose(loss_v, 1.0, rtol=1e-6)
    assert float(grad["C_m"]) == pytest.approx(-2.0, abs=4 * 2 * 0.1 / math.sqrt(8))
    _, grad2, _ = f(theta, scenes, keys, jax.random.PRNGKey(0))
    assert float(grad2["C_m"]) == float(grad["C_m"])  # deterministic given the key
    per_env = tuning.make_env_value_and_grad(loss, est)(theta, scenes, keys, jax.random.PRNGKey(0))
    g = np.asarray(per_env[2]["C_m"])
    assert g[0] != g[1]  # the same scene, different noise per environment
    with pytest.raises(tuning.TuningError, match="estimator"):
        tuning.EstimatorConfig(name="reinforce").validate()
