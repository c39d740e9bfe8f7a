"""DUNE: the point -> latent distance feature (LDF) network, its dual labels and its training.

Notation
--------
Frames: all points here are in the *robot frame* (origin at the robot's reference point, x axis
along the heading). The planner transforms world points into this frame at every nominal pose.

Shapes: ``points: (..., 2)``, ``G: (E, 2)`` unit outward edge normals, ``h: (E,)`` offsets of the
robot polygon ``{p : G p <= h}``; ``mu: (..., E)``; distances ``(...,)``.

Dual problem. For a point ``p`` the Euclidean distance to the polygon is, by Lagrange duality,

    dist(p) = max_mu  mu^T (G p - h)   s.t.  ||G^T mu||_2 <= 1,  mu >= 0.

For ``p`` outside the polygon the maximiser comes from the nearest feature: ``mu = e_k`` when the
nearest point lies inside edge ``k``, and ``mu = a e_i + b e_j`` (``a, b >= 0``, ``G^T mu`` the
unit direction from vertex ``v`` to ``p``) when it is the vertex ``v`` between edges ``i`` and
``j``; both give ``||G^T mu|| = 1``. Inside the polygon the optimum is 0 at ``mu = 0``.
:func:`dual_labels` evaluates all these candidates in closed form and keeps the best.

Weak duality. *Any* feasible ``mu`` gives ``mu^T (G p - h) <= dist(p)``: for ``q`` in the polygon,
``mu^T (G p - h) = (G^T mu)^T (p - q) + mu^T (G q - h) <= ||G^T mu|| ||p - q|| <= ||p - q||``.
DUNE's raw output is made non-negative (ReLU) and then divided by ``||G^T mu||`` (``normalize =
"unit"``, the optimal mu of an outside point has exactly this norm) or by ``max(1, ||G^T mu||)``
(``"clip"``), so :func:`dune_distance` is always a lower bound of the true distance (the safe
side), whatever the weights.

LDF for the planner. With the robot at pose ``(x, y, th)``, ``R = R(th)`` and world point ``o``,
``lambda = -R G^T mu`` and the distance estimate is ``lambda^T (t - o) - mu^T h`` with ``t = [x, y]``.

Training loss (NeuPAN's): for labels ``(mu*, d*)`` from :func:`dual_labels` and a random rotation
``R`` per point, the mean of
``w_mu ||mu - mu*||^2 + w_d (d - d*)^2 + w_lam ||lam - lam*||^2 + w_o (lam^T Rp + mu^T h - lam*^T Rp - mu*^T h)^2``
with ``lam = -R G^T mu``, minimised by Adam with a cosine-decayed rate.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import pathlib
import time
from typing import Any, Callable

import flax
import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from .config import to_dict
from .robot import Robot, make_robot, point_polygon_distance

__all__ = [
    "DuneConfig",
    "DuneTrainConfig",
    "DuneParams",
    "DEFAULT_CHECKPOINT",
    "init_dune",
    "dune_mu",
    "polygon_clearance",
    "dune_distance",
    "dual_labels",
    "sample_points",
    "dune_loss",
    "train_dune",
    "evaluate_dune",
    "save_dune",
    "load_dune",
]

logger = logging.getLogger(__name__)

DEFAULT_CHECKPOINT: pathlib.Path = pathlib.Path(__file__).resolve().parent / "checkpoints" / "diff_default"
_WEIGHTS_FILE = "params.msgpack"
_META_FILE = "meta.json"
TRAIN_COMMAND = "python train/train_dune.py"
_OVERESTIMATE_TOL = 1e-5


@dataclasses.dataclass(frozen=True)
class DuneConfig:
    """Network architecture (hashable: it is static data of :class:`DuneParams`).

    Attributes:
      hidden: width of the hidden layers.
      depth: number of hidden layers.
      activation: ``"tanh"``, ``"relu"``, ``"gelu"`` or ``"alternate"`` (tanh, relu, tanh, ...).
      layer_norm: LayerNorm before each hidden activation.
      features: ``"position"`` (the input is ``p / input_scale``) or ``"margins"`` (also the
        edge margins ``(G p - h) / input_scale``, cheap and linear in ``p``).
      input_scale: metres that map to 1 at the input.
      normalize: ``"unit"`` divides mu by ``||G^T mu||`` (the optimal norm outside the robot),
        ``"clip"`` by ``max(1, ||G^T mu||)``; both keep mu dual feasible.
      out_bias: initial bias of the output layer (positive: no dead output ReLU at the start).
    """

    hidden: int = 32
    depth: int = 5
    activation: str = "tanh"
    layer_norm: bool = True
    features: str = "margins"
    input_scale: float = 10.0
    normalize: str = "unit"
    out_bias: float = 0.5

    def __post_init__(self):
        if self.hidden < 1 or self.depth < 1:
            raise ValueError(f"hidden and depth must be >= 1, got {self.hidden}, {self.depth}")
        if self.activation not in ("tanh", "relu", "gelu", "alternate"):
            raise ValueError(f"unknown activation {self.activation!r}")
        if self.features not in ("position", "margins"):
            raise ValueError(f"unknown features {self.features!r}")
        if self.normalize not in ("unit", "clip"):
            raise ValueError(f"unknown normalize {self.normalize!r}")
        if not self.input_scale > 0:
            raise ValueError(f"input_scale must be positive, got {self.input_scale}")


@dataclasses.dataclass(frozen=True)
class DuneTrainConfig:
    """Training data and optimiser settings; a run is reproducible from these and ``seed``.

    Attributes:
      num_points: training points (all outside the robot).
      sample_range: half-width (m) of the uniform sampling square ``[-r, r]^2``.
      near_fraction: share of the points sampled instead within ``near_range`` metres of the robot
        (uniform in the distance band, then in the direction), which is where accuracy matters.
      near_range: metres from the robot for the dense share.
      near_power: the dense share's distance is ``near_range * u ** near_power`` for uniform
        ``u``; above 1 concentrates points at the boundary, where ``mu`` turns fastest.
      steps: optimiser steps.
      batch_size: points per step; ``0`` or ``>= num_points`` means full batch.
      lr: initial Adam learning rate.
      lr_final_fraction: the rate decays (cosine) to ``lr * lr_final_fraction``.
      warmup_steps: linear warm-up steps.
      w_mu, w_dist, w_lam, w_obj: weights of the four loss terms.
      seed: seeds the data, the initial weights and the batches.
      val_points: uniform validation points in ``[-sample_range, sample_range]^2`` (those
        outside the robot count), drawn by numpy from ``val_seed`` (see :func:`evaluate_dune`).
      log_every: steps between progress callbacks (one jitted ``lax.scan`` chunk).
    """

    num_points: int = 50_000
    sample_range: float = 10.0
    near_fraction: float = 0.3
    near_range: float = 3.0
    near_power: float = 1.0
    steps: int = 6000
    batch_size: int = 2048
    lr: float = 5e-3
    lr_final_fraction: float = 1e-3
    warmup_steps: int = 100
    w_mu: float = 1.0
    w_dist: float = 1.0
    w_lam: float = 1.0
    w_obj: float = 1.0
    seed: int = 0
    val_points: int = 20_000
    val_seed: int = 0
    log_every: int = 500


class _MLP(nnx.Module):
    def __init__(self, in_dim: int, out_dim: int, cfg: DuneConfig, rngs: nnx.Rngs):
        dims = [in_dim] + [cfg.hidden] * cfg.depth
        self.layers = nnx.List(
            [nnx.Linear(a, b, rngs=rngs) for a, b in zip(dims[:-1], dims[1:])]
        )
        self.norms = nnx.List(
            [nnx.LayerNorm(cfg.hidden, rngs=rngs) for _ in range(cfg.depth)] if cfg.layer_norm else []
        )
        # A positive output bias starts every mu component active (no dead ReLU at init).
        self.out = nnx.Linear(
            cfg.hidden, out_dim, bias_init=nnx.initializers.constant(cfg.out_bias), rngs=rngs
        )
        self.activation = cfg.activation

    def __call__(self, x):
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if len(self.norms):
                x = self.norms[i](x)
            act = self.activation
            if act == "alternate":
                act = "tanh" if i % 2 == 0 else "relu"
            x = {"tanh": jnp.tanh, "relu": jax.nn.relu, "gelu": jax.nn.gelu}[act](x)
        return self.out(x)


@flax.struct.dataclass
class DuneParams:
    """DUNE weights and the robot polygon they were trained for (a pytree).

    Attributes:
      state: the network's ``nnx.State`` (the differentiable leaves).
      G: ``(E, 2)`` outward unit normals; h: ``(E,)`` offsets.
      graphdef: the network structure (static, hashable).
      cfg: the architecture (static).
    """

    state: Any
    G: jax.Array
    h: jax.Array
    graphdef: Any = flax.struct.field(pytree_node=False)
    cfg: DuneConfig = flax.struct.field(pytree_node=False)


def _in_dim(cfg: DuneConfig, num_edges: int) -> int:
    return 2 + (num_edges if cfg.features == "margins" else 0)


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _init_state(in_dim: int, out_dim: int, cfg: DuneConfig, key):
    # Jitted: eager construction dispatches (and compiles) every initialiser op separately.
    return nnx.split(_MLP(in_dim, out_dim, cfg, rngs=nnx.Rngs(params=key)))[1]


def _abstract(in_dim: int, out_dim: int, cfg: DuneConfig):
    """The network's graphdef and abstract state, without computing any weights."""
    return nnx.split(nnx.eval_shape(lambda: _MLP(in_dim, out_dim, cfg, rngs=nnx.Rngs(params=0))))


