"""Benchmark: sparse assembly of D and B, one application of D and B (matrix-free kernel vs
sparse CSR products) against the memory bandwidth, the moduli solve and KPM.

    python benchmarks/bench_matrices.py --n 16384 65536 262144 [--tile] [--json out.json]

Packings are made by FIRE (make_packing, seed --seed) and cached as HDF5 under --cache
(default benchmarks/.cache, git-ignored). With --tile, an N that is not cached but is a
square multiple k^2 of a cached packing is built by tiling it k x k (a periodic supercell:
still in exact force balance, same moduli, but ordered at large scale; fine for timings).

Bytes "moved" are the least a pass must stream from memory: the contact/CSR arrays once,
each vector read or written once (gathers assumed cached). The bandwidth floor is a
STREAM-like copy (numpy copyto, one thread) and triad (numba, all threads) measured in the
same run; ratio = time / (bytes / the faster of the two bandwidths).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import time
import tracemalloc
from pathlib import Path

import numba
import numpy as np
from numba import njit, prange

from granular_sound.geometry.box import Box
from granular_sound.geometry.ordering import morton_order
from granular_sound.io.formats import load_configuration, save_packing
from granular_sound.jamming.packing import Packing, analyse, make_packing
from granular_sound.operators.contact_operator import build_operator
from granular_sound.operators.matrices import damping_matrix, hessian_matrix, sparse_nbytes
from granular_sound.operators.products import force_block
from granular_sound.statics.dos import dos
from granular_sound.statics.elasticity import moduli

ROOT = Path(__file__).resolve().parents[1]
GIB = 2.0**30


@njit(parallel=True, cache=True)
def _triad(a, b, c, s):
    for i in prange(a.shape[0]):
        a[i] = b[i] + s * c[i]


def best_time(fn, repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def bandwidth(gib: float, repeat: int = 5) -> dict:
    """Copy (numpy, 1 thread) and triad (numba, all threads) bandwidth in GB/s."""
    n = int(gib * GIB / 8)
    a = np.ones(n)
    b = np.full(n, 2.0)
    c = np.full(n, 3.0)
    t_copy = best_time(lambda: np.copyto(b, a), repeat)
    _triad(a, b, c, 0.5)
    t_triad = best_time(lambda: _triad(a, b, c, 0.5), repeat)
    return {"copy_gbs": 2 * 8 * n / t_copy / 1e9, "triad_gbs": 3 * 8 * n / t_triad / 1e9}


def tile(p: Packing, k: int) -> Packing:
    """k x k periodic copies of a packing, in Morton order."""
    shifts = np.array([(i * p.box.lx, j * p.box.ly) for i in range(k) for j in range(k)])
    pos = (p.positions[None, :, :] + shifts[:, None, :]).reshape(-1, 2)
    diam = np.tile(p.diameters, k * k)
    box = Box(k * p.box.lx, k * p.box.ly)
    order = morton_order(pos, box)
    return Packing(pos[order], diam[order], box, {"tiled_from": p.n, "tiles": k * k})


def get_packing(n: int, seed: int, cache: Path, allow_tile: bool) -> tuple[Packing, str]:
    path = cache / f"packing_n{n}_seed{seed}.h5"
    if path.is_file():
        return load_configuration(path), "FIRE (cached)"
    if allow_tile:
        for f in sorted(cache.glob(f"packing_n*_seed{seed}.h5"),
                        key=lambda q: -int(q.name.split("_n")[1].split("_")[0])):
            m = int(f.name.split("_n")[1].split("_")[0])
            k = int(round(np.sqrt(n / m)))
            if m < n and k * k * m == n:
                return tile(load_configuration(f), k), f"tiled {k}x{k} from {m}"
    t0 = time.perf_counter()
    p = make_packing(n, seed=seed)
    save_packing(path, p)
    return p, f"FIRE ({time.perf_counter() - t0:.0f} s, now cached)"


def traced(fn):
    """(result, seconds, peak traced bytes) of fn()."""
    tracemalloc.start()
    tracemalloc.reset_peak()
    t0 = time.perf_counter()
    out = fn()
    dt = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return out, dt, peak


def run_one(n: int, args, bw: dict) -> dict:
    p, source = get_packing(n, args.seed, args.cache, args.tile)
    row = {"n": p.n, "source": source}
    st, row["t_analyse"], _ = traced(lambda: analyse(p))
    op, row["t_operator"], _ = traced(lambda: build_operator(p, st))
    row["n_contacts"] = op.n_contacts
    (D, B), row["t_assembly"], row["peak_assembly_gib"] = traced(
        lambda: (hessian_matrix(op), damping_matrix(op, 0.2)))
    row["peak_assembly_gib"] /= GIB
    row["maxrss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / GIB
    row["nnz"] = int(D.nnz)
    rng = np.random.default_rng(0)
    q = rng.standard_normal((op.n, 2, 1))
    v = rng.standard_normal((op.n, 2, 1))
    out = np.empty_like(q)
    args_k = (op.offsets, op.neighbors, op.nx, op.ny, op.a, 0.2, q, v, out)
    force_block(*args_k)
    row["t_matrix_free"] = best_time(lambda: force_block(*args_k), args.repeat)
    qf, vf = q.reshape(-1), v.reshape(-1)
    row["t_sparse"] = best_time(lambda: D @ qf + B @ vf, args.repeat)
    sparse = -(D @ qf + B @ vf)
    row["max_diff"] = float(np.abs(sparse - out.reshape(-1)).max() / np.abs(sparse).max())
    vec = 16 * op.n  # one [n, 2] float64 vector
    row["bytes_matrix_free"] = op.nbytes + 3 * vec
    row["bytes_sparse"] = sparse_nbytes(D) + sparse_nbytes(B) + 2 * vec + 2 * vec + 3 * vec
    floor = max(bw["triad_gbs"], bw["copy_gbs"]) * 1e9
    row["ratio_matrix_free"] = row["t_matrix_free"] / (row["bytes_matrix_free"] / floor)
    row["ratio_sparse"] = row["t_sparse"] / (row["bytes_sparse"] / floor)
    D = B = None  # free them before the solves
    if not args.skip_moduli:
        t0 = time.perf_counter()
        m = moduli(p, st)
        row["t_moduli"] = time.perf_counter() - t0
        row.update(moduli_solve=m["solve_time"], moduli_method=m["method"],
                   moduli_iterations=m["iterations"], moduli_residual=m["residual"],
                   v_l=m["v_l"], v_t=m["v_t"])
    if not args.skip_kpm:
        t0 = time.perf_counter()
        d = dos(p, st, method="kpm", moments=args.moments, vectors=args.vectors)
        row["t_kpm"] = time.perf_counter() - t0
        row["kpm_integral"] = float(np.trapezoid(d.density, d.omega))
    return row


def table(rows: list[dict], bw: dict) -> str:
    head = ("| N | packing | contacts | nnz(D) | operator (s) | assembly D+B (s) | peak (GiB) | "
            "D q + B v matrix-free (ms) | ratio | sparse (ms) | ratio | moduli (s) | "
            "solve | KPM (s) | load |")
    lines = [head, "|" + "---|" * 15]
    for r in rows:
        mod = (f"{r['t_moduli']:.2f} | {r['moduli_method']} {r['moduli_solve']:.2f} s"
               if "t_moduli" in r else "- | -")
        kpm = f"{r['t_kpm']:.2f}" if "t_kpm" in r else "-"
        lines.append(
            f"| {r['n']} | {r['source']} | {r['n_contacts']} | {r['nnz']} | "
            f"{r['t_operator']:.3f} | {r['t_assembly']:.3f} | {r['peak_assembly_gib']:.3f} | "
            f"{1e3 * r['t_matrix_free']:.2f} | {r['ratio_matrix_free']:.2f} | "
            f"{1e3 * r['t_sparse']:.2f} | {r['ratio_sparse']:.2f} | {mod} | {kpm} | "
            f"{r.get('load_average', float('nan')):.1f} |")
    lines.append("")
    lines.append(f"bandwidth floor: copy {bw['copy_gbs']:.2f} GB/s (numpy, 1 thread), triad "
                 f"{bw['triad_gbs']:.2f} GB/s (numba, {numba.get_num_threads()} threads); "
                 "ratio = time / (bytes / the faster of the two); peak = tracemalloc peak "
                 "of the assembly from the operator; load = 1-min load average after the row")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[2**14, 2**16, 2**18])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", type=Path, default=ROOT / "benchmarks" / ".cache")
    ap.add_argument("--tile", action="store_true", help="build uncached N by tiling")
    ap.add_argument("--repeat", type=int, default=10, help="repeats of each timed product")
    ap.add_argument("--stream-gib", type=float, default=1.0, help="size of each STREAM array")
    ap.add_argument("--moments", type=int, default=1000)
    ap.add_argument("--vectors", type=int, default=8)
    ap.add_argument("--skip-moduli", action="store_true")
    ap.add_argument("--skip-kpm", action="store_true")
    ap.add_argument("--json", type=Path, help="also write the rows as JSON")
    args = ap.parse_args(argv)
    args.cache.mkdir(parents=True, exist_ok=True)
    bw = bandwidth(args.stream_gib)
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, numba "
          f"{numba.__version__} ({numba.get_num_threads()} threads), numpy {np.__version__}, "
          f"load average {os.getloadavg()[0]:.2f} at start", flush=True)
    rows = []
    for n in args.n:
        rows.append(run_one(n, args, bw))
        rows[-1]["load_average"] = os.getloadavg()[0]
        print(json.dumps(rows[-1]), flush=True)
    print(table(rows, bw))
    if args.json:
        args.json.write_text(json.dumps({"bandwidth": bw, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
