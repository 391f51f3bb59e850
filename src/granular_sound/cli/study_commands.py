"""``reproduce``: the paper's whole study with one command."""

from __future__ import annotations

from pathlib import Path

import typer

from granular_sound.errors import InputError


def reproduce(
    preset: str = typer.Option("small", "--preset", help="tiny, small, medium or paper"),
    config: Path = typer.Option(None, "--config", help="a study TOML (see --dump-config)"),
    out: Path = typer.Option(Path("study"), "--out", help="study folder (resumable)"),
    dump_config: bool = typer.Option(False, "--dump-config",
                                     help="print the preset's TOML and exit"),
    scheduler: str = typer.Option(None, "--scheduler",
                                  help="Dask scheduler address, or 'synchronous' to run in "
                                       "this process; default: a local cluster"),
    workers: int = typer.Option(None, "--workers", help="local cluster worker processes"),
    overwrite: bool = typer.Option(False, "--overwrite",
                                   help="reuse a folder that holds another study's config"),
    backend: str = typer.Option(None, "--backend",
                                help="numba (CPU) or jax (GPU); overrides the config"),
    no_progress: bool = typer.Option(False, "--no-progress"),
) -> None:
    """Run the paper's study: packings, moduli, dynamics, analysis, figures 1-7, report."""
    from granular_sound.study.config import StudyConfig
    from granular_sound.study.config import preset as get_preset
    from granular_sound.study.tasks import reproduce as run

    cfg = StudyConfig.from_toml(config) if config is not None else get_preset(preset)
    if backend is not None:
        cfg.backend = backend
    cfg.validate()
    if dump_config:
        typer.echo(cfg.to_toml(), nl=False)
        return
    if workers is not None and workers < 1:
        raise InputError(f"--workers {workers}: must be >= 1")
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {str(out)!r} exists and is not a folder")
    run(cfg, out, scheduler=scheduler, workers=workers, overwrite=overwrite,
        progress=not no_progress, echo=lambda s: typer.echo(s, err=True))


def register(app: typer.Typer) -> None:
    app.command()(reproduce)
