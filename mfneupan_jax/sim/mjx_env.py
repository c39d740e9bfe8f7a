"""Batched, differentiable closed-loop rollouts in MJX: a diff-drive robot, a 2-D lidar, movers.

What it is for: tuning the planner's weights (``rho_1``, ``eta``, ...) end to end by gradient
(:mod:`train.tune_weights`). Every piece of a control step is a pure JAX function, so a whole
episode is one ``lax.scan`` that ``vmap`` batches over scenes and ``jax.grad`` differentiates.

Model (:func:`build_model`, MJCF built from :class:`MjxSceneConfig`)
-------------------------------------------------------------------
* Robot: a planar base with joints slide-x, slide-y, hinge-yaw, so ``qpos = [x, y, th]`` is the
  pose. Each step sets ``qvel = [v cos th, v sin th, w]`` and calls ``mjx.step`` (Euler, no
  gravity, contacts disabled): ``qpos <- qpos + dt qvel``, exactly the planner's forward-Euler
  unicycle (:func:`mfneupan_jax.robot.unicycle_step`). A wheel-contact model would need MJX's
  contact solver, whose ``while_loop`` reverse mode cannot differentiate.
* Obstacles: ``n`` mocap bodies, each a vertical capsule of radius ``obstacle_radius`` (MJX's
  ray caster ignores cylinders; a capsule has the same circle at mid-height). Obstacle ``i`` is
  at ``c_i(t) = c_i + t dt v_i`` (constant velocity), or, with per-step velocities ``v_i(k)``,
  at ``c_i + dt sum_{k < t} v_i(k)`` (movers that turn, ``turn_rate``); ``active_i`` False parks
  it far away.
* Lidar: ``lidar_beams`` rays from the sensor (robot origin, or the perception config's mount
  for MfNeuPAN; height ``lidar_height``) spread
  evenly over ``lidar_angle_range`` about the heading, cast with ``mjx.ray`` against the
  obstacles (the robot's own body excluded). A beam returns ``p = o + r (cos a, sin a)`` when it
  hits within ``lidar_range_max``.

One step of :func:`rollout` at time ``t``: place the obstacles, cast the lidar, run the planner
on the returned points, then apply the action (zero once the robot has collided: IR-SIM's
``stop`` mode, ``stop_on_collision``). Two planners:

* single frame (``multiframe=None``): :func:`mfneupan_jax.planner.step` on the lidar points, with
  each point's true obstacle velocity when ``planner_velocities`` (as ``planner=neupan_gtvel``);
* MfNeuPAN (``multiframe=``:class:`MultiFrameSpec`): the lidar is cast from the perception
  config's sensor mount, its returns go to :func:`mfneupan_jax.multiframe.mf_planner_step` in
  the sensor frame, and perception (clustering, tracking, history, prediction) runs in the loop
  with its state carried from step to step, as ``planner=mfneupan`` in IR-SIM. The velocities
  are estimated from the points; ``planner_velocities`` hands perception the true ones instead
  (the ``mfneupan_gtvel`` oracle).

The sensor is not differentiated (the points and perception's pose pass through
``stop_gradient``): gradients flow through the planner's action, the robot's motion and the
exact clearance below.

Recorded per step (after its motion): the pose, the exact clearance
``min_i (dist(R(th)^T (c_i - p), robot polygon) - r_i)`` over active obstacles
(:func:`mfneupan_jax.dune.polygon_clearance`, negative when overlapping), the distance to the goal,
and the action. An episode *collides* when the clearance drops below 0 and *succeeds* when the
planner reports arrival before that (:func:`episode_metrics`).

Loss of one episode (:func:`episode_loss`, :class:`LossConfig`), with ``L`` the start-goal
distance and ``T_e`` the steps::

    progress  = (1 / T_e) sum_t ||p_t - goal|| / L
    collision = (1 / T_e) sum_t softplus((safe_distance - clearance_t) / temperature) temperature
    control   = (1 / T_e) sum_t ||u_t||^2
    loss      = progress_weight progress + collision_weight collision + control_weight control

The planner must use ``pan_early_exit=False`` to be differentiated (its default PAN loop is a
``while_loop``); :func:`check_differentiable` says so clearly.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mfneupan_jax import multiframe as multiframe_lib
from mfneupan_jax import perception as perception_lib
from mfneupan_jax import planner as planner_lib
from mfneupan_jax.dune import polygon_clearance
from mfneupan_jax.multiframe import MultiFrameConfig
from mfneupan_jax.perception import PerceptionConfig
from mfneupan_jax.prediction import PredictionConfig
from mfneupan_jax.robot import Robot, rotation

__all__ = [
    "MjxSceneConfig",
    "Scene",
    "MjxEnv",
    "MultiFrameSpec",
    "LossConfig",
    "Rollout",
    "build_model",
    "make_env",
    "random_scenes",
    "lidar_scan",
    "obstacle_positions",
    "obstacle_velocities",
    "clearance",
    "rollout",
    "episode_loss",
    "episode_metrics",
    "check_differentiable",
]

_PARKED = 1.0e3  # where inactive obstacles wait (m), far outside every lidar range


@dataclasses.dataclass(frozen=True)
class MjxSceneConfig:
    """Static scene settings (hashable).

    Attributes:
      num_obstacles: ``n`` obstacle slots (static; unused ones are inactive).
      obstacle_radius: radius of every obstacle (m).
      lidar_beams: beams per scan; lidar_angle_range: their spread (rad, centred on the heading).
      lidar_range_max: farthest return (m); lidar_height: height of the beams (m).
      dt: control period (s); steps: control steps per episode.
      route_length: the route runs straight from ``(0, 0)`` along ``+x`` for this long (m).
      speed_min, speed_max: range of the movers' speeds (m/s) in :func:`random_scenes`.
      static_fraction: expected share of obstacles that stand still on the route.
      robot_speed: the robot speed (m/s) :func:`random_scenes` times the crossings for.
      turn_rate: expected velocity changes per second of each mover (0: constant velocities).
        At each change the mover turns by ``U(-turn_angle, turn_angle)`` and draws a new speed
        from ``U(speed_min, speed_max)``, as IR-SIM's RVO movers change course abruptly.
      turn_angle: largest turn of one change (rad).
    """

    num_obstacles: int = 6
    obstacle_radius: float = 0.5
    lidar_beams: int = 100
    lidar_angle_range: float = math.pi
    lidar_range_max: float = 10.0
    lidar_height: float = 0.5
    dt: float = 0.1
    steps: int = 120
    route_length: float = 20.0
    speed_min: float = 0.3
    speed_max: float = 1.0
    static_fraction: float = 0.25
    robot_speed: float = 4.0
    turn_rate: float = 0.0
    turn_angle: float = math.pi / 2

    def __post_init__(self):
        if self.num_obstacles < 1 or self.lidar_beams < 1 or self.steps < 1:
            raise ValueError("num_obstacles, lidar_beams and steps must be >= 1")
        for name in ("obstacle_radius", "lidar_range_max", "lidar_height", "dt", "route_length",
                     "robot_speed"):
            if not getattr(self, name) > 0:
                raise ValueError(f"MjxSceneConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.lidar_angle_range <= 2 * math.pi:
            raise ValueError(f"lidar_angle_range must lie in (0, 2 pi], got {self.lidar_angle_range}")
        if not 0 <= self.speed_min <= self.speed_max:
            raise ValueError("need 0 <= speed_min <= speed_max")
        if not (self.turn_rate >= 0 and self.turn_rate * self.dt <= 1):
            raise ValueError(f"turn_rate must lie in [0, 1 / dt], got {self.turn_rate}")
        if not 0 <= self.turn_angle <= math.pi:
            raise ValueError(f"turn_angle must lie in [0, pi], got {self.turn_angle}")
        if not 0 <= self.static_fraction <= 1:
            raise ValueError(f"static_fraction must lie in [0, 1], got {self.static_fraction}")

    @property
    def beam_angles(self) -> np.ndarray:
        """``(B,)`` beam angles in the sensor frame (IR-SIM's spacing: ends included)."""
        if self.lidar_beams == 1:
            return np.zeros(1)
        half = self.lidar_angle_range / 2
        return np.linspace(-half, half, self.lidar_beams)

    @property
    def start(self) -> np.ndarray:
        return np.zeros(3)

    @property
    def goal(self) -> np.ndarray:
        return np.array([self.route_length, 0.0])


class Scene(NamedTuple):
    """One scene (a pytree; stack along a leading axis for a batch).

    Attributes:
      obstacle_pos: ``(n, 2)`` obstacle centres at ``t = 0`` (world, m).
      obstacle_vel: ``(n, 2)`` constant obstacle velocities, or ``(S, n, 2)``, the velocity of
        each during each step (m/s).
      active: ``(n,)`` bool; inactive obstacles are parked far away.
    """

    obstacle_pos: jax.Array
    obstacle_vel: jax.Array
    active: jax.Array


class MultiFrameSpec(NamedTuple):
    """Static settings of MfNeuPAN's perception in the loop (hashable; see :func:`rollout`).

    ``MultiFrameSpec.of(mf)`` takes them from a :class:`mfneupan_jax.multiframe.MfNeuPAN`.
    """

    perception: PerceptionConfig
    prediction: PredictionConfig
    multiframe: MultiFrameConfig
    seed: int = 0  # prediction key

    @classmethod
    def of(cls, mf) -> "MultiFrameSpec":
        return cls(mf.perception_cfg, mf.prediction_cfg, mf.multiframe_cfg, int(mf.seed))

    def validate(self, planner_cfg: planner_lib.PlannerConfig, dt: float) -> None:
        """Raises ``ValueError`` when the configs disagree with the planner or the scene."""
        if self.multiframe.horizon != planner_cfg.receding:
            raise ValueError(f"multiframe.horizon={self.multiframe.horizon} differs from the "
                             f"planner's receding={planner_cfg.receding}")
        for name, cfg in (("perception", self.perception), ("prediction", self.prediction)):
            if abs(cfg.dt - dt) > 1e-9:
                raise ValueError(f"{name}.dt={cfg.dt} differs from the scene dt={dt}")


class MjxEnv(NamedTuple):
    """The MJX model with what a step needs to know about it."""

    model: object  # mjx.Model
    cfg: MjxSceneConfig
    robot: Robot
    robot_body: int
    obstacle_geoms: np.ndarray  # (n,) geom id of each obstacle


def _mjcf(cfg: MjxSceneConfig, robot: Robot) -> str:
    v = robot.vertex_array
    half = np.maximum((v.max(0) - v.min(0)) / 2, 1e-3)
    centre = (v.max(0) + v.min(0)) / 2
    r = cfg.obstacle_radius
    obstacles = "\n".join(
        f'    <body name="obstacle{i}" mocap="true" pos="{_PARKED} {_PARKED + 3.0 * i} 0">'
        f'<geom name="obstacle{i}" type="capsule" size="{r}" fromto="0 0 0 0 0 {2 * cfg.lidar_height}"'
        ' contype="0" conaffinity="0" material="plain"/></body>'
        for i in range(cfg.num_obstacles)
    )
    return f"""<mujoco model="mfneupan_diff_drive">
  <option timestep="{cfg.dt}" gravity="0 0 0" integrator="Euler">
    <flag contact="disable"/>
  </option>
  <asset><material name="plain"/></asset>
  <worldbody>
    <body name="robot">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <geom name="robot" type="box" size="{half[0]} {half[1]} {cfg.lidar_height}"
            pos="{centre[0]} {centre[1]} {cfg.lidar_height}" contype="0" conaffinity="0" mass="10"
            material="plain"/>
    </body>
{obstacles}
  </worldbody>
</mujoco>"""


_IMPL = "jax"  # MJX's implementation: the JAX one (CPU, GPU, TPU)


def _mjx():
    """``mujoco.mjx``, imported without its "Failed to import warp" prints (the optional GPU
    backend, absent on CPU installs)."""
    import contextlib  # noqa: PLC0415
    import io  # noqa: PLC0415

    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx  # noqa: PLC0415
    return mjx


def build_model(cfg: MjxSceneConfig, robot: Robot):
    """The C MuJoCo model (``mujoco.MjModel``) of the scene; see the module docstring."""
    import mujoco

    return mujoco.MjModel.from_xml_string(_mjcf(cfg, robot))


def make_env(cfg: MjxSceneConfig, robot: Robot) -> MjxEnv:
    """Builds the model and puts it on the device (``mjx.put_model``)."""
    import mujoco
    mjx = _mjx()

    m = build_model(cfg, robot)
    body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "robot")
    geoms = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"obstacle{i}")
                      for i in range(cfg.num_obstacles)])
    # the implementation named (MJX's JAX one): unnamed, MJX logs its device choice at INFO on
    # the root logger, inside the entry points' progress bars
    return MjxEnv(model=mjx.put_model(m, impl=_IMPL), cfg=cfg, robot=robot, robot_body=int(body),
                  obstacle_geoms=geoms)


