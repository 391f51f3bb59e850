"""``amplitude-scan``: where the linear theory stops holding.

For one packing, wave index, polarisation and eps, linear runs of Eq. (1) and nonlinear
runs of the full contact law (``dynamics.nonlinear``) at a list of amplitudes |A|
(default 1e-6 .. 1e-2, half decades), both from the same standing waves along x and y, each
analysed alone (``analysis.dataset.analyze_runs``: Omega and Gamma of Eq. (7), mapped to
Eq. (1)). The table gives Omega, Gamma of both, their relative departures
|X_nl - X_lin| / |X_lin| and the largest fraction of the contacts of t = 0 that are open
or new at any record; the amplitudes where Omega or Gamma departs by 1 % and by 10 % are
interpolated in log |A| - log departure between the bracketing amplitudes. The linear run
at each |A| has the same r_i(t) in its Fourier transform as the nonlinear one, so the
departure is that of the force law alone.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from granular_sound.cli.common import check_outputs, warnings_to_stderr
from granular_sound.errors import InputError

DEFAULT_AMPLITUDES = (1e-6, 3e-6, 1e-5, 3e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2)
LEVELS = (0.01, 0.1)
PERIODS = 20.0
"""Default duration: this many periods of the wave's carried frequency (the rms frequency
of the initial velocities over the normal modes, ``implicit.carried_frequency``)."""


def departure_amplitude(amplitudes, departures, level: float):
    """(|A| where the departure first reaches ``level``, how): interpolated linearly in
    log |A| and log departure between the last amplitude below and the first at or above
    ("interpolated"); the smallest amplitude when it is already there ("at or below");
    None when no amplitude reaches it ("not reached"). NaN departures (failed fits) are
    skipped."""
    a = np.asarray(amplitudes, dtype=float)
    d = np.asarray(departures, dtype=float)
    ok = np.isfinite(d)
    a, d = a[ok], d[ok]
    hit = np.flatnonzero(d >= level)
    if len(hit) == 0:
        return None, "not reached"
    i = int(hit[0])
    if i == 0:
        return float(a[0]), "at or below"
    lo_a, hi_a, lo_d, hi_d = a[i - 1], a[i], d[i - 1], d[i]
    if lo_d <= 0:
        return float(hi_a), "at or below"
    f = (math.log(level) - math.log(lo_d)) / (math.log(hi_d) - math.log(lo_d))
    return float(math.exp(math.log(lo_a) + f * (math.log(hi_a) - math.log(lo_a)))), \
        "interpolated"


def _fit(path: Path) -> tuple[float, float, bool]:
    from granular_sound.analysis.dataset import analyze_runs

    with warnings_to_stderr():
        _, summary = analyze_runs([path], overwrite=True)
    (m,) = summary["modes"]
    omega = float(m["omega"]) if m["omega"] is not None else math.nan
    gamma = float(m["gamma"]) if m["gamma"] is not None else math.nan
    return omega, gamma, bool(m["ok"])


def _figure(path: Path, rows: list[dict], title: str, marks: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from granular_sound.io.atomic import atomic_path

    amp = np.array([r["amplitude"] for r in rows])
    fig, axes = plt.subplots(3, 1, figsize=(5.0, 7.5), sharex=True)
    for ax, key, label in ((axes[0], "omega", r"$\Omega$ ($1/t_0$)"),
                           (axes[1], "gamma", r"$\Gamma$ ($1/t_0$)")):
        ax.plot(amp, [r[f"{key}_linear"] for r in rows], "k-", label="linear, Eq. (1)")
        ax.plot(amp, [r[f"{key}_nonlinear"] for r in rows], "o", color="C3",
                label="nonlinear contacts")
        ax.set_ylabel(label)
        for (what, level), a in marks.items():
            if what == key and a is not None:
                ax.axvline(a, color="0.5", ls=":" if level < 0.05 else "--", lw=1)
                ax.annotate(f"{100 * level:g} %", (a, 0.02), xycoords=("data", "axes fraction"),
                            fontsize=8, color="0.3")
    axes[0].legend(fontsize=8)
    frac = np.array([r["changed_fraction"] for r in rows])
    axes[2].plot(amp, np.where(frac > 0, frac, np.nan), "s", color="C0")
    axes[2].set_yscale("log")
    axes[2].set_ylabel("contacts changed (fraction)")
    axes[2].set_xlabel(r"$|A|$ ($d_0/t_0$)")
    for ax in axes:
        ax.set_xscale("log")
    axes[0].set_title(title, fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".").lower(), dpi=150)
    plt.close(fig)


def amplitude_scan(
    packing: Annotated[Path, typer.Argument(help="packing: package HDF5, GSD or extended XYZ")],
    k_index: int = typer.Option(..., "--k-index", help="wave index n >= 1, k = 2 pi n/L"),
    pol: str = typer.Option(..., "--pol", help="polarisation: L or T"),
    eps: float = typer.Option(..., "--eps", help="inelasticity eps = eta_n/sqrt(m k_n) >= 0"),
    direction: str = typer.Option("x,y", "--dir", help="axes of k averaged: x, y or x,y"),
    amplitudes: str = typer.Option(",".join(f"{a:g}" for a in DEFAULT_AMPLITUDES),
                                   "--amplitudes", help="|A| values (d0/t0), comma-separated"),
    t_max: float = typer.Option(None, "--t-max", help="duration of every run (t0); default "
                                f"{PERIODS:g} periods of the wave"),
    out_dir: Path = typer.Option(Path("amplitude_scan"), "--out-dir",
                                 help="folder of the run files (created; rerunning the "
                                 "command continues its complete runs)"),
    figure: Path = typer.Option(None, "--figure", help="figure (.png/.pdf/.svg); default "
                                "OUT_DIR/amplitude_scan.png"),
    table: Path = typer.Option(None, "--table", help="table (.csv); default "
                               "OUT_DIR/amplitude_scan.csv"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace existing outputs"),
    no_progress: bool = typer.Option(False, "--no-progress", help="no progress bars"),
) -> None:
    """Linear and nonlinear runs over |A|: Omega, Gamma and the contacts changed against
    |A|, and the amplitudes where Omega or Gamma departs from the linear value by 1 % and
    10 %."""
    from granular_sound.dynamics.implicit import carried_frequency
    from granular_sound.dynamics.nonlinear import simulate_nonlinear, validate_amplitude
    from granular_sound.dynamics.simulation import simulate, validate_run_parameters
    from granular_sound.dynamics.waves import (
        check_mode,
        initial_velocities,
        mode_block,
        mode_product,
    )
    from granular_sound.io.atomic import atomic_path
    from granular_sound.io.formats import load_configuration
    from granular_sound.io.loading import load_packing
    from granular_sound.operators.contact_operator import build_operator

    if pol not in ("L", "T"):
        raise InputError(f"--pol {pol!r}: give one polarisation, L or T")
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
    amps = sorted(amps)
    dirs = [t.strip() for t in str(direction).split(",") if t.strip()]
    modes = mode_product([k_index], [pol], dirs)
    validate_run_parameters(eps, 1.0 if t_max is None else t_max, None, None, amps[0], [])
    figure = figure if figure is not None else out_dir / "amplitude_scan.png"
    table = table if table is not None else out_dir / "amplitude_scan.csv"
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--out-dir {str(out_dir)!r} is a file, not a folder")
    out_dir.mkdir(parents=False, exist_ok=True)
    check_outputs([("--figure", figure, "figure"), ("--table", table, "csv")],
                  inputs=[packing], overwrite=overwrite)
    config = load_configuration(packing)
    for m in modes:
        check_mode(m, config.box, config.n)

    def echo(msg: str) -> None:
        typer.echo(msg, err=True)

    pk, state = load_packing(packing, echo=echo)
    if t_max is None:
        op = build_operator(pk, state, reorder=True)
        k, e = mode_block(pk.box, modes)
        omega_c = carried_frequency(op, initial_velocities(pk.positions[op.active], k, e, 1.0))
        t_max = float(f"{PERIODS * 2 * math.pi / omega_c:.3g}")
    rows = []
    common = dict(t_max=t_max, progress=not no_progress, packing_path=str(packing),
                  overwrite=overwrite, resume=not overwrite, echo=echo)
    for a in amps:
        tag = f"{a:.3e}".replace("+", "")
        lin_path = out_dir / f"linear_A{tag}.nc"
        nl_path = out_dir / f"nonlinear_A{tag}.nc"
        try:
            simulate(pk, state, eps, modes, amplitude=a, fixed_positions=False, out=lin_path,
                     **common)
            nl = simulate_nonlinear(pk, state, eps, modes, amplitude=a, out=nl_path, **common)
        except KeyboardInterrupt:
            echo("interrupted: rerun the same command to continue the scan")
            raise typer.Exit(130) from None
        om_l, ga_l, ok_l = _fit(lin_path)
        om_n, ga_n, ok_n = _fit(nl_path)
        n0 = max(int(nl.attrs["n_contacts_initial"]), 1)
        changed = (nl["contacts_opened"].values + nl["contacts_closed"].values).max(axis=1)
        rows.append({
            "amplitude": a, "omega_linear": om_l, "omega_nonlinear": om_n,
            "omega_departure": abs(om_n - om_l) / abs(om_l),
            "gamma_linear": ga_l, "gamma_nonlinear": ga_n,
            "gamma_departure": abs(ga_n - ga_l) / abs(ga_l),
            "changed_fraction": float(changed.mean() / n0),
            "contacts_initial": n0, "fits_ok": int(ok_l and ok_n),
        })
    marks = {}
    lines = []
    for key in ("omega", "gamma"):
        for level in LEVELS:
            a, how = departure_amplitude(amps, [r[f"{key}_departure"] for r in rows], level)
            marks[(key, level)] = a
            shown = "not reached" if a is None else (f"{a:.2g}" if how == "interpolated" else
                                                     f"<= {a:.2g}")
            lines.append(f"{key.capitalize()} departs by {100 * level:g} % at |A| = {shown}")
    with atomic_path(table) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    title = (f"{packing.name}: k index {k_index} ({modes[0].pol}, "
             f"{'+'.join(m.direction for m in modes)}), eps = {eps:g}, t <= {t_max:g}")
    _figure(figure, rows, title, marks)
    typer.echo(title)
    typer.echo(f"{'|A|':>9} {'Omega_lin':>10} {'Omega_nl':>10} {'dOmega':>9} {'Gamma_lin':>10} "
               f"{'Gamma_nl':>10} {'dGamma':>9} {'changed':>9}")
    for r in rows:
        typer.echo(f"{r['amplitude']:9.2g} {r['omega_linear']:10.5g} {r['omega_nonlinear']:10.5g} "
                   f"{r['omega_departure']:9.2e} {r['gamma_linear']:10.5g} "
                   f"{r['gamma_nonlinear']:10.5g} {r['gamma_departure']:9.2e} "
                   f"{r['changed_fraction']:9.2e}" + ("" if r["fits_ok"] else "  [fit not ok]"))
    for line in lines:
        typer.echo(line)
    typer.echo(f"wrote {table} and {figure}", err=True)


def register(app: typer.Typer) -> None:
    app.command(name="amplitude-scan")(amplitude_scan)
