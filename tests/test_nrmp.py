"""NRMP against an independent cvxpy (CLARABEL) model, plus autodiff/jit/vmap/masking checks.

The cvxpy model is written from the math (states as variables, the linearized unicycle dynamics
as explicit equality constraints, its Jacobians derived here in numpy), not from the solver's
condensed matrices.
"""

import dataclasses
import functools

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfneupan_jax import nrmp

CFG = nrmp.NRMPConfig()
WEIGHTS = nrmp.NRMPWeights()
FAMILIES = ("obstacles", "speed", "accel", "reverse", "mixed")


# ----------------------------------------------------------------------------------------------
# Independent reference
# ----------------------------------------------------------------------------------------------


def unicycle_jacobians(s_bar, u_bar, dt):
    """Forward-Euler unicycle linearized by hand: s' = A s + B u + c, exact at the nominal."""
    T = u_bar.shape[0]
    A = np.zeros((T, 3, 3))
    B = np.zeros((T, 3, 2))
    c = np.zeros((T, 3))
    for k in range(T):
        th, v = s_bar[k, 2], u_bar[k, 0]
        A[k] = np.eye(3)
        A[k, 0, 2] = -dt * v * np.sin(th)
        A[k, 1, 2] = dt * v * np.cos(th)
        B[k] = [[dt * np.cos(th), 0.0], [dt * np.sin(th), 0.0], [0.0, dt]]
        f = np.array([v * np.cos(th), v * np.sin(th), u_bar[k, 1]])
        c[k] = s_bar[k] + dt * f - A[k] @ s_bar[k] - B[k] @ u_bar[k]
    return A, B, c


def cvxpy_solve(cfg, w, pb):
    """Returns (objective, s, u, d) from CLARABEL on the NRMP problem."""
    T, dt = cfg.horizon, cfg.dt
    s_bar, u_bar = np.asarray(pb.s_bar, float), np.asarray(pb.u_bar, float)
    A, B, c = unicycle_jacobians(s_bar[:-1], u_bar, dt)
    s = cp.Variable((T + 1, 3))
    u = cp.Variable((T, 2))
    d = cp.Variable(T)
    umin, umax = np.array(cfg.u_min), np.array(cfg.u_max)
    da = np.array(cfg.a_max) * dt
    cons = [s[0] == np.asarray(pb.s0, float)]
    cons += [s[k + 1] == A[k] @ s[k] + B[k] @ u[k] + c[k] for k in range(T)]
    cons += [u >= umin[None], u <= umax[None]]
    if cfg.first_rate:
        cons += [cp.abs(u[0] - np.asarray(pb.u_prev, float)) <= da]
    cons += [cp.abs(u[1:] - u[:-1]) <= da[None]]
    cons += [d >= float(w.d_min), d <= float(w.d_max)]
    qs = np.broadcast_to(np.asarray(w.q_s, float), (3,))
    obj = cp.sum_squares(cp.multiply(np.tile(qs, (T + 1, 1)), s - np.asarray(pb.s_ref, float)))
    obj += cp.sum_squares(float(w.p_u) * (u[:, 0] - np.asarray(pb.v_ref, float)))
    obj += float(w.bk) / 2 * cp.sum_squares(s - s_bar) - float(w.eta) * cp.sum(d)
    mask = np.asarray(pb.mask)
    ts, idx = np.nonzero(mask)
    if len(ts):
        lam = np.asarray(pb.lam, float)[ts, idx]
        pts = np.asarray(pb.points, float)[ts, idx]
        gap = (
            cp.multiply(lam[:, 0], s[ts + 1, 0] - pts[:, 0])
            + cp.multiply(lam[:, 1], s[ts + 1, 1] - pts[:, 1])
            - np.asarray(pb.mu_h, float)[ts, idx]
            - d[ts]
        )
        if pb.lam_th is not None:  # first-order heading term of the clearance estimate
            g = np.asarray(pb.lam_th, float)[ts, idx]
            gap = gap + cp.multiply(g, s[ts + 1, 2] - s_bar[ts + 1, 2])
        wts = np.asarray(pb.weights, float)[ts, idx]
        obj += float(w.rho_1) / 2 * cp.sum(cp.multiply(wts, cp.square(cp.neg(gap))))
    prob = cp.Problem(cp.Minimize(obj), cons)
    prob.solve(solver="CLARABEL")
    assert prob.status == "optimal", prob.status
    return prob.value, s.value, u.value, d.value


