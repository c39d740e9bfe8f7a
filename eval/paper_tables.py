"""The paper's Tables I-III (MfNeuPAN Sec. IV-A) on its four test cases, in IR-SIM (CPU) or MJX.

    python eval/paper_tables.py                                  # 100 seeds per cell
    python eval/paper_tables.py workers=2 episodes=20 out_dir=results/paper
    python eval/paper_tables.py engine=mjx                       # the batch engine (faster)
    python eval/paper_tables.py episodes=1 max_steps=5 'tables.I.cases=[case1]'

Table I: single frame (``neupan_ref``) vs multi-frame (``mfneupan``); Table II: ``mfneupan`` with
``prediction=none|constant_velocity|gmm``; Table III: ``dwa``, ``neupan_ref``, ``mfneupan`` (the
RDA planner is left out). Tables, cases (``configs/suite/paper.yaml``) and planner variants are
config lists (``configs/paper_tables.yaml``); a variant whose planner is not available is left
out with a note. Each (case, variant) cell runs once over seeds ``seed_start ..``, however many
tables show it; ``workers=N`` runs cells in N spawned processes, each building its own
controller (the episodes are the same as with one). ``engine=mjx`` runs each cell's episodes in the
batch engine instead (``eval/run_batch.py``: ``batch`` slots, one host device per core, in one
spawned process); a seed there draws a different scene than IR-SIM's, the same for every planner. Per cell: outcomes with Wilson intervals,
the successes' mean path with a bootstrap interval, the paper's number beside it; per pair of a
table's planners: McNemar p and the path ratio on the seeds both complete
(``mfneupan_jax.sim.paper``). Writes ``paper_tables.json`` (every episode), ``paper_tables.md``
and ``paper_tables.png`` to ``out_dir`` (default: the hydra run directory). While it runs, the
cells finished so far are in ``out_dir/paper_tables.partial.json``: after a stop,
``reuse=<that file>`` (with the same ``out_dir`` or another) runs only the rest.
"""

from __future__ import annotations

import os

# One XLA/BLAS thread per process: set before jax/numpy are imported (as run_irsim.py). The
# engine=mjx worker (a spawned process, _BATCH_CHILD set) gets one host device per core instead,
# as eval/run_batch.py.
_BATCH_CHILD = "MFNEUPAN_PAPER_TABLES_BATCH_CHILD"
_USER_XLA_FLAGS = os.environ.get("XLA_FLAGS")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
if os.environ.get(_BATCH_CHILD) == "1":
    from mfneupan_jax import cli as _cli  # noqa: E402 - does not import jax

    _cli.host_devices_per_core()
else:
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import functools  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import multiprocessing  # noqa: E402
import pathlib  # noqa: E402
import queue as queue_lib  # noqa: E402
import shlex  # noqa: E402
import time  # noqa: E402

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from hydra.errors import HydraException  # noqa: E402
from hydra.utils import get_original_cwd  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402
from tqdm import tqdm  # noqa: E402

from mfneupan_jax import cli  # noqa: E402
from mfneupan_jax import sim  # noqa: E402
from mfneupan_jax.sim import paper  # noqa: E402
from mfneupan_jax.sim.stats import outcome  # noqa: E402

log = logging.getLogger(__name__)
ROOT = pathlib.Path(__file__).resolve().parents[1]
PLANNER_DIR = ROOT / "configs" / "planner"


def _abs(path: str, base: pathlib.Path) -> pathlib.Path:
    p = pathlib.Path(path).expanduser()
    return p if p.is_absolute() else base / p


def unavailable(planner: str, cfg: dict | None = None) -> str | None:
    """Why planner option ``planner`` cannot run here (``None``: it can). With its composed config
    ``cfg``, the controller it names (``controller:``, as in the tuner's presets; else ``planner``)
    must be registered."""
    if not (PLANNER_DIR / f"{planner}.yaml").is_file():
        return f"no configs/planner/{planner}.yaml"
    controller = sim.controller_name(None, cfg or {}, planner)
    if controller not in sim.CONTROLLERS:
        return f"no controller registered as {controller!r}"
    return None


def planner_config(planner: str, overrides: list[str]) -> dict:
    """The ``planner`` of run_irsim.py's composition with ``planner=<planner>`` and ``overrides``
    (``prediction=gmm`` ...). Called inside the hydra app, whose search path compose reuses."""
    try:
        cfg = hydra.compose(config_name="run_irsim", overrides=[f"planner={planner}", *overrides])
    except HydraException as e:
        raise ValueError(f"planner={planner} {' '.join(overrides)}: {str(e).splitlines()[0]}") from None
    return OmegaConf.to_container(cfg.planner, resolve=True)


