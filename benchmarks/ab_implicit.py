"""One Crank-Nicolson step of this tree against another tree's, in the same process.

    git archive 27cfbf0 src | tar -x -C OLD
    python benchmarks/ab_implicit.py --old OLD/src --sizes 16 18 --blocks 1 4

For each N (a tiled jammed packing, as bench_dynamics makes them) and block size nb: both
trees' ``CrankNicolson`` on the same operator, eps, dt = 2 and wave block; the largest
relative difference of their records over 50 steps, then the time per recorded step of
each, interleaved (5 rounds of 10 steps, medians), and one CHOLMOD solve of the block.
Only the ratio means anything on a shared machine.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np
from bench_dynamics import get_packing

from granular_sound.dynamics.implicit import CrankNicolson
from granular_sound.dynamics.waves import initial_velocities
from granular_sound.jamming.packing import analyse
from granular_sound.operators.contact_operator import build_operator


def _old_class(src: Path):
    """``CrankNicolson`` of the tree at ``src``, loaded under another module name (its
    other imports resolve to this tree's package)."""
    path = src / "granular_sound" / "dynamics" / "implicit.py"
    spec = importlib.util.spec_from_file_location("old_implicit", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["old_implicit"] = mod
    spec.loader.exec_module(mod)
    return mod.CrankNicolson


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", type=Path, required=True, help="the other tree's src folder")
    ap.add_argument("--sizes", type=int, nargs="+", default=[16], help="log2 N")
    ap.add_argument("--blocks", type=int, nargs="+", default=[1, 4])
    ap.add_argument("--eps", type=float, default=0.2)
    ap.add_argument("--base-n", type=int, default=4096)
    ap.add_argument("--cache", type=Path, default=Path(__file__).parent / ".cache")
    args = ap.parse_args()
    old_cls = _old_class(args.old)
    print("| N | nb | records: max rel. difference | step, this tree (ms) | step, other (ms) "
          "| solve (ms) | other / this |")
    print("|---|---|---|---|---|---|---|")
    for log2n in args.sizes:
        p = get_packing(log2n, args.base_n, args.cache)
        op = build_operator(p, analyse(p))
        r0 = p.positions[op.active]
        for nb in args.blocks:
            k = np.array([[2 * np.pi / p.box.lx * (1 + b % 2), 0.0] for b in range(nb)])
            e = np.array([[1.0, 0.0] if b < 2 else [0.0, 1.0] for b in range(nb)])
            v0 = initial_velocities(r0, k, e)
            new, old = CrankNicolson(op, r0, args.eps, 2.0, k), old_cls(op, r0, args.eps, 2.0, k)
            rn, ro = new.run(v0, 50, 5), old.run(v0, 50, 5)
            diff = np.abs(rn - ro).max() / np.abs(ro).max()
            sn, _ = new.start(v0)
            so, _ = old.start(v0)
            rhs = np.ascontiguousarray(v0.reshape(-1, nb))
            out = np.empty_like(rhs)
            tn, to, ts = [], [], []
            for _ in range(5):
                t0 = time.perf_counter()
                new.advance(sn, 10, 1)
                tn.append((time.perf_counter() - t0) / 10)
                t0 = time.perf_counter()
                old.advance(so, 10, 1)
                to.append((time.perf_counter() - t0) / 10)
                t0 = time.perf_counter()
                for _ in range(5):
                    new.lu.solve_into(rhs, out)
                ts.append((time.perf_counter() - t0) / 5)
            a, b, c = np.median(tn), np.median(to), np.median(ts)
            print(f"| 2^{log2n} | {nb} | {diff:.1e} | {1e3 * a:.1f} | {1e3 * b:.1f} | "
                  f"{1e3 * c:.1f} | {b / a:.2f} |", flush=True)


if __name__ == "__main__":
    main()
