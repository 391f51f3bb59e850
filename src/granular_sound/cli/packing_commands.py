"""``pack``, ``info``, ``export``: making, describing and converting packings."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from granular_sound.cli.common import check_outputs
from granular_sound.errors import InputError

OVERWRITE_HELP = "replace an existing output (never one of the inputs)"


def pack(
    n: int = typer.Option(..., "--n", help="number of disks (>= 2)"),
    seed: int = typer.Option(0, "--seed", help="seed of the random initial positions"),
    out: Path = typer.Option(..., "--out", help="output HDF5 file"),
    phi: float = typer.Option(0.9, "--phi", help="area fraction, in (0, 1)"),
    size_ratio: float = typer.Option(1.4, "--size-ratio", help="d_L / d_S (>= 1)"),
    fraction_large: float = typer.Option(0.5, "--fraction-large", help="share of large disks"),
    aspect_ratio: float = typer.Option(1.0, "--aspect-ratio", help="box Ly / Lx"),
    tolerance: float = typer.Option(1e-9, "--tolerance", help="stop at max |F|/m below this"),
    max_iterations: int = typer.Option(2_000_000, "--max-iterations", help="FIRE budget"),
    overwrite: bool = typer.Option(False, "--overwrite/--no-overwrite", help=OVERWRITE_HELP),
    backend: str = typer.Option("numba", "--backend", help="FIRE kernels: numba (CPU) or jax"),
    minimizer: str = typer.Option(
        "auto", "--minimizer",
        help="auto (domain-fire from 2^17 disks on with numba, fire below), fire (FIRE with one "
             "control for the box), domain-fire (a control per domain of 8192 disks; numba "
             "backend) or newton (FIRE to 1e-5, then Newton steps on the sparse Hessian; "
             "numba backend)"),
    stall_iterations: int = typer.Option(
        100_000, "--stall-iterations",
        help="stop, writing nothing, when the best max |F| has not halved within this many "
             "FIRE iterations (0: never)"),
    quiet: bool = typer.Option(False, "--quiet"),
) -> None:
    """Make a jammed packing by FIRE 2.0 from random positions and write it to HDF5."""
    from granular_sound.io.formats import save_packing
    from granular_sound.jamming.minimizers import check_minimizer, resolve_minimizer
    from granular_sound.jamming.packing import (
        MinimizationFailed,
        analyse,
        make_packing,
        validate_packing_parameters,
    )

    validate_packing_parameters(n, phi, size_ratio, fraction_large, aspect_ratio, tolerance,
                                max_iterations)
    check_outputs([("--out", out, "packing")], overwrite=overwrite)
    from granular_sound.jamming.fire import FireParams

    if isinstance(stall_iterations, bool) or stall_iterations < 0:
        raise InputError(f"--stall-iterations {stall_iterations}: must be an integer >= 0 "
                         "(0: never)")
    fire_params = FireParams(stall_iterations=stall_iterations)
    if backend not in ("numba", "jax"):
        raise InputError(f"--backend {backend!r}: accepted backends are numba and jax")
    check_minimizer(minimizer, "--minimizer")
    ran = resolve_minimizer(minimizer, n, backend)
    if ran == "domain-fire" and backend != "numba":
        raise InputError(f"--minimizer {minimizer} runs FIRE with domains ({n} disks) on the "
                         f"numba backend: drop --backend {backend}, or give --minimizer fire")
    if minimizer == "newton":
        if backend != "numba":
            raise InputError("--minimizer newton runs FIRE on the numba backend: drop "
                             f"--backend {backend}")
        from granular_sound.jamming.newton import factor_bytes
        from granular_sound.resources import check_memory

        check_memory(factor_bytes(n), f"the Cholesky factor of the Hessian of {n} disks")
    if backend == "jax":
        from granular_sound.dynamics.backends import get_backend

        get_backend("jax")  # a clear error now if JAX is not installed
    observer = newton_observer = None
    if not quiet:
        import time

        start = time.perf_counter()

        def observer(state):
            typer.echo(f"  FIRE iteration {state.iteration:8d}  max|F| {state.max_force:.3e}  "
                       f"E/N {state.energy / n:.6e}  dt {state.dt:.3f}  "
                       f"{time.perf_counter() - start:7.1f} s", err=True)

        def newton_observer(step):
            typer.echo(f"  Newton step {step.step:4d}  max|F| {step.max_force:.3e}  "
                       f"dE {step.energy_change:.3e}  {'kept' if step.kept else 'rejected'}"
                       f"  {step.wall_time:.1f} s", err=True)
    try:
        packing = make_packing(n, seed, phi, size_ratio, fraction_large, aspect_ratio, tolerance,
                               max_iterations, fire_params, observer=observer, backend=backend,
                               minimizer=minimizer, newton_observer=newton_observer)
    except MinimizationFailed as exc:
        msg = str(exc).replace("raise max_iterations", "raise --max-iterations").replace(
            "raise stall_iterations", "raise --stall-iterations")
        typer.echo(f"error: {msg}; nothing written", err=True)
        raise typer.Exit(1) from None
    state = analyse(packing)
    save_packing(out, packing, state, overwrite=True)
    m = packing.metadata
    newton = (f" + {m['newton_steps']} Newton steps ({m['factorizations']} factorisations)"
              if minimizer == "newton" else "")
    typer.echo(
        f"wrote {out}: N = {n}, phi = {packing.phi:.6f}, box {packing.box.lx:.6g} x "
        f"{packing.box.ly:.6g}, {m['iterations']} FIRE iterations{newton} in "
        f"{m['wall_time']:.2f} s, "
        f"max |F| = {state.max_force:.3e}, Z = {state.z:.4f}, p = {state.pressure:.5g}, "
        f"E/N = {state.energy:.5g}, rattlers = {state.n_rattlers}"
    )


def describe(path: Path, tolerance: float | None = None) -> dict:
    """The ``info`` summary of any supported configuration file."""
    from granular_sound.io.formats import load_configuration
    from granular_sound.jamming.packing import analyse

    packing = load_configuration(path)
    state = analyse(packing)
    meta = packing.metadata
    tol = float(tolerance if tolerance is not None else meta.get("tolerance", 1e-9))
    seed = meta.get("seed")
    return {
        "path": str(path),
        "n": packing.n,
        "phi": packing.phi,
        "box": [packing.box.lx, packing.box.ly],
        "z": state.z,
        "pressure": state.pressure,
        "energy": state.energy,
        "max_force": state.max_force,
        "n_rattlers": state.n_rattlers,
        "n_contacts": len(state.contacts),
        "seed": None if seed is None or seed == -1 else int(seed),
        "tolerance": tol,
        "jammed": state.jammed(tol),
        "iterations": meta.get("iterations"),
        "wall_time": meta.get("wall_time"),
        "version": meta.get("version"),
        "packing_id": packing.identity,
    }


def info(
    path: Path = typer.Argument(..., help="packing: HDF5, GSD or extended XYZ"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
    tolerance: float = typer.Option(None, "--tolerance", help="force tolerance for 'jammed'"),
) -> None:
    """Describe a packing: N, phi, box, Z, pressure, energy, max force, rattlers, jammed."""
    d = describe(path, tolerance)
    if as_json:
        typer.echo(json.dumps(d))
        return
    for k, v in d.items():
        typer.echo(f"{k:12s} {v}")


def export(
    path: Path = typer.Argument(..., help="packing file"),
    fmt: str = typer.Option(..., "--format", help="gsd or xyz"),
    out: Path = typer.Option(..., "--out", help="output file: .gsd or .xyz/.extxyz"),
    overwrite: bool = typer.Option(False, "--overwrite", help=OVERWRITE_HELP),
) -> None:
    """Write a packing as GSD (float32 positions) or extended XYZ (exact)."""
    from granular_sound.io.formats import load_configuration, write_gsd, write_xyz

    if fmt not in ("gsd", "xyz"):
        raise InputError(f"--format {fmt!r}: accepted formats are gsd and xyz")
    check_outputs([("--out", out, fmt)], inputs=[path], overwrite=overwrite)
    packing = load_configuration(path)
    (write_gsd if fmt == "gsd" else write_xyz)(out, packing, overwrite=True)
    typer.echo(f"wrote {out} ({fmt}, N = {packing.n})")


def register(app: typer.Typer) -> None:
    app.command()(pack)
    app.command()(info)
    app.command()(export)
