"""Crank-Nicolson against velocity Verlet on the longest waves: where the implicit step pays.

    python benchmarks/bench_implicit.py --sizes 14 16 18 --blocks 1 4

For each N (a jammed packing tiled to 2^log2n disks, as bench_dynamics makes them) and
block size nb, it times in one run: the factorisation of S = I + hB/2 + h^2 D/4 (CHOLMOD,
or SuperLU with ``--solver superlu``) and the memory it holds, one implicit step and the
solve inside it, and one explicit fused step.
It then prices the lowest wave index of a study block (t_max = 8 transverse periods at
v_T = 0.3): Verlet at the study's step (``study.tasks.block_steps``: 120 steps per L period,
at most 0.4 of the stability limit of the bounds lambda_max(D) <= 8, lambda_max(B) <= 8 eps)
against Crank-Nicolson at ``--steps-per-period`` steps per period of the longitudinal mode
(v_L = 1), recording every step, factorisation included. Only ratios within one run are
meaningful on a shared machine.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import psutil
from bench_dynamics import get_packing, time_steps

from granular_sound.dynamics.implicit import STEPS_PER_PERIOD, CrankNicolson
from granular_sound.dynamics.simulation import accurate_verlet_timestep, stability_limit
from granular_sound.dynamics.waves import as_modes, initial_velocities, mode_block
from granular_sound.jamming.packing import analyse
from granular_sound.operators.contact_operator import build_operator

V_L, V_T = 1.0, 0.3  # continuum speeds at phi = 0.9 (d0/t0), for the pricing only
LAMBDA_BOUND = 8.0  # the study's bound on lambda_max(D) (study.tasks.LAMBDA_BOUND)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[14, 16], help="log2 N")
    ap.add_argument("--blocks", type=int, nargs="+", default=[1, 4])
    ap.add_argument("--eps", type=float, default=0.2)
    ap.add_argument("--steps-per-period", type=float, default=float(STEPS_PER_PERIOD))
    ap.add_argument("--base-n", type=int, default=4096)
    ap.add_argument("--cache", type=Path, default=Path(__file__).parent / ".cache")
    ap.add_argument("--min-time", type=float, default=2.0, help="seconds per explicit timing")
    ap.add_argument("--solver", choices=["cholmod", "superlu"], default=None,
                    help="sparse solver of the implicit step (default: cholmod if installed)")
    args = ap.parse_args()
    if any(not 10 <= s <= 22 for s in args.sizes):
        raise SystemExit(f"--sizes {args.sizes}: accepted are 10 ... 22")

    print("| N | nb | solver | factorisation (s) | factor (MiB) | implicit step (ms) "
          "| its solve (ms) | explicit step (ms) | k_min | Verlet steps | CN steps (dt) "
          "| Verlet (s) | CN incl. factor (s) | CN gain |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for log2n in args.sizes:
        packing = get_packing(log2n, args.base_n, args.cache)
        state = analyse(packing)
        op = build_operator(packing, state)
        r0 = packing.positions[op.active]
        lx = packing.box.lx
        k_min = 2 * math.pi / lx
        t_max = 8 * 2 * math.pi / (V_T * k_min)
        dt_cn = 2 * math.pi / (V_L * k_min) / args.steps_per_period
        dt_verlet = accurate_verlet_timestep(
            stability_limit(LAMBDA_BOUND, args.eps * LAMBDA_BOUND), V_L * k_min)
        n_verlet = math.ceil(t_max / dt_verlet)
        n_cn = math.ceil(t_max / dt_cn)
        for nb in args.blocks:
            modes = as_modes([(1, "LT"[i % 2], "xy"[(i // 2) % 2]) for i in range(nb)])
            k, e = mode_block(packing.box, modes)
            v0 = initial_velocities(r0, k, e)
            rss0 = psutil.Process().memory_info().rss
            t0 = time.perf_counter()
            cn = CrankNicolson(op, r0, args.eps, dt_cn, k, solver=args.solver)
            t_fact = time.perf_counter() - t0
            lu = getattr(cn.lu, "_f", cn.lu)  # the solver's own object
            # SuperLU: its factors' arrays; CHOLMOD: what the process holds after factorising
            fact_mib = ((lu.L.data.nbytes + lu.U.data.nbytes + lu.L.indices.nbytes
                         + lu.U.indices.nbytes) / 2**20 if hasattr(lu, "L")
                        else (psutil.Process().memory_info().rss - rss0) / 2**20)
            n_probe = 20
            t0 = time.perf_counter()
            cn.run(v0, n_probe, 1)  # a record every step, as the study's implicit blocks
            t_imp = (time.perf_counter() - t0) / n_probe
            rhs = np.ascontiguousarray(v0.reshape(-1, nb))
            out = np.empty_like(rhs)
            t0 = time.perf_counter()
            for _ in range(n_probe):
                cn.lu.solve_into(rhs, out)
            t_solve = (time.perf_counter() - t0) / n_probe
            t_exp = time_steps(op, packing, nb, args.eps, args.min_time, parallel=True)
            cost_v = n_verlet * t_exp
            cost_cn = t_fact + n_cn * t_imp
            print(f"| 2^{log2n} | {nb} | {cn.solver} | {t_fact:.2f} | {fact_mib:.0f} | "
                  f"{1e3 * t_imp:.2f} | {1e3 * t_solve:.2f} | {1e3 * t_exp:.3f} | "
                  f"{k_min:.4g} | {n_verlet} | "
                  f"{n_cn} ({dt_cn:.3g}) | "
                  f"{cost_v:.1f} | {cost_cn:.1f} | {cost_v / cost_cn:.1f}x |", flush=True)
        del op


if __name__ == "__main__":
    main()
