"""The whole study of the paper as a set of independent, resumable tasks run by Dask.

Tasks (each writes its result file atomically, and is skipped when that file exists):

- ``pack``     sample s -> ``samples/s{s}/packing.h5`` (seed = config.seed + s)
- ``moduli``   sample s -> ``samples/s{s}/moduli.json`` (continuum speeds v(0))
- ``simulate`` sample s x eps x k index -> ``runs/s{s}/eps{eps}_k{n}.nc``: one block of
  len(pols) x len(dirs) state vectors of Eq. (1)
- ``fig1``     the N = 2048 snapshot run of the paper's Fig. 1 -> ``fig1/run.nc``

then, in the calling process: analysis (``analysis.nc``), figures (``figures/``),
``summary.json`` and ``report.md``. A killed study resumes where it stopped; a worker that
dies loses only its task (Dask reschedules it).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

from granular_sound.errors import InputError
from granular_sound.io.atomic import atomic_path
from granular_sound.study.config import StudyConfig
from granular_sound.study.layout import (
    CONFIG_NAME,
    fig1_path,
    moduli_path,
    packing_path,
    run_path,
)
from granular_sound.version import __version__


# ------------------------------------------------------------------------------ tasks
def _limit_threads(threads: int | None) -> None:
    if threads:
        import numba

        numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))


def task_pack(cfg: dict, s: int, out: str, threads: int | None = None) -> str:
    """Make and save sample ``s`` (skipped if its file exists)."""
    if Path(out).exists():
        return out
    _limit_threads(threads)
    from granular_sound.io.formats import save_packing
    from granular_sound.jamming.packing import make_packing

    Path(out).parent.mkdir(parents=True, exist_ok=True)
    p = make_packing(cfg["n"], cfg["seed"] + s, cfg["phi"], cfg["size_ratio"],
                     cfg["fraction_large"], 1.0, cfg["tolerance"], backend=cfg["backend"])
    save_packing(out, p)
    return out


def task_moduli(packing_file: str, out: str, threads: int | None = None) -> dict:
    """Elastic moduli and continuum sound speeds of one packing (skipped if done)."""
    if Path(out).exists():
        return json.loads(Path(out).read_text())
    _limit_threads(threads)
    from granular_sound.io.loading import load_packing
    from granular_sound.statics.elasticity import moduli

    packing, state = load_packing(packing_file, allow_relax=False)
    m = moduli(packing, state)
    m = {k: (float(v) if isinstance(v, (int, float)) else v) for k, v in m.items()}
    with atomic_path(out) as tmp:
        tmp.write_text(json.dumps(m, indent=1))
    return m


def block_times(cfg: dict, k_index: int, lx: float, v_l: float, v_t: float):
    """(t_max, sample interval) of a block at wave index n: ``periods`` periods of the T
    mode (t_min <= t_max <= t_cap) sampled ``samples_per_period`` times per L period."""
    k = 2 * math.pi * k_index / lx
    t_max = cfg["periods"] * 2 * math.pi / (v_t * k)
    t_max = min(max(t_max, cfg["t_min"]), cfg["t_cap"])
    # never coarser than 1 t0, so spectra reach omega = pi / t0 (above the band top)
    sample_dt = min(2 * math.pi / (v_l * k) / cfg["samples_per_period"], 1.0)
    return t_max, sample_dt


def study_timestep(cfg: dict, eps: float) -> float:
    """The integrator step of every run at this eps (t0), identical across samples so that
    their records share one time grid: ``cfg["dt"]`` if set, else the dynamics' default
    rule applied to the bound lambda_max(D) <= LAMBDA_BOUND (all packings of the paper's
    mixture at phi = 0.9 measure ~5.7-6) and lambda_max(B) <= eps LAMBDA_BOUND. Each run
    still checks this dt against its own packing's stability limit."""
    from granular_sound.dynamics.simulation import default_timestep

    if cfg.get("dt"):
        return float(cfg["dt"])
    return default_timestep(LAMBDA_BOUND, eps * LAMBDA_BOUND)


LAMBDA_BOUND = 8.0
V_T_ESTIMATE = 0.30  # transverse sound speed at phi = 0.9 (moduli of N = 8192 samples)


