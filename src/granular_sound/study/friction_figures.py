"""Figures of the friction study: frictional disks that rotate, several (k_t/k_n, eta_t/eta_n).

Each friction point is a :class:`FrictionPoint`: its stiffness and damping ratios, its
analysis Dataset (``analysis.analyze_runs``, dims ``eps``, ``pol``, ``k``, ``time``,
``omega``; pols "L", "T" and, with friction, "R") and the continuum speeds of its moduli.
The frictionless reference point (k_t = eta_t = 0) has no "R" polarisation.

Figures (every function writes ``stem.png`` and ``stem.pdf`` in the package's paper style
via ``figures._save`` and returns the (closed) matplotlib Figure, whose artists can still be
inspected):

- :func:`fig_dispersion`: a 2 x 3 grid, columns L, T, R. Top: the fitted frequencies
  Omega(k) (1/t0) with their standard errors, against k (1/d0); bottom: the damping rates
  Gamma(k) (1/t0). Log-log axes, only trustworthy fits (``fit_ok``). Colour and marker
  per friction point, line style per eps. Optional reference: the triangular crystal's
  branches, dashed black in the top row.
- :func:`fig_phase_speed`: the phase speed Omega/k divided by the point's continuum speed
  v(0) (v_l for L, v_t for T; dimensionless) against k (1/d0, log axis), columns L, T;
  a dotted line at 1.
- :func:`fig_ioffe_regel`: the Ioffe-Regel limits k_IR (1/d0, top row) and Omega_IR
  (1/t0, bottom row) against eta_t/eta_n, columns L, T, R, one line per (k_t/k_n, eps).
  Filled markers: the limit is bracketed by the measured k range (Eq. 8 interpolated);
  open markers: it is not, drawn at the measured bound it lies beyond (the largest fitted
  k when pi Gamma/Omega < 1 everywhere, the smallest when it is >= 1 everywhere; Omega at
  that k).
- :func:`fig_rotational_vaf`: the rotational VAF C_R(k, t) (dimensionless) against t (t0),
  one panel per eps, of every point with an R polarisation at the k nearest ``k_target``,
  with its standard-error band and, dashed, the fitted exp(-Gamma t) cos(Omega t).
- :func:`fig_rotational_dos`: densities of states g(omega) (normalised to 1, units t0)
  against omega (1/t0), linear axes.

Each data artist carries a ``gid`` naming what it shows (see the functions), so that a test
or a caller can find it. Points whose Dataset lacks a polarisation or an eps value are
skipped in that panel; NaN fits and fits with ``fit_ok`` False are not drawn.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from granular_sound.study.figures import _curve, _pol_index, _save, nearest_k, paper_style

if TYPE_CHECKING:  # pragma: no cover
    import xarray as xr

__all__ = [
    "FrictionPoint",
    "fig_dispersion",
    "fig_phase_speed",
    "fig_ioffe_regel",
    "fig_rotational_vaf",
    "fig_rotational_dos",
]

POLS = ("L", "T", "R")
MARKERS = "os^vD<>ph"
LINESTYLES = ("-", "--", ":", "-.")
#: Relative tolerance for matching a requested eps to a Dataset's eps coordinate.
EPS_RTOL = 1e-9


@dataclass(frozen=True, eq=False)
class FrictionPoint:
    """One friction point of the study and its analysis.

    ``eq=False``: points compare (and hash) by identity; a Dataset has no truth value.
    """

    kt: float  # k_t / k_n
    etat: float  # eta_t / eta_n
    ds: xr.Dataset  # its analysis (analyze_runs)
    v0: dict  # continuum speeds {"v_l": float, "v_t": float} (d0/t0) of its moduli

    def __post_init__(self) -> None:
        object.__setattr__(self, "kt", float(self.kt))
        object.__setattr__(self, "etat", float(self.etat))

    @property
    def label(self) -> str:
        if self.kt == 0.0 and self.etat == 0.0:
            return "frictionless"
        return f"k_t/k_n = {self.kt:g}, eta_t/eta_n = {self.etat:g}"

    @property
    def pols(self) -> list[str]:
        return [str(p) for p in self.ds["pol"].values]


# ----------------------------------------------------------------------------- helpers
def _eps_list(eps) -> list[float]:
    return [float(e) for e in np.atleast_1d(np.asarray(eps, dtype=float))]


def _eps_index(ds, e: float) -> int | None:
    """Index of eps value ``e`` in ``ds`` (relative EPS_RTOL), None when it is missing."""
    have = np.asarray(ds["eps"].values, dtype=float)
    hit = np.flatnonzero(np.isclose(have, e, rtol=EPS_RTOL, atol=1e-14))
    return int(hit[0]) if hit.size else None


def _index(point: FrictionPoint, e: float, pol: str) -> tuple[int, int] | None:
    if pol not in point.pols:
        return None
    ie = _eps_index(point.ds, e)
    if ie is None:
        return None
    return ie, _pol_index(point.ds, pol)


def _style(i_point: int, i_eps: int) -> dict:
    return dict(color=f"C{i_point % 9}", marker=MARKERS[i_point % len(MARKERS)],
                ls=LINESTYLES[i_eps % len(LINESTYLES)])


def _values(ds, name: str, ie: int, ip: int) -> np.ndarray:
    return np.asarray(ds[name].isel(eps=ie, pol=ip).transpose("k").values, dtype=float)


def _fitted(ds, ie: int, ip: int, *names: str) -> np.ndarray:
    """Mask over k: fit_ok and every named variable finite and > 0 (drawable on log axes)."""
    m = np.asarray(ds["fit_ok"].isel(eps=ie, pol=ip).transpose("k").values, dtype=bool).copy()
    m &= np.isfinite(np.asarray(ds["k"].values, dtype=float))
    for name in names:
        v = _values(ds, name, ie, ip)
        m &= np.isfinite(v) & (v > 0)
    return m


def _err(ds, name: str, ie: int, ip: int, mask: np.ndarray) -> np.ndarray:
    if name not in ds:
        return np.zeros(int(mask.sum()))
    e = _values(ds, name, ie, ip)[mask]
    return np.where(np.isfinite(e) & (e >= 0), e, 0.0)


def _legend(ax, points: Sequence[FrictionPoint], eps: Sequence[float]) -> None:
    """Legend of proxies: colour/marker per point, line style per eps."""
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=f"C{i % 9}", marker=MARKERS[i % len(MARKERS)], ls="",
                      mfc="none", label=p.label) for i, p in enumerate(points)]
    if len(eps) > 1:
        handles += [Line2D([], [], color="0.4", ls=LINESTYLES[j % len(LINESTYLES)],
                           label=f"eps = {e:g}") for j, e in enumerate(eps)]
    elif eps:
        handles += [Line2D([], [], color="none", label=f"eps = {eps[0]:g}")]
    if handles:
        ax.legend(handles=handles, loc="best")


def _stderr(ds, ie: int, ip: int, ik: int) -> np.ndarray:
    """vaf_stderr on the times ``_curve`` keeps (finite vaf and time)."""
    t = np.asarray(ds["time"].values, dtype=float)
    y = np.asarray(ds["vaf"].isel(eps=ie, pol=ip, k=ik).values, dtype=float)
    s = np.asarray(ds["vaf_stderr"].isel(eps=ie, pol=ip, k=ik).values, dtype=float)
    return s[np.isfinite(y) & np.isfinite(t)]


def _gid(kind: str, i_point: int, e: float, pol: str) -> str:
    return f"{kind}|p{i_point}|eps={e:g}|{pol}"


# ----------------------------------------------------------------------------- figures
def fig_dispersion(points: Sequence[FrictionPoint], eps, stem, crystal: dict | None = None):
    """Omega(k) (top) and Gamma(k) (bottom), columns L, T, R, log-log, ``fit_ok`` only.

    ``eps``: one value or several; a point lacking one (or lacking a pol) is skipped there.
    ``crystal``: optional {pol: (k [1/d0], omega [1/t0])}, dashed black in the top row.
    gids: ``"omega|p<i>|eps=<e>|<pol>"`` and ``"gamma|..."`` on the data lines (i: index in
    ``points``), ``"crystal|<pol>"`` on the reference lines.
    """
    eps = _eps_list(eps)
    with paper_style() as plt:
        fig, axes = plt.subplots(2, 3, figsize=(7.0, 4.6), sharex="col",
                                 layout="constrained")
        for col, pol in enumerate(POLS):
            top, bot = axes[0, col], axes[1, col]
            for i, p in enumerate(points):
                k = np.asarray(p.ds["k"].values, dtype=float)
                for j, e in enumerate(eps):
                    idx = _index(p, e, pol)
                    if idx is None:
                        continue
                    ie, ip = idx
                    st = _style(i, j)
                    for ax, name, kind in ((top, "fit_omega", "omega"),
                                           (bot, "fit_gamma", "gamma")):
                        m = _fitted(p.ds, ie, ip, name)
                        if not m.any():
                            continue
                        order = np.argsort(k[m])
                        y = _values(p.ds, name, ie, ip)[m][order]
                        yerr = _err(p.ds, name + "_err", ie, ip, m)[order]
                        cont = ax.errorbar(k[m][order], y, yerr=yerr, mfc="none", mew=0.6,
                                           lw=0.7, capsize=1.5, elinewidth=0.5, **st)
                        cont.lines[0].set_gid(_gid(kind, i, e, pol))
            if crystal and pol in crystal:
                ck, com = (np.asarray(a, dtype=float).ravel() for a in crystal[pol])
                good = np.isfinite(ck) & np.isfinite(com) & (ck > 0) & (com > 0)
                if good.any():
                    order = np.argsort(ck[good])
                    (line,) = top.plot(ck[good][order], com[good][order], "k--", lw=0.7,
                                       zorder=0)
                    line.set_gid(f"crystal|{pol}")
            top.set_title(f"({'abc'[col]}) {pol}", loc="left")
            bot.set_title(f"({'def'[col]}) {pol}", loc="left")
            top.set_ylabel(f"Omega_{pol} (1/t0)")
            bot.set_ylabel(f"Gamma_{pol} (1/t0)")
            bot.set_xlabel("k (1/d0)")
            for ax in (top, bot):
                ax.set_xscale("log")
                ax.set_yscale("log")
        _legend(axes[0, 0], points, eps)
        _save(fig, stem)
        return fig


def fig_phase_speed(points: Sequence[FrictionPoint], eps, stem):
    """Omega/k over v(0) against k, columns L (v_l) and T (v_t), ``fit_ok`` only.

    A point whose ``v0`` lacks the speed (or holds a non-positive one) is skipped in that
    column. gids: ``"speed|p<i>|eps=<e>|<pol>"``, ``"unity|<pol>"`` on the line at 1.
    """
    eps = _eps_list(eps)
    with paper_style() as plt:
        fig, axes = plt.subplots(1, 2, figsize=(6.8, 2.8), sharey=True, layout="constrained")
        for col, (pol, key) in enumerate((("L", "v_l"), ("T", "v_t"))):
            ax = axes[col]
            for i, p in enumerate(points):
                v0 = float(p.v0.get(key, math.nan)) if p.v0 else math.nan
                if not (np.isfinite(v0) and v0 > 0):
                    continue
                k = np.asarray(p.ds["k"].values, dtype=float)
                for j, e in enumerate(eps):
                    idx = _index(p, e, pol)
                    if idx is None:
                        continue
                    ie, ip = idx
                    m = _fitted(p.ds, ie, ip, "fit_omega") & (k > 0)
                    if not m.any():
                        continue
                    order = np.argsort(k[m])
                    v = _values(p.ds, "fit_omega", ie, ip)[m][order] / k[m][order]
                    (line,) = ax.plot(k[m][order], v / v0, mfc="none", mew=0.6, lw=0.7,
                                      **_style(i, j))
                    line.set_gid(_gid("speed", i, e, pol))
            ax.axhline(1.0, color="k", ls=":", lw=0.7, gid=f"unity|{pol}")
            ax.set_xscale("log")
            ax.set_xlabel("k (1/d0)")
            ax.set_title(f"({'ab'[col]}) {pol} mode", loc="left")
            ax.set_ylabel(f"v_{pol}(k) / v_{pol}(0)")
        _legend(axes[0], points, eps)
        _save(fig, stem)
        return fig


def _ir_value(ds, ie: int, ip: int) -> tuple[float, float, bool]:
    """(k_IR, Omega_IR, bracketed); unbracketed: the measured bound the limit lies beyond."""
    def at(name):
        return ds[name].isel(eps=ie, pol=ip).values

    br = bool(at("ir_bracketed"))
    k_ir = float(at("k_ir"))
    om_ir = float(at("omega_ir"))
    if br and np.isfinite(k_ir) and np.isfinite(om_ir):
        return k_ir, om_ir, True
    bound = math.nan
    for name in ("ir_k_lo", "ir_k_hi"):  # lo only: above the largest k; hi only: below
        if name in ds:
            b = float(at(name))
            if np.isfinite(b):
                bound = b
                break
    if not np.isfinite(bound):
        return math.nan, math.nan, False
    k = np.asarray(ds["k"].values, dtype=float)
    ik = int(np.argmin(np.abs(k - bound)))
    om = float(ds["fit_omega"].isel(eps=ie, pol=ip, k=ik).values)
    return bound, om, False


def fig_ioffe_regel(points: Sequence[FrictionPoint], stem):
    """k_IR (top) and Omega_IR (bottom) against eta_t/eta_n, columns L, T, R.

    One line per (k_t/k_n, eps) present among the points (every eps of each Dataset), x =
    eta_t/eta_n of its points, sorted. Filled markers: bracketed limits; open markers
    (overdrawn): not bracketed, at the measured bound (see the module docstring).
    gids: ``"ir|<k|omega>|<pol>|kt=<kt>|eps=<e>"`` on the lines (all their values) and the
    same with ``"|open"`` on the open markers.
    """
    kts = sorted({p.kt for p in points})
    all_eps = sorted({float(e) for p in points for e in np.asarray(p.ds["eps"].values)})
    with paper_style() as plt:
        fig, axes = plt.subplots(2, 3, figsize=(7.0, 4.6), sharex=True, layout="constrained")
        for col, pol in enumerate(POLS):
            for ic, kt in enumerate(kts):
                for j, e in enumerate(all_eps):
                    rows = []
                    for p in points:
                        if p.kt != kt:
                            continue
                        idx = _index(p, e, pol)
                        if idx is None:
                            continue
                        k_ir, om_ir, br = _ir_value(p.ds, *idx)
                        rows.append((p.etat, k_ir, om_ir, br))
                    if not rows:
                        continue
                    rows.sort(key=lambda r: r[0])
                    x = np.array([r[0] for r in rows])
                    br = np.array([r[3] for r in rows], dtype=bool)
                    style = dict(color=f"C{ic % 9}", marker=MARKERS[j % len(MARKERS)],
                                 ls=LINESTYLES[j % len(LINESTYLES)], lw=0.7)
                    for row, (qty, r_i) in enumerate((("k", 1), ("omega", 2))):
                        ax = axes[row, col]
                        y = np.array([r[r_i] for r in rows], dtype=float)
                        gid = f"ir|{qty}|{pol}|kt={kt:g}|eps={e:g}"
                        (line,) = ax.plot(x, y, label=f"k_t/k_n = {kt:g}, eps = {e:g}",
                                          **style)
                        line.set_gid(gid)
                        if (~br).any():
                            (op,) = ax.plot(x[~br], y[~br], ls="", marker=style["marker"],
                                            color=style["color"], mfc="white", zorder=3)
                            op.set_gid(gid + "|open")
            axes[0, col].set_title(f"({'abc'[col]}) {pol}", loc="left")
            axes[1, col].set_title(f"({'def'[col]}) {pol}", loc="left")
            axes[0, col].set_ylabel(f"k_{pol}^IR (1/d0)")
            axes[1, col].set_ylabel(f"Omega_{pol}^IR (1/t0)")
            axes[1, col].set_xlabel("eta_t / eta_n")
        for ax in axes.flat:
            if ax.lines:
                ax.legend(loc="best")
                break
        _save(fig, stem)
        return fig


def fig_rotational_vaf(points: Sequence[FrictionPoint], eps, stem,
                       k_target: float | None = None):
    """C_R(k, t) of every point with pol R at the k nearest ``k_target``, one panel per eps.

    ``k_target`` None: each point's smallest k. The standard-error band is drawn where
    ``vaf_stderr`` is finite; the fit exp(-Gamma t) cos(Omega t) dashed where ``fit_ok``.
    gids: ``"vaf|p<i>|eps=<e>|R"`` (the record), ``"model|..."`` (the fit), ``"band|..."``.
    """
    eps = _eps_list(eps)
    with paper_style() as plt:
        fig, axes = plt.subplots(len(eps) or 1, 1, figsize=(3.4, 2.4 * max(len(eps), 1)),
                                 squeeze=False, layout="constrained")
        for row, e in enumerate(eps):
            ax = axes[row, 0]
            fitted_ends, record_ends = [], []
            for i, p in enumerate(points):
                idx = _index(p, e, "R")
                if idx is None:
                    continue
                ie, ip = idx
                k = np.asarray(p.ds["k"].values, dtype=float)
                ik = int(np.nanargmin(k)) if k_target is None else nearest_k(p.ds, k_target)
                t, c = _curve(p.ds, "vaf", ie, ip, ik)
                if not len(t):
                    continue
                color = f"C{i % 9}"
                gid = f"p{i}|eps={e:g}|R"
                (line,) = ax.plot(t, c, "-", color=color, lw=0.8,
                                  label=f"{p.label} (k = {k[ik]:.3g}/d0)")
                line.set_gid("vaf|" + gid)
                if "vaf_stderr" in p.ds:
                    s = _stderr(p.ds, ie, ip, ik)
                    good = np.isfinite(s)
                    if good.any():
                        band = ax.fill_between(t, c - s, c + s, where=good, color=color,
                                               alpha=0.25, lw=0)
                        band.set_gid("band|" + gid)
                one = p.ds.isel(eps=ie, pol=ip, k=ik)
                om = float(one["fit_omega"].values)
                ga = float(one["fit_gamma"].values)
                ok = bool(one["fit_ok"].values)
                record_ends.append(float(t[-1]))
                if ok and np.isfinite(om) and np.isfinite(ga) and om > 0:
                    tt = np.linspace(0.0, float(t[-1]), 600)
                    (fit,) = ax.plot(tt, np.exp(-ga * tt) * np.cos(om * tt), "--",
                                     color=color, lw=0.8)
                    fit.set_gid("model|" + gid)
                    fitted_ends.append(min(float(t[-1]), 10 * 2 * np.pi / om))  # 10 periods
            t_end = max(fitted_ends or record_ends or [0.0])
            ax.axhline(0, color="0.7", lw=0.5)
            ax.set_ylabel("C_R(k, t)")
            ax.set_title(f"({'abcdefghij'[row % 10]}) R mode, eps = {e:g}", loc="left")
            if t_end > 0:
                ax.set_xlim(0, t_end)
            if any(str(ln.get_gid()).startswith("vaf|") for ln in ax.lines):
                ax.legend(loc="upper right")
        axes[-1, 0].set_xlabel("t (t0)")
        _save(fig, stem)
        return fig


def fig_rotational_dos(curves: Iterable[tuple[str, np.ndarray, np.ndarray]], stem):
    """Densities of states g(omega) (normalised to 1; units t0) against omega (1/t0).

    ``curves``: (label, omega [n], g [n]); non-finite pairs dropped, empty curves skipped.
    gids: ``"dos|<i>"`` (i: index in ``curves``).
    """
    with paper_style() as plt:
        fig, ax = plt.subplots()
        for i, (label, omega, g) in enumerate(curves):
            om = np.asarray(omega, dtype=float).ravel()
            gg = np.asarray(g, dtype=float).ravel()
            if om.shape != gg.shape:
                raise ValueError(f"curve {label!r}: omega has {om.size} values, g {gg.size}")
            good = np.isfinite(om) & np.isfinite(gg)
            if not good.any():
                continue
            (line,) = ax.plot(om[good], gg[good], color=f"C{i % 9}",
                              ls=LINESTYLES[(i // 9) % len(LINESTYLES)], label=str(label))
            line.set_gid(f"dos|{i}")
        ax.set_xlabel("omega (1/t0)")
        ax.set_ylabel("g(omega) (t0)")
        ax.set_xlim(left=0)
        ax.set_ylim(bottom=0)
        if ax.lines:
            ax.legend()
        _save(fig, stem)
        return fig
