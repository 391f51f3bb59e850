"""Shared fixtures: small packings made once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest

from granular_sound.jamming.packing import analyse, make_packing

REF1024 = Path(__file__).resolve().parent / "data" / "ref1024"


@pytest.fixture(scope="session")
def packing256():
    p = make_packing(256, seed=11)
    return p, analyse(p)


@pytest.fixture(scope="session")
def packing1024():
    p = make_packing(1024, seed=0)
    return p, analyse(p)


@pytest.fixture(scope="session")
def ref1024_dir():
    """The regression data of tests/data/ref1024 (an independent code's exact answers)."""
    assert (REF1024 / "packing.xyz").is_file(), f"regression data missing: {REF1024}"
    return REF1024
