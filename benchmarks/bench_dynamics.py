"""Time per step of the fused integrator (kernels.vv_steps) against a memory-bandwidth floor.

    python benchmarks/bench_dynamics.py                  # N = 2^14, 2^16, 2^18
    python benchmarks/bench_dynamics.py --sizes 14 16    # choose log2 N
    python benchmarks/bench_dynamics.py --full           # adds N = 2^21 (the paper's size)
    python benchmarks/bench_dynamics.py --sizes 18 --crystal   # 6 contacts in every row
    python benchmarks/bench_dynamics.py --sizes 18 --blocks 4 --record-every 1 3

Packings: one jammed packing of ``--base-n`` disks (FIRE, phi = 0.9) tiled periodically
t_x by t_y times and put in Morton order. A tiled packing is in exact mechanical
equilibrium with the same local contact network as the base, which is all that matters for
the memory traffic; FIRE itself scales too badly to make 2^18 disks here. Packings are
cached under ``--cache`` (default benchmarks/.cache).

For each N and block size nb, on one thread and on all numba threads, the table gives the
wall time per step, the bytes that one
step must move (contact data read once + state arrays read and written once; write-allocate
and the gathers of neighbour rows are not counted, record steps excluded), the effective
bandwidth, and its ratio to a STREAM triad measured in the same run, both on arrays far
larger than the caches ("DRAM") and on arrays of the same total size as the step's traffic
("same size", which may live in cache). Undamped steps (eps = 0) do not touch the predicted
velocity; damped steps (eps > 0) read and write it as well.

It ends with the projected wall time of the paper-size study (see ``--help`` of
``--t-max``): N = 2^21, t_max = 2e4 t0 (about 5 periods of the T mode and 11 of the L mode
at the smallest k = 2 pi / L = 4.6e-3 / d0), at the default dt of that packing.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numba
import numpy as np
import probes

from granular_sound.dynamics import kernels
from granular_sound.dynamics.backends import NumbaBackend
from granular_sound.dynamics.simulation import Integrator, estimate_bounds
from granular_sound.dynamics.waves import as_modes, initial_velocities, mode_block
from granular_sound.geometry.ordering import morton_order
from granular_sound.io.formats import load_configuration, save_packing
from granular_sound.jamming.crystal import triangular_crystal
from granular_sound.jamming.packing import Packing, analyse, make_packing
from granular_sound.operators import products
from granular_sound.operators.contact_operator import build_operator

TILES = {14: (4, 4), 16: (8, 8), 18: (16, 16), 20: (32, 32), 21: (32, 64)}


def tiled(base: Packing, tx: int, ty: int) -> Packing:
    """The base packing repeated tx x ty times (exact equilibrium), in Morton order."""
    p = base.tiled(tx, ty)
    p.metadata["seed"] = int(base.metadata.get("seed", -1))
    return p


def crystal_packing(log2n: int) -> Packing:
    """The compressed triangular crystal (docs/PHYSICS.md) with 2^log2n disks, in Morton order."""
    nx = 1 << ((log2n + 1) // 2)
    ny = 1 << (log2n // 2)
    p = triangular_crystal(nx, ny)
    order = morton_order(p.positions, p.box)
    return Packing(p.positions[order], p.diameters[order], p.box, p.metadata)


def get_packing(log2n: int, base_n: int, cache: Path) -> Packing:
    cache.mkdir(parents=True, exist_ok=True)
    path = cache / f"tiled_{base_n}_2e{log2n}.h5"
    if path.exists():
        return load_configuration(path)
    base_path = cache / f"base_{base_n}.h5"
    if base_path.exists():
        base = load_configuration(base_path)
    else:
        print(f"# making the base packing N = {base_n} (FIRE) ...", file=sys.stderr)
        base = make_packing(base_n, seed=1)
        save_packing(base_path, base)
    ntile = (1 << log2n) // base_n
    if ntile * base_n != 1 << log2n:
        raise SystemExit(f"2^{log2n} is not a multiple of the base size {base_n}")
    tx = 1 << (int(math.log2(ntile)) // 2)
    ty = ntile // tx
    packing = tiled(base, tx, ty)
    save_packing(path, packing)
    return packing


def triad_bandwidth(n_elem: int, repeats: int = 5) -> tuple[float, float]:
    """(triad, copy) bandwidth in GB/s on float64 arrays of n_elem (best of repeats)."""
    a = np.zeros(n_elem)
    b = np.ones(n_elem)
    c = np.full(n_elem, 2.0)
    probes.stream_triad(a, b, c, 3.0)
    probes.stream_copy(a, b)
    best_t = best_c = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        probes.stream_triad(a, b, c, 3.0)
        best_t = min(best_t, time.perf_counter() - t0)
        t0 = time.perf_counter()
        probes.stream_copy(a, b)
        best_c = min(best_c, time.perf_counter() - t0)
    return 24 * n_elem / best_t / 1e9, 16 * n_elem / best_c / 1e9


def step_bytes(op, half, nb: int, damped: bool) -> int:
    """Bytes one fused step must move: contact data + state reads and writes. A step of
    one vector reads the half contact list ``half`` (``kernels.half_list``) instead of the
    full one."""
    state_arrays = 6 if damped else 4  # (q, w[, vp]) read; (q_next, w[, vp_next]) written
    contacts = sum(x.nbytes for x in half) if nb == 1 else op.nbytes
    return contacts + state_arrays * op.n * 2 * nb * 8


def time_steps(op, packing, nb: int, eps: float, min_time: float, parallel: bool,
               repeats: int = 3, every: int = 0) -> float:
    """Wall seconds per step of the fused kernel (no record steps; with ``every`` > 0 a
    record every ``every`` steps): the best of ``repeats`` timings of ~min_time/repeats
    seconds each."""
    # nb distinct modes (as_modes refuses repeats): k index 1, 2, ... per four polarisations
    # x directions; the time of a lean step does not depend on k
    modes = as_modes([(1 + i // 4, "LT"[i % 2], "xy"[(i // 2) % 2]) for i in range(nb)])
    k, e = mode_block(packing.box, modes)
    r0 = packing.positions[op.active]
    integ = Integrator(op, r0, eps, 0.05, k, False, NumbaBackend(parallel=parallel))
    state, _ = integ.start(initial_velocities(r0, k, e))
    every = every or 1 << 40  # sample_every beyond the run: no record step
    return probes.best_seconds_per_step(lambda n: integ.advance(state, n, every), min_time,
                                        repeats)


def time_force_layouts(op, nb: int, repeats: int = 20) -> tuple[float, float]:
    """Seconds per force_block call with (n, a) per contact vs stored K components."""
    n = op.n
    rng = np.random.default_rng(0)
    q = rng.standard_normal((n, 2, nb))
    v = rng.standard_normal((n, 2, nb))
    out = np.empty_like(q)
    ex, ey, a = op.nx, op.ny, op.a
    kxx = ex * ex - a * ey * ey
    kyy = ey * ey - a * ex * ex
    kxy = (1 + a) * ex * ey
    args_n = (op.offsets, op.neighbors, op.nx, op.ny, op.a, 0.1, q, v, out)
    args_k = (op.offsets, op.neighbors, kxx, kxy, kyy, op.nx, op.ny, 0.1, q, v, out)
    products.force_block(*args_n)
    probes.force_block_k(*args_k)
    tn = tk = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        products.force_block(*args_n)
        tn = min(tn, time.perf_counter() - t0)
        t0 = time.perf_counter()
        probes.force_block_k(*args_k)
        tk = min(tk, time.perf_counter() - t0)
    return tn, tk


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[14, 16, 18], help="log2 N")
    ap.add_argument("--full", action="store_true", help="add N = 2^21")
    ap.add_argument("--blocks", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--eps", type=float, nargs="+", default=[0.0, 0.2],
                    help="eps values (0: undamped path)")
    ap.add_argument("--base-n", type=int, default=1024)
    ap.add_argument("--cache", type=Path, default=Path(__file__).resolve().parent / ".cache")
    ap.add_argument("--min-time", type=float, default=1.0, help="seconds per measurement")
    ap.add_argument("--repeats", type=int, default=3,
                    help="timings per measurement, the best is kept (a shared VM scatters)")
    ap.add_argument("--stream-elements", type=int, default=1 << 26,
                    help="triad array length for the DRAM floor (>> caches)")
    ap.add_argument("--t-max", type=float, default=2e4, help="paper-size study t_max (t0)")
    ap.add_argument("--paper-modes", type=int, default=8 * 2 * 2 * 11,
                    help="mode count of the study: k x pol x dir x eps (default 8x2x2x11)")
    ap.add_argument("--record-every", type=int, nargs="*", default=[],
                    help="also time one thread with a record step every S steps (the "
                         "study's blocks record every 3-18 steps; 1: every step a record)")
    ap.add_argument("--crystal", action="store_true",
                    help="time a compressed triangular crystal of 2^log2n disks (Morton "
                         "order; 6 contacts in every row) instead of the jammed packing")
    args = ap.parse_args(argv)
    if any(e < 1 for e in args.record_every):
        ap.error(f"--record-every {args.record_every}: accepted are integers >= 1")
    if args.repeats < 1 or args.min_time <= 0:
        ap.error(f"--repeats {args.repeats} / --min-time {args.min_time}: need an integer "
                 ">= 1 and a positive number of seconds")
    sizes = sorted(set(args.sizes + ([21] if args.full else [])))
    if any(s < 10 or s > 26 for s in sizes):
        ap.error(f"--sizes {sizes}: accepted are 10..26 (log2 N)")
    threads = numba.get_num_threads()
    print(f"# numba threads: {threads}; load average {os.getloadavg()[0]:.2f}")
    tri, cop = triad_bandwidth(args.stream_elements)
    print(f"# DRAM floor ({args.stream_elements * 8 / 2**20:.0f} MiB arrays): triad "
          f"{tri:.1f} GB/s, copy {cop:.1f} GB/s")
    print("| N | nb | eps | threads | us/step | ns/(particle*mode) | ns/(contact*mode) | "
          "MB/step | GB/s | /triad DRAM | /triad same size |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    per_step_21 = {}
    for log2n in sizes:
        packing = (crystal_packing(log2n) if args.crystal
                   else get_packing(log2n, args.base_n, args.cache))
        state = analyse(packing)
        op = build_operator(packing, state)
        rows = np.bincount(np.diff(op.offsets))
        half = kernels.half_list(op.offsets, op.neighbors, op.nx, op.ny, op.a)
        print(f"# 2^{log2n}{' crystal' if args.crystal else ''}: "
              f"{op.neighbors.size / op.n:.2f} contacts per row; rows with "
              + ", ".join(f"{z}: {c / op.n:.1%}" for z, c in enumerate(rows) if c)
              + f"; half list (one vector): {half[1].size / op.n:.2f} per row")
        for eps in args.eps:
            for nb in args.blocks:
                nbytes = step_bytes(op, half, nb, eps > 0)
                same, _ = triad_bandwidth(max(nbytes // 24, 1 << 12))
                best = math.inf
                for parallel in ([False, True] if threads > 1 else [False]):
                    t = time_steps(op, packing, nb, eps, args.min_time, parallel,
                                   args.repeats)
                    best = min(best, t)
                    bw = nbytes / t / 1e9
                    print(f"| 2^{log2n} | {nb} | {eps:g} | {threads if parallel else 1} | "
                          f"{t * 1e6:.1f} | {t / (op.n * nb) * 1e9:.2f} | "
                          f"{t / (op.neighbors.size * nb) * 1e9:.3f} | {nbytes / 1e6:.2f} | "
                          f"{bw:.1f} | {bw / tri:.2f} | {bw / same:.2f} |", flush=True)
                if log2n == max(sizes):
                    per_step_21[(eps, nb)] = (best, op.n)
                for every in args.record_every:
                    t = time_steps(op, packing, nb, eps, args.min_time, False, args.repeats,
                                   every)
                    print(f"# 2^{log2n}, nb = {nb}, eps {eps:g}, 1 thread, a record every "
                          f"{every} steps: {t * 1e6:.1f} us/step", flush=True)
        tn, tk = time_force_layouts(op, 1)
        tn8, tk8 = time_force_layouts(op, 8)
        print(f"# 2^{log2n} force_block layouts, us per call: (n, a) per contact "
              f"nb=1 {tn * 1e6:.1f}, nb=8 {tn8 * 1e6:.1f}; stored K nb=1 {tk * 1e6:.1f}, "
              f"nb=8 {tk8 * 1e6:.1f}")
    if args.crystal:
        return 0
    # projection to the paper-size study
    big = max(sizes)
    packing = get_packing(big, args.base_n, args.cache)
    op = build_operator(packing, analyse(packing))
    bounds = estimate_bounds(op, 0.0)
    dt = bounds.dt_default
    steps = math.ceil(args.t_max / dt)
    print(f"# projection: N = 2^21, t_max = {args.t_max:g} t0, dt = {dt:.4g} "
          f"(default at eps = 0 for this packing) -> {steps} steps per run; "
          f"{args.paper_modes} modes in total")
    for (eps, nb), (t, n) in sorted(per_step_21.items()):
        t21 = t * (2**21 / n) if big != 21 else t
        runs = math.ceil(args.paper_modes / nb)
        total = t21 * steps * runs
        scaled = f" (scaled from 2^{big})" if big != 21 else ""
        print(f"#   eps {eps:g}, nb = {nb}: {t21 * 1e3:.1f} ms/step at 2^21{scaled}, "
              f"{runs} runs -> {total / 3600:.1f} h wall (best of 1 and {threads} threads)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
