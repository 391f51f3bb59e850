"""Peer benchmark: LAMMPS' FIRE 2.0 on the same initial configurations as make_packing.

LAMMPS is not a dependency of the project. Install it apart, e.g.::

    python -m venv lmpvenv && lmpvenv/bin/pip install "lammps[mpi]"
    python benchmarks/lammps_fire.py --prefix lmpvenv --n 4096 16384 65536

(``--prefix`` is the environment holding ``bin/lmp``, ``bin/mpirun`` and ``lib/libmpi.so``;
its lib folder is put on LD_LIBRARY_PATH so the wheel finds its MPI library.)

The system is the project's: N bidisperse disks (d_S = 1/1.2, d_L = 1.4/1.2, 50:50), unit
masses, square periodic box at phi = 0.9 (with the pi), positions drawn exactly as
``granular_sound.packing.make_packing`` draws them (np.random.default_rng(seed), times the
box lengths, Morton order). The contact law E = xi^2/2 is LAMMPS' ``pair_style harmonic/cut``
(EXTRA-PAIR), E = k (rc - r)^2 for r < rc, with k = 1/2 and rc = (d_i + d_j)/2 per type
pair. ``dimension 2``, ``min_style fire`` (FIRE 2.0, semi-implicit Euler, LAMMPS defaults:
delaystep 20, dtgrow 1.1, dtshrink 0.5, alpha0 0.25, alphashrink 0.99, tmin 0.02,
halfstepback yes), ``timestep`` = our dt_start, ``tmax`` = dt_max/dt_start, ``min_modify
norm max`` (the largest |F_i|, our criterion), ``minimize 0 1e-9 maxiter maxeval``.

Modes: ``mpi2`` = mpirun -np 2, ``omp2`` = 1 process x 2 OpenMP threads (-sf omp),
``serial`` = 1 process. ``--ours`` also runs granular_sound's fire_minimize on the same
arrays in a child process with NUMBA_NUM_THREADS = --threads (``--minimizer``: FIRE with
one control, with domains, or make_packing's default rule, ``auto``).
The final max |F_i| of LAMMPS is recomputed from its final dump with the project's
O(N) force routine (granular_sound.energy.harmonic_forces) as a cross-check.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def initial_configuration(n: int, seed: int, phi: float = 0.9):
    """Positions [n, 2], diameters [n], box: exactly what make_packing hands to FIRE."""
    from granular_sound.geometry.ordering import morton_order
    from granular_sound.jamming.packing import bidisperse_diameters, box_for

    diam = bidisperse_diameters(n, 1.4, 0.5)
    box = box_for(diam, phi, 1.0)
    rng = np.random.default_rng(seed)
    pos = rng.random((n, 2)) * box.lengths
    order = morton_order(pos, box)
    return pos[order], diam[order], box


def write_lammps(workdir: Path, pos, diam, box, dt: float, dt_max: float, tol: float,
                 extra_min: str = "") -> Path:
    d_small, d_large = float(diam.min()), float(diam.max())
    types = np.where(diam > 0.5 * (d_small + d_large), 2, 1)
    data = workdir / "init.data"
    with open(data, "w") as f:
        f.write("granular_sound initial configuration\n\n")
        f.write(f"{len(pos)} atoms\n2 atom types\n\n")
        f.write(f"0.0 {float(box.lx)!r} xlo xhi\n0.0 {float(box.ly)!r} ylo yhi\n")
        f.write("-0.5 0.5 zlo zhi\n\n")
        f.write("Atoms # atomic\n\n")
        for k in range(len(pos)):
            f.write(f"{k + 1} {types[k]} {float(pos[k, 0])!r} {float(pos[k, 1])!r} 0.0\n")
    mixed = 0.5 * (d_small + d_large)
    inp = workdir / "in.fire"
    inp.write_text(f"""# FIRE 2.0 relaxation of harmonic bidisperse disks (granular_sound benchmark)
