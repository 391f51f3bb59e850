"""Tests of granular_sound.correlations: VAF of Eq. (5) and spectra of Eq. (6)."""

import numpy as np
import pytest

from granular_sound.analysis.correlations import (
    ensemble_vaf,
    fourier_transform,
    member_vaf,
    power_spectrum,
    vaf_parts,
)
from granular_sound.errors import InputError


def dho(t, omega, gamma):
    return np.exp(-gamma * t) * (np.cos(omega * t) - gamma / omega * np.sin(omega * t))


def peak(omega, power):
    """Peak position by a parabola through the largest sample and its neighbours."""
    i = int(np.argmax(power))
    y0, y1, y2 = power[i - 1], power[i], power[i + 1]
    h = omega[1] - omega[0]
    return omega[i] + 0.5 * h * (y0 - y2) / (y0 - 2 * y1 + y2)


def half_max_points(omega, power):
    """Frequencies where power crosses half its maximum (linear interpolation)."""
    half = power.max() / 2
    above = power >= half
    i0 = int(np.argmax(above))
    i1 = len(above) - 1 - int(np.argmax(above[::-1]))
    lo = np.interp(half, [power[i0 - 1], power[i0]], [omega[i0 - 1], omega[i0]])
    hi = np.interp(half, [power[i1 + 1], power[i1]], [omega[i1 + 1], omega[i1]])
    return lo, hi


# ---------------------------------------------------------------- VAF of one member


def test_member_vaf_is_cosine_for_rotating_phase():
    # u(t) = a e^{I phi} e^{-I W t}: Re[u(t) conj(u(0))]/|u(0)|^2 = cos(W t) exactly.
    t = np.linspace(0, 20, 401)
    u = 3.7 * np.exp(1j * 0.9) * np.exp(-1j * 1.3 * t)
    c = member_vaf(u)
    assert c.shape == t.shape
    np.testing.assert_allclose(c, np.cos(1.3 * t), atol=1e-14)


def test_member_vaf_independent_of_amplitude_and_phase():
    t = np.linspace(0, 30, 301)
    base = dho(t, 1.0, 0.1)
    u = np.stack([a * np.exp(1j * p) * base for a, p in [(1e-3, 0.0), (5.0, 2.0), (0.2, -1.0)]])
    c = member_vaf(u)
    np.testing.assert_allclose(c, np.broadcast_to(base, c.shape), atol=1e-13)
    assert np.all(c[:, 0] == 1.0)


def test_zero_initial_amplitude_is_refused():
    with pytest.raises(InputError, match="u\\(k, 0\\) = 0"):
        member_vaf(np.array([0.0, 1.0, 2.0]))


def test_nan_member_is_refused():
    with pytest.raises(InputError, match="NaN"):
        member_vaf(np.array([1.0, np.nan, 2.0]))


# ---------------------------------------------------------------- ensemble average


def test_ratio_of_averages_weights_by_initial_power():
    # Two members with |u(0)| = 1 and 2: <num>/<den> = (c1 + 4 c2) / 5, not (c1 + c2)/2.
    t = np.linspace(0, 10, 101)
    c1, c2 = np.cos(t), np.exp(-0.3 * t)
    u = np.stack([1.0 * c1, 2.0j * c2])
    ens = ensemble_vaf(u)
    np.testing.assert_allclose(ens.mean, (c1 + 4 * c2) / 5, atol=1e-14)
    assert ens.n_members == 2
    assert ens.den_mean == pytest.approx(2.5)
    # delta method by hand: SE^2 = var(N - R D, ddof=1) / (n <D>^2)
    num, den = vaf_parts(u)
    r = num - ens.mean * den[:, None]
    np.testing.assert_allclose(ens.stderr, np.sqrt(r.var(axis=0, ddof=1) / 2) / 2.5, atol=1e-14)
    assert ens.stderr[0] == 0.0  # C(0) = 1 identically