# ----------------------------------------------------------------------------------------------
# Instances
# ----------------------------------------------------------------------------------------------


def make_instance(rng, cfg, family, heading=False):
    """A random feasible instance; each family is built so that some constraint/penalty binds.

    ``heading``: also a random heading sensitivity ``lam_th`` (DUNE-like magnitude, up to about
    the robot's half-diagonal) on the obstacle rows.
    """
    T, K, dt = cfg.horizon, cfg.max_points, cfg.dt
    umin, umax, amax = map(np.array, (cfg.u_min, cfg.u_max, cfg.a_max))
    s0 = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-np.pi, np.pi)])
    u_prev = np.array([rng.uniform(0.0, 6.0), rng.uniform(-1.0, 1.0)])
    u_bar = np.zeros((T, 2))
    cur = u_prev.copy()
    for k in range(T):
        cur = np.clip(cur + rng.uniform(-0.5, 0.5, 2) * amax * dt, umin, umax)
        u_bar[k] = cur
    s_bar = np.zeros((T + 1, 3))
    s_bar[0] = s0
    for k in range(T):
        th = s_bar[k, 2]
        s_bar[k + 1] = s_bar[k] + dt * np.array(
            [u_bar[k, 0] * np.cos(th), u_bar[k, 0] * np.sin(th), u_bar[k, 1]]
        )
    tt = np.arange(T + 1) * dt
    v_r = rng.uniform(2.0, 6.0)
    head = s0[2] + rng.uniform(-0.5, 0.5)
    off = rng.normal(0.0, 0.5, 2)
    fwd = np.array([np.cos(head), np.sin(head)])
    n_real = rng.integers(1, K + 1, size=T)
    if family == "speed":  # reference far beyond u_max: v saturates at u_max
        u_prev[0] = 7.6
        v_r = 12.0
        n_real = np.zeros(T, int)
    elif family == "accel":  # start from rest towards a fast reference: rate bound binds
        u_prev[0] = 0.0
        v_r = 8.0
        n_real = rng.integers(0, 2, size=T)
    elif family == "reverse":  # reference behind: v saturates at the reverse limit
        u_prev[0] = -0.5
        v_r = -4.0
        n_real = np.zeros(T, int)
    elif family == "mixed":  # obstacles together with a fast reference
        v_r = rng.uniform(6.0, 10.0)
    s_ref = np.concatenate([s0[None, :2] + off + v_r * tt[:, None] * fwd, np.full((T + 1, 1), head)], 1)
    v_ref = np.full(T, v_r)
    mask = np.arange(K)[None, :] < n_real[:, None]
    ang = rng.uniform(-np.pi, np.pi, (T, K))
    direction = np.stack([np.cos(ang), np.sin(ang)], -1)
    radius = rng.uniform(0.8, 2.5, (T, K, 1))
    points = s_bar[1:, None, :2] + radius * direction
    lam_norm = rng.uniform(0.7, 1.0, (T, K))
    lam = -lam_norm[..., None] * direction  # DUNE-like: points from the obstacle to the robot
    mu_h = lam_norm * rng.uniform(0.6, 1.0, (T, K))
    weights = rng.uniform(0.5, 1.5, (T, K))
    lam_th = rng.uniform(-1.3, 1.3, (T, K)) if heading else None
    return nrmp.NRMPProblem(
        s0=s0, s_bar=s_bar, u_bar=u_bar, s_ref=s_ref, v_ref=v_ref, u_prev=u_prev,
        points=points, lam=lam, mu_h=mu_h, weights=weights, mask=mask, lam_th=lam_th,
    )


def to_jax(pb, dtype=jnp.float32):
    return pb._replace(
        **{f: jnp.asarray(getattr(pb, f), dtype) for f in pb._fields if f not in ("mask", "lam_th", "v_min")},
        mask=jnp.asarray(pb.mask, bool),
        lam_th=None if pb.lam_th is None else jnp.asarray(pb.lam_th, dtype),
        v_min=None if pb.v_min is None else jnp.asarray(pb.v_min, dtype),
    )


