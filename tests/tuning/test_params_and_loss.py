"""The tuner's parameters (log-space transform, bounds, loading tuned gains) and its loss
terms against a numpy reference, relative terms, goals and loss configuration."""

import dataclasses
import json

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
        torque=np.maximum(np.abs(t["tau_nm"]).max(0) / PANDA_TORQUE_LIMITS_NM
                          - (1 - cfg.torque_margin), 0).sum(),
    )  # fmt: skip


PANDA_TORQUE_LIMITS_NM = np.array([87.0, 87, 87, 87, 12, 12, 12])  # Franka's datasheet


@pytest.mark.parametrize("force_target", ["rho_frc", "f_d"])
def test_loss_terms_match_numpy_reference(force_target):
    rng = np.random.default_rng(SEED)
    tr = _synthetic_traj(rng)
    tr = dataclasses.replace(tr, tau_nm=6.0 * tr.tau_nm)  # the wrist joints past 12 N m
    params = controller.make_params()
    cfg = tuning.LossConfig(force_target=force_target, force_settled=2.0, impact=0.5, torque=2.0)
    got = jax.jit(lambda t: tuning.loss_terms(t, params, cfg))(tr)
    ref = _numpy_terms(tr, cfg, float(params.S_ti_min_j), float(params.S_tf_min_j))
    # the synthetic data exercises each term
    assert ref["tank"] > 0 and ref["alignment"] > 0 and ref["torque"] > 0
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
