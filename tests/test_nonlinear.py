"""Nonlinear standing waves (``dynamics.nonlinear``): the full contact law on the actual
positions, contacts that open and close.

- The linear limit: as |A| -> 0 the VAF approaches that of Eq. (1) (``simulate`` with
  r_i(t) in the Fourier transform), the difference linear in |A| (the quadratic terms of
  the law put O(A^2) into u(k, t), a relative O(A)); within 1e-5 at |A| = 1e-6 (N = 1024).
- Energy at eps = 0 over 1e5 steps with contacts changing: bounded, no drift, second order
  in dt; at eps > 0 E(0) - E(t) - W(t) falls 4x per halving of dt.
- The crystal under a wave that opens its contacts against a plain numpy pair loop of the
  same law and scheme; the compiled forces against the same loop.
- Neighbour lists: the skin changes nothing but round-off; a disk that outruns the skin
  stops the run. Bitwise resume; the run file reads in the analysis; the CLI.
- Bad input refused before any work.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from granular_sound.analysis.dataset import analyze_runs
from granular_sound.cli.main import main as cli_main
from granular_sound.dynamics.nonlinear import nonlinear_forces, simulate_nonlinear
from granular_sound.dynamics.simulation import open_run, simulate
from granular_sound.dynamics.waves import as_modes, initial_velocities, mode_block
from granular_sound.errors import InputError, IntegrationDiverged, NotInEquilibrium
from granular_sound.io.formats import save_packing
from granular_sound.jamming.crystal import triangular_crystal
from granular_sound.jamming.packing import Packing, analyse


def _vaf(ds, mode: int = 0) -> np.ndarray:
    pol = str(ds["pol"].values[mode]).lower()
    u = ds[f"u_{pol}_real"].values[mode] + 1j * ds[f"u_{pol}_imag"].values[mode]
    return (u * np.conj(u[0])).real / abs(u[0]) ** 2


def _energy_error(ds) -> np.ndarray:
    """(E(0) - E(t) - W(t)) / E(0) of mode 0."""
    e = ds.kinetic_energy.values[0] + ds.potential_energy.values[0]
    return (e[0] - e - ds.dissipated_energy.values[0]) / e[0]


@pytest.fixture(scope="module")
def crystal():
    p = triangular_crystal(8, 8, 0.95, 1.0)
    return p, analyse(p)


# ----------------------------------------------------------------- the independent check
def _pair_forces(x, vp, diam, box, eps):
    """Plain numpy, all pairs: F_i = sum_j [xi n - eps (v_ij.n) n] H(xi), the contact energy
    sum xi^2/2, the power eps sum (v_ij.n)^2, and the pairs in contact (i < j)."""
    dx = x[:, None, :] - x[None, :, :]
    dx[..., 0] -= box.lx * np.floor(dx[..., 0] / box.lx + 0.5)
    dx[..., 1] -= box.ly * np.floor(dx[..., 1] / box.ly + 0.5)
    r = np.sqrt((dx**2).sum(-1))
    np.fill_diagonal(r, np.inf)
    s = 0.5 * (diam[:, None] + diam[None, :])
    touch = r < s
    n = dx / r[..., None]
    xi = np.where(touch, s - r, 0.0)
    dvn = ((vp[:, None, :] - vp[None, :, :]) * n).sum(-1)
    force = ((xi - eps * np.where(touch, dvn, 0.0))[..., None] * n).sum(1)
    iu = np.triu_indices(len(x), 1)
    pairs = {(int(i), int(j)) for i, j in zip(*iu, strict=True) if touch[i, j]}
    return (force, 0.5 * np.sum(xi[iu] ** 2), eps * np.sum(np.where(touch, dvn, 0.0)[iu] ** 2),
            pairs)


def _reference_run(packing, eps, mode, amplitude, dt, n_steps, sample_every):
    """The module's scheme (velocity Verlet, damping at the predicted velocity) over
    ``_pair_forces``: records (u_l, u_t, KE, PE, W, opened, closed) per sampled step."""
    k, e = mode_block(packing.box, as_modes([mode]))
    x = packing.positions.copy()
    d = packing.diameters
    v0 = initial_velocities(x, k[0], e[0], amplitude)
    khat = k[0] / np.linalg.norm(k[0])
    that = np.array([-khat[1], khat[0]])

    def record(x, v, f_pe, pairs, work):
        u = (v * np.exp(-1j * (x @ k[0]))[:, None]).sum(0)
        return [u @ khat, u @ that, 0.5 * (v**2).sum(), f_pe - e0, work,
                len(pairs0 - pairs), len(pairs - pairs0)]

    a, e0, p_prev, pairs0 = _pair_forces(x, v0, d, packing.box, eps)
    recs = [record(x, v0, e0, pairs0, 0.0)]
    w = v0 + 0.5 * dt * a
    vp = v0 + dt * a
    x = x + dt * w
    work = 0.0
    for p in range(1, n_steps + 1):
        a, pe, pw, pairs = _pair_forces(x, vp, d, packing.box, eps)
        work += 0.5 * dt * (p_prev + pw)
        p_prev = pw
        if p % sample_every == 0:
            recs.append(record(x, w + 0.5 * dt * a, pe, pairs, work))
        w = w + dt * a
        x = x + dt * w
        vp = w + 0.5 * dt * a
    return np.array(recs)


def test_forces_equal_the_pair_loop(packing256):
    p, _ = packing256
    rng = np.random.default_rng(3)
    x = p.box.wrap(p.positions + 0.02 * rng.standard_normal(p.positions.shape))
    v = rng.standard_normal(x.shape)
    for eps in (0.0, 0.7):
        ref = _pair_forces(x, v, p.diameters, p.box, eps)[0]
        got = nonlinear_forces(x, v, p.diameters, p.box, eps)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13 * np.abs(ref).max())


def test_crystal_large_wave_against_pair_loop(crystal):
    """A wave that opens and closes contacts of the crystal: every record equals the numpy
    pair loop's (1e-9 relative), and the contact counts exactly."""
    p, st = crystal
    dt, n_steps, every = 0.05, 400, 10
    ds = simulate_nonlinear(p, st, 0.2, [(1, "L", "x")], n_steps * dt, dt=dt,
                            sample_every=every, amplitude=0.15, residual="keep",
                            progress=False)
    ref = _reference_run(p, 0.2, (1, "L", "x"), 0.15, dt, n_steps, every)
    assert ds.sizes["time"] == len(ref)
    u_l = ds.u_l_real.values[0] + 1j * ds.u_l_imag.values[0]
    u_t = ds.u_t_real.values[0] + 1j * ds.u_t_imag.values[0]
    scale = abs(ref[0, 0])
    np.testing.assert_allclose(u_l, ref[:, 0], rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(u_t, ref[:, 1], rtol=0, atol=1e-9 * scale)
    e0 = ref[0, 2].real
    for name, col in (("kinetic_energy", 2), ("potential_energy", 3),
                      ("dissipated_energy", 4)):
        np.testing.assert_allclose(ds[name].values[0], ref[:, col].real, rtol=0,
                                   atol=1e-9 * e0)
    np.testing.assert_array_equal(ds.contacts_opened.values[0], ref[:, 5].real)
    np.testing.assert_array_equal(ds.contacts_closed.values[0], ref[:, 6].real)
    assert ds.contacts_opened.values.max() >= 20  # the wave opens bonds of the crystal
    assert ds.attrs["n_contacts_initial"] == 3 * p.n


# ----------------------------------------------------------------- the linear limit
def test_small_amplitude_approaches_the_linear_run(packing1024):
    """|VAF_nonlinear - VAF_linear| = c |A|: exponent 1 (to 0.1) over 1e-8 .. 1e-6 and
    below 1e-5 at 1e-6 (N = 1024, k index 1, T, eps = 0.2, to t = 100)."""
    p, st = packing1024
    kw = dict(eps=0.2, modes=[(1, "T", "x")], t_max=100.0, progress=False)
    amps = (1e-8, 1e-7, 1e-6)
    diffs = []
    for amp in amps:
        lin = simulate(p, st, amplitude=amp, fixed_positions=False, **kw)
        nl = simulate_nonlinear(p, st, amplitude=amp, **kw)
        assert nl.attrs["dt"] == lin.attrs["dt"] and nl.sizes["time"] == lin.sizes["time"]
        diffs.append(np.abs(_vaf(nl) - _vaf(lin)).max())
    slope = np.polyfit(np.log(amps), np.log(diffs), 1)[0]
    assert 0.9 < slope < 1.1, (slope, diffs)
    assert diffs[-1] < 1e-5
    # the relaxation's residual forces (< 1e-9), left in, do not scale with |A|
    kept = simulate_nonlinear(p, st, amplitude=1e-8, residual="keep", **kw)
    lin = simulate(p, st, amplitude=1e-8, fixed_positions=False, **kw)
    assert np.abs(_vaf(kept) - _vaf(lin)).max() > 100 * diffs[0]


# ----------------------------------------------------------------- energy
def test_energy_conserved_at_eps0_with_contacts_changing(packing256):
    """1e5 steps at |A| = 0.02 (~100 contacts open, ~60 new at a time): |E(t)/E(0) - 1|
    stays below 1e-2 without drift, and over t <= 2500 it is 2.5x smaller at dt/2."""
    p, st = packing256
    kw = dict(eps=0.0, modes=[(1, "L", "x")], amplitude=0.02, progress=False)
    ds = simulate_nonlinear(p, st, t_max=1e4, dt=0.1, sample_every=100, **kw)
    err = _energy_error(ds)
    assert ds.attrs["n_steps"] == 100000
    assert ds.contacts_opened.values[0, -10:].min() > 50
    assert ds.contacts_closed.values[0, -10:].min() > 10
    assert ds.dissipated_energy.values.max() == 0.0
    assert np.abs(err).max() < 1e-2
    quarters = err.reshape(-1)[1:].reshape(4, -1).mean(axis=1)
    assert np.abs(quarters).max() < 3e-3, quarters
    half = simulate_nonlinear(p, st, t_max=2500.0, dt=0.05, sample_every=200, **kw)
    n = half.sizes["time"]
    assert np.abs(err[:n]).max() > 2.5 * np.abs(_energy_error(half)).max()


def test_dissipation_balance(packing256):
    """eps = 0.3, |A| = 0.05 (contacts open and close, the packing rearranges): E(0) - E(t)
    = W(t) + O(dt^2), the error 4x smaller per halving of dt."""
    p, st = packing256
    kw = dict(eps=0.3, modes=[(1, "L", "x")], amplitude=0.05, t_max=500.0, progress=False)
    coarse = simulate_nonlinear(p, st, dt=0.1, sample_every=10, **kw)
    fine = simulate_nonlinear(p, st, dt=0.05, sample_every=20, **kw)
    e_c, e_f = np.abs(_energy_error(coarse)).max(), np.abs(_energy_error(fine)).max()
    assert coarse.contacts_opened.values.max() > 20 and coarse.contacts_closed.values.max() > 5
    assert np.all(np.diff(coarse.dissipated_energy.values[0]) >= 0)
    assert e_c < 1e-2
    assert 3.5 < e_c / e_f < 4.5, (e_c, e_f)


# ----------------------------------------------------------------- neighbour lists
def test_skin_changes_only_round_off(packing256):
    p, st = packing256
    kw = dict(eps=0.2, modes=[(1, "L", "x")], t_max=20.0, dt=0.1, sample_every=5,
              amplitude=0.05, progress=False)
    tight = simulate_nonlinear(p, st, skin=0.02, **kw)
    loose = simulate_nonlinear(p, st, skin=0.4, **kw)
    assert tight.neighbor_builds.values[0] > 10 * loose.neighbor_builds.values[0]
    for name in ("u_l_real", "u_l_imag", "kinetic_energy", "potential_energy"):
        a, b = tight[name].values, loose[name].values
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-10 * np.abs(b).max())
    np.testing.assert_array_equal(tight.contacts_opened.values, loose.contacts_opened.values)


