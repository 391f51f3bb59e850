"""Fits of the VAF, Ioffe-Regel limit, phase speeds and attenuation scaling (paper Sec. III B).

Models of the normalised VAF C(t) (dimensionless, t in t0, Omega and Gamma in 1/t0):

- ``"paper"`` (default), Eq. (7):  C(t) = exp(-Gamma t) cos(Omega t).
- ``"dho"``: the exact VAF of one damped mode  m x'' = -lambda x - beta x'  started at
  x = 0, x' = v0:  C(t) = exp(-Gamma t) [cos(Omega t) - (Gamma/Omega) sin(Omega t)],
  Gamma = beta / 2m, Omega = sqrt(lambda/m - Gamma^2). The two differ by O(Gamma/Omega).

Default fit window (used when ``t_max`` is not given): from ``t_min`` (default: the first
record, t = 0) to t_end = ln(1/f)/Gamma, the time where the fitted envelope exp(-Gamma t) falls
to the fraction f = ``envelope_fraction`` (default 0.05, about three decay times), capped at the
recorded end. The first fit uses about two periods (up to the 4th zero crossing of C after
t_min, at least ``min_points`` samples); each refit moves the window end towards ln(1/f)/Gamma
of the last fit, growing it by at most a factor 2 per step so that Omega is refined before
long windows (with many local minima in Omega) are fit; it stops when the end is reached and
changes by at most one sample or 2 % (at most ``max_window_iter`` fits, else ok=False).
Beyond the 5 % envelope the VAF of a finite ensemble is mostly noise and carries little
information about Omega and Gamma.

Equation numbers follow the paper's LaTeX source, Sec. III: Eq. (5) = eq:VAF, (6) =
eq:spectrum, (7) = eq:damped, (8) = eq:fit_limit (docs/FORMATS.md calls the VAF "Eq. (6)").

Eq. (8): the damped oscillation is meaningful only while pi Gamma / Omega < 1; the wave
number where the ratio reaches 1 is k_IR and Omega_IR = Omega(k_IR) the Ioffe-Regel limit.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.optimize import least_squares

from granular_sound.errors import InputError

__all__ = [
    "MODELS",
    "FitResult",
    "IoffeRegel",
    "PowerLaw",
    "vaf_model",
    "fit_vaf",
    "check_window",
    "ir_ratio",
    "ioffe_regel",
    "phase_speed",
    "power_law_exponent",
    "gamma_over_omega3",
]

MODELS = ("paper", "dho")


def _check_model(model: str) -> None:
    if model not in MODELS:
        raise InputError(f"fit model {model!r} is not known; accepted: {', '.join(MODELS)}")


def _model_and_jac(t: np.ndarray, omega: float, gamma: float, model: str):
    """Model values ``[n]`` and Jacobian ``[n, 2]`` with respect to (Omega, Gamma)."""
    e = np.exp(-gamma * t)
    c = np.cos(omega * t)
    s = np.sin(omega * t)
    if model == "paper":
        f = e * c
        d_om = -t * e * s
        d_ga = -t * f
    else:
        q = gamma / omega
        f = e * (c - q * s)
        d_om = e * (-t * s + (gamma / omega**2) * s - q * t * c)
        d_ga = -t * f - e * s / omega
    return f, np.column_stack([d_om, d_ga])


def vaf_model(t, omega: float, gamma: float, model: str = "paper") -> np.ndarray:
    """Evaluate a VAF model at times ``t`` (t0): Eq. (7) for "paper", the exact DHO for "dho".

    Parameters
    ----------
    t : array of times (t0), any shape.
    omega, gamma : Omega > 0 and Gamma >= 0 (1/t0).
    model : "paper" or "dho".
    """
    _check_model(model)
    t = np.asarray(t, dtype=np.float64)
    f, _ = _model_and_jac(t.ravel(), float(omega), float(gamma), model)
    return f.reshape(t.shape)


@dataclass(frozen=True)
class FitResult:
    """One fit of a VAF model. Read ``ok`` (and ``reason``) before any number.

    Attributes
    ----------
    omega, gamma : fitted Omega, Gamma (1/t0); NaN when no fit was possible.
    omega_err, gamma_err : standard errors from the Jacobian at the optimum, scaled by the
        residual variance RSS/(n_points - 2) (1/t0).
    corr : correlation coefficient of the (Omega, Gamma) estimates.
    chi2 : residual sum of squares RSS (unweighted); rms : sqrt(RSS / n_points).
    n_points : samples in the window; t_min, t_max : the window used (t0).
    model : "paper" or "dho".
    ok : True only if the fit converged, no parameter sits on a bound, the data oscillate
        (C changes sign in the window), Gamma/Omega <= the overdamping limit and the errors
        are finite.
    reason : "" when ok, else why not (failed, hit a bound, overdamped / no oscillation,
        too few points, window did not converge, singular Jacobian).
    n_fits : least-squares fits done (window iterations).
    """

    omega: float
    gamma: float
    omega_err: float
    gamma_err: float
    corr: float
    chi2: float
    rms: float
    n_points: int
    t_min: float
    t_max: float
    model: str
    ok: bool
    reason: str
    n_fits: int

    @property
    def ir_ratio(self) -> float:
        """pi Gamma / Omega (Eq. 8); check ``ok`` first."""
        return ir_ratio(self.omega, self.gamma)

    def as_dict(self) -> dict:
        """Plain-Python dict of the fields plus ``ir_ratio``."""
        d = asdict(self)
        d["ir_ratio"] = float(self.ir_ratio)
        return d


def _zero_crossings(t: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Times where ``c`` changes sign, by linear interpolation between samples."""
    sgn = np.sign(c)
    idx = np.flatnonzero(sgn[:-1] * sgn[1:] < 0)
    exact = np.flatnonzero(sgn[1:-1] == 0) + 1
    tz = t[idx] - c[idx] * (t[idx + 1] - t[idx]) / (c[idx + 1] - c[idx])
    return np.sort(np.concatenate([tz, t[exact]]))


