"""Batched evaluation: settings, rows and summary, failure isolation, determinism across runs,
chunk sizes, batch positions and devices, today's per-environment path, and the CLI.

Rollouts are short (0.3 s, oracle vision); each distinct chunk shape costs one compile of the
run program (~60-90 s on the 2-core machine) and one of the preparation (~30 s), so the tests
that roll out are marked slow and share module-scoped runs and one `ProgramCache`.

Float tolerances, stated: the same compiled program (same chunk size and devices) gives
bit-identical rows run to run, with or without a NaN neighbour, with padding, and at another
position in the chunk. Another chunk size, or the same chunk sharded over 2 devices, is
another XLA program; its float32 rounding differs by an ulp from the first step on, which
the contact dynamics amplify: after 0.3 s (chunk 2 vs 4, and 2 devices vs 1) the metrics
differ by up to 6e-4 relative with the MuJoCo contact and 4.5e-4 with the smooth one, but
the peaks of the impact transient sampled at the 100 Hz record rate (torque_peak_*,
impact_peak_n, lateral_force_max_n, alignment_max_deg) by up to 2.4 % (torque_peak_j6_nm,
smooth contact): an ulp moves the impact within a sample. Rows across programs are compared
with CROSS_WIDTH_RTOL / _ATOL (15-20x the measured spread), the peaks with PEAK_RTOL (4x);
every flag and integer column must still be equal. Today's path (q0 from the C IK,
stopped at 1e-4 m / 1e-3 rad, and the numpy metrics per environment) starts within 3e-5 rad
of the batched IK's q0 (run to float32 resolution) on these environments and its rows agree
with the batch rows within the same cross-program tolerances (measured: at most 0.25 %
relative on the metrics, 2.5 % on the peaks).
"""

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split
import csv
import dataclasses
import json
import math
import os
import pathlib
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vaufic_jax import experiment, metrics, passivity, rollout, sensing
from vaufic_jax.batch import (
    REASONS,
    BatchConfig,
    BatchConfigError,
    ProgramCache,
    StartJitter,
    SuccessCriteria,
    envs_from_surfaces,
    evaluate,
    evaluate_envs,
    make_envs,
    per_kind_table,
    round_chunk,
    summarize,
    write_rows_csv,
)
from vaufic_jax.batch.config import auto_chunk
from vaufic_jax.controller import make_params
from vaufic_jax.policy import paper_policy

ROOT = pathlib.Path(__file__).resolve().parents[2]
SEED = 0
N_ENVS = 4
DURATION_S = 0.3
# The batching tests run the "mujoco" contact, for which the cross-program spreads above were
# measured; with the smooth contact (the default) one torque-peak column of one environment
# differed by 2.4 % between chunk widths 2 and 4 (0.06 N m on 2.6 N m, j6): a peak of the
# impact sampled at 100 Hz. test_smooth_contact_runs_through_the_same_path covers "smooth".
CFG = BatchConfig(
    n=N_ENVS, seed=SEED, vision="oracle", duration_s=DURATION_S, chunk_size=4, contact="mujoco"
)
CROSS_WIDTH_RTOL = 1e-2
CROSS_WIDTH_ATOL = 1e-3  # in each column's unit (mm, N, deg, J, N m, s, fraction)
PEAK_RTOL = 0.1
_PEAKS = ("torque_peak_", "impact_peak_n", "lateral_force_max_n", "alignment_max_deg")


def _diff(a: dict, b: dict, rtol: float = 0.0, atol: float = 0.0, skip=(), peak_rtol=None) -> dict:
    """Columns where rows a and b differ (floats within rtol/atol, the peaks within
    peak_rtol if given, NaN == NaN; others exactly)."""
    out = {}
    for k in a.keys() | b.keys():
        if k.startswith(tuple(skip)):
            continue
        x, y = a.get(k), b.get(k)
        r = peak_rtol if peak_rtol is not None and k.startswith(_PEAKS) else rtol
        if isinstance(x, float) and isinstance(y, float):
            same = (math.isnan(x) and math.isnan(y)) or abs(x - y) <= atol + r * abs(y)
        else:
            same = x == y
        if not same:
            out[k] = (x, y)
    return out


# ----------------------------------------------------------------------------- fast (no compile)


