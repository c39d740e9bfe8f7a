"""The closed-loop episode in IR-SIM: run a controller from a scene's start along a route.

Episode (:func:`run_episode`): seed numpy/random and IR-SIM's generator, build the scene headless,
then for t = 0 .. max_steps-1: observe -> ``controller.act`` (timed) -> ``env.step(action)``.
An episode succeeds when the robot centre comes within ``arrive_threshold`` of the route end and
IR-SIM never raised the robot's collision flag. A collision fails the episode; it ends there when
the world's collision mode stops the robot (``stop``, ``unobstructed_obstacles``).
:func:`run_episodes` runs one per seed (``workers > 1``: in that many processes, with the same
episodes seed for seed); :mod:`mfneupan_jax.sim.metrics` summarizes them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import math
import os
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from mfneupan_jax.sim.controllers import Controller, Observation
from mfneupan_jax.sim.irsim_env import (
    Route,
    _clearance,
    _obstacle_outlines,
    _observe,
    _point_owner,
    _robot_pose,
    build_route,
    make_env,
)
from mfneupan_jax.sim.metrics import _ms_stats, _polyline_length, summarize

__all__ = ["EpisodeSettings", "ControllerSpec", "run_episode", "run_episodes"]


@dataclasses.dataclass(frozen=True)
class EpisodeSettings:
    """Closed-loop settings shared by all episodes of a run.

    ``repair_phantom_returns`` re-casts lidar returns that lie on no obstacle (an IR-SIM 2.12.0
    ray-casting bug with repeated polygon vertices, see ``_observe``); the number of repaired
    beams is reported per episode as ``phantom_returns``.
    """

    max_steps: int = 1000
    arrive_threshold: float = 0.1
    save_gif: bool = False
    gif_dir: str | None = None
    record_trajectory: bool = False
    log_level: str = "ERROR"
    repair_phantom_returns: bool = True
    trace_radius: float = 0.0  # m; > 0: a per-step ``trace`` in each episode (see ``_trace_row``)


class _TrackingScore:
    """Velocity-estimate errors and identity switches of one perception, accumulated per step."""

    def __init__(self):
        self.vel_sq, self.vel_sq_moving, self.vel_n, self.vel_n_moving = 0.0, 0.0, 0, 0
        self.ids = _IdSwitchCounter()
        self.have_ids = False

    def update(self, est, tids, true_vel, owners_fn, moving) -> None:
        """``est``/``tids``: per-input estimates (or None); ``owners_fn()``: true object of each point."""
        if est is not None:
            est = np.asarray(est, dtype=np.float64).reshape(-1, 2)
            if est.shape == true_vel.shape:
                err = np.sum((est - true_vel) ** 2, axis=1)
                mv = np.linalg.norm(true_vel, axis=1) > 0.05
                self.vel_sq += float(err.sum())
                self.vel_n += len(err)
                self.vel_sq_moving += float(err[mv].sum())
                self.vel_n_moving += int(mv.sum())
        if tids is not None:
            tids = np.asarray(tids).reshape(-1).astype(int)
            if tids.shape[0] == len(true_vel):
                self.have_ids = True
                self.ids.update(owners_fn(), tids, moving)

    def metrics(self) -> dict[str, Any]:
        return {
            "velocity_rmse_mps": math.sqrt(self.vel_sq / self.vel_n) if self.vel_n else None,
            "velocity_rmse_moving_mps": (math.sqrt(self.vel_sq_moving / self.vel_n_moving)
                                         if self.vel_n_moving else None),
            "id_switches": self.ids.switches if self.have_ids else None,
        }


class _IdSwitchCounter:
    """Counts identity switches: a true moving object whose majority track id changes."""

    def __init__(self):
        self.last: dict[int, int] = {}
        self.switches = 0

    def update(self, owners: np.ndarray, track_ids: np.ndarray, moving: np.ndarray) -> None:
        for k in np.unique(owners[owners >= 0]):
            if not moving[k]:
                continue
            ids = track_ids[(owners == k) & (track_ids >= 0)]
            if ids.size == 0:
                continue
            vals, counts = np.unique(ids, return_counts=True)
            tid = int(vals[np.argmax(counts)])
            if k in self.last and self.last[k] != tid:
                self.switches += 1
            self.last[k] = tid


def run_episode(
    world_path: str | os.PathLike,
    controller: Controller,
    seed: int,
    route: Route | None = None,
    settings: EpisodeSettings = EpisodeSettings(),
    on_step: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Runs one closed-loop episode and returns its metrics (a JSON-ready dict)."""
    env = make_env(
        world_path,
        seed,
        render=settings.save_gif,
        gif_dir=settings.gif_dir,
        log_level=settings.log_level,
    )
    try:
        return _run_loop(env, controller, seed, route, settings, on_step)
    finally:
        kw = {}
        if settings.save_gif:
            kw = {"ani_name": f"{Path(world_path).stem}_seed{seed}"}
        with contextlib.redirect_stdout(io.StringIO()):
            env.end(0, **kw)


