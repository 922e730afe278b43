"""The figures (vaufic_jax.plots) say what they promise, on synthetic trajectories (no
rollout): Fig. 3's motion-error panels in mm, the impact inside the force inset while the
main force axis keeps the tracking readable, each tank on its own axis with its four limits
labelled with their values, re-alignment windows shaded; Fig. 2 in mm on both axes; the
per-kind success bars' labels apart from each other at 11 kinds (text bounding boxes)."""

import json
import pathlib
import shutil
import types

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest
from vaufic_jax.scenes import KINDS, surfaces

from vaufic_jax import controller, metrics, plots

ROOT = pathlib.Path(__file__).resolve().parents[2]
PEAK_N = 87.0  # the synthetic impact (the paper experiment's is 87.5 N)
F_D_N = 15.0


def _trajectory(n: int = 400, dt_s: float = 0.05):
    """n samples dt_s apart (20 s): the ee 2 cm above a flat surface at x = 0.55 m, down to it
    at 0.2 s; a true-force spike of PEAK_N at 0.3 s, then 15 N with small ripples; a
    re-alignment over [1, 2) s (zeta ramps 0 -> 1); a motion error of 10 mm in x, 5 mm in y
    and 2 mm in z; S_t,i falling from 25 J to 17 J, S_t,f from 2 J to 1.6 J."""
    t = np.arange(n) * dt_s
    contact = t >= 0.2
    f_z = np.where(contact, F_D_N + 0.3 * np.sin(t), 0.0)
    f_z[np.argmin(np.abs(t - 0.3))] = PEAK_N
    f = np.zeros((n, 6))
    f[:, 2] = f_z
    f[:, 0], f[:, 1] = 7.0 * np.sin(2 * t), 8.0 * np.cos(2 * t)
    p_d = np.stack([0.55 + 0.04 * np.sin(2 * t), 0.04 * (np.cos(2 * t) - 1), 0.02 + 0 * t], -1)
    p = p_d + np.array([0.010, 0.005, 0.002]) * np.sin(3 * t)[:, None]
    zeta = np.where((t >= 1.0) & (t < 2.0), t - 1.0, 1.0)
    rho = np.clip(t / 8.0, 0.0, 1.0)
    return types.SimpleNamespace(
        t_s=t, p_0_ee=p, p_0_d=p_d, R_0_ee=np.tile(np.eye(3), (n, 1, 1)),
        f_ext_ee=f, f_true_ee=f.copy(), f_d_ee=np.tile([0, 0, F_D_N, 0, 0, 0], (n, 1)),
        rho_align=rho, rho_frc=np.ones(n), zeta=zeta, theta_rad=np.full(n, 0.05),
        S_ti_j=np.linspace(25.0, 17.0, n), S_tf_j=np.linspace(2.0, 1.6, n),
        in_contact=contact, C=np.zeros(n),
    )  # fmt: skip


@pytest.fixture
def captured(monkeypatch):
    """The figures the plot functions save, drawn (so text extents are known) but kept open."""
    figs = []

    def keep(fig, path, dpi=120):
        fig.savefig(path, dpi=40)  # drawn (layout done), quickly; the figure's dpi stays
        figs.append(fig)

    monkeypatch.setattr(plots, "save_figure", keep)
    yield figs
    for fig in figs:
        plots.plt.close(fig)


def _axis(fig, ylabel_part: str):
    (ax,) = [a for a in fig.axes if ylabel_part in a.get_ylabel()]
    return ax


def _texts(fig) -> list[str]:
    """Every text drawn in the figure's axes and their insets."""
    axes = [*fig.axes, *(c for a in fig.axes for c in a.child_axes)]
    return [t.get_text() for a in axes for t in a.texts]