@pytest.mark.parametrize(
    "change",
    [
        dict(n=0), dict(n=2.5), dict(seed=-1), dict(seed=2**32), dict(chunk_size=0),
        dict(vision="open3d"), dict(vision="external"), dict(devices=10_000), dict(devices=[]),
        dict(start_jitter=StartJitter(clearance_m=0.02)),
        dict(start_jitter=StartJitter(tilt_deg=-1.0)), dict(observer_noise_nm=-1.0),
        dict(criteria=SuccessCriteria(max_contact_loss=2.0)), dict(kinds=("flat", "nope")),
        dict(kinds=()), dict(kinds=("flat", "flat")), dict(resample_attempts=-1),
        dict(duration_s=0.0), dict(duration_s=float("nan")), dict(record_every=7),
        dict(record_every=0), dict(duration_s=0.01), dict(pipeline_depth=0),
        dict(params="table1"), dict(options=None), dict(contact="rigid"),
        dict(smooth_contact=None), dict(stratify=1),
    ],
)  # fmt: skip
def test_bad_settings_raise_domain_errors_before_any_compile(change):
    settings = {**dict(vision="oracle", duration_s=DURATION_S), **change}
    if "devices" not in change:  # every setting but the devices is checked when built
        with pytest.raises(BatchConfigError):
            BatchConfig(**settings)
        return
    cfg = BatchConfig(**settings)
    with pytest.raises(BatchConfigError):
        cfg.validate()
    with pytest.raises(BatchConfigError):
        evaluate(cfg, progress=False)  # validates first: no compile, no rollout


def test_bad_indices_raise():
    for idx in ([], [0, 0], [-1], [[0, 1]], [0.5]):
        with pytest.raises(BatchConfigError):
            evaluate(CFG, indices=np.asarray(idx), progress=False)


@pytest.mark.parametrize(("chunk", "devices", "want"), [(16, 1, 16), (5, 2, 6), (1, 4, 4)])
def test_chunk_rounded_up_to_device_multiple(chunk, devices, want):
    assert round_chunk(chunk, devices) == want
    with pytest.raises(BatchConfigError):
        round_chunk(0, devices)


@pytest.mark.parametrize(
    ("n", "devices", "platform", "want"),
    [(10_000, 1, "gpu", 10_000), (40_000, 1, "gpu", 13_334), (256, 1, "cpu", 64),
     (100, 1, "cpu", 50), (3, 2, "cpu", 4), (5, 4, "gpu", 8)],
)  # fmt: skip
def test_auto_chunk_is_few_even_chunks(n, devices, platform, want):
    assert auto_chunk(n, devices, platform) == want


def test_config_is_data():
    cfg = CFG.validate()
    j = cfg.to_json()
    assert j["n"] == N_ENVS and j["vision"] == "oracle" and j["devices"] == ["cpu:0"]
    json.dumps(j)
    assert cfg.loop_config().n_steps == round(DURATION_S / 1e-3)
    assert cfg.rounded_chunk() == 4
    assert dataclasses.replace(cfg, chunk_size=None, n=200).rounded_chunk() == 50


def test_the_run_programs_key_tells_a_schedule_from_fixed_gains():
    """transfer.py evaluates Table I, then a schedule run's gains, through one cache: the
    run program's key holds the arguments' form (a schedule's weights are more arguments).
    Without it the schedule run got Table I's program and every chunk crashed."""
    from vaufic_jax import tuning
    from vaufic_jax.batch import checks, running

    cache = ProgramCache()
    cfg = CFG.validate()
    envs = ("prepared", ("flat",))  # the environments' part of the key, not compiled
    fixed = make_params()
    sched = tuning.load_params(ROOT / "tuning" / "results" / "schedule_linear" / "summary.json")
    assert fixed.schedule is None and sched.schedule is not None
    keys = []
    for params in (fixed, sched):
        args = (params, sensing.observer_params(), checks.limits(cfg.criteria, params))
        keys.append(running._run_program(cache, cfg, 4, envs, None, running._shapes(args))[0])
    assert keys[0] != keys[1]


