"""Where a study keeps its files, relative to its folder (the study's root).

    config.toml                    the configuration the study ran with
    samples/s{s}/packing.h5        the jammed packing of sample s
    samples/s{s}/moduli.json       its elastic moduli and continuum sound speeds
    runs/s{s}/eps{eps}_k{k}.nc     the run of sample s, inelasticity eps, wave index k
    fig1/run.nc                    the single run behind Fig. 1

A study with friction points (k_t/k_n = kt, eta_t/eta_n = etat; ``point_name`` "kt{kt}_etat
{etat}") adds, for every point with rotations:

    samples/s{s}/{point}.json      moduli with rotations and the spectral bounds of sample s
    samples/s0/dos_kt{kt}.csv      the density of states with rotations (sample 0)
    runs/s{s}/{point}/eps{eps}_k{k}.nc     its L and T waves
    runs/s{s}/{point}/eps{eps}_k{k}_R.nc   its rotational waves
    analysis_{point}.nc            its analysis

the point [0, 0] (the frictionless reference) keeping the frictionless files above.
"""

from __future__ import annotations

from pathlib import Path

CONFIG_NAME = "config.toml"


def packing_path(root: Path, s: int) -> Path:
    return root / "samples" / f"s{s}" / "packing.h5"


def moduli_path(root: Path, s: int) -> Path:
    return root / "samples" / f"s{s}" / "moduli.json"


def run_path(root: Path, s: int, eps: float, k: int) -> Path:
    return root / "runs" / f"s{s}" / f"eps{eps:g}_k{k}.nc"


def fig1_path(root: Path) -> Path:
    return root / "fig1" / "run.nc"


def point_name(kt: float, etat: float) -> str:
    return f"kt{kt:g}_etat{etat:g}"


def friction_path(root: Path, s: int, kt: float, etat: float) -> Path:
    return root / "samples" / f"s{s}" / f"{point_name(kt, etat)}.json"


def dos_path(root: Path, kt: float) -> Path:
    return root / "samples" / "s0" / f"dos_kt{kt:g}.csv"


def frictional_run_path(root: Path, s: int, kt: float, etat: float, eps: float, k: int,
                        part: str) -> Path:
    """The run of one friction point's block: ``part`` "LT" (translational waves) or "R"."""
    tail = "" if part == "LT" else f"_{part}"
    return root / "runs" / f"s{s}" / point_name(kt, etat) / f"eps{eps:g}_k{k}{tail}.nc"


def analysis_path(root: Path, kt: float = 0.0, etat: float = 0.0) -> Path:
    if kt == 0 and etat == 0:
        return root / "analysis.nc"
    return root / f"analysis_{point_name(kt, etat)}.nc"
