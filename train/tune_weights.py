"""Tune planner weights (default ``rho_1`` and ``eta``) by gradient on batched MJX rollouts.

    python train/tune_weights.py                                  # planner=neupan, 20 iterations
    python train/tune_weights.py tune.names=[rho_1,eta,d_max] tune.iterations=40 scene.steps=150
    python train/tune_weights.py planner=neupan planner_velocities=false wandb.mode=offline
    python train/tune_weights.py planner=mfneupan                 # perception in the loop
    W=../shared/anchors/irsim_worlds/dyna_non_obs
    python train/tune_weights.py world=$W/env.yaml route=$W/reference_planner.yaml tune.gradient=cmaes

``world=`` (an IR-SIM world YAML, with ``route=`` its ``reference_planner.yaml``) tunes on that
world's scenes in the batch engine (:func:`mfneupan_jax.sim.mjx_world.make_world_rollout`:
``world_steps`` control steps a rollout, training seeds from 1,000,000 up) and scores held-out
seeds ``eval_seed_start..`` as whole episodes (``eval_max_steps``), as ``eval/run_batch.py``
would with the same weights. Otherwise the scenes are ``scene:``'s straight-route crossings.

With ``planner=mfneupan`` the rollouts run MfNeuPAN's perception, prediction and multi-frame set
in the loop from the lidar points alone (:class:`mfneupan_jax.sim.mjx_env.MultiFrameSpec`);
``planner_velocities`` (default: true for single-frame planners, as ``neupan_gtvel``; false for
``mfneupan``) hands the planner, or perception, the true obstacle velocities.

Each iteration draws ``tune.batch`` fresh scenes, estimates the gradient of the loss in ``log w``
with its standard error per component (``tune.gradient=smoothed``: ``2 tune.pairs`` perturbed
weight sets per scene; ``pathwise``: ``jax.grad`` through the rollouts; :mod:`mfneupan_jax.tuning`)
and takes an Adam step, or runs a CMA-ES generation (``cmaes``, evosax). Held-out scenes are
scored before and after, paired (exact McNemar p of the successes gained and lost). Writes to
``out_dir``: ``tune_weights.json`` (settings, per-iteration history, held-out results per
scene), ``tune_weights.csv`` (the history), ``tune_weights.png``, ``tuned_weights.yaml`` (a
planner preset: the planner with the weights found; copy it to ``configs/planner/<name>.yaml``
and run ``planner=<name>``) and ``checkpoint.pkl`` after every iteration
(``resume=<path to checkpoint.pkl>`` goes on from it).
"""

from __future__ import annotations

import os

# One XLA/BLAS thread per device, set before jax/numpy are imported (see STACK_NOTES). The
# rollouts are sharded over the local devices: a CPU host gets one device per core
# (MFNEUPAN_SHARD_DEVICES=N: N devices; an explicit XLA_FLAGS wins; hosts with GPUs use those).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from mfneupan_jax import cli  # noqa: E402 - XLA reads its flags at the first computation

cli.host_devices_per_core()  # one device per core, and the thread pool they need

import csv  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import pathlib  # noqa: E402
import pickle  # noqa: E402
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

from mfneupan_jax import sim  # noqa: E402
from mfneupan_jax.config import from_dict, to_dict  # noqa: E402
from mfneupan_jax.multiframe import MfNeuPAN  # noqa: E402
from mfneupan_jax.planner import Planner, make_path  # noqa: E402
from mfneupan_jax.sim import mjx_env, mjx_world, worlds  # noqa: E402
from mfneupan_jax.sim.metrics import _polyline_length  # noqa: E402
from mfneupan_jax.sim.stats import mcnemar_exact  # noqa: E402
from mfneupan_jax.tuning import (  # noqa: E402
    TuneConfig,
    TuneStep,
    cmaes,
    log_weights,
    per_scene_mean,
    smoothed_gradient,
    with_log_weights,
)

ROOT = pathlib.Path(__file__).resolve().parents[1]
TRAIN_SEED0 = 1_000_000  # world=: training seeds start here; held-out seeds must stay below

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
    """Held-out summary of straight-route scenes (``mjx_env.episode_metrics``)."""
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
        "mean_path_m": None,
        # perception's point-velocity error (planner=mfneupan only; mean of the episodes' RMS)
        "mean_velocity_rmse": (float(np.nanmean(metrics["velocity_rmse"]))
                               if np.any(np.isfinite(metrics["velocity_rmse"])) else None),
    }


