"""The Fig. 3 identification study's scoring (experiments/studies/fig3_identification):
every variant builds, groups share one static loop configuration, and the checks read a
synthetic trajectory that acts as the paper describes (no rollout: fast)."""

import importlib.util
import pathlib
import sys

import numpy as np
import pytest

from vaufic_jax import controller, experiment, metrics, rollout

SCRIPT = (
    pathlib.Path(__file__).resolve().parents[2]
    / "experiments/studies/fig3_identification/fig3_identification.py"
)


@pytest.fixture(scope="module")
def study():
    spec = importlib.util.spec_from_file_location("fig3_identification", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses resolve their annotations there
    try:
        spec.loader.exec_module(mod)
        yield mod
    finally:
        sys.modules.pop(spec.name, None)


def test_every_variant_builds_and_groups_share_their_static_config(study):
    vs = study.variants()
    names = [v.name for v in vs]
    assert len(names) == len(set(names))
    for v in vs:
        controller.make_params(**v.params)
        experiment.StartPose(**v.start)
    for g, members in study.groups_of(vs).items():
        configs = {study._loop_config(v) for v in members}
        assert len(configs) == 1, g  # one compile per group


def _described(n=2000, dt=0.01):
    """A trajectory acting as Fig. 3's description: rho_align full at 4 s, dips to 0.2 at
    8-9 s with a re-alignment at 8.5 s, rho_frc below 0.9 where the surface descends and
    back to 1 after; the tool on its path (errors of a few mm), 15 N, tanks full."""
    t = np.arange(n) * dt
    ra = np.clip(t / 4.0, 0, 1)
    ra = np.where((t > 8) & (t < 9), 0.2, ra)
    zeta = np.ones(n)
    zeta[(t >= 8.5) & (t < 9.5)] = 0.5
    height = 0.02 + 0.01 * np.sin(t)  # descends where cos t < 0
    rf = np.where((np.cos(t) < 0) & (t > 8) & (t < 10), 0.5, 1.0)
    p = np.zeros((n, 3))
    pd = p + 0.002
    f = np.zeros((n, 6))
    f[:, 2] = 15.0 * rf
    fd = np.zeros((n, 6))
    fd[:, 2] = 15.0
    R = np.broadcast_to(np.diag([1.0, -1.0, -1.0]), (n, 3, 3)).copy()
    normal = np.broadcast_to([0.0, 0.0, 1.0], (n, 3)).copy()
    return dict(
        t_s=t, q=np.zeros((n, 7)), p_0_ee=p, R_0_ee=R, p_0_d=pd, x_err_ee=np.zeros((n, 6)),
        f_ext_ee=f, f_true_ee=f, f_d_ee=fd, rho_align=ra, rho_frc=rf, C=np.full(n, 0.1),
        theta_rad=np.zeros(n), zeta=zeta, S_ti_j=np.full(n, 24.5), S_tf_j=np.full(n, 2.0),
        tau_nm=np.zeros((n, 7)), surface_normal_0=normal, surface_height_m=height,
        in_contact=np.ones(n, bool), failed=np.asarray(False), fail_step=np.asarray(n),
    )  # fmt: skip


def test_checks_pass_on_a_trajectory_acting_as_described(study):
    tr = _described()
    rollout.Trajectory(**tr, ledger=None)  # the fields the loop records
    out = study.score(tr, controller.make_params())
    assert all(out["checks"].values()), out["checks"]
    assert out["wiping"]["realign_starts_s"] == pytest.approx([8.5])


def test_checks_fail_on_the_baseline_shape(study):
    """rho_align full at 7.7 s and never again below 0.5, no re-alignment after the start."""
    tr = _described()
    t = tr["t_s"]
    tr["rho_align"] = np.clip(np.exp(t - 7.7), 0, 1)
    tr["zeta"] = np.where((t > 0.3) & (t < 1.3), 0.5, 1.0)
    tr["rho_frc"] = np.ones_like(t)
    checks = study.score(tr, controller.make_params())["checks"]
    assert not checks["rho_align_1_by_5s"] and not checks["rho_align_dips_mid_run"]
    assert not checks["realign_mid_run"] and not checks["rho_frc_falls_descending"]
    assert metrics.ALIGNED_RHO == 0.99  # the dip counts from where rho_align is full


def test_decomposition_adds_up_to_C(study):
    rng = np.random.default_rng(0)
    n = 50
    f, x, th, ls = (
        rng.normal(size=(n, 6)),
        0.01 * rng.normal(size=(n, 6)),
        rng.random(n),
        rng.random(n),
    )
    p = controller.make_params()
    C = np.abs(float(p.alpha) * np.abs(np.sum(f * x, -1)) + float(p.xi) * th + float(p.gamma) * ls)
    parts = study.decompose_C({"f_ext_ee": f, "x_err_ee": x, "theta_rad": th, "C": C}, p)
    np.testing.assert_allclose(parts["gamma_ls"], float(p.gamma) * ls, atol=1e-12)
    np.testing.assert_allclose(parts["tactile_trans"] + parts["tactile_rot"], np.sum(f * x, -1))
