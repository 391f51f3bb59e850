"""Standard errors over samples and the decision rules behind every verdict of the report.

A claim of the paper is decided by one or more *checks*: a statistic of the study's fits
(an IR limit, a dip depth, an attenuation exponent ...), its standard error and a stated
rule. Nothing here knows the paper's numbers; :mod:`granular_sound.study.claims` supplies
them.

Standard errors (all in the units of the statistic):

- *over samples*: the delete-one-sample jackknife. With theta_i the statistic of the whole
  analysis repeated without sample i (i = 1..n, n >= 2),

      se_jack^2 = (n - 1)/n * sum_i (theta_i - mean_i theta_i)^2 ,

  which for a plain mean over samples is exactly s/sqrt(n) (s the sample standard deviation).
  Undefined (NaN) when n < 2 or when some theta_i does not exist (e.g. a limit that one
  replicate does not bracket).
- *fit covariance*: the delta method through the fits of the ensemble VAF (Eq. 7),
  se_fit^2 = sum over fitted modes g^T C g, with g the derivative of the statistic with respect
  to that mode's (Omega, Gamma) (forward differences) and C the fit's covariance
  (``fit_omega_err``, ``fit_gamma_err``, ``fit_corr``), plus the moduli's standard error of
  v(0). Modes are independent runs, so their terms add.
- *regression*: for a power law, the residual standard error of the straight line in
  log-log (``analysis.fitting.power_law_exponent``).

The error a check uses is the largest of those available; with the presets' two or three
samples the jackknife has one or two degrees of freedom and can come out small by chance.
When the jackknife is undefined the check says so and uses the others.

Rules (coverage factor z = 2 unless stated; ``ref_sd`` is the standard uncertainty of the
reference, e.g. a number of the paper quoted to two digits, 0.005/sqrt(3) for 0.47):

- ``equal``: reproduced when |x - ref| <= z sqrt(se^2 + ref_sd^2) + allowance, else not
  reproduced; not resolved when the tolerance exceeds ``max_tolerance``.
- ``greater`` / ``less``: x beyond ref by more than z sqrt(se^2 + ref_sd^2) is reproduced,
  beyond by that much on the wrong side is not reproduced, in between is not resolved.
- ``not_greater`` / ``not_less``: reproduced unless x is beyond ref by more than z se on the
  wrong side (no significant violation); not resolved when z se exceeds ``max_tolerance``.
- ``within``: lo - z se <= x <= hi + z se.
- ``info``: reported, not part of the verdict.

A family of m one-sided checks of one claim (e.g. each step of a curve in eps) uses
z_m = Phi^-1(1 - p/m) with p = 1 - Phi(2) (Bonferroni), so that the family raises a false
"not reproduced" no more often than a single 2-sigma check.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "Z",
    "REPRODUCED",
    "NOT_REPRODUCED",
    "NOT_RESOLVED",
    "Rule",
    "Check",
    "FitTable",
    "jackknife_stderr",
    "propagated_stderr",
    "family_z",
    "rounding_sd",
    "decide",
    "combine",
]

#: Coverage factor of a single check.
Z = 2.0
REPRODUCED = "reproduced"
NOT_REPRODUCED = "not reproduced"
NOT_RESOLVED = "not resolved"
#: Relative step of the forward differences of the delta method, in units of each error.
FD_STEP = 1e-3


def jackknife_stderr(replicates: Sequence[float]) -> float:
    """Delete-one jackknife standard error from the n >= 2 replicate values theta_i
    (the statistic without sample i): sqrt((n-1)/n sum (theta_i - mean)^2).

    NaN when n < 2 or any replicate is not finite.
    """
    th = np.asarray(replicates, dtype=np.float64).ravel()
    n = th.size
    if n < 2 or not np.all(np.isfinite(th)):
        return math.nan
    return float(math.sqrt((n - 1) / n * float(np.sum((th - th.mean()) ** 2))))


def family_z(m: int, z: float = Z) -> float:
    """Bonferroni coverage factor of a family of ``m`` one-sided checks that together keep
    the one-sided false-alarm rate 1 - Phi(z) of a single check."""
    from scipy.stats import norm

    m = max(int(m), 1)
    return float(norm.isf(norm.sf(z) / m))


def rounding_sd(value: float, digits: int) -> float:
    """Standard uncertainty of a number quoted to ``digits`` significant digits: a uniform
    rounding error of half a unit of the last digit, half-width / sqrt(3)."""
    if value == 0:
        return 0.0
    last = 10.0 ** (math.floor(math.log10(abs(value))) - digits + 1)
    return 0.5 * last / math.sqrt(3.0)


@dataclass(frozen=True)
class FitTable:
    """The fits of one analysis as plain arrays (axes eps, pol, k), with v(0) per pol.

    Attributes
    ----------
    eps : ``[n_eps]``; pols : polarisations ("L", "T"); k : ``[n_k]`` (1/d0).
    omega, gamma, omega_err, gamma_err, corr : ``[n_eps, n_pol, n_k]`` fitted Omega, Gamma of
        Eq. (7) (1/t0), their standard errors and correlation.
    ok : ``[n_eps, n_pol, n_k]`` trustworthy fits; reason : why not ("" if ok).
    v0, v0_err : continuum sound speed v_a(0) per pol from the moduli (d0/t0) and its
        standard error over samples (0 when unknown).
    n_samples : packings averaged.
    """

    eps: np.ndarray
    pols: tuple[str, ...]
    k: np.ndarray
    omega: np.ndarray
    gamma: np.ndarray
    omega_err: np.ndarray
    gamma_err: np.ndarray
    corr: np.ndarray
    ok: np.ndarray
    reason: np.ndarray
    v0: Mapping[str, float]
    v0_err: Mapping[str, float] = field(default_factory=dict)
    n_samples: int = 1

    @classmethod
    def from_dataset(cls, ds, mod: Mapping, like: FitTable | None = None) -> FitTable:
        """Read an analysis Dataset (``analysis.dataset``) and the moduli (keys ``v_l``,
        ``v_t`` and optionally ``v_l_stderr``, ``v_t_stderr``). With ``like``, the arrays are
        put on its eps and k axes (nearest values within 1e-6 relative; missing points NaN,
        not ok)."""
        eps = np.asarray(ds["eps"].values, dtype=np.float64)
        pols = tuple(str(p) for p in ds["pol"].values)
        k = np.asarray(ds["k"].values, dtype=np.float64)

        def arr(name, dtype=np.float64, fill=math.nan):
            if name not in ds:
                return np.full((eps.size, len(pols), k.size), fill, dtype=dtype)
            return np.asarray(ds[name].values).astype(dtype)

        fields = dict(
            omega=arr("fit_omega"), gamma=arr("fit_gamma"), omega_err=arr("fit_omega_err"),
            gamma_err=arr("fit_gamma_err"), corr=arr("fit_corr"),
            ok=arr("fit_ok", bool, False), reason=arr("fit_reason", object, ""),
        )
        v0 = {p: float(mod["v_l" if p == "L" else "v_t"]) for p in pols}
        v0_err = {}
        for p in pols:
            e = mod.get("v_l_stderr" if p == "L" else "v_t_stderr", math.nan)
            v0_err[p] = float(e) if e is not None and math.isfinite(float(e)) else 0.0
        n_s = int(np.max(ds["n_samples"].values)) if "n_samples" in ds else 1
        if like is not None:
            fields = _align(fields, eps, pols, k, like)
            eps, pols, k = like.eps, like.pols, like.k
        return cls(eps=eps, pols=pols, k=k, v0=v0, v0_err=v0_err, n_samples=n_s, **fields)

    def replace(self, **kw) -> FitTable:
        from dataclasses import replace

        return replace(self, **kw)

    def pol_index(self, pol: str) -> int:
        return self.pols.index(pol)

    def below_ir(self, ie: int, ip: int) -> np.ndarray:
        """Mask over k of ok fits below the IR limit, pi Gamma/Omega < 1 (Eq. 8)."""
        om, ga = self.omega[ie, ip], self.gamma[ie, ip]
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.pi * ga / om
        return self.ok[ie, ip] & np.isfinite(r) & (r < 1.0)


def _align(fields: dict, eps, pols, k, like: FitTable) -> dict:
    def index(src, dst):
        out = np.full(dst.size, -1, dtype=np.int64)
        for i, v in enumerate(dst):
            j = int(np.argmin(np.abs(src - v))) if src.size else -1
            if j >= 0 and abs(src[j] - v) <= 1e-6 * max(abs(v), 1e-12):
                out[i] = j
        return out

    ie, ik = index(eps, like.eps), index(k, like.k)
    ip = np.array([pols.index(p) if p in pols else -1 for p in like.pols])
    shape = (like.eps.size, len(like.pols), like.k.size)
    out = {}
    for name, a in fields.items():
        fill = False if a.dtype == bool else ("" if a.dtype == object else math.nan)
        b = np.full(shape, fill, dtype=a.dtype)
        for a_e, e in enumerate(ie):
            for a_p, p in enumerate(ip):
                for a_k, kk in enumerate(ik):
                    if e >= 0 and p >= 0 and kk >= 0:
                        b[a_e, a_p, a_k] = a[e, p, kk]
        out[name] = b
    return out


Statistics = Callable[[FitTable], Mapping[Hashable, float]]


def propagated_stderr(stats: Statistics, table: FitTable, step: float = FD_STEP
                      ) -> dict[Hashable, float]:
    """Delta-method standard error of every statistic through the fit covariance of each
    fitted mode and the standard error of v(0) (forward differences of relative size ``step``
    in units of each error). Statistics that are not finite at the base point get NaN."""
    base = dict(stats(table))
    keys = list(base)
    b = np.array([base[k] for k in keys], dtype=np.float64)
    var = np.zeros(b.size)

    def diff(t, h):
        vals = stats(t)
        return (np.array([vals.get(k, math.nan) for k in keys], dtype=np.float64) - b) / h

    # every mode with a fit (a statistic may read a fit that is not ok, e.g. an
    # overdamped one); perturbing a mode a statistic ignores adds nothing
    have = np.isfinite(table.omega) & np.isfinite(table.gamma)
    for ie, ip, ik in zip(*np.nonzero(have), strict=True):
        so, sg = float(table.omega_err[ie, ip, ik]), float(table.gamma_err[ie, ip, ik])
        grads = []
        for name, s in (("omega", so), ("gamma", sg)):
            if not (math.isfinite(s) and s > 0):
                grads.append(np.zeros(b.size))
                continue
            a = getattr(table, name).copy()
            h = step * s
            a[ie, ip, ik] += h
            g = diff(table.replace(**{name: a}), h)
            grads.append(np.where(np.isfinite(g), g, 0.0))
        c = float(table.corr[ie, ip, ik])
        c = c if math.isfinite(c) else 0.0
        go, gg = grads
        var += go**2 * so**2 + gg**2 * sg**2 + 2.0 * c * go * gg * so * sg
    for pol in table.pols:
        s = float(table.v0_err.get(pol, 0.0))
        if not (math.isfinite(s) and s > 0):
            continue
        h = step * s
        v0 = dict(table.v0)
        v0[pol] += h
        g = diff(table.replace(v0=v0), h)
        var += np.where(np.isfinite(g), g, 0.0) ** 2 * s**2
    return {k: (float(math.sqrt(v)) if math.isfinite(bb) else math.nan)
            for k, v, bb in zip(keys, var, b, strict=True)}


@dataclass(frozen=True)
class Rule:
    """How a statistic decides: see the module docstring for each ``kind``.

    ref, ref_hi : the expected value (``within``: the interval [ref, ref_hi]).
    ref_sd : standard uncertainty of the reference. allowance : a stated systematic
    allowance added to an ``equal`` tolerance. z : coverage factor. max_tolerance: a
    tolerance above this cannot decide (not resolved). expected : how the report writes
    the expectation.
    """

    kind: str
    ref: float = 0.0
    ref_hi: float = math.nan
    ref_sd: float = 0.0
    allowance: float = 0.0
    z: float = Z
    max_tolerance: float = math.inf
    expected: str = ""

    def __post_init__(self):
        kinds = ("equal", "greater", "less", "not_greater", "not_less", "within", "info")
        if self.kind not in kinds:
            raise ValueError(f"rule kind {self.kind!r}; accepted: {', '.join(kinds)}")


@dataclass
class Check:
    """One statistic of a claim, its errors and its verdict (see :func:`decide`)."""

    name: str
    value: float
    rule: Rule
    stderr: float = math.nan
    stderr_samples: float = math.nan
    stderr_fit: float = math.nan
    stderr_regression: float = math.nan
    stderr_method: str = ""
    n_samples: int = 0
    tolerance: float = math.nan
    criterion: str = ""
    verdict: str = ""
    reason: str = ""
    note: str = ""
    step: bool = False  # one of a family of steps (the report lists the failing ones)
    where: dict = field(default_factory=dict)  # eps, pol, k ... of the statistic

    @property
    def counted(self) -> bool:
        return self.rule.kind != "info"

    def as_dict(self) -> dict:
        def num(x):
            if isinstance(x, bool | np.bool_):
                return bool(x)
            x = float(x)
            return x if math.isfinite(x) else None

        r = self.rule
        return {
            "name": self.name, **{k: (num(v) if isinstance(v, float | np.floating) else v)
                                  for k, v in self.where.items()},
            "value": num(self.value) if not math.isinf(self.value) else
            ("inf" if self.value > 0 else "-inf"),
            "stderr": num(self.stderr), "stderr_samples": num(self.stderr_samples),
            "stderr_fit": num(self.stderr_fit),
            "stderr_regression": num(self.stderr_regression),
            "stderr_method": self.stderr_method, "n_samples": int(self.n_samples),
            "expected": r.expected, "rule": r.kind, "reference": num(r.ref),
            "reference_hi": num(r.ref_hi), "reference_sd": num(r.ref_sd),
            "allowance": num(r.allowance), "z": num(r.z),
            "tolerance": num(self.tolerance), "criterion": self.criterion,
            "verdict": self.verdict, "reason": self.reason, "note": self.note,
            "counted": self.counted, "step": bool(self.step),
        }


def choose_stderr(check: Check, n_samples: int, jack_reason: str = "") -> None:
    """Fill ``stderr`` and ``stderr_method``: the largest of the jackknife over samples, the
    fit-covariance (delta-method) and the regression errors that are defined; the method
    names the one chosen, then the others' values."""
    check.n_samples = int(n_samples)
    cands = [(check.stderr_samples, f"jackknife over {n_samples} samples", "jackknife"),
             (check.stderr_fit, "fit covariance", "fit"),
             (check.stderr_regression, "regression residuals", "regression")]
    have = [c for c in cands if math.isfinite(c[0])]
    if not have:
        check.stderr, check.stderr_method = math.nan, "undefined"
    else:
        best = max(have, key=lambda c: c[0])
        check.stderr = float(best[0])
        others = [f"{short} {s:.2g}" for s, _, short in have if short != best[2]]
        check.stderr_method = best[1] + (f" (> {', '.join(others)})" if others else "")
    if not math.isfinite(check.stderr_samples):
        why = jack_reason or ("one sample" if n_samples < 2 else "a replicate lacks it")
        check.stderr_method += f"; no error over samples: {why}"