def _world_summary(episodes: list[dict], dt: float) -> dict:
    """Held-out summary of whole world episodes (``mjx_world.episode_dicts``)."""
    ok = [e for e in episodes if e["success"]]
    rmse = [e["velocity_rmse_mps"] for e in episodes if e["velocity_rmse_mps"] is not None]
    return {
        "episodes": len(episodes),
        "success": len(ok),
        "collision": sum(e["collision"] for e in episodes),
        "timeout": sum(e["timeout"] for e in episodes),
        "mean_time_s": float(np.mean([e["steps"] * dt for e in ok])) if ok else None,
        "mean_min_clearance_m": float(np.mean([e["min_clearance_m"] for e in episodes])),
        "mean_loss": None,
        "mean_path_m": float(np.mean([e["path_length_m"] for e in ok])) if ok else None,
        "mean_velocity_rmse": float(np.mean(rmse)) if rmse else None,
    }


def _table(before: dict, after: dict) -> str:
    rows = [("success", "success"), ("collision", "collision"), ("timeout", "timeout"),
            ("mean time to goal (s)", "mean_time_s"), ("mean path (m)", "mean_path_m"),
            ("mean min clearance (m)", "mean_min_clearance_m"), ("mean loss", "mean_loss")]
    if before["mean_velocity_rmse"] is not None:
        rows.append(("velocity RMSE (m/s)", "mean_velocity_rmse"))
    rows = [r for r in rows if before[r[1]] is not None or after[r[1]] is not None]
    fmt = lambda v: "-" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))  # noqa: E731
    lines = [f"{'held-out scenes':<24} {'before':>10} {'after':>10}", "-" * 46]
    lines += [f"{name:<24} {fmt(before[k]):>10} {fmt(after[k]):>10}" for name, k in rows]
    return "\n".join(lines)


def _scene_setup(raw: dict, planner_raw: dict, name: str, multi: bool, loss_cfg, tune) -> dict:
    """Straight-route MJX scenes (``scene:``): the rollouts, the scene draws and the held-out
    scoring of :func:`main`."""
    if multi:  # planner=mfneupan: perception, prediction and the multi-frame set in the loop
        mf = MfNeuPAN.from_dict(planner_raw, raw["robot"])
        planner, spec = mf.planner, mjx_env.MultiFrameSpec.of(mf)
    else:
        planner, spec = Planner.from_dict(planner_raw, raw["robot"]), None
    pcfg, robot = planner.cfg, planner.robot
    velocities = raw["planner_velocities"]
    if velocities is None:  # true velocities for single-frame planners and *_gtvel oracles
        velocities = not multi or name.endswith("_gtvel")
    velocities = bool(velocities)
    scene_cfg = from_dict(mjx_env.MjxSceneConfig, raw["scene"])
    env = mjx_env.make_env(scene_cfg, robot)
    path = make_path(pcfg, np.array([[*scene_cfg.start], [*scene_cfg.goal, 0.0]]))
    base = planner.params

    def episode(theta, scene, truncation=0):
        """Loss and record of one rollout with weights ``theta (P,)``."""
        params = base._replace(weights=with_log_weights(base.weights, tune.names, theta))
        rec = mjx_env.rollout(params, pcfg, env, scene, path, velocities, truncation=truncation,
                              multiframe=spec)
        return mjx_env.episode_loss(rec, scene_cfg, loss_cfg)[0], rec

    eval_scenes = mjx_env.random_scenes(jax.random.fold_in(jax.random.PRNGKey(tune.seed), 1_000_000),
                                        scene_cfg, tune.eval_batch, robot)

    def held_out(theta, flat_losses):
        losses, recs = flat_losses(jnp.broadcast_to(theta, (tune.eval_batch,) + theta.shape), eval_scenes)
        metrics = mjx_env.episode_metrics(recs, scene_cfg)
        per_scene = {k: [None if not np.isfinite(x) else float(x) for x in v.astype(np.float64)]
                     if v.dtype.kind == "f" else v.tolist() for k, v in metrics.items()}
        per_scene["loss"] = np.asarray(losses, np.float64).tolist()
        return _summary(metrics, np.asarray(losses)), per_scene

    return {
        "base": base, "episode": episode,
        "pathwise_episode": lambda th, sc: episode(th, sc, tune.truncation)[0],
        "draw": lambda k, it: mjx_env.random_scenes(k, scene_cfg, tune.batch, robot),
        "held_out": held_out,
        "settings": {"scene": to_dict(scene_cfg), "planner_velocities": velocities},
        "title": f"{pcfg.ref_speed} m/s route",
    }


