"""The paper's simulation tables (MfNeuPAN, Sec. IV-A, Tables I-III) from closed-loop episodes.

The paper reports one path length per (test case, planner): the length of the robot's path from
start to goal on a 97.5 m route (:data:`ROUTE_OPTIMUM_M`) through the four test cases of rising
difficulty (``configs/worlds/paper_case1.yaml`` .. ``paper_case4.yaml`` are ours), or "Fail".
Here each cell is many seeded episodes instead; per cell:

* success / collision / timeout counts with Wilson intervals of their rates
  (:func:`mfneupan_jax.sim.stats.wilson_interval`);
* the mean path length of the successful episodes with a seeded percentile-bootstrap interval
  (:func:`bootstrap_mean_interval`);
* the paper's own number for that cell (:data:`PAPER_TABLES`);

and per pair of planners of a table, on the seeds they share, the exact McNemar p-value of the
success difference and the ratio of total path lengths on the seeds both complete, with its
bootstrap interval (:func:`mfneupan_jax.sim.stats.compare_episodes`).

Data in, data out: a table spec (``{"name", "title", "cases", "columns": [{"variant",
"paper"}], "left_out"}``) and the episodes of each ``(case, variant)`` cell give
:func:`table_result`, a JSON-ready dict; :func:`markdown_table` and :func:`results_figure` render
such dicts. Pure numpy and the standard library (matplotlib only inside
:func:`results_figure`); no simulator needed.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Callable, Collection, Mapping, Sequence
from typing import Any

import numpy as np

from mfneupan_jax.sim.stats import compare_episodes, outcome, wilson_interval

__all__ = [
    "ROUTE_OPTIMUM_M",
    "FAIL",
    "COMPARE",
    "PAPER_TABLES",
    "paper_value",
    "check_tables",
    "plan_cells",
    "RUN_KEYS",
    "cell_key",
    "reusable_cells",
    "bootstrap_mean_interval",
    "cell_stats",
    "table_result",
    "markdown_table",
    "results_figure",
]

ROUTE_OPTIMUM_M = 97.5  # the paper: "The optimal path length achieved is 97.5 meters."
FAIL = "Fail"           # the paper's entry where a planner did not reach the goal
COMPARE = ("all", "first")  # a table's paired comparisons: every pair of columns, or each against the first

# The paper's path lengths in metres, {table: {column header: {test case: value}}}, copied from
# MfNeuPAN Sec. IV-A: Table I (single-frame NeuPAN vs multi-frame MfNeuPAN, cases 1-4), Table II
# (no prediction / constant-velocity / GMM prediction, cases 1-2) and Table III (DWA, RDA
# planner, NeuPAN, MfNeuPAN, cases 1-2). A case a table does not list is absent.
PAPER_TABLES: dict[str, dict[str, dict[int, float | str]]] = {
    "I": {
        "NeuPAN": {1: 102.01, 2: 110.47, 3: 112.87, 4: FAIL},
        "MfNeuPAN": {1: 102.00, 2: 106.28, 3: 109.35, 4: 125.20},
    },
    "II": {
        "No Prediction": {1: 104.37, 2: 115.59},
        "Constant Velocity Model": {1: 103.22, 2: 109.18},
        "GMM Model": {1: 102.38, 2: 107.92},
    },
    "III": {
        "DWA": {1: 103.42, 2: 111.00},
        "RDA Planner": {1: 103.22, 2: FAIL},
        "NeuPAN": {1: 106.55, 2: 104.37},
        "MfNeuPAN": {1: 103.11, 2: 102.38},
    },
}


def paper_value(table: str, column: str | None, case: int | None) -> float | str | None:
    """The paper's path length (m) or :data:`FAIL` for ``(table, column, case)``; ``None`` where
    the paper reports none (no such case, or ``column``/``case`` is ``None``).

    Raises:
      KeyError: ``table`` or ``column`` is not one of the paper's.
    """
    if column is None or case is None:
        return None
    if table not in PAPER_TABLES:
        raise KeyError(f"no paper table {table!r}; tables: {sorted(PAPER_TABLES)}")
    cols = PAPER_TABLES[table]
    if column not in cols:
        raise KeyError(f"paper table {table} has no column {column!r}; columns: {list(cols)}")
    return cols[column].get(int(case))


def check_tables(tables: Mapping[str, Mapping[str, Any]], cases: Collection[str],
                 variants: Collection[str]) -> list[dict[str, Any]]:
    """The table specs ``{name: {"title", "cases", "columns", "left_out"}}`` as a list of specs
    with their ``name``, checked against the paper and the known ``cases`` and ``variants``.

    Raises:
      ValueError: a table, paper column, case or variant that does not exist (one line).
    """
    out = []
    for name, spec in tables.items():
        if name not in PAPER_TABLES:
            raise ValueError(f"tables.{name}: the paper has tables {sorted(PAPER_TABLES)}")
        missing = [k for k in ("cases", "columns") if not spec.get(k)]
        if missing:
            raise ValueError(f"tables.{name}: needs a non-empty {' and '.join(missing)}")
        bad = [c for c in spec["cases"] if c not in cases]
        if bad:
            raise ValueError(f"tables.{name}.cases: {bad} are not cases of the suite ({sorted(cases)})")
        for col in spec["columns"]:
            if col.get("variant") not in variants:
                raise ValueError(f"tables.{name}: unknown variant {col.get('variant')!r}; "
                                 f"variants: {sorted(variants)}")
            if col.get("paper") is not None and col["paper"] not in PAPER_TABLES[name]:
                raise ValueError(f"tables.{name}: the paper's Table {name} has no column {col['paper']!r}; "
                                 f"columns: {list(PAPER_TABLES[name])}")
        for c in spec.get("left_out") or []:
            if c not in PAPER_TABLES[name]:
                raise ValueError(f"tables.{name}.left_out: the paper's Table {name} has no column {c!r}")
        if spec.get("compare", "all") not in COMPARE:
            raise ValueError(f"tables.{name}.compare: {spec['compare']!r} is not one of {list(COMPARE)}")
        out.append({**spec, "name": name})
    return out


def plan_cells(tables: Sequence[Mapping[str, Any]],
               config_of: Callable[[str, str], tuple[str, Mapping[str, Any]] | None],
               ) -> tuple[list[dict[str, Any]], dict[tuple[str, str], int]]:
    """The distinct cells the tables need: one per (case, controller, planner config), shared by
    every (case, variant) that resolves to it.

    Args:
      tables: checked specs (:func:`check_tables`).
      config_of: ``(case, variant) -> (controller name, planner config)``, ``None`` for a variant
        that cannot run.

    Returns:
      ``cells`` in first-use order, each ``{"case", "variants", "controller", "planner"}``, and
      ``cell_of``: ``(case, variant) -> index into cells`` for the variants that run.
    """
    cells: list[dict[str, Any]] = []
    index: dict[str, int] = {}
    cell_of: dict[tuple[str, str], int] = {}
    for t in tables:
        for case in t["cases"]:
            for col in t["columns"]:
                v = col["variant"]
                if (case, v) in cell_of:
                    continue
                resolved = config_of(case, v)
                if resolved is None:
                    continue
                ctrl, cfg = resolved
                key = json.dumps([case, ctrl, cfg], sort_keys=True)
                if key not in index:
                    index[key] = len(cells)
                    cells.append({"case": case, "variants": [], "controller": ctrl, "planner": dict(cfg)})
                cells[index[key]]["variants"].append(v)
                cell_of[(case, v)] = index[key]
    return cells, cell_of


# What decides a cell's episodes besides its (world, route, controller, planner config): the run's
# settings a report records under ``settings`` (engine=mjx: its batch and chunk too, kept strict).
# The seeds are not in it: an episode depends on its own seed only, so a cell's seeds are looked up
# one by one (a 200-seed cell takes seeds 0-99 from a 100-seed report and runs the rest).
RUN_KEYS = ("max_steps", "arrive_threshold", "robot", "engine", "batch", "chunk")

# Planner config keys added after reports were written, each with the value at which the code runs
# as it did before the key existed. A cell key leaves such a key out at that value, so a report
# written before the key (without it) matches a run that has it there; at any other value the key
# counts. A key belongs here only where that value leaves every episode unchanged (the coasting
# keys: the reruns of `mfneupan`'s IR-SIM case-3 and case-4 cells gave the same episodes,
# docs/paper_tables.md; `coast_guard=False`, `stall_break_rank="clearance"` and
# `stall_break_clearance=None` take the code path that existed before them; with
# `reroute_cells=0` no re-route key is read). A group of
# ``None``: a key of the planner config itself.
NEUTRAL_PLANNER_KEYS = {
    (None, "stall_break_rank"): "clearance",
    (None, "stall_break_clearance"): None,
    ("perception", "coast_len"): 0,
    ("perception", "coast_time"): 5.0,
    ("perception", "coast_min_speed"): 0.3,
    ("multiframe", "coast_guard"): False,
    ("multiframe", "reroute_tentative"): True,
    (None, "reroute_cells"): 0,
    (None, "reroute_cell"): 0.35,
    (None, "reroute_lookahead"): 10.0,
    (None, "reroute_clearance"): 0.3,
    (None, "reroute_margin"): 1.0,
    (None, "reroute_margin_cost"): 4.0,
    (None, "reroute_speed"): 0.3,
    (None, "reroute_keep"): 0.5,
}


def _is_neutral(value: Any, neutral: Any) -> bool:
    if neutral is None:
        return value is None
    if isinstance(value, bool) or isinstance(neutral, bool):
        return value is neutral
    if isinstance(neutral, str):
        return value == neutral
    return isinstance(value, (int, float)) and value == neutral


def _without_neutral_keys(planner: Mapping[str, Any]) -> dict[str, Any]:
    """``planner`` without the :data:`NEUTRAL_PLANNER_KEYS` that stand at their neutral value."""
    out = dict(planner)
    for (group, key), neutral in NEUTRAL_PLANNER_KEYS.items():
        sub = out if group is None else out.get(group)
        if isinstance(sub, Mapping) and key in sub and _is_neutral(sub[key], neutral):
            kept = {k: v for k, v in sub.items() if k != key}
            out = kept if group is None else {**out, group: kept}
    return out


def cell_key(world: str, route: str | None, controller: str, planner: Mapping[str, Any],
             run: Mapping[str, Any]) -> str:
    """A canonical key for one cell's settings: equal keys, the same episode for every seed (same code).

    Args:
      world, route: the world and route files as the caller names them (relative to the project
        root where they lie inside it, so that a report moves with the checkout).
      controller, planner: the controller name and its composed planner config (without the
        :data:`NEUTRAL_PLANNER_KEYS` at their neutral values).
      run: the run's settings; only :data:`RUN_KEYS` count (``batch`` and ``chunk`` only for
        ``engine="mjx"``; a missing key is ``None``, so it never matches a present one).
    """
    mjx = run.get("engine", "irsim") == "mjx"
    picked = {k: run.get(k) for k in RUN_KEYS if mjx or k not in ("batch", "chunk")}
    picked["engine"] = run.get("engine", "irsim")
    planner = _without_neutral_keys(planner)
    return json.dumps({"world": world, "route": route, "controller": controller, "planner": planner,
                       "run": picked}, sort_keys=True, default=str)


def reusable_cells(reports: Sequence[tuple[str, Mapping[str, Any]]],
                   rel: Callable[[str | None], str | None] = lambda p: p) -> dict[str, dict[str, Any]]:
    """The episodes of earlier ``paper_tables.json`` reports by :func:`cell_key` and seed (a later
    report's episode wins a tie): per key ``{"episodes": {seed: episode}, "source": {seed: name},
    "wall_s": {seed: the cell's wall time per episode}, "summary": the last cell's summary}``.

    Args:
      reports: ``(name, report)`` pairs: ``name`` is where the report came from (kept as the
        episodes' ``source``, unless the cell took them from an earlier one: ``reused_from`` and
        ``reused_seeds``, all its seeds where ``reused_seeds`` is absent), ``report``
        the parsed JSON (``settings`` and ``cells``).
      rel: maps a cell's recorded world/route path to the form :func:`cell_key` is given.

    Raises:
      ValueError: a report without ``settings`` or ``cells`` (not a paper_tables report).
    """
    out: dict[str, dict[str, Any]] = {}
    for name, report in reports:
        if not isinstance(report, Mapping) or "settings" not in report or "cells" not in report:
            raise ValueError(f"{name}: not a paper_tables.json report (no settings or cells)")
        settings = dict(report["settings"])
        for cell in report["cells"]:
            run = {**settings, "engine": cell.get("engine", report.get("engine", "irsim"))}
            key = cell_key(rel(cell["world"]), rel(cell.get("route")), cell["controller"], cell["planner"], run)
            got = out.setdefault(key, {"episodes": {}, "source": {}, "wall_s": {}, "summary": None})
            per_ep = float(cell["wall_s"]) / max(1, len(cell["episodes"]))
            # a cell that took seeds from an earlier report names it (``reused_from``) and them
            earlier = (set(map(int, cell.get("reused_seeds") or [ep["seed"] for ep in cell["episodes"]]))
                       if cell.get("reused_from") else set())
            for ep in cell["episodes"]:
                seed = int(ep["seed"])
                got["episodes"][seed] = ep
                got["source"][seed] = cell["reused_from"] if seed in earlier else name
                got["wall_s"][seed] = per_ep
            got["summary"] = cell["summary"]
    return out


def reused_part(hit: Mapping[str, Any] | None, seeds: Sequence[int]) -> dict[str, Any]:
    """What :func:`reusable_cells`' entry ``hit`` holds of a cell's ``seeds``: ``{"episodes":
    {seed: episode}, "missing": [seeds still to run, in order], "sources": [names, in the order
    first used], "wall_s": the reused episodes' share of their runs' wall time, "summary": the
    source cell's summary (for its step times)}``."""
    have = {} if hit is None else {int(s): hit["episodes"][int(s)] for s in seeds if int(s) in hit["episodes"]}
    sources = list(dict.fromkeys(hit["source"][s] for s in have)) if have else []
    return {"episodes": have, "missing": [int(s) for s in seeds if int(s) not in have], "sources": sources,
            "wall_s": float(sum(hit["wall_s"][s] for s in have)) if have else 0.0,
            "summary": hit["summary"] if have else None}


def bootstrap_mean_interval(values: Sequence[float], confidence: float = 0.95, n_boot: int = 2000,
                            seed: int = 0) -> tuple[float, float] | None:
    """Percentile-bootstrap interval of the mean of ``values`` (resampled with replacement,
    ``n_boot`` times, from ``numpy.random.default_rng(seed)``: deterministic).

    A single value gives the degenerate interval ``(v, v)``; no value (or ``n_boot == 0``) gives
    ``None``.
    """
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    if x.size == 0 or n_boot <= 0:
        return None
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"bootstrap_mean_interval: confidence must lie in (0, 1), got {confidence}")
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, (int(n_boot), x.size))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - confidence) / 2, (1 + confidence) / 2])
    return float(lo), float(hi)


