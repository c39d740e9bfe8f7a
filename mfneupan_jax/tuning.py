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

With a batch of ``B`` scenes each scene ``b`` gets its own perturbations ``eps_ib``, and both
members of a pair run on the same scene (common random numbers): the per-scene estimates ``g_b``
are independent, so their spread gives the standard error of each component of
``g = mean_b g_b`` (:attr:`TuneStep.grad_se`): a step whose components are within about two
standard errors of zero is noise. ``L_sigma`` is smooth even where ``L`` jumps, and ``g`` is an
unbiased estimate of its gradient. All ``(2 n + 1) B`` weight sets and scenes are one ``vmap`` of
rollouts. ``g`` then drives an ``optax`` optimizer.

The pathwise alternative (``gradient="pathwise"``) is ``jax.grad`` of the batch loss through the
rollouts (the planner with ``pan_early_exit=False``), with truncated backpropagation
(:func:`mfneupan_jax.sim.mjx_env.rollout`'s ``truncation``). It needs one rollout per scene
instead of ``2 n + 1``, but it sees only how the loss bends between jumps; its standard error
comes from the per-scene gradients (:func:`per_scene_mean`).

The derivative-free alternative (``gradient="cmaes"``) is CMA-ES from ``evosax``
(:func:`cmaes`): each generation ``2 n`` candidate ``log w`` around the search mean, all on the
same ``B`` scenes, ranked by their batch-mean loss.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp

from mfneupan_jax.nrmp import NRMPWeights

__all__ = ["TuneConfig", "TuneStep", "log_weights", "with_log_weights", "smoothed_gradient",
           "per_scene_mean", "cmaes"]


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
      gradient: the estimator: ``smoothed`` (default, :func:`smoothed_gradient`), ``pathwise``
        (``jax.grad`` of the batch loss through the rollouts, truncated every ``truncation``
        steps; cheap in samples but blind to the jumps of the closed loop, see the module
        docstring) or ``cmaes`` (evosax's CMA-ES, ``2 pairs`` candidates a generation, initial
        step ``sigma``; ``learning_rate`` and ``max_grad_norm`` are not used).
      truncation: steps between gradient cuts of the pathwise estimator (0: none).
      chunk: rollouts per compiled call (an iteration's rollouts run in calls of this many;
        memory grows with it).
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
    chunk: int = 256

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
        for name in ("iterations", "pairs", "batch", "eval_batch", "chunk"):
            if getattr(self, name) < 1:
                raise ValueError(f"TuneConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.gradient not in ("smoothed", "pathwise", "cmaes"):
            raise ValueError(f"TuneConfig.gradient must be smoothed, pathwise or cmaes, got {self.gradient!r}")
        if self.truncation < 0:
            raise ValueError(f"TuneConfig.truncation must be >= 0, got {self.truncation}")
        for name in ("learning_rate", "sigma", "max_grad_norm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TuneConfig.{name} must be > 0, got {getattr(self, name)}")


class TuneStep(NamedTuple):
    """One gradient estimate, as data."""

    loss: jax.Array  # () mean loss of the unperturbed weights on the batch
    grad: jax.Array  # (P,) estimate of d L_sigma / d log w
    perturbed_losses: jax.Array  # (2n,) losses of the perturbed sets (batch means), +eps_i then -eps_i
    grad_se: jax.Array  # (P,) standard error of each grad component (nan with one sample)
    loss_se: jax.Array  # () standard error of loss over the scenes (nan with one scene)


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


def per_scene_mean(x, axis: int = 0):
    """Mean of independent per-scene values along ``axis`` and its standard error
    (``std / sqrt(B)`` with ``ddof=1``; nan for one scene)."""
    n = x.shape[axis]
    mean = jnp.mean(x, axis=axis)
    if n < 2:
        return mean, jnp.full_like(mean, jnp.nan)
    return mean, jnp.std(x, axis=axis, ddof=1) / jnp.sqrt(n)


def smoothed_gradient(
    loss_fn: Callable[[jax.Array], jax.Array], theta, key, sigma: float, pairs: int,
    scenes: int | None = None,
) -> TuneStep:
    """Antithetic estimate of the gradient of the Gaussian-smoothed ``loss_fn`` at ``theta``.

    Args:
      loss_fn: ``scenes=None``: ``(M, P) thetas -> (M,)`` losses (batched: all perturbations
        at once); else ``(M, B, P) -> (M, B)``, row ``b`` of every set on scene ``b``.
      theta: ``(P,)``; key: PRNG key of the perturbations; sigma: smoothing scale; pairs: ``n``.
      scenes: ``B``, the scenes of a batch; each has its own ``n`` perturbations (module doc).
    """
    B = 1 if scenes is None else int(scenes)
    eps = jax.random.normal(key, (pairs, B, theta.shape[0]), theta.dtype)
    base = jnp.broadcast_to(theta, (1, B) + theta.shape)
    th = theta[None, None]
    thetas = jnp.concatenate([base, th + sigma * eps, th - sigma * eps], 0)  # (2n+1, B, P)
    if scenes is None:
        losses = loss_fn(thetas[:, 0])[:, None]
    else:
        losses = loss_fn(thetas)
    plus, minus = losses[1 : 1 + pairs], losses[1 + pairs :]  # (n, B)
    samples = (plus - minus)[..., None] * eps / (2 * sigma)  # (n, B, P)
    if scenes is None:  # pairs independent: the spread over pairs
        grad, grad_se = per_scene_mean(samples[:, 0], 0)
        loss_se = jnp.full((), jnp.nan, losses.dtype)
    else:  # scenes independent, pairs of one scene not: the spread of the per-scene estimates
        grad, grad_se = per_scene_mean(jnp.mean(samples, 0), 0)
        loss_se = per_scene_mean(losses[0], 0)[1]
    return TuneStep(loss=jnp.mean(losses[0]), grad=grad, perturbed_losses=jnp.mean(losses[1:], 1),
                    grad_se=grad_se, loss_se=loss_se)


def cmaes(theta, sigma: float, population: int):
    """evosax's CMA-ES over ``log w``: ``(strategy, params)``; the search starts at ``theta``
    with step ``sigma``. ``strategy.init(key, theta, params)``, ``ask``, ``tell`` (lower is
    better), ``strategy.get_mean(state)``: evosax's API."""
    from evosax.algorithms import CMA_ES  # noqa: PLC0415

    if population < 2:
        raise ValueError(f"CMA-ES needs a population of at least 2, got {population}")
    strategy = CMA_ES(population_size=int(population), solution=jnp.asarray(theta))
    params = strategy.default_params.replace(std_init=jnp.asarray(sigma, jnp.float32))
    return strategy, params
