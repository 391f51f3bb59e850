"""The integrator of Eq. (1), the run driver and the ``simulate``/``crystal`` commands.

Exact answers: the compressed triangular crystal (L and T modes along x and y are exact
damped oscillators, crystal.crystal_mode) and the reference VAFs of ref1024; conservation
laws; block = single modes; linearity; bitwise resume after an interruption or SIGKILL.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import xarray as xr

from granular_sound.cli.main import main as cli_main
from granular_sound.dynamics.implicit import carried_frequency
from granular_sound.dynamics.simulation import (
    STABILITY_FRACTION,
    STABILITY_FRACTION_WEAK_DAMPING,
    Integrator,
    accurate_verlet_timestep,
    default_timestep,
    estimate_bounds,
    open_run,
    simulate,
    stability_fraction,
    stability_limit,
)
from granular_sound.dynamics.waves import as_modes, initial_velocities, mode_block
from granular_sound.errors import InputError
from granular_sound.geometry.box import Box
from granular_sound.io.formats import write_xyz
from granular_sound.jamming.crystal import crystal_matrices, crystal_mode, triangular_crystal
from granular_sound.jamming.packing import Packing, analyse
from granular_sound.operators.contact_operator import build_operator

SPACING = 0.95
XY_MODES = [(1, "L", "x"), (1, "T", "x"), (1, "L", "y"), (1, "T", "y")]


@pytest.fixture(scope="module")
def crystal():
    p = triangular_crystal(16, 16, spacing=SPACING)
    return p, analyse(p)


@pytest.fixture(scope="module")
def small_crystal():
    p = triangular_crystal(8, 8, spacing=SPACING)
    # NOTE: plain-float box lengths, so that io.write_xyz writes a readable Lattice=
    p = Packing(p.positions, p.diameters, Box(float(p.box.lx), float(p.box.ly)), p.metadata)
    return p, analyse(p)


def vaf(ds: xr.Dataset, m: int) -> np.ndarray:
    """C(t) = Re[u(t) conj(u(0))] / |u(0)|^2 of the mode's own polarisation."""
    part = "l" if str(ds.pol.values[m]) == "L" else "t"
    u = ds[f"u_{part}_real"].values[m] + 1j * ds[f"u_{part}_imag"].values[m]
    return (u * np.conj(u[0])).real / abs(u[0]) ** 2


def exact_vaf(ds: xr.Dataset, m: int, eps: float) -> np.ndarray:
    k = np.array([float(ds.kx[m]), float(ds.ky[m])])
    omega, gamma = crystal_mode(k, str(ds.pol.values[m]), eps, SPACING)
    t = ds.time.values
    return np.exp(-gamma * t) * (np.cos(omega * t) - gamma / omega * np.sin(omega * t))


# ----------------------------------------------------------------- exact crystal answers
@pytest.mark.parametrize("eps", [0.0, 0.2])
def test_crystal_vaf_is_the_exact_damped_oscillator(crystal, eps):
    p, st = crystal
    ds = simulate(p, st, eps, XY_MODES, t_max=30.0, dt=0.002, sample_every=50,
                  fixed_positions=True, progress=False)
    assert ds.sizes["time"] == 301 and ds.time.values[-1] == pytest.approx(30.0)
    errors = [np.abs(vaf(ds, m) - exact_vaf(ds, m, eps)).max() for m in range(4)]
    assert max(errors) < 1e-6, errors
    # the damped modes really decay; at eps = 0 the crystal mode does not
    c_end = [abs(vaf(ds, m)[-200:]).max() for m in range(4)]
    assert (min(c_end) > 0.9) if eps == 0 else (max(c_end) < 0.95)


def test_convergence_order_is_two(crystal):
    p, st = crystal
    errors = []
    for dt in (0.04, 0.02, 0.01):
        ds = simulate(p, st, 0.3, [(2, "L", "x"), (2, "T", "y")], t_max=40.0, dt=dt,
                      sample_every=int(round(0.4 / dt)), fixed_positions=True, progress=False)
        errors.append(max(np.abs(vaf(ds, m) - exact_vaf(ds, m, 0.3)).max() for m in range(2)))
    orders = [math.log2(errors[0] / errors[1]), math.log2(errors[1] / errors[2])]
    assert all(1.9 < o < 2.1 for o in orders), (errors, orders)


