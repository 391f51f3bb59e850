"""The paper's figures 1-7, from a study's analysis Dataset (see ``analysis.analyze_runs``).

Every function takes explicit data and an output stem, writes ``stem.png`` and
``stem.pdf`` with the package's paper style, and returns the matplotlib Figure. Axes
carry the paper's units (d0, t0).
"""

from __future__ import annotations

from contextlib import contextmanager
from importlib.resources import files
from pathlib import Path

import numpy as np

STYLE = files("granular_sound.study") / "paper.mplstyle"


@contextmanager
def paper_style():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    with plt.style.context(str(STYLE)):
        yield plt


def _save(fig, stem: Path) -> None:
    import matplotlib.pyplot as plt

    from granular_sound.io.atomic import atomic_path

    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    try:
        for ext in ("png", "pdf"):
            # the extension appended, not substituted: a stem may hold dots (eps0.2)
            with atomic_path(stem.parent / f"{stem.name}.{ext}") as tmp, \
                    open(tmp, "wb") as fh:
                fig.savefig(fh, format=ext)
    finally:
        plt.close(fig)


def _pol_index(ds, pol: str) -> int:
    return [str(p) for p in ds["pol"].values].index(pol)


def _curve(ds, name: str, ie: int, ip: int, ik: int):
    """(t, y) of a per-mode time series, dropping the NaN padding of short records."""
    sel = ds[name].isel(eps=ie, pol=ip, k=ik)
    t = np.asarray(sel["time"].values, dtype=float)
    y = np.asarray(sel.values, dtype=float)
    good = np.isfinite(y) & np.isfinite(t)
    return t[good], y[good]


def nearest_k(ds, k_target: float) -> int:
    return int(np.argmin(np.abs(np.asarray(ds["k"].values) - k_target)))


def below_ir(ds, ie: int, ip: int) -> np.ndarray:
    """Mask over k of modes with a trustworthy fit below the IR limit (pi Gamma/Omega < 1)."""
    ok = np.asarray(ds["fit_ok"].values[ie, ip], dtype=bool)
    ratio = np.asarray(ds["ir_ratio"].values[ie, ip], dtype=float)
    return ok & (ratio < 1.0)


# ----------------------------------------------------------------------------- Fig. 1
def fig1_snapshots(positions, diameters, box, snap_times, snap_velocities, k, eps, stem):
    """Disk velocities (arrows) at four times of a T standing wave (paper Fig. 1).

    positions [n, 2], diameters [n] (d0); snap_velocities [4, n, 2] (d0/t0)."""
    from matplotlib.collections import EllipseCollection

    with paper_style() as plt:
        fig, axes = plt.subplots(2, 2, figsize=(6.8, 6.8))
        scale = np.abs(snap_velocities[0]).max() or 1.0
        for ax, t, v, lab in zip(axes.flat, snap_times, snap_velocities, "abcd", strict=False):
            ec = EllipseCollection(diameters, diameters, 0.0, units="xy", offsets=positions,
                                   offset_transform=ax.transData, facecolors="none",
                                   edgecolors="0.6", linewidths=0.3)
            ax.add_collection(ec)
            ax.quiver(positions[:, 0], positions[:, 1], v[:, 0], v[:, 1], angles="xy",
                      scale_units="xy", scale=scale / 1.5, width=0.002, color="C6")
            ax.set_xlim(0, box.lx)
            ax.set_ylim(0, box.ly)
            ax.set_aspect("equal")
            ax.set_title(f"({lab}) t = {t:.0f} t0", loc="left")
            ax.set_xlabel("x (d0)")
            ax.set_ylabel("y (d0)")
        axes.flat[0].annotate("", xy=(0.2 * box.lx, 0.93 * box.ly),
                              xytext=(0.05 * box.lx, 0.93 * box.ly),
                              arrowprops=dict(arrowstyle="->", color="k"))
        axes.flat[0].text(0.21 * box.lx, 0.92 * box.ly, "k", fontsize=8)
        fig.suptitle(f"N = {len(diameters)}, k = {k:.3f} / d0, eps = {eps:g}, T polarisation",
                     fontsize=8)
        _save(fig, stem)
        return fig


