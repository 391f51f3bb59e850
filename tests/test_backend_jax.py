"""The JAX backend (backends_jax.py) and JAX FIRE (fire_jax.py) against the numba CPU code.

Runs on whatever device JAX has (the CPU in CI). Layers: agreement with the numba backend
on the same input (records to 1e-10 relative in float64); the exact damped oscillator of
the crystal; invariance under how the steps are grouped into calls; float32 accuracy
measured against float64; FIRE reaching 1e-9 with the statistics of the numba packing.
Small N and few steps: the JAX compile times dominate this file.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

jax = pytest.importorskip("jax", reason="the jax backend needs JAX: "
                          'pip install "granular-sound[jax]"')

from granular_sound.dynamics import backends  # noqa: E402
from granular_sound.dynamics.backends import available_backends, get_backend  # noqa: E402
from granular_sound.dynamics.jax_backend import JaxBackend, padded_table  # noqa: E402
from granular_sound.dynamics.simulation import estimate_bounds, simulate  # noqa: E402
from granular_sound.errors import InputError  # noqa: E402
from granular_sound.jamming.crystal import crystal_mode, triangular_crystal  # noqa: E402
from granular_sound.jamming.packing import analyse, make_packing  # noqa: E402
from granular_sound.operators.contact_operator import build_operator  # noqa: E402

SPACING = 0.95
XY_MODES = [(1, "L", "x"), (1, "T", "x"), (1, "L", "y"), (1, "T", "y")]
RECORDS = ("u_l_real", "u_l_imag", "u_t_real", "u_t_imag", "kinetic_energy",
           "potential_energy", "dissipated_energy", "shadow_energy")


def vaf(ds, m: int) -> np.ndarray:
    """C(t) = Re[u(t) conj(u(0))] / |u(0)|^2 of the mode's own polarisation."""
    part = "l" if str(ds.pol.values[m]) == "L" else "t"
    u = ds[f"u_{part}_real"].values[m] + 1j * ds[f"u_{part}_imag"].values[m]
    return (u * np.conj(u[0])).real / abs(u[0]) ** 2


def exact_vaf(ds, m: int, eps: float) -> np.ndarray:
    k = np.array([float(ds.kx[m]), float(ds.ky[m])])
    omega, gamma = crystal_mode(k, str(ds.pol.values[m]), eps, SPACING)
    t = ds.time.values
    return np.exp(-gamma * t) * (np.cos(omega * t) - gamma / omega * np.sin(omega * t))


def rel_diff(a, b, name: str) -> float:
    """max |a - b| of one record field over all modes and times, relative to max |u| of
    all four Fourier fields (u_*) or to the field's own max |a| (energies)."""
    x, y = a[name].values, b[name].values
    scale = (max(np.abs(a[f].values).max() for f in RECORDS[:4]) if name.startswith("u_")
             else np.abs(x).max())
    return float(np.abs(x - y).max() / scale) if scale > 0 else float(np.abs(y).max())


@pytest.fixture(scope="module")
def crystal():
    p = triangular_crystal(16, 16, spacing=SPACING)
    return p, analyse(p)


# ----------------------------------------------------------------- the seam
def test_registered_and_error_without_jax(monkeypatch):
    assert "jax" in available_backends()
    be = get_backend("jax")
    assert isinstance(be, JaxBackend) and be.name == "jax"
    real = importlib.util.find_spec
    monkeypatch.setattr(backends.importlib.util, "find_spec",
                        lambda name, *a: None if name == "jax" else real(name, *a))
    assert "jax" not in available_backends()
    with pytest.raises(InputError, match=r'pip install "granular-sound\[jax\]"'):
        get_backend("jax")
    with pytest.raises(InputError, match="dtype"):
        JaxBackend(dtype="float16")


def test_padded_table_layout():
    offsets = np.array([0, 2, 2, 5])
    neighbors = np.array([1, 2, 0, 1, 2])
    col = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    nbr, (c,) = padded_table(offsets, neighbors, (col,))
    assert nbr.dtype == np.int32 and nbr.shape == (3, 3)
    np.testing.assert_array_equal(nbr.T, [[1, 2, 0], [1, 1, 1], [0, 1, 2]])
    np.testing.assert_array_equal(c.T, [[1, 2, 0], [0, 0, 0], [3, 4, 5]])