def _envelope_gamma(t: np.ndarray, c: np.ndarray) -> float:
    """Decay rate from the first extrema of |c| between zero crossings (NaN if < 2)."""
    sgn = np.sign(c)
    cuts = np.flatnonzero(sgn[:-1] * sgn[1:] < 0) + 1
    segs = np.split(np.arange(t.size), cuts)
    peaks_t, peaks_a = [], []
    for seg in segs[:4]:
        if seg.size == 0:
            continue
        j = seg[np.argmax(np.abs(c[seg]))]
        peaks_t.append(t[j])
        peaks_a.append(abs(c[j]))
    if len(peaks_t) < 2 or peaks_a[1] <= 0.0 or peaks_t[1] <= peaks_t[0]:
        return math.nan
    g = math.log(peaks_a[0] / peaks_a[1]) / (peaks_t[1] - peaks_t[0])
    return g if g > 0 else math.nan


def _candidates(t: np.ndarray, c: np.ndarray, nyquist: float) -> list[tuple[float, float]]:
    """Starting points (Omega, Gamma) from zero crossings and the envelope decay."""
    tz = _zero_crossings(t, c)
    span = max(t[-1], t[1] if t.size > 1 else 1.0)
    if tz.size == 0:
        omegas = [math.pi / (2.0 * span)]
    else:
        omegas = [(math.pi / 2.0 + n * math.pi) / tz[0] for n in range(3)]
        if tz.size >= 2:
            omegas.insert(0, math.pi / (tz[1] - tz[0]))
    omegas = [min(om, 0.9 * nyquist) for om in omegas if np.isfinite(om) and om > 0]
    g_env = _envelope_gamma(t, c)
    out = []
    for om in omegas:
        gammas = [om * f for f in (0.01, 0.03, 0.1, 0.3, 1.0)]
        if np.isfinite(g_env):
            gammas.insert(0, g_env)
        out.extend((om, g) for g in gammas)
    return out


def _window_end(gamma: float, frac: float, t_rec_end: float) -> float:
    if not (np.isfinite(gamma) and gamma > 0.0):
        return t_rec_end
    return min(t_rec_end, math.log(1.0 / frac) / gamma)


def _fit_once(t, c, model, start, nyquist):
    """Least squares from ``start`` with 0 <= Gamma, 0 <= Omega <= nyquist."""

    def resid(p):
        f, _ = _model_and_jac(t, p[0], p[1], model)
        return f - c

    def jac(p):
        return _model_and_jac(t, p[0], p[1], model)[1]

    lo = np.array([1e-12 * nyquist, 0.0])
    hi = np.array([nyquist, np.inf])
    x0 = np.clip(np.asarray(start, dtype=np.float64), lo, [0.999 * nyquist, np.inf])
    x0[1] = max(x0[1], 1e-9 * x0[0])
    return least_squares(
        resid,
        x0,
        jac=jac,
        bounds=(lo, hi),
        method="trf",
        x_scale="jac",
        ftol=1e-14,
        xtol=1e-14,
        gtol=1e-14,
        max_nfev=2000,
    )


