"""Peer benchmark: time per step of granular_sound's nonlinear dynamics against LAMMPS.

``pair_style gran/hooke`` integrates the full contact dynamics (harmonic normal overlap,
normal dashpot, contacts that open and close), the physics of
``granular_sound.dynamics.nonlinear.simulate_nonlinear``. The LAMMPS set-up is
lammps_dynamics.py's (its docstring: units, Kn = k_n = 1, gamma_n = 2 eps, unit masses,
``fix nve/sphere``, ``comm_modify vel yes``, the packing and the initial velocities through
a data file), imported from there. LAMMPS is not a dependency of the project::

    python benchmarks/lammps_nonlinear.py --prefix <lammps env> --sizes 14 16

System: the tiled packings of bench_dynamics.py (cached under benchmarks/.cache), one
standing wave v_i(0) = A e sin(k . r_i) (default: A = 1e-3, T wave, k index 2 along x),
eps = 0.2, at the step of our nonlinear run's own default rule (``dt`` None: the accuracy
rule bounded by the packing's stability limit), which LAMMPS then runs too.

Per size, in one process:

* **ours, the run**: ``simulate_nonlinear`` with the default dt and record interval, rattlers
  kept and the residual force kept (``exclude_rattlers=False, residual="keep"``: the
  system LAMMPS integrates, every disk moving under the bare law), ``steps`` steps; its
  time per step is the sum of the driver's chunk times (``observer``: the steps with their
  records and the per-chunk Python, not the set-up) over the steps.
* **ours, lean**: ``NonlinearTrajectory.advance`` of the same system without records, best
  of ``--repeats`` calls of ~``--min-time`` / repeats s, on all numba threads and on one
  (``numba.set_num_threads``; the kernel the package picks, parallel from 8192 disks);
  also the serial kernel (that of smaller systems) on this N, printed.
* **ours, linear**: the one-vector velocity-Verlet step of Eq. (1) on the same packing
  (``lammps_dynamics.time_ours``: rattlers excluded, dt = 0.05, no records), all numba
  threads and one: the nonlinear / linear ratio.
* **LAMMPS**: ``mpirun -np 2`` (``--modes``), ``thermo 0``: its "Loop time" / steps (the
  lean figure); then a second run of the same steps that writes u(k, t) = sum_i (v_i . e)
  exp(-i k . r_i) every record interval of ours (``compute reduce`` over atom variables,
  ``fix ave/time``). Both check the neighbour list every step (lammps_dynamics.py's check
  input, ``neigh_modify every 1 check yes``), as ours does: the rattlers, which move
  freely at ~A, pass skin/2 within a thousand steps.
* **VAF**: C(t) = Re[u(k, t) u*(k, 0)] / |u(k, 0)|^2 (Eq. 5, one member) of both on the
  same steps; the table gives max_t |C_ours - C_LAMMPS| / max_t |C_ours|. The two differ
  by the damping's discretisation (ours at the predicted velocity v_n + dt a_n, LAMMPS' at
  the half-step one: O(dt eps) per unit time) and round-off; the physics is the same.

On 2 cores a 2-thread timing is only meaningful when nothing else runs (a busy core stalls
every barrier): the load average is printed per size.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import lammps_dynamics as ld  # noqa: E402
import probes  # noqa: E402

DEFAULT_MODE = (2, "T", "x")
DEFAULT_STEPS = {14: 1200, 16: 1200}


def default_steps(packing, eps: float, mode, dt: float | None = None) -> tuple[float, int]:
    """(dt, sample_every) of simulate_nonlinear's default rules for this packing and mode
    (rattlers kept): the accuracy step bounded by the stability limit (unless ``dt`` is
    given), the record interval of the Nyquist rule. The run is started with the same dt
    (None: its own rule) and checked against it."""
    from granular_sound.dynamics.implicit import carried_frequency
    from granular_sound.dynamics.simulation import (
        accurate_verlet_timestep,
        default_sample_every,
        estimate_bounds,
    )
    from granular_sound.dynamics.waves import as_modes, initial_velocities, mode_block
    from granular_sound.operators.contact_operator import build_operator

    op = build_operator(packing, exclude_rattlers=False, reorder=True)
    r0 = packing.positions[op.active]
    bounds = estimate_bounds(op, eps, "numba", positions=r0)
    k, e = mode_block(packing.box, as_modes([mode]))
    omega_c = carried_frequency(op, initial_velocities(r0, k, e, 1.0))
    if dt is None:
        dt = accurate_verlet_timestep(bounds.dt_limit, omega_c)
    return dt, default_sample_every(dt, bounds.omega_max)


def run_ours(packing, eps: float, mode, amplitude: float, t_max: float,
             dt: float | None = None) -> dict:
    """The nonlinear run (module docstring): u(k, t) of the mode, dt, sample_every, the
    time per step of its chunks, the wall time of the whole call and its neighbour builds."""
    from granular_sound.dynamics.nonlinear import simulate_nonlinear

    chunks = []
    t0 = time.perf_counter()
    ds = simulate_nonlinear(packing, None, eps, [mode], t_max, dt=dt, amplitude=amplitude,
                            exclude_rattlers=False, residual="keep", progress=False,
                            observer=lambda info: chunks.append(info["wall"]))
    wall = time.perf_counter() - t0
    par = json.loads(ds.attrs["run_parameters"])
    pol = "l" if mode[1] == "L" else "t"
    u = (ds[f"u_{pol}_real"].values[0] + 1j * ds[f"u_{pol}_imag"].values[0])
    return dict(u=u, dt=float(par["dt"]), sample_every=int(par["sample_every"]),
                n_steps=int(par["n_steps"]), s_per_step=sum(chunks) / par["n_steps"],
                wall_s=wall, builds=int(ds["neighbor_builds"].values[0]))


def lean_trajectory(packing, eps: float, mode, amplitude: float, dt: float,
                    parallel: bool):
    """The run's system (rattlers and residual kept) as a NonlinearTrajectory, started."""
    from granular_sound.dynamics.nonlinear import DEFAULT_SKIN, NonlinearTrajectory
    from granular_sound.dynamics.waves import as_modes, initial_velocities, mode_block
    from granular_sound.jamming.neighbors import fitted_skin
    from granular_sound.operators.contact_operator import build_operator

    op = build_operator(packing, exclude_rattlers=False, reorder=True)
    r0 = packing.positions[op.active]
    diam = packing.diameters[op.active]
    k, e = mode_block(packing.box, as_modes([mode]))
    tr = NonlinearTrajectory(r0, diam, packing.box, eps, dt, k[0],
                             fitted_skin(DEFAULT_SKIN, packing.box, diam), parallel=parallel)
    tr.start(np.ascontiguousarray(initial_velocities(r0, k, e, amplitude)[:, :, 0]))
    return tr


