"""Whole processes: ``granular-sound simulate`` against LAMMPS ``pair gran/hooke`` on one file.

The comparison a user makes: one packing file, written once, run by both codes as they
come, each process timed by the wall clock from its start to its exit (start-up, imports,
reading the file, set-up, the steps, the records, the output). LAMMPS is not a dependency of
the project; install it apart and pass its environment as ``--prefix``::

    python -m venv lmpvenv && lmpvenv/bin/pip install "lammps[mpi]"
    python benchmarks/whole_process.py --prefix lmpvenv                 # 2^16
    python benchmarks/whole_process.py --prefix lmpvenv --sizes 16 21   # and 2^21

The packing is bench_dynamics.py's (a jammed 1024-disk packing tiled to N = 2^log2n,
cached under benchmarks/.cache), its rows either in Morton order or shuffled (a seeded
random permutation: the order of a file another code wrote). For each order one extended
XYZ file is written, which ours reads, and a LAMMPS data file made from the positions and
diameters read back from it, in the same row order, with the initial velocities in its
``Velocities`` section. Both runs:

* the longitudinal standing wave k = (2 pi / L_x, 0), v_i(0) = A sin(k . r_i) e_x with
  A = 1e-3, q(0) = 0, units d0 = m = k_n = 1;
* ``--steps`` steps of ``--dt`` (default 20000 x 0.05), damping ``--eps``;
* a record every ``--sample-every`` steps (default 20): ours the Fourier velocities
  u_L(k, t), u_T(k, t), the energies and the dissipated energy (Eq. (5), its run file);
  LAMMPS the same Fourier sums (``compute reduce`` over sum_i v_i cos / sin(k . x_i)) with
  the kinetic and the potential energy on a ``thermo`` line of its log.

Ours: ``granular-sound simulate FILE.xyz --eps EPS --k-index 1 --pol L --dir x --dt DT
--sample-every S --t-max STEPS*DT --no-progress`` (the console script of this interpreter's
environment; every other option at its default: rattlers excluded, a checkpoint every
300 s, all numba threads). LAMMPS (the set-up
of lammps_dynamics.py, whose docstring derives it): ``atom_style sphere``, ``set atom *
mass 1.0``, ``pair_style gran/hooke 1 0 2eps 0 0 0`` (no tangential force), ``fix
nve/sphere``, ``fix enforce2d``, ``neighbor 0.3 bin``, ``neigh_modify delay 0 every 1000
check yes``, its default spatial sort of the atoms (``atom_modify sort``, every 1000
steps), ``mpirun -np 2``. LAMMPS integrates the full nonlinear contact dynamics, ours the
linear Eq. (1): the same physics to O(A).

Runs alternate between the codes (the first code alternates too) and repeat ``--repeats``
times; the table gives the medians. On a shared machine only the ratios are meaningful.

``--profile`` runs ours alone (no LAMMPS, no ``--prefix``), the same command with timers
around the stages of the process (the functions of ``PHASES``, wrapped in the child before
the command runs), and prints where the wall time of the whole process goes, medians
over the repeats::

    python benchmarks/whole_process.py --profile --orders random --repeats 3
"""

from __future__ import annotations

import argparse
import atexit
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
AMPLITUDE = 1e-3


def packing_files(packing, order: str, seed: int, workdir: Path,
                  lammps: bool = True) -> tuple[Path, Path | None, int]:
    """(extended XYZ, LAMMPS data file or None, N) of ``packing`` with its rows in ``order``."""
    import numpy as np

    sys.path.insert(0, str(HERE))
    from lammps_dynamics import wave, write_data

    from granular_sound.geometry.ordering import morton_order
    from granular_sound.io.formats import load_configuration, write_xyz

    if order == "morton":
        perm = morton_order(packing.positions, packing.box)
    elif order == "random":
        perm = np.random.default_rng(seed).permutation(packing.n)
    else:
        raise ValueError(f"order {order!r}: accepted are morton, random")
    xyz = workdir / f"packing_{order}.xyz"
    write_xyz(xyz, packing.reordered(perm))
    if not lammps:
        return xyz, None, packing.n
    again = load_configuration(xyz)  # LAMMPS gets exactly the numbers ours reads
    _, _, v0 = wave(again)
    data = workdir / f"packing_{order}.data"
    write_data(data, again, v0)
    return xyz, data, again.n


