"""The outputs of a study with friction points: one analysis per point, the figures of
``study.friction_figures`` and a report that sets what was measured beside the published
statements on frictional disks it can check.

Statements (docs/PHYSICS.md, "Frictional disks with rotations"):

1. *Acoustic sound speeds are insensitive to damping at small k* (Saitoh & Mizuno, Front.
   Phys. 2023): at the smallest wave number, the phase speed v = Omega/k of L and T for
   every pair of points that differ in eta_t/eta_n only, and for every pair of eps values
   of one point. A pair agrees when |dv| <= Z sigma (the fits' standard errors combined)
   or |dv|/v <= SPEED_RTOL.
2. *The small transverse phase-speed dip shrinks as eta_n grows* (ibid.): the depth
   1 - min_k v_T(k)/v_T(0) over the modes below the IR limit, at each eps. Resolvable only
   at N >= DIP_N (the frictionless dips of the paper need it).
3. *The rotational branch is optical-like* (Saitoh, Shrivastava & Luding 2018): Omega_R
   stays finite as k -> 0: Omega_R(k_min) >= OPTICAL_RATIO Omega_T(k_min) and
   Omega_R(k_min) >= Omega_R(k_max) / 2.
4. *Its dispersion is unlike the granular crystal's* (ibid.): the relative change
   Omega_R(k_b)/Omega_R(k_a) - 1 between the smallest and largest k with a fit, against
   the same ratio of the triangular crystal's rotational branch at the same k_t
   (``jamming.crystal.crystal_branches``, k along x); unlike when they differ by more than
   Z sigma.
5. *A rotational band in the density of states*: the share of the modes above the top of
   the frictionless band (the share of the rotations is 1/3 of the 3n - 2 modes).

The Ioffe-Regel limits of every point, pol and eps are tabulated.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from granular_sound.io.atomic import atomic_path
from granular_sound.version import __version__

Z = 3.0
SPEED_RTOL = 0.01
OPTICAL_RATIO = 3.0
DIP_N = 2**18


# -------------------------------------------------------------------------- the points
def _fits(ds, eps: float, pol: str):
    """(k, Omega, Gamma, Omega_err, Gamma_err, ok, ir_ratio) of one (eps, pol), or None."""
    eps_v = [float(e) for e in ds["eps"].values]
    pols = [str(p) for p in ds["pol"].values]
    if pol not in pols or not any(abs(e - eps) < 1e-12 for e in eps_v):
        return None
    ie = int(np.argmin(np.abs(np.asarray(eps_v) - eps)))
    ip = pols.index(pol)

    def get(name):
        return np.asarray(ds[name].values[ie, ip], dtype=float)

    ok = np.asarray(ds["fit_ok"].values[ie, ip], dtype=bool)
    return (np.asarray(ds["k"].values, dtype=float), get("fit_omega"), get("fit_gamma"),
            get("fit_omega_err"), get("fit_gamma_err"), ok, get("ir_ratio"))


def _reason(ds, eps: float, pol: str, ik: int = 0) -> str:
    """The analysis' reason why the fit of (eps, pol) at the ik-th k is not ok."""
    ie = int(np.argmin(np.abs(np.asarray(ds["eps"].values, dtype=float) - eps)))
    ip = [str(p) for p in ds["pol"].values].index(pol)
    return str(ds["fit_reason"].values[ie, ip, ik])


def _first_ok(f):
    idx = np.flatnonzero(f[5] & np.isfinite(f[1]))
    return (int(idx[0]), int(idx[-1])) if len(idx) else (None, None)


def _nan(x) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else float(x)


