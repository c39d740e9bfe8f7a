"""Entry-point behaviour users meet first: one-line errors naming the key, quiet start-up, the
persistent compilation cache, and the route settings of the faithful NeuPAN baseline."""

import importlib.util
import json
import os
import pathlib
import subprocess
import sys

import pytest

from mfneupan_jax import cli
from mfneupan_jax.config import ConfigError, from_dict
from mfneupan_jax.planner import PlannerConfig
from mfneupan_jax import sim

ROOT = pathlib.Path(__file__).resolve().parents[1]
ANCHORS = ROOT.parent / "shared" / "anchors"


def _run(script, *args, cwd):
    return subprocess.run([sys.executable, str(ROOT / script), *args, f"hydra.run.dir={cwd}/h"],
                          capture_output=True, text=True, cwd=cwd)


@pytest.mark.parametrize("args, key", [
    (["episodes=-1"], "episodes=-1"),
    (["max_steps=0"], "max_steps=0"),
    (["robot.length=abc"], "robot.length"),
    (["planner.ref_speed=fast"], "ref_speed"),
])
def test_run_irsim_bad_values_fail_with_one_line(tmp_path, args, key):
    res = _run("eval/run_irsim.py", *args, "progress_bar=false", cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert lines[-1].startswith("error: ") and key in lines[-1]
    assert "Traceback" not in res.stderr
    assert not list(tmp_path.rglob("*.json"))  # nothing written


def test_config_scalars_are_type_checked():
    with pytest.raises(ConfigError, match=r"ref_speed: expected a number, got 'abc'"):
        from_dict(PlannerConfig, {"ref_speed": "abc"})
    with pytest.raises(ConfigError, match=r"iter_num: expected an integer"):
        from_dict(PlannerConfig, {"iter_num": 2.5})
    with pytest.raises(ConfigError, match=r"pan_early_exit: expected true or false"):
        from_dict(PlannerConfig, {"pan_early_exit": "yes"})
    assert from_dict(PlannerConfig, {"ref_speed": 3, "iter_num": 2.0}).iter_num == 2
    with pytest.raises(cli.UserError, match=r"episodes=0: expected an integer >= 1"):
        cli.number({"episodes": 0}, "episodes", integer=True, minimum=1)
    assert cli.number({"a": {"b": 0.5}}, "a.b", positive=True) == 0.5


def test_mjx_import_prints_nothing():
    res = subprocess.run([sys.executable, "-c", "from mfneupan_jax.sim import mjx_env; mjx_env._mjx()"],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "warp" not in res.stdout + res.stderr


def test_compilation_cache_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("MFNEUPAN_JAX_CACHE", str(tmp_path / "c"))
    assert cli.cache_dir() == tmp_path / "c"
    monkeypatch.setenv("MFNEUPAN_JAX_CACHE", "off")
    assert cli.cache_dir() is None
    monkeypatch.delenv("MFNEUPAN_JAX_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cli.cache_dir() == tmp_path / "mfneupan_jax" / "xla"


def test_route_settings_of_the_reference_planner_file():
    route = ANCHORS / "irsim_worlds" / "dyna_non_obs" / "reference_planner.yaml"
    s = sim.route_planner_settings(route)
    assert s["weights"] == {"q_s": 0.5, "p_u": 1.0, "eta": 15.0, "d_max": 1.0, "d_min": 0.1, "bk": 1.0}
    assert s["max_speed"] == [8.0, 3.0] and s["max_reverse_speed"] == 8.0 and s["w_clip"] == 3.0
    assert s["ref_speed"] == 4 and s["receding"] == 10 and s["dune_max_num"] == 100
    base = {"from_route": True, "ref_speed": 2.0, "weights": {"q_s": 0.4, "rho_1": 400.0}}
    merged = sim.with_route_settings(base, route)
    assert "from_route" not in merged and merged["ref_speed"] == 4
    assert merged["weights"]["q_s"] == 0.5 and merged["weights"]["rho_1"] == 400.0
    # command-line overrides win over the file; no from_route or no route: unchanged
    kept = sim.with_route_settings(base, route, keep=sim.overridden_keys(
        ["planner.ref_speed=2.0", "+planner.weights.q_s=0.4", "episodes=3"]))
    assert kept["ref_speed"] == 2.0 and kept["weights"]["q_s"] == 0.4
    assert sim.with_route_settings({"ref_speed": 2.0}, route) == {"ref_speed": 2.0}
    assert sim.with_route_settings(base, None)["ref_speed"] == 2.0


def test_compare_runs_reads_the_reference_per_seed_file():
    spec = importlib.util.spec_from_file_location("compare_runs", ROOT / "eval" / "compare_runs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    runs = mod.load_runs(ANCHORS / "neupan_irsim_seeds.json", None)
    assert len(runs["dyna_non_obs"]) == 100
    assert sum(e["success"] for e in runs["dyna_non_obs"]) == 79
    assert json.loads((ANCHORS / "neupan_irsim_seeds.json").read_text())["cells"][0]["world"]


def test_constraints_pin_every_dependency():
    """The lock pins each dependency of pyproject.toml (and its extras) to one version, and the
    README and .ci/run install with it."""
    import tomllib

    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = list(deps["dependencies"])
    for extra in deps["optional-dependencies"].values():
        names += extra
    pins = {}
    for ln in (ROOT / "constraints.txt").read_text().splitlines():
        ln = ln.split("#", 1)[0].strip()
        if ln:
            name, ver = ln.split("==")
            pins[name.lower().replace("_", "-")] = ver
    for d in names:
        name = d.split(">")[0].split("=")[0].split("<")[0].split("[")[0].strip().lower()
        assert name in pins, f"{name} is not pinned in constraints.txt"
    assert "-c constraints.txt" in (ROOT / ".ci" / "run").read_text()
    assert sim.constraints_mismatch({"jax": pins["jax"], "numpy": "0.0"}) == {"numpy": ["0.0", pins["numpy"]]}


@pytest.mark.slow  # four run_irsim processes; the launcher config composes in the default set
def test_joblib_multirun_gives_the_sequential_runs(tmp_path):
    """configs/hydra/launcher/local.yaml: a 2-job sweep in two joblib processes writes the same
    episodes and summaries as the same sweep run one job after the other (timings aside)."""
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    pytest.importorskip("irsim")
    args = ["-m", "world=small", "planner=dwa", "episodes=1", "max_steps=15", "seed_start=0,1",
            "plot=false", "progress_bar=false"]
    timing = ("step_ms",)

    def sweep(name, *extra):
        res = subprocess.run([sys.executable, str(ROOT / "eval" / "run_irsim.py"), *args, *extra,
                              f"hydra.sweep.dir={tmp_path / name}"],
                             capture_output=True, text=True, cwd=tmp_path)
        assert res.returncode == 0, res.stderr[-3000:]
        out = []
        for job in ("0", "1"):
            (f,) = (tmp_path / name / job).glob("irsim_*.json")
            r = json.loads(f.read_text())
            drop = lambda d: {k: v for k, v in d.items() if not k.startswith(timing)}  # noqa: E731
            out.append(([drop(e) for e in r["episodes"]], drop(r["summary"])))
        return out, res

    par, res = sweep("joblib", "hydra/launcher=local", "hydra.launcher.n_jobs=2")
    assert "Joblib" in res.stdout + res.stderr  # the joblib launcher ran the jobs
    seq, _ = sweep("basic")
    assert [e[0]["seed"] for e, _ in par] == [0, 1]
    assert par == seq


def test_slurm_launcher_config_composes():
    """configs/hydra/launcher/slurm.yaml extends hydra-submitit-launcher's Slurm config: one core
    and one array task per job."""
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    res = subprocess.run([sys.executable, str(ROOT / "eval" / "run_irsim.py"), "hydra/launcher=slurm",
                          "--cfg", "hydra", "-p", "hydra.launcher"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "SlurmLauncher" in res.stdout and "cpus_per_task: 1" in res.stdout


def test_host_device_pool_gives_xla_more_threads_than_devices(monkeypatch):
    """Forced host devices get an intra-op pool of cores + devices threads (NPROC), so that a
    device's batched LAPACK call finds a free thread for its sub-tasks; an explicit NPROC wins."""
    monkeypatch.delenv("NPROC", raising=False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
    cli.host_device_pool()
    assert "NPROC" not in os.environ  # one device: the pool as XLA sizes it
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=3 intra_op_parallelism_threads=1")
    cli.host_device_pool()
    assert os.environ["NPROC"] == str((os.cpu_count() or 1) + 3)
    monkeypatch.setenv("NPROC", "7")
    cli.host_device_pool()
    assert os.environ["NPROC"] == "7"


def test_host_devices_per_core_forces_a_device_per_core_unless_flags_are_set(monkeypatch):
    from mfneupan_jax import cli

    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.delenv("NPROC", raising=False)
    monkeypatch.setenv("MFNEUPAN_SHARD_DEVICES", "3")
    cli.host_devices_per_core()
    assert "--xla_force_host_platform_device_count=3 " in os.environ["XLA_FLAGS"]
    assert int(os.environ["NPROC"]) == (os.cpu_count() or 1) + 3
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
    monkeypatch.delenv("NPROC")
    cli.host_devices_per_core()
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_multi_thread_eigen=false" and "NPROC" not in os.environ


def test_fit_gmm_writes_a_preset_that_names_its_command(tmp_path):
    """eval/fit_gmm.py on recorded tracks: a prediction preset whose header is the command that
    refits it, loadable as a PredictionConfig (the shipped gmm_fitted_*.yaml are such files)."""
    import numpy as np  # noqa: PLC0415
    import yaml  # noqa: PLC0415

    from mfneupan_jax.prediction import PredictionConfig  # noqa: PLC0415

    rng = np.random.default_rng(0)
    t = np.arange(200)[:, None] * 0.1
    tracks = {f"t{i}": np.concatenate([0.6 * t, 0.05 * rng.normal(size=(200, 1)).cumsum(0) * 0.1], 1)
              for i in range(4)}
    np.savez(tmp_path / "tracks.npz", **tracks)
    out = tmp_path / "gmm_fit.yaml"
    res = _run("eval/fit_gmm.py", f"trajectories={tmp_path / 'tracks.npz'}", f"out={out}", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    text = out.read_text()
    assert "#   python eval/fit_gmm.py trajectories=" in text.splitlines()[1]
    preset = yaml.safe_load(text)
    assert preset["defaults"] == ["gmm", "_self_"] and len(preset["means"]) == 3
    PredictionConfig(mode="gmm", means=tuple(preset["means"]), variances=tuple(preset["variances"]),
                     weights=tuple(preset["weights"]))
    for world in ("dyna_obs", "dyna_non_obs"):
        shipped = ROOT / "configs" / "prediction" / f"gmm_fitted_{world}.yaml"
        assert f"world=../shared/anchors/irsim_worlds/{world}/env.yaml" in shipped.read_text()
