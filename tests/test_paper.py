"""The paper's test cases (configs/worlds/paper_case*.yaml), the table helpers
(mfneupan_jax.sim.paper) and the eval/paper_tables.py entry point."""

import functools
import itertools
import json
import math
import pathlib
import subprocess
import sys

import numpy as np
import pytest
import yaml

from mfneupan_jax.sim import irsim_env as ie
from mfneupan_jax.sim import paper
from mfneupan_jax.sim.stats import mcnemar_exact

ROOT = pathlib.Path(__file__).resolve().parents[1]
WORLDS = ROOT / "configs" / "worlds"
CASES = [1, 2, 3, 4]
START, GOAL = (0.0, 20.0), (97.5, 20.0)


def _world(k):
    return WORLDS / f"paper_case{k}.yaml"


def _route(k):
    return WORLDS / "routes" / f"paper_case{k}.yaml"


# ---------------------------------------------------------------------------- worlds and routes


@pytest.mark.parametrize("k", CASES)
def test_case_world_and_route_build(k):
    raw = yaml.safe_load(_world(k).read_text())
    robot = raw["robot"][0]
    assert robot["shape"] == {"name": "rectangle", "length": 1.6, "width": 2.0}
    assert robot["sensors"][0]["has_velocity"] is True
    route = ie.load_route(_route(k))
    length = float(np.sum(np.linalg.norm(np.diff(route.waypoints[:, :2], axis=0), axis=1)))
    assert length == pytest.approx(paper.ROUTE_OPTIMUM_M)
    np.testing.assert_allclose(route.waypoints[0], robot["state"])
    np.testing.assert_allclose(route.waypoints[-1], robot["goal"])
    env = ie.make_env(_world(k), seed=0)
    try:
        assert env.robot.lidar.number == 100 and env.robot.lidar.range_max == 10
        assert np.isclose(env.robot.lidar.angle_range, math.pi, atol=1e-6)
        assert any(o.static for o in env.obstacle_list) and any(not o.static for o in env.obstacle_list)
        full = ie.build_route(ie._robot_pose(env), env.robot.goal, route)
        assert full.waypoints.shape == (2, 3)  # the route's first waypoint is the start
        env.step(np.zeros((2, 1)))
    finally:
        env.end(0)


@functools.cache
def _scene(k, seed):
    """(total obstacle area, distance of the nearest obstacle to the start and to the goal)."""
    import shapely  # noqa: PLC0415 - comes with irsim

    env = ie.make_env(_world(k), seed=seed)
    try:
        geoms = [o.geometry for o in env.obstacle_list]
        area = sum(g.area for g in geoms)
        d_start = min(g.distance(shapely.Point(*START)) for g in geoms)
        d_goal = min(g.distance(shapely.Point(*GOAL)) for g in geoms)
        return area, d_start, d_goal, ie._clearance(env)
    finally:
        env.end(0)


@pytest.mark.parametrize("k", CASES)
def test_start_and_goal_clear_zones(k):
    for seed in range(5):
        _, d_start, d_goal, clearance = _scene(k, seed)
        assert d_start > 4.0 and d_goal > 4.0, (k, seed)
        assert clearance > 3.0


def test_difficulty_rises_with_the_case():
    areas = [np.mean([_scene(k, s)[0] for s in range(5)]) for k in CASES]
    assert all(a < b for a, b in itertools.pairwise(areas)), areas
    counts = [sum(int(g["number"]) for g in yaml.safe_load(_world(k).read_text())["obstacle"]) for k in CASES]
    assert all(a < b for a, b in itertools.pairwise(counts)), counts


# ---------------------------------------------------------------------------- table helpers


def _ep(seed, result, path=0.0):
    return {"seed": seed, "success": result == "success", "collision": result == "collision",
            "timeout": result == "timeout", "path_length_m": path}