def test_force_and_bounds_equal_numba(packing256):
    p, st = packing256
    op = build_operator(p, st)
    rng = np.random.default_rng(3)
    q = rng.standard_normal((op.n, 2, 3))
    v = rng.standard_normal((op.n, 2, 3))
    nb_be, jx = get_backend("numba"), get_backend("jax")
    ref = nb_be.force(nb_be.prepare(op, p.positions[op.active]), 0.3, q, v)
    out = jx.to_host(jx.force(jx.prepare(op, p.positions[op.active]), 0.3, q, v))
    assert np.abs(out - ref).max() < 1e-14 * np.abs(ref).max()
    np.testing.assert_allclose(jx.dot(q, v), nb_be.dot(q, v), rtol=1e-13)
    b_np, b_jx = estimate_bounds(op, 0.4), estimate_bounds(op, 0.4, backend="jax")
    assert b_jx.lambda_max == pytest.approx(b_np.lambda_max, rel=1e-10)
    assert b_jx.beta_max == pytest.approx(b_np.beta_max, rel=1e-10)


# ----------------------------------------------------------------- agreement with numba
@pytest.mark.parametrize("eps", [0.0, 0.3])
def test_records_equal_numba(packing256, eps, record_property):
    """Same packing and modes: every record field to 1e-10 relative (reduction order
    differs, so not bitwise); snapshots too; grouping of steps into calls is invisible."""
    p, st = packing256
    modes = [(1, "L", "x"), (2, "T", "x"), (1, "T", "y"), (2, "L", "y")]
    kw = dict(t_max=29.75, dt=0.05, sample_every=7, progress=False, snapshot_times=[5.0])
    ref = simulate(p, st, eps, modes, **kw)
    run = simulate(p, st, eps, modes, backend="jax", **kw)
    diffs = {name: rel_diff(ref, run, name) for name in RECORDS}
    record_property(f"jax_vs_numba_eps{eps}", diffs)
    print(f"eps = {eps}: jax vs numba, relative record differences {diffs}")
    assert max(diffs.values()) < 1e-10, diffs
    assert run.attrs["backend"] == "jax" and run.sizes == ref.sizes
    for name in ("snapshot_velocities", "snapshot_positions"):
        a, b = ref[name].values, run[name].values
        assert np.abs(a - b).max() < 1e-10 * np.abs(a).max()
    # the vv_steps record layout: W stays 0 without damping, grows with it
    w_end = run.dissipated_energy.values[:, -1]
    assert (w_end == 0).all() if eps == 0 else (w_end > 0).all()
    # chunks of 23 steps (records and a snapshot inside some of them): bitwise the same
    again = simulate(p, st, eps, modes, backend="jax", chunk_steps=23, **kw)
    for name in RECORDS:
        np.testing.assert_array_equal(again[name].values, run[name].values)
    if eps > 0:  # several steps per device-loop trip (the GPU default) and the other
        # contact sum: the same to rounding
        other = JaxBackend(unroll=3, contact_sum="stacked")
        unrolled = simulate(p, st, eps, modes, backend=other, **kw)
        assert max(rel_diff(ref, unrolled, name) for name in RECORDS) < 1e-10


class _Crash(RuntimeError):
    pass


def test_resume_is_bitwise(tmp_path):
    """Checkpoint (device state to host float64 and back) and resume: the same records."""
    p = triangular_crystal(8, 8, spacing=SPACING)
    st = analyse(p)
    kw = dict(eps=0.2, modes=XY_MODES[:2], t_max=19.95, dt=0.05, sample_every=3,
              progress=False, backend="jax")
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
    resumed = simulate(p, st, out=out, resume=True, chunk_steps=37, **kw)
    for name in RECORDS:
        np.testing.assert_array_equal(resumed[name].values, full[name].values)


def test_crystal_vaf_is_the_exact_damped_oscillator(crystal, record_property):
    p, st = crystal
    ds = simulate(p, st, 0.2, XY_MODES, t_max=30.0, dt=0.002, sample_every=50,
                  fixed_positions=True, progress=False, backend="jax")
    errors = [float(np.abs(vaf(ds, m) - exact_vaf(ds, m, 0.2)).max()) for m in range(4)]
    record_property("crystal_error_float64", max(errors))
    print(f"crystal, jax float64: max |C - C_exact| = {max(errors):.3e}")
    assert max(errors) < 1e-6, errors
    assert max(abs(vaf(ds, m)[-100:]).max() for m in range(4)) < 0.95  # it does decay