def stack(pbs, dtype=jnp.float32):
    return jax.tree.map(lambda *a: jnp.stack(a), *[to_jax(p, dtype) for p in pbs])


def binding(cfg, w, pb, u, d, s, tol=1e-5):
    """Which constraints/penalties are active in a (reference) solution."""
    da = np.array(cfg.a_max) * cfg.dt
    rates = np.diff(np.concatenate([np.asarray(pb.u_prev)[None], u]), axis=0)
    mask = np.asarray(pb.mask)
    gap = np.sum(np.asarray(pb.lam) * (s[1:, None, :2] - np.asarray(pb.points)), -1)
    gap = gap - np.asarray(pb.mu_h) - d[:, None]
    if pb.lam_th is not None:
        gap = gap + np.asarray(pb.lam_th) * (s[1:, None, 2] - np.asarray(pb.s_bar)[1:, None, 2])
    return {
        "speed": bool(np.any(u[:, 0] >= cfg.u_max[0] - tol)),
        "reverse": bool(np.any(u[:, 0] <= cfg.u_min[0] + tol)),
        "accel": bool(np.any(np.abs(rates) >= da[None] - tol)),
        "obstacles": bool(np.any(mask & (gap < -1e-3))),
    }


@pytest.fixture(scope="module")
def reference_set():
    rng = np.random.default_rng(12345)
    fams = [FAMILIES[i % len(FAMILIES)] for i in range(30)]
    pbs = [make_instance(rng, CFG, f) for f in fams]
    refs = [cvxpy_solve(CFG, WEIGHTS, p) for p in pbs]
    return fams, pbs, refs


@pytest.fixture(scope="module")
def heading_set():
    """Instances with a nonzero heading sensitivity ``lam_th`` on the obstacle rows."""
    rng = np.random.default_rng(54321)
    fams = [("obstacles", "mixed", "accel")[i % 3] for i in range(15)]
    pbs = [make_instance(rng, CFG, f, heading=True) for f in fams]
    refs = [cvxpy_solve(CFG, WEIGHTS, p) for p in pbs]
    return fams, pbs, refs


@pytest.fixture(scope="module")
def jsolve():
    return jax.jit(nrmp.solve, static_argnums=0)


@functools.partial(jax.jit, static_argnums=0)
def vsolve(cfg, w, batch, warm=None):
    """The batched solve, jitted once for the module: the tests that solve the 30 instances of
    ``reference_set`` under one config share its compiled program."""
    if warm is None:
        return jax.vmap(lambda p: nrmp.solve(cfg, w, p))(batch)
    return jax.vmap(lambda p, wm: nrmp.solve(cfg, w, p, wm))(batch, warm)


# ----------------------------------------------------------------------------------------------
# Tests
# ----------------------------------------------------------------------------------------------


def test_objective_function_matches_cvxpy_value(reference_set, heading_set):
    pairs = list(zip(reference_set[1][:6], reference_set[2][:6]))
    pairs += list(zip(heading_set[1][:4], heading_set[2][:4]))
    for pb, (val, s, u, d) in pairs:
        with jax.enable_x64(True):
            ours = nrmp.objective(CFG, WEIGHTS, to_jax(pb, jnp.float64), jnp.asarray(s), jnp.asarray(u), jnp.asarray(d))
        np.testing.assert_allclose(float(ours), val, rtol=1e-6, atol=1e-6)


def test_instances_bind_what_they_claim(reference_set):
    fams, pbs, refs = reference_set
    for fam, pb, (_, s, u, d) in zip(fams, pbs, refs):
        act = binding(CFG, WEIGHTS, pb, u, d, s)
        if fam == "mixed":
            continue
        assert act[fam], (fam, act)
    # every kind of activity occurs somewhere in the set
    assert all(any(binding(CFG, WEIGHTS, p, r[2], r[3], r[1])[k] for p, r in zip(pbs, refs)) for k in FAMILIES[:4])


def test_heading_term_binds(heading_set):
    """The heading instances are not trivially the plain ones: lam_th changes the optimum."""
    _, pbs, refs = heading_set
    moved = [
        np.max(np.abs(u - cvxpy_solve(CFG, WEIGHTS, pb._replace(lam_th=None))[2])) > 1e-2
        for pb, (_, _, u, _) in zip(pbs[:5], refs[:5])
    ]
    assert sum(moved) >= 3, moved


