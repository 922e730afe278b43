"""Per-kind metric summaries of batch rows (`batch.per_kind_metrics`, the summary's
"per_kind_metrics"), on synthetic rows with known statistics."""

import json
import math

import numpy as np
import pytest

from vaufic_jax import batch
from vaufic_jax.batch.checks import REASONS


def _rows():
    """flat: 40 environments, force N(1, 0.1); bump: 40, force N(2, 0.3); plus a failed
    and a setup-failed bump whose huge values must not count."""
    rng = np.random.default_rng(3)
    rows = []
    for i in range(82):
        kind = "flat" if i < 40 else "bump"
        r = {"index": i, "kind": kind, "setup_failed": i == 81, "failed": i == 80,
             "setup_error": "", "chunk_crashed": False, "success": True,
             "tank_impedance_crossed": False, "tank_force_crossed": False,
             "tank_impedance_margin_low_j": 5.0, "tank_force_margin_low_j": 0.5,
             "passivity_excess_j": 0.0, "ledger_var_spring_injected_j": 0.0,
             "ledger_force_loop_injected_j": 0.0}  # fmt: skip
        r.update(dict.fromkeys(REASONS, True))
        mu, sd = (1.0, 0.1) if kind == "flat" else (2.0, 0.3)
        r["force_true_rmse_settled_n"] = 1e6 if i >= 80 else float(rng.normal(mu, sd))
        r["impact_peak_n"] = math.nan if i == 3 else 50.0 + i
        rows.append(r)
    return rows


def test_per_kind_means_spread_and_ci():
    rows = _rows()
    t = batch.per_kind_metrics(rows, n_boot=4000)
    assert set(t) == {"flat", "bump", "all"}  # kinds present, then all
    for kind, sl in (("flat", slice(0, 40)), ("bump", slice(40, 80))):
        v = np.asarray([r["force_true_rmse_settled_n"] for r in rows[sl]])
        st = t[kind]["force_true_rmse_settled_n"]
        assert st["n"] == 40
        assert st["mean"] == pytest.approx(v.mean(), rel=1e-12)
        assert st["std"] == pytest.approx(v.std(ddof=1), rel=1e-12)
        assert st["median"] == pytest.approx(np.median(v), rel=1e-12)
        # the bootstrap CI of the mean: about mean +- 1.96 sd / sqrt(n)
        half = 1.96 * v.std(ddof=1) / math.sqrt(40)
        assert st["ci_low"] < v.mean() < st["ci_high"]
        assert st["ci_high"] - st["ci_low"] == pytest.approx(2 * half, rel=0.15)
    assert t["flat"]["impact_peak_n"]["n"] == 39  # the nan is left out
    assert t["all"]["force_true_rmse_settled_n"]["n"] == 80  # failed / not run left out
    assert t["flat"]["alignment_mean_deg"] == {
        "n": 0, "mean": None, "std": None, "median": None, "ci_low": None, "ci_high": None
    }  # fmt: skip
    assert batch.per_kind_metrics(rows, n_boot=4000) == t  # seeded: the same numbers
    json.dumps(t, allow_nan=False)


def test_summary_and_table_carry_the_per_kind_metrics():
    rows = _rows()
    s = batch.summarize(rows)
    assert s["per_kind_metrics"] == batch.per_kind_metrics(rows)
    md = batch.per_kind_metrics_table(s["per_kind_metrics"])
    flat = s["per_kind_metrics"]["flat"]["force_true_rmse_settled_n"]
    assert f"| flat | {flat['mean']:.3g} +- {flat['std']:.3g} [" in md
    assert md.splitlines()[0].startswith("| kind | force_true_rmse_settled_n |")
    assert "n/a" in md  # alignment: no values