def cell_stats(episodes: Sequence[Mapping[str, Any]], confidence: float = 0.95, n_boot: int = 2000,
               seed: int = 0) -> dict[str, Any]:
    """Counts with Wilson intervals and the successes' mean path with its bootstrap interval.

    Args:
      episodes: dicts with ``success``, ``collision``, ``path_length_m`` (``run_episodes``'s).

    Returns:
      ``episodes``; per outcome ``success`` / ``collision`` / ``timeout`` the count and
      ``<outcome>_ci`` (interval of the rate, ``None`` without episodes); ``path_n`` (successes),
      ``path_mean_m`` and ``path_ci_m`` (``None`` without a success).
    """
    n = len(episodes)
    out: dict[str, Any] = {"episodes": n}
    for key in ("success", "collision", "timeout"):
        k = sum(outcome(e) == key for e in episodes)
        out[key] = k
        out[f"{key}_ci"] = wilson_interval(k, n, confidence)
    paths = [float(e["path_length_m"]) for e in episodes if e["success"]]
    out["path_n"] = len(paths)
    out["path_mean_m"] = float(np.mean(paths)) if paths else None
    out["path_ci_m"] = bootstrap_mean_interval(paths, confidence, n_boot, seed)
    return out


def table_result(spec: Mapping[str, Any], episodes_of: Callable[[str, str], Sequence[Mapping] | None],
                 paper_case: Mapping[str, int | None] | None = None, confidence: float = 0.95,
                 n_boot: int = 2000, seed: int = 0) -> dict[str, Any]:
    """One table: a row per (case, column) and the paired comparisons of its columns per case.

    Args:
      spec: ``name`` (a key of :data:`PAPER_TABLES`), ``title``, ``cases`` (case names),
        ``columns`` (``[{"variant": name, "paper": column header or None}]``), optional
        ``left_out`` (paper columns not run, e.g. ``["RDA Planner"]``) and ``compare``
        (``"all"``, the default: every pair of columns that ran; ``"first"``: each column
        against the first, none when the first did not run).
      episodes_of: ``(case, variant) -> episodes``, or ``None`` for a cell that was not run
        (a planner that is not available); its row has ``stats: None``.
      paper_case: case name -> the paper's test case number (missing: the paper has none).
      confidence, n_boot, seed: as in :func:`cell_stats` and ``compare_episodes``.

    Returns:
      ``name``, ``title``, ``rows`` (``case``, ``variant``, ``paper_column``, ``paper_m``,
      ``stats``), ``comparisons`` (``case``, ``variant_a``, ``variant_b`` and
      ``compare_episodes``' dict without its per-seed rows), ``left_out`` (``[{"column", "paper": {case: value}}]``).
    """
    name = str(spec["name"])
    paper_case = dict(paper_case or {})
    rows, comparisons = [], []
    for case in spec["cases"]:
        ran = []
        for col in spec["columns"]:
            eps = episodes_of(case, col["variant"])
            rows.append({
                "case": case, "variant": col["variant"], "paper_column": col.get("paper"),
                "paper_m": paper_value(name, col.get("paper"), paper_case.get(case)),
                "stats": None if eps is None else cell_stats(eps, confidence, n_boot, seed),
            })
            if eps is not None:
                ran.append((col["variant"], eps))
        pairs = (itertools.combinations(ran, 2) if spec.get("compare", "all") == "all"
                 else [(ran[0], r) for r in ran[1:] if ran[0][0] == spec["columns"][0]["variant"]])
        for (va, ea), (vb, eb) in pairs:
            r = compare_episodes(ea, eb, confidence, n_boot, seed)
            r.pop("per_seed")
            comparisons.append({"case": case, "variant_a": va, "variant_b": vb, **r})
    left_out = [{"column": c, "paper": {case: paper_value(name, c, paper_case.get(case))
                                        for case in spec["cases"]}}
                for c in spec.get("left_out") or []]
    return {"name": name, "title": str(spec.get("title", "")), "rows": rows,
            "comparisons": comparisons, "left_out": left_out}