def _best_start(t, c, model, cands):
    best, best_cost = None, np.inf
    for om, g in cands:
        f, _ = _model_and_jac(t, om, g, model)
        cost = float(np.sum((f - c) ** 2))
        if cost < best_cost:
            best, best_cost = (om, g), cost
    return best


def _nan_result(model, t_lo, t_hi, n, reason, n_fits=0) -> FitResult:
    nan = math.nan
    return FitResult(
        nan,
        nan,
        nan,
        nan,
        nan,
        nan,
        nan,
        int(n),
        float(t_lo),
        float(t_hi),
        model,
        False,
        reason,
        n_fits,
    )


def check_window(
    t_first: float, t_last: float, t_min: float | None, t_max: float | None
) -> tuple[float, float | None]:
    """Validate a fit window against the recorded time [t_first, t_last] (t0).

    Returns ``(t_min, t_max)`` with t_min defaulting to t_first and t_max left None (the
    default envelope rule). Raises :class:`InputError` naming the value when the window is
    outside the record or empty.
    """
    t0, t1 = float(t_first), float(t_last)
    tol = 1e-9 * max(t1 - t0, 1e-300)
    accepted = f"accepted: {t0:g} <= t_min < t_max <= {t1:g}"
    lo = t0 if t_min is None else float(t_min)
    if not (np.isfinite(lo) and t0 - tol <= lo < t1):
        raise InputError(
            f"fit window t_min = {lo:g} is outside the recorded time [{t0:g}, {t1:g}]; {accepted}"
        )
    if t_max is None:
        return lo, None
    hi = float(t_max)
    if not (np.isfinite(hi) and t0 - tol <= hi <= t1 + tol):
        raise InputError(
            f"fit window t_max = {hi:g} is outside the recorded time [{t0:g}, {t1:g}]; {accepted}"
        )
    if not hi > lo:
        raise InputError(f"fit window t_min = {lo:g} >= t_max = {hi:g} is empty; {accepted}")
    return lo, hi


