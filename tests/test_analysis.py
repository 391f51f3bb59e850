"""Tests of granular_sound.analysis: run files -> one Dataset + JSON summary."""

import json
import math

import numpy as np
import pytest
import xarray as xr

from granular_sound.analysis.correlations import power_spectrum
from granular_sound.analysis.dataset import analyze_runs, read_run
from granular_sound.errors import InputError

LBOX = 20.0
DT, SAMPLE_EVERY = 0.05, 2
TIME = np.arange(0, 3001) * DT * SAMPLE_EVERY  # 0 .. 300 t0
V = {"L": 2.0, "T": 1.0}
K_IR_L = 0.8
B = {"L": V["L"] / (math.pi * K_IR_L), "T": 0.5 * V["T"] / (math.pi * 2 * math.pi * 4 / LBOX)}


def omega_gamma(pol, k):
    """Synthetic dispersion: Omega = v k, Gamma = b k^2, so pi Gamma/Omega = pi b k / v."""
    return V[pol] * k, B[pol] * k**2


def dho(t, omega, gamma):
    return np.exp(-gamma * t) * (np.cos(omega * t) - gamma / omega * np.sin(omega * t))


def make_modes(n_max=4, pols=("L", "T"), rng=None, noise=0.0, time=TIME):
    """Modes k = 2 pi n / L along x and y; u of the mode's polarisation is an exact DHO with
    a random complex amplitude, the other part a decoy oscillation at another frequency."""
    rng = rng or np.random.default_rng(0)
    modes = []
    for n in range(1, n_max + 1):
        k = 2 * math.pi * n / LBOX
        for direction in ("x", "y"):
            for pol in pols:
                om, ga = omega_gamma(pol, k)
                amp = rng.uniform(0.5, 2.0) * np.exp(1j * rng.uniform(0, 2 * math.pi))
                sig = amp * (dho(time, om, ga) + noise * rng.standard_normal(time.size))
                decoy = 0.3 * amp * np.cos(3.7 * time)
                modes.append(
                    {
                        "kx": k if direction == "x" else 0.0,
                        "ky": k if direction == "y" else 0.0,
                        "nx": n if direction == "x" else 0,
                        "ny": n if direction == "y" else 0,
                        "pol": pol,
                        "direction": direction,
                        "u_l": sig if pol == "L" else decoy,
                        "u_t": decoy if pol == "L" else sig,
                    }
                )
    return modes


def write_run(path, modes, *, eps=0.1, packing_id="p0", time=TIME, **attrs):
    """Write a synthetic run file in the format of docs/FORMATS.md."""
    n_mode = len(modes)
    col = {key: np.array([m[key] for m in modes]) for key in ("kx", "ky", "nx", "ny")}
    u_l = np.stack([m["u_l"] for m in modes])
    u_t = np.stack([m["u_t"] for m in modes])
    ds = xr.Dataset(
        {
            "kx": ("mode", col["kx"]),
            "ky": ("mode", col["ky"]),
            "k": ("mode", np.hypot(col["kx"], col["ky"])),
            "k_index_x": ("mode", col["nx"].astype(np.int64)),
            "k_index_y": ("mode", col["ny"].astype(np.int64)),
            "pol": ("mode", np.array([m["pol"] for m in modes], dtype=object)),
            "direction": ("mode", np.array([m["direction"] for m in modes], dtype=object)),
            "u_l_real": (("mode", "time"), u_l.real),
            "u_l_imag": (("mode", "time"), u_l.imag),
            "u_t_real": (("mode", "time"), u_t.real),
            "u_t_imag": (("mode", "time"), u_t.imag),
            "kinetic_energy": (("mode", "time"), 0.5 * np.abs(u_l) ** 2),
            "potential_energy": (("mode", "time"), np.zeros((n_mode, time.size))),
        },
        coords={"time": time, "mode": np.arange(n_mode, dtype=np.int64)},
    )
    ds.attrs = {
        "format": "granular-sound run",
        "format_version": 1,
        "version": "0.1.0",
        "eps": eps,
        "dt": DT,
        "sample_every": SAMPLE_EVERY,
        "t_max": float(time[-1]),
        "amplitude": 1e-3,
        "n": 512,
        "n_active": 500,
        "rattlers_excluded": 1,
        "n_rattlers": 12,
        "fixed_positions": 0,
        "lx": LBOX,
        "ly": LBOX,
        "packing": f"/data/{packing_id}.h5",
        "packing_id": packing_id,
        "packing_seed": 1,
        "integrator": "velocity-verlet",
        "backend": "numpy",
        "steps_done": int(time[-1] / DT),
        "complete": 1,
    }
    ds.attrs.update(attrs)
    ds.to_netcdf(path, engine="h5netcdf")
    return path