def test_lanczos_bounds_against_the_crystal_spectrum(crystal):
    p, st = crystal
    op = build_operator(p, st)
    lam = 0.0
    lam_b = 0.0
    for nx_ in range(16):
        for ny_ in range(16):
            k = p.box.wave_vector(nx_, ny_)
            d, b = crystal_matrices(k, SPACING)
            lam = max(lam, np.linalg.eigvalsh(d)[-1])
            lam_b = max(lam_b, np.linalg.eigvalsh(b)[-1])
    bounds = estimate_bounds(op, 0.5)
    assert bounds.lambda_max == pytest.approx(lam, rel=1e-3)
    assert bounds.lambda_max <= lam * (1 + 1e-12)
    assert bounds.beta_max == pytest.approx(0.5 * lam_b, rel=1e-3)


def test_stability_limit_and_default_rule():
    assert stability_limit(4.0, 0.0) == pytest.approx(1.0, rel=1e-9)  # 2/omega_max
    assert stability_limit(0.0, 2.0) == pytest.approx(0.5, rel=1e-9)  # 1/beta
    assert stability_limit(4.0, 2.0) < 0.5
    assert default_timestep(4.0, 0.0) == 0.1  # 0.1 * 2/omega_max
    assert default_timestep(6.25, 0.0) == 0.08
    assert default_timestep(4.0, 8.0) == pytest.approx(0.25 * stability_limit(4.0, 8.0),
                                                       rel=1e-2)


def test_accuracy_step_fraction_of_the_limit():
    """Verlet's step by accuracy is bounded by 0.8 of the stability limit up to eps = 0.5,
    by 0.4 above; bad fractions and eps are refused."""
    assert stability_fraction(0.0) == stability_fraction(0.5) == STABILITY_FRACTION_WEAK_DAMPING
    assert STABILITY_FRACTION_WEAK_DAMPING == 0.8
    assert stability_fraction(0.5 + 1e-9) == stability_fraction(1.0) == STABILITY_FRACTION
    assert STABILITY_FRACTION == 0.4
    lim = stability_limit(8.0, 0.0)  # 2 / sqrt(8) = 0.7071
    assert accurate_verlet_timestep(lim, 1e-3) == 0.282  # 0.4 lim, 3 digits, rounded down
    assert accurate_verlet_timestep(lim, 1e-3, fraction=0.8) == 0.565
    assert accurate_verlet_timestep(lim, 1.0, fraction=0.8) == 0.0523  # 2 pi / 120
    for bad in (0.0, 1.0, -0.1, float("nan")):
        with pytest.raises(InputError, match="fraction"):
            accurate_verlet_timestep(lim, 1e-3, fraction=bad)
    with pytest.raises(InputError, match="eps"):
        stability_fraction(float("nan"))


# ----------------------------------------------------------------- ref1024 reference data
@pytest.fixture(scope="module")
def ref1024(ref1024_dir):
    from granular_sound.io.loading import load_packing

    packing, state = load_packing(ref1024_dir / "packing.xyz")
    ref = json.loads((ref1024_dir / "reference.json").read_text())
    assert state.n_rattlers == ref["rattlers"]
    assert sorted(np.flatnonzero(state.rattlers)) == sorted(ref["rattler_indices"])
    return packing, state, ref


@pytest.mark.parametrize("eps", [0.0, 0.2])
def test_ref1024_vafs(ref1024, eps):
    packing, state, ref = ref1024
    curves = [c for c in ref["vaf"] if c["eps"] == eps]
    modes = [(c["k_index"], c["pol"], c["dir"]) for c in curves]
    times = np.array(ref["times"])
    runs = {}
    for dt in (0.02, 0.01):
        ds = simulate(packing, state, eps, modes, t_max=float(times[-1]), dt=dt,
                      sample_every=int(round((times[1] - times[0]) / dt)),
                      amplitude=ref["amplitude"], fixed_positions=True, progress=False)
        np.testing.assert_allclose(ds.time.values, times, rtol=0, atol=1e-9)
        runs[dt] = np.array([vaf(ds, m) for m in range(len(modes))])
    expect = np.array([c["C"] for c in curves])
    err_coarse = np.abs(runs[0.02] - expect).max(axis=1)
    err_fine = np.abs(runs[0.01] - expect).max(axis=1)
    assert err_fine.max() < 5e-6, err_fine  # the integrator's O(dt^2) accuracy
    np.testing.assert_allclose(err_coarse / err_fine, 4.0, rtol=0.02)
    richardson = (4 * runs[0.01] - runs[0.02]) / 3
    assert np.abs(richardson - expect).max() < 1e-8


