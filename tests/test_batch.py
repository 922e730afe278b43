"""Batched evaluation: per-env inputs from (seed, i) only, failure isolation, determinism
across runs, chunk sizes and devices, the success checks, the summary and the CLI.

Rollouts are short (0.3 s, oracle vision); each distinct chunk shape costs one compile
(~60-70 s on the 2-core machine), so the tests that roll out are marked slow and share
module-scoped runs.

Float tolerances, stated: the same compiled program (same chunk size and devices) gives
bit-identical rows run to run, with or without a NaN neighbour, and with padding. Another
chunk size, or the same chunk sharded over 2 devices, is another XLA program; its float32
rounding differs by an ulp from the first step on (measured: tau at step 0), which the contact
dynamics amplify to ~6e-4 relative after 0.3 s (chunk 2 vs 4, and 2 devices vs 1). Rows across
programs are compared with CROSS_WIDTH_RTOL / _ATOL (about 15x the measured spread); every flag
and integer column must still be equal.
"""

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split
import csv
import dataclasses
import json
import math
import os
import pathlib
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from vaufic_jax import batch, experiment, robot, rollout

ROOT = pathlib.Path(__file__).resolve().parents[1]
SEED = 0
N_ENVS = 4
DURATION_S = 0.3
RUN = dict(vision="oracle", duration_s=DURATION_S, progress=False)
# Chunk widths / device counts compile different XLA programs whose float32 rounding differs
# by ulps (also from CPU to CPU); the contact dynamics amplify such a seed to ~6e-4 relative
# on the metrics after 0.3 s (vaufic_jax.batch, measured). The amplification is the dynamics'
# property and the seed is ulp-sized on any CPU, so the bound holds with a 16x margin.
CROSS_WIDTH_RTOL = 1e-2
CROSS_WIDTH_ATOL = 1e-3  # in each column's unit (mm, N, deg, J, N m, s, fraction)
IK_POS_TOL_M = 2e-4  # solve_ik converges to 1e-4 m
IK_ROT_TOL_RAD = 2e-3  # and 1e-3 rad


def _diff(a: dict, b: dict, rtol: float = 0.0, atol: float = 0.0) -> dict:
    """Columns where rows a and b differ (floats within rtol/atol, NaN == NaN; others exactly)."""
    out = {}
    for k in a.keys() | b.keys():
        x, y = a.get(k), b.get(k)
        if isinstance(x, float) and isinstance(y, float):
            same = (math.isnan(x) and math.isnan(y)) or abs(x - y) <= atol + rtol * abs(y)
        else:
            same = x == y
        if not same:
            out[k] = (x, y)
    return out


@pytest.fixture(scope="module")
def specs():
    return [batch.make_env(SEED, i) for i in range(N_ENVS)]


@pytest.fixture(scope="module")
def rows4(specs):
    rows, timing = batch.run_envs(specs, chunk_size=4, **RUN)
    return rows, timing


# ----------------------------------------------------------------------------- fast (no compile)


def test_env_inputs_depend_only_on_seed_and_index(specs):
    again = batch.make_env(SEED, 2)
    s = specs[2]
    assert again.kind == s.kind and again.start == s.start
    np.testing.assert_array_equal(again.key, s.key)
    np.testing.assert_array_equal(again.q0, s.q0)
    for f in batch.SURFACE_FIELDS:
        assert getattr(again.surface, f) == getattr(s.surface, f)
    keys = {tuple(x.key.tolist()) for x in specs}
    assert len(keys) == N_ENVS, "every env has its own noise key"
    other = batch.make_env(SEED + 1, 2)
    assert tuple(other.key.tolist()) != tuple(s.key.tolist())
    assert other.start != s.start


def test_start_pose_jitter_and_ik_against_mujoco_c(specs):
    """Each start lies within the jitter box around the paper's start, and q0 puts the ee
    there (MuJoCo C forward kinematics, independent of the IK's own check)."""
    base, jit = experiment.StartPose(), batch.StartJitter()
    for s in specs:
        assert abs(s.start.xy_s[0] - base.xy_s[0]) <= jit.xy_m
        assert abs(s.start.xy_s[1] - base.xy_s[1]) <= jit.xy_m
        assert abs(s.start.clearance_m - base.clearance_m) <= jit.clearance_m
        assert abs(s.start.tilt_deg - base.tilt_deg) <= jit.tilt_deg
        cm = experiment.model_for(s.surface)
        d = mujoco.MjData(cm)
        d.qpos[:7] = s.q0
        mujoco.mj_forward(cm, d)
        p, R = robot.ee_pose(cm, d)
        p_want, R_want = experiment.start_pose_0(s.surface, s.start)
        assert np.linalg.norm(p - p_want) < IK_POS_TOL_M
        cos = np.clip((np.trace(R_want.T @ R) - 1) / 2, -1, 1)
        assert np.arccos(cos) < IK_ROT_TOL_RAD
        assert d.ncon == 0, "the start is out of contact"
    assert len({s.start for s in specs}) == N_ENVS


