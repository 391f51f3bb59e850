"""``reproduce``: the paper's whole study with one command, or its projected cost."""

from __future__ import annotations

import math
from pathlib import Path

import typer

from granular_sound.cli.common import option
from granular_sound.errors import InputError, OutputExists


def reproduce(
    preset: str = typer.Option("small", "--preset", help="tiny, small, medium, paper or friction"),
    config: Path = typer.Option(None, "--config", help="a study TOML (see --dump-config)"),
    out: Path = typer.Option(Path("study"), "--out", help="study folder (resumable)"),
    dump_config: bool = typer.Option(False, "--dump-config",
                                     help="print the preset's TOML and exit"),
    scheduler: str = typer.Option(None, "--scheduler",
                                  help="Dask scheduler address, or 'synchronous' to run in "
                                       "this process; default: a local cluster"),
    scheduler_timeout: float = typer.Option(5.0, "--scheduler-timeout",
                                            help="seconds to wait for the scheduler to answer "
                                                 "and for a worker to connect"),
    workers: int = typer.Option(None, "--workers", help="local cluster worker processes"),
    overwrite: bool = typer.Option(False, "--overwrite",
                                   help="reuse a folder that holds another study's config"),
    backend: str = typer.Option(None, "--backend",
                                help="numba (CPU) or jax (GPU); overrides the config"),
    no_progress: bool = typer.Option(False, "--no-progress"),
    estimate: bool = typer.Option(False, "--estimate",
                                  help="print the projected wall time and peak memory of "
                                       "the study on this machine, per stage, and exit "
                                       "(runs nothing; times the kernels for a few seconds "
                                       "unless --out holds the study's costs.json)"),
    as_json: bool = typer.Option(False, "--json", help="with --estimate: one JSON object"),
) -> None:
    """Run the paper's study: packings, moduli, dynamics, analysis, figures 1-7, report.

    Interrupted (Ctrl-C, a killed process or machine), it resumes when the same command is
    run again: finished tasks are kept, each in its own file."""
    from granular_sound.study.config import StudyConfig
    from granular_sound.study.config import preset as get_preset
    from granular_sound.study.tasks import StudyInterrupted, check_scheduler_address
    from granular_sound.study.tasks import reproduce as run

    if as_json and not estimate:
        raise InputError("--json: only with --estimate")
    if estimate and dump_config:
        raise InputError("--estimate, --dump-config: give one of them")
    with option("--config"):
        cfg = StudyConfig.from_toml(config) if config is not None else get_preset(preset)
    if backend is not None:
        cfg.backend = backend
    if estimate:
        _estimate(cfg, out, workers, scheduler, as_json)
        return
    if dump_config:
        cfg.validate(memory=False)
        typer.echo(cfg.to_toml(), nl=False)
        return
    cfg.validate()
    if workers is not None and workers < 1:
        raise InputError(f"--workers {workers}: must be >= 1")
    if not (scheduler_timeout > 0 and math.isfinite(scheduler_timeout)):
        raise InputError(f"--scheduler-timeout {scheduler_timeout}: must be a number > 0 (s)")
    if scheduler not in (None, "synchronous"):
        with option("--scheduler"):
            check_scheduler_address(scheduler)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {str(out)!r} exists and is not a folder")
    try:
        run(cfg, out, scheduler=scheduler, workers=workers, overwrite=overwrite,
            progress=not no_progress, echo=lambda s: typer.echo(s, err=True),
            scheduler_timeout=scheduler_timeout)
    except OutputExists as exc:
        raise InputError(f"--out: {exc}: use another --out, or --overwrite to start afresh "
                         "there") from None
    except StudyInterrupted as exc:
        typer.echo(f"interrupted: the finished tasks are kept in {exc.root}; rerun the same "
                   "command to resume", err=True)
        raise typer.Exit(130) from None


def _estimate(cfg, out: Path, workers: int | None, scheduler: str | None,
              as_json: bool) -> None:
    """``--estimate``: the projection of ``study.costs.estimate`` on stdout. The cost model
    is the one in ``out``'s costs.json when the study folder has one (what the study would
    choose by), else measured now and not stored; every input is checked first."""
    import json
    import os

    from granular_sound.study.costs import (
        COSTS_NAME,
        CostModel,
        cluster_plan,
        format_estimate,
        measure_costs,
    )
    from granular_sound.study.costs import estimate as project
    from granular_sound.study.tasks import block_steps, check_scheduler_address, study_timestep

    cfg.validate(memory=False)
    if cfg.backend != "numba":
        raise InputError(f"--estimate: the cost model times the numba (CPU) kernels; "
                         f"backend {cfg.backend!r} is not modelled")
    if any(p != [0.0, 0.0] for p in cfg.friction):
        # NOTE: the cost model times the frictionless kernels only
        raise InputError(f"--estimate: friction = {cfg.friction!r}: the cost model does not "
                         "time the dynamics with rotations; accepted: studies without "
                         "friction points (or with [0, 0] alone)")
    if workers is not None and workers < 1:
        raise InputError(f"--workers {workers}: must be >= 1")
    if scheduler == "synchronous":
        if workers not in (None, 1):
            raise InputError("--workers: a synchronous study runs one task at a time")
        workers = 1
    elif scheduler is not None:
        with option("--scheduler"):
            check_scheduler_address(scheduler)
        if workers is None:
            raise InputError("--estimate with --scheduler ADDRESS: give --workers, the "
                             "number of workers of that cluster (nothing is contacted)")
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {str(out)!r} exists and is not a folder")
    # a local cluster of --workers as the study would size it (refused where it would be)
    plan = cluster_plan(cfg, workers) if scheduler is None and workers is not None else None
    stored = out / COSTS_NAME
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None  # before any timing
    if stored.exists():
        with option("--out"):
            model = CostModel.load(stored)
        typer.echo(f"cost model: {stored} (measured {model.created})", err=True)
    else:
        typer.echo("cost model: timing this machine's kernels (a few seconds once numba has "
                   "compiled them: the first time, minutes; not stored)", err=True)
        model = measure_costs(nb=len(cfg.pols) * len(cfg.dirs))
    est = project(cfg, model, block_steps=block_steps, timestep=study_timestep,
                  workers=workers, measure=not stored.exists() and cfg.integrator == "auto",
                  background_load=load, plan=plan)
    if as_json:
        typer.echo(json.dumps(est, indent=1, default=float))
    else:
        typer.echo(format_estimate(est))


def register(app: typer.Typer) -> None:
    app.command()(reproduce)
