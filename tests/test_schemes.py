"""The integrator on one mode: one-step matrix, poles, their exact inverse, the scheme's VAF.

The closed forms of dynamics.schemes are checked against a plain loop of the scheme as
written in docs/PHYSICS.md, against numpy's eigenvalues, and against the package's own
integrator on the crystal, where one wave vector is one mode.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from granular_sound.dynamics.schemes import (
    characteristic_coefficients,
    continuous_rates,
    discrete_rates,
    one_step_matrix,
    scheme_vaf,
)
from granular_sound.dynamics.simulation import simulate
from granular_sound.errors import InputError
from granular_sound.jamming.crystal import crystal_matrices, triangular_crystal
from granular_sound.jamming.packing import analyse


def loop_vaf(h, lam, beta, n_steps):
    """Velocity Verlet with the damping at the predicted velocity, step by step."""
    x, v = 0.0, 1.0
    a = -lam * x - beta * v
    out = [v]
    for _ in range(n_steps):
        x_new = x + h * v + 0.5 * h * h * a
        vp = v + h * a
        a_new = -lam * x_new - beta * vp
        v = v + 0.5 * h * (a + a_new)
        x, a = x_new, a_new
        out.append(v)
    return np.array(out)


CASES = [(0.08, 0.09, 0.0), (0.08, 0.09, 0.06), (0.2, 1.0, 0.3), (0.0707, 5.8, 2.0),
         (1.5, 0.5, 0.01)]


@pytest.mark.parametrize("h, lam, beta", CASES)
def test_scheme_vaf_is_the_loop(h, lam, beta):
    steps = np.arange(400)
    np.testing.assert_allclose(scheme_vaf(h, lam, beta, steps), loop_vaf(h, lam, beta, 399),
                               rtol=0, atol=1e-11)


@pytest.mark.parametrize("h, lam, beta", CASES)
def test_characteristic_polynomial(h, lam, beta):
    np.testing.assert_allclose(np.poly(one_step_matrix(h, lam, beta)),
                               characteristic_coefficients(h, lam, beta), atol=1e-13)


@pytest.mark.parametrize("h, lam, beta", CASES)
def test_inverse_map_is_exact(h, lam, beta):
    omega_d, gamma_d = discrete_rates(h, lam, beta)
    omega, gamma = continuous_rates(h, omega_d, gamma_d)
    assert omega == pytest.approx(math.sqrt(lam - beta**2 / 4), rel=1e-11)
    assert gamma == pytest.approx(beta / 2, rel=1e-10, abs=1e-14)
    # the raw pole is off by O(h^2): the map is not the identity
    if h * math.sqrt(lam) > 0.1:
        assert abs(omega_d - omega) > 1e-5


def test_undamped_poles_obey_the_verlet_dispersion():
    h, lam = 0.3, 2.0
    omega_d, gamma_d = discrete_rates(h, lam, 0.0)
    assert gamma_d == pytest.approx(0.0, abs=1e-14)
    assert math.sin(omega_d * h / 2) == pytest.approx(math.sqrt(lam) * h / 2, rel=1e-13)
    assert np.abs(np.linalg.eigvals(one_step_matrix(h, lam, 0.0))).min() < 1e-14  # mu_3 = 0


def test_inverse_map_broadcasts_and_refuses_overdamped():
    om, ga = continuous_rates(0.1, np.array([0.5, 1.0]), np.array([0.01, 0.1]))
    assert om.shape == (2,) and np.all(np.isfinite(om))
    assert math.isnan(continuous_rates(0.1, 0.01, 5.0)[0])  # no mode has this pole pair
    with pytest.raises(InputError, match="no oscillating pair"):
        discrete_rates(0.1, 1.0, 10.0)  # overdamped


def test_the_integrator_on_the_crystal_is_the_scheme_exactly():
    # one wave vector of the crystal is one mode (lambda, beta) of Eq. (1): the package's
    # fused kernels must give the scheme's VAF to round-off, at the default-sized step
    spacing, eps, h = 0.95, 0.3, 0.08
    p = triangular_crystal(16, 16, spacing=spacing)
    ds = simulate(p, analyse(p), eps, [(2, "L", "x"), (2, "T", "x")], t_max=40.0, dt=h,
                  sample_every=5, fixed_positions=True, progress=False)
    steps = np.rint(ds.time.values / h).astype(int)
    for m, pol in enumerate(("L", "T")):
        k = np.array([float(ds.kx[m]), float(ds.ky[m])])
        dmat, bmat = crystal_matrices(k, spacing)
        e = k / np.linalg.norm(k) if pol == "L" else np.array([0.0, 1.0])
        part = pol.lower()
        u = ds[f"u_{part}_real"].values[m] + 1j * ds[f"u_{part}_imag"].values[m]
        c = (u * np.conj(u[0])).real / abs(u[0]) ** 2
        expect = scheme_vaf(h, e @ dmat @ e, eps * (e @ bmat @ e), steps)
        np.testing.assert_allclose(c, expect, rtol=0, atol=1e-12)


# ------------------------------------------------------------ fits mapped back to Eq. (1)
from granular_sound.analysis.fitting import fit_vaf  # noqa: E402
from granular_sound.analysis.integrator_map import map_fit, step_numbers  # noqa: E402


@pytest.mark.parametrize("omega, gamma", [(0.3, 0.002), (0.3, 0.03), (1.0, 0.1), (0.05, 0.001)])
def test_mapped_dho_fit_of_one_mode_is_exact(omega, gamma):
    h, every = 0.0819, 4
    lam, beta = omega**2 + gamma**2, 2 * gamma
    steps = np.arange(0, int(16 * math.pi / omega / h), every)
    t, c = steps * h, scheme_vaf(h, lam, beta, steps)
    raw = fit_vaf(t, c, model="dho")
    mapped = map_fit(raw, t, c, h)
    assert raw.ok and mapped.ok
    # the raw fit carries the scheme's O(h^2) error; the mapped one is Eq. (1)'s mode
    assert abs(raw.omega - omega) > 1e-3 * (omega * h) ** 2 / 24
    assert mapped.omega == pytest.approx(omega, abs=1e-9)
    assert mapped.gamma == pytest.approx(gamma, abs=1e-9)
    assert (mapped.t_min, mapped.t_max, mapped.model) == (raw.t_min, raw.t_max, "dho")


def test_mapped_paper_fit_maps_the_pole():
    h = 0.1
    omega_d, gamma_d = 0.7, 0.05
    t = np.arange(0, 600) * h
    noise = 1e-4 * np.random.default_rng(0).standard_normal(len(t))
    c = np.exp(-gamma_d * t) * np.cos(omega_d * t) + noise  # Eq. (7) with the scheme's poles
    raw = fit_vaf(t, c, model="paper")
    mapped = map_fit(raw, t, c, h)
    expect = continuous_rates(h, raw.omega, raw.gamma)
    assert raw.omega == pytest.approx(omega_d, rel=1e-4)
    assert (mapped.omega, mapped.gamma) == pytest.approx(expect, rel=1e-12)
    assert mapped.omega_err == pytest.approx(raw.omega_err, rel=0.05)  # the map is ~identity
    assert mapped.gamma_err == pytest.approx(raw.gamma_err, rel=0.05)


def test_map_needs_the_step_grid():
    assert list(step_numbers(np.array([0.0, 0.25, 0.5]), 0.05)) == [0, 5, 10]
    with pytest.raises(InputError, match="not whole multiples of dt"):
        step_numbers(np.array([0.0, 0.26]), 0.05)
    with pytest.raises(InputError, match="dt = 0"):
        step_numbers(np.array([0.0]), 0.0)


# ------------------------------------------------- the analysis of a run, mapped to Eq. (1)
from granular_sound.analysis.dataset import analyze_runs  # noqa: E402
from granular_sound.jamming.crystal import crystal_mode  # noqa: E402


@pytest.mark.parametrize("model", ["dho", "paper"])
def test_analysis_of_the_crystal_at_the_default_step(tmp_path, model):
    # simulate --fixed-positions at the default step, then analyze: the dho fit is the
    # crystal's exact mode to 1e-6 once mapped; the raw fit carries the O(dt^2) error
    spacing, eps = 0.95, 0.3
    p = triangular_crystal(16, 18, spacing=spacing)
    out = tmp_path / "run.nc"
    simulate(p, analyse(p), eps, [(2, "L", "x"), (2, "T", "x")], t_max=200.0,
             fixed_positions=True, progress=False, out=out)
    ds, _ = analyze_runs([out], model=model)
    k = float(ds.k.values[0])
    for ip, pol in enumerate(ds.pol.values):
        omega, gamma = crystal_mode(np.array([k, 0.0]), str(pol), eps, spacing)
        got = (float(ds.fit_omega.values[0, ip, 0]), float(ds.fit_gamma.values[0, ip, 0]))
        raw = (float(ds.fit_omega_raw.values[0, ip, 0]), float(ds.fit_gamma_raw.values[0, ip, 0]))
        assert str(ds.fit_map.values[0, ip, 0]) == "exact"
        if model == "dho":
            assert got == pytest.approx((omega, gamma), abs=1e-6), (pol, got, raw)
            assert abs(raw[1] - gamma) > 1e-5  # what the map removes
        else:  # Eq. (7) keeps its model bias O(Gamma/Omega); the map moves it by O(dt^2)
            assert got != raw and got == pytest.approx((omega, gamma), rel=0.1)
    ds_raw, _ = analyze_runs([out], model=model, integrator_map=False)
    assert (ds_raw.fit_map.values == "none").all()
    np.testing.assert_array_equal(ds_raw.fit_omega.values, ds.fit_omega_raw.values)


# ----------------------------------------------------------------- the spectra's axis
@pytest.mark.parametrize("scheme", ["verlet", "crank-nicolson"])
@pytest.mark.parametrize("omega", [0.3, 1.2, 1.9])
def test_frequency_map_inverts_the_undamped_poles(scheme, omega):
    from granular_sound.analysis.integrator_map import frequency_map

    h = 0.9
    omega_d, gamma_d = discrete_rates(h, omega * omega, 0.0, scheme)
    assert gamma_d == pytest.approx(0.0, abs=1e-12)
    assert abs(omega_d - omega) > 1e-3 * omega  # the scheme moves the line
    assert frequency_map(omega_d, h, scheme) == pytest.approx(omega, rel=1e-12)


@pytest.mark.parametrize("scheme", ["verlet", "crank-nicolson"])
def test_mapped_spectrum_puts_the_line_at_the_true_frequency(scheme):
    """A long undamped record of the scheme's own mode: the raw peak sits at Omega', many
    grid spacings from Omega; the mapped one within one spacing of Omega, and the
    integrated power is kept."""
    from granular_sound.analysis.correlations import power_spectrum
    from granular_sound.analysis.integrator_map import map_spectrum

    h, omega = 0.5, 1.5
    omega_d, _ = discrete_rates(h, omega * omega, 0.0, scheme)
    t = h * np.arange(40000)
    u = np.exp(-1j * omega_d * t)[None, :] * (1 + 0.1j)
    sp = power_spectrum(u, h)
    mapped = map_spectrum(sp.omega, sp.power, h, scheme)
    raw_peak = sp.omega[np.argmax(sp.power)]
    peak = sp.omega[np.nanargmax(mapped)]
    assert abs(raw_peak - omega) > 20 * sp.d_omega
    assert abs(peak - omega) <= sp.d_omega
    keep = np.isfinite(mapped)
    total_raw = np.trapezoid(sp.power, sp.omega)
    total = np.trapezoid(mapped[keep], sp.omega[keep])
    assert total == pytest.approx(total_raw, rel=2e-2)


def test_mapped_spectrum_refuses_a_bad_step():
    from granular_sound.analysis.integrator_map import map_spectrum

    with pytest.raises(InputError, match="dt"):
        map_spectrum(np.linspace(0, 1, 5), np.ones(5), 0.0, "verlet")
    with pytest.raises(InputError, match="scheme|integrator"):
        map_spectrum(np.linspace(0, 1, 5), np.ones(5), 0.1, "euler")