# a: seeds 0-3 success (100, 102, 104), collision; b: success, timeout, success (101, 99), success (105)
EPS_A = [_ep(0, "success", 100.0), _ep(1, "success", 102.0), _ep(2, "success", 104.0), _ep(3, "collision", 20.0)]
EPS_B = [_ep(0, "success", 101.0), _ep(1, "timeout", 30.0), _ep(2, "success", 99.0), _ep(3, "success", 105.0)]


def test_cell_stats_by_hand():
    s = paper.cell_stats(EPS_A, n_boot=2000, seed=0)
    assert (s["episodes"], s["success"], s["collision"], s["timeout"], s["path_n"]) == (4, 3, 1, 0, 3)
    # Wilson 95 %, z = 1.959964: 3/4 -> (0.3006, 0.9544), 1/4 -> (0.0456, 0.6994), 0/4 -> (0, 0.4899)
    np.testing.assert_allclose(s["success_ci"], [0.30064, 0.95441], atol=1e-4)
    np.testing.assert_allclose(s["collision_ci"], [0.04559, 0.69936], atol=1e-4)
    np.testing.assert_allclose(s["timeout_ci"], [0.0, 0.48990], atol=1e-4)
    assert s["path_mean_m"] == pytest.approx(102.0)
    lo, hi = s["path_ci_m"]
    assert 100.0 <= lo < 102.0 < hi <= 104.0
    # resampling three values: 1 of the 27 equally likely resamples is (100, 100, 100), more than
    # 2.5 %, so the interval's ends are the extreme means 100 and 104
    assert (lo, hi) == (100.0, 104.0)
    assert paper.bootstrap_mean_interval([101.5]) == (101.5, 101.5)
    assert paper.bootstrap_mean_interval([]) is None
    assert paper.bootstrap_mean_interval([1.0, 3.0], seed=3) == paper.bootstrap_mean_interval([1.0, 3.0], seed=3)
    none = paper.cell_stats([_ep(0, "timeout")])
    assert none["path_mean_m"] is None and none["path_ci_m"] is None


def test_paper_values():
    assert paper.paper_value("I", "MfNeuPAN", 4) == 125.20
    assert paper.paper_value("I", "NeuPAN", 4) == paper.FAIL
    assert paper.paper_value("II", "GMM Model", 3) is None  # the paper's Table II has cases 1-2
    assert paper.paper_value("III", None, 1) is None
    with pytest.raises(KeyError, match="no column"):
        paper.paper_value("III", "TEB", 1)


def test_check_tables_and_plan_cells():
    tables = paper.check_tables(
        {"I": {"cases": ["case1", "case2"], "columns": [{"variant": "ref", "paper": "NeuPAN"},
                                                        {"variant": "mf", "paper": "MfNeuPAN"}]},
         "II": {"cases": ["case1"], "columns": [{"variant": "mf_none", "paper": "No Prediction"},
                                                {"variant": "dwa", "paper": None}]}},
        cases={"case1", "case2"}, variants={"ref", "mf", "mf_none", "dwa"})
    assert [t["name"] for t in tables] == ["I", "II"]
    for bad, match in [({"IV": {"cases": ["case1"], "columns": []}}, "the paper has tables"),
                       ({"I": {"cases": ["case7"], "columns": [{"variant": "mf"}]}}, "case7"),
                       ({"I": {"cases": ["case1"], "columns": [{"variant": "teb"}]}}, "unknown variant 'teb'"),
                       ({"I": {"cases": ["case1"], "columns": [{"variant": "mf", "paper": "GMM Model"}]}},
                        "no column 'GMM Model'"),
                       ({"I": {"cases": ["case1"], "columns": []}}, "non-empty columns"),
                       ({"I": {"cases": ["case1"], "columns": [{"variant": "mf"}], "compare": "pairs"}},
                        "compare: 'pairs' is not one of")]:
        with pytest.raises(ValueError, match=match):
            paper.check_tables(bad, {"case1"}, {"mf"})

    # mf and mf_none compose to the same config: one shared cell per case; dwa cannot run
    def config_of(case, v):
        return None if v == "dwa" else (("neupan_ref", {"a": 1}) if v == "ref" else ("mfneupan", {"p": "none"}))

    cells, cell_of = paper.plan_cells(tables, config_of)
    assert [(c["case"], c["variants"]) for c in cells] == [
        ("case1", ["ref"]), ("case1", ["mf", "mf_none"]), ("case2", ["ref"]), ("case2", ["mf"])]
    assert cell_of[("case1", "mf_none")] == cell_of[("case1", "mf")] == 1
    assert ("case1", "dwa") not in cell_of