# ----------------------------------------------------------------------------- Fig. 2
def fig2_vaf(ds, stem, k_target: float = 2.93, fit_eps=(0.0, 0.2)):
    """Normalised VAFs C_L, C_T vs t for every eps at the k nearest ``k_target`` (Fig. 2),
    with the fitted damped oscillations exp(-Gamma t) cos(Omega t) for ``fit_eps``."""
    ik = nearest_k(ds, k_target)
    kval = float(ds["k"].values[ik])
    eps = np.asarray(ds["eps"].values, dtype=float)
    with paper_style() as plt:
        fig, axes = plt.subplots(2, 1, figsize=(3.4, 4.6))
        for ax, pol, lab in zip(axes, ("L", "T"), "ab", strict=True):
            if pol not in [str(p) for p in ds["pol"].values]:
                continue
            ip = _pol_index(ds, pol)
            t_end = 0.0
            for ie, e in enumerate(eps):
                t, c = _curve(ds, "vaf", ie, ip, ik)
                if not len(t):
                    continue
                om = float(ds["fit_omega"].values[ie, ip, ik])
                ga = float(ds["fit_gamma"].values[ie, ip, ik])
                if ie == 0 and np.isfinite(om) and om > 0:
                    t_end = min(t[-1], 8 * 2 * np.pi / om)  # eight periods at the first eps
                elif t_end == 0.0:
                    t_end = t[-1]
                shown = t <= t_end
                every = max(1, int(shown.sum()) // 150)
                ax.plot(t[shown][::every], c[shown][::every], "o", ms=2.2, mfc="none", mew=0.5,
                        color=f"C{ie % 9}", label=f"eps = {e:g}")
                fit_e = any(abs(e - f) < 1e-12 for f in fit_eps)
                if fit_e and np.isfinite(om) and np.isfinite(ga):
                    tt = np.linspace(0, t_end, 600)
                    ax.plot(tt, np.exp(-ga * tt) * np.cos(om * tt), "-", color=f"C{ie % 9}")
            ax.axhline(0, color="0.7", lw=0.5)
            ax.set_ylabel(f"C_{pol}(k, t)")
            ax.set_title(f"({lab}) {pol} mode, k = {kval:.3f} / d0", loc="left")
            if t_end > 0:
                ax.set_xlim(0, t_end)
        axes[0].legend(ncol=2)
        axes[-1].set_xlabel("t (t0)")
        _save(fig, stem)
        return fig


# --------------------------------------------------------------------------- Figs. 3-4
def fig_spectrum(ds, pol: str, stem, eps_pair=(0.0, 1.0), k_mark: float = 2.93):
    """log10 S_pol(k, omega) over (k, omega) for two eps (paper Figs. 3 and 4)."""
    ip = _pol_index(ds, pol)
    eps = np.asarray(ds["eps"].values, dtype=float)
    k = np.asarray(ds["k"].values, dtype=float)
    om = np.asarray(ds["omega"].values, dtype=float)
    ik_mark = nearest_k(ds, k_mark)
    with paper_style() as plt:
        fig, axes = plt.subplots(1, 2, figsize=(6.8, 2.8), sharey=True)
        for ax, e_target, lab in zip(axes, eps_pair, "ab", strict=True):
            ie = int(np.argmin(np.abs(eps - e_target)))
            s = np.asarray(ds["spectrum"].values[ie, ip], dtype=float)  # [k, omega]
            with np.errstate(divide="ignore", invalid="ignore"):
                z = np.log10(np.where(s > 0, s, np.nan))
            finite = z[np.isfinite(z)]
            if finite.size:
                lo, hi = np.percentile(finite, 5), finite.max()
                levels = np.linspace(lo, hi, 16)
                cs = ax.contourf(k, om, np.clip(z, lo, hi).T, levels=levels, cmap="Greys")
                ax.contour(k, om, np.clip(z, lo, hi).T, levels=levels[::3], colors="k",
                           linewidths=0.3)
                fig.colorbar(cs, ax=ax, label=f"log10 S_{pol}")
            ax.axvline(k[ik_mark], color="gold", ls=":", lw=1.2)
            ax.set_xlabel("k (1/d0)")
            ax.set_title(f"({lab}) eps = {eps[ie]:g}", loc="left")
        axes[0].set_ylabel("omega (1/t0)")
        top = 1.2 * np.nanmax(np.where(np.isfinite(ds["fit_omega"].values[:, ip]),
                                       ds["fit_omega"].values[:, ip], np.nan)) \
            if np.isfinite(ds["fit_omega"].values[:, ip]).any() else om.max()
        axes[0].set_ylim(0, min(om.max(), max(top, 0.5)))
        _save(fig, stem)
        return fig


# ----------------------------------------------------------------------------- Fig. 5
def fig5_ir(ds, stem):
    """IR limits Omega_L^IR, Omega_T^IR vs eps (Fig. 5); open symbols: not bracketed by
    the measured k range (drawn at the nearest measured bound and marked)."""
    eps = np.asarray(ds["eps"].values, dtype=float)
    with paper_style() as plt:
        fig, ax = plt.subplots()
        for pol, marker in (("L", "s"), ("T", "o")):
            if pol not in [str(p) for p in ds["pol"].values]:
                continue
            ip = _pol_index(ds, pol)
            om = np.asarray(ds["omega_ir"].values[:, ip], dtype=float)
            br = np.asarray(ds["ir_bracketed"].values[:, ip], dtype=bool)
            ax.plot(eps[br], om[br], marker + "-", label=f"Omega_{pol}^IR")
            if (~br).any():
                # the ratio never reached 1: the IR limit lies above the highest fitted Omega
                omax = np.array([np.nanmax(np.where(below_ir(ds, ie, ip),
                                                    ds["fit_omega"].values[ie, ip], np.nan))
                                 if below_ir(ds, ie, ip).any() else np.nan
                                 for ie in range(len(eps))])
                ax.plot(eps[~br], omax[~br], marker, mfc="none", color=ax.lines[-1].get_color(),
                        label=f"Omega_{pol}^IR > (not reached)")
        ax.set_xlabel("eps")
        ax.set_ylabel("Omega^IR (1/t0)")
        ax.set_yscale("log")
        ax.legend()
        _save(fig, stem)
        return fig


# --------------------------------------------------------------------------- Figs. 6-7
def fig_speed_attenuation(ds, pol: str, v0: float, stem):
    """(a) phase speed v = Omega/k and (b) Gamma vs Omega for every eps, modes below their
    IR limit only (paper Figs. 6, 7); dotted v(0) from the moduli; Omega^3 and Omega^2
    guide lines; inset Gamma/Omega^3."""
    ip = _pol_index(ds, pol)
    eps = np.asarray(ds["eps"].values, dtype=float)
    with paper_style() as plt:
        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(3.4, 5.0), sharex=True)
        inset = ax2.inset_axes([0.6, 0.1, 0.37, 0.35])
        all_om, all_ga = [], []
        for ie, e in enumerate(eps):
            m = below_ir(ds, ie, ip)
            if not m.any():
                continue
            om = ds["fit_omega"].values[ie, ip][m]
            ga = ds["fit_gamma"].values[ie, ip][m]
            v = ds["phase_speed"].values[ie, ip][m]
            order = np.argsort(om)
            style = dict(marker="os^vD<>ph"[ie % 9], mfc="none", color=f"C{ie % 9}")
            ax1.plot(om[order], v[order], "-", lw=0.6, label=f"eps = {e:g}", **style)
            ax2.plot(om[order], ga[order], "-", lw=0.6, **style)
            inset.plot(om[order], ga[order] / om[order] ** 3, "-", lw=0.5, ms=2, **style)
            all_om.extend(om)
            all_ga.extend(ga)
        ax1.axhline(v0, color="k", ls=":", label=f"v_{pol}(0) = {v0:.3f}")
        ax1.set_ylabel(f"v_{pol} (d0/t0)")
        ax1.set_xscale("log")
        ax1.legend(ncol=2)
        ax1.set_title(f"(a) {pol} mode", loc="left")
        if all_om:
            om = np.array(all_om)
            ga = np.array(all_ga)
            x = np.geomspace(om.min(), om.max(), 10)
            i0 = np.argmin(om)
            ax2.plot(x, ga[i0] * (x / om[i0]) ** 3, "k:", label="Omega^3")
            ax2.plot(x, ga.max() * (x / om.max()) ** 2, "k-", lw=0.6, label="Omega^2")
        ax2.set_xscale("log")
        ax2.set_yscale("log")
        ax2.set_xlabel(f"Omega_{pol} (1/t0)")
        ax2.set_ylabel(f"Gamma_{pol} (1/t0)")
        ax2.set_title("(b)", loc="left")
        ax2.legend(loc="upper left")
        inset.set_xscale("log")
        inset.set_yscale("log")
        # the label inside the inset, in a band added above its curves: as a title above
        # the inset it would sit on the main panel's points
        lo, hi = inset.get_ylim()
        inset.set_ylim(lo, hi * (hi / lo) ** 0.3)
        inset.text(0.95, 0.95, "Gamma/Omega^3", transform=inset.transAxes, ha="right",
                   va="top", fontsize=6)
        inset.tick_params(labelsize=5)
        _save(fig, stem)
        return fig
