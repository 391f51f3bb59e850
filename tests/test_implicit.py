"""The Crank-Nicolson propagator: exact on one mode, exact energy laws, Verlet's limit."""

from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest

from granular_sound.analysis.fitting import fit_vaf
from granular_sound.analysis.integrator_map import map_fit
from granular_sound.dynamics import kernels
from granular_sound.dynamics.implicit import CrankNicolson
from granular_sound.dynamics.schemes import scheme_vaf
from granular_sound.dynamics.simulation import simulate
from granular_sound.dynamics.waves import as_modes, initial_velocities, mode_block
from granular_sound.errors import InputError
from granular_sound.jamming.crystal import crystal_matrices, crystal_mode, triangular_crystal
from granular_sound.jamming.packing import analyse
from granular_sound.operators.contact_operator import build_operator

SPACING = 0.95


def _block(packing, state, modes, eps, dt, fixed=False):
    op = build_operator(packing, state)
    r0 = packing.positions[op.active]
    k, pol = mode_block(packing.box, as_modes(modes))
    v0 = initial_velocities(r0, k, pol, 1e-3)
    return CrankNicolson(op, r0, eps, dt, k, fixed_positions=fixed), v0, k


def _vaf(rec, m, part):
    u = rec[:, part, m] + 1j * rec[:, part + 1, m]
    return (u * np.conj(u[0])).real / abs(u[0]) ** 2


@pytest.fixture(scope="module")
def crystal():
    p = triangular_crystal(16, 16, spacing=SPACING)
    return p, analyse(p)


@pytest.mark.parametrize("dt", [0.05, 1.0, 6.0])
def test_crystal_is_the_scheme_exactly(crystal, dt):
    p, st = crystal
    eps = 0.3
    cn, v0, k = _block(p, st, [(2, "L", "x"), (2, "T", "x")], eps, dt, fixed=True)
    rec = cn.run(v0, 200, 2)
    steps = np.arange(0, 201, 2)
    for m, (pol, part) in enumerate((("L", kernels.REC_UL_RE), ("T", kernels.REC_UT_RE))):
        dmat, bmat = crystal_matrices(k[m], SPACING)
        e = k[m] / np.linalg.norm(k[m]) if pol == "L" else np.array([0.0, 1.0])
        expect = scheme_vaf(dt, e @ dmat @ e, eps * (e @ bmat @ e), steps, "crank-nicolson")
        np.testing.assert_allclose(_vaf(rec, m, part), expect, rtol=0, atol=1e-11)


def test_mapped_fit_of_a_long_step_run_is_exact(crystal):
    # 12 steps per period of the T mode, 40 x the default explicit step: after the map the
    # fit is Eq. (1)'s mode of the crystal
    p, st = crystal
    eps, dt = 0.2, 2.0
    cn, v0, k = _block(p, st, [(1, "T", "x")], eps, dt, fixed=True)
    rec = cn.run(v0, 1500, 1)
    t = np.arange(1501) * dt
    c = _vaf(rec, 0, kernels.REC_UT_RE)
    omega, gamma = crystal_mode(k[0], "T", eps, SPACING)
    raw = fit_vaf(t, c, model="dho")
    mapped = map_fit(raw, t, c, dt, "crank-nicolson")
    assert abs(raw.omega - omega) > 1e-5  # the scheme's own dispersion
    assert mapped.omega == pytest.approx(omega, abs=1e-9)
    assert mapped.gamma == pytest.approx(gamma, abs=1e-9)


def test_energy_laws_are_exact(packing256):
    p, st = packing256
    modes = [(1, "L", "x"), (2, "T", "y")]
    for eps in (0.0, 0.4):
        cn, v0, _ = _block(p, st, modes, eps, 0.7)
        rec = cn.run(v0, 300, 10)
        e = rec[:, kernels.REC_KE] + rec[:, kernels.REC_PE]
        balance = e + rec[:, kernels.REC_W] - e[0]
        assert np.abs(balance).max() < 1e-12 * e[0].max(), eps
        if eps > 0:
            assert (e[-1] < 0.5 * e[0]).all()  # it really damps