def _world_setup(raw: dict, planner_raw: dict, name: str, loss_cfg, tune) -> dict:
    """``world=``: an IR-SIM world's scenes in the batch engine (``mjx_world``), training
    rollouts cut at ``world_steps``, held-out seeds run as whole episodes."""
    world_arg = str(raw["world"])
    world = sim.resolve_world(_abs(world_arg) if _abs(world_arg).is_file() else world_arg,
                              ROOT / "configs" / "worlds")
    route_path = _abs(raw["route"]) if raw["route"] else None
    route = sim.load_route(route_path) if route_path else None
    merged = sim.with_route_settings(planner_raw, route_path,
                                     keep=sim.overridden_keys(HydraConfig.get().overrides.task))
    planner_raw.clear()
    planner_raw.update(merged, pan_early_exit=False)  # main records what ran
    if raw["planner_velocities"] is not None:
        raise ValueError("planner_velocities: with world= the planner's name says it "
                         "(planner=neupan_gtvel / mfneupan_gtvel for the simulator's velocities)")
    spec = worlds.load_world(world)
    goal = None if spec.robot_goal is None else np.asarray(spec.robot_goal, np.float64)
    full = sim.build_route(np.asarray(spec.robot_start, np.float64), goal, route)
    bp = mjx_world.batch_planner(name, planner_raw, raw["robot"])
    if bp.is_dwa:
        raise ValueError("planner=dwa has no NRMP weights to tune")
    route_len = _polyline_length(full.waypoints)
    args = (spec, bp, full.waypoints, full.curve_style, full.min_radius)
    steps = int(raw["world_steps"])
    rollout = mjx_world.make_world_rollout(*args, steps=steps)
    rollout_pw = mjx_world.make_world_rollout(*args, steps=steps, truncation=tune.truncation)
    base = bp.planner.params

    def episode(theta, key, fn=rollout):
        params = base._replace(weights=with_log_weights(base.weights, tune.names, theta))
        rec = fn(params, key)
        loss = mjx_env.loss_terms(rec.dist_to_goal, rec.clearance, rec.actions, rec.path_length,
                                  route_len, loss_cfg)[0]
        return loss, rec

    def keys(seeds):
        return jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds))

    devs = jax.local_devices()
    n_dev = max(n for n in range(1, len(devs) + 1) if tune.eval_batch % n == 0)
    mesh = Mesh(np.array(devs[:n_dev]), ("batch",)) if n_dev > 1 else None
    slots = min(tune.eval_batch, 32 * n_dev)
    slots -= slots % n_dev
    runner = mjx_world.make_batch_runner(*args, int(raw["eval_max_steps"]), 0.1, slots=slots, mesh=mesh,
                                         params_argument=True)
    eval_seeds = list(range(int(raw["eval_seed_start"]), int(raw["eval_seed_start"]) + tune.eval_batch))

    def held_out(theta, flat_losses):
        del flat_losses  # whole episodes, in the batch engine
        params = _host(base._replace(weights=with_log_weights(base.weights, tune.names, theta)))
        res = runner(keys(eval_seeds), params)
        eps = mjx_world.episode_dicts(res, eval_seeds, 0.1, route_len)
        per_scene = {k: [e[k] for e in eps] for k in ("seed", "success", "collision", "timeout", "steps",
                                                       "path_length_m", "min_clearance_m")}
        return _world_summary(eps, spec.dt), per_scene

    seed0 = TRAIN_SEED0 * (1 + tune.seed)
    return {
        "base": base, "episode": episode,
        "pathwise_episode": lambda th, k: episode(th, k, rollout_pw)[0],
        "draw": lambda k, it: keys(seed0 + it * tune.batch + np.arange(tune.batch)),
        "held_out": held_out,
        "settings": {"world": str(world), "route": str(route_path) if route_path else None,
                     "controller": name, "true_velocities": bp.true_velocities,
                     "world_steps": steps, "eval_max_steps": int(raw["eval_max_steps"]),
                     "eval_seeds": [eval_seeds[0], eval_seeds[-1]],
                     "train_seeds_from": seed0},
        "title": sim.world_tag(world),
    }


def _host(tree):
    """``tree`` as uncommitted, strongly typed arrays, so that jitted calls with new values (the
    weights after an update) reuse their first compilation (sharding and weak types are part of
    a call's signature)."""
    return jax.tree.map(lambda a: jnp.asarray(np.asarray(a)), tree)