def init_dune(robot: Robot, cfg: DuneConfig = DuneConfig(), key: jax.Array | None = None) -> DuneParams:
    """Freshly initialised DUNE for ``robot`` (``key`` defaults to ``PRNGKey(0)``)."""
    if key is None:
        key = jax.random.PRNGKey(0)
    E = robot.num_edges
    graphdef, _ = _abstract(_in_dim(cfg, E), E, cfg)
    return DuneParams(
        state=_init_state(_in_dim(cfg, E), E, cfg, key),
        G=jnp.asarray(robot.G, jnp.float32),
        h=jnp.asarray(robot.h, jnp.float32),
        graphdef=graphdef,
        cfg=cfg,
    )


def _margins(points, G, h):
    """``G p - h`` for ``points: (..., 2)`` -> ``(..., E)`` (explicit broadcasting)."""
    return points @ G.T - h.reshape((1,) * (points.ndim - 1) + h.shape)


def _features(params: DuneParams, points):
    scale = params.cfg.input_scale
    x = points / scale
    if params.cfg.features == "margins":
        margins = _margins(points, params.G, params.h)
        x = jnp.concatenate([x, margins / scale], axis=-1)
    return x


def _raw_output(params: DuneParams, points):
    """Pre-activation network output ``z: (M, E)`` for flat ``points: (M, 2)``."""
    model = nnx.merge(params.graphdef, params.state)
    return model(_features(params, points))


