"""Time per step of the frictional integrator with rotations against the frictionless one.

    python benchmarks/bench_rotations.py                       # N = 2^14, 2^16
    python benchmarks/bench_rotations.py --sizes 21            # the paper's size (~2 GiB)
    python benchmarks/bench_rotations.py --record-every 20     # with records, as a run

The goal (issue): a frictional step (3 dof per disk: u_x, u_y, theta) costs <= 1.6x the
frictionless step (2 dof) per vector at N = 2^21, measured side by side.

Packings: those of bench_dynamics.py (``get_packing``: one jammed packing of ``--base-n``
disks tiled to N, Morton order, cached under ``--cache``). On ONE packing per N, both
integrators run on the same operator, ``operators.frictional.build_rotational_operator(
packing, state, reorder=True)`` (rattlers excluded; its ``op`` is the frictionless
operator, the same disks in the same order as bench_dynamics' ``build_operator``):

* frictionless: ``simulation.Integrator`` (``kernels.vv_steps``, the fused step; one vector
  on the half contact list), the set-up of bench_dynamics' ``time_steps``;
* frictional: ``rotations.FrictionalIntegrator`` with kt = k_t/k_n, etat = eta_t/eta_n
  (default 0.5, 0.5) and the same eps = eta_n (eps = 0: the undamped path of both; eps > 0:
  the doubled damped block), the same wave vectors (L, T waves along x, y, k index 1, 2,
  ...) at the same dt (default 0.05, checked against both stability limits).

Each (eps, nb) pair is timed side by side in one process, interleaved: each integrator's
step count is calibrated as in ``probes.best_seconds_per_step`` (n doubles from 4 until
one call takes min_time / repeats), then A B A B ... ``--repeats`` rounds; the best per
step is kept. By default the bare step is timed, no record step, as bench_dynamics does
(``sample_every`` beyond the run); ``--record-every M`` times the steps with a record every
M steps as a run takes them.

Floor (bench_dynamics' ``step_bytes`` model, extended to 3 dof): contact data read once
plus the state read and written once, write-allocate and neighbour gathers not counted.
Frictionless: ``bench_dynamics.step_bytes`` as it stands (half list for nb = 1, 64 nb B
per disk undamped, 96 nb B damped). Frictional: the full contact list with the two lever
arms (no half list exists for it: 16 B more per directed contact) + one inverse moment of
inertia per disk (8 B) + 96 nb B per disk undamped (q, w in and out, 3 components), 144 nb
B damped (and vp). "x floor" is the time over bytes / triad of the same run (DRAM arrays);
below 2^18 the state lives partly in cache, so the floor is only indicative there.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import bench_dynamics as bd  # noqa: E402
import numba  # noqa: E402
import numpy as np  # noqa: E402
import probes  # noqa: E402

from granular_sound.dynamics import kernels  # noqa: E402
from granular_sound.dynamics.backends import NumbaBackend  # noqa: E402
from granular_sound.dynamics.rotations import (  # noqa: E402
    FrictionalIntegrator,
    rotational_bounds,
    rotational_initial_velocities,
)
from granular_sound.dynamics.simulation import Integrator, estimate_bounds  # noqa: E402
from granular_sound.dynamics.waves import as_modes, initial_velocities, mode_block  # noqa: E402
from granular_sound.jamming.packing import analyse  # noqa: E402
from granular_sound.operators.frictional import build_rotational_operator  # noqa: E402

GOAL = 1.6  # the target: frictional / frictionless per vector at 2^21
HUGE = 1 << 40  # sample_every beyond any run: no record step


# ------------------------------------------------------------------------------ timing
def interleaved_best(advances, min_time: float, repeats: int) -> list[float]:
    """Best seconds per step of each ``advance(n)``, timed A B A B ...: each is calibrated
    (its first timing), then ``repeats - 1`` rounds time each once in turn."""
    cal = [probes.calibrate(adv, min_time, repeats) for adv in advances]
    best = [s for _, s in cal]
    for _ in range(repeats - 1):
        for idx, (adv, (n, _)) in enumerate(zip(advances, cal, strict=True)):
            t0 = time.perf_counter()
            adv(n)
            best[idx] = min(best[idx], (time.perf_counter() - t0) / n)
    return best


# ------------------------------------------------------------------------------ floors
def frictional_floor_bytes(rop, nb: int, damped: bool) -> int:
    """Floor of one frictional step (module docstring): full contact list + lever arms,
    one inverse inertia per disk, the 3-dof state (q, w[, vp]) read and written once."""
    contacts = rop.op.nbytes + rop.lever_i.nbytes + rop.lever_j.nbytes
    state_arrays = 6 if damped else 4
    return contacts + 8 * rop.n + state_arrays * rop.n * 3 * nb * 8


# ------------------------------------------------------------------------------ set-up
def block(packing, r0, nb: int):
    """k [nb, 2], polarisations [nb, 2] and pols of nb distinct L/T modes (bench_dynamics'
    choice: k index 1, 2, ... per four polarisations x directions)."""
    spec = [(1 + i // 4, "LT"[i % 2], "xy"[(i // 2) % 2]) for i in range(nb)]
    k, e = mode_block(packing.box, as_modes(spec))
    return k, e, [s[1] for s in spec]


def machine() -> dict:
    from granular_sound.study.costs import _machine

    mem = None
    try:
        mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError, AttributeError):
        pass
    return {"cpu": _machine(), "memory_gib": mem, "python": platform.python_version(),
            "numba": numba.__version__, "numpy": np.__version__,
            "numba_threads": numba.get_num_threads()}


def commit_of(given: str | None) -> str:
    if given:
        return given
    try:
        out = subprocess.run(["git", "-C", str(HERE), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, timeout=10)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def time_case(packing, rop, r0, eps: float, nb: int, kt: float, etat: float, dt: float,
              every: int, min_time: float, repeats: int) -> tuple[float, float]:
    """(frictionless, frictional) best seconds per step of one (eps, nb) case."""
    k, e, pols = block(packing, r0, nb)
    flin = Integrator(rop.op, r0, eps, dt, k, False, NumbaBackend())
    fst, _ = flin.start(initial_velocities(r0, k, e))
    frot = FrictionalIntegrator(rop, r0, eps, kt, etat, dt, k, False)
    rst, _ = frot.start(rotational_initial_velocities(r0, k, pols))
    t_lin, t_rot = interleaved_best([lambda n: flin.advance(fst, n, every),
                                     lambda n: frot.advance(rst, n, every)],
                                    min_time, repeats)
    q_lin = flin.backend.to_host(fst.q)
    if not (np.all(np.isfinite(q_lin)) and np.all(np.isfinite(rst.q))):
        raise SystemExit(f"eps {eps:g}, nb {nb}: a state is not finite after the timing "
                         f"(dt = {dt:g} too large?)")
    return t_lin, t_rot


# ------------------------------------------------------------------------------ main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[14, 16], help="log2 N")
    ap.add_argument("--blocks", type=int, nargs="+", default=[1, 4])
    ap.add_argument("--eps", type=float, nargs="+", default=[0.0, 0.2],
                    help="eps = eta_n (0: the undamped path of both)")
    ap.add_argument("--kt", type=float, default=0.5, help="k_t / k_n")
    ap.add_argument("--etat", type=float, default=0.5, help="eta_t / eta_n")
    ap.add_argument("--dt", type=float, default=0.05, help="time step (t0), both integrators")
    ap.add_argument("--record-every", type=int, default=0,
                    help="a record every this many steps (0: none, the bare step)")
    ap.add_argument("--threads", type=int, default=None,
                    help="numba threads (default: numba's default)")
    ap.add_argument("--base-n", type=int, default=1024)
    ap.add_argument("--cache", type=Path, default=HERE / ".cache")
    ap.add_argument("--min-time", type=float, default=1.0,
                    help="seconds per measurement and integrator")
    ap.add_argument("--repeats", type=int, default=5,
                    help="interleaved rounds per measurement, the best is kept")
    ap.add_argument("--stream-elements", type=int, default=1 << 26,
                    help="triad array length for the DRAM floor (>> caches)")
    ap.add_argument("--commit", default=None,
                    help="commit recorded in the JSON (default: git rev-parse of this tree)")
    ap.add_argument("--out", type=Path, default=HERE / "bench_rotations.json",
                    help="JSON file of the results")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.min_time <= 0 or args.record_every < 0 or args.dt <= 0:
        ap.error("--repeats >= 1, --min-time > 0, --record-every >= 0, --dt > 0")
    if any(s < 10 or s > 26 for s in args.sizes):
        ap.error(f"--sizes {args.sizes}: accepted are 10..26 (log2 N)")
    if args.threads:
        numba.set_num_threads(args.threads)
    threads = numba.get_num_threads()
    every = args.record_every or HUGE
    rec = (f"a record every {args.record_every} steps" if args.record_every
           else "no record step (the bare step)")
    info = {"machine": machine(), "commit": commit_of(args.commit),
            "date": time.strftime("%Y-%m-%d %H:%M"), "command": " ".join(sys.argv),
            "arguments": {k: (str(v) if isinstance(v, Path) else v)
                          for k, v in vars(args).items()},
            "threads": threads, "records": rec, "load_average_start": os.getloadavg()[0]}
    print(f"# {info['machine']['cpu']}, numba threads "
          f"{threads}; load average {os.getloadavg()[0]:.2f}; kt {args.kt:g}, etat "
          f"{args.etat:g}, dt {args.dt:g}; {rec}", flush=True)
    tri, cop = bd.triad_bandwidth(args.stream_elements)
    info.update(triad_gbs=tri, copy_gbs=cop)
    print(f"# DRAM floor ({args.stream_elements * 8 / 2**20:.0f} MiB arrays): triad "
          f"{tri:.1f} GB/s, copy {cop:.1f} GB/s", flush=True)
    rows = []
    for log2n in sorted(set(args.sizes)):
        packing = bd.get_packing(log2n, args.base_n, args.cache)
        state = analyse(packing)
        rop = build_rotational_operator(packing, state, reorder=True)
        op = rop.op
        r0 = packing.positions[op.active]
        half = kernels.half_list(op.offsets, op.neighbors, op.nx, op.ny, op.a)
        limits = {}
        for eps in args.eps:
            lin = estimate_bounds(op, eps, positions=r0).dt_limit
            rot = rotational_bounds(rop, eps, args.kt, args.etat, positions=r0).dt_limit
            limits[eps] = (lin, rot)
            if args.dt >= 0.5 * min(lin, rot):
                raise SystemExit(f"dt = {args.dt:g} at eps {eps:g}: stability limits "
                                 f"{lin:.4g} (frictionless), {rot:.4g} (frictional); give "
                                 "--dt below half of both")
        print(f"# 2^{log2n}: N_active = {op.n}, {op.neighbors.size / op.n:.2f} contacts per "
              f"row (half list {half[1].size / op.n:.2f}); dt limits frictionless / "
              "frictional: " + ", ".join(f"eps {e:g} {a:.3g} / {b:.3g}"
                                         for e, (a, b) in limits.items())
              + f"; load average {os.getloadavg()[0]:.2f}", flush=True)
        for eps in args.eps:
            damped = eps > 0
            for nb in args.blocks:
                t_lin, t_rot = time_case(packing, rop, r0, eps, nb, args.kt, args.etat,
                                         args.dt, every, args.min_time, args.repeats)
                b_lin = bd.step_bytes(op, half, nb, damped)
                b_rot = frictional_floor_bytes(rop, nb, damped)
                row = dict(log2n=log2n, n=op.n, eps=eps, nb=nb, kt=args.kt, etat=args.etat,
                           dt=args.dt, record_every=args.record_every, threads=threads,
                           frictionless_s_per_step=t_lin, frictional_s_per_step=t_rot,
                           frictionless_s_per_vector=t_lin / nb,
                           frictional_s_per_vector=t_rot / nb, ratio=t_rot / t_lin,
                           floor_bytes_frictionless=b_lin, floor_bytes_frictional=b_rot,
                           floor_ratio=b_rot / b_lin,
                           x_floor_frictionless=t_lin * tri * 1e9 / b_lin,
                           x_floor_frictional=t_rot * tri * 1e9 / b_rot,
                           load_average=os.getloadavg()[0])
                rows.append(row)
                print(f"# 2^{log2n} eps {eps:g} nb {nb}: frictionless "
                      f"{t_lin * 1e3:.3f} ms/step, frictional {t_rot * 1e3:.3f} ms/step, "
                      f"ratio {t_rot / t_lin:.2f} (load {row['load_average']:.2f})",
                      flush=True)
        info["rows"] = rows
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(info, indent=1))
    info["load_average_end"] = os.getloadavg()[0]
    args.out.write_text(json.dumps(info, indent=1))
    print()
    print(f"| N | eps | nb | frictionless ms/step | frictional ms/step | frictionless / "
          f"frictional ms per vector | frictional / frictionless per vector | floor MB/step "
          f"frictionless / frictional | floor ratio | x floor frictionless / "
          f"frictional | goal <= {GOAL:g}x (at 2^21) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ok = ("met" if r["ratio"] <= GOAL else "not met") if r["log2n"] == 21 else \
            ("(within)" if r["ratio"] <= GOAL else "(above)")
        print(f"| 2^{r['log2n']} | {r['eps']:g} | {r['nb']} | "
              f"{r['frictionless_s_per_step'] * 1e3:.3f} | "
              f"{r['frictional_s_per_step'] * 1e3:.3f} | "
              f"{r['frictionless_s_per_vector'] * 1e3:.3f} / "
              f"{r['frictional_s_per_vector'] * 1e3:.3f} | **{r['ratio']:.2f}** | "
              f"{r['floor_bytes_frictionless'] / 1e6:.2f} / "
              f"{r['floor_bytes_frictional'] / 1e6:.2f} | {r['floor_ratio']:.2f} | "
              f"{r['x_floor_frictionless']:.2f} / {r['x_floor_frictional']:.2f} | {ok} |")
    print(f"# JSON: {args.out}; load average at the end {info['load_average_end']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