def write_input(workdir: Path, data: Path, eps: float, dt: float, steps: int,
                sample_every: int, tag: str) -> Path:
    """LAMMPS input: lammps_dynamics.py's set-up plus a record every ``sample_every`` steps."""
    gamma_n = 2.0 * eps  # m_eff gamma_n = eta_n = eps with m_eff = 1/2 (unit masses)
    inp = workdir / f"in.{tag}"
    inp.write_text(f"""# granular_sound whole-process benchmark: harmonic contacts, unit masses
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
neigh_modify delay 0 every 1000 check yes
fix integ all nve/sphere
fix twod all enforce2d
timestep {dt!r}
# the record: u(k, t) = sum_i v_i e^(-i k x_i) (L: vx, T: vy), kinetic and potential energy
variable kw equal 2.0*PI/lx
variable ulr atom vx*cos(v_kw*x)
variable uli atom -vx*sin(v_kw*x)
variable utr atom vy*cos(v_kw*x)
variable uti atom -vy*sin(v_kw*x)
compute u all reduce sum v_ulr v_uli v_utr v_uti
thermo_style custom step ke pe c_u[1] c_u[2] c_u[3] c_u[4]
thermo_modify norm no format float %.12g
thermo {int(sample_every)}
run {int(steps)}
""")
    return inp


def ours_command() -> list[str]:
    """The ``granular-sound`` script of this interpreter's environment, as a user runs it."""
    script = Path(sys.executable).with_name("granular-sound")
    if script.exists():
        return [str(script)]
    found = shutil.which("granular-sound")
    return [found] if found else [sys.executable, "-m", "granular_sound.cli"]


def simulate_args(xyz: Path, out: Path, eps: float, dt: float, steps: int,
                  sample_every: int) -> list[str]:
    return ["simulate", str(xyz), "--out", str(out), "--eps", repr(eps), "--k-index", "1",
            "--pol", "L", "--dir", "x", "--dt", repr(dt), "--sample-every", str(sample_every),
            "--t-max", f"{steps * dt:.12g}", "--no-progress", "--overwrite"]


def run_ours(xyz: Path, out: Path, eps: float, dt: float, steps: int, sample_every: int,
             timeout: float) -> dict:
    cmd = ours_command() + simulate_args(xyz, out, eps, dt, steps, sample_every)
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise RuntimeError(f"granular-sound simulate failed:\n{proc.stderr[-3000:]}")
    if f"{steps} steps" not in proc.stdout:
        raise RuntimeError(f"granular-sound simulate did not run {steps} steps:\n{proc.stdout}")
    return dict(wall_s=round(wall, 3))


def run_lammps(prefix: Path, workdir: Path, inp: Path, steps: int, sample_every: int,
               timeout: float) -> dict:
    sys.path.insert(0, str(HERE))
    from lammps_dynamics import parse_log
    from lammps_fire import lammps_command

    log = workdir / f"log.{inp.suffix[1:]}"
    cmd, env = lammps_command(prefix, "mpi2", inp.name, log.name)
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=workdir, env=env, capture_output=True, text=True,
                          timeout=timeout)
    wall = time.perf_counter() - t
    text = log.read_text() if log.exists() else ""
    if proc.returncode != 0:
        raise RuntimeError(f"LAMMPS failed:\n{text[-2000:]}{proc.stderr[-2000:]}")
    rec = parse_log(text)
    if rec.get("steps") != steps:
        raise RuntimeError(f"LAMMPS ran {rec.get('steps')} steps, not {steps}")
    lines = [ln for ln in text.splitlines() if ln.split() and ln.split()[0].isdigit()
             and len(ln.split()) == 7]
    if len(lines) != steps // sample_every + 1:
        raise RuntimeError(f"LAMMPS wrote {len(lines)} records, not {steps // sample_every + 1}")
    return dict(wall_s=round(wall, 3), loop_s=rec.get("loop_s"),
                neighbor_builds=rec.get("neighbor_builds"))


#: (module, class or "", function, phase) wrapped by timers in the child of ``--profile``.
#: ``simulate`` holds the phases from "operator" to "records"; a phase's calls add up.
PHASES = (
    ("granular_sound.io.formats", "", "load_configuration", "read the packing file"),
    ("granular_sound.io.loading", "", "load_configuration", "read the packing file"),
    ("granular_sound.io.loading", "", "analyse", "force balance and contacts"),
    ("granular_sound.dynamics.simulation", "", "build_operator", "operator (Morton order)"),
    ("granular_sound.dynamics.simulation", "", "estimate_bounds", "spectral bounds (Lanczos)"),
    ("granular_sound.dynamics.simulation", "", "carried_frequency", "carried frequency"),
    ("granular_sound.dynamics.simulation", "Integrator", "__init__", "integrator set-up"),
    ("granular_sound.dynamics.simulation", "Integrator", "start", "integrator set-up"),
    ("granular_sound.dynamics.simulation", "Integrator", "advance", "steps (kernel calls)"),
    ("granular_sound.dynamics.simulation", "", "_save_checkpoint", "checkpoints"),
    ("granular_sound.dynamics.simulation", "", "_run_dataset", "records to the run file"),
    ("granular_sound.dynamics.simulation", "", "_write_run", "records to the run file"),
    ("granular_sound.dynamics.simulation", "", "simulate", "simulate"),
)