def test_unreachable_start_is_a_flagged_row(monkeypatch, specs):
    def unreachable(*a, **k):
        raise robot.UnreachableError("no configuration reaches it")

    monkeypatch.setattr(experiment, "start_configuration", unreachable)
    s = batch.make_env(SEED, 7)
    assert s.q0 is None and "no configuration" in s.setup_error
    # Only setup failures: rows come back without any rollout (no compile).
    rows, timing = batch.run_envs([s], chunk_size=4, **RUN)
    (r,) = rows
    assert r["setup_failed"] and not r["success"] and r["index"] == 7
    assert not any(r[k] for k in batch.REASONS)
    assert timing["n_chunks"] == 0
    summary = batch.summarize(rows)
    assert summary["counts"]["n_setup_failed"] == 1 and summary["success_rate"] == 0.0


@pytest.mark.parametrize(
    "call",
    [
        lambda: batch.evaluate(0, seed=0),
        lambda: batch.evaluate(2, seed=-1),
        lambda: batch.evaluate(2, seed=0, chunk_size=0, vision="oracle"),
        lambda: batch.evaluate(2, seed=0, vision="open3d"),
        lambda: batch.evaluate(2, seed=0, devices=10_000),
        lambda: batch.evaluate(2, seed=0, start_jitter=batch.StartJitter(clearance_m=0.02)),
        lambda: batch.evaluate(2, seed=0, observer_noise=-1.0),
        lambda: batch.evaluate(2, seed=0, workers=-1),
        lambda: batch.evaluate(2, seed=0, criteria=batch.SuccessCriteria(max_contact_loss=2.0)),
    ],
)
def test_bad_settings_raise_before_any_rollout(call):
    with pytest.raises(ValueError):
        call()


def test_bad_batch_settings_are_domain_errors():
    for call in (
        lambda: batch.evaluate(0, seed=0),
        lambda: batch.round_chunk(0, 1),
        lambda: batch.resolve_devices(10_000),
        lambda: batch.StartJitter(tilt_deg=-1.0).validate(experiment.StartPose()),
    ):
        with pytest.raises(batch.BatchConfigError):
            call()


@pytest.mark.parametrize(("chunk", "devices", "want"), [(16, 1, 16), (5, 2, 6), (1, 4, 4)])
def test_chunk_rounded_up_to_device_multiple(chunk, devices, want):
    assert batch.round_chunk(chunk, devices) == want


def _synthetic_traj(n_rec: int = 20) -> dict[str, np.ndarray]:
    """A batch-of-one trajectory in contact from sample 5 on, inside every limit."""
    t = np.arange(n_rec, dtype=np.float32) * 0.01
    z = lambda *s: np.zeros((1, n_rec, *s), np.float32)  # noqa: E731
    R = np.broadcast_to(robot.R_0_EE_DOWN.astype(np.float32), (1, n_rec, 3, 3)).copy()
    normal = z(3)
    normal[..., 2] = 1.0
    contact = np.zeros((1, n_rec), bool)
    contact[:, 5:] = True
    q = np.broadcast_to(robot.Q_READY.astype(np.float32), (1, n_rec, 7)).copy()
    return dict(
        t_s=t[None], q=q, p_0_ee=z(3), R_0_ee=R, p_0_d=z(3), x_err_ee=z(6), f_ext_ee=z(6),
        f_true_ee=z(6), f_d_ee=z(6), rho_align=z(), rho_frc=z(), C=z(), theta_rad=z(), zeta=z(),
        S_ti_j=z() + 24.5, S_tf_j=z() + 2.0, tau_nm=z(7), surface_normal_0=normal,
        surface_height_m=z(), in_contact=contact, failed=np.zeros(1, bool),
        fail_step=np.full(1, 200, np.int32),
    )  # fmt: skip