def task_simulate(packing_file: str, mods: list[dict], eps: float, k_index: int, cfg: dict,
                  out: str, threads: int | None = None) -> str:
    """The block (pols x dirs) of standing waves at one eps and wave index (skipped if done).

    ``mods`` are the moduli of every sample: t_max and the record interval follow from
    their mean sound speeds, so all samples share one time grid and average together."""
    if Path(out).exists():
        return out
    _limit_threads(threads)
    from granular_sound.dynamics.simulation import simulate
    from granular_sound.dynamics.waves import Mode
    from granular_sound.io.loading import load_packing

    Path(out).parent.mkdir(parents=True, exist_ok=True)
    packing, state = load_packing(packing_file, allow_relax=False)
    v_l = sum(m["v_l"] for m in mods) / len(mods)
    v_t = sum(m["v_t"] for m in mods) / len(mods)
    t_max, sample_dt = block_times(cfg, k_index, packing.box.lx, v_l, v_t)
    dt = study_timestep(cfg, eps)
    every = max(1, int(round(sample_dt / dt)))
    modes = [Mode(k_index, pol, d) for pol in cfg["pols"] for d in cfg["dirs"]]
    simulate(packing, state, eps=eps, modes=modes, t_max=t_max, dt=dt, sample_every=every,
             amplitude=cfg["amplitude"], fixed_positions=cfg["fixed_positions"],
             out=out, progress=False, packing_path=packing_file, backend=cfg["backend"],
             checkpoint=str(out) + ".ckpt", resume=Path(str(out) + ".ckpt").exists())
    return out


def task_fig1(cfg: dict, out: str, threads: int | None = None) -> str:
    """The paper's Fig. 1 run: N = fig1_n, T wave at k index fig1_k_index along x,
    eps = fig1_eps, with velocity snapshots at four times spanning the decay."""
    if Path(out).exists():
        return out
    _limit_threads(threads)
    from granular_sound.dynamics.simulation import simulate
    from granular_sound.dynamics.waves import Mode
    from granular_sound.io.formats import save_packing
    from granular_sound.jamming.packing import analyse, make_packing

    Path(out).parent.mkdir(parents=True, exist_ok=True)
    p = make_packing(cfg["fig1_n"], cfg["seed"] + 1000, cfg["phi"], cfg["size_ratio"],
                     cfg["fraction_large"], 1.0, cfg["tolerance"], backend=cfg["backend"])
    st = analyse(p)
    save_packing(Path(out).parent / "packing.h5", p, st)
    k = 2 * math.pi * cfg["fig1_k_index"] / p.box.lx
    period = 2 * math.pi / (V_T_ESTIMATE * k)  # the T period: snapshots near velocity maxima
    dt = study_timestep(cfg, cfg["fig1_eps"])
    every = max(1, int(round(min(period / 40, 1.0) / dt)))
    times = [0.0, 1.0 * period, 3.0 * period, 8.0 * period]
    times = [round(t / (dt * every)) * dt * every for t in times]
    simulate(p, st, eps=cfg["fig1_eps"], modes=[Mode(cfg["fig1_k_index"], "T", "x")],
             t_max=times[-1], dt=dt, sample_every=every, amplitude=cfg["amplitude"],
             out=out, progress=False, snapshot_times=times, backend=cfg["backend"])
    return out


# ---------------------------------------------------------------------- the task graph
def task_list(cfg: StudyConfig, root: Path) -> list[tuple]:
    """Every task of the study as (key, function, args, dependency keys). An argument that
    is a dependency key, or a list of them, is replaced by those tasks' results."""
    c = cfg.to_dict()
    tasks = []
    mkeys = [f"moduli-{s}" for s in range(cfg.samples)]
    for s in range(cfg.samples):
        tasks.append((f"pack-{s}", task_pack, (c, s, str(packing_path(root, s))), ()))
        tasks.append((mkeys[s], task_moduli, (f"pack-{s}", str(moduli_path(root, s))),
                      (f"pack-{s}",)))
    for s in range(cfg.samples):
        for eps in cfg.eps:
            for k in cfg.k_indices:
                tasks.append((f"sim-{s}-{eps:g}-{k}", task_simulate,
                              (f"pack-{s}", mkeys, eps, k, c, str(run_path(root, s, eps, k))),
                              (f"pack-{s}", *mkeys)))
    if cfg.fig1:
        tasks.append(("fig1", task_fig1, (c, str(fig1_path(root))), ()))
    return tasks


