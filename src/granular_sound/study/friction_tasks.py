"""The tasks a study adds for its friction points: disks with tangential springs and dashpots
that rotate (``dynamics.rotations``), run beside, and in the same folder as, the paper's
frictionless study.

For every friction point (kt = k_t/k_n, etat = eta_t/eta_n) with rotations:

- ``fmod``  sample s -> ``samples/s{s}/{point}.json``: the moduli with rotations
  (``statics.elasticity.moduli(kt=...)``: the continuum speeds v_L(0), v_T(0)), the spectral
  bounds lambda_max(M^-1/2 D M^-1/2) and lambda_max(M^-1/2 B M^-1/2) at eta_n = 1 (Lanczos),
  and ``omega_r``, the rms frequency sqrt(v.D v / v.M v) of a uniform spin (1/t0);
- ``fsim``  sample s x eps x k index x part -> the block of L and T waves (part "LT") or of
  rotational waves (part "R") of ``study.layout.frictional_run_path``;
- ``dos``   one per k_t > 0: the density of states with rotations of sample 0.

Time grids. Every sample of a block shares one time grid (their records average together):
t_max and the record interval follow from the samples' mean sound speeds with rotations
(``config.block_times``); the step is velocity Verlet's accuracy rule
(``simulation.accurate_verlet_timestep`` with the study's ``steps_per_period``) on the
block's carried frequency (v_L k for the LT block, the samples' largest ``omega_r`` for the
R block), bounded by 0.4 of the stability limit of the samples' largest bounds (times
BOUND_MARGIN). An R block records ``samples_per_period`` times per period of omega_r and
runs for ``rotational_periods`` periods of the samples' smallest omega_r (at least t_min, at
most the t_max of its k): the rotational branch is optical, fast and fast damped, and a run
as long as the slow transverse wave's would record mostly noise.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from granular_sound.io.atomic import atomic_path
from granular_sound.study.config import block_times
from granular_sound.study.task_env import finished, no_worker_client
from granular_sound.study.task_env import limit_threads as _limit_threads

#: the bounds of the samples' Lanczos estimates are raised by this factor before the step
#: is bounded by them (Lanczos approaches lambda_max from below)
BOUND_MARGIN = 1.02


def task_friction_moduli(packing_file: str, kt: float, etat: float, out: str,
                         threads: int | None = None) -> dict:
    """Moduli with rotations, spectral bounds and omega_r of one packing (skipped if done)."""
    if Path(out).exists():
        return json.loads(Path(out).read_text())
    _limit_threads(threads)
    from granular_sound.dynamics.rotations import (
        rotational_bounds,
        rotational_carried_frequency,
    )
    from granular_sound.io.loading import load_packing
    from granular_sound.operators.frictional import build_rotational_operator
    from granular_sound.statics.elasticity import moduli

    packing, state = load_packing(packing_file, allow_relax=False)
    m = moduli(packing, state, kt=kt)
    m = {k: (float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v)
         for k, v in m.items()}
    rop = build_rotational_operator(packing, state, reorder=True)
    r0 = packing.positions[rop.op.active]
    b = rotational_bounds(rop, 1.0, kt, etat, positions=r0)
    spin = np.zeros((rop.n, 3, 1))
    spin[:, 2, 0] = 1.0
    m.update(kt=float(kt), etat=float(etat), lambda_max=float(b.lambda_max),
             beta_max_unit=float(b.beta_max),
             omega_r=rotational_carried_frequency(rop, kt, spin) if kt > 0 else 0.0)
    with atomic_path(out) as tmp:
        tmp.write_text(json.dumps(m, indent=1))
    return m


def frictional_block_steps(cfg: dict, fmods: list[dict], eps: float, k_index: int, lx: float,
                           part: str) -> tuple[float, float, int]:
    """(t_max, dt, sample_every) of a friction point's block, identical for every sample
    (see the module docstring); t_max is a whole number of record intervals."""
    from granular_sound.dynamics.simulation import accurate_verlet_timestep, stability_limit

    v_l = sum(m["v_l"] for m in fmods) / len(fmods)
    v_t = sum(m["v_t"] for m in fmods) / len(fmods)
    t_max, sample_dt = block_times(cfg, k_index, lx, v_l, v_t)
    lam = BOUND_MARGIN * max(m["lambda_max"] for m in fmods)
    beta = BOUND_MARGIN * eps * max(m["beta_max_unit"] for m in fmods)
    if part == "R":
        omega = max(m["omega_r"] for m in fmods)
        sample_dt = min(sample_dt, 2 * math.pi / omega / cfg["samples_per_period"])
        t_max = min(t_max, max(cfg["t_min"], cfg.get("rotational_periods", 60.0) * 2 * math.pi
                               / min(m["omega_r"] for m in fmods)))
    else:
        omega = v_l * 2 * math.pi * k_index / lx
    dt = accurate_verlet_timestep(stability_limit(lam, beta), omega, cfg["steps_per_period"])
    every = max(1, int(round(sample_dt / dt)))
    t_max = max(1, int(math.floor(t_max / (every * dt) * (1 + 1e-12)))) * (every * dt)
    return t_max, dt, every


def task_frictional_simulate(packing_file: str, fmods: list[dict], kt: float, etat: float,
                             eps: float, k_index: int, part: str, cfg: dict, out: str,
                             threads: int | None = None) -> str:
    """One block of a friction point: L and T waves (part "LT") or R waves (part "R") along
    every direction of ``cfg["dirs"]`` (skipped if done; resumes from its checkpoint)."""
    if finished(out):
        return out
    _limit_threads(threads)
    from granular_sound.dynamics.rotations import simulate_frictional
    from granular_sound.io.loading import load_packing

    with no_worker_client():
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        packing, state = load_packing(packing_file, allow_relax=False)
        t_max, dt, every = frictional_block_steps(cfg, fmods, eps, k_index, packing.box.lx,
                                                  part)
        pols = ["R"] if part == "R" else [p for p in cfg["pols"] if p != "R"]
        modes = [(k_index, pol, d) for pol in pols for d in cfg["dirs"]]
        ckpt = str(out) + ".ckpt"
        simulate_frictional(packing, state, eps, modes, t_max, kt, etat, dt=dt,
                            sample_every=every, amplitude=cfg["amplitude"],
                            fixed_positions=cfg["fixed_positions"], out=out, checkpoint=ckpt,
                            resume=True, packing_path=packing_file,
                            backend=cfg.get("backend", "numba"))
    return out


def task_dos(packing_file: str, kt: float, out: str, threads: int | None = None) -> str:
    """The density of states with rotations (k_t/k_n = kt > 0; kt = 0: without rotations)
    of one packing, as ``granular-sound dos`` writes it (skipped if done)."""
    if Path(out).exists():
        return out
    _limit_threads(threads)
    from granular_sound.io.loading import load_packing
    from granular_sound.statics.dos import dos, write_csv

    packing, state = load_packing(packing_file, allow_relax=False)
    res = dos(packing, state, kt=kt if kt > 0 else None)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    write_csv(out, res, {"packing": str(Path(packing_file).name)})
    return out


def friction_task_list(cfg, root: Path) -> list[tuple]:
    """The tasks of the friction points with rotations (the point [0, 0] runs the
    frictionless tasks of ``study.tasks``), and the densities of states."""
    from granular_sound.study.layout import dos_path, friction_path, frictional_run_path

    c = cfg.to_dict()
    tasks = []
    parts = ["LT"] if "R" not in cfg.pols else ["LT", "R"]
    kts = []
    for kt, etat in cfg.friction_points():
        if (kt, etat) == (0.0, 0.0):
            continue
        name = f"{kt:g}-{etat:g}"
        fkeys = [f"fmod-{name}-{s}" for s in range(cfg.samples)]
        for s in range(cfg.samples):
            tasks.append((fkeys[s], task_friction_moduli,
                          (f"pack-{s}", kt, etat, str(friction_path(root, s, kt, etat))),
                          (f"pack-{s}",)))
        for s in range(cfg.samples):
            for eps in cfg.eps:
                for part in parts:
                    if part == "R" and kt == 0:
                        continue  # no tangential spring: a spin only relaxes, no R wave
                    if part == "LT" and not [p for p in cfg.pols if p != "R"]:
                        continue
                    for k in cfg.k_indices:
                        tasks.append((f"fsim-{name}-{s}-{eps:g}-{k}-{part}",
                                      task_frictional_simulate,
                                      (f"pack-{s}", fkeys, kt, etat, eps, k, part, c,
                                       str(frictional_run_path(root, s, kt, etat, eps, k,
                                                               part))),
                                      (f"pack-{s}", *fkeys)))
        if kt > 0 and kt not in kts:
            kts.append(kt)
    if (0.0, 0.0) in cfg.friction_points():
        kts.append(0.0)
    for kt in kts:
        tasks.append((f"dos-{kt:g}", task_dos, ("pack-0", kt, str(dos_path(root, kt))),
                      ("pack-0",)))
    return tasks
