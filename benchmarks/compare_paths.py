"""The fits of one study against those of another on the same packings: does a change of
integrator path move any fitted Omega or Gamma by more than its standard error?

Reads the ``analysis.nc`` of each study folder (``granular-sound reproduce``) and, for every
(eps, pol, k) that both fit (``fit_ok``), prints the mapped Omega and Gamma of each, their
difference and that difference in units of the standard error of the reference fit
(``fit_omega_err``, ``fit_gamma_err``: the fit covariance of the ensemble VAF). The
reference may be split over several folders (one per eps when its step depends on eps).
The studies must share the packings (the same n, samples and seed), so what differs is the
integrator alone::

    granular-sound reproduce --preset small --out new
    granular-sound reproduce --preset small --dump-config > old.toml   # then edit: eps,
    #   integrator = "verlet", dt = the older rule's step at those eps, fig1 = false
    granular-sound reproduce --config old.toml --out old
    python benchmarks/compare_paths.py --new new --ref old [old2 ...] [--json out.json]

Exit status 0 when no fit moves by more than ``--limit`` standard errors (default 1), else 1.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def _fits(folder: Path) -> dict:
    """{(eps, pol, k): (Omega, Gamma, Omega_err, Gamma_err, t_max of the fit)} of the ok
    fits of a study's analysis."""
    import xarray as xr

    path = folder / "analysis.nc"
    if not path.is_file():
        raise SystemExit(f"error: {str(path)!r} does not exist: run the study to its end first")
    out = {}
    names = ("fit_omega", "fit_gamma", "fit_omega_err", "fit_gamma_err", "fit_t_max")
    try:
        with xr.open_dataset(path) as ds:
            arr = {v: ds[v].values for v in names + ("fit_ok",)}
            eps, pols, ks = ds["eps"].values, ds["pol"].values, ds["k"].values
    except (OSError, ValueError, KeyError) as exc:
        raise SystemExit(f"error: {str(path)!r} is not a study's analysis file "
                         f"(granular-sound reproduce writes one): {exc}") from None
    for ie, e in enumerate(eps):
        for ip, p in enumerate(pols):
            for ik, k in enumerate(ks):
                if bool(arr["fit_ok"][ie, ip, ik]):
                    key = (round(float(e), 9), str(p), round(float(k), 9))
                    out[key] = tuple(float(arr[v][ie, ip, ik]) for v in names)
    if not out:
        raise SystemExit(f"error: {str(path)!r} has no fit with fit_ok")
    return out


def _relative(x: float, x0: float) -> float:
    """|x - x0| / |x0|; 0 when both are 0, infinite when only x0 is (a Gamma fitted at its
    bound 0)."""
    if x0 == 0:
        return 0.0 if x == 0 else math.inf
    return abs(x - x0) / abs(x0)


def compare(new: dict, ref: dict) -> list[dict]:
    """One row per (eps, pol, k) fitted in both."""
    rows = []
    for key in sorted(set(new) & set(ref)):
        (om, ga, _, _, _), (om0, ga0, dom0, dga0, tmax) = new[key], ref[key]
        rows.append({
            "eps": key[0], "pol": key[1], "k": key[2], "omega": om, "omega_ref": om0,
            "gamma": ga, "gamma_ref": ga0, "omega_err": dom0, "gamma_err": dga0,
            "d_omega_se": abs(om - om0) / dom0 if dom0 > 0 else math.inf,
            "d_gamma_se": abs(ga - ga0) / dga0 if dga0 > 0 else math.inf,
            "d_omega_rel": _relative(om, om0), "d_gamma_rel": _relative(ga, ga0),
            "fit_t_max": tmax,
        })
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--new", type=Path, required=True, help="the study of the new path")
    ap.add_argument("--ref", type=Path, nargs="+", required=True,
                    help="the study (or studies, disjoint in eps) of the reference path")
    ap.add_argument("--limit", type=float, default=1.0, help="standard errors (default 1)")
    ap.add_argument("--json", type=Path, help="write every row here")
    a = ap.parse_args(argv)
    if not (math.isfinite(a.limit) and a.limit > 0):
        raise SystemExit(f"error: --limit {a.limit!r}: must be a finite number > 0")
    new = _fits(a.new)
    ref: dict = {}
    for folder in a.ref:
        part = _fits(folder)
        clash = set(part) & set(ref)
        if clash:
            raise SystemExit(f"error: {str(folder)!r} repeats the fits {sorted(clash)[:3]} "
                             "of an earlier --ref folder: give folders disjoint in eps")
        ref.update(part)
    rows = compare(new, ref)
    if not rows:
        raise SystemExit("error: the two studies have no (eps, pol, k) fitted in both")
    print("| eps | pol | k | Omega new | Omega ref | dOmega / SE | Gamma new | Gamma ref | "
          "dGamma / SE |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['eps']:g} | {r['pol']} | {r['k']:.4f} | {r['omega']:.6g} | "
              f"{r['omega_ref']:.6g} | {r['d_omega_se']:.2f} | {r['gamma']:.4g} | "
              f"{r['gamma_ref']:.4g} | {r['d_gamma_se']:.2f} |")
    worst_o = max(rows, key=lambda r: r["d_omega_se"])
    worst_g = max(rows, key=lambda r: r["d_gamma_se"])
    over = [r for r in rows if max(r["d_omega_se"], r["d_gamma_se"]) > a.limit]
    only_new, only_ref = len(set(new) - set(ref)), len(set(ref) - set(new))
    print(f"\n{len(rows)} fits in both ({only_new} ok in the new study only, {only_ref} in the "
          f"reference only); largest |dOmega| / SE = {worst_o['d_omega_se']:.2f} (eps "
          f"{worst_o['eps']:g}, {worst_o['pol']}, k = {worst_o['k']:.4f}), largest |dGamma| "
          f"/ SE = {worst_g['d_gamma_se']:.2f} (eps {worst_g['eps']:g}, {worst_g['pol']}, "
          f"k = {worst_g['k']:.4f}); {len(over)} beyond {a.limit:g} SE")
    if a.json:
        from granular_sound.io.atomic import atomic_path

        with atomic_path(a.json) as tmp:
            tmp.write_text(json.dumps({"rows": rows, "limit": a.limit, "beyond": len(over),
                                       "only_new": only_new, "only_ref": only_ref}, indent=1))
    return 0 if not over else 1


if __name__ == "__main__":
    sys.exit(main())