def timed_child(out: str, argv: list[str]) -> int:
    """The child of ``--profile``: the command line ``argv`` with timers (JSON to ``out``)."""
    import importlib

    t_start = time.time()
    from granular_sound.cli.main import main as cli_main

    modules = {m: importlib.import_module(m) for m, _, _, _ in PHASES}  # the command's
    t_imports = time.time()
    acc: dict[str, float] = {}

    def timed(f, phase: str):
        def call(*args, **kwargs):
            t = time.perf_counter()
            try:
                return f(*args, **kwargs)
            finally:
                acc[phase] = acc.get(phase, 0.0) + time.perf_counter() - t

        return call

    for mod, cls, name, phase in PHASES:
        owner = getattr(modules[mod], cls) if cls else modules[mod]
        setattr(owner, name, timed(getattr(owner, name), phase))

    def report() -> None:  # an exit handler: the command line ends the process itself
        Path(out).write_text(json.dumps(dict(t_start=t_start, t_imports=t_imports,
                                             t_end=time.time(), phases=acc)))

    atexit.register(report)
    sys.argv = ["granular-sound", *argv]  # the console script's way out (cli.main._exit)
    return int(cli_main(argv) or 0)


def profile_ours(xyz: Path, out: Path, eps: float, dt: float, steps: int, sample_every: int,
                 timeout: float) -> dict:
    """Seconds of each stage of one whole ``simulate`` process (``--profile``)."""
    timers = out.with_suffix(".timers.json")
    cmd = [sys.executable, __file__, "--timed-child", str(timers),
           *simulate_args(xyz, out, eps, dt, steps, sample_every)]
    t_launch = time.time()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    t_exit = time.time()
    if proc.returncode != 0:
        raise RuntimeError(f"granular-sound simulate failed:\n{proc.stderr[-3000:]}")
    c = json.loads(timers.read_text())
    ph = c["phases"]
    inner = ["operator (Morton order)", "spectral bounds (Lanczos)", "carried frequency",
             "integrator set-up", "steps (kernel calls)", "checkpoints",
             "records to the run file"]
    sim = ph.pop("simulate", 0.0)
    rows = {"interpreter start": c["t_start"] - t_launch,
            "imports (command line, numba, xarray, scipy, h5py)": c["t_imports"] - c["t_start"],
            "read the packing file": ph.get("read the packing file", 0.0),
            "force balance and contacts": ph.get("force balance and contacts", 0.0)}
    rows.update({k: ph.get(k, 0.0) for k in inner})
    rows["rest of simulate (checks, thread choice, loop)"] = sim - sum(ph.get(k, 0.0)
                                                                       for k in inner)
    rows["rest of the command"] = (c["t_end"] - c["t_imports"]) - sim - rows[
        "read the packing file"] - rows["force balance and contacts"]
    rows["exit"] = t_exit - c["t_end"]
    rows["whole process"] = t_exit - t_launch
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--prefix", type=Path,
                    help="environment with bin/lmp, bin/mpirun, lib/libmpi.so")
    ap.add_argument("--profile", action="store_true",
                    help="ours alone, with timers: where the time of the process goes")
    ap.add_argument("--sizes", type=int, nargs="+", default=[16], help="log2 N (16, 21)")
    ap.add_argument("--orders", nargs="+", default=["morton", "random"],
                    choices=["morton", "random"], help="row order of the packing file")
    ap.add_argument("--eps", type=float, nargs="+", default=[0.2])
    ap.add_argument("--dt", type=float, default=0.05)
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--sample-every", type=int, default=20, help="steps between records")
    ap.add_argument("--repeats", type=int, default=3, help="runs of each code and case")
    ap.add_argument("--seed", type=int, default=0, help="of the random row order")
    ap.add_argument("--base-n", type=int, default=1024)
    ap.add_argument("--cache", type=Path, default=HERE / ".cache")
    ap.add_argument("--json", help="append one JSON line per run")
    ap.add_argument("--keep", type=Path, help="keep the files in this folder")
    ap.add_argument("--timeout", type=float, default=3600.0, help="per run (s)")
    a = ap.parse_args(argv)
    if a.steps % a.sample_every:
        ap.error("--steps must be a multiple of --sample-every")
    if a.prefix is None and not a.profile:
        ap.error("--prefix (the LAMMPS environment) is needed unless --profile")

    sys.path.insert(0, str(HERE))
    from bench_dynamics import get_packing

    def emit(rec: dict) -> None:
        print("# " + " ".join(f"{k} {v}" for k, v in rec.items()), flush=True)
        if a.json:
            with open(a.json, "a") as f:
                f.write(json.dumps(rec) + "\n")

    rows = []
    profiles: dict[tuple, list[dict]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for log2n in a.sizes:
            wd = (a.keep if a.keep else Path(tmp)) / f"n2e{log2n}"
            wd.mkdir(parents=True, exist_ok=True)
            packing = get_packing(log2n, a.base_n, a.cache)
            files = {o: packing_files(packing, o, a.seed, wd, not a.profile)
                     for o in a.orders}
            del packing
            times = {}
            turn = 0
            for rep in range(a.repeats):
                for eps in a.eps:
                    for order in a.orders:
                        xyz, data, n = files[order]
                        out = wd / f"run_{order}.nc"
                        if a.profile:
                            prof = profile_ours(xyz, out, eps, a.dt, a.steps, a.sample_every,
                                                a.timeout)
                            emit(dict(code="ours", n=n, order=order, eps=eps, repeat=rep,
                                      **{k: round(v, 3) for k, v in prof.items()}))
                            profiles.setdefault((log2n, order, eps), []).append(prof)
                            continue
                        inp = write_input(wd, data, eps, a.dt, a.steps, a.sample_every,
                                          f"{order}_eps{eps:g}")
                        codes = ["ours", "lammps"] if turn % 2 == 0 else ["lammps", "ours"]
                        turn += 1
                        for code in codes:
                            load = os.getloadavg()[0]
                            if code == "ours":
                                rec = run_ours(xyz, out, eps, a.dt, a.steps, a.sample_every,
                                               a.timeout)
                            else:
                                rec = run_lammps(a.prefix, wd, inp, a.steps, a.sample_every,
                                                 a.timeout)
                            rec = dict(code=code, n=n, log2n=log2n, order=order, eps=eps,
                                       steps=a.steps, dt=a.dt, repeat=rep, load_before=load,
                                       **rec)
                            emit(rec)
                            times.setdefault((order, eps, code), []).append(rec["wall_s"])
            for eps in a.eps:
                for order in a.orders:
                    if not a.profile:
                        ours = statistics.median(times[(order, eps, "ours")])
                        lmp = statistics.median(times[(order, eps, "lammps")])
                        rows.append((log2n, order, eps, ours, lmp))

    print(f"\n{a.steps} steps at dt = {a.dt:g}, a record every {a.sample_every} steps, "
          f"medians of {a.repeats} runs each (wall clock of the whole process)\n")
    if a.profile:
        for (log2n, order, eps), runs in profiles.items():
            med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
            total = med["whole process"]
            print(f"N = 2^{log2n}, {order} order, eps = {eps:g}: "
                  f"{1e3 * med['steps (kernel calls)'] / a.steps:.3f} ms per step\n")
            print("| stage | s | % of the process |")
            print("|---|---|---|")
            for k, v in med.items():
                print(f"| {k} | {v:.2f} | {100 * v / total:.1f} |")
            print()
        return 0
    print("| N | order | eps | ours s | LAMMPS s | LAMMPS / ours |")
    print("|---|---|---|---|---|---|")
    for log2n, order, eps, ours, lmp in rows:
        print(f"| 2^{log2n} | {order} | {eps:g} | {ours:.1f} | {lmp:.1f} | {lmp / ours:.2f} |")
    if {"morton", "random"} <= set(a.orders):
        print("\n| N | eps | ours random / Morton | LAMMPS random / Morton |")
        print("|---|---|---|---|")
        by = {(r[0], r[1], r[2]): r for r in rows}
        for log2n in a.sizes:
            for eps in a.eps:
                m, r = by[(log2n, "morton", eps)], by[(log2n, "random", eps)]
                print(f"| 2^{log2n} | {eps:g} | {r[3] / m[3]:.3f} | {r[4] / m[4]:.3f} |")
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["--timed-child"]:
        sys.exit(timed_child(sys.argv[2], sys.argv[3:]))
    sys.exit(main())
