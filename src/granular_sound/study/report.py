"""A study's outputs after its tasks: analysis, figures, summary.json and report.md.

The report sets each quantitative and qualitative claim of the paper beside what this run
measured, and says whether this system size can resolve it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from granular_sound.io.atomic import atomic_path
from granular_sound.study.config import StudyConfig
from granular_sound.version import __version__


def _mean_moduli(root: Path, samples: int) -> dict:
    from granular_sound.study.layout import moduli_path

    mods = [json.loads(moduli_path(root, s).read_text()) for s in range(samples)]
    keys = [k for k, v in mods[0].items() if isinstance(v, (int, float))]
    out = {k: float(np.mean([m[k] for m in mods])) for k in keys}
    out["v_l_stderr"] = float(np.std([m["v_l"] for m in mods], ddof=1) / math.sqrt(samples)) \
        if samples > 1 else math.nan
    out["v_t_stderr"] = float(np.std([m["v_t"] for m in mods], ddof=1) / math.sqrt(samples)) \
        if samples > 1 else math.nan
    return out


def make_figures(cfg: StudyConfig, root: Path, ds, mod: dict, echo=print) -> list[str]:
    """Figures 1-7 of the paper into ``root/figures``; returns the stems written."""
    from granular_sound.study import figures as F

    fig_dir = root / "figures"
    made = []
    from granular_sound.study.layout import fig1_path

    f1 = fig1_path(root)
    if cfg.fig1 and f1.exists():
        import xarray as xr

        with xr.open_dataset(f1, engine="h5netcdf") as run:
            from granular_sound.geometry.box import Box

            F.fig1_snapshots(
                np.asarray(run["snapshot_positions"].values[0, 0]),
                np.asarray(run["diameter"].values),
                Box(float(run.attrs["lx"]), float(run.attrs["ly"])),
                np.asarray(run["snapshot_time"].values),
                np.asarray(run["snapshot_velocities"].values[:, 0]),
                float(run["k"].values[0]), float(run.attrs["eps"]), fig_dir / "fig1")
        made.append("fig1")
    F.fig2_vaf(ds, fig_dir / "fig2")
    F.fig_spectrum(ds, "L", fig_dir / "fig3")
    F.fig_spectrum(ds, "T", fig_dir / "fig4")
    F.fig5_ir(ds, fig_dir / "fig5")
    F.fig_speed_attenuation(ds, "L", mod["v_l"], fig_dir / "fig6")
    F.fig_speed_attenuation(ds, "T", mod["v_t"], fig_dir / "fig7")
    made += ["fig2", "fig3", "fig4", "fig5", "fig6", "fig7"]
    echo(f"figures: {', '.join(made)} in {fig_dir}")
    return made


# ------------------------------------------------------------------------------ claims
def _verdict(ok: bool | None) -> str:
    return {True: "reproduced", False: "not reproduced", None: "not resolved"}[ok]


def _lowest_ok(ds, ie, ip):
    ok = np.asarray(ds["fit_ok"].values[ie, ip], dtype=bool)
    if not ok.any():
        return None
    return int(np.flatnonzero(ok)[0])


def measure_claims(ds, mod: dict, cfg: StudyConfig, lx: float) -> list[dict]:
    """Each claim of the paper with what this study measured."""
    from granular_sound.analysis.fitting import power_law_exponent
    from granular_sound.study.figures import below_ir, nearest_k

    eps = np.asarray(ds["eps"].values, dtype=float)
    pols = [str(p) for p in ds["pol"].values]
    k = np.asarray(ds["k"].values, dtype=float)
    k_min = 2 * math.pi / lx
    claims = []

    def add(claim, paper, measured, ok, resolvable):
        # a claim this N or k range cannot resolve is "not resolved", whatever the numbers
        # say (the legend reserves "reproduced" / "not reproduced" for claims the data decide)
        if not str(resolvable).startswith("yes"):
            ok = None
        claims.append(dict(claim=claim, paper=paper, measured=measured, verdict=_verdict(ok),
                           resolvable=resolvable))

    # 1. IR limits fall with eps
    for pol in pols:
        ip = pols.index(pol)
        om = np.asarray(ds["omega_ir"].values[:, ip], dtype=float)
        br = np.asarray(ds["ir_bracketed"].values[:, ip], dtype=bool)
        pts = [(e, o) for e, o, b in zip(eps, om, br, strict=True) if b]
        txt = ", ".join(f"eps={e:g}: {o:.3g}" for e, o in pts) or "no eps bracketed"
        ok = None if len(pts) < 2 else bool(np.all(np.diff([o for _, o in pts]) < 0))
        add(f"Omega_{pol}^IR decreases with eps", "monotonic decrease (Fig. 5)", txt, ok,
            "yes" if len(pts) >= 2 else "k range does not bracket pi Gamma/Omega = 1 "
            "for most eps")
    # 2. Omega_T^IR < Omega_L^IR
    if "L" in pols and "T" in pols:
        il, it = pols.index("L"), pols.index("T")
        both = ds["ir_bracketed"].values[:, il] & ds["ir_bracketed"].values[:, it]
        rel = [(e, ds["omega_ir"].values[i, it], ds["omega_ir"].values[i, il])
               for i, e in enumerate(eps) if both[i]]
        txt = ", ".join(f"eps={e:g}: T {t:.3g} < L {l_:.3g}" if t < l_ else
                        f"eps={e:g}: T {t:.3g} >= L {l_:.3g}" for e, t, l_ in rel)
        add("Omega_T^IR < Omega_L^IR", "at every eps", txt or "no eps with both bracketed",
            None if not rel else all(t < l_ for _, t, l_ in rel),
            "yes" if rel else "needs both IR limits inside the k range")
    # 3. v(0) independent of eps, and close to the moduli
    for pol in pols:
        ip = pols.index(pol)
        v0 = mod["v_l" if pol == "L" else "v_t"]
        vs = []
        for ie, e in enumerate(eps):
            j = _lowest_ok(ds, ie, ip)
            if j is not None and j == 0:
                vs.append((e, float(ds["phase_speed"].values[ie, ip, j])))
        txt = ", ".join(f"eps={e:g}: {v:.4f}" for e, v in vs) + f"; v_{pol}(0) from moduli " \
            f"{v0:.4f} (k_min = {k[0]:.4g})"
        ok = None if len(vs) < 2 else bool(max(abs(v - v0) / v0 for _, v in vs) < 0.1)
        add(f"v_{pol} at the lowest k is independent of eps and equals v_{pol}(0)",
            "phase speeds converge to v(0) for all eps (Figs. 6a, 7a)", txt, ok,
            "yes (within finite-size dispersion at k_min)")
    # 4. the dip at eps = 0 and its disappearance at large eps
    for pol, om_dip in (("L", 4e-2), ("T", 3e-2)):
        if pol not in pols:
            continue
        ip = pols.index(pol)
        parts = []
        dips = {}
        for ie, e in enumerate(eps):
            m = below_ir(ds, ie, ip)
            if m.sum() < 3:
                continue
            v = ds["phase_speed"].values[ie, ip][m]
            depth = 1.0 - float(np.min(v)) / float(v[0])
            dips[e] = depth
            parts.append(f"eps={e:g}: 1 - v_min/v(k_min) = {depth:.3f}")
        v0 = mod["v_l" if pol == "L" else "v_t"]
        k_dip = om_dip / v0
        res = "yes" if k_min < 0.3 * k_dip else (
            f"no: the paper's dip sits at Omega ~ {om_dip:g} (k ~ {k_dip:.3g}), not far enough "
            f"above this box's k_min = {k_min:.3g}; needs N >~ 2^18")
        ok = None
        if 0.0 in dips and max(dips) > 0:
            ok = bool(dips[0.0] > 0.005 and dips[max(dips)] < dips[0.0])
        add(f"sound-softening dip in v_{pol} at eps = 0, vanishing as eps grows",
            f"dip at Omega_{pol} ~ {om_dip:g}; gone at eps = 1", "; ".join(parts) or "too few "
            "modes below the IR limit", ok if res == "yes" else None, res)
    # 5. Gamma ~ Omega^3 -> Omega^2 at eps = 0; Omega^2 at large eps
    for pol in pols:
        ip = pols.index(pol)
        txt = []
        expo = {}
        for ie, e in enumerate(eps):
            m = below_ir(ds, ie, ip)
            om = ds["fit_omega"].values[ie, ip][m]
            ga = ds["fit_gamma"].values[ie, ip][m]
            if len(om) >= 3:
                n_low = max(3, len(om) // 2)
                pl = power_law_exponent(om[:n_low], ga[:n_low])
                expo[e] = pl.exponent
                txt.append(f"eps={e:g}: {pl.exponent:.2f} +- {pl.exponent_err:.2f}")
        ok = None
        if 0.0 in expo and len(expo) > 1:
            ok = bool(expo[0.0] > 2.4 and abs(expo[max(expo)] - 2.0) < 0.5)
        add(f"low-Omega attenuation exponent of Gamma_{pol}",
            "3 (Rayleigh, 2D) at eps = 0, crossing over to 2 as eps grows",
            "; ".join(txt) or "too few modes", ok,
            "yes" if k_min < 0.02 else "partly: the Rayleigh regime needs k << 0.04, i.e. "
            "large N")
    # 6. Gamma rises with eps at every Omega (every k)
    for pol in pols:
        ip = pols.index(pol)
        ga = np.asarray(ds["fit_gamma"].values[:, ip], dtype=float)
        okm = np.asarray(ds["fit_ok"].values[:, ip], dtype=bool)
        good = [j for j in range(len(k)) if okm[:, j].sum() >= 2]
        mono = [bool(np.all(np.diff(ga[okm[:, j], j]) > 0)) for j in good]
        add(f"Gamma_{pol} increases with eps at every k", "at every Omega (Figs. 6b, 7b)",
            f"monotone in eps at {sum(mono)} of {len(good)} wave numbers", None if not good
            else bool(all(mono)), "yes")
    # 7. overdamped at k ~ 2.93 for eps = 1
    ik = nearest_k(ds, 2.93)
    ie1 = int(np.argmin(np.abs(eps - 1.0)))
    if abs(eps[ie1] - 1.0) < 1e-9:
        txt = []
        over = []
        for pol in pols:
            ip = pols.index(pol)
            r = float(ds["ir_ratio"].values[ie1, ip, ik])
            reason = str(ds["fit_reason"].values[ie1, ip, ik])
            od = (not np.isfinite(r)) or r > 1 or not bool(ds["fit_ok"].values[ie1, ip, ik])
            over.append(od)
            txt.append(f"{pol}: pi Gamma/Omega = {r:.3g}" + (f" ({reason})" if reason else ""))
        add(f"at k ~ 2.93 (here {k[ik]:.3f}) and eps = 1 the VAFs are overdamped",
            "no oscillation (Fig. 2, triangles)", "; ".join(txt), all(over), "yes")
    # 8. k_IR(1)
    for pol, ref in (("L", 0.52), ("T", 0.47)):
        if pol not in pols or abs(eps[ie1] - 1.0) > 1e-9:
            continue
        ip = pols.index(pol)
        kir = float(ds["k_ir"].values[ie1, ip])
        br = bool(ds["ir_bracketed"].values[ie1, ip])
        txt = f"k_{pol}^IR(1) = {kir:.3f}" if br else "not bracketed by the measured k"
        add(f"k_{pol}^IR(eps = 1) ~ {ref}", f"{ref} / d0", txt,
            None if not br else bool(abs(kir - ref) / ref < 0.25), "yes" if k_min < ref / 3
            else "no: k_min too large")
    return claims


def write_report(path: Path, cfg: StudyConfig, claims: list[dict], mod: dict, lx: float,
                 figures: list[str], wall: float | None = None) -> None:
    lines = [
        f"# granular-sound study report ({cfg.preset})",
        "",
        f"granular-sound {__version__}; N = {cfg.n} disks, {cfg.samples} samples (seeds "
        f"{cfg.seed}..{cfg.seed + cfg.samples - 1}), phi = {cfg.phi}, box L = {lx:.4g} d0, "
        f"k_min = 2 pi/L = {2 * math.pi / lx:.4g} / d0; eps = {cfg.eps}; wave indices "
        f"{cfg.k_indices}; fit model `{cfg.model}`.",
        "",
        f"Continuum limit from the moduli (mean over samples): v_L(0) = {mod['v_l']:.4f}, "
        f"v_T(0) = {mod['v_t']:.4f} d0/t0; bulk modulus {mod.get('bulk_modulus', math.nan):.4g}"
        f", shear modulus {mod.get('shear_modulus', math.nan):.4g} k_n.",
        "",
        "| claim of the paper | paper | this run | verdict | can this N resolve it? |",
        "|---|---|---|---|---|",
    ]
    for c in claims:
        cells = [c["claim"], c["paper"], c["measured"], c["verdict"], c["resolvable"]]
        lines.append("| " + " | ".join(str(x).replace("|", "/") for x in cells) + " |")
    lines += ["", "Figures: " + ", ".join(f"`figures/{f}.png`" for f in figures), ""]
    lines.append("Verdicts: *reproduced* / *not reproduced* when the data decide, *not "
                 "resolved* when this system size or k range cannot decide (see last column).")
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")


def write_outputs(cfg: StudyConfig, root: Path, results: dict,
                  echo: Callable[[str], None] = print) -> dict:
    """Analysis, figures, report; returns the summary dict (written by the caller)."""
    from granular_sound.analysis.dataset import analyze_runs
    from granular_sound.study.layout import packing_path, run_path

    runs = [str(run_path(root, s, e, k)) for s in range(cfg.samples) for e in cfg.eps
            for k in cfg.k_indices]
    ds, summ = analyze_runs(runs, out=root / "analysis.nc", model=cfg.model)
    mod = _mean_moduli(root, cfg.samples)
    from granular_sound.io.formats import load_configuration

    lx = load_configuration(packing_path(root, 0)).box.lx
    figs = make_figures(cfg, root, ds, mod, echo)
    claims = measure_claims(ds, mod, cfg, lx)
    write_report(root / "report.md", cfg, claims, mod, lx, figs)
    return {
        "preset": cfg.preset,
        "version": __version__,
        "n": cfg.n,
        "samples": cfg.samples,
        "eps": list(cfg.eps),
        "k_indices": list(cfg.k_indices),
        "box": lx,
        "v_l0": mod["v_l"],
        "v_t0": mod["v_t"],
        "moduli": mod,
        "ir": summ["ir"],
        "modes": summ["modes"],
        "claims": claims,
        "config": cfg.to_dict(),
    }