def test_a_disk_outrunning_the_skin_stops_the_run(crystal, tmp_path):
    p, st = crystal
    out = tmp_path / "run.nc"
    with pytest.raises(IntegrationDiverged, match="more than the skin"):
        simulate_nonlinear(p, st, 0.0, [(1, "L", "x")], 10.0, dt=0.05, sample_every=4,
                           amplitude=20.0, out=out, progress=False)
    assert not out.exists()


# ----------------------------------------------------------------- files, resume, CLI
class _Crash(Exception):
    pass


def test_resume_is_bitwise(packing256, tmp_path):
    p, st = packing256
    kw = dict(eps=0.2, modes=[(1, "L", "x"), (1, "T", "y")], t_max=60.0, dt=0.1,
              sample_every=3, amplitude=0.03, skin=0.02, progress=False)
    full = simulate_nonlinear(p, st, **kw)
    assert full.neighbor_builds.values.min() > 2
    out = tmp_path / "run.nc"
    calls = []

    def crash(info):
        calls.append(info["step"])
        if len(calls) == 2:
            raise _Crash

    with pytest.raises(_Crash):
        simulate_nonlinear(p, st, out=out, checkpoint_interval=0.0, chunk_steps=101,
                           observer=crash, **kw)
    assert (tmp_path / "run.nc.ckpt").exists() and open_run(out).attrs["complete"] == 0
    with pytest.raises(InputError, match="different run.*amplitude"):
        simulate_nonlinear(p, st, out=out, resume=True, **{**kw, "amplitude": 0.02})
    resumed = simulate_nonlinear(p, st, out=out, resume=True, chunk_steps=37, **kw)
    assert resumed.attrs["complete"] == 1 and not (tmp_path / "run.nc.ckpt").exists()
    for name in ("u_l_real", "u_t_imag", "kinetic_energy", "potential_energy",
                 "dissipated_energy", "contacts_opened", "contacts_closed", "neighbor_builds"):
        np.testing.assert_array_equal(resumed[name].values, full[name].values)