def _fake_rows():
    rng = np.random.default_rng(0)
    rows = []
    kinds = ["flat", "flat", "bump", "bump", "bump", "step"]
    for i, k in enumerate(kinds):
        r = {"index": i, "kind": k, "setup_failed": i == 5, "failed": i == 4,
             "setup_error": "ik_not_converged" if i == 5 else "", "chunk_crashed": False,
             "tank_impedance_crossed": False, "tank_force_crossed": i == 3,
             "tank_impedance_margin_low_j": 5.0, "tank_force_margin_low_j": -0.5 * (i == 3)}  # fmt: skip
        r.update({x: i != 5 for x in REASONS})
        r["success"] = i in (0, 2)
        r["force_mae_n"] = float(rng.uniform(0, 5))
        r["passivity_excess_j"] = [0.0, 0.0, 0.0, 0.5, 0.2, math.nan][i]
        r["ledger_var_spring_injected_j"] = r["ledger_force_loop_injected_j"] = 1.0
        rows.append(r)
    return rows


def test_summary_counts_rates_and_distributions():
    rows = _fake_rows()
    s = summarize(rows)
    c = s["counts"]
    assert (c["n"], c["n_setup_failed"], c["n_run"], c["n_failed"], c["n_success"]) == (
        6, 1, 5, 1, 2,
    )  # fmt: skip
    assert c["setup_reasons"] == {"ik_not_converged": 1} and c["n_tank_crossed"] == 1
    assert c["n_chunk_crashed"] == 0 and c["n_nonfinite"] == 0
    assert s["success_rate"] == pytest.approx(2 / 6)
    assert s["success_rate_of_run"] == pytest.approx(2 / 5)
    assert s["per_kind"]["bump"]["n"] == 3 and s["per_kind"]["bump"]["n_success"] == 1
    assert s["per_kind"]["step"]["n_setup_failed"] == 1
    assert s["tank_min_margin_low_j"]["force"] == pytest.approx(-0.5)
    p = s["passivity"]
    assert (p["n_checked"], p["n_excess"], p["max_excess_index"]) == (5, 2, 3)
    assert p["max_excess_j"] == 0.5 and p["var_spring_injected_j"] == 5.0
    good = np.array([rows[i]["force_mae_n"] for i in range(4)])  # ran and did not fail
    d = s["distributions"]["force_mae_n"]
    assert d["n"] == 4
    assert d["mean"] == pytest.approx(good.mean())
    assert d["median"] == pytest.approx(np.median(good))
    assert d["p95"] == pytest.approx(np.percentile(good, 95))
    assert d["min"] == pytest.approx(good.min())
    json.dumps(s, allow_nan=False)  # strict JSON: no NaN
    table = per_kind_table(s)
    assert "| bump | 3 | 1 | 33.3% |" in table and table.splitlines()[-1].startswith("| all | 6 |")


def test_rows_csv_round_trips_floats_exactly(tmp_path):
    rows = [{"index": 0, "x": 0.1 + 0.2, "y": float("nan"), "ok": True, "kind": "flat"}]
    write_rows_csv(rows, tmp_path / "rows.csv")
    (back,) = list(csv.DictReader(open(tmp_path / "rows.csv")))
    assert float(back["x"]) == 0.1 + 0.2 and math.isnan(float(back["y"]))
    assert back["ok"] == "True" and back["kind"] == "flat"
    assert back["chunk_error"] == ""  # the column is there whether or not a chunk crashed


def _fake_chunk(indices: np.ndarray, size: int):
    """(EnvBatch, run outputs) of a chunk as numpy, every environment a success."""
    from vaufic_jax.scenes.surfaces import FIELDS, Surface

    from vaufic_jax.batch.environments import EnvBatch

    idx = np.concatenate([indices, np.repeat(indices[-1:], size - len(indices))])
    z = np.zeros(size, np.float32)
    envs = EnvBatch(
        index=idx.astype(np.int32), kind=np.zeros(size, np.int32),
        surface=Surface(**{f: z for f in FIELDS}), start_x_m=z, start_y_m=z,
        start_clearance_m=z, start_tilt_deg=z, key=np.zeros((size, 2), np.uint32),
        q0=np.zeros((size, 7), np.float32), ik_pos_err_m=z, ik_rot_err_rad=z,
        ik_start=z.astype(np.int32), surface_attempts=z.astype(np.int32) + 1,
        setup_attempt=z.astype(np.int32), start_lift_m=z, start_pad_clearance_m=z + 0.01,
        setup_code=z.astype(np.int32),
    )  # fmt: skip
    out = {k: z + 1.0 for k in (*metrics.METRIC_NAMES, *passivity.LEDGER_NAMES)}
    out.update({k: np.ones(size, bool) for k in (*REASONS, "success")})
    out.update({k: np.zeros(size, bool) for k in ("failed", "tank_impedance_crossed",
                                                   "tank_force_crossed")})  # fmt: skip
    out["fail_step"] = np.full(size, 300, np.int32)
    return envs, out


