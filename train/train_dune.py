"""Train DUNE (point -> latent distance features) for a robot and write a checkpoint.

    python train/train_dune.py                         # default diff robot, checkpoint in the run dir
    python train/train_dune.py robot=polygon train.fit.steps=3000
    python train/train_dune.py out_dir=mfneupan_jax/checkpoints/diff_default   # refresh the shipped one

Relative ``out_dir`` paths are resolved against the directory you launched from.
"""

from __future__ import annotations

import os

# One XLA/BLAS thread: set before jax/numpy are imported (see STACK_NOTES: a busy second core
# otherwise slows CPU linear algebra by 100x). An explicit environment setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import json  # noqa: E402
import logging  # noqa: E402
import pathlib  # noqa: E402

import hydra  # noqa: E402
from hydra.utils import get_original_cwd  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402
from tqdm import tqdm  # noqa: E402

from mfneupan_jax import cli  # noqa: E402
from mfneupan_jax.config import from_dict, to_dict  # noqa: E402
from mfneupan_jax.dune import DuneConfig, DuneTrainConfig, evaluate_dune, save_dune, train_dune  # noqa: E402
from mfneupan_jax.robot import make_robot  # noqa: E402

log = logging.getLogger(__name__)

_TABLE_KEYS = [
    ("val_distance_mae_m", "MAE (all)"),
    ("val_distance_mae_within_3m_m", "MAE (<= 3 m)"),
    ("val_distance_p95_m", "p95 |err|"),
    ("val_distance_max_m", "max |err|"),
    ("max_overestimate_m", "max overestimate"),
]


@hydra.main(version_base=None, config_path="../configs", config_name="train_dune")
@cli.user_errors
def main(cfg: DictConfig) -> dict:
    cli.setup()
    raw = OmegaConf.to_container(cfg, resolve=True)
    net_cfg = from_dict(DuneConfig, raw["train"]["net"])
    fit_cfg = from_dict(DuneTrainConfig, raw["train"]["fit"])
    robot = make_robot(**raw["robot"])
    out_dir = pathlib.Path(raw["out_dir"])
    if not out_dir.is_absolute():
        out_dir = pathlib.Path(get_original_cwd()) / out_dir

    run = None
    if raw["wandb"]["mode"] in ("online", "offline"):
        import wandb

        run = wandb.init(
            project=raw["wandb"]["project"], name=raw["wandb"]["name"], mode=raw["wandb"]["mode"],
            config=raw,
        )
    elif raw["wandb"]["mode"] != "disabled":
        raise ValueError(f"wandb.mode must be disabled, offline or online, got {raw['wandb']['mode']!r}")

    bar = tqdm(total=fit_cfg.steps, desc="DUNE", unit="step", disable=not raw["progress_bar"])
    history: list[dict] = []

    def progress(step: int, logs: dict) -> None:
        history.append(dict(logs, step=step))
        bar.update(step - bar.n)
        bar.set_postfix(loss=f"{logs['loss']:.2e}", dist=f"{logs['dist']:.2e}", lr=f"{logs['lr']:.1e}")
        if run is not None:
            run.log({f"train/{k}": v for k, v in logs.items()}, step=step)

    params, info = train_dune(robot, net_cfg, fit_cfg, progress=progress)
    bar.close()
    metrics = evaluate_dune(params, robot, num_points=fit_cfg.val_points, seed=fit_cfg.val_seed,
                            sample_range=fit_cfg.sample_range)
    meta = {
        "robot": {"vertices": [list(v) for v in robot.vertices]},
        "train": to_dict(fit_cfg),
        "metrics": metrics,
        "train_seconds": info["train_seconds"],
        "label_seconds": info["label_seconds"],
        "final_loss": {k: info[k] for k in ("loss", "mu", "dist", "lam", "obj")},
        "command": "python train/train_dune.py " + " ".join(
            hydra.core.hydra_config.HydraConfig.get().overrides.task
        ),
    }
    save_dune(out_dir, params, meta)
    if run is not None:
        run.log({f"val/{k}": v for k, v in metrics.items()} | {"train_seconds": info["train_seconds"]})
        run.finish()

    run_dir = pathlib.Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir)
    (run_dir / "dune_training.json").write_text(json.dumps(history))
    if raw["plot"] and history:
        from mfneupan_jax.plots import training_figure  # noqa: PLC0415

        training_figure(history, title=f"DUNE training ({len(robot.vertices)}-gon robot)").savefig(
            run_dir / "dune_training.png", dpi=110)

    lines = [f"{'metric':<18} {'value':>12}", "-" * 31]
    lines += [f"{name:<18} {metrics[k] * 1000:>9.2f} mm" for k, name in _TABLE_KEYS]
    lines += [f"{'overestimate frac':<18} {metrics['overestimate_fraction']:>12.2e}",
              f"{'train seconds':<18} {info['train_seconds']:>12.1f}",
              f"checkpoint: {out_dir}",
              f"training curves: {run_dir / 'dune_training.json'}"
              + (" (+ .png)" if raw["plot"] and history else "")]
    print("\n".join(lines))
    log.info("metrics %s", json.dumps(metrics))
    return metrics


if __name__ == "__main__":
    main()
