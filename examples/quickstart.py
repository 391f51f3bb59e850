"""From a jammed packing to the dispersion and damping of its longest sound waves.

    python examples/quickstart.py                # N = 1024, about a minute on two cores
    python examples/quickstart.py --n 256 --out qs

Every stage of the pipeline through the Python API: a packing (FIRE to max |F|/m < 1e-9),
its contact network, the continuum sound speeds v(0) from the elastic moduli, standing
waves under Eq. (1) at eps = 0.2, and damped-oscillation fits of their VAFs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import granular_sound as gs


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1024, help="number of disks")
    ap.add_argument("--eps", type=float, default=0.2, help="inelasticity eps = eta_n")
    ap.add_argument("--t-max", type=float, default=120.0, help="length of each run (t0)")
    ap.add_argument("--out", type=Path, default=Path("quickstart"), help="folder for the files")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    packing = gs.make_packing(args.n, seed=0)  # phi = 0.9, the paper's 50:50 mixture
    state = gs.analyse(packing)
    print(f"N = {packing.n}, L = {packing.box.lx:.2f} d0, phi = {packing.phi:.4f}, "
          f"Z = {state.z:.3f}, rattlers = {state.n_rattlers}, "
          f"max |F| = {state.max_force:.1e}")

    speeds = gs.moduli(packing, state)
    print(f"continuum limits: v_L(0) = {speeds['v_l']:.4f}, v_T(0) = {speeds['v_t']:.4f} d0/t0")

    run_file = args.out / "run.nc"
    modes = gs.mode_product([1, 2], ["L", "T"], ["x"])
    gs.simulate(packing, state, eps=args.eps, modes=modes, t_max=args.t_max, out=run_file,
                overwrite=True, progress=False)

    _, summary = gs.analyze_runs([run_file], model="dho")
    print(f"{'pol':>3} {'k':>7} {'Omega':>9} {'Gamma':>10} {'v = Omega/k':>12}")
    for m in summary["modes"]:
        print(f"{m['pol']:>3} {m['k']:7.4f} {m['omega']:9.5f} {m['gamma']:10.3e} {m['v']:12.4f}")
    return {"moduli": speeds, "modes": summary["modes"]}


if __name__ == "__main__":
    main()