@pytest.fixture(scope="module")
def two_packings(tmp_path_factory):
    d = tmp_path_factory.mktemp("runs")
    return [
        write_run(d / "a.nc", make_modes(rng=np.random.default_rng(1)), packing_id="pa"),
        write_run(d / "b.nc", make_modes(rng=np.random.default_rng(2)), packing_id="pb"),
    ]


@pytest.fixture(scope="module")
def analysed(two_packings, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "analysis.nc"
    ds, summary = analyze_runs(two_packings, out=out, model="dho")
    return ds, summary, out


def test_dataset_dims_and_members(analysed):
    ds, _, _ = analysed
    assert dict(ds.sizes) == {
        "eps": 1,
        "pol": 2,
        "k": 4,
        "time": TIME.size,
        "omega": TIME.size // 2 + 1,
    }
    assert list(ds["pol"].values) == ["L", "T"]
    np.testing.assert_allclose(ds["k"], 2 * np.pi * np.arange(1, 5) / LBOX, rtol=1e-12)
    # 2 packings x 2 directions of k, x and y merged into one |k|
    assert np.all(ds["n_members"].values == 4)
    assert np.all(ds["n_samples"].values == 2)
    for name in ("vaf", "vaf_stderr"):
        assert ds[name].dims == ("eps", "pol", "k", "time")
    assert ds["spectrum"].dims == ("eps", "pol", "k", "omega")
    assert ds["k_ir"].dims == ("eps", "pol")
    assert ds.attrs["model"] == "dho"
    assert ds.attrs["nyquist"] == pytest.approx(math.pi / (DT * SAMPLE_EVERY))


def test_vaf_is_the_polarisation_part(analysed):
    ds, _, _ = analysed
    for pol in ("L", "T"):
        for k in ds["k"].values:
            om, ga = omega_gamma(pol, k)
            c = ds["vaf"].sel(pol=pol, k=k).isel(eps=0).values
            np.testing.assert_allclose(c, dho(TIME, om, ga), atol=1e-12)


def test_fits_recover_synthetic_dispersion(analysed):
    ds, _, _ = analysed
    assert bool(ds["fit_ok"].all())
    for pol in ("L", "T"):
        k = ds["k"].values
        om, ga = omega_gamma(pol, k)
        np.testing.assert_allclose(ds["fit_omega"].sel(pol=pol).isel(eps=0), om, rtol=1e-6)
        np.testing.assert_allclose(ds["fit_gamma"].sel(pol=pol).isel(eps=0), ga, rtol=1e-6)
        np.testing.assert_allclose(ds["phase_speed"].sel(pol=pol).isel(eps=0), V[pol], rtol=1e-6)
        np.testing.assert_allclose(
            ds["ir_ratio"].sel(pol=pol).isel(eps=0), np.pi * B[pol] * k / V[pol], rtol=1e-6
        )


def test_ioffe_regel_in_dataset(analysed):
    ds, _, _ = analysed
    L = ds.sel(pol="L").isel(eps=0)
    assert bool(L["ir_bracketed"])
    assert float(L["k_ir"]) == pytest.approx(K_IR_L, rel=1e-6)
    assert float(L["omega_ir"]) == pytest.approx(V["L"] * K_IR_L, rel=1e-6)
    k = ds["k"].values
    assert (float(L["ir_k_lo"]), float(L["ir_k_hi"])) == pytest.approx((k[1], k[2]))
    T_ = ds.sel(pol="T").isel(eps=0)
    assert not bool(T_["ir_bracketed"])
    assert math.isnan(float(T_["k_ir"]))
    assert float(T_["ir_k_lo"]) == pytest.approx(k[-1])


def test_spectrum_is_member_average(analysed, two_packings):
    ds, _, _ = analysed
    runs = [read_run(p) for p in two_packings]
    k1 = ds["k"].values[1]
    u = [
        r.u_t[m]
        for r in runs
        for m in range(r.k.size)
        if r.pol[m] == "T" and abs(r.k[m] - k1) < 1e-9
    ]
    sp = power_spectrum(np.stack(u), DT * SAMPLE_EVERY)
    np.testing.assert_allclose(ds["spectrum"].sel(pol="T", k=k1).isel(eps=0), sp.power, rtol=1e-12)
    np.testing.assert_allclose(ds["omega"], sp.omega)
    om, ga = omega_gamma("T", k1)
    w_peak = sp.omega[np.argmax(sp.power)]
    assert abs(w_peak - math.hypot(om, ga)) <= sp.d_omega


def test_summary_json(analysed):
    ds, summary, _ = analysed
    text = json.dumps(summary, allow_nan=False)
    back = json.loads(text)
    assert len(back["modes"]) == 8 and len(back["ir"]) == 2
    keys = {
        "eps",
        "pol",
        "k",
        "omega",
        "gamma",
        "omega_err",
        "gamma_err",
        "v",
        "ir_ratio",
        "model",
        "ok",
    }
    for mode in back["modes"]:
        assert keys <= set(mode)
        om, ga = omega_gamma(mode["pol"], mode["k"])
        assert mode["omega"] == pytest.approx(om, rel=1e-6)
        assert mode["gamma"] == pytest.approx(ga, rel=1e-6)
        assert mode["v"] == pytest.approx(V[mode["pol"]], rel=1e-6)
        assert mode["ok"] is True and mode["model"] == "dho" and mode["eps"] == 0.1
    ir = {d["pol"]: d for d in back["ir"]}
    assert {"eps", "pol", "k_ir", "omega_ir", "bracketed", "k_lo", "k_hi"} <= set(ir["L"])
    assert ir["L"]["bracketed"] is True
    assert ir["L"]["k_ir"] == pytest.approx(K_IR_L, rel=1e-6)
    assert ir["T"]["bracketed"] is False and ir["T"]["k_ir"] is None


def test_written_file_round_trips(analysed):
    ds, _, out = analysed
    assert out.exists()
    assert [p.name for p in out.parent.iterdir()] == [out.name]  # no temporary left
    with xr.open_dataset(out, engine="h5netcdf") as back:
        back = back.load()
    xr.testing.assert_allclose(back[["vaf", "fit_omega", "k_ir"]], ds[["vaf", "fit_omega", "k_ir"]])
    assert back["fit_ok"].dtype == bool
    assert str(back["ir_reason"].sel(pol="T").isel(eps=0).values).startswith("pi*Gamma/Omega")


def test_noisy_members_paper_model_and_two_eps(tmp_path):
    rng = np.random.default_rng(7)
    paths = []
    for i, eps in enumerate((0.0, 0.5, 0.0, 0.5)):
        modes = make_modes(n_max=2, pols=("T",), rng=rng, noise=0.01)
        paths.append(write_run(tmp_path / f"r{i}.nc", modes, eps=eps, packing_id=f"p{i // 2}"))
    ds, summary = analyze_runs(paths)
    assert ds.sizes["eps"] == 2 and list(ds["eps"].values) == [0.0, 0.5]
    assert np.all(ds["n_members"].values == 4)
    # ratio of averages by hand for one group
    runs = [read_run(p) for p in paths if read_run(p).attrs["eps"] == 0.5]
    k0 = ds["k"].values[0]
    u = np.stack([r.u_t[m] for r in runs for m in range(r.k.size) if abs(r.k[m] - k0) < 1e-9])
    num = (u * np.conj(u[:, :1])).real
    expect = num.mean(axis=0) / num[:, 0].mean()
    np.testing.assert_allclose(ds["vaf"].sel(eps=0.5, pol="T", k=k0), expect, rtol=1e-12)
    se = ds["vaf_stderr"].sel(eps=0.5, pol="T", k=k0).values
    assert se[0] == 0.0 and np.all(se[1:50] > 0)
    assert ds.attrs["model"] == "paper"
    ok = ds["fit_ok"].values
    assert ok.all()
    om, ga = omega_gamma("T", ds["k"].values)
    fo = ds["fit_omega"].values[:, 0, :]
    err = ds["fit_omega_err"].values[:, 0, :]
    assert np.all(err > 0)
    # the paper's model on DHO data: Omega biased high by O((Gamma/Omega)^2), small here
    np.testing.assert_allclose(fo, np.broadcast_to(om, fo.shape), rtol=0.02)
    assert all(m["model"] == "paper" for m in summary["modes"])


def test_user_window_recorded(two_packings):
    ds, summary = analyze_runs(two_packings[:1], model="dho", t_min=0.0, t_max=50.0)
    assert np.all(ds["fit_t_max"].values == 50.0)
    assert ds.attrs["fit_t_max"] == 50.0
    assert summary["fit_window"]["t_max"] == 50.0
    assert np.all(ds["n_members"].values == 2) and np.all(ds["n_samples"].values == 1)


def _mixed_sampling(tmp_path):
    """k index 1 sampled every 0.1 to t = 300, k index 2 every 0.05 to t = 150."""
    t2 = np.arange(0, 3001) * 0.05
    paths = []
    for i, pid in enumerate(("pa", "pb")):
        rng = np.random.default_rng(i)
        m1 = [m for m in make_modes(n_max=1, rng=rng)]
        m2 = [m for m in make_modes(n_max=2, rng=rng, time=t2) if m["nx"] + m["ny"] == 2]
        paths.append(write_run(tmp_path / f"k1_{pid}.nc", m1, packing_id=pid))
        paths.append(write_run(tmp_path / f"k2_{pid}.nc", m2, packing_id=pid, time=t2, dt=0.025))
    return paths, t2


def test_groups_sampled_differently(tmp_path):
    paths, t2 = _mixed_sampling(tmp_path)
    ds, summary = analyze_runs(paths, model="dho")
    assert ds.sizes["k"] == 2
    # union of the two grids: TIME (0.1 spacing to 300) contains every other point of t2
    assert ds.sizes["time"] == TIME.size + (t2.size - 1) // 2
    assert ds.attrs["time_grid"].startswith("union of 2 grids")
    k1, k2 = ds["k"].values
    for k, t_g in ((k1, TIME), (k2, t2)):
        for pol in ("L", "T"):
            c = ds["vaf"].sel(pol=pol, k=k).isel(eps=0)
            good = np.isfinite(c.values)
            np.testing.assert_allclose(c["time"].values[good], t_g, atol=1e-9)
            om, ga = omega_gamma(pol, k)
            np.testing.assert_allclose(c.values[good], dho(t_g, om, ga), atol=1e-12)
            assert float(ds["fit_omega"].sel(pol=pol, k=k).isel(eps=0)) == pytest.approx(
                om, rel=1e-6
            )
    assert bool(ds["fit_ok"].all())
    # spectra on the common grid: spacing of the finer grid, up to the higher Nyquist
    assert float(ds["spectrum_nyquist"].sel(k=k2).max()) == pytest.approx(math.pi / 0.05)
    assert float(ds["spectrum_nyquist"].sel(k=k1).max()) == pytest.approx(math.pi / 0.1)
    om_c = ds["omega"].values
    assert om_c[-1] == pytest.approx(math.pi / 0.05)
    assert om_c[1] - om_c[0] == pytest.approx(2 * math.pi / (TIME.size * 0.1))
    s1 = ds["spectrum"].sel(pol="L", k=k1).isel(eps=0).values
    assert np.all(np.isnan(s1[om_c > math.pi / 0.1 + 1e-9]))
    for k in (k1, k2):
        s = ds["spectrum"].sel(pol="T", k=k).isel(eps=0).values
        om, ga = omega_gamma("T", k)
        d_own = float(ds["spectrum_d_omega"].sel(pol="T", k=k).isel(eps=0))
        assert abs(om_c[np.nanargmax(s)] - math.hypot(om, ga)) <= d_own
    with pytest.raises(InputError, match=r"t_max = 200 is outside .*\(group eps = 0.1, pol L"):
        analyze_runs(paths, t_max=200.0)


def test_coarse_common_grid_bin_averages(tmp_path, monkeypatch):
    import granular_sound.analysis.dataset as analysis

    paths, _ = _mixed_sampling(tmp_path)
    fine, _ = analyze_runs(paths, model="dho")
    monkeypatch.setattr(analysis, "MAX_OMEGA_POINTS", 400)
    coarse, _ = analyze_runs(paths, model="dho")
    assert coarse.sizes["omega"] == 400
    om_f, om_c = fine["omega"].values, coarse["omega"].values
    for k in coarse["k"].values:
        sf = fine["spectrum"].sel(pol="L", k=k).isel(eps=0).values
        sc = coarse["spectrum"].sel(pol="L", k=k).isel(eps=0).values
        # bin averaging keeps the integrated power
        area_f = np.nansum(sf) * (om_f[1] - om_f[0])
        area_c = np.nansum(sc) * (om_c[1] - om_c[0])
        assert area_c == pytest.approx(area_f, rel=2e-3)


# ---------------------------------------------------------------- bad input


@pytest.fixture(scope="module")
def good_run(tmp_path_factory):
    return write_run(tmp_path_factory.mktemp("good") / "a.nc", make_modes(n_max=1), packing_id="pa")


def _pair(good_run, tmp_path, second=None):
    """The good run file and a second one from another packing with changed attributes."""
    b = write_run(tmp_path / "b.nc", make_modes(n_max=1), packing_id="pb", **(second or {}))
    return [good_run, b]


@pytest.mark.parametrize(
    "attrs, match",
    [
        ({"amplitude": 2e-3}, r"differ in amplitude: amplitude = 0\.001 .* but 0\.002"),
        ({"dt": 0.025}, "differ in dt"),
        ({"fixed_positions": 1}, "differ in fixed_positions"),
        ({"rattlers_excluded": 0}, "differ in rattlers_excluded"),
        ({"n": 1024}, r"differ in n: n = 512 .* but 1024"),
    ],
)
def test_mixed_attributes_refused(good_run, tmp_path, attrs, match):
    with pytest.raises(InputError, match=match):
        analyze_runs(_pair(good_run, tmp_path, second=attrs))


def test_different_time_grid_refused(good_run, tmp_path):
    short = TIME[:2001]
    b = write_run(tmp_path / "b.nc", make_modes(n_max=1, time=short), packing_id="pb", time=short)
    with pytest.raises(InputError, match="time grid .*within one group"):
        analyze_runs([good_run, b])


def test_truncated_file_refused(tmp_path):
    a = write_run(tmp_path / "a.nc", make_modes(n_max=1))
    data = a.read_bytes()
    a.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="cannot read run file .*a.nc"):
        analyze_runs([a])


