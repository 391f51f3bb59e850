"""The paper's fourteen claims, measured from a study's fits with errors over samples.

Every claim is decided by checks (:mod:`granular_sound.study.verdicts`): a statistic of the
fits of Eq. (7) (Omega_a(k), Gamma_a(k) in 1/t0, k in 1/d0), its standard error (the
jackknife over samples, the fit covariance, a regression's residuals: the largest defined)
and a stated rule. The statistics:

- IR limit Omega_a^IR(eps), k_a^IR(eps): where pi Gamma/Omega = 1 (Eq. 8), interpolated
  between the bracketing wave numbers (``analysis.fitting.ioffe_regel``).
- Phase speed v_a(k) = Omega_a(k)/k against the continuum limit v_a(0) of the moduli.
- Sound-softening dip, over the modes below the IR limit ordered by Omega: the first local
  minimum of v(Omega) from below (the first mode after which v rises: where the softening
  ends), refined by the parabola in (ln Omega, v) through it and its two neighbours when
  it is interior. Position Omega_dip (1/t0, the vertex; undefined when the
  minimum is the first or last point), depth 1 - v_min/v(0), rise (max_{Omega > Omega_dip}
  v - v_min)/v(0) (the hardening that makes the minimum a dip).
- Low-Omega attenuation exponent: the slope of ln Gamma against ln Omega (least squares,
  ``analysis.fitting.power_law_exponent``) over the modes below the IR limit with
  Omega <= Omega_c, Omega_c the frequency where the paper places the end of the Rayleigh
  regime (4e-2 for L, 3e-2 for T, Sec. III C); at least three modes.
- Gamma_a(k) against eps at fixed k, and pi Gamma/Omega of the Fig. 2 mode (k ~ 2.93).

Choices that select data (which eps bracket an IR limit, which modes enter a dip or an
exponent) are made once on the whole analysis and kept for the delete-one-sample
replicates and the delta-method derivatives, so that the errors measure the statistic,
not a change of selection. A statistic that some replicate cannot form (a minimum that is
not interior without one sample, a limit it does not bracket) is not resolved: the
samples do not agree that it exists.

Checks per claim (z = 2, step families with the Bonferroni factor):

- Omega_a^IR falls with eps: the change from the first to the last bracketed eps < 0, no
  step significantly > 0. Omega_T^IR < Omega_L^IR: Omega_L^IR - Omega_T^IR > 0 at each eps
  where both are bracketed.
- v_a(k_min) = v_a(0) at each eps: |v/v(0) - 1| <= z se + the dispersion over the lowest
  step of k, |v(k_2) - v(k_min)|/v(0); resolved below 5 % and when k_min < 0.3 k_dip.
- Dip at eps = 0: depth > 0, rise > 0, position = the paper's Omega (with its rounding);
  depth steps in eps not significantly > 0; depth at eps = 1 not significantly > 0,
  resolved when z se is below the depth at eps = 0; the other eps reported.
- Exponent: 3 at eps = 0, 2 at eps = 1, in [2, 3] between, steps not significantly > 0;
  resolved when z se <= 0.5.
- Gamma_a rises with eps at every k: the change from the lowest to the highest ok eps > 0,
  no step significantly < 0.
- Fig. 2 mode at eps = 1: pi Gamma/Omega > 1 (infinite when the VAF does not oscillate).
- k_a^IR(1) = the paper's 0.52 (L), 0.47 (T) with their rounding.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from granular_sound.study.verdicts import (
    Check,
    FitTable,
    Rule,
    choose_stderr,
    combine,
    decide,
    family_z,
    jackknife_stderr,
    propagated_stderr,
    rounding_sd,
)

__all__ = [
    "PAPER",
    "Plan",
    "make_plan",
    "statistics",
    "dip_statistics",
    "low_omega_exponent",
    "measure_claims",
]

#: The paper's numbers the claims compare with (units 1/t0, 1/d0) and their digits.
PAPER = {
    "dip_omega": {"L": (4e-2, 1), "T": (3e-2, 1)},  # softening ends, Sec. III C 1
    "k_ir_1": {"L": (0.52, 2), "T": (0.47, 2)},  # k_a^IR(eps = 1), Sec. III B
    "rayleigh": 3.0,  # Gamma ~ Omega^(D+1), D = 2
    "viscous": 2.0,  # Gamma ~ Omega^2
    "fig2_k": 2.93,
}
#: A test of v(k_min) = v(0) looser than this (relative) cannot tell v(0) from a dip.
V0_RESOLUTION = 0.05
#: An exponent measured to worse than this (z se) cannot tell 3 from 2.
EXPONENT_RESOLUTION = 0.5
MIN_POINTS = 3


@dataclass
class Plan:
    """Selections made on the whole analysis (indices into the FitTable's axes)."""

    ir_eps: dict = field(default_factory=dict)  # pol -> [ie] bracketed
    gap_eps: list = field(default_factory=list)  # [ie] bracketed for L and T
    v_k: dict = field(default_factory=dict)  # (pol, ie) -> (ik0, ik1 or None)
    dip_k: dict = field(default_factory=dict)  # (pol, ie) -> [ik] below the IR limit
    dip_eps: dict = field(default_factory=dict)  # pol -> [ie] with a depth
    expo_k: dict = field(default_factory=dict)  # (pol, ie) -> [ik]
    expo_eps: dict = field(default_factory=dict)  # pol -> [ie] with >= MIN_POINTS modes
    gamma_eps: dict = field(default_factory=dict)  # (pol, ik) -> [ie] ok
    fig2: tuple | None = None  # (ie, ik)


def _ir(t: FitTable, ie: int, ip: int):
    from granular_sound.analysis.fitting import ioffe_regel

    return ioffe_regel(t.k, t.omega[ie, ip], t.gamma[ie, ip], ok=t.ok[ie, ip])


def _eps_index(t: FitTable, value: float) -> int | None:
    hit = np.flatnonzero(np.abs(t.eps - value) <= 1e-9)
    return int(hit[0]) if hit.size else None


def make_plan(t: FitTable) -> Plan:
    """The selections of :class:`Plan` from the whole analysis."""
    p = Plan()
    for pol in t.pols:
        ip = t.pol_index(pol)
        p.ir_eps[pol] = [ie for ie in range(t.eps.size) if _ir(t, ie, ip).bracketed]
        p.dip_eps[pol], p.expo_eps[pol] = [], []
        om_c = PAPER["dip_omega"].get(pol, (math.nan, 1))[0]
        for ie in range(t.eps.size):
            m = t.below_ir(ie, ip)
            ks = [int(i) for i in np.flatnonzero(m)]
            p.dip_k[(pol, ie)] = ks
            if len(ks) >= 3:
                p.dip_eps[pol].append(ie)
            low = [i for i in ks if t.omega[ie, ip, i] <= om_c]
            p.expo_k[(pol, ie)] = low
            if len(low) >= MIN_POINTS:
                p.expo_eps[pol].append(ie)
            if m[0]:
                p.v_k[(pol, ie)] = (0, 1 if t.k.size > 1 and m[1] else None)
        for ik in range(t.k.size):
            p.gamma_eps[(pol, ik)] = [ie for ie in range(t.eps.size) if t.ok[ie, ip, ik]]
    if "L" in t.pols and "T" in t.pols:
        p.gap_eps = [ie for ie in p.ir_eps["L"] if ie in p.ir_eps["T"]]
    ie1 = _eps_index(t, 1.0)
    if ie1 is not None:
        p.fig2 = (ie1, int(np.argmin(np.abs(t.k - PAPER["fig2_k"]))))
    return p


def dip_statistics(omega, v, v0: float) -> dict:
    """Dip of the phase speed v(Omega) against v(0) (see the module docstring).

    Parameters: omega, v ``[n]`` (1/t0, d0/t0), any order; v0 (d0/t0).
    Returns a dict: depth (1 - v_min/v0), omega (position, NaN unless the minimum is
    interior), rise ((max above the minimum - v_min)/v0, 0 when the minimum is last),
    i_min (index in Omega order), n; all NaN for fewer than three points.
    """
    om = np.asarray(omega, dtype=np.float64)
    vv = np.asarray(v, dtype=np.float64)
    good = np.isfinite(om) & np.isfinite(vv) & (om > 0)
    om, vv = om[good], vv[good]
    order = np.argsort(om, kind="stable")
    om, vv = om[order], vv[order]
    n = int(om.size)
    nan = math.nan
    if n < 3:
        return dict(depth=nan, omega=nan, rise=nan, i_min=-1, n=n)
    # the first local minimum from below: where the softening ends (at high k the phase
    # speed may fall again towards the band edge, which is no sound-softening dip)
    rises = np.flatnonzero(np.diff(vv) > 0)
    i = int(rises[0]) if rises.size else n - 1
    pos, v_min = nan, float(vv[i])
    if 0 < i < n - 1:
        x = np.log(om[i - 1:i + 2])
        c2, c1, c0 = np.polyfit(x, vv[i - 1:i + 2], 2)
        if c2 > 0:
            xv = -c1 / (2.0 * c2)
            pos, v_min = float(np.exp(xv)), float(c0 - c1 * c1 / (4.0 * c2))
    rise = float(np.max(vv[i:]) - v_min) / v0 if i < n - 1 else 0.0
    return dict(depth=1.0 - v_min / v0, omega=pos, rise=rise, i_min=i, n=n)


def low_omega_exponent(omega, gamma):
    """(exponent, regression standard error, n) of Gamma ~ Omega^p by least squares in
    log-log (``analysis.fitting.power_law_exponent``); NaN below three points."""
    from granular_sound.analysis.fitting import power_law_exponent

    om = np.asarray(omega, dtype=np.float64)
    ga = np.asarray(gamma, dtype=np.float64)
    pl = power_law_exponent(om, ga)
    if pl.n_points < MIN_POINTS:
        return math.nan, math.nan, pl.n_points
    return pl.exponent, pl.exponent_err, pl.n_points


def _kept(t: FitTable, ie: int, ip: int, ks: Sequence[int]) -> list[int]:
    """The planned modes whose fit is ok in this table (a replicate may lose some)."""
    return [i for i in ks if t.ok[ie, ip, i] and np.isfinite(t.omega[ie, ip, i])]


def statistics(t: FitTable, plan: Plan) -> dict:
    """Every statistic of the claims, keyed by tuples such as ("omega_ir", "L", ie)."""
    out: dict = {}
    nan = math.nan
    for pol in t.pols:
        ip = t.pol_index(pol)
        v0 = float(t.v0[pol])
        # IR limits (Eq. 8)
        for ie in range(t.eps.size):
            ir = _ir(t, ie, ip)
            out[("omega_ir", pol, ie)] = ir.omega_ir if ir.bracketed else nan
            out[("k_ir", pol, ie)] = ir.k_ir if ir.bracketed else nan
        br = plan.ir_eps.get(pol, [])
        for a, b in zip(br[:-1], br[1:], strict=True):
            out[("ir_step", pol, a, b)] = out[("omega_ir", pol, b)] - out[("omega_ir", pol, a)]
        if len(br) >= 2:
            out[("ir_change", pol)] = out[("omega_ir", pol, br[-1])] - \
                out[("omega_ir", pol, br[0])]
        # phase speed at the lowest k against v(0)
        for ie in range(t.eps.size):
            if (pol, ie) in plan.v_k:
                ik0 = plan.v_k[(pol, ie)][0]
                ok = t.ok[ie, ip, ik0]
                v = t.omega[ie, ip, ik0] / t.k[ik0]
                out[("v_dev", pol, ie)] = v / v0 - 1.0 if ok else nan
            # dips
            ks = _kept(t, ie, ip, plan.dip_k.get((pol, ie), []))
            d = dip_statistics(t.omega[ie, ip, ks], t.omega[ie, ip, ks] / t.k[ks], v0)
            out[("dip_depth", pol, ie)] = d["depth"]
            out[("dip_omega", pol, ie)] = d["omega"]
            out[("dip_rise", pol, ie)] = d["rise"]
            # low-Omega exponent
            ks = _kept(t, ie, ip, plan.expo_k.get((pol, ie), []))
            out[("expo", pol, ie)] = low_omega_exponent(t.omega[ie, ip, ks],
                                                        t.gamma[ie, ip, ks])[0]
        for name, key in (("dip", "dip_depth"), ("expo", "expo")):
            es = plan.dip_eps.get(pol, []) if name == "dip" else plan.expo_eps.get(pol, [])
            for a, b in zip(es[:-1], es[1:], strict=True):
                out[(f"{name}_step", pol, a, b)] = out[(key, pol, b)] - out[(key, pol, a)]
        # Gamma against eps at each k
        for ik in range(t.k.size):
            es = plan.gamma_eps.get((pol, ik), [])
            if len(es) < 2:
                continue
            g = [t.gamma[ie, ip, ik] if t.ok[ie, ip, ik] else nan for ie in es]
            out[("gamma_change", pol, ik)] = g[-1] - g[0]
            for j in range(len(es) - 1):
                out[("gamma_step", pol, ik, es[j], es[j + 1])] = g[j + 1] - g[j]
        # the Fig. 2 mode at eps = 1
        if plan.fig2 is not None:
            ie, ik = plan.fig2
            om, ga = t.omega[ie, ip, ik], t.gamma[ie, ip, ik]
            if "no oscillation" in str(t.reason[ie, ip, ik]):
                out[("fig2_ratio", pol)] = math.inf
            elif np.isfinite(om) and np.isfinite(ga) and om > 0:
                out[("fig2_ratio", pol)] = float(np.pi * ga / om)
            else:
                out[("fig2_ratio", pol)] = nan
    if "L" in t.pols and "T" in t.pols:
        for ie in plan.gap_eps:
            out[("ir_gap", ie)] = out[("omega_ir", "L", ie)] - out[("omega_ir", "T", ie)]
    return out


# ------------------------------------------------------------------------------ claims
@dataclass
class _Errors:
    values: dict
    fit: dict
    replicates: list  # [dict] per replicate (sample left out)
    n_samples: int

    def fill(self, c: Check, key) -> Check:
        """Value, errors and verdict of the statistic ``key``. A statistic that some
        delete-one replicate cannot form (an interior minimum, a bracketed limit) is not
        resolved: the samples do not agree that it exists."""
        c.value = float(self.values.get(key, math.nan))
        c.stderr_fit = float(self.fit.get(key, math.nan))
        missing = []
        reason = "one sample" if self.n_samples < 2 else "no delete-one replicates"
        if len(self.replicates) >= 2:
            reason = ""
            th = [float(r.get(key, math.nan)) for r in self.replicates]
            c.stderr_samples = jackknife_stderr(th)
            missing = [i for i, x in enumerate(th) if math.isnan(x)]
            if missing:
                reason = "undefined without sample " + ", ".join(f"s{i}" for i in missing)
        choose_stderr(c, self.n_samples, reason)
        decide(c)
        if missing and c.counted and not math.isnan(c.value):
            c.verdict = "not resolved"
            c.reason = (f"{reason}: the samples do not agree that it exists"
                        + (f"; {c.reason}" if c.reason else ""))
        return c


def _pm(v: float, se: float) -> str:
    if not np.isfinite(v):
        return "inf" if v == math.inf else "n/a"
    if not np.isfinite(se):
        return f"{v:.4g} +- ?"
    return f"{v:.4g} +- {se:.2g}"


def _claim(claim: str, paper: str, checks: list[Check], resolvable: str, n_samples: int,
           measured: str | None = None) -> dict:
    verdict, dec = combine(checks)
    if not str(resolvable).startswith("yes"):
        verdict = "not resolved"
    if measured is None:
        measured = "; ".join(f"{c.name}: {_pm(c.value, c.stderr)}" for c in checks
                             if not c.step) or "no data"
    d = dict(claim=claim, paper=paper, measured=measured, verdict=verdict,
             resolvable=resolvable, n_samples=int(n_samples))
    if dec is None:
        d.update(value=None, stderr=None, stderr_method="", expected="", tolerance=None,
                 criterion="", decisive="", reason="no check could be made")
    else:
        dd = dec.as_dict()
        d.update(value=dd["value"], stderr=dd["stderr"], stderr_method=dd["stderr_method"],
                 expected=dd["expected"], tolerance=dd["tolerance"],
                 criterion=dd["criterion"], decisive=dec.name,
                 reason=dec.reason if dec.verdict != "reproduced" else "")
    d["checks"] = [c.as_dict() for c in checks]
    return d


def measure_claims(ds, mod: Mapping, cfg, lx: float,
                   replicates: Sequence[tuple] = ()) -> list[dict]:
    """The fourteen claims of the paper, each with its checks, errors and verdict.

    Parameters
    ----------
    ds : the analysis Dataset of all samples (``analysis.dataset.analyze_runs``).
    mod : moduli averaged over samples (``v_l``, ``v_t``, ``v_l_stderr``, ``v_t_stderr``).
    cfg : the StudyConfig; lx : box length (d0), k_min = 2 pi / lx.
    replicates : ``[(ds_i, mod_i)]``, the analysis and moduli without sample i, for the
        jackknife over samples (none: errors from the fits only).

    Returns a list of JSON-able dicts with keys claim, paper, measured, verdict, resolvable,
    value, stderr, stderr_method, n_samples, expected, tolerance, criterion, decisive,
    reason and checks (every check as :meth:`Check.as_dict`).
    """
    table = FitTable.from_dataset(ds, mod)
    plan = make_plan(table)
    values = statistics(table, plan)
    fit = propagated_stderr(lambda t: statistics(t, plan), table)
    reps = [statistics(FitTable.from_dataset(d, m, like=table), plan) for d, m in replicates]
    n_s = max(table.n_samples, len(replicates))
    err = _Errors(values, fit, reps, n_s)
    eps, k = table.eps, table.k
    k_min = 2 * math.pi / lx
    ie0, ie1 = _eps_index(table, 0.0), _eps_index(table, 1.0)
    claims = []

    def chk(name, key, rule, *, step=False, note="", reason="", **where):
        c = Check(name=name, value=math.nan, rule=rule, step=step, note=note, reason=reason,
                  where=where)
        return err.fill(c, key)

    def e_(ie):
        return float(eps[ie])

    # 1. IR limits fall with eps (Fig. 5)
    for pol in table.pols:
        br = plan.ir_eps[pol]
        checks = []
        if len(br) >= 2:
            checks.append(chk(
                f"Omega^IR(eps={e_(br[-1]):g}) - Omega^IR(eps={e_(br[0]):g})",
                ("ir_change", pol), Rule("less", 0.0, expected="< 0"), pol=pol))
            z = family_z(len(br) - 1)
            for a, b in zip(br[:-1], br[1:], strict=True):
                checks.append(chk(f"step eps {e_(a):g} -> {e_(b):g}", ("ir_step", pol, a, b),
                                  Rule("not_greater", 0.0, z=z, expected="<= 0 (no rise)"),
                                  step=True, pol=pol, eps_from=e_(a), eps_to=e_(b)))
        for ie in br:
            checks.append(chk(f"Omega^IR(eps={e_(ie):g})", ("omega_ir", pol, ie),
                              Rule("info"), pol=pol, eps=e_(ie)))
        claims.append(_claim(
            f"Omega_{pol}^IR decreases with eps", "monotonic decrease (Fig. 5)", checks,
            "yes" if len(br) >= 2 else "k range does not bracket pi Gamma/Omega = 1 for "
            "most eps", n_s,
            measured=", ".join(f"eps={e_(ie):g}: {_pm(c.value, c.stderr)}" for ie, c in
                               zip(br, [c for c in checks if c.rule.kind == "info"],
                                   strict=True)) or "no eps bracketed"))
    # 2. Omega_T^IR < Omega_L^IR at every eps
    if "L" in table.pols and "T" in table.pols:
        checks = [chk(f"Omega_L^IR - Omega_T^IR at eps={e_(ie):g}", ("ir_gap", ie),
                      Rule("greater", 0.0, expected="> 0"), eps=e_(ie))
                  for ie in plan.gap_eps]
        claims.append(_claim(
            "Omega_T^IR < Omega_L^IR", "at every eps", checks,
            "yes" if checks else "needs both IR limits inside the k range", n_s,
            measured="; ".join(f"eps={c.where['eps']:g}: L - T = {_pm(c.value, c.stderr)}"
                               for c in checks) or "no eps with both bracketed"))
    # 3. v at the lowest k equals v(0) for every eps
    for pol in table.pols:
        ip = table.pol_index(pol)
        checks = []
        for ie in range(eps.size):
            if (pol, ie) not in plan.v_k:
                continue
            ik0, ik1 = plan.v_k[(pol, ie)]
            if ik1 is not None:
                allow = abs(table.omega[ie, ip, ik1] / k[ik1] - table.omega[ie, ip, ik0]
                            / k[ik0]) / table.v0[pol]
                note = (f"allowance = abs(v(k={k[ik1]:.4g}) - v(k={k[ik0]:.4g})) / v(0), "
                        "the dispersion over the lowest step of k")
            else:
                allow, note = 0.0, "no second wave number below the IR limit: no allowance"
            checks.append(chk(f"v(k_min)/v(0) - 1 at eps={e_(ie):g}", ("v_dev", pol, ie),
                              Rule("equal", 0.0, allowance=float(allow),
                                   max_tolerance=V0_RESOLUTION, expected="0"),
                              note=note, pol=pol, eps=e_(ie), k=float(k[ik0])))
        k_dip = PAPER["dip_omega"].get(pol, (math.nan, 1))[0] / table.v0[pol]
        if not checks:
            res = "no mode at the lowest k below the IR limit"
        elif k_min < 0.3 * k_dip:
            res = "yes"
        else:
            res = (f"no: the claim concerns Omega -> 0, and k_min = {k_min:.3g} is not well "
                   f"below the paper's dip (k ~ {k_dip:.3g}), where v still softens; needs "
                   "N >~ 2^18")
        claims.append(_claim(
            f"v_{pol} at the lowest k is independent of eps and equals v_{pol}(0)",
            "phase speeds converge to v(0) for all eps (Figs. 6a, 7a)", checks, res, n_s,
            measured="; ".join(f"eps={c.where['eps']:g}: {_pm(c.value, c.stderr)}"
                               for c in checks)
            + f" (v_{pol}(0) = {_pm(table.v0[pol], table.v0_err.get(pol, math.nan))} from "
              f"the moduli, k_min = {k[0]:.4g})"))
    # 4. the dip at eps = 0 and its disappearance with eps
    for pol in table.pols:
        om_dip, dig = PAPER["dip_omega"].get(pol, (math.nan, 1))
        checks = []
        es = plan.dip_eps.get(pol, [])
        depth0 = values.get(("dip_depth", pol, ie0), math.nan) if ie0 is not None else math.nan
        if ie0 is not None and ie0 in es:
            ks = plan.dip_k[(pol, ie0)]
            ip = table.pol_index(pol)
            d = dip_statistics(table.omega[ie0, ip, ks], table.omega[ie0, ip, ks] / k[ks],
                               table.v0[pol])
            om_sorted = np.sort(table.omega[ie0, ip, ks])
            why = ""
            if d["i_min"] == 0:
                why = (f"the minimum is the lowest measured Omega = {om_sorted[0]:.3g}: the "
                       "dip lies at or below it")
            elif d["i_min"] == d["n"] - 1:
                why = (f"the minimum is the highest Omega below the IR limit "
                       f"({om_sorted[-1]:.3g}): no hardening seen")
            checks.append(chk("depth 1 - v_min/v(0) at eps=0", ("dip_depth", pol, ie0),
                              Rule("greater", 0.0, expected="> 0 (below v(0))"),
                              pol=pol, eps=0.0))
            checks.append(chk("rise after the minimum at eps=0", ("dip_rise", pol, ie0),
                              Rule("greater", 0.0, expected="> 0 (hardening)"),
                              reason=why if d["i_min"] == d["n"] - 1 else "",
                              pol=pol, eps=0.0))
            checks.append(chk("position Omega_dip at eps=0", ("dip_omega", pol, ie0),
                              Rule("equal", om_dip, ref_sd=rounding_sd(om_dip, dig),
                                   expected=f"{om_dip:g}"), reason=why, pol=pol, eps=0.0))
        z = family_z(max(len(es) - 1, 1))
        for a, b in zip(es[:-1], es[1:], strict=True):
            checks.append(chk(f"depth step eps {e_(a):g} -> {e_(b):g}",
                              ("dip_step", pol, a, b),
                              Rule("not_greater", 0.0, z=z, expected="<= 0 (no deepening)"),
                              step=True, pol=pol, eps_from=e_(a), eps_to=e_(b)))
        if ie1 is not None and ie1 in es:
            checks.append(chk("depth at eps=1", ("dip_depth", pol, ie1),
                              Rule("not_greater", 0.0, max_tolerance=max(depth0, 0.0)
                                   if np.isfinite(depth0) else 0.0,
                                   expected="<= 0 (gone)"),
                              note="resolved when z se is below the depth at eps = 0",
                              reason="" if np.isfinite(depth0) and depth0 > 0 else
                              "no dip at eps = 0 to compare with",
                              pol=pol, eps=1.0))
        for ie in es:
            if ie in (ie0, ie1):
                continue
            checks.append(chk(f"depth at eps={e_(ie):g}", ("dip_depth", pol, ie), Rule("info"),
                              pol=pol, eps=e_(ie)))
        for ie in es:
            if ie == ie0:
                continue
            checks.append(chk(f"position at eps={e_(ie):g}", ("dip_omega", pol, ie),
                              Rule("info"), pol=pol, eps=e_(ie)))
        v0 = table.v0[pol]
        k_dip = om_dip / v0
        res = "yes" if k_min < 0.3 * k_dip else (
            f"no: the paper's dip sits at Omega ~ {om_dip:g} (k ~ {k_dip:.3g}), not far enough "
            f"above this box's k_min = {k_min:.3g}; needs N >~ 2^18")
        parts = []
        for ie in es:
            dd, pp = (values[("dip_depth", pol, ie)], values[("dip_omega", pol, ie)])
            cd = next((c for c in checks if c.where.get("eps") == e_(ie)
                       and c.name.startswith("depth")), None)
            cp = next((c for c in checks if c.where.get("eps") == e_(ie)
                       and c.name.startswith("position")), None)
            parts.append(f"eps={e_(ie):g}: depth {_pm(dd, cd.stderr if cd else math.nan)}, "
                         f"at Omega {_pm(pp, cp.stderr if cp else math.nan)}")
        claims.append(_claim(
            f"sound-softening dip in v_{pol} at eps = 0, vanishing as eps grows",
            f"dip at Omega_{pol} ~ {om_dip:g}; depth decreases with eps, gone at eps = 1",
            checks, res, n_s, measured="; ".join(parts) or "too few modes below the IR limit"))
    # 5. low-Omega exponent of Gamma: 3 at eps = 0, 2 at eps = 1, crossing over between
    for pol in table.pols:
        ip = table.pol_index(pol)
        om_c = PAPER["dip_omega"].get(pol, (math.nan, 1))[0]
        es = plan.expo_eps.get(pol, [])
        checks = []
        for ie in es:
            ks = plan.expo_k[(pol, ie)]
            _, se_reg, n = low_omega_exponent(table.omega[ie, ip, ks], table.gamma[ie, ip, ks])
            if ie == ie0:
                rule = Rule("equal", PAPER["rayleigh"], max_tolerance=EXPONENT_RESOLUTION,
                            expected="3 (Rayleigh, 2D)")
            elif ie == ie1:
                rule = Rule("equal", PAPER["viscous"], max_tolerance=EXPONENT_RESOLUTION,
                            expected="2 (viscous)")
            else:
                rule = Rule("within", PAPER["viscous"], PAPER["rayleigh"],
                            max_tolerance=EXPONENT_RESOLUTION, expected="in [2, 3] (crossover)")
            c = Check(name=f"exponent at eps={e_(ie):g}", value=math.nan, rule=rule,
                      stderr_regression=se_reg,
                      note=f"{n} modes, Omega {table.omega[ie, ip, ks].min():.3g} .. "
                           f"{table.omega[ie, ip, ks].max():.3g}",
                      where=dict(pol=pol, eps=e_(ie), n_points=int(n)))
            checks.append(err.fill(c, ("expo", pol, ie)))
        z = family_z(max(len(es) - 1, 1))
        for a, b in zip(es[:-1], es[1:], strict=True):
            checks.append(chk(f"exponent step eps {e_(a):g} -> {e_(b):g}",
                              ("expo_step", pol, a, b),
                              Rule("not_greater", 0.0, z=z, expected="<= 0"), step=True,
                              pol=pol, eps_from=e_(a), eps_to=e_(b)))
        n0 = len(plan.expo_k.get((pol, ie0), [])) if ie0 is not None else 0
        res = "yes" if (ie0 is not None and n0 >= MIN_POINTS) else (
            f"no: {n0} mode(s) below the IR limit with Omega <= {om_c:g} at eps = 0 (needs "
            f"{MIN_POINTS}; k_min = {k_min:.3g}): the Rayleigh regime needs larger N")
        claims.append(_claim(
            f"low-Omega attenuation exponent of Gamma_{pol}",
            "3 (Rayleigh, 2D) at eps = 0, crossing over to 2 as eps grows", checks, res, n_s,
            measured="; ".join(f"eps={c.where['eps']:g}: {_pm(c.value, c.stderr)} "
                               f"({c.where['n_points']} modes)" for c in checks if not c.step)
            or f"fewer than {MIN_POINTS} modes with Omega <= {om_c:g} at every eps"))
    # 6. Gamma rises with eps at every k
    for pol in table.pols:
        ks = [ik for ik in range(k.size) if len(plan.gamma_eps.get((pol, ik), [])) >= 2]
        m = sum(len(plan.gamma_eps[(pol, ik)]) - 1 for ik in ks)
        z = family_z(max(m, 1))
        checks = []
        for ik in ks:
            es = plan.gamma_eps[(pol, ik)]
            checks.append(chk(f"Gamma(eps={e_(es[-1]):g}) - Gamma(eps={e_(es[0]):g}) at "
                              f"k={k[ik]:.4g}", ("gamma_change", pol, ik),
                              Rule("greater", 0.0, expected="> 0"), pol=pol, k=float(k[ik])))
        for ik in ks:
            es = plan.gamma_eps[(pol, ik)]
            for a, b in zip(es[:-1], es[1:], strict=True):
                checks.append(chk(f"step eps {e_(a):g} -> {e_(b):g} at k={k[ik]:.4g}",
                                  ("gamma_step", pol, ik, a, b),
                                  Rule("not_less", 0.0, z=z, expected=">= 0"), step=True,
                                  pol=pol, k=float(k[ik]), eps_from=e_(a), eps_to=e_(b)))
        main = [c for c in checks if not c.step]
        steps = [c for c in checks if c.step]
        n_up = sum(c.verdict == "reproduced" for c in main)
        n_down = sum(c.verdict == "not reproduced" for c in steps)
        claims.append(_claim(
            f"Gamma_{pol} increases with eps at every k", "at every Omega (Figs. 6b, 7b)",
            checks, "yes", n_s,
            measured=f"significant rise from the lowest to the highest eps at {n_up} of "
                     f"{len(main)} wave numbers; {n_down} of {len(steps)} steps in eps "
                     f"significantly downwards (z = {z:.3g})"))
    # 7. the Fig. 2 mode is overdamped at eps = 1
    if plan.fig2 is not None:
        ie, ik = plan.fig2
        checks = []
        for pol in table.pols:
            ip = table.pol_index(pol)
            reason = str(table.reason[ie, ip, ik])
            checks.append(chk(f"pi Gamma/Omega of {pol}", ("fig2_ratio", pol),
                              Rule("greater", 1.0, expected="> 1 (beyond the IR limit)"),
                              note=f"fit: {reason}" if reason else "", pol=pol,
                              k=float(k[ik]), eps=1.0))
        claims.append(_claim(
            f"at k ~ 2.93 (here {k[ik]:.3f}) and eps = 1 the VAFs are overdamped",
            "no oscillation (Fig. 2, triangles)", checks, "yes", n_s,
            measured="; ".join(f"{c.where['pol']}: pi Gamma/Omega = {_pm(c.value, c.stderr)}"
                               + (f" ({c.note[5:]})" if c.note else "") for c in checks)))
    # 8. k_IR at eps = 1
    if ie1 is not None:
        for pol in table.pols:
            ref, dig = PAPER["k_ir_1"].get(pol, (math.nan, 2))
            c = chk(f"k_{pol}^IR(1)", ("k_ir", pol, ie1),
                    Rule("equal", ref, ref_sd=rounding_sd(ref, dig), expected=f"{ref:g}"),
                    reason="" if ie1 in plan.ir_eps[pol] else
                    "not bracketed by the measured k", pol=pol, eps=1.0)
            br = ie1 in plan.ir_eps[pol]
            claims.append(_claim(
                f"k_{pol}^IR(eps = 1) ~ {ref}", f"{ref} / d0", [c],
                "yes" if k_min < ref / 3 else "no: k_min too large", n_s,
                measured=f"k_{pol}^IR(1) = {_pm(c.value, c.stderr)}" if br else
                "not bracketed by the measured k"))
    return claims