def _interval(ci, fmt="{:.2f}") -> str:
    return "" if ci is None else f" ({fmt.format(ci[0])}-{fmt.format(ci[1])})"


def _count(s: Mapping[str, Any], key: str) -> str:
    return f"{s[key]}/{s['episodes']}{_interval(s[f'{key}_ci'])}"


def _paper(v) -> str:
    return "-" if v is None else (v if isinstance(v, str) else f"{v:.2f}")


def markdown_table(result: Mapping[str, Any], command: str | None = None,
                   notes: Sequence[str] = ()) -> str:
    """A :func:`table_result` as Markdown: a heading, the command, the cell table, the paired
    comparisons, and one line per left-out paper column and per note."""
    lines = [f"### Table {result['name']}: {result['title']}".rstrip(": "), ""]
    if command:
        lines += [f"`{command}`", ""]
    lines += ["| case | planner | success (95% CI) | collision (95% CI) | timeout (95% CI) "
              "| path m, mean of successes (95% CI) | paper path m |",
              "|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        s = r["stats"]
        paper = _paper(r["paper_m"])
        if s is None:
            lines.append(f"| {r['case']} | {r['variant']} | not run | - | - | - | {paper} |")
            continue
        path = "-" if s["path_mean_m"] is None else (
            f"{s['path_mean_m']:.2f}{_interval(s['path_ci_m'])}, n={s['path_n']}")
        lines.append(f"| {r['case']} | {r['variant']} | {_count(s, 'success')} | {_count(s, 'collision')} "
                     f"| {_count(s, 'timeout')} | {path} | {paper} |")
    if result["comparisons"]:
        lines += ["", "Paired, on the same seeds (b against a): success b-only / a-only, exact McNemar p; "
                  "total path b / a - 1 on the seeds both complete (95% bootstrap CI).", "",
                  "| case | a | b | success a / b | b-only / a-only | McNemar p | path b vs a (95% CI), seeds |",
                  "|---|---|---|---|---|---|---|"]
        for c in result["comparisons"]:
            p = c["path"]
            ratio = "-" if p["ratio"] is None else f"{p['ratio']:+.1%}"
            if p["ratio_ci"] is not None:
                ratio += f" ({p['ratio_ci'][0]:+.1%} .. {p['ratio_ci'][1]:+.1%})"
            lines.append(f"| {c['case']} | {c['variant_a']} | {c['variant_b']} | {c['a']['success']} / "
                         f"{c['b']['success']} | {len(c['only_b_success'])} / {len(c['only_a_success'])} "
                         f"| {c['success_p_value']:.3g} | {ratio}, {len(p['seeds'])} |")
    for lo in result.get("left_out") or []:
        vals = ", ".join(f"{case}: {_paper(v)}" for case, v in lo["paper"].items() if v is not None)
        lines += ["", f"{lo['column']} is left out (not implemented here); the paper's values: {vals or '-'}."]
    for n in notes:
        lines += ["", n]
    return "\n".join(lines)


def results_figure(tables: Sequence[Mapping[str, Any]], title: str = ""):
    """Per case (columns): success rate with its Wilson interval (top) and the successes' mean
    path with its bootstrap interval (bottom, the 97.5 m optimum dashed), one bar per planner of
    any table (each variant once). Returns a ``matplotlib.figure.Figure``."""
    from matplotlib.figure import Figure  # noqa: PLC0415 - only the figure needs matplotlib

    cases: list[str] = []
    cells: dict[tuple[str, str], Mapping[str, Any]] = {}
    variants: list[str] = []
    for t in tables:
        for r in t["rows"]:
            if r["case"] not in cases:
                cases.append(r["case"])
            if r["variant"] not in variants:
                variants.append(r["variant"])
            if r["stats"] is not None:
                cells[(r["case"], r["variant"])] = r["stats"]
    ncol = max(1, len(cases))
    fig = Figure(figsize=(max(6.0, 2.2 + 0.55 * len(variants) * ncol), 6.0), layout="constrained")
    axes = fig.subplots(2, ncol, squeeze=False, sharey="row")
    colors = [f"C{i % 10}" for i in range(len(variants))]
    x = np.arange(len(variants))
    for j, case in enumerate(cases):
        ax, bx = axes[0, j], axes[1, j]
        for i, v in enumerate(variants):
            s = cells.get((case, v))
            if s is None or not s["episodes"]:
                ax.text(i, 0.5, "not run", ha="center", va="center", rotation=90, fontsize=7, color="0.5")
                continue
            rate = s["success"] / s["episodes"]
            lo, hi = s["success_ci"]
            ax.bar(i, rate, color=colors[i], yerr=[[rate - lo], [hi - rate]], capsize=3)
            ax.text(i, hi + 0.02, f"{s['success']}/{s['episodes']}", ha="center", fontsize=7)
            if s["path_mean_m"] is not None:
                m, ci = s["path_mean_m"], s["path_ci_m"]
                bx.errorbar(i, m, yerr=[[m - ci[0]], [ci[1] - m]], fmt="o", color=colors[i], capsize=3)
        bx.axhline(ROUTE_OPTIMUM_M, color="k", ls="--", lw=0.8)
        ax.set_title(str(case))
        ax.set_ylim(0, 1.12)
        for a in (ax, bx):
            a.set_xticks(x, variants, rotation=60, ha="right", fontsize=8)
            a.set_xlim(-0.6, len(variants) - 0.4)
            a.grid(True, axis="y", alpha=0.3)
    axes[0, 0].set_ylabel("success rate (95% Wilson CI)")
    axes[1, 0].set_ylabel("path m, mean of successes (95% CI)")
    if title:
        fig.suptitle(title)
    return fig