def test_equal_amplitudes_stderr_is_member_spread():
    rng = np.random.default_rng(3)
    t = np.linspace(0, 10, 51)
    n = 30
    xi = rng.standard_normal((n, t.size))
    xi[:, 0] = 0.0
    cm = np.cos(t) + 0.1 * xi
    u = 2.0 * np.exp(1j * rng.uniform(0, 2 * np.pi, n))[:, None] * cm
    for method in ("delta", "spread"):
        ens = ensemble_vaf(u, method=method)
        np.testing.assert_allclose(ens.mean, cm.mean(axis=0), atol=1e-13)
        np.testing.assert_allclose(
            ens.stderr, cm.std(axis=0, ddof=1) / np.sqrt(n), rtol=1e-10, atol=1e-15
        )


def test_delta_stderr_is_honest_for_unequal_amplitudes():
    # Members C_m(t) = c(t) + sigma xi_m(t), amplitudes a_m random: E[R] = c(t) and the delta
    # standard error must match the scatter of R over independent ensembles.
    rng = np.random.default_rng(11)
    t = np.array([0.0, 0.7, 2.0, 5.0])
    c = np.exp(-0.2 * t) * np.cos(t)
    n, sigma, draws = 40, 0.3, 400
    z = np.empty((draws, t.size - 1))
    for d in range(draws):
        a = rng.uniform(0.3, 2.0, n)
        xi = rng.standard_normal((n, t.size))
        xi[:, 0] = 0.0
        u = (a * np.exp(1j * rng.uniform(0, 2 * np.pi, n)))[:, None] * (c + sigma * xi)
        ens = ensemble_vaf(u)
        z[d] = (ens.mean[1:] - c[1:]) / ens.stderr[1:]
    assert 0.85 < z.std() < 1.15
    assert abs(z.mean()) < 0.1


def test_single_member_has_nan_stderr():
    ens = ensemble_vaf(np.exp(-1j * np.linspace(0, 5, 11)))
    assert ens.n_members == 1
    assert np.all(np.isnan(ens.stderr))
    assert ens.mean[0] == 1.0


def test_unknown_stderr_method():
    with pytest.raises(InputError, match="bootstrap"):
        ensemble_vaf(np.ones((2, 3)), method="bootstrap")


# ---------------------------------------------------------------- power spectra, Eq. (6)


def test_dho_spectrum_matches_continuum_lorentzian():
    # |int_0^inf e^{-G t}[cos W t - (G/W) sin W t] e^{I w t} dt|^2
    #   = w^2 / ((W^2 + G^2 - w^2)^2 + 4 G^2 w^2): peak at sqrt(W^2 + G^2), FWHM = 2 G.
    om0, ga, dt = 1.0, 0.3, 0.02
    t = np.arange(0, 80, dt)  # e^{-G T} = 4e-11
    u = dho(t, om0, ga)
    w = np.linspace(0.6, 1.6, 2001)
    sp = power_spectrum(u, dt, omega=w)
    w0sq = om0**2 + ga**2
    exact = w**2 / ((w0sq - w**2) ** 2 + 4 * ga**2 * w**2)
    np.testing.assert_allclose(sp.power, exact, rtol=2e-4)
    w_peak = peak(w, sp.power)
    assert w_peak == pytest.approx(np.sqrt(w0sq), abs=2e-4)
    assert abs(w_peak - om0) > 0.04  # the peak is not at Omega itself
    lo, hi = half_max_points(w, sp.power)
    assert (hi - lo) / 2 == pytest.approx(ga, rel=2e-3)


def test_paper_model_spectrum_matches_analytic():
    # int_0^inf e^{-G t} cos(W t) e^{I w t} dt = s / (s^2 + W^2), s = G - I w.
    om0, ga, dt = 1.5, 0.2, 0.01
    t = np.arange(0, 120, dt)
    u = np.exp(-ga * t) * np.cos(om0 * t)
    w = np.linspace(0.0, 3.0, 301)
    sp = power_spectrum(u, dt, omega=w)
    s = ga - 1j * w
    np.testing.assert_allclose(sp.power, np.abs(s / (s**2 + om0**2)) ** 2, rtol=2e-4, atol=1e-8)