def random_scenes(key: jax.Array, cfg: MjxSceneConfig, batch: int, robot: Robot) -> Scene:
    """``batch`` scenes (leading axis) whose movers cross the route when the robot gets there.

    Obstacle ``i`` picks a crossing point ``x_c ~ U(0.25, 0.9) route_length`` on the route and a
    direction ``phi ~ U(0, 2 pi)``. With probability ``static_fraction`` it stands at ``(x_c, y)``,
    ``y ~ U(-1, 1)`` m; otherwise it moves at ``s ~ U(speed_min, speed_max)`` along ``phi`` and
    passes ``(x_c, 0)`` at ``t_c = (x_c / robot_speed) U(0.8, 1.5)``, so it meets a robot that
    follows the route at about ``robot_speed``. Obstacles that would start within
    ``circumradius + radius + 0.5`` m of the start are inactive. With ``turn_rate > 0`` the
    velocities are per step (``(batch, steps, n, 2)``): from ``t = 1`` each mover changes course
    at random steps (probability ``turn_rate dt`` each), so it meets the route only roughly as
    planned. The draws of the constant-velocity scenes are the same either way.
    """
    n = cfg.num_obstacles
    k = jax.random.split(key, 6)
    shape = (batch, n)
    xc = jax.random.uniform(k[0], shape, minval=0.25, maxval=0.9) * cfg.route_length
    phi = jax.random.uniform(k[1], shape, maxval=2 * math.pi)
    speed = jax.random.uniform(k[2], shape, minval=cfg.speed_min, maxval=cfg.speed_max)
    static = jax.random.uniform(k[3], shape) < cfg.static_fraction
    tc = xc / cfg.robot_speed * jax.random.uniform(k[4], shape, minval=0.8, maxval=1.5)
    y_static = jax.random.uniform(k[5], shape, minval=-1.0, maxval=1.0)
    speed = jnp.where(static, 0.0, speed)
    vel = speed[..., None] * jnp.stack([jnp.cos(phi), jnp.sin(phi)], -1)
    cross = jnp.stack([xc, jnp.where(static, y_static, 0.0)], -1)
    pos = cross - vel * tc[..., None]
    clear = robot.circumradius + cfg.obstacle_radius + 0.5
    active = jnp.linalg.norm(pos, axis=-1) > clear
    if cfg.turn_rate > 0:
        vel = _turning_velocities(jax.random.fold_in(key, 7), cfg, phi, speed, static)
    return Scene(obstacle_pos=pos.astype(jnp.float32), obstacle_vel=vel.astype(jnp.float32),
                 active=active)