# ----------------------------------------------------------------- conservation laws
def test_energy_conservation_at_eps0(packing256):
    """1e5 steps at the default dt (chosen by accuracy, here bounded by half the stability
    limit): the shadow energy is exact, E only oscillates."""
    p, st = packing256
    modes = [(1, "L", "x"), (3, "T", "y")]
    op = build_operator(p, st, reorder=True)
    bounds = estimate_bounds(op, 0.0)
    omega_max = bounds.omega_max
    assert bounds.dt_default == default_timestep(omega_max**2, 0.0)
    assert 0.099 * 2 / omega_max < bounds.dt_default <= 0.1 * 2 / omega_max
    k, pol = mode_block(p.box, as_modes(modes))
    omega_c = carried_frequency(op, initial_velocities(p.positions[op.active], k, pol, 1.0))
    dt = accurate_verlet_timestep(bounds.dt_limit, omega_c)
    # 120 steps per carried period, at most 0.4 of the stability limit (3 digits, rounded down)
    bound = min(2 * math.pi / (120 * omega_c), 0.4 * bounds.dt_limit)
    assert 0.99 * bound < dt <= bound
    ds = simulate(p, st, 0.0, modes, t_max=1e5 * dt, sample_every=100, progress=False)
    assert ds.attrs["dt"] == pytest.approx(dt, rel=1e-12)
    assert ds.attrs["n_steps"] == 100_000
    e = (ds.kinetic_energy + ds.potential_energy).values
    shadow = ds.shadow_energy.values
    e0 = e[:, :1]
    # the exact invariant of velocity Verlet: conserved to round-off (no drift)
    assert np.abs(shadow - shadow[:, :1]).max() / e0.min() < 1e-12
    # E - E~ = dt^2/8 |D q|^2 <= (omega_max dt)^2 / 4 E: bounded oscillation
    dev = np.abs(e - e0) / e0
    assert dev.max() < (omega_max * dt) ** 2 / 4
    # no secular drift: least-squares slope over the run, relative
    t = ds.time.values
    slope = np.polyfit(t, (e / e0).T, 1)[0] * t[-1]
    assert np.abs(slope).max() < 1e-5


def test_energy_balance_at_eps_positive(packing256):
    """E(0) - E(t) = int q_dot.B q_dot dt, to O(dt^2)."""
    p, st = packing256
    errors = []
    for dt in (0.08, 0.04):
        ds = simulate(p, st, 0.5, [(1, "L", "x"), (2, "T", "y")], t_max=60.0, dt=dt,
                      sample_every=int(round(0.8 / dt)), progress=False)
        e = (ds.kinetic_energy + ds.potential_energy).values
        w = ds.dissipated_energy.values
        assert w[:, -1].min() > 0.3 * e[:, 0].min()  # a good part of the energy is gone
        errors.append(np.abs(e[:, :1] - e - w).max() / e[:, 0].min())
    assert errors[1] < 1e-3
    assert 3.5 < errors[0] / errors[1] < 4.5, errors


# ----------------------------------------------------------------- blocks and linearity
@pytest.mark.parametrize("eps", [0.0, 0.2])
def test_block_run_equals_single_mode_runs(packing256, eps):
    """The columns of a block never mix. A single vector takes the half contact list
    (kernels._half_block: the contacts of a row summed in another order), so a block and
    single runs agree to round-off, damped or not."""
    p, st = packing256
    modes = [(1, "L", "x"), (2, "T", "x"), (1, "T", "y"), (3, "L", "y")]
    block = simulate(p, st, eps, modes, t_max=20.0, dt=0.05, sample_every=4, progress=False)
    for m, mode in enumerate(modes):
        one = simulate(p, st, eps, [mode], t_max=20.0, dt=0.05, sample_every=4,
                       progress=False)
        for name in ("u_l_real", "u_l_imag", "u_t_real", "u_t_imag", "kinetic_energy",
                     "potential_energy", "dissipated_energy"):
            x, y = block[name].values[m], one[name].values[0]
            np.testing.assert_allclose(x, y, rtol=1e-10, atol=1e-12 * max(np.abs(y).max(), 1e-300))


