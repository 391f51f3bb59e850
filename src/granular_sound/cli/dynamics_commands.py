"""``simulate`` (standing waves, Eq. (1), or the full contact law with ``--nonlinear``) and
``crystal`` (the exact test configuration)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from granular_sound.cli.common import check_outputs
from granular_sound.errors import InputError

OVERWRITE_HELP = "replace an existing output (never one of the inputs)"
NONLINEAR_HELP = ("the full contact law on the actual positions (harmonic overlap, normal "
                  "dashpot), contacts that open and close, instead of Eq. (1)")
KT_HELP = ("tangential stiffness k_t / k_n (>= 0): with --kt or --etat the disks rotate "
           "(u_x, u_y, theta per disk) and --pol may include R (theta_dot = A sin(k.r))")
ETAT_HELP = "tangential viscosity eta_t / eta_n (>= 0; rotations as for --kt)"


def _unique(values: list, name: str, text: str) -> list:
    for i, v in enumerate(values):
        if v in values[:i]:
            raise InputError(f"{name} {text!r}: {v} is given twice; give each value once")
    return values


def _split(text: str, name: str, unique: bool = True) -> list[str]:
    items = [t.strip() for t in str(text).split(",") if t.strip()]
    if not items:
        raise InputError(f"{name} {text!r}: give at least one value (comma-separated)")
    return _unique(items, name, text) if unique else items


def _ints(text: str, name: str) -> list[int]:
    out = []
    for t in _split(text, name, unique=False):
        try:
            out.append(int(t))
        except ValueError:
            raise InputError(f"{name} {t!r}: must be an integer") from None
    return _unique(out, name, text)


def _floats(text: str, name: str) -> list[float]:
    out = []
    for t in _split(text, name, unique=False):
        try:
            out.append(float(t))
        except ValueError:
            raise InputError(f"{name} {t!r}: must be a number") from None
    return out


def simulate(
    packing: Annotated[Path, typer.Argument(help="packing: package HDF5, GSD or extended XYZ")],
    out: Annotated[Path, typer.Option("--out", help="run file (netCDF, docs/FORMATS.md)")],
    eps: float = typer.Option(..., "--eps", help="inelasticity eps = eta_n/sqrt(m k_n) >= 0"),
    k_index: str = typer.Option(..., "--k-index", help="k indices n >= 1, k = 2 pi n/L (1,2,..)"),
    pol: str = typer.Option("L,T", "--pol", help="polarisations: L, T, L,T; R (rotational) "
                            "with --kt or --etat"),
    direction: str = typer.Option("x", "--dir", help="axes of k: x, y or x,y"),
    t_max: float = typer.Option(..., "--t-max", help="duration (t0): a whole number of record "
                                "intervals (sample_every x dt; a refusal names the nearest)"),
    dt: float = typer.Option(None, "--dt", help="time step (t0); default from omega_max"),
    sample_every: int = typer.Option(None, "--sample-every", help="steps between records"),
    amplitude: float = typer.Option(1e-3, "--amplitude", help="|A| (d0/t0)"),
    fixed_positions: bool = typer.Option(False, "--fixed-positions",
                                         help="Fourier transform at r_i(0), not r_i(0)+u_i(t)"),
    resume: bool = typer.Option(False, "--resume", help="continue from OUT.ckpt"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing OUT"),
    keep_rattlers: bool = typer.Option(False, "--keep-rattlers",
                                       help="keep rattlers in the dynamics"),
    no_progress: bool = typer.Option(False, "--no-progress", help="no progress bar"),
    backend: str = typer.Option("numba", "--backend", help="kernel backend: numba or jax "
                                "(also with --kt/--etat)"),
    snapshot_times: str = typer.Option("", "--snapshot-times",
                                       help="times (t0) of full velocity snapshots, e.g. 0,50"),
    checkpoint_interval: float = typer.Option(300.0, "--checkpoint-interval", hidden=True),
    chunk_steps: int = typer.Option(None, "--chunk-steps", hidden=True),
    integrator: str = typer.Option("verlet", "--integrator",
                                   help="verlet (explicit) or crank-nicolson (implicit: long "
                                   "steps for the longest waves)"),
    steps_per_period: float = typer.Option(None, "--steps-per-period",
                                           help="the default step's accuracy: steps per "
                                           "period of the highest carried frequency "
                                           "(default 40; verlet also stays below half its "
                                           "stability limit)"),
    kt: float = typer.Option(None, "--kt", help=KT_HELP),
    etat: float = typer.Option(None, "--etat", help=ETAT_HELP),
    nonlinear: bool = typer.Option(False, "--nonlinear", help=NONLINEAR_HELP),
    skin: float = typer.Option(None, "--skin", help="--nonlinear: Verlet skin of the "
                               "neighbour list (d0; default 0.1)"),
) -> None:
    """Integrate m q'' = -D q - B q' for the standing waves k x pol x dir (one block); with
    --nonlinear the full contact law, whose contacts open and close."""
    if nonlinear:
        unsupported = [name for name, given in (
            ("--fixed-positions", fixed_positions),
            ("--snapshot-times", bool(snapshot_times.strip())),
            ("--integrator", integrator != "verlet"), ("--backend", backend != "numba"),
            ("--kt", kt is not None), ("--etat", etat is not None)) if given]
        _simulate_nonlinear(packing, out, eps, k_index, pol, direction, t_max, dt,
                            sample_every, amplitude, resume, overwrite, keep_rattlers,
                            not no_progress, checkpoint_interval, chunk_steps,
                            steps_per_period, skin, unsupported)
        return
    if skin is not None:
        raise InputError("--skin: only with --nonlinear (the linear runs keep their contacts)")
    if kt is not None or etat is not None:
        unsupported = ["--integrator"] if integrator != "verlet" else []
        _simulate_rotating(packing, out, eps, k_index, pol, direction, t_max, dt,
                           sample_every, amplitude, fixed_positions, overwrite, keep_rattlers,
                           not no_progress, kt, etat, steps_per_period, unsupported, resume,
                           snapshot_times, checkpoint_interval, chunk_steps, backend)
        return
    from granular_sound.dynamics.backends import get_backend
    from granular_sound.dynamics.schemes import check_scheme
    from granular_sound.dynamics.simulation import simulate as run_simulation
    from granular_sound.dynamics.simulation import validate_run_parameters
    from granular_sound.dynamics.waves import check_mode, mode_product
    from granular_sound.io.formats import load_configuration
    from granular_sound.io.loading import load_packing

    modes = mode_product(_ints(k_index, "--k-index"), _split(pol, "--pol"),
                         _split(direction, "--dir"))
    snaps = _floats(snapshot_times, "--snapshot-times") if snapshot_times.strip() else []
    validate_run_parameters(eps, t_max, dt, sample_every, amplitude, snaps)
    get_backend(backend)
    try:
        check_scheme(integrator)
    except InputError as exc:
        raise InputError(f"--integrator: {exc}") from None
    if steps_per_period is not None and not steps_per_period >= 4:
        raise InputError(f"--steps-per-period {steps_per_period!r}: must be a number >= 4")
    check_outputs([("--out", out, "run")], inputs=[packing], overwrite=overwrite or resume,
                  resumable=True)
    if checkpoint_interval < 0:
        raise InputError(f"--checkpoint-interval {checkpoint_interval!r}: must be >= 0 (s)")
    config = load_configuration(packing)
    for m in modes:  # the wave vectors need only the box: check them before any relaxation
        check_mode(m, config.box, config.n)

    def echo(msg: str) -> None:
        typer.echo(msg, err=True)

    pk, state = load_packing(packing, echo=echo, configuration=config)
    try:
        ds = run_simulation(pk, state, eps, modes, t_max, dt=dt, sample_every=sample_every,
                            amplitude=amplitude, fixed_positions=fixed_positions,
                            exclude_rattlers=not keep_rattlers, out=out, resume=resume,
                            overwrite=overwrite, progress=not no_progress, backend=backend,
                            snapshot_times=snaps, checkpoint_interval=checkpoint_interval,
                            chunk_steps=chunk_steps, packing_path=str(packing), echo=echo,
                            integrator=integrator, steps_per_period=steps_per_period)
    except KeyboardInterrupt:
        echo("interrupted: rerun the same command with --resume to continue")
        raise typer.Exit(130) from None
    a = ds.attrs
    typer.echo(f"wrote {out}: {ds.sizes['mode']} modes, {ds.sizes['time']} records, eps = "
               f"{a['eps']:g}, dt = {a['dt']:.4g}, {a['n_steps']} steps, N_active = "
               f"{a['n_active']} ({a['n_rattlers']} rattlers "
               f"{'excluded' if a['rattlers_excluded'] else 'kept'})")


def _simulate_rotating(packing: Path, out: Path, eps, k_index, pol, direction, t_max, dt,
                       sample_every, amplitude, fixed_positions, overwrite, keep_rattlers,
                       progress, kt, etat, steps_per_period, unsupported, resume,
                       snapshot_times, checkpoint_interval, chunk_steps,
                       backend: str = "numba") -> None:
    """``simulate --kt/--etat``: frictional disks with rotations (``dynamics.rotations``;
    ``--backend`` numba or jax)."""
    import math

    from granular_sound.dynamics.rotations import (
        check_frictional_backend,
        rotational_mode_product,
        simulate_frictional,
    )
    from granular_sound.dynamics.simulation import validate_run_parameters
    from granular_sound.dynamics.waves import check_mode
    from granular_sound.io.formats import load_configuration
    from granular_sound.io.loading import load_packing

    for name, v in (("--kt", kt), ("--etat", etat)):
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise InputError(f"{name} {v!r}: must be a finite number >= 0")
    if unsupported:
        raise InputError(f"{unsupported[0]}: not available with rotations (--kt, --etat): "
                         "explicit velocity-Verlet runs only")
    try:
        check_frictional_backend(backend)
    except InputError as exc:
        raise InputError(f"--backend: {exc}") from None
    modes = rotational_mode_product(_ints(k_index, "--k-index"), _split(pol, "--pol"),
                                    _split(direction, "--dir"))
    snaps = _floats(snapshot_times, "--snapshot-times") if snapshot_times.strip() else []
    validate_run_parameters(eps, t_max, dt, sample_every, amplitude, snaps)
    if steps_per_period is not None and not steps_per_period >= 4:
        raise InputError(f"--steps-per-period {steps_per_period!r}: must be a number >= 4")
    if checkpoint_interval < 0:
        raise InputError(f"--checkpoint-interval {checkpoint_interval!r}: must be >= 0 (s)")
    check_outputs([("--out", out, "run")], inputs=[packing], overwrite=overwrite or resume,
                  resumable=True)
    config = load_configuration(packing)
    for m in modes:
        check_mode(m, config.box, config.n)

    def echo(msg: str) -> None:
        typer.echo(msg, err=True)

    pk, state = load_packing(packing, echo=echo, configuration=config)
    try:
        ds = simulate_frictional(pk, state, eps, modes, t_max, kt or 0.0, etat or 0.0, dt=dt,
                                 sample_every=sample_every, amplitude=amplitude,
                                 fixed_positions=fixed_positions,
                                 exclude_rattlers=not keep_rattlers, out=out,
                                 overwrite=overwrite, steps_per_period=steps_per_period,
                                 progress=progress, packing_path=str(packing), echo=echo,
                                 resume=resume, snapshot_times=snaps,
                                 checkpoint_interval=checkpoint_interval,
                                 chunk_steps=chunk_steps, backend=backend)
    except KeyboardInterrupt:
        echo("interrupted: rerun the same command with --resume to continue")
        raise typer.Exit(130) from None
    a = ds.attrs
    typer.echo(f"wrote {out}: {ds.sizes['mode']} modes, {ds.sizes['time']} records, eps = "
               f"{a['eps']:g}, k_t/k_n = {a['kt']:g}, eta_t/eta_n = {a['etat']:g}, dt = "
               f"{a['dt']:.4g}, {a['n_steps']} steps, N_active = {a['n_active']} "
               f"({a['n_rattlers']} rattlers {'excluded' if a['rattlers_excluded'] else 'kept'})")


def _simulate_nonlinear(packing, out, eps, k_index, pol, direction, t_max, dt, sample_every,
                        amplitude, resume, overwrite, keep_rattlers, progress,
                        checkpoint_interval, chunk_steps, steps_per_period, skin,
                        unsupported) -> None:
    """``simulate --nonlinear``: ``dynamics.nonlinear.simulate_nonlinear`` on the packing."""
    from granular_sound.dynamics.nonlinear import (
        DEFAULT_SKIN,
        simulate_nonlinear,
        validate_amplitude,
    )
    from granular_sound.dynamics.simulation import validate_run_parameters
    from granular_sound.dynamics.waves import check_mode, mode_product
    from granular_sound.io.formats import load_configuration
    from granular_sound.io.loading import load_packing

    if unsupported:
        raise InputError(f"{', '.join(unsupported)}: not available with --nonlinear (its "
                         "Fourier transform always uses r_i(t); it runs velocity Verlet on "
                         "the numba backend, without snapshots or friction)")
    modes = mode_product(_ints(k_index, "--k-index"), _split(pol, "--pol"),
                         _split(direction, "--dir"))
    try:
        validate_amplitude(amplitude)
    except InputError as exc:
        raise InputError(f"--amplitude: {exc}") from None
    validate_run_parameters(eps, t_max, dt, sample_every, amplitude, [])
    if skin is not None and not (skin > 0 and skin < float("inf")):
        raise InputError(f"--skin {skin!r}: must be a finite number > 0 (d0)")
    if steps_per_period is not None and not steps_per_period >= 4:
        raise InputError(f"--steps-per-period {steps_per_period!r}: must be a number >= 4")
    if checkpoint_interval < 0:
        raise InputError(f"--checkpoint-interval {checkpoint_interval!r}: must be >= 0 (s)")
    check_outputs([("--out", out, "run")], inputs=[packing], overwrite=overwrite or resume,
                  resumable=True)
    config = load_configuration(packing)
    for m in modes:
        check_mode(m, config.box, config.n)

    def echo(msg: str) -> None:
        typer.echo(msg, err=True)

    pk, state = load_packing(packing, echo=echo, configuration=config)
    try:
        ds = simulate_nonlinear(pk, state, eps, modes, t_max, dt=dt, sample_every=sample_every,
                                amplitude=amplitude, exclude_rattlers=not keep_rattlers,
                                out=out, resume=resume, overwrite=overwrite, progress=progress,
                                checkpoint_interval=checkpoint_interval,
                                chunk_steps=chunk_steps, packing_path=str(packing), echo=echo,
                                skin=DEFAULT_SKIN if skin is None else skin,
                                steps_per_period=steps_per_period)
    except KeyboardInterrupt:
        echo("interrupted: rerun the same command with --resume to continue")
        raise typer.Exit(130) from None
    a = ds.attrs
    typer.echo(f"wrote {out}: nonlinear, {ds.sizes['mode']} modes, {ds.sizes['time']} records, "
               f"eps = {a['eps']:g}, |A| = {a['amplitude']:g}, dt = {a['dt']:.4g}, "
               f"{a['n_steps']} steps, N_active = {a['n_active']} ({a['n_rattlers']} rattlers "
               f"{'excluded' if a['rattlers_excluded'] else 'kept'}); contacts of t = 0 open "
               f"at most {int(ds['contacts_opened'].values.max())} of "
               f"{a['n_contacts_initial']}, new contacts at most "
               f"{int(ds['contacts_closed'].values.max())}")


def crystal(
    out: Annotated[Path, typer.Option("--out", help="output: .xyz/.extxyz or .h5/.hdf5")],
    nx: int = typer.Option(..., "--nx", help="disks per row (>= 3)"),
    ny: int = typer.Option(..., "--ny", help="rows (even, >= 4)"),
    spacing: float = typer.Option(0.95, "--spacing", help="lattice spacing a_l < diameter (d0)"),
    diameter: float = typer.Option(1.0, "--diameter", help="disk diameter (d0)"),
    overwrite: bool = typer.Option(False, "--overwrite/--no-overwrite", help=OVERWRITE_HELP),
) -> None:
    """Write the compressed triangular crystal (an exact test of the dynamics)."""
    from granular_sound.geometry.box import Box
    from granular_sound.io.formats import save_packing, write_xyz
    from granular_sound.jamming.crystal import triangular_crystal
    from granular_sound.jamming.packing import Packing
    from granular_sound.resources import check_memory, loaded_bytes

    suffix = out.suffix.lower()
    if suffix not in (".xyz", ".extxyz", ".h5", ".hdf5"):
        raise InputError(f"--out {str(out)!r}: write the crystal as extended XYZ (.xyz, "
                         ".extxyz) or HDF5 (.h5, .hdf5)")
    kind = "xyz" if suffix in (".xyz", ".extxyz") else "packing"
    check_outputs([("--out", out, kind)], overwrite=overwrite)
    if nx > 0 and ny > 0:
        check_memory(loaded_bytes(nx * ny), f"a crystal of {nx} x {ny} = {nx * ny} disks")
    packing = triangular_crystal(nx, ny, spacing, diameter)
    # NOTE: the crystal's box lengths are numpy scalars, whose repr() io.write_xyz would
    # write as "np.float64(...)"; plain floats keep the Lattice= line readable.
    packing = Packing(packing.positions, packing.diameters,
                      Box(float(packing.box.lx), float(packing.box.ly)), packing.metadata)
    (write_xyz if kind == "xyz" else save_packing)(out, packing, overwrite=True)
    typer.echo(f"wrote {out}: triangular crystal {nx} x {ny} = {packing.n} disks, box "
               f"{packing.box.lx:.6g} x {packing.box.ly:.6g}, phi = {packing.phi:.6f}")


def register(app: typer.Typer) -> None:
    from granular_sound.cli import scan_commands

    app.command()(simulate)
    app.command()(crystal)
    scan_commands.register(app)