def _turning_velocities(key, cfg: MjxSceneConfig, phi, speed, static):
    """``(batch, steps, n, 2)`` velocities: course changes at random steps (random_scenes)."""
    k = jax.random.split(key, 3)
    shape = (cfg.steps,) + phi.shape  # (S, batch, n)
    turn = jax.random.uniform(k[0], shape) < cfg.turn_rate * cfg.dt
    turn = turn.at[0].set(False)  # step 0 moves at the drawn velocity
    dphi = jax.random.uniform(k[1], shape, minval=-cfg.turn_angle, maxval=cfg.turn_angle)
    new_speed = jax.random.uniform(k[2], shape, minval=cfg.speed_min, maxval=cfg.speed_max)
    heading = phi[None] + jnp.cumsum(jnp.where(turn, dphi, 0.0), 0)
    # the speed of the latest change (or the first speed before any)
    last = jnp.where(turn, jnp.arange(cfg.steps)[:, None, None], -1)
    last = jax.lax.cummax(last, axis=0)
    s = jnp.where(last >= 0, jnp.take_along_axis(new_speed, jnp.maximum(last, 0), 0), speed[None])
    s = jnp.where(static[None], 0.0, s)
    vel = s[..., None] * jnp.stack([jnp.cos(heading), jnp.sin(heading)], -1)
    return jnp.moveaxis(vel, 0, 1)


