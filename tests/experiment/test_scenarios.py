"""The named scenarios (vaufic_jax.scenarios, docs/scenarios.md): each builds (valid surface,
reachable start, valid parameters), the batch stacks, `mechanism_metrics` reads known signals
right, and (slow) each run shows the mechanism its entry claims, with margins taken from the
measured figures of docs/scenarios.md."""

import math
import types

import jax
import numpy as np
import pytest
from vaufic_jax.scenes import surfaces

from vaufic_jax import controller, experiment, robot, rollout, scenarios

NAMES = sorted(scenarios.SCENARIOS)


def test_the_table_names_its_entries_and_says_what_they_exercise():
    assert set(NAMES) == {"ledge_realign", "edge_drop", "tilted_approach", "drained_tanks"}
    for name, sc in scenarios.SCENARIOS.items():
        assert sc.name == name
        assert sc.exercises and sc.checks
        assert 0 < sc.duration_s <= 20.0


@pytest.mark.parametrize("name", NAMES)
def test_scenario_builds_a_valid_surface_a_reachable_start_and_valid_params(name):
    sc = scenarios.SCENARIOS[name]
    s = sc.surface()
    surfaces.validate(s)  # constructors validate too; the table must not bypass them
    cm = experiment.model_for(s)
    q0 = experiment.start_configuration(cm, s, sc.start)  # raises UnreachableError
    lo, hi = robot.JOINT_POS_LIMITS_RAD.T
    assert np.all((q0 >= lo) & (q0 <= hi))
    scene = sc.make_scene()
    np.testing.assert_allclose(np.asarray(scene.q0), q0, atol=1e-6)
    sc.make_params()  # validated by make_params (InvalidParameterError otherwise)
    policy = sc.make_policy()
    assert policy.force_ee.shape == (6,)


def test_batch_stacks_scenes_policies_and_params_on_one_leading_axis():
    scs = [scenarios.SCENARIOS[n] for n in NAMES]
    b = scenarios.batch(scs)
    n = len(scs)
    assert b.scene.q0.shape == (n, robot.N_JOINTS)
    assert b.scene.surface.batch_shape == (n,)
    assert b.policy.force_ee.shape == (n, 6)
    assert b.policy.radius_m.shape == (n,)
    assert b.params.K_max_ee.shape == (n, 6)
    assert b.params.realign_rho.shape == (n,)
    for i, sc in enumerate(scs):  # row i is scenario i's own values
        one = jax.tree.map(lambda a, i=i: a[i], b)
        np.testing.assert_array_equal(one.params.x_ti_0, sc.make_params().x_ti_0)
        np.testing.assert_array_equal(one.policy.force_ee, sc.make_policy().force_ee)
        np.testing.assert_array_equal(one.scene.surface.step_height_m, sc.surface().step_height_m)


def _synthetic_trajectory(params):
    """Known signals, 0.01 s apart over 10 s: aligned at 1 s, a re-alignment starting at 4 s
    (zeta restarts), rho_align back at 0.9 at 6 s; contact from 0.5 s, lost over [7, 7.5) s;
    S_t,i inside its valve band over [8, 9) s; theta 0.5 rad before the contact."""
    t = np.arange(1000) * 0.01
    rho = np.clip(t, 0.0, 1.0)
    rho = np.where((t >= 3.0) & (t < 4.0), 1.0 - 0.95 * (t - 3.0), rho)
    rho = np.where((t >= 4.0) & (t < 6.0), 0.05 + 0.425 * (t - 4.0), rho)
    zeta = np.where(t >= 4.0, np.clip(t - 4.0, 0.0, 1.0), 1.0)
    contact = (t >= 0.5) & ~((t >= 7.0) & (t < 7.5))
    S_ti = np.where((t >= 8.0) & (t < 9.0), float(params.S_ti_min_j) + 0.1, 20.0)
    n = t.size
    return types.SimpleNamespace(
        t_s=t, rho_align=rho, rho_frc=np.ones(n), C=np.where(rho < 1.0, 2.0, 0.1), zeta=zeta,
        theta_rad=np.where(t < 0.5, 0.5, 0.0), in_contact=contact,
        f_true_ee=np.tile([0.0, 0.0, 15.0, 0.0, 0.0, 0.0], (n, 1)), S_ti_j=S_ti,
        S_tf_j=np.full(n, 2.0), failed=np.asarray(False),
    )  # fmt: skip


def test_mechanism_metrics_reads_known_signals():
    params = controller.make_params()
    m = scenarios.mechanism_metrics(_synthetic_trajectory(params), params)
    assert m["aligned_at_s"] == pytest.approx(0.99)
    assert m["realign_after_aligned_s"] == pytest.approx(4.0)
    assert m["recovery_time_s"] == pytest.approx(2.0, abs=0.015)
    assert m["rho_align_min_after_aligned"] == pytest.approx(0.05, abs=1e-9)
    assert m["first_contact_s"] == pytest.approx(0.5)
    assert m["contact_lost_s"] == pytest.approx(7.0)
    assert m["contact_regained"] and m["contact_at_end"]
    assert m["contact_loss_episodes"] == 1
    assert m["contact_loss_fraction"] == pytest.approx(50 / 950)
    assert m["theta_max_before_contact_deg"] == pytest.approx(math.degrees(0.5))
    # 0.1 J above S_min is inside the 0.25 J band: sigma = (1 - cos(0.4 pi)) / 2 < 1 for 1 s.
    assert m["sigma_ti_below_1_s"] == pytest.approx(1.0, abs=1e-9)
    assert m["sigma_ti_min"] == pytest.approx(0.5 * (1 - math.cos(0.4 * math.pi)), rel=1e-5)
    assert m["sigma_tf_below_1_s"] == 0.0


