"""Latency and throughput benchmark of the planner (not a test): writes JSON and prints a table.

    python eval/bench_latency.py out=results/bench.json
    python eval/bench_latency.py train_dune=false time_perception=false   # planner numbers only

Measured after warm-up with XLA and BLAS on one CPU thread (set below before jax is imported;
an explicit environment setting wins):
  planner_step_ms    one ``Planner.step`` call (numpy in, action out) with ``num_points`` obstacle points
  pure_step_ms       the jitted pure ``planner.step`` alone (no Python padding/validation)
  dune_forward_ms    median ms of DUNE on the batch of one PAN iteration: (T+1, C, 2) with C =
                     dune_max_num, or dune_candidate_factor * nrmp_max_num candidates when that is set
                     (``dune_forward_points``; ``dune_forward_ms_stats``: median, p95)
  nrmp_solve_ms      median ms of one NRMP solve at the planner's sizes, warm-started like the
                     planner (``nrmp_solve_ms_stats``, ``nrmp_iterations``); ``nrmp_solve_cold_ms``
                     the same problem from a cold start
  compile_s          jit lowering + compilation of the planner step
  throughput         vmapped steps per second at each batch size, from the batch's states after
                     ``warm_steps`` closed-loop steps (warm-started solves; ``cold_steps_per_s``:
                     from fresh states), with the NRMP iterations the batch ran
  mjx_rollout        batched MJX closed-loop rollouts (lidar + planner step + ``mjx.step``, the
                     tuner's inner loop) at each of ``mjx_batches``, for each of ``mjx_planners``
                     (``neupan``; ``mfneupan``: perception in the loop): scene-steps per second,
                     ``compile_s`` (tracing + compilation of the batched rollout: the first call
                     less one timed rollout), ``first_call_s``
                     and ``recompiled_for_new_seeds_or_weights`` (false: the weights are an
                     argument, so other seeds and weights run the same program)
  qpax               qpax's interior-point solve of the same NRMP QP beside nrmp.solve, ms per
                     element at each of ``qpax_batches`` (skipped without qpax installed)
  dune_train         training time and validation accuracy of DUNE with configs/train/dune.yaml
  perception_ms / perception_3d_ms   per-frame perception + prediction (100-beam scan / 3-D cloud)
  settings           the run's sizes and configs, XLA/BLAS flags, and the host: ``cpu`` (model and
                     SIMD set), ``versions`` (packages), ``cpu_affinity`` (the cores it may use)
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import json  # noqa: E402
import logging  # noqa: E402
import pathlib  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import hydra  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from hydra.utils import get_original_cwd  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402
from tqdm import tqdm  # noqa: E402

from mfneupan_jax import cli  # noqa: E402
from mfneupan_jax import nrmp as nrmp_lib  # noqa: E402
from mfneupan_jax import planner as planner_lib  # noqa: E402
from mfneupan_jax.config import from_dict  # noqa: E402
from mfneupan_jax.dune import DuneConfig, DuneTrainConfig, dune_mu, evaluate_dune, train_dune  # noqa: E402
from mfneupan_jax.robot import make_robot, rollout, rotation  # noqa: E402
from mfneupan_jax.sim.irsim_env import cpu_name, versions  # noqa: E402  (IR-SIM itself is not imported)

log = logging.getLogger(__name__)


def _stats(samples_s) -> dict:
    a = np.asarray(samples_s) * 1e3
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "n": int(a.size)}


def _time(fn, repeats: int, warmup: int) -> dict:
    for _ in range(warmup):
        jax.block_until_ready(fn())
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t0)
    return _stats(out)


def scene(num_points: int, seed: int = 0):
    """A straight 30 m route along +x and ``num_points`` obstacle points in clusters beside it.

    Five clusters alternate left and right of the route (centres 2.2-2.6 m off it), close enough
    that the obstacle rows are active while the robot drives past them.
    """
    rng = np.random.default_rng(seed)
    waypoints = np.array([[0.0, 0.0, 0.0], [30.0, 0.0, 0.0]])
    k = 5
    side = np.where(np.arange(k) % 2 == 0, 1.0, -1.0)
    centres = np.stack([5.0 + 4.0 * np.arange(k), side * rng.uniform(2.2, 2.6, k)], axis=1)
    pts = centres[np.arange(num_points) % k] + rng.normal(0, 0.3, (num_points, 2))
    return waypoints, pts


def bench_planner(planner: planner_lib.Planner, num_points: int, repeats: int, warmup: int) -> dict:
    cfg = planner.cfg
    dt = cfg.step_time
    waypoints, pts = scene(num_points)
    pose = np.array([0.0, 0.0, 0.0])
    planner.set_path(waypoints, "line", pose=pose)

    # Compile time of the pure step at the class's padded input size.
    m = cfg.max_input_points
    P = np.zeros((m, 2), np.float32)
    M = np.zeros((m,), bool)
    P[:num_points], M[:num_points] = pts, True
    V = np.zeros((m, 2), np.float32)
    W = np.ones((m,), np.float32)
    S = np.full((m,), -1, np.int32)
    args = (planner.params, cfg, planner.state, jnp.asarray(pose, jnp.float32), P, M, V, W, S)
    t0 = time.perf_counter()
    jax.jit(planner_lib.step, static_argnums=(1,)).lower(*args).compile()
    compile_s = time.perf_counter() - t0

    # Closed loop on the unicycle so every call is a real, warm-started control step.
    sim = {"pose": pose.copy()}

    def class_step():
        out = planner.step(sim["pose"], pts)
        v, w = np.asarray(out.action, np.float64)
        x, y, th = sim["pose"]
        sim["pose"] = np.array([x + dt * v * np.cos(th), y + dt * v * np.sin(th), th + dt * w])
        if bool(out.arrived) or sim["pose"][0] > 25.0:
            sim["pose"] = pose.copy()
            planner.reset(pose)
        return v

    step_ms = _time(class_step, repeats, warmup)
    pure = lambda: planner_lib.step_jit(*args).action  # noqa: E731
    pure_ms = _time(pure, repeats, warmup)

    # DUNE forward on the batch PAN evaluates per iteration: the candidates of every step.
    T, nd = cfg.receding, cfg.dune_max_num
    nc = nd if cfg.dune_candidate_factor == 0 else min(nd, cfg.dune_candidate_factor * cfg.nrmp_max_num)
    q = jnp.asarray(np.random.default_rng(1).uniform(-10, 10, (T + 1, nc, 2)), jnp.float32)
    dune_fn = jax.jit(dune_mu)
    dune_ms = _time(lambda: dune_fn(planner.params.dune, q), repeats, warmup)

    # One NRMP solve of the problem the planner builds for this scene, warm-started like the
    # planner (the previous step's solution shifted by one step), and cold.
    ncfg = cfg.nrmp_config
    problem, warm = nrmp_problem(planner, sim["pose"], pts)
    solve = jax.jit(nrmp_lib.solve, static_argnums=(0,))
    w = planner.params.weights
    nrmp_ms = _time(lambda: solve(ncfg, w, problem, warm).u, repeats, warmup)
    cold_ms = _time(lambda: solve(ncfg, w, problem).u, repeats, warmup)
    sol = solve(ncfg, w, problem, warm)
    cold = solve(ncfg, w, problem)
    return {
        "planner_step_ms": step_ms,
        "pure_step_ms": pure_ms,
        "dune_forward_ms": dune_ms["median"],
        "dune_forward_ms_stats": dune_ms,
        "dune_forward_points": int((T + 1) * nc),
        "nrmp_solve_ms": nrmp_ms["median"],
        "nrmp_solve_ms_stats": nrmp_ms,
        "nrmp_iterations": int(sol.stats.iterations),
        "nrmp_primal_residual": float(sol.stats.primal_residual),
        "nrmp_solve_cold_ms": cold_ms["median"],
        "nrmp_solve_cold_ms_stats": cold_ms,
        "nrmp_cold_iterations": int(cold.stats.iterations),
        "compile_s": compile_s,
    }


def nrmp_problem(planner: planner_lib.Planner, pose, pts):
    """The first PAN iteration's NRMP problem and warm start at ``pose`` (built like the planner).

    The nominal is the planner state's controls shifted by one step and rolled out from ``pose``;
    the ``K`` points of smallest DUNE distance per step constrain it.
    """
    cfg, dune = planner.cfg, planner.params.dune
    T, K, dt = cfg.receding, cfg.nrmp_max_num, cfg.step_time
    state = planner.state
    pose = jnp.asarray(pose, jnp.float32)
    ref = planner_lib._reference(cfg, state.path, pose, state.progress)
    u_bar = jnp.concatenate([state.u_bar[1:], state.u_bar[-1:]], axis=0)
    s_bar = rollout(pose, u_bar, dt)
    warm = planner_lib._shift_warm(cfg, state.warm)
    world = jnp.broadcast_to(jnp.asarray(pts, jnp.float32)[None], (T, len(pts), 2))
    R = rotation(s_bar[1:, 2])
    q = jnp.einsum("tji,tnj->tni", R, world - s_bar[1:, None, :2])
    mu = dune_mu(dune, q)
    dist = jnp.sum(mu * (q @ dune.G.T - dune.h[None, None, :]), axis=-1)
    _, sel = jax.lax.top_k(-dist, K)
    o = jnp.take_along_axis(world, sel[..., None], axis=1)
    m = jnp.take_along_axis(mu, sel[..., None], axis=1)
    lam = -jnp.einsum("tij,tkj->tki", R, m @ dune.G)
    problem = nrmp_lib.NRMPProblem(
        s0=pose, s_bar=s_bar, u_bar=u_bar, s_ref=ref.s_ref,
        v_ref=ref.v_ref, u_prev=state.last_action, points=o, lam=lam, mu_h=m @ dune.h,
        weights=jnp.ones((T, K), jnp.float32), mask=jnp.ones((T, K), bool),
    )
    return problem, warm


def bench_throughput(planner: planner_lib.Planner, num_points: int, batches, repeats: int,
                     warm_steps: int = 5) -> list:
    cfg = planner.cfg
    waypoints, pts = scene(num_points)
    planner.set_path(waypoints, "line", pose=np.zeros(3))
    m = cfg.max_input_points
    P = np.zeros((m, 2), np.float32)
    M = np.zeros((m,), bool)
    P[:num_points], M[:num_points] = pts, True
    batched = jax.jit(
        jax.vmap(planner_lib.step, in_axes=(None, None, 0, 0, None, None)), static_argnums=(1,)
    )
    rows = []
    for b in tqdm(batches, desc="throughput", leave=False):
        rng = np.random.default_rng(b)
        poses = np.zeros((b, 3), np.float32)
        poses[:, 1] = rng.uniform(-0.5, 0.5, b)
        poses[:, 2] = rng.uniform(-0.3, 0.3, b)
        poses = jnp.asarray(poses)
        states = jax.vmap(lambda p: planner_lib.init_state(cfg, planner.path, p))(poses)
        cold = lambda: batched(planner.params, cfg, states, poses, P, M).action  # noqa: E731
        t_cold = _time(cold, max(3, repeats), 2)
        # Warm: the states after a few closed-loop steps (warm-started solves, as in a rollout).
        for _ in range(warm_steps):
            out = batched(planner.params, cfg, states, poses, P, M)
            states, (v, w) = out.state, (out.action[:, 0], out.action[:, 1])
            poses = poses + cfg.step_time * jnp.stack(
                [v * jnp.cos(poses[:, 2]), v * jnp.sin(poses[:, 2]), w], -1)
        warm = lambda: batched(planner.params, cfg, states, poses, P, M)  # noqa: E731
        t = _time(lambda: warm().action, max(3, repeats), 2)
        its = np.asarray(warm().stats.nrmp.iterations)
        rows.append({"batch": int(b), "steps_per_s": float(b / (t["median"] * 1e-3)),
                     "batch_ms_median": t["median"], "warm_steps": int(warm_steps),
                     "nrmp_iterations_mean": float(its.mean()), "nrmp_iterations_max": int(its.max()),
                     "cold_steps_per_s": float(b / (t_cold["median"] * 1e-3))})
    return rows


def bench_mjx(planner: planner_lib.Planner, batches, steps: int, repeats: int,
              planners=("neupan",)) -> list:
    """Batched MJX closed-loop rollouts (lidar, planner step, ``mjx.step``): scene-steps per second.

    ``planners``: ``neupan`` (the single-frame planner on the lidar points) and/or ``mfneupan``
    (the same planner behind MfNeuPAN's perception, prediction and multi-frame set, with the
    default perception/prediction/multi-frame configs).
    """
    from mfneupan_jax.multiframe import MfNeuPAN  # noqa: PLC0415
    from mfneupan_jax.sim import mjx_env  # noqa: PLC0415

    unknown = sorted(set(planners) - {"neupan", "mfneupan"})
    if unknown:
        raise ValueError(f"mjx_planners: unknown {unknown}; choose from neupan, mfneupan")

    scene_cfg = mjx_env.MjxSceneConfig(steps=steps, dt=planner.cfg.step_time,
                                       robot_speed=planner.cfg.ref_speed)
    env = mjx_env.make_env(scene_cfg, planner.robot)
    path = planner_lib.make_path(planner.cfg, np.array([[0.0, 0, 0], [scene_cfg.route_length, 0, 0]]))
    rows = []
    for name in planners:
        spec = mjx_env.MultiFrameSpec.of(MfNeuPAN(planner)) if name == "mfneupan" else None
        # the weights are an argument, as in the tuner: new weights or seeds reuse the program
        run = jax.jit(jax.vmap(lambda p, s: mjx_env.rollout(  # noqa: B023
            p, planner.cfg, env, s, path, planner_velocities=spec is None,
            multiframe=spec).poses, in_axes=(None, 0)))  # the tuner's defaults
        for b in tqdm(batches, desc=f"MJX rollouts ({name}, compiling each batch size first)",
                      leave=False):
            scenes = mjx_env.random_scenes(jax.random.PRNGKey(b), scene_cfg, int(b), planner.robot)
            t0 = time.perf_counter()
            jax.block_until_ready(run(planner.params, scenes))
            first_call_s = time.perf_counter() - t0
            t = _time(lambda: run(planner.params, scenes), max(1, repeats), 0)  # noqa: B023
            compile_s = max(first_call_s - t["median"] * 1e-3, 0.0)  # the first call less one rollout
            size = run._cache_size()
            other = mjx_env.random_scenes(jax.random.PRNGKey(b + 1), scene_cfg, int(b), planner.robot)
            w = planner.params.weights
            heavier = planner.params._replace(weights=w._replace(rho_1=2.0 * w.rho_1))
            jax.block_until_ready(run(heavier, other))
            rows.append({"planner": name, "batch": int(b), "steps": steps,
                         "rollout_ms_median": t["median"],
                         "scene_steps_per_s": float(b * steps / (t["median"] * 1e-3)),
                         "compile_s": compile_s, "first_call_s": first_call_s,
                         "recompiled_for_new_seeds_or_weights": run._cache_size() != size})
    return rows


def bench_qpax(planner: planner_lib.Planner, num_points: int, batches, repeats: int) -> list:
    """``qpax`` (a batched, differentiable interior-point QP solver) beside ``nrmp.solve`` on the
    planner's NRMP problem (:func:`nrmp_problem`), in NRMP's standard form
    (:func:`mfneupan_jax.nrmp.standard_form`), at each batch size: ms per element and the largest
    control difference. ``[]`` without qpax installed (``pip install qpax``)."""
    try:
        import qpax  # noqa: PLC0415
    except ImportError:
        log.warning("qpax not installed: the qpax benchmark is skipped (pip install qpax)")
        return []
    cfg = planner.cfg
    ncfg, w, T = cfg.nrmp_config, planner.params.weights, cfg.receding
    waypoints, pts = scene(num_points)
    planner.set_path(waypoints, "line", pose=np.zeros(3))
    problem, warm = nrmp_problem(planner, np.zeros(3), pts)

    def q_solve(p):
        sq = nrmp_lib.standard_form(ncfg, w, p)
        x, *_ = qpax.solve_qp(sq.Q, sq.q, jnp.zeros((0, sq.Q.shape[0]), sq.Q.dtype),
                              jnp.zeros((0,), sq.Q.dtype), sq.G, sq.h)
        return x[: 2 * T].reshape(T, 2)

    n_solve = lambda p, wm: nrmp_lib.solve(ncfg, w, p, wm).u  # noqa: E731
    rows = []
    for b in tqdm(batches, desc="qpax vs nrmp", leave=False):
        bc = lambda x: jax.tree.map(lambda a: jnp.broadcast_to(a, (b,) + a.shape), x)  # noqa: B023, E731
        pb, wb = bc(problem), bc(warm)
        fq, fn = jax.jit(jax.vmap(q_solve)), jax.jit(jax.vmap(n_solve))
        tq = _time(lambda: fq(pb), max(3, repeats), 1)  # noqa: B023
        tn = _time(lambda: fn(pb, wb), max(3, repeats), 1)  # noqa: B023
        diff = float(jnp.max(jnp.abs(fq(pb) - fn(pb, wb))))
        rows.append({"batch": int(b), "qpax_ms_per_element": tq["median"] / b,
                     "nrmp_ms_per_element": tn["median"] / b, "max_control_difference": diff})
    return rows


def bench_dune_train(raw: dict) -> dict:
    net_cfg = from_dict(DuneConfig, raw["train"]["net"])
    fit_cfg = from_dict(DuneTrainConfig, raw["train"]["fit"])
    robot = make_robot(**raw["robot"])
    bar = tqdm(total=fit_cfg.steps, desc="DUNE training", unit="step", leave=False)
    t0 = time.perf_counter()
    params, info = train_dune(robot, net_cfg, fit_cfg, progress=lambda s, _: bar.update(s - bar.n))
    seconds = time.perf_counter() - t0
    bar.close()
    metrics = evaluate_dune(params, robot, num_points=fit_cfg.val_points, seed=fit_cfg.val_seed)
    keys = ("val_distance_mae_m", "val_distance_mae_within_3m_m", "val_distance_p95_m",
            "val_distance_max_m", "overestimate_fraction", "max_overestimate_m")
    out = {"seconds": seconds, "train_seconds_reported": info.get("train_seconds")}
    out.update({k: float(metrics[k]) for k in keys if k in metrics})
    return out


def bench_perception(raw: dict) -> dict:
    try:
        from mfneupan_jax.multiframe import bench_perception as run
    except ImportError as e:  # perception not available in this build
        log.warning("perception benchmark skipped: %s", e)
        return {}
    return run(repeats=raw["repeats"], warmup=raw["warmup"])


def _table(res: dict) -> str:
    rows = [("planner step (Planner.step)", res["planner_step_ms"]),
            ("planner step (pure, jitted)", res["pure_step_ms"]),
            ("DUNE forward", res["dune_forward_ms_stats"]),
            ("NRMP solve (warm, as in the planner)", res["nrmp_solve_ms_stats"]),
            ("NRMP solve (cold)", res["nrmp_solve_cold_ms_stats"])]
    for k in ("perception_ms", "perception_3d_ms"):
        if k in res:
            rows.append((k.replace("_ms", "").replace("_", " "), res[k]))
    lines = [f"{'what':36s} {'median ms':>10s} {'p95 ms':>10s}"]
    lines += [f"{n:36s} {r['median']:10.3f} {r['p95']:10.3f}" for n, r in rows]
    lines.append(f"{'jit compile (s)':36s} {res['compile_s']:10.2f}")
    for t in res["throughput"]:
        lines.append(f"{'throughput batch ' + str(t['batch']):36s} {t['steps_per_s']:10.0f} steps/s")
    for t in res.get("qpax") or []:
        lines.append(f"{'qpax / nrmp batch ' + str(t['batch']):36s} {t['qpax_ms_per_element']:10.3f} "
                     f"{t['nrmp_ms_per_element']:10.3f} ms per solve")
    for t in res.get("mjx_rollout") or []:
        lines.append(f"{'MJX ' + t['planner'] + ' batch ' + str(t['batch']):36s} "
                     f"{t['scene_steps_per_s']:10.0f} scene-steps/s (compile {t['compile_s']:.1f} s"
                     f"{', recompiled for new seeds/weights' if t['recompiled_for_new_seeds_or_weights'] else ''})")
    if res.get("dune_train"):
        d = res["dune_train"]
        lines.append(
            f"DUNE training {d['seconds']:.1f} s: MAE {d['val_distance_mae_m'] * 1e3:.2f} mm, "
            f"<=3 m {d['val_distance_mae_within_3m_m'] * 1e3:.2f} mm, p95 "
            f"{d['val_distance_p95_m'] * 1e3:.2f} mm, max {d['val_distance_max_m'] * 1e3:.1f} mm"
        )
    return "\n".join(lines)


@hydra.main(version_base=None, config_path="../configs", config_name="bench_latency")
@cli.user_errors
def main(cfg: DictConfig) -> dict:
    cli.setup(compilation_cache=False)  # compile times are measured here
    raw = OmegaConf.to_container(cfg, resolve=True)
    planner = planner_lib.Planner.from_dict(raw["planner"], raw["robot"], checkpoint=raw["checkpoint"])
    res = bench_planner(planner, raw["num_points"], raw["repeats"], raw["warmup"])
    # Per-frame latencies before the batched throughput: timed after the batch-512 runs, the
    # same single-frame perception program measured 1.34 ms median instead of 0.70-0.84 ms.
    if raw["time_perception"]:
        res.update(bench_perception(raw))
    res["throughput"] = bench_throughput(planner, raw["num_points"], raw["batches"], raw["batch_repeats"])
    res["mjx_rollout"] = bench_mjx(planner, raw["mjx_batches"], raw["mjx_steps"], raw["mjx_repeats"],
                                   tuple(raw["mjx_planners"]))
    res["qpax"] = bench_qpax(planner, raw["num_points"], raw["qpax_batches"], raw["batch_repeats"])
    res["dune_train"] = bench_dune_train(raw) if raw["train_dune"] else None
    res["settings"] = {
        "num_points": raw["num_points"], "repeats": raw["repeats"], "warmup": raw["warmup"],
        "planner": raw["planner"], "robot": raw["robot"],
        "xla_flags": os.environ.get("XLA_FLAGS"), "openblas_num_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        "jax": jax.__version__, "backend": jax.default_backend(), "machine": platform.machine(),
        "processor": platform.processor(), "cpu_count": os.cpu_count(),
        # the host decides the numbers (docs/latency.md): model, packages, and the cores the
        # process may run on (one where it was pinned, e.g. with taskset -c 0)
        "cpu": cpu_name(), "versions": versions(),
        "cpu_affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
    }
    out = raw["out"] or str(pathlib.Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir) / "bench_latency.json")
    out = pathlib.Path(out)
    if not out.is_absolute():
        out = pathlib.Path(get_original_cwd()) / out
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    print(_table(res))
    print(f"wrote {out}")
    return res


if __name__ == "__main__":
    main()