def obstacle_positions(scene: Scene, t, dt: float):
    """``(n, 2)`` obstacle centres at step ``t`` (inactive ones parked far away, apart)."""
    n = scene.obstacle_pos.shape[0]
    parked = jnp.stack([jnp.full((n,), _PARKED), _PARKED + 3.0 * jnp.arange(n)], -1)
    if scene.obstacle_vel.ndim == 3:  # per-step velocities: the displacement of steps < t
        vel = scene.obstacle_vel
        done = (jnp.arange(vel.shape[0]) < t)[:, None, None]
        moved = dt * jnp.sum(jnp.where(done, vel, 0.0), 0)
        moved = moved + dt * jnp.maximum(t - vel.shape[0], 0) * vel[-1]  # past the end: the last
    else:
        moved = t * dt * scene.obstacle_vel
    return jnp.where(scene.active[:, None], scene.obstacle_pos + moved,
                     parked.astype(scene.obstacle_pos.dtype))


def obstacle_velocities(scene: Scene, t):
    """``(n, 2)`` obstacle velocities during step ``t``."""
    vel = scene.obstacle_vel
    if vel.ndim == 3:
        return vel[jnp.clip(t, 0, vel.shape[0] - 1)]
    return vel


def _mjx_numerics():
    """MJX's own code relies on implicit rank promotion; allow it there, whatever the caller set."""
    return jax.numpy_rank_promotion("allow")