def _fmt(x: float) -> str:
    if not math.isfinite(x):
        return "inf" if x == math.inf else ("-inf" if x == -math.inf else "nan")
    return f"{x:.3g}"


def decide(check: Check) -> Check:
    """Apply ``check.rule`` to ``check.value`` and ``check.stderr``; fill ``tolerance``,
    ``criterion``, ``verdict`` and, where undecided, ``reason``. Returns the check."""
    r, x, se = check.rule, float(check.value), float(check.stderr)
    z = r.z
    zs = f"{z:.3g}"
    if r.kind == "info":
        check.verdict, check.criterion = "", "reported only"
        return check
    if math.isnan(x):
        check.verdict = NOT_RESOLVED
        check.reason = check.reason or "no value"
        check.criterion = _criterion_text(r, zs, math.nan)
        return check
    if math.isinf(x) and r.kind in ("greater", "less", "not_greater", "not_less"):
        up = x > 0
        good = up if r.kind in ("greater", "not_less") else not up
        check.verdict = REPRODUCED if good else NOT_REPRODUCED
        check.tolerance = 0.0
        check.criterion = _criterion_text(r, zs, 0.0)
        return check
    if not math.isfinite(se):
        check.verdict = NOT_RESOLVED
        check.reason = check.reason or "no standard error"
        check.criterion = _criterion_text(r, zs, math.nan)
        return check
    if r.kind in ("equal", "greater", "less"):
        tol = z * math.hypot(se, r.ref_sd) + (r.allowance if r.kind == "equal" else 0.0)
    else:
        tol = z * se
    check.tolerance = tol
    check.criterion = _criterion_text(r, zs, tol)
    if r.kind in ("equal", "not_greater", "not_less", "within") and tol > r.max_tolerance:
        check.verdict = NOT_RESOLVED
        check.reason = (f"tolerance {_fmt(tol)} exceeds the resolution {_fmt(r.max_tolerance)}"
                        + (f" ({check.reason})" if check.reason else ""))
        return check
    if r.kind == "equal":
        ok = abs(x - r.ref) <= tol
        check.verdict = REPRODUCED if ok else NOT_REPRODUCED
    elif r.kind in ("greater", "less"):
        d = (x - r.ref) if r.kind == "greater" else (r.ref - x)
        if d > tol:
            check.verdict = REPRODUCED
        elif d < -tol:
            check.verdict = NOT_REPRODUCED
        else:
            check.verdict = NOT_RESOLVED
            check.reason = check.reason or (
                f"{_fmt(x)} is within {_fmt(tol)} of {_fmt(r.ref)}: the data do not decide")
    elif r.kind in ("not_greater", "not_less"):
        d = (x - r.ref) if r.kind == "not_greater" else (r.ref - x)
        check.verdict = REPRODUCED if d <= tol else NOT_REPRODUCED
    else:  # within
        ok = r.ref - tol <= x <= r.ref_hi + tol
        check.verdict = REPRODUCED if ok else NOT_REPRODUCED
    return check


