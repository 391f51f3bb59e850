"""Tests of granular_sound.fitting: VAF fits (Eq. 7 and exact DHO), IR limit (Eq. 8)."""

import math

import numpy as np
import pytest

from granular_sound.analysis.fitting import (
    fit_vaf,
    gamma_over_omega3,
    ioffe_regel,
    ir_ratio,
    phase_speed,
    power_law_exponent,
    vaf_model,
)
from granular_sound.errors import InputError

T = np.arange(0.0, 200.0, 0.1)


def dho_exact(t, omega, gamma):
    """Velocity of m x'' = -lam x - beta x' from x = 0, x' = 1 (m = 1), by the eigenvalues."""
    lam, beta = omega**2 + gamma**2, 2 * gamma
    r = np.roots([1.0, beta, lam])  # x = sum c_i e^{r_i t}, x(0) = 0, x'(0) = 1
    c1 = 1.0 / (r[0] - r[1])
    return (c1 * (r[0] * np.exp(r[0] * t) - r[1] * np.exp(r[1] * t))).real


def test_dho_model_is_exact_oscillator_velocity():
    np.testing.assert_allclose(vaf_model(T, 0.7, 0.2, "dho"), dho_exact(T, 0.7, 0.2), atol=1e-12)


@pytest.mark.parametrize("ratio", [0.01, 0.1, 0.3, 0.6])
def test_dho_model_recovers_exact_dho(ratio):
    om, ga = 1.3, 1.3 * ratio
    res = fit_vaf(T, dho_exact(T, om, ga), model="dho")
    assert res.ok, res.reason
    assert res.omega == pytest.approx(om, rel=1e-6)
    assert res.gamma == pytest.approx(ga, rel=1e-6)
    assert res.rms < 1e-9
    assert res.model == "dho"


def test_paper_model_recovers_its_own_curve():
    res = fit_vaf(T, vaf_model(T, 0.9, 0.05), model="paper")
    assert res.ok, res.reason
    assert res.omega == pytest.approx(0.9, rel=1e-8)
    assert res.gamma == pytest.approx(0.05, rel=1e-8)


def test_paper_model_bias_on_dho_grows_with_damping():
    ratios = [0.02, 0.05, 0.1, 0.2, 0.3]
    bias = []
    for r in ratios:
        res = fit_vaf(T, dho_exact(T, 1.0, r), model="paper")
        assert res.ok, res.reason
        bias.append(abs(res.omega - 1.0))
    assert np.all(np.diff(bias) > 0)
    assert bias[0] < 1e-3
    assert bias[-1] > 0.05  # O(Gamma/Omega) at the IR limit, as docs/PHYSICS.md warns


def test_default_window_ends_at_five_percent_envelope():
    ga = 0.1
    res = fit_vaf(T, vaf_model(T, 1.0, ga, "dho"), model="dho")
    assert res.t_min == 0.0
    assert res.t_max == pytest.approx(math.log(20) / ga, rel=1e-6)
    assert res.n_points == np.count_nonzero(T <= res.t_max + 1e-9)
    # a slowly decaying curve is fit to the recorded end
    res = fit_vaf(T, vaf_model(T, 1.0, 0.001, "dho"), model="dho")
    assert res.t_max == pytest.approx(T[-1])
    assert res.n_points == T.size


def test_user_window_is_used():
    res = fit_vaf(T, vaf_model(T, 1.0, 0.1), t_min=1.05, t_max=20.0)
    assert (res.t_min, res.t_max) == (1.05, 20.0)
    assert res.n_points == np.count_nonzero((T >= 1.05 - 1e-9) & (T <= 20.0 + 1e-9))
    assert res.omega == pytest.approx(1.0, rel=1e-8)


def test_noisy_fit_within_reported_errors():
    rng = np.random.default_rng(0)
    c = vaf_model(T, 1.0, 0.1) + 0.02 * rng.standard_normal(T.size)
    res = fit_vaf(T, c)
    assert res.ok, res.reason
    assert abs(res.omega - 1.0) < 4 * res.omega_err
    assert abs(res.gamma - 0.1) < 4 * res.gamma_err
    assert 0 < res.omega_err < 0.01
    assert res.rms == pytest.approx(0.02, rel=0.15)
    assert res.chi2 == pytest.approx(res.rms**2 * res.n_points)


