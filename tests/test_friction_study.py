"""A study with friction points: its configuration, its tasks and time grids, the exact spin
frequency of its moduli task, and a small study end to end whose report carries the numbers
of its analyses."""

import json
import math
import re

import numpy as np
import pytest
import xarray as xr

from granular_sound.errors import InputError
from granular_sound.jamming.crystal import triangular_crystal
from granular_sound.jamming.packing import analyse
from granular_sound.study.config import StudyConfig, preset
from granular_sound.study.friction_tasks import (
    frictional_block_steps,
    task_friction_moduli,
)
from granular_sound.study.layout import (
    analysis_path,
    friction_path,
    frictional_run_path,
    run_path,
)
from granular_sound.study.tasks import reproduce, task_list


def _cfg(**kw):
    base = dict(n=128, samples=2, eps=[0.2], k_indices=[1, 3], pols=["L", "T", "R"],
                dirs=["x"], periods=2.0, t_min=20.0, t_cap=60.0, fig1=False,
                integrator="verlet", steps_per_period=30.0,
                friction=[[0.0, 0.0], [0.5, 0.5]])
    base.update(kw)
    return StudyConfig(**base)


# ---------------------------------------------------------------------- configuration
@pytest.mark.parametrize("friction, word", [
    ([[-0.5, 0.0]], ">= 0"), ([[float("nan"), 0.0]], ">= 0"), ([[0.5]], "pairs"),
    ([[0.5, 0.5], [0.5, 0.5]], "twice"), ([0.5, 0.5], "pairs"), ([[True, 0.0]], "pairs")])
def test_bad_friction_points_are_refused(friction, word):
    with pytest.raises(InputError, match=word):
        _cfg(friction=friction).validate(memory=False)


def test_rotational_waves_need_a_tangential_spring():
    with pytest.raises(InputError, match="tangential spring"):
        _cfg(friction=[[0.0, 0.0], [0.0, 0.5]]).validate(memory=False)
    with pytest.raises(InputError, match="tangential spring"):
        _cfg(friction=[]).validate(memory=False)
    _cfg(friction=[[0.0, 0.5]], pols=["L", "T"]).validate(memory=False)
    # R alone: only where no frictionless point needs L or T
    _cfg(friction=[[0.5, 0.5]], pols=["R"]).validate(memory=False)
    with pytest.raises(InputError, match="only L and T"):
        _cfg(friction=[[0.0, 0.0], [0.5, 0.5]], pols=["R"]).validate(memory=False)


@pytest.mark.parametrize("kw, word", [(dict(nonlinear=True), "nonlinear"),
                                      (dict(integrator="crank-nicolson"), "integrator")])
def test_friction_refuses_what_rotations_do_not_run(kw, word):
    with pytest.raises(InputError, match=word):
        _cfg(**kw).validate(memory=False)


def test_legacy_scalars_and_toml_round_trip(tmp_path):
    assert StudyConfig.from_dict({"kt": 0, "etat": 0}).friction == []
    assert StudyConfig.from_dict({"kt": 0.5, "etat": 0.25, "pols": ["L", "T"]}).friction \
        == [[0.5, 0.25]]
    with pytest.raises(InputError, match="not together"):
        StudyConfig.from_dict({"kt": 0.5, "friction": [[0.5, 0.0]]})
    cfg = preset("friction")
    path = tmp_path / "c.toml"
    path.write_text(cfg.to_toml())
    assert StudyConfig.from_toml(path).to_dict() == cfg.to_dict()
    assert cfg.validate() is cfg


# ------------------------------------------------------------------------------ tasks
def test_task_list_of_a_friction_study(tmp_path):
    cfg = _cfg(friction=[[0.0, 0.0], [0.5, 0.5], [0.0, 0.5]], pols=["L", "T", "R"])
    keys = [t[0] for t in task_list(cfg, tmp_path)]
    n_k, n_s = len(cfg.k_indices), cfg.samples
    assert sum(k.startswith("sim-") for k in keys) == n_s * n_k  # the [0, 0] reference
    # LT blocks for both rotating points, R blocks only where k_t > 0
    assert sum(k.startswith("fsim-0.5-0.5-") for k in keys) == 2 * n_s * n_k
    assert sum(k.startswith("fsim-0-0.5-") for k in keys) == n_s * n_k
    assert not any(k.startswith("fsim-0-0.5-") and k.endswith("-R") for k in keys)
    assert sum(k.startswith("fmod-") for k in keys) == 2 * n_s
    assert sorted(k for k in keys if k.startswith("dos-")) == ["dos-0", "dos-0.5"]
    assert "fig1" not in keys
    # without the reference point, no frictionless task at all
    keys = [t[0] for t in task_list(_cfg(friction=[[0.5, 0.5]]), tmp_path)]
    assert not any(k.startswith(("sim-", "moduli-")) for k in keys)


