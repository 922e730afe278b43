"""Named wiping scenarios that make each VA-UFIC mechanism act (docs/scenarios.md).

On the paper's surface the loop exercises the paper's mechanisms only at the start:
rho_align rises once and stays at 1, the tanks stay far from their valves. Each entry of
`SCENARIOS` is a surface, a start pose, a wiping policy and controller-parameter overrides
chosen, by measurement, so that one mechanism acts:

    ledge_realign    mid-run misalignment and re-alignment (eqs. error, metric, rhoDot, zeta)
    edge_drop        contact lost at an edge and found again (rho_frc, the force tank)
    tilted_approach  a surface seen tilted before the touch (theta, re-alignment in the air)
    drained_tanks    both tanks start near their lower limits (the valves sigma_i, sigma_f)

    run(scenario, vision=...) -> (Trajectory, C model, None)
    batch(scenarios) -> ScenarioBatch    stacked scenes, policies and params to vmap
    mechanism_metrics(traj, params) -> dict of the trigger figures (docs/scenarios.md)
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vaufic_jax import controller, experiment
from vaufic_jax._pytree import pytree_dataclass
from vaufic_jax.controller import ControllerOptions, ControllerParams, tanks
from vaufic_jax.policy import WipingPolicy, wiping_policy
from vaufic_jax.rollout import Scene
from vaufic_jax.scenes import surfaces

ALIGNED_RHO = 0.99  # rho_align at which the robot counts as aligned (metrics.trajectory_metrics)
RECOVERED_RHO = 0.9  # rho_align at which a re-alignment counts as recovered


@dataclasses.dataclass(frozen=True)
class Scenario:
    """One named scenario.

    surface: builds the (validated) surface. start: the pad's start pose above it.
    policy: `policy.wiping_policy` arguments (force_z_n, radius_m, omega_rad_s, drift_m_s);
      empty: the paper's. params: `controller.make_params` overrides; empty: Table I.
    duration_s: the shortest run in which the mechanism has acted (the tests run this long).
    exercises: what it makes act, one line. checks: what a run must show.
    """

    name: str
    surface: Callable[[], surfaces.Surface]
    start: experiment.StartPose
    exercises: str
    checks: str
    duration_s: float = 20.0
    policy: dict[str, float] = dataclasses.field(default_factory=dict)
    params: dict[str, Any] = dataclasses.field(default_factory=dict)

    def make_params(self) -> ControllerParams:
        return controller.make_params(**self.params)

    def make_policy(self) -> WipingPolicy:
        return wiping_policy(**self.policy)

    def make_scene(self) -> Scene:
        """The scene (surface, start configuration; raises robot.UnreachableError)."""
        s = self.surface()
        return experiment.make_scene(experiment.model_for(s), s, self.start)


def _ledge(height_m: float, y_m: float, width_m: float) -> surfaces.Surface:
    """A 1 cm plate with a ledge rising by height_m across the path at surface-frame y_m."""
    rise = surfaces.step(
        height_m=height_m,
        position_m=-y_m,  # the edge term drops along +u; u = -y makes it rise along +y
        direction_angle_rad=-math.pi / 2,
        width_m=width_m,
        check=False,
    )
    return surfaces.combine(surfaces.flat(0.01, check=False), rise, offset_m=0.01)


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario(
            name="ledge_realign",
            # 4.5 cm ledge, tanh width 2 cm (max slope 1.1), its foot 1 cm ahead of the pad.
            surface=lambda: _ledge(0.045, 0.03, 0.02),
            start=experiment.StartPose(tilt_deg=0.0, clearance_m=0.005),
            # realign_rho 0.1, not 0.005: against a spring-limited misalignment rho_align
            # settles where C ~ C_m, at 0.05 here, and never reaches 0.005 (docs/scenarios.md).
            params=dict(rho_align_0=1.0, realign_rho=0.1),
            exercises="mid-run misalignment: C > C_m against a ledge, rho_align falls, the robot "
            "re-aligns to the seen normal and rho_align recovers",
            checks="rho_align starts at 1, falls to realign_rho, a re-alignment starts (zeta "
            "restarts) after t = 0, rho_align >= 0.9 again within 5 s of it, contact held",
        ),
        Scenario(
            name="edge_drop",
            # Upper level 5.5 cm for y < 0.01 m, a 4.5 cm drop (tanh width 2.5 mm) beyond: the
            # wiping circle (8 cm across) crosses the edge once the robot is aligned.
            surface=lambda: surfaces.step(
                height_m=0.045, position_m=0.01, direction_angle_rad=math.pi / 2, offset_m=0.01
            ),
            start=experiment.StartPose(),
            exercises="contact lost over an edge and found again: rho_frc falls to 0, the force "
            "tank pays for the push towards the lower level",
            checks="after the first contact, contact is lost and regained, several times; "
            "rho_frc reaches 0; S_t,f falls well below its start",
        ),
        Scenario(
            name="tilted_approach",
            # The flank of a wave (amplitude 2 cm, wavelength 0.28 m): 24 deg at y = 0 (slope
            # 0.449, inside the 0.45 limit; a plane that steep would leave [0, 0.06] m), the tool
            # tilted 10 deg the other way 8 cm above it, a gentle 5 N policy: the first vision
            # frame is released (0.3 s) before the touch.
            surface=lambda: surfaces.sinusoid("y", amplitude_m=0.02, wavelength_m=0.28),
            start=experiment.StartPose(xy_s=(0.0, 0.0), tilt_deg=-10.0, clearance_m=0.08),
            policy=dict(force_z_n=5.0),
            duration_s=2.0,
            exercises="a surface seen tilted before the touch: theta (eq. visual_error) enters C "
            "and the re-alignment turns the tool to the seen normal in the air",
            checks="theta > 30 deg before the first contact; the re-alignment starts before the "
            "first contact",
        ),
        Scenario(
            name="drained_tanks",
            # S_t,i(0) = 1.5 J and S_t,f(0) = 1.15 J: both start inside their valve band
            # (S_min + valve_band_j = 1.25 J) or just above it.
            surface=surfaces.paper_surface,
            start=experiment.StartPose(),
            params=dict(x_ti_0=math.sqrt(3.0), x_tf_0=math.sqrt(2.3)),
            duration_s=10.0,
            exercises="the tanks' lower valves: both tanks start near S_min, the stiffness "
            "rise and the approach drain them, sigma_i and sigma_f close",
            checks="both tank levels reach their valve band (sigma < 1) and stay there for a "
            "measurable time; they never go below S_min",
        ),
    )
}


def run(
    scenario: Scenario,
    *,
    vision: str = "oracle",
    duration_s: float | None = None,
    options: ControllerOptions | None = None,
    contact: str = experiment.DEFAULT_CONTACT,
    seed: int = 0,
):
    """`experiment.run` of `scenario` (default duration: `scenario.duration_s`)."""
    return experiment.run(
        scenario.surface(),
        params=scenario.make_params(),
        options=options,
        vision=vision,
        contact=contact,
        duration_s=scenario.duration_s if duration_s is None else duration_s,
        seed=seed,
        start=scenario.start,
        policy=scenario.make_policy(),
    )


@pytree_dataclass
class ScenarioBatch:
    """Scenarios stacked on a leading axis (n,): vmap `rollout.rollout` over all three."""

    scene: Scene
    policy: WipingPolicy
    params: ControllerParams


def batch(scenarios: Sequence[Scenario]) -> ScenarioBatch:
    """Stack the scenes, policies and params of `scenarios` (leading axis: scenario)."""
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    return ScenarioBatch(
        scene=stack([s.make_scene() for s in scenarios]),
        policy=stack([s.make_policy() for s in scenarios]),
        params=stack([s.make_params() for s in scenarios]),
    )


def _time_s(t_s: np.ndarray, mask: np.ndarray) -> float:
    """Total time (s) of the recorded samples where mask holds."""
    dt = float(t_s[1] - t_s[0]) if t_s.size > 1 else 0.0
    return float(mask.sum()) * dt


def _first(t_s: np.ndarray, mask: np.ndarray) -> float | None:
    return float(t_s[np.argmax(mask)]) if mask.any() else None


def mechanism_metrics(traj: Any, params: ControllerParams) -> dict[str, Any]:
    """The figures that show each mechanism acting, from one recorded trajectory.

    Re-alignment starts are the samples where zeta (eq. zeta) restarts from 0. Tank valves:
    sigma(S) recomputed from the recorded level (`tanks.valves`; the discrete budget cap can
    only lower it further).
    """
    tr = {k: np.asarray(v) for k, v in vars(traj).items() if k != "ledger"}
    t = tr["t_s"]
    rho = tr["rho_align"]
    contact = tr["in_contact"].astype(bool)
    first_contact = _first(t, contact)
    i_c = int(np.argmax(contact)) if contact.any() else len(t)
    after_c = contact[i_c:]
    # Contact lost after the first touch and regained after the loss.
    lost = ~after_c
    i_lost = int(np.argmax(lost)) if lost.any() else None
    regained = i_lost is not None and bool(after_c[i_lost:].any())
    episodes = int(np.sum(np.diff(after_c.astype(np.int8)) == -1))

    aligned = rho >= ALIGNED_RHO
    i_a = int(np.argmax(aligned)) if aligned.any() else None
    zeta = tr["zeta"]
    starts = np.nonzero(zeta[1:] < zeta[:-1] - 0.5)[0] + 1
    starts_s = [float(t[i]) for i in starts]
    out: dict[str, Any] = {
        "first_contact_s": first_contact,
        "contact_loss_fraction": float(lost.mean()) if after_c.size else 1.0,
        "contact_lost_s": float(t[i_c + i_lost]) if i_lost is not None else None,
        "contact_regained": regained,
        "contact_loss_episodes": episodes,
        "contact_at_end": bool(contact[-1]),
        "rho_frc_min": float(tr["rho_frc"].min()),
        "rho_frc_min_at_s": float(t[np.argmin(tr["rho_frc"])]),
        "realign_starts_s": starts_s,
        "theta_max_before_contact_deg": float(np.degrees(tr["theta_rad"][:i_c].max()))
        if i_c > 0
        else None,
        "C_theta_before_contact": float((params.xi * tr["theta_rad"][:i_c]).max())
        if i_c > 0
        else None,
        "aligned_at_s": float(t[i_a]) if i_a is not None else None,
        "rho_align_final": float(rho[-1]),
        "realign_rho": float(params.realign_rho),
    }
    if i_a is not None:
        i_min = i_a + int(np.argmin(rho[i_a:]))
        mid = [s for s in starts_s if s > t[i_a]]
        out["rho_align_min_after_aligned"] = float(rho[i_min])
        out["rho_align_min_at_s"] = float(t[i_min])
        out["C_max_after_aligned"] = float(tr["C"][i_a:].max())
        out["C_over_C_m_after_aligned_s"] = _time_s(t, (tr["C"] > params.C_m) & (t >= t[i_a]))
        out["realign_after_aligned_s"] = mid[0] if mid else None
        if mid:
            back = (t >= mid[0]) & (rho >= RECOVERED_RHO)
            t_back = _first(t, back)
            out["recovered_at_s"] = t_back
            out["recovery_time_s"] = None if t_back is None else t_back - mid[0]
    if after_c.size:
        f_true = tr["f_true_ee"][i_c:, 2][after_c]
        out["force_true_in_contact_n"] = {"mean": float(f_true.mean()), "min": float(f_true.min())}
    for tank, S_min, S_max in (
        ("ti", params.S_ti_min_j, params.S_ti_max_j),
        ("tf", params.S_tf_min_j, params.S_tf_max_j),
    ):
        S = tr[f"S_{tank}_j"]
        sigma, _ = tanks.valves(jnp.asarray(S), S_min, S_max, params.valve_band_j)
        sigma = np.asarray(sigma)
        out[f"S_{tank}_min_j"] = float(S.min())
        out[f"S_{tank}_start_j"] = float(S[0])
        out[f"sigma_{tank}_below_1_s"] = _time_s(t, sigma < 1.0)
        out[f"sigma_{tank}_below_half_s"] = _time_s(t, sigma < 0.5)
        out[f"sigma_{tank}_min"] = float(sigma.min())
    out["failed"] = bool(tr["failed"])
    return out
