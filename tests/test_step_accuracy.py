"""The steps chosen by accuracy against velocity Verlet at a tenth of the older step.

Each integrator at the study's step of a block (``study.tasks.block_steps``: Verlet at 120
steps per L period bounded by 0.4 of its stability limit, Crank-Nicolson at
``implicit.STEPS_PER_PERIOD``) is run beside Verlet at dt = 0.00707 (a tenth of the older
rule's 0.0707) on the same record grid; after the analysis' exact integrator map (Verlet:
the fitted pole; Crank-Nicolson: the VAF, pole by pole) the fitted Omega must agree within
1e-4 and Gamma within 1e-3 (relative, both fit models), the VAFs within 5e-3 over the
fit window (the reference's, paper model). At eps = 0
the Crank-Nicolson VAF keeps the undamped part of the wave's weight above Omega dt = 2,
which the scheme carries at compressed frequencies near its Nyquist frequency and the map
leaves as recorded (docs/PHYSICS.md): there the curves are held to 5e-2, the fits to the
same limits as everywhere. The same check on N = 65536 (three lowest wave indices and one
near k = 0.3, eps in {0, 0.2, 1}; Crank-Nicolson only where the study may take it, eps >
0: ``implicit.MIN_DECAY``) runs under the ``validate`` marker.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from granular_sound.analysis.dataset import analyze_runs
from granular_sound.dynamics.simulation import simulate
from granular_sound.dynamics.waves import Mode
from granular_sound.study.config import preset
from granular_sound.study.tasks import block_steps

V_L, V_T = 0.9, 0.3  # d0/t0, for t_max and the record interval (as the study's moduli)
FINE_DT = 0.00707


def _block_runs(packing, state, eps, k_index, integrator, folder):
    """(run file at the study's step, run file of fine Verlet on the same record grid)."""
    cfg = preset("small").to_dict()
    cfg.update(n=packing.n, integrator=integrator)
    k = 2 * math.pi * k_index / packing.box.lx
    t_max = min(max(cfg["periods"] * 2 * math.pi / (V_T * k), cfg["t_min"]), cfg["t_cap"])
    sample_dt = min(2 * math.pi / (V_L * k) / cfg["samples_per_period"], 1.0)
    dt, every, chosen = block_steps(cfg, eps, t_max, sample_dt, packing.box.lx / (V_L * k_index))
    assert chosen == integrator
    interval = dt * every
    t_max = math.floor(t_max / interval) * interval
    modes = [Mode(k_index, pol, "x") for pol in ("L", "T")]
    out = folder / f"{integrator}_{eps}_{k_index}.nc"
    simulate(packing, state, eps=eps, modes=modes, t_max=t_max, dt=dt, sample_every=every,
             out=out, progress=False, integrator=integrator)
    m = max(1, math.ceil(interval / FINE_DT))
    ref = folder / f"fine_{integrator}_{eps}_{k_index}.nc"
    simulate(packing, state, eps=eps, modes=modes, t_max=t_max, dt=interval / m,
             sample_every=m, out=ref, progress=False)
    return out, ref


def _compare(run, ref, integrator):
    """Largest relative differences of the mapped fits, and of the VAFs over the fit window
    (Crank-Nicolson's mapped by ``integrator_map.unmap_vaf``, as its fits are)."""
    from granular_sound.analysis.integrator_map import unmap_vaf

    worst = {}
    how = "pencil" if integrator == "crank-nicolson" else "exact"
    for model in ("paper", "dho"):
        a, _ = analyze_runs([run], model=model)
        b, _ = analyze_runs([ref], model=model)
        assert (a["fit_map"].values == how).all() and (b["fit_map"].values == "exact").all()
        for name in ("fit_omega", "fit_gamma"):
            x, y = a[name].values.ravel(), b[name].values.ravel()
            assert np.isfinite(x).all() and np.isfinite(y).all()
            worst[f"{model} {name}"] = float(np.max(np.abs(x / y - 1)))
        if model == "paper":
            h = _run_dt(run)
            t = a["time"].values
            diff = 0.0
            for pol in a["pol"].values:
                c = a["vaf"].sel(pol=pol).values.ravel()
                if integrator == "crank-nicolson":
                    c = unmap_vaf(t, c, h)
                c_ref = b["vaf"].sel(pol=pol).values.ravel()
                lo = float(b["fit_t_min"].sel(pol=pol).values.ravel()[0])
                hi = float(b["fit_t_max"].sel(pol=pol).values.ravel()[0])
                window = (t >= lo - 1e-9) & (t <= hi + 1e-9)
                diff = max(diff, float(np.max(np.abs(c - c_ref)[window])))
            worst["vaf"] = diff
    return worst


def _run_dt(path):
    from granular_sound.dynamics.simulation import open_run

    return float(open_run(path).attrs["dt"])


def _check(worst, integrator, eps):
    """Fits: Omega 1e-4, Gamma 1e-3 relative. VAFs: 5e-3 absolute; 5e-2 for Crank-Nicolson
    at eps = 0 (the module docstring)."""
    for key, value in worst.items():
        if key == "vaf":
            limit = 5e-2 if integrator == "crank-nicolson" and eps == 0 else 5e-3
        else:
            limit = 1e-4 if "omega" in key else 1e-3
        assert value < limit, (key, value, worst)


@pytest.mark.parametrize("integrator", ["verlet", "crank-nicolson"])
@pytest.mark.parametrize("eps", [0.0, 0.2])
def test_study_steps_match_fine_verlet(packing1024, tmp_path, integrator, eps):
    p, st = packing1024
    run, ref = _block_runs(p, st, eps, 2, integrator, tmp_path)
    _check(_compare(run, ref, integrator), integrator, eps)


@pytest.mark.validate
@pytest.mark.parametrize("integrator", ["verlet", "crank-nicolson"])
@pytest.mark.parametrize("eps", [0.0, 0.2, 1.0])
def test_study_steps_match_fine_verlet_at_65536_validate(tmp_path, integrator, eps):
    from granular_sound.jamming.packing import analyse, make_packing

    if integrator == "crank-nicolson" and eps == 0:
        # at eps = 0, n = 2 Crank-Nicolson misses the Gamma goal (1.2e-3): the study
        # takes Verlet there (``implicit.MIN_DECAY``, BENCHMARKS.md 4c)
        pytest.skip("at eps = 0 the study's path is Verlet")

    p = make_packing(65536, seed=0)
    st = analyse(p)
    top = round(0.3 * p.box.lx / (2 * math.pi))
    for k_index in (1, 2, 3, top):
        run, ref = _block_runs(p, st, eps, k_index, integrator, tmp_path)
        _check(_compare(run, ref, integrator), integrator, eps)
