"""Paired comparison of two closed-loop runs on the seeds they share.

    python eval/compare_runs.py a=results/base.json b=results/variant.json
    python eval/compare_runs.py a=results/suite_np.json b=results/suite_mf.json \
        planner_a=neupan planner_b=mfneupan out=results/compare.json
    python eval/compare_runs.py a=results/irsim.json b=results/mjx.json paired=false

``a`` and ``b`` are ``eval/run_irsim.py`` / ``eval/run_batch.py`` JSONs (one world), ``eval/run_suite.py``
or ``eval/paper_tables.py`` JSONs (``planner_a`` / ``planner_b`` name the table variant) or the
reference's per-seed file ``../shared/anchors/neupan_irsim_seeds.json`` (cells matched by world; ``planner_a`` / ``planner_b`` pick the planner where a suite file holds
several). For each world it prints success / collision / timeout with Wilson intervals, the
seeds on which the two runs disagree with the exact McNemar p-value, and the ratio of total path
lengths on the seeds both complete with a bootstrap interval (``mfneupan_jax.sim.stats``). Writes
the comparison as JSON, the per-seed outcomes and paths as CSV, a Markdown table (one row per
world; the docs' tables are these files) and, per world, a PNG (outcomes per seed, path of b
against a).

``split_by=FIELD`` (a numeric per-episode field of b, e.g. ``stall_break_steps``) repeats the paired
comparison on the seeds where b's FIELD is 0 and where it is above 0 (rows ``world (FIELD = 0)``
and ``world (FIELD > 0)`` in the JSON's ``splits`` and the Markdown table): where a difference
comes from. The split conditions on b's episode, so it describes, it does not test.

``paired=false`` compares the runs as samples instead (an IR-SIM run against an
``eval/run_batch.py`` MJX run: the same seed draws a different scene in each): every episode of
each, two-proportion p-values of the success and collision rates, and the mean path of the
successes (``mfneupan_jax.sim.stats.compare_unpaired``); JSON and Markdown, no per-seed CSV or PNG.
"""

from __future__ import annotations

import csv
import json
import pathlib

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.utils import get_original_cwd
from omegaconf import DictConfig, OmegaConf

from mfneupan_jax import cli
from mfneupan_jax.sim import world_tag
from mfneupan_jax.sim.stats import compare_episodes, compare_unpaired, comparison_markdown, unpaired_markdown


def _abs(path: str) -> pathlib.Path:
    p = pathlib.Path(path).expanduser()
    return p if p.is_absolute() else pathlib.Path(get_original_cwd()) / p


def load_runs(path: pathlib.Path, planner: str | None) -> dict[str, list]:
    """``{world: episodes}`` from a run_irsim.py or run_suite.py JSON, or from a directory: every
    run_irsim.py JSON below it (the jobs of a hydra sweep over seed blocks), merged by world.

    Raises:
      FileNotFoundError: no such file, or a directory without results.
      ValueError: neither format, a planner missing from a suite file, a world held twice, or a
        seed held twice in a directory.
    """
    if path.is_dir():
        merged: dict[str, list] = {}
        for f in sorted(path.rglob("*.json")):
            data = json.loads(f.read_text()) if f.stat().st_size else {}
            if "episodes" in data:  # a run_irsim.py job; other JSON (e.g. a comparison) is skipped
                for world, eps in _runs(data, f, planner).items():
                    merged.setdefault(world, []).extend(eps)
        if not merged:
            raise FileNotFoundError(f"no run_irsim.py results (JSON with 'episodes') below {path}")
        for world, eps in merged.items():
            seeds = [e["seed"] for e in eps]
            if len(set(seeds)) != len(seeds):
                raise ValueError(f"{path}: world {world!r} holds some seeds twice (overlapping jobs)")
            eps.sort(key=lambda e: e["seed"])
        return merged
    if not path.is_file():
        raise FileNotFoundError(f"no such results file: {path}")
    return _runs(json.loads(path.read_text()), path, planner)


