"""Prediction: GMM scatter statistics against the mixture, slow points, ablations, fitting."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfneupan_jax import prediction as Q

_predict = jax.jit(Q.predict, static_argnums=0)


def _mixture_moments(means, variances, weights):
    w = np.asarray(weights) / np.sum(weights)
    mu = float(np.sum(w * np.asarray(means)))
    var = float(np.sum(w * (np.asarray(variances) + np.asarray(means) ** 2)) - mu**2)
    return mu, var


@pytest.mark.parametrize("preset", ["sim", "real"])
def test_gmm_offsets_match_the_mixture(preset):
    cfg = Q.gmm_config(preset)
    M = 500
    rng = np.random.default_rng(0)
    pts = jnp.asarray(rng.uniform(-5, 5, (M, 2)).astype(np.float32))
    ang = rng.uniform(-np.pi, np.pi, M)
    speed = rng.uniform(0.5, 2.0, M)
    vel = jnp.asarray(np.stack([speed * np.cos(ang), speed * np.sin(ang)], 1).astype(np.float32))
    out = _predict(cfg, jax.random.PRNGKey(1), pts, vel, jnp.ones(M, bool))
    assert bool(out.mask.all())
    # recover o and the along-track distance from the geometry alone
    d = np.asarray(vel) / speed[:, None]
    perp = np.stack([-d[:, 1], d[:, 0]], 1)
    rel = np.asarray(out.points) - np.asarray(pts)[:, None, :]
    o = np.einsum("mnk,mk->mn", rel, perp)
    along = np.einsum("mnk,mk->mn", rel, d)
    j = np.arange(1, cfg.num_steps + 1)
    np.testing.assert_allclose(along, speed[:, None] * cfg.dt * j[None, :], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(o, np.asarray(out.offsets), atol=1e-4)
    o = o.reshape(-1)  # 10,000 samples
    mu, var = _mixture_moments(cfg.means, cfg.variances, cfg.weights)
    se_mu = np.sqrt(var / o.size)
    assert abs(o.mean() - mu) < 5 * se_mu
    assert abs(o.var() - var) < 0.05 * var
    # the whole distribution: Kolmogorov-Smirnov distance to the mixture CDF (1% level ~ 0.016)
    from scipy.stats import norm

    grid = np.sort(o)
    mix_cdf = sum(w * norm.cdf(grid, m, np.sqrt(v))
                  for m, v, w in zip(cfg.means, cfg.variances, np.asarray(cfg.weights) / sum(cfg.weights)))
    emp = np.arange(1, o.size + 1) / o.size
    assert np.max(np.abs(emp - mix_cdf)) < 0.02


def test_sample_gmm_component_moments():
    key = jax.random.PRNGKey(3)
    o = np.asarray(Q.sample_gmm(key, (200_000,), (0.0, 1.0, -2.0), (0.01, 0.04, 0.09), (0.2, 0.5, 0.3)))
    for m_k, v_k, w_k in [(0.0, 0.01, 0.2), (1.0, 0.04, 0.5), (-2.0, 0.09, 0.3)]:
        sel = np.abs(o - m_k) < 0.5 + 3 * np.sqrt(v_k) - 0.5  # 3 sigma window, no overlap
        assert abs(sel.mean() - w_k) < 0.01
        assert abs(o[sel].mean() - m_k) < 0.01
        assert abs(o[sel].var() - v_k * 0.973) < 0.1 * v_k  # variance of a 3-sigma-truncated normal


def test_slow_points_produce_no_virtual_points():
    cfg = Q.gmm_config("sim")
    pts = jnp.zeros((4, 2))
    vel = jnp.asarray([[0.29, 0.0], [0.0, 0.1], [0.0, 0.0], [0.31, 0.0]], jnp.float32)
    out = _predict(cfg, jax.random.PRNGKey(0), pts, vel, jnp.asarray([True, True, True, True]))
    m = np.asarray(out.mask)
    assert not m[:3].any() and m[3].all()
    assert np.all(np.asarray(out.points)[:3] == 0.0)
    out = _predict(cfg, jax.random.PRNGKey(0), pts, vel, jnp.asarray([True, True, True, False]))
    assert not np.asarray(out.mask).any()  # masked-out points predict nothing


def test_constant_velocity_and_none_modes():
    pts = jnp.asarray([[1.0, 2.0]])
    vel = jnp.asarray([[1.0, -0.5]])
    cv = _predict(Q.PredictionConfig(mode="constant_velocity"), jax.random.PRNGKey(0), pts, vel,
                  jnp.ones(1, bool))
    j = np.arange(1, 21)[:, None]
    np.testing.assert_allclose(np.asarray(cv.points[0]), [1.0, 2.0] + 0.1 * j * np.array([1.0, -0.5]),
                               rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(cv.step[0]), np.arange(1, 21))
    none = _predict(Q.PredictionConfig(mode="none"), jax.random.PRNGKey(0), pts, vel, jnp.ones(1, bool))
    assert not np.asarray(none.mask).any()


def test_step_size_override_and_seeding():
    cfg = Q.PredictionConfig(step_size=0.25, num_steps=4)
    pts, vel = jnp.zeros((1, 2)), jnp.asarray([[0.0, 2.0]])
    a = _predict(cfg, jax.random.PRNGKey(7), pts, vel, jnp.ones(1, bool))
    b = _predict(cfg, jax.random.PRNGKey(7), pts, vel, jnp.ones(1, bool))
    c = _predict(cfg, jax.random.PRNGKey(8), pts, vel, jnp.ones(1, bool))
    np.testing.assert_allclose(np.asarray(a.points[0, :, 1]), 0.25 * np.arange(1, 5), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(a.points), np.asarray(b.points))
    assert not np.array_equal(np.asarray(a.points), np.asarray(c.points))


def test_config_validation():
    with pytest.raises(ValueError):
        Q.PredictionConfig(mode="kalman")
    with pytest.raises(ValueError):
        Q.PredictionConfig(means=(0.0,), variances=(0.1, 0.1), weights=(1.0,))
    with pytest.raises(ValueError):
        Q.gmm_config("mars")


def test_fit_gmm_recovers_a_known_mixture():
    rng = np.random.default_rng(0)
    true = Q.GMM_PRESETS["sim"]
    comp = rng.choice(3, size=6000, p=true["weights"])
    o = np.asarray(true["means"])[comp] + np.sqrt(true["variances"][0]) * rng.normal(size=6000)
    fit = Q.fit_gmm(o, n_components=3, seed=0)
    order = np.argsort(fit["means"])
    np.testing.assert_allclose(np.asarray(fit["means"])[order], [-0.1, 0.0, 0.1], atol=0.02)
    np.testing.assert_allclose(np.asarray(fit["weights"])[order], [0.3, 0.4, 0.3], atol=0.06)
    np.testing.assert_allclose(fit["variances"], 0.002, rtol=0.5)
    Q.PredictionConfig(**fit)  # a valid preset


def test_lateral_deviations_of_a_circle():
    # constant speed on a circle of radius R: the offset after j steps is R (1 - cos(j w dt))
    R, w, dt = 5.0, 0.2, 0.1
    t = np.arange(100) * dt
    pos = R * np.stack([np.sin(w * t), 1 - np.cos(w * t)], 1)
    dev = Q.lateral_deviations(pos, dt, horizon=3)
    th = np.arange(1, 4) * w * dt
    expected = R * (1 - np.cos(th))
    np.testing.assert_allclose(dev.reshape(-1, 3)[5:-5].mean(0), expected, rtol=0.02)
    assert Q.lateral_deviations(np.zeros((50, 2)), dt, 3).size == 0  # a static track: none
