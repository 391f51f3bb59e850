"""Where a study keeps its files, relative to its folder (the study's root).

    config.toml                    the configuration the study ran with
    samples/s{s}/packing.h5        the jammed packing of sample s
    samples/s{s}/moduli.json       its elastic moduli and continuum sound speeds
    runs/s{s}/eps{eps}_k{k}.nc     the run of sample s, inelasticity eps, wave index k
    fig1/run.nc                    the single run behind Fig. 1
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