def test_run_file_reads_in_the_analysis(packing256, tmp_path):
    p, st = packing256
    out = tmp_path / "run.nc"
    simulate_nonlinear(p, st, 0.2, [(1, "L", "x"), (1, "L", "y")], 80.0, amplitude=1e-3,
                       out=out, progress=False)
    ds = open_run(out)
    assert ds.attrs["dynamics"] == "nonlinear" and ds.attrs["scheme"] == "verlet"
    assert ds.attrs["residual_force"] == "subtracted"
    assert ds.contacts.dims == ("mode", "time") and ds.contacts.values[0, 0] == 624
    assert ds.contacts_opened.values[:, 0].tolist() == [0, 0]
    an, summary = analyze_runs([out])
    assert bool(an.fit_ok.values.any())


def test_analysis_refuses_to_average_linear_with_nonlinear_runs(packing256, tmp_path):
    from granular_sound.dynamics.simulation import simulate

    p, st = packing256
    nl, lin = tmp_path / "nl.nc", tmp_path / "lin.nc"
    simulate_nonlinear(p, st, 0.2, [(1, "L", "x")], 40.0, dt=0.08, sample_every=5,
                       amplitude=1e-3, out=nl, progress=False)
    simulate(p, st, 0.2, [(1, "L", "y")], 40.0, dt=0.08, sample_every=5, out=lin,
             progress=False)
    with pytest.raises(InputError, match="differ in their dynamics"):
        analyze_runs([nl, lin])
    assert bool(analyze_runs([lin])[0].fit_ok.values.all())