def test_cell_key_and_reusable_cells():
    """An episode is reused only where everything that decides it matches; seeds are looked up
    one by one."""
    run = {"seeds": [0, 1], "max_steps": 50, "arrive_threshold": 0.1, "robot": {"length": 1.6},
           "engine": "mjx", "batch": 4, "chunk": 8, "confidence": 0.9, "log_level": "ERROR"}
    key = paper.cell_key("configs/worlds/w.yaml", None, "mfneupan", {"a": 1, "b": [1, 2]}, run)
    # dict order, the seeds, and settings that do not change episodes (confidence, log level), do not count
    assert key == paper.cell_key("configs/worlds/w.yaml", None, "mfneupan", {"b": [1, 2], "a": 1},
                                 {**run, "seeds": [5], "confidence": 0.5, "log_level": "INFO"})
    for changed in [dict(world="other.yaml"), dict(route="r.yaml"), dict(controller="neupan_ref"),
                    dict(planner={"a": 2, "b": [1, 2]}),
                    dict(run={**run, "batch": 16}), dict(run={**run, "chunk": 4}),
                    dict(run={**run, "max_steps": 60}), dict(run={**run, "robot": {"length": 2.0}}),
                    dict(run={**run, "engine": "irsim"}), dict(run={k: v for k, v in run.items() if k != "batch"})]:
        args = {"world": "configs/worlds/w.yaml", "route": None, "controller": "mfneupan",
                "planner": {"a": 1, "b": [1, 2]}, "run": run, **changed}
        assert paper.cell_key(**args) != key, changed
    # a key added later counts only away from the value that runs the code as before it existed
    mf = {"perception": {"history_len": 10}, "multiframe": {"mode": "union"}}
    added = {"perception": {"history_len": 10, "coast_len": 0, "coast_time": 5.0, "coast_min_speed": 0.3},
             "multiframe": {"mode": "union", "coast_guard": False, "reroute_tentative": True},
             "stall_break_rank": "clearance",
             "stall_break_clearance": None, "reroute_cells": 0, "reroute_cell": 0.35,
             "reroute_lookahead": 10.0, "reroute_clearance": 0.3, "reroute_margin": 1.0,
             "reroute_margin_cost": 4.0, "reroute_speed": 0.3, "reroute_keep": 0.5}
    assert paper.cell_key("w", None, "mfneupan", added, run) == paper.cell_key("w", None, "mfneupan", mf, run)
    for group, k, v in [("perception", "coast_len", 128), ("multiframe", "coast_guard", True),
                        ("perception", "coast_len", False), ("perception", "history_len", 3),
                        (None, "stall_break_rank", "reference"), (None, "stall_break_clearance", 0.4),
                        (None, "reroute_cells", 64), ("multiframe", "reroute_tentative", False)]:
        other = {**added, k: v} if group is None else {**added, group: {**added[group], k: v}}
        assert paper.cell_key("w", None, "mfneupan", other, run) != paper.cell_key("w", None, "mfneupan", mf, run)
    listed = {(None, k) for k in added if not isinstance(added[k], dict)}
    listed |= {(g, k) for g in added if isinstance(added[g], dict) for k in added[g]}
    assert set(paper.NEUTRAL_PLANNER_KEYS) <= listed
    # IR-SIM runs have no batch: its absence does not count there
    irsim = {**run, "engine": "irsim"}
    assert paper.cell_key("w", None, "c", {}, irsim) == paper.cell_key(
        "w", None, "c", {}, {k: v for k, v in irsim.items() if k not in ("batch", "chunk")})

    eps = [{"seed": 0, "result": "success"}, {"seed": 1, "result": "timeout"}]
    report = {"engine": "mjx", "settings": {k: v for k, v in run.items() if k != "seeds"} | {"seeds": [0, 1]},
              "cells": [{"world": "/root/x/configs/worlds/w.yaml", "route": None, "controller": "mfneupan",
                         "planner": {"a": 1, "b": [1, 2]}, "seeds": [0, 1], "engine": "mjx",
                         "episodes": eps, "summary": {"n": 2}, "wall_s": 3.0}]}
    rel = lambda p: None if p is None else p.split("/x/", 1)[-1]  # noqa: E731
    found = paper.reusable_cells([("old.json", report)], rel)
    assert list(found) == [key]
    assert found[key] == {"episodes": {0: eps[0], 1: eps[1]}, "source": {0: "old.json", 1: "old.json"},
                          "wall_s": {0: 1.5, 1: 1.5}, "summary": {"n": 2}}
    # a cell of seeds 1-2 takes seed 1 and runs seed 2
    part = paper.reused_part(found[key], [1, 2])
    assert part == {"episodes": {1: eps[1]}, "missing": [2], "sources": ["old.json"], "wall_s": 1.5,
                    "summary": {"n": 2}}
    assert paper.reused_part(None, [1, 2])["missing"] == [1, 2]
    # a later report's episode wins; a cell that reused seed 0 keeps naming the run that made it
    later = {**report, "cells": [{**report["cells"][0], "episodes": [{"seed": 0, "result": "collision"},
                                                                     {"seed": 3, "result": "success"}],
                                  "reused_from": "first.json", "reused_seeds": [0]}]}
    both = paper.reusable_cells([("old.json", report), ("second.json", later)], rel)[key]
    assert both["episodes"][0]["result"] == "collision" and sorted(both["episodes"]) == [0, 1, 3]
    assert both["source"] == {0: "first.json", 1: "old.json", 3: "second.json"}
    with pytest.raises(ValueError, match="not a paper_tables.json report"):
        paper.reusable_cells([("runs.json", {"episodes": []})])


