"""Tune planner weights (default ``rho_1`` and ``eta``) by gradient on batched MJX rollouts.

    python train/tune_weights.py                                  # planner=neupan, 20 iterations
    python train/tune_weights.py tune.names=[rho_1,eta,d_max] tune.iterations=40 scene.steps=150
    python train/tune_weights.py planner=neupan planner_velocities=false wandb.mode=offline
    python train/tune_weights.py planner=mfneupan                 # perception in the loop

With ``planner=mfneupan`` the rollouts run MfNeuPAN's perception, prediction and multi-frame set
in the loop from the lidar points alone (:class:`mfneupan_jax.sim.mjx_env.MultiFrameSpec`);
``planner_velocities`` (default: true for single-frame planners, as ``neupan_gtvel``; false for
``mfneupan``) hands the planner, or perception, the true obstacle velocities.

Each iteration draws ``tune.batch`` fresh scenes (movers crossing a straight 20 m route,
:func:`mfneupan_jax.sim.mjx_env.random_scenes`), estimates the gradient of the loss in ``log w``
(``tune.gradient=smoothed``: from ``2 tune.pairs`` perturbed weight sets; ``pathwise``: by
``jax.grad`` through the rollouts; :mod:`mfneupan_jax.tuning`) and takes an Adam step. Held-out
scenes are scored before and after, paired (exact McNemar p of the successes gained and lost).
Writes to ``out_dir``: ``tune_weights.json`` (settings, per-iteration history, held-out results
per scene), ``tune_weights.csv`` (the history), ``tune_weights.png`` and ``tuned_weights.yaml``,
the weights found, for a planner's ``weights`` (``python eval/run_irsim.py planner=neupan
planner.weights.rho_1=...``, or merge the file into a planner config).
"""

from __future__ import annotations

import os

# One XLA/BLAS thread per device, set before jax/numpy are imported (see STACK_NOTES). The
# rollouts are sharded over the local devices; a CPU host has one unless MFNEUPAN_SHARD_DEVICES=N
# asks for N host devices (an explicit XLA_FLAGS wins).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
if "XLA_FLAGS" not in os.environ:
    # MFNEUPAN_SHARD_DEVICES=N: N host CPU devices (off by default, see docs/batch_engine.md)
    _n = int(os.environ.get("MFNEUPAN_SHARD_DEVICES", "1"))
    os.environ["XLA_FLAGS"] = ((f"--xla_force_host_platform_device_count={_n} " if _n > 1 else "")
                               + "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
from mfneupan_jax import cli  # noqa: E402 - XLA reads its flags at the first computation

cli.host_device_pool()  # more XLA threads than forced host devices

import csv  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import pathlib  # noqa: E402
import time  # noqa: E402

import hydra  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
import yaml  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from hydra.utils import get_original_cwd  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402
from tqdm import tqdm  # noqa: E402

from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402

from mfneupan_jax.config import from_dict, to_dict  # noqa: E402
from mfneupan_jax.multiframe import MfNeuPAN  # noqa: E402
from mfneupan_jax.planner import Planner, make_path  # noqa: E402
from mfneupan_jax.sim import mjx_env  # noqa: E402
from mfneupan_jax.sim.stats import mcnemar_exact  # noqa: E402
from mfneupan_jax.tuning import (  # noqa: E402
    TuneConfig,
    TuneStep,
    log_weights,
    smoothed_gradient,
    with_log_weights,
)

log = logging.getLogger(__name__)


def _devices(requested, chunk: int, batch: int) -> list:
    """The local devices the rollouts are sharded over: ``requested`` of them (``None``: as many
    as divide both the rollout chunk and the batch of scenes, at most all)."""
    local = jax.local_devices()
    if requested is not None:
        n = int(requested)
        if not 1 <= n <= len(local):
            raise ValueError(f"devices={n}: this host has {len(local)} local device(s)")
        if chunk % n or batch % n:
            raise ValueError(f"devices={n} must divide tune.batch={batch} (and the chunk of {chunk} rollouts)")
        return local[:n]
    n = max(k for k in range(1, len(local) + 1) if chunk % k == 0 and batch % k == 0)
    return local[:n]


def _summary(metrics: dict, losses) -> dict:
    n = len(metrics["success"])
    t = metrics["time_s"][metrics["success"]]
    return {
        "episodes": n,
        "success": int(metrics["success"].sum()),
        "collision": int(metrics["collision"].sum()),
        "timeout": int(n - metrics["success"].sum() - metrics["collision"].sum()),
        "mean_time_s": float(np.mean(t)) if t.size else None,
        "mean_min_clearance_m": float(np.mean(metrics["min_clearance_m"])),
        "mean_loss": float(np.mean(losses)),
        # perception's point-velocity error (planner=mfneupan only; mean of the episodes' RMS)
        "mean_velocity_rmse": (float(np.nanmean(metrics["velocity_rmse"]))
                               if np.any(np.isfinite(metrics["velocity_rmse"])) else None),
    }


def _table(before: dict, after: dict) -> str:
    rows = [("success", "success"), ("collision", "collision"), ("timeout", "timeout"),
            ("mean time to goal (s)", "mean_time_s"), ("mean min clearance (m)", "mean_min_clearance_m"),
            ("mean loss", "mean_loss")]
    if before["mean_velocity_rmse"] is not None:
        rows.append(("velocity RMSE (m/s)", "mean_velocity_rmse"))
    fmt = lambda v: "-" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))  # noqa: E731
    lines = [f"{'held-out scenes':<24} {'before':>10} {'after':>10}", "-" * 46]
    lines += [f"{name:<24} {fmt(before[k]):>10} {fmt(after[k]):>10}" for name, k in rows]
    return "\n".join(lines)


