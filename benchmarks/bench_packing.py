"""Benchmark of packing generation: FIRE 2.0 from random positions to max |F|/m < 1e-9.

Each (N, seed) runs in a fresh child process (so its peak memory is its own and the numba
thread count is set before numba loads), which reports

- ``jit_s``: a warm-up before the timed run that loads every numba kernel, the parallel
  ones included (from the on-disk cache, or compiled when the cache is cold:
  ``--cold-cache`` points NUMBA_CACHE_DIR at an empty folder to measure the compile);
- ``time_s``: make_packing(N, seed) after that (FIRE + neighbour lists + Morton orders);
- ``fire_s``: the FIRE part of it alone (packing metadata ``wall_time``);
- iterations, neighbour-list builds, ns per iteration per particle (time_s / (it N));
- ``rss_mib``: the child's peak resident memory (ru_maxrss: interpreter, numba, LLVM
  included), ``base_mib``: the same before make_packing(N), ``traced_mib``: the peak of
  numpy/Python allocations inside make_packing(N) (tracemalloc).

Examples::

    python benchmarks/bench_packing.py                        # N = 2^12 .. 2^18, seed 0
    python benchmarks/bench_packing.py --n 4096 16384 --seeds 0 1 2 3
    python benchmarks/bench_packing.py --n 2097152 --json big.jsonl   # ~10 min on 2 cores
    python benchmarks/bench_packing.py --n 4096 --fire dt_max=1.0     # other FireParams
    python benchmarks/bench_packing.py --n 2097152 --partial 2000     # cost/iteration, memory
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time


def _warm(params) -> float:
    """Load (or compile) every numba kernel packing uses, the parallel ones included (they
    only run from fire.PARALLEL_MIN_N disks on), and return the seconds it took."""
    import numpy as np

    from granular_sound.jamming import fire
    from granular_sound.jamming.neighbors import build_neighbor_list
    from granular_sound.jamming.packing import bidisperse_diameters, box_for, make_packing

    t = time.perf_counter()
    make_packing(64, seed=0, fire_params=params,
                 minimizer="domain-fire" if params.domain_disks else "fire")
    d = bidisperse_diameters(256, 1.4, 0.5)
    box = box_for(d, 0.9)
    pos = np.random.default_rng(0).random((256, 2)) * box.lengths
    build_neighbor_list(pos, d, box, params.skin, np.uint32, return_wrap=True, parallel=True)
    eng = fire._Engine(pos, d, box, params)
    eng.auto = True
    eng.advance(40, 1e-9)
    return time.perf_counter() - t


def _fire_params(fire: list[str]):
    """FireParams from --fire KEY=VALUE items (each value cast to the field's type)."""
    from granular_sound.jamming.fire import FireParams

    kw = {}
    for item in fire:
        k, v = item.split("=")
        kw[k] = type(getattr(FireParams(), k))(v)
    return FireParams(**kw)


def _child(n: int, seed: int, fire: list[str], tracemem: bool, progress: int = 0,
           phi: float = 0.9, minimizer: str = "auto") -> dict:
    import resource
    import tracemalloc

    import numba

    from granular_sound.jamming.packing import analyse, make_packing

    params = _fire_params(fire)
    jit_s = _warm(params)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if tracemem:
        tracemalloc.start()
    t = time.perf_counter()
    def report(state):  # --progress: one line per `progress` iterations on stderr
        print(f"# it {state.iteration} max|F| {state.max_force:.3e} builds "
              f"{state.neighbor_builds} {time.perf_counter() - t:.1f} s", file=sys.stderr,
              flush=True)

    if params.domain_disks and minimizer == "auto":
        minimizer = "domain-fire"
    p = make_packing(n, seed=seed, phi=phi, fire_params=params, max_iterations=10_000_000,
                     observer=report if progress else None,
                     observe_every=progress or 1000, minimizer=minimizer)
    time_s = time.perf_counter() - t
    traced = tracemalloc.get_traced_memory()[1] / 2**20 if tracemem else None
    if tracemem:
        tracemalloc.stop()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    m = p.metadata
    st = analyse(p) if n <= 300_000 else None
    return dict(
        n=n, seed=seed, phi=phi, threads=numba.get_num_threads(),
        fire=" ".join(fire) or "defaults", minimizer=m.get("minimizer_name", minimizer),
        jit_s=round(jit_s, 3), time_s=round(time_s, 3), fire_s=round(m["wall_time"], 3),
        iterations=m["iterations"], neighbor_builds=m["neighbor_builds"],
        ns_per_it_particle=round(time_s / (m["iterations"] * n) * 1e9, 2),
        max_force=m["fire_max_force"], rss_mib=round(rss, 1), base_mib=round(base, 1),
        traced_mib=None if traced is None else round(traced, 1),
        z=None if st is None else round(st.z, 4),
        pressure=None if st is None else round(st.pressure, 6),
        rattlers=None if st is None else st.n_rattlers,
        identity=p.identity[:16],
    )


def _child_partial(n: int, seed: int, fire: list[str], iterations: int,
                   phi: float = 0.9) -> dict:
    """The first ``iterations`` FIRE iterations of make_packing(n, seed): per-iteration cost
    and peak memory at sizes too large to run to convergence here."""
    import resource

    import numba
    import numpy as np

    from granular_sound.geometry.ordering import morton_order
    from granular_sound.jamming.fire import fire_minimize
    from granular_sound.jamming.packing import bidisperse_diameters, box_for

    params = _fire_params(fire)
    jit_s = _warm(params)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t = time.perf_counter()
    diam = bidisperse_diameters(n, 1.4, 0.5)  # exactly make_packing's initial state
    box = box_for(diam, phi)
    pos = np.random.default_rng(seed).random((n, 2)) * box.lengths
    order = morton_order(pos, box)
    setup_s = time.perf_counter() - t
    marks = []

    def observer(state):
        marks.append((state.iteration, time.perf_counter(), state.neighbor_builds,
                      state.max_force))

    r = fire_minimize(pos[order], diam[order], box, 1e-9, iterations, params,
                      observer=observer, observe_every=max(1, iterations // 10))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    # cost per iteration from the second half (past the first, denser neighbour lists)
    (i0, t0, b0, _), (i1, t1, b1, f1) = marks[len(marks) // 2], marks[-1]
    return dict(
        n=n, seed=seed, threads=numba.get_num_threads(), fire=" ".join(fire) or "defaults",
        partial_iterations=r.iterations, jit_s=round(jit_s, 3), setup_s=round(setup_s, 3),
        time_s=round(r.wall_time, 3), neighbor_builds=r.neighbor_builds,
        ns_per_it_particle=round((t1 - t0) / ((i1 - i0) * n) * 1e9, 2),
        ns_per_it_particle_all=round(r.wall_time / (r.iterations * n) * 1e9, 2),
        builds_second_half=b1 - b0, max_force=f1, rss_mib=round(rss, 1),
        base_mib=round(base, 1),
    )


def _machine() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[4096, 16384, 65536, 262144])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--phi", type=float, default=0.9, help="area fraction (0 < phi < 1)")
    ap.add_argument("--threads", type=int, default=2, help="NUMBA_NUM_THREADS of each run")
    ap.add_argument("--fire", nargs="*", default=[], metavar="KEY=VALUE",
                    help="FireParams overrides, e.g. dt_max=1.0")
    ap.add_argument("--minimizer", default="auto", choices=["auto", "fire", "domain-fire"],
                    help="make_packing's minimizer (auto: FIRE with domains from 2^17 disks "
                         "on; --fire domain_disks=D implies domain-fire)")
    ap.add_argument("--json", help="append one JSON line per run to this file")
    ap.add_argument("--cold-cache", action="store_true",
                    help="empty numba cache: jit_s is then the compile time")
    ap.add_argument("--no-tracemalloc", action="store_true")
    ap.add_argument("--partial", type=int, metavar="ITERATIONS",
                    help="run only this many FIRE iterations (per-iteration cost and "
                         "memory at sizes too large to converge here, e.g. 2^21)")
    ap.add_argument("--progress", type=int, default=0, metavar="ITERATIONS",
                    help="print the FIRE state to stderr every this many iterations")
    ap.add_argument("--child", nargs=2, type=int, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if not 0.0 < a.phi < 1.0:
        ap.error(f"--phi {a.phi}: accepted is 0 < phi < 1")
    try:
        _fire_params(a.fire)
    except (ValueError, AttributeError, TypeError) as exc:
        from granular_sound.jamming.fire import FireParams

        ap.error(f"--fire {' '.join(a.fire)}: {exc}; accepted are KEY=VALUE with KEY one "
                 f"of {', '.join(FireParams.__dataclass_fields__)}")
    if a.child and a.partial:
        rec = _child_partial(a.child[0], a.child[1], a.fire, a.partial, a.phi)
        print("RESULT " + json.dumps(rec), flush=True)
        return 0
    if a.child:
        rec = _child(a.child[0], a.child[1], a.fire, not a.no_tracemalloc, a.progress,
                     a.phi, a.minimizer)
        print("RESULT " + json.dumps(rec), flush=True)
        return 0

    machine = _machine()
    date = time.strftime("%Y-%m-%d %H:%M")
    print(f"# {machine}, {os.cpu_count()} cpus, {a.threads} numba threads, {date}")
    cols = ("n", "seed", "minimizer", "time_s", "fire_s", "jit_s", "iterations",
            "neighbor_builds",
            "ns_per_it_particle", "rss_mib", "traced_mib", "z", "rattlers")
    if a.partial:
        cols = ("n", "seed", "partial_iterations", "time_s", "setup_s", "jit_s",
                "neighbor_builds", "ns_per_it_particle", "ns_per_it_particle_all", "rss_mib",
                "max_force")
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for n in a.n:
        for seed in a.seeds:
            env = dict(os.environ, NUMBA_NUM_THREADS=str(a.threads))
            cache = None
            if a.cold_cache:
                cache = tempfile.TemporaryDirectory()
                env["NUMBA_CACHE_DIR"] = cache.name
            cmd = [sys.executable, os.path.abspath(__file__), "--child", str(n), str(seed),
                   "--phi", str(a.phi), "--minimizer", a.minimizer]
            if a.fire:
                cmd += ["--fire", *a.fire]
            if a.no_tracemalloc:
                cmd.append("--no-tracemalloc")
            if a.partial:
                cmd += ["--partial", str(a.partial)]
            if a.progress:
                cmd += ["--progress", str(a.progress)]
            proc = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, text=True,
                                  stderr=None if a.progress else subprocess.PIPE)
            if cache is not None:
                cache.cleanup()
            lines = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
            if proc.returncode != 0 or not lines:
                print(f"N={n} seed={seed} failed:\n{(proc.stderr or '')[-2000:]}",
                      file=sys.stderr)
                continue
            rec = json.loads(lines[-1][7:])
            rec.update(machine=machine, cpus=os.cpu_count(), date=date,
                       cold_cache=bool(a.cold_cache))
            print("| " + " | ".join(str(rec[c]) for c in cols) + " |", flush=True)
            if a.json:
                with open(a.json, "a") as f:
                    f.write(json.dumps(rec) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