def _preset(choice: str, controller: str, tuned: dict, gradient: str, where: str) -> str:
    """``tuned_weights.yaml``: a planner preset, ``choice`` with the weights found (copy it to
    ``configs/planner/<name>.yaml`` and run ``planner=<name>``, or pass the weights as
    ``planner.weights.<w>=`` overrides). ``controller`` tells the entry points which registered
    controller the preset configures (``sim.controller_name``)."""
    head = (f"# planner={choice} with the weights found by train/tune_weights.py ({gradient}, {where}).\n"
            "# A planner preset: copy to configs/planner/<name>.yaml and run planner=<name>.\n")
    doc = ({"defaults": [choice, "_self_"]} if choice else {}) | {"controller": controller, "weights": tuned}
    return head + yaml.safe_dump(doc, sort_keys=False)


def _abs(path) -> pathlib.Path:
    p = pathlib.Path(path).expanduser()
    return p if p.is_absolute() else pathlib.Path(get_original_cwd()) / p


def _checkpoint_key(raw: dict) -> str:
    """What a checkpoint must share with the run that resumes it (everything but the length of
    the run, where it writes, how it reports)."""
    keep = {k: v for k, v in raw.items() if k not in ("out_dir", "progress_bar", "plot", "wandb", "resume")}
    keep["tune"] = {k: v for k, v in keep["tune"].items() if k != "iterations"}
    return json.dumps(keep, sort_keys=True, default=str)


