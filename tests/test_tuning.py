"""Tuning on world scenes: the estimators' standard errors against their sampling spread, CMA-ES
(evosax) on a closed-form problem, the loss's pieces, the fixed-length world rollout against the
batch engine's episodes, and the tuner on a world end to end (checkpoint and resume)."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfneupan_jax.sim import mjx_env as M
from mfneupan_jax.tuning import TuneConfig, cmaes, per_scene_mean, smoothed_gradient

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_smoothed_gradient_per_scene_standard_error_matches_its_spread():
    # scene b's loss is |theta - c_b|^2, whose smoothed gradient is 2 (theta - c_b): the estimate
    # scatters around 2 (theta - mean c) (from the scenes and the perturbations), and the standard
    # error it reports must match its scatter over independent draws
    B, P = 64, 2
    theta = jnp.array([0.3, -0.2])

    def estimate(k):
        c = jax.random.normal(jax.random.fold_in(k, 1), (B, P))
        loss = lambda th: jnp.sum((th - c[None]) ** 2, -1)  # noqa: E731  (M, B, P) -> (M, B)
        return smoothed_gradient(loss, theta, k, sigma=0.1, pairs=4, scenes=B), c

    ests = [estimate(jax.random.PRNGKey(i)) for i in range(200)]
    est, c = ests[0]
    assert np.all(np.abs(est.grad - 2 * (theta - c.mean(0))) < 4 * est.grad_se)
    assert est.perturbed_losses.shape == (8,) and est.grad_se.shape == (P,)
    spread = np.std([np.asarray(e.grad) for e, _ in ests], axis=0)
    mean_se = np.mean([np.asarray(e.grad_se) for e, _ in ests], axis=0)
    np.testing.assert_allclose(mean_se, spread, rtol=0.2)
    assert np.all(mean_se > 2 / np.sqrt(B))  # at least the scenes' share (std c = 1)
    assert float(est.loss_se) > 0


def test_per_scene_mean_and_one_scene():
    m, se = per_scene_mean(jnp.array([1.0, 3.0]))
    assert float(m) == 2.0 and float(se) == pytest.approx(np.std([1, 3], ddof=1) / np.sqrt(2))
    assert np.isnan(float(per_scene_mean(jnp.array([1.0]))[1]))


@jax.numpy_rank_promotion("allow")  # evosax broadcasts implicitly (this suite raises on that)
def test_cmaes_minimises_a_shifted_quadratic():
    c = jnp.array([1.0, -2.0, 0.5])
    strategy, params = cmaes(jnp.zeros(3), 0.5, 8)
    state = strategy.init(jax.random.PRNGKey(0), jnp.zeros(3), params)
    tell = jax.jit(lambda k, pop, f, s: strategy.tell(k, pop, f, s, params)[0])
    for g in range(80):
        k = jax.random.PRNGKey(g)
        pop, state = strategy.ask(k, state, params)
        state = tell(k, pop, jnp.sum((pop - c) ** 2, -1), state)
    np.testing.assert_allclose(strategy.get_mean(state), c, atol=1e-3)
    with pytest.raises(ValueError, match="population"):
        cmaes(jnp.zeros(2), 0.1, 1)
    assert TuneConfig(gradient="cmaes").gradient == "cmaes"
    with pytest.raises(ValueError, match="cmaes"):
        TuneConfig(gradient="adam")


def test_loss_terms_and_safe_norm():
    g = jax.grad(lambda x: M.safe_norm(x))(jnp.zeros(2))
    assert np.all(np.asarray(g) == 0.0)
    assert float(M.safe_norm(jnp.array([3.0, 4.0]))) == 5.0
    cfg = M.LossConfig(progress_weight=1.0, collision_weight=0.0, path_weight=0.5)
    loss, terms = M.loss_terms(jnp.array([4.0, 2.0]), jnp.array([5.0, 5.0]), jnp.zeros((2, 2)),
                               jnp.asarray(6.0), 10.0, cfg)
    assert float(terms["progress"]) == pytest.approx(0.3) and float(terms["path"]) == pytest.approx(0.6)
    assert float(loss) == pytest.approx(0.3 + 0.5 * 0.6)
    with pytest.raises(ValueError, match="path_weight"):
        M.LossConfig(path_weight=-1.0)


def _small_world_neupan(planner: str = "neupan"):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from mfneupan_jax import sim
    from mfneupan_jax.sim import mjx_world, worlds

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base=None):
        cfg = OmegaConf.to_container(compose(config_name="run_batch", overrides=[f"planner={planner}"]),
                                     resolve=True)
    pc = dict(cfg["planner"], pan_early_exit=False)
    spec = worlds.load_world(sim.resolve_world("random_dynamic", ROOT / "configs" / "worlds"))
    full = sim.build_route(np.asarray(spec.robot_start, np.float64),
                           None if spec.robot_goal is None else np.asarray(spec.robot_goal, np.float64), None)
    bp = mjx_world.batch_planner(planner, pc, cfg["robot"])
    return spec, bp, (spec, bp, full.waypoints, full.curve_style, full.min_radius)


@pytest.mark.slow  # compiles the tuner's world rollout and the batch runner (about 75 s on 2 cores)
def test_world_rollout_is_the_batch_engines_episode_cut_short():
    """make_world_rollout's episode of a key, cut at S steps, is make_batch_runner's episode of
    that key with max_steps=S; new weights run through the runner's compiled program."""
    from mfneupan_jax.sim import mjx_world

    spec, bp, args = _small_world_neupan()
    S = 12
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(2))
    params = bp.planner.params
    ro = jax.jit(jax.vmap(mjx_world.make_world_rollout(*args, steps=S), in_axes=(None, 0)))(params, keys)
    runner = mjx_world.make_batch_runner(*args, S, 0.1, slots=2, params_argument=True)
    strong = lambda t: jax.tree.map(lambda a: jnp.asarray(np.asarray(a)), t)  # noqa: E731
    ep = runner(keys, strong(params))  # (host arrays, as the tuner passes them: no weak types)
    for f in ("steps", "path_length", "final_distance", "min_clearance", "collision"):
        np.testing.assert_allclose(np.asarray(getattr(ro.episode, f)), np.asarray(getattr(ep, f)),
                                   atol=1e-4, err_msg=f)
    np.testing.assert_allclose(ro.dist_to_goal[:, -1], ep.final_distance, atol=1e-4)
    assert ro.dist_to_goal.shape == (2, S) and ro.actions.shape == (2, S, 2)
    assert float(jnp.max(ro.path_length)) > 1.0  # the robot drove
    heavy = params._replace(weights=params.weights._replace(eta=jnp.asarray(40.0, jnp.float32)))
    n = runner._cache_size()
    runner(keys, strong(heavy))
    assert runner._cache_size() == n  # new weights: no new compilation
    with pytest.raises(ValueError, match="DWA"):
        from mfneupan_jax.dwa import DWAPlanner

        mjx_world.make_world_rollout(spec, mjx_world.BatchPlanner(DWAPlanner()), *args[2:])