def _feasible(params: DuneParams, z, normalize: str | None = None):
    """``relu(z)`` scaled onto the dual-feasible set (see ``DuneConfig.normalize``)."""
    normalize = params.cfg.normalize if normalize is None else normalize
    mu = jax.nn.relu(z)
    norm = jnp.linalg.norm(mu @ params.G, axis=-1, keepdims=True)
    if normalize == "unit":
        return mu / jnp.maximum(norm, 1e-6)
    return mu / jnp.maximum(norm, 1.0)


def dune_mu(params: DuneParams, points) -> jax.Array:
    """Dual-feasible latent features ``mu: (..., E)`` of robot-frame ``points: (..., 2)``.

    ``mu >= 0`` and ``||G^T mu||_2 <= 1`` hold exactly (up to rounding) for any weights. Pure and
    jittable; any leading shape.
    """
    points = jnp.asarray(points)
    lead = points.shape[:-1]
    mu = _feasible(params, _raw_output(params, points.reshape(-1, 2)))
    return mu.reshape(lead + (mu.shape[-1],))


def dune_distance(params: DuneParams, points) -> jax.Array:
    """Distance estimate ``mu^T (G p - h)``: ``(...,)``, a lower bound of the true distance."""
    points = jnp.asarray(points)
    mu = dune_mu(params, points)
    margins = _margins(points, params.G, params.h)
    return jnp.sum(mu * margins, axis=-1)


