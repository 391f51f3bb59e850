"""Shared fixtures: small packings made once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest

from granular_sound.packing import analyse, make_packing

REF1024 = Path(__file__).resolve().parents[2] / "shared" / "data" / "ref1024"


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
    if not (REF1024 / "packing.xyz").is_file():
        pytest.skip(f"reference data not found at {REF1024}")
    return REF1024
