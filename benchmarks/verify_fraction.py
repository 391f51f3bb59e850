"""Velocity Verlet's step at fractions of its stability limit, against fine Verlet runs.

    python benchmarks/verify_fraction.py PACKING FINE.nc [FINE.nc ...] --fractions 0.4 0.8

For each fine reference run of ``verify_steps.py`` (a block of L and T along x at one eps
and wave index, Verlet at dt ~ 0.007, on this packing): the same block (its eps and modes
read from the run file)
by velocity Verlet at each fraction F of the packing's own stability limit (Lanczos
bounds of its D and B, ``simulation.estimate_bounds``), bounded by the 120 steps per
period of the carried frequency (``accurate_verlet_timestep``) and shortened to a whole
number of steps per record interval of the reference, so that both share its record
grid; both analysed (both fit models, the exact integrator map). Prints a markdown table
of the relative differences of the mapped Omega and Gamma and the largest VAF difference
over the reference's fit window (``tests/test_step_accuracy.py``). The study bounds
lambda_max by 8 (``study.tasks.LAMBDA_BOUND``), so its step at a fraction F is that of a
smaller fraction of the packing's own limit (0.86 F for lambda_max = 6).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from test_step_accuracy import _compare  # noqa: E402
from verify_steps import fit_columns  # noqa: E402

from granular_sound.dynamics.implicit import carried_frequency  # noqa: E402
from granular_sound.dynamics.run_format import run_complete  # noqa: E402
from granular_sound.dynamics.simulation import (  # noqa: E402
    VERLET_STEPS_PER_PERIOD,
    accurate_verlet_timestep,
    estimate_bounds,
    open_run,
    simulate,
)
from granular_sound.dynamics.waves import Mode, initial_velocities, mode_block  # noqa: E402
from granular_sound.io.loading import load_packing  # noqa: E402
from granular_sound.operators.contact_operator import build_operator  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("packing", type=Path)
    ap.add_argument("fine", type=Path, nargs="+", help="fine runs of verify_steps.py")
    ap.add_argument("--fractions", type=float, nargs="+", default=[0.4, 0.8])
    ap.add_argument("--out", type=Path, default=Path("."), help="folder for the run files")
    a = ap.parse_args()
    for f in a.fractions:
        if not 0 < f < 1:
            ap.error(f"--fractions {f!r}: each must be in (0, 1)")
    for ref in a.fine:
        if not run_complete(ref):
            ap.error(f"{str(ref)!r}: not a complete run file")
    p, st = load_packing(a.packing, allow_relax=False)
    refs = []
    for ref in a.fine:
        with open_run(ref) as r:
            params = json.loads(r.attrs["run_parameters"])
        if params["packing_id"] != p.identity:
            ap.error(f"{str(ref)!r} was run on another packing than {str(a.packing)!r}")
        refs.append((ref, params))
    a.out.mkdir(parents=True, exist_ok=True)
    op = build_operator(p, st, reorder=True)
    r0 = p.positions[op.active]
    print(f"N = {p.n}, L = {p.box.lx:.4g}")
    print("| eps | n | F | dt | Omega (paper / dho) | Gamma (paper / dho) | VAF | run (s) |")
    print("|---|---|---|---|---|---|---|---|")
    for ref, params in refs:
        eps, every_f = params["eps"], params["sample_every"]
        intervals = params["n_steps"] // every_f
        interval = params["dt"] * every_f
        modes = [Mode(*m) for m in params["modes"]]
        n = modes[0].k_index
        k, pol_vec = mode_block(p.box, modes)
        omega_c = carried_frequency(op, initial_velocities(r0, k, pol_vec, 1.0))
        lim = estimate_bounds(op, eps, positions=r0).dt_limit
        for f in a.fractions:
            every = math.ceil(interval / accurate_verlet_timestep(
                lim, omega_c, VERLET_STEPS_PER_PERIOD, f))
            dt = interval / every
            run = a.out / f"fraction_{eps:g}_{n}_{f:g}.nc"
            t0 = time.perf_counter()
            simulate(p, st, eps=eps, modes=modes, t_max=intervals * every * dt, dt=dt,
                     sample_every=every, out=run, progress=False, overwrite=True)
            w = _compare(run, ref, "verlet")
            print(f"| {eps:g} | {n} | {f:g} | {dt:.4g} | {fit_columns(w)} | "
                  f"{time.perf_counter() - t0:.0f} |", flush=True)


if __name__ == "__main__":
    main()
