"""``amplitude-scan``: where the linear theory stops holding.

A thin layer over :mod:`granular_sound.analysis.amplitude_scan`: for one or more packings,
a wave index, polarisation and eps, linear and nonlinear runs at a list of amplitudes |A|
(default 1e-6 .. 1e-2, half decades) from the same standing waves along each direction,
each (packing, direction) fitted on its own; the table gives per amplitude the mean
relative changes of Omega and Gamma over those runs with their standard errors, and the
amplitudes where Omega or Gamma departs by 1 % and 10 % on the mean curve.
"""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Annotated

import typer

from granular_sound.analysis.amplitude_scan import (
    DEFAULT_AMPLITUDES,
    LEVELS,
    PERIODS,
    departure_amplitude,
    describe_departure,
)
from granular_sound.cli.common import check_outputs, warnings_to_stderr
from granular_sound.errors import InputError

__all__ = ["DEFAULT_AMPLITUDES", "LEVELS", "PERIODS", "amplitude_scan", "departure_amplitude",
           "register"]


def _parse_amplitudes(amplitudes: str) -> list[float]:
    from granular_sound.dynamics.nonlinear import validate_amplitude

    amps = []
    for t in [t.strip() for t in str(amplitudes).split(",") if t.strip()]:
        try:
            amps.append(float(t))
        except ValueError:
            raise InputError(f"--amplitudes {t!r}: must be a number") from None
    if not amps:
        raise InputError(f"--amplitudes {amplitudes!r}: give at least one amplitude "
                         "(comma-separated)")
    for a in amps:
        try:
            validate_amplitude(a)
        except InputError as exc:
            raise InputError(f"--amplitudes: {exc}") from None
    if len(set(amps)) != len(amps):
        raise InputError(f"--amplitudes {amplitudes!r}: an amplitude is given twice")
    return sorted(amps)


def amplitude_scan(
    packings: Annotated[list[Path], typer.Argument(
        help="packings: package HDF5, GSD or extended XYZ; several give error bars over "
        "(packing, direction)")],
    k_index: int = typer.Option(..., "--k-index", help="wave index n >= 1, k = 2 pi n/L"),
    pol: str = typer.Option(..., "--pol", help="polarisation: L or T"),
    eps: float = typer.Option(..., "--eps", help="inelasticity eps = eta_n/sqrt(m k_n) >= 0"),
    direction: str = typer.Option("x,y", "--dir", help="axes of k, each fitted on its own: "
                                  "x, y or x,y"),
    amplitudes: str = typer.Option(",".join(f"{a:g}" for a in DEFAULT_AMPLITUDES),
                                   "--amplitudes", help="|A| values (d0/t0), comma-separated"),
    t_max: float = typer.Option(None, "--t-max", help="duration of every run (t0); default "
                                f"{PERIODS:g} periods of the wave, per packing"),
    out_dir: Path = typer.Option(Path("amplitude_scan"), "--out-dir",
                                 help="folder of the run files (created; several packings: "
                                 "p0, p1, ... under it; rerunning the command continues its "
                                 "complete runs)"),
    figure: Path = typer.Option(None, "--figure", help="figure (.png/.pdf/.svg); default "
                                "OUT_DIR/amplitude_scan.png"),
    table: Path = typer.Option(None, "--table", help="table (.csv), with its metadata in "
                               "the .json beside it; default OUT_DIR/amplitude_scan.csv"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace existing outputs"),
    no_progress: bool = typer.Option(False, "--no-progress", help="no progress bars"),
) -> None:
    """Linear and nonlinear runs over |A|: the relative changes of Omega and Gamma and the
    contacts changed against |A| (mean and standard error over packings x directions), and
    the amplitudes where Omega or Gamma departs from the linear value by 1 % and 10 %."""
    from granular_sound.analysis import amplitude_scan as scan_lib
    from granular_sound.dynamics.simulation import validate_run_parameters
    from granular_sound.dynamics.waves import mode_product

    if pol not in ("L", "T"):
        raise InputError(f"--pol {pol!r}: give one polarisation, L or T")
    amps = _parse_amplitudes(amplitudes)
    dirs = [t.strip() for t in str(direction).split(",") if t.strip()]
    mode_product([k_index], [pol], dirs)
    validate_run_parameters(eps, 1.0 if t_max is None else t_max, None, None, amps[0], [])
    figure = figure if figure is not None else out_dir / "amplitude_scan.png"
    table = table if table is not None else out_dir / "amplitude_scan.csv"
    meta = scan_lib.metadata_path(table)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--out-dir {str(out_dir)!r} is a file, not a folder")
    scan_lib.check_packing_paths(packings)

    def check() -> None:
        check_outputs([("--figure", figure, "figure"), ("--table", table, "csv"),
                       ("--table", meta, "json")], inputs=packings, overwrite=overwrite)

    def echo(msg: str) -> None:
        typer.echo(msg, err=True)

    try:
        with warnings_to_stderr():
            result = scan_lib.amplitude_scan(
                packings, k_index, pol, eps, dirs, amps, t_max=t_max, out_dir=out_dir,
                overwrite=overwrite, progress=not no_progress, echo=echo, before_runs=check)
    except KeyboardInterrupt:
        echo("interrupted: rerun the same command to continue the scan")
        raise typer.Exit(130) from None
    rows = result.rows()
    scan_lib.write_table(table, result)
    command = ["granular-sound", "amplitude-scan", *map(str, packings), "--k-index",
               str(k_index), "--pol", pol, "--eps", f"{eps:g}", "--dir", ",".join(dirs),
               "--amplitudes", ",".join(f"{a:g}" for a in amps),
               *(["--t-max", f"{t_max:g}"] if t_max is not None else []),
               "--out-dir", str(out_dir)]
    scan_lib.write_metadata(meta, result, {"command": shlex.join(command)})
    scan_lib.write_figure(figure, result)
    title = result.title()
    n_runs = len(result.runs)
    typer.echo(title + (f" ({n_runs} runs: mean +- standard error)" if n_runs > 1 else ""))
    typer.echo(f"{'|A|':>9} {'Omega_lin':>10} {'Omega_nl':>10} {'dOmega/Om':>10} {'+-':>8} "
               f"{'Gamma_lin':>10} {'Gamma_nl':>10} {'dGamma/Ga':>10} {'+-':>8} "
               f"{'changed':>9}")
    for r in rows:
        typer.echo(f"{r['amplitude']:9.2g} {r['omega_linear']:10.5g} "
                   f"{r['omega_nonlinear']:10.5g} {r['omega_change']:10.2e} "
                   f"{r['omega_change_stderr']:8.1e} {r['gamma_linear']:10.5g} "
                   f"{r['gamma_nonlinear']:10.5g} {r['gamma_change']:10.2e} "
                   f"{r['gamma_change_stderr']:8.1e} {r['changed_fraction']:9.2e}"
                   + ("" if r["fits_ok"] else "  [fit not ok]"))
    for (key, level), (a, how) in result.departures().items():
        typer.echo(f"{key.capitalize()} departs by {100 * level:g} % at |A| = "
                   f"{describe_departure(a, how)}")
    typer.echo(f"wrote {table}, {meta} and {figure}", err=True)


def register(app: typer.Typer) -> None:
    app.command(name="amplitude-scan")(amplitude_scan)