@pytest.mark.parametrize(
    ("edit", "reason"),
    [
        (lambda tr: tr["tau_nm"].__setitem__((0, 3, 4), 12.5), "ok_torque_limits"),  # > 12 N m
        (
            lambda tr: tr["q"].__setitem__((0, 3, 3), robot.JOINT_POS_LIMITS_RAD[3, 1] + 0.01),
            "ok_joint_limits",
        ),
        (lambda tr: tr["S_ti_j"].__setitem__((0, 9), 32.5), "ok_tanks"),  # S_t,i max 32 J
        (lambda tr: tr["S_tf_j"].__setitem__((0, 9), 0.9), "ok_tanks"),  # S_t,f min 1 J
        (lambda tr: tr["in_contact"].__setitem__((0, slice(8, 10)), False), "ok_contact_held"),
        (lambda tr: tr["in_contact"].__setitem__((0, slice(None)), False), "ok_first_contact"),
        (lambda tr: tr["p_0_ee"].__setitem__((0, 7, 0), np.nan), "ok_no_failure"),
        (lambda tr: tr["failed"].__setitem__(0, True), "ok_no_failure"),
    ],
)
def test_success_reasons_flag_each_violation(specs, edit, reason):
    tanks = (1.0, 32.0, 1.0, 2.0)  # Table I limits
    crit = batch.SuccessCriteria()
    clean = rollout.Trajectory(**_synthetic_traj())
    row = batch._env_row(specs[0], clean, 0, tanks, crit)
    assert row["success"], {r: row[r] for r in batch.REASONS}
    tr = _synthetic_traj()
    edit(tr)
    row = batch._env_row(specs[0], rollout.Trajectory(**tr), 0, tanks, crit)
    assert not row[reason] and not row["success"]
    # Losing 2 of 15 contact samples (13 %) breaks "contact held" but not "first contact".
    if reason == "ok_contact_held":
        assert row["ok_first_contact"]
        assert row["contact_loss_fraction"] == pytest.approx(2 / 15)


def test_summary_counts_rates_and_distributions(specs):
    rng = np.random.default_rng(0)
    rows = []
    kinds = ["flat", "flat", "bump", "bump", "bump", "step"]
    for i, k in enumerate(kinds):
        r = {"index": i, "kind": k, "setup_failed": i == 5, "failed": i == 4}
        r.update({x: True for x in batch.REASONS})
        r["success"] = i in (0, 2)
        r["force_mae_n"] = float(rng.uniform(0, 5))
        rows.append(r)
    s = batch.summarize(rows)
    assert s["counts"] == {
        "n": 6, "n_setup_failed": 1, "n_run": 5, "n_failed": 1, "n_success": 2,
        "reasons_failed": {x: 0 for x in batch.REASONS},
    }  # fmt: skip
    assert s["success_rate"] == pytest.approx(2 / 6)
    assert s["success_rate_of_run"] == pytest.approx(2 / 5)
    assert s["per_kind"]["bump"] == {"n": 3, "n_success": 1, "success_rate": pytest.approx(1 / 3)}
    good = np.array([rows[i]["force_mae_n"] for i in range(4)])  # ran and did not fail
    d = s["distributions"]["force_mae_n"]
    assert d["n"] == 4
    assert d["mean"] == pytest.approx(good.mean())
    assert d["median"] == pytest.approx(np.median(good))
    assert d["p95"] == pytest.approx(np.percentile(good, 95))
    json.dumps(s, allow_nan=False)  # strict JSON: no NaN


def test_rows_csv_round_trips_floats_exactly(tmp_path):
    rows = [{"index": 0, "x": 0.1 + 0.2, "y": float("nan"), "ok": True, "kind": "flat"}]
    batch.write_rows_csv(rows, tmp_path / "rows.csv")
    (back,) = list(csv.DictReader(open(tmp_path / "rows.csv")))
    assert float(back["x"]) == 0.1 + 0.2 and math.isnan(float(back["y"]))
    assert back["ok"] == "True" and back["kind"] == "flat"


# ----------------------------------------------------------------------------- rollouts (slow)


@pytest.mark.slow
def test_nan_env_is_flagged_and_isolated(specs, rows4):
    rows, _ = rows4
    bad = list(specs)
    bad[1] = dataclasses.replace(bad[1], q0=np.full(7, np.nan, np.float32))
    rows_bad, _ = batch.run_envs(bad, chunk_size=4, **RUN)
    r = rows_bad[1]
    assert r["failed"] and r["fail_step"] == 0
    assert not r["ok_no_failure"] and not r["success"]
    for i in (0, 2, 3):
        assert _diff(rows_bad[i], rows[i]) == {}, f"env {i} changed by its NaN neighbour"
    assert not any(x["failed"] for x in rows), "the clean batch has no failure"


