"""The multi-frame point set (current + history + predicted points) and the MfNeuPAN controller.

Notation
--------
World frame throughout. From one :func:`mfneupan_jax.perception.perceive` frame: current points
``(M, 2)`` with velocities, history points ``(H M, 2)`` (advanced to the current time), static
memory points ``(S, 2)`` (perception step 11, when enabled), coasting movers' points ``(C, 2)``
with velocities (step 12, when enabled); from
:func:`mfneupan_jax.prediction.predict` on the ``S = max_sources`` moving current points nearest
the robot: virtual points ``(S, N, 2)`` for steps ``j = 1..N``.

Multi-frame set (:func:`assemble`), ``P = max_points`` entries padded with a mask: the current
points first (nearest first), then the history and virtual candidates nearest the robot:

* ``weights``: ``w = 1 + weight_beta ||v||`` for moving points (speed above the prediction
  threshold), ``1`` for static ones; virtual points of step ``j`` get ``w weight_decay^j``.
* ``step_index`` (the planner's convention: ``-1`` = every horizon step, ``j`` = only step ``j``):

  - ``union`` (the paper): every point, virtual ones included, constrains every step (``-1``).
  - ``time_indexed``: the virtual point of step ``j`` constrains horizon step ``j`` only
    (``j > horizon`` is dropped); a current point that has virtual points (a prediction source)
    gets ``0``: it constrains the current pose (the planner's clearance check) and no future step,
    where its virtual points stand in for it. Static points, moving points without virtual points
    and history (and memory) points constrain every step.

* ``source``: 0 current, 1 history, 2 virtual, 3 static memory, 4 coasting movers (weighted
  and moved like history points; no calm gate: they are movers).
* ``nrmp``: which entries constrain NRMP; the rest (memory points outside a calm scene, with
  ``memory_guard``; coasting points, with ``coast_guard``) are checked by the planner's guard
  look-ahead only.
* ``reroute``: which entries the planner's grid re-route may count as static (with
  ``reroute_tentative`` off, not the current points of tracks not confirmed yet: a mover's points
  before its track is confirmed are reported at zero velocity).

The planner receives zero point velocities (the motion is in the virtual points) unless
``planner_velocities`` is set; then current, history and coasting points carry their estimated velocity
(the planner moves them by ``t dt v`` at step ``t``), virtual points zero.

:func:`perceive_predict` is the pure perception + prediction + assembly step;
:func:`mf_planner_step` adds the planner step (pure; the MJX rollouts of
:mod:`mfneupan_jax.sim.mjx_env` call it too); :class:`MfNeuPAN` runs that in one jitted call from
raw points only -- the simulator's true velocities never enter it, except through the explicit
``true_velocities`` argument of the oracle ablation (``planner=mfneupan_gtvel``, evaluation only).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from mfneupan_jax import perception as perception_lib
from mfneupan_jax import policies
from mfneupan_jax import prediction as prediction_lib
from mfneupan_jax.config import ConfigError, from_dict
from mfneupan_jax.perception import PerceptionConfig, PerceptionOutput, PerceptionState
from mfneupan_jax.prediction import Prediction, PredictionConfig

__all__ = [
    "MultiFrameConfig",
    "MultiFrameSet",
    "assemble",
    "perceive_predict",
    "memory_calm",
    "mf_planner_step",
    "bench_perception",
    "MfNeuPAN",
    "ShadowPerception",
    "per_input_estimates",
]

logger = logging.getLogger(__name__)

_MODES = ("union", "time_indexed")


@dataclasses.dataclass(frozen=True)
class MultiFrameConfig:
    """Static settings of the multi-frame set.

    Attributes:
      mode: ``union`` or ``time_indexed`` (module docstring).
      use_history: include the history frames (and the static memory, when perception keeps one).
      max_sources: ``S``, moving points (nearest the robot) that get virtual points.
      max_points: ``P``, size of the set (nearest the robot); keep it ``<=`` the planner's
        ``dune_max_num`` so the planner does not decimate it.
      horizon: planner horizon ``T`` (``time_indexed`` drops virtual steps beyond it).
      weight_beta: ``beta`` of ``w = 1 + beta ||v||``.
      weight_decay: per-step factor of virtual point weights.
      planner_velocities: also hand the estimated velocities of current and history points to
        the planner (it then moves them by ``t dt v`` at horizon step ``t``: a time-indexed
        constant-velocity prediction of the points themselves); virtual points get zero. On by
        default: it measured best in IR-SIM (see ``docs/ablations.md``, "Prediction").
      max_input_points: static padded raw input size of :class:`MfNeuPAN` (beyond it the
        points nearest the sensor inside its bands are kept).
      memory_calm_radius, memory_calm_speed: with ``memory_calm_radius > 0`` the static memory's
        points enter the set only while no current or history point faster than
        ``memory_calm_speed`` (m/s) lies within ``memory_calm_radius`` (m) of the robot: among
        movers the memory may hold where a mover stood still, and its points crowd the movers'
        out of the set; in a calm scene it is what the robot has seen of what is behind it.
        0: the memory's points always enter.
      memory_gate: where the calm gate looks: ``"robot"`` (default) within ``memory_calm_radius``
        of the robot, the whole memory in or out; ``"point"``: around each memory point, which
        enters unless such a fast point lies within the radius of it (of the
        ``_GATE_POINTS`` fast points nearest the robot).
      memory_guard: with the calm gate, memory points outside a calm scene still enter the set,
        for the planner's guard only (``MultiFrameSet.nrmp`` False): its escapes back away from
        a mover at up to 1 m/s, blind, and without them backed into static obstacles the memory
        held (``docs/paper_tables.md``, case 4). NRMP still sees them only in a calm scene.
      coast_guard: the coasting movers' points (perception step 12, ``coast_len > 0``) constrain
        the planner's guard look-ahead only (``MultiFrameSet.nrmp`` False), not NRMP: the guard
        then refuses escapes that back into a mover that left the view, while NRMP plans among
        what the robot sees. Off: they constrain both.
      reroute_tentative: the current points of tracks not confirmed yet (perception's
        ``point_tentative``: a cluster seen for fewer than ``min_hits`` frames, reported at zero
        velocity) count as static for the planner's grid re-route (``PlannerConfig.reroute_cells``),
        as every slow point does. Off: the re-route ignores them until their track is confirmed
        (NRMP and the guard still see them).
    """

    mode: str = "union"
    use_history: bool = True
    max_sources: int = 32
    max_points: int = 100
    horizon: int = 10
    weight_beta: float = 0.5
    weight_decay: float = 1.0
    planner_velocities: bool = True
    max_input_points: int = 128
    memory_calm_radius: float = 0.0
    memory_calm_speed: float = 0.3
    memory_gate: str = "robot"
    memory_guard: bool = False
    coast_guard: bool = False
    reroute_tentative: bool = True

    def __post_init__(self):
        if self.memory_gate not in ("robot", "point"):
            raise ValueError(f"MultiFrameConfig.memory_gate must be 'robot' or 'point', got {self.memory_gate!r}")
        if self.memory_guard and self.memory_calm_radius <= 0:
            raise ValueError("MultiFrameConfig.memory_guard needs the calm gate (memory_calm_radius > 0)")
        if self.mode not in _MODES:
            raise ValueError(f"MultiFrameConfig.mode must be one of {_MODES}, got {self.mode!r}")
        for name in ("max_sources", "max_points", "horizon", "max_input_points"):
            if getattr(self, name) < 1:
                raise ValueError(f"MultiFrameConfig.{name} must be >= 1")
        if self.weight_beta < 0 or self.weight_decay <= 0:
            raise ValueError("MultiFrameConfig: weight_beta >= 0 and weight_decay > 0 needed")
        if self.memory_calm_radius < 0 or self.memory_calm_speed < 0:
            raise ValueError("MultiFrameConfig: memory_calm_radius and memory_calm_speed must be >= 0")


class MultiFrameSet(NamedTuple):
    points: jax.Array  # (P, 2) world
    velocities: jax.Array  # (P, 2)
    weights: jax.Array  # (P,)
    step_index: jax.Array  # (P,) int32, -1 every step, j only step j
    mask: jax.Array  # (P,) bool
    source: jax.Array  # (P,) int32: 0 current, 1 history, 2 virtual, 3 static memory, 4 coasting
    nrmp: jax.Array  # (P,) bool: constrains NRMP (False: the guard's look-ahead only)
    reroute: jax.Array  # (P,) bool: the grid re-route may count it as static (when slow)
    num_candidates: jax.Array  # () int32 valid candidates before the nearest-P cap


def _speed(v):
    return jnp.sqrt(jnp.sum(v * v, axis=-1))


_GATE_POINTS = 64  # fast points (nearest the robot) the per-point memory gate checks


def memory_calm(cfg: MultiFrameConfig, per: PerceptionOutput, pose) -> jax.Array:
    """The calm gate of the static memory (its points then enter the set). ``memory_gate =
    "robot"``: ``()`` True when no current or history point faster than ``memory_calm_speed``
    lies within ``memory_calm_radius`` of the robot; ``"point"``: ``(S,)`` True for each memory
    point with no such fast point within the radius of it."""
    pts, vel, msk = [per.points], [per.velocities], [per.mask]
    if per.history_mask.shape[0] > 0:
        pts.append(per.history_points)
        vel.append(per.history_velocities)
        msk.append(per.history_mask)
    pts, vel, msk = jnp.concatenate(pts), jnp.concatenate(vel), jnp.concatenate(msk)
    if cfg.memory_gate == "robot":
        return ~policies.fast_point_near(pose, pts, vel, msk, cfg.memory_calm_radius,
                                         cfg.memory_calm_speed)
    fast = msk & (jnp.sum(vel * vel, axis=-1) > cfg.memory_calm_speed ** 2)
    k = min(_GATE_POINTS, pts.shape[0])
    top, sel = lax.top_k(jnp.where(fast, -jnp.sum((pts - pose[None, :2]) ** 2, axis=-1), -jnp.inf), k)
    d2 = jnp.sum((per.memory_points[:, None, :] - pts[sel][None]) ** 2, axis=-1)  # (S, k)
    return ~jnp.any(jnp.isfinite(top)[None] & (d2 <= cfg.memory_calm_radius ** 2), axis=-1)


def assemble(cfg: MultiFrameConfig, qcfg: PredictionConfig, per: PerceptionOutput,
             pred: Prediction, pose, predicted=None) -> MultiFrameSet:
    """Builds the multi-frame set (module docstring) from one perception output and prediction.

    ``predicted``: optional ``(M,)`` bool, current points with virtual points (``time_indexed``
    gives them step index 0); ``None``: none.
    """
    thr = qcfg.speed_threshold

    def base_weight(v):
        s = _speed(v)
        return jnp.where(s > thr, 1.0 + cfg.weight_beta * s, 1.0)

    pts, vel, msk, w, sidx, src, nrmp, rr = [], [], [], [], [], [], [], []

    def add(source, points, velocities, mask, weight, step=None, for_nrmp=None, for_reroute=None):
        """One source's candidates: step index -1, NRMP and re-route rows unless given."""
        pts.append(points)
        vel.append(velocities)
        msk.append(mask)
        w.append(weight)
        sidx.append(jnp.full(mask.shape, -1, jnp.int32) if step is None else step.astype(jnp.int32))
        src.append(jnp.full(mask.shape, source, jnp.int32))
        nrmp.append(jnp.ones(mask.shape, bool) if for_nrmp is None else for_nrmp)
        rr.append(jnp.ones(mask.shape, bool) if for_reroute is None else for_reroute)

    cur_step = None
    if cfg.mode == "time_indexed" and predicted is not None:
        cur_step = jnp.where(predicted & per.mask, 0, -1)
    add(0, per.points, per.velocities, per.mask, base_weight(per.velocities), step=cur_step,
        for_reroute=None if cfg.reroute_tentative else ~per.point_tentative)
    if cfg.use_history and per.history_mask.shape[0] > 0:
        add(1, per.history_points, per.history_velocities, per.history_mask,
            base_weight(per.history_velocities))
    if cfg.use_history and per.memory_mask.shape[0] > 0:
        mem_mask = mem_nrmp = per.memory_mask
        if cfg.memory_calm_radius > 0:
            mem_nrmp = mem_mask & memory_calm(cfg, per, pose)
            if not cfg.memory_guard:
                mem_mask = mem_nrmp
        add(3, per.memory_points, jnp.zeros_like(per.memory_points), mem_mask,
            jnp.ones(per.memory_mask.shape, jnp.float32), for_nrmp=mem_nrmp)
    if cfg.use_history and per.coast_mask.shape[0] > 0:
        add(4, per.coast_points, per.coast_velocities, per.coast_mask,
            base_weight(per.coast_velocities),
            for_nrmp=jnp.zeros_like(per.coast_mask) if cfg.coast_guard else None)
    S, N = pred.mask.shape
    step = pred.step.reshape(S * N)
    vmask = pred.mask.reshape(S * N)
    vstep = None
    if cfg.mode == "time_indexed":
        vmask = vmask & (step <= cfg.horizon)
        vstep = jnp.where(vmask, step, -1)
    pv = pred.velocities.reshape(S * N, 2)
    add(2, pred.points.reshape(S * N, 2), pv, vmask,
        base_weight(pv) * jnp.power(jnp.float32(cfg.weight_decay), step.astype(jnp.float32)),
        step=vstep)

    pts, vel, msk = jnp.concatenate(pts), jnp.concatenate(vel), jnp.concatenate(msk)
    w, sidx, src = jnp.concatenate(w), jnp.concatenate(sidx), jnp.concatenate(src)
    nrmp, rr = jnp.concatenate(nrmp), jnp.concatenate(rr)
    rel = pts - pose[None, :2]
    d2 = jnp.sum(rel * rel, axis=-1)
    P = min(cfg.max_points, pts.shape[0])
    # current points first (nearest first), then history and virtual points by distance: virtual
    # points of obstacles coming closer must not crowd the measured ones out of the set
    rank = jnp.where(src == 0, -d2 + 1e6, -d2)
    top, sel = lax.top_k(jnp.where(msk, rank, -jnp.inf), P)
    m = jnp.isfinite(top)
    keep = lambda a, fill: jnp.where(m.reshape(m.shape + (1,) * (a.ndim - 1)), a[sel], fill)  # noqa: E731
    out = MultiFrameSet(
        points=keep(pts, 0.0),
        velocities=keep(vel, 0.0),
        weights=keep(w, 0.0),
        step_index=keep(sidx, -1),
        mask=m,
        source=keep(src, -1),
        nrmp=keep(nrmp, False) & m,
        reroute=keep(rr, False) & m,
        num_candidates=jnp.sum(msk.astype(jnp.int32)),
    )
    if P < cfg.max_points:  # fewer candidates than slots: pad
        pad = cfg.max_points - P
        out = MultiFrameSet(
            *[jnp.pad(a, ((0, pad),) + ((0, 0),) * (a.ndim - 1)) for a in out[:-1]],
            num_candidates=out.num_candidates,
        )
    return out