def time_lean(tr, min_time: float, repeats: int) -> float:
    """Best of ``repeats`` seconds per step of ``tr.advance`` without records."""
    huge = 1 << 40
    rec = np.zeros((1, 11))
    return probes.best_seconds_per_step(lambda n: tr.advance(n, huge, rec), min_time, repeats)


def record_commands(k: np.ndarray, e: np.ndarray, every: int, tag: str) -> str:
    """LAMMPS commands writing u(k, t) = sum_i (v_i . e) exp(-i k . r_i) every ``every``
    steps to ``uk_<tag>.txt`` (step, Re u, Im u)."""
    kx, ky = (float(x) for x in k)
    ex, ey = (float(x) for x in e)
    proj = f"(vx*({ex!r})+vy*({ey!r}))"
    phase = f"(({kx!r})*x+({ky!r})*y)"
    return (f"variable ur atom {proj}*cos{phase}\n"
            f"variable ui atom -{proj}*sin{phase}\n"
            "compute uk all reduce sum v_ur v_ui\n"
            f"fix uk all ave/time 1 1 {int(every)} c_uk[1] c_uk[2] file uk_{tag}.txt "
            "format \" %.17g\"\n")


def lammps_u(prefix: Path, mode: str, wd: Path, data: Path, eps: float, dt: float,
             steps: int, k, e, every: int, timeout: float) -> tuple[np.ndarray, np.ndarray,
                                                                  dict]:
    """(steps [m], u [m] complex, the log's record) of the LAMMPS run with records."""
    tag = f"rec_eps{eps:g}"
    inp = ld.write_input(wd, data, eps, dt, steps, True, tag,
                         extra=record_commands(k, e, every, tag))
    rec = ld.run_lammps(prefix, mode, wd, inp, timeout)
    a = np.loadtxt(wd / f"uk_{tag}.txt", comments="#", ndmin=2)
    return a[:, 0].astype(np.int64), a[:, 1] + 1j * a[:, 2], rec


