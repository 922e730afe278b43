"""The tuning scripts as a user runs them: optimize_gains' flags, front.py's tables and
rebasing, add_transfer.py's refusals and additions."""

import dataclasses
import json
import pathlib
import subprocess
import sys

import vaufic_jax  # noqa: F401  (first: XLA flags)

# isort: split

import numpy as np
import pytest

from vaufic_jax import controller, tuning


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
