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

The local cluster is sized by memory (``study.costs.cluster_plan``). When only some of its
workers may hold a Crank-Nicolson factorisation, each task is submitted once its
dependencies are done, and a block that will run by Crank-Nicolson (:func:`block_plan`, as
the block itself decides) asks for the FACTORISE resource that only those workers have.

Distributed runs: the study folder is made absolute before any task is sent (a worker's
working folder is not the client's); the scheduler address is checked (its scheme, and an
answer within ``scheduler_timeout`` seconds); a probe run on every worker reads a file the
client wrote into the study folder and writes one back, so workers that cannot see the
folder are named before any work. Ctrl-C stops the workers quietly (they ignore SIGINT;
the client closes them) and raises :class:`StudyInterrupted`: rerunning the same command
resumes.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import signal
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path

from granular_sound.errors import InputError, OutputExists
from granular_sound.io.atomic import atomic_path
from granular_sound.study.config import StudyConfig, block_times
from granular_sound.study.layout import (
    CONFIG_NAME,
    fig1_path,
    moduli_path,
    packing_path,
    run_path,
)
from granular_sound.study.task_env import finished as _finished
from granular_sound.study.task_env import limit_threads as _limit_threads
from granular_sound.study.task_env import no_worker_client as _no_worker_client
from granular_sound.version import __version__


# ------------------------------------------------------------------------------ tasks
def task_pack(cfg: dict, s: int, out: str, threads: int | None = None) -> str:
    """Make and save sample ``s`` (skipped if its file exists), by ``cfg["minimizer"]``."""
    if Path(out).exists():
        return out
    _limit_threads(threads)
    from granular_sound.io.formats import save_packing
    from granular_sound.jamming.packing import make_packing

    Path(out).parent.mkdir(parents=True, exist_ok=True)
    p = make_packing(cfg["n"], cfg["seed"] + s, cfg["phi"], cfg["size_ratio"],
                     cfg["fraction_large"], 1.0, cfg["tolerance"], backend=cfg["backend"],
                     minimizer=cfg.get("minimizer", "fire"))  # configs before "auto"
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


class StudyInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM) stopped the study; the finished tasks' files are kept."""

    def __init__(self, root):
        self.root = str(root)
        super().__init__(f"study {self.root} interrupted")


__all__ = ["block_times", "study_timestep", "task_list", "run_tasks", "reproduce",
           "StudyInterrupted", "check_scheduler_address", "connect", "probe_folder"]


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
                  costs, out: str, threads: int | None = None) -> str:
    """The block (pols x dirs) of standing waves at one eps and wave index (skipped if done).

    ``mods`` are the moduli of every sample: t_max and the record interval follow from
    their mean sound speeds, so all samples share one time grid and average together.
    ``costs``: the study's cost model (``study.costs.CostModel``) or None, for
    :func:`block_steps`' choice of integrator. A partial run file (the block was
    interrupted) resumes from its checkpoint, or starts again without one."""
    if _finished(out):
        return out
    _limit_threads(threads)
    with _no_worker_client():
        return _simulate_block(packing_file, mods, eps, k_index, cfg, out, costs)


def _simulate_block(packing_file: str, mods: list[dict], eps: float, k_index: int, cfg: dict,
                    out: str, costs=None) -> str:
    from granular_sound.dynamics.simulation import simulate
    from granular_sound.dynamics.waves import Mode
    from granular_sound.io.loading import load_packing

    Path(out).parent.mkdir(parents=True, exist_ok=True)
    packing, state = load_packing(packing_file, allow_relax=False)
    t_max, dt, every, integrator = block_plan(cfg, mods, eps, k_index, packing.box.lx, costs)
    modes = [Mode(k_index, pol, d) for pol in cfg["pols"] for d in cfg["dirs"]]
    ckpt = str(out) + ".ckpt"
    if cfg.get("nonlinear"):
        from granular_sound.dynamics.nonlinear import simulate_nonlinear

        simulate_nonlinear(packing, state, eps, modes, t_max, dt=dt, sample_every=every,
                           amplitude=cfg["amplitude"], out=out, checkpoint=ckpt,
                           resume=True, progress=False,
                           packing_path=packing_file, skin=cfg.get("skin", 0.1))
        return out
    simulate(packing, state, eps=eps, modes=modes, t_max=t_max, dt=dt, sample_every=every,
             amplitude=cfg["amplitude"], fixed_positions=cfg["fixed_positions"],
             out=out, progress=False, packing_path=packing_file, backend=cfg["backend"],
             checkpoint=ckpt, resume=True, integrator=integrator)
    return out