# ----------------------------------------------------------------------------------------------
# Slow: each scenario run (oracle vision, the scenario's duration) shows its mechanism.
# Margins: the measured value (docs/scenarios.md, oracle and jax vision) against the bound.


@pytest.fixture(scope="module")
def runs():
    cache = {}

    def get(name):
        if name not in cache:
            sc = scenarios.SCENARIOS[name]
            tr, _, _ = scenarios.run(sc, vision="oracle")
            tr = jax.tree.map(np.asarray, tr)
            assert not bool(tr.failed)
            cache[name] = scenarios.mechanism_metrics(tr, sc.make_params())
        return cache[name]

    return get


@pytest.mark.slow
def test_ledge_realign_falls_realigns_and_recovers_with_contact_held(runs):
    m = runs("ledge_realign")
    p = scenarios.SCENARIOS["ledge_realign"].make_params()
    assert m["aligned_at_s"] <= 0.02  # starts aligned
    # A rotation starts only when rho_align <= realign_rho in the loop; the record (every
    # 10 ms) sees the minimum within dt * |h| rho ~ 2e-3 of it (measured 0.1002).
    assert m["realign_after_aligned_s"] is not None  # measured 11.3 s
    assert m["rho_align_min_after_aligned"] <= 1.2 * float(p.realign_rho)
    assert m["recovery_time_s"] <= 5.0  # measured 3.2 s (oracle), 3.4 s (jax)
    assert m["rho_align_final"] > 0.9  # measured 1.0
    assert m["contact_loss_fraction"] <= 0.02  # measured 0
    assert abs(m["force_true_in_contact_n"]["mean"] - 15.0) < 1.5  # measured 15.05 N


@pytest.mark.slow
def test_edge_drop_loses_and_finds_contact_and_the_force_tank_pays(runs):
    m = runs("edge_drop")
    assert m["contact_lost_s"] is not None and m["contact_regained"]
    assert m["contact_loss_episodes"] >= 3  # measured 9
    assert m["contact_loss_fraction"] > 0.05  # measured 0.21
    assert m["rho_frc_min"] < 0.05  # measured 0.0
    assert m["S_tf_min_j"] < m["S_tf_start_j"] - 0.3  # measured 1.21 J from 2.0 J


@pytest.mark.slow
def test_tilted_approach_sees_the_tilt_and_turns_before_the_touch(runs):
    m = runs("tilted_approach")
    # 24.2 deg flank + 10 deg tool tilt = 34.2 deg geometrically; measured 34.1 deg.
    assert m["theta_max_before_contact_deg"] > 30.0
    assert m["C_theta_before_contact"] > 0.04  # xi theta = 0.08 * 0.596 rad
    assert m["realign_starts_s"][0] < m["first_contact_s"]  # measured 0.31 s < 0.43 s


@pytest.mark.slow
def test_drained_tanks_close_their_valves_and_never_cross_their_limits(runs):
    m = runs("drained_tanks")
    p = scenarios.SCENARIOS["drained_tanks"].make_params()
    assert m["sigma_ti_below_half_s"] > 1.0  # measured 2.6 s of the 10 s run
    assert m["sigma_tf_below_1_s"] > 5.0  # measured 10 s (starts inside the band)
    assert m["S_ti_min_j"] >= float(p.S_ti_min_j) - 1e-6
    assert m["S_tf_min_j"] >= float(p.S_tf_min_j) - 1e-6


@pytest.mark.slow
def test_the_batch_vmaps_through_the_loop():
    """The lead's use: one vmapped rollout over the stacked scenes, policies and params."""
    scs = [scenarios.SCENARIOS[n] for n in NAMES]
    b = scenarios.batch(scs)
    cfg = rollout.LoopConfig(duration_s=0.05, vision="oracle")
    m = rollout.put_model(robot.load_model())
    keys = jax.random.split(jax.random.PRNGKey(0), len(scs))
    fn = jax.jit(jax.vmap(lambda p, s, pol, k: rollout.rollout(p, s, pol, k, model=m, config=cfg)))
    tr = fn(b.params, b.scene, b.policy, keys)
    assert tr.rho_align.shape == (len(scs), cfg.n_steps // cfg.record_every)
    assert not np.any(np.asarray(tr.failed))
    # Row i starts from scenario i's own rho_align(0) and tank levels.
    for i, sc in enumerate(scs):
        p = sc.make_params()
        assert float(tr.rho_align[i, 0]) == pytest.approx(float(p.rho_align_0), abs=1e-3)