def test_linearity_no_leakage_between_columns(packing256):
    """Columns (a, b, a + b) of one block: the third response is the sum of the others."""
    p, st = packing256
    op = build_operator(p, st)
    r0 = p.positions[op.active]
    k, e = mode_block(p.box, as_modes([(1, "L", "x"), (2, "T", "y")]))
    va = initial_velocities(r0, k[0], e[0])
    vb = initial_velocities(r0, k[1], e[1])
    v0 = np.ascontiguousarray(np.stack([va, vb, va + vb], axis=-1))
    kk = np.repeat(k[:1], 3, axis=0)  # one wave vector for the three Fourier records
    integ = Integrator(op, r0, 0.3, 0.05, kk, fixed_positions=True)
    state, rec0 = integ.start(v0)
    recs, _, _ = integ.advance(state, 400, 10)
    for arr in (state.q, state.w, state.vp):
        scale = np.abs(arr).max()
        np.testing.assert_allclose(arr[..., 2], arr[..., 0] + arr[..., 1], atol=1e-13 * scale)
    scale = np.abs(recs[:, :4]).max()
    np.testing.assert_allclose(recs[:, :4, 2], recs[:, :4, 0] + recs[:, :4, 1],
                               atol=1e-13 * scale)
    assert np.abs(recs[:, :4, 1]).max() > 1e-3 * scale  # b really shows up in the k_a record


# ----------------------------------------------------------------- snapshots, run file
def test_snapshots_and_run_file_format(crystal, tmp_path):
    p, st = crystal
    out = tmp_path / "run.nc"
    ds = simulate(p, st, 0.1, XY_MODES[:2], t_max=10.0, dt=0.05, sample_every=10,
                  snapshot_times=[0.0, 5.0], out=out, progress=False, packing_path="c.xyz")
    disk = xr.open_dataset(out, engine="h5netcdf")
    for name in ("kx", "ky", "k", "k_index_x", "k_index_y", "pol", "direction", "u_l_real",
                 "u_l_imag", "u_t_real", "u_t_imag", "kinetic_energy", "potential_energy"):
        assert name in disk, name
    for attr in ("format", "format_version", "version", "eps", "dt", "sample_every", "t_max",
                 "amplitude", "n", "n_active", "rattlers_excluded", "n_rattlers",
                 "fixed_positions", "lx", "ly", "packing", "packing_id", "packing_seed",
                 "integrator", "backend", "steps_done", "complete"):
        assert attr in disk.attrs, attr
    assert disk.attrs["format"] == "granular-sound run" and disk.attrs["complete"] == 1
    assert disk.attrs["packing_id"] == p.identity and disk.attrs["steps_done"] == 200
    assert list(disk.pol.values) == ["L", "T"] and list(disk.direction.values) == ["x", "x"]
    assert disk.k_index_x.values.tolist() == [1, 1] and disk.k_index_y.values.tolist() == [0, 0]
    np.testing.assert_array_equal(disk.u_l_real.values, ds.u_l_real.values)
    disk.close()
    assert not (tmp_path / "run.nc.ckpt").exists()
    # snapshots: t = 0 is the initial condition; t = 5 matches the record of that time
    assert ds.snapshot_time.values.tolist() == [0.0, 5.0]
    k, e = mode_block(p.box, as_modes(XY_MODES[:2]))
    v0 = initial_velocities(p.positions, k, e)
    np.testing.assert_array_equal(ds.snapshot_velocities.values[0], np.transpose(v0, (2, 0, 1)))
    v5 = ds.snapshot_velocities.values[1]  # [mode, particle, xy]
    r5 = ds.snapshot_positions.values[1]
    i5 = int(np.argmin(abs(ds.time.values - 5.0)))
    for m in range(2):
        u = (v5[m] * np.exp(-1j * r5[m] @ k[m])[:, None]).sum(0)
        khat = k[m] / np.linalg.norm(k[m])
        assert abs(u @ khat - (ds.u_l_real[m, i5] + 1j * ds.u_l_imag[m, i5])) < 1e-15
        assert 0.5 * (v5[m] ** 2).sum() == pytest.approx(float(ds.kinetic_energy[m, i5]),
                                                         rel=1e-12)


