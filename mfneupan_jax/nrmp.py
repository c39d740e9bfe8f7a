"""NRMP: neural regularized motion planning, a receding-horizon MPC solved by unrolled ADMM.

Notation
--------
Frames: everything here is in the *world frame*. Shapes use ``T`` (horizon, static) and ``K``
(obstacle points per step, static ``max_points``).

* ``s: (T+1, 3)`` states ``s_k = [x, y, th]``, ``k = 0..T``; ``p_k = s_k[:2]`` the position.
* ``u: (T, 2)`` controls ``u_k = [v, w]``, ``k = 0..T-1``.
* ``d: (T,)`` safety distances ``d_t``, ``t = 1..T`` (index ``t-1``).
* Obstacle data per horizon step ``t = 1..T`` (index ``t-1``): points ``o: (T, K, 2)``, DUNE
  features ``lam: (T, K, 2)`` and ``mu_h = mu^T h: (T, K)``, weights ``w: (T, K)`` and a boolean
  ``mask: (T, K)`` (``False`` = padding; its values may be anything, NaN included). Optional
  heading sensitivity ``lam_th: (T, K)`` (``d estimate / d th`` at ``s_bar_t``; ``None`` = 0).

Problem (``q_s`` scalar or per coordinate, ``*`` elementwise)::

    min  sum_{k=0..T} ||q_s * (s_k - s_ref_k)||^2 + sum_{k=0..T-1} (p_u (v_k - v_ref_k))^2
         + (bk/2) sum_{k=0..T} ||s_k - s_bar_k||^2 - eta sum_t d_t
         + (rho_1/2) sum_{t,i} mask w_{t,i} min(0, g_{t,i})^2,
    g_{t,i} = lam_{t,i}^T (p_t - o_{t,i}) + lam_th_{t,i} (th_t - th_bar_t) - mu_h_{t,i} - d_t
    s.t. s_{k+1} = A_k s_k + B_k u_k + c_k   (linearized unicycle about (s_bar, u_bar)),  s_0 given,
         u_min <= u_k <= u_max,  |u_0 - u_prev| <= a_max dt,  |u_{k+1} - u_k| <= a_max dt,
         d_min <= d_t <= d_max
    (the ``u_0`` rate row only with ``first_rate``; the reference NeuPAN has none).

Method
------
1. *Condense* the dynamics: ``S = [s_1; ..; s_T] = S0 + Su u``. The unicycle Jacobians are
   ``A_k = I + a_k e_th^T`` (heading drives position only), so their products are
   ``I + (sum a_k) e_th^T`` and ``S0``, ``Su`` are prefix sums (elementwise, no solve). The
   decision vector is ``x = [u_0, .., u_{T-1}, d_1, .., d_T]`` (``n = 3T``).
2. The problem becomes ``min 1/2 x^T P x + q^T x + sum_j f_j((A x)_j)`` with rows of ``A``: the
   ``u`` box (``2T``), the rates (``2T``, the first one against ``u_prev``), the ``d`` box (``T``)
   -- ``f_j`` the indicator of ``[l_j, u_j]`` -- and one row per obstacle point (``T K``), ``f_j(z) =
   (c_j/2) min(0, z + b_j)^2`` with ``c_j = rho_1 w_j`` (closed-form prox).
3. OSQP-style ADMM (Stellato et al. 2020) on that splitting, with Ruiz equilibration, per-row
   ``rho`` (hinge rows scaled by ``rho_hinge_factor``), over-relaxation ``alpha`` and a fixed
   number of stages; each stage re-adapts ``rho`` from the residual ratio, inverts the small
   ``n x n`` matrix ``K = P + sigma I + A^T R A`` once (Cholesky) and forms
   ``G = K^{-1} [A^T, -q]``, then runs a fixed number of iterations in ``lax.scan``, each two
   small matvecs (``x~ = G [rho z - y; 1]``, ``z~ = A x~``) and fused elementwise updates
   (``sigma`` only regularizes ``K``: the x-update has no proximal term, ``A`` has full column
   rank through the box rows). Everything has static shapes: jit, vmap and reverse-mode
   autodiff (by unrolling) all work; the preconditioner (scaling, ``rho``) is treated as a
   constant under differentiation (``stop_gradient``), which leaves the fixed point unchanged.
4. OSQP-style *polishing* after every stage: from the active set the ADMM iterate suggests (box
   rows outside their bounds, hinge rows in their quadratic branch), solve the
   equality-constrained KKT system for a few primal-dual active-set rounds (Hintermueller-Ito-
   Kunisch); active ``u`` box rows that active rate rows already imply (``v_0 = v_max = v_prev +
   a_max dt``) are dropped first, so the system is nonsingular (:func:`_independent_box_rows`).
   The regularized KKT system is solved through its Schur complement with two Cholesky
   factorizations (no pivoting) and iteratively refined on the true system. The polished point
   is accepted only if it is feasible, its multipliers have the right signs, the hinge set is
   consistent and the active set is a fixed point of the active-set update (``stats.polished``):
   then it is the QP's optimum, and the remaining stages are skipped (*early exit*, a
   ``lax.cond``: unbatched a real branch, under vmap a select; ``stats.iterations`` counts the
   ADMM iterations run). Otherwise ADMM continues; after the last stage the ADMM iterate is
   returned. Gradients flow through the accepted KKT solve (the exact derivative of the QP
   solution for its active set) or through the unrolled iterations; with the ``while`` stage
   loop, by implicit differentiation of the returned point's KKT system (a custom JVP, formed
   only when differentiating).

Warm start: :class:`NRMPWarm` holds the unscaled ``(x, z, y)`` and the ``rho`` multiplier of a
previous solve; :func:`solve` rescales it for the new problem.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.scipy.linalg import cho_solve, solve_triangular

from mfneupan_jax.robot import linearize

__all__ = [
    "NRMPConfig",
    "NRMPWeights",
    "NRMPProblem",
    "NRMPStats",
    "NRMPWarm",
    "NRMPSolution",
    "init_warm",
    "solve",
    "objective",
    "condense",
    "StandardQP",
    "standard_form",
]


@dataclasses.dataclass(frozen=True)
class NRMPConfig:
    """Static NRMP settings (hashable: pass as a static argument of ``jax.jit``).

    Attributes:
      horizon: ``T``, number of control steps.
      dt: step in seconds.
      max_points: ``K``, obstacle points per horizon step (padded with a mask).
      u_min, u_max: control box ``[v, w]``; ``u_min[0]`` is the reverse-speed limit.
      a_max: acceleration limits ``[a_v, a_w]``; the rate bound per step is ``a_max * dt``.
      first_rate: rate-limit ``u_0`` against ``u_prev`` (the last executed action). ``False``:
        only consecutive controls of the plan are rate-limited, as in the reference NeuPAN,
        whose first control may jump anywhere in the box (its row stays, with a bound the box
        makes redundant, so the problem's shapes do not change).
      iterations: ADMM iteration budget (split evenly over ``stages``; see ``early_exit``).
      stages: number of rho-adaptation/refactorization stages (``iterations % stages == 0``).
      rho: initial ADMM penalty for constraint rows (scaled space).
      rho_hinge_factor: penalty multiplier for obstacle (squared-hinge) rows.
      sigma: regularization of the x-update matrix ``K``.
      alpha: over-relaxation in ``(0, 2)``.
      scaling_iters: Ruiz equilibration passes (0 disables scaling).
      unroll: ``lax.scan`` unroll factor of the inner iteration loop.
      polish_steps: active-set polishing rounds after ADMM (0 disables polishing).
      polish_delta: regularization of the polishing KKT system (refined away).
      polish_refine: iterative-refinement steps per polishing solve.
      polish_tol: tolerance (scaled space) for accepting the polished solution.
      early_exit: polish after every stage and skip the remaining stages once a polished
        solution is accepted (``False``: polish once, after the last stage).
      polish_fixed_point: accept a polished point only if its active set is a fixed point of
        the active-set update (else the tolerance alone could accept a wrong row in a weakly
        curved direction).
      stage_loop: how the stages run with ``early_exit``: ``"scan"`` (default) a fixed-length
        ``lax.scan`` whose stages after the exit are skipped by a ``lax.cond`` -- unbatched a
        real branch, but under ``vmap`` a select, so every element pays all ``stages``; it is
        reverse-differentiable. ``"while"``: a ``lax.while_loop`` that stops at the exit --
        under ``vmap`` once every element of the batch has exited (a warm-started batch after
        one stage); the same iterates. Its gradients are the implicit derivative of the returned
        point's KKT system for its active set (:func:`solve`), for an accepted polished point the
        scan's gradient.
    """

    horizon: int = 10
    dt: float = 0.1
    max_points: int = 10
    u_min: tuple[float, float] = (-1.0, -3.0)
    u_max: tuple[float, float] = (8.0, 3.0)
    a_max: tuple[float, float] = (8.0, 3.0)
    first_rate: bool = True
    iterations: int = 400
    stages: int = 8
    rho: float = 0.1
    rho_hinge_factor: float = 0.1
    sigma: float = 1e-6
    alpha: float = 1.6
    scaling_iters: int = 5
    unroll: int = 1
    polish_steps: int = 2
    polish_delta: float = 1e-6
    polish_refine: int = 3
    polish_tol: float = 1e-4
    early_exit: bool = True
    polish_fixed_point: bool = True
    stage_loop: str = "scan"

    def __post_init__(self):
        if self.horizon < 1 or self.max_points < 0:
            raise ValueError("horizon must be >= 1 and max_points >= 0")
        if self.stages < 1 or self.iterations < self.stages or self.iterations % self.stages:
            raise ValueError(
                f"iterations ({self.iterations}) must be a positive multiple of stages ({self.stages})"
            )
        if not 0.0 < self.alpha < 2.0:
            raise ValueError(f"alpha must lie in (0, 2), got {self.alpha}")
        if any(lo > hi for lo, hi in zip(self.u_min, self.u_max)):
            raise ValueError("u_min must not exceed u_max")
        if self.stage_loop not in ("scan", "while"):
            raise ValueError(f"stage_loop must be 'scan' or 'while', got {self.stage_loop!r}")


class NRMPWeights(NamedTuple):
    """Differentiable NRMP weights (a pytree; each leaf a scalar, ``q_s`` may be ``(3,)``)."""

    q_s: jax.Array | float = 0.4
    p_u: jax.Array | float = 0.4
    eta: jax.Array | float = 15.0
    rho_1: jax.Array | float = 400.0
    d_min: jax.Array | float = 0.1
    d_max: jax.Array | float = 1.0
    bk: jax.Array | float = 0.1


class NRMPProblem(NamedTuple):
    """One NRMP instance; index ``t-1`` of the obstacle arrays is horizon step ``t``."""

    s0: jax.Array  # (3,)
    s_bar: jax.Array  # (T+1, 3)
    u_bar: jax.Array  # (T, 2)
    s_ref: jax.Array  # (T+1, 3)
    v_ref: jax.Array  # (T,)
    u_prev: jax.Array  # (2,)
    points: jax.Array  # (T, K, 2)
    lam: jax.Array  # (T, K, 2)
    mu_h: jax.Array  # (T, K)
    weights: jax.Array  # (T, K)
    mask: jax.Array  # (T, K) bool
    lam_th: jax.Array | None = None  # (T, K) d(estimate)/d(th) at s_bar_t; None = 0
    v_min: jax.Array | None = None  # () lower bound of v this step, raised over u_min[0]; None = u_min[0]


class NRMPStats(NamedTuple):
    """Solver status as data (unscaled infinity norms)."""

    iterations: jax.Array  # int32, ADMM iterations run (fewer after an early exit)
    primal_residual: jax.Array  # ||A x - z||_inf
    dual_residual: jax.Array  # ||P x + q + A^T y||_inf
    objective: jax.Array  # objective() at the returned (s, u, d)
    rho: jax.Array  # final rho multiplier
    constraint_violation: jax.Array  # max violation of the hard bounds by the returned u, d
    polished: jax.Array  # bool, the polished (active-set) solution was accepted


class NRMPWarm(NamedTuple):
    """ADMM state for a warm start (unscaled)."""

    x: jax.Array  # (3T,)  [u flattened, d]
    z: jax.Array  # (m,)
    y: jax.Array  # (m,)
    rho_scale: jax.Array  # ()


class NRMPSolution(NamedTuple):
    s: jax.Array  # (T+1, 3)
    u: jax.Array  # (T, 2)
    d: jax.Array  # (T,)
    warm: NRMPWarm
    stats: NRMPStats


# --------------------------------------------------------------------------------------------
# Problem assembly
# --------------------------------------------------------------------------------------------


def _num_rows(cfg: NRMPConfig) -> tuple[int, int]:
    """(number of box/rate rows, number of hinge rows)."""
    T = cfg.horizon
    return 5 * T, T * cfg.max_points


def condense(cfg: NRMPConfig, problem: NRMPProblem):
    """States as an affine map of the flattened controls.

    Returns:
      ``S0: (T, 3)`` and ``Su: (T, 3, 2T)`` with ``s_{k} = S0[k-1] + Su[k-1] @ u.reshape(-1)`` for
      ``k = 1..T`` under the linearized dynamics about ``(s_bar, u_bar)``.
    """
    T = cfg.horizon
    dtype = problem.s0.dtype
    A, B, c = linearize(problem.s_bar[:-1], problem.u_bar, cfg.dt)
    # The unicycle Jacobian is A_k = I + a_k e_th^T with a_k = A_k[:2, 2] (the heading moves the
    # position, nothing moves the heading), so products of A_k are I + (sum of a_k) e_th^T and the
    # condensed maps are prefix sums (elementwise; no triangular solve):
    #   th_{t+1} = th_0 + sum_{j<=t} (B_j[2] u_j + c_j[2]),
    #   p_{t+1}  = p_0 + sum_{j<=t} (a_j th_j + B_j[:2] u_j + c_j[:2]).
    a = A[:, :2, 2]  # (T, 2)
    low = jnp.tril(jnp.ones((T, T), dtype))  # low[t, j] = [j <= t]
    # d th_{t+1} / d u_j = [j <= t] B_j[2]
    Sth_u = low[:, :, None] * B[None, :, 2, :]  # (T, T, 2) [t, j, :]
    # d p_{t+1} / d u_j = [j <= t] (B_j[:2] + sum_{j < i <= t} a_i B_j[2])
    cum = jnp.cumsum(a, axis=0)  # cum[t] = sum_{i<=t} a_i
    between = (cum[:, None, :] - cum[None, :, :]) * low[:, :, None]  # [t, j]: sum_{j<i<=t} a_i
    Sp_u = low[:, :, None, None] * B[None, :, :2, :] + between[..., :, None] * B[None, :, 2, None, :]
    Su = jnp.concatenate([Sp_u, Sth_u[:, :, None, :]], axis=2)  # (T, T, 3, 2) [t, j, row, col]
    Su = Su.transpose(0, 2, 1, 3).reshape(T, 3, 2 * T)
    # Free response (u = 0): heading first, then the positions it drives.
    th_free = problem.s0[2] + jnp.cumsum(c[:, 2])  # th_{t+1}
    th_k = jnp.concatenate([problem.s0[2:3], th_free[:-1]])  # th_t, t = 0..T-1
    p_free = problem.s0[None, :2] + jnp.cumsum(a * th_k[:, None] + c[:, :2], axis=0)
    S0 = jnp.concatenate([p_free, th_free[:, None]], axis=1).astype(dtype)
    return S0, Su


def _masked_obstacles(problem: NRMPProblem):
    """Obstacle arrays with padding replaced by zeros *before* any arithmetic (no NaN leaks)."""
    m = problem.mask
    m2 = m[..., None]
    pts = jnp.where(m2, problem.points, 0.0)
    lam = jnp.where(m2, problem.lam, 0.0)
    mu_h = jnp.where(m, problem.mu_h, 0.0)
    w = jnp.where(m, problem.weights, 0.0)
    return pts, lam, mu_h, w, m


class _QP(NamedTuple):
    """``min 1/2 x^T P x + q^T x + sum_j f_j((A x)_j)`` (unscaled)."""

    P: jax.Array  # (n, n)
    q: jax.Array  # (n,)
    A: jax.Array  # (m, n)
    lo: jax.Array  # (m,) box rows: bounds; hinge rows: 0
    hi: jax.Array  # (m,)
    c: jax.Array  # (m,) hinge curvature (0 on box rows)
    b: jax.Array  # (m,) hinge offset (0 on box rows)
    S0: jax.Array  # (T, 3)
    Su: jax.Array  # (T, 3, 2T)


def _build_qp(cfg: NRMPConfig, weights: NRMPWeights, problem: NRMPProblem) -> _QP:
    T, K = cfg.horizon, cfg.max_points
    dtype = problem.s0.dtype
    f = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    S0, Su = condense(cfg, problem)
    Su_flat = Su.reshape(3 * T, 2 * T)

    q2 = jnp.broadcast_to(f(weights.q_s) ** 2, (3,))
    bk = f(weights.bk)
    wdiag = jnp.tile(2.0 * q2 + bk, T)  # (3T,)
    e = (2.0 * q2[None, :] * (S0 - problem.s_ref[1:]) + bk * (S0 - problem.s_bar[1:])).reshape(-1)
    pu2 = f(weights.p_u) ** 2
    v_sel = jnp.tile(jnp.array([1.0, 0.0], dtype), T)  # picks v entries of u_flat
    P_uu = Su_flat.T @ (wdiag[:, None] * Su_flat) + jnp.diag(2.0 * pu2 * v_sel)
    q_u = Su_flat.T @ e - 2.0 * pu2 * v_sel * jnp.repeat(problem.v_ref, 2)
    P = jnp.zeros((3 * T, 3 * T), dtype).at[: 2 * T, : 2 * T].set(P_uu)
    q = jnp.concatenate([q_u, jnp.full((T,), -f(weights.eta), dtype)])

    # Box / rate / d rows.
    I2 = jnp.eye(2 * T, dtype=dtype)
    Z_ud = jnp.zeros((2 * T, T), dtype)
    rate = I2 - jnp.eye(2 * T, k=-2, dtype=dtype)
    A_box = jnp.concatenate(
        [
            jnp.concatenate([I2, Z_ud], axis=1),
            jnp.concatenate([rate, Z_ud], axis=1),
            jnp.concatenate([jnp.zeros((T, 2 * T), dtype), jnp.eye(T, dtype=dtype)], axis=1),
        ],
        axis=0,
    )
    umin = jnp.tile(jnp.asarray(cfg.u_min, dtype), T)
    if problem.v_min is not None:  # this step's reverse bound (never below the config's)
        umin = umin.at[0::2].set(jnp.maximum(umin[0::2], jnp.asarray(problem.v_min, dtype)))
    umax = jnp.tile(jnp.asarray(cfg.u_max, dtype), T)
    da = jnp.tile(jnp.asarray(cfg.a_max, dtype) * cfg.dt, T)
    if not cfg.first_rate:  # |u_0 - u_prev| <= (u_max - u_min) + 1 never binds inside the box
        span = jnp.asarray(cfg.u_max, dtype) - jnp.asarray(cfg.u_min, dtype) + 1.0
        da = da.at[:2].set(span)
    u_prev_pad = jnp.concatenate([problem.u_prev.astype(dtype), jnp.zeros((2 * T - 2,), dtype)])
    lo_box = jnp.concatenate([umin, u_prev_pad - da, jnp.full((T,), f(weights.d_min), dtype)])
    hi_box = jnp.concatenate([umax, u_prev_pad + da, jnp.full((T,), f(weights.d_max), dtype)])

    # Hinge rows: z_j = lam^T Sp_t u - d_t,  b_j = lam^T (P0_t - o) - mu_h.
    pts, lam, mu_h, w, m = _masked_obstacles(problem)
    Sp = Su[:, :2, :]  # (T, 2, 2T)
    A_hu = jnp.einsum("tki,tin->tkn", lam, Sp)  # (T, K, 2T)
    if problem.lam_th is not None:  # heading sensitivity of the clearance estimate
        g = jnp.where(m, problem.lam_th, 0.0)
        A_hu = A_hu + g[..., None] * Su[:, 2, None, :]
    A_hd = -m.astype(dtype)[..., None] * jnp.eye(T, dtype=dtype)[:, None, :]  # (T, K, T)
    A_h = jnp.concatenate([A_hu, A_hd], axis=-1).reshape(T * K, 3 * T)
    b_h = jnp.sum(lam * (S0[:, None, :2] - pts), axis=-1) - mu_h
    if problem.lam_th is not None:
        b_h = b_h + g * (S0[:, None, 2] - problem.s_bar[1:, None, 2])
    b_h = b_h.reshape(-1)
    c_h = (f(weights.rho_1) * w).reshape(-1)

    zeros_box = jnp.zeros((5 * T,), dtype)
    zeros_h = jnp.zeros((T * K,), dtype)
    return _QP(
        P=P,
        q=q,
        A=jnp.concatenate([A_box, A_h], axis=0),
        lo=jnp.concatenate([lo_box, zeros_h]),
        hi=jnp.concatenate([hi_box, zeros_h]),
        c=jnp.concatenate([zeros_box, c_h]),
        b=jnp.concatenate([zeros_box, b_h]),
        S0=S0,
        Su=Su,
    )


def _ruiz(cfg: NRMPConfig, qp: _QP):
    """Ruiz equilibration of ``[[P + A_h^T C A_h, A^T], [A, 0]]``; returns (D, E, cost scale)."""
    n, m = qp.P.shape[0], qp.A.shape[0]
    dtype = qp.P.dtype
    # The hinge curvature acts like extra Hessian where a penalty is active; include it so the
    # scaling sees the stiff directions.
    H = qp.P + qp.A.T @ (qp.c[:, None] * qp.A)
    A = qp.A

    def body(_, carry):
        D, E = carry
        Hs = D[:, None] * H * D[None, :]
        As = E[:, None] * A * D[None, :]
        col = jnp.maximum(jnp.max(jnp.abs(Hs), axis=0), jnp.max(jnp.abs(As), axis=0))
        row = jnp.max(jnp.abs(As), axis=1)
        col = jnp.where(col < 1e-4, 1.0, col)
        row = jnp.where(row < 1e-4, 1.0, row)
        return D / jnp.sqrt(col), E / jnp.sqrt(row)

    D, E = lax.fori_loop(
        0, cfg.scaling_iters, body, (jnp.ones((n,), dtype), jnp.ones((m,), dtype))
    )
    Hs = D[:, None] * H * D[None, :]
    qs = D * qp.q
    scale = jnp.maximum(jnp.mean(jnp.max(jnp.abs(Hs), axis=0)), jnp.max(jnp.abs(qs)))
    scale = jnp.clip(scale, 1e-4, 1e4)
    return D, E, 1.0 / scale


# --------------------------------------------------------------------------------------------
# ADMM
# --------------------------------------------------------------------------------------------


def init_warm(cfg: NRMPConfig, problem: NRMPProblem) -> NRMPWarm:
    """A valid cold start: ``u = clip(u_bar)``, ``d = 0``, ``z = A x`` projected, ``y = 0``.

    ``z`` is set to zero like ``x``'s image would be for ``x = 0``; ADMM corrects it in a few
    iterations, so the exact choice only matters for the first steps.
    """
    T = cfg.horizon
    n = 3 * T
    m = sum(_num_rows(cfg))
    dtype = problem.s0.dtype
    return NRMPWarm(
        x=jnp.zeros((n,), dtype),
        z=jnp.zeros((m,), dtype),
        y=jnp.zeros((m,), dtype),
        rho_scale=jnp.ones((), dtype),
    )


def _spd_inverse(K):
    """Inverse of a small SPD matrix: Cholesky, one triangular solve, ``L^-T L^-1``."""
    L = jnp.linalg.cholesky(K)
    Li = solve_triangular(L, jnp.eye(K.shape[0], dtype=K.dtype), lower=True)
    return Li.T @ Li


def _prox(v, lo, hi, c, b, rho, is_hinge):
    """Row-wise prox of ``f_j / rho_j`` at ``v``: box projection or squared-hinge prox."""
    z_box = jnp.clip(v, lo, hi)
    z_h = jnp.where(v + b >= 0.0, v, (rho * v - c * b) / (c + rho))
    return jnp.where(is_hinge, z_h, z_box)



def _independent_box_rows(act_box, act_rate):
    """Drops active ``u`` box rows that the active rate rows already imply (polishing).

    ``act_box``, ``act_rate``: ``(T, 2)`` active flags of the rows ``u_k`` and ``u_k - u_{k-1}``
    (``u_{-1} = u_prev``, a constant). Per control channel the active rows are edges of a graph
    on ``{ground, u_0, .., u_{T-1}}`` (a box row links ``u_k`` to ground, a rate row links ``u_k``
    to ``u_{k-1}``, the first one to ground); they are linearly dependent exactly where that
    graph has a cycle, e.g. ``v_0 = v_max`` and ``v_0 - v_prev = a_max dt`` both active. Within
    each run of ``u`` linked by active rate rows only the first ground link is kept: a box row
    ``k`` is dropped iff rate row ``k`` is active and ``u_{k-1}`` is already determined.
    Returns the ``(T, 2)`` mask of box rows to keep.
    """
    T = act_box.shape[0]
    # gaps[k] = number of inactive rate rows among 0..k; rate rows j+1..k all active iff
    # gaps[j] == gaps[k], rate rows 0..k all active (u_k tied to u_prev) iff gaps[k] == 0.
    gaps = jnp.cumsum((~act_rate).astype(jnp.int32), axis=0)
    tril = jnp.asarray(np.tril(np.ones((T, T), bool)))[:, :, None]  # [k, j]: j <= k
    linked = tril & act_box[None, :, :] & (gaps[None, :, :] == gaps[:, None, :])
    determined = jnp.any(linked, axis=1) | (gaps == 0)  # (T, 2)
    det_prev = jnp.concatenate([jnp.ones((1, 2), bool), determined[:-1]], axis=0)
    return act_box & ~(act_rate & det_prev)


def _polish(cfg: NRMPConfig, P, q, A, lo, hi, c, b, up, low, act_h, n_box):
    """OSQP-style solution polishing with primal-dual active-set rounds (scaled space).

    Given a guess of the active box rows (``up``/``low``) and of the active hinge rows, solves
    the equality-constrained QP ``min 1/2 x^T H x + g^T x  s.t. A_act x = bound`` (``H``, ``g``
    include the active hinge quadratics) from its KKT system, regularized by ``delta`` and
    iteratively refined, then re-guesses the active set from the primal-dual solution
    (Hintermueller-Ito-Kunisch) and repeats. Returns the last ``(x, nu)`` and whether it is a
    valid optimum: feasible, multipliers of the right sign, hinge set consistent.
    """
    n = P.shape[0]
    dtype = P.dtype
    Ab, Ah = A[:n_box], A[n_box:]
    lo_b, hi_b = lo[:n_box], hi[:n_box]
    c_h, b_h = c[n_box:], b[n_box:]
    delta = jnp.asarray(cfg.polish_delta, dtype)
    eye_n = jnp.eye(n, dtype=dtype)

    T = cfg.horizon

    def kkt_solve(up, low, act_h):
        act = up | low
        # Linearly independent active set (a singular KKT matrix otherwise): the dropped rows
        # hold with equality through the kept ones, their multipliers are 0.
        keep = _independent_box_rows(act[: 2 * T].reshape(T, 2), act[2 * T : 4 * T].reshape(T, 2))
        act = act.at[: 2 * T].set(keep.reshape(-1))
        up, low = up & act, low & act
        actf = act.astype(dtype)
        ch = c_h * act_h.astype(dtype)
        H = P + Ah.T @ (ch[:, None] * Ah)
        g = q + Ah.T @ (ch * b_h)
        Aa = actf[:, None] * Ab
        bnd = jnp.where(up, hi_b, jnp.where(low, lo_b, 0.0))
        K_true = jnp.block([[H, Aa.T], [Aa, jnp.diag(1.0 - actf)]])
        # Regularized KKT [[H + delta I, Aa^T], [Aa, -delta I]] (inactive rows: nu = rhs) solved by
        # its Schur complement: two Cholesky factorizations, no pivoting (a pivoted LU costs a
        # sequential row-permutation loop on CPU), then iterative refinement on the true system.
        Hi = _spd_inverse(H + delta * eye_n)
        HiAt = Hi @ Aa.T  # (n, n_box)
        S = Aa @ HiAt + jnp.diag(delta * actf + (1.0 - actf))
        Ls = jnp.linalg.cholesky(S)

        def kkt_inv(r):
            r1, r2 = r[:n], r[n:]
            nu = cho_solve((Ls, True), HiAt.T @ r1 - actf * r2)
            x = Hi @ r1 - HiAt @ nu
            return jnp.concatenate([x, actf * nu + (1.0 - actf) * r2])

        rhs = jnp.concatenate([-g, bnd])
        sol = kkt_inv(rhs)
        for _ in range(cfg.polish_refine):  # static, tiny
            sol = sol + kkt_inv(rhs - K_true @ sol)
        return sol[:n], sol[n:]

    def round_(carry, _):
        up, low, act_h = carry
        x, nu = kkt_solve(up, low, act_h)
        r = Ab @ x
        up_n = nu + (r - hi_b) > 0.0
        low_n = (nu + (r - lo_b) < 0.0) & ~up_n
        act_hn = (Ah @ x + b_h < 0.0) & (c_h > 0.0)
        # A fixed point of the active-set update (with the kept rows compared) is the optimum;
        # one that would still move a row holds the KKT conditions only to the tolerance.
        fixed = jnp.all(up_n == up) & jnp.all(low_n == low) & jnp.all(act_hn == act_h)
        return (up_n, low_n, act_hn), (x, nu, up, low, act_h, fixed)

    (_, _, _), (xs, nus, ups, lows, acts, fixed) = lax.scan(
        round_, (up, low, act_h), None, length=cfg.polish_steps
    )
    x, nu, up, low, act_h = xs[-1], nus[-1], ups[-1], lows[-1], acts[-1]
    tol = jnp.asarray(cfg.polish_tol, dtype)
    r = Ab @ x
    g_h = Ah @ x + b_h
    feasible = jnp.all((r >= lo_b - tol) & (r <= hi_b + tol))
    signs = jnp.all(jnp.where(up, nu >= -tol, True) & jnp.where(low, nu <= tol, True))
    hinge_ok = jnp.all(jnp.where(act_h, g_h <= tol, (g_h >= -tol) | (c_h <= 0.0)))
    valid = feasible & signs & hinge_ok & jnp.all(jnp.isfinite(x))
    if cfg.polish_fixed_point:
        valid = valid & fixed[-1]
    return x, nu, valid

class _ScaledQP(NamedTuple):
    qp: _QP
    D: jax.Array
    E: jax.Array
    cs: jax.Array
    P: jax.Array
    q: jax.Array
    A: jax.Array
    lo: jax.Array
    hi: jax.Array
    c: jax.Array
    b: jax.Array
    is_hinge: jax.Array
    rho_rows: jax.Array


def _scaled_qp(cfg: NRMPConfig, weights: NRMPWeights, problem: NRMPProblem) -> _ScaledQP:
    """The QP of ``(weights, problem)`` and its Ruiz-equilibrated form (the scaling a constant)."""
    T = cfg.horizon
    n_box, n_h = _num_rows(cfg)
    dtype = problem.s0.dtype
    qp = _build_qp(cfg, weights, problem)
    if cfg.scaling_iters > 0:
        D, E, cs = jax.tree.map(lax.stop_gradient, _ruiz(cfg, qp))
    else:
        D = jnp.ones((3 * T,), dtype)
        E = jnp.ones((n_box + n_h,), dtype)
        cs = jnp.ones((), dtype)
    is_hinge = jnp.asarray(np.arange(n_box + n_h) >= n_box)
    return _ScaledQP(
        qp=qp, D=D, E=E, cs=cs,
        P=cs * D[:, None] * qp.P * D[None, :], q=cs * D * qp.q, A=E[:, None] * qp.A * D[None, :],
        lo=E * qp.lo, hi=E * qp.hi, c=cs * qp.c / E**2, b=E * qp.b, is_hinge=is_hinge,
        rho_rows=jnp.where(is_hinge, cfg.rho * cfg.rho_hinge_factor, cfg.rho).astype(dtype),
    )


def _polish_iterate(cfg: NRMPConfig, sq: _ScaledQP, x, z, y, rho_scale):
    """Polishes the scaled iterate ``(x, z, y)``: the KKT point of the active set it suggests
    (OSQP's rule: ``z + y / rho`` outside the box; hinge rows in their quadratic branch).
    Returns ``(x, z, y, ok)``, the iterate itself where the polished point is not accepted."""
    n_box, _ = _num_rows(cfg)
    rho = sq.rho_rows * rho_scale
    w_ = lax.stop_gradient(z + y / rho)
    up0 = (w_ > sq.hi)[:n_box]
    low0 = (w_ < sq.lo)[:n_box] & ~up0
    act_h0 = ((w_ + sq.b) < 0.0)[n_box:] & (sq.c[n_box:] > 0.0)
    x_p, nu_p, ok = _polish(cfg, sq.P, sq.q, sq.A, sq.lo, sq.hi, sq.c, sq.b, up0, low0, act_h0, n_box)
    ax = sq.A @ x_p
    y_h = sq.c * jnp.minimum(ax + sq.b, 0.0)
    z_p = jnp.where(sq.is_hinge, ax, jnp.clip(ax, sq.lo, sq.hi))
    y_p = jnp.concatenate([nu_p, y_h[n_box:]])
    pick = lambda a, b: jnp.where(ok, a, b)  # noqa: E731
    return pick(x_p, x), pick(z_p, z), pick(y_p, y), ok


def solve(
    cfg: NRMPConfig, weights: NRMPWeights, problem: NRMPProblem, warm: NRMPWarm | None = None
) -> NRMPSolution:
    """Solves one NRMP instance: at most ``cfg.iterations`` ADMM iterations (jit with cfg static).

    Differentiable in ``weights`` and ``problem``. With ``stage_loop="scan"`` reverse mode runs
    through the stages (the accepted polished point's KKT solve, or the unrolled iterations).
    With ``stage_loop="while"`` (whose loop reverse mode cannot differentiate) the stages run on
    constants and the derivative is the implicit one of the returned point's KKT system for its
    active set (:func:`_kkt_point`): for an accepted polished point, the exact derivative of the
    QP's solution; the forward values are the loop's, bit for bit.
    """
    if cfg.stage_loop == "while" and cfg.polish_steps > 0 and cfg.early_exit:
        return _solve_implicit(cfg, weights, problem, warm)
    return _solve(cfg, weights, problem, warm)


def _solve_implicit(cfg, weights, problem, warm):
    """``stage_loop="while"``: the loop on constants, gradients from the KKT system."""
    sg = lax.stop_gradient
    weights = jax.tree.map(lambda a: jnp.asarray(a, problem.s0.dtype), weights)
    sol = _solve(cfg, sg(weights), sg(problem), None if warm is None else sg(warm))
    x_u = _kkt_point(cfg, weights, problem, sol.warm)
    T = cfg.horizon
    u = x_u[: 2 * T].reshape(T, 2)
    d = x_u[2 * T:]
    qp = _build_qp(cfg, weights, problem)
    s_new = jnp.concatenate([problem.s0[None], qp.S0 + qp.Su @ x_u[: 2 * T]], axis=0)
    s = sol.s + (s_new - sg(s_new))  # the loop's values, the derivative of the states' map
    stats = sol.stats._replace(objective=sol.stats.objective + (
        (obj := objective(cfg, weights, problem, s, u, d)) - sg(obj)))
    return NRMPSolution(s=s, u=u, d=d, warm=sol.warm, stats=stats)


def _repolished_x(cfg: NRMPConfig, weights: NRMPWeights, problem: NRMPProblem, warm: NRMPWarm):
    """The unscaled KKT point of the active set that the (unscaled) iterate ``warm`` suggests,
    as a differentiable function of ``weights`` and ``problem``."""
    sq = _scaled_qp(cfg, weights, problem)
    sg = lax.stop_gradient
    x = sg(warm.x) / sq.D
    z = sq.E * sg(warm.z)
    y = sq.cs * sg(warm.y) / sq.E
    x_p, _, _, _ = _polish_iterate(cfg, sq, x, z, y, sg(warm.rho_scale))
    return sq.D * x_p


def _kkt_point(cfg, weights, problem, warm):
    """``warm.x`` (the loop's solution) with the tangent of :func:`_repolished_x` (custom JVP:
    the KKT system is only formed when differentiating; reverse mode transposes it)."""
    return _kkt_point_cj(cfg, weights, problem, warm)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _kkt_point_cj(cfg, weights, problem, warm):
    return warm.x


@_kkt_point_cj.defjvp
def _kkt_point_jvp(cfg, primals, tangents):
    weights, problem, warm = primals
    dw, dp, _ = tangents
    _, dx = jax.jvp(lambda w, p: _repolished_x(cfg, w, p, warm), (weights, problem), (dw, dp))
    return warm.x, dx


def _solve(
    cfg: NRMPConfig, weights: NRMPWeights, problem: NRMPProblem, warm: NRMPWarm | None = None
) -> NRMPSolution:
    T = cfg.horizon
    n_box, n_h = _num_rows(cfg)
    dtype = problem.s0.dtype
    if warm is None:
        warm = init_warm(cfg, problem)

    sq = _scaled_qp(cfg, weights, problem)
    qp, D, E, cs = sq.qp, sq.D, sq.E, sq.cs
    P, q, A, lo, hi, c, b = sq.P, sq.q, sq.A, sq.lo, sq.hi, sq.c, sq.b
    At = A.T  # (n, m), the layout in which ``x @ At`` is a fast matvec on CPU
    is_hinge, rho_rows = sq.is_hinge, sq.rho_rows
    sigma = jnp.asarray(cfg.sigma, dtype)
    alpha = jnp.asarray(cfg.alpha, dtype)
    n = 3 * T

    x = warm.x / D
    z = E * warm.z
    y = cs * warm.y / E
    # Keep the warm start's z feasible for the current box (bounds may have changed).
    z = jnp.where(is_hinge, z, jnp.clip(z, lo, hi))

    def residuals(x, z, y):
        Ax = A @ x
        Px = P @ x
        Aty = At @ y
        r_p = jnp.max(jnp.abs(Ax - z))
        r_d = jnp.max(jnp.abs(Px + q + Aty))
        n_p = jnp.maximum(jnp.max(jnp.abs(Ax)), jnp.max(jnp.abs(z)))
        n_d = jnp.maximum(jnp.maximum(jnp.max(jnp.abs(Px)), jnp.max(jnp.abs(Aty))), jnp.max(jnp.abs(q)))
        return r_p, r_d, n_p, n_d

    iters_per_stage = cfg.iterations // cfg.stages
    one = jnp.ones((1,), dtype)
    eye_n = jnp.eye(n, dtype=dtype)

    def admm_stage(x, z, y, rho_scale, stage_idx):
        # OSQP's rho adaptation (not for the first stage: it keeps the warm start's rho).
        r_p, r_d, n_p, n_d = jax.tree.map(lax.stop_gradient, residuals(x, z, y))
        tiny = jnp.asarray(1e-10, dtype)
        ratio = jnp.sqrt(
            (r_p / jnp.maximum(n_p, tiny) + tiny) / (r_d / jnp.maximum(n_d, tiny) + tiny)
        )
        new_scale = jnp.clip(rho_scale * ratio, 1e-6 / cfg.rho, 1e6 / cfg.rho)
        rho_scale = lax.stop_gradient(jnp.where(stage_idx > 0, new_scale, rho_scale))
        rho = rho_rows * rho_scale
        # Per stage one explicit inverse and one combined matrix, so that an iteration is two
        # small dense matvecs and one fused elementwise update (no solves inside the loop):
        #   x~ = K^{-1} (A^T (rho z - y) - q) = G [rho z - y; 1].
        Kinv = _spd_inverse(P + sigma * eye_n + At @ (rho[:, None] * A))
        G = Kinv @ jnp.concatenate([At, -q[:, None]], axis=1)  # (n, m + 1)
        x_of = lambda z, y: G @ jnp.concatenate([rho * z - y, one])  # noqa: E731

        def it(carry, _):
            x, z, y = carry
            xt = x_of(z, y)
            zt = xt @ At
            x_new = alpha * xt + (1.0 - alpha) * x
            v = alpha * zt + (1.0 - alpha) * z
            z_new = _prox(v + y / rho, lo, hi, c, b, rho, is_hinge)
            y_new = y + rho * (v - z_new)
            return (x_new, z_new, y_new), None

        (x, z, y), _ = lax.scan(it, (x, z, y), None, length=iters_per_stage, unroll=cfg.unroll)
        return x, z, y, rho_scale

    def polish(x, z, y, rho_scale):
        return _polish_iterate(cfg, sq, x, z, y, rho_scale)

    def stage(carry, stage_idx):
        x, z, y, rho_scale, done, used = carry

        def run(carry):
            x, z, y, rho_scale, done, used = carry
            x, z, y, rho_scale = admm_stage(x, z, y, rho_scale, stage_idx)
            used = used + iters_per_stage
            if cfg.polish_steps > 0 and cfg.early_exit:
                x, z, y, done = polish(x, z, y, rho_scale)
            return x, z, y, rho_scale, done, used

        if cfg.polish_steps > 0 and cfg.early_exit:
            # Skip the remaining stages once a polished solution is accepted (a verified KKT
            # point of the convex QP): unbatched a real branch, under vmap a select.
            return lax.cond(done, lambda c: c, run, carry), None
        return run(carry), None

    carry = (x, z, y, warm.rho_scale.astype(dtype), jnp.zeros((), bool), jnp.zeros((), jnp.int32))
    if cfg.stage_loop == "while" and cfg.polish_steps > 0 and cfg.early_exit:
        # The same stages, stopped at the exit (under vmap: once the whole batch has exited).
        def w_body(c):
            k, carry = c
            return k + 1, stage(carry, k)[0]

        _, (x, z, y, rho_scale, polished, used) = lax.while_loop(
            lambda c: (c[0] < cfg.stages) & ~c[1][4], w_body, (jnp.zeros((), jnp.int32), carry))
    else:
        (x, z, y, rho_scale, polished, used), _ = lax.scan(stage, carry, jnp.arange(cfg.stages))
    if cfg.polish_steps > 0 and not cfg.early_exit:
        x, z, y, polished = polish(x, z, y, rho_scale)

    # Unscale.
    x_u = D * x
    z_u = z / E
    y_u = E * y / cs
    u = x_u[: 2 * T].reshape(T, 2)
    d = x_u[2 * T :]
    s = jnp.concatenate([problem.s0[None].astype(dtype), qp.S0 + qp.Su @ x_u[: 2 * T]], axis=0)

    # Residuals from the scaled matrices (three matvecs), unscaled row/column-wise.
    ax = x @ At
    r_p = jnp.max(jnp.abs((ax - z) / E))
    r_d = jnp.max(jnp.abs((P @ x + q + At @ y) / (cs * D)))
    Ax = (ax / E)[:n_box]
    viol = jnp.max(jnp.maximum(jnp.maximum(qp.lo[:n_box] - Ax, Ax - qp.hi[:n_box]), 0.0))
    stats = NRMPStats(
        iterations=used,
        primal_residual=r_p,
        dual_residual=r_d,
        objective=objective(cfg, weights, problem, s, u, d),
        rho=rho_scale * cfg.rho,
        constraint_violation=viol,
        polished=polished,
    )
    return NRMPSolution(s=s, u=u, d=d, warm=NRMPWarm(x_u, z_u, y_u, rho_scale), stats=stats)


class StandardQP(NamedTuple):
    """NRMP as a standard-form QP ``min 1/2 v^T Q v + q^T v  s.t.  G v <= h`` (no equalities)."""

    Q: jax.Array  # (n + m_h, n + m_h)
    q: jax.Array  # (n + m_h,)
    G: jax.Array  # (2 m_box + 2 m_h, n + m_h)
    h: jax.Array  # (2 m_box + 2 m_h,)


def standard_form(cfg: NRMPConfig, weights: NRMPWeights, problem: NRMPProblem) -> StandardQP:
    """The QP :func:`solve` solves, for an external QP solver (e.g. ``qpax``, a benchmark).

    The variables are ``v = [u (2T), d (T), t (T K)]``: each squared-hinge penalty
    ``c_j / 2 min(a_j x + b_j, 0)^2`` becomes ``c_j / 2 t_j^2`` with a slack ``t_j >= 0``,
    ``t_j >= -(a_j x + b_j)``; the box rows ``lo <= A x <= hi`` become two inequalities each.
    ``v[:2T]`` reshaped to ``(T, 2)`` is NRMP's ``u`` and ``v[2T:3T]`` its ``d`` (the objective
    differs from :func:`objective` by a constant).
    """
    qp = _build_qp(cfg, weights, problem)
    n_box, n_h = _num_rows(cfg)
    n = qp.P.shape[0]
    dtype = qp.P.dtype
    A_b, A_h = qp.A[:n_box], qp.A[n_box:]
    Q = jnp.zeros((n + n_h, n + n_h), dtype).at[:n, :n].set(qp.P)
    Q = Q.at[n:, n:].set(jnp.diag(qp.c[n_box:]))
    q = jnp.concatenate([qp.q, jnp.zeros((n_h,), dtype)])
    Z = jnp.zeros((n_box, n_h), dtype)
    I = jnp.eye(n_h, dtype=dtype)
    G = jnp.concatenate([
        jnp.concatenate([A_b, Z], 1),
        jnp.concatenate([-A_b, Z], 1),
        jnp.concatenate([-A_h, -I], 1),
        jnp.concatenate([jnp.zeros((n_h, n), dtype), -I], 1),
    ], 0)
    h = jnp.concatenate([qp.hi[:n_box], -qp.lo[:n_box], qp.b[n_box:], jnp.zeros((n_h,), dtype)])
    return StandardQP(Q, q, G, h)


def objective(cfg: NRMPConfig, weights: NRMPWeights, problem: NRMPProblem, s, u, d):
    """The NRMP objective (see the module docstring) at given ``s: (T+1,3)``, ``u: (T,2)``, ``d: (T,)``."""
    dtype = s.dtype
    f = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    q_s = jnp.broadcast_to(f(weights.q_s), (3,))
    track = jnp.sum((q_s[None, :] * (s - problem.s_ref)) ** 2)
    speed = jnp.sum((f(weights.p_u) * (u[:, 0] - problem.v_ref)) ** 2)
    prox = 0.5 * f(weights.bk) * jnp.sum((s - problem.s_bar) ** 2)
    dist = -f(weights.eta) * jnp.sum(d)
    pts, lam, mu_h, w, _ = _masked_obstacles(problem)
    gap = jnp.sum(lam * (s[1:, None, :2] - pts), axis=-1) - mu_h - d[:, None]
    if problem.lam_th is not None:
        g = jnp.where(problem.mask, problem.lam_th, 0.0)
        gap = gap + g * (s[1:, None, 2] - problem.s_bar[1:, None, 2])
    hinge = 0.5 * f(weights.rho_1) * jnp.sum(w * jnp.minimum(gap, 0.0) ** 2)
    return track + speed + prox + dist + hinge