def _synthetic():
    spec = {"name": "I", "title": "single vs multi", "cases": ["case1"],
            "columns": [{"variant": "a", "paper": "NeuPAN"}, {"variant": "b", "paper": "MfNeuPAN"},
                        {"variant": "c", "paper": None}],
            "left_out": []}
    cells = {("case1", "a"): EPS_A, ("case1", "b"): EPS_B}
    return paper.table_result(spec, lambda case, v: cells.get((case, v)), {"case1": 1})


def test_table_result_and_markdown():
    r = _synthetic()
    assert [row["variant"] for row in r["rows"]] == ["a", "b", "c"]
    assert r["rows"][2]["stats"] is None  # variant c was not run
    (cmp,) = r["comparisons"]  # only a vs b: c did not run
    assert (cmp["variant_a"], cmp["variant_b"]) == ("a", "b")
    assert cmp["only_a_success"] == [1] and cmp["only_b_success"] == [3]
    assert cmp["success_p_value"] == mcnemar_exact(1, 1) == 1.0
    # seeds both complete: 0 and 2; totals 204 (a) and 200 (b)
    assert cmp["path"]["seeds"] == [0, 2]
    assert cmp["path"]["ratio"] == pytest.approx(200.0 / 204.0 - 1.0)

    md = paper.markdown_table(r, command="python eval/paper_tables.py episodes=4", notes=["a note"])
    lines = md.splitlines()
    assert lines[0] == "### Table I: single vs multi"
    assert "`python eval/paper_tables.py episodes=4`" in lines
    lo, hi = paper.bootstrap_mean_interval([100.0, 102.0, 104.0])
    assert (f"| case1 | a | 3/4 (0.30-0.95) | 1/4 (0.05-0.70) | 0/4 (0.00-0.49) "
            f"| 102.00 ({lo:.2f}-{hi:.2f}), n=3 | 102.01 |") in lines
    assert "| case1 | c | not run | - | - | - | - |" in lines
    row = next(ln for ln in lines if ln.startswith("| case1 | a | b |"))
    assert row.startswith("| case1 | a | b | 3 / 3 | 1 / 1 | 1 | -2.0% (")
    assert row.endswith(", 2 |")
    assert lines[-1] == "a note"