def test_text_file_and_missing_file_refused(tmp_path):
    txt = tmp_path / "notes.nc"
    txt.write_text("not netCDF\n")
    with pytest.raises(InputError, match="cannot read run file"):
        analyze_runs([txt])
    with pytest.raises(InputError, match="does not exist"):
        analyze_runs([tmp_path / "missing.nc"])


def test_not_a_run_file_refused(tmp_path):
    a = write_run(tmp_path / "a.nc", make_modes(n_max=1), format="granular-sound packing")
    with pytest.raises(InputError, match="not a run file .*granular-sound packing"):
        analyze_runs([a])


def test_incomplete_run_refused(tmp_path):
    a = write_run(tmp_path / "a.nc", make_modes(n_max=1), complete=0)
    with pytest.raises(InputError, match="incomplete .*complete = 0"):
        analyze_runs([a])


def test_nan_in_record_refused(tmp_path):
    modes = make_modes(n_max=1)
    modes[1]["u_l"] = modes[1]["u_l"].copy()
    modes[1]["u_l"][17] = np.nan
    a = write_run(tmp_path / "a.nc", modes)
    with pytest.raises(InputError, match="NaN/inf in 'u_l_real' at mode=1, time=17"):
        analyze_runs([a])


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"t_max": 1000.0}, "t_max = 1000 is outside the recorded time"),
        ({"t_min": -5.0}, "t_min = -5 is outside"),
        ({"t_min": 20.0, "t_max": 10.0}, "empty"),
        ({"model": "gauss"}, "model 'gauss'"),
        ({"window": "hamming"}, "window 'hamming'"),
        ({"pad_factor": 0}, "pad_factor = 0"),
    ],
)
def test_bad_window_or_model_refused(good_run, tmp_path, kw, match):
    out = tmp_path / "analysis.nc"
    out.write_text("precious")
    with pytest.raises(InputError, match=match):
        analyze_runs([good_run], out=out, **kw)
    assert out.read_text() == "precious"  # nothing on disk damaged


