"""Tests of the gain tuner: parameter transform, loss terms vs numpy, batch masking, resume,
the baseline, and (slow) the gradient of the full loss through the whole MJX loop against
central finite differences.

Gradient reference: float32 finite differences of the loop are useless in contact (the
float32 loss jumps by ~0.5 % between parameters 3e-3 apart in log space: rounding is
amplified by the contact dynamics; measured), so the reference is float64 central
differences (h = 1e-5) of the same loss, and the tuner's float32 gradient is compared with
the float64 gradient.
"""

import dataclasses
import itertools
import json
import math
import pathlib
import subprocess
import sys

import vaufic_jax  # noqa: F401  (first: XLA flags)

# isort: split

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vaufic_jax import controller, metrics, rollout, tuning
from vaufic_jax.policy import paper_policy

SEED = 0
ROUND_TRIP_RTOL = 1e-6  # float32 exp(log(v)): 2 roundings, exp amplifies log's by |log v| <= 9
LOSS_RTOL = (
    1e-5  # JAX float32 loss terms vs numpy float64: sums of 40 same-sign terms, 40 eps32 / 2
)
FD_RTOL = 1e-3  # float64 autodiff vs float64 central differences (measured ~1e-6)
FD_STEP = 1e-5  # log-space step of the float64 differences
# float32 vs float64 gradient: rounding amplified by the contact. Measured 0.1-0.3 % with the
# MuJoCo contact (AMD, 2026-12-13); with the smooth contact (the tuner's default since
# 2026-12-15) up to 3.2 % on d/d K_p,z (Intel Xeon): the stiff first impact at ~0.09 s, whose
# sensitivity to the pad's approach speed the 110 ms horizon ends inside of.
F32_VS_F64_RTOL = 0.05
GRAD_HORIZON_S = 0.2  # first contact at ~0.09 s: 110 ms of contact, before the first
# vision release (300 ms latency), so theta = l_s = 0
GRAD_NAMES = ("K_max_ee", "C_m", "alpha", "K_p")
# rho_align(0) = 0.5 so the monitor's gains act from the start (with Table I's 0 it stays
# ~1e-3 for a second and d loss / d C_m is ~1e-13).
GRAD_BASE = dict(rho_align_0=0.5)
CHECKED = (("C_m", None), ("alpha", None), ("K_max_ee", 0), ("K_p", 2))


# ------------------------------------------------------------------------------------------
# Parameter transform


def test_transform_round_trip_all_tunables():
    base = controller.make_params()
    names = tuple(tuning.BOUNDS)
    theta = tuning.from_params(base, names)
    back = tuning.to_params(theta, base)
    for n in names:
        np.testing.assert_allclose(getattr(back, n), getattr(base, n), rtol=ROUND_TRIP_RTOL)
    # untouched fields are the base's
    np.testing.assert_array_equal(back.rho_min, base.rho_min)


def test_transform_clips_to_bounds_and_projects():
    base = controller.make_params()
    theta = {n: v + 50.0 for n, v in tuning.from_params(base, tuning.BOUNDS).items()}
    hi = tuning.to_params(theta, base)
    low = tuning.to_params({n: v - 100.0 for n, v in theta.items()}, base)
    for n, (lo_b, hi_b) in tuning.BOUNDS.items():
        np.testing.assert_allclose(
            getattr(hi, n), np.broadcast_to(hi_b, np.shape(getattr(hi, n))), rtol=1e-5
        )
        np.testing.assert_allclose(
            getattr(low, n), np.broadcast_to(lo_b, np.shape(getattr(low, n))), rtol=1e-5
        )
    p = tuning.project(theta)
    assert all(np.array_equal(tuning.project(p)[n], p[n]) for n in p)  # idempotent
    # gradient: d value / d theta = value inside the box, 0 outside
    inside = tuning.from_params(base, ("C_m",))
    g_in = jax.grad(lambda t: tuning.to_params(t, base).C_m)(inside)["C_m"]
    g_out = jax.grad(lambda t: tuning.to_params(t, base).C_m)({"C_m": inside["C_m"] + 50})["C_m"]
    np.testing.assert_allclose(g_in, base.C_m, rtol=ROUND_TRIP_RTOL)
    assert float(g_out) == 0.0