def _project_relative(path: str | None) -> str | None:
    """``path`` relative to the project root where it lies inside it (cell keys move with the
    checkout), else as given."""
    if path is None:
        return None
    p = pathlib.Path(path)
    try:
        return str(p.resolve().relative_to(ROOT))
    except ValueError:
        return str(p)


@functools.cache
def _run_batch_module():
    """eval/run_batch.py as a module (the batch engine's ``run``), loaded once per process."""
    spec = importlib.util.spec_from_file_location("mfneupan_run_batch", ROOT / "eval" / "run_batch.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_cell(job: dict, on_step=None, on_episode=None) -> dict:
    """The episodes of one cell with a controller built for it -> {episodes, summary, wall_s}.
    ``job["engine"]``: ``irsim`` (``sim.run_episodes``, one step at a time) or ``mjx`` (the
    batch engine, ``eval/run_batch.py``'s ``run``: ``job["batch"]`` slots over the local devices)."""
    t0 = time.perf_counter()
    route = sim.load_route(job["route"]) if job["route"] else None
    if job.get("engine", "irsim") == "mjx":
        def on_chunk(eps):
            if on_step is not None:
                on_step(None)  # the first chunk returned: compiled
            for ep in eps:
                if on_episode is not None:
                    on_episode(ep)

        report = _run_batch_module().run(
            job["world"], route, job["controller"], job["planner"], job["robot"], job.get("run_seeds", job["seeds"]),
            int(job["batch"]), int(job["settings"]["max_steps"]), float(job["settings"]["arrive_threshold"]),
            progress_bar=False, chunk=int(job["chunk"]), on_chunk=on_chunk)
        report["wall_s"] = time.perf_counter() - t0
        return report
    report = sim.run_episodes(
        job["world"], sim.ControllerSpec(job["controller"], job["planner"], job["robot"]),
        job.get("run_seeds", job["seeds"]), route, sim.EpisodeSettings(**job["settings"]),
        on_episode=on_episode, on_step=on_step)
    report["wall_s"] = time.perf_counter() - t0
    return report


_EVENTS = None  # a worker process's queue to the parent (progress only)


def _init_worker(events) -> None:
    global _EVENTS
    _EVENTS = events
    cli.setup()


def _worker_cell(index: int, job: dict) -> dict:
    first = [True]

    def on_step(t):
        if first[0]:
            first[0] = False
            _EVENTS.put(("step", index, None))

    return run_cell(job, on_step, lambda ep: _EVENTS.put(("episode", index, outcome(ep))))


def cell_record(job: dict, rep: dict) -> dict:
    """One finished cell as the report stores it (``reuse=`` reads it back)."""
    s = rep["summary"]
    return {**{k: job[k] for k in ("case", "variants", "controller", "overrides", "world", "route",
                                   "planner", "seeds", "engine")},
            "wall_s": rep["wall_s"], "s_per_episode": rep["wall_s"] / max(1, len(job["seeds"])),
            "step_ms_median": s.get("step_ms_median"), "step_ms_p95": s.get("step_ms_p95"),
            "summary": s, "episodes": rep["episodes"],
            **({"reused_from": rep["reused_from"], "reused_seeds": rep["reused_seeds"]}
               if rep.get("reused_from") else {})}


def merged_cell(job: dict, part: dict, rep: dict | None) -> dict:
    """A cell's ``{episodes, summary, wall_s}`` from the episodes reused for it (``part``,
    :func:`mfneupan_jax.sim.paper.reused_part`) and the run of the rest (``rep``; None: all
    reused), in the order of ``job["seeds"]``."""
    if not part["episodes"]:
        return rep
    new = {} if rep is None else {int(e["seed"]): e for e in rep["episodes"]}
    episodes = [part["episodes"][s] if s in part["episodes"] else new[s] for s in map(int, job["seeds"])]
    summary = sim.summarize(episodes)
    timed = (rep or {}).get("summary") or part["summary"] or {}  # step times: the run's, else the source's
    summary.update({k: timed.get(k) for k in ("step_ms_median", "step_ms_p95")})
    return {"episodes": episodes, "summary": summary,
            "wall_s": part["wall_s"] + (rep["wall_s"] if rep is not None else 0.0),
            "reused_from": ", ".join(part["sources"]), "reused_seeds": sorted(part["episodes"])}


def save_partial(path: pathlib.Path, command: str, run_settings: dict, jobs: list, results: list) -> None:
    """The cells finished so far as a report ``reuse=`` accepts (``settings`` and ``cells``), so
    that a stopped run resumes where it left: ``reuse=<path>``. Written whole, then renamed."""
    cells = [cell_record(j, r) for j, r in zip(jobs, results) if r is not None]
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"command": command, "partial": True, "engine": run_settings["engine"],
                               "settings": run_settings, "cells": cells}, indent=1))
    tmp.replace(path)


