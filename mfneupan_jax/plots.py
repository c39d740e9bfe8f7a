"""Figures of results: closed-loop episodes, DUNE training curves, run comparisons.

Each function takes plain data (the dicts the entry points write as JSON) and returns a
``matplotlib.figure.Figure`` built without pyplot's global state, so it works headless and in
notebooks alike; the entry points save them as PNG next to their JSON (``fig.savefig(path)``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle

from mfneupan_jax.sim.stats import outcome

__all__ = [
    "OUTCOME_COLORS", "outcome", "episodes_figure", "training_figure", "comparison_figure",
    "tuning_figure",
]

OUTCOME_COLORS = {"success": "tab:green", "collision": "tab:red", "timeout": "tab:orange"}


def _legend_handles():
    return [Patch(color=c, label=k) for k, c in OUTCOME_COLORS.items()]


def episodes_figure(report: Mapping[str, Any], title: str = "") -> Figure:
    """Trajectories and per-seed path lengths of a ``run_irsim`` report.

    Left: the obstacles at the start (outlines for moving ones, filled grey for static ones), the
    route (dashed black), and each episode's robot path coloured by outcome (line styles cycle so
    that overlapping paths stay apart), labelled with its seed at its end (up to 40 episodes),
    with an ``x`` where IR-SIM first flagged a collision; the legend explains each marker. Needs episodes recorded with ``record_trajectory`` (``trajectory``, ``route``,
    ``obstacles``); episodes without them are left out of this panel. Right: path length per
    seed, coloured by outcome.
    """
    eps = list(report["episodes"])
    fig = Figure(figsize=(12, 5.2), layout="constrained")
    ax, bx = fig.subplots(1, 2, width_ratios=[1.35, 1])
    drawn_map = drawn_route = False
    map_seed = None
    for e in eps:
        if not drawn_map and e.get("obstacles") is not None:
            map_seed = e["seed"]
            for o in e["obstacles"]:
                xy = np.asarray(o["outline"], float)
                if xy.ndim != 2 or len(xy) < 2:
                    continue
                if o.get("static"):
                    ax.fill(xy[:, 0], xy[:, 1], color="0.55", lw=0)
                else:
                    ax.plot(xy[:, 0], xy[:, 1], color="0.65", lw=0.8)
            drawn_map = True
        if not drawn_route and e.get("route") is not None:
            r = np.asarray(e["route"], float)
            ax.plot(r[:, 0], r[:, 1], "k--", lw=1.0, label="route")
            drawn_route = True
    drawn = [e for e in eps if e.get("trajectory") is not None]
    styles = ("-", "--", "-.", ":")
    for i, e in enumerate(drawn):
        tr = np.asarray(e["trajectory"], float)
        c = OUTCOME_COLORS[outcome(e)]
        ax.plot(tr[:, 0], tr[:, 1], color=c, lw=1.2, alpha=0.85, ls=styles[i % len(styles)])
        ax.plot(tr[0, 0], tr[0, 1], "o", color="k", ms=3)
        k = len(tr) - 1
        if e["collision"]:
            # trajectory[k] is the pose after k steps; collision_step is when IR-SIM flagged it
            k = e.get("collision_step")
            k = len(tr) - 1 if k is None else min(int(k), len(tr) - 1)
            ax.plot(tr[k, 0], tr[k, 1], "x", color="tab:red", ms=9, mew=2)
        if len(drawn) <= 40:  # the seed at the path's end (or its collision)
            ax.annotate(str(e["seed"]), tr[k, :2], xytext=(3, 3), textcoords="offset points",
                        fontsize=7, color=c)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("robot paths" + ("" if map_seed is None else f" (obstacles of seed {map_seed} at the start)"))
    markers = [Line2D([], [], color="k", marker="o", ls="", ms=3, label="start"),
               Line2D([], [], color="tab:red", marker="x", ls="", ms=8, mew=2, label="collision"),
               Patch(color="0.55", label="static obstacle"),
               Patch(facecolor="none", edgecolor="0.65", label="moving obstacle (at start)")]
    ax.legend(handles=_legend_handles() + ax.get_legend_handles_labels()[0] + markers, fontsize=7,
              loc="best")

    seeds = [int(e["seed"]) for e in eps]
    lengths = [float(e["path_length_m"]) for e in eps]
    colors = [OUTCOME_COLORS[outcome(e)] for e in eps]
    pos = np.arange(len(eps))
    bx.bar(pos, lengths, color=colors)
    bx.set_xticks(pos, [str(s) for s in seeds], fontsize=7 if len(eps) > 20 else 9)
    bx.set_xlabel("seed")
    bx.set_ylabel("path length (m)")
    s = report.get("summary") or {}
    if s:
        ci = s.get("success_rate_ci95")
        ci_txt = f", 95% CI {ci[0]:.2f}-{ci[1]:.2f}" if ci else ""
        bx.set_title(f"success {s['success']}/{s['episodes']}{ci_txt}; collision {s['collision']}, "
                     f"timeout {s['timeout']}", fontsize=10)
    bx.legend(handles=_legend_handles(), fontsize=8, loc="lower right", framealpha=0.9)
    if title:
        fig.suptitle(title)
    return fig


def training_figure(history: Sequence[Mapping[str, float]], title: str = "DUNE training") -> Figure:
    """Loss terms (log scale) and learning rate against the step, from ``train_dune`` progress
    records ``{"step", "loss", "mu", "dist", "lam", "obj", "lr"}``."""
    if not history:
        raise ValueError("training_figure: empty history")
    steps = np.asarray([h["step"] for h in history], float)
    marker = "o" if len(history) < 30 else None  # a run shorter than log_every has one record
    fig = Figure(figsize=(8, 4.5), layout="constrained")
    ax = fig.subplots()
    for key in ("loss", "mu", "dist", "lam", "obj"):
        if key in history[0]:
            y = np.abs(np.asarray([h[key] for h in history], float))
            ax.plot(steps, np.maximum(y, 1e-12), lw=1.5 if key == "loss" else 1.0, label=key,
                    marker=marker)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss term")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    if "lr" in history[0]:
        lx = ax.twinx()
        lx.plot(steps, [h["lr"] for h in history], color="0.4", ls=":", label="lr", marker=marker)
        lx.set_ylabel("learning rate (dotted)")
    ax.set_title(title)
    return fig


def comparison_figure(result: Mapping[str, Any], name_a: str = "a", name_b: str = "b",
                      title: str = "") -> Figure:
    """A :func:`mfneupan_jax.sim.stats.compare_episodes` result: per-seed outcomes of both runs
    (top) and path length of ``b`` against ``a`` on the seeds both complete (bottom)."""
    rows = result["per_seed"]
    fig = Figure(figsize=(max(7.0, 0.14 * len(rows) + 3), 6.5), layout="constrained")
    ax, bx = fig.subplots(2, 1, height_ratios=[1, 2.4])
    for i, (s, oa, ob, _, _) in enumerate(rows):
        ax.add_patch(_rect(i, 1, OUTCOME_COLORS[oa]))
        ax.add_patch(_rect(i, 0, OUTCOME_COLORS[ob]))
    ax.set_xlim(-0.5, len(rows) - 0.5)
    ax.set_ylim(-0.5, 1.5)
    ax.set_yticks([1, 0], [name_a, name_b])
    step = max(1, len(rows) // 30)
    ax.set_xticks(range(0, len(rows), step), [str(rows[i][0]) for i in range(0, len(rows), step)],
                  fontsize=8)
    ax.set_xlabel("seed")
    ax.set_title(f"outcomes; success differs on {len(result['only_a_success']) + len(result['only_b_success'])} "
                 f"seeds, exact McNemar p = {result['success_p_value']:.3f}", fontsize=10)
    ax.legend(handles=_legend_handles(), fontsize=8, ncols=3, loc="upper right",
              bbox_to_anchor=(1.0, 1.6))
    p = result["path"]
    both = set(p["seeds"])
    pa = np.asarray([r[3] for r in rows if r[0] in both])
    pb = np.asarray([r[4] for r in rows if r[0] in both])
    if len(pa):
        bx.scatter(pa, pb, s=18, color="tab:blue")
        lo, hi = float(min(pa.min(), pb.min())), float(max(pa.max(), pb.max()))
        bx.plot([lo, hi], [lo, hi], "k--", lw=0.8, label="equal")
        ci = p["ratio_ci"]
        ci_txt = f" (CI {ci[0]:+.1%} .. {ci[1]:+.1%})" if ci else ""
        bx.set_title(f"path on the {len(pa)} seeds both complete: {name_b}/{name_a} "
                     f"{p['ratio']:+.1%}{ci_txt}", fontsize=10)
        bx.legend(fontsize=8)
    else:
        bx.set_title("no seed that both complete", fontsize=10)
    bx.set_xlabel(f"path length, {name_a} (m)")
    bx.set_ylabel(f"path length, {name_b} (m)")
    bx.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title)
    return fig


def tuning_figure(history: Sequence[Mapping[str, Any]], names: Sequence[str],
                  title: str = "Weight tuning", final: Mapping[str, float] | None = None) -> Figure:
    """Loss (with the perturbed losses' spread) and each tuned weight per iteration.

    ``history`` rows are ``tune_weights`` iterations: ``iteration``, ``loss``, ``loss_min``,
    ``loss_max`` and one entry per name in ``names`` (the weight before that iteration's update).
    ``final``: the weights after the last update, drawn one iteration later (a star), so that a
    one-iteration run still shows where the weights went.
    """
    it = np.array([h["iteration"] for h in history])
    fig = Figure(figsize=(4.2 * (1 + len(names)), 3.6), layout="constrained")
    axes = fig.subplots(1, 1 + len(names), squeeze=False)[0]
    ax = axes[0]
    ax.plot(it, [h["loss"] for h in history], "o-", color="tab:blue", label="batch loss")
    ax.fill_between(it, [h["loss_min"] for h in history], [h["loss_max"] for h in history],
                    color="tab:blue", alpha=0.2, label="perturbed weights")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.legend(fontsize=8)
    for bx, name in zip(axes[1:], names):
        w_it, w = list(it), [h[name] for h in history]
        if final is not None and name in final:
            w_it.append((it[-1] + 1) if len(it) else 0)
            w.append(final[name])
            bx.plot(w_it[-1], w[-1], "*", color="tab:purple", ms=12, label="final")
            bx.legend(fontsize=8)
        bx.plot(w_it, w, "o-", color="tab:purple")
        bx.set_yscale("log")
        bx.set_xlabel("iteration")
        bx.set_title(name)
    fig.suptitle(title)
    return fig


def _rect(x, y, color):
    return Rectangle((x - 0.45, y - 0.4), 0.9, 0.8, color=color)
