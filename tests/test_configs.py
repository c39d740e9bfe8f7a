"""Smoke tests over every hydra config group option, and the eval scripts' pure helpers."""

import dataclasses
import importlib.util
import json
import math
import pathlib

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from mfneupan_jax.config import ConfigError
from mfneupan_jax import sim

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
PLANNERS = sorted(p.stem for p in (CONFIGS / "planner").glob("*.yaml"))


def _compose(name, overrides=()):
    with initialize_config_dir(config_dir=str(CONFIGS), version_base=None):
        return OmegaConf.to_container(compose(config_name=name, overrides=list(overrides)), resolve=False)


def _load_script(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "eval" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("planner", PLANNERS)
def test_every_planner_option_builds_its_controller(planner):
    cfg = _compose("run_irsim", [f"planner={planner}"])
    ctrl = sim.make_controller(planner, cfg["planner"], cfg["robot"])
    assert hasattr(ctrl, "act") and hasattr(ctrl, "reset")


def test_reference_preset_follows_the_reference_rules():
    """planner=neupan_ref: the reference NeuPAN's NRMP (no rate row between the last action and
    the first control, position-only rows, the full speed box) and its stop rule; neupan keeps
    the rate row."""
    ref = _compose("run_irsim", ["planner=neupan_ref"])
    own = _compose("run_irsim", ["planner=neupan"])
    ref_cfg = sim.make_controller("neupan_ref", ref["planner"], ref["robot"]).planner.cfg
    own_cfg = sim.make_controller("neupan", own["planner"], own["robot"]).planner.cfg
    assert not ref_cfg.limit_first_accel and not ref_cfg.nrmp_config.first_rate
    assert own_cfg.limit_first_accel and own_cfg.nrmp_config.first_rate
    assert ref_cfg.stop_policy == "stop" and not ref_cfg.heading_sensitivity and not ref_cfg.stall_policy
    assert ref_cfg.nrmp_config.u_min[0] == -ref_cfg.max_speed[0]


def test_default_and_static_presets_share_the_stall_break_the_reversing_rule_and_nrmp_rows():
    base = _compose("run_irsim", ["planner=mfneupan"])
    cfg = _compose("run_irsim", ["planner=mfneupan_static"])
    static = sim.make_controller("mfneupan_static", cfg["planner"], cfg["robot"]).mf
    default = sim.make_controller("mfneupan", base["planner"], base["robot"]).mf
    assert default.planner.cfg.stall_break_time == 2.0
    assert default.planner.cfg.reverse_heading_limit == pytest.approx(math.pi / 3)
    # position-only rows while moving, the heading term once stalled; no first-control rate row
    assert not default.planner.cfg.heading_sensitivity and default.planner.cfg.heading_sensitivity_stalled
    assert not default.planner.cfg.limit_first_accel and not default.planner.cfg.nrmp_config.first_rate
    assert static.perception_cfg.history_len == 30 and default.perception_cfg.history_len == 10
    assert static.perception_cfg.memory_len == 256 and default.perception_cfg.memory_len == 256
    # nothing else differs
    assert static.planner.cfg == default.planner.cfg
    assert static.perception_cfg == dataclasses.replace(default.perception_cfg, history_len=30)
    # the single-frame presets keep reversing and no break (the reference has neither)
    for name in ("neupan", "neupan_ref"):
        c = _compose("run_irsim", [f"planner={name}"])
        pc = sim.make_controller(name, c["planner"], c["robot"]).planner.cfg
        assert pc.stall_break_time == 0.0 and pc.reverse_heading_limit == pytest.approx(math.pi)
        assert not pc.guard_calm_reverse and pc.guard_calm_reverse_speed is None


@pytest.mark.parametrize("planner", PLANNERS)
def test_misspelled_planner_key_fails_loudly(planner):
    cfg = _compose("run_irsim", [f"planner={planner}"])
    bad = dict(cfg["planner"], ref_sped=3.0)
    with pytest.raises(ConfigError, match="ref_sped"):
        sim.make_controller(planner, bad, cfg["robot"])


@pytest.mark.parametrize(
    "name",
    ["run_irsim", "train_dune", "bench_latency", "run_suite", "fit_gmm", "compare_runs", "tune_weights",
     "tuning_table"],
)
def test_top_level_configs_compose(name):
    if not (CONFIGS / f"{name}.yaml").is_file():
        pytest.skip(f"no {name}.yaml")
    assert _compose(name)


@pytest.mark.parametrize("suite", sorted(p.stem for p in (CONFIGS / "suite").glob("*.yaml")))
def test_suite_worlds_and_routes_resolve(suite):
    cfg = _compose("run_suite", [f"suite={suite}"])
    for w in cfg["suite"]["worlds"]:
        world = (ROOT / w["world"]).resolve()
        if "shared" in world.parts and not world.is_file():
            pytest.skip("../shared is not beside this checkout")
        assert sim.resolve_world(world, CONFIGS / "worlds").is_file()
        if w.get("route"):
            route = sim.load_route(ROOT / w["route"])
            assert route.waypoints.shape[1] == 3


def test_suite_markdown_table_and_baseline(tmp_path):
    suite = _load_script("run_suite")
    base = tmp_path / "b.json"
    base.write_text(json.dumps({"cells": [{
        "world": "dyna_obs/diff", "point_velocities": "none", "episodes": 10, "success": 4,
        "collision": 2, "path_length_m_median_of_successes": 109.81, "planner_step_ms_median": 25.1}]}))
    ref = suite.load_baseline(base)[("dyna_obs/diff", "none")]
    summary = {"episodes": 10, "success": 9, "collision": 0, "timeout": 1,
               "path_length_m_median_of_successes": 101.234, "step_ms_median": 2.5, "step_ms_p95": 4.0}
    table = suite.markdown([{"world": "dyna_obs", "planner": "mfneupan", "summary": summary, "reference": ref}])
    row = table.splitlines()[-1]
    assert row == "| dyna_obs | mfneupan | 9/10 | 0 | 1 | 101.23 | 2.50 / 4.00 | 4/10 / 2, 109.81, 25.1 |"
    # with the summary's Wilson interval (as summarize() writes it) the success cell shows it
    summary["success_rate_ci95"] = [0.5958, 0.9821]
    table = suite.markdown([{"world": "dyna_obs", "planner": "mfneupan", "summary": summary, "reference": ref}])
    assert "| 9/10 (0.60-0.98) | 0 |" in table.splitlines()[-1]
    assert suite.load_baseline(tmp_path / "missing.json") == {}