def test_block_steps_share_one_grid_within_the_limits():
    from granular_sound.dynamics.simulation import stability_limit

    cfg = _cfg().to_dict()
    fmods = [dict(v_l=0.9, v_t=0.5, lambda_max=10.0, beta_max_unit=3.0, omega_r=3.0),
             dict(v_l=0.95, v_t=0.55, lambda_max=10.6, beta_max_unit=2.5, omega_r=3.2)]
    lim = stability_limit(1.02 * 10.6, 0.2 * 1.02 * 3.0)
    lx = 20.0
    for k, part in ((1, "LT"), (6, "LT"), (1, "R"), (6, "R")):
        t_max, dt, every = frictional_block_steps(cfg, fmods, 0.2, k, lx, part)
        t_max2, dt2, every2 = frictional_block_steps(cfg, fmods[::-1], 0.2, k, lx, part)
        assert (t_max, dt, every) == (t_max2, dt2, every2)  # the samples' order is moot
        assert dt <= 0.4 * lim * (1 + 1e-12)
        omega = 3.2 if part == "R" else 0.925 * 2 * math.pi * k / lx
        assert dt <= 2 * math.pi / omega / 30 * (1 + 1e-12)
        n = t_max / (every * dt)
        assert abs(n - round(n)) < 1e-9 and n >= 1
        if part == "R":  # ~samples_per_period records per period of the spin, or every step
            target = 2 * math.pi / 3.2 / cfg["samples_per_period"]
            assert every == max(1, round(target / dt)) and every * dt <= 1.5 * target + dt
            assert math.pi / (every * dt) > 4 * 3.2  # the Nyquist frequency well above it


def test_uniform_spin_frequency_of_the_crystal(tmp_path):
    """A uniform spin slips every contact by (l_i + l_j) theta: omega_r^2 = k_t sum_c
    (l_i + l_j)^2 / sum_i I_i, on the crystal the optical k = 0 value 12 k_t l^2 / I."""
    from granular_sound.io.formats import save_packing

    spacing, kt = 0.95, 0.7
    p = triangular_crystal(8, 8, spacing=spacing)
    path = tmp_path / "crystal.h5"
    save_packing(path, p, analyse(p))
    m = task_friction_moduli(str(path), kt, 0.5, str(tmp_path / "m.json"))
    inertia = 0.5**2 / 2
    assert abs(m["omega_r"] - math.sqrt(12 * kt * (spacing / 2) ** 2 / inertia)) < 1e-12
    assert m["kt"] == kt and m["etat"] == 0.5 and m["v_t"] > 0
    assert json.loads((tmp_path / "m.json").read_text()) == m


# ------------------------------------------------------------------- end to end (small)
@pytest.fixture(scope="module")
def small_study(tmp_path_factory):
    root = tmp_path_factory.mktemp("friction")
    cfg = _cfg()
    summary = reproduce(cfg, root, scheduler="synchronous", progress=False,
                        echo=lambda s: None)
    return cfg, root, summary


def test_friction_study_writes_its_files(small_study):
    cfg, root, summary = small_study
    for s in range(cfg.samples):
        assert friction_path(root, s, 0.5, 0.5).is_file()
        for k in cfg.k_indices:
            assert run_path(root, s, 0.2, k).is_file()
            for part in ("LT", "R"):
                assert frictional_run_path(root, s, 0.5, 0.5, 0.2, k, part).is_file()
    assert analysis_path(root).is_file() and analysis_path(root, 0.5, 0.5).is_file()
    for stem in ("dispersion_eps0.2", "phase_speed_eps0.2", "vaf_R_eps0.2", "ioffe_regel",
                 "dos"):
        assert (root / "figures" / f"{stem}.png").is_file()
    assert summary["friction"] == [[0.0, 0.0], [0.5, 0.5]]