@pytest.mark.slow  # compiles the reverse pass of MfNeuPAN's world episode
def test_mfneupan_world_rollout_gradient_is_finite():
    """Perception is not differentiated (its cloud is data); its clustering distances gave NaN
    gradients once the robot met movers."""
    from mfneupan_jax.sim import mjx_world

    spec, bp, args = _small_world_neupan("mfneupan")
    ro = mjx_world.make_world_rollout(*args, steps=60)
    base = bp.planner.params
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(2) + 1_000_000)

    def loss(log_w):
        p = base._replace(weights=base.weights._replace(rho_1=jnp.exp(log_w[0]), d_max=jnp.exp(log_w[1])))
        r = jax.vmap(ro, in_axes=(None, 0))(p, keys)
        return jnp.mean(jax.vmap(lambda d, c, a, pl: M.loss_terms(d, c, a, pl, 50.0)[0])(
            r.dist_to_goal, r.clearance, r.actions, r.path_length))

    val, grad = jax.jit(jax.value_and_grad(loss))(jnp.log(jnp.array([400.0, 1.0])))
    assert np.isfinite(float(val)) and np.all(np.isfinite(np.asarray(grad)))


@pytest.mark.slow
def test_tune_weights_on_a_world_with_cmaes_checkpoints_and_resumes(tmp_path):
    """world= (the batch engine's scenes), CMA-ES; a one-generation run resumed to two keeps its
    first generation and adds the second (the generations' keys follow from the iteration).
    (Slow: three runs of the entry point, two of them compiling the batch engine, about two
    minutes; ``tests/test_mjx_env.py`` runs the entry point by default.)"""
    env = dict(os.environ, WANDB_MODE="disabled")
    args = [sys.executable, str(ROOT / "train" / "tune_weights.py"), "world=random_dynamic", "planner=neupan",
            "tune.pairs=1", "tune.batch=2", "tune.eval_batch=2", "world_steps=8", "eval_max_steps=20",
            "tune.gradient=cmaes", "progress_bar=false", "plot=false"]

    def tune(run_dir, *extra):
        res = subprocess.run([*args, *extra, f"hydra.run.dir={tmp_path / run_dir}"], cwd=tmp_path, env=env,
                             capture_output=True, text=True)
        return res, (json.loads((tmp_path / run_dir / "tune_weights.json").read_text())
                     if res.returncode == 0 else None)

    res, first = tune("first", "tune.iterations=1")
    assert res.returncode == 0, res.stderr[-3000:]
    assert "held-out scenes" in res.stdout and (tmp_path / "first" / "checkpoint.pkl").is_file()
    h = first["history"]
    assert len(h) == 1 and np.isfinite(h[0]["cma_step"]) and np.isnan(h[0]["grad_log_eta"])
    assert first["settings"]["eval_seeds"] == [0, 1] and first["settings"]["train_seeds_from"] == 1_000_000
    assert first["held_out_before"]["episodes"] == 2  # whole episodes of seeds 0, 1 (20 steps at most)
    assert all(0 < p <= 20 * 8.0 * 0.1 for p in first["held_out_scenes"]["before"]["path_length_m"])
    assert first["held_out_scenes"]["before"]["steps"] == [20, 20]
    ck = f"resume={tmp_path / 'first' / 'checkpoint.pkl'}"
    res, bad = tune("bad", "tune.iterations=2", "tune.sigma=0.3", ck)
    assert res.returncode == 2 and "other settings" in res.stderr
    res, resumed = tune("resumed", "tune.iterations=2", ck)
    assert res.returncode == 0, res.stderr[-3000:]
    assert len(resumed["history"]) == 2 and resumed["history"][0] == h[0]
    assert resumed["held_out_before"] == first["held_out_before"]  # from the checkpoint
    # the second generation starts where the first left the search mean
    assert resumed["history"][1]["rho_1"] == pytest.approx(first["tuned_weights"]["rho_1"], rel=1e-5)
    # tuned_weights.yaml is a planner preset: planner=neupan with the weights found
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    (tmp_path / "extra" / "planner").mkdir(parents=True)
    (tmp_path / "extra" / "planner" / "tuned.yaml").write_text((tmp_path / "resumed" / "tuned_weights.yaml").read_text())
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base=None):
        tuned = OmegaConf.to_container(compose("run_irsim", [f"hydra.searchpath=[file://{tmp_path / 'extra'}]",
                                                             "planner=tuned"]).planner, resolve=True)
        plain = OmegaConf.to_container(compose("run_irsim", ["planner=neupan"]).planner, resolve=True)
    assert tuned["weights"]["rho_1"] == pytest.approx(resumed["tuned_weights"]["rho_1"])
    assert tuned.pop("controller") == "neupan"  # what entry points build for planner=tuned
    assert {k: v for k, v in tuned.items() if k != "weights"} == {k: v for k, v in plain.items() if k != "weights"}
    from mfneupan_jax import sim

    assert sim.controller_name(None, dict(tuned, controller="neupan"), "tuned") == "neupan"
    assert sim.controller_name("dwa", {"controller": "neupan"}, "tuned") == "dwa"
    assert sim.controller_name(None, {}, "neupan") == "neupan"
    sim.make_controller("neupan", dict(tuned, controller="neupan"), None)  # the key is consumed
    # train/tuning_table.py: the comparison table's row of the run
    import importlib.util

    spec = importlib.util.spec_from_file_location("tuning_table", ROOT / "train" / "tuning_table.py")
    table = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(table)
    r = table.row(resumed)
    assert r["estimator"] == "cmaes" and r["rollouts_per_iteration"] == 2 * 3 and r["iterations"] == 2
    assert r["grad_over_se_median"] is None and r["before"] == "{success}/{collision}/{timeout}".format(
        **resumed["held_out_before"])
    assert "| cmaes (2 it.) | 2 x 6 |" in table.markdown([r])