def test_compare_first_pairs_each_column_with_the_first():
    spec = {"name": "II", "cases": ["case1"], "compare": "first",
            "columns": [{"variant": v} for v in ("a", "b", "a2")]}
    cells = {("case1", "a"): EPS_A, ("case1", "b"): EPS_B, ("case1", "a2"): EPS_A}
    r = paper.table_result(spec, lambda case, v: cells.get((case, v)))
    assert [(c["variant_a"], c["variant_b"]) for c in r["comparisons"]] == [("a", "b"), ("a", "a2")]
    assert r["comparisons"][1]["success_p_value"] == 1.0 and r["comparisons"][1]["path"]["ratio"] == 0.0
    # all pairs by default; none against a first column that did not run
    assert len(paper.table_result({**spec, "compare": "all"}, lambda case, v: cells.get((case, v)))
               ["comparisons"]) == 3
    del cells[("case1", "a")]
    assert paper.table_result(spec, lambda case, v: cells.get((case, v)))["comparisons"] == []


def test_left_out_columns_and_figure(tmp_path):
    spec = {"name": "III", "title": "others", "cases": ["case1", "case3"],
            "columns": [{"variant": "a", "paper": "NeuPAN"}], "left_out": ["RDA Planner"]}
    r = paper.table_result(spec, lambda case, v: EPS_A, {"case1": 1, "case3": 3})
    assert r["left_out"] == [{"column": "RDA Planner", "paper": {"case1": 103.22, "case3": None}}]
    assert "RDA Planner is left out (not implemented here); the paper's values: case1: 103.22." in \
        paper.markdown_table(r)
    fig = paper.results_figure([_synthetic(), r], title="synthetic")
    axes = fig.get_axes()
    assert len(axes) == 4  # two cases x (success, path)
    # case1: bars for a and b (c did not run); heights 3/4 and 3/4
    heights = [p.get_height() for p in axes[0].patches]
    assert heights == pytest.approx([0.75, 0.75])
    fig.savefig(tmp_path / "t.png")
    assert (tmp_path / "t.png").stat().st_size > 1000


# ---------------------------------------------------------------------------- the entry point


def _run(*args, cwd):
    return subprocess.run([sys.executable, str(ROOT / "eval" / "paper_tables.py"), *args,
                           "progress_bar=false", f"hydra.run.dir={cwd}/h"],
                          capture_output=True, text=True, cwd=cwd, check=False)


