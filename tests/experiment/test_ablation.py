"""The ablation study's paired statistics (vaufic_jax.ablation), on synthetic rows."""

import math

import numpy as np
import pytest

from vaufic_jax import ablation


def _rows(values, *, kind="flat", failed=(), setup_failed=(), success=None):
    return [
        dict(
            index=i,
            kind=kind,
            force_true_rmse_settled_n=float(v),
            failed=i in failed,
            setup_failed=i in setup_failed,
            success=(True if success is None else bool(success[i])),
        )
        for i, v in enumerate(values)
    ]


def test_paired_difference_is_per_environment():
    """A shift that is small against the spread over environments but the same in each is
    found by pairing: d = +0.1 everywhere, so the CI is +0.1 exactly."""
    rng = np.random.default_rng(0)
    base = rng.normal(5.0, 2.0, 300)
    d = ablation.paired_difference(_rows(base), _rows(base + 0.1), "force_true_rmse_settled_n")
    assert d.n == 300 and d.verdict == "worse"
    assert d.mean == pytest.approx(0.1) and d.ci_low == pytest.approx(0.1)
    assert d.ci_high == pytest.approx(0.1) and d.n_worse == 300 and d.n_better == 0
    assert d.base_mean == pytest.approx(base.mean())
    # A shift within the metric's resolution (0.05 N) is no change, however certain.
    tiny = ablation.paired_difference(_rows(base), _rows(base + 1e-3), "force_true_rmse_settled_n")
    assert tiny.ci_low > 0 and tiny.verdict == "no change"


def test_confidence_interval_covers_the_true_mean_and_decides():
    """Noisy differences with mean 0: the 95 % bootstrap interval contains 0 in about 95 % of
    200 independent studies (binomial: 190 +- 3 sd is 181..199); with mean 0.5 sd, n = 256,
    the interval excludes 0 (the mean is 8 standard errors away)."""
    rng = np.random.default_rng(1)
    covered = 0
    for k in range(200):
        base = rng.normal(0, 1, 64)
        other = base + rng.normal(0, 1, 64)
        d = ablation.paired_difference(
            _rows(base), _rows(other), "force_true_rmse_settled_n", n_boot=500, seed=k
        )
        covered += d.ci_low <= 0 <= d.ci_high
    assert 175 <= covered <= 200, covered
    base = rng.normal(0, 1, 256)
    d = ablation.paired_difference(
        _rows(base), _rows(base + rng.normal(0.5, 1, 256)), "force_true_rmse_settled_n"
    )
    assert d.verdict == "worse" and d.ci_low > 0.25


def test_only_environments_both_ran_are_paired():
    base = _rows([1.0, 2.0, 3.0, math.nan, 5.0], failed={1})
    other = _rows([2.0, 9.0, 4.0, 1.0, 5.0], setup_failed={4})
    d = ablation.paired_difference(base, other, "force_true_rmse_settled_n")
    assert d.n == 2 and d.mean == pytest.approx(1.0)  # indices 0 and 2
    # Failure counts every environment that ran, failed loop or not.
    f = ablation.paired_difference(
        _rows([0] * 4, success=[1, 1, 0, 1], failed={2}),
        _rows([0] * 4, success=[0, 1, 0, 1]),
        "failure",
    )
    assert f.n == 4 and f.mean == pytest.approx(0.25) and f.n_worse == 1


def test_compare_groups_and_markdown():
    base = _rows([1.0] * 10, kind="flat") + [
        dict(r, index=r["index"] + 10) for r in _rows([1.0] * 10, kind="step")
    ]
    other = [dict(r) for r in base]
    for r in other:
        if r["kind"] == "step":
            r["force_true_rmse_settled_n"] = 2.0
    table = ablation.compare(
        {"va_ufic": base, "no_tanks": other}, metrics=("force_true_rmse_settled_n",),
        group_by="kind", n_boot=200,
    )  # fmt: skip
    assert set(table) == {"all", "flat", "step"}
    assert table["flat"]["no_tanks"]["force_true_rmse_settled_n"].verdict == "no change"
    assert table["step"]["no_tanks"]["force_true_rmse_settled_n"].mean == pytest.approx(1.0)
    md = ablation.markdown(table, "step")
    assert "no_tanks" in md and "**worse**" in md
    js = ablation.to_json(table)
    assert js["step"]["no_tanks"]["force_true_rmse_settled_n"]["verdict"] == "worse"