@pytest.mark.parametrize("which", ["plain", "heading"])
def test_matches_cvxpy_at_default_iterations(reference_set, heading_set, which):
    fams, pbs, refs = reference_set if which == "plain" else heading_set
    sol = vsolve(CFG, WEIGHTS, stack(pbs))
    obj_err, u_err, viol = [], [], []
    for i, (val, s, u, d) in enumerate(refs):
        obj_err.append(abs(float(sol.stats.objective[i]) - val) / max(abs(val), 1.0))
        u_err.append(float(np.max(np.abs(np.asarray(sol.u[i]) - u))))
        viol.append(float(sol.stats.constraint_violation[i]))
    obj_err, u_err, viol = map(np.array, (obj_err, u_err, viol))
    bad = np.nonzero((obj_err > 1e-3) | (u_err > 1e-2) | (viol > 1e-3))[0]
    assert bad.size == 0, [(fams[i], obj_err[i], u_err[i], viol[i]) for i in bad]


def test_per_coordinate_q_s_and_batched_weights():
    rng = np.random.default_rng(7)
    pbs = [make_instance(rng, CFG, f) for f in ("obstacles", "mixed", "speed", "obstacles")]
    ws = [
        nrmp.NRMPWeights(q_s=np.array([0.5, 0.3, 0.1]), p_u=0.6, eta=10.0, rho_1=200.0, d_min=0.05, d_max=0.8, bk=0.2),
        nrmp.NRMPWeights(q_s=np.array([0.4, 0.4, 0.4]), p_u=0.4, eta=15.0, rho_1=400.0, d_min=0.1, d_max=1.0, bk=0.1),
        nrmp.NRMPWeights(q_s=np.array([1.0, 1.0, 0.2]), p_u=0.2, eta=5.0, rho_1=100.0, d_min=0.1, d_max=0.5, bk=0.0),
        nrmp.NRMPWeights(q_s=np.array([0.2, 0.6, 0.3]), p_u=0.8, eta=20.0, rho_1=800.0, d_min=0.2, d_max=1.2, bk=0.05),
    ]
    wb = jax.tree.map(lambda *a: jnp.asarray(np.stack(a), jnp.float32), *ws)
    sol = jax.jit(jax.vmap(lambda w, p: nrmp.solve(CFG, w, p)))(wb, stack(pbs))
    for i, (w, pb) in enumerate(zip(ws, pbs)):
        val, s, u, d = cvxpy_solve(CFG, w, pb)
        assert abs(float(sol.stats.objective[i]) - val) <= 1e-3 * max(abs(val), 1.0)
        assert np.max(np.abs(np.asarray(sol.u[i]) - u)) <= 1e-2
        assert float(sol.stats.constraint_violation[i]) <= 1e-3


def test_vmap_equals_single_solves(jsolve, reference_set):
    _, pbs, _ = reference_set
    batched = vsolve(CFG, WEIGHTS, stack(pbs))
    for i, pb in enumerate(pbs[:10]):
        single = jsolve(CFG, WEIGHTS, to_jax(pb))
        # Same stages run and the same polished optimum; batched matmuls round differently, which
        # the weakly curved last turn rate (curvature ~ (q_s dt)^2) amplifies to ~1e-4.
        assert int(batched.stats.iterations[i]) == int(single.stats.iterations)
        np.testing.assert_allclose(np.asarray(batched.u[i]), np.asarray(single.u), atol=5e-4)
        np.testing.assert_allclose(np.asarray(batched.d[i]), np.asarray(single.d), atol=1e-4)


def test_no_recompile_when_point_count_changes():
    traces = []

    def counted(cfg, w, p):
        traces.append(1)  # Python side effect: runs once per trace
        return nrmp.solve(cfg, w, p)

    f = jax.jit(counted, static_argnums=0)
    rng = np.random.default_rng(5)
    pb = to_jax(make_instance(rng, CFG, "obstacles"))
    for n in (0, 1, 4, CFG.max_points):
        mask = jnp.broadcast_to(jnp.arange(CFG.max_points)[None, :] < n, pb.mask.shape)
        jax.block_until_ready(f(CFG, WEIGHTS, pb._replace(mask=mask)).u)
    assert len(traces) == 1
    assert f._cache_size() == 1