def _paper_tables_module():
    """eval/paper_tables.py as a module (its helpers, without running it)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("paper_tables", ROOT / "eval" / "paper_tables.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_unavailable_reads_the_controller_a_preset_names():
    """A preset that extends another and names its controller (the tuner's presets) runs as
    that controller; an unregistered one is left out with the reason."""
    mod = _paper_tables_module()
    assert mod.unavailable("no_such_preset") == "no configs/planner/no_such_preset.yaml"
    assert mod.unavailable("mfneupan") is None
    assert mod.unavailable("mfneupan", {"controller": "mfneupan"}) is None
    assert mod.unavailable("mfneupan", {"controller": "nope"}) == "no controller registered as 'nope'"


def test_every_configured_variant_composes_to_its_own_planner():
    """configs/paper_tables.yaml's variants compose (run_irsim.py's composition), each to a
    different planner config, and their overrides take effect."""
    import hydra
    mod = _paper_tables_module()
    variants = yaml.safe_load((ROOT / "configs" / "paper_tables.yaml").read_text())["variants"]
    with hydra.initialize_config_dir(config_dir=str(ROOT / "configs"), version_base=None):
        composed = {v: mod.planner_config(s["planner"], list(s.get("overrides") or []))
                    for v, s in variants.items()}
    keys = {v: json.dumps(c, sort_keys=True) for v, c in composed.items()}
    same = [(a, b) for a, b in itertools.combinations(keys, 2) if keys[a] == keys[b]]
    # (the default is no prediction: mfneupan and mfneupan_none are the same planner, one cell)
    assert same == [("mfneupan", "mfneupan_none")]
    mf = composed["mfneupan"]
    assert composed["mfneupan_gmm_ti"]["multiframe"]["mode"] == "time_indexed" != mf["multiframe"]["mode"]
    assert composed["mfneupan_eta0"]["multiframe"]["weight_beta"] == 0 < mf["multiframe"]["weight_beta"]
    real = yaml.safe_load((ROOT / "configs" / "prediction" / "gmm_real.yaml").read_text())
    assert composed["mfneupan_gmm_real"]["prediction"]["means"] == real["means"]


@pytest.mark.parametrize("args, key", [(["workers=-2"], "workers=-2"), (["engine=gazebo"], "engine="),
                                       (["reuse=no_such_report.json"], "reuse=no_such_report.json")])
def test_bad_values_fail_with_one_line(tmp_path, args, key):
    """The entry point's error line (the checks themselves, unknown cases included:
    test_check_tables_and_plan_cells)."""
    res = _run(*args, cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    last = [ln for ln in res.stderr.splitlines() if ln.strip()][-1]
    assert last.startswith("error: ") and key in last and "Traceback" not in res.stderr


@pytest.mark.slow  # a paper_tables run; its table and cell logic is tested without it
def test_paper_tables_end_to_end(tmp_path):
    out = tmp_path / "out"
    # Table III with two of its planners (the cheapest to compile; Table I's planners are the
    # same machinery), and its left-out RDA column
    res = _run("episodes=1", "max_steps=5", "~tables.I", "~tables.II", "tables.III.cases=[case1]",
               "tables.III.columns=[{variant:dwa,paper:DWA},{variant:neupan_ref,paper:NeuPAN}]",
               f"out_dir={out}", cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    report = json.loads((out / "paper_tables.json").read_text())
    assert [(c["case"], c["variants"]) for c in report["cells"]] == [("case1", ["dwa"]),
                                                                    ("case1", ["neupan_ref"])]
    assert all(len(c["episodes"]) == 1 and c["episodes"][0]["steps"] == 5 for c in report["cells"])
    (table,) = report["tables"]
    assert table["name"] == "III" and len(table["rows"]) == 2 and len(table["comparisons"]) == 1
    md = (out / "paper_tables.md").read_text()
    assert "### Table III" in md and report["command"] in md and "RDA Planner" in md
    assert report["command"].startswith("python eval/paper_tables.py episodes=1 max_steps=5")
    assert (out / "paper_tables.png").stat().st_size > 1000
    assert not (out / "paper_tables.partial.json").exists()  # every cell is in the report

    # reuse= takes both cells from that report (nothing compiles or runs), and the tables agree
    again = tmp_path / "again"
    res = _run("episodes=1", "max_steps=5", "~tables.I", "~tables.II", "tables.III.cases=[case1]",
               "tables.III.columns=[{variant:dwa,paper:DWA},{variant:neupan_ref,paper:NeuPAN}]",
               f"reuse={out / 'paper_tables.json'}", f"out_dir={again}", cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    second = json.loads((again / "paper_tables.json").read_text())
    assert [c["reused_from"] for c in second["cells"]] == [str(out / "paper_tables.json")] * 2
    assert [c["episodes"] for c in second["cells"]] == [c["episodes"] for c in report["cells"]]
    assert second["tables"] == report["tables"]
    assert "taken whole or in part from earlier reports" in (again / "paper_tables.md").read_text()
    # two seeds: seed 0 from that report, seed 1 run
    res = _run("episodes=2", "max_steps=5", "~tables.I", "~tables.II", "tables.III.cases=[case1]",
               "tables.III.columns=[{variant:dwa,paper:DWA}]",
               f"reuse={out / 'paper_tables.json'}", f"out_dir={tmp_path / 'other'}", cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    (cell,) = json.loads((tmp_path / "other" / "paper_tables.json").read_text())["cells"]
    assert cell["seeds"] == [0, 1] and cell["reused_seeds"] == [0] and [e["seed"] for e in cell["episodes"]] == [0, 1]
    assert cell["episodes"][0] == report["cells"][0]["episodes"][0] and cell["summary"]["episodes"] == 2
    assert "1 of its seeds from" in (tmp_path / "other" / "paper_tables.md").read_text()


@pytest.mark.slow  # compiles DWA's batched episode
def test_paper_tables_on_the_batch_engine(tmp_path):
    """engine=mjx: the cell's episodes come from the batch engine (its per-episode keys), run in
    the spawned process with a host device per core, and the tables say which simulator ran."""
    out = tmp_path / "out"
    res = _run("engine=mjx", "batch=2", "episodes=2", "max_steps=5", "~tables.I", "~tables.II",
               "tables.III.cases=[case1]", "tables.III.columns=[{variant:dwa,paper:DWA}]",
               f"out_dir={out}", cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    report = json.loads((out / "paper_tables.json").read_text())
    (cell,) = report["cells"]
    assert report["engine"] == "mjx" and cell["engine"] == "mjx"
    assert [e["seed"] for e in cell["episodes"]] == [0, 1]
    assert all(e["steps"] == 5 and "rvo_overflow_steps" in e for e in cell["episodes"])
    md = (out / "paper_tables.md").read_text()
    assert "Simulator: the MJX batch engine" in md and "2 slots" in md


def test_finished_cells_are_saved_as_a_report_reuse_accepts(tmp_path):
    """A stopped run resumes: the partial file holds the cells finished so far, keyed as
    ``reuse=`` looks them up (the same world, route, planner config and run settings)."""
    mod = _paper_tables_module()
    run_settings = {"max_steps": 5, "arrive_threshold": 0.1, "log_level": "ERROR", "seeds": [0, 1],
                    "robot": {"name": "diff"}, "engine": "mjx", "batch": 2, "chunk": 2}
    jobs = [{"case": c, "variants": ["dwa"], "controller": "dwa", "overrides": {"dwa": []},
             "world": f"configs/worlds/paper_{c}.yaml", "route": f"configs/worlds/routes/paper_{c}.yaml",
             "planner": {"k": c}, "seeds": [0, 1], "engine": "mjx"} for c in ("case1", "case2")]
    episodes = [{"seed": 0, "steps": 5}, {"seed": 1, "steps": 5}]
    results = [{"summary": {"success": 0}, "episodes": episodes, "wall_s": 3.0}, None]  # the second unfinished
    path = tmp_path / "paper_tables.partial.json"
    mod.save_partial(path, "python eval/paper_tables.py", run_settings, jobs, results)
    report = json.loads(path.read_text())
    assert report["partial"] and [c["case"] for c in report["cells"]] == ["case1"]
    assert not path.with_suffix(".tmp").exists()
    cells = paper.reusable_cells([("p.json", report)])
    key = paper.cell_key(jobs[0]["world"], jobs[0]["route"], "dwa", {"k": "case1"}, run_settings)
    assert set(cells) == {key} and cells[key]["episodes"] == {0: episodes[0], 1: episodes[1]}
    assert cells[key]["source"] == {0: "p.json", 1: "p.json"}
    # another batch size is another cell in the batch engine
    assert paper.cell_key(jobs[0]["world"], jobs[0]["route"], "dwa", {"k": "case1"},
                          {**run_settings, "batch": 4}) not in cells