def test_duplicate_member_refused(good_run, tmp_path):
    b = write_run(tmp_path / "b.nc", make_modes(n_max=1), packing_id="pa")
    with pytest.raises(InputError, match="duplicate member: packing_id pa"):
        analyze_runs([good_run, b])


def test_missing_output_folder_refused(good_run, tmp_path):
    with pytest.raises(InputError, match="folder .* does not exist"):
        analyze_runs([good_run], out=tmp_path / "no" / "analysis.nc")


def test_no_files_refused():
    with pytest.raises(InputError, match="no run files"):
        analyze_runs([])


# ---------------------------------------------------------------- tolerances and warnings
def _grid(dt, sample_every, t_end):
    return np.arange(0, int(round(t_end / (dt * sample_every))) + 1) * dt * sample_every


def test_samples_with_their_own_default_steps_averaged_with_a_warning(tmp_path):
    """Two samples run with their own default dt (0.0839 and 0.0836, the same record count
    per t0 within 0.4 %): averaged on one grid, the other resampled, with a warning."""
    from granular_sound.errors import GranularSoundWarning

    paths = []
    for pid, dt in (("pa", 0.0839), ("pb", 0.0836)):
        t = _grid(dt, 7, 150.0)
        m = make_modes(n_max=2, rng=np.random.default_rng(len(paths)), time=t)
        paths.append(write_run(tmp_path / f"{pid}.nc", m, packing_id=pid, time=t, dt=dt,
                               sample_every=7))
    with pytest.warns(GranularSoundWarning, match="sampled differently .* resampled"):
        ds, summary = analyze_runs(paths, model="dho")
    assert summary["warnings"] and "resampled" in ds.attrs["warnings"]
    assert ds.sizes["k"] == 2 and int(ds["n_samples"].min()) == 2
    for k in ds["k"].values:
        for pol in ("L", "T"):
            c = ds["vaf"].sel(pol=pol, k=k).isel(eps=0)
            good = np.isfinite(c.values)
            om, ga = omega_gamma(pol, k)
            # cubic splines at ~40 records per period: 1e-5 of the VAF
            np.testing.assert_allclose(c.values[good], dho(c["time"].values[good], om, ga),
                                       atol=1e-5)
            assert float(ds["fit_omega"].sel(pol=pol, k=k).isel(eps=0)) == pytest.approx(
                om, rel=1e-4)


