"""One prepared check of the JAX backend on a GPU (one H100, under 8 minutes), or a CPU dry run.

    python benchmarks/gpu_check.py --out gpu_check.json           # on the GPU machine
    python benchmarks/gpu_check.py --quick --out quick.json       # CPU dry run, small N

In order, each section printed and written to ``--out`` (JSON, rewritten after every
section, so a run cut short keeps what it measured):

1. ``device``: the JAX device, versions, host cores.
2. ``bandwidth``: device copy bandwidth from a large ``jnp`` copy (bytes read + written).
3. ``base_packing``: a jammed packing of 2^14 disks (``--quick``: 2^10) made by the JAX
   FIRE (fire_jax) on the device from make_packing's random start (phi = 0.9).
4. ``equivalence``: on that packing, the same block of 4 modes (eps = 0.2, positions
   r0 + u) by the numba backend on the host and by the JAX backend on the device:
   max |a - b| / max |a| of every record field (float64; 1e-10 is the bar), the same for
   JAX float32, bitwise reproducibility of a repeated JAX run and of another grouping of
   the steps into calls (``chunk_steps``), and of unroll = 1 against the default.
5. ``timings``: time per plain step (no record) at N = 2^18 and 2^21 (``--quick``: 2^12,
   2^14) for nb = 1, 4, 8 vectors (eps = 0.2), plus nb = 4 undamped, nb = 4 with a record
   every 10 steps, nb = 4 in float32; with the bytes one step must move on the ELLPACK
   layout (``backends_jax.bytes_per_step``) and their rate over the measured copy
   bandwidth. Packings for timing are the base packing tiled periodically (an exact
   equilibrium with the base's contact network: the memory traffic is what matters).
   ``--numba-max`` also times the numba backend on the host up to that size.
6. ``paper_projection``: the number of steps of the ``paper`` preset (samples x eps x
   k_indices blocks of len(pols) x len(dirs) vectors; t_max and record interval from
   ``study.block_times`` with v_L, v_T of the ref1024 packing, dt from
   ``study.study_timestep``) times the measured time per step at the largest N (scaled
   by N when that is not 2^21) -> projected wall time of the preset's dynamics.
7. ``fire_large``: FIRE (JAX) to max |F| < 1e-9 from random positions at N = 2^21
   (``--quick``: 2^12): time, iterations, neighbour-list builds and their host time. It
   gets the time left of ``--budget``; if that runs out first it reports how far it got.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "src") not in sys.path:  # run from a checkout without pip install
    sys.path.insert(0, str(ROOT / "src"))

# v_L, v_T (d0/t0) of the ref1024 packing at phi = 0.9 (tests/data/ref1024/reference.json:
# the continuum speeds from the static moduli); they set t_max and the record interval.
V_L_REF = 0.7828
V_T_REF = 0.3145
RECORD_FIELDS = ("u_l_real", "u_l_imag", "u_t_real", "u_t_imag", "kinetic_energy",
                 "potential_energy", "dissipated_energy", "shadow_energy")


class Report:
    """Collects the results, prints each line, rewrites the JSON file after every section."""

    def __init__(self, path: Path | None, deadline: float):
        self.path = path
        self.data: dict = {"sections_done": []}
        self.deadline = deadline
        self.t0 = time.perf_counter()

    def say(self, msg: str) -> None:
        print(f"[{time.perf_counter() - self.t0:7.1f} s] {msg}", flush=True)

    def left(self) -> float:
        return self.deadline - time.perf_counter()

    def section(self, name: str, value) -> None:
        self.data[name] = value
        self.data["sections_done"].append(name)
        self.data["elapsed_s"] = time.perf_counter() - self.t0
        if self.path is not None:
            tmp = self.path.with_name(self.path.name + ".tmp")
            tmp.write_text(json.dumps(self.data, indent=1, default=_plain))
            os.replace(tmp, self.path)


def _plain(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


# ------------------------------------------------------------------------- packings
def random_start(n: int, seed: int):
    """make_packing's start: diameters, box, uniformly random positions in Morton order."""
    from granular_sound.geometry.ordering import morton_order
    from granular_sound.jamming.packing import bidisperse_diameters, box_for

    diam = bidisperse_diameters(n, 1.4, 0.5)
    box = box_for(diam, 0.9)
    pos = np.random.default_rng(seed).random((n, 2)) * box.lengths
    order = morton_order(pos, box)
    return pos[order], diam[order], box


