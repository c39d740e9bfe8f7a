"""Closed-loop statistics (mfneupan_jax.sim.stats) against scipy, and the compare_runs entry point."""

import importlib.util
import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats as sps

from mfneupan_jax import sim
from mfneupan_jax.sim.stats import compare_episodes, mcnemar_exact, wilson_interval

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("k,n", [(0, 10), (1, 10), (8, 10), (10, 10), (51, 60), (3, 7), (0, 1)])
@pytest.mark.parametrize("confidence", [0.9, 0.95])
def test_wilson_interval_matches_scipy(k, n, confidence):
    lo, hi = wilson_interval(k, n, confidence)
    ref = sps.binomtest(k, n).proportion_ci(confidence_level=confidence, method="wilson")
    np.testing.assert_allclose([lo, hi], [ref.low, ref.high], atol=1e-12)
    assert 0.0 <= lo <= k / n <= hi <= 1.0


def test_wilson_interval_bad_input():
    assert wilson_interval(0, 0) is None
    with pytest.raises(ValueError, match="0 <= k <= n"):
        wilson_interval(11, 10)
    with pytest.raises(ValueError, match="confidence"):
        wilson_interval(1, 10, 1.5)


@pytest.mark.parametrize("b,c", [(0, 0), (0, 5), (3, 9), (7, 7), (12, 4), (1, 0), (20, 30)])
def test_mcnemar_exact_matches_a_binomial_test(b, c):
    ref = 1.0 if b + c == 0 else sps.binomtest(b, b + c, 0.5).pvalue
    assert mcnemar_exact(b, c) == pytest.approx(ref, abs=1e-12)
    assert mcnemar_exact(b, c) == mcnemar_exact(c, b)


def _ep(seed, outcome, path):
    return {"seed": seed, "success": outcome == "S", "collision": outcome == "C",
            "timeout": outcome == "T", "path_length_m": path}


def test_compare_episodes_counts_discordant_seeds_and_path_ratio():
    a = [_ep(0, "S", 10.0), _ep(1, "S", 20.0), _ep(2, "C", 3.0), _ep(3, "T", 8.0), _ep(4, "S", 5.0),
         _ep(9, "S", 1.0)]  # seed 9 is not in b: ignored
    b = [_ep(4, "S", 6.0), _ep(3, "S", 12.0), _ep(2, "S", 9.0), _ep(1, "C", 4.0), _ep(0, "S", 11.0)]
    r = compare_episodes(a, b, n_boot=500, seed=3)
    assert r["seeds"] == [0, 1, 2, 3, 4]
    assert (r["a"]["success"], r["a"]["collision"], r["a"]["timeout"]) == (3, 1, 1)
    assert (r["b"]["success"], r["b"]["collision"], r["b"]["timeout"]) == (4, 1, 0)
    assert r["only_a_success"] == [1] and r["only_b_success"] == [2, 3]
    assert r["only_a_collision"] == [2] and r["only_b_collision"] == [1]
    assert r["success_p_value"] == pytest.approx(sps.binomtest(1, 3, 0.5).pvalue)
    assert r["a"]["success_rate_ci"] == wilson_interval(3, 5)
    # both complete on seeds 0 and 4: totals 15 vs 17
    p = r["path"]
    assert p["seeds"] == [0, 4] and p["total_a_m"] == 15.0 and p["total_b_m"] == 17.0
    assert p["ratio"] == pytest.approx(17 / 15 - 1)
    assert p["median_seed_ratio"] == pytest.approx(np.median([11 / 10, 6 / 5]) - 1)
    lo, hi = p["ratio_ci"]
    # the bootstrap resamples seeds 0 and 4 only: its ratios lie between theirs
    assert 0.1 - 1e-12 <= lo <= p["ratio"] <= hi <= 0.2 + 1e-12
    assert compare_episodes(a, b, n_boot=500, seed=3) == r  # deterministic
    assert r["per_seed"][1] == (1, "success", "collision", 20.0, 4.0)