def block_plan(cfg: dict, mods: list[dict], eps: float, k_index: int, lx: float,
               costs=None) -> tuple[float, float, int, str]:
    """(t_max, dt, sample_every, integrator) of the block at ``eps`` and ``k_index`` in a
    box of side ``lx``: its times from the mean sound speeds of the samples' moduli
    ``mods`` (:func:`block_times`), its steps by :func:`block_steps`, and t_max a whole
    number of record intervals, the last at or before the rule's t_max (simulate accepts
    no other; the same steps as the rule "floor(t_max / interval)" of earlier versions)."""
    v_l = sum(m["v_l"] for m in mods) / len(mods)
    v_t = sum(m["v_t"] for m in mods) / len(mods)
    t_max, sample_dt = block_times(cfg, k_index, lx, v_l, v_t)
    period_l = 2 * math.pi * lx / (v_l * 2 * math.pi * k_index)
    dt, every, integrator = block_steps(cfg, eps, t_max, sample_dt, period_l, costs)
    t_max = max(1, int(math.floor(t_max / (every * dt) * (1 + 1e-12)))) * (every * dt)
    return t_max, dt, every, integrator


def block_steps(cfg: dict, eps: float, t_max: float, sample_dt: float,
                period_l: float, costs=None) -> tuple:
    """(dt, sample_every, integrator) of a block, both steps chosen by accuracy on the
    period ``period_l`` of the L mode (the fastest the block carries): velocity Verlet's
    ``VERLET_STEPS_PER_PERIOD`` steps per period bounded by ``stability_fraction(eps)`` (0.8
    up to eps = 0.5, 0.4 above) of its stability limit at the bounds lambda_max(D) <=
    LAMBDA_BOUND, lambda_max(B) <= eps LAMBDA_BOUND
    (``dynamics.simulation.accurate_verlet_timestep``), recording every ``sample_dt``;
    Crank-Nicolson's ``implicit.implicit_steps_per_period`` (at least STEPS_PER_PERIOD, more
    at weak damping; none at eps = 0, where "auto" takes Verlet), unbounded (A-stable),
    recording every step (Nyquist at STEPS_PER_PERIOD / 2 times Omega_L or above: the
    block's whole spectrum). ``cfg["dt"]`` > 0
    fixes Verlet's step; ``cfg["nonlinear"]`` takes Verlet always. ``cfg["integrator"] =
    "auto"`` takes the cheaper by
    ``dynamics.implicit.choose_integrator`` with the cost model ``costs`` (the study's
    measured ``study.costs.CostModel``; None: choose_integrator's fixed model): a function
    of N, the step counts and the model's numbers, so every sample of the block chooses
    alike and their records share one time grid."""
    from granular_sound.dynamics.implicit import (
        accurate_timestep,
        choose_integrator,
        implicit_steps_per_period,
        run_steps_per_period,
    )
    from granular_sound.dynamics.simulation import (
        accurate_verlet_timestep,
        stability_fraction,
        stability_limit,
    )

    omega_l = 2 * math.pi / period_l
    if cfg.get("dt"):
        dt = float(cfg["dt"])
    else:
        dt = accurate_verlet_timestep(stability_limit(LAMBDA_BOUND, eps * LAMBDA_BOUND),
                                      omega_l, cfg.get("steps_per_period", 120.0),
                                      stability_fraction(eps))
    every = max(1, int(round(sample_dt / dt)))
    # eps = 0: no Crank-Nicolson step is accurate enough (implicit.MIN_DECAY); asked for
    # by name, it runs at STEPS_PER_PERIOD
    accurate = math.isfinite(implicit_steps_per_period(eps, omega_l))
    dt_cn = accurate_timestep(omega_l, run_steps_per_period(eps, omega_l))
    choice = cfg.get("integrator", "verlet")
    if cfg.get("nonlinear"):  # the full contact law: explicit steps only
        choice = "verlet"
    if choice == "auto":
        choice = "verlet" if not accurate else choose_integrator(
            cfg["n"], math.ceil(t_max / dt), math.ceil(t_max / dt_cn), costs,
            nb=len(cfg["pols"]) * len(cfg["dirs"]), eps=eps, sample_every=every)
    if choice == "crank-nicolson":
        return dt_cn, 1, choice
    return dt, every, choice