def tiled_to(base, n: int):
    ntile = n // base.n
    if ntile * base.n != n or ntile & (ntile - 1):
        raise SystemExit(f"N = {n} is not a power-of-two multiple of the base {base.n}")
    tx = 1 << (int(math.log2(ntile)) // 2)
    return base.tiled(tx, ntile // tx)  # exact equilibrium, Morton order


# ------------------------------------------------------------------------- sections
def section_device(rep: Report) -> None:
    import jax

    import granular_sound
    from granular_sound.dynamics.jax_backend import device_description, enable_x64

    enable_x64()
    d = jax.devices()[0]
    info = {"device": device_description(), "platform": d.platform,
            "device_kind": getattr(d, "device_kind", ""), "jax": jax.__version__,
            "n_devices": len(jax.devices()), "host_cpus": os.cpu_count(),
            "python": platform.python_version(), "granular_sound": granular_sound.__version__}
    try:
        import numba

        info["numba_threads"] = numba.get_num_threads()
    except Exception as exc:  # noqa: BLE001 - informational only
        info["numba_threads"] = f"unavailable: {exc}"
    rep.say(f"device: {info['device']} ({info['n_devices']} device(s)), jax {info['jax']}, "
            f"host cpus {info['host_cpus']}")
    if d.platform == "cpu" and not rep.data["arguments"]["quick"]:
        rep.say("WARNING: JAX sees no accelerator; the numbers below are for the CPU")
    rep.section("device", info)


def section_bandwidth(rep: Report, n_elem: int) -> float:
    import jax
    import jax.numpy as jnp

    x = jnp.arange(n_elem, dtype=jnp.float64)
    copy = jax.jit(lambda a: a * 1.0 + 0.0)  # NOTE: a plain jnp.copy may be elided
    copy(x).block_until_ready()
    best = math.inf
    for _ in range(10):
        t = time.perf_counter()
        copy(x).block_until_ready()
        best = min(best, time.perf_counter() - t)
    bw = 2 * 8 * n_elem / best
    rep.say(f"copy bandwidth: {bw / 1e9:.0f} GB/s ({n_elem * 8 / 2**30:.2f} GiB array, "
            "read + write counted)")
    rep.section("bandwidth", {"copy_GBps": bw / 1e9, "array_bytes": n_elem * 8,
                              "seconds": best})
    return bw


def section_base_packing(rep: Report, n: int, seed: int):
    from granular_sound.jamming.packing import analyse, make_packing

    t = time.perf_counter()
    p = make_packing(n, seed=seed, backend="jax")
    wall = time.perf_counter() - t
    st = analyse(p)
    out = {"n": n, "seed": seed, "wall_s": wall, "iterations": p.metadata["iterations"],
           "neighbor_builds": p.metadata["neighbor_builds"],
           "max_force": p.metadata["fire_max_force"], "z": st.z, "pressure": st.pressure,
           "rattlers": st.n_rattlers}
    rep.say(f"base packing N = {n} (jax FIRE): {wall:.1f} s (compiles included), "
            f"{out['iterations']} iterations, {out['neighbor_builds']} builds, max |F| = "
            f"{out['max_force']:.2e}, Z = {st.z:.4f}, p = {st.pressure:.5f}")
    rep.section("base_packing", out)
    return p, st


def _rel(a, b, name: str) -> float:
    """max |a - b| relative to max |u| of the four u_* fields, or to max |a| (energies)."""
    x, y = a[name].values, b[name].values
    scale = (max(np.abs(a[f].values).max() for f in RECORD_FIELDS[:4])
             if name.startswith("u_") else np.abs(x).max())
    return float(np.abs(x - y).max() / scale) if scale > 0 else float(np.abs(y).max())


def section_equivalence(rep: Report, packing, state, n_steps: int) -> None:
    from granular_sound.dynamics.jax_backend import JaxBackend
    from granular_sound.dynamics.simulation import simulate

    modes = [(1, "L", "x"), (1, "T", "x"), (3, "L", "y"), (3, "T", "y")]
    dt, every = 0.05, 10
    kw = dict(t_max=n_steps * dt, dt=dt, sample_every=every, progress=False)
    timings = {}

    def run(backend, **extra):
        t = time.perf_counter()
        ds = simulate(packing, state, 0.2, modes, backend=backend, **kw, **extra)
        timings[getattr(backend, "name", backend) + str(extra or "")] = (
            time.perf_counter() - t)
        return ds

    ref = run("numba")
    jx = JaxBackend()
    a = run(jx)
    b = run(jx)
    c = run(jx, chunk_steps=97)
    d = run(JaxBackend(unroll=1)) if jx.unroll != 1 else a
    f32 = run(JaxBackend(dtype="float32"))
    diffs = {name: _rel(ref, a, name) for name in RECORD_FIELDS}
    diffs32 = {name: _rel(ref, f32, name) for name in RECORD_FIELDS}
    same = lambda x, y: all(np.array_equal(x[f].values, y[f].values)  # noqa: E731
                            for f in RECORD_FIELDS)
    out = {"n_active": int(a.attrs["n_active"]), "modes": modes, "eps": 0.2, "dt": dt,
           "steps": int(a.attrs["n_steps"]), "sample_every": every,
           "float64_rel_diff": diffs, "float64_max": max(diffs.values()),
           "float64_pass_1e-10": max(diffs.values()) < 1e-10,
           "float32_rel_diff": diffs32, "float32_max": max(diffs32.values()),
           "repeat_bitwise": same(a, b), "chunking_bitwise": same(a, c),
           "unroll": jx.unroll, "unroll1_max_rel_diff": max(_rel(a, d, f)
                                                          for f in RECORD_FIELDS),
           "wall_s": timings}
    rep.say(f"equivalence N = {out['n_active']}, {out['steps']} steps: float64 max rel diff "
            f"{out['float64_max']:.2e} (pass 1e-10: {out['float64_pass_1e-10']}), float32 "
            f"{out['float32_max']:.2e}; repeat bitwise {out['repeat_bitwise']}, other "
            f"chunking bitwise {out['chunking_bitwise']}, unroll {jx.unroll} vs 1: "
            f"{out['unroll1_max_rel_diff']:.1e}")
    for name in RECORD_FIELDS:
        rep.say(f"    {name:18s} f64 {diffs[name]:.2e}   f32 {diffs32[name]:.2e}")
    rep.section("equivalence", out)


def time_per_step(backend, op, packing, nb: int, eps: float, min_time: float,
                  sample_every: int = 1 << 40) -> tuple[float, int]:
    """Wall seconds per step of ``Integrator.advance`` (compile excluded) and steps timed."""
    from granular_sound.dynamics.simulation import Integrator
    from granular_sound.dynamics.waves import as_modes, initial_velocities, mode_block

    modes = as_modes([(1 + (i % 4), "LT"[i % 2], "xy"[(i // 2) % 2]) for i in range(nb)])
    k, e = mode_block(packing.box, modes)
    r0 = packing.positions[op.active]
    integ = Integrator(op, r0, eps, 0.05, k, False, backend)
    state, _ = integ.start(initial_velocities(r0, k, e))

    def sync():
        ready = getattr(state.q, "block_until_ready", None)
        if ready is not None:
            ready()

    integ.advance(state, 2 * sample_every if sample_every < 100 else 20, sample_every)
    sync()
    n = 20
    while True:
        t = time.perf_counter()
        integ.advance(state, n, sample_every)
        sync()
        wall = time.perf_counter() - t
        if wall >= min_time or n >= 10**7:
            return wall / n, n
        n = int(n * max(2.0, 1.3 * min_time / max(wall, 1e-6)))


def section_timings(rep: Report, base, sizes: list[int], bandwidth: float, min_time: float,
                    numba_max: int) -> dict:
    from granular_sound.dynamics.backends import NumbaBackend
    from granular_sound.dynamics.jax_backend import JaxBackend, bytes_per_step
    from granular_sound.jamming.packing import analyse
    from granular_sound.operators.contact_operator import build_operator

    rows = []
    f64 = JaxBackend()
    f32 = JaxBackend(dtype="float32")
    cases = [(f64, 1, 0.2, None, "main"), (f64, 4, 0.2, None, "main"),
             (f64, 8, 0.2, None, "main"), (f64, 4, 0.0, None, "main"),
             (f64, 4, 0.2, 10, "main"), (f32, 4, 0.2, None, "main")]
    if f64.unroll != 1:
        cases.append((JaxBackend(unroll=1), 4, 0.2, None, "unroll1"))
    cases.append((JaxBackend(contact_sum="stacked"), 4, 0.2, None, "stacked"))
    for n in sizes:
        if rep.left() < 60:
            rep.say(f"timings: skipping N = {n} and beyond (budget)")
            break
        t = time.perf_counter()
        packing = base if n == base.n else tiled_to(base, n)
        op = build_operator(packing, analyse(packing))
        data = f64.prepare(op, packing.positions[op.active])
        rep.say(f"N = {n}: tiled packing and operator in {time.perf_counter() - t:.1f} s "
                f"(N_active = {op.n}, z_max = {data.z_max}, mean contacts "
                f"{len(op.neighbors) / op.n:.2f})")
        todo = [c for c in cases if c[3] is None or n == sizes[-1]]
        if n <= numba_max:
            todo += [(NumbaBackend(), 1, 0.2, None, "host"), (NumbaBackend(), 8, 0.2, None,
                                                               "host")]
        for be, nb, eps, every, case in todo:
            if rep.left() < 30:
                rep.say("timings: budget reached")
                break
            t = time.perf_counter()
            try:
                per, steps = time_per_step(be, op, packing, nb, eps, min_time,
                                           every if every else 1 << 40)
            except Exception as exc:  # noqa: BLE001 - one case failing keeps the others
                rep.say(f"  {be.name} {case} nb {nb} eps {eps:g}: FAILED {exc!r}")
                rows.append({"n": n, "backend": be.name, "case": case, "nb": nb,
                             "eps": eps, "record_every": every, "error": repr(exc)})
                continue
            if case == "host":  # the CSR layout of the numba kernels
                nbytes = op.nbytes + (6 if eps > 0 else 4) * op.n * 2 * nb * 8
            else:
                nbytes = bytes_per_step(data, nb, eps > 0, be.dtype.itemsize)
            row = {"n": n, "n_active": op.n, "backend": be.name, "case": case,
                   "unroll": getattr(be, "unroll", None), "nb": nb, "eps": eps,
                   "record_every": every, "us_per_step": per * 1e6,
                   "ns_per_particle_vector": per / (op.n * nb) * 1e9,
                   "bytes_per_step": nbytes, "GBps": nbytes / per / 1e9,
                   "fraction_of_copy_bw": (nbytes / per / bandwidth if case != "host"
                                           else None),
                   "steps_timed": steps, "wall_with_compile_s": time.perf_counter() - t}
            rows.append(row)
            frac = row["fraction_of_copy_bw"]
            rep.say(f"  {be.name:12s} {case:8s} unroll {row['unroll']} nb {nb} eps {eps:g} rec "
                    f"{every or '-'}: {per * 1e6:9.1f} us/step, {nbytes / 1e6:7.1f} MB/step, "
                    f"{row['GBps']:6.1f} GB/s"
                    + (f" = {frac:.2f} x device copy" if frac is not None else " (host)")
                    + f" ({row['wall_with_compile_s']:.1f} s incl. compile)")
        rep.section("timings", rows)
    return {"rows": rows}


def section_projection(rep: Report, rows: list[dict], v_l: float, v_t: float) -> None:
    from granular_sound.jamming.packing import bidisperse_diameters, box_for
    from granular_sound.study.config import preset
    from granular_sound.study.tasks import block_times, study_timestep

    cfg = preset("paper").to_dict()
    n = cfg["n"]
    lx = box_for(bidisperse_diameters(n, cfg["size_ratio"], cfg["fraction_large"]),
                 cfg["phi"]).lx
    nb = len(cfg["pols"]) * len(cfg["dirs"])
    blocks = []
    for eps in cfg["eps"]:
        dt = study_timestep(cfg, eps)
        for k in cfg["k_indices"]:
            t_max, sample_dt = block_times(cfg, k, lx, v_l, v_t)
            every = max(1, int(round(sample_dt / dt)))
            n_rec = int(math.floor(t_max / (every * dt) * (1 + 1e-12))) + 1
            blocks.append({"eps": eps, "k_index": k, "dt": dt, "t_max": t_max,
                           "sample_every": every, "steps": (n_rec - 1) * every,
                           "records": n_rec})
    steps_per_sample = sum(b["steps"] for b in blocks)
    out = {"preset": "paper", "n": n, "samples": cfg["samples"], "eps": cfg["eps"],
           "k_indices": cfg["k_indices"], "block_vectors": nb, "v_l": v_l, "v_t": v_t,
           "blocks": len(blocks) * cfg["samples"],
           "steps_total": steps_per_sample * cfg["samples"],
           "steps_per_block_max": max(b["steps"] for b in blocks)}

    def pick(backend, nb_, eps, every=None):
        c = [r for r in rows if "error" not in r and r["backend"] == backend and r["nb"] == nb_
             and r["eps"] == eps and r["record_every"] == every and r["case"] == "main"]
        return max(c, key=lambda r: r["n"]) if c else None

    plain = pick("jax", 4, 0.2)
    if plain is None:
        rep.say("projection: no nb = 4 timing; skipped")
        rep.section("paper_projection", out)
        return
    scale = n / plain["n_active"] if plain["n"] != n else 1.0
    undamped = pick("jax", 4, 0.0) or plain
    rec10 = pick("jax", 4, 0.2, 10)
    # NOTE: a record step costs t_plain + extra; from the nb = 4 run with a record every 10
    extra = max(0.0, 10 * (rec10["us_per_step"] - plain["us_per_step"])) if rec10 else 0.0
    f32 = pick("jax-float32", 4, 0.2)

    def hours(t_damped, t_undamped, t_extra):
        total = 0.0
        for b in blocks:
            t = t_undamped if b["eps"] == 0 else t_damped
            total += b["steps"] * t + b["records"] * t_extra
        return total * cfg["samples"] * scale * 1e-6 / 3600

    out.update({
        "timing_n": plain["n"], "scaled_by_n": scale,
        "us_per_step_nb4_damped": plain["us_per_step"],
        "us_per_step_nb4_undamped": undamped["us_per_step"],
        "us_extra_per_record": extra,
        "projected_hours_float64": hours(plain["us_per_step"], undamped["us_per_step"], extra),
    })
    if f32 is not None:
        ratio = f32["us_per_step"] / plain["us_per_step"]
        out["projected_hours_float32"] = out["projected_hours_float64"] * ratio
    rep.say(f"paper preset: {out['blocks']} blocks of {nb} vectors, {out['steps_total']:.3e} "
            f"steps in all (longest block {out['steps_per_block_max']} steps); at "
            f"{plain['us_per_step']:.0f} us/step (N = {plain['n']}"
            f"{', scaled to 2^21' if scale != 1 else ''}): "
            f"{out['projected_hours_float64']:.2f} h in float64"
            + (f", {out['projected_hours_float32']:.2f} h in float32" if f32 else ""))
    rep.section("paper_projection", out)


def section_fire_large(rep: Report, n: int, seed: int, margin: float) -> None:
    from granular_sound.jamming.fire import FireParams
    from granular_sound.jamming.fire_jax import JaxFireEngine
    from granular_sound.jamming.packing import Packing, analyse

    budget = rep.left() - margin
    if budget < 20:
        rep.say(f"FIRE N = {n}: skipped, {budget:.0f} s of budget left")
        rep.section("fire_large", {"n": n, "skipped": True})
        return
    t = time.perf_counter()
    pos, diam, box = random_start(n, seed)
    eng = JaxFireEngine(pos, diam, box, FireParams())
    t_setup = time.perf_counter() - t
    tol = 1e-9
    status = None
    log = []
    while time.perf_counter() - t < budget:
        status = eng.advance(1000, tol)
        log.append([eng.iteration, eng.max_force, time.perf_counter() - t])
        if eng.max_force < tol or status not in (1, 2):
            break
    wall = time.perf_counter() - t
    out = {"n": n, "seed": seed, "converged": eng.max_force < tol, "iterations": eng.iteration,
           "max_force": eng.max_force, "wall_s": wall, "setup_s": t_setup,
           "neighbor_builds": eng.builds, "build_host_s": eng.build_time,
           "unroll": eng.unroll, "z": eng.z, "budget_s": budget, "progress": log[-40:],
           "us_per_iteration": (wall - eng.build_time) / max(eng.iteration, 1) * 1e6}
    if out["converged"]:
        p = Packing(box.wrap(np.asarray(eng.pos)), diam, box)
        st = analyse(p)
        out.update(z_contacts=st.z, pressure=st.pressure, rattlers=st.n_rattlers)
    rep.say(f"FIRE N = {n}: converged {out['converged']} in {wall:.1f} s, {eng.iteration} "
            f"iterations, max |F| = {eng.max_force:.2e}, {eng.builds} list builds taking "
            f"{eng.build_time:.1f} s on the host, {out['us_per_iteration']:.0f} us/iteration "
            "on the device")
    rep.section("fire_large", out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=None, help="JSON file of the results")
    ap.add_argument("--quick", action="store_true", help="CPU dry run at small N")
    ap.add_argument("--budget", type=float, default=None,
                    help="seconds for the whole check (default 450; --quick 600)")
    ap.add_argument("--sizes", type=int, nargs="+", default=None, help="log2 N of the timings")
    ap.add_argument("--base", type=int, default=None, help="log2 N of the base packing")
    ap.add_argument("--fire-n", type=int, default=None, help="log2 N of the large FIRE")
    ap.add_argument("--steps", type=int, default=None, help="steps of the equivalence run")
    ap.add_argument("--min-time", type=float, default=None, help="seconds per timing")
    ap.add_argument("--numba-max", type=int, default=None,
                    help="log2 N up to which numba is timed on the host too")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--v-l", type=float, default=V_L_REF)
    ap.add_argument("--v-t", type=float, default=V_T_REF)
    args = ap.parse_args(argv)
    q = args.quick
    budget = args.budget if args.budget is not None else (600.0 if q else 450.0)
    base_n = 1 << (args.base if args.base is not None else (10 if q else 14))
    sizes = [1 << s for s in (args.sizes if args.sizes else ([12, 14] if q else [18, 21]))]
    fire_n = 1 << (args.fire_n if args.fire_n is not None else (12 if q else 21))
    steps = args.steps if args.steps is not None else (400 if q else 2000)
    min_time = args.min_time if args.min_time is not None else (0.3 if q else 1.0)
    numba_max = 1 << (args.numba_max if args.numba_max is not None else (14 if q else 18))
    rep = Report(args.out, time.perf_counter() + budget)
    rep.data["arguments"] = {"quick": q, "budget_s": budget, "base_n": base_n,
                             "sizes": sizes, "fire_n": fire_n, "steps": steps}
    failed = []

    def guarded(name, fn, *a, **kw):
        """Run one section; a failure is recorded and the check goes on with the next."""
        try:
            return fn(*a, **kw)
        except Exception as exc:  # noqa: BLE001 - report and continue
            import traceback

            rep.say(f"SECTION {name} FAILED: {type(exc).__name__}: {exc}")
            traceback.print_exc()
            failed.append(name)
            rep.section(f"{name}_error", f"{type(exc).__name__}: {exc}")
            return None

    section_device(rep)
    bw = guarded("bandwidth", section_bandwidth, rep, 1 << (22 if q else 27))
    got = guarded("base_packing", section_base_packing, rep, base_n, args.seed)
    if got is None:  # NOTE: fall back to the numba FIRE so the dynamics checks still run
        from granular_sound.jamming.packing import analyse, make_packing

        rep.say("falling back to a numba-made base packing")
        p = make_packing(base_n, seed=args.seed)
        got = (p, analyse(p))
    base, state = got
    guarded("equivalence", section_equivalence, rep, base, state, steps)
    timings = guarded("timings", section_timings, rep, base, sizes, bw or 1.0, min_time,
                      numba_max)
    if timings:
        guarded("paper_projection", section_projection, rep, timings["rows"], args.v_l,
                args.v_t)
    guarded("fire_large", section_fire_large, rep, fire_n, args.seed + 1, margin=10.0)
    rep.section("failed_sections", failed)
    rep.say(f"done in {time.perf_counter() - rep.t0:.1f} s"
            + (f"; results in {args.out}" if args.out else "")
            + (f"; FAILED: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