def _dual_candidates(points, G, h):
    """Values of the closed-form dual candidates of :func:`dual_labels` for ``points: (..., 2)``.

    Returns ``edge_val = G p - h: (..., E)``, ``vert_val: (..., E)`` (``||p - v_j||`` where
    ``(p - v_j) / ||p - v_j||`` is a non-negative combination ``a G_{j-1} + b G_j``, else
    ``-inf``) and the coefficients ``a, b: (..., E)``.
    """
    G_prev = jnp.roll(G, 1, axis=0)
    h_prev = jnp.roll(h, 1)
    # Vertex j = intersection of edge lines j-1 and j: solve [G_{j-1}; G_j] v = [h_{j-1}; h_j].
    det = G_prev[:, 0] * G[:, 1] - G_prev[:, 1] * G[:, 0]  # > 0 for a convex CCW polygon
    vx = (h_prev * G[:, 1] - G_prev[:, 1] * h) / det
    vy = (G_prev[:, 0] * h - h_prev * G[:, 0]) / det
    verts = jnp.stack([vx, vy], axis=-1)  # (E, 2)
    lead = (1,) * (points.ndim - 1)
    row = lambda x: x.reshape(lead + x.shape)  # noqa: E731  explicit broadcast over the batch

    edge_val = points @ G.T - row(h)  # (..., E)

    diff = points[..., None, :] - row(verts)  # (..., E, 2)
    r = jnp.linalg.norm(diff, axis=-1)  # (..., E)
    u = diff / jnp.maximum(r, 1e-12)[..., None]
    # u = a G_{j-1} + b G_j  (Cramer's rule on the 2x2 system with columns G_{j-1}, G_j).
    a = (u[..., 0] * row(G[:, 1]) - u[..., 1] * row(G[:, 0])) / row(det)
    b = (row(G_prev[:, 0]) * u[..., 1] - row(G_prev[:, 1]) * u[..., 0]) / row(det)
    vert_ok = (a >= 0) & (b >= 0) & (r > 0)
    vert_val = jnp.where(vert_ok, r, -jnp.inf)
    return edge_val, vert_val, a, b


def polygon_clearance(points, G, h) -> jax.Array:
    """Exact signed clearance of robot-frame ``points: (..., 2)`` to the polygon ``G p <= h``.

    The Euclidean distance outside the polygon and ``max_k (G_k p - h_k)`` (minus the depth to
    the nearest edge line) inside: the optimum of :func:`dual_labels` without its ``mu = 0``
    candidate. Cheap (``O(E)`` per point, no network): the planner ranks points with it before
    running DUNE on the nearest ones.
    """
    points = jnp.asarray(points)
    G = jnp.asarray(G, points.dtype)
    h = jnp.asarray(h, points.dtype)
    edge_val, vert_val, _, _ = _dual_candidates(points, G, h)
    return jnp.maximum(jnp.max(edge_val, axis=-1), jnp.max(vert_val, axis=-1))