def test_bad_names_and_out_of_bounds_values_raise():
    with pytest.raises(tuning.TuningError, match="tunable names"):
        tuning.check_names(("C_m", "rho_min"))
    with pytest.raises(tuning.TuningError, match="tunable names"):
        tuning.check_names(("C_m", "C_m"))
    with pytest.raises(tuning.TuningError, match="outside the tuner's bounds"):
        tuning.from_params(controller.make_params(C_m=20.0), ("C_m",))


def test_bounds_are_physical():
    lo, hi = (np.asarray(tuning.BOUNDS["K_max_ee"][i]) for i in (0, 1))
    np.testing.assert_array_equal(lo[:2], 50.0)
    np.testing.assert_array_equal(hi[:2], 5000.0)
    assert (lo[2], hi[2]) == (1.0, 500.0)
    np.testing.assert_array_equal(lo[3:], 10.0)
    np.testing.assert_array_equal(hi[3:], 1000.0)
    assert tuning.BOUNDS["C_m"] == (0.1, 10.0)
    for n in ("alpha", "xi", "gamma"):
        assert tuning.BOUNDS[n] == (1e-3, 100.0)
    assert tuning.BOUNDS["damping_ratio"] == (0.1, 10.0)
    # Table I lies inside the box
    tuning.from_params(controller.make_params(), tuple(tuning.BOUNDS))


# ------------------------------------------------------------------------------------------
# Loss