def test_small_steps_approach_verlet(packing256):
    p, st = packing256
    eps, modes = 0.2, [(1, "L", "x"), (1, "T", "x")]
    ref = simulate(p, st, eps, modes, t_max=40.0, dt=0.005, sample_every=400,
                   progress=False)
    expect = []
    for m, part in enumerate(("l", "t")):
        u = ref[f"u_{part}_real"].values[m] + 1j * ref[f"u_{part}_imag"].values[m]
        expect.append((u * np.conj(u[0])).real / abs(u[0]) ** 2)
    errs = []
    for dt in (0.4, 0.2):
        cn, v0, _ = _block(p, st, modes, eps, dt)
        rec = cn.run(v0, int(round(40.0 / dt)), int(round(2.0 / dt)))
        errs.append(max(np.abs(_vaf(rec, m, part) - expect[m]).max()
                        for m, part in ((0, kernels.REC_UL_RE), (1, kernels.REC_UT_RE))))
    assert 3.5 < errs[0] / errs[1] < 4.5, errs  # second order
    assert errs[1] < 2e-3, errs  # (Omega dt)^2 / 12 over ~2 periods


def test_bad_parameters_are_refused(crystal):
    p, st = crystal
    with pytest.raises(InputError, match="dt = 0"):
        _block(p, st, [(1, "L", "x")], 0.1, 0.0)
    with pytest.raises(InputError, match="eps = -1"):
        _block(p, st, [(1, "L", "x")], -1.0, 0.1)


# ----------------------------------------------------------- through simulate and analyze
from granular_sound.analysis.dataset import analyze_runs  # noqa: E402
from granular_sound.cli.main import main as cli_main  # noqa: E402
from granular_sound.dynamics.implicit import accurate_timestep, carried_frequency  # noqa: E402


def test_simulate_with_crank_nicolson_end_to_end(crystal, tmp_path):
    # the default implicit step on the crystal (30 steps per period of the L mode),
    # analysed: the dho fit of the records mapped pole by pole is the exact mode; resume
    # after a stop is bitwise
    p, st = crystal
    eps = 0.2
    out = tmp_path / "cn.nc"
    ds = simulate(p, st, eps, [(1, "L", "x"), (1, "T", "x")], t_max=300.0, out=out,
                  fixed_positions=True, progress=False, integrator="crank-nicolson")
    assert ds.attrs["scheme"] == "crank-nicolson"
    # 30 steps per carried period (shortened by < 1 % to end on t_max); explicit: 0.08
    assert ds.attrs["dt"] == pytest.approx(
        2 * math.pi / (30 * ds.attrs["carried_frequency"]), rel=1e-2)
    assert ds.attrs["dt"] > 0.2
    an, _ = analyze_runs([out], model="dho")
    k = float(an.k.values[0])
    for ip, pol in enumerate(an.pol.values):
        omega, gamma = crystal_mode(np.array([k, 0.0]), str(pol), eps, SPACING)
        assert str(an.fit_map.values[0, ip, 0]) == "pencil"
        assert float(an.fit_omega.values[0, ip, 0]) == pytest.approx(omega, abs=1e-7)
        assert float(an.fit_gamma.values[0, ip, 0]) == pytest.approx(gamma, abs=1e-7)
    # stopped after 40 steps by an observer, then resumed: the same file bit for bit
    out2 = tmp_path / "cn2.nc"

    def stop(info):
        if info["step"] >= 40:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        simulate(p, st, eps, [(1, "L", "x"), (1, "T", "x")], t_max=300.0, out=out2,
                 fixed_positions=True, progress=False, integrator="crank-nicolson",
                 chunk_steps=20, checkpoint_interval=0.0, observer=stop)
    done = simulate(p, st, eps, [(1, "L", "x"), (1, "T", "x")], t_max=300.0, out=out2,
                    fixed_positions=True, progress=False, integrator="crank-nicolson",
                    resume=True)
    for name in ("u_l_real", "u_t_real", "kinetic_energy", "dissipated_energy"):
        np.testing.assert_array_equal(done[name].values, ds[name].values)


def test_the_default_implicit_step_follows_the_carried_frequency(crystal):
    p, st = crystal
    op = build_operator(p, st)
    r0 = p.positions[op.active]
    k, pol = mode_block(p.box, as_modes([(1, "L", "x")]))
    omega_c = carried_frequency(op, initial_velocities(r0, k, pol, 1.0))
    exact, _ = crystal_mode(k[0], "L", 0.0, SPACING)
    assert omega_c == pytest.approx(exact, rel=1e-9)  # a crystal's wave is one mode
    assert accurate_timestep(omega_c) == pytest.approx(2 * np.pi / (30 * exact), rel=1e-2)
    assert accurate_timestep(omega_c) <= 2 * np.pi / (30 * exact)