def test_pipeline_isolates_a_crashed_chunk_and_streams_rows():
    """A chunk whose program raises becomes flagged rows with the error; the chunks after it
    still run; rows arrive through on_rows chunk by chunk and come back sorted."""
    from types import SimpleNamespace

    from vaufic_jax.batch import running

    size = 4
    programs = SimpleNamespace(config=CFG, size=size, devices=CFG.resolved_devices())
    idx = np.arange(10)
    chunks = [running._Chunk(k, idx[i : i + size], None) for k, i in enumerate(range(0, 10, size))]

    def dispatch(ch):
        if ch.number == 1:
            raise RuntimeError("RESOURCE_EXHAUSTED: out of memory")
        return _fake_chunk(ch.indices, size)

    streamed = []
    rows, timing = running._pipeline(
        programs, chunks, dispatch, total=10, progress=False, on_rows=streamed.append
    )
    assert [r["index"] for r in rows] == list(range(10))
    assert [len(b) for b in streamed] == [4, 4, 2]
    crashed = [r["index"] for r in rows if r["chunk_crashed"]]
    assert crashed == [4, 5, 6, 7] and timing["n_chunks_crashed"] == 1
    r = rows[5]
    assert r["failure_reason"] == "chunk_crashed" and "RESOURCE_EXHAUSTED" in r["chunk_error"]
    assert not r["success"] and math.isnan(r["force_mae_n"]) and set(r) >= set(rows[0])
    assert all(rows[i]["success"] for i in (0, 1, 2, 3, 8, 9))
    assert timing["n_padded"] == 2 and timing["device_idle_s"] >= 0
    s = summarize(rows)
    assert s["counts"]["n_chunk_crashed"] == 4 and s["counts"]["n_run"] == 6
    table = per_kind_table(s)
    assert "| (in crashed chunks) | 4 |" in table and "| all | 10 | 6 |" in table


# ----------------------------------------------------------------------------- rollouts (slow)


@pytest.fixture(scope="module")
def cache():
    return ProgramCache()


@pytest.fixture(scope="module")
def run4(cache):
    return evaluate(CFG, cache=cache, progress=False)


@pytest.mark.slow
def test_rows_have_every_column_and_no_failure(run4):
    rows, summary = run4
    assert [r["index"] for r in rows] == list(range(N_ENVS))
    cols = set(rows[0])
    assert all(set(r) == cols for r in rows)
    assert set(metrics.METRIC_NAMES) <= cols and set(passivity.LEDGER_NAMES) <= cols
    assert {"alignment_mean_deg", "tank_force_crossed", "failure_reason", "q0_j7_rad"} <= cols
    for r in rows:
        assert not r["setup_failed"] and not r["failed"] and r["ok_no_failure"], r
        assert r["failure_reason"] == ("" if r["success"] else r["failure_reason"])
        assert r["duration_s"] == pytest.approx(DURATION_S)
    t = summary["timing"]
    assert t["env_steps"] == N_ENVS * round(DURATION_S / 1e-3)
    assert t["n_chunks"] == 1 and t["n_padded"] == 0 and t["n_chunks_crashed"] == 0
    assert t["env_steps_per_s"] > 0 and t["device_env_steps_per_s"] > 0
    assert summary["counts"]["n_nonfinite"] == 0


@pytest.mark.slow
def test_same_rows_run_to_run_with_padding_and_at_other_positions(cache, run4):
    rows, _ = run4
    again, s2 = evaluate(CFG, cache=cache, progress=False)
    assert s2["timing"]["compile_wall_s"] == 0.0, "the compiled programs are reused"
    assert [_diff(a, b) for a, b in zip(again, rows, strict=True)] == [{}] * N_ENVS
    # Envs 2, 0, 1 in one chunk of 4 (one padding env, dropped): the same program, other
    # positions and neighbours, bit for bit.
    part, sp = evaluate(CFG, indices=np.asarray([2, 0, 1]), cache=cache, progress=False)
    assert sp["timing"]["n_padded"] == 1 and [r["index"] for r in part] == [0, 1, 2]
    assert [_diff(a, b) for a, b in zip(part, rows[:3], strict=True)] == [{}] * 3