def fit_vaf(
    t,
    c,
    *,
    model: str = "paper",
    t_min: float | None = None,
    t_max: float | None = None,
    envelope_fraction: float = 0.05,
    min_points: int = 8,
    max_gamma_over_omega: float = 1.0,
    max_window_iter: int = 12,
) -> FitResult:
    """Fit Omega, Gamma of a VAF model (Eq. 7 or the exact DHO) to C(t) by least squares.

    Parameters
    ----------
    t : ``[n_time]`` increasing times (t0), uniformly or not uniformly spaced.
    c : ``[n_time]`` normalised VAF (Eq. 5), dimensionless.
    model : "paper" (Eq. 7, default) or "dho".
    t_min, t_max : fit window (t0). Default t_min = t[0]; default t_max: the envelope rule of
        the module docstring. Both must lie in [t[0], t[-1]] with t_min < t_max.
    envelope_fraction : f of the default window rule, 0 < f < 1.
    min_points : fewer samples than this in the window gives ok=False, "too few points".
    max_gamma_over_omega : above this Gamma/Omega the fit is flagged "overdamped" (1 means
        pi Gamma/Omega > pi, far beyond the IR limit of Eq. 8).
    max_window_iter : most fits of the iterative window.

    Starting points come from the zero crossings of C (spacing pi/Omega, or Omega t = pi/2 at
    the first one) and the decay of successive extrema of |C|; the best of a small grid is
    refined with ``scipy.optimize.least_squares`` (trf, analytic Jacobian, bounds
    Omega in (0, nyquist], Gamma >= 0, nyquist = pi / min spacing).

    Returns
    -------
    :class:`FitResult`. Raises :class:`InputError` for bad arrays, an unknown model or a
    window outside the recorded time.
    """
    _check_model(model)
    t = np.asarray(t, dtype=np.float64)
    c = np.asarray(c, dtype=np.float64)
    if t.ndim != 1 or c.shape != t.shape or t.size < 2:
        raise InputError(
            f"t and c must be 1-D arrays of the same length >= 2, got {t.shape} and {c.shape}"
        )
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(c))):
        raise InputError("t or c contains NaN or infinite values; accepted: finite numbers")
    dts = np.diff(t)
    if np.any(dts <= 0):
        raise InputError("t must be strictly increasing")
    if not (0.0 < envelope_fraction < 1.0):
        raise InputError(
            f"envelope_fraction = {envelope_fraction!r} is not accepted; accepted: 0 < f < 1"
        )
    if int(min_points) < 3:
        raise InputError(f"min_points = {min_points!r} is not accepted; accepted: >= 3")
    t0, t1 = float(t[0]), float(t[-1])
    tol = 1e-9 * (t1 - t0)
    lo, t_max = check_window(t0, t1, t_min, t_max)
    nyquist = math.pi / float(dts.min())

    def select(t_hi):
        m = (t >= lo - tol) & (t <= t_hi + tol)
        return t[m], c[m]

    # Initial window: the user's, or about two periods (up to the 4th zero crossing after
    # t_min); it then grows by at most a factor 2 per fit towards the envelope rule, so that
    # Omega is refined before long windows with many oscillations (and local minima) are fit.
    if t_max is not None:
        t_hi = t_max
    else:
        tt, cc = select(t1)
        tz = _zero_crossings(tt, cc)
        t_hi = float(tz[3]) if tz.size >= 4 else t1
        t_hi = max(t_hi, float(tt[min(int(min_points), tt.size) - 1]))

    n_fits = 0
    res = None
    converged = t_max is not None
    start = None
    for _ in range(1 if t_max is not None else max_window_iter):
        tw, cw = select(t_hi)
        if tw.size < int(min_points):
            return _nan_result(
                model,
                lo,
                t_hi,
                tw.size,
                f"too few points: {tw.size} samples in the window [{lo:g}, {t_hi:g}], "
                f"need >= {int(min_points)}",
                n_fits,
            )
        cands = _candidates(tw, cw, nyquist)
        if start is not None:
            cands.insert(0, start)
        start = _best_start(tw, cw, model, cands)
        res = _fit_once(tw, cw, model, start, nyquist)
        fit_hi = t_hi
        n_fits += 1
        start = (float(res.x[0]), float(res.x[1]))
        if t_max is not None:
            break
        target = _window_end(res.x[1], envelope_fraction, t1)
        new_hi = min(target, lo + 2.0 * (t_hi - lo))
        n_new = int(np.count_nonzero((t >= lo - tol) & (t <= new_hi + tol)))
        if new_hi == target and (abs(n_new - tw.size) <= 1 or abs(new_hi - t_hi) <= 0.02 * t_hi):
            converged = True
            break
        t_hi = new_hi

    t_hi = fit_hi  # the window of the last fit (not the next proposal)
    tw, cw = select(t_hi)
    n = tw.size
    om, ga = float(res.x[0]), float(res.x[1])
    rss = float(np.sum(res.fun**2))
    jac = res.jac
    om_err = ga_err = corr = math.nan
    try:
        jtj = jac.T @ jac
        if np.linalg.cond(jtj) < 1e14 and n > 2:
            cov = np.linalg.inv(jtj) * (rss / (n - 2))
            om_err, ga_err = math.sqrt(max(cov[0, 0], 0.0)), math.sqrt(max(cov[1, 1], 0.0))
            if om_err > 0 and ga_err > 0:
                corr = float(cov[0, 1] / (om_err * ga_err))
    except np.linalg.LinAlgError:
        pass

    reasons = []
    if res.status <= 0 or not (np.isfinite(om) and np.isfinite(ga)):
        reasons.append(f"fit failed: {res.message}")
    if _zero_crossings(tw, cw).size == 0:
        reasons.append("no oscillation: C(t) does not change sign in the window")
    if res.active_mask[0] != 0 or om <= 1e-9 * nyquist or om >= nyquist * (1 - 1e-9):
        reasons.append(f"hit bound: Omega = {om:.6g} (allowed 0 < Omega <= {nyquist:.6g})")
    if res.active_mask[1] != 0 or ga <= 0.0:
        reasons.append(f"hit bound: Gamma = {ga:.6g} (allowed Gamma >= 0)")
    if np.isfinite(om) and om > 0 and ga > max_gamma_over_omega * om:
        reasons.append(f"overdamped: Gamma/Omega = {ga / om:.3g} > {max_gamma_over_omega:g}")
    if not (np.isfinite(om_err) and np.isfinite(ga_err)):
        reasons.append("singular Jacobian: errors undefined")
    if not converged:
        reasons.append(f"fit window did not converge in {max_window_iter} fits")
    return FitResult(
        omega=om,
        gamma=ga,
        omega_err=float(om_err),
        gamma_err=float(ga_err),
        corr=float(corr),
        chi2=rss,
        rms=math.sqrt(rss / n),
        n_points=int(n),
        t_min=float(lo),
        t_max=float(t_hi),
        model=model,
        ok=not reasons,
        reason="; ".join(reasons),
        n_fits=n_fits,
    )