def test_pure_cosine_peak_at_its_frequency():
    dt, om0 = 0.05, 1.1
    t = np.arange(0, 400, dt)
    sp = power_spectrum(np.cos(om0 * t), dt, pad_factor=8)
    assert sp.d_omega == pytest.approx(2 * np.pi / (8 * t.size * dt))
    assert sp.nyquist == pytest.approx(np.pi / dt)
    assert sp.omega[-1] == pytest.approx(sp.nyquist)
    assert abs(sp.omega[np.argmax(sp.power)] - om0) <= sp.d_omega
    assert peak(sp.omega, sp.power) == pytest.approx(om0, abs=0.05 * 2 * np.pi / t[-1])


def test_sign_convention_e_plus_i_omega_t():
    dt = 0.05
    t = np.arange(0, 200, dt)
    sp = power_spectrum(np.exp(-1j * 0.8 * t), dt, pad_factor=4, two_sided=True)
    assert sp.omega.min() < 0 < sp.omega.max()
    assert np.all(np.diff(sp.omega) > 0)
    assert abs(sp.omega[np.argmax(sp.power)] - 0.8) <= sp.d_omega


def test_fft_grid_equals_direct_sum():
    rng = np.random.default_rng(5)
    dt = 0.1
    u = rng.standard_normal((3, 257)) + 1j * rng.standard_normal((3, 257))
    for window in ("none", "half-hann"):
        for rule in ("trapezoid", "rectangle"):
            om, fast = fourier_transform(u, dt, pad_factor=3, window=window, rule=rule)
            _, slow = fourier_transform(u, dt, omega=om, window=window, rule=rule)
            np.testing.assert_allclose(fast, slow, rtol=1e-10, atol=1e-10)


def test_trapezoid_beats_rectangle():
    om0, ga, dt = 1.0, 0.3, 0.05
    t = np.arange(0, 80, dt)
    w = np.linspace(0.5, 1.5, 11)
    exact = w**2 / ((om0**2 + ga**2 - w**2) ** 2 + 4 * ga**2 * w**2)
    err = {}
    for rule in ("trapezoid", "rectangle"):
        sp = power_spectrum(dho(t, om0, ga), dt, omega=w, rule=rule)
        err[rule] = np.max(np.abs(sp.power / exact - 1))
    assert err["trapezoid"] < 1e-3 < err["rectangle"]


def test_half_hann_window_integral():
    # int_0^T cos^2(pi t / 2T) dt = T / 2 at omega = 0.
    dt, n = 0.01, 1001
    sp = power_spectrum(np.ones(n), dt, omega=[0.0], window="half-hann")
    assert np.sqrt(sp.power[0]) == pytest.approx(dt * (n - 1) / 2, rel=1e-9)
    assert sp.window == "half-hann"


def test_member_average_of_spectra():
    dt = 0.1
    t = np.arange(0, 50, dt)
    u = np.stack([np.cos(t), 2 * np.cos(2 * t)])
    avg = power_spectrum(u, dt)
    each = power_spectrum(u, dt, average=False)
    assert each.power.shape == (2, avg.omega.size)
    np.testing.assert_allclose(avg.power, each.power.mean(axis=0))
    assert avg.n_members == 2


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"window": "hamming"}, "hamming"),
        ({"rule": "simpson"}, "simpson"),
        ({"pad_factor": 0}, "pad_factor"),
    ],
)
def test_bad_spectrum_options(kwargs, match):
    with pytest.raises(InputError, match=match):
        power_spectrum(np.ones(8), 0.1, **kwargs)


def test_bad_dt():
    with pytest.raises(InputError, match="dt"):
        power_spectrum(np.ones(8), 0.0)
