"""Peer benchmark: time per MD step of LAMMPS against granular_sound's linear dynamics.

LAMMPS is not a dependency of the project. Install it apart, e.g.::

    python -m venv lmpvenv && lmpvenv/bin/pip install "lammps[mpi]"
    python benchmarks/lammps_dynamics.py --prefix lmpvenv --sizes 14 16 18 --check

(``--prefix`` is the environment holding ``bin/lmp``, ``bin/mpirun`` and ``lib/libmpi.so``;
its lib folder is put on LD_LIBRARY_PATH so the wheel finds its MPI library.)

The system is bench_dynamics.py's: a jammed packing of 1024 bidisperse disks tiled to
N = 2^log2n (cached under benchmarks/.cache), started as one longitudinal standing wave,
v_i(0) = A e sin(k . r_i) with A = 1e-3, k = (2 pi / L_x, 0), e = (1, 0), q(0) = 0, at
timestep dt (default 0.05 t0), in units d0 = m = k_n = 1. Ours integrates the linearised
equations m q'' = -D q - B q' (granular_sound.dynamics.Integrator, one state vector, the
numba threads there are); LAMMPS integrates the full nonlinear contact dynamics, which at
A = 1e-3 is the same physics to O(A). The mapping:

* ``units lj``, ``dimension 2``, ``boundary p p p``, ``atom_style sphere`` (one atom per
  disk, diameter d_i, 2 atom types only for the record), ``fix enforce2d``.
* ``pair_style gran/hooke Kn 0 gamma_n 0 0 0`` (GRANULAR package). Its normal force on i is
  F = [Kn delta - m_eff gamma_n (v_ij . n_ij)] n_ij with delta = (d_i + d_j)/2 - r_ij and
  m_eff = m_i m_j / (m_i + m_j) (pair_gran_hooke.cpp: ccel = kn (radsum - r)/r - damp,
  damp = meff gamman vnnr / r^2). Kn is a force/distance (lj units: nktv2p = 1), not divided
  by any mass, so Kn = k_n = 1 gives our f = xi. Our normal damping is eta_n (v_ij . n_ij)
  with eta_n = eps, so with unit masses (m_eff = 1/2) gamma_n = 2 eps. Kt = 0, gamma_t = 0,
  xmu = 0, dampflag = 0: no tangential force and no torque, so rotation is never excited.
  gran/hooke has no history, so no shear-history fix is created.
* Masses: ``set atom * mass 1.0`` after read_data (from the data file's density LAMMPS
  would give m = rho 4/3 pi r^3, a sphere's volume, even with dimension 2); the script
  dumps them once (``--check``) and prints their range (1 exactly).
* ``fix nve/sphere`` (velocity Verlet; the damping force of step n+1 is evaluated at the
  half-step velocity v_n + dt/2 a_n, ours at the predicted v_n + dt a_n: both are one force
  evaluation per step), ``timestep`` dt, ``neighbor 0.3 bin``, ``neigh_modify delay 0 every
  1000 check yes`` (displacements are ~A t << skin/2: no rebuilds), ``comm_modify vel yes``
  (granular pair styles need ghost velocities), ``thermo 0`` (first and last step only).
* Initial velocities go through the data file's ``Velocities`` section (vx vy vz wx wy wz).

Rattlers: LAMMPS moves every disk; ours, as the package does by default, excludes the
rattlers (<~ 1 % of the disks) from the timed dynamics. The cross-check (``--check``, the
smallest size, every eps) includes them (build_operator(..., exclude_rattlers=False)) and
compares the velocity fields after ``--check-steps`` steps: LAMMPS' (nonlinear, half-step
damping) against ours (linear, predicted-velocity damping): relative L2 difference over all
disks, over the non-rattlers, and over the disks farther than 10 d0 from any contact of
overlap < 1e-9. Such contacts (a few per tiled 1024-disk base, each on a rattler) open at
once in LAMMPS (the force is one-sided) but are linear springs in ours; that piecewise-
linear difference does not shrink with A or dt and dominates the total. Far from them the
difference is the O(A) nonlinearity plus the O(dt) of the two damping schemes. That run
uses ``neigh_modify every 1 check yes`` so a needed rebuild would show up, and dumps the
masses and the velocities.

Timing: LAMMPS' own "Loop time of X on P procs for S steps" (setup and read_data excluded)
divided by S; ours: bench_dynamics.time_steps (fused steps, no record steps), best of
``--repeats`` calls (``--serial-ours``: also on 1 thread). Modes: ``mpi2`` = mpirun -np 2,
``serial`` = 1 process, ``omp2`` = 1 process x 2 OpenMP threads (-sf omp -pk omp 2:
gran/hooke/omp, nve/sphere/omp). On 2 cores a 2-thread timing is only meaningful when
nothing else runs (a busy core stalls every barrier): the load average is printed per size.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
AMPLITUDE = 1e-3
DEFAULT_STEPS = {14: 200, 16: 200, 18: 50, 20: 20, 21: 15}
WEAK_OVERLAP = 1e-9  # contacts below this overlap open at once in LAMMPS (d0)
FAR_RADIUS = 10.0  # "far" from such contacts (d0)


def get_packing(log2n: int, base_n: int, cache: Path):
    sys.path.insert(0, str(HERE))
    from bench_dynamics import get_packing as _get

    return _get(log2n, base_n, cache)


def wave(packing, mode=(1, "L", "x"), amplitude: float = AMPLITUDE):
    """(k [1, 2], e [1, 2], v0 [n, 2]) of one standing wave (k index, polarisation,
    direction), by default the longitudinal x wave at k = 2 pi / L_x of amplitude A."""
    from granular_sound.dynamics.waves import as_modes, initial_velocities, mode_block

    k, e = mode_block(packing.box, as_modes([mode]))
    v0 = initial_velocities(packing.positions, k, e, amplitude)[:, :, 0]
    return k, e, v0


def write_data(path: Path, packing, v0: np.ndarray) -> None:
    """LAMMPS data file (atom_style sphere): positions, diameters, velocities v0."""
    pos = packing.positions
    diam = packing.diameters
    n = len(pos)
    d_mid = 0.5 * (diam.min() + diam.max())
    types = np.where(diam > d_mid, 2, 1)
    ids = np.arange(1, n + 1)
    with open(path, "w") as f:
        f.write("granular_sound packing: standing wave initial condition\n\n")
        f.write(f"{n} atoms\n2 atom types\n\n")
        f.write(f"0.0 {float(packing.box.lx)!r} xlo xhi\n0.0 {float(packing.box.ly)!r} ylo yhi\n")
        f.write("-0.5 0.5 zlo zhi\n\n")
        f.write("Atoms # sphere\n\n")
        # id type diameter density x y z (density is overwritten by set mass)
        cols = np.column_stack([ids, types, diam, np.ones(n), pos[:, 0], pos[:, 1], np.zeros(n)])
        np.savetxt(f, cols, fmt=["%d", "%d", "%.17g", "%.17g", "%.17g", "%.17g", "%.17g"])
        f.write("\nVelocities\n\n")
        zero = np.zeros(n)
        cols = np.column_stack([ids, v0[:, 0], v0[:, 1], zero, zero, zero, zero])
        np.savetxt(f, cols, fmt=["%d"] + ["%.17g"] * 6)


def write_input(workdir: Path, data: Path, eps: float, dt: float, steps: int,
                check: bool, tag: str, extra: str = "") -> Path:
    """The LAMMPS input ``in.<tag>`` of the set-up of the module docstring; ``extra``:
    commands put just before ``run`` (e.g. computes and fixes that write records)."""
    gamma_n = 2.0 * eps  # m_eff gamma_n = eta_n = eps with m_eff = 1/2 (unit masses)
    every = 1 if check else 1000
    dumps = ""
    if check:
        dumps = (f"write_dump all custom mass_{tag}.dump id mass radius "
                 "modify sort id format float %.17g\n")
    finals = ""
    if check:
        finals = (f"write_dump all custom vel_{tag}.dump id x y vx vy "
                  "modify sort id format float %.17g\n")
    inp = workdir / f"in.{tag}"
    inp.write_text(f"""# granular_sound dynamics benchmark: harmonic normal contacts, unit masses