def perceive_predict(pcfg: PerceptionConfig, qcfg: PredictionConfig, mcfg: MultiFrameConfig,
                     state: PerceptionState, key, cloud, cloud_mask, pose, true_velocities=None):
    """Perception, prediction and assembly of one frame (pure; jit with the configs static).

    ``true_velocities`` (``(N, 2)`` per input row, simulation only) replaces the estimated point
    velocities: the oracle ablation of :func:`mfneupan_jax.perception.perceive`.

    Returns:
      ``(new_state, new_key, MultiFrameSet, PerceptionOutput, Prediction)``.
    """
    pose = jnp.asarray(pose, jnp.float32)
    state, per = perception_lib.perceive(pcfg, state, cloud, cloud_mask, pose, true_velocities)
    key, sub = jax.random.split(key)
    speed = _speed(per.velocities)
    moving = per.mask & (speed > qcfg.speed_threshold)
    rel = per.points - pose[None, :2]
    S = min(mcfg.max_sources, per.points.shape[0])
    top, sel = lax.top_k(jnp.where(moving, -jnp.sum(rel * rel, axis=-1), -jnp.inf), S)
    pred = prediction_lib.predict(qcfg, sub, per.points[sel], per.velocities[sel], jnp.isfinite(top))
    has_virtual = jnp.isfinite(top) & jnp.any(pred.mask, axis=1)
    predicted = jnp.zeros(per.mask.shape, bool).at[sel].max(has_virtual)
    mf = assemble(mcfg, qcfg, per, pred, pose, predicted)
    return state, key, mf, per, pred


