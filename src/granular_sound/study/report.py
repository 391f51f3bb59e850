"""A study's outputs after its tasks: analysis, figures, summary.json and report.md.

The report sets each of the paper's fourteen claims beside what this run measured: the
value of every check with its standard error over samples (the delete-one-sample jackknife
of the whole analysis, :mod:`granular_sound.study.verdicts`), the tolerance that decided
it, the verdict, and whether this system size can resolve the claim
(:mod:`granular_sound.study.claims`).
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


def _load_moduli(root: Path, samples: int) -> list[dict]:
    from granular_sound.study.layout import moduli_path

    return [json.loads(moduli_path(root, s).read_text()) for s in range(samples)]


def mean_moduli(mods: list[dict]) -> dict:
    """Mean over samples of every numeric entry of the moduli files, with ``v_l_stderr``
    and ``v_t_stderr`` = s / sqrt(n) over samples (d0/t0; NaN for one sample)."""
    n = len(mods)
    keys = [k for k, v in mods[0].items() if isinstance(v, (int, float))]
    out = {k: float(np.mean([m[k] for m in mods])) for k in keys}
    for name in ("v_l", "v_t"):
        out[f"{name}_stderr"] = float(np.std([m[name] for m in mods], ddof=1) / math.sqrt(n)) \
            if n > 1 else math.nan
    return out


def _mean_moduli(root: Path, samples: int) -> dict:
    return mean_moduli(_load_moduli(root, samples))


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
def replicate_analyses(cfg: StudyConfig, root: Path, mods: list[dict] | None = None,
                       echo: Callable[[str], None] = print) -> list[tuple]:
    """The jackknife's replicates: for each sample s, the analysis of every run but those of
    s (same fit model and options as the study's) and the moduli averaged without s.
    Empty for a study of one sample. Costs (samples - 1) analyses of the whole study."""
    import warnings

    from granular_sound.analysis.dataset import analyze_runs
    from granular_sound.errors import GranularSoundWarning
    from granular_sound.study.layout import run_path

    if cfg.samples < 2:
        return []
    if mods is None:
        mods = _load_moduli(root, cfg.samples)
    echo(f"report: errors over samples, {cfg.samples} analyses without one sample each")
    out = []
    for drop in range(cfg.samples):
        runs = [str(run_path(root, s, e, k)) for s in range(cfg.samples) if s != drop
                for e in cfg.eps for k in cfg.k_indices]
        with warnings.catch_warnings():
            # the analysis of all samples has reported them already
            warnings.simplefilter("ignore", GranularSoundWarning)
            ds, _ = analyze_runs(runs, model=cfg.model)
        out.append((ds, mean_moduli([m for s, m in enumerate(mods) if s != drop])))
    return out


def measure_claims(ds, mod: dict, cfg: StudyConfig, lx: float,
                   replicates: list[tuple] = ()) -> list[dict]:
    """Each claim of the paper with what this study measured, its errors and its verdict
    (:func:`granular_sound.study.claims.measure_claims`)."""
    from granular_sound.study import claims

    return claims.measure_claims(ds, mod, cfg, lx, replicates)


def _cell(x) -> str:
    return str(x).replace("|", "/")


def _pm(value, se) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, str):
        return value
    if se is None:
        return f"{value:.4g} +- ?"
    return f"{value:.4g} +- {se:.2g}"


#: A claim with more step checks than this lists only those that did not pass.
MAX_STEPS_SHOWN = 10


def _checks_table(c: dict) -> list[str]:
    rows = ["| check | value +- standard error | error from | expected | criterion | verdict |",
            "|---|---|---|---|---|---|"]
    checks = c["checks"]
    steps = [x for x in checks if x["step"]]
    show_all = len(steps) <= MAX_STEPS_SHOWN
    for x in checks:
        if x in steps and not show_all and x["verdict"] == "reproduced":
            continue
        verdict = x["verdict"] or "-"
        if x["verdict"] == "not resolved" and x["reason"]:
            verdict += f": {x['reason']}"
        name = x["name"] + (f" ({x['note']})" if x["note"] else "")
        rows.append("| " + " | ".join(_cell(v) for v in (
            name, _pm(x["value"], x["stderr"]), x["stderr_method"] or "-",
            x["expected"] or "-", x["criterion"], verdict)) + " |")
    if not show_all:
        bad = sum(x["verdict"] != "reproduced" for x in steps)
        rows.append(f"| {len(steps) - bad} further step checks passed | | | | | |")
    return rows


def write_report(path: Path, cfg: StudyConfig, claims: list[dict], mod: dict, lx: float,
                 figures: list[str], wall: float | None = None) -> None:
    """report.md: one row per claim (the decisive check's value with its standard error,
    the tolerance that decided it, the verdict), then every check of every claim."""
    from granular_sound.study.verdicts import Z

    lines = [
        f"# granular-sound study report ({cfg.preset})",
        "",
        f"granular-sound {__version__}; N = {cfg.n} disks, {cfg.samples} samples (seeds "
        f"{cfg.seed}..{cfg.seed + cfg.samples - 1}), phi = {cfg.phi}, box L = {lx:.4g} d0, "
        f"k_min = 2 pi/L = {2 * math.pi / lx:.4g} / d0; eps = {cfg.eps}; wave indices "
        f"{cfg.k_indices}; fit model `{cfg.model}`.",
        "",
        f"Continuum limit from the moduli (mean over samples +- standard error): v_L(0) = "
        f"{_pm(mod['v_l'], _finite(mod.get('v_l_stderr')))}, v_T(0) = "
        f"{_pm(mod['v_t'], _finite(mod.get('v_t_stderr')))} d0/t0; bulk modulus "
        f"{mod.get('bulk_modulus', math.nan):.4g}, shear modulus "
        f"{mod.get('shear_modulus', math.nan):.4g} k_n.",
        "",
        "## Verdicts",
        "",
        "| claim of the paper | paper | this run: decisive check, value +- standard error "
        "| tolerance | verdict | can this N resolve it? |",
        "|---|---|---|---|---|---|",
    ]
    for c in claims:
        meas = "no check" if not c["decisive"] else (
            f"{c['decisive']} = {_pm(c['value'], c['stderr'])} ({c['stderr_method']})")
        verdict = c["verdict"]
        if verdict == "not resolved" and c["reason"] and c["resolvable"].startswith("yes"):
            verdict += f": {c['reason']}"
        cells = [c["claim"], c["paper"], meas, c["criterion"] or "-", verdict, c["resolvable"]]
        lines.append("| " + " | ".join(_cell(x) for x in cells) + " |")
    lines += [
        "",
        "Verdicts: *reproduced* / *not reproduced* when the data decide, *not resolved* when "
        "this system size or k range cannot decide (last column) or the errors are too large "
        "(the reason follows the verdict). A claim is not reproduced when any of its checks "
        "is, reproduced when all are.",
        "",
        "## How the errors and tolerances are made",
        "",
        "- Standard error over samples: the delete-one-sample jackknife, the whole analysis "
        "repeated without each sample in turn, se^2 = (n-1)/n sum_i (theta_i - mean)^2 "
        f"(n = {cfg.samples}: {max(cfg.samples - 1, 0)} degree(s) of freedom).",
        "- Fit covariance: the delta method through every fit of Eq. (7) (its covariance of "
        "Omega, Gamma) and the standard error of v(0) from the moduli.",
        "- Regression residuals: for an attenuation exponent, the residual standard error of "
        "the straight line ln Gamma = p ln Omega + c.",
        "- A check uses the largest of these that is defined and names it ('error from'). "
        "A statistic that some delete-one replicate cannot form is not resolved.",
        f"- Tolerances: z = {Z:g} standard errors; a family of m one-sided step checks uses "
        "the Bonferroni factor z_m = Phi^-1(1 - (1 - Phi(2))/m); a number of the paper quoted "
        "to d digits carries ref_sd = half a unit of its last digit / sqrt(3).",
        "- Dip of v(Omega) = Omega/k (modes below the IR limit): the minimum, refined by the "
        "parabola in (ln Omega, v) through it and its two neighbours; depth 1 - v_min/v(0), "
        "position Omega_dip (undefined when the minimum is the first or last mode), rise = "
        "(max v above Omega_dip - v_min)/v(0).",
        "- Low-Omega exponent of Gamma: least squares of ln Gamma on ln Omega over the modes "
        "below the IR limit with Omega <= 0.04 (L) or 0.03 (T), where the paper places the end "
        "of the Rayleigh regime; at least 3 modes; resolved when z se <= 0.5.",
        "",
        "## Checks of each claim",
    ]
    for c in claims:
        lines += ["", f"### {c['claim']}", "", f"Paper: {c['paper']}. Verdict: "
                  f"**{c['verdict']}**. Measured: {c['measured']}.", ""]
        lines += _checks_table(c)
    lines += ["", "Figures: " + ", ".join(f"`figures/{f}.png`" for f in figures), ""]
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")


def _finite(x):
    return None if x is None or not math.isfinite(float(x)) else float(x)


def write_outputs(cfg: StudyConfig, root: Path, results: dict,
                  echo: Callable[[str], None] = print) -> dict:
    """Analysis, figures, report; returns the summary dict (written by the caller)."""
    from granular_sound.analysis.dataset import analyze_runs
    from granular_sound.study.layout import packing_path, run_path
    from granular_sound.study.verdicts import Z

    runs = [str(run_path(root, s, e, k)) for s in range(cfg.samples) for e in cfg.eps
            for k in cfg.k_indices]
    ds, summ = analyze_runs(runs, out=root / "analysis.nc", model=cfg.model)
    mods = _load_moduli(root, cfg.samples)
    mod = mean_moduli(mods)
    from granular_sound.io.formats import load_configuration

    lx = load_configuration(packing_path(root, 0)).box.lx
    figs = make_figures(cfg, root, ds, mod, echo)
    reps = replicate_analyses(cfg, root, mods, echo)
    claims = measure_claims(ds, mod, cfg, lx, reps)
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
        "v_l0_stderr": _finite(mod["v_l_stderr"]),
        "v_t0_stderr": _finite(mod["v_t_stderr"]),
        "moduli": {k: _finite(v) for k, v in mod.items()},
        "ir": summ["ir"],
        "modes": summ["modes"],
        "claims": claims,
        "verdict_rules": {
            "z": Z,
            "stderr": "largest defined of: jackknife over samples (delete one sample), fit "
                      "covariance (delta method), regression residuals",
            "step_families": "Bonferroni z_m = Phi^-1(1 - (1 - Phi(z))/m)",
            "paper_rounding": "half a unit of the last quoted digit / sqrt(3)",
        },
        "config": cfg.to_dict(),
    }
