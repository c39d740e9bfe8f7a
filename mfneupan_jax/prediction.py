"""Prediction of moving obstacle points as virtual points (GMM scatter), and GMM fitting.

Notation
--------
World frame throughout. Inputs: obstacle points ``p: (M, 2)`` with estimated velocities
``v: (M, 2)`` and a mask ``(M,)``. Outputs have shape ``(M, N, 2)`` with ``N = num_steps``; the
virtual point ``(i, j)`` (``j = 1..N``, stored at index ``j - 1``) is where point ``i`` is expected
after ``j`` steps of ``dt``.

Modes:

* ``gmm`` (the paper): for ``||v|| > speed_threshold``, with ``d = v / ||v||`` and
  ``p_perp = [-d_y, d_x]``::

      p_j = p + d j ds + p_perp o_j,     o_j ~ sum_k pi_k N(mu_k, sigma_k^2)   (independent per i, j)

  ``ds = ||v|| dt`` unless ``step_size`` is set (then ``ds = step_size``).
* ``constant_velocity``: ``p_j = p + j dt v`` (no scatter), same speed threshold.
* ``none``: no virtual points (all masked).

Presets (:data:`GMM_PRESETS`): ``sim`` means (0, 0.1, -0.1), variances 0.002, weights
(0.4, 0.3, 0.3); ``real`` means (0, 0.05, 0.1), variances 0.01, weights (0.3, 0.5, 0.2).

Fitting (:func:`fit_gmm`): scikit-learn's ``GaussianMixture`` on recorded 1-D lateral deviations
(:func:`lateral_deviations` computes them from a tracked trajectory: the signed offset of each
later position from the constant-velocity line through the first one).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = [
    "PredictionConfig",
    "Prediction",
    "GMM_PRESETS",
    "gmm_config",
    "predict",
    "sample_gmm",
    "lateral_deviations",
    "fit_gmm",
    "fit_gmm_from_trajectories",
]

GMM_PRESETS = {
    "sim": dict(means=(0.0, 0.1, -0.1), variances=(0.002, 0.002, 0.002), weights=(0.4, 0.3, 0.3)),
    "real": dict(means=(0.0, 0.05, 0.1), variances=(0.01, 0.01, 0.01), weights=(0.3, 0.5, 0.2)),
}

_MODES = ("gmm", "constant_velocity", "none")


@dataclasses.dataclass(frozen=True)
class PredictionConfig:
    """Static prediction settings.

    Attributes:
      mode: ``gmm``, ``constant_velocity`` or ``none``.
      num_steps: ``N`` predicted steps.
      dt: step in seconds.
      speed_threshold: points at or below this speed get no virtual points, m/s.
      step_size: ``ds`` in m; ``None`` means ``||v|| dt``.
      means, variances, weights: the 1-D GMM of the lateral offset ``o`` (``sim`` preset default).
    """

    mode: str = "gmm"
    num_steps: int = 20
    dt: float = 0.1
    speed_threshold: float = 0.3
    step_size: float | None = None
    means: tuple[float, ...] = GMM_PRESETS["sim"]["means"]
    variances: tuple[float, ...] = GMM_PRESETS["sim"]["variances"]
    weights: tuple[float, ...] = GMM_PRESETS["sim"]["weights"]

    def __post_init__(self):
        if self.mode not in _MODES:
            raise ValueError(f"PredictionConfig.mode must be one of {_MODES}, got {self.mode!r}")
        if self.num_steps < 1:
            raise ValueError(f"PredictionConfig.num_steps must be >= 1, got {self.num_steps}")
        k = len(self.means)
        if k < 1 or len(self.variances) != k or len(self.weights) != k:
            raise ValueError("PredictionConfig: means, variances and weights need the same length >= 1")
        if any(v < 0 for v in self.variances) or any(w < 0 for w in self.weights) or sum(self.weights) <= 0:
            raise ValueError("PredictionConfig: variances and weights must be non-negative")


def gmm_config(preset: str, **overrides) -> PredictionConfig:
    """A ``gmm`` :class:`PredictionConfig` from a named preset (``sim`` or ``real``)."""
    if preset not in GMM_PRESETS:
        raise ValueError(f"unknown GMM preset {preset!r}; known: {sorted(GMM_PRESETS)}")
    return PredictionConfig(mode="gmm", **{**GMM_PRESETS[preset], **overrides})


class Prediction(NamedTuple):
    points: jax.Array  # (M, N, 2) world frame
    velocities: jax.Array  # (M, N, 2) the source point's velocity
    mask: jax.Array  # (M, N) bool
    step: jax.Array  # (M, N) int32, j = 1..N
    offsets: jax.Array  # (M, N) lateral offsets o (zero unless gmm)


def sample_gmm(key, shape, means, variances, weights):
    """Samples of the 1-D mixture ``sum_k w_k N(means_k, variances_k)`` (weights normalized)."""
    means = jnp.asarray(means, jnp.float32)
    std = jnp.sqrt(jnp.asarray(variances, jnp.float32))
    cum = np.cumsum(np.asarray(weights, np.float64) / float(sum(weights)))[:-1]
    # one uniform picks the component (inverse CDF of the weights), one gives the normal draw
    u = jax.random.uniform(key, (2,) + tuple(shape), jnp.float32, minval=1e-7, maxval=1.0 - 1e-7)
    cum = jnp.asarray(cum, jnp.float32).reshape((1,) * len(shape) + (-1,))
    comp = jnp.sum((u[0][..., None] >= cum).astype(jnp.int32), axis=-1)
    z = jnp.sqrt(2.0).astype(jnp.float32) * lax.erf_inv(2.0 * u[1] - 1.0)
    return means[comp] + std[comp] * z


def predict(cfg: PredictionConfig, key, points, velocities, mask) -> Prediction:
    """Virtual future points of the moving points (module docstring).

    Args:
      key: ``jax.random`` key (used by ``gmm`` only).
      points, velocities: ``(M, 2)`` world frame; mask ``(M,)``.
    """
    M, N = points.shape[0], cfg.num_steps
    speed = jnp.sqrt(jnp.sum(velocities * velocities, axis=-1))
    moving = mask & (speed > cfg.speed_threshold)
    d = velocities / jnp.maximum(speed, 1e-9)[:, None]
    perp = jnp.stack([-d[:, 1], d[:, 0]], axis=-1)
    j = jnp.arange(1, N + 1, dtype=jnp.float32)
    if cfg.mode == "gmm":
        ds = speed * cfg.dt if cfg.step_size is None else jnp.full((M,), cfg.step_size, jnp.float32)
        o = sample_gmm(key, (M, N), cfg.means, cfg.variances, cfg.weights)
        along = (ds[:, None] * j[None, :])[..., None] * d[:, None, :]
        pts = points[:, None, :] + along + o[..., None] * perp[:, None, :]
    else:
        o = jnp.zeros((M, N), jnp.float32)
        pts = points[:, None, :] + (cfg.dt * j)[None, :, None] * velocities[:, None, :]
    if cfg.mode == "none":
        moving = jnp.zeros_like(moving)
    m = jnp.broadcast_to(moving[:, None], (M, N))
    pts = jnp.where(m[..., None], pts, 0.0)
    vel = jnp.where(m[..., None], jnp.broadcast_to(velocities[:, None, :], (M, N, 2)), 0.0)
    step = jnp.broadcast_to(jnp.arange(1, N + 1, dtype=jnp.int32)[None, :], (M, N))
    return Prediction(points=pts, velocities=vel, mask=m, step=step, offsets=jnp.where(m, o, 0.0))


# ----------------------------------------------------------------------------- fitting (numpy / sklearn)


def lateral_deviations(positions, dt: float, horizon: int, min_speed: float = 0.3) -> np.ndarray:
    """Signed lateral deviations of a tracked trajectory from constant-velocity extrapolation.

    For each start ``t`` with speed ``> min_speed`` (velocity by central differences), the offsets
    ``o = p_perp . (x_{t+j} - x_t)`` for ``j = 1..horizon``, with ``p_perp`` the left normal of the
    velocity direction at ``t``.

    Args:
      positions: ``(T, 2)`` positions sampled every ``dt``.

    Returns:
      ``(n,)`` deviations (m).
    """
    x = np.asarray(positions, np.float64)
    if x.ndim != 2 or x.shape[1] != 2:
        raise ValueError(f"positions must be (T, 2), got {x.shape}")
    if x.shape[0] < 3:
        return np.zeros((0,), np.float64)
    v = np.gradient(x, dt, axis=0)
    out = []
    for t in range(x.shape[0] - 1):
        s = np.linalg.norm(v[t])
        if s <= min_speed:
            continue
        d = v[t] / s
        perp = np.array([-d[1], d[0]])
        fut = x[t + 1 : t + 1 + horizon] - x[t]
        out.append(fut @ perp)
    return np.concatenate(out) if out else np.zeros((0,), np.float64)


def fit_gmm(deviations, n_components: int = 3, seed: int = 0) -> dict:
    """Fits a 1-D GMM to lateral deviations with scikit-learn's ``GaussianMixture``.

    Returns:
      ``{"means": [...], "variances": [...], "weights": [...]}`` (sorted by weight, descending),
      ready to be a ``prediction`` config preset.
    """
    from sklearn.mixture import GaussianMixture

    o = np.asarray(deviations, np.float64).reshape(-1, 1)
    if o.shape[0] < n_components:
        raise ValueError(f"fit_gmm needs at least {n_components} deviations, got {o.shape[0]}")
    gm = GaussianMixture(n_components=n_components, covariance_type="full", random_state=seed).fit(o)
    order = np.argsort(-gm.weights_)
    return {
        "means": [float(gm.means_[k, 0]) for k in order],
        "variances": [float(gm.covariances_[k, 0, 0]) for k in order],
        "weights": [float(gm.weights_[k]) for k in order],
    }


def fit_gmm_from_trajectories(trajectories, dt: float, horizon: int = 5, n_components: int = 3,
                              min_speed: float = 0.3, seed: int = 0) -> dict:
    """:func:`lateral_deviations` of every ``(T_i, 2)`` trajectory, pooled, then :func:`fit_gmm`.

    Returns the preset dict plus ``num_deviations``.
    """
    devs = [lateral_deviations(t, dt, horizon, min_speed) for t in trajectories]
    o = np.concatenate(devs) if devs else np.zeros((0,))
    fit = fit_gmm(o, n_components=n_components, seed=seed)
    fit["num_deviations"] = int(o.size)
    return fit