def test_unknown_variants_are_clear_errors():
    with pytest.raises(ablation.AblationError, match="unknown ablations"):
        ablation.variants(("no_tanks", "no_brain"))
    with pytest.raises(ablation.AblationError, match="no base"):
        ablation.compare({"no_tanks": []})
    assert list(ablation.variants(("no_tanks",))) == ["va_ufic", "no_tanks"]


def test_bootstrap_mean_ci_is_the_paired_differences():
    """The paired difference's CI is `bootstrap_mean_ci` of the differences (one code path)."""
    rng = np.random.default_rng(4)
    base = rng.normal(3.0, 1.0, 50)
    other = base + rng.normal(0.2, 0.5, 50)
    d = ablation.paired_difference(_rows(base), _rows(other), "force_true_rmse_settled_n")
    mean, lo, hi = ablation.bootstrap_mean_ci(other - base)
    assert (d.mean, d.ci_low, d.ci_high) == pytest.approx((mean, lo, hi), rel=1e-12)
    assert all(math.isnan(x) for x in ablation.bootstrap_mean_ci(np.zeros(0)))
    assert ablation.bootstrap_mean_ci(np.asarray([2.5])) == (2.5, 2.5, 2.5)


def test_compare_params_pairs_the_same_environments(monkeypatch):
    """compare_params runs one BatchConfig twice, only `params` replaced, and pairs the rows
    by environment: here the rows' metric is a function of the gains (K_p z) and of the
    environment, so d = 0.5 exactly on every environment and kind."""
    from vaufic_jax import batch, controller

    seen = {}

    def fake_run_variants(configs, progress=True):
        for name, cfg in configs.items():
            seen[name] = cfg
        out = {}
        for name, cfg in configs.items():
            kp = float(cfg.params.K_p[2])
            out[name] = [dict(r, force_true_rmse_settled_n=i + kp) for i, r in
                         enumerate(_rows(np.zeros(6), kind="flat"))]  # fmt: skip
            for r in out[name][3:]:
                r["kind"] = "step"
        return out

    monkeypatch.setattr(ablation, "run_variants", fake_run_variants)
    cfg = batch.BatchConfig(n=6, vision="oracle", duration_s=0.05)
    a = controller.make_params()
    b = controller.make_params(K_p=[0.6, 0.6, 1.1, 0.6, 0.6, 0.6])
    res = ablation.compare_params(a, b, cfg, names=("table1", "tuned"), n_boot=200,
                                  metrics=("force_true_rmse_settled_n",))  # fmt: skip
    assert seen["table1"].params is a and seen["tuned"].params is b
    assert dataclasses_equal_but_params(seen["table1"], seen["tuned"])
    assert set(res.table) == {"all", "flat", "step"}
    for g in res.table:
        d = res.table[g]["tuned"]["force_true_rmse_settled_n"]
        assert d.mean == pytest.approx(0.5) and d.ci_low == pytest.approx(0.5)
        assert d.verdict == "worse"
    assert res.table["all"]["tuned"]["force_true_rmse_settled_n"].n == 6
    assert "tuned - table1" in res.markdown() and "**worse**" in res.markdown("step")
    with pytest.raises(controller.InvalidParameterError, match="compare_params"):
        ablation.compare_params({"C_m": 1.0}, b, cfg)
    with pytest.raises(ablation.AblationError, match="two distinct names"):
        ablation.compare_params(a, b, cfg, names=("x", "x"))


def dataclasses_equal_but_params(c1, c2) -> bool:
    import dataclasses

    return all(
        getattr(c1, f.name) == getattr(c2, f.name)
        for f in dataclasses.fields(c1)
        if f.name != "params"
    )


@pytest.mark.slow
def test_compare_params_end_to_end():
    """A real (short) batch: the same gains twice give d = 0 on every environment (the
    same program on the same environments), rows in the stratified kinds."""
    from vaufic_jax import batch, controller

    cfg = batch.BatchConfig(n=2, vision="oracle", duration_s=0.1, kinds=("flat", "bump"),
                            stratify=True)  # fmt: skip
    a = controller.make_params()
    res = ablation.compare_params(a, controller.make_params(), cfg, n_boot=100)
    for m in ("failure", "contact_loss_fraction"):  # defined for every run environment
        d = res.table["all"]["b"][m]
        assert d.n == 2 and d.mean == 0.0 and d.verdict == "no change"
    assert [r["kind"] for r in res.rows["a"]] == ["flat", "bump"]
    assert set(res.table) == {"all", "flat", "bump"}