units lj
dimension 2
boundary p p p
atom_style sphere
comm_modify vel yes
read_data {data.name}
set atom * mass 1.0
pair_style gran/hooke 1.0 0.0 {gamma_n!r} 0.0 0.0 0
pair_coeff * *
neighbor 0.3 bin
neigh_modify delay 0 every {every} check yes
fix integ all nve/sphere
fix twod all enforce2d
timestep {dt!r}
thermo 0
{dumps}{extra}run {steps}
{finals}""")
    return inp


def parse_log(text: str) -> dict:
    out = {}
    m = re.search(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps", text)
    if m:
        out["loop_s"], out["procs"], out["steps"] = float(m.group(1)), int(m.group(2)), int(
            m.group(3))
        out["ms_per_step"] = 1e3 * out["loop_s"] / max(out["steps"], 1)
    m = re.search(r"Neighbor list builds = (\d+)", text)
    if m:
        out["neighbor_builds"] = int(m.group(1))
    m = re.search(r"Dangerous builds = (\d+)", text)
    if m:
        out["dangerous_builds"] = int(m.group(1))
    m = re.search(r"^Pair\s+\|\s*([0-9.eE+-]+)", text, re.M)
    if m:
        out["pair_s"] = float(m.group(1))
    return out


def run_lammps(prefix: Path, mode: str, workdir: Path, inp: Path, timeout: float) -> dict:
    sys.path.insert(0, str(HERE))
    from lammps_fire import lammps_command

    log = workdir / f"log.{inp.suffix[1:]}.{mode}"
    cmd, env = lammps_command(prefix, mode, inp.name, log.name)
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=workdir, env=env, capture_output=True, text=True,
                          timeout=timeout)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        tail = (log.read_text()[-2000:] if log.exists() else "") + proc.stderr[-2000:]
        raise RuntimeError(f"LAMMPS failed ({mode}):\n{tail}")
    rec = parse_log(log.read_text())
    rec["wall_s"] = round(wall, 3)
    rec["cmd"] = " ".join(Path(c).name if i == 0 else c for i, c in enumerate(cmd))
    return rec


def read_dump(path: Path) -> tuple[list[str], np.ndarray]:
    lines = path.read_text().splitlines()
    k = next(i for i, x in enumerate(lines) if x.startswith("ITEM: ATOMS"))
    return lines[k].split()[2:], np.loadtxt(lines[k + 1:], ndmin=2)


def time_ours(packing, eps: float, nb: int, repeats: int, min_time: float,
              parallel: bool = True) -> float:
    """Best of ``repeats`` seconds per step (all numba threads, or 1) for nb vectors."""
    sys.path.insert(0, str(HERE))
    from bench_dynamics import time_steps

    from granular_sound.operators.contact_operator import build_operator

    op = build_operator(packing)
    return min(time_steps(op, packing, nb, eps, min_time, parallel) for _ in range(repeats))


def ours_velocities(packing, eps: float, dt: float, steps: int) -> np.ndarray:
    """v [n, 2] of the linear dynamics after ``steps`` steps, rattlers included."""
    from granular_sound.dynamics.simulation import Integrator
    from granular_sound.operators.contact_operator import build_operator

    op = build_operator(packing, exclude_rattlers=False)
    assert op.n == packing.n
    k, _, v0 = wave(packing)
    r0 = packing.positions[op.active]
    integ = Integrator(op, r0, eps, dt, k)
    state, _ = integ.start(v0[op.active][:, :, None])
    _, _, snap = integ.advance(state, steps, 1 << 40, snap_step=steps)
    v = np.zeros((packing.n, 2))
    v[op.active] = snap[1][:, :, 0]
    return v


def cross_check(prefix: Path, packing, eps: float, dt: float, steps: int, workdir: Path,
                data: Path, timeout: float) -> dict:
    tag = f"check_eps{eps:g}"
    inp = write_input(workdir, data, eps, dt, steps, True, tag)
    rec = run_lammps(prefix, "serial", workdir, inp, timeout)
    names, m = read_dump(workdir / f"mass_{tag}.dump")
    mass = m[:, names.index("mass")]
    radius = m[:, names.index("radius")]
    names, a = read_dump(workdir / f"vel_{tag}.dump")
    v_lmp = a[:, [names.index("vx"), names.index("vy")]]
    v_ours = ours_velocities(packing, eps, dt, steps)
    _, _, v0 = wave(packing)
    diff = np.linalg.norm(v_lmp - v_ours, axis=1)
    rel = float(np.linalg.norm(diff) / np.linalg.norm(v_ours))
    changed = float(np.linalg.norm(v_ours - v0) / np.linalg.norm(v_ours))
    # where the two models differ at O(1): contacts with (almost) zero overlap, which open
    # in LAMMPS (one-sided force) and stay linear springs in ours; the disks farther than
    # FAR_RADIUS from them show the remaining difference
    from scipy.spatial import cKDTree

    from granular_sound.jamming.packing import analyse

    st = analyse(packing)
    c = st.contacts
    weak = c.overlap < WEAK_OVERLAP
    rattler = np.zeros(packing.n, dtype=bool)
    rattler[st.rattlers] = True
    src = np.unique(np.concatenate([c.i[weak], c.j[weak]]))
    near = np.zeros(packing.n, dtype=bool)
    if len(src):
        tree = cKDTree(packing.positions, boxsize=[packing.box.lx, packing.box.ly])
        for hits in tree.query_ball_point(packing.positions[src], FAR_RADIUS):
            near[hits] = True

    def part(mask):
        return float(np.linalg.norm(diff[mask]) / np.linalg.norm(v_ours[mask])) if mask.any() \
            else float("nan")

    return dict(
        n=packing.n, eps=eps, dt=dt, steps=steps,
        mass_min=float(mass.min()), mass_max=float(mass.max()),
        diameter_error=float(np.abs(2 * radius - packing.diameters).max()),
        rel_diff_velocity=rel, rel_change_from_v0=changed,
        rel_diff_non_rattlers=part(~rattler), n_rattlers=int(rattler.sum()),
        n_weak_contacts=int(weak.sum()), rel_diff_far=part(~near), n_far=int((~near).sum()),
        max_abs_diff=float(np.abs(v_lmp - v_ours).max()),
        neighbor_builds=rec.get("neighbor_builds"), dangerous_builds=rec.get("dangerous_builds"))


def fmt(x) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.3f}" if x < 10 else f"{x:.1f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--prefix", type=Path, required=True,
                    help="environment with bin/lmp, bin/mpirun, lib/libmpi.so")
    ap.add_argument("--sizes", type=int, nargs="+", default=[14, 16, 18], help="log2 N")
    ap.add_argument("--eps", type=float, nargs="+", default=[0.0, 0.2])
    ap.add_argument("--dt", type=float, default=0.05)
    ap.add_argument("--steps", type=int, nargs="+",
                    help="LAMMPS steps per size (one value, or one per size); default "
                         + ", ".join(f"2^{k}: {v}" for k, v in DEFAULT_STEPS.items()))
    ap.add_argument("--modes", nargs="+", default=["mpi2", "serial"],
                    choices=["mpi2", "serial", "omp2"])
    ap.add_argument("--blocks", type=int, nargs="+", default=[1, 4],
                    help="our block sizes nb (ms per vector = per step / nb)")
    ap.add_argument("--repeats", type=int, default=3, help="ours: best of this many calls")
    ap.add_argument("--min-time", type=float, default=1.0, help="ours: seconds per call")
    ap.add_argument("--serial-ours", action="store_true",
                    help="also time ours on 1 thread (nb = 1), to set beside LAMMPS serial")
    ap.add_argument("--check", action="store_true",
                    help="velocity cross-check and mass check at the smallest size")
    ap.add_argument("--check-steps", type=int, default=100)
    ap.add_argument("--base-n", type=int, default=1024)
    ap.add_argument("--cache", type=Path, default=HERE / ".cache")
    ap.add_argument("--json", help="append one JSON line per record")
    ap.add_argument("--keep", type=Path, help="keep the LAMMPS files in this folder")
    ap.add_argument("--timeout", type=float, default=1800.0, help="per LAMMPS run (s)")
    a = ap.parse_args(argv)
    if a.steps and len(a.steps) not in (1, len(a.sizes)):
        ap.error("--steps: one value or one per size")

    def emit(rec: dict) -> None:
        if a.json:
            with open(a.json, "a") as f:
                f.write(json.dumps(rec) + "\n")

    import numba

    print(f"# dt = {a.dt:g}, A = {AMPLITUDE:g}, numba threads {numba.get_num_threads()}, "
          f"load average {os.getloadavg()[0]:.2f}", flush=True)
    rows = []
    checks = []
    for idx, log2n in enumerate(sorted(a.sizes)):
        packing = get_packing(log2n, a.base_n, a.cache)
        steps = (a.steps[0] if len(a.steps) == 1 else a.steps[idx]) if a.steps else \
            DEFAULT_STEPS.get(log2n, 10)
        _, _, v0 = wave(packing)
        print(f"# 2^{log2n}: N = {packing.n}, {steps} LAMMPS steps, load average "
              f"{os.getloadavg()[0]:.2f}", flush=True)
        with tempfile.TemporaryDirectory() as tmp:
            wd = a.keep / f"n2e{log2n}" if a.keep else Path(tmp)
            wd.mkdir(parents=True, exist_ok=True)
            data = wd / "packing.data"
            write_data(data, packing, v0)
            if a.check and idx == 0:
                for eps in a.eps:
                    c = cross_check(a.prefix, packing, eps, a.dt, a.check_steps, wd, data,
                                    a.timeout)
                    checks.append(c)
                    emit(dict(c, kind="check"))
                    print(f"# check 2^{log2n} eps {eps:g}: masses in [{c['mass_min']:.17g}, "
                          f"{c['mass_max']:.17g}], |2r - d| <= {c['diameter_error']:.1e}, "
                          f"after {c['steps']} steps |v_lmp - v_ours|/|v_ours| = "
                          f"{c['rel_diff_velocity']:.3e} (|v_ours - v0|/|v_ours| = "
                          f"{c['rel_change_from_v0']:.3e}); non-rattlers "
                          f"{c['rel_diff_non_rattlers']:.3e} ({c['n_rattlers']} rattlers); "
                          f"disks > {FAR_RADIUS:g} d0 from the {c['n_weak_contacts']} contacts "
                          f"with overlap < {WEAK_OVERLAP:g}: {c['rel_diff_far']:.3e} "
                          f"({c['n_far']} disks); neighbour builds "
                          f"{c['neighbor_builds']} (dangerous {c['dangerous_builds']}) "
                          "with every 1", flush=True)
            for eps in a.eps:
                row = dict(n=packing.n, log2n=log2n, eps=eps, dt=a.dt, steps=steps)
                for mode in a.modes:
                    inp = write_input(wd, data, eps, a.dt, steps, False, f"eps{eps:g}")
                    rec = run_lammps(a.prefix, mode, wd, inp, a.timeout)
                    rec.update(kind="lammps", mode=mode, n=packing.n, eps=eps, dt=a.dt)
                    emit(rec)
                    row[mode] = rec["ms_per_step"]
                    row[f"builds_{mode}"] = rec.get("neighbor_builds")
                    print(f"# 2^{log2n} eps {eps:g} {mode}: {rec['ms_per_step']:.3f} ms/step "
                          f"({rec['steps']} steps, loop {rec['loop_s']:.3g} s, pair "
                          f"{rec.get('pair_s', float('nan')):.3g} s, wall {rec['wall_s']:.3g} s,"
                          f" neighbour builds {rec.get('neighbor_builds')})", flush=True)
                for nb in a.blocks:
                    t = time_ours(packing, eps, nb, a.repeats, a.min_time)
                    emit(dict(kind="ours", n=packing.n, eps=eps, dt=a.dt, nb=nb,
                              s_per_step=t, ms_per_vector_step=1e3 * t / nb))
                    row[f"ours_nb{nb}"] = 1e3 * t / nb
                    print(f"# 2^{log2n} eps {eps:g} ours nb = {nb}: {1e3 * t:.3f} ms/step, "
                          f"{1e3 * t / nb:.3f} ms per vector", flush=True)
                if a.serial_ours:
                    t = time_ours(packing, eps, 1, a.repeats, a.min_time, parallel=False)
                    emit(dict(kind="ours", n=packing.n, eps=eps, dt=a.dt, nb=1, threads=1,
                              s_per_step=t, ms_per_vector_step=1e3 * t))
                    row["ours_serial"] = 1e3 * t
                    print(f"# 2^{log2n} eps {eps:g} ours nb = 1, 1 thread: {1e3 * t:.3f} "
                          "ms/step", flush=True)
                rows.append(row)

    modes = a.modes
    others = [nb for nb in a.blocks if nb != 1]
    head = ["N", "eps"] + [f"LAMMPS {m} ms/step" for m in modes]
    head += ["ours nb=1 ms/step"] + [f"ours nb={nb} ms/vector" for nb in others]
    if a.serial_ours:
        head += ["ours 1 thread ms/step"]
    head += ["LAMMPS best / ours nb=1"]
    if a.serial_ours and "serial" in modes:
        head += ["LAMMPS serial / ours 1 thread"]
    print()
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        best = min(r[m] for m in modes)
        ours = r.get("ours_nb1", float("nan"))
        cells = [f"2^{r['log2n']}", f"{r['eps']:g}"] + [fmt(r[m]) for m in modes]
        cells += [fmt(ours)] + [fmt(r[f"ours_nb{nb}"]) for nb in others]
        if a.serial_ours:
            cells += [fmt(r["ours_serial"])]
        cells += [f"{best / ours:.1f}" if math.isfinite(ours) else "-"]
        if a.serial_ours and "serial" in modes:
            cells += [f"{r['serial'] / r['ours_serial']:.1f}"]
        print("| " + " | ".join(cells) + " |")
    builds = sorted({r[f"builds_{m}"] for r in rows for m in modes} - {None})
    print(f"\n# dt = {a.dt:g}; LAMMPS neighbour list builds per run: {builds} "
          "(the setup build is not counted)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
