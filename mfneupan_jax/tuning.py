"""Tuning planner weights end to end on batched MJX rollouts (:mod:`mfneupan_jax.sim.mjx_env`).

The tuned parameters are ``theta = log w`` for the chosen :class:`~mfneupan_jax.nrmp.NRMPWeights`
fields ``w`` (positive weights such as ``rho_1``, ``eta``, ``q_s``, ``d_max``; the log keeps them
positive and makes one step size fit weights of very different scales). The objective is the
mean :func:`~mfneupan_jax.sim.mjx_env.episode_loss` over a batch of scenes.

Gradient estimator (:func:`smoothed_gradient`): the closed loop is discontinuous in the weights
(a small change decides on which side of an obstacle the robot passes, or whether it touches it),
so the pathwise derivative says little about the loss a step away. On four 80-step default
scenes, central differences of 2 % in ``log (rho_1, eta, d_max)`` were ``(-9.2, 12.5, 12.4)``,
the derivative cut every 10 steps ``(-0.003, -0.003, -0.066)`` and the uncut one
``(1.5e4, -7.7e3, 1.8e7)``. The tuner follows the gradient of the Gaussian-smoothed objective
``L_sigma(theta) = E_eps[L(theta + sigma eps)]``, ``eps ~ N(0, I)``, with antithetic pairs::

    g = 1 / (2 n sigma) sum_{i=1..n} (L(theta + sigma eps_i) - L(theta - sigma eps_i)) eps_i

evaluated on the same scenes for every pair (common random numbers). ``L_sigma`` is smooth
even where ``L`` jumps, and ``g`` is an unbiased estimate of its gradient. The ``2 n`` perturbed
weight sets and the scenes are one ``vmap`` of rollouts. ``g`` then drives an ``optax`` optimizer.

The pathwise alternative (``gradient="pathwise"``) is ``jax.grad`` of the batch loss through the
rollouts (the planner with ``pan_early_exit=False``), with truncated backpropagation
(:func:`mfneupan_jax.sim.mjx_env.rollout`'s ``truncation``). It needs one rollout per scene
instead of ``2 n + 1``, but it sees only how the loss bends between jumps.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp

from mfneupan_jax.nrmp import NRMPWeights

__all__ = ["TuneConfig", "TuneStep", "log_weights", "with_log_weights", "smoothed_gradient"]


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """Settings of the tuning loop.

    Attributes:
      names: the :class:`NRMPWeights` fields tuned (each a positive scalar weight).
      iterations: optimizer steps.
      learning_rate: Adam step size on ``log w``.
      sigma: smoothing scale on ``log w`` (0.1: about 10 % perturbations).
      pairs: antithetic pairs ``n`` per gradient estimate.
      batch: scenes per iteration (fresh scenes each iteration).
      eval_batch: held-out scenes scored before and after tuning.
      seed: scenes, perturbations and the held-out set derive from it.
      max_grad_norm: the estimate is clipped to this global norm before the optimizer.
      gradient: ``smoothed`` (default, :func:`smoothed_gradient`) or ``pathwise`` (``jax.grad``
        of the batch loss through the rollouts, truncated every ``truncation`` steps; cheap in
        samples but blind to the jumps of the closed loop, see the module docstring).
      truncation: steps between gradient cuts of the pathwise estimator (0: none).
    """

    names: tuple[str, ...] = ("rho_1", "eta")
    iterations: int = 20
    learning_rate: float = 0.1
    sigma: float = 0.1
    pairs: int = 4
    batch: int = 8
    eval_batch: int = 32
    seed: int = 0
    max_grad_norm: float = 1.0
    gradient: str = "smoothed"
    truncation: int = 10

    def __post_init__(self):
        if not self.names:
            raise ValueError("TuneConfig.names: tune at least one weight")
        unknown = sorted(set(self.names) - set(NRMPWeights._fields))
        if unknown:
            raise ValueError(
                f"TuneConfig.names: unknown weight(s) {unknown}; valid: {list(NRMPWeights._fields)}"
            )
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"TuneConfig.names has duplicates: {list(self.names)}")
        for name in ("iterations", "pairs", "batch", "eval_batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"TuneConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.gradient not in ("smoothed", "pathwise"):
            raise ValueError(f"TuneConfig.gradient must be smoothed or pathwise, got {self.gradient!r}")
        if self.truncation < 0:
            raise ValueError(f"TuneConfig.truncation must be >= 0, got {self.truncation}")
        for name in ("learning_rate", "sigma", "max_grad_norm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TuneConfig.{name} must be > 0, got {getattr(self, name)}")


class TuneStep(NamedTuple):
    """One gradient estimate, as data."""

    loss: jax.Array  # () mean loss of the unperturbed weights on the batch
    grad: jax.Array  # (P,) estimate of d L_sigma / d log w
    perturbed_losses: jax.Array  # (2n,) batch-mean losses, +eps_i then -eps_i


def log_weights(weights: NRMPWeights, names: Sequence[str]) -> jax.Array:
    """``(P,)`` ``log w`` of the named weights (each must be a positive scalar)."""
    vals = []
    for n in names:
        v = jnp.asarray(getattr(weights, n), jnp.float32)
        if v.ndim != 0:
            raise ValueError(f"weight {n!r} is not a scalar (shape {v.shape}); tune scalar weights")
        vals.append(v)
    theta = jnp.log(jnp.stack(vals))
    if not bool(jnp.all(jnp.isfinite(theta))):
        raise ValueError(f"weights {list(names)} must be > 0 to be tuned in log space")
    return theta


def with_log_weights(weights: NRMPWeights, names: Sequence[str], theta) -> NRMPWeights:
    """``weights`` with the named fields set to ``exp(theta)`` (traceable)."""
    return weights._replace(**{n: jnp.exp(theta[i]) for i, n in enumerate(names)})


def smoothed_gradient(
    loss_fn: Callable[[jax.Array], jax.Array], theta, key, sigma: float, pairs: int
) -> TuneStep:
    """Antithetic estimate of the gradient of the Gaussian-smoothed ``loss_fn`` at ``theta``.

    Args:
      loss_fn: ``(M, P) thetas -> (M,)`` losses (batched: all perturbations at once).
      theta: ``(P,)``; key: PRNG key of the perturbations; sigma: smoothing scale; pairs: ``n``.
    """
    eps = jax.random.normal(key, (pairs, theta.shape[0]), theta.dtype)
    thetas = jnp.concatenate([theta[None], theta[None] + sigma * eps, theta[None] - sigma * eps], 0)
    losses = loss_fn(thetas)
    plus, minus = losses[1 : 1 + pairs], losses[1 + pairs :]
    grad = jnp.sum((plus - minus)[:, None] * eps, 0) / (2 * pairs * sigma)
    return TuneStep(loss=losses[0], grad=grad, perturbed_losses=losses[1:])