@pytest.fixture(scope="module")
def envs4(cache):
    """The 4 environments of CFG, prepared on the host side (for evaluate_envs)."""
    make = jax.jit(lambda i: make_envs(cache.model(), jnp.uint32(SEED), i, contact=CFG.contact))
    return jax.device_get(make(jnp.arange(N_ENVS)))


@pytest.mark.slow
def test_nan_env_is_flagged_and_isolated(cache, run4, envs4):
    rows, _ = run4
    clean, _ = evaluate_envs(envs4, CFG, cache=cache, progress=False)
    for a, b in zip(clean, rows, strict=True):  # the same environments through evaluate
        assert _diff(a, b, CROSS_WIDTH_RTOL, CROSS_WIDTH_ATOL, peak_rtol=PEAK_RTOL) == {}
    bad = envs4.replace(q0=envs4.q0.copy())
    bad.q0[1] = np.nan
    rows_bad, s = evaluate_envs(bad, CFG, cache=cache, progress=False)
    r = rows_bad[1]
    assert r["failed"] and r["fail_step"] == 0
    assert not r["ok_no_failure"] and not r["success"] and r["failure_reason"].startswith("failed")
    assert s["counts"]["n_chunk_crashed"] == 0 and s["counts"]["n_failed"] == 1
    for i in (0, 2, 3):
        assert _diff(rows_bad[i], clean[i]) == {}, f"env {i} changed by its NaN neighbour"


@pytest.mark.slow
def test_chunk_sizes_2_and_4_agree(cache, run4):
    rows, _ = run4
    rows2, s2 = evaluate(dataclasses.replace(CFG, chunk_size=2), cache=cache, progress=False)
    assert s2["timing"]["n_chunks"] == 2
    for a, b in zip(rows2, rows, strict=True):
        inputs = {k: v for k, v in a.items() if k.startswith(("surf_", "start_", "key_", "kind"))}
        assert _diff(inputs, {k: b[k] for k in inputs}, 0.0, 1e-6) == {}, "inputs: chunk-free"
        assert _diff(a, b, CROSS_WIDTH_RTOL, CROSS_WIDTH_ATOL, peak_rtol=PEAK_RTOL) == {}


@pytest.mark.slow
def test_unreachable_start_is_a_flagged_row_others_unaffected(cache, envs4):
    """The same 4 surfaces and starts twice in one batch (indices 0-3 and 4-7), the second
    time with env 6's start out of reach: its row is flagged with the reason, it has no
    metrics, and the three others equal their twins bit for bit (one program)."""
    starts = [
        experiment.StartPose(xy_s=(float(envs4.start_x_m[i]), float(envs4.start_y_m[i])),
                             clearance_m=float(envs4.start_clearance_m[i]),
                             tilt_deg=float(envs4.start_tilt_deg[i]))
        for i in range(N_ENVS)
    ]  # fmt: skip
    starts = [*starts, *starts]
    starts[6] = experiment.StartPose(xy_s=(0.6, 0.0))  # 1.15 m from the base
    two = jax.tree.map(lambda a: np.concatenate([a, a]), envs4.surface)
    keys = np.concatenate([envs4.key, envs4.key])
    e = envs_from_surfaces(
        cache.model(), two, starts, keys, index=np.arange(8), contact=CFG.contact
    )
    got, s = evaluate_envs(e, CFG, cache=cache, progress=False)
    r = got[6]
    assert r["setup_failed"] and r["setup_error"] == "ik_not_converged"
    assert r["failure_reason"] == "setup:ik_not_converged" and not r["success"]
    assert math.isnan(r["force_mae_n"]) and r["ik_pos_err_m"] > 0.1
    assert s["counts"]["n_setup_failed"] == 1
    assert s["counts"]["setup_reasons"] == {"ik_not_converged": 1}
    for i in (0, 1, 3):
        assert _diff(got[4 + i], got[i], skip=("index",)) == {}, f"env {i}"