def test_cli_refuses_an_unknown_integrator(tmp_path, capsys):
    rc = cli_main(["simulate", str(tmp_path / "p.h5"), "--out", str(tmp_path / "r.nc"),
                   "--eps", "0.1", "--k-index", "1", "--t-max", "10", "--integrator", "rk4"])
    assert rc == 2
    assert "--integrator: integrator 'rk4' is not known" in capsys.readouterr().err


@pytest.mark.skipif(importlib.util.find_spec("cholespy") is None, reason="cholespy missing")
def test_both_solvers_give_the_same_run(packing256):
    p, st = packing256
    a, v0, _ = _block(p, st, [(1, "L", "x"), (1, "T", "y")], 0.3, 1.5)
    op = a.op
    b = CrankNicolson(op, p.positions[op.active], 0.3, 1.5, a.k, solver="superlu")
    assert a.solver == "cholmod"
    ra, rb = a.run(v0, 100, 10), b.run(v0, 100, 10)
    np.testing.assert_allclose(ra, rb, rtol=1e-9, atol=1e-12 * np.abs(ra).max())
    with pytest.raises(InputError, match="solver 'mkl'"):
        CrankNicolson(op, p.positions[op.active], 0.3, 1.5, a.k, solver="mkl")


# ---------------------------------------------------- failures: refused first, or stopped
from granular_sound.dynamics import implicit  # noqa: E402
from granular_sound.errors import ComputationError, IntegrationDiverged  # noqa: E402
from granular_sound.resources import available_memory  # noqa: E402

CN_RUN = dict(t_max=300.0, fixed_positions=True, progress=False, integrator="crank-nicolson")
CN_MODES = [(1, "L", "x"), (1, "T", "x")]