units lj
dimension 2
boundary p p p
atom_style atomic
read_data {data.name}
mass * 1.0
pair_style harmonic/cut
pair_coeff 1 1 0.5 {d_small!r}
pair_coeff 1 2 0.5 {mixed!r}
pair_coeff 2 2 0.5 {d_large!r}
neighbor 0.3 bin
neigh_modify delay 0 every 1 check yes
timestep {dt!r}
min_style fire
min_modify norm max tmax {dt_max / dt!r} {extra_min}
thermo 5000
thermo_style custom step pe fnorm fmax
minimize 0.0 {tol!r} 100000000 1000000000
write_dump all custom final.dump id type x y fx fy modify sort id format float %.17g
""")
    return inp


def parse_log(text: str) -> dict:
    out = {}
    m = re.search(r"Loop time of ([0-9.eE+-]+) on (\d+) procs", text)
    if m:
        out["loop_s"] = float(m.group(1))
    m = re.search(r"Iterations, force evaluations = (\d+) (\d+)", text)
    if m:
        out["iterations"], out["force_evals"] = int(m.group(1)), int(m.group(2))
    m = re.search(r"Stopping criterion = (.*)", text)
    if m:
        out["stop"] = m.group(1).strip()
    m = re.search(r"Neighbor list builds = (\d+)", text)
    if m:
        out["neighbor_builds"] = int(m.group(1))
    m = re.search(r"Total wall time: (\S+)", text)
    if m:
        out["total_wall"] = m.group(1)
    return out


def max_force_from_dump(path: Path, box) -> tuple[float, float]:
    """(max |F_i| as LAMMPS wrote it, max |F_i| recomputed by granular_sound)."""
    from granular_sound.jamming.forces import harmonic_forces

    lines = path.read_text().splitlines()
    k = next(i for i, x in enumerate(lines) if x.startswith("ITEM: ATOMS"))
    a = np.loadtxt(lines[k + 1:])
    f_lmp = np.sqrt(a[:, 4] ** 2 + a[:, 5] ** 2).max()
    d_small, d_large = 1 / 1.2, 1.4 / 1.2
    diam = np.where(a[:, 1] == 2, d_large, d_small)
    f, _ = harmonic_forces(a[:, 2:4], diam, box)
    return float(f_lmp), float(np.sqrt((f**2).sum(1)).max())


def lammps_command(prefix: Path, mode: str, inp_name: str, log_name: str):
    """(command, environment) running LAMMPS from the environment ``prefix`` on the input
    ``inp_name`` in one of the modes mpi2 (mpirun -np 2), omp2 (2 OpenMP threads), serial;
    shared with lammps_dynamics.py."""
    env = dict(os.environ)
    env["LD_LIBRARY_PATH"] = f"{prefix / 'lib'}:{env.get('LD_LIBRARY_PATH', '')}"
    base = [str(prefix / "bin" / "lmp"), "-in", inp_name, "-log", log_name, "-screen", "none"]
    if mode == "mpi2":
        cmd = [str(prefix / "bin" / "mpirun"), "-np", "2", *base]
        env["OMP_NUM_THREADS"] = "1"
    elif mode == "omp2":
        cmd = [*base, "-sf", "omp", "-pk", "omp", "2"]
        env["OMP_NUM_THREADS"] = "2"
    elif mode == "serial":
        cmd = base
        env["OMP_NUM_THREADS"] = "1"
    else:
        raise ValueError(f"LAMMPS mode {mode!r}: accepted are mpi2, omp2, serial")
    return cmd, env


def run_lammps(prefix: Path, mode: str, workdir: Path, inp: Path, timeout: float) -> dict:
    log = workdir / f"log.{mode}"
    cmd, env = lammps_command(prefix, mode, inp.name, log.name)
    t = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=workdir, env=env, capture_output=True, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired:
        return dict(wall_s=timeout, stop=f"killed after {timeout:g} s", cmd=" ".join(cmd),
                    timed_out=True)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        tail = (log.read_text()[-2000:] if log.exists() else "") + proc.stderr[-2000:]
        raise RuntimeError(f"LAMMPS failed ({mode}):\n{tail}")
    rec = parse_log(log.read_text())
    rec["wall_s"] = round(wall, 3)
    rec["cmd"] = " ".join(Path(c).name if i == 0 else c for i, c in enumerate(cmd))
    return rec


def run_ours(n: int, seed: int, threads: int, dt_max: float, tol: float,
             minimizer: str = "auto") -> dict:
    """Our FIRE on the same start in a child process: ``minimizer`` as make_packing's
    (auto: FIRE with domains of DOMAIN_DISKS from DOMAIN_FIRE_MIN_N disks on)."""
    from granular_sound.jamming.minimizers import DOMAIN_DISKS, resolve_minimizer

    domains = DOMAIN_DISKS if resolve_minimizer(minimizer, n) == "domain-fire" else 0
    code = f"""