# ----------------------------------------------------------------- checkpoint and resume
class _Crash(RuntimeError):
    pass


def test_resume_after_interruption_is_bitwise(crystal, tmp_path):
    p, st = crystal
    kw = dict(eps=0.2, modes=XY_MODES, t_max=30.0, dt=0.05, sample_every=3, progress=False)
    full = simulate(p, st, **kw)
    out = tmp_path / "run.nc"
    calls = []

    def crash(info):
        calls.append(info["step"])
        if len(calls) == 2:
            raise _Crash

    with pytest.raises(_Crash):
        simulate(p, st, out=out, checkpoint_interval=0.0, chunk_steps=101, observer=crash,
                 **kw)
    ckpt = tmp_path / "run.nc.ckpt"
    assert ckpt.exists() and out.exists()
    partial = open_run(out)
    assert partial.attrs["complete"] == 0 and partial.attrs["steps_done"] == 202
    # a plain rerun is refused; one with another eps is another run
    with pytest.raises(InputError, match="exists"):
        simulate(p, st, out=out, **kw)
    with pytest.raises(InputError, match="different run.*eps"):
        simulate(p, st, out=out, resume=True, **{**kw, "eps": 0.3})
    resumed = simulate(p, st, out=out, resume=True, chunk_steps=37, **kw)
    assert not ckpt.exists() and resumed.attrs["complete"] == 1
    for name in ("u_l_real", "u_l_imag", "u_t_real", "u_t_imag", "kinetic_energy",
                 "potential_energy", "dissipated_energy"):
        np.testing.assert_array_equal(resumed[name].values, full[name].values)
    np.testing.assert_array_equal(open_run(out).u_t_imag.values, full.u_t_imag.values)
    # resuming a complete run returns it
    again = simulate(p, st, out=out, resume=True, **kw)
    np.testing.assert_array_equal(again.u_l_real.values, full.u_l_real.values)


def test_sigint_writes_a_consistent_checkpoint(small_crystal, tmp_path):
    p, st = small_crystal
    kw = dict(eps=0.1, modes=[(1, "T", "y")], t_max=49.7, dt=0.05, sample_every=7,
              progress=False)  # 142 record intervals
    out = tmp_path / "run.nc"

    def interrupt(info):
        if info["step"] == 60:
            os.kill(os.getpid(), signal.SIGINT)  # arrives during the next chunk's bookkeeping

    with pytest.raises(KeyboardInterrupt):
        simulate(p, st, out=out, chunk_steps=60, checkpoint_interval=1e9, observer=interrupt,
                 **kw)
    partial = open_run(out)
    assert partial.attrs["complete"] == 0 and partial.attrs["steps_done"] == 120
    assert partial.sizes["time"] == 120 // 7 + 1
    resumed = simulate(p, st, out=out, resume=True, **kw)
    np.testing.assert_array_equal(resumed.u_t_imag.values, simulate(p, st, **kw).u_t_imag.values)


@pytest.mark.parametrize("step", [["--dt", "0.05", "--sample-every", "20"], []],
                         ids=["given-dt", "default-dt-fitted-to-t_max"])
