"""Metrics of closed-loop episodes: the summary with Wilson intervals, the readable table.

:func:`summarize` pools the episodes of one run (success / collision / timeout counts with Wilson
95 % intervals, path lengths of the successes, step times, clearances, tracking scores);
:func:`table_rows` and :func:`format_table` render a report for the CSV and the terminal.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from mfneupan_jax.sim.stats import wilson_interval

__all__ = ["summarize", "table_rows", "format_table", "write_report"]


def _ms_stats(ms: Sequence[float]) -> tuple[float | None, float | None]:
    if len(ms) == 0:
        return None, None
    a = np.asarray(ms, dtype=np.float64)
    return float(np.median(a)), float(np.percentile(a, 95))


def _polyline_length(w: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(w[:, :2], axis=0), axis=1)))


def _ci(k: int, n: int):
    ci = wilson_interval(k, n, 0.95)
    return None if ci is None else [round(ci[0], 4), round(ci[1], 4)]


def summarize(episodes: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Aggregates episode dicts: success/collision/timeout counts (with Wilson 95 % intervals of
    the success and collision rates), path lengths, step times."""
    n = len(episodes)
    succ = [e for e in episodes if e["success"]]
    pooled = [ms for e in episodes for ms in e.get("_step_ms", [])]
    med, p95 = _ms_stats(pooled)
    clear = [e["min_clearance_m"] for e in episodes if e["min_clearance_m"] is not None]
    tracking = _tracking_summary(episodes)
    n_coll = sum(bool(e["collision"]) for e in episodes)
    out = {
        "episodes": n,
        "success": len(succ),
        "success_rate": (len(succ) / n) if n else None,
        # Wilson 95 % intervals (mfneupan_jax.sim.stats): ten seeds say little
        "success_rate_ci95": _ci(len(succ), n),
        "collision": n_coll,
        "collision_rate_ci95": _ci(n_coll, n),
        "timeout": sum(bool(e["timeout"]) for e in episodes),
        "path_length_m_median_of_successes": (
            float(np.median([e["path_length_m"] for e in succ])) if succ else None
        ),
        "steps_median_of_successes": float(np.median([e["steps"] for e in succ])) if succ else None,
        "min_clearance_m_min": float(min(clear)) if clear else None,
        "step_ms_median": med,
        "step_ms_p95": p95,
        "velocity_rmse_mps_mean": tracking["velocity_rmse_mps_mean"],
        "id_switches_total": tracking["id_switches_total"],
        "phantom_returns_total": int(sum(e.get("phantom_returns", 0) for e in episodes)),
    }
    shadows = sorted({k for e in episodes for k in e.get("shadow_perception", {})})
    if shadows:
        out["shadow_perception"] = {k: _tracking_summary([e["shadow_perception"][k] for e in episodes
                                                          if k in e.get("shadow_perception", {})])
                                    for k in shadows}
    return out


def _tracking_summary(metrics: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Episode means of the RMSEs and the total of identity switches."""
    def mean(key):
        v = [m[key] for m in metrics if m.get(key) is not None]
        return float(np.mean(v)) if v else None

    ids = [m["id_switches"] for m in metrics if m.get("id_switches") is not None]
    return {
        "velocity_rmse_mps_mean": mean("velocity_rmse_mps"),
        "velocity_rmse_moving_mps_mean": mean("velocity_rmse_moving_mps"),
        "id_switches_total": int(sum(ids)) if ids else None,
    }


_TABLE_COLS = (
    ("seed", "seed", "{}"),
    ("success", "ok", "{}"),
    ("collision", "coll", "{}"),
    ("steps", "steps", "{}"),
    ("path_length_m", "path_m", "{:.2f}"),
    ("min_clearance_m", "clear_m", "{:.3f}"),
    ("final_distance_m", "end_dist_m", "{:.3f}"),
    ("step_ms_median", "ms_med", "{:.2f}"),
    ("step_ms_p95", "ms_p95", "{:.2f}"),
)


def table_rows(report: Mapping[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Header and formatted rows of the per-episode table (also used for the CSV)."""
    header = [c[1] for c in _TABLE_COLS]
    rows = []
    for e in report["episodes"]:
        row = []
        for key, _, fmt in _TABLE_COLS:
            v = e.get(key)
            row.append("-" if v is None else (fmt.format(v) if not isinstance(v, bool) else str(int(v))))
        rows.append(row)
    return header, rows


def format_table(report: Mapping[str, Any]) -> str:
    """A fixed-width text table of the episodes followed by the summary line."""
    header, rows = table_rows(report)
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in rows]
    s = report["summary"]

    def f(v, fmt="{:.2f}"):
        return "-" if v is None else fmt.format(v)

    ci = s.get("success_rate_ci95")
    ci_txt = f" (95% CI {ci[0]:.2f}-{ci[1]:.2f})" if ci else ""
    lines.append(
        f"success {s['success']}/{s['episodes']}{ci_txt}  collision {s['collision']}  timeout {s['timeout']}"
        f"  path_m(median, successes) {f(s['path_length_m_median_of_successes'])}"
        f"  step_ms median {f(s['step_ms_median'])} p95 {f(s['step_ms_p95'])}"
        f"  min clearance {f(s['min_clearance_m_min'], '{:.3f}')} m"
    )
    shadows = s.get("shadow_perception") or {}
    if s.get("velocity_rmse_mps_mean") is not None or shadows:
        rows = [("(planner)", _tracking_summary(report["episodes"])), *sorted(shadows.items())]
        w = max(len(r[0]) for r in rows)
        lines.append("tracking (episode means" + ("; shadows watch the planner's scans):" if shadows else "):"))
        lines.append(f"  {'perception'.ljust(w)}  rmse_mps  rmse_moving_mps  id_switches")
        for k, m in rows:
            lines.append(f"  {k.ljust(w)}  {f(m['velocity_rmse_mps_mean'], '{:.3f}'):>8}"
                         f"  {f(m['velocity_rmse_moving_mps_mean'], '{:.3f}'):>15}"
                         f"  {f(m['id_switches_total'], '{}'):>11}")
    return "\n".join(lines)


def write_report(report: dict, out, title: str, plot: bool, record_trajectory: bool) -> list:
    """Writes a run's ``report`` (``{"episodes", "summary", "settings", ...}``) as ``out`` (JSON),
    its per-episode table beside it (``.csv``) and, with ``plot``, the paths figure (``.png``);
    without ``record_trajectory`` the trajectories recorded for the plot are dropped from the
    JSON. Prints the table; returns the paths written."""
    import csv  # noqa: PLC0415
    import json  # noqa: PLC0415
    from pathlib import Path  # noqa: PLC0415

    out = Path(out)
    written = [out, out.with_suffix(".csv")]
    if plot:
        from mfneupan_jax.plots import episodes_figure  # noqa: PLC0415

        episodes_figure(report, title=title).savefig(out.with_suffix(".png"), dpi=110)
        written.append(out.with_suffix(".png"))
    if not record_trajectory:  # recorded for the plot only
        for ep in report["episodes"]:
            for k in ("trajectory", "route", "obstacles"):
                ep.pop(k, None)
    out.write_text(json.dumps(report, indent=1))
    header, rows = table_rows(report)
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    print(format_table(report))
    return written