# ----------------------------------------------------------------- float32
def test_float32_accuracy(crystal, packing256, record_property):
    """float32: the crystal against the exact answer, and a disordered packing against the
    float64 run of the same backend; measured numbers are printed and recorded."""
    f32 = JaxBackend(dtype="float32")
    assert f32.name == "jax-float32"
    p, st = crystal
    ds32 = simulate(p, st, 0.2, XY_MODES, t_max=30.0, dt=0.002, sample_every=50,
                    fixed_positions=True, progress=False, backend=f32)
    err32 = max(float(np.abs(vaf(ds32, m) - exact_vaf(ds32, m, 0.2)).max()) for m in range(4))
    pk, sk = packing256
    modes = [(1, "L", "x"), (3, "T", "y")]
    kw = dict(t_max=100.0, dt=0.05, sample_every=10, progress=False)
    d64 = simulate(pk, sk, 0.1, modes, backend="jax", **kw)
    d32 = simulate(pk, sk, 0.1, modes, backend=f32, **kw)
    vaf_diff = max(float(np.abs(vaf(d32, m) - vaf(d64, m)).max()) for m in range(2))
    e_diff = rel_diff(d64, d32, "kinetic_energy")
    record_property("float32_crystal_error", err32)
    record_property("float32_vaf_diff_disordered", vaf_diff)
    print(f"float32: crystal max |C - C_exact| = {err32:.3e} (15000 steps; float64: 2.9e-7); "
          f"disordered N = {pk.n}: max |C32 - C64| = {vaf_diff:.3e}, kinetic energy "
          f"{e_diff:.3e} relative (2000 steps)")
    # measured 2.5e-6, 2.3e-7, 1.4e-7: float32 rounding, far below the O(dt^2) error of
    # the study's dt ~ 0.07 (~4e-4), and far above float64's rounding (1e-15)
    assert 1e-7 < err32 < 2e-5
    assert 1e-9 < vaf_diff < 5e-6
    assert 1e-9 < e_diff < 5e-6


# ----------------------------------------------------------------- FIRE
@pytest.mark.parametrize("seed", [0, 1])
def test_fire_jax_reaches_tolerance(seed, record_property):
    """From the random start of make_packing: |F| < 1e-9, Z and pressure as numba's."""
    n = 512
    ref = make_packing(n, seed=seed)
    pk = make_packing(n, seed=seed, backend="jax")
    assert pk.metadata["fire_backend"] == "jax"
    assert pk.metadata["fire_max_force"] < 1e-9
    s_ref, s_jax = analyse(ref), analyse(pk)
    assert s_jax.max_force < 1e-9 and s_jax.jammed(1e-9)
    record_property("fire", {"numba": [ref.metadata["iterations"], s_ref.z, s_ref.pressure],
                             "jax": [pk.metadata["iterations"], s_jax.z, s_jax.pressure]})
    print(f"FIRE N = {n} seed {seed}: numba {ref.metadata['iterations']} it, Z = "
          f"{s_ref.z:.4f}, p = {s_ref.pressure:.5f}; jax {pk.metadata['iterations']} it, "
          f"Z = {s_jax.z:.4f}, p = {s_jax.pressure:.5f}")
    # different trajectories end in different minima of the same ensemble: at N = 512 the
    # sample-to-sample spread is ~0.05 in Z and ~3% in p (numba seeds 0-4)
    assert abs(s_jax.z - s_ref.z) < 0.15
    assert s_jax.pressure == pytest.approx(s_ref.pressure, rel=0.1)
    assert 0.3 < pk.metadata["iterations"] / ref.metadata["iterations"] < 3


def test_fire_backend_is_checked():
    from granular_sound.jamming.fire import fire_minimize

    with pytest.raises(InputError, match="accepted are numba, jax"):
        fire_minimize(np.zeros((4, 2)), np.ones(4), None, backend="cuda-magic")


def test_fire_jax_unrolled_and_observed():
    """Several iterations per device-loop trip (the GPU default) and an observer."""
    from granular_sound.geometry.ordering import morton_order
    from granular_sound.jamming.fire_jax import fire_minimize
    from granular_sound.jamming.packing import bidisperse_diameters, box_for

    diam = bidisperse_diameters(256, 1.4, 0.5)
    box = box_for(diam, 0.9)
    pos = np.random.default_rng(5).random((256, 2)) * box.lengths
    order = morton_order(pos, box)
    seen = []
    res = fire_minimize(pos[order], diam[order], box, unroll=3,
                        observer=lambda s: seen.append(s.iteration), observe_every=500)
    assert res.converged and res.max_force < 1e-9
    assert seen[0] == 0 and all(i % 500 == 0 for i in seen)
    assert len(seen) == res.iterations // 500 + 1