def task_fig1(cfg: dict, out: str, threads: int | None = None) -> str:
    """The paper's Fig. 1 run: N = fig1_n, T wave at k index fig1_k_index along x,
    eps = fig1_eps, with velocity snapshots at four times spanning the decay (resumes an
    interrupted run from its checkpoint)."""
    if _finished(out):
        return out
    _limit_threads(threads)
    with _no_worker_client():
        return _fig1_run(cfg, out)


def _fig1_run(cfg: dict, out: str) -> str:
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
             out=out, progress=False, snapshot_times=times, backend=cfg["backend"], resume=True)
    return out


# ---------------------------------------------------------------------- the task graph
def task_list(cfg: StudyConfig, root: Path, costs=None) -> list[tuple]:
    """Every task of the study as (key, function, args, dependency keys). An argument that
    is a dependency key, or a list of them, is replaced by those tasks' results. ``costs``
    (the study's cost model, or None) goes to every simulate task."""
    from granular_sound.study.friction_tasks import friction_task_list

    c = cfg.to_dict()
    # the frictionless blocks run L and T; a friction study runs them only for its
    # reference point [0, 0]
    c["pols"] = [p for p in cfg.pols if p != "R"]
    frictionless = not cfg.friction or (0.0, 0.0) in cfg.friction_points()
    tasks = []
    mkeys = [f"moduli-{s}" for s in range(cfg.samples)]
    for s in range(cfg.samples):
        tasks.append((f"pack-{s}", task_pack, (c, s, str(packing_path(root, s))), ()))
        if frictionless:
            tasks.append((mkeys[s], task_moduli, (f"pack-{s}", str(moduli_path(root, s))),
                          (f"pack-{s}",)))
    for s in range(cfg.samples if frictionless and c["pols"] else 0):
        for eps in cfg.eps:
            for k in cfg.k_indices:
                tasks.append((f"sim-{s}-{eps:g}-{k}", task_simulate,
                              (f"pack-{s}", mkeys, eps, k, c, costs,
                               str(run_path(root, s, eps, k))),
                              (f"pack-{s}", *mkeys)))
    tasks += friction_task_list(cfg, root)
    if cfg.fig1 and not cfg.friction:  # a friction study's report has no Fig. 1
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
    if root.exists() and not root.is_dir():
        raise InputError(f"study folder {str(root)!r} exists and is not a folder")
    try:
        root.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".probe-", dir=root)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise InputError(f"study folder {str(root)!r} cannot be created or written "
                         f"({exc.strerror or exc})") from None
    cpath = root / CONFIG_NAME
    if cpath.exists() and not overwrite:
        old = StudyConfig.from_toml(cpath)
        if old.to_dict() != cfg.to_dict():
            diff = sorted(k for k in cfg.to_dict() if cfg.to_dict()[k] != old.to_dict()[k])
            raise OutputExists(root, f"{str(root)!r} holds a study with other parameters "
                               f"({', '.join(diff)})")
    with atomic_path(cpath) as tmp:
        tmp.write_text(f"# granular-sound {__version__} study configuration\n" + cfg.to_toml())


def check_scheduler_address(address: str) -> str:
    """The address of a Dask scheduler, refused (InputError) unless its scheme is one Dask
    knows (tcp, tls, ws, wss, ucx, inproc; none means tcp) and it names a host."""
    from distributed.comm import registry

    text = str(address).strip()
    scheme, sep, where = text.partition("://")
    if not sep:
        scheme, where = "tcp", text
    known = sorted(registry.backends)
    if scheme not in known:
        raise InputError(f"scheduler {text!r}: unknown address scheme {scheme!r}; accepted: "
                         f"{', '.join(known)} (e.g. tcp://host:8786), 'synchronous', or none "
                         "for a local cluster")
    if not where or where.startswith(":"):
        raise InputError(f"scheduler {text!r}: no host; accepted: e.g. tcp://host:8786")
    return text