def _runs(data: dict, path: pathlib.Path, planner: str | None) -> dict[str, list]:
    """``{world: episodes}`` of one results file's parsed JSON (see :func:`load_runs`)."""
    if "cells" in data and data["cells"] and "seed" in data["cells"][0]:
        # the reference's per-seed outcomes (../shared/anchors/neupan_irsim_seeds.json): one cell
        # per (world, seed) episode
        out = {}
        for c in data["cells"]:
            out.setdefault(str(c["world"]), []).append(c)
        return out
    if "cells" in data and data["cells"] and "variants" in data["cells"][0]:
        # eval/paper_tables.py: one cell per (case, run), named by the table variants it serves
        out = {}
        for c in data["cells"]:
            if planner is None or planner in c["variants"]:
                w = world_tag(str(c["world"]))
                if w in out:
                    raise ValueError(f"{path}: {w!r} has cells of several variants; choose one with "
                                     f"planner_a / planner_b ({_variants(data)})")
                out[w] = c["episodes"]
        if not out:
            raise ValueError(f"{path}: no cell for variant {planner!r}; variants here: {_variants(data)}")
        return out
    if "cells" in data:
        cells = [c for c in data["cells"] if planner is None or c["planner"] == planner]
        if not cells:
            have = sorted({c["planner"] for c in data["cells"]})
            raise ValueError(f"{path}: no cell for planner {planner!r}; planners here: {have}")
        out: dict[str, list] = {}
        for c in cells:
            if c["world"] in out:
                raise ValueError(f"{path}: world {c['world']!r} appears for several planners; "
                                 "choose one with planner_a / planner_b")
            out[c["world"]] = c["episodes"]
        return out
    if "episodes" in data:
        # the world's name as run_irsim.py reports it
        return {world_tag(str((data.get("settings") or {}).get("world", path.stem))): data["episodes"]}
    raise ValueError(f"{path}: not a run_irsim.py or run_suite.py results file (no 'episodes' or 'cells')")


def _variants(data: dict) -> list[str]:
    return sorted({v for c in data["cells"] for v in c["variants"]})


def _rate(c: dict, key: str) -> str:
    ci = c[f"{key}_rate_ci"]
    return f"{c[key]}/{c['episodes']} ({ci[0]:.2f}-{ci[1]:.2f})"


def format_comparison(world: str, name_a: str, name_b: str, r: dict) -> str:
    """A readable block for one world."""
    a, b, p = r["a"], r["b"], r["path"]
    pct = int(round(100 * r["confidence"]))
    w = max(len(name_a), len(name_b), 3)
    lines = [f"{world}: {len(r['seeds'])} shared seeds",
             f"  {'run':{w}s}  {'success (' + str(pct) + '% CI)':22s}  {'collision (' + str(pct) + '% CI)':22s}  timeout"]
    for name, c in ((name_a, a), (name_b, b)):
        lines.append(f"  {name:{w}s}  {_rate(c, 'success'):22s}  {_rate(c, 'collision'):22s}  {c['timeout']}")
    lines.append(f"  success differs on {len(r['only_a_success']) + len(r['only_b_success'])} seeds "
                 f"(only a: {r['only_a_success']}, only b: {r['only_b_success']}); "
                 f"exact McNemar p = {r['success_p_value']:.3f}")
    lines.append(f"  collision differs on {len(r['only_a_collision']) + len(r['only_b_collision'])} "
                 f"seeds (only a: {r['only_a_collision']}, only b: {r['only_b_collision']}); "
                 f"p = {r['collision_p_value']:.3f}")
    if p["ratio"] is None:
        lines.append("  path: no seed that both complete")
    else:
        ci = p["ratio_ci"]
        ci_txt = f" ({pct}% bootstrap CI {ci[0]:+.1%} .. {ci[1]:+.1%})" if ci else ""
        lines.append(f"  path on the {len(p['seeds'])} seeds both complete: a {p['total_a_m']:.1f} m, "
                     f"b {p['total_b_m']:.1f} m, b/a {p['ratio']:+.1%}{ci_txt}, median per seed "
                     f"{p['median_seed_ratio']:+.1%}")
    return "\n".join(lines)


def format_unpaired(world: str, name_a: str, name_b: str, r: dict) -> str:
    """A readable block for one world of an unpaired comparison."""
    pct = int(round(100 * r["confidence"]))
    w = max(len(name_a), len(name_b), 3)
    lines = [f"{world}: {r['a']['episodes']} and {r['b']['episodes']} episodes (unpaired)",
             f"  {'run':{w}s}  {'success (' + str(pct) + '% CI)':22s}  {'collision (' + str(pct) + '% CI)':22s}  timeout"]
    for name, c in ((name_a, r["a"]), (name_b, r["b"])):
        lines.append(f"  {name:{w}s}  {_rate(c, 'success'):22s}  {_rate(c, 'collision'):22s}  {c['timeout']}")
    lines.append(f"  two-proportion p: success {r['success_p_value']:.3f}, collision {r['collision_p_value']:.3f}")
    p = r["path"]
    if p["ratio"] is not None:
        ci = p["ratio_ci"]
        ci_txt = f" ({pct}% bootstrap CI {ci[0]:+.1%} .. {ci[1]:+.1%})" if ci else ""
        lines.append(f"  mean path of successes: a {p['mean_a_m']:.2f} m, b {p['mean_b_m']:.2f} m, "
                     f"b/a {p['ratio']:+.1%}{ci_txt}")
    return "\n".join(lines)


