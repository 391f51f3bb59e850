"""``analyze``: VAFs, power spectra, damped-oscillation fits and Ioffe-Regel limits."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from granular_sound.cli.common import check_outputs, warnings_to_stderr
from granular_sound.errors import InputError


def analyze(
    runs: list[Path] = typer.Argument(..., help="run files written by 'simulate'"),
    out: Path = typer.Option(None, "--out", help="analysis netCDF file"),
    model: str = typer.Option("paper", "--model", help="paper: exp(-Gt)cos(Wt); dho: exact "
                              "damped oscillator"),
    t_min: float = typer.Option(None, "--t-min", help="fit window start (t0)"),
    t_max: float = typer.Option(None, "--t-max", help="fit window end (t0); default rule: "
                                "until exp(-Gamma t) = 0.05"),
    as_json: bool = typer.Option(False, "--json", help="print the JSON summary"),
    overwrite: bool = typer.Option(False, "--overwrite/--no-overwrite",
                                   help="replace an existing --out (never one of the runs)"),
    integrator_map: bool = typer.Option(True, "--integrator-map/--no-integrator-map",
                                        help="map fitted Omega, Gamma from the integrator's "
                                        "discrete dynamics to Eq. (1) (exact for one mode)"),
) -> None:
    """Analyse run files: C_L, C_T (Eq. 5), S(k, omega) (Eq. 6), fits (Eq. 7), IR (Eq. 8).

    Runs averaged in one group may differ in their record interval by up to 5 % (samples
    run with their own default dt): they are resampled onto one grid, with a warning; wave
    numbers within 1e-6 (relative) are one group, with a warning when not identical. Fits are
    mapped from the integrator's discrete dynamics to Eq. (1) (docs/PHYSICS.md); the raw
    values stay in the analysis file (fit_omega_raw, fit_gamma_raw)."""
    from granular_sound.analysis.dataset import analyze_runs

    check_outputs([("--out", out, "analysis")], inputs=runs, overwrite=overwrite)
    if model not in ("paper", "dho"):
        raise InputError(f"--model {model!r}: accepted models are paper and dho")
    with warnings_to_stderr():
        _, summary = analyze_runs(runs, out=out, model=model, t_min=t_min, t_max=t_max,
                                  overwrite=True, integrator_map=integrator_map)
    if as_json:
        typer.echo(json.dumps(summary, allow_nan=False))
        return
    for m in summary["modes"]:
        flag = "" if m["ok"] else f"  [not ok: {m.get('reason', '')}]"
        typer.echo(f"eps={m['eps']:<6g} {m['pol']} k={m['k']:.5f}  Omega={m['omega']}  "
                   f"Gamma={m['gamma']}  pi G/W={m['ir_ratio']}{flag}")
    for r in summary["ir"]:
        typer.echo(f"IR eps={r['eps']:g} {r['pol']}: k_IR={r['k_ir']} Omega_IR={r['omega_ir']} "
                   f"bracketed={r['bracketed']}")
    if out is not None:
        typer.echo(f"wrote {out}", err=True)


def register(app: typer.Typer) -> None:
    app.command()(analyze)