def load_points(cfg, root: Path, echo: Callable[[str], None] = print):
    """Analyse every friction point (``analysis_{point}.nc``) -> list of FrictionPoint."""
    from granular_sound.analysis.dataset import analyze_runs
    from granular_sound.study.friction_figures import FrictionPoint
    from granular_sound.study.layout import (
        analysis_path,
        friction_path,
        frictional_run_path,
        moduli_path,
        run_path,
    )
    from granular_sound.study.report import mean_moduli

    points = []
    for kt, etat in cfg.friction_points():
        if (kt, etat) == (0.0, 0.0):
            runs = [run_path(root, s, e, k) for s in range(cfg.samples) for e in cfg.eps
                    for k in cfg.k_indices]
            mods = [json.loads(moduli_path(root, s).read_text()) for s in range(cfg.samples)]
        else:
            parts = ["LT"] + (["R"] if "R" in cfg.pols and kt > 0 else [])
            if not [p for p in cfg.pols if p != "R"]:
                parts.remove("LT")
            runs = [frictional_run_path(root, s, kt, etat, e, k, part)
                    for s in range(cfg.samples) for e in cfg.eps for k in cfg.k_indices
                    for part in parts]
            mods = [json.loads(friction_path(root, s, kt, etat).read_text())
                    for s in range(cfg.samples)]
        ds, _ = analyze_runs([str(r) for r in runs], out=analysis_path(root, kt, etat),
                             model=cfg.model)
        points.append(FrictionPoint(kt, etat, ds, mean_moduli(mods)))
        echo(f"analysis of k_t/k_n = {kt:g}, eta_t/eta_n = {etat:g}: {len(runs)} runs")
    return points