def test_samples_share_the_time_grid_of_the_block_rule(small_study):
    cfg, root, _ = small_study
    fmods = [json.loads(friction_path(root, s, 0.5, 0.5).read_text())
             for s in range(cfg.samples)]
    for part in ("LT", "R"):
        t_max, dt, every = frictional_block_steps(cfg.to_dict(), fmods, 0.2, 1,
                                                  _box(root), part)
        grids = []
        for s in range(cfg.samples):
            with xr.open_dataset(frictional_run_path(root, s, 0.5, 0.5, 0.2, 1, part),
                                 engine="h5netcdf") as run:
                assert float(run.attrs["dt"]) == dt
                assert int(run.attrs["sample_every"]) == every
                grids.append(np.asarray(run["time"].values))
        assert np.array_equal(grids[0], grids[1])
        assert abs(grids[0][-1] - t_max) < 1e-9


def _box(root) -> float:
    from granular_sound.io.formats import load_configuration
    from granular_sound.study.layout import packing_path

    return load_configuration(packing_path(root, 0)).box.lx


def test_report_carries_the_numbers_of_the_analyses(small_study):
    cfg, root, summary = small_study
    text = (root / "report.md").read_text()
    with xr.open_dataset(analysis_path(root, 0.5, 0.5), engine="h5netcdf") as ds:
        pols = [str(p) for p in ds["pol"].values]
        assert pols == ["L", "R", "T"] or set(pols) == {"L", "T", "R"}
        ir = pols.index("R")
        omega_r = float(ds["fit_omega"].values[0, ir, 0])
        ok = bool(ds["fit_ok"].values[0, ir, 0])
    rows = [r for r in summary["statements"]["rotational"] if r.get("fits")]
    assert ok and rows and rows[0]["omega_a"] == omega_r
    assert f"{omega_r:.4g}" in text
    # the rotational branch sits far above the transverse one at the smallest k
    assert rows[0]["ratio_to_t"] > 3
    # the R spectrum is optical: its frequency at k_min is near the uniform spin's
    spin = np.mean([json.loads(friction_path(root, s, 0.5, 0.5).read_text())["omega_r"]
                    for s in range(cfg.samples)])
    assert 0.7 * spin < omega_r < 1.3 * spin
    for r in summary["statements"]["speed_vs_eps"] + summary["statements"]["speed_vs_etat"]:
        assert re.search(re.escape(f"{r['v_a']:.4g}"), text)


def test_rerun_of_a_friction_study_recomputes_nothing(small_study):
    cfg, root, _ = small_study
    run = frictional_run_path(root, 0, 0.5, 0.5, 0.2, 1, "R")
    before = run.stat().st_mtime_ns
    reproduce(cfg, root, scheduler="synchronous", progress=False, echo=lambda s: None)
    assert run.stat().st_mtime_ns == before


# ------------------------------------------------------- the report's rules, by hand
def _synthetic(kt, etat, omega, gamma, err=1e-3, ok=True, eps=(0.2,), pols=("L", "R", "T"),
               k=(0.1, 0.5, 2.0)):
    """A minimal analysis Dataset: fit_omega[pol] = omega[pol](k) for every eps."""
    from granular_sound.study.friction_figures import FrictionPoint

    ne, npol = len(eps), len(pols)
    om = np.array([[omega[p](np.asarray(k)) for p in pols]] * ne)
    ga = np.array([[gamma[p](np.asarray(k)) for p in pols]] * ne)
    ds = xr.Dataset(
        {"fit_omega": (("eps", "pol", "k"), om), "fit_gamma": (("eps", "pol", "k"), ga),
         "fit_omega_err": (("eps", "pol", "k"), np.full(om.shape, err)),
         "fit_gamma_err": (("eps", "pol", "k"), np.full(om.shape, err)),
         "fit_ok": (("eps", "pol", "k"), np.full(om.shape, ok)),
         "fit_reason": (("eps", "pol", "k"), np.full(om.shape, "overdamped" if not ok else "")),
         "ir_ratio": (("eps", "pol", "k"), np.pi * ga / om),
         "k_ir": (("eps", "pol"), np.full((ne, npol), np.nan)),
         "omega_ir": (("eps", "pol"), np.full((ne, npol), np.nan)),
         "ir_bracketed": (("eps", "pol"), np.zeros((ne, npol), bool))},
        coords={"eps": list(eps), "pol": list(pols), "k": list(k)})
    return FrictionPoint(kt, etat, ds, {"v_l": 1.0, "v_t": 0.5, "omega_r": 3.0})