def _place(env: MjxEnv, data, centres):
    """``data`` with the obstacles' mocap positions set and the kinematics recomputed."""
    mjx = _mjx()

    z = jnp.zeros(centres.shape[:-1] + (1,), centres.dtype)
    data = data.replace(mocap_pos=jnp.concatenate([centres, z], -1))
    with _mjx_numerics():
        return mjx.kinematics(env.model, data)


def lidar_scan(env: MjxEnv, data, pose):
    """Casts the lidar from ``pose`` in the placed ``data``.

    Returns:
      ``(points (B, 2), hit (B,) bool, obstacle (B,) int)``: world points, which beams returned,
      and the obstacle index each returning beam hit (``-1`` for none).
    """
    mjx = _mjx()

    cfg = env.cfg
    ang = pose[2] + jnp.asarray(cfg.beam_angles, pose.dtype)
    dirs = jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)
    vec = jnp.concatenate([dirs, jnp.zeros_like(ang)[:, None]], -1)
    pnt = jnp.concatenate([pose[:2], jnp.full((1,), cfg.lidar_height, pose.dtype)])
    with _mjx_numerics():
        dist, geom = jax.vmap(
            lambda v: mjx.ray(env.model, data, pnt, v, bodyexclude=env.robot_body))(vec)
    hit = (dist >= 0) & (dist <= cfg.lidar_range_max)
    dist = jnp.where(hit, dist, 0.0)
    points = pose[None, :2] + dist[:, None] * dirs
    match = jnp.asarray(env.obstacle_geoms)[None, :] == geom[:, None]
    obstacle = jnp.where(hit & match.any(-1), jnp.argmax(match, -1), -1)
    return points, hit, obstacle


def _sensor_pose(pcfg: PerceptionConfig, pose):
    """World pose ``[x, y, heading]`` of the sensor mounted as ``pcfg`` says on the robot at ``pose``."""
    off = jnp.asarray(pcfg.sensor_offset[:2], pose.dtype)
    return jnp.concatenate([pose[:2] + rotation(pose[2]) @ off, pose[2:3] + pcfg.sensor_yaw])


def clearance(robot: Robot, pose, centres, radius: float, active):
    """Exact clearance between the robot polygon at ``pose`` and the discs (``inf`` without any)."""
    q = (centres - pose[None, :2]) @ rotation(pose[2])  # rows R^T (c - p)
    G = jnp.asarray(robot.G, centres.dtype)
    h = jnp.asarray(robot.h, centres.dtype)
    d = polygon_clearance(q, G, h) - radius
    return jnp.min(jnp.where(active, d, jnp.inf))