@pytest.mark.parametrize("scenario", [False, True], ids=["fig3", "scenario"])
def test_fig3_errors_impact_tanks(tmp_path, captured, scenario):
    params = controller.make_params()
    tr = _trajectory()
    path = tmp_path / "fig3.png"
    if scenario:
        plots.plot_scenario_panels(tr, params, path, realign_starts_s=[1.0], title="s")
    else:
        plots.plot_panels(tr, params, path)
    assert path.stat().st_size > 0
    (fig,) = captured
    # The paper's time axis.
    assert fig.axes[-1].get_xlim()[0] <= 0.0 and fig.axes[-1].get_xlim()[1] >= 19.95
    # b') the motion error per axis, x - x_d in mm: its curves are the error, not positions.
    err = _axis(fig, "x_d")
    assert "[mm]" in err.get_ylabel()
    lines = [ln for ln in err.get_lines() if ln.get_label().startswith(r"$\tilde{x}")]
    assert len(lines) == 3
    for i, ln in enumerate(lines):
        np.testing.assert_allclose(ln.get_ydata(), 1e3 * (tr.p_0_ee[:, i] - tr.p_0_d[:, i]))
    lo, hi = err.get_ylim()
    assert lo < -9.0 and hi > 9.0 and hi - lo < 60.0  # a 10 mm error fills the axis
    # c) the tracking readable on the main axis, the impact inside the inset.
    force = _axis(fig, "f_z")
    lo, hi = force.get_ylim()
    assert lo <= 0.0 < F_D_N < hi <= 2 * F_D_N
    (inset,) = force.child_axes
    assert inset.get_ylim()[1] > PEAK_N
    t_pk, f_pk = plots.impact(vars(tr))
    assert f_pk == pytest.approx(PEAK_N) and t_pk == pytest.approx(0.3)
    assert inset.get_xlim()[0] <= t_pk <= inset.get_xlim()[1]
    assert any(f"{PEAK_N:.1f} N" in s for s in _texts(fig))
    # d) each tank on its own axis, both limits inside it and labelled with their values.
    for name, level, up, low in (
        ("S_{t,i}", tr.S_ti_j, params.S_ti_max_j, params.S_ti_min_j),
        ("S_{t,f}", tr.S_tf_j, params.S_tf_max_j, params.S_tf_min_j),
    ):
        ax = _axis(fig, name)
        lo, hi = ax.get_ylim()
        assert lo < min(float(low), level.min()) and hi > max(float(up), level.max())
        labels = [t.get_text() for t in ax.texts]
        for where, v in (("upper", up), ("lower", low)):
            want = (where, name[1:], f"= {float(v):g} J")  # name[1:]: after the bar over S
            assert any(all(w in s for w in want) for s in labels), labels
    # S_t,f's own axis resolves its 0.4 J fall (not flattened against S_t,i's 32 J scale).
    lo, hi = _axis(fig, "S_{t,f}").get_ylim()
    assert hi - lo < 3.0
    # The re-alignment window [1, 2) s shaded in every panel.
    assert plots.realign_windows(tr.t_s, tr.zeta) == [(1.0, pytest.approx(2.0))]
    for ax in (a for a in fig.axes if a.yaxis.get_label_position() == "left"):  # no twins
        spans = [p for p in ax.patches if p.get_x() == pytest.approx(1.0)]
        assert spans, ax.get_ylabel()


def test_force_panel_without_contact_has_no_inset():
    tr = _trajectory()
    tr.in_contact = np.zeros_like(tr.in_contact)
    assert plots.impact(vars(tr)) is None
    fig, ax = plots.plt.subplots()
    plots._force_panel(ax, vars(tr))
    assert not ax.child_axes
    plots.plt.close(fig)


def test_impact_matches_the_metric():
    tr = _trajectory()
    tr.failed, tr.tau_nm, tr.surface_normal_0 = (
        False,
        np.zeros((400, 7)),
        np.tile([0, 0, 1], (400, 1)),
    )
    assert plots.impact(vars(tr))[1] == pytest.approx(
        metrics.trajectory_metrics(tr)["impact_peak_n"]
    )


def test_fig2_one_unit(tmp_path, captured):
    tr = _trajectory()
    plots.plot_yz(tr, surfaces.paper_surface(), tmp_path / "fig2.png")
    (fig,) = captured
    (ax,) = fig.axes
    assert "[mm]" in ax.get_xlabel() and "[mm]" in ax.get_ylabel()
    assert "[m]" not in ax.get_xlabel() + ax.get_ylabel()
    path = next(ln for ln in ax.get_lines() if ln.get_label() == "ee (tool pad)")
    np.testing.assert_allclose(path.get_xdata(), 1e3 * tr.p_0_ee[:, 1])
    np.testing.assert_allclose(path.get_ydata(), 1e3 * tr.p_0_ee[:, 2])
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any(" mm" in s for s in legend if "surface" in s)
    assert not any(" m " in s or s.endswith(" m") for s in legend)


def _overlaps(boxes) -> list[tuple[int, int]]:
    return [
        (i, j)
        for i in range(len(boxes))
        for j in range(i + 1, len(boxes))
        if boxes[i].overlaps(boxes[j])
    ]