@hydra.main(version_base=None, config_path="../configs", config_name="tune_weights")
@cli.user_errors
def main(cfg: DictConfig) -> dict:
    cli.setup()
    raw = OmegaConf.to_container(cfg, resolve=True)
    choice = HydraConfig.get().runtime.choices.get("planner") or ""
    tune = from_dict(TuneConfig, dict(raw["tune"], names=tuple(raw["tune"]["names"])))
    loss_cfg = from_dict(mjx_env.LossConfig, raw["loss"])
    on_world = raw["world"] is not None
    for key, kw in (("world_steps", dict(integer=True, minimum=1)), ("eval_max_steps", dict(integer=True, minimum=1)),
                    ("eval_seed_start", dict(integer=True, minimum=0))):
        cli.number(raw, key, **kw)
    if on_world and raw["eval_seed_start"] + tune.eval_batch > TRAIN_SEED0:
        raise ValueError(f"eval_seed_start + tune.eval_batch must stay below {TRAIN_SEED0:,} "
                         "(the training seeds start there)")
    out_dir = pathlib.Path(raw["out_dir"])
    if not out_dir.is_absolute():
        out_dir = pathlib.Path(get_original_cwd()) / out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    resume = None
    if raw["resume"]:
        ck = _abs(raw["resume"])
        if not ck.is_file():
            raise FileNotFoundError(f"resume={raw['resume']}: no such checkpoint")
        resume = pickle.loads(ck.read_bytes())
        if resume["key"] != _checkpoint_key(raw):
            raise ValueError(f"resume={raw['resume']}: the checkpoint was written with other settings "
                             "(only tune.iterations, out_dir, progress_bar, plot and wandb may differ)")

    run = None
    if raw["wandb"]["mode"] in ("online", "offline"):
        import wandb

        run = wandb.init(project=raw["wandb"]["project"], name=raw["wandb"]["name"],
                         mode=raw["wandb"]["mode"], config=raw, dir=str(out_dir))
    elif raw["wandb"]["mode"] != "disabled":
        raise ValueError(f"wandb.mode must be disabled, offline or online, got {raw['wandb']['mode']!r}")

    planner_raw = dict(raw["planner"])
    planner_raw["pan_early_exit"] = False  # the rollouts are vmapped; a fixed loop costs the same
    controller = sim.controller_name(None, planner_raw, choice)  # a tuned preset names its base
    planner_raw.pop("controller", None)
    multi = "perception" in planner_raw or "multiframe" in planner_raw
    if on_world:
        setup = _world_setup(raw, planner_raw, controller, loss_cfg, tune)
    else:
        planner_raw.pop("from_route", None)  # a route's settings: with world= and route= only
        setup = _scene_setup(raw, planner_raw, controller, multi, loss_cfg, tune)
    base, names, episode = setup["base"], tune.names, setup["episode"]

    # One compiled rollout program per run: ``chunk`` rollouts, each with its own weights and
    # scene. An estimate's (2n + 1) B rollouts (pathwise: B) run through it in calls of ``chunk``
    # (the last one padded), which bounds the memory.
    B = tune.batch
    total = B if tune.gradient == "pathwise" else (2 * tune.pairs + 1) * B
    chunk = min(tune.chunk, total)
    devices = _devices(raw.get("devices"), chunk, B)
    sharding = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))
    shard = lambda tree: jax.device_put(tree, sharding)  # noqa: E731  the leading (batch) axis
    tile = lambda tree, k: jax.tree.map(lambda a: jnp.concatenate([a] * k, 0), tree)  # noqa: E731

    def chunked(fn, *trees):
        """``fn`` over the leading axis of ``trees`` in calls of ``chunk`` rows, concatenated."""
        R = jax.tree.leaves(trees)[0].shape[0]
        parts = []
        for i in range(0, R, chunk):
            idx = np.minimum(np.arange(i, i + chunk), R - 1)  # pad with the last row
            parts.append(fn(*(shard(jax.tree.map(lambda a: a[idx], t)) for t in trees)))  # noqa: B023
        return jax.tree.map(lambda *a: jnp.concatenate(a, 0)[:R], *parts)

    _flat_losses = jax.jit(jax.vmap(episode))

    def flat_losses(thetas, scenes):  # (R, P), R scenes -> (R,) losses, R records
        return chunked(_flat_losses, thetas, scenes)

    def set_losses(thetas, scenes):  # (M, B, P) -> (M, B): set m's row b on scene b
        M = thetas.shape[0]
        losses, _ = flat_losses(thetas.reshape(M * B, -1), tile(scenes, M))
        return losses.reshape(M, B)

    def smoothed(theta, scenes, key):
        return smoothed_gradient(lambda th: set_losses(th, scenes), theta, key, tune.sigma, tune.pairs,
                                 scenes=B)

    _pathwise = jax.jit(jax.vmap(jax.value_and_grad(lambda th, sc: setup["pathwise_episode"](th, sc))))

    def pathwise(theta, scenes, key):
        del key
        thetas = jnp.broadcast_to(_host(theta), (B,) + theta.shape)
        losses, grads = chunked(_pathwise, thetas, scenes)
        (loss, loss_se), (grad, grad_se) = per_scene_mean(losses), per_scene_mean(grads)
        return TuneStep(loss=loss, grad=grad, perturbed_losses=loss[None], grad_se=grad_se, loss_se=loss_se)

    key = jax.random.PRNGKey(tune.seed)
    theta0 = log_weights(base.weights, names)
    if tune.gradient == "cmaes":
        strategy, es_params = cmaes(theta0, tune.sigma, 2 * tune.pairs)
        opt_state = strategy.init(jax.random.fold_in(key, 2_000_000), theta0, es_params)
    else:
        opt = optax.chain(optax.clip_by_global_norm(tune.max_grad_norm), optax.adam(tune.learning_rate))
        opt_state = opt.init(theta0)

    def generation(state, scenes, k_eps):
        """One CMA-ES generation: the search mean and its 2n candidates on the same scenes."""
        pop, state = strategy.ask(k_eps, state, es_params)
        mean = strategy.get_mean(state)
        thetas = jnp.concatenate([mean[None], pop], 0)
        losses = set_losses(jnp.broadcast_to(thetas[:, None], (len(thetas), B, thetas.shape[1])), scenes)
        fitness = jnp.mean(losses[1:], 1)
        state, _ = strategy.tell(k_eps, pop, fitness, state, es_params)
        loss, loss_se = per_scene_mean(losses[0])
        nan = jnp.full_like(mean, jnp.nan)
        return TuneStep(loss=loss, grad=nan, perturbed_losses=fitness, grad_se=nan, loss_se=loss_se), state

    history: list[dict] = []
    t0 = time.perf_counter()
    start_it = 0
    theta = theta0
    if resume is not None:
        theta, opt_state, history = jnp.asarray(resume["theta"]), resume["state"], resume["history"]
        before, before_scenes = resume["before"]
        start_it = resume["iteration"]
        log.info("resuming %s at iteration %d", raw["resume"], start_it)
    else:
        log.info("compiling the held-out episodes")
        before, before_scenes = setup["held_out"](theta0, flat_losses)
    bar = tqdm(range(start_it, tune.iterations), desc="tuning (compiling...)", unit="it",
               disable=not raw["progress_bar"], initial=start_it, total=tune.iterations)
    for it in bar:
        t_it = time.perf_counter()
        k_scene, k_eps = jax.random.split(jax.random.fold_in(key, it))
        scenes = setup["draw"](k_scene, it)
        theta_before = theta
        if tune.gradient == "cmaes":
            est, opt_state = generation(opt_state, scenes, k_eps)
            theta = strategy.get_mean(opt_state)
        else:
            est = (pathwise if tune.gradient == "pathwise" else smoothed)(theta, scenes, k_eps)
            if not bool(jnp.all(jnp.isfinite(est.grad))):
                raise FloatingPointError(f"iteration {it}: non-finite gradient estimate {est.grad}")
            updates, opt_state = opt.update(est.grad, opt_state, theta)
            theta = optax.apply_updates(theta, updates)
        row = {"iteration": it, "loss": float(est.loss), "loss_se": float(est.loss_se),
               "loss_min": float(jnp.min(est.perturbed_losses)),
               "loss_max": float(jnp.max(est.perturbed_losses))}
        row |= {n: float(jnp.exp(theta_before[i])) for i, n in enumerate(names)}  # before the update
        row |= {f"grad_log_{n}": float(est.grad[i]) for i, n in enumerate(names)}
        row |= {f"grad_se_log_{n}": float(est.grad_se[i]) for i, n in enumerate(names)}
        if tune.gradient == "cmaes":
            row["cma_step"] = float(opt_state.std)
        row["seconds"] = time.perf_counter() - t_it
        history.append(row)
        if it == start_it:
            bar.set_description("tuning")
        bar.set_postfix(loss=f"{row['loss']:.4f}", **{n: f"{float(jnp.exp(theta[i])):.3g}"
                                                     for i, n in enumerate(names)})
        if run is not None:
            run.log({f"tune/{k}": v for k, v in row.items() if k != "iteration"}, step=it)
        ck = {"key": _checkpoint_key(raw), "iteration": it + 1, "theta": np.asarray(theta),
              "state": jax.device_get(opt_state), "history": history, "before": (before, before_scenes)}
        tmp = out_dir / "checkpoint.pkl.tmp"
        tmp.write_bytes(pickle.dumps(ck))
        tmp.replace(out_dir / "checkpoint.pkl")
    bar.close()
    log.info("scoring the held-out scenes with the weights found")
    after, after_scenes = setup["held_out"](theta, flat_losses)
    seconds = time.perf_counter() - t0
    gained = int(np.sum(np.array(after_scenes["success"]) & ~np.array(before_scenes["success"])))
    lost = int(np.sum(np.array(before_scenes["success"]) & ~np.array(after_scenes["success"])))
    paired = {"gained": gained, "lost": lost, "mcnemar_p": mcnemar_exact(gained, lost)}

    tuned = {n: float(jnp.exp(theta[i])) for i, n in enumerate(names)}
    initial = {n: float(jnp.exp(theta0[i])) for i, n in enumerate(names)}
    result = {
        "settings": {"planner": planner_raw, **setup["settings"], "loss": to_dict(loss_cfg),
                     "tune": to_dict(tune), "multiframe_perception": multi, "devices": len(devices)},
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
    (out_dir / "tuned_weights.yaml").write_text(_preset(choice, controller, tuned, tune.gradient, setup["title"]))
    if raw["plot"]:
        from mfneupan_jax.plots import tuning_figure  # noqa: PLC0415

        tuning_figure(history, names, title=f"Tuning {', '.join(names)} ({setup['title']}, {tune.gradient})",
                      final=tuned).savefig(out_dir / "tune_weights.png", dpi=110)
    if run is not None:
        run.log({f"held_out/before_{k}": v for k, v in before.items() if v is not None}
                | {f"held_out/after_{k}": v for k, v in after.items() if v is not None}
                | {"held_out/mcnemar_p": paired["mcnemar_p"]})
        run.finish()

    print(_table(before, after))
    print(f"successes gained / lost on the same scenes: {gained} / {lost} "
          f"(exact McNemar p = {paired['mcnemar_p']:.3g})")
    print("weights: " + ", ".join(f"{n} {initial[n]:.4g} -> {tuned[n]:.4g}" for n in names))
    print(f"results: {out_dir / 'tune_weights.json'} (+ .csv, .png, tuned_weights.yaml), {seconds:.0f} s")
    return result


if __name__ == "__main__":
    main()