@pytest.mark.slow
def test_rows_match_todays_path_on_the_same_surfaces_and_starts(cache, run4, envs4):
    """Today's path on the same surfaces and start poses: q0 from the C IK
    (`experiment.start_configuration`), the rollout, the numpy metrics per environment. The
    device metrics of those very trajectories equal the numpy ones (float32 tolerance), and
    the batch rows (batched IK, device metrics) match them within the cross-program
    tolerances."""
    rows, _ = run4
    envs = envs4
    scenes = []
    for i in range(N_ENVS):
        s = jax.tree.map(lambda a, i=i: np.asarray(a)[i], envs.surface)
        st = experiment.StartPose(
            xy_s=(float(envs.start_x_m[i]), float(envs.start_y_m[i])),
            clearance_m=float(envs.start_clearance_m[i]), tilt_deg=float(envs.start_tilt_deg[i]),
        )  # fmt: skip
        q0 = experiment.start_configuration(experiment.model_for(s), s, st)
        obs = sensing.observer_params(noise_std_nm=CFG.observer_noise_nm)
        scenes.append(rollout.Scene(surface=s, q0=np.asarray(q0, np.float32), observer=obs))
    scene = jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]), *scenes)
    m, loop = cache.model(), CFG.loop_config()
    fn = jax.jit(jax.vmap(
        lambda p, s, k: rollout.rollout(p, s, paper_policy(), k, model=m, config=loop),
        in_axes=(None, 0, 0),
    ))  # fmt: skip
    traj = jax.device_get(fn(make_params(), scene, envs.key))
    dev = jax.device_get(jax.jit(jax.vmap(metrics.trajectory_metrics_jax))(traj))
    for i in range(N_ENVS):
        tr = jax.tree.map(lambda a, i=i: np.asarray(a)[i], traj)
        today = metrics.flat_metrics(metrics.trajectory_metrics(tr))
        today.pop("failed")
        same = {k: float(dev[k][i]) for k in today}
        assert _diff(same, today, 1e-4, 1e-4) == {}, "device vs numpy metrics"
        new = {k: rows[i][k] for k in today}
        assert _diff(new, today, CROSS_WIDTH_RTOL, CROSS_WIDTH_ATOL, peak_rtol=PEAK_RTOL) == {}, (
            f"env {i}"
        )


@pytest.mark.slow
def test_smooth_contact_runs_through_the_same_path(cache):
    """contact="smooth" reaches the loop (LoopConfig.contact) and the start check."""
    cfg = dataclasses.replace(CFG, contact="smooth")
    assert cfg.loop_config().contact == "smooth"
    rows, s = evaluate(cfg, cache=cache, progress=False)
    assert s["settings"]["contact"] == "smooth"
    c = s["counts"]
    assert (c["n_run"], c["n_failed"], c["n_nonfinite"], c["n_chunk_crashed"]) == (4, 0, 0, 0)
    assert all(math.isfinite(r["force_mae_n"]) for r in rows)


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """The CLI on 3 envs, chunk 4 (one padding env) sharded over 2 virtual CPU devices."""
    out = tmp_path_factory.mktemp("batch_cli")
    cmd = [
        sys.executable, str(ROOT / "experiments" / "batch_eval.py"), "--n", "3", "--out",
        str(out), "--chunk", "4", "--vision", "oracle", "--duration", str(DURATION_S),
        "--seed", str(SEED), "--devices", "2", "--contact", CFG.contact, "--no-progress",
    ]  # fmt: skip
    env = dict(os.environ)
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc


def test_cli_rejects_workers_with_a_clear_error(tmp_path):
    cmd = [sys.executable, str(ROOT / "experiments" / "batch_eval.py"), "--n", "2", "--out",
           str(tmp_path), "--workers", "2"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 2 and "--workers is gone" in proc.stderr


@pytest.mark.slow
def test_cli_writes_its_files(cli_run):
    out, proc = cli_run
    for name in ("rows.csv", "summary.json", "summary.md", "dist_force_mae.png",
                 "dist_motion_mae.png", "dist_alignment_error.png", "dist_contact_loss.png",
                 "dist_tank_margin.png", "dist_success_by_kind.png"):  # fmt: skip
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["counts"]["n"] == 3
    assert len(summary["timing"]["devices"]) == 2
    assert summary["timing"]["chunk_size"] == 4 and summary["timing"]["n_padded"] == 1
    assert summary["timing"]["env_steps_per_s"] > 0
    assert "wrote" in proc.stdout and "| all | 3 |" in proc.stdout


@pytest.mark.slow
def test_sharding_over_2_devices_matches_one_device(cli_run, run4):
    """Per-device width 2 (chunk 4 over 2 devices) vs width 4 on one device: within the
    cross-width tolerance; flags and integers equal."""
    out, _ = cli_run
    rows, _ = run4
    got = list(csv.DictReader(open(out / "rows.csv")))
    assert sorted(int(r["index"]) for r in got) == [0, 1, 2]
    got.sort(key=lambda r: int(r["index"]))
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
        assert _diff(parsed, want, CROSS_WIDTH_RTOL, CROSS_WIDTH_ATOL, peak_rtol=PEAK_RTOL) == {}


def _csv_rows(path: pathlib.Path, like: list[dict]) -> list[dict]:
    """rows.csv parsed to the types of `like`'s columns (floats are written with repr)."""
    out = []
    for g, want in zip(sorted(csv.DictReader(open(path)), key=lambda r: int(r["index"])), like):
        row = {}
        for k, v in want.items():
            if isinstance(v, bool):
                row[k] = g[k] == "True"
            elif isinstance(v, int):
                row[k] = int(g[k])
            elif isinstance(v, float):
                row[k] = float(g[k])
            else:
                row[k] = g[k]
        out.append(row)
    return out


# What the JAX runtime prints when its coordination client aborts the process in shutdown.
TEARDOWN_ABORT = "CoordinationServiceAgent::Shutdown"


@pytest.mark.slow
def test_two_processes_give_one_process_rows(run4, tmp_path):
    """`python -m vaufic_jax.distributed --processes 2` on 8 environments in chunks of 4, one
    CPU device each (vaufic_jax.distributed, batch.running): process 0 writes the folder, with
    every row. Chunk 0 (environments 0-3) ran in process 0 with run4's program on run4's
    environments, so its rows are run4's bit for bit; chunk 1 came from process 1."""
    cmd = [
        sys.executable, "-m", "vaufic_jax.distributed", "--processes", "2", "--",
        sys.executable, str(ROOT / "experiments" / "batch_eval.py"), "--n", "8", "--out",
        str(tmp_path), "--chunk", "4", "--vision", "oracle", "--duration", str(DURATION_S),
        "--seed", str(SEED), "--contact", CFG.contact, "--no-progress",
    ]  # fmt: skip
    env = dict(os.environ, VAUFIC_CPU_DEVICES="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900, cwd=ROOT)
    if proc.returncode != 0 and TEARDOWN_ABORT in proc.stderr:
        # The runtime's teardown aborted a process after the run (twice in the four CI runs
        # of 2026-12-24, not understood: docs/distributed.md, "Not done"): once more, afresh.
        shutil.rmtree(tmp_path)
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows, _ = run4
    got = _csv_rows(tmp_path / "rows.csv", rows + rows)
    assert [r["index"] for r in got] == list(range(8))
    assert all(_diff(g, w) == {} for g, w in zip(got[:4], rows, strict=True))
    assert all(not r["setup_failed"] and not r["chunk_crashed"] for r in got[4:])
    timing = json.loads((tmp_path / "summary.json").read_text())["timing"]
    assert timing["processes"] == 2 and timing["n_chunks"] == 1  # process 0 ran one chunk


@pytest.mark.slow
def test_the_step_env_pressed_into_its_wall_stays_finite():
    """Seed 0's environment 2071 (a 28 mm step, 2.3 mm wide): its pad, blocked by the step's
    wall from the low side, sinks 3-8 mm into it, where the uncapped Hunt-Crossley damping
    (~1500 N s/m) exceeded what the loop's explicit 1 ms step can damp: the joint speeds
    passed the 20 rad/s guard at step 7571-7573 (the one step row of 917 that failed so on
    CPU, in chunks of 62 and of 2). With the damping capped (docs/contact.md, "Deep
    penetration") its first 7.8 s run without failure."""
    cfg = BatchConfig(
        n=10_000, seed=0, vision="oracle", duration_s=7.8, chunk_size=1, contact="smooth"
    )
    rows, _ = evaluate(cfg, indices=np.asarray([2071]), progress=False)
    (r,) = rows
    assert r["kind"] == "step" and not r["setup_failed"]
    assert r["ok_no_failure"] and r["fail_step"] == 7800
