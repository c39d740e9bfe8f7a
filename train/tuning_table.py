"""One Markdown table comparing tuner runs (``train/tune_weights.py``), e.g. its estimators on the
same rollout budget (docs/tuning.md):

    python train/tuning_table.py runs=[outputs/smoothed,outputs/cmaes,outputs/pathwise]

Per run: the estimator, scenes and rollouts per iteration, the median seconds of an iteration
after the first (which compiles), the median over iterations of ``max_k |g_k| / se_k`` (how far
the estimate stands out of its own noise; CMA-ES has none), the weights before and after, and the
held-out scenes before and after (success / collision / timeout) with the successes gained and
lost and the exact McNemar p, and the mean path of the held-out successes before and after.
Writes Markdown and a JSON of the rows, and prints the table.
"""

from __future__ import annotations

import json
import pathlib

import hydra
import numpy as np
from hydra.core.hydra_config import HydraConfig
from hydra.utils import get_original_cwd
from omegaconf import DictConfig, OmegaConf

from mfneupan_jax import cli


def _load(path: str) -> dict:
    p = pathlib.Path(path).expanduser()
    if not p.is_absolute():
        p = pathlib.Path(get_original_cwd()) / p
    if p.is_dir():
        p = p / "tune_weights.json"
    if not p.is_file():
        raise FileNotFoundError(f"runs: {path} is neither a tune_weights.json nor a run directory with one")
    return json.loads(p.read_text())


def row(run: dict) -> dict:
    """The table's row of one ``tune_weights.json``."""
    t = run["settings"]["tune"]
    names = list(t["names"])
    hist = run["history"]
    est = t["gradient"]
    rollouts = t["batch"] * (1 if est == "pathwise" else 2 * t["pairs"] + 1)
    secs = [h["seconds"] for h in hist[1:]] or [hist[0]["seconds"]]
    snr = [max(abs(h[f"grad_log_{n}"]) / h[f"grad_se_log_{n}"] for n in names)
           for h in hist if all(np.isfinite(h[f"grad_se_log_{n}"]) and h[f"grad_se_log_{n}"] > 0 for n in names)]
    b, a, p = run["held_out_before"], run["held_out_after"], run["held_out_paired"]
    return {
        "estimator": est, "iterations": len(hist), "scenes_per_iteration": t["batch"],
        "rollouts_per_iteration": rollouts, "seconds_per_iteration": float(np.median(secs)),
        "grad_over_se_median": float(np.median(snr)) if snr else None,
        "initial": run["initial_weights"], "tuned": run["tuned_weights"],
        "held_out": b["episodes"],
        "before": f"{b['success']}/{b['collision']}/{b['timeout']}",
        "after": f"{a['success']}/{a['collision']}/{a['timeout']}",
        "gained": p["gained"], "lost": p["lost"], "mcnemar_p": p["mcnemar_p"],
        "path_before_m": b.get("mean_path_m"), "path_after_m": a.get("mean_path_m"),
    }


def _m(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def markdown(rows: list[dict]) -> str:
    head = ("| estimator | scenes x rollouts / iteration | s / iteration | max grad / SE (median) | weights "
            "| held-out before: success/collision/timeout | after | gained / lost, McNemar p "
            "| mean path of successes (m), before -> after |")
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        w = ", ".join(f"{n} {r['initial'][n]:.3g} -> {r['tuned'][n]:.3g}" for n in r["tuned"])
        snr = "-" if r["grad_over_se_median"] is None else f"{r['grad_over_se_median']:.2f}"
        lines.append(f"| {r['estimator']} ({r['iterations']} it.) | {r['scenes_per_iteration']} x "
                     f"{r['rollouts_per_iteration']} | {r['seconds_per_iteration']:.0f} | {snr} | {w} "
                     f"| {r['before']} ({r['held_out']}) | {r['after']} | {r['gained']} / {r['lost']}, "
                     f"{r['mcnemar_p']:.3g} | {_m(r['path_before_m'])} -> {_m(r['path_after_m'])} |")
    return "\n".join(lines) + "\n"


@hydra.main(version_base=None, config_path="../configs", config_name="tuning_table")
@cli.user_errors
def main(cfg: DictConfig) -> list[dict]:
    raw = OmegaConf.to_container(cfg, resolve=True)
    if not raw["runs"]:
        raise ValueError("runs: name at least one tuner run")
    rows = [row(_load(r)) for r in raw["runs"]]
    text = markdown(rows)
    out = pathlib.Path(raw["out"]) if raw["out"] else pathlib.Path(HydraConfig.get().runtime.output_dir) / "tuning_table.md"
    if not out.is_absolute():
        out = pathlib.Path(get_original_cwd()) / out
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    out.with_suffix(".json").write_text(json.dumps(rows, indent=1))
    print(text)
    print(f"wrote {out}, {out.with_suffix('.json')}")
    return rows


if __name__ == "__main__":
    main()