def ir_ratio(omega, gamma):
    """Ioffe-Regel ratio pi Gamma / Omega (Eq. 8), elementwise; < 1 means a meaningful mode."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.pi * np.asarray(gamma, dtype=np.float64) / np.asarray(omega, dtype=np.float64)


def phase_speed(k, omega):
    """Phase speed v = Omega / k (d0/t0), elementwise; k in 1/d0, Omega in 1/t0."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.asarray(omega, dtype=np.float64) / np.asarray(k, dtype=np.float64)


def gamma_over_omega3(omega, gamma):
    """Gamma / Omega^3 (t0^2), the Rayleigh-scaled attenuation of the paper's insets."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.asarray(gamma, dtype=np.float64) / np.asarray(omega, dtype=np.float64) ** 3


@dataclass(frozen=True)
class IoffeRegel:
    """Ioffe-Regel limit of one branch (Eq. 8). Read ``bracketed`` before k_ir / omega_ir.

    Attributes
    ----------
    k_ir : wave number (1/d0) where pi Gamma/Omega = threshold, linearly interpolated in k
        between the bracketing points; NaN when not bracketed.
    omega_ir : Omega at k_ir (1/t0), linear interpolation of Omega between the same points.
    bracketed : True when the measured ratio crosses the threshold from below.
    k_lo, k_hi : bracketing wave numbers (ratio below, at/above the threshold). When not
        bracketed, the one-sided bound that the data give (the other is NaN): k_lo = largest
        k when the ratio stays below, k_hi = smallest k when it is above everywhere.
    ratio_lo, ratio_hi : pi Gamma/Omega at k_lo, k_hi.
    n_points : valid points used; threshold : the level (1 for Eq. 8).
    reason : "" when bracketed with monotone data, else an explanation.
    """

    k_ir: float
    omega_ir: float
    bracketed: bool
    k_lo: float
    k_hi: float
    ratio_lo: float
    ratio_hi: float
    n_points: int
    threshold: float
    reason: str

    def as_dict(self) -> dict:
        return asdict(self)


def ioffe_regel(k, omega, gamma, ok=None, *, threshold: float = 1.0) -> IoffeRegel:
    """Find k_IR, Omega_IR where pi Gamma(k)/Omega(k) = 1 (Eq. 8) by linear interpolation.

    Points with ``ok`` False, non-finite values or Omega <= 0 are dropped; the rest are
    sorted by k. The first upward crossing r_i < threshold <= r_{i+1} of r = pi Gamma/Omega is
    interpolated linearly in k (k_IR) and Omega_IR = Omega interpolated at k_IR between the
    same two points. No extrapolation: if the ratio never crosses, ``bracketed`` is False,
    k_ir = omega_ir = NaN and the reason says on which side the limit lies.

    Parameters
    ----------
    k, omega, gamma : ``[n_k]`` (1/d0, 1/t0, 1/t0).
    ok : optional ``[n_k]`` bool mask of trustworthy fits.
    threshold : the level of pi Gamma/Omega (1 in the paper).
    """
    k = np.asarray(k, dtype=np.float64).ravel()
    omega = np.asarray(omega, dtype=np.float64).ravel()
    gamma = np.asarray(gamma, dtype=np.float64).ravel()
    if not (k.shape == omega.shape == gamma.shape):
        raise InputError(
            f"k, omega, gamma must have the same length, got {k.size}, {omega.size}, {gamma.size}"
        )
    mask = np.isfinite(k) & np.isfinite(omega) & np.isfinite(gamma) & (omega > 0)
    if ok is not None:
        okm = np.asarray(ok, dtype=bool).ravel()
        if okm.shape != k.shape:
            raise InputError(f"ok must have the length of k ({k.size}), got {okm.size}")
        mask &= okm
    order = np.argsort(k[mask], kind="stable")
    kk, om, r = k[mask][order], omega[mask][order], ir_ratio(omega, gamma)[mask][order]
    nan = math.nan
    n = int(kk.size)
    if n == 0:
        return IoffeRegel(
            nan, nan, False, nan, nan, nan, nan, 0, threshold, "no valid (ok, finite) points"
        )
    below = r < threshold
    up = np.flatnonzero(below[:-1] & ~below[1:])
    if up.size:
        i = int(up[0])
        frac = (threshold - r[i]) / (r[i + 1] - r[i])
        k_ir = kk[i] + frac * (kk[i + 1] - kk[i])
        om_ir = om[i] + frac * (om[i + 1] - om[i])
        reason = (
            ""
            if np.all(np.diff(r) >= 0)
            else ("pi*Gamma/Omega is not monotonic in k; the first upward crossing is used")
        )
        return IoffeRegel(
            float(k_ir),
            float(om_ir),
            True,
            float(kk[i]),
            float(kk[i + 1]),
            float(r[i]),
            float(r[i + 1]),
            n,
            threshold,
            reason,
        )
    if np.all(below):
        return IoffeRegel(
            nan,
            nan,
            False,
            float(kk[-1]),
            nan,
            float(r[-1]),
            nan,
            n,
            threshold,
            f"pi*Gamma/Omega < {threshold:g} over the measured range (max {r.max():.3g}, "
            f"at k = {kk[np.argmax(r)]:.6g}): k_IR lies above the largest k = {kk[-1]:.6g}",
        )
    if not np.any(below):
        return IoffeRegel(
            nan,
            nan,
            False,
            nan,
            float(kk[0]),
            nan,
            float(r[0]),
            n,
            threshold,
            f"pi*Gamma/Omega >= {threshold:g} over the measured range (min {r.min():.3g}): "
            f"k_IR lies below the smallest k = {kk[0]:.6g}",
        )
    return IoffeRegel(
        nan,
        nan,
        False,
        nan,
        nan,
        nan,
        nan,
        n,
        threshold,
        "pi*Gamma/Omega only decreases through the threshold; no upward crossing",
    )


@dataclass(frozen=True)
class PowerLaw:
    """Least-squares fit log Gamma = exponent log Omega + log prefactor over a range.

    Attributes: exponent (d log Gamma / d log Omega), exponent_err (standard error from the
    residual variance, NaN for 2 points), prefactor, n_points, omega_min/omega_max (range used,
    1/t0), ok, reason.
    """

    exponent: float
    exponent_err: float
    prefactor: float
    n_points: int
    omega_min: float
    omega_max: float
    ok: bool
    reason: str

    def as_dict(self) -> dict:
        return asdict(self)


def power_law_exponent(
    omega, gamma, *, omega_min: float | None = None, omega_max: float | None = None, ok=None
) -> PowerLaw:
    """Local exponent d log Gamma / d log Omega over [omega_min, omega_max].

    The paper compares Gamma ~ Omega^3 (2D Rayleigh scattering) with Gamma ~ Omega^2
    (viscous damping); this fits a straight line in log-log by least squares.

    Parameters
    ----------
    omega, gamma : ``[n]`` (1/t0); only points with Omega, Gamma > 0, finite and ``ok`` used.
    omega_min, omega_max : inclusive range of Omega (default: all).
    ok : optional ``[n]`` bool mask.
    """
    om = np.asarray(omega, dtype=np.float64).ravel()
    ga = np.asarray(gamma, dtype=np.float64).ravel()
    if om.shape != ga.shape:
        raise InputError(f"omega and gamma must have the same length, got {om.size}, {ga.size}")
    m = np.isfinite(om) & np.isfinite(ga) & (om > 0) & (ga > 0)
    if ok is not None:
        m &= np.asarray(ok, dtype=bool).ravel()
    lo = -np.inf if omega_min is None else float(omega_min)
    hi = np.inf if omega_max is None else float(omega_max)
    m &= (om >= lo) & (om <= hi)
    n = int(np.count_nonzero(m))
    if n < 2:
        return PowerLaw(
            math.nan,
            math.nan,
            math.nan,
            n,
            lo,
            hi,
            False,
            f"too few points: {n} valid points in [{lo:g}, {hi:g}], need >= 2",
        )
    x, y = np.log(om[m]), np.log(ga[m])
    a = np.column_stack([x, np.ones_like(x)])
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    err = math.nan
    if n > 2:
        rss = float(np.sum((a @ coef - y) ** 2))
        cov = np.linalg.inv(a.T @ a) * rss / (n - 2)
        err = math.sqrt(cov[0, 0])
    return PowerLaw(
        float(coef[0]),
        err,
        float(np.exp(coef[1])),
        n,
        float(om[m].min()),
        float(om[m].max()),
        True,
        "",
    )
