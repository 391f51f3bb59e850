"""Linear dynamics with rotations (dynamics/rotations.py; docs/PHYSICS.md, "Frictional disks
with rotations").

Exact answers: on the triangular crystal a standing wave is a Bloch wave, so every record is
the 3x3 Bloch system at that k (``_bloch`` of tests/test_frictional.py) advanced by the same
scheme; at eps = 0 it is a sum of cosines at the Verlet-shifted Bloch eigenfrequencies of
the three branches L, T, R. Conservation laws on a disordered packing; the frictionless
limit against ``simulation.simulate``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_frictional import _bloch

from granular_sound.analysis.dataset import analyze_runs
from granular_sound.dynamics.rotations import (
    RotationalMode,
    as_rotational_modes,
    rotational_bounds,
    simulate_frictional,
)
from granular_sound.dynamics.simulation import simulate
from granular_sound.errors import InputError, OutputExists
from granular_sound.jamming.crystal import triangular_crystal
from granular_sound.jamming.packing import analyse
from granular_sound.operators.frictional import (
    build_frictional_matrices,
    build_rotational_operator,
    mass_weighted,
)

SPACING = 0.95
KT, ETAT = 0.7, 0.5
INERTIA = 0.5**2 / 2  # crystal disks of diameter 1
AMP = 1e-3
LTR = [(1, p, d) for d in ("x", "y") for p in ("L", "T", "R")]


@pytest.fixture(scope="module")
def crystal():
    p = triangular_crystal(8, 8, spacing=SPACING)
    return p, analyse(p)


def _start(pol: str, k: np.ndarray) -> np.ndarray:
    khat = k / np.linalg.norm(k)
    return {"L": np.array([khat[0], khat[1], 0.0]), "T": np.array([-khat[1], khat[0], 0.0]),
            "R": np.array([0.0, 0.0, 1.0])}[pol]


def _records(ds, m: int) -> np.ndarray:
    """(u_L, u_T, u_R) [3, time] of mode m of a run."""
    return np.stack([ds[f"u_{c}_real"].values[m] + 1j * ds[f"u_{c}_imag"].values[m]
                     for c in "ltr"])


def _project(ds, m: int, vel: np.ndarray) -> np.ndarray:
    """(u_L, u_T, u_R) of the Fourier velocity vectors vel [3, time] (x, y, theta)."""
    k = np.array([float(ds.kx[m]), float(ds.ky[m])])
    e_l, e_t = _start("L", k)[:2], _start("T", k)[:2]
    return np.stack([e_l @ vel[:2], e_t @ vel[:2], vel[2]])


def test_crystal_three_branches_are_the_bloch_eigenfrequencies(crystal):
    p, st = crystal
    dt, every = 0.02, 5
    ds = simulate_frictional(p, st, 0.0, LTR, 30.0, KT, 0.0, dt=dt, sample_every=every,
                             fixed_positions=True)
    t = ds.time.values
    s = np.diag([1.0, 1.0, 1.0 / np.sqrt(INERTIA)])  # M^-1/2
    for m in range(len(LTR)):
        k = np.array([float(ds.kx[m]), float(ds.ky[m])])
        lam, vec = np.linalg.eigh(s @ _bloch(k, SPACING, 1.0, KT, 0.0, 0.0)[0] @ s)
        assert lam.min() > 0.01
        # velocity Verlet carries omega at omega', sin(omega' dt/2) = omega dt/2, and the
        # velocity of x(0) = 0, x'(0) = v0 exactly as v0 cos(omega' t)
        shifted = 2.0 / dt * np.arcsin(np.sqrt(lam) * dt / 2)
        amp = vec.conj().T @ np.linalg.solve(s, _start(LTR[m][1], k))
        vel = s @ vec @ (np.cos(np.outer(shifted, t)) * amp[:, None])
        expect = _project(ds, m, p.n * AMP / 2j * vel)
        got = _records(ds, m)
        scale = np.abs(expect).max()
        assert np.abs(got - expect).max() < 1e-11 * scale, (LTR[m], np.abs(got - expect).max())
    # the rotational start excites the optical branch most: the largest eigenvalue, near
    # 12 k_t l^2 / I at small k
    k = np.array([float(ds.kx[2]), float(ds.ky[2])])
    lam, vec = np.linalg.eigh(s @ _bloch(k, SPACING, 1.0, KT, 0.0, 0.0)[0] @ s)
    assert abs(vec[2, -1]) ** 2 > 0.9
    assert lam[-1] == pytest.approx(12 * KT * (SPACING / 2) ** 2 / INERTIA, rel=0.1)


def _bloch_scheme(k, pol, eps, dt, every, n_rec):
    """The records [3, n_rec] (x, y, theta Fourier velocities / (N A / 2i)) of the scheme
    applied to the 3x3 Bloch system: predicted-velocity Verlet with M = diag(1, 1, I)."""
    dk, bk = _bloch(k, SPACING, 1.0, KT, eps, ETAT * eps)
    minv = np.array([1.0, 1.0, 1.0 / INERTIA])
    v = _start(pol, k).astype(complex)
    q = np.zeros(3, dtype=complex)
    a = -minv * (bk @ v)
    out = [v.copy()]
    for step in range(1, (n_rec - 1) * every + 1):
        q = q + dt * v + 0.5 * dt * dt * a
        vp = v + dt * a
        a_new = -minv * (dk @ q + bk @ vp)
        v = v + 0.5 * dt * (a + a_new)
        a = a_new
        if step % every == 0:
            out.append(v.copy())
    return np.array(out).T


def test_crystal_damped_records_are_the_bloch_scheme(crystal):
    p, st = crystal
    dt, every, eps = 0.02, 5, 0.3
    ds = simulate_frictional(p, st, eps, LTR, 20.0, KT, ETAT, dt=dt, sample_every=every,
                             fixed_positions=True)
    for m in range(len(LTR)):
        k = np.array([float(ds.kx[m]), float(ds.ky[m])])
        expect = _project(ds, m, p.n * AMP / 2j * _bloch_scheme(k, LTR[m][1], eps, dt, every,
                                                                  ds.sizes["time"]))
        got = _records(ds, m)
        assert np.abs(got - expect).max() < 1e-12 * np.abs(expect).max(), LTR[m]
        assert abs(got[:, -1]).max() < 0.5 * abs(got[:, 0]).max()  # damped, also R


def test_crystal_through_the_analysis(crystal, tmp_path):
    # along x the L mode decouples from T and R: an exact damped oscillator, fitted exactly;
    # the R start is dominated by the optical branch
    p, st = crystal
    eps, dt = 0.2, 0.01
    path = tmp_path / "rot.nc"
    modes = [(1, "L", "x"), (1, "R", "x")]
    simulate_frictional(p, st, eps, modes, 40.0, KT, ETAT, dt=dt, sample_every=5,
                        fixed_positions=True, out=path)
    ds, _ = analyze_runs([path], model="dho")
    assert sorted(ds.pol.values) == ["L", "R"]
    k = 2 * np.pi / p.box.lx
    dk, bk = _bloch(np.array([k, 0.0]), SPACING, 1.0, KT, eps, ETAT * eps)
    assert abs(dk[0, 1]) + abs(dk[0, 2]) + abs(bk[0, 1]) + abs(bk[0, 2]) < 1e-15
    gamma = bk[0, 0].real / 2
    omega = np.sqrt(dk[0, 0].real - gamma**2)
    fit = ds.sel(eps=eps, pol="L").isel(k=0)
    assert float(fit.fit_omega) == pytest.approx(omega, rel=1e-7)
    assert float(fit.fit_gamma) == pytest.approx(gamma, rel=1e-6)
    assert float(ds.sel(eps=eps, pol="R").isel(k=0).vaf.isel(time=0)) == pytest.approx(1.0)
    s = np.diag([1.0, 1.0, 1.0 / np.sqrt(INERTIA)])
    optical = np.sqrt(np.linalg.eigvalsh(s @ dk @ s)[-1])
    assert float(ds.sel(eps=eps, pol="R").isel(k=0).fit_omega) == pytest.approx(optical,
                                                                                 rel=0.05)


# ------------------------------------------------------------------ disordered packing
def test_energy_is_conserved_at_eps_zero(packing256):
    p, st = packing256
    dt = 0.05
    ds = simulate_frictional(p, st, 0.0, [(1, "L", "x"), (2, "T", "y"), (1, "R", "x")], 50.0,
                             KT, ETAT, dt=dt, sample_every=4)
    e = (ds.kinetic_energy + ds.potential_energy).values
    shadow = ds.shadow_energy.values
    assert np.abs(shadow / shadow[:, :1] - 1).max() < 1e-12
    omega_max = ds.attrs["omega_max"]
    drift = np.abs(e / e[:, :1] - 1).max()
    assert 1e-8 < drift < (omega_max * dt) ** 2 / 4
    assert np.all(ds.dissipated_energy.values == 0.0)
    assert ds.attrs["kt"] == KT and ds.attrs["rotations"] == 1


def test_dissipation_balances_the_energy_loss(packing256):
    p, st = packing256
    errors = []
    for dt in (0.02, 0.01):
        ds = simulate_frictional(p, st, 0.3, [(1, "L", "x"), (1, "R", "y")], 10.0, KT, ETAT,
                                 dt=dt, sample_every=int(round(0.2 / dt)))
        e = (ds.kinetic_energy + ds.potential_energy).values
        w = ds.dissipated_energy.values
        assert w[:, -1].min() > 0.3 * e[:, 0].min()  # a real loss
        errors.append(np.abs(e[:, :1] - e - w).max() / e[:, 0].max())
    assert errors[1] < 1e-3
    assert 3.5 < errors[0] / errors[1] < 4.5, errors  # second order


def test_frictionless_limit_is_simulate(packing256):
    p, st = packing256
    modes = [(1, "L", "x"), (2, "T", "y"), (1, "T", "x")]
    kw = dict(dt=0.05, sample_every=4)
    plain = simulate(p, st, 0.2, modes, 20.0, progress=False, **kw)
    rot = simulate_frictional(p, st, 0.2, modes, 20.0, 0.0, 0.0, **kw)
    for var in ("u_l_real", "u_l_imag", "u_t_real", "u_t_imag", "kinetic_energy",
                "potential_energy", "dissipated_energy", "shadow_energy"):
        a, b = plain[var].values, rot[var].values
        assert np.abs(a - b).max() < 1e-13 * np.abs(a).max(), var
    assert np.all(rot.u_r_real.values == 0.0) and np.all(rot.u_r_imag.values == 0.0)
    for key in ("dt", "sample_every", "n_steps", "n_active", "eps", "scheme"):
        assert rot.attrs[key] == plain.attrs[key], key
    assert rot.attrs["omega_max"] == pytest.approx(plain.attrs["omega_max"], rel=1e-8)


def test_bounds_are_the_mass_weighted_spectrum(packing256):
    p, st = packing256
    m3 = build_frictional_matrices(p, st, kt=KT, etat=ETAT, eta=1.0, reorder=True)
    dw, bw = (np.linalg.eigvalsh(x.toarray())[-1] for x in m3.mass_weighted())
    rop = build_rotational_operator(p, st, reorder=True)
    b = rotational_bounds(rop, 0.4, KT, ETAT, positions=p.positions[rop.op.active])
    assert b.lambda_max == pytest.approx(dw, rel=1e-3) and b.lambda_max <= dw * (1 + 1e-12)
    assert b.beta_max == pytest.approx(0.4 * bw, rel=1e-3)
    assert mass_weighted(m3.D, m3.masses).shape == (3 * rop.n, 3 * rop.n)


def test_default_step_and_the_stability_limit(packing256):
    p, st = packing256
    ds = simulate_frictional(p, st, 0.1, [(1, "R", "x")], 5.0, KT, ETAT)
    lim = ds.attrs["dt_limit"]
    assert ds.attrs["dt"] <= 0.4 * lim and ds.attrs["dt_rule"].startswith("accuracy")
    assert ds.time.values[-1] == pytest.approx(5.0, rel=1e-12)
    with pytest.raises(InputError, match="above the stability limit"):
        simulate_frictional(p, st, 0.1, [(1, "R", "x")], 5.0, KT, ETAT, dt=1.01 * lim)


# ---------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("kw", [dict(kt=-0.1), dict(kt=float("nan")), dict(etat=-1.0),
                                dict(etat=float("inf"))])
def test_bad_friction_is_refused(crystal, kw):
    p, st = crystal
    args = dict(kt=KT, etat=ETAT) | kw
    with pytest.raises(InputError, match=">= 0"):
        simulate_frictional(p, st, 0.1, [(1, "L", "x")], 5.0, **args)


def test_rotational_pol_needs_a_tangential_force(crystal):
    p, st = crystal
    with pytest.raises(InputError, match="no force acts on the rotations"):
        simulate_frictional(p, st, 0.1, [(1, "R", "x")], 5.0, 0.0, 0.0)
    with pytest.raises(InputError, match="no force acts on the rotations"):
        simulate_frictional(p, st, 0.0, [(1, "R", "x")], 5.0, 0.0, 1.0)
    with pytest.raises(InputError, match="L, T and R"):
        RotationalMode(1, "Q", "x")
    with pytest.raises(InputError, match="twice"):
        as_rotational_modes([(1, "R", "x"), (1, "R", "x")])
    with pytest.raises(InputError, match="k index"):
        RotationalMode(0, "R", "x")


def test_analysis_refuses_r_without_rotations_and_mixed_runs(crystal, tmp_path):
    p, st = crystal
    plain = tmp_path / "plain.nc"
    simulate(p, st, 0.1, [(1, "T", "x")], 4.0, dt=0.02, sample_every=5, progress=False,
             out=plain)
    rot = tmp_path / "rot.nc"
    simulate_frictional(p, st, 0.1, [(1, "L", "x"), (1, "R", "x")], 4.0, KT, ETAT, dt=0.02,
                        sample_every=5, out=rot)
    with pytest.raises(InputError, match="a run with rotations cannot join"):
        analyze_runs([plain, rot])
    fake = tmp_path / "fake.nc"
    import xarray as xr

    with xr.open_dataset(plain, engine="h5netcdf") as ds:
        ds = ds.load()
    ds["pol"] = ("mode", np.array(["R"], dtype=object))
    ds.to_netcdf(fake, engine="h5netcdf")
    with pytest.raises(InputError, match="no rotational degrees of freedom"):
        analyze_runs([fake])
    params = json.loads(xr.open_dataset(rot, engine="h5netcdf").attrs["run_parameters"])
    assert params["kt"] == KT and params["etat"] == ETAT


# ------------------------------------------------------------- command line, study config
def test_cli_simulate_with_rotations(crystal, tmp_path, capsys):
    from granular_sound.cli.main import main
    from granular_sound.io.formats import save_packing

    p, st = crystal
    src = tmp_path / "c.h5"
    save_packing(src, p, st)
    out = tmp_path / "run.nc"
    args = ["simulate", str(src), "--out", str(out), "--eps", "0.2", "--k-index", "1",
            "--pol", "L,R", "--dir", "x", "--t-max", "4", "--dt", "0.02", "--sample-every", "5",
            "--fixed-positions", "--no-progress"]
    assert main([*args, "--kt", str(KT), "--etat", str(ETAT)]) == 0
    assert "k_t/k_n = 0.7" in capsys.readouterr().out
    import xarray as xr

    with xr.open_dataset(out, engine="h5netcdf") as ds:
        got = ds.load()
    ref = simulate_frictional(p, st, 0.2, [(1, "L", "x"), (1, "R", "x")], 4.0, KT, ETAT,
                              dt=0.02, sample_every=5, fixed_positions=True)
    assert list(got.pol.values) == ["L", "R"] and got.attrs["etat"] == ETAT
    assert np.array_equal(got.u_r_real.values, ref.u_r_real.values)
    for bad, name in ((["--kt", "-1"], "--kt"), (["--etat", "nan"], "--etat"),
                      (["--kt", "1", "--backend", "cuda-magic"], "--backend"),
                      (["--kt", "1", "--integrator", "crank-nicolson"], "--integrator")):
        assert main([*args, "--overwrite", *bad]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error:") and "\n" not in err and name in err, err
    # without --kt/--etat pol R is refused as before
    assert main([*args, "--overwrite"]) == 2
    assert "polarisation 'R'" in capsys.readouterr().err


def test_study_config_friction_fields():
    from granular_sound.study.config import StudyConfig

    cfg = StudyConfig()
    assert cfg.friction == [] and cfg.validate(memory=False) is cfg
    assert StudyConfig.from_dict({"kt": 0, "etat": 0}).to_dict() == cfg.to_dict()
    for kw in (dict(friction=[[-1.0, 0.0]]), dict(friction=[[0.5, float("nan")]]),
               dict(pols=["L", "T", "R"])):
        with pytest.raises(InputError):
            StudyConfig(**kw).validate(memory=False)


def test_records_do_not_depend_on_the_thread_count(ref1024_dir):
    import numba

    from granular_sound.io.loading import load_packing

    p = load_packing(ref1024_dir / "packing.xyz")[0].tiled(3, 3)  # parallel chunks
    st = analyse(p)
    kw = dict(dt=0.05, sample_every=5)
    modes = [(1, "L", "x"), (1, "R", "y")]
    many = simulate_frictional(p, st, 0.2, modes, 2.0, KT, ETAT, **kw)
    threads = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = simulate_frictional(p, st, 0.2, modes, 2.0, KT, ETAT, **kw)
    finally:
        numba.set_num_threads(threads)
    for var in ("u_l_real", "u_r_imag", "kinetic_energy", "potential_energy",
                "dissipated_energy"):
        assert np.array_equal(many[var].values, one[var].values), var


def test_interrupted_run_resumes_bit_for_bit_with_snapshots(packing256, tmp_path):
    # stopped by an observer after 60 steps (a checkpoint on the way out), then resumed:
    # the same records and snapshots as one uninterrupted run; the snapshots hold the
    # rotations, and the run at t = 0 starts from the wave itself
    p, st = packing256
    modes = [(1, "L", "x"), (1, "R", "y")]
    kw = dict(dt=0.05, sample_every=4, snapshot_times=[0.0, 3.0, 8.0])
    ref = simulate_frictional(p, st, 0.3, modes, 8.0, KT, ETAT, out=tmp_path / "ref.nc", **kw)
    out = tmp_path / "run.nc"

    def stop(info):
        if info["step"] >= 60:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        simulate_frictional(p, st, 0.3, modes, 8.0, KT, ETAT, out=out, chunk_steps=20,
                            checkpoint_interval=0.0, observer=stop, **kw)
    assert (tmp_path / "run.nc.ckpt").exists()
    done = simulate_frictional(p, st, 0.3, modes, 8.0, KT, ETAT, out=out, resume=True, **kw)
    assert not (tmp_path / "run.nc.ckpt").exists()
    for name in ("u_l_real", "u_r_imag", "kinetic_energy", "potential_energy",
                 "dissipated_energy", "snapshot_velocities", "snapshot_angles",
                 "snapshot_spins"):
        np.testing.assert_array_equal(done[name].values, ref[name].values, err_msg=name)
    assert list(done.snapshot_time.values) == pytest.approx([0.0, 3.0, 8.0])
    spins = done.snapshot_spins.values  # [snapshot, mode, particle]
    assert np.abs(spins[0, 0]).max() == 0.0  # the L wave starts without rotation
    assert np.abs(spins[0, 1]).max() == pytest.approx(AMP, rel=1e-3)  # R: |A| rad/t0
    assert np.abs(spins[0, 1]).max() <= AMP
    assert np.abs(done.snapshot_angles.values[0]).max() == 0.0  # q(0) = 0
    assert np.abs(done.snapshot_angles.values[2, 1]).max() > 0.0
    # a different run is refused before any work, and a finished one is not redone
    with pytest.raises(OutputExists, match="different run"):
        simulate_frictional(p, st, 0.3, modes, 8.0, 2 * KT, ETAT, out=out, resume=True, **kw)
    again = simulate_frictional(p, st, 0.3, modes, 8.0, KT, ETAT, out=out, resume=True, **kw)
    np.testing.assert_array_equal(again.u_r_real.values, ref.u_r_real.values)


# ------------------------------------------------- the one-pass step against the two-pass one
def _run_integrator(cls, rop, r0, k, pols, eps, chunks, every, snap_at):
    from granular_sound.dynamics.rotations import rotational_initial_velocities

    integ = cls(rop, r0, eps, 0.5, 0.5, 0.05, k, False)
    state, rec0 = integ.start(rotational_initial_velocities(r0, k, pols, AMP))
    recs, snaps = [rec0[None]], []
    for n in chunks:
        step = state.step
        r, first, snap = integ.advance(state, n, every, snap_at(step))
        assert first == step // every + 1 and len(r) == (step + n) // every - step // every
        recs.append(r)
        snaps.append(snap)
    return np.concatenate(recs), state, snaps


@pytest.mark.parametrize("eps", [0.0, 0.3])
@pytest.mark.parametrize("nb", [1, 3, 5])
def test_one_pass_step_is_the_two_pass_step(packing256, eps, nb):
    # the fused kernel (one pass over the rows per step, records reduced per chunk) against
    # the former two-pass form (doubled force block, then the row-local update, records on
    # the host): the same state bit for bit, the records to rounding; nb = 5 runs a group
    # of four lanes and a single one
    from granular_sound.dynamics.rotations import (
        FrictionalIntegrator,
        _TwoPassIntegrator,
        _wave_vectors,
    )

    p, st = packing256
    rop = build_rotational_operator(p, st, reorder=True)
    r0 = p.positions[rop.op.active]
    spec = [(1, "L", "x"), (2, "T", "y"), (1, "R", "y"), (1, "T", "x"), (2, "R", "x")][:nb]
    modes = as_rotational_modes(spec)
    k = _wave_vectors(p.box, modes)
    pols = [m.pol for m in modes]
    chunks = (7, 13, 20, 1, 39)  # cut anywhere: records inside and at the chunk ends
    runs = [_run_integrator(cls, rop, r0, k, pols, eps, chunks, 4, lambda s: s + 3)
            for cls in (_TwoPassIntegrator, FrictionalIntegrator)]
    (ra, sa, na), (rb, sb, nb_) = runs
    assert ra.shape == rb.shape == (21, 10, nb)
    scale = np.abs(ra).max(axis=0, keepdims=True)
    assert np.all(np.abs(ra - rb) <= 1e-12 * scale)
    for name in ("q", "vp", "w", "diss", "pow_prev"):
        np.testing.assert_array_equal(getattr(sa, name), getattr(sb, name), err_msg=name)
    assert sa.step == sb.step == sum(chunks)
    assert [x is None for x in na] == [x is None for x in nb_]
    for x, y in zip(na, nb_, strict=True):
        if x is not None:
            np.testing.assert_array_equal(x[0], y[0])
            np.testing.assert_array_equal(x[1], y[1])
