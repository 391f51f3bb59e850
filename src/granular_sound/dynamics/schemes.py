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

The implicit trapezoidal rule (Crank-Nicolson, ``dynamics.implicit``) is the Cayley
transform of the first-order generator A = [[0, 1], [-lambda, -beta]]:
y_{p+1} = (1 - h A/2)^{-1} (1 + h A/2) y_p. Its poles are mu = (1 + h s/2) / (1 - h s/2)
for each eigenvalue s = -Gamma +- i Omega of A, so the run is exactly the flow of the
modified generator A' = (2/h) artanh(h A / 2), and a fitted pole s' maps back by
s = (2/h) tanh(s' h / 2). The eigenvectors of A are kept, so the scheme's VAF of one mode
is (s_+ mu_+^p - s_- mu_-^p) / (s_+ - s_-), with the continuous s and the discrete mu.
"""

from __future__ import annotations

import numpy as np

from granular_sound.errors import InputError

SCHEMES = ("verlet", "crank-nicolson")
"""Names of the time-stepping schemes: velocity Verlet with the damping at the predicted
velocity (explicit, ``dynamics.kernels``) and the implicit trapezoidal rule."""


def check_scheme(scheme: str) -> None:
    if scheme not in SCHEMES:
        raise InputError(f"integrator {scheme!r} is not known; accepted: {', '.join(SCHEMES)}")


def _generator_poles(lam: float, beta: float) -> np.ndarray:
    """The eigenvalues s_+, s_- of A = [[0, 1], [-lambda, -beta]] (complex)."""
    disc = np.sqrt(complex(0.25 * beta * beta - lam))
    return np.array([-0.5 * beta + disc, -0.5 * beta - disc])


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


def discrete_rates(h: float, lam: float, beta: float,
                   scheme: str = "verlet") -> tuple[float, float]:
    """(Omega', Gamma') of the mode as the scheme carries it: mu = exp((-Gamma' + i Omega') h).

    Raises InputError when the scheme has no oscillating pair (an overdamped mode, or for
    Verlet h beyond the oscillation range omega h < 2)."""
    check_scheme(scheme)
    if scheme == "crank-nicolson":
        s = _generator_poles(lam, beta)
        roots = (1 + 0.5 * h * s) / (1 - 0.5 * h * s)
    else:
        roots = np.roots(characteristic_coefficients(h, lam, beta))
    pair = roots[roots.imag > 0]
    if len(pair) != 1:
        raise InputError(f"h = {h}, lambda = {lam}, beta = {beta}: the scheme's one-step map "
                         "has no oscillating pair of poles")
    mu = pair[0]
    return float(np.angle(mu) / h), float(-np.log(np.abs(mu)) / h)


def continuous_rates(h, omega_d, gamma_d, scheme: str = "verlet"):
    """The continuous (Omega, Gamma) whose scheme poles are (Omega', Gamma') (the module's
    closed forms; arrays broadcast). NaN where the pair belongs to no mode with
    lambda >= beta^2 / 4 (an overdamped mode has no oscillating pair to map)."""
    check_scheme(scheme)
    h = np.asarray(h, dtype=float)
    if scheme == "crank-nicolson":
        s = (2.0 / h) * np.tanh(0.5 * h * (-np.asarray(gamma_d, dtype=float)
                                           + 1j * np.asarray(omega_d, dtype=float)))
        omega, gamma = np.abs(s.imag), -s.real
        if np.ndim(omega) == 0:
            return float(omega), float(gamma)
        return omega, gamma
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


def scheme_modes(h: float, lam: float, beta: float,
                 scheme: str = "verlet") -> tuple[np.ndarray, np.ndarray]:
    """(mu, coef) with the scheme's VAF of one mode v_p / v_0 = sum_j coef_j mu_j^p (p >= 1;
    complex [2] for Crank-Nicolson, [3] for Verlet, its transient root included). Started
    as the runs are: x_0 = 0, v_0 = 1 (for Verlet vp_0 = 1, a_0 = -beta, so
    w_{-1/2} = 1 + beta h / 2). Eq. (1)'s own VAF is sum over s_+- of
    +-s exp(s t) / (s_+ - s_-): Crank-Nicolson keeps those amplitudes, Verlet's differ by
    O(h^2). InputError for a critically damped mode (Crank-Nicolson's two terms merge)."""
    check_scheme(scheme)
    if scheme == "crank-nicolson":
        s = _generator_poles(lam, beta)
        if abs(s[0] - s[1]) < 1e-12 * max(1.0, abs(s[0])):
            raise InputError(f"lambda = {lam}, beta = {beta}: a critically damped mode")
        return (1 + 0.5 * h * s) / (1 - 0.5 * h * s), np.array([s[0], -s[1]]) / (s[0] - s[1])
    m = one_step_matrix(h, lam, beta)
    mu, vec = np.linalg.eig(m)
    s0 = np.array([0.0, 1.0, 1.0 + 0.5 * h * beta])
    ev = np.array([-0.5 * h * lam, -0.5 * h * beta, 1.0])
    return mu, (ev @ vec) * np.linalg.solve(vec, s0.astype(complex))


def scheme_vaf(h: float, lam: float, beta: float, steps, scheme: str = "verlet") -> np.ndarray:
    """The scheme's normalised VAF v_p / v_0 of one mode at the step numbers ``steps``
    (``scheme_modes``). Exact (eigendecompositions; no stepping), so it costs the same at
    any p."""
    mu, coef = scheme_modes(h, lam, beta, scheme)
    # integer powers: Verlet's mu_3 = 0 (beta = 0) gives 0^0 = 1, 0^p = 0
    powers = np.power.outer(mu, np.asarray(steps).astype(np.int64))
    return np.real(coef @ powers)
