"""granular-sound: sound damping in jammed frictionless granular packings.

Implements the numerical study of Saitoh & Mizuno, "Sound damping in frictionless
granular materials: the interplay between configurational disorder and inelasticity".
Units throughout: mean diameter d0 = 1, mass m = 1, stiffness k_n = 1, t0 = sqrt(m/k_n) = 1.

The pipeline, stage by stage (each name is importable from ``granular_sound``)::

    packing = make_packing(4096, seed=0)            # jamming: FIRE to max |F|/m < 1e-9
    state = analyse(packing)                        # contacts, rattlers, pressure
    mats = build_matrices(packing, state, eta=0.2)  # operators: sparse D and B
    speeds = moduli(packing, state)                 # statics: v_L(0), v_T(0)
    run = simulate(packing, state, eps=0.2, modes=[Mode(1, "L", "x")], t_max=200)
    ds, summary = analyze_runs(["run.nc"])          # analysis: VAFs, spectra, fits
    reproduce(preset("tiny"), "study")              # the whole study and its figures

The names are loaded on first use, so ``import granular_sound`` stays cheap.
"""

from __future__ import annotations

import importlib

from granular_sound.version import __version__

# public name -> the module that defines it
_API = {
    # geometry and jamming
    "Box": "granular_sound.geometry.box",
    "Packing": "granular_sound.jamming.packing",
    "PackingState": "granular_sound.jamming.packing",
    "make_packing": "granular_sound.jamming.packing",
    "analyse": "granular_sound.jamming.packing",
    "relax": "granular_sound.jamming.packing",
    "FireParams": "granular_sound.jamming.fire_driver",
    "fire_minimize": "granular_sound.jamming.fire",
    "triangular_crystal": "granular_sound.jamming.crystal",
    "crystal_mode": "granular_sound.jamming.crystal",
    # files
    "load_packing": "granular_sound.io.loading",
    "load_configuration": "granular_sound.io.formats",
    "save_packing": "granular_sound.io.formats",
    "write_gsd": "granular_sound.io.formats",
    "write_xyz": "granular_sound.io.formats",
    # operators and statics
    "ContactOperator": "granular_sound.operators.contact_operator",
    "build_operator": "granular_sound.operators.contact_operator",
    "Matrices": "granular_sound.operators.matrices",
    "build_matrices": "granular_sound.operators.matrices",
    "hessian_matrix": "granular_sound.operators.matrices",
    "damping_matrix": "granular_sound.operators.matrices",
    "save_matrices": "granular_sound.operators.matrices",
    "load_matrices": "granular_sound.operators.matrices",
    "moduli": "granular_sound.statics.elasticity",
    "dos": "granular_sound.statics.dos",
    "DensityOfStates": "granular_sound.statics.dos",
    # dynamics
    "Mode": "granular_sound.dynamics.waves",
    "mode_product": "granular_sound.dynamics.waves",
    "simulate": "granular_sound.dynamics.simulation",
    "open_run": "granular_sound.dynamics.simulation",
    "default_timestep": "granular_sound.dynamics.simulation",
    "get_backend": "granular_sound.dynamics.backends",
    # analysis
    "analyze_runs": "granular_sound.analysis.dataset",
    "ensemble_vaf": "granular_sound.analysis.correlations",
    "power_spectrum": "granular_sound.analysis.correlations",
    "fit_vaf": "granular_sound.analysis.fitting",
    "ioffe_regel": "granular_sound.analysis.fitting",
    # study
    "StudyConfig": "granular_sound.study.config",
    "preset": "granular_sound.study.config",
    "reproduce": "granular_sound.study.tasks",
    # errors
    "GranularSoundError": "granular_sound.errors",
    "InputError": "granular_sound.errors",
    "ComputationError": "granular_sound.errors",
    "MinimizationFailed": "granular_sound.errors",
    "IntegrationDiverged": "granular_sound.errors",
}

__all__ = ["__version__", *_API]


def __getattr__(name: str):
    try:
        module = _API[name]
    except KeyError:
        raise AttributeError(f"module 'granular_sound' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