def _nan_padded(pb):
    """NaN in every masked slot (what a caller may leave in the padding)."""
    keep = pb.mask
    return pb._replace(points=jnp.where(keep[..., None], pb.points, jnp.nan),
                       lam=jnp.where(keep[..., None], pb.lam, jnp.nan),
                       mu_h=jnp.where(keep, pb.mu_h, jnp.nan),
                       weights=jnp.where(keep, pb.weights, jnp.nan))


def test_masked_nan_points_do_not_propagate(jsolve):
    rng = np.random.default_rng(11)
    pb = to_jax(make_instance(rng, CFG, "obstacles"))
    dirty = _nan_padded(pb)
    clean = jsolve(CFG, WEIGHTS, pb)
    sol = jsolve(CFG, WEIGHTS, dirty)
    for leaf in jax.tree.leaves(sol):
        assert np.all(np.isfinite(np.asarray(leaf, float)))
    np.testing.assert_allclose(np.asarray(sol.u), np.asarray(clean.u), atol=1e-6)
    # (gradients through NaN-padded slots: the finite-difference test below pads with NaN)


def test_first_control_free_of_the_rate_bound_matches_cvxpy():
    """``first_rate=False`` (the reference NeuPAN's NRMP): no rate row between ``u_prev`` and
    ``u_0``. From rest towards a fast reference the first control jumps past ``a_max dt`` and
    matches the cvxpy model without that row; the later rate rows still hold."""
    cfg = dataclasses.replace(CFG, first_rate=False)
    rng = np.random.default_rng(77)
    pbs = [make_instance(rng, cfg, f) for f in ("accel", "accel", "mixed", "obstacles")]
    sol = vsolve(cfg, WEIGHTS, stack(pbs))
    da = np.array(cfg.a_max) * cfg.dt
    for i, pb in enumerate(pbs):
        val, s, u, d = cvxpy_solve(cfg, WEIGHTS, pb)
        ours = np.asarray(sol.u[i])
        assert abs(float(sol.stats.objective[i]) - val) / max(abs(val), 1.0) <= 1e-3
        assert np.max(np.abs(ours - u)) <= 1e-2
        assert np.all(np.abs(np.diff(ours, axis=0)) <= da[None] + 1e-3)
    for i in (0, 1):  # from rest: v_0 beyond the bound the default would keep
        assert float(sol.u[i, 0, 0]) - float(pbs[i].u_prev[0]) > 2 * da[0]


def test_step_reverse_bound_matches_cvxpy_with_that_box():
    """``NRMPProblem.v_min`` (the planner's per-step reverse bound) raises the box's lower ``v``
    bound: on instances whose reference pulls the robot backwards the solution keeps ``v >=
    v_min`` and matches the cvxpy model whose box starts at ``v_min``; ``v_min`` below the
    config's bound changes nothing."""
    rng = np.random.default_rng(78)
    pbs = [make_instance(rng, CFG, f) for f in ("reverse", "reverse", "mixed")]
    assert min(float(np.min(cvxpy_solve(CFG, WEIGHTS, pb)[2][:, 0])) for pb in pbs[:2]) < -0.1
    raised = [pb._replace(v_min=np.float64(0.0)) for pb in pbs]
    sol = vsolve(CFG, WEIGHTS, stack(raised))
    box = dataclasses.replace(CFG, u_min=(0.0, CFG.u_min[1]))
    for i, pb in enumerate(pbs):
        val, s, u, d = cvxpy_solve(box, WEIGHTS, pb)
        ours = np.asarray(sol.u[i])
        assert np.min(ours[:, 0]) >= -1e-3
        assert abs(float(sol.stats.objective[i]) - val) / max(abs(val), 1.0) <= 1e-3
        assert np.max(np.abs(ours - u)) <= 1e-2
    low = vsolve(CFG, WEIGHTS, stack([pb._replace(v_min=np.float64(-5.0)) for pb in pbs]))
    free = vsolve(CFG, WEIGHTS, stack(pbs))
    np.testing.assert_allclose(np.asarray(low.u), np.asarray(free.u), atol=1e-6)


