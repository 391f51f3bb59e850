"""Crank-Nicolson VAFs mapped pole by pole back to Eq. (1) (``integrator_map.unmap_vaf``).

Crank-Nicolson keeps every mode's amplitude and moves only its poles (the Cayley transform
of Eq. (1)'s generator), so a record that is a sum of K modes maps back exactly from K
poles; a line of many modes, to the residual's mapping error. The exact VAF of Eq. (1) for
a mode x'' = -lambda x - beta x' started at x = 0, v = 1 is
(s_+ exp(s_+ t) - s_- exp(s_- t)) / (s_+ - s_-), s_+- = -beta/2 +- i sqrt(lambda - beta^2/4).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from granular_sound.analysis.fitting import fit_vaf
from granular_sound.analysis.integrator_map import map_fit, unmap_vaf, vaf_poles
from granular_sound.dynamics.schemes import scheme_vaf
from granular_sound.errors import InputError

CN = "crank-nicolson"


def exact_vaf(t, lam, beta):
    """Eq. (1)'s VAF of one mode (module docstring)."""
    root = np.sqrt(complex(lam - 0.25 * beta * beta))
    sp, sm = -0.5 * beta + 1j * root, -0.5 * beta - 1j * root
    return np.real((sp * np.exp(sp * t) - sm * np.exp(sm * t)) / (sp - sm))


def _records(dt, lam, beta, w, steps):
    """A Crank-Nicolson run's VAF of the weighted modes (each exact, ``scheme_vaf``)."""
    return sum(wi * scheme_vaf(dt, li, bi, steps, CN)
               for li, bi, wi in zip(lam, beta, w, strict=True))


def _eq1(t, lam, beta, w):
    """Eq. (1)'s VAF of the same modes."""
    return sum(wi * exact_vaf(t, li, bi) for li, bi, wi in zip(lam, beta, w, strict=True))


def _line(n_modes, omega0, width, gamma, seed=0):
    """(lam [n], beta [n], weights [n]) of a line of modes: Gaussian in frequency."""
    rng = np.random.default_rng(seed)
    om = omega0 * (1 + width * rng.standard_normal(n_modes))
    g = gamma * (1 + 0.3 * rng.random(n_modes))
    w = rng.random(n_modes)
    return om**2 + g**2, 2 * g, w / w.sum()


@pytest.mark.parametrize("spp, lam, beta", [(12, 0.09, 0.006), (20, 1.0, 0.3),
                                            (8, 0.25, 0.0), (40, 4.0, 0.01)])
def test_one_mode_comes_back_exactly(spp, lam, beta):
    omega = math.sqrt(lam - beta * beta / 4)
    dt = 2 * math.pi / (spp * omega)
    steps = np.arange(int(10 * spp))
    t = steps * dt
    rec = scheme_vaf(dt, lam, beta, steps, CN)
    want = exact_vaf(t, lam, beta)
    assert np.max(np.abs(rec - want)) > 1e-3  # the scheme's own dispersion
    np.testing.assert_allclose(unmap_vaf(t, rec, dt), want, rtol=0, atol=1e-9)


def test_a_sum_of_modes_comes_back_exactly_and_records_every_second_step():
    lam, beta, w = _line(6, 0.4, 0.3, 0.01, seed=1)
    dt, every = 0.7, 2
    steps = np.arange(0, 1200, every)
    t = steps * dt
    rec = _records(dt, lam, beta, w, steps)
    want = _eq1(t, lam, beta, w)
    z, b, r = vaf_poles(rec)
    assert z.size == 12 and np.max(np.abs(r)) < 1e-10  # two poles per mode, nothing left
    np.testing.assert_allclose(unmap_vaf(t, rec, dt), want, rtol=0, atol=1e-9)


@pytest.mark.parametrize("spp", [12, 20])
def test_a_line_of_many_modes_fits_as_eq1_does(spp):
    # 400 modes in a line of relative width 3 %: the fitted Gamma of the mapped records is
    # that of Eq. (1)'s VAF to 1e-5 relative; mapping the one fitted pole (map_fit) leaves
    # the spread line's error, percent-level at these steps
    lam, beta, w = _line(400, 0.3, 0.03, 0.004)
    dt = 2 * math.pi / (spp * 0.3)
    steps = np.arange(int(8 * spp * 0.3 / 0.004 / (2 * math.pi) * 2))
    t = steps * dt
    rec = _records(dt, lam, beta, w, steps)
    want = _eq1(t, lam, beta, w)
    ref = fit_vaf(t, want, model="dho")
    got = fit_vaf(t, unmap_vaf(t, rec, dt), model="dho")
    one_pole = map_fit(fit_vaf(t, rec, model="dho"), t, rec, dt, CN)
    assert ref.ok and got.ok and one_pole.ok
    assert got.omega == pytest.approx(ref.omega, rel=1e-6)
    assert got.gamma == pytest.approx(ref.gamma, rel=1e-5)
    assert abs(one_pole.gamma / ref.gamma - 1) > 100 * abs(got.gamma / ref.gamma - 1)


def test_poles_near_the_step_nyquist_frequency_stay_as_recorded():
    # a mode at Omega' dt = 2.6 rad per step (above MAP_BAND pi) is not mapped: the records
    # come back unchanged there, while the slow mode beside it is mapped
    dt = 1.0
    steps = np.arange(400)
    t = steps * dt
    fast = np.exp(-0.001 * t) * np.cos(2.6 * t)
    slow_rec = scheme_vaf(dt, 0.04, 0.002, steps, CN)
    out = unmap_vaf(t, 0.5 * fast + 0.5 * slow_rec, dt)
    np.testing.assert_allclose(out, 0.5 * fast + 0.5 * exact_vaf(t, 0.04, 0.002), atol=1e-8)


def test_a_record_of_zeros_is_zeros():
    t = np.arange(16) * 0.5
    assert not np.any(unmap_vaf(t, np.zeros(16), 0.5))


@pytest.mark.parametrize("kw, match", [
    (dict(scheme="verlet"), "Crank-Nicolson records only"),
    (dict(scheme="euler"), "euler"),
    (dict(rank=0), "rank = 0"),
    (dict(rank=2.5), "rank = 2.5"),
    (dict(rtol=-1e-3), "rtol = -0.001"),
    (dict(rtol=float("nan")), "rtol = nan"),
    (dict(width=1), "width = 1"),
])
def test_bad_arguments_are_refused(kw, match):
    t = np.arange(64) * 0.5
    c = scheme_vaf(0.5, 0.3, 0.01, np.arange(64), CN)
    with pytest.raises(InputError, match=match):
        unmap_vaf(t, c, 0.5, **kw)


def test_bad_records_are_refused():
    dt = 0.5
    t = np.arange(64) * dt
    c = scheme_vaf(dt, 0.3, 0.01, np.arange(64), CN)
    with pytest.raises(InputError, match="uniform record times from t = 0"):
        unmap_vaf(t + dt, c, dt)
    with pytest.raises(InputError, match="uniform record times from t = 0"):
        unmap_vaf(np.r_[t[:10], t[11:], t[-1] + dt], c, dt)
    with pytest.raises(InputError, match="not whole multiples of dt"):
        unmap_vaf(t * 1.01, c, dt)
    with pytest.raises(InputError, match="got t"):
        unmap_vaf(t[:-1], c, dt)
    bad = c.copy()
    bad[3] = np.nan
    with pytest.raises(InputError, match="not finite"):
        unmap_vaf(t, bad, dt)
    with pytest.raises(InputError, match=">= 8"):
        vaf_poles(c[:5])