_perceive_predict_jit = jax.jit(perceive_predict, static_argnums=(0, 1, 2))


def bench_perception(
    repeats: int = 200,
    warmup: int = 1,
    *,
    pcfg: PerceptionConfig | None = None,
    qcfg: PredictionConfig | None = None,
    mcfg: MultiFrameConfig | None = None,
    kind: str | None = None,
    num_points: int | None = None,
    seed: int = 0,
) -> dict:
    """Latency of one jitted perception + prediction + assembly frame, in ms.

    ``kind="scan"``: a 100-beam 180-degree 2-D scan of moving circles; ``kind="cloud"``: a
    ``num_points`` (default 20,000) 3-D cloud (walls, a floor, moving boxes), default configs
    (the cloud with ``max_points=256``). Call with the single-thread XLA flags set before jax is
    imported. Returns wall-clock ``{"median", "p95"}`` and the process CPU time
    ``{"cpu_median", "cpu_p95"}`` (less sensitive to other processes sharing the cores) over
    ``repeats`` frames after ``warmup`` (compiling) calls. With ``kind=None``:
    ``{"perception_ms": <scan>, "perception_3d_ms": <cloud>}`` (``eval/bench_latency.py`` keys).
    """
    if kind is None:
        kw = dict(pcfg=pcfg, qcfg=qcfg, mcfg=mcfg, num_points=num_points, seed=seed)
        return {"perception_ms": bench_perception(repeats, warmup, kind="scan", **kw),
                "perception_3d_ms": bench_perception(repeats, warmup, kind="cloud", **kw)}
    frames = int(repeats)
    rng = np.random.default_rng(seed)
    qcfg = qcfg or PredictionConfig()
    mcfg = mcfg or MultiFrameConfig()
    dt = 0.1
    if kind == "scan":
        pcfg = pcfg or PerceptionConfig()
        n = num_points or 100
        angles = np.linspace(-np.pi / 2, np.pi / 2, n)
        centres = rng.uniform([2, -6], [9, 6], (6, 2))
        vels = rng.uniform(-1, 1, (6, 2))

        def frame(t):
            c = centres + t * dt * vels
            d = np.stack([np.cos(angles), np.sin(angles)], 1)
            proj = d @ c.T  # (n, 6)
            disc = proj**2 - (np.sum(c**2, 1)[None] - 0.5**2)
            r = np.where(disc > 0, proj - np.sqrt(np.maximum(disc, 0)), np.inf)
            r = np.where(r > 0, r, np.inf).min(1)
            pts, m = perception_lib.scan_to_points(np.minimum(r, 10.0), angles, 10.0)
            return pts, m
    elif kind == "cloud":
        pcfg = pcfg or PerceptionConfig(max_points=256, voxel_size=0.1)
        n = num_points or 20_000

        def frame(t):
            k = n // 4
            wall = np.stack([rng.uniform(-10, 10, k), np.full(k, 6.0), rng.uniform(0, 2.5, k)], 1)
            floor = np.stack([rng.uniform(0, 15, k), rng.uniform(-8, 8, k), rng.normal(0, 0.02, k)], 1)
            boxes = rng.uniform(-0.4, 0.4, (n - 2 * k, 3)) + np.array([4.0 + 0.1 * t, -1.0, 0.8])
            boxes[::2, :2] += np.array([2.0, 3.0 - 0.1 * t])
            return np.concatenate([wall, floor, boxes]).astype(np.float32), np.ones(n, bool)
    else:
        raise ValueError(f"kind must be 'scan' or 'cloud', got {kind!r}")

    state = perception_lib.init_state(pcfg)
    key = jax.random.PRNGKey(seed)
    frames_np = [frame(t) for t in range(min(frames, 50))]
    inputs = [(jnp.asarray(p), jnp.asarray(m)) for p, m in frames_np]
    pose = jnp.zeros((3,), jnp.float32)
    for _ in range(max(int(warmup), 1)):
        jax.block_until_ready(_perceive_predict_jit(pcfg, qcfg, mcfg, state, key, *inputs[0], pose))
    ts, cpu = [], []
    for t in range(frames):
        p, m = inputs[t % len(inputs)]
        t0, c0 = time.perf_counter(), time.process_time()
        state, key, mf, _, _ = _perceive_predict_jit(pcfg, qcfg, mcfg, state, key, p, m, pose)
        jax.block_until_ready(mf)
        ts.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    a, c = np.asarray(ts), np.asarray(cpu)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "cpu_median": float(np.median(c)), "cpu_p95": float(np.percentile(c, 95))}