class Rollout(NamedTuple):
    """One episode (leading axis: steps; with a batch axis in front under ``vmap``)."""

    poses: jax.Array  # (S, 3) pose after each step (row t: at time (t + 1) dt)
    actions: jax.Array  # (S, 2) action executed in each step (zero after a collision)
    clearance: jax.Array  # (S,) exact clearance after each step
    dist_to_goal: jax.Array  # (S,) after each step
    arrived: jax.Array  # (S,) bool, the planner reported arrival at the step's start
    num_points: jax.Array  # (S,) int, lidar returns
    velocity_sq_error: jax.Array  # (S,) sum over perceived obstacle points of |v_hat - v|^2
    velocity_count: jax.Array  # (S,) int, points in that sum (0 without multi-frame perception)


def check_differentiable(planner_cfg: planner_lib.PlannerConfig) -> None:
    """Raises ``ValueError`` unless the planner's PAN loop can be reverse-differentiated."""
    if planner_cfg.pan_early_exit:
        raise ValueError(
            "the planner's PAN loop is a while_loop (pan_early_exit=True), which reverse-mode "
            "autodiff cannot differentiate; set planner.pan_early_exit=false to tune through it"
        )


def rollout(
    params: planner_lib.PlannerParams,
    planner_cfg: planner_lib.PlannerConfig,
    env: MjxEnv,
    scene: Scene,
    path,
    planner_velocities: bool = True,
    remat: bool = True,
    truncation: int = 0,
    stop_on_collision: bool = True,
    multiframe: MultiFrameSpec | None = None,
) -> Rollout:
    """One closed-loop episode of ``env.cfg.steps`` control steps (pure; ``vmap`` over scenes).

    Args:
      params: planner weights and DUNE (differentiable).
      planner_cfg: static planner settings (``receding`` steps of ``env.cfg.dt``).
      env: from :func:`make_env`; scene: one :class:`Scene`; path: the route
        (:func:`mfneupan_jax.planner.make_path` of ``[start, goal]``).
      planner_velocities: hand the planner each point's true obstacle velocity (as
        ``planner=neupan_gtvel`` in IR-SIM); False: single-frame points only. With
        ``multiframe``: hand them to perception in place of its estimates (the oracle
        ``planner=mfneupan_gtvel``); False: estimated from the points (``planner=mfneupan``).
      remat: recompute each step in the backward pass (``jax.checkpoint``) instead of storing
        its intermediates: memory per episode stays at one step's.
      truncation: ``k > 0``: truncated backpropagation through time, the carried simulator and
        planner state is cut from the gradient every ``k`` steps (the loss at step ``t`` sees
        the weights through the last ``<= k`` actions only); ``0``: through the whole episode.
        Closed-loop sensitivities grow with the horizon (a nudge now changes which obstacle
        points the planner sees later), so full-episode gradients can be huge and useless.
      stop_on_collision: once the clearance is below 0 the robot stands still for the rest of
        the episode (IR-SIM's ``stop`` collision mode), so a collision costs the remaining
        progress instead of driving on through the obstacle.
      multiframe: run MfNeuPAN (perception, prediction and the multi-frame set in the loop,
        module docstring) with these settings; ``None``: the single-frame planner.
    """
    mjx = _mjx()

    cfg = env.cfg
    if abs(planner_cfg.step_time - cfg.dt) > 1e-9:
        raise ValueError(f"planner step_time {planner_cfg.step_time} != scene dt {cfg.dt}")
    if multiframe is not None:
        multiframe.validate(planner_cfg, cfg.dt)
    m = env.model
    start = jnp.asarray(cfg.start, jnp.float32)
    goal = jnp.asarray(cfg.goal, jnp.float32)
    data = mjx.make_data(m, impl=_IMPL).replace(qpos=start)
    pstate = planner_lib.init_state(planner_cfg, path, start)
    collided = jnp.zeros((), bool)
    if multiframe is None:
        mf_carry = ()
    else:
        mf_carry = (perception_lib.init_state(multiframe.perception),
                    jax.random.PRNGKey(multiframe.seed))

    def body(carry, t):
        if truncation > 0:
            cut = (t % truncation) == 0
            carry = jax.tree.map(lambda a: jnp.where(cut, jax.lax.stop_gradient(a), a), carry)
        data, pstate, collided, mf_carry = carry
        pose = data.qpos[:3]
        centres = obstacle_positions(scene, t, cfg.dt)
        data = _place(env, data, centres)
        sensor = jax.lax.stop_gradient(
            pose if multiframe is None else _sensor_pose(multiframe.perception, pose))
        points, hit, obstacle = lidar_scan(env, data, sensor)
        vel_t = obstacle_velocities(scene, t)
        vel = jnp.where((obstacle >= 0)[:, None], vel_t[jnp.maximum(obstacle, 0)], 0.0)
        if multiframe is None:
            out = planner_lib.step(
                params, planner_cfg, pstate, pose, jax.lax.stop_gradient(points), hit,
                vel if planner_velocities else None,
            )
            vel_sq, vel_n = jnp.zeros((), points.dtype), jnp.zeros((), jnp.int32)
        else:
            cloud = jnp.where(hit[:, None], (points - sensor[None, :2]) @ rotation(sensor[2]), 0.0)
            per_state, key = mf_carry
            out, per_state, key, _, per = multiframe_lib.mf_planner_step(
                params, planner_cfg, multiframe.perception, multiframe.prediction,
                multiframe.multiframe, per_state, pstate, key, jax.lax.stop_gradient(cloud),
                hit, pose, vel if planner_velocities else None,
            )
            mf_carry = (per_state, key)
            # evaluation only: each perceived point's estimate against its beam's true velocity
            src = jnp.maximum(per.source_index, 0)
            on_obstacle = per.mask & (per.source_index >= 0) & (obstacle[src] >= 0)
            err = jnp.sum((per.velocities - vel[src]) ** 2, -1)
            vel_sq = jnp.sum(jnp.where(on_obstacle, err, 0.0))
            vel_n = jnp.sum(on_obstacle).astype(jnp.int32)
        action = out.action
        if stop_on_collision:
            action = jnp.where(collided, jnp.zeros_like(action), action)
        v, w = action[0], action[1]
        qvel = jnp.stack([v * jnp.cos(pose[2]), v * jnp.sin(pose[2]), w])
        with _mjx_numerics():
            data = mjx.step(m, data.replace(qvel=qvel.astype(data.qvel.dtype)))
        nxt = data.qpos[:3]
        clr = clearance(env.robot, nxt, obstacle_positions(scene, t + 1, cfg.dt),
                        cfg.obstacle_radius, scene.active)
        rec = Rollout(
            poses=nxt,
            actions=action,
            clearance=clr,
            dist_to_goal=jnp.linalg.norm(nxt[:2] - goal),
            arrived=out.arrived,
            num_points=jnp.sum(hit).astype(jnp.int32),
            velocity_sq_error=jax.lax.stop_gradient(vel_sq),
            velocity_count=vel_n,
        )
        return (data, out.state, collided | (clr < 0), mf_carry), rec

    step_fn = jax.checkpoint(body) if remat else body
    _, rec = jax.lax.scan(step_fn, (data, pstate, collided, mf_carry), jnp.arange(cfg.steps))
    return rec


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Weights of :func:`episode_loss` (see the module docstring).

    Success first: a collision costs ``collision_weight`` times the softplus penalty at every
    step from then on (the robot stands still after it), and not arriving costs the distance
    still to go at every step (``progress_weight``); then time (an episode that arrives sooner
    has less distance summed) and ``path_weight`` times the path driven over the route length.
    """

    progress_weight: float = 1.0
    collision_weight: float = 10.0
    control_weight: float = 0.0
    path_weight: float = 0.0
    safe_distance: float = 0.2
    temperature: float = 0.05

    def __post_init__(self):
        if self.temperature <= 0:
            raise ValueError(f"LossConfig.temperature must be > 0, got {self.temperature}")
        for name in ("progress_weight", "collision_weight", "control_weight", "path_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"LossConfig.{name} must be >= 0, got {getattr(self, name)}")


def safe_norm(x, axis: int = -1):
    """``|x|`` along ``axis`` with a finite gradient (0) where ``x = 0`` (``jnp.linalg.norm``'s
    is NaN there, which a ``jnp.where`` around it would turn into NaN gradients elsewhere)."""
    sq = jnp.sum(x * x, axis=axis)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def loss_terms(dist_to_goal, clearance, actions, path_length, route_length: float,
               loss_cfg: LossConfig = LossConfig()):
    """Scalar loss of one episode from its per-step records, and its terms (a dict of scalars).

    ``dist_to_goal``, ``clearance`` ``(S,)`` after each step; ``actions`` ``(S, 2)``;
    ``path_length`` the metres driven; ``route_length`` normalises distances.
    """
    progress = jnp.mean(dist_to_goal) / route_length
    clr = jnp.minimum(clearance, 10.0)  # no obstacle: inf -> a finite, flat value
    tau = loss_cfg.temperature
    collision = jnp.mean(jax.nn.softplus((loss_cfg.safe_distance - clr) / tau) * tau)
    control = jnp.mean(jnp.sum(actions**2, -1))
    path = path_length / route_length
    loss = (loss_cfg.progress_weight * progress + loss_cfg.collision_weight * collision
            + loss_cfg.control_weight * control + loss_cfg.path_weight * path)
    return loss, {"progress": progress, "collision": collision, "control": control, "path": path}


def episode_loss(rec: Rollout, cfg: MjxSceneConfig, loss_cfg: LossConfig = LossConfig()):
    """Scalar loss of one episode and its terms (a dict of scalars; :func:`loss_terms`)."""
    start = jnp.asarray(cfg.start, rec.poses.dtype)[None, :2]
    xy = jnp.concatenate([start, rec.poses[:, :2]], 0)
    path = jnp.sum(safe_norm(jnp.diff(xy, axis=0)))
    return loss_terms(rec.dist_to_goal, rec.clearance, rec.actions, path, cfg.route_length, loss_cfg)


def episode_metrics(rec: Rollout, cfg: MjxSceneConfig) -> dict:
    """Outcome of each episode of a (batched) rollout, as numpy arrays.

    ``success``: the planner reported arrival before any collision; ``collision``: the
    clearance went below 0 before arrival; ``time_s``: time of arrival (``nan`` if none);
    ``min_clearance_m`` over the episode; ``path_m``: length driven until arrival, collision or
    the end of the episode; ``velocity_rmse``: RMS error of perception's point velocities against
    the true ones over the episode (m/s; ``nan`` without multi-frame perception).
    """
    clr = np.asarray(rec.clearance, np.float64)
    arrived = np.asarray(rec.arrived)
    poses = np.asarray(rec.poses, np.float64)
    vel_sq = np.asarray(rec.velocity_sq_error, np.float64)
    vel_n = np.asarray(rec.velocity_count).sum(-1)
    squeeze = clr.ndim == 1
    if squeeze:
        clr, arrived, poses, vel_sq, vel_n = clr[None], arrived[None], poses[None], vel_sq[None], vel_n[None]
    B, S = clr.shape
    col = clr < 0
    first_col = np.where(col.any(1), col.argmax(1), S)  # step whose motion made contact
    first_arr = np.where(arrived.any(1), arrived.argmax(1), S)  # arrived before this step
    success = first_arr <= first_col
    end = np.minimum(first_col + 1, first_arr)  # steps driven
    start = np.broadcast_to(np.asarray(cfg.start, np.float64)[:2], (B, 1, 2))
    seg = np.linalg.norm(np.diff(np.concatenate([start, poses[..., :2]], 1), axis=1), axis=-1)
    steps = np.arange(S)[None, :]
    out = {
        "success": success & (first_arr < S),
        "collision": first_col < first_arr,
        "time_s": np.where(first_arr < S, first_arr * cfg.dt, np.nan),
        "min_clearance_m": np.min(np.where(np.isfinite(clr), clr, np.inf), axis=1),
        "path_m": np.sum(np.where(steps < end[:, None], seg, 0.0), axis=1),
        "velocity_rmse": np.sqrt(np.sum(vel_sq, 1) / np.where(vel_n > 0, vel_n, 1))
        + np.where(vel_n > 0, 0.0, np.nan),
    }
    return {k: v[0] for k, v in out.items()} if squeeze else out
