"""Velocity autocorrelation functions and power spectra of standing waves (paper Sec. III A).

The paper's Fourier transform of the disk velocities,
u_dot(k, t) = sum_i u_dot_i(t) e^{-I k.r_i(t)}, is split into its longitudinal part
u_L = u_dot . k_hat and transverse part u_T = u_dot . t_hat.
One run *member* is one recorded complex series u_a(k, t_n) (one packing, one direction of k).

- Eq. (5), one member: C_a(k, t) = Re[u_a(k, t) conj(u_a(k, 0))] / |u_a(k, 0)|^2.
  Because the velocities are real, u_dot(-k, 0) = conj(u_dot(k, 0)), so the paper's
  u_a(k, t) . u_a(-k, 0) is u_a(k, t) conj(u_a(k, 0)); its real part is taken because the
  ensemble average of the imaginary part vanishes by the k -> -k symmetry.
- Eq. (5), ensemble: the *ratio of averages* <num>/<den> over members (samples x equivalent
  directions of k), with its standard error (see :func:`ensemble_vaf`).
- Eq. (6): S_a(k, omega) = < |int_0^inf u_a(k, t) e^{I omega t} dt|^2 >, evaluated as a
  one-sided discrete time Fourier transform of the recorded samples (see :func:`power_spectrum`).

Equation numbers follow the paper's LaTeX source, Sec. III: Eq. (5) = eq:VAF, (6) =
eq:spectrum, (7) = eq:damped, (8) = eq:fit_limit (docs/FORMATS.md calls the VAF "Eq. (6)").

Units: t in t0, omega in 1/t0, u_a in d0/t0 (summed over disks), S_a in (d0/t0)^2 t0^2.
Arrays: members along the first axis and time along the last, ``u[n_members, n_time]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from granular_sound.errors import InputError

__all__ = [
    "VAFEnsemble",
    "PowerSpectrum",
    "vaf_parts",
    "member_vaf",
    "ensemble_vaf",
    "fourier_transform",
    "power_spectrum",
    "SPECTRUM_WINDOWS",
    "SPECTRUM_RULES",
    "STDERR_METHODS",
]

SPECTRUM_WINDOWS = ("none", "half-hann")
SPECTRUM_RULES = ("trapezoid", "rectangle")
STDERR_METHODS = ("delta", "spread")


def _as_members(u) -> np.ndarray:
    """Return ``u`` as a complex array ``[n_members, n_time]`` (a 1-D series is one member)."""
    arr = np.asarray(u)
    if arr.ndim == 1:
        arr = arr[np.newaxis, :]
    if arr.ndim != 2:
        raise InputError(
            f"u must have shape [n_time] or [n_members, n_time], got shape {arr.shape}"
        )
    if arr.shape[1] < 1 or arr.shape[0] < 1:
        raise InputError(f"u must hold at least one member and one time, got shape {arr.shape}")
    arr = arr.astype(np.complex128, copy=False)
    if not np.all(np.isfinite(arr)):
        raise InputError("u contains NaN or infinite values; accepted: finite numbers only")
    return arr


def vaf_parts(u) -> tuple[np.ndarray, np.ndarray]:
    """Numerator and denominator of Eq. (5) for each member.

    Parameters
    ----------
    u : complex array ``[n_members, n_time]`` (or ``[n_time]``), u_a(k, t_n) in d0/t0.

    Returns
    -------
    num : ``[n_members, n_time]``, Re[u_a(k, t) conj(u_a(k, 0))]  ((d0/t0)^2)
    den : ``[n_members]``, |u_a(k, 0)|^2  ((d0/t0)^2)
    """
    arr = _as_members(u)
    u0 = arr[:, 0]
    num = (arr * np.conj(u0)[:, np.newaxis]).real
    # NOTE: the same product as num[:, 0], so that C(0) = 1 exactly (not abs(u0)**2).
    den = num[:, 0].copy()
    if np.any(den <= 0.0):
        bad = int(np.flatnonzero(den <= 0.0)[0])
        raise InputError(
            f"member {bad} has u(k, 0) = 0, so its VAF cannot be normalised; "
            "accepted: members with a nonzero initial amplitude"
        )
    return num, den


def member_vaf(u) -> np.ndarray:
    """Normalised VAF of each member, Eq. (5) without the average.

    C_a(k, t) = Re[u_a(k, t) conj(u_a(k, 0))] / |u_a(k, 0)|^2, so C_a(k, 0) = 1.

    Parameters
    ----------
    u : complex array ``[n_time]`` or ``[n_members, n_time]``.

    Returns
    -------
    Real array of the same shape as ``u`` (dimensionless).
    """
    one = np.ndim(u) == 1
    num, den = vaf_parts(u)
    c = num / den[:, np.newaxis]
    return c[0] if one else c


@dataclass(frozen=True)
class VAFEnsemble:
    """Ensemble-averaged VAF of Eq. (5).

    Attributes
    ----------
    mean : ``[n_time]``, <Re[u(t) conj(u(0))]> / <|u(0)|^2> (dimensionless; mean[0] == 1).
    stderr : ``[n_time]``, standard error of ``mean`` (NaN when n_members < 2).
    n_members : number of members averaged.
    den_mean : <|u(0)|^2> in (d0/t0)^2, the normalisation (useful to normalise spectra).
    method : how ``stderr`` was computed, "delta" or "spread".
    """

    mean: np.ndarray
    stderr: np.ndarray
    n_members: int
    den_mean: float
    method: str


def ensemble_vaf(u, *, method: str = "delta") -> VAFEnsemble:
    """Ensemble average of Eq. (5) over members, as a ratio of averages, with its error.

    R(t) = <N_m(t)> / <D_m>,  N_m(t) = Re[u_m(t) conj(u_m(0))],  D_m = |u_m(0)|^2,
    where <.> is the plain mean over the ``n`` members (samples x equivalent k directions).

    Standard error, ``method``:

    - ``"delta"`` (default): first-order delta method for a ratio of means,
      SE[R](t)^2 = Var_m[N_m(t) - R(t) D_m] / (n <D>^2), with the sample variance (ddof=1).
      This is exact to leading order in 1/n for unequal member amplitudes, and gives
      SE = 0 at t = 0 where R(0) = 1 identically.
    - ``"spread"``: std (ddof=1) of the per-member normalised VAFs N_m/D_m, over sqrt(n).
      Equal to "delta" when all members have the same |u(0)|.

    Both are NaN for a single member. Members are assumed independent; the members of one
    run (different directions on one packing) are treated as such too.

    Parameters
    ----------
    u : complex array ``[n_members, n_time]``, u_a(k, t_n) in d0/t0.
    method : "delta" or "spread".
    """
    if method not in STDERR_METHODS:
        raise InputError(f"stderr method {method!r} is not known; accepted: {STDERR_METHODS}")
    num, den = vaf_parts(u)
    n = num.shape[0]
    den_mean = float(den.mean())
    mean = num.mean(axis=0) / den_mean
    if n < 2:
        stderr = np.full_like(mean, np.nan)
    elif method == "delta":
        resid = num - mean[np.newaxis, :] * den[:, np.newaxis]
        stderr = np.sqrt(resid.var(axis=0, ddof=1) / n) / den_mean
    else:
        c = num / den[:, np.newaxis]
        stderr = c.std(axis=0, ddof=1) / np.sqrt(n)
    return VAFEnsemble(mean=mean, stderr=stderr, n_members=n, den_mean=den_mean, method=method)


@dataclass(frozen=True)
class PowerSpectrum:
    """Power spectrum of Eq. (6) on a frequency grid.

    Attributes
    ----------
    omega : ``[n_omega]``, angular frequencies (1/t0), increasing.
    power : ``[n_omega]`` member average <|u~(omega)|^2> ((d0/t0)^2 t0^2), or
        ``[n_members, n_omega]`` when not averaged.
    d_omega : grid spacing 2 pi / (n_fft dt) of the FFT grid (1/t0); for a user grid, the
        resolution 2 pi / (n_fft dt) of the transform it samples.
    nyquist : pi / dt (1/t0), the highest frequency the sampling resolves.
    dt : sampling interval (t0).
    n_time : recorded samples used; ``n_fft``: transform length after zero padding.
    pad_factor : n_fft / n_time as requested (n_fft = pad_factor * n_time).
    window : taper applied before the transform ("none" or "half-hann").
    rule : quadrature weights, "trapezoid" or "rectangle".
    n_members : number of members averaged.
    """

    omega: np.ndarray
    power: np.ndarray
    d_omega: float
    nyquist: float
    dt: float
    n_time: int
    n_fft: int
    pad_factor: int
    window: str
    rule: str
    n_members: int


def _weights(n_time: int, rule: str, window: str) -> np.ndarray:
    """Quadrature weights times taper, ``[n_time]``."""
    if rule not in SPECTRUM_RULES:
        raise InputError(f"quadrature rule {rule!r} is not known; accepted: {SPECTRUM_RULES}")
    if window not in SPECTRUM_WINDOWS:
        raise InputError(f"window {window!r} is not known; accepted: {SPECTRUM_WINDOWS}")
    w = np.ones(n_time)
    if rule == "trapezoid" and n_time > 1:
        w[0] = w[-1] = 0.5
    if window == "half-hann" and n_time > 1:
        # NOTE: one-sided taper, 1 at t = 0 and 0 at the record end: a symmetric window would
        # suppress the t = 0 part of a one-sided transform, where the signal is largest.
        w *= 0.5 * (1.0 + np.cos(np.pi * np.arange(n_time) / (n_time - 1)))
    return w


def fourier_transform(
    u,
    dt: float,
    *,
    omega=None,
    pad_factor: int = 1,
    window: str = "none",
    rule: str = "trapezoid",
    two_sided: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """One-sided time Fourier transform u~(omega) = int_0^T u(t) e^{I omega t} dt (Eq. 6).

    The integral over the record t_n = n dt, n = 0..n_time-1, is the quadrature sum
    dt * sum_n w_n u(t_n) e^{I omega t_n} (trapezoid: w_0 = w_{N-1} = 1/2; rectangle: w_n = 1),
    optionally times a one-sided taper. The record is assumed to start at t = 0 (an offset
    t_0 only changes the phase, not |u~|^2). Note the sign: e^{+I omega t}, so u = e^{-I W t}
    peaks at omega = +W.

    Parameters
    ----------
    u : complex array ``[n_time]`` or ``[n_members, n_time]`` (d0/t0).
    dt : sampling interval (t0), > 0.
    omega : optional 1-D array of frequencies (1/t0) at which to evaluate the sum directly
        (O(n_omega n_time), the naive reference). Default: the FFT grid
        omega_j = 2 pi j / (n_fft dt), n_fft = pad_factor * n_time (zero padding).
    pad_factor : integer >= 1, zero padding of the FFT.
    window : "none" or "half-hann" (w(t) = cos^2(pi t / 2T)).
    rule : "trapezoid" or "rectangle".
    two_sided : FFT grid only; if True return -nyquist <= omega < nyquist, else 0..nyquist.

    Returns
    -------
    omega : ``[n_omega]`` (1/t0); u_tilde : ``[n_members, n_omega]`` complex (d0/t0 * t0).
    """
    arr = _as_members(u)
    dt = float(dt)
    if not (np.isfinite(dt) and dt > 0.0):
        raise InputError(f"dt = {dt!r} is not accepted; accepted: a finite number > 0")
    if int(pad_factor) != pad_factor or pad_factor < 1:
        raise InputError(f"pad_factor = {pad_factor!r} is not accepted; accepted: an integer >= 1")
    pad_factor = int(pad_factor)
    n_time = arr.shape[1]
    x = arr * _weights(n_time, rule, window)[np.newaxis, :]
    if omega is not None:
        om = np.asarray(omega, dtype=np.float64).ravel()
        if not np.all(np.isfinite(om)):
            raise InputError("omega contains NaN or infinite values; accepted: finite numbers")
        t = dt * np.arange(n_time)
        out = np.empty((arr.shape[0], om.size), dtype=np.complex128)
        chunk = max(1, int(2**22 // max(n_time, 1)))
        for s in range(0, om.size, chunk):
            phase = np.exp(1j * np.outer(t, om[s : s + chunk]))
            out[:, s : s + chunk] = dt * (x @ phase)
        return om, out
    n_fft = pad_factor * n_time
    # sum_n x_n e^{+2 pi I j n / M} = M * ifft(x)[j]
    full = dt * n_fft * np.fft.ifft(x, n=n_fft, axis=1)
    freq = 2.0 * np.pi * np.fft.fftfreq(n_fft, d=dt)
    if two_sided:
        order = np.argsort(freq, kind="stable")
        return freq[order], full[:, order]
    n_pos = n_fft // 2 + 1
    om = 2.0 * np.pi * np.arange(n_pos) / (n_fft * dt)
    return om, full[:, :n_pos]


def power_spectrum(
    u,
    dt: float,
    *,
    omega=None,
    pad_factor: int = 1,
    window: str = "none",
    rule: str = "trapezoid",
    two_sided: bool = False,
    average: bool = True,
) -> PowerSpectrum:
    """Power spectrum S_a(k, omega) = <|int_0^inf u_a(k, t) e^{I omega t} dt|^2> (Eq. 6).

    The average <.> is the plain mean over members (first axis). The infinite integral is
    approximated by the recorded window [0, T]; see :func:`fourier_transform` for the
    quadrature, padding and window. For an exact damped-oscillator VAF
    u(t) = e^{-G t}[cos(W t) - (G/W) sin(W t)] the continuum result is
    |u~|^2 = omega^2 / ((W^2 + G^2 - omega^2)^2 + 4 G^2 omega^2): peak at
    omega = sqrt(W^2 + G^2), full width at half maximum exactly 2 G.

    Parameters
    ----------
    u : complex array ``[n_time]`` or ``[n_members, n_time]`` (d0/t0).
    dt : sampling interval (t0).
    average : if False, keep the per-member spectra ``[n_members, n_omega]``.
    Other parameters as in :func:`fourier_transform`.
    """
    arr = _as_members(u)
    om, ut = fourier_transform(
        arr, dt, omega=omega, pad_factor=pad_factor, window=window, rule=rule, two_sided=two_sided
    )
    p = np.abs(ut) ** 2
    n_fft = int(pad_factor) * arr.shape[1]
    return PowerSpectrum(
        omega=om,
        power=p.mean(axis=0) if average else p,
        d_omega=2.0 * np.pi / (n_fft * float(dt)),
        nyquist=np.pi / float(dt),
        dt=float(dt),
        n_time=arr.shape[1],
        n_fft=n_fft,
        pad_factor=int(pad_factor),
        window=window,
        rule=rule,
        n_members=arr.shape[0],
    )