def fmt(x) -> str:
    return ld.fmt(x)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--prefix", type=Path, required=True,
                    help="environment with bin/lmp, bin/mpirun, lib/libmpi.so")
    ap.add_argument("--sizes", type=int, nargs="+", default=[14, 16], help="log2 N")
    ap.add_argument("--eps", type=float, default=0.2)
    ap.add_argument("--amplitude", type=float, default=ld.AMPLITUDE)
    ap.add_argument("--dt", type=float, help="step of both codes (default: the nonlinear "
                    "run's own default rule)")
    ap.add_argument("--mode", nargs=3, default=[str(x) for x in DEFAULT_MODE],
                    metavar=("K", "POL", "DIR"), help="k index, L or T, x or y")
    ap.add_argument("--steps", type=int, nargs="+",
                    help="steps per size (one value, or one per size), rounded up to whole "
                         "record intervals; default "
                         + ", ".join(f"2^{k}: {v}" for k, v in DEFAULT_STEPS.items()))
    ap.add_argument("--modes", nargs="+", default=["mpi2"], choices=["mpi2", "serial", "omp2"],
                    help="LAMMPS modes timed (the records run uses the first)")
    ap.add_argument("--repeats", type=int, default=3, help="ours lean: best of this many")
    ap.add_argument("--min-time", type=float, default=1.0, help="ours lean: s per timing")
    ap.add_argument("--base-n", type=int, default=1024)
    ap.add_argument("--cache", type=Path, default=HERE / ".cache")
    ap.add_argument("--json", help="append one JSON line per size")
    ap.add_argument("--keep", type=Path, help="keep the LAMMPS files in this folder")
    ap.add_argument("--timeout", type=float, default=1800.0, help="per LAMMPS run (s)")
    a = ap.parse_args(argv)
    if a.steps and len(a.steps) not in (1, len(a.sizes)):
        ap.error("--steps: one value or one per size")
    mode = (int(a.mode[0]), a.mode[1], a.mode[2])

    import numba

    from granular_sound.analysis.correlations import member_vaf

    threads = numba.get_num_threads()
    print(f"# eps = {a.eps:g}, A = {a.amplitude:g}, mode {mode}, numba threads {threads}, "
          f"load average {os.getloadavg()[0]:.2f}", flush=True)
    rows = []
    for idx, log2n in enumerate(sorted(a.sizes)):
        packing = ld.get_packing(log2n, a.base_n, a.cache)
        want = (a.steps[0] if len(a.steps) == 1 else a.steps[idx]) if a.steps else \
            DEFAULT_STEPS.get(log2n, 200)
        dt, every = default_steps(packing, a.eps, mode, a.dt)
        steps = every * math.ceil(want / every)
        print(f"# 2^{log2n}: N = {packing.n}, dt = {dt:g} "
              f"({'given' if a.dt else 'default rule'}), record every "
              f"{every}, {steps} steps, load average {os.getloadavg()[0]:.2f}", flush=True)
        ours = run_ours(packing, a.eps, mode, a.amplitude, steps * dt, a.dt)
        if ours["n_steps"] != steps or abs(ours["dt"] - dt) > 1e-12 * dt:
            print(f"# note: the run chose dt = {ours['dt']!r}, {ours['n_steps']} steps "
                  f"(expected {dt!r}, {steps}); LAMMPS follows the run", flush=True)
        dt, every, steps = ours["dt"], ours["sample_every"], ours["n_steps"]
        print(f"# 2^{log2n} ours run: {1e3 * ours['s_per_step']:.3f} ms/step in its chunks "
              f"(records every {every}), whole call {ours['wall_s']:.2f} s, neighbour builds "
              f"{ours['builds']}", flush=True)
        lean, linear = {}, {}
        for nthr in (threads, 1):  # the kernels the package picks, on nthr numba threads
            numba.set_num_threads(nthr)
            try:
                tr = lean_trajectory(packing, a.eps, mode, a.amplitude, dt, None)
                lean[nthr] = time_lean(tr, a.min_time, a.repeats)
                linear[nthr] = ld.time_ours(packing, a.eps, 1, a.repeats, a.min_time, True)
            finally:
                numba.set_num_threads(threads)
            print(f"# 2^{log2n} {nthr} thread(s): ours nonlinear lean "
                  f"{1e3 * lean[nthr]:.3f} ms/step ({'parallel' if tr.parallel else 'serial'}"
                  f" kernel), ours linear nb = 1 {1e3 * linear[nthr]:.3f} ms/step",
                  flush=True)
        serial = time_lean(lean_trajectory(packing, a.eps, mode, a.amplitude, dt, False),
                           a.min_time, a.repeats)
        print(f"# 2^{log2n} ours nonlinear lean, serial kernel (that of N < "
              f"{64 * 128}): {1e3 * serial:.3f} ms/step", flush=True)
        k, e, v0 = ld.wave(packing, mode, a.amplitude)
        lmp = {}
        with tempfile.TemporaryDirectory() as tmp:
            wd = a.keep / f"nl_n2e{log2n}" if a.keep else Path(tmp)
            wd.mkdir(parents=True, exist_ok=True)
            data = wd / "packing.data"
            ld.write_data(data, packing, v0)
            for m in a.modes:
                inp = ld.write_input(wd, data, a.eps, dt, steps, True, f"eps{a.eps:g}")
                rec = ld.run_lammps(a.prefix, m, wd, inp, a.timeout)
                lmp[m] = rec["ms_per_step"]
                print(f"# 2^{log2n} LAMMPS {m}: {rec['ms_per_step']:.3f} ms/step "
                      f"({rec['steps']} steps, loop {rec['loop_s']:.3g} s, pair "
                      f"{rec.get('pair_s', float('nan')):.3g} s, neighbour builds "
                      f"{rec.get('neighbor_builds')})", flush=True)
            lsteps, u_lmp, rec = lammps_u(a.prefix, a.modes[0], wd, data, a.eps, dt, steps,
                                          k[0], e[0], every, a.timeout)
        print(f"# 2^{log2n} LAMMPS {a.modes[0]} with records every {every}: "
              f"{rec['ms_per_step']:.3f} ms/step (neighbour builds "
              f"{rec.get('neighbor_builds')})", flush=True)
        our_steps = np.arange(len(ours["u"])) * every
        common, io, il = np.intersect1d(our_steps, lsteps, return_indices=True)
        if len(common) < 2 or common[0] != 0:
            raise SystemExit(f"records do not line up: ours {our_steps[:3]}..., LAMMPS "
                             f"{lsteps[:3]}...")
        c_ours = member_vaf(ours["u"][io][None, :])[0]
        c_lmp = member_vaf(u_lmp[il][None, :])[0]
        vaf_diff = float(np.abs(c_ours - c_lmp).max() / np.abs(c_ours).max())
        u_diff = float(np.abs(ours["u"][io] - u_lmp[il]).max() / np.abs(ours["u"][io]).max())
        print(f"# 2^{log2n} VAF over {common[-1]} steps ({len(common)} records, t = "
              f"{common[-1] * dt:.4g}): max |C_ours - C_LAMMPS| / max |C_ours| = "
              f"{vaf_diff:.2e}; u(k, t): {u_diff:.2e}; C at the end: ours "
              f"{c_ours[-1]:.6f}, LAMMPS {c_lmp[-1]:.6f}", flush=True)
        print("#   step     t       C_ours      C_LAMMPS")
        for j in np.unique(np.linspace(0, len(common) - 1, 9).round().astype(int)):
            print(f"#   {common[j]:5d} {common[j] * dt:8.3f} {c_ours[j]:+.8f} {c_lmp[j]:+.8f}")
        row = dict(n=packing.n, log2n=log2n, eps=a.eps, amplitude=a.amplitude,
                   mode=list(mode), dt=dt, sample_every=every, steps=steps,
                   ours_run_ms=1e3 * ours["s_per_step"], ours_lean_ms=1e3 * lean[threads],
                   ours_lean_1_ms=1e3 * lean[1], ours_serial_kernel_ms=1e3 * serial,
                   linear_ms=1e3 * linear[threads],
                   linear_1_ms=1e3 * linear[1], lammps_ms=lmp,
                   lammps_records_ms=rec["ms_per_step"], vaf_diff=vaf_diff, u_diff=u_diff,
                   threads=threads, load_average=os.getloadavg()[0])
        rows.append(row)
        if a.json:
            with open(a.json, "a") as f:
                f.write(json.dumps(row) + "\n")

    m0 = a.modes[0]
    t = threads
    print()
    print(f"| N | steps (dt) | ours nonlinear ms/step, lean, {t} / 1 thr | ours run "
          f"(records) ms/step, {t} thr | LAMMPS {m0} ms/step | LAMMPS / ours lean, {t} / 1 "
          f"thr | ours linear nb=1 ms/step, {t} / 1 thr | nonlinear / linear, {t} / 1 thr "
          "| VAF difference |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        lm = r["lammps_ms"][m0]
        print(f"| 2^{r['log2n']} | {r['steps']} ({r['dt']:.4g}) | {fmt(r['ours_lean_ms'])} / "
              f"{fmt(r['ours_lean_1_ms'])} | {fmt(r['ours_run_ms'])} | {fmt(lm)} | "
              f"{lm / r['ours_lean_ms']:.2f} / {lm / r['ours_lean_1_ms']:.2f} | "
              f"{fmt(r['linear_ms'])} / {fmt(r['linear_1_ms'])} | "
              f"{r['ours_lean_ms'] / r['linear_ms']:.2f} / "
              f"{r['ours_lean_1_ms'] / r['linear_1_ms']:.2f} | {r['vaf_diff']:.1e} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