# Controller diagnostics a trace row copies when the controller reports them (ControlResult.extra).
_TRACE_KEYS = ("stall", "stall_break", "escape", "danger", "stopped", "min_distance")


def _trace_row(env, t: int, pose, action, extra: Mapping[str, Any], radius: float) -> dict[str, Any]:
    """One step of an episode's trace: the pose and the command, the controller's policy flags
    (``_TRACE_KEYS`` it reports) and every obstacle whose centre lies within ``radius`` of the
    robot, from the simulator's true state: static or not, centre, world-frame velocity (the last
    step's), distance and the bearing off the robot's heading (degrees, counter-clockwise; beyond
    +-90 is behind it)."""
    row: dict[str, Any] = {"t": int(t), "pose": np.round(pose, 4).tolist(),
                           "action": np.round(action, 4).tolist()}
    for k in _TRACE_KEYS:
        if k in extra:
            v = extra[k]
            if isinstance(v, (bool, np.bool_)):
                row[k] = bool(v)
            elif isinstance(v, (int, np.integer)):
                row[k] = int(v)
            else:
                row[k] = round(float(v), 4)
    near = []
    for o in env.obstacle_list:
        c = np.asarray(o.state, dtype=np.float64).reshape(-1)[:2]
        d = c - pose[:2]
        dist = float(np.hypot(*d))
        if dist > radius:
            continue
        vel = np.asarray(o.velocity_xy, dtype=np.float64).reshape(2)  # world [vx, vy], as _observe
        bearing = math.degrees((math.atan2(d[1], d[0]) - pose[2] + math.pi) % (2 * math.pi) - math.pi)
        near.append({"static": bool(o.static), "center": np.round(c, 3).tolist(),
                     "velocity": np.round(vel, 3).tolist(), "distance_m": round(dist, 3),
                     "bearing_deg": round(bearing, 1)})
    row["obstacles"] = sorted(near, key=lambda o: o["distance_m"])
    return row