# ----------------------------------------------------------------- rotations (frictional)
KT, ETAT = 0.7, 0.5
LTR = [(1, p, d) for d in ("x", "y") for p in ("L", "T", "R")]
ROT_U = ("u_l_real", "u_l_imag", "u_t_real", "u_t_imag", "u_r_real", "u_r_imag")
ROT_RECORDS = ROT_U + ("kinetic_energy", "potential_energy", "dissipated_energy",
                       "shadow_energy")


def rot_diffs(a, b) -> dict:
    """max |a - b| of every record field of two runs with rotations, relative to max |u|
    of the six Fourier fields (u_*) or to the field's own max |a| (energies); a field that
    is zero in ``a`` must be zero in ``b``."""
    u_scale = max(np.abs(a[f].values).max() for f in ROT_U)
    out = {}
    for name in ROT_RECORDS:
        x, y = a[name].values, b[name].values
        scale = u_scale if name.startswith("u_") else np.abs(x).max()
        out[name] = float(np.abs(x - y).max() / scale) if scale > 0 else float(np.abs(y).max())
    return out


@pytest.fixture(scope="module")
def crystal8():
    p = triangular_crystal(8, 8, spacing=SPACING)
    return p, analyse(p)


@pytest.mark.parametrize("eps, fixed", [(0.0, True), (0.3, False)])
def test_rotations_crystal_equals_numba(crystal8, eps, fixed, record_property):
    """The 8x8 crystal, L, T and R along x and y: every record field to 1e-12 relative
    (also R), the snapshots of the angles and spins too (undamped here, damped in the
    disordered test below), and the run file says jax."""
    from granular_sound.dynamics.rotations import simulate_frictional

    p, st = crystal8
    kw = dict(dt=0.02, sample_every=5, fixed_positions=fixed,
              snapshot_times=[3.0] if eps == 0 else [])
    ref = simulate_frictional(p, st, eps, LTR, 10.0, KT, ETAT, **kw)
    run = simulate_frictional(p, st, eps, LTR, 10.0, KT, ETAT, backend="jax", **kw)
    diffs = rot_diffs(ref, run)
    record_property(f"rotations_crystal_eps{eps}", diffs)
    assert max(diffs.values()) < 1e-12, diffs
    assert run.attrs["backend"] == "jax" and ref.attrs["backend"] == "numba"
    assert run.attrs["rotations"] == 1 and run.sizes == ref.sizes
    snapshots = ("snapshot_velocities", "snapshot_angles", "snapshot_spins")
    for name in snapshots if eps == 0 else ():
        a, b = ref[name].values, run[name].values
        assert np.abs(a - b).max() < 1e-12 * np.abs(a).max(), name
    w_end = run.dissipated_energy.values[:, -1]
    assert (w_end == 0).all() if eps == 0 else (w_end > 0).all()


def test_rotations_disordered_equals_numba_and_conserves_energy(packing256):
    """eps = 0 on a disordered packing, moving positions: the records of numba and the
    shadow energy conserved to round-off (as tests/test_rotations.py)."""
    from granular_sound.dynamics.rotations import simulate_frictional

    p, st = packing256
    modes = [(1, "L", "x"), (2, "T", "y"), (1, "R", "x")]
    kw = dict(dt=0.05, sample_every=4)
    ref = simulate_frictional(p, st, 0.0, modes, 50.0, KT, ETAT, **kw)
    run = simulate_frictional(p, st, 0.0, modes, 50.0, KT, ETAT, backend="jax", **kw)
    diffs = rot_diffs(ref, run)
    assert max(diffs.values()) < 1e-12, diffs
    shadow = run.shadow_energy.values
    assert np.abs(shadow / shadow[:, :1] - 1).max() < 1e-12
    e = (run.kinetic_energy + run.potential_energy).values
    assert 1e-8 < np.abs(e / e[:, :1] - 1).max()  # the energy itself is not conserved
    assert np.all(run.dissipated_energy.values == 0.0)


class _Stop(RuntimeError):
    pass