def dual_labels(points, G, h) -> tuple[jax.Array, jax.Array]:
    """Exact dual solution for a batch of points, in closed form (jittable).

    Candidates: ``mu = 0`` (value 0), ``mu = e_k`` for each edge (value ``G_k p - h_k``) and, for
    each vertex ``v_j`` shared by edges ``j-1`` and ``j``, the non-negative combination of
    ``G_{j-1}, G_j`` equal to ``(p - v_j) / ||p - v_j||`` (value ``||p - v_j||``; a candidate only
    when both coefficients are >= 0). All are feasible, one is optimal, so the best is the optimum.

    Args:
      points: ``(N, 2)`` robot-frame points. G: ``(E, 2)``; h: ``(E,)``, edges counter-clockwise.

    Returns:
      ``mu: (N, E)`` and ``dist: (N,)`` (the Euclidean distance outside the polygon, 0 inside).
    """
    points = jnp.asarray(points)
    G = jnp.asarray(G, points.dtype)
    h = jnp.asarray(h, points.dtype)
    N, E = points.shape[0], G.shape[0]
    edge_val, vert_val, a, b = _dual_candidates(points, G, h)
    vals = jnp.concatenate([jnp.zeros((N, 1), points.dtype), edge_val, vert_val], axis=1)
    best = jnp.argmax(vals, axis=1)
    dist = jnp.take_along_axis(vals, best[:, None], axis=1)[:, 0]

    eye = jnp.eye(E, dtype=points.dtype)
    mu_edge = jnp.broadcast_to(eye[None], (N, E, E))  # candidate k -> e_k
    # vertex j -> a e_{j-1} + b e_j
    mu_vert = a[..., None] * jnp.roll(eye, 1, axis=0)[None] + b[..., None] * eye[None]
    cands = jnp.concatenate([jnp.zeros((N, 1, E), points.dtype), mu_edge, mu_vert], axis=1)
    mu = jnp.take_along_axis(cands, best[:, None, None], axis=1)[:, 0]
    return mu, dist


@functools.partial(jax.jit, static_argnums=(0, 1))
def sample_points(robot: Robot, cfg: DuneTrainConfig, key: jax.Array) -> jax.Array:
    """``(num_points, 2)`` training points outside ``robot`` (uniform plus a dense near band)."""
    G = jnp.asarray(robot.G, jnp.float32)
    h = jnp.asarray(robot.h, jnp.float32)
    n_near = int(round(cfg.num_points * cfg.near_fraction))
    n_far = cfg.num_points - n_near
    k_far, k_near_d, k_near_p = jax.random.split(key, 3)
    # Uniform share: oversample and keep outside points (the robot covers a small area).
    over = 2 * n_far + 64
    cand = jax.random.uniform(k_far, (over, 2), minval=-cfg.sample_range, maxval=cfg.sample_range)
    outside = jnp.any(cand @ G.T - h[None, :] > 0, axis=1)
    order = jnp.argsort(~outside, stable=True)  # outside points first, in sampling order
    far = cand[order[:n_far]]
    # Near share: a point on the boundary pushed outward along its normal cone by a uniform distance.
    mu_pts = _boundary_offsets(robot, n_near, cfg.near_range, cfg.near_power, k_near_d, k_near_p)
    return jnp.concatenate([far, mu_pts], axis=0)


def _boundary_offsets(robot: Robot, n: int, near_range: float, power: float, key_d, key_p):
    """Points at distance ``near_range * u ** power`` from the polygon, uniform along the offset curve."""
    verts = jnp.asarray(robot.vertex_array, jnp.float32)
    G = jnp.asarray(robot.G, jnp.float32)
    E = verts.shape[0]
    d = jnp.maximum(near_range * jax.random.uniform(key_d, (n,)) ** power, 1e-4)
    # Perimeter of the offset curve at distance d: P + 2 pi d (edges + circular arcs at vertices).
    lengths = jnp.linalg.norm(jnp.roll(verts, -1, axis=0) - verts, axis=1)
    angles_prev = jnp.arctan2(jnp.roll(G, 1, axis=0)[:, 1], jnp.roll(G, 1, axis=0)[:, 0])
    angles = jnp.arctan2(G[:, 1], G[:, 0])
    turn = jnp.mod(angles - angles_prev, 2 * jnp.pi)  # exterior angle at vertex j
    arc = turn[None, :] * d[:, None]  # (n, E)
    seg = jnp.concatenate([jnp.broadcast_to(lengths[None], (n, E)), arc], axis=1)  # edges then arcs
    cum = jnp.cumsum(seg, axis=1)
    s = jax.random.uniform(key_p, (n,)) * cum[:, -1]
    idx = jnp.sum(cum < s[:, None], axis=1)
    idx = jnp.minimum(idx, 2 * E - 1)
    start = jnp.take_along_axis(cum, idx[:, None], axis=1)[:, 0] - jnp.take_along_axis(seg, idx[:, None], axis=1)[:, 0]
    off = s - start
    is_edge = idx < E
    k = jnp.where(is_edge, idx, idx - E)
    a = verts[k]
    b = jnp.roll(verts, -1, axis=0)[k]
    t = off / jnp.maximum(lengths[k], 1e-9)
    edge_pt = a + t[:, None] * (b - a) + d[:, None] * G[k]
    phi = angles_prev[k] + off / jnp.maximum(d, 1e-9)
    vert_pt = verts[k] + d[:, None] * jnp.stack([jnp.cos(phi), jnp.sin(phi)], axis=-1)
    return jnp.where(is_edge[:, None], edge_pt, vert_pt)