import json, time
from granular_sound.jamming.fire import FireParams, fire_minimize
import sys; sys.path.insert(0, {str(Path(__file__).resolve().parent)!r})
from lammps_fire import initial_configuration
from bench_packing import _warm
_warm(FireParams(dt_max={dt_max!r}, domain_disks={domains}))  # load every kernel first
pos, diam, box = initial_configuration({n}, {seed})
t = time.perf_counter()
r = fire_minimize(pos, diam, box, {tol!r}, 10_000_000,
                  FireParams(dt_max={dt_max!r}, domain_disks={domains}))
print("RESULT " + json.dumps(dict(wall_s=time.perf_counter() - t, iterations=r.iterations,
      max_force=r.max_force, neighbor_builds=r.neighbor_builds, converged=r.converged)))
"""
    env = dict(os.environ, NUMBA_NUM_THREADS=str(threads))
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-2000:])
    lines = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    if not lines:
        raise RuntimeError(proc.stderr[-2000:])
    return json.loads(lines[-1][7:])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--prefix", type=Path, default=Path(sys.prefix),
                    help="environment with bin/lmp, bin/mpirun, lib/libmpi.so")
    ap.add_argument("--n", type=int, nargs="+", default=[4096, 16384, 65536])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--modes", nargs="+", default=["mpi2", "omp2"],
                    choices=["mpi2", "omp2", "serial"])
    ap.add_argument("--dt", type=float, default=0.1, help="timestep = our dt_start")
    ap.add_argument("--dt-max", type=float, nargs="+", default=[0.5],
                    help="dt_max values (LAMMPS tmax = dt_max / dt)")
    ap.add_argument("--tol", type=float, default=1e-9)
    ap.add_argument("--ours", action="store_true", help="also run granular_sound's FIRE")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--minimizer", default="auto", choices=["auto", "fire", "domain-fire"],
                    help="ours: FIRE with one control, with domains, or by make_packing's "
                         "rule (auto)")
    ap.add_argument("--json", help="append one JSON line per run")
    ap.add_argument("--keep", help="keep the LAMMPS files in this folder")
    ap.add_argument("--timeout", type=float, default=1800.0, help="per LAMMPS run (s)")
    ap.add_argument("--min-modify", default="", metavar="KEYWORDS",
                    help='extra LAMMPS min_modify keywords, e.g. "alpha0 0.1" (our default '
                         'alpha_start) for a like-for-like FIRE')
    a = ap.parse_args(argv)

    print("| N | dt_max | code | command | wall s | loop s | iterations | builds | "
          "max abs F (recomputed) | stop |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for n in a.n:
        pos, diam, box = initial_configuration(n, a.seed)
        for dt_max in a.dt_max:
            recs = []
            for mode in a.modes:
                with tempfile.TemporaryDirectory() as tmp:
                    wd = Path(a.keep) / f"n{n}_dtmax{dt_max}_{mode}" if a.keep else Path(tmp)
                    wd.mkdir(parents=True, exist_ok=True)
                    inp = write_lammps(wd, pos, diam, box, a.dt, dt_max, a.tol, a.min_modify)
                    rec = run_lammps(a.prefix, mode, wd, inp, a.timeout)
                    if not rec.get("timed_out"):
                        rec["max_force_lammps"], rec["max_force"] = max_force_from_dump(
                            wd / "final.dump", box)
                    else:
                        rec["max_force"] = float("nan")
                rec.update(code="lammps", mode=mode, n=n, seed=a.seed, dt_max=dt_max,
                           min_modify=a.min_modify)
                recs.append(rec)
            if a.ours:
                rec = run_ours(n, a.seed, a.threads, dt_max, a.tol, a.minimizer)
                rec.update(code="granular_sound", mode=f"numba {a.threads} threads", n=n,
                           seed=a.seed, dt_max=dt_max, loop_s=rec["wall_s"],
                           cmd=f"fire_minimize {a.minimizer} (NUMBA_NUM_THREADS={a.threads})",
                           stop="converged" if rec["converged"] else "not converged")
                recs.append(rec)
            for rec in recs:
                print(f"| {n} | {dt_max} | {rec['code']} | `{rec['cmd']}` | {rec['wall_s']:.2f} | "
                      f"{rec.get('loop_s', float('nan')):.2f} | {rec.get('iterations')} | "
                      f"{rec.get('neighbor_builds')} | {rec['max_force']:.3e} | "
                      f"{rec.get('stop')} |", flush=True)
                if a.json:
                    with open(a.json, "a") as f:
                        f.write(json.dumps(rec) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