# ----------------------------------------------------------------------------- controller


def mf_planner_step(pparams, plcfg, pcfg: PerceptionConfig, qcfg: PredictionConfig,
                    mcfg: MultiFrameConfig, pstate: PerceptionState, plstate, key, cloud, cmask,
                    pose, true_velocities=None):
    """One MfNeuPAN control step from raw points (pure; jit with the configs static).

    Perception, prediction and assembly (:func:`perceive_predict`), then
    :func:`mfneupan_jax.planner.step` on the multi-frame set.

    Args:
      pparams: :class:`mfneupan_jax.planner.PlannerParams`; plcfg: its ``PlannerConfig``.
      pcfg, qcfg, mcfg: perception, prediction and multi-frame configs.
      pstate: :class:`PerceptionState`; plstate: ``PlannerState``; key: prediction key.
      cloud, cmask: sensor-frame points ``(N, 2 | 3)`` and their mask; pose: ``(3,)`` world.
      true_velocities: the oracle ablation's per-row velocities (simulation only), or ``None``.

    Returns:
      ``(PlannerOutput, new PerceptionState, new key, MultiFrameSet, PerceptionOutput)``.

    Only the planner is differentiable: perception sees the pose through ``stop_gradient`` (its
    DBSCAN and association loops are ``while_loop`` loops, and the points are measurements), so
    ``jax.grad`` of a closed loop flows through the planner's use of the pose and its weights.
    """
    from mfneupan_jax import planner as planner_lib  # noqa: PLC0415

    pstate, key, mf, per, _ = perceive_predict(pcfg, qcfg, mcfg, pstate, key, cloud, cmask,
                                               lax.stop_gradient(pose), true_velocities)
    # virtual points already sit at future positions: the planner does not move them again
    vel = jnp.where((mf.source == 2)[:, None], 0.0, mf.velocities) if mcfg.planner_velocities else None
    out = planner_lib.step(pparams, plcfg, plstate, pose, mf.points, mf.mask, vel, mf.weights,
                           mf.step_index, nrmp_mask=mf.nrmp, reroute_mask=mf.reroute)
    return out, pstate, key, mf, per