def dune_loss(params: DuneParams, points, mu_star, dist_star, key, w=(1.0, 1.0, 1.0, 1.0),
              normalize: str = "clip"):
    """NeuPAN's DUNE loss on a batch (see the module docstring); returns ``(loss, terms)``.

    ``normalize`` is the scaling used for the loss. ``"clip"`` (default) trains the magnitude of
    mu too and has bounded gradients; ``"unit"`` has a ``1/||G^T mu||`` singularity that made
    training diverge for some seeds. A ``"unit"`` network at inference only gains from it (its
    error is then second order in the direction error of ``G^T mu``).
    """
    w_mu, w_dist, w_lam, w_obj = w
    z = _raw_output(params, points)
    mu = _feasible(params, z, normalize)
    G, h = params.G, params.h
    margins = points @ G.T - h[None, :]
    dist = jnp.sum(mu * margins, axis=-1)
    theta = jax.random.uniform(key, (points.shape[0],), minval=-jnp.pi, maxval=jnp.pi)
    c, s = jnp.cos(theta), jnp.sin(theta)
    R = jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)  # (N, 2, 2)
    lam = -jnp.einsum("nij,nj->ni", R, mu @ G)
    lam_star = -jnp.einsum("nij,nj->ni", R, mu_star @ G)
    pw = jnp.einsum("nij,nj->ni", R, points)
    obj = jnp.sum(lam * pw, -1) + mu @ h
    obj_star = jnp.sum(lam_star * pw, -1) + mu_star @ h
    terms = {
        # MSE of relu(z) against mu*, written on z where mu* > 0 so a dead unit still gets a
        # gradient back to the active side (equal to the plain MSE wherever z > 0).
        "mu": jnp.mean(jnp.sum(jnp.where(mu_star > 0, (z - mu_star) ** 2, jax.nn.relu(z) ** 2), -1)),
        "dist": jnp.mean((dist - dist_star) ** 2),
        "lam": jnp.mean(jnp.sum((lam - lam_star) ** 2, -1)),
        "obj": jnp.mean((obj - obj_star) ** 2),
    }
    loss = w_mu * terms["mu"] + w_dist * terms["dist"] + w_lam * terms["lam"] + w_obj * terms["obj"]
    return loss, terms


def _schedule(cfg: DuneTrainConfig):
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=cfg.lr,
        warmup_steps=max(cfg.warmup_steps, 1),
        decay_steps=max(cfg.steps, cfg.warmup_steps + 1),
        end_value=cfg.lr * cfg.lr_final_fraction,
    )


_dual_labels_jit = jax.jit(dual_labels)


def _optimizer(cfg: DuneTrainConfig):
    return optax.adam(_schedule(cfg))


