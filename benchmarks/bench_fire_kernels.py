"""FIRE's per-iteration cost, free of iteration counts: the force pass (forces fused with
FIRE's sums, ``fire_forces.force_chunk``) and a whole iteration (mixing and Euler step,
then the force pass), one thread and all threads, on jammed packings.

Packings are k x k tilings of a FIRE packing of ``--base-n`` disks (bench_dynamics.py's
cache), every disk then displaced by a Gaussian of width 0.01 d0 so that FIRE has work to
do; a Verlet list of the default skin (0.45 d0, or ``--skin``) then stays valid for all timed
iterations. Each figure is the best of ``--repeats`` timings of ``--calls`` calls. The
memory floor is the bytes an iteration must stream (154 B per disk: positions,
velocities, forces, reference positions, diameters, group bases; plus the grouped Verlet
list) over the triad bandwidth measured in the same run.

    python benchmarks/bench_fire_kernels.py --sizes 14 16 18 21
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _best(fn, calls: int, repeats: int) -> float:
    fn()
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t) / calls)
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[14, 16, 18],
                    help="log2 N of each packing")
    ap.add_argument("--base-n", type=int, default=1024)
    ap.add_argument("--cache", type=Path, default=Path(__file__).resolve().parent / ".cache")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--calls", type=int, default=10)
    ap.add_argument("--skin", type=float, default=None,
                    help="Verlet skin (d0; default: FireParams' default)")
    a = ap.parse_args(argv)
    if a.skin is not None and not (0 < a.skin < 2):
        ap.error(f"--skin {a.skin}: accepted is 0 < skin < 2 (d0)")
    if a.repeats < 1 or a.calls < 1:
        ap.error(f"--repeats {a.repeats} and --calls {a.calls} must be >= 1")
    if any(s < 10 or s > 26 for s in a.sizes):
        ap.error(f"--sizes {a.sizes}: accepted are 10..26 (log2 N)")

    import numba
    from bench_dynamics import get_packing, triad_bandwidth

    from granular_sound.accel.flags import slp_vectorize
    from granular_sound.jamming import fire

    bw, _ = triad_bandwidth(2**25)
    print(f"# {numba.get_num_threads()} numba threads, triad {bw:.1f} GB/s, "
          f"{time.strftime('%Y-%m-%d %H:%M')}")
    print("| N | pairs/disk | padding | force pass 1 thread (ms) | force pass all (ms) | "
          "iteration 1 thread (ms) | iteration all (ms) | floor (ms) | iteration / floor | "
          "list build all (ms) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for log2n in a.sizes:
        pk = get_packing(log2n, a.base_n, a.cache)
        n = len(pk.diameters)
        pos = pk.positions + np.random.default_rng(1).normal(0.0, 0.01, pk.positions.shape)
        params = fire.FireParams() if a.skin is None else fire.FireParams(skin=a.skin)
        eng = fire._Engine(pos, pk.diameters, pk.box, params)
        eng.auto = False
        args = eng._args()
        ell = eng.groups[3]
        row = {}
        for mode in (0, 1):
            eng.mode = mode
            forces = fire._forces_par if mode else fire._forces_ser
            with slp_vectorize():
                row[f"f{mode}"] = _best(lambda f=forces, x=args: f(*x), a.calls, a.repeats)
                builds = eng.builds
                row[f"i{mode}"] = _best(lambda e=eng: e.advance(a.calls, -1.0), 1,
                                        a.repeats) / a.calls
            if eng.builds != builds:
                print(f"# N = {n}: the list was rebuilt while timing; iteration times "
                      "include builds", file=sys.stderr)
        build = _best(eng.rebuild, 1, a.repeats)  # list + groups, as FIRE rebuilds them
        # force pass: read x, v, x_ref, d, the groups' bases, write F; the list itself;
        # update pass: read v, F, x, write v, x
        nbytes = n * (16 * 3 + 8 + 2 + 16) + ell.nbytes + n * (16 * 3 + 16 * 2)
        floor = nbytes / (bw * 1e9)
        print(f"| {n} | {len(eng.nbr) / n:.2f} | {ell.size / len(eng.nbr) - 1:.0%} | "
              f"{row['f0'] * 1e3:.3g} | {row['f1'] * 1e3:.3g} | {row['i0'] * 1e3:.3g} | "
              f"{row['i1'] * 1e3:.3g} | {floor * 1e3:.3g} | {row['i1'] / floor:.1f} | "
              f"{build * 1e3:.3g} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