def _synthetic_traj(rng, n=40):
    """A Trajectory with random but plausible fields (only shapes matter to the loss)."""
    R = np.stack([np.linalg.qr(rng.standard_normal((3, 3)))[0] for _ in range(n)])
    R *= np.sign(np.linalg.det(R))[:, None, None]
    normal = rng.standard_normal((n, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    f_true = rng.normal(3.0, 5.0, (n, 6))
    f_true[:5, 2] = 0.0  # no contact at first
    fields = dict(
        t_s=0.009 + np.arange(n) * 0.05, q=rng.standard_normal((n, 7)),
        p_0_ee=rng.standard_normal((n, 3)) * 0.01, R_0_ee=R,
        p_0_d=rng.standard_normal((n, 3)) * 0.01, x_err_ee=rng.standard_normal((n, 6)),
        f_ext_ee=rng.normal(10.0, 5.0, (n, 6)), f_true_ee=f_true,
        f_d_ee=np.tile([0, 0, 15.0, 0, 0, 0], (n, 1)), rho_align=rng.uniform(0, 1, n),
        rho_frc=rng.uniform(0, 1, n), C=rng.uniform(0, 1, n), theta_rad=rng.uniform(0, 1, n),
        zeta=rng.uniform(0, 1, n), S_ti_j=rng.uniform(0.5, 3, n), S_tf_j=rng.uniform(0.8, 2, n),
        tau_nm=rng.standard_normal((n, 7)), surface_normal_0=normal,
        surface_height_m=rng.standard_normal(n), in_contact=f_true[:, 2] > 0.5,
        failed=np.asarray(False), fail_step=np.asarray(n),
    )  # fmt: skip
    return rollout.Trajectory(
        **{
            k: jnp.asarray(v, jnp.float32 if np.asarray(v).dtype.kind == "f" else None)
            for k, v in fields.items()
        }
    )


def _numpy_terms(tr, cfg, S_ti_min, S_tf_min):
    t = {k: np.asarray(v, np.float64) for k, v in vars(tr).items()}
    target = (
        t["rho_frc"] * t["f_d_ee"][:, 2] if cfg.force_target == "rho_frc" else t["f_d_ee"][:, 2]
    )
    force = np.mean((t["f_ext_ee"][:, 2] - target) ** 2)
    motion = np.mean(np.sum((1e3 * (t["p_0_ee"] - t["p_0_d"])) ** 2, axis=1))
    r, w, v, ts = 0.04, 2.0, -0.005, t["t_s"]  # the paper's policy, written out
    x_d = np.stack([r * np.sin(w * ts), r * (np.cos(w * ts) - 1) + v * ts], axis=1)
    k, dv = cfg.path_window, []
    for i in range(len(ts) - k):
        dp_ee = t["R_0_ee"][i].T @ (t["p_0_ee"][i + k] - t["p_0_ee"][i])
        dv.append(1e3 * (dp_ee[:2] - (x_d[i + k] - x_d[i])) / (ts[i + k] - ts[i]))
    path = np.mean(np.sum(np.square(dv), axis=1))
    c = t["in_contact"] > 0
    ang = np.arccos(np.clip(np.sum(t["R_0_ee"][:, :, 2] * -t["surface_normal_0"], 1), -1, 1))
    alignment = np.mean((2 * np.sin(ang[c] / 2) * 180 / np.pi) ** 2)  # = 2 (1 - cos) in deg^2
    first = np.argmax(c)
    lost = 1 / (
        1 + np.exp(-(cfg.contact_force_n - t["f_true_ee"][first:, 2]) / cfg.contact_width_n)
    )
    tank = np.mean(
        np.maximum(S_ti_min + cfg.tank_margin_j - t["S_ti_j"], 0) ** 2
        + np.maximum(S_tf_min + cfg.tank_margin_j - t["S_tf_j"], 0) ** 2
    )
    ts, f_true_z = t["t_s"], t["f_true_ee"][:, 2]
    t_first = ts[first] if c.any() else np.inf
    settled = ts >= t_first + cfg.settle_s
    window = (ts >= t_first) & (ts < t_first + cfg.settle_s)
    return dict(
        force=force, motion=motion, path=path, alignment=alignment, contact=lost.mean(), tank=tank,
        force_settled=np.mean((t["f_ext_ee"][settled, 2] - target[settled]) ** 2),
        force_true_settled=np.mean((f_true_z[settled] - target[settled]) ** 2),
        impact=f_true_z[window].max(),
    )  # fmt: skip


@pytest.mark.parametrize("force_target", ["rho_frc", "f_d"])
def test_loss_terms_match_numpy_reference(force_target):
    rng = np.random.default_rng(SEED)
    tr = _synthetic_traj(rng)
    params = controller.make_params()
    cfg = tuning.LossConfig(force_target=force_target, force_settled=2.0, impact=0.5)
    got = jax.jit(lambda t: tuning.loss_terms(t, params, cfg))(tr)
    ref = _numpy_terms(tr, cfg, float(params.S_ti_min_j), float(params.S_tf_min_j))
    assert ref["tank"] > 0 and ref["alignment"] > 0  # the synthetic data exercises each term
    assert 0 < np.sum(np.asarray(tr.t_s) >= np.asarray(tr.t_s)[5] + cfg.settle_s) < len(tr.t_s)
    for k in tuning.LossConfig.TERMS:
        np.testing.assert_allclose(float(got[k]), ref[k], rtol=LOSS_RTOL, err_msg=k)
    total = tuning.weighted(got, cfg)
    np.testing.assert_allclose(
        float(total), sum(getattr(cfg, k) * ref[k] for k in ref), rtol=LOSS_RTOL
    )


def test_settled_force_and_impact_terms_on_a_known_contact():
    """Contact from t = 0.5 s with a 40 N impact at 0.6 s, then 15 N true force against a
    15 N target, the observer reading 1 N high after 1.0 s (= first contact + 0.5 s)."""
    rng = np.random.default_rng(SEED)
    tr = _synthetic_traj(rng, n=60)  # t = 0.009 + 0.05 k
    t = np.asarray(tr.t_s)
    f_true = np.where(t >= 0.5, 15.0, 0.0)
    f_true[np.argmin(np.abs(t - 0.6))] = 40.0
    f_ext = np.where(t >= 1.0, 16.0, 5.0)
    tr = dataclasses.replace(
        tr,
        f_true_ee=jnp.zeros((60, 6)).at[:, 2].set(f_true),
        f_ext_ee=jnp.zeros((60, 6)).at[:, 2].set(f_ext),
        rho_frc=jnp.ones(60), in_contact=jnp.asarray(f_true > 0.5),
    )  # fmt: skip
    terms = tuning.loss_terms(tr, controller.make_params(), tuning.LossConfig())
    np.testing.assert_allclose(float(terms["force_settled"]), 1.0, rtol=1e-6)
    np.testing.assert_allclose(float(terms["force_true_settled"]), 0.0, atol=1e-6)
    np.testing.assert_allclose(float(terms["impact"]), 40.0, rtol=1e-6)
    g = jax.grad(lambda f: tuning.loss_terms(
        dataclasses.replace(tr, f_true_ee=tr.f_true_ee.at[:, 2].set(f)),
        controller.make_params(), tuning.LossConfig())["impact"])(jnp.asarray(f_true))  # fmt: skip
    assert float(jnp.sum(g)) == 1.0 and float(g[np.argmax(f_true)]) == 1.0  # the peak's
    # the default objective: the settled terms and the impact, not the whole-run force term
    d = tuning.LossConfig()
    assert d.force == 0 and min(d.force_settled, d.force_true_settled, d.impact) > 0


def test_settled_loss_terms_agree_with_the_batch_metrics():
    rng = np.random.default_rng(SEED)
    tr = _synthetic_traj(rng, n=80)
    cfg = tuning.LossConfig()
    terms = tuning.loss_terms(tr, controller.make_params(), cfg)
    m = metrics.trajectory_metrics(jax.tree.map(np.asarray, tr))  # the batch metrics' names
    np.testing.assert_allclose(m["force_rmse_settled_n"] ** 2, terms["force_settled"], rtol=1e-5)
    np.testing.assert_allclose(
        m["force_true_rmse_settled_n"] ** 2, terms["force_true_settled"], rtol=1e-5
    )
    np.testing.assert_allclose(m["impact_peak_n"], terms["impact"], rtol=1e-6)


def test_relative_terms_scale_each_curvature_by_table1():
    rng = np.random.default_rng(SEED)
    tr = _synthetic_traj(rng, n=80)
    terms = tuning.loss_terms(tr, controller.make_params(), tuning.LossConfig())
    rel = tuning.relative_terms(terms, terms)
    for t, v in rel.items():  # 1 where Table I's term is above its floor, else term / floor
        floor = tuning.RELATIVE_FLOORS.get(t)
        if floor is None:
            assert v == terms[t]
        else:
            np.testing.assert_allclose(v, terms[t] / max(float(terms[t]), floor), rtol=1e-6)
    half = {t: v / 2 for t, v in terms.items()}
    assert float(tuning.relative_terms(half, terms)["motion"]) == pytest.approx(0.5)
    preset = tuning.LossConfig.relative_preset()
    assert preset.relative and tuning.weighted(rel, preset) == pytest.approx(
        sum(getattr(preset, t) for t in tuning.RELATIVE_FLOORS if float(terms[t]) > 0)
        + sum(getattr(preset, t) * float(terms[t]) for t in ("contact", "tank")),
        rel=1e-5,
    )
    assert tuning.LossConfig().with_overrides("relative=1").relative
    assert not tuning.LossConfig().with_overrides("relative=false").relative
    with pytest.raises(tuning.TuningError, match="boolean"):
        tuning.LossConfig().with_overrides("relative=maybe")


def test_relative_loss_reads_its_reference_from_the_scene():
    """make_loss_fn's relative form takes (scene, Table I's terms) and divides by them; the
    reported terms stay absolute."""
    calls = {}

    def fake_rollout(params, scene, policy, key, model, config):
        calls["scene"] = scene
        return _synthetic_traj(np.random.default_rng(SEED), n=80)

    base = controller.make_params()
    theta = tuning.from_params(base, ("C_m",))
    absolute = tuning.make_loss_fn(None, None, tuning.LossConfig(), base, rollout_fn=fake_rollout)
    _, (terms, _) = absolute(theta, "scene", None)
    cfg = tuning.LossConfig.relative_preset()
    rel = tuning.make_loss_fn(None, None, cfg, base, rollout_fn=fake_rollout)
    twice = {t: 2 * v for t, v in terms.items()}
    val, (terms2, _) = rel(theta, ("scene", twice), None)
    assert calls["scene"] == "scene"
    for t in terms:
        np.testing.assert_allclose(terms2[t], terms[t], rtol=1e-6)
    expected = tuning.weighted(tuning.relative_terms(terms, twice), cfg)
    np.testing.assert_allclose(val, expected, rtol=1e-6)


def test_goals_compare_means_against_table1():
    def ev(**means):
        return {"summary": {k: {"mean": v} for k, v in means.items()}}

    keys = (*tuning.GOALS, *tuning.NO_LOWER)
    base = ev(**{k: 10.0 for k in keys})
    better = ev(**{k: (11.0 if k in tuning.NO_LOWER else 6.0) for k in keys})
    g = tuning.goals(base, better)
    assert g["all_met"] and g["force_rmse_settled_n"]["relative_change"] == pytest.approx(-0.4)
    worse = ev(**{**{k: 10.0 for k in keys}, "motion_mae_x_mm": 7.5})  # only -25 %
    g = tuning.goals(base, worse)
    assert not g["all_met"] and not g["motion_mae_x_mm"]["met"] and g["impact_peak_n"]["met"]


def test_path_term_zero_when_wiping_and_large_when_standing_still():
    """The path term (tool vs policy velocity) is what stops `motion` being gamed."""
    rng = np.random.default_rng(SEED)
    tr = _synthetic_traj(rng, n=200)
    c, s_ = np.cos(0.7), np.sin(0.7)  # a tool frame turned about the base z
    R = jnp.broadcast_to(jnp.asarray([[c, -s_, 0], [s_, c, 0], [0, 0, 1]]), tr.R_0_ee.shape)
    x_d = jax.vmap(paper_policy().motion_ee)(tr.t_s)[:, :3]
    cfg, params = tuning.LossConfig(), controller.make_params()
    term = jax.jit(lambda tr: tuning.loss_terms(tr, params, cfg)["path"])
    wiping = dataclasses.replace(tr, R_0_ee=R, p_0_ee=0.3 + x_d @ R[0].T)
    still = dataclasses.replace(wiping, p_0_ee=jnp.zeros_like(tr.p_0_ee))
    assert float(term(wiping)) < 1e-3
    assert 4000 < float(term(still)) < 7000  # ~ (r w)^2 = (80 mm/s)^2, less the chord
    with pytest.raises(tuning.TuningError, match="path_window"):
        tuning.LossConfig(path_window=0).validate()


def test_load_params_from_summary_and_checkpoint(tmp_path):
    tuned = {"K_max_ee": [1500.0, 900, 12, 300, 200, 250], "C_m": 1.2, "alpha": 0.5}
    config = {"names": ["K_max_ee", "C_m", "alpha"]}  # what the run tuned
    (tmp_path / "summary.json").write_text(json.dumps({"config": config, "tuned": tuned}))
    (tmp_path / "params.json").write_text(json.dumps({"config": config, "params": tuned}))
    for f in ("summary.json", "params.json"):
        p = tuning.load_params(tmp_path / f)
        np.testing.assert_allclose(p.K_max_ee, tuned["K_max_ee"])
        assert float(p.C_m) == pytest.approx(1.2) and float(p.xi) == float(
            controller.make_params().xi
        )
    # A file that misses a gain its run tuned (or, without a config, any of the default
    # names) is an error naming it, unless Table I's value is asked for.
    (tmp_path / "short.json").write_text(json.dumps({"tuned": tuned}))
    with pytest.raises(tuning.TuningError, match=r"short.json gives no value for xi, gamma, K_p"):
        tuning.load_params(tmp_path / "short.json")
    with pytest.raises(tuning.TuningError, match="no value for K_p, K_i, delta_c"):
        tuning.load_params(tmp_path / "short.json", fill=("xi", "gamma"))
    p = tuning.load_params(tmp_path / "short.json", fill=("all",))
    assert float(p.K_p[2]) == pytest.approx(controller.TABLE_I["K_p"][2])
    with pytest.raises(tuning.TuningError, match="not tunable"):
        tuning.load_params(tmp_path / "short.json", fill=("K_pp",))
    (tmp_path / "bad.json").write_text(json.dumps({"tuned": {"C_m": -1.0}, "config": config}))
    with pytest.raises(controller.InvalidParameterError, match=r"bad\.json: C_m must be > 0"):
        tuning.load_params(tmp_path / "bad.json", fill=("all",))
    (tmp_path / "other.json").write_text("{}")
    with pytest.raises(tuning.TuningError, match="neither"):
        tuning.load_params(tmp_path / "other.json")
    (tmp_path / "cut.json").write_text('{"tuned": {"C_m": 1.')  # a truncated file
    with pytest.raises(tuning.TuningError, match=r"cut\.json: cannot read gains"):
        tuning.load_params(tmp_path / "cut.json")
    with pytest.raises(tuning.TuningError, match=r"missing\.json: cannot read gains"):
        tuning.load_params(tmp_path / "missing.json")


def test_loss_config_from_cli_and_json():
    cfg = tuning.LossConfig().with_overrides("force=2, motion=0.5,force_target=f_d")
    assert (cfg.force, cfg.motion, cfg.force_target, cfg.tank) == (2.0, 0.5, "f_d", 10.0)
    assert tuning.LossConfig.from_dict({"alignment": 3}).alignment == 3.0
    cfg2 = tuning.TunerConfig(loss=cfg)
    assert tuning.TunerConfig.from_json(cfg2.to_json()) == cfg2
    with pytest.raises(tuning.TuningError, match="unknown loss settings"):
        tuning.LossConfig.from_dict({"forces": 1})
    with pytest.raises(tuning.TuningError, match="name=value"):
        tuning.LossConfig().with_overrides("force")
    with pytest.raises(tuning.TuningError, match=">= 0"):
        tuning.LossConfig().with_overrides("tank=-1")
    with pytest.raises(tuning.TuningError, match="force_target"):
        tuning.LossConfig(force_target="f_true").validate()
    with pytest.raises(tuning.TuningError, match="held-out seed"):
        tuning.TunerConfig(train_seed=3, heldout_seed=3).validate()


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
    carry, recs = jax.lax.scan(lambda c, _: block(c), carry, None, length=n_blocks)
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
    """One generation under the smooth and MuJoCo contact with the exact law: at Table I
    each model's terms are its own reference (Table I under that model), the loss the mean
    of the models' relative losses, and a generation counts candidates x curvatures x models
    rollouts."""
    cfg = tuning.TunerConfig(
        method="cmaes", steps=1, n_train=2, duration_s=0.3, vision="oracle", population=3,
        contact=("smooth", "mujoco"), train_exact=True, n_heldout=0,
    )  # fmt: skip
    scenes, keys = tuning.training_data(cfg)
    refs = scenes[1]
    assert len(refs) == 2 and float(refs[0]["impact"][0]) != float(refs[1]["impact"][0])
    f = tuning.make_population_value(tuning.training_loss(cfg))
    table1 = tuning.from_params(controller.make_params(), cfg.names)
    loss, info = f(jax.tree.map(lambda v: v[None], table1), scenes, keys)
    per_model = []
    for c, ref in zip(cfg.contacts, refs, strict=True):
        terms = {t: info["terms"][f"{t}@{c}"][0] for t in tuning.LossConfig.TERMS}
        for t in tuning.LossConfig.TERMS:  # float32, batched differently: rounding only
            np.testing.assert_allclose(terms[t], ref[t], rtol=1e-4, atol=1e-6, err_msg=f"{c} {t}")
        scored = tuning.loss.relative_terms(terms, ref)
        per_model.append(tuning.loss.weighted(scored, cfg.loss))
    np.testing.assert_allclose(info["loss"][0], np.mean(per_model, axis=0), rtol=1e-5)
    np.testing.assert_allclose(loss[0], np.mean(per_model), rtol=1e-5)
    res = tuning.tune(cfg, tmp_path, progress=False, population_value=f, data=(scenes, keys))
    assert res.history[0]["pop_n_ok"] == [2, 2, 2]
    assert res.history[0]["rollouts"] == 3 * 2 * 2  # candidates x curvatures x models
    assert {"impact@smooth", "impact@mujoco"} <= set(res.history[0]["terms"])


@pytest.mark.slow
def test_cmaes_real_loop_end_to_end(tmp_path: pathlib.Path):
    """Two generations of 4 candidates x 2 curvatures x 0.2 s through the training loop, in
    one vmapped call per generation (the compile is most of the ~1 min)."""
    cfg = tuning.TunerConfig(
        method="cmaes", steps=2, n_train=2, duration_s=0.2, vision="oracle", population=4
    )
    res = tuning.tune(cfg, tmp_path, progress=False)
    assert [h["step"] for h in res.history] == [0, 1]
    for h in res.history:
        assert len(h["pop_loss"]) == 4 and h["pop_n_ok"] == [2, 2, 2, 2]
        assert np.all(np.isfinite(h["pop_loss"])) and h["loss"] == min(h["pop_loss"])
    assert res.history[-1]["rollouts"] == 2 * 4 * 2
    assert len(set(res.history[0]["pop_loss"])) == 4  # the candidates differ
    doc = json.loads((tmp_path / "checkpoint" / "params.json").read_text())
    assert doc["step"] == 2 and doc["config"]["method"] == "cmaes"
    tuning.from_params(res.best_params, cfg.names)  # inside the box


def test_optimize_gains_quick_defaults_and_overrides():
    from vaufic_jax.commands import tune as mod

    cfg, _ = mod.parse_config(["--out", "/tmp/x", "--quick", "--steps", "7"])
    assert (cfg.n_train, cfg.duration_s, cfg.n_heldout, cfg.steps) == (2, 3.0, 2, 7)
    cfg, _ = mod.parse_config(
        ["--out", "/tmp/x", "--method", "cmaes", "--estimator", "alpha_order"]
    )
    assert cfg == tuning.TunerConfig(
        method="cmaes", estimator=tuning.EstimatorConfig(name="alpha_order")
    )
    cfg, _ = mod.parse_config(["--out", "/tmp/x", "--tune-damping", "--no-force-gains"])
    assert cfg.names == tuning.DEFAULT_NAMES + tuning.DAMPING_NAMES
    # a start without damping ratios (an earlier run's gains) starts them at Table I
    cfg = tuning.TunerConfig(names=cfg.names, start={"C_m": 1.5})
    np.testing.assert_allclose(
        np.exp(cfg.start_theta()["damping_ratio"]), controller.TABLE_I["damping_ratio"], rtol=1e-6
    )


def _front_script():
    """tuning/front.py as a module (a script, not part of the package)."""
    import importlib.util

    path = pathlib.Path(__file__).resolve().parents[2] / "tuning" / "front.py"
    spec = importlib.util.spec_from_file_location("front", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_front_tabulates_each_runs_changes_and_weights(tmp_path: pathlib.Path):
    mod = _front_script()
    keys = (*tuning.GOALS, *tuning.NO_LOWER)

    def ev(scale):  # two curvatures; tuned = Table I x scale on every metric
        envs = [{k: v for k in keys} for v in (1.0, 3.0)]
        tuned = [{k: x * scale for k, x in e.items()} for e in envs]
        a = {"per_env": envs, "summary": {k: {"mean": 2.0} for k in keys}}
        b = {"per_env": tuned, "summary": {k: {"mean": 2.0 * scale} for k in keys}}
        return {"loop": "mjx", "contact": "smooth", "vision": "jax",
                "goals": tuning.goals(a, b), "tuned_minus_table1": tuning.paired(a, b)}  # fmt: skip

    def summary(scale, weights):
        loss = dataclasses.asdict(tuning.LossConfig.relative_preset().with_overrides(weights))
        return {"config": {"loss": loss, "method": "adam"}, "train": {"loss": [5.5, 4.0]},
                "heldout": ev(scale), "transfer": {"mujoco": {**ev(scale), "contact": "mujoco"}}}  # fmt: skip

    out = mod.front({"a": summary(0.6, ""), "b": summary(1.1, "impact=3")})
    assert list(out["evaluations"]) == ["mjx loop, smooth contact, jax vision",
                                        "mjx loop, mujoco contact, jax vision"]  # fmt: skip
    assert out["runs"]["a"]["weights"] == "preset weights"
    assert out["runs"]["b"]["weights"] == "impact=3"
    held = out["evaluations"]["mjx loop, smooth contact, jax vision"]
    assert held["a"]["force_rmse_settled_n"] == {
        "relative_change": pytest.approx(-0.4), "table1": 2.0, "tuned": pytest.approx(1.2),
        "goal": -0.3, "met": True, "n_better": 2, "n": 2,
    }  # fmt: skip
    assert held["b"]["motion_mae_x_mm"]["n_better"] == 0 and not held["b"]["impact_peak_n"]["met"]
    assert held["b"]["tank_force_min_j"]["n_better"] == 2  # higher is better for the tanks
    table = mod.markdown(out)
    assert "| settled force RMSE, observer | -30 % | -40 % (2/2) | +10 % (0/2) |" in table


def test_front_rebases_runs_on_another_runs_table1():
    """--baseline: a run measured against another run's Table I (e.g. the paper's law for a
    run with an option outside it); its own Table I is ignored, a transfer the baseline
    lacks is dropped, and other held-out curvatures are refused."""
    mod = _front_script()
    keys = (*tuning.GOALS, *tuning.NO_LOWER)

    def cand(values):  # an `evaluate` output over two curvatures
        return {"per_env": [{k: v for k in keys} for v in values],
                "summary": {k: {"mean": sum(values) / len(values)} for k in keys}}  # fmt: skip

    def ev(table1, tuned, kinds=("flat", "bump")):
        return {"loop": "mjx", "contact": "smooth", "vision": "jax", "kinds": list(kinds),
                "table1": cand(table1), "tuned": cand(tuned),
                "goals": tuning.goals(cand(table1), cand(tuned)),
                "tuned_minus_table1": tuning.paired(cand(table1), cand(tuned))}  # fmt: skip

    loss = dataclasses.asdict(tuning.LossConfig.relative_preset())
    run = {"config": {"loss": loss, "method": "cmaes", "damp_velocity_error": True},
           "train": {"loss": [5.0, 3.0]}, "heldout": ev((1.0, 1.0), (1.0, 2.0)),
           "transfer": {"mujoco": ev((1.0, 1.0), (3.0, 3.0))}}  # fmt: skip
    base = {"heldout": ev((2.0, 4.0), (2.0, 4.0)), "transfer": {}}
    rebased = mod.rebase(run, base)
    assert rebased["transfer"] == {} and run["transfer"]  # the input is left as it was
    g = rebased["heldout"]["goals"]["motion_mae_x_mm"]
    assert g["table1"] == 3.0 and g["relative_change"] == pytest.approx(-0.5)
    assert rebased["heldout"]["tuned_minus_table1"]["motion_mae_x_mm"]["n_lower"] == 2
    out = mod.front({"vd": rebased})
    assert out["runs"]["vd"]["law"] == "velocity-error damping"
    with pytest.raises(ValueError, match="held-out curvatures"):
        mod.rebase(run, {"heldout": ev((2.0, 4.0), (2.0, 4.0), kinds=("step", "dip"))})
    zero = ev((0.0, 0.0), (0.0, 0.002))  # Table I never loses contact, the tuned gains do
    c = mod.evaluation_changes(zero)["contact_loss_fraction"]
    assert c["relative_change"] is None and mod._cell(c) == "0 -> 0.001"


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


def _add_transfer(args):
    script = pathlib.Path(__file__).resolve().parents[2] / "tuning" / "add_transfer.py"
    return subprocess.run(
        [sys.executable, str(script), *args], capture_output=True, text=True, timeout=600
    )


def _tiny_run(path: pathlib.Path, C_m: float = 1.2) -> pathlib.Path:
    """An optimize_gains.py folder whose summary has what add_transfer.py reads: one held-out
    curvature of 0.3 s, tuned gains, and a transfer to keep."""
    cfg = tuning.TunerConfig(n_heldout=1, eval_duration_s=0.3, vision="oracle")
    path.mkdir()
    tuned = {**tuning.params_json(controller.make_params(), cfg.names), "C_m": C_m}  # every gain
    summary = {"config": cfg.to_json(), "tuned": tuned, "transfer": {"kept": {}}}
    (path / "summary.json").write_text(json.dumps(summary))
    return path


def test_add_transfer_refuses_bad_runs_and_contacts_before_evaluating(tmp_path):
    run = _tiny_run(tmp_path / "run")
    before = (run / "summary.json").read_text()
    for args, msg in (
        ([str(run)], "give --contact"),
        (["--contact", "rigid", str(run)], "rigid"),
        (["--contact", "smooth", str(run), str(tmp_path / "none")], "none/summary.json"),
        (["--contact", "smooth", str(run), str(_tiny_run(tmp_path / "bad", C_m=-1.0))], "bad"),
    ):
        out = _add_transfer(args)
        assert out.returncode == 2 and msg in out.stderr, out.stderr
    assert (run / "summary.json").read_text() == before  # nothing evaluated or written


@pytest.mark.slow
def test_add_transfer_adds_entries_and_keeps_the_rest(tmp_path):
    run = _tiny_run(tmp_path / "run")
    out = _add_transfer(["--contact", "mujoco_analytic", str(run)])
    assert out.returncode == 0, out.stderr
    s = json.loads((run / "summary.json").read_text())
    assert set(s["transfer"]) == {"kept", "mujoco_analytic"}
    entry = s["transfer"]["mujoco_analytic"]
    assert entry["contact"] == "mujoco_analytic" and entry["loop"] == "mjx"
    assert entry["machine"]["cores"] >= 1
    assert set(tuning.GOALS) <= set(entry["goals"])
    assert entry["table1"]["summary"]["impact_peak_n"]["mean"] > 0  # it touched the surface
    assert s["tuned"]["C_m"] == pytest.approx(1.2) and s["config"]["n_heldout"] == 1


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
    assert a.keys() == b.keys() and b["failed"] == 0.0
    for k in ("motion_mae_x_mm", "motion_mae_y_mm", "force_mae_n", "impact_peak_n"):
        assert abs(a[k] - b[k]) <= 0.05 * abs(a[k]) + 1e-3, (k, a[k], b[k])
    with pytest.raises(tuning.TuningError, match="loop"):
        tuning.heldout(cfg, cand, loop="c")