def test_rotations_disordered_damped_chunks_and_resume(packing256, tmp_path):
    """eps > 0, kt, etat > 0, fixed positions, snapshots: the records of numba; steps cut
    into other chunks, and a checkpointed run resumed, give the same records bit for bit."""
    from granular_sound.dynamics.rotations import simulate_frictional

    p, st = packing256
    modes = [(1, "L", "x"), (1, "R", "y")]
    kw = dict(dt=0.05, sample_every=4, fixed_positions=True, snapshot_times=[0.0, 3.0, 8.0])
    ref = simulate_frictional(p, st, 0.3, modes, 8.0, KT, ETAT, **kw)
    run = simulate_frictional(p, st, 0.3, modes, 8.0, KT, ETAT, backend="jax", **kw)
    diffs = rot_diffs(ref, run)
    assert max(diffs.values()) < 1e-12, diffs
    assert (run.dissipated_energy.values[:, -1] > 0).all()
    for name in ("snapshot_velocities", "snapshot_angles", "snapshot_spins"):
        a, b = ref[name].values, run[name].values
        assert np.abs(a - b).max() < 1e-12 * np.abs(a).max(), name
    again = simulate_frictional(p, st, 0.3, modes, 8.0, KT, ETAT, backend="jax",
                                chunk_steps=23, **kw)
    out = tmp_path / "run.nc"

    def stop(info):
        if info["step"] >= 60:
            raise _Stop

    with pytest.raises(_Stop):
        simulate_frictional(p, st, 0.3, modes, 8.0, KT, ETAT, backend="jax", out=out,
                            chunk_steps=20, checkpoint_interval=0.0, observer=stop, **kw)
    assert (tmp_path / "run.nc.ckpt").exists()
    done = simulate_frictional(p, st, 0.3, modes, 8.0, KT, ETAT, backend="jax", out=out,
                               resume=True, chunk_steps=37, **kw)
    assert not (tmp_path / "run.nc.ckpt").exists() and done.attrs["backend"] == "jax"
    for other in (again, done):
        for name in ROT_RECORDS + ("snapshot_angles", "snapshot_spins"):
            np.testing.assert_array_equal(other[name].values, run[name].values,
                                          err_msg=name)


def test_rotations_bad_backend_is_refused(crystal8, tmp_path):
    from granular_sound.dynamics.rotations import simulate_frictional

    p, st = crystal8
    out = tmp_path / "run.nc"
    for bad in ("cuda-magic", JaxBackend()):
        with pytest.raises(InputError, match=r"backend .*accepted backends with rotations "
                           r"are numba, jax"):
            simulate_frictional(p, st, 0.1, [(1, "R", "x")], 5.0, KT, ETAT, out=out,
                                backend=bad)
    with pytest.raises(InputError, match="'cuda-magic'"):
        simulate_frictional(p, st, 0.1, [(1, "R", "x")], 5.0, KT, ETAT, backend="cuda-magic")
    assert not out.exists() and not (tmp_path / "run.nc.ckpt").exists()


def test_cli_simulate_rotations_with_jax(crystal8, tmp_path, capsys):
    """``simulate --kt --etat --backend jax`` runs the JAX integrator with rotations."""
    import xarray as xr

    from granular_sound.cli.main import main
    from granular_sound.dynamics.rotations import simulate_frictional
    from granular_sound.io.formats import save_packing

    p, st = crystal8
    src = tmp_path / "c.h5"
    save_packing(src, p, st)
    out = tmp_path / "run.nc"
    args = ["simulate", str(src), "--out", str(out), "--eps", "0.3", "--k-index", "1",
            "--pol", "L,T,R", "--dir", "x,y", "--t-max", "10", "--dt", "0.02",
            "--sample-every", "5", "--no-progress", "--kt", str(KT), "--etat", str(ETAT)]
    assert main([*args, "--backend", "jax"]) == 0
    assert "k_t/k_n = 0.7" in capsys.readouterr().out
    with xr.open_dataset(out, engine="h5netcdf") as ds:
        got = ds.load()
    modes = [(1, pol, d) for pol in "LTR" for d in "xy"]
    ref = simulate_frictional(p, st, 0.3, modes, 10.0, KT, ETAT, dt=0.02, sample_every=5)
    assert got.attrs["backend"] == "jax" and list(got.pol.values) == list("LLTTRR")
    assert max(rot_diffs(ref, got).values()) < 1e-12
    assert main([*args, "--overwrite", "--backend", "cuda-magic"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "--backend" in err and "numba, jax" in err, err