def _z_scores(draws, model, seed, **kw):
    rng = np.random.default_rng(seed)
    om, ga, sigma = 1.0, 0.1, 0.02
    clean = vaf_model(T, om, ga, model)
    z = []
    for _ in range(draws):
        res = fit_vaf(T, clean + sigma * rng.standard_normal(T.size), model=model, **kw)
        assert res.ok, res.reason
        z.append(((res.omega - om) / res.omega_err, (res.gamma - ga) / res.gamma_err))
    return np.array(z)


def test_errors_are_honest_over_noise_draws():
    z = _z_scores(200, "paper", seed=1)
    assert np.all((0.8 < z.std(axis=0)) & (z.std(axis=0) < 1.25))
    assert np.all(np.abs(z.mean(axis=0)) < 0.25)


@pytest.mark.validate
@pytest.mark.parametrize("model", ["paper", "dho"])
@pytest.mark.parametrize("kw", [{}, {"t_max": 30.0}])
def test_errors_are_honest_validate(model, kw):
    z = _z_scores(2000, model, seed=2, **kw)
    assert np.all((0.92 < z.std(axis=0)) & (z.std(axis=0) < 1.08))
    assert np.all(np.abs(z.mean(axis=0)) < 0.08)


@pytest.mark.parametrize("model", ["paper", "dho"])
def test_pure_decay_is_not_ok(model):
    res = fit_vaf(T, np.exp(-T / 5.0), model=model)
    assert not res.ok
    assert "no oscillation" in res.reason


@pytest.mark.parametrize("model", ["paper", "dho"])
def test_overdamped_oscillator_is_not_ok(model):
    ga, kappa = 2.0, math.sqrt(3.0)  # lambda = 1, Gamma = 2 > sqrt(lambda): overdamped
    c = np.exp(-ga * T) * (np.cosh(kappa * T) - ga / kappa * np.sinh(kappa * T))
    res = fit_vaf(T, c, model=model)
    assert not res.ok
    assert "overdamped" in res.reason or "hit bound" in res.reason


def test_undamped_cosine_hits_gamma_bound():
    res = fit_vaf(T, np.cos(0.5 * T))
    assert not res.ok
    assert "hit bound: Gamma" in res.reason
    assert res.omega == pytest.approx(0.5, rel=1e-8)  # the number is still there, flagged


def test_window_not_converged_is_flagged():
    res = fit_vaf(T, vaf_model(T, 1.0, 0.01), max_window_iter=2)
    assert not res.ok
    assert "did not converge" in res.reason
    assert res.n_points == np.count_nonzero(T <= res.t_max + 1e-9)  # window of the last fit
    assert res.t_max < 100.0


def test_too_few_points():
    t = np.arange(0.0, 6.0, 1.0)
    res = fit_vaf(t, np.cos(t))
    assert not res.ok
    assert "too few points" in res.reason
    assert math.isnan(res.omega)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"t_max": 500.0}, "t_max = 500"),
        ({"t_min": -1.0}, "t_min = -1"),
        ({"t_min": 10.0, "t_max": 5.0}, "t_min = 10"),
        ({"model": "lorentz"}, "lorentz"),
        ({"envelope_fraction": 1.5}, "envelope_fraction"),
    ],
)
def test_bad_fit_input(kw, match):
    with pytest.raises(InputError, match=match):
        fit_vaf(T, np.cos(T), **kw)


def test_result_dict_and_ratio():
    res = fit_vaf(T, vaf_model(T, 1.0, 0.1))
    d = res.as_dict()
    for key in (
        "omega",
        "gamma",
        "omega_err",
        "gamma_err",
        "chi2",
        "rms",
        "n_points",
        "t_min",
        "t_max",
        "model",
        "ok",
        "reason",
        "ir_ratio",
    ):
        assert key in d
    assert d["ir_ratio"] == pytest.approx(math.pi * 0.1, rel=1e-8)