def _run_loop(env, controller, seed, route, settings, on_step) -> dict[str, Any]:
    dt = float(env.step_time)
    start = _robot_pose(env)
    goal = None if env.robot.goal is None else np.asarray(env.robot.goal, dtype=np.float64)
    full_route = build_route(start, goal, route)
    end_xy = full_route.end[:2]
    controller.reset(start, full_route.waypoints, full_route.curve_style, full_route.min_radius)
    use_gt = bool(getattr(controller, "uses_true_velocities", False))
    moving = np.array([not o.static for o in env.obstacle_list], dtype=bool)

    step_ms: list[float] = []
    path_length = 0.0
    min_clear = _clearance(env)
    collision = bool(env.robot.collision)
    success = False
    steps = 0
    stopped_steps = 0
    break_steps = 0
    reroute_steps = 0
    phantom_returns = 0
    ctrl_arrived = False
    score = _TrackingScore()
    shadow_scores: dict[str, _TrackingScore] = {}
    trajectory = [start.tolist()] if settings.record_trajectory else None
    if settings.trace_radius < 0:
        raise ValueError(f"trace_radius must be >= 0 (0: off), got {settings.trace_radius}")
    trace = [] if settings.trace_radius > 0 else None
    start_outlines = _obstacle_outlines(env) if settings.record_trajectory else None
    pose = start
    collision_step = None

    for t in range(settings.max_steps):
        if collision and env.robot.stop_flag:
            break  # the world's collision mode froze the robot
        if np.linalg.norm(pose[:2] - end_xy) < settings.arrive_threshold:
            break
        _, pts, vel, n_rep = _observe(env, settings.repair_phantom_returns)
        phantom_returns += n_rep
        obs = Observation(pose, pts, vel if use_gt else None, t, dt)
        t0 = time.perf_counter()
        res = controller.act(obs)
        step_ms.append((time.perf_counter() - t0) * 1e3)
        action = np.asarray(res.action, dtype=np.float64).reshape(-1)
        if action.shape != (2,) or not np.isfinite(action).all():
            raise ValueError(f"controller returned an invalid action {res.action!r} at step {t}")
        ctrl_arrived = bool(res.arrived)
        extra = res.extra or {}
        stopped_steps += int(bool(extra.get("stopped", False)))
        break_steps += int(bool(extra.get("stall_break", False)))
        reroute_steps += int(bool(extra.get("reroute", False)))
        owners = functools.cache(lambda: _point_owner(env, pts))
        score.update(extra.get("point_velocities"), extra.get("point_track_ids"), vel, owners, moving)
        shadow_fn = getattr(controller, "shadow_estimates", None)
        for name, (s_vel, s_ids) in (shadow_fn(obs) if shadow_fn is not None else {}).items():
            shadow_scores.setdefault(name, _TrackingScore()).update(s_vel, s_ids, vel, owners, moving)
        if trace is not None:
            trace.append(_trace_row(env, t, pose, action, extra, settings.trace_radius))
        if settings.save_gif:
            opt = extra.get("opt_states")
            if opt is not None:
                env.draw_trajectory(np.asarray(opt)[:, :3].T, "r-", refresh=True)
            env.render(0.0)

        env.step(action.reshape(2, 1))
        steps = t + 1
        new_pose = _robot_pose(env)
        path_length += float(np.linalg.norm(new_pose[:2] - pose[:2]))
        pose = new_pose
        if trajectory is not None:
            trajectory.append(pose.tolist())
        min_clear = min(min_clear, _clearance(env))
        if env.robot.collision and not collision:
            collision = True
            collision_step = steps
        if on_step is not None:
            on_step(steps)

    final_dist = float(np.linalg.norm(pose[:2] - end_xy))
    success = (final_dist < settings.arrive_threshold) and not collision
    med, p95 = _ms_stats(step_ms)
    # the first call of an episode may include jit compilation: report it apart as well
    med_w, p95_w = _ms_stats(step_ms[1:])
    ep = {
        "seed": int(seed),
        "success": bool(success),
        "collision": bool(collision),
        "timeout": bool(not success and not collision),
        "steps": int(steps),
        "collision_step": collision_step,
        "path_length_m": round(path_length, 4),
        "min_clearance_m": round(float(min_clear), 4) if math.isfinite(min_clear) else None,
        "final_distance_m": round(final_dist, 4),
        "controller_arrived": ctrl_arrived,
        "stopped_steps": int(stopped_steps),
        "stall_break_steps": int(break_steps),
        "reroute_steps": int(reroute_steps),
        "phantom_returns": int(phantom_returns),
        "step_ms_median": med,
        "step_ms_p95": p95,
        "step_ms_first": step_ms[0] if step_ms else None,
        "step_ms_median_after_first": med_w,
        "step_ms_p95_after_first": p95_w,
        "route_length_m": round(_polyline_length(full_route.waypoints), 3),
        **score.metrics(),
    }
    if shadow_scores:
        ep["shadow_perception"] = {k: v.metrics() for k, v in shadow_scores.items()}
    if trajectory is not None:
        ep["trajectory"] = trajectory
        ep["route"] = np.round(full_route.waypoints[:, :2], 3).tolist()
        ep["obstacles"] = start_outlines
    if trace is not None:
        ep["trace"] = trace
    ep["_step_ms"] = step_ms  # pooled by summarize(); dropped from the JSON by run_episodes()
    return ep


