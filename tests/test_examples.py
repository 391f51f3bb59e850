"""The examples in examples/ run and give physically sensible numbers at small N."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_quickstart(tmp_path, capsys):
    result = _load("quickstart").main(["--n", "256", "--t-max", "60", "--out", str(tmp_path)])
    assert (tmp_path / "run.nc").is_file()
    v_l, v_t = result["moduli"]["v_l"], result["moduli"]["v_t"]
    assert 0 < v_t < v_l < 2  # phi = 0.9: v_L(0) ~ 1, v_T(0) ~ 0.3 (d0/t0)
    modes = {(m["pol"], round(m["k"], 6)): m for m in result["modes"]}
    assert len(modes) == 4
    for (pol, k), m in modes.items():
        assert m["ok"], m
        assert m["gamma"] > 0  # eps = 0.2 damps every mode
        # the longest waves travel near the continuum speed (within 25 % at N = 256)
        v0 = v_l if pol == "L" else v_t
        assert math.isclose(m["omega"] / k, v0, rel_tol=0.25), (pol, k, m["omega"] / k, v0)
    assert "continuum limits" in capsys.readouterr().out