def _command(overrides) -> str:
    return " ".join(["python eval/paper_tables.py", *(shlex.quote(str(o)) for o in overrides)])


@hydra.main(version_base=None, config_path="../configs", config_name="paper_tables")
@cli.user_errors
def main(cfg: DictConfig) -> dict:
    cli.setup()
    t_start = time.perf_counter()
    raw = OmegaConf.to_container(cfg, resolve=True)
    for key, kw in (("episodes", dict(integer=True, minimum=1)), ("seed_start", dict(integer=True, minimum=0)),
                    ("max_steps", dict(integer=True, minimum=1)), ("arrive_threshold", dict(positive=True)),
                    ("workers", dict(integer=True, minimum=1)), ("confidence", dict(positive=True)),
                    ("n_boot", dict(integer=True, minimum=0))):
        cli.number(raw, key, **kw)
    if not raw["confidence"] < 1:
        raise cli.UserError(f"confidence={raw['confidence']!r}: expected a number in (0, 1)")
    engine = str(raw["engine"])
    if engine not in ("irsim", "mjx"):
        raise cli.UserError(f"engine={engine!r}: expected irsim or mjx")
    if engine == "mjx":
        for key in ("batch", "chunk"):
            cli.number(raw, key, integer=True, minimum=1)
    worlds = {w["name"]: w for w in raw["suite"]["worlds"]}
    variants = raw["variants"] or {}
    tables = paper.check_tables(raw["tables"] or {}, worlds, variants)

    # planner variants: compose each once; an unavailable planner is left out with a note
    used = list(dict.fromkeys(col["variant"] for t in tables for col in t["columns"]))
    skipped, composed = {}, {}
    for v in used:
        spec = variants[v]
        reason = unavailable(str(spec["planner"]))
        variant_cfg = None if reason else planner_config(str(spec["planner"]), [str(o) for o in spec.get("overrides") or []])
        reason = reason or unavailable(str(spec["planner"]), variant_cfg)
        if reason:
            skipped[v] = reason
            log.warning("variant %s left out: %s", v, reason)
            continue
        composed[v] = variant_cfg

    seeds = list(range(int(raw["seed_start"]), int(raw["seed_start"]) + int(raw["episodes"])))
    settings = {"max_steps": int(raw["max_steps"]), "arrive_threshold": float(raw["arrive_threshold"]),
                "log_level": str(raw["log_level"])}
    routes = {c: str(_abs(w["route"], ROOT)) if w.get("route") else None for c, w in worlds.items()}

    def config_of(case, v):
        if v not in composed:
            return None
        name = sim.controller_name(None, composed[v], str(variants[v]["planner"]))
        return name, sim.with_route_settings(composed[v], routes[case])

    cells_needed, cell_of = paper.plan_cells(tables, config_of)
    jobs = [{**c, "overrides": {v: [str(o) for o in variants[v].get("overrides") or []] for v in c["variants"]},
             "world": str(sim.resolve_world(_abs(worlds[c["case"]]["world"], ROOT), ROOT / "configs" / "worlds")),
             "route": routes[c["case"]], "robot": raw["robot"], "seeds": seeds, "settings": settings,
             "engine": engine, "batch": raw.get("batch"), "chunk": raw.get("chunk")}
            for c in cells_needed]
    for ctrl, pcfg in {(j["controller"], json.dumps(j["planner"], sort_keys=True)): None for j in jobs}:
        if engine == "mjx":  # config errors, and controllers the batch engine does not run, surface now
            from mfneupan_jax.sim import mjx_world  # noqa: PLC0415

            mjx_world.batch_planner(ctrl, json.loads(pcfg), raw["robot"])
        else:
            sim.ControllerSpec(ctrl, json.loads(pcfg), raw["robot"]).build()  # config errors surface now

    # cells an earlier report already holds (same world, route, planner config, seeds, settings)
    run_settings = {**settings, "seeds": seeds, "robot": raw["robot"], "engine": engine,
                    **({"batch": int(raw["batch"]), "chunk": int(raw["chunk"])} if engine == "mjx" else {})}
    cwd = pathlib.Path(get_original_cwd())
    reuse = raw.get("reuse") or []
    if isinstance(reuse, str):
        reuse = [reuse]
    reports = []
    for r in reuse:
        path = _abs(str(r), cwd)
        try:
            reports.append((str(r), json.loads(path.read_text())))
        except (OSError, ValueError) as e:
            raise cli.UserError(f"reuse={r}: cannot read a paper_tables.json there ({e})") from None
    try:
        earlier = paper.reusable_cells(reports, _project_relative)
    except ValueError as e:
        raise cli.UserError(f"reuse: {e}") from None
    results: list[dict] = [None] * len(jobs)
    reused = [paper.reused_part(earlier.get(paper.cell_key(
        _project_relative(j["world"]), _project_relative(j["route"]), j["controller"], j["planner"],
        run_settings)), j["seeds"]) for j in jobs]
    for i, (j, part) in enumerate(zip(jobs, reused)):
        j["run_seeds"] = part["missing"]  # the seeds no earlier report holds
        if not part["missing"]:
            results[i] = merged_cell(j, part, None)
    todo = [i for i in range(len(jobs)) if results[i] is None]
    if reuse:
        log.warning("reusing %d of %d episodes (%d of %d cells whole) from %s",
                    sum(len(p["episodes"]) for p in reused), sum(len(j["seeds"]) for j in jobs),
                    len(jobs) - len(todo), len(jobs), ", ".join(map(str, reuse)))

    out_dir = _abs(raw["out_dir"], cwd) if raw["out_dir"] else pathlib.Path(
        HydraConfig.get().runtime.output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    command = _command(HydraConfig.get().overrides.task)

    partial = out_dir / "paper_tables.partial.json"
    if todo:
        log.warning("finished cells are saved to %s as they complete (reuse=%s resumes a stopped run)",
                    partial, partial)

    def finished(i: int, rep: dict) -> None:
        results[i] = merged_cell(jobs[i], reused[i], rep)
        save_partial(partial, command, run_settings, jobs, results)

    total = sum(len(jobs[i]["run_seeds"]) for i in todo)
    # engine=mjx: a chunk's episodes arrive together, so the rate is the average since the start
    bar = tqdm(total=total, desc="paper tables (compiling...)", unit="ep", disable=not raw["progress_bar"],
               smoothing=0 if engine == "mjx" else 0.3)
    log.info("%d cells x %d seeds; compiling the planners (the first step of each)", len(jobs), len(seeds))
    compiled = False

    def on_step(_t=None):
        nonlocal compiled
        if not compiled:  # the first step compiled: the rate from now on excludes it
            compiled = True
            bar.set_description("paper tables")
            if engine == "irsim":  # (engine=mjx: the first chunk's episodes arrive at once, after it)
                bar.reset()
                bar.update(0)

    def on_outcome(result: str, index: int):
        bar.update(1)
        bar.set_postfix(case=jobs[index]["case"], planner="/".join(jobs[index]["variants"]), last=result)

    # engine=mjx: one spawned process runs the cells one after another, its episodes batched over
    # one host device per core (set before its jax starts)
    workers = 1 if engine == "mjx" else min(int(raw["workers"]), max(1, len(todo)))
    if todo and workers == 1 and engine == "irsim":
        for i in todo:
            finished(i, run_cell(jobs[i], on_step, lambda ep, i=i: on_outcome(outcome(ep), i)))
    elif todo:
        ctx = multiprocessing.get_context("spawn")
        events = ctx.Queue()
        saved = {k: os.environ.get(k) for k in ("XLA_FLAGS", _BATCH_CHILD)}
        if engine == "mjx":
            os.environ[_BATCH_CHILD] = "1"
            if _USER_XLA_FLAGS is None:
                os.environ.pop("XLA_FLAGS", None)
            else:
                os.environ["XLA_FLAGS"] = _USER_XLA_FLAGS
        try:
            pool = ctx.Pool(workers, initializer=_init_worker, initargs=(events,))
        finally:
            for k, val in saved.items():
                if val is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = val
        with pool:
            pending = {i: pool.apply_async(_worker_cell, (i, jobs[i])) for i in todo}
            while True:
                for i, p in pending.items():
                    if results[i] is None and p.ready():
                        finished(i, p.get())  # p.get() re-raises a worker's error
                try:
                    kind, i, payload = events.get(timeout=0.5)
                except queue_lib.Empty:
                    if all(p.ready() for p in pending.values()):
                        break
                    continue
                if kind == "step":
                    on_step()
                else:
                    on_outcome(payload, i)
            for i, p in pending.items():
                if results[i] is None:
                    finished(i, p.get())  # re-raises a worker's error
            while True:  # progress messages still in flight
                try:
                    kind, i, payload = events.get(timeout=0.2)
                except queue_lib.Empty:
                    break
                if kind == "episode":
                    on_outcome(payload, i)
            pool.close()  # let the workers exit on their own (terminate would leave the queue's lock held)
            pool.join()
        events.close()
        events.join_thread()
    bar.close()

    cells = [cell_record(job, rep) for job, rep in zip(jobs, results)]

    def episodes_of(case, variant):
        i = cell_of.get((case, variant))
        return None if i is None else cells[i]["episodes"]

    paper_case = {name: w.get("paper_case") for name, w in worlds.items()}
    conf, n_boot = float(raw["confidence"]), int(raw["n_boot"])
    results_tables = [paper.table_result(t, episodes_of, paper_case, conf, n_boot) for t in tables]
    run_time = time.perf_counter() - t_start

    def composition(v):
        o = variants[v].get("overrides") or []
        pred = ((composed.get(v) or {}).get("prediction") or {}).get("mode")
        return (f"`{v}` = planner={variants[v]['planner']}" + (f" {' '.join(o)}" if o else "")
                + (f" (prediction mode {pred})" if pred else ""))

    names = ", ".join(t["name"] for t in tables)
    md = [f"# The paper's Table(s) {names} on suite `{raw['suite']['name']}`", "",
          f"{len(seeds)} seeds per cell ({seeds[0]}..{seeds[-1]}), max_steps {settings['max_steps']}, "
          f"success within {settings['arrive_threshold']} m of the route end without a collision; "
          f"route optimum {paper.ROUTE_OPTIMUM_M} m. Paper values: path length (m) or {paper.FAIL}.",
          "", ("Simulator: IR-SIM." if engine == "irsim" else
               "Simulator: the MJX batch engine (`eval/run_batch.py`; a seed draws a different scene "
               "than in IR-SIM, the same one for every planner)."), ""]
    for t, r in zip(tables, results_tables):
        vs = list(dict.fromkeys(col["variant"] for col in t["columns"]))
        notes = ["Planners: " + "; ".join(composition(v) for v in vs) + "."]
        notes += [f"`{v}` is left out: {skipped[v]}." for v in vs if v in skipped]
        md += [paper.markdown_table(r, command, notes), ""]
    where = (f"{workers} worker(s)" if engine == "irsim" else
             f"the MJX batch engine ({raw['batch']} slots over the host's devices)")
    n_reused = sum(1 for c in cells if c.get("reused_from"))
    reused_note = (f" {n_reused} of the {len(cells)} cells were taken whole or in part from earlier "
                   "reports (`reuse=`); their wall times include those runs' share." if n_reused else "")
    md += ["### Run time", "", f"`{command}`: {run_time:.0f} s wall in all, {where}, "
           f"{sim.cpu_name() or 'unknown CPU'}.{reused_note}", "",
           "| case | planner(s) | episodes | steps | wall s | s per episode | planner step ms median "
           "| first step s (compile) |",
           "|---|---|---|---|---|---|---|---|"]
    for c in cells:
        ms = "-" if c["step_ms_median"] is None else f"{c['step_ms_median']:.2f}"
        first = c["episodes"][0].get("step_ms_first") if c["episodes"] else None
        source = "" if not c.get("reused_from") else (
            f" (from {c['reused_from']})" if len(c["reused_seeds"]) == len(c["seeds"])
            else f" ({len(c['reused_seeds'])} of its seeds from {c['reused_from']})")
        md.append(f"| {c['case']} | {', '.join(c['variants'])}{source} | {len(c['seeds'])} "
                  f"| {sum(e['steps'] for e in c['episodes'])} | {c['wall_s']:.0f} | {c['s_per_episode']:.1f} "
                  f"| {ms} | {'-' if first is None else f'{first / 1e3:.1f}'} |")
    (out_dir / "paper_tables.md").write_text("\n".join(md) + "\n")
    report = {"command": command, "run_time_s": run_time, "workers": workers, "engine": engine,
              "settings": {**run_settings, "confidence": conf, "n_boot": n_boot,
                           "suite": raw["suite"], "variants": variants},
              "skipped": skipped, "tables": results_tables, "cells": cells,
              "versions": sim.versions(), "cpu": sim.cpu_name()}
    (out_dir / "paper_tables.json").write_text(json.dumps(report, indent=1))
    partial.unlink(missing_ok=True)  # every cell is in the report now
    paper.results_figure(results_tables, title=f"paper tables, {len(seeds)} seeds per cell").savefig(
        out_dir / "paper_tables.png", dpi=110)
    print("\n".join(md))
    print(f"wrote {out_dir / 'paper_tables.json'}, paper_tables.md, paper_tables.png")
    return {"run_time_s": run_time}


if __name__ == "__main__":
    main()
