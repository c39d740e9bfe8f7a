"""PAN: the proximal alternating minimization of DUNE and NRMP within one control step.

Notation as in :mod:`mfneupan_jax.planner`: ``T`` horizon, ``N_d`` points, ``n_c`` DUNE
candidates per step, ``K = nrmp_max_num`` points per step given to NRMP, ``E`` robot edges.
Inputs: ``world: (T+1, N_d, 2)`` the points moved by ``t dt v``, ``step_valid: (T+1, N_d)``
which point constrains which step, ``pw: (N_d,)`` point weights, the nominal ``s_bar: (T+1, 3)``,
``u_bar: (T, 2)`` and the NRMP warm start.

Each iteration (at most ``iter_num``): transform the points to the robot frame at every nominal
state ``s_bar_t`` and run DUNE on the batch (``mu``; with ``dune_candidate_factor = c > 0``
only on the ``c K`` nearest by the exact polygon clearance), keep per step ``t = 1..T`` the
``K`` points of smallest estimated distance, form ``lambda = -R(th_bar_t) G^T mu``, ``mu^T h``
and the heading sensitivity ``lam_th = mu^T G (q_y, -q_x)``, solve NRMP and roll the controls
out from the pose: the next nominal. It stops early when the nominal moved less than
``iter_threshold`` (a ``lax.while_loop``; ``pan_early_exit=False`` runs a masked fixed-length
``fori_loop`` instead, for reverse-mode gradients).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from mfneupan_jax import nrmp as nrmp_lib
from mfneupan_jax.dune import DuneParams, dune_mu, polygon_clearance
from mfneupan_jax.robot import rollout, rotation, to_robot_frame

if TYPE_CHECKING:
    from mfneupan_jax.planner import PlannerConfig

__all__ = ["PanResult", "solve"]


class PanResult(NamedTuple):
    s_opt: jax.Array  # (T+1, 3) rollout of the last accepted NRMP controls
    sol: nrmp_lib.NRMPSolution  # the last accepted NRMP solution
    change: jax.Array  # nominal change of the last iteration run (m)
    min_distance: jax.Array  # DUNE clearance at the current pose (inf without points)
    used: jax.Array  # int32, iterations whose result was kept


def solve(cfg: "PlannerConfig", weights, dune: DuneParams, pose, u_prev, ref, world, step_valid,
          pw, s_bar, u_bar, warm, v_min=None, heading_gain=None) -> PanResult:
    """Runs PAN from the nominal ``(s_bar, u_bar)`` and warm start (see the module docstring).

    ``weights``: the NRMP weights of this step (``d_max``, ``q_s`` possibly relaxed);
    ``ref``: the reference (``s_ref``, ``v_ref``); ``u_prev``: the last executed action;
    ``v_min``: this step's lower bound of ``v`` (``None``: the config's);
    ``heading_gain``: a ``()`` factor on the heading sensitivity ``lam_th`` (``None``: 1), how
    ``heading_sensitivity_stalled`` turns it on only while the robot is stalled.
    """
    T, dt = cfg.receding, cfg.step_time
    ncfg = cfg.nrmp_config
    dtype = pose.dtype
    n_d = world.shape[1]
    K = cfg.nrmp_max_num
    k_sel = min(K, n_d)

    # DUNE candidates per step: the n_c points nearest by the exact polygon clearance (all N_d
    # when n_c = N_d). DUNE's estimate is within millimetres of that clearance, so its K nearest
    # are among them; the network then runs on (T+1, n_c) points instead of (T+1, N_d).
    n_c = n_d if cfg.dune_candidate_factor == 0 else min(n_d, cfg.dune_candidate_factor * K)

    def features(s_bar):
        q = to_robot_frame(world, s_bar)  # (T+1, N_d, 2)
        if n_c < n_d:
            rank = jnp.where(step_valid, polygon_clearance(q, dune.G, dune.h), jnp.inf)
            # (The barrier keeps XLA from turning this top_k into a full sort on CPU.)
            neg_rank, cand = lax.optimization_barrier(lax.top_k(-rank, n_c))  # (T+1, n_c)
            q = jnp.take_along_axis(q, cand[..., None], axis=1)
            c_valid = neg_rank > -jnp.inf
        else:
            cand = None  # the candidates are the N_d points themselves
            c_valid = step_valid
        mu = dune_mu(dune, q)  # (T+1, n_c, E)
        dist = jnp.sum(mu * (q @ dune.G.T - dune.h[None, None, :]), axis=-1)
        dist = jnp.where(c_valid & jnp.isfinite(dist), dist, jnp.inf)
        # Heading sensitivity of the estimate (mu fixed): d/dth R(th)^T (o - p) = (q_y, -q_x).
        dq = jnp.stack([q[..., 1], -q[..., 0]], axis=-1)
        lam_th = jnp.sum(mu * (dq @ dune.G.T), axis=-1)
        return (mu, lam_th, cand), dist

    def problem_for(s_bar, u_bar, mu, dist):
        d = dist[1:]
        neg, sel = lax.top_k(-d, k_sel)  # (T, k_sel) indices into the candidates
        sel_mask = jnp.isfinite(neg)
        gather = lambda a: jnp.take_along_axis(a, sel.reshape(sel.shape + (1,) * (a.ndim - 2)), axis=1)  # noqa: E731
        mu, lam_th, cand = mu
        orig = sel if cand is None else jnp.take_along_axis(cand[1:], sel, axis=1)  # into N_d
        o = jnp.take_along_axis(world[1:], orig[..., None], axis=1)  # (T, k, 2)
        m = gather(mu[1:])  # (T, k, E)
        g = jnp.take_along_axis(lam_th[1:], sel, axis=1)
        R = rotation(s_bar[1:, 2])  # (T, 2, 2)
        lam = -jnp.einsum("tij,tkj->tki", R, m @ dune.G)
        mu_h = m @ dune.h
        w = jnp.take_along_axis(jnp.broadcast_to(pw[None], (T, n_d)), orig, axis=1)
        if k_sel < K:
            padw = ((0, 0), (0, K - k_sel))
            o = jnp.pad(o, padw + ((0, 0),))
            lam = jnp.pad(lam, padw + ((0, 0),))
            mu_h, w, g = jnp.pad(mu_h, padw), jnp.pad(w, padw), jnp.pad(g, padw)
            sel_mask = jnp.pad(sel_mask, padw)
        o = jnp.where(sel_mask[..., None], o, 0.0)
        lam = jnp.where(sel_mask[..., None], lam, 0.0)
        mu_h = jnp.where(sel_mask, mu_h, 0.0)
        extra = {}
        if ((cfg.heading_sensitivity or cfg.heading_sensitivity_stalled)
                and "lam_th" in nrmp_lib.NRMPProblem._fields):
            g = jnp.where(sel_mask, g, 0.0)
            extra["lam_th"] = g if heading_gain is None else g * jnp.asarray(heading_gain, dtype)
        if v_min is not None:
            extra["v_min"] = jnp.asarray(v_min, dtype)
        return nrmp_lib.NRMPProblem(
            s0=pose, s_bar=s_bar, u_bar=u_bar, s_ref=ref.s_ref, v_ref=ref.v_ref,
            u_prev=u_prev.astype(dtype), points=o, lam=lam, mu_h=mu_h,
            weights=jnp.where(sel_mask, w, 0.0), mask=sel_mask, **extra,
        )

    def iterate(s_cur, u_cur, warm_cur):
        mu, dist = features(s_cur)
        sol = nrmp_lib.solve(ncfg, weights, problem_for(s_cur, u_cur, mu, dist), warm_cur)
        s_nxt = rollout(pose, sol.u, dt)
        # a stopping test only: its norm at 0 (the shared first state) has no derivative
        change = jnp.max(jnp.linalg.norm(lax.stop_gradient(s_nxt - s_cur), axis=-1))
        return sol, s_nxt, change, jnp.min(dist[0])

    def pan_iter(carry):
        s_cur, sol, _, _, _, used = carry
        new_sol, s_nxt, change, min_dist = iterate(s_cur, sol.u, sol.warm)
        return s_nxt, new_sol, change, min_dist, change < cfg.iter_threshold, used + 1

    # Early stop: a while loop, not a cond inside a fixed loop. Unbatched it skips the remaining
    # iterations; under vmap it runs until every element has stopped and keeps each stopped
    # element's result (a cond with a batched predicate would become a select that always runs
    # all iter_num iterations). A while loop is not reverse-differentiable: with
    # ``pan_early_exit=False`` the same iterations run in a fixed-length loop, each one kept only
    # while the early stop has not happened.
    def pan_cond(carry):
        return (carry[5] < cfg.iter_num) & ~carry[4]

    def pan_masked(_, carry):
        new = pan_iter(carry)
        go = pan_cond(carry)
        return jax.tree.map(lambda a, b: jnp.where(go, a, b), new, carry)

    # The carried solution starts as zeros holding the warm-start controls and ADMM state.
    shapes = jax.eval_shape(iterate, s_bar, u_bar, warm)
    sol_init = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes[0])._replace(
        u=u_bar, warm=warm
    )
    carry = (s_bar, sol_init, jnp.zeros((), dtype), jnp.asarray(jnp.inf, dtype),
             jnp.zeros((), bool), jnp.zeros((), jnp.int32))
    if cfg.pan_early_exit:
        carry = lax.while_loop(pan_cond, pan_iter, carry)
    else:
        carry = lax.fori_loop(0, cfg.iter_num, pan_masked, carry)
    s_opt, sol, change, min_distance, _, used = carry
    return PanResult(s_opt, sol, change, min_distance, used)
