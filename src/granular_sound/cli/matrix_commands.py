"""``matrices``, ``moduli``, ``dos``: the Hessian and damping matrix of a packing, its static
elastic moduli and sound speeds, and its vibrational density of states."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated

import typer

from granular_sound.cli.common import check_outputs
from granular_sound.errors import InputError

RELAX_HELP = "relax a packing that is not in force balance with FIRE (default: refuse it)"
TOLERANCE_HELP = "force balance required: max |F_i|/m below this (d0/t0^2)"
ETA_HELP = "viscosity eta_n of B (>= 0; B is linear in it: the default 1 gives B / eta_n)"
KT_HELP = ("tangential stiffness k_t / k_n (>= 0): with --kt or --etat the disks rotate and "
           "D, B are 3n x 3n (u_x, u_y, theta per disk)")
ETAT_HELP = "tangential viscosity eta_t / eta_n (>= 0; rotations as for --kt)"
DOS_KT_HELP = ("with rotations: the spectrum of M^-1/2 D M^-1/2 (3n x 3n) for tangential "
               "stiffness k_t / k_n > 0")
MODULI_KT_HELP = ("tangential stiffness k_t / k_n (>= 0): > 0 adds tangential springs, and "
                  "the rotations relax with the translations (0: frictionless)")
KEEP_HELP = "keep rattlers (and their contacts) in D and B"
FIGURE_HELP = "also draw D(omega) and D(omega)/omega to this .png/.pdf/.svg"
OVERWRITE_HELP = "replace existing outputs (never one of the inputs)"


def load_balanced(path: Path, relax: bool, tolerance: float, echo=None):
    """(packing, state, relaxed): the packing of ``path`` in mechanical equilibrium.

    One above the force tolerance is refused with NotInEquilibrium (an InputError) that
    names its max force, unless ``relax``: then FIRE relaxes it (as
    ``io.loading.load_packing`` does) and ``echo`` is told the forces before and after.
    """
    from granular_sound.io.loading import load_packing

    if not (isinstance(tolerance, float | int) and math.isfinite(tolerance) and tolerance > 0):
        raise InputError(f"--tolerance {tolerance!r}: must be a number > 0")
    packing, state = load_packing(path, tolerance, allow_relax=relax, echo=None)
    relaxed = "relaxed_iterations" in packing.metadata
    if relaxed and echo:
        echo(f"{path}: relaxed with FIRE to max |F|/m = {state.max_force:.3e}")
    return packing, state, relaxed


def _echo_err(message: str) -> None:
    typer.echo(message, err=True)


def _check_active(packing, state) -> int:
    n_active = packing.n - state.n_rattlers
    if n_active < 3:
        raise InputError(f"the packing has {n_active} non-rattler disks ({state.n_rattlers} of "
                         f"{packing.n} are rattlers): need at least 3")
    return n_active


def matrices_command(
    path: Annotated[Path, typer.Argument(help="packing: HDF5, GSD or extended XYZ")],
    out: Annotated[Path, typer.Option("--out", help="output .npz (scipy sparse, D and B)")],
    eta: Annotated[float, typer.Option("--eta", help=ETA_HELP)] = 1.0,
    kt: Annotated[float | None, typer.Option("--kt", help=KT_HELP)] = None,
    etat: Annotated[float | None, typer.Option("--etat", help=ETAT_HELP)] = None,
    keep_rattlers: Annotated[bool, typer.Option("--keep-rattlers", help=KEEP_HELP)] = False,
    relax: Annotated[bool, typer.Option("--relax/--no-relax", help=RELAX_HELP)] = False,
    tolerance: Annotated[float, typer.Option("--tolerance", help=TOLERANCE_HELP)] = 1e-9,
    overwrite: Annotated[bool, typer.Option("--overwrite", help=OVERWRITE_HELP)] = False,
) -> None:
    """Assemble the Hessian D and damping matrix B (2n x 2n CSR; 3n x 3n with rotations
    when --kt or --etat is given) and save them to .npz."""
    from granular_sound.operators.matrices import build_matrices, save_matrices

    if not math.isfinite(eta) or eta < 0:
        raise InputError(f"--eta {eta!r}: the viscosity must be a finite number >= 0")
    for name, v in (("--kt", kt), ("--etat", etat)):
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise InputError(f"{name} {v!r}: must be a finite number >= 0")
    rotations = kt is not None or etat is not None
    check_outputs([("--out", out, "matrices")], inputs=[path], overwrite=overwrite)
    packing, state, relaxed = load_balanced(path, relax, tolerance, _echo_err)
    if not keep_rattlers:
        _check_active(packing, state)
    extra = dict(packing=str(path), relaxed=relaxed, tolerance=tolerance,
                 max_force=state.max_force)
    if rotations:
        from granular_sound.operators.frictional import (
            build_frictional_matrices,
            save_frictional_matrices,
        )

        m = build_frictional_matrices(packing, state, kt=kt or 0.0, etat=etat or 0.0, eta=eta,
                                      exclude_rattlers=not keep_rattlers)
        m.metadata.update(extra)
        save_frictional_matrices(out, m, overwrite=True)
        params = f"eta_n = {eta:g}, k_t/k_n = {m.kt:g}, eta_t/eta_n = {m.etat:g}"
    else:
        m = build_matrices(packing, state, eta=eta, exclude_rattlers=not keep_rattlers)
        meta = dict(m.metadata, **extra)
        save_matrices(out, m.D, m.B, m.active, m.eta, m.n_total, meta, overwrite=True)
        params = f"eta_n = {eta:g}"
    typer.echo(f"wrote {out}: D and B {m.D.shape[0]} x {m.D.shape[1]}, nnz {m.D.nnz}, "
               f"{m.n} active disks ({state.n_rattlers} rattlers "
               f"{'kept' if keep_rattlers else 'excluded'}), {params}")


def moduli_command(
    path: Annotated[Path, typer.Argument(help="packing: HDF5, GSD or extended XYZ")],
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    method: Annotated[str, typer.Option("--method", help="auto, direct or iterative")] = "auto",
    relax: Annotated[bool, typer.Option("--relax/--no-relax", help=RELAX_HELP)] = False,
    tolerance: Annotated[float, typer.Option("--tolerance", help=TOLERANCE_HELP)] = 1e-9,
    kt: Annotated[float, typer.Option("--kt", help=MODULI_KT_HELP)] = 0.0,
) -> None:
    """Static moduli, the displacement-gradient tensor A and continuum sound speeds (with
    tangential springs and rotations relaxing for --kt > 0)."""
    from granular_sound.statics.elasticity import moduli

    if method not in ("auto", "direct", "iterative"):
        raise InputError(f"--method {method!r}: accepted methods are auto, direct, iterative")
    if not (math.isfinite(kt) and kt >= 0):
        raise InputError(f"--kt {kt!r}: must be a finite number >= 0")
    packing, state, relaxed = load_balanced(path, relax, tolerance, _echo_err)
    _check_active(packing, state)
    result = moduli(packing, state, method=method, kt=kt)
    result.update(packing=str(path), relaxed=relaxed, packing_id=packing.identity)
    if as_json:
        typer.echo(json.dumps(result))
        return
    for k, v in result.items():
        typer.echo(f"{k:16s} {v}")


def dos_command(
    path: Annotated[Path, typer.Argument(help="packing: HDF5, GSD or extended XYZ")],
    out: Annotated[Path, typer.Option("--out", help="output CSV: omega, dos, dos_over_omega")],
    method: Annotated[str, typer.Option("--method", help="auto, exact or kpm")] = "auto",
    moments: Annotated[int, typer.Option("--moments", help="Chebyshev moments (kpm)")] = 1000,
    vectors: Annotated[int, typer.Option("--vectors", help="random vectors (kpm)")] = 16,
    seed: Annotated[int, typer.Option("--seed", help="seed of the random vectors (kpm)")] = 0,
    points: Annotated[int, typer.Option("--points", help="output frequencies (kpm)")] = 1000,
    bins: Annotated[int | None, typer.Option("--bins", help="histogram bins (exact)")] = None,
    kt: Annotated[float | None, typer.Option("--kt", help=DOS_KT_HELP)] = None,
    figure: Annotated[Path | None, typer.Option("--figure", help=FIGURE_HELP)] = None,
    relax: Annotated[bool, typer.Option("--relax/--no-relax", help=RELAX_HELP)] = False,
    tolerance: Annotated[float, typer.Option("--tolerance", help=TOLERANCE_HELP)] = 1e-9,
    overwrite: Annotated[bool, typer.Option("--overwrite", help=OVERWRITE_HELP)] = False,
) -> None:
    """Vibrational density of states D(omega) of the Hessian (exact or KPM; with rotations
    for --kt)."""
    from granular_sound.statics.dos import check_parameters, dos, write_csv, write_figure

    check_parameters(method, moments, vectors, points)
    if kt is not None and not (math.isfinite(kt) and kt > 0):
        raise InputError(f"--kt {kt!r}: must be a finite number > 0 (k_t = 0 leaves the "
                         "rotations free; leave --kt out for the frictionless DOS)")
    if bins is not None and bins < 1:
        raise InputError(f"--bins {bins!r}: must be an integer >= 1")
    check_outputs([("--out", out, "csv"), ("--figure", figure, "figure")], inputs=[path],
                  overwrite=overwrite)
    packing, state, relaxed = load_balanced(path, relax, tolerance, _echo_err)
    _check_active(packing, state)
    result = dos(packing, state, method=method, moments=moments, vectors=vectors, seed=seed,
                 points=points, bins=bins, kt=kt)
    if figure is not None:  # NOTE: the figure first: matplotlib is the likelier to fail
        write_figure(figure, result, overwrite=True)
    write_csv(out, result, {"packing": str(path), "packing_id": packing.identity,
                            "relaxed": relaxed, "n_rattlers": state.n_rattlers}, overwrite=True)
    msg = f"wrote {out} ({result.method}, {result.n_modes} modes"
    if figure is not None:
        msg += f"; figure {figure}"
    typer.echo(msg + ")")


def register(app: typer.Typer) -> None:
    app.command("matrices")(matrices_command)
    app.command("moduli")(moduli_command)
    app.command("dos")(dos_command)