@functools.lru_cache(maxsize=8)
def _train_chunk(cfg: DuneTrainConfig, batch_size: int):
    """The jitted training chunk (``lax.scan`` over steps) for one training setting: the data
    are arguments, so a second training with the same setting (another seed or robot of the
    same size) runs the compiled program again instead of compiling one with the data baked in."""
    opt = _optimizer(cfg)
    w = (cfg.w_mu, cfg.w_dist, cfg.w_lam, cfg.w_obj)

    @jax.jit
    def chunk(params, state, opt_state, points, mu_star, dist_star, keys):
        n = points.shape[0]

        def loss_fn(state, idx, k):
            p = params.replace(state=state)
            return dune_loss(p, points[idx], mu_star[idx], dist_star[idx], k, w)

        def one_step(carry, k):
            state, opt_state = carry
            k_idx, k_rot = jax.random.split(k)
            if batch_size >= n:
                idx = jnp.arange(n)
            else:
                idx = jax.random.randint(k_idx, (batch_size,), 0, n)
            (loss, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(state, idx, k_rot)
            updates, opt_state = opt.update(grads, opt_state, state)
            state = optax.apply_updates(state, updates)
            return (state, opt_state), dict(terms, loss=loss)

        (state, opt_state), logs = jax.lax.scan(one_step, (state, opt_state), keys)
        return state, opt_state, jax.tree.map(lambda x: x[-1], logs)

    return chunk


def train_dune(
    robot: Robot,
    net_cfg: DuneConfig = DuneConfig(),
    train_cfg: DuneTrainConfig = DuneTrainConfig(),
    key: jax.Array | None = None,
    progress: Callable[[int, dict], None] | None = None,
) -> tuple[DuneParams, dict]:
    """Generates dual labels and trains DUNE for ``robot``.

    Args:
      robot: the polygon; net_cfg: architecture; train_cfg: data and optimiser.
      key: PRNG key; ``None`` uses ``PRNGKey(train_cfg.seed)``.
      progress: called as ``progress(step, {"loss", "mu", "dist", "lam", "obj", "lr"})`` after
        every ``log_every`` steps (and at the end).

    Returns:
      the trained :class:`DuneParams` and a dict with ``train_seconds`` (labels + training,
      including compilation), ``label_seconds`` and the final loss terms.
    """
    t0 = time.perf_counter()
    if key is None:
        key = jax.random.PRNGKey(train_cfg.seed)
    k_data, k_init, k_train = jax.random.split(key, 3)
    G = jnp.asarray(robot.G, jnp.float32)
    h = jnp.asarray(robot.h, jnp.float32)
    points = sample_points(robot, train_cfg, k_data)
    mu_star, dist_star = _dual_labels_jit(points, G, h)
    jax.block_until_ready(dist_star)
    label_seconds = time.perf_counter() - t0

    params = init_dune(robot, net_cfg, k_init)
    schedule = _schedule(train_cfg)
    opt_state = _optimizer(train_cfg).init(params.state)
    n = points.shape[0]
    bs = n if train_cfg.batch_size <= 0 or train_cfg.batch_size >= n else train_cfg.batch_size
    chunk = _train_chunk(dataclasses.replace(train_cfg, seed=0), bs)  # the seed is data

    state = params.state
    step = 0
    logs: dict = {}
    chunk_len = max(1, min(train_cfg.log_every, train_cfg.steps))
    while step < train_cfg.steps:
        m = min(chunk_len, train_cfg.steps - step)
        keys = jax.random.split(jax.random.fold_in(k_train, step), m)
        state, opt_state, last = chunk(params, state, opt_state, points, mu_star, dist_star, keys)
        step += m
        logs = {k: float(v) for k, v in last.items()}
        logs["lr"] = float(schedule(step))
        if progress is not None:
            progress(step, logs)
    params = params.replace(state=state)
    jax.block_until_ready(params.state)
    info = dict(logs, train_seconds=time.perf_counter() - t0, label_seconds=label_seconds, steps=step)
    return params, info


def evaluate_dune(params: DuneParams, robot: Robot, num_points: int = 20_000, seed: int = 0,
                  sample_range: float = 10.0) -> dict:
    """Accuracy of :func:`dune_distance` on uniform points in ``[-r, r]^2`` outside ``robot``.

    The reference is the exact numpy :func:`~mfneupan_jax.robot.point_polygon_distance`. Errors are
    ``estimate - exact`` (positive = overestimate, the unsafe side); ``overestimate_fraction``
    counts errors above 10 micrometres (float32 rounding of a 15 m distance is about 1e-6 m).
    """
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-sample_range, sample_range, size=(num_points, 2))
    exact = point_polygon_distance(pts, robot.vertex_array)
    keep = exact > 0
    pts, exact = pts[keep], exact[keep]
    est = np.asarray(jax.jit(dune_distance)(params, jnp.asarray(pts, jnp.float32)), np.float64)
    err = est - exact
    abs_err = np.abs(err)
    near = exact <= 3.0
    return {
        "num_points": int(pts.shape[0]),
        "val_distance_mae_m": float(abs_err.mean()),
        "val_distance_mae_within_3m_m": float(abs_err[near].mean()),
        "val_distance_p95_m": float(np.percentile(abs_err, 95)),
        "val_distance_max_m": float(abs_err.max()),
        "val_distance_max_within_3m_m": float(abs_err[near].max()),
        "mean_signed_error_m": float(err.mean()),
        "overestimate_fraction": float(np.mean(err > _OVERESTIMATE_TOL)),
        "max_overestimate_m": float(max(err.max(), 0.0)),
    }