def test_a_factorisation_that_would_not_fit_is_refused_before_any_work(crystal, tmp_path,
                                                                       monkeypatch):
    # memory for the run but not for the factor of S (estimated first): refused in one
    # line that names the factorisation; a file already at the output is left as it was
    p, st = crystal
    op = build_operator(p, st)
    need = implicit.factor_bytes_estimate(op.n)
    monkeypatch.setenv("GRANULAR_SOUND_MEMORY", str(need // 2))
    assert available_memory()[0] == need // 2
    out = tmp_path / "cn.nc"
    out.write_bytes(b"an earlier run")

    def no_factor(*args, **kw):
        raise AssertionError("factorised before the memory check")

    monkeypatch.setattr(implicit, "_Cholmod", no_factor)
    monkeypatch.setattr(implicit, "_SuperLU", no_factor)
    with pytest.raises(InputError, match=r"the sparse factorisation of the implicit step for "
                       rf"{op.n} active disks needs about .* GRANULAR_SOUND_MEMORY is") as e:
        simulate(p, st, 0.2, CN_MODES, out=out, overwrite=True, **CN_RUN)
    assert "\n" not in str(e.value)
    assert out.read_bytes() == b"an earlier run"
    assert not out.with_name(out.name + ".ckpt").exists()
    # the same run by Verlet (no factor) fits in that memory
    ds = simulate(p, st, 0.2, CN_MODES, t_max=20.0, fixed_positions=True, progress=False,
                  out=tmp_path / "vv.nc")
    assert ds.attrs["scheme"] == "verlet"


def test_a_failed_factorisation_stops_with_a_clear_error(crystal, tmp_path, monkeypatch):
    p, st = crystal

    class Refuses:
        def __init__(self, s):
            raise RuntimeError("CHOLMOD: matrix not positive definite")

    monkeypatch.setattr(implicit, "_Cholmod", Refuses)
    monkeypatch.setattr(implicit, "_SuperLU", Refuses)
    out = tmp_path / "cn.nc"
    with pytest.raises(ComputationError, match=r"the factorisation of S = I \+ h B/2 \+ h\^2 "
                       r"D/4 failed \(dt = .*\): CHOLMOD: matrix not positive definite"):
        simulate(p, st, 0.2, CN_MODES, out=out, **CN_RUN)
    assert not out.exists()


def test_a_failed_solve_stops_the_run_and_keeps_the_last_checkpoint(crystal, tmp_path,
                                                                   monkeypatch):
    # the solver returns NaN from its 25th solve (step 25) on: the chunk of steps 21-30
    # records them, the run stops with the error, and the checkpoint of step 20 stays;
    # resumed with a working solver, the run is the uninterrupted one bit for bit
    p, st = crystal
    clean = simulate(p, st, 0.2, CN_MODES, out=tmp_path / "clean.nc", **CN_RUN)
    assert clean.attrs["n_steps"] > 40
    calls = {"n": 0}
    solvers = {}
    for name in ("_Cholmod", "_SuperLU"):
        cls = getattr(implicit, name)
        solvers[name] = cls.solve_into

        def failing(self, b, x, real=cls.solve_into):
            calls["n"] += 1
            real(self, b, x)
            if calls["n"] >= 25:
                x[...] = np.nan

        monkeypatch.setattr(cls, "solve_into", failing)
    out = tmp_path / "cn.nc"
    ckpt = out.with_name(out.name + ".ckpt")
    with pytest.raises(IntegrationDiverged, match=r"the implicit solve gave non-finite "
                       r"velocities by step 30 .*the last checkpoint is kept"):
        simulate(p, st, 0.2, CN_MODES, out=out, chunk_steps=10, checkpoint_interval=0.0,
                 **CN_RUN)
    assert ckpt.exists()
    resumed = {"n": 0}
    for name, real in solvers.items():
        def counting(self, b, x, real=real):
            resumed["n"] += 1
            real(self, b, x)

        monkeypatch.setattr(getattr(implicit, name), "solve_into", counting)
    done = simulate(p, st, 0.2, CN_MODES, out=out, resume=True, **CN_RUN)
    assert resumed["n"] == clean.attrs["n_steps"] - 20  # from the checkpoint of step 20
    for name in ("u_l_real", "u_t_real", "kinetic_energy", "dissipated_energy"):
        np.testing.assert_array_equal(done[name].values, clean[name].values)


def test_a_weakly_damped_run_takes_the_decay_rule(crystal, tmp_path):
    # eps = 0.002 on the crystal's k index 1: X = eps s^2 Omega / pi = 1 asks for more than
    # STEPS_PER_PERIOD; the run takes and records that rule; eps = 0 takes 30
    from granular_sound.dynamics.implicit import STEPS_PER_PERIOD, implicit_steps_per_period

    p, st = crystal
    ds = simulate(p, st, 0.002, [(1, "L", "x")], t_max=50.0, fixed_positions=True,
                  progress=False, integrator="crank-nicolson", out=tmp_path / "a.nc")
    omega = float(ds.attrs["carried_frequency"])
    s = implicit_steps_per_period(0.002, omega)
    assert s > 1.5 * STEPS_PER_PERIOD
    # (the step is shortened by a few per cent at most to end on t_max)
    assert 0.97 < ds.attrs["dt"] / (2 * math.pi / (s * omega)) <= 1
    assert ds.attrs["dt_rule"].startswith(f"accuracy: {s:.3g} steps per period")
    ds0 = simulate(p, st, 0.0, [(1, "L", "x")], t_max=50.0, fixed_positions=True,
                   progress=False, integrator="crank-nicolson", out=tmp_path / "b.nc")
    assert 0.97 < ds0.attrs["dt"] / (2 * math.pi / (30 * omega)) <= 1
    assert ds0.attrs["dt_rule"].startswith("accuracy: 30 steps per period")


@pytest.mark.parametrize("bad", [0, 2.5, float("nan")])
def test_steps_per_period_below_four_is_refused_before_any_work(crystal, tmp_path, bad,
                                                                monkeypatch):
    # 0 is not "the default": it is refused like any other number below 4, before the
    # operator is built, and a file at the output is left as it was
    from granular_sound.dynamics import simulation

    p, st = crystal
    out = tmp_path / "cn.nc"
    out.write_bytes(b"an earlier run")
    monkeypatch.setattr(simulation, "build_operator",
                        lambda *a, **k: pytest.fail("worked before the check"))
    with pytest.raises(InputError, match="steps_per_period"):
        simulate(p, st, 0.2, CN_MODES, out=out, overwrite=True, steps_per_period=bad,
                 **CN_RUN)
    assert out.read_bytes() == b"an earlier run"