def test_no_obstacles_pure_tracking(jsolve):
    rng = np.random.default_rng(2)
    pb = to_jax(make_instance(rng, CFG, "mixed"))
    pb = pb._replace(mask=jnp.zeros_like(pb.mask))
    sol = jsolve(CFG, WEIGHTS, pb)
    val, s, u, d = cvxpy_solve(CFG, WEIGHTS, pb)
    assert np.max(np.abs(np.asarray(sol.u) - u)) <= 1e-2
    np.testing.assert_allclose(np.asarray(sol.d), WEIGHTS.d_max, atol=1e-3)


def test_warm_start_converges_at_least_as_well():
    cfg = dataclasses.replace(CFG, iterations=40, stages=2, polish_steps=0)
    f = jax.jit(nrmp.solve, static_argnums=0)
    rng = np.random.default_rng(21)
    for fam in ("obstacles", "mixed", "accel"):
        pb = make_instance(rng, CFG, fam)
        _, _, u_ref, d_ref = cvxpy_solve(CFG, WEIGHTS, pb)
        pj = to_jax(pb)
        cold = f(cfg, WEIGHTS, pj, nrmp.init_warm(cfg, pj))  # what warm=None uses
        warm = f(cfg, WEIGHTS, pj, cold.warm)  # restart from the previous solution
        err = lambda sol: max(np.max(np.abs(np.asarray(sol.u) - u_ref)), np.max(np.abs(np.asarray(sol.d) - d_ref)))  # noqa: E731
        res = lambda sol: max(float(sol.stats.primal_residual), float(sol.stats.dual_residual))  # noqa: E731
        assert err(warm) <= err(cold) + 1e-6
        assert res(warm) <= res(cold) + 1e-6