def test_success_by_kind_labels_apart_at_11_kinds(tmp_path, captured):
    assert len(KINDS) == 11
    per_kind = {k: {"n": 900 + i, "n_success": 900 + i - (i == 1) * 2} for i, k in enumerate(KINDS)}
    plots.plot_success_by_kind(per_kind, tmp_path / "k.png")
    (fig,) = captured
    (ax,) = fig.axes
    fig.canvas.draw()  # at the figure's own dpi: the extents the saved PNG has
    r = fig.canvas.get_renderer()
    ticks = [t for t in ax.get_yticklabels() if t.get_text()]
    assert [t.get_text() for t in ticks] == list(KINDS)
    values = list(ax.texts)
    assert len(values) == 11
    assert "899 / 901, 99.8 %" in [t.get_text() for t in values]
    for group in (ticks, values):
        boxes = [t.get_window_extent(r) for t in group]
        assert not _overlaps(boxes)
        fig_box = fig.bbox
        for b in boxes:  # nothing cut off at the figure's edge
            assert b.x0 >= fig_box.x0 and b.x1 <= fig_box.x1
            assert b.y0 >= fig_box.y0 and b.y1 <= fig_box.y1
    # Kind names and values never cover each other (the names left of the axes).
    assert max(t.get_window_extent(r).x1 for t in ticks) <= ax.get_window_extent(r).x0


def test_replot_batch_from_the_committed_summary(tmp_path, captured):
    src = ROOT / "experiments/results/batch_h100_smooth_10k/summary.json"
    if not src.exists():
        pytest.skip("the 10k batch folder moved")
    shutil.copy(src, tmp_path / "summary.json")
    (path,) = plots.replot_batch(tmp_path)
    assert path == tmp_path / "dist_success_by_kind.png" and path.stat().st_size > 0
    (fig,) = captured
    per_kind = json.loads(src.read_text())["per_kind"]
    texts = [t.get_text() for t in fig.axes[0].texts]
    for k, v in per_kind.items():
        assert any(s.startswith(f"{v['n_success']} / {v['n']},") for s in texts), k


def test_success_by_kind_never_rounds_a_failure_to_100(tmp_path, captured):
    plots.plot_success_by_kind({"flat": {"n": 10000, "n_success": 9999}}, tmp_path / "k.png")
    assert [t.get_text() for t in captured[0].axes[0].texts] == ["9999 / 10000, 99.99 %"]


def test_batch_distributions_draw_the_per_kind_bars(tmp_path, captured):
    """batch.plot_distributions (the batch folder's figures) counts successes per kind from
    its rows and draws them with plot_success_by_kind."""
    from vaufic_jax.batch import reporting

    cols = ("force_mae_n", "alignment_mean_deg", "contact_loss_fraction",
            *(f"motion_mae_{a}_mm" for a in "xyz"),
            *(f"tank_{t}_margin_low_j" for t in ("impedance", "force")))  # fmt: skip
    rows = [
        {"kind": k, "setup_failed": False, "failed": False, "success": not (k == "step" and j),
         **dict.fromkeys(cols, 1.0 + j)}
        for k in KINDS for j in range(2)
    ]  # fmt: skip
    paths = reporting.plot_distributions(rows, tmp_path)
    assert [p.name for p in paths] == list(reporting.DIST_FILES)
    texts = [t.get_text() for t in captured[-1].axes[0].texts]
    assert texts == ["1 / 2, 50.0 %" if k == "step" else "2 / 2, 100.0 %" for k in KINDS]


def test_impact_inset_goes_where_it_hides_no_force():
    """A force that drops to 0 N over the second half (contact lost) keeps the inset off
    the lower right; one tracked at 5 N sends it above the line."""
    t = np.linspace(0, 20, 2001)
    xlim, ylim = (-0.2, 20.2), (-1.0, 20.0)
    dropped = np.where(t < 10, 15.0, 0.0)
    box = plots._inset_box(t, [dropped], xlim, ylim)
    assert box != plots.INSET_BOXES[0]
    x0, y0, w, h = box
    fx, fy = (t - xlim[0]) / (xlim[1] - xlim[0]), (dropped - ylim[0]) / (ylim[1] - ylim[0])
    assert not np.any((fx > x0) & (fx < x0 + w) & (fy > y0) & (fy < y0 + h))
    x0, y0, _, _ = plots._inset_box(t, [np.full(t.size, 5.0)], xlim, ylim)
    assert (5.0 - ylim[0]) / (ylim[1] - ylim[0]) < y0
