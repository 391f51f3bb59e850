"""Fitted modes mapped from the integrator's discrete dynamics back to Eq. (1).

A run records the dynamics of the time-stepping scheme, not of Eq. (1): a mode of Eq. (1)
with poles -Gamma +- i Omega appears in the records with the scheme's poles
-Gamma' +- i Omega', off by O(dt^2) (``dynamics.schemes``). The map is exact for one mode:

- ``"paper"`` fits (Eq. 7): the fitted pole (Omega', Gamma') is mapped by the closed-form
  inverse ``schemes.continuous_rates``; its covariance by the map's Jacobian.
- ``"dho"`` fits: the model is refitted over the same window as the scheme's own VAF of the
  mode (``schemes.scheme_vaf``: the discrete poles, the amplitude and phase they carry and
  the scheme's transient root), parametrised by the continuous (Omega, Gamma), starting
  from the mapped pole. On data of one mode this returns Omega and Gamma of Eq. (1) to
  round-off, at any stable step.

Both need the record times on the step grid (t = p dt with integer p), which holds for
every run the package writes and for groups of runs that share dt.

Spectra (Eq. 6): the frequency axis is mapped by the undamped form of the same maps
(``frequency_map``): velocity Verlet carries a mode of frequency Omega at Omega' with
sin(Omega' dt/2) = Omega dt/2, Crank-Nicolson at tan(Omega' dt/2) = Omega dt/2; the power
is carried with its density, S(Omega) dOmega = S'(Omega') dOmega' (``map_spectrum``). The
line of an undamped mode lands on Omega exactly; a damped one to O((Gamma dt)^2).

VAFs of Crank-Nicolson runs (``unmap_vaf``): a wave in a disordered packing is a line of
many modes, and mapping its one fitted pole leaves the error of a spread line, ~0.05
(Omega dt)^2 in Gamma (BENCHMARKS 4c). The records are instead written as a sum of
exponentials by the matrix pencil method, C'(t_p) = sum_k b_k z_k^p + r_p (``vaf_poles``),
every pole z_k is mapped by the scheme's own inverse, and the mapped sum plus the
residual r is Eq. (1)'s VAF, fitted as it is. Crank-Nicolson keeps each mode's amplitude
(its eigenvectors are those of Eq. (1)), so a sum of K modes comes back exactly with K
poles; a line of many modes, to the residual's mapping error.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.optimize import least_squares

from granular_sound.analysis.fitting import FitResult
from granular_sound.dynamics.schemes import check_scheme, continuous_rates, scheme_vaf
from granular_sound.errors import InputError

__all__ = ["map_fit", "map_pole", "run_scheme", "step_numbers", "frequency_map",
           "map_spectrum", "vaf_poles", "unmap_vaf", "PENCIL_RANK", "PENCIL_RTOL",
           "PENCIL_WIDTH", "PENCIL_RESIDUAL", "MAP_BAND", "MAX_GROWTH"]

PENCIL_RANK = 32
"""Most exponentials ``vaf_poles`` fits to a VAF."""
PENCIL_RTOL = 1e-6
"""Singular values of the records' Hankel matrix below this fraction of the largest are
noise to ``vaf_poles`` (the rank it keeps). Far below it the extra poles fit round-off
with amplitudes that cancel, and mapping them amplifies the cancellation."""
PENCIL_RESIDUAL = 0.1
"""``unmap_vaf`` accepts a decomposition whose residual is at most this fraction of max |c|
and whose amplitudes sum to at most max |c| / this (larger sums cancel, and their mapping
error with them); else it halves the rank, and below two poles it refuses (the caller maps
the fit instead). The residual stays as recorded, so its size bounds what is not mapped."""
PENCIL_WIDTH = 1024
"""The largest pencil parameter: columns of the Hankel matrix, minus one (half the records
below it)."""
MAX_GROWTH = 1e3
"""A fitted pole that grows by more than this factor over the records (|z|^(n-1)) fits
the residual, not a mode (Eq. (1) has none that grows): ``unmap_vaf`` keeps it as
recorded."""
MAP_BAND = 0.5
"""``unmap_vaf`` maps the poles at |arg z| <= MAP_BAND pi per step (Omega' dt <= pi/2,
Omega dt <= 2); those nearer the step's Nyquist frequency, where the map is steep and a
fitted pole is not a mode, stay as recorded."""


def step_numbers(t: np.ndarray, dt: float, rtol: float = 1e-6) -> np.ndarray:
    """Integer step numbers p of record times t = p dt [n]; InputError off the step grid."""
    if not (math.isfinite(dt) and dt > 0):
        raise InputError(f"time step dt = {dt!r}: must be a finite number > 0")
    x = np.asarray(t, dtype=np.float64) / dt
    p = np.rint(x)
    if np.any(np.abs(x - p) > rtol * np.maximum(1.0, np.abs(x))):
        raise InputError(f"record times are not whole multiples of dt = {dt}: the scheme's "
                         "map needs runs that share one time step")
    return p.astype(np.int64)


def _covariance(fit: FitResult) -> np.ndarray:
    so, sg = fit.omega_err, fit.gamma_err
    return np.array([[so * so, fit.corr * so * sg], [fit.corr * so * sg, sg * sg]])


def _with_errors(fit: FitResult, omega: float, gamma: float, cov: np.ndarray, **kw):
    so, sg = math.sqrt(max(cov[0, 0], 0.0)), math.sqrt(max(cov[1, 1], 0.0))
    corr = float(cov[0, 1] / (so * sg)) if so > 0 and sg > 0 else float("nan")
    return dataclasses.replace(fit, omega=float(omega), gamma=float(gamma), omega_err=so,
                               gamma_err=sg, corr=corr, **kw)


def run_scheme(attrs: dict) -> str | None:
    """The integrator of a run from its attributes: ``scheme``, or for files written before
    that attribute existed the one integrator they could have used (velocity Verlet);
    None for a run that names no integrator of this package (nothing to map)."""
    scheme = str(attrs.get("scheme", ""))
    if not scheme and str(attrs.get("integrator", "")).startswith("velocity Verlet"):
        scheme = "verlet"
    if not scheme:
        return None
    check_scheme(scheme)
    return scheme


def map_pole(fit: FitResult, dt: float, scheme: str = "verlet") -> FitResult:
    """``fit`` with its pole (Omega', Gamma') mapped to Eq. (1)'s by the closed form of the
    scheme, errors through the map's Jacobian; for any model, and for groups whose records
    are not on one step grid. A fit that is not ``ok`` is returned unchanged."""
    check_scheme(scheme)
    return _map_pole(fit, dt, scheme) if fit.ok else fit


def _map_pole(fit: FitResult, dt: float, scheme: str) -> FitResult:
    omega, gamma = continuous_rates(dt, fit.omega, fit.gamma, scheme)
    if not (math.isfinite(omega) and math.isfinite(gamma)):
        return dataclasses.replace(fit, omega=float("nan"), gamma=float("nan"), ok=False,
                                   reason="no continuous mode has the fitted poles")
    # Jacobian of the map by central differences (it is smooth and O(1) near identity)
    jac = np.empty((2, 2))
    for col, (do, dg) in enumerate(((1.0, 0.0), (0.0, 1.0))):
        step = 1e-6 * max(fit.omega, 1e-12)
        hi = continuous_rates(dt, fit.omega + do * step, fit.gamma + dg * step, scheme)
        lo = continuous_rates(dt, fit.omega - do * step, fit.gamma - dg * step, scheme)
        jac[:, col] = (np.array(hi) - np.array(lo)) / (2 * step)
    cov = jac @ _covariance(fit) @ jac.T
    return _with_errors(fit, omega, gamma, cov)


def _refit_dho(fit: FitResult, t: np.ndarray, c: np.ndarray, dt: float,
               scheme: str) -> FitResult:
    start = _map_pole(fit, dt, scheme)
    if not start.ok:
        return start
    sel = (t >= fit.t_min - 1e-9) & (t <= fit.t_max + 1e-9)
    steps = step_numbers(t[sel], dt)
    data = np.asarray(c, dtype=np.float64)[sel]

    def resid(p):
        return scheme_vaf(dt, p[0] * p[0] + p[1] * p[1], 2.0 * p[1], steps, scheme) - data

    sol = least_squares(resid, [start.omega, max(start.gamma, 0.0)], method="trf",
                        bounds=([0.0, 0.0], [np.inf, np.inf]), x_scale="jac",
                        ftol=1e-15, xtol=1e-15, gtol=1e-15, max_nfev=200)
    n = len(data)
    rss = float(np.sum(sol.fun**2))
    jtj = sol.jac.T @ sol.jac
    try:
        cov = np.linalg.inv(jtj) * (rss / max(n - 2, 1))
    except np.linalg.LinAlgError:
        cov = np.full((2, 2), np.nan)
    return _with_errors(fit, sol.x[0], sol.x[1], cov, chi2=rss, rms=math.sqrt(rss / n))


def map_fit(fit: FitResult, t, c, dt: float, scheme: str = "verlet") -> FitResult:
    """``fit`` (a ``FitResult`` of records t [n], C [n] of a run with step dt and
    integrator ``scheme``, see ``schemes.SCHEMES``) with its Omega, Gamma and their errors
    mapped from the scheme to Eq. (1) (see the module).

    A fit that is not ``ok`` is returned unchanged; the window and model stay the same.
    """
    check_scheme(scheme)
    if not fit.ok:
        return fit
    t = np.asarray(t, dtype=np.float64)
    if fit.model == "dho":
        return _refit_dho(fit, t, c, dt, scheme)
    step_numbers(t, dt)  # the pole map needs the step grid too: refuse what is off it
    return _map_pole(fit, dt, scheme)


def _scheme_frequency(omega, dt: float, scheme: str):
    """Omega' (and dOmega'/dOmega) at which the scheme carries an undamped mode Omega [n];
    NaN where it carries none (Verlet: Omega dt > 2)."""
    x = 0.5 * dt * np.asarray(omega, dtype=np.float64)
    if scheme == "crank-nicolson":
        return (2.0 / dt) * np.arctan(x), 1.0 / (1.0 + x * x)
    with np.errstate(invalid="ignore", divide="ignore"):
        inside = x <= 1.0
        xs = np.where(inside, x, np.nan)
        return (2.0 / dt) * np.arcsin(xs), 1.0 / np.sqrt(1.0 - xs * xs)


def frequency_map(omega_d, dt: float, scheme: str = "verlet"):
    """The continuous frequency Omega of Eq. (1) whose undamped mode the scheme carries at
    Omega' = ``omega_d`` (1/t0, arrays broadcast): Verlet (2/dt) sin(Omega' dt/2),
    Crank-Nicolson (2/dt) tan(Omega' dt/2); NaN for Omega' dt >= pi (beyond the step's
    own Nyquist frequency)."""
    check_scheme(scheme)
    y = 0.5 * dt * np.asarray(omega_d, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        y = np.where(y < 0.5 * np.pi, y, np.nan)
    out = (2.0 / dt) * (np.tan(y) if scheme == "crank-nicolson" else np.sin(y))
    return float(out) if np.ndim(out) == 0 else out


def map_spectrum(omega: np.ndarray, power: np.ndarray, dt: float,
                 scheme: str = "verlet") -> np.ndarray:
    """A spectrum S'(Omega') recorded on the uniform grid ``omega`` [n_omega] (1/t0) from a
    run of step ``dt`` of ``scheme``, as S(Omega) = S'(Omega'(Omega)) dOmega'/dOmega on the
    same grid (``power`` [..., n_omega]; linear interpolation in Omega'): the power of every
    line at the frequency of Eq. (1) (see the module), the integral over the band kept. NaN
    where Omega'(Omega) lies beyond the grid."""
    check_scheme(scheme)
    if not (math.isfinite(dt) and dt > 0):
        raise InputError(f"time step dt = {dt!r}: must be a finite number > 0")
    omega = np.asarray(omega, dtype=np.float64)
    power = np.asarray(power, dtype=np.float64)
    w_d, jac = _scheme_frequency(omega, dt, scheme)
    valid = np.isfinite(w_d) & (w_d <= omega[-1] * (1 + 1e-12))
    flat = power.reshape(-1, omega.size)
    out = np.full(flat.shape, np.nan)
    for row in range(flat.shape[0]):
        out[row, valid] = np.interp(w_d[valid], omega, flat[row]) * jac[valid]
    return out.reshape(power.shape)


def vaf_poles(c, rank: int = PENCIL_RANK, rtol: float = PENCIL_RTOL,
              width: int = PENCIL_WIDTH) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The records c [n] (uniform in time) as sum_k b_k z_k^p + r_p, p = 0 .. n-1, by the
    matrix pencil method (Hua & Sarkar 1990): the SVD of the Hankel matrix
    H[i, j] = c[i + j] [(n - L) x (L + 1)], L = min(``width``, n // 2), keeps the K <=
    ``rank`` singular vectors above ``rtol`` times the largest; the z_k are the eigenvalues
    of V0^+ V1 (V without its last / first row), the b_k the least-squares amplitudes over
    all n records. Returns (z [K], b [K], r [n]) (complex; r = c - the sum)."""
    c = np.asarray(c)
    n = c.shape[-1]
    if c.ndim != 1 or n < 8:
        raise InputError(f"records: c must be one series of >= 8 values, got shape {c.shape}")
    if isinstance(rank, bool) or not isinstance(rank, int | np.integer) or rank < 1:
        raise InputError(f"rank = {rank!r}: must be an integer >= 1")
    if not (math.isfinite(rtol) and 0.0 <= rtol < 1.0):
        raise InputError(f"rtol = {rtol!r}: must be a number in [0, 1)")
    if isinstance(width, bool) or not isinstance(width, int | np.integer) or width < 2:
        raise InputError(f"width = {width!r}: must be an integer >= 2")
    if not np.all(np.isfinite(c)):
        raise InputError("records: c holds a value that is not finite")
    y = c.astype(np.complex128)
    if not np.any(y):
        return np.zeros(0, complex), np.zeros(0, complex), y
    w = min(int(width), n // 2)
    hank = np.lib.stride_tricks.sliding_window_view(y, w + 1)
    _, sv, vh = np.linalg.svd(hank, full_matrices=False)
    k = int(min(rank, w - 1, np.count_nonzero(sv > rtol * sv[0])))
    v = vh[:k].conj().T
    z = np.linalg.eigvals(np.linalg.pinv(v[:-1]) @ v[1:])
    basis = np.power.outer(z, np.arange(n)).T  # [n, K]: z_k^p
    b = np.linalg.lstsq(basis, y, rcond=None)[0]
    return z, b, y - basis @ b


def unmap_vaf(t, c, dt: float, scheme: str = "crank-nicolson", *,
              rank: int = PENCIL_RANK, rtol: float = PENCIL_RTOL,
              width: int = PENCIL_WIDTH) -> np.ndarray:
    """Eq. (1)'s VAF [n] at the record times t [n] (uniform from t = 0, on the step grid
    of a run of step ``dt``; records every ``e`` steps) from the run's VAF c [n] (see the
    module): C = c + sum_k b_k (exp(s_k t) - z_k^p) over the poles z_k of ``vaf_poles``
    whose per-step root w_k = z_k^(1/e) has |arg w_k| <= MAP_BAND pi and that do not grow
    (``MAX_GROWTH``), mapped by the inverse Cayley transform s = (2/dt) (w - 1) / (w + 1).
    Real for real records. Crank-Nicolson only: velocity Verlet carries each mode with
    amplitudes off by O(dt^2) and a transient root, which a pole map does not restore (its
    fits are mapped by ``map_fit``), and its map of a pole is not analytic in the pole: a
    fitted pole standing for a spread line of modes would map with the wrong width
    (0.37 (Omega dt)^2 of Gamma, ``dynamics.simulation.VERLET_GAMMA_ERROR``), whereas
    Crank-Nicolson's Cayley map moves every mode of a cluster alike. The rank is halved
    until the decomposition passes ``PENCIL_RESIDUAL``; InputError if none does."""
    check_scheme(scheme)
    if scheme != "crank-nicolson":
        raise InputError(f"integrator {scheme!r}: unmap_vaf maps Crank-Nicolson records "
                         "only (map Verlet's fits with map_fit)")
    t = np.asarray(t, dtype=np.float64)
    c = np.asarray(c)
    if t.ndim != 1 or c.shape != t.shape or t.size < 8:
        raise InputError(f"records: t [n >= 8] and c [n], got t {t.shape}, c {c.shape}")
    p = step_numbers(t, dt)
    every = int(p[1] - p[0])
    if p[0] != 0 or every < 1 or np.any(np.diff(p) != every):
        raise InputError("records: unmap_vaf needs uniform record times from t = 0")
    scale = float(np.max(np.abs(c)))
    if scale == 0.0:
        return np.zeros_like(c)
    k = rank
    while True:
        z, b, r = vaf_poles(c, k, rtol, width)
        if (np.max(np.abs(r)) <= PENCIL_RESIDUAL * scale
                and np.sum(np.abs(b)) <= scale / PENCIL_RESIDUAL):
            break
        if k <= 2:
            raise InputError("records: no sum of exponentials fits this VAF to "
                             f"{PENCIL_RESIDUAL:g} of its size (map its fit instead)")
        k = max(2, min(k, z.size) // 2)
    step_z = z ** (1.0 / every)  # principal root: |arg| <= pi / every
    with np.errstate(over="ignore"):
        grows = np.abs(z) ** (t.size - 1) > MAX_GROWTH
    mapped = (np.abs(np.angle(step_z)) <= MAP_BAND * np.pi) & ~grows
    s = (2.0 / dt) * (step_z[mapped] - 1.0) / (step_z[mapped] + 1.0)
    q = np.arange(t.size)
    out = c.astype(np.complex128) + (np.exp(np.outer(t, s))
                                     - np.power.outer(z[mapped], q).T) @ b[mapped]
    return out if np.iscomplexobj(c) else out.real