def test_sigkill_and_resume(small_crystal, tmp_path, step):
    """SIGKILL at a random point after the first checkpoint, then --resume: bitwise the
    records of an uninterrupted run (also with the default dt, fitted to a t_max that is
    not a whole number of its record intervals)."""
    p, st = small_crystal
    path = tmp_path / "c.xyz"
    write_xyz(path, p)
    out = tmp_path / "run.nc"
    t_max = "10000" if step else "9999.9"
    args = ["simulate", str(path), "--eps", "0.1", "--k-index", "1", "--pol", "L",
            "--dir", "x", "--t-max", t_max, *step, "--out", str(out), "--no-progress"]
    env = dict(os.environ, NUMBA_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "granular_sound.cli", *args,
                             "--checkpoint-interval", "0", "--chunk-steps", "2000"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ckpt = tmp_path / "run.nc.ckpt"
    deadline = time.monotonic() + 120
    while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    delay = float(np.random.default_rng().uniform(0.0, 0.3))
    time.sleep(delay)  # a random point of the run, between or during checkpoints
    if proc.poll() is not None:
        pytest.fail(f"the run ended before it could be killed: {proc.stderr.read().decode()}")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert cli_main([*args, "--resume"]) == 0, f"killed {delay:.3f} s after the checkpoint"
    resumed = open_run(out)
    kw = dict(dt=0.05, sample_every=20) if step else {}
    full = simulate(p, st, 0.1, [(1, "L", "x")], t_max=float(t_max), progress=False, **kw)
    assert resumed.attrs["complete"] == 1 and resumed.attrs["dt"] == full.attrs["dt"]
    assert resumed.time.values[-1] == pytest.approx(float(t_max), rel=1e-12)
    np.testing.assert_array_equal(resumed.u_l_real.values, full.u_l_real.values)
    np.testing.assert_array_equal(resumed.kinetic_energy.values, full.kinetic_energy.values)


# ----------------------------------------------------------------- the command line
@pytest.fixture(scope="module")
def crystal_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "crystal.xyz"
    assert cli_main(["crystal", "--nx", "16", "--ny", "16", "--out", str(path)]) == 0
    return path


def test_cli_simulate_product_block(crystal_file, tmp_path):
    out = tmp_path / "run.nc"
    rc = cli_main(["simulate", str(crystal_file), "--eps", "0.2", "--k-index", "1,2",
                   "--pol", "L,T", "--dir", "x,y", "--t-max", "5", "--out", str(out),
                   "--no-progress", "--fixed-positions"])
    assert rc == 0
    ds = open_run(out)
    assert ds.sizes["mode"] == 8 and ds.attrs["fixed_positions"] == 1
    assert ds.attrs["packing"] == str(crystal_file)
    assert ds.k_index_x.values.tolist() == [1, 0, 1, 0, 2, 0, 2, 0]


def test_cli_crystal_written_by_ase(tmp_path):
    ase_io = pytest.importorskip("ase.io")
    from ase import Atoms

    p = triangular_crystal(12, 12)
    atoms = Atoms("H" * p.n, positions=np.column_stack([p.positions, np.zeros(p.n)]),
                  cell=[[p.box.lx, 0, 0], [0, p.box.ly, 0], [0, 0, 1.0]], pbc=[True, True, False])
    atoms.new_array("diameter", p.diameters)
    path = tmp_path / "ase.xyz"
    ase_io.write(path, atoms, format="extxyz")
    out = tmp_path / "run.nc"
    assert cli_main(["simulate", str(path), "--eps", "0", "--k-index", "1", "--pol", "T",
                     "--t-max", "5", "--out", str(out), "--no-progress"]) == 0
    ds = open_run(out)
    assert ds.attrs["n_active"] == p.n


def test_cli_crystal_command(tmp_path):
    out = tmp_path / "c.h5"
    assert cli_main(["crystal", "--nx", "6", "--ny", "4", "--spacing", "0.9", "--out",
                     str(out)]) == 0
    from granular_sound.io.formats import load_configuration

    assert load_configuration(out).n == 24
    assert cli_main(["crystal", "--nx", "6", "--ny", "5", "--out", str(tmp_path / "x.h5")]) == 2
    assert cli_main(["crystal", "--nx", "6", "--ny", "4", "--out", str(tmp_path / "x.txt")]) == 2
    assert not (tmp_path / "x.h5").exists()


BAD = [
    (["--eps", "-0.1"], "eps = -0.1"),
    (["--k-index", "0"], "k index 0"),
    (["--k-index", "9"], "Nyquist"),
    (["--k-index", "one"], "must be an integer"),
    (["--pol", "X"], "polarisation 'X'"),
    (["--dir", "z"], "direction 'z'"),
    (["--t-max", "0"], "t_max = 0"),
    (["--t-max", "-3"], "t_max = -3"),
    (["--dt", "0.7"], "stability limit"),
    (["--dt", "-1"], "dt = -1"),
    (["--sample-every", "0"], "sample_every = 0"),
    (["--amplitude", "0"], "amplitude = 0"),
    (["--snapshot-times", "99"], "snapshot time 99"),
    (["--backend", "nope"], "available backends"),
    (["--t-max", "0.01"], "shorter than one record"),
]


@pytest.mark.parametrize("change, message", BAD)
def test_cli_bad_input(crystal_file, tmp_path, capsys, change, message):
    opts = {"--eps": "0.1", "--k-index": "1", "--pol": "L", "--dir": "x", "--t-max": "5"}
    extra = []
    for key, value in zip(change[::2], change[1::2], strict=True):
        if key in opts:
            opts[key] = value
        else:
            extra += [key, value]
    out = tmp_path / "run.nc"
    argv = ["simulate", str(crystal_file), *sum(map(list, opts.items()), []), *extra,
            "--out", str(out), "--no-progress"]
    capsys.readouterr()
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: ") and message in err[-1], err
    assert not out.exists() and not list(tmp_path.iterdir())


def test_cli_refuses_existing_output_and_foreign_checkpoint(crystal_file, tmp_path, capsys):
    out = tmp_path / "run.nc"
    base = ["simulate", str(crystal_file), "--k-index", "1", "--pol", "L", "--t-max", "5",
            "--out", str(out), "--no-progress"]
    assert cli_main([*base, "--eps", "0.1"]) == 0
    stamp = out.stat().st_mtime_ns
    capsys.readouterr()
    assert cli_main([*base, "--eps", "0.1"]) == 2
    assert "exists" in capsys.readouterr().err
    assert cli_main([*base, "--eps", "0.3", "--resume"]) == 2
    assert "different run" in capsys.readouterr().err
    assert out.stat().st_mtime_ns == stamp
    # a checkpoint left by another run
    p, st = triangular_crystal(16, 16), None
    other = tmp_path / "other.nc"

    def crash(info):
        raise _Crash

    with pytest.raises(_Crash):
        simulate(p, st, 0.1, [(2, "L", "x")], t_max=5.0, dt=0.05, sample_every=10, out=other,
                 checkpoint_interval=0.0, chunk_steps=10, observer=crash, progress=False)
    capsys.readouterr()
    other_args = ["simulate", str(crystal_file), "--k-index", "1", "--pol", "L", "--t-max",
                  "5", "--dt", "0.05", "--sample-every", "10", "--out", str(other),
                  "--no-progress", "--eps", "0.1"]
    assert cli_main([*other_args, "--resume"]) == 2
    err = capsys.readouterr().err
    assert "checkpoint" in err and "different run" in err and "modes" in err
    assert cli_main(other_args) == 2  # the partial output exists
    assert cli_main([*other_args, "--overwrite"]) == 0
    assert open_run(other).attrs["complete"] == 1


def test_a_shuffled_packing_gives_the_same_run(packing256):
    # the dynamics puts the disks in Morton order whatever the file's order: the records
    # (default step included) agree to round-off, snapshots come back in the file's order
    p, st = packing256
    perm = np.random.default_rng(3).permutation(p.n)
    shuffled = Packing(p.positions[perm], p.diameters[perm], p.box, p.metadata)
    modes = [(1, "L", "x"), (2, "T", "y")]
    kw = dict(t_max=20.0, progress=False, snapshot_times=[10.0])
    a = simulate(p, st, 0.2, modes, **kw)
    b = simulate(shuffled, analyse(shuffled), 0.2, modes, **kw)
    assert a.attrs["dt"] == b.attrs["dt"] and a.sizes == b.sizes
    for name in ("u_l_real", "u_l_imag", "u_t_real", "u_t_imag", "kinetic_energy"):
        scale = np.abs(a[name].values).max()
        np.testing.assert_allclose(b[name].values, a[name].values, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(b.snapshot_velocities.values, a.snapshot_velocities.values[
        :, :, perm], rtol=0, atol=1e-15)
