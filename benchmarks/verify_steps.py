"""The study's steps against velocity Verlet at a tenth of the older step, on one packing.

    python benchmarks/verify_steps.py PACKING --eps 0 0.2 1 --k-index 1 2 3 5 \
        --integrator verlet crank-nicolson --out DIR

For each eps, wave index and integrator: the block (L and T along x) at the step
``study.tasks.block_steps`` gives it, and velocity Verlet at dt ~ 0.00707 (a tenth of the
older rule's 0.0707) on the same record grid; both analysed (both fit models, the exact
integrator map). Prints a markdown table of the relative differences of the mapped Omega
and Gamma and the largest VAF difference (for Crank-Nicolson of its VAF mapped pole by
pole, ``tests/test_step_accuracy.py``), with both runs' wall times. The fine runs are
kept in DIR and reused when rerun. ``--cn-steps-per-period S`` runs Crank-Nicolson at S
steps per L period instead of the study's rule (the fine run then on that grid);
``--verlet-fraction F`` bounds Verlet's step by F of its stability limit instead of the
study's ``simulation.stability_fraction(eps)``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_step_accuracy import FINE_DT, V_L, V_T, _compare  # noqa: E402

from granular_sound.dynamics.implicit import accurate_timestep  # noqa: E402
from granular_sound.dynamics.simulation import (  # noqa: E402
    accurate_verlet_timestep,
    simulate,
    stability_limit,
)
from granular_sound.dynamics.waves import Mode  # noqa: E402
from granular_sound.io.loading import load_packing  # noqa: E402
from granular_sound.study.config import preset  # noqa: E402
from granular_sound.study.tasks import LAMBDA_BOUND, block_steps  # noqa: E402


def fit_columns(w: dict) -> str:
    """The table's Omega (paper / dho), Gamma (paper / dho) and VAF columns of one
    comparison ``w`` (``test_step_accuracy._compare``)."""
    return (f"{w['paper fit_omega']:.1e} / {w['dho fit_omega']:.1e} | "
            f"{w['paper fit_gamma']:.1e} / {w['dho fit_gamma']:.1e} | {w['vaf']:.1e}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("packing", type=Path)
    ap.add_argument("--eps", type=float, nargs="+", default=[0.0, 0.2, 1.0])
    ap.add_argument("--k-index", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--integrator", nargs="+", default=["verlet", "crank-nicolson"],
                    choices=["verlet", "crank-nicolson"])
    ap.add_argument("--out", type=Path, required=True, help="folder for the run files")
    ap.add_argument("--cn-steps-per-period", type=float, default=None,
                    help="Crank-Nicolson's steps per L period instead of the study's "
                    "implicit.STEPS_PER_PERIOD (>= 4)")
    ap.add_argument("--verlet-fraction", type=float, default=None,
                    help="bound Verlet's step by this fraction of its stability limit "
                    "instead of the study's simulation.stability_fraction(eps), in (0, 1)")
    a = ap.parse_args()
    if a.cn_steps_per_period is not None and not a.cn_steps_per_period >= 4:
        ap.error(f"--cn-steps-per-period {a.cn_steps_per_period!r}: must be a number >= 4")
    if a.verlet_fraction is not None and not 0 < a.verlet_fraction < 1:
        ap.error(f"--verlet-fraction {a.verlet_fraction!r}: must be in (0, 1)")
    a.out.mkdir(parents=True, exist_ok=True)
    p, st = load_packing(a.packing, allow_relax=False)
    print(f"N = {p.n}, L = {p.box.lx:.4g}")
    print("| integrator | eps | n | dt | Omega (paper / dho) | Gamma (paper / dho) | VAF "
          "| wall: run / fine (s) |")
    print("|---|---|---|---|---|---|---|---|")
    for integrator in a.integrator:
        cfg = preset("small").to_dict()
        cfg.update(n=p.n, integrator=integrator)
        for eps in a.eps:
            for n in a.k_index:
                k = 2 * math.pi * n / p.box.lx
                t_max = min(max(cfg["periods"] * 2 * math.pi / (V_T * k), cfg["t_min"]),
                            cfg["t_cap"])
                sample_dt = min(2 * math.pi / (V_L * k) / cfg["samples_per_period"], 1.0)
                period_l = p.box.lx / (V_L * n)
                dt, every, _ = block_steps(cfg, eps, t_max, sample_dt, period_l)
                if integrator == "crank-nicolson" and a.cn_steps_per_period:
                    dt = accurate_timestep(2 * math.pi / period_l, a.cn_steps_per_period)
                if integrator == "verlet" and a.verlet_fraction:  # the study's limit, bound
                    dt = accurate_verlet_timestep(
                        stability_limit(LAMBDA_BOUND, eps * LAMBDA_BOUND),
                        2 * math.pi / period_l, cfg["steps_per_period"], a.verlet_fraction)
                    every = max(1, int(round(sample_dt / dt)))
                interval = dt * every
                t_max = math.floor(t_max / interval) * interval
                modes = [Mode(n, pol, "x") for pol in ("L", "T")]
                run = a.out / f"{integrator}_{eps:g}_{n}_{dt:.6g}.nc"
                t0 = time.perf_counter()
                simulate(p, st, eps=eps, modes=modes, t_max=t_max, dt=dt, sample_every=every,
                         out=run, progress=False, overwrite=True, integrator=integrator)
                t1 = time.perf_counter()
                m = max(1, math.ceil(interval / FINE_DT))
                ref = a.out / f"fine_{eps:g}_{n}_{interval / m:.8g}_{m}_{t_max:.8g}.nc"
                if not ref.exists():
                    simulate(p, st, eps=eps, modes=modes, t_max=t_max, dt=interval / m,
                             sample_every=m, out=ref, progress=False)
                t2 = time.perf_counter()
                w = _compare(run, ref, integrator)
                print(f"| {integrator} | {eps:g} | {n} | {dt:.4g} | {fit_columns(w)} | "
                      f"{t1 - t0:.1f} / {t2 - t1:.1f} |", flush=True)


if __name__ == "__main__":
    main()
