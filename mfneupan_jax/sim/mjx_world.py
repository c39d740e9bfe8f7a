"""Batched closed-loop episodes of an IR-SIM world YAML in MJX (the batch engine).

:func:`make_batch_runner` builds, from a :class:`mfneupan_jax.sim.worlds.WorldSpec`, a planner
and a route, one jitted function ``keys (N, 2) -> EpisodeBatch`` that runs the ``N`` episodes
through ``slots`` slots side by side (``vmap``) in one ``lax.while_loop``: a slot whose episode
has ended takes the next key, until the queue is empty (``mesh``: each local device runs its share
of the keys on its own, ``shard_map``). A step of a slot does what
:func:`mfneupan_jax.sim.episodes.run_episode` does in IR-SIM, in the same order:

1. end the episode when the robot collided in a world whose collision mode stops it, or when its
   centre is within ``arrive_threshold`` of the route end;
2. cast the lidar exactly against the obstacle shapes (:func:`worlds.lidar_scan`);
3. run the planner on the returns (single frame: :func:`mfneupan_jax.planner.step` on the world
   points, with each point's true velocity for ``*_gtvel``; DWA: :func:`mfneupan_jax.dwa.step`; MfNeuPAN:
   :func:`mfneupan_jax.multiframe.mf_planner_step` on the sensor-frame cloud with perception's
   state carried from step to step);
4. move the robot with ``mjx.step`` (a planar base with slide-x, slide-y, hinge-yaw joints,
   ``qvel = [v cos th, v sin th, w]``, Euler: IR-SIM's diff-drive kinematics) and the obstacles
   with :func:`worlds.step_obstacles`;
5. record the path length, the exact clearance (:func:`worlds.robot_clearance`) and the
   collision.

:func:`episode_dicts` turns the batch into per-episode dicts with the keys of
``run_episode`` (``success``, ``collision``, ``timeout``, ``steps``, ``collision_step``,
``path_length_m``, ``min_clearance_m``, ...), so :mod:`eval.compare_runs` compares an MJX run
with an IR-SIM run. Seeds draw different scenes in the two simulators (``jax.random`` here,
numpy there): compare them as distributions, not seed by seed.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mfneupan_jax import planner as planner_lib
from mfneupan_jax.robot import rotation
from mfneupan_jax.sim import worlds as worlds_lib
from mfneupan_jax.sim.mjx_env import _IMPL, _mjx, _mjx_numerics, safe_norm

__all__ = ["BatchPlanner", "EpisodeBatch", "WorldRollout", "batch_planner", "make_batch_runner",
           "make_world_rollout", "episode_dicts", "robot_model"]


@dataclasses.dataclass(frozen=True)
class BatchPlanner:
    """What the batched loop runs: the planner (and MfNeuPAN's configs) and its inputs.

    ``planner``: the single-frame planner or DWA (:class:`mfneupan_jax.dwa.DWAPlanner`);
    ``multiframe``: a :class:`mfneupan_jax.multiframe.MfNeuPAN` (its perception, prediction and
    multi-frame configs and seed), or ``None`` for the single-frame planner; ``true_velocities``:
    hand the planner (or perception) each point's true velocity (the ``*_gtvel`` oracles).
    """

    planner: Any  # mfneupan_jax.planner.Planner, or mfneupan_jax.dwa.DWAPlanner
    multiframe: Any = None  # mfneupan_jax.multiframe.MfNeuPAN
    true_velocities: bool = False

    @property
    def is_dwa(self) -> bool:
        from mfneupan_jax.dwa import DWAPlanner  # noqa: PLC0415

        return isinstance(self.planner, DWAPlanner)


def batch_planner(name: str, planner_cfg: Mapping[str, Any], robot_cfg: Mapping[str, Any] | None,
                  checkpoint=None) -> BatchPlanner:
    """The :class:`BatchPlanner` of a registered controller (``planner=`` config group name).

    Raises:
      ValueError: a controller the batch engine does not run (one registered by a user).
    """
    from mfneupan_jax.sim import controllers as c  # noqa: PLC0415

    factory = c.CONTROLLERS.get(name)
    cfg = dict(planner_cfg)
    cfg.pop("from_route", None)
    cfg.pop("controller", None)
    robot = None if robot_cfg is None else dict(robot_cfg)
    if factory in (c._neupan_factory, c._neupan_gtvel_factory):
        return BatchPlanner(planner_lib.Planner.from_dict(cfg, robot, checkpoint=checkpoint),
                            None, factory is c._neupan_gtvel_factory)
    if factory is c.dwa_controller:
        from mfneupan_jax.dwa import DWAPlanner  # noqa: PLC0415

        return BatchPlanner(DWAPlanner.from_dict(cfg, robot))
    if factory in (c.mfneupan_controller, c.mfneupan_oracle_controller):
        from mfneupan_jax.multiframe import MfNeuPAN  # noqa: PLC0415

        mf = MfNeuPAN.from_dict(cfg, robot, checkpoint=checkpoint)
        return BatchPlanner(mf.planner, mf, factory is c.mfneupan_oracle_controller)
    runs = sorted(k for k, f in c.CONTROLLERS.items() if f in (
        c._neupan_factory, c._neupan_gtvel_factory, c.mfneupan_controller, c.mfneupan_oracle_controller,
        c.dwa_controller))
    raise ValueError(f"controller {name!r} does not run in the batch engine; it runs {runs} "
                     "(use eval/run_irsim.py for the others)")


class EpisodeBatch(NamedTuple):
    """Per-episode results (leading axis: the batch)."""

    steps: jax.Array  # int, control steps taken
    collision: jax.Array  # bool
    collision_step: jax.Array  # int, step after which the robot touched an obstacle (-1: none)
    path_length: jax.Array  # m
    min_clearance: jax.Array  # m, exact, 0 in contact
    final_distance: jax.Array  # m to the route end
    controller_arrived: jax.Array  # bool, the planner's own flag at the last step
    stopped_steps: jax.Array  # int
    stall_break_steps: jax.Array  # int
    reroute_steps: jax.Array  # int, steps whose reference followed the grid re-route
    vel_sq: jax.Array  # sum of |v_hat - v|^2 over perceived points (MfNeuPAN)
    vel_n: jax.Array
    vel_sq_moving: jax.Array
    vel_n_moving: jax.Array
    rvo_overflow: jax.Array  # int, mover-steps with more RVO neighbours than the spec's max
    poses: jax.Array  # (S + 1, 3) the robot's poses (with record_trajectory; else (1, 3))


class _Out(NamedTuple):
    """What the loop uses of a planner's output."""

    action: jax.Array
    arrived: jax.Array
    state: Any
    stopped: jax.Array
    stall_break: jax.Array
    reroute: jax.Array


def _out(o) -> _Out:
    return _Out(action=o.action, arrived=o.arrived, state=o.state, stopped=o.stopped,
                stall_break=o.stats.stall_break, reroute=o.stats.reroute)


def robot_model():
    """The robot's MuJoCo model: a planar base (slide x, slide y, hinge yaw), Euler, no contacts."""
    import mujoco  # noqa: PLC0415

    xml = """<mujoco model="mfneupan_world_robot">
  <option timestep="0.1" gravity="0 0 0" integrator="Euler"><flag contact="disable"/></option>
  <worldbody>
    <body name="robot">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <geom type="box" size="0.5 0.5 0.5" contype="0" conaffinity="0" mass="10"/>
    </body>
  </worldbody>
</mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


class _Stepper(NamedTuple):
    """The pieces of one slot's episode (closures over the world, planner and route)."""

    init: Callable  # key -> carry at the episode's start
    over: Callable  # carry -> bool, the episode has ended
    body: Callable  # (params, carry) -> carry after one control step
    result: Callable  # carry -> EpisodeBatch row
    end: jax.Array  # (2,) the route end


def _stepper(spec: worlds_lib.WorldSpec, bp: BatchPlanner, waypoints: np.ndarray, curve_style: str,
             min_radius: float, max_steps: int, arrive_threshold: float,
             record_trajectory: bool) -> _Stepper:
    """The per-slot functions of :func:`make_batch_runner` and :func:`make_world_rollout`, with
    the planner's parameters an argument of the step (so they can be traced and differentiated).

    Raises:
      ValueError: the planner's step time differs from the world's, or the lidar has more beams
        than the planner takes points.
    """
    mjx = _mjx()
    planner = bp.planner
    cfg = planner.cfg
    if abs(cfg.step_time - spec.dt) > 1e-9:
        raise ValueError(f"planner step_time {cfg.step_time} differs from the world's {spec.dt}")
    B = spec.lidar.number
    mf = bp.multiframe
    dwa = bp.is_dwa
    limit = cfg.max_input_points if mf is None else mf.multiframe_cfg.max_input_points
    if B > limit:
        raise ValueError(f"the lidar has {B} beams, more than the planner's {limit} input points")
    if mf is not None:
        from mfneupan_jax import multiframe as multiframe_lib  # noqa: PLC0415
        from mfneupan_jax import perception as perception_lib  # noqa: PLC0415

        for name, c in (("perception", mf.perception_cfg), ("prediction", mf.prediction_cfg)):
            if abs(c.dt - spec.dt) > 1e-9:
                raise ValueError(f"{name}.dt={c.dt} differs from the world's step_time {spec.dt}")
    model = robot_model()
    model.opt.timestep = spec.dt
    m = mjx.put_model(model, impl=_IMPL)
    start = jnp.asarray(spec.robot_start, jnp.float32)
    if dwa:
        from mfneupan_jax import dwa as dwa_lib  # noqa: PLC0415

        path = dwa_lib.make_path(cfg, np.asarray(waypoints, np.float64), curve_style, min_radius)
    else:
        path = planner_lib.make_path(cfg, np.asarray(waypoints, np.float64), curve_style, min_radius)
    end = jnp.asarray(np.asarray(waypoints, np.float64)[-1, :2], jnp.float32)
    stops_robot = spec.collision_mode != "unobstructed"
    S = int(max_steps)
    rec_len = S + 1 if record_trajectory else 1

    zero_f = jnp.zeros((), jnp.float32)
    zero_i = jnp.zeros((), jnp.int32)

    def init(key):
        """The carry of an episode at its start (one slot)."""
        scene = worlds_lib.sample_scene(key, spec)
        obs = worlds_lib.init_obstacles(scene)
        data = mjx.make_data(m, impl=_IMPL).replace(qpos=start)
        pstate = dwa_lib.init_state(cfg, path) if dwa else planner_lib.init_state(cfg, path, start)
        mf_carry = () if mf is None else (perception_lib.init_state(mf.perception_cfg),
                                          jax.random.PRNGKey(mf.seed))
        shapes, radius = worlds_lib.obstacle_arrays(scene, obs)
        clr0 = jnp.min(worlds_lib.robot_clearance(spec, start, shapes, radius))
        col0 = clr0 <= 0
        return dict(
            scene=scene, t=zero_i, data=data, pstate=pstate, obs=obs, mf=mf_carry,
            robot_vel=jnp.zeros(2, jnp.float32), action=jnp.zeros(2, jnp.float32), pose=start,
            collision=col0, collision_step=jnp.where(col0, 0, -1).astype(jnp.int32),
            path=zero_f, min_clear=jnp.maximum(clr0, 0.0), clear=clr0, arrived=jnp.zeros((), bool),
            stopped=zero_i, breaks=zero_i, reroutes=zero_i, vel_sq=zero_f, vel_n=zero_i, vel_sq_mv=zero_f,
            vel_n_mv=zero_i, poses=jnp.zeros((rec_len, 3), jnp.float32).at[0].set(start),
        )

    def over(c):
        """The episode has ended: a collision that stops the robot, arrival, or the step limit."""
        return ((c["collision"] & stops_robot) | (jnp.linalg.norm(c["pose"][:2] - end) < arrive_threshold)
                | (c["t"] >= S))

    def body(params, c):
        """One control step of one slot (run_episode's order, module docstring). Gradients
        reach the weights through the robot's motion only: the lidar points and the obstacles'
        reaction to the robot are held constant (``stop_gradient``)."""
        scene = c["scene"]
        pose = c["pose"]
        shapes, radius = worlds_lib.obstacle_arrays(scene, c["obs"])
        pts, hit, vel, owner = worlds_lib.lidar_scan(spec, jax.lax.stop_gradient(pose), shapes, radius,
                                                     c["obs"].vel)
        pts, vel = jax.lax.stop_gradient(pts), jax.lax.stop_gradient(vel)
        if dwa:
            o = dwa_lib.step(cfg, planner.geom, c["pstate"], pose, pts, hit)
            out = _Out(action=o.action, arrived=o.arrived, state=o.state,
                       stopped=jnp.all(o.action == 0.0), stall_break=jnp.zeros((), bool),
                       reroute=jnp.zeros((), bool))
            vel_sq, vel_n, vel_sq_mv, vel_n_mv = zero_f, zero_i, zero_f, zero_i
            mf_new = ()
        elif mf is None:
            out = _out(planner_lib.step(params, cfg, c["pstate"], pose, pts, hit,
                                        vel if bp.true_velocities else None))
            vel_sq, vel_n, vel_sq_mv, vel_n_mv = zero_f, zero_i, zero_f, zero_i
            mf_new = ()
        else:
            pcfg = mf.perception_cfg
            sensor = jnp.concatenate([pose[:2] + rotation(pose[2]) @ jnp.asarray(pcfg.sensor_offset[:2], jnp.float32),
                                      pose[2:3] + pcfg.sensor_yaw])
            # perception sees the cloud as data: its clustering and tracking are not
            # differentiated (their distances have NaN derivatives where points coincide)
            cloud = jax.lax.stop_gradient((pts - sensor[None, :2]) @ rotation(sensor[2]))
            r = jnp.linalg.norm(cloud, axis=-1)
            cmask = hit & (r >= pcfg.range_min) & (r <= pcfg.range_max)
            cloud = jnp.where(cmask[:, None], cloud, 0.0)
            per_state, pkey = c["mf"]
            out, per_state, pkey, _, per = multiframe_lib.mf_planner_step(
                params, cfg, pcfg, mf.prediction_cfg, mf.multiframe_cfg, per_state, c["pstate"],
                pkey, cloud, cmask, pose, vel if bp.true_velocities else None)
            out = _out(out)
            mf_new = (per_state, pkey)
            src = jnp.maximum(per.source_index, 0)
            seen = per.mask & (per.source_index >= 0) & cmask[src]
            err = jnp.sum((per.velocities - vel[src]) ** 2, -1)
            moving = jnp.linalg.norm(vel[src], axis=-1) > 0.05
            vel_sq = jnp.sum(jnp.where(seen, err, 0.0))
            vel_n = jnp.sum(seen).astype(jnp.int32)
            vel_sq_mv = jnp.sum(jnp.where(seen & moving, err, 0.0))
            vel_n_mv = jnp.sum(seen & moving).astype(jnp.int32)
        v, w = out.action[0], out.action[1]
        qvel = jnp.stack([v * jnp.cos(pose[2]), v * jnp.sin(pose[2]), w])
        with _mjx_numerics():
            data = mjx.step(m, c["data"].replace(qvel=qvel.astype(c["data"].qvel.dtype)))
        q = data.qpos[:3]
        new_pose = jnp.stack([q[0], q[1], worlds_lib._wrap(q[2])]).astype(jnp.float32)
        data = data.replace(qpos=data.qpos.at[2].set(new_pose[2]))
        robot_vel = qvel[:2].astype(jnp.float32)
        obs = worlds_lib.step_obstacles(spec, scene, c["obs"], jax.lax.stop_gradient(pose),
                                        jax.lax.stop_gradient(robot_vel))
        shapes, radius = worlds_lib.obstacle_arrays(scene, obs)
        clr = jnp.min(worlds_lib.robot_clearance(spec, new_pose, shapes, radius))
        t1 = c["t"] + 1
        hit_now = (clr <= 0) & ~c["collision"]
        return dict(
            scene=scene, t=t1, data=data, pstate=out.state, obs=obs, mf=mf_new, robot_vel=robot_vel,
            action=out.action.astype(jnp.float32),
            pose=new_pose, collision=c["collision"] | (clr <= 0),
            collision_step=jnp.where(hit_now, t1, c["collision_step"]),
            path=c["path"] + safe_norm(new_pose[:2] - pose[:2]),
            min_clear=jnp.minimum(c["min_clear"], jnp.maximum(clr, 0.0)), clear=clr,
            arrived=out.arrived, stopped=c["stopped"] + out.stopped.astype(jnp.int32),
            breaks=c["breaks"] + out.stall_break.astype(jnp.int32),
            reroutes=c["reroutes"] + out.reroute.astype(jnp.int32),
            vel_sq=c["vel_sq"] + vel_sq, vel_n=c["vel_n"] + vel_n,
            vel_sq_mv=c["vel_sq_mv"] + vel_sq_mv, vel_n_mv=c["vel_n_mv"] + vel_n_mv,
            poses=(c["poses"].at[jnp.minimum(t1, rec_len - 1)].set(new_pose)
                   if record_trajectory else c["poses"]),
        )

    def result(c) -> EpisodeBatch:
        return EpisodeBatch(
            steps=c["t"], collision=c["collision"], collision_step=c["collision_step"],
            path_length=c["path"], min_clearance=c["min_clear"],
            final_distance=jnp.linalg.norm(c["pose"][:2] - end), controller_arrived=c["arrived"],
            stopped_steps=c["stopped"], stall_break_steps=c["breaks"],
            reroute_steps=c["reroutes"], vel_sq=c["vel_sq"],
            vel_n=c["vel_n"], vel_sq_moving=c["vel_sq_mv"], vel_n_moving=c["vel_n_mv"],
            rvo_overflow=c["obs"].overflow, poses=c["poses"],
        )

    return _Stepper(init=init, over=over, body=body, result=result, end=end)


def _lead(mask, a):
    return mask.reshape(mask.shape + (1,) * (a.ndim - 1))


def make_batch_runner(spec: worlds_lib.WorldSpec, bp: BatchPlanner, waypoints: np.ndarray,
                      curve_style: str = "line", min_radius: float = 4.0, max_steps: int = 1000,
                      arrive_threshold: float = 0.1, record_trajectory: bool = False,
                      slots: int = 32, mesh=None, params_argument: bool = False
                      ) -> Callable[..., EpisodeBatch]:
    """A jitted ``run(keys (N, 2)) -> EpisodeBatch`` of ``N`` episodes of ``spec`` (module doc).

    The episodes run ``slots`` at a time (``vmap``); a slot whose episode ends starts the next
    key's, so the batch stays full (a ``vmap`` of whole episodes would run every element until
    the longest one ends). ``mesh``: a 1-D ``jax.sharding.Mesh`` of local devices; each runs
    its own queue (``shard_map``: ``N / D`` keys through ``slots / D`` slots, its loop stopping
    on its own, no collectives), so ``N`` and ``slots`` must be multiples of the ``D`` devices.

    ``waypoints`` ``(M, 3)``: the route from the robot's start (``irsim_env.build_route``).
    The planner's weights are baked in; new keys (seeds) reuse the compiled program. With
    ``params_argument`` the function is ``run(keys, params)`` instead: the planner's
    :class:`~mfneupan_jax.planner.PlannerParams` (weights, DUNE) are an argument, so new weights
    reuse the compiled program too (the tuner's held-out episodes).

    Raises:
      ValueError: the planner's step time differs from the world's, or the lidar has more beams
        than the planner takes points.
    """
    if params_argument and bp.is_dwa:
        raise ValueError("params_argument: DWA has no planner parameters")
    fns = _stepper(spec, bp, waypoints, curve_style, min_radius, max_steps, arrive_threshold,
                   record_trajectory)
    init, over, result = fns.init, fns.over, fns.result
    n_dev = 1 if mesh is None else int(mesh.devices.size)
    if slots % n_dev:
        raise ValueError(f"slots={slots} must be a multiple of the {n_dev} devices of the mesh")

    def run(keys, params):
        """All ``N = len(keys)`` episodes through ``slots`` slots: a slot whose episode ends
        takes the next key, so the batch stays full until the queue is empty."""

        def body(c):
            return fns.body(params, c)

        N = keys.shape[0]
        B = min(int(slots) // n_dev, N)
        carry = jax.vmap(init)(keys[:B])
        proto = jax.eval_shape(lambda c: jax.vmap(result)(c), carry)
        out0 = jax.tree.map(lambda a: jnp.zeros((N + 1,) + a.shape[1:], a.dtype), proto)

        def loop_body(st):
            carry, ep, active, nxt, out = st
            go = ~jax.vmap(over)(carry)  # an episode that has ended stays as it ended
            stepped = jax.vmap(body)(carry)
            carry = jax.tree.map(lambda n, o: jnp.where(_lead(go, n), n, o), stepped, carry)
            fin = active & jax.vmap(over)(carry)
            idx = jnp.where(fin, ep, N)  # row N collects the slots that did not finish
            out = jax.tree.map(lambda o, r: o.at[idx].set(r), out, jax.vmap(result)(carry))

            def refill(args):
                carry, ep, active, nxt = args
                new_ep = nxt + jnp.cumsum(fin.astype(jnp.int32)) - 1
                take = fin & (new_ep < N)
                fresh = jax.vmap(init)(keys[jnp.clip(new_ep, 0, N - 1)])
                carry = jax.tree.map(lambda f, o: jnp.where(_lead(take, f), f, o), fresh, carry)
                return (carry, jnp.where(take, new_ep, ep), jnp.where(fin, take, active),
                        nxt + jnp.sum(take).astype(jnp.int32))

            carry, ep, active, nxt = jax.lax.cond(fin.any(), refill, lambda a: a, (carry, ep, active, nxt))
            return carry, ep, active, nxt, out

        st = (carry, jnp.arange(B, dtype=jnp.int32), jnp.ones((B,), bool), jnp.asarray(B, jnp.int32), out0)
        st = jax.lax.while_loop(lambda st: st[2].any(), loop_body, st)
        return jax.tree.map(lambda o: o[:N], st[4])

    baked = None if bp.is_dwa else bp.planner.params
    if mesh is None:
        return jax.jit(run) if params_argument else jax.jit(lambda keys: run(keys, baked))
    from jax.sharding import PartitionSpec  # noqa: PLC0415

    axis = mesh.axis_names[0]
    if params_argument:  # keys split over the devices, the parameters replicated
        sharded = jax.jit(jax.shard_map(run, mesh=mesh, in_specs=(PartitionSpec(axis), PartitionSpec()),
                                        out_specs=PartitionSpec(axis), check_vma=False))
    else:
        sharded = jax.jit(jax.shard_map(lambda keys: run(keys, baked), mesh=mesh,
                                        in_specs=PartitionSpec(axis), out_specs=PartitionSpec(axis),
                                        check_vma=False))

    def run_on_mesh(keys, *params):
        if keys.shape[0] % n_dev:
            raise ValueError(f"{keys.shape[0]} keys: a multiple of the {n_dev} devices is needed")
        return sharded(keys, *params)

    return run_on_mesh


class WorldRollout(NamedTuple):
    """One fixed-length episode of a world for the tuner (leading axis: steps; a batch axis in
    front under ``vmap``). After the episode ends (arrival, or a collision in a world that stops
    the robot) every row repeats its last state."""

    dist_to_goal: jax.Array  # (S,) m from the route end after each step
    clearance: jax.Array  # (S,) m, exact clearance after each step (<= 0 in contact)
    actions: jax.Array  # (S,) x 2, the action executed in each step (zero once ended)
    path_length: jax.Array  # () m driven
    episode: EpisodeBatch  # the episode's outcome after the S steps (as make_batch_runner's)


def make_world_rollout(spec: worlds_lib.WorldSpec, bp: BatchPlanner, waypoints: np.ndarray,
                       curve_style: str = "line", min_radius: float = 4.0, steps: int = 150,
                       arrive_threshold: float = 0.1, truncation: int = 0, remat: bool = True
                       ) -> Callable[[Any, jax.Array], WorldRollout]:
    """``rollout(params, key) -> WorldRollout``: ``steps`` control steps of the episode of
    ``key`` (pure; ``vmap`` over keys and parameters; differentiable in ``params``).

    The same step as :func:`make_batch_runner` (an episode of ``key`` here is the batch engine's
    episode of ``key`` cut at ``steps``), as a ``lax.scan`` of fixed length that reverse-mode
    autodiff can go through (the planner needs ``pan_early_exit=False`` for that). Gradients
    reach ``params`` through the robot's motion; ``truncation=k > 0`` cuts the carried state from
    the gradient every ``k`` steps (as :func:`mfneupan_jax.sim.mjx_env.rollout`), ``remat``
    recomputes each step in the backward pass.
    """
    if bp.is_dwa:
        raise ValueError("make_world_rollout runs the NeuPAN planners (DWA has no parameters)")
    fns = _stepper(spec, bp, waypoints, curve_style, min_radius, steps, arrive_threshold, False)

    def rollout(params, key):
        def step(c, t):
            if truncation > 0:
                cut = (t % truncation) == 0
                c = jax.tree.map(lambda a: jnp.where(cut, jax.lax.stop_gradient(a), a), c)
            go = ~fns.over(c)
            n = fns.body(params, c)
            c = jax.tree.map(lambda a, b: jnp.where(_lead(go, a), a, b), n, c)
            act = jnp.where(go, n["action"], 0.0)
            return c, (safe_norm(c["pose"][:2] - fns.end), c["clear"], act)

        step_fn = jax.checkpoint(step) if remat else step
        c, (dist, clear, act) = jax.lax.scan(step_fn, fns.init(key), jnp.arange(int(steps)))
        return WorldRollout(dist_to_goal=dist, clearance=clear, actions=act, path_length=c["path"],
                            episode=fns.result(c))

    return rollout


def episode_dicts(batch: EpisodeBatch, seeds, arrive_threshold: float, route_length_m: float,
                  record_trajectory: bool = False, route=None) -> list[dict]:
    """Per-episode dicts with ``run_episode``'s keys (step times are ``None``: a batched step
    serves every episode at once; the run reports its throughput instead)."""
    b = jax.tree.map(np.asarray, batch)
    out = []
    for i, seed in enumerate(seeds):
        coll = bool(b.collision[i])
        fd = float(b.final_distance[i])
        success = fd < arrive_threshold and not coll
        vn, vnm = int(b.vel_n[i]), int(b.vel_n_moving[i])
        ep = {
            "seed": int(seed),
            "success": bool(success),
            "collision": coll,
            "timeout": bool(not success and not coll),
            "steps": int(b.steps[i]),
            "collision_step": int(b.collision_step[i]) if b.collision_step[i] >= 0 else None,
            "path_length_m": round(float(b.path_length[i]), 4),
            "min_clearance_m": round(float(b.min_clearance[i]), 4),
            "final_distance_m": round(fd, 4),
            "controller_arrived": bool(b.controller_arrived[i]),
            "stopped_steps": int(b.stopped_steps[i]),
            "stall_break_steps": int(b.stall_break_steps[i]),
            "reroute_steps": int(b.reroute_steps[i]),
            "phantom_returns": 0,
            "step_ms_median": None,
            "step_ms_p95": None,
            "step_ms_first": None,
            "step_ms_median_after_first": None,
            "step_ms_p95_after_first": None,
            "route_length_m": round(float(route_length_m), 3),
            "velocity_rmse_mps": math.sqrt(float(b.vel_sq[i]) / vn) if vn else None,
            "velocity_rmse_moving_mps": math.sqrt(float(b.vel_sq_moving[i]) / vnm) if vnm else None,
            "id_switches": None,
            # MJX only: mover-steps whose RVO left out neighbours in range (WorldSpec.max_neighbours)
            "rvo_overflow_steps": int(b.rvo_overflow[i]),
        }
        if record_trajectory:
            n = int(b.steps[i]) + 1
            ep["trajectory"] = np.round(b.poses[i, :n], 4).tolist()
            if route is not None:
                ep["route"] = np.round(np.asarray(route)[:, :2], 3).tolist()
        out.append(ep)
    return out
