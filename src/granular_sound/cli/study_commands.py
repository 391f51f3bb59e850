"""``reproduce``: the paper's whole study with one command."""

from __future__ import annotations

import math
from pathlib import Path

import typer

from granular_sound.cli.common import option
from granular_sound.errors import InputError, OutputExists


def reproduce(
    preset: str = typer.Option("small", "--preset", help="tiny, small, medium or paper"),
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
) -> None:
    """Run the paper's study: packings, moduli, dynamics, analysis, figures 1-7, report.

    Interrupted (Ctrl-C, a killed process or machine), it resumes when the same command is
    run again: finished tasks are kept, each in its own file."""
    from granular_sound.study.config import StudyConfig
    from granular_sound.study.config import preset as get_preset
    from granular_sound.study.tasks import StudyInterrupted, check_scheduler_address
    from granular_sound.study.tasks import reproduce as run

    with option("--config"):
        cfg = StudyConfig.from_toml(config) if config is not None else get_preset(preset)
    if backend is not None:
        cfg.backend = backend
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


def register(app: typer.Typer) -> None:
    app.command()(reproduce)