def save_dune(directory, params: DuneParams, meta: dict) -> None:
    """Writes ``params.msgpack`` (flax serialization of the weights) and ``meta.json``.

    ``meta.json`` always holds the architecture (``net``) and the robot vertices (``robot``) needed
    by :func:`load_dune`, plus whatever ``meta`` adds (training config, metrics, seconds).
    """
    directory = pathlib.Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    pure = jax.tree.map(np.asarray, nnx.to_pure_dict(params.state))
    (directory / _WEIGHTS_FILE).write_bytes(flax.serialization.msgpack_serialize(pure))
    G = np.asarray(params.G, np.float64)
    h = np.asarray(params.h, np.float64)
    full = dict(meta)
    full["net"] = to_dict(params.cfg)
    full.setdefault("robot", {"vertices": _vertices_from_halfspaces(G, h).tolist()})
    (directory / _META_FILE).write_text(json.dumps(full, indent=2, sort_keys=True) + "\n")


def _vertices_from_halfspaces(G, h):
    G_prev, h_prev = np.roll(G, 1, axis=0), np.roll(h, 1)
    det = G_prev[:, 0] * G[:, 1] - G_prev[:, 1] * G[:, 0]
    vx = (h_prev * G[:, 1] - G_prev[:, 1] * h) / det
    vy = (G_prev[:, 0] * h - h_prev * G[:, 0]) / det
    return np.stack([vx, vy], axis=-1)


def load_dune(directory=None) -> tuple[DuneParams, dict]:
    """Loads a checkpoint written by :func:`save_dune`; ``None`` is the shipped default.

    Raises:
      FileNotFoundError: no checkpoint there; the message names the training command.
    """
    directory = DEFAULT_CHECKPOINT if directory is None else pathlib.Path(directory)
    wfile, mfile = directory / _WEIGHTS_FILE, directory / _META_FILE
    if not (wfile.is_file() and mfile.is_file()):
        raise FileNotFoundError(
            f"no DUNE checkpoint at {directory} (expected {_WEIGHTS_FILE} and {_META_FILE}); "
            f"train one with `{TRAIN_COMMAND} out_dir={directory}`"
        )
    meta = json.loads(mfile.read_text())
    from .config import from_dict

    cfg = from_dict(DuneConfig, meta["net"])
    robot = make_robot(vertices=meta["robot"]["vertices"])
    E = robot.num_edges
    graphdef, state = _abstract(_in_dim(cfg, E), E, cfg)
    pure = flax.serialization.msgpack_restore(wfile.read_bytes())
    template = nnx.to_pure_dict(state)
    if jax.tree.structure(template) != jax.tree.structure(pure):
        raise ValueError(f"{wfile} does not match the architecture in {mfile}")
    pure = jax.tree.map(lambda t, v: jnp.asarray(np.asarray(v).reshape(t.shape), t.dtype), template, pure)
    nnx.replace_by_pure_dict(state, pure)
    params = DuneParams(
        state=state,
        G=jnp.asarray(robot.G, jnp.float32),
        h=jnp.asarray(robot.h, jnp.float32),
        graphdef=graphdef,
        cfg=cfg,
    )
    return params, meta