# ---------------------------------------------------------------- derived quantities


def test_derived_quantities():
    assert ir_ratio(2.0, 0.5) == pytest.approx(math.pi / 4)
    np.testing.assert_allclose(phase_speed([0.5, 2.0], [1.0, 1.0]), [2.0, 0.5])
    assert gamma_over_omega3(0.5, 0.25) == pytest.approx(2.0)


def test_ioffe_regel_bracketed_linear_is_exact():
    # Omega = 2k, Gamma = k^2 / pi: pi Gamma / Omega = k / 2, crossing 1 at k = 2 (Omega = 4).
    k = np.array([3.0, 0.5, 1.0, 1.5, 2.5])  # unsorted on purpose
    ir = ioffe_regel(k, 2 * k, k**2 / np.pi)
    assert ir.bracketed
    assert (ir.k_lo, ir.k_hi) == (1.5, 2.5)
    assert ir.k_ir == pytest.approx(2.0, rel=1e-12)
    assert ir.omega_ir == pytest.approx(4.0, rel=1e-12)
    assert ir.ratio_lo < 1 <= ir.ratio_hi
    assert ir.reason == ""


def test_ioffe_regel_nonlinear_interpolation_by_hand():
    # ratio r = k^2: crossing between k = 0.8 (0.64) and 1.2 (1.44), linear in k.
    k = np.array([0.4, 0.8, 1.2, 1.6])
    om = 1.0 + k**2
    ga = k**2 * om / np.pi
    ir = ioffe_regel(k, om, ga)
    frac = (1 - 0.64) / (1.44 - 0.64)
    assert ir.k_ir == pytest.approx(0.8 + 0.4 * frac, rel=1e-12)
    assert ir.omega_ir == pytest.approx(om[1] + frac * (om[2] - om[1]), rel=1e-12)


def test_ioffe_regel_not_bracketed():
    k = np.array([0.5, 1.0, 1.5])
    below = ioffe_regel(k, k, 0.1 * k / np.pi)  # ratio 0.1
    assert not below.bracketed
    assert math.isnan(below.k_ir) and math.isnan(below.omega_ir)
    assert below.k_lo == 1.5 and math.isnan(below.k_hi)
    assert "above the largest k" in below.reason
    above = ioffe_regel(k, k, 2.0 * k / np.pi)  # ratio 2
    assert not above.bracketed and math.isnan(above.k_ir)
    assert above.k_hi == 0.5
    assert "below the smallest k" in above.reason


def test_ioffe_regel_uses_only_ok_points():
    k = np.array([0.5, 1.0, 1.5, 2.0])
    om = 2 * k
    ga = k**2 / np.pi  # ratio k / 2: crossing at k = 2 exactly (r_hi = 1)
    ir = ioffe_regel(k, om, ga, ok=[True, True, True, True])
    assert ir.bracketed and ir.k_ir == pytest.approx(2.0)
    ir = ioffe_regel(k, om, ga, ok=[True, True, True, False])
    assert not ir.bracketed and ir.k_lo == 1.5


def test_power_law_exponent():
    om = np.geomspace(1e-3, 1e3, 61)
    pl = power_law_exponent(om, 0.3 * om**2)
    assert pl.ok and pl.n_points == 61
    assert pl.exponent == pytest.approx(2.0, abs=1e-12)
    assert pl.prefactor == pytest.approx(0.3, rel=1e-10)
    cross = om**2 + om**3  # ~Omega^2 at low, ~Omega^3 at high Omega
    assert power_law_exponent(om, cross, omega_max=2e-3).exponent == pytest.approx(2, abs=0.01)
    high = power_law_exponent(om, cross, omega_min=100.0)
    assert high.exponent == pytest.approx(3, abs=0.01)
    assert high.omega_min >= 100.0
    assert np.isfinite(high.exponent_err)
    few = power_law_exponent(om, cross, omega_min=2e3)
    assert not few.ok and "too few points" in few.reason