def _criterion_text(r: Rule, zs: str, tol: float) -> str:
    t = _fmt(tol)
    if r.kind == "equal":
        parts = ["se"] + (["ref_sd"] if r.ref_sd else [])
        s = f"abs(x - {_fmt(r.ref)}) <= {zs} sqrt({' + '.join(p + '^2' for p in parts)})" \
            if r.ref_sd else f"abs(x - {_fmt(r.ref)}) <= {zs} se"
        if r.allowance:
            s += f" + {_fmt(r.allowance)}"
        return s + f" = {t}"
    if r.kind == "greater":
        return f"x > {_fmt(r.ref)} + {t} ({zs} se)"
    if r.kind == "less":
        return f"x < {_fmt(r.ref)} - {t} ({zs} se)"
    if r.kind == "not_greater":
        return f"x <= {_fmt(r.ref)} + {t} ({zs} se)"
    if r.kind == "not_less":
        return f"x >= {_fmt(r.ref)} - {t} ({zs} se)"
    if r.kind == "within":
        return f"{_fmt(r.ref)} - {t} <= x <= {_fmt(r.ref_hi)} + {t} ({zs} se)"
    return "reported only"


def combine(checks: Sequence[Check]) -> tuple[str, Check | None]:
    """(verdict of a claim, its decisive check) from its counted checks: not reproduced
    when any is, reproduced when all are, else not resolved. The decisive check is the
    first not reproduced one, else the first not resolved one, else the first."""
    counted = [c for c in checks if c.counted]
    if not counted:
        return NOT_RESOLVED, None
    for verdict in (NOT_REPRODUCED, NOT_RESOLVED):
        bad = [c for c in counted if c.verdict == verdict]
        if bad:
            return verdict, bad[0]
    return REPRODUCED, counted[0]