def run_tasks(cfg: StudyConfig, root: Path, scheduler: str | None = None,
              workers: int | None = None, progress: bool = True,
              echo: Callable[[str], None] = print, scheduler_timeout: float = 5.0,
              costs=None) -> dict:
    """Run every task not already done; return {key: result}. ``scheduler`` is None (a
    local Dask cluster), "synchronous" (in this process, for debugging and tests) or the
    address of a running Dask scheduler (which must answer within ``scheduler_timeout``
    seconds, and whose workers must see ``root``). ``costs``: the cost model every block's
    integrator is chosen by (``study.costs``; None: the fixed model)."""
    root = Path(root).absolute()
    if scheduler not in (None, "synchronous"):
        check_scheduler_address(scheduler)
    tasks = task_list(cfg, root, costs)
    todo = [t for t in tasks if not _finished(_output_of(t))]
    echo(f"study {root}: {len(tasks)} tasks, {len(tasks) - len(todo)} already done")
    if scheduler == "synchronous":
        try:
            return _run_synchronous(tasks, todo, progress)
        except StudyInterrupted:
            raise
        except KeyboardInterrupt:
            raise StudyInterrupted(root) from None
    plan = None
    if scheduler is None:  # the local cluster: as many workers as fit in memory
        from granular_sound.study.costs import cluster_plan

        plan = cluster_plan(cfg, workers)
        workers = plan.workers
        if plan.note:
            echo(f"local cluster: {plan.note}")
    place = _placement(costs) if plan is not None and plan.mixed else None
    return _run_dask(tasks, todo, scheduler, workers, progress, root, scheduler_timeout,
                     plan, place)


FACTORISE = "FACTORISE"
"""The Dask worker resource of the workers of a mixed local cluster that may hold a
Crank-Nicolson factorisation (``study.costs.cluster_plan``); a block that runs by
Crank-Nicolson asks for one unit of it, so only those workers run it."""


def _placement(costs) -> Callable[[tuple, dict], dict | None]:
    """The Dask resources a task asks for once its dependencies are done (``results``:
    {key: result}): a block that will run by Crank-Nicolson (:func:`block_plan`, with the
    box of its packing file, read once per file) asks for FACTORISE; every other task for
    nothing."""
    boxes: dict[str, float] = {}

    def place(task: tuple, results: dict) -> dict | None:
        key, fn, args, deps = task
        if fn is not task_simulate:
            return None
        pack_key, mkeys, eps, k_index, cfg, _, out = args
        if _finished(out):
            return None
        from granular_sound.io.formats import load_configuration

        path = results[pack_key]
        if path not in boxes:
            boxes[path] = load_configuration(path).box.lx
        lx = boxes[path]
        mods = [results[m] for m in mkeys]
        scheme = block_plan(cfg, mods, eps, k_index, lx, costs)[3]
        return {FACTORISE: 1} if scheme == "crank-nicolson" else None

    return place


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


def probe_folder(folder: str, name: str, token: str) -> str:
    """Run on a worker: '' when it can read the file ``name`` the client wrote into
    ``folder`` (holding ``token``) and write one beside it, else what went wrong."""
    import socket

    p = Path(folder) / name
    host = socket.gethostname()
    try:
        seen = p.read_text()
    except OSError as exc:
        return f"on {host}, {p} cannot be read ({exc.strerror or exc})"
    if seen != token:
        return f"on {host}, {p} holds another file (a different folder of the same name)"
    try:
        with atomic_path(Path(folder) / f"{name}.{host}.{os.getpid()}.ack") as tmp:
            tmp.write_text(token)
    except OSError as exc:
        return f"on {host}, {folder} cannot be written ({exc.strerror or exc})"
    return ""


def _probe_workers(client, root: Path, address: str, timeout: float) -> None:
    try:
        client.wait_for_workers(1, timeout=timeout)
    except Exception:  # noqa: BLE001 - distributed raises TimeoutError (or OSError)
        raise InputError(f"scheduler {address}: no worker connected within {timeout:g} s; "
                         "start workers (dask worker ADDRESS) or raise the timeout") from None
    name = f".probe-{uuid.uuid4().hex}"
    token = uuid.uuid4().hex
    (root / name).write_text(token)
    try:
        answers = client.run(probe_folder, str(root), name, token)
    except Exception as exc:  # noqa: BLE001 - a worker that cannot run the probe at all
        raise InputError(f"the workers of {address} cannot run the folder probe "
                         f"({type(exc).__name__}: {' '.join(str(exc).split())[:160]}): is "
                         "granular-sound installed where they run?") from None
    finally:
        for f in root.glob(f"{name}*"):
            with contextlib.suppress(OSError):
                f.unlink()
    bad = {w: msg for w, msg in answers.items() if msg}
    if bad:
        worker, msg = sorted(bad.items())[0]
        raise InputError(f"{len(bad)} of {len(answers)} workers cannot use the study folder "
                         f"{root} (worker {worker}: {msg}): give a study folder on a file "
                         "system that the workers share with this machine")