def split_by_field(a: list, b: list, field: str) -> dict[str, tuple[list, list]]:
    """The seeds shared by ``a`` and ``b`` in two groups by b's numeric ``field``: ``{"= 0": (a
    episodes, b episodes), "> 0": (...)}``, an empty group left out.

    Raises:
      ValueError: an episode of b without ``field``, or a value that is not a number.
    """
    seeds_a = {int(e["seed"]): e for e in a}
    groups: dict[str, tuple[list, list]] = {"= 0": ([], []), "> 0": ([], [])}
    for e in b:
        if field not in e:
            have = sorted(k for k, v in e.items() if isinstance(v, (int, float)) and not isinstance(v, bool))
            raise ValueError(f"split_by={field!r}: b's episodes have no such field; numeric fields: {have}")
        v = e[field]
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            raise ValueError(f"split_by={field!r}: seed {e['seed']} has {v!r}, not a number")
        s = int(e["seed"])
        if s in seeds_a:
            g = groups["> 0" if v > 0 else "= 0"]
            g[0].append(seeds_a[s])
            g[1].append(e)
    return {k: g for k, g in groups.items() if g[1]}


def _unpaired(raw, pa, pb, runs_a, runs_b, worlds) -> dict:
    res, blocks = {}, []
    for w in worlds:
        res[w] = compare_unpaired(runs_a[w], runs_b[w], confidence=float(raw["confidence"]),
                                  n_boot=int(raw["bootstrap"]), seed=int(raw["seed"]))
        blocks.append(format_unpaired(w, f"a={pa.name}", f"b={pb.name}", res[w]))
    out = _abs(raw["out"]) if raw["out"] else pathlib.Path(HydraConfig.get().runtime.output_dir) / "compare.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"a": str(pa), "b": str(pb), "paired": False, "worlds": res}, indent=1))
    names = (raw.get("name_a") or pa.stem, raw.get("name_b") or pb.stem)
    out.with_suffix(".md").write_text(unpaired_markdown(res, *names))
    print("\n\n".join(blocks))
    print(f"wrote {out}, {out.with_suffix('.md')}")
    return res


@hydra.main(version_base=None, config_path="../configs", config_name="compare_runs")
@cli.user_errors
def main(cfg: DictConfig) -> dict:
    raw = OmegaConf.to_container(cfg, resolve=True)
    pa, pb = _abs(str(raw["a"])), _abs(str(raw["b"]))
    runs_a, runs_b = load_runs(pa, raw["planner_a"]), load_runs(pb, raw["planner_b"])
    worlds = [w for w in runs_a if w in runs_b]
    if not worlds:
        raise ValueError(f"no world in common: {sorted(runs_a)} vs {sorted(runs_b)}")
    if not raw.get("paired", True):
        return _unpaired(raw, pa, pb, runs_a, runs_b, worlds)
    res = {}
    blocks = []
    for w in worlds:
        r = compare_episodes(runs_a[w], runs_b[w], confidence=float(raw["confidence"]),
                             n_boot=int(raw["bootstrap"]), seed=int(raw["seed"]))
        res[w] = r
        blocks.append(format_comparison(w, f"a={pa.name}", f"b={pb.name}", r))
    splits = {}
    if raw.get("split_by"):
        field = str(raw["split_by"])
        for w in worlds:
            for k, (ea, eb) in split_by_field(runs_a[w], runs_b[w], field).items():
                name = f"{w} ({field} {k})"
                splits[name] = compare_episodes(ea, eb, confidence=float(raw["confidence"]),
                                                n_boot=int(raw["bootstrap"]), seed=int(raw["seed"]))
                blocks.append(format_comparison(name, f"a={pa.name}", f"b={pb.name}", splits[name]))
    out = _abs(raw["out"]) if raw["out"] else pathlib.Path(HydraConfig.get().runtime.output_dir) / "compare.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"a": str(pa), "b": str(pb), "worlds": res}
    if splits:
        doc["split_by"], doc["splits"] = str(raw["split_by"]), splits
    out.write_text(json.dumps(doc, indent=1))
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["world", "seed", "outcome_a", "outcome_b", "path_m_a", "path_m_b"])
        for w, r in res.items():
            wr.writerows([w, *row] for row in r["per_seed"])
    names = (raw.get("name_a") or pa.stem, raw.get("name_b") or pb.stem)
    out.with_suffix(".md").write_text(comparison_markdown({**res, **splits}, *names))
    written = [out, out.with_suffix(".csv"), out.with_suffix(".md")]
    if raw["plot"]:
        from mfneupan_jax.plots import comparison_figure  # noqa: PLC0415

        for w, r in res.items():
            png = out.with_name(f"{out.stem}_{w}.png")
            comparison_figure(r, f"a={pa.stem}", f"b={pb.stem}", title=w).savefig(png, dpi=110)
            written.append(png)
    print("\n\n".join(blocks))
    print("wrote " + ", ".join(map(str, written)))
    return res


if __name__ == "__main__":
    main()