def read_dos_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(omega, D(omega)) of a ``granular-sound dos`` CSV file."""
    lines = [ln for ln in Path(path).read_text().splitlines()
             if ln and not ln.startswith("#")][1:]
    data = np.array([[float(x) for x in ln.split(",")[:2]] for ln in lines])
    return data[:, 0], data[:, 1]


# ----------------------------------------------------------------------- the statements
def _speed_pairs(points, eps_list, what: str) -> list[dict]:
    """Pairs for statement 1: same kt, different etat (``what`` = "etat") at each eps, or
    one point at two eps values (``what`` = "eps")."""
    rows = []
    for pol in ("L", "T"):
        if what == "etat":
            for eps in eps_list:
                for i, a in enumerate(points):
                    for b in points[i + 1:]:
                        if a.kt == b.kt and a.etat != b.etat:
                            rows.append(_speed_row(pol, eps, a, eps, b, f"eps = {eps:g}"))
        else:
            for p in points:
                for i, ea in enumerate(eps_list):
                    for eb in eps_list[i + 1:]:
                        rows.append(_speed_row(pol, ea, p, eb, p, p.label))
    return [r for r in rows if r is not None]


def _speed_row(pol, ea, a, eb, b, where) -> dict | None:
    fa, fb = _fits(a.ds, ea, pol), _fits(b.ds, eb, pol)
    if fa is None or fb is None:
        return None
    ia, _ = _first_ok(fa)
    ib, _ = _first_ok(fb)
    if ia is None or ib is None or ia != ib:
        return None
    k = fa[0][ia]
    va, vb = fa[1][ia] / k, fb[1][ib] / k
    sa, sb = fa[3][ia] / k, fb[3][ib] / k
    sigma = math.hypot(sa, sb) if math.isfinite(sa) and math.isfinite(sb) else math.nan
    dv = vb - va
    agree = abs(dv) <= SPEED_RTOL * abs(va) or (math.isfinite(sigma) and abs(dv) <= Z * sigma)
    return {"pol": pol, "k": float(k), "a": f"{a.label}, eps = {ea:g}",
            "b": f"{b.label}, eps = {eb:g}", "where": where, "v_a": float(va),
            "v_b": float(vb), "dv_rel": float(dv / va), "sigma_rel": _nan(sigma / abs(va)),
            "agree": bool(agree)}


def _dip_depths(points, eps_list) -> list[dict]:
    rows = []
    for p in points:
        for eps in eps_list:
            f = _fits(p.ds, eps, "T")
            if f is None:
                continue
            keep = f[5] & np.isfinite(f[1]) & (f[6] < 1.0)
            if keep.sum() < 3:
                rows.append({"point": p.label, "eps": eps, "depth": None, "n_modes":
                             int(keep.sum())})
                continue
            v = f[1][keep] / f[0][keep] / p.v0["v_t"]
            rows.append({"point": p.label, "eps": eps, "depth": float(1.0 - v.min()),
                         "n_modes": int(keep.sum())})
    return rows


def _rotational(points, eps_list) -> list[dict]:
    from granular_sound.jamming.crystal import crystal_branches

    rows = []
    for p in points:
        if p.kt <= 0:
            continue
        for eps in eps_list:
            fr, ft = _fits(p.ds, eps, "R"), _fits(p.ds, eps, "T")
            if fr is None:
                continue
            ia, ib = _first_ok(fr)
            if ia is None:
                rows.append({"point": p.label, "eps": eps, "fits": 0,
                             "reason": _reason(p.ds, eps, "R")})
                continue
            k = fr[0]
            om, err = fr[1], fr[3]
            ratio_t = None
            if ft is not None and ft[5][ia] and math.isfinite(ft[1][ia]):
                ratio_t = float(om[ia] / ft[1][ia])
            change = om[ib] / om[ia] - 1.0
            sig = abs(om[ib] / om[ia]) * math.hypot(err[ib] / om[ib], err[ia] / om[ia])
            cr = [crystal_branches(np.array([kk, 0.0]), p.kt)[2] for kk in (k[ia], k[ib])]
            change_cr = cr[1] / cr[0] - 1.0
            optical = (ratio_t is not None and ratio_t >= OPTICAL_RATIO
                       and om[ia] >= 0.5 * om[ib])
            rows.append({
                "point": p.label, "eps": eps, "fits": int(np.sum(fr[5])),
                "k_a": float(k[ia]), "k_b": float(k[ib]), "omega_a": float(om[ia]),
                "omega_a_err": _nan(err[ia]), "omega_b": float(om[ib]),
                "gamma_a": float(fr[2][ia]), "ratio_to_t": ratio_t, "optical": bool(optical),
                "change": float(change), "change_err": _nan(sig),
                "change_crystal": float(change_cr),
                "unlike_crystal": bool(ia != ib and math.isfinite(sig)
                                       and abs(change - change_cr) > Z * sig),
                "omega_r_rms": _nan(p.v0.get("omega_r")),
            })
    return rows


def _dos_rows(curves: list[tuple[str, float, np.ndarray, np.ndarray]]) -> list[dict]:
    """Share of the DOS above the frictionless band top, for every k_t > 0 curve."""
    ref = [c for c in curves if c[1] == 0]
    if not ref:
        return []
    w0, g0 = ref[0][2], ref[0][3]
    top = float(w0[np.flatnonzero(g0 > 1e-6 * g0.max())[-1]])
    rows = []
    for _label, kt, w, g in curves:
        if kt == 0:
            continue
        dw = np.gradient(w)
        total = float(np.sum(g * dw))
        above = float(np.sum((g * dw)[w > top]))
        peak = float(w[w > top][np.argmax(g[w > top])]) if np.any(w > top) else None
        rows.append({"kt": kt, "band_top_frictionless": top, "share_above": above / total,
                     "peak_above": peak})
    return rows


# --------------------------------------------------------------------------- the report
def _f(x, digits: int = 4) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) \
        else f"{x:.{digits}g}"


def write_friction_report(path: Path, cfg, points, statements: dict, figures: list[str],
                          lx: float) -> None:
    L = [f"# granular-sound friction study report ({cfg.preset})", "",
         f"granular-sound {__version__}; N = {cfg.n} disks, {cfg.samples} samples (seeds "
         f"{cfg.seed}..{cfg.seed + cfg.samples - 1}), phi = {cfg.phi}, box L = {lx:.4g} d0, "
         f"k_min = {2 * math.pi / lx:.4g} / d0; eps = eta_n = {cfg.eps}; wave indices "
         f"{cfg.k_indices}; pols {cfg.pols}; velocity Verlet at {cfg.steps_per_period:g} "
         "steps per period of each block's carried frequency, fitted poles mapped back "
         "exactly; fit model "
         f"`{cfg.model}`.", "",
         "| friction point | v_L(0) | v_T(0) | omega_r (rms spin frequency) |",
         "|---|---|---|---|"]
    for p in points:
        L.append(f"| {p.label} | {_f(p.v0['v_l'])} +- {_f(p.v0.get('v_l_stderr'), 2)} | "
                 f"{_f(p.v0['v_t'])} +- {_f(p.v0.get('v_t_stderr'), 2)} | "
                 f"{_f(p.v0.get('omega_r'))} |")
    s1e, s1s = statements["speed_vs_etat"], statements["speed_vs_eps"]
    n_ok = sum(r["agree"] for r in s1e + s1s)
    L += ["", "## 1. Acoustic sound speeds are insensitive to damping at small k", "",
          "Published (Saitoh & Mizuno, Front. Phys. 2023, on frictional disks with contact "
          "damping): the acoustic dispersion and sound speeds hardly depend on the damping "
          "at small k.", "",
          f"Measured: at the smallest k with a fit, {n_ok} of {len(s1e + s1s)} pairs agree "
          f"(|dv| <= {Z:g} sigma or |dv|/v <= {SPEED_RTOL:g}).", "",
          "| pol | k | a | b | v_a | v_b | dv/v +- sigma | agree |",
          "|---|---|---|---|---|---|---|---|"]
    for r in s1e + s1s:
        L.append(f"| {r['pol']} | {r['k']:.4g} | {r['a']} | {r['b']} | {r['v_a']:.4g} | "
                 f"{r['v_b']:.4g} | {r['dv_rel']:+.2e} +- {_f(r['sigma_rel'], 2)} | "
                 f"{'yes' if r['agree'] else 'no'} |")
    L += ["", "## 2. The transverse phase-speed dip shrinks as eta_n grows", "",
          "Published (ibid.): a small dip of v_T(k)/v_T(0) that shrinks as the normal "
          "damping grows.", "",
          "Resolvable at this N: " + ("yes." if cfg.n >= DIP_N else
                                      f"no (N < {DIP_N}: the dips of the frictionless paper "
                                      "need N >= 2^18)."),
          "", "| point | eps | depth 1 - min v_T/v_T(0) | modes below the IR limit |",
          "|---|---|---|---|"]
    for r in statements["dips"]:
        L.append(f"| {r['point']} | {r['eps']:g} | {_f(r['depth'], 3)} | {r['n_modes']} |")
    rot = statements["rotational"]
    L += ["", "## 3-4. The rotational branch: optical-like, and unlike the crystal's", "",
          "Published (Saitoh, Shrivastava & Luding 2018, arXiv:1807.08201): an optical-like "
          "rotational branch (finite frequency as k -> 0) whose dispersion differs from the "
          "granular-crystal prediction.", "",
          f"Optical-like here: Omega_R(k_min) >= {OPTICAL_RATIO:g} Omega_T(k_min) and >= "
          "Omega_R(k_max)/2. Unlike the crystal: the relative change of Omega_R from the "
          "smallest to the largest fitted k differs from that of the triangular crystal's "
          f"rotational branch at the same k_t by more than {Z:g} sigma.", "",
          "| point | eps | R fits | Omega_R(k_a) (k_a) | Gamma_R(k_a) | Omega_R/Omega_T at k_a "
          "| change to k_b (k_b) | crystal's change | optical-like | unlike the crystal |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rot:
        if not r.get("fits"):
            L.append(f"| {r['point']} | {r['eps']:g} | 0 ({r['reason']} at k_min) | | | | | | "
                     "| |")
            continue
        L.append(f"| {r['point']} | {r['eps']:g} | {r['fits']} | {r['omega_a']:.4g} +- "
                 f"{_f(r['omega_a_err'], 2)} ({r['k_a']:.3g}) | {r['gamma_a']:.3g} | "
                 f"{_f(r['ratio_to_t'], 3)} | {r['change']:+.3f} +- {_f(r['change_err'], 2)} "
                 f"({r['k_b']:.3g}) | {r['change_crystal']:+.3f} | "
                 f"{'yes' if r['optical'] else 'no'} | "
                 f"{'yes' if r['unlike_crystal'] else 'no'} |")
    L += ["", "## 5. The rotational band in the density of states", "",
          "| k_t/k_n | frictionless band top (1/t0) | share of modes above it | peak above it |",
          "|---|---|---|---|"]
    for r in statements["dos"]:
        L.append(f"| {r['kt']:g} | {r['band_top_frictionless']:.4g} | "
                 f"{r['share_above']:.3f} | {_f(r['peak_above'])} |")
    L += ["", "## Ioffe-Regel limits", "", "| point | eps | pol | k_IR | Omega_IR | bracketed |",
          "|---|---|---|---|---|---|"]
    for r in statements["ir"]:
        L.append(f"| {r['point']} | {r['eps']:g} | {r['pol']} | {_f(r['k_ir'])} | "
                 f"{_f(r['omega_ir'])} | {'yes' if r['bracketed'] else 'no'} |")
    L += ["", "Figures: " + ", ".join(f"`figures/{f}.png`" for f in figures), ""]
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(L) + "\n")


def _ir_rows(points, eps_list) -> list[dict]:
    rows = []
    for p in points:
        pols = [str(x) for x in p.ds["pol"].values]
        eps_v = [float(e) for e in p.ds["eps"].values]
        for eps in eps_list:
            if not any(abs(e - eps) < 1e-12 for e in eps_v):
                continue
            ie = int(np.argmin(np.abs(np.asarray(eps_v) - eps)))
            for ip, pol in enumerate(pols):
                rows.append({"point": p.label, "eps": eps, "pol": pol,
                             "k_ir": _nan(p.ds["k_ir"].values[ie, ip]),
                             "omega_ir": _nan(p.ds["omega_ir"].values[ie, ip]),
                             "bracketed": bool(p.ds["ir_bracketed"].values[ie, ip])})
    return rows


def write_friction_outputs(cfg, root: Path, echo: Callable[[str], None] = print) -> dict:
    """Analyses, figures, report.md of a study with friction points; returns the summary."""
    from granular_sound.io.formats import load_configuration
    from granular_sound.study import friction_figures as F
    from granular_sound.study.layout import dos_path, packing_path

    root = Path(root)
    points = load_points(cfg, root, echo)
    lx = load_configuration(packing_path(root, 0)).box.lx
    fig_dir = root / "figures"
    figs = []
    kts = sorted({p.kt for p in points if p.kt > 0})
    crystal = None
    if kts:
        kt_c = kts[len(kts) // 2]
        kk = np.geomspace(2 * math.pi / lx, max(float(p.ds["k"].max()) for p in points), 40)
        crystal = {"R": (kk, np.array([crystal_r(k, kt_c) for k in kk]))}
    for eps in cfg.eps:
        F.fig_dispersion(points, eps, fig_dir / f"dispersion_eps{eps:g}", crystal=crystal)
        F.fig_phase_speed(points, eps, fig_dir / f"phase_speed_eps{eps:g}")
        figs += [f"dispersion_eps{eps:g}", f"phase_speed_eps{eps:g}"]
        rpoints = [p for p in points if "R" in [str(x) for x in p.ds["pol"].values]]
        if rpoints:
            F.fig_rotational_vaf(rpoints, eps, fig_dir / f"vaf_R_eps{eps:g}")
            figs.append(f"vaf_R_eps{eps:g}")
    F.fig_ioffe_regel(points, fig_dir / "ioffe_regel")
    figs.append("ioffe_regel")
    curves = []
    for kt in sorted({p.kt for p in points}):
        path = dos_path(root, kt)
        if path.exists():
            w, g = read_dos_csv(path)
            curves.append((f"k_t/k_n = {kt:g}" if kt > 0 else "frictionless", kt, w, g))
    if curves:
        F.fig_rotational_dos([(c[0], c[2], c[3]) for c in curves], fig_dir / "dos")
        figs.append("dos")
    statements = {
        "speed_vs_etat": _speed_pairs(points, cfg.eps, "etat"),
        "speed_vs_eps": _speed_pairs(points, cfg.eps, "eps"),
        "dips": _dip_depths(points, cfg.eps),
        "rotational": _rotational(points, cfg.eps),
        "dos": _dos_rows(curves),
        "ir": _ir_rows(points, cfg.eps),
    }
    write_friction_report(root / "report.md", cfg, points, statements, figs, lx)
    echo(f"figures: {', '.join(figs)} in {fig_dir}")
    return {"preset": cfg.preset, "version": __version__, "n": cfg.n, "samples": cfg.samples,
            "eps": list(cfg.eps), "k_indices": list(cfg.k_indices), "box": lx,
            "friction": [[p.kt, p.etat] for p in points],
            "moduli": {p.label: {k: _nan(v) for k, v in p.v0.items()
                                 if isinstance(v, (int, float))} for p in points},
            "statements": statements, "figures": figs, "config": cfg.to_dict()}


def crystal_r(k: float, kt: float) -> float:
    """The triangular crystal's rotational branch at |k| along x (1/t0)."""
    from granular_sound.jamming.crystal import crystal_branches

    return float(crystal_branches(np.array([k, 0.0]), kt)[2])