@contextlib.contextmanager
def _sigint_ignored():
    """SIGINT ignored while worker processes start, so that they inherit the disposition:
    a Ctrl-C at the terminal then reaches only this process, which stops them quietly."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def connect(scheduler: str, timeout: float = 5.0):
    """A dask Client of the scheduler at ``scheduler``; InputError (one line) for an address
    Dask refuses or a scheduler that does not answer within ``timeout`` seconds."""
    from dask.distributed import Client

    check_scheduler_address(scheduler)
    try:
        return Client(scheduler, timeout=timeout)
    except (OSError, TimeoutError) as exc:
        raise InputError(f"scheduler {scheduler}: no answer within {timeout:g} s "
                         f"({' '.join(str(exc).split())[:120]})") from None
    except (ValueError, TypeError) as exc:
        raise InputError(f"scheduler {scheduler}: {' '.join(str(exc).split())}") from None


LOCAL_CLUSTER_CONFIG = {
    "distributed.comm.timeouts.connect": "600s",
    "distributed.comm.timeouts.tcp": "600s",
    "distributed.scheduler.worker-ttl": "1 hour",
}
"""Dask settings of the study's own local cluster: its scheduler, client and workers are
processes of one machine, and on a machine that other jobs load (or with the study run at
a low priority) any of them may get no CPU for tens of seconds. Dask's defaults (30 s to
connect or hear from a comm, 5 min without a worker heartbeat) then cancel every task with
"scheduler-connection-lost"; these give a starved process ten minutes, an hour for a
worker. A scheduler given with ``--scheduler`` keeps its own settings."""


def _run_dask(tasks, todo, scheduler, workers, progress, root: Path,
              scheduler_timeout: float = 5.0, plan=None, place=None) -> dict:
    # distributed adds its defaults to dask's configuration when first imported; imported
    # inside ``dask.config.set`` below, the whole "distributed" section would count as set
    # there and be removed on leaving it, and the analysis's netCDF writer (xarray asks
    # dask for a scheduler) would then fail on the missing "distributed.comm" settings
    import dask
    import distributed  # noqa: F401

    if scheduler:
        return _run_on(tasks, todo, scheduler, workers, progress, root, scheduler_timeout)
    with dask.config.set(LOCAL_CLUSTER_CONFIG):
        return _run_on(tasks, todo, scheduler, workers, progress, root, scheduler_timeout,
                       plan, place)


def _local_cluster(workers: int | None, plan=None):
    """The study's local cluster: one-thread worker processes, ``plan.budgets`` bytes each
    before Dask's nanny stops one (``study.costs.cluster_plan``; "auto", the machine's
    memory over the workers, without a plan), the first ``plan.factorising`` of them with
    the FACTORISE resource when the plan is mixed."""
    from distributed import Nanny, Scheduler, SpecCluster
    from distributed.worker_memory import parse_memory_limit

    log = logging.getLogger("distributed.worker.memory")
    n = plan.workers if plan is not None else (workers or max(1, os.cpu_count() or 1))
    quiet = logging.ERROR
    specs = {}
    for i in range(n):
        options = {"nthreads": 1, "host": "127.0.0.1", "dashboard": False,
                   "dashboard_address": None, "silence_logs": quiet,
                   "memory_limit": (plan.budgets[i] if plan is not None and plan.budgets
                                    else parse_memory_limit("auto", 1, n, logger=log))}
        if plan is not None and plan.mixed and i < plan.factorising:
            options["resources"] = {FACTORISE: 1}
        specs[i] = {"cls": Nanny, "options": options}
    # the scheduler's HTTP server (metrics, no dashboard) on a free port, not on 8787
    scheduler = {"cls": Scheduler, "options": {"host": "127.0.0.1", "dashboard": False,
                                               "dashboard_address": "127.0.0.1:0"}}
    return SpecCluster(workers=specs, scheduler=scheduler, silence_logs=quiet)


def _run_on(tasks, todo, scheduler, workers, progress, root: Path,
            scheduler_timeout: float, plan=None, place=None) -> dict:
    """Submit every task to the scheduler (or to the local cluster of ``workers`` or
    ``plan``, :func:`_local_cluster`) and wait for all of them. Without ``place`` every
    task is submitted at once, its dependencies as futures; with it, each once its
    dependencies are done, asking for the Dask resources ``place(task, results)``."""
    from dask.distributed import Client, as_completed

    cluster = None
    if scheduler:
        client = connect(scheduler, scheduler_timeout)
        threads = None
    else:
        with _sigint_ignored():
            cluster = _local_cluster(workers, plan)
        client = Client(cluster)
        threads = 1
    futures: dict = {}
    waiting = list(tasks)

    def submit_ready(done: dict) -> list:
        ready = [t for t in waiting if place is None or all(d in done for d in t[3])]
        for task in ready:
            key, fn, args, deps = task
            resources = None
            if place is not None:
                resources = place(task, {d: done[d] for d in deps})
            futures[key] = client.submit(fn, *_resolve(args, deps, futures), threads=threads,
                                         key=key, pure=False, retries=2,
                                         resources=resources)
            waiting.remove(task)
        return [futures[t[0]] for t in ready]

    try:
        _probe_workers(client, root, scheduler or "(local cluster)", scheduler_timeout)
        done: dict = {}
        running = as_completed(submit_ready(done))
        todo_keys = {t[0] for t in todo}
        with _progress(len(todo), progress) as bar:
            job = bar.add_task("tasks", total=len(todo))
            for fut in running:
                done[fut.key] = fut.result()  # re-raise a task's error here
                if fut.key in todo_keys:
                    bar.advance(job)
                if waiting:
                    running.update(submit_ready(done))
        return {k: f.result() for k, f in futures.items()}
    except KeyboardInterrupt:
        with contextlib.suppress(Exception):
            client.cancel(list(futures.values()))
        raise StudyInterrupted(root) from None
    finally:
        with _sigint_ignored():
            with contextlib.suppress(Exception):
                client.close()
            if cluster is not None:
                with contextlib.suppress(Exception):
                    cluster.close()


def reproduce(cfg: StudyConfig, root: str | Path, scheduler: str | None = None,
              workers: int | None = None, overwrite: bool = False, progress: bool = True,
              echo: Callable[[str], None] = print, scheduler_timeout: float = 5.0) -> dict:
    """Run the study, then the analysis, figures, summary and report. Returns the summary.

    ``root`` is made absolute first (workers resolve paths in their own working folder).
    A study folder holding another configuration is refused (OutputExists) unless
    ``overwrite``. Ctrl-C raises :class:`StudyInterrupted` (rerun to resume). With
    ``integrator = "auto"`` the blocks' integrators are chosen by the cost model of the
    folder's ``costs.json``, measured on this machine and written there on the first run
    (``study.costs.study_costs``) and read back on every resume."""
    from granular_sound.study.costs import study_costs
    from granular_sound.study.friction_report import write_friction_outputs
    from granular_sound.study.report import write_outputs

    cfg.validate()
    if workers is not None and (isinstance(workers, bool) or int(workers) != workers
                                or workers < 1):
        raise InputError(f"workers = {workers!r}: must be an integer >= 1")
    if not (isinstance(scheduler_timeout, int | float) and scheduler_timeout > 0
            and math.isfinite(scheduler_timeout)):
        raise InputError(f"scheduler timeout = {scheduler_timeout!r}: must be a number > 0 (s)")
    if scheduler is None:  # an explicit worker count that does not fit, before any work
        from granular_sound.study.costs import cluster_plan

        cluster_plan(cfg, workers)
    if scheduler not in (None, "synchronous"):
        connect(scheduler, scheduler_timeout).close()  # answers, before any folder is made
    root = Path(root).absolute()
    _prepare_root(cfg, root, overwrite)
    t0 = time.perf_counter()
    try:
        costs = (study_costs(root, len(cfg.pols) * len(cfg.dirs), echo)
                 if cfg.integrator == "auto" else None)
        results = run_tasks(cfg, root, scheduler, workers, progress, echo, scheduler_timeout,
                            costs)
        t_tasks = time.perf_counter() - t0
        if cfg.friction:  # the friction points' analyses, figures and report
            summary = write_friction_outputs(cfg, root, echo)
        else:
            summary = write_outputs(cfg, root, results, echo)
        summary["wall_time_tasks"] = t_tasks
        summary["wall_time"] = time.perf_counter() - t0
        with atomic_path(root / "summary.json") as tmp:
            tmp.write_text(json.dumps(summary, indent=1, default=float))
    except StudyInterrupted:
        raise
    except KeyboardInterrupt:
        raise StudyInterrupted(root) from None
    echo(f"study done in {summary['wall_time']:.1f} s: {root / 'report.md'}, "
         f"{root / 'figures'}")
    return summary
