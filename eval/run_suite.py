"""Batch evaluation of a scenario suite in IR-SIM (CPU): every (world, planner) pair, one table.

    python eval/run_suite.py                                   # suite=reference: the reference's worlds
    python eval/run_suite.py suite=builtin planners=[neupan,mfneupan] out=results/builtin.json
    python eval/run_suite.py suite=reference planners=[mfneupan] suite.only=[dyna_obs,dyna_non_obs]

A suite (``configs/suite/*.yaml``) lists worlds with their route and episode count; paths are
relative to the repository root. For the reference's worlds the table puts the reference NeuPAN's
measured numbers (``../shared/anchors/neupan_irsim_baseline.json``, when present) next to ours.
Writes one JSON (every episode of every cell), a CSV and a Markdown table (docs/closed_loop_results.md has them).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import csv  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import pathlib  # noqa: E402

import hydra  # noqa: E402
from hydra.utils import get_original_cwd  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402
from tqdm import tqdm  # noqa: E402

from mfneupan_jax import cli  # noqa: E402
from mfneupan_jax import sim  # noqa: E402

log = logging.getLogger(__name__)
ROOT = pathlib.Path(__file__).resolve().parents[1]
PLANNER_DIR = ROOT / "configs" / "planner"
_BASELINE_MODE = {"neupan": "none", "neupan_ref": "none", "mfneupan": "none", "neupan_gtvel": "ground_truth"}


def _abs(path: str, base: pathlib.Path) -> pathlib.Path:
    p = pathlib.Path(path).expanduser()
    return p if p.is_absolute() else base / p


def planner_config(name: str) -> dict:
    """The composed ``planner`` group option ``name`` (same composition as ``run_irsim.py``).

    Called inside the hydra app, whose global config search path ``hydra.compose`` reuses.
    """
    if not (PLANNER_DIR / f"{name}.yaml").is_file():
        options = sorted(p.stem for p in PLANNER_DIR.glob("*.yaml"))
        raise ValueError(f"unknown planner {name!r}; options: {options}")
    cfg = hydra.compose(config_name="run_irsim", overrides=[f"planner={name}"])
    return OmegaConf.to_container(cfg.planner, resolve=True)


def load_baseline(path: pathlib.Path) -> dict:
    if not path.is_file():
        return {}
    cells = json.loads(path.read_text()).get("cells", [])
    return {(c["world"], c["point_velocities"]): c for c in cells}


def markdown(rows: list[dict]) -> str:
    head = ("| world | planner | success (95% CI) | collision | timeout | path m (median, successes) "
            "| step ms median / p95 | reference NeuPAN: success / collision, path m, step ms |")
    lines = [head, "|" + "---|" * 8]
    for r in rows:
        s = r["summary"]
        ref = r.get("reference")
        ref_txt = (f"{ref['success']}/{ref['episodes']} / {ref['collision']}, "
                   f"{ref['path_length_m_median_of_successes'] or '-'}, {ref['planner_step_ms_median']}"
                   if ref else "-")
        path = s.get("path_length_m_median_of_successes")
        ci = s.get("success_rate_ci95")
        ci_txt = f" ({ci[0]:.2f}-{ci[1]:.2f})" if ci else ""
        lines.append(
            f"| {r['world']} | {r['planner']} | {s['success']}/{s['episodes']}{ci_txt} | {s['collision']} "
            f"| {s['timeout']} | {'-' if path is None else f'{path:.2f}'} "
            f"| {_fmt(s.get('step_ms_median'))} / {_fmt(s.get('step_ms_p95'))} | {ref_txt} |"
        )
    return "\n".join(lines)


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.2f}"


@hydra.main(version_base=None, config_path="../configs", config_name="run_suite")
@cli.user_errors
def main(cfg: DictConfig) -> list:
    cli.setup()
    raw = OmegaConf.to_container(cfg, resolve=True)
    suite = raw["suite"]
    unknown = sorted(set(suite.get("only") or []) - {w["name"] for w in suite["worlds"]})
    if unknown:
        raise ValueError(f"suite.only names unknown worlds {unknown}")
    worlds = [w for w in suite["worlds"] if not suite.get("only") or w["name"] in suite["only"]]
    baseline = load_baseline(_abs(raw["baseline"], ROOT))
    out = pathlib.Path(raw["out"]) if raw["out"] else pathlib.Path(
        hydra.core.hydra_config.HydraConfig.get().runtime.output_dir) / f"suite_{suite['name']}.json"
    if not out.is_absolute():
        out = pathlib.Path(get_original_cwd()) / out
    out.parent.mkdir(parents=True, exist_ok=True)
    settings = sim.EpisodeSettings(max_steps=int(raw["max_steps"]),
                                   arrive_threshold=float(raw["arrive_threshold"]))

    cells = [(w, p) for p in raw["planners"] for w in worlds]
    planner_cfgs = {p: planner_config(p) for p in raw["planners"]}
    bar = tqdm(total=sum(int(w.get("episodes", 1)) for w, _ in cells), desc="suite", unit="ep",
               disable=not raw["progress_bar"])
    rows = []
    for w, p in cells:
        world = sim.resolve_world(_abs(w["world"], ROOT), ROOT / "configs" / "worlds")
        route = sim.load_route(_abs(w["route"], ROOT)) if w.get("route") else None
        seeds = list(range(int(w.get("episodes", 1))))
        bar.set_postfix(world=w["name"], planner=p)
        pcfg = sim.with_route_settings(planner_cfgs[p], _abs(w["route"], ROOT) if w.get("route") else None)
        name = sim.controller_name(None, pcfg, p)  # a preset may name the controller it configures
        report = sim.run_episodes(
            world, lambda name=name, pcfg=pcfg: sim.make_controller(name, pcfg, raw["robot"]), seeds, route,
            settings, on_episode=lambda ep: bar.update(1),
        )
        ref = baseline.get((f"{w['name']}/diff", _BASELINE_MODE.get(p, "none"))) if w.get("reference") else None
        rows.append({"world": w["name"], "planner": p, "seeds": seeds, "summary": report["summary"],
                     "episodes": report["episodes"], "reference": ref})
    bar.close()

    out.write_text(json.dumps({"suite": suite, "max_steps": settings.max_steps, "cells": rows,
                               "versions": sim.versions(), "cpu": sim.cpu_name()}, indent=1))
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["world", "planner", "success", "episodes", "success_ci95_low",
                     "success_ci95_high", "collision", "timeout", "path_m_median_of_successes",
                     "step_ms_median", "step_ms_p95"])
        for r in rows:
            s = r["summary"]
            ci = s.get("success_rate_ci95") or [None, None]
            wr.writerow([r["world"], r["planner"], s["success"], s["episodes"], ci[0], ci[1],
                         s["collision"], s["timeout"], s.get("path_length_m_median_of_successes"),
                         s.get("step_ms_median"), s.get("step_ms_p95")])
    table = markdown(rows)
    out.with_suffix(".md").write_text(table + "\n")
    print(table)
    print(f"wrote {out} (+ .csv, .md)")
    return rows


if __name__ == "__main__":
    main()