@hydra.main(version_base=None, config_path="../configs", config_name="tune_weights")
@cli.user_errors
def main(cfg: DictConfig) -> dict:
    cli.setup()
    raw = OmegaConf.to_container(cfg, resolve=True)
    planner_raw = dict(raw["planner"])
    planner_raw["pan_early_exit"] = False  # the rollouts are vmapped; a fixed loop costs the same
    multi = "perception" in planner_raw or "multiframe" in planner_raw
    if multi:  # planner=mfneupan: perception, prediction and the multi-frame set in the loop
        mf = MfNeuPAN.from_dict(planner_raw, raw["robot"])
        planner, spec = mf.planner, mjx_env.MultiFrameSpec.of(mf)
    else:
        planner, spec = Planner.from_dict(planner_raw, raw["robot"]), None
    pcfg, robot = planner.cfg, planner.robot
    velocities = raw["planner_velocities"]
    if velocities is None:  # true velocities for single-frame planners and *_gtvel oracles
        choice = HydraConfig.get().runtime.choices.get("planner") or ""
        velocities = not multi or choice.endswith("_gtvel")
    velocities = bool(velocities)
    scene_cfg = from_dict(mjx_env.MjxSceneConfig, raw["scene"])
    loss_cfg = from_dict(mjx_env.LossConfig, raw["loss"])
    tune = from_dict(TuneConfig, dict(raw["tune"], names=tuple(raw["tune"]["names"])))
    out_dir = pathlib.Path(raw["out_dir"])
    if not out_dir.is_absolute():
        out_dir = pathlib.Path(get_original_cwd()) / out_dir
    out_dir.mkdir(parents=True, exist_ok=True)

    run = None
    if raw["wandb"]["mode"] in ("online", "offline"):
        import wandb

        run = wandb.init(project=raw["wandb"]["project"], name=raw["wandb"]["name"],
                         mode=raw["wandb"]["mode"], config=raw)
    elif raw["wandb"]["mode"] != "disabled":
        raise ValueError(f"wandb.mode must be disabled, offline or online, got {raw['wandb']['mode']!r}")

    env = mjx_env.make_env(scene_cfg, robot)
    path = make_path(pcfg, np.array([[*scene_cfg.start], [*scene_cfg.goal, 0.0]]))
    base = planner.params
    names = tune.names

    def episode(theta, scene, truncation=0):
        """Loss and record of one rollout with weights ``theta (P,)``."""
        params = base._replace(weights=with_log_weights(base.weights, names, theta))
        rec = mjx_env.rollout(params, pcfg, env, scene, path, velocities, truncation=truncation,
                              multiframe=spec)
        return mjx_env.episode_loss(rec, scene_cfg, loss_cfg)[0], rec

    # One compiled rollout program per run: ``chunk`` rollouts, each with its own weights. The
    # smoothed estimate runs its 2n + 1 weight sets on the batch's scenes as one chunk; the
    # held-out scenes go through the same program in chunks (the last one padded).
    chunk = (2 * tune.pairs + 1) * tune.batch
    devices = _devices(raw.get("devices"), chunk, tune.batch)
    sharding = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))
    shard = lambda tree: jax.device_put(tree, sharding)  # noqa: E731  the leading (batch) axis
    _flat_losses = jax.jit(jax.vmap(episode))
    flat_losses = lambda thetas, scenes: _flat_losses(shard(thetas), shard(scenes))  # noqa: E731

    tile = lambda tree, k: jax.tree.map(lambda a: jnp.concatenate([a] * k, 0), tree)  # noqa: E731

    def smoothed(theta, scenes, key):
        def batch_loss(thetas):  # (2n+1, P) -> (2n+1,) batch means on the same scenes
            losses, _ = flat_losses(jnp.repeat(thetas, tune.batch, axis=0), tile(scenes, len(thetas)))
            return jnp.mean(losses.reshape(len(thetas), tune.batch), axis=1)
        return smoothed_gradient(batch_loss, theta, key, tune.sigma, tune.pairs)

    @jax.jit
    def pathwise(theta, scenes, key):
        del key
        loss, grad = jax.value_and_grad(
            lambda th: jnp.mean(jax.vmap(lambda sc: episode(th, sc, tune.truncation)[0])(scenes)))(theta)
        return TuneStep(loss=loss, grad=grad, perturbed_losses=loss[None])

    estimate = pathwise if tune.gradient == "pathwise" else smoothed

    def evaluate(theta, scenes):
        n = jax.tree.leaves(scenes)[0].shape[0]
        parts = []
        for i in range(0, n, chunk):
            idx = np.minimum(np.arange(i, i + chunk), n - 1)  # pad with the last scene
            parts.append(flat_losses(jnp.broadcast_to(theta, (chunk,) + theta.shape),
                                     jax.tree.map(lambda a: a[idx], scenes)))  # noqa: B023
        return jax.tree.map(lambda *a: jnp.concatenate(a, 0)[:n], *parts)

    key = jax.random.PRNGKey(tune.seed)
    eval_scenes = mjx_env.random_scenes(jax.random.fold_in(key, 1_000_000), scene_cfg,
                                        tune.eval_batch, robot)

    def held_out(theta):
        losses, recs = evaluate(theta, eval_scenes)
        metrics = mjx_env.episode_metrics(recs, scene_cfg)
        per_scene = {k: [None if not np.isfinite(x) else float(x) for x in v.astype(np.float64)]
                     if v.dtype.kind == "f" else v.tolist() for k, v in metrics.items()}
        per_scene["loss"] = np.asarray(losses, np.float64).tolist()
        return _summary(metrics, np.asarray(losses)), per_scene

    theta = log_weights(base.weights, names)
    theta0 = theta
    opt = optax.chain(optax.clip_by_global_norm(tune.max_grad_norm), optax.adam(tune.learning_rate))
    opt_state = opt.init(theta)
    history: list[dict] = []
    t0 = time.perf_counter()
    before, before_scenes = held_out(theta0)
    bar = tqdm(range(tune.iterations), desc="tuning", unit="it", disable=not raw["progress_bar"])
    for it in bar:
        k_scene, k_eps = jax.random.split(jax.random.fold_in(key, it))
        scenes = mjx_env.random_scenes(k_scene, scene_cfg, tune.batch, robot)
        est = estimate(theta, shard(scenes) if tune.gradient == "pathwise" else scenes, k_eps)
        if not bool(jnp.all(jnp.isfinite(est.grad))):
            raise FloatingPointError(f"iteration {it}: non-finite gradient estimate {est.grad}")
        row = {"iteration": it, "loss": float(est.loss),
               "loss_min": float(jnp.min(est.perturbed_losses)),
               "loss_max": float(jnp.max(est.perturbed_losses))}
        row |= {n: float(jnp.exp(theta[i])) for i, n in enumerate(names)}
        row |= {f"grad_log_{n}": float(est.grad[i]) for i, n in enumerate(names)}
        history.append(row)
        updates, opt_state = opt.update(est.grad, opt_state, theta)
        theta = optax.apply_updates(theta, updates)
        bar.set_postfix(loss=f"{row['loss']:.4f}", **{n: f"{float(jnp.exp(theta[i])):.3g}"
                                                     for i, n in enumerate(names)})
        if run is not None:
            run.log({f"tune/{k}": v for k, v in row.items() if k != "iteration"}, step=it)
    bar.close()
    after, after_scenes = held_out(theta)
    seconds = time.perf_counter() - t0
    gained = int(np.sum(np.array(after_scenes["success"]) & ~np.array(before_scenes["success"])))
    lost = int(np.sum(np.array(before_scenes["success"]) & ~np.array(after_scenes["success"])))
    paired = {"gained": gained, "lost": lost, "mcnemar_p": mcnemar_exact(gained, lost)}

    tuned = {n: float(jnp.exp(theta[i])) for i, n in enumerate(names)}
    initial = {n: float(jnp.exp(theta0[i])) for i, n in enumerate(names)}
    result = {
        "settings": {"planner": planner_raw, "scene": to_dict(scene_cfg), "loss": to_dict(loss_cfg),
                     "tune": to_dict(tune), "planner_velocities": velocities,
                     "multiframe_perception": multi, "devices": len(devices)},
        "initial_weights": initial,
        "tuned_weights": tuned,
        "held_out_before": before,
        "held_out_after": after,
        "held_out_paired": paired,
        "held_out_scenes": {"before": before_scenes, "after": after_scenes},
        "history": history,
        "seconds": seconds,
    }
    (out_dir / "tune_weights.json").write_text(json.dumps(result, indent=1))
    with open(out_dir / "tune_weights.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(history[0]))
        w.writeheader()
        w.writerows(history)
    (out_dir / "tuned_weights.yaml").write_text(
        "# planner.weights found by train/tune_weights.py\n" + yaml.safe_dump({"weights": tuned}))
    if raw["plot"]:
        from mfneupan_jax.plots import tuning_figure  # noqa: PLC0415

        tuning_figure(history, names, title=f"Tuning {', '.join(names)} ({pcfg.ref_speed} m/s route)",
                      final=tuned).savefig(out_dir / "tune_weights.png", dpi=110)
    if run is not None:
        run.log({f"held_out/before_{k}": v for k, v in before.items() if v is not None}
                | {f"held_out/after_{k}": v for k, v in after.items() if v is not None})
        run.finish()

    print(_table(before, after))
    print(f"successes gained / lost on the same scenes: {gained} / {lost} "
          f"(exact McNemar p = {paired['mcnemar_p']:.3g})")
    print("weights: " + ", ".join(f"{n} {initial[n]:.4g} -> {tuned[n]:.4g}" for n in names))
    print(f"results: {out_dir / 'tune_weights.json'} (+ .csv, .png, tuned_weights.yaml), {seconds:.0f} s")
    return result


if __name__ == "__main__":
    main()