def test_cli_nonlinear(packing256, tmp_path):
    p, _ = packing256
    pk = tmp_path / "p.h5"
    save_packing(pk, p)
    out = tmp_path / "run.nc"
    base = ["simulate", str(pk), "--out", str(out), "--eps", "0.1", "--k-index", "1",
            "--pol", "T", "--t-max", "30", "--no-progress"]
    assert cli_main([*base, "--nonlinear", "--amplitude", "1e-3", "--skin", "0.2"]) == 0
    ds = open_run(out)
    assert ds.attrs["dynamics"] == "nonlinear" and ds.attrs["skin"] == 0.2
    out.unlink()
    assert cli_main([*base, "--nonlinear", "--fixed-positions"]) == 2
    assert cli_main([*base, "--nonlinear", "--amplitude", "0"]) == 2
    assert cli_main([*base, "--skin", "0.2"]) == 2
    assert not out.exists()


# ----------------------------------------------------------------- bad input
@pytest.mark.parametrize("amp", [0.0, -1e-3, math.nan, math.inf, True, "1e-3"])
def test_bad_amplitude_refused(crystal, tmp_path, amp):
    p, st = crystal
    out = tmp_path / "run.nc"
    with pytest.raises(InputError, match="amplitude"):
        simulate_nonlinear(p, st, 0.1, [(1, "L", "x")], 10.0, amplitude=amp, out=out,
                           progress=False)
    assert not out.exists()