def _resolve(args: tuple, deps: tuple, done: dict) -> tuple:
    def sub(a):
        if isinstance(a, str) and a in deps:
            return done[a]
        if isinstance(a, list) and a and all(isinstance(x, str) and x in deps for x in a):
            return [done[x] for x in a]
        return a

    return tuple(sub(a) for a in args)


def _output_of(task: tuple) -> str:
    key, fn, args, _ = task
    return args[-1] if fn is not task_moduli else args[1]


def _prepare_root(cfg: StudyConfig, root: Path, overwrite: bool) -> None:
    root.mkdir(parents=True, exist_ok=True)
    cpath = root / CONFIG_NAME
    if cpath.exists() and not overwrite:
        old = StudyConfig.from_toml(cpath)
        if old.to_dict() != cfg.to_dict():
            diff = sorted(k for k in cfg.to_dict() if cfg.to_dict()[k] != old.to_dict()[k])
            raise InputError(
                f"{str(root)!r} holds a study with other parameters ({', '.join(diff)}): "
                "use another --out, or --overwrite to start afresh there"
            )
    with atomic_path(cpath) as tmp:
        tmp.write_text(f"# granular-sound {__version__} study configuration\n" + cfg.to_toml())


def run_tasks(cfg: StudyConfig, root: Path, scheduler: str | None = None,
              workers: int | None = None, progress: bool = True,
              echo: Callable[[str], None] = print) -> dict:
    """Run every task not already done; return {key: result}. ``scheduler`` is None (a
    local Dask cluster), "synchronous" (in this process, for debugging and tests) or the
    address of a running Dask scheduler."""
    tasks = task_list(cfg, root)
    todo = [t for t in tasks if not Path(_output_of(t)).exists()]
    echo(f"study {root}: {len(tasks)} tasks, {len(tasks) - len(todo)} already done")
    if scheduler == "synchronous":
        return _run_synchronous(tasks, todo, progress)
    return _run_dask(tasks, todo, scheduler, workers, progress)


def _progress(total: int, enabled: bool):
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(TextColumn("study"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TextColumn("ETA"), TimeRemainingColumn(), disable=not enabled,
                    transient=False)


def _run_synchronous(tasks, todo, progress) -> dict:
    results: dict = {}
    todo_keys = {t[0] for t in todo}
    with _progress(len(todo), progress) as bar:
        job = bar.add_task("tasks", total=len(todo))
        for key, fn, args, deps in tasks:
            results[key] = fn(*_resolve(args, deps, results))
            if key in todo_keys:
                bar.advance(job)
    return results


def _run_dask(tasks, todo, scheduler, workers, progress) -> dict:
    from dask.distributed import Client, LocalCluster, as_completed

    if scheduler:
        client = Client(scheduler)
        cluster = None
        threads = None
    else:
        n = workers or max(1, os.cpu_count() or 1)
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=40)
        client = Client(cluster)
        threads = 1
    try:
        futures: dict = {}
        for key, fn, args, deps in tasks:
            futures[key] = client.submit(fn, *_resolve(args, deps, futures), threads=threads,
                                         key=key, pure=False, retries=2)
        todo_keys = {t[0] for t in todo}
        with _progress(len(todo), progress) as bar:
            job = bar.add_task("tasks", total=len(todo))
            for fut in as_completed(list(futures.values())):
                fut.result()  # re-raise a task's error here
                if fut.key in todo_keys:
                    bar.advance(job)
        return {k: f.result() for k, f in futures.items()}
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def reproduce(cfg: StudyConfig, root: str | Path, scheduler: str | None = None,
              workers: int | None = None, overwrite: bool = False, progress: bool = True,
              echo: Callable[[str], None] = print) -> dict:
    """Run the study, then the analysis, figures, summary and report. Returns the summary."""
    from granular_sound.study.report import write_outputs

    cfg.validate()
    root = Path(root)
    _prepare_root(cfg, root, overwrite)
    t0 = time.perf_counter()
    results = run_tasks(cfg, root, scheduler, workers, progress, echo)
    t_tasks = time.perf_counter() - t0
    summary = write_outputs(cfg, root, results, echo)
    summary["wall_time_tasks"] = t_tasks
    summary["wall_time"] = time.perf_counter() - t0
    with atomic_path(root / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=1, default=float))
    echo(f"study done in {summary['wall_time']:.1f} s: {root / 'report.md'}, "
         f"{root / 'figures'}")
    return summary