@pytest.mark.slow  # two more batched compilations; the early exit itself is what the cvxpy tests solve with
def test_early_exit_matches_the_full_budget(reference_set):
    """The early exit (a polished, fixed-point KKT solution ends the solve) returns the optimum
    the full iteration budget reaches, with fewer iterations; warm-started it exits after the
    first stage."""
    fams, pbs, refs = reference_set
    batch = stack(pbs)
    early = vsolve(CFG, WEIGHTS, batch)
    full = vsolve(dataclasses.replace(CFG, early_exit=False), WEIGHTS, batch)
    assert np.all(np.asarray(full.stats.iterations) == CFG.iterations)
    its = np.asarray(early.stats.iterations)
    assert np.all(its % (CFG.iterations // CFG.stages) == 0) and np.all(its <= CFG.iterations)
    assert np.mean(its) < 0.5 * CFG.iterations
    np.testing.assert_allclose(np.asarray(early.stats.objective), np.asarray(full.stats.objective),
                               rtol=1e-4, atol=1e-4)
    assert np.max(np.abs(np.asarray(early.u) - np.asarray(full.u))) <= 1e-2
    rewarm = vsolve(CFG, WEIGHTS, batch, early.warm)
    assert np.all(np.asarray(rewarm.stats.polished))
    assert np.all(np.asarray(rewarm.stats.iterations) == CFG.iterations // CFG.stages)
    assert np.max(np.abs(np.asarray(rewarm.u) - np.asarray(early.u))) <= 1e-3


def test_gradients_match_finite_differences_float64():
    with jax.enable_x64(True):
        rng = np.random.default_rng(31)
        pb = to_jax(make_instance(rng, CFG, "obstacles"), jnp.float64)
        assert not bool(pb.mask.all())
        pb = _nan_padded(pb)  # NaN padding must not reach the solution or its gradient
        probe_u = jnp.asarray(rng.normal(size=(CFG.horizon, 2)))
        probe_d = jnp.asarray(rng.normal(size=(CFG.horizon,)))
        w0 = nrmp.NRMPWeights(*(jnp.asarray(v, jnp.float64) for v in WEIGHTS))
        w0 = w0._replace(q_s=jnp.asarray([0.4, 0.4, 0.4]))

        def loss(w, s0):
            sol = nrmp.solve(CFG, w, pb._replace(s0=s0))
            return jnp.sum(probe_u * sol.u) + jnp.sum(probe_d * sol.d), sol.stats.polished

        # one compiled program for the gradient and the finite differences' values
        vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))
        f = lambda w, s0: vg(w, s0)[0][0]  # noqa: E731
        (_, polished), (gw, gs0) = vg(w0, pb.s0)
        assert bool(polished)  # at the polished (active-set) solution
        h = 1e-5
        for name in ("rho_1", "eta", "d_max", "bk", "p_u"):
            v = getattr(w0, name)
            fd = (f(w0._replace(**{name: v + h}), pb.s0) - f(w0._replace(**{name: v - h}), pb.s0)) / (2 * h)
            np.testing.assert_allclose(float(getattr(gw, name)), float(fd), rtol=1e-4, atol=1e-6, err_msg=name)
        for j in range(3):
            e = jnp.zeros(3).at[j].set(h)
            fd = (f(w0._replace(q_s=w0.q_s + e), pb.s0) - f(w0._replace(q_s=w0.q_s - e), pb.s0)) / (2 * h)
            np.testing.assert_allclose(float(gw.q_s[j]), float(fd), rtol=1e-4, atol=1e-6, err_msg=f"q_s[{j}]")
            fd = (f(w0, pb.s0 + e) - f(w0, pb.s0 - e)) / (2 * h)
            np.testing.assert_allclose(float(gs0[j]), float(fd), rtol=1e-4, atol=1e-6, err_msg=f"s0[{j}]")


@pytest.mark.slow  # three float64/batched gradient compilations; the planner's rollouts differentiate it by default
def test_while_stage_loop_gradients_are_the_scans(reference_set):
    """Reverse mode through ``stage_loop="while"`` (the loop on constants, a custom JVP on the
    returned KKT point) gives the scan's gradient: float64 to 1e-7 on a polished instance (the
    scan's matches finite differences, test_gradients_match_finite_differences_float64), and
    batched in float32 on the reference instances."""
    wcfg = dataclasses.replace(CFG, stage_loop="while")
    with jax.enable_x64(True):
        rng = np.random.default_rng(31)
        pb = _nan_padded(to_jax(make_instance(rng, CFG, "obstacles"), jnp.float64))
        probe_u = jnp.asarray(rng.normal(size=(CFG.horizon, 2)))
        probe_d = jnp.asarray(rng.normal(size=(CFG.horizon,)))
        w0 = nrmp.NRMPWeights(*(jnp.asarray(v, jnp.float64) for v in WEIGHTS))._replace(
            q_s=jnp.asarray([0.4, 0.4, 0.4]))

        def loss(cfg):
            def f(w, s0):
                sol = nrmp.solve(cfg, w, pb._replace(s0=s0))
                return jnp.sum(probe_u * sol.u) + jnp.sum(probe_d * sol.d)
            return jax.jit(jax.grad(f, argnums=(0, 1)))(w0, pb.s0)

        (gw, gs0), (gw_w, gs0_w) = loss(CFG), loss(wcfg)
        for name in ("rho_1", "eta", "d_max", "bk", "p_u", "q_s"):
            np.testing.assert_allclose(np.asarray(getattr(gw_w, name)), np.asarray(getattr(gw, name)),
                                       rtol=1e-7, atol=1e-10, err_msg=f"while {name}")
        np.testing.assert_allclose(np.asarray(gs0_w), np.asarray(gs0), rtol=1e-7, atol=1e-10)
    _, pbs, _ = reference_set
    batch = stack(pbs)
    probe = jnp.asarray(np.random.default_rng(5).normal(size=(CFG.horizon, 2)), jnp.float32)

    def grads(cfg):
        f = lambda w, pb: jnp.sum(probe * nrmp.solve(cfg, w, pb).u)  # noqa: E731
        return jax.jit(jax.vmap(jax.grad(f), in_axes=(None, 0)))(WEIGHTS, batch)

    g_scan, g_loop = grads(CFG), grads(wcfg)
    polished = np.asarray(vsolve(CFG, WEIGHTS, batch).stats.polished)
    assert polished.sum() >= 20
    for name in ("rho_1", "eta", "d_max", "q_s", "p_u"):
        a, b = np.asarray(getattr(g_scan, name))[polished], np.asarray(getattr(g_loop, name))[polished]
        np.testing.assert_allclose(b, a, rtol=2e-3, atol=1e-4 * max(1.0, np.abs(a).max()), err_msg=name)


def test_polish_active_set_is_linearly_independent():
    """Box and rate rows pinning the same control (e.g. v_0 = v_max = v_prev + a_max dt) are
    deduplicated: the kept active rows have full rank and span the same affine set."""
    T = 6
    rng = np.random.default_rng(17)
    I = np.eye(2 * T)
    rate = I - np.eye(2 * T, k=-2)
    for _ in range(200):
        box = rng.random((T, 2)) < 0.4
        rt = rng.random((T, 2)) < 0.5
        keep = np.asarray(nrmp._independent_box_rows(jnp.asarray(box), jnp.asarray(rt)))
        assert not np.any(keep & ~box)
        rows_all = np.concatenate([I[box.reshape(-1)], rate[rt.reshape(-1)]])
        rows_kept = np.concatenate([I[keep.reshape(-1)], rate[rt.reshape(-1)]])
        r = np.linalg.matrix_rank(rows_all) if len(rows_all) else 0
        assert len(rows_kept) == r  # independent
        if r:
            assert np.linalg.matrix_rank(rows_kept) == r  # same span


def test_polish_succeeds_on_degenerate_accel_instances():
    """From rest towards a fast reference, rate rows chain through box-active controls (dependent
    active rows): polishing must still succeed and give the optimum (without the deduplication,
    about half of these instances fell back to the ADMM iterate)."""
    rng = np.random.default_rng(4242)
    pbs = [make_instance(rng, CFG, "accel") for _ in range(8)]
    sol = jax.jit(jax.vmap(lambda p: nrmp.solve(CFG, WEIGHTS, p)))(stack(pbs))
    for i, pb in enumerate(pbs):
        val, s, u, d = cvxpy_solve(CFG, WEIGHTS, pb)
        assert binding(CFG, WEIGHTS, pb, u, d, s)["accel"]
        assert bool(sol.stats.polished[i]), i
        assert abs(float(sol.stats.objective[i]) - val) <= 1e-3 * max(abs(val), 1.0)
        assert np.max(np.abs(np.asarray(sol.u[i]) - u)) <= 1e-2


@pytest.mark.slow  # two more compilations; the planner's tests run the while loop
def test_while_stage_loop_equals_the_scan(reference_set):
    """``stage_loop="while"`` runs the same stages as the scan and stops at the exit: the same
    solutions unbatched and under vmap (where the batch stops once every element has exited),
    (its gradients: test_while_stage_loop_gradients_are_the_scans)."""
    _, pbs, _ = reference_set
    wcfg = dataclasses.replace(CFG, stage_loop="while")
    batch = stack(pbs)
    scan, loop = vsolve(CFG, WEIGHTS, batch), vsolve(wcfg, WEIGHTS, batch)
    np.testing.assert_array_equal(np.asarray(loop.stats.iterations), np.asarray(scan.stats.iterations))
    np.testing.assert_allclose(np.asarray(loop.u), np.asarray(scan.u), atol=1e-5)
    one = jax.jit(nrmp.solve, static_argnums=0)(wcfg, WEIGHTS, to_jax(pbs[0]))
    np.testing.assert_allclose(np.asarray(one.u), np.asarray(scan.u[0]), atol=5e-4)
    with pytest.raises(ValueError, match="stage_loop"):
        dataclasses.replace(CFG, stage_loop="fori")


def test_standard_form_is_the_same_qp():
    """``nrmp.standard_form`` (the QP handed to external solvers such as qpax) solved as a plain
    QP by CLARABEL gives the independent cvxpy model's solution."""
    rng = np.random.default_rng(17)
    pb = make_instance(rng, CFG, "obstacles")
    sq = jax.jit(nrmp.standard_form, static_argnums=0)(CFG, WEIGHTS, to_jax(pb))
    sq = jax.tree.map(lambda a: np.asarray(a, float), sq)
    v = cp.Variable(sq.q.shape[0])
    Q = 0.5 * (sq.Q + sq.Q.T) + 1e-9 * np.eye(len(sq.q))
    qp = cp.Problem(cp.Minimize(0.5 * cp.quad_form(v, cp.psd_wrap(Q)) + sq.q @ v), [sq.G @ v <= sq.h])
    qp.solve(solver="CLARABEL")
    assert qp.status == "optimal"
    _, _, u, d = cvxpy_solve(CFG, WEIGHTS, pb)
    T = CFG.horizon
    np.testing.assert_allclose(v.value[: 2 * T].reshape(T, 2), u, atol=2e-3)
    np.testing.assert_allclose(v.value[2 * T : 3 * T], d, atol=2e-3)