def test_bad_input_refused_before_any_work(crystal, packing256, tmp_path):
    p, st = crystal
    out = tmp_path / "run.nc"
    kw = dict(eps=0.1, modes=[(1, "L", "x")], t_max=10.0, out=out, progress=False)
    with pytest.raises(InputError, match="too large for the stiffest contacts"):
        simulate_nonlinear(p, st, dt=1.0, **kw)
    with pytest.raises(InputError, match="modes"):
        simulate_nonlinear(p, st, **{**kw, "modes": []})
    with pytest.raises(InputError, match="skin"):
        simulate_nonlinear(p, st, skin=0.0, **kw)
    with pytest.raises(InputError, match="residual"):
        simulate_nonlinear(p, st, residual="ignore", **kw)
    q, _ = packing256
    shaken = Packing(q.box.wrap(q.positions + 1e-4 * np.sin(np.arange(2 * q.n)).reshape(-1, 2)),
                     q.diameters, q.box, dict(q.metadata))
    with pytest.raises(NotInEquilibrium, match="not in mechanical equilibrium"):
        simulate_nonlinear(shaken, None, **kw)
    assert not out.exists() and not (tmp_path / "run.nc.ckpt").exists()


def test_rattlers_kept_take_part(packing256):
    p, st = packing256
    assert st.n_rattlers >= 1
    kw = dict(eps=0.2, modes=[(1, "L", "x")], t_max=10.0, amplitude=1e-3, progress=False)
    kept = simulate_nonlinear(p, st, exclude_rattlers=False, **kw)
    assert kept.attrs["n_active"] == p.n and kept.attrs["rattlers_excluded"] == 0
    excl = simulate_nonlinear(p, st, **kw)
    assert excl.attrs["n_active"] == p.n - st.n_rattlers


# ----------------------------------------------------------------- amplitude scan
def test_departure_amplitude_interpolates_in_log_log():
    from granular_sound.analysis.amplitude_scan import departure_amplitude

    amps = [1e-6, 1e-5, 1e-4, 1e-3]
    dep = [1e-6 * 2, 1e-5 * 2, 1e-4 * 2 * 1000, 1.0]  # 2 |A|, then a jump
    a, how = departure_amplitude(amps, dep, 0.01)
    assert how == "interpolated"
    f = (math.log(0.01) - math.log(2e-5)) / (math.log(0.2) - math.log(2e-5))
    assert a == pytest.approx(math.exp(math.log(1e-5) + f * math.log(10.0)), rel=1e-12)
    assert departure_amplitude(amps, dep, 2.0) == (None, "not reached")
    assert departure_amplitude(amps, [0.5, 1, 1, 1], 0.1) == (1e-6, "at or below")
    assert departure_amplitude(amps, [math.nan, 1e-3, 0.05, 1], 0.01)[1] == "interpolated"


def test_amplitude_scan_cli(packing256, tmp_path, capsys):
    p, _ = packing256
    pk = tmp_path / "p.h5"
    save_packing(pk, p)
    out_dir = tmp_path / "scan"
    args = ["amplitude-scan", str(pk), "--k-index", "1", "--pol", "L", "--eps", "0.2",
            "--dir", "x", "--t-max", "60", "--out-dir", str(out_dir), "--no-progress"]
    assert cli_main([*args, "--amplitudes", "1e-6,3e-3"]) == 0
    text = capsys.readouterr().out
    assert "departs by 1 %" in text and "departs by 10 %" in text
    rows = (out_dir / "amplitude_scan.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith("amplitude,omega_linear")
    small = dict(zip(rows[0].split(","), map(float, rows[1].split(",")), strict=True))
    assert small["omega_departure"] < 1e-4 and small["changed_fraction"] == 0.0
    assert (out_dir / "amplitude_scan.png").stat().st_size > 0
    assert len(list(out_dir.glob("*.nc"))) == 4
    for bad in ("", "0", "1e-3,nan", "1e-3,1e-3"):
        assert cli_main([*args, "--amplitudes", bad, "--overwrite"]) == 2
