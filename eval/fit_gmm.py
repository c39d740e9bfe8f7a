"""Fits the prediction GMM preset from lateral deviations of moving obstacles, writes a YAML.

    python eval/fit_gmm.py world=../shared/anchors/irsim_worlds/dyna_obs/env.yaml episodes=3 \
        steps=300 out=configs/prediction/gmm_fitted.yaml
    python eval/fit_gmm.py trajectories=tracks.npz out=configs/prediction/gmm_fitted.yaml

Sources: ``trajectories`` (an .npz of ``(T_i, 2)`` arrays sampled every ``dt``, e.g. recorded
track positions) or, without it, the moving obstacles of an IR-SIM world (robot held still).
The fit itself is ``mfneupan_jax.prediction.fit_gmm_from_trajectories`` (scikit-learn).
Use the result with ``prediction@planner.prediction=gmm_fitted``.
"""

from __future__ import annotations

import logging
import pathlib

import hydra
import numpy as np
import yaml
from hydra.utils import get_original_cwd
from omegaconf import DictConfig, OmegaConf

from mfneupan_jax import cli
from mfneupan_jax.prediction import fit_gmm_from_trajectories

log = logging.getLogger(__name__)


def _abs(path: str) -> pathlib.Path:
    p = pathlib.Path(path).expanduser()
    return p if p.is_absolute() else pathlib.Path(get_original_cwd()) / p


def _irsim_trajectories(world: pathlib.Path, seeds, steps: int):
    from mfneupan_jax import sim  # noqa: PLC0415 - needs the irsim extra

    trajs = []
    for seed in seeds:
        env = sim.make_env(world, seed)
        moving = [o for o in env.obstacle_list if not o.static]
        pos = np.zeros((steps, len(moving), 2))
        for t in range(steps):
            pos[t] = [np.asarray(o.state).reshape(-1)[:2] for o in moving]
            env.step(np.zeros((2, 1)))
        env.end(0)
        trajs += [pos[:, k] for k in range(len(moving))]
    return trajs


@hydra.main(version_base=None, config_path="../configs", config_name="fit_gmm")
@cli.user_errors
def main(cfg: DictConfig) -> dict:
    c = OmegaConf.to_container(cfg, resolve=True)
    if c["trajectories"]:
        data = np.load(_abs(c["trajectories"]))
        trajs = [data[k] for k in data.files]
    else:
        seeds = range(int(c["seed_start"]), int(c["seed_start"]) + int(c["episodes"]))
        trajs = _irsim_trajectories(_abs(c["world"]), seeds, int(c["steps"]))
    fit = fit_gmm_from_trajectories(trajs, float(c["dt"]), int(c["horizon"]),
                                    int(c["n_components"]), float(c["min_speed"]), int(c["seed"]))
    n = fit.pop("num_deviations")
    preset = {"defaults": ["gmm", "_self_"], **fit}
    out = _abs(c["out"])
    out.parent.mkdir(parents=True, exist_ok=True)
    source = (f"trajectories={c['trajectories']}" if c["trajectories"] else
              f"world={c['world']} episodes={c['episodes']} seed_start={c['seed_start']} steps={c['steps']}")
    header = (f"# Fitted by eval/fit_gmm.py from {n} lateral deviations ({len(trajs)} trajectories):\n"
              f"#   python eval/fit_gmm.py {source} dt={c['dt']} horizon={c['horizon']} "
              f"min_speed={c['min_speed']} n_components={c['n_components']} seed={c['seed']}\n")
    out.write_text(header + yaml.safe_dump(preset, sort_keys=False))
    log.info("wrote %s: %s", out, fit)
    print(yaml.safe_dump(fit, sort_keys=False))
    return fit


if __name__ == "__main__":
    main()
