"""The integrator acting on one damped mode: its exact one-step map, poles and inverse.

The package integrates Eq. (1) by velocity Verlet with the damping force at the predicted
velocity (``INTEGRATOR`` in ``dynamics.simulation``). On one normal mode
x'' = -lambda x - beta x' (lambda = e.D e, beta = e.B e for a unit mode e; m = 1) a step of
length h maps the state s_p = (x_p, vp_p, w_{p-1/2}) linearly,

    a_p         = -lambda x_p - beta vp_p
    w_{p+1/2}   = w_{p-1/2} + h a_p
    x_{p+1}     = x_p + h w_{p+1/2}
    vp_{p+1}    = w_{p+1/2} + h/2 a_p

and the recorded velocity is v_p = w_{p-1/2} + h/2 a_p. The one-step matrix M(h) has the
characteristic polynomial

    mu^3 + (h^2 lambda + 3 beta h / 2 - 2) mu^2 + (1 - 2 beta h) mu + beta h / 2 = 0,

whose roots are a complex pair mu = exp((-Gamma' +- i Omega') h), the mode as the scheme
carries it, and a real root mu_3 = -beta h / (2 |mu|^2), a numerical transient that decays
by |mu_3| per step (the predicted velocity's memory; mu_3 = 0 at beta = 0). The exact
continuous mode has -Gamma +- i Omega with Gamma = beta/2, Omega = sqrt(lambda - beta^2/4).

Inverting the polynomial's coefficients for a given pair (r = exp(-Gamma' h),
theta = Omega' h) gives lambda and beta in closed form (``continuous_rates``):

    beta   = (1 - r^2) / (h (2 - cos(theta) / r))
    lambda = (2 - 2 r cos(theta) - 3 beta h / 2 + beta h / (2 r^2)) / h^2

so a fitted pole of a run maps back to the continuous one exactly for a single mode; the
error of the raw pole is O(h^2): at eps = 0, sin(Omega' h / 2) = Omega h / 2.
"""

from __future__ import annotations

import numpy as np

from granular_sound.errors import InputError


def one_step_matrix(h: float, lam: float, beta: float) -> np.ndarray:
    """M [3, 3] with s_{p+1} = M s_p for s = (x_p, vp_p, w_{p-1/2}) (see the module)."""
    a = np.array([-lam, -beta, 0.0])
    w = np.array([0.0, 0.0, 1.0]) + h * a
    x = np.array([1.0, 0.0, 0.0]) + h * w
    vp = w + 0.5 * h * a
    return np.array([x, vp, w])


def characteristic_coefficients(h: float, lam: float, beta: float) -> np.ndarray:
    """[1, c2, c1, c0] of det(mu I - M) = mu^3 + c2 mu^2 + c1 mu + c0 (np.roots order)."""
    return np.array([1.0, h * h * lam + 1.5 * beta * h - 2.0, 1.0 - 2.0 * beta * h,
                     0.5 * beta * h])


def discrete_rates(h: float, lam: float, beta: float) -> tuple[float, float]:
    """(Omega', Gamma') of the mode as the scheme carries it: mu = exp((-Gamma' + i Omega') h).

    Raises InputError when the scheme has no oscillating pair (an overdamped mode, or h
    beyond the oscillation range omega h < 2)."""
    roots = np.roots(characteristic_coefficients(h, lam, beta))
    pair = roots[roots.imag > 0]
    if len(pair) != 1:
        raise InputError(f"h = {h}, lambda = {lam}, beta = {beta}: the scheme's one-step map "
                         "has no oscillating pair of poles")
    mu = pair[0]
    return float(np.angle(mu) / h), float(-np.log(np.abs(mu)) / h)


def continuous_rates(h, omega_d, gamma_d):
    """The continuous (Omega, Gamma) whose scheme poles are (Omega', Gamma') (the module's
    closed form; arrays broadcast). NaN where the pair belongs to no mode with
    lambda >= beta^2 / 4 (an overdamped mode has no oscillating pair to map)."""
    h = np.asarray(h, dtype=float)
    r = np.exp(-np.asarray(gamma_d, dtype=float) * h)
    cos_t = np.cos(np.asarray(omega_d, dtype=float) * h)
    beta = (1.0 - r * r) / (h * (2.0 - cos_t / r))
    lam = (2.0 - 2.0 * r * cos_t - 1.5 * beta * h + 0.5 * beta * h / (r * r)) / (h * h)
    disc = lam - 0.25 * beta * beta
    with np.errstate(invalid="ignore"):
        omega = np.where(disc >= 0, np.sqrt(np.maximum(disc, 0.0)), np.nan)
    gamma = np.where(disc >= 0, 0.5 * beta, np.nan)
    if omega.ndim == 0:
        return float(omega), float(gamma)
    return omega, gamma


def scheme_vaf(h: float, lam: float, beta: float, steps) -> np.ndarray:
    """The scheme's normalised VAF v_p / v_0 of one mode at the step numbers ``steps``.

    Starts as the runs do: x_0 = 0, v_0 = vp_0 = 1, a_0 = -beta, so w_{-1/2} = 1 + beta h / 2.
    Exact (an eigendecomposition of M; no stepping), so it costs the same at any p.
    """
    steps = np.asarray(steps)
    m = one_step_matrix(h, lam, beta)
    mu, vec = np.linalg.eig(m)
    s0 = np.array([0.0, 1.0, 1.0 + 0.5 * h * beta])
    ev = np.array([-0.5 * h * lam, -0.5 * h * beta, 1.0])
    coef = (ev @ vec) * np.linalg.solve(vec, s0.astype(complex))
    # integer powers: mu_3 = 0 (beta = 0) gives 0^0 = 1, 0^p = 0
    powers = np.power.outer(mu, steps.astype(np.int64))
    return np.real(coef @ powers)