@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    """A controller by registry name and plain configs (picklable: what a worker process builds
    its own controller from). ``shadow_perception``: name -> perception overrides, added with
    ``add_shadow_perception`` (multi-frame controllers only)."""

    name: str
    planner_cfg: Mapping[str, Any]
    robot_cfg: Mapping[str, Any] | None = None
    shadow_perception: Mapping[str, Any] | None = None

    def build(self) -> Controller:
        from mfneupan_jax.sim.controllers import make_controller  # noqa: PLC0415

        ctrl = make_controller(self.name, self.planner_cfg, self.robot_cfg)
        shadows = dict(self.shadow_perception or {})
        if shadows and not hasattr(ctrl, "add_shadow_perception"):
            raise ValueError(f"shadow_perception needs a multi-frame planner (planner=mfneupan...), "
                             f"not {self.name!r}")
        for name, overrides in shadows.items():
            ctrl.add_shadow_perception(name, overrides)
        return ctrl


_WORKER: dict[str, Any] = {}


def _worker_init(world_path, spec: ControllerSpec, route, settings) -> None:
    _WORKER.update(world=world_path, ctrl=spec.build(), route=route, settings=settings)


def _worker_episode(seed: int) -> dict[str, Any]:
    w = _WORKER
    return run_episode(w["world"], w["ctrl"], int(seed), w["route"], w["settings"], None)


def run_episodes(
    world_path: str | os.PathLike,
    controller_factory: Callable[[], Controller] | ControllerSpec,
    seeds: Sequence[int],
    route: Route | None = None,
    settings: EpisodeSettings = EpisodeSettings(),
    on_episode: Callable[[dict], None] | None = None,
    on_step: Callable[[int], None] | None = None,
    workers: int = 1,
) -> dict[str, Any]:
    """Runs one episode per seed (one controller, reset per episode) -> {episodes, summary}.

    ``controller_factory()`` (or ``ControllerSpec.build()``) is called once; the controller is
    reset at the start of each episode, so jit caches carry over between episodes. With
    ``workers > 1`` (needs a :class:`ControllerSpec`) the seeds run in that many spawned
    processes, each with its own controller; the episodes are the sequential run's, seed for
    seed, in the order of ``seeds`` (``on_episode`` is called as they finish, ``on_step`` not).
    """
    workers = int(workers)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if workers > 1 and len(seeds) > 1:
        if not isinstance(controller_factory, ControllerSpec):
            raise ValueError("run_episodes(workers > 1) needs a ControllerSpec (a picklable "
                             "controller description), not a factory function")
        import multiprocessing  # noqa: PLC0415

        ctx = multiprocessing.get_context("spawn")  # XLA is not fork-safe
        done = {}
        with ctx.Pool(min(workers, len(seeds)), initializer=_worker_init,
                      initargs=(str(world_path), controller_factory, route, settings)) as pool:
            for ep in pool.imap_unordered(_worker_episode, [int(s) for s in seeds]):
                done[ep["seed"]] = ep
                if on_episode is not None:
                    on_episode(ep)
        episodes = [done[int(s)] for s in seeds]
    else:
        build = (controller_factory.build if isinstance(controller_factory, ControllerSpec)
                 else controller_factory)
        controller = build()
        episodes = []
        for seed in seeds:
            ep = run_episode(world_path, controller, int(seed), route, settings, on_step)
            episodes.append(ep)
            if on_episode is not None:
                on_episode(ep)
    summary = summarize(episodes)
    for ep in episodes:
        ep.pop("_step_ms", None)
    return {"episodes": episodes, "summary": summary}
