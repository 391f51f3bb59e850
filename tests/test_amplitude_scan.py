"""Amplitude scans with error bars (analysis.amplitude_scan, ``granular-sound amplitude-scan``):
the mean and standard error over (packing, direction) runs, a two-packing scan on tiny
packings, and bad input refused before any run."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from granular_sound.analysis.amplitude_scan import (
    TABLE_COLUMNS,
    AmplitudeScan,
    aggregate,
    amplitude_scan,
    departure_amplitude,
    mean_stderr,
)
from granular_sound.cli.main import main as cli_main
from granular_sound.errors import InputError
from granular_sound.io.formats import save_packing
from granular_sound.jamming.packing import make_packing
from granular_sound.version import __version__


# ----------------------------------------------------------------- statistics by hand
def test_mean_stderr_by_hand():
    v = np.array([[1.0, 2.0, 4.0], [math.nan, 3.0, 5.0], [7.0, math.nan, math.nan],
                  [math.nan] * 3])
    mean, se, n = mean_stderr(v)
    m0 = 7.0 / 3.0
    s0 = math.sqrt(((1 - m0) ** 2 + (2 - m0) ** 2 + (4 - m0) ** 2) / 2) / math.sqrt(3)
    assert mean[0] == pytest.approx(m0, rel=1e-14) and se[0] == pytest.approx(s0, rel=1e-14)
    assert mean[1] == 4.0 and se[1] == pytest.approx(1.0, rel=1e-14)  # sqrt(2/1)/sqrt(2)
    assert mean[2] == 7.0 and math.isnan(se[2])  # one run: no standard error
    assert math.isnan(mean[3]) and math.isnan(se[3])
    assert n.tolist() == [3, 2, 1, 0]


def test_aggregate_relative_changes_by_hand():
    amps = [1e-4, 1e-3]
    om_l = [[1.0, 2.0], [1.0, 2.0]]
    om_n = [[1.01, 1.96], [1.1, 2.4]]          # changes +0.01, -0.02 | +0.1, +0.2
    ga_l = [[0.1, 0.2], [0.1, 0.2]]
    ga_n = [[0.1, 0.2], [0.13, math.nan]]      # 0, 0 | +0.3, failed fit
    frac = [[0.0, 0.002], [0.01, 0.03]]
    s = aggregate(amps, om_l, om_n, ga_l, ga_n, frac, [[1, 1], [1, 0]], [100, 120])
    assert s["omega_change"] == pytest.approx([-0.005, 0.15], rel=1e-12)
    # std of (0.01, -0.02) with ddof 1 = 0.03/sqrt(2); over sqrt(2) runs: 0.015
    assert s["omega_change_stderr"] == pytest.approx([0.015, 0.05], rel=1e-12)
    assert s["omega_departure"] == pytest.approx([0.005, 0.15], rel=1e-12)
    assert s["omega_linear"] == pytest.approx([1.5, 1.5]) and \
        s["omega_nonlinear"] == pytest.approx([1.485, 1.75])
    assert s["gamma_change"][0] == 0.0 and s["gamma_change_stderr"][0] == 0.0
    assert s["gamma_change"][1] == pytest.approx(0.3) and math.isnan(s["gamma_change_stderr"][1])
    assert s["changed_fraction"] == pytest.approx([0.001, 0.02])
    assert s["changed_fraction_stderr"] == pytest.approx([0.001, 0.01])
    assert s["n_runs"].tolist() == [2, 1] and s["fits_ok"].tolist() == [1, 0]
    assert s["contacts_initial"].tolist() == [110.0, 110.0]
    assert set(s) == set(TABLE_COLUMNS)


def test_departures_come_from_the_mean_curve():
    amps = np.array([1e-5, 1e-4, 1e-3])
    lin = np.ones((3, 2))
    om_n = 1 + np.array([[1e-4, 3e-4], [4e-3, 8e-3], [0.05, 0.25]])
    scan = AmplitudeScan(amps, [(0, "x"), (1, "x")], lin, om_n, lin, lin,
                         np.ones((3, 2), bool), np.zeros((3, 2)), np.array([10, 10]),
                         [{"path": "a.h5", "t_max": 1.0}, {"path": "b.h5", "t_max": 1.0}],
                         {"k_index": 1, "pol": "T", "eps": 0.2, "directions": ["x"]})
    d = scan.departures()
    mean_curve = scan.summary()["omega_departure"]
    assert mean_curve == pytest.approx([2e-4, 6e-3, 0.15], rel=1e-9)
    for level in (0.01, 0.1):
        assert d[("omega", level)] == departure_amplitude(amps, mean_curve, level)
        assert d[("omega", level)][1] == "interpolated"
    assert d[("gamma", 0.01)] == (None, "not reached")
    rows = scan.rows()
    assert [r["n_runs"] for r in rows] == [2, 2, 2] and rows[0]["contacts_initial"] == 10


# ----------------------------------------------------------------- a scan on tiny packings
@pytest.fixture(scope="module")
def two_packings(packing256, tmp_path_factory):
    folder = tmp_path_factory.mktemp("packings")
    paths = [folder / "p0.h5", folder / "p1.h5"]
    save_packing(paths[0], packing256[0])
    save_packing(paths[1], make_packing(256, seed=12))
    return paths


SCAN = ["--k-index", "1", "--pol", "L", "--eps", "0.2", "--t-max", "60", "--no-progress"]


def test_two_packing_scan_has_error_bars(two_packings, tmp_path, capsys):
    out_dir = tmp_path / "scan"
    args = ["amplitude-scan", *map(str, two_packings), *SCAN, "--dir", "x,y",
            "--amplitudes", "3e-3", "--out-dir", str(out_dir)]
    assert cli_main(args) == 0
    text = capsys.readouterr().out
    assert "4 runs" in text and "departs by 1 %" in text and "departs by 10 %" in text
    with open(out_dir / "amplitude_scan.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == list(TABLE_COLUMNS) and len(rows) == 1
    r = {k: float(v) for k, v in rows[0].items()}
    assert r["n_runs"] == 4 and r["amplitude"] == 3e-3
    for key in ("omega_change_stderr", "gamma_change_stderr", "changed_fraction_stderr"):
        assert math.isfinite(r[key]) and r[key] > 0
    assert r["omega_departure"] == pytest.approx(abs(r["omega_change"]))
    assert r["changed_fraction"] > 0
    # each packing's runs in its own folder; each direction fitted on its own
    assert [len(list((out_dir / p).glob("*.nc"))) for p in ("p0", "p1")] == [2, 2]
    meta = json.loads((out_dir / "amplitude_scan.json").read_text())
    assert meta["version"] == __version__
    assert [p["path"] for p in meta["packings"]] == [str(p) for p in two_packings]
    assert meta["parameters"]["directions"] == ["x", "y"] and meta["parameters"]["eps"] == 0.2
    assert [(r["packing"], r["direction"]) for r in meta["runs"]] == \
        [(str(p), d) for p in two_packings for d in ("x", "y")]
    assert meta["command"].startswith("granular-sound amplitude-scan ")
    x, y = meta["runs"][0], meta["runs"][1]
    assert x["omega_linear"][0] != y["omega_linear"][0]  # not one averaged VAF
    assert (out_dir / "amplitude_scan.png").stat().st_size > 0
    # the Python API reuses the complete runs and gives the same table
    scan = amplitude_scan(two_packings, 1, "L", 0.2, ["x", "y"], [3e-3], t_max=60.0,
                          out_dir=out_dir, progress=False)
    assert scan.omega_change.shape == (1, 4) and scan.runs[1] == (0, "y")
    assert scan.rows()[0]["omega_change"] == pytest.approx(r["omega_change"], rel=1e-12)
    assert scan.omega_change[0].mean() == pytest.approx(r["omega_change"], rel=1e-12)
    # an existing table is refused before any work
    assert cli_main(args) == 2
    assert "--overwrite" in capsys.readouterr().err


@pytest.mark.parametrize("amps", ["0", "1e-3,-1e-4", "1e-3,nan"])
def test_bad_amplitudes_refused_before_any_run(two_packings, tmp_path, capsys, amps):
    out_dir = tmp_path / "scan"
    args = ["amplitude-scan", *map(str, two_packings), *SCAN, "--amplitudes", amps,
            "--out-dir", str(out_dir)]
    assert cli_main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --amplitudes")
    assert not out_dir.exists()
    with pytest.raises(InputError, match="amplitude"):
        amplitude_scan(two_packings, 1, "L", 0.2, ["x"], [float(a) for a in amps.split(",")],
                       out_dir=out_dir)
    assert not out_dir.exists()


def test_missing_packing_refused_before_any_run(two_packings, tmp_path, capsys):
    out_dir = tmp_path / "scan"
    missing = tmp_path / "nowhere.h5"
    args = ["amplitude-scan", str(two_packings[0]), str(missing), *SCAN,
            "--amplitudes", "1e-3", "--out-dir", str(out_dir)]
    assert cli_main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "nowhere.h5" in err[0]
    assert not out_dir.exists()
    with pytest.raises(InputError, match="does not exist"):
        amplitude_scan([two_packings[0], missing], 1, "L", 0.2, ["x"], [1e-3], out_dir=out_dir)
    with pytest.raises(InputError, match="given twice"):
        amplitude_scan([two_packings[0], two_packings[0]], 1, "L", 0.2, ["x"], [1e-3],
                       out_dir=out_dir)
    assert not out_dir.exists()