def test_identical_grids_are_not_resampled(two_packings):
    import warnings

    from granular_sound.errors import GranularSoundWarning

    with warnings.catch_warnings():
        warnings.simplefilter("error", GranularSoundWarning)
        ds, summary = analyze_runs(two_packings, model="dho")
    assert summary["warnings"] == []


def test_wave_numbers_within_tolerance_form_one_group_with_a_warning(tmp_path):
    """A box read back from GSD (float32) moves k by ~1e-8: one group, and a warning."""
    from granular_sound.errors import GranularSoundWarning

    a = write_run(tmp_path / "a.nc", make_modes(n_max=1), packing_id="pa")
    modes = make_modes(n_max=1, rng=np.random.default_rng(3))
    for m in modes:
        m["kx"], m["ky"] = m["kx"] * (1 + 3e-8), m["ky"] * (1 + 3e-8)
    b = write_run(tmp_path / "b.nc", modes, packing_id="pb")
    with pytest.warns(GranularSoundWarning, match="grouped as one k"):
        ds, _ = analyze_runs([a, b], model="dho")
    assert ds.sizes["k"] == 1 and int(ds["n_samples"].min()) == 2


@pytest.mark.parametrize("attrs, match", [({"eps": float("nan")}, "eps = nan"),
                                          ({"dt": float("inf")}, "dt = inf"),
                                          ({"dt": 0.0}, "dt = 0")])
def test_non_finite_attributes_refused(tmp_path, attrs, match):
    a = write_run(tmp_path / "a.nc", make_modes(n_max=1), **attrs)
    with pytest.raises(InputError, match=match):
        analyze_runs([a])


def test_random_bytes_named_as_a_corrupt_run_file(tmp_path):
    bad = tmp_path / "run.nc"
    bad.write_bytes(np.random.default_rng(0).bytes(500))
    with pytest.raises(InputError, match="not a netCDF4 \\(HDF5\\) file"):
        analyze_runs([bad])


def test_output_that_is_an_input_refused(good_run):
    before = good_run.read_bytes()
    with pytest.raises(InputError, match="is the input"):
        analyze_runs([good_run], out=good_run, overwrite=True)
    assert good_run.read_bytes() == before