def test_compare_episodes_bad_input():
    with pytest.raises(ValueError, match="share no seed"):
        compare_episodes([_ep(0, "S", 1.0)], [_ep(1, "S", 1.0)])
    with pytest.raises(ValueError, match="appears twice"):
        compare_episodes([_ep(0, "S", 1.0), _ep(0, "C", 1.0)], [_ep(0, "S", 1.0)])
    r = compare_episodes([_ep(0, "C", 1.0)], [_ep(0, "S", 1.0)])
    assert r["path"]["ratio"] is None and r["path"]["ratio_ci"] is None


def test_summarize_reports_wilson_intervals():
    eps = [dict(_ep(s, o, 10.0), steps=100, min_clearance_m=0.5) for s, o in enumerate("SSSSSSSSCT")]
    s = sim.summarize(eps)
    assert s["success"] == 8 and s["collision"] == 1
    np.testing.assert_allclose(s["success_rate_ci95"], wilson_interval(8, 10), atol=1e-4)
    np.testing.assert_allclose(s["collision_rate_ci95"], wilson_interval(1, 10), atol=1e-4)
    assert "success 8/10 (95% CI 0.49-0.94)" in sim.format_table({"episodes": eps, "summary": s})


def _compare_runs_module():
    spec = importlib.util.spec_from_file_location("compare_runs", ROOT / "eval" / "compare_runs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run_json(path, episodes, world="/x/irsim_worlds/dyna_obs/env.yaml"):
    path.write_text(json.dumps({"episodes": episodes, "summary": {}, "settings": {"world": world}}))
    return path


def test_compare_runs_entry_point(tmp_path):
    a = _run_json(tmp_path / "a.json", [_ep(s, o, 10.0 + s) for s, o in enumerate("SSCSS")])
    b = _run_json(tmp_path / "b.json", [_ep(s, o, 11.0 + s) for s, o in enumerate("SSSSC")])
    out = tmp_path / "cmp.json"
    res = subprocess.run(
        [sys.executable, str(ROOT / "eval" / "compare_runs.py"), f"a={a}", f"b={b}", f"out={out}",
         "bootstrap=200", f"hydra.run.dir={tmp_path / 'hydra'}"],
        capture_output=True, text=True, cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    assert "dyna_obs: 5 shared seeds" in res.stdout
    assert "only a: [4], only b: [2]" in res.stdout
    assert (tmp_path / "cmp_dyna_obs.png").stat().st_size > 1000
    rows = (tmp_path / "cmp.csv").read_text().splitlines()
    assert rows[0] == "world,seed,outcome_a,outcome_b,path_m_a,path_m_b"
    assert rows[3] == "dyna_obs,2,collision,success,12.0,13.0"
    r = json.loads(out.read_text())["worlds"]["dyna_obs"]
    assert r["path"]["seeds"] == [0, 1, 3] and r["success_p_value"] == 1.0


def test_compare_runs_loads_suite_cells_and_rejects_other_files(tmp_path):
    mod = _compare_runs_module()
    suite = tmp_path / "suite.json"
    cells = [{"world": w, "planner": p, "episodes": [_ep(0, "S", 1.0)]}
             for w in ("corridor", "dyna_obs") for p in ("neupan", "mfneupan")]
    suite.write_text(json.dumps({"cells": cells}))
    assert sorted(mod.load_runs(suite, "neupan")) == ["corridor", "dyna_obs"]
    with pytest.raises(ValueError, match="planner_a / planner_b"):
        mod.load_runs(suite, None)
    with pytest.raises(ValueError, match="planners here"):
        mod.load_runs(suite, "nope")
    other = tmp_path / "other.json"
    other.write_text("{}")
    with pytest.raises(ValueError, match="not a run_irsim.py or run_suite.py"):
        mod.load_runs(other, None)
    with pytest.raises(FileNotFoundError):
        mod.load_runs(tmp_path / "missing.json", None)
    run = _run_json(tmp_path / "r.json", [_ep(0, "S", 1.0)], world="/w/configs/worlds/corridor.yaml")
    assert list(mod.load_runs(run, None)) == ["corridor"]


def test_compare_runs_loads_paper_table_cells_by_variant(tmp_path):
    """An eval/paper_tables.py JSON: its cells are picked by variant and named by the world file."""
    mod = _compare_runs_module()
    cells = [{"case": f"case{k}", "world": f"/r/configs/worlds/paper_case{k}.yaml", "variants": v,
              "planner": {"name": v[0]}, "episodes": [_ep(k, "S", float(k))]}
             for k in (1, 4) for v in (["neupan_ref"], ["mfneupan", "mfneupan_none"])]
    f = tmp_path / "paper_tables.json"
    f.write_text(json.dumps({"cells": cells}))
    runs = mod.load_runs(f, "mfneupan_none")
    assert sorted(runs) == ["paper_case1", "paper_case4"] and runs["paper_case4"][0]["seed"] == 4
    with pytest.raises(ValueError, match="several variants"):
        mod.load_runs(f, None)
    with pytest.raises(ValueError, match=r"variants here: \['mfneupan', 'mfneupan_none', 'neupan_ref'\]"):
        mod.load_runs(f, "dwa")


def test_compare_runs_split_by_a_field_of_b(tmp_path):
    """split_by=FIELD compares again on the seeds where b's FIELD is 0 and where it is above 0."""
    a = _run_json(tmp_path / "a.json", [_ep(s, "S", 10.0) for s in range(6)])
    b_eps = [{**_ep(s, "S" if s != 5 else "C", 10.0 if s < 3 else 12.0), "breaks": 0 if s < 3 else s}
             for s in range(6)]
    b = _run_json(tmp_path / "b.json", b_eps)
    mod = _compare_runs_module()
    groups = mod.split_by_field(json.loads(a.read_text())["episodes"], b_eps, "breaks")
    assert [e["seed"] for e in groups["= 0"][1]] == [0, 1, 2]
    assert [e["seed"] for e in groups["> 0"][0]] == [3, 4, 5]
    with pytest.raises(ValueError, match="no such field"):
        mod.split_by_field(b_eps, b_eps, "nope")
    out = tmp_path / "cmp.json"
    res = subprocess.run(
        [sys.executable, str(ROOT / "eval" / "compare_runs.py"), f"a={a}", f"b={b}", f"out={out}",
         "split_by=breaks", "bootstrap=100", "plot=false", f"hydra.run.dir={tmp_path / 'hydra'}"],
        capture_output=True, text=True, cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    doc = json.loads(out.read_text())
    zero, pos = doc["splits"]["dyna_obs (breaks = 0)"], doc["splits"]["dyna_obs (breaks > 0)"]
    assert zero["path"]["ratio"] == pytest.approx(0.0) and zero["b"]["success"] == 3
    assert pos["path"]["ratio"] == pytest.approx(0.2) and pos["b"]["collision"] == 1
    assert doc["worlds"]["dyna_obs"]["path"]["ratio"] == pytest.approx((30 + 24) / 50 - 1)
    md = (tmp_path / "cmp.md").read_text()
    assert "| dyna_obs (breaks > 0) | 3 |" in md


def test_comparison_markdown_row():
    from mfneupan_jax.sim.stats import comparison_markdown

    a = [{"seed": s, "success": s < 8, "collision": s >= 8, "timeout": False, "path_length_m": 10.0}
         for s in range(10)]
    b = [{"seed": s, "success": True, "collision": False, "timeout": False, "path_length_m": 11.0}
         for s in range(10)]
    md = comparison_markdown({"w": compare_episodes(a, b, n_boot=50)}, "base", "new")
    head, sep, row = md.strip().splitlines()
    assert "base: success/collision/timeout" in head and sep.startswith("|---")
    lo, hi = wilson_interval(8, 10)
    assert row.startswith(f"| w | 10 | 8/2/0 ({lo:.2f}-{hi:.2f}) | 10/0/0 (")
    assert f"| {mcnemar_exact(0, 2):.3g} | +10.0%" in row and row.endswith("8 seeds |")


def test_compare_runs_reads_a_sweep_directory(tmp_path):
    """A directory (a hydra sweep's jobs, one run_irsim.py JSON each) is one run: the episodes
    merged by world in seed order; overlapping seed blocks and empty directories are errors."""
    mod = _compare_runs_module()
    sweep = tmp_path / "multirun"
    for job, seeds in (("1", [2, 3]), ("0", [0, 1])):
        (sweep / job).mkdir(parents=True)
        _run_json(sweep / job / "irsim_dyna_obs_neupan.json", [_ep(s, "S", 1.0 + s) for s in seeds])
    (sweep / "0" / "compare.json").write_text(json.dumps({"worlds": {}}))  # not a run: skipped
    runs = mod.load_runs(sweep, None)
    assert list(runs) == ["dyna_obs"] and [e["seed"] for e in runs["dyna_obs"]] == [0, 1, 2, 3]
    _run_json(sweep / "1" / "again.json", [_ep(1, "C", 2.0)])
    with pytest.raises(ValueError, match="seeds twice"):
        mod.load_runs(sweep, None)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no run_irsim.py results"):
        mod.load_runs(tmp_path / "empty", None)


@pytest.mark.parametrize("k1, n1, k2, n2", [(164, 200, 150, 200), (91, 100, 180, 200), (3, 40, 9, 50)])
def test_two_proportion_p_matches_the_uncorrected_chi_square(k1, n1, k2, n2):
    from mfneupan_jax.sim.stats import two_proportion_p

    table = np.array([[k1, n1 - k1], [k2, n2 - k2]])
    ref = sps.chi2_contingency(table, correction=False).pvalue  # chi2 = z^2 of the pooled test
    assert two_proportion_p(k1, n1, k2, n2) == pytest.approx(ref, rel=1e-9)
    assert two_proportion_p(0, 10, 0, 20) == 1.0


def test_compare_unpaired_counts_each_run_and_the_mean_path(tmp_path):
    from mfneupan_jax.sim.stats import compare_unpaired

    def eps(n_ok, n_coll, n, path, seed0=0):
        return [{"seed": seed0 + i, "success": i < n_ok, "collision": n_ok <= i < n_ok + n_coll,
                 "path_length_m": path + 0.1 * i} for i in range(n)]

    a, b = eps(80, 15, 100, 50.0), eps(170, 20, 200, 55.0, seed0=1000)  # no shared seed needed
    r = compare_unpaired(a, b, n_boot=500)
    assert (r["a"]["success"], r["a"]["collision"], r["a"]["timeout"]) == (80, 15, 5)
    assert (r["b"]["success"], r["b"]["collision"], r["b"]["timeout"]) == (170, 20, 10)
    mean_a, mean_b = 50.0 + 0.1 * 79 / 2, 55.0 + 0.1 * 169 / 2
    assert r["path"]["ratio"] == pytest.approx(mean_b / mean_a - 1)
    lo, hi = r["path"]["ratio_ci"]
    assert lo < r["path"]["ratio"] < hi
    assert r["paired"] is False and 0 < r["success_p_value"] < 1
    # the entry point with paired=false
    for name, e in (("a", a), ("b", b)):
        (tmp_path / f"{name}.json").write_text(json.dumps({"episodes": e, "settings": {"world": "w.yaml"}}))
    res = subprocess.run([sys.executable, str(ROOT / "eval" / "compare_runs.py"), f"a={tmp_path}/a.json",
                          f"b={tmp_path}/b.json", "paired=false", f"out={tmp_path}/c.json", "bootstrap=100",
                          f"hydra.run.dir={tmp_path}/h"], capture_output=True, text=True, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "two-proportion p" in res.stdout
    assert json.loads((tmp_path / "c.json").read_text())["paired"] is False
    assert "| w |" in (tmp_path / "c.md").read_text()
