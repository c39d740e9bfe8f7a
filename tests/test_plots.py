"""Figures (mfneupan_jax.plots): what each panel draws, from plain result dicts."""

import numpy as np
import pytest

from mfneupan_jax.plots import OUTCOME_COLORS, comparison_figure, episodes_figure, training_figure
from mfneupan_jax.sim.stats import compare_episodes


def _ep(seed, outcome, path, traj=True):
    e = {"seed": seed, "success": outcome == "S", "collision": outcome == "C", "timeout": outcome == "T",
         "path_length_m": path, "steps": 10}
    if traj:
        t = np.linspace(0, 1, 11)
        e["trajectory"] = np.stack([t * path, np.full_like(t, seed), t], 1).tolist()
        e["route"] = [[0.0, 0.0], [10.0, 0.0]]
        e["obstacles"] = [{"static": True, "outline": [[3, 1], [4, 1], [4, 2], [3, 2], [3, 1]]},
                          {"static": False, "outline": [[6, -1], [7, -1], [7, 0], [6, -1]]}]
    return e


def test_episodes_figure_draws_each_path_in_its_outcome_colour(tmp_path):
    eps = [_ep(0, "S", 10.0), dict(_ep(1, "C", 4.0), collision_step=4), _ep(2, "T", 7.0),
           _ep(3, "S", 9.0, traj=False)]
    summary = {"episodes": 4, "success": 2, "collision": 1, "timeout": 1, "success_rate_ci95": [0.15, 0.85]}
    fig = episodes_figure({"episodes": eps, "summary": summary})
    ax, bx = fig.axes[:2]
    paths = [ln for ln in ax.lines if ln.get_color() in OUTCOME_COLORS.values()
             and ln.get_marker() in ("None", "")]
    # one path per recorded episode, in its outcome's colour, line styles apart
    assert [ln.get_color() for ln in paths] == [
        OUTCOME_COLORS["success"], OUTCOME_COLORS["collision"], OUTCOME_COLORS["timeout"]]
    assert len({ln.get_linestyle() for ln in paths}) == 3
    # each path is labelled with its seed; the legend explains the markers
    assert sorted(t.get_text() for t in ax.texts) == ["0", "1", "2"]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert {"start", "collision", "static obstacle", "moving obstacle (at start)", "route"} <= set(labels)
    (mark,) = [ln for ln in ax.lines if ln.get_marker() == "x"]  # where the collision was flagged
    np.testing.assert_allclose([mark.get_xdata()[0], mark.get_ydata()[0]], [4.0 * 0.4, 1.0])
    assert len(ax.patches) == 1  # the static obstacle, filled
    bars = bx.patches
    assert [b.get_height() for b in bars] == [10.0, 4.0, 7.0, 9.0]
    assert "success 2/4" in bx.get_title()
    fig.savefig(tmp_path / "e.png")


def test_training_figure_curves_and_bad_input():
    hist = [{"step": s, "loss": 1.0 / s, "mu": 0.5 / s, "dist": 0.1 / s, "lam": 0.0, "obj": 0.2 / s,
             "lr": 1e-3} for s in (10, 20, 30)]
    fig = training_figure(hist)
    ax = fig.axes[0]
    assert [ln.get_label() for ln in ax.lines] == ["loss", "mu", "dist", "lam", "obj"]
    np.testing.assert_allclose(ax.lines[0].get_ydata(), [0.1, 0.05, 1 / 30])
    assert ax.get_yscale() == "log" and len(fig.axes) == 2  # the learning-rate twin axis
    with pytest.raises(ValueError, match="empty"):
        training_figure([])
    # a run shorter than log_every logs one record: it is drawn as a point, not an empty line
    fig = training_figure(hist[:1])
    assert all(ln.get_marker() == "o" for ln in fig.axes[0].lines)


def test_tuning_figure_shows_the_final_weights_after_one_iteration():
    from mfneupan_jax.plots import tuning_figure

    hist = [{"iteration": 0, "loss": 1.0, "loss_min": 0.9, "loss_max": 1.1, "rho_1": 400.0}]
    fig = tuning_figure(hist, ["rho_1"], final={"rho_1": 450.0})
    ax = fig.axes[1]
    xs = np.concatenate([ln.get_xdata() for ln in ax.lines])
    ys = np.concatenate([ln.get_ydata() for ln in ax.lines])
    assert 450.0 in ys and 1 in xs  # the weight after the update, one iteration on


def test_comparison_figure_outcome_grid_and_path_scatter(tmp_path):
    a = [_ep(s, o, 10.0 + s, traj=False) for s, o in enumerate("SSCST")]
    b = [_ep(s, o, 11.0 + s, traj=False) for s, o in enumerate("SCSSS")]
    r = compare_episodes(a, b, n_boot=100)
    fig = comparison_figure(r, "base", "variant")
    grid, scatter = fig.axes[:2]
    assert len(grid.patches) == 2 * 5
    (pts,) = scatter.collections
    np.testing.assert_allclose(pts.get_offsets(), [[10, 11], [13, 14]])  # seeds 0 and 3
    assert "McNemar" in grid.get_title() and "+" in scatter.get_title()
    fig.savefig(tmp_path / "c.png")
    none = compare_episodes([_ep(0, "C", 1.0, traj=False)], [_ep(0, "S", 1.0, traj=False)])
    assert "no seed" in comparison_figure(none).axes[1].get_title()