@pytest.mark.slow
def test_same_seeds_same_rows_run_to_run_and_with_padding(specs, rows4):
    rows, timing = rows4
    again, t2 = batch.run_envs(specs, chunk_size=4, **RUN)
    assert t2["compile_s"] == 0.0, "the compiled chunk is reused"
    assert [_diff(a, b) for a, b in zip(again, rows, strict=True)] == [{}] * N_ENVS
    padded, tp = batch.run_envs(specs[:3], chunk_size=4, **RUN)  # one padding env, dropped
    assert tp["n_padded"] == 1 and [r["index"] for r in padded] == [0, 1, 2]
    assert [_diff(a, b) for a, b in zip(padded, rows[:3], strict=True)] == [{}] * 3
    assert timing["env_steps"] == N_ENVS * round(DURATION_S / 1e-3)


@pytest.mark.slow
def test_chunk_sizes_2_and_4_agree(specs, rows4):
    rows, _ = rows4
    rows2, t2 = batch.run_envs(specs, chunk_size=2, **RUN)
    assert t2["n_chunks"] == 2
    for a, b in zip(rows2, rows, strict=True):
        inputs = {k: v for k, v in a.items() if k.startswith(("surf_", "start_", "key_"))}
        assert _diff(inputs, {k: b[k] for k in inputs}) == {}, "inputs are chunk-independent"
        assert _diff(a, b, CROSS_WIDTH_RTOL, CROSS_WIDTH_ATOL) == {}


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """The CLI on 3 envs, chunk 4 (one padding env) sharded over 2 virtual CPU devices."""
    out = tmp_path_factory.mktemp("batch_cli")
    cmd = [
        sys.executable, str(ROOT / "experiments" / "batch_eval.py"), "--n", "3", "--out",
        str(out), "--chunk", "4", "--vision", "oracle", "--duration", str(DURATION_S),
        "--seed", str(SEED), "--devices", "2", "--no-progress",
    ]  # fmt: skip
    env = dict(os.environ)
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc


@pytest.mark.slow
def test_cli_writes_its_files(cli_run):
    out, proc = cli_run
    for name in ("rows.csv", "summary.json", "dist_force_mae.png", "dist_motion_mae.png",
                 "dist_alignment_error.png", "dist_contact_loss.png", "dist_success_by_kind.png"):  # fmt: skip
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["counts"]["n"] == 3
    assert len(summary["timing"]["devices"]) == 2
    assert summary["timing"]["chunk_size"] == 4 and summary["timing"]["n_padded"] == 1
    assert summary["timing"]["env_steps_per_s"] > 0
    assert "wrote" in proc.stdout


@pytest.mark.slow
def test_sharding_over_2_devices_matches_one_device(cli_run, rows4):
    """Per-device width 2 (chunk 4 over 2 devices) vs width 4 on one device: within the
    cross-width tolerance; flags and integers equal."""
    out, _ = cli_run
    rows, _ = rows4
    got = list(csv.DictReader(open(out / "rows.csv")))
    assert [int(r["index"]) for r in got] == [0, 1, 2]
    for g, want in zip(got, rows[:3], strict=True):
        parsed = {}
        for k, v in want.items():
            if isinstance(v, bool):
                parsed[k] = g[k] == "True"
            elif isinstance(v, int):
                parsed[k] = int(g[k])
            elif isinstance(v, float):
                parsed[k] = float(g[k])
            else:
                parsed[k] = g[k]
        assert _diff(parsed, want, CROSS_WIDTH_RTOL, CROSS_WIDTH_ATOL) == {}


@pytest.mark.slow
def test_worker_processes_prepare_the_same_envs(specs):
    """Specs prepared by 2 spawned workers equal the in-process ones, in order."""
    with batch.env_specs(N_ENVS, SEED, workers=2) as it:
        got = list(it)
    for a, b in zip(got, specs, strict=True):
        assert (a.index, a.kind, a.start) == (b.index, b.kind, b.start)
        np.testing.assert_array_equal(a.key, b.key)
        np.testing.assert_array_equal(a.q0, b.q0)
        for f in batch.SURFACE_FIELDS:
            assert getattr(a.surface, f) == getattr(b.surface, f)