def test_report_rules_on_synthetic_fits():
    from granular_sound.jamming.crystal import crystal_branches
    from granular_sound.study import friction_report as R

    def lin(v):
        return lambda k: v * k

    def const(c):
        return lambda k: np.full_like(k, c)

    def rot(k):
        return 3.0 - 0.5 * k  # falls by 1/3 from k = 0.1 to 2.0

    base = dict(omega={"L": lin(1.0), "T": lin(0.5), "R": rot},
                gamma={"L": const(0.01), "T": const(0.01), "R": const(0.1)})
    a = _synthetic(0.5, 0.0, **base, err=1e-4)
    # the same speeds within 1 %: agree; a T wave 5 % faster (18 sigma): does not
    b = _synthetic(0.5, 1.0, omega={"L": lin(1.005), "T": lin(0.525), "R": rot},
                   gamma=base["gamma"], err=1e-4)
    rows = R._speed_pairs([a, b], [0.2], "etat")
    by_pol = {r["pol"]: r for r in rows}
    assert by_pol["L"]["agree"] and not by_pol["T"]["agree"]
    assert abs(by_pol["T"]["dv_rel"] - 0.05) < 1e-12
    assert abs(by_pol["T"]["sigma_rel"] - math.hypot(1e-4, 1e-4) / 0.1 / 0.5) < 1e-12
    # optical: Omega_R(k_min) = 2.95 against Omega_T = 0.05; its change, -1/3 of ...
    (r,) = [x for x in R._rotational([a], [0.2])]
    assert r["optical"] and abs(r["ratio_to_t"] - 2.95 / 0.05) < 1e-9
    assert abs(r["change"] - (2.0 / 2.95 - 1)) < 1e-12
    cr = [crystal_branches(np.array([kk, 0.0]), 0.5)[2] for kk in (0.1, 2.0)]
    assert abs(r["change_crystal"] - (cr[1] / cr[0] - 1)) < 1e-12
    assert r["unlike_crystal"] == (abs(r["change"] - r["change_crystal"]) > 3 * r["change_err"])
    # a crystal-like R branch is not "unlike the crystal"
    c = _synthetic(0.5, 0.0, omega={"L": lin(1.0), "T": lin(0.5),
                                    "R": lambda k: np.array([crystal_branches(
                                        np.array([x, 0.0]), 0.5)[2] for x in k])},
                   gamma=base["gamma"], err=1e-2)
    assert not R._rotational([c], [0.2])[0]["unlike_crystal"]
    # no R fit: the reason is reported; the dip depth is 1 - min v_T / v_T(0)
    d = _synthetic(0.5, 1.0, **base, ok=False)
    assert R._rotational([d], [0.2])[0] == {"point": d.label, "eps": 0.2, "fits": 0,
                                            "reason": "overdamped"}
    e = _synthetic(0.5, 0.0, omega={"L": lin(1.0), "T": lambda k: 0.5 * k * (1 - 0.04 *
                                                                              (k > 0.3)),
                                    "R": rot}, gamma=base["gamma"])
    (dip,) = R._dip_depths([e], [0.2])
    assert abs(dip["depth"] - 0.04) < 1e-12 and dip["n_modes"] == 3


def test_dos_share_above_the_frictionless_band():
    from granular_sound.study import friction_report as R

    w = np.linspace(0.0, 4.0, 401)
    g0 = np.where(w <= 2.0, 0.5, 0.0)  # frictionless band [0, 2]
    g1 = np.where(w <= 3.0, 1 / 3.0, 0.0)  # a third of the modes above 2
    rows = R._dos_rows([("frictionless", 0.0, w, g0), ("k_t", 0.5, w, g1)])
    assert len(rows) == 1 and abs(rows[0]["band_top_frictionless"] - 2.0) < 1e-12
    assert abs(rows[0]["share_above"] - 1 / 3) < 0.01