def _mf_planner_step(leaves, treedef, *args):
    # flat params: see planner._step_flat_jit
    return mf_planner_step(jax.tree.unflatten(treedef, leaves), *args)


_mf_planner_step_jit = jax.jit(_mf_planner_step, static_argnums=(1, 2, 3, 4, 5))


def _world_to_sensor(cfg: PerceptionConfig, pose, pts) -> np.ndarray:
    """``(N, 2)`` world-frame points -> the sensor frame of ``cfg``'s mount at ``pose`` (float32)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    rel = pts.astype(np.float64) - pose[None, :2]
    pts = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], 1)
    off = np.asarray(cfg.sensor_offset[:2], np.float64)
    if np.any(off != 0) or cfg.sensor_yaw != 0:
        cy, sy = np.cos(cfg.sensor_yaw), np.sin(cfg.sensor_yaw)
        rel = pts - off[None]
        pts = np.stack([cy * rel[:, 0] + sy * rel[:, 1], -sy * rel[:, 0] + cy * rel[:, 1]], 1)
    return pts.astype(np.float32)


def _pad_input(cfg: PerceptionConfig, max_n: int, points, mask, pose, frame: str):
    """Validates raw input, moves world-frame points to the sensor frame and pads to ``max_n``.

    Beyond ``max_n`` the points nearest the sensor among those inside its range (and, for 3-D
    clouds, height) band are kept (:func:`perception.pad_points`). Returns
    ``(points (max_n, D), mask (max_n,), n_dropped, rows kept)``.
    """
    pts = np.asarray(points, np.float32)
    if pts.ndim == 1 and pts.size == 0:
        pts = pts.reshape(0, 2)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise ValueError(f"points must have shape (N, 2) or (N, 3), got {pts.shape}")
    if frame == "world":
        if pts.shape[1] != 2:
            raise ValueError("world-frame input must be 2-D points (N, 2)")
        pts = _world_to_sensor(cfg, pose, pts)
    with np.errstate(invalid="ignore"):
        r = np.hypot(pts[:, 0], pts[:, 1])
        eligible = (r >= cfg.range_min) & (r <= cfg.range_max)
        if pts.shape[1] == 3:
            z = pts[:, 2] + cfg.sensor_offset[2]
            eligible &= (z >= cfg.height_min) & (z <= cfg.height_max)
    return perception_lib.pad_points(pts, max_n, mask, eligible=eligible, return_rows=True)


_perceive_jit = jax.jit(perception_lib.perceive, static_argnums=0)


class ShadowPerception:
    """A second perception that watches the same scans as a planner without steering it.

    Evaluation only: ``run_irsim``'s ``shadow_perception`` scores several perception settings on
    identical inputs (the driving planner's scans and poses), which compares trackers without the
    closed loop's chaos (a different estimate changes the path and so every later scan).
    """

    def __init__(self, cfg: PerceptionConfig, max_input_points: int):
        self.cfg = cfg
        self.max_input_points = int(max_input_points)
        self.reset()

    def reset(self) -> None:
        self.state = perception_lib.init_state(self.cfg)

    def observe(self, pose, points):
        """``points (N, 2)`` world frame -> ``(velocity (N, 2), track id (N,))`` per input point."""
        pose = _check_pose(pose)
        pts_w = np.asarray(points, np.float64).reshape(-1, 2)
        pts, m, _, _ = _pad_input(self.cfg, self.max_input_points, pts_w, None, pose, "world")
        self.state, out = _perceive_jit(self.cfg, self.state, pts, m, np.asarray(pose, np.float32))
        out = jax.tree.map(np.asarray, out)
        diag = {"points": out.points[out.mask], "point_velocities": out.velocities[out.mask],
                "point_track_ids": out.point_track_id[out.mask]}
        return per_input_estimates(diag, pts_w.shape[0], pts_w)


def _check_pose(pose) -> np.ndarray:
    p = np.asarray(pose, np.float64).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"pose must be 3 finite values [x, y, theta], got {pose!r}")
    return p


class MfNeuPAN:
    """Perception + prediction + the core planner, from raw points (numpy in, stateful).

    Args:
      planner: a :class:`mfneupan_jax.planner.Planner` (its params, config, path and state are
        used; its state is advanced by :meth:`step`).
      perception, prediction, multiframe: static configs.
      seed: seed of the prediction key.
    """

    def __init__(self, planner, perception: PerceptionConfig = PerceptionConfig(),
                 prediction: PredictionConfig = PredictionConfig(),
                 multiframe: MultiFrameConfig | None = None, seed: int = 0):
        self.planner = planner
        self.perception_cfg = perception
        self.prediction_cfg = prediction
        if multiframe is None:
            multiframe = MultiFrameConfig(
                horizon=planner.cfg.receding, max_points=min(100, planner.cfg.dune_max_num)
            )
        if multiframe.horizon != planner.cfg.receding:
            raise ValueError(
                f"multiframe.horizon={multiframe.horizon} differs from the planner's receding="
                f"{planner.cfg.receding}"
            )
        if abs(perception.dt - planner.cfg.step_time) > 1e-9 or abs(prediction.dt - planner.cfg.step_time) > 1e-9:
            raise ValueError("perception.dt and prediction.dt must equal the planner's step_time")
        if multiframe.coast_guard and perception.coast_len <= 0:
            raise ValueError("multiframe.coast_guard needs coasting movers (perception.coast_len > 0)")
        self.multiframe_cfg = multiframe
        self.seed = int(seed)
        self.reset_perception()

    @classmethod
    def from_dict(cls, planner_cfg: Mapping[str, Any], robot_cfg: Mapping[str, Any] | None = None,
                  checkpoint=None) -> "MfNeuPAN":
        """From a resolved ``planner=mfneupan`` group: the planner keys plus ``perception``,
        ``prediction``, ``multiframe`` mappings and an optional ``seed`` (strict keys). The
        planner's ``guard_unseen_fov_half_angle``, ``guard_unseen_fov_range`` and
        ``guard_unseen_sensor`` default to the perception config's view and mount."""
        from mfneupan_jax.planner import Planner  # noqa: PLC0415

        d = dict(planner_cfg)
        per = from_dict(PerceptionConfig, d.pop("perception", None))
        pred_d = dict(d.pop("prediction", None) or {})
        preset = pred_d.pop("preset", None)
        if preset is not None:
            if preset not in prediction_lib.GMM_PRESETS:
                raise ConfigError(f"prediction.preset: unknown {preset!r}")
            pred_d = {**prediction_lib.GMM_PRESETS[preset], **pred_d}
        pred = from_dict(PredictionConfig, pred_d)
        mf_d = dict(d.pop("multiframe", None) or {})
        seed = int(d.pop("seed", 0))
        # the guard's unseen margin uses the sensor's view as perception knows it
        d.setdefault("guard_unseen_fov_half_angle", per.fov_half_angle)
        d.setdefault("guard_unseen_fov_range", per.fov_range)
        d.setdefault("guard_unseen_sensor", (*per.sensor_offset[:2], per.sensor_yaw))
        planner = Planner.from_dict(d, robot_cfg, checkpoint=checkpoint)
        mf_d.setdefault("horizon", planner.cfg.receding)
        mf_d.setdefault("max_points", min(100, planner.cfg.dune_max_num))
        mf = from_dict(MultiFrameConfig, mf_d)
        return cls(planner, per, pred, mf, seed=seed)

    def reset_perception(self, seed: int | None = None) -> None:
        """Forgets tracks and history; restarts the prediction key."""
        if seed is not None:
            self.seed = int(seed)
        self.perception_state = perception_lib.init_state(self.perception_cfg)
        self.key = jax.random.PRNGKey(self.seed)
        self.n_subsampled_total = 0

    def set_path(self, waypoints, curve_style: str = "line", min_radius: float = 4.0, pose=None):
        self.planner.set_path(waypoints, curve_style=curve_style, min_radius=min_radius, pose=pose)

    def reset(self, pose, seed: int | None = None) -> None:
        """Restarts the planner at ``pose`` and forgets tracks and history."""
        self.planner.reset(_check_pose(pose))
        self.reset_perception(seed)

    def step(self, pose, points, mask=None, frame: str = "world", true_velocities=None):
        """One control step from raw points.

        Args:
          pose: ``(3,)`` world pose.
          points: ``(N, 2)`` or ``(N, 3)`` points (``N`` may be 0); non-finite rows are dropped
            (and counted).
          mask: optional ``(N,)`` bool.
          frame: ``"world"`` (2-D only) or ``"sensor"`` (the perception config's sensor mount).
          true_velocities: optional ``(N, 2)`` world-frame velocities of the points, for the
            oracle ablation in simulation only (:func:`perceive_predict`); ``None`` (the planner
            proper) estimates them from the points.

        Returns:
          ``(PlannerOutput, diagnostics)``; diagnostics hold numpy arrays: the perceived points
          and their estimated velocities and track ids, track states, counters, the multi-frame
          set and its size.

        Raises:
          ValueError: bad pose, shape or frame, or no path set.
        """
        pose = _check_pose(pose)
        if self.planner.path is None:
            raise ValueError("set_path() must be called before step()")
        if frame not in ("world", "sensor"):
            raise ValueError(f"frame must be 'world' or 'sensor', got {frame!r}")
        pts, m, n_sub, rows = _pad_input(self.perception_cfg, self.multiframe_cfg.max_input_points,
                                         points, mask, pose, frame)
        tv = None
        if true_velocities is not None:
            n_in = np.asarray(points, np.float32).reshape(-1, pts.shape[1]).shape[0]
            tv_in = np.asarray(true_velocities, np.float32)
            if tv_in.size == 0 and n_in == 0:
                tv_in = tv_in.reshape(0, 2)
            if tv_in.shape != (n_in, 2):
                raise ValueError(f"true_velocities must have shape ({n_in}, 2), got {tv_in.shape}")
            # the same rows as the points
            tv, _, _ = perception_lib.pad_points(tv_in[rows], self.multiframe_cfg.max_input_points)
        self.n_subsampled_total += n_sub
        if self.planner.state is None:
            self.planner.reset(pose)
        out, self.perception_state, self.key, mf, per = _mf_planner_step_jit(
            *self.planner.flat_params, self.planner.cfg, self.perception_cfg, self.prediction_cfg,
            self.multiframe_cfg, self.perception_state, self.planner.state, self.key,
            np.asarray(pts), np.asarray(m), np.asarray(pose, np.float32), tv,
        )
        self.planner.state = out.state
        per_np = jax.tree.map(np.asarray, per)
        mf_np = jax.tree.map(np.asarray, mf)
        diag = {
            "points": per_np.points[per_np.mask],
            "point_velocities": per_np.velocities[per_np.mask],
            "point_track_ids": per_np.point_track_id[per_np.mask],
            "source_index": per_np.source_index[per_np.mask],
            "track_positions": per_np.track_positions[per_np.track_alive],
            "track_velocities": per_np.track_velocities[per_np.track_alive],
            "track_ids": per_np.track_ids[per_np.track_alive],
            "counters": {k: int(v) for k, v in per_np.counters._asdict().items()},
            "n_subsampled_input": int(n_sub),
            "multiframe_points": mf_np.points[mf_np.mask],
            "multiframe_source": mf_np.source[mf_np.mask],
            "multiframe_candidates": int(mf_np.num_candidates),
            "n_history": int(per_np.history_mask.sum()),
            "n_memory": int(per_np.memory_mask.sum()),
            "n_coast": int(per_np.coast_mask.sum()),
        }
        return out, diag


def per_input_estimates(diag, n: int, world_points):
    """Velocity estimate and track id for each of ``n`` input points: those of the nearest
    perceived point (the voxel filter merges near-duplicates; evaluation only)."""
    vel = np.zeros((n, 2))
    ids = np.full((n,), -1, int)
    P = diag["points"]
    if n == 0 or P.shape[0] == 0:
        return vel, ids
    d = np.sum((world_points[:, None, :] - P[None, :, :]) ** 2, axis=-1)
    j = np.argmin(d, axis=1)
    return diag["point_velocities"][j].astype(np.float64), diag["point_track_ids"][j].astype(int)
